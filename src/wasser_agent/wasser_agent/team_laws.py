"""The nominal laws of :mod:`wasser_agent.laws` for any set of robots at once.

A batch holds ``n`` robots (indices ``0 .. n-1``, not robot ids) and the ``E``
*edges* of what they know about their neighbours (the data model of
:mod:`wasser_agent.segments`): ``owner`` (E,) names the robot of each edge, in
ascending order, and within one robot the edges come in the order the per-robot
law receives its neighbours (ascending neighbour id), which fixes its sums.

A robot's outputs are bit-identical whatever else is in its batch: every value is
computed elementwise per edge or per robot, every sum over a robot's edges is a
sequential :func:`numpy.bincount` in edge order, the 2x2 algebra is written out by
components, and the small QP of eq. (S2) pads a robot's rows with rows that never
enter a floating-point operation of a real one.  The per-robot
:func:`wasser_agent.laws.nominal_control` is this module with ``n = 1``.

The work is a few hundred numpy calls on arrays of ``n`` or ``E`` entries, so for a
small team each call's overhead is the cost, and the code is written to make few of
them: vectors are the rows x, y of one (2, n) or (2, E) array (one call for both
components; the output ``u`` is transposed back to (n, 2)), a sum over the edges of
both rows is one :func:`numpy.bincount`, W2's square roots are taken once per
robot and indexed per edge, constants are 0-d arrays (a Python float costs each
call a conversion), gathers are :meth:`numpy.ndarray.take` (not fancy indexing),
and a branch no robot of the batch needs (contact, roll, obstacle) costs one test.
Every value is still the same floating-point operation on the same operands as in
the per-component form, in the same order.

Equations: (2)-(6), (20)-(21) of the paper; (S1)-(S5) of ``docs/safety.md``;
(U1)-(U2) of ``docs/uncertainty_law.md``.  Pure numpy, no ROS.
"""
import math
from typing import NamedTuple

import numpy as np

from .barriers import lambda_max_2x2
from .gaussian import _bures_rows, _const, _root_rows
from .laws import (CONTROLLERS, TASKS, LawGains, _check_name, _guarded, _slots_required,
                   target_attraction)
from .packing import hex_packing_radius
from .qp2 import _PARALLEL, _ZERO_ROW, solve_qp2
from .uncertainty_law import _edge_pair_weights, _information_meeting, precision, rest_lengths

__all__ = ['TeamLaw', 'team_nominal', 'team_meeting', 'team_spacing']

#: Feasibility tolerance of the QP2 of eq. (S2) (``solve_qp2``'s default).
_QP_TOL = 1e-9

# Constant operands as 0-d arrays (gaussian._const): the same numbers.
_ZERO, _QUARTER, _HALF, _ONE = _const(0.0), _const(0.25), _const(0.5), _const(1.0)
_TINY, _NANO, _MINUS_ONE = _const(1e-12), _const(1e-9), _const(-1.0)
_INF, _NINF = _const(np.inf), _const(-np.inf)
_TOL, _NTOL, _QUARTER_TOL = _const(_QP_TOL), _const(-_QP_TOL), _const(0.25 * _QP_TOL)
_ZERO_ROW_, _PARALLEL_ = _const(_ZERO_ROW), _const(_PARALLEL)

#: Neighbours within this many spacings decide a jammed outlier's roll sense (eq. S2).
ROLL_REACH = 2.5


class TeamLaw(NamedTuple):
    """Output of :func:`team_nominal` for a batch of ``n`` robots with ``E`` edges.

    Attributes
    ----------
    u : numpy.ndarray, shape (n, 2)
        Nominal planar velocities (m/s).
    weights : numpy.ndarray, shape (E,)
        Weight of each edge (1/m for the paper's laws; 1 for the GPS rendezvous law;
        1/s per unit gain for the 'spacing' springs; the consensus weights of a
        'spacing' formation).
    distances : numpy.ndarray, shape (E,)
        Pair distance of each edge (m): ``W2`` for ``'wasserstein'``, Euclidean otherwise.
    n_saturated : numpy.ndarray of int, shape (n,)
        Number of each robot's weights that hit ``w_max``.
    """

    u: np.ndarray
    weights: np.ndarray
    distances: np.ndarray
    n_saturated: np.ndarray


def _sum_rows(owner, n, w, v):
    """``sum_e w_e v_e`` over each robot's edges, in edge order: (E,) x (E, 2) -> (n, 2)."""
    out = np.empty((n, 2))
    out[:, 0] = np.bincount(owner, weights=w * v[:, 0], minlength=n)
    out[:, 1] = np.bincount(owner, weights=w * v[:, 1], minlength=n)
    return out


def _rendezvous_sum(owner, n, weights, diff):
    """Consensus sums ``-sum_j w_ij (m_i - m_j)`` of eqs. (2), (5) and (S1), shape (n, 2)."""
    return -_sum_rows(owner, n, weights, diff)


def _formation_sum(owner, n, diff, dist, d_des, weights, distance_floor):
    """Eq. (20): ``-sum_j w_ij (D_ij - d_des_ij) (m_i - m_j) / max(D_ij, floor)``, (n, 2)."""
    return -_sum_rows(owner, n, _formation_scale(dist, d_des, weights, distance_floor), diff)


def _formation_scale(dist, d_des, weights, distance_floor):
    """The per-edge factor ``w_ij (D_ij - d_des_ij) / max(D_ij, floor)`` of eq. (20)."""
    scale = np.asarray(weights, float) * (dist - np.asarray(d_des, float))
    return scale / np.maximum(dist, distance_floor)


class _Gains(NamedTuple):
    """The gains the 'spacing' law uses in array operations, as 0-d arrays (_const)."""

    neg_k_spacing: np.ndarray       # -k_spacing
    k_target: np.ndarray
    v_max: np.ndarray
    cohesion_cap: np.ndarray        # target_cohesion * v_max
    contact_tolerance: np.ndarray
    outlier_factor: np.ndarray
    distance_floor: np.ndarray


#: (LawGains, its _Gains) by the LawGains' id (a team's gains do not change, and a
#: process holds a few teams at most; the entry keeps its LawGains, so the id is not
#: reused while it is there); and the last one asked for, as one tuple, so that a
#: thread never reads one's gains with another's arrays.
_GAINS = {}
_LAST_GAINS = (None, None)


def _gain_arrays(gains):
    """The :class:`_Gains` of ``gains`` (made once per LawGains object)."""
    global _LAST_GAINS
    last = _LAST_GAINS
    if last[0] is gains:
        return last[1]
    entry = _GAINS.get(id(gains))
    if entry is not None and entry[0] is gains:
        out = entry[1]
    else:
        if len(_GAINS) > 16:
            _GAINS.clear()
        out = _Gains(
            _const(-gains.k_spacing), _const(gains.k_target), _const(gains.v_max),
            _const(gains.target_cohesion * gains.v_max), _const(gains.contact_tolerance),
            _const(gains.outlier_factor), _const(gains.distance_floor))
        _GAINS[id(gains)] = (gains, out)
    _LAST_GAINS = (gains, out)
    return out


