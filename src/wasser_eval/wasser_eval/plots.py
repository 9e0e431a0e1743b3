"""Figures of a run, of a controller comparison and of a sweep (Sec. V, Figs. 2-9).

Headless by construction: every figure is a :class:`matplotlib.figure.Figure` drawn
on an Agg canvas, never a pyplot figure, so nothing needs a display, nothing changes
the global backend, and a figure is freed as soon as it is saved (no pyplot registry
to leak into).  Each figure is written as a small PNG and a vector PDF.

* :func:`plot_run`: one run's trajectories with 95 % belief ellipses (Figs. 2, 6, 9b-d),
  Hcost (eq. 22) or V_F, lambda_2 and relative connectivity (Figs. 3b, 7b), the
  smallest pair distance against ``d_th`` and ``d_eff``, and x(t), y(t) (Figs. 4, 8).
* :func:`plot_comparison`: the same panels with one curve per controller (Figs. 3, 7).
* :func:`plot_sweep`: a metric's mean and 95 % confidence band against noise or team
  size, one curve per controller (Fig. 5).
* :func:`animate_run`: an optional GIF of a run.
"""
import math
import os
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import matplotlib
import numpy as np
from matplotlib.animation import FuncAnimation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Ellipse, Rectangle

from wasser_agent.laws import circle_distances
from wasser_eval import metrics as M
from wasser_eval.score import largest_margin

#: PNG resolution [dots per inch]: small files, still readable.
PNG_DPI = 110
#: Default task target when the scenario sets none (as the scenario and score use).
DEFAULT_TARGET = (1.2, 0.6)
#: Two-sided 97.5 % quantiles of Student's t for 1..30 degrees of freedom.
_T975 = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
         2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
         2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423)
_Z975 = 1.959963984540054


# ----------------------------------------------------------------------------- pure helpers

def chi2_2_quantile(p: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom.

    Its CDF is ``1 - exp(-q / 2)``, so ``q = -2 ln(1 - p)``; 5.991 for ``p = 0.95``.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f'p must lie in (0, 1), got {p}')
    return -2.0 * math.log1p(-p)


def ellipse_axes(cov, p: float = 0.95) -> Tuple[float, float, float]:
    """Semi-axes and orientation of the ``p`` probability ellipse of a 2-D Gaussian.

    The ellipse ``(x - m)^T C^-1 (x - m) = q``, ``q`` the chi2(2) quantile of ``p``,
    has semi-axes ``sqrt(q lambda_k)`` along the eigenvectors of ``C``.

    Parameters
    ----------
    cov : array_like, shape (2, 2)
        Covariance ``C`` [m^2]; symmetrised, negative eigenvalues clipped to zero.
    p : float, optional
        Probability mass inside the ellipse.

    Returns
    -------
    tuple of float
        Major and minor semi-axes [m] and the major axis' angle from +x [rad].
    """
    C = np.asarray(cov, dtype=float)
    if C.shape != (2, 2):
        raise ValueError(f'cov must have shape (2, 2), got {C.shape}')
    w, V = np.linalg.eigh(0.5 * (C + C.T))       # ascending eigenvalues
    q = chi2_2_quantile(p)
    w = np.clip(w, 0.0, None)
    return (math.sqrt(q * w[1]), math.sqrt(q * w[0]), math.atan2(V[1, 1], V[0, 1]))


def ellipse_points(mean, cov, p: float = 0.95, n: int = 64) -> np.ndarray:
    """``n`` points on the ``p`` probability ellipse of ``N(mean, cov)``, shape (n, 2) [m]."""
    a, b, ang = ellipse_axes(cov, p)
    s = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    return np.asarray(mean, dtype=float) + np.stack([a * np.cos(s), b * np.sin(s)], -1) @ R.T


