"""Sweeps: grid cells, the CSV of scores, resuming, skipped and failing cells, summaries."""
import csv
import io
import math
import os

import pytest
import yaml

from wasser_eval import sweep
from wasser_eval.score import SCORE_KEYS
from wasser_eval.sweep import Grid, read_rows, run_sweep, summarize

STEPS = 20


def tiny_grid(**changes) -> Grid:
    """2 tasks x 2 controllers x 1 noise x 1 team size x 2 seeds = 8 cells."""
    axes = dict(tasks=['rendezvous', 'formation'], controllers=['wasserstein', 'distance'],
                noises=[0.05], robots=[3], seeds=[0, 1], base=dict(steps=STEPS))
    axes.update(changes)
    return Grid(**axes)


def fake_score(overrides, run_dir=None):
    """A stand-in for a run: a score of every type a real one holds, instantly."""
    return {'task': overrides['task'], 'controller': overrides['controller'],
            'n_robots': overrides['n_robots'], 'seed': overrides['seed'],
            'noise': overrides['noise'], 'steps': overrides.get('steps', 600),
            'hcost_final': 1.5 + overrides['seed'], 'components_final': 1,
            'converged': overrides['seed'] % 2 == 0, 'settling_time_s': None,
            'convergence_rate': float('nan'), 'partial': False}


def crash_on_seed_one(overrides, run_dir=None):
    """Module level, so that a spawned worker can unpickle it."""
    if overrides['seed'] == 1:
        raise RuntimeError('boom on seed 1')
    return fake_score(overrides)


class Counter:
    """A run_cell that counts its calls (in-process sweeps only)."""

    def __init__(self, run=fake_score):
        self.keys, self.run = [], run

    def __call__(self, overrides, run_dir=None):
        self.keys.append(sweep.cell_key(overrides))
        return self.run(overrides, run_dir)


def csv_rows(path):
    with open(path, newline='') as handle:
        return list(csv.reader(handle))


def test_cells_are_ordered_keyed_and_validated():
    grid = tiny_grid()
    cells = grid.cells()
    assert len(cells) == 8
    assert [c.key for c in cells] == [c.key for c in tiny_grid().cells()]
    assert len({c.key for c in cells}) == 8
    assert cells[0].key == 'rendezvous_wasserstein_ekf_noise0.05_N3_seed0'
    assert cells[1].params['seed'] == 1 and cells[2].params['controller'] == 'distance'
    assert cells[0].overrides == dict(steps=STEPS, task='rendezvous', controller='wasserstein',
                                      belief='ekf', noise=0.05, n_robots=3, seed=0)
    with pytest.raises(ValueError, match="'seeds' axis"):
        Grid(base=dict(seed=3))
    with pytest.raises(ValueError, match='repeats'):
        Grid(seeds=[1, 1])
    with pytest.raises(ValueError, match='unknown field'):
        Grid(base=dict(stepz=3))


def test_parse_lists_and_grid_files(tmp_path):
    assert sweep.parse_list('0-3,7', int) == [0, 1, 2, 3, 7]
    assert sweep.parse_list('0.01,0.05', float) == [0.01, 0.05]
    assert sweep.parse_list('wasserstein, gps') == ['wasserstein', 'gps']
    path = tmp_path / 'grid.yaml'
    path.write_text(yaml.safe_dump({'task': 'formation', 'controllers': 'gps,distance',
                                    'noise': [0.01], 'robots': '3-4', 'seeds': '0-2',
                                    'steps': 30, 'base': {'eps': 0.1}}))
    grid = sweep.grid_from_yaml(str(path))
    assert grid == Grid(tasks=['formation'], controllers=['gps', 'distance'], noises=[0.01],
                        robots=[3, 4], seeds=[0, 1, 2], base=dict(steps=30, eps=0.1))
    assert sweep.grid_from_dict(grid.to_dict()) == grid


