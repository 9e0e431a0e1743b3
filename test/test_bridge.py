"""The real-robot bridge: its pure core, and whole teams driven through it.

The pure tests check the robots file, the limits, the watchdog and e-stop gate and
the detections against independent computations.  The system tests put a fake
fleet (``test/nodes/fake_fleet_node.py``: unicycles on ``/tb3_<i>`` topics with
noisy odometry, not the simulator) behind the bridge, record the run and judge the
bag: a rendezvous, a killed agent's robot stopped by the watchdog, and an e-stop.
Each runs on its own ROS domain, loopback only, and every process is ended by PID.
"""
import math
import os
import pathlib
import re
import signal
import sys
import time

import numpy as np
import pytest
import yaml
from rosproc import live_processes, ros_processes
from scipy.spatial.transform import Rotation

from wasser_agent.stamps import stamp_ns
from wasser_eval.bag import read_bag
from wasser_eval.score import score_bag
from wasser_sim.bridge import (BridgeConfigError, CommandGate, Watchdog, bridge_config_from_dict,
                               bridge_scenario, detections_from_positions, limit_command,
                               load_robots_file, planar_fix, recorded_topics,
                               sorted_detections, start_warnings, yaw_from_quaternion)
from wasser_sim.bridge_team import (RunError, prepare_bridge_run, run_bridge_team,
                                    start_bridge_team)
from wasser_sim.scenario import initial_separation, load_scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / 'src' / 'wasser_sim' / 'config' / 'robots.example.yaml'
FLEET = pathlib.Path(__file__).resolve().parent / 'nodes' / 'fake_fleet_node.py'

# ------------------------------------------------------------------ robots file


def minimal(**changes):
    data = {'sensing_range': 1.2, 'v_max': 0.22, 'omega_max': 2.84, 'watchdog_timeout': 0.5,
            'rate': 30.0, 'frame': 'map',
            'robots': {i: {'localization_topic': f'/tb3_{i}/odom',
                           'localization_type': 'odometry',
                           'command_topic': f'/tb3_{i}/cmd_vel', 'command_type': 'twist'}
                       for i in range(3)}}
    data.update(changes)
    return data


def test_example_robots_file_loads():
    c = load_robots_file(EXAMPLE)
    assert c.n_robots == 4 and c.frame == 'map' and c.dt == pytest.approx(1 / 30)
    assert (c.sensing_range, c.v_max, c.omega_max, c.watchdog_timeout) == (1.2, 0.22, 2.84, 0.5)
    assert [r.localization_type for r in c.robots] == [
        'pose_with_covariance', 'pose_with_covariance', 'odometry', 'pose_with_covariance']
    assert c.robots[3].command_type == 'twist_stamped'
    assert c.robots[3].command_frame == 'tb3_3/base_link'
    assert all(r.detections_topic is None and r.ground_truth_topic is None for r in c.robots)
    assert c.estop_topic == '/wasser/estop'


def test_full_ros_type_names_are_accepted():
    data = minimal()
    data['robots'][0]['localization_type'] = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    data['robots'][1]['command_type'] = 'geometry_msgs/TwistStamped'
    c = bridge_config_from_dict(data)
    assert c.robots[0].localization_type == 'pose_with_covariance'
    assert c.robots[1].command_type == 'twist_stamped'


def _robot(data, i, **changes):
    data['robots'][i].update(changes)
    return data


@pytest.mark.parametrize('data, field', [
    ({k: v for k, v in minimal().items() if k != 'v_max'}, 'v_max'),
    (minimal(rate=-1), 'rate'),
    (minimal(omega_max=True), 'omega_max'),
    (minimal(watchdog_timeout=0.04), 'watchdog_timeout'),
    (minimal(frame=3), 'frame'),
    (minimal(speed=1.0), 'speed'),
    (minimal(robots={}), 'robots'),
    (minimal(robots={0: minimal()['robots'][0], 2: minimal()['robots'][2]}), 'robots'),
    (minimal(robots={'a': minimal()['robots'][0]}), 'robots.a'),
    (_robot(minimal(), 2, command_type='ackermann'), 'robots.2.command_type'),
    (_robot(minimal(), 1, localization_type='pose'), 'robots.1.localization_type'),
    (_robot(minimal(), 1, command_topic='tb3_1/cmd_vel'), 'robots.1.command_topic'),
    (_robot(minimal(), 2, command_topic='/tb3_0/cmd_vel'), 'robots.2.command_topic'),
    (_robot(minimal(), 0, detections_topic=''), 'robots.0.detections_topic'),
    (_robot(minimal(), 0, colour='red'), 'robots.0.colour'),
    ({**minimal(), 'robots': {0: {'localization_topic': '/a', 'localization_type': 'odometry',
                                  'command_type': 'twist'}}}, 'robots.0.command_topic'),
    (['not', 'a', 'mapping'], '<file>'),
])
def test_robots_file_errors_name_the_field(data, field):
    with pytest.raises(BridgeConfigError) as err:
        bridge_config_from_dict(data)
    assert err.value.field == field
    assert repr(field) in str(err.value)


