#!/usr/bin/env python3
"""Acceptance figures of the control core: run the sweeps, write the table in docs/robustness.md.

    .venv/bin/python scripts/core_report.py [--run] [--workers 2]

With ``--run`` it first runs (or resumes) every sweep below with ``wasser sweep``
(reference runner, results in ``runs/core/``); without, it only summarises the
sweeps already there.  The table replaces the section between the ``core-v2``
markers of docs/robustness.md (scripts/robustness.py keeps that section).

Per cell: runs, runs with a collision (true distance below collision_distance),
the largest fraction of neighbouring pair-steps below d_th = 0.15 m and below the
enforced threshold, converged (score's task-aware criterion), one component at the
end, recovery steps as a fraction of robot-steps (mean and largest run), and for
targets the mean time to reach the target.
"""
import argparse
import csv
import math
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / 'runs' / 'core'
DOC = ROOT / 'docs' / 'robustness.md'
BEGIN, END = '<!-- core-v2 -->', '<!-- /core-v2 -->'
OBSTACLES = '[[0.0, 0.3, 0.15], [0.6, -0.2, 0.12]]'
BIG = 'arena=[-3.2, 3.2, -2.0, 2.0]'
#: Neighbours on a formation's circle are at least this far apart [m]: twice the
#: spacing the filter enforces once the beliefs have settled (0.192 m at noise 0.05,
#: 0.200 m at 0.15, N = 10 runs), the issue's "2 d_eff".
FORMATION_CHORD = 0.4
#: Room beyond the formation's circle on every side of its square arena [m].
FORMATION_PAD = 0.7


def formation_settings(n: int) -> str:
    """``--set`` arguments of an N-robot pinned formation: the circle of chord
    FORMATION_CHORD about (0, 0), in a square arena that holds it.

    At N = 50 that circle (3.19 m) does not fit the (-3.2, 3.2, -2, 2) arena of the
    other tasks, so formations get their own arena.
    """
    radius = FORMATION_CHORD / (2.0 * math.sin(math.pi / n))
    a = round(radius + FORMATION_PAD, 2)
    return (f'--set formation_radius={radius:.4f} --set "formation_centre=[0.0, 0.0]" '
            f'--set "arena=[{-a}, {a}, {-a}, {a}]"')


def sweeps(seeds_50: str, seeds_100: str) -> tuple:
    """(folder, wasser sweep arguments) of every acceptance cell.

    The issue asks for noise 0.05 and 0.15, with 0.1 where the team does not fit the
    arena at 0.15 (N = 100 in the (-3.2, 3.2, -2, 2) arena holds at most 84 robots at
    the Assumption 2 spacing of noise 0.15).
    """
    return (
        ('n10', '--tasks rendezvous,formation --noise 0.05,0.15 --robots 10 --seeds 0-19 '
                '--steps 900'),
        ('n10_target', f'--tasks target --noise 0.05,0.15 --robots 10 --seeds 0-19 '
                       f'--steps 900 --set "obstacles={OBSTACLES}"'),
        # A large rendezvous settles late (its outliers roll round the team): at N = 50,
        # 1200 steps left seed 1 at 1.35 packing radii, 1800 at 1.17.
        ('n50', f'--tasks rendezvous --noise 0.05,0.15 --robots 50 --seeds {seeds_50} '
                f'--steps 1800 --set "{BIG}"'),
        ('n50_target', f'--tasks target --noise 0.05,0.15 --robots 50 --seeds {seeds_50} '
                       f'--steps 1200 --set "{BIG}"'),
        ('n50_formation', f'--tasks formation --noise 0.05,0.15 --robots 50 '
                          f'--seeds {seeds_50} --steps 1500 {formation_settings(50)}'),
        # At N = 100 the outliers need longer still: seeds 0 and 1 ended 1.00 and 1.02
        # times the bound at 1800 steps, 0.96 and 0.92 at 3600.
        ('n100', f'--tasks rendezvous --noise 0.05,0.1 --robots 100 '
                 f'--seeds {seeds_100} --steps 3600 --set "{BIG}"'),
        ('n100_target', f'--tasks target --noise 0.05,0.1 --robots 100 '
                        f'--seeds {seeds_100} --steps 1200 --set "{BIG}"'),
        ('n100_formation', f'--tasks formation --noise 0.05,0.1 --robots 100 '
                           f'--seeds {seeds_100} --steps 2400 {formation_settings(100)}'),
    )


#: The issue's seeds: 20 per cell, 10 at N = 100.
SWEEPS = sweeps('0-19', '0-9')


def run(workers: int, cells: tuple) -> None:
    import shlex
    for folder, args in cells:
        cmd = ([str(ROOT / 'scripts' / 'wasser'), 'sweep', '--backend', 'reference',
                '--workers', str(workers), '--out', str(OUT / folder)] + shlex.split(args))
        print('core_report:', ' '.join(cmd[1:]), file=sys.stderr)
        subprocess.run(cmd, check=True)


