"""The team kernel: a robot stepped alone (the agent node's AgentCore) makes exactly the
decisions it makes stepped with its whole team (the reference runner)."""
import numpy as np
import pytest

from wasser_agent.agent_core import AgentCore, NeighborBelief
from wasser_sim.reference import run_reference
from wasser_sim.scenario import agent_config, load_scenario, with_formation_slots
from wasser_sim.world import World

OBSTACLES = [[0.0, 0.3, 0.15], [0.6, -0.2, 0.12]]


def run_alone(scenario):
    """The reference loop with one AgentCore per robot, as the agent nodes run it."""
    world = World(scenario)
    s = with_formation_slots(scenario, world.poses)
    config = agent_config(s)
    agents = [AgentCore(i, config) for i in range(s.n_robots)]
    poses = [world.poses.copy()]
    for _ in range(s.steps):
        fx = world.fixes()
        sens = world.sensing()
        beliefs = [a.on_fix(fx.z[i], fx.R[i], fx.heading[i], fx.heading_var[i])
                   for i, a in enumerate(agents)]
        cmd = np.zeros((s.n_robots, 2))
        for i, agent in enumerate(agents):
            ids, _ = sens.detected(i)
            nbrs = [NeighborBelief(j, beliefs[j].mean, beliefs[j].cov, beliefs[j].fix,
                                   beliefs[j].fix_cov, beliefs[j].heading, beliefs[j].meeting)
                    for j in ids]
            d = agent.decide(nbrs)
            cmd[i] = d.v, d.omega
        world.apply(cmd[:, 0], cmd[:, 1])
        poses.append(world.poses.copy())
    return np.array(poses)


@pytest.mark.parametrize('changes', [
    dict(),
    dict(controller='distance', task='formation'),
    dict(controller='gps', task='target', obstacles=OBSTACLES),
    dict(controller='uncertainty', noise=0.1),
    dict(law='paper', task='formation'),
    dict(law='paper', controller='wasserstein', belief='raw'),
    dict(unicycle_mapping='remark2', task='target', obstacles=OBSTACLES),
])
def test_a_robot_alone_decides_as_in_its_team(changes):
    s = load_scenario(n_robots=7, steps=120, seed=3, **changes)
    team = run_reference(s)
    assert np.array_equal(run_alone(s), team.poses)
    # The run did something: the robots moved, and the filter was active.
    assert np.abs(team.poses[-1, :, :2] - team.poses[0, :, :2]).max() > 0.05
    assert team.active.sum() > 0
