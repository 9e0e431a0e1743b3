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

Equations: (2)-(6), (20)-(21) of the paper; (S1)-(S5) of ``docs/safety.md``;
(U1)-(U2) of ``docs/uncertainty_law.md``.  Pure numpy, no ROS.
"""
from typing import NamedTuple

import numpy as np

from .barriers import lambda_max_2x2
from .gaussian import bures_sq
from .laws import (CONTROLLERS, TASKS, LawGains, _check_name, _guarded, _slots_required,
                   spacing_weights, target_attraction)
from .packing import hex_packing_radius
from .qp2 import _PARALLEL, _ZERO_ROW, solve_qp2
from .uncertainty_law import _edge_pair_weights, _information_meeting, precision, rest_lengths

__all__ = ['TeamLaw', 'team_nominal', 'team_meeting', 'team_spacing']

#: Feasibility tolerance of the QP2 of eq. (S2) (``solve_qp2``'s default).
_QP_TOL = 1e-9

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


def _sum_vectors(owner, n, v):
    """``sum_e v_e`` over each robot's edges, in edge order: (E, 2) -> (n, 2)."""
    out = np.empty((n, 2))
    out[:, 0] = np.bincount(owner, weights=v[:, 0], minlength=n)
    out[:, 1] = np.bincount(owner, weights=v[:, 1], minlength=n)
    return out


def _rendezvous_sum(owner, n, weights, diff):
    """Consensus sums ``-sum_j w_ij (m_i - m_j)`` of eqs. (2), (5) and (S1), shape (n, 2)."""
    return -_sum_rows(owner, n, weights, diff)


def _formation_sum(owner, n, diff, dist, d_des, weights, distance_floor):
    """Eq. (20): ``-sum_j w_ij (D_ij - d_des_ij) (m_i - m_j) / max(D_ij, floor)``, (n, 2)."""
    scale = np.asarray(weights, float) * (dist - np.asarray(d_des, float))
    return -_sum_rows(owner, n, scale / np.maximum(dist, distance_floor), diff)


def _norms(v):
    """``hypot`` of the rows of ``v`` (..., 2)."""
    return np.hypot(v[..., 0], v[..., 1])


def _cap(u, speed_cap):
    """Scale the rows of ``u`` (n, 2) longer than ``speed_cap`` (m/s) down to it."""
    speed = _norms(u)
    over = speed > speed_cap
    if not over.any():
        return u
    return np.where(over[:, None], u * (speed_cap / np.where(over, speed, 1.0))[:, None], u)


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


def _as_rows(x, n):
    """A (2,) or (n, 2) array as (n, 2) (a read-only view for a shared one)."""
    x = np.asarray(x, float)
    return np.broadcast_to(x, (n, 2)) if x.ndim == 1 else x


def team_nominal(controller, task, p_i, C_i, owner, p_j, C_j, *, gains=LawGains(), d_th,
                 d_des=None, target=None, spacing=None, lone_spacing=None, slots=None,
                 obstacles=None, team_size=None, roll_sign=None) -> TeamLaw:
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
    if E and (owner[0] < 0 or owner[-1] >= n or (owner[1:] < owner[:-1]).any()):
        raise ValueError(f'owner must be ascending in [0, {n})')
    diff = p_i[owner] - p_j                      # m_i - m_j of each edge
    wasserstein = controller == 'wasserstein'
    if wasserstein:
        if C_i is None or C_j is None:
            raise ValueError("controller 'wasserstein' needs C_i and C_j")
        C_i = np.asarray(C_i, dtype=float).reshape(-1, 2, 2)
        C_j = np.asarray(C_j, dtype=float).reshape(-1, 2, 2)
    # ||m_i - m_j|| as numpy.linalg.norm and gaussian.w2 evaluate it (the squares'
    # sum, then the root), so W2 of equal covariances is the Euclidean distance exactly.
    sq = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]
    euclid = np.sqrt(sq)
    dist = np.sqrt(sq + bures_sq(C_i[owner], C_j)) if wasserstein else euclid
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
        u, weights = _spacing_law(task, p_i, owner, p_j, diff, dist, euclid, gains, spacing,
                                  lone_spacing, d_th, target, obstacles, team_size, roll_sign)
        return TeamLaw(u, weights, dist, np.zeros(n, int))

    # The paper's laws ('uncertainty' has none there: its baseline, 'distance').
    if task == 'formation':
        weights, saturated = _guarded(dist, d_th, gains.weight_floor, gains.w_max)
        u = _formation_sum(owner, n, diff, dist, d_des, weights, gains.distance_floor)
    else:
        if controller == 'gps':
            weights, saturated = np.ones(E), None
        else:
            weights, saturated = _guarded(dist, d_th, gains.weight_floor, gains.w_max)
        u = _rendezvous_sum(owner, n, weights, diff)
    u = gains.k_consensus * u
    if task == 'target':
        u = u + target_attraction(p_i, target, gains.k_target, gains.target_speed_cap)
    n_sat = (np.zeros(n, int) if saturated is None
             else np.bincount(owner[saturated], minlength=n))
    return TeamLaw(u, weights, dist, n_sat)


