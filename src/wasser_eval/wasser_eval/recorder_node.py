"""Record the topics of a Wasser run into a self-describing rosbag2/MCAP bag.

Node ``recorder``: every ``discovery_period`` it looks at the ROS graph and subscribes,
with raw (still serialized) messages, to each new topic that has a publisher other than
itself (or only to the topics named in ``topics``).  Messages are written as they come
through :class:`wasser_eval.bag.BagWriter`, which every ``flush_period`` hands a
closed MCAP chunk to the OS: a SIGKILL loses at most the last ``flush_period`` and
:func:`wasser_eval.bag.recover_bag` completes the bag.  SIGINT and SIGTERM close it
properly (MCAP summary and ``metadata.yaml``).

QoS, per topic, so that no publisher is left unmatched: RELIABLE when every publisher
offers reliable (lockstep data then arrives without loss), else BEST_EFFORT;
TRANSIENT_LOCAL when every publisher offers it (the latched ``/wasser/scenario``), else
VOLATILE; keep-last 1000.  When a publisher that the subscription cannot serve appears
later, the subscription is re-made one step weaker.

Log time: the bag's log time of a message is the *system* time at which the recorder
received it, as ``ros2 bag record`` does, also under ``use_sim_time`` (sim time may be
zero before ``/clock`` arrives, and stands still while a lockstep simulator waits).  The
simulation time of a message is in its header stamp, and ``/clock`` is recorded.
Discovery and flushing run on steady-clock timers for the same reason.

With ``foxglove_port`` >= 0 it also serves the run to Foxglove from the messages it
records (:func:`wasser_eval.foxglove_node.declare_live_view`; ``wasser run
--foxglove``): watching adds no subscription to the run.
"""
import functools
import importlib
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Set

import rclpy
import yaml
from ament_index_python.packages import get_package_share_directory
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidHandle, ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                QosReliability, QosTime)

from wasser_eval.bag import BagError, BagWriter, ensure_type, wasser_typestore
from wasser_eval.foxglove_node import RAW_DECODERS, declare_live_view

#: Subscription queue depth: deep enough for a burst of a whole team's lockstep step.
DEPTH = 1000
#: The longest /clock is left unsubscribed while other subscriptions match [s].
CLOCK_DEFER_MAX_S = 10.0


@dataclass
class _Recorded:
    """One topic being recorded."""

    msgtype: str
    connection: object
    subscription: object
    reliable: bool
    transient_local: bool


