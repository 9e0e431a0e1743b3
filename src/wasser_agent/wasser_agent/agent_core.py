"""One robot's decision step, free of ROS: belief, nominal law, safety filter, mapping.

:class:`AgentCore` is the robot as a set of one of the team kernel
(:class:`wasser_agent.team_kernel.TeamKernel`), which the reference runner steps
for the whole team at once: one implementation of the decision, so a lockstep
ROS run and a reference run produce the same numbers.  The agent node drives it
in this order:

1. :meth:`AgentCore.on_fix` with the robot's fix of step k: the plausibility
   gates, then the EKF update (the first fix initialises the filter); returns the
   belief to publish;
2. :meth:`AgentCore.decide` with the beliefs of the robots it detects at step k
   (sorted by id): nominal law, CBF-QP, Remark 2 mapping, then the EKF predict
   with the command it returns.
"""
import itertools
import math
from dataclasses import dataclass, field, fields
from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from wasser_agent.inputs import (FLAT, RANGE_MISMATCH, chi2_quantile, check_range,
                                 range_bound_floats)
from wasser_agent.laws import CONTROLLERS, LAWS, TASKS, LawGains
from wasser_agent.barriers import lookahead_step_error, resolve_buffer, unseen_speed_cap
from wasser_agent.safety import SafetyParams, SafetyResult
from wasser_agent.team_belief import FixRejected
from wasser_agent.team_kernel import Neighbors, TeamKernel
from wasser_agent.unicycle import MAPPINGS

__all__ = ['AgentConfig', 'AgentCore', 'Decision', 'FixRejected', 'NeighborBelief', 'OwnBelief',
           'decide_together', 'fuse_together', 'neighbor_edges']

BELIEF_MODES = ('ekf', 'raw')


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
    #: The values above as :data:`wasser_agent.inputs.FLAT` Python floats, when the
    #: caller has them (a received belief's ``CheckedBelief.flat``); None: read the arrays.
    flat: Optional[tuple] = None


class Decision(NamedTuple):
    """One control step's outcome."""

    v: float                  # [m/s]
    omega: float              # [rad/s]
    u_nom: np.ndarray         # (2,) [m/s]
    safety: SafetyResult
    n_saturated: int
    n_neighbors: int
    #: Bound on |v| from robots detected but known only by a range (inf: none) [m/s].
    speed_cap: float = math.inf


class EstimatorState(NamedTuple):
    """A snapshot of one robot's EKF (what the node reports and tests inspect)."""

    state: np.ndarray         # (3,) (x [m], y [m], theta [rad])
    state_cov: np.ndarray     # (3, 3) the filter's unclamped covariance
    n_clamped: int            # exposed covariances outside [c_min, c_max] so far
    n_above_c_max: int        # ... above c_max (reported, not cut)

    @property
    def mean(self) -> np.ndarray:
        """(2,) mean position [m]."""
        return self.state[:2].copy()


