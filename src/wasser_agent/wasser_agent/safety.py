"""Chance-constrained CBF-QP safety filter (paper section IV-B, eqs. (7)-(11)).

Each robot ``i`` holds a Gaussian belief ``N(m_i, C_i)`` over its planar
position and the nominal controller gives a velocity ``u_nom`` for the
single-integrator mean dynamics ``dm_i/dt = u_i``.  The filter returns the
input closest to ``u_nom`` that keeps every barrier ``h >= 0`` forward
invariant:

* inter-robot collision, chance constraint (7) enforced through the inflated
  margin ``d_eff`` of eq. (8) and the barrier ``h_ij`` of eq. (9), CBF
  condition (10);
* connectivity to chosen neighbours, ``h_c = (R_s - margin) - ||m_i - m_j||``;
* static circular obstacles with a chance-constrained margin;
* the rectangular arena boundary;
* a polygonal speed limit ``|u| <= v_max``.

Two solvers are provided:

* :class:`LocalSafetyFilter` -- what one robot solves from its neighbours'
  beliefs (the pairwise constraints split by responsibility, half each);
* :class:`CentralizedSafetyFilter` -- the joint QP (11) over all robots, for
  comparison.

Both set up one OSQP problem with a fixed sparsity pattern in the
constructor and only ``update()`` + warm start it at every step.  The class-K
function is linear, ``alpha(h) = gamma * h``.

Statuses and fallback: if ``u_nom`` already satisfies every constraint it is
returned unchanged without calling OSQP (``'skipped'``).  Otherwise the QP is
solved and accepted (``'solved'`` / ``'solved_inaccurate'``) only if the
result satisfies every row within ``feas_tol``.  While every barrier is
non-negative, ``u = 0`` satisfies every row (all lower bounds are ``<= 0`` and
0 is inside the speed polygon), so the QP is feasible; infeasibility means a
barrier is already negative.  In that case, and for any other solver failure,
the safe fallback is to brake, ``u = 0``: the robot does not worsen any
barrier by its own motion and never applies the unfiltered nominal input.

Discrete-time note: ``||m_i - m_j||`` is convex, so under an explicit Euler
step with constant covariances ``h(k+1) >= h(k) + dt * dh/dt >= (1 - gamma dt) h(k)``;
collision, obstacle and boundary barriers therefore stay non-negative for
``gamma * dt <= 1`` without any discretisation margin.  The connectivity
barrier is concave and loses ``O(dt^2 |u|^2 / ||m_i - m_j||)`` per step.
"""

from dataclasses import dataclass
import math
from statistics import NormalDist
import time
from typing import Optional, Tuple

import numpy as np
import osqp
import scipy.sparse as sp

__all__ = [
    'kappa_eps',
    'lambda_max_2x2',
    'd_eff',
    'speed_polygon',
    'SafetyParams',
    'SafetyResult',
    'CentralizedResult',
    'LocalSafetyFilter',
    'CentralizedSafetyFilter',
]

# Below this distance [m] the direction between two means is undefined.
_MIN_DIST = 1e-9

