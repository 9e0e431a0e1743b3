"""Belief relay: every robot's belief of a lockstep step, in one message.

Node ``belief_relay`` (``wasser run --belief-relay``).  Each agent publishes its own
``belief`` as always (the bag, the monitor and any peer that wants it keep reading
those); the relay subscribes to them once and, when every robot's belief of step k
has arrived, publishes them together on ``/wasser/team_beliefs``
(``wasser_msgs/TeamBeliefs``, ascending robot id).  Agents started with
``team_beliefs_topic`` subscribe to that one topic instead of their N - 1 teammates':
a step costs N + N deliveries instead of N (N - 1), and an agent one callback instead
of N - 1 (docs/performance.md, "Belief relay").

=============================  ========================================  ===
``/robot_<i>/belief``          wasser_msgs/Belief                        in
``/wasser/team_beliefs``       wasser_msgs/TeamBeliefs                   out
=============================  ========================================  ===

It forwards a belief only from its own robot's topic (``robot_id`` equal to the
topic's id; anything else is counted and dropped, as an agent would drop it), and
a step that is still incomplete ``wait_timeout`` after its first belief is sent
with the beliefs it has: a silent robot costs its teammates their own
``neighbor_timeout`` wait, as without the relay.  Lockstep only: in real time an
agent acts on each fix with the latest beliefs, which per-robot topics give it
without the relay's hop.
"""
import time

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from wasser_agent.cdr import READ_ERRORS, CdrReader, CdrWriter, message_paths
from wasser_agent.ros_spin import make_executor, spin_until
from wasser_msgs.msg import Belief, TeamBeliefs

#: Default topic of the gathered beliefs.
TEAM_BELIEFS_TOPIC = '/wasser/team_beliefs'
# Raw in and out (wasser_agent.cdr): the relay is on every lockstep step's path.
_BELIEF = CdrReader(Belief, message_paths(Belief), deserialize_message)
_TEAM = CdrWriter(TeamBeliefs)


def team_beliefs_qos(depth: int = 50) -> QoSProfile:
    """QoS of ``/wasser/team_beliefs``: reliable and transient local, as the agents'
    own beliefs, so that a step published before an agent matched still reaches it."""
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class BeliefRelay(Node):
    """Gather each lockstep step's beliefs and publish them in one message."""

    def __init__(self):
        super().__init__('belief_relay')
        p = self.declare_parameter
        self.n = p('n_robots', 10, ParameterDescriptor(
            description='team size: robots 0 .. n_robots - 1',
            integer_range=[IntegerRange(from_value=1, to_value=2000, step=1)],
            read_only=True)).value
        belief_topic = p('belief_topic', '/robot_{id}/belief', ParameterDescriptor(
            description='topic of robot {id} belief', read_only=True)).value
        output = p('output', TEAM_BELIEFS_TOPIC, ParameterDescriptor(
            description='topic of the gathered beliefs', read_only=True)).value
        self.wait_timeout = p('wait_timeout', 1.0, ParameterDescriptor(
            description='send an incomplete step this long after its first belief [s]; '
                        "keep it below the agents' neighbor_timeout",
            floating_point_range=[FloatingPointRange(from_value=0.001, to_value=60.0)])).value
        self.pub = self.create_publisher(TeamBeliefs, output, team_beliefs_qos())
        self._steps = {}        # step -> {robot id: Belief}
        self._first = {}        # step -> steady time of its first belief [s]
        self._sent = -1         # the latest step sent
        self.dropped = 0
        for j in range(self.n):
            self.create_subscription(Belief, belief_topic.format(id=j),
                                     lambda raw, j=j: self._on_raw(j, raw),
                                     team_beliefs_qos(), raw=True)
        self.create_timer(0.05, self._flush_late, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'relaying the beliefs of {self.n} robots to {output}')

    def _on_raw(self, j: int, raw: bytes):
        try:
            msg = _BELIEF.message(raw)
        except READ_ERRORS:         # bytes that are no Belief
            self.dropped += 1
            return
        self._on_belief(j, msg)

    def _on_belief(self, j: int, msg):
        # msg: a wasser_msgs/Belief, or its fields read from the bytes (_BELIEF).
        step = int(msg.step)
        if int(msg.robot_id) != j or step <= self._sent:
            self.dropped += 1      # another robot's claim, or a step already sent
            return
        got = self._steps.setdefault(step, {})
        self._first.setdefault(step, time.monotonic())
        got[j] = msg
        if len(got) == self.n:
            self._send(step)

    def _flush_late(self):
        now = time.monotonic()
        for step in sorted(s for s, t in self._first.items() if now - t > self.wait_timeout):
            if step > self._sent:
                self._send(step)

    def _send(self, step: int):
        # Older incomplete steps go first, with what they have: every step once, in order.
        for old in sorted(s for s in self._steps if s < step):
            self._publish(old)
        self._publish(step)

    def _publish(self, step: int):
        got = self._steps.pop(step)
        self._first.pop(step, None)
        self._sent = max(self._sent, step)
        self.pub.publish(team_beliefs_bytes(step, [got[j] for j in sorted(got)]))


