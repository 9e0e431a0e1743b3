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
whatever the padding width ``W``.  Where work is skipped (edges that cannot
matter, the speed polygon inside its inner disc, recovery tests decided by a
warm candidate or an infeasibility certificate), the bounds hold for the
computed values, so the skipped work could not have changed a result; bounds
taken over the batch (its largest covariance) change only how much is skipped.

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
from wasser_agent.unicycle import (lookahead_to_unicycle, lookahead_to_unicycle_array,
                                   to_unicycle)

__all__ = ['ROW_KINDS', 'SafetyResult', 'TeamSafetyResult', 'TeamSafetyFilter',
           'relative_neighborhood_edges', 'team_to_unicycle']

#: Row kinds, in the order of :class:`SafetyResult`'s active counts.
ROW_KINDS = ('collision', 'connectivity', 'obstacle', 'boundary', 'speed')
#: Bisection steps of the recovery rate t (resolution 2^-12 of the demanded rate).
_RECOVERY_BISECTIONS = 12
#: Problems below which :func:`_qp` loops over qp2's scalar path.
_SCALAR_BATCH = 8
#: Robots up to which :meth:`TeamSafetyFilter._filter` solves each robot on qp2's
#: scalar search (from the rows it scaled once; the batched path costs a fixed ~140 us).
_SCALAR_ROBOTS = 24
#: Robots up to which the recovery bisects each robot on qp2's scalar search (the
#: batched bisection, which solves the QP at every rate, costs more per robot).
_SCALAR_RECOVERY = 256
#: Edges above which :meth:`TeamSafetyFilter._rows` first bounds which can matter.
_PRUNE_EDGES = 256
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
    count.cumsum(out=start[1:])
    return start


#: ndarray.all / any without their Python-level wrappers (~0.3 us a call).
_all, _any = np.logical_and.reduce, np.logical_or.reduce


def _full(shape, value, dtype=float):
    """np.full without its Python-level overhead."""
    out = np.empty(shape, dtype)
    out.fill(value)
    return out


def _finite(x):
    """Whether every entry of ``x`` is finite, by one sum.

    The sum is finite only if every entry is; a false alarm (on overflow) only
    costs the caller the entry-wise test.
    """
    return math.isfinite(np.add.reduce(x, None))


