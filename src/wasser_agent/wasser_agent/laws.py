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
``'uncertainty'``
    Our own law, ``wasser_agent.uncertainty_law`` (docs/uncertainty_law.md):
    jitter-aware rest lengths and information-weighted consensus.

and three tasks: ``'rendezvous'`` (Sec. IV-A), ``'formation'`` (Sec. IV-C,
circle formation of Sec. V-B) and ``'target'`` (rendezvous plus attraction to
a common target, Sec. V-C).

Each controller comes in two forms (:data:`LAWS`):

``'spacing'`` (default)
    Weights that vanish at the safe spacing, eq. (S1) of ``docs/safety.md``:
    ``u_i = -k sum_j max(D_ij - s_ij, 0) (m_i - m_j) / ||m_i - m_j||`` with
    ``D_ij`` the controller's distance and ``s_ij`` the spacing the safety
    filter enforces (d_eff of eq. (8) plus the CBF buffer for
    ``'wasserstein'``, which knows the covariances; ``d_th`` plus the buffer
    for the baselines, which do not).  The team stops where the filter lets it,
    so the filter passes the nominal instead of fighting it.  Formation:
    consensus on ``m_i - o_i`` with ``o_i`` the robot's slot (eq. S3).
    A robot outside the team's packing radius whose pull is blocked by
    touching neighbours rolls around them (eq. S2), so the packing does not
    jam.  Target: the same springs plus a drift of the local centroid to the
    target, ``k_target (target - c_i)``: the springs are internal forces, so
    the packed team travels as one.  The sum is capped at ``v_max``.
``'paper'``
    The laws exactly as the paper writes them: ``1/(D_ij - d_th)`` weights of
    eqs. (3), (6), (21), saturated at ``w_max``; the target pull capped at
    ``target_speed_cap``.  Kept for the reproduction report.

Every caller goes through :func:`nominal_control` (one robot) or
:func:`wasser_agent.team_laws.team_nominal` (any set of robots at once, of which
:func:`nominal_control` is the case of one); the output ``u`` (m/s) is the nominal
input that the CBF-QP (11) then filters.
"""
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from .gaussian import w2

__all__ = [
    'CONTROLLERS', 'TASKS', 'LAWS', 'LawGains', 'spacing_weights', 'LawResult',
    'guarded_weights',
    'pair_distances', 'rendezvous_term', 'formation_term', 'target_attraction',
    'assign_circle_slots', 'circle_distances', 'circle_positions', 'nominal_control',
]

CONTROLLERS = ('wasserstein', 'distance', 'gps', 'uncertainty')
TASKS = ('rendezvous', 'formation', 'target')
LAWS = ('spacing', 'paper')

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
    law : str
        ``'spacing'`` (default) or ``'paper'``, see :data:`LAWS`.
    v_max : float
        Cap on the ``'spacing'`` law's output (m/s): the robots' speed limit, so
        the safety filter keeps the nominal's direction and most of its size.
    k_spacing : float
        Spring gain of the ``'spacing'`` law (1/s), in place of ``k_consensus``.
    contact_tolerance : float
        ``'spacing'`` law: a neighbour within this much of its spacing touches (m).
    outlier_factor : float
        ``'spacing'`` law: a robot farther than this many packing radii from
        its local centroid rolls around touching neighbours that block it (eq. S2).
    roll_sign : float
        ``'spacing'`` law: +1 rolls counter-clockwise, -1 clockwise (eq. S2).
    target_cohesion : float
        ``'spacing'`` target task: the springs' cap as a fraction of ``v_max``
        (the drift to the target has the full ``v_max``).
    """

    k_consensus: float = 1.0
    k_target: float = 1.0
    target_speed_cap: float = 0.1
    weight_floor: float = DEFAULT_WEIGHT_FLOOR
    w_max: Optional[float] = None
    distance_floor: float = 1e-6
    law: str = 'spacing'
    v_max: float = 0.2
    k_spacing: float = 2.0
    contact_tolerance: float = 0.01
    outlier_factor: float = 1.1
    roll_sign: float = 1.0
    target_cohesion: float = 0.3

    def __post_init__(self):
        _check_name('law', self.law, LAWS)
        if not self.v_max > 0.0:
            raise ValueError(f'v_max must be > 0, got {self.v_max!r}')
        for name in ('k_consensus', 'k_target', 'target_speed_cap', 'k_spacing'):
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
    weights, saturated = _guarded(dist, d_th, floor, w_max)
    return weights, int(np.count_nonzero(saturated))


