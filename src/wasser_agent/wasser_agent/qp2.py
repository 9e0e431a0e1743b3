"""Exact, vectorised solver for the two-variable safety QP.

Every robot's CBF-QP (paper eq. (10) with connectivity, arena boundary and
speed-polygon rows) has only its own planar input ``u`` as variable:

    min_u  1/2 ||u - u0||^2    s.t.   a_k^T u >= b_k,   k = 1..m.      (QP2)

In the plane a strictly convex QP has at most two rows in its active set, so
the optimum is one of finitely many candidates: ``u0`` itself, the
projection of ``u0`` on one constraint line, or the intersection of two
lines.  This module enumerates them and picks the optimum exactly.

Facts used, with unit rows and ``r_k = a_k^T u0 - b_k``:

* Single row ``v``: the projection ``p_v = u0 + e_v a_v`` (``e_v = -r_v``)
  has multiplier ``e_v``, so only rows violated at ``u0`` can be active
  alone.
* Pair ``(i, j)``: the multipliers solve ``G lam = -r`` with the Gram matrix
  ``G``.  If neither row were violated (``r >= 0``), ``lam^T G lam =
  -lam^T r <= 0`` with ``G`` positive definite would force ``lam = 0``; so one
  of them, ``v``, is violated at ``u0``.  Walking from ``p_v`` along line
  ``v`` (unit direction ``t_v``) to line ``j`` gives ``u = p_v + tau t_v``,
  ``tau = -r_j(p_v) / s`` with ``s = a_v x a_j``, and the multipliers
  ``lam_j = tau / s = -r_j(p_v) / s^2`` and ``lam_v = e_v - (a_v^T a_j)
  lam_j``: row ``j`` must be violated at ``p_v``.
* Weak duality: a candidate with multipliers ``>= 0`` is the optimum of the
  relaxation that keeps only its own rows, so its cost is a lower bound on
  the optimal cost ``f*`` and, by strong convexity, ``||u - u*||^2 <= 2 (f*
  - f(u))``.  The optimum is therefore the candidate of *largest* cost among
  those with non-negative multipliers that satisfy every row (a cheaper one
  that passes the feasibility tolerance is a slightly infeasible relaxation,
  e.g. a projection on one of two nearly parallel lines).  If no candidate
  satisfies every row the feasible set is empty: exact detection.

Two implementations of these same steps, with the same floating-point
operations in the same order and so bit-identical results: a NumPy one
vectorised over any leading batch dimensions (a team of robots), and a
scalar one with Python floats for one small problem (one robot), where NumPy's
per-call overhead would dominate.

A caller that builds many problems may scale their rows once itself
(:func:`unit_rows`) and hand them to either path (:func:`_solve_unit`,
:func:`_search`).  The scalar search can take a polygon around the origin
(the speed polygon) apart and skip its rows at points where they provably
hold strictly (:func:`inner_radius2`), and the recovery bisection
(:func:`_bisect_rows`) decides most of its tests by one candidate or by an
infeasibility certificate: shortcuts that give the same answers, not
approximations.
"""

import math
from typing import NamedTuple

import numpy as np

__all__ = ['QP2Result', 'solve_qp2', 'drop_implied']

# A row with |a| below this is the constant constraint 0 >= b.
_ZERO_ROW = 1e-12
# Two unit rows with |sin(angle)| below this count as parallel: their
# intersection is skipped (the projection on either covers a duplicate).  An
# optimum lost this way lies at least tol / _PARALLEL from both projections.
_PARALLEL = 1e-12
# Single problems with at most this many rows take the scalar path (it is
# faster than the batched one up to about 150-200 rows).
_SCALAR_MAX_ROWS = 128


class QP2Result(NamedTuple):
    """Solution of (QP2).

    Attributes
    ----------
    u : numpy.ndarray, shape (..., 2)
        Optimal input [units of ``u0``]; ``u0`` unchanged where infeasible
        (the caller decides what to apply).
    feasible : numpy.ndarray of bool, shape (...)
        Whether some ``u`` satisfies every row within the tolerance.
    active : numpy.ndarray of bool, shape (..., m)
        Rows of the chosen active set (the one or two lines ``u`` lies on).
    lam : numpy.ndarray, shape (..., m)
        KKT multipliers in the caller's row scaling, ``>= 0`` and zero off the
        active set: ``u - u0 = sum_k lam_k a_k`` (those of the objective
        ``||u - u0||^2`` are twice these).
    """

    u: np.ndarray
    feasible: np.ndarray
    active: np.ndarray
    lam: np.ndarray


