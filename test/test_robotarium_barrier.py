"""Tests of the Robotarium barrier-certificate re-implementations (benchmark baselines only).

Legacy (``create_single_integrator_barrier_certificate``) and V2
(``create_si_barrier_certificate``).  The constraint rows are re-derived here
from the published formulations (pairs one by one, the octagon from its
angles), and the optima are compared with independent solvers on the same QP:
SciPy's SLSQP (legacy) and OSQP polished to 1e-10 (V2, run with tight CVXOPT
tolerances, so that the formulation is checked to 1e-6 and not CVXOPT's 1e-2).
"""
import math
import pathlib
import sys

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from scipy.optimize import minimize

pytest.importorskip(
    'cvxopt', reason='cvxopt is not installed: it is a benchmark-only dependency '
    '(requirements.txt pins it; .venv/bin/pip install cvxopt)')

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'scripts'))

from baselines.robotarium_barrier import (  # noqa: E402
    RobotariumBarrier, RobotariumParams, RobotariumSIBarrier)

PARAMS = RobotariumParams()     # gamma 100, D_s 0.15, limit 0.2, tolerances 1e-2, 50 iters


def ref_rows(X, gamma, ds):
    """Rows of -2 e^T (u_i - u_j) <= gamma (||e||^2 - D_s^2)^3, pairs i < j in order."""
    n = len(X)
    G, h = [], []
    for i in range(n):
        for j in range(i + 1, n):
            e = np.asarray(X[i], float) - np.asarray(X[j], float)
            row = np.zeros(2 * n)
            row[2 * i:2 * i + 2] = -2.0 * e
            row[2 * j:2 * j + 2] = 2.0 * e
            G.append(row)
            h.append(gamma * (e @ e - ds ** 2) ** 3)
    return np.array(G), np.array(h)


def tolerance(result, params=PARAMS):
    """CVXOPT stops once ||G u + s - h|| <= feastol max(1, ||h||) with s >= 0."""
    return params.feastol * max(1.0, float(np.linalg.norm(result.h)))


