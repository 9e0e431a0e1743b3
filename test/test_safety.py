"""Tests of the chance-constrained CBF-QP safety filter (eqs. (7)-(11)).

Every constraint is re-derived here independently (``np.linalg.eigvalsh``,
``scipy.stats.norm``) and optimal inputs are compared with SciPy's SLSQP.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import norm

from wasser_agent.centralized_qp import CentralizedSafetyFilter
from wasser_agent.safety import (
    LocalSafetyFilter,
    SafetyParams,
    d_eff,
    kappa_eps,
    speed_polygon,
)

TOL = 1e-5
PARAMS = SafetyParams(d_th=0.3, eps=0.05, gamma=1.0, sensing_range=2.0,
                      connectivity_margin=0.1, bounds=(-2.0, 2.0, -2.0, 2.0),
                      boundary_margin=0.1, v_max=0.5, n_speed_sides=8, obstacle_d_th=0.15)


# ----------------------------------------------------------------------------- references

def ref_kappa(eps):
    return norm.ppf(1.0 - eps)


def ref_deff(p, C_i, C_j):
    return p.d_th + ref_kappa(p.eps) * math.sqrt(np.linalg.eigvalsh(C_i + C_j)[-1])


def random_spd(rng, lo=1e-4, hi=4e-2):
    """Random SPD covariance with eigenvalues in [lo, hi] (Assumption 1) [m^2]."""
    th = rng.uniform(0, np.pi)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return R @ np.diag(rng.uniform(lo, hi, 2)) @ R.T


def local_constraints(p, m_i, C_i, m_j, C_j, mask, obstacles):
    """Independent rows ``G u + g >= 0`` of robot i's half/full constraints."""
    G, g = [], []
    for mj, Cj, conn in zip(m_j, C_j, mask):
        d = m_i - mj
        a = d / np.linalg.norm(d)
        if p.enable_collision:
            h = np.linalg.norm(d) - ref_deff(p, C_i, Cj)
            G.append(a)
            g.append(0.5 * p.gamma * h)
        if p.enable_connectivity and conn:
            hc = p.sensing_range - p.connectivity_margin - np.linalg.norm(d)
            G.append(-a)
            g.append(0.5 * p.gamma * hc)
    if p.enable_obstacles and obstacles is not None:
        sig = math.sqrt(np.linalg.eigvalsh(C_i)[-1])
        for ox, oy, r in obstacles:
            d = m_i - (ox, oy)
            h = np.linalg.norm(d) - (r + p.obstacle_d_th + ref_kappa(p.eps) * sig)
            G.append(d / np.linalg.norm(d))
            g.append(p.gamma * h)
    if p.enable_boundary:
        xmin, xmax, ymin, ymax = p.bounds
        bm = p.boundary_margin
        for row, h in (((1, 0), m_i[0] - xmin - bm), ((-1, 0), xmax - bm - m_i[0]),
                       ((0, 1), m_i[1] - ymin - bm), ((0, -1), ymax - bm - m_i[1])):
            G.append(row)
            g.append(p.gamma * h)
    if p.enable_speed:
        n = p.n_speed_sides
        for k in range(n):
            th = 2 * np.pi * k / n
            G.append((-math.cos(th), -math.sin(th)))
            g.append(p.v_max * math.cos(np.pi / n))
    return np.array(G, dtype=float).reshape(-1, 2), np.array(g, dtype=float)


def slsqp(u_nom, G, g):
    """Reference minimiser of ||u - u_nom||^2 s.t. G u + g >= 0 (SciPy SLSQP)."""
    u_nom = np.asarray(u_nom, dtype=float).ravel()
    cons = [{'type': 'ineq', 'fun': lambda u: G @ u + g, 'jac': lambda u: G}]
    res = minimize(lambda u: np.sum((u - u_nom) ** 2), np.zeros_like(u_nom),
                   jac=lambda u: 2 * (u - u_nom), constraints=cons, method='SLSQP',
                   options={'ftol': 1e-14, 'maxiter': 1000})
    assert res.success, res.message
    return res.x


