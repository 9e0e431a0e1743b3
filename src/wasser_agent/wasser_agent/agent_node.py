"""Agent node: one robot's belief, nominal law and safety filter on ROS 2 topics.

Runs under the robot's namespace (``__ns:=/robot_3``). Topics, relative to it:

=====================  ==================================  =========================
``fix``                geometry_msgs/PoseWithCovarianceStamped  in: localization fix
``detections``         wasser_msgs/Detections              in: range sensor
``/robot_<j>/belief``  wasser_msgs/Belief                  in: teammates' beliefs (those
                                                           in the same process: in
                                                           process, :mod:`team_node`;
                                                           with ``team_beliefs_topic``:
                                                           from the belief relay)
``belief``             wasser_msgs/Belief                  out: own belief
``cmd_vel``            geometry_msgs/Twist                 out: unicycle command
``safety_status``      wasser_msgs/SafetyStatus            out: filter report, step k
``estop_state_topic``  std_msgs/Bool                       in: e-stop holds the robots
=====================  ==================================  =========================

It acts only on what arrives on these topics, never on ground truth. In
lockstep mode it computes step k's command once its own fix and detections of
step k and the step-k beliefs of every robot it detects have arrived (or after
``neighbor_timeout``); in real-time mode it acts on each fix with the latest
beliefs it has (a fix re-sent with the stamp of the one it last took is no new
measurement: it predicts through that step, :meth:`AgentNode.repeats`). The decision
itself is :class:`wasser_agent.agent_core.AgentCore`.

Its clock for the stamp checks (:meth:`AgentNode.now_ns`) is the node's (``/clock``
with ``use_sim_time``) in real time; in lockstep it is the stamp of the latest step it
began (a fix and detections of one stamp, the simulator's time) plus one period, so
that a lockstep agent needs no ``/clock`` (``wasser run`` starts it with
``use_sim_time:=false``): one message a step fewer to wake up for.
"""
import collections
import math
import random
import signal
import time
from dataclasses import fields
from types import SimpleNamespace

import numpy as np
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_service import ParameterService
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Bool

from wasser_agent.belief_relay_node import team_beliefs_qos, unpack_team_beliefs
from wasser_agent.ros_spin import make_executor, spin_until
from wasser_agent.agent_core import AgentConfig, AgentCore, FixRejected, NeighborBelief
from wasser_agent.cdr import READ_ERRORS, CdrReader, CdrWriter, message_paths
from wasser_agent.inputs import (GATE_CAUSES, QUATERNION, CheckedBelief, check_belief,
                                 check_belief_rows, check_belief_values, check_fix,
                                 check_quaternion,
                                 check_stamp, clean_detections, detection_ranges,
                                 inflate_for_age)
from wasser_agent.process_cpu import ProcessCpu
from wasser_agent.stamps import planar_yaw, stamp_ns
from wasser_msgs.msg import Belief, Detections, SafetyStatus, TeamBeliefs

#: This process's CPU time over its agents' decisions, logged at its end (process_cpu).
PROCESS_CPU = ProcessCpu()

#: Descriptions and ranges of the AgentConfig parameters (units in brackets).
PARAMETER_DOCS = {
    'controller': 'nominal law: wasserstein (eqs. 5-6/20-21), distance (2-3), gps [24]',
    'task': 'rendezvous, formation (circle) or target',
    'belief': 'ekf: publish the filtered belief; raw: publish the fix itself (paper setting)',
    'n_robots': 'team size: teammates are robot_0 .. robot_<n-1>',
    'dt': 'control period [s]',
    'd_th': 'threshold distance d_th of eqs. (3), (6), (7) [m]',
    'eps': 'chance-constraint level of eq. (7)',
    'law': "spacing: weights vanish at the safe spacing (default); paper: eqs. as written",
    'safety_buffer': 'margin added to d_th in the CBF [m]; < 0: derived from the belief '
                     'jitter (docs/safety.md eq. B1)',
    'barrier_sigmas': 'standard deviations of belief jitter the derived buffer absorbs',
    'spacing_slack': "rest length of the 'spacing' law beyond the CBF margin [m]",
    'unicycle_mapping': 'lookahead: control a point l ahead of the wheel axis; remark2: paper',
    'lookahead': 'distance l of the controlled point ahead of the wheel axis [m]',
    'cbf_gain': 'gain of alpha(h) = cbf_gain * h [1/s]',
    'sensing_range': 'range-sensor reach R_s [m]',
    'connectivity': 'preserve the sensing-graph edges with the CBF-QP',
    'connectivity_margin': 'edges are kept within R_s minus this [m]',
    'arena': 'arena bounds xmin, xmax, ymin, ymax [m]',
    'boundary_margin': 'means stay this far inside the arena [m]',
    'obstacles': 'static circular obstacles, flat list x0, y0, r0, x1, ... [m]',
    'obstacle_d_th': 'clearance to obstacle surfaces [m]',
    'safety': 'CBF-QP safety filter on (false only for comparisons)',
    'clip_speed': 'clip v so the motion along the heading meets the CBF rows',
    'max_neighbors': 'neighbour rows reserved in the local QP (closest kept beyond)',
    'formation_radius': 'circle formation radius [m]',
    'formation_slots': 'circle slot of each robot, a permutation of 0..N-1 (empty: the ids)',
    'formation_centre': 'pinned circle centre [x, y] (m); empty: free (the team agrees on it)',
    'target': 'common target x, y [m] (task target)',
    'k_consensus': 'gain on the consensus / formation sum (paper law)',
    'k_spacing': "spring gain of the 'spacing' law [1/s]",
    'k_target': 'target attraction gain [1/s]',
    'target_speed_cap': 'cap on the target attraction [m/s]',
    'weight_floor': 'floor of the weight denominator W2 - d_th [m]',
    'k_omega': 'Remark 2 heading gain [rad/m]',
    'v_max': 'linear speed limit [m/s]',
    'omega_max': 'angular speed limit [rad/s]',
    'process_noise': 'EKF position process noise std per step [m]',
    'process_heading_noise': 'EKF heading process noise std per step [rad]',
    'c_min': 'Assumption 1 lower eigenvalue bound of C_i [m^2]',
    'c_max': 'Assumption 1 upper eigenvalue bound of C_i [m^2]',
    'gate_false_alarm': 'false-alarm probability per test of the chi-square innovation and '
                        'range gates (0: off; docs/safety.md, Input plausibility gates)',
    'gate_reset_after': 're-initialise the EKF from the fix after this many consecutive '
                        'innovation-gate rejections',
    'arena_gate_margin': 'fixes outside the arena by more than this are refused [m]',
    'covariance_gate_factor': 'covariances with an eigenvalue above factor * c_max or below '
                              'c_min / factor are refused',
    'range_noise': 'standard deviation of the range sensor the range gate allows for [m]',
}
#: Each rejection cause is logged at most once per this period [s].
REJECT_LOG_PERIOD_S = 5.0
#: A TeamBeliefs of up to this many rows is checked row by row (in floats), a larger
#: one in columns (numpy): the same reasons and numbers (test_fix_clock).
ROWS_ONE_BY_ONE = 16

