"""Tests of the exact two-variable QP solver (``wasser_agent.qp2``).

Answers are checked against independent references: OSQP (set up once per
row count and ``update()``-d, tight tolerances, polishing) on more than
10 000 random instances from several families; the KKT conditions of
``min 1/2 ||u - u0||^2  s.t.  A u >= b`` evaluated directly; and exact
rational arithmetic (``fractions``) where OSQP's tolerances cannot settle an
ill-conditioned instance (nearly parallel lines) and on a sample of all
families.
"""

from fractions import Fraction
import math

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from wasser_agent import qp2
from wasser_agent.qp2 import drop_implied, solve_qp2

V_MAX = 0.5
N_SIDES = 8
AGREE = 1e-6      # OSQP agreement on u, relative to 1 + |u|
KKT_TOL = 1e-8    # scaled KKT residual accepted from solve_qp2


# ----------------------------------------------------------------------------- instances

def unit(ang):
    return np.column_stack((np.cos(ang), np.sin(ang)))


def speed_rows(v_max=V_MAX, n=N_SIDES):
    """Facet rows ``-c_k^T u >= -v_max cos(pi / n)`` and the polygon's vertices."""
    k = np.arange(n)
    A = -unit(2.0 * np.pi * k / n)
    b = np.full(n, -v_max * math.cos(math.pi / n))
    vertices = v_max * unit(2.0 * np.pi * (k + 0.5) / n)
    return A, b, vertices


def fam_random(rng):
    m = rng.integers(1, 9)
    return rng.normal(size=(m, 2)), rng.normal(size=m), rng.normal(scale=2.0, size=2)


def fam_collision(rng):
    """Collision rows a = unit vector, b = -gamma h / 2 (h < 0: already violated),
    connectivity and boundary rows, and the speed polygon."""
    k = 10
    gamma = rng.uniform(0.5, 2.0)
    h = rng.uniform(-0.3, 2.0, size=k)
    hc = rng.uniform(-0.05, 1.0, size=2)
    ab = np.array(((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)))
    As, bs, _ = speed_rows()
    A = np.vstack((unit(rng.uniform(0, 2 * np.pi, k)), unit(rng.uniform(0, 2 * np.pi, 2)),
                   ab, As))
    b = np.concatenate((-gamma * h / 2, -gamma * hc / 2, -gamma * rng.uniform(0.0, 3.0, 4), bs))
    return A, b, rng.normal(scale=0.6, size=2)


def fam_parallel(rng):
    """Rows +-a along two or three directions with random offsets."""
    m = rng.integers(2, 9)
    dirs = unit(rng.uniform(0, 2 * np.pi, rng.integers(1, 4)))
    A = dirs[rng.integers(0, len(dirs), m)] * rng.choice((-1.0, 1.0), size=(m, 1))
    A *= 2.0 ** rng.integers(-3, 3, size=(m, 1))     # exact scaling: exactly parallel
    return A, rng.normal(size=m), rng.normal(scale=2.0, size=2)


def fam_duplicate(rng):
    """Random rows, some repeated exactly or as positive multiples (same half-plane)."""
    A, b, u0 = fam_random(rng)
    pick = rng.integers(0, len(b), size=rng.integers(1, 4))
    scale = np.where(rng.random(len(pick)) < 0.5, 1.0, rng.uniform(0.1, 10.0, len(pick)))
    A = np.vstack((A, A[pick] * scale[:, None]))
    b = np.concatenate((b, b[pick] * scale))
    perm = rng.permutation(len(b))
    return A[perm], b[perm], u0


def fam_near_parallel(rng):
    """Rows whose angles differ by 1e-9 .. 1e-5 rad, offsets equal or nearly so."""
    if rng.random() < 0.5:
        return fam_near_parallel_corner(rng)
    base = rng.uniform(0, 2 * np.pi)
    n = rng.integers(2, 4)
    delta = 10.0 ** rng.uniform(-9, -5, size=n)
    ang = base + np.concatenate(([0.0], np.cumsum(delta[1:]) * rng.choice((-1, 1), n - 1)))
    b0 = rng.normal()
    b = b0 + rng.choice((0.0, 1.0), size=n) * rng.normal(size=n) * delta * rng.uniform(0, 1e2)
    A = unit(ang)
    if rng.random() < 0.3:      # nearly opposite rows: a thin strip
        A[-1] *= -1.0
        b[-1] = -b0 - abs(rng.normal()) * rng.choice((1e-3, 1.0))
    if rng.random() < 0.5:
        A2, b2, _ = fam_random(rng)
        A, b = np.vstack((A, A2)), np.concatenate((b, b2))
    return A, b, rng.normal(scale=2.0, size=2)