def random_local_scene(rng, p, n_nb=5, n_obs=2):
    """Scene strictly inside the safe set (so u = 0 is feasible)."""
    xmin, xmax, ymin, ymax = p.bounds
    bm = p.boundary_margin
    m_i = rng.uniform((xmin + bm, ymin + bm), (xmax - bm, ymax - bm))
    C_i = random_spd(rng)
    m_j, C_j, mask = [], [], []
    for _ in range(n_nb):
        Cj = random_spd(rng)
        dist = ref_deff(p, C_i, Cj) + rng.uniform(1e-3, 1.8)
        th = rng.uniform(0, 2 * np.pi)
        m_j.append(m_i + dist * np.array((math.cos(th), math.sin(th))))
        C_j.append(Cj)
        mask.append(dist <= p.sensing_range - p.connectivity_margin and rng.random() < 0.5)
    sig = math.sqrt(np.linalg.eigvalsh(C_i)[-1])
    obstacles = []
    for _ in range(n_obs):
        r = rng.uniform(0.05, 0.3)
        dist = r + p.obstacle_d_th + ref_kappa(p.eps) * sig + rng.uniform(1e-3, 1.0)
        th = rng.uniform(0, 2 * np.pi)
        obstacles.append((m_i[0] + dist * math.cos(th), m_i[1] + dist * math.sin(th), r))
    u_nom = rng.uniform(-1, 1, 2) * 1.5 * p.v_max
    return m_i, C_i, u_nom, np.array(m_j), np.array(C_j), np.array(mask), np.array(obstacles)


def random_cluster(rng, p, n, half_width=1.0):
    """N means in a box with every pair strictly outside d_eff, plus covariances."""
    C = np.array([random_spd(rng) for _ in range(n)])
    M = np.zeros((n, 2))
    k = 0
    while k < n:  # sequential rejection sampling
        cand = rng.uniform(-half_width, half_width, 2)
        if all(np.linalg.norm(cand - M[j]) > ref_deff(p, C[k], C[j]) + 1e-3 for j in range(k)):
            M[k] = cand
            k += 1
    return M, C


def pair_cbf(p, M, C, U, i, j):
    """Left side of (10), ``a^T (u_i - u_j) + gamma h_ij`` [m/s]."""
    d = M[i] - M[j]
    a = d / np.linalg.norm(d)
    h = np.linalg.norm(d) - ref_deff(p, C[i], C[j])
    return a @ (U[i] - U[j]) + p.gamma * h


def local_inputs(filters, p, M, C, U_nom, connect=None, obstacles=None):
    """Every robot runs its own local filter with all others as neighbours."""
    n = len(M)
    U, results = np.zeros((n, 2)), []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        mask = None if connect is None else connect[i, others]
        r = filters[i].solve(M[i], C[i], U_nom[i], M[others], C[others], mask, obstacles)
        U[i] = r.u
        results.append(r)
    return U, results


# ----------------------------------------------------------------------------- kappa / d_eff

def test_kappa_value():
    assert kappa_eps(0.05) == pytest.approx(1.6448536269514722, abs=1e-12)
    for eps in (1e-4, 0.01, 0.1, 0.3, 0.49):
        assert kappa_eps(eps) == pytest.approx(ref_kappa(eps), rel=1e-12)


@pytest.mark.parametrize('eps', [0.0, 0.5, -0.1, 1.0, 2.0, math.nan, math.inf, None, 'x'])
def test_kappa_bad_eps_raises(eps):
    with pytest.raises(ValueError):
        kappa_eps(eps)
    if isinstance(eps, float):
        with pytest.raises(ValueError):
            SafetyParams(eps=eps)


@pytest.mark.parametrize('eps', [0.01, 0.05, 0.2])
def test_kappa_chance_constraint_monte_carlo(eps):
    """With ||m_i - m_j|| = d_eff exactly, P(||p_i - p_j|| < d_th) <= eps (eq. (7))."""
    rng = np.random.default_rng(1)
    d_th, n = 0.3, 400_000
    mc_tol = 4.0 * math.sqrt(eps * (1 - eps) / n)
    for trial in range(6):
        if trial == 0:
            # Tight case: all uncertainty along the line of centres.
            S = np.diag([0.04, 1e-10])
            direction = np.array([1.0, 0.0])
        else:
            S = random_spd(rng, 1e-3, 0.05) + random_spd(rng, 1e-3, 0.05)
            th = rng.uniform(0, 2 * np.pi)
            direction = np.array([math.cos(th), math.sin(th)])
        de = float(d_eff(d_th, S, np.zeros((2, 2)), eps))
        r = rng.multivariate_normal(de * direction, S, size=n)
        p_hat = np.mean(np.linalg.norm(r, axis=1) < d_th)
        assert p_hat <= eps + mc_tol
        if trial == 0:
            # The bound is attained, not vacuous.
            assert p_hat == pytest.approx(eps, abs=mc_tol)


