"""The robot's decision for any set of robots at once: belief, law, safety filter, mapping.

One implementation of what a robot does each step, arrays in and arrays out.
The agent node steps the set of one (:class:`wasser_agent.agent_core.AgentCore`
wraps it), a process hosting several agents steps each of them, and the
reference runner steps the whole team in one call; a robot's numbers do not
depend on the batch it is stepped in (:mod:`wasser_agent.segments`), which is
what lets a lockstep ROS run equal the reference run.

Each step, for robots ``0..n-1`` of the batch (their robot ids in ``ids``):

1. :meth:`TeamKernel.fuse` with this step's fixes: the plausibility gates and
   the EKF update (:class:`wasser_agent.team_belief.TeamBelief`); the beliefs
   to publish are :meth:`TeamKernel.published`;
2. :meth:`TeamKernel.decide` with the beliefs each robot has of the robots it
   detects (a :class:`Neighbors` edge list): the meeting point (eq. S5), the
   nominal law (:func:`wasser_agent.team_laws.team_nominal`), the CBF-QP
   (:class:`wasser_agent.team_safety.TeamSafetyFilter`), the unicycle mapping,
   then the EKF predict with the commands.

Pure numpy, no ROS.
"""
from typing import NamedTuple, Optional

import numpy as np

from wasser_agent.barriers import kappa_eps, lambda_max_2x2
from wasser_agent.laws import circle_distances, circle_positions
from wasser_agent.segments import segment_count
from wasser_agent.team_belief import TeamBelief
from wasser_agent.team_laws import team_meeting, team_nominal, team_spacing
from wasser_agent.team_safety import (TeamSafetyFilter, relative_neighborhood_edges,
                                      team_to_unicycle)

#: The paper's law's nominal is capped at this multiple of v_max before the filter
#: (its saturated weights give ~10 m/s; the 'spacing' law is capped at v_max itself).
NOMINAL_CAP_FACTOR = 10.0


class Neighbors(NamedTuple):
    """What the robots of a batch know of the robots they detect: one entry per edge.

    Edges are sorted by ``owner``; a robot's edges are its neighbours with a
    current belief in ascending id order, then (``clear`` set) the detected
    robots without one, which the safety filter keeps clear of and the law
    ignores.
    """

    owner: np.ndarray         # (E,) index of the robot in the batch
    robot_id: np.ndarray      # (E,) the neighbour's robot id
    mean: np.ndarray          # (E, 2) [m]
    cov: np.ndarray           # (E, 2, 2) [m^2]
    fix: np.ndarray           # (E, 2) its raw fix [m]
    fix_cov: np.ndarray       # (E, 2, 2) [m^2]
    heading: np.ndarray       # (E,) [rad]: places its look-ahead point
    meeting: np.ndarray       # (E, 2) its meeting-point estimate, eq. (S5) [m]
    has_meeting: np.ndarray   # (E,) bool: ``meeting`` is known
    clear: np.ndarray         # (E,) bool: keep clear only (no current belief)
    #: (E,) the neighbour's index in this batch when ``cov`` is that robot's published
    #: covariance bit for bit (-1: a belief from elsewhere); None: unknown.
    row: Optional[np.ndarray] = None

    @classmethod
    def empty(cls) -> 'Neighbors':
        z2 = np.zeros((0, 2))
        z22 = np.zeros((0, 2, 2))
        zi = np.zeros(0, np.intp)
        zb = np.zeros(0, bool)
        return cls(zi, zi, z2, z22, z2, z22, np.zeros(0), z2, zb, zb)


class Published(NamedTuple):
    """The beliefs a batch publishes (the Belief message's payload), arrays over robots."""

    mean: np.ndarray          # (n, 2) [m]
    cov: np.ndarray           # (n, 2, 2) [m^2]
    heading: np.ndarray       # (n,) [rad]
    heading_var: np.ndarray   # (n,) [rad^2]
    clamped: np.ndarray       # (n,) bool
    fix: np.ndarray           # (n, 2) raw fix [m]
    fix_cov: np.ndarray       # (n, 2, 2) [m^2]
    meeting: np.ndarray       # (n, 2) meeting-point estimate, eq. (S5) [m]


