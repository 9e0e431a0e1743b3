#!/usr/bin/env python3
"""Benchmark Wasser end to end and print one table (issue 8).

Sections, each with a baseline measured in the same run so that figures from a
noisy, shared machine compare as ratios:

1. safety filter: one local QP with 10 neighbours (us), then, on the same random
   dense team configurations at N = 10, 20, 50, 100, 200, 500, 1000 (arena grown
   with N), ms per team step of (a) our N local QPs, (b) the batched team filter
   (``TeamSafetyFilter``, all robots at once), (e) our centralized OSQP QP (11),
   and the Robotarium's centralized barrier certificates (``baselines/``, CVXOPT):
   (c) legacy ``create_single_integrator_barrier_certificate`` and (d) V2
   ``create_si_barrier_certificate``, with the speed-ups (c)/(b) and (d)/(b);
   a baseline predicted to take over 20 s per call is not run (said in its row);
2. the reference runner (whole loop in one process): ms per step;
3. the ROS system in lockstep: steps/s, real-time factor, CPU and memory per
   agent process, sampled from /proc; by packing (``packing``); one agent per
   process with the belief relay at N = 5, 10, 20 and the CPU each extra teammate
   adds (``teammates``); and (section ``foxglove``) the real-time
   factor at N = 10 with ``--foxglove`` (served by the monitor) and a client on every
   channel, as a ratio to runs without it, alternated in the same invocation;
4. real-time mode: latency from a fix being published to the command computed
   from it arriving, measured by a harness node against real agent processes.

Not a test: nothing here asserts a time.  See docs/performance.md.
Usage: scripts/bench.py [--quick] [--full] [--profile] [--only SECTIONS] [--safety-sizes N,...]
"""
import argparse
import cProfile
import json
import math
import os
import pathlib
import pstats
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'scripts'))

from bench_core import median_us, paced_us  # noqa: E402  (also puts src/* on sys.path)

import numpy as np  # noqa: E402

from wasser_agent.agent_core import AgentConfig  # noqa: E402
from wasser_agent.centralized_qp import CentralizedSafetyFilter  # noqa: E402
from wasser_agent.safety import LocalSafetyFilter  # noqa: E402
from wasser_sim.reference import run_reference  # noqa: E402
from wasser_sim.scenario import load_scenario  # noqa: E402

DT = 0.033                  # control period of every scenario here [s]
BIG_ARENA = (-3.2, 3.2, -2.0, 2.0)
AREA_PER_ROBOT = 0.16       # the Robotarium's 3.2 m x 2 m with 40 robots [m^2]
MIN_SEPARATION = 0.22       # of the random team configurations [m]
NOMINAL_GAIN = 1.0          # nominal u = gain (centroid - x), as a rendezvous [1/s]
NOMINAL_CAP = 2.0           # ... capped like AgentCore's 10 v_max [m/s]
CONFIG_NOISE = 0.01         # largest belief std of the random configurations [m]


def scenario_for(n: int, steps: int):
    """The benchmark scenario at team size ``n``: bigger arena, less noise from N = 50.

    Beyond N = 100 the (-3.2, 3.2, -2, 2) arena is scaled to keep its area per robot.
    """
    if n >= 50:
        scale = math.sqrt(n / 100) if n > 100 else 1.0
        return load_scenario(n_robots=n, steps=steps, noise=0.01,
                             arena=tuple(scale * a for a in BIG_ARENA))
    return load_scenario(n_robots=n, steps=steps)


class Table:
    """Rows of (what, value, unit, ratio) printed in sections."""

    def __init__(self):
        self.sections = []

    def section(self, title: str, ratio_name: str):
        self.sections.append((title, ratio_name, []))

    def row(self, what: str, value: float, unit: str, ratio: str = ''):
        self.sections[-1][2].append((what, value, unit, ratio))
        print(f'  {what}: {_fmt(value)} {unit} {ratio}', file=sys.stderr, flush=True)

    def print(self):
        for title, ratio_name, rows in self.sections:
            print()
            print(f'## {title}')
            print(f'| {"what":58s} | {"value":>10s} | {"unit":10s} | {ratio_name:>22s} |')
            print(f'|{"-" * 60}|{"-" * 12}|{"-" * 12}|{"-" * 24}|')
            for what, value, unit, ratio in rows:
                print(f'| {what:58s} | {_fmt(value):>10s} | {unit:10s} | {ratio:>22s} |')


def _fmt(value) -> str:
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'n/a'
    if abs(value) >= 100:
        return f'{value:.0f}'
    if abs(value) >= 10:
        return f'{value:.1f}'
    return f'{value:.2f}'


# -- 1. safety filter -----------------------------------------------------------------


def random_team(n: int, rng: np.random.Generator):
    """A random dense team: positions, covariances and nominals toward the centroid.

    Positions are uniform in a 1.6:1 arena of ``AREA_PER_ROBOT`` m^2 per robot
    (the same density at every N), at least ``MIN_SEPARATION`` apart (dart
    throwing), so every barrier starts non-negative; nominal inputs point at
    the centroid, ``NOMINAL_GAIN (centroid - x)`` capped at ``NOMINAL_CAP``, so
    that the speed limit binds as it does in a rendezvous.
    """
    width = math.sqrt(n * AREA_PER_ROBOT * 1.6)
    height = width / 1.6
    pts = []
    while len(pts) < n:
        p = rng.uniform((-width / 2, -height / 2), (width / 2, height / 2))
        if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= MIN_SEPARATION ** 2 for q in pts):
            pts.append(p)
    X = np.array(pts)
    std = rng.uniform(0.2, 1.0, (n, 2)) * CONFIG_NOISE
    rot = rng.uniform(0, np.pi, n)
    c, s = np.cos(rot), np.sin(rot)
    Rm = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    C = Rm @ (std[:, :, None] ** 2 * np.eye(2)) @ np.swapaxes(Rm, 1, 2)
    U = NOMINAL_GAIN * (X.mean(axis=0) - X)
    speed = np.linalg.norm(U, axis=1, keepdims=True)
    U = U * np.minimum(1.0, NOMINAL_CAP / np.maximum(speed, 1e-9))
    arena = (-width / 2 - 0.3, width / 2 + 0.3, -height / 2 - 0.3, height / 2 + 0.3)
    return X, C, U, arena


#: Team sizes of the safety-filter comparison (the arena grows with N: ``random_team``).
SAFETY_SIZES = (10, 20, 50, 100, 200, 500, 1000)
#: A CVXOPT baseline predicted to take longer than this per call is not run [s].
BASELINE_MAX_S = 20.0
#: Our centralized OSQP QP (11), not the subject here, runs up to this N (1.8 s per call
#: at N = 500 and 15 s at N = 1000 when measured on the machine of docs/performance.md).
CENTRAL_MAX_N = 200


def _safety_plan(n: int, quick: bool):
    """(configurations, rounds of ours, CVXOPT calls per baseline) at team size ``n``.

    Up to N = 100 every configuration goes to every filter in every round, as
    before; from N = 200 a CVXOPT call costs seconds, so each baseline gets one
    call per configuration on the first 1 (``--quick``) or 3 configurations.
    """
    if n <= 100:
        configs = 5 if quick else 20
        rounds = 2 if n >= 50 else 4
        return configs, rounds, configs * rounds
    return (2 if quick else 5), (1 if quick else 2), (1 if quick else 3)


def _team_u(out) -> np.ndarray:
    """The (n, 2) filtered inputs of a ``TeamSafetyFilter.solve`` result."""
    return np.asarray(out.u if hasattr(out, 'u') else out[0], dtype=float)


