"""Communication faults: Wasserstein rendezvous with 20% belief loss and 100 ms delay."""
import pathlib
import re

from wasser_eval.score import score_bag
from wasser_sim.scenario import load_scenario
from wasser_sim.team import run_team


def test_rendezvous_converges_safely_with_loss_and_delay(tmp_path):
    # Lost and late beliefs slow the packing down: 700 steps (450 suffice without faults).
    scenario = load_scenario(n_robots=4, steps=700, seed=1)
    result = run_team(scenario, str(tmp_path / 'run'), mode='realtime', progress=False,
                      timeout_s=300, agent_params={'belief_loss': 0.2, 'belief_delay': 0.1})
    # The faults were really injected: each agent reports what it dropped.
    for i in range(4):
        log = (pathlib.Path(result.out_dir) / 'logs' / f'robot_{i}.log').read_text()
        dropped = int(re.search(r'(\d+) beliefs dropped by fault injection', log).group(1))
        assert dropped > 100, log[-500:]
    score = score_bag(result.bag)
    assert not score['partial']
    assert score['collisions'] == 0
    assert score['min_pair_distance'] >= scenario.collision_distance
    assert score['converged'], score
    assert score['components_final'] == 1


def test_robots_that_never_hear_each_other_stop_short_by_range(tmp_path):
    """Every belief lost: each robot knows the others only by their detected ranges.
    Sent to one target, they stop short of each other (the range cap) instead of
    meeting on it."""
    scenario = load_scenario(n_robots=4, steps=300, seed=2, task='target')
    result = run_team(scenario, str(tmp_path / 'run'), mode='realtime', progress=False,
                      timeout_s=300, agent_params={'belief_loss': 1.0})
    capped = 0
    for i in range(4):
        log = (pathlib.Path(result.out_dir) / 'logs' / f'robot_{i}.log').read_text()
        capped += int(re.search(r'(\d+) steps near robots never heard from',
                                log).group(1))
        assert 'detected but never heard from' in log, log[-500:]
    assert capped > 100
    score = score_bag(result.bag)
    assert not score['partial']
    assert score['collisions'] == 0
    assert score['min_pair_distance'] >= scenario.collision_distance
