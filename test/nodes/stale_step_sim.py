"""A simulator that dies mid-step: robot 0 gets one step's fix, its teammate never does.

Run as ``python stale_step_sim.py``; drives robot 0 of a 2-robot lockstep team (the
agent runs with use_sim_time:=true). It publishes /clock, then robot 0's fix and
detections of step 0 (robot 1 detected), then nothing more, as a simulator killed
between two robots' fixes leaves it: robot 0 waits for robot 1's belief, which never
comes. It records robot 0's commands for ``WATCH_S`` seconds of wall time after the
fix and prints one JSON line: ``[[seconds after the fix, v, omega], ...]``.
"""
import json
import sys
import time

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from rosgraph_msgs.msg import Clock

from wasser_msgs.msg import Detections

WATCH_S = float(sys.argv[1]) if len(sys.argv) > 1 else 4.0


def main():
    rclpy.init()
    node = rclpy.create_node('stale_step_sim')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.VOLATILE)
    pub_clock = node.create_publisher(Clock, '/clock', qos)
    pub_fix = node.create_publisher(PoseWithCovarianceStamped, '/robot_0/fix', qos)
    pub_det = node.create_publisher(Detections, '/robot_0/detections', qos)
    cmds = []
    t0 = [None]
    node.create_subscription(
        Twist, '/robot_0/cmd_vel',
        lambda m: cmds.append([time.monotonic() - t0[0], m.linear.x, m.angular.z]), qos)
    deadline = time.monotonic() + 30
    while pub_fix.get_subscription_count() < 1 or pub_det.get_subscription_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.1)
        if time.monotonic() > deadline:
            print(json.dumps({'error': 'agent never subscribed'}))
            return 1
    clock = Clock()
    clock.clock.sec = 1
    pub_clock.publish(clock)
    fix = PoseWithCovarianceStamped()
    fix.header.stamp, fix.header.frame_id = clock.clock, 'map'
    fix.pose.pose.orientation.w = 1.0
    cov = [0.0] * 36
    cov[0] = cov[7] = 1e-4
    cov[35] = 1e-3
    fix.pose.covariance = cov
    det = Detections()
    det.header.stamp, det.header.frame_id = clock.clock, 'map'
    det.robot_id, det.step, det.sensing_range, det.ids = 0, 0, 1.2, [1]
    t0[0] = time.monotonic()
    pub_fix.publish(fix)
    pub_det.publish(det)
    while time.monotonic() - t0[0] < WATCH_S:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps(cmds))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
