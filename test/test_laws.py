"""Nominal laws, eqs. (2)-(6) and (20)-(21), against a plain loop implementation."""
import math

import numpy as np
import pytest
import scipy.linalg

from wasser_agent.gaussian import w2
from wasser_agent.packing import hex_packing_radius
from wasser_agent.laws import (CONTROLLERS, TASKS, LawGains, assign_circle_slots,
                               circle_distances, circle_positions, guarded_weights,
                               nominal_control, target_attraction)

#: The paper's laws as written (the default 'spacing' law is tested below).
PAPER = LawGains(law='paper')
#: The controllers the loop references below implement ('uncertainty' has its own
#: tests, test_uncertainty_law.py).
PAPER_CONTROLLERS = ('wasserstein', 'distance', 'gps')


def random_cov(rng, n, scale=0.05):
    L = rng.normal(scale=scale, size=(n, 2, 2))
    return L @ np.swapaxes(L, -1, -2) + 1e-4 * np.eye(2)


def loop_w2(mi, Ci, mj, Cj):
    sj = scipy.linalg.sqrtm(Cj)
    bures = np.trace(Ci) + np.trace(Cj) - 2 * np.trace(scipy.linalg.sqrtm(sj @ Ci @ sj)).real
    return math.sqrt(float(np.sum((mi - mj) ** 2)) + max(bures, 0.0))


def loop_law(controller, task, mi, Ci, mj, Cj, d_th, d_des, target, g):
    """Straightforward per-neighbour implementation of the paper's laws."""
    u = np.zeros(2)
    for k in range(len(mj)):
        if controller == 'wasserstein':
            D = loop_w2(mi, Ci, mj[k], Cj[k])
        else:
            D = math.hypot(*(mi - mj[k]))
        denom = D - d_th
        w = 1.0 / denom if denom >= g.weight_floor else 1.0 / g.weight_floor
        if task == 'formation':
            u -= w * (D - d_des[k]) * (mi - mj[k]) / D
        elif controller == 'gps':
            u -= mi - mj[k]
        else:
            u -= w * (mi - mj[k])
    u *= g.k_consensus
    if task == 'target':
        a = g.k_target * (target - mi)
        n = math.hypot(*a)
        u += a if n <= g.target_speed_cap else a * g.target_speed_cap / n
    return u


@pytest.mark.parametrize('controller', CONTROLLERS)
@pytest.mark.parametrize('task', TASKS)
def test_against_loop(controller, task):
    rng = np.random.default_rng(10 * CONTROLLERS.index(controller) + TASKS.index(task))
    g = LawGains(law='paper', k_consensus=0.7, k_target=0.8, target_speed_cap=0.15)
    for _ in range(50):
        K = int(rng.integers(0, 9))
        mi = rng.uniform(-1.5, 1.5, 2)
        mj = rng.uniform(-1.5, 1.5, (K, 2))
        Ci, Cj = random_cov(rng, 1)[0], random_cov(rng, K)
        d_des = rng.uniform(0.2, 1.0, K)
        target = rng.uniform(-1.5, 1.5, 2)
        res = nominal_control(controller, task, mi, Ci, mj, Cj, gains=g, d_th=0.05,
                              d_des=d_des, target=target)
        ref = loop_law(controller, task, mi, Ci, mj, Cj, 0.05, d_des, target, g)
        np.testing.assert_allclose(res.u, ref, rtol=1e-9, atol=1e-12)
        assert res.u.shape == (2,)
        assert res.weights.shape == res.distances.shape == (K,)


def test_equal_covariances_wasserstein_equals_distance():
    rng = np.random.default_rng(1)
    K = 6
    mi, mj = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, (K, 2))
    C = random_cov(rng, 1)[0]
    Cj = np.broadcast_to(C, (K, 2, 2))
    d_des = rng.uniform(0.3, 0.8, K)
    for task in ('rendezvous', 'formation', 'target'):
        a = nominal_control('wasserstein', task, mi, C, mj, Cj, gains=PAPER, d_th=0.05,
                            d_des=d_des, target=np.zeros(2))
        b = nominal_control('distance', task, mi, C, mj, Cj, gains=PAPER, d_th=0.05,
                            d_des=d_des, target=np.zeros(2))
        assert np.array_equal(a.u, b.u)
        assert np.array_equal(a.distances, b.distances)


