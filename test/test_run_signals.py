"""Stopping `wasser run` any way stops every process of the run and finishes the bag.

`timeout`, systemd and CI stop a program with SIGTERM; a closed terminal sends SIGHUP;
an orchestrator can also be SIGKILLed. Each case: start a real run, wait (bounded) until
the team steps, stop the orchestrator, then require that no process of the run is left
(found by the run folder in their command lines) and that the bag has its metadata.
"""
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
from rosproc import live_processes

ROOT = pathlib.Path(__file__).resolve().parents[1]
WASSER = str(ROOT / 'scripts' / 'wasser')


def _run_pids(out_dir: str):
    """PIDs of live processes whose command line names the run folder (its children)."""
    return [pid for pid, cmd in live_processes()
            if any(out_dir.encode() in part for part in cmd[1:])
            and b'wasser' in b' '.join(cmd) and b'timeout' not in cmd[0]]


def _wait_until_stepping(out_dir: str, proc, limit_s: float = 120.0):
    log = os.path.join(out_dir, 'logs', 'simulator.log')
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if os.path.exists(log) and b'/100000 (' in open(log, 'rb').read():
            return
        if proc.poll() is not None:
            pytest.fail(f'the run ended early (rc {proc.returncode})')
        time.sleep(0.1)
    pytest.fail('the team did not start stepping in time')


def _wait_gone(out_dir: str, limit_s: float = 60.0):
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        left = _run_pids(out_dir)
        if not left:
            return []
        time.sleep(0.2)
    return _run_pids(out_dir)


def _start(out_dir: str, prefix=()):
    argv = list(prefix) + [WASSER, 'run', '--robots', '2', '--steps', '100000',
                           '--out', out_dir]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def _cleanup(out_dir: str, proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    for pid in _run_pids(out_dir):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.parametrize('sig,rc', [(signal.SIGTERM, 143), (signal.SIGHUP, 129),
                                    (signal.SIGINT, 130)])
def test_a_signal_to_the_orchestrator_stops_every_process(tmp_path, sig, rc):
    out = str(tmp_path / 'run')
    proc = _start(out)
    try:
        _wait_until_stepping(out, proc)
        assert len(_run_pids(out)) >= 3          # simulator, agents, recorder, viz
        os.kill(proc.pid, sig)
        assert proc.wait(timeout=90) == rc, proc.stderr.read().decode()[-2000:]
        assert _wait_gone(out, 10.0) == []
        assert (pathlib.Path(out) / 'bag' / 'metadata.yaml').exists()
    finally:
        _cleanup(out, proc)


def test_timeout_as_a_user_runs_it_leaves_nothing_behind(tmp_path):
    out = str(tmp_path / 'run')
    proc = _start(out, prefix=('timeout', '25'))
    try:
        assert proc.wait(timeout=150) == 124      # timeout's own code: it sent SIGTERM
        assert _wait_gone(out, 10.0) == []
        assert (pathlib.Path(out) / 'bag' / 'metadata.yaml').exists()
    finally:
        _cleanup(out, proc)


def test_a_sigkilled_orchestrator_takes_its_processes_with_it(tmp_path):
    out = str(tmp_path / 'run')
    proc = _start(out)
    try:
        _wait_until_stepping(out, proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        # The kernel sends each child SIGTERM (PR_SET_PDEATHSIG): the recorder closes its bag.
        assert _wait_gone(out, 60.0) == []
        assert (pathlib.Path(out) / 'bag' / 'metadata.yaml').exists()
    finally:
        _cleanup(out, proc)


def test_a_child_that_ignores_sigterm_is_reaped_when_the_orchestrator_is_killed(tmp_path):
    """Fast DDS can spin for good in shutdown: the reaper SIGKILLs what SIGTERM left."""
    marker = str(tmp_path / 'stubborn')
    orchestrator = (
        'import sys, time\n'
        'from wasser_sim.launch import ProcessGroup\n'
        'g = ProcessGroup(env=dict(__import__("os").environ), grace_s=1.0)\n'
        'g.start("stubborn", [sys.executable, "-c", "import signal, sys, time; '
        'signal.signal(signal.SIGTERM, signal.SIG_IGN); open(sys.argv[1] + \'.ready\', '
        '\'w\').close(); time.sleep(600)", sys.argv[1]])\n'
        'while not __import__("os").path.exists(sys.argv[1] + ".ready"):\n'
        '    time.sleep(0.05)\n'
        'print("started", flush=True)\n'
        'time.sleep(600)\n')
    proc = subprocess.Popen([sys.executable, '-c', orchestrator, marker],
                            stdout=subprocess.PIPE, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == b'started'
        assert len(set(_run_pids_any(marker)) - {proc.pid}) == 1   # the stubborn child
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while _run_pids_any(marker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _run_pids_any(marker) == []
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in _run_pids_any(marker):
            os.kill(pid, signal.SIGKILL)


def _run_pids_any(token: str):
    """Live processes with ``token`` as an argument."""
    return [pid for pid, cmd in live_processes() if token.encode() in cmd[1:]]


if __name__ == '__main__':
    sys.exit(pytest.main([__file__, '-v']))
