"""Replay a bag: republish its messages on their topics, unchanged, in their timing.

Node ``replay``.  The recorded CDR bytes are published as they are (rclpy publishes
``bytes`` as a serialized message), with the publishers' recorded QoS, so a live graph
(a recorder, ``viz``, Foxglove's bridge, an agent) sees what the run's nodes sent::

    python -m wasser_eval.replay_node BAG [--rate R] [--loop] [--topics RE ...]
                                          [--exclude RE] [--recover] [--wait-timeout S]
    python -m wasser_eval.replay_node --ros-args -p bag:=BAG -p rate:=2.0 \\
        -p loop:=false -p "topics:=['/robot_.*/belief', '/clock']"

(command-line options override ``--ros-args`` parameters).

* Timing: message k goes out ``(t_k - t_0) / rate`` seconds (steady clock) after the
  start, ``t`` being the bag's log (receipt) time; ``/clock`` is replayed like any topic,
  so ``use_sim_time`` listeners follow the recorded simulation time.  With ``loop`` the
  bag starts over after its last message (sim time then jumps back).
* Topics: those whose full name matches one of the ``topics`` regular expressions (all
  when empty), except those matching ``exclude`` (default ``/rosout`` and
  ``/parameter_events``: other nodes' logs and parameters are not replayed into a live
  graph).  A topic whose message type is not installed here is skipped with a warning.
* QoS: reliable when every recorded publisher offered reliable, else best effort;
  transient local when every one did (the latched ``/wasser/scenario``), else volatile;
  keep-last ``depth`` (recorded depths are not known, rclpy reports 0).
* Start: waits until every replayed topic has ``wait_for_subscribers`` subscribers, at
  most ``wait_timeout`` seconds, then starts anyway (with a warning).
* End: waits (at most ``ack_timeout``) until reliable subscribers acknowledged every
  message, and exits 0; 1 when the bag cannot be read (a message, no traceback), 130
  when interrupted.
* ``foxglove_port`` (``--foxglove [PORT]``): also serves the team to the Foxglove app
  over its WebSocket protocol (:class:`wasser_eval.foxglove_server.TeamServer`), drawn
  from the replayed robots' topics at their recorded simulation time; the replay then
  starts as soon as a Foxglove client subscribes (or after ``wait_timeout``).
* ``recover``: first completes a bag whose recorder was killed
  (:func:`wasser_eval.bag.recover_bag`; it rewrites the bag in place).
"""
import argparse
import importlib
import re
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.duration import Duration
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosReliability

from wasser_agent.ros_spin import make_executor
from wasser_eval.bag import (BagError, read_bag, recover_bag, resolve_bag_path,
                             wasser_typestore)

#: Topics not replayed unless ``exclude`` says otherwise.
DEFAULT_EXCLUDE = '/rosout|/parameter_events'
#: Publisher history depth: a fast replay must not overwrite unacknowledged messages.
DEPTH = 1000
#: Longest single wait between two messages, so that a shutdown is seen quickly [s].
_SLICE_S = 0.1
#: The robots' topics that the Foxglove server draws from.


# ------------------------------------------------------------------ the plan (no ROS)

@dataclass(frozen=True)
class ReplayTopic:
    """One topic to replay and the QoS its publisher gets."""

    name: str
    msgtype: str
    count: int
    reliable: bool
    transient_local: bool


def select_topics(connections, patterns: Sequence[str] = (),
                  exclude: str = DEFAULT_EXCLUDE) -> List[ReplayTopic]:
    """Topics of a bag's rosbags ``connections`` to replay, sorted by name.

    Parameters
    ----------
    connections : iterable of rosbags Connection
        ``AnyReader.connections``; several per topic are merged.
    patterns : sequence of str
        Regular expressions; a topic is replayed when its full name matches one of them
        (every topic when empty).  A plain topic name matches itself.
    exclude : str
        Regular expression of topics never replayed ('' for none).

    Raises
    ------
    BagError
        When a pattern is not a valid regular expression.
    """
    try:
        wanted = [re.compile(p) for p in patterns if p]
        dropped = re.compile(exclude) if exclude else None
    except re.error as err:
        raise BagError(f'bad topic regular expression: {err}') from None
    by_topic: Dict[str, List] = {}
    for c in connections:
        by_topic.setdefault(c.topic, []).append(c)
    out = []
    for name, conns in sorted(by_topic.items()):
        if wanted and not any(p.fullmatch(name) for p in wanted):
            continue
        if dropped is not None and dropped.fullmatch(name):
            continue
        offered = [q for c in conns for q in _offered(c)]
        reliable, transient_local = replay_qos(offered)
        out.append(ReplayTopic(name, conns[0].msgtype, sum(c.msgcount for c in conns),
                               reliable, transient_local))
    return out


