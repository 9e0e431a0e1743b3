"""Bridge node: real robots in the simulator's place, behind the same topics.

The agents cannot tell it from the simulator: per robot it publishes the fix,
the detections and the ground truth they and the recorder expect, owns
``/clock``, and takes their ``cmd_vel``.  What lives on the robot side is read
from the robots file (:func:`wasser_sim.bridge.load_robots_file`).

Topics (``N`` robots; ``<loc>``, ``<cmd>`` ... are the robots file's names):

=============================  ========================================  ===========
``/clock``                     rosgraph_msgs/Clock (step k * dt)         out
``/robot_<i>/fix``             geometry_msgs/PoseWithCovarianceStamped   out
``/robot_<i>/detections``      wasser_msgs/Detections                    out
``/robot_<i>/ground_truth``    nav_msgs/Odometry                         out
``/robot_<i>/cmd_vel``         geometry_msgs/Twist                       in (agent)
``<localization_topic>``       nav_msgs/Odometry or PoseWithCov.Stamped  in (robot)
``<command_topic>``            geometry_msgs/Twist or TwistStamped       out (robot)
``<detections_topic>``         wasser_msgs/Detections (optional)         in (robot)
``<ground_truth_topic>``       Odometry or PoseWithCov.Stamped (opt.)    in (mocap)
``<estop_topic>``              std_msgs/Bool: true = stop until false    in
``/wasser/estop_state``        std_msgs/Bool (transient local): held     out (agents)
``/wasser/scenario``           std_msgs/String (YAML, transient local)   out
``/wasser/events``             std_msgs/String                           out
=============================  ========================================  ===========

Once every robot is localized, every base subscribes to its command topic and
every agent is connected, step 0 goes out; then, at ``rate``, step k: the
clock at k * dt; each robot's latest localization as its fix (only while it is
fresher than ``localization_timeout``; stamped with the step it first went out
in, so that a localization re-sent because its source is slower than ``rate``
reads as no new measurement); its detections: the latest from its detections
topic while fresher than ``detections_timeout`` (stamped with the step they
first went out in), else computed within R_s from every robot's latest
localized position, stale ones included; its ground truth (the ground-truth
topic when one is given, else the localization), stamped k * dt.  An agent's
command is forwarded as it arrives, within the velocity limits; a robot is
commanded zero each period while its agent is silent for ``watchdog_timeout``,
while the e-stop is engaged, before the start, after the last step and on
shutdown (SIGINT, SIGTERM).  Nothing can command zero after a SIGKILL: bases
need a command timeout of their own (README, "Before the first run").
"""
import signal
import time

