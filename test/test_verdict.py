"""The verdict of `wasser run`: pure rules on counts, the step-time log, and two real runs.

The pure tests build a run's counts by hand, one failing criterion at a time (and
one run that passes), and check the exit code and the words of the verdict line.
The real runs go through ``scripts/wasser run``: one that must pass (bag recorded,
exit 0), one without a bag whose scenario counts any pair closer than 1 m as a
collision (the monitor's summary, exit 4), whose score must equal the reference
runner's for the same scenario.
"""
import json
import math
import os
import pathlib
import signal
import subprocess

import pytest

from wasser_eval.score import score_trajectory
from wasser_eval.verdict import (EXIT_CODES, RunCounts, counts_from_summary,
                                 faulted_robots, judge)
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario
from wasser_sim.team import StepLog, _warn_lag, rate_windows

ROOT = pathlib.Path(__file__).resolve().parents[1]
WASSER = str(ROOT / 'scripts' / 'wasser')
DT = 0.033


def healthy(**changes) -> RunCounts:
    """A 600-step, 3-robot run that passes every check; ``changes`` break one."""
    values = dict(steps=600, dt=DT, steps_checked=600, collisions=0, min_pair_distance=0.2,
                  converged=True, fixes=[600] * 3, decisions=[600] * 3, rejected=[0, 2, 0],
                  fix_rejected=[0, 1, 0],
                  steps_per_s=1.0 / DT, rate_windows=[(0, 100, 30.2), (100, 200, 30.3)])
    values.update(changes)
    return RunCounts(**values)


def check(verdict, name):
    return next(c for c in verdict.checks if c.name == name)


# ------------------------------------------------------------------ pure rules


def test_a_healthy_run_passes_every_check():
    v = judge(healthy(), require=('task', 'realtime'))
    assert v.exit_code == 0 and v.passed
    assert all(c.ok is True for c in v.checks)
    assert v.line.startswith('verdict: PASS: safe yes (0 collisions in 600 steps, closest '
                             '0.200 m); agents ran yes; inputs healthy yes (1 fixes refused, '
                             '2 inputs rejected); '
                             'task done yes; kept real time yes (1.00x)')
    assert v.line.endswith('-> exit 0')


def test_collisions_fail_the_run_with_exit_4():
    v = judge(healthy(collisions=3, min_pair_distance=0.05))
    assert v.exit_code == 4 and not v.passed
    assert 'safe NO (3 collisions (pair-steps) in 600 steps, closest 0.050 m)' in v.line
    assert v.line.startswith('verdict: FAIL')


def test_most_fixes_rejected_fail_the_run_with_exit_5():
    v = judge(healthy(rejected=[0, 400, 0], fix_rejected=[0, 400, 0]))
    assert v.exit_code == 5
    assert check(v, 'inputs').ok is False
    assert 'inputs healthy NO (robot 1: 400 of 600 fixes refused)' in v.line
    # Exactly half is not most.
    assert judge(healthy(rejected=[0, 300, 0], fix_rejected=[0, 300, 0])).exit_code == 0
    # Refused beliefs (a spoofing neighbour) are not refused fixes ...
    assert judge(healthy(rejected=[0, 2000, 0], fix_rejected=[0, 3, 0])).exit_code == 0
    # ... unless no per-gate counts tell them apart: then every rejection counts.
    assert judge(healthy(rejected=[0, 400, 0], fix_rejected=None)).exit_code == 5


def test_a_robot_that_decided_few_steps_has_unhealthy_inputs():
    # A fix that never passes the checks leaves no decision (and, in lockstep, no status).
    v = judge(healthy(rejected=[0, 0, 0], decisions=[600, 12, 600]))
    assert v.exit_code == 5 and 'robot 1 decided 12 steps on 600 fixes' in v.line
    v = judge(healthy(fixes=[600, 0, 600], decisions=[600, 0, 600]))
    assert v.exit_code == 5 and 'robot 1 got no fix' in check(v, 'inputs').detail


def test_a_tolerated_fault_fails_the_run_with_exit_3():
    faults = ['robot_2 (pid 123) died with exit -9 after 4.2 s']
    v = judge(healthy(faults=faults, faulted_robots=faulted_robots(faults),
                      decisions=[600, 600, 140]))
    # The dead agent's few decisions are the fault's, not unhealthy inputs.
    assert v.exit_code == 3 and check(v, 'inputs').ok is True
    assert 'agents ran NO (1 agent process(es) died: robot_2)' in v.line
    assert faulted_robots(['robots_4-7 (pid 9) died', 'robot_1 (pid 8) died']) == \
        [4, 5, 6, 7, 1]


def test_task_counts_only_when_required():
    v = judge(healthy(converged=False))
    assert v.exit_code == 0 and 'task done no (not required)' in v.line
    v = judge(healthy(converged=False), require=['task'])
    assert v.exit_code == 6 and 'task done NO' in v.line


