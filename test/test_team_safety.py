"""The team safety filter: a robot's outcome does not depend on the batch it is solved in.

:class:`wasser_agent.team_safety.TeamSafetyFilter` solves every robot's CBF-QP
of a batch at once; :class:`wasser_agent.safety.LocalSafetyFilter` is the same
filter with a batch of one (test_safety.py tests its maths).  Here: random
teams with varying degrees, budgets, obstacles, infeasible (recovery) and
non-finite cases, solved together, in random sub-batches and one robot at a
time, must agree exactly (``np.array_equal``), and so must the speed intervals
and the unicycle commands derived from them.
"""
import math

import numpy as np
import pytest

from wasser_agent import barriers, team_safety
from wasser_agent.barriers import relative_neighborhood, relative_neighborhood_edges
from wasser_agent.safety import LocalSafetyFilter, SafetyParams
from wasser_agent.team_safety import ROW_KINDS, TeamSafetyFilter, team_to_unicycle

PARAMS = SafetyParams(d_th=0.2, buffer=0.03, eps=0.05, gamma=4.0, sensing_range=1.2,
                      connectivity_margin=0.07, bounds=(-1.6, 1.6, -1.0, 1.0),
                      boundary_margin=0.11, v_max=0.2, obstacle_d_th=0.09)
OBSTACLES = np.array([[0.5, 0.3, 0.15], [-0.7, -0.4, 0.1]])


def _spd(rng, hi):
    ev = rng.uniform(1e-6, hi, 2)
    th = rng.uniform(0.0, np.pi)
    c, s = math.cos(th), math.sin(th)
    R = np.array(((c, -s), (s, c)))
    return R @ np.diag(ev) @ R.T


def random_team(rng, n, max_degree=30, bad=0.03):
    """A batch: per-robot arrays and an edge list (owner ascending) of random degrees.

    Neighbours are drawn around each robot at scales from touching to far, some
    duplicated (parallel rows) or coincident; ``bad`` of the robots get a
    non-finite input.
    """
    q_i = rng.uniform((-1.7, -1.1), (1.7, 1.1), (n, 2))
    C_i = np.array([_spd(rng, rng.choice([1e-4, 4e-3])) for _ in range(n)])
    u_nom = rng.normal(size=(n, 2)) * rng.choice([0.05, 0.2, 2.0], (n, 1))
    degree = rng.integers(0, max_degree + 1, n)
    owner = np.repeat(np.arange(n), degree)
    scale = rng.choice([0.1, 0.25, 0.6], n)[owner]
    q_j = q_i[owner] + rng.normal(size=(len(owner), 2)) * scale[:, None]
    C_j = np.array([_spd(rng, 1e-2) for _ in owner]).reshape(-1, 2, 2)
    dup = np.flatnonzero(rng.random(len(owner)) < 0.08)
    dup = dup[(dup > 0) & (owner[dup] == owner[dup - 1])]
    q_j[dup], C_j[dup] = q_j[dup - 1], C_j[dup - 1]
    same = np.flatnonzero(rng.random(len(owner)) < 0.01)
    q_j[same] = q_i[owner[same]]
    keep = rng.random(len(owner)) < 0.4
    for i in np.flatnonzero(rng.random(n) < bad):
        field = rng.integers(4)
        value = rng.choice([np.nan, np.inf])
        if field == 0:
            q_i[i, 1] = value
        elif field == 1:
            u_nom[i, 0] = value
        elif degree[i]:
            (q_j if field == 2 else C_j)[np.flatnonzero(owner == i)[0]].flat[0] = value
    return q_i, C_i, u_nom, owner, q_j, C_j, keep


def _edges_of(team, i):
    _, _, _, owner, q_j, C_j, keep = team
    e = owner == i
    return q_j[e], C_j[e], keep[e]


def _same(a, b):
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=np.asarray(a).dtype.kind == 'f')


