"""Parameter sweeps: every cell of a grid of scenarios, run in parallel, scored into one CSV.

A grid is the product of six axes (tasks x controllers x beliefs x noises x team
sizes x seeds) over a fixed ``base`` of scenario overrides.  Each cell is one
scenario, named by a stable key such as
``rendezvous_wasserstein_ekf_noise0.05_N5_seed3``.

Output folder layout::

    sweep.csv      one row per finished cell: key, the cell's axes, every score key,
                   wall_s; appended and fsync'ed as each cell finishes
    failures.csv   one row per failed attempt (key, axes, error, traceback); append-only
    skipped.csv    the cells whose scenario is invalid, with the ScenarioError message
    grid.yaml      the grid, the backend and the fixed scenario settings
    runs/<key>/    (backend 'ros') each cell's scenario, logs and bag

Resuming and folder policy: a rerun reads ``sweep.csv`` and runs only the cells
whose key is not there, so a finished cell is never rerun; failed cells are
retried.  One folder holds one experiment: the backend and every scenario field
that is not an axis (``fixed`` in grid.yaml, i.e. the base overrides applied to
the Scenario defaults) must match, else the sweep is refused.  The axes may
change between runs (for example more seeds), since a key names all its axis
values; rows of cells outside the current grid stay in the CSV but are not
returned.

Where the cells run: a local pool of worker processes (default), or, with
``dask=SCHEDULER_ADDRESS`` (``wasser sweep --dask``), the workers of a Dask
distributed cluster (``dask scheduler`` on one machine, ``dask worker ADDRESS`` on
each); the calling process alone writes the folder, so resuming works the same.
"""
import argparse
import concurrent.futures as futures
import csv
import itertools
import math
import multiprocessing
import os
import shutil
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import yaml

from wasser_agent.laws import CONTROLLERS, TASKS
from wasser_eval.score import SCORE_KEYS
from wasser_sim.scenario import Scenario, ScenarioError, load_scenario

#: Grid axes: (Grid attribute, Scenario field, value type), in the cells' nesting order.
AXES = (
    ('tasks', 'task', str),
    ('controllers', 'controller', str),
    ('beliefs', 'belief', str),
    ('noises', 'noise', float),
    ('robots', 'n_robots', int),
    ('seeds', 'seed', int),
)
#: Scenario fields set by the axes, in column order.
PARAM_COLUMNS = tuple(name for _, name, _ in AXES)
#: Columns of sweep.csv.
COLUMNS = (('key',) + PARAM_COLUMNS + tuple(k for k in SCORE_KEYS if k not in PARAM_COLUMNS)
           + ('wall_s',))
FAILURE_COLUMNS = ('key',) + PARAM_COLUMNS + ('error', 'traceback')
SKIPPED_COLUMNS = ('key',) + PARAM_COLUMNS + ('reason',)
#: Metrics of the summary table printed by :func:`main`.
SUMMARY_METRICS = ('hcost_final', 'disagreement_all_pairs_final', 'components_final',
                   'min_pair_distance', 'collisions')
#: Default grouping of summaries: every axis but the seed.
GROUP_BY = ('task', 'controller', 'belief', 'noise', 'n_robots')
BACKENDS = ('reference', 'ros')
_SCENARIO_FIELDS = frozenset(Scenario.__dataclass_fields__)


@dataclass(frozen=True)
class Cell:
    """One scenario of a grid: its axis values, its full overrides and its key."""

    params: Dict[str, object]      # axis values, by Scenario field name
    overrides: Dict[str, object]   # base overrides plus params: load_scenario(**overrides)
    key: str

    def scenario(self) -> Scenario:
        """The cell's validated scenario (raises :class:`ScenarioError`)."""
        return load_scenario(None, **self.overrides)


def cell_key(params: Mapping[str, object]) -> str:
    """Stable, file-name-safe key of a cell, e.g. ``rendezvous_gps_ekf_noise0.05_N5_seed3``."""
    return (f"{params['task']}_{params['controller']}_{params['belief']}"
            f"_noise{float(params['noise'])!r}_N{params['n_robots']}_seed{params['seed']}")


