"""Tests of the figures (wasser_eval.plots): pure helpers against hand computations,
and the plotting functions writing readable files from short reference runs."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from wasser_eval import metrics as M
from wasser_eval import plots
from wasser_eval.run_data import from_trajectory
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
PANELS = ('trajectories', 'cost', 'connectivity', 'distance', 'xy')


def _run(**kw):
    kw.setdefault('n_robots', 4)
    kw.setdefault('steps', 60)
    return from_trajectory(run_reference(load_scenario(**kw)))


@pytest.fixture(scope='module')
def rendezvous_run():
    return _run(obstacles=[[0.6, -0.5, 0.1]])


def _check_files(paths, names):
    assert sorted(paths) == sorted(names)
    for p in paths:
        assert os.path.getsize(p) > 2000, p
        with open(p, 'rb') as f:
            head = f.read(8)
        assert head == PNG_MAGIC if p.endswith('.png') else head.startswith(b'%PDF'), p


# ------------------------------------------------------------------ ellipse helper

def test_chi2_2_quantile_is_5_991():
    assert plots.chi2_2_quantile(0.95) == pytest.approx(5.991, abs=1e-3)
    assert plots.chi2_2_quantile(0.95) == pytest.approx(stats.chi2.ppf(0.95, 2), rel=1e-12)


def test_ellipse_axes_of_known_covariance():
    # Eigenvalues 0.04 and 0.01 along directions rotated by 30 degrees.
    ang = math.radians(30.0)
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    C = R @ np.diag([0.04, 0.01]) @ R.T
    a, b, theta = plots.ellipse_axes(C)
    assert a == pytest.approx(math.sqrt(5.991 * 0.04), rel=1e-4)
    assert b == pytest.approx(math.sqrt(5.991 * 0.01), rel=1e-4)
    # The major axis' direction is defined up to a half turn.
    assert math.sin(theta - ang) == pytest.approx(0.0, abs=1e-12)


def test_ellipse_points_lie_on_mahalanobis_contour():
    C = np.array([[0.02, 0.006], [0.006, 0.005]])
    m = np.array([0.3, -0.2])
    pts = plots.ellipse_points(m, C, 0.95, n=50)
    d = pts - m
    q = np.einsum('ni,ij,nj->n', d, np.linalg.inv(C), d)
    np.testing.assert_allclose(q, -2.0 * math.log(0.05), rtol=1e-10)


def test_ellipse_probability_mass_by_monte_carlo():
    C = np.array([[0.03, -0.01], [-0.01, 0.02]])
    a, b, theta = plots.ellipse_axes(C)
    x = np.random.default_rng(1).multivariate_normal([0.0, 0.0], C, size=20000)
    u = np.array([math.cos(theta), math.sin(theta)])
    v = np.array([-u[1], u[0]])
    inside = (x @ u / a) ** 2 + (x @ v / b) ** 2 <= 1.0
    assert inside.mean() == pytest.approx(0.95, abs=0.01)


# ------------------------------------------------------------------ CI helper

def test_mean_ci95_hand_computation():
    # [1, 2, 3, 4]: mean 2.5, sd = sqrt(5/3), t_{0.975,3} = 3.182.
    mean, hw, n = plots.mean_ci95([1.0, 2.0, 3.0, 4.0])
    assert (mean, n) == (2.5, 4)
    assert hw == pytest.approx(3.182 * math.sqrt(5.0 / 3.0) / 2.0, rel=1e-3)


def test_mean_ci95_skips_none_and_nan():
    assert plots.mean_ci95([1.0, None, 2.0, float('nan'), 3.0, 4.0, True]) == \
        plots.mean_ci95([1.0, 2.0, 3.0, 4.0])
    assert plots.mean_ci95([5.0, None])[:1] == (5.0,) and math.isnan(plots.mean_ci95([5.0])[1])
    assert plots.mean_ci95([None, float('nan')])[2] == 0


@pytest.mark.parametrize('df', [1, 2, 5, 10, 29, 30, 31, 45, 100, 1000])
def test_t_quantile_against_scipy(df):
    assert plots.t_quantile_975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=2e-4)


# ------------------------------------------------------------------ plot_run

def test_plot_run_writes_every_panel(rendezvous_run, tmp_path):
    paths = plots.plot_run(rendezvous_run, tmp_path, prefix='rv', times=[0, 30, 59])
    _check_files(paths, [str(tmp_path / f'rv_{p}.{e}') for p in PANELS for e in ('png', 'pdf')])


def test_plot_run_rejects_a_step_outside_the_run(rendezvous_run, tmp_path):
    with pytest.raises(IndexError):
        plots.plot_run(rendezvous_run, tmp_path, times=[60])


def test_default_times():
    assert plots.default_times(150) == [0, 50, 100, 149]
    assert plots.default_times(1) == [0]


def test_formation_run_uses_v_f(tmp_path):
    run = _run(task='formation', steps=40)
    cost, label = plots.task_cost(run)
    d_des = np.array([[2.0 * 0.5 * math.sin(math.pi * abs(i - j) / 4) for j in range(4)]
                      for i in range(4)])
    np.testing.assert_allclose(cost, M.formation_error(run.positions, d_des, 1.2))
    assert 'V_F' in label
    assert plots.task_cost(_run(steps=5))[1].startswith('Hcost')
    paths = plots.plot_run(run, tmp_path, prefix='form')
    assert len(paths) == 2 * len(PANELS)


def test_plot_comparison_one_curve_per_controller(tmp_path):
    runs = {c: _run(controller=c, task='target', steps=40)
            for c in ('wasserstein', 'distance', 'gps')}
    paths = plots.plot_comparison(runs, tmp_path, prefix='cmp')
    names = ('cost', 'connectivity', 'trajectories', 'xy')
    _check_files(paths, [str(tmp_path / f'cmp_{p}.{e}') for p in names for e in ('png', 'pdf')])


# ------------------------------------------------------------------ plot_sweep

def _rows():
    rows = []
    for c, scale in (('wasserstein', 1.0), ('gps', 2.0)):
        for noise in (0.01, 0.05, 0.1):
            for seed in range(3):
                rows.append({'controller': c, 'noise': noise, 'seed': seed,
                             'hcost_final': scale * noise * (10 + seed)})
    rows.append({'controller': 'gps', 'noise': 0.05, 'seed': 9, 'hcost_final': None})
    rows.append({'controller': 'gps', 'noise': 0.05, 'seed': 8, 'hcost_final': float('nan')})
    rows.append({'controller': 'gps', 'noise': None, 'seed': 7, 'hcost_final': 1e9})
    return rows


def test_sweep_summary_skips_missing_values():
    summary = plots.sweep_summary(_rows(), 'noise', 'hcost_final')
    assert list(summary) == ['wasserstein', 'gps']
    xs = [p[0] for p in summary['gps']]
    assert xs == [0.01, 0.05, 0.1]
    x, mean, hw, n = summary['gps'][1]
    # 0.1 * [10, 11, 12]: mean 1.1, sd 0.1, t_{0.975,2} = 4.303.
    assert n == 3
    assert mean == pytest.approx(1.1)
    assert hw == pytest.approx(4.303 * 0.1 / math.sqrt(3.0), rel=1e-3)


def test_plot_sweep_writes_files(tmp_path):
    paths = plots.plot_sweep(_rows(), 'noise', 'hcost_final', str(tmp_path / 'sweep'),
                             logy=True)
    _check_files(paths, [str(tmp_path / 'sweep.png'), str(tmp_path / 'sweep.pdf')])
    empty = plots.plot_sweep([{'controller': 'gps', 'noise': 0.1, 'hcost_final': None}],
                             'noise', 'hcost_final', str(tmp_path / 'empty'))
    assert all(os.path.exists(p) for p in empty)


# ------------------------------------------------------------------ animation, imports

def test_animate_run(rendezvous_run, tmp_path):
    pytest.importorskip('PIL')
    path = plots.animate_run(rendezvous_run, tmp_path / 'run.gif', every=10)
    with open(path, 'rb') as f:
        assert f.read(6) in (b'GIF89a', b'GIF87a')


def test_headless_without_rclpy_or_pyplot():
    code = ('import sys, wasser_eval.plots; '
            'bad = [m for m in ("rclpy", "matplotlib.pyplot") if m in sys.modules]; '
            'sys.exit(1 if bad else 0)')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    env.pop('DISPLAY', None)
    assert subprocess.run([sys.executable, '-c', code], env=env, timeout=120).returncode == 0