def t_quantile_975(df: int) -> float:
    """97.5 % quantile of Student's t with ``df`` degrees of freedom (two-sided 95 %).

    A table for ``df <= 30``; beyond, the Cornish-Fisher expansion about the normal
    quantile (Abramowitz and Stegun 26.7.5), within 1e-4 of the exact value there.
    """
    df = int(df)
    if df < 1:
        raise ValueError(f'df must be at least 1, got {df}')
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    g1 = (z ** 3 + z) / 4.0
    g2 = (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96.0
    g3 = (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384.0
    g4 = (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / 92160.0
    return z + g1 / df + g2 / df ** 2 + g3 / df ** 3 + g4 / df ** 4


def finite_values(values: Iterable) -> List[float]:
    """The values that are real finite numbers (None, NaN, inf, strings and bools dropped)."""
    out = []
    for v in values:
        if v is None or isinstance(v, (bool, np.bool_, str)):
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            out.append(f)
    return out


def mean_ci95(values: Iterable) -> Tuple[float, float, int]:
    """Mean and half-width of its 95 % confidence interval, ``t_{0.975,n-1} sd / sqrt(n)``.

    Non-finite and missing values are skipped first (see :func:`finite_values`).

    Returns
    -------
    tuple
        ``(mean, half_width, n)``; the mean is NaN for ``n = 0`` and the half-width
        NaN for ``n < 2``.
    """
    x = np.asarray(finite_values(values), dtype=float)
    n = x.size
    if n == 0:
        return float('nan'), float('nan'), 0
    if n == 1:
        return float(x[0]), float('nan'), 1
    sd = float(np.std(x, ddof=1))
    return float(x.mean()), t_quantile_975(n - 1) * sd / math.sqrt(n), n


def sweep_summary(rows: Sequence[dict], x: str, metric: str, group: str = 'controller'
                  ) -> Dict[object, List[Tuple[float, float, float, int]]]:
    """Per group, ``(x, mean, half_width, n)`` of ``metric`` for each value of ``x``.

    Rows whose ``x`` is missing or not finite are dropped, as are missing or non-finite
    metric values; an ``x`` left with no value is omitted.  Groups keep the order in
    which they first appear; ``x`` values are sorted.
    """
    samples: Dict[object, Dict[float, list]] = {}
    for row in rows:
        xs = finite_values([row.get(x)])
        if not xs:
            continue
        samples.setdefault(row.get(group), {}).setdefault(xs[0], []).append(row.get(metric))
    out = {}
    for g, by_x in samples.items():
        points = []
        for xv in sorted(by_x):
            mean, hw, n = mean_ci95(by_x[xv])
            if n:
                points.append((xv, mean, hw, n))
        if points:
            out[g] = points
    return out


def default_times(steps: int) -> List[int]:
    """Belief-ellipse step indices: start, 1/3, 2/3 and end of ``steps`` belief steps."""
    if steps <= 0:
        return []
    return sorted({0, steps // 3, (2 * steps) // 3, steps - 1})


def task_cost(run) -> Tuple[np.ndarray, str]:
    """The task's energy per pose step: V_F for formation (Sec. V-B), else Hcost (eq. 22).

    Returns
    -------
    tuple
        Values of shape (T+1,) [m] and an axis label.
    """
    s, P = run.scenario, run.positions
    if s['task'] == 'formation':
        d_des = circle_distances(P.shape[1], s['formation_radius'], s.get('formation_slots'))
        return M.formation_error(P, d_des, s['sensing_range']), r'$V_F$ [m]'
    return M.hcost(P, s['sensing_range']), 'Hcost [m]'


def target_point(scenario: dict) -> np.ndarray:
    """The target [m], or the default one when the scenario sets none."""
    target = scenario.get('target')
    return np.asarray(target if target is not None else DEFAULT_TARGET, dtype=float)


def run_title(scenario: dict) -> str:
    """One line naming a run: controller, task, N, noise and seed."""
    return (f"{scenario.get('controller', '?')} / {scenario.get('task', '?')} / "
            f"N={scenario.get('n_robots', '?')} / noise={scenario.get('noise', '?')} m / "
            f"seed={scenario.get('seed', '?')}")


# ---------------------------------------------------------------------------- drawing

def _figure(nrows=1, ncols=1, size=(6.4, 3.6), **kw):
    fig = Figure(figsize=size, layout='constrained')
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _save(fig, out_dir, name) -> List[str]:
    """Write ``name``.png and .pdf under ``out_dir``, release the figure, return the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for ext, kw in (('png', {'dpi': PNG_DPI}), ('pdf', {})):
        path = os.path.join(out_dir, f'{name}.{ext}')
        fig.savefig(path, **kw)
        paths.append(path)
    fig.clear()
    return paths


def _times_s(run, k):
    return run.dt * np.arange(k)


def _style(k):
    """Colour and dash of curve ``k``: dashes keep coinciding curves apart."""
    return {'color': f'C{k % 10}', 'linestyle': ('-', '--', '-.', ':')[k % 4]}


def _colors(n):
    cmap = matplotlib.colormaps['tab10' if n <= 10 else 'turbo']
    return [cmap(i if n <= 10 else i / max(n - 1, 1)) for i in range(n)]


def _draw_world(ax, scenario):
    """Arena rectangle, obstacles and (for the target task) the target."""
    xmin, xmax, ymin, ymax = (float(v) for v in scenario['arena'])
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False,
                           edgecolor='black', linewidth=1.2))
    for x, y, r in np.asarray(scenario.get('obstacles') or [], float).reshape(-1, 3):
        ax.add_patch(Circle((x, y), r, facecolor='0.6', edgecolor='0.3', alpha=0.8))
    if scenario.get('task') == 'target':
        t = target_point(scenario)
        ax.plot(t[0], t[1], marker='*', markersize=14, color='gold', markeredgecolor='k',
                linestyle='none', zorder=5)
    pad = 0.05 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')


def _ellipse(mean, cov, color, alpha, p=0.95):
    a, b, ang = ellipse_axes(cov, p)
    return Ellipse(mean, 2.0 * a, 2.0 * b, angle=math.degrees(ang), fill=False,
                   edgecolor=color, alpha=alpha, linewidth=1.0)


def _draw_trajectories(ax, run, times=None, legend=True):
    s, P = run.scenario, run.positions
    n = P.shape[1]
    colors = _colors(n)
    _draw_world(ax, s)
    for i in range(n):
        ax.plot(P[:, i, 0], P[:, i, 1], color=colors[i], linewidth=1.0)
        ax.plot(*P[0, i], marker='o', markerfacecolor='none', color=colors[i], markersize=6)
        ax.plot(*P[-1, i], marker='o', color=colors[i], markersize=6, markeredgecolor='k')
    steps = run.covs.shape[0]
    times = default_times(steps) if times is None else [int(k) for k in times]
    for rank, k in enumerate(times):
        if not 0 <= k < steps:
            raise IndexError(f'ellipse step {k} outside 0..{steps - 1}')
        alpha = 0.35 + 0.65 * (rank + 1) / len(times)
        for i in range(n):
            m, C = run.means[k, i], run.covs[k, i]
            if np.isfinite(m).all() and np.isfinite(C).all():
                ax.add_patch(_ellipse(m, C, colors[i], alpha))
    if legend:
        handles = [Line2D([], [], marker='o', markerfacecolor='none', color='k',
                          linestyle='none', label='start'),
                   Line2D([], [], marker='o', color='k', linestyle='none', label='final'),
                   Line2D([], [], color='k', linewidth=1.0, label='95% belief ellipse')]
        if s.get('task') == 'target':
            handles.append(Line2D([], [], marker='*', color='gold', markeredgecolor='k',
                                  linestyle='none', markersize=10, label='target'))
        ax.legend(handles=handles, loc='lower left', fontsize=7, framealpha=0.8)
    return times


def _robot_legend(ax, n):
    if n <= 10:
        ax.legend([f'robot {i}' for i in range(n)], fontsize=6, ncol=min(n, 5),
                  loc='best', framealpha=0.8)


# ------------------------------------------------------------------------------- plots

def plot_run(run, out_dir, prefix: str = 'run', times: Optional[Sequence[int]] = None
             ) -> List[str]:
    """Every figure of one run, as PNG and PDF files named ``<prefix>_<panel>``.

    Panels: ``trajectories`` (arena, obstacles, target, start and final positions and
    95 % belief ellipses at the belief steps ``times``, default start, 1/3, 2/3 and
    end); ``cost`` (Hcost, eq. 22, or V_F for formation, plus the centroid's distance
    to the target for the target task, Fig. 9a); ``connectivity`` (lambda_2 and its
    change from the initial graph, Fig. 7b); ``distance`` (smallest true pair distance
    against ``d_th`` and the largest CBF margin ``d_eff``); ``xy`` (x(t) and y(t) per
    robot, Figs. 4 and 8).

    Parameters
    ----------
    run : wasser_eval.run_data.RunData
        The run.
    out_dir : str or path
        Folder to write into (created if missing).
    prefix : str, optional
        File name prefix.
    times : sequence of int, optional
        Belief step indices (0..T-1) at which to draw ellipses.

    Returns
    -------
    list of str
        The written paths.
    """
    s, P = run.scenario, run.positions
    n = P.shape[1]
    t = _times_s(run, P.shape[0])
    title = run_title(s)
    R_s = s['sensing_range']
    paths = []

    fig, ax = _figure(size=(6.4, 4.6))
    used = _draw_trajectories(ax[0, 0], run, times)
    ax[0, 0].set_title(f'{title}\nellipses at t = '
                       + ', '.join(f'{k * run.dt:.1f}' for k in used) + ' s', fontsize=9)
    paths += _save(fig, out_dir, f'{prefix}_trajectories')

    cost, label = task_cost(run)
    target = s.get('task') == 'target'
    fig, ax = _figure(2 if target else 1, 1, size=(6.4, 5.0 if target else 3.4), sharex=True)
    ax[0, 0].plot(t, cost, color='C0')
    ax[0, 0].set_ylabel(label)
    ax[0, 0].set_title(title, fontsize=9)
    if target:
        dist = np.linalg.norm(P.mean(axis=1) - target_point(s), axis=1)
        ax[1, 0].plot(t, dist, color='C1')
        ax[1, 0].axhline(s['formation_radius'], color='k', linestyle='--', linewidth=0.8,
                         label='reached (formation radius)')
        ax[1, 0].set_ylabel('centroid to target [m]')
        ax[1, 0].legend(fontsize=7)
    ax[-1, 0].set_xlabel('t [s]')
    paths += _save(fig, out_dir, f'{prefix}_cost')

    fig, ax = _figure(2, 1, size=(6.4, 4.6), sharex=True)
    ax[0, 0].plot(t, M.algebraic_connectivity(P, R_s), color='C2')
    ax[0, 0].set_ylabel(r'$\lambda_2(L)$')
    ax[0, 0].set_title(title, fontsize=9)
    ax[1, 0].plot(t, M.relative_connectivity(P, R_s), color='C3')
    ax[1, 0].axhline(0.0, color='k', linewidth=0.6)
    ax[1, 0].set_ylabel(r'$\lambda_2(t) - \lambda_2(0)$')
    ax[1, 0].set_xlabel('t [s]')
    paths += _save(fig, out_dir, f'{prefix}_connectivity')

    fig, ax = _figure(size=(6.4, 3.4))
    a = ax[0, 0]
    a.plot(t, M.min_pair_distance(P).per_step, color='C0', label='min true pair distance')
    a.axhline(s['d_th'], color='C3', linestyle='--', label=r'$d_{th}$')
    a.axhline(largest_margin(s, run.covs), color='C1', linestyle=':',
              label=r'$d_{eff}$ (largest margin)')
    if 'collision_distance' in s:
        a.axhline(s['collision_distance'], color='k', linestyle='-.', linewidth=0.8,
                  label='collision distance')
    a.set_ylim(bottom=0.0)
    a.set_xlabel('t [s]')
    a.set_ylabel('distance [m]')
    a.set_title(title, fontsize=9)
    a.legend(fontsize=7)
    paths += _save(fig, out_dir, f'{prefix}_distance')

    fig, ax = _figure(2, 1, size=(6.4, 4.6), sharex=True)
    colors = _colors(n)
    for i in range(n):
        ax[0, 0].plot(t, P[:, i, 0], color=colors[i], linewidth=1.0)
        ax[1, 0].plot(t, P[:, i, 1], color=colors[i], linewidth=1.0)
    ax[0, 0].set_ylabel('x [m]')
    ax[1, 0].set_ylabel('y [m]')
    ax[1, 0].set_xlabel('t [s]')
    ax[0, 0].set_title(title, fontsize=9)
    _robot_legend(ax[0, 0], n)
    paths += _save(fig, out_dir, f'{prefix}_xy')
    return paths


def _comparison_title(runs):
    s = next(iter(runs.values())).scenario
    return (f"{s.get('task', '?')} / N={s.get('n_robots', '?')} / "
            f"noise={s.get('noise', '?')} m / seed={s.get('seed', '?')}")


def plot_comparison(runs: Dict[str, object], out_dir, prefix: str = 'compare') -> List[str]:
    """Metric panels with one curve per run, e.g. per controller (Figs. 3, 4, 6-9).

    Figures ``<prefix>_cost`` (Hcost or V_F over time, plus the centroid's distance
    to the target for the target task), ``<prefix>_connectivity`` (lambda_2 and its
    change from the initial graph), ``<prefix>_trajectories`` (one arena per run) and
    ``<prefix>_xy`` (x(t), y(t) per robot, one column per run), each as PNG and PDF.

    Parameters
    ----------
    runs : dict of str to RunData
        Curve label (e.g. the controller) to run.
    out_dir : str or path
        Folder to write into.
    prefix : str, optional
        File name prefix.

    Returns
    -------
    list of str
        The written paths.
    """
    if not runs:
        raise ValueError('no runs to compare')
    title = _comparison_title(runs)
    items = list(runs.items())
    paths = []

    costs = {label: task_cost(run) for label, run in items}
    ylabels = {lab for _, lab in costs.values()}
    target = all(run.scenario.get('task') == 'target' for _, run in items)
    fig, ax = _figure(2 if target else 1, 1, size=(6.4, 5.0 if target else 3.4), sharex=True)
    for k, (label, run) in enumerate(items):
        t = _times_s(run, run.positions.shape[0])
        ax[0, 0].plot(t, costs[label][0], label=label, **_style(k))
        if target:
            dist = np.linalg.norm(run.positions.mean(axis=1) - target_point(run.scenario),
                                  axis=1)
            ax[1, 0].plot(t, dist, label=label, **_style(k))
    ax[0, 0].set_ylabel(ylabels.pop() if len(ylabels) == 1 else 'Hcost / $V_F$ [m]')
    ax[0, 0].set_title(title, fontsize=9)
    ax[0, 0].legend(fontsize=7)
    if target:
        ax[1, 0].set_ylabel('centroid to target [m]')
    ax[-1, 0].set_xlabel('t [s]')
    paths += _save(fig, out_dir, f'{prefix}_cost')

    fig, ax = _figure(2, 1, size=(6.4, 4.6), sharex=True)
    for k, (label, run) in enumerate(items):
        P, R_s = run.positions, run.scenario['sensing_range']
        t = _times_s(run, P.shape[0])
        ax[0, 0].plot(t, M.algebraic_connectivity(P, R_s), label=label, **_style(k))
        ax[1, 0].plot(t, M.relative_connectivity(P, R_s), label=label, **_style(k))
    ax[0, 0].set_ylabel(r'$\lambda_2(L)$')
    ax[0, 0].set_title(title, fontsize=9)
    ax[0, 0].legend(fontsize=7)
    ax[1, 0].axhline(0.0, color='k', linewidth=0.6)
    ax[1, 0].set_ylabel(r'$\lambda_2(t) - \lambda_2(0)$')
    ax[1, 0].set_xlabel('t [s]')
    paths += _save(fig, out_dir, f'{prefix}_connectivity')

    k = len(items)
    fig, ax = _figure(1, k, size=(3.6 * k, 3.0))
    for c, (label, run) in enumerate(items):
        _draw_trajectories(ax[0, c], run, legend=(c == 0))
        ax[0, c].set_title(label, fontsize=9)
    fig.suptitle(title, fontsize=9)
    paths += _save(fig, out_dir, f'{prefix}_trajectories')

    fig, ax = _figure(2, k, size=(3.4 * k, 4.4), sharex=True, sharey='row')
    for c, (label, run) in enumerate(items):
        P = run.positions
        t = _times_s(run, P.shape[0])
        colors = _colors(P.shape[1])
        for i in range(P.shape[1]):
            ax[0, c].plot(t, P[:, i, 0], color=colors[i], linewidth=1.0)
            ax[1, c].plot(t, P[:, i, 1], color=colors[i], linewidth=1.0)
        ax[0, c].set_title(label, fontsize=9)
        ax[1, c].set_xlabel('t [s]')
    ax[0, 0].set_ylabel('x [m]')
    ax[1, 0].set_ylabel('y [m]')
    fig.suptitle(title, fontsize=9)
    paths += _save(fig, out_dir, f'{prefix}_xy')
    return paths


def plot_sweep(rows: Sequence[dict], x: str, metric: str, out_path_base: str,
               group: str = 'controller', logy: bool = False) -> List[str]:
    """Mean of ``metric`` against ``x`` with a 95 % confidence band, per group (Fig. 5).

    The band is ``mean +/- t_{0.975,n-1} sd / sqrt(n)`` over the rows (seeds) sharing
    a group and an ``x`` value (:func:`mean_ci95`); missing and NaN values are
    skipped, and an ``x`` with a single value is drawn without a band.

    Parameters
    ----------
    rows : sequence of dict
        Score rows (see :data:`wasser_eval.score.SCORE_KEYS`).
    x : str
        Row key on the horizontal axis, e.g. ``'noise'`` or ``'n_robots'``.
    metric : str
        Row key to average, e.g. ``'hcost_final'``.
    out_path_base : str
        Output path without extension; ``.png`` and ``.pdf`` are written.
    group : str, optional
        Row key that makes one curve per value.
    logy : bool, optional
        Logarithmic vertical axis.

    Returns
    -------
    list of str
        The written paths.
    """
    summary = sweep_summary(rows, x, metric, group)
    fig, ax = _figure(size=(5.6, 3.6))
    a = ax[0, 0]
    for k, (g, points) in enumerate(summary.items()):
        xs, mean, hw, _ = (np.array(v, dtype=float) for v in zip(*points))
        a.plot(xs, mean, marker='o', label=str(g), **_style(k))
        band = np.isfinite(hw)
        if band.any():
            a.fill_between(xs, np.where(band, mean - hw, mean), np.where(band, mean + hw, mean),
                           color=_style(k)['color'], alpha=0.2, linewidth=0)
    if summary:
        a.legend(fontsize=7, title=group, title_fontsize=7)
    else:
        a.text(0.5, 0.5, 'no finite values', ha='center', va='center', transform=a.transAxes)
    if logy and summary:
        a.set_yscale('log')
    a.set_xlabel(x)
    a.set_ylabel(metric)
    counts = sorted({p[3] for pts in summary.values() for p in pts})
    if not counts:
        n_text = 'n=0'
    elif len(counts) == 1:
        n_text = f'n={counts[0]}'
    else:
        n_text = f'n={counts[0]}..{counts[-1]}'
    a.set_title(f'{metric} vs {x}: mean and 95% CI ({n_text} per point)', fontsize=9)
    folder, name = os.path.split(os.fspath(out_path_base))
    return _save(fig, folder or '.', name)


def animate_run(run, path, every: int = 5, fps: int = 15) -> Optional[str]:
    """Write a GIF of the run, one frame every ``every`` steps, with 95 % belief ellipses.

    Returns
    -------
    str or None
        ``path``, or None when Pillow is not installed (nothing is written).
    """
    try:
        from matplotlib.animation import PillowWriter
        import PIL  # noqa: F401  (PillowWriter needs it only when saving)
    except ImportError:
        return None
    every = max(1, int(every))
    s, P = run.scenario, run.positions
    n = P.shape[1]
    colors = _colors(n)
    frames = list(range(0, P.shape[0], every))
    if frames[-1] != P.shape[0] - 1:
        frames.append(P.shape[0] - 1)
    fig, ax = _figure(size=(5.2, 3.6))
    a = ax[0, 0]
    _draw_world(a, s)
    title = run_title(s)
    trails = [a.plot([], [], color=colors[i], linewidth=1.0)[0] for i in range(n)]
    dots = [a.plot([], [], marker='o', color=colors[i], markeredgecolor='k')[0]
            for i in range(n)]
    ellipses = [a.add_patch(Ellipse((0.0, 0.0), 0.0, 0.0, fill=False, edgecolor=colors[i]))
                for i in range(n)]

    def draw(k):
        # Pose k follows belief step k - 1, the estimate the robot moved on.
        b = min(max(k - 1, 0), run.covs.shape[0] - 1)
        for i in range(n):
            trails[i].set_data(P[:k + 1, i, 0], P[:k + 1, i, 1])
            dots[i].set_data([P[k, i, 0]], [P[k, i, 1]])
            m, C = run.means[b, i], run.covs[b, i]
            ok = np.isfinite(m).all() and np.isfinite(C).all()
            ellipses[i].set_visible(bool(ok))
            if ok:
                ax_a, ax_b, ang = ellipse_axes(C)
                ellipses[i].set_center(m)
                ellipses[i].set_width(2.0 * ax_a)
                ellipses[i].set_height(2.0 * ax_b)
                ellipses[i].set_angle(math.degrees(ang))
        a.set_title(f'{title}\nt = {k * run.dt:.2f} s', fontsize=8)
        return trails + dots + ellipses

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    folder = os.path.dirname(os.fspath(path))
    if folder:
        os.makedirs(folder, exist_ok=True)
    anim.save(os.fspath(path), writer=PillowWriter(fps=fps), dpi=80)
    fig.clear()
    return os.fspath(path)