@pytest.mark.parametrize('data, field, words', [
    # A command topic that is an agent's own output: the bridge would command itself.
    (_robot(minimal(), 1, command_topic='/robot_1/cmd_vel'), 'robots.1.command_topic',
     "agent 1's output"),
    (_robot(minimal(), 2, command_topic='/robot_0/cmd_vel'), 'robots.2.command_topic',
     "agent 0's output"),
    (_robot(minimal(), 0, localization_topic='/robot_2/fix'), 'robots.0.localization_topic',
     "agent 2's input"),
    (_robot(minimal(), 0, detections_topic='/wasser/estop'), 'robots.0.detections_topic',
     'e-stop'),
    # Another robot's localization as a command topic: two types on one topic.
    (_robot(minimal(), 1, command_topic='/tb3_0/odom'), 'robots.1.command_topic',
     'type clash: geometry_msgs/msg/Twist here, nav_msgs/msg/Odometry there'),
    (_robot(minimal(), 1, ground_truth_topic='/tb3_2/cmd_vel'), 'robots.2.command_topic',
     'type clash'),
    (_robot(_robot(minimal(), 0, detections_topic='/d'), 1, detections_topic='/d'),
     'robots.1.detections_topic', 'one purpose'),
])
def test_robots_file_topic_clashes_are_one_clear_error(data, field, words):
    with pytest.raises(BridgeConfigError) as err:
        bridge_config_from_dict(data)
    assert err.value.field == field and words in str(err.value), str(err.value)


def test_a_robots_ground_truth_may_be_its_own_localization():
    data = _robot(minimal(), 0, ground_truth_topic='/tb3_0/odom', ground_truth_type='odometry')
    assert bridge_config_from_dict(data).robots[0].ground_truth_topic == '/tb3_0/odom'


def test_unreadable_robots_file_is_a_clear_error(tmp_path):
    bad = tmp_path / 'robots.yaml'
    bad.write_text('robots: [\n')
    with pytest.raises(BridgeConfigError, match='not valid YAML'):
        load_robots_file(bad)
    with pytest.raises(BridgeConfigError, match='cannot read'):
        load_robots_file(tmp_path / 'missing.yaml')


def test_bridge_scenario_takes_team_step_and_limits_from_the_robots_file():
    scenario = load_scenario(n_robots=10, seed=4, steps=5)
    run, notes = bridge_scenario(scenario, load_robots_file(EXAMPLE), duration_s=20.0)
    assert (run.n_robots, run.steps, run.seed) == (4, 600, 4)
    assert run.dt == pytest.approx(1 / 30) and run.v_max == 0.22 and run.omega_max == 2.84
    assert run.initial_poses is None
    assert any(n.startswith('n_robots: 10 -> 4') for n in notes)
    # The frame comes from one place: the robots file's reaches the agents' scenario.
    assert run.frame == 'map'
    other, _ = bridge_scenario(scenario.replace(frame='odom'), load_robots_file(EXAMPLE), 20.0)
    assert other.frame == 'map'
    data = yaml.safe_load(EXAMPLE.read_text())
    data['frame'] = ''
    anyf, _ = bridge_scenario(scenario.replace(frame='odom'), bridge_config_from_dict(data), 20.0)
    assert anyf.frame == 'odom'     # '' accepts any localization frame; the scenario's stays
    with pytest.raises(ValueError, match='duration_s'):
        bridge_scenario(scenario, load_robots_file(EXAMPLE), duration_s=0)


def test_a_bridge_run_records_its_own_and_the_robots_files_topics_only():
    data = _robot(minimal(), 1, detections_topic='/tb3_1/detections')
    topics = recorded_topics(bridge_config_from_dict(data), ['/extra'])
    for want in ('/clock', '/wasser/scenario', '/wasser/events', '/wasser/estop', '/extra',
                 '/robot_2/ground_truth', '/robot_0/belief', '/robot_1/safety_status',
                 '/robot_1/cmd_vel', '/tb3_0/odom', '/tb3_2/cmd_vel', '/tb3_1/detections'):
        assert want in topics
    assert len(topics) == 5 + 3 * 6 + 3 * 2 + 1 and topics == sorted(topics)


# ------------------------------------------------------------------ commands


def test_limit_command_scales_into_the_box_and_keeps_the_curvature():
    assert limit_command(0.1, -1.0, 0.2, 2.0) == (0.1, -1.0)
    assert limit_command(0.4, 1.0, 0.2, 2.0) == pytest.approx((0.2, 0.5))
    assert limit_command(-0.1, -4.0, 0.2, 2.0) == pytest.approx((-0.05, -2.0))
    assert limit_command(float('nan'), 1.0, 0.2, 2.0) == (0.0, 0.0)
    assert limit_command(0.1, float('inf'), 0.2, 2.0) == (0.0, 0.0)
    rng = np.random.default_rng(1)
    for v, w in rng.normal(0, 1.0, (500, 2)) * [0.5, 6.0]:
        lv, lw = limit_command(v, w, 0.2, 2.0)
        assert abs(lv) <= 0.2 and abs(lw) <= 2.0
        assert math.copysign(1, lv) == math.copysign(1, v)
        assert lw * v == pytest.approx(lv * w, abs=1e-12)     # same curvature
        if abs(v) <= 0.2 and abs(w) <= 2.0:
            assert (lv, lw) == (v, w)
        else:                                                  # on the box edge
            assert max(abs(lv) / 0.2, abs(lw) / 2.0) == pytest.approx(1.0)