def _predicted_s(history, n: int) -> tuple:
    """Seconds per call at ``n`` extrapolated from the last two sizes, and the exponent.

    The dense interior point costs between N^3 (the 2N x 2N KKT solve) and N^4
    (forming G^T W G with N^2 / 2 rows); the measured exponent is used, never
    below 3.
    """
    (n1, s1), (n2, s2) = history[-2:] if len(history) > 1 else (history[-1], history[-1])
    k = 3.0 if n1 == n2 else max(3.0, math.log(s2 / s1) / math.log(n2 / n1))
    return s2 * (n / n2) ** k, k


def bench_safety(table: Table, quick: bool, base_us: float, sizes=SAFETY_SIZES):
    """Safety filters on the same random dense teams: ms per team step and ratios.

    (a) our N local QPs summed, (b) the batched team filter
    (``TeamSafetyFilter``; (b+) with the neighbour search), (e) our centralized
    OSQP QP (11), (c) the Robotarium's legacy barrier certificate and (d) its
    V2 (``baselines.robotarium_barrier``, CVXOPT), with (c)/(b) and (d)/(b).
    """
    from baselines.robotarium_barrier import (
        RobotariumBarrier, RobotariumParams, RobotariumSIBarrier)
    from wasser_agent.team_safety import TeamSafetyFilter
    try:
        from wasser_agent.neighbors import pairs_within
    except ImportError:     # the grid search is not there: (b+) is left out
        pairs_within = None

    repeat = 300 if quick else 3000
    config = AgentConfig(n_robots=11, max_neighbors=10)
    params = config.safety_params()
    filt = LocalSafetyFilter(10, 0, params)
    ang = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang)]) * 0.25
    covs = np.tile(1e-4 * np.eye(2), (10, 1, 1))
    C0 = 1e-4 * np.eye(2)
    u_act = np.array([0.2, 0.05])
    res = filt.solve(np.zeros(2), C0, u_act, ring, covs)
    us = median_us(lambda: filt.solve(np.zeros(2), C0, u_act, ring, covs), repeat)
    table.row(f'local QP, 10 neighbours, active ({res.status})', us, 'us/robot',
              f'{us / base_us:.0f}')
    us = median_us(lambda: filt.solve(np.zeros(2), C0, np.array([0.01, 0.0]), ring * 4, covs),
                   repeat)
    table.row('local QP, 10 neighbours, nominal safe (skipped)', us, 'us/robot',
              f'{us / base_us:.0f}')

    rparams = RobotariumParams()
    history = {'c': [], 'd': []}            # (n, s per call) of each CVXOPT baseline
    summary = {}
    for n in sizes:
        n_configs, rounds, n_calls = _safety_plan(n, quick)
        rng = np.random.default_rng(n)
        teams = [random_team(n, rng) for _ in range(n_configs)]
        cfg = AgentConfig(n_robots=n, max_neighbors=min(n - 1, 24), arena=teams[0][3])
        sp = cfg.safety_params()
        local = [LocalSafetyFilter(cfg.max_neighbors, 0, sp) for _ in range(n)]
        team = TeamSafetyFilter(cfg.max_neighbors, 0, sp)
        central = CentralizedSafetyFilter(n, sp) if n <= CENTRAL_MAX_N else None
        edges = []
        for X, _, _, _ in teams:
            if pairs_within is not None:
                owner, nbr, _ = pairs_within(X, sp.sensing_range)
            else:
                d = np.linalg.norm(X[:, None] - X[None], axis=-1)
                owner, nbr = np.nonzero((d <= sp.sensing_range) & ~np.eye(n, dtype=bool))
            edges.append((owner, nbr))
        Xw, Cw, Uw, _ = teams[0]       # warm-up: the first call sets up the filter's buffers
        team.solve(Xw, Cw, Uw, edges[0][0], Xw[edges[0][1]], Cw[edges[0][1]], None, None)
        t = {key: [] for key in ('a', 'b', 'b_search', 'e', 'c', 'c_loop', 'd')}
        each = []
        solved = fallbacks = active_a = 0
        worst_ab, statuses_e = 0.0, []
        for r in range(rounds):
            for (X, C, U, _), (owner, nbr) in zip(teams, edges):
                first = np.searchsorted(owner, np.arange(n + 1))
                out = []
                for i in range(n):
                    js = nbr[first[i]:first[i + 1]]
                    t0 = time.perf_counter()
                    out.append(local[i].solve(X[i], C[i], U[i], X[js], C[js]))
                    each.append(time.perf_counter() - t0)
                t['a'].append(sum(each[-n:]))
                q_j, C_j = X[nbr], C[nbr]
                t0 = time.perf_counter()
                rb = team.solve(X, C, U, owner, q_j, C_j, None, None)
                t['b'].append(time.perf_counter() - t0)
                if pairs_within is not None:
                    t0 = time.perf_counter()
                    o2, n2, _ = pairs_within(X, sp.sensing_range)
                    team.solve(X, C, U, o2, X[n2], C[n2], None, None)
                    t['b_search'].append(time.perf_counter() - t0)
                if central is not None:
                    adj = np.zeros((n, n), bool)
                    adj[owner, nbr] = True
                    t0 = time.perf_counter()
                    statuses_e.append(central.solve(X, C, U, adj).status)
                    t['e'].append(time.perf_counter() - t0)
                if r == 0:
                    solved += sum(o.status != 'skipped' for o in out)
                    fallbacks += sum(o.fallback for o in out)
                    active_a += sum(o.n_collision for o in out)
                    u_a = np.array([o.u for o in out])
                    worst_ab = max(worst_ab, float(np.abs(u_a - _team_u(rb)).max()))
        base = {}
        for key, cls in (('c', RobotariumBarrier), ('d', RobotariumSIBarrier)):
            base[key] = {'skip': None, 'status': [], 'active': 0, 'calls': 0}
            if history[key]:
                pred, k = _predicted_s(history[key], n)
                if pred > BASELINE_MAX_S:
                    base[key]['skip'] = (pred * 1e3, k, history[key][-1][0])
                    continue
            robo = cls(n, rparams)
            robo_loop = RobotariumBarrier(n, rparams, python_loop=True) if (
                key == 'c' and n <= 100) else None
            calls = [(teams[c % n_configs][0], teams[c % n_configs][2]) for c in range(n_calls)]
            for X, U in calls:
                t0 = time.perf_counter()
                res = robo.solve(X, U)
                t[key].append(time.perf_counter() - t0)
                if robo_loop is not None:
                    t0 = time.perf_counter()
                    robo_loop.solve(X, U)
                    t['c_loop'].append(time.perf_counter() - t0)
                if base[key]['calls'] < n_configs:      # one count per configuration
                    n_pairs = n * (n - 1) // 2
                    slack = res.h[:n_pairs] - res.G[:n_pairs] @ res.U.reshape(-1)
                    base[key]['active'] += int(
                        (slack <= 1e-3 * (1.0 + np.abs(res.h[:n_pairs]))).sum())
                base[key]['calls'] += 1
                base[key]['status'].append(res.status)
            history[key].append((n, statistics.median(t[key])))
        ms = {key: (statistics.median(v) * 1e3 if v else math.nan) for key, v in t.items()}
        ms['a_p50'] = float(np.percentile(each, 50)) * 1e3
        ms['a_p99'] = float(np.percentile(each, 99)) * 1e3
        ms['max_du_ab'] = worst_ab
        summary[n] = ms
        a, b, c, d = ms['a'], ms['b'], ms['c'], ms['d']

        def x_base(value):
            return f'{value * 1e3 / base_us:.0f}'

        def ratio(num, den):
            value = num / den
            if not math.isfinite(value):
                return 'n/a'
            return f'{value:.0f}x' if value >= 100 else f'{value:.1f}x'
        table.row(f'N = {n:4d}: (a) {n} local QPs, sum ({solved / (n * n_configs):.0%} '
                  f'solved, {fallbacks} fallb.)', a, 'ms/step', x_base(a))
        table.row(f'N = {n:4d}: (a) one robot\'s local QP, median / p99', ms['a_p50'],
                  'ms', f'p99 {ms["a_p99"]:.2f} ms')
        table.row(f'N = {n:4d}: (b) batched team filter (TeamSafetyFilter)', b, 'ms/step',
                  x_base(b))
        if pairs_within is not None:
            table.row(f'N = {n:4d}: (b+) same, with the grid neighbour search', ms['b_search'],
                      'ms/step', x_base(ms['b_search']))
        table.row(f'N = {n:4d}: (b) vs (a): largest |u difference| (m/s)', f'{worst_ab:.1e}',
                  '', f'{n * n_configs} robots')
        if central is not None:
            table.row(f'N = {n:4d}: (e) our centralized OSQP QP (11) [{_mode(statuses_e)}]',
                      ms['e'], 'ms/step', x_base(ms['e']))
        else:
            table.row(f'N = {n:4d}: (e) our centralized OSQP QP (11): not run', math.nan, '',
                      f'N > {CENTRAL_MAX_N}: s/call')
        for key, name in (('c', 'legacy'), ('d', 'V2')):
            info = base[key]
            if info['skip']:
                pred_ms, k, n_prev = info['skip']
                table.row(f'N = {n:4d}: ({key}) Robotarium {name}, CVXOPT: not run', pred_ms,
                          'ms pred.', f'N^{k:.1f} from N = {n_prev}')
                continue
            table.row(f'N = {n:4d}: ({key}) Robotarium {name}, CVXOPT '
                      f'[{info["status"].count("optimal")}/{info["calls"]} optimal]', ms[key],
                      'ms/step', x_base(ms[key]))
            if key == 'c' and t['c_loop']:
                table.row(f'N = {n:4d}: (c) same, upstream Python-loop build', ms['c_loop'],
                          'ms/step', x_base(ms['c_loop']))

        def active(key):
            calls = min(n_configs, base[key]['calls'])
            return f'{base[key]["active"] / calls:.0f}' if calls else 'n/a'
        table.row(f'N = {n:4d}: active pair rows/config, ours / legacy; V2 ->',
                  f'{active_a / n_configs / 2:.0f} / {active("c")}', 'pairs',
                  f'{active("d")} pairs')
        if not (base['c']['calls'] or base['d']['calls']):
            continue
        table.row(f'N = {n:4d}: speed-up (c)/(b) legacy; (d)/(b) V2 ->', ratio(c, b), '',
                  ratio(d, b))
        if pairs_within is not None:
            table.row(f'N = {n:4d}: speed-up (c)/(b+); (d)/(b+) ->', ratio(c, ms['b_search']),
                      '', ratio(d, ms['b_search']))
        table.row(f'N = {n:4d}: speed-up (c)/(a) sum; (d)/(a) sum ->', ratio(c, a), '',
                  ratio(d, a))
        table.row(f'N = {n:4d}: speed-up (c)/(a) one robot, median; (d) ->',
                  ratio(c, ms['a_p50']), '', ratio(d, ms['a_p50']))
    return summary