class AgentCore:
    """One robot: the team kernel stepped as a set of one, by :meth:`on_fix` and :meth:`decide`.

    Parameters
    ----------
    robot_id : int
        This robot's id, 0 <= robot_id < n_robots (its circle-formation slot).
    config : AgentConfig
        Controller, task, gains, margins and limits.
    kernel : TeamKernel, optional
        A kernel shared by the agents of one process, this robot its row ``row``
        (:func:`decide_together` then decides them in one call); default its own.
    row : int
        This robot's row in ``kernel``.
    """

    def __init__(self, robot_id: int, config: AgentConfig,
                 kernel: Optional[TeamKernel] = None, row: int = 0):
        self.robot_id = int(robot_id)
        self.config = config
        if kernel is None:
            kernel, row = TeamKernel(config, [self.robot_id]), 0
        elif not 0 <= row < kernel.n or int(kernel.ids[row]) != self.robot_id:
            raise ValueError(f'row {row} of the shared kernel is not robot {self.robot_id}')
        self.kernel = kernel
        self.row = int(row)
        # The kernel's rows argument: None (all, the fast path) when it is this robot's own.
        self._rows = None if kernel.n == 1 else [self.row]
        self.range_gate_q3 = chi2_quantile(config.gate_false_alarm, 3)
        self._consistent = {}                      # robot id -> last range-consistent mean

    # -- the estimator's state, for the node's status report ---------------------------

    @property
    def fix_rejection(self) -> Optional[str]:
        """Why the last fix was refused (a gate's reason), or None."""
        return self.kernel.belief.rejection[self.row]

    @property
    def estimator_resets(self) -> int:
        """Re-initialisations after ``gate_reset_after`` consecutive innovation rejections."""
        return int(self.kernel.belief.resets[self.row])

    @property
    def n_above_c_max(self) -> int:
        """Exposed covariances above c_max so far (reported, not cut)."""
        return int(self.kernel.belief.n_above_c_max[self.row])

    @property
    def nis_gate(self) -> float:
        """Chi-square(2) quantile of the innovation gate."""
        return self.kernel.belief.nis_gate

    @property
    def estimator(self) -> Optional['EstimatorState']:
        """The estimator's state (None before the first fix)."""
        b, r = self.kernel.belief, self.row
        if not b.ready[r]:
            return None
        return EstimatorState(b.x[r].copy(), b.P[r].copy(), int(b.n_clamped[r]),
                              int(b.n_above_c_max[r]))

    # -- steps ---------------------------------------------------------------------------

    def on_fix(self, z, R, heading: float, heading_var: float) -> OwnBelief:
        """Fuse this step's fix (position z [m], covariance R [m^2], heading [rad]).

        The fix first passes the plausibility gates, in this order: its covariance
        within ``covariance_gate_factor`` of [c_min, c_max], its position within
        ``arena_gate_margin`` of the arena, and its normalized innovation squared
        within the chi-square(2) quantile of 1 - ``gate_false_alarm``. A refused
        fix is a missed measurement: the belief stays the EKF prediction and
        :attr:`fix_rejection` names the gate. After ``gate_reset_after``
        consecutive innovation rejections the estimator is re-initialised from
        the last of them, as from a first fix (a kidnapped robot recovers);
        :attr:`estimator_resets` counts that.  (:meth:`TeamBelief.fuse`.)

        Raises
        ------
        FixRejected
            When a gate refuses the first fix (there is no prediction to keep).
        ValueError
            For a non-finite or non-SPD fix (the filter is unchanged).
        """
        z = np.asarray(z, float).reshape(1, 2)
        R = np.asarray(R, float).reshape(1, 2, 2)
        status = self.kernel.fuse(z, R, np.array([float(heading)]),
                                  np.array([float(heading_var)]), self._rows)
        self.kernel.belief.raise_for(status, self._rows)
        return self.belief()

    def refuse_fix(self, reason: str) -> OwnBelief:
        """No usable fix this step (a gate named ``reason`` refused it): keep the prediction.

        Raises FixRejected before the first fix, when there is no prediction to keep.
        """
        self.kernel.belief.raise_for(self.kernel.belief.refuse(self._rows, reason),
                                     self._rows)
        return self.belief()

    def screen_neighbor(self, nb: 'NeighborBelief', measured_range: Optional[float],
                        slack: float = 0.0, own: Optional[OwnBelief] = None):
        """Cross-check a neighbour's claimed mean against this robot's range to it.

        The claim passes when | ||m_j - m_i|| - r_ij | stays within
        :func:`wasser_agent.inputs.range_bound` of the two beliefs' covariances, the
        range noise ``range_noise`` and ``slack`` [m] (motion between the stamps),
        at the chi-square(3) quantile of 1 - ``gate_false_alarm``. A claim that fails
        must not steer the law: the neighbour is returned as an obstacle at its
        measured range, on the bearing of its last consistent mean (the claimed one
        if none), with Assumption 1's largest covariance c_max I, for
        :meth:`decide`'s ``keep_clear`` (the safety filter's collision rows only).

        ``own``: this step's :meth:`belief`, when the caller screens several neighbours.

        Returns
        -------
        (NeighborBelief, reason)
            ``(nb, None)`` when consistent or no range was measured, else
            ``(obstacle, RANGE_MISMATCH)``.
        """
        if measured_range is None or not self.kernel.belief.ready[self.row]:
            return nb, None
        own = self.belief() if own is None else own
        reason = check_range(own.mean, own.cov, nb.mean, nb.cov, measured_range,
                             self.config.range_noise, self.range_gate_q3, slack)
        if reason is None:
            self._consistent[nb.robot_id] = tuple(np.asarray(nb.mean, float).tolist())
            return nb, None
        return self._stand_in(nb, measured_range, own), reason

    def screen_neighbors(self, nbs: Sequence['NeighborBelief'], measured_ranges,
                         slacks, own: Optional[OwnBelief] = None) -> list:
        """:meth:`screen_neighbor` of several neighbours at once: (nb, reason) of each.

        ``measured_ranges[k]`` is None where no range was measured.  The gate is
        :func:`wasser_agent.inputs.check_range`'s in the same Python floats (its
        decisions exactly), without its conversions per neighbour.
        """
        out = [(nb, None) for nb in nbs]
        if all(r is None for r in measured_ranges) or not self.kernel.belief.ready[self.row]:
            return out
        own = self.belief() if own is None else own
        ia, ib, ib2, id_ = np.asarray(own.cov, float).ravel().tolist()
        xi, yi = np.asarray(own.mean, float).tolist()
        noise, q3 = self.config.range_noise, self.range_gate_q3
        for k, (nb, r) in enumerate(zip(nbs, measured_ranges)):
            if r is None:
                continue
            xj, yj, a, b, b2, d = nb.flat[:6] if nb.flat is not None else _mean_cov_floats(nb)
            bound = range_bound_floats(ia + a, ib + b, ib2 + b2, id_ + d, noise, q3, slacks[k])
            if abs(math.hypot(xj - xi, yj - yi) - r) > bound:
                out[k] = (self._stand_in(nb, r, own), RANGE_MISMATCH)
            else:
                self._consistent[nb.robot_id] = (xj, yj)
        return out

    def _stand_in(self, nb: 'NeighborBelief', measured_range: float, own: OwnBelief):
        """The obstacle a neighbour whose claim failed the range gate is kept clear of."""
        toward = np.asarray(self._consistent.get(nb.robot_id, nb.mean), float) - own.mean
        norm = math.hypot(*toward)
        bearing = toward / norm if norm > 0.0 else np.array((1.0, 0.0))
        mean = own.mean + measured_range * bearing
        cov = self.config.c_max * np.eye(2)
        return NeighborBelief(nb.robot_id, mean, cov, mean.copy(), cov.copy(), nb.heading)

    def belief(self) -> OwnBelief:
        """The belief N(m_i, C_i) to publish ('raw' mode: the last fix itself)."""
        return _own_belief(self.kernel.published(self._rows), 0)

    def decide(self, neighbors: Sequence[NeighborBelief],
               keep_clear: Sequence[NeighborBelief] = (), unseen=(),
               held: bool = False) -> Decision:
        """Compute this step's command from the neighbours' beliefs, then EKF-predict.

        ``neighbors`` must be the beliefs of the detected robots for this step,
        in ascending id order (the order fixes the floating-point sums).
        ``keep_clear`` are detected robots without a current belief (silent,
        stale): left out of the law, kept in the safety filter's collision rows.
        ``unseen`` are the measured ranges [m] (None: not measured) of detected
        robots without any belief: the forward speed is capped so that no motion
        can close them below ``d_th`` (:meth:`unseen_cap`).
        ``held``: an e-stop holds the robot: the command is zero, and so is the motion
        the EKF predicts.
        """
        return decide_together([self], [(neighbors, keep_clear, unseen, held)])[0]

    def unseen_cap(self, ranges) -> float:
        """Speed cap [m/s] near robots known only by their ranges (inf for none):
        :func:`wasser_agent.barriers.unseen_speed_cap` keeping ``d_th`` plus
        ``barrier_sigmas`` range-noise deviations, the others at up to ``v_max``."""
        c = self.config
        return unseen_speed_cap(ranges, c.d_th + c.barrier_sigmas * c.range_noise,
                                c.cbf_gain, c.v_max)


