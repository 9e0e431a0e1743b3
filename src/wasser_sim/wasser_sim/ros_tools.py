"""What ``wasser echo`` and ``wasser estop`` do on a run's domain, without a ``ros2`` CLI.

Each call makes one short-lived node in the current ROS environment: the caller
sets ``ROS_DOMAIN_ID`` and the discovery variables first (``scripts/wasser`` takes
them from the run's ``run.json``, :mod:`wasser_sim.run_registry`).
"""
import json
import math
import os
import sys
import time
from typing import Optional, TextIO, Tuple

import rclpy
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool

#: The run's e-stop (simulator and bridge ``estop_topic``): std_msgs/Bool, reliable, volatile.
ESTOP_TOPIC = '/wasser/estop'
#: The name the graph gives an endpoint whose node is not discovered yet.
_UNKNOWN = '_NODE_NAME_UNKNOWN_'


class ToolError(RuntimeError):
    """A tool could not do its job; the message says why (exit 1)."""


def message_class(type_name: str):
    """The Python class of ``pkg/msg/Name``."""
    import importlib
    package, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def to_plain(value):
    """A message as plain data (dicts, lists, numbers, strings) for one JSON line."""
    if hasattr(value, 'get_fields_and_field_types'):
        return {name: to_plain(getattr(value, name))
                for name in value.get_fields_and_field_types()}
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        items = value.tolist() if hasattr(value, 'tolist') else value
        return [to_plain(v) for v in items] if isinstance(items, list) else items
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)       # JSON has no NaN or infinity
    return value


def _node(prefix: str):
    rclpy.init()
    return rclpy.create_node(f'{prefix}_{os.getpid()}', start_parameter_services=False)


def _close(node):
    node.destroy_node()
    rclpy.try_shutdown()


def _domain() -> str:
    return os.environ.get('ROS_DOMAIN_ID', '0')


def _wait(node, done, timeout_s: float, period: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        rclpy.spin_once(node, timeout_sec=period)
    return True


def qos_matching(infos, depth: int) -> QoSProfile:
    """A subscription's QoS that takes all the publishers ``infos`` offer
    (``get_publishers_info_by_topic``): reliable where all are, latched (transient
    local, their kept samples too) where all are."""
    reliable = all(e.qos_profile.reliability == ReliabilityPolicy.RELIABLE for e in infos)
    latched = all(e.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for e in infos)
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


def echo(topic: str, count: Optional[int] = None, wait_s: float = 10.0,
         out: TextIO = sys.stdout) -> int:
    """Print each message on ``topic`` as one JSON line; return the number printed.

    The type comes from the graph (the topic's publishers, waited for up to
    ``wait_s``); the QoS is the strongest every publisher offers, so none is
    left unmatched. Runs until ``count`` messages (None: until interrupted).

    Raises
    ------
    ToolError
        When no publisher of ``topic`` appears within ``wait_s``, or its
        publishers disagree on the type.
    """
    node = _node('wasser_echo')
    try:
        infos = []

        def found():
            infos[:] = node.get_publishers_info_by_topic(topic)
            return bool(infos)
        if not _wait(node, found, wait_s):
            raise ToolError(f'no publisher of {topic} on ROS_DOMAIN_ID {_domain()} within '
                            f'{wait_s:g} s')
        types = sorted({e.topic_type for e in infos})
        if len(types) != 1:
            raise ToolError(f'{topic} has publishers of several types: {", ".join(types)}')
        qos = qos_matching(infos, depth=100)
        printed = [0]

        def show(msg):
            if count is not None and printed[0] >= count:
                return
            out.write(json.dumps(to_plain(msg)) + '\n')
            out.flush()
            printed[0] += 1
        node.create_subscription(message_class(types[0]), topic, show, qos)
        while rclpy.ok() and (count is None or printed[0] < count):
            rclpy.spin_once(node, timeout_sec=0.1)
        return printed[0]
    finally:
        _close(node)


def estop(engage: bool, topic: str = ESTOP_TOPIC, wait_s: float = 10.0,
          ack_s: float = 5.0, required: Optional[str] = None) -> Tuple[bool, str]:
    """Engage (``engage``) or release the e-stop on ``topic``; return (delivered, report).

    Waits up to ``wait_s`` for the topic's subscribers to match (every one the graph
    shows, at least one, and the node ``required`` (``/bridge``) among them: discovery
    shows a graph a piece at a time, and a volatile e-stop sent before the run's
    backend matched never reaches it), publishes once (reliable, like the bridge's
    subscription) and waits up to ``ack_s`` until each has acknowledged it.
    """
    node = _node('wasser_estop')
    try:
        pub = node.create_publisher(Bool, topic, QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE))

        def names(graph=None):
            graph = node.get_subscriptions_info_by_topic(topic) if graph is None else graph
            return sorted(f'{e.node_namespace.rstrip("/")}/{e.node_name}' for e in graph)

        def matched(named=True):
            graph = node.get_subscriptions_info_by_topic(topic)
            # A node's name arrives in discovery a little after its endpoints.
            return bool(graph) and pub.get_subscription_count() >= len(graph) and \
                not (named and any(e.node_name == _UNKNOWN for e in graph)) and \
                (required is None or required in names(graph))
        if not _wait(node, matched, wait_s) and not matched(named=False):
            if required is not None and node.get_subscriptions_info_by_topic(topic):
                return False, (f'{required} does not subscribe to {topic} on ROS_DOMAIN_ID '
                               f'{_domain()} (waited {wait_s:g} s; {", ".join(names())} '
                               'do): the e-stop was not sent')
            return False, (f'nothing subscribes to {topic} on ROS_DOMAIN_ID {_domain()} '
                           f'(waited {wait_s:g} s): the e-stop reached no one')
        listeners = names()
        pub.publish(Bool(data=bool(engage)))
        acked = pub.wait_for_all_acked(Duration(seconds=ack_s))
        word = 'engaged' if engage else 'released'
        if not acked:
            return False, (f'e-stop {word} on {topic} but not acknowledged within '
                           f'{ack_s:g} s by all of {", ".join(listeners)}')
        return True, (f'e-stop {word} on {topic} (ROS_DOMAIN_ID {_domain()}): received by '
                      f'{", ".join(listeners)}')
    finally:
        _close(node)
