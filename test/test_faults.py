"""Process faults: a killed agent, a killed simulator; the team stays safe, the bag complete."""
import json
import os
import pathlib
import re
import signal
import sys
import threading
import time

import numpy as np

from rosproc import ros_processes
from wasser_eval.bag import read_bag
from wasser_eval.score import score_bag
from wasser_sim.launch import agent_parameters_yaml
from wasser_sim.scenario import load_scenario
from wasser_sim.team import run_team

NODES = pathlib.Path(__file__).resolve().parent / 'nodes'


def _kill_agent_when_running(out_dir, name, after_step, done):
    """SIGKILL the agent ``name`` once the simulator logs ``after_step``."""
    log = os.path.join(out_dir, 'logs', 'simulator.log')
    pid_file_deadline = time.monotonic() + 120
    while time.monotonic() < pid_file_deadline and not done.is_set():
        if os.path.exists(log) and f'step {after_step}/'.encode() in open(log, 'rb').read():
            for entry in os.listdir('/proc'):
                if not entry.isdigit():
                    continue
                try:
                    cmd = open(f'/proc/{entry}/cmdline', 'rb').read().split(b'\0')
                except OSError:
                    continue
                if b'wasser_agent.agent_node' in cmd and f'__ns:=/{name}'.encode() in cmd \
                        and any(out_dir.encode() in part for part in cmd):
                    os.kill(int(entry), signal.SIGKILL)
                    return
        time.sleep(0.05)


def test_killed_agent_is_stopped_and_avoided_and_the_bag_scores(tmp_path):
    out = str(tmp_path / 'run')
    scenario = load_scenario(n_robots=4, steps=400, seed=1)
    done = threading.Event()
    killer = threading.Thread(target=_kill_agent_when_running,
                              args=(out, 'robot_2', 100, done), daemon=True)
    killer.start()
    try:
        result = run_team(scenario, out, progress=False, timeout_s=300, command_timeout=3.0,
                          tolerate_agent_faults=True, agent_params={'neighbor_timeout': 1.0})
    finally:
        done.set()
    assert len(result.faults) == 1 and result.faults[0].startswith('robot_2')
    bag = read_bag(result.bag)
    events = [m.msg.data for m in bag.topic_messages('/wasser/events')]
    # Robot 2 is reported (on a loaded machine others may be late once too, and resume).
    assert any('no command from robots' in e and '2' in e.split('[')[1].split(']')[0]
               for e in events), events
    assert not any('robot 2 is commanding again' in e for e in events)
    score = score_bag(result.bag)
    assert not score['partial'] and score['steps'] == 400
    assert score['collisions'] == 0
    # The dead robot was stopped: its ground truth barely moves after the kill.
    gt = [m.msg.pose.pose.position for m in bag.topic_messages('/robot_2/ground_truth')]
    tail = np.array([(p.x, p.y) for p in gt[200:]])
    assert np.ptp(tail, axis=0).max() < 0.05


