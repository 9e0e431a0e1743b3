"""An agent in process: a lockstep agent checks the stamps of what it receives against
its steps' stamps, needing no /clock (wasser run starts it with use_sim_time:=false);
bytes that do not read as their message are rejected, not a crash (the simulator
counts the statuses it drops so)."""
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped

from wasser_agent.agent_node import AgentNode
from wasser_agent.stamps import time_msg
from rclpy.serialization import serialize_message
from wasser_msgs.msg import Belief, Detections, SafetyStatus
from wasser_sim import sim_node
from rosproc import rclpy_in_process

S = 1_000_000_000


def _fix(frame, stamp):
    fix = PoseWithCovarianceStamped()
    fix.header.stamp, fix.header.frame_id = time_msg(stamp), frame
    fix.pose.pose.orientation.w = 1.0
    cov = [0.0] * 36
    cov[0] = cov[7] = cov[35] = 1e-4
    fix.pose.covariance = cov
    return fix


def _belief(frame, robot, stamp, step):
    b = Belief()
    b.header.stamp, b.header.frame_id = time_msg(stamp), frame
    b.robot_id, b.step = robot, step
    b.x = b.fix_x = 0.5
    b.covariance = b.fix_covariance = [1e-4, 0.0, 0.0, 1e-4]
    b.heading_variance = 1e-3
    b.meeting_point = [0.0, 0.0]
    return b


def _detections(frame, stamp, step):
    det = Detections()
    det.header.stamp, det.header.frame_id = time_msg(stamp), frame
    det.robot_id, det.step = 0, step
    return det


@pytest.fixture
def node(monkeypatch):
    """A lockstep agent (robot 0, default parameters) in this process, never spun, on a
    private loopback domain."""
    with rclpy_in_process(monkeypatch):
        agent = AgentNode(robot_id=0, namespace='/robot_0')
        try:
            yield agent
        finally:
            agent.destroy_node()