def _sums(owner, n, V, bins=None):
    """``sum_e V[:, e]`` over each robot's edges, in edge order: (2, E) -> (2, n).

    One :func:`numpy.bincount` over both rows: ``bins`` (2E,) is ``owner`` for the
    x row and ``owner + n`` for the y row (:func:`_bins`), and a bin's entries are
    added in edge order, as the per-row sums would add them.  Over many edges
    (where the copies cost more than a call) one bincount per row: the same sums.
    """
    if len(owner) > _MANY_EDGES:
        out = np.empty((2, n))
        out[0] = np.bincount(owner, weights=V[0], minlength=n)
        out[1] = np.bincount(owner, weights=V[1], minlength=n)
        return out
    if bins is None:
        bins = _bins(owner, n)
    return np.bincount(bins, weights=V.ravel(), minlength=2 * n).reshape(2, n)


#: Above this many edges :func:`_sums` sums each row by itself.
_MANY_EDGES = 1000


def _bins(owner, n):
    """The bins of :func:`_sums`: ``owner`` then ``owner + n``, shape (2E,)."""
    return np.concatenate((owner, owner + n))


def _cap(U, speed_cap):
    """Scale the columns of ``U`` (2, n) longer than ``speed_cap`` (m/s) down to it."""
    speed = np.hypot(U[0], U[1])
    over = speed > speed_cap
    if not np.count_nonzero(over):
        return U
    if speed_cap > 0.0:
        # The factor is speed_cap / speed where over and speed_cap / speed_cap = 1
        # elsewhere, and u * 1.0 is u: one product for all columns.
        return U * (speed_cap / np.where(over, speed, speed_cap))
    return np.where(over, U * (speed_cap / np.where(over, speed, _ONE)), U)


def _columns(point, n):
    """A point (2,) as a column (2, 1), or one point per robot (n, 2) as columns (2, n)."""
    point = np.asarray(point, float)
    if point.ndim == 1:
        return point.reshape(2, 1)
    if len(point) != n:
        point = np.broadcast_to(point, (n, 2))
    return point.T


def _at(X, idx):
    """Columns ``idx`` of per-robot columns ``X`` (2, n); a shared column (2, 1) itself."""
    return X if X.shape[1] == 1 else X.take(idx, 1)


#: Packing radii of 0, 1, 2, ... robots at unit spacing (grown on demand).
_UNIT_RADII = np.zeros(1)


def _unit_radii(n_max):
    """``hex_packing_radius(k, 1)`` for ``k = 0 .. n_max`` (0 for k = 0), shape (n_max + 1,).

    ``hex_packing_radius(k, s)`` is ``s`` times this entry, in that order of operations.
    """
    global _UNIT_RADII
    if len(_UNIT_RADII) <= n_max:
        grown = np.zeros(max(n_max + 1, 2 * len(_UNIT_RADII)))
        grown[1:] = [hex_packing_radius(k, 1.0) for k in range(1, len(grown))]
        _UNIT_RADII = grown
    return _UNIT_RADII


def _pair_bures(C_i, owner, C_j, j_rows):
    """Bures term of eq. (4) of every edge (m^2): ``bures_sq(C_i[owner], C_j)``.

    The square roots of the covariances are taken once per robot of the batch and
    indexed per edge; with ``j_rows`` (see :func:`team_nominal`) a neighbour that is
    a robot of the batch reuses that robot's roots too.  The roots are elementwise,
    so each edge's value is the one :func:`wasser_agent.gaussian.bures_sq` gives.
    """
    n = len(C_i)
    if j_rows is None:
        roots = _root_rows(np.concatenate((C_i, C_j)))
        return _bures_rows(roots[:, :n].take(owner, 1), roots[:, n:])
    j_rows = np.asarray(j_rows, np.intp).reshape(-1)
    if len(j_rows) != len(C_j):
        raise ValueError(f'j_rows has {len(j_rows)} edges, C_j {len(C_j)}')
    roots = _root_rows(C_i)
    R_j = roots[:3].take(j_rows, 1)           # -1 (not in the batch): replaced below
    lost = j_rows < 0
    if np.count_nonzero(lost):
        R_j[:, lost] = _root_rows(C_j[lost])[:3]
    return _bures_rows(roots.take(owner, 1), R_j)


