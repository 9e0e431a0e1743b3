"""Feed a lockstep agent (robot 0 of 1) one step: its fix and detections.

Run as ``python one_step_probe.py DONE_FILE``. Waits (bounded) for the agent's inputs
to match, publishes step 1's detections and fix, and prints one JSON line
``{"beliefs": n, "statuses": n}``: what the agent published for it (one safety status
per decided step). It then keeps its endpoints until DONE_FILE exists (at most LIMIT_S).
"""
import json
import os
import sys

import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from wasser_msgs.msg import Belief, Detections, SafetyStatus

from probing import spin_for

LIMIT_S = 60.0
SLICE_S = 0.02     # how often a wait checks its condition [s]


def main():
    rclpy.init()
    node = rclpy.create_node('one_step_probe')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    pub_fix = node.create_publisher(PoseWithCovarianceStamped, '/robot_0/fix', qos)
    pub_det = node.create_publisher(Detections, '/robot_0/detections', qos)
    got = {'beliefs': 0, 'statuses': 0}
    # The agent offers both transient local: a sample it sent before its writer matched
    # these readers still reaches them (volatile readers lost it under load).
    latched = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(Belief, '/robot_0/belief',
                             lambda m: got.__setitem__('beliefs', got['beliefs'] + 1), latched)
    node.create_subscription(SafetyStatus, '/robot_0/safety_status',
                             lambda m: got.__setitem__('statuses', got['statuses'] + 1),
                             latched)
    spin_for(node, LIMIT_S, lambda: pub_fix.get_subscription_count() >= 1
             and pub_det.get_subscription_count() >= 1
             and node.count_publishers('/robot_0/safety_status') >= 1, SLICE_S)
    stamp = Time(sec=0, nanosec=33_000_000)
    det = Detections()
    det.header.stamp, det.header.frame_id = stamp, 'map'
    det.robot_id, det.step, det.sensing_range = 0, 1, 1.2
    pub_det.publish(det)
    fix = PoseWithCovarianceStamped()
    fix.header.stamp, fix.header.frame_id = stamp, 'map'
    fix.pose.pose.orientation.w = 1.0
    cov = [0.0] * 36
    cov[0] = cov[7] = cov[35] = 1e-4
    fix.pose.covariance = cov
    pub_fix.publish(fix)
    spin_for(node, 20.0, lambda: got['beliefs'] >= 1 and got['statuses'] >= 1, SLICE_S)
    print(json.dumps(got), flush=True)
    spin_for(node, LIMIT_S, lambda: os.path.exists(sys.argv[1]), SLICE_S)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == '__main__':
    main()
