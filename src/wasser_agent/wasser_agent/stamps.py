"""Conversions between ROS stamps and orientations and plain numbers, shared by the nodes.

No rclpy: ``builtin_interfaces`` is a plain message package.
"""
import math

from builtin_interfaces.msg import Time

NS_PER_S = 1_000_000_000


def stamp_ns(stamp) -> int:
    """A ``builtin_interfaces/Time`` (or anything with sec and nanosec) in nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def time_msg(ns: int) -> Time:
    """Nanoseconds as a ``builtin_interfaces/Time``."""
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def yaw_quaternion(yaw: float):
    """(z, w) of the planar quaternion of heading ``yaw`` [rad] (x = y = 0)."""
    return math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def planar_yaw(q) -> float:
    """Heading [rad] of a planar quaternion (roll = pitch = 0), the inverse of yaw_quaternion."""
    return 2.0 * math.atan2(q.z, q.w)
