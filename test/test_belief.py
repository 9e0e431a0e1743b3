"""Tests of the unicycle EKF belief estimator (wasser_agent.belief)."""

import numpy as np
import pytest
from scipy.stats import chi2

from wasser_agent.belief import BeliefEstimator, clamp_eigenvalues, unicycle_jacobian
from wasser_agent.unicycle import unicycle_step

DT = 0.1            # [s]
POS_STD = 0.01      # [m per step^(1/2)]
HEAD_STD = 0.02     # [rad per step^(1/2)]
C_MIN, C_MAX = 1e-8, 1e3  # wide enough never to clamp in the consistency runs


def _make(x0, P0, c_min=C_MIN, c_max=C_MAX):
    return BeliefEstimator(x0, P0, pos_noise_std=POS_STD, heading_noise_std=HEAD_STD,
                           c_min=c_min, c_max=c_max)


def _random_spd(rng, std_lo, std_hi):
    """A random 2x2 SPD covariance with principal stds in [std_lo, std_hi] [m]."""
    s = rng.uniform(std_lo, std_hi, size=2)
    a = rng.uniform(0.0, np.pi)
    U = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (U * s ** 2) @ U.T


def _simulate(seed, n_steps):
    """Run truth + filter; return position errors, filter covs and raw fix errors."""
    rng = np.random.default_rng(seed)
    Q = np.diag([POS_STD ** 2, POS_STD ** 2, HEAD_STD ** 2])
    P0 = np.diag([0.05 ** 2, 0.05 ** 2, 0.1 ** 2])
    x_true = np.array([0.0, 0.0, 0.3])
    est = _make(x_true + rng.multivariate_normal(np.zeros(3), P0), P0)
    err, covs, fix_err = [], [], []
    for k in range(n_steps):
        v = 0.2 + 0.1 * np.sin(0.02 * k)
        omega = 0.5 * np.sin(0.013 * k)
        x_true = unicycle_step(x_true, v, omega, DT) + rng.multivariate_normal(np.zeros(3), Q)
        est.predict(v, omega, DT)
        R = _random_spd(rng, 0.03, 0.3)   # time-varying fix covariance
        z = x_true[:2] + rng.multivariate_normal(np.zeros(2), R)
        est.update(z, R)
        err.append(x_true[:2] - est.mean)
        covs.append(est.raw_cov)
        fix_err.append(x_true[:2] - z)
    return np.array(err), np.array(covs), np.array(fix_err)


def test_predict_x_matches_eq1():
    x = np.array([1.0, -2.0, 3.0])
    v, omega, dt = 0.7, 2.5, 0.2
    expected = np.array([1.0 + v * np.cos(3.0) * dt,
                         -2.0 + v * np.sin(3.0) * dt,
                         3.0 + omega * dt - 2 * np.pi])   # 3.5 wraps to 3.5 - 2 pi
    assert np.allclose(unicycle_step(x, v, omega, dt), expected)
    est = _make(x, np.eye(3) * 0.01)
    est.predict(v, omega, dt)
    assert np.allclose(est.state, expected)
    assert -np.pi < est.heading <= np.pi


def test_jacobian_matches_finite_difference():
    x = np.array([0.3, 0.4, -1.1])
    v, omega, dt = 0.5, 0.3, 0.1
    F = unicycle_jacobian(x, v, dt)
    h = 1e-6
    F_num = np.column_stack([
        (unicycle_step(x + h * e, v, omega, dt) - unicycle_step(x - h * e, v, omega, dt))
        / (2 * h) for e in np.eye(3)])
    assert np.allclose(F, F_num, atol=1e-8)


def test_predict_covariance_is_F_P_FT_plus_Q():
    x0, P0 = np.array([0.0, 0.0, 0.4]), np.diag([0.01, 0.02, 0.03])
    est = _make(x0, P0)
    est.predict(0.5, 0.1, 0.2)
    F = unicycle_jacobian(x0, 0.5, 0.2)
    Q = np.diag([POS_STD ** 2, POS_STD ** 2, HEAD_STD ** 2])
    assert np.allclose(est.state_cov, F @ P0 @ F.T + Q)


def _nees(err, covs):
    return np.einsum('ki,kij,kj->k', err, np.linalg.inv(covs), err)


# Successive posterior errors are correlated (autocorrelation of the NEES is
# ~0.4 at lag 5 and ~0.04 at lag 20 here), so a chi-square band for K averaged
# NEES values, which assumes independence, is applied to every STRIDE-th step.
STRIDE = 20


def test_position_nees_single_run_inside_chi2_band():
    n_steps, df = 400, 2
    err, covs, _ = _simulate(0, n_steps)
    nees = _nees(err, covs)[STRIDE - 1::STRIDE]
    k = nees.size
    lo, hi = chi2.ppf([0.025, 0.975], df * k) / k
    assert lo < nees.mean() < hi, (lo, nees.mean(), hi)


def test_position_nees_many_runs_inside_chi2_band():
    n_steps, n_runs, df = 400, 20, 2
    nees = np.concatenate([_nees(*_simulate(seed, n_steps)[:2])[STRIDE - 1::STRIDE]
                           for seed in range(1, n_runs + 1)])
    m = nees.size
    lo, hi = chi2.ppf([0.025, 0.975], df * m) / m
    assert lo < nees.mean() < hi, (lo, nees.mean(), hi)


def test_filter_beats_raw_fixes():
    err, _, fix_err = _simulate(123, 500)
    rmse_filter = np.sqrt(np.mean(np.sum(err ** 2, axis=1)))
    rmse_fix = np.sqrt(np.mean(np.sum(fix_err ** 2, axis=1)))
    assert rmse_filter < 0.7 * rmse_fix


