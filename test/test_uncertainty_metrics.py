"""Path length and recovery steps per robot (issue 16): checked against independent
computations, and shown large where they must be large and small where small."""
import math

import numpy as np
import pytest

from wasser_eval import metrics as M
from wasser_eval.run_data import from_trajectory
from wasser_eval.score import SCORE_KEYS, score_run
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario
from wasser_eval.sweep import COLUMNS


def test_path_length_against_a_loop():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(30, 4, 2))
    total = 0.0
    for k in range(29):
        for i in range(4):
            total += math.hypot(*(P[k + 1, i] - P[k, i]))
    assert M.path_length(P) == pytest.approx(total, rel=1e-12)
    # A square of side 1 walked once: 4 m.
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], float)[:, None, :]
    assert M.path_length(sq) == pytest.approx(4.0)


def test_commanded_path_length_and_recoveries_against_loops():
    rng = np.random.default_rng(2)
    u = rng.normal(size=(12, 3, 2))
    assert M.commanded_path_length(u, 0.5) == pytest.approx(
        sum(math.hypot(*u[k, i]) * 0.5 for k in range(12) for i in range(3)))
    rec = rng.uniform(size=(50, 3)) < 0.3
    assert M.recovery_steps_per_robot(rec).tolist() == [
        sum(bool(rec[k, i]) for k in range(50)) for i in range(3)]


def test_score_and_sweep_carry_the_new_keys():
    new = ('path_length', 'path_length_true', 'recovery_steps_per_robot', 'recovery_steps_max')
    assert set(new) <= set(SCORE_KEYS) and set(new) <= set(COLUMNS)


@pytest.fixture(scope='module')
def runs():
    base = dict(n_robots=3, steps=120)
    moving = run_reference(load_scenario(None, **base))
    # Robots placed far apart with the springs, the drift and the filter's
    # connectivity off: nobody has a reason to move.
    still = run_reference(load_scenario(
        None, initial_poses=[[-1.0, 0.0, 0.0], [0.0, 0.5, 0.0], [1.0, 0.0, 0.0]],
        k_spacing=0.0, k_target=0.0, connectivity=False, **base))
    return moving, still


def test_path_length_is_large_for_a_rendezvous_and_small_at_rest(runs):
    moving, still = (score_run(from_trajectory(t)) for t in runs)
    # A rendezvous from a random start drives metres; a team with no reason to move
    # only drifts with the process noise (1 mm per step and axis: ~1.25 mm a step).
    assert moving['path_length'] > 0.5
    assert still['path_length'] < 1e-9
    assert 3 * 120 * 0.0008 < still['path_length_true'] < 3 * 120 * 0.002
    assert moving['path_length_true'] > moving['path_length'] * 0.9


def test_recovery_steps_count_the_robots_filter_recoveries():
    # Robot 0 starts 2 cm from the arena's side, inside the filter's 0.1 m boundary
    # margin: its wall barrier is negative and it must recover, alone.
    s = load_scenario(None, n_robots=2, steps=60,
                      initial_poses=[[1.58, 0.0, math.pi], [1.0, 0.0, 0.0]])
    score = score_run(from_trajectory(run_reference(s)))
    assert score['recovery_steps_max'] >= 1
    assert score['recovery_steps_per_robot'] == pytest.approx(score['recovery_fraction'] * 60)
    assert score['recovery_steps_per_robot'] == pytest.approx(score['recovery_steps_max'] / 2)
    calm = score_run(from_trajectory(run_reference(s.replace(
        initial_poses=[[1.2, 0.0, math.pi], [0.6, 0.0, 0.0]]))))
    assert calm['recovery_steps_max'] == 0 and calm['recovery_steps_per_robot'] == 0.0


def _eval_script():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / 'scripts' / 'uncertainty_eval.py'
    spec = importlib.util.spec_from_file_location('uncertainty_eval', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _rows(effect, seeds=20):
    """Sweep rows: every baseline alike (seed noise), the new law off by ``effect``."""
    rng = np.random.default_rng(4)
    rows = []
    for seed in range(seeds):
        base = {'disagreement_all_pairs_final': 29 + rng.normal(0, 0.5),
                'settling_time_s': 5.4 + rng.normal(0, 0.3), 'path_length': 13 + rng.normal(0, 1),
                'recovery_steps_per_robot': 2 + abs(rng.normal(0, 1)), 'lambda2_min': 0.7,
                'collisions': 0}
        for controller in ('wasserstein', 'distance', 'gps', 'uncertainty'):
            row = dict(base, task='rendezvous', controller=controller, seed=seed)
            if controller == 'uncertainty':
                for key, delta in effect.items():
                    row[key] = base[key] + delta + rng.normal(0, 0.01)
            else:
                row = {k: (v + rng.normal(0, 0.01) if isinstance(v, float) else v)
                       for k, v in row.items()}
            rows.append(row)
    return rows


def test_the_evaluation_verdict_is_met_only_by_a_law_that_wins_without_losing():
    ue = _eval_script()
    better = {'path_length': -2.0, 'recovery_steps_per_robot': -1.0}
    assert '**met**' in ue.verdict(_rows(better), 'rendezvous')
    # One win is not enough; a loss beyond the interval fails even with two wins.
    assert '**not met**' in ue.verdict(_rows({'path_length': -2.0}), 'rendezvous')
    worse = dict(better, settling_time_s=+0.8)
    text = ue.verdict(_rows(worse), 'rendezvous')
    assert '**not met**' in text and 'time to converge' in text.split('Losses')[1]
    # The even setting asks only for no loss; a collision fails every regime.
    assert '**met**' in ue.verdict(_rows({}), 'rendezvous', even=True)
    crash = _rows(better)
    crash[3]['collisions'] = 1
    assert '**not met**' in ue.verdict(crash, 'rendezvous')
