"""Several hosts: the simulator and the agents in separate network namespaces over DDS.

The test makes its own two "hosts" (network namespaces joined by a veth pair, on a
private link that exists only inside them), runs a 4-robot rendezvous with the
simulator on one and the agents and recorder on the other, and removes both.
Skipped, with the reason, where the kernel or the sandbox forbids namespaces.
"""
import dataclasses
import os
import subprocess
import sys
import time

import pytest

from wasser_agent.agent_core import AgentConfig
from wasser_eval.score import score_bag
from wasser_sim.launch import DomainReservation, ProcessGroup, agent_parameters_yaml, ros_env
from wasser_sim.scenario import agent_config, load_scenario
from wasser_sim.team import _params_file

import yaml


def _ip(*args):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def two_hosts():
    tag = f'w{os.getpid() % 100000}'
    hosts = (f'{tag}sim', f'{tag}agt')
    made = []
    try:
        for ns in hosts:
            res = _ip('netns', 'add', ns)
            if res.returncode != 0:
                pytest.skip(f'network namespaces unavailable here: {res.stderr.strip()}')
            made.append(ns)
        octet = os.getpid() % 250 + 1
        steps = [('link', 'add', f'{tag}a', 'type', 'veth', 'peer', 'name', f'{tag}b'),
                 ('link', 'set', f'{tag}a', 'netns', hosts[0]),
                 ('link', 'set', f'{tag}b', 'netns', hosts[1])]
        for i, (ns, dev) in enumerate(((hosts[0], f'{tag}a'), (hosts[1], f'{tag}b'))):
            steps += [('-n', ns, 'link', 'set', 'lo', 'up'),
                      ('-n', ns, 'addr', 'add', f'10.231.{octet}.{i + 1}/24', 'dev', dev),
                      ('-n', ns, 'link', 'set', dev, 'up', 'multicast', 'on'),
                      ('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)]
        for step in steps:
            res = _ip(*step)
            if res.returncode != 0:
                pytest.skip(f'cannot build the test hosts ({" ".join(step)}): '
                            f'{res.stderr.strip()}')
        yield hosts
    finally:
        for ns in made:
            _ip('netns', 'del', ns)


def test_rendezvous_across_two_hosts(two_hosts, tmp_path):
    sim_host, agent_host = two_hosts
    scenario = load_scenario(n_robots=4, steps=250, seed=2)
    reservation = DomainReservation()
    # Discovery must leave the loopback now: the default (subnet) range.
    env = ros_env(reservation.domain_id, localhost_only=False)
    env.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
    # UDP only: Fast DDS would otherwise carry the data through shared memory, which the
    # two namespaces share, and only discovery would cross the link.
    env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    group = ProcessGroup(env=env, log_dir=str(tmp_path / 'logs'), grace_s=3.0)
    out = str(tmp_path)
    config = agent_config(scenario)
    params = tmp_path / 'agents.yaml'
    params.write_text(agent_parameters_yaml(
        {f.name: getattr(config, f.name) for f in dataclasses.fields(AgentConfig)}))
    scenario_yaml = yaml.safe_dump(scenario.to_dict(), sort_keys=True)

    def on(host, module, *ros_args, **kw):
        return group.start(module.rsplit('.', 1)[-1] + kw.pop('suffix', ''),
                           ['ip', 'netns', 'exec', host, sys.executable, '-m', module,
                            '--ros-args', *ros_args], **kw)
    try:
        with group:
            on(agent_host, 'wasser_eval.recorder_node', '--params-file',
               _params_file(out, 'recorder', output=str(tmp_path / 'bag'),
                            scenario_yaml=scenario_yaml))
            for i in range(scenario.n_robots):
                on(agent_host, 'wasser_agent.agent_node', '-r', f'__ns:=/robot_{i}',
                   '--params-file', str(params), '-p', f'robot_id:={i}',
                   '-p', 'use_sim_time:=true', suffix=f'_{i}')
            sim = on(sim_host, 'wasser_sim.sim_node', '--params-file',
                     _params_file(out, 'simulator', scenario_yaml=scenario_yaml,
                                  record_node='recorder', start_timeout=90.0),
                     expected_exit=True)
            deadline = time.monotonic() + 240
            while sim.popen.poll() is None:
                assert time.monotonic() < deadline, group.log_tail(sim)
                dead = group.dead()
                assert not dead, '\n'.join(group.log_tail(m) for m in dead)
                time.sleep(0.2)
            assert sim.popen.returncode == 0, group.log_tail(sim)
    finally:
        reservation.release()
    score = score_bag(tmp_path / 'bag')
    assert not score['partial'] and score['steps'] == 250
    assert score['collisions'] == 0
    assert score['hcost_final'] < score['hcost_initial']