def test_watchdog_trips_after_the_timeout_and_releases_on_a_command():
    w = Watchdog(0.5)
    assert w.expired(0.0) and w.tripped                 # nothing fed yet
    w.arm(10.0)
    assert not w.expired(10.5) and not w.poll(10.5)     # exactly the timeout: not yet
    assert w.expired(10.51) and w.poll(10.51) and not w.poll(10.6)   # trips once
    assert w.feed(11.0) and not w.expired(11.2)         # a command ends the trip
    assert not w.feed(11.1)
    with pytest.raises(ValueError):
        Watchdog(0.0)


def test_command_gate_holds_robots_at_zero_when_it_must():
    g = CommandGate(3, v_max=0.2, omega_max=2.0, watchdog_timeout=0.5)
    assert g.on_command(0, 0.1, 0.0, 0.0) == (None, False)     # not started
    assert g.tick(0.0) == ([0, 1, 2], [])
    g.start(1.0)
    assert g.on_command(0, 0.5, 0.0, 1.1) == ((0.2, 0.0), False)    # limited
    assert g.tick(1.2) == ([], [])
    g.on_command(0, 0.1, 0.0, 1.5)
    g.on_command(1, 0.1, 0.0, 1.5)
    # robot 2 never commanded: its watchdog trips 0.5 s after the start
    assert g.tick(1.6) == ([2], [2])
    assert g.tick(1.7) == ([2], [])
    assert g.stop_reason(2, 1.7) == 'watchdog' and g.stop_reason(0, 1.7) is None
    assert g.on_command(2, 0.1, 0.1, 1.8) == ((0.1, 0.1), True)     # resumes
    # e-stop: latched until released, every robot held, commands not forwarded
    assert g.set_estop(True) and not g.set_estop(True)
    assert g.on_command(0, 0.1, 0.0, 1.9) == (None, False)
    assert g.tick(1.95) == ([0, 1, 2], [])
    assert g.stop_reason(1, 1.95) == 'e-stop'
    assert g.set_estop(False)
    assert g.on_command(0, 0.1, 0.0, 2.0) == ((0.1, 0.0), False)
    g.finish()
    assert g.on_command(0, 0.1, 0.0, 2.1) == (None, False)
    assert g.tick(2.1)[0] == [0, 1, 2]


# ------------------------------------------------------------------ localization, sensing


def test_yaw_from_quaternion_matches_scipy():
    rots = Rotation.random(200, random_state=3)
    for q, euler in zip(rots.as_quat(), rots.as_euler('ZYX')):
        assert yaw_from_quaternion(*q) == pytest.approx(euler[0], abs=1e-9)


def test_planar_fix_takes_the_planar_block_with_floors():
    cov = np.zeros((6, 6))
    cov[:2, :2] = [[4e-4, 1e-4], [1e-4, 9e-4]]
    cov[5, 5] = 0.04
    yaw = 0.7
    q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    f = planar_fix((1.0, -2.0, 0.3), q, cov.reshape(36), 0.005, 0.01)
    assert (f.x, f.y, f.heading, f.heading_var) == pytest.approx((1.0, -2.0, yaw, 0.04))
    assert np.allclose(f.cov, cov[:2, :2])
    c36 = np.asarray(f.covariance36()).reshape(6, 6)
    assert np.allclose(c36[:2, :2], cov[:2, :2]) and c36[5, 5] == 0.04
    # a source that reports zeros gets the floors; an unnormalized quaternion still works
    f = planar_fix((0, 0), (0, 0, 2 * math.sin(0.2), 2 * math.cos(0.2)), [0.0] * 36,
                   0.005, 0.01)
    assert np.allclose(f.cov, np.eye(2) * 0.005 ** 2) and f.heading_var == pytest.approx(1e-4)
    assert f.heading == pytest.approx(0.4)
    # a rank-one covariance is lifted only along its null direction
    rank_one = np.zeros((6, 6))
    rank_one[:2, :2] = 1e-2
    f = planar_fix((0, 0), (0, 0, 0, 1), rank_one.reshape(36), 0.005, 0.01)
    assert np.linalg.eigvalsh(f.cov) == pytest.approx([0.005 ** 2, 2e-2])
    with pytest.raises(ValueError, match='negative'):
        planar_fix((0, 0), (0, 0, 0, 1), [-1.0] + [0.0] * 35, 0.005, 0.01)
    with pytest.raises(ValueError, match='non-finite'):
        planar_fix((float('nan'), 0), (0, 0, 0, 1), [0.0] * 36, 0.005, 0.01)


