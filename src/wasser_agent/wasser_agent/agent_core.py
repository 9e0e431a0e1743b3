"""One robot's decision step, free of ROS: belief, nominal law, safety filter, mapping.

The agent node and the in-process reference runner both drive exactly this
class, in this order, so that a lockstep ROS run and a reference run produce
the same numbers:

1. :meth:`AgentCore.on_fix` with the robot's fix of step k: the plausibility
   gates, then the EKF update (the first fix initialises the filter); returns the
   belief to publish;
2. :meth:`AgentCore.decide` with the beliefs of the robots it detects at step k
   (sorted by id): nominal law, CBF-QP, Remark 2 mapping, then the EKF predict
   with the command it returns.
"""
import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from wasser_agent.belief import BeliefEstimator
from wasser_agent.inputs import (FIX_COVARIANCE, INNOVATION, OUTSIDE_ARENA, chi2_quantile,
                                 check_range, covariance_in_gate, outside_arena)
from wasser_agent.laws import (CONTROLLERS, LAWS, TASKS, LawGains, circle_distances,
                               circle_positions, nominal_control)
from wasser_agent.barriers import (kappa_eps, lambda_max_2x2, lookahead_step_error,
                                   relative_neighborhood, resolve_buffer)
from wasser_agent.safety import LocalSafetyFilter, SafetyParams, SafetyResult
from wasser_agent.uncertainty_law import information_meeting, rest_lengths
from wasser_agent.unicycle import MAPPINGS, lookahead_to_unicycle, to_unicycle

BELIEF_MODES = ('ekf', 'raw')
#: The paper's law's nominal is capped at this multiple of v_max before the filter
#: (its saturated weights give ~10 m/s; the 'spacing' law is capped at v_max itself).
NOMINAL_CAP_FACTOR = 10.0


