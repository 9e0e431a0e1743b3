"""One robot's chance-constrained CBF safety filter (paper eqs. (8)-(10)) and its recovery policy.

The robot solves, over its own planar input ``u`` only (2 variables),

    min ||u - u_nom||^2
    s.t. a_ij^T u            >= -gamma h_ij / 2     collision, eqs. (9)-(10)
         -a_ij^T u           >= -gamma h_c,ij / 2   connectivity (masked j)
         a_io^T u            >= -gamma h_io         obstacles
         +-e_x^T u, +-e_y^T u >= -gamma h_b          arena boundary
         -c_k^T u            >= -v_max cos(pi / n)  speed polygon

with ``a_ij = (m_i - m_j) / ||m_i - m_j||``, exactly, with
:func:`wasser_agent.qp2.solve_qp2` (the optimum is ``u_nom``, a projection on
one row or the intersection of two).  Responsibility split: each robot takes
half of the pairwise condition (10); if robot j enforces its own half, the two
add up to ``a_ij^T (u_i - u_j) + gamma h_ij >= 0``.  Obstacles and the
boundary are static, so the robot takes full responsibility.  Rows that cannot
bind inside the speed polygon (``b <= -v_max`` for a unit row) are dropped.

Recovery (docs/safety.md).  While every barrier is non-negative ``u = 0`` is
admissible, so the QP is feasible.  It can only be infeasible when some
barrier is already negative: its row then demands a strictly positive rate
``b_k = gamma |h_k| / 2 > 0``.  The filter then finds the largest ``t`` in
``[0, 1]`` for which the rows with ``b_k > 0`` scaled to ``t b_k`` (every other
row unchanged) are jointly feasible (bisection on the exact feasibility test;
``t = 0`` is always feasible) and applies that QP's optimum: every violated
barrier then increases at a rate of at least ``t gamma |h| / 2`` from this
robot alone, and no satisfied barrier is given up.  ``t = 0`` only when the
violated rows' normals positively span a line through the origin (a robot
squeezed from opposite sides): it then holds every violated barrier (rate
>= 0) and moves as close to ``u_nom`` as that allows, while the other robots
of those pairs, whose own halves are not squeezed, open the gaps.
"""

from dataclasses import dataclass
import math
import time
from typing import Optional, Tuple

import numpy as np

from wasser_agent.barriers import (  # noqa: F401  (re-exported: the filter's public maths)
    SafetyParams, _obstacle_rows, _unit, barrier_buffer, d_eff, kappa_eps, lambda_max_2x2,
    speed_polygon)
from wasser_agent.qp2 import solve_qp2

__all__ = [
    'kappa_eps', 'lambda_max_2x2', 'd_eff', 'speed_polygon', 'barrier_buffer',
    'SafetyParams', 'SafetyResult', 'LocalSafetyFilter', 'ROW_KINDS',
]

#: Row kinds, in the order of :class:`SafetyResult`'s active counts.
ROW_KINDS = ('collision', 'connectivity', 'obstacle', 'boundary', 'speed')
#: Bisection steps of the recovery rate t (resolution 2^-12 of the demanded rate).
_RECOVERY_BISECTIONS = 12


