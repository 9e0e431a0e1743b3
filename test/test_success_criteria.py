"""Task-aware success criteria of a score: each one false on a bad run, true on a good one.

Runs are synthetic :class:`RunData` (positions placed by hand), so every verdict is
checked against geometry computed here, independently of the controllers.
"""
import math

import numpy as np
import pytest
from scipy.stats import norm

from wasser_eval import metrics as M
from wasser_eval import score as S
from wasser_eval.run_data import RunData

DT = 0.033
STEPS = 20
ARENA = (-1.6, 1.6, -1.0, 1.0)
BIG_ARENA = (-3.2, 3.2, -2.0, 2.0)
FINAL_STD = 0.005       # belief std at the end of a run [m]


def scenario(task='rendezvous', n=10, **changes):
    """A scenario dict with every field score_run reads (explicit buffer, not derived)."""
    s = dict(task=task, controller='wasserstein', n_robots=n, steps=STEPS, dt=DT,
             noise=0.05, seed=0, belief='ekf', formation_radius=0.5, target=[1.2, 0.6],
             sensing_range=1.2, d_th=0.15, eps=0.05, safety_buffer=0.03, c_min=1e-6,
             c_max=0.01, k_consensus=1.0, collision_distance=0.11, process_noise=0.001,
             cbf_gain=4.0, barrier_sigmas=3.0, omega_max=3.6)
    s.update(changes)
    return s


def make_run(P, s, std=FINAL_STD, std0=0.05):
    """RunData from true positions (T+1, N, 2) or one (N, 2) held still for STEPS steps.

    Belief std shrinks from ``std0`` (the first fix) to ``std`` (the last step).
    """
    P = np.asarray(P, float)
    if P.ndim == 2:
        P = np.repeat(P[None], STEPS + 1, axis=0)
    T, n = P.shape[0] - 1, P.shape[1]
    poses = np.concatenate([P, np.zeros((T + 1, n, 1))], axis=-1)
    sd = np.linspace(std0, std, T)
    covs = (sd ** 2)[:, None, None, None] * np.eye(2) * np.ones((T, n, 1, 1))
    means = P[:-1].copy()
    zeros = np.zeros((T, n, 2))
    return RunData(dict(s, n_robots=n, steps=T), poses, means, covs, means.copy(),
                   covs.copy(), zeros, zeros.copy(), np.zeros((T, n), bool),
                   np.full((T, n), np.nan))


def moving(P0, P1, hold=5):
    """Straight-line trajectory from P0 to P1 in STEPS - hold steps, then ``hold`` at P1."""
    a = np.clip(np.arange(STEPS + 1) / (STEPS - hold), 0.0, 1.0)[:, None, None]
    return (1.0 - a) * np.asarray(P0, float) + a * np.asarray(P1, float)


def spacing_of(s, std=FINAL_STD):
    """Eq. (8) between two beliefs of std ``std``, kappa from the normal quantile."""
    return S.enforced_threshold(s) + norm.ppf(1.0 - s['eps']) * math.sqrt(2.0) * std


def hex_cluster(n, spacing, centre=(0.0, 0.0)):
    """The n points of a triangular lattice of ``spacing`` nearest a lattice point."""
    k = int(math.ceil(math.sqrt(n))) + 2
    pts = np.array([(i + 0.5 * j, j * math.sqrt(3) / 2)
                    for i in range(-k, k + 1) for j in range(-k, k + 1)])
    pts = pts[np.argsort(np.hypot(*pts.T), kind='stable')[:n]] * spacing
    return pts - pts.mean(0) + np.asarray(centre, float)


def random_team(n, arena, rng, sep=0.32, reach=1.08, margin=0.1):
    """Random connected team in the arena: each robot within ``reach`` of one placed
    before and at least ``sep`` from all (the rule of the simulator's placement)."""
    lo = np.array([arena[0] + margin, arena[2] + margin])
    hi = np.array([arena[1] - margin, arena[3] - margin])
    pts = [rng.uniform(lo, hi)]
    while len(pts) < n:
        cand = rng.uniform(lo, hi)
        d = np.linalg.norm(np.asarray(pts) - cand, axis=1)
        if sep <= d.min() <= reach:
            pts.append(cand)
    return np.asarray(pts)


def arena_lattice(arena, a, margin=0.1):
    """Triangular lattice of spacing ``a`` filling the arena (the dense placement)."""
    rows = np.arange(arena[2] + margin, arena[3] - margin + 1e-12, a * math.sqrt(3) / 2)
    return np.array([(x, y) for r, y in enumerate(rows)
                     for x in np.arange(arena[0] + margin + (a / 2 if r % 2 else 0.0),
                                        arena[1] - margin + 1e-12, a)])