def _take(x, idx):
    """``x[idx]`` along the first axis (``take``: much faster than fancy indexing on rows)."""
    return x.take(idx, axis=0)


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
        self._nx, self._ny = normals[:, 0].copy(), normals[:, 1].copy()
        self._vbound = vbound
        self._spd_A = -normals
        self._spd_b = np.full(p.n_speed_sides, -vbound)
        # The speed rows as the solver sees them (qp2.unit_rows), the same for every
        # robot: scaled once, and the disc inside which qp2's search may skip them.
        self._sa0, self._sa1, self._sc, self._sslack, spd_norm = qp2.unit_rows(
            self._spd_A[:, 0], self._spd_A[:, 1], self._spd_b, _QP_TOL)
        self._spd_rows = list(zip(range(-1, -p.n_speed_sides - 1, -1), self._sa0.tolist(),
                                  self._sa1.tolist(), self._sc.tolist(),
                                  self._sslack.tolist(), spd_norm.tolist()))
        self._inner2 = qp2.inner_radius2(self._spd_rows)
        # The speed polygon's rows as given and its normals, as Python floats, for
        # _solve_one (the rows as the solver scales them are _spd_rows).
        self._spd_one = list(zip(self._spd_A[:, 0].tolist(), self._spd_A[:, 1].tolist(),
                                 self._spd_b.tolist()))
        self._normals_one = list(zip(self._nx.tolist(), self._ny.tolist()))
        # Every u with |u| > _radius fails a speed row by far more than the solver's
        # tolerance (by cos(pi / n) (|u| - v_max) >= 4e-6 v_max): the recovery's
        # proofs of infeasibility need only look inside this disc (qp2._bisect_rows).
        self._radius = p.v_max * (1.0 + 1e-5)
        if not (math.cos(math.pi / p.n_speed_sides) * 1e-5 * p.v_max
                > 100.0 * _QP_TOL * (1.0 + 2.0 * self._radius)):
            self._radius = None
        if not p.enable_speed:
            self._spd_rows, self._inner2, self._radius = [], -1.0, None
        self._bnd_A = np.array(((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)))
        xmin, xmax, ymin, ymax = p.bounds
        bm = p.boundary_margin
        self._bnd_lo = np.array((xmin + bm, -(xmax - bm), ymin + bm, -(ymax - bm)))
        self._bnd_sign = np.array((1.0, -1.0, 1.0, -1.0))
        self._bnd_idx = np.array((0, 0, 1, 1))
        # A unit row a^T u >= b with b <= -v_max holds on the whole speed disc.
        self._implied = -p.v_max * (1.0 + 1e-9)
        # A pair row's b = -gamma h / 2 is above _implied only if h is below this.
        self._binding_h = -self._implied / (0.5 * p.gamma) * (1.0 + 1e-12)
        # Connectivity reach, buffered like the collision barrier: jitter at a binding
        # edge must not carry it past the reach, where the caller stops keeping it.
        self._reach = p.sensing_range - p.connectivity_margin - p.buffer
        self._buffer_b = 0.5 * p.gamma * p.buffer
        # Rows of the last solve, padded (A = 0, b = -inf, kind = -1): A u >= b with
        # b as applied (scaled on recovery).
        self._A = np.zeros((0, 0, 2))
        self._b = np.zeros((0, 0))
        self._kind = np.zeros((0, 0), np.intp)
        # Robot of each obstacle and wall row, by batch size (_per_robot).
        self._robot_rows = {}

    # -- rows ------------------------------------------------------------------------

    def _rows(self, q_i, C_i, owner, q_j, C_j, keep, obstacles, valid):
        """Rows ``A u >= b`` of every valid robot, their kinds, smallest barrier, drops.

        Per robot, in order: collision (after the ``max_neighbors`` budget),
        connectivity, obstacle and boundary rows, without those that cannot
        bind in the speed disc, then the speed polygon.  Invalid robots get no
        row.  Each kind's candidate rows (robot ascending) go into one flat
        list; a stable sort by robot of the binding ones gives each robot's
        rows in block order (collision, connectivity, obstacles, walls), which
        are then padded per robot.  Above ``_PRUNE_EDGES`` edges (and no robot
        over its budget), the edges that provably can neither bind nor give a
        robot's smallest barrier are dropped first (:meth:`_edges_that_matter`).

        Returns A (n, W, 2), b (n, W), kind (n, W), min_barrier (n,), n_dropped
        (n,) and the flat rows ``(robot, start, pos, ax, ay, b)``: robot
        ascending, ``start`` (n + 1,) each robot's first row, ``pos`` each row's
        slot in its robot's padded rows; the speed polygon is not among them.
        """
        p = self.params
        n = q_i.shape[0]
        if n == 1 and len(owner) <= min(self.max_neighbors, _PRUNE_EDGES) and valid[0]:
            return self._rows_one(q_i, C_i, owner, q_j, C_j, keep, obstacles)
        n_dropped = np.zeros(n, np.intp)
        all_valid = bool(_all(valid, None))
        if len(owner) and not all_valid:
            ev = valid[owner].nonzero()[0]
            owner, q_j, C_j = owner[ev], _take(q_j, ev), _take(C_j, ev)
            keep = None if keep is None else keep[ev]
        n_e = len(owner)
        conn, col = self._edge_kinds(n_e, keep)
        # The robots' own rows first (their barriers bound what an edge can change).
        min_barrier, n_obs, a_o, h_o, h_w = self._own_rows(q_i, C_i, obstacles)
        # Candidate rows of each kind, robot ascending: (robot, ax, ay, b, kind).
        blocks = []
        if n_e:
            count = np.bincount(owner, minlength=n)
            over = count > self.max_neighbors
            if n_e > _PRUNE_EDGES and not over.any():
                e = self._edges_that_matter(q_i, C_i, owner, q_j, C_j, keep if conn else None,
                                            col, count, min_barrier)
                owner, q_j, C_j = owner[e], _take(q_j, e), _take(C_j, e)
                keep = None if keep is None else keep[e]
                count = np.bincount(owner, minlength=n)
            dist, a = _unit(_take(q_i, owner) - q_j)
            h_col = h_con = None
            if col:
                lam = np.maximum(lambda_max_2x2(_take(C_i, owner) + C_j), 0.0)
                h_col = dist - (p.d_th + self.kappa * np.sqrt(lam))   # eqs. (8)-(9)
            if conn:
                h_con = self._reach - dist
            if over.any():
                # Keep each over-budget robot's most critical neighbours, in order of
                # the score (stable: ties in edge order; NaN, then the padding, last);
                # the other robots keep theirs in edge order.
                start = _starts(count)
                rank = np.arange(n_e) - start[owner]
                score = h_col if col else np.full(n_e, math.inf)
                if conn:
                    score = np.where(keep, np.minimum(score, h_con), score)
                ro = np.flatnonzero(over)
                e_over = over[owner]
                table = np.full((len(ro), int(count.max())), math.nan)
                table[(np.cumsum(over) - 1)[owner[e_over]], rank[e_over]] = score[e_over]
                best = np.argsort(table, axis=1, kind='stable')[:, :self.max_neighbors]
                sel = np.concatenate((np.flatnonzero(~e_over),
                                      (start[ro, None] + best).ravel()))
                # Robot by robot again, each robot's kept edges in their new order.
                sel = sel[np.argsort(owner[sel], kind='stable')]
                n_dropped = np.maximum(count - self.max_neighbors, 0)
                owner, a = owner[sel], _take(a, sel)
                h_col = h_col[sel] if col else None
                if conn:
                    keep, h_con = keep[sel], h_con[sel]
                count = np.minimum(count, self.max_neighbors)
            if len(owner) and (col or conn):
                h_e = h_col if col else _full(len(owner), math.inf)
                if col:
                    # -gamma h / 2: shared pairs
                    blocks.append((owner, a[:, 0], a[:, 1], h_col * (-0.5 * p.gamma), 0))
                if conn:
                    h_e = np.where(keep, np.minimum(h_e, h_con), h_e)
                    out = -a                # connectivity rows point the other way
                    blocks.append((owner, out[:, 0], out[:, 1],
                                   np.where(keep, h_con * (-0.5 * p.gamma), -math.inf), 1))
                np.minimum.at(min_barrier, owner, h_e)
        per_robot = self._per_robot(n, n_obs)
        if n_obs:
            blocks.append((per_robot[0], a_o[..., 0].ravel(), a_o[..., 1].ravel(),
                           (h_o * -p.gamma).ravel(), 2))
        if p.enable_boundary:
            blocks.append(per_robot[1:] + ((h_w * -p.gamma).ravel(), 3))
        # Each kind's candidate rows, robot ascending, in one list; the binding ones,
        # merged robot by robot (stable: each robot's rows in block order).
        if len(blocks) == 1:
            robot_c, ax_c, ay_c, b_c, kind_k = blocks[0]
            kind_c = _full(len(b_c), kind_k, np.intp)
        elif blocks:
            robots, axs, ays, bs, kinds = zip(*blocks)
            robot_c, ax_c, ay_c, b_c = (np.concatenate(robots), np.concatenate(axs),
                                        np.concatenate(ays), np.concatenate(bs))
            kind_c = np.repeat(np.array(kinds, np.intp), [len(x) for x in bs])
        else:
            robot_c = kind_c = np.zeros(0, np.intp)
            ax_c = ay_c = b_c = np.zeros(0)
        binding = b_c > self._implied
        if not all_valid:
            binding &= valid[robot_c]
        idx = binding.nonzero()[0]
        if len(blocks) > 1:
            idx = idx[robot_c[idx].argsort(kind='stable')]
        robot, ax, ay, bf, kf = (x[idx] for x in (robot_c, ax_c, ay_c, b_c, kind_c))
        count = np.bincount(robot, minlength=n)
        start = _starts(count)
        width = int(np.maximum.reduce(count)) if n else 0
        pos = np.arange(len(robot)) - start[robot]
        n_spd = len(self._spd_b) if p.enable_speed else 0
        A = np.zeros((n, width + n_spd, 2))
        b = _full((n, width + n_spd), -math.inf)
        kind = _full((n, width + n_spd), -1, np.intp)
        A[robot, pos, 0] = ax
        A[robot, pos, 1] = ay
        b[robot, pos] = bf
        kind[robot, pos] = kf
        if n_spd:
            # The speed polygon closes every valid robot's rows (after its padding:
            # the solver's tie-breaks only depend on the order of the real rows).
            rows = slice(None) if all_valid else valid
            A[rows, width:] = self._spd_A
            b[rows, width:] = self._spd_b
            kind[rows, width:] = 4
        return A, b, kind, min_barrier, n_dropped, (robot, start, pos, ax, ay, bf)

    def _edge_kinds(self, n_e, keep):
        """(connectivity rows?, collision rows?) of ``n_e`` edges, ``keep`` those kept."""
        p = self.params
        conn = n_e > 0 and p.enable_connectivity and keep is not None and bool(keep.any())
        return conn, n_e > 0 and p.enable_collision

    def _own_rows(self, q_i, C_i, obstacles):
        """Each robot's obstacle and wall barriers: ``(min_barrier (n,), n_obs, a_o, h_o,
        h_w)``, the smallest of them, the obstacles' unit normals and barriers (n, K)
        and the walls' barriers (n, 4) (None where those rows are off)."""
        p = self.params
        min_barrier = _full(q_i.shape[0], math.inf)
        n_obs = obstacles.shape[0] if p.enable_obstacles else 0
        a_o = h_o = h_w = None
        if n_obs:
            dist_o, a_o = _unit(q_i[:, None, :] - obstacles[None, :, :2])
            sig = np.sqrt(np.maximum(lambda_max_2x2(C_i), 0.0))
            h_o = dist_o - ((obstacles[:, 2] + p.obstacle_d_th)[None, :]
                            + (self.kappa * sig)[:, None])
            min_barrier = np.minimum(min_barrier, h_o.min(axis=1))
        if p.enable_boundary:
            h_w = self._bnd_sign * q_i.take(self._bnd_idx, axis=1) - self._bnd_lo
            min_barrier = np.minimum(min_barrier, h_w.min(axis=1))
        return min_barrier, n_obs, a_o, h_o, h_w

    def _rows_one(self, q_i, C_i, owner, q_j, C_j, keep, obstacles):
        """:meth:`_rows` of a batch of one valid robot within its neighbour budget.

        The same values by the same operations (elementwise, and minima: exact), without
        what a batch needs: its rows are already in block order, and its padded
        rows are the binding ones themselves, then the speed polygon.
        """
        p = self.params
        n_e = len(owner)
        conn, col = self._edge_kinds(n_e, keep)
        # The robot's own rows first (their barriers, then the edges', into the minimum).
        min_barrier, n_obs, a_o, h_o, h_w = self._own_rows(q_i, C_i, obstacles)
        # Candidate rows of each kind, in block order: (ax, ay, b, kind).
        blocks = []
        if n_e and (col or conn):
            dist, a = _unit(q_i[0] - q_j)
            h_e = None
            if col:
                lam = np.maximum(lambda_max_2x2(C_i[0] + C_j), 0.0)
                h_col = dist - (p.d_th + self.kappa * np.sqrt(lam))   # eqs. (8)-(9)
                blocks.append((a[:, 0], a[:, 1], h_col * (-0.5 * p.gamma), 0))
                h_e = h_col
            if conn:
                h_con = self._reach - dist
                h_e = _full(n_e, math.inf) if h_e is None else h_e
                h_e = np.where(keep, np.minimum(h_e, h_con), h_e)
                out = -a                # connectivity rows point the other way
                blocks.append((out[:, 0], out[:, 1],
                               np.where(keep, h_con * (-0.5 * p.gamma), -math.inf), 1))
            np.minimum.at(min_barrier, owner, h_e)
        if n_obs:
            blocks.append((a_o[..., 0].ravel(), a_o[..., 1].ravel(), (h_o * -p.gamma).ravel(),
                           2))
        if p.enable_boundary:
            blocks.append((self._bnd_A[:, 0], self._bnd_A[:, 1], (h_w * -p.gamma).ravel(), 3))
        if len(blocks) == 1:
            ax_c, ay_c, b_c, kind_k = blocks[0]
            kind_c = _full(len(b_c), kind_k, np.intp)
        elif blocks:
            axs, ays, bs, kinds = zip(*blocks)
            ax_c, ay_c, b_c = np.concatenate(axs), np.concatenate(ays), np.concatenate(bs)
            kind_c = np.repeat(np.array(kinds, np.intp), [len(x) for x in bs])
        else:
            ax_c = ay_c = b_c = np.zeros(0)
            kind_c = np.zeros(0, np.intp)
        idx = (b_c > self._implied).nonzero()[0]
        ax, ay, bf, kf = ax_c[idx], ay_c[idx], b_c[idx], kind_c[idx]
        width = len(idx)
        n_spd = len(self._spd_b) if p.enable_speed else 0
        A = np.empty((1, width + n_spd, 2))
        b = np.empty((1, width + n_spd))
        kind = np.empty((1, width + n_spd), np.intp)
        A[0, :width, 0] = ax
        A[0, :width, 1] = ay
        b[0, :width] = bf
        kind[0, :width] = kf
        if n_spd:
            A[0, width:] = self._spd_A
            b[0, width:] = self._spd_b
            kind[0, width:] = 4
        robot = np.zeros(width, np.intp)
        start = np.array((0, width), np.intp)
        pos = np.arange(width)
        return A, b, kind, min_barrier, np.zeros(1, np.intp), (robot, start, pos, ax, ay, bf)

    def _per_robot(self, n, n_obs):
        """Robot of each obstacle row (n * n_obs,), and robot, ax, ay of each wall row (4 n,)."""
        key = (n, n_obs)
        if key not in self._robot_rows:
            if len(self._robot_rows) > 64:
                self._robot_rows.clear()
            self._robot_rows[key] = (np.repeat(np.arange(n), n_obs), np.repeat(np.arange(n), 4),
                                     np.tile(self._bnd_A[:, 0], n), np.tile(self._bnd_A[:, 1], n))
        return self._robot_rows[key]

    def _edges_that_matter(self, q_i, C_i, owner, q_j, C_j, keep, col, count, h_own):
        """Edges (indices, ascending) whose rows can bind or give a robot's smallest barrier.

        Every other edge's collision barrier is, by bounds that hold for the
        computed values, both above the binding threshold (its row ``b <=
        -v_max``: dropped) and above a barrier value of its robot that is
        computed anyway (not the minimum).  The bounds: ``|d| (1 -+ 1e-12)``
        for ``dist`` (``hypot`` and ``sqrt`` within ulps), ``0 <= lambda_max(C_i
        + C_j) <= 2 (max |C_i| + max |C_j|)`` (Gershgorin, over the batch).
        ``keep`` (None: no connectivity rows) marks edges kept whatever their
        barrier, ``h_own`` (n,) the robots' own (obstacle, wall) smallest barrier.
        """
        p = self.params
        need = np.zeros(len(owner), bool) if keep is None else keep.copy()
        if col:
            d = _take(q_i, owner) - q_j
            s = np.sqrt(np.add.reduce(d * d, axis=1))
            m = (max(np.maximum.reduce(C_i, None), -np.minimum.reduce(C_i, None))
                 + max(np.maximum.reduce(C_j, None), -np.minimum.reduce(C_j, None)))
            # h_col >= s (1 - 1e-12) - margin, and h_col <= s (1 + 1e-12) + top.
            margin = p.d_th + self.kappa * math.sqrt(2.0 * m) * (1.0 + 1e-12) + 1e-12 * (
                1.0 + p.d_th)
            top = 1e-12 * (1.0 + p.d_th) - p.d_th
            # Upper bound of each robot's smallest barrier: its own, or its nearest edge's.
            bound = h_own.copy()
            has = count.nonzero()[0]
            bound[has] = np.minimum(bound[has], np.minimum.reduceat(
                s, (count.cumsum() - count)[has]) * (1.0 + 1e-12) + top)
            # An edge matters if its lower bound reaches max(bound, binding threshold): if
            # s (1 - 1e-12) - margin <= that, i.e. s <= (that + margin) / (1 - 1e-12).
            reach = (np.maximum(bound, self._binding_h) + margin) * (1.0 + 1e-11)
            need |= s <= reach[owner]
        return need.nonzero()[0]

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
        # (whole-array tests first: the per-robot ones only when some entry is not finite)
        if _finite(q_i) and _finite(C_i) and _finite(u_nom):
            valid = _full(n, True, bool)
        else:
            valid = _all(np.isfinite(np.concatenate((q_i, C_i.reshape(n, 4), u_nom), axis=1)),
                         axis=1)
        if n_e and not (_finite(q_j) and _finite(C_j)):
            bad_e = ~_all(np.isfinite(np.concatenate((q_j, C_j.reshape(n_e, 4)), axis=1)),
                          axis=1)
            valid &= np.bincount(owner[bad_e], minlength=n) == 0
        if not np.isfinite(obstacles).all():
            valid[:] = False

        # (an invalid robot's obstacle and boundary rows are computed, then dropped)
        with np.errstate(invalid='ignore', divide='ignore', over='ignore'):
            A, b, kind, min_barrier, n_dropped, flat = self._rows(q_i, C_i, owner, q_j, C_j,
                                                                  keep, obstacles, valid)
            self._A, self._b, self._kind = A, b, kind
            one = self._solve_one(A, b, kind, u_nom, flat) if n == 1 and valid[0] else None
            if one is not None:
                u, code, solve_time, active = one
                return TeamSafetyResult(u, u_nom, _STATUS[code], _FALLBACK[code], active,
                                        min_barrier, solve_time, n_dropped, _full(1, 1.0))
            code = np.zeros(n, np.intp)            # index into _STATUS: 'skipped'
            rate = _full(n, 1.0)
            solve_time = np.zeros(n)
            u = u_nom.copy()
            holds, u_rows = self._nominal_holds(u_nom, flat)
            todo = (valid & ~holds).nonzero()[0]
            if todo.size:
                t0 = time.perf_counter()
                u_t, c_t = self._filter(A, b, kind, u_nom, todo, flat + u_rows, rate)
                u[todo] = self._into_polygon(u_t)
                code[todo] = c_t
                solve_time[todo] = (time.perf_counter() - t0) * 1e6 / todo.size
        if not valid.all():
            u[~valid] = 0.0
            code[~valid] = _INVALID
            min_barrier[~valid] = math.nan
            n_dropped[~valid] = 0
        return TeamSafetyResult(u, u_nom, _STATUS[code], _FALLBACK[code], self._count_active(u),
                                min_barrier, solve_time, n_dropped, rate)

    def _solve_one(self, A, b, kind, u_nom, flat):
        """The rest of :meth:`solve` for a batch of one valid robot, in Python floats:
        ``(u, code, solve_time, active)``, or None when its QP is not feasible (or a
        row is one qp2 does not take as is): :meth:`solve` then goes on as for a batch.

        :meth:`_nominal_holds`, :meth:`_prepare`, :meth:`_qp_each`,
        :meth:`_into_polygon` and :meth:`_count_active` on its one row list: the
        same operations in the same order (``math.sqrt`` and ``np.sqrt`` are both
        correctly rounded), so the same bits.
        """
        ux, uy = u_nom[0].tolist()
        _, _, _, ax, ay, bf = flat
        ax, ay, bf = ax.tolist(), ay.tolist(), bf.tolist()
        spd = self.params.enable_speed
        holds = all(x * ux + y * uy >= c for x, y, c in zip(ax, ay, bf))
        if holds and spd:
            holds = all(x * ux + y * uy >= c for x, y, c in self._spd_one)
        t0 = time.perf_counter()
        if holds:
            code, x, y = 0, ux, uy                  # 'skipped': u_nom itself
        else:
            tol = _QP_TOL
            tu = tol * math.sqrt(ux * ux + uy * uy)
            rows, r = [], []
            at_u0 = True
            for k, (x, y, c) in enumerate(zip(ax, ay, bf)):
                norm = math.sqrt(x * x + y * y)
                if not norm >= qp2._ZERO_ROW:
                    return None                     # _prepare: the padded rows' solver
                a0, a1, ck = x / norm, y / norm, c / norm
                if not math.isfinite(ck + norm):
                    return None
                sk = tol * (1.0 + abs(ck))
                rk = a0 * ux + a1 * uy - ck
                rows.append((k, a0, a1, ck, sk, norm))
                r.append(rk)
                at_u0 = at_u0 and rk >= -(sk + tu)
            r_spd = []
            if spd:
                r_spd = [s0 * ux + s1 * uy - sc for _, s0, s1, sc, _, _ in self._spd_rows]
                at_u0 = at_u0 and all(rs >= -(row[4] + tu)
                                      for rs, row in zip(r_spd, self._spd_rows))
            if not at_u0:
                best = qp2._search(rows, r, ux, uy, tol, False, self._spd_rows, r_spd,
                                   self._inner2)
                if best is None:
                    return None                     # infeasible: the recovery
                ux, uy = best[:2]
            code, x, y = _SOLVED, ux, uy
            if spd:                                 # _into_polygon
                sc = max(nx * x + ny * y for nx, ny in self._normals_one) / self._vbound
                if sc > 1.0:
                    x, y = x / sc, y / sc
        solve_time = np.array(((time.perf_counter() - t0) * 1e6,)) if code else np.zeros(1)
        counts = [0] * len(ROW_KINDS)               # _count_active
        tol = self.params.feas_tol
        for (a0, a1), bk, kk in zip(A[0].tolist(), b[0].tolist(), kind[0].tolist()):
            if abs(a0 * x + a1 * y - bk) <= tol:
                counts[kk] += 1
        return (np.array(((x, y),)), np.array((code,), np.intp), solve_time,
                np.array((counts,), np.intp))

    def _nominal_holds(self, u_nom, flat):
        """Robots whose nominal satisfies every row exactly (``A u_nom >= b``), shape (n,).

        Also returns the nominal of each flat row's robot, ``(u_x, u_y)``.
        """
        robot, _, _, ax, ay, bf = flat
        ux, uy = u_nom[:, 0], u_nom[:, 1]
        uxr, uyr = ux[robot], uy[robot]
        holds = _full(len(u_nom), True, bool)
        holds[robot[~(ax * uxr + ay * uyr >= bf)]] = False
        if self.params.enable_speed:
            holds &= _all(self._spd_A[:, 0] * ux[:, None] + self._spd_A[:, 1] * uy[:, None]
                          >= self._spd_b, axis=1)
        return holds, (uxr, uyr)

    def _filter(self, A, b, kind, u_nom, todo, flat, rate):
        """The exact QPs of the robots ``todo`` and the recovery of the infeasible ones.

        Returns their inputs (P, 2) and status codes (P,); sets the recovery
        rates in ``rate`` and scales the recovered rows in ``b``.  The rows go
        to the solver as qp2 scales them (:func:`qp2.unit_rows`, once for the
        batch), unless a row is one it does not take as is (zero or non-finite
        normal, infinite bound): then the padded rows do.
        """
        prep = self._prepare(u_nom, todo, flat)
        A_t, b_t, u0 = _take(A, todo), _take(b, todo), _take(u_nom, todo)
        if prep is None:
            u_t, feasible = _qp(A_t, b_t, u0)
        elif len(todo) <= _SCALAR_ROBOTS:
            u_t, feasible = self._qp_each(prep, todo, u0)
        else:
            u_t, feasible = self._qp_batch(prep, todo, u0, A.shape[1])
        c_t = np.where(feasible, _SOLVED, _RECOVERY)
        inf = (~feasible).nonzero()[0]
        if inf.size:
            # Infeasible: a row demands a positive rate.  Only where a barrier is
            # negative by more than the buffer is the unbuffered barrier violated.
            b_i = b_t[inf]
            raw = b_i - np.where(kind[todo[inf]] <= 1, self._buffer_b, 0.0)
            c_t[inf] = np.where((raw > self.params.feas_tol).any(axis=1), _RECOVERY, _BUFFER)
            if prep is not None and len(inf) <= _SCALAR_RECOVERY:
                u_t[inf], t = self._recover_rows(prep, todo[inf], inf, u0[inf])
                b_new = np.where(b_i > 0.0, t[:, None] * b_i, b_i)
            else:
                u_t[inf], t, b_new = self._recover(A_t[inf], b_i, u0[inf])
            rate[todo[inf]], b[todo[inf]] = t, b_new
        return u_t, c_t

    def _prepare(self, u_nom, todo, flat):
        """The solver's view of the rows of the robots ``todo`` (None: a row it does not keep).

        All flat rows (``flat``: :meth:`_rows`' flat rows and the nominal of each
        row's robot, :meth:`_nominal_holds`) scaled once (:func:`qp2.unit_rows`)
        with their residuals at the nominal, the speed polygon's residuals, and
        whether the nominal satisfies each robot's rows within the solver's
        tolerance (:func:`qp2._scalar_rows`' ``at_u0``).
        """
        robot, start, pos, ax, ay, bf, uxr, uyr = flat
        a0, a1, c, slack, norm = qp2.unit_rows(ax, ay, bf, _QP_TOL)
        if not (_all(norm >= qp2._ZERO_ROW) and _all(np.isfinite(c + norm))):
            return None
        ux, uy = u_nom[:, 0], u_nom[:, 1]
        r = a0 * uxr + a1 * uyr - c
        tu = _QP_TOL * np.sqrt(ux * ux + uy * uy)
        at_u0 = _full(len(u_nom), True, bool)
        at_u0[robot[~(r >= -(slack + tu[robot]))]] = False
        at_u0 = at_u0[todo]
        r_spd = at_spd = None
        if self.params.enable_speed:
            ut = _take(u_nom, todo)
            r_spd = self._sa0 * ut[:, 0, None] + self._sa1 * ut[:, 1, None] - self._sc
            at_spd = _all(r_spd >= -(self._sslack + tu[todo, None]), axis=1)
            at_u0 &= at_spd
        return dict(robot=robot, start=start, pos=pos, a0=a0, a1=a1, c=c, slack=slack,
                    norm=norm, b=bf, r=r, r_spd=r_spd, at_spd=at_spd, tu=tu, at_u0=at_u0)

    @staticmethod
    def _lists(prep):
        """The flat rows as Python lists for qp2's scalar search (made once per solve).

        ``cols`` (a0, a1, c, slack, norm, b, r), the rows as :func:`qp2._search`
        takes them (``k`` their flat index), the robots' first rows and the
        speed polygon's residuals of each robot of ``todo``.
        """
        if 'lists' not in prep:
            cols = [prep[x].tolist() for x in ('a0', 'a1', 'c', 'slack', 'norm', 'b', 'r')]
            prep['lists'] = (cols, list(zip(range(len(cols[0])), *cols[:5])),
                             prep['start'].tolist(),
                             [[]] * len(prep['at_u0']) if prep['r_spd'] is None
                             else prep['r_spd'].tolist())
        return prep['lists']

    def _qp_each(self, prep, todo, u0):
        """:func:`_qp` of the robots ``todo`` one by one on qp2's scalar search."""
        cols, rows, starts, spd = self._lists(prep)
        r = cols[6]
        out = u0.tolist()
        feasible = prep['at_u0'].tolist()
        for k, i in enumerate(todo.tolist()):
            if feasible[k]:
                continue
            s, e = starts[i], starts[i + 1]
            best = qp2._search(rows[s:e], r[s:e], *out[k], _QP_TOL, False, self._spd_rows,
                               spd[k], self._inner2)
            if best is not None:
                feasible[k] = True
                out[k] = best[:2]
        return np.array(out), np.array(feasible)

    def _qp_batch(self, prep, todo, u0, width):
        """:func:`_qp` of the robots ``todo`` on qp2's batched path, from the scaled rows."""
        robot, pos = prep['robot'], prep['pos']
        n_spd = len(self._sc) if self.params.enable_speed else 0
        n = len(prep['start']) - 1
        a = np.zeros((n, width, 2))
        cc = _full((n, width), -math.inf)
        a[robot, pos, 0] = prep['a0']
        a[robot, pos, 1] = prep['a1']
        cc[robot, pos] = prep['c']
        if n_spd:
            a[:, width - n_spd:, 0] = self._sa0
            a[:, width - n_spd:, 1] = self._sa1
            cc[:, width - n_spd:] = self._sc
        u, feasible, _, _ = qp2._solve_unit(_take(a, todo), _take(cc, todo), u0, _QP_TOL,
                                            multipliers=False)
        return u, feasible

    def _recover_rows(self, prep, rows, k_rows, u0):
        """:meth:`_recover` of a few robots (batch indices ``rows``, ``k_rows`` in ``todo``).

        qp2's bisection (:func:`qp2._bisect_rows`) on the scaled rows, then the
        exact optimum at the rate found: the tests and the answer of
        :meth:`_recover_each`.
        """
        if 'lists' in prep:
            (a0, a1, c, slack, norm, bf, r), _, starts, spd = prep['lists']
            spd = [spd[k] for k in k_rows.tolist()]
            seg = [(starts[i], starts[i + 1]) for i in rows.tolist()]
        else:
            # Only these robots' rows (few, when the QP went to the batched path).
            first = prep['start'][rows]
            count = prep['start'][rows + 1] - first
            ends = count.cumsum()
            idx = np.arange(ends[-1]) + (first - (ends - count)).repeat(count)
            a0, a1, c, slack, norm, bf, r = (prep[x].take(idx).tolist() for x in
                                             ('a0', 'a1', 'c', 'slack', 'norm', 'b', 'r'))
            seg = list(zip([0] + ends[:-1].tolist(), ends.tolist()))
            spd = ([[]] * len(rows) if prep['r_spd'] is None
                   else prep['r_spd'].take(k_rows, axis=0).tolist())
        k_rows = k_rows.tolist()
        at_spd = ([True] * len(k_rows) if prep['at_spd'] is None
                  else prep['at_spd'][k_rows].tolist())
        tus = prep['tu'][rows].tolist()
        u = np.zeros((len(rows), 2))
        t = np.zeros(len(rows))
        for k, ((s, e), (ux, uy)) in enumerate(zip(seg, u0.tolist())):
            tu = tus[k]
            fixed, r_fixed, var = [], [], []
            at_fixed = at_spd[k]
            for x0, x1, ck, sk, nk, bk, rk in zip(a0[s:e], a1[s:e], c[s:e], slack[s:e],
                                                  norm[s:e], bf[s:e], r[s:e]):
                if bk > 0.0:
                    var.append((x0, x1, bk, nk))
                else:
                    fixed.append((len(fixed), x0, x1, ck, sk, nk))
                    r_fixed.append(rk)
                    at_fixed = at_fixed and rk >= -(sk + tu)
            lo = qp2._bisect_rows(fixed, r_fixed, at_fixed, var, ux, uy, tu, _QP_TOL,
                                  _RECOVERY_BISECTIONS, self._spd_rows, spd[k], self._inner2,
                                  self._radius)
            if lo is None:
                continue
            # The optimum at t = lo, the rows in their order (qp2._solve_one's steps).
            rows_t, r_t = [], []
            at_t = at_spd[k]
            for j, (x0, x1, ck, sk, nk, bk, rk) in enumerate(zip(
                    a0[s:e], a1[s:e], c[s:e], slack[s:e], norm[s:e], bf[s:e], r[s:e])):
                if bk > 0.0:
                    ck = (lo * bk) / nk
                    sk = _QP_TOL * (1.0 + abs(ck))
                    rk = x0 * ux + x1 * uy - ck
                rows_t.append((j, x0, x1, ck, sk, nk))
                r_t.append(rk)
                at_t = at_t and rk >= -(sk + tu)
            t[k] = lo
            best = None
            if not at_t:
                best = qp2._search(rows_t, r_t, ux, uy, _QP_TOL, False, self._spd_rows,
                                   spd[k], self._inner2)
            u[k] = (ux, uy) if best is None else best[:2]
        return u, t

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
        s = np.maximum.reduce(self._nx * u[:, 0, None] + self._ny * u[:, 1, None],
                              axis=1) / self._vbound
        over = s > 1.0
        if not _any(over):
            return u
        out = u.copy()
        out[over] = u[over] / s[over, None]
        return out

    def _count_active(self, u) -> np.ndarray:
        """Active rows of each kind at ``u`` (n, 5) under the applied rows."""
        act = np.abs(_dot(self._A, u) - self._b) <= self.params.feas_tol
        r, c = act.nonzero()                # padding rows (b = -inf) are never active
        return np.bincount(r * len(ROW_KINDS) + self._kind[r, c],
                           minlength=len(ROW_KINDS) * len(u)).reshape(len(u), len(ROW_KINDS))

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
        if rows is None:
            A, b = self._A, self._b
        else:
            rows = np.asarray(rows)
            if rows.dtype == bool:
                rows = np.flatnonzero(rows)
            A, b = _take(self._A, rows), _take(self._b, rows)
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
        if blocked.any():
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
    if mapping == 'lookahead' and len(u) == 1:
        one = _lookahead_one(u, heading, lookahead, v_max, omega_max, clip)
        if one is not None:
            return one
    if mapping == 'lookahead':
        v, omega, realized = lookahead_to_unicycle_array(u, heading, lookahead, v_max,
                                                         omega_max)
        if clip:
            # np.isclose(realized, u, rtol=0, atol=1e-12), without its ~15 numpy calls:
            # equal (infinities included) or within 1e-12.
            with np.errstate(invalid='ignore'):
                close = np.abs(realized - u) <= 1e-12
            close |= realized == u
            turned = ~_all(close, axis=1)
            if _any(turned):
                # The turn rate clipped: keep turning, and pick the forward speed
                # that keeps the point's velocity v e + l omega e_perp within the rows.
                idx = turned.nonzero()[0]
                c, s = np.cos(heading), np.sin(heading)
                lw = lookahead * omega[idx]
                e = np.empty((len(idx), 2))         # (np.stack costs ~4 us)
                e[:, 0], e[:, 1] = c[idx], s[idx]
                turn = np.empty((len(idx), 2))
                turn[:, 0], turn[:, 1] = lw * -e[:, 1], lw * e[:, 0]
                lo, hi = filt.speed_interval(e, turn, rows=idx)
                v[idx] = np.where(lo <= hi, np.minimum(np.maximum(v[idx], lo), hi), 0.0)
        return v, omega
    if mapping != 'remark2':
        raise ValueError(f"mapping must be 'lookahead' or 'remark2', not {mapping!r}")
    v, omega = to_unicycle(u, heading, k_omega, v_max, omega_max)
    v, omega = np.array(v, float).reshape(-1), np.array(omega, float).reshape(-1)
    if clip:
        lo, hi = filt.speed_interval(np.stack((np.cos(heading), np.sin(heading)), axis=1))
        v = np.where(lo <= hi, np.minimum(np.maximum(v, lo), hi), 0.0)
    return v, omega


def _lookahead_one(u, heading, lookahead, v_max, omega_max, clip):
    """:func:`team_to_unicycle`'s look-ahead mapping of one robot
    (:func:`wasser_agent.unicycle.lookahead_to_unicycle`, the array form's numbers in
    Python floats), or None where the turn rate clips and ``clip`` asks for the rows'
    speed interval (the batch's path then)."""
    v, omega, (rx, ry) = lookahead_to_unicycle(u[0], heading[0], lookahead, v_max, omega_max)
    if clip:
        ux, uy = u[0].tolist()
        if not ((abs(rx - ux) <= 1e-12 or rx == ux) and (abs(ry - uy) <= 1e-12 or ry == uy)):
            return None
    return np.array((v,)), np.array((omega,))