@dataclass(frozen=True)
class Grid:
    """A sweep grid: the product of the axes, over fixed ``base`` scenario overrides.

    Parameters
    ----------
    tasks, controllers, beliefs : sequence of str
    noises : sequence of float
        Largest fix standard deviations [m].
    robots : sequence of int
        Team sizes N.
    seeds : sequence of int
    base : mapping
        Scenario fields fixed over the grid (for example ``steps``); must not name an axis.
    """

    tasks: Sequence[str] = ('rendezvous',)
    controllers: Sequence[str] = ('wasserstein',)
    noises: Sequence[float] = (0.05,)
    robots: Sequence[int] = (10,)
    seeds: Sequence[int] = (0,)
    beliefs: Sequence[str] = ('ekf',)
    base: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self):
        for attr, name, kind in AXES:
            values = getattr(self, attr)
            if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
                values = [values]
            values = tuple(_coerce(v, kind, attr) for v in values)
            if not values:
                raise ValueError(f'grid axis {attr!r} is empty')
            if len(set(values)) != len(values):
                raise ValueError(f'grid axis {attr!r} repeats a value: {list(values)}')
            object.__setattr__(self, attr, values)
        base = dict(self.base or {})
        for key in base:
            if key in PARAM_COLUMNS:
                attr = next(a for a, n, _ in AXES if n == key)
                raise ValueError(f'grid base sets {key!r}, which is the {attr!r} axis')
            if key not in _SCENARIO_FIELDS:
                raise ScenarioError(key, f'unknown field in the grid base (known: '
                                         f'{", ".join(sorted(_SCENARIO_FIELDS))})')
        object.__setattr__(self, 'base', base)

    def cells(self) -> List[Cell]:
        """Every cell, in a deterministic order (the axes nested as in :data:`AXES`)."""
        out = []
        for values in itertools.product(*(getattr(self, attr) for attr, _, _ in AXES)):
            params = dict(zip(PARAM_COLUMNS, values))
            out.append(Cell(params, {**self.base, **params}, cell_key(params)))
        return out

    def plan(self) -> Tuple[List[Cell], List[Tuple[Cell, str]]]:
        """Split the cells into valid ones and ``(cell, ScenarioError message)`` skipped ones."""
        valid, skipped = [], []
        for cell in self.cells():
            try:
                cell.scenario()
            except ScenarioError as exc:
                skipped.append((cell, str(exc)))
            else:
                valid.append(cell)
        return valid, skipped

    def to_dict(self) -> dict:
        """Plain-data form (the input of :func:`grid_from_dict`)."""
        out = {attr: list(getattr(self, attr)) for attr, _, _ in AXES}
        out['base'] = _plain(self.base)
        return out


def _coerce(value, kind, attr):
    if kind is str:
        if not isinstance(value, str):
            raise ValueError(f'grid axis {attr!r}: {value!r} is not a string')
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or (kind is int and isinstance(value, float) and not value.is_integer()):
        raise ValueError(f'grid axis {attr!r}: {value!r} is not a {kind.__name__}')
    return kind(value)


def _plain(data):
    """YAML-safe plain data (tuples to lists), as it round-trips through a YAML file."""
    return yaml.safe_load(yaml.safe_dump(data))


def parse_list(text, kind=str) -> list:
    """Parse ``'a,b'``, ``'0-19'``, ``'0-4,10'`` or ``'0.01,0.05'`` into a list of ``kind``.

    Integer ranges ``lo-hi`` are inclusive.  Lists and scalars pass through (coerced).
    """
    if isinstance(text, (list, tuple)):
        return [kind(v) if kind is not str else v for v in text]
    if not isinstance(text, str):
        return [kind(text)]
    out = []
    for part in (p.strip() for p in text.split(',')):
        if not part:
            continue
        lo, sep, hi = part.partition('-')
        if kind is int and sep and lo.strip() and hi.strip():
            lo, hi = int(lo), int(hi)
            if hi < lo:
                raise ValueError(f'range {part!r} is empty')
            out.extend(range(lo, hi + 1))
        else:
            out.append(kind(part))
    return out


#: Keys a grid mapping may hold, with their aliases (CLI-style names).
_GRID_ALIASES = {'tasks': 'tasks', 'task': 'tasks', 'controllers': 'controllers',
                 'controller': 'controllers', 'beliefs': 'beliefs', 'belief': 'beliefs',
                 'noises': 'noises', 'noise': 'noises', 'robots': 'robots',
                 'n_robots': 'robots', 'seeds': 'seeds', 'seed': 'seeds'}