class Recorder(Node):
    """Subscribe raw to the run's topics and write them into an MCAP bag."""

    def __init__(self):
        super().__init__('recorder')
        self.declare_parameter('output', '', ParameterDescriptor(
            description='bag directory to create (required); it must not exist or be empty',
            read_only=True))
        self.declare_parameter('topics', Parameter.Type.STRING_ARRAY, ParameterDescriptor(
            description='topics to record (relative names resolve in the node namespace); '
                        'unset or empty: every topic with a publisher other than the recorder',
            read_only=True))
        self.declare_parameter('discovery_period', 0.5, ParameterDescriptor(
            description='period of looking for new topics and publishers [s]',
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0)],
            read_only=True))
        self.declare_parameter('flush_period', 0.5, ParameterDescriptor(
            description='period of closing the pending MCAP chunk and flushing the file: '
                        'at most this much is lost when the recorder is killed [s]',
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0)],
            read_only=True))
        self.declare_parameter('scenario_yaml', '', ParameterDescriptor(
            description="scenario YAML text, stored in the bag's custom_data "
                        "'wasser.scenario' (pass it in a --params-file: on the command line "
                        'rcl would parse the YAML)',
            read_only=True))

        scenario_yaml = self.get_parameter('scenario_yaml').value
        #: Foxglove view fed with what is recorded (None: not served).
        self.view = declare_live_view(self, scenario_yaml, RAW_DECODERS)
        output = self.get_parameter('output').value
        if not output:
            raise ValueError("parameter 'output' (the bag directory) is required")
        try:
            topics = self.get_parameter('topics').value or []
        except ParameterUninitializedException:
            topics = []
        self._wanted: Set[str] = {self.resolve_topic_name(t) for t in topics if t}

        share = Path(get_package_share_directory('wasser_msgs')) / 'msg'
        self._typestore = wasser_typestore(share)
        self._bag = BagWriter(output, self._typestore,
                              scenario_yaml=scenario_yaml,
                              custom_data={'wasser.log_time': 'system time of receipt'})
        self._system_clock = Clock(clock_type=ClockType.SYSTEM_TIME)
        self._recorded: Dict[str, _Recorded] = {}
        self._retired = set()                  # id() of the subscriptions _weaken replaced
        self._retired_subscriptions = []       # ... kept alive (see _weaken)
        self._clock_seen: Optional[float] = None   # when /clock was first held back
        self._ignored: Set[str] = set()

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(self.get_parameter('discovery_period').value, self._discover,
                          clock=steady)
        self.create_timer(self.get_parameter('flush_period').value, self._bag.flush,
                          clock=steady)
        self.get_logger().info(
            f'recording {sorted(self._wanted) if self._wanted else "every topic"} '
            f'into {output}')
        self._discover()

    # ------------------------------------------------------------------ discovery

    def _discover(self):
        # /clock last: it waits for the subscriptions the same look starts (_matched).
        found = sorted(self.get_topic_names_and_types(), key=lambda tt: tt[0] == '/clock')
        for topic, types in found:
            if (self._wanted and topic not in self._wanted) or topic in self._ignored:
                continue
            publishers = [p for p in self.get_publishers_info_by_topic(topic)
                          if not self._is_own(p)]
            if not publishers:
                continue  # only subscribers so far, or only the recorder: QoS unknown
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           for p in publishers)
            transient_local = all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                  for p in publishers)
            recorded = self._recorded.get(topic)
            if recorded is None and topic == '/clock' and not self._matched():
                # A lockstep simulator starts step 0 once the recorder listens to /clock:
                # subscribe there last, when every other subscription has matched its
                # publishers (seeing a subscription in the graph does not mean it has
                # matched; under load the first belief of a step-0 robot was lost).
                continue
            if recorded is None:
                self._start(topic, types, publishers, reliable, transient_local)
            elif ((recorded.reliable and not reliable)
                  or (recorded.transient_local and not transient_local)):
                self._weaken(topic, recorded, reliable, transient_local)

    def _matched(self) -> bool:
        """Every wanted topic is recorded and matched to its publishers, or /clock has
        waited CLOCK_DEFER_MAX_S since it was first seen (asked only while it waits)."""
        now = time.monotonic()
        if self._clock_seen is None:
            self._clock_seen = now
        if now - self._clock_seen > CLOCK_DEFER_MAX_S:
            return True
        if self._wanted and not (self._wanted - {'/clock'} - self._ignored
                                 <= set(self._recorded)):
            return False
        if not self._wanted and not self._recorded:
            return False        # every topic: none seen yet but the clock
        return all(r.subscription.get_publisher_count() >= 1
                   for r in self._recorded.values())

    def _start(self, topic: str, types: List[str], publishers, reliable: bool,
               transient_local: bool):
        msgtype = types[0]
        if len(types) > 1:
            self.get_logger().warning(f'{topic} has several types {types}: recording '
                                      f'{msgtype} only')
        try:
            ensure_type(self._typestore, msgtype)
            msg_class = _message_class(msgtype)
        except (BagError, ImportError, AttributeError, ValueError) as err:
            self.get_logger().warning(f'not recording {topic} ({msgtype}): {err}')
            self._ignored.add(topic)
            return
        offered = [_offered_qos(p.qos_profile) for p in publishers]
        connection = self._bag.add_topic(topic, msgtype, offered)
        subscription = self._subscribe(msg_class, topic, connection, reliable, transient_local)
        self._recorded[topic] = _Recorded(msgtype, connection, subscription, reliable,
                                          transient_local)
        self.get_logger().info(f'recording {topic} ({msgtype}, '
                               f'{_qos_words(reliable, transient_local)})')

    def _weaken(self, topic: str, recorded: _Recorded, reliable: bool, transient_local: bool):
        # A reliable (transient local) subscription does not match a best-effort (volatile)
        # publisher: re-subscribe so the newcomer is recorded too.  Only ever weaker, so
        # a transient-local history is never delivered twice.
        reliable = recorded.reliable and reliable
        transient_local = recorded.transient_local and transient_local
        self.get_logger().warning(f'{topic}: a new publisher needs '
                                  f'{_qos_words(reliable, transient_local)}; re-subscribing')
        # The old subscription is retired, not destroyed: destroying one while the
        # EventsExecutor still holds its events crashed the recorder (a segfault, seen
        # once in test_gates). A retired one's messages are dropped, so nothing is
        # recorded twice; it lives on, a reader more, until the recorder ends.
        self._retired.add(id(recorded.subscription))
        self._retired_subscriptions.append(recorded.subscription)
        recorded.subscription = self._subscribe(_message_class(recorded.msgtype), topic,
                                                recorded.connection, reliable, transient_local)
        recorded.reliable, recorded.transient_local = reliable, transient_local

    def _subscribe(self, msg_class, topic: str, connection, reliable: bool,
                   transient_local: bool):
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                        else DurabilityPolicy.VOLATILE))
        # One-argument callback: the EventsExecutor fails on (msg, info) raw callbacks.
        holder = []
        subscription = self.create_subscription(
            msg_class, topic, functools.partial(self._on_message, connection, holder), qos,
            raw=True)
        holder.append(id(subscription))
        return subscription

    def _is_own(self, endpoint) -> bool:
        return (endpoint.node_name == self.get_name()
                and endpoint.node_namespace == self.get_namespace())

    # ------------------------------------------------------------------ recording

    def _on_message(self, connection, holder, rawdata: bytes):
        if holder[0] in self._retired:
            return              # a subscription _weaken replaced
        self._bag.write(connection, self._system_clock.now().nanoseconds, rawdata)
        if self.view is not None:
            self.view.feed(connection.topic, rawdata)

    def close(self) -> Dict[str, int]:
        """Close the bag (summary and metadata.yaml) and log the messages per topic."""
        counts = self._bag.close()
        total = sum(counts.values())
        lines = ''.join(f'\n  {topic}: {n}' for topic, n in sorted(counts.items()))
        self.get_logger().info(f'closed {self._bag.path}: {total} messages in '
                               f'{len(counts)} topics{lines}')
        return counts