def fam_near_parallel_corner(rng):
    """Two lines through X at angle theta = 1e-9 .. 1e-5 with u0 near their normal cone.

    Inside the cone the optimum is X, where both rows bind; each projection then
    violates the other row by only ~theta^2 / 2, within the tolerance.
    """
    theta = 10.0 ** rng.uniform(-9, -5)
    base = rng.uniform(0, 2 * np.pi)
    A = unit(base + np.array((-0.5, 0.5)) * theta)
    x = rng.normal(size=2)
    u0 = x - rng.uniform(0.1, 3.0) * unit(base + rng.uniform(-1.0, 1.0, 1) * theta)[0]
    return A, A @ x, u0


def fam_zero_rows(rng):
    """Random rows plus rows with a = 0 (or |a| < 1e-12): 0 >= b."""
    A, b, u0 = fam_random(rng)
    k = rng.integers(1, 3)
    Az = np.zeros((k, 2)) if rng.random() < 0.5 else rng.normal(size=(k, 2)) * 1e-14
    bz = np.where(rng.random(k) < 0.7, -rng.uniform(0.0, 1.0, k), rng.uniform(1e-6, 1.0, k))
    return np.vstack((A, Az)), np.concatenate((b, bz)), u0


def fam_speed(rng):
    """Random unit rows inside / around the speed polygon (many implied rows)."""
    As, bs, _ = speed_rows()
    m = rng.integers(1, 8)
    A = np.vstack((unit(rng.uniform(0, 2 * np.pi, m)), As))
    b = np.concatenate((rng.uniform(-1.0, 0.4, m), bs))
    return A, b, rng.normal(scale=0.8, size=2)


def fam_infeasible(rng):
    """A gap between opposite rows, or three rows around an empty triangle."""
    if rng.random() < 0.5:
        a = unit(rng.uniform(0, 2 * np.pi, 1))[0]
        b1 = rng.normal()
        A = np.vstack((a, -a))
        b = np.array((b1, -b1 + rng.uniform(1e-4, 1.0) * rng.choice((1.0, -1.0))))
    else:
        ang = rng.uniform(0, 2 * np.pi) + np.array((0.0, 2.0, 4.0)) * np.pi / 3
        A = unit(ang + rng.normal(scale=0.2, size=3))
        b = rng.uniform(-0.05, 1.0, 3)
    A2, b2, u0 = fam_random(rng)
    k = rng.integers(0, 3)
    return np.vstack((A, A2[:k])), np.concatenate((b, b2[:k])), u0


FAMILIES = {
    'random': fam_random,
    'collision': fam_collision,
    'parallel': fam_parallel,
    'duplicate': fam_duplicate,
    'near_parallel': fam_near_parallel,
    'zero_rows': fam_zero_rows,
    'speed': fam_speed,
    'infeasible': fam_infeasible,
}


def instances(seed, per_family):
    rng = np.random.default_rng(seed)
    for name, fam in FAMILIES.items():
        for _ in range(per_family):
            yield name, fam(rng)


def realistic(rng):
    """One robot with 10 neighbours and 1-3 rows violated at u0 (benchmark case)."""
    while True:
        A, b, u0 = fam_collision(rng)
        b[:12] = -np.abs(b[:12])           # barriers non-negative: u = 0 is feasible
        nv = np.count_nonzero(A @ u0 < b)
        if 1 <= nv <= 3:
            return A, b, u0


# ----------------------------------------------------------------------------- references

