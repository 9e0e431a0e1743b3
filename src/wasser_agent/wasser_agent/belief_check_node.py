"""Check that Belief messages cross DDS intact between two processes.

Run one process with ``role:=talk`` and one with ``role:=listen`` under the
same ROS_DOMAIN_ID: the talker publishes ``count`` beliefs with known values on
``belief``; the listener checks each against the same formula and exits 0 when
it has received ``count`` matching messages (1 on a mismatch or a timeout).
It is the first thing to run when a new machine or network joins a team.
"""
import math
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from wasser_msgs.msg import Belief


def expected_belief(robot_id: int, step: int) -> Belief:
    """Return the belief the talker sends at ``step`` (a deterministic test pattern)."""
    msg = Belief()
    msg.header.frame_id = 'map'
    msg.robot_id = robot_id
    msg.step = step
    msg.x = 0.1 * step + 1.0 / 3.0
    msg.y = -0.05 * step + math.pi
    msg.covariance = [0.01 + 1e-4 * step, 0.002, 0.002, 0.02]
    msg.heading = math.atan2(math.sin(step), math.cos(step))
    msg.heading_variance = 1e-3
    msg.covariance_clamped = bool(step % 2)
    msg.fix_x = msg.x + 1e-3
    msg.fix_y = msg.y - 1e-3
    msg.fix_covariance = [0.03, 0.0, 0.0, 0.03]
    msg.meeting_point = [0.2 * step - 1.0, 1.0 / 7.0]
    return msg


def beliefs_equal(a: Belief, b: Belief) -> bool:
    """Compare every payload field exactly (float64 survives CDR untouched)."""
    return (a.robot_id == b.robot_id and a.step == b.step and a.x == b.x and a.y == b.y
            and list(a.covariance) == list(b.covariance) and a.heading == b.heading
            and a.heading_variance == b.heading_variance
            and a.covariance_clamped == b.covariance_clamped
            and a.fix_x == b.fix_x and a.fix_y == b.fix_y
            and list(a.fix_covariance) == list(b.fix_covariance)
            and list(a.meeting_point) == list(b.meeting_point))


class BeliefCheck(Node):
    """Talker or listener of the Belief round-trip check."""

    def __init__(self):
        super().__init__('belief_check')
        self.declare_parameter('role', 'listen', ParameterDescriptor(
            description='talk: publish the test pattern; listen: receive and verify it',
            read_only=True))
        self.declare_parameter('robot_id', 1, ParameterDescriptor(
            description='robot id carried in the beliefs', read_only=True))
        self.declare_parameter('count', 20, ParameterDescriptor(
            description='number of beliefs to exchange'))
        self.declare_parameter('timeout', 20.0, ParameterDescriptor(
            description='listener gives up after this many seconds [s]'))
        self.role = self.get_parameter('role').value
        self.robot_id = self.get_parameter('robot_id').value
        self.count = self.get_parameter('count').value
        # Reliable + transient local so a late-joining listener still gets every message.
        qos = QoSProfile(depth=max(self.count, 1),
                         reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self.result = None
        self.received = 0
        if self.role == 'talk':
            self.pub = self.create_publisher(Belief, 'belief', qos)
            self.sent = 0
            self.create_timer(0.05, self._publish)
        elif self.role == 'listen':
            self.create_subscription(Belief, 'belief', self._receive, qos)
            self.create_timer(self.get_parameter('timeout').value, self._timeout)
        else:
            raise ValueError(f"parameter 'role' must be 'talk' or 'listen', not {self.role!r}")

    def _publish(self):
        if self.sent < self.count:
            msg = expected_belief(self.robot_id, self.sent)
            msg.header.stamp = self.get_clock().now().to_msg()
            self.pub.publish(msg)
            self.sent += 1

    def _receive(self, msg: Belief):
        if not beliefs_equal(msg, expected_belief(self.robot_id, msg.step)):
            self.get_logger().error(f'belief {msg.step} differs from what was sent: {msg}')
            self.result = 1
            return
        self.received += 1
        if self.received >= self.count and self.result is None:
            self.get_logger().info(f'received {self.received} beliefs, all equal to those sent')
            self.result = 0

    def _timeout(self):
        if self.result is None:
            self.get_logger().error(f'timed out with {self.received}/{self.count} beliefs')
            self.result = 1


def main(args=None):
    """Run the check; the listener's exit status says whether it passed."""
    rclpy.init(args=args)
    node = None
    status = 1
    try:
        node = BeliefCheck()
        # The talker serves until it is stopped; the listener until it has a verdict.
        while rclpy.ok() and (node.role == 'talk' or node.result is None):
            rclpy.spin_once(node, timeout_sec=0.1)
        status = node.result if node.result is not None else 1
    except (KeyboardInterrupt, ExternalShutdownException):
        if node is not None and node.role == 'talk':
            status = 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(status)


if __name__ == '__main__':
    main()