def _message_class(msgtype: str):
    """Python class of ``pkg/msg/Name`` (what rclpy needs to subscribe)."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def _offered_qos(profile) -> Qos:
    """rosbags' record of a publisher's offered QoS (rclpy and rosbags share enum values)."""
    def enum(cls, value, unknown):
        try:
            return cls(int(value))
        except ValueError:
            return unknown

    def duration(value) -> QosTime:
        sec, nsec = divmod(value.nanoseconds, 10**9)
        return QosTime(sec, nsec)

    return Qos(enum(QosHistory, profile.history, QosHistory.UNKNOWN), profile.depth,
               enum(QosReliability, profile.reliability, QosReliability.UNKNOWN),
               enum(QosDurability, profile.durability, QosDurability.UNKNOWN),
               duration(profile.deadline), duration(profile.lifespan),
               enum(QosLiveliness, profile.liveliness, QosLiveliness.UNKNOWN),
               duration(profile.liveliness_lease_duration),
               profile.avoid_ros_namespace_conventions)


def _qos_words(reliable: bool, transient_local: bool) -> str:
    return (f'{"reliable" if reliable else "best effort"}, '
            f'{"transient local" if transient_local else "volatile"}')


def _make_executor():
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return SingleThreadedExecutor()
    return EventsExecutor()


def main(args=None):
    """Record until SIGINT or SIGTERM, then close the bag."""
    # rclpy turns SIGINT and SIGTERM into a context shutdown, which the executor reports
    # as ExternalShutdownException between callbacks.  Python's own SIGINT handler would
    # also raise KeyboardInterrupt wherever the interpreter is, possibly inside a bag
    # write; make it a no-op (rclpy chains to it) so the bag is always closed whole.
    signal.signal(signal.SIGINT, lambda signum, frame: None)
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        try:
            node = Recorder()
        except (BagError, ValueError, yaml.YAMLError) as err:
            get_logger('recorder').fatal(str(err))
            status = 1
        else:
            executor = _make_executor()
            executor.add_node(node)
            # spin_once in a loop: EventsExecutor.spin() was seen to hang (rclpy 7.1).
            while rclpy.ok():
                try:
                    executor.spin_once(timeout_sec=0.1)
                except InvalidHandle:
                    # A QoS event of a subscription that _weaken has just replaced
                    # (destroyed) was still queued: nothing to take, keep recording.
                    continue
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            try:
                node.close()  # before any DDS teardown, which has been seen to hang
                if node.view is not None:
                    node.get_logger().info(f'served {node.view.close()} steps to Foxglove')
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(status)


if __name__ == '__main__':
    main()
