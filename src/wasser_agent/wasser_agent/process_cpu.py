"""What an agent process spends on its decisions: CPU time per decision, for its log.

Every command an agent publishes is one decision; a process (one agent, or a team_node's
several) counts them and reads its CPU time (every thread: DDS's included) at each.  From
the first decision to the last, CPU time over decisions is what one robot's step costs on
this computer: the figure that tells whether an agent fits on a robot's own small CPU.
The process logs it when it ends (:meth:`ProcessCpu.line`), and ``wasser run`` adds up its
processes' lines (:func:`read_cpu_lines`).

No rclpy.
"""
import re
import time
from typing import Iterable, Optional, Tuple

_LINE_RE = re.compile(rb'cpu: ([0-9.]+) s over (\d+) decisions after the first')


class ProcessCpu:
    """CPU time of this process from its first decision to its latest."""

    def __init__(self, clock=time.process_time):
        self._clock = clock
        self.first: Optional[float] = None
        self.last: Optional[float] = None
        self.decisions = 0

    def decided(self):
        """One decision was published."""
        now = self._clock()
        if self.first is None:
            self.first = now
        self.last = now
        self.decisions += 1

    @property
    def after_first(self) -> Tuple[float, int]:
        """(CPU time [s], decisions) from the first decision to the latest."""
        if self.first is None:
            return 0.0, 0
        return self.last - self.first, self.decisions - 1

    def line(self) -> Optional[str]:
        """The log line (None before a second decision)."""
        cpu, n = self.after_first
        if n <= 0:
            return None
        return (f'cpu: {cpu:.4f} s over {n} decisions after the first '
                f'({cpu / n * 1e3:.3f} ms each)')


def read_cpu_lines(logs: Iterable[bytes]) -> Tuple[float, int, int]:
    """(CPU time [s], decisions, processes) summed over the processes' logs that have a
    cpu line (the last of each; a process killed before its end has none)."""
    cpu, n, processes = 0.0, 0, 0
    for text in logs:
        found = _LINE_RE.findall(text)
        if found:
            cpu += float(found[-1][0])
            n += int(found[-1][1])
            processes += 1
    return cpu, n, processes