def test_covariance_above_c_max_is_reported_not_cut():
    c_min, c_max = 1e-4, 0.05
    est = _make([0, 0, 0], np.eye(3) * 1e-3, c_min=c_min, c_max=c_max)
    assert not est.belief().clamped and est.n_clamped == 0 and not est.above_c_max
    for _ in range(2000):
        est.predict(1.0, 0.2, 0.1)
    b = est.belief()
    lam = np.linalg.eigvalsh(b.cov)
    assert lam[-1] > c_max                        # the margin keeps the real uncertainty
    np.testing.assert_allclose(b.cov, est.raw_cov, rtol=0, atol=1e-15)
    assert b.clamped and est.clamped and est.above_c_max
    assert est.n_above_c_max > 0 and est.n_clamped >= est.n_above_c_max
    assert np.allclose(b.cov, b.cov.T)


def test_clamp_after_huge_R_and_tiny_R():
    c_min, c_max = 1e-3, 0.02
    est = _make([0, 0, 0], np.diag([0.1, 0.1, 0.1]), c_min=c_min, c_max=c_max)
    est.update([0.0, 0.0], np.eye(2) * 1e8)   # almost no information
    b = est.belief()
    assert b.clamped and est.above_c_max
    np.testing.assert_allclose(b.cov, est.raw_cov, rtol=0, atol=1e-15)
    n = est.n_clamped
    for _ in range(50):
        est.update([0.0, 0.0], np.eye(2) * 1e-10)   # near-perfect fixes
    b = est.belief()
    assert b.clamped and est.n_clamped > n and not est.above_c_max
    assert np.all(np.linalg.eigvalsh(b.cov) >= c_min - 1e-15)   # lifted: a larger margin
    assert np.min(np.linalg.eigvalsh(est.raw_cov)) < c_min


def test_clamp_eigenvalues_preserves_eigenvectors():
    U = np.array([[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
    C = (U * np.array([1e-6, 5.0])) @ U.T
    Cc, flag = clamp_eigenvalues(C, 1e-3, 1.0)
    assert flag
    assert np.allclose(Cc, (U * np.array([1e-3, 1.0])) @ U.T)
    C_in = (U * np.array([0.1, 0.2])) @ U.T
    Cc, flag = clamp_eigenvalues(C_in, 1e-3, 1.0)
    assert not flag and np.allclose(Cc, C_in)


def test_belief_fields_and_copies():
    est = _make([1.0, 2.0, 0.5], np.diag([0.01, 0.02, 0.03]))
    b = est.belief()
    assert b.mean.shape == (2,) and b.cov.shape == (2, 2)
    assert np.allclose(b.mean, [1.0, 2.0])
    assert b.heading == pytest.approx(0.5) and b.heading_var == pytest.approx(0.03)
    b.mean[0] = 99.0
    assert est.mean[0] == pytest.approx(1.0)


@pytest.mark.parametrize('z, R', [
    ([np.nan, 0.0], np.eye(2)),
    ([0.0, np.inf], np.eye(2)),
    ([0.0, 0.0], np.array([[1.0, 0.0], [0.0, np.nan]])),
    ([0.0, 0.0], np.array([[1.0, 0.0], [0.0, -1.0]])),     # not PD
    ([0.0, 0.0], np.array([[1.0, 2.0], [2.0, 1.0]])),      # indefinite
    ([0.0, 0.0], np.array([[1.0, 0.5], [0.0, 1.0]])),      # not symmetric
    ([0.0, 0.0], np.zeros((2, 2))),
    ([0.0, 0.0, 0.0], np.eye(2)),
    ([0.0, 0.0], np.eye(3)),
])
def test_bad_update_raises_and_leaves_filter_unchanged(z, R):
    est = _make([0, 0, 0], np.eye(3) * 0.1)
    x, P = est.state, est.state_cov
    with pytest.raises(ValueError):
        est.update(z, R)
    assert np.array_equal(est.state, x) and np.array_equal(est.state_cov, P)


@pytest.mark.parametrize('dt', [0.0, -0.1, np.nan])
def test_bad_dt_raises(dt):
    est = _make([0, 0, 0], np.eye(3) * 0.1)
    with pytest.raises(ValueError):
        est.predict(0.1, 0.0, dt)


def test_bad_construction_raises():
    with pytest.raises(ValueError):
        _make([0, 0, 0], np.eye(3), c_min=1.0, c_max=0.5)
    with pytest.raises(ValueError):
        _make([0, 0, 0], -np.eye(3))
    with pytest.raises(ValueError):
        _make([0, 0], np.eye(3))


def test_deterministic():
    a, _, _ = _simulate(7, 50)
    b, _, _ = _simulate(7, 50)
    assert np.array_equal(a, b)


def test_heading_fix_pulls_heading_across_the_wrap():
    """A heading fix near +pi corrects an estimate near -pi the short way round."""
    est = BeliefEstimator([0.0, 0.0, -3.1], np.diag([1e-2, 1e-2, 0.5]),
                          pos_noise_std=1e-3, heading_noise_std=1e-3, c_min=1e-6, c_max=1.0)
    est.update_heading(3.1, 0.5)
    # Equal variances: the estimate moves halfway along the short arc, i.e. to +-pi.
    assert abs(abs(est.heading) - np.pi) < 1e-6
    assert est.heading_var < 0.5
    with pytest.raises(ValueError):
        est.update_heading(float('nan'), 0.1)
    with pytest.raises(ValueError):
        est.update_heading(0.0, 0.0)