def _formation(p_i, owner, p_j, weights, slots, target, gains):
    """Eq. (S3) consensus on ``m_i - o_i`` with per-edge ``weights`` (and the pin of S3')."""
    n = len(p_i)
    o_i = np.asarray(slots[0], float).reshape(-1, 2)
    o_j = np.asarray(slots[1], float).reshape(-1, 2)
    # Linear consensus in the world frame: it reaches the shape up to a common
    # translation over any connected graph, where the distance law (20) needs a
    # rigid one (and the circle of a large team is not rigid within R_s).
    centre_i = p_i - o_i
    u = gains.k_spacing * _sum_rows(owner, n, weights, (p_j - o_j) - centre_i[owner])
    if target is not None:
        # A pinned formation (eq. S3'): the centre each robot's slot implies is also
        # pulled to the given centre, so every robot converges to its slot there even
        # while the graph is split; the consensus keeps the shape.
        pin = gains.k_target * (np.asarray(target, float) - centre_i)
        u = _cap(u, gains.target_cohesion * gains.v_max) + _cap(pin, gains.v_max)
    return _cap(u, gains.v_max)


def _spacing_law(task, p_i, owner, p_j, diff, dist, euclid, gains, spacing, lone_spacing,
                 d_th, target, obstacles, team_size, roll_sign):
    """The 'spacing' rendezvous and target laws (S1, S2, S4, S5), capped at ``v_max``."""
    n, E = len(p_i), len(p_j)
    if spacing is None:
        spacing = d_th
    spacing = np.asarray(spacing, float)
    count = np.bincount(owner, minlength=n)
    # The spacing of each robot's packing disc: the mean of its rest lengths.
    if spacing.ndim == 0:
        pack = np.full(n, float(spacing))
    else:
        has = count > 0
        if lone_spacing is None:
            if np.ndim(d_th) and not has.all():
                raise ValueError('a robot without neighbours needs lone_spacing where the '
                                 'rest lengths default to a per-edge d_th')
            lone_spacing = d_th if np.ndim(d_th) == 0 else 0.0    # 0.0: not used
        pack = np.where(has, np.bincount(owner, weights=spacing, minlength=n)
                        / np.where(has, count, 1), lone_spacing)
    weights = spacing_weights(dist, euclid, spacing, gains.distance_floor)
    u = gains.k_spacing * _rendezvous_sum(owner, n, weights, diff)
    # The disc the team packs in: for a rendezvous of a known team, N robots about the
    # meeting point; otherwise the robots this one sees, about their centroid.
    disc = task == 'rendezvous' and team_size is not None and target is not None
    if disc:
        unit = np.full(n, hex_packing_radius(int(team_size), 1.0))
    else:
        unit = _unit_radii(int(count.max()) + 1 if n else 1)[count + 1]
    centroid = None
    if target is not None:
        # The team's drift to its goal (the target; for a rendezvous, the meeting
        # point of eq. S5).  A rendezvous pulls each robot to the meeting point
        # itself, so the team packs round about it; a target moves the team's local
        # centroid there: the springs are internal forces, so the packed team travels
        # as one.  The drift stops within half a packing radius, so a goal near a
        # wall does not press the team into it.
        if task == 'rendezvous':
            here = p_i
        else:
            centroid = (p_i + _sum_vectors(owner, n, p_j)) / (count + 1)[:, None]
            here = centroid
        to_goal = np.asarray(target, float) - here
        gap = _norms(to_goal)
        rest = 0.5 * (pack * unit)
        far = gap > rest
        drift = np.where(far[:, None],
                         (gains.k_target * (gap - rest) / np.where(far, gap, 1.0))[:, None]
                         * to_goal, 0.0 * u)
        # On the way to a target the springs are capped lower than the drift: a team
        # split by an obstacle then goes round it in parts and packs at the target,
        # where equal caps held it straddling the obstacle.
        u = _cap(u, gains.target_cohesion * gains.v_max) + _cap(drift, gains.v_max)
    if E:
        touching = dist - spacing <= gains.contact_tolerance
        if touching.any():
            if centroid is None and not disc:
                centroid = (p_i + _sum_vectors(owner, n, p_j)) / (count + 1)[:, None]
            centre = _as_rows(target, n) if disc else centroid
            sign = (np.full(n, float(gains.roll_sign)) if roll_sign is None
                    else np.asarray(roll_sign, float).reshape(n))
            u = _contacts(u, p_i, owner, p_j, touching, centre, pack, unit, disc, gains, sign)
    if obstacles is not None and np.size(obstacles):
        u = _skirt_obstacles(u, p_i, obstacles, gains)
    return _cap(u, gains.v_max), weights


