"""One robot's decision step, free of ROS: belief, nominal law, safety filter, mapping.

The agent node and the in-process reference runner both drive exactly this
class, in this order, so that a lockstep ROS run and a reference run produce
the same numbers:

1. :meth:`AgentCore.on_fix` with the robot's fix of step k: EKF update (the
   first fix initialises the filter); returns the belief to publish;
2. :meth:`AgentCore.decide` with the beliefs of the robots it detects at step k
   (sorted by id): nominal law, CBF-QP, Remark 2 mapping, then the EKF predict
   with the command it returns.
"""
import math
from dataclasses import dataclass, field, fields
from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from wasser_agent.belief import BeliefEstimator
from wasser_agent.laws import CONTROLLERS, TASKS, LawGains, circle_distances, nominal_control
from wasser_agent.safety import LocalSafetyFilter, SafetyParams, SafetyResult
from wasser_agent.unicycle import to_unicycle

BELIEF_MODES = ('ekf', 'raw')
#: Nominal inputs are capped at this multiple of v_max before the QP (conditioning).
NOMINAL_CAP_FACTOR = 10.0


@dataclass(frozen=True)
class AgentConfig:
    """Everything one agent needs to know; the node declares one parameter per field."""

    controller: str = 'wasserstein'     # wasserstein | distance | gps
    task: str = 'rendezvous'            # rendezvous | formation | target
    belief: str = 'ekf'                 # ekf: filtered beliefs; raw: the fix itself
    n_robots: int = 10                  # team size (circle formation slots)
    dt: float = 0.033                   # control period [s]
    d_th: float = 0.15                  # threshold distance, eqs. (3), (6), (7) [m]
    eps: float = 0.05                   # chance-constraint level, eq. (7)
    safety_buffer: float = 0.03         # added to d_th in the CBF only [m]
    cbf_gain: float = 4.0               # alpha(h) = cbf_gain * h [1/s]
    sensing_range: float = 1.2          # R_s [m]
    connectivity: bool = True           # preserve the sensing graph's edges
    connectivity_margin: float = 0.05   # [m]
    arena: Sequence[float] = (-1.6, 1.6, -1.0, 1.0)   # xmin, xmax, ymin, ymax [m]
    boundary_margin: float = 0.1        # [m]
    obstacles: List[List[float]] = field(default_factory=list)   # [[x, y, r]] [m]
    obstacle_d_th: float = 0.08         # [m]
    safety: bool = True                 # CBF-QP on/off
    clip_speed: bool = True             # clip v so the realized velocity meets the CBF rows
    max_neighbors: int = 16             # rows reserved in the local QP
    formation_radius: float = 0.5       # [m]
    target: Sequence[float] = (1.2, 0.6)   # [m]
    k_consensus: float = 1.0
    k_target: float = 1.0               # [1/s]
    target_speed_cap: float = 0.1       # [m/s]
    weight_floor: float = 1e-3          # [m]
    k_omega: float = 20.0               # Remark 2 gain [rad/m]
    v_max: float = 0.2                  # [m/s]
    omega_max: float = 3.6              # [rad/s]
    process_noise: float = 0.001        # EKF position process noise std per step [m]
    process_heading_noise: float = 0.005   # EKF heading process noise std per step [rad]
    c_min: float = 1e-6                 # Assumption 1 bounds [m^2]
    c_max: float = 0.01

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, "
                             f"not {self.controller!r}")
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {', '.join(TASKS)}, not {self.task!r}")
        if self.belief not in BELIEF_MODES:
            raise ValueError(f"belief must be one of {', '.join(BELIEF_MODES)}, "
                             f"not {self.belief!r}")
        for name in ('n_robots', 'max_neighbors'):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1')

    @classmethod
    def field_names(cls) -> List[str]:
        return [f.name for f in fields(cls)]

    def safety_params(self) -> SafetyParams:
        return SafetyParams(
            # The buffer absorbs the per-step jitter of EKF means, which the
            # continuous-time CBF analysis (m_dot = u) does not model.
            d_th=self.d_th + self.safety_buffer, eps=self.eps, gamma=self.cbf_gain,
            sensing_range=self.sensing_range,
            connectivity_margin=self.connectivity_margin, bounds=tuple(self.arena),
            boundary_margin=self.boundary_margin, v_max=self.v_max,
            obstacle_d_th=self.obstacle_d_th, enable_connectivity=self.connectivity)

    def gains(self) -> LawGains:
        return LawGains(k_consensus=self.k_consensus, k_target=self.k_target,
                        target_speed_cap=self.target_speed_cap, weight_floor=self.weight_floor)