class Oracle:
    """OSQP on ``min 1/2 u^T u - u0^T u  s.t.  b <= A u``, set up once per row count."""

    SETTINGS = dict(verbose=False, eps_abs=1e-9, eps_rel=1e-9, eps_prim_inf=1e-9,
                    eps_dual_inf=1e-9, polishing=True, polish_refine_iter=10,
                    max_iter=200000, warm_starting=False)

    def __init__(self):
        self._solvers = {}

    def solve(self, A, b, u0):
        """Return (status_val, u, lam) with ``lam = -y`` (so u - u0 = A^T lam)."""
        m = len(b)
        keep = b > -np.inf
        A = np.where(keep[:, None], A, 0.0)
        lower = np.where(keep, b, -np.inf)
        Ax = np.asfortranarray(A).ravel(order='F')
        solver = self._solvers.get(m)
        if solver is None:
            pattern = sp.csc_matrix((Ax, np.tile(np.arange(m, dtype=np.int32), 2),
                                     np.array((0, m, 2 * m), dtype=np.int32)), shape=(m, 2))
            solver = osqp.OSQP()
            solver.setup(sp.identity(2, format='csc'), -u0, pattern, lower, np.full(m, np.inf),
                         **self.SETTINGS)
            self._solvers[m] = solver
        else:
            solver.update(q=-u0, l=lower, Ax=Ax)
        res = solver.solve(raise_error=False)
        return res.info.status_val, res.x, -res.y


def exact_qp2(A, b, u0):
    """Optimum by exact rational arithmetic on the float data; None if infeasible.

    Enumerates ``u0``, the projections on rows violated at ``u0`` and the
    intersections of non-parallel pairs with both multipliers ``>= 0``, and
    returns the one that satisfies every row exactly: the unique KKT point.
    Rows with ``|a| < 1e-12`` are the constant ``0 >= b`` (solve_qp2's contract).
    """
    A = np.where(np.hypot(A[:, :1], A[:, 1:]) < 1e-12, 0.0, A)
    A = [(Fraction(x), Fraction(y)) for x, y in A]
    b = [Fraction(v) for v in b]
    u = (Fraction(u0[0]), Fraction(u0[1]))

    def feasible(x):
        return all(a0 * x[0] + a1 * x[1] >= bk for (a0, a1), bk in zip(A, b))

    if feasible(u):
        return np.array(u, dtype=float)
    for (a0, a1), bk in zip(A, b):
        r = a0 * u[0] + a1 * u[1] - bk
        if r < 0 and (a0 or a1):
            x = (u[0] - r * a0 / (a0 * a0 + a1 * a1), u[1] - r * a1 / (a0 * a0 + a1 * a1))
            if feasible(x):
                return np.array(x, dtype=float)
    for i, ((a0, a1), bi) in enumerate(zip(A, b)):
        for (c0, c1), bj in zip(A[i + 1:], b[i + 1:]):
            det = a0 * c1 - a1 * c0
            if det == 0:
                continue
            x = ((bi * c1 - bj * a1) / det, (a0 * bj - c0 * bi) / det)
            d = (x[0] - u[0], x[1] - u[1])      # d = lam_i a_i + lam_j a_j
            lam_i, lam_j = (d[0] * c1 - d[1] * c0) / det, (a0 * d[1] - a1 * d[0]) / det
            if lam_i >= 0 and lam_j >= 0 and feasible(x):
                return np.array(x, dtype=float)
    return None


def kkt_residual(A, b, u0, u, lam):
    """Largest scaled violation of the KKT conditions at ``(u, lam)``.

    Primal ``a_k^T u >= b_k`` (relative to ``1 + |b_k| + |a_k| |u|``), dual
    ``lam >= 0``, stationarity ``u - u0 = sum lam_k a_k`` and complementary
    slackness ``lam_k (a_k^T u - b_k) = 0`` (both relative to the size of the
    multiplier terms).
    """
    keep = b > -np.inf
    A, b, lam = A[keep], b[keep], lam[keep]
    norm = np.hypot(A[:, 0], A[:, 1])
    res = A @ u - b
    primal = np.max(-res / (1.0 + np.abs(b) + norm * np.hypot(*u)), initial=0.0)
    force = lam * norm
    dual = max(0.0, -np.min(force, initial=0.0))
    size = 1.0 + np.hypot(*(u - u0)) + force.sum()
    stationarity = np.hypot(*(u - u0 - A.T @ lam)) / size
    slack = np.where(norm > 0.0, res / np.maximum(norm, 1e-300), 0.0)
    complementarity = np.max(np.abs(force * slack), initial=0.0) / (size * (1.0 + np.hypot(*u)))
    return max(primal, dual, stationarity, complementarity)


