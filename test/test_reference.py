"""The reference runner: the default rendezvous ends safe, and runs are reproducible."""
import numpy as np

from wasser_eval.score import score_trajectory
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario


def test_default_rendezvous_ends_packed_and_safe():
    """The default run: one component packed within 1.25 hexagonal packing radii, no pair
    below d_th, and the filter's recovery on under 2% of robot-steps."""
    scenario = load_scenario()
    assert scenario.n_robots == 10 and scenario.controller == 'wasserstein'
    traj = run_reference(scenario)
    score = score_trajectory(traj)
    assert score['collisions'] == 0
    assert score['min_pair_distance'] >= scenario.d_th, score
    assert score['components_final'] == 1
    assert score['max_distance_to_centroid_final'] <= 1.25 * score['packing_radius']
    assert score['converged']
    assert score['recovery_fraction'] <= 0.02
    # What reaches the robots: while the team closes in (the first third), the filter
    # passes most of the nominal, where the paper's law had 0.2% of it applied.
    k = scenario.steps // 3
    nominal = np.linalg.norm(traj.u_nom[:k], axis=-1)
    applied = np.linalg.norm(traj.u[:k], axis=-1)
    assert np.median(applied / np.maximum(nominal, 1e-9)) >= 0.5


def test_same_seed_same_run_other_seed_other_run():
    a = run_reference(load_scenario(n_robots=4, steps=40, seed=5))
    b = run_reference(load_scenario(n_robots=4, steps=40, seed=5))
    c = run_reference(load_scenario(n_robots=4, steps=40, seed=6))
    assert np.array_equal(a.poses, b.poses)
    assert not np.allclose(a.poses[0], c.poses[0])


def test_meeting_points_agree_on_the_degree_weighted_centroid_over_a_path_graph():
    """Eq. (S5): equal-neighbour averaging over a chain of robots that stay put agrees on
    the centroid of the first means weighted by 1 + degree (the stationary distribution
    of the averaging's random walk), computed here independently."""
    from wasser_agent.agent_core import AgentCore, NeighborBelief
    from wasser_sim.scenario import agent_config
    n = 5
    # Gains 0: the robots stay put, so the estimates must settle on the weighted centroid.
    config = agent_config(load_scenario(n_robots=n, arena=(-3.2, 3.2, -2.0, 2.0),
                                        k_spacing=0.0, k_target=0.0))
    agents = [AgentCore(i, config) for i in range(n)]
    fixes = np.column_stack([np.arange(n) * 0.9 - 1.8, 0.1 * np.arange(n) ** 2])
    R = 1e-4 * np.eye(2)
    chain = [[j for j in (i - 1, i + 1) if 0 <= j < n] for i in range(n)]
    for step in range(200):
        beliefs = [a.on_fix(fixes[i], R, 0.0, 1e-3) for i, a in enumerate(agents)]
        meet = np.array([b.meeting for b in beliefs])
        if step == 0:
            first = np.array([b.mean for b in beliefs])
            spread0 = np.abs(meet - first.mean(0)).max()
        for i, a in enumerate(agents):
            a.decide([NeighborBelief(j, beliefs[j].mean, beliefs[j].cov, beliefs[j].fix,
                                     beliefs[j].fix_cov, beliefs[j].heading, beliefs[j].meeting)
                      for j in chain[i]])
    weights = np.array([1.0 + len(c) for c in chain])
    expected = weights @ first / weights.sum()
    assert spread0 > 1.0                       # it starts at each robot's own mean
    np.testing.assert_allclose(meet, np.broadcast_to(expected, meet.shape), atol=1e-6)
