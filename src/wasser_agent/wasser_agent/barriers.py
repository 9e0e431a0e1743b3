"""Barrier maths of the chance-constrained CBF safety filter (paper Sec. IV-B, eqs. (7)-(10)).

Each robot ``i`` holds a Gaussian belief ``N(m_i, C_i)`` over its planar
position; the filters of :mod:`wasser_agent.safety` (one robot) and
:mod:`wasser_agent.centralized_qp` (the joint QP (11)) keep these barriers
non-negative:

* inter-robot collision, chance constraint (7) enforced through the inflated
  margin ``d_eff`` of eq. (8) and the barrier ``h_ij`` of eq. (9);
* connectivity to chosen neighbours, ``h_c = (R_s - margin) - ||m_i - m_j||``;
* static circular obstacles with a chance-constrained margin;
* the rectangular arena boundary;
* a polygonal speed limit ``|u| <= v_max``.

Discrete time.  The rows enforce ``dh/dt >= -gamma h`` for the mean dynamics
``m(k+1) = m(k) + dt u``.  ``||m_i - m_j||`` is convex, so under that step
``h(k+1) >= h(k) + dt dh/dt >= (1 - gamma dt) h(k)``: the discrete-time CBF
condition holds without a discretisation margin for ``gamma dt <= 1``.  What
the step does not model is the belief's own motion: every fix moves the EKF
mean by a Kalman correction, and :func:`barrier_buffer` derives from it the
buffer that keeps ``h`` from crossing zero (docs/safety.md).
"""

from dataclasses import dataclass
import math
from statistics import NormalDist
from typing import Tuple

import numpy as np

__all__ = [
    'kappa_eps',
    'lambda_max_2x2',
    'd_eff',
    'speed_polygon',
    'barrier_buffer',
    'resolve_buffer',
    'lookahead_step_error',
    'SafetyParams',
]

# Below this distance [m] the direction between two means is undefined.
_MIN_DIST = 1e-9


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
        Inter-robot separation threshold of the collision barrier [m]: the
        paper's d_th of eq. (7) plus ``buffer``.
    buffer : float
        The part of ``d_th`` that is the derived CBF buffer (eq. B1) [m]: a
        barrier negative by less than it is still safe for the unbuffered
        barrier, which the filter reports apart from a real recovery.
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
    buffer: float = 0.0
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
        if not (0.0 <= self.buffer < self.d_th):
            raise ValueError(f'buffer must be in [0, d_th), got {self.buffer!r}')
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