# ----------------------------------------------------------------------------- tests

def close(u, ref):
    return np.abs(u - ref).max() / (1.0 + np.abs(ref).max()) < AGREE


def test_agrees_with_osqp_and_kkt():
    oracle = Oracle()
    n = agree = undecided = 0
    osqp_off = {}                  # OSQP "solved" off by > AGREE, settled exactly
    outcomes = {name: [0, 0] for name in FAMILIES}      # [feasible, infeasible]
    for name, (A, b, u0) in instances(seed=20261215, per_family=1400):
        n += 1
        got = solve_qp2(A, b, u0)
        outcomes[name][0 if got.feasible else 1] += 1
        if got.feasible:
            assert kkt_residual(A, b, u0, got.u, got.lam) < KKT_TOL, (name, A, b, u0)
            assert np.all(got.lam[~got.active] == 0.0) and np.all(got.lam >= 0.0)
        else:
            assert np.array_equal(got.u, u0) and not got.lam.any() and not got.active.any()
        status, x, _ = oracle.solve(A, b, u0)
        if status == osqp.SolverStatus.OSQP_SOLVED:
            assert got.feasible, (name, A, b, u0, x)
            if close(got.u, x):
                agree += 1
            else:
                # OSQP stopped at a near-optimum within its tolerances of an
                # ill-conditioned problem (nearly parallel lines): decide exactly.
                ref = exact_qp2(A, b, u0)
                assert ref is not None and close(got.u, ref), (name, A, b, u0, got.u, x, ref)
                osqp_off[name] = osqp_off.get(name, 0) + 1
        elif status == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE:
            assert not got.feasible, (name, A, b, u0)
            agree += 1
        else:
            undecided += 1
    assert n >= 10000 and agree >= 10000, (n, agree)
    assert undecided <= 0.002 * n, undecided
    assert set(osqp_off) <= {'near_parallel'} and sum(osqp_off.values()) <= 0.03 * n, osqp_off
    # The generators produce both outcomes (infeasible ones mostly infeasible).
    for name in ('random', 'collision', 'zero_rows', 'near_parallel', 'duplicate'):
        assert min(outcomes[name]) > 50, outcomes
    assert outcomes['infeasible'][1] > 0.6 * sum(outcomes['infeasible'])


def test_exact_oracle_on_a_sample():
    """A third reference, independent of OSQP's tolerances, on a sample of every family."""
    invisible = 0
    for name, (A, b, u0) in instances(seed=31, per_family=60):
        got = solve_qp2(A, b, u0)
        ref = exact_qp2(A, b, u0)
        if ref is None or np.abs(ref).max() > 1e8:
            # Empty in exact arithmetic, or only a sliver far away between rows
            # that are parallel up to rounding (scaled copies): solve_qp2 may
            # only accept a point that satisfies every row within tolerance.
            invisible += ref is not None
            assert not got.feasible or kkt_residual(A, b, u0, got.u, got.lam) < KKT_TOL
        else:
            assert got.feasible and close(got.u, ref), (name, A, b, u0, got.u, ref)
    assert invisible <= 5


