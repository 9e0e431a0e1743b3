"""Discovery through a Fast DDS discovery server (issue 13): a run starts its own server on
a port of its own domain, every node connects through it, and the server is gone after.

The system tests run real processes on a private domain, bounded in time; every process
is ended by PID (run_team's ProcessGroup).
"""
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from wasser_eval.bag import read_bag
from wasser_eval.run_data import from_bag
from wasser_sim.launch import (MAX_DOMAIN_ID, SERVER_PREFIX, discovery_port,
                               discovery_server_argv, ros_env, with_discovery_server,
                               write_discovery_profiles)
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario
from wasser_sim.team import (LOOPBACK_MAX_PROCESSES, MAX_AGENT_PROCESSES, resolve_discovery,
                             run_team)

ROOT = pathlib.Path(__file__).resolve().parents[1]
WASSER = str(ROOT / 'scripts' / 'wasser')


def _server_alive(pid: int) -> bool:
    """Whether ``pid`` is still a live discovery server (not a recycled pid, not a zombie)."""
    try:
        cmd = open(f'/proc/{pid}/cmdline', 'rb').read()
        state = open(f'/proc/{pid}/stat', 'rb').read().rsplit(b')', 1)[1].split()[0]
    except OSError:
        return False
    return b'fast-discovery-server' in cmd and state != b'Z'


def _pids(out_dir) -> dict:
    with open(os.path.join(out_dir, 'run.json')) as handle:
        return {p['name']: p['pid'] for p in json.load(handle)['processes']}


def test_each_domain_has_its_own_server_port_outside_every_participant_port():
    ports = [discovery_port(d) for d in range(MAX_DOMAIN_ID + 1)]
    assert len(set(ports)) == len(ports) and max(ports) < 65536
    for d in (0, 100, MAX_DOMAIN_ID):
        base = 7400 + 250 * d
        # Multicast at +0/+1, participant k's unicast at +10+2k/+11+2k.
        assert base + 1 < discovery_port(d) < base + 10
    with pytest.raises(ValueError):
        discovery_port(MAX_DOMAIN_ID + 1)


def test_agents_are_plain_clients_and_graph_readers_super_clients(tmp_path):
    import xml.etree.ElementTree as ET
    clients, server = write_discovery_profiles(str(tmp_path), 7002)
    base = ros_env(120, base={'ROS_SUPER_CLIENT': 'TRUE'})
    reader = with_discovery_server(base, '127.0.0.1:7002', profile=clients)
    agent = with_discovery_server(base, '127.0.0.1:7002', super_client=False, profile=clients)
    assert reader['ROS_DISCOVERY_SERVER'] == agent['ROS_DISCOVERY_SERVER'] == '127.0.0.1:7002'
    assert reader['ROS_SUPER_CLIENT'] == 'TRUE' and 'ROS_SUPER_CLIENT' not in agent
    assert reader['FASTRTPS_DEFAULT_PROFILES_FILE'] == agent['FASTRTPS_DEFAULT_PROFILES_FILE'] \
        == clients
    # The profiles: loopback-only sockets, big shared-memory queues; the server's is server 0.
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    for path in (clients, server):
        root = ET.parse(path).getroot()
        assert root.find('.//f:interfaceWhiteList/f:address', ns).text == '127.0.0.1'
        assert int(root.find('.//f:port_queue_capacity', ns).text) >= 2048
    root = ET.parse(server).getroot()
    assert root.find('.//f:discoveryProtocol', ns).text == 'SERVER'
    assert root.find('.//f:prefix', ns).text == SERVER_PREFIX
    assert root.find('.//f:metatrafficUnicastLocatorList//f:port', ns).text == '7002'
    used = [t.text for t in ET.parse(clients).getroot().findall(
        './/f:userTransports/f:transport_id', ns)]
    assert used == ['wasser_shm', 'wasser_udp']
    # Many processes: UDP on the loopback only, for the server and the clients.
    for path in write_discovery_profiles(str(tmp_path / 'udp'), 7002, shared_memory=False):
        assert [t.text for t in ET.parse(path).getroot().findall(
            './/f:userTransports/f:transport_id', ns)] == ['wasser_udp']
    argv, env = discovery_server_argv(server)
    assert os.path.exists(argv[0]) and argv[1:] == ['-x', server]
    assert 'ROS_DISCOVERY_SERVER' not in env and 'FASTRTPS_DEFAULT_PROFILES_FILE' not in env


