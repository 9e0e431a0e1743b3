"""Gaussian W2, eq. (4), against closed forms and a scipy.linalg.sqrtm reference."""
import numpy as np
import pytest
import scipy.linalg

from wasser_agent.gaussian import bures_sq, sqrtm_spd_2x2, w2, w2_sq


def random_spd(rng, n, log_scale=(-4.0, 1.0)):
    """Random SPD 2x2 matrices with random orientation, scale and conditioning."""
    ang = rng.uniform(0.0, np.pi, n)
    R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1),
                  np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    lam = np.exp(rng.uniform(*log_scale, size=(n, 2)))
    C = R @ (lam[..., :, None] * np.swapaxes(R, -1, -2))
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def reference_bures(A, B):
    sB = scipy.linalg.sqrtm(B)
    return np.trace(A) + np.trace(B) - 2.0 * np.trace(scipy.linalg.sqrtm(sB @ A @ sB)).real


def trace_identity_bures(A, B):
    """Literal 2x2 trace identity of the docstring (independent of the polar form)."""
    tAB = np.einsum('...ij,...ji->...', A, B)
    dd = np.linalg.det(A) * np.linalg.det(B)
    return np.trace(A, axis1=-2, axis2=-1) + np.trace(B, axis1=-2, axis2=-1) \
        - 2.0 * np.sqrt(tAB + 2.0 * np.sqrt(dd))


def test_sqrtm_squares_back():
    rng = np.random.default_rng(1)
    C = random_spd(rng, 1000, (-8.0, 2.0))
    S = sqrtm_spd_2x2(C)
    np.testing.assert_allclose(S @ S, C, rtol=0, atol=1e-12 * np.abs(C).max())
    np.testing.assert_allclose(S, np.swapaxes(S, -1, -2), rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(S) > 0)
    ref = np.array([scipy.linalg.sqrtm(c).real for c in C[:50]])
    np.testing.assert_allclose(S[:50], ref, rtol=1e-9, atol=1e-12)


def test_sqrtm_degenerate():
    assert np.array_equal(sqrtm_spd_2x2(np.zeros((2, 2))), np.zeros((2, 2)))
    v = np.array([0.6, 0.8])
    rank1 = 4.0 * np.outer(v, v)
    S = sqrtm_spd_2x2(rank1)
    np.testing.assert_allclose(S, 2.0 * np.outer(v, v), atol=1e-15)


def test_embedded_1d_closed_form():
    rng = np.random.default_rng(2)
    m1, m2 = rng.normal(size=(2, 200))
    s1, s2 = np.exp(rng.normal(size=(2, 200)))
    c = np.exp(rng.normal(size=200))
    zero = np.zeros(200)
    C1 = np.stack([np.stack([s1 ** 2, zero], -1), np.stack([zero, c], -1)], -2)
    C2 = np.stack([np.stack([s2 ** 2, zero], -1), np.stack([zero, c], -1)], -2)
    M1 = np.stack([m1, zero], -1)
    M2 = np.stack([m2, zero], -1)
    expected = (m1 - m2) ** 2 + (s1 - s2) ** 2
    np.testing.assert_allclose(w2_sq(M1, C1, M2, C2), expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(w2(M1, C1, M2, C2), np.sqrt(expected), rtol=1e-12)


def test_commuting_covariances():
    rng = np.random.default_rng(3)
    n = 500
    ang = rng.uniform(0.0, np.pi, n)
    R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1),
                  np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    l1 = np.exp(rng.uniform(-4, 1, (n, 2)))
    l2 = np.exp(rng.uniform(-4, 1, (n, 2)))
    A = R @ (l1[..., :, None] * np.swapaxes(R, -1, -2))
    B = R @ (l2[..., :, None] * np.swapaxes(R, -1, -2))
    expected = np.sum((np.sqrt(l1) - np.sqrt(l2)) ** 2, axis=-1)
    np.testing.assert_allclose(bures_sq(A, B), expected, rtol=1e-9, atol=1e-14)


def test_against_scipy_sqrtm():
    rng = np.random.default_rng(4)
    n = 1500
    A = random_spd(rng, n)
    B = random_spd(rng, n)
    mi = rng.normal(scale=0.5, size=(n, 2))
    mj = rng.normal(scale=0.5, size=(n, 2))
    ref_b = np.array([reference_bures(a, b) for a, b in zip(A, B)])
    ref_w = np.sqrt(np.sum((mi - mj) ** 2, -1) + ref_b)
    b = bures_sq(A, B)
    np.testing.assert_allclose(w2(mi, A, mj, B), ref_w, rtol=1e-9)
    # Relative accuracy of the Bures term only where it is not lost to cancellation
    # in the reference itself.
    scale = np.trace(A, axis1=1, axis2=2) + np.trace(B, axis1=1, axis2=2)
    big = ref_b > 1e-6 * scale
    assert big.sum() > 0.9 * n
    np.testing.assert_allclose(b[big], ref_b[big], rtol=1e-9)
    np.testing.assert_allclose(b, trace_identity_bures(A, B), rtol=0, atol=1e-12 * scale.max())