def test_batched_equals_single_exactly():
    rng = np.random.default_rng(7)
    for name, fam in FAMILIES.items():
        probs = [fam(rng) for _ in range(300)]
        m = max(len(b) for _, b, _ in probs)
        # Pad to a common m with b = -inf rows whose A is garbage.
        A = np.full((len(probs), m, 2), np.nan)
        b = np.full((len(probs), m), -np.inf)
        u0 = np.stack([p[2] for p in probs])
        for i, (Ai, bi, _) in enumerate(probs):
            A[i, :len(bi)], b[i, :len(bi)] = Ai, bi
        batch = solve_qp2(A, b, u0)
        batch2 = solve_qp2(A.reshape(3, 100, m, 2), b.reshape(3, 100, m), u0.reshape(3, 100, 2))
        for i, (Ai, bi, ui) in enumerate(probs):
            one = solve_qp2(Ai, bi, ui)               # scalar path, unpadded
            padded = solve_qp2(A[i], b[i], ui)       # scalar path, padded
            k = len(bi)
            for got in (one, padded):
                assert np.array_equal(got.u, batch.u[i]), (name, i)
                assert got.feasible == batch.feasible[i]
                assert np.array_equal(got.lam[:k], batch.lam[i, :k])
                assert np.array_equal(got.active[:k], batch.active[i, :k])
            assert not batch.active[i, k:].any() and not batch.lam[i, k:].any()
        assert np.array_equal(batch2.u.reshape(-1, 2), batch.u)
        assert np.array_equal(batch2.lam.reshape(-1, m), batch.lam)


def test_batch_of_one_uses_same_answer():
    rng = np.random.default_rng(8)
    for _ in range(200):
        A, b, u0 = realistic(rng)
        one = solve_qp2(A, b, u0)
        batch = solve_qp2(A[None], b[None], u0[None])
        assert np.array_equal(one.u, batch.u[0]) and np.array_equal(one.lam, batch.lam[0])


def test_broadcasting_over_u0():
    rng = np.random.default_rng(9)
    A, b, _ = realistic(rng)
    u0 = rng.normal(scale=0.6, size=(5, 2))
    got = solve_qp2(A, b, u0)
    assert got.u.shape == (5, 2) and got.lam.shape == (5, len(b))
    for i in range(5):
        assert np.array_equal(solve_qp2(A, b, u0[i]).u, got.u[i])


def test_drop_implied_keeps_the_solution():
    rng = np.random.default_rng(10)
    _, _, vertices = speed_rows()
    dropped = 0
    for _ in range(2000):
        A, b, u0 = fam_speed(rng) if rng.random() < 0.5 else fam_collision(rng)
        mask = drop_implied(A, b, vertices)
        assert not mask[-N_SIDES:].any()           # the polygon's own facets bind
        dropped += mask.sum()
        full = solve_qp2(A, b, u0)
        kept = solve_qp2(A[~mask], b[~mask], u0)
        assert full.feasible == kept.feasible
        assert np.array_equal(full.u, kept.u)
        assert np.array_equal(full.lam[~mask], kept.lam)
        assert not full.lam[mask].any()
    assert dropped > 1000


def test_drop_implied_by_definition():
    _, _, vertices = speed_rows()
    low = -V_MAX * math.cos(math.pi / N_SIDES)     # min of u_x (and u_y) over the polygon
    A = np.array(((1.0, 0.0), (1.0, 0.0), (0.0, 2.0), (0.0, 0.0)))
    b = np.array((low - 1e-3, low + 1e-3, 2 * low - 1e-3, -np.inf))
    assert drop_implied(A, b, vertices).tolist() == [True, False, True, True]


def test_near_parallel_pair_is_taken_over_cheaper_projections():
    # Both projections satisfy the other row within tol (violation theta^2 / 2),
    # but only the intersection is optimal, theta / 2 away from either.
    theta = 1e-5
    A = np.array(((1.0, 0.0), (math.cos(theta), math.sin(theta))))
    got = solve_qp2(A, np.ones(2), np.zeros(2))
    expected = np.array((1.0, (1.0 - math.cos(theta)) / math.sin(theta)))
    assert got.feasible and got.active.all()
    assert np.abs(got.u - expected).max() < 1e-12
    assert kkt_residual(A, np.ones(2), np.zeros(2), got.u, got.lam) < 1e-12


