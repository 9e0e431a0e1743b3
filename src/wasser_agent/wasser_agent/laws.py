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

Every caller goes through :func:`nominal_control`; the output ``u`` (m/s) is
the nominal input that the CBF-QP (11) then filters. Everything is vectorised
over the ``K`` neighbours of one robot.
"""
import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from .gaussian import w2
from .packing import hex_packing_radius
from .qp2 import solve_qp2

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


def _cap(u, speed_cap):
    """Scale ``u`` down to magnitude ``speed_cap`` (m/s) if it is longer, keeping its direction."""
    speed = float(np.hypot(u[0], u[1]))
    return u * (speed_cap / speed) if speed > speed_cap else u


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
    _check_name('controller', controller, CONTROLLERS)
    _check_name('task', task, TASKS)
    m_i = np.asarray(m_i, dtype=float)
    m_j = np.asarray(m_j, dtype=float).reshape(-1, 2)
    dist = pair_distances(controller, m_i, C_i, m_j, C_j)
    if task == 'formation' and d_des is None and gains.law == 'paper':
        raise ValueError("task 'formation' needs d_des")
    if task == 'target' and target is None:
        raise ValueError("task 'target' needs target")
    if controller == 'uncertainty' and gains.law == 'spacing':
        # Our own law (docs/uncertainty_law.md), in its own module.
        from .uncertainty_law import uncertainty_control
        return uncertainty_control(task, m_i, C_i, m_j, C_j, gains=gains, d_th=d_th,
                                   target=target, spacing=spacing, slots=slots,
                                   obstacles=obstacles, team_size=team_size)
    if controller == 'uncertainty':
        controller = 'distance'   # the paper's equations have no such law: its baseline
    if gains.law == 'spacing':
        return _spacing_law(task, m_i, m_j, dist, gains, spacing, d_th, target, slots,
                            obstacles, team_size)

    if task == 'formation':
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
        u = u + target_attraction(m_i, target, gains.k_target, gains.target_speed_cap)
    return LawResult(u, weights, dist, n_sat)


def _spacing_law(task, m_i, m_j, dist, gains, spacing, d_th, target, slots, obstacles,
                 team_size=None):
    """The ``'spacing'`` laws (see :data:`LAWS` and docs/safety.md), capped at ``gains.v_max``."""
    if spacing is None:
        spacing = d_th
    if task == 'formation':
        if slots is None:
            raise ValueError("the 'spacing' formation needs slots (own, neighbours)")
        # Eq. (S3): consensus on m_i - o_i, the centre each robot's slot o_i implies.
        # Linear consensus in the world frame: it reaches the shape up to a common
        # translation over any connected graph, where the distance law (20) needs a
        # rigid one (and the circle of a large team is not rigid within R_s).
        o_i, o_j = (np.asarray(o, float) for o in slots)
        weights = np.full(len(m_j), 1.0 / max(len(m_j), 1))
        u = gains.k_spacing * (weights @ ((m_j - o_j) - (m_i - o_i)).reshape(-1, 2))
        if target is not None:
            # A pinned formation (eq. S3'): the centre each robot's slot implies is
            # also pulled to the given centre, so every robot converges to its slot
            # there even while the graph is split; the consensus keeps the shape.
            pin = gains.k_target * (np.asarray(target, float) - (m_i - o_i))
            u = _cap(u, gains.target_cohesion * gains.v_max) + _cap(pin, gains.v_max)
        return LawResult(_cap(u, gains.v_max), weights, dist, 0)
    euclid = np.linalg.norm(m_i - m_j, axis=-1)
    weights = spacing_weights(dist, euclid, spacing, gains.distance_floor)
    u = gains.k_spacing * rendezvous_term(m_i, m_j, weights)
    pack = float(np.mean(spacing)) if np.size(spacing) else float(d_th)
    # The disc the team packs in: for a rendezvous of a known team, N robots about the
    # meeting point; otherwise the robots this one sees, about their centroid.
    disc = None
    if task == 'rendezvous' and team_size is not None and target is not None:
        disc = (np.asarray(target, float), int(team_size))
    if target is not None:
        # The team's drift to its goal (the target; for a rendezvous, the meeting
        # point of eq. S5).  For a target every robot moves its local centroid
        # there: the springs are internal forces, so the packed team travels as one.
        # The drift stops within half a packing radius, so a goal near a wall does
        # not press the team into it.
        # A rendezvous pulls each robot to the meeting point itself, so the team
        # packs round about it; a target moves the team's local centroid.
        here = m_i if task == 'rendezvous' else (m_i + m_j.sum(axis=0)) / (len(m_j) + 1)
        to_goal = np.asarray(target, float) - here
        gap = math.hypot(*to_goal)
        rest = 0.5 * hex_packing_radius(disc[1] if disc else len(m_j) + 1, pack)
        drift = (gains.k_target * (gap - rest) / gap) * to_goal if gap > rest else 0.0 * u
        # On the way to a target the springs are capped lower than the drift: a team
        # split by an obstacle then goes round it in parts and packs at the target,
        # where equal caps held it straddling the obstacle.
        cohesion = gains.target_cohesion if task in ('target', 'rendezvous') else 1.0
        u = _cap(u, cohesion * gains.v_max) + _cap(drift, gains.v_max)
    if len(m_j):
        u = _contacts(u, m_i, m_j, dist - np.asarray(spacing, float), pack, gains, disc)
    if obstacles is not None and len(obstacles):
        u = _skirt_obstacles(u, m_i, np.asarray(obstacles, float).reshape(-1, 3), gains)
    return LawResult(_cap(u, gains.v_max), weights, dist, 0)


#: Neighbours within this many spacings decide a jammed outlier's roll sense.
ROLL_REACH = 2.5


def _contacts(u, m_i, m_j, stretch, spacing, gains, disc=None):
    """Eq. (S2): no pushing into touching neighbours, pressing on the robots it leans
    on, and jammed outliers roll around the team.

    Touching neighbours are those within ``contact_tolerance`` of their rest
    length (``stretch``, the pair distance beyond it).  A robot inside the team
    it sees (within ``outlier_factor`` hexagonal packing radii of the centroid
    of itself and its neighbours) does not push them: ``u`` is projected on the
    cone ``{v : v . (m_k - m_i) <= 0}``, so a packed team rests instead of
    squeezing its robots into the filter's constraints.  The tolerance keeps
    resting robots a little outside the filter's buffered margin, where belief
    jitter would otherwise drive their barriers negative.  An outlier whose
    pull that cone would cut by more than half is jammed: a sideways term of
    the pull's size is added (counter-clockwise for ``roll_sign`` +1, even ids;
    clockwise for odd ids) and it rolls around the team until it finds a gap.
    The senses alternate because robots that all roll one way around a shared
    neighbour chase each other for ever.

    ``disc`` = (centre, n), when given, replaces the visible team in the outlier
    test (a rendezvous of n robots), and touching neighbours farther from the
    centre press on this robot with the part of their own pull to the centre
    along the contact, as discs under gravity do: an arch of robots that stop
    where they touch then opens instead of holding the team loose.
    """
    touching = np.asarray(stretch, float) <= gains.contact_tolerance
    if not touching.any():
        return u
    blocked = m_j[touching] - m_i           # unit vectors to the touching neighbours
    blocked = blocked / np.maximum(np.hypot(blocked[:, 0], blocked[:, 1]), 1e-12)[:, None]
    centre, n = disc if disc else ((m_i + m_j.sum(axis=0)) / (len(m_j) + 1), len(m_j) + 1)
    if disc is not None:
        out = m_j[touching] - centre
        gap_j = np.hypot(out[:, 0], out[:, 1])
        rest = 0.5 * hex_packing_radius(n, spacing)
        pull = np.minimum(gains.k_target * np.maximum(gap_j - rest, 0.0), gains.v_max)
        inward = -out / np.maximum(gap_j, 1e-12)[:, None]
        along = pull * np.einsum('ij,ij->i', inward, -blocked)
        u = u + (np.maximum(along, 0.0)[:, None] * -blocked).sum(axis=0)
    free = np.asarray(solve_qp2(-blocked, np.zeros(len(blocked)), u).u, float)
    radius = hex_packing_radius(n, spacing)
    reach = gains.outlier_factor * radius
    if disc is not None and radius <= spacing:
        # A team within one hexagonal shell (N <= 7): a robot resting against its edge
        # is not an outlier, a quarter of a spacing beyond the disc at least (at N = 4
        # the factor alone left three robots rolling for good round a fourth).
        reach = max(reach, radius + 0.25 * spacing)
    outlier = math.hypot(*(centre - m_i)) > reach
    if not outlier:
        return free
    if math.hypot(*free) < 0.5 * math.hypot(*u):
        side = np.array((-u[1], u[0]))
        return u + _roll_sense(side, m_i, m_j, spacing, gains.roll_sign) * side
    return u


def _roll_sense(side, m_i, m_j, spacing, tie_sign):
    """Sense (+1 along ``side``, -1 against it) in which a jammed outlier rolls.

    Toward the emptier side: the neighbours within ``ROLL_REACH`` spacings, each
    weighted by its lateral offset over its squared distance, say on which side of
    the pull the team is crowded, and the robot rolls the other way.  Two outliers
    next to each other then roll apart instead of head on, and a team that came
    together long on one axis fills out the other (with senses fixed by id, a
    50-robot rendezvous froze as an ellipse 1.5 times as long as wide).
    ``tie_sign`` (by id) decides when the sides balance.
    """
    rel = m_j - m_i
    d2 = np.einsum('ij,ij->i', rel, rel)
    near = d2 <= (ROLL_REACH * spacing) ** 2
    if not near.any():
        return tie_sign
    lateral = (rel[near] @ side) / np.maximum(d2[near], 1e-12)
    crowd = float(lateral.sum())
    if abs(crowd) <= 1e-9 * float(np.abs(lateral).sum()):
        return tie_sign
    return -1.0 if crowd > 0.0 else 1.0


def _skirt_obstacles(u, m_i, obstacles, gains):
    """Eq. (S4): a robot pulled into an obstacle it touches slides around it instead.

    ``obstacles`` are circles ``(x, y, r)`` whose radius is the margin the safety
    filter keeps.  Within ``contact_tolerance`` of one, the component of ``u``
    into it is replaced by a tangential one of the same size (toward the side
    ``u`` already leans to; counter-clockwise when head on): the filter alone
    would stop a robot pulled straight at an obstacle for good.
    """
    for x, y, r in obstacles:
        out = m_i - (x, y)
        d = math.hypot(*out)
        if d <= 0.0 or d - r > gains.contact_tolerance:
            continue
        n = out / d
        inward = -float(u @ n)
        if inward <= 0.0:
            continue
        t = np.array((-n[1], n[0]))
        side = float(u @ t)
        if abs(side) < 1e-9 * max(1.0, inward):
            side = 1.0
        u = u + inward * n + math.copysign(inward, side) * t
    return u
