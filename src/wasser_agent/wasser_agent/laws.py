"""Nominal coordination laws for single-integrator means ``dm_i/dt = u_i``.

Three controllers are compared in the paper:

``'wasserstein'``
    Proposed law; pairwise distance is the 2-Wasserstein distance between the
    Gaussian beliefs, eqs. (4)-(6) and (20)-(21).
``'distance'``
    Distance-based baseline [9], [19]; Euclidean distance between the EKF
    means, eqs. (2)-(3) and (20)-(21) with ``||m_i - m_j||``.
``'gps'``
    GPS-based baseline [24]; raw position fixes are taken as exact. The caller
    passes the fixes as ``m_i``/``m_j``; rendezvous uses the unweighted
    Laplacian, formation the Euclidean law of eqs. (20)-(21).

and three tasks: ``'rendezvous'`` (Sec. IV-A), ``'formation'`` (Sec. IV-C,
circle formation of Sec. V-B) and ``'target'`` (rendezvous plus attraction to
a common target, Sec. V-C).

Every caller goes through :func:`nominal_control`; the output ``u`` (m/s) is
the nominal input that the CBF-QP (11) then filters. Everything is vectorised
over the ``K`` neighbours of one robot.
"""
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from .gaussian import w2

__all__ = [
    'CONTROLLERS', 'TASKS', 'LawGains', 'LawResult', 'guarded_weights',
    'pair_distances', 'rendezvous_term', 'formation_term', 'target_attraction',
    'circle_distances', 'circle_positions', 'nominal_control',
]

CONTROLLERS = ('wasserstein', 'distance', 'gps')
TASKS = ('rendezvous', 'formation', 'target')

#: Default smallest admissible weight denominator ``dist - d_th`` (m). Below it
#: the weight saturates at ``1 / DEFAULT_WEIGHT_FLOOR = 1000`` 1/m.
DEFAULT_WEIGHT_FLOOR = 1e-3