def _guarded(dist, d_th, floor, w_max):
    """:func:`guarded_weights` with the saturated entries (bool, shape (K,)) for a count."""
    if not floor > 0.0:
        raise ValueError(f'floor must be > 0, got {floor!r}')
    if w_max is None:
        w_max = 1.0 / floor
    elif not w_max > 0.0:
        raise ValueError(f'w_max must be > 0, got {w_max!r}')
    denom = np.asarray(dist, dtype=float) - np.asarray(d_th, dtype=float)
    saturated = denom < max(floor, 1.0 / w_max)
    weights = np.where(saturated, w_max, 1.0 / np.where(saturated, 1.0, denom))
    return weights, saturated


def spacing_weights(dist, euclid, spacing, distance_floor=1e-6):
    """Weights that vanish at the safe spacing, eq. (S1) of ``docs/safety.md``.

    ``w_ij = max(D_ij - s_ij, 0) / ||m_i - m_j||``, so ``w_ij (m_j - m_i)`` is a
    pull of magnitude ``D_ij - s_ij`` along the pair direction: a spring with
    rest length ``s_ij`` that only attracts.  Unlike ``1/(D - d_th)`` it is
    zero, not saturated, where the safety filter would have to cancel it.

    Parameters
    ----------
    dist : array_like, shape (K,)
        ``D_ij``: the controller's pair distance (m), ``W2`` or Euclidean.
    euclid : array_like, shape (K,)
        ``||m_i - m_j||`` (m).
    spacing : float or array_like, shape (K,)
        Rest lengths ``s_ij`` (m).
    distance_floor : float, optional
        Lower bound on ``||m_i - m_j||`` in the division (m).

    Returns
    -------
    numpy.ndarray, shape (K,)
        Weights (1/s per unit gain), >= 0.
    """
    stretch = np.maximum(np.asarray(dist, float) - np.asarray(spacing, float), 0.0)
    return stretch / np.maximum(np.asarray(euclid, float), distance_floor)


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
    from .team_laws import _rendezvous_sum
    diff = np.asarray(m_i, dtype=float) - np.asarray(m_j, dtype=float).reshape(-1, 2)
    w = np.broadcast_to(np.asarray(weights, dtype=float), diff.shape[:1])
    return _rendezvous_sum(np.zeros(len(diff), np.intp), 1, w, diff)[0]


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
    from .team_laws import _formation_sum
    diff = np.asarray(m_i, dtype=float) - np.asarray(m_j, dtype=float).reshape(-1, 2)
    dist = np.broadcast_to(np.asarray(dist, dtype=float), diff.shape[:1])
    return _formation_sum(np.zeros(len(diff), np.intp), 1, diff, dist, d_des, weights,
                          distance_floor)[0]