@dataclass
class SafetyResult:
    """Outcome of one local safety-filter solve.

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
        of the module docstring, making every violated barrier increase at
        ``recovery_rate`` times its demanded rate), ``'buffer'`` (the same
        solution where only the buffer of eq. (B1) is eaten into: every
        unbuffered barrier still meets its CBF condition), or
        ``'invalid_input_fallback'`` (non-finite input: ``u = 0``).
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


class LocalSafetyFilter:
    """Decentralised CBF-QP of one robot, solved exactly (see the module docstring).

    With more than ``max_neighbors`` neighbours the most critical ones are
    kept, ranked by their smallest barrier value (collision ``h_ij`` or, if
    masked, connectivity ``h_c``); the number dropped is reported.

    Parameters
    ----------
    max_neighbors : int
        Neighbour rows considered (>= 0).
    n_obstacles : int
        Largest number of obstacles (>= 0); more at solve time raise ``ValueError``.
    params : SafetyParams, optional
        Filter parameters.
    """

    def __init__(self, max_neighbors: int, n_obstacles: int = 0,
                 params: Optional[SafetyParams] = None):
        if max_neighbors < 0 or n_obstacles < 0:
            raise ValueError('max_neighbors and n_obstacles must be >= 0')
        self.params = params if params is not None else SafetyParams()
        self.max_neighbors = int(max_neighbors)
        self.n_obstacles = int(n_obstacles)
        p = self.params
        self.kappa = kappa_eps(p.eps)
        normals, vbound = speed_polygon(p.v_max, p.n_speed_sides)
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
        # Rows of the last solve (A u >= b, b as applied: scaled on recovery).
        self._A = np.zeros((0, 2))
        self._b = np.zeros(0)
        self._kind = np.zeros(0, int)
        self._buffer_b = 0.0

    def solve(self, m_i, C_i, u_nom, m_j=None, C_j=None, connect_mask=None,
              obstacles=None) -> SafetyResult:
        """Filter the nominal input of robot i.

        Parameters
        ----------
        m_i : array_like, shape (2,)
            Mean position of robot i [m].
        C_i : array_like, shape (2, 2)
            Position covariance of robot i [m^2].
        u_nom : array_like, shape (2,)
            Nominal velocity [m/s].
        m_j : array_like, shape (K, 2), optional
            Neighbours' mean positions [m].
        C_j : array_like, shape (K, 2, 2), optional
            Neighbours' covariances [m^2].
        connect_mask : array_like of bool, shape (K,), optional
            Neighbours whose link must be preserved (default: none).
        obstacles : array_like, shape (K_o, 3), optional
            Static circles ``(x, y, radius)`` [m], ``K_o <= n_obstacles``.

        Returns
        -------
        SafetyResult
            Filtered input and diagnostics.
        """
        m_i = np.asarray(m_i, dtype=float).reshape(2)
        C_i = np.asarray(C_i, dtype=float).reshape(2, 2)
        u_nom = np.asarray(u_nom, dtype=float).reshape(2)
        if m_j is None:
            m_j, C_j = np.zeros((0, 2)), np.zeros((0, 2, 2))
        m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
        C_j = np.asarray(C_j, dtype=float).reshape(m_j.shape[0], 2, 2)
        mask = (np.zeros(m_j.shape[0], bool) if connect_mask is None
                else np.asarray(connect_mask, dtype=bool).reshape(m_j.shape[0]))
        obstacles = _obstacle_rows(obstacles, self.n_obstacles)
        if not math.isfinite(m_i.sum() + C_i.sum() + u_nom.sum() + m_j.sum()
                             + C_j.sum() + obstacles.sum()):
            self._A, self._b, self._kind = np.zeros((0, 2)), np.zeros(0), np.zeros(0, int)
            return SafetyResult(np.zeros(2), u_nom, 'invalid_input_fallback', True,
                                min_barrier=math.nan)
        self._buffer_b = 0.5 * self.params.gamma * self.params.buffer
        A, b, kind, min_barrier, n_dropped = self._rows(m_i, C_i, m_j, C_j, mask, obstacles)
        self._A, self._b, self._kind = A, b, kind

        Au = A @ u_nom
        if (Au >= b).all():
            res = SafetyResult(u_nom.copy(), u_nom, 'skipped', False,
                               min_barrier=min_barrier, n_dropped=n_dropped)
            self._count_active(res, Au)
            return res
        t0 = time.perf_counter()
        sol = solve_qp2(A, b, u_nom)
        if sol.feasible:
            u, status, rate = np.asarray(sol.u, float), 'solved', 1.0
        else:
            # Infeasible: a row demands a positive rate.  Only where a barrier is
            # negative by more than the buffer is the unbuffered barrier violated.
            raw = b - np.where(kind <= 1, self._buffer_b, 0.0)
            status = 'recovery' if (raw > self.params.feas_tol).any() else 'buffer'
            u, rate = self._recover(A, b, u_nom)
        u = self._into_polygon(u)
        res = SafetyResult(u, u_nom, status, status == 'recovery', min_barrier=min_barrier,
                           solve_time_us=(time.perf_counter() - t0) * 1e6,
                           n_dropped=n_dropped, recovery_rate=rate)
        self._count_active(res, self._A @ u)
        return res

    def _rows(self, m_i, C_i, m_j, C_j, mask, obstacles):
        """Rows ``A u >= b`` of this step, their kinds, the smallest barrier and drops."""
        p = self.params
        blocks_A, blocks_b, kinds, barriers = [], [], [], []
        n_dropped = 0
        n_nb = m_j.shape[0]
        if n_nb:
            dist, a = _unit(m_i - m_j)
            h_col = h_con = None
            if p.enable_collision:
                lam = np.maximum(lambda_max_2x2(C_i + C_j), 0.0)
                h_col = dist - (p.d_th + self.kappa * np.sqrt(lam))   # eqs. (8)-(9)
            if p.enable_connectivity and mask.any():
                # Buffered like the collision barrier: jitter at a binding edge must
                # not carry it past the reach, where the caller stops keeping it.
                reach = p.sensing_range - p.connectivity_margin - p.buffer
                h_con = np.where(mask, reach - dist, np.inf)
            if n_nb > self.max_neighbors:
                score = np.full(n_nb, np.inf)
                if h_col is not None:
                    score = h_col
                if h_con is not None:
                    score = np.minimum(score, h_con)
                keep = np.argsort(score, kind='stable')[:self.max_neighbors]
                n_dropped = n_nb - self.max_neighbors
                a, mask = a[keep], mask[keep]
                h_col = None if h_col is None else h_col[keep]
                h_con = None if h_con is None else h_con[keep]
            half_gamma = 0.5 * p.gamma
            if h_col is not None and h_col.size:
                blocks_A.append(a)
                blocks_b.append(-half_gamma * h_col)
                kinds.append(np.zeros(len(a), int))
                barriers.append(h_col.min())
            if h_con is not None and mask.any():
                blocks_A.append(-a[mask])
                blocks_b.append(-half_gamma * h_con[mask])
                kinds.append(np.ones(int(mask.sum()), int))
                barriers.append(h_con[mask].min())
        if p.enable_obstacles and obstacles.shape[0]:
            dist_o, a_o = _unit(m_i - obstacles[:, :2])
            sig = math.sqrt(max(float(lambda_max_2x2(C_i)), 0.0))
            h_obs = dist_o - (obstacles[:, 2] + p.obstacle_d_th + self.kappa * sig)
            blocks_A.append(a_o)
            blocks_b.append(-p.gamma * h_obs)
            kinds.append(np.full(len(a_o), 2))
            barriers.append(h_obs.min())
        if p.enable_boundary:
            h_bnd = self._bnd_sign * m_i[self._bnd_idx] - self._bnd_lo
            blocks_A.append(self._bnd_A)
            blocks_b.append(-p.gamma * h_bnd)
            kinds.append(np.full(4, 3))
            barriers.append(h_bnd.min())
        A = np.concatenate(blocks_A) if blocks_A else np.zeros((0, 2))
        b = np.concatenate(blocks_b) if blocks_b else np.zeros(0)
        kind = np.concatenate(kinds) if kinds else np.zeros(0, int)
        binding = b > self._implied
        A, b, kind = A[binding], b[binding], kind[binding]
        if p.enable_speed:
            A = np.concatenate((A, self._spd_A))
            b = np.concatenate((b, self._spd_b))
            kind = np.concatenate((kind, np.full(len(self._spd_b), 4)))
        min_barrier = float(min(barriers)) if barriers else math.inf
        return A, b, kind, min_barrier, n_dropped

    def _recover(self, A, b, u_nom):
        """Largest feasible fraction ``t`` of the violated rows' demanded rates, and its optimum.

        Sets the rows of the step to the applied ones (violated rows scaled by t).
        """
        violated = b > 0.0
        lo_t, hi_t = 0.0, 1.0
        b_t = np.where(violated, 0.0, b)
        best = solve_qp2(A, b_t, u_nom)
        if not best.feasible:  # cannot happen in exact arithmetic: u = 0 is admissible
            self._b = b_t
            return np.zeros(2), 0.0
        for _ in range(_RECOVERY_BISECTIONS):
            mid = 0.5 * (lo_t + hi_t)
            sol = solve_qp2(A, np.where(violated, mid * b, b), u_nom)
            if sol.feasible:
                lo_t, best = mid, sol
            else:
                hi_t = mid
        self._b = np.where(violated, lo_t * b, b)
        return np.asarray(best.u, float), lo_t

    def _into_polygon(self, u):
        """Remove the solver's ~1e-12 overshoot of the speed polygon (|u| <= v_max exactly)."""
        if not self.params.enable_speed:
            return u
        s = float((-self._spd_A @ u).max()) / -self._spd_b[0]
        return u / s if s > 1.0 else u

    def speed_interval(self, direction, offset=None) -> Tuple[float, float]:
        """Admissible speeds ``v`` of the velocity ``v d + w`` under the last solve's rows.

        A unicycle cannot realize every planar velocity: its centre moves along
        its heading ``d`` only (``w = 0``), and a look-ahead point whose turn
        rate is clipped moves at ``v d + w`` with ``w = l omega e_perp`` fixed.
        Every row ``a^T u >= b`` of the last :meth:`solve` (as applied, i.e.
        scaled on a recovery step) bounds ``v``; clipping ``v`` into the
        returned interval makes what the robot actually does satisfy the rows.
        Returns ``(lo, hi)``; ``lo > hi`` when no ``v`` satisfies every row.
        """
        d = np.asarray(direction, dtype=float).reshape(2)
        c = self._A @ d
        b = self._b if offset is None else self._b - self._A @ np.asarray(offset, float)
        v_lo, v_hi = -math.inf, math.inf
        pos, neg = c > 1e-12, c < -1e-12
        if pos.any():
            v_lo = float((b[pos] / c[pos]).max())
        if neg.any():
            v_hi = float((b[neg] / c[neg]).min())
        flat = ~(pos | neg)
        if flat.any() and float(b[flat].max()) > self.params.feas_tol:
            return math.inf, -math.inf
        return v_lo, v_hi

    def _count_active(self, res: SafetyResult, Au: np.ndarray) -> None:
        """Fill the per-kind active counts of ``res`` from ``A u``."""
        act = np.abs(Au - self._b) <= self.params.feas_tol
        (res.n_collision, res.n_connectivity, res.n_obstacle, res.n_boundary,
         res.n_speed) = np.bincount(self._kind[act], minlength=5).tolist()