def circle(n, radius, centre=(0.0, 0.0)):
    ang = 2.0 * np.pi * np.arange(n) / n
    return np.asarray(centre) + radius * np.column_stack([np.cos(ang), np.sin(ang)])


# --- hex_packing_radius -------------------------------------------------------------------


@pytest.mark.parametrize('n, unit', [(1, 0.0), (2, 0.5), (3, 1 / math.sqrt(3)),
                                     (4, math.sqrt(3) / 2), (7, 1.0), (19, 2.0)])
def test_hex_packing_radius_small_teams(n, unit):
    assert M.hex_packing_radius(n, 0.2) == pytest.approx(0.2 * unit, abs=1e-12)


@pytest.mark.parametrize('n', [50, 100, 300, 500])
def test_hex_packing_radius_approaches_the_area_estimate(n):
    estimate = 0.2 * math.sqrt(n * math.sqrt(3) / (2 * math.pi))
    assert M.hex_packing_radius(n, 0.2) == pytest.approx(estimate, rel=0.1)


def test_hex_packing_radius_holds_n_lattice_points_and_grows():
    radii = [M.hex_packing_radius(n, 1.0) for n in range(1, 80)]
    assert all(b >= a for a, b in zip(radii, radii[1:]))
    assert M.hex_packing_radius(12, 0.3) == pytest.approx(0.3 * M.hex_packing_radius(12, 1.0))
    # Independent check: the disc about a lattice point, an edge midpoint or a triangle
    # centroid that holds n points of a brute-force lattice has exactly this radius.
    pts = hex_cluster(400, 1.0)
    pts -= pts[np.argmin(np.hypot(*pts.T))]
    centres = [(0.0, 0.0), (0.5, 0.0), (0.5, math.sqrt(3) / 6)]
    for n, r in enumerate(radii[:40], start=1):
        best = min(np.sort(np.hypot(*(pts - c).T))[n - 1] for c in centres)
        assert r == pytest.approx(best, abs=1e-9)
    with pytest.raises(ValueError):
        M.hex_packing_radius(0, 1.0)


# --- the enforced threshold and spacing ---------------------------------------------------


def test_enforced_threshold_follows_the_agents_buffer_and_lookahead():
    """A derived buffer (safety_buffer < 0) and the look-ahead points are what the agents use."""
    from wasser_agent.agent_core import AgentConfig
    s = scenario(safety_buffer=-1.0, unicycle_mapping='lookahead', lookahead=0.01)
    agent = AgentConfig(safety_buffer=-1.0, unicycle_mapping='lookahead', lookahead=0.01)
    assert S.enforced_threshold(s) == pytest.approx(0.15 + agent.buffer, abs=1e-15)
    assert agent.buffer > 0.0
    covs = np.full((3, 2, 2), np.nan)
    # The filter holds points 2 l apart more than the robots need (docs/safety.md).
    assert S.enforced_spacing(s, covs) == pytest.approx(agent.safety_params().d_th, abs=1e-15)


def test_enforced_threshold_and_spacing():
    s = scenario()
    # An explicit buffer is added to d_th as it is.
    assert S.enforced_threshold(s) == pytest.approx(0.15 + 0.03)
    covs = np.array([np.eye(2) * 0.01 ** 2, np.diag([1e-6, 4e-4]), np.full((2, 2), np.nan)])
    # Largest finite lambda_max is 4e-4 (std 0.02 m); the NaN robot is ignored.
    assert S.enforced_spacing(s, covs) == pytest.approx(
        0.18 + norm.ppf(0.95) * math.sqrt(2 * 4e-4))
    assert S.enforced_spacing(s, np.full((3, 2, 2), np.nan)) == pytest.approx(0.18)
    assert S.enforced_spacing(s, covs[:1]) < S.enforced_spacing(s, covs)
    run = make_run(hex_cluster(10, 0.2), s)
    score = S.score_run(run)
    assert score['enforced_spacing'] == pytest.approx(spacing_of(s))
    # d_eff_max is still over the whole run, where the first beliefs were widest.
    assert score['d_eff_max'] == pytest.approx(spacing_of(s, std=0.05))
    assert score['d_eff_max'] == pytest.approx(S.largest_margin(s, run.covs))


def test_score_has_exactly_the_score_keys():
    for task in ('rendezvous', 'formation', 'target'):
        score = S.score_run(make_run(hex_cluster(6, 0.2), scenario(task)))
        assert set(score) == set(S.SCORE_KEYS), task
    assert len(set(S.SCORE_KEYS)) == len(S.SCORE_KEYS)