def _unit(d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Return ``(||d||, d / ||d||)`` row-wise; coincident points get ``(1, 0)``."""
    dist = np.hypot(d[..., 0], d[..., 1])
    safe = np.maximum(dist, _MIN_DIST)
    a = d / safe[..., None]
    degenerate = dist < _MIN_DIST
    if degenerate.any():
        a[degenerate] = (1.0, 0.0)
    return dist, a


def _obstacle_rows(obstacles, capacity: int) -> np.ndarray:
    """Obstacles as a (K, 3) array of x, y, radius [m]; more than ``capacity`` raise."""
    if obstacles is None:
        return np.zeros((0, 3))
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if obstacles.shape[0] > capacity:
        raise ValueError(f'{obstacles.shape[0]} obstacles given, filter was built '
                         f'for n_obstacles={capacity}')
    return obstacles


def barrier_buffer(process_noise: float, gamma: float, dt: float, sigmas: float = 3.0,
                   step_error: float = 0.0) -> float:
    """CBF buffer [m] derived from the belief jitter, eq. (B1) of docs/safety.md.

    A steady-state EKF with per-step process noise ``q`` per axis moves its mean,
    beyond the commanded ``u dt``, by a Kalman correction whose variance is
    exactly ``q^2`` whatever the fix noise ``r`` (from the scalar Riccati
    equation ``P-^2 = q^2 (P- + r^2)``).  A pair barrier therefore gets an
    extra ``w ~ N(0, 2 q^2)`` per step.  At a binding row the filter makes
    ``h(k+1) = rho h(k) + gamma dt beta + w`` with ``rho = 1 - gamma dt``,
    whose stationary law has mean ``beta`` and standard deviation
    ``sqrt(2) q / sqrt(1 - rho^2)``.  Keeping ``h`` at or above zero with
    ``sigmas`` standard deviations (the rate of recovery steps at a binding
    pair is then ``Phi(-sigmas)``) needs

        beta = sigmas * sqrt(2) * q / sqrt(1 - (1 - gamma dt)^2) + 2 e / (gamma dt)

    where ``e`` is a deterministic per-step error of each robot's realized
    motion (``step_error``, e.g. the look-ahead point's second-order term): two
    robots lose at most ``2 e`` per step, which a constant rate demand of
    ``2 e / dt`` cancels, i.e. a buffer of ``2 e / (gamma dt)``.

    Parameters
    ----------
    process_noise : float
        Position process-noise standard deviation per step ``q`` [m].
    gamma : float
        CBF gain [1/s]; ``0 < gamma dt <= 1``.
    dt : float
        Control period [s].
    sigmas : float, optional
        Standard deviations of the stationary barrier kept above zero.
    step_error : float, optional
        Deterministic per-step error of one robot's realized motion [m].

    Returns
    -------
    float
        Buffer ``beta`` added to ``d_th`` in the collision barrier [m].
    """
    if not (dt > 0.0 and 0.0 < gamma * dt <= 1.0):
        raise ValueError(f'need 0 < cbf_gain * dt <= 1, got {gamma} * {dt}')
    if not (process_noise >= 0.0 and sigmas >= 0.0 and step_error >= 0.0):
        raise ValueError('process_noise, sigmas and step_error must be >= 0')
    rho = 1.0 - gamma * dt
    return (sigmas * math.sqrt(2.0) * process_noise / math.sqrt(1.0 - rho * rho)
            + 2.0 * step_error / (gamma * dt))


def lookahead_step_error(lookahead: float, omega_max: float, dt: float) -> float:
    """Largest per-step deviation [m] of the look-ahead point from ``p + dt u``.

    Under the Euler step of eq. (1) the point moves by ``v e dt + l (e(theta +
    omega dt) - e(theta))``, which differs from ``dt (v e + l omega e_perp)`` by
    at most ``l (omega dt)^2 / 2``.
    """
    return 0.5 * lookahead * (omega_max * dt) ** 2


def resolve_buffer(safety_buffer: float, process_noise: float, gamma: float, dt: float,
                   sigmas: float = 3.0, step_error: float = 0.0) -> float:
    """The CBF buffer in force [m]: ``safety_buffer`` when >= 0, else :func:`barrier_buffer`."""
    if safety_buffer >= 0.0:
        return float(safety_buffer)
    return barrier_buffer(process_noise, gamma, dt, sigmas, step_error)


def relative_neighborhood(p_i, p_j, candidate) -> np.ndarray:
    """Edges of the relative neighbourhood graph (RNG) from robot ``i`` to its neighbours.

    Edge ``i-j`` is in the RNG of the candidate edges unless a witness ``k``
    (another candidate) is closer to both ends than they are to each other:
    ``max(||p_k - p_i||, ||p_k - p_j||) < ||p_j - p_i||``.  The RNG contains the
    Euclidean minimum spanning tree of the candidate graph, so it is connected
    whenever that graph is; and robot ``j`` reaches the same verdict from its
    own neighbours, because a witness is within ``||p_j - p_i||`` of both ends.
    :func:`relative_neighborhood_edges` with one robot.

    Parameters
    ----------
    p_i : array_like, shape (2,)
        This robot's point [m].
    p_j : array_like, shape (K, 2)
        Neighbours' points [m].
    candidate : array_like of bool, shape (K,)
        Edges to choose from (those inside the connectivity safe set).

    Returns
    -------
    numpy.ndarray of bool, shape (K,)
        ``True`` for the candidate edges in the RNG.
    """
    p_j = np.asarray(p_j, float).reshape(-1, 2)
    return relative_neighborhood_edges(np.asarray(p_i, float).reshape(1, 2),
                                       np.zeros(len(p_j), np.intp), p_j, candidate)


#: Candidates nearest the robot that :func:`relative_neighborhood_edges` tests first.
_RNG_NEAR = 3
#: Pairs up to which :func:`relative_neighborhood_edges` tests them all at once.
_RNG_ONE_PASS = 1024


def _witnessed(j, k_lo, k_hi, base, d_i, qx, qy) -> np.ndarray:
    """Whether edge ``j`` has a witness among its robot's candidates of rank
    ``k_lo[j] <= r < k_hi[j]`` (candidates sorted nearest first, ``base`` the
    robot's first): a candidate nearer the robot and nearer ``j`` than ``d_i[j]``."""
    count = k_hi - k_lo
    total = int(count.sum())
    out = np.zeros(len(j), bool)
    if not total:
        return out
    first = np.cumsum(count) - count
    k = np.repeat(base + k_lo - first, count) + np.arange(total)
    jj = np.repeat(j, count)
    d_j = d_i[jj]
    dx, dy = qx[jj] - qx[k], qy[jj] - qy[k]
    s2, d2 = dx * dx + dy * dy, d_j * d_j
    tiny = d2 < 1e-200        # squares lose their precision to underflow
    closer = (s2 < d2 * (1.0 - 1e-14)) & ~tiny
    tie = ~closer & ((s2 <= d2 * (1.0 + 1e-14)) | tiny)
    if tie.any():
        t = np.flatnonzero(tie)
        closer[t] = np.hypot(dx[t], dy[t]) < d_j[t]
    witness = closer & (d_i[k] < d_j)
    has = count > 0
    out[has] = np.logical_or.reduceat(witness, first[has])
    return out


#: Candidates up to which one robot's edges are tested as one dense square (_rng_one).
_RNG_DENSE = 48


def _rng_one(p, q) -> np.ndarray:
    """:func:`relative_neighborhood_edges` of one robot at ``p`` (2,) over its
    candidates ``q`` (M, 2): every ordered pair at once, in an (M, M) square.

    The same values and tests as :func:`_witnessed` (whose pairs are the square's
    entries below the diagonal, in the nearest-first order): differences,
    squares and their comparisons, elementwise, and :func:`numpy.hypot` near a tie.
    """
    qx, qy = q[:, 0], q[:, 1]
    d_i = np.hypot(qx - p[0], qy - p[1])
    m = len(d_i)
    order = np.argsort(d_i, kind='stable')          # nearest first, ties in edge order
    d_i, qx, qy = d_i[order], qx[order], qy[order]
    dx = qx[:, None] - qx                           # [j, k]: q_j - q_k
    dy = qy[:, None] - qy
    d_j = d_i[:, None]
    s2, d2 = dx * dx + dy * dy, d_j * d_j
    tiny = d2 < 1e-200        # squares lose their precision to underflow
    closer = (s2 < d2 * (1.0 - 1e-14)) & ~tiny
    # A witness k is nearer the robot than j: before j in this order.
    before = _lower(m)
    tie = before & ~closer & ((s2 <= d2 * (1.0 + 1e-14)) | tiny)
    if tie.any():
        closer[tie] = np.hypot(dx[tie], dy[tie]) < np.broadcast_to(d_j, (m, m))[tie]
    witness = closer & before & (d_i < d_j)
    out = np.empty(m, bool)
    out[order] = ~np.logical_or.reduce(witness, axis=1)
    return out


_LOWER = {}


def _lower(m: int) -> np.ndarray:
    """(m, m) bool: True below the diagonal ([j, k] with k < j), read-only, cached."""
    got = _LOWER.get(m)
    if got is None:
        got = _LOWER[m] = np.tri(m, m, -1, bool)
        got.flags.writeable = False
    return got


def relative_neighborhood_edges(p_i, owner, p_j, candidate) -> np.ndarray:
    """:func:`relative_neighborhood` of every robot of a batch, over an edge list.

    Comparisons of distances only (no sums), so a robot's verdicts do not
    depend on the batch.  A witness ``k`` of edge ``j`` is nearer to robot
    ``i`` (``d_ik < d_ij``), so with each robot's candidates sorted by ``d_ij``
    only the pairs with ``k`` before ``j`` are enumerated (``M (M - 1) / 2`` for
    ``M`` candidates).  ``||p_k - p_j|| < d_ij`` is decided on the squared
    distance where that is unambiguous, and with :func:`numpy.hypot`, as
    :func:`relative_neighborhood` computes it, within 1e-14 of a tie.

    Parameters
    ----------
    p_i : array_like, shape (n, 2)
        The robots' points [m].
    owner : array_like of int, shape (E,)
        Robot (batch index) of each edge.
    p_j : array_like, shape (E, 2)
        The neighbours' points [m].
    candidate : array_like of bool, shape (E,)
        Edges to choose from.

    Returns
    -------
    numpy.ndarray of bool, shape (E,)
        ``True`` for the candidate edges in their robot's RNG.
    """
    p_i = np.asarray(p_i, float).reshape(-1, 2)
    owner = np.asarray(owner, np.intp).reshape(-1)
    p_j = np.asarray(p_j, float).reshape(-1, 2)
    idx = np.flatnonzero(np.asarray(candidate, bool).reshape(-1))
    keep = np.zeros(len(p_j), bool)
    if not len(idx):
        return keep
    if len(p_i) == 1 and len(idx) <= _RNG_DENSE:
        keep[idx] = _rng_one(p_i[0], p_j[idx])
        return keep
    o, q = owner[idx], p_j[idx]
    p = p_i[o]
    d_i = np.hypot(q[:, 0] - p[:, 0], q[:, 1] - p[:, 1])
    # Each robot's candidates nearest first (stable: ties in edge order).
    order = np.lexsort((d_i, o))
    o, d_i, idx = o[order], d_i[order], idx[order]
    qx, qy = q[order, 0], q[order, 1]
    start = np.concatenate(([0], np.cumsum(np.bincount(o, minlength=len(p_i)))))
    rank = np.arange(len(idx)) - start[o]
    if np.add.reduce(rank) <= _RNG_ONE_PASS:
        # Few pairs: every one in one pass costs less than two passes.
        keep[idx] = ~_witnessed(np.arange(len(idx)), np.zeros(len(idx), np.intp), rank,
                                start[o], d_i, qx, qy)
        return keep
    # A long edge of a packed team almost always has a witness among the robot's few
    # nearest candidates: test those first, and the rest only for the edges left.
    near = np.minimum(rank, _RNG_NEAR)
    seen = _witnessed(np.arange(len(idx)), np.zeros(len(idx), np.intp), near, start[o],
                      d_i, qx, qy)
    rest = np.flatnonzero(~seen & (rank > _RNG_NEAR))
    if len(rest):
        seen[rest] = _witnessed(rest, np.full(len(rest), _RNG_NEAR), rank[rest],
                                start[o[rest]], d_i, qx, qy)
    keep[idx] = ~seen
    return keep


def unseen_speed_cap(ranges, d_min: float, gain: float, v_other: float) -> float:
    """Largest safe speed [m/s] near detected robots of which nothing but a range is known.

    A detected robot whose agent has never published a belief (its process died before
    its first one, its beliefs never reach this one) has no position to keep clear of,
    only a measured range ``r`` between the robots' centres.  Without a bearing any
    motion may close it, at up to this robot's speed ``v`` plus the other's ``v_other``:
    ``dr/dt >= -(v + v_other)``.  The barrier ``h = r - d_min`` then decays no faster
    than ``dh/dt >= -gain h`` (and in discrete time ``h_{k+1} >= (1 - gain dt) h_k``)
    whenever

        v <= max(0, gain (r - d_min) - v_other)

    for every such robot.  The robot may still turn on the spot (the centre stays put).

    Parameters
    ----------
    ranges : iterable of float or None
        Measured centre-to-centre range of each such robot [m]; None where the sensor
        gave no range, which caps the speed at 0 (the robot may be anywhere within the
        sensing range).
    d_min : float
        Range the barrier keeps [m].
    gain : float
        Class-K gain of the barrier [1/s].
    v_other : float
        Largest speed of the other robot [m/s].

    Returns
    -------
    float
        The cap (``inf`` when ``ranges`` is empty; 0 when a range is None, not finite
        or within ``d_min + v_other / gain``).
    """
    cap = math.inf
    for r in ranges:
        if r is None or not math.isfinite(r):
            return 0.0
        cap = min(cap, max(0.0, gain * (float(r) - d_min) - v_other))
    return cap