def test_wasserstein_distances_exceed_euclidean():
    rng = np.random.default_rng(2)
    mi, mj = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, (5, 2))
    Ci, Cj = random_cov(rng, 1)[0], random_cov(rng, 5)
    a = nominal_control('wasserstein', 'rendezvous', mi, Ci, mj, Cj, gains=PAPER, d_th=0.0)
    b = nominal_control('distance', 'rendezvous', mi, Ci, mj, Cj, gains=PAPER, d_th=0.0)
    assert np.all(a.distances >= b.distances)
    assert np.all(a.weights <= b.weights)


def test_guarded_weights_saturation():
    d_th, floor = 0.1, 1e-3
    dist = np.array([0.5, d_th + 0.5 * floor, d_th, d_th - 0.05, 0.0, d_th + floor])
    w, n = guarded_weights(dist, d_th, floor)
    assert n == 4
    assert np.all(np.isfinite(w)) and np.all(w > 0)
    assert np.all(w <= 1.0 / floor)
    np.testing.assert_allclose(w[[1, 2, 3, 4]], 1.0 / floor)
    np.testing.assert_allclose(w[0], 1.0 / 0.4)
    np.testing.assert_allclose(w[5], 1.0 / floor, rtol=1e-9)
    # A lower cap raises the effective floor.
    w, n = guarded_weights(np.array([0.5, 0.15]), d_th, floor, w_max=10.0)
    assert n == 1 and np.allclose(w, [1 / 0.4, 10.0])
    with pytest.raises(ValueError):
        guarded_weights(dist, d_th, 0.0)


def test_saturation_counted_by_nominal_control():
    mi = np.zeros(2)
    mj = np.array([[0.1005, 0.0], [0.05, 0.0], [1.0, 0.0]])
    for controller in ('distance', 'wasserstein'):
        C = np.zeros((2, 2)) if controller == 'wasserstein' else None
        Cj = np.zeros((3, 2, 2)) if controller == 'wasserstein' else None
        res = nominal_control(controller, 'rendezvous', mi, C, mj, Cj, gains=PAPER, d_th=0.1)
        assert res.n_saturated == 2
        assert np.all(np.isfinite(res.u)) and np.all(res.weights > 0)
        res = nominal_control(controller, 'formation', mi, C, mj, Cj, gains=PAPER, d_th=0.1,
                              d_des=np.full(3, 0.5))
        assert res.n_saturated == 2 and np.all(np.isfinite(res.u))
    res = nominal_control('gps', 'rendezvous', mi, None, mj, None, gains=PAPER, d_th=0.1)
    assert res.n_saturated == 0 and np.array_equal(res.weights, np.ones(3))


def test_no_neighbours_zero_consensus():
    empty, emptyC = np.zeros((0, 2)), np.zeros((0, 2, 2))
    for controller in CONTROLLERS:
        for task in ('rendezvous', 'formation'):
            res = nominal_control(controller, task, np.ones(2), np.eye(2) * 1e-3, empty,
                                  emptyC, gains=PAPER, d_th=0.1, d_des=np.zeros(0))
            assert np.array_equal(res.u, np.zeros(2)) and res.n_saturated == 0
    res = nominal_control('wasserstein', 'target', np.ones(2), np.eye(2) * 1e-3, empty,
                          emptyC, d_th=0.1, target=np.array([1.0, 2.0]),
                          gains=LawGains(law='paper', k_target=0.05))
    np.testing.assert_allclose(res.u, [0.0, 0.05])


def all_controls(controller, m, C, adj, d_th, gains=PAPER):
    u = np.zeros_like(m)
    for i in range(len(m)):
        nb = np.flatnonzero(adj[i])
        u[i] = nominal_control(controller, 'rendezvous', m[i], C[i], m[nb], C[nb],
                               gains=gains, d_th=d_th).u
    return u