def test_d_eff_matches_eigvalsh():
    rng = np.random.default_rng(2)
    C_i = random_spd(rng)
    C_j = np.array([random_spd(rng) for _ in range(50)])
    got = d_eff(0.3, C_i, C_j, 0.05)
    want = [ref_deff(SafetyParams(d_th=0.3, eps=0.05), C_i, c) for c in C_j]
    assert got.shape == (50,)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    # Single neighbour, and isotropic covariance (repeated eigenvalue).
    assert float(d_eff(0.3, C_i, C_j[0], 0.05)) == pytest.approx(want[0], rel=1e-12)
    iso = 0.01 * np.eye(2)
    assert float(d_eff(0.2, iso, iso, 0.1)) == pytest.approx(
        0.2 + ref_kappa(0.1) * math.sqrt(0.02), rel=1e-12)


def test_speed_polygon_is_inscribed():
    normals, b = speed_polygon(0.5, 8)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, (20000, 2))
    inside = np.all(u @ normals.T <= b, axis=1)
    assert inside.any()
    assert np.all(np.linalg.norm(u[inside], axis=1) <= 0.5 + 1e-12)
    # Vertices (between consecutive facets) lie on the circle.
    ang = (2 * np.arange(8) + 1) * np.pi / 8
    vert = 0.5 * np.column_stack((np.cos(ang), np.sin(ang)))
    assert np.all(vert @ normals.T <= b + 1e-12)


# ----------------------------------------------------------------------------- local filter

def test_local_random_scenes_feasible_and_optimal():
    rng = np.random.default_rng(4)
    filt = LocalSafetyFilter(max_neighbors=6, n_obstacles=3, params=PARAMS)
    n_solved = 0
    for _ in range(300):
        scene = random_local_scene(rng, PARAMS, n_nb=int(rng.integers(0, 7)),
                                   n_obs=int(rng.integers(0, 4)))
        m_i, C_i, u_nom, m_j, C_j, mask, obs = scene
        res = filt.solve(m_i, C_i, u_nom, m_j.reshape(-1, 2), C_j.reshape(-1, 2, 2),
                         mask, obs.reshape(-1, 3))
        assert not res.fallback, res.status
        assert np.all(np.isfinite(res.u))
        G, g = local_constraints(PARAMS, m_i, C_i, m_j, C_j, mask, obs)
        assert np.all(G @ res.u + g >= -TOL)
        assert np.linalg.norm(res.u) <= PARAMS.v_max + 1e-12
        np.testing.assert_allclose(res.u, slsqp(u_nom, G, g), atol=1e-4)
        if res.status == 'skipped':
            assert np.array_equal(res.u, u_nom)
        else:
            n_solved += 1
            assert res.status in ('solved', 'solved_inaccurate')
            assert res.n_active >= 1
    assert n_solved > 100  # the scenes really exercise the QP


def test_local_skipped_returns_nominal_exactly():
    filt = LocalSafetyFilter(max_neighbors=4, n_obstacles=1, params=PARAMS)
    C = 1e-3 * np.eye(2)
    u_nom = np.array([0.0123456789, -0.0987654321])
    m_j = np.array([[1.5, 0.0], [0.0, 1.6], [-1.2, -1.1]])
    res = filt.solve((0.0, 0.0), C, u_nom, m_j, np.tile(C, (3, 1, 1)),
                     [True, False, True], np.array([[-1.5, 1.5, 0.2]]))
    assert res.status == 'skipped'
    assert not res.fallback
    assert np.array_equal(res.u, u_nom)
    assert res.n_active == 0
    assert res.solve_time_us == 0.0
    assert res.min_barrier > 0
    # No neighbours at all is also fine.
    assert filt.solve((0.0, 0.0), C, u_nom).status == 'skipped'


def test_local_speed_limit_exact():
    filt = LocalSafetyFilter(0, 0, PARAMS)
    normals, b = speed_polygon(PARAMS.v_max, PARAMS.n_speed_sides)
    rng = np.random.default_rng(5)
    for _ in range(50):
        u_nom = rng.uniform(-3, 3, 2)
        res = filt.solve((0.0, 0.0), 1e-3 * np.eye(2), u_nom)
        assert np.all(normals @ res.u <= b + 1e-12)
        assert np.linalg.norm(res.u) <= PARAMS.v_max
        if np.any(normals @ u_nom > b):
            assert res.n_speed >= 1