def _contacts(u, p_i, owner, p_j, touching, centre, pack, unit, disc, gains, sign):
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

    Only the robots with a touching edge change; ``unit`` (n,) is the unit-spacing
    packing radius of each robot's disc, ``pack`` (n,) its spacing.
    """
    n = len(p_i)
    te = np.flatnonzero(touching)
    to = owner[te]
    blocked = p_j[te] - p_i[to]              # unit vectors to the touching neighbours
    blocked = blocked / np.maximum(_norms(blocked), 1e-12)[:, None]
    if disc:
        out = p_j[te] - centre[to]
        gap_j = _norms(out)
        rest = 0.5 * (pack[to] * unit[to])
        pull = np.minimum(gains.k_target * np.maximum(gap_j - rest, 0.0), gains.v_max)
        # inward = -out / |out|: the pull's part along the contact j -> i, -blocked
        # (the two signs cancel exactly in the products).
        outward = out / np.maximum(gap_j, 1e-12)[:, None]
        along = pull * (outward[:, 0] * blocked[:, 0] + outward[:, 1] * blocked[:, 1])
        u = u - _sum_rows(to, n, np.maximum(along, 0.0), blocked)
    # The cone projection: one QP2 (rows -blocked . v >= 0) per robot with touching
    # edges, its rows in edge order, padded with ignored rows to the widest robot.
    rows = np.bincount(to, minlength=n)
    robots = np.flatnonzero(rows)
    rows = rows[robots]
    width = int(rows.max())
    which = np.repeat(np.arange(len(robots)), rows)
    slot = np.arange(len(te)) - np.repeat(np.cumsum(rows) - rows, rows)
    A0 = np.zeros((width, len(robots)))
    A1 = np.zeros((width, len(robots)))
    A0[slot, which] = -blocked[:, 0]
    A1[slot, which] = -blocked[:, 1]
    u_r = u[robots]
    free = _cone_projection(A0, A1, u_r)
    radius = pack[robots] * unit[robots]
    reach = gains.outlier_factor * radius
    if disc:
        # A team within one hexagonal shell (N <= 7): a robot resting against its edge
        # is not an outlier, a quarter of a spacing beyond the disc at least (at N = 4
        # the factor alone left three robots rolling for good round a fourth).
        shell = radius <= pack[robots]
        reach = np.where(shell, np.maximum(reach, radius + 0.25 * pack[robots]), reach)
    outlier = _norms(centre[robots] - p_i[robots]) > reach
    jammed = outlier & (_norms(free) < 0.5 * _norms(u_r))
    new = np.where(outlier[:, None], u_r, free)
    if jammed.any():
        u_j = u_r[jammed]
        side = np.empty_like(u_j)
        side[:, 0] = -u_j[:, 1]
        side[:, 1] = u_j[:, 0]
        sense = _roll_sense(side, robots[jammed], p_i, owner, p_j, pack, sign)
        new[jammed] = u_j + sense[:, None] * side
    u = u.copy()
    u[robots] = new
    return u


#: Up to this many touching neighbours, :func:`_cone_projection` solves the QP itself.
_DENSE_ROWS = 8


def _cone_projection(A0, A1, u0):
    """``solve_qp2(A, 0, u0).u`` for the cone ``{v : A_k . v >= 0}`` of eq. (S2).

    ``A0``, ``A1`` (m, R): the row normals' components, rows first, of R robots
    (a robot with fewer rows pads with zero rows, which the solver ignores as it
    does any ``0 >= 0``); ``u0`` (R, 2).  Bit-identical to
    :func:`wasser_agent.qp2.solve_qp2` (tested): the same candidates (``u0``, the
    projections ``p_v`` on the rows violated at ``u0``, the intersections with the
    rows violated at ``p_v``), computed with the same floating-point operations, the
    same tolerances and the same choice (the feasible candidate of largest cost,
    ties to the lowest rows), but evaluated densely over all row pairs, which for a
    few rows costs a fraction of the general solver's bookkeeping.  The offsets
    ``c_k = b_k / |A_k| = 0`` drop out exactly (``x - 0.0 == x``), and a row the
    solver ignores gets the normal 0, which makes it hold everywhere and never
    violated, so no mask is needed.  More than ``_DENSE_ROWS`` rows (the work grows
    as rows^3), or a non-finite entry, and the whole batch goes to the solver itself.
    """
    tol = _QP_TOL
    norm = np.sqrt(A0 * A0 + A1 * A1)
    if len(A0) > _DENSE_ROWS or not (np.isfinite(norm).all() and np.isfinite(u0).all()):
        A = np.stack((A0.T, A1.T), -1)
        return solve_qp2(A, np.zeros(A.shape[:2]), u0, tol).u
    # qp2's unit rows A / |A|; the rows it ignores (|A| < 1e-12) become 0 / inf = 0.
    norm = np.where(norm >= _ZERO_ROW, norm, np.inf)
    a0, a1 = A0 / norm, A1 / norm
    ux, uy = u0[:, 0], u0[:, 1]
    r = a0 * ux + a1 * uy                                            # (m, R) at u0
    todo = (r < -(tol + tol * np.sqrt(ux * ux + uy * uy))).any(0)
    out = u0.copy()
    if not todo.any():
        return out
    a0, a1, r, ux, uy = a0[:, todo], a1[:, todo], r[:, todo], ux[todo], uy[todo]
    viol = r < 0.0                                                   # (v, T)
    e = -r
    p0 = ux + e * a0
    p1 = uy + e * a1
    k0, k1 = a0[:, None], a1[:, None]                                # rows k: (k, 1, T)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        # Every row holds at a point where the least residual does (no NaN here).
        rp = k0 * p0 + k1 * p1                                       # (k, v, T) at p_v
        good_p = viol & (rp.min(0) >= -(tol + tol * np.sqrt(p0 * p0 + p1 * p1)))
        s = a0 * k1 - a1 * k0
        pair = viol & (rp < 0.0) & (np.abs(s) > _PARALLEL)
        tau = -rp / s
        pair &= e - (a0 * k0 + a1 * k1) * (tau / s) >= -tol
        x0 = p0 + tau * -a1                                          # (k, v, T)
        x1 = p1 + tau * a0
        # The two lines meet at the origin, so x is a rounding error away from it and
        # every row holds there: |a_l . x| <= |x| (1 + 4 eps) for unit rows, within
        # the tolerance tol (1 + |x|) whenever |x| <= tol / 4.  The rows are checked
        # one by one only where that bound does not settle it (near-parallel rows).
        nx = np.sqrt(x0 * x0 + x1 * x1)
        loose = pair & ~(nx <= 0.25 * tol)
        if loose.any():
            rx = k0[:, None] * x0 + k1[:, None] * x1                 # (l, k, v, T)
            pair &= ~loose | (rx.min(0) >= -(tol + tol * nx))
        good_x = pair
        ee = e * e
        cost_p = np.where(good_p, ee, -np.inf)                       # (v, T)
        cost_x = np.where(good_x, ee + tau * tau, -np.inf)           # (k, v, T)
    # The largest cost, then qp2's key order: the lowest v, p_v before v's pairs
    # (v, 0), (v, 1), ...
    top = np.maximum(cost_p.max(0), cost_x.max((0, 1)))
    hit_x = cost_x == top
    hit_p = cost_p == top
    v = np.argmax(hit_p | hit_x.any(0), 0)
    t = np.arange(len(ux))
    on_p = hit_p[v, t]
    k = np.argmax(hit_x[:, v, t], 0)
    pick = np.empty((len(t), 2))
    pick[:, 0] = np.where(on_p, p0[v, t], x0[k, v, t])
    pick[:, 1] = np.where(on_p, p1[v, t], x1[k, v, t])
    found = top > -np.inf
    out[todo] = np.where(found[:, None], pick, out[todo])
    return out


def _roll_sense(side, jammed, p_i, owner, p_j, pack, tie_sign):
    """Sense (+1 along ``side``, -1 against it) in which each jammed outlier rolls.

    Toward the emptier side: the neighbours within ``ROLL_REACH`` spacings, each
    weighted by its lateral offset over its squared distance, say on which side of
    the pull the team is crowded, and the robot rolls the other way.  Two outliers
    next to each other then roll apart instead of head on, and a team that came
    together long on one axis fills out the other (with senses fixed by id, a
    50-robot rendezvous froze as an ellipse 1.5 times as long as wide).
    ``tie_sign`` (n,) (by id) decides when the sides balance.

    ``jammed`` (J,) are the batch indices of the robots that roll, ascending, and
    ``side`` (J, 2) their sideways directions; returns the senses (J,).
    """
    n = len(p_i)
    side_n = np.zeros((n, 2))
    side_n[jammed] = side
    mine = np.zeros(n, bool)
    mine[jammed] = True
    edges = np.flatnonzero(mine[owner])
    o = owner[edges]
    rel = p_j[edges] - p_i[o]
    d2 = rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]
    near = d2 <= (ROLL_REACH * pack[o]) ** 2
    o, rel, d2 = o[near], rel[near], d2[near]
    s = side_n[o]
    lateral = (rel[:, 0] * s[:, 0] + rel[:, 1] * s[:, 1]) / np.maximum(d2, 1e-12)
    crowd = np.bincount(o, weights=lateral, minlength=n)[jammed]
    spread = np.bincount(o, weights=np.abs(lateral), minlength=n)[jammed]
    seen = np.bincount(o, minlength=n)[jammed] > 0
    tie = ~seen | (np.abs(crowd) <= 1e-9 * spread)
    return np.where(tie, tie_sign[jammed], np.where(crowd > 0.0, -1.0, 1.0))


def _skirt_obstacles(u, p_i, obstacles, gains):
    """Eq. (S4): a robot pulled into an obstacle it touches slides around it instead.

    ``obstacles`` (K, 3) or (n, K, 3) are circles ``(x, y, r)`` whose radius is the
    margin the safety filter keeps.  Within ``contact_tolerance`` of one, the
    component of ``u`` into it is replaced by a tangential one of the same size
    (toward the side ``u`` already leans to; counter-clockwise when head on): the
    filter alone would stop a robot pulled straight at an obstacle for good.  The
    obstacles are visited in order (a loop over the few K, vectorised over robots).
    """
    obstacles = np.asarray(obstacles, float)
    if obstacles.ndim < 3:
        obstacles = np.broadcast_to(obstacles.reshape(-1, 3), (len(p_i), obstacles.size // 3, 3))
    for k in range(obstacles.shape[1]):
        ob = obstacles[:, k]
        out = p_i - ob[:, :2]
        d = _norms(out)
        act = (d > 0.0) & ~(d - ob[:, 2] > gains.contact_tolerance)
        if not act.any():
            continue
        nrm = out / np.where(act, d, 1.0)[:, None]
        inward = -(u[:, 0] * nrm[:, 0] + u[:, 1] * nrm[:, 1])
        act &= ~(inward <= 0.0)
        if not act.any():
            continue
        t0, t1 = -nrm[:, 1], nrm[:, 0]
        side = u[:, 0] * t0 + u[:, 1] * t1
        side = np.where(np.abs(side) < 1e-9 * np.maximum(1.0, inward), 1.0, side)
        turn = np.copysign(inward, side)
        slid = np.stack(((u[:, 0] + inward * nrm[:, 0]) + turn * t0,
                         (u[:, 1] + inward * nrm[:, 1]) + turn * t1), -1)
        u = np.where(act[:, None], slid, u)
    return u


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
    o = np.asarray(owner, np.intp).reshape(-1)[has]
    z_j = np.asarray(meet_j, float).reshape(-1, 2)[has]
    if controller == 'uncertainty':
        # Eq. (U2): well-localized robots anchor the meeting point.
        p_j = precision(np.asarray(C_j, float).reshape(-1, 2, 2)[has])
        return _information_meeting(meeting, precision(np.asarray(C_i, float).reshape(-1, 2, 2)),
                                    o, z_j, p_j)
    count = np.bincount(o, minlength=n)
    new = (meeting + _sum_vectors(o, n, z_j)) / (count + 1)[:, None]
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
    if controller == 'uncertainty':
        # Eq. (U1): the margin with the buffer of the pair's own belief jitter.
        return rest_lengths(C_i[owner], np.asarray(R_i, float).reshape(-1, 2, 2)[owner], C_j,
                            R_j, base=base, buffer=buffer, kappa=kappa,
                            process_noise=process_noise, sigmas=sigmas, gamma=gamma, dt=dt,
                            belief=belief)
    return base + kappa * np.sqrt(np.maximum(lambda_max_2x2(C_i[owner] + C_j), 0.0))