def test_real_time_counts_only_when_required():
    slow = healthy(steps_per_s=29.0, rate_windows=[(0, 100, 30.3), (100, 200, 27.0)])
    assert judge(slow).exit_code == 0
    v = judge(slow, require=['realtime'])
    assert v.exit_code == 7
    assert '1 of 2 windows below 95%, slowest steps 100-200 at 89%' in check(v, 'realtime').detail
    # Every window at 1/dt but the whole below 95%: not kept either.
    assert judge(healthy(steps_per_s=28.0), require=['realtime']).exit_code == 7


def test_the_first_failing_check_in_order_picks_the_code():
    faults = ['robot_0 (pid 1) died']
    both = healthy(collisions=1, faults=faults, faulted_robots=[0], converged=False)
    assert judge(both, require=['task']).exit_code == 4
    assert judge(healthy(faults=faults, faulted_robots=[0], fix_rejected=[0, 500, 0]))\
        .exit_code == 3


def test_checks_that_could_not_be_made_are_said_so_and_exit_8():
    counts = counts_from_summary(None, 600, DT, missing='the monitor left no summary')
    v = judge(counts)
    assert v.exit_code == 8
    assert 'safe ? (not checked: the monitor left no summary)' in v.line
    assert check(v, 'inputs').ok is None and check(v, 'task').ok is None
    # A record that ends early cannot say whether the task was done at the end.
    partial = healthy(partial=True, steps_checked=450)
    v = judge(partial, require=['task'])
    assert v.exit_code == 8 and 'safe yes (0 collisions in 450 of 600 steps' in v.line
    assert 'task done ? (not checked: the record ends before the last step)' in v.line
    assert judge(partial).exit_code == 0
    # No step timing: real time is unknown, which counts only when required.
    untimed = healthy(steps_per_s=math.nan, rate_windows=[])
    assert judge(untimed).exit_code == 0
    assert judge(untimed, require=['realtime']).exit_code == 8


def test_counts_from_a_summary_and_from_a_bridge_without_ground_truth():
    score = {'steps': 300, 'collisions': 0, 'min_pair_distance': 0.31, 'converged': False,
             'partial': False}
    summary = {'score': score, 'fixes': [300, 298], 'decisions': [300, 297],
               'rejected': [0, 1], 'fix_rejected': [0, 0]}
    counts = counts_from_summary(summary, 300, 0.05, steps_per_s=20.0,
                                 safety_source='localization')
    assert (counts.collisions, counts.steps_checked, counts.fixes) == (0, 300, [300, 298])
    v = judge(counts)
    assert v.exit_code == 0 and 'closest 0.310 m, as localized' in v.line
    assert judge(counts_from_summary({'error': 'bag unreadable'}, 300, 0.05)).exit_code == 8
    with pytest.raises(ValueError, match='unknown check'):
        judge(counts, require=['speed'])


def test_every_exit_code_is_documented_once():
    codes = [code for code, _ in EXIT_CODES]
    assert codes == sorted(set(codes)) and {0, 1, 2, 3, 4, 5, 6, 7, 8, 129, 130, 143} == \
        set(codes)
    readme = (ROOT / 'README.md').read_text()
    for code, _ in EXIT_CODES:
        assert f'| {code} |' in readme, f'exit code {code} is not in the README table'


# ------------------------------------------------------------------ step times


def test_step_log_times_steps_and_real_time_warns_of_slow_windows(tmp_path):
    log = tmp_path / 'simulator.log'
    log.write_bytes(b'[INFO] [100.000] [simulator]: 3 robots, 300 steps; waiting\n'
                    b'[INFO] [101.000] [simulator]: team connected after 1.0 s; step 0\n'
                    b'[INFO] [104.300] [simulator]: step 100/300 (30 steps/s)\n'
                    b'[INFO] [107.9')
    follow = StepLog(str(log))
    assert follow.poll() == [(0, 101.0), (100, 104.3)] and follow.last_step == 100
    with open(log, 'ab') as handle:   # the rest of a half-written line, then more
        handle.write(b'00] [simulator]: step 200/300 (29 steps/s)\n'
                     b'[WARN] [108.0] [simulator]: step 201: no command from robots [1]\n'
                     b'[INFO] [111.200] [simulator]: done: 300 steps in 10.2 s (29.4 '
                     b'steps/s), 0 command timeouts\n')
    assert follow.poll() == [(200, 107.9), (300, 111.2)]
    windows = rate_windows(follow.step_times)
    assert [w[:2] for w in windows] == [(0, 100), (100, 200), (200, 300)]
    assert windows[1][2] == pytest.approx(100 / 3.6)

    class Stream(list):
        def write(self, text):
            self.append(text)

        def flush(self):
            pass
    out = Stream()
    _warn_lag(follow.step_times, 2, DT, stream=out)      # windows ending at the new points
    text = ''.join(out)
    assert 'real time lags: steps 100-200 at 27.8 steps/s, 92% of 1/dt' in text
    assert 'steps 200-300' not in text       # 100 steps in 3.3 s: on time


