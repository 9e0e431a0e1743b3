"""The recorder's bags: complete after SIGINT/SIGTERM, recoverable after SIGKILL, and
readable by rosbags and mcap_ros2; read_bag rejects what is not a bag."""
import os
import pathlib
import shutil
import signal
import sys
import time

import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosproc import ros_processes
from wasser_agent.belief_check_node import expected_belief
from wasser_eval.bag import (RECOVERED_KEY, SCENARIO_FILE, SCENARIO_KEY, BagError, BagWriter,
                             read_bag, recover_bag, wasser_typestore)

TALKER = pathlib.Path(__file__).resolve().parent / 'nodes' / 'recorder_talker.py'
SCENARIO = 'name: recorder_test\nrobots: [3]\nseed: 7\n'
LATCHED = 'name: latched_by_talker'
ROBOT = 3
BELIEF = f'/robot_{ROBOT}/belief'
CMD_VEL = f'/robot_{ROBOT}/cmd_vel'


# ------------------------------------------------------------------ helpers

def wait_for_log(procs, managed, text, timeout, *others):
    """Wait until ``text`` is in ``managed``'s log; fail with the logs otherwise."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in procs.log_tail(managed, lines=10_000):
            return
        if managed.popen.poll() is not None:
            break
        time.sleep(0.05)
    logs = '\n'.join(f'--- {m.name} ---\n{procs.log_tail(m, 30)}' for m in (managed, *others))
    pytest.fail(f'{managed.name} did not log {text!r} within {timeout} s\n{logs}')


def start_recorder(procs, tmp_path, bag, **params):
    """Start the recorder with a params file (rcl would parse YAML text given with -p)."""
    params = {'output': str(bag), 'scenario_yaml': SCENARIO, **params}
    params_file = tmp_path / 'recorder_params.yaml'
    params_file.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    return procs.python('recorder', 'wasser_eval.recorder_node', '--params-file',
                        str(params_file))


def start_talker(procs, count):
    return procs.start('talker', [sys.executable, str(TALKER), '--ros-args',
                                  '-r', f'__ns:=/robot_{ROBOT}', '-p', f'robot_id:={ROBOT}',
                                  '-p', f'count:={count}', '-p', f"scenario:='{LATCHED}'"])


def assert_beliefs_as_sent(beliefs):
    """Every recorded Belief carries exactly the pattern the talker sent for its step."""
    for b in beliefs:
        e = expected_belief(ROBOT, b.step)
        assert (b.header.frame_id, b.robot_id, b.x, b.y, b.heading, b.heading_variance,
                b.covariance_clamped, b.fix_x, b.fix_y) == (
                e.header.frame_id, e.robot_id, e.x, e.y, e.heading, e.heading_variance,
                e.covariance_clamped, e.fix_x, e.fix_y), f'belief {b.step} differs'
        assert list(b.covariance) == list(e.covariance)
        assert list(b.fix_covariance) == list(e.fix_covariance)


def read_with_mcap(mcap_path, topic):
    """Decode ``topic`` with the mcap reader and mcap-ros2-support; (schema, message) pairs."""
    with open(mcap_path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return [(schema, msg) for schema, channel, _, msg in reader.iter_decoded_messages()
                if channel.topic == topic]


def stamp_ns(stamp):
    return stamp.sec * 10**9 + stamp.nanosec


def record_with_talker(tmp_path, count, stop_recorder, **params):
    """Record a talker; ``stop_recorder(procs, recorder, talker)`` ends the recording."""
    bag = tmp_path / 'bag'
    with ros_processes(tmp_path) as procs:
        recorder = start_recorder(procs, tmp_path, bag, **params)
        wait_for_log(procs, recorder, 'recording every topic into', 30)
        talker = start_talker(procs, count)
        result = stop_recorder(procs, recorder, talker)
        recorder_log = procs.log_tail(recorder, lines=10_000)
    return bag, recorder, recorder_log, result


# ------------------------------------------------------------------ clean close

@pytest.mark.timeout(120)
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_recorder_closes_a_complete_bag_on_signal(tmp_path, sig):
    count = 100  # 2 s at 50 Hz

    def stop(procs, recorder, talker):
        wait_for_log(procs, talker, f'done {count}', 60, recorder)
        time.sleep(0.3)  # the last reliable messages are in flight for milliseconds
        procs.stop(recorder, sig)

    bag, recorder, log, _ = record_with_talker(tmp_path, count, stop)
    assert recorder.popen.returncode == 0, f'recorder did not exit cleanly on {sig!r}:\n{log}'
    assert f'{BELIEF}: {count}' in log

    data = read_bag(bag)
    # Reliable Beliefs: every one that was published, in order, with exact values.
    beliefs = [m.msg for m in data.messages(BELIEF)]
    assert [b.step for b in beliefs] == list(range(count))
    assert_beliefs_as_sent(beliefs)
    # Best-effort Twists on loopback: in order, none invented, practically none lost.
    xs = [m.msg.linear.x for m in data.messages(CMD_VEL)]
    assert xs == sorted(set(xs)) and set(xs) <= {float(k) for k in range(count)}
    assert len(xs) >= count - 2
    assert data.counts[BELIEF] == count and data.counts[CMD_VEL] == len(xs)
    # The bag describes itself: scenario parameter, latched topic, full definitions.
    assert data.custom_data[SCENARIO_KEY] == SCENARIO
    assert data.scenario == yaml.safe_load(SCENARIO)
    assert [m.msg.data for m in data.messages('/wasser/scenario')] == [LATCHED]
    assert 'float64[4] covariance' in data.message_definitions['wasser_msgs/msg/Belief']
    assert '/rosout' in data.topics
    log_times = [m.log_time_ns for m in data.messages(BELIEF)]
    stamps = [stamp_ns(b.header.stamp) for b in beliefs]
    assert all(0 <= t - s < 1e9 for t, s in zip(log_times, stamps)), 'log time is receipt time'

    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['custom_data'][SCENARIO_KEY] == SCENARIO
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert topics[BELIEF]['topic_metadata']['type'] == 'wasser_msgs/msg/Belief'
    assert topics[BELIEF]['message_count'] == count
    assert topics[BELIEF]['topic_metadata']['offered_qos_profiles'][0]['reliability'] == \
        'reliable'
    assert topics[CMD_VEL]['topic_metadata']['offered_qos_profiles'][0]['reliability'] == \
        'best_effort'

    # rosbags on its own, with only the definitions stored in the bag.
    with AnyReader([bag]) as reader:
        connection = next(c for c in reader.connections if c.topic == BELIEF)
        assert connection.msgtype == 'wasser_msgs/msg/Belief'
        assert 'MSG: std_msgs/Header' in connection.msgdef.data
        steps = [reader.deserialize(raw, connection.msgtype).step
                 for _, _, raw in reader.messages(connections=[connection])]
        assert steps == list(range(count))

    # The mcap reader with mcap-ros2-support (what Foxglove-style tools use).
    mcaps = list(bag.glob('*.mcap'))
    assert len(mcaps) == 1
    assert read_bag(mcaps[0]).scenario == yaml.safe_load(SCENARIO)  # a bare file too
    decoded = read_with_mcap(mcaps[0], BELIEF)
    assert [msg.step for _, msg in decoded] == list(range(count))
    schema = decoded[0][0]
    assert schema.name == 'wasser_msgs/msg/Belief' and schema.encoding == 'ros2msg'
    assert b'MSG: std_msgs/Header' in schema.data
    assert decoded[-1][1].x == expected_belief(ROBOT, count - 1).x


# ------------------------------------------------------------------ SIGKILL

@pytest.mark.timeout(120)
def test_killed_recording_is_recovered_up_to_the_last_flush(tmp_path):
    flush_period = 0.5

    def kill(procs, recorder, talker):
        wait_for_log(procs, talker, 'published 150', 60, recorder)  # 3 s of data
        t_kill = time.time_ns()  # wall clock, like the talker's (non-sim) stamps
        procs.stop(recorder, signal.SIGKILL)
        wait_for_log(procs, talker, 'published 175', 30)  # it went on publishing
        return t_kill

    bag, recorder, _, t_kill = record_with_talker(tmp_path, 0, kill, flush_period=flush_period)
    assert recorder.popen.returncode == -signal.SIGKILL
    assert not (bag / 'metadata.yaml').exists()
    with pytest.raises(BagError, match='recover_bag'):
        read_bag(bag)

    recovered = recover_bag(bag)
    data = read_bag(bag)
    assert recovered == sum(data.counts.values())
    beliefs = [m.msg for m in data.messages(BELIEF)]
    steps = [b.step for b in beliefs]
    assert steps == list(range(len(steps))), 'reliable beliefs: none missing before the kill'
    last = stamp_ns(beliefs[-1].header.stamp)
    assert last <= t_kill
    print(f'lost the last {(t_kill - last) / 1e9:.3f} s before the kill')
    assert t_kill - last < 1.0e9, (f'lost {(t_kill - last) / 1e9:.2f} s before the kill '
                                   f'(flush_period {flush_period} s)')
    assert_beliefs_as_sent(beliefs)
    assert data.scenario == yaml.safe_load(SCENARIO)  # from the sidecar
    assert RECOVERED_KEY in data.custom_data
    assert recover_bag(bag) == recovered  # a complete bag is left as it is
    decoded = read_with_mcap(next(bag.glob('*.mcap')), BELIEF)
    assert [msg.step for _, msg in decoded] == steps


# ------------------------------------------------------------------ wrong output

@pytest.mark.timeout(60)
def test_recorder_refuses_a_non_empty_output(tmp_path):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'precious.txt').write_text('keep me')
    with ros_processes(tmp_path) as procs:
        recorder = start_recorder(procs, tmp_path, bag)
        recorder.popen.wait(timeout=30)
        assert recorder.popen.returncode == 1
        assert 'exists and is not empty' in procs.log_tail(recorder)
    assert os.listdir(bag) == ['precious.txt']


# ------------------------------------------------------------------ pure bag core

def _write_beliefs(bag, n, flush_every):
    """Write ``n`` Beliefs with BagWriter, flushing every ``flush_every``; return it open
    with the MCAP file size after each flush."""
    typestore = wasser_typestore()
    writer = BagWriter(bag, typestore, scenario_yaml=SCENARIO)
    connection = writer.add_topic(BELIEF, 'wasser_msgs/msg/Belief')
    belief_type = typestore.types['wasser_msgs/msg/Belief']
    header, time_type = (typestore.types['std_msgs/msg/Header'],
                         typestore.types['builtin_interfaces/msg/Time'])
    sizes = []
    for k in range(n):
        e = expected_belief(ROBOT, k)
        msg = belief_type(header=header(stamp=time_type(sec=k, nanosec=0), frame_id='map'),
                          robot_id=ROBOT, step=k, x=e.x, y=e.y, covariance=e.covariance,
                          heading=e.heading, heading_variance=e.heading_variance,
                          covariance_clamped=e.covariance_clamped, fix_x=e.fix_x, fix_y=e.fix_y,
                          fix_covariance=e.fix_covariance, meeting_point=e.meeting_point)
        writer.write(connection, 10**9 + k * 10**7,
                     typestore.serialize_cdr(msg, 'wasser_msgs/msg/Belief'))
        if (k + 1) % flush_every == 0:
            writer.flush()
            sizes.append(os.path.getsize(next(pathlib.Path(bag).glob('*.mcap'))))
    return writer, sizes


def test_recover_keeps_every_flushed_chunk_of_an_unclosed_bag(tmp_path):
    writer, _ = _write_beliefs(tmp_path / 'live', 95, flush_every=10)
    # What a SIGKILL leaves: the file as the OS has it, 90 flushed + 5 pending messages.
    killed = tmp_path / 'killed'
    shutil.copytree(tmp_path / 'live', killed)
    writer.close()
    assert sorted(os.listdir(killed)) == ['live.mcap', SCENARIO_FILE]
    assert recover_bag(killed) == 90
    data = read_bag(killed)
    beliefs = [m.msg for m in data.messages(BELIEF)]
    assert [b.step for b in beliefs] == list(range(90))
    assert_beliefs_as_sent(beliefs)
    assert data.custom_data[SCENARIO_KEY] == SCENARIO
    assert not (killed / '.recovering').exists()


def test_recover_stops_at_a_torn_chunk(tmp_path):
    bag = tmp_path / 'bag'
    writer, sizes = _write_beliefs(bag, 100, flush_every=10)
    writer.close()
    mcap = next(bag.glob('*.mcap'))
    cut = (sizes[4] + sizes[5]) // 2  # inside the sixth chunk
    with open(mcap, 'r+b') as handle:
        handle.truncate(cut)
    with pytest.raises(BagError, match='not a readable rosbag2 bag'):
        read_bag(bag)  # metadata.yaml is there, the MCAP file is truncated
    assert recover_bag(bag) == 50
    assert [m.msg.step for m in read_bag(bag).messages(BELIEF)] == list(range(50))


def test_bag_writer_refuses_a_non_empty_directory(tmp_path):
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    with pytest.raises(BagError, match='exists and is not empty'):
        BagWriter(tmp_path / 'full', wasser_typestore())
    (tmp_path / 'empty').mkdir()
    BagWriter(tmp_path / 'empty', wasser_typestore()).close()
    assert read_bag(tmp_path / 'empty').counts == {}


def test_read_bag_rejects_what_is_not_a_bag(tmp_path):
    with pytest.raises(BagError, match='does not exist'):
        read_bag(tmp_path / 'nothing')
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'notes.txt').write_bytes(os.urandom(256))
    with pytest.raises(BagError, match='not a rosbag2 bag'):
        read_bag(garbage)
    with pytest.raises(BagError):
        recover_bag(garbage)
    other_tool = tmp_path / 'other_tool'
    other_tool.mkdir()
    (other_tool / 'metadata.yaml').write_text('recording:\n  tool: something else\n')
    (other_tool / 'other_tool.mcap').write_bytes(os.urandom(1024))
    with pytest.raises(BagError, match='metadata.yaml'):
        read_bag(other_tool)
    with pytest.raises(BagError, match='nothing recoverable'):
        recover_bag(other_tool)
    ros1 = tmp_path / 'old.bag'
    ros1.write_bytes(b'#ROSBAG V2.0\n' + os.urandom(512))
    with pytest.raises(BagError, match='not a rosbag2 bag'):
        read_bag(ros1)
    fake_mcap = tmp_path / 'fake.mcap'
    fake_mcap.write_bytes(os.urandom(512))
    with pytest.raises(BagError, match='not a readable rosbag2 bag'):
        read_bag(fake_mcap)


# ------------------------------------------------------------------ the clock last

@pytest.mark.timeout(120)
def test_a_recorder_of_every_topic_takes_the_clock_last(tmp_path, monkeypatch):
    """A lockstep simulator starts step 0 once the recorder listens to /clock, so the
    recorder takes /clock only when the topics it has found are matched to their
    publishers.  Recording every topic it took /clock first (sorted first, with nothing
    recorded yet): a run could start before the recorder knew its other topics."""
    import rclpy
    from geometry_msgs.msg import Twist
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from wasser_eval.recorder_node import CLOCK_DEFER_MAX_S, Recorder
    from wasser_sim.launch import DomainReservation

    seen = {}
    start = Recorder._start

    def recording(self, topic, *args):
        if topic == '/clock':
            seen['others'] = {t: r.subscription.get_publisher_count()
                              for t, r in self._recorded.items()}
            seen['held_s'] = time.monotonic() - (self._clock_seen or time.monotonic())
        return start(self, topic, *args)
    monkeypatch.setattr(Recorder, '_start', recording)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    reservation = DomainReservation()
    rclpy.init(args=['--ros-args', '-p', f'output:={tmp_path / "bag"}'],
               domain_id=reservation.domain_id)
    nodes = []
    try:
        talker = rclpy.create_node('clock_talker')
        nodes.append(talker)
        talker.create_publisher(Clock, '/clock', 10)
        talker.create_publisher(Twist, CMD_VEL, 10)
        nodes.append(Recorder())
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + 60
        while 'others' not in seen and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown()
        reservation.release()
    assert 'others' in seen, 'the recorder never took /clock'
    assert CMD_VEL in seen['others'], seen
    assert all(count >= 1 for count in seen['others'].values()), seen
    assert seen['held_s'] < CLOCK_DEFER_MAX_S, 'taken by the fallback, not once matched'
