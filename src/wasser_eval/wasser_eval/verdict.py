"""The verdict of a run and the exit code of ``wasser run``: pure, no ROS, no files.

:func:`judge` takes what a run left behind, as counts (:class:`RunCounts`, built from
a bag or from the monitor's summary by :func:`counts_from_summary`), and returns one
line and one exit code.  It checks, in this order:

========  ====================================================================  ====
check     passes when                                                           code
========  ====================================================================  ====
safe      no (step, pair) of true positions closer than ``collision_distance``  4
faults    no agent died (``--tolerate-faults`` lets a run go on without one)    3
inputs    every robot used most of its fixes: its gates refused at most half    5
          of them, and it decided at least half of its steps (a fix refused
          before the step starts leaves none; a robot whose agent died is
          judged by the faults check only)
task      the task criterion of :mod:`wasser_eval.score` (``converged``)         6
realtime  the loop kept 95 % of 1/dt overall and in every 100-step window       7
========  ====================================================================  ====

``safe``, ``faults`` and ``inputs`` always count; ``task`` and ``realtime`` only when
required (``wasser run --require task,realtime``), otherwise they are reported.  The
first check that counts and fails sets the exit code; one that counts but could not
be made (no ground truth, no summary) exits 8 and says why instead of claiming it.
"""
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

# The fraction of 1/dt that real-time mode warns below, and the verdict requires.
from wasser_sim.team import REALTIME_FRACTION

#: Exit codes of ``wasser run``, for ``--help`` and the README.
EXIT_CODES: Tuple[Tuple[int, str], ...] = (
    (0, 'every check that counts passed'),
    (1, 'the run failed: a process died, the team did not connect, or it overran'),
    (2, 'bad arguments, scenario or robots file (nothing was started)'),
    (3, 'an agent died and --tolerate-faults let the run go on'),
    (4, 'robots collided (true distance below the scenario collision_distance)'),
    (5, 'inputs unhealthy: a robot refused, or could not use, most of its fixes'),
    (6, 'the task was not done (with --require task)'),
    (7, 'real time not kept: below 95% of 1/dt (with --require realtime)'),
    (8, 'a check that counts could not be made (the verdict says why)'),
    (129, 'stopped by SIGHUP'),
    (130, 'stopped by SIGINT (Ctrl-C)'),
    (143, 'stopped by SIGTERM'),
)
#: Checks in the order that picks the exit code, with the code of their failure.
CHECK_CODES = (('safe', 4), ('faults', 3), ('inputs', 5), ('task', 6), ('realtime', 7))
#: Checks that always count; the others count when required.
ALWAYS = ('safe', 'faults', 'inputs')
#: Exit code of a check that counts but could not be made.
UNCHECKED = 8


@dataclass
class RunCounts:
    """What the verdict needs to know about a run; ``None`` where it is not known.

    Per-robot sequences are indexed by robot id.
    """

    steps: int                                  # steps the run was to make
    dt: float = math.nan                        # step [s]
    steps_checked: Optional[int] = None         # steps with every robot's true pose
    collisions: Optional[int] = None            # (step, pair) events
    min_pair_distance: Optional[float] = None   # [m]
    converged: Optional[bool] = None            # the task criterion
    partial: bool = False                       # the record ends before the last step
    fixes: Optional[Sequence[int]] = None       # fixes sent to each robot
    decisions: Optional[Sequence[int]] = None   # steps each robot decided (SafetyStatus)
    rejected: Optional[Sequence[int]] = None    # inputs each robot rejected, in all
    fix_rejected: Optional[Sequence[int]] = None    # of which fixes (None: not counted)
    faults: Sequence[str] = ()                  # tolerated agent deaths, one line each
    faulted_robots: Sequence[int] = ()          # robots whose agent died
    steps_per_s: float = math.nan               # over the whole stepping
    rate_windows: Sequence[Tuple[int, int, float]] = ()   # (from step, to step, steps/s)
    safety_source: str = 'ground truth'         # 'localization': a bridge without truth
    why_unknown: Dict[str, str] = field(default_factory=dict)   # check -> why not made