def _sizes(text: str):
    """``--safety-sizes``: comma-separated team sizes >= 2."""
    sizes = tuple(int(v) for v in text.split(','))
    if not sizes or min(sizes) < 2:
        raise argparse.ArgumentTypeError(f'team sizes must be >= 2, got {text!r}')
    return sizes


def _mode(values) -> str:
    return max(set(values), key=values.count) if values else ''


# -- 2. reference runner ----------------------------------------------------------------


#: Team sizes of the reference runner's scaling rows.
REFERENCE_SIZES = (10, 20, 50, 100, 200, 500, 1000)


def bench_reference(table: Table, quick: bool, base_us: float, sizes, figure=None):
    """ms/step of the reference runner against N, the log-log slope, and a plot."""
    steps = 20 if quick else 100
    out = {}
    for n in sizes:
        s = scenario_for(n, steps)
        ms = run_reference(s).wall_s / steps * 1e3
        out[n] = ms
        table.row(f'reference runner, N = {n}', ms, 'ms/step', f'{ms * 1e3 / base_us:.0f}')
    big = sorted(n for n in out if n >= 10)
    if len(big) >= 2:
        slope = float(np.polyfit(np.log(big), np.log([out[n] for n in big]), 1)[0])
        table.row(f'log-log slope of ms/step against N, N = {big[0]} to {big[-1]}', slope, '')
        if figure:
            _plot_scaling(out, slope, figure)
    return out


def _plot_scaling(ms: dict, slope: float, path: str):
    """Log-log plot of the reference runner's ms/step against N, with the goals."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    sizes = sorted(ms)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.loglog(sizes, [ms[n] for n in sizes], 'o-', label=f'reference runner (slope {slope:.2f})')
    goals = {10: 1.0, 100: 5.0, 1000: 50.0}
    ax.loglog(list(goals), list(goals.values()), 'k_', markersize=14, mew=2,
              label='issue 12 goals')
    ax.set_xlabel('robots N')
    ax.set_ylabel('ms per step')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f'bench: wrote {path}', file=sys.stderr)


def profile_reference(n: int = 50, steps: int = 20, top: int = 25):
    """Print cProfile's top functions (by own time) of ``run_reference`` at N = ``n``."""
    s = scenario_for(n, steps)
    prof = cProfile.Profile()
    prof.enable()
    run_reference(s)
    prof.disable()
    print(f'\n## cProfile: run_reference N = {n}, {steps} steps, top {top} by own time')
    stats = pstats.Stats(prof, stream=sys.stdout)
    stats.sort_stats('tottime').print_stats(top)
    stats.sort_stats('cumulative').print_stats(top)


# -- 3. ROS lockstep --------------------------------------------------------------------

_DONE_RATE_RE = re.compile(rb'done: (\d+) steps in ([0-9.]+) s \(([0-9.]+) steps/s\)')
_CLK_TCK = os.sysconf('SC_CLK_TCK')


def _children():
    """(pid, role) of this process's children that are Wasser nodes."""
    me = os.getpid()
    out = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as handle:
                rest = handle.read().rsplit(')', 1)[1].split()
            if int(rest[1]) != me:
                continue
            with open(f'/proc/{entry}/cmdline', 'rb') as handle:
                cmd = handle.read()
        except (OSError, IndexError, ValueError):
            continue
        if b'wasser_agent.agent_node' in cmd or b'wasser_agent.team_node' in cmd:
            out.append((int(entry), 'agent'))
        elif b'wasser_agent.belief_relay_node' in cmd:
            out.append((int(entry), 'relay'))
        elif b'wasser_sim.sim_node' in cmd:
            out.append((int(entry), 'sim'))
    return out