def test_tiny_grid_runs_in_parallel_and_writes_one_row_per_cell(tmp_path):
    grid = tiny_grid()
    rows = run_sweep(grid, str(tmp_path), workers=2, progress=False)
    table = csv_rows(tmp_path / 'sweep.csv')
    header, lines = table[0], table[1:]
    assert set(SCORE_KEYS) <= set(header) and {'key', 'wall_s'} <= set(header)
    assert sorted(line[0] for line in lines) == sorted(c.key for c in grid.cells())
    assert [r['key'] for r in rows] == [c.key for c in grid.cells()]
    assert sorted(read_rows(str(tmp_path / 'sweep.csv')), key=lambda r: r['key']) \
        == sorted(rows, key=lambda r: r['key'])
    for row in rows:
        assert row['steps'] == STEPS and row['n_robots'] == 3 and row['wall_s'] > 0
        assert isinstance(row['hcost_final'], float) and isinstance(row['collisions'], int)
    formation = [r for r in rows if r['task'] == 'formation']
    assert all(isinstance(r['formation_error_final'], float) for r in formation)
    assert yaml.safe_load((tmp_path / 'grid.yaml').read_text())['grid'] == grid.to_dict()


def test_resume_runs_only_unfinished_cells(tmp_path):
    out = str(tmp_path)
    first = Counter(sweep.run_reference_cell)
    run_sweep(tiny_grid(seeds=[0]), out, in_process=True, progress=False, run_cell=first)
    assert len(first.keys) == 4
    before = (tmp_path / 'sweep.csv').read_bytes()
    # An interrupted write leaves half a line: it is dropped, not taken for a cell.
    with open(tmp_path / 'sweep.csv', 'ab') as handle:
        handle.write(b'rendezvous_wasserstein_ekf_noise0.05_N3_seed1,rendezvous,wass')
    second = Counter(sweep.run_reference_cell)
    rows = run_sweep(tiny_grid(), out, in_process=True, progress=False, run_cell=second)
    assert sorted(second.keys) == sorted(c.key for c in tiny_grid(seeds=[1]).cells())
    after = (tmp_path / 'sweep.csv').read_bytes()
    assert after.startswith(before) and len(csv_rows(tmp_path / 'sweep.csv')) == 1 + 8
    assert len(rows) == 8
    third = Counter()
    again = run_sweep(tiny_grid(), out, in_process=True, progress=False, run_cell=third)
    assert third.keys == [] and again == rows


def test_a_folder_refuses_other_fixed_settings_or_backend(tmp_path):
    run_sweep(tiny_grid(seeds=[0]), str(tmp_path), in_process=True, progress=False,
              run_cell=fake_score)
    with pytest.raises(ValueError, match='steps: 20 there, 30 here'):
        run_sweep(tiny_grid(base=dict(steps=30)), str(tmp_path), progress=False,
                  run_cell=fake_score)
    with pytest.raises(ValueError, match="backend 'reference'"):
        run_sweep(tiny_grid(), str(tmp_path), backend='ros', progress=False,
                  run_cell=fake_score)


def test_invalid_cells_are_skipped_with_the_reason(tmp_path):
    grid = tiny_grid(tasks=['rendezvous'], controllers=['gps'], robots=[3, 400])
    stream = io.StringIO()
    rows = run_sweep(grid, str(tmp_path), in_process=True, run_cell=fake_score,
                     stream=stream)
    assert [r['n_robots'] for r in rows] == [3, 3]
    assert len(rows.skipped) == 2 and all('do not fit' in s['reason'] for s in rows.skipped)
    skipped = read_rows(str(tmp_path / 'skipped.csv'))
    assert [s['key'] for s in skipped] == [s['key'] for s in rows.skipped]
    assert skipped[0]['n_robots'] == 400 and 'n_robots' in skipped[0]['reason']
    text = stream.getvalue()
    assert 'skipped rendezvous_gps_ekf_noise0.05_N400_seed0' in text and '2/2 cells' in text