def team_nominal(controller, task, p_i, C_i, owner, p_j, C_j, *, gains=LawGains(), d_th,
                 d_des=None, target=None, spacing=None, lone_spacing=None, slots=None,
                 obstacles=None, team_size=None, roll_sign=None, j_rows=None) -> TeamLaw:
    """Nominal inputs of ``n`` robots for any controller and task (batched ``nominal_control``).

    Exactly :func:`wasser_agent.laws.nominal_control` for every robot of the batch
    (see its table of laws): the paper's eqs. (2)-(6), (20)-(21) for
    ``gains.law == 'paper'``; eqs. (S1)-(S5) of ``docs/safety.md`` for ``'spacing'``,
    and for the ``'uncertainty'`` controller its formation with the weights of
    eq. (U2).

    Parameters
    ----------
    controller : str
        One of :data:`wasser_agent.laws.CONTROLLERS`.
    task : str
        One of :data:`wasser_agent.laws.TASKS`.
    p_i : array_like, shape (n, 2)
        Each robot's own mean (raw fix for ``'gps'``), m.
    C_i : array_like, shape (n, 2, 2) or None
        Own covariances (m^2); needed by ``'wasserstein'`` and the ``'uncertainty'``
        formation only.
    owner : array_like of int, shape (E,)
        Robot of each edge, ascending.
    p_j : array_like, shape (E, 2)
        Neighbour means (fixes for ``'gps'``) of each edge, m.
    C_j : array_like, shape (E, 2, 2) or None
        Neighbour covariances (m^2), as ``C_i``.
    gains : LawGains, optional
        Gains and guards, shared by the batch.
    d_th : float or array_like, shape (E,)
        Threshold distances ``d_ij^th`` of eqs. (3), (6), (21) (m).
    d_des : array_like, shape (E,), optional
        Desired distances (m); required for the paper's ``'formation'``.
    target : array_like, shape (2,) or (n, 2), optional
        Target position (m); required for ``'target'``.  'spacing' rendezvous: the
        meeting point of eq. (S5); 'spacing' formation: the pinned centre (S3').
    spacing : float or array_like, shape (E,), optional
        Rest lengths ``s_ij`` of the 'spacing' law (m); default ``d_th``.
    lone_spacing : float or array_like, shape (n,), optional
        Spacing (m) of the packing disc of a robot that has no edges, where
        ``spacing`` is per edge (it is what ``nominal_control`` receives as a
        scalar ``spacing`` for that robot); default ``d_th``.  A robot with edges
        packs at the mean of its rest lengths, every robot at a scalar ``spacing``.
    slots : tuple of array_like, shapes (n, 2) and (E, 2), optional
        'spacing' formation: the offsets of each robot's own slot and of its edges'
        neighbours' slots from the formation's centre (m).
    obstacles : array_like, shape (K, 3) or (n, K, 3), optional
        'spacing' law: circles ``(x, y, margin)`` (m) the filter keeps each robot out
        of (eq. S4), shared or per robot; pad a robot's list with ``margin = -inf``.
    team_size : int, optional
        'spacing' rendezvous: the team's size N (the disc of eqs. S2, S5).
    roll_sign : array_like, shape (n,), optional
        Per-robot ``roll_sign`` (eq. S2) in place of ``gains.roll_sign``.
    j_rows : array_like of int, shape (E,), optional
        ``'wasserstein'`` only, a shortcut that changes no number: ``j_rows[e] = k``
        states that ``C_j[e]`` is ``C_i[k]`` bit for bit (the neighbour is robot ``k``
        of this batch, and the batch's own covariances are what it publishes), so
        the square roots of W2 (eq. 4) are taken once per robot instead of once per
        edge; ``-1`` where the neighbour is not in the batch (its ``C_j[e]`` is used).

    Returns
    -------
    TeamLaw
        ``u`` (n, 2) in m/s, per-edge ``weights`` and ``distances``, and the number
        of saturated weights of each robot.
    """
    _check_name('controller', controller, CONTROLLERS)
    _check_name('task', task, TASKS)
    p_i = np.asarray(p_i, dtype=float).reshape(-1, 2)
    p_j = np.asarray(p_j, dtype=float).reshape(-1, 2)
    owner = np.asarray(owner, dtype=np.intp).reshape(-1)
    n, E = len(p_i), len(p_j)
    if len(owner) != E:
        raise ValueError(f'owner has {len(owner)} edges, p_j {E}')
    if E and (owner[0] < 0 or owner[-1] >= n or np.count_nonzero(owner[1:] < owner[:-1])):
        raise ValueError(f'owner must be ascending in [0, {n})')
    wasserstein = controller == 'wasserstein'
    if n == 1 and gains.law == 'spacing' and task == 'rendezvous' \
            and team_size is not None and target is not None \
            and (obstacles is None or not np.size(obstacles)) \
            and (not wasserstein or (C_i is not None and C_j is not None)) \
            and (j_rows is None or np.size(j_rows) == len(p_j)):
        one = _spacing_one(p_i, p_j, C_i, C_j, wasserstein, gains, spacing, lone_spacing,
                           target, team_size, roll_sign)
        if one is not None:
            return one
    # m_i - m_j of each edge, as the rows x, y of D (2, E).
    D = p_i.T.take(owner, 1)
    D -= p_j.T
    if wasserstein:
        if C_i is None or C_j is None:
            raise ValueError("controller 'wasserstein' needs C_i and C_j")
        C_i = np.asarray(C_i, dtype=float).reshape(-1, 2, 2)
        C_j = np.asarray(C_j, dtype=float).reshape(-1, 2, 2)
    # ||m_i - m_j|| as numpy.linalg.norm and gaussian.w2 evaluate it (the squares'
    # sum, then the root), so W2 of equal covariances is the Euclidean distance exactly.
    D2 = D * D
    sq = D2[0] + D2[1]
    euclid = np.sqrt(sq)
    dist = np.sqrt(sq + _pair_bures(C_i, owner, C_j, j_rows)) if wasserstein else euclid
    if task == 'formation' and d_des is None and gains.law == 'paper':
        raise ValueError("task 'formation' needs d_des")
    if task == 'target' and target is None:
        raise ValueError("task 'target' needs target")
    if gains.law == 'spacing':
        if task == 'formation':
            if controller == 'uncertainty':
                _slots_required(slots, "the 'uncertainty' formation")
                # Eq. (U2): the consensus weighted by the neighbours' relative precision.
                count = np.bincount(owner, minlength=n)
                p_own = precision(np.asarray(C_i, float).reshape(-1, 2, 2))
                weights = _edge_pair_weights(p_own[owner], precision(
                    np.asarray(C_j, float).reshape(-1, 2, 2)), count[owner])
            else:
                _slots_required(slots, "the 'spacing' formation")
                weights = 1.0 / np.bincount(owner, minlength=n)[owner]
            u = _formation(p_i, owner, p_j, weights, slots, target, gains)
            return TeamLaw(u, weights, dist, np.zeros(n, int))
        u, weights = _spacing_law(task, p_i, owner, p_j, D, sq, dist, euclid, gains, spacing,
                                  lone_spacing, d_th, target, obstacles, team_size, roll_sign)
        return TeamLaw(u, weights, dist, np.zeros(n, int))

    # The paper's laws ('uncertainty' has none there: its baseline, 'distance').
    if task == 'formation':
        weights, saturated = _guarded(dist, d_th, gains.weight_floor, gains.w_max)
        w = _formation_scale(dist, d_des, weights, gains.distance_floor)
    else:
        if controller == 'gps':
            weights, saturated = np.ones(E), None
        else:
            weights, saturated = _guarded(dist, d_th, gains.weight_floor, gains.w_max)
        w = weights
    # k (-sum_e w_e (m_i - m_j)): (-k) s is k (-s) exactly (rounding is odd in the sign).
    u = (-gains.k_consensus * _sums(owner, n, D * w)).T.copy()
    if task == 'target':
        u = u + target_attraction(p_i, target, gains.k_target, gains.target_speed_cap)
    n_sat = (np.zeros(n, int) if saturated is None
             else np.bincount(owner[saturated], minlength=n))
    return TeamLaw(u, weights, dist, n_sat)


def _spacing_one(p_i, p_j, C_i, C_j, wasserstein, gains, spacing, lone_spacing, target,
                 team_size, roll_sign):
    """:func:`team_nominal` of one robot, the 'spacing' rendezvous about the meeting
    point ``target`` (the disc of ``team_size`` robots), without obstacles: the batch's
    operations in its order on Python floats (an agent's step), or None for any case
    this does not cover (the batch's code then decides).

    Every sum is the batch's bincount in edge order from 0.0, ``np.maximum`` and
    ``np.minimum`` are :func:`_npmax` and :func:`_npmin` (their NaN and signed-zero
    rules), the square roots are IEEE's, and every ``hypot`` is numpy's, several per
    call.
    """
    try:
        return _spacing_one_floats(p_i, p_j, C_i, C_j, wasserstein, gains, spacing,
                                   lone_spacing, target, team_size, roll_sign)
    except (ZeroDivisionError, OverflowError, ValueError):
        return None             # numpy gives inf or NaN there: the batch's numbers


