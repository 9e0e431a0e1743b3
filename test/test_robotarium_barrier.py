"""Tests of the Robotarium barrier-certificate re-implementation (benchmark baseline only).

The constraint rows are re-derived here pair by pair from the published
formulation, and the optimum on a small active instance is compared with
SciPy's SLSQP on the same QP.
"""
import numpy as np
import pytest
from scipy.optimize import minimize

pytest.importorskip(
    'cvxopt', reason='cvxopt is not installed: it is a benchmark-only dependency '
    '(requirements.txt pins it; .venv/bin/pip install cvxopt)')

from wasser_agent.robotarium_barrier import RobotariumBarrier, RobotariumParams  # noqa: E402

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
