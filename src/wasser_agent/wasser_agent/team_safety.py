"""The chance-constrained CBF safety filter of any set of robots at once (paper eqs. (8)-(10)).

Each robot of the batch solves its own two-variable QP, exactly as
:mod:`wasser_agent.safety` describes it (the rows, the responsibility split,
the exact solver :mod:`wasser_agent.qp2` and the recovery policy); this module
builds and solves all of them together, arrays in and arrays out.
:class:`wasser_agent.safety.LocalSafetyFilter` is this filter with a batch of
one, so the agent node and the reference runner step the same code.

Data model (:mod:`wasser_agent.segments`): robots ``0..n-1`` of the batch carry
per-robot arrays (n, ...); what robot ``i`` knows of the robots near it is a
list of *edges*, sorted by ``owner``, in the order the one-robot filter gets its
neighbours (ascending id, then the keep-clear extras): that order fixes the QP's
row order and so the solver's tie-breaks.

Batch invariance.  A robot's rows are built with elementwise operations only
(no BLAS product, no reduction whose length depends on the batch besides exact
ones: min, max, any, counts), and padded into an ``(n, W, 2)`` block whose
padding rows (``A = 0``, ``b = -inf``) the solver ignores.  A robot's result
is therefore bit-identical whether it is solved alone or with others, and
whatever the padding width ``W``.

Pure numpy, no ROS.
"""

from dataclasses import dataclass
import math
import time
from typing import Optional, Tuple

import numpy as np

from wasser_agent import qp2
from wasser_agent.barriers import (SafetyParams, _obstacle_rows, _unit, kappa_eps,
                                   lambda_max_2x2, relative_neighborhood_edges, speed_polygon)
from wasser_agent.unicycle import lookahead_to_unicycle_array, to_unicycle

__all__ = ['ROW_KINDS', 'SafetyResult', 'TeamSafetyResult', 'TeamSafetyFilter',
           'relative_neighborhood_edges', 'team_to_unicycle']

#: Row kinds, in the order of :class:`SafetyResult`'s active counts.
ROW_KINDS = ('collision', 'connectivity', 'obstacle', 'boundary', 'speed')
#: Bisection steps of the recovery rate t (resolution 2^-12 of the demanded rate).
_RECOVERY_BISECTIONS = 12
#: Problems below which :func:`_qp` loops over qp2's scalar path.
_SCALAR_BATCH = 8
#: Feasibility tolerance of the exact solver (``qp2.solve_qp2``'s default).
_QP_TOL = 1e-9
#: Statuses by code (:attr:`SafetyResult.status`), and whether each is a fallback.
_STATUS = np.array(('skipped', 'solved', 'recovery', 'buffer', 'invalid_input_fallback',
                    'disabled'))
_FALLBACK = np.array((False, False, True, False, True, False))
_SOLVED, _RECOVERY, _BUFFER, _INVALID, _DISABLED = 1, 2, 3, 4, 5


@dataclass
class SafetyResult:
    """Outcome of one robot's safety-filter solve.

    Attributes
    ----------
    u : numpy.ndarray, shape (2,)
        Input to apply [m/s]; always finite.
    u_nom : numpy.ndarray, shape (2,)
        Nominal input that was filtered [m/s].
    status : str
        ``'skipped'`` (u_nom already satisfies every row: ``u`` is an exact
        copy), ``'solved'`` (the exact QP optimum), ``'recovery'`` (the QP
        was infeasible because a barrier is negative; ``u`` is the recovery
        of :mod:`wasser_agent.safety`, making every violated barrier increase
        at ``recovery_rate`` times its demanded rate), ``'buffer'`` (the same
        solution where only the buffer of eq. (B1) is eaten into: every
        unbuffered barrier still meets its CBF condition),
        ``'invalid_input_fallback'`` (non-finite input: ``u = 0``) or
        ``'disabled'`` (no filter: the nominal capped at ``v_max``).
    fallback : bool
        True for ``'recovery'`` and ``'invalid_input_fallback'``: the
        CBF condition of a barrier could not be met at this step.
    n_collision, n_connectivity, n_obstacle, n_boundary, n_speed : int
        Rows of each kind active (binding within ``feas_tol``) at ``u``.
    min_barrier : float
        Smallest barrier value ``h`` over all enabled barriers [m]
        (``inf`` if there is none).
    solve_time_us : float
        Wall time of the exact solve(s), recovery included [us]; 0 when skipped.
    n_dropped : int
        Neighbours ignored because more than ``max_neighbors`` were given.
    recovery_rate : float
        ``t`` in [0, 1] of a recovery step (1 otherwise).
    """

    u: np.ndarray
    u_nom: np.ndarray
    status: str
    fallback: bool
    n_collision: int = 0
    n_connectivity: int = 0
    n_obstacle: int = 0
    n_boundary: int = 0
    n_speed: int = 0
    min_barrier: float = math.inf
    solve_time_us: float = 0.0
    n_dropped: int = 0
    recovery_rate: float = 1.0

    @property
    def n_active(self) -> int:
        """Total number of active constraints."""
        return (self.n_collision + self.n_connectivity + self.n_obstacle
                + self.n_boundary + self.n_speed)