def _spacing_one_floats(p_i, p_j, C_i, C_j, wasserstein, gains, spacing, lone_spacing,
                        target, team_size, roll_sign):
    sqrt, hypot = math.sqrt, np.hypot
    (xi, yi), = p_i.tolist()
    pj = p_j.tolist()
    E = len(pj)
    target = np.asarray(target, float)
    if target.shape not in ((2,), (1, 2)) or np.ndim(lone_spacing) \
            or (roll_sign is not None and np.size(roll_sign) != 1):
        return None
    tx, ty = target.reshape(2).tolist()
    if spacing is None:
        return None             # d_th, which may be per edge: the batch's code
    spacing = np.asarray(spacing, float)
    if spacing.ndim == 0:
        rest_len = [float(spacing)] * E
        pack = float(spacing)
    elif spacing.shape == (E,):
        rest_len = spacing.tolist()
        if E:
            total = 0.0
            for v in rest_len:
                total += v
            pack = total / E
        elif lone_spacing is None:
            return None
        else:
            pack = float(lone_spacing)
    else:
        return None
    dx = [xi - x for x, _ in pj]
    dy = [yi - y for _, y in pj]
    sq = [x * x + y * y for x, y in zip(dx, dy)]
    euclid = [sqrt(v) for v in sq]
    Gx, Gy = tx - xi, ty - yi
    if wasserstein:
        # _root_rows of C_i and each C_j, then _bures_rows of each pair.
        roots = [_root_one(c) for c in np.asarray(C_j, float).reshape(E, 4).tolist()]
        ai, bi, di = _root_one(np.asarray(C_i, float).reshape(4).tolist())
        tbi = bi * 2.0
        ps, qs = [], []
        for aj, bj, dj in roots:
            ps.append((ai * aj + tbi * bj) + di * dj)
            qs.append((bi * aj - ai * bj) + (di * bj - bi * dj))
        r_all = hypot(ps + [Gx], qs + [Gy]).tolist()
        gap = r_all.pop()
        dist = []
        for (aj, bj, dj), p, q, r, v in zip(roots, ps, qs, r_all, sq):
            if r == 0.0:
                r, c = 1.0, 1.0
            else:
                c = p / r
            s_ = q / r
            e0 = ai - (aj * c - bj * s_)
            e1 = bi - (bj * c - dj * s_)
            e2 = bi - (aj * s_ + bj * c)
            e3 = di - (bj * s_ + dj * c)
            dist.append(sqrt(v + (((e0 * e0 + e2 * e2) + e1 * e1) + e3 * e3)))
    else:
        dist = euclid
        gap = float(hypot(Gx, Gy))
    g = _gain_arrays(gains)
    floor, nks = float(g.distance_floor), float(g.neg_k_spacing)
    k_target, v_max = float(g.k_target), float(g.v_max)
    stretch = [d - s_ for d, s_ in zip(dist, rest_len)]
    weights = [_npmax(st, 0.0) / _npmax(eu, floor) for st, eu in zip(stretch, euclid)]
    sx = sy = 0.0
    for x, y, w in zip(dx, dy, weights):
        sx += x * w
        sy += y * w
    ux, uy = nks * sx, nks * sy
    radius = pack * hex_packing_radius(int(team_size), 1.0)
    rest = 0.5 * radius
    if gap > rest:
        f = k_target * (gap - rest) / gap
        fx, fy = Gx * f, Gy * f
    else:
        fx, fy = 0.0 * ux, 0.0 * uy
    (ux, uy), (fx, fy) = _cap_pairs(((ux, uy), (fx, fy)), (float(g.cohesion_cap), v_max))
    ux, uy = ux + fx, uy + fy
    tolerance = float(g.contact_tolerance)
    touching = [e for e, st in enumerate(stretch) if st <= tolerance]
    if touching:
        sign = float(gains.roll_sign) if roll_sign is None \
            else float(np.asarray(roll_sign, float).reshape(1)[0])
        ux, uy = _contacts_one(ux, uy, xi, yi, pj, dx, dy, sq, touching, tx, ty, gap, pack,
                               radius, rest, g, sign)
    (ux, uy), = _cap_pairs(((ux, uy),), (v_max,))
    return TeamLaw(np.array([[ux, uy]]), np.array(weights, float), np.array(dist, float),
                   np.zeros(1, int))


def _npmax(x: float, y: float) -> float:
    """``np.maximum(x, y)`` of two floats: ``x`` where ``x > y`` or ``x`` is NaN, else ``y``
    (so +0.0 of -0.0 and 0.0, and ``y`` where ``y`` is NaN; Python's ``max`` differs in both)."""
    return x if x > y or x != x else y


def _npmin(x: float, y: float) -> float:
    """``np.minimum(x, y)`` of two floats (:func:`_npmax`'s rules, mirrored)."""
    return x if x < y or x != x else y


def _root_one(c):
    """``_root_rows`` of one covariance (row-major floats): (S00, S01, S11)."""
    a, b, b2, d = c
    b = 0.5 * (b + b2)
    s = math.sqrt(_npmax(a * d - b * b, 0.0))
    t = math.sqrt(_npmax(a + d + 2.0 * s, 0.0))
    if not t > 0.0:
        t = 1.0
    return (a + s) / t, b / t, (d + s) / t


def _cap_pairs(vectors, caps):
    """:func:`_cap` of each (x, y) of ``vectors`` at its cap of ``caps``, one hypot call."""
    xs, ys = zip(*vectors)
    out = []
    for (x, y), speed, cap in zip(vectors, np.hypot(xs, ys).tolist(), caps):
        if speed > cap:
            f = cap / speed
            x, y = x * f, y * f
        out.append((x, y))
    return out


def _contacts_one(ux, uy, xi, yi, pj, dx, dy, sq, touching, tx, ty, gap, pack, radius, rest,
                  g, sign):
    """:func:`_contacts` of one robot, its disc about (tx, ty), in Python floats."""
    tiny, k_target, v_max = 1e-12, float(g.k_target), float(g.v_max)
    qs = [pj[e] for e in touching]
    bx = [x - xi for x, _ in qs]
    by = [y - yi for _, y in qs]
    ox = [x - tx for x, _ in qs]
    oy = [y - ty for _, y in qs]
    T = len(qs)
    norms = np.hypot(bx + ox, by + oy).tolist()
    sx = sy = 0.0
    for k in range(T):
        nb = _npmax(norms[k], tiny)
        bx[k] /= nb
        by[k] /= nb
        gap_j = norms[T + k]
        pull = _npmin(k_target * _npmax(gap_j - rest, 0.0), v_max)
        m = _npmax(gap_j, tiny)
        push = _npmax(pull * ((ox[k] / m) * bx[k] + (oy[k] / m) * by[k]), 0.0)
        sx += bx[k] * push
        sy += by[k] * push
    ux, uy = ux - sx, uy - sy
    rows = np.array([(-x, -y) for x, y in zip(bx, by)], float).reshape(T, 2)
    F = solve_qp2(rows, np.zeros(T), np.array((ux, uy)), _QP_TOL).u.reshape(2).tolist()
    reach = float(g.outlier_factor) * radius
    if radius <= pack:
        reach = _npmax(reach, radius + 0.25 * pack)
    if not gap > reach:
        return F[0], F[1]
    fu = np.hypot((F[0], ux), (F[1], uy)).tolist()
    if not fu[0] < 0.5 * fu[1]:
        return ux, uy
    sense = _roll_one(ux, uy, dx, dy, sq, pack, sign)
    return ux + uy * (sense * -1.0), uy + ux * (sense * 1.0)