def _offered(connection) -> list:
    ext = getattr(connection, 'ext', None)
    profiles = getattr(ext, 'offered_qos_profiles', None)
    return list(profiles) if isinstance(profiles, (list, tuple)) else []


def replay_qos(offered: Sequence) -> Tuple[bool, bool]:
    """(reliable, transient local) for a topic's recorded publisher QoS profiles.

    Reliable only when every recorded publisher was (a reliable publisher serves every
    subscriber; a best-effort one could not have fed a reliable subscriber in the run);
    transient local likewise.  Reliable and volatile when nothing was recorded.
    """
    if not offered:
        return True, False
    reliable = all(q.reliability == QosReliability.RELIABLE for q in offered)
    transient_local = all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    return reliable, transient_local


def due_time(log_time_ns: int, first_ns: int, rate: float) -> float:
    """Seconds after the start at which a message logged at ``log_time_ns`` goes out."""
    return max(0, log_time_ns - first_ns) * 1e-9 / rate


def message_class(msgtype: str):
    """Python class of ``pkg/msg/Name``; ImportError or AttributeError when not installed."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


# ------------------------------------------------------------------ the node

class Replayer(Node):
    """Publish a bag's messages; see the module docstring."""

    def __init__(self, parameter_overrides: Iterable[Parameter] = ()):
        super().__init__('replay', parameter_overrides=list(parameter_overrides))
        p = self.declare_parameter
        self.bag = p('bag', '', ParameterDescriptor(
            description='bag directory (or .mcap file) to replay (required)',
            read_only=True)).value
        self.rate = p('rate', 1.0, ParameterDescriptor(
            description='speed factor of the replay (2.0: twice as fast)',
            floating_point_range=[FloatingPointRange(from_value=1e-3, to_value=1e6)],
            read_only=True)).value
        self.loop = p('loop', False, ParameterDescriptor(
            description='start over after the last message, until interrupted',
            read_only=True)).value
        p('topics', Parameter.Type.STRING_ARRAY, ParameterDescriptor(
            description='regular expressions of the topics to replay (full match); '
                        'unset or empty: every topic', read_only=True))
        self.exclude = p('exclude', DEFAULT_EXCLUDE, ParameterDescriptor(
            description="regular expression of topics not replayed ('' for none)",
            read_only=True)).value
        self.recover = p('recover', False, ParameterDescriptor(
            description='first complete a bag whose recorder was killed (in place)',
            read_only=True)).value
        self.wait_for_subscribers = p('wait_for_subscribers', 1, ParameterDescriptor(
            description='subscribers every replayed topic needs before the start',
            integer_range=[IntegerRange(from_value=0, to_value=1000, step=1)],
            read_only=True)).value
        self.wait_timeout = p('wait_timeout', 5.0, ParameterDescriptor(
            description='start anyway after waiting this long for subscribers [s]',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0)],
            read_only=True)).value
        self.foxglove_port = p('foxglove_port', -1, ParameterDescriptor(
            description='also serve the team to the Foxglove app on this WebSocket port '
                        '(0: any free one; -1: do not serve)',
            integer_range=[IntegerRange(from_value=-1, to_value=65535, step=1)],
            read_only=True)).value
        self.ack_timeout = p('ack_timeout', 5.0, ParameterDescriptor(
            description='at the end, wait this long for reliable deliveries [s]',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0)],
            read_only=True)).value
        try:
            patterns = self.get_parameter('topics').value or []
        except ParameterUninitializedException:
            patterns = []

        if not self.bag:
            raise BagError("no bag given (parameter 'bag', or the BAG argument)")
        self.bag = str(resolve_bag_path(self.bag))   # a run folder's bag/
        if self.recover:
            count = recover_bag(self.bag)
            self.get_logger().info(f'{self.bag}: complete, {count} messages')
        try:
            read_bag(self.bag, topic_regex='(?!)')  # validates, with bag.py's messages
        except BagError as err:
            if 'recover_bag' in str(err):
                raise BagError(f'{err} (or replay with --recover / -p recover:=true)') \
                    from None
            raise
        with AnyReader([Path(self.bag)], default_typestore=wasser_typestore()) as reader:
            selected = select_topics(reader.connections, patterns, self.exclude)
        self.topics: List[ReplayTopic] = []
        self.publishers_by_topic = {}
        for topic in selected:
            try:
                msg_class = message_class(topic.msgtype)
            except (ImportError, AttributeError, ValueError) as err:
                self.get_logger().warning(f'not replaying {topic.name}: type '
                                          f'{topic.msgtype} is not installed here ({err})')
                continue
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                reliability=(ReliabilityPolicy.RELIABLE if topic.reliable
                             else ReliabilityPolicy.BEST_EFFORT),
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if topic.transient_local
                            else DurabilityPolicy.VOLATILE))
            self.publishers_by_topic[topic.name] = self.create_publisher(msg_class,
                                                                         topic.name, qos)
            self.topics.append(topic)
        if not self.topics:
            raise BagError(f'{self.bag}: no topic to replay (topics {patterns or "all"}, '
                           f'exclude {self.exclude!r})')
        self.total = sum(t.count for t in self.topics)
        self.fox = None
        if self.foxglove_port >= 0:
            self._start_foxglove()
        self.get_logger().info(
            f'replaying {self.total} messages on {len(self.topics)} topics from '
            f'{self.bag} at {self.rate:g}x{" in a loop" if self.loop else ""}')

    def _start_foxglove(self):
        from wasser_eval.foxglove_live import serving_banner
        from wasser_eval.foxglove_server import TeamServer
        self.fox_scenario = read_bag(self.bag, topic_regex='(?!)').scenario or {}
        self.fox = TeamServer(port=self.foxglove_port)
        n = int(self.fox_scenario.get('n_robots', 0))
        self.get_logger().info(serving_banner(f'{n} robots', '127.0.0.1', self.fox.port)
                               + '; the replay starts when a client watches')

    def _live_view(self):
        """A fresh :class:`wasser_eval.foxglove_live.LiveView` of the bag's team (each pass)."""
        from wasser_eval.foxglove_live import LiveView
        view = LiveView(self.fox, int(self.fox_scenario.get('n_robots', 0)))
        view.configure(self.fox_scenario)
        return view

    def _serve(self, reader, connection, rawdata, view):
        """Feed one replayed message to the Foxglove view (robots' inputs only)."""
        from wasser_eval.foxglove_live import ROBOT_TOPIC
        if ROBOT_TOPIC.match(connection.topic) is not None:
            # The view draws each step with exactly that step's poses: a bag recorded
            # under load may hold a robot's next truth before another's of this step.
            view.feed(connection.topic, reader.deserialize(rawdata, connection.msgtype))

    # ------------------------------------------------------------------ phases

    def wait_for_subscribers_or_timeout(self, executor) -> bool:
        """Spin until every topic has its subscribers or ``wait_timeout``; True if it has."""
        need = self.wait_for_subscribers
        t0 = time.monotonic()
        deadline = t0 + self.wait_timeout
        while rclpy.ok():
            missing = [t for t, pub in self.publishers_by_topic.items()
                       if pub.get_subscription_count() < need]
            if self.fox is not None and self.fox.watched():
                self.get_logger().info('a Foxglove client watches; starting')
                return True
            if not missing and (self.fox is None or self.wait_for_subscribers == 0):
                self.get_logger().info(f'every topic has {need} subscribers after '
                                       f'{time.monotonic() - t0:.1f} s; starting')
                return True
            if time.monotonic() >= deadline:
                self.get_logger().warning(
                    f'starting after {self.wait_timeout:g} s although {len(missing)} topics '
                    f'have fewer than {need} subscribers: {", ".join(missing[:5])}'
                    f'{" ..." if len(missing) > 5 else ""}')
                return False
            executor.spin_once(timeout_sec=0.05)
        return False

    def play(self, executor) -> int:
        """Publish every message once (or until shut down when looping); return how many."""
        published = 0
        passes = 0
        self.max_lateness = 0.0
        connections_wanted = set(self.publishers_by_topic)
        while rclpy.ok():
            with AnyReader([Path(self.bag)], default_typestore=wasser_typestore()) as reader:
                conns = [c for c in reader.connections if c.topic in connections_wanted]
                start = time.monotonic()
                first: Optional[int] = None
                view = self._live_view() if self.fox is not None else None
                for connection, log_time, rawdata in reader.messages(connections=conns):
                    if first is None:
                        first = log_time
                    due = start + due_time(log_time, first, self.rate)
                    while rclpy.ok():
                        wait = due - time.monotonic()
                        if wait <= 0:
                            break
                        executor.spin_once(timeout_sec=min(wait, _SLICE_S))
                    if not rclpy.ok():
                        return published
                    self.max_lateness = max(self.max_lateness, time.monotonic() - due)
                    self.publishers_by_topic[connection.topic].publish(bytes(rawdata))
                    published += 1
                    if view is not None:
                        self._serve(reader, connection, rawdata, view)
            if not self.loop or first is None:
                break
            passes += 1
            self.get_logger().info(f'pass {passes} done ({published} messages so far)')
        return published

    def wait_for_acks(self) -> bool:
        """Wait for reliable subscribers to acknowledge everything (bounded)."""
        deadline = time.monotonic() + self.ack_timeout
        ok = True
        for topic in self.topics:
            if not topic.reliable:
                continue
            left = max(0.0, deadline - time.monotonic())
            pub = self.publishers_by_topic[topic.name]
            if not pub.wait_for_all_acked(Duration(seconds=left)):
                ok = False
        if not ok:
            self.get_logger().warning(f'not every reliable message was acknowledged within '
                                      f'{self.ack_timeout:g} s')
        return ok