def _proc_sample(pid: int):
    """(cpu s, RSS MiB, PSS MiB) of ``pid`` from /proc, or None when it is gone.

    RSS (``status: VmRSS``) counts every shared page (libraries, the Python
    runtime) in full in every process; PSS (``smaps_rollup: Pss``) splits
    shared pages between the processes that map them, so PSS sums to the
    team's real footprint.
    """
    try:
        with open(f'/proc/{pid}/stat') as handle:
            rest = handle.read().rsplit(')', 1)[1].split()
        ticks = int(rest[11]) + int(rest[12])      # utime + stime
        rss = pss = math.nan
        with open(f'/proc/{pid}/status') as handle:
            for line in handle:
                if line.startswith('VmRSS:'):
                    rss = int(line.split()[1]) / 1024.0
        try:
            with open(f'/proc/{pid}/smaps_rollup') as handle:
                for line in handle:
                    if line.startswith('Pss:'):
                        pss = int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return ticks / _CLK_TCK, rss, pss
    except (OSError, IndexError, ValueError):
        return None


class ProcSampler(threading.Thread):
    """Sample CPU time and RSS of the run's node processes over its stepping window.

    The window opens at the first sample after the simulator logs
    ``team connected`` (step 0) and closes at the last sample before it logs
    ``done:``, so process start-up and DDS discovery are excluded.
    """

    def __init__(self, sim_log: str, period: float = 0.2):
        super().__init__(daemon=True)
        self.sim_log, self.period = sim_log, period
        self.first = {}     # pid -> (t, cpu s, rss, pss)
        self.last = {}
        self.roles = {}
        self.stop_event = threading.Event()

    def _log(self) -> bytes:
        try:
            with open(self.sim_log, 'rb') as handle:
                return handle.read()
        except OSError:
            return b''

    def run(self):
        while not self.stop_event.is_set():
            text = self._log()
            if b'done:' in text:
                return
            if b'team connected' in text:
                now = time.monotonic()
                for pid, role in _children():
                    sample = _proc_sample(pid)
                    if sample is None:
                        continue
                    self.roles[pid] = role
                    self.first.setdefault(pid, (now, *sample))
                    self.last[pid] = (now, *sample)
            self.stop_event.wait(self.period)

    def stats(self, role: str):
        """Median CPU % of one core, median RSS and PSS MiB, total CPU s/s of ``role``."""
        cpu, rss, pss = [], [], []
        for pid, r in self.roles.items():
            if r != role or pid not in self.first:
                continue
            (t0, c0, *_), (t1, c1, m1, p1) = self.first[pid], self.last[pid]
            if t1 - t0 > 0.5:
                cpu.append((c1 - c0) / (t1 - t0))
                rss.append(m1)
                pss.append(p1)
        if not cpu:
            return math.nan, math.nan, math.nan, math.nan
        return (100 * statistics.median(cpu), statistics.median(rss), statistics.median(pss),
                sum(cpu))


def _with_start_timeout(params_file, start_timeout: float):
    """Wrap team._params_file so that the simulator waits ``start_timeout`` for the team.

    run_team does not expose the simulator's ``start_timeout`` (60 s), which a
    50-robot team on two shared cores can need more than for DDS discovery.
    """
    def wrapped(out_dir, node, **params):
        if node == 'simulator':
            params.setdefault('start_timeout', float(start_timeout))
        return params_file(out_dir, node, **params)
    return wrapped


#: Fast DDS with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST was seen to discover only 32
#: participants on one host (an observer saw robots 0..31 of 50, for good), so larger
#: teams use SUBNET discovery here; the reserved domain id still isolates the run.
LOCALHOST_MAX_PARTICIPANTS = 32


def _subnet_env(ros_env):
    """Wrap launch.ros_env to use SUBNET instead of LOCALHOST automatic discovery."""
    def wrapped(domain_id, localhost_only=True, base=None):
        env = ros_env(domain_id, False, base)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
        return env
    return wrapped


def bench_ros(table: Table, quick: bool, full: bool, ref_ms: dict):
    from wasser_sim import team

    plan = {5: 300, 10: 200, 20: 100} if quick else {5: 600, 10: 600, 20: 300}
    if full:
        plan[50] = 60 if quick else 150
    out = {}
    for n, steps in plan.items():
        s = scenario_for(n, steps)
        tmp = tempfile.mkdtemp(prefix='wasser-bench-')
        sampler = ProcSampler(os.path.join(tmp, 'logs', 'simulator.log'))
        sampler.start()
        start_timeout = 60.0 + 4.0 * n
        original, original_env = team._params_file, team.ros_env
        team._params_file = _with_start_timeout(original, start_timeout)
        subnet = n + 2 > LOCALHOST_MAX_PARTICIPANTS      # agents + simulator + margin
        if subnet:
            team.ros_env = _subnet_env(original_env)
        try:
            # One agent per process, so the /proc figures are per agent.
            res = team.run_team(s, tmp, record=False, progress=False, agents_per_process=1,
                                timeout_s=start_timeout + 2.0 * steps + 60.0)
            sampler.stop_event.set()
            sampler.join()
            with open(os.path.join(tmp, 'logs', 'simulator.log'), 'rb') as handle:
                done = _DONE_RATE_RE.findall(handle.read())
            rate = float(done[-1][2]) if done else res.steps_per_s
        except Exception as exc:  # a failed run is reported, the benchmark goes on
            sampler.stop_event.set()
            table.row(f'ROS lockstep N = {n}: failed ({type(exc).__name__})', math.nan, '')
            print(exc, file=sys.stderr)
            continue
        finally:
            team._params_file, team.ros_env = original, original_env
            shutil.rmtree(tmp, ignore_errors=True)
        cpu, rss, pss, total = sampler.stats('agent')
        sim_cpu, sim_rss, sim_pss, _ = sampler.stats('sim')
        ms = 1e3 / rate
        ratio = ms / ref_ms[n] if n in ref_ms else math.nan
        out[n] = (rate, cpu, rss)
        table.row(f'ROS lockstep N = {n}: steps/s ({steps} steps; start+stop '
                  f'{res.wall_s - steps / rate:.0f} s{"; SUBNET" if subnet else ""})', rate,
                  'steps/s',
                  f'{ratio:.0f}x ref. ms/step')
        table.row(f'ROS lockstep N = {n}: real-time factor (dt = {DT} s)', rate * DT, 'x', '')
        table.row(f'ROS lockstep N = {n}: CPU per agent (team {total:.2f} cores)', cpu,
                  '% of core', '')
        table.row(f'ROS lockstep N = {n}: CPU time per agent per step',
                  total / n / rate * 1e3 if rate > 0 else math.nan, 'ms',
                  f'{total / n / rate * 1e3 / ref_ms[n] * n:.1f}x ref. per robot'
                  if n in ref_ms and rate > 0 else '')
        table.row(f'ROS lockstep N = {n}: RSS per agent (simulator {sim_rss:.0f} MiB, '
                  f'{sim_cpu:.0f}% core)', rss, 'MiB', f'PSS {pss:.0f} MiB')
    return out


# -- 3a. packing: agents sharing processes, beliefs in process ---------------------------


def _lockstep_run(n: int, steps: int, agents_per_process: int, relay: bool = False,
                  agent_params=None):
    """One lockstep run without a bag, with the monitor (as ``wasser run --no-record``):
    (steps/s as the simulator logs it, agents' CPU per robot per step [ms], the
    relay's CPU [% of a core])."""
    from wasser_sim import team
    tmp = tempfile.mkdtemp(prefix='wasser-bench-')
    sampler = ProcSampler(os.path.join(tmp, 'logs', 'simulator.log'))
    sampler.start()
    try:
        team.run_team(scenario_for(n, steps), tmp, record=False, progress=False,
                      agents_per_process=agents_per_process, agent_params=agent_params,
                      belief_relay=relay, monitor=True, timeout_s=300.0 + 2.0 * steps)
        sampler.stop_event.set()
        sampler.join()
        with open(os.path.join(tmp, 'logs', 'simulator.log'), 'rb') as handle:
            done = _DONE_RATE_RE.findall(handle.read())
        rate = float(done[-1][2]) if done else math.nan
        total = sampler.stats('agent')[3]
        return rate, total / n / rate * 1e3, sampler.stats('relay')[0]
    finally:
        sampler.stop_event.set()
        shutil.rmtree(tmp, ignore_errors=True)


