"""Monitor node: what a run recorded without a bag still needs for its verdict.

Node ``monitor`` (``wasser run --no-record``) listens to every topic the recorder
would, so that the simulator (its ``record_node``) or the bridge
(``expected_subscribers``) waits for it before step 0, and keeps in memory only the
arrays a bag would give :func:`wasser_eval.run_data.from_bag`: true poses, beliefs and
safety status per step, plus per robot the fixes it was sent, the steps it decided and
its rejection counters.  Its summary (:mod:`wasser_eval.run_summary`) is scored by
the very code that scores a bag, and written to ``output`` when the last step's ground
truth is in and again on SIGINT/SIGTERM, once what was still queued is taken in.

=============================  ========================================  ===
``/clock``                     rosgraph_msgs/Clock                       in
``/wasser/events``             std_msgs/String                           in
``/robot_<i>/ground_truth``    nav_msgs/Odometry                         in (not with
                                                                         ``team_truth_topic``)
``<team_truth_topic>``         geometry_msgs/PoseArray: pose i robot i's in (when given)
``/robot_<i>/belief``          wasser_msgs/Belief                        in (not with
                                                                         ``team_beliefs_topic``)
``<team_beliefs_topic>``       wasser_msgs/TeamBeliefs                   in (when given)
``/robot_<i>/safety_status``   wasser_msgs/SafetyStatus                  in
``/robot_<i>/fix``             geometry_msgs/PoseWithCovarianceStamped   in (counted; not with
                                                                         ``count_fixes`` false)
``/robot_<i>/detections``      wasser_msgs/Detections                    in (Foxglove only)
=============================  ========================================  ===

It does not take ``cmd_vel`` (the status carries the command) nor, unless it serves
Foxglove, the detections: every reader costs each publisher a delivery a step. Given
``team_truth_topic`` (the simulator's ``/wasser/ground_truth``) it takes the team's
poses from there, one message a step instead of N (not when serving Foxglove, whose
view shows each robot's Odometry); given ``team_beliefs_topic`` (a belief relay's, or a
team_node's holding the whole team), the team's beliefs likewise.  The
simulator waits for it on :func:`watched_topics` only (its ``record_topics``).

With ``foxglove_port`` >= 0 it also serves the run to Foxglove from these messages
(:func:`wasser_eval.foxglove_node.declare_live_view`; ``wasser run --no-record
--foxglove``).
"""
import signal
import sys
import time

import numpy as np
import rclpy
import yaml
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from wasser_agent.ros_spin import make_executor, spin_until
from wasser_agent.stamps import stamp_ns
from wasser_agent.cdr import READ_ERRORS, CdrReader, read_pose_array
from wasser_eval.foxglove_node import RAW_DECODERS, declare_live_view
from wasser_eval.run_data import RunData
from wasser_eval.run_summary import FIX_GATES, fix_rejections, summarize, write_summary
from wasser_msgs.msg import Belief, Detections, SafetyStatus, TeamBeliefs

#: What the monitor reads of each message kind it keeps (the fields from_bag reads).
_FIELDS = {
    'truth': (Odometry, ('header.stamp.sec', 'header.stamp.nanosec', 'pose.pose.position.x',
                         'pose.pose.position.y', 'pose.pose.orientation.z',
                         'pose.pose.orientation.w')),
    'belief': (Belief, ('step', 'x', 'y', 'covariance', 'fix_x', 'fix_y', 'fix_covariance')),
    'team': (TeamBeliefs, ('step', 'robot_id', 'x', 'y', 'covariance', 'fix_x', 'fix_y',
                           'fix_covariance')),
    'status': (SafetyStatus, ('step', 'rejected_messages', *FIX_GATES, 'u_nominal',
                              'u_applied', 'fallback', 'min_barrier')),
}
#: Queue depth: a whole team's lockstep step arrives as one burst.
DEPTH = 1000
#: On SIGINT/SIGTERM, take in messages until none came for this long [s] ...
DRAIN_QUIET_S = 0.3
#: ... but no longer than this [s] (the run's grace period is 5 s).
DRAIN_MAX_S = 2.0


