"""Configuration errors: one clear message naming the field, exit 2, no process started."""
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

CASES = {
    'bad_yaml': ('n_robots: [3, 4\n', '<file>'),
    'unknown_controller': ('controller: pid\n', 'controller'),
    'negative_range': ('sensing_range: -1.0\n', 'sensing_range'),
    'assumption_2': ('n_robots: 2\ninitial_poses: [[0, 0, 0], [0.1, 0, 0]]\n', 'initial_poses'),
    'too_many_robots': ('n_robots: 300\n', 'n_robots'),
    'typo': ('nosie: 0.1\n', 'nosie'),
    'wrong_type': ('steps: many\n', 'steps'),
}


@pytest.mark.parametrize('name', sorted(CASES))
def test_bad_scenario_is_refused_before_anything_starts(name, tmp_path):
    text, field = CASES[name]
    scenario = tmp_path / 'scenario.yaml'
    scenario.write_text(text)
    out = tmp_path / 'run'
    res = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'wasser'), 'run',
                          str(scenario), '--out', str(out)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and repr(field) in lines[0], res.stderr
    assert 'Traceback' not in res.stderr
    assert not (out / 'logs').exists(), 'a process was started'


def test_the_belief_relay_is_refused_outside_lockstep(tmp_path):
    out = tmp_path / 'run'
    res = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'wasser'), 'run',
                          '--mode', 'realtime', '--belief-relay', '--out', str(out)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    assert '--belief-relay' in res.stderr and 'Traceback' not in res.stderr
    assert not (out / 'logs').exists(), 'a process was started'
