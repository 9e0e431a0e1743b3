"""Centralized CBF-QP (11) over all robots, solved with OSQP (a comparison, not what robots run).

The joint problem has ``2N`` variables and pair rows; OSQP is set up once with
a fixed sparsity pattern and only ``update()``-d and warm-started each step.
The barriers are those of :mod:`wasser_agent.barriers`.
"""

import math
import time
from typing import Optional, Tuple

from dataclasses import dataclass
import numpy as np
import osqp
import scipy.sparse as sp

from wasser_agent.barriers import (SafetyParams, _obstacle_rows, _unit, kappa_eps,
                                   lambda_max_2x2, speed_polygon)

__all__ = ['CentralizedResult', 'CentralizedSafetyFilter', 'OSQP_SETTINGS']

_OSQP_RHO = 0.1  # OSQP's default initial ADMM step size
# Every constraint row is a unit vector and P = I, so the data is already well
# scaled; Ruiz equilibration (scaling > 0) was seen to make adaptive rho stall
# at max_iter on easy two-variable problems.  Polishing makes the active set
# exact (residuals ~1e-15), the tolerances only decide when ADMM hands over.
OSQP_SETTINGS = dict(
    verbose=False,
    rho=_OSQP_RHO,
    scaling=0,
    eps_abs=1e-6,
    eps_rel=1e-6,
    eps_prim_inf=1e-7,
    eps_dual_inf=1e-7,
    polishing=True,
    polish_refine_iter=5,
    warm_starting=True,
    max_iter=4000,
    check_termination=25,
)

_INFEASIBLE = (
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
)


@dataclass
class CentralizedResult:
    """Outcome of one centralized QP (11) solve.

    Attributes
    ----------
    U : numpy.ndarray, shape (N, 2)
        Inputs to apply [m/s]; always finite.
    U_nom : numpy.ndarray, shape (N, 2)
        Nominal inputs [m/s].
    status : str
        Same vocabulary as :class:`SafetyResult`.
    fallback : bool
        True when the fallback ``U = 0`` (all robots brake) was applied.
    n_active : int
        Constraints binding within ``feas_tol`` at ``U``.
    min_barrier : float
        Smallest enabled barrier value [m].
    solve_time_us : float
        Wall time of the OSQP ``solve()`` call(s), including a retry [us];
        0 when skipped.
    """

    U: np.ndarray
    U_nom: np.ndarray
    status: str
    fallback: bool
    n_active: int = 0
    min_barrier: float = math.inf
    solve_time_us: float = 0.0


def _solve_with_retry(solver: osqp.OSQP, n: int, m: int):
    """Solve; on a non-conclusive outcome retry once from a cold start.

    A warm start (iterate and adapted step size rho from the previous step)
    occasionally stalls at ``max_iter`` on an easy problem; resetting rho and
    the iterates and solving once more fixes that.  Infeasibility
    certificates are conclusive and are not retried.

    Returns
    -------
    out : types.SimpleNamespace
        OSQP result of the last attempt.
    time_us : float
        Wall time of the solve call(s) [us].
    """
    t0 = time.perf_counter()
    out = solver.solve(raise_error=False)
    status = out.info.status_val
    if status != osqp.SolverStatus.OSQP_SOLVED and status not in _INFEASIBLE:
        solver.update_settings(rho=_OSQP_RHO)
        solver.warm_start(x=np.zeros(n), y=np.zeros(m))
        out = solver.solve(raise_error=False)
    return out, (time.perf_counter() - t0) * 1e6


def _status_of(status_val) -> Tuple[Optional[str], bool]:
    """Map an OSQP status to (name if accepted else None, infeasible?)."""
    if status_val == osqp.SolverStatus.OSQP_SOLVED:
        return 'solved', False
    if status_val == osqp.SolverStatus.OSQP_SOLVED_INACCURATE:
        return 'solved_inaccurate', False
    return None, status_val in _INFEASIBLE


def _scale_into_polygon(u: np.ndarray, normals: np.ndarray, bound: float) -> np.ndarray:
    """Shrink ``u`` (rows of inputs) radially so that every ``c_k^T u <= bound``."""
    s = (u @ normals.T).max(axis=-1) / bound
    s = np.maximum(s, 1.0)
    return u / s[..., None]


