"""The team kernel: a robot stepped alone (the agent node's AgentCore) makes exactly the
decisions it makes stepped with its whole team (the reference runner)."""
import numpy as np
import pytest

from wasser_agent.agent_core import AgentCore, NeighborBelief, decide_together, fuse_together
from wasser_agent.team_kernel import TeamKernel
from wasser_sim.reference import run_reference
from wasser_sim.scenario import agent_config, load_scenario, with_formation_slots
from wasser_sim.world import World

OBSTACLES = [[0.0, 0.3, 0.15], [0.6, -0.2, 0.12]]


def _groups(rng, n):
    """0..n-1 shuffled and cut into groups of random sizes."""
    cuts = np.sort(rng.choice(np.arange(1, n), size=rng.integers(0, n), replace=False))
    return np.split(rng.permutation(n), cuts)


def run_alone(scenario, shared=False, seed=0):
    """The reference loop with one AgentCore per robot, as the agent nodes run it.

    ``shared``: the cores are rows of one kernel, as the agents of one process
    (team_node), and fuse and decide in random groups, a group in one kernel call."""
    world = World(scenario)
    s = with_formation_slots(scenario, world.poses)
    config = agent_config(s)
    n = s.n_robots
    rng = np.random.default_rng(seed)
    if shared:
        # Rows in a shuffled order: a process's robots need not be 0..K-1 in order.
        perm = rng.permutation(n)
        kernel = TeamKernel(config, perm)
        rows = np.argsort(perm)
        agents = [AgentCore(i, config, kernel, int(rows[i])) for i in range(n)]
    else:
        agents = [AgentCore(i, config) for i in range(n)]
    poses = [world.poses.copy()]
    for _ in range(s.steps):
        fx = world.fixes()
        sens = world.sensing()
        fixes = [(fx.z[i], fx.R[i], fx.heading[i], fx.heading_var[i]) for i in range(n)]
        if shared:
            # Fused in random groups too, a group in one kernel call.
            beliefs = [None] * n
            for group in _groups(rng, n):
                for i, b in zip(group, fuse_together([agents[i] for i in group],
                                                     [fixes[i] for i in group])):
                    beliefs[i] = b
        else:
            beliefs = [a.on_fix(*fixes[i]) for i, a in enumerate(agents)]
        cmd = np.zeros((s.n_robots, 2))
        inputs = []
        for i, agent in enumerate(agents):
            ids, _ = sens.detected(i)
            inputs.append(([NeighborBelief(j, beliefs[j].mean, beliefs[j].cov, beliefs[j].fix,
                                           beliefs[j].fix_cov, beliefs[j].heading,
                                           beliefs[j].meeting) for j in ids], ()))
        if shared:
            # Groups of random sizes in random order, each decided in one call.
            for group in _groups(rng, n):
                for i, d in zip(group, decide_together([agents[i] for i in group],
                                                       [inputs[i] for i in group])):
                    cmd[i] = d.v, d.omega
        else:
            for i, agent in enumerate(agents):
                d = agent.decide(*inputs[i])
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
    # So do the agents of one process sharing a kernel, decided in any groups.
    assert np.array_equal(run_alone(s, shared=True, seed=len(changes)), team.poses)
    # The run did something: the robots moved, and the filter was active.
    assert np.abs(team.poses[-1, :, :2] - team.poses[0, :, :2]).max() > 0.05
    assert team.active.sum() > 0


@pytest.mark.parametrize('belief', ['ekf', 'raw'])
def test_the_beliefs_of_some_rows_are_those_rows_of_the_team(belief):
    """``published(rows)`` copies only those rows: the same values as the whole team's
    beliefs at those rows, and copies (an agent may keep what it reads)."""
    import dataclasses
    config = dataclasses.replace(agent_config(load_scenario(n_robots=5)), belief=belief)
    kernel = TeamKernel(config, list(range(5)))
    rng = np.random.default_rng(2)
    for _ in range(3):
        a = rng.normal(size=(5, 2, 2)) * 0.05
        R = a @ np.swapaxes(a, 1, 2) + 1e-6 * np.eye(2)
        R[1] = 1e-9 * np.eye(2)                   # below c_min: clamped in 'ekf'
        kernel.fuse(rng.uniform(-1, 1, (5, 2)), R, rng.uniform(-3, 3, 5),
                    np.full(5, 1e-3))
    team = kernel.published()
    for rows in ([3], [1], [0, 4, 2]):
        some = kernel.published(rows)
        for name, got, want in zip(team._fields, some, team):
            assert got.dtype == want.dtype and np.array_equal(got, want[rows]), name
            got[...] = 0 if got.dtype == bool else np.nan
        assert all(np.array_equal(a, b, equal_nan=True)
                   for a, b in zip(kernel.published(), team)), 'a copy, not a view'
