"""The multi-process system: lockstep equivalence, an end-to-end rendezvous, SIGINT safety.

Each test runs real processes (simulator, one agent per robot, recorder) on its own
ROS domain, loopback only, and every process is ended by PID (run_team's ProcessGroup).
"""
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from wasser_eval.bag import read_bag
from wasser_eval.run_data import from_bag
from wasser_eval.score import score_bag, score_trajectory
from wasser_sim.latency import read_latency
from wasser_sim.reference import run_reference
from wasser_sim.scenario import load_scenario
from wasser_sim.team import run_team

ROOT = pathlib.Path(__file__).resolve().parents[1]


#: Wall-clock allowances of runs that must equal the reference runner: on a loaded
#: machine a step may take over the defaults (2 s for a teammate's belief, 1 s for the
#: next fix, when the fix watchdog zeroes the step's command) and the run would differ.
LOAD_ALLOWANCES = {'neighbor_timeout': 60.0, 'fix_timeout': 60.0}


@pytest.mark.parametrize('task', ['rendezvous', 'formation'])
def test_lockstep_run_reproduces_the_reference_runner(tmp_path, task):
    if task == 'rendezvous':
        scenario = load_scenario(n_robots=3, steps=120, seed=3)
    else:
        # A pinned formation whose slots are not the ids: they reach every agent's
        # parameters (an integer array) and the bag's scenario.
        scenario = load_scenario(n_robots=4, steps=60, seed=3, task='formation',
                                 formation_centre=[0.0, 0.0])
    # Generous timeouts: on a loaded machine a late command must not stop a robot
    # (that is logged as an event and would rightly break the equivalence).
    result = run_team(scenario, str(tmp_path / 'run'), progress=False, timeout_s=600,
                      command_timeout=60.0, agent_params=LOAD_ALLOWANCES)
    events = [m.msg.data for m in read_bag(result.bag).topic_messages('/wasser/events')]
    assert not events, events
    recorded = from_bag(result.bag)
    reference = run_reference(scenario)
    P = recorded.positions
    assert np.isfinite(P).all(), 'a ground-truth pose is missing from the bag'
    assert P.shape == reference.positions.shape
    assert np.max(np.abs(P - reference.positions)) <= 1e-9
    # The beliefs the agents published are the reference agents' beliefs too.
    assert np.max(np.abs(recorded.covs - reference.covs)) <= 1e-12
    # Metrics from the bag equal the reference runner's metrics (issue 5).
    assert score_bag(result.bag) == {**score_trajectory(reference), 'bag': result.bag}
    if task == 'formation':
        assert recorded.scenario['formation_slots'] == [3, 2, 0, 1] \
            == reference.scenario.formation_slots


def test_five_robots_rendezvous_safely_end_to_end(tmp_path):
    scenario = load_scenario(n_robots=5, steps=300, seed=0)
    result = run_team(scenario, str(tmp_path / 'run'), progress=False, timeout_s=400)
    score = score_bag(result.bag)
    assert score['steps'] == 300 and not score['partial']
    assert score['collisions'] == 0
    assert score['converged'], score
    assert score['max_distance_to_centroid_final'] <= np.sqrt(5) * score['d_eff_max']
    assert score['hcost_final'] < score['hcost_initial']