@pytest.mark.parametrize('controller', CONTROLLERS)
def test_laplacian_sum_zero(controller):
    rng = np.random.default_rng(3)
    N = 8
    m = rng.uniform(-1.5, 1.5, (N, 2))
    C = random_cov(rng, N)
    adj = rng.random((N, N)) < 0.5
    adj = np.triu(adj, 1)
    adj = adj | adj.T
    u = all_controls(controller, m, C, adj, 0.02)
    np.testing.assert_allclose(u.sum(axis=0), 0.0, atol=1e-12)


def test_formation_circle_equilibrium():
    n, r = 6, 0.8
    p = circle_positions(n, r, centre=(0.3, -0.2))
    D = circle_distances(n, r)
    zero = np.zeros((n, 2, 2))
    for controller in CONTROLLERS:
        for i in range(n):
            nb = np.array([j for j in range(n) if j != i])
            res = nominal_control(controller, 'formation', p[i], zero[i], p[nb], zero[nb],
                                  gains=PAPER, d_th=0.1, d_des=D[i, nb])
            np.testing.assert_allclose(res.u, 0.0, atol=1e-12)


def test_circle_distances():
    n, r = 7, 1.3
    D = circle_distances(n, r)
    p = circle_positions(n, r)
    ref = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.testing.assert_allclose(D, ref, atol=1e-12)
    assert np.array_equal(np.diag(D), np.zeros(n)) and np.array_equal(D, D.T)


def test_formation_coincident_means_finite():
    res = nominal_control('distance', 'formation', np.zeros(2), None, np.zeros((1, 2)), None,
                          gains=PAPER, d_th=0.1, d_des=np.array([0.5]))
    assert np.all(np.isfinite(res.u))


def test_target_term_points_at_target():
    rng = np.random.default_rng(4)
    g = LawGains(law='paper', k_target=2.0, target_speed_cap=0.1)
    for _ in range(100):
        m, t = rng.uniform(-2, 2, (2, 2))
        a = target_attraction(m, t, g.k_target, g.target_speed_cap)
        e = (t - m) / np.linalg.norm(t - m)
        assert np.linalg.norm(a) <= g.target_speed_cap + 1e-15
        np.testing.assert_allclose(a / np.linalg.norm(a), e, atol=1e-12)
        res = nominal_control('gps', 'target', m, None, np.zeros((0, 2)), None, gains=g,
                              d_th=0.1, target=t)
        np.testing.assert_allclose(res.u, a)
    # Close to the target the pull is linear (uncapped).
    np.testing.assert_allclose(target_attraction([0, 0], [0.01, 0], 2.0, 0.1), [0.02, 0])


@pytest.mark.parametrize('controller', PAPER_CONTROLLERS)
def test_euler_rendezvous_converges(controller):
    rng = np.random.default_rng(5)
    N = 5
    # Connected graph: path 0-1-2-3-4 plus a chord.
    adj = np.zeros((N, N), bool)
    for i, j in ((0, 1), (1, 2), (2, 3), (3, 4), (0, 3)):
        adj[i, j] = adj[j, i] = True
    m = rng.uniform(-3.0, 3.0, (N, 2))
    # Distinct isotropic covariances keep W2 >= 0.14 m, so the Wasserstein weights
    # stay below 7 1/m and Euler with dt = 0.01 s is stable.
    C = np.array([s ** 2 * np.eye(2) for s in np.linspace(0.1, 0.5, N)])
    centroid = m.mean(axis=0)
    dt = 0.01
    V = [np.sum((m - m.mean(0)) ** 2)]
    for _ in range(1500):
        m = m + dt * all_controls(controller, m, C, adj, d_th=0.0)
        V.append(np.sum((m - m.mean(0)) ** 2))
    V = np.array(V)
    np.testing.assert_allclose(m.mean(axis=0), centroid, atol=1e-10)
    assert V[-1] < 1e-4 * V[0]
    if controller == 'distance':
        # With d_th = 0 every neighbour pulls at unit speed (w = 1/||m_i - m_j||),
        # so forward Euler chatters once spacing reaches ~dt * degree; require
        # monotone decrease above that scale only.
        V = V[:np.argmax(V < N * (3 * dt) ** 2)]
        assert len(V) > 100
    assert np.all(np.diff(V) <= 0.0)