def test_special_rows():
    u0 = np.array((1.0, 1.0))
    # u0 feasible: returned unchanged, no multipliers.
    got = solve_qp2(np.eye(2), np.zeros(2), u0)
    assert got.feasible and np.array_equal(got.u, u0) and not got.lam.any()
    # No rows at all.
    assert np.array_equal(solve_qp2(np.zeros((0, 2)), np.zeros(0), u0).u, u0)
    # A zero row is 0 >= b: harmless for b <= tol, infeasible otherwise.
    A = np.array(((1.0, 0.0), (0.0, 0.0)))
    got = solve_qp2(A, np.array((2.0, 1e-10)), u0)
    assert got.feasible and np.allclose(got.u, (2.0, 1.0)) and got.lam[1] == 0.0
    assert np.isclose(got.lam[0], 1.0)
    got = solve_qp2(A, np.array((2.0, 1e-3)), u0)
    assert not got.feasible and np.array_equal(got.u, u0)
    # Scaled rows: multipliers in the caller's scaling (u - u0 = lam_k a_k).
    got = solve_qp2(np.array(((4.0, 0.0),)), np.array((8.0,)), u0)
    assert np.allclose(got.u, (2.0, 1.0)) and np.isclose(got.lam[0], 0.25)
    # Padding rows are ignored whatever A holds.
    A = np.array(((1.0, 0.0), (np.nan, np.inf)))
    got = solve_qp2(A, np.array((2.0, -np.inf)), u0)
    assert got.feasible and np.allclose(got.u, (2.0, 1.0)) and not got.active[1]
    # Corrupt rows are never dropped silently: the problem is infeasible.
    for row, bk in (((np.nan, 0.0), -1.0), ((1.0, 0.0), np.nan), ((np.inf, 0.0), -1.0),
                    ((1.0, 0.0), np.inf), ((0.0, 0.0), np.nan)):
        A = np.array(((1.0, 0.0), row))
        b = np.array((0.0, bk))
        assert not solve_qp2(A, b, u0).feasible, (row, bk)
        assert not solve_qp2(A[None], b[None], u0[None]).feasible[0], (row, bk)
    assert not solve_qp2(np.eye(2), np.zeros(2), (np.nan, 1.0)).feasible
    # Exact duplicates and an anti-parallel pair with a gap.
    A = np.array(((0.0, 1.0), (0.0, 1.0), (0.0, -1.0)))
    got = solve_qp2(A, np.array((2.0, 2.0, -3.0)), u0)
    assert got.feasible and np.allclose(got.u, (1.0, 2.0))
    assert not solve_qp2(A, np.array((2.0, 2.0, -1.5)), u0).feasible


def test_shape_errors():
    with pytest.raises(ValueError, match='expected A'):
        solve_qp2(np.zeros((3, 3)), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match='expected A'):
        solve_qp2(np.zeros((3, 2)), np.zeros(4), np.zeros(2))


def test_kkt_check_can_fail():
    rng = np.random.default_rng(11)
    A, b, u0 = realistic(rng)
    good = solve_qp2(A, b, u0)
    assert kkt_residual(A, b, u0, good.u, good.lam) < KKT_TOL
    # u0 itself on a violated instance: primal infeasible.
    assert kkt_residual(A, b, u0, u0, np.zeros(len(b))) > 1e-3
    # Right point, multipliers of the wrong sign: dual infeasible and not stationary.
    assert kkt_residual(A, b, u0, good.u, -good.lam) > 1e-3
    # A feasible but non-optimal point (moved along the active line): not stationary.
    k = np.flatnonzero(good.active)[0]
    t = np.array((-A[k, 1], A[k, 0])) / np.hypot(*A[k])
    assert kkt_residual(A, b, u0, good.u + 1e-2 * t, good.lam) > 1e-4


# ----------------------------------------------------------------------------- shortcuts

def _with_polygon(rng):
    """Rows of one robot (a few unit rows, some demanding a rate: b > 0) and the polygon."""
    As, bs, _ = speed_rows()
    m = int(rng.integers(1, 8))
    A = unit(rng.uniform(0, 2 * np.pi, m))
    if m > 1 and rng.random() < 0.4:        # squeezed: a nearly opposite pair
        A[1] = -A[0] + rng.normal(scale=0.05, size=2)
        A[1] /= np.hypot(*A[1])
    b = rng.uniform(-0.3, 0.1, m) * rng.choice((0.1, 1.0))
    if rng.random() < 0.5:                  # rates that the polygon cannot all give
        b += rng.uniform(0.0, 0.8) * (rng.random(m) < 0.5)
    u0 = rng.normal(scale=rng.choice((0.01, 0.3, 2.0)), size=2)
    return np.vstack((A, As)), np.concatenate((b, bs)), u0