# The agent subscribes and publishes raw (wasser_agent.cdr): its inputs are read into
# namespaces with their messages' attribute paths, its outputs packed from values.
# rclpy's message objects cost an agent more per period than its own step does.
_READ = {cls: CdrReader(cls, message_paths(cls), deserialize_message)
         for cls in (PoseWithCovarianceStamped, Detections, Belief, TeamBeliefs)}
_BELIEF, _STATUS, _TWIST = CdrWriter(Belief), CdrWriter(SafetyStatus), CdrWriter(Twist)
_STOP = _TWIST.pack([0.0] * 6)


def _raw(cls, callback, reject):
    """``callback`` taking the namespace :class:`CdrReader` reads from raw ``cls`` bytes;
    bytes that do not read as one (truncated, not UTF-8 where a string is) go to
    ``reject`` with the cause instead."""
    read = _READ[cls].message
    cause = f'malformed {cls.__name__}'

    def run(raw):
        try:
            msg = read(raw)
        except READ_ERRORS as exc:
            reject(f'{cause} ({type(exc).__name__})')
            return
        callback(msg)
    return run


def belief_record(sec, nanosec, frame, robot_id, step, own) -> SimpleNamespace:
    """A belief as the agents keep and publish it: a wasser_msgs/Belief's attributes
    (arrays as tuples) from ``own`` (AgentCore.on_fix's), stamped ``sec``, ``nanosec``."""
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec),
                               frame_id=frame),
        robot_id=robot_id, step=step, x=float(own.mean[0]), y=float(own.mean[1]),
        covariance=tuple(own.cov.reshape(4).tolist()), heading=float(own.heading),
        heading_variance=float(own.heading_var), covariance_clamped=bool(own.clamped),
        fix_x=float(own.fix[0]), fix_y=float(own.fix[1]),
        fix_covariance=tuple(own.fix_cov.reshape(4).tolist()),
        meeting_point=(float(own.meeting[0]), float(own.meeting[1])))


def belief_bytes(b) -> bytes:
    """The serialized wasser_msgs/Belief of a :func:`belief_record`."""
    return _BELIEF.pack([b.header.stamp.sec, b.header.stamp.nanosec, b.header.frame_id,
                         b.robot_id, b.step, b.x, b.y, *b.covariance, b.heading,
                         b.heading_variance, b.covariance_clamped, b.fix_x, b.fix_y,
                         *b.fix_covariance, *b.meeting_point])


_POSITIVE = ('dt', 'd_th', 'cbf_gain', 'sensing_range', 'v_max', 'omega_max', 'k_omega',
             'weight_floor', 'c_min', 'c_max')


def _descriptor(name, default):
    desc = ParameterDescriptor(description=PARAMETER_DOCS.get(name, name))
    if isinstance(default, float) and not isinstance(default, bool):
        low = 1e-9 if name in _POSITIVE else (-1.0 if name == 'safety_buffer' else 0.0)
        high = 0.4999 if name == 'eps' else 1e6
        desc.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    elif isinstance(default, int) and not isinstance(default, bool):
        desc.integer_range = [IntegerRange(from_value=1, to_value=1000)]
    return desc


def config_from_parameters(node: Node) -> AgentConfig:
    """Declare one parameter per AgentConfig field (with its default) and build the config."""
    defaults = AgentConfig()
    values = {}
    for f in fields(AgentConfig):
        default = getattr(defaults, f.name)
        if f.name == 'obstacles':
            # A typed declaration: an empty list has no type of its own in ROS 2.
            param = node.declare_parameter(f.name, Parameter.Type.DOUBLE_ARRAY,
                                           _descriptor(f.name, default))
            flat = list(param.value) if param.value is not None else []
            if len(flat) % 3:
                raise ValueError('parameter obstacles: length must be a multiple of 3 '
                                 '(x, y, r per obstacle)')
            values[f.name] = [flat[i:i + 3] for i in range(0, len(flat), 3)]
            continue
        if f.name in ('formation_slots', 'formation_centre'):
            # Typed declarations: an empty list has no type of its own in ROS 2.
            kind = (Parameter.Type.INTEGER_ARRAY if f.name == 'formation_slots'
                    else Parameter.Type.DOUBLE_ARRAY)
            param = node.declare_parameter(f.name, kind, _descriptor(f.name, default))
            values[f.name] = tuple(param.value) if param.value is not None else ()
            continue
        if isinstance(default, tuple):
            default = [float(v) for v in default]
        values[f.name] = node.declare_parameter(f.name, default,
                                                _descriptor(f.name, default)).value
    for name in ('arena', 'target'):
        values[name] = tuple(values[name])
    return AgentConfig(**values)


def _state_qos(depth: int = 50) -> QoSProfile:
    # Reliable so that a lockstep run never loses a step's message; a reliable
    # publisher also serves best-effort subscribers (recorders, visualisers).
    return QoSProfile(depth=depth, reliability=QoSReliabilityPolicy.RELIABLE,
                      history=QoSHistoryPolicy.KEEP_LAST)


def _record_qos(depth: int = 50) -> QoSProfile:
    """QoS of the belief and safety status: reliable and transient local.

    DDS matches a publisher and a subscription on each side separately: the recorder
    can see the agent's publisher (and the simulator start step 0) before the agent's
    publisher has seen the recorder, and a volatile sample published in between is
    never sent to it.  Transient local keeps the last ``depth`` samples and delivers
    them once matched, so the bag has every step from 0 on.  Volatile subscribers
    (teammates, visualisers) match it too and get no history.  ``cmd_vel`` stays
    volatile: a robot base that connects late must not act on a stale command.
    """
    return QoSProfile(depth=depth, reliability=QoSReliabilityPolicy.RELIABLE,
                      history=QoSHistoryPolicy.KEEP_LAST,
                      durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)


def _cov2(flat6x6, i0=0):
    c = np.asarray(flat6x6, float).reshape(6, 6)
    return c[i0:i0 + 2, i0:i0 + 2]


