"""A lockstep agent checks the stamps of what it receives against its fixes' stamps:
it needs no /clock (wasser run starts it with use_sim_time:=false)."""
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped

from wasser_agent.agent_node import AgentNode
from wasser_agent.stamps import time_msg
from wasser_msgs.msg import Belief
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


def test_a_lockstep_agent_checks_belief_stamps_against_its_latest_fix(monkeypatch):
    reservation = DomainReservation()
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    rclpy.init(domain_id=reservation.domain_id)
    node = None
    try:
        node = AgentNode(robot_id=0, namespace='/robot_0')
        frame = node.frame_id
        assert node.lockstep and node.now_ns() == 0
        # Before a fix, no stamp is in the future (as before a simulator's first /clock).
        node._receive_belief(1, _belief(frame, 1, 50 * S, 0))
        assert node.rejected == 0
        node._on_fix(_fix(frame, 100 * S))
        assert node.now_ns() == 100 * S
        # The node's own clock (wall time here) is far ahead: it is not what counts.
        assert node.get_clock().now().nanoseconds > 1000 * S
        node._receive_belief(1, _belief(frame, 1, 102 * S, 1))
        assert node.rejected_by == {'stamp in the future': 1}
        node._receive_belief(1, _belief(frame, 1, 100 * S + S // 2, 1))
        assert node.rejected == 1 and node._latest[1][0] == 100 * S + S // 2
        # An older fix does not turn the clock back.
        node._on_fix(_fix(frame, 99 * S))
        assert node.now_ns() == 100 * S
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.shutdown()
        reservation.release()