def test_read_rows_round_trips_types(tmp_path):
    grid = tiny_grid(tasks=['target'])
    rows = run_sweep(grid, str(tmp_path), in_process=True, progress=False, run_cell=fake_score)
    back = read_rows(str(tmp_path / 'sweep.csv'))
    assert len(back) == len(rows) == 4
    for row in back:
        # Every value the run scored comes back equal and of the same type.
        score = fake_score(next(c for c in grid.cells() if c.key == row['key']).overrides)
        for k, v in score.items():
            assert type(row[k]) is type(v), k
            assert row[k] == v or math.isnan(v) and math.isnan(row[k]), k
    row = next(r for r in back if r['seed'] == 0 and r['controller'] == 'wasserstein')
    assert row['noise'] == 0.05 and isinstance(row['noise'], float)
    assert row['n_robots'] == 3 and isinstance(row['n_robots'], int)
    assert row['seed'] == 0 and row['steps'] == STEPS
    assert row['converged'] is True and row['partial'] is False
    assert row['settling_time_s'] is None and row['collisions'] is None
    assert math.isnan(row['convergence_rate'])
    assert row['hcost_final'] == 1.5 and row['task'] == 'target'
    assert row['key'] == 'target_wasserstein_ekf_noise0.05_N3_seed0'


def test_summarize_gives_mean_sd_and_t_interval():
    rows = [{'g': 'a', 'x': v} for v in (1, 2, 3, 4, 5)] + [
        {'g': 'b', 'x': 2.0}, {'g': 'b', 'x': None}, {'g': 'b', 'x': float('nan')}]
    a, b = summarize(rows, by=['g'], metrics=['x'])
    sd = math.sqrt(2.5)
    assert a['g'] == 'a' and a['x_n'] == 5 and a['x_mean'] == 3.0
    assert a['x_sd'] == pytest.approx(sd)
    assert a['x_ci95'] == pytest.approx(2.776445 * sd / math.sqrt(5), rel=1e-6)
    assert b['x_n'] == 1 and b['x_mean'] == 2.0 and math.isnan(b['x_ci95'])
    big = summarize([{'x': float(i % 7)} for i in range(100)], by=[], metrics=['x'])[0]
    assert big['x_ci95'] == pytest.approx(1.984217 * big['x_sd'] / 10, rel=1e-5)
    assert summarize([{'x': True}, {'x': False}], by=[], metrics=['x'])[0]['x_mean'] == 0.5


def test_t_quantiles_match_scipy():
    stats = pytest.importorskip('scipy.stats')
    for df in range(1, 300):
        assert sweep.t_quantile_975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=1e-5)


def test_a_crashing_cell_goes_to_failures_and_is_retried(tmp_path):
    grid = tiny_grid(tasks=['rendezvous'])
    rows = run_sweep(grid, str(tmp_path), workers=2, progress=False,
                     run_cell=crash_on_seed_one)
    assert sorted(r['key'] for r in rows) == sorted(c.key for c in grid.cells()
                                                    if c.params['seed'] == 0)
    failures = read_rows(str(tmp_path / 'failures.csv'))
    assert sorted(f['key'] for f in failures) == sorted(c.key for c in grid.cells()
                                                        if c.params['seed'] == 1)
    assert all(f['error'] == 'RuntimeError: boom on seed 1' for f in failures)
    assert all('crash_on_seed_one' in f['traceback'] for f in failures)
    retry = Counter()
    rows = run_sweep(grid, str(tmp_path), in_process=True, progress=False, run_cell=retry)
    assert sorted(retry.keys) == sorted(f['key'] for f in failures) and len(rows) == 4


def test_main_runs_a_sweep_and_prints_the_summary(tmp_path, capsys):
    argv = ['--tasks', 'rendezvous', '--controllers', 'wasserstein,gps', '--noise', '0.05',
            '--robots', '3', '--seeds', '0-1', '--steps', str(STEPS), '--workers', '1',
            '--no-progress', '--out', str(tmp_path)]
    assert sweep.main(argv) == 0
    printed = capsys.readouterr().out
    assert 'hcost_final' in printed and 'collisions' in printed and '±' in printed
    assert len(read_rows(os.path.join(tmp_path, 'sweep.csv'))) == 4
    # Another fixed setting into the same folder is refused.
    assert sweep.main(argv + ['--set', 'eps=0.1']) == 2
