"""What the probe nodes share (run as scripts, they import it from their own folder)."""
import time

import rclpy


def spin_for(node, seconds, until=None, slice_s=0.05):
    """Spin ``node`` for ``seconds``, or until ``until()`` is true (checked every
    ``slice_s`` at most); whether ``until`` came true."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=slice_s)
        if until is not None and until():
            return True
    return False
