"""Drive a lockstep agent (robot 0 of 1) whose inputs stay silent while the clock runs.

Run as ``python deaf_probe.py``. Phases, each bounded:

1. fix and detections publishers matched, no /clock for IDLE_S: a team still starting
   up; the agent must keep its one fix subscription;
2. /clock runs CLOCK_STEPS steps, still no fix: the agent re-creates its input
   subscriptions (the retired one stays: two subscriptions on /robot_0/fix);
3. a fix and detections of the next step: the agent decides that step once.

Prints one JSON line ``{"idle": n, "after_clock": n, "beliefs": n, "statuses": n}``:
the agent's subscriptions on /robot_0/fix after phases 1 and 2, and the beliefs and
safety statuses (one per decided step) it published for the phase-3 step.
"""
import json
import time

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from rosgraph_msgs.msg import Clock

from wasser_msgs.msg import Belief, Detections, SafetyStatus

LIMIT_S = 60.0
IDLE_S = 1.5
CLOCK_STEPS = 40
DT_NS = 33_000_000


def spin_for(node, seconds, until=None):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.02)
        if until is not None and until():
            return True
    return False


def main():
    rclpy.init()
    node = rclpy.create_node('deaf_probe')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    pub_fix = node.create_publisher(PoseWithCovarianceStamped, '/robot_0/fix', qos)
    pub_det = node.create_publisher(Detections, '/robot_0/detections', qos)
    pub_clock = node.create_publisher(Clock, '/clock', qos)
    got = {'beliefs': 0, 'statuses': 0}
    node.create_subscription(Belief, '/robot_0/belief',
                             lambda m: got.__setitem__('beliefs', got['beliefs'] + 1), qos)
    # One status per decided step (the fix watchdog's zero commands have none).
    node.create_subscription(SafetyStatus, '/robot_0/safety_status',
                             lambda m: got.__setitem__('statuses', got['statuses'] + 1), qos)

    def fix_subscribers():
        return node.count_subscribers('/robot_0/fix')
    spin_for(node, LIMIT_S, lambda: pub_fix.get_subscription_count() >= 1
             and pub_clock.get_subscription_count() >= 1)
    spin_for(node, IDLE_S)
    seen = {'idle': fix_subscribers()}
    step = 0
    for step in range(1, CLOCK_STEPS + 1):
        pub_clock.publish(Clock(clock=_stamp(step)))
        if spin_for(node, 0.05, lambda: fix_subscribers() >= 2):
            break
    spin_for(node, LIMIT_S, lambda: fix_subscribers() >= 2)
    seen['after_clock'] = fix_subscribers()
    # The new subscription must be matched before the step's inputs go out.
    spin_for(node, LIMIT_S, lambda: pub_fix.get_subscription_count() >= 2
             and pub_det.get_subscription_count() >= 2)
    step += 1
    stamp = _stamp(step)
    pub_clock.publish(Clock(clock=stamp))
    det = Detections()
    det.header.stamp, det.header.frame_id = stamp, 'map'
    det.robot_id, det.step, det.sensing_range = 0, step, 1.2
    pub_det.publish(det)
    fix = PoseWithCovarianceStamped()
    fix.header.stamp, fix.header.frame_id = stamp, 'map'
    fix.pose.pose.orientation.w = 1.0
    cov = [0.0] * 36
    cov[0] = cov[7] = cov[35] = 1e-4
    fix.pose.covariance = cov
    pub_fix.publish(fix)
    spin_for(node, 10.0, lambda: got['beliefs'] >= 1 and got['statuses'] >= 1)
    spin_for(node, 1.0)      # a duplicate would arrive meanwhile
    seen.update(got)
    print(json.dumps(seen), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def _stamp(step):
    from builtin_interfaces.msg import Time
    ns = step * DT_NS
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


if __name__ == '__main__':
    main()
