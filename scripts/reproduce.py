#!/usr/bin/env python3
"""Reproduce the paper's experiments and write docs/reproduction.md with its figures.

One command, resumable (finished sweep cells are never rerun):
    .venv/bin/python scripts/reproduce.py [--seeds 20] [--workers 2] [--report-only]

Experiments (reference runner, the same code the ROS agents run):
  rendezvous   N=10, noise 0.05 m, three controllers, EKF and raw (paper) beliefs (Figs. 3-4)
  noise        N=10, noise 0.01..0.1 m, three controllers (Fig. 5a)
  team_size    N=5..50, noise 0.05 m, three controllers (Fig. 5b)
  formation    circle, N=10 (Figs. 6-8)
  target       target among obstacles, N=10 (Fig. 9)
"""
import argparse
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in ('wasser_agent', 'wasser_sim', 'wasser_eval'):
    sys.path.insert(0, str(ROOT / 'src' / pkg))

from wasser_eval import sweep as S  # noqa: E402

CONTROLLERS = ('wasserstein', 'distance', 'gps')
#: docs/reproduction.md from this marker on is written by other scripts and kept.
KEEP = '<!-- sections below are kept by scripts/reproduce.py -->'
OBSTACLES = [[0.0, 0.3, 0.15], [0.6, -0.2, 0.12]]
# Cheap experiments first: the team-size sweep (N = 50) dominates the cost.
EXPERIMENTS = {
    'rendezvous': dict(tasks=['rendezvous'], noises=[0.05], robots=[10],
                       beliefs=['ekf', 'raw']),
    'formation': dict(tasks=['formation'], noises=[0.05], robots=[10]),
    'target': dict(tasks=['target'], noises=[0.05], robots=[10],
                   base={'obstacles': OBSTACLES, 'target': [1.2, 0.6]}),
    'noise': dict(tasks=['rendezvous'], noises=[0.01, 0.03, 0.05, 0.1], robots=[10]),
    'team_size': dict(tasks=['rendezvous'], noises=[0.05], robots=[5, 10, 20, 50]),
}
METRICS = ('hcost_final', 'disagreement_all_pairs_final', 'components_final',
           'ever_disconnected', 'formation_error_final', 'lambda2_min', 'lambda2_final',
           'min_pair_distance', 'collisions', 'chance_violation_rate', 'qp_fallbacks',
           'converged', 'target_time_s', 'bures_to_distance_ratio')


def run_all(seeds, steps, workers):
    rows = {}
    for name, spec in EXPERIMENTS.items():
        spec = dict(spec)
        base = dict(spec.pop('base', {}))
        base['steps'] = steps
        # The paper's experiments run the paper's laws (the default 'spacing' laws are
        # measured in docs/robustness.md, scripts/core_report.py).
        base['law'] = 'paper'
        grid = S.Grid(controllers=CONTROLLERS, seeds=list(range(seeds)), base=base, **spec)
        out = ROOT / 'runs' / 'reproduction' / name
        print(f'reproduce: {name}: {len(grid.cells())} cells', file=sys.stderr)
        rows[name] = list(S.run_sweep(grid, str(out), workers=workers))
    return rows


def fmt(entry, metric):
    mean, ci, n = entry[f'{metric}_mean'], entry[f'{metric}_ci95'], entry[f'{metric}_n']
    if n == 0 or mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return '–'
    ci_text = '' if ci is None or math.isnan(ci) else f' ± {ci:.3g}'
    return f'{mean:.3g}{ci_text}'


def table(rows, by, metrics):
    summary = S.summarize(rows, by=by, metrics=metrics)
    head = '| ' + ' | '.join(list(by) + list(metrics) + ['n']) + ' |'
    sep = '|' + '---|' * (len(by) + len(metrics) + 1)
    lines = [head, sep]
    for e in summary:
        n = max(e[f'{m}_n'] for m in metrics)
        lines.append('| ' + ' | '.join([str(e[b]) for b in by] + [fmt(e, m) for m in metrics]
                                       + [str(n)]) + ' |')
    return '\n'.join(lines), summary


