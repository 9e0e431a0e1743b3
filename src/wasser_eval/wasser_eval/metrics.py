"""Evaluation metrics over recorded multi-robot trajectories (Sec. V).

All functions are pure and vectorised with numpy. Positions ``P`` are true
(ground-truth) planar positions [m] of shape ``(T, N, 2)`` for ``T`` steps of
``N`` robots, or ``(N, 2)`` for a single step; any leading batch shape
``(..., N, 2)`` works and per-step results then have shape ``(...)``.

Pairs are unordered unless said otherwise. The sensing graph is the one of
Sec. III-B: ``a_ij = 1`` iff ``||p_i - p_j|| <= R_s`` and ``a_ii = 0``.
"""

from typing import NamedTuple

import numpy as np

from wasser_agent.packing import hex_packing_radius  # noqa: F401  (re-exported)


def _positions(P):
    P = np.asarray(P, dtype=float)
    if P.ndim < 2 or P.shape[-1] != 2:
        raise ValueError(f'P must have shape (..., N, 2), got {P.shape}')
    return P


def _upper(n):
    """Boolean (n, n) mask of the pairs i < j."""
    return np.triu(np.ones((n, n), dtype=bool), k=1)


def pairwise_distances(P):
    """Euclidean distances between all robots.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].

    Returns
    -------
    ndarray, shape (..., N, N)
        ``D[..., i, j] = ||p_i - p_j||`` [m]; zero diagonal.
    """
    P = np.ascontiguousarray(_positions(P), dtype=float)
    key = (P.shape, hash(P.tobytes()))
    if _DISTANCES[0] == key:
        # Scoring a run asks for the same (T, N, N) distances a dozen times.
        return _DISTANCES[1].copy()
    x, y = P[..., 0], P[..., 1]
    dx = x[..., :, None] - x[..., None, :]
    dy = y[..., :, None] - y[..., None, :]
    D = np.sqrt(dx * dx + dy * dy)
    _DISTANCES[:] = [key, D]
    return D.copy()


#: The last call's (key, distances) of :func:`pairwise_distances`.
_DISTANCES = [None, None]


def adjacency(P, R_s):
    """Sensing-graph adjacency matrix of Sec. III-B.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].
    R_s : float
        Sensing range [m].

    Returns
    -------
    ndarray of bool, shape (..., N, N)
        ``a_ij = ||p_i - p_j|| <= R_s`` for ``i != j``, ``a_ii = False``.
    """
    D = pairwise_distances(P)
    A = D <= R_s
    n = D.shape[-1]
    A[..., np.arange(n), np.arange(n)] = False
    return A


def hcost(P, R_s):
    """Total displacement energy Hcost, eq. (22).

    ``V_R = sum_i sum_{j in N_i} a_ij ||p_j - p_i||``, summed over ordered
    pairs exactly as written, so each neighbouring pair counts twice.

    Because only neighbours within ``R_s`` contribute, a team that splits
    into distant clusters scores *lower* than a connected one; use
    :func:`disagreement_all_pairs` or :func:`disagreement_v` alongside it.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].
    R_s : float
        Sensing range [m].

    Returns
    -------
    ndarray, shape (...)
        ``V_R`` per step [m].
    """
    D = pairwise_distances(P)
    return np.sum(np.where(adjacency(P, R_s), D, 0.0), axis=(-2, -1))


def formation_error(P, d_des, R_s):
    """Total formation error energy V_F (Sec. V-B).

    ``V_F = sum_i sum_j a_ij | ||p_j - p_i|| - d_ij^des |`` over ordered
    pairs (each neighbouring pair counts twice, as for eq. (22)).

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].
    d_des : float or array_like, shape (N, N)
        Desired inter-robot distances ``d_ij^des`` [m]; symmetric. Pass
        ``R_s = np.inf`` to score every pair, not only current neighbours.
    R_s : float
        Sensing range [m] defining ``a_ij``.

    Returns
    -------
    ndarray, shape (...)
        ``V_F`` per step [m].
    """
    D = pairwise_distances(P)
    E = np.abs(D - np.asarray(d_des, dtype=float))
    return np.sum(np.where(adjacency(P, R_s), E, 0.0), axis=(-2, -1))


