"""Foxglove node: serve a live run to the Foxglove app over its WebSocket protocol.

Node ``foxglove``: a stand-alone viewer of a run, for a run that has no listener to
host the view (``wasser run --foxglove`` serves from the recorder or the monitor, which
receive these topics anyway: :func:`declare_live_view`), a bridge run, or a team that
someone else started.  It feeds a :class:`wasser_eval.foxglove_live.LiveView`, which,
each time every robot's ground truth of a step has arrived, draws the team's latest
state (scene, transforms, time series, safety table; :mod:`wasser_eval.foxglove_scene`)
at that step's simulation time.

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
  :mod:`wasser_agent.cdr`);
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
from typing import Optional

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
from wasser_agent.cdr import CdrReader, StampReader
from wasser_eval.foxglove_live import LiveView, serving_banner
from wasser_eval.foxglove_server import DEFAULT_MAX_RATE, DEFAULT_PORT, TeamServer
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


#: The stand-alone node's payloads are serialized: how :class:`LiveView` reads them.
RAW_DECODERS = {
    'stamp': _STAMP, 'recovery': lambda raw: bool(_RECOVERY.values(raw)[0]),
    'ground_truth': _TRUTH.message, 'belief': _BELIEF.message,
    'detections': _DETECTIONS.message, 'safety_status': _SAFETY.message}


def declare_live_view(node: Node, scenario, decoders=None) -> Optional[LiveView]:
    """Declare ``foxglove_port`` (default -1: none), ``foxglove_host`` and
    ``foxglove_max_rate`` on a run's listener (recorder, monitor) and, with a port,
    start the server and return the :class:`LiveView` the listener is to feed.

    ``scenario`` is the run's scenario, a mapping or its YAML text (read only when a
    port is given), or None.

    Raises
    ------
    ValueError
        A port is given but the scenario (which says how many robots to wait for, and
        the arena) is missing or has no ``n_robots``.
    """
    p = node.declare_parameter
    port = p('foxglove_port', -1, ParameterDescriptor(
        description='serve the run to Foxglove on this TCP port (0: any free one; -1: do not)',
        integer_range=[IntegerRange(from_value=-1, to_value=65535, step=1)],
        read_only=True)).value
    host = p('foxglove_host', '127.0.0.1', ParameterDescriptor(
        description="address the Foxglove server listens on ('0.0.0.0': any)",
        read_only=True)).value
    max_rate = p('foxglove_max_rate', DEFAULT_MAX_RATE, ParameterDescriptor(
        description='most steps drawn per second of wall time [Hz] (0: every step)',
        floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1000.0)],
        read_only=True)).value
    if port < 0:
        return None
    if isinstance(scenario, str):
        scenario = yaml.safe_load(scenario) if scenario else None
    if not isinstance(scenario, dict) or 'n_robots' not in scenario:
        raise ValueError('foxglove_port needs the scenario (scenario_yaml, with n_robots)')
    view = LiveView(TeamServer(port=port, host=host, max_rate=max_rate),
                    int(scenario['n_robots']), decoders)
    view.configure(scenario)
    node.get_logger().info(view.banner(host))
    return view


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
        self._lazy = {}             # (robot, kind) -> subscription taken on demand
        self.server = TeamServer(port=port, host=host, max_rate=max_rate)
        self.view = None
        self._host = host
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(String, '/wasser/scenario', self._on_scenario, latched)
        if self.n_robots:
            self._subscribe_robots(self.n_robots)
        else:
            self.get_logger().info(serving_banner("the scenario's robots", host,
                                                  self.server.port))

    def _on_scenario(self, msg: String):
        try:
            scenario = yaml.safe_load(msg.data)
            n = int(scenario.get('n_robots', 10))
            if self.view is None:
                self._subscribe_robots(self.n_robots or n)
            self.view.configure(scenario)
        except (yaml.YAMLError, AttributeError, TypeError, ValueError) as err:
            self.get_logger().error(f'ignoring a scenario that cannot be read: {err}')

    def _subscribe_robots(self, n: int):
        self.view = LiveView(self.server, n, RAW_DECODERS)
        self.view.before_draw = self._take_pending
        for i in range(n):
            ns = self.robot_ns.format(id=i)
            self.create_subscription(Odometry, f'{ns}/ground_truth',
                                     lambda raw, i=i: self._on_truth(i, raw), self._qos,
                                     raw=True)
            inputs = self._inputs.create_subscription
            self._lazy[i, 'safety_status'] = inputs(SafetyStatus, f'{ns}/safety_status',
                                                    _ignore, self._qos, raw=True)
            self._lazy[i, 'belief'] = inputs(Belief, f'{ns}/belief', _ignore,
                                             self._latest_qos, raw=True)
            self._lazy[i, 'detections'] = inputs(Detections, f'{ns}/detections', _ignore,
                                                 self._latest_qos, raw=True)
        if self.n_robots:
            self.get_logger().info(self.view.banner(self._host))

    def _take(self, i: int, kind: str):
        for raw in _take_all(self._lazy[i, kind]):
            self.view.put(i, kind, raw)

    def _take_pending(self):
        for i, kind in self._lazy:
            self._take(i, kind)

    def _on_truth(self, i: int, raw: bytes):
        # Statuses are counted as their robot's ground truths come (the queue stays short).
        self._take(i, 'safety_status')
        self.view.truth(i, raw)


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