# ------------------------------------------------------------------ command line

def _parse_cli(argv: Sequence[str]) -> List[Parameter]:
    """Parameters given as command-line options (``wasser replay BAG ...``)."""
    parser = argparse.ArgumentParser(
        prog='wasser replay', description='Republish a bag on its topics, with its timing.')
    parser.add_argument('bag', nargs='?', metavar='BAG',
                        help='run folder of wasser run, bag directory or .mcap file')
    parser.add_argument('--rate', type=float, help='speed factor (default 1.0)')
    parser.add_argument('--loop', action='store_true', default=None,
                        help='start over after the last message')
    parser.add_argument('--topics', nargs='+', metavar='RE',
                        help='regular expressions of topics to replay (default all)')
    parser.add_argument('--exclude', metavar='RE',
                        help=f"topics not replayed (default '{DEFAULT_EXCLUDE}')")
    parser.add_argument('--recover', action='store_true', default=None,
                        help='first complete a bag whose recorder was killed')
    parser.add_argument('--foxglove', type=int, nargs='?', const=8765, metavar='PORT',
                        help='also serve the team to the Foxglove app on ws://localhost:PORT '
                             '(PORT default 8765, 0: any free one); the replay starts '
                             'when a client watches, or after --wait-timeout')
    parser.add_argument('--wait-timeout', type=float, metavar='S',
                        help='longest wait for subscribers before the start [s] '
                             '(default 5.0)')
    args = parser.parse_args(argv)
    given = {'bag': args.bag, 'rate': args.rate, 'loop': args.loop, 'topics': args.topics,
             'exclude': args.exclude, 'recover': args.recover,
             'wait_timeout': args.wait_timeout, 'foxglove_port': args.foxglove}
    return [Parameter(name, value=value) for name, value in given.items()
            if value is not None]