def bench_packing(table: Table, quick: bool, full: bool):
    """Lockstep real-time factor and agents' CPU per robot per step by packing and how
    beliefs travel: one agent per process (each takes N - 1 belief topics), one agent
    per process with the belief relay (one message a step), all agents in one process
    as rows of one kernel (team_node's default: fixes fused and steps decided in one
    call, beliefs read in process), with a kernel each (``batch:=false``), or with
    their beliefs through DDS (``batch:=false local_beliefs:=false``).  Every run has
    the monitor, as ``wasser run --no-record``.  The variants alternate, twice (once
    with --quick); medians."""
    plan = {10: 200 if quick else 400}
    if full:
        plan[50] = 60 if quick else 150
    repeats = 1 if quick else 2
    for n, steps in plan.items():
        variants = {'all in one process, one kernel': (n, False, None),
                    'all in one process, a kernel per agent': (n, False, {'batch': False}),
                    'all in one process, a kernel per agent, beliefs through DDS': (
                        n, False, {'batch': False, 'local_beliefs': False}),
                    'one agent per process, beliefs from the relay': (1, True, None)}
        if n <= 10:
            variants = {**variants, 'one agent per process': (1, False, None)}
        got = {name: [] for name in variants}
        for k in range(repeats):
            for name, (per, relay, params) in (list(variants.items()) if k % 2 == 0
                                               else list(variants.items())[::-1]):
                try:
                    got[name].append(_lockstep_run(n, steps, per, relay, params))
                except Exception as exc:  # a failed run is reported, the benchmark goes on
                    print(f'packing N = {n}, {name}: {exc}', file=sys.stderr)
                print(f'packing N = {n}, {name}: {got[name][-1:]}', file=sys.stderr)
        first = got[next(iter(variants))]
        base = float(np.median([r[0] for r in first])) if first else math.nan
        for name, runs in got.items():
            rate, cpu, relay_cpu = (np.median(np.array(runs), axis=0) if runs
                                    else (math.nan,) * 3)
            table.row(f'ROS lockstep N = {n}, {name} ({steps} steps, median of {len(runs)})',
                      rate * DT, 'x real time', f'{rate / base:.2f}')
            table.row(f'ROS lockstep N = {n}, {name}: agents\' CPU per robot per step'
                      + (f' (relay {relay_cpu:.0f} % of a core)' if np.isfinite(relay_cpu)
                         else ''), cpu, 'ms', '')


def bench_teammates(table: Table, quick: bool):
    """One agent per process with the belief relay (issue 13's per-agent figure) at
    N = 5, 10, 20 (5, 10 with --quick): agents' CPU per robot per step, and what each
    extra teammate adds to it between two sizes."""
    sizes, steps = ((5, 10), 150) if quick else ((5, 10, 20), 300)
    cpu = {}
    for n in sizes:
        try:
            rate, cpu[n], _ = _lockstep_run(n, steps, 1, relay=True)
        except Exception as exc:  # a failed run is reported, the benchmark goes on
            print(f'teammates N = {n}: {exc}', file=sys.stderr)
            cpu[n], rate = math.nan, math.nan
        table.row(f'ROS lockstep N = {n}, one agent per process, the relay ({steps} steps): '
                  "agents' CPU per robot per step", cpu[n], 'ms', f'{rate * DT:.2f}x real time')
    for a, b in zip(sizes, sizes[1:]):
        table.row(f'... per extra teammate, N = {a} -> {b}', (cpu[b] - cpu[a]) / (b - a), 'ms',
                  '')


# -- 3b. ROS lockstep with the Foxglove server watched --------------------------------------

_FOXGLOVE_PORT_RE = re.compile(rb'on ws://127\.0\.0\.1:(\d+) ')


def _foxglove_watcher(log_path: str, stop: threading.Event, counts: dict):
    """A Foxglove WebSocket client that subscribes to every channel and drains them."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    port = None
    while port is None and not stop.is_set():
        try:
            with open(log_path, 'rb') as handle:
                found = _FOXGLOVE_PORT_RE.search(handle.read())
            port = int(found.group(1)) if found else None
        except OSError:
            pass
        stop.wait(0.05)
    if port is None:
        return
    with connect(f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'],
                 max_size=None) as ws:
        subscribed = False
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg['op'] == 'advertise' and not subscribed:
                    ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                        {'id': c['id'], 'channelId': c['id']} for c in msg['channels']]}))
                    subscribed = True
            elif frame[0] == 1:
                counts['messages'] = counts.get('messages', 0) + 1


class _ListenerCpu(threading.Thread):
    """CPU of one of the run's processes (% of one core; ``module``, by default the
    monitor, which serves Foxglove) over the stepping window, as ProcSampler measures
    the agents': from ``team connected`` to ``done:``."""

    def __init__(self, sim_log: str, period: float = 0.2,
                 module: bytes = b'wasser_eval.monitor_node'):
        super().__init__(daemon=True)
        self.sim_log, self.period, self.module = sim_log, period, module
        self.first = self.last = None
        self.stop_event = threading.Event()

    def _pid(self):
        me = str(os.getpid())
        for entry in filter(str.isdigit, os.listdir('/proc')):
            try:
                with open(f'/proc/{entry}/stat') as handle:
                    if handle.read().rsplit(')', 1)[1].split()[1] != me:
                        continue
                with open(f'/proc/{entry}/cmdline', 'rb') as handle:
                    if self.module in handle.read():
                        return int(entry)
            except (OSError, IndexError):
                continue
        return None

    def run(self):
        pid = None
        while not self.stop_event.is_set():
            try:
                with open(self.sim_log, 'rb') as handle:
                    text = handle.read()
            except OSError:
                text = b''
            if b'done:' in text:
                return
            if b'team connected' in text:
                pid = pid or self._pid()
                sample = _proc_sample(pid) if pid else None
                if sample is not None:
                    self.first = self.first or (time.monotonic(), sample[0])
                    self.last = (time.monotonic(), sample[0])
            self.stop_event.wait(self.period)

    def percent(self) -> float:
        if self.first is None or self.last[0] - self.first[0] < 0.5:
            return math.nan
        return 100 * (self.last[1] - self.first[1]) / (self.last[0] - self.first[0])