def solve_qp2(A, b, u0, tol=1e-9) -> QP2Result:
    """Solve ``min ||u - u0||^2  s.t.  A u >= b`` exactly (QP2).

    Parameters
    ----------
    A : array_like, shape (..., m, 2)
        Row normals ``a_k`` in any scaling; a row with ``|a_k| < 1e-12`` is
        the constant constraint ``0 >= b_k``.
    b : array_like, shape (..., m)
        Lower bounds ``b_k`` [units of ``a_k^T u``]; ``-inf`` marks a padding
        row, ignored whatever its ``A``.  Any other row with a NaN or
        infinite entry makes its problem infeasible.
    u0 : array_like, shape (..., 2)
        Unconstrained target, e.g. the nominal velocity [m/s]; a non-finite
        ``u0`` gives an infeasible result.
    tol : float, optional
        Relative feasibility tolerance: row ``k`` holds at ``u`` if
        ``(a_k^T u - b_k) / |a_k| >= -tol (1 + |b_k| / |a_k| + |u|)``.

    Returns
    -------
    QP2Result
        Optimal ``u``, feasibility, active set and multipliers over the
        broadcast leading (batch) dimensions of the inputs.

    Notes
    -----
    ``u0`` is returned when it satisfies every row.  Otherwise the candidates
    are the projections ``p_v`` on rows violated at ``u0`` and the
    intersections ``p_v + tau t_v`` with rows violated at ``p_v`` whose
    multipliers are ``>= -tol``; the optimum is the one of largest cost
    ``||u - u0||^2`` that satisfies every row (module docstring), ties going
    to the lowest row indices.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    if A.ndim < 2 or A.shape[-1] != 2 or u0.shape[-1:] != (2,) or b.shape[-1:] != A.shape[-2:-1]:
        raise ValueError(f'expected A (..., m, 2), b (..., m), u0 (..., 2); got A '
                         f'{A.shape}, b {b.shape}, u0 {u0.shape}')
    m = A.shape[-2]
    if A.ndim == 2 and b.ndim == 1 and u0.ndim == 1 and m <= _SCALAR_MAX_ROWS:
        return _solve_one(A, b, u0, tol)
    batch = np.broadcast_shapes(A.shape[:-2], b.shape[:-1], u0.shape[:-1])
    n = math.prod(batch)
    if A.shape[:-2] != batch:
        A = np.broadcast_to(A, batch + (m, 2))
    if b.shape[:-1] != batch:
        b = np.broadcast_to(b, batch + (m,))
    if u0.shape[:-1] != batch:
        u0 = np.broadcast_to(u0, batch + (2,))
    u, feasible, active, lam = _solve_batch(A.reshape(n, m, 2), b.reshape(n, m),
                                            u0.reshape(n, 2), tol)
    return QP2Result(u.reshape(batch + (2,)), feasible.reshape(batch),
                     active.reshape(batch + (m,)), lam.reshape(batch + (m,)))


# ----------------------------------------------------------------------------- batched path

def _unit_rows(A, b, tol):
    """Scale rows to unit normals: ``a = A / |A|``, ``c = b / |A|``.

    Padding rows (``b = -inf``) and zero rows become ``a = 0, c = -inf``, which
    every ``u`` satisfies.  A zero row with ``b > tol``, and any other row
    with a NaN or infinite entry, makes its problem infeasible: a corrupt
    constraint is never dropped silently.

    Returns
    -------
    a : numpy.ndarray, shape (n, m, 2)
        Unit normals (0 for ignored rows).
    c : numpy.ndarray, shape (n, m)
        Offsets [units of u], ``-inf`` for ignored rows.
    norm : numpy.ndarray, shape (n, m)
        ``|a_k|`` of the caller's rows (1 for ignored rows).
    bad : numpy.ndarray of bool, shape (n,)
        A zero row that no input satisfies.
    """
    norm = np.sqrt(A[..., 0] * A[..., 0] + A[..., 1] * A[..., 1])
    keep = (norm >= _ZERO_ROW) & (norm < np.inf) & (b > -np.inf) & (b < np.inf)
    if keep.all():
        return A / norm[..., None], b / norm, norm, np.zeros(b.shape[0], bool)
    harmless = (b == -np.inf) | ((norm < _ZERO_ROW) & (b <= tol))
    bad = (~keep & ~harmless).any(-1)
    norm = np.where(keep, norm, 1.0)
    a = np.where(keep[..., None], A / norm[..., None], 0.0)
    c = np.where(keep, b / norm, -np.inf)
    return a, c, norm, bad


def _residual(a, c, u):
    """Row residuals ``a_k^T u - c_k``: a (N, m, 2), c (N, m), u (N, 2) -> (N, m)."""
    return a[..., 0] * u[:, 0, None] + a[..., 1] * u[:, 1, None] - c


def _holds(res, slack, u, tol):
    """Scale-aware feasibility: every ``res_k >= -(tol (1 + |c_k|) + tol |u|)``.

    ``slack = tol (1 + |c|)`` per row, shape (N, m); returns (N,) bool.
    """
    tu = tol * np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
    return (res >= -(slack + tu[:, None])).all(-1)


class _Candidates(NamedTuple):
    """Flat list of candidate optima (one entry per candidate)."""

    prob: np.ndarray    # problem index
    key: np.ndarray     # tie-break order: v (m + 1) for p_v, v (m + 1) + 1 + j for pairs
    v: np.ndarray       # row projected on
    j: np.ndarray       # second row (= v for a projection)
    u: np.ndarray       # (N, 2) the point
    lam_v: np.ndarray   # multiplier of row v (unit rows)
    lam_j: np.ndarray   # multiplier of row j (0 for a projection)
    cost: np.ndarray    # ||u - u0||^2
    good: np.ndarray    # satisfies every row


def _candidates(a, c, slack, u0, r, todo, tol):
    """Candidate optima of the unsolved problems, checked against every row.

    Projections ``p_v = u0 + e_v a_v`` on violated rows (``e_v = -r_v > 0``)
    and intersections ``p_v + tau t_v``, ``t_v = (-a_v1, a_v0)``, with rows
    ``j`` violated at ``p_v`` that are not parallel to ``v`` and give ``lam_v
    >= -tol`` (module docstring).  Costs: ``e_v^2`` and ``e_v^2 + tau^2``.
    """
    m = c.shape[1]
    # Gathers by flat index and take: numpy's fancy indexing of rows is slow.
    q, v = np.nonzero((r < 0.0) & todo[:, None])
    qv = q * m + v
    e = -r.take(qv)
    av = a.reshape(-1, 2).take(qv, axis=0)
    av0, av1 = av[:, 0], av[:, 1]
    p = u0.take(q, axis=0) + e[:, None] * av
    aq, cq, sq = a.take(q, axis=0), c.take(q, axis=0), slack.take(q, axis=0)
    res_p = _residual(aq, cq, p)
    s = av0[:, None] * aq[..., 1] - av1[:, None] * aq[..., 0]
    i, j = np.nonzero((res_p < 0.0) & (np.abs(s) > _PARALLEL))
    ij = i * m + j
    s_ij = s.take(ij)
    tau = -res_p.take(ij) / s_ij
    lam_j = tau / s_ij
    aj = aq.reshape(-1, 2).take(ij, axis=0)
    lam_v = e[i] - (av0[i] * aj[:, 0] + av1[i] * aj[:, 1]) * lam_j
    keep = lam_v >= -tol
    if not keep.all():
        i, j, tau, lam_j, lam_v = i[keep], j[keep], tau[keep], lam_j[keep], lam_v[keep]
    x = np.empty((len(i), 2))
    x[:, 0], x[:, 1] = p[i, 0] + tau * -av1[i], p[i, 1] + tau * av0[i]
    res_x = _residual(aq.take(i, axis=0), cq.take(i, axis=0), x)
    good = np.concatenate((_holds(res_p, sq, p, tol),
                           _holds(res_x, sq.take(i, axis=0), x, tol)))
    return _Candidates(
        prob=np.concatenate((q, q[i])),
        key=np.concatenate((v * (m + 1), v[i] * (m + 1) + 1 + j)),
        v=np.concatenate((v, v[i])),
        j=np.concatenate((v, j)),
        u=np.concatenate((p, x)),
        lam_v=np.concatenate((e, lam_v)),
        lam_j=np.concatenate((np.zeros_like(e), lam_j)),
        cost=np.concatenate((e * e, e[i] * e[i] + tau * tau)),
        good=good)


def _best(cand):
    """Index into ``cand`` of each problem's feasible candidate of largest cost.

    Returns ``(prob, idx)``: the problems that have a feasible candidate and
    the chosen entry; ties go to the smallest ``key``.
    """
    idx = np.flatnonzero(cand.good)
    order = idx[np.lexsort((cand.key[idx], -cand.cost[idx], cand.prob[idx]))]
    prob = cand.prob[order]
    first = np.ones(prob.shape, bool)
    first[1:] = prob[1:] != prob[:-1]
    return prob[first], order[first]


def _solve_batch(A, b, u0, tol):
    """(QP2) for a flat batch: A (n, m, 2), b (n, m), u0 (n, 2)."""
    a, c, norm, bad = _unit_rows(A, b, tol)
    return _solve_unit(a, c, u0, tol, bad, norm)


def _solve_unit(a, c, u0, tol, bad=None, norm=None, multipliers=True):
    """:func:`_solve_batch` of rows already scaled as :func:`_unit_rows` scales them.

    ``a`` (n, m, 2) unit normals and ``c`` (n, m) offsets, ignored rows ``a = 0,
    c = -inf``; ``bad`` (n,) marks problems with a row no input satisfies
    (default none) and ``norm`` (n, m) the caller's row norms, which scale the
    multipliers (default 1).  Returns ``u, feasible, active, lam``; ``active``
    and ``lam`` are None unless ``multipliers``.
    """
    n, m = c.shape
    slack = tol * (1.0 + np.abs(c))
    r = _residual(a, c, u0)
    at_u0 = _holds(r, slack, u0, tol)
    if bad is not None:
        at_u0 &= ~bad
    u = u0.copy()
    active = np.zeros((n, m), bool) if multipliers else None
    lam = np.zeros((n, m)) if multipliers else None
    todo = ~at_u0 if bad is None else ~at_u0 & ~bad
    if not todo.any():
        return u, at_u0, active, lam
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        cand = _candidates(a, c, slack, u0, r, todo, tol)
    prob, k = _best(cand)
    u[prob] = cand.u[k]
    feasible = at_u0.copy()
    feasible[prob] = True
    if not multipliers:
        return u, feasible, None, None
    v, j = cand.v[k], cand.j[k]
    lam[prob, v] = cand.lam_v[k]
    lam[prob, j] += cand.lam_j[k]
    active[prob, v] = active[prob, j] = True
    lam = np.maximum(lam, 0.0)
    return u, feasible, active, lam if norm is None else lam / norm


# ----------------------------------------------------------------------------- scalar path

def unit_rows(A0, A1, b, tol):
    """Rows given by components, scaled as the solver scales the rows it keeps.

    The operations of :func:`_unit_rows` and :func:`_scalar_rows`, for callers
    that hand the solver its rows' view themselves (:func:`_search`,
    :func:`_solve_unit`); every row must be one the solver keeps
    (``1e-12 <= |a| < inf``, ``b`` finite).

    Parameters
    ----------
    A0, A1 : numpy.ndarray, shape (...)
        Components of the row normals.
    b : numpy.ndarray, shape (...)
        Lower bounds.
    tol : float
        Feasibility tolerance (:func:`solve_qp2`).

    Returns
    -------
    a0, a1, c, slack, norm : numpy.ndarray, shape (...)
        Unit normals, offsets ``b / |a|``, the rows' feasibility slack
        ``tol (1 + |c|)`` and the norms ``|a|``.
    """
    norm = np.sqrt(A0 * A0 + A1 * A1)
    c = b / norm
    return A0 / norm, A1 / norm, c, tol * (1.0 + np.abs(c)), norm


def inner_radius2(rows):
    """Squared radius of a disc about the origin where every row of ``rows`` holds strictly.

    ``rows`` are :func:`_search` rows ``(k, a0, a1, c, slack, |A|)`` of a polygon
    around the origin (``c < 0``, e.g. the speed polygon).  Inside the disc
    each residual ``a^T p - c >= -c - |a| |p|`` exceeds ``1e-9 |c|``, far above
    its rounding error, so :func:`_search` may skip the rows there.  ``-1``
    (no disc) if some ``c >= 0``.
    """
    if not rows or any(not row[3] < 0.0 for row in rows):
        return -1.0
    radius = min(-row[3] / math.hypot(row[1], row[2]) for row in rows) * (1.0 - 1e-9)
    return radius * radius


def _scalar_rows(A, b, u0, tol):
    """The rows of one problem as Python floats, as :func:`_unit_rows` and :func:`_holds` see them.

    Returns ``(ux, uy, tu, rows, r, bad, at_u0)``: ``rows`` lists ``(k, a0, a1,
    c, slack, |A_k|)`` of the rows that constrain ``u`` and ``r`` their residuals
    at ``u0``; ``bad`` marks a row no input satisfies; ``at_u0`` whether ``u0``
    satisfies every row.
    """
    ux, uy = u0.tolist()
    tu = tol * math.sqrt(ux * ux + uy * uy)
    rows = []   # (k, a0, a1, c, slack, |A_k|) of the rows that constrain u
    r = []      # their residuals at u0
    bad = False
    at_u0 = True
    for k, ((x, y), bk) in enumerate(zip(A.tolist(), b.tolist())):
        nk = math.sqrt(x * x + y * y)
        if _ZERO_ROW <= nk < math.inf and -math.inf < bk < math.inf:
            a0, a1, ck = x / nk, y / nk, bk / nk
            sk = tol * (1.0 + abs(ck))
            rk = a0 * ux + a1 * uy - ck
            rows.append((k, a0, a1, ck, sk, nk))
            r.append(rk)
            at_u0 = at_u0 and rk >= -(sk + tu)
        elif not (bk == -math.inf or (nk < _ZERO_ROW and bk <= tol)):
            bad = True     # as in _unit_rows: 0 >= b > tol, or a NaN / inf entry
    return ux, uy, tu, rows, r, bad, at_u0


def _search(rows, r, ux, uy, tol, first=False, spd=None, r_spd=None, inner2=-1.0):
    """The feasible candidate of largest cost (ties to the lowest key), or None.

    Candidates visited in ``key`` order with a strict ``>`` on the cost, as
    :func:`_best` chooses.  ``first``: return the first feasible candidate met
    instead (None exactly when there is none: a feasibility test).

    ``spd``, ``r_spd``: further rows, after ``rows`` in row order, and their
    residuals at ``u0``: a polygon whose rows all hold strictly at any point
    ``p`` with ``|p|^2 <= inner2`` (:func:`inner_radius2`).  At such a point
    they are neither violated nor partners, so the row passes skip them: the
    same candidates, checks and answer as with ``rows + spd``, in fewer steps.

    Returns ``(x, y, kv, nv, lam_v, kj, nj, lam_j)`` of the candidate (``kj =
    kv``, ``lam_j = 0`` for a projection), the ``k`` and ``|A|`` its rows carry.
    """
    every, r_all = (rows + spd, r + r_spd) if spd else (rows, r)
    # A point outside the inner disc is checked against the polygon first: the
    # same conjunction, and the rows a rejected intersection fails are mostly there.
    outer = spd + rows if spd else rows
    best = None
    best_cost = -math.inf
    for rv, (kv, av0, av1, _, _, nv) in zip(r_all, every):
        if not rv < 0.0:
            continue
        e = -rv
        px, py = ux + e * av0, uy + e * av1
        d2 = px * px + py * py
        tp = tol * math.sqrt(d2)
        # One pass over the rows at p_v: its feasibility, and the rows it
        # violates (the only possible partners j, in row order).
        holds = True
        partners = []
        for kj, a0, a1, cj, sj, nj in (rows if d2 <= inner2 else every):
            rj = a0 * px + a1 * py - cj
            if rj < 0.0:
                partners.append((rj, kj, a0, a1, nj))
                if holds and not rj >= -(sj + tp):
                    holds = False
        ee = e * e
        if holds and ee > best_cost:
            best, best_cost = (px, py, kv, nv, e, kv, nv, 0.0), ee
            if first:
                return best
        for rj, kj, a0, a1, nj in partners:
            s = av0 * a1 - av1 * a0
            if not abs(s) > _PARALLEL:
                continue
            tau = -rj / s
            cost = ee + tau * tau
            if not cost > best_cost:
                continue
            lam_j = tau / s
            lam_v = e - (av0 * a0 + av1 * a1) * lam_j
            if lam_v >= -tol:
                x, y = px + tau * -av1, py + tau * av0
                x2 = x * x + y * y
                tx = tol * math.sqrt(x2)
                for _, b0, b1, cb, sb, _ in (rows if x2 <= inner2 else outer):
                    if not b0 * x + b1 * y - cb >= -(sb + tx):
                        break
                else:
                    best, best_cost = (x, y, kv, nv, lam_v, kj, nj, lam_j), cost
                    if first:
                        return best
    return best


def _candidate_holds(every, r_all, v, j, ux, uy, tol, rows=None, inner2=-1.0):
    """Whether :func:`_search` over ``every`` has candidate ``(v, j)`` and it is feasible.

    ``v``, ``j`` index ``every`` (``j = v``: the projection ``p_v``).  The same
    operations as :func:`_search`, for one candidate: True only if that
    search (``first=True``) would find a feasible candidate.  ``rows``: the
    rows of ``every`` before its polygon rows (:func:`_search`'s ``spd``),
    skipped at points with ``|p|^2 <= inner2``.
    """
    rv = r_all[v]
    if not rv < 0.0:
        return False
    _, av0, av1, _, _, _ = every[v]
    e = -rv
    px, py = ux + e * av0, uy + e * av1
    if j == v:
        d2 = px * px + py * py
        tp = tol * math.sqrt(d2)
        return all(b0 * px + b1 * py - cb >= -(sb + tp) for _, b0, b1, cb, sb, _ in
                   (rows if d2 <= inner2 and rows is not None else every))
    _, a0, a1, cj, _, _ = every[j]
    rj = a0 * px + a1 * py - cj
    if not rj < 0.0:
        return False
    s = av0 * a1 - av1 * a0
    if not abs(s) > _PARALLEL:
        return False
    tau = -rj / s
    lam_j = tau / s
    lam_v = e - (av0 * a0 + av1 * a1) * lam_j
    if not (lam_v >= -tol and e * e + tau * tau > -math.inf):
        return False
    x, y = px + tau * -av1, py + tau * av0
    x2 = x * x + y * y
    tx = tol * math.sqrt(x2)
    return all(b0 * x + b1 * y - cb >= -(sb + tx) for _, b0, b1, cb, sb, _ in
               (rows if x2 <= inner2 and rows is not None else every))


def _solve_one(A, b, u0, tol):
    """(QP2) for one problem with Python floats: the steps of :func:`_solve_batch`.

    Same operations in the same order (``math.sqrt`` and ``np.sqrt`` are both
    correctly rounded), candidates visited in ``key`` order with a strict
    ``>`` on the cost, so the result is bit-identical to the batched path.
    """
    m = b.shape[0]
    ux, uy, _, rows, r, bad, at_u0 = _scalar_rows(A, b, u0, tol)
    u = np.array((ux, uy))
    active = np.zeros(m, bool)
    lam = np.zeros(m)
    if bad or at_u0:
        return QP2Result(u, np.array(not bad), active, lam)
    best = _search(rows, r, ux, uy, tol)
    if best is None:
        return QP2Result(u, np.array(False), active, lam)
    x, y, kv, nv, lam_v, kj, nj, lam_j = best
    if kj == kv:
        lam[kv] = max(lam_v + lam_j, 0.0) / nv
    else:
        lam[kv] = max(lam_v, 0.0) / nv
        lam[kj] = max(lam_j, 0.0) / nj
    active[kv] = active[kj] = True
    return QP2Result(np.array((x, y)), np.array(True), active, lam)


def _relaxed(row, tol, radius):
    """Offset ``c'`` of a row such that ``a^T u < c'`` fails its check at every ``|u| <= radius``.

    :func:`_search` rejects a point ``u`` on row ``(k, a0, a1, c, slack, _)`` when
    the computed ``a0 u_x + a1 u_y - c < -(slack + tol |u|)``; below ``c' = c -
    (slack + tol radius)`` less a margin above the rounding of that residual
    (``< 4e-16 (|a| |u| + |c|)``), it does.
    """
    c = row[3]
    return c - (row[4] + tol * radius) - 1e-14 * (1.0 + radius + abs(c))


def _excluded(rows, lam, radius):
    """Whether ``sum_k lam_k (a_k^T u - c'_k) < 0`` at every ``|u| <= radius`` (Farkas).

    ``rows`` are ``(a0, a1, c')``, ``lam >= 0``: then at every such ``u`` some
    row has ``a_k^T u < c'_k``.  With ``w = sum lam_k a_k`` and ``F = sum lam_k
    c'_k``, the sum is at most ``|w| radius - F``; the margin covers the
    rounding of ``w`` and ``F``.
    """
    wx = wy = f = scale = 0.0
    for (a0, a1, c), lk in zip(rows, lam):
        wx += lk * a0
        wy += lk * a1
        f += lk * c
        scale += lk * (1.0 + abs(c))
    return f - math.hypot(wx, wy) * radius > 1e-12 * (1.0 + radius) * scale


def _proof(rows, radius):
    """``lam`` of :func:`_excluded` for one, two or three rows ``(a0, a1, c')``, or None.

    One row: ``lam = 1`` (the row misses the disc).  Two rows: the combination
    whose normal is smallest in the disc's sense (``lam`` on the two normals with
    ``w`` along neither, i.e. ``a_i + lam a_j`` shortest), which excludes the
    disc if the two half-planes cannot meet inside it along that direction.
    Three rows: the combination with ``w = 0`` (Cramer), if non-negative.
    """
    if len(rows) == 1:
        return (1.0,)
    if len(rows) == 2:
        (a0, a1, _), (b0, b1, _) = rows
        g = a0 * b0 + a1 * b1
        if not g < 0.0:
            return None
        # minimise |a + lam b|^2 = 1 + 2 lam g + lam^2 |b|^2: lam = -g / |b|^2.
        return (1.0, -g / (b0 * b0 + b1 * b1))
    (a0, a1, _), (b0, b1, _), (d0, d1, _) = rows
    det = a0 * b1 - a1 * b0
    if not abs(det) > _PARALLEL:
        return None
    la = (b0 * d1 - b1 * d0) / det
    lb = (d0 * a1 - d1 * a0) / det
    if not (la >= 0.0 and lb >= 0.0):
        return None
    return (la, lb, 1.0)


def _relaxed_rows(every, tol, radius):
    """``(a0, a1, c')`` of every row, ``c'`` the offset of :func:`_relaxed`."""
    slack_r = tol * radius
    return [(a0, a1, c - (sk + slack_r) - 1e-14 * (1.0 + radius + abs(c)))
            for _, a0, a1, c, sk, _ in every]


def _certificate(every, r_all, ux, uy, tol, radius):
    """Rows of ``every`` (one to three indices, with their ``lam``) that exclude the disc.

    Searched among the rows the candidates of :func:`_search` involve: each
    row alone, then each pair ``(v, j)`` of a violated row and a partner
    (:func:`_pair_certificate`).  None if none does.
    """
    rel = _relaxed_rows(every, tol, radius)
    for k, (a0, a1, c) in enumerate(rel):
        if c - math.hypot(a0, a1) * radius > 1e-12 * (1.0 + radius) * (1.0 + abs(c)):
            return (k,), (1.0,)       # _excluded of the row alone
    every_j = range(len(every))
    for v in every_j:
        found = _pair_certificate(every, r_all, rel, v, every_j, ux, uy, radius)
        if found is not None:
            return found
    return None


def _pair_certificate(every, r_all, rel, v, js, ux, uy, radius):
    """The proof of :func:`_certificate` from row ``v`` and a partner among ``js``, or None.

    Only for ``v`` violated at ``u0`` and partners ``j`` violated at ``p_v``:
    the pair's own combination (:func:`_proof`), else the pair with the row
    most violated (relaxed rows ``rel``) at the intersection of their lines.
    """
    rv = r_all[v]
    if not rv < 0.0:
        return None
    _, av0, av1, _, _, _ = every[v]
    rel_v = rel[v]
    e = -rv
    px, py = ux + e * av0, uy + e * av1
    for j in js:
        _, a0, a1, cj, _, _ = every[j]
        rj = a0 * px + a1 * py - cj
        if not rj < 0.0:
            continue
        # _proof of a pair needs g = a_v^T a_j < 0.
        if av0 * a0 + av1 * a1 < 0.0:
            lam = _proof((rel_v, rel[j]), radius)
            if lam is not None and _excluded((rel_v, rel[j]), lam, radius):
                return (v, j), lam
        s = av0 * a1 - av1 * a0
        if not abs(s) > _PARALLEL:
            continue
        tau = -rj / s
        x, y = px + tau * -av1, py + tau * av0
        # The row most violated at x (the first of the smallest, as min() picks).
        k, low = 0, rel[0][0] * x + rel[0][1] * y - rel[0][2]
        for i, (b0, b1, cb) in enumerate(rel):
            val = b0 * x + b1 * y - cb
            if val < low:
                k, low = i, val
        if k == v or k == j:
            continue
        trio = (rel_v, rel[j], rel[k])
        lam = _proof(trio, radius)
        if lam is not None and _excluded(trio, lam, radius):
            return (v, j, k), lam
    return None


def _bisect_rows(fixed, r_fixed, at_fixed, var, ux, uy, tu, tol, steps,
                 spd=None, r_spd=None, inner2=-1.0, radius=None):
    """Bisection of the largest feasible scale ``t`` of the rows ``var`` (one problem).

    ``fixed`` (:func:`_search` rows, ``k`` their index in the list) with their
    residuals ``r_fixed`` at ``u0`` and whether ``u0`` satisfies all of them
    (``at_fixed``, ``spd`` included); ``var`` lists ``(a0, a1, b, |A|)`` of the
    rows scaled to ``t b``; ``spd``, ``r_spd``, ``inner2`` as in
    :func:`_search`, the ``k`` of ``spd[i]`` being ``-1 - i``.  The tests of
    t = 0, then ``steps`` halvings of [0, 1], each keeping the upper half where
    some candidate of the rows at ``t`` is feasible (the rows' order does not
    change that).

    Two shortcuts decide most tests without the search, each exactly:

    * feasible: the candidate that decided the last feasible test still is one
      (the same operations as the search, :func:`_candidate_holds`);
    * infeasible (only with ``radius``: every point farther than ``radius``
      from the origin fails some row of ``spd`` by far more than its
      tolerance): the rows that proved the last infeasible test
      (:func:`_certificate`) still exclude the disc ``|u| <= radius`` at this
      ``t``, so every candidate fails one of them; where the last feasible
      candidate fails, the rows of that candidate are tried as such a proof
      before the search (:func:`_pair_certificate`: a failed test is the
      likelier outcome then, and the proof costs less than the search that
      finds nothing).

    Returns ``t``, or None when infeasible at t = 0.
    """
    nf = len(fixed)
    spd = spd or []
    r_spd = r_spd or []
    warm = []
    # The last certificate: w's norm, the constant part of F and of its scale
    # (:func:`_excluded`), and (index in var, lam) of its scaled rows.
    cert = []

    def certify(every, r_all, hint=None):
        """Keep the rows that prove this test infeasible, if some do (:func:`_certificate`).

        ``hint``: only those of the candidate ``(v, j)`` (indices of ``every``).
        """
        if hint is None:
            found = _certificate(every, r_all, ux, uy, tol, radius)
        else:
            found = _pair_certificate(every, r_all, _relaxed_rows(every, tol, radius), hint[0],
                                      hint[1:], ux, uy, radius)
        if found is None:
            return False
        ks, lam = found
        wx = wy = f = scale = 0.0
        items = []
        for k, lk in zip(ks, lam):
            wx += lk * every[k][1]
            wy += lk * every[k][2]
            if nf <= k < nf + len(var):
                items.append((k - nf, lk))
            else:
                c = _relaxed(every[k], tol, radius)
                f += lk * c
                scale += lk * (1.0 + abs(c))
        cert[:] = [math.hypot(wx, wy), f, scale, items]
        return True

    def feasible(t):
        var_rows, r_var = [], []
        at_u0 = at_fixed
        for k, (a0, a1, bk, nk) in enumerate(var, nf):
            ck = (t * bk) / nk
            sk = tol * (1.0 + abs(ck))
            rk = a0 * ux + a1 * uy - ck
            var_rows.append((k, a0, a1, ck, sk, nk))
            r_var.append(rk)
            if at_u0 and not rk >= -(sk + tu):
                at_u0 = False
        if at_u0:
            return True
        if cert:
            wnorm, f, scale, items = cert
            for i, lk in items:
                _, _, _, ck, sk, _ = var_rows[i]
                c = ck - (sk + tol * radius) - 1e-14 * (1.0 + radius + abs(ck))   # _relaxed
                f += lk * c
                scale += lk * (1.0 + abs(c))
            if f - wnorm * radius > 1e-12 * (1.0 + radius) * scale:
                return False
        rows, r = fixed + var_rows, r_fixed + r_var
        every, r_all = rows + spd, r + r_spd
        if warm:
            if _candidate_holds(every, r_all, *warm, ux, uy, tol, rows, inner2):
                return True
            # The last feasible candidate fails: most often the test is infeasible,
            # and the rows of that candidate prove it at less than a search's cost.
            if radius is not None and certify(every, r_all, warm):
                return False
        best = _search(rows, r, ux, uy, tol, True, spd, r_spd, inner2)
        if best is not None:
            nr = len(rows)
            warm[:] = [k if k >= 0 else nr - 1 - k for k in (best[2], best[5])]
            return True
        if radius is not None and not certify(every, r_all):
            cert[:] = []
        return False

    if not feasible(0.0):
        return None
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _bisect_one(A, b, scaled, u0, tol, steps):
    """Bisection of the largest feasible scale ``t`` of the rows ``scaled`` (one problem).

    The tests of: t = 0, then ``steps`` halvings of [0, 1], each keeping the
    upper half where ``solve_qp2(A, where(scaled, t b, b), u0).feasible``;
    the feasibility test reuses the rows that do not scale and stops at the
    first feasible candidate (:func:`_bisect_rows`), which decides the same.

    Returns ``(t, u)``, ``u`` the optimum at ``t``; ``(0.0, None)`` when
    infeasible at t = 0; ``None`` when a scaled row is one the solver does not
    take as is (zero or non-finite: the caller solves each step instead).
    """
    ux, uy = u0.tolist()
    tu = tol * math.sqrt(ux * ux + uy * uy)
    fixed, r_fixed, var = [], [], []
    at_fixed = True
    for (x, y), bk, sk_ in zip(A.tolist(), b.tolist(), scaled.tolist()):
        nk = math.sqrt(x * x + y * y)
        if _ZERO_ROW <= nk < math.inf and -math.inf < bk < math.inf:
            a0, a1 = x / nk, y / nk
            if sk_:
                var.append((a0, a1, bk, nk))
                continue
            ck = bk / nk
            sk = tol * (1.0 + abs(ck))
            rk = a0 * ux + a1 * uy - ck
            fixed.append((len(fixed), a0, a1, ck, sk, nk))
            r_fixed.append(rk)
            at_fixed = at_fixed and rk >= -(sk + tu)
        elif sk_:
            return None
        elif not (bk == -math.inf or (nk < _ZERO_ROW and bk <= tol)):
            return 0.0, None        # a row no input satisfies, at every t
    lo = _bisect_rows(fixed, r_fixed, at_fixed, var, ux, uy, tu, tol, steps)
    if lo is None:
        return 0.0, None
    sol = _solve_one(A, np.where(scaled, lo * b, b), u0, tol)
    return lo, sol.u


# ----------------------------------------------------------------------------- pre-filter

def drop_implied(A, b, vertices, tol=1e-6):
    """Rows that cannot bind inside a convex polygon.

    Row ``k`` is implied by the polygon ``conv(vertices)`` (for example the
    speed polygon ``|u| <= v_max``, whose facet rows
    ``-c_k^T u >= -v_max cos(pi / n)`` are themselves rows of ``A``) if

        min_v a_k^T v >= b_k + tol (|a_k| (1 + max_v |v|) + |b_k|),

    a linear function attaining its minimum over a polygon at a vertex.
    Dropping such rows leaves the solution of :func:`solve_qp2` unchanged as
    long as the polygon's own rows are kept; ``tol`` should stay well above
    the solver's feasibility tolerance so that a dropped row is never within
    tolerance of binding.

    Parameters
    ----------
    A : array_like, shape (..., m, 2)
        Row normals.
    b : array_like, shape (..., m)
        Lower bounds; ``-inf`` padding rows are reported as implied.
    vertices : array_like, shape (..., p, 2)
        Polygon vertices [units of u].
    tol : float, optional
        Relative margin (dimensionless).

    Returns
    -------
    numpy.ndarray of bool, shape (..., m)
        True for rows that can be dropped.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    vertices = np.asarray(vertices, dtype=float)
    low = (A @ np.swapaxes(vertices, -1, -2)).min(-1)
    radius = np.sqrt((vertices * vertices).sum(-1)).max(-1)[..., None]
    margin = tol * (np.sqrt((A * A).sum(-1)) * (1.0 + radius) + np.abs(b))
    with np.errstate(invalid='ignore'):
        return (low - b >= margin) | (b == -np.inf)