class TeamDecision(NamedTuple):
    """One control step's outcome for a batch."""

    v: np.ndarray             # (n,) [m/s]
    omega: np.ndarray         # (n,) [rad/s]
    u_nom: np.ndarray         # (n, 2) nominal input [m/s]
    safety: object            # the filter's result arrays (TeamSafetyResult)
    n_saturated: np.ndarray   # (n,)
    n_neighbors: np.ndarray   # (n,) neighbours in the law


def _unit(headings) -> np.ndarray:
    th = np.asarray(headings, float).reshape(-1)
    out = np.empty((len(th), 2))
    out[:, 0], out[:, 1] = np.cos(th), np.sin(th)
    return out


class TeamKernel:
    """Estimator, law and filter of the robots ``ids``, stepped together.

    Parameters
    ----------
    config : AgentConfig
        Controller, task, gains, margins and limits (the same for every robot).
    ids : sequence of int
        Robot ids of the batch, each in ``[0, config.n_robots)``.
    """

    def __init__(self, config, ids):
        self.config = c = config
        self.ids = np.asarray(ids, np.intp).reshape(-1)
        n = len(self.ids)
        if n and (self.ids.min() < 0 or self.ids.max() >= c.n_robots):
            raise ValueError(f'robot ids must be in [0, {c.n_robots}), not {self.ids.tolist()}')
        self.n = n
        self.belief = TeamBelief(n, c)
        # eq. (S2): even ids roll counter-clockwise, odd ids clockwise.
        self.roll_sign = np.where(self.ids % 2 == 0, 1.0, -1.0)
        self.obstacles = np.asarray(c.obstacles, float).reshape(-1, 3)
        self.filter = TeamSafetyFilter(c.max_neighbors, len(self.obstacles), c.safety_params())
        self.gains = c.gains()
        formation = c.task == 'formation'
        slots = c.formation_slots or None
        self._d_des = (circle_distances(c.n_robots, c.formation_radius, slots)
                       if formation else None)
        self._slots = (circle_positions(c.n_robots, c.formation_radius, slots=slots)
                       if formation else None)
        self._target = np.asarray(c.target, float)
        if formation:
            # A formation is pinned to its centre when one is given, else free (eq. S3).
            self._target = (np.asarray(c.formation_centre, float)
                            if len(c.formation_centre) else None)
        self._kappa = kappa_eps(c.eps)
        la = c.control_lookahead
        self._spacing_base = c.d_th + c.buffer + 2.0 * la + c.spacing_slack

    # -- estimator -------------------------------------------------------------------

    def fuse(self, z, R, heading, heading_var, rows=None):
        """Fuse this step's fixes of robots ``rows`` (default all); see :meth:`TeamBelief.fuse`."""
        return self.belief.fuse(z, R, heading, heading_var, rows)

    def published(self, rows=None) -> Published:
        """The beliefs N(m_i, C_i) to publish ('raw' mode: the last fixes themselves),
        of robots ``rows`` (indices in the batch; default all)."""
        b = self.belief
        # Only the rows asked for, each array a copy (indexing by an index array).
        sel = np.arange(self.n) if rows is None else np.asarray(rows, np.intp).reshape(-1)
        z, R = b.last_z[sel], b.last_R[sel]
        mean, cov, heading, heading_var, clamped = b.exposed(sel)
        if self.config.belief == 'raw':
            return Published(z, R, heading, heading_var, np.zeros(len(sel), bool), z.copy(),
                             R.copy(), b.meeting[sel])
        return Published(mean, cov, heading, heading_var, clamped, z, R, b.meeting[sel])

    # -- decision --------------------------------------------------------------------

    def decide(self, nb: Neighbors, own: Optional[Published] = None,
               rows=None, v_cap=None, hold=None) -> TeamDecision:
        """Commands of the robots from their neighbours' beliefs, then the EKF predict.

        ``nb`` lists, for every robot of the batch, the beliefs of the robots it
        detects this step, as :class:`Neighbors` describes; ``own`` is this step's
        :meth:`published` beliefs when the caller already has them.  With ``rows``
        (ascending indices in the batch) only those robots decide and predict: the
        decision's arrays and ``nb.owner`` index into ``rows``, and each robot's
        numbers are those it gets stepped with the whole batch or alone.
        ``v_cap`` (one per deciding robot, ``inf`` for none) bounds each robot's forward
        speed |v| [m/s] before the predict: :func:`wasser_agent.barriers.unseen_speed_cap`
        near robots known only by a range. ``hold`` (one bool per deciding robot) zeroes
        the commands of the robots an e-stop holds, and so their predict: the robot
        stands still, and an EKF predicting the motion it asked for would drift from
        its fixes.
        """
        c = self.config
        sel = None if rows is None else np.asarray(rows, np.intp).reshape(-1)
        n = self.n if sel is None else len(sel)
        if own is None:
            own = self.published(sel)
        m_i, C_i = own.mean, own.cov
        th_i, fix_i, R_i = own.heading, own.fix, own.fix_cov
        ids = self.ids if sel is None else self.ids[sel]
        roll_sign = self.roll_sign if sel is None else self.roll_sign[sel]
        prior_meeting = self.belief.meeting if sel is None else self.belief.meeting[sel]
        la = c.control_lookahead
        clear = np.asarray(nb.clear, bool)
        # The law's edges: all of them (the arrays themselves) unless some are keep-clear.
        law = ~clear if clear.any() else slice(None)
        owner = np.asarray(nb.owner, np.intp)
        lo = owner[law]
        nb_id = np.asarray(nb.robot_id, np.intp)[law]
        C_j = nb.cov[law]
        # Everything is decided for the controlled points, l ahead of the robots.
        ahead_i = la * _unit(th_i)
        ahead_all = la * _unit(nb.heading)
        q_i = m_i + ahead_i
        q_all = nb.mean + ahead_all
        q_j = q_all[law]
        if c.controller == 'gps':
            # [24]: consensus on the raw fixes, taken as exact.
            p_i, p_j = fix_i + ahead_i, nb.fix[law] + ahead_all[law]
        else:
            p_i, p_j = q_i, q_j
        d_des = self._d_des[ids[lo], nb_id] if self._d_des is not None else None
        meeting = team_meeting(prior_meeting, lo, nb.meeting[law],
                               np.asarray(nb.has_meeting, bool)[law],
                               controller=c.controller, C_i=C_i, C_j=C_j)
        if sel is None:
            self.belief.meeting[:] = meeting
        else:
            self.belief.meeting[sel] = meeting
        target = self._target
        if c.task == 'rendezvous' and c.law == 'spacing':
            target = meeting + ahead_i   # the meeting point, for the controlled point
        slots = None
        if self._slots is not None:
            slots = (self._slots[ids], self._slots[nb_id])
        spacing = self.spacing(C_i, lo, C_j, R_i, nb.fix_cov[law])
        result = team_nominal(c.controller, c.task, p_i, C_i, lo, p_j, C_j, gains=self.gains,
                              d_th=c.d_th, d_des=d_des, target=target, spacing=spacing,
                              lone_spacing=self._spacing_base, slots=slots,
                              obstacles=self._obstacle_margins(C_i), team_size=c.n_robots,
                              roll_sign=roll_sign,
                              j_rows=None if nb.row is None else nb.row[law])
        u_law = result.u
        speed = np.hypot(u_law[:, 0], u_law[:, 1])
        if c.safety:
            keep = self._kept_edges(q_i, lo, q_j, d_des)
            keep_all = np.zeros(len(owner), bool)
            if keep is not None:
                keep_all[law] = keep
            # The paper's saturated 1/(W2 - d_th) weights give nominals of ~10 m/s;
            # capping at 10 v_max keeps the direction that lets a blocked robot slide
            # along a constraint. The 'spacing' law is already capped at v_max.
            cap = NOMINAL_CAP_FACTOR * c.v_max
            with np.errstate(divide='ignore', invalid='ignore'):
                u_in = np.where((speed > cap)[:, None], u_law * (cap / speed)[:, None], u_law)
            res = self.filter.solve(q_i, C_i, u_in, owner, q_all, nb.cov,
                                    keep_all if keep is not None else None,
                                    self.obstacles if len(self.obstacles) else None)
        else:
            with np.errstate(divide='ignore', invalid='ignore'):
                u = np.where((speed > c.v_max)[:, None], u_law * (c.v_max / speed)[:, None],
                             u_law)
            res = self.filter.disabled(u, u_law)
        v, omega = team_to_unicycle(c.unicycle_mapping, res.u, th_i, lookahead=c.lookahead,
                                    k_omega=c.k_omega, v_max=c.v_max, omega_max=c.omega_max,
                                    clip=c.safety and c.clip_speed,
                                    filt=self.filter if c.safety else None)
        if v_cap is not None:
            cap = np.asarray(v_cap, float).reshape(n)
            v = np.clip(v, -cap, cap)
        if hold is not None:
            held = np.asarray(hold, bool).reshape(n)
            v, omega = np.where(held, 0.0, v), np.where(held, 0.0, omega)
        self.belief.predict(v, omega, c.dt, sel)
        return TeamDecision(v, omega, u_law, res, np.asarray(result.n_saturated, int),
                            segment_count(lo, n))

    def spacing(self, C_i, owner, C_j, R_i, R_j):
        """Rest lengths s_ij [m] of the 'spacing' law on each edge (:func:`team_spacing`)."""
        c = self.config
        return team_spacing(c.controller, self._spacing_base, C_i, owner, C_j, R_i, R_j,
                            kappa=self._kappa, buffer=c.buffer, process_noise=c.process_noise,
                            sigmas=c.barrier_sigmas, gamma=c.cbf_gain, dt=c.dt, belief=c.belief)

    def _kept_edges(self, q_i, owner, q_j, d_des) -> Optional[np.ndarray]:
        """Edges whose connectivity the filter preserves (None: no connectivity rows).

        An edge detected beyond R_s - margin cannot be pulled in without fighting
        the collision constraints, so it is left free (it may be lost).
        """
        c = self.config
        if not c.connectivity:
            return None
        reach = c.sensing_range - c.connectivity_margin - 2.0 * c.control_lookahead
        gap = q_j - q_i[owner]
        keep = np.sqrt(gap[:, 0] * gap[:, 0] + gap[:, 1] * gap[:, 1]) <= reach   # |gap|
        if d_des is not None and c.law == 'spacing':
            # A formation keeps only the edges its shape has: holding on to every
            # edge of the start would forbid a large circle (slots metres apart).
            return keep & (d_des <= reach)
        if c.law == 'spacing':
            # The rest keep only the relative neighbourhood graph of those edges:
            # still connected, and a robot is no longer held back by every
            # teammate it sees (a packing cluster gridlocked on its long edges).
            return relative_neighborhood_edges(q_i, owner, q_j, keep)
        return keep

    def _obstacle_margins(self, C_i) -> Optional[np.ndarray]:
        """Obstacles (n, K, 3) as circles of the radius the filter keeps each point out of."""
        if not len(self.obstacles):
            return None
        c = self.config
        sig = np.sqrt(np.maximum(lambda_max_2x2(C_i), 0.0))
        out = np.repeat(self.obstacles[None], len(C_i), axis=0)
        out[:, :, 2] += (c.obstacle_d_th + c.control_lookahead) + self._kappa * sig[:, None]
        return out


def team_neighbors(published: Published, pairs, ids=None) -> Neighbors:
    """Every robot's neighbours from a team's published beliefs and its detected pairs.

    ``pairs`` = (i, j) arrays of detections, sorted by ``i`` then ``j``
    (:func:`wasser_agent.neighbors.pairs_within`); the team's robots are its
    indices 0..N-1 (robot ids ``ids``, default the same).
    """
    i, j = (np.asarray(a, np.intp) for a in pairs[:2])
    p = published
    ids = np.arange(len(p.mean)) if ids is None else np.asarray(ids, np.intp)
    return Neighbors(i, ids[j], p.mean[j], p.cov[j], p.fix[j], p.fix_cov[j], p.heading[j],
                     p.meeting[j], np.ones(len(j), bool), np.zeros(len(j), bool), j)