def test_a_lockstep_agent_checks_belief_stamps_against_the_steps_it_began(node):
    frame, dt = node.frame_id, round(node.config.dt * S)
    assert node.lockstep and node.now_ns() == 0
    # Before a step, no stamp is in the future (as before a simulator's first /clock).
    node._receive_belief(1, _belief(frame, 1, 50 * S, 0))
    assert node.rejected == 0
    # A fix alone does not move the clock; with its step's detections it does, to
    # one period past their stamp (a teammate's next belief may come first).
    node._on_fix(_fix(frame, 100 * S))
    assert node.now_ns() == 0
    node._on_detections(_detections(frame, 100 * S, 1))
    assert node.now_ns() == 100 * S + dt
    # The node's own clock (wall time here) is far ahead: it is not what counts.
    assert node.get_clock().now().nanoseconds > 1000 * S
    node._receive_belief(1, _belief(frame, 1, 102 * S, 2))
    assert node.rejected_by == {'stamp in the future': 1}
    node._receive_belief(1, _belief(frame, 1, 100 * S + S // 2, 2))
    assert node.rejected == 1 and node._latest[1][0] == 100 * S + S // 2
    # A spoofed fix far ahead, without its detections, leaves the clock where it is.
    node._on_fix(_fix(frame, 500 * S))
    assert node.now_ns() == 100 * S + dt


def test_bytes_that_do_not_read_as_their_message_are_rejected(node):
    from rclpy.serialization import serialize_message
    on_fix, on_detections, on_belief = (sub.callback for sub in node._inputs[:3])
    good = bytes(serialize_message(_fix(node.frame_id, 5 * S)))
    on_fix(good[:40])                                   # truncated
    on_detections(b'\x00\x01\x00\x00')                  # a header, nothing else
    bad_text = bytearray(serialize_message(_belief(node.frame_id, 1, 5 * S, 0)))
    bad_text[16:18] = b'\xff\xfe'                        # the frame id, not UTF-8
    on_belief(bytes(bad_text))
    on_fix(b'\x00\x07\x00\x00' + bytes(10))             # no CDR encapsulation
    assert node.rejected_by == {
        'malformed PoseWithCovarianceStamped (error)': 1,
        'malformed Detections (error)': 1,
        'malformed Belief (UnicodeDecodeError)': 1,
        'malformed PoseWithCovarianceStamped (RMWError)': 1}, node.rejected_by
    on_fix(good)                                        # and the next good one is used
    assert 5 * S in node._fixes


def test_relayed_rows_checked_one_by_one_are_those_checked_in_columns(node, monkeypatch):
    """A small TeamBeliefs is taken row by row (floats), a large one in columns (numpy):
    the same beliefs kept, bit for bit, and the same rejections, with a fault of every
    kind the checks name among the rows."""
    import math

    import numpy as np

    import wasser_agent.agent_node as agent_node
    from wasser_agent.agent_node import _READ
    from wasser_agent.belief_relay_node import _TEAM, team_beliefs_fields
    from wasser_msgs.msg import TeamBeliefs
    rng = np.random.default_rng(5)
    frame = node.frame_id
    faults = ['frame', 'x', 'heading', 'meeting', 'asymmetric', 'not pd', 'gate', 'lifted',
              'big id', 'future', 'old', None, None, None]
    columns = AgentNode(robot_id=0, namespace='/robot_0_columns')
    try:
        agents = {'rows': node, 'columns': columns}
        for agent in agents.values():
            agent._on_fix(_fix(frame, 100 * S))
            agent._on_detections(_detections(frame, 100 * S, 1))
        for step in range(1, 30):
            beliefs = []
            for rid in range(len(faults)):
                fault = faults[rng.integers(len(faults))]
                b = _belief(frame, rid, 100 * S + step * 1000, step)
                b.x, b.y, b.fix_x, b.fix_y = (float(v) for v in rng.normal(0.0, 0.5, 4))
                b.heading = float(rng.uniform(-3, 3))
                b.meeting_point = [float(v) for v in rng.normal(0.0, 0.5, 2)]
                a = 10.0 ** rng.uniform(-5.5, -2.5, 2)
                off = float(rng.uniform(-0.9, 0.9) * math.sqrt(a[0] * a[1]))
                b.covariance = [float(a[0]), off, off, float(a[1])]
                if fault == 'frame':
                    b.header.frame_id = 'odom'
                elif fault == 'x':
                    b.x = math.nan
                elif fault == 'heading':
                    b.heading = math.inf
                elif fault == 'meeting':
                    b.meeting_point = [0.0, math.nan]
                elif fault == 'asymmetric':
                    b.covariance = [1e-4, 1e-3, 0.0, 1e-4]
                elif fault == 'not pd':
                    b.fix_covariance = [1e-4, 2e-4, 2e-4, 1e-4]
                elif fault == 'gate':
                    b.covariance = [1e-12, 0.0, 0.0, 1e-4]
                elif fault == 'lifted':
                    b.covariance = [1e-7, 0.0, 0.0, 1e-4]
                elif fault == 'big id':
                    b.robot_id = 40
                elif fault == 'future':
                    b.header.stamp = time_msg(900 * S)
                elif fault == 'old':
                    b.header.stamp = time_msg(50 * S)
                beliefs.append(b)
            raw = _TEAM.pack_fields(team_beliefs_fields(step, beliefs))
            for name, agent in agents.items():
                monkeypatch.setattr(agent_node, 'ROWS_ONE_BY_ONE', 16 if name == 'rows' else 0)
                agent._on_team_beliefs(_READ[TeamBeliefs].message(raw))
        kept, seen = ({j: agent._latest[j] for j in sorted(agent._latest)} for agent in
                      (node, columns))
        assert node.rejected_by == columns.rejected_by
        assert len(node.rejected_by) >= 9, node.rejected_by
        assert sorted(kept) == sorted(seen) == list(range(1, node.config.n_robots))
        for j in kept:
            (stamp, step, a), (stamp2, step2, b) = kept[j], seen[j]
            assert (stamp, step, a.clamped, a.heading) == (stamp2, step2, b.clamped, b.heading)
            for x, y in zip(a, b):
                assert np.array_equal(x, y), j
            # The floats the range gate and the edge arrays read are the arrays' own.
            values = np.concatenate([a.mean, a.cov.ravel(), a.fix, a.fix_cov.ravel(),
                                     [a.heading], a.meeting]).tolist()
            assert list(a.flat) == values and {type(v) for v in a.flat} == {float}, j
        assert any(b.clamped for _, _, b in kept.values())
    finally:
        columns.destroy_node()


def test_the_simulator_drops_statuses_that_do_not_read_and_counts_them(monkeypatch):
    msg = SafetyStatus()
    msg.step, msg.linear_velocity = 7, 0.1
    good = serialize_message(msg)
    with rclpy_in_process(monkeypatch):
        sim = sim_node.SimulatorNode()
        try:
            taken = []
            for raw in (b'', b'\x00\x01\x00\x00', good[:10]):
                sim._read(sim_node._STATUS, raw, 1, lambda *a: taken.append(a))
            assert sim.malformed == 3 and not taken
            sim._read(sim_node._STATUS, good, 1, lambda *a: taken.append(a))
            assert sim.malformed == 3 and [t[:3] for t in taken] == [(1, 7, 0.1)]
        finally:
            sim.destroy_node()
