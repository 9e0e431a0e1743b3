"""Simulator node: owns the world model and /clock, and stands in for the robots.

Topics (``robot_<i>`` namespaces are absolute here, one per robot):

=============================  ========================================  ===========
``/clock``                     rosgraph_msgs/Clock                       out
``/robot_<i>/fix``             geometry_msgs/PoseWithCovarianceStamped   out
``/robot_<i>/detections``      wasser_msgs/Detections                    out
``/robot_<i>/ground_truth``    nav_msgs/Odometry                         out (to its readers)
``/wasser/ground_truth``       geometry_msgs/PoseArray: pose i robot i's out
``/robot_<i>/safety_status``   wasser_msgs/SafetyStatus                  in (lockstep)
``/robot_<i>/cmd_vel``         geometry_msgs/Twist                       in (real time)
``<estop_topic>``              std_msgs/Bool: true = stop until false    in
``/wasser/estop_state``        std_msgs/Bool (transient local): held     out (agents)
``/wasser/scenario``           std_msgs/String (YAML, transient local)   out
``/wasser/events``             std_msgs/String                           out
=============================  ========================================  ===========

Modes:

- **lockstep**: step k's fixes go out; the step advances once every robot's
  command for step k has arrived. A command carries its step only in the
  agent's ``safety_status`` (the same v, omega it published on ``cmd_vel``),
  so that is what lockstep integrates. A robot silent for ``command_timeout``
  is stopped for that step; the event is logged and published.
- **realtime**: a timer at 1/dt integrates the latest ``cmd_vel`` of each robot
  (zero when none arrived within ``command_timeout``), as a real robot would.

E-stop (``estop_topic``, as the bridge's): from a true until a false every robot's
command is integrated as zero. The steps go on in either mode (the agents keep
deciding, so a lockstep run does not stall); only the applied commands are zero.
"""
import math
import time
from array import array

import rclpy
import yaml
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, Twist
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, String

from wasser_agent.belief_relay_node import TEAM_BELIEFS_TOPIC
from wasser_agent.cdr import READ_ERRORS, CdrReader, CdrWriter, fields_of, pose_array_bytes
from wasser_agent.ros_spin import make_executor, spin_until
from wasser_agent.stamps import time_msg, yaw_quaternion
from wasser_msgs.msg import Detections, SafetyStatus
from wasser_sim.latency import latency_line
from wasser_sim.launch import ESTOP_STATE_TOPIC, RECORD_TOPICS, TEAM_TRUTH_TOPIC
from wasser_sim.scenario import load_scenario, scenario_from_dict
from wasser_sim.world import World

#: Variance reported for the pose dimensions a planar fix does not measure [m^2, rad^2].
UNMEASURED_VARIANCE = 1e6
#: History of the simulator's reliable publishers: ~2 s of steps at 150 steps/s.
WRITER_DEPTH = 300

_STATUS = CdrReader(SafetyStatus, ['step', 'linear_velocity', 'angular_velocity',
                                   'header.stamp.sec', 'header.stamp.nanosec'],
                    deserialize_message)
_TWIST = CdrReader(Twist, ['linear.x', 'angular.z'], deserialize_message)
_FIX, _DETECTIONS = CdrWriter(PoseWithCovarianceStamped), CdrWriter(Detections)
#: Real time: the fixes of a robot kept for timing its answers (a status names one).
_FIXES_KEPT = 16
_ODOMETRY = CdrWriter(Odometry)