def figures(rows, steps):
    from wasser_eval.plots import plot_comparison, plot_sweep
    from wasser_eval.run_data import from_trajectory
    from wasser_sim.reference import run_reference
    from wasser_sim.scenario import load_scenario
    fig = ROOT / 'docs' / 'figures'
    fig.mkdir(parents=True, exist_ok=True)
    made = {}
    for x, name in (('noise', 'noise'), ('n_robots', 'team_size')):
        for metric in ('hcost_final', 'disagreement_all_pairs_final'):
            paths = plot_sweep(rows[name], x, metric, str(fig / f'fig5_{metric}_vs_{x}'))
            made[f'{metric}_vs_{x}'] = [p for p in paths if p.endswith('.png')]
    for task, extra in (('rendezvous', {}), ('formation', {}),
                        ('target', {'obstacles': OBSTACLES, 'target': [1.2, 0.6]})):
        runs = {c: from_trajectory(run_reference(load_scenario(
            task=task, controller=c, seed=0, steps=steps, **extra))) for c in CONTROLLERS}
        paths = plot_comparison(runs, str(fig), prefix=f'{task}_seed0')
        made[task] = [p for p in paths if p.endswith('.png')]
    return made


def write_report(rows, seeds, steps, made):
    by = ['controller']
    core = ['hcost_final', 'disagreement_all_pairs_final', 'components_final',
            'ever_disconnected', 'min_pair_distance', 'collisions', 'qp_fallbacks', 'converged']
    parts = ['# Reproduction of the paper\'s experiments', '',
             'Generated by `.venv/bin/python scripts/reproduce.py` (resumable; raw results in '
             '`runs/reproduction/*/sweep.csv`). Reference runner, which the lockstep ROS '
             'system reproduces exactly. Every number is a mean ± 95% CI (t interval) over '
             f'seeds 0-{seeds - 1}; {steps} steps of 0.033 s; the paper\'s laws (`law: paper`), '
             'default scenario otherwise '
             '(`wasser_sim.scenario.Scenario`). Beside Hcost (eq. 22, which counts only pairs '
             'in sensing range and so *rewards* a team that splits) every table shows the '
             'disagreement over all pairs, the connected components at the end and whether '
             'the sensing graph ever split.', '']
    t, _ = table([r for r in rows['rendezvous'] if r['belief'] == 'ekf'], by, core)
    parts += ['## Rendezvous, N = 10, noise 0.05 m, EKF beliefs (Figs. 3-4)', '', t, '']
    t, _ = table([r for r in rows['rendezvous'] if r['belief'] == 'raw'], by, core)
    parts += ['## Rendezvous, raw beliefs (the paper\'s setting: belief = the fix)', '', t, '']
    t, _ = table(rows['rendezvous'], ['belief', 'controller'], ['bures_to_distance_ratio'])
    parts += ['### How much the Bures term changes the distances', '',
              'Mean of (W2 - ||m_i - m_j||) / ||m_i - m_j|| over neighbouring pairs and steps:',
              '', t, '']
    t, noise_summary = table(rows['noise'], ['noise', 'controller'],
                             ['hcost_final', 'disagreement_all_pairs_final', 'components_final',
                              'min_pair_distance', 'collisions'])
    parts += ['## Noise sweep, N = 10 (Fig. 5a)', '', t, '']
    parts += [f'![{p}](figures/{pathlib.Path(p).name})' for p in
              made.get('hcost_final_vs_noise', []) + made.get(
                  'disagreement_all_pairs_final_vs_noise', [])] + ['']
    t, size_summary = table(rows['team_size'], ['n_robots', 'controller'],
                            ['hcost_final', 'disagreement_all_pairs_final', 'components_final',
                             'min_pair_distance', 'collisions'])
    parts += ['## Team-size sweep, noise 0.05 m (Fig. 5b)', '', t, '']
    parts += [f'![{p}](figures/{pathlib.Path(p).name})' for p in
              made.get('hcost_final_vs_n_robots', []) + made.get(
                  'disagreement_all_pairs_final_vs_n_robots', [])] + ['']
    t, _ = table(rows['formation'], by, ['formation_error_final', 'lambda2_min',
                                         'lambda2_final', 'components_final',
                                         'min_pair_distance', 'collisions', 'converged'])
    parts += ['## Circle formation, radius 0.5 m, N = 10 (Figs. 6-8)', '', t, '']
    parts += [f'![{p}](figures/{pathlib.Path(p).name})' for p in made.get('formation', [])]
    t, _ = table(rows['target'], by, ['target_time_s', 'hcost_final', 'components_final',
                                      'min_pair_distance', 'collisions', 'qp_fallbacks'])
    parts += ['', '## Target among obstacles, N = 10 (Fig. 9)', '',
              'target_time_s: first time the team centroid is within the formation radius '
              '(0.5 m) of the target; runs that never get there are left out of the mean '
              '(its n says how many did).', '', t, '']
    parts += [f'![{p}](figures/{pathlib.Path(p).name})' for p in made.get('target', [])]
    parts += ['', '## Rendezvous, seed 0, per controller', '']
    parts += [f'![{p}](figures/{pathlib.Path(p).name})' for p in made.get('rendezvous', [])]
    parts += ['', '## Where our numbers agree with the paper, and where they do not', '',
              verdict(rows, noise_summary, size_summary), '']
    (ROOT / 'docs').mkdir(exist_ok=True)
    doc = ROOT / 'docs' / 'reproduction.md'
    # Sections other scripts write (e.g. scripts/uncertainty_eval.py) follow KEEP and
    # are carried over as they are.
    if doc.exists() and KEEP in doc.read_text():
        parts += ['', KEEP + doc.read_text().split(KEEP, 1)[1].rstrip('\n'), '']
    doc.write_text('\n'.join(parts))


