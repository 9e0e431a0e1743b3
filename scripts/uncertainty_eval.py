#!/usr/bin/env python3
"""Issue 16: the 'uncertainty' law against Wasserstein, distance and GPS, paired by seed.

For each regime of localization (below) one resumable ``wasser sweep --backend reference
--workers 1`` runs every controller on the same seeds, so the runs of a seed share their
initial poses and noise draws.  For each metric the new law's per-seed difference to each
baseline is tested with the Wilcoxon signed-rank test (two-sided, zero differences
dropped; scipy.stats.wilcoxon) and summarised by its mean and a t-based 95 % interval.

    .venv/bin/python scripts/uncertainty_eval.py --seeds 0-19 [--out runs/uncertainty_eval]
        [--regimes ten_x,half_5x,graded_aniso,even] [--tasks rendezvous,formation]

Rerun the same command to resume; ``--report-only`` just reads the sweeps.  Prints a
markdown table (the docs/reproduction.md section).
"""
import argparse
import math
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 10
#: name -> (noise [m], extra scenario fields, description)
REGIMES = {
    'ten_x': (0.02, {'noise_scale': [10.0] + [1.0] * (N - 1)},
              'robot 0 at 10x the fix noise of the others (0.2 vs 0.02 m)'),
    'half_5x': (0.02, {'noise_scale': [5.0] * (N // 2) + [1.0] * (N - N // 2)},
                'robots 0-4 at 5x (0.1 m), robots 5-9 at 0.02 m'),
    'graded_aniso': (0.02, {'noise_scale': [round(10 ** (i / (N - 1)), 4) for i in range(N)],
                            'noise_axis_ratio': [0.2] * N,
                            'noise_orientation': [round(math.pi * i / N, 4) for i in range(N)]},
                     'scales 1..10 (geometric), ellipses 5:1 at angles pi i / N'),
    'even': (0.05, {}, "the paper's even noise (0.05 m, random ellipses)"),
}
CONTROLLERS = ('wasserstein', 'distance', 'gps', 'uncertainty')
BASELINES = CONTROLLERS[:-1]
#: (sweep.csv column, label, lower is better)
METRICS = (
    ('disagreement_all_pairs_final', 'all-pairs disagreement [m]', True),
    ('settling_time_s', 'time to converge [s]', True),
    ('path_length', 'path length [m]', True),
    ('recovery_steps_per_robot', 'recovery steps / robot', True),
    ('lambda2_min', 'min lambda_2', False),
    ('collisions', 'collisions', True),
)


def run_sweeps(out, regimes, tasks, seeds):
    for name in regimes:
        noise, extra, _ = REGIMES[name]
        cmd = [os.path.join(ROOT, 'scripts', 'wasser'), 'sweep', '--backend', 'reference',
               '--workers', '1', '--tasks', ','.join(tasks), '--controllers',
               ','.join(CONTROLLERS), '--noise', str(noise), '--robots', str(N), '--seeds',
               seeds, '--steps', '900', '--no-progress', '--out', os.path.join(out, name)]
        for key, value in extra.items():
            cmd += ['--set', f'{key}={value}']
        print('+', ' '.join(cmd), file=sys.stderr, flush=True)
        subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL)


def paired(rows, task, metric, baseline):
    """Per-seed (new law - baseline) differences of ``metric``, over seeds both finished."""
    by = {}
    for r in rows:
        if r['task'] == task and r.get(metric) is not None:
            by.setdefault(r['controller'], {})[r['seed']] = float(r[metric])
    new, old = by.get('uncertainty', {}), by.get(baseline, {})
    seeds = sorted(set(new) & set(old))
    return np.array([new[s] - old[s] for s in seeds]), seeds


def summary(diff):
    """Mean, 95 % t interval half-width and the Wilcoxon signed-rank p of paired diffs."""
    from scipy import stats
    n = len(diff)
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = float(diff.mean())
    half = (float(stats.t.ppf(0.975, n - 1) * diff.std(ddof=1) / math.sqrt(n)) if n > 1
            else math.nan)
    if not np.any(diff != 0):
        return mean, half, 1.0
    p = float(stats.wilcoxon(diff, zero_method='wilcox', alternative='two-sided').pvalue)
    return mean, half, p


def report(out, regimes, tasks):
    sys.path.insert(0, os.path.join(ROOT, 'src', 'wasser_eval'))
    from wasser_eval.sweep import read_rows
    lines = []
    for name in regimes:
        path = os.path.join(out, name, 'sweep.csv')
        if not os.path.exists(path):
            continue
        rows = read_rows(path)
        noise, _, what = REGIMES[name]
        for task in tasks:
            n_seeds = len({r['seed'] for r in rows if r['task'] == task
                           and r['controller'] == 'uncertainty'})
            lines.append(f'\n**{name}** ({what}), {task}, {n_seeds} seeds. Mean per controller; '
                         'then the new law minus each baseline: mean [95 % CI half-width] '
                         '(Wilcoxon p).\n')
            lines.append('| metric | ' + ' | '.join(CONTROLLERS) + ' | '
                         + ' | '.join(f'U - {b}' for b in BASELINES) + ' |')
            lines.append('|' + ' --- |' * (1 + len(CONTROLLERS) + len(BASELINES)))
            for metric, label, _ in METRICS:
                means = []
                for c in CONTROLLERS:
                    v = [float(r[metric]) for r in rows if r['task'] == task
                         and r['controller'] == c and r.get(metric) is not None]
                    means.append(f'{np.mean(v):.3f}' if v else '-')
                cells = []
                for b in BASELINES:
                    diff, _ = paired(rows, task, metric, b)
                    mean, half, p = summary(diff)
                    cells.append(f'{mean:+.3f} [{half:.3f}] ({p:.2g})' if len(diff) else '-')
                lines.append(f'| {label} | ' + ' | '.join(means) + ' | ' + ' | '.join(cells)
                             + ' |')
            lines.append('\n' + verdict(rows, task, even=not REGIMES[name][1]))
    return '\n'.join(lines)


#: The metrics of issue 16's "better on at least two" (lower is better for each).
WIN_METRICS = ('disagreement_all_pairs_final', 'settling_time_s', 'path_length',
               'recovery_steps_per_robot')


def verdict(rows, task, even=False):
    """Issue 16's done-when for one regime and task, as a sentence.

    Against the best baseline of each metric (by mean): a win is a lower mean with
    Wilcoxon p < 0.01; a loss is a 95 % interval of the paired difference entirely on
    the worse side.  Uneven regimes pass with at least two wins among WIN_METRICS, no
    loss and no collision; the even regime passes with no loss.
    """
    wins, losses = [], []
    collisions = sum(float(r['collisions']) for r in rows if r['task'] == task
                     and r['controller'] == 'uncertainty' and r.get('collisions') is not None)
    for metric, label, lower in METRICS:
        if metric == 'collisions':
            continue
        means = {}
        for b in BASELINES:
            v = [float(r[metric]) for r in rows if r['task'] == task and r['controller'] == b
                 and r.get(metric) is not None]
            if v:
                means[b] = np.mean(v)
        if not means:
            continue
        best = (min if lower else max)(means, key=means.get)
        diff, _ = paired(rows, task, metric, best)
        if not len(diff):
            continue
        mean, half, p = summary(diff if lower else -diff)
        if metric in WIN_METRICS and mean < 0 and p < 0.01:
            wins.append(f'{label} (vs {best}, p = {p:.2g})')
        elif math.isfinite(half) and mean - half > 0:
            losses.append(f'{label} (vs {best}: {mean:+.3f} ± {half:.3f})')
    ok = not losses and collisions == 0 and (even or len(wins) >= 2)
    need = 'no loss' if even else 'at least two wins, no loss'
    return (f'Verdict ({need}, no collision): **{"met" if ok else "not met"}**. '
            f'Wins: {"; ".join(wins) or "none"}. Losses beyond the 95 % interval: '
            f'{"; ".join(losses) or "none"}. Collisions: {collisions:.0f}.')


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--seeds', default='0-19')
    p.add_argument('--out', default=os.path.join(ROOT, 'runs', 'uncertainty_eval'))
    p.add_argument('--regimes', default=','.join(REGIMES))
    p.add_argument('--tasks', default='rendezvous,formation')
    p.add_argument('--report-only', action='store_true')
    args = p.parse_args(argv)
    regimes = [r for r in args.regimes.split(',') if r]
    unknown = [r for r in regimes if r not in REGIMES]
    if unknown:
        p.error(f'unknown regime(s) {unknown}; known: {", ".join(REGIMES)}')
    tasks = [t for t in args.tasks.split(',') if t]
    if not args.report_only:
        run_sweeps(args.out, regimes, tasks, args.seeds)
    print(report(args.out, regimes, tasks))
    return 0


if __name__ == '__main__':
    sys.exit(main())