import numpy as np
import rclpy
import yaml
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock as RosClock
from rclpy.clock import ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.qos import (QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile,
                       QoSReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, String

from wasser_agent.ros_spin import make_executor
from wasser_agent.stamps import stamp_ns, time_msg, yaw_quaternion
from wasser_msgs.msg import Detections
from wasser_sim.bridge import (BridgeConfigError, CommandGate, detections_from_positions,
                               load_robots_file, planar_fix, sorted_detections,
                               start_warnings)
from wasser_sim.launch import ESTOP_STATE_TOPIC
from wasser_sim.ros_tools import qos_matching
from wasser_sim.scenario import scenario_from_dict

_LOCALIZATION_MSG = {'odometry': Odometry, 'pose_with_covariance': PoseWithCovarianceStamped}
_COMMAND_MSG = {'twist': Twist, 'twist_stamped': TwistStamped}
#: Zero commands sent to every base on shutdown (reliable, a few for good measure).
_SHUTDOWN_REPEATS = 3


class BridgeNode(Node):
    """The real-robot bridge; see the module docstring for its topics."""

    def __init__(self):
        super().__init__('bridge')
        p = self.declare_parameter
        robots_file = p('robots_file', '', ParameterDescriptor(
            description='robots file: robot ids to real topics, limits (robots.example.yaml)',
            read_only=True)).value
        self.steps = p('steps', 0, ParameterDescriptor(
            description='steps to run, then stop every robot and exit; 0: until stopped',
            integer_range=[IntegerRange(from_value=0, to_value=2**31 - 1)],
            read_only=True)).value
        scenario_yaml = p('scenario_yaml', '', ParameterDescriptor(
            description='scenario YAML text, latched on /wasser/scenario and checked against '
                        'the start positions (empty: none)', read_only=True)).value
        self.expected_subscribers = p('expected_subscribers', 1, ParameterDescriptor(
            description='subscribers each robot topic needs before step 0 '
                        '(agent, plus recorder, plus monitor)',
            integer_range=[IntegerRange(from_value=1, to_value=100)])).value
        self.unwatched_topics = frozenset(p('unwatched_topics', [''], ParameterDescriptor(
            description="the robots' topics one of the extra subscribers (a monitor) does "
                        "not take: they need one fewer; [''] none", read_only=True)).value) - {''}
        self.start_timeout = p('start_timeout', 60.0, ParameterDescriptor(
            description='give up when the team is not connected after this [s]',
            floating_point_range=[FloatingPointRange(from_value=0.1, to_value=1e6)])).value
        if not robots_file:
            raise BridgeConfigError('<file>', "parameter 'robots_file' is required")
        self.config = c = load_robots_file(robots_file)
        self.scenario = scenario_from_dict(yaml.safe_load(scenario_yaml)) \
            if scenario_yaml else None
        # Fixes, detections and odometry go out in the robots file's frame; with
        # frame '' (any localization frame accepted) in the scenario's.
        self.out_frame = c.frame or (self.scenario.frame if self.scenario else 'map')
        if self.scenario is not None and self.scenario.n_robots != c.n_robots:
            raise BridgeConfigError('robots', f'{c.n_robots} robots, but the scenario has '
                                              f'n_robots {self.scenario.n_robots}')
        self.n = c.n_robots
        self.dt_ns = int(round(c.dt * 1e9))
        self.gate = CommandGate(self.n, c.v_max, c.omega_max, c.watchdog_timeout)
        self.done = Future()

        agent_qos = QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE)
        # Robot-side state may come best effort or reliable: a best-effort
        # subscription matches both.  Commands go out reliable, which serves both.
        sensor_qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.BEST_EFFORT,
                                history=QoSHistoryPolicy.KEEP_LAST)
        command_qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_clock = self.create_publisher(Clock, '/clock', agent_qos)
        self.pub_events = self.create_publisher(String, '/wasser/events', agent_qos)
        if scenario_yaml:
            self.pub_scenario = self.create_publisher(String, '/wasser/scenario', latched)
            self.pub_scenario.publish(String(data=scenario_yaml))
        self.pub_fix, self.pub_det, self.pub_gt, self.pub_cmd = [], [], [], []
        self._loc_subs = []       # each robot's localization subscription (_match_latched)
        for spec in c.robots:
            i, ns = spec.robot_id, f'/robot_{spec.robot_id}'
            self.pub_fix.append(self.create_publisher(PoseWithCovarianceStamped, f'{ns}/fix',
                                                      agent_qos))
            self.pub_det.append(self.create_publisher(Detections, f'{ns}/detections',
                                                      agent_qos))
            self.pub_gt.append(self.create_publisher(Odometry, f'{ns}/ground_truth', agent_qos))
            self.pub_cmd.append(self.create_publisher(_COMMAND_MSG[spec.command_type],
                                                      spec.command_topic, command_qos))
            self.create_subscription(Twist, f'{ns}/cmd_vel',
                                     lambda m, i=i: self._on_agent_command(i, m), agent_qos)
            self._loc_subs.append(self.create_subscription(
                _LOCALIZATION_MSG[spec.localization_type], spec.localization_topic,
                lambda m, i=i: self._on_localization(i, m), sensor_qos))
            if spec.detections_topic:
                self.create_subscription(Detections, spec.detections_topic,
                                         lambda m, i=i: self._on_detections(i, m), sensor_qos)
            if spec.ground_truth_topic:
                self.create_subscription(_LOCALIZATION_MSG[spec.ground_truth_type],
                                         spec.ground_truth_topic,
                                         lambda m, i=i: self._on_truth(i, m), sensor_qos)
        if c.estop_topic:
            self.create_subscription(Bool, c.estop_topic, self._on_estop, QoSProfile(
                depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
        # The e-stop's state for the agents (they predict their robots still while held).
        self.pub_estop_state = self.create_publisher(Bool, ESTOP_STATE_TOPIC, latched)
        self.pub_estop_state.publish(Bool(data=False))
        self.localization = [None] * self.n   # (PlanarFix, monotonic receipt time)
        self._loc_stamp = [None] * self.n     # header stamp [ns] of each, where not 0
        #: Per robot (its latest localization, the stamp of the step it first went out
        #: in as a fix): a localization re-sent keeps that stamp (_stamp_of).
        self._first_sent = [(None, None)] * self.n
        self.truth = [None] * self.n          # (x, y, heading)
        #: (ids, ranges, monotonic receipt time) from a robot's detections topic
        self.external = [None] * self.n
        #: Per robot (its latest on-board detections, the stamp of the step they first
        #: went out in): detections re-sent keep that stamp (_stamp_of).
        self._first_det = [(None, None)] * self.n
        self.sent = [(0.0, 0.0)] * self.n     # last command sent to each base
        self.rejected = [0] * self.n
        self.step = 0
        self.t_start = time.monotonic()
        self.t_run = None
        self._last_report = self.t_start
        # Steady-clock timers: this node publishes /clock and must never wait on it.
        self._steady = RosClock(clock_type=ClockType.STEADY_TIME)
        self._start_timer = self.create_timer(0.1, self._wait_for_team, clock=self._steady)
        self._tick_timer = None
        self.get_logger().info(
            f'{self.n} robots from {robots_file}: R_s {c.sensing_range} m, v_max {c.v_max} m/s, '
            f'omega_max {c.omega_max} rad/s, watchdog {c.watchdog_timeout} s, {c.rate} Hz, '
            f'frame {c.frame or "(any)"}, e-stop on {c.estop_topic or "(none)"}, '
            f'{self.steps or "unlimited"} steps; waiting for the team')

    # -- robot side in -------------------------------------------------------------

    def _frame_ok(self, i: int, topic: str, frame_id: str) -> bool:
        if not self.config.frame or not frame_id or frame_id == self.config.frame:
            return True
        self.rejected[i] += 1
        self.get_logger().warning(f'{topic}: frame {frame_id!r} is not the common frame '
                                  f'{self.config.frame!r}; ignored', throttle_duration_sec=5.0)
        return False

    def _planar(self, i: int, topic: str, msg):
        if not self._frame_ok(i, topic, msg.header.frame_id):
            return None
        pose = msg.pose.pose
        spec = self.config.robots[i]
        try:
            return planar_fix((pose.position.x, pose.position.y),
                              (pose.orientation.x, pose.orientation.y, pose.orientation.z,
                               pose.orientation.w), msg.pose.covariance,
                              self.config.min_position_std * spec.noise_scale,
                              self.config.min_heading_std, spec.noise_axis_ratio,
                              spec.noise_orientation)
        except ValueError as exc:
            self.rejected[i] += 1
            self.get_logger().warning(f'{topic}: rejected: {exc}', throttle_duration_sec=5.0)
            return None

    def _on_localization(self, i: int, msg):
        topic = self.config.robots[i].localization_topic
        stamp = stamp_ns(msg.header.stamp)
        latest, now = self.localization[i], time.monotonic()
        # Stale, an older stamp is a source that restarted its clock (a robot rebooted,
        # a simulation reset): taken, or it would be ignored for good.
        current = latest is not None and now - latest[1] <= self.config.localization_timeout
        if stamp and current and self._loc_stamp[i] is not None and stamp <= self._loc_stamp[i]:
            # Best effort over Wi-Fi may reorder: an older pose (or the same one again)
            # is not news, and taking it would move the robot back in time. The robot's
            # own stamps are compared with each other only (no clock sync needed).
            self.rejected[i] += 1
            self.get_logger().warning(
                f'{topic}: a pose stamped {(self._loc_stamp[i] - stamp) * 1e-9:.3f} s '
                'before the latest taken (reordered or repeated); ignored',
                throttle_duration_sec=5.0)
            return
        fix = self._planar(i, topic, msg)
        if fix is not None:
            self.localization[i] = (fix, now)
            self._loc_stamp[i] = stamp or self._loc_stamp[i]

    def _on_truth(self, i: int, msg):
        fix = self._planar(i, self.config.robots[i].ground_truth_topic, msg)
        if fix is not None:
            self.truth[i] = (fix.x, fix.y, fix.heading)

    def _on_detections(self, i: int, msg: Detections):
        try:
            self.external[i] = (*sorted_detections(i, msg.ids, msg.ranges, self.n),
                                time.monotonic())
        except ValueError as exc:
            self.rejected[i] += 1
            self.get_logger().warning(f'{self.config.robots[i].detections_topic}: rejected: '
                                      f'{exc}', throttle_duration_sec=5.0)

    # -- agent side in -------------------------------------------------------------

    def _on_agent_command(self, i: int, msg: Twist):
        cmd, resumed = self.gate.on_command(i, float(msg.linear.x), float(msg.angular.z),
                                            time.monotonic())
        if resumed:
            self._event(f'robot {i}: agent commands again; watchdog released')
        if cmd is not None:
            self._send(i, *cmd)

    def _on_estop(self, msg: Bool):
        if self.gate.set_estop(msg.data):
            self.pub_estop_state.publish(Bool(data=bool(msg.data)))
            if msg.data:
                self._event('e-stop engaged: every robot commanded zero until released')
                for i in range(self.n):
                    self._send(i, 0.0, 0.0)
            else:
                self._event('e-stop released: agent commands go through again')

    # -- outputs -------------------------------------------------------------------

    def _send(self, i: int, v: float, omega: float):
        spec = self.config.robots[i]
        twist = Twist()
        twist.linear.x, twist.angular.z = float(v), float(omega)
        if spec.command_type == 'twist_stamped':
            msg = TwistStamped()
            # The robot side runs on system time (this node's clock), not on /clock.
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = spec.command_frame
            msg.twist = twist
        else:
            msg = twist
        self.pub_cmd[i].publish(msg)
        self.sent[i] = (float(v), float(omega))

    def stop_all(self):
        """Command zero to every robot now (also before the start and after the end)."""
        for i in range(self.n):
            self._send(i, 0.0, 0.0)

    def _event(self, text: str):
        self.get_logger().warning(text)
        self.pub_events.publish(String(data=text))

    def _publish_step(self):
        """Clock, fixes, detections and ground truth of ``self.step``."""
        stamp = time_msg(self.step * self.dt_ns)
        self.pub_clock.publish(Clock(clock=stamp))
        now = time.monotonic()
        c = self.config
        fresh = [loc is not None and now - loc[1] <= c.localization_timeout
                 for loc in self.localization]
        # Every robot where it was last localized, stale or not: one whose localization
        # stopped (its agent then stops it) is still detected there and kept clear of.
        positions = np.full((self.n, 2), np.nan)
        for i, loc in enumerate(self.localization):
            if loc is not None:
                positions[i] = loc[0].x, loc[0].y
        computed = detections_from_positions(positions, c.sensing_range)
        for i, spec in enumerate(c.robots):
            self.pub_gt[i].publish(self._ground_truth(i, stamp))
            det = Detections()
            det.header.stamp, det.header.frame_id = stamp, self.out_frame
            det.robot_id, det.step = i, self.step
            det.sensing_range = float(c.sensing_range)
            # Ranges computed from the localizations are not a measurement: the agents'
            # range gate would check the beliefs against their own noisy inputs (43 of
            # ~3 600 honest beliefs refused in a 4-robot run). Only a sensor's count.
            ids, ranges = computed[i][0], []
            if spec.detections_topic:
                ext = self.external[i]
                if ext is not None and now - ext[2] <= c.detections_timeout:
                    # Stamped with the step they first went out in: the agents' range
                    # gate allows for the motion since (v_max times the stamps' gap).
                    ids, ranges = ext[0], ext[1]
                    det.header.stamp = _stamp_of(self._first_det, i, ext, stamp)
                elif self.step % max(1, int(c.rate)) == 0:
                    # A silent sensor must not leave the robot blind to its neighbours
                    # (no collision rows for them) or keep steering it by old ranges.
                    self.get_logger().warning(
                        f'robot {i}: no detections on {spec.detections_topic} for more '
                        f'than {c.detections_timeout} s; sending those computed from the '
                        'localizations (no ranges)', throttle_duration_sec=5.0)
            det.ids, det.ranges = ids, ranges
            self.pub_det[i].publish(det)
            if fresh[i]:
                # Stamped with the step it first went out in: re-sent (its source slower
                # than rate), the agent reads it as no new measurement and predicts.
                self.pub_fix[i].publish(self._fix(
                    self.localization[i][0],
                    _stamp_of(self._first_sent, i, self.localization[i], stamp)))
            elif self.step % max(1, int(c.rate)) == 0:
                self.get_logger().warning(
                    f'robot {i}: no localization on {spec.localization_topic} for more than '
                    f'{c.localization_timeout} s; no fix sent', throttle_duration_sec=5.0)

    def _fix(self, fix, stamp) -> PoseWithCovarianceStamped:
        msg = PoseWithCovarianceStamped()
        msg.header.stamp, msg.header.frame_id = stamp, self.out_frame
        pose = msg.pose.pose
        pose.position.x, pose.position.y = fix.x, fix.y
        pose.orientation.z, pose.orientation.w = yaw_quaternion(fix.heading)
        msg.pose.covariance = fix.covariance36()
        return msg

    def _ground_truth(self, i: int, stamp) -> Odometry:
        if self.truth[i] is not None:
            x, y, th = self.truth[i]
        else:
            fix = self.localization[i][0]
            x, y, th = fix.x, fix.y, fix.heading
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id = stamp, self.out_frame
        odom.child_frame_id = f'robot_{i}/base_link'
        odom.pose.pose.position.x, odom.pose.pose.position.y = float(x), float(y)
        odom.pose.pose.orientation.z, odom.pose.pose.orientation.w = yaw_quaternion(th)
        odom.twist.twist.linear.x, odom.twist.twist.angular.z = self.sent[i]
        return odom

    # -- start-up ------------------------------------------------------------------

    def _missing(self):
        """What the team still lacks before step 0, one line per missing piece."""
        extra = self.expected_subscribers - 1

        def listeners(topic):
            return extra - (topic in self.unwatched_topics)
        now = time.monotonic()
        out = []
        for i, spec in enumerate(self.config.robots):
            loc = self.localization[i]
            # A latched source (AMCL) publishes after motion only, and every base is
            # held at zero until step 0: its kept pose stays current until then.
            if loc is None or (now - loc[1] > self.config.localization_timeout
                               and not self._latched(i)):
                out.append(f'robot {i}: no localization on {spec.localization_topic} as '
                           f'{spec.localization_type} in frame {self.config.frame or "(any)"} '
                           f'(wrong topic, type or frame?)')
            if spec.ground_truth_topic and self.truth[i] is None:
                out.append(f'robot {i}: no ground truth on {spec.ground_truth_topic}')
            if self.pub_cmd[i].get_subscription_count() < 1:
                out.append(f'robot {i}: nothing subscribes to {spec.command_topic} as '
                           f'{spec.command_type} (wrong topic or type? base driver down?)')
            ns = f'/robot_{i}'
            if self.pub_fix[i].get_subscription_count() < 1 + listeners('fix') or \
                    self.pub_det[i].get_subscription_count() < 1 + listeners('detections') or \
                    self.count_publishers(f'{ns}/cmd_vel') < 1 or \
                    self.count_subscribers(f'{ns}/belief') < self.n - 1 + listeners('belief') or \
                    self.count_subscribers(f'{ns}/safety_status') < listeners('safety_status') or \
                    self.count_subscribers(f'{ns}/cmd_vel') < 1 + listeners('cmd_vel') or \
                    self.pub_gt[i].get_subscription_count() < listeners('ground_truth'):
                out.append(f'robot {i}: agent {ns} (or the recorder) not connected yet')
        return out

    def _latched(self, i: int) -> bool:
        return self._loc_subs[i].qos_profile.durability == \
            QoSDurabilityPolicy.TRANSIENT_LOCAL

    def _match_latched(self, i: int):
        """Before step 0: subscribe to robot ``i``'s localization as latched where its
        publishers all are (transient local, as AMCL's ``amcl_pose``): such a source
        publishes when its filter updates, after motion, so a robot standing still at
        the start is heard of only through the sample its publisher keeps."""
        sub = self._loc_subs[i]
        if self._latched(i):
            return
        infos = self.get_publishers_info_by_topic(sub.topic_name)
        qos = qos_matching(infos, depth=1)
        if not infos or qos.durability != QoSDurabilityPolicy.TRANSIENT_LOCAL:
            return
        self.destroy_subscription(sub)
        spec = self.config.robots[i]
        self._loc_subs[i] = self.create_subscription(
            _LOCALIZATION_MSG[spec.localization_type], spec.localization_topic,
            lambda m: self._on_localization(i, m), qos)
        self.get_logger().info(f'robot {i}: {spec.localization_topic} is latched (transient '
                               'local): taking its kept sample too')

    def _wait_for_team(self):
        if self.done.done():
            return
        now = time.monotonic()
        for i, loc in enumerate(self.localization):
            if loc is None:
                self._match_latched(i)
        missing = self._missing()
        if not missing:
            self._start_timer.cancel()
            self._start(now)
            return
        self.stop_all()     # hold every base still while waiting
        if now - self.t_start > self.start_timeout:
            self._event(f'team not connected after {self.start_timeout} s; giving up: '
                        + '; '.join(missing))
            self._start_timer.cancel()
            self.done.set_result(2)
        elif now - self._last_report > 5.0:
            self._last_report = now
            self.get_logger().info('waiting for: ' + '; '.join(missing))

    def _start(self, now: float):
        self.get_logger().info(f'team connected after {now - self.t_start:.1f} s; step 0')
        for i, loc in enumerate(self.localization):
            if self._latched(i):      # held still until now (_missing): current now
                self.localization[i] = (loc[0], now)
        if self.scenario is not None:
            positions = [(loc[0].x, loc[0].y) for loc in self.localization]
            for text in start_warnings(positions, self.scenario):
                self._event(f'start check: {text}')
        self.t_run = now
        self.gate.start(now)
        self._publish_step()
        self._tick_timer = self.create_timer(self.config.dt, self._tick, clock=self._steady)

    # -- running -------------------------------------------------------------------

    def _tick(self):
        if self.done.done():
            return
        now = time.monotonic()
        held, tripped = self.gate.tick(now)
        for i in tripped:
            self._event(f'robot {i}: no command from its agent for more than '
                        f'{self.config.watchdog_timeout} s; commanding zero')
        for i in held:
            self._send(i, 0.0, 0.0)
        self.step += 1
        if self.step % 100 == 0:
            rate = self.step / max(now - self.t_run, 1e-9)
            total = self.steps or 'unlimited'
            self.get_logger().info(f'step {self.step}/{total} ({rate:.1f} steps/s)')
        if self.steps and self.step >= self.steps:
            self.gate.finish()
            self.stop_all()
            stamp = time_msg(self.step * self.dt_ns)
            self.pub_clock.publish(Clock(clock=stamp))
            for i in range(self.n):
                self.pub_gt[i].publish(self._ground_truth(i, stamp))
            elapsed = now - self.t_run
            self.get_logger().info(f'done: {self.step} steps in {elapsed:.1f} s '
                                   f'({self.step / max(elapsed, 1e-9):.1f} steps/s); '
                                   f'every robot commanded zero')
            self.done.set_result(0)
        else:
            self._publish_step()


def _stamp_of(first, i: int, received, stamp):
    """The stamp of the step in which ``received`` (robot ``i``'s latest message of a
    kind, held as it came) first went out; ``stamp`` (this step's) when this is that
    step.  ``first[i]`` keeps (that message, its stamp)."""
    if first[i][0] is not received:
        first[i] = (received, stamp)
    return first[i][1]


def main(args=None):
    """Run the bridge for its steps (or until SIGINT/SIGTERM); every robot is left at zero."""
    # Our own SIGINT/SIGTERM handlers: rclpy's would shut the context down before
    # the zero commands could go out.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = {'signal': None}

    def on_signal(signum, _frame):
        stop['signal'] = signum

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = None
    status = 1
    try:
        try:
            node = BridgeNode()
        except ValueError as exc:   # a bad robots file or scenario: say which field
            get_logger('bridge').fatal(str(exc))
            raise SystemExit(2) from None
        executor = make_executor(node)
        # Bounded slices (ros_spin: the EventsExecutor hangs without a timeout); a
        # signal is noticed within one slice.
        while rclpy.ok() and not node.done.done() and stop['signal'] is None:
            executor.spin_until_future_complete(node.done, timeout_sec=0.1)
        if node.done.done():
            status = node.done.result()
        else:
            status = 130
            node.gate.finish()
            node._event(f'stopping on signal {stop["signal"]}: every robot commanded zero')
        for _ in range(_SHUTDOWN_REPEATS):
            node.stop_all()
            deadline = time.monotonic() + 0.1
            while time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.02)
        node.get_logger().info(f'zero sent to every robot {_SHUTDOWN_REPEATS} times; '
                               'shutting down')
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 130
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    raise SystemExit(status)


if __name__ == '__main__':
    main()
