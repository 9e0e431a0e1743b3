"""Visualisation node: one ``visualization_msgs/MarkerArray`` per step on ``/wasser/markers``.

Node ``viz`` listens to a run (live, or a bag being replayed) and draws each step with
:func:`wasser_eval.markers.step_markers`: true robots and headings, belief means, 95 %
covariance ellipses, safety discs, detected links, obstacles, target and arena (see
:mod:`wasser_eval.markers` for the namespaces).  Recorded with the run, the markers let
a Foxglove or RViz user who opens the bag see the run in 3-D (frame ``world``).

=============================  ========================================  ===
``/wasser/scenario``           std_msgs/String (YAML, transient local)   in
``/robot_<i>/belief``          wasser_msgs/Belief                        in
``/robot_<i>/detections``      wasser_msgs/Detections                    in
``/robot_<i>/ground_truth``    nav_msgs/Odometry                         in
``/wasser/markers``            visualization_msgs/MarkerArray            out
=============================  ========================================  ===

Steps are told apart by header stamp (the simulator stamps a step's detections, ground
truth and fixes alike, and a belief carries its fix's stamp).  A step's array goes out
as soon as every robot's three messages for it have arrived, or ``partial_after`` seconds
(steady clock) after its first message, drawn from each robot's latest known state; a
step older than one already drawn is dropped.  The array's stamp is the step's stamp.
"""
import math
import signal
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np
import rclpy
import yaml
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from wasser_agent.ros_spin import make_executor, spin_until
from wasser_eval.markers import MarkerSettings, step_markers
from wasser_agent.stamps import stamp_ns
from wasser_msgs.msg import Belief, Detections

#: Most steps kept waiting for their messages; older ones are drawn as they are.
MAX_PENDING = 50


@dataclass
class _Step:
    """Messages of one step (one stamp) received so far."""

    first_seen: float                      # steady time of the first message [s]
    poses: Dict[int, tuple] = field(default_factory=dict)
    means: Dict[int, tuple] = field(default_factory=dict)
    covs: Dict[int, np.ndarray] = field(default_factory=dict)
    detections: Dict[int, List[int]] = field(default_factory=dict)

    def complete(self, n: int) -> bool:
        return len(self.poses) >= n and len(self.means) >= n and len(self.detections) >= n


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def to_message(m, frame_id: str, stamp: Time) -> Marker:
    """A ``visualization_msgs/Marker`` from a :class:`wasser_eval.markers.Marker`."""
    msg = Marker()
    msg.header.frame_id, msg.header.stamp = frame_id, stamp
    msg.ns, msg.id, msg.type, msg.action = m.ns, int(m.id), int(m.type), int(m.action)
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in m.position)
    q.x, q.y, q.z, q.w = (float(v) for v in m.orientation)
    msg.scale.x, msg.scale.y, msg.scale.z = (float(v) for v in m.scale)
    msg.color.r, msg.color.g, msg.color.b, msg.color.a = (float(v) for v in m.color)
    msg.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in m.points]
    msg.frame_locked = False
    return msg


