"""Print the services of the agents of robots 0 and 1 once both are up.

Run as ``python services_probe.py``. Prints one JSON line ``{"0": [...], "1": [...]}``
of each agent's service names (sorted), or exits 1 when an agent does not come up
within LIMIT_S.
"""
import json
import sys
import time

import rclpy

LIMIT_S = 60.0
SETTLE_S = 2.0      # services are created with the node; give discovery a moment more


def main():
    rclpy.init()
    node = rclpy.create_node('services_probe')
    end = time.monotonic() + LIMIT_S
    while time.monotonic() < end and not all(
            node.count_subscribers(f'/robot_{i}/fix') >= 1 for i in (0, 1)):
        rclpy.spin_once(node, timeout_sec=0.1)
    if time.monotonic() >= end:
        sys.exit(1)
    settle = time.monotonic() + SETTLE_S
    while time.monotonic() < settle:
        rclpy.spin_once(node, timeout_sec=0.1)
    out = {str(i): sorted(name for name, _ in node.get_service_names_and_types_by_node(
        'agent', f'/robot_{i}')) for i in (0, 1)}
    print(json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == '__main__':
    main()