def _roll_one(ux, uy, dx, dy, sq, pack, sign):
    """:func:`_roll_sense` of one jammed robot, in Python floats."""
    reach = ROLL_REACH * pack
    reach *= reach
    crowd = spread = 0.0
    seen = False
    for x, y, v in zip(dx, dy, sq):
        if v <= reach:
            lateral = (x * uy - y * ux) / _npmax(v, 1e-12)
            crowd += lateral
            spread += abs(lateral)
            seen = True
    if not seen or abs(crowd) <= 1e-9 * spread:
        return sign
    return -1.0 if crowd > 0.0 else 1.0


def _formation(p_i, owner, p_j, weights, slots, target, gains):
    """Eq. (S3) consensus on ``m_i - o_i`` with per-edge ``weights`` (and the pin of S3')."""
    n = len(p_i)
    o_i = np.asarray(slots[0], float).reshape(-1, 2)
    o_j = np.asarray(slots[1], float).reshape(-1, 2)
    # Linear consensus in the world frame: it reaches the shape up to a common
    # translation over any connected graph, where the distance law (20) needs a
    # rigid one (and the circle of a large team is not rigid within R_s).
    centre = (p_i - o_i).T                             # (2, n)
    V = (p_j - o_j).T - centre.take(owner, 1)
    U = gains.k_spacing * _sums(owner, n, V * weights)
    if target is not None:
        # A pinned formation (eq. S3'): the centre each robot's slot implies is also
        # pulled to the given centre, so every robot converges to its slot there even
        # while the graph is split; the consensus keeps the shape.
        pin = gains.k_target * (_columns(target, n) - centre)
        U = _cap(U, gains.target_cohesion * gains.v_max) + _cap(pin, gains.v_max)
    return _cap(U, gains.v_max).T.copy()


def _centroid(p_i, owner, p_j, count):
    """Centroid of each robot and its neighbours, ``(m_i + sum_j m_j) / (K + 1)``: (2, n)."""
    return (p_i.T + _sums(owner, len(p_i), p_j.T)) / (count + 1)


def _spacing_law(task, p_i, owner, p_j, D, sq, dist, euclid, gains, spacing, lone_spacing,
                 d_th, target, obstacles, team_size, roll_sign):
    """The 'spacing' rendezvous and target laws (S1, S2, S4, S5), capped at ``v_max``.

    ``D`` (2, E) holds each edge's ``m_i - m_j`` as rows, ``sq`` (E,) its squared length.
    """
    n, E = len(p_i), len(p_j)
    if spacing is None:
        spacing = d_th
    spacing = np.asarray(spacing, float)
    count = np.bincount(owner, minlength=n)
    # The spacing of each robot's packing disc: the mean of its rest lengths.
    if spacing.ndim == 0:
        pack = np.full(n, float(spacing))
    else:
        lone = np.count_nonzero(count) < n
        if lone_spacing is None:
            if np.ndim(d_th) and lone:
                raise ValueError('a robot without neighbours needs lone_spacing where the '
                                 'rest lengths default to a per-edge d_th')
            lone_spacing = d_th if np.ndim(d_th) == 0 else 0.0    # 0.0: not used
        total = np.bincount(owner, weights=spacing, minlength=n)
        if lone:
            has = count > 0
            pack = np.where(has, total / np.where(has, count, 1), lone_spacing)
        else:
            pack = total / count
    # Eq. (S1): springs of rest length s_ij that only pull, w = max(D - s, 0) / |m_i - m_j|
    # (laws.spacing_weights).
    g = _gain_arrays(gains)
    stretch = dist - spacing
    weights = np.maximum(stretch, _ZERO) / np.maximum(euclid, g.distance_floor)
    # k (-sum_j w (m_i - m_j)), as (-k) sum: the same numbers (rounding is odd).
    U = g.neg_k_spacing * _sums(owner, n, D * weights)              # (2, n)
    # The disc the team packs in: for a rendezvous of a known team, N robots about the
    # meeting point; otherwise the robots this one sees, about their centroid.
    disc = task == 'rendezvous' and team_size is not None and target is not None
    if disc:
        unit = hex_packing_radius(int(team_size), 1.0)
    else:
        unit = _unit_radii(int(count.max()) + 1 if n else 1)[count + 1]
    radius = pack * unit                     # the disc's packing radius (m)
    rest = _HALF * radius
    centroid = None
    gap = None
    if target is not None:
        # The team's drift to its goal (the target; for a rendezvous, the meeting
        # point of eq. S5).  A rendezvous pulls each robot to the meeting point
        # itself, so the team packs round about it; a target moves the team's local
        # centroid there: the springs are internal forces, so the packed team travels
        # as one.  The drift stops within half a packing radius, so a goal near a
        # wall does not press the team into it.
        goal = _columns(target, n)
        if task == 'rendezvous':
            G = goal - p_i.T
        else:
            centroid = _centroid(p_i, owner, p_j, count)
            G = goal - centroid
        gap = np.hypot(G[0], G[1])
        far = gap > rest
        pull = g.k_target * (gap - rest)
        if np.count_nonzero(far) == n:
            drift = G * (pull / gap)
        else:
            drift = np.where(far, G * (pull / np.where(far, gap, _ONE)), _ZERO * U)
        # On the way to a target the springs are capped lower than the drift: a team
        # split by an obstacle then goes round it in parts and packs at the target,
        # where equal caps held it straddling the obstacle.
        U = _cap(U, g.cohesion_cap) + _cap(drift, g.v_max)
    if E:
        touching = stretch <= g.contact_tolerance
        if np.count_nonzero(touching):
            if disc:
                # |centre - m_i| of the outlier test is the distance to the meeting point.
                centre = goal
            else:
                centre = _centroid(p_i, owner, p_j, count) if centroid is None else centroid
                gap = None
            sign = (float(gains.roll_sign) if roll_sign is None
                    else np.asarray(roll_sign, float).reshape(n))
            U = _contacts(U, p_i, owner, p_j, D, sq, touching, centre, gap, pack, radius, rest,
                          disc, g, sign)
    if obstacles is not None and np.size(obstacles):
        U = _skirt_obstacles(U, p_i, obstacles, gains)
    return _cap(U, g.v_max).T.copy(), weights