class VizNode(Node):
    """Draw each step of a run as a MarkerArray; see the module docstring."""

    def __init__(self):
        super().__init__('viz')
        p = self.declare_parameter
        self.n_robots = p('n_robots', 0, ParameterDescriptor(
            description='robots to draw; 0: as many as the scenario on /wasser/scenario has '
                        '(set it when a replay waits for subscribers before publishing it)',
            integer_range=[IntegerRange(from_value=0, to_value=500, step=1)],
            read_only=True)).value
        self.frame_id = p('frame_id', '', ParameterDescriptor(
            description="frame of the markers ('': the scenario's frame, 'map' until it "
                        'arrives)', read_only=True)).value
        self._frame_from_scenario = not self.frame_id
        self.frame_id = self.frame_id or 'map'
        self.robot_ns = p('robot_namespace', '/robot_{id}', ParameterDescriptor(
            description='namespace of robot {id} topics', read_only=True)).value
        self.partial_after = p('partial_after', 0.5, ParameterDescriptor(
            description='draw a step whose messages are not all in after this [s]',
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0)])).value
        reliable = p('reliable', True, ParameterDescriptor(
            description='subscribe reliably (lossless; a reliable publisher serves both)',
            read_only=True)).value

        self._qos = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                               reliability=(ReliabilityPolicy.RELIABLE if reliable
                                            else ReliabilityPolicy.BEST_EFFORT))
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub = self.create_publisher(MarkerArray, '/wasser/markers', QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(String, '/wasser/scenario', self._on_scenario, latched)
        self.settings: Optional[MarkerSettings] = None
        self._subscribed = set()
        self._pending: Dict[int, _Step] = {}
        self._last_drawn = -1
        self._state = _Step(0.0)           # latest known state of every robot
        self.published = 0
        self.dropped = 0
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.1, self._flush_stale, clock=self._steady)
        if self.n_robots:
            self._subscribe_robots(self.n_robots)
        count = self.n_robots or "the scenario's"
        self.get_logger().info(f'drawing {count} robots on /wasser/markers '
                               f'(frame {self.frame_id})')

    # ------------------------------------------------------------------ inputs

    def _on_scenario(self, msg: String):
        try:
            scenario = yaml.safe_load(msg.data)
            self.settings = MarkerSettings.from_scenario(scenario)
            n = int(scenario.get('n_robots', 10))
            if self._frame_from_scenario:
                self.frame_id = str(scenario.get('frame', 'map'))
        except (yaml.YAMLError, AttributeError, TypeError, ValueError) as err:
            self.get_logger().error(f'ignoring a scenario that cannot be read: {err}')
            return
        if not self.n_robots:
            self.n_robots = n
            self._subscribe_robots(n)

    def _subscribe_robots(self, n: int):
        for i in range(n):
            if i in self._subscribed:
                continue
            ns = self.robot_ns.format(id=i)
            self.create_subscription(Belief, f'{ns}/belief', self._on_belief, self._qos)
            self.create_subscription(Detections, f'{ns}/detections', self._on_detections,
                                     self._qos)
            self.create_subscription(Odometry, f'{ns}/ground_truth',
                                     lambda m, i=i: self._on_truth(i, m), self._qos)
            self._subscribed.add(i)

    def _step(self, stamp) -> Optional[_Step]:
        key = stamp_ns(stamp)
        if key <= self._last_drawn:
            self.dropped += 1
            return None
        step = self._pending.get(key)
        if step is None:
            step = self._pending[key] = _Step(self._now())
            if len(self._pending) > MAX_PENDING:
                self._draw_up_to(min(self._pending))
        return step

    def _on_belief(self, msg: Belief):
        step = self._step(msg.header.stamp)
        if step is not None:
            i = int(msg.robot_id)
            step.means[i] = (float(msg.x), float(msg.y))
            step.covs[i] = np.asarray(msg.covariance, float).reshape(2, 2)
            self._maybe_draw(msg.header.stamp, step)

    def _on_detections(self, msg: Detections):
        step = self._step(msg.header.stamp)
        if step is not None:
            step.detections[int(msg.robot_id)] = [int(j) for j in msg.ids]
            self._maybe_draw(msg.header.stamp, step)

    def _on_truth(self, i: int, msg: Odometry):
        step = self._step(msg.header.stamp)
        if step is not None:
            pose = msg.pose.pose
            step.poses[i] = (float(pose.position.x), float(pose.position.y),
                             _yaw(pose.orientation))
            self._maybe_draw(msg.header.stamp, step)

    # ------------------------------------------------------------------ output

    def _now(self) -> float:
        return self._steady.now().nanoseconds * 1e-9

    def _maybe_draw(self, stamp, step: _Step):
        if self.n_robots and step.complete(self.n_robots):
            self._draw_up_to(stamp_ns(stamp))

    def _flush_stale(self):
        now = self._now()
        stale = [k for k, s in self._pending.items() if now - s.first_seen > self.partial_after]
        if stale:
            self._draw_up_to(max(stale))

    def _draw_up_to(self, key: int):
        """Draw every pending step up to stamp ``key`` [ns], oldest first."""
        for k in sorted(k for k in self._pending if k <= key):
            step = self._pending.pop(k)
            s = self._state
            s.poses.update(step.poses)
            s.means.update(step.means)
            s.covs.update(step.covs)
            s.detections.update(step.detections)
            self._publish(k)
            self._last_drawn = k

    def _publish(self, key: int):
        s = self._state
        settings = self.settings or MarkerSettings()
        markers = step_markers(settings, s.poses, s.means, s.covs,
                               s.detections if s.detections else None)
        stamp = Time(sec=key // 1_000_000_000, nanosec=key % 1_000_000_000)
        self.pub.publish(MarkerArray(markers=[to_message(m, self.frame_id, stamp)
                                              for m in markers]))
        self.published += 1


def main(args=None):
    """Draw until SIGINT or SIGTERM."""
    # rclpy turns SIGINT into a context shutdown and chains to Python's handler; a
    # KeyboardInterrupt from that could land in the clean-up: make it a no-op.
    signal.signal(signal.SIGINT, lambda signum, frame: None)
    rclpy.init(args=args)
    node = None
    try:
        node = VizNode()
        spin_until(make_executor(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.get_logger().info(f'published {node.published} marker arrays '
                                   f'({node.dropped} late messages dropped)')
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
