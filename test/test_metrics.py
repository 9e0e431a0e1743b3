"""Tests of the trajectory metrics (wasser_eval.metrics) against independent loops."""

from collections import deque
import itertools

import numpy as np
import pytest
from scipy.linalg import sqrtm

from wasser_eval import metrics as mt

R_S = 1.2


@pytest.fixture
def traj():
    rng = np.random.default_rng(0)
    return rng.uniform(0.0, 2.0, size=(7, 6, 2))    # (T, N, 2) [m]


def _dist(p, q):
    return float(np.hypot(*(np.asarray(p) - np.asarray(q))))


def _ref_adjacency(Pk, R_s):
    n = len(Pk)
    return np.array([[i != j and _dist(Pk[i], Pk[j]) <= R_s for j in range(n)]
                     for i in range(n)])


def _bfs_components(A):
    n, seen, count = len(A), set(), 0
    for s in range(n):
        if s in seen:
            continue
        count += 1
        queue = deque([s])
        seen.add(s)
        while queue:
            i = queue.popleft()
            for j in range(n):
                if A[i][j] and j not in seen:
                    seen.add(j)
                    queue.append(j)
    return count


def test_adjacency_matches_loops(traj):
    A = mt.adjacency(traj, R_S)
    assert A.shape == (7, 6, 6) and A.dtype == bool
    for k, Pk in enumerate(traj):
        assert np.array_equal(A[k], _ref_adjacency(Pk, R_S))
    assert not np.any(np.diagonal(A, axis1=-2, axis2=-1))


def test_adjacency_inclusive_at_range():
    A = mt.adjacency([[0.0, 0.0], [1.0, 0.0]], 1.0)
    assert A[0, 1] and A[1, 0]


def test_hcost_matches_eq22_loops(traj):
    got = mt.hcost(traj, R_S)
    assert got.shape == (7,)
    for k, Pk in enumerate(traj):
        n = len(Pk)
        ref = sum(_dist(Pk[j], Pk[i]) for i in range(n) for j in range(n)
                  if i != j and _dist(Pk[i], Pk[j]) <= R_S)
        assert got[k] == pytest.approx(ref)
    assert mt.hcost(traj[0], R_S) == pytest.approx(got[0])     # single step


def test_hcost_double_counts_pairs():
    assert mt.hcost([[0.0, 0.0], [0.5, 0.0]], 1.0) == pytest.approx(1.0)


def test_formation_error_matches_loops(traj):
    rng = np.random.default_rng(1)
    d = rng.uniform(0.2, 1.0, size=(6, 6))
    d = 0.5 * (d + d.T)
    got = mt.formation_error(traj, d, R_S)
    for k, Pk in enumerate(traj):
        ref = sum(abs(_dist(Pk[j], Pk[i]) - d[i, j]) for i in range(6) for j in range(6)
                  if i != j and _dist(Pk[i], Pk[j]) <= R_S)
        assert got[k] == pytest.approx(ref)
    # Scalar d_des broadcasts.
    ref0 = mt.formation_error(traj, np.full((6, 6), 0.5), R_S)
    assert np.allclose(mt.formation_error(traj, 0.5, R_S), ref0)


def test_disagreements_match_loops(traj):
    all_pairs = mt.disagreement_all_pairs(traj)
    v = mt.disagreement_v(traj)
    for k, Pk in enumerate(traj):
        n = len(Pk)
        ref = sum(_dist(Pk[i], Pk[j]) for i in range(n) for j in range(n))
        assert all_pairs[k] == pytest.approx(ref)
        avg = [sum(p[0] for p in Pk) / n, sum(p[1] for p in Pk) / n]
        assert v[k] == pytest.approx(0.5 * sum(_dist(p, avg) ** 2 for p in Pk))
    c = np.array([0.3, -0.2])
    assert mt.disagreement_v(traj[0], center=c) == pytest.approx(
        0.5 * sum(_dist(p, c) ** 2 for p in traj[0]))


def test_hcost_trap_clusters_score_lower():
    # Connected line, spacing 0.5 m, vs two tight clusters 10 m apart.
    line = np.column_stack([0.5 * np.arange(6), np.zeros(6)])
    tri = 0.3 * np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.8]])
    clusters = np.vstack([tri, tri + [10.0, 0.0]])
    assert mt.hcost(clusters, 1.0) < mt.hcost(line, 1.0)
    assert mt.disagreement_all_pairs(clusters) > mt.disagreement_all_pairs(line)
    assert mt.disagreement_v(clusters) > mt.disagreement_v(line)
    assert mt.n_components(mt.adjacency(clusters, 1.0)) == 2


def test_laplacian_definition():
    rng = np.random.default_rng(2)
    W = rng.uniform(0, 1, size=(5, 5))
    W = W + W.T
    L = mt.laplacian(W)
    for i in range(5):
        for j in range(5):
            ref = sum(W[i, k] for k in range(5) if k != i) if i == j else -W[i, j]
            assert L[i, j] == pytest.approx(ref)
    assert np.allclose(L.sum(axis=1), 0.0)


