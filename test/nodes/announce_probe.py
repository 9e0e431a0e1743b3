"""Probe an agent started with announce_when_matched:=true (robot 0 of 2).

Run as ``python announce_probe.py``. Prints one JSON line of what it saw:
``{"before": n, "inputs_only": n, "after": n, "seconds": s}``, each n the number of
publishers on /robot_0/safety_status (the simulator's start check waits for one):
before any input exists; with robot 0's fix, detections and robot 1's belief
publishers but no reader of robot 0's belief; and once a reader of it exists too,
with how long it took to appear.
"""
import json
import time

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from wasser_msgs.msg import Belief, Detections

from probing import spin_for

ABSENCE_S = 1.5     # how long an unannounced agent is watched (its check runs at 5 Hz)
LIMIT_S = 30.0


def main():
    rclpy.init()
    node = rclpy.create_node('announce_probe')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)

    def status_publishers():
        return node.count_publishers('/robot_0/safety_status')
    # The agent is up once it listens to its fix topic.
    spin_for(node, LIMIT_S, lambda: node.count_subscribers('/robot_0/fix') >= 1)
    spin_for(node, ABSENCE_S)
    seen = {'before': status_publishers()}
    keep = [node.create_publisher(PoseWithCovarianceStamped, '/robot_0/fix', qos),
            node.create_publisher(Detections, '/robot_0/detections', qos),
            node.create_publisher(Belief, '/robot_1/belief', qos)]
    spin_for(node, ABSENCE_S)
    seen['inputs_only'] = status_publishers()
    t0 = time.monotonic()
    keep.append(node.create_subscription(Belief, '/robot_0/belief', lambda m: None, qos))
    spin_for(node, LIMIT_S, lambda: status_publishers() >= 1)
    seen['after'] = status_publishers()
    seen['seconds'] = round(time.monotonic() - t0, 2)
    print(json.dumps(seen), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == '__main__':
    main()