def _contacts(U, p_i, owner, p_j, D, sq, touching, centre, gap, pack, radius, rest, disc, g,
              sign):
    """Eq. (S2): no pushing into touching neighbours, pressing on the robots it leans
    on, and jammed outliers roll around the team.

    Touching neighbours are the edges within ``contact_tolerance`` of their rest
    length.  A robot inside the team it sees (within ``outlier_factor`` hexagonal
    packing radii of ``centre``: the centroid of itself and its neighbours) does not
    push them: ``u`` is projected on the cone ``{v : v . (m_k - m_i) <= 0}``, so a
    packed team rests instead of squeezing its robots into the filter's constraints.
    The tolerance keeps resting robots a little outside the filter's buffered
    margin, where belief jitter would otherwise drive their barriers negative.  An
    outlier whose pull that cone would cut by more than half is jammed: a sideways
    term of the pull's size is added (in the sense of :func:`_roll_sense`) and it
    rolls around the team until it finds a gap.

    ``disc`` (a rendezvous of ``team_size`` robots about ``centre``, the meeting
    point) replaces the visible team in the outlier test, and touching neighbours
    farther from the centre press on this robot with the part of their own pull to
    the centre along the contact, as discs under gravity do: an arch of robots that
    stop where they touch then opens instead of holding the team loose.

    Vectors are columns: ``U`` (2, n) the inputs so far, ``D`` (2, E) each edge's
    ``m_i - m_j`` (``sq`` (E,) its squared length), ``centre`` (2, n) or (2, 1);
    ``gap`` (n,) is ``|centre - m_i|`` where known (else None); per robot (n,):
    ``pack`` the disc's spacing, ``radius`` its packing radius, ``rest = radius / 2``.
    ``g`` holds the gains (:class:`_Gains`).  Only the robots with a touching edge
    change; returns the new ``U``.
    """
    n = U.shape[1]
    te = touching.nonzero()[0]
    to = owner[te]
    P = p_i.T
    Q = p_j.T.take(te, 1)                    # the touching neighbours (2, T)
    B = Q - P.take(to, 1)                    # unit vectors to them
    B /= np.maximum(np.hypot(B[0], B[1]), _TINY)
    if disc:
        out = Q - _at(centre, to)
        gap_j = np.hypot(out[0], out[1])
        pull = np.minimum(g.k_target * np.maximum(gap_j - rest[to], _ZERO), g.v_max)
        # inward = -out / |out|: the pull's part along the contact j -> i, -blocked
        # (the two signs cancel exactly in the products).
        out /= np.maximum(gap_j, _TINY)
        out *= B
        U = U - _sums(to, n, B * np.maximum(pull * (out[0] + out[1]), _ZERO))
    # The cone projection: one QP2 (rows -blocked . v >= 0) per robot, its rows in
    # edge order, padded with ignored rows to the widest robot; a robot without a
    # touching edge has only padding, and the projection returns its input.
    width = int(np.bincount(to).max())
    A = np.zeros((2, width, n))
    A[:, np.arange(len(te)) - np.searchsorted(to, to), to] = -B
    F = _cone_rows(A, U)
    reach = g.outlier_factor * radius
    if disc:
        # A team within one hexagonal shell (N <= 7): a robot resting against its edge
        # is not an outlier, a quarter of a spacing beyond the disc at least (at N = 4
        # the factor alone left three robots rolling for good round a fourth).
        shell = radius <= pack
        reach = np.where(shell, np.maximum(reach, radius + _QUARTER * pack), reach)
    if gap is None:
        C = centre - P
        gap = np.hypot(C[0], C[1])
    outlier = gap > reach
    # (The projection of a robot without rows is its input: never jammed, unchanged.)
    jammed = outlier & (np.hypot(F[0], F[1]) < _HALF * np.hypot(U[0], U[1]))
    F = np.where(outlier, U, F)
    if np.count_nonzero(jammed):
        # The roll: the pull plus the sideways term sense * (-u_y, u_x) of its size
        # (u_x + u_y (-sense) is u_x - sense u_y exactly).
        sense = _roll_sense(U, jammed, owner, D, sq, pack, sign)
        F = np.where(jammed, U + U[::-1] * (sense * _TURN), F)
    return F


#: Signs of the sideways term (-u_y, u_x) of :func:`_contacts`, as a column.
_TURN = np.array([[-1.0], [1.0]])
_TURN.flags.writeable = False

#: Up to this many touching neighbours, :func:`_cone_rows` solves the QP itself.
_DENSE_ROWS = 8


def _cone_projection(A0, A1, u0):
    """``solve_qp2(A, 0, u0).u`` for the cone ``{v : A_k . v >= 0}`` of eq. (S2).

    ``A0``, ``A1`` (m, R): the row normals' components, rows first, of R robots
    (a robot with fewer rows pads with zero rows); ``u0`` (R, 2); returns (R, 2).
    See :func:`_cone_rows`.
    """
    A = np.stack((np.asarray(A0, float), np.asarray(A1, float)))
    return _cone_rows(A, np.asarray(u0, float).T).T.copy()


