"""Test publisher for the recorder's system tests (run as a script, not collected by pytest).

Publishes, once both its data publishers are matched by a subscriber, ``count`` steps
(0: until stopped) at ``rate``: on ``belief`` the Belief test pattern of
``wasser_agent.belief_check_node.expected_belief`` (reliable, like lockstep data) and on
``cmd_vel`` a Twist with ``linear.x = step`` (best effort, like high-rate state).  At start
it latches ``scenario`` on ``/wasser/scenario`` (reliable, transient local).  It logs
``published <n>`` every 25 steps and ``done <n>`` after the last.
"""
import sys

import rclpy
from geometry_msgs.msg import Twist
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from wasser_agent.belief_check_node import expected_belief
from wasser_msgs.msg import Belief


class RecorderTalker(Node):
    """Publish the known pattern the recorder tests compare the bag against."""

    def __init__(self):
        super().__init__('recorder_talker')
        self.declare_parameter('count', 0, ParameterDescriptor(
            description='steps to publish; 0: until stopped'))
        self.declare_parameter('rate', 50.0, ParameterDescriptor(description='steps per s [Hz]'))
        self.declare_parameter('robot_id', 3, ParameterDescriptor(description='robot id'))
        self.declare_parameter('scenario', '', ParameterDescriptor(
            description='text latched on /wasser/scenario; empty: none'))
        self.count = self.get_parameter('count').value
        self.robot_id = self.get_parameter('robot_id').value
        self.belief_pub = self.create_publisher(Belief, 'belief', QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.cmd_pub = self.create_publisher(Twist, 'cmd_vel', QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        scenario = self.get_parameter('scenario').value
        if scenario:
            self.scenario_pub = self.create_publisher(String, '/wasser/scenario', QoSProfile(
                depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL))
            self.scenario_pub.publish(String(data=scenario))
        self.step = 0
        self.matched = False
        self.timer = self.create_timer(1.0 / self.get_parameter('rate').value, self._tick)

    def _tick(self):
        if not self.matched:
            if self.belief_pub.get_subscription_count() and self.cmd_pub.get_subscription_count():
                self.matched = True
                self.get_logger().info('matched')
            return
        if self.count and self.step >= self.count:
            return
        msg = expected_belief(self.robot_id, self.step)
        msg.header.stamp = self.get_clock().now().to_msg()
        self.belief_pub.publish(msg)
        twist = Twist()
        twist.linear.x = float(self.step)
        self.cmd_pub.publish(twist)
        self.step += 1
        if self.step % 25 == 0:
            self.get_logger().info(f'published {self.step}')
        if self.count and self.step == self.count:
            self.get_logger().info(f'done {self.step}')


def main(args=None):
    """Publish until the count is reached and then serve until stopped."""
    rclpy.init(args=args)
    node = None
    try:
        node = RecorderTalker()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(0)


if __name__ == '__main__':
    main()