def target_attraction(m_i, target, k_target, speed_cap):
    """Attraction ``k_target (target - m_i)`` capped in magnitude (Sec. V-C).

    Elementwise over leading axes: robots ``(n, 2)`` at once.

    Parameters
    ----------
    m_i : array_like, shape (2,) or (n, 2)
        Own mean, m.
    target : array_like, shape (2,) or (n, 2)
        Common target position, m.
    k_target : float
        Gain (1/s).
    speed_cap : float
        Largest magnitude of the returned velocity (m/s); the direction is
        kept when capping.

    Returns
    -------
    numpy.ndarray, shape (2,) or (n, 2)
        Velocity (m/s) pointing at the target.
    """
    u = k_target * (np.asarray(target, dtype=float) - np.asarray(m_i, dtype=float))
    speed = np.hypot(u[..., 0], u[..., 1])
    over = speed > speed_cap
    if np.any(over):
        scale = np.where(over, speed_cap / np.where(over, speed, 1.0), 1.0)
        u = np.where(over[..., None], u * scale[..., None], u)
    return u


def _slot_indices(n, slots):
    """Slot index of every robot: ``slots`` (a permutation of ``range(n)``) or the ids."""
    if slots is None or len(slots) == 0:
        return np.arange(n)
    idx = np.asarray(slots, dtype=int).reshape(-1)
    if len(idx) != n or not np.array_equal(np.sort(idx), np.arange(n)):
        raise ValueError(f'formation slots must be a permutation of 0..{n - 1}, got '
                         f'{list(idx)}')
    return idx


def circle_positions(n, radius, centre=(0.0, 0.0), slots=None):
    """Vertices of a regular ``n``-gon: robot ``i`` at angle ``2 pi k_i / n``.

    Parameters
    ----------
    n : int
        Number of robots.
    radius : float
        Circle radius (m).
    centre : array_like, shape (2,), optional
        Circle centre (m).
    slots : sequence of int, optional
        Slot ``k_i`` of each robot, a permutation of ``0 .. n-1``
        (:func:`assign_circle_slots`); default the robot ids.

    Returns
    -------
    numpy.ndarray, shape (n, 2)
        Positions (m).
    """
    ang = 2.0 * np.pi * _slot_indices(n, slots) / n
    return np.asarray(centre, dtype=float) + radius * np.stack([np.cos(ang), np.sin(ang)], -1)


def circle_distances(n, radius, slots=None):
    """Desired distances ``d_ij^des`` of the circle formation (Sec. V-B).

    ``d_ij = 2 r sin(pi |k_i - k_j| / n)``: the chord between the slots ``k_i`` and
    ``k_j`` of robots ``i`` and ``j`` on a regular ``n``-gon of radius ``r`` (see
    :func:`circle_positions`; the slots default to the robot ids).

    Parameters
    ----------
    n : int
        Number of robots.
    radius : float
        Circle radius (m).
    slots : sequence of int, optional
        Slot of each robot (a permutation of ``0 .. n-1``).

    Returns
    -------
    numpy.ndarray, shape (n, n)
        Symmetric distances (m) with zero diagonal.
    """
    idx = _slot_indices(n, slots)
    return 2.0 * radius * np.sin(np.pi * np.abs(idx[:, None] - idx[None, :]) / n)


def assign_circle_slots(positions, radius, centre=None):
    """Give the robots the circle slots that minimise their summed squared distance.

    The planning step of a large formation: with slots taken in id order, robots
    cross the whole team to reach theirs, and a team of 50 or more gridlocks under
    the safety filter.  The assignment that minimises the sum of squared distances
    from the robots to their slots is the one whose straight paths do not cross
    (CAPT, Turpin, Michael and Kumar 2014: two paths that crossed could swap goals
    and lower the sum), so each robot heads for a slot in its own direction.
    Solved exactly (Hungarian method, ``scipy.optimize.linear_sum_assignment``).

    Parameters
    ----------
    positions : array_like, shape (n, 2)
        Robot positions when the formation starts (m).
    radius : float
        Circle radius (m).
    centre : array_like, shape (2,), optional
        Circle centre (m); default the centroid of ``positions`` (where consensus
        on ``m_i - o_i`` (eq. S3) centres the circle).

    Returns
    -------
    tuple of int
        Slot of each robot (slot ``k`` at angle ``2 pi k / n``), a permutation of
        ``0 .. n-1``.
    """
    from scipy.optimize import linear_sum_assignment

    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    c = p.mean(axis=0) if centre is None else np.asarray(centre, dtype=float)
    ring = circle_positions(len(p), radius, centre=c)
    cost = ((p[:, None, :] - ring[None, :, :]) ** 2).sum(axis=-1)
    robots, slots = linear_sum_assignment(cost)
    out = np.empty(len(p), dtype=int)
    out[robots] = slots
    return tuple(int(k) for k in out)