def test_bad_names_raise():
    with pytest.raises(ValueError, match='wasserstein, distance, gps'):
        nominal_control('euclid', 'rendezvous', np.zeros(2), None, np.zeros((0, 2)), None,
                        gains=PAPER, d_th=0.1)
    with pytest.raises(ValueError, match='rendezvous, formation, target'):
        nominal_control('gps', 'flocking', np.zeros(2), None, np.zeros((0, 2)), None,
                        gains=PAPER, d_th=0.1)
    with pytest.raises(ValueError):
        nominal_control('gps', 'formation', np.zeros(2), None, np.zeros((1, 2)), None,
                        gains=PAPER, d_th=0.1)
    with pytest.raises(ValueError):
        nominal_control('gps', 'target', np.zeros(2), None, np.zeros((1, 2)), None,
                        gains=PAPER, d_th=0.1)
    with pytest.raises(ValueError):
        nominal_control('wasserstein', 'rendezvous', np.zeros(2), None, np.zeros((1, 2)),
                        None, gains=PAPER, d_th=0.1)
    with pytest.raises(ValueError):
        LawGains(law='paper', weight_floor=0.0)


# ----------------------------------------------------------------------------- 'spacing' law

SPACING = LawGains(law='spacing', k_spacing=3.0, k_target=1.5, v_max=0.2)


def loop_spacing(controller, task, mi, Ci, mj, Cj, spacing, slots, target, g):
    """Eqs. (S1), (S3) and the target drift, one neighbour at a time (no contacts)."""
    u = np.zeros(2)
    K = len(mj)
    for k in range(K):
        diff = mi - mj[k]
        e = math.hypot(*diff)
        D = float(w2(mi, Ci, mj[k:k + 1], Cj[k:k + 1])[0]) if controller == 'wasserstein' else e
        if task == 'formation':
            u += ((mj[k] - slots[1][k]) - (mi - slots[0])) / K
        elif D > spacing[k]:
            u -= (D - spacing[k]) * diff / e
    u *= g.k_spacing
    if task == 'formation' and target is not None:
        # eq. (S3'): the pinned formation; each term capped on its own.
        cap = g.target_cohesion * g.v_max
        u = u if math.hypot(*u) <= cap else u * cap / math.hypot(*u)
        pin = g.k_target * (target - (mi - slots[0]))
        n = math.hypot(*pin)
        u = u + (pin if n <= g.v_max else pin * g.v_max / n)
    if task in ('rendezvous', 'target'):
        cap = g.v_max * (g.target_cohesion if task in ('target', 'rendezvous') else 1.0)
        u = u if math.hypot(*u) <= cap else u * cap / math.hypot(*u)
        here = mi if task == 'rendezvous' else (mi + mj.sum(axis=0)) / (K + 1)
        gap = math.hypot(*(target - here))
        rest = 0.5 * hex_packing_radius(K + 1, float(np.mean(spacing))) if K else 0.0
        if gap > rest:
            drift = g.k_target * (gap - rest) * (target - here) / gap
            n = math.hypot(*drift)
            u = u + (drift if n <= g.v_max else drift * g.v_max / n)
    n = math.hypot(*u)
    return u if n <= g.v_max else u * g.v_max / n


@pytest.mark.parametrize('controller', PAPER_CONTROLLERS)
@pytest.mark.parametrize('task', TASKS)
def test_spacing_law_against_loop(controller, task):
    rng = np.random.default_rng(100 + 10 * CONTROLLERS.index(controller) + TASKS.index(task))
    n_capped = n_free = 0
    for _ in range(60):
        K = int(rng.integers(0, 7))
        mi = rng.uniform(-0.6, 0.6, 2)
        mj = mi + rng.uniform(-0.4, 0.4, (K, 2))
        mj = mj[np.linalg.norm(mj - mi, axis=1) > 0.1]
        K = len(mj)
        Ci, Cj = random_cov(rng, 1)[0], random_cov(rng, K)
        # Rest lengths below every pair distance: no neighbour touches, no rolling.
        spacing = np.linalg.norm(mj - mi, axis=1) - rng.uniform(0.03, 0.1, K)
        # Slots near the robots' current offsets, off by up to 0.01..0.3 m.
        off = rng.uniform(0.01, 0.3)
        slots = (mi + rng.uniform(-off, off, 2), mj + rng.uniform(-off, off, (K, 2)))
        target = rng.uniform(-1.0, 1.0, 2)
        if task == 'formation' and _ % 2:
            target = None           # a free formation: consensus only
        res = nominal_control(controller, task, mi, Ci, mj, Cj, gains=SPACING, d_th=0.05,
                              target=target, spacing=spacing, slots=slots)
        ref = loop_spacing(controller, task, mi, Ci, mj, Cj, spacing, slots, target, SPACING)
        np.testing.assert_allclose(res.u, ref, rtol=1e-9, atol=1e-12)
        speed = math.hypot(*res.u)
        assert speed <= SPACING.v_max + 1e-12
        n_capped += speed > SPACING.v_max - 1e-9
        n_free += 1e-6 < speed < SPACING.v_max - 1e-9
    assert n_capped and n_free   # both regimes exercised