def _check_invariance(filt_team, filt_one, team, obstacles, rng, mapping):
    q_i, C_i, u_nom, owner, q_j, C_j, keep = team
    n = len(q_i)
    res = filt_team.solve(q_i, C_i, u_nom, owner, q_j, C_j, keep, obstacles)
    d = rng.normal(size=(n, 2))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = rng.normal(size=(n, 2)) * 0.05
    lo0, hi0 = filt_team.speed_interval(d)
    lo1, hi1 = filt_team.speed_interval(d, w)
    heading = rng.uniform(-np.pi, np.pi, n)
    kw = dict(lookahead=0.05, k_omega=20.0, v_max=PARAMS.v_max, omega_max=1.0, clip=True)
    v, omega = team_to_unicycle(mapping, res.u, heading, filt=filt_team, **kw)
    statuses = set()
    for i in range(n):
        m_j, S_j, k_j = _edges_of(team, i)
        one = filt_one.solve(q_i[i], C_i[i], u_nom[i], m_j, S_j, k_j, obstacles)
        got = res.robot(i)
        statuses.add(one.status)
        assert np.array_equal(one.u, got.u), i
        assert one.status == got.status and one.fallback == got.fallback
        assert [one.n_collision, one.n_connectivity, one.n_obstacle, one.n_boundary,
                one.n_speed] == res.active[i].tolist()
        assert _same(one.min_barrier, got.min_barrier)
        assert one.n_dropped == got.n_dropped and one.recovery_rate == got.recovery_rate
        assert filt_one.speed_interval(d[i]) == (lo0[i], hi0[i])
        assert filt_one.speed_interval(d[i], w[i]) == (lo1[i], hi1[i])
        v1, w1 = team_to_unicycle(mapping, one.u[None], heading[i:i + 1], filt=filt_one.team,
                                  **kw)
        assert v1[0] == v[i] and w1[0] == omega[i]
    return res, statuses


@pytest.mark.parametrize('mapping', ['lookahead', 'remark2'])
def test_team_equals_each_robot_alone(mapping):
    rng = np.random.default_rng(11)
    statuses, dropped = set(), 0
    for k in range(24):
        budget = int(rng.choice([0, 3, 16]))
        filt_team = TeamSafetyFilter(budget, len(OBSTACLES), PARAMS)
        filt_one = LocalSafetyFilter(budget, len(OBSTACLES), PARAMS)
        team = random_team(rng, int(rng.integers(1, 40)))
        obstacles = OBSTACLES if k % 2 else None
        res, seen = _check_invariance(filt_team, filt_one, team, obstacles, rng, mapping)
        statuses |= seen
        dropped += int((res.n_dropped > 0).sum())
    # The instances cover every outcome and the neighbour budget.
    assert statuses >= {'skipped', 'solved', 'recovery', 'invalid_input_fallback'}
    assert dropped > 0


#: The solver paths' switches: (QP of the padded rows, QP of the scaled rows, recovery).
_PATHS = ('_SCALAR_BATCH', '_SCALAR_ROBOTS', '_SCALAR_RECOVERY')


def test_sub_batches_and_solver_paths_agree():
    """Any sub-batch (other padding widths), and the scalar and batched QP paths, agree."""
    rng = np.random.default_rng(12)
    filt = TeamSafetyFilter(8, len(OBSTACLES), PARAMS)
    team = random_team(rng, 60, bad=0.05)
    q_i, C_i, u_nom, owner, q_j, C_j, keep = team
    ref = filt.solve(q_i, C_i, u_nom, owner, q_j, C_j, keep, OBSTACLES)
    assert (ref.status == 'recovery').sum() > max(team_safety._SCALAR_BATCH,
                                                  team_safety._SCALAR_ROBOTS)
    ref_rows = [filt.rows(i) for i in range(60)]
    defaults = [getattr(team_safety, name) for name in _PATHS]
    for switches in ([0] * len(_PATHS), defaults, [10 ** 6] * len(_PATHS),
                     (0, 10 ** 6, 0), (10 ** 6, 0, 10 ** 6)):
        for name, value in zip(_PATHS, switches):
            setattr(team_safety, name, value)
        try:
            for _ in range(3):
                sub = np.sort(rng.choice(60, int(rng.integers(1, 60)), replace=False))
                e = np.isin(owner, sub)
                res = filt.solve(q_i[sub], C_i[sub], u_nom[sub], np.searchsorted(sub, owner[e]),
                                 q_j[e], C_j[e], keep[e], OBSTACLES)
                for name in ('u', 'status', 'fallback', 'active', 'min_barrier', 'n_dropped',
                             'recovery_rate'):
                    assert _same(getattr(res, name), getattr(ref, name)[sub]), name
                for k, i in enumerate(sub):
                    for got, want in zip(filt.rows(k), ref_rows[i]):
                        assert np.array_equal(got, want)
        finally:
            for name, value in zip(_PATHS, defaults):
                setattr(team_safety, name, value)