@dataclass
class Check:
    """One criterion of the verdict: ``ok`` is None when it could not be checked."""

    name: str
    ok: Optional[bool]
    detail: str
    counts: bool = False    # whether it can fail the run (set by judge)

    @property
    def word(self) -> str:
        """yes, no (a failure that does not count), NO (one that does), ? (not checked)."""
        if self.ok is None:
            return '?'
        return 'yes' if self.ok else ('NO' if self.counts else 'no')


@dataclass
class Verdict:
    """The checks, the exit code and the one-line summary of a run."""

    checks: List[Check]
    exit_code: int

    @property
    def passed(self) -> bool:
        return self.exit_code == 0

    @property
    def line(self) -> str:
        labels = {'safe': 'safe', 'faults': 'agents ran', 'inputs': 'inputs healthy',
                  'task': 'task done', 'realtime': 'kept real time'}
        parts = []
        for c in self.checks:
            notes = [n for n in (c.detail, '' if c.counts else 'not required') if n]
            parts.append(f'{labels[c.name]} {c.word}'
                         + (f' ({"; ".join(notes)})' if notes else ''))
        head = 'PASS' if self.passed else 'FAIL'
        return f'verdict: {head}: ' + '; '.join(parts) + f' -> exit {self.exit_code}'


def judge(counts: RunCounts, require: Sequence[str] = ()) -> Verdict:
    """Judge a run: every check, and the exit code of the first that counts and fails.

    Parameters
    ----------
    counts : RunCounts
        What the run left behind.
    require : sequence of str
        Checks to count besides ``safe``, ``faults`` and ``inputs``: ``task``,
        ``realtime``.

    Returns
    -------
    Verdict
        Its ``exit_code`` is 0, the failing check's code (module docstring) or
        :data:`UNCHECKED` for a check that counts but could not be made.
    """
    unknown = set(require) - {name for name, _ in CHECK_CODES}
    if unknown:
        raise ValueError(f'unknown check(s) {sorted(unknown)}; choose from task, realtime')
    checks = [_safe(counts), _faults(counts), _inputs(counts), _task(counts),
              _realtime(counts)]
    for c in checks:
        c.counts = c.name in ALWAYS or c.name in require
    code = 0
    for c, (_, fail_code) in zip(checks, CHECK_CODES):
        if c.counts and c.ok is not True:
            code = fail_code if c.ok is False else UNCHECKED
            break
    return Verdict(checks, code)


def _unknown(counts: RunCounts, name: str, default: str) -> str:
    return 'not checked: ' + counts.why_unknown.get(name, default)


def _safe(c: RunCounts) -> Check:
    if c.collisions is None:
        return Check('safe', None, _unknown(c, 'safe', 'no true positions'))
    seen = c.steps_checked if c.steps_checked is not None else c.steps
    span = f'{seen} steps' if seen >= c.steps else f'{seen} of {c.steps} steps'
    closest = (f', closest {c.min_pair_distance:.3f} m'
               if c.min_pair_distance is not None and math.isfinite(c.min_pair_distance)
               else '')
    source = ', as localized' if c.safety_source == 'localization' else ''
    what = f'{c.collisions} collisions (pair-steps)' if c.collisions else '0 collisions'
    return Check('safe', c.collisions == 0, f'{what} in {span}{closest}{source}')


def _faults(c: RunCounts) -> Check:
    if not c.faults:
        return Check('faults', True, '')
    names = ', '.join(f.split(' ', 1)[0] for f in c.faults)
    return Check('faults', False, f'{len(c.faults)} agent process(es) died: {names}')