def test_spacing_law_vanishes_at_and_inside_the_spacing():
    """A team whose pairs are all within their rest length gets no pull at all."""
    mi = np.zeros(2)
    mj = np.array([[0.2, 0.0], [0.0, 0.15], [-0.1, -0.1]])
    C = np.broadcast_to(np.eye(2) * 1e-4, (3, 2, 2))
    spacing = np.linalg.norm(mj, axis=1) + np.array([0.0, 0.01, 0.05])
    for controller in ('distance', 'gps'):
        res = nominal_control(controller, 'rendezvous', mi, C[0], mj, C, gains=SPACING,
                              d_th=0.15, spacing=spacing)
        assert np.array_equal(res.u, np.zeros(2)) and np.all(res.weights == 0.0)
    # One pair stretched by 5 cm: a pull of k * 5 cm toward that neighbour only.
    spacing[0] -= 0.05
    res = nominal_control('distance', 'rendezvous', mi, C[0], mj, C, gains=SPACING,
                          d_th=0.15, spacing=spacing)
    np.testing.assert_allclose(res.u, [SPACING.k_spacing * 0.05, 0.0], atol=1e-15)


def test_spacing_law_wasserstein_pulls_where_distance_does_not():
    """The Bures term makes W2 > ||m_i - m_j||: at one rest length only W2 is stretched."""
    mi, mj = np.zeros(2), np.array([[0.3, 0.0]])
    Ci, Cj = np.diag([1e-2, 1e-4]), np.diag([1e-4, 1e-2])[None]
    a = nominal_control('wasserstein', 'rendezvous', mi, Ci, mj, Cj, gains=SPACING, d_th=0.1,
                        spacing=0.3)
    b = nominal_control('distance', 'rendezvous', mi, Ci, mj, Cj, gains=SPACING, d_th=0.1,
                        spacing=0.3)
    assert np.array_equal(b.u, np.zeros(2)) and a.u[0] > 1e-3


def test_jammed_outlier_rolls_around_its_contacts():
    """Eq. (S2): pulled straight into two touching neighbours, an outlier gets a sideways pull;
    the same robot inside the packing radius, or with a free path, does not."""
    s = 0.2
    # Robot i far left of a packed cluster, touching two robots at +-30 degrees.
    mi = np.array([-0.4, 0.0])
    touch = mi + s * np.array([[np.cos(0.5), np.sin(0.5)], [np.cos(-0.5), np.sin(-0.5)]])
    far = np.array([[0.3, 0.0], [0.4, 0.2], [0.4, -0.2], [0.6, 0.0]])
    mj = np.vstack([touch, far])
    spacing = np.full(len(mj), s)
    res = nominal_control('distance', 'rendezvous', mi, None, mj, None, gains=SPACING,
                          d_th=0.1, spacing=spacing)
    pull = SPACING.k_spacing * -(spacing_weights_ref(mi, mj, spacing) @ (mi - mj))
    assert pull[0] > 0 and abs(pull[1]) < 1e-12          # straight into the wedge
    assert res.u[1] > 0.1 * SPACING.v_max                  # counter-clockwise detour
    # No contacts: the plain pull.
    res = nominal_control('distance', 'rendezvous', mi, None, far, None, gains=SPACING,
                          d_th=0.1, spacing=np.full(len(far), s))
    assert abs(res.u[1]) < 1e-12


