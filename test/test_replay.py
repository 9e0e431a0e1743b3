"""Replaying a bag republishes its messages unchanged (a recorder of the replay records the
same bytes), scaled in time, in a loop, after recovering a killed recording; a bad bag is
a clean error.  The viz node, fed by a replay, draws one MarkerArray per step."""
import dataclasses
import math
import re
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosproc import ros_processes
from wasser_eval.bag import BagWriter, read_bag, wasser_typestore
from wasser_eval.markers import covariance_ellipse, sensing_pairs
from wasser_eval.replay_node import DEFAULT_EXCLUDE, due_time, replay_qos, select_topics
from wasser_sim.scenario import load_scenario
from wasser_sim.team import run_team

N_ROBOTS, STEPS = 3, 60
#: Not compared: other nodes' logs and parameter events (the recorder's and replay's own).
IGNORED = re.compile(DEFAULT_EXCLUDE)


# ------------------------------------------------------------------ helpers

@pytest.fixture(scope='module')
def run_bag(tmp_path_factory):
    """A short recorded run: 3 robots, 60 steps."""
    out = tmp_path_factory.mktemp('run')
    scenario = load_scenario(n_robots=N_ROBOTS, steps=STEPS, seed=2)
    return Path(run_team(scenario, str(out), progress=False, timeout_s=120).bag)


def wait_for_log(procs, managed, text, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in procs.log_tail(managed, lines=10_000):
            return
        if managed.popen.poll() is not None:
            break
        time.sleep(0.05)
    pytest.fail(f'{managed.name} did not log {text!r} within {timeout} s:\n'
                f'{procs.log_tail(managed, 30)}')


def start_recorder(procs, tmp_path, bag, **params):
    params = {'output': str(bag), 'scenario_yaml': 'name: replayed\n', **params}
    params_file = tmp_path / f'{bag.name}.params.yaml'
    params_file.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    recorder = procs.python(f'recorder_{bag.name}', 'wasser_eval.recorder_node',
                            '--params-file', str(params_file))
    wait_for_log(procs, recorder, 'recording ', 30)
    return recorder


def replay(procs, *args, name='replay'):
    """Start the replay CLI (``python -m wasser_eval.replay_node ARGS``)."""
    return procs.start(name, [sys.executable, '-m', 'wasser_eval.replay_node', *map(str, args)],
                       expected_exit=True)


def finish(procs, managed, timeout=60):
    rc = managed.popen.wait(timeout=timeout)
    return rc, procs.log_tail(managed, lines=10_000)


def raw_messages(bag):
    """(log time, CDR bytes) per topic, in order, of every compared topic."""
    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if not IGNORED.fullmatch(c.topic)]
        out = {c.topic: [] for c in conns}
        for connection, log_time, raw in reader.messages(connections=conns):
            out[connection.topic].append((log_time, bytes(raw)))
    return out


def plain(value):
    """A rosbags message as nested tuples of its field values (arrays as lists)."""
    if dataclasses.is_dataclass(value):
        return tuple((f.name, plain(getattr(value, f.name))) for f in dataclasses.fields(value))
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def span_s(timed):
    return (timed[-1][0] - timed[0][0]) * 1e-9


# ------------------------------------------------------------------ replay

@pytest.mark.timeout(180)
def test_replay_republishes_every_message_unchanged(run_bag, tmp_path):
    copy = tmp_path / 'replayed'
    with ros_processes(tmp_path) as procs:
        recorder = start_recorder(procs, tmp_path, copy)
        player = procs.python('replay', 'wasser_eval.replay_node', '-p', f'bag:={run_bag}',
                              '-p', 'rate:=5.0', '-p', 'loop:=false', expected_exit=True)
        rc, log = finish(procs, player)
        assert rc == 0, log
        assert 'Traceback' not in log and 'fewer than' not in log, log  # subscribers matched
        procs.stop(recorder, signal.SIGINT)
        assert recorder.popen.returncode == 0, procs.log_tail(recorder)

    original, replayed = raw_messages(run_bag), raw_messages(copy)
    assert sorted(replayed) == sorted(original)
    assert {t: len(m) for t, m in replayed.items()} == {t: len(m) for t, m in original.items()}
    for topic in original:
        assert [raw for _, raw in replayed[topic]] == [raw for _, raw in original[topic]], topic
    assert len(original['/robot_0/belief']) == STEPS
    assert len(original['/robot_0/ground_truth']) == STEPS + 1
    # Field values too (the same bytes decode alike; this checks the decoding path).
    a, b = read_bag(run_bag, r'/robot_\d+/(belief|ground_truth)'), read_bag(copy)
    for i in range(N_ROBOTS):
        for kind in ('belief', 'ground_truth'):
            topic = f'/robot_{i}/{kind}'
            replayed_values = [plain(m.msg) for m in b.topic_messages(topic)]
            assert replayed_values == [plain(m.msg) for m in a.topic_messages(topic)]
            assert len(replayed_values) >= STEPS
    assert b.scenario_yaml == 'name: replayed\n'  # the new recorder's own custom data
    # 5x faster: the clock's span shrinks five-fold (log times are receipt times, so the
    # bounds leave room for a loaded machine).
    clock, fast = span_s(original['/clock']), span_s(replayed['/clock'])
    assert 0.5 * clock / 5.0 <= fast <= 0.5 * clock + 0.05, (clock, fast)


