#!/usr/bin/env python3
"""Safety figures under faults and high noise; writes docs/robustness.md.

    .venv/bin/python scripts/robustness.py [--seeds 200] [--workers 2] [--skip-ros]

1. >= 200 seeded runs at the highest noise of the sweeps (0.1 m), CBF-QP on and off:
   true-position collisions, pair-steps below d_th, QP fallbacks.
2. The empirical rate of ||p_i - p_j|| < d_th over neighbouring pairs against eps.
3. Faults through the ROS system: 20% belief loss with 100 ms delay; an agent killed
   mid-run. (Killed recorder and killed simulator: see the tests named in the report.)
Resumable: finished runs are kept under runs/robustness/.
"""
import argparse
import os
import pathlib
import sys
import threading

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in ('wasser_agent', 'wasser_sim', 'wasser_eval'):
    sys.path.insert(0, str(ROOT / 'src' / pkg))
sys.path.insert(0, str(ROOT / 'scripts'))

from reproduce import table  # noqa: E402
from wasser_eval import sweep as S  # noqa: E402

NOISE = 0.1
OUT = ROOT / 'runs' / 'robustness'


def safety_on_off(seeds, steps, workers):
    rows = []
    for safety in (True, False):
        grid = S.Grid(controllers=['wasserstein'], noises=[NOISE], robots=[10],
                      seeds=list(range(seeds)), base={'steps': steps, 'safety': safety})
        got = S.run_sweep(grid, str(OUT / f'safety_{"on" if safety else "off"}'),
                          workers=workers)
        rows += [dict(r, cbf_qp='on' if safety else 'off') for r in got]
    return rows


def eps_sweep(seeds, steps, workers):
    rows = []
    for eps in (0.01, 0.05, 0.2):
        grid = S.Grid(controllers=['wasserstein'], noises=[NOISE], robots=[10],
                      seeds=list(range(seeds)), base={'steps': steps, 'eps': eps})
        got = S.run_sweep(grid, str(OUT / f'eps_{eps}'), workers=workers)
        rows += [dict(r, eps=eps) for r in got]
    return rows


