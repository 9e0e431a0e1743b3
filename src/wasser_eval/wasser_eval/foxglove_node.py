"""Foxglove node: serve a live run to the Foxglove app over its WebSocket protocol.

Node ``foxglove``, started by ``wasser run --foxglove [PORT]``.  It listens to the run
and, each time every robot's ground truth of a step has arrived, hands the team's latest
state to :class:`wasser_eval.foxglove_server.TeamServer` (scene, transforms, time series,
safety table; see :mod:`wasser_eval.foxglove_scene`) at that step's simulation time.

=============================  ========================================  ===
``/wasser/scenario``           std_msgs/String (YAML, transient local)   in
``/robot_<i>/ground_truth``    nav_msgs/Odometry                         in
``/robot_<i>/belief``          wasser_msgs/Belief                        in
``/robot_<i>/detections``      wasser_msgs/Detections                    in
``/robot_<i>/safety_status``   wasser_msgs/SafetyStatus                  in
ws://``host``:``port``         Foxglove WebSocket (``foxglove.sdk.v1``)  out
=============================  ========================================  ===

Every subscription is best effort (a viewer must never hold a lockstep publisher up),
keep-last ``depth``.  The node logs ``serving ... on ws://HOST:PORT`` once it listens.
"""
import signal

import rclpy
import yaml
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from std_msgs.msg import String

from wasser_agent.ros_spin import make_executor, spin_until
from wasser_eval import foxglove_scene as fs
from wasser_eval.foxglove_server import DEFAULT_MAX_RATE, DEFAULT_PORT, TeamServer
from wasser_eval.markers import MarkerSettings
from wasser_msgs.msg import Belief, Detections, SafetyStatus


class FoxgloveNode(Node):
    """Serve the team to Foxglove; see the module docstring."""

    def __init__(self):
        super().__init__('foxglove')
        p = self.declare_parameter
        port = p('port', DEFAULT_PORT, ParameterDescriptor(
            description='TCP port of the Foxglove WebSocket server (0: any free one)',
            integer_range=[IntegerRange(from_value=0, to_value=65535, step=1)],
            read_only=True)).value
        host = p('host', '127.0.0.1', ParameterDescriptor(
            description="address to listen on ('0.0.0.0': reachable from other machines)",
            read_only=True)).value
        self.n_robots = p('n_robots', 0, ParameterDescriptor(
            description="robots to serve; 0: as many as the scenario on /wasser/scenario has",
            integer_range=[IntegerRange(from_value=0, to_value=500, step=1)],
            read_only=True)).value
        self.robot_ns = p('robot_namespace', '/robot_{id}', ParameterDescriptor(
            description='namespace of robot {id} topics', read_only=True)).value
        max_rate = p('max_rate', DEFAULT_MAX_RATE, ParameterDescriptor(
            description='most steps drawn per second of wall time [Hz] (0: every step)',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1000.0)],
            read_only=True)).value
        depth = p('depth', 100, ParameterDescriptor(
            description='subscription queue depth',
            integer_range=[IntegerRange(from_value=1, to_value=10000, step=1)],
            read_only=True)).value
        self._qos = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                               reliability=ReliabilityPolicy.BEST_EFFORT)
        self.settings = MarkerSettings()
        self.frame = 'map'
        self.sensing_range = 1.2
        self.state = fs.TeamState()
        self.gate = fs.StepGate(self.n_robots)
        self._subscribed = set()
        self.server = TeamServer(port=port, host=host, max_rate=max_rate)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(String, '/wasser/scenario', self._on_scenario, latched)
        if self.n_robots:
            self._subscribe_robots(self.n_robots)
        self.get_logger().info(
            f'serving {self.n_robots or "the scenario"} robots to Foxglove on '
            f'ws://{host}:{self.server.port} (subprotocol foxglove.sdk.v1)')

    def _on_scenario(self, msg: String):
        try:
            scenario = yaml.safe_load(msg.data)
            self.settings = MarkerSettings.from_scenario(scenario)
            self.frame = str(scenario.get('frame', 'map'))
            self.sensing_range = float(scenario.get('sensing_range', self.sensing_range))
            n = int(scenario.get('n_robots', 10))
        except (yaml.YAMLError, AttributeError, TypeError, ValueError) as err:
            self.get_logger().error(f'ignoring a scenario that cannot be read: {err}')
            return
        if not self.n_robots:
            self.n_robots = n
            self.gate = fs.StepGate(n)
            self._subscribe_robots(n)

    def _subscribe_robots(self, n: int):
        for i in range(n):
            if i in self._subscribed:
                continue
            ns = self.robot_ns.format(id=i)
            self.create_subscription(Odometry, f'{ns}/ground_truth',
                                     lambda m, i=i: self._on_truth(i, m), self._qos)
            self.create_subscription(Belief, f'{ns}/belief',
                                     lambda m: fs.on_belief(self.state, m), self._qos)
            self.create_subscription(Detections, f'{ns}/detections',
                                     lambda m: fs.on_detections(self.state, m), self._qos)
            self.create_subscription(SafetyStatus, f'{ns}/safety_status',
                                     lambda m: fs.on_safety(self.state, m), self._qos)
            self._subscribed.add(i)

    def _on_truth(self, i: int, msg: Odometry):
        fs.on_truth(self.state, i, msg)
        t_ns = fs.stamp_of(msg)
        if self.gate.truth(i, t_ns):
            self.server.publish(self.settings, self.state, t_ns, self.frame,
                                self.sensing_range)


def main(args=None):
    """Serve until SIGINT or SIGTERM."""
    signal.signal(signal.SIGINT, lambda signum, frame: None)
    rclpy.init(args=args)
    node = None
    try:
        node = FoxgloveNode()
        spin_until(make_executor(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.get_logger().info(f'served {node.server.published} steps')
            node.server.close()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