@dataclass
class TeamSafetyResult:
    """Outcome of one batched solve: :class:`SafetyResult`'s fields as arrays over robots.

    Attributes
    ----------
    u, u_nom : numpy.ndarray, shape (n, 2)
        Input to apply and the nominal that was filtered [m/s].
    status : numpy.ndarray of str, shape (n,)
        As :attr:`SafetyResult.status`.
    fallback : numpy.ndarray of bool, shape (n,)
    active : numpy.ndarray of int, shape (n, 5)
        Active rows of each kind, columns in :data:`ROW_KINDS` order.
    min_barrier : numpy.ndarray, shape (n,)
        Smallest barrier value [m] (``inf``: none; ``nan``: invalid input).
    solve_time_us : numpy.ndarray, shape (n,)
        The batch's wall time of the exact solves (recovery and the polygon
        clean-up included), shared equally among the robots that were solved
        [us]; 0 for the others.  With n = 1 it is that robot's own time.
    n_dropped : numpy.ndarray of int, shape (n,)
    recovery_rate : numpy.ndarray, shape (n,)
    """

    u: np.ndarray
    u_nom: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    active: np.ndarray
    min_barrier: np.ndarray
    solve_time_us: np.ndarray
    n_dropped: np.ndarray
    recovery_rate: np.ndarray

    @property
    def n_active(self) -> np.ndarray:
        """Total number of active constraints of each robot, shape (n,)."""
        return self.active.sum(axis=1)

    def robot(self, i: int) -> SafetyResult:
        """Robot ``i``'s (batch index) outcome as a :class:`SafetyResult`."""
        n_col, n_con, n_obs, n_bnd, n_spd = self.active[i].tolist()
        return SafetyResult(self.u[i].copy(), self.u_nom[i], str(self.status[i]),
                            bool(self.fallback[i]), n_col, n_con, n_obs, n_bnd, n_spd,
                            float(self.min_barrier[i]), float(self.solve_time_us[i]),
                            int(self.n_dropped[i]), float(self.recovery_rate[i]))


def _qp(A, b, u0):
    """Exact (QP2) of a batch: A (N, m, 2), b (N, m), u0 (N, 2) -> u (N, 2), feasible (N,).

    A few small problems take :mod:`wasser_agent.qp2`'s scalar path one by one,
    which is bit-identical to the batched one (and faster below
    ``_SCALAR_BATCH`` problems: the batched path costs a fixed ~60 numpy calls).
    """
    if A.shape[0] <= _SCALAR_BATCH and A.shape[1] <= qp2._SCALAR_MAX_ROWS:
        u = np.empty((A.shape[0], 2))
        feasible = np.empty(A.shape[0], bool)
        for k in range(A.shape[0]):
            sol = qp2._solve_one(A[k], b[k], u0[k], _QP_TOL)
            u[k], feasible[k] = sol.u, sol.feasible
        return u, feasible
    u, feasible, _, _ = qp2._solve_batch(A, b, u0, _QP_TOL)
    return u, feasible


def _qp_cost(n_problems: int) -> float:
    """Rough cost of :func:`_qp` [us] (~15 rows), to choose the recovery's halvings per solve."""
    if n_problems <= _SCALAR_BATCH:
        return 10.0 * n_problems
    return 100.0 + 3.0 * n_problems


