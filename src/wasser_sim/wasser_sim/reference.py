"""Reference runner: a whole team in one process, in the distributed system's step order.

For every step k:

1. the world draws the fixes and the range sensor reads the true positions;
2. every robot fuses its fix and "publishes" its belief (:meth:`TeamKernel.fuse`);
3. every robot decides from the beliefs of the robots it detects, in id order
   (:meth:`TeamKernel.decide`), exactly as the agent node does in lockstep mode;
4. the world integrates the commands (eq. (1) with process noise).

The whole team is one batch of :class:`wasser_agent.team_kernel.TeamKernel`, the
kernel the agent node steps as a set of one, so a robot's numbers are the same
here and in its own process: the reference runner is the oracle for the ROS
system, a lockstep run must reproduce its poses.
"""
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from wasser_agent.team_kernel import TeamKernel, team_neighbors
from wasser_sim.scenario import Scenario, agent_config, with_formation_slots
from wasser_sim.world import World

#: Order of the per-kind active-constraint counts in :attr:`Trajectory.active`.
ACTIVE_KINDS = ('collision', 'connectivity', 'obstacle', 'boundary', 'speed')


@dataclass
class Trajectory:
    """Everything a run produced, per step (T steps, N robots).

    ``poses`` has T + 1 entries (the initial poses and the pose after each step);
    all other per-step arrays have T, indexed by the step whose fix they used.
    """

    scenario: Scenario
    poses: np.ndarray         # (T+1, N, 3) true poses [m, m, rad]
    fixes: np.ndarray         # (T, N, 2) position fixes [m]
    fix_covs: np.ndarray      # (T, N, 2, 2) [m^2]
    means: np.ndarray         # (T, N, 2) published belief means [m]
    covs: np.ndarray          # (T, N, 2, 2) published belief covariances [m^2]
    headings: np.ndarray      # (T, N) believed headings [rad]
    u_nom: np.ndarray         # (T, N, 2) nominal inputs [m/s]
    u: np.ndarray             # (T, N, 2) filtered inputs [m/s]
    cmd: np.ndarray           # (T, N, 2) unicycle commands (v [m/s], omega [rad/s])
    adjacency: np.ndarray     # (T, N, N) sensing graph on true positions
    fallback: np.ndarray      # (T, N) bool: the QP fell back to braking
    min_barrier: np.ndarray   # (T, N) smallest barrier value [m]
    active: np.ndarray        # (T, N, 5) active constraints by ACTIVE_KINDS
    saturated: np.ndarray     # (T, N) weight saturations
    solve_time_us: np.ndarray  # (T, N) QP solve time [us]
    wall_s: float = 0.0       # wall time of the run [s]

    @property
    def dt(self) -> float:
        return self.scenario.dt

    @property
    def positions(self) -> np.ndarray:
        """True positions (T+1, N, 2) [m]."""
        return self.poses[:, :, :2]


def run_reference(scenario: Scenario,
                  progress: Optional[Callable[[int, int], None]] = None) -> Trajectory:
    """Run ``scenario`` in-process and return its :class:`Trajectory`.

    ``progress(k, steps)``, when given, is called after every step.
    """
    world = World(scenario)
    s = with_formation_slots(scenario, world.poses)
    n, T = s.n_robots, s.steps
    kernel = TeamKernel(agent_config(s), range(n))
    out = {name: np.zeros(shape) for name, shape in (
        ('fixes', (T, n, 2)), ('fix_covs', (T, n, 2, 2)), ('means', (T, n, 2)),
        ('covs', (T, n, 2, 2)), ('headings', (T, n)), ('u_nom', (T, n, 2)), ('u', (T, n, 2)),
        ('cmd', (T, n, 2)), ('min_barrier', (T, n)), ('active', (T, n, 5)),
        ('saturated', (T, n)), ('solve_time_us', (T, n)))}
    fallback = np.zeros((T, n), bool)
    poses = np.zeros((T + 1, n, 3))
    poses[0] = world.poses
    fixes, fix_covs, means, covs, headings, u_nom, u, cmd = (out[name] for name in (
        'fixes', 'fix_covs', 'means', 'covs', 'headings', 'u_nom', 'u', 'cmd'))
    min_barrier, active, saturated, solve_time_us = (out[name] for name in (
        'min_barrier', 'active', 'saturated', 'solve_time_us'))
    detected = []                # each step's sensing pairs: the adjacency is set at the end
    t0 = time.perf_counter()
    for k in range(T):
        fx = world.fixes()
        sens = world.sensing()
        # A gate refusing a first fix, or an invalid fix, stops the run as it stops
        # the agent (FixRejected, ValueError).
        kernel.belief.raise_for(kernel.fuse(fx.z, fx.R, fx.heading, fx.heading_var))
        beliefs = kernel.published()
        d = kernel.decide(team_neighbors(beliefs, (sens.i, sens.j)), beliefs)
        r = d.safety
        u_nom[k] = d.u_nom
        u[k] = r.u
        min_barrier[k] = r.min_barrier
        active[k] = r.active
        saturated[k] = d.n_saturated
        solve_time_us[k] = r.solve_time_us
        fallback[k] = r.fallback
        fixes[k], fix_covs[k] = fx.z, fx.R
        means[k] = beliefs.mean
        covs[k] = beliefs.cov
        headings[k] = beliefs.heading
        cmd[k, :, 0], cmd[k, :, 1] = d.v, d.omega
        detected.append(sens.i * n + sens.j)
        world.apply(d.v, d.omega)
        poses[k + 1] = world.poses
        if progress is not None:
            progress(k + 1, T)
    adjacency = np.zeros((T, n * n), bool)
    if T:
        step = np.repeat(np.arange(T), [len(x) for x in detected])
        adjacency[step, np.concatenate(detected)] = True
    adjacency = adjacency.reshape(T, n, n)
    return Trajectory(s, poses, adjacency=adjacency, fallback=fallback,
                      wall_s=time.perf_counter() - t0, **out)
