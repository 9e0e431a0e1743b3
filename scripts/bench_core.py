#!/usr/bin/env python3
"""Benchmark the pure core: us per call, reference-runner ms per step, team filter vs Robotarium.

Prints a table; figures are medians over repeated calls on this machine, with a
baseline measured in the same run (a plain 2x2 numpy matrix product through the
same Python call path) so that results from noisy, shared machines compare as
ratios. Not a test: nothing here asserts a time.
Usage: scripts/bench_core.py [--quick]
"""
import argparse
import pathlib
import statistics
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in ('wasser_agent', 'wasser_sim', 'wasser_eval'):
    sys.path.insert(0, str(ROOT / 'src' / pkg))

import numpy as np  # noqa: E402

from wasser_agent.agent_core import AgentCore, NeighborBelief  # noqa: E402
from wasser_agent.belief import BeliefEstimator  # noqa: E402
from wasser_agent.gaussian import w2  # noqa: E402
from wasser_agent.centralized_qp import OSQP_SETTINGS  # noqa: E402
from wasser_agent.qp2 import solve_qp2  # noqa: E402
from wasser_agent.safety import LocalSafetyFilter, SafetyParams  # noqa: E402
from wasser_sim.reference import run_reference  # noqa: E402
from wasser_sim.scenario import agent_config, load_scenario  # noqa: E402