@pytest.mark.timeout(180)
def test_replay_in_a_loop_with_scaled_timing(run_bag, tmp_path):
    original = raw_messages(run_bag)
    clock = [raw for _, raw in original['/clock']]
    span = span_s(original['/clock'])
    rate = span / 0.5  # one pass of /clock lasts 0.5 s, whatever the run's speed was
    copy = tmp_path / 'looped'
    with ros_processes(tmp_path) as procs:
        recorder = start_recorder(procs, tmp_path, copy)
        player = procs.python('replay', 'wasser_eval.replay_node', '-p', f'bag:={run_bag}',
                              '-p', f'rate:={rate:.9f}', '-p', 'loop:=true',
                              '-p', "topics:=['/clock']", expected_exit=True)
        wait_for_log(procs, player, f'replaying {len(clock)} messages on 1 topics', 30)
        wait_for_log(procs, player, 'starting', 30)
        # Three whole passes (0.5 s each), however long a loaded machine takes for them.
        wait_for_log(procs, player, 'pass 3 done', 60)
        procs.stop(player, signal.SIGINT)
        assert player.popen.returncode == 130, procs.log_tail(player)
        procs.stop(recorder, signal.SIGINT)
    replayed = raw_messages(copy)
    assert sorted(replayed) == ['/clock']
    looped = [raw for _, raw in replayed['/clock']]
    assert len(looped) > 2 * len(clock), 'more than two passes recorded'
    passes = [looped[k:k + len(clock)] for k in range(0, len(looped), len(clock))]
    assert all(p == clock[:len(p)] for p in passes), 'each pass is the bag again'
    assert 0.35 <= span_s(replayed['/clock'][:len(clock)]) <= 1.0


@pytest.mark.timeout(120)
def test_replay_recovers_a_killed_recording(run_bag, tmp_path):
    # What a SIGKILL'ed recorder leaves: 30 beliefs flushed, 5 pending, no metadata.yaml.
    beliefs = raw_messages(run_bag)['/robot_1/belief']
    live = tmp_path / 'live'
    writer = BagWriter(live, wasser_typestore(), scenario_yaml='name: killed\n')
    connection = writer.add_topic('/robot_1/belief', 'wasser_msgs/msg/Belief')
    for k, (log_time, raw) in enumerate(beliefs[:35]):
        writer.write(connection, log_time, raw)
        if k == 29:
            writer.flush()
    killed = tmp_path / 'killed'
    shutil.copytree(live, killed)
    writer.close()
    with ros_processes(tmp_path) as procs:
        rc, log = finish(procs, replay(procs, killed, '--wait-timeout', '0.2', name='plain'))
        assert rc == 1 and '--recover' in log and 'Traceback' not in log, log
        rc, log = finish(procs, replay(procs, killed, '--recover', '--rate', '10',
                                       '--wait-timeout', '0.2', name='recover'))
    assert rc == 0, log
    assert 'replayed 30 messages' in log, log
    recovered = read_bag(killed)
    assert recovered.counts == {'/robot_1/belief': 30}
    assert recovered.scenario_yaml == 'name: killed\n'


@pytest.mark.timeout(120)
def test_a_bad_bag_is_a_clean_error(run_bag, tmp_path):
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'notes.txt').write_text('not a bag')
    with ros_processes(tmp_path) as procs:
        cases = {'missing': (replay(procs, tmp_path / 'nothing', name='missing'),
                             'does not exist'),
                 'garbage': (replay(procs, garbage, name='garbage'), 'not a rosbag2 bag'),
                 'no_bag': (replay(procs, '--ros-args', '-p', 'rate:=2.0', name='no_bag'),
                            'no bag given'),
                 'regex': (replay(procs, run_bag, '--topics', '(', name='regex'),
                           'bad topic regular expression'),
                 'no_topic': (replay(procs, run_bag, '--topics', '/nothing', name='no_topic'),
                              'no topic to replay')}
        for name, (managed, text) in cases.items():
            rc, log = finish(procs, managed)
            assert rc == 1 and text in log and 'Traceback' not in log, f'{name}: {log}'