def bench_foxglove(table: Table, quick: bool):
    """N = 10 lockstep with and without ``--foxglove`` (a client watching every channel),
    both as ``wasser run --no-record`` runs them: with the monitor, which serves Foxglove.

    Runs alternate in pairs whose order flips each time (without, with, with, without,
    ...), so that a drift of the machine's load falls on both sides; medians compare.
    """
    from wasser_sim import team
    n, steps = 10, (200 if quick else 600)
    pairs = 1 if quick else 4
    rates = {False: [], True: []}
    served, node_cpu, pair_ratios = 0, {False: [], True: []}, []
    for k in range(pairs):
        for with_server in ((False, True) if k % 2 == 0 else (True, False)):
            tmp = tempfile.mkdtemp(prefix='wasser-bench-')
            stop, counts = threading.Event(), {}
            watcher = threading.Thread(target=_foxglove_watcher, daemon=True, args=(
                os.path.join(tmp, 'logs', 'monitor.log'), stop, counts))
            cpu = _ListenerCpu(os.path.join(tmp, 'logs', 'simulator.log'))
            cpu.start()
            if with_server:
                watcher.start()
            try:
                team.run_team(scenario_for(n, steps), tmp, record=False, monitor=True,
                              progress=False, agents_per_process=1,
                              timeout_s=120.0 + 2.0 * steps,
                              foxglove_port=0 if with_server else None)
                with open(os.path.join(tmp, 'logs', 'simulator.log'), 'rb') as handle:
                    done = _DONE_RATE_RE.findall(handle.read())
                rates[with_server].append(float(done[-1][2]))
                if len(rates[True]) == len(rates[False]) == k + 1:
                    pair_ratios.append(rates[True][-1] / rates[False][-1])
                print(f'foxglove pair {k}: {"with" if with_server else "without"} '
                      f'{float(done[-1][2]) * DT:.3f} x', file=sys.stderr)
            except Exception as exc:  # a failed run is reported, the benchmark goes on
                table.row(f'Foxglove N = {n}: run failed ({type(exc).__name__})', math.nan, '')
                print(exc, file=sys.stderr)
            finally:
                stop.set()
                cpu.stop_event.set()
                cpu.join(5.0)
                node_cpu[with_server].append(cpu.percent())
                if with_server:
                    watcher.join(5.0)
                    served += counts.get('messages', 0)
                shutil.rmtree(tmp, ignore_errors=True)
    if not rates[False] or not rates[True]:
        return
    base, fox = float(np.median(rates[False])), float(np.median(rates[True]))
    table.row(f'ROS lockstep N = {n}: real-time factor without a Foxglove server '
              f'({steps} steps, median of {len(rates[False])})', base * DT, 'x', '1.00')
    table.row(f'ROS lockstep N = {n}: real-time factor with --foxglove, one client on '
              f'every channel ({served} messages, median of {len(rates[True])})', fox * DT,
              'x', f'{fox / base:.2f} of without')
    table.row(f'ROS lockstep N = {n}: with / without, pair by pair (median of '
              f'{len(pair_ratios)})', float(np.median(pair_ratios)) if pair_ratios else math.nan,
              'ratio', '')
    for with_server in (False, True):
        table.row(f'ROS lockstep N = {n}: CPU of the monitor while stepping, '
                  f'{"serving" if with_server else "not serving"} Foxglove (median)',
                  float(np.nanmedian(node_cpu[with_server])) if node_cpu[with_server]
                  else math.nan, '% of core', '')


# -- 3c. discovery at scale ------------------------------------------------------------


def bench_discovery(table: Table, quick: bool, full: bool):
    """Start-up and stepping with Fast DDS loopback discovery and with a discovery server.

    Each row is one run: ``team ready`` is from the run_team call to step 0 (the
    command's own interpreter start, ~1 s, is not in it), with the packing used
    (robots per agent process) and the discovery. N = 100 runs only with ``--full``.
    """
    from wasser_sim import team
    steps = 50 if quick else 200
    plan = [(10, 1, 'simple'), (10, 1, 'server'), (40, 1, 'server')]
    if full:
        plan += [(100, 4, 'server'), (100, 1, 'server')]
    for n, per, discovery in plan:
        tmp = tempfile.mkdtemp(prefix='wasser-bench-')
        procs = -(-n // per)
        what = (f'N = {n}, {per} robot{"s" if per > 1 else ""}/process ({procs} agent '
                f'processes), {discovery}')
        try:
            res = team.run_team(scenario_for(n, steps), tmp, record=False, progress=False,
                                agents_per_process=per, discovery=discovery,
                                timeout_s=300.0 + 3.0 * procs + 2.0 * steps * max(1, n / 25))
        except Exception as exc:  # a failed run is reported, the benchmark goes on
            table.row(f'{what}: failed ({type(exc).__name__})', math.nan, '')
            print(exc, file=sys.stderr)
            continue
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        table.row(f'{what}: team ready (call to step 0)', res.ready_s, 's',
                  f'{res.processes} processes')
        table.row(f'{what}: stepping ({res.steps} steps)', res.steps_per_s, 'steps/s',
                  f'{res.wall_s:.0f} s in all')


# -- 4. real-time latency -----------------------------------------------------------------


def _harness_result(start_nodes, harness_args, wait_s: float):
    """Run ``start_nodes(group, tmp)`` and then this script with ``harness_args`` (plus
    ``--result FILE``) in a ProcessGroup on a private domain; the harness's JSON result,
    or None (its log tail printed to stderr) when it failed or ran past ``wait_s``."""
    from wasser_sim.launch import DomainReservation, ProcessGroup, ros_env

    tmp = tempfile.mkdtemp(prefix='wasser-harness-')
    reservation = DomainReservation()
    result = os.path.join(tmp, 'result.json')
    try:
        group = ProcessGroup(env=ros_env(reservation.domain_id),
                             log_dir=os.path.join(tmp, 'logs'), grace_s=3.0)
        with group:
            start_nodes(group, tmp)
            harness = group.start('harness', [sys.executable, __file__, *harness_args,
                                              '--result', result], expected_exit=True)
            deadline = time.monotonic() + wait_s
            while not os.path.exists(result) and time.monotonic() < deadline:
                if group.dead() or harness.popen.poll() not in (None, 0):
                    break
                time.sleep(0.2)
            time.sleep(0.3)
            if not os.path.exists(result):
                print(group.log_tail(harness), file=sys.stderr)
                return None
        with open(result) as handle:
            return json.load(handle)
    finally:
        reservation.release()
        shutil.rmtree(tmp, ignore_errors=True)


def _latency_qos():
    """The QoS of the latency harnesses' topics (the agents' fix and command)."""
    from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
    return QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE,
                      history=QoSHistoryPolicy.KEEP_LAST)


def bench_latency(table: Table, quick: bool, full: bool, agent_step_us: float,
                  floor_ms: float = math.nan):
    from wasser_sim.launch import agent_parameters_yaml
    from wasser_sim.scenario import agent_config
    import dataclasses

    sizes = (1, 4) if quick else (1, 2, 4, 8)
    duration = 4.0 if quick else 12.0
    # One agent per process at every size; at the largest, also the whole team in one
    # team_node process (its agents read each other's beliefs in process).
    plan = [(n, False) for n in sizes] + [(sizes[-1], True)]
    for n, packed in plan:
        label = ', all in one process' if packed else ''

        def start_agents(group, tmp, n=n, packed=packed):
            config = agent_config(load_scenario(n_robots=n))
            params_file = os.path.join(tmp, 'agents.yaml')
            with open(params_file, 'w') as handle:
                handle.write(agent_parameters_yaml(
                    {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}))
            if packed:
                group.python(f'robots_0-{n - 1}', 'wasser_agent.team_node',
                             '--params-file', params_file,
                             '-p', f'robot_ids:={list(range(n))}',
                             '-p', 'lockstep:=false', '-p', 'use_sim_time:=false')
            for i in range(0 if packed else n):
                group.python(f'robot_{i}', 'wasser_agent.agent_node',
                             '-r', f'__ns:=/robot_{i}', '--params-file', params_file,
                             '-p', f'robot_id:={i}', '-p', 'lockstep:=false',
                             '-p', 'use_sim_time:=false')
        data = _harness_result(start_agents, [
            '--latency-harness', str(n), *(['--packed'] if packed else []),
            '--duration', str(duration)], 60.0 + duration)
        if data is None:
            table.row(f'real time N = {n}{label}: harness failed', math.nan, '', '')
            continue
        cmd = np.array(data['cmd_ms'])
        st = np.array(data['status_ms'])
        if cmd.size == 0:
            table.row(f'real time N = {n}{label}: no command arrived', math.nan, '', '')
            continue
        med, p99 = float(np.median(cmd)), float(np.percentile(cmd, 99))
        table.row(f'real time N = {n}{label}: fix -> cmd_vel, median ({cmd.size} fixes)', med,
                  'ms', f'{med * 1e3 / agent_step_us:.1f}x step, {med / floor_ms:.1f}x floor')
        table.row(f'real time N = {n}{label}: fix -> cmd_vel, p99', p99, 'ms',
                  f'{p99 * 1e3 / agent_step_us:.1f}x agent step')
        if st.size:
            table.row(f'real time N = {n}{label}: fix -> safety_status, median', float(
                np.median(st)), 'ms', f'{data["sent"] - data["statuses"]} of {data["sent"]} '
                f'unanswered')