def disagreement_all_pairs(P):
    """Hcost over all ordered pairs, without the sensing-range restriction.

    ``sum_i sum_{j != i} ||p_j - p_i||``. Unlike :func:`hcost` it cannot be
    lowered by splitting the team into out-of-range clusters.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].

    Returns
    -------
    ndarray, shape (...)
        Sum of distances over ordered pairs [m].
    """
    return np.sum(pairwise_distances(P), axis=(-2, -1))


def disagreement_v(P, center=None):
    """Lyapunov disagreement of Theorem 1, ``V = 1/2 sum_i ||p_i - p_avg||^2``.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].
    center : array_like, shape (2,) or (..., 2), optional
        Point to measure from [m]. Defaults to the current centroid of each
        step. Theorem 1 uses the initial mean ``m_avg`` (invariant under the
        nominal law (5)); with the CBF-QP or unicycle mapping it drifts, and
        the current centroid gives the pure disagreement.

    Returns
    -------
    ndarray, shape (...)
        ``V`` per step [m^2].
    """
    P = _positions(P)
    if center is None:
        c = P.mean(axis=-2, keepdims=True)
    else:
        c = np.asarray(center, dtype=float)[..., None, :]
    return 0.5 * np.sum((P - c) ** 2, axis=(-2, -1))


def laplacian(A):
    """Graph Laplacian ``L = diag(A 1) - A`` (Sec. III-B).

    Parameters
    ----------
    A : array_like, shape (..., N, N)
        Symmetric adjacency (bool) or non-negative weight matrix; its
        diagonal is ignored.

    Returns
    -------
    ndarray, shape (..., N, N)
        ``l_ii = sum_{j != i} a_ij``, ``l_ij = -a_ij``.
    """
    A = np.array(A, dtype=float)
    n = A.shape[-1]
    A[..., np.arange(n), np.arange(n)] = 0.0
    L = -A
    L[..., np.arange(n), np.arange(n)] = A.sum(axis=-1)
    return L


def lambda2(L):
    """Second-smallest eigenvalue of a symmetric Laplacian.

    Parameters
    ----------
    L : array_like, shape (..., N, N)
        Symmetric Laplacian(s).

    Returns
    -------
    ndarray, shape (...)
        ``lambda_2(L)``; zero iff the graph is disconnected, NaN if ``N < 2``.
    """
    L = np.asarray(L, dtype=float)
    if L.shape[-1] < 2:
        return np.full(L.shape[:-2], np.nan)
    return np.linalg.eigvalsh(L)[..., 1]


def algebraic_connectivity(P, R_s):
    """Algebraic connectivity ``lambda_2(L)`` of the sensing graph per step.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].
    R_s : float
        Sensing range [m].

    Returns
    -------
    ndarray, shape (...)
        ``lambda_2`` of the unweighted Laplacian (dimensionless).
    """
    return lambda2(laplacian(adjacency(P, R_s)))


def relative_connectivity(P, R_s):
    """Change of algebraic connectivity from the initial graph (Fig. 7b).

    Parameters
    ----------
    P : array_like, shape (T, N, 2)
        Position trajectory [m].
    R_s : float
        Sensing range [m].

    Returns
    -------
    ndarray, shape (T,)
        ``lambda_2(t) - lambda_2(0)``.
    """
    lam = algebraic_connectivity(P, R_s)
    return lam - lam[0]