def test_replay_plan_topics_qos_and_timing(run_bag):
    with AnyReader([run_bag]) as reader:
        connections = list(reader.connections)
    every = select_topics(connections)
    names = [t.name for t in every]
    assert '/rosout' not in names and '/parameter_events' not in names
    assert '/wasser/scenario' in names and '/robot_2/ground_truth' in names
    scenario = next(t for t in every if t.name == '/wasser/scenario')
    assert (scenario.reliable, scenario.transient_local, scenario.count) == (True, True, 1)
    belief = next(t for t in every if t.name == '/robot_0/belief')
    assert (belief.msgtype, belief.reliable, belief.transient_local, belief.count) == (
        'wasser_msgs/msg/Belief', True, True, STEPS)   # the agents' belief is latched
    truth = next(t for t in every if t.name == '/robot_0/ground_truth')
    assert (truth.reliable, truth.transient_local, truth.count) == (True, False, STEPS + 1)
    some = select_topics(connections, [r'/robot_\d/belief', '/clock'])
    assert [t.name for t in some] == ['/clock'] + [f'/robot_{i}/belief' for i in range(3)]
    assert [t.name for t in select_topics(connections, ['/rosout'], exclude='')] == ['/rosout']
    assert select_topics(connections, ['/robot_0']) == []  # full match only

    class Q:
        def __init__(self, reliability, durability):
            self.reliability, self.durability = reliability, durability
    from rosbags.interfaces import QosDurability as D, QosReliability as R
    assert replay_qos([Q(R.RELIABLE, D.VOLATILE), Q(R.BEST_EFFORT, D.VOLATILE)]) == \
        (False, False)
    assert replay_qos([Q(R.RELIABLE, D.TRANSIENT_LOCAL)] * 2) == (True, True)
    assert replay_qos([]) == (True, False)
    assert due_time(3_000_000_000, 1_000_000_000, 4.0) == pytest.approx(0.5)
    assert due_time(0, 1_000_000_000, 1.0) == 0.0


# ------------------------------------------------------------------ viz

@pytest.mark.timeout(180)
def test_viz_draws_every_step_of_a_replayed_run(run_bag, tmp_path):
    markers_bag = tmp_path / 'markers'
    with ros_processes(tmp_path) as procs:
        recorder = start_recorder(procs, tmp_path, markers_bag, topics=['/wasser/markers'])
        # partial_after well above any step's delivery time, so that no step is cut short
        # on a loaded machine.
        viz = procs.python('viz', 'wasser_eval.viz_node', '-p', f'n_robots:={N_ROBOTS}',
                           '-p', 'partial_after:=1.5')
        wait_for_log(procs, viz, 'drawing 3 robots', 30)
        wait_for_log(procs, recorder, 'recording /wasser/markers', 30)
        # About a step every 20 ms of the replay: a lockstep run records its steps
        # faster than that (a few ms each), and a burst of every step at once lets a
        # later step complete before an earlier one on a loaded machine. At least 0.5x:
        # the scenario, recorded seconds before step 0, is replayed that much earlier.
        truths = read_bag(run_bag, '/robot_0/ground_truth').topic_messages(
            '/robot_0/ground_truth')
        span_s = (truths[-1].log_time_ns - truths[0].log_time_ns) * 1e-9
        rate = min(5.0, max(0.5, span_s / (STEPS * 0.02)))
        player = replay(procs, run_bag, '--rate', f'{rate:.4g}', '--topics',
                        '/wasser/scenario', r'/robot_\d+/(belief|detections|ground_truth)')
        rc, log = finish(procs, player)
        assert rc == 0 and 'fewer than' not in log, log
        time.sleep(2.0)  # the last step (ground truth only) is drawn after partial_after
        procs.stop(recorder, signal.SIGINT)
        procs.stop(viz, signal.SIGINT)
        viz_log = procs.log_tail(viz, lines=10_000)
    assert 'published 61 marker arrays (0 late messages dropped)' in viz_log, viz_log

    run = read_bag(run_bag, r'/robot_\d+/(belief|detections|ground_truth)')
    arrays = [m.msg for m in read_bag(markers_bag).topic_messages('/wasser/markers')]
    assert len(arrays) == STEPS + 1

    def stamp(msg):
        return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec

    truth_stamps = [stamp(m.msg) for m in run.topic_messages('/robot_0/ground_truth')]
    assert [stamp(a.markers[0]) for a in arrays] == truth_stamps
    beliefs = {(i, stamp(m.msg)): m.msg for i in range(N_ROBOTS)
               for m in run.topic_messages(f'/robot_{i}/belief')}
    detections = {(i, stamp(m.msg)): list(m.msg.ids) for i in range(N_ROBOTS)
                  for m in run.topic_messages(f'/robot_{i}/detections')}
    for k, array in enumerate(arrays):
        counts = {}
        for m in array.markers:
            counts[m.ns] = counts.get(m.ns, 0) + 1
            assert m.header.frame_id == 'map'
        assert counts == {'robots': 3, 'headings': 3, 'beliefs': 3, 'ellipses': 3,
                          'margins': 3, 'links': 1, 'arena': 1}, k
        if k == STEPS:
            continue  # the final pose only: beliefs and links are those of the last step
        t = truth_stamps[k]
        for m in array.markers:
            if m.ns == 'ellipses':
                b = beliefs[(m.id, t)]
                major, minor, _ = covariance_ellipse([[b.covariance[0], b.covariance[1]],
                                                      [b.covariance[2], b.covariance[3]]])
                assert (m.pose.position.x, m.pose.position.y) == (b.x, b.y)
                assert m.scale.x == pytest.approx(2 * major) and \
                    m.scale.y == pytest.approx(2 * minor)
            elif m.ns == 'links':
                pairs = sensing_pairs({i: detections[(i, t)] for i in range(N_ROBOTS)})
                assert len(m.points) == 2 * len(pairs)
                assert not math.isnan(sum(p.x for p in m.points))