def ros_faults():
    """Run the two ROS fault scenarios; return (name, outcome) lines."""
    import shutil
    import signal
    import time
    from wasser_eval.bag import read_bag
    from wasser_eval.score import score_bag
    from wasser_sim.scenario import load_scenario
    from wasser_sim.team import run_team
    lines = []
    out = OUT / 'ros_comm'
    shutil.rmtree(out, ignore_errors=True)
    r = run_team(load_scenario(n_robots=4, steps=450, seed=1), str(out), mode='realtime',
                 progress=False, agent_params={'belief_loss': 0.2, 'belief_delay': 0.1})
    s = score_bag(r.bag)
    lines.append(('20% belief loss + 100 ms delay, 4 robots, real time',
                  f"converged {s['converged']}, collisions {s['collisions']}, closest pair "
                  f"{s['min_pair_distance']:.3f} m, fallbacks {s['qp_fallbacks']}"))
    out = OUT / 'ros_kill'
    shutil.rmtree(out, ignore_errors=True)

    def killer():
        log = out / 'logs' / 'simulator.log'
        while True:
            if log.exists() and b'step 100/' in log.read_bytes():
                break
            time.sleep(0.05)
        for pid in os.listdir('/proc'):
            try:
                cmd = open(f'/proc/{pid}/cmdline', 'rb').read().split(b'\0')
            except OSError:
                continue
            if b'__ns:=/robot_2' in cmd and any(str(out).encode() in c for c in cmd):
                os.kill(int(pid), signal.SIGKILL)
    threading.Thread(target=killer, daemon=True).start()
    r = run_team(load_scenario(n_robots=4, steps=400, seed=1), str(out), progress=False,
                 command_timeout=3.0, tolerate_agent_faults=True,
                 agent_params={'neighbor_timeout': 1.0})
    s = score_bag(r.bag)
    events = [m.msg.data for m in read_bag(r.bag).topic_messages('/wasser/events')]
    lines.append(('robot_2 agent SIGKILLed at step 100, lockstep',
                  f"fault reported: {'; '.join(r.faults)}; simulator events: "
                  f"{len(events)} (first: {events[0] if events else '-'}); bag complete "
                  f"(partial {s['partial']}), collisions {s['collisions']}, closest pair "
                  f"{s['min_pair_distance']:.3f} m"))
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', type=int, default=200)
    parser.add_argument('--eps-seeds', type=int, default=50)
    parser.add_argument('--steps', type=int, default=300)
    parser.add_argument('--workers', type=int, default=None)
    parser.add_argument('--skip-ros', action='store_true')
    args = parser.parse_args()
    onoff = safety_on_off(args.seeds, args.steps, args.workers)
    eps_rows = eps_sweep(args.eps_seeds, args.steps, args.workers)
    faults = [] if args.skip_ros else ros_faults()
    metrics = ['collisions', 'min_pair_distance', 'chance_violation_rate', 'qp_fallbacks',
               'converged', 'components_final']
    t1, _ = table(onoff, ['cbf_qp'], metrics)
    coll = {k: sum(1 for r in onoff if r['cbf_qp'] == k and r['collisions'] > 0)
            for k in ('on', 'off')}
    t2, _ = table(eps_rows, ['eps'], ['chance_violation_rate', 'min_pair_distance',
                                      'qp_fallbacks', 'converged'])
    parts = ['# Robustness and safety figures', '',
             'Generated by `.venv/bin/python scripts/robustness.py` (resumable; raw results in '
             '`runs/robustness/`). Reference runner unless stated; 10 robots, Wasserstein '
             f'rendezvous, highest sweep noise {NOISE} m, {args.steps} steps of 0.033 s. '
             'Mean ± 95% CI over seeds. "collisions" counts (step, pair) events with a true '
             'distance below 0.11 m; chance_violation_rate is the share of neighbouring '
             'pair-steps with a true distance below d_th = 0.15 m (the event eq. (7) bounds).',
             '', f'## CBF-QP on and off ({args.seeds} seeds each)', '', t1, '',
             f'Runs with at least one collision: on {coll["on"]}/{args.seeds}, '
             f'off {coll["off"]}/{args.seeds}.', '',
             f'## Chance constraint against eps ({args.eps_seeds} seeds each)', '', t2, '',
             'eps sets kappa_eps = Phi^-1(1 - eps) in d_eff (8); the 3 cm safety buffer on '
             'd_th is on in every run, which is why the empirical rate stays far below eps.',
             '', '## Faults', '', '| fault | outcome |', '|---|---|']
    parts += [f'| {a} | {b} |' for a, b in faults]
    parts += ['| recorder SIGKILLed | `replay --recover` / `recover_bag` rebuilds the bag up '
              'to its last flush (0.5 s); test_recorder.py measured 0.11-0.20 s lost |',
              '| simulator SIGKILLed | every agent commands zero velocity within fix_timeout '
              '(0.5 s in test_faults.py) |',
              '| garbage input (12,000 fuzzed messages) | no crash, every command finite and '
              'within limits, each cause counted (test_fuzz_agent.py) |',
              '| bad configuration | one line naming the field, exit 2, no process started '
              '(test_config_errors.py) |', '']
    (ROOT / 'docs').mkdir(exist_ok=True)
    doc = ROOT / 'docs' / 'robustness.md'
    # Keep the sections written elsewhere: the run-integrity table (by hand, from the
    # tests that check each row) and the control core's (scripts/core_report.py).
    old = doc.read_text() if doc.exists() else ''
    for begin, end in (('<!-- integrity -->', '<!-- /integrity -->'),
                       ('<!-- core-v2 -->', '<!-- /core-v2 -->')):
        if begin in old and end in old:
            parts += [begin + old.split(begin, 1)[1].split(end, 1)[0] + end, '']
    doc.write_text('\n'.join(parts))
    print(f'robustness: wrote {ROOT / "docs" / "robustness.md"}', file=sys.stderr)


if __name__ == '__main__':
    from wasser_env import reexec_in_env
    reexec_in_env()    # the ROS runs' processes need the workspace environment
    main()