def test_a_pose_stamped_before_the_latest_taken_is_ignored(tmp_path, monkeypatch):
    from nav_msgs.msg import Odometry
    from rosproc import rclpy_in_process
    from wasser_sim.bridge_node import BridgeNode
    robots = tmp_path / 'robots.yaml'
    robots.write_text(yaml.safe_dump(minimal()))

    def odom(sec, x):
        msg = Odometry()
        msg.header.stamp.sec, msg.header.frame_id = sec, 'map'
        msg.pose.pose.position.x, msg.pose.pose.orientation.w = x, 1.0
        return msg
    with rclpy_in_process(monkeypatch, ['--ros-args', '-p', f'robots_file:={robots}']):
        bridge = BridgeNode()
        try:
            taken = []
            # Reordered on the way (9 after 10), repeated (10 again), then newer ones; a
            # source without stamps (0) is taken as it comes.
            for sec, x in ((10, 1.0), (9, 0.9), (10, 1.0), (11, 1.1), (0, 1.2), (0, 1.3),
                           (10, 1.0), (12, 1.4)):
                bridge._on_localization(0, odom(sec, x))
                taken.append(bridge.localization[0][0].x)
            assert taken == [1.0, 1.0, 1.0, 1.1, 1.2, 1.3, 1.3, 1.4]
            assert bridge.rejected[0] == 3
            # The source restarted its clock: once the latest taken is stale (older than
            # localization_timeout), an older stamp is taken.
            later = time.monotonic() + 2 * bridge.config.localization_timeout
            monkeypatch.setattr(time, 'monotonic', lambda: later)
            bridge._on_localization(0, odom(3, 2.0))
            assert bridge.localization[0][0].x == 2.0 and bridge.rejected[0] == 3
        finally:
            bridge.destroy_node()


def test_detections_from_positions_match_a_brute_force_sensor():
    rng = np.random.default_rng(5)
    p = rng.uniform(-1.5, 1.5, (9, 2))
    p[4] = np.nan                              # robot 4 not localized
    det = detections_from_positions(p, 1.2)
    for i in range(9):
        want = [j for j in range(9) if j != i and i != 4 and j != 4
                and math.dist(p[i], p[j]) <= 1.2]
        ids, ranges = det[i]
        assert ids == want                      # ascending, as the agents need
        assert ranges == pytest.approx([math.dist(p[i], p[j]) for j in want])
    on_edge = detections_from_positions([[0, 0], [1.2, 0], [2.5, 0]], 1.2)
    assert on_edge[0][0] == [1] and on_edge[1][0] == [0] and on_edge[2][0] == []


def test_sorted_detections_cleans_an_external_sensor():
    assert sorted_detections(1, [3, 0, 1, 7, 0], [0.3, 0.5, 0.0, 0.9, 0.6], 4) == \
        ([0, 3], [0.5, 0.3])
    assert sorted_detections(0, [2, 1], [], 3) == ([1, 2], [])
    with pytest.raises(ValueError):
        sorted_detections(0, [2, 1], [0.4], 3)


def test_start_warnings_name_what_breaks_the_assumptions():
    s = load_scenario(n_robots=3)
    sep = initial_separation(s)
    assert start_warnings([[0, 0], [0.8, 0], [0, 0.8]], s) == []
    out = start_warnings([[0, 0], [sep / 2, 0], [3.0, 0.0]], s)
    assert any('robots 0 and 1' in t for t in out)
    assert any('robot 2' in t and 'outside the arena' in t for t in out)
    assert any('not connected' in t and '[2]' in t for t in out)


# ------------------------------------------------------------------ system: helpers

#: Rate of the bridge in the system tests [Hz] (a modest one: two shared cores).
RATE = 20.0
#: The fake fleet's true poses, recorded to judge whether the robots stood still.
FLEET_TRUTH = [f'/tb3_{i}/ground_truth' for i in range(4)]
WATCHDOG = 0.5
#: In the rendezvous, robot 2's on-board sensor falls silent this long after the first
#: moving command [s].
SENSOR_FOR_S = 6.0
#: Slack for DDS, the recorder and a loaded machine on top of a period [s].
SLACK = 0.5


def fleet_files(tmp_path, poses, loc_types=None, cmd_types=None, estop_file='',
                ground_truth=True, detections_for=(), localization_every=None,
                detections_for_s=math.inf, localization_for_s=None, detections_every=1,
                latched=()):
    """A robots file for the fake fleet and the fleet's command line.

    With ``ground_truth`` the bridge records the fleet's true poses as ground truth
    (else the localization); robots in ``detections_for`` use the fleet's on-board
    range sensor (every ``detections_every`` of the fleet's ticks) instead of the
    bridge's computed detections, for ``detections_for_s`` after the first moving
    command; robot i's localization comes every
    ``localization_every[i]`` of the fleet's ticks (default every one), and stops
    ``localization_for_s[i]`` after the first moving command (default never). Robots in
    ``latched`` are localized as by AMCL: a transient-local publisher that publishes
    at the start, then only after moving.
    """
    n = len(poses)
    loc_types = loc_types or ['odometry'] * n
    cmd_types = cmd_types or ['twist'] * n
    robots = {}
    for i in range(n):
        robots[i] = {
            'localization_topic': f'/tb3_{i}/odom' if loc_types[i] == 'odometry'
            else f'/tb3_{i}/amcl_pose',
            'localization_type': loc_types[i],
            'command_topic': f'/tb3_{i}/cmd_vel', 'command_type': cmd_types[i]}
        if ground_truth:
            robots[i].update(ground_truth_topic=f'/tb3_{i}/ground_truth',
                             ground_truth_type='odometry')
        if i in detections_for:
            robots[i]['detections_topic'] = f'/tb3_{i}/detections'
    robots_file = tmp_path / 'robots.yaml'
    robots_file.write_text(yaml.safe_dump({
        'sensing_range': 1.2, 'v_max': 0.2, 'omega_max': 3.6, 'watchdog_timeout': WATCHDOG,
        'rate': RATE, 'frame': 'map', 'robots': robots}))
    params = tmp_path / 'fleet.params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        'initial_poses': [float(v) for pose in poses for v in pose],
        'localization_types': loc_types, 'command_types': cmd_types,
        'noise': 0.02, 'rate': 40.0, 'frame': 'map', 'seed': 1,
        'estop_file': str(estop_file), 'detections_for': list(detections_for) or [-1],
        'localization_every': list(localization_every or [1] * n),
        'detections_for_s': float(detections_for_s), 'detections_every': detections_every,
        'latched': list(latched) or [-1],
        'localization_for_s': [float(t) for t in localization_for_s or [math.inf] * n],
        'sensing_range': 1.2}}}))
    argv = [sys.executable, str(FLEET), '--ros-args', '--params-file', str(params)]
    return robots_file, [('fleet', argv)]