class FixRejected(ValueError):
    """A plausibility gate refused a robot's first fix (``reason`` names the gate)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class AgentConfig:
    """Everything one agent needs to know; the node declares one parameter per field."""

    controller: str = 'wasserstein'     # wasserstein | distance | gps
    task: str = 'rendezvous'            # rendezvous | formation | target
    belief: str = 'ekf'                 # ekf: filtered beliefs; raw: the fix itself
    law: str = 'spacing'                # spacing: weights vanish at the safe spacing; paper
    n_robots: int = 10                  # team size (circle formation slots)
    frame: str = 'map'                  # world frame of fixes and beliefs (REP 105)
    dt: float = 0.033                   # control period [s]
    d_th: float = 0.15                  # threshold distance, eqs. (3), (6), (7) [m]
    eps: float = 0.05                   # chance-constraint level, eq. (7)
    safety_buffer: float = -1.0         # added to d_th in the CBF [m]; < 0: derived (eq. B1)
    barrier_sigmas: float = 3.0         # std devs of belief jitter the derived buffer absorbs
    spacing_slack: float = 0.0          # 'spacing' law rest length beyond the CBF margin [m]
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
    formation_slots: Sequence[int] = ()   # circle slot of each robot (empty: the ids)
    formation_centre: Sequence[float] = ()   # pinned circle centre [m] (empty: free)
    target: Sequence[float] = (1.2, 0.6)   # [m]
    k_consensus: float = 1.0            # paper law gain
    k_spacing: float = 2.0              # 'spacing' law spring gain [1/s]
    k_target: float = 1.0               # [1/s]
    target_speed_cap: float = 0.1       # [m/s]
    weight_floor: float = 1e-3          # [m]
    k_omega: float = 20.0               # Remark 2 gain [rad/m]
    unicycle_mapping: str = 'lookahead'  # lookahead: control a point ahead; remark2: paper
    lookahead: float = 0.01             # look-ahead distance l [m]
    v_max: float = 0.2                  # [m/s]
    omega_max: float = 3.6              # [rad/s]
    process_noise: float = 0.001        # EKF position process noise std per step [m]
    process_heading_noise: float = 0.005   # EKF heading process noise std per step [rad]
    c_min: float = 1e-6                 # Assumption 1 bounds [m^2]
    c_max: float = 0.01
    # input plausibility gates (docs/safety.md, "Input plausibility gates")
    gate_false_alarm: float = 1e-6      # alpha of the chi-square gates per test (0: off)
    gate_reset_after: int = 10          # re-initialise the EKF after this many innovation rejects
    arena_gate_margin: float = 1.0      # fixes farther outside the arena are refused [m]
    covariance_gate_factor: float = 1e3   # refuse eigenvalues beyond [c_min/f, f c_max]
    range_noise: float = 0.0            # std of the range sensor the range gate allows [m]

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, "
                             f"not {self.controller!r}")
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {', '.join(TASKS)}, not {self.task!r}")
        for name, valid in (('law', LAWS), ('unicycle_mapping', MAPPINGS)):
            if getattr(self, name) not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}, "
                                 f"not {getattr(self, name)!r}")
        if self.belief not in BELIEF_MODES:
            raise ValueError(f"belief must be one of {', '.join(BELIEF_MODES)}, "
                             f"not {self.belief!r}")
        for name in ('n_robots', 'max_neighbors', 'gate_reset_after'):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1')
        if not self.lookahead > 0.0:
            raise ValueError(f'lookahead must be > 0, not {self.lookahead!r}')
        if not 0.0 <= self.gate_false_alarm < 1.0:
            raise ValueError(f'gate_false_alarm must be in [0, 1), not {self.gate_false_alarm!r}')
        if not self.covariance_gate_factor >= 1.0:
            raise ValueError('covariance_gate_factor must be >= 1, '
                             f'not {self.covariance_gate_factor!r}')
        for name in ('arena_gate_margin', 'range_noise'):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f'{name} must be >= 0, not {getattr(self, name)!r}')
        if len(self.formation_centre) not in (0, 2):
            raise ValueError('formation_centre must be empty or (x, y), '
                             f'not {tuple(self.formation_centre)!r}')
        if len(self.formation_slots) and sorted(self.formation_slots) != list(
                range(self.n_robots)):
            raise ValueError(f'formation_slots must be a permutation of 0..{self.n_robots - 1}'
                             f', not {list(self.formation_slots)!r}')

    @classmethod
    def field_names(cls) -> List[str]:
        return [f.name for f in fields(cls)]

    @property
    def control_lookahead(self) -> float:
        """Distance [m] of the controlled point ahead of the wheel axis (0: the centre)."""
        return self.lookahead if self.unicycle_mapping == 'lookahead' else 0.0

    @property
    def buffer(self) -> float:
        """CBF buffer on d_th [m]: ``safety_buffer``, or derived from the model (eq. B1)."""
        return resolve_buffer(
            self.safety_buffer, self.process_noise, self.cbf_gain, self.dt, self.barrier_sigmas,
            lookahead_step_error(self.control_lookahead, self.omega_max, self.dt))

    def safety_params(self) -> SafetyParams:
        """The filter's parameters, for the controlled points.

        With a look-ahead ``l`` the barriers hold between points ``l`` ahead of
        the robots, so every margin grows by what it takes for the robots
        themselves: ``2 l`` between two robots, ``l`` to an obstacle or a wall.
        """
        la = self.control_lookahead
        return SafetyParams(
            # The buffer absorbs the per-step jitter of EKF means, which the
            # mean dynamics m(k+1) = m(k) + dt u of the CBF rows do not model.
            d_th=self.d_th + self.buffer + 2.0 * la, buffer=self.buffer, eps=self.eps,
            gamma=self.cbf_gain, sensing_range=self.sensing_range,
            connectivity_margin=self.connectivity_margin + 2.0 * la, bounds=tuple(self.arena),
            boundary_margin=self.boundary_margin + la, v_max=self.v_max,
            obstacle_d_th=self.obstacle_d_th + la, enable_connectivity=self.connectivity)

    def gains(self) -> LawGains:
        return LawGains(k_consensus=self.k_consensus, k_target=self.k_target,
                        target_speed_cap=self.target_speed_cap, weight_floor=self.weight_floor,
                        law=self.law, v_max=self.v_max, k_spacing=self.k_spacing)


class OwnBelief(NamedTuple):
    """What an agent publishes about itself at a step (the Belief message's payload)."""

    mean: np.ndarray          # (2,) [m]
    cov: np.ndarray           # (2, 2) [m^2]
    heading: float            # [rad]
    heading_var: float        # [rad^2]
    clamped: bool
    fix: np.ndarray           # (2,) raw fix [m]
    fix_cov: np.ndarray       # (2, 2) [m^2]
    meeting: np.ndarray       # (2,) meeting-point estimate, eq. (S5) [m]


class NeighborBelief(NamedTuple):
    """A neighbour's belief as received (from a Belief message)."""

    robot_id: int
    mean: np.ndarray          # (2,) [m]
    cov: np.ndarray           # (2, 2) [m^2]
    fix: np.ndarray           # (2,) [m]
    fix_cov: np.ndarray       # (2, 2) [m^2]
    heading: float = 0.0      # [rad]: places the neighbour's look-ahead point
    meeting: Optional[np.ndarray] = None   # (2,) its meeting-point estimate, eq. (S5) [m]


class Decision(NamedTuple):
    """One control step's outcome."""

    v: float                  # [m/s]
    omega: float              # [rad/s]
    u_nom: np.ndarray         # (2,) [m/s]
    safety: SafetyResult
    n_saturated: int
    n_neighbors: int


def _heading_vectors(headings) -> np.ndarray:
    """Unit vectors (K, 2) along headings [rad]."""
    th = np.asarray(headings, float)
    return np.column_stack((np.cos(th), np.sin(th))).reshape(-1, 2)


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
        self.gains = dataclasses.replace(config.gains(),
                                         roll_sign=1.0 if self.robot_id % 2 == 0 else -1.0)
        self.estimator: Optional[BeliefEstimator] = None
        self.last_fix = None
        self.meeting: Optional[np.ndarray] = None
        self.obstacles = np.asarray(config.obstacles, float).reshape(-1, 3)
        self.filter = LocalSafetyFilter(config.max_neighbors, len(self.obstacles),
                                        config.safety_params())
        formation = config.task == 'formation'
        slots = config.formation_slots or None
        self._d_des = (circle_distances(config.n_robots, config.formation_radius, slots)
                       if formation else None)
        self._target = np.asarray(config.target, float)
        self._slots = (circle_positions(config.n_robots, config.formation_radius,
                                        slots=slots) if formation else None)
        if formation:
            # A formation is pinned to its centre when one is given, else free (eq. S3).
            self._target = (np.asarray(config.formation_centre, float)
                            if len(config.formation_centre) else None)
        self._kappa = kappa_eps(config.eps)
        # Plausibility gates (docs/safety.md, "Input plausibility gates").
        self.nis_gate = chi2_quantile(config.gate_false_alarm, 2)
        self.range_gate_q3 = chi2_quantile(config.gate_false_alarm, 3)
        self.fix_rejection: Optional[str] = None   # why the last fix was refused, or None
        self.innovation_streak = 0                 # consecutive innovation rejections
        self.estimator_resets = 0
        self._consistent = {}                      # robot id -> last range-consistent mean

    def on_fix(self, z, R, heading: float, heading_var: float) -> OwnBelief:
        """Fuse this step's fix (position z [m], covariance R [m^2], heading [rad]).

        The fix first passes the plausibility gates, in this order: its covariance
        within ``covariance_gate_factor`` of [c_min, c_max], its position within
        ``arena_gate_margin`` of the arena, and its normalized innovation squared
        (:meth:`BeliefEstimator.nis`) within the chi-square(2) quantile of
        1 - ``gate_false_alarm``. A refused fix is a missed measurement: the belief
        stays the EKF prediction and :attr:`fix_rejection` names the gate. After
        ``gate_reset_after`` consecutive innovation rejections the estimator is
        re-initialised from the last of them, as from a first fix (a kidnapped
        robot recovers); :attr:`estimator_resets` counts that.

        Raises
        ------
        FixRejected
            When a gate refuses the first fix (there is no prediction to keep).
        ValueError
            For a non-finite or non-SPD fix (the filter is unchanged).
        """
        z = np.asarray(z, float).reshape(2)
        R = np.asarray(R, float).reshape(2, 2)
        c = self.config
        self.fix_rejection = None
        if np.all(np.isfinite(z)) and np.all(np.isfinite(R)):
            if not covariance_in_gate(R, c.c_min, c.c_max, c.covariance_gate_factor):
                return self.refuse_fix(FIX_COVARIANCE)
            if outside_arena(z[0], z[1], c.arena, c.arena_gate_margin):
                return self.refuse_fix(OUTSIDE_ARENA)
            if self.estimator is not None and self.estimator.nis(z, R) > self.nis_gate:
                self.innovation_streak += 1
                if self.innovation_streak < c.gate_reset_after:
                    return self.refuse_fix(INNOVATION)
                self._initialise(z, R, heading, heading_var)
                self.estimator_resets += 1
                self.fix_rejection = INNOVATION
                self.innovation_streak = 0
                self.last_fix = (z.copy(), 0.5 * (R + R.T))
                return self.belief()
        first = self.estimator is None
        if self.estimator is None:
            self._initialise(z, R, heading, heading_var)
        else:
            self.estimator.update(z, R)
            self.estimator.update_heading(heading, heading_var)
        self.last_fix = (z.copy(), 0.5 * (R + R.T))
        self.innovation_streak = 0
        if first:
            # Eq. (S5) starts from this robot's first mean.
            self.meeting = self.estimator.mean.copy()
        return self.belief()

    def _initialise(self, z, R, heading, heading_var):
        """(Re-)start the EKF from a fix: mean (z, heading), covariance diag(R, heading_var)."""
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))
                and math.isfinite(heading) and heading_var > 0):
            raise ValueError('first fix must be finite with a positive heading variance')
        c = self.config
        P0 = np.zeros((3, 3))
        P0[:2, :2] = 0.5 * (R + R.T)
        P0[2, 2] = heading_var
        old = self.estimator
        self.estimator = BeliefEstimator(
            [z[0], z[1], heading], P0, pos_noise_std=c.process_noise,
            heading_noise_std=c.process_heading_noise, c_min=c.c_min, c_max=c.c_max)
        if old is not None:
            # The counters the node reports run on across a re-initialisation.
            self.estimator.n_clamped += old.n_clamped
            self.estimator.n_above_c_max += old.n_above_c_max

    def refuse_fix(self, reason: str) -> OwnBelief:
        """No usable fix this step (a gate named ``reason`` refused it): keep the prediction.

        Raises FixRejected before the first fix, when there is no prediction to keep.
        """
        self.fix_rejection = reason
        if self.estimator is None:
            raise FixRejected(reason)
        return self.belief()

    def screen_neighbor(self, nb: 'NeighborBelief', measured_range: Optional[float],
                        slack: float = 0.0):
        """Cross-check a neighbour's claimed mean against this robot's range to it.

        The claim passes when | ||m_j - m_i|| - r_ij | stays within
        :func:`wasser_agent.inputs.range_bound` of the two beliefs' covariances, the
        range noise ``range_noise`` and ``slack`` [m] (motion between the stamps),
        at the chi-square(3) quantile of 1 - ``gate_false_alarm``. A claim that fails
        must not steer the law: the neighbour is returned as an obstacle at its
        measured range, on the bearing of its last consistent mean (the claimed one
        if none), with Assumption 1's largest covariance c_max I, for
        :meth:`decide`'s ``keep_clear`` (the safety filter's collision rows only).

        Returns
        -------
        (NeighborBelief, reason)
            ``(nb, None)`` when consistent or no range was measured, else
            ``(obstacle, RANGE_MISMATCH)``.
        """
        if measured_range is None or self.estimator is None:
            return nb, None
        own = self.belief()
        reason = check_range(own.mean, own.cov, nb.mean, nb.cov, measured_range,
                             self.config.range_noise, self.range_gate_q3, slack)
        if reason is None:
            self._consistent[nb.robot_id] = np.asarray(nb.mean, float).copy()
            return nb, None
        toward = self._consistent.get(nb.robot_id, np.asarray(nb.mean, float)) - own.mean
        norm = math.hypot(*toward)
        bearing = toward / norm if norm > 0.0 else np.array((1.0, 0.0))
        mean = own.mean + measured_range * bearing
        cov = self.config.c_max * np.eye(2)
        return NeighborBelief(nb.robot_id, mean, cov, mean.copy(), cov.copy(), nb.heading), reason

    def belief(self) -> OwnBelief:
        """The belief N(m_i, C_i) to publish ('raw' mode: the last fix itself)."""
        b = self.estimator.belief()
        z, R = self.last_fix
        meeting = self.meeting.copy()
        if self.config.belief == 'raw':
            return OwnBelief(z.copy(), R.copy(), b.heading, b.heading_var, False, z, R, meeting)
        return OwnBelief(b.mean, b.cov, b.heading, b.heading_var, b.clamped, z, R, meeting)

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
        la = c.control_lookahead
        if k:
            m_j = np.array([nb.mean for nb in neighbors], float)
            C_j = np.array([nb.cov for nb in neighbors], float)
            ahead_j = la * _heading_vectors([nb.heading for nb in neighbors])
        else:
            m_j, C_j, ahead_j = np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2))
        # Everything is decided for the controlled points, l ahead of the robots.
        ahead_i = la * np.array((math.cos(own.heading), math.sin(own.heading)))
        q_i, q_j = own.mean + ahead_i, m_j + ahead_j
        if c.controller == 'gps':
            # [24]: consensus on the raw fixes, taken as exact.
            p_i = own.fix + ahead_i
            p_j = (np.array([nb.fix for nb in neighbors], float) + ahead_j if k
                   else np.zeros((0, 2)))
        else:
            p_i, p_j = q_i, q_j
        d_des = (self._d_des[self.robot_id, [nb.robot_id for nb in neighbors]]
                 if self._d_des is not None else None)
        meeting = self._meet([nb.meeting for nb in neighbors],
                             own.cov, [nb.cov for nb in neighbors])
        target = self._target
        if c.task == 'rendezvous' and c.law == 'spacing':
            target = meeting + ahead_i   # the meeting point, for the controlled point
        slots = None
        if self._slots is not None:
            slots = (self._slots[self.robot_id], self._slots[[nb.robot_id for nb in neighbors]])
        law = nominal_control(c.controller, c.task, p_i, own.cov, p_j, C_j, gains=self.gains,
                              d_th=c.d_th, d_des=d_des, target=target,
                              spacing=self._spacing(own.cov, C_j, own.fix_cov,
                                                    [nb.fix_cov for nb in neighbors]),
                              slots=slots,
                              obstacles=self._obstacle_margins(own.cov),
                              team_size=c.n_robots)
        if c.safety:
            # Preserve the edges that are inside the connectivity safe set; an edge
            # detected beyond R_s - margin cannot be pulled in without fighting the
            # collision constraints, so it is left free (it may be lost).
            reach = c.sensing_range - c.connectivity_margin - 2.0 * la
            keep = np.linalg.norm(q_j - q_i, axis=1) <= reach if c.connectivity else None
            if keep is not None and d_des is not None and c.law == 'spacing':
                # A formation keeps only the edges its shape has: holding on to every
                # edge of the start would forbid a large circle (slots metres apart).
                keep = keep & (d_des <= reach)
            elif keep is not None and c.law == 'spacing':
                # The rest keep only the relative neighbourhood graph of those edges:
                # still connected, and a robot is no longer held back by every
                # teammate it sees (a packing cluster gridlocked on its long edges).
                keep = relative_neighborhood(q_i, q_j, keep)
            q_s, C_s = q_j, C_j
            if keep_clear:
                q_s = np.vstack([q_j, [nb.mean for nb in keep_clear]
                                 + la * _heading_vectors([nb.heading for nb in keep_clear])])
                C_s = np.concatenate([C_j, [nb.cov for nb in keep_clear]])
                if keep is not None:
                    keep = np.concatenate([keep, np.zeros(len(keep_clear), bool)])
            # The paper's saturated 1/(W2 - d_th) weights give nominals of ~10 m/s;
            # capping at 10 v_max keeps the direction that lets a blocked robot slide
            # along a constraint. The 'spacing' law is already capped at v_max.
            speed = float(np.hypot(*law.u))
            cap = NOMINAL_CAP_FACTOR * c.v_max
            u_in = law.u * (cap / speed) if speed > cap else law.u
            res = self.filter.solve(q_i, own.cov, u_in, q_s, C_s, keep,
                                    self.obstacles if len(self.obstacles) else None)
        else:
            u = law.u
            speed = float(np.hypot(*u))
            if speed > c.v_max:
                u = u * (c.v_max / speed)
            res = SafetyResult(np.asarray(u, float), law.u, 'disabled', False)
        v, omega = self._to_unicycle(res.u, own.heading)
        self.estimator.predict(v, omega, c.dt)
        return Decision(float(v), float(omega), law.u, res, int(law.n_saturated), k)

    def _to_unicycle(self, u, heading):
        """Wheel commands whose realized motion satisfies the filter's rows (docs/safety.md).

        Look-ahead: the point moves at ``u`` exactly unless the turn rate clips;
        then the robot keeps turning at the limit and its forward speed is
        clipped into the rows' interval (0 where none is admissible: the point
        then only moves by ``l omega dt`` per step while the robot lines up).
        Remark 2: the centre moves along the heading only,
        so ``v`` is clipped into the rows' interval along the heading, and set to
        0 (turning toward ``u``) where no speed along it is admissible.
        """
        c = self.config
        e = np.array((math.cos(heading), math.sin(heading)))
        if c.unicycle_mapping == 'lookahead':
            v, omega, realized = lookahead_to_unicycle(u, heading, c.lookahead, c.v_max,
                                                       c.omega_max)
            if c.safety and c.clip_speed and not np.allclose(realized, u, rtol=0, atol=1e-12):
                # The turn rate clipped: keep turning, and pick the forward speed
                # that keeps the point's velocity v e + l omega e_perp within the rows.
                turn = c.lookahead * omega * np.array((-e[1], e[0]))
                lo, hi = self.filter.speed_interval(e, turn)
                v = min(max(v, lo), hi) if lo <= hi else 0.0
            return v, omega
        v, omega = to_unicycle(u, heading, c.k_omega, c.v_max, c.omega_max)
        if c.safety and c.clip_speed:
            lo, hi = self.filter.speed_interval(e)
            v = min(max(v, lo), hi) if lo <= hi else 0.0
        return v, omega

    def _meet(self, estimates, C_i=None, C_j=()):
        """Eq. (S5): replace this robot's meeting-point estimate by the mean of its own
        and its neighbours' (equal-neighbour averaging); returns it.

        Over a graph kept connected every estimate converges to one point in the
        convex hull of the robots' first means (Jadbabaie, Lin and Morse 2003), at
        the rate of the graph's normalized Laplacian: tens of steps where a step of
        1/N took hundreds, long enough for clusters to form round their own estimates.
        """
        known = [np.asarray(z, float) for z in estimates if z is not None]
        if known and self.config.controller == 'uncertainty':
            # Eq. (U2): well-localized robots anchor the meeting point.
            C_k = [c for z, c in zip(estimates, C_j) if z is not None]
            self.meeting = information_meeting(self.meeting, C_i, known, C_k)
        elif known:
            self.meeting = (self.meeting + np.sum(known, axis=0)) / (len(known) + 1)
        return self.meeting

    def _obstacle_margins(self, C_i):
        """Obstacles as circles of the radius the filter keeps the controlled point out of."""
        if not len(self.obstacles):
            return None
        c = self.config
        sig = math.sqrt(max(float(lambda_max_2x2(C_i)), 0.0))
        out = self.obstacles.copy()
        out[:, 2] += c.obstacle_d_th + c.control_lookahead + self._kappa * sig
        return out

    def _spacing(self, C_i, C_j, R_i=None, R_j=()):
        """Rest lengths s_ij of the 'spacing' law [m]: the CBF's margin plus a slack.

        The Wasserstein law knows the covariances, so its robots stop at the
        margin d_eff (8) the filter enforces; the baselines stop at d_th.  Both
        act on the controlled points, 2 l apart more than the robots need.
        """
        c = self.config
        base = c.d_th + c.buffer + 2.0 * c.control_lookahead + c.spacing_slack
        if c.controller == 'uncertainty' and len(C_j):
            # Eq. (U1): the margin with the buffer of the pair's own belief jitter.
            return rest_lengths(C_i, R_i, C_j, R_j, base=base, buffer=c.buffer,
                                kappa=self._kappa, process_noise=c.process_noise,
                                sigmas=c.barrier_sigmas, gamma=c.cbf_gain, dt=c.dt,
                                belief=c.belief)
        if c.controller != 'wasserstein' or not len(C_j):
            return base
        return base + self._kappa * np.sqrt(np.maximum(lambda_max_2x2(C_i + C_j), 0.0))