def _own_belief(p, b: int) -> OwnBelief:
    """Row ``b`` of :meth:`TeamKernel.published` beliefs ``p`` as an OwnBelief."""
    return OwnBelief(p.mean[b], p.cov[b], float(p.heading[b]), float(p.heading_var[b]),
                     bool(p.clamped[b]), p.fix[b], p.fix_cov[b], p.meeting[b])


def _check_shared(cores):
    kernel = cores[0].kernel
    rows = [c.row for c in cores]
    if any(c.kernel is not kernel for c in cores) or len(set(rows)) < len(rows):
        raise ValueError('the cores must be distinct rows of one kernel')
    return kernel


def fuse_together(cores: Sequence[AgentCore], fixes) -> list:
    """:meth:`AgentCore.on_fix` of agents sharing one kernel, in one kernel call.

    ``fixes[k]`` = (z, R, heading, heading_var) of ``cores[k]``.  Returns per core
    its OwnBelief, or the exception (FixRejected, ValueError) its ``on_fix`` raises.
    """
    if len(cores) == 1:
        try:
            return [cores[0].on_fix(*fixes[0])]
        except (FixRejected, ValueError) as exc:
            return [exc]
    kernel = _check_shared(cores)
    order = sorted(range(len(cores)), key=lambda k: cores[k].row)
    rows = [cores[k].row for k in order]
    z = np.array([np.asarray(fixes[k][0], float).reshape(2) for k in order])
    R = np.array([np.asarray(fixes[k][1], float).reshape(2, 2) for k in order])
    status = kernel.fuse(z, R, np.array([float(fixes[k][2]) for k in order]),
                         np.array([float(fixes[k][3]) for k in order]), rows)
    out = [None] * len(cores)
    p = None
    for b, k in enumerate(order):
        try:
            kernel.belief.raise_for(status[b:b + 1], rows[b:b + 1])
        except (FixRejected, ValueError) as exc:
            out[k] = exc
            continue
        if p is None:       # every fused row's belief in one call (core.belief() of each)
            p = kernel.published(rows)
        out[k] = _own_belief(p, b)
    return out