@pytest.mark.parametrize('n', [2, 3, 5, 10])
def test_lambda2_closed_forms(n):
    line = np.column_stack([np.arange(n, dtype=float), np.zeros(n)])
    # Spacing 1 with R_s = 1: path P_n; huge R_s: complete K_n.
    assert mt.algebraic_connectivity(line, 1.0) == pytest.approx(
        2.0 * (1.0 - np.cos(np.pi / n)))
    assert mt.algebraic_connectivity(line, 100.0) == pytest.approx(n)
    assert mt.algebraic_connectivity(line, 0.5) == pytest.approx(0.0, abs=1e-12)


def test_algebraic_and_relative_connectivity_per_step(traj):
    lam = mt.algebraic_connectivity(traj, R_S)
    assert lam.shape == (7,)
    for k, Pk in enumerate(traj):
        L = mt.laplacian(_ref_adjacency(Pk, R_S))
        assert lam[k] == pytest.approx(np.sort(np.linalg.eigvalsh(L))[1], abs=1e-10)
    rel = mt.relative_connectivity(traj, R_S)
    assert rel[0] == 0.0 and np.allclose(rel, lam - lam[0])


def _graph(n, edges):
    A = np.zeros((n, n), dtype=bool)
    for i, j in edges:
        A[i, j] = A[j, i] = True
    return A


def test_n_components_crafted():
    assert mt.n_components(np.zeros((4, 4), dtype=bool)) == 4
    assert mt.n_components(~np.eye(5, dtype=bool)) == 1
    two_triangles_and_one = _graph(7, [(0, 1), (1, 2), (2, 0), (3, 4), (4, 5), (5, 3)])
    assert mt.n_components(two_triangles_and_one) == 3
    # A long path needs n - 1 hops: checks the closure depth.
    for n in (2, 8, 9, 17, 33):
        path = _graph(n, [(i, i + 1) for i in range(n - 1)])
        assert mt.n_components(path) == 1
        perm = np.random.default_rng(n).permutation(n)
        assert mt.n_components(path[np.ix_(perm, perm)]) == 1
    assert mt.n_components(np.zeros((1, 1), dtype=bool)) == 1


def test_n_components_matches_bfs_batched():
    rng = np.random.default_rng(3)
    A = rng.uniform(size=(200, 9, 9)) < 0.15
    A = np.triu(A, 1)
    A = A | np.swapaxes(A, -1, -2)
    got = mt.n_components(A)
    assert got.shape == (200,)
    assert list(got) == [_bfs_components(a) for a in A]
    assert mt.ever_disconnected(A)
    assert not mt.ever_disconnected(np.broadcast_to(~np.eye(4, dtype=bool), (3, 4, 4)))


def test_min_pair_distance_matches_loops(traj):
    md = mt.min_pair_distance(traj)
    for k, Pk in enumerate(traj):
        ref = min(_dist(Pk[i], Pk[j]) for i, j in itertools.combinations(range(6), 2))
        assert md.per_step[k] == pytest.approx(ref)
    assert md.overall == pytest.approx(md.per_step.min())
    assert mt.min_pair_distance([[0.0, 0.0]]).overall == np.inf


def test_collisions_crafted():
    P = np.array([
        [[0.0, 0.0], [0.05, 0.0], [5.0, 0.0]],    # (0, 1) collide
        [[0.0, 0.0], [0.09, 0.0], [5.0, 0.0]],    # (0, 1) again
        [[0.0, 0.0], [3.0, 0.0], [3.0, 0.08]],    # (1, 2)
        [[0.0, 0.0], [0.1, 0.0], [5.0, 0.0]],     # exactly d: not a collision
    ])
    c = mt.collisions(P, 0.1)
    assert (c.events, c.pairs) == (3, 2)


def test_collisions_match_loops(traj):
    c = mt.collisions(traj, 0.4)
    events = [(k, i, j) for k, Pk in enumerate(traj)
              for i, j in itertools.combinations(range(6), 2) if _dist(Pk[i], Pk[j]) < 0.4]
    assert c.events == len(events)
    assert c.pairs == len({(i, j) for _, i, j in events})


def test_chance_violation_rate_crafted():
    P = np.array([
        [[0.0, 0.0], [0.1, 0.0], [5.0, 0.0]],     # one neighbour pair, violating
        [[0.0, 0.0], [0.5, 0.0], [0.6, 0.0]],     # three pairs, (1, 2) violating
    ])
    assert mt.chance_violation_rate(P, 1.0, 0.2) == pytest.approx(2 / 4)
    far = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert np.isnan(mt.chance_violation_rate(far, 1.0, 0.2))


def test_chance_violation_rate_matches_loops(traj):
    num = den = 0
    for Pk in traj:
        for i, j in itertools.combinations(range(6), 2):
            d = _dist(Pk[i], Pk[j])
            if d <= R_S:
                den += 1
                num += d < 0.5
    assert mt.chance_violation_rate(traj, R_S, 0.5) == pytest.approx(num / den)