_OSQP_RHO = 0.1  # OSQP's default initial ADMM step size
# Every constraint row is a unit vector and P = I, so the data is already well
# scaled; Ruiz equilibration (scaling > 0) was seen to make adaptive rho stall
# at max_iter on easy two-variable problems.  Polishing makes the active set
# exact (residuals ~1e-15), the tolerances only decide when ADMM hands over.
_OSQP_SETTINGS = dict(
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


def kappa_eps(eps: float) -> float:
    """Return the margin factor kappa_eps of eq. (8) for a risk level eps.

    Derivation.  With ``p_i ~ N(m_i, C_i)`` and ``p_j ~ N(m_j, C_j)``
    independent, ``r = p_i - p_j ~ N(mu, S)`` with ``mu = m_i - m_j`` and
    ``S = C_i + C_j``.  Project on the unit vector ``n = mu / ||mu||``: since
    ``||r|| >= n^T r`` and ``n^T r ~ N(||mu||, n^T S n)`` with
    ``n^T S n <= lambda_max(S)``,

        P(||r|| < d_th) <= P(n^T r < d_th)
                         = Phi((d_th - ||mu||) / sqrt(n^T S n)).

    If ``||mu|| >= d_th + kappa sqrt(lambda_max(S))`` (eq. (8)) with
    ``kappa > 0`` the argument is at most ``-kappa``, so the collision
    probability is at most ``Phi(-kappa) = eps`` and the chance constraint
    (7) holds.  Hence ``kappa = Phi^{-1}(1 - eps)``.  The bound is tight when
    ``S`` is degenerate along ``mu``.

    Parameters
    ----------
    eps : float
        Allowed collision probability per pair, in the open interval (0, 0.5).

    Returns
    -------
    float
        ``kappa_eps = Phi^{-1}(1 - eps)`` (dimensionless, > 0).

    Raises
    ------
    ValueError
        If ``eps`` is not a finite number in (0, 0.5).
    """
    try:
        eps = float(eps)
    except (TypeError, ValueError):
        raise ValueError(f'eps must be a number in (0, 0.5), got {eps!r}') from None
    if not (0.0 < eps < 0.5):
        raise ValueError(
            f'eps must lie in the open interval (0, 0.5) so that kappa > 0, got {eps!r}')
    return NormalDist().inv_cdf(1.0 - eps)


def lambda_max_2x2(S: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of symmetric 2x2 matrices in closed form.

    ``lambda_max = (a + c) / 2 + sqrt(((a - c) / 2)^2 + b^2)`` for
    ``S = [[a, b], [b, c]]``; the off-diagonal is symmetrised first.

    Parameters
    ----------
    S : array_like, shape (..., 2, 2)
        Symmetric matrices (e.g. covariances, m^2).

    Returns
    -------
    numpy.ndarray, shape (...)
        Largest eigenvalue of each matrix (same units as ``S``).
    """
    S = np.asarray(S, dtype=float)
    a = S[..., 0, 0]
    c = S[..., 1, 1]
    b = 0.5 * (S[..., 0, 1] + S[..., 1, 0])
    half_diff = 0.5 * (a - c)
    return 0.5 * (a + c) + np.sqrt(half_diff * half_diff + b * b)


def d_eff(d_th, C_i, C_j, eps: float) -> np.ndarray:
    """Inflated safety margin of eq. (8).

    ``d_eff = d_th + kappa_eps * sqrt(lambda_max(C_i + C_j))``, vectorised
    over neighbours (closed-form 2x2 eigenvalue, no ``np.linalg.eig``).

    Parameters
    ----------
    d_th : float or array_like, shape (K,)
        Physical separation threshold [m].
    C_i : array_like, shape (2, 2)
        Position covariance of robot i [m^2].
    C_j : array_like, shape (2, 2) or (K, 2, 2)
        Position covariances of the neighbours [m^2].
    eps : float
        Allowed collision probability, see :func:`kappa_eps`.

    Returns
    -------
    numpy.ndarray, shape () or (K,)
        Effective margin ``d_eff`` [m].
    """
    S = np.asarray(C_i, dtype=float) + np.asarray(C_j, dtype=float)
    lam = np.maximum(lambda_max_2x2(S), 0.0)
    return np.asarray(d_th, dtype=float) + kappa_eps(eps) * np.sqrt(lam)


def speed_polygon(v_max: float, n_sides: int) -> Tuple[np.ndarray, float]:
    """Half-planes of a regular polygon inscribed in the circle ``|u| = v_max``.

    Facet ``k`` has outward normal ``c_k = (cos(2 pi k / n), sin(2 pi k / n))``
    and the constraint ``c_k^T u <= v_max cos(pi / n)``; the vertices lie on
    the circle, so every input inside the polygon satisfies ``|u| <= v_max``.

    Parameters
    ----------
    v_max : float
        Speed limit [m/s].
    n_sides : int
        Number of facets (>= 3).

    Returns
    -------
    normals : numpy.ndarray, shape (n_sides, 2)
        Unit outward facet normals.
    bound : float
        Facet offset ``v_max cos(pi / n_sides)`` [m/s].
    """
    ang = 2.0 * np.pi * np.arange(n_sides) / n_sides
    normals = np.column_stack((np.cos(ang), np.sin(ang)))
    return normals, float(v_max * math.cos(math.pi / n_sides))


@dataclass(frozen=True)
class SafetyParams:
    """Parameters of the CBF-QP safety filter.

    Attributes
    ----------
    d_th : float
        Physical inter-robot separation threshold d_th of eq. (7) [m].
    eps : float
        Collision probability per pair of eq. (7), in (0, 0.5).
    gamma : float
        Gain of the linear extended class-K function ``alpha(h) = gamma h``
        [1/s].  Keep ``gamma * dt <= 1`` for discrete-time invariance.
    sensing_range : float
        Sensing/communication range R_s [m].
    connectivity_margin : float
        Connectivity is kept for ``||m_i - m_j|| <= R_s - margin`` [m].
    bounds : tuple of float
        Arena ``(xmin, xmax, ymin, ymax)`` [m].
    boundary_margin : float
        Means stay at least this far inside the arena [m].
    v_max : float
        Speed limit [m/s], enforced by an inscribed polygon.
    n_speed_sides : int
        Number of facets of the speed polygon (>= 3).
    obstacle_d_th : float
        Physical clearance to an obstacle's surface [m]; the margin is
        ``radius + obstacle_d_th + kappa_eps sqrt(lambda_max(C_i))``.
    enable_collision, enable_connectivity, enable_obstacles, enable_boundary, \
enable_speed : bool
        Switch each constraint family on or off.
    feas_tol : float
        Tolerance used to accept a solver result and to call a constraint
        active at the returned input [m/s].
    """

    d_th: float = 0.3
    eps: float = 0.05
    gamma: float = 1.0
    sensing_range: float = 2.0
    connectivity_margin: float = 0.1
    bounds: Tuple[float, float, float, float] = (-5.0, 5.0, -5.0, 5.0)
    boundary_margin: float = 0.1
    v_max: float = 0.5
    n_speed_sides: int = 8
    obstacle_d_th: float = 0.15
    enable_collision: bool = True
    enable_connectivity: bool = True
    enable_obstacles: bool = True
    enable_boundary: bool = True
    enable_speed: bool = True
    feas_tol: float = 1e-5

    def __post_init__(self):
        """Validate the parameters."""
        kappa_eps(self.eps)
        for name in ('d_th', 'gamma', 'sensing_range', 'v_max', 'feas_tol'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')
        for name in ('connectivity_margin', 'boundary_margin', 'obstacle_d_th'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} must be finite and >= 0, got {value!r}')
        if len(self.bounds) != 4:
            raise ValueError(f'bounds must be (xmin, xmax, ymin, ymax), got {self.bounds!r}')
        xmin, xmax, ymin, ymax = self.bounds
        if not (xmax - xmin > 2 * self.boundary_margin and ymax - ymin > 2 * self.boundary_margin):
            raise ValueError('bounds minus boundary_margin leave an empty arena')
        if int(self.n_speed_sides) != self.n_speed_sides or self.n_speed_sides < 3:
            raise ValueError(f'n_speed_sides must be an integer >= 3, got {self.n_speed_sides!r}')
        if self.connectivity_margin >= self.sensing_range:
            raise ValueError('connectivity_margin must be smaller than sensing_range')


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
        ``'skipped'`` (u_nom already satisfies every constraint: no QP is
        solved and ``u`` is an exact copy of ``u_nom``), ``'solved'``,
        ``'solved_inaccurate'`` (OSQP reported an inaccurate solution that
        still satisfies every constraint within ``feas_tol``: accepted),
        ``'relaxed_fallback'`` (QP infeasible because a barrier is already
        violated; solved with the violated rows' demands scaled down, see
        :meth:`LocalSafetyFilter._solve_relaxed`),
        ``'infeasible_fallback'`` (QP primal infeasible even relaxed),
        ``'failed_fallback'`` (any other solver outcome even after one
        cold-start retry, or a result that fails the constraint check) or
        ``'invalid_input_fallback'`` (non-finite input).  Only the three
        ``*_fallback`` statuses set ``fallback``.
    fallback : bool
        True when the safe fallback ``u = 0`` (brake) was applied.
    n_collision, n_connectivity, n_obstacle, n_boundary, n_speed : int
        Constraints of each kind active (binding within ``feas_tol``) at ``u``.
    min_barrier : float
        Smallest barrier value ``h`` over all enabled barriers [m]
        (``inf`` if there is none).
    solve_time_us : float
        Wall time of the OSQP ``solve()`` call(s), including a retry [us];
        0 when skipped.
    n_dropped : int
        Neighbours ignored because more than ``max_neighbors`` were given.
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

    @property
    def n_active(self) -> int:
        """Total number of active constraints."""
        return (self.n_collision + self.n_connectivity + self.n_obstacle
                + self.n_boundary + self.n_speed)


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


def _unit(d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Return ``(||d||, d / ||d||)`` row-wise; coincident points get ``(1, 0)``."""
    dist = np.hypot(d[..., 0], d[..., 1])
    safe = np.maximum(dist, _MIN_DIST)
    a = d / safe[..., None]
    degenerate = dist < _MIN_DIST
    if degenerate.any():
        a[degenerate] = (1.0, 0.0)
    return dist, a


def _csc_dense_pattern(n_rows: int, n_cols: int) -> sp.csc_matrix:
    """CSC matrix whose every entry is structural (data in column-major order)."""
    data = np.ones(n_rows * n_cols)
    indices = np.tile(np.arange(n_rows, dtype=np.int32), n_cols)
    indptr = np.arange(0, n_rows * n_cols + 1, n_rows, dtype=np.int32)
    return sp.csc_matrix((data, indices, indptr), shape=(n_rows, n_cols))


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


def _obstacle_rows(obstacles, capacity: int) -> np.ndarray:
    """Obstacles as a (K, 3) array of x, y, radius [m]; more than ``capacity`` raise."""
    if obstacles is None:
        return np.zeros((0, 3))
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if obstacles.shape[0] > capacity:
        raise ValueError(f'{obstacles.shape[0]} obstacles given, filter was built '
                         f'for n_obstacles={capacity}')
    return obstacles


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


class LocalSafetyFilter:
    """Decentralised CBF-QP of one robot (eqs. (8)-(10), split responsibility).

    The robot solves, over its own input ``u`` only (2 variables),

        min ||u - u_nom||^2
        s.t. a_ij^T u            >= -gamma h_ij / 2     collision, eqs. (9)-(10)
             -a_ij^T u           >= -gamma h_c,ij / 2   connectivity (masked j)
             a_io^T u            >= -gamma h_io         obstacles
             +-e_x^T u, +-e_y^T u >= -gamma h_b          arena boundary
             c_k^T u             <= v_max cos(pi / n)   speed polygon

    with ``a_ij = (m_i - m_j) / ||m_i - m_j||``.  Responsibility split: each
    robot takes half of the pairwise condition (10).  If robot j enforces its
    own half, ``a_ji^T u_j >= -gamma h / 2`` with ``a_ji = -a_ij``, adding the
    two gives ``a_ij^T (u_i - u_j) + gamma h_ij >= 0``, i.e. (10), whatever
    ``u_j`` is inside its own half-constraint.  The same holds for the
    connectivity barrier ``h_c = (R_s - margin) - ||m_i - m_j||``.  Obstacles
    and boundary are static, so the robot takes full responsibility.

    The sparsity pattern is fixed: ``max_neighbors`` collision and
    connectivity rows and ``n_obstacles`` obstacle rows always exist; rows
    not used at a step get zero coefficients and bounds ``(-inf, +inf)``.
    With more than ``max_neighbors`` neighbours the most critical ones are
    kept, ranked by their smallest barrier value (collision ``h_ij`` or, if
    masked, connectivity ``h_c``); the number dropped is reported.

    Parameters
    ----------
    max_neighbors : int
        Number of neighbour rows allocated (>= 0).
    n_obstacles : int
        Number of obstacle rows allocated (>= 0); more obstacles at solve
        time raise ``ValueError``.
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
        self.kappa = kappa_eps(self.params.eps)
        p = self.params
        K, n_o = self.max_neighbors, self.n_obstacles
        self._normals, self._vbound = speed_polygon(p.v_max, p.n_speed_sides)
        ns = p.n_speed_sides

        # Row blocks: [collision K | connectivity K | obstacles n_o | boundary 4 | speed ns].
        self._sl_col = slice(0, K)
        self._sl_con = slice(K, 2 * K)
        self._sl_obs = slice(2 * K, 2 * K + n_o)
        self._sl_bnd = slice(2 * K + n_o, 2 * K + n_o + 4)
        self._sl_spd = slice(2 * K + n_o + 4, 2 * K + n_o + 4 + ns)
        m = 2 * K + n_o + 4 + ns
        self._m = m

        # Fortran order: A.ravel('F') is then exactly OSQP's CSC data array.
        self._A = np.zeros((m, 2), order='F')
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        self._A[self._sl_bnd] = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
        if p.enable_speed:
            self._A[self._sl_spd] = self._normals
            self._u[self._sl_spd] = self._vbound
        xmin, xmax, ymin, ymax = p.bounds
        bm = p.boundary_margin
        self._bnd_lo = np.array((xmin + bm, -(xmax - bm), ymin + bm, -(ymax - bm)))
        self._bnd_sign = np.array((1.0, -1.0, 1.0, -1.0))
        self._bnd_idx = np.array((0, 0, 1, 1))
        self._row_kind = np.repeat(np.arange(5), (K, K, n_o, 4, ns))
        self._q = np.zeros(2)

        self._solver = osqp.OSQP()
        self._solver.setup(sp.identity(2, format='csc'), self._q,
                           _csc_dense_pattern(m, 2), self._l, self._u, **_OSQP_SETTINGS)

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
            Nominal velocity, e.g. from eq. (5) or (20) [m/s].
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
        p = self.params
        m_i = np.asarray(m_i, dtype=float).reshape(2)
        C_i = np.asarray(C_i, dtype=float).reshape(2, 2)
        u_nom = np.asarray(u_nom, dtype=float).reshape(2)
        if m_j is None:
            m_j = np.zeros((0, 2))
            C_j = np.zeros((0, 2, 2))
        m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
        n_nb = m_j.shape[0]
        C_j = np.asarray(C_j, dtype=float).reshape(n_nb, 2, 2)
        if connect_mask is None:
            mask = np.zeros(n_nb, dtype=bool)
        else:
            mask = np.asarray(connect_mask, dtype=bool).reshape(n_nb)
        obstacles = _obstacle_rows(obstacles, self.n_obstacles)
        if not math.isfinite(m_i.sum() + C_i.sum() + u_nom.sum() + m_j.sum()
                             + C_j.sum() + obstacles.sum()):
            return SafetyResult(np.zeros(2), u_nom, 'invalid_input_fallback', True,
                                min_barrier=math.nan)

        A, lo = self._A, self._l
        half_gamma = 0.5 * p.gamma
        barriers = []
        n_dropped = 0
        h_col = h_con = None

        # Pairwise rows: collision (9)-(10) and connectivity, each half.
        if n_nb:
            dist, a = _unit(m_i - m_j)
            h_col = None
            if p.enable_collision:
                # eq. (8) with the cached kappa (d_eff() would recompute it).
                lam = np.maximum(lambda_max_2x2(C_i + C_j), 0.0)
                h_col = dist - (p.d_th + self.kappa * np.sqrt(lam))
            h_con = None
            if p.enable_connectivity and mask.any():
                h_con = np.where(mask, (p.sensing_range - p.connectivity_margin) - dist, np.inf)
            if n_nb > self.max_neighbors:
                score = np.full(n_nb, np.inf)
                if h_col is not None:
                    score = h_col
                if h_con is not None:
                    score = np.minimum(score, h_con)
                keep = np.argsort(score, kind='stable')[:self.max_neighbors]
                n_dropped = n_nb - self.max_neighbors
                a = a[keep]
                mask = mask[keep]
                h_col = None if h_col is None else h_col[keep]
                h_con = None if h_con is None else h_con[keep]
                n_nb = self.max_neighbors
        K = self.max_neighbors
        n_col = n_con = 0  # rows in use in each pairwise block
        if n_nb and h_col is not None:
            A[:n_nb] = a
            lo[:n_nb] = -half_gamma * h_col
            n_col = n_nb
            barriers.append(h_col.min())
        if n_nb and h_con is not None:
            A[K:K + n_nb] = -a * mask[:, None]
            lo[K:K + n_nb] = np.where(mask, -half_gamma * h_con, -np.inf)
            n_con = n_nb
            barriers.append(h_con.min())
        A[n_col:K] = 0.0
        lo[n_col:K] = -np.inf
        A[K + n_con:2 * K] = 0.0
        lo[K + n_con:2 * K] = -np.inf

        # Static obstacles, chance-constrained margin, full responsibility.
        n_obs = obstacles.shape[0] if p.enable_obstacles else 0
        o0 = self._sl_obs.start
        if n_obs:
            dist_o, a_o = _unit(m_i - obstacles[:, :2])
            c00, c11, c01 = float(C_i[0, 0]), float(C_i[1, 1]), 0.5 * float(C_i[0, 1] + C_i[1, 0])
            lam_i = 0.5 * (c00 + c11) + math.hypot(0.5 * (c00 - c11), c01)  # lambda_max(C_i)
            margin = obstacles[:, 2] + (p.obstacle_d_th + self.kappa * math.sqrt(max(lam_i, 0.0)))
            h_obs = dist_o - margin
            A[o0:o0 + n_obs] = a_o
            lo[o0:o0 + n_obs] = -p.gamma * h_obs
            barriers.append(h_obs.min())
        A[o0 + n_obs:self._sl_obs.stop] = 0.0
        lo[o0 + n_obs:self._sl_obs.stop] = -np.inf

        # Arena boundary: h = +-m - lower, full responsibility.
        if p.enable_boundary:
            h_bnd = self._bnd_sign * m_i[self._bnd_idx] - self._bnd_lo
            lo[self._sl_bnd] = -p.gamma * h_bnd
            barriers.append(h_bnd.min())
        min_barrier = float(min(barriers)) if barriers else math.inf

        # Fast path: the nominal input is already admissible.
        Au = A @ u_nom
        if (Au >= lo).all() and (Au <= self._u).all():
            res = SafetyResult(u_nom.copy(), u_nom, 'skipped', False,
                               min_barrier=min_barrier, n_dropped=n_dropped)
            self._count_active(res, Au)
            return res

        np.negative(u_nom, out=self._q)
        self._solver.update(q=self._q, l=lo, Ax=A.ravel(order='F'))
        out, solve_time_us = _solve_with_retry(self._solver, 2, self._m)
        name, infeasible = _status_of(out.info.status_val)
        if name is not None:
            u = np.array(out.x, dtype=float)
            if p.enable_speed:
                s = float((self._normals @ u).max()) / self._vbound
                if s > 1.0:  # polish OSQP's ~1e-9 overshoot: |u| <= v_max exactly
                    u /= s
            Au = A @ u
            tol = p.feas_tol
            if (np.isfinite(u).all() and (Au >= lo - tol).all()
                    and (Au <= self._u + tol).all()):
                res = SafetyResult(u, u_nom, name, False, min_barrier=min_barrier,
                                   solve_time_us=solve_time_us, n_dropped=n_dropped)
                self._count_active(res, Au)
                return res
        if infeasible:
            relaxed = self._solve_relaxed(u_nom, min_barrier, solve_time_us, n_dropped)
            if relaxed is not None:
                return relaxed
        # Safe fallback: brake.  With single-integrator means u_i = 0 keeps
        # every own half-constraint satisfied wherever h >= 0.
        status = 'infeasible_fallback' if infeasible else 'failed_fallback'
        res = SafetyResult(np.zeros(2), u_nom, status, True, min_barrier=min_barrier,
                           solve_time_us=solve_time_us, n_dropped=n_dropped)
        self._count_active(res, np.zeros(self._m))
        return res

    def _solve_relaxed(self, u_nom, min_barrier, solve_time_us, n_dropped):
        """Recover from an infeasible QP by scaling down the violated barriers' demands.

        The QP can only be infeasible when some barrier is already negative
        (h < 0 makes its row demand a strictly positive rate; every other row
        admits u = 0).  Their lower bounds are scaled by 1/2, then 1/4, and the
        first feasible QP is applied: it still moves the robot out of the
        violation as fast as the other constraints allow, where braking would
        leave it there.  With the scale at 0 the problem always admits u = 0,
        so braking remains the last resort.  Reported as ``relaxed_fallback``.
        """
        lo = self._l
        positive = lo > 0.0
        if not positive.any():
            return None
        original = lo.copy()
        try:
            for scale in (0.5, 0.25, 0.0):
                lo[positive] = original[positive] * scale
                self._solver.update(l=lo)
                out, extra_us = _solve_with_retry(self._solver, 2, self._m)
                solve_time_us += extra_us
                if _status_of(out.info.status_val)[0] is None:
                    continue
                u = np.array(out.x, dtype=float)
                s = float((self._normals @ u).max()) / self._vbound
                if s > 1.0:
                    u /= s
                Au = self._A @ u
                tol = self.params.feas_tol
                if np.isfinite(u).all() and (Au >= lo - tol).all() \
                        and (Au <= self._u + tol).all():
                    res = SafetyResult(u, u_nom, 'relaxed_fallback', True,
                                       min_barrier=min_barrier, solve_time_us=solve_time_us,
                                       n_dropped=n_dropped)
                    self._count_active(res, Au)
                    return res
        finally:
            lo[:] = original
        return None

    def speed_interval(self, direction) -> Tuple[float, float]:
        """Admissible speeds ``v`` along a unit ``direction`` under the last solve's rows.

        A unicycle can only move along its heading: its realized planar velocity
        is ``v d``, not the filtered ``u``. Every row ``l <= A u <= u`` of the
        last :meth:`solve` gives bounds on ``v``; the returned interval (which
        always contains 0 when every barrier is non-negative) lets the caller
        clip ``v`` so that what the robot actually does satisfies the CBF rows.
        Returns ``(lo, hi)``; ``lo > hi`` when no speed satisfies every row.
        """
        d = np.asarray(direction, dtype=float).reshape(2)
        c = self._A @ d
        v_lo, v_hi = -math.inf, math.inf
        pos, neg = c > 1e-12, c < -1e-12
        if pos.any():
            v_lo = max(v_lo, float((self._l[pos] / c[pos]).max()))
            v_hi = min(v_hi, float((self._u[pos] / c[pos]).min()))
        if neg.any():
            v_lo = max(v_lo, float((self._u[neg] / c[neg]).max()))
            v_hi = min(v_hi, float((self._l[neg] / c[neg]).min()))
        return v_lo, v_hi

    def _count_active(self, res: SafetyResult, Au: np.ndarray) -> None:
        """Fill the per-kind active counts of ``res`` from ``A u``."""
        tol = self.params.feas_tol
        # Barrier rows have u = inf and speed rows l = -inf: one test covers both.
        act = (np.abs(Au - self._l) <= tol) | (np.abs(Au - self._u) <= tol)
        (res.n_collision, res.n_connectivity, res.n_obstacle, res.n_boundary,
         res.n_speed) = np.bincount(self._row_kind[act], minlength=5).tolist()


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
                           self._A_csc, self._l, self._u, **_OSQP_SETTINGS)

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