def n_components(A):
    """Number of connected components of an undirected graph, per step.

    Exact: a breadth-first labelling of each step's graph
    (:func:`scipy.sparse.csgraph.connected_components`), linear in its edges; the
    boolean matrix squaring it replaces cost N^3 log N per step.

    Parameters
    ----------
    A : array_like of bool, shape (..., N, N)
        Symmetric adjacency matrix.

    Returns
    -------
    ndarray of int, shape (...)
        Component count (1 means connected).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    A = np.asarray(A) != 0
    n = A.shape[-1]
    flat = A.reshape(-1, n, n)
    steps = len(flat)
    if not steps or not n:
        return np.zeros(A.shape[:-2], int)
    # All steps as one block-diagonal graph (node t n + i): one labelling call.
    t, i, j = np.nonzero(flat)
    graph = coo_matrix((np.ones(len(t), bool), (t * n + i, t * n + j)),
                       shape=(steps * n, steps * n)).tocsr()
    _, labels = connected_components(graph, directed=False)
    # A component lies within one step: count each at its step.
    first_node = np.unique(labels, return_index=True)[1]
    return np.bincount(first_node // n, minlength=steps).reshape(A.shape[:-2])[()]


def ever_disconnected(A):
    """Whether the graph has more than one component at any step.

    Parameters
    ----------
    A : array_like of bool, shape (..., N, N)
        Adjacency matrices, e.g. ``adjacency(P, R_s)``.

    Returns
    -------
    bool
    """
    return bool(np.any(n_components(A) > 1))


class MinDistance(NamedTuple):
    """Minimum inter-robot distance: per step ``(...)`` and overall [m]."""

    per_step: np.ndarray
    overall: float


def min_pair_distance(P):
    """Smallest true inter-robot distance.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].

    Returns
    -------
    MinDistance
        ``per_step`` of shape ``(...)`` and the ``overall`` minimum [m];
        ``inf`` when ``N < 2``.
    """
    D = pairwise_distances(P)
    n = D.shape[-1]
    if n < 2:
        per = np.full(D.shape[:-2], np.inf)
    else:
        per = np.min(D[..., _upper(n)], axis=-1)
    return MinDistance(per, float(np.min(per)) if per.size else np.inf)


class CollisionCount(NamedTuple):
    """Collision counts: (step, pair) events and distinct colliding pairs."""

    events: int
    pairs: int


def collisions(P, d_collision):
    """Count collisions, ``||p_i - p_j|| < d_collision`` on true positions.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        Positions [m].
    d_collision : float
        Collision distance [m] (e.g. twice the robot radius).

    Returns
    -------
    CollisionCount
        ``events``: number of (step, unordered pair) with distance below
        ``d_collision``; ``pairs``: number of distinct unordered pairs that
        collide at least once.
    """
    D = pairwise_distances(P)
    n = D.shape[-1]
    hit = (D < d_collision) & _upper(n)
    hit = hit.reshape(-1, n, n)
    return CollisionCount(int(hit.sum()), int(np.any(hit, axis=0).sum()))


def chance_violation_rate(P, R_s, d_th):
    """Empirical violation rate of the chance constraint, eq. (7).

    Fraction of (step, neighbouring unordered pair) samples with
    ``||p_i - p_j|| < d_ij^th``, neighbours being ``a_ij = 1`` at that step.
    Eq. (7) asks this to be at most ``epsilon``.

    Parameters
    ----------
    P : array_like, shape (..., N, 2)
        True positions [m].
    R_s : float
        Sensing range [m].
    d_th : float or array_like, shape (N, N)
        Safety threshold ``d_ij^th`` [m].

    Returns
    -------
    float
        Violation rate in [0, 1]; NaN if there is no neighbouring pair.
    """
    D = pairwise_distances(P)
    nb = adjacency(P, R_s) & _upper(D.shape[-1])
    n_nb = int(nb.sum())
    if n_nb == 0:
        return float('nan')
    return float(np.sum(nb & (D < np.asarray(d_th, dtype=float)))) / n_nb


class Settling(NamedTuple):
    """Steady-state value and settling time [s] (NaN if it never settles)."""

    steady: float
    time: float


def settling_time(signal, dt, rel_tol=0.05, abs_tol=0.0, tail_frac=0.1):
    """Steady-state value and settling time of a scalar signal.

    The steady value ``s_inf`` is the mean of the last ``tail_frac`` of the
    samples. The band half-width is
    ``max(rel_tol * |s(0) - s_inf|, abs_tol)``, and the settling time is the
    first sample time ``k dt`` after which the signal never leaves
    ``s_inf +/- band`` again.

    Parameters
    ----------
    signal : array_like, shape (T,)
        Samples, the first at ``t = 0``.
    dt : float
        Sampling period [s].
    rel_tol : float, optional
        Band relative to the total change ``|s(0) - s_inf|``.
    abs_tol : float, optional
        Absolute floor on the band, in the signal's units; use it when the
        signal barely changes or settles into noise.
    tail_frac : float, optional
        Fraction of the samples averaged for ``s_inf``.

    Returns
    -------
    Settling
        ``steady`` (signal units) and ``time`` [s]; ``time`` is NaN if the
        last sample is outside the band.
    """
    s = np.asarray(signal, dtype=float).reshape(-1)
    if s.size == 0:
        raise ValueError('signal is empty')
    n_tail = max(1, int(np.ceil(tail_frac * s.size)))
    steady = float(np.mean(s[-n_tail:]))
    band = max(rel_tol * abs(s[0] - steady), abs_tol)
    outside = np.abs(s - steady) > band
    if outside[-1]:
        return Settling(steady, float('nan'))
    idx = np.flatnonzero(outside)
    k = 0 if idx.size == 0 else int(idx[-1]) + 1
    return Settling(steady, k * dt)


def convergence_rate(V, dt, floor_frac=0.01, floor=None, tail_frac=0.1):
    """Empirical exponential decay rate of a Lyapunov signal, cf. eq. (17).

    Fits ``log V(t) = a - r t`` by least squares over the decaying part,
    from ``t = 0`` up to the first sample where ``V`` falls to
    ``max(floor_frac * V(0), floor)``; the noise floor would otherwise
    flatten the slope.

    Parameters
    ----------
    V : array_like, shape (T,)
        Positive decaying signal, e.g. :func:`disagreement_v` [m^2].
    dt : float
        Sampling period [s].
    floor_frac : float, optional
        End of the fit window relative to ``V(0)``.
    floor : float, optional
        Absolute end of the fit window (signal units). Default: twice the
        mean of the last ``tail_frac`` of the samples (the steady floor);
        ``0`` disables it.
    tail_frac : float, optional
        Fraction of samples averaged for the default ``floor``.

    Returns
    -------
    float
        Rate ``r`` [1/s] (positive for decay); NaN if fewer than 3 usable
        samples.
    """
    V = np.asarray(V, dtype=float).reshape(-1)
    if V.size < 3 or not V[0] > 0.0:
        return float('nan')
    if floor is None:
        n_tail = max(1, int(np.ceil(tail_frac * V.size)))
        floor = 2.0 * float(np.mean(V[-n_tail:]))
    stop = max(floor_frac * V[0], floor)
    below = np.flatnonzero(V <= stop)
    end = V.size if below.size == 0 else int(below[0]) + 1
    v = V[:end]
    t = dt * np.arange(end)
    ok = v > 0.0
    if np.count_nonzero(ok) < 3:
        return float('nan')
    slope = np.polyfit(t[ok], np.log(v[ok]), 1)[0]
    return float(-slope)


def convergence_rate_bound(lambda2_L, delta):
    """Theorem 1's lower bound on the consensus rate, ``lambda_2(L)/(1 + delta)``.

    Parameters
    ----------
    lambda2_L : float
        Algebraic connectivity of the static distance-weighted Laplacian
        [1/s]. The weights (3) are in 1/m; the laws (2)/(5) carry an implicit
        gain of 1 m/s, so ``lambda_2`` reads directly as a rate.
    delta : float
        Covariance perturbation bound, ``>= 0`` (see :func:`theorem1_bound`).

    Returns
    -------
    float
        Rate bound [1/s] of eq. (17).
    """
    return float(lambda2_L) / (1.0 + float(delta))


class RateBound(NamedTuple):
    """Ingredients and value of Theorem 1's rate bound."""

    lambda2_L: float
    delta: float
    rate: float