# --- rendezvous ---------------------------------------------------------------------------


def test_packed_hex_cluster_at_the_enforced_spacing_has_converged():
    s = scenario()
    rng = np.random.default_rng(0)
    start = random_team(10, ARENA, rng)
    packed = hex_cluster(10, spacing_of(s), centre=(0.3, -0.2))
    packed = packed + rng.normal(0.0, 0.002, packed.shape)
    score = S.score_run(make_run(moving(start, packed), s))
    assert score['packing_radius'] == pytest.approx(M.hex_packing_radius(10, spacing_of(s)))
    assert score['max_distance_to_centroid_final'] <= S.PACKING_SLACK * score['packing_radius']
    assert score['components_final'] == 1 and score['converged'] is True


def test_a_team_that_never_moved_has_not_converged():
    rng = np.random.default_rng(1)
    start = random_team(10, ARENA, rng)
    for task in ('rendezvous', 'formation', 'target'):
        score = S.score_run(make_run(start, scenario(task)))
        assert score['components_final'] == 1
        assert score['converged'] is False, task
    score = S.score_run(make_run(start, scenario()))
    assert score['max_distance_to_centroid_final'] > 2 * S.PACKING_SLACK * score[
        'packing_radius']


def test_split_team_has_not_converged():
    s = scenario()
    half = hex_cluster(5, spacing_of(s))
    far = np.vstack([half + [-1.5, 0.0], half + [1.5, 0.0]])
    score = S.score_run(make_run(far, s))
    assert score['components_final'] == 2 and score['converged'] is False
    # In range of each other (one component), but two lumps are not a rendezvous.
    near = np.vstack([half + [-0.5, 0.0], half + [0.5, 0.0]])
    score = S.score_run(make_run(near, s))
    assert score['components_final'] == 1 and score['converged'] is False


@pytest.mark.parametrize('arena', [ARENA, BIG_ARENA])
def test_fifty_robots_where_they_start_have_not_converged(arena):
    """The old bug: ``spread <= sqrt(N) d_eff`` held at step 0 for large teams."""
    s = scenario(n=50, arena=list(arena))
    rng = np.random.default_rng(2)
    if arena == ARENA:
        # Too dense for random placement: the simulator's lattice fills the arena.
        start = arena_lattice(arena, 1.1 * 0.316)
        assert len(start) >= 50
        start = start[np.argsort(np.hypot(*start.T), kind='stable')[:50]]
        start = start + rng.uniform(-0.01, 0.01, start.shape)
    else:
        start = random_team(50, arena, rng)
    score = S.score_run(make_run(start, s))
    assert score['converged'] is False
    if arena == ARENA:
        old = score['max_distance_to_centroid_final'] <= math.sqrt(50) * score['d_eff_max']
        assert old and score['components_final'] == 1


def test_one_robot_is_a_rendezvous():
    score = S.score_run(make_run([[0.2, 0.1]], scenario(n=1)))
    assert score['packing_radius'] == 0.0 and score['converged'] is True


# --- formation ----------------------------------------------------------------------------


def test_robots_on_the_circle_have_converged():
    s = scenario('formation')
    rng = np.random.default_rng(3)
    start = random_team(10, ARENA, rng)
    final = circle(10, 0.5, centre=(0.2, 0.1)) + rng.normal(0.0, 0.01, (10, 2))
    score = S.score_run(make_run(moving(start, final), s))
    kappa = norm.ppf(0.95)
    assert score['formation_error_bound'] == pytest.approx(
        S.FORMATION_TOLERANCE * S.enforced_threshold(s) + kappa * math.sqrt(2) * FINAL_STD)
    assert score['formation_rms_error_final'] < score['formation_error_bound']
    assert score['converged'] is True
    # The RMS over every pair, against the chords 2 r sin(pi |i - j| / n).
    iu, ju = np.triu_indices(10, 1)
    chords = 2 * 0.5 * np.sin(np.pi * (ju - iu) / 10)
    err = np.linalg.norm(final[iu] - final[ju], axis=1) - chords
    assert score['formation_rms_error_final'] == pytest.approx(np.sqrt(np.mean(err ** 2)))