@dataclass(frozen=True)
class LawGains:
    """Gains and numerical guards of the nominal laws.

    Attributes
    ----------
    k_consensus : float
        Gain multiplying the consensus/formation sum (dimensionless; the paper
        uses 1).
    k_target : float
        Attraction gain towards the target (1/s), task ``'target'``.
    target_speed_cap : float
        Maximum magnitude of the attraction term ``k_target (target - m_i)``
        (m/s); far from the target the pull is constant-speed so it does not
        swamp the consensus term that keeps the team together.
    weight_floor : float
        Smallest weight denominator ``dist - d_th`` (m) used in eqs. (3), (6),
        (21); closer pairs get the saturated weight ``w_max``.
    w_max : float or None
        Saturated weight (1/m); ``None`` means ``1 / weight_floor``.
    distance_floor : float
        Lower bound (m) on the distance that divides ``m_i - m_j`` in
        eq. (20), so coincident means give a zero, not NaN, direction.
    """

    k_consensus: float = 1.0
    k_target: float = 1.0
    target_speed_cap: float = 0.1
    weight_floor: float = DEFAULT_WEIGHT_FLOOR
    w_max: Optional[float] = None
    distance_floor: float = 1e-6

    def __post_init__(self):
        for name in ('k_consensus', 'k_target', 'target_speed_cap'):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)!r}')
        for name in ('weight_floor', 'distance_floor'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        if self.w_max is not None and not self.w_max > 0.0:
            raise ValueError(f'w_max must be > 0 or None, got {self.w_max!r}')


class LawResult(NamedTuple):
    """Output of :func:`nominal_control`.

    Attributes
    ----------
    u : numpy.ndarray, shape (2,)
        Nominal planar velocity (m/s).
    weights : numpy.ndarray, shape (K,)
        Weight used for each neighbour (1/m; 1 for the GPS rendezvous law).
    distances : numpy.ndarray, shape (K,)
        Pairwise distance used for each neighbour (m): ``W2`` for
        ``'wasserstein'``, ``||m_i - m_j||`` otherwise.
    n_saturated : int
        Number of neighbours whose weight hit ``w_max``.
    """

    u: np.ndarray
    weights: np.ndarray
    distances: np.ndarray
    n_saturated: int


def guarded_weights(dist, d_th, floor=DEFAULT_WEIGHT_FLOOR, w_max=None):
    """Connectivity weights ``w = 1 / (dist - d_th)`` of eqs. (3), (6), (21).

    The raw weight is singular at ``dist == d_th`` and negative below it,
    which noisy estimates reach easily (Sec. IV-A1). Whenever the denominator
    is below ``floor`` (or the raw weight would exceed ``w_max``) the weight
    saturates at ``w_max`` instead, keeping it finite and positive.

    Parameters
    ----------
    dist : array_like, shape (K,)
        Pairwise distances (m), Euclidean or Wasserstein.
    d_th : float or array_like, shape (K,)
        Threshold distances ``d_ij^th`` (m).
    floor : float, optional
        Smallest admissible denominator (m), default 1e-3 m.
    w_max : float, optional
        Saturated weight (1/m); default ``1 / floor``. A value below
        ``1 / floor`` raises the effective floor to ``1 / w_max``.

    Returns
    -------
    weights : numpy.ndarray, shape (K,)
        Weights in 1/m, in ``(0, w_max]``.
    n_saturated : int
        Number of saturated weights.
    """
    if not floor > 0.0:
        raise ValueError(f'floor must be > 0, got {floor!r}')
    if w_max is None:
        w_max = 1.0 / floor
    elif not w_max > 0.0:
        raise ValueError(f'w_max must be > 0, got {w_max!r}')
    denom = np.asarray(dist, dtype=float) - np.asarray(d_th, dtype=float)
    saturated = denom < max(floor, 1.0 / w_max)
    weights = np.where(saturated, w_max, 1.0 / np.where(saturated, 1.0, denom))
    return weights, int(np.count_nonzero(saturated))


def pair_distances(controller, m_i, C_i, m_j, C_j):
    """Distance from robot ``i`` to each neighbour as seen by ``controller``.

    Parameters
    ----------
    controller : str
        One of :data:`CONTROLLERS`.
    m_i : array_like, shape (2,)
        Own mean (or raw fix for ``'gps'``), m.
    C_i : array_like, shape (2, 2) or None
        Own covariance (m^2); only used by ``'wasserstein'``.
    m_j : array_like, shape (K, 2)
        Neighbour means/fixes, m.
    C_j : array_like, shape (K, 2, 2) or None
        Neighbour covariances (m^2); only used by ``'wasserstein'``.

    Returns
    -------
    numpy.ndarray, shape (K,)
        ``W2`` of eq. (4) for ``'wasserstein'``, ``||m_i - m_j||`` otherwise (m).
    """
    _check_name('controller', controller, CONTROLLERS)
    m_i = np.asarray(m_i, dtype=float)
    m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
    if controller == 'wasserstein':
        if C_i is None or C_j is None:
            raise ValueError("controller 'wasserstein' needs C_i and C_j")
        C_j = np.asarray(C_j, dtype=float).reshape(-1, 2, 2)
        return w2(m_i, C_i, m_j, C_j)
    return np.linalg.norm(m_i - m_j, axis=-1)


def rendezvous_term(m_i, m_j, weights):
    """Weighted consensus sum ``-sum_j w_ij (m_i - m_j)``, eqs. (2) and (5).

    Parameters
    ----------
    m_i : array_like, shape (2,)
        Own mean, m.
    m_j : array_like, shape (K, 2)
        Neighbour means, m.
    weights : array_like, shape (K,)
        Weights ``w_ij`` (1/s per unit of the caller's gain).

    Returns
    -------
    numpy.ndarray, shape (2,)
        Velocity (m/s for unit gain); zero when ``K == 0``.
    """
    diff = np.asarray(m_i, dtype=float) - np.asarray(m_j, dtype=float).reshape(-1, 2)
    return -(np.asarray(weights, dtype=float) @ diff)


def formation_term(m_i, m_j, dist, d_des, weights, distance_floor=1e-6):
    """Distance-based formation sum of eq. (20).

    ``-sum_j w_ij (D_ij - d_des_ij) (m_i - m_j) / D_ij`` where ``D_ij`` is
    ``W2`` (Wasserstein law) or ``||m_i - m_j||`` (baselines).

    Parameters
    ----------
    m_i : array_like, shape (2,)
        Own mean, m.
    m_j : array_like, shape (K, 2)
        Neighbour means, m.
    dist : array_like, shape (K,)
        ``D_ij`` (m).
    d_des : array_like, shape (K,)
        Desired distances ``d_ij^des`` (m).
    weights : array_like, shape (K,)
        Weights ``w_ij`` of eq. (21) (1/m).
    distance_floor : float, optional
        Lower bound on ``D_ij`` in the division (m); coincident means then
        contribute zero instead of NaN.

    Returns
    -------
    numpy.ndarray, shape (2,)
        Velocity (m/s for unit gain); zero when ``K == 0``.
    """
    diff = np.asarray(m_i, dtype=float) - np.asarray(m_j, dtype=float).reshape(-1, 2)
    dist = np.asarray(dist, dtype=float)
    scale = np.asarray(weights, dtype=float) * (dist - np.asarray(d_des, dtype=float))
    return -((scale / np.maximum(dist, distance_floor)) @ diff)


def target_attraction(m_i, target, k_target, speed_cap):
    """Attraction ``k_target (target - m_i)`` capped in magnitude (Sec. V-C).

    Parameters
    ----------
    m_i : array_like, shape (2,)
        Own mean, m.
    target : array_like, shape (2,)
        Common target position, m.
    k_target : float
        Gain (1/s).
    speed_cap : float
        Largest magnitude of the returned velocity (m/s); the direction is
        kept when capping.

    Returns
    -------
    numpy.ndarray, shape (2,)
        Velocity (m/s) pointing at the target.
    """
    u = k_target * (np.asarray(target, dtype=float) - np.asarray(m_i, dtype=float))
    speed = np.hypot(u[0], u[1])
    if speed > speed_cap:
        u = u * (speed_cap / speed)
    return u


def circle_positions(n, radius, centre=(0.0, 0.0)):
    """Vertices of a regular ``n``-gon: robot ``i`` at angle ``2 pi i / n``.

    Parameters
    ----------
    n : int
        Number of robots.
    radius : float
        Circle radius (m).
    centre : array_like, shape (2,), optional
        Circle centre (m).

    Returns
    -------
    numpy.ndarray, shape (n, 2)
        Positions (m).
    """
    ang = 2.0 * np.pi * np.arange(n) / n
    return np.asarray(centre, dtype=float) + radius * np.stack([np.cos(ang), np.sin(ang)], -1)


def circle_distances(n, radius):
    """Desired distances ``d_ij^des`` of the circle formation (Sec. V-B).

    ``d_ij = 2 r sin(pi |i - j| / n)``: the chord between robots ``i`` and
    ``j`` of a regular ``n``-gon of radius ``r`` (see :func:`circle_positions`).

    Parameters
    ----------
    n : int
        Number of robots.
    radius : float
        Circle radius (m).

    Returns
    -------
    numpy.ndarray, shape (n, n)
        Symmetric distances (m) with zero diagonal.
    """
    idx = np.arange(n)
    return 2.0 * radius * np.sin(np.pi * np.abs(idx[:, None] - idx[None, :]) / n)


def _check_name(kind, value, valid):
    if value not in valid:
        raise ValueError(f'unknown {kind} {value!r}; valid: {", ".join(valid)}')


def nominal_control(controller, task, m_i, C_i, m_j, C_j, *, gains=LawGains(), d_th,
                    d_des=None, target=None):
    """Nominal input ``u_i`` of robot ``i`` for any controller and task.

    ========== ============== ====================================================
    task       controller     law
    ========== ============== ====================================================
    rendezvous wasserstein    eq. (5) with weights (6) on ``W2``, eq. (4)
    rendezvous distance       eq. (2) with weights (3) on ``||m_i - m_j||``
    rendezvous gps            unweighted Laplacian ``-sum_j (z_i - z_j)`` [24]
    formation  wasserstein    eq. (20) with weights (21) on ``W2``
    formation  distance / gps eq. (20)-(21) with ``||m_i - m_j||``
    target     any            rendezvous term + :func:`target_attraction`
    ========== ============== ====================================================

    The consensus/formation sum is multiplied by ``gains.k_consensus``.

    Parameters
    ----------
    controller : str
        One of :data:`CONTROLLERS`.
    task : str
        One of :data:`TASKS`.
    m_i : array_like, shape (2,)
        Own mean (raw fix for ``'gps'``), m.
    C_i : array_like, shape (2, 2) or None
        Own covariance (m^2); needed by ``'wasserstein'`` only.
    m_j : array_like, shape (K, 2)
        Neighbour means (fixes for ``'gps'``), m. ``K`` may be 0.
    C_j : array_like, shape (K, 2, 2) or None
        Neighbour covariances (m^2); needed by ``'wasserstein'`` only.
    gains : LawGains, optional
        Gains and guards.
    d_th : float or array_like, shape (K,)
        Threshold distances ``d_ij^th`` of eqs. (3), (6), (21) (m).
    d_des : array_like, shape (K,), optional
        Desired distances to the neighbours (m); required for ``'formation'``.
    target : array_like, shape (2,), optional
        Target position (m); required for ``'target'``.

    Returns
    -------
    LawResult
        ``u`` (m/s), per-neighbour ``weights`` and ``distances``, and the
        number of saturated weights.
    """
    _check_name('controller', controller, CONTROLLERS)
    _check_name('task', task, TASKS)
    m_i = np.asarray(m_i, dtype=float)
    m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
    dist = pair_distances(controller, m_i, C_i, m_j, C_j)

    if task == 'formation':
        if d_des is None:
            raise ValueError("task 'formation' needs d_des")
        weights, n_sat = guarded_weights(dist, d_th, gains.weight_floor, gains.w_max)
        u = formation_term(m_i, m_j, dist, d_des, weights, gains.distance_floor)
    else:
        if controller == 'gps':
            weights, n_sat = np.ones(len(m_j)), 0
        else:
            weights, n_sat = guarded_weights(dist, d_th, gains.weight_floor, gains.w_max)
        u = rendezvous_term(m_i, m_j, weights)
    u = gains.k_consensus * u

    if task == 'target':
        if target is None:
            raise ValueError("task 'target' needs target")
        u = u + target_attraction(m_i, target, gains.k_target, gains.target_speed_cap)
    return LawResult(u, weights, dist, n_sat)