class SimulatorNode(Node):
    """The simulated world; see the module docstring for its topics and modes."""

    def __init__(self):
        super().__init__('simulator')
        p = self.declare_parameter
        scenario_yaml = p('scenario_yaml', '', ParameterDescriptor(
            description='scenario as YAML text (overrides scenario_file)', read_only=True)).value
        scenario_file = p('scenario_file', '', ParameterDescriptor(
            description='scenario YAML file (empty: defaults)', read_only=True)).value
        self.mode = p('mode', 'lockstep', ParameterDescriptor(
            description='lockstep (deterministic) or realtime (fixed rate)',
            read_only=True)).value
        self.command_timeout = p('command_timeout', 5.0, ParameterDescriptor(
            description='a robot silent this long is stopped for the step [s]')).value
        self.record_node = p('record_node', '', ParameterDescriptor(
            description='name of the recorder node that must listen to every topic '
                        'before step 0 (empty: none)', read_only=True)).value
        self.record_topics = frozenset(p('record_topics', list(RECORD_TOPICS), ParameterDescriptor(
            description="the robots' topics the record node must listen to before step 0 "
                        '(a monitor needs fewer than a recorder)', read_only=True)).value)
        self.record_team_beliefs = p('record_team_beliefs', True, ParameterDescriptor(
            description="with a belief relay, the record node must listen to its topic too "
                        '(a recorder does; a monitor does not take it)',
            read_only=True)).value
        self.record_team_truth = p('record_team_truth', False, ParameterDescriptor(
            description=f'the record node must listen to {TEAM_TRUTH_TOPIC} too (a monitor '
                        "taking the team's ground truth in one message)",
            read_only=True)).value
        if not self.record_topics <= set(RECORD_TOPICS):
            raise ValueError(f"parameter 'record_topics': {sorted(self.record_topics)} "
                             f'names topics outside {list(RECORD_TOPICS)}')
        groups = p('belief_groups', [-1], ParameterDescriptor(
            description="process of each robot's agent, where agents share processes "
                        "(team_node hands co-located agents each other's beliefs in "
                        'process: they do not subscribe to them); [-1]: one each',
            read_only=True)).value
        self.belief_relay = p('belief_relay', '', ParameterDescriptor(
            description='name of the belief relay node that gathers the beliefs for the '
                        "agents (they subscribe to its team_beliefs_topic, not to each "
                        "other's); empty: none", read_only=True)).value
        self.team_beliefs_topic = p('team_beliefs_topic', TEAM_BELIEFS_TOPIC,
                                    ParameterDescriptor(
                                        description="the belief relay's output topic",
                                        read_only=True)).value
        self.start_timeout = p('start_timeout', 60.0, ParameterDescriptor(
            description='give up when the team is not connected after this [s]')).value
        estop_topic = p('estop_topic', '/wasser/estop', ParameterDescriptor(
            description='std_msgs/Bool e-stop: true holds every robot at zero until false '
                        '(empty: none)', read_only=True)).value
        if self.mode not in ('lockstep', 'realtime'):
            raise ValueError(f"parameter 'mode' must be lockstep or realtime, not {self.mode!r}")
        if scenario_yaml:
            self.scenario = scenario_from_dict(yaml.safe_load(scenario_yaml))
        else:
            self.scenario = load_scenario(scenario_file or None)
        s = self.scenario
        self.frame_id = s.frame
        self.world = World(s)
        self.n = s.n_robots
        if list(groups) == [-1]:
            groups = list(range(self.n))
        if len(groups) != self.n:
            raise ValueError(f"parameter 'belief_groups' has {len(groups)} entries for "
                             f'{self.n} robots')
        self.belief_groups = [int(g) for g in groups]
        self.dt_ns = int(round(s.dt * 1e9))
        self.done = Future()

        # A reliable keep-last writer drops what a slow reader has not acknowledged
        # once `depth` newer samples are out: at 150 steps/s a depth of 50 lost a
        # recorder busy serving Foxglove 38 steps (test_foxglove, two suites at once).
        reliable = QoSProfile(depth=WRITER_DEPTH, reliability=QoSReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_clock = self.create_publisher(Clock, '/clock', reliable)
        self.pub_events = self.create_publisher(String, '/wasser/events', reliable)
        self.pub_scenario = self.create_publisher(String, '/wasser/scenario', latched)
        self.pub_scenario.publish(String(data=yaml.safe_dump(s.to_dict(), sort_keys=True)))
        self.pub_team_gt = self.create_publisher(PoseArray, TEAM_TRUTH_TOPIC, reliable)
        self.pub_fix, self.pub_det, self.pub_gt = [], [], []
        for i in range(self.n):
            ns = f'/robot_{i}'
            self.pub_fix.append(self.create_publisher(PoseWithCovarianceStamped, f'{ns}/fix',
                                                      reliable))
            self.pub_det.append(self.create_publisher(Detections, f'{ns}/detections', reliable))
            self.pub_gt.append(self.create_publisher(Odometry, f'{ns}/ground_truth', reliable))
            # Raw: the fields read from the bytes (wasser_agent.cdr), no message object.
            self.create_subscription(SafetyStatus, f'{ns}/safety_status',
                                     lambda raw, i=i: self._read(_STATUS, raw, i,
                                                                 self._on_status),
                                     reliable, raw=True)
            if self.mode == 'realtime':
                # Lockstep takes each command from the status that names its step.
                self.create_subscription(Twist, f'{ns}/cmd_vel',
                                         lambda raw, i=i: self._read(_TWIST, raw, i,
                                                                     self._on_cmd_vel),
                                         reliable, raw=True)
        # The fields of one message of each kind per robot, refilled every step and packed
        # (wasser_agent.cdr): rclpy's conversion of 3 N messages a step was most of its cost.
        self._fix_fields, self._det_fields, self._odom_fields = [], [], []
        for i in range(self.n):
            fix, det, odom = PoseWithCovarianceStamped(), Detections(), Odometry()
            fix.header.frame_id = det.header.frame_id = odom.header.frame_id = self.frame_id
            det.robot_id = i
            det.sensing_range = float(self.scenario.sensing_range)
            odom.child_frame_id = f'robot_{i}/base_link'
            self._fix_fields.append(fields_of(fix))
            self._det_fields.append(fields_of(det))
            self._odom_fields.append(fields_of(odom))
        self._cov = [0.0] * 36
        self._cov[14] = self._cov[21] = self._cov[28] = UNMEASURED_VARIANCE
        if estop_topic:
            # The bridge's QoS, so that `wasser estop` reaches either backend alike.
            self.create_subscription(Bool, estop_topic, self._on_estop, QoSProfile(
                depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
        self.estop = False
        self.estop_steps = 0                # steps integrated at zero by the e-stop
        if estop_topic:
            # The e-stop's state for the agents (they predict their robots still while held).
            self.pub_estop_state = self.create_publisher(Bool, ESTOP_STATE_TOPIC, latched)
            self.pub_estop_state.publish(Bool(data=False))
        self.step = 0
        self.commands = {}                  # lockstep: robot -> (v, omega) for self.step
        self.latest_cmd = [None] * self.n   # realtime: (v, omega, wall time)
        # Real time: when each robot's recent fixes went out (stamp [ns] -> monotonic
        # time [s]) and when its latest command came; a status names the fix it
        # decided on (its stamp), and the command before it is that fix's answer.
        self._fix_sent = [{} for _ in range(self.n)]
        self._cmd_came = [None] * self.n
        self.latencies = array('d')
        self.last_cmd = [(0.0, 0.0)] * self.n
        self.started = False
        self.t_start = time.monotonic()
        self.t_step = 0.0
        self.timeouts = 0
        self.malformed = 0                  # raw statuses and commands that did not read
        self._malformed_logged = -math.inf
        self.silent = set()                 # lockstep: robots not waited for
        self._connected = set()             # robots the start check found connected
        self._start_timer = self.create_timer(0.1, self._wait_for_team)
        self.get_logger().info(f'{self.n} robots, {s.steps} steps of {s.dt} s, {self.mode}, '
                               f'seed {s.seed}, e-stop on {estop_topic or "(none)"}; '
                               'waiting for the team')

    # -- start-up ----------------------------------------------------------------

    def _endpoints(self, topic: str, publishers: bool = False) -> set:
        infos = (self.get_publishers_info_by_topic(topic) if publishers
                 else self.get_subscriptions_info_by_topic(topic))
        return {(e.node_namespace, e.node_name) for e in infos}

    def _team_connected(self) -> bool:
        """Every agent and the recorder are on every topic of the run, by name, and the
        simulator's publishers have matched them (the agents' belief and status are
        transient local, so their own step-0 samples reach a late match).

        Counting subscribers is not enough: a visualiser listening to a topic would
        stand in for a missing recorder, and the bag would lack the first steps.
        """
        rec = {('/', self.record_node)} if self.record_node else set()

        def agent(j):
            return (f'/robot_{j}', 'agent')

        def reached(publisher, topic, wanted) -> bool:
            # In the graph by name, and matched on this publisher's side: DDS matches
            # each side on its own, and a subscription seen in the graph may not yet be
            # one this publisher sends to (a step-0 sample would then be lost to it).
            return (wanted <= self._endpoints(topic)
                    and publisher.get_subscription_count() >= len(wanted))
        if rec and not reached(self.pub_clock, '/clock', rec):
            return False
        if rec and self.record_team_truth and not reached(self.pub_team_gt, TEAM_TRUTH_TOPIC,
                                                          rec):
            return False
        if self._off_relay_topic():
            return False
        # A robot found connected is not looked at again: at N = 100 one look at every
        # robot is some 800 graph queries, ten times a second, on the CPU the team's
        # discovery needs.
        for i in range(self.n):
            if i in self._connected:
                continue
            ns = f'/robot_{i}'
            for topic, pub in (('fix', self.pub_fix[i]), ('detections', self.pub_det[i]),
                               ('ground_truth', self.pub_gt[i])):
                wanted = self._rec_on(topic, rec) | (set() if topic == 'ground_truth'
                                                     else {agent(i)})
                if not reached(pub, f'{ns}/{topic}', wanted):
                    return False
            # Agents in robot i's process take its belief in process, not from DDS; with
            # a relay, only the relay subscribes to it.
            g = self.belief_groups
            mates = ({('/', self.belief_relay)} if self.belief_relay else
                     {agent(j) for j in range(self.n) if g[j] != g[i]})
            if not mates | self._rec_on('belief', rec) <= self._endpoints(f'{ns}/belief'):
                return False
            if agent(i) not in self._endpoints(f'{ns}/safety_status', publishers=True):
                return False
            for topic in ('safety_status', 'cmd_vel'):
                if not self._rec_on(topic, rec) <= self._endpoints(f'{ns}/{topic}'):
                    return False
            self._connected.add(i)
        return True

    def _off_relay_topic(self) -> list:
        """With a belief relay, the nodes that must listen to its topic before step 0
        (every agent, and the record node unless told otherwise) and do not yet."""
        if not self.belief_relay:
            return []
        wanted = {(f'/robot_{j}', 'agent') for j in range(self.n)}
        if self.record_node and self.record_team_beliefs:
            wanted.add(('/', self.record_node))
        return sorted(wanted - self._endpoints(self.team_beliefs_topic))

    def _rec_on(self, topic: str, rec: set) -> set:
        return rec if topic in self.record_topics else set()

    def _wait_for_team(self):
        if self._team_connected():
            self._start_timer.cancel()
            self.get_logger().info(
                f'team connected after {time.monotonic() - self.t_start:.1f} s; step 0')
            self.started = True
            self.t_run = time.monotonic()
            self._publish_step()
            if self.mode == 'lockstep':
                self.create_timer(0.05, self._check_command_timeout)
            else:
                self.create_timer(self.scenario.dt, self._realtime_tick)
        elif time.monotonic() - self.t_start > self.start_timeout:
            self._start_timer.cancel()
            silent = [i for i in range(self.n) if ('/robot_{}'.format(i), 'agent') not in
                      self._endpoints(f'/robot_{i}/safety_status', publishers=True)]
            off_relay = ', '.join(ns.rstrip('/') + '/' + name
                                  for ns, name in self._off_relay_topic())
            self._event(f'team not connected after {self.start_timeout} s; giving up'
                        + (f'; no status publisher from robots {silent}' if silent else '')
                        + (f'; not listening to {self.team_beliefs_topic}: {off_relay}'
                           if off_relay else ''))
            self.done.set_result(2)

    # -- outputs -------------------------------------------------------------------

    def _publish_step(self):
        """Publish the clock, fixes, detections and ground truth of ``self.step``."""
        stamp = time_msg(self.step * self.dt_ns)
        self.pub_clock.publish(Clock(clock=stamp))
        fx = self.world.fixes()
        sens = self.world.sensing()
        cov = self._cov
        step = self.step
        realtime = self.mode == 'realtime'
        # Every message packed first, then sent back to back, the detections before the
        # fixes: a team's fixes of one instant leave within a few publishes of each other
        # (an agent process holding several robots decides them together once the last
        # has come), and each robot has its detections when its fix comes.
        dets, fixes = [], []
        for i in range(self.n):
            fix = self._fix_fields[i]
            fix['header.stamp.sec'], fix['header.stamp.nanosec'] = stamp.sec, stamp.nanosec
            fix['pose.pose.position.x'] = float(fx.z[i, 0])
            fix['pose.pose.position.y'] = float(fx.z[i, 1])
            fix['pose.pose.orientation.z'], fix['pose.pose.orientation.w'] = \
                yaw_quaternion(float(fx.heading[i]))
            cov[0], cov[1] = float(fx.R[i, 0, 0]), float(fx.R[i, 0, 1])
            cov[6], cov[7] = float(fx.R[i, 1, 0]), float(fx.R[i, 1, 1])
            cov[35] = float(fx.heading_var[i])
            fix['pose.covariance'] = cov
            fixes.append(_FIX.pack_fields(fix))
            det = self._det_fields[i]
            det['header.stamp.sec'], det['header.stamp.nanosec'] = stamp.sec, stamp.nanosec
            det['step'] = step
            ids, ranges = sens.detected(i)
            det['ids'], det['ranges'] = ids.tolist(), ranges.tolist()
            dets.append(_DETECTIONS.pack_fields(det))
        for pub, packed in zip(self.pub_det, dets):
            pub.publish(packed)
        stamp_key = step * self.dt_ns
        for i, packed in enumerate(fixes):
            if realtime:
                sent = self._fix_sent[i]
                sent[stamp_key] = time.monotonic()
                if len(sent) > _FIXES_KEPT:
                    del sent[next(iter(sent))]
            self.pub_fix[i].publish(packed)
        # The ground truths last: the agents (the step's critical path) need only the
        # fixes and detections, and can start on them while these go out.
        self._publish_truth(stamp)
        self.t_step = time.monotonic()

    def _publish_truth(self, stamp):
        """The ground truths at ``stamp``: the team's in one PoseArray, and each robot's
        Odometry where it has readers (a recorder, a viewer): a run whose monitor takes
        the team's spends no N publishes a step on topics nobody reads."""
        frame = self.frame_id
        self.pub_team_gt.publish(pose_array_bytes(stamp.sec, stamp.nanosec, frame, [
            (x, y, 0.0, 0.0, 0.0, *yaw_quaternion(th)) for x, y, th in self.world.poses.tolist()]))
        for i, pub in enumerate(self.pub_gt):
            if pub.get_subscription_count():
                pub.publish(self._odometry(i, stamp))

    def _odometry(self, i, stamp) -> bytes:
        """Robot ``i``'s ground truth at ``stamp``: a serialized nav_msgs/Odometry."""
        odom = self._odom_fields[i]
        odom['header.stamp.sec'], odom['header.stamp.nanosec'] = stamp.sec, stamp.nanosec
        x, y, th = self.world.poses[i]
        odom['pose.pose.position.x'], odom['pose.pose.position.y'] = float(x), float(y)
        odom['pose.pose.orientation.z'], odom['pose.pose.orientation.w'] = \
            yaw_quaternion(float(th))
        odom['twist.twist.linear.x'], odom['twist.twist.angular.z'] = self.last_cmd[i]
        return _ODOMETRY.pack_fields(odom)

    def _event(self, text: str):
        self.get_logger().warning(text)
        self.pub_events.publish(String(data=text))

    def _on_estop(self, msg: Bool):
        if bool(msg.data) == self.estop:
            return
        self.estop = bool(msg.data)
        self.pub_estop_state.publish(Bool(data=self.estop))
        if self.estop:
            self._event(f'step {self.step}: e-stop engaged: every robot commanded zero '
                        'until released')
        else:
            self._event(f'step {self.step}: e-stop released: agent commands go through '
                        'again')

    # -- lockstep ------------------------------------------------------------------

    def _read(self, reader, raw: bytes, i: int, callback):
        """``callback(i, *fields)`` of robot ``i``'s raw message; bytes that do not read
        as one are dropped and counted (``malformed``), logged at most every 5 s."""
        try:
            fields = reader.values(raw)
        except READ_ERRORS as exc:
            self.malformed += 1
            now = time.monotonic()
            if now - self._malformed_logged >= 5.0:
                self._malformed_logged = now
                self.get_logger().warning(
                    f'robot {i}: dropped a {reader.msg_type.__name__} that does not read '
                    f'as one ({type(exc).__name__}; {self.malformed} so far)')
            return
        callback(i, *fields)

    def _on_status(self, i: int, step: int, v: float, omega: float, sec: int, nsec: int):
        """Robot ``i``'s safety status of ``step``, commanding ``v``, ``omega``, decided on
        the fix stamped ``sec``, ``nsec``."""
        if self.mode == 'realtime':
            # Its command came just before it (AgentNode.act, then report).
            sent = self._fix_sent[i].pop(sec * 1_000_000_000 + nsec, None)
            came, self._cmd_came[i] = self._cmd_came[i], None
            if sent is not None and came is not None and came >= sent:
                self.latencies.append(came - sent)
            return
        if not self.started or step != self.step:
            return
        if i in self.silent:
            self.silent.discard(i)
            self._event(f'step {self.step}: robot {i} is commanding again')
        self.commands[i] = (float(v), float(omega))
        if len(self.commands) + len(self.silent - set(self.commands)) >= self.n:
            self._advance()

    def _check_command_timeout(self):
        if self.done.done() or not self.started:
            return
        if time.monotonic() - self.t_step > self.command_timeout:
            missing = sorted(set(range(self.n)) - set(self.commands) - self.silent)
            self.timeouts += len(missing)
            # A robot silent for a whole timeout is not waited for again (it would
            # cost every later step a timeout); it is stopped until it speaks again.
            self.silent.update(missing)
            self._event(f'step {self.step}: no command from robots {missing} within '
                        f'{self.command_timeout} s; stopped until they command again')
            self._advance()

    def _advance(self):
        cmds = [self.commands.get(i, (0.0, 0.0)) for i in range(self.n)]
        self.commands = {}
        self._integrate(cmds)

    # -- real time -------------------------------------------------------------------

    def _on_cmd_vel(self, i: int, v: float, omega: float):
        if self.mode == 'realtime':
            now = time.monotonic()
            self.latest_cmd[i] = (float(v), float(omega), now)
            self._cmd_came[i] = now

    def _realtime_tick(self):
        if self.done.done():
            return
        now = time.monotonic()
        cmds = []
        for c in self.latest_cmd:
            fresh = c is not None and now - c[2] <= self.command_timeout
            cmds.append((c[0], c[1]) if fresh else (0.0, 0.0))
        self._integrate(cmds)

    # -- both ------------------------------------------------------------------------

    def _integrate(self, cmds):
        if self.estop:
            cmds = [(0.0, 0.0)] * self.n
            self.estop_steps += 1
        self.last_cmd = cmds
        self.world.apply([c[0] for c in cmds], [c[1] for c in cmds])
        self.step += 1
        if self.step % 100 == 0:
            rate = self.step / max(time.monotonic() - self.t_run, 1e-9)
            self.get_logger().info(f'step {self.step}/{self.scenario.steps} '
                                   f'({rate:.0f} steps/s)')
        if self.step >= self.scenario.steps:
            stamp = time_msg(self.step * self.dt_ns)
            self.pub_clock.publish(Clock(clock=stamp))
            self._publish_truth(stamp)
            elapsed = time.monotonic() - self.t_run
            self.get_logger().info(f'done: {self.step} steps in {elapsed:.1f} s '
                                   f'({self.step / max(elapsed, 1e-9):.1f} steps/s), '
                                   f'{self.timeouts} command timeouts, '
                                   f'{self.estop_steps} steps held by the e-stop, '
                                   f'{self.malformed} malformed statuses and commands '
                                   'dropped')
            if self.mode == 'realtime':
                self.get_logger().info(latency_line(self.latencies, self.step * self.n))
            self.done.set_result(0)
        else:
            self._publish_step()


def main(args=None):
    """Run the simulation to its last step; exit 0 when it completed."""
    rclpy.init(args=args)
    node = None
    status = 1
    try:
        node = SimulatorNode()
        executor = make_executor(node)
        spin_until(executor, node.done)
        status = node.done.result() if node.done.done() else 1
        # Give reliable publishers a moment to deliver the last messages.
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 130
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    raise SystemExit(status)


if __name__ == '__main__':
    main()
