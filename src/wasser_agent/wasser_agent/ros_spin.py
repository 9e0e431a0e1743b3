"""Spinning helpers shared by the Wasser nodes.

rclpy's EventsExecutor (about half the latency and five times the throughput of
the default executor here) never fires timers when ``spin()`` or
``spin_until_future_complete()`` is called without a timeout in rclpy 7.1
(Jazzy): it blocks for good. Spinning in bounded slices avoids that.
"""
import rclpy
import rclpy.experimental
from rclpy.task import Future

_SLICE_S = 0.5


def make_executor(node):
    """An EventsExecutor serving ``node``."""
    executor = rclpy.experimental.EventsExecutor()
    executor.add_node(node)
    return executor


def spin_until(executor, future=None):
    """Spin until ``future`` is done (or forever when None) or rclpy shuts down."""
    target = future if future is not None else Future()
    while rclpy.ok() and not target.done():
        executor.spin_until_future_complete(target, timeout_sec=_SLICE_S)