def test_local_pairs_satisfy_cbf_when_all_robots_filter():
    """Two halves make the whole: (10) holds for every pair, 6-robot clusters."""
    rng = np.random.default_rng(6)
    n = 6
    filters = [LocalSafetyFilter(n - 1, 0, PARAMS) for _ in range(n)]
    n_active = 0
    for _ in range(60):
        M, C = random_cluster(rng, PARAMS, n, half_width=0.9)
        U_nom = rng.uniform(-1, 1, (n, 2)) * PARAMS.v_max
        dist = np.linalg.norm(M[:, None] - M[None], axis=-1)
        connect = (dist <= PARAMS.sensing_range - PARAMS.connectivity_margin)
        connect &= rng.random((n, n)) < 0.5
        connect = np.triu(connect, 1)
        connect = connect | connect.T
        U, results = local_inputs(filters, PARAMS, M, C, U_nom, connect)
        assert not any(r.fallback for r in results)
        n_active += sum(r.n_collision for r in results)
        for i in range(n):
            for j in range(i + 1, n):
                assert pair_cbf(PARAMS, M, C, U, i, j) >= -TOL
                if connect[i, j]:
                    d = M[i] - M[j]
                    a = d / np.linalg.norm(d)
                    hc = PARAMS.sensing_range - PARAMS.connectivity_margin - np.linalg.norm(d)
                    assert -a @ (U[i] - U[j]) + PARAMS.gamma * hc >= -TOL
    assert n_active > 20


def _rollout(params, M, C, goals, steps, dt=0.033, gain=1.0, obstacles=None, n_obs=0):
    """Euler-integrate robots under a saturated go-to-goal law and local filters."""
    n = len(M)
    M = np.array(M, dtype=float)
    filters = [LocalSafetyFilter(n - 1, n_obs, params) for _ in range(n)]
    traj = [M.copy()]
    statuses = []
    for _ in range(steps):
        U_nom = gain * (goals - M)
        U, results = local_inputs(filters, params, M, C, U_nom, obstacles=obstacles)
        statuses += [r.status for r in results]
        M = M + dt * U
        traj.append(M.copy())
    return np.array(traj), statuses


@pytest.mark.parametrize('offset', [0.0, 0.02])
def test_head_on_forward_invariance(offset):
    C = np.array([np.diag([0.01, 0.004]), np.diag([0.004, 0.01])])
    M0 = np.array([[-1.5, 0.0], [1.5, offset]])
    goals = M0[::-1].copy()
    traj, statuses = _rollout(PARAMS, M0, C, goals, steps=400)
    de = ref_deff(PARAMS, C[0], C[1])
    dist = np.linalg.norm(traj[:, 0] - traj[:, 1], axis=1)
    assert dist.min() >= de - 1e-4
    assert 'solved' in statuses  # the filter had to intervene
    assert not any(s.endswith('fallback') for s in statuses)
    if offset == 0.0:
        # Exactly head-on: the pair is held at the safe-set boundary.
        assert dist.min() <= de + 0.01
    else:
        # Slightly offset: they slide past each other and swap sides.
        assert traj[-1, 0, 0] > traj[-1, 1, 0]


def test_connectivity_preserved():
    params = PARAMS
    C = np.tile(0.004 * np.eye(2), (2, 1, 1))
    M = np.array([[-0.7, 0.0], [0.7, 0.1]])
    limit = params.sensing_range - params.connectivity_margin
    filters = [LocalSafetyFilter(1, 0, params) for _ in range(2)]
    dists = []
    for k in range(400):
        away = (M[0] - M[1]) / np.linalg.norm(M[0] - M[1])
        perp = np.array([-away[1], away[0]])
        U_nom = np.array([0.4 * away + 0.2 * perp, -0.4 * away + 0.2 * perp])
        U, results = local_inputs(filters, params, M, C, U_nom, connect=np.ones((2, 2), bool))
        assert not any(r.fallback for r in results)
        M = M + 0.033 * U
        dists.append(np.linalg.norm(M[0] - M[1]))
    assert max(dists) <= limit + 1e-3
    assert max(dists) >= limit - 0.02


def test_obstacle_and_boundary_hold():
    params = PARAMS
    C = np.array([np.diag([0.006, 0.002])])
    obstacles = np.array([[0.0, 0.0, 0.3]])
    margin = 0.3 + params.obstacle_d_th + ref_kappa(params.eps) * math.sqrt(0.006)
    # Robot driven through the obstacle towards a goal outside the arena.
    traj, statuses = _rollout(params, [[-1.5, 0.03]], C, np.array([[3.5, -0.02]]),
                              steps=600, obstacles=obstacles, n_obs=1)
    clearance = np.linalg.norm(traj[:, 0], axis=1)
    assert clearance.min() >= margin - 1e-4
    assert clearance.min() <= margin + 0.05  # it slid along the margin
    xmax = params.bounds[1] - params.boundary_margin
    assert traj[:, 0, 0].max() <= xmax + 1e-4
    assert traj[-1, 0, 0] >= xmax - 0.02  # it did reach the wall
    assert not any(s.endswith('fallback') for s in statuses)


