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

Implementation: :class:`wasser_agent.team_safety.TeamSafetyFilter` solves these
QPs for any batch of robots at once; :class:`LocalSafetyFilter` is that filter
with a batch of one, so a robot gets the same numbers alone or in a team.
"""

from typing import Optional, Tuple

import numpy as np

from wasser_agent.barriers import (  # noqa: F401  (re-exported: the filter's public maths)
    SafetyParams, _obstacle_rows, _unit, barrier_buffer, d_eff, kappa_eps, lambda_max_2x2,
    speed_polygon)
from wasser_agent.team_safety import ROW_KINDS, SafetyResult, TeamSafetyFilter

__all__ = [
    'kappa_eps', 'lambda_max_2x2', 'd_eff', 'speed_polygon', 'barrier_buffer',
    'SafetyParams', 'SafetyResult', 'LocalSafetyFilter', 'ROW_KINDS',
]


class LocalSafetyFilter:
    """Decentralised CBF-QP of one robot, solved exactly (see the module docstring).

    With more than ``max_neighbors`` neighbours the most critical ones are
    kept, ranked by their smallest barrier value (collision ``h_ij`` or, if
    masked, connectivity ``h_c``); the number dropped is reported.  A
    :class:`wasser_agent.team_safety.TeamSafetyFilter` of one robot.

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
        self.team = TeamSafetyFilter(max_neighbors, n_obstacles, params)
        self.params = self.team.params
        self.max_neighbors = self.team.max_neighbors
        self.n_obstacles = self.team.n_obstacles
        self.kappa = self.team.kappa

    @staticmethod
    def _inputs(m_i, C_i, m_j, C_j, connect_mask):
        """One robot's inputs as the team filter's arrays (n = 1, edges owned by robot 0)."""
        m_i = np.asarray(m_i, dtype=float).reshape(1, 2)
        C_i = np.asarray(C_i, dtype=float).reshape(1, 2, 2)
        if m_j is None:
            m_j, C_j = np.zeros((0, 2)), np.zeros((0, 2, 2))
        m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
        k = m_j.shape[0]
        C_j = np.asarray(C_j, dtype=float).reshape(k, 2, 2)
        mask = (np.zeros(k, bool) if connect_mask is None
                else np.asarray(connect_mask, dtype=bool).reshape(k))
        return m_i, C_i, np.zeros(k, np.intp), m_j, C_j, mask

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
        m_i, C_i, owner, m_j, C_j, mask = self._inputs(m_i, C_i, m_j, C_j, connect_mask)
        u_nom = np.asarray(u_nom, dtype=float).reshape(1, 2)
        return self.team.solve(m_i, C_i, u_nom, owner, m_j, C_j, mask, obstacles).robot(0)

    def _rows(self, m_i, C_i, m_j, C_j, mask, obstacles):
        """Rows ``A u >= b`` of a step, their kinds, the smallest barrier and drops."""
        m_i, C_i, owner, m_j, C_j, mask = self._inputs(m_i, C_i, m_j, C_j, mask)
        A, b, kind, min_barrier, n_dropped, _flat = self.team._rows(
            m_i, C_i, owner, m_j, C_j, mask, _obstacle_rows(obstacles, self.n_obstacles),
            np.ones(1, bool))
        real = kind[0] >= 0
        return A[0][real], b[0][real], kind[0][real], float(min_barrier[0]), int(n_dropped[0])

    def speed_interval(self, direction, offset=None) -> Tuple[float, float]:
        """Admissible speeds ``v`` of the velocity ``v d + w`` under the last solve's rows.

        :meth:`TeamSafetyFilter.speed_interval` for this robot: ``direction`` is
        its unit heading ``d``, ``offset`` the fixed part ``w`` [m/s].  Returns
        ``(lo, hi)``; ``lo > hi`` when no ``v`` satisfies every row.
        """
        d = np.asarray(direction, dtype=float).reshape(1, 2)
        w = None if offset is None else np.asarray(offset, dtype=float).reshape(1, 2)
        lo, hi = self.team.speed_interval(d, w)
        return float(lo[0]), float(hi[0])