def main(argv: Optional[Sequence[str]] = None):
    """Replay; exit 0 at the end, 1 when the bag cannot be replayed, 130 when interrupted.

    ``argv`` are the arguments after the program name (default ``sys.argv[1:]``), options
    and ``--ros-args`` alike.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides = _parse_cli(remove_ros_args(['replay', *argv])[1:])
    # rclpy turns SIGINT and SIGTERM into a context shutdown, which ends the replay loop;
    # it also chains to Python's SIGINT handler, whose KeyboardInterrupt could land in the
    # clean-up below.  Make that one a no-op (as the recorder does).
    signal.signal(signal.SIGINT, lambda signum, frame: None)
    rclpy.init(args=['replay', *argv])
    node = None
    status = 0
    try:
        try:
            node = Replayer(overrides)
        except BagError as err:
            get_logger('replay').fatal(str(err))
            status = 1
        else:
            executor = make_executor(node)
            node.wait_for_subscribers_or_timeout(executor)
            t0 = time.monotonic()
            count = node.play(executor)
            if not rclpy.ok():
                raise ExternalShutdownException()
            t1 = time.monotonic()
            node.wait_for_acks()
            node.get_logger().info(f'replayed {count} messages in {t1 - t0:.2f} s (at most '
                                   f'{node.max_lateness * 1e3:.0f} ms behind schedule); '
                                   f'acknowledged after {time.monotonic() - t1:.2f} s more')
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 130
    finally:
        if node is not None:
            if node.fox is not None:
                node.fox.close()
                node.get_logger().info(f'served {node.fox.published} steps to Foxglove')
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(status)


if __name__ == '__main__':
    main()