def _bisect_each(A, b, violated, u0):
    """:func:`wasser_agent.qp2._bisect_one` with a full solve per step (any rows)."""
    best = qp2._solve_one(A, np.where(violated, 0.0, b), u0, _QP_TOL)
    if not best.feasible:
        return 0.0, None
    lo, hi = 0.0, 1.0
    for _ in range(_RECOVERY_BISECTIONS):
        mid = 0.5 * (lo + hi)
        sol = qp2._solve_one(A, np.where(violated, mid * b, b), u0, _QP_TOL)
        if sol.feasible:
            lo, best = mid, sol
        else:
            hi = mid
    return lo, best.u


def _starts(count):
    """Offsets (n + 1,) of consecutive segments of ``count`` items each."""
    start = np.zeros(len(count) + 1, np.intp)
    np.cumsum(count, out=start[1:])
    return start


def _dot(A, x):
    """Row products ``a_k^T x`` of padded rows A (N, m, 2) and x (N, 2), by components."""
    return A[..., 0] * x[:, 0, None] + A[..., 1] * x[:, 1, None]


class TeamSafetyFilter:
    """The decentralised CBF-QPs of a batch of robots, solved exactly and together.

    Every robot's problem, and its outcome, is that of
    :class:`wasser_agent.safety.LocalSafetyFilter` (see :mod:`wasser_agent.safety`):
    with more than ``max_neighbors`` neighbours the most critical ones are
    kept, ranked (stably) by their smallest barrier value (collision ``h_ij``
    or, if kept connected, connectivity ``h_c``).

    Parameters
    ----------
    max_neighbors : int
        Neighbour rows considered per robot (>= 0).
    n_obstacles : int
        Largest number of obstacles (>= 0); more at solve time raise ``ValueError``.
    params : SafetyParams, optional
        Filter parameters (shared by the batch).
    """

    def __init__(self, max_neighbors: int, n_obstacles: int = 0,
                 params: Optional[SafetyParams] = None):
        if max_neighbors < 0 or n_obstacles < 0:
            raise ValueError('max_neighbors and n_obstacles must be >= 0')
        self.params = p = params if params is not None else SafetyParams()
        self.max_neighbors = int(max_neighbors)
        self.n_obstacles = int(n_obstacles)
        self.kappa = kappa_eps(p.eps)
        normals, vbound = speed_polygon(p.v_max, p.n_speed_sides)
        self._normals = normals
        self._vbound = vbound
        self._spd_A = -normals
        self._spd_b = np.full(p.n_speed_sides, -vbound)
        self._bnd_A = np.array(((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)))
        xmin, xmax, ymin, ymax = p.bounds
        bm = p.boundary_margin
        self._bnd_lo = np.array((xmin + bm, -(xmax - bm), ymin + bm, -(ymax - bm)))
        self._bnd_sign = np.array((1.0, -1.0, 1.0, -1.0))
        self._bnd_idx = np.array((0, 0, 1, 1))
        # A unit row a^T u >= b with b <= -v_max holds on the whole speed disc.
        self._implied = -p.v_max * (1.0 + 1e-9)
        # Connectivity reach, buffered like the collision barrier: jitter at a binding
        # edge must not carry it past the reach, where the caller stops keeping it.
        self._reach = p.sensing_range - p.connectivity_margin - p.buffer
        self._buffer_b = 0.5 * p.gamma * p.buffer
        # Rows of the last solve, padded (A = 0, b = -inf, kind = -1): A u >= b with
        # b as applied (scaled on recovery).
        self._A = np.zeros((0, 0, 2))
        self._b = np.zeros((0, 0))
        self._kind = np.zeros((0, 0), np.intp)
        # Rate factor and kind of each slot of a block layout (w_col, w_con, n_obs, n_bnd).
        self._layout = {}

    # -- rows ------------------------------------------------------------------------

    def _rows(self, q_i, C_i, owner, q_j, C_j, keep, obstacles, valid):
        """Padded rows ``A u >= b`` of every valid robot, their kinds, smallest barrier, drops.

        Per robot, in order: collision (after the ``max_neighbors`` budget),
        connectivity, obstacle and boundary rows, without those that cannot
        bind in the speed disc, then the speed polygon.  Invalid robots get no
        row.  The rows are first laid out in fixed blocks (one slot per kept
        edge, obstacle and wall), then each robot's binding ones are packed in
        that order.  Returns A (n, W, 2), b (n, W), kind (n, W), min_barrier
        (n,), n_dropped (n,).
        """
        p = self.params
        n = q_i.shape[0]
        n_dropped = np.zeros(n, np.intp)
        if len(owner) and not valid.all():
            ev = valid[owner]
            owner, q_j, C_j = owner[ev], q_j[ev], C_j[ev]
            keep = None if keep is None else keep[ev]
        n_e = len(owner)
        conn = (n_e > 0 and p.enable_connectivity and keep is not None
                and bool(keep.any()))
        col = n_e > 0 and p.enable_collision
        width_e = 0
        if n_e:
            dist, a = _unit(q_i[owner] - q_j)
            h_col = h_con = None
            if col:
                lam = np.maximum(lambda_max_2x2(C_i[owner] + C_j), 0.0)
                h_col = dist - (p.d_th + self.kappa * np.sqrt(lam))   # eqs. (8)-(9)
            if conn:
                h_con = self._reach - dist
            count = np.bincount(owner, minlength=n)
            start = _starts(count)
            rank = np.arange(n_e) - start[owner]
            width_e = int(count.max())
            over = count > self.max_neighbors
            if over.any():
                # Keep each over-budget robot's most critical neighbours, in order of
                # the score (stable: ties in edge order; NaN, then the padding, last);
                # the other robots keep theirs in edge order.
                score = h_col if col else np.full(n_e, math.inf)
                if conn:
                    score = np.where(keep, np.minimum(score, h_con), score)
                ro = np.flatnonzero(over)
                e_over = over[owner]
                table = np.full((len(ro), width_e), math.nan)
                table[(np.cumsum(over) - 1)[owner[e_over]], rank[e_over]] = score[e_over]
                best = np.argsort(table, axis=1, kind='stable')[:, :self.max_neighbors]
                sel = np.concatenate((np.flatnonzero(~e_over), (start[ro, None] + best).ravel()))
                rank = np.concatenate((rank[~e_over],
                                       np.tile(np.arange(self.max_neighbors), len(ro))))
                n_dropped = np.maximum(count - self.max_neighbors, 0)
                width_e = self.max_neighbors
                owner, a = owner[sel], a[sel]
                h_col = h_col[sel] if col else None
                if conn:
                    keep, h_con = keep[sel], h_con[sel]
            if not len(owner):
                col = conn = False
        n_obs = obstacles.shape[0] if p.enable_obstacles else 0
        n_bnd = 4 if p.enable_boundary else 0
        # Block layout: [collision | connectivity | obstacles | walls], barrier values h
        # (inf in unused slots) and each block's rate factor (gamma / 2 shared pairs).
        w_col = width_e if col else 0
        w_con = width_e if conn else 0
        o_obs = w_col + w_con
        o_bnd = o_obs + n_obs
        width_u = o_bnd + n_bnd
        h = np.full((n, width_u), math.inf)
        ax_u = np.zeros((n, width_u))
        ay_u = np.zeros((n, width_u))
        if col:
            h[owner, rank] = h_col
            ax_u[owner, rank] = a[:, 0]
            ay_u[owner, rank] = a[:, 1]
        if conn:
            o, r_k, a_k = owner[keep], rank[keep] + w_col, a[keep]
            h[o, r_k] = h_con[keep]
            ax_u[o, r_k] = -a_k[:, 0]
            ay_u[o, r_k] = -a_k[:, 1]
        if n_obs:
            dist_o, a_o = _unit(q_i[:, None, :] - obstacles[None, :, :2])
            sig = np.sqrt(np.maximum(lambda_max_2x2(C_i), 0.0))
            h[:, o_obs:o_bnd] = dist_o - ((obstacles[:, 2] + p.obstacle_d_th)[None, :]
                                          + (self.kappa * sig)[:, None])
            ax_u[:, o_obs:o_bnd] = a_o[..., 0]
            ay_u[:, o_obs:o_bnd] = a_o[..., 1]
        if n_bnd:
            h[:, o_bnd:] = self._bnd_sign * q_i[:, self._bnd_idx] - self._bnd_lo
            ax_u[:, o_bnd:] = self._bnd_A[:, 0]
            ay_u[:, o_bnd:] = self._bnd_A[:, 1]
        min_barrier = h.min(axis=1, initial=math.inf)
        layout = (w_col, w_con, n_obs, n_bnd)
        rate, kind_u = self._layout.get(layout, (None, None))
        if rate is None:
            kind_u = np.repeat(np.arange(4), layout)
            rate = np.array((-0.5 * p.gamma, -0.5 * p.gamma, -p.gamma, -p.gamma))[kind_u]
            self._layout[layout] = rate, kind_u
        b_u = h * rate     # -gamma h / 2 (pairs) or -gamma h; unused slots -inf
        # Pack each valid robot's binding rows, in block order, then the speed polygon.
        binding = (b_u > self._implied) & valid[:, None]
        r, c = np.nonzero(binding)
        count = np.bincount(r, minlength=n)
        width = int(count.max()) if n else 0
        pos = np.arange(len(r)) - _starts(count)[r]
        n_spd = len(self._spd_b) if p.enable_speed else 0
        A = np.zeros((n, width + n_spd, 2))
        b = np.full((n, width + n_spd), -math.inf)
        kind = np.full((n, width + n_spd), -1, np.intp)
        A[r, pos, 0] = ax_u[r, c]
        A[r, pos, 1] = ay_u[r, c]
        b[r, pos] = b_u[r, c]
        kind[r, pos] = kind_u[c]
        if n_spd:
            # The speed polygon closes every valid robot's rows (after its padding:
            # the solver's tie-breaks only depend on the order of the real rows).
            A[valid, width:] = self._spd_A
            b[valid, width:] = self._spd_b
            kind[valid, width:] = 4
        return A, b, kind, min_barrier, n_dropped

    # -- solve -----------------------------------------------------------------------

    def solve(self, q_i, C_i, u_nom, owner=None, q_j=None, C_j=None, keep=None,
              obstacles=None) -> TeamSafetyResult:
        """Filter the nominal inputs of the batch.

        Parameters
        ----------
        q_i : array_like, shape (n, 2)
            Mean positions of the robots [m].
        C_i : array_like, shape (n, 2, 2)
            Their position covariances [m^2].
        u_nom : array_like, shape (n, 2)
            Nominal velocities [m/s].
        owner : array_like of int, shape (E,), optional
            Robot (batch index) of each edge, ascending (default: no edges).
        q_j : array_like, shape (E, 2), optional
            The neighbours' mean positions [m].
        C_j : array_like, shape (E, 2, 2), optional
            The neighbours' covariances [m^2].
        keep : array_like of bool, shape (E,), optional
            Edges whose link must be preserved (default: none).
        obstacles : array_like, shape (K, 3), optional
            Static circles ``(x, y, radius)`` [m] of every robot, ``K <= n_obstacles``.

        Returns
        -------
        TeamSafetyResult
            Filtered inputs and diagnostics; the rows as applied are kept for
            :meth:`speed_interval`.
        """
        p = self.params
        q_i = np.asarray(q_i, dtype=float).reshape(-1, 2)
        n = q_i.shape[0]
        C_i = np.asarray(C_i, dtype=float).reshape(n, 2, 2)
        u_nom = np.asarray(u_nom, dtype=float).reshape(n, 2)
        if owner is None:
            owner, q_j, C_j = np.zeros(0, np.intp), np.zeros((0, 2)), np.zeros((0, 2, 2))
        owner = np.asarray(owner, dtype=np.intp).reshape(-1)
        n_e = owner.shape[0]
        q_j = np.asarray(q_j, dtype=float).reshape(n_e, 2)
        C_j = np.asarray(C_j, dtype=float).reshape(n_e, 2, 2)
        if keep is not None:
            keep = np.asarray(keep, dtype=bool).reshape(n_e)
        if n_e and (owner[1:] < owner[:-1]).any():
            raise ValueError('owner must be ascending (edges sorted by robot)')
        obstacles = _obstacle_rows(obstacles, self.n_obstacles)

        # Non-finite input of a robot (its own, its edges' or the obstacles'): u = 0.
        valid = np.isfinite(np.concatenate((q_i, C_i.reshape(n, 4), u_nom), axis=1)).all(1)
        if n_e:
            bad_e = ~np.isfinite(np.concatenate((q_j, C_j.reshape(n_e, 4)), axis=1)).all(1)
            if bad_e.any():
                valid &= np.bincount(owner[bad_e], minlength=n) == 0
        if not np.isfinite(obstacles).all():
            valid[:] = False

        with np.errstate(invalid='ignore', divide='ignore', over='ignore'):
            # (an invalid robot's obstacle and boundary rows are computed, then dropped)
            A, b, kind, min_barrier, n_dropped = self._rows(q_i, C_i, owner, q_j, C_j, keep,
                                                            obstacles, valid)
        code = np.zeros(n, np.intp)            # index into _STATUS: 'skipped'
        rate = np.ones(n)
        solve_time = np.zeros(n)
        u = u_nom.copy()
        with np.errstate(invalid='ignore'):
            ok = (_dot(A, u_nom) >= b).all(axis=1)
        todo = np.flatnonzero(valid & ~ok)
        if todo.size:
            t0 = time.perf_counter()
            A_t, b_t, u0 = A[todo], b[todo], u_nom[todo]
            u_t, feasible = _qp(A_t, b_t, u0)
            c_t = np.where(feasible, _SOLVED, _RECOVERY)
            inf = np.flatnonzero(~feasible)
            if inf.size:
                # Infeasible: a row demands a positive rate.  Only where a barrier is
                # negative by more than the buffer is the unbuffered barrier violated.
                b_i = b_t[inf]
                raw = b_i - np.where(kind[todo[inf]] <= 1, self._buffer_b, 0.0)
                c_t[inf] = np.where((raw > p.feas_tol).any(axis=1), _RECOVERY, _BUFFER)
                with np.errstate(invalid='ignore'):   # t * b of padding rows, unused
                    u_t[inf], rate[todo[inf]], b[todo[inf]] = self._recover(A_t[inf], b_i,
                                                                            u0[inf])
            u[todo] = self._into_polygon(u_t)
            code[todo] = c_t
            solve_time[todo] = (time.perf_counter() - t0) * 1e6 / todo.size
        if not valid.all():
            u[~valid] = 0.0
            code[~valid] = _INVALID
            min_barrier[~valid] = math.nan
            n_dropped[~valid] = 0
        self._A, self._b, self._kind = A, b, kind
        return TeamSafetyResult(u, u_nom, _STATUS[code], _FALLBACK[code], self._count_active(u),
                                min_barrier, solve_time, n_dropped, rate)

    def disabled(self, u, u_nom) -> TeamSafetyResult:
        """The result of a step without the filter: ``u`` applied as is, status ``'disabled'``."""
        u = np.asarray(u, dtype=float).reshape(-1, 2)
        n = u.shape[0]
        self._A, self._b = np.zeros((n, 0, 2)), np.zeros((n, 0))
        self._kind = np.zeros((n, 0), np.intp)
        return TeamSafetyResult(u.copy(), np.asarray(u_nom, dtype=float).reshape(n, 2),
                                _STATUS[np.full(n, _DISABLED)], np.zeros(n, bool),
                                np.zeros((n, len(ROW_KINDS)), np.intp), np.full(n, math.inf),
                                np.zeros(n), np.zeros(n, np.intp), np.ones(n))

    def _recover(self, A, b, u_nom):
        """Largest feasible fraction ``t`` of the violated rows' demanded rates, and its optimum.

        The bisection of :mod:`wasser_agent.safety`: t = 0 first (infeasible
        there cannot happen in exact arithmetic, as u = 0 is admissible: the
        robot then applies u = 0 with the rows at t = 0), then
        ``_RECOVERY_BISECTIONS`` halvings of [0, 1] on the exact feasibility
        test.  A few robots are bisected one by one on qp2's scalar path; more
        together, where each round solves, as one batch, the rates of the next
        ``L`` halvings of every robot's interval (``2^L - 1`` dyadic rates,
        exact in floating point; the first round adds t = 0), then walks them:
        the same tests as one halving per solve, hence the same result.

        Returns ``u`` (N, 2), ``t`` (N,) and the applied rows' ``b`` (N, m):
        violated rows scaled by ``t``.
        """
        violated = b > 0.0
        if len(b) <= _SCALAR_BATCH:
            return self._recover_each(A, b, u_nom, violated)
        # Halvings per solve: fewer solves of more rates pay while the batch is small.
        levels = min((d for d in (1, 2, 3, 4, 6) if _RECOVERY_BISECTIONS % d == 0),
                     key=lambda d: _RECOVERY_BISECTIONS // d * _qp_cost(len(b) * (2 ** d - 1)))
        half = 1 << (levels - 1)
        nodes = np.arange(1, 2 * half) / (2 * half)   # in-order tree of rates on [0, 1]
        lo, hi = np.zeros(len(b)), np.ones(len(b))
        u = np.zeros((len(b), 2))
        live = np.arange(len(b))                       # robots feasible at t = 0
        for rnd in range(_RECOVERY_BISECTIONS // levels):
            rates = lo[live, None] + (hi - lo)[live, None] * nodes
            if rnd == 0:
                rates = np.concatenate((np.zeros((len(live), 1)), rates), axis=1)
            n_pts = rates.shape[1]
            b_r = np.where(violated[live, None], rates[:, :, None] * b[live, None, :],
                           b[live, None, :])
            u_r, f_r = _qp(np.repeat(A[live], n_pts, axis=0), b_r.reshape(-1, b.shape[1]),
                           np.repeat(u_nom[live], n_pts, axis=0))
            u_r, f_r = u_r.reshape(len(live), n_pts, 2), f_r.reshape(len(live), n_pts)
            if rnd == 0:
                u[live] = np.where(f_r[:, :1], u_r[:, 0], 0.0)
                ok = f_r[:, 0]
                live, rates, u_r, f_r = live[ok], rates[ok, 1:], u_r[ok, 1:], f_r[ok, 1:]
                if not live.size:
                    break
            # Walk the tree: each halving keeps the upper half where its rate is feasible.
            k = np.arange(len(live))
            pos = np.full(len(live), half - 1)
            t_lo, t_hi, best = lo[live], hi[live], u[live]
            for level in range(levels):
                f, mid = f_r[k, pos], rates[k, pos]
                t_lo, t_hi = np.where(f, mid, t_lo), np.where(f, t_hi, mid)
                best = np.where(f[:, None], u_r[k, pos], best)
                step = half >> (level + 1)
                pos = pos + np.where(f, step, -step)
            lo[live], hi[live], u[live] = t_lo, t_hi, best
        return u, lo, np.where(violated, lo[:, None] * b, b)

    @staticmethod
    def _recover_each(A, b, u_nom, violated):
        """:meth:`_recover` of a few robots, one by one on qp2's scalar path."""
        u = np.zeros((len(b), 2))
        t = np.zeros(len(b))
        for k in range(len(b)):
            out = qp2._bisect_one(A[k], b[k], violated[k], u_nom[k], _QP_TOL,
                                  _RECOVERY_BISECTIONS)
            if out is None:     # a row the fast test does not take: solve each step
                out = _bisect_each(A[k], b[k], violated[k], u_nom[k])
            if out[1] is not None:
                t[k], u[k] = out
        return u, t, np.where(violated, t[:, None] * b, b)

    def _into_polygon(self, u):
        """Remove the solver's ~1e-12 overshoot of the speed polygon (|u| <= v_max exactly)."""
        if not self.params.enable_speed:
            return u
        s = _dot(np.broadcast_to(self._normals, (len(u),) + self._normals.shape),
                 u).max(axis=1) / self._vbound
        out = u.copy()
        over = s > 1.0
        out[over] = u[over] / s[over, None]
        return out

    def _count_active(self, u) -> np.ndarray:
        """Active rows of each kind at ``u`` (n, 5) under the applied rows."""
        act = np.abs(_dot(self._A, u) - self._b) <= self.params.feas_tol
        return (act[:, :, None] & (self._kind[:, :, None] == np.arange(len(ROW_KINDS)))).sum(1)

    def rows(self, i: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Robot ``i``'s rows of the last solve, as applied: A (m, 2), b (m,), kinds (m,)."""
        real = self._kind[i] >= 0
        return self._A[i][real], self._b[i][real], self._kind[i][real]

    # -- unicycle --------------------------------------------------------------------

    def speed_interval(self, direction, offset=None, rows=None):
        """Admissible speeds ``v`` of the velocities ``v d + w`` under the last solve's rows.

        A unicycle cannot realize every planar velocity: its centre moves along
        its heading ``d`` only (``w = 0``), and a look-ahead point whose turn
        rate is clipped moves at ``v d + w`` with ``w = l omega e_perp`` fixed.
        Every row ``a^T u >= b`` of the last :meth:`solve` (as applied, i.e.
        scaled on a recovery step) bounds ``v``; clipping ``v`` into the
        returned interval makes what the robot actually does satisfy the rows.

        Parameters
        ----------
        direction : array_like, shape (m, 2)
            Unit headings ``d`` of the robots ``rows``.
        offset : array_like, shape (m, 2), optional
            Fixed parts ``w`` of their velocities [m/s] (default 0).
        rows : array_like of int, shape (m,), optional
            Batch indices of the robots (default: every robot of the last solve).

        Returns
        -------
        lo, hi : numpy.ndarray, shape (m,)
            The interval [m/s]; ``lo > hi`` (``inf, -inf``) where no ``v``
            satisfies every row.
        """
        A, b = (self._A, self._b) if rows is None else (self._A[rows], self._b[rows])
        d = np.asarray(direction, dtype=float).reshape(-1, 2)
        c = _dot(A, d)
        if offset is not None:
            b = b - _dot(A, np.asarray(offset, dtype=float).reshape(-1, 2))
        pos, neg = c > 1e-12, c < -1e-12
        with np.errstate(divide='ignore', invalid='ignore'):
            ratio = b / c
        lo = np.where(pos, ratio, -math.inf).max(axis=1, initial=-math.inf)
        hi = np.where(neg, ratio, math.inf).min(axis=1, initial=math.inf)
        # A row along which v does not move must already hold (padding: b = -inf).
        blocked = (np.where(pos | neg, -math.inf, b) > self.params.feas_tol).any(axis=1)
        lo[blocked], hi[blocked] = math.inf, -math.inf
        return lo, hi


def team_to_unicycle(mapping: str, u, heading, *, lookahead: float, k_omega: float,
                     v_max: float, omega_max: float, clip: bool,
                     filt: Optional[TeamSafetyFilter] = None):
    """Wheel commands of a batch whose realized motion satisfies the filter's rows.

    Look-ahead: the point moves at ``u`` exactly unless the turn rate clips;
    then the robot keeps turning at the limit and its forward speed is clipped
    into the rows' interval (0 where none is admissible: the point then only
    moves by ``l omega dt`` per step while the robot lines up).  Remark 2: the
    centre moves along the heading only, so ``v`` is clipped into the rows'
    interval along the heading, and set to 0 (turning toward ``u``) where no
    speed along it is admissible (docs/safety.md).

    Parameters
    ----------
    mapping : str
        ``'lookahead'`` or ``'remark2'`` (:data:`wasser_agent.unicycle.MAPPINGS`).
    u : array_like, shape (n, 2)
        Filtered planar velocities [m/s].
    heading : array_like, shape (n,)
        Headings [rad].
    lookahead : float
        Look-ahead distance ``l`` [m].
    k_omega : float
        Remark 2 heading gain [rad/m].
    v_max, omega_max : float
        Limits [m/s, rad/s].
    clip : bool
        Clip ``v`` into :meth:`TeamSafetyFilter.speed_interval` (the filter's
        last solve must be of this batch).
    filt : TeamSafetyFilter, optional
        The filter; no clipping without one.

    Returns
    -------
    v, omega : numpy.ndarray, shape (n,)
        Linear [m/s] and angular [rad/s] velocities.
    """
    u = np.asarray(u, dtype=float).reshape(-1, 2)
    heading = np.asarray(heading, dtype=float).reshape(-1)
    clip = clip and filt is not None
    c, s = np.cos(heading), np.sin(heading)
    if mapping == 'lookahead':
        v, omega, realized = lookahead_to_unicycle_array(u, heading, lookahead, v_max,
                                                         omega_max)
        if clip:
            turned = ~np.isclose(realized, u, rtol=0, atol=1e-12).all(axis=1)
            if turned.any():
                # The turn rate clipped: keep turning, and pick the forward speed
                # that keeps the point's velocity v e + l omega e_perp within the rows.
                idx = np.flatnonzero(turned)
                lw = lookahead * omega[idx]
                e = np.stack((c[idx], s[idx]), axis=1)
                turn = np.stack((lw * -s[idx], lw * c[idx]), axis=1)
                lo, hi = filt.speed_interval(e, turn, rows=idx)
                v[idx] = np.where(lo <= hi, np.minimum(np.maximum(v[idx], lo), hi), 0.0)
        return v, omega
    if mapping != 'remark2':
        raise ValueError(f"mapping must be 'lookahead' or 'remark2', not {mapping!r}")
    v, omega = to_unicycle(u, heading, k_omega, v_max, omega_max)
    v, omega = np.array(v, float).reshape(-1), np.array(omega, float).reshape(-1)
    if clip:
        lo, hi = filt.speed_interval(np.stack((c, s), axis=1))
        v = np.where(lo <= hi, np.minimum(np.maximum(v, lo), hi), 0.0)
    return v, omega