def grid_from_dict(data: Mapping) -> Grid:
    """Build a :class:`Grid` from plain data (a grid YAML file or CLI-style options).

    Axes are lists, scalars or strings such as ``'0-19'`` and ``'0.01,0.05'``; aliases
    ``task``, ``noise``, ``n_robots``, ``seed``... are accepted.  ``base`` holds fixed
    scenario overrides; ``scenario`` names a scenario YAML file merged under ``base``;
    any other Scenario field at top level (for example ``steps``) joins ``base``.
    """
    if not isinstance(data, Mapping):
        raise ValueError('a grid must be a mapping')
    kinds = {attr: kind for attr, _, kind in AXES}
    axes, base = {}, {}
    if data.get('scenario'):
        with open(data['scenario']) as handle:
            loaded = yaml.safe_load(handle) or {}
        if not isinstance(loaded, dict):
            raise ScenarioError('<file>', f"{data['scenario']} must hold a mapping of fields")
        base.update(loaded)
    for key, value in data.items():
        if key in ('scenario', 'base') or value is None:
            continue
        if key in _GRID_ALIASES:
            attr = _GRID_ALIASES[key]
            if attr in axes:
                raise ValueError(f'grid axis {attr!r} given twice')
            axes[attr] = parse_list(value, kinds[attr])
        elif key in _SCENARIO_FIELDS:
            base[key] = value
        else:
            raise ValueError(f'unknown grid key {key!r} (axes: '
                             f'{", ".join(a for a, _, _ in AXES)}; or base, scenario, '
                             'or a scenario field)')
    base.update(data.get('base') or {})
    # Axes given in the base scenario file stay axes of one value.
    for attr, name, kind in AXES:
        if name in base:
            value = base.pop(name)
            axes.setdefault(attr, parse_list(value, kind))
    return Grid(base=base, **axes)


def grid_from_yaml(path: str) -> Grid:
    """Read a grid YAML file (see :func:`grid_from_dict`); also reads a sweep's grid.yaml."""
    with open(path) as handle:
        data = yaml.safe_load(handle) or {}
    if isinstance(data, dict) and 'grid' in data:   # a sweep folder's grid.yaml
        data = data['grid']
    return grid_from_dict(data)


# ---- running cells ---------------------------------------------------------------------

def run_reference_cell(overrides: Mapping, run_dir: Optional[str] = None) -> dict:
    """Run one cell with the in-process reference runner and score it."""
    from wasser_eval.score import score_trajectory
    from wasser_sim.reference import run_reference
    return score_trajectory(run_reference(load_scenario(None, **overrides)))


def run_ros_cell(overrides: Mapping, run_dir: Optional[str] = None) -> dict:
    """Run one cell through the ROS system (lockstep, recorded) into ``run_dir``; score the bag.

    A ``run_dir`` left by an earlier failed attempt is moved to ``<run_dir>.failed``.
    """
    from wasser_eval.score import score_bag
    from wasser_sim.team import run_team
    if run_dir is None:
        raise ValueError('the ros backend needs a run folder')
    scenario = load_scenario(None, **overrides)
    if os.path.exists(run_dir):
        shutil.rmtree(run_dir + '.failed', ignore_errors=True)
        os.replace(run_dir, run_dir + '.failed')
    result = run_team(scenario, run_dir, mode='lockstep', record=True, progress=False)
    return score_bag(result.bag)


_RUNNERS = {'reference': run_reference_cell, 'ros': run_ros_cell}


def _attempt(run_cell: Callable, key: str, overrides: Mapping, run_dir: Optional[str]) -> dict:
    """Run one cell and never raise: the outcome as plain, picklable data."""
    t0 = time.perf_counter()
    try:
        score = run_cell(dict(overrides), run_dir)
    except Exception as exc:   # a failing cell must not stop the sweep
        return {'key': key, 'ok': False, 'error': f'{type(exc).__name__}: {exc}',
                'traceback': traceback.format_exc()}
    return {'key': key, 'ok': True, 'score': dict(score),
            'wall_s': time.perf_counter() - t0}


class SweepRows(list):
    """The rows of a sweep (a list of dicts), with this run's ``skipped`` and ``failures``."""

    skipped: List[dict]
    failures: List[dict]