def _split(A, b, u0, tol=1e-9):
    """qp2's rows of a :func:`_with_polygon` problem, the polygon apart (k = -1 - i)."""
    ux, uy, tu, rows, r, _, at_u0 = qp2._scalar_rows(A, b, u0, tol)
    gen, spd = rows[:-N_SIDES], [(-1 - i,) + row[1:] for i, row in enumerate(rows[-N_SIDES:])]
    return ux, uy, tu, rows, r, gen, r[:-N_SIDES], spd, r[-N_SIDES:], at_u0


def test_search_skips_the_polygon_only_where_it_cannot_matter():
    """_search with the polygon rows apart (skipped inside its inner disc) = the full search."""
    rng = np.random.default_rng(21)
    inner = 0
    for _ in range(4000):
        A, b, u0 = _with_polygon(rng)
        ux, uy, _, rows, r, gen, r_gen, spd, r_spd, _ = _split(A, b, u0)
        inner2 = qp2.inner_radius2(spd)
        assert 0.0 < inner2 < (V_MAX * math.cos(math.pi / N_SIDES)) ** 2
        inner += ux * ux + uy * uy <= inner2
        for first in (False, True):
            want = qp2._search(rows, r, ux, uy, 1e-9, first)
            got = qp2._search(gen, r_gen, ux, uy, 1e-9, first, spd, r_spd, inner2)
            assert (got is None) == (want is None)
            if got is not None:
                # The same point and multipliers; the polygon's rows are labelled -1 - i.
                assert got[:2] == want[:2] and got[4] == want[4] and got[7] == want[7]
                for k_got, k_want in ((got[2], want[2]), (got[5], want[5])):
                    assert k_got == k_want if k_got >= 0 else k_want == len(gen) - 1 - k_got
    assert inner > 1000


def test_bisection_shortcuts_decide_as_a_solve_per_step():
    """qp2._bisect_rows with the polygon apart, warm candidates and certificates (those
    from the failed warm candidate's rows included) = the bisection that solves the QP
    at every rate (solve_qp2(...).feasible)."""
    rng = np.random.default_rng(22)
    radius = V_MAX * (1.0 + 1e-5)
    proofs, hinted, found = 0, 0, qp2._pair_certificate

    def counting(every, r_all, rel, v, js, *args):
        nonlocal proofs, hinted
        out = found(every, r_all, rel, v, js, *args)
        proofs += out is not None
        hinted += out is not None and len(js) == 1
        return out

    qp2._pair_certificate = counting
    try:
        for _ in range(1500):
            A, b, u0 = _with_polygon(rng)
            scaled = b > 0.0
            if not scaled.any():
                continue
            ux, uy, tu, rows, r, gen, r_gen, spd, r_spd, _ = _split(A, b, u0)
            fixed, r_fixed, var = [], [], []
            at_fixed = all(rk >= -(row[4] + tu) for row, rk in zip(spd, r_spd))
            for row, rk, sk in zip(gen, r_gen, scaled[:-N_SIDES]):
                if sk:
                    var.append((row[1], row[2], b[row[0]], row[5]))
                else:
                    fixed.append((len(fixed),) + row[1:])
                    r_fixed.append(rk)
                    at_fixed = at_fixed and rk >= -(row[4] + tu)
            got = qp2._bisect_rows(fixed, r_fixed, at_fixed, var, ux, uy, tu, 1e-9, 12,
                                   spd, r_spd, qp2.inner_radius2(spd), radius)
            with np.errstate(invalid='ignore'):
                if not solve_qp2(A, np.where(scaled, 0.0, b), u0).feasible:
                    assert got is None
                    continue
                lo, hi = 0.0, 1.0
                for _ in range(12):
                    mid = 0.5 * (lo + hi)
                    if solve_qp2(A, np.where(scaled, mid * b, b), u0).feasible:
                        lo = mid
                    else:
                        hi = mid
            assert got == lo
    finally:
        qp2._pair_certificate = found
    assert proofs > 200 and hinted > 300, (proofs, hinted)