def _f(row, key):
    value = row.get(key, '')
    return float(value) if value not in ('', 'None', 'nan') else math.nan


def table() -> list:
    lines = ['| task | N | noise | runs | runs with a collision | max share < d_th | '
             'max share < enforced | converged | one component | recovery (mean / max) | '
             'time to target [s] |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    for folder in dict.fromkeys(f for f, _ in SWEEPS):
        path = OUT / folder / 'sweep.csv'
        if not path.exists():
            continue
        with open(path) as handle:
            rows = list(csv.DictReader(handle))
        cells = sorted({(r['task'], int(r['n_robots']), float(r['noise'])) for r in rows})
        for task, n, noise in cells:
            sel = [r for r in rows if (r['task'], int(r['n_robots']), float(r['noise']))
                   == (task, n, noise)]
            k = len(sel)
            collided = sum(int(float(r['collisions'])) > 0 for r in sel)
            share = max(_f(r, 'chance_violation_rate') for r in sel)
            share_e = max(_f(r, 'chance_violation_rate_enforced') for r in sel)
            conv = sum(r['converged'] == 'True' for r in sel)
            one = sum(int(float(r['components_final'])) == 1 for r in sel)
            rec = [_f(r, 'recovery_fraction') for r in sel]
            times = [_f(r, 'target_time_s') for r in sel if task == 'target']
            reached = [t for t in times if not math.isnan(t)]
            t_txt = (f'{sum(reached) / len(reached):.1f} ({len(reached)}/{k})' if reached
                     else ('never' if task == 'target' else ''))
            lines.append(
                f'| {task} | {n} | {noise:g} | {k} | {collided} | {share:.2e} | {share_e:.2e} | '
                f'{conv}/{k} ({100 * conv / k:.0f}%) | {one}/{k} | '
                f'{100 * sum(rec) / k:.2f}% / {100 * max(rec):.2f}% | {t_txt} |')
    return lines


def write(lines: list) -> None:
    section = [BEGIN, '## Control core v2: acceptance figures', '',
               'Generated by `.venv/bin/python scripts/core_report.py --run` (resumable; raw '
               'results in `runs/core/`). Reference runner, default law (`spacing`), '
               'Wasserstein controller, EKF beliefs; N = 10 in the default arena (the target '
               'among the default obstacles), N = 50 and 100 in (-3.2, 3.2, -2, 2) (target in '
               'the open arena). Formations at N = 50 and 100 are pinned at (0, 0) on the '
               f'circle whose neighbours are {FORMATION_CHORD} m (twice the enforced spacing) '
               'apart, 3.19 m and 6.37 m, in a square arena reaching '
               f'{FORMATION_PAD} m beyond it (the circle does not fit the other arena). '
               '"share < d_th": fraction of '
               'neighbouring pair-steps with a true distance below 0.15 m (eps = 0.05); '
               '"enforced": below d_th plus the derived buffer. Recovery: robot-steps on '
               'which a barrier was negative (docs/safety.md). Steps of 0.033 s: 900 at '
               'N = 10; rendezvous 1800 at N = 50 and 3600 at N = 100 (its outliers roll '
               'round the packed team for minutes), target 1200, formation 1500 and 2400.',
               ''] + lines + ['', END]
    text = DOC.read_text() if DOC.exists() else '# Robustness and safety figures\n'
    if BEGIN in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1] if END in rest else ''
        text = head + '\n'.join(section) + tail
    else:
        text = text.rstrip('\n') + '\n\n' + '\n'.join(section) + '\n'
    DOC.write_text(text)
    print(f'core_report: wrote {DOC}', file=sys.stderr)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--run', action='store_true', help='run or resume the sweeps first')
    parser.add_argument('--workers', type=int, default=2)
    parser.add_argument('--seeds-50', default='0-19', metavar='SEEDS',
                        help='seeds of the N = 50 cells (default: 0-19, the issue\'s 20)')
    parser.add_argument('--seeds-100', default='0-9', metavar='SEEDS',
                        help='seeds of the N = 100 cells (default: 0-9, the issue\'s 10)')
    parser.add_argument('--only', metavar='FOLDER[,FOLDER]',
                        help='run only these sweeps, e.g. n10,n10_target')
    args = parser.parse_args()
    if args.run:
        cells = sweeps(args.seeds_50, args.seeds_100)
        if args.only:
            wanted = set(args.only.split(','))
            unknown = wanted - {f for f, _ in cells}
            if unknown:
                parser.error(f'--only: unknown sweep(s) {sorted(unknown)}; '
                             f'known: {[f for f, _ in cells]}')
            cells = tuple(c for c in cells if c[0] in wanted)
        run(args.workers, cells)
    write(table())


if __name__ == '__main__':
    main()
