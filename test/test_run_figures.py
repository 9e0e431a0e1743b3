"""The figures a run prints beside its real-time factor: the agents' CPU time per
decision (each agent process logs its own) and, in real time, the simulator's
fix -> cmd_vel latency; their lines as written and as read back."""
import math

import numpy as np
import pytest

from wasser_agent.process_cpu import ProcessCpu, read_cpu_lines
from wasser_sim.latency import latency_line, read_latency


def test_a_process_counts_its_cpu_from_its_first_decision():
    times = iter([1.0, 2.0, 4.0, 7.0, 11.0])
    cpu = ProcessCpu(clock=lambda: next(times))
    assert cpu.line() is None and cpu.after_first == (0.0, 0)
    cpu.decided()
    assert cpu.line() is None, 'one decision spans no time'
    for _ in range(4):
        cpu.decided()
    assert cpu.after_first == (10.0, 4)
    assert cpu.line() == 'cpu: 10.0000 s over 4 decisions after the first (2500.000 ms each)'


def test_the_run_adds_up_its_processes_lines():
    a, b = ProcessCpu(clock=iter([0.0, 0.5, 1.0]).__next__), ProcessCpu(
        clock=iter([3.0, 3.25]).__next__)
    for _ in range(3):
        a.decided()
    for _ in range(2):
        b.decided()
    logs = [f'[INFO] robot 0: ...\n{a.line()}\n'.encode(), f'{b.line()}\n'.encode(),
            b'an agent killed before its end logs nothing\n']
    assert read_cpu_lines(logs) == (pytest.approx(1.25), 3, 2)
    assert read_cpu_lines([]) == (0.0, 0, 0)


def test_the_latency_line_reads_back():
    rng = np.random.default_rng(0)
    lat = rng.uniform(0.5e-3, 4e-3, 997)
    line = latency_line(lat, 1000)
    median, p95, n, fixes = read_latency(f'[INFO] [1.0] [simulator]: {line}\n'.encode())
    assert (n, fixes) == (997, 1000) and line.endswith('997 answers to 1000 fixes')
    assert median == pytest.approx(np.median(lat) * 1e3, abs=1e-3)
    assert p95 == pytest.approx(np.percentile(lat, 95) * 1e3, abs=1e-3)
    # No answer at all (every agent silent): NaN, not 0 ms.
    median, p95, n, fixes = read_latency(latency_line([], 50).encode())
    assert math.isnan(median) and math.isnan(p95) and (n, fixes) == (0, 50)
    # A lockstep run has no such line.
    assert read_latency(b'done: 300 steps in 1.0 s\n')[2:] == (0, 0)