class OwnBelief(NamedTuple):
    """What an agent publishes about itself at a step (the Belief message's payload)."""

    mean: np.ndarray          # (2,) [m]
    cov: np.ndarray           # (2, 2) [m^2]
    heading: float            # [rad]
    heading_var: float        # [rad^2]
    clamped: bool
    fix: np.ndarray           # (2,) raw fix [m]
    fix_cov: np.ndarray       # (2, 2) [m^2]


class NeighborBelief(NamedTuple):
    """A neighbour's belief as received (from a Belief message)."""

    robot_id: int
    mean: np.ndarray          # (2,) [m]
    cov: np.ndarray           # (2, 2) [m^2]
    fix: np.ndarray           # (2,) [m]
    fix_cov: np.ndarray       # (2, 2) [m^2]


class Decision(NamedTuple):
    """One control step's outcome."""

    v: float                  # [m/s]
    omega: float              # [rad/s]
    u_nom: np.ndarray         # (2,) [m/s]
    safety: SafetyResult
    n_saturated: int
    n_neighbors: int


class AgentCore:
    """The robot: estimator, law and filter, stepped by :meth:`on_fix` and :meth:`decide`.

    Parameters
    ----------
    robot_id : int
        This robot's id, 0 <= robot_id < n_robots (its circle-formation slot).
    config : AgentConfig
        Controller, task, gains, margins and limits.
    """

    def __init__(self, robot_id: int, config: AgentConfig):
        self.robot_id = int(robot_id)
        self.config = config
        self.gains = config.gains()
        self.estimator: Optional[BeliefEstimator] = None
        self.last_fix = None
        self.obstacles = np.asarray(config.obstacles, float).reshape(-1, 3)
        self.filter = LocalSafetyFilter(config.max_neighbors, len(self.obstacles),
                                        config.safety_params())
        self._d_des = (circle_distances(config.n_robots, config.formation_radius)
                       if config.task == 'formation' else None)
        self._target = np.asarray(config.target, float)

    def on_fix(self, z, R, heading: float, heading_var: float) -> OwnBelief:
        """Fuse this step's fix (position z [m], covariance R [m^2], heading [rad]).

        Raises ValueError for a non-finite or non-SPD fix (the filter is unchanged).
        """
        z = np.asarray(z, float).reshape(2)
        R = np.asarray(R, float).reshape(2, 2)
        c = self.config
        if self.estimator is None:
            if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))
                    and math.isfinite(heading) and heading_var > 0):
                raise ValueError('first fix must be finite with a positive heading variance')
            P0 = np.zeros((3, 3))
            P0[:2, :2] = 0.5 * (R + R.T)
            P0[2, 2] = heading_var
            self.estimator = BeliefEstimator(
                [z[0], z[1], heading], P0, pos_noise_std=c.process_noise,
                heading_noise_std=c.process_heading_noise, c_min=c.c_min, c_max=c.c_max)
        else:
            self.estimator.update(z, R)
            self.estimator.update_heading(heading, heading_var)
        self.last_fix = (z.copy(), 0.5 * (R + R.T))
        return self.belief()

    def belief(self) -> OwnBelief:
        """The belief N(m_i, C_i) to publish ('raw' mode: the last fix itself)."""
        b = self.estimator.belief()
        z, R = self.last_fix
        if self.config.belief == 'raw':
            return OwnBelief(z.copy(), R.copy(), b.heading, b.heading_var, False, z, R)
        return OwnBelief(b.mean, b.cov, b.heading, b.heading_var, b.clamped, z, R)

    def decide(self, neighbors: Sequence[NeighborBelief],
               keep_clear: Sequence[NeighborBelief] = ()) -> Decision:
        """Compute this step's command from the neighbours' beliefs, then EKF-predict.

        ``neighbors`` must be the beliefs of the detected robots for this step,
        in ascending id order (the order fixes the floating-point sums).
        ``keep_clear`` are detected robots without a current belief (silent,
        stale): left out of the law, kept in the safety filter's collision rows.
        """
        c = self.config
        own = self.belief()
        k = len(neighbors)
        if k:
            m_j = np.array([nb.mean for nb in neighbors], float)
            C_j = np.array([nb.cov for nb in neighbors], float)
        else:
            m_j, C_j = np.zeros((0, 2)), np.zeros((0, 2, 2))
        if c.controller == 'gps':
            # [24]: consensus on the raw fixes, taken as exact.
            p_i = own.fix
            p_j = (np.array([nb.fix for nb in neighbors], float) if k else np.zeros((0, 2)))
        else:
            p_i, p_j = own.mean, m_j
        d_des = (self._d_des[self.robot_id, [nb.robot_id for nb in neighbors]]
                 if self._d_des is not None else None)
        law = nominal_control(c.controller, c.task, p_i, own.cov, p_j, C_j, gains=self.gains,
                              d_th=c.d_th, d_des=d_des, target=self._target)
        if c.safety:
            # Preserve the edges that are inside the connectivity safe set; an edge
            # detected beyond R_s - margin cannot be pulled in without fighting the
            # collision constraints, so it is left free (it may be lost).
            keep = (np.linalg.norm(m_j - own.mean, axis=1)
                    <= c.sensing_range - c.connectivity_margin) if c.connectivity else None
            m_s, C_s = m_j, C_j
            if keep_clear:
                m_s = np.vstack([m_j, [nb.mean for nb in keep_clear]])
                C_s = np.concatenate([C_j, [nb.cov for nb in keep_clear]])
                if keep is not None:
                    keep = np.concatenate([keep, np.zeros(len(keep_clear), bool)])
            # Saturated 1/(W2 - d_th) weights give nominals of ~10 m/s, which OSQP
            # solves poorly; capping at 10 v_max keeps it conditioned while keeping
            # the direction that lets a blocked robot slide along a constraint (a
            # cap at v_max left pairs of robots locked onto each other).
            speed = float(np.hypot(*law.u))
            cap = NOMINAL_CAP_FACTOR * c.v_max
            u_in = law.u * (cap / speed) if speed > cap else law.u
            res = self.filter.solve(own.mean, own.cov, u_in, m_s, C_s, keep,
                                    self.obstacles if len(self.obstacles) else None)
        else:
            u = law.u
            speed = float(np.hypot(*u))
            if speed > c.v_max:
                u = u * (c.v_max / speed)
            res = SafetyResult(np.asarray(u, float), law.u, 'disabled', False)
        v, omega = to_unicycle(res.u, own.heading, c.k_omega, c.v_max, c.omega_max)
        if c.safety and c.clip_speed:
            # The unicycle moves along its heading only: clip v so that the realized
            # velocity v (cos theta, sin theta) satisfies the same CBF rows as u.
            lo, hi = self.filter.speed_interval((math.cos(own.heading), math.sin(own.heading)))
            if lo <= hi:
                v = min(max(v, lo), hi)
        self.estimator.predict(v, omega, c.dt)
        return Decision(float(v), float(omega), law.u, res, int(law.n_saturated), k)