@pytest.mark.parametrize('offset, scale', [(0.0, 1.0), (3.0, 2.0), (1.0, -4.0)])
def test_settling_time_exponential(offset, scale):
    tau, dt = 2.0, 0.01
    t = dt * np.arange(6000)
    s = offset + scale * np.exp(-t / tau)
    st = mt.settling_time(s, dt, rel_tol=0.05)
    assert st.steady == pytest.approx(offset, abs=1e-9)
    # |s - s_inf| <= 0.05 |s(0) - s_inf|  <=>  t >= tau ln 20.
    assert st.time == pytest.approx(tau * np.log(20.0), abs=2 * dt)


def test_settling_time_never_and_abs_floor():
    dt = 0.01
    t = dt * np.arange(3000)
    wobble = np.sin(t)                         # never settles
    assert np.isnan(mt.settling_time(wobble, dt).time)
    # Decay into noise: the absolute floor makes it settle.
    noisy = np.exp(-t) + 0.01 * np.sin(37 * t)
    assert np.isnan(mt.settling_time(noisy, dt, rel_tol=0.001).time)
    st = mt.settling_time(noisy, dt, rel_tol=0.001, abs_tol=0.02)
    assert 3.0 < st.time < 5.0


def test_settling_time_constant_signal():
    st = mt.settling_time(np.full(10, 2.0), 0.1)
    assert st.steady == 2.0 and st.time == 0.0


@pytest.mark.parametrize('rate', [0.1, 0.7, 3.0])
def test_convergence_rate_recovers_exponential(rate):
    dt = 0.01
    t = dt * np.arange(5000)
    V = 5.0 * np.exp(-rate * t)
    assert mt.convergence_rate(V, dt) == pytest.approx(rate, rel=0.01)


def test_convergence_rate_ignores_noise_floor():
    dt, rate = 0.01, 0.8
    t = dt * np.arange(5000)
    V = np.exp(-rate * t) + 1e-4
    assert mt.convergence_rate(V, dt) == pytest.approx(rate, rel=0.02)
    assert np.isnan(mt.convergence_rate(np.zeros(10), dt))


def test_convergence_rate_bound():
    assert mt.convergence_rate_bound(2.0, 0.0) == 2.0
    assert mt.convergence_rate_bound(2.0, 1.0) == 1.0


def _w2(m1, C1, m2, C2):
    """Gaussian W2, eq. (4), via scipy.linalg.sqrtm."""
    s2 = np.real(sqrtm(C2))
    bures = np.trace(C1 + C2 - 2 * np.real(sqrtm(s2 @ C1 @ s2)))
    return np.sqrt(np.sum((m1 - m2) ** 2) + max(bures, 0.0))


def test_theorem1_bound_lower_bounds_wasserstein_lambda2():
    rng = np.random.default_rng(4)
    n, d_th, R_s, c_min, c_max = 6, 0.1, 1.5, 0.001, 0.05
    m0 = rng.uniform(0.0, 2.0, size=(n, 2))
    # Keep every edge clear of d_th.
    while np.any(mt.adjacency(m0, R_s) & (mt.pairwise_distances(m0) <= d_th + 0.05)):
        m0 = rng.uniform(0.0, 2.0, size=(n, 2))
    b = mt.theorem1_bound(m0, d_th, R_s, c_max, c_min)
    A = _ref_adjacency(m0, R_s)
    W = np.zeros((n, n))
    for i, j in itertools.product(range(n), repeat=2):
        if A[i, j]:
            W[i, j] = 1.0 / (_dist(m0[i], m0[j]) - d_th)
    assert b.lambda2_L == pytest.approx(np.sort(np.linalg.eigvalsh(mt.laplacian(W)))[1])
    assert b.delta > 0.0 and b.rate == pytest.approx(b.lambda2_L / (1 + b.delta))
    # Any covariances obeying Assumption 1 give Wasserstein weights (6) whose
    # Laplacian has lambda_2 above the bound.
    for _ in range(20):
        Cs = []
        for _ in range(n):
            a = rng.uniform(0, np.pi)
            U = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            Cs.append((U * rng.choice([c_min, c_max], size=2)) @ U.T)
        Ww = np.zeros((n, n))
        for i, j in itertools.product(range(n), repeat=2):
            if A[i, j]:
                Ww[i, j] = 1.0 / (_w2(m0[i], Cs[i], m0[j], Cs[j]) - d_th)
        assert np.sort(np.linalg.eigvalsh(mt.laplacian(Ww)))[1] >= b.rate - 1e-12
    # No covariance: Euclidean controller, delta = 0.
    b0 = mt.theorem1_bound(m0, d_th, R_s, 0.0)
    assert b0.delta == pytest.approx(0.0) and b0.rate == pytest.approx(b.lambda2_L)


def test_theorem1_bound_rejects_edge_inside_threshold():
    with pytest.raises(ValueError):
        mt.theorem1_bound([[0.0, 0.0], [0.1, 0.0]], 0.2, 1.0, 0.01)


def test_bad_shape_raises():
    with pytest.raises(ValueError):
        mt.hcost(np.zeros((3, 3)), 1.0)