def test_rendezvous_packs_in_the_disc_of_the_whole_team():
    """``team_size``: the drift's dead zone and the outlier test use the hexagonal packing
    disc of all N robots about the meeting point, not of the robots this one sees."""
    s, n = 0.2, 50
    disc = hex_packing_radius(n, s)
    meet = np.zeros(2)
    mi = np.array([0.45 * disc, 0.0])        # inside half the team's disc: no drift
    far = np.array([[0.45 * disc + 1.0, 0.5]])   # one neighbour, beyond its rest length
    spacing = np.full(1, 0.8)
    team = nominal_control('distance', 'rendezvous', mi, None, far, None, gains=SPACING,
                           d_th=0.1, target=meet, spacing=spacing, team_size=n)
    alone = nominal_control('distance', 'rendezvous', mi, None, far, None, gains=SPACING,
                            d_th=0.1, target=meet, spacing=spacing)
    springs = SPACING.k_spacing * -(spacing_weights_ref(mi, far, spacing) @ (mi - far))
    springs *= SPACING.target_cohesion * SPACING.v_max / np.linalg.norm(springs)
    np.testing.assert_allclose(team.u, springs, atol=1e-15)      # capped springs only
    assert alone.u[0] < team.u[0] - 0.05        # the local disc of 2 robots: it drifts in


def test_touching_robot_farther_out_presses_inward_along_the_contact():
    """Eq. (S2) with ``team_size``: a robot leant on from outside is pushed along the
    contact (here sideways, opening the arch); without that neighbour it is not."""
    s, n = 0.2, 50
    meet = np.zeros(2)
    mi = np.array([0.6, 0.0])
    e = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    mj = (mi + s * e)[None]                       # touching, farther from the centre
    spacing = np.full(1, s)
    res = nominal_control('distance', 'rendezvous', mi, None, mj, None, gains=SPACING,
                          d_th=0.1, target=meet, spacing=spacing, team_size=n)
    free = nominal_control('distance', 'rendezvous', mi, None, np.zeros((0, 2)), None,
                           gains=SPACING, d_th=0.1, target=meet, team_size=n)
    assert abs(free.u[1]) < 1e-12 and free.u[0] < 0
    # j's pull to the centre, the part along j -> i, added to i's own drift.
    gap_j = np.linalg.norm(mj[0])
    rest = 0.5 * hex_packing_radius(n, s)
    pull = min(SPACING.k_target * (gap_j - rest), SPACING.v_max) * -mj[0] / gap_j
    push = max(pull @ -e, 0.0) * -e
    assert push[1] < -0.01
    expected = free.u + push
    expected *= min(1.0, SPACING.v_max / np.linalg.norm(expected))
    np.testing.assert_allclose(res.u, expected, atol=1e-12)


def spacing_weights_ref(mi, mj, spacing):
    d = np.linalg.norm(mj - mi, axis=1)
    return np.maximum(d - spacing, 0.0) / d


def test_pulled_into_an_obstacle_the_robot_slides_around_it():
    """Eq. (S4): the component into a touched obstacle becomes a tangential one."""
    obstacles = np.array([[0.3, 0.0, 0.295]])   # 5 mm off: within contact_tolerance
    mi = np.zeros(2)
    res = nominal_control('distance', 'target', mi, None, np.zeros((0, 2)), None, gains=SPACING,
                          d_th=0.1, target=np.array([1.0, 0.01]), obstacles=obstacles)
    assert res.u[0] <= 1e-12 and abs(res.u[1]) > 0.1      # slides, does not push
    res = nominal_control('distance', 'target', mi, None, np.zeros((0, 2)), None, gains=SPACING,
                          d_th=0.1, target=np.array([-1.0, 0.0]), obstacles=obstacles)
    assert res.u[0] < -0.1 and abs(res.u[1]) < 1e-12     # away from it: unchanged


def test_spacing_formation_reaches_the_shape_over_a_chain():
    """Eq. (S3) is linear consensus on m_i - o_i: a path graph is enough (no rigidity)."""
    n = 6
    slots = circle_positions(n, 0.5)
    rng = np.random.default_rng(3)
    m = rng.uniform(-1, 1, (n, 2))
    g = LawGains(law='spacing', k_spacing=2.0, v_max=10.0)
    for _ in range(3000):
        u = np.zeros((n, 2))
        for i in range(n):
            nb = [j for j in (i - 1, i + 1) if 0 <= j < n]
            u[i] = nominal_control('distance', 'formation', m[i], None, m[nb], None, gains=g,
                                   d_th=0.1, slots=(slots[i], slots[nb])).u
        m = m + 0.02 * u
    err = (m - m.mean(0)) - (slots - slots.mean(0))
    assert np.abs(err).max() < 1e-6