def test_applied_rows_hold_and_recovery_scales_only_violated_rows():
    rng = np.random.default_rng(13)
    filt = TeamSafetyFilter(16, 0, PARAMS)
    q_i, C_i, u_nom, owner, q_j, C_j, keep = random_team(rng, 40, bad=0.0)
    res = filt.solve(q_i, C_i, u_nom, owner, q_j, C_j, keep)
    for i in range(40):
        A, b, kind = filt.rows(i)
        assert kind.tolist() == sorted(kind.tolist())       # collision ... speed
        assert np.all(A @ res.u[i] >= b - 1e-7 * (1 + np.abs(b)))
        assert res.active[i].sum() == res.robot(i).n_active
        if res.status[i] == 'recovery':
            assert 0.0 <= res.recovery_rate[i] <= 1.0
    assert res.active.shape == (40, len(ROW_KINDS))
    assert np.all(np.hypot(res.u[:, 0], res.u[:, 1]) <= PARAMS.v_max)


def test_disabled_and_empty_batches():
    filt = TeamSafetyFilter(4, 0, PARAMS)
    u = np.array([[0.1, 0.0], [0.0, -0.2]])
    res = filt.disabled(u, 3 * u)
    assert res.status.tolist() == ['disabled', 'disabled'] and not res.fallback.any()
    assert np.array_equal(res.u, u) and res.robot(1).status == 'disabled'
    res = filt.solve(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)))
    assert res.u.shape == (0, 2) and filt.speed_interval(np.zeros((0, 2)))[0].shape == (0,)
    res = filt.solve([[0.0, 0.0]], [1e-4 * np.eye(2)], [[0.05, 0.0]])
    assert res.status.tolist() == ['skipped']
    with pytest.raises(ValueError):
        filt.solve(np.zeros((2, 2)), np.tile(1e-4 * np.eye(2), (2, 1, 1)), np.zeros((2, 2)),
                   [1, 0], np.ones((2, 2)), np.tile(1e-4 * np.eye(2), (2, 1, 1)))
    with pytest.raises(ValueError):
        filt.solve(np.zeros((1, 2)), [1e-4 * np.eye(2)], np.zeros((1, 2)),
                   obstacles=np.zeros((1, 3)))


def _rng_brute(p_i, p_j, candidate):
    """The relative neighbourhood graph's definition, pair by pair."""
    keep = np.zeros(len(p_j), bool)
    for j in np.flatnonzero(candidate):
        d_ij = math.hypot(*(p_j[j] - p_i))
        keep[j] = not any(math.hypot(*(p_j[k] - p_i)) < d_ij
                          and math.hypot(*(p_j[k] - p_j[j])) < d_ij
                          for k in np.flatnonzero(candidate) if k != j)
    return keep


def test_relative_neighborhood_edges_per_robot():
    rng = np.random.default_rng(14)
    for it in range(60):
        n = int(rng.integers(1, 9))
        degree = rng.integers(0, 14, n)
        owner = np.repeat(np.arange(n), degree)
        p_i = rng.uniform(-1, 1, (n, 2))
        p_j = p_i[owner] + rng.uniform(-1, 1, (len(owner), 2))
        if it % 3 == 0:      # grid points: exact ties of distances
            p_i, p_j = np.round(p_i, 1), np.round(p_j, 1)
        candidate = rng.random(len(owner)) < 0.8
        got = relative_neighborhood_edges(p_i, owner, p_j, candidate)
        for i in range(n):
            e = owner == i
            want = _rng_brute(p_i[i], p_j[e], candidate[e])
            assert np.array_equal(got[e], want)
            assert np.array_equal(relative_neighborhood(p_i[i], p_j[e], candidate[e]), want)
    assert not barriers.relative_neighborhood(np.zeros(2), np.zeros((0, 2)), []).size