def team_beliefs_bytes(step: int, beliefs) -> bytes:
    """The serialized TeamBeliefs of ``beliefs`` at ``step`` (:func:`team_beliefs_fields`)."""
    return _TEAM.pack_fields(team_beliefs_fields(step, beliefs))


def team_beliefs_fields(step: int, beliefs) -> dict:
    """The TeamBeliefs of ``beliefs`` (wasser_msgs/Belief or their fields, ascending robot
    id) at ``step``, by field path (``CdrWriter.pack_fields``).

    Entry i of each array is field by field ``beliefs[i]``; the header is the first one's.
    """
    head = beliefs[0].header
    return {
        'header.stamp.sec': head.stamp.sec, 'header.stamp.nanosec': head.stamp.nanosec,
        'header.frame_id': head.frame_id, 'step': step,
        'robot_id': [b.robot_id for b in beliefs],
        'frame_id': [b.header.frame_id for b in beliefs],
        'stamp_sec': [b.header.stamp.sec for b in beliefs],
        'stamp_nanosec': [b.header.stamp.nanosec for b in beliefs],
        'x': [b.x for b in beliefs], 'y': [b.y for b in beliefs],
        'covariance': [v for b in beliefs for v in b.covariance],
        'heading': [b.heading for b in beliefs],
        'heading_variance': [b.heading_variance for b in beliefs],
        'covariance_clamped': [b.covariance_clamped for b in beliefs],
        'fix_x': [b.fix_x for b in beliefs], 'fix_y': [b.fix_y for b in beliefs],
        'fix_covariance': [v for b in beliefs for v in b.fix_covariance],
        'meeting_point': [v for b in beliefs for v in b.meeting_point]}


def pack_team_beliefs(step: int, beliefs) -> TeamBeliefs:
    """:func:`team_beliefs_fields` as a wasser_msgs/TeamBeliefs message: the bytes the
    relay publishes, read back."""
    return deserialize_message(team_beliefs_bytes(step, beliefs), TeamBeliefs)


def unpack_team_beliefs(msg: TeamBeliefs) -> list:
    """The wasser_msgs/Belief of each entry of ``msg``: :func:`pack_team_beliefs` undone.

    Raises
    ------
    ValueError
        When the arrays do not hold one entry per robot id.
    """
    n = len(msg.robot_id)
    if (len(msg.covariance), len(msg.fix_covariance), len(msg.meeting_point)) != \
            (4 * n, 4 * n, 2 * n):
        raise ValueError('team beliefs: arrays of unequal lengths')
    out = []
    for i in range(n):
        b = Belief()
        b.header.frame_id = msg.frame_id[i]
        b.header.stamp.sec, b.header.stamp.nanosec = msg.stamp_sec[i], msg.stamp_nanosec[i]
        b.robot_id, b.step = msg.robot_id[i], msg.step
        b.x, b.y = msg.x[i], msg.y[i]
        b.covariance = list(msg.covariance[4 * i:4 * i + 4])
        b.heading, b.heading_variance = msg.heading[i], msg.heading_variance[i]
        b.covariance_clamped = msg.covariance_clamped[i]
        b.fix_x, b.fix_y = msg.fix_x[i], msg.fix_y[i]
        b.fix_covariance = list(msg.fix_covariance[4 * i:4 * i + 4])
        b.meeting_point = list(msg.meeting_point[2 * i:2 * i + 2])
        out.append(b)
    return out


def main(args=None):
    """Relay until SIGINT or SIGTERM."""
    rclpy.init(args=args)
    node = None
    try:
        node = BeliefRelay()
        spin_until(make_executor(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if node.dropped:
                print(f'belief_relay: {node.dropped} beliefs dropped', flush=True)
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