def test_jammed_outlier_rolls_toward_the_emptier_side():
    """Eq. (S2): with more of the team on one side of its pull, a jammed outlier rolls
    the other way (two outliers side by side roll apart, not into each other)."""
    s = 0.2
    mi = np.array([-0.4, 0.0])
    touch = mi + s * np.array([[np.cos(0.5), np.sin(0.5)], [np.cos(-0.5), np.sin(-0.5)]])
    core = np.array([[0.3, 0.0], [0.4, 0.2], [0.4, -0.2], [0.6, 0.0]])
    for side in (1.0, -1.0):
        beside = mi + np.array([0.05, side * 0.3])     # another outlier on that side
        mj = np.vstack([touch, core, beside])
        res = nominal_control('distance', 'rendezvous', mi, None, mj, None, gains=SPACING,
                              d_th=0.1, spacing=np.full(len(mj), s))
        assert -side * res.u[1] > 0.1 * SPACING.v_max, (side, res.u)


def test_circle_distances_are_the_distances_of_the_slot_positions():
    rng = np.random.default_rng(0)
    slots = rng.permutation(7)
    P = circle_positions(7, 0.8, centre=(0.3, -0.2), slots=slots)
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.testing.assert_allclose(circle_distances(7, 0.8, slots), D, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(P - (0.3, -0.2), axis=1), 0.8)
    identity = circle_positions(7, 0.8, slots=range(7))
    np.testing.assert_allclose(circle_positions(7, 0.8), identity)
    with pytest.raises(ValueError, match='permutation'):
        circle_positions(3, 1.0, slots=[0, 0, 1])


def test_assign_circle_slots_is_the_cheapest_assignment_near_the_circle():
    """Robots scattered about the circle get the slots of the brute-force optimum over
    all n! assignments (summed squared distance), about a given centre and about their
    centroid; robots on the circle keep the slot they stand on."""
    import itertools
    rng = np.random.default_rng(4)
    n, radius = 6, 1.0
    for trial in range(20):
        ang = rng.uniform(0, 2 * np.pi, n)
        r = radius * rng.uniform(0.6, 1.3, n)
        centre = rng.uniform(-1, 1, 2) if trial % 2 else None
        P = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
        P = P + (centre if centre is not None else 0.0)
        c = P.mean(axis=0) if centre is None else centre
        ring = circle_positions(n, radius, centre=c)

        def cost(slots):
            return float(((P - ring[list(slots)]) ** 2).sum())
        best = min(itertools.permutations(range(n)), key=cost)
        got = assign_circle_slots(P, radius, centre)
        assert sorted(got) == list(range(n))
        assert cost(got) == pytest.approx(cost(best), rel=1e-12, abs=1e-12), trial
    slots = rng.permutation(n)
    on_circle = circle_positions(n, radius, centre=(1.0, 2.0), slots=slots)
    assert assign_circle_slots(on_circle, radius) == tuple(slots)


def test_pinned_formation_reaches_its_slots_about_the_centre_without_any_edge():
    """Eq. (S3'): with a centre every robot converges to centre + o_i on its own."""
    n, centre = 5, np.array([0.4, -0.3])
    slots = circle_positions(n, 0.5)
    rng = np.random.default_rng(1)
    m = rng.uniform(-1, 1, (n, 2))
    for _ in range(2000):
        u = np.array([nominal_control('distance', 'formation', m[i], None, np.zeros((0, 2)),
                                      None, gains=SPACING, d_th=0.1, target=centre,
                                      slots=(slots[i], slots[:0])).u for i in range(n)])
        assert np.all(np.linalg.norm(u, axis=1) <= SPACING.v_max + 1e-12)
        m = m + 0.033 * u
    np.testing.assert_allclose(m, centre + slots, atol=1e-6)
