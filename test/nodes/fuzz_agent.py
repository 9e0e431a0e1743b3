"""Fuzz a live agent: valid fixes keep it stepping while garbage floods its inputs.

Run as ``python fuzz_agent.py COUNT``; talks to robot 0 of a 3-robot team
(the agent must run with lockstep:=false, use_sim_time:=false). Prints one JSON
line: how many messages of each kind were sent and every command received.
"""
import json
import math
import random
import sys
import time

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from wasser_msgs.msg import Belief, Detections, SafetyStatus

BAD_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -1.0, 1e-320]


def valid_belief(rid, stamp, rng):
    b = Belief()
    b.header.stamp, b.header.frame_id = stamp, 'map'
    b.robot_id = rid
    b.x, b.y = rng.uniform(-1, 1), rng.uniform(-1, 1)
    b.covariance = [1e-3, 0.0, 0.0, 1e-3]
    b.fix_x, b.fix_y = b.x, b.y
    b.fix_covariance = [1e-3, 0.0, 0.0, 1e-3]
    return b


def bad_belief(rid, stamp, rng, clock_ns):
    b = valid_belief(rid, stamp, rng)
    case = rng.randrange(9)
    if case == 0:
        b.x = rng.choice(BAD_FLOATS[:3])
    elif case == 1:
        b.covariance = [rng.choice(BAD_FLOATS) for _ in range(4)]
    elif case == 2:
        b.covariance = [1e-3, 5e-4, -5e-4, 1e-3]            # asymmetric
    elif case == 3:
        b.covariance = [1e-3, 2e-3, 2e-3, 1e-3]             # not positive definite
    elif case == 4:
        b.robot_id = rng.choice([0, 3, 99, 2 ** 32 - 1])    # own id, unknown ids
    elif case == 5:
        b.header.frame_id = rng.choice(['world', '', 'odom'])
    elif case == 6:
        future = clock_ns + int(60e9)
        b.header.stamp.sec, b.header.stamp.nanosec = future // 10 ** 9, future % 10 ** 9
    elif case == 7:
        b.header.stamp.sec, b.header.stamp.nanosec = 0, 1  # far in the past: out of order
    else:
        b.covariance = [10.0, 0.0, 0.0, 10.0]               # outside Assumption 1: clamped
    return b


def fix_message(stamp, x, y, bad=None):
    f = PoseWithCovarianceStamped()
    f.header.stamp, f.header.frame_id = stamp, 'map'
    f.pose.pose.position.x, f.pose.pose.position.y = x, y
    f.pose.pose.orientation.w = 1.0
    cov = [0.0] * 36
    cov[0] = cov[7] = 1e-3
    cov[35] = 1e-3
    if bad == 'nan':
        f.pose.pose.position.x = math.nan
    elif bad == 'frame':
        f.header.frame_id = 'odom'
    elif bad == 'cov':
        cov[0] = -1.0
    f.pose.covariance = cov
    return f


def main():
    count = int(sys.argv[1])
    rng = random.Random(1)
    rclpy.init()
    node = rclpy.create_node('fuzzer')
    qos = QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.RELIABLE)
    pub_b = {j: node.create_publisher(Belief, f'/robot_{j}/belief', qos) for j in (1, 2)}
    pub_fix = node.create_publisher(PoseWithCovarianceStamped, '/robot_0/fix', qos)
    pub_det = node.create_publisher(Detections, '/robot_0/detections', qos)
    cmds, statuses = [], []
    node.create_subscription(Twist, '/robot_0/cmd_vel',
                             lambda m: cmds.append((m.linear.x, m.angular.z)), qos)
    node.create_subscription(SafetyStatus, '/robot_0/safety_status',
                             lambda m: statuses.append(m.rejected_messages), qos)
    deadline = time.monotonic() + 20
    while pub_fix.get_subscription_count() < 1 or pub_b[1].get_subscription_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.1)
        if time.monotonic() > deadline:
            print(json.dumps({'error': 'agent never subscribed'}))
            return 1
    sent = {'bad_beliefs': 0, 'good_beliefs': 0, 'bad_fixes': 0, 'fixes': 0, 'detections': 0}
    per_round = 100
    for r in range(count // per_round):
        now = node.get_clock().now()
        stamp, clock_ns = now.to_msg(), now.nanoseconds
        bad = None if r % 5 else rng.choice(['nan', 'frame', 'cov'])
        pub_fix.publish(fix_message(stamp, 0.3 * math.cos(r / 20), 0.3 * math.sin(r / 20), bad))
        sent['bad_fixes' if bad else 'fixes'] += 1
        det = Detections()
        det.header.stamp, det.header.frame_id, det.robot_id = stamp, 'map', 0
        det.ids = [1, 2] if r % 3 else [2, 0, 2, 77, 1]      # own, duplicate, unknown ids
        pub_det.publish(det)
        sent['detections'] += 1
        for _ in range(per_round):
            j = rng.choice((1, 2))
            if rng.random() < 0.8:
                pub_b[j].publish(bad_belief(j, stamp, rng, clock_ns))
                sent['bad_beliefs'] += 1
            else:
                pub_b[j].publish(valid_belief(j, stamp, rng))
                sent['good_beliefs'] += 1
        end = time.monotonic() + 0.02
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.005)
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({'sent': sent, 'cmds': cmds,
                      'rejected': max(statuses) if statuses else 0}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