def latency_harness(n: int, duration: float, result: str, packed: bool = False):
    """Publish fixes and detections to ``n`` real-time agents; time their commands.

    Robots sit still on a row 0.3 m apart, each detecting every other one.  At
    30 Hz the harness publishes, for every robot, its detections and then a
    fix stamped with the ROS time, noting ``perf_counter()`` at the fix's
    publish.  A fix yields one ``cmd_vel`` and then one ``safety_status``
    stamped with the fix's stamp (a Twist has no stamp): a status is matched
    to its fix by stamp, and the command that arrived since the robot's
    previous status is that fix's command.  The first second is warm-up and
    is discarded.
    """
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
    from rclpy.node import Node
    from rclpy.task import Future
    from wasser_agent.ros_spin import make_executor, spin_until
    from wasser_msgs.msg import Detections, SafetyStatus

    rclpy.init()
    node = Node('latency_harness')
    qos = _latency_qos()
    pub_fix = [node.create_publisher(PoseWithCovarianceStamped, f'/robot_{i}/fix', qos)
               for i in range(n)]
    pub_det = [node.create_publisher(Detections, f'/robot_{i}/detections', qos)
               for i in range(n)]
    sent = [0] * n
    by_stamp = [{} for _ in range(n)]      # stamp ns -> perf_counter at the fix's publish
    last_cmd = [None] * n                  # arrival of the latest cmd_vel not yet claimed
    cmd_ms, status_ms, unmatched = [], [], [0]
    counts = {'cmds': [0] * n, 'statuses': [0] * n}
    measuring = [False]

    def on_cmd(i):
        def cb(_msg):
            last_cmd[i] = time.perf_counter()
            counts['cmds'][i] += 1
        return cb

    def on_status(i):
        def cb(msg):
            t = time.perf_counter()
            counts['statuses'][i] += 1
            key = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            t_pub = by_stamp[i].pop(key, None)
            t_cmd, last_cmd[i] = last_cmd[i], None
            if t_pub is None or t_cmd is None or t_cmd < t_pub:
                unmatched[0] += 1
            elif measuring[0]:
                status_ms.append((t - t_pub) * 1e3)
                cmd_ms.append((t_cmd - t_pub) * 1e3)
        return cb

    for i in range(n):
        node.create_subscription(Twist, f'/robot_{i}/cmd_vel', on_cmd(i), qos)
        node.create_subscription(SafetyStatus, f'/robot_{i}/safety_status', on_status(i), qos)
    xs = 0.3 * (np.arange(n) - (n - 1) / 2)
    step = [0]
    phase = {'t0': None}
    done = Future()

    def connected() -> bool:
        for i in range(n):
            if pub_fix[i].get_subscription_count() < 1 or \
                    pub_det[i].get_subscription_count() < 1 or \
                    node.count_publishers(f'/robot_{i}/cmd_vel') < 1 or \
                    node.count_subscribers(f'/robot_{i}/belief') < (0 if packed else n - 1):
                return False
        return True

    def tick():
        now = time.perf_counter()
        if phase['t0'] is None:
            if not connected():
                return
            phase['t0'] = now
        elapsed = now - phase['t0']
        if elapsed > 1.0 and not measuring[0]:
            measuring[0] = True
        if elapsed > 1.0 + duration:
            done.set_result(True)
            return
        stamp = node.get_clock().now().to_msg()
        for i in range(n):
            det = Detections()
            det.header.stamp = stamp
            det.header.frame_id = 'map'
            det.robot_id, det.step = i, step[0]
            det.sensing_range = 1.2
            det.ids = [j for j in range(n) if j != i]
            pub_det[i].publish(det)
            fix = PoseWithCovarianceStamped()
            fix.header.stamp = stamp
            fix.header.frame_id = 'map'
            fix.pose.pose.position.x, fix.pose.pose.position.y = float(xs[i]), 0.0
            fix.pose.pose.orientation.w = 1.0
            cov = np.zeros((6, 6))
            cov[0, 0] = cov[1, 1] = 1e-4
            cov[5, 5] = 1e-4
            fix.pose.covariance = cov.reshape(-1).tolist()
            by_stamp[i][stamp.sec * 1_000_000_000 + stamp.nanosec] = time.perf_counter()
            pub_fix[i].publish(fix)
            sent[i] += 1
        step[0] += 1

    node.create_timer(DT, tick)
    executor = make_executor(node)
    spin_until(executor, done)
    # Let the last commands arrive.
    settle = Future()
    node.create_timer(0.3, lambda: settle.set_result(True))
    spin_until(executor, settle)
    tmp = result + '.tmp'
    with open(tmp, 'w') as handle:
        json.dump({'cmd_ms': cmd_ms, 'status_ms': status_ms, 'unmatched': unmatched[0],
                   'sent': sum(sent), 'lost': sum(len(b) for b in by_stamp), **{
                       k: sum(v) for k, v in counts.items()}}, handle)
    os.replace(tmp, result)
    node.destroy_node()
    rclpy.try_shutdown()