def test_infeasible_scenes_fall_back_without_making_violations_worse():
    """An infeasible QP recovers (never NaN, never u_nom); no violated barrier gets worse."""
    p = PARAMS
    C = 1e-3 * np.eye(2)
    u_nom = np.array([0.3, 0.2])
    fallbacks = ('recovery',)
    # Inside an obstacle's margin while pressed against the left wall.
    filt = LocalSafetyFilter(2, 1, p)
    x_wall = p.bounds[0] + p.boundary_margin
    res = filt.solve((x_wall, 0.0), C, u_nom, obstacles=np.array([[x_wall + 0.3, 0.0, 0.1]]))
    assert res.fallback and res.status in fallbacks
    assert np.all(np.isfinite(res.u)) and not np.allclose(res.u, u_nom)
    assert res.min_barrier < 0
    assert res.u[0] <= 1e-6 and res.u[0] >= -1e-6    # neither into the obstacle nor the wall
    # Contradictory neighbours: both sides violated; the robot may not close in on either.
    res = filt.solve((0.0, 0.0), C, u_nom, np.array([[-0.2, 0.0], [0.2, 0.0]]),
                     np.tile(C, (2, 1, 1)))
    assert res.fallback and res.status in fallbacks
    assert abs(res.u[0]) <= 1e-6 and np.all(np.isfinite(res.u))
    # Deep violation that the speed limit cannot recover from in one step: move away,
    # at a strictly positive rate (never 'u = 0 and wait').
    res = filt.solve((0.0, 0.0), C, u_nom, obstacles=np.array([[0.05, 0.0, 1.5]]))
    assert res.fallback and res.u[0] < -1e-3 and 0.0 < res.recovery_rate < 1.0
    # The filter recovers on the next, feasible scene.
    res = filt.solve((0.0, 0.0), C, u_nom)
    assert res.status == 'skipped' and np.array_equal(res.u, u_nom)


def _max_recovery_rate(A, b):
    """Largest t with A_v u >= t b_v (violated rows, b > 0) and A_r u >= b_r: an LP."""
    from scipy.optimize import linprog
    v = b > 0
    # Variables (u_x, u_y, t); maximise t <=> minimise -t.
    A_ub = np.vstack([np.column_stack((-A[v], b[v])),
                      np.column_stack((-A[~v], np.zeros((~v).sum())))])
    b_ub = np.concatenate((np.zeros(v.sum()), -b[~v]))
    out = linprog([0, 0, -1], A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * 2 + [(0, 1)])
    assert out.status == 0
    return out.x[2]


def test_recovery_makes_every_violated_barrier_rise_at_the_largest_rate():
    """Random scenes with violated collision barriers: the recovery's rate t is the LP optimum
    (within the 2^-12 bisection), every violated row rises at >= t times its demand and every
    other row keeps its full CBF condition."""
    p = dataclasses.replace(PARAMS, enable_connectivity=False)
    rng = np.random.default_rng(7)
    normals, vbound = speed_polygon(p.v_max, p.n_speed_sides)
    n_rec = n_pos = 0
    for _ in range(300):
        K = int(rng.integers(2, 6))
        m_j = rng.uniform(-0.6, 0.6, (K, 2))
        C_i, C_j = random_spd(rng, 1e-4, 4e-3), np.array([random_spd(rng, 1e-4, 4e-3)
                                                          for _ in range(K)])
        filt = LocalSafetyFilter(K, 0, p)
        res = filt.solve((0.0, 0.0), C_i, rng.uniform(-1, 1, 2), m_j, C_j)
        if res.status != 'recovery':
            continue
        n_rec += 1
        dist = np.linalg.norm(m_j, axis=1)
        a = -m_j / dist[:, None]
        h = dist - np.array([ref_deff(p, C_i, C_j[k]) for k in range(K)])
        A = np.vstack((a, -normals))
        b = np.concatenate((-0.5 * p.gamma * h, np.full(len(normals), -vbound)))
        t_star = _max_recovery_rate(A, b)
        assert t_star - 2.0 ** -12 - 1e-9 <= res.recovery_rate <= t_star + 1e-9
        Au = A @ res.u
        v = b > 0
        assert np.all(Au[v] >= res.recovery_rate * b[v] - 1e-9)
        assert np.all(Au[~v] >= b[~v] - 1e-9)
        n_pos += res.recovery_rate > 0
    assert n_rec >= 30 and n_pos >= 0.5 * n_rec