def run_sweep(grid: Grid, out_dir: str, backend: str = 'reference',
              workers: Optional[int] = None, progress: bool = True,
              run_cell: Optional[Callable[[Mapping, Optional[str]], dict]] = None,
              in_process: Optional[bool] = None, stream=None,
              dask: Optional[str] = None) -> SweepRows:
    """Run every unfinished cell of ``grid`` and return the rows of all its finished cells.

    Parameters
    ----------
    grid : Grid
    out_dir : str
        Sweep folder (see the module docstring); created if missing.
    backend : {'reference', 'ros'}
        The in-process reference runner, or the ROS system through ``run_team``.
    workers : int, optional
        Parallel processes; default ``os.cpu_count()`` for 'reference' and 1 for 'ros'
        (each ROS run already uses every core).
    progress : bool
        Show a progress bar on ``stream`` (default stderr).
    run_cell : callable, optional
        ``run_cell(overrides, run_dir) -> score dict``; replaces the backend's runner.
        Out of process it must be picklable (a module-level function).
    in_process : bool, optional
        Run the cells one after the other in this process (``workers`` is then unused).
        Default: only for 'ros' with one worker.  Reference cells otherwise run in
        worker processes, even with one worker, because OSQP's own SIGINT handler
        swallows a Ctrl-C that lands during a solve; the workers sit in their own
        process group, so Ctrl-C reaches only this process, which then stops them
        (SIGTERM for 'reference'; SIGINT for 'ros', so that each team is shut down).
        With worker processes ('spawn'), a calling script must guard its entry point
        with ``if __name__ == '__main__':``.
    dask : str, optional
        Address of a Dask distributed scheduler (``tcp://host:8786``) or the path of
        its ``--scheduler-file``: the cells run as tasks on that cluster's workers
        instead of the local pool (``workers`` and ``in_process`` are then unused).
        Rows, resuming and the CSV files are the same; only this process writes them.
        Each worker must run in this project's environment (``scripts/env.sh``), and
        for 'ros' see :func:`run_ros_cell` (``out_dir`` on a shared file system).

    Returns
    -------
    SweepRows
        One dict per finished cell of the grid (earlier runs' and this one's), in grid
        order, with ``.skipped`` (invalid cells and their reasons) and ``.failures``
        (cells that raised in this run).

    Raises
    ------
    ValueError
        When ``out_dir`` holds a sweep of another backend or other fixed settings.
    """
    if backend not in BACKENDS:
        raise ValueError(f'backend must be one of {", ".join(BACKENDS)}, not {backend!r}')
    stream = sys.stderr if stream is None else stream
    run_cell = run_cell or _RUNNERS[backend]
    if workers is None:
        workers = 1 if backend == 'ros' else (os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f'workers must be >= 1, not {workers}')
    if in_process is None:
        in_process = backend == 'ros' and workers == 1
    os.makedirs(out_dir, exist_ok=True)
    csv_path = os.path.join(out_dir, 'sweep.csv')
    finished = {row['key']: row for row in _read_existing(csv_path)}
    cells, skipped = grid.plan()
    _check_grid_file(out_dir, grid, backend, cells)
    skipped_rows = [{'key': c.key, **c.params, 'reason': reason} for c, reason in skipped]
    _write_csv(os.path.join(out_dir, 'skipped.csv'), SKIPPED_COLUMNS, skipped_rows)
    if progress:
        for row in skipped_rows:
            stream.write(f"sweep: skipped {row['key']}: {row['reason']}\n")

    todo = [c for c in cells if c.key not in finished]
    failures = []
    bar = _Progress(len(cells), len(cells) - len(todo), stream, progress)
    with _Appender(csv_path, COLUMNS) as out, \
            _Appender(os.path.join(out_dir, 'failures.csv'), FAILURE_COLUMNS) as failed:
        def record(cell: Cell, outcome: dict):
            if outcome['ok']:
                score = outcome['score']
                row = {'key': cell.key, **cell.params,
                       **{k: score.get(k) for k in COLUMNS if k not in cell.params
                          and k not in ('key', 'wall_s')},
                       'wall_s': outcome['wall_s']}
                out.write(row)
                finished[cell.key] = read_row(_csv_strings(row))
            else:
                row = {'key': cell.key, **cell.params, 'error': outcome['error'],
                       'traceback': outcome['traceback']}
                failed.write(row)
                failures.append(row)
                if progress:
                    stream.write(('\n' if bar.tty else '')
                                 + f"sweep: FAILED {cell.key}: {outcome['error']}\n")
            bar.update(failed=not outcome['ok'])

        bar.draw()
        jobs = [(c, (run_cell, c.key, c.overrides, _run_dir(out_dir, backend, c)))
                for c in todo]
        if dask is not None:
            if jobs:
                _run_dask(jobs, dask, record, stream if progress else None)
        elif in_process:
            for cell, args in jobs:
                record(cell, _attempt(*args))
        elif jobs:
            stop = signal.SIGINT if backend == 'ros' else signal.SIGTERM
            _run_pool(jobs, min(workers, len(jobs)), record, stop)
        bar.close()
    rows = SweepRows(finished[c.key] for c in cells if c.key in finished)
    rows.skipped = skipped_rows
    rows.failures = failures
    return rows


def _run_dir(out_dir: str, backend: str, cell: Cell) -> Optional[str]:
    return os.path.join(out_dir, 'runs', cell.key) if backend == 'ros' else None