def verdict(rows, noise_summary, size_summary):
    """Plain statements computed from the numbers (no wording decided in advance)."""
    out = []

    def mean_of(summary, key, value, controller, metric):
        for e in summary:
            if e[key] == value and e['controller'] == controller:
                return e[f'{metric}_mean']
        return float('nan')
    top = max(e['noise'] for e in noise_summary)
    for metric in ('hcost_final', 'disagreement_all_pairs_final'):
        vals = {c: mean_of(noise_summary, 'noise', top, c, metric) for c in CONTROLLERS}
        best = min(vals, key=lambda c: vals[c])
        out.append(f'- Highest noise ({top} m), {metric}: ' + ', '.join(
            f'{c} {v:.3g}' for c, v in vals.items()) + f'; lowest: **{best}**. The paper '
            'claims the Wasserstein controller is lowest at high noise: '
            + ('agrees.' if best == 'wasserstein' else 'does **not** agree here.'))
    ratio = [r['bures_to_distance_ratio'] for r in rows['rendezvous']
             if r['belief'] == 'ekf' and r['controller'] == 'wasserstein'
             and r['bures_to_distance_ratio'] is not None]
    if ratio:
        out.append(f'- With EKF beliefs the Bures term changes the pair distances by '
                   f'{100 * sum(ratio) / len(ratio):.4f}% on average, so the Wasserstein and '
                   'distance-based laws act almost identically; any difference between them '
                   'above comes from that small term.')
    splits = {c: sum(1 for r in rows['noise'] if r['controller'] == c and r['ever_disconnected'])
              for c in CONTROLLERS}
    total = {c: sum(1 for r in rows['noise'] if r['controller'] == c) for c in CONTROLLERS}
    out.append('- Sensing graph ever split (noise sweep, all runs): ' + ', '.join(
        f'{c} {splits[c]}/{total[c]}' for c in CONTROLLERS) + '. The connectivity '
        'constraint of the CBF-QP is on in every run.')
    return '\n'.join(out)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', type=int, default=20)
    parser.add_argument('--steps', type=int, default=600)
    parser.add_argument('--workers', type=int, default=None)
    parser.add_argument('--report-only', action='store_true',
                        help='write the report from the sweeps already run')
    args = parser.parse_args()
    if args.report_only:
        rows = {name: [r for r in S.read_rows(ROOT / 'runs' / 'reproduction' / name /
                                              'sweep.csv') if r['seed'] < args.seeds]
                for name in EXPERIMENTS}
    else:
        rows = run_all(args.seeds, args.steps, args.workers)
    made = figures(rows, args.steps)
    write_report(rows, args.seeds, args.steps, made)
    print(f'reproduce: wrote {ROOT / "docs" / "reproduction.md"}', file=sys.stderr)


if __name__ == '__main__':
    main()