class AgentNode(Node):
    """One robot's agent; see the module docstring for its topics."""

    def __init__(self, robot_id=None, namespace=None, local_ids=(), make_core=None):
        # robot_id / namespace: when several agents share one process (team_node);
        # local_ids: the teammates in that process, whose beliefs it takes in process
        # (team_node.LocalBeliefs) instead of through DDS; make_core(robot_id, config):
        # this agent's AgentCore, a row of a kernel the process shares.
        overrides = [Parameter('robot_id', value=int(robot_id))] if robot_id is not None else []
        super().__init__('agent', namespace=namespace, parameter_overrides=overrides,
                         start_parameter_services=False)
        if self.declare_parameter('parameter_services', True, ParameterDescriptor(
                description='serve the parameter services (~/get_parameters, '
                            '~/list_parameters, ...: ros2 param); false saves 12 discovery '
                            'endpoints per agent where a host runs a hundred of them',
                read_only=True)).value:
            self._parameter_service = ParameterService(self)
        self.robot_id = self.declare_parameter('robot_id', 0, ParameterDescriptor(
            description='this robot id (its circle slot and its teammates see it as such)',
            read_only=True)).value
        self.lockstep = self.declare_parameter('lockstep', True, ParameterDescriptor(
            description='wait for every detected neighbour belief of the step before acting',
            read_only=True)).value
        self.neighbor_timeout = self.declare_parameter(
            'neighbor_timeout', 2.0, ParameterDescriptor(
                description='lockstep: act without missing neighbour beliefs after this [s]; '
                            "keep it below the simulator's command_timeout")
        ).value
        self.stale_timeout = self.declare_parameter('stale_timeout', 1.0, ParameterDescriptor(
            description='real time: neighbour beliefs older than this are dropped [s]')).value
        self.fix_timeout = self.declare_parameter('fix_timeout', 1.0, ParameterDescriptor(
            description='command zero velocity when no fix arrived for this long [s]')).value
        estop_topic = self.declare_parameter(
            'estop_state_topic', '/wasser/estop_state', ParameterDescriptor(
                description="the e-stop's state (std_msgs/Bool, transient local) as the "
                            'simulator or the bridge holds it: while true this agent commands '
                            "zero and predicts its robot standing still; '' none",
                read_only=True)).value
        self.belief_topic = self.declare_parameter(
            'neighbor_belief_topic', '/robot_{id}/belief', ParameterDescriptor(
                description='topic of teammate {id} belief', read_only=True)).value
        announce = self.declare_parameter('announce_when_matched', False, ParameterDescriptor(
            description='publish safety_status (whose publisher the simulator waits for '
                        'before step 0) only once every input subscription has matched a '
                        'publisher and the belief publisher every teammate elsewhere: DDS '
                        'matches each side on its own', read_only=True)).value
        team_topic = self.declare_parameter('team_beliefs_topic', '', ParameterDescriptor(
            description='take the teammates\' beliefs from this wasser_msgs/TeamBeliefs '
                        'topic (the belief relay, lockstep) instead of their own topics; '
                        "'': their own topics", read_only=True)).value
        # Communication-fault injection in the receive path (tests and experiments).
        self.belief_loss = self.declare_parameter('belief_loss', 0.0, ParameterDescriptor(
            description='drop this fraction of received teammate beliefs (fault injection)',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0)],
            read_only=True)).value
        self.belief_delay = self.declare_parameter('belief_delay', 0.0, ParameterDescriptor(
            description='deliver received teammate beliefs this much later [s] '
                        '(fault injection)', read_only=True)).value
        self._fault_rng = random.Random(self.declare_parameter(
            'fault_seed', 0, ParameterDescriptor(description='seed of the injected loss',
                                                 read_only=True)).value)
        self._delayed = collections.deque()   # (due wall time, robot id, Belief)
        self.dropped = 0
        self.config = config_from_parameters(self)
        self.frame_id = self.config.frame   # the scenario's, like every config field
        self.core = (make_core(self.robot_id, self.config) if make_core is not None
                     else AgentCore(self.robot_id, self.config))
        self._own_stamp = (0, 0)     # (sec, nanosec) of the latest fused fix
        #: Real time: (stamp [ns], values) of the latest fix taken to the estimator (used
        #: or refused); that fix again is a re-sent one (:meth:`repeats`).
        self._last_fix = None
        self._last_fix_used = False  # ... and whether the estimator used it
        self._copies = 0             # ... and the copies of it held since
        self.repeated_fixes = 0      # real time: fixes re-sent, held (_hold)
        self._own_fused = None       # its OwnBelief, until the step's decision reads it
        #: Set by a team_node: takes this agent's decision inputs and decides several
        #: agents in one kernel call (submit, then settle after each callback).
        self.batch = None

        qos = _state_qos()
        self.pub_belief = self.create_publisher(Belief, 'belief', _record_qos())
        # Deeper than the readers' 50: a recorder lagging behind a fast lockstep run
        # must not lose commands the writer's keep-last history dropped.
        self.pub_cmd = self.create_publisher(Twist, 'cmd_vel', _state_qos(300))
        # With announce_when_matched the status publisher, which the simulator waits for
        # before step 0, appears only once this agent hears its inputs (_announce).
        self.pub_status = None if announce else self._status_publisher()

        def entry(cls, callback):
            # Raw bytes read into the message's fields, then, in a team_node, settle.
            return self._entry(_raw(cls, callback, self._reject))
        inputs = [
            self.create_subscription(PoseWithCovarianceStamped, 'fix', entry(
                PoseWithCovarianceStamped, self._on_fix), qos, raw=True),
            self.create_subscription(Detections, 'detections', entry(
                Detections, self._on_detections), qos, raw=True)]
        self.local_ids = frozenset(int(j) for j in local_ids) - {self.robot_id}
        if team_topic:
            inputs.append(self.create_subscription(
                TeamBeliefs, team_topic, entry(TeamBeliefs, self._on_team_beliefs),
                team_beliefs_qos(), raw=True))
        else:
            for j in range(self.config.n_robots):
                if j != self.robot_id and j not in self.local_ids:
                    inputs.append(self.create_subscription(
                        Belief, self.belief_topic.format(id=j),
                        entry(Belief, lambda m, j=j: self._receive_belief(j, m)), qos,
                        raw=True))
        self._inputs = inputs         # fix, detections, teammates' beliefs (state_line)
        self.estopped = False         # the e-stop holds the robot (_on_estop)
        if estop_topic:
            # Latched: an agent that starts while the robots are held knows it.
            self.create_subscription(Bool, estop_topic, self._entry(self._on_estop),
                                     QoSProfile(depth=1,
                                                reliability=QoSReliabilityPolicy.RELIABLE,
                                                durability=QoSDurabilityPolicy.TRANSIENT_LOCAL))
        self._fixes_seen = 0
        self._fix_clock = 0       # lockstep: clock of now_ns [ns] (_try_start_step)
        self._dt_ns = round(self.config.dt * 1e9)
        # Readers each side of a match must see: this agent's inputs (the simulator's or
        # the relay's and its teammates' writers), and its belief's readers elsewhere.
        self._unmatched = list(inputs)
        self._belief_readers = 1 if team_topic else \
            self.config.n_robots - 1 - len(self.local_ids)
        self._started = _wall()
        self._announce_logged = self._started
        self._announce_timer = self.create_timer(
            0.2, self._announce, clock=Clock(clock_type=ClockType.STEADY_TIME)) \
            if announce else None
        #: Called with (robot id, Belief) after each own belief is published: how a
        #: team_node hands it to the agents beside this one.
        self.share_belief = None
        #: Set by a team_node: where the beliefs of the agents beside this one are
        #: taken from (``pull``), or come from when they are published (``wait``).
        self.local_board = None
        #: Set by a team_node: own beliefs wait there to be published after the
        #: decisions its callback made (``batch.settle``), off the step's critical path.
        self.outbox = None
        self._fixes = {}          # stamp ns -> fix message (lockstep pairing)
        self._detections = {}     # stamp ns -> Detections
        self._beliefs = {}        # robot id -> {step: CheckedBelief}
        self._latest = {}         # robot id -> (stamp ns, step, CheckedBelief)
        self._pending = None      # (step, Detections, ids still to send their belief)
        self._fusing = False      # lockstep, in a team_node: its fix waits for the batch
        #: In a team_node: a decision handed to the batch and not yet made. The next
        #: step waits for it (its fuse must follow this step's predict).
        self._deciding = False
        self._step_rt = 0
        self._latest_detections = None
        self._wall_start = 0.0
        self.rejected = 0
        self.rejected_by = {}     # reason -> count
        self.gate_counts = dict.fromkeys(sorted(set(GATE_CAUSES.values())), 0)   # cause -> count
        self._silent_ids = set()  # lockstep: teammates not waited for (timed out)
        self._reject_logged = {}  # reason -> wall time of its last log line
        self._unseen = {}         # robot id -> range [m] (or None): detected, never heard
        self.unseen_steps = 0     # steps with such robots (their ranges cap the speed)
        self._unseen_logged = -math.inf
        self._last_fix_wall = _wall()
        self._stopped_for_silence = False
        # Steady clock: with use_sim_time a dead simulator stops /clock, and a
        # sim-time timer would then never notice that the fixes stopped.
        self.create_timer(0.05, self._entry(self._check_timeout),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.belief_delay > 0.0:
            self.create_timer(0.005, self._entry(self._deliver_delayed),
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f'robot {self.robot_id}: {self.config.controller} {self.config.task}, '
            f"{'lockstep' if self.lockstep else 'real time'}"
            + (f'; beliefs of robots {sorted(self.local_ids)} in process'
               if self.local_ids else '')
            + (f"; teammates' beliefs from {team_topic}" if team_topic else ''))

    def state_line(self) -> str:
        """One line on what this agent has heard and sent, for a live diagnosis
        (``kill -USR1`` on its process logs it)."""
        pending = None if self._pending is None else (self._pending[0],
                                                      sorted(self._pending[2]))
        matched = {sub.topic_name: sub.get_publisher_count() for sub in self._inputs[:3]}
        status = None if self.pub_status is None else self.pub_status.get_subscription_count()
        return (f'state: {self._fixes_seen} fixes received, step {self._step_rt} '
                f'(real time) / pending {pending}, clock {self.now_ns()} ns (node '
                f'{self.get_clock().now().nanoseconds} ns), input publishers {matched}, '
                f'belief readers '
                f'{self.pub_belief.get_subscription_count()}, status readers {status}, '
                f'{self.rejected} inputs rejected')

    def now_ns(self) -> int:
        """ROS time [ns] the stamps of received beliefs are checked against
        (:func:`check_stamp`): in lockstep the stamp of the latest step this agent began
        (its fix and detections of one stamp: one fix alone, spoofed or not, does not
        move it) plus one period, 0 before one (which skips the future test); else the
        node's clock."""
        if self.lockstep:
            return self._fix_clock
        return self.get_clock().now().nanoseconds

    def _status_publisher(self):
        return self.create_publisher(SafetyStatus, 'safety_status', _record_qos())

    def _announce(self):
        """Create the status publisher once this agent's inputs and belief are matched."""
        self._unmatched = [sub for sub in self._unmatched if sub.get_publisher_count() < 1]
        readers = self.pub_belief.get_subscription_count()
        now = _wall()
        if self._unmatched or readers < self._belief_readers:
            if now - self._announce_logged >= 10.0:
                self._announce_logged = now
                self.get_logger().info(
                    'not shown to the simulator yet: no publisher matched on '
                    f'{[sub.topic_name for sub in self._unmatched]}; belief read by '
                    f'{readers} of {self._belief_readers}')
            return
        self._announce_timer.cancel()
        if self.pub_status is None:
            self.pub_status = self._status_publisher()
            self.get_logger().info(f'inputs and teammates matched after '
                                   f'{now - self._started:.1f} s: status publisher up')

    def _entry(self, callback):
        """``callback`` as the executor calls it: then, in a team_node, the agents'
        decisions submitted meanwhile are decided together (``batch.settle``)."""
        def run(*args):
            callback(*args)
            if self.batch is not None:
                self.batch.settle()
        return run

    # -- inputs -----------------------------------------------------------------

    def _on_fix(self, msg: PoseWithCovarianceStamped):
        self._fixes_seen += 1
        p = msg.pose.pose
        reason = check_fix(msg.header.frame_id, self.frame_id, p.position.x, p.position.y,
                           msg.pose.covariance, planar_yaw(p.orientation))
        if reason is not None:
            self._reject(reason)
            return
        if self.lockstep:
            self._fixes[stamp_ns(msg.header.stamp)] = msg
            self._try_start_step()
            return
        if self.batch is not None:
            # The process fuses and decides it with the fixes that come with it.
            self.batch.request_now(self, msg)
            return
        belief = self._fuse(msg, self._step_rt, publish=False)
        if belief is not None:
            # The command first: nothing a teammate does waits for this belief (each
            # acts on the latest it has), and every publish before it is latency.
            self._decide(self._step_rt, self._latest_detections)
            self._publish_belief(belief)
            self._step_rt += 1

    def _on_estop(self, msg: Bool):
        if bool(msg.data) != self.estopped:
            self.estopped = bool(msg.data)
            self.get_logger().warning(
                'e-stop engaged: commanding zero, predicting the robot standing still'
                if self.estopped else 'e-stop released')

    def _on_detections(self, msg: Detections):
        if self.lockstep:
            self._detections[stamp_ns(msg.header.stamp)] = msg
            self._try_start_step()
        else:
            self._latest_detections = msg

    def _reject(self, reason: str):
        self.rejected += 1
        count = self.rejected_by.get(reason, 0) + 1
        self.rejected_by[reason] = count
        if reason in GATE_CAUSES:
            self.gate_counts[GATE_CAUSES[reason]] += 1
        # Rate-limited per cause, so one flood does not hide another cause.
        now = _wall()
        if now - self._reject_logged.get(reason, -math.inf) >= REJECT_LOG_PERIOD_S:
            self._reject_logged[reason] = now
            self.get_logger().warning(f'rejected input: {reason} ({count} so far)')

    def _on_team_beliefs(self, msg: TeamBeliefs):
        # The relay forwards a belief only from its robot's own topic: each entry is
        # checked as if it had come on that topic, all of them at once.
        n = len(msg.robot_id)
        lengths = {len(msg.frame_id), len(msg.stamp_sec), len(msg.stamp_nanosec), len(msg.x),
                   len(msg.y), len(msg.heading), len(msg.heading_variance),
                   len(msg.covariance_clamped), len(msg.fix_x), len(msg.fix_y),
                   len(msg.covariance) // 4, len(msg.fix_covariance) // 4,
                   len(msg.meeting_point) // 2}
        if lengths != {n} or len(msg.covariance) % 4 or len(msg.fix_covariance) % 4 \
                or len(msg.meeting_point) % 2:
            self._reject('malformed team beliefs')
            return
        if self.belief_loss > 0.0 or self.belief_delay > 0.0:
            # Fault injection acts on each belief as it would on its own topic.
            for belief in unpack_team_beliefs(msg):
                j = int(belief.robot_id)
                if j != self.robot_id and j not in self.local_ids:
                    self._receive_belief(j, belief)
            return
        c = self.config
        if n <= ROWS_ONE_BY_ONE:
            self._take_rows(msg)
            return
        ids = np.asarray(msg.robot_id, np.int64)
        keep = np.flatnonzero([int(j) != self.robot_id and int(j) not in self.local_ids
                               for j in ids.tolist()])
        if len(keep) == 0:
            return

        def col(values, width=1):
            a = np.asarray(values, float)
            return a[keep] if width == 1 else a.reshape(n, width)[keep]
        x, y, fx, fy = col(msg.x), col(msg.y), col(msg.fix_x), col(msg.fix_y)
        heading, meeting = col(msg.heading), col(msg.meeting_point, 2)
        cov4, fix4 = col(msg.covariance, 4), col(msg.fix_covariance, 4)
        frames = [msg.frame_id[i] for i in keep.tolist()]
        reasons, cov, clamped = check_belief_rows(
            ids[keep], frames, x, y, cov4, heading, fx, fy, fix4, meeting, self.robot_id,
            c.n_robots, self.frame_id, c.c_min, c.c_max, c.covariance_gate_factor)
        mean = np.column_stack([x, y])
        fix = np.column_stack([fx, fy])
        fix_cov = fix4.reshape(-1, 2, 2)
        now = self.now_ns()
        ids, sec, nsec = ids.tolist(), list(msg.stamp_sec), list(msg.stamp_nanosec)
        step = int(msg.step)
        flats = np.column_stack([mean, cov.reshape(-1, 4), fix, fix4, heading, meeting]).tolist()
        # _take_checked of each, its rows as Python objects once.
        for i, reason, m, cv, fx, fc, cl, hd, mp, flat in zip(
                keep.tolist(), reasons, list(mean), list(cov), list(fix), list(fix_cov),
                clamped.tolist(), heading.tolist(), list(meeting), flats):
            checked = CheckedBelief(m, cv, fx, fc, cl, hd, mp, tuple(flat)) \
                if reason is None else None
            self._take_checked(ids[i], sec[i] * 1_000_000_000 + nsec[i], step, checked, reason,
                               now)
        self._try_finish_step()

    def _take_rows(self, msg: TeamBeliefs):
        """The rows of a small TeamBeliefs one by one, each as :func:`check_belief` checks
        it (in floats): a few rows cost less so than in columns."""
        c = self.config
        own, local = self.robot_id, self.local_ids
        now = self.now_ns()
        step = int(msg.step)
        cov, fix_cov, meeting = msg.covariance, msg.fix_covariance, msg.meeting_point
        taken = False
        for i, (rid, frame, sec, nsec) in enumerate(zip(
                msg.robot_id, msg.frame_id, msg.stamp_sec, msg.stamp_nanosec)):
            rid = int(rid)
            if rid == own or rid in local:
                continue
            taken = True
            checked, reason = check_belief_values(
                rid, rid, frame, msg.x[i], msg.y[i], msg.fix_x[i], msg.fix_y[i],
                msg.heading[i], meeting[2 * i:2 * i + 2], cov[4 * i:4 * i + 4],
                fix_cov[4 * i:4 * i + 4], own, c.n_robots, self.frame_id, c.c_min, c.c_max,
                c.covariance_gate_factor)
            self._take_checked(rid, sec * 1_000_000_000 + nsec, step, checked, reason, now)
        if taken:
            self._try_finish_step()

    def _receive_belief(self, topic_id: int, msg: Belief, pre=None):
        # pre: (checked, reason, now) of a belief its process checked once for all its
        # agents (team_node.LocalBeliefs), else None.
        if self.belief_loss > 0.0 and self._fault_rng.random() < self.belief_loss:
            self.dropped += 1
            return
        if self.belief_delay > 0.0:
            self._delayed.append((_wall() + self.belief_delay, topic_id, msg))
            return
        self._on_belief(topic_id, msg, pre)

    def _deliver_delayed(self):
        now = _wall()
        while self._delayed and self._delayed[0][0] <= now:
            _, topic_id, msg = self._delayed.popleft()
            self._on_belief(topic_id, msg)

    def check_belief(self, msg: Belief, topic_id: int):
        """:func:`check_belief` of a teammate's belief with this agent's settings."""
        c = self.config
        return check_belief(msg, topic_id, self.robot_id, c.n_robots, self.frame_id, c.c_min,
                            c.c_max, c.covariance_gate_factor)

    def _on_belief(self, topic_id: int, msg: Belief, pre=None):
        pre = pre if pre is not None else (*self.check_belief(msg, topic_id), None)
        if self._take_checked(topic_id, stamp_ns(msg.header.stamp), int(msg.step), *pre) \
                and self.lockstep:
            self._try_finish_step()

    def _reads_board(self) -> bool:
        """Whether teammates in this process are read from the local board."""
        return self.local_board is not None and self.belief_loss == 0.0 \
            and self.belief_delay == 0.0

    def _held_beliefs(self, ids, step=None):
        """(latest, current) of each teammate of ``ids``: its latest good belief as
        (stamp ns, step, CheckedBelief) or None, from the local board for a teammate in
        this process, else as received; and (lockstep, ``step`` given) its
        CheckedBelief of step ``step``, or None."""
        board = self.local_board.good if self._reads_board() else None
        local, latest, steps = self.local_ids, self._latest, self._beliefs
        out = []
        for j in ids:
            if board is not None and j in local:
                last = board.get(j)
                current = last[2] if step is not None and last is not None \
                    and last[1] == step else None
            else:
                last = latest.get(j)
                got = steps.get(j) if step is not None else None
                current = got.get(step) if got is not None else None
            out.append((last, current))
        return out

    def take_local(self, rid: int, stamp: int, step: int, pre):
        """Teammate ``rid``'s belief from this process (:class:`team_node.LocalBeliefs`),
        already checked, its stamp [ns] and step given: read from the board (a step
        waiting for it may go on), or through the injected belief faults, which are
        what keeps an agent off the board."""
        if self._reads_board():
            reason = self.local_board.refused.get(rid)
            if reason is not None:
                self._reject(reason)
                return
            self._silent_ids.discard(rid)
            if self._pending is not None and self._pending[0] == step:
                self._pending[2].discard(rid)
                self._try_finish_step()
            return
        self._receive_belief(rid, self.local_board.latest[rid][0], pre)

    def _take_checked(self, rid: int, stamp: int, step: int, checked, reason, now) -> bool:
        """Keep a belief that passed :func:`check_belief` (``reason`` None) if its stamp
        passes too (``now`` [ns], None: this node's clock); else count the rejection."""
        if reason is None:
            last = self._latest.get(rid)
            reason = check_stamp(stamp, last[0] if last else None,
                                 self.now_ns() if now is None else now)
        if reason is not None:
            self._reject(reason)
            return False
        self._accept_belief(rid, stamp, step, checked)
        return True

    def _accept_belief(self, rid: int, stamp: int, step: int, checked: CheckedBelief):
        self._silent_ids.discard(rid)
        self._latest[rid] = (stamp, step, checked)
        if self.lockstep:
            per = self._beliefs.get(rid)
            if per is None:
                per = self._beliefs[rid] = {}
            per[step] = checked
            if len(per) > 12:       # the last six steps kept, pruned now and then
                for old in [k for k in per if k < step - 5]:
                    del per[old]
            if self._pending is not None and self._pending[0] == step:
                self._pending[2].discard(rid)

    # -- lockstep ---------------------------------------------------------------

    def _try_start_step(self):
        if self._pending is not None or self._fusing or self._deciding:
            return
        common = sorted(set(self._fixes) & set(self._detections))
        if not common:
            return
        stamp = common[0]
        fix, det = self._fixes.pop(stamp), self._detections.pop(stamp)
        for old in [s for s in self._fixes if s < stamp]:
            del self._fixes[old]
        # The simulator's clock as this robot's steps tell it (a fix and detections of
        # one stamp), a period ahead: a teammate's belief of the next step may come first.
        self._fix_clock = max(self._fix_clock, stamp + self._dt_ns)
        if self.batch is not None:
            # The process fuses its agents' fixes together, then calls begin_step.
            self._fusing = True
            self.batch.request_fuse(self, fix, det)
        elif self._fuse(fix, int(det.step)) is not None:
            self.begin_step(int(det.step), det)

    def begin_step(self, step: int, det: Detections):
        """Lockstep step ``step`` is fused: wait for the detected robots' beliefs."""
        ids, _ = clean_detections(det.ids, self.robot_id, self.config.n_robots)
        board = self.local_board
        if board is not None and not self._reads_board():
            board.pull(self, ids)
        # The detected robots whose step-k belief is still to come (_accept_belief
        # takes each out as it arrives): a step is ready once the only ones left
        # are silent.
        waiting = set()
        for j, (_, current) in zip(ids, self._held_beliefs(ids, step)):
            if current is not None:
                if j in self.local_ids:
                    self._silent_ids.discard(j)     # as when its belief is received
            else:
                waiting.add(j)
                if board is not None and j in self.local_ids and self._reads_board() \
                        and board.latest.get(j, (None,) * 4)[3] == step:
                    self._reject(board.refused[j])  # its step-k belief was refused
        self._pending = (step, det, waiting)
        self._wall_start = _wall()
        if self.local_board is not None:
            self.local_board.wait(self, waiting)
        self._try_finish_step()

    def _try_finish_step(self, force=False):
        if self._pending is None:
            return
        step, det, waiting = self._pending
        if waiting and not force and not (self._silent_ids and waiting <= self._silent_ids):
            return
        missing = sorted(waiting - self._silent_ids)
        if missing:
            # Not waited for again until it publishes: a dead teammate must not cost
            # every later step a timeout.
            self._silent_ids.update(missing)
            self.get_logger().warning(f'step {step}: no belief from robots {missing} within '
                                      f'{self.neighbor_timeout} s; using their latest')
        self._pending = None
        self._decide(step, det)
        self._try_start_step()

    def _check_timeout(self):
        if not self._stopped_for_silence and \
                _wall() - self._last_fix_wall > self.fix_timeout:
            # No localization: the robot must not keep its last command.
            self.pub_cmd.publish(_STOP)
            self._stopped_for_silence = True
            self.get_logger().warning(f'no fix for {self.fix_timeout} s: commanding zero '
                                      'velocity until fixes resume')
        if self._pending is not None and _wall() - self._wall_start > self.neighbor_timeout:
            self._try_finish_step(force=True)

    # -- the step ---------------------------------------------------------------

    @staticmethod
    def fix_inputs(msg: PoseWithCovarianceStamped):
        """((z, R, heading, heading_var), unit quaternion?) of a fix, for AgentCore.on_fix."""
        p = msg.pose.pose
        q = p.orientation
        cov = np.asarray(msg.pose.covariance, float)
        return ((p.position.x, p.position.y), _cov2(cov), planar_yaw(q), float(cov[35])), \
            check_quaternion(q.x, q.y, q.z, q.w) is None

    @staticmethod
    def _fix_key(msg: PoseWithCovarianceStamped) -> tuple:
        """A fix's stamp [ns] and the values the estimator takes from it."""
        p, c = msg.pose.pose, msg.pose.covariance
        q = p.orientation
        return (stamp_ns(msg.header.stamp), p.position.x, p.position.y, q.x, q.y, q.z, q.w,
                c[0], c[1], c[6], c[7], c[35])

    def repeats(self, msg: PoseWithCovarianceStamped) -> bool:
        """Real time: ``msg`` is the fix this agent last used, its stamp and its values:
        the same localization sent again.

        A bridge re-sends a robot's latest localization every period while it is fresh,
        with the stamp of the period it first went out in, when the robot's source
        (AMCL, a slow motion-capture rate) is slower than the bridge: fusing each copy
        as a new measurement would shrink the covariance as if N independent fixes had
        come, and the chance constraints would trust a belief N times too narrow.  A
        different fix of that stamp (another publisher on the topic) is no copy: it goes
        through the gates as any, and so does a copy of a refused fix: refused again, it
        counts towards ``gate_reset_after`` (a kidnapped robot whose localization
        updates only after motion still recovers).
        """
        # (A used fix left the estimator ready, with a belief to keep.)
        return not self.lockstep and self._last_fix_used and self._fix_key(msg) == self._last_fix

    def _fuse(self, msg: PoseWithCovarianceStamped, step: int, publish: bool = True,
              done=None):
        """Fuse ``msg``; the Belief to publish (published unless ``publish`` is false),
        or None when the fix was not used and the step cannot go on.

        ``done`` = (estimator resets before, outcome) when the process fused it with
        others (:meth:`BatchDecider.fuse`): what ``core.on_fix`` returned or raised.
        A re-sent fix (:meth:`repeats`) is not fused again: :meth:`_hold`.
        """
        if self.repeats(msg):
            return self._hold(step, publish)
        if not self.lockstep:
            self._last_fix = self._fix_key(msg)
            self._last_fix_used = False
            self._copies = 0
        if done is None:
            inputs, unit = self.fix_inputs(msg)
            resets = self.core.estimator_resets
            try:
                own = self.core.on_fix(*inputs) if unit else self.core.refuse_fix(QUATERNION)
            except ValueError as exc:      # FixRejected included
                own = exc
        else:
            resets, own = done
        if isinstance(own, FixRejected):
            self._reject(own.reason)
            return None
        if isinstance(own, ValueError):
            self._reject(f'fix: {own}')
            return None
        if self.core.fix_rejection is not None:
            # A refused fix is a missed measurement: the step goes on with the prediction.
            self._reject(self.core.fix_rejection)
        if self.core.fix_rejection is None or self.core.estimator_resets > resets:
            # Only a fix the estimator used counts as localization for the watchdog.
            self._last_fix_wall = _wall()
            self._stopped_for_silence = False
            self._last_fix_used = True
        if self.core.estimator_resets > resets:
            self.get_logger().warning(
                f'estimator re-initialised from the fix after {self.config.gate_reset_after} '
                f'consecutive innovation rejections ({self.core.estimator_resets} so far)')
        stamp = msg.header.stamp
        return self._own_step((int(stamp.sec), int(stamp.nanosec)), step, own, publish)

    def _hold(self, step: int, publish: bool):
        """A re-sent copy of the fix last used (:meth:`repeats`): no new measurement, so
        the belief is the EKF prediction (as after a refused fix, but nothing was
        refused), and the fix watchdog is fed (the localization is still current as its
        source's own rate goes). Stamped a period after the one before: the k-th copy
        goes out k periods after its fix, and the next new fix later still, so the
        beliefs' stamps keep their order for the teammates whatever this agent's clock
        reads when a late copy comes."""
        self.repeated_fixes += 1
        self._copies += 1
        self._last_fix_wall = _wall()
        self._stopped_for_silence = False
        stamp = self._last_fix[0] + self._copies * self._dt_ns
        return self._own_step(divmod(stamp, 1_000_000_000), step, self.core.belief(), publish)

    def _own_step(self, stamp, step: int, own, publish: bool):
        """This step's own belief ``own``, stamped ``stamp`` = (sec, nanosec): kept for
        the decision, and its Belief record (published unless ``publish`` is false)."""
        self._own_stamp = stamp
        self._own_fused = own       # core.belief() until this step's decision (_neighbors)
        out = belief_record(*stamp, self.frame_id, self.robot_id, step, own)
        if publish:
            self._publish_belief(out)
        return out

    def _publish_belief(self, out):
        """Publish ``out`` (a :func:`belief_record`), and hand it to the agents beside
        this one in a team_node."""
        if self.outbox is not None:
            self.outbox.append((self.pub_belief, belief_bytes(out)))
        else:
            self.pub_belief.publish(belief_bytes(out))
        if self.share_belief is not None:
            self.share_belief(self.robot_id, out)

    def _neighbors(self, step, det):
        """Beliefs for the law, and silent neighbours the safety filter keeps clear of.

        A detected neighbour without a current belief (lockstep: none for this step;
        real time: none within ``stale_timeout``) is dropped from the consensus but
        kept in the safety filter at its last belief, inflated as it ages.
        A belief inconsistent with this robot's measured range to that neighbour
        (:meth:`AgentCore.screen_neighbor`) is not used by the law either: the
        neighbour is kept clear of at its measured range.  A detected robot with no
        belief at all (never heard from) is known by its range only: returned third,
        its range caps this robot's speed (:meth:`AgentCore.unseen_cap`).
        """
        # What every range is checked against: this step's belief, as fused.
        own, self._own_fused = self._own_fused, None
        if det is None:
            return [], [], ()
        c = self.config
        ids, dropped = clean_detections(det.ids, self.robot_id, c.n_robots)
        if dropped:
            self._reject('invalid detection ids')
        if self.local_board is not None and not self.lockstep and not self._reads_board():
            self.local_board.pull(self, ids)
        ranges = detection_ranges(det.ids, det.ranges, self.robot_id, c.n_robots)
        t_det = stamp_ns(det.header.stamp)
        own_lag = abs(self._own_stamp[0] * 1_000_000_000 + self._own_stamp[1] - t_det)
        fresh, silent, unseen = [], [], {}
        nbs, measured, slacks, current_of = [], [], [], []
        lockstep, v_max = self.lockstep, c.v_max
        now = None if lockstep else self.get_clock().now().nanoseconds
        if own is None and ids:
            own = self.core.belief()
        held = self._held_beliefs(ids, step if lockstep else None)
        for j, (last, current) in zip(ids, held):
            if lockstep:
                age = (step - last[1]) * c.dt if last is not None else 0.0
            else:
                age = (now - last[0]) * 1e-9 if last is not None else 0.0
                current = last[2] if last is not None and age <= self.stale_timeout else None
            if current is not None:
                nbs.append(NeighborBelief(j, current.mean, current.cov, current.fix,
                                          current.fix_cov, current.heading, current.meeting,
                                          current.flat))
                lag = 0 if lockstep else abs(last[0] - t_det)
            elif last is not None:
                b = last[2]
                nbs.append(NeighborBelief(
                    j, b.mean, inflate_for_age(b.cov, age, c.v_max, c.c_max), b.fix, b.fix_cov,
                    b.heading))
                lag = abs(last[0] - t_det)
            else:
                # Detected, never heard from: only its range is known (core.unseen_cap).
                unseen[j] = ranges.get(j)
                continue
            # Both robots may have moved at v_max between the stamps of the beliefs
            # and of the range.
            measured.append(ranges.get(j))
            slacks.append(v_max * (lag + own_lag) * 1e-9)
            current_of.append(current is not None)
        screened = self.core.screen_neighbors(nbs, measured, slacks, own)
        for (nb, reason), is_current in zip(screened, current_of):
            if reason is not None:
                self._reject(reason)
                silent.append(nb)
            elif is_current:
                fresh.append(nb)
            else:
                silent.append(nb)
        self._unseen = unseen
        return fresh, silent, tuple(unseen.values())

    def _decide(self, step, det):
        inputs = (*self._neighbors(step, det), self.estopped)
        if self.batch is not None:
            self._deciding = True
            self.batch.submit(self, step, inputs)
        else:
            self.act(step, self.core.decide(*inputs))

    def act(self, step: int, d, report: bool = True):
        """Publish step ``step``'s decision ``d`` (:class:`AgentCore.decide`'s):
        the command, clamped and zeroed by the fix watchdog, and the status (later,
        by :meth:`report`, when ``report`` is false)."""
        v, omega = d.v, d.omega
        c = self.config
        if math.isfinite(d.speed_cap):
            self._note_unseen(d.speed_cap)
        if not (math.isfinite(v) and math.isfinite(omega)):
            self._reject('non-finite command computed')
            v, omega = 0.0, 0.0
        v = min(max(v, -c.v_max), c.v_max)
        omega = min(max(omega, -c.omega_max), c.omega_max)
        if self._stopped_for_silence:
            # The fix watchdog has already commanded zero: a step begun on an older fix
            # and finished late (its neighbours' beliefs arrived, or their wait timed
            # out) must not set the robot moving again on stale localization.
            v, omega = 0.0, 0.0
        if self.pub_cmd.get_subscription_count():
            # Volatile: a command nobody reads is lost to nobody (a lockstep simulator
            # takes it from the status), and its write cost a reader-less DDS write.
            self.pub_cmd.publish(_TWIST.pack([v, 0.0, 0.0, 0.0, 0.0, omega]))
        PROCESS_CPU.decided()
        if report:
            self.report(step, d, (v, omega))
        return v, omega

    def report(self, step: int, d, cmd):
        """Publish step ``step``'s safety status from the decision ``d`` and the
        command ``cmd`` = (v, omega) :meth:`act` published for it."""
        v, omega = cmd
        r = d.safety
        g = self.gate_counts
        u32 = 2 ** 32 - 1
        status = _STATUS.pack_fields({
            'header.stamp.sec': self._own_stamp[0], 'header.stamp.nanosec': self._own_stamp[1],
            'header.frame_id': self.frame_id, 'robot_id': self.robot_id, 'step': step,
            'u_nominal': [float(x) for x in d.u_nom], 'u_applied': [float(x) for x in r.u],
            'linear_velocity': v, 'angular_velocity': omega,
            'active_collision': r.n_collision, 'active_connectivity': r.n_connectivity,
            'active_obstacle': r.n_obstacle, 'active_boundary': r.n_boundary,
            'active_speed': r.n_speed, 'min_barrier': float(r.min_barrier),
            'solver_status': r.status, 'solve_time_us': float(r.solve_time_us),
            'fallback': bool(r.fallback), 'recovery': r.status == 'recovery',
            'recovery_rate': float(r.recovery_rate),
            'covariance_above_c_max': min(self.core.n_above_c_max, u32),
            'n_neighbors': min(d.n_neighbors, 65535),
            'weight_saturations': min(d.n_saturated, 65535),
            'rejected_messages': min(self.rejected, u32),
            'rejected_innovation': min(g['innovation'], u32),
            'rejected_outside_arena': min(g['outside_arena'], u32),
            'rejected_quaternion': min(g['quaternion'], u32),
            'rejected_covariance': min(g['covariance'], u32),
            'rejected_range_mismatch': min(g['range_mismatch'], u32),
            'estimator_resets': min(self.core.estimator_resets, u32)})
        if self.pub_status is None:     # deciding before every input was matched
            self._announce_timer.cancel()
            self.pub_status = self._status_publisher()
        self.pub_status.publish(status)

    def _note_unseen(self, cap: float):
        """Count (and now and then log) a step with robots known only by their range."""
        self.unseen_steps += 1
        now = _wall()
        if now - self._unseen_logged >= REJECT_LOG_PERIOD_S:
            self._unseen_logged = now
            ranges = {j: (None if r is None else round(r, 3)) for j, r in self._unseen.items()}
            self.get_logger().warning(
                f'robots {sorted(ranges)} detected but never heard from (ranges {ranges} m): '
                f'speed cap {cap:.3f} m/s ({self.unseen_steps} steps with such robots so far)')

    def summary(self):
        """One line on what this agent dropped, rejected and reset; None when nothing."""
        if not (self.dropped or self.rejected or self.core.estimator_resets
                or self.unseen_steps or self.repeated_fixes):
            return None
        return (f'agent {self.robot_id}: {self.dropped} beliefs dropped by fault injection, '
                f'{self.rejected} inputs rejected {self.rejected_by}, '
                f'{self.core.estimator_resets} estimator resets, {self.unseen_steps} steps '
                'near robots never heard from (speed capped by range), '
                f'{self.repeated_fixes} re-sent fixes held (predicted, not fused again)')


def log_state_on_sigusr1(nodes) -> None:
    """``kill -USR1 PID`` makes each agent of the process log its :meth:`state_line`
    (run between the executor's slices, within half a second)."""
    def handler(_sig, _frame):
        for node in nodes:
            node.get_logger().info(node.state_line())
    signal.signal(signal.SIGUSR1, handler)


def _wall() -> float:
    # Wall time only measures how long a lockstep step waits; it never stamps data.
    return time.monotonic()


def main(args=None):
    """Spin one agent until shutdown."""
    rclpy.init(args=args)
    node = None
    try:
        node = AgentNode()
        log_state_on_sigusr1([node])
        spin_until(make_executor(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        cpu_line = PROCESS_CPU.line()
        if cpu_line:
            print(cpu_line, flush=True)
        if node is not None:
            if node.summary():
                print(node.summary(), flush=True)
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