def _cone_rows(A, U):
    """:func:`_cone_projection` on columns: rows ``A`` (2, m, R), inputs ``U`` (2, R) -> (2, R).

    Bit-identical to :func:`wasser_agent.qp2.solve_qp2` (tested): the same
    candidates (``u0``, the projections ``p_v`` on the rows violated at ``u0``, the
    intersections with the rows violated at ``p_v``), computed with the same
    floating-point operations, the same tolerances and the same choice (the
    feasible candidate of largest cost, ties to the lowest rows), but evaluated
    densely over all row pairs and all R robots at once, which for a few rows costs
    a fraction of the general solver's bookkeeping.  The offsets ``c_k = b_k / |A_k|
    = 0`` drop out exactly (``x - 0.0 == x``), and a row the solver ignores (padding,
    or a robot without rows) gets the normal 0, which makes it hold everywhere and
    never violated, so no mask is needed; a robot whose input satisfies its rows
    keeps it.  More than ``_DENSE_ROWS`` rows (the work grows as rows^3), or a
    non-finite entry, and the whole batch goes to the solver itself.  The x and y
    components of every vector are the rows of one array, one operation for both.
    """
    if A.shape[2] == 1:
        # One robot (an agent's step): solve_qp2's scalar search is the answer itself,
        # for a fraction of the dense work over every pair of rows.
        return solve_qp2(A[:, :, 0].T, np.zeros(A.shape[1]), U[:, 0], _QP_TOL).u.reshape(2, 1)
    tol, ntol = _TOL, _NTOL
    sq = A * A
    norm = np.sqrt(sq[0] + sq[1])
    m, R = norm.shape
    # A non-finite row goes to the solver (which gives that robot u0).  A non-finite
    # u0 needs no test: its |u0| is not finite, no row is violated by more than
    # tol (1 + |u0|), and u0 is kept, as the solver keeps it (so is a huge one whose
    # |u0| overflows: the solver finds every row holds within that tolerance).
    if m > _DENSE_ROWS or not math.isfinite(np.maximum.reduce(norm, None)):
        return solve_qp2(A.transpose(2, 1, 0), np.zeros((R, m)), U.T, _QP_TOL).u.T
    # -(tol + tol |x|) is computed as -tol - tol |x| (the same number: rounding is odd).
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        # qp2's unit rows A / |A|; the rows it ignores (|A| < 1e-12) become 0 / inf = 0.
        A = A / np.where(norm >= _ZERO_ROW_, norm, _INF)
        r = A * U[:, None]
        e = -(r[0] + r[1])                                           # (m, R): -r at u0
        sq = U * U
        # r < -(tol + tol |u0|) at u0
        todo = np.logical_or.reduce(e > tol * np.sqrt(sq[0] + sq[1]) - ntol, 0)
        if not np.count_nonzero(todo):
            return U
        viol = e > _ZERO                                             # (v, R): r_v < 0
        Pv = U[:, None] + e * A                                      # p_v (2, v, R)
        # Candidates of row v (axis 1) with row k (axis 2): (2, v, k, R).
        Av, Ak = A[:, :, None], A[:, None]
        # Every row holds at a point where the least residual does (no NaN here).
        rp = Ak * Pv[:, :, None]
        rp = rp[0] + rp[1]                                           # rows k at p_v
        sq = Pv * Pv
        good_p = viol & (np.minimum.reduce(rp, 1) >= ntol - tol * np.sqrt(sq[0] + sq[1]))
        s = Av * Ak[::-1]
        s = s[0] - s[1]                                              # a_v x a_k
        pair = (rp < _ZERO) & (np.abs(s) > _PARALLEL_) & viol[:, None]
        tau = -rp / s
        c = Av * Ak
        pair &= e[:, None] - (c[0] + c[1]) * (tau / s) >= ntol
        # Candidate points, in qp2's key order along axis 2: p_v, then (v, 0), (v, 1), ...
        # x = p_v + tau t_v with t_v = (-a_v1, a_v0).
        X = np.empty((2, m, m + 1, R))
        X[:, :, 0] = Pv
        x = np.add(Pv[:, :, None], tau * (Av[::-1] * _TURN[:, :, None, None]), out=X[:, :, 1:])
        # The two lines meet at the origin, so x is a rounding error away from it and
        # every row holds there: |a_l . x| <= |x| (1 + 4 eps) for unit rows, within
        # the tolerance tol (1 + |x|) whenever |x| <= tol / 4.  The rows are checked
        # one by one only where that bound does not settle it (near-parallel rows).
        # (A pair's tau is finite, so its |x| is not NaN.)
        sq = x * x
        nx = np.sqrt(sq[0] + sq[1])
        loose = pair & (nx > _QUARTER_TOL)
        if np.count_nonzero(loose):
            rx = A[:, :, None, None] * x[:, None]                    # (2, l, v, k, R)
            rx = rx[0] + rx[1]
            pair &= ~loose | (np.minimum.reduce(rx, 0) >= ntol - tol * nx)
        ee = e * e
        cost = np.empty((m, m + 1, R))
        cost[:, 0] = np.where(good_p, ee, _NINF)
        cost[:, 1:] = np.where(pair, ee[:, None] + tau * tau, _NINF)
    # The largest cost, ties to the first in key order (the lowest v, p_v before v's
    # pairs, then the lowest k): argmax's first maximum.
    cost = cost.reshape(-1, R)
    best = cost.argmax(0)
    t = np.arange(R)
    found = todo & (cost[best, t] > _NINF)
    return np.where(found, X.reshape(2, -1, R)[:, best, t], U)


def _roll_sense(U, jammed, owner, D, sq, pack, tie_sign):
    """Sense (+1 along ``side``, -1 against it) in which each jammed outlier rolls.

    Toward the emptier side: the neighbours within ``ROLL_REACH`` spacings, each
    weighted by its lateral offset over its squared distance, say on which side of
    the pull the team is crowded, and the robot rolls the other way.  Two outliers
    next to each other then roll apart instead of head on, and a team that came
    together long on one axis fills out the other (with senses fixed by id, a
    50-robot rendezvous froze as an ellipse 1.5 times as long as wide).
    ``tie_sign`` (n,) (by id, or one for all) decides when the sides balance.

    ``jammed`` (n,) marks the robots that roll, ``side = (-u_y, u_x)`` with ``U``
    (2, n) their sideways directions; ``D`` (2, E) and ``sq`` (E,) are each edge's
    ``m_i - m_j`` and its squared length.  Returns the senses of all n robots
    (meaningful where jammed).
    """
    n = U.shape[1]
    near = jammed[owner] & (sq <= ((ROLL_REACH * pack) ** 2)[owner])
    e = near.nonzero()[0]
    o = owner[e]
    # (m_j - m_i) . side / |m_j - m_i|^2 with side = (-u_y, u_x).
    lateral = D.take(e, 1) * U[::-1].take(o, 1)
    lateral = (lateral[0] - lateral[1]) / np.maximum(sq[e], _TINY)
    crowd = np.bincount(o, weights=lateral, minlength=n)
    spread = np.bincount(o, weights=np.abs(lateral), minlength=n)
    seen = np.bincount(o, minlength=n) > 0
    tie = ~seen | (np.abs(crowd) <= _NANO * spread)
    return np.where(tie, tie_sign, np.where(crowd > _ZERO, _MINUS_ONE, _ONE))