def random_team(rng, n, spread, min_sep=0.2):
    pts = []
    while len(pts) < n:
        p = rng.uniform(-spread, spread, 2)
        if all(np.linalg.norm(p - q) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def test_rows_match_the_published_formulation():
    rng = np.random.default_rng(1)
    X = random_team(rng, 5, 0.6)
    G, h = RobotariumBarrier(5).constraints(X)
    G_ref, h_ref = ref_rows(X, PARAMS.barrier_gain, PARAMS.safety_radius)
    np.testing.assert_allclose(G, G_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(h, h_ref, rtol=1e-12, atol=0)
    G_loop, h_loop = RobotariumBarrier(5, python_loop=True).constraints(X)
    np.testing.assert_array_equal(G_loop, G)
    np.testing.assert_allclose(h_loop, h, rtol=1e-15, atol=0)


@pytest.mark.parametrize('seed', range(6))
def test_output_satisfies_its_constraints_within_its_tolerance(seed):
    rng = np.random.default_rng(seed)
    n = 2 + seed % 4
    X = random_team(rng, n, 0.25 + 0.05 * n)
    U = 0.2 * (X.mean(axis=0) - X) / np.maximum(
        np.linalg.norm(X.mean(axis=0) - X, axis=1, keepdims=True), 1e-9)
    res = RobotariumBarrier(n).solve(X, U)
    assert res.status == 'optimal'
    assert np.isfinite(res.U).all()
    assert res.max_violation() <= tolerance(res)


def test_active_instance_matches_an_independent_qp_solver():
    # Two robots 0.25 m apart driving straight at each other: the pair row binds.
    X = np.array([[0.0, 0.0], [0.25, 0.0]])
    U = np.array([[0.2, 0.0], [-0.2, 0.0]])
    res = RobotariumBarrier(2).solve(X, U)
    G, h = ref_rows(X, PARAMS.barrier_gain, PARAMS.safety_radius)
    assert (G @ U.reshape(-1) > h).any(), 'the nominal must violate the row'
    ref = minimize(lambda u: np.sum((u - U.reshape(-1)) ** 2), np.zeros(4),
                   jac=lambda u: 2 * (u - U.reshape(-1)), method='SLSQP',
                   constraints=[{'type': 'ineq', 'fun': lambda u: h - G @ u,
                                 'jac': lambda u: -G}], options={'ftol': 1e-14})
    assert ref.success
    assert res.max_violation() <= tolerance(res)
    # reltol 1e-2 bounds the duality gap, hence the distance to the optimum.
    np.testing.assert_allclose(res.U.reshape(-1), ref.x, atol=2e-2 * 0.2)


def test_returns_the_nominal_when_no_constraint_is_active():
    rng = np.random.default_rng(7)
    X = random_team(rng, 4, 2.0, min_sep=1.0)
    U = rng.uniform(-0.1, 0.1, (4, 2))
    res = RobotariumBarrier(4).solve(X, U)
    assert np.all(res.G @ U.reshape(-1) < res.h), 'no row may bind at the nominal'
    np.testing.assert_allclose(res.U_hat, U, rtol=0, atol=0)
    np.testing.assert_allclose(res.U, U, rtol=0, atol=1e-6)


def test_magnitude_limit_scales_the_nominal_before_the_qp():
    X = np.array([[0.0, 0.0], [2.0, 0.0]])
    U = np.array([[0.0, 1.0], [0.1, 0.0]])      # robot 0 is 5x too fast
    res = RobotariumBarrier(2).solve(X, U)
    np.testing.assert_allclose(res.U_hat, [[0.0, 0.2], [0.1, 0.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.U, res.U_hat, rtol=0, atol=1e-6)


def test_single_robot_is_unconstrained():
    res = RobotariumBarrier(1).solve([[0.0, 0.0]], [[0.3, 0.4]])
    np.testing.assert_allclose(res.U, [[0.12, 0.16]], rtol=0, atol=1e-15)
    assert res.h.size == 0 and res.max_violation() == 0.0


def test_rejects_bad_parameters():
    with pytest.raises(ValueError, match='barrier_gain'):
        RobotariumParams(barrier_gain=0.0)
    with pytest.raises(ValueError, match='maxiters'):
        RobotariumParams(maxiters=0)
    with pytest.raises(ValueError, match='n_robots'):
        RobotariumBarrier(0)


# -- V2: create_si_barrier_certificate (speed octagon in the QP, zero unless optimal) ----

#: Tight CVXOPT tolerances: the optimum to ~1e-9, so that the QP is checked and not 1e-2.
TIGHT = RobotariumParams(reltol=1e-10, feastol=1e-10, abstol=1e-10, maxiters=200)
R = PARAMS.magnitude_limit


def ref_octagon(n, r):
    """Octagon rows from their angles: (cos k pi/4, sin k pi/4) u_i <= b_k, robot by robot."""
    G, h = [], []
    for i in range(n):
        for k in range(8):
            row = np.zeros(2 * n)
            row[2 * i:2 * i + 2] = math.cos(k * math.pi / 4), math.sin(k * math.pi / 4)
            G.append(row)
            h.append(r if k == 0 else r * math.cos(math.pi / 8))
    return np.array(G), np.array(h)


def osqp_reference(G, h, U):
    """The same QP, min ||u - U||^2 s.t. G u <= h, solved by OSQP polished to 1e-10."""
    n2 = G.shape[1]
    solver = osqp.OSQP()
    solver.setup(2.0 * sp.identity(n2, format='csc'), -2.0 * U.reshape(-1), sp.csc_matrix(G),
                 np.full(len(h), -np.inf), h, eps_abs=1e-12, eps_rel=1e-12, polishing=True,
                 max_iter=200000, verbose=False)
    out = solver.solve()
    assert out.info.status == 'solved'
    return out.x.reshape(-1, 2)


def project_on_octagon(u, r):
    """Euclidean projection of u on upstream's octagon, by its geometry (faces and vertices)."""
    ang = np.arange(8) * math.pi / 4
    c = np.column_stack([np.cos(ang), np.sin(ang)])
    b = np.where(np.arange(8) == 0, r, r * math.cos(math.pi / 8))
    if (c @ u <= b).all():
        return u
    # Vertex k joins faces k and k + 1.
    verts = [np.linalg.solve(c[[k, (k + 1) % 8]], b[[k, (k + 1) % 8]]) for k in range(8)]
    cands = list(verts)
    for k in range(8):
        a_, b_ = verts[k - 1], verts[k]            # face k runs from vertex k-1 to vertex k
        t = np.clip((u - a_) @ (b_ - a_) / ((b_ - a_) @ (b_ - a_)), 0.0, 1.0)
        cands.append(a_ + t * (b_ - a_))
    return min(cands, key=lambda p: float((p - u) @ (p - u)))


def test_v2_rows_are_the_pair_rows_then_the_octagon():
    rng = np.random.default_rng(3)
    X = random_team(rng, 5, 0.6)
    G, h = RobotariumSIBarrier(5).constraints(X)
    G_pair, h_pair = ref_rows(X, PARAMS.barrier_gain, PARAMS.safety_radius)
    G_oct, h_oct = ref_octagon(5, R)
    assert G.shape == (10 + 40, 10)
    np.testing.assert_allclose(G, np.vstack([G_pair, G_oct]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(h, np.concatenate([h_pair, h_oct]), rtol=1e-12, atol=0)
    G_loop, h_loop = RobotariumSIBarrier(5, python_loop=True).constraints(X)
    np.testing.assert_array_equal(G_loop, G)
    np.testing.assert_allclose(h_loop, h, rtol=1e-15, atol=0)
    # The same pair rows as the legacy certificate.
    G_legacy, h_legacy = RobotariumBarrier(5).constraints(X)
    np.testing.assert_array_equal(G[:10], G_legacy)
    np.testing.assert_array_equal(h[:10], h_legacy)


@pytest.mark.parametrize('seed', range(6))
def test_v2_optimum_matches_osqp_on_the_same_qp(seed):
    rng = np.random.default_rng(100 + seed)
    n = 3 + seed % 4
    X = random_team(rng, n, 0.2 + 0.04 * n, min_sep=0.17)
    # Toward the centroid at 0.3 m/s, beyond the octagon: pair and speed rows bind.
    d = X.mean(axis=0) - X
    U = 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    res = RobotariumSIBarrier(n, TIGHT).solve(X, U)
    n_pairs = n * (n - 1) // 2
    viol = res.G @ U.reshape(-1) > res.h
    assert viol[:n_pairs].any() and viol[n_pairs:].any(), 'pair and speed rows must bind'
    assert res.status == 'optimal'
    ref = osqp_reference(res.G, res.h, U)
    np.testing.assert_allclose(res.U, ref, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(res.U_hat, U)         # V2 does not scale the nominal


@pytest.mark.parametrize('seed', range(4))
def test_v2_default_tolerances_stay_within_their_bound(seed):
    rng = np.random.default_rng(200 + seed)
    n = 4 + seed
    X = random_team(rng, n, 0.25 + 0.05 * n)
    d = X.mean(axis=0) - X
    U = 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    res = RobotariumSIBarrier(n).solve(X, U)
    assert res.status == 'optimal'
    assert res.max_violation() <= tolerance(res)
    ref = osqp_reference(res.G, res.h, U)
    # CVXOPT stops at a relative gap of reltol: f(U) - f* <= reltol |f*|, and f = ||u||^2
    # - 2 u_hat^T u has Hessian 2 I, so ||U - U*||^2 <= f(U) - f* (doubled for the
    # feastol slack on the rows).
    f_star = float(ref.reshape(-1) @ ref.reshape(-1) - 2.0 * U.reshape(-1) @ ref.reshape(-1))
    gap_bound = 2.0 * math.sqrt(PARAMS.reltol * abs(f_star))
    assert np.linalg.norm(res.U - ref) <= gap_bound


def test_v2_octagon_bounds_the_speeds():
    # Robots 3 m apart (no pair row binds) with 1 m/s nominals in 64 directions.
    ang = np.arange(64) * 2 * math.pi / 64 + 0.01
    n = 4
    X = np.column_stack([np.arange(n) * 3.0, np.zeros(n)])
    bound = R * math.sqrt(1 + (math.sqrt(2) * math.cos(math.pi / 8) - 1) ** 2)
    speeds = []
    for k in range(0, 64, n):
        U = np.column_stack([np.cos(ang[k:k + n]), np.sin(ang[k:k + n])])
        res = RobotariumSIBarrier(n, TIGHT).solve(X, U)
        assert res.status == 'optimal'
        for i in range(n):
            np.testing.assert_allclose(res.U[i], project_on_octagon(U[i], R), rtol=0,
                                       atol=1e-7)
        speeds += list(np.hypot(res.U[:, 0], res.U[:, 1]))
    speeds = np.array(speeds)
    assert speeds.max() <= bound + 1e-7
    assert speeds.max() > R                 # upstream's +x face at r: beyond the circle
    assert speeds.min() >= R * math.cos(math.pi / 8) - 1e-7
    # Along the axes: r for +x (upstream's first row), r cos(pi/8) for the other faces.
    U = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    res = RobotariumSIBarrier(n, TIGHT).solve(X, U)
    c8 = R * math.cos(math.pi / 8)
    np.testing.assert_allclose(res.U, [[R, 0.0], [-c8, 0.0], [0.0, c8], [0.0, -c8]],
                               rtol=0, atol=1e-8)


def test_v2_is_zero_unless_optimal_infeasible_instance():
    # Two robots 1 mm apart, D_s = 0.5 m: the pair row demands a separation rate of
    # gamma |h|^3 = 1.56 m^2/s, while the octagon allows 2 |e| 2 (1.05 r) < 1e-3.
    params = RobotariumParams(safety_radius=0.5)
    X = np.array([[0.0, 0.0], [1e-3, 0.0]])
    U = np.array([[0.1, 0.05], [-0.1, 0.0]])
    res = RobotariumSIBarrier(2, params).solve(X, U)
    assert res.status != 'optimal'
    np.testing.assert_array_equal(res.U, np.zeros((2, 2)))
    # The legacy QP has no speed rows: for it the instance is feasible, far beyond r.
    legacy = RobotariumBarrier(2, params).solve(X, U)
    assert legacy.status == 'optimal'
    assert np.abs(legacy.U).max() > 100.0


def test_v2_is_zero_unless_optimal_iteration_limit():
    X = np.array([[0.0, 0.0], [0.25, 0.0]])
    U = np.array([[0.2, 0.0], [-0.2, 0.0]])       # the pair row binds
    stopped = RobotariumSIBarrier(2, RobotariumParams(maxiters=1)).solve(X, U)
    assert stopped.status == 'unknown'
    np.testing.assert_array_equal(stopped.U, np.zeros((2, 2)))
    assert np.abs(stopped.x_qp).max() > 0.0
    done = RobotariumSIBarrier(2).solve(X, U)
    assert done.status == 'optimal'
    np.testing.assert_array_equal(done.U, done.x_qp)
    np.testing.assert_allclose(done.U, osqp_reference(done.G, done.h, U), atol=2e-2 * 0.2)


def test_v2_single_robot_returns_the_nominal_unchanged():
    res = RobotariumSIBarrier(1).solve([[0.0, 0.0]], [[0.3, 0.4]])
    np.testing.assert_array_equal(res.U, [[0.3, 0.4]])   # no QP, no speed limit
    assert res.h.size == 0 and res.max_violation() == 0.0