def test_speed_interval_keeps_the_unicycle_motion_safe():
    """Clipping v to speed_interval makes v * heading satisfy every row of the solve."""
    filt = LocalSafetyFilter(2, 0, PARAMS)
    C = 1e-4 * np.eye(2)
    neighbour = np.array([[PARAMS.d_th + 0.05, 0.0]])
    res = filt.solve((0.0, 0.0), C, np.array([0.4, 0.0]), neighbour, C[None])
    assert not res.fallback
    for heading in np.linspace(-np.pi, np.pi, 13):
        d = np.array([np.cos(heading), np.sin(heading)])
        lo, hi = filt.speed_interval(d)
        assert lo <= 0.0 <= hi
        a = -neighbour[0] / np.linalg.norm(neighbour[0])
        h = np.linalg.norm(neighbour[0]) - float(d_eff(PARAMS.d_th, C, C, PARAMS.eps))
        for v in (lo, hi):
            if np.isfinite(v):
                assert a @ (v * d) >= -0.5 * PARAMS.gamma * h - 1e-9


def test_non_finite_input_falls_back():
    filt = LocalSafetyFilter(2, 0, PARAMS)
    res = filt.solve((0.0, math.nan), 1e-3 * np.eye(2), (0.1, 0.0))
    assert res.fallback and res.status == 'invalid_input_fallback'
    assert np.array_equal(res.u, np.zeros(2))


def test_disabled_families_are_ignored():
    p = SafetyParams(bounds=PARAMS.bounds, enable_collision=False, enable_connectivity=False,
                     enable_obstacles=False, enable_boundary=False, enable_speed=False)
    filt = LocalSafetyFilter(2, 1, p)
    u_nom = np.array([3.0, 0.0])
    res = filt.solve((1.95, 0.0), 1e-3 * np.eye(2), u_nom, np.array([[2.0, 0.0]]),
                     1e-3 * np.eye(2)[None], [True], np.array([[2.2, 0.0, 0.1]]))
    assert res.status == 'skipped' and np.array_equal(res.u, u_nom)
    assert res.min_barrier == math.inf


def test_more_neighbors_than_rows_keeps_most_critical():
    filt = LocalSafetyFilter(2, 0, PARAMS)
    C = 1e-3 * np.eye(2)
    # The only close neighbour is listed last; two harmless far ones first.
    m_j = np.array([[-1.8, 0.0], [0.0, -1.8], [0.5, 0.0], [1.9, 1.9]])
    u_nom = np.array([0.5, 0.0])
    res = filt.solve((0.0, 0.0), C, u_nom, m_j, np.tile(C, (4, 1, 1)))
    assert res.n_dropped == 2
    G, g = local_constraints(PARAMS, np.zeros(2), C, m_j, np.tile(C, (4, 1, 1)),
                             np.zeros(4, bool), None)
    assert np.all(G @ res.u + g >= -TOL)
    assert res.n_collision == 1
    with pytest.raises(ValueError):
        filt.solve((0.0, 0.0), C, u_nom, obstacles=np.zeros((1, 3)))


def test_filter_reuse_matches_fresh_solver():
    """100+ warm-started steps give the same inputs as fresh solvers and stay safe."""
    rng = np.random.default_rng(7)
    n = 5
    M, C = random_cluster(rng, PARAMS, n, half_width=1.2)
    filters = [LocalSafetyFilter(n - 1, 1, PARAMS) for _ in range(n)]
    obstacles = np.array([[0.0, 1.75, 0.1]])
    n_qp = 0
    for step in range(150):
        centroid = M.mean(axis=0)
        U_nom = 0.8 * (centroid - M) + rng.normal(0, 0.1, (n, 2))
        U, results = local_inputs(filters, PARAMS, M, C, U_nom, obstacles=obstacles)
        if step % 10 == 0:
            fresh = [LocalSafetyFilter(n - 1, 1, PARAMS) for _ in range(n)]
            U_fresh, _ = local_inputs(fresh, PARAMS, M, C, U_nom, obstacles=obstacles)
            np.testing.assert_allclose(U, U_fresh, atol=1e-5)
        for i in range(n):
            others = [j for j in range(n) if j != i]
            G, g = local_constraints(PARAMS, M[i], C[i], M[others], C[others],
                                     np.zeros(n - 1, bool), obstacles)
            assert np.all(G @ U[i] + g >= -TOL)
        n_qp += sum(r.status.startswith('solved') for r in results)
        assert not any(r.fallback for r in results)
        M = M + 0.033 * U
        for i in range(n):
            for j in range(i + 1, n):
                assert np.linalg.norm(M[i] - M[j]) >= ref_deff(PARAMS, C[i], C[j]) - 1e-4
    assert n_qp > 100