def _inputs(c: RunCounts) -> Check:
    if c.rejected is None or c.decisions is None:
        return Check('inputs', None, _unknown(c, 'inputs', 'no safety status'))
    # Without per-gate counts, every rejected input is taken for a refused fix.
    refused = c.fix_rejected if c.fix_rejected is not None else c.rejected
    bad = []
    for i, (rej, decided) in enumerate(zip(refused, c.decisions)):
        sent = c.fixes[i] if c.fixes is not None else c.steps
        if sent <= 0:
            bad.append(f'robot {i} got no fix')
        elif rej > 0.5 * sent:
            bad.append(f'robot {i}: {rej} of {sent} fixes refused')
        elif i not in c.faulted_robots and decided < 0.5 * sent:
            bad.append(f'robot {i} decided {decided} steps on {sent} fixes')
    if bad:
        return Check('inputs', False, '; '.join(bad))
    detail = f'{sum(c.rejected)} rejected'
    if c.fix_rejected is not None:
        detail = f'{sum(c.fix_rejected)} fixes refused, {sum(c.rejected)} inputs rejected'
    return Check('inputs', True, detail)


def _task(c: RunCounts) -> Check:
    if c.converged is None:
        return Check('task', None, _unknown(c, 'task', 'no task criterion'))
    if c.partial:
        return Check('task', None, 'not checked: the record ends before the last step')
    return Check('task', bool(c.converged), '')


def _realtime(c: RunCounts) -> Check:
    if not (c.dt > 0) or not math.isfinite(c.steps_per_s):
        return Check('realtime', None, _unknown(c, 'realtime', 'no step timing'))
    target = 1.0 / c.dt
    slow = [w for w in c.rate_windows if w[2] < REALTIME_FRACTION * target]
    ok = c.steps_per_s >= REALTIME_FRACTION * target and not slow
    detail = f'{c.steps_per_s / target:.2f}x'
    if slow:
        worst = min(slow, key=lambda w: w[2])
        detail += (f', {len(slow)} of {len(c.rate_windows)} windows below 95%, slowest '
                   f'steps {worst[0]}-{worst[1]} at {worst[2] / target:.0%}')
    return Check('realtime', ok, detail)


def counts_from_summary(summary: Optional[dict], steps: int, dt: float, *,
                        faults: Sequence[str] = (), steps_per_s: float = math.nan,
                        rate_windows: Sequence[Tuple[int, int, float]] = (),
                        safety_source: str = 'ground truth',
                        missing: str = 'nothing recorded') -> RunCounts:
    """Counts from a run summary (:mod:`wasser_eval.run_summary`), or from none.

    Parameters
    ----------
    summary : dict or None
        ``{'score': score_run(...), 'fixes', 'decisions', 'rejected', 'fix_rejected'}``
        (per robot), or
        ``{'error': text}``; None when there is no summary (``missing`` says why).
    faults : sequence of str
        Tolerated agent deaths as ``wasser_sim.team`` reports them (``robot_2 (pid ...``
        or ``robots_0-3 (pid ...`` for agents sharing a process).
    """
    counts = RunCounts(steps=steps, dt=dt, faults=list(faults),
                       faulted_robots=faulted_robots(faults), steps_per_s=steps_per_s,
                       rate_windows=list(rate_windows), safety_source=safety_source)
    why = missing if summary is None else summary.get('error')
    if why is not None or 'score' not in summary:
        why = why or 'the summary has no score'
        counts.why_unknown = {name: why for name, _ in CHECK_CODES if name != 'realtime'}
        counts.why_unknown.pop('faults')
        return counts
    score = summary['score']
    counts.steps_checked = int(score['steps'])
    counts.collisions = int(score['collisions'])
    counts.min_pair_distance = score.get('min_pair_distance')
    counts.converged = score.get('converged')
    counts.partial = bool(score.get('partial'))
    counts.fixes = summary.get('fixes')
    counts.decisions = summary.get('decisions')
    counts.rejected = summary.get('rejected')
    counts.fix_rejected = summary.get('fix_rejected')
    return counts


def faulted_robots(faults: Sequence[str]) -> List[int]:
    """Robot ids named by fault lines (``robot_2 ...``, ``robots_4-7 ...``)."""
    out = []
    for line in faults:
        name = line.split(' ', 1)[0]
        if name.startswith('robots_'):
            first, _, last = name[len('robots_'):].partition('-')
            out += list(range(int(first), int(last or first) + 1))
        elif name.startswith('robot_'):
            out.append(int(name[len('robot_'):]))
    return out