def test_sigint_midway_leaves_a_complete_readable_bag(tmp_path):
    out = tmp_path / 'run'
    proc = subprocess.Popen([sys.executable, str(ROOT / 'scripts' / 'wasser'), 'run',
                             '--robots', '3', '--steps', '5000', '--out', str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        # The simulator logs 'step 200/' once it has published step 199's state; the
        # recorder may still be writing the last few of those when SIGINT lands, so the
        # bag is asked for 100 complete steps, not for all that were published.
        deadline = time.monotonic() + 120
        sim_log = out / 'logs' / 'simulator.log'
        while time.monotonic() < deadline:
            if sim_log.exists() and b'step 200/' in sim_log.read_bytes():
                break
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.2)
        else:
            raise AssertionError('the run never reached step 200')
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert rc == 130, proc.stdout.read().decode()
    bag = read_bag(out / 'bag')
    assert bag.scenario['steps'] == 5000
    assert len(bag.topic_messages('/robot_0/ground_truth')) >= 100
    score = score_bag(out / 'bag')
    assert score.get('partial') is True and score['steps'] >= 100


def test_agents_sharing_processes_give_the_same_run(tmp_path):
    """agents_per_process only changes how agents are packed, not what they compute."""
    scenario = load_scenario(n_robots=4, steps=60, seed=4)
    result = run_team(scenario, str(tmp_path / 'run'), progress=False, timeout_s=600,
                      command_timeout=60.0, agent_params=LOAD_ALLOWANCES,
                      agents_per_process=2)
    logs = sorted(p.name for p in (tmp_path / 'run' / 'logs').iterdir())
    assert 'robots_0-1.log' in logs and 'robots_2-3.log' in logs
    # The pair in a process hands its beliefs over in process, not through DDS ...
    text = (tmp_path / 'run' / 'logs' / 'robots_2-3.log').read_text()
    assert 'robot 2: ' in text and 'beliefs of robots [3] in process' in text
    assert 'beliefs of robots [2] in process' in text
    # The pair's estimators and filters are rows of one kernel: mostly decided in one call.
    calls = re.search(r'agents \[2, 3\]: (\d+) decisions in (\d+) kernel calls, '
                      r'(\d+) fixes fused in (\d+)', text)
    assert calls and int(calls[1]) == int(calls[3]) == 120, text[-2000:]
    assert int(calls[2]) < 100 and int(calls[4]) < 100, text[-2000:]
    # Each process logs its CPU time over its agents' decisions (2 agents, 60 steps).
    assert re.search(r'cpu: [0-9.]+ s over 119 decisions after the first', text), text[-2000:]
    assert result.cpu_processes == 2
    assert 0.02 < result.agent_cpu_ms < 1e3 * result.stepping_s * os.cpu_count() / 240
    # ... and still publishes them: the bag holds every robot's, the reference's own.
    recorded, reference = from_bag(result.bag), run_reference(scenario)
    assert np.max(np.abs(recorded.positions - reference.positions)) <= 1e-9
    assert np.max(np.abs(recorded.covs - reference.covs)) <= 1e-12


def test_a_whole_team_in_one_process_gives_the_same_run(tmp_path):
    """All agents in one process: fixes fused and steps decided a kernel call each, the
    beliefs published after the commands; the bag still holds every belief, and the
    run is the reference's."""
    scenario = load_scenario(n_robots=5, steps=60, seed=8, task='formation')
    result = run_team(scenario, str(tmp_path / 'run'), progress=False, timeout_s=600,
                      command_timeout=60.0, agent_params=LOAD_ALLOWANCES,
                      agents_per_process=5)
    text = (tmp_path / 'run' / 'logs' / 'robots_0-4.log').read_text()
    # Every decision and fix went through the shared kernel, a step in one call each
    # unless a loaded machine spread a step's fixes past FUSE_WAIT_S (then two calls).
    calls = re.search(r'agents \[0, 1, 2, 3, 4\]: (\d+) decisions in (\d+) kernel calls, '
                      r'(\d+) fixes fused in (\d+)', text)
    assert calls and int(calls[1]) == int(calls[3]) == 300, text[-2000:]
    assert 60 <= int(calls[2]) <= 120 and 60 <= int(calls[4]) <= 120, text[-2000:]
    bag = read_bag(result.bag)
    assert all(len(bag.topic_messages(f'/robot_{i}/belief')) == 60 for i in range(5))
    recorded, reference = from_bag(result.bag), run_reference(scenario)
    assert np.max(np.abs(recorded.positions - reference.positions)) <= 1e-9
    assert np.max(np.abs(recorded.covs - reference.covs)) <= 1e-12


def test_a_whole_team_in_one_process_in_real_time_decides_an_instant_together(tmp_path):
    """Real time, all agents in one process: the simulator's fixes of one instant are
    fused and decided together (team_node's real-time batching), and the run is as
    safe and does its task as with one process per robot."""
    scenario = load_scenario(n_robots=4, steps=300, seed=3)
    result = run_team(scenario, str(tmp_path / 'run'), mode='realtime', progress=False,
                      timeout_s=300, agents_per_process=4)
    text = (tmp_path / 'run' / 'logs' / 'robots_0-3.log').read_text()
    calls = re.search(r'agents \[0, 1, 2, 3\]: (\d+) decisions in (\d+) kernel calls, '
                      r'(\d+) fixes fused in (\d+)', text)
    assert calls, text[-2000:]
    decisions, decide_calls, fused, fuse_calls = (int(calls[k]) for k in range(1, 5))
    assert decisions == fused and decisions >= 4 * 250, text[-2000:]
    # One call per robot and fix without the batching; a loaded machine may split an
    # instant's fixes past NOW_WAIT_S, so not always one call an instant.
    assert decide_calls <= 0.8 * decisions and fuse_calls <= 0.8 * fused, text[-2000:]
    bag = read_bag(result.bag)
    assert all(len(bag.topic_messages(f'/robot_{i}/belief')) >= 250 for i in range(4))
    score = score_bag(result.bag)
    assert score['collisions'] == 0, score
    assert score['min_pair_distance'] >= scenario.collision_distance, score
    assert score['converged'], score
    # The printed figures: the simulator's fix -> cmd_vel latency, against the same
    # delay as the recorder saw it (its receipt of each fix, then of the next command:
    # a transport less; a gross error, a unit or a fix off by one, is tens of ms), and
    # the agents' CPU, at most the machine's cores over the run.
    median, _, answers, fixes = read_latency(
        (tmp_path / 'run' / 'logs' / 'simulator.log').read_bytes())
    assert fixes == 4 * scenario.steps and answers >= 0.75 * fixes, (answers, fixes)
    assert result.fixes_answered == answers / fixes
    seen = []
    for i in range(4):
        fixes = np.array([m.log_time_ns for m in bag.topic_messages(f'/robot_{i}/fix')])
        cmds = np.array([m.log_time_ns for m in bag.topic_messages(f'/robot_{i}/cmd_vel')])
        k = np.searchsorted(cmds, fixes)
        seen += list((cmds[k[k < len(cmds)]] - fixes[k < len(cmds)]) / 1e6)
    assert abs(median - np.median(seen)) <= 3.0 + 0.5 * np.median(seen), (median, seen)
    assert 0.02 < result.agent_cpu_ms < (1e3 * result.stepping_s * os.cpu_count()
                                         / (4 * scenario.steps))


def test_a_run_with_the_belief_relay_gives_the_same_run(tmp_path):
    """Agents that take their teammates' beliefs from the relay's one message a step
    decide exactly as the reference runner, and the bag still holds every belief."""
    scenario = load_scenario(n_robots=4, steps=60, seed=6)
    result = run_team(scenario, str(tmp_path / 'run'), progress=False, timeout_s=600,
                      command_timeout=60.0, agent_params=LOAD_ALLOWANCES,
                      belief_relay=True)
    logs = tmp_path / 'run' / 'logs'
    assert "teammates' beliefs from /wasser/team_beliefs" in (logs / 'robot_2.log').read_text()
    recorded, reference = from_bag(result.bag), run_reference(scenario)
    assert np.max(np.abs(recorded.positions - reference.positions)) <= 1e-9
    assert np.max(np.abs(recorded.covs - reference.covs)) <= 1e-12
    from wasser_agent.belief_relay_node import TEAM_BELIEFS_TOPIC
    from wasser_sim.team import TEAM_BELIEFS_TOPIC as RUN_TOPIC
    assert RUN_TOPIC == TEAM_BELIEFS_TOPIC, 'run_team and the relay name one topic'
    relayed = read_bag(result.bag).topic_messages(TEAM_BELIEFS_TOPIC)
    steps = [m.msg.step for m in relayed]
    assert steps == list(range(60)), 'every step relayed once, in order'
    assert all(list(m.msg.robot_id) == [0, 1, 2, 3] for m in relayed)