def test_auto_takes_a_server_only_for_many_processes_and_bad_values_are_refused():
    assert resolve_discovery('auto', LOOPBACK_MAX_PROCESSES) == 'simple'
    assert resolve_discovery('auto', LOOPBACK_MAX_PROCESSES + 1) == 'server'
    # A packed team of more robots than MAX_AGENT_PROCESSES starts faster with a server.
    assert resolve_discovery('auto', 22, MAX_AGENT_PROCESSES) == 'simple'
    assert resolve_discovery('auto', 22, MAX_AGENT_PROCESSES + 1) == 'server'
    assert resolve_discovery('simple', 200) == 'simple'
    assert resolve_discovery('10.0.0.5:11811', 3) == '10.0.0.5:11811'
    for bad in ('sever', '10.0.0.5', ':11811', '10.0.0.5:0', 'host:port'):
        with pytest.raises(ValueError, match='HOST:PORT'):
            resolve_discovery(bad, 3)
    proc = subprocess.run([sys.executable, WASSER, 'run', '--discovery', 'sever'],
                          capture_output=True, timeout=60)
    assert proc.returncode == 2 and b'--discovery' in proc.stderr


def test_a_run_through_its_discovery_server_reproduces_the_reference_runner(tmp_path):
    scenario = load_scenario(n_robots=3, steps=120, seed=3)
    out = str(tmp_path / 'run')
    # Generous timeouts, as in test_system: a late command would break the equivalence.
    result = run_team(scenario, out, progress=False, timeout_s=300, command_timeout=60.0,
                      agent_params={'neighbor_timeout': 60.0, 'fix_timeout': 60.0},
                      agents_per_process=1,
                      discovery='server', viz=False)
    assert result.discovery == f'127.0.0.1:{discovery_port(result.domain_id)}'
    assert result.agent_processes == 3 and result.processes == 3 + 3   # server, sim, recorder
    assert 0 < result.ready_s < result.wall_s + 5.0
    with open(os.path.join(out, 'logs', 'discovery.log'), 'rb') as handle:
        assert b'Server is running' in handle.read()
    assert not _server_alive(_pids(out)['discovery'])
    events = [m.msg.data for m in read_bag(result.bag).topic_messages('/wasser/events')]
    assert not events, events
    recorded = from_bag(result.bag)
    reference = run_reference(scenario)
    assert recorded.positions.shape == reference.positions.shape
    assert np.max(np.abs(recorded.positions - reference.positions)) <= 1e-9
    assert np.max(np.abs(recorded.covs - reference.covs)) <= 1e-12


def test_sigterm_stops_the_discovery_server_with_the_run(tmp_path):
    out = str(tmp_path / 'run')
    proc = subprocess.Popen([sys.executable, WASSER, 'run', '--robots', '2', '--steps',
                             '100000', '--no-record', '--discovery', 'server', '--out', out],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        log = os.path.join(out, 'logs', 'simulator.log')
        deadline = time.monotonic() + 120
        while not (os.path.exists(log) and b'/100000 (' in open(log, 'rb').read()):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, 'the team did not start stepping in time'
            time.sleep(0.1)
        pids = _pids(out)
        assert _server_alive(pids['discovery'])
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 143, err.decode()
        assert b'team ready in' in err and b'discovery server 127.0.0.1:' in err
        deadline = time.monotonic() + 30
        while _server_alive(pids['discovery']) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _server_alive(pids['discovery'])
        left = [name for name, pid in pids.items() if os.path.exists(f'/proc/{pid}/cmdline')
                and out.encode() in open(f'/proc/{pid}/cmdline', 'rb').read()]
        assert not left, left
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