def test_agents_command_zero_when_the_simulator_dies(tmp_path):
    scenario = load_scenario(n_robots=2, steps=100000, seed=0)
    params = tmp_path / 'agents.yaml'
    params.write_text(agent_parameters_yaml({'n_robots': 2, 'fix_timeout': 0.5}))
    with ros_processes(tmp_path) as procs:
        import yaml
        sim_params = tmp_path / 'sim.yaml'
        sim_params.write_text(yaml.safe_dump({'simulator': {'ros__parameters': {
            'scenario_yaml': yaml.safe_dump(scenario.to_dict())}}}))
        bag_dir = tmp_path / 'bag'
        rec_params = tmp_path / 'rec.yaml'
        rec_params.write_text(yaml.safe_dump({'recorder': {'ros__parameters': {
            'output': str(bag_dir), 'topics': ['/robot_0/cmd_vel', '/robot_1/cmd_vel']}}}))
        procs.python('recorder', 'wasser_eval.recorder_node', '--params-file', str(rec_params))
        for i in range(2):
            procs.python(f'robot_{i}', 'wasser_agent.agent_node', '-r', f'__ns:=/robot_{i}',
                         '--params-file', str(params), '-p', f'robot_id:={i}',
                         '-p', 'use_sim_time:=true')
        # Start stepping only once the recorder listens to both command topics.
        rec_log = tmp_path / 'logs' / 'recorder.log'
        deadline = time.monotonic() + 60
        while not all(f'recording /robot_{i}/cmd_vel'.encode()
                      in (rec_log.read_bytes() if rec_log.exists() else b'') for i in range(2)):
            assert time.monotonic() < deadline, procs.log_tail(procs.procs[0])
            time.sleep(0.1)
        sim = procs.python('simulator', 'wasser_sim.sim_node', '--params-file', str(sim_params))
        log = tmp_path / 'logs' / 'simulator.log'
        deadline = time.monotonic() + 90
        while b'step 200/' not in (log.read_bytes() if log.exists() else b''):
            assert time.monotonic() < deadline, procs.log_tail(sim)
            time.sleep(0.1)
        kill_ns, kill = time.time_ns(), time.monotonic()
        procs.stop(sim, signal.SIGKILL)
        deadline = kill + 60
        while not all(b'no fix for' in (tmp_path / 'logs' / f'robot_{i}.log').read_bytes()
                      for i in range(2)):
            assert time.monotonic() < deadline, 'the fix watchdog never tripped'
            time.sleep(0.1)
        # A step begun on the last fix ends, at the latest, when its wait for neighbour
        # beliefs times out (neighbor_timeout, 2 s): wait that out (plus delivery), so a
        # command that step published after the watchdog's zero would be recorded. That
        # late command, not a slow watchdog, was what left robots at 3 mm/s.
        time.sleep(max(0.0, kill + 2.0 + 1.5 - time.monotonic()))
        recorder = procs.procs[0]
        procs.stop(recorder, signal.SIGINT)
    bag = read_bag(bag_dir)
    for i in range(2):
        msgs = bag.topic_messages(f'/robot_{i}/cmd_vel')
        assert msgs, f'robot {i} never commanded'
        last = msgs[-1]
        assert last.msg.linear.x == 0.0 and last.msg.angular.z == 0.0
        # The robot is stopped from the first of the trailing zero commands on: that one
        # must come soon after the kill (a zero repeated later, e.g. by a step that ended
        # on its neighbour timeout, is not a late stop).
        k = len(msgs)
        while k and msgs[k - 1].msg.linear.x == 0.0 and msgs[k - 1].msg.angular.z == 0.0:
            k -= 1
        assert msgs[k].log_time_ns - kill_ns <= 1.5e9, 'zero command came too late'
        # Commands in flight at the kill may land after it, and a loaded recorder takes
        # them late: the times are the recorder's, only the order is the agent's (one
        # reliable writer). Nothing moving may follow the first stop after the kill.
        after = [m for m in msgs if m.log_time_ns > kill_ns]
        stop = next(k for k, m in enumerate(after)
                    if m.msg.linear.x == 0.0 and m.msg.angular.z == 0.0)
        moving = [m for m in after[stop:] if m.msg.linear.x != 0.0 or m.msg.angular.z != 0.0]
        assert not moving, f'{len(moving)} moving commands after the stop'


def test_a_step_finished_after_the_fix_watchdog_does_not_move_the_robot(tmp_path):
    """A simulator killed between two robots' fixes leaves robot 0 waiting for its
    teammate's belief; the fix watchdog commands zero after fix_timeout, and the step,
    finished when the wait times out (neighbor_timeout), must not command motion then:
    that late command is what kept robots moving after the simulator died."""
    params = tmp_path / 'agents.yaml'
    params.write_text(agent_parameters_yaml({'n_robots': 2, 'fix_timeout': 0.5,
                                             'neighbor_timeout': 1.5, 'task': 'target'}))
    with ros_processes(tmp_path) as procs:
        procs.python('robot_0', 'wasser_agent.agent_node', '-r', '__ns:=/robot_0',
                     '--params-file', str(params), '-p', 'robot_id:=0',
                     '-p', 'use_sim_time:=true')
        sim = procs.start('sim', [sys.executable, str(NODES / 'stale_step_sim.py'), '4.0'],
                          expected_exit=True)
        assert sim.popen.wait(timeout=90) == 0, procs.log_tail(sim)
        out = [line for line in open(sim.log_path).read().splitlines() if line.startswith('[')]
        agent_log = (tmp_path / 'logs' / 'robot_0.log').read_text()
    cmds = json.loads(out[-1])
    assert 'no fix for 0.5 s' in agent_log
    # The wait for robot 1 timed out (its step ran), and every command after the
    # watchdog's zero is zero too.
    assert cmds and cmds[-1][0] > 1.0, cmds
    zero = next(k for k, (_, v, w) in enumerate(cmds) if v == 0.0 and w == 0.0)
    assert all(v == 0.0 and w == 0.0 for _, v, w in cmds[zero:]), cmds