def decide_together(cores: Sequence[AgentCore], inputs) -> List[Decision]:
    """:meth:`AgentCore.decide` of agents sharing one kernel, in one kernel call.

    ``inputs[k]`` = (neighbors, keep_clear[, unseen ranges[, held]]) of ``cores[k]``;
    the cores must be distinct rows of one kernel.  Each decision is the one its core
    would make alone.
    """
    kernel = _check_shared(cores)
    order = sorted(range(len(cores)), key=lambda k: cores[k].row)
    rows = [cores[k].row for k in order]
    nb = _group_edges([inputs[k] for k in order])
    caps = [cores[k].unseen_cap(inputs[k][2]) if len(inputs[k]) > 2 else math.inf
            for k in order]
    capped = any(math.isfinite(cap) for cap in caps)
    held = [len(inputs[k]) > 3 and bool(inputs[k][3]) for k in order]
    d = kernel.decide(nb, rows=None if kernel.n == len(rows) == 1 else rows,
                      v_cap=caps if capped else None, hold=held if any(held) else None)
    out = [None] * len(cores)
    for b, k in enumerate(order):
        out[k] = Decision(float(d.v[b]), float(d.omega[b]), d.u_nom[b], d.safety.robot(b),
                          int(d.n_saturated[b]), int(d.n_neighbors[b]), caps[b])
    return out


def neighbor_edges(neighbors: Sequence[NeighborBelief],
                   keep_clear: Sequence[NeighborBelief] = ()):
    """One robot's :class:`wasser_agent.team_kernel.Neighbors`: its neighbours, then the
    robots it keeps clear of."""
    return _group_edges([(neighbors, keep_clear)])


def _mean_cov_floats(nb: NeighborBelief) -> list:
    """A neighbour's mean and covariance entries, row-major, as Python floats
    (:data:`wasser_agent.inputs.FLAT`'s first six)."""
    return np.asarray(nb.mean, float).reshape(2).tolist() + \
        np.asarray(nb.cov, float).reshape(4).tolist()


def _flat(nb: NeighborBelief) -> tuple:
    """``nb``'s :data:`wasser_agent.inputs.FLAT` floats, read from its arrays."""
    if nb.flat is not None:
        return nb.flat
    meeting = (np.nan, np.nan) if nb.meeting is None else nb.meeting
    return (*_mean_cov_floats(nb), *np.asarray(nb.fix, float).reshape(2).tolist(),
            *np.asarray(nb.fix_cov, float).reshape(4).tolist(), float(nb.heading),
            *np.asarray(meeting, float).reshape(2).tolist())


def _group_edges(inputs) -> Neighbors:
    """The :func:`neighbor_edges` of several robots (``inputs[b]`` = (neighbours,
    keep_clear, ...) of robot ``b`` of the call) one after the other, as one edge list."""
    every, owner, clear = [], [], []
    for b, (neighbors, keep_clear, *_) in enumerate(inputs):
        every += neighbors
        every += keep_clear
        owner += [b] * (len(neighbors) + len(keep_clear))
        clear += [False] * len(neighbors) + [True] * len(keep_clear)
    if not every:
        return Neighbors.empty()
    e = len(every)
    # Every edge's values in one array (each neighbour's floats are converted once, when
    # its belief is checked), then each field a contiguous copy of its columns.
    a = np.fromiter(itertools.chain.from_iterable(_flat(nb) for nb in every), float,
                    FLAT * e).reshape(e, FLAT)
    return Neighbors(
        np.array(owner, np.intp), np.array([nb.robot_id for nb in every], np.intp),
        a[:, 0:2].copy(), a[:, 2:6].reshape(e, 2, 2).copy(), a[:, 6:8].copy(),
        a[:, 8:12].reshape(e, 2, 2).copy(), a[:, 12].copy(), a[:, 13:15].copy(),
        np.array([nb.meeting is not None for nb in every], bool), np.array(clear, bool))
