"""`wasser ps`, `wasser echo` and `wasser estop`: the run registry, and live runs.

The registry tests need no ROS. The live test starts ``wasser run --backend bridge``
in the background on a domain of its own (loopback only) with the fake fleet of
test_bridge behind it, then uses the three tools as the README tells a user to: the
run's processes and pids, the agents' commands, and an e-stop that holds every
base at zero until it is released. A second live test does the same to a simulated
run (``wasser run --mode realtime``) and judges it by the simulator's ground truth.
Every wait polls with a deadline, and every process started is ended by PID.
"""
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

import pytest
from test_bridge import TRIANGLE, fleet_files

from wasser_sim.launch import DomainReservation, ros_env
from wasser_sim.run_registry import (RUN_FILE, RunNotFound, RunRecord, find_run, live_runs,
                                     read_run, start_ticks)

ROOT = pathlib.Path(__file__).resolve().parents[1]
WASSER = str(ROOT / 'scripts' / 'wasser')


@pytest.fixture
def registry(tmp_path, monkeypatch):
    """A registry of live runs of this test alone (under its own TMPDIR)."""
    monkeypatch.setattr(tempfile, 'tempdir', str(tmp_path / 'tmp'))
    os.makedirs(tmp_path / 'tmp')
    return tmp_path


# ------------------------------------------------------------------ registry