def commands(bag, i):
    """(log time [ns], v, omega) of every command robot i's base received."""
    out = []
    for m in bag.topic_messages(f'/tb3_{i}/cmd_vel'):
        t = m.msg.twist if hasattr(m.msg, 'twist') else m.msg
        out.append((m.log_time_ns, t.linear.x, t.angular.z))
    return out


def true_positions(bag, i):
    """(log time [ns], x, y) of robot i's true pose, as the fake fleet published it."""
    return [(m.log_time_ns, m.msg.pose.pose.position.x, m.msg.pose.pose.position.y)
            for m in bag.topic_messages(f'/tb3_{i}/ground_truth')]


def wait_for_log(group, managed, text, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in group.log_tail(managed, lines=100_000):
            return
        dead = group.dead()
        if dead or (managed.popen.poll() is not None):
            break
        time.sleep(0.1)
    logs = '\n'.join(f'--- {m.name} ---\n{group.log_tail(m, 15)}' for m in group.procs)
    pytest.fail(f'{managed.name} did not log {text!r} within {timeout} s\n{logs}')


def start_team(group, tmp_path, poses, duration_s, **fleet):
    robots_file, extra = fleet_files(tmp_path, poses, **fleet)
    scenario = load_scenario(n_robots=len(poses), seed=2)
    run = prepare_bridge_run(scenario, str(robots_file), str(tmp_path / 'run'),
                             duration_s=duration_s, record_topics=FLEET_TRUTH[:len(poses)])
    procs = start_bridge_team(group, run, extra_processes=extra, start_timeout=60.0)
    wait_for_log(group, procs['bridge'], 'team connected', 90)
    return run, procs


def stop_recorder(group, procs):
    """End the bridge, then the rest, the recorder last so that it records the last commands."""
    group.stop(procs['bridge'])
    for name, m in procs.items():
        if name not in ('recorder', 'bridge'):
            group.stop(m)
    time.sleep(0.5)
    group.stop(procs['recorder'])


# Three robots on a triangle (each pair within R_s, well apart), heading away from
# each other so that they must turn and drive for a few seconds to meet.
TRIANGLE = [[-0.5, -0.3, math.pi], [0.5, -0.3, 0.0], [0.0, 0.5, math.pi / 2]]


# ------------------------------------------------------------------ system tests


@pytest.mark.timeout(120)
def test_a_bad_robots_file_stops_the_run_before_and_the_bridge_naming_the_field(tmp_path):
    data = minimal()
    data['robots'][1]['command_type'] = 'ackermann'
    robots_file = tmp_path / 'robots.yaml'
    robots_file.write_text(yaml.safe_dump(data))
    with pytest.raises(BridgeConfigError, match='robots.1.command_type'):
        run_bridge_team(load_scenario(), str(robots_file), str(tmp_path / 'run'),
                        duration_s=5.0, progress=False)
    assert not (tmp_path / 'run').exists()        # nothing written, nothing started
    with ros_processes(tmp_path) as group:
        bridge = group.python('bridge', 'wasser_sim.bridge_node', '-p',
                              f'robots_file:={robots_file}', expected_exit=True)
        rc = bridge.popen.wait(timeout=60)
        log = group.log_tail(bridge)
    assert rc == 2 and 'robots.1.command_type' in log, log


@pytest.mark.timeout(120)
def test_a_robot_that_never_reports_fails_the_run_saying_what_is_missing(tmp_path):
    robots_file, _ = fleet_files(tmp_path, [[0.0, 0.0, 0.0]])    # ... but no fleet started
    with pytest.raises(RunError) as err:
        run_bridge_team(load_scenario(n_robots=1), str(robots_file), str(tmp_path / 'run'),
                        duration_s=5.0, record=False, progress=False, start_timeout=3.0)
    text = str(err.value)
    assert 'exited with 2' in text and 'team not connected' in text, text
    assert 'robot 0: no localization on /tb3_0/odom' in text, text
    assert 'nothing subscribes to /tb3_0/cmd_vel' in text, text


@pytest.mark.timeout(240)
def test_four_robots_rendezvous_through_the_bridge(tmp_path):
    poses = [[-0.5, -0.35, 0.3], [0.5, -0.35, 2.0], [0.5, 0.35, -2.5], [-0.5, 0.35, -0.8]]
    # Robot 1's localization comes at 4 Hz (every 10th of the fleet's 40 Hz ticks), as
    # from AMCL: slower than the bridge's 20 Hz.
    robots_file, extra = fleet_files(tmp_path, poses,
                                     loc_types=['odometry'] * 3 + ['pose_with_covariance'],
                                     cmd_types=['twist'] * 3 + ['twist_stamped'],
                                     detections_for=(2,), localization_every=[1, 10, 1, 1],
                                     detections_for_s=SENSOR_FOR_S, detections_every=4)
    scenario = load_scenario(n_robots=4, seed=1)
    t0 = time.monotonic()
    result = run_bridge_team(scenario, str(robots_file), str(tmp_path / 'run'),
                             duration_s=15.0, progress=False, extra_processes=extra)
    wall = time.monotonic() - t0
    score = score_bag(result.bag)
    assert score['steps'] == int(15.0 * RATE) and not score['partial'], score
    assert score['n_robots'] == 4 and score['dt'] == pytest.approx(1 / RATE)
    assert score['collisions'] == 0 and score['components_final'] == 1, score
    assert score['hcost_final'] < 0.5 * score['hcost_initial'], score
    assert score['disagreement_all_pairs_final'] < 0.5 * \
        _disagreement(result.bag, first=True), score
    # The scenario stored in the bag is the one the agents ran with.
    bag = read_bag(result.bag)
    assert bag.scenario['n_robots'] == 4 and bag.scenario['steps'] == 300
    # Robot 2's detections came from its on-board sensor, re-sorted; all are ascending.
    # (10 Hz for SENSOR_FOR_S: 60, fewer when a loaded machine slows the fleet's timer)
    assert len(bag.topic_messages('/tb3_2/detections')) > 0.25 * SENSOR_FOR_S * 10
    for i in range(4):
        dets = bag.topic_messages(f'/robot_{i}/detections')
        assert [d.msg.step for d in dets] == list(range(300))
        assert all(list(d.msg.ids) == sorted(d.msg.ids) and i not in d.msg.ids for d in dets)
    assert any(len(d.msg.ids) >= 2 for d in bag.topic_messages('/robot_2/detections'))
    # Its sensor (10 Hz, the bridge 20 Hz) fell silent SENSOR_FOR_S into the run: from
    # detections_timeout on the bridge sent the detections it computes (the robots still
    # within R_s, no ranges), stamped with their step; the sensor's went out stamped
    # with the step they first went out in, each twice or so.
    dets = [d.msg for d in bag.topic_messages('/robot_2/detections')]
    early = dets[:int(0.5 * SENSOR_FOR_S * RATE)]
    sensed = [d for d in early if len(d.ranges)]     # (a stalled fleet: computed ones)
    assert len(sensed) >= 0.8 * len(early)
    assert all(len(d.ranges) == len(d.ids) for d in sensed)
    ages = [d.step * round(1e9 / RATE) - stamp_ns(d.header.stamp) for d in sensed]
    assert min(ages) == 0 and max(ages) > 0 and len({stamp_ns(d.header.stamp)
                                                     for d in sensed}) < 0.8 * len(sensed)
    assert all(len(d.ids) and not len(d.ranges) and
               stamp_ns(d.header.stamp) == d.step * round(1e9 / RATE)
               for d in dets[-int(3 * RATE):])
    assert 'no detections on /tb3_2/detections' in \
        (pathlib.Path(result.out_dir) / 'logs' / 'bridge.log').read_text()
    # Each of robot 1's localizations went out as several fixes of one stamp (the step
    # it first went out in); its agent fused each once and held the copies (predicted
    # through them), where the others' came fresh every step.
    for i in range(4):
        stamps = [stamp_ns(m.msg.header.stamp) for m in bag.topic_messages(f'/robot_{i}/fix')]
        assert stamps == sorted(stamps) and len(stamps) > 200, i
        copies = len(stamps) - len(set(stamps))
        if i == 1:
            assert copies > 0.6 * len(stamps), copies
            log = (pathlib.Path(result.out_dir) / 'logs' / 'robot_1.log').read_text()
            held = re.findall(r'(\d+) re-sent fixes held', log)
            # (the recorder's count and the agent's may differ by a few at either end)
            assert held and abs(int(held[-1]) - copies) <= 3 + 0.1 * copies, \
                (held, copies, log[-2000:])
        else:       # (a fleet slowed by a loaded machine re-sends one now and then)
            assert copies < 0.5 * len(stamps), (i, copies)
    # frame: map (the README's) reached every node: no fix was refused for its frame.
    # (Under load robot 2's range gate refused 2 honest beliefs once: the bridge stamps
    # its sensor's latest ranges and the latest localizations with one step's time,
    # though they may come from different ticks of the fleet. Counted apart.)
    for i in range(4):
        status = bag.topic_messages(f'/robot_{i}/safety_status')[-1].msg
        assert status.rejected_messages - status.rejected_range_mismatch == 0, status
        assert status.rejected_range_mismatch <= (10 if i == 2 else 0), status
        assert {b.msg.header.frame_id for b in bag.topic_messages(f'/robot_{i}/belief')} \
            == {'map'}
    for i in range(4):
        cmds = commands(bag, i)
        assert any(abs(v) > 0.01 for _, v, _ in cmds), f'robot {i} never commanded'
        assert max(abs(v) for _, v, _ in cmds) <= 0.2 + 1e-12
        assert cmds[-1][1:] == (0.0, 0.0), f'robot {i} not left at zero'
    print(f'bridge rendezvous: {wall:.1f} s wall, converged {score["converged"]}, '
          f'hcost {score["hcost_initial"]:.3f} -> {score["hcost_final"]:.3f}')


def _disagreement(bag_path, first):
    from wasser_eval.metrics import disagreement_all_pairs
    from wasser_eval.run_data import from_bag
    P = from_bag(bag_path).positions
    return float(disagreement_all_pairs(P[0 if first else -1]))


@pytest.mark.timeout(240)
def test_a_latched_localization_that_publishes_only_after_motion_starts_the_run(tmp_path):
    # Robot 0 as AMCL localizes it: its one pose at the start is out before the bridge
    # subscribes, and it publishes again only once the robot has moved.
    with ros_processes(tmp_path) as group:
        run, procs = start_team(group, tmp_path, TRIANGLE, duration_s=60.0, latched=[0],
                                loc_types=['pose_with_covariance', 'odometry', 'odometry'])
        time.sleep(3.0)
        bridge_log = group.log_tail(procs['bridge'], lines=100_000)
        stop_recorder(group, procs)
    assert 'robot 0: /tb3_0/amcl_pose is latched' in bridge_log, bridge_log[-3000:]
    bag = read_bag(run.bag)
    assert any(abs(v) > 0.01 for _, v, _ in commands(bag, 0)), 'robot 0 never commanded'
    path = np.asarray([(x, y) for _, x, y in true_positions(bag, 0)])
    assert np.hypot(*(path[-1] - path[0])) > 0.05, 'robot 0 did not move'
    assert len(bag.topic_messages('/tb3_0/amcl_pose')) >= 2     # it updated as it moved


@pytest.mark.timeout(240)
def test_a_robot_whose_localization_stops_is_still_detected_where_it_was(tmp_path):
    lost_after = 2.0
    with ros_processes(tmp_path) as group:
        run, procs = start_team(group, tmp_path, TRIANGLE, duration_s=60.0,
                                localization_for_s=[math.inf, lost_after, math.inf])
        # Its localization stops, goes stale after localization_timeout (1 s); its agent
        # gets no fix and falls silent; then a few seconds of the others going on.
        wait_for_log(group, procs['bridge'], 'robot 1: no localization', 30)
        time.sleep(3.0)
        stop_recorder(group, procs)
    bag = read_bag(run.bag)
    fixes = bag.topic_messages('/robot_1/fix')
    dets = {i: bag.topic_messages(f'/robot_{i}/detections') for i in (0, 2)}
    late = [d for i in (0, 2) for d in dets[i] if d.log_time_ns > fixes[-1].log_time_ns + 2e9]
    assert len(late) >= 2 * RATE, 'the run did not go on after robot 1 was lost'
    # Detected where it was last localized (the TRIANGLE stays within R_s), so the
    # others keep it clear of as a silent neighbour, not as if it were gone.
    assert all(1 in d.msg.ids for d in late)
    assert score_bag(run.bag)['collisions'] == 0


@pytest.mark.timeout(240)
def test_watchdog_stops_the_robot_of_a_killed_agent(tmp_path):
    with ros_processes(tmp_path) as group:
        run, procs = start_team(group, tmp_path, TRIANGLE, duration_s=60.0)
        time.sleep(2.5)
        victim = procs['robot_1']
        os.kill(victim.pid, signal.SIGKILL)
        victim.popen.wait(timeout=10)
        t_kill = time.time_ns()
        time.sleep(3.0)
        bridge_log = group.log_tail(procs['bridge'], lines=100_000)
        stop_recorder(group, procs)
    trip = re.search(r'\[(\d+)\.(\d+)\] \[[^]]*\]: robot 1: no command from its agent',
                     bridge_log)
    assert trip, bridge_log
    bag = read_bag(run.bag)
    agent = [m.log_time_ns for m in bag.topic_messages('/robot_1/cmd_vel')]
    # The recorder's clock: a command in flight at the kill may reach it just after.
    assert agent and agent[-1] <= t_kill + 0.5e9
    t_last = agent[-1]
    cmds = commands(bag, 1)
    assert any(abs(v) > 0.01 for t, v, _ in cmds if t <= t_last), 'robot 1 never moved'
    after = [(t, v, w) for t, v, w in cmds if t > t_last]
    assert after, 'no command reached robot 1 after its agent died'
    # The bridge commands zero within the watchdog timeout of the agent's death (plus a
    # period and slack), by its own log's clock: the recorder's receipt times lag on a
    # loaded machine (zeros sent 20 times a second once came in one burst 1.08 s late).
    t_trip = int(trip.group(1)) * 1_000_000_000 + int(trip.group(2))
    assert (t_trip - t_kill) * 1e-9 <= WATCHDOG + 1 / RATE + SLACK, (t_trip - t_kill) * 1e-9
    # The base got zeros from then on, every period.
    zeros = [t for t, v, w in after if v == 0.0 and w == 0.0]
    assert zeros and all(v == 0.0 and w == 0.0 for t, v, w in after if t >= zeros[0])
    assert len(zeros) >= RATE
    # The base obeyed: robot 1 stood still; the others kept being commanded.
    still = [(x, y) for t, x, y in true_positions(bag, 1) if t > zeros[0] + 0.2e9]
    assert np.ptp(np.asarray(still), axis=0).max() < 2e-3
    for i in (0, 2):
        assert any(t > t_kill and abs(v) + abs(w) > 0 for t, v, w in commands(bag, i))


@pytest.mark.timeout(240)
def test_estop_stops_every_robot_until_released_and_shutdown_leaves_them_at_zero(tmp_path):
    estop = tmp_path / 'estop'
    with ros_processes(tmp_path, grace_s=8.0) as group:
        run, procs = start_team(group, tmp_path, TRIANGLE, duration_s=60.0, estop_file=estop,
                                ground_truth=False)
        time.sleep(1.5)
        estop.write_text('true')
        t_on = time.time_ns()
        time.sleep(2.5)
        estop.write_text('false')
        t_off = time.time_ns()
        time.sleep(2.5)
        t_term = time.time_ns()
        group.stop(procs['bridge'])             # SIGTERM: the bridge stops every robot
        bridge_rc = procs['bridge'].popen.returncode
        bridge_log = group.log_tail(procs['bridge'], lines=100_000)
        stop_recorder(group, procs)
    assert 'e-stop engaged' in bridge_log and 'e-stop released' in bridge_log, bridge_log
    assert 'stopping on signal' in bridge_log and 'zero sent to every robot' in bridge_log, \
        bridge_log
    # 130, unless Fast DDS's participant teardown hung past the grace period (launch.py)
    assert bridge_rc in (130, -signal.SIGKILL), bridge_rc
    bag = read_bag(run.bag)
    window = (t_on + int(SLACK * 1e9) + int(0.1e9), t_off)
    for i in range(3):
        cmds = commands(bag, i)
        during = [(v, w) for t, v, w in cmds if window[0] <= t <= window[1]]
        # latched: one true, no further message, and every period a zero
        assert len(during) >= RATE, len(during)
        assert all(c == (0.0, 0.0) for c in during), f'robot {i} moved under the e-stop'
        resumed = [(v, w) for t, v, w in cmds if t_off + 1e9 <= t <= t_term - 0.2e9]
        assert any(abs(v) + abs(w) > 1e-3 for v, w in resumed), f'robot {i} did not resume'
        assert cmds[-1][1:] == (0.0, 0.0) and cmds[-1][0] >= t_term, \
            f'robot {i} not commanded zero on shutdown'
        still = [(x, y) for t, x, y in true_positions(bag, i) if window[0] + 0.2e9 <= t
                 <= window[1]]
        assert np.ptp(np.asarray(still), axis=0).max() < 2e-3
        # The agents followed the bridge's latched e-stop state: zero while held (their
        # EKFs predicting the robots still), moving again after.
        agent = [(m.log_time_ns, m.msg.linear.x, m.msg.angular.z)
                 for m in bag.topic_messages(f'/robot_{i}/cmd_vel')]
        assert all(v == w == 0.0 for t, v, w in agent if window[0] <= t <= window[1])
        assert any(abs(v) + abs(w) > 1e-3 for t, v, w in agent if t_off + 1e9 <= t)
    # Without a true-pose source the bridge records the localization as ground truth:
    # the stopped run still reads and scores (as a partial run).
    score = score_bag(run.bag)
    assert score['partial'] and score['steps'] >= 4 * RATE and score['collisions'] == 0


@pytest.mark.timeout(240)
def test_timeout_stops_a_bridge_run_with_every_robot_at_zero_and_nothing_left(tmp_path):
    """`timeout` forwards SIGTERM to `wasser run --backend bridge`: the bridge sends every
    robot zero, the bag is finished, and no process of the run is left behind."""
    import subprocess
    robots_file, extra = fleet_files(tmp_path, TRIANGLE, ground_truth=False)
    out = tmp_path / 'run'
    with ros_processes(tmp_path) as group:
        domain = group.env['ROS_DOMAIN_ID']
        fleet = group.start(*extra[0])
        proc = subprocess.Popen(
            ['timeout', '600', str(ROOT / 'scripts' / 'wasser'), 'run', '--backend', 'bridge',
             '--robots-file', str(robots_file), '--duration', '300', '--domain-id', domain,
             '--out', str(out)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
            start_new_session=True)
        try:
            log = out / 'logs' / 'bridge.log'
            deadline = time.monotonic() + 120
            while b'step 1' not in (log.read_bytes() if log.exists() else b''):
                assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
                assert time.monotonic() < deadline, 'the bridge run never stepped'
                time.sleep(0.1)
            os.kill(proc.pid, signal.SIGTERM)       # to timeout, which passes it on
            rc = proc.wait(timeout=120)
            err = proc.stderr.read().decode()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        assert fleet.popen.poll() is None           # the robots' side is not the run's
        left = [pid for pid in _pids_naming(str(out))]
    assert rc == 143, err[-3000:]
    assert left == [], left
    assert (out / 'bag' / 'metadata.yaml').exists()
    bag = read_bag(str(out / 'bag'))
    for i in range(len(TRIANGLE)):
        cmds = commands(bag, i)
        assert any(abs(v) > 0.0 for _, v, _ in cmds), f'robot {i} never commanded'
        assert cmds[-1][1:] == (0.0, 0.0), f'robot {i} not left at zero'


def _pids_naming(token: str):
    """Live processes with ``token`` in an argument (a run's folder)."""
    return [pid for pid, cmd in live_processes()
            if any(token.encode() in part for part in cmd[1:])]
