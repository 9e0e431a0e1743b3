"""A run's summary for its verdict: the score, and per robot its fixes, decisions, rejections.

The same dict comes from a bag (:func:`summarize_bag`) and from the monitor that
watches a run recorded without one (:mod:`wasser_eval.monitor_node`, through
:func:`summarize`), so both are judged alike by :mod:`wasser_eval.verdict`::

    {'source': 'bag' | 'monitor', 'score': score_run(...), 'fixes': [...],
     'decisions': [...], 'rejected': [...], 'fix_rejected': [...], 'events': [...]}

or ``{'source': ..., 'error': text}`` when the run cannot be scored.  Per robot:
``fixes`` sent to it, ``decisions`` (steps with its ``SafetyStatus``), ``rejected``
(the last ``SafetyStatus.rejected_messages``: inputs of every kind rejected since its
start) and ``fix_rejected`` (of those, the fixes its plausibility gates refused:
:data:`FIX_GATES`).
"""
import json
import os
from typing import Dict, List, Sequence

from wasser_eval.bag import BagError, read_bag
from wasser_eval.run_data import RUN_TOPICS, RunData, from_bag
from wasser_eval.score import score_run


#: SafetyStatus counters of the gates that only fixes go through (docs/safety.md, "Input
#: plausibility gates"); covariance refusals count fixes and beliefs together.
FIX_GATES = ('rejected_innovation', 'rejected_outside_arena', 'rejected_quaternion')


def fix_rejections(status) -> int:
    """Fixes a robot's gates refused up to this ``SafetyStatus`` (0 where not counted)."""
    return sum(int(getattr(status, name, 0)) for name in FIX_GATES)


def summarize(run: RunData, fixes: Sequence[int], decisions: Sequence[int],
              rejected: Sequence[int], fix_rejected: Sequence[int], events: Sequence[str],
              source: str) -> Dict:
    """The summary of ``run`` with its input counts (see the module docstring)."""
    return {'source': source, 'score': score_run(run), 'fixes': [int(v) for v in fixes],
            'decisions': [int(v) for v in decisions], 'rejected': [int(v) for v in rejected],
            'fix_rejected': [int(v) for v in fix_rejected], 'events': list(events)}


def summarize_bag(path) -> Dict:
    """The summary of a bag recorded by ``wasser run`` (``error`` when it cannot be read)."""
    try:
        bag = read_bag(path, RUN_TOPICS + r'|/wasser/events')
        run = from_bag(path, bag)
    except BagError as exc:
        return {'source': 'bag', 'error': str(exc)}
    n = run.poses.shape[1]
    decisions: List[int] = []
    rejected: List[int] = []
    fix_rejected: List[int] = []
    for i in range(n):
        statuses = [m.msg for m in bag.topic_messages(f'/robot_{i}/safety_status')]
        decisions.append(len({int(st.step) for st in statuses}))
        rejected.append(max((int(st.rejected_messages) for st in statuses), default=0))
        fix_rejected.append(max((fix_rejections(st) for st in statuses), default=0))
    fixes = [bag.counts.get(f'/robot_{i}/fix', 0) for i in range(n)]
    events = [m.msg.data for m in bag.topic_messages('/wasser/events')]
    out = summarize(run, fixes, decisions, rejected, fix_rejected, events, 'bag')
    out['score']['bag'] = str(path)
    return out


def write_summary(path, summary: Dict) -> None:
    """Write ``summary`` as JSON, atomically (a reader never sees half a file)."""
    tmp = f'{path}.tmp'
    with open(tmp, 'w') as handle:
        json.dump(summary, handle)
    os.replace(tmp, path)


def read_summary(path):
    """The summary at ``path``, or None when there is none (or it is unreadable)."""
    try:
        with open(path) as handle:
            return json.load(handle)
    except (OSError, ValueError):
        return None