def echo_node():
    """The transport floor of the latency rows: a bare rclpy process (EventsExecutor, the
    agents' QoS) that answers each fix on /robot_0/fix with a Twist on /robot_0/cmd_vel,
    computing nothing."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
    from wasser_agent.ros_spin import make_executor, spin_until

    rclpy.init()
    node = rclpy.create_node('echo', namespace='/robot_0')
    qos = _latency_qos()
    pub = node.create_publisher(Twist, 'cmd_vel', qos)
    out = Twist()

    def on_fix(msg):
        out.linear.x = float(msg.header.stamp.nanosec)
        pub.publish(out)
    node.create_subscription(PoseWithCovarianceStamped, 'fix', on_fix, qos)
    try:
        spin_until(make_executor(node))
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def echo_harness(duration: float, result: str):
    """Publish fixes to :func:`echo_node` at 30 Hz; write the fix -> Twist times [ms]."""
    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
    from rclpy.task import Future
    from wasser_agent.ros_spin import make_executor, spin_until

    rclpy.init()
    node = rclpy.create_node('echo_harness')
    qos = _latency_qos()
    pub = node.create_publisher(PoseWithCovarianceStamped, '/robot_0/fix', qos)
    sent, ms = {}, []
    phase = {'t0': None, 'k': 0}
    done = Future()

    def on_cmd(msg):
        t = time.perf_counter()
        t_pub = sent.pop(int(msg.linear.x), None)
        if t_pub is not None and phase['t0'] is not None and t - phase['t0'] > 1.0:
            ms.append((t - t_pub) * 1e3)
    node.create_subscription(Twist, '/robot_0/cmd_vel', on_cmd, qos)
    fix = PoseWithCovarianceStamped()
    fix.header.frame_id = 'map'
    fix.pose.pose.orientation.w = 1.0

    def tick():
        now = time.perf_counter()
        if phase['t0'] is None:
            if pub.get_subscription_count() < 1 or node.count_publishers('/robot_0/cmd_vel') < 1:
                return
            phase['t0'] = now
        if now - phase['t0'] > 1.0 + duration:
            done.set_result(True)
            return
        phase['k'] += 1
        fix.header.stamp = Time(sec=0, nanosec=phase['k'])
        sent[phase['k']] = time.perf_counter()
        pub.publish(fix)
    node.create_timer(DT, tick)
    spin_until(make_executor(node), done)
    with open(result + '.tmp', 'w') as handle:
        json.dump({'ms': ms}, handle)
    os.replace(result + '.tmp', result)
    node.destroy_node()
    rclpy.try_shutdown()


def bench_echo(table: Table, quick: bool) -> float:
    """The transport floor row: median fix -> Twist through a bare rclpy process [ms]."""
    data = _harness_result(
        lambda group, _tmp: group.start('echo', [sys.executable, __file__, '--echo-node']),
        ['--echo-harness', '--duration', str(4.0 if quick else 12.0)], 90.0)
    ms = data['ms'] if data else []
    if not ms:
        table.row('transport floor: fix -> Twist through a bare rclpy echo: failed',
                  math.nan, '', '')
        return math.nan
    med = float(np.median(ms))
    table.row(f'transport floor: fix -> Twist through a bare rclpy echo, median ({len(ms)})',
              med, 'ms', '1.0x floor')
    return med


# -- main ---------------------------------------------------------------------------------


def machine() -> str:
    model = 'unknown CPU'
    try:
        with open('/proc/cpuinfo') as handle:
            for line in handle:
                if line.startswith('model name'):
                    model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        from importlib.metadata import version
        rclpy_v = version('ros-jazzy-rclpy')
    except Exception:
        rclpy_v = '?'
    load = os.getloadavg()[0]
    return (f'{os.cpu_count()} CPUs ({model}), Python {sys.version.split()[0]}, '
            f'rclpy {rclpy_v}, load average {load:.1f} at start')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='fewer repeats (< 3 min)')
    parser.add_argument('--full', action='store_true', help='also the ROS system at N = 50')
    parser.add_argument('--profile', action='store_true',
                        help='also print cProfile of run_reference at N = 50, 20 steps')
    parser.add_argument('--only',
                        default='safety,reference,ros,packing,teammates,foxglove,latency',
                        help='comma-separated sections to run (also: discovery, not run '
                             'by default; N = 100 with --full; packing at N = 50 with --full)')
    parser.add_argument('--safety-sizes', type=_sizes, default=SAFETY_SIZES,
                        help='comma-separated team sizes of the safety section '
                             f'(default {",".join(map(str, SAFETY_SIZES))})')
    parser.add_argument('--figure', metavar='PNG',
                        help='write the log-log plot of the reference runner against N here '
                             '(docs/figures/reference_scaling.png)')
    parser.add_argument('--latency-harness', type=int, help=argparse.SUPPRESS)
    parser.add_argument('--packed', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--echo-node', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--echo-harness', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--duration', type=float, default=5.0, help=argparse.SUPPRESS)
    parser.add_argument('--result', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.latency_harness:
        latency_harness(args.latency_harness, args.duration, args.result, args.packed)
        return
    if args.echo_node:
        echo_node()
        return
    if args.echo_harness:
        echo_harness(args.duration, args.result)
        return
    only = set(args.only.split(','))
    t_start = time.monotonic()
    print(f'machine: {machine()}', file=sys.stderr)
    a, b = np.eye(2), np.ones((2, 2))
    base_us = median_us(lambda: a @ b, 300 if args.quick else 3000)
    table = Table()
    table.section('Baseline', 'x baseline')
    table.row('baseline: 2x2 numpy matmul', base_us, 'us', '1')
    if 'safety' in only:
        table.section('Safety filter (same random dense teams for a, b, c, d, e)',
                      'x baseline / note')
        try:
            bench_safety(table, args.quick, base_us, args.safety_sizes)
        except ModuleNotFoundError as exc:     # cvxopt: the Robotarium baselines' solver
            table.row(f'skipped: {exc} (.venv/bin/pip install -r requirements.txt)', math.nan,
                      '')
    ref_ms = {}
    if 'reference' in only or 'ros' in only:
        table.section('Reference runner, whole loop in one process', 'x baseline')
        sizes = sorted(set(REFERENCE_SIZES) | ({5} if 'ros' in only else set()))
        ref_ms = bench_reference(table, args.quick, base_us, sizes, args.figure)
    if 'ros' in only:
        table.section('ROS system, lockstep (no recording)', 'ratio')
        bench_ros(table, args.quick, args.full, ref_ms)
    if 'packing' in only:
        table.section('ROS system, lockstep, by packing (no recording)', 'ratio to the first')
        bench_packing(table, args.quick, args.full)
    if 'teammates' in only:
        table.section('ROS system, lockstep, one agent per process with the relay, by team '
                      'size (no recording)', 'note')
        bench_teammates(table, args.quick)
    if 'foxglove' in only:
        table.section('ROS system, lockstep, with the Foxglove server (wasser run --foxglove)',
                      'ratio')
        bench_foxglove(table, args.quick)
    if 'discovery' in only:
        table.section('Discovery: start-up and stepping, loopback vs. a discovery server '
                      '(no recording)', 'note')
        bench_discovery(table, args.quick, args.full)
    if 'latency' in only:
        from wasser_agent.agent_core import AgentCore, NeighborBelief
        from wasser_sim.scenario import agent_config

        core = AgentCore(0, agent_config(load_scenario(n_robots=4)))
        R = 1e-4 * np.eye(2)
        core.on_fix([0.0, 0.0], R, 0.0, 1e-4)
        nbrs = [NeighborBelief(j, np.array([0.3 * j, 0.0]), R, np.array([0.3 * j, 0.0]), R)
                for j in (1, 2, 3)]

        def agent_step():
            core.on_fix([0.0, 0.0], R, 0.0, 1e-4)
            core.decide(nbrs)
        step_us = median_us(agent_step, 300)
        paced = paced_us(agent_step, DT, 30 if args.quick else 90)
        table.section('Real-time mode latency (harness node, agents lockstep:=false)', 'ratio')
        table.row('agent core step, 3 neighbours (fix + law + QP), in-process', step_us, 'us',
                  '1.0x agent step')
        table.row(f'... one every {DT * 1e3:.0f} ms, as in a run (CPU time)', paced, 'us',
                  f'{paced / step_us:.1f}x agent step')
        floor_ms = bench_echo(table, args.quick)
        bench_latency(table, args.quick, args.full, step_us, floor_ms)
    print(f'# Wasser benchmark ({"quick" if args.quick else "normal"}'
          f'{", full" if args.full else ""})')
    print(f'machine: {machine()}')
    table.print()
    print(f'\ntotal benchmark time {time.monotonic() - t_start:.0f} s')
    if args.profile:
        profile_reference()


if __name__ == '__main__':
    try:
        main()
    except KeyboardInterrupt:
        sys.exit(130)
    except subprocess.SubprocessError as exc:
        sys.exit(f'bench: {exc}')