def median_us(fn, repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(samples)


def paced_us(fn, period: float, repeat: int) -> float:
    """Median CPU time [us] of ``fn`` (its thread's) called once every ``period`` s, as
    a node's callback is: on this shared machine, code run after a sleep finds cold
    caches, and costs several times what it costs back to back (``median_us``)."""
    samples = []
    for _ in range(repeat):
        time.sleep(period)
        t0 = time.thread_time()
        fn()
        samples.append((time.thread_time() - t0) * 1e6)
    return statistics.median(samples)


def exact_vs_osqp(filt, rng, n_instances):
    """Median us of the exact local QP and of OSQP (set up once, updated) on the same rows.

    Each instance is a robot with 10 neighbours 0.15-0.5 m away and a nominal of
    0.2 m/s in a random direction, built by the filter itself (rows that cannot
    bind dropped); only instances where the nominal violates a row are kept.
    """
    import osqp
    import scipy.sparse as sp
    insts = []
    covs = np.tile(1e-4 * np.eye(2), (10, 1, 1))
    while len(insts) < n_instances:
        ang = rng.uniform(0, 2 * np.pi, 10)
        m_j = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(0.15, 0.5, (10, 1))
        u = 0.2 * np.array([np.cos(rng.uniform(0, 2 * np.pi)), np.sin(rng.uniform(0, 6.3))])
        A, b, *_ = filt._rows(np.zeros(2), 1e-4 * np.eye(2), m_j, covs, np.zeros(10, bool),
                              np.zeros((0, 3)))
        if (A @ u < b).any() and solve_qp2(A, b, u).feasible:
            insts.append((A, b, u))
    m = max(len(b) for _, b, _ in insts)
    solver = osqp.OSQP()
    pattern = sp.csc_matrix(np.ones((m, 2)))
    solver.setup(sp.identity(2, format='csc'), np.zeros(2), pattern, np.full(m, -np.inf),
                 np.full(m, np.inf), **OSQP_SETTINGS)
    t_exact, t_osqp, worst = [], [], 0.0
    for A, b, u in insts:
        t0 = time.perf_counter()
        x = solve_qp2(A, b, u).u
        t_exact.append((time.perf_counter() - t0) * 1e6)
        Ap = np.zeros((m, 2))
        Ap[:len(b)] = A
        lo = np.full(m, -np.inf)
        lo[:len(b)] = b
        t0 = time.perf_counter()
        solver.update(q=-u, l=lo, Ax=Ap.ravel(order='F'))
        out = solver.solve(raise_error=False)
        t_osqp.append((time.perf_counter() - t0) * 1e6)
        worst = max(worst, float(np.abs(out.x - x).max()))
    print(f'exact vs OSQP on {len(insts)} instances: largest |u difference| {worst:.1e} m/s')
    return [('exact local QP (qp2), 10 neighbours, active', statistics.median(t_exact)),
            ('OSQP update + solve, same instances', statistics.median(t_osqp))]


def team_filter_vs_robotarium(quick: bool, sizes=(50, 100)):
    """Print ms per team step: batched team filter vs both Robotarium certificates.

    The same random dense teams as ``scripts/bench.py``'s safety section (its
    generator and seeds; that section has the full comparison, N = 10 to 1000):
    (b) ``TeamSafetyFilter.solve`` on the neighbour pairs within R_s, (c) the
    legacy ``create_single_integrator_barrier_certificate`` and (d) V2
    ``create_si_barrier_certificate`` (``baselines/robotarium_barrier.py``,
    CVXOPT), medians over the configurations.
    """
    from bench import random_team      # bench.py's generator: the same configurations
    from baselines.robotarium_barrier import RobotariumBarrier, RobotariumSIBarrier
    from wasser_agent.agent_core import AgentConfig
    from wasser_agent.neighbors import pairs_within
    from wasser_agent.team_safety import TeamSafetyFilter

    n_configs = 2 if quick else 5
    print()
    print(f'{"team-wide safety filter, N":28s} {"(b) team ms":>12s} {"(c) legacy ms":>14s} '
          f'{"(d) V2 ms":>10s} {"(c)/(b)":>8s} {"(d)/(b)":>8s}')
    for n in sizes:
        rng = np.random.default_rng(n)
        teams = [random_team(n, rng) for _ in range(n_configs)]
        sp = AgentConfig(n_robots=n, max_neighbors=min(n - 1, 24),
                         arena=teams[0][3]).safety_params()
        team = TeamSafetyFilter(min(n - 1, 24), 0, sp)
        legacy, v2 = RobotariumBarrier(n), RobotariumSIBarrier(n)
        t = {'b': [], 'c': [], 'd': []}
        for k, (X, C, U, _) in enumerate(teams):
            owner, nbr, _ = pairs_within(X, sp.sensing_range)
            q_j, C_j = X[nbr], C[nbr]
            if k == 0:      # warm-up: the first call sets up the filter's buffers
                team.solve(X, C, U, owner, q_j, C_j, None, None)
            for key, fn in (('b', lambda: team.solve(X, C, U, owner, q_j, C_j, None, None)),
                            ('c', lambda: legacy.solve(X, U)), ('d', lambda: v2.solve(X, U))):
                t0 = time.perf_counter()
                fn()
                t[key].append((time.perf_counter() - t0) * 1e3)
        b, c, d = (statistics.median(t[k]) for k in 'bcd')
        print(f'{"N = " + str(n):28s} {b:12.2f} {c:14.1f} {d:10.1f} {c / b:7.0f}x {d / b:7.0f}x')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='fewer repeats and steps')
    args = parser.parse_args()
    repeat = 300 if args.quick else 3000
    steps = 30 if args.quick else 100
    rng = np.random.default_rng(0)

    def spd(k):
        a = rng.normal(size=(k, 2, 2)) * 0.05
        return a @ np.swapaxes(a, 1, 2) + 1e-4 * np.eye(2)

    a, b = np.eye(2), np.ones((2, 2))
    base = median_us(lambda: a @ b, repeat)
    rows = [('baseline: 2x2 numpy matmul', base)]
    m_i, C_i = np.zeros(2), spd(1)[0]
    m_j, C_j = rng.uniform(-1, 1, (10, 2)), spd(10)
    rows.append(('W2 to 10 neighbours (eq. 4)', median_us(lambda: w2(m_i, C_i, m_j, C_j),
                                                          repeat)))
    est = BeliefEstimator([0, 0, 0], np.eye(3) * 1e-2, pos_noise_std=1e-3,
                          heading_noise_std=1e-3, c_min=1e-6, c_max=1e-2)
    R = np.eye(2) * 1e-3

    def ekf_step():
        est.predict(0.1, 0.2, 0.033)
        est.update(est.mean + 0.001, R)
    rows.append(('EKF predict + update', median_us(ekf_step, repeat)))
    params = SafetyParams(d_th=0.15, sensing_range=1.2, bounds=(-1.6, 1.6, -1.0, 1.0),
                          v_max=0.2, gamma=2.0)
    filt = LocalSafetyFilter(10, 0, params)
    ang = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    near = np.column_stack([np.cos(ang), np.sin(ang)]) * 0.2
    covs = np.tile(1e-4 * np.eye(2), (10, 1, 1))
    rows.append(('local CBF-QP, 10 neighbours, active',
                 median_us(lambda: filt.solve(np.zeros(2), 1e-4 * np.eye(2),
                                              np.array([0.2, 0.05]), near, covs), repeat)))
    far = near * 4
    rows.append(('local CBF-QP, 10 neighbours, skipped',
                 median_us(lambda: filt.solve(np.zeros(2), 1e-4 * np.eye(2),
                                              np.array([0.01, 0.0]), far, covs), repeat)))
    rows += exact_vs_osqp(filt, rng, max(100, repeat // 10))
    scenario = load_scenario(n_robots=11)
    core = AgentCore(0, agent_config(scenario))
    core.on_fix([0.0, 0.0], R, 0.0, 1e-3)
    nbrs = [NeighborBelief(j + 1, near[j], covs[j], near[j], covs[j]) for j in range(10)]

    def agent_step():
        core.on_fix(core.belief().mean, R, core.belief().heading, 1e-3)
        core.decide(nbrs)
    rows.append(('whole agent step (fix, law, QP, mapping)', median_us(agent_step, repeat)))
    rows.append(('... one every 33 ms (CPU time)', paced_us(agent_step, 0.033, 60)))

    print(f'{"what":48s} {"median us":>10s} {"x baseline":>10s}')
    for name, us in rows:
        print(f'{name:48s} {us:10.1f} {us / base:10.0f}')
    print()
    print(f'{"reference runner, N":48s} {"ms/step":>10s} {"x baseline":>10s}')
    for n in (10, 50, 100):
        try:
            s = load_scenario(n_robots=n, steps=steps, noise=0.01 if n > 50 else 0.05,
                              arena=(-3.2, 3.2, -2.0, 2.0) if n > 50 else (-1.6, 1.6, -1.0, 1.0))
        except ValueError as exc:
            print(f'N = {n}: {exc}')
            continue
        traj = run_reference(s)
        ms = traj.wall_s / steps * 1e3
        print(f'{"N = " + str(n):48s} {ms:10.2f} {ms * 1e3 / base:10.0f}')
    try:
        team_filter_vs_robotarium(args.quick)
    except ModuleNotFoundError as exc:     # cvxopt: the Robotarium baselines' solver
        print(f'team-wide safety filter vs Robotarium: skipped ({exc})')


if __name__ == '__main__':
    main()