def theorem1_bound(m0, d_th, R_s, c_max, c_min=0.0, gain=1.0):
    """Compute ``lambda_2(L)``, ``delta`` and the bound of Theorem 1 at t = 0.

    The paper leaves ``L`` and ``delta`` loosely defined; this helper makes
    the following concrete, checkable choice.

    * ``L`` is the *static distance-weighted Laplacian*: the Laplacian of the
      initial sensing graph (``||m_i - m_j|| <= R_s``) with the Euclidean
      weights of eq. (3), ``w_ij = 1 / (||m_i(0) - m_j(0)|| - d_th)``.
    * ``delta`` bounds how much the covariances can shrink the Wasserstein
      weights (6) below those. By eq. (14), ``d <= W_2 <= sqrt(d^2 + c_delta)``
      with ``d = ||m_i - m_j||``; under Assumption 1 in 2-D the Bures term of
      eq. (4) is at most ``tr C_i + tr C_j - 2 tr((.)^{1/2})
      <= 4 c_max - 4 c_min =: c_delta`` (the eigenvalues of
      ``C_j^{1/2} C_i C_j^{1/2}`` are at least ``c_min^2``). Hence on every
      edge ``w_ij^W >= w_ij / (1 + delta_ij)`` with
      ``1 + delta_ij = (sqrt(d^2 + c_delta) - d_th) / (d - d_th)``, and
      ``delta = max_ij delta_ij``. Then ``L_W - L / (1 + delta)`` is a
      Laplacian with non-negative weights, so
      ``lambda_2(L_W) >= lambda_2(L) / (1 + delta)``, which is eq. (16) at
      ``t = 0``.

    The bound so obtained holds for the initial graph only; it is what the
    measured :func:`convergence_rate` of :func:`disagreement_v` is compared
    against. Note that eq. (15) would give ``2 lambda_2`` for ``V``; eq. (17)
    as printed, used here, is the more conservative.

    Parameters
    ----------
    m0 : array_like, shape (N, 2)
        Initial mean positions ``m_i(0)`` [m].
    d_th : float or array_like, shape (N, N)
        Threshold ``d_ij^th`` of eqs. (3)/(6) [m].
    R_s : float
        Sensing range [m].
    c_max : float
        Upper eigenvalue bound of Assumption 1 [m^2]; 0 gives ``delta = 0``
        (the Euclidean controller).
    c_min : float, optional
        Lower eigenvalue bound of Assumption 1 [m^2]; 0 is the safe default.
    gain : float, optional
        Gain [m/s] multiplying the consensus law (5), if the controller
        scales it; ``lambda2_L`` is scaled by it.

    Returns
    -------
    RateBound
        ``lambda2_L`` [1/s], ``delta`` (dimensionless) and ``rate`` [1/s].

    Raises
    ------
    ValueError
        If some initial edge has ``||m_i - m_j|| <= d_th`` (weight undefined).
    """
    m0 = _positions(m0)
    if m0.ndim != 2:
        raise ValueError('m0 must have shape (N, 2)')
    D = pairwise_distances(m0)
    A = adjacency(m0, R_s)
    d_th = np.broadcast_to(np.asarray(d_th, dtype=float), D.shape)
    gap = D - d_th
    if np.any(A & (gap <= 0.0)):
        raise ValueError('an initial edge has ||m_i - m_j|| <= d_th')
    W = np.where(A, 1.0 / np.where(A, gap, 1.0), 0.0)
    lam = float(gain) * float(lambda2(laplacian(W)))
    c_delta = 4.0 * max(float(c_max) - float(c_min), 0.0)
    ratio = (np.sqrt(D ** 2 + c_delta) - d_th) / np.where(A, gap, 1.0)
    delta = float(np.max(ratio[A]) - 1.0) if np.any(A) else 0.0
    return RateBound(lam, delta, convergence_rate_bound(lam, delta))