def _skirt_obstacles(U, p_i, obstacles, gains):
    """Eq. (S4): a robot pulled into an obstacle it touches slides around it instead.

    ``obstacles`` (K, 3) or (n, K, 3) are circles ``(x, y, r)`` whose radius is the
    margin the safety filter keeps.  Within ``contact_tolerance`` of one, the
    component of ``u`` into it is replaced by a tangential one of the same size
    (toward the side ``u`` already leans to; counter-clockwise when head on): the
    filter alone would stop a robot pulled straight at an obstacle for good.  The
    obstacles are visited in order (a loop over those some robot touches,
    vectorised over robots); ``U`` (2, n) in and out.
    """
    n = U.shape[1]
    obstacles = np.asarray(obstacles, float)
    if obstacles.ndim < 3:
        obstacles = np.broadcast_to(obstacles.reshape(-1, 3), (n, obstacles.size // 3, 3))
    # Which robot touches which obstacle depends on the positions only.
    out_x = p_i[:, 0, None] - obstacles[:, :, 0]                     # (n, K)
    out_y = p_i[:, 1, None] - obstacles[:, :, 1]
    d = np.hypot(out_x, out_y)
    touch = (d > 0.0) & ~(d - obstacles[:, :, 2] > gains.contact_tolerance)
    for k in np.flatnonzero(np.logical_or.reduce(touch, 0)):
        act = touch[:, k]
        w = np.where(act, d[:, k], 1.0)
        nx, ny = out_x[:, k] / w, out_y[:, k] / w
        ux, uy = U
        inward = -(ux * nx + uy * ny)
        act = act & ~(inward <= 0.0)
        if not np.count_nonzero(act):
            continue
        side = ux * -ny + uy * nx                                    # u . t, t = (-n_y, n_x)
        side = np.where(np.abs(side) < 1e-9 * np.maximum(1.0, inward), 1.0, side)
        turn = np.copysign(inward, side)
        slid = np.empty((2, n))
        slid[0] = (ux + inward * nx) + turn * -ny
        slid[1] = (uy + inward * ny) + turn * nx
        U = np.where(act, slid, U)
    return U


def team_meeting(meeting, owner, meet_j, has_meet, *, controller, C_i=None, C_j=None):
    """Eq. (S5) for every robot: its meeting-point estimate averaged with its neighbours'.

    Equal-neighbour averaging ``z_i <- (z_i + sum_j z_j) / (K + 1)`` over the
    neighbours that sent an estimate; for the ``'uncertainty'`` controller the
    precision-weighted mean of eq. (U2) (:func:`wasser_agent.uncertainty_law.
    information_meeting`).  Over a graph kept connected every estimate converges
    to one point in the convex hull of the robots' first means (Jadbabaie, Lin and
    Morse 2003), at the rate of the graph's normalized Laplacian.

    Parameters
    ----------
    meeting : array_like, shape (n, 2)
        Each robot's current estimate (m).
    owner : array_like of int, shape (E,)
        Robot of each edge, ascending.
    meet_j : array_like, shape (E, 2)
        The neighbour's estimate of each edge (m); ignored where ``has_meet`` is False.
    has_meet : array_like of bool, shape (E,)
        Whether the neighbour sent one.
    controller : str
        One of :data:`wasser_agent.laws.CONTROLLERS`.
    C_i : array_like, shape (n, 2, 2), optional
        Own covariances (m^2); ``'uncertainty'`` only.
    C_j : array_like, shape (E, 2, 2), optional
        The neighbours' covariances (m^2); ``'uncertainty'`` only.

    Returns
    -------
    numpy.ndarray, shape (n, 2)
        The new estimates (m); unchanged for a robot without any neighbour's.
    """
    meeting = np.asarray(meeting, float).reshape(-1, 2)
    n = len(meeting)
    has = np.asarray(has_meet, bool).reshape(-1)
    o = np.asarray(owner, np.intp).reshape(-1)
    z_j = np.asarray(meet_j, float).reshape(-1, 2)
    if len(has) != len(o):
        raise ValueError(f'has_meet has {len(has)} edges, owner {len(o)}')
    every = np.count_nonzero(has) == len(has)
    if not every:
        o, z_j = o[has], z_j[has]
    if controller == 'uncertainty':
        # Eq. (U2): well-localized robots anchor the meeting point.
        C_j = np.asarray(C_j, float).reshape(-1, 2, 2)
        return _information_meeting(meeting, precision(np.asarray(C_i, float).reshape(-1, 2, 2)),
                                    o, z_j, precision(C_j if every else C_j[has]))
    count = np.bincount(o, minlength=n)
    c1 = count + 1
    new = ((meeting.T + _sums(o, n, z_j.T)) / c1).T.copy()
    if np.count_nonzero(count) == n:
        return new
    return np.where((count > 0)[:, None], new, meeting)


def team_spacing(controller, base, C_i, owner, C_j, R_i=None, R_j=None, *, kappa, buffer,
                 process_noise, sigmas, gamma, dt, belief='ekf'):
    """Rest lengths ``s_ij`` of the 'spacing' law [m] of every edge: the CBF's margin.

    The Wasserstein law knows the covariances, so its robots stop at the margin
    d_eff (8) the filter enforces, ``base + kappa sqrt(lambda_max(C_i + C_j))``;
    the ``'uncertainty'`` controller at the margin with the buffer of the pair's own
    belief jitter, eq. (U1) (:func:`wasser_agent.uncertainty_law.rest_lengths`); the
    baselines at ``base`` (``d_th`` plus the buffer, the look-ahead ``2 l`` and the
    slack), the same for every pair.

    Parameters
    ----------
    controller : str
        One of :data:`wasser_agent.laws.CONTROLLERS`.
    base : float
        The baselines' rest length (m).
    C_i : array_like, shape (n, 2, 2)
        Own belief covariances (m^2).
    owner : array_like of int, shape (E,)
        Robot of each edge, ascending.
    C_j : array_like, shape (E, 2, 2)
        The neighbours' belief covariances (m^2).
    R_i, R_j : array_like, shapes (n, 2, 2) and (E, 2, 2), optional
        Own and the neighbours' fix covariances (m^2); ``'uncertainty'`` only.
    kappa, buffer, process_noise, sigmas, gamma, dt, belief
        As :func:`wasser_agent.uncertainty_law.rest_lengths` (``kappa`` also for
        ``'wasserstein'``).

    Returns
    -------
    float or numpy.ndarray, shape (E,)
        ``base`` itself for ``'distance'`` and ``'gps'`` (a scalar ``spacing`` for
        :func:`team_nominal`), else the rest length of each edge.  A robot without
        edges rests at ``base``: pass ``lone_spacing=base`` to :func:`team_nominal`.
    """
    if controller not in ('wasserstein', 'uncertainty'):
        return base
    owner = np.asarray(owner, np.intp).reshape(-1)
    C_i = np.asarray(C_i, float).reshape(-1, 2, 2)
    C_j = np.asarray(C_j, float).reshape(-1, 2, 2)
    # (take: the same copy as C_i[owner], without fancy indexing's per-row cost.)
    if controller == 'uncertainty':
        # Eq. (U1): the margin with the buffer of the pair's own belief jitter.
        return rest_lengths(C_i.take(owner, 0),
                            np.asarray(R_i, float).reshape(-1, 2, 2).take(owner, 0), C_j,
                            R_j, base=base, buffer=buffer, kappa=kappa,
                            process_noise=process_noise, sigmas=sigmas, gamma=gamma, dt=dt,
                            belief=belief)
    S = C_i.take(owner, 0)
    S += C_j
    return base + kappa * np.sqrt(np.maximum(lambda_max_2x2(S), 0.0))