def watched_topics(foxglove: bool, fixes: bool = True, team_truth: bool = False,
                   team_beliefs: bool = False) -> list:
    """The robots' topics (relative to their namespace) the monitor takes."""
    return (['fix'] if fixes else []) + ([] if team_truth else ['ground_truth']) + (
        [] if team_beliefs else ['belief']) + ['safety_status'] + (
        ['detections'] if foxglove else [])


class Monitor(Node):
    """Keep a run's per-step arrays and counts; write its summary (module docstring)."""

    def __init__(self):
        super().__init__('monitor')
        scenario_yaml = self.declare_parameter('scenario_yaml', '', ParameterDescriptor(
            description='the run scenario as YAML text (required)', read_only=True)).value
        self.output = self.declare_parameter('output', '', ParameterDescriptor(
            description='summary JSON file to write (required)', read_only=True)).value
        if not scenario_yaml or not self.output:
            raise ValueError("parameters 'scenario_yaml' and 'output' are required")
        self.count_fixes = self.declare_parameter('count_fixes', True, ParameterDescriptor(
            description="take every robot's fix topic to count the fixes it was sent; "
                        'false: the simulator sends one with each ground truth, count those',
            read_only=True)).value
        team_truth = self.declare_parameter('team_truth_topic', '', ParameterDescriptor(
            description="take the team's ground truth from this geometry_msgs/PoseArray "
                        "topic (pose i robot i's) instead of each robot's ground_truth; "
                        'empty: each robot\'s (always so when serving Foxglove)',
            read_only=True)).value
        team_beliefs = self.declare_parameter('team_beliefs_topic', '', ParameterDescriptor(
            description="take the team's beliefs from this wasser_msgs/TeamBeliefs topic "
                        "instead of each robot's belief; empty: each robot's (always so "
                        'when serving Foxglove)', read_only=True)).value
        self.scenario = yaml.safe_load(scenario_yaml)
        n, steps = int(self.scenario['n_robots']), int(self.scenario['steps'])
        self.n, self.steps = n, steps
        self.dt_ns = int(round(float(self.scenario['dt']) * 1e9))
        self.poses = np.full((steps + 1, n, 3), np.nan)
        self.means, self.fixes = np.full((steps, n, 2), np.nan), np.full((steps, n, 2), np.nan)
        self.covs = np.full((steps, n, 2, 2), np.nan)
        self.fix_covs = np.full((steps, n, 2, 2), np.nan)
        self.u_nom, self.u = np.full((steps, n, 2), np.nan), np.full((steps, n, 2), np.nan)
        self.fallback = np.zeros((steps, n), bool)
        self.min_barrier = np.full((steps, n), np.nan)
        self.decided = np.zeros((steps, n), bool)
        self.fix_count = [0] * n
        self.rejected = [0] * n
        self.fix_rejected = [0] * n
        self.events = []
        self.view = declare_live_view(self, self.scenario, RAW_DECODERS)
        # Raw subscriptions: of each message only the fields the summary keeps are read
        # from its bytes (1-5 us, where rclpy builds every nested object: 17-39 us).
        self._read = {kind: CdrReader(cls, fields, deserialize_message)
                      for kind, (cls, fields) in _FIELDS.items()}
        self.written_final = False
        self.last_message = time.monotonic()    # steady time of the latest message [s]
        qos = QoSProfile(depth=DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._qos = qos
        # The agents offer their belief and status transient local: a sample published
        # before the agent's publisher has matched this subscription still arrives.
        latched = QoSProfile(depth=DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(String, '/wasser/events', self._on_event, qos)
        self._from_agents = []   # subscriptions to what the agents (and the team truth) publish
        self.team_truth = team_truth if self.view is None else ''
        self._bad_team_truth = 0
        if self.team_truth:
            self._from_agents.append(self.create_subscription(
                PoseArray, self.team_truth, self._on_team_truth, qos, raw=True))
        self.team_beliefs = team_beliefs if self.view is None else ''
        if self.team_beliefs:
            self._from_agents.append(self.create_subscription(
                TeamBeliefs, self.team_beliefs,
                lambda r: self._on_team_beliefs(self._read['team'].message(r)), latched,
                raw=True))
        for i in range(n):
            ns = f'/robot_{i}'
            sub = self.create_subscription
            read = self._read
            if not self.team_truth:
                sub(Odometry, f'{ns}/ground_truth',
                    lambda r, i=i: self._on_truth(i, read['truth'].message(r), r), qos,
                    raw=True)
            if not self.team_beliefs:
                self._from_agents.append(sub(
                    Belief, f'{ns}/belief',
                    lambda r, i=i: self._on_belief(i, read['belief'].message(r), r), latched,
                    raw=True))
            self._from_agents += [
                sub(SafetyStatus, f'{ns}/safety_status',
                    lambda r, i=i: self._on_status(i, read['status'].message(r), r), latched,
                    raw=True)]
            if self.count_fixes:
                sub(PoseWithCovarianceStamped, f'{ns}/fix', lambda r, i=i: self._on_fix(i), qos,
                    raw=True)
            if self.view is not None:
                sub(Detections, f'{ns}/detections',
                    lambda r, i=i: self.view.put(i, 'detections', r), qos, raw=True)
        self.get_logger().info(f'watching {n} robots for {steps} steps; summary to '
                               f'{self.output}')
        # The simulator starts step 0 once this node listens to /clock: subscribe there
        # only when every agent's publisher is matched, or a short run under load ends
        # before the monitor hears a robot at all (0 of 60 decisions counted).
        self._clock_sub = None
        self._ready_timer = self.create_timer(0.05, self._subscribe_clock_when_matched)

    def _subscribe_clock_when_matched(self):
        if all(sub.get_publisher_count() >= 1 for sub in self._from_agents):
            self._ready_timer.cancel()
            self._clock_sub = self.create_subscription(Clock, '/clock', lambda m: None,
                                                       self._qos)

    # -- callbacks: the fields from_bag reads, into the same arrays ---------------------

    def _on_truth(self, i: int, msg, raw: bytes):
        self.last_message = time.monotonic()
        k = int(round(stamp_ns(msg.header.stamp) / self.dt_ns))
        if 0 <= k <= self.steps:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            self._truth(k, i, p.x, p.y, q.z, q.w)
            if self.view is not None:
                self.view.truth(i, raw)
            self._final(k)

    def _on_team_truth(self, raw: bytes):
        """The team's ground truth of a step: pose i robot i's (the simulator's
        ``/wasser/ground_truth``)."""
        self.last_message = time.monotonic()
        try:
            sec, nsec, _, poses = read_pose_array(raw)
        except READ_ERRORS:
            poses = None
        if poses is None or len(poses) != self.n:
            self._bad_team_truth += 1
            if self._bad_team_truth == 1:
                self.get_logger().warning(
                    f'{self.team_truth}: a message that is not {self.n} poses '
                    '(dropped; so are any more)')
            return
        k = int(round((sec * 1_000_000_000 + nsec) / self.dt_ns))
        if 0 <= k <= self.steps:
            for i, (x, y, _, _, _, qz, qw) in enumerate(poses.tolist()):
                self._truth(k, i, x, y, qz, qw)
            self._final(k)

    def _truth(self, k: int, i: int, x: float, y: float, qz: float, qw: float):
        """Robot ``i``'s true pose at step ``k``, from its planar quaternion."""
        if not self.count_fixes and k < self.steps and np.isnan(self.poses[k, i, 0]):
            self.fix_count[i] += 1      # the simulator's fix of step k went with it
        self.poses[k, i] = x, y, 2.0 * np.arctan2(qz, qw)

    def _final(self, k: int):
        """Write the summary once the last step's every true pose is in."""
        if k == self.steps and not self.written_final and np.isfinite(self.poses[k]).all():
            self.written_final = True
            self.write()

    def _on_belief(self, i: int, b, raw: bytes):
        self.last_message = time.monotonic()
        k = int(b.step)
        if 0 <= k < self.steps:
            self.means[k, i] = b.x, b.y
            self.covs[k, i] = np.asarray(b.covariance, float).reshape(2, 2)
            self.fixes[k, i] = b.fix_x, b.fix_y
            self.fix_covs[k, i] = np.asarray(b.fix_covariance, float).reshape(2, 2)
        if self.view is not None:
            self.view.put(i, 'belief', raw)

    def _on_team_beliefs(self, t):
        """A step's beliefs of the team in one TeamBeliefs (entry e robot_id[e]'s); an
        entry of an unknown robot, or arrays of other lengths, are dropped."""
        self.last_message = time.monotonic()
        k, ids, n = int(t.step), list(t.robot_id), self.n
        e = len(ids)
        if not 0 <= k < self.steps or not (
                len(t.x) == len(t.y) == len(t.fix_x) == len(t.fix_y) == e
                and len(t.covariance) == len(t.fix_covariance) == 4 * e):
            return
        rows = [r for r, i in enumerate(ids) if 0 <= i < n]
        idx = [ids[r] for r in rows]
        self.means[k, idx] = np.column_stack([np.asarray(t.x)[rows], np.asarray(t.y)[rows]])
        self.covs[k, idx] = np.asarray(t.covariance, float).reshape(e, 2, 2)[rows]
        self.fixes[k, idx] = np.column_stack([np.asarray(t.fix_x)[rows],
                                              np.asarray(t.fix_y)[rows]])
        self.fix_covs[k, idx] = np.asarray(t.fix_covariance, float).reshape(e, 2, 2)[rows]

    def _on_status(self, i: int, st, raw: bytes):
        self.last_message = time.monotonic()
        k = int(st.step)
        self.rejected[i] = max(self.rejected[i], int(st.rejected_messages))
        self.fix_rejected[i] = max(self.fix_rejected[i], fix_rejections(st))
        if 0 <= k < self.steps:
            self.u_nom[k, i] = st.u_nominal
            self.u[k, i] = st.u_applied
            self.fallback[k, i] = bool(st.fallback)
            self.min_barrier[k, i] = st.min_barrier
            self.decided[k, i] = True
        if self.view is not None:
            self.view.put(i, 'safety_status', raw)

    def _on_fix(self, i: int):
        self.last_message = time.monotonic()
        self.fix_count[i] += 1

    def _on_event(self, msg: String):
        self.events.append(msg.data)

    # -- summary ---------------------------------------------------------------------------

    def run_data(self):
        """The arrays as :func:`wasser_eval.run_data.from_bag` cuts them, or None (< 2 steps)."""
        complete = np.isfinite(self.poses).all(axis=(1, 2))
        last = int(np.argmin(complete)) - 1 if not complete.all() else self.steps
        if last < 1:
            return None
        cut = slice(0, last)
        return RunData(self.scenario, self.poses[:last + 1].copy(), self.means[cut],
                       self.covs[cut], self.fixes[cut], self.fix_covs[cut], self.u_nom[cut],
                       self.u[cut], self.fallback[cut], self.min_barrier[cut],
                       last < self.steps, 'monitor')

    def write(self):
        run = self.run_data()
        if run is None:
            summary = {'source': 'monitor',
                       'error': "fewer than two steps with every robot's ground truth seen"}
        else:
            summary = summarize(run, self.fix_count, self.decided.sum(axis=0), self.rejected,
                                self.fix_rejected, self.events, 'monitor')
        write_summary(self.output, summary)


def main(args=None):
    """Watch until SIGINT or SIGTERM, take in what is still queued, then write the summary."""
    # rclpy's own handlers would shut the context down at once, and what DDS still
    # holds for this node (the last steps' status, on a loaded machine) would be lost:
    # a signal only asks the loop to drain and stop.
    stop = Future()

    def ask_stop(signum, frame):
        if not stop.done():
            stop.set_result(signum)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, ask_stop)
    signal.signal(signal.SIGTERM, ask_stop)
    node = None
    status = 0
    try:
        try:
            node = Monitor()
        except (KeyError, TypeError, ValueError, yaml.YAMLError) as err:
            get_logger('monitor').fatal(str(err))
            status = 1
        else:
            executor = make_executor(node)
            spin_until(executor, stop)
            # Drain: until nothing arrived for DRAIN_QUIET_S, at most DRAIN_MAX_S.
            deadline = time.monotonic() + DRAIN_MAX_S
            while time.monotonic() < deadline and \
                    time.monotonic() - node.last_message < DRAIN_QUIET_S:
                executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            try:
                node.write()    # before any DDS teardown, which has been seen to hang
                if node.view is not None:
                    node.get_logger().info(f'served {node.view.close()} steps to Foxglove')
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(status)


if __name__ == '__main__':
    main()
