"""`wasser score`: tables and JSON from bags; broken bags give an error, never a traceback."""
import json
import pathlib
import shutil
import subprocess
import sys

import pytest

from wasser_sim.scenario import load_scenario
from wasser_sim.team import run_team

ROOT = pathlib.Path(__file__).resolve().parents[1]
REQUIRED = ('task', 'controller', 'n_robots', 'steps', 'dt', 'noise', 'seed', 'hcost_initial',
            'hcost_final', 'formation_error_final', 'lambda2_initial', 'lambda2_min',
            'lambda2_final', 'min_pair_distance', 'collisions', 'chance_violation_rate',
            'qp_fallbacks', 'converged', 'settling_time_s', 'convergence_rate',
            'convergence_rate_bound', 'disagreement_all_pairs_final', 'components_final',
            'ever_disconnected', 'bures_to_distance_ratio')


def wasser(*args):
    return subprocess.run([sys.executable, str(ROOT / 'scripts' / 'wasser'), *args],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp('score') / 'run'
    return run_team(load_scenario(n_robots=3, steps=80, seed=2), str(out),
                    progress=False, timeout_s=200).bag


def test_json_has_every_field(bag):
    res = wasser('score', '--json', bag)
    assert res.returncode == 0, res.stderr
    score = json.loads(res.stdout)
    missing = [k for k in REQUIRED if k not in score]
    assert not missing
    assert score['n_robots'] == 3 and score['steps'] == 80 and score['seed'] == 2
    table = wasser('score', bag)
    assert table.returncode == 0 and 'wasserstein' in table.stdout


def test_truncated_bag_is_an_error_or_partial(bag, tmp_path):
    broken = tmp_path / 'broken'
    shutil.copytree(bag, broken)
    mcap = next(broken.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    res = wasser('score', '--json', str(broken))
    assert 'Traceback' not in res.stdout + res.stderr
    score = json.loads(res.stdout)
    assert 'error' in score or score['partial'] is True


def test_foreign_or_missing_bag_is_a_clear_error(tmp_path):
    (tmp_path / 'metadata.yaml').write_text('not: a rosbag2 metadata\n')
    for target in (str(tmp_path), str(tmp_path / 'nothing-here')):
        res = wasser('score', target)
        assert res.returncode == 1
        assert 'Traceback' not in res.stderr and 'wasser score:' in res.stderr