def _worker_init():
    # Out of the terminal's process group: a Ctrl-C reaches the parent alone, which stops
    # the workers itself (OSQP would swallow the SIGINT and carry on).
    os.setpgrp()
    # And die with the parent: a sweep killed by SIGTERM/SIGKILL left its workers
    # computing orphaned cells at full CPU (Linux prctl PR_SET_PDEATHSIG).
    try:
        import ctypes
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _stop_workers(pool: futures.ProcessPoolExecutor, stop: int, grace_s: float = 60.0):
    """Cancel pending cells; send ``stop`` to each worker; SIGKILL those still up later."""
    # ProcessPoolExecutor has no public handle on its processes.
    procs = list((getattr(pool, '_processes', None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        try:
            os.kill(proc.pid, stop)
        except (ProcessLookupError, TypeError):
            pass
    deadline = time.monotonic() + grace_s
    for proc in procs:
        proc.join(max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()


def _run_pool(jobs, workers: int, record: Callable, stop: int):
    # 'spawn': fresh interpreters (no forked locks or ROS state); sys.path travels along.
    ctx = multiprocessing.get_context('spawn')
    pool = futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                       initializer=_worker_init)
    try:
        pending = {pool.submit(_attempt, *args): cell for cell, args in jobs}
        for future in futures.as_completed(pending):
            cell = pending[future]
            try:
                outcome = future.result()
            except Exception as exc:   # e.g. a killed worker (BrokenProcessPool)
                outcome = {'key': cell.key, 'ok': False,
                           'error': f'{type(exc).__name__}: {exc}',
                           'traceback': traceback.format_exc()}
            record(cell, outcome)
    except BaseException:
        _stop_workers(pool, stop)
        raise
    pool.shutdown(wait=True)


def dask_client(address: str, timeout_s: float = 30.0):
    """A ``distributed.Client`` of the scheduler at ``address`` (or a scheduler file).

    Raises
    ------
    ValueError
        When no scheduler answers there within ``timeout_s`` (the message says where).
    """
    try:
        from distributed import Client
    except ImportError as exc:   # pragma: no cover - a dependency of the project
        raise ValueError(f'--dask needs the distributed package ({exc})') from None
    kwargs = ({'scheduler_file': address} if os.path.isfile(address)
              else {'address': address})
    try:
        return Client(timeout=timeout_s, **kwargs)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f'--dask {address}: no Dask scheduler answers there '
                         f'({type(exc).__name__}: {exc})') from None


def _run_dask(jobs, address: str, record: Callable, stream=None):
    """Run ``jobs`` as tasks of the Dask cluster at ``address``; record each as it ends.

    One task per cell (``_attempt``, which never raises); a task lost with its worker
    comes back as that cell's failure.  On Ctrl-C the cells not yet finished are
    cancelled; the finished ones are already in the CSV.
    """
    from distributed import as_completed
    client = dask_client(address)
    try:
        workers = client.scheduler_info().get('workers', {})
        if stream is not None:
            stream.write(f'sweep: Dask scheduler {client.scheduler.address}, '
                         f'{len(workers)} workers\n')
        # pure=False: a cell retried after a failure must run again, not be looked up.
        pending = {client.submit(_attempt, *args, key=f'sweep-{cell.key}-{time.time_ns()}',
                                 pure=False, retries=0): cell for cell, args in jobs}
        try:
            for future in as_completed(pending):
                cell = pending[future]
                try:
                    outcome = future.result()
                except Exception as exc:   # the worker died, or the task was lost
                    outcome = {'key': cell.key, 'ok': False,
                               'error': f'{type(exc).__name__}: {exc}',
                               'traceback': traceback.format_exc()}
                record(cell, outcome)
        except BaseException:
            client.cancel(list(pending))
            raise
    finally:
        client.close()


def _check_grid_file(out_dir: str, grid: Grid, backend: str, cells: List[Cell]):
    """Write grid.yaml, refusing a folder whose backend or fixed settings differ."""
    path = os.path.join(out_dir, 'grid.yaml')
    fixed = None
    if cells:
        full = cells[0].scenario().to_dict()
        fixed = _plain({k: v for k, v in full.items() if k not in PARAM_COLUMNS})
    old = None
    if os.path.exists(path):
        with open(path) as handle:
            old = yaml.safe_load(handle) or {}
    if old:
        if old.get('backend') != backend:
            raise ValueError(f'{out_dir} holds a sweep run with backend '
                             f"{old.get('backend')!r}, not {backend!r}; use another folder")
        if fixed is not None and old.get('fixed') is not None and old['fixed'] != fixed:
            diff = sorted(k for k in set(fixed) | set(old['fixed'])
                          if fixed.get(k) != old['fixed'].get(k))
            detail = ', '.join(f"{k}: {old['fixed'].get(k)!r} there, {fixed.get(k)!r} here"
                               for k in diff)
            raise ValueError(f'{out_dir} holds a sweep with other fixed scenario settings '
                             f'({detail}); its rows would not be comparable: use another '
                             'folder, or the same settings (axes may differ)')
        if fixed is None:
            fixed = old.get('fixed')
    data = {'backend': backend, 'grid': grid.to_dict(), 'fixed': fixed}
    tmp = path + '.tmp'
    with open(tmp, 'w') as handle:
        yaml.safe_dump(data, handle, sort_keys=False)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


# ---- CSV files -------------------------------------------------------------------------

class _Appender:
    """Append rows to a CSV, writing the header to a new file; each row is fsync'ed."""

    def __init__(self, path: str, columns: Sequence[str]):
        self.path, self.columns = path, tuple(columns)
        self.handle = None
        self.writer = None

    def __enter__(self):
        new = not os.path.exists(self.path) or os.path.getsize(self.path) == 0
        self.handle = open(self.path, 'a', newline='')
        self.writer = csv.writer(self.handle)
        if new:
            self.writer.writerow(self.columns)
            self._sync()
        return self

    def write(self, row: Mapping):
        self.writer.writerow(_csv_strings(row, self.columns))
        self._sync()

    def _sync(self):
        self.handle.flush()
        os.fsync(self.handle.fileno())

    def __exit__(self, *exc):
        self.handle.close()


def _csv_strings(row: Mapping, columns: Optional[Sequence[str]] = None):
    """A row as the strings written to the CSV: a list for ``columns``, else a dict."""
    def text(v):
        return '' if v is None else repr(v) if isinstance(v, float) else str(v)
    if columns is None:
        return {k: text(v) for k, v in row.items()}
    return [text(row.get(c)) for c in columns]


def _write_csv(path: str, columns: Sequence[str], rows: Iterable[Mapping]):
    with open(path, 'w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        writer.writerows(_csv_strings(r, columns) for r in rows)


def _read_existing(path: str) -> List[dict]:
    """Rows of an existing sweep.csv, after dropping a half-written last line."""
    if not os.path.exists(path):
        return []
    with open(path, 'rb+') as handle:
        data = handle.read()
        if data and not data.endswith(b'\n'):
            # An interrupted write: the unfinished row is not a finished cell.
            handle.truncate(data.rfind(b'\n') + 1)
    with open(path, newline='') as handle:
        header = next(csv.reader(handle), None)
    if header is None:
        return []
    if tuple(header) != COLUMNS:
        raise ValueError(f'{path} has other columns than this version writes '
                         f'(missing: {sorted(set(COLUMNS) - set(header))}, extra: '
                         f'{sorted(set(header) - set(COLUMNS))}); use another folder')
    return read_rows(path)


def parse_value(text: Optional[str]):
    """Parse one CSV field back: '' -> None, 'True'/'False' -> bool, then int, float, str."""
    if text is None or text == '':
        return None
    if text in ('True', 'False'):
        return text == 'True'
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def read_row(row: Mapping[str, str]) -> dict:
    """A CSV row (strings) with every field parsed by :func:`parse_value`."""
    return {k: parse_value(v) for k, v in row.items()}


def read_rows(csv_path: str) -> List[dict]:
    """Read a sweep CSV (sweep.csv, failures.csv, skipped.csv) with numbers parsed back."""
    with open(csv_path, newline='') as handle:
        return [read_row(r) for r in csv.DictReader(handle)]


# ---- statistics ------------------------------------------------------------------------

#: Two-sided 95% Student t quantiles t_{0.975, df}, df = 1..30.
_T975 = (12.706205, 4.302653, 3.182446, 2.776445, 2.570582, 2.446912, 2.364624, 2.306004,
         2.262157, 2.228139, 2.200985, 2.178813, 2.160369, 2.144787, 2.131450, 2.119905,
         2.109816, 2.100922, 2.093024, 2.085963, 2.079614, 2.073873, 2.068658, 2.063899,
         2.059539, 2.055529, 2.051831, 2.048407, 2.045230, 2.042272)
_Z975 = 1.959963984540054


def t_quantile_975(df: int) -> float:
    """Student t quantile t_{0.975, df} for a two-sided 95% interval.

    A table for df <= 30; beyond, the Cornish-Fisher expansion about the normal
    quantile (Abramowitz and Stegun 26.7.5), accurate to better than 1e-5 there.
    """
    if df < 1:
        return float('nan')
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    g1 = (z ** 3 + z) / 4
    g2 = (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96
    g3 = (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384
    g4 = (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / 92160
    return z + g1 / df + g2 / df ** 2 + g3 / df ** 3 + g4 / df ** 4


def _number(value) -> Optional[float]:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None


def summarize(rows: Iterable[Mapping], by: Sequence[str] = GROUP_BY,
              metrics: Sequence[str] = SUMMARY_METRICS) -> List[dict]:
    """Mean, sample standard deviation, n and 95% CI half-width of ``metrics`` per group.

    Groups are the distinct values of the ``by`` columns, in order of first appearance.
    Per metric, missing and non-finite values are left out (so n may differ between
    metrics); booleans count as 0/1.  The CI half-width is t_{0.975, n-1} sd / sqrt(n);
    sd and CI are NaN for n < 2 and everything is NaN for n = 0.

    Returns
    -------
    list of dict
        The ``by`` values, then ``<metric>_mean``, ``_sd``, ``_n`` and ``_ci95`` for each.
    """
    groups: Dict[tuple, List[Mapping]] = {}
    for row in rows:
        groups.setdefault(tuple(row.get(b) for b in by), []).append(row)
    out = []
    for values, members in groups.items():
        entry = dict(zip(by, values))
        for m in metrics:
            xs = [x for x in (_number(r.get(m)) for r in members) if x is not None]
            n = len(xs)
            mean = sum(xs) / n if n else float('nan')
            sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1)) if n > 1 \
                else float('nan')
            ci = t_quantile_975(n - 1) * sd / math.sqrt(n) if n > 1 else float('nan')
            entry.update({f'{m}_mean': mean, f'{m}_sd': sd, f'{m}_n': n, f'{m}_ci95': ci})
        out.append(entry)
    return out


def format_summary(table: Sequence[Mapping], by: Sequence[str],
                   metrics: Sequence[str] = SUMMARY_METRICS) -> str:
    """A plain-text table: the ``by`` columns, then ``mean ± ci95`` of each metric, and n."""
    def num(x):
        return 'nan' if x is None or not math.isfinite(x) else f'{x:.4g}'
    header = list(by) + list(metrics) + ['n']
    lines = []
    for entry in table:
        cells = [str(entry[b]) for b in by]
        for m in metrics:
            ci = entry[f'{m}_ci95']
            cells.append(num(entry[f'{m}_mean']) + ('' if not math.isfinite(ci)
                                                    else f' ± {num(ci)}'))
        cells.append(str(max((entry[f'{m}_n'] for m in metrics), default=0)))
        lines.append(cells)
    widths = [max(len(h), *(len(r[i]) for r in lines)) if lines else len(h)
              for i, h in enumerate(header)]
    fmt = '  '.join(f'{{:<{w}}}' for w in widths)
    return '\n'.join([fmt.format(*header), fmt.format(*('-' * w for w in widths))]
                     + [fmt.format(*r) for r in lines])


# ---- progress --------------------------------------------------------------------------

def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return '?'
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f'{h}:{rest // 60:02d}:{rest % 60:02d}' if h else f'{rest // 60}:{rest % 60:02d}'


class _Progress:
    """``sweep: [####----] done/total cells, rate, ETA`` on a stream (a line each if no tty)."""

    def __init__(self, total: int, done: int, stream, enabled: bool):
        self.total, self.done, self.start_done = total, done, done
        self.failed = 0
        self.stream, self.enabled = stream, enabled
        self.tty = enabled and hasattr(stream, 'isatty') and stream.isatty()
        self.t0 = time.monotonic()

    def update(self, failed: bool = False):
        self.done += 1
        self.failed += bool(failed)
        self.draw()

    def draw(self):
        if not self.enabled:
            return
        width = 30
        frac = self.done / self.total if self.total else 1.0
        bar = '#' * int(width * frac) + '-' * (width - int(width * frac))
        ran = self.done - self.start_done
        elapsed = time.monotonic() - self.t0
        rate = ran / elapsed if elapsed > 0 and ran else float('nan')
        eta = (self.total - self.done) / rate if ran else float('nan')
        failed = f', {self.failed} failed' if self.failed else ''
        per_min = f'{rate * 60:.1f}' if math.isfinite(rate) else '?'
        text = (f'sweep: [{bar}] {self.done}/{self.total} cells{failed} '
                f'({per_min}/min, elapsed {_clock(elapsed)}, ETA {_clock(eta)})')
        self.stream.write(('\r' + text) if self.tty else text + '\n')
        self.stream.flush()

    def close(self):
        if self.tty:
            self.stream.write('\n')
            self.stream.flush()


# ---- command line ----------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='wasser sweep',
        description='Run a grid of scenarios and score each into OUT/sweep.csv; rerun the '
                    'same command to resume an interrupted sweep.')
    defaults = Grid()
    p.add_argument('--grid', help='grid YAML file (axes, base, scenario); flags override it')
    p.add_argument('--scenario', help='scenario YAML file: the base of every cell')
    p.add_argument('--tasks', help=f'comma list of {", ".join(TASKS)} '
                                   f'(default: {",".join(defaults.tasks)})')
    p.add_argument('--controllers', help=f'comma list of {", ".join(CONTROLLERS)} '
                                         f'(default: {",".join(defaults.controllers)})')
    p.add_argument('--beliefs', help="comma list of 'ekf' and 'raw' (default: ekf)")
    p.add_argument('--noise', help='comma list of fix standard deviations [m] '
                                   f'(default: {",".join(map(str, defaults.noises))})')
    p.add_argument('--robots', help='comma list or ranges of team sizes, e.g. 5,10 '
                                    f'(default: {",".join(map(str, defaults.robots))})')
    p.add_argument('--seeds', help='comma list or ranges, e.g. 0-19 '
                                   f'(default: {",".join(map(str, defaults.seeds))})')
    p.add_argument('--steps', type=int,
                   help=f"steps per run (default: the scenario's, else "
                        f"{Scenario.__dataclass_fields__['steps'].default})")
    p.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                   help='fixed scenario override (YAML value); repeatable')
    p.add_argument('--backend', choices=BACKENDS, default='reference',
                   help='reference: the in-process reference runner; ros: each cell '
                        'through the ROS system, recorded (default: reference)')
    p.add_argument('--workers', type=int,
                   help='parallel processes (default: cores; 1 for --backend ros)')
    p.add_argument('--dask', metavar='SCHEDULER_ADDRESS',
                   help='run the cells on a Dask distributed cluster: the scheduler '
                        "address (tcp://host:8786) or its --scheduler-file (default: "
                        'the local pool of --workers processes)')
    p.add_argument('--out', required=True, help='sweep folder (created; reused to resume)')
    p.add_argument('--by', default=','.join(GROUP_BY),
                   help=f'columns grouping the summary table (default: {",".join(GROUP_BY)})')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    return p


def grid_from_args(args: argparse.Namespace) -> Grid:
    """The grid of parsed command-line options (over ``--grid``'s file, if any)."""
    data = {}
    if args.grid:
        with open(args.grid) as handle:
            data = yaml.safe_load(handle) or {}
        if 'grid' in data:
            data = data['grid']
        data = dict(data)
    # A flag replaces the file's axis whatever alias the file used.
    flags = {'tasks': args.tasks, 'controllers': args.controllers, 'beliefs': args.beliefs,
             'noises': args.noise, 'robots': args.robots, 'seeds': args.seeds}
    for attr, value in flags.items():
        if value is not None:
            for alias in [k for k, a in _GRID_ALIASES.items() if a == attr]:
                data.pop(alias, None)
            data[attr] = value
    base = dict(data.get('base') or {})
    for item in args.set:
        name, sep, value = item.partition('=')
        if not sep:
            raise ValueError(f'--set {item!r}: expected FIELD=VALUE')
        base[name.strip()] = yaml.safe_load(value)
    if args.steps is not None:
        base['steps'] = args.steps
    data['base'] = base
    if args.scenario:
        data['scenario'] = args.scenario
    return grid_from_dict(data)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``wasser sweep ...``: run (or resume) a sweep and print its summary table."""
    args = build_parser().parse_args(argv)
    try:
        grid = grid_from_args(args)
    except (ValueError, OSError, yaml.YAMLError) as exc:
        print(f'wasser sweep: {exc}', file=sys.stderr)
        return 2
    n_cells = len(grid.cells())
    where = f'Dask cluster {args.dask}' if args.dask else 'local pool'
    print(f'sweep: {n_cells} cells, backend {args.backend}, on the {where}; output in '
          f'{args.out}', file=sys.stderr)
    try:
        rows = run_sweep(grid, args.out, backend=args.backend, workers=args.workers,
                         progress=not args.no_progress, dask=args.dask)
    except ValueError as exc:
        print(f'wasser sweep: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'\nwasser sweep: interrupted; finished cells are in {args.out}/sweep.csv; '
              'rerun the same command to resume', file=sys.stderr)
        return 130
    by = [b for b in args.by.split(',') if b]
    print(format_summary(summarize(rows, by=by), by))
    print(f'sweep: {len(rows)} of {n_cells} cells finished, {len(rows.skipped)} skipped '
          f'(invalid scenario, see skipped.csv), {len(rows.failures)} failed in this run '
          '(see failures.csv)', file=sys.stderr)
    if not rows and rows.skipped and len(rows.skipped) == n_cells:
        return 2
    return 1 if rows.failures else 0


if __name__ == '__main__':
    sys.exit(main())