# ------------------------------------------------------------------ real runs


def _wasser_run(*args, limit_s=120):
    proc = subprocess.Popen([WASSER, 'run', *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=limit_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)     # the run then stops all it started
            proc.communicate(timeout=60)
    return proc.returncode, out, err


def test_a_short_run_ends_with_a_passing_verdict(tmp_path):
    out = tmp_path / 'run'
    rc, stdout, stderr = _wasser_run('--robots', '3', '--steps', '60', '--out', str(out))
    lines = stdout.splitlines()
    assert rc == 0, stdout + stderr
    # The domain and the folder come first, before anything runs.
    assert 'ROS_DOMAIN_ID' in lines[0] and str(out) in lines[0]
    assert lines[-1].startswith('verdict: PASS: safe yes (0 collisions in 60 steps')
    assert lines[-1].endswith('-> exit 0')
    verdict = json.loads((out / 'verdict.json').read_text())
    assert verdict['exit_code'] == 0 and verdict['line'] == lines[-1]
    run = json.loads((out / 'run.json').read_text())
    assert run['state'] == 'finished' and str(run['domain_id']) in lines[0]
    assert {p['name'] for p in run['processes']} == {
        'recorder', 'robot_0', 'robot_1', 'robot_2', 'simulator'}   # markers: after the run


@pytest.mark.parametrize('packing', [(), ('--agents-per-process', '3'), ('--belief-relay',)],
                         ids=['one-per-process', 'one-team-node', 'relay'])
def test_a_run_without_a_bag_that_collides_exits_4_and_scores_as_the_reference(
        tmp_path, packing):
    """The monitor's summary (every robot's beliefs from its own topic, from the
    team_node's TeamBeliefs, or from the relay's) scores as the reference runner."""
    scenario_file = tmp_path / 'close.yaml'
    # Only the scorer reads collision_distance: any pair under 1 m now counts.
    scenario_file.write_text('collision_distance: 1.0\n')
    out = tmp_path / 'run'
    rc, stdout, stderr = _wasser_run(str(scenario_file), '--robots', '3', '--steps', '60',
                                     '--no-record', '--out', str(out), *packing)
    assert rc == 4, stdout + stderr
    assert not (out / 'bag').exists()
    last = stdout.splitlines()[-1]
    assert last.startswith('verdict: FAIL: safe NO (') and last.endswith('-> exit 4')
    summary = json.loads((out / 'monitor.json').read_text())
    seen = {k: summary[k] for k in ('source', 'events', 'fixes', 'decisions', 'rejected',
                                    'fix_rejected')}
    assert seen == {'source': 'monitor', 'events': [], 'fixes': [60] * 3,
                    'decisions': [60] * 3, 'rejected': [0] * 3, 'fix_rejected': [0] * 3}, \
        (seen, (out / 'logs' / 'monitor.log').read_text())
    scenario = load_scenario(str(scenario_file), n_robots=3, steps=60)
    reference = json.loads(json.dumps(score_trajectory(run_reference(scenario))))
    assert summary['score'].keys() == reference.keys()
    for key, want in reference.items():
        # The agents' beliefs match the reference's to rounding (test_system: 1e-12).
        if isinstance(want, float):
            assert summary['score'][key] == pytest.approx(want, rel=1e-9, abs=1e-12), key
        else:
            assert summary['score'][key] == want, key
    assert reference['collisions'] > 0 and reference['min_pair_distance'] < 1.0
    # The simulator waited for the monitor on the topics the monitor takes.
    from wasser_eval.monitor_node import watched_topics
    from wasser_sim.launch import monitor_topics
    assert all(monitor_topics(f, c, t) == watched_topics(f, c, t)
               for f in (False, True) for c in (False, True) for t in (False, True))
    # It took the team's ground truth in one message a step, not each robot's, and the
    # simulator waited for it there.
    import yaml
    sim = yaml.safe_load((out / 'simulator.params.yaml').read_text())
    sim = sim['simulator']['ros__parameters']
    monitor = yaml.safe_load((out / 'monitor.params.yaml').read_text())
    monitor = monitor['monitor']['ros__parameters']
    assert monitor['team_truth_topic'] == '/wasser/ground_truth'
    assert sim['record_team_truth'] is True and 'ground_truth' not in sim['record_topics']
    # ... and the team's beliefs in one message where one holds them.
    assert monitor.get('team_beliefs_topic') == (
        '/wasser/team_beliefs' if packing else None)
    assert ('belief' in sim['record_topics']) == (not packing)
    assert sim['record_team_beliefs'] == (packing == ('--belief-relay',))