class CentralizedSafetyFilter:
    """Joint CBF-QP (11) over all robots, for comparison with the local filter.

    Solves, over all inputs ``U`` (2N variables),

        min  sum_i ||u_i - u_nom_i||^2
        s.t. a_ij^T (u_i - u_j) + gamma h_ij   >= 0   collision (10), adjacent pairs
             -a_ij^T (u_i - u_j) + gamma h_c,ij >= 0   connectivity, pairs in ``connect``
             per-robot obstacle, boundary and speed constraints as in
             :class:`LocalSafetyFilter`.

    Collision rows follow (11): one per pair ``i < j`` with
    ``adjacency[i, j]`` true.  Passing an all-true adjacency enforces every
    pair (out-of-range pairs are then almost never active).  All
    ``N (N - 1) / 2`` pair rows are allocated once; rows of absent pairs get
    zero coefficients and bounds ``(-inf, +inf)``.

    Parameters
    ----------
    n_robots : int
        Number of robots N (>= 1).
    params : SafetyParams, optional
        Filter parameters.
    n_obstacles : int, optional
        Number of obstacle rows allocated per robot.
    """

    def __init__(self, n_robots: int, params: Optional[SafetyParams] = None,
                 n_obstacles: int = 0):
        if n_robots < 1 or n_obstacles < 0:
            raise ValueError('n_robots must be >= 1 and n_obstacles >= 0')
        self.params = params if params is not None else SafetyParams()
        p = self.params
        self.n_robots = N = int(n_robots)
        self.n_obstacles = n_o = int(n_obstacles)
        self.kappa = kappa_eps(p.eps)
        self._normals, self._vbound = speed_polygon(p.v_max, p.n_speed_sides)
        ns = p.n_speed_sides
        self._pi, self._pj = np.triu_indices(N, k=1)
        P = self._pi.size
        self._n_pairs = P
        # Rows: [collision P | connectivity P | obstacles N*n_o | boundary 4N | speed ns*N].
        r_obs = 2 * P
        r_bnd = r_obs + N * n_o
        r_spd = r_bnd + 4 * N
        m = r_spd + ns * N
        self._m = m
        self._sl_pair = slice(0, 2 * P)
        self._sl_obs = slice(r_obs, r_bnd)
        self._sl_bnd = slice(r_bnd, r_spd)
        self._sl_spd = slice(r_spd, m)

        # Structural entries in a fixed "value order"; perm maps it to CSC order.
        rows, cols = [], []
        pr = np.arange(2 * P)
        pi2 = np.concatenate((self._pi, self._pi))
        pj2 = np.concatenate((self._pj, self._pj))
        for col in (2 * pi2, 2 * pi2 + 1, 2 * pj2, 2 * pj2 + 1):  # pair rows: 4 entries
            rows.append(pr)
            cols.append(col)
        robot_rows = np.arange(r_obs, m)
        robot_of = np.concatenate((np.repeat(np.arange(N), n_o), np.repeat(np.arange(N), 4),
                                   np.repeat(np.arange(N), ns)))
        for k in (0, 1):  # per-robot rows: 2 entries
            rows.append(robot_rows)
            cols.append(2 * robot_of + k)
        rows = np.concatenate(rows)
        cols = np.concatenate(cols)
        self._perm = np.lexsort((rows, cols))
        indices = rows[self._perm].astype(np.int32)
        indptr = np.searchsorted(cols[self._perm], np.arange(2 * N + 1)).astype(np.int32)
        self._vals = np.zeros(rows.size)
        n_pv = 4 * 2 * P
        # Views into the value array: pair block (4, 2P) and robot block (2, m - 2P).
        self._pair_vals = self._vals[:n_pv].reshape(4, 2 * P)
        self._robot_vals = self._vals[n_pv:].reshape(2, m - r_obs)

        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        bnd = np.tile(np.array(((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))), (N, 1))
        self._robot_vals[:, r_bnd - r_obs:r_spd - r_obs] = bnd.T
        if p.enable_speed:
            self._robot_vals[:, r_spd - r_obs:] = np.tile(self._normals, (N, 1)).T
            self._u[self._sl_spd] = self._vbound
        xmin, xmax, ymin, ymax = p.bounds
        bm = p.boundary_margin
        self._bnd_lo = np.array((xmin + bm, -(xmax - bm), ymin + bm, -(ymax - bm)))
        self._bnd_sign = np.array((1.0, -1.0, 1.0, -1.0))

        self._A_csc = sp.csc_matrix((self._vals[self._perm], indices, indptr), shape=(m, 2 * N))
        self._solver = osqp.OSQP()
        self._solver.setup(sp.identity(2 * N, format='csc'), np.zeros(2 * N),
                           self._A_csc, self._l, self._u, **OSQP_SETTINGS)

    def solve(self, M, C, U_nom, adjacency=None, obstacles=None,
              connect=None) -> CentralizedResult:
        """Solve the centralized QP (11).

        Parameters
        ----------
        M : array_like, shape (N, 2)
            Mean positions [m].
        C : array_like, shape (N, 2, 2)
            Position covariances [m^2].
        U_nom : array_like, shape (N, 2)
            Nominal velocities [m/s].
        adjacency : array_like of bool, shape (N, N), optional
            Pairs that get the collision constraint (10); default: every pair.
        obstacles : array_like, shape (K_o, 3), optional
            Static circles ``(x, y, radius)`` [m], ``K_o <= n_obstacles``.
        connect : array_like of bool, shape (N, N), optional
            Pairs whose link must be preserved (default: none).

        Returns
        -------
        CentralizedResult
            Filtered inputs and diagnostics.
        """
        p = self.params
        N = self.n_robots
        M = np.asarray(M, dtype=float).reshape(N, 2)
        C = np.asarray(C, dtype=float).reshape(N, 2, 2)
        U_nom = np.asarray(U_nom, dtype=float).reshape(N, 2)
        pi, pj = self._pi, self._pj
        P = self._n_pairs
        if adjacency is None:
            adj = np.ones(P, dtype=bool)
        else:
            adjacency = np.asarray(adjacency, dtype=bool).reshape(N, N)
            adj = adjacency[pi, pj] | adjacency[pj, pi]
        if connect is None:
            con = np.zeros(P, dtype=bool)
        else:
            connect = np.asarray(connect, dtype=bool).reshape(N, N)
            con = connect[pi, pj] | connect[pj, pi]
        obstacles = _obstacle_rows(obstacles, self.n_obstacles)
        if not math.isfinite(M.sum() + C.sum() + U_nom.sum() + obstacles.sum()):
            return CentralizedResult(np.zeros((N, 2)), U_nom, 'invalid_input_fallback', True,
                                     min_barrier=math.nan)

        lo = self._l
        barriers = []
        dist, a = _unit(M[pi] - M[pj])
        if P:
            use_col = adj if p.enable_collision else np.zeros(P, dtype=bool)
            use_con = con if p.enable_connectivity else np.zeros(P, dtype=bool)
            lam = np.maximum(lambda_max_2x2(C[pi] + C[pj]), 0.0)
            h_col = dist - (p.d_th + self.kappa * np.sqrt(lam))  # eqs. (8)-(9)
            h_con = (p.sensing_range - p.connectivity_margin) - dist
            ac = a * use_col[:, None]
            an = -a * use_con[:, None]
            pv = self._pair_vals
            pv[0, :P], pv[1, :P], pv[2, :P], pv[3, :P] = ac[:, 0], ac[:, 1], -ac[:, 0], -ac[:, 1]
            pv[0, P:], pv[1, P:], pv[2, P:], pv[3, P:] = an[:, 0], an[:, 1], -an[:, 0], -an[:, 1]
            lo[:P] = np.where(use_col, -p.gamma * h_col, -np.inf)
            lo[P:2 * P] = np.where(use_con, -p.gamma * h_con, -np.inf)
            if use_col.any():
                barriers.append(h_col[use_col].min())
            if use_con.any():
                barriers.append(h_con[use_con].min())

        n_o = self.n_obstacles
        n_obs = obstacles.shape[0] if p.enable_obstacles else 0
        if n_o:
            ov = self._robot_vals[:, :N * n_o].reshape(2, N, n_o)
            ol = lo[self._sl_obs].reshape(N, n_o)
            ov[:] = 0.0
            ol[:] = -np.inf
            if n_obs:
                dist_o, a_o = _unit(M[:, None, :] - obstacles[None, :, :2])  # (N, K_o)
                sig = np.sqrt(np.maximum(lambda_max_2x2(C), 0.0))
                margin = (obstacles[None, :, 2] + p.obstacle_d_th + self.kappa * sig[:, None])
                h_obs = dist_o - margin
                ov[0, :, :n_obs] = a_o[..., 0]
                ov[1, :, :n_obs] = a_o[..., 1]
                ol[:, :n_obs] = -p.gamma * h_obs
                barriers.append(h_obs.min())
            lo[self._sl_obs] = ol.reshape(-1)
        if p.enable_boundary:
            h_bnd = (self._bnd_sign * np.repeat(M, 2, axis=1) - self._bnd_lo).reshape(-1)
            lo[self._sl_bnd] = -p.gamma * h_bnd
            barriers.append(h_bnd.min())
        min_barrier = float(min(barriers)) if barriers else math.inf

        Ax = self._vals[self._perm]
        self._A_csc.data[:] = Ax
        AU = self._A_csc @ U_nom.reshape(-1)
        if np.all(AU >= lo) and np.all(AU <= self._u):
            res = CentralizedResult(U_nom.copy(), U_nom, 'skipped', False,
                                    min_barrier=min_barrier)
            res.n_active = self._count_active(AU)
            return res

        self._solver.update(q=-U_nom.reshape(-1), l=lo, Ax=Ax)
        out, solve_time_us = _solve_with_retry(self._solver, 2 * N, self._m)
        name, infeasible = _status_of(out.info.status_val)
        if name is not None:
            U = np.array(out.x, dtype=float).reshape(N, 2)
            if p.enable_speed:
                U = _scale_into_polygon(U, self._normals, self._vbound)
            AU = self._A_csc @ U.reshape(-1)
            tol = p.feas_tol
            if np.isfinite(U).all() and np.all(AU >= lo - tol) and np.all(AU <= self._u + tol):
                res = CentralizedResult(U, U_nom, name, False, min_barrier=min_barrier,
                                        solve_time_us=solve_time_us)
                res.n_active = self._count_active(AU)
                return res
        status = 'infeasible_fallback' if infeasible else 'failed_fallback'
        return CentralizedResult(np.zeros((N, 2)), U_nom, status, True,
                                 min_barrier=min_barrier, solve_time_us=solve_time_us)

    def _count_active(self, AU: np.ndarray) -> int:
        """Number of rows binding within ``feas_tol`` at ``U``."""
        tol = self.params.feas_tol
        return int(np.count_nonzero(np.abs(AU - self._l) <= tol)
                   + np.count_nonzero(np.abs(AU - self._u) <= tol))
