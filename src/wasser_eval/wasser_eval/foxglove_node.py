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

Every subscription is best effort (a viewer must never hold a lockstep publisher up).
The node is built to take as little CPU from the run as it can (a lockstep team on few
cores slows by what its viewer takes; docs/performance.md, "Foxglove server"):

- it subscribes raw and reads from the bytes only the fields it shows, only for the steps
  it draws (at most ``max_rate`` a second), and of every message only a ground truth's
  stamp and a safety status's ``recovery`` flag (the recovery total counts every step;
  :mod:`wasser_eval.foxglove_cdr`);
- only ground truths (keep-last ``depth``) wake it.  Safety statuses (keep-last
  ``depth``) are taken, without an executor, as each ground truth of their robot
  arrives; beliefs and detections (keep-last 1: only the latest is shown) when a step is
  drawn;
- its threads run at niceness ``nice``, so that on a busy machine the run's own
  processes get the CPU first.

The node logs ``serving ... on ws://HOST:PORT`` once it listens.
"""
import os
import signal

import rclpy
import yaml
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.serialization import deserialize_message
from std_msgs.msg import String

from wasser_agent.ros_spin import make_executor, spin_until
from wasser_eval import foxglove_scene as fs
from wasser_eval.foxglove_cdr import CdrReader, StampReader
from wasser_eval.foxglove_server import DEFAULT_MAX_RATE, DEFAULT_PORT, TeamServer
from wasser_eval.markers import MarkerSettings
from wasser_msgs.msg import Belief, Detections, SafetyStatus

# What the node reads of each message (wasser_eval.foxglove_scene.on_*: the same names).
_TRUTH_FIELDS = [f'pose.pose.{f}' for f in (
    'position.x', 'position.y', 'orientation.x', 'orientation.y', 'orientation.z',
    'orientation.w')] + ['twist.twist.linear.x', 'twist.twist.linear.y']
_SAFETY_FIELDS = ['robot_id', 'solver_status', 'recovery', 'fallback', 'min_barrier',
                  'n_neighbors', 'rejected_messages']
_STAMP = StampReader(Odometry, deserialize_message)
_RECOVERY = CdrReader(SafetyStatus, ['recovery'], deserialize_message)
_TRUTH = CdrReader(Odometry, _TRUTH_FIELDS, deserialize_message)
_BELIEF = CdrReader(Belief, ['robot_id', 'x', 'y', 'covariance'], deserialize_message)
_DETECTIONS = CdrReader(Detections, ['robot_id', 'ids'], deserialize_message)
_SAFETY = CdrReader(SafetyStatus, _SAFETY_FIELDS, deserialize_message)


def _take_all(sub):
    """Every message waiting in ``sub``'s queue (raw bytes), oldest first."""
    out = []
    with sub.handle:
        while True:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                return out
            out.append(taken[0])


def yield_cpu(nice: int):
    """Add ``nice`` to the niceness of every thread of this process (Linux: per thread;
    threads started later inherit their starter's)."""
    if nice <= 0:
        return
    for tid in os.listdir('/proc/self/task'):
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid),
                           min(19, os.getpriority(os.PRIO_PROCESS, int(tid)) + nice))
        except OSError:         # a thread that ended meanwhile
            pass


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
            description='queue depth of the ground truth and safety status subscriptions',
            integer_range=[IntegerRange(from_value=1, to_value=10000, step=1)],
            read_only=True)).value
        self.nice = p('nice', 10, ParameterDescriptor(
            description='niceness added to the node (0: none): the run it shows comes first',
            integer_range=[IntegerRange(from_value=0, to_value=19, step=1)],
            read_only=True)).value
        self._qos = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                               reliability=ReliabilityPolicy.BEST_EFFORT)
        self._latest_qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                      reliability=ReliabilityPolicy.BEST_EFFORT)
        # Subscriptions read on demand: on a node that no executor spins.
        self._inputs = rclpy.create_node(f'{self.get_name()}_inputs',
                                         namespace=self.get_namespace(),
                                         context=self.context,
                                         start_parameter_services=False,
                                         enable_rosout=False,
                                         parameter_overrides=[Parameter('use_sim_time',
                                                                        value=False)])
        self._safety_subs, self._belief_subs, self._detection_subs = {}, {}, {}
        self._safety_raw = {}       # robot -> latest safety status not yet decoded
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
                                     lambda raw, i=i: self._on_truth(i, raw), self._qos,
                                     raw=True)
            inputs = self._inputs.create_subscription
            self._safety_subs[i] = inputs(SafetyStatus, f'{ns}/safety_status', _ignore,
                                          self._qos, raw=True)
            self._belief_subs[i] = inputs(Belief, f'{ns}/belief', _ignore,
                                          self._latest_qos, raw=True)
            self._detection_subs[i] = inputs(Detections, f'{ns}/detections', _ignore,
                                             self._latest_qos, raw=True)
            self._subscribed.add(i)

    def _take_safety(self, i: int):
        """Count robot ``i``'s waiting safety statuses' recoveries; keep the latest."""
        taken = _take_all(self._safety_subs[i])
        if taken:
            recovered = sum(bool(_RECOVERY.values(raw)[0]) for raw in taken)
            self.state.recoveries_total += recovered
            self._safety_raw[i] = taken[-1]

    def _on_truth(self, i: int, raw: bytes):
        if i in self._safety_subs:
            self._take_safety(i)
        t_ns = _STAMP(raw)
        if self.gate.truth(i, t_ns, raw) and self.server.due(t_ns):
            self._decode_step()
            self.server.draw(self.settings, self.state, t_ns, self.frame,
                             self.sensing_range)

    def _decode_step(self):
        """Bring :attr:`state` to the step just completed: its ground truths, and each
        robot's latest belief, detections and safety status."""
        state = self.state
        for i, raw in self.gate.payloads.items():
            fs.on_truth(state, i, _TRUTH.message(raw))
        for i in self._safety_subs:
            self._take_safety(i)
        for raw in self._safety_raw.values():
            fs.on_safety(state, _SAFETY.message(raw), count=False)
        self._safety_raw.clear()
        for subs, reader, on in ((self._belief_subs, _BELIEF, fs.on_belief),
                                 (self._detection_subs, _DETECTIONS, fs.on_detections)):
            for sub in subs.values():
                taken = _take_all(sub)
                if taken:
                    on(state, reader.message(taken[-1]))


def _ignore(_raw):
    """Callback of a subscription that no executor spins (never called)."""


def main(args=None):
    """Serve until SIGINT or SIGTERM."""
    signal.signal(signal.SIGINT, lambda signum, frame: None)
    rclpy.init(args=args)
    node = None
    try:
        node = FoxgloveNode()
        yield_cpu(node.nice)
        spin_until(make_executor(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.get_logger().info(f'served {node.server.published} steps')
            node.server.close()
            node._inputs.destroy_node()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
