"""The reference runner: the default rendezvous ends safe, and runs are reproducible."""
import numpy as np

from wasser_eval.score import score_trajectory
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario


def test_default_rendezvous_ends_in_the_safe_consensus_set():
    """Issue criterion: every robot within sqrt(N) d_eff of the centroid, no pair below d_th."""
    scenario = load_scenario()
    assert scenario.n_robots == 10 and scenario.controller == 'wasserstein'
    score = score_trajectory(run_reference(scenario))
    assert score['collisions'] == 0
    assert score['min_pair_distance'] >= scenario.d_th, score
    assert score['max_distance_to_centroid_final'] <= np.sqrt(10) * score['d_eff_max']
    assert score['components_final'] == 1
    assert score['converged']


def test_same_seed_same_run_other_seed_other_run():
    a = run_reference(load_scenario(n_robots=4, steps=40, seed=5))
    b = run_reference(load_scenario(n_robots=4, steps=40, seed=5))
    c = run_reference(load_scenario(n_robots=4, steps=40, seed=6))
    assert np.array_equal(a.poses, b.poses)
    assert not np.allclose(a.poses[0], c.poses[0])