def test_live_runs_are_found_newest_first_and_ended_ones_are_not(registry):
    env = {'ROS_DOMAIN_ID': '117', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'HOME': '/nowhere'}
    old = RunRecord(str(registry / 'old'), env, backend='sim')
    old.add_process('simulator', 4242)
    new = RunRecord(str(registry / 'new'), {**env, 'ROS_DOMAIN_ID': '118'}, backend='bridge')
    assert [r['out_dir'] for r in live_runs()] == [str(registry / 'new'),
                                                   str(registry / 'old')]
    assert find_run()['domain_id'] == 118
    run = find_run(str(registry / 'old'))
    assert run['processes'] == [{'name': 'simulator', 'pid': 4242}]
    assert run['ros_env'] == {'ROS_DOMAIN_ID': '117',
                              'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    new.close('finished')
    assert read_run(str(registry / 'new'))['state'] == 'finished'
    assert find_run()['domain_id'] == 117
    with pytest.raises(RunNotFound, match='not live'):
        find_run(str(registry / 'new'))
    old.close('interrupted')
    with pytest.raises(RunNotFound, match='no live run'):
        find_run()
    with pytest.raises(RunNotFound, match=f'no {RUN_FILE}'):
        find_run(str(registry / 'nothing here'))


def test_a_recycled_pid_is_not_taken_for_a_killed_run(registry):
    record = RunRecord(str(registry / 'run'), {'ROS_DOMAIN_ID': '120'})
    path = registry / 'run' / RUN_FILE
    data = json.loads(path.read_text())
    data['orchestrator']['start_ticks'] = start_ticks(os.getpid()) - 1
    path.write_text(json.dumps(data))
    assert live_runs() == []
    record.close('finished')


# ------------------------------------------------------------------ tools, no team


def _wasser(*args, env=None, limit_s=60):
    return subprocess.run([WASSER, *args], capture_output=True, text=True, env=env,
                          timeout=limit_s, stdin=subprocess.DEVNULL)


def test_estop_on_a_simulated_run_says_nothing_listens(registry):
    # A live run.json with no e-stop topic (as run_team wrote before the simulator
    # listened to one), this test process standing in for the run.
    record = RunRecord(str(registry / 'run'), {'ROS_DOMAIN_ID': '121'}, backend='sim',
                       estop_topic=None)
    try:
        done = _wasser('estop', '--run', str(registry / 'run'))
    finally:
        record.close('finished')
    assert done.returncode == 2, done.stderr
    assert 'has no e-stop: the simulator does not listen to an e-stop' in done.stderr
    assert f'kill {os.getpid()}' in done.stderr


def test_estop_of_a_run_is_not_sent_until_its_backend_listens(registry):
    # A viewer subscribes to the e-stop; the run's bridge does not (not up, or not yet
    # discovered): sent now, the volatile e-stop would never reach the bridge.
    reservation = DomainReservation()
    env = ros_env(reservation.domain_id)
    viewer = subprocess.Popen([sys.executable, '-c', (
        'import rclpy, std_msgs.msg as m; from rclpy.qos import QoSProfile, '
        'ReliabilityPolicy as R; rclpy.init(); n = rclpy.create_node("viewer"); '
        'n.create_subscription(m.Bool, "/wasser/estop", print, '
        'QoSProfile(depth=10, reliability=R.RELIABLE)); print("up", flush=True); '
        'rclpy.spin(n)')], env=env, stdout=subprocess.PIPE, text=True,
        stdin=subprocess.DEVNULL)
    record = RunRecord(str(registry / 'run'), env, backend='bridge',
                       estop_topic='/wasser/estop')
    try:
        assert viewer.stdout.readline().strip() == 'up'
        stop = _wasser('estop', '--run', str(registry / 'run'), '--wait', '3')
    finally:
        record.close('finished')
        viewer.kill()
        viewer.wait(timeout=10)
        reservation.release()
    assert stop.returncode == 1, stop.stdout + stop.stderr
    assert '/bridge does not subscribe to /wasser/estop' in stop.stderr, stop.stderr
    assert '/viewer do' in stop.stderr and 'the e-stop was not sent' in stop.stderr


def test_echo_and_estop_on_an_empty_domain_fail_saying_why():
    reservation = DomainReservation()
    env = ros_env(reservation.domain_id)
    try:
        echo = _wasser('echo', '/robot_0/cmd_vel', '--domain-id', str(reservation.domain_id),
                       '--wait', '1', env=env)
        stop = _wasser('estop', '--domain-id', str(reservation.domain_id), '--wait', '1',
                       env=env)
    finally:
        reservation.release()
    assert echo.returncode == 1 and 'no publisher of /robot_0/cmd_vel' in echo.stderr
    assert stop.returncode == 1 and 'the e-stop reached no one' in stop.stderr


# ------------------------------------------------------------------ a live bridge run


def _poll(what, ok, limit_s, *procs):
    """Call ``what()`` until ``ok(result)``; fail (saying what) after ``limit_s``."""
    deadline = time.monotonic() + limit_s
    while True:
        result = what()
        if ok(result):
            return result
        for p in procs:
            if p.poll() is not None:
                pytest.fail(f'{p.args[0]} ended early with {p.returncode} while waiting')
        if time.monotonic() > deadline:
            pytest.fail(f'not within {limit_s} s: last {result!r}')
        time.sleep(0.2)


def _commands(env, run, topic, n):
    """(v, omega) of the next ``n`` messages on ``topic``, through ``wasser echo``."""
    done = _wasser('echo', topic, '-n', str(n), '--run', run, env=env, limit_s=30)
    assert done.returncode == 0, done.stderr
    msgs = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(msgs) == n
    return [(m['linear']['x'], m['angular']['z']) for m in msgs]


def _cmdline(pid):
    return open(f'/proc/{pid}/cmdline', 'rb').read().split(b'\0')


@pytest.mark.timeout(150)
def test_ps_echo_and_estop_on_a_live_bridge_run(tmp_path):
    reservation = DomainReservation()
    env = ros_env(reservation.domain_id)      # loopback only, this domain alone
    robots_file, [(_, fleet_argv)] = fleet_files(tmp_path, TRIANGLE)
    out = str(tmp_path / 'run')
    fleet = subprocess.Popen(fleet_argv, env=env, stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    run = subprocess.Popen([WASSER, 'run', '--backend', 'bridge', '--robots-file',
                            str(robots_file), '--duration', '120', '--no-record',
                            '--domain-id', str(reservation.domain_id), '--out', out],
                           env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, start_new_session=True)
    pids = []
    try:
        bridge_log = pathlib.Path(out) / 'logs' / 'bridge.log'
        _poll(lambda: bridge_log.exists() and b'team connected' in bridge_log.read_bytes(),
              bool, 90, run, fleet)

        # ps: every process of the run, with the pids the kernel knows them by.
        ps = _wasser('ps', '--run', out, '--json', env=env)
        assert ps.returncode == 0, ps.stderr
        rows = {r['name']: r for r in map(json.loads, ps.stdout.splitlines())}
        pids = [r['pid'] for r in rows.values()]
        assert set(rows) == {'wasser run', 'monitor', 'robot_0', 'robot_1', 'robot_2',
                             'bridge'}
        assert all(r['alive'] for r in rows.values()), rows
        assert rows['wasser run']['pid'] == run.pid
        assert b'wasser_sim.bridge_node' in _cmdline(rows['bridge']['pid'])
        assert b'__ns:=/robot_1' in _cmdline(rows['robot_1']['pid'])
        one = _wasser('ps', '--run', out, '--pid', 'robot_1', env=env)
        assert one.stdout.strip() == str(rows['robot_1']['pid'])
        table = _wasser('ps', '--run', out, env=env).stdout
        assert f'ROS_DOMAIN_ID {reservation.domain_id} (loopback only)' in table

        # echo: the agents' commands, one JSON line each.
        assert len(_commands(env, out, '/robot_0/cmd_vel', 3)) == 3

        # estop: the bridge holds every base at zero; the bases stand still.
        stop = _wasser('estop', '--run', out, env=env)
        assert stop.returncode == 0, stop.stderr
        assert 'e-stop engaged on /wasser/estop' in stop.stdout and '/bridge' in stop.stdout
        for i in range(3):
            assert set(_commands(env, out, f'/tb3_{i}/cmd_vel', 5)) == {(0.0, 0.0)}
        truth = _wasser('echo', '/tb3_0/ground_truth', '-n', '10', '--run', out, env=env)
        xs = {(m['pose']['pose']['position']['x'], m['pose']['pose']['position']['y'])
              for m in map(json.loads, truth.stdout.splitlines())}
        assert len(xs) == 1, xs         # ten true poses over 0.25 s, all one

        # release: the agents' commands reach the bases again.
        go = _wasser('estop', '--release', '--run', out, env=env)
        assert go.returncode == 0 and 'e-stop released' in go.stdout, go.stderr
        _poll(lambda: [c for i in range(3) for c in _commands(env, out, f'/tb3_{i}/cmd_vel', 5)
                       if c != (0.0, 0.0)], bool, 30, run)

        # SIGTERM ends the run as `timeout` would: every process stops.
        os.kill(run.pid, signal.SIGTERM)
        assert run.wait(timeout=60) == 143, run.stdout.read().decode()[-2000:]
        _poll(lambda: [p for p in pids if start_ticks(p) is not None], lambda left: not left,
              30)
        assert read_run(out)['state'] == 'interrupted'
    finally:
        for proc in (run, fleet):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        for pid in pids:
            if start_ticks(pid) is not None and pid != os.getpid():
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        reservation.release()


# ------------------------------------------------------------------ a live simulated run


def _ground_truth(env, run, n_robots, count):
    """The next ``count`` ground-truth messages of every robot: (stamp [ns], x, y, yaw-q, v, w).

    One ``wasser echo`` per robot, all at once, so that they cover the same stretch.
    """
    procs = [subprocess.Popen([WASSER, 'echo', f'/robot_{i}/ground_truth', '-n', str(count),
                               '--run', run], env=env, stdin=subprocess.DEVNULL,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(n_robots)]
    try:
        outs = [p.communicate(timeout=30) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    rows = []
    for p, (stdout, stderr) in zip(procs, outs):
        assert p.returncode == 0, stderr
        msgs = [json.loads(line) for line in stdout.splitlines()]
        assert len(msgs) == count
        rows.append([(m['header']['stamp']['sec'] * 10**9 + m['header']['stamp']['nanosec'],
                      m['pose']['pose']['position']['x'], m['pose']['pose']['position']['y'],
                      m['pose']['pose']['orientation']['z'], m['twist']['twist']['linear']['x'],
                      m['twist']['twist']['angular']['z']) for m in msgs])
    return rows


@pytest.mark.timeout(90)
def test_estop_holds_every_simulated_robot_still_until_released(tmp_path):
    # The world adds process noise to every robot at every step, commanded or not
    # (world.World.apply): without it, a robot commanded zero stays exactly put.
    scenario = tmp_path / 'still.yaml'
    scenario.write_text('process_noise: 0.0\nprocess_heading_noise: 0.0\n')
    reservation = DomainReservation()
    env = ros_env(reservation.domain_id)      # loopback only, this domain alone
    out = str(tmp_path / 'run')
    run = subprocess.Popen([WASSER, 'run', str(scenario), '--robots', '3', '--steps',
                            '100000', '--mode', 'realtime', '--no-record',
                            '--domain-id', str(reservation.domain_id), '--out', out],
                           env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, start_new_session=True)
    pids = []
    try:
        sim_log = pathlib.Path(out) / 'logs' / 'simulator.log'
        _poll(lambda: sim_log.exists() and b'team connected' in sim_log.read_bytes(),
              bool, 45, run)
        ps = _wasser('ps', '--run', out, '--json', env=env)
        assert ps.returncode == 0, ps.stderr
        pids = [json.loads(line)['pid'] for line in ps.stdout.splitlines()]

        # estop: the simulator listens (exit 0, not 2) and integrates zero for everyone.
        stop = _wasser('estop', '--run', out, env=env)
        assert stop.returncode == 0, stop.stderr
        assert 'e-stop engaged on /wasser/estop' in stop.stdout, stop.stdout
        assert '/simulator' in stop.stdout, stop.stdout
        held = _ground_truth(env, out, 3, 30)           # about 1 s at 1/dt = 30 Hz
        for rows in held:
            stamps = [r[0] for r in rows]
            assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps   # still stepping
            assert {r[4:] for r in rows} == {(0.0, 0.0)}                     # applied: zero
            first = rows[0][1:4]
            assert max(abs(a - b) for r in rows for a, b in zip(r[1:4], first)) < 1e-9, rows

        # release: the agents' commands move the robots again.
        go = _wasser('estop', '--release', '--run', out, env=env)
        assert go.returncode == 0 and 'e-stop released' in go.stdout, go.stderr

        def moved():
            return [i for i, rows in enumerate(_ground_truth(env, out, 3, 10))
                    if max(abs(a - b) for r in rows for a, b in
                           zip(r[1:4], held[i][0][1:4])) > 1e-6
                    and any(r[4:] != (0.0, 0.0) for r in rows)]
        _poll(moved, lambda m: m == [0, 1, 2], 30, run)
        log = sim_log.read_text()
        assert log.count('e-stop engaged') == 1 and log.count('e-stop released') == 1, log
        # The agents followed the simulator's latched state (held: commanding zero and
        # predicting their robots still), then its release.
        for i in range(3):
            agent_log = (pathlib.Path(out) / 'logs' / f'robot_{i}.log').read_text()
            assert agent_log.count('e-stop engaged: commanding zero') == 1, agent_log[-2000:]
            assert agent_log.count('e-stop released') == 1, agent_log[-2000:]

        # SIGTERM ends the run: every process stops.
        os.kill(run.pid, signal.SIGTERM)
        assert run.wait(timeout=60) == 143, run.stdout.read().decode()[-2000:]
        _poll(lambda: [p for p in pids if start_ticks(p) is not None], lambda left: not left,
              30)
        assert read_run(out)['state'] == 'interrupted'
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
        for pid in pids:
            if start_ticks(pid) is not None and pid != os.getpid():
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        reservation.release()


if __name__ == '__main__':
    sys.exit(pytest.main([__file__, '-v']))