# ----------------------------------------------------------------------------- centralized

def central_constraints(p, M, C, adjacency, obstacles):
    """Independent rows ``G U + g >= 0`` of the joint QP (11)."""
    n = len(M)
    G, g = [], []
    for i in range(n):
        for j in range(i + 1, n):
            if adjacency[i, j]:
                d = M[i] - M[j]
                a = d / np.linalg.norm(d)
                row = np.zeros(2 * n)
                row[2 * i:2 * i + 2] = a
                row[2 * j:2 * j + 2] = -a
                G.append(row)
                g.append(p.gamma * (np.linalg.norm(d) - ref_deff(p, C[i], C[j])))
    for i in range(n):
        Gi, gi = local_constraints(p, M[i], C[i], np.zeros((0, 2)), [], [], obstacles)
        for row, val in zip(Gi, gi):
            full = np.zeros(2 * n)
            full[2 * i:2 * i + 2] = row
            G.append(full)
            g.append(val)
    return np.array(G), np.array(g)


@pytest.mark.parametrize('n', [2, 4, 5])
def test_centralized_matches_slsqp(n):
    rng = np.random.default_rng(10 + n)
    filt = CentralizedSafetyFilter(n, PARAMS, n_obstacles=1)
    obstacles = np.array([[1.4, -1.4, 0.15]])
    n_solved = 0
    for _ in range(40):
        M, C = random_cluster(rng, PARAMS, n, half_width=0.9)
        U_nom = rng.uniform(-1, 1, (n, 2)) * 1.2 * PARAMS.v_max
        adjacency = rng.random((n, n)) < 0.8
        adjacency = adjacency | adjacency.T
        res = filt.solve(M, C, U_nom, adjacency, obstacles)
        assert not res.fallback, res.status
        G, g = central_constraints(PARAMS, M, C, adjacency, obstacles)
        assert np.all(G @ res.U.ravel() + g >= -TOL)
        np.testing.assert_allclose(res.U.ravel(), slsqp(U_nom, G, g), atol=1e-4)
        n_solved += res.status != 'skipped'
    assert n_solved > 10


def test_centralized_every_pair_cbf_and_skip():
    rng = np.random.default_rng(20)
    n = 6
    filt = CentralizedSafetyFilter(n, PARAMS)
    for _ in range(30):
        M, C = random_cluster(rng, PARAMS, n, half_width=0.9)
        U_nom = rng.uniform(-1, 1, (n, 2)) * PARAMS.v_max
        res = filt.solve(M, C, U_nom)
        assert not res.fallback
        for i in range(n):
            for j in range(i + 1, n):
                assert pair_cbf(PARAMS, M, C, res.U, i, j) >= -TOL
    # Far apart, slow: nothing active, the nominal is returned unchanged.
    M = np.array([[-1.5, -1.5], [1.5, -1.5], [0.0, 1.5], [-1.5, 1.5], [1.5, 1.5], [0.0, 0.0]])
    U_nom = rng.uniform(-0.05, 0.05, (n, 2))
    res = filt.solve(M, np.tile(1e-3 * np.eye(2), (n, 1, 1)), U_nom)
    assert res.status == 'skipped' and np.array_equal(res.U, U_nom)
    assert res.solve_time_us == 0.0 and res.n_active == 0


def test_centralized_less_conservative_than_local():
    """Joint QP never deviates more from the nominal than the split local QPs."""
    rng = np.random.default_rng(21)
    n = 4
    central = CentralizedSafetyFilter(n, PARAMS)
    filters = [LocalSafetyFilter(n - 1, 0, PARAMS) for _ in range(n)]
    for _ in range(30):
        M, C = random_cluster(rng, PARAMS, n, half_width=0.8)
        U_nom = rng.uniform(-1, 1, (n, 2)) * PARAMS.v_max
        U_loc, _ = local_inputs(filters, PARAMS, M, C, U_nom)
        res = central.solve(M, C, U_nom)
        # The local inputs are feasible for (11), so the joint optimum costs no more.
        assert np.sum((res.U - U_nom) ** 2) <= np.sum((U_loc - U_nom) ** 2) + 1e-6