def test_typical_neighbour_broadcast():
    rng = np.random.default_rng(5)
    K = 7
    mi, Ci = rng.normal(size=2), random_spd(rng, 1)[0]
    mj, Cj = rng.normal(size=(K, 2)), random_spd(rng, K)
    d = w2(mi, Ci, mj, Cj)
    assert d.shape == (K,)
    loop = [np.sqrt(np.sum((mi - mj[k]) ** 2) + reference_bures(Ci, Cj[k])) for k in range(K)]
    np.testing.assert_allclose(d, loop, rtol=1e-9)
    assert w2(mi, Ci, np.zeros((0, 2)), np.zeros((0, 2, 2))).shape == (0,)


def test_identical_beliefs_exactly_zero():
    rng = np.random.default_rng(6)
    C = random_spd(rng, 1000, (-10.0, 3.0))
    m = rng.normal(size=(1000, 2))
    assert np.all(bures_sq(C, C) == 0.0)
    assert np.all(w2(m, C, m, C) == 0.0)
    assert w2(np.zeros(2), np.zeros((2, 2)), np.zeros(2), np.zeros((2, 2))) == 0.0
    # Filter covariances are asymmetric by rounding; still exactly zero.
    Ca = C.copy()
    Ca[:, 0, 1] *= 1 + 1e-12
    assert np.all(bures_sq(Ca, Ca) == 0.0)


@pytest.mark.parametrize('eps', [1e-8, 1e-12, 1e-16, 0.0])
def test_near_singular_and_ill_conditioned_finite(eps):
    rng = np.random.default_rng(7)
    A = random_spd(rng, 200)
    v = rng.normal(size=(200, 2))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    # Rank-one plus eps: condition numbers up to infinity.
    B = np.exp(rng.uniform(-2, 2, (200, 1, 1))) * v[:, :, None] * v[:, None, :] \
        + eps * np.eye(2)
    for X, Y in ((A, B), (B, A), (B, B), (B, B[::-1])):
        b = bures_sq(X, Y)
        assert np.all(np.isfinite(b)) and np.all(b >= 0.0)
        d = w2(np.zeros(2), X, np.ones(2), Y)
        assert np.all(np.isfinite(d)) and np.all(d >= np.sqrt(2.0) * (1 - 1e-12))
    # Wildly different scales.
    C = np.diag([1e6, 1e-9])
    assert np.isfinite(w2(np.zeros(2), C, np.zeros(2), np.diag([1e-9, 1e6])))


def test_symmetry():
    rng = np.random.default_rng(8)
    A, B = random_spd(rng, 1000), random_spd(rng, 1000)
    mi, mj = rng.normal(size=(2, 1000, 2))
    np.testing.assert_allclose(w2(mi, A, mj, B), w2(mj, B, mi, A), rtol=1e-12, atol=1e-15)


def test_triangle_inequality():
    rng = np.random.default_rng(9)
    n = 2000
    C = [random_spd(rng, n) for _ in range(3)]
    m = [rng.normal(scale=0.3, size=(n, 2)) for _ in range(3)]
    d01 = w2(m[0], C[0], m[1], C[1])
    d12 = w2(m[1], C[1], m[2], C[2])
    d02 = w2(m[0], C[0], m[2], C[2])
    assert np.all(d02 <= d01 + d12 + 1e-12)


def test_w2_bounds_eq14():
    """||m_i - m_j|| <= W2 (lower bound of eq. (14))."""
    rng = np.random.default_rng(10)
    A, B = random_spd(rng, 500), random_spd(rng, 500)
    mi, mj = rng.normal(size=(2, 500, 2))
    assert np.all(w2(mi, A, mj, B) >= np.linalg.norm(mi - mj, axis=-1))


def test_root_rows_give_the_component_formula_bit_for_bit():
    """The stacked evaluation the team laws use (roots once per matrix, two components
    per operation) is the component formula of bures_sq, bit for bit, on arrays: with
    zero, equal, nearly singular and rounding-asymmetric covariances among them."""
    from wasser_agent.gaussian import _bures_parts, _bures_rows, _root_rows, _sqrt_parts
    rng = np.random.default_rng(12)
    A, B = random_spd(rng, 400, (-12.0, 1.0)), random_spd(rng, 400, (-12.0, 1.0))
    A[:20] = 0.0
    B[20:40] = A[20:40]
    A[40:60, 0, 1] *= 1 + 1e-13
    B[60:80] = np.diag([1e-3, 0.0])
    for X, Y in ((A, B), (B, A), (A, A)):
        roots = _root_rows(X)
        parts = _sqrt_parts(X)
        for k in range(3):
            assert np.array_equal(roots[k], parts[k])
        assert np.array_equal(roots[3], 2.0 * parts[1])
        with np.errstate(invalid='ignore', divide='ignore'):
            ref = _bures_parts(*_sqrt_parts(X), *_sqrt_parts(Y))
        got = _bures_rows(_root_rows(X), _root_rows(Y))
        assert np.array_equal(got.view(np.int64), ref.view(np.int64))
        assert np.array_equal(bures_sq(X, Y).view(np.int64), ref.view(np.int64))
