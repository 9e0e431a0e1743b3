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
