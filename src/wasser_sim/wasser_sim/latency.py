"""Fix -> cmd_vel latency of a real-time run, as the simulator measures it.

Each tick the simulator notes when it hands every robot its fix to DDS; an agent
publishes its command, then its safety status stamped with the fix it decided on, so the
command taken just before a status answers the fix that status names.  The time in
between (two transports, the agent's step, and the simulator's own executor taking the
command) is that robot's fix -> cmd_vel latency; a fix no status names, or whose
command came after its status, is not answered.  The simulator logs one line at the end
(:func:`latency_line`), which ``wasser run`` reads back (:func:`read_latency`).

No rclpy.
"""
import math
import re
from typing import Sequence, Tuple

import numpy as np

_LINE_RE = re.compile(rb'fix -> cmd_vel: median ([0-9.]+|nan) ms, 95th percentile '
                      rb'([0-9.]+|nan) ms, (\d+) answers to (\d+) fixes')


def latency_line(latencies_s: Sequence[float], fixes: int) -> str:
    """The simulator's last line on latency: ``latencies_s`` [s] of the answered fixes of
    ``fixes`` sent."""
    lat = np.asarray(latencies_s, float) * 1e3
    median, p95 = ((float(np.median(lat)), float(np.percentile(lat, 95))) if lat.size
                   else (math.nan, math.nan))
    return (f'fix -> cmd_vel: median {median:.3f} ms, 95th percentile {p95:.3f} ms, '
            f'{lat.size} answers to {fixes} fixes')


def read_latency(log: bytes) -> Tuple[float, float, int, int]:
    """(median [ms], 95th percentile [ms], answers, fixes) from a simulator's log; NaNs
    and zeros when it has no such line (a lockstep run)."""
    found = _LINE_RE.findall(log)
    if not found:
        return math.nan, math.nan, 0, 0
    median, p95, n, fixes = found[-1]
    return float(median), float(p95), int(n), int(fixes)