def _slots_required(slots, what):
    if slots is None:
        raise ValueError(f'{what} needs slots (own, neighbours)')


def _check_name(kind, value, valid):
    if value not in valid:
        raise ValueError(f'unknown {kind} {value!r}; valid: {", ".join(valid)}')


def nominal_control(controller, task, m_i, C_i, m_j, C_j, *, gains=LawGains(), d_th,
                    d_des=None, target=None, spacing=None, slots=None, obstacles=None,
                    team_size=None):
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

    That table is ``gains.law == 'paper'``; with ``'spacing'`` (the default)
    the weights are :func:`spacing_weights` (formation: unit weights) and the
    target is a pinned leader, see :data:`LAWS`.  The consensus/formation sum
    is multiplied by ``gains.k_consensus``.

    One robot of :func:`wasser_agent.team_laws.team_nominal`, which steps any set
    of robots at once with the same numbers for each.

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
        Target position (m); required for ``'target'``.  With the ``'spacing'``
        law a rendezvous drifts to it too (the meeting point of eq. S5).
    spacing : float or array_like, shape (K,), optional
        Rest lengths ``s_ij`` of the ``'spacing'`` law (m); default ``d_th``.
    slots : tuple of array_like, shapes (2,) and (K, 2), optional
        ``'spacing'`` formation: the offsets of this robot's and the neighbours'
        slots from the formation's centre (m), e.g. :func:`circle_positions`.
    obstacles : array_like, shape (K_o, 3), optional
        ``'spacing'`` law: circles ``(x, y, margin)`` the safety filter keeps the
        robot out of (m); the law slides around them (eq. S4).
    team_size : int, optional
        ``'spacing'`` rendezvous: the number of robots N in the team.  The team
        then packs in the disc of a hexagonal packing of N robots about the
        meeting point ``target``: the drift's dead zone and the outlier test of
        eq. (S2) use that disc instead of the robots this one sees.

    Returns
    -------
    LawResult
        ``u`` (m/s), per-neighbour ``weights`` and ``distances``, and the
        number of saturated weights.
    """
    from .team_laws import team_nominal
    _check_name('controller', controller, CONTROLLERS)
    _check_name('task', task, TASKS)
    m_i = np.asarray(m_i, dtype=float).reshape(1, 2)
    m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
    k = len(m_j)
    C_i = None if C_i is None else np.asarray(C_i, dtype=float).reshape(1, 2, 2)
    C_j = None if C_j is None else np.asarray(C_j, dtype=float).reshape(-1, 2, 2)
    if np.size(d_th) == 1:
        d_th = float(np.reshape(d_th, ()))
    if spacing is not None and np.size(spacing) == 1:
        spacing = float(np.reshape(spacing, ()))   # one rest length for every neighbour
    if slots is not None:
        slots = (np.asarray(slots[0], float).reshape(1, 2),
                 np.asarray(slots[1], float).reshape(-1, 2))
    if obstacles is not None:
        obstacles = np.asarray(obstacles, float).reshape(1, -1, 3)
    res = team_nominal(controller, task, m_i, C_i, np.zeros(k, np.intp), m_j, C_j, gains=gains,
                       d_th=d_th, d_des=d_des, target=target, spacing=spacing, slots=slots,
                       obstacles=obstacles, team_size=team_size)
    return LawResult(res.u[0], res.weights, res.distances, int(res.n_saturated[0]))
