"""An agent in process: a lockstep agent checks the stamps of what it receives against
its steps' stamps, needing no /clock (wasser run starts it with use_sim_time:=false);
bytes that do not read as their message are rejected, not a crash."""
import pytest
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped

from wasser_agent.agent_node import AgentNode
from wasser_agent.stamps import time_msg
from wasser_msgs.msg import Belief, Detections
from wasser_sim.launch import DomainReservation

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
    reservation = DomainReservation()
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    rclpy.init(domain_id=reservation.domain_id)
    agent = None
    try:
        agent = AgentNode(robot_id=0, namespace='/robot_0')
        yield agent
    finally:
        if agent is not None:
            agent.destroy_node()
        rclpy.shutdown()
        reservation.release()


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
