"""Where a live run can be found: ``<run folder>/run.json`` and a registry of live runs.

A run writes ``run.json`` into its folder as it starts: its ROS domain and the
discovery settings of its processes, the orchestrator's PID and the name and PID of
every process it started, its backend, mode and e-stop topic.  While it lives, a
pointer to the folder sits in the registry (``$TMPDIR/wasser-runs``); ``wasser ps``,
``wasser echo`` and ``wasser estop`` read them to reach the run's domain without a
``ros2`` CLI.  A run is live while its orchestrator is: same PID *and* same start
time (``/proc/<pid>/stat``), so a recycled PID never passes for it.
"""
import json
import os
import tempfile
import time
from typing import Dict, List, Optional

#: File a run writes into its folder.
RUN_FILE = 'run.json'
#: The ROS environment variables a tool needs to reach a run's processes.
ROS_ENV_KEYS = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS',
                'ROS_DISCOVERY_SERVER', 'RMW_IMPLEMENTATION', 'ROS_LOCALHOST_ONLY')


class RunNotFound(LookupError):
    """No live run matches; the message says what was looked for."""


def registry_dir() -> str:
    """Folder of the pointers to live runs (one file per orchestrator)."""
    return os.path.join(tempfile.gettempdir(), 'wasser-runs')


def start_ticks(pid: int) -> Optional[int]:
    """Start time of ``pid`` in clock ticks since boot (``/proc``), None if it is gone."""
    try:
        with open(f'/proc/{pid}/stat', 'rb') as handle:
            fields = handle.read().rsplit(b')', 1)[1].split()
    except (OSError, IndexError):
        return None
    if fields[0] == b'Z':
        return None        # a zombie has ended; only its parent has not reaped it
    return int(fields[19])


def _write_json(path: str, data: dict) -> None:
    tmp = f'{path}.{os.getpid()}.tmp'
    with open(tmp, 'w') as handle:
        json.dump(data, handle, indent=1)
    os.replace(tmp, path)


class RunRecord:
    """The ``run.json`` of one run and its registry entry, kept up to date by the run.

    Parameters
    ----------
    out_dir : str
        The run folder.
    env : dict
        The environment of the run's processes (its ROS keys are recorded).
    **info
        Recorded as they are: ``backend``, ``mode``, ``estop_topic``, ``n_robots`` ...
    """

    def __init__(self, out_dir: str, env: Dict[str, str], **info):
        os.makedirs(out_dir, exist_ok=True)
        self.path = os.path.join(os.path.abspath(out_dir), RUN_FILE)
        pid = os.getpid()
        self.data = {
            'out_dir': os.path.abspath(out_dir),
            'domain_id': int(env['ROS_DOMAIN_ID']),
            'ros_env': {k: env[k] for k in ROS_ENV_KEYS if k in env},
            'orchestrator': {'pid': pid, 'start_ticks': start_ticks(pid)},
            'started': time.time(),
            'state': 'running',
            'processes': [],
            **info,
        }
        # One orchestrator may hold several runs (threads, a sweep): one pointer each.
        self._pointer = os.path.join(registry_dir(), f'{pid}-{time.monotonic_ns()}.json')
        self._save()
        os.makedirs(registry_dir(), exist_ok=True)
        _write_json(self._pointer, {'out_dir': self.data['out_dir'],
                                    'orchestrator': self.data['orchestrator']})

    def add_process(self, name: str, pid: int) -> None:
        """Record a started process."""
        self.data['processes'].append({'name': name, 'pid': int(pid)})
        self._save()

    def close(self, state: str, exit_code: Optional[int] = None) -> None:
        """Mark the run ended (``finished``, ``failed``, ``interrupted``); leave the registry."""
        self.data.update(state=state, ended=time.time())
        if exit_code is not None:
            self.data['exit_code'] = int(exit_code)
        self._save()
        try:
            os.unlink(self._pointer)
        except OSError:
            pass

    def _save(self):
        _write_json(self.path, self.data)


def read_run(folder: str) -> dict:
    """The ``run.json`` of ``folder`` (a run folder, or the file itself)."""
    path = folder if os.path.basename(folder) == RUN_FILE else os.path.join(folder, RUN_FILE)
    try:
        with open(path) as handle:
            return json.load(handle)
    except OSError:
        raise RunNotFound(f'no {RUN_FILE} in {folder}: not a folder of wasser run') from None
    except ValueError as exc:
        raise RunNotFound(f'{path} is not readable: {exc}') from None


def is_live(run: dict) -> bool:
    """Whether the run's orchestrator is still the process that wrote ``run``."""
    orch = run.get('orchestrator') or {}
    ticks = start_ticks(int(orch.get('pid', 0))) if orch.get('pid') else None
    return ticks is not None and ticks == orch.get('start_ticks') \
        and run.get('state') == 'running'


def live_runs() -> List[dict]:
    """Every live run on this machine, newest first."""
    runs = []
    try:
        entries = os.listdir(registry_dir())
    except OSError:
        return []
    for entry in entries:
        if not entry.endswith('.json'):
            continue
        path = os.path.join(registry_dir(), entry)
        try:
            with open(path) as handle:
                pointer = json.load(handle)
            orch = pointer['orchestrator']
            if start_ticks(int(orch['pid'])) != orch['start_ticks']:
                # Left by a killed orchestrator; pointer names are never reused.
                os.unlink(path)
                continue
            run = read_run(pointer['out_dir'])
        except (OSError, ValueError, KeyError, TypeError, RunNotFound):
            continue
        if is_live(run):
            runs.append(run)
    return sorted(runs, key=lambda r: r.get('started', 0.0), reverse=True)


def find_run(folder: Optional[str] = None) -> dict:
    """The run of ``folder``, else the newest live run.

    Raises
    ------
    RunNotFound
        When ``folder`` holds no run.json or its run has ended, or no run is live.
    """
    if folder is not None:
        run = read_run(folder)
        if not is_live(run):
            raise RunNotFound(f'the run in {run.get("out_dir", folder)} is not live '
                              f'(state {run.get("state")!r}, orchestrator pid '
                              f'{(run.get("orchestrator") or {}).get("pid")} gone)')
        return run
    runs = live_runs()
    if not runs:
        raise RunNotFound('no live run on this machine (start one with wasser run, '
                          'or name the domain with --domain-id)')
    return runs[0]


def process_info(pid: int) -> Optional[dict]:
    """State, CPU seconds and resident memory of a live process (``/proc``), or None."""
    try:
        with open(f'/proc/{pid}/stat', 'rb') as handle:
            fields = handle.read().rsplit(b')', 1)[1].split()
        with open(f'/proc/{pid}/status', 'rb') as handle:
            status = handle.read().decode(errors='replace')
    except (OSError, IndexError):
        return None
    if fields[0] == b'Z':
        return None
    ticks = os.sysconf('SC_CLK_TCK')
    rss_kb = next((int(line.split()[1]) for line in status.splitlines()
                   if line.startswith('VmRSS:')), 0)
    return {'state': fields[0].decode(), 'cpu_s': (int(fields[11]) + int(fields[12])) / ticks,
            'rss_mb': rss_kb / 1024.0}