def test_an_agent_shows_itself_only_once_both_sides_of_its_topics_are_matched(tmp_path):
    """announce_when_matched (run_team's agents): the status publisher the simulator
    waits for before step 0 appears only when the agent hears its fix, detections and
    teammates and a teammate hears its belief; DDS matches each side on its own, and a
    step-0 message sent to a side not yet matched is lost."""
    params = tmp_path / 'agents.yaml'
    params.write_text(agent_parameters_yaml({'n_robots': 2}))
    with ros_processes(tmp_path) as procs:
        procs.python('robot_0', 'wasser_agent.agent_node', '-r', '__ns:=/robot_0',
                     '--params-file', str(params), '-p', 'robot_id:=0',
                     '-p', 'announce_when_matched:=true')
        seen = _probe_result(procs, 'announce_probe.py')
    assert seen['before'] == 0 and seen['inputs_only'] == 0, seen
    assert seen['after'] == 1, seen


def test_lean_agents_serve_no_parameter_services(tmp_path):
    """start_agents(lean=True) (a hundred agent processes on one host): no parameter or
    type-description services, which cost 14 discovery endpoints per agent."""
    params = tmp_path / 'agents.yaml'
    params.write_text(agent_parameters_yaml({'n_robots': 2}))
    with ros_processes(tmp_path) as procs:
        procs.python('robot_0', 'wasser_agent.agent_node', '-r', '__ns:=/robot_0',
                     '--params-file', str(params), '-p', 'robot_id:=0')
        procs.python('robot_1', 'wasser_agent.agent_node', '-r', '__ns:=/robot_1',
                     '--params-file', str(params), '-p', 'robot_id:=1',
                     '-p', 'parameter_services:=false',
                     '-p', 'start_type_description_service:=false')
        services = _probe_result(procs, 'services_probe.py')
    assert '/robot_0/agent/get_parameters' in services['0'], services
    assert '/robot_0/agent/get_type_description' in services['0'], services
    assert services['1'] == [], services


def test_a_live_agent_logs_what_it_has_heard_on_sigusr1(tmp_path):
    """kill -USR1 on an agent process: one state line (fixes received, the matches of
    its inputs and outputs), for a live diagnosis of a run that stalls."""
    params = tmp_path / 'agents.yaml'
    params.write_text(agent_parameters_yaml({'n_robots': 1}))
    with ros_processes(tmp_path) as procs:
        agent = procs.python('robot_0', 'wasser_agent.agent_node', '-r', '__ns:=/robot_0',
                             '--params-file', str(params), '-p', 'robot_id:=0')
        done = tmp_path / 'done'
        probe = procs.start('probe', [sys.executable, str(NODES / 'one_step_probe.py'),
                                      str(done)], expected_exit=True)
        deadline = time.monotonic() + 120.0
        while not _json_lines(probe.log_path) and probe.popen.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        out = _json_lines(probe.log_path)
        assert out, procs.log_tail(probe)
        # The probe's endpoints are still there: asked now, the agent sees them matched.
        os.kill(agent.pid, signal.SIGUSR1)
        while 'state: ' not in open(agent.log_path).read() and time.monotonic() < deadline:
            time.sleep(0.1)
        log = open(agent.log_path).read()
        done.touch()
        assert probe.popen.wait(timeout=60) == 0, procs.log_tail(probe)
    assert out[-1] == {'beliefs': 1, 'statuses': 1}, log[-1500:]
    assert re.search(r"state: 1 fixes received, .* input publishers \{'/robot_0/fix': 1, "
                     r"'/robot_0/detections': 1\}, belief readers 1, status readers 1",
                     log), log[-1500:]


def _probe_result(procs, script: str) -> dict:
    """Run the probe ``test/nodes/<script>`` to its end; its last JSON line."""
    probe = procs.start('probe', [sys.executable, str(NODES / script)], expected_exit=True)
    assert probe.popen.wait(timeout=120) == 0, procs.log_tail(probe)
    out = _json_lines(probe.log_path)
    assert out, procs.log_tail(probe)
    return out[-1]


def _json_lines(path):
    try:
        text = open(path).read()
    except OSError:
        return []
    return [json.loads(line) for line in text.splitlines() if line.startswith('{')]