def test_formation_off_its_slots_or_out_of_range_has_not_converged():
    s = scenario('formation')
    rng = np.random.default_rng(4)
    # Every robot some 6 cm off its slot: the ring is recognisable, not the formation.
    sloppy = circle(10, 0.5) + rng.normal(0.0, 0.06, (10, 2))
    score = S.score_run(make_run(sloppy, s))
    assert score['formation_rms_error_final'] > score['formation_error_bound']
    assert score['converged'] is False
    # V_F's trap: a chain whose out-of-range pair V_F does not see scores V_F = 0.
    side = 2 * 0.5 * math.sin(math.pi / 3)
    bend = side * np.array([1 + math.cos(0.4), math.sin(0.4)])
    chain = np.array([[0.0, 0.0], [side, 0.0], bend])
    score = S.score_run(make_run(chain, scenario('formation', n=3)))
    assert np.linalg.norm(chain[2] - chain[0]) > s['sensing_range']
    assert score['formation_error_final'] == pytest.approx(0.0, abs=1e-9)
    assert score['converged'] is False


# --- target -------------------------------------------------------------------------------


def test_packed_team_at_the_target_has_converged_and_reached_it():
    s = scenario('target')
    target = np.array(s['target'])
    rng = np.random.default_rng(5)
    start = hex_cluster(10, spacing_of(s), centre=(-1.0, -0.5))
    final = hex_cluster(10, spacing_of(s), centre=target + [0.05, -0.05])
    P = moving(start, final)
    score = S.score_run(make_run(P + rng.normal(0.0, 0.001, P.shape), s))
    radius = M.hex_packing_radius(10, spacing_of(s)) + 0.5 * spacing_of(s)
    assert score['target_radius'] == pytest.approx(radius)
    dist = np.linalg.norm(P.mean(1) - target, axis=1)
    first = int(np.argmax(dist <= radius))
    assert score['target_time_s'] == pytest.approx(first * DT, abs=DT)
    assert 0.0 < score['target_time_s'] < STEPS * DT
    assert score['converged'] is True


def test_packed_team_far_from_the_target_has_not_converged():
    s = scenario('target')
    packed = hex_cluster(10, spacing_of(s), centre=(-0.3, 0.0))
    score = S.score_run(make_run(packed, s))
    assert score['components_final'] == 1
    assert score['max_distance_to_centroid_final'] <= S.PACKING_SLACK * score['packing_radius']
    assert score['target_time_s'] is None and score['converged'] is False


def test_connected_team_on_the_target_has_converged_packed_or_not():
    """The target criterion is one component with the centroid on the target; a team pressed
    out of round (a line along a wall, still connected) has reached it too."""
    s = scenario('target')
    line = np.column_stack([1.2 + 0.25 * (np.arange(10) - 4.5), np.full(10, 0.6)])
    score = S.score_run(make_run(line, s))
    assert score['components_final'] == 1
    assert score['max_distance_to_centroid_final'] > S.PACKING_SLACK * score['packing_radius']
    assert score['target_time_s'] == 0.0 and score['converged'] is True


def test_split_team_around_the_target_has_not_converged():
    s = scenario('target')
    half = hex_cluster(5, spacing_of(s))
    around = np.vstack([half + [-0.3, 0.6], half + [2.7, 0.6]])   # centroid on (1.2, 0.6)
    score = S.score_run(make_run(around, s))
    assert score['target_time_s'] == 0.0
    assert score['components_final'] == 2 and score['converged'] is False


def test_one_robot_reaches_the_target_within_half_a_spacing():
    s = scenario('target', n=1)
    score = S.score_run(make_run([[1.2 + 0.05, 0.6]], s))
    assert score['target_radius'] == pytest.approx(0.5 * spacing_of(s))
    assert score['target_time_s'] == 0.0 and score['converged'] is True
    score = S.score_run(make_run([[1.2 + 0.2, 0.6]], s))
    assert score['target_time_s'] is None and score['converged'] is False


# --- chance violations --------------------------------------------------------------------


def test_enforced_violation_rate_counts_pairs_between_the_thresholds():
    s = scenario(n=4)
    # Neighbouring pairs: (0,1) at 0.16 m (between d_th 0.15 and the enforced 0.18),
    # (2,3) at 0.10 m (below both); the others are 0.5 m or more apart.
    assert s['d_th'] < 0.16 < S.enforced_threshold(s)
    P = np.array([[0.0, 0.0], [0.16, 0.0], [0.0, 0.5], [0.10, 0.5]])
    score = S.score_run(make_run(P, s))
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    iu, ju = np.triu_indices(4, 1)
    near = D[iu, ju] <= s['sensing_range']
    assert score['chance_violation_rate'] == pytest.approx(
        np.sum(near & (D[iu, ju] < 0.15)) / near.sum())
    assert score['chance_violation_rate_enforced'] == pytest.approx(
        np.sum(near & (D[iu, ju] < S.enforced_threshold(s))) / near.sum())
    assert score['chance_violation_rate_enforced'] > score['chance_violation_rate'] > 0