def test_fast_recovery_bisection_equals_a_solve_per_step():
    """qp2's bisection with its early-exit feasibility test = one full solve per halving."""
    rng = np.random.default_rng(15)
    fast = 0
    for _ in range(3000):
        m = int(rng.integers(1, 16))
        A = rng.normal(size=(m, 2))
        A /= np.linalg.norm(A, axis=1, keepdims=True)
        A[rng.random(m) < 0.15] = A[0]                    # parallel rows
        b = rng.normal(size=m) * rng.choice([0.05, 0.3])
        b[rng.random(m) < 0.05] = -np.inf                 # padding
        if rng.random() < 0.05:
            A[rng.integers(m)] = 0.0                      # a zero row
        u0 = rng.normal(size=2) * 0.3
        violated = b > 0.0
        with np.errstate(invalid='ignore'):
            got = team_safety.qp2._bisect_one(A, b, violated, u0, 1e-9, 12)
            want = team_safety._bisect_each(A, b, violated, u0)
        if got is None:
            continue
        fast += 1
        assert got[0] == want[0]
        assert (got[1] is None) == (want[1] is None)
        assert got[1] is None or np.array_equal(got[1], want[1])
    assert fast > 2500


def test_edge_bounds_drop_only_edges_that_cannot_matter():
    """Above _PRUNE_EDGES edges the filter first bounds which edges can bind or give a
    robot's smallest barrier: the same outcome and rows as evaluating every edge, and as
    each robot alone (with too few edges to bound)."""
    rng = np.random.default_rng(16)
    pruned = 0
    for k in range(6):
        n = 60
        team = random_team(rng, n, max_degree=40, bad=0.02 * (k % 2))
        q_i, C_i, u_nom, owner, q_j, C_j, keep = team
        assert len(owner) > team_safety._PRUNE_EDGES
        filt = TeamSafetyFilter(40, len(OBSTACLES), PARAMS)
        obstacles = OBSTACLES if k % 3 else None
        bound = filt._edges_that_matter

        def counting(q, C, owner_, *rest):
            nonlocal pruned
            e = bound(q, C, owner_, *rest)
            pruned += len(owner_) - len(e)
            return e

        filt._edges_that_matter = counting
        got = filt.solve(q_i, C_i, u_nom, owner, q_j, C_j, keep, obstacles)
        del filt._edges_that_matter
        got_rows = [filt.rows(i) for i in range(n)]
        before = team_safety._PRUNE_EDGES
        team_safety._PRUNE_EDGES = 10 ** 9
        try:
            want = filt.solve(q_i, C_i, u_nom, owner, q_j, C_j, keep, obstacles)
        finally:
            team_safety._PRUNE_EDGES = before
        for name in ('u', 'status', 'fallback', 'active', 'min_barrier', 'n_dropped',
                     'recovery_rate'):
            assert _same(getattr(got, name), getattr(want, name)), name
        for i in range(n):
            for x, y in zip(got_rows[i], filt.rows(i)):
                assert np.array_equal(x, y)
        one = LocalSafetyFilter(40, len(OBSTACLES), PARAMS)
        for i in rng.choice(n, 10, replace=False):
            m_j, S_j, k_j = _edges_of(team, i)
            alone = one.solve(q_i[i], C_i[i], u_nom[i], m_j, S_j, k_j, obstacles)
            assert np.array_equal(alone.u, got.u[i]) and alone.status == got.status[i]
            assert _same(alone.min_barrier, got.min_barrier[i])
    # The far edges (their bounds are loose here: covariances up to 1e-2 m^2) are dropped.
    assert pruned > 500