def test_centralized_connectivity_and_infeasible():
    p = PARAMS
    C = np.tile(1e-3 * np.eye(2), (2, 1, 1))
    filt = CentralizedSafetyFilter(2, p)
    M = np.array([[-0.9, 0.0], [0.9, 0.0]])
    U_nom = np.array([[-0.5, 0.0], [0.5, 0.0]])
    res = filt.solve(M, C, U_nom, connect=np.ones((2, 2), bool))
    hc = p.sensing_range - p.connectivity_margin - 1.8
    a = np.array([-1.0, 0.0])
    assert -a @ (res.U[0] - res.U[1]) + p.gamma * hc >= -TOL
    assert res.status == 'solved' and res.n_active >= 1
    # Three robots in a corridor too narrow for them: outer ones against the walls.
    narrow = dataclasses.replace(p, bounds=(-0.4, 0.4, -2.0, 2.0))
    filt = CentralizedSafetyFilter(3, narrow)
    M = np.array([[-0.3, 0.0], [0.0, 0.0], [0.3, 0.0]])  # spacing < d_eff = 0.37
    U_nom = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0]])
    res = filt.solve(M, np.tile(1e-3 * np.eye(2), (3, 1, 1)), U_nom)
    assert res.fallback and res.status == 'infeasible_fallback'
    assert np.array_equal(res.U, np.zeros((3, 2)))


# ------------------------------------------------------- connectivity: relative neighbourhood

def _rng_brute(points, reach):
    """The RNG of the graph of pairs within ``reach``, by its definition over all triples."""
    n = len(points)
    D = np.linalg.norm(points[:, None] - points[None], axis=2)
    edges = set()
    for i in range(n):
        for j in range(i + 1, n):
            if D[i, j] > reach:
                continue
            if not any(max(D[i, k], D[j, k]) < D[i, j] for k in range(n)
                       if k not in (i, j) and D[i, k] <= reach and D[j, k] <= reach):
                edges.add((i, j))
    return edges, D


def _mst(D, reach):
    """Prim's minimum spanning forest of the graph of pairs within ``reach``."""
    n = len(D)
    seen, edges = {0}, set()
    while True:
        best = min(((D[i, j], i, j) for i in seen for j in range(n)
                    if j not in seen and D[i, j] <= reach), default=None)
        if best is None:
            return edges, seen
        _, i, j = best
        seen.add(j)
        edges.add((min(i, j), max(i, j)))


@pytest.mark.parametrize('seed', range(6))
def test_relative_neighborhood_is_the_rng_each_end_agrees_and_it_spans(seed):
    """Each robot's local verdict equals the RNG computed over all triples; both ends of
    an edge agree; the kept edges contain the minimum spanning tree (so they connect
    every robot the graph within reach connects)."""
    from wasser_agent.barriers import relative_neighborhood
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1.5, 1.5, (30, 2))
    reach = 1.0
    edges, D = _rng_brute(pts, reach)
    local = set()
    for i in range(len(pts)):
        others = [j for j in range(len(pts)) if j != i]
        cand = D[i, others] <= reach
        keep = relative_neighborhood(pts[i], pts[others], cand)
        assert not (keep & ~cand).any()
        for j, k in zip(others, keep):
            if k:
                local.add((min(i, j), max(i, j)))
    assert local == edges
    # Agreement: an edge is kept by i iff it is kept by j (the set was built from both).
    for i, j in edges:
        for a, b in ((i, j), (j, i)):
            others = [k for k in range(len(pts)) if k != a]
            keep = relative_neighborhood(pts[a], pts[others], D[a, others] <= reach)
            assert keep[others.index(b)]
    mst, reached = _mst(D, reach)
    assert mst <= edges
    assert len(edges) < 0.5 * sum(D[i, j] <= reach for i in range(30) for j in range(i + 1, 30))


def test_the_rows_a_step_applies_hold_at_its_filtered_input():
    """LocalSafetyFilter._rows (bench_core's exact-vs-OSQP rows) are the rows solve meets."""
    from wasser_agent.safety import LocalSafetyFilter
    filt = LocalSafetyFilter(10)
    m_j = np.array([[0.35, 0.0], [0.3, 0.25], [-0.2, 0.4], [0.0, -0.5]])
    covs = np.repeat(1e-4 * np.eye(2)[None], len(m_j), axis=0)
    A, b, kind, h_min, dropped = filt._rows(np.zeros(2), 1e-4 * np.eye(2), m_j, covs,
                                            np.zeros(len(m_j), bool), None)
    assert A.shape == (len(b), 2) and len(kind) == len(b) and dropped == 0
    assert (kind == 0).any() and h_min > 0.0
    res = filt.solve(np.zeros(2), 1e-4 * np.eye(2), np.array([2.0, 0.0]), m_j, covs)
    assert res.status == 'solved'
    assert np.all(A @ res.u >= b - 1e-9)
    assert np.any(np.abs(A @ res.u - b) <= 1e-9)      # the nominal was cut by a row