def path_length(P):
    """Total path length of the team [m]: ``sum_i sum_k ||p_i(k+1) - p_i(k)||``.

    Parameters
    ----------
    P : array_like, shape (T, N, 2)
        Positions [m]; NaN steps are skipped.

    Returns
    -------
    float
        Summed over robots and steps [m].
    """
    P = _positions(P)
    step = np.linalg.norm(np.diff(P, axis=0), axis=-1)
    return float(np.nansum(step))


def commanded_path_length(u, dt):
    """Control effort as a distance [m]: ``sum_i sum_k ||u_i(k)|| dt``.

    The path the filtered commands ask for, free of the process noise that the
    true path (:func:`path_length`) adds at every step even to a robot at rest.

    Parameters
    ----------
    u : array_like, shape (T, N, 2)
        Applied planar velocities [m/s]; NaN steps are skipped.
    dt : float
        Step [s].
    """
    u = np.asarray(u, float)
    return float(np.nansum(np.linalg.norm(u, axis=-1)) * dt)


def recovery_steps_per_robot(recovery):
    """Steps on which each robot's filter recovered a negative barrier, shape (N,).

    Parameters
    ----------
    recovery : array_like of bool, shape (T, N)
        Per step and robot: the filter was in recovery.
    """
    return np.asarray(recovery, bool).sum(axis=0)
