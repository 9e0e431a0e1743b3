"""Checks on what an agent receives, before any of it reaches the estimator or the laws.

A robot on a real network sees garbage: NaN, broken covariances, ids that do not
exist, a second publisher using someone's id, stamps from the past or the future,
fixes in the wrong frame. Each check returns the reason for a rejection (a short,
stable string the node counts and logs), or None when the value may be used.
"""
import math
from typing import NamedTuple, Optional, Sequence, Tuple

import numpy as np

from wasser_agent.belief import clamp_eigenvalues

#: Largest tolerated lead of a stamp over the receiver's clock [s] (clock skew).
FUTURE_TOLERANCE_S = 1.0
#: Tolerance on |q|^2 - 1 of a fix's orientation quaternion: tf2's normalization
#: tolerance, so a quaternion tf2 would use passes and a zero one never does.
QUATERNION_TOLERANCE = 1e-2

# Plausibility gates (docs/safety.md, "Input plausibility gates"): each reason and the
# SafetyStatus counter ``rejected_<cause>`` it feeds.
INNOVATION = 'fix innovation beyond the chi-square gate'
OUTSIDE_ARENA = 'fix outside the arena'
QUATERNION = 'fix orientation not a unit quaternion'
FIX_COVARIANCE = 'fix covariance beyond the gate'
BELIEF_COVARIANCE = 'belief covariance beyond the gate'
RANGE_MISMATCH = 'belief inconsistent with the measured range'
GATE_CAUSES = {INNOVATION: 'innovation', OUTSIDE_ARENA: 'outside_arena',
               QUATERNION: 'quaternion', FIX_COVARIANCE: 'covariance',
               BELIEF_COVARIANCE: 'covariance', RANGE_MISMATCH: 'range_mismatch'}


class CheckedBelief(NamedTuple):
    """A neighbour belief that passed :func:`check_belief`."""

    mean: np.ndarray       # (2,) [m]
    cov: np.ndarray        # (2, 2) [m^2], lifted to Assumption 1's c_min (never cut)
    fix: np.ndarray        # (2,) [m]
    fix_cov: np.ndarray    # (2, 2) [m^2]
    clamped: bool
    heading: float         # [rad]
    meeting: np.ndarray    # (2,) the sender's meeting-point estimate, eq. (S5) [m]
    #: The values above as ``FLAT`` Python floats (None: not given): what the range gate
    #: and the kernel's edge arrays read, converted once per belief, not per receiver.
    flat: Optional[tuple] = None


#: A belief's values in one tuple of Python floats (CheckedBelief.flat,
#: NeighborBelief.flat): mean (2), covariance (4, row-major), fix (2), fix covariance
#: (4), heading, meeting point (2; NaN for none).
FLAT = 15


def check_covariance(flat: Sequence[float], tol: float = 1e-9) -> Optional[str]:
    """Reason a row-major 2x2 covariance is unusable, or None."""
    c = np.asarray(flat, float)
    if c.shape != (4,):
        return 'non-finite covariance'
    return _covariance_reason(c.tolist(), tol)


def _floats_of(values, n: int) -> bool:
    """Whether ``values`` is a tuple of ``n`` values, taken as Python floats as they are
    (how CdrReader reads a message's float arrays)."""
    return type(values) is tuple and len(values) == n


def _entries4(c):
    """A covariance's 4 row-major entries as Python floats, or None where it is not 4
    values (what :func:`check_covariance` calls non-finite)."""
    if _floats_of(c, 4):
        return c
    c = np.asarray(c, float)
    return c.tolist() if c.shape == (4,) else None


def _covariance_reason(c, tol: float = 1e-9) -> Optional[str]:
    """:func:`check_covariance` of 4 row-major Python floats (None or any other count:
    non-finite)."""
    if c is None or len(c) != 4:
        return 'non-finite covariance'
    a, b, b2, d = c
    isfinite = math.isfinite
    if not (isfinite(a) and isfinite(b) and isfinite(b2) and isfinite(d)):
        return 'non-finite covariance'
    if abs(b - b2) > tol * max(1.0, abs(b), abs(b2)):
        return 'asymmetric covariance'
    # The determinant on the matrix scaled to 1: 1e300 entries must not overflow.
    s = max(abs(a), abs(b), abs(b2), abs(d))
    if a <= 0.0 or d <= 0.0 or (a / s) * (d / s) - (b / s) * (b2 / s) <= 0.0:
        return 'covariance not positive definite'
    return None


def check_stamp(stamp_ns: int, last_ns: Optional[int], now_ns: int) -> Optional[str]:
    """Reason a stamp is unusable: older than the last one used, or far in the future."""
    if last_ns is not None and stamp_ns < last_ns:
        return 'stamp out of order'
    if now_ns > 0 and stamp_ns > now_ns + FUTURE_TOLERANCE_S * 1e9:
        return 'stamp in the future'
    return None


def check_belief(msg, topic_id: int, own_id: int, n_robots: int, frame: str,
                 c_min: float, c_max: float, cov_factor: float = math.inf
                 ) -> Tuple[Optional[CheckedBelief], Optional[str]]:
    """Validate a wasser_msgs/Belief received on robot ``topic_id``'s belief topic.

    Returns ``(checked, None)`` or ``(None, reason)``. A covariance outside
    Assumption 1's bounds is flagged, not rejected: below c_min it is lifted,
    above c_max it is kept (cutting it would shrink the margin d_eff). Beyond
    ``cov_factor`` times those bounds (:func:`covariance_in_gate`) it is rejected.
    """
    return check_belief_values(
        int(msg.robot_id), topic_id, msg.header.frame_id, msg.x, msg.y, msg.fix_x, msg.fix_y,
        msg.heading, msg.meeting_point, msg.covariance, msg.fix_covariance, own_id,
        n_robots, frame, c_min, c_max, cov_factor)


def check_belief_values(rid: int, topic_id: int, frame_id: str, x: float, y: float,
                        fix_x: float, fix_y: float, heading: float, meeting, cov, fix_cov,
                        own_id: int, n_robots: int, frame: str, c_min: float, c_max: float,
                        cov_factor: float = math.inf
                        ) -> Tuple[Optional[CheckedBelief], Optional[str]]:
    """:func:`check_belief` of a belief given by its fields, in Python floats:
    ``meeting`` its 2 values, ``cov`` and ``fix_cov`` their 4 row-major entries each
    (a TeamBeliefs row needs no message of its own; any array-like is taken as
    check_belief took the message's)."""
    if rid == own_id:
        return None, 'another publisher uses this robot id'
    if rid >= n_robots:
        return None, 'unknown robot id'
    if rid != topic_id:
        return None, 'robot id does not match its topic'
    if frame_id != frame:
        return None, 'wrong frame'
    isfinite = math.isfinite
    if not (isfinite(x) and isfinite(y) and isfinite(fix_x) and isfinite(fix_y)):
        return None, 'non-finite mean'
    if not isfinite(heading):
        return None, 'non-finite heading'
    mx, my = meeting if _floats_of(meeting, 2) else \
        np.asarray(meeting, float).reshape(2).tolist()
    if not (isfinite(mx) and isfinite(my)):
        return None, 'non-finite meeting point'
    cov, fix_cov = _entries4(cov), _entries4(fix_cov)
    reason = _covariance_reason(cov) or _covariance_reason(fix_cov)
    if reason:
        return None, reason
    lo, hi = _eigenvalues_floats(*cov)
    flo, fhi = _eigenvalues_floats(*fix_cov)
    if not (lo >= c_min / cov_factor and hi <= cov_factor * c_max
            and flo >= c_min / cov_factor and fhi <= cov_factor * c_max):
        return None, BELIEF_COVARIANCE
    C = np.array(cov, float).reshape(2, 2)
    if lo < c_min:
        C, _ = clamp_eigenvalues(C, c_min, math.inf)
    F = np.array(fix_cov, float).reshape(2, 2)
    x, y, fix_x, fix_y, heading = float(x), float(y), float(fix_x), float(fix_y), float(heading)
    mx, my = float(mx), float(my)
    return CheckedBelief(np.array((x, y)), C, np.array((fix_x, fix_y)), F,
                         bool(lo < c_min or hi > c_max), heading, np.array((mx, my)),
                         (x, y, *C.ravel().tolist(), fix_x, fix_y, *F.ravel().tolist(), heading,
                          mx, my)), None


def _covariance_reasons(c: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """:func:`check_covariance` of each row of ``c`` (n, 4): reason per row, '' if usable."""
    out = np.full(len(c), '', dtype=object)
    with np.errstate(all='ignore'):
        a, b, b2, d = c.T
        s = np.max(np.abs(c), axis=1)
        s1 = np.where(s > 0.0, s, 1.0)
        not_pd = (a <= 0.0) | (d <= 0.0) | ((a / s1) * (d / s1) - (b / s1) * (b2 / s1) <= 0.0)
        asym = np.abs(b - b2) > tol * np.maximum(1.0, np.maximum(np.abs(b), np.abs(b2)))
    out[not_pd] = 'covariance not positive definite'
    out[asym] = 'asymmetric covariance'
    out[~np.all(np.isfinite(c), axis=1)] = 'non-finite covariance'
    return out


def _eigenvalue_rows(c: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`eigenvalues_2x2` of each row of ``c`` (n, 4), bit for bit (``math.hypot``)."""
    a, b, b2, d = c.T
    half = 0.5 * a + 0.5 * d
    rad = np.array([math.hypot(p, q) for p, q in
                    zip((0.5 * a - 0.5 * d).tolist(), (0.5 * b + 0.5 * b2).tolist())])
    return half - rad, half + rad


def check_belief_rows(robot_id, frame_id: Sequence[str], x, y, cov, heading, fix_x, fix_y,
                      fix_cov, meeting, own_id: int, n_robots: int, frame: str,
                      c_min: float, c_max: float, cov_factor: float = math.inf
                      ) -> Tuple[list, np.ndarray, np.ndarray]:
    """:func:`check_belief` of n beliefs in column form, each from its own robot's topic.

    Arrays over the beliefs: ``robot_id``, ``x``, ``y``, ``heading``, ``fix_x``,
    ``fix_y`` (n,), ``cov``, ``fix_cov`` (n, 4) row-major, ``meeting`` (n, 2).
    Returns ``(reasons, cov, clamped)``: per belief the reason :func:`check_belief`
    gives (the same precedence) or None, the (n, 2, 2) covariances with those below
    c_min lifted, and the ``clamped`` flags (meaningful where the reason is None).
    """
    rid = np.asarray(robot_id, np.int64)
    n = len(rid)
    cov = np.asarray(cov, float).reshape(n, 4)
    fix_cov = np.asarray(fix_cov, float).reshape(n, 4)
    meeting = np.asarray(meeting, float).reshape(n, 2)
    values = np.empty((n, 4))
    for k, v in enumerate((x, y, fix_x, fix_y)):
        values[:, k] = np.asarray(v, float).reshape(n)      # one value per belief
    heading = np.asarray(heading, float)
    good = _all_good(rid, frame_id, values, heading, meeting, cov, fix_cov, own_id, n_robots,
                     frame, c_min, c_max, cov_factor) if n else None
    if good is not None:
        lo, hi = good
        clamped = (lo < c_min) | (hi > c_max)
        cov2 = cov.reshape(n, 2, 2).copy()
        for i in np.flatnonzero(lo < c_min):
            cov2[i], _ = clamp_eigenvalues(cov2[i], c_min, math.inf)
        return [None] * n, cov2, clamped
    reasons = np.full(n, '', dtype=object)
    # From the last check to the first, so the first failing one is what stays.
    with np.errstate(all='ignore'):
        lo, hi = _eigenvalue_rows(cov)
        flo, fhi = _eigenvalue_rows(fix_cov)
        in_gate = ((lo >= c_min / cov_factor) & (hi <= cov_factor * c_max)
                   & (flo >= c_min / cov_factor) & (fhi <= cov_factor * c_max))
    reasons[~in_gate] = BELIEF_COVARIANCE
    fix_reason = _covariance_reasons(fix_cov)
    reasons[fix_reason != ''] = fix_reason[fix_reason != '']
    cov_reason = _covariance_reasons(cov)
    reasons[cov_reason != ''] = cov_reason[cov_reason != '']
    reasons[~np.all(np.isfinite(meeting), axis=1)] = 'non-finite meeting point'
    reasons[~np.isfinite(heading)] = 'non-finite heading'
    reasons[~np.all(np.isfinite(values), axis=1)] = 'non-finite mean'
    reasons[np.array([f != frame for f in frame_id], bool)] = 'wrong frame'
    reasons[rid >= n_robots] = 'unknown robot id'
    reasons[rid == own_id] = 'another publisher uses this robot id'
    clamped = (lo < c_min) | (hi > c_max)
    cov2 = cov.reshape(n, 2, 2).copy()
    for i in np.flatnonzero((lo < c_min) & (reasons == '')):
        cov2[i], _ = clamp_eigenvalues(cov2[i], c_min, math.inf)
    return [r or None for r in reasons.tolist()], cov2, clamped


def _all_good(rid, frame_id, values, heading, meeting, cov, fix_cov, own_id, n_robots, frame,
              c_min, c_max, cov_factor, tol: float = 1e-9):
    """The eigenvalues (lo, hi) of the covariances ``cov`` (n, 4) when every belief of
    :func:`check_belief_rows` passes every check, else None: the common case in a few
    array operations, with the same tests (:func:`_covariance_reasons`, the gate).

    Every number is finite where their sum is (a sum that overflows only sends the
    beliefs to the checks one by one), so no test below meets a NaN.
    """
    if not all(f == frame for f in frame_id):
        return None
    n = len(cov)
    both = np.concatenate((cov, fix_cov))
    if not (math.isfinite(np.add.reduce(values, None) + np.add.reduce(heading)
                          + np.add.reduce(meeting, None) + np.add.reduce(both, None))
            and int(np.maximum.reduce(rid)) < n_robots and own_id not in rid.tolist()):
        return None
    a, b, b2, d = both.T
    if not min(np.minimum.reduce(a), np.minimum.reduce(d)) > 0.0:
        return None
    with np.errstate(all='ignore'):       # b - b2 may overflow: then asymmetric
        s = np.maximum.reduce(np.abs(both), axis=1)   # > 0: s1 of _covariance_reasons
        if np.logical_or.reduce((a / s) * (d / s) - (b / s) * (b2 / s) <= 0.0) or \
                np.logical_or.reduce(np.abs(b - b2) > tol * np.maximum(
                    1.0, np.maximum(np.abs(b), np.abs(b2)))):
            return None
    lo, hi = _eigenvalue_rows(both)
    if not (np.minimum.reduce(lo) >= c_min / cov_factor
            and np.maximum.reduce(hi) <= cov_factor * c_max):
        return None
    return lo[:n], hi[:n]


def check_fix(frame_id: str, frame: str, x: float, y: float, cov6: Sequence[float],
              heading: float) -> Optional[str]:
    """Reason a PoseWithCovarianceStamped fix is unusable, or None."""
    if frame_id != frame:
        return 'fix in the wrong frame'
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(heading)):
        return 'non-finite fix'
    c = np.asarray(cov6, float).reshape(36).tolist()    # 6x6 row-major
    reason = _covariance_reason((c[0], c[1], c[6], c[7]))
    if reason:
        return 'fix ' + reason
    if not (math.isfinite(c[35]) and c[35] > 0.0):
        return 'fix heading variance not positive'
    return None


def clean_detections(ids: Sequence[int], own_id: int, n_robots: int) -> Tuple[list, int]:
    """Detected ids that exist and are not this robot, sorted and unique; and how many dropped."""
    kept = sorted({i for i in map(int, ids) if 0 <= i < n_robots and i != own_id})
    return kept, len(ids) - len(kept)


def inflate_for_age(cov: np.ndarray, age_s: float, v_max: float,
                    c_max: float = math.inf) -> np.ndarray:
    """Covariance of a belief ``age_s`` old: the robot may have moved v_max * age since.

    Adds (v_max * age)^2 I, so the safety filter keeps a silent neighbour at a margin
    that grows with how long it has been silent, up to Assumption 1's ``c_max`` (an
    unbounded margin would soon make every QP near it infeasible).
    """
    grow = (v_max * max(age_s, 0.0)) ** 2
    grown = cov + grow * np.eye(2)
    if math.isfinite(c_max):
        lam, U = np.linalg.eigh(grown)
        grown = (U * np.minimum(lam, max(c_max, float(lam.min())))) @ U.T
    return grown


# -- plausibility gates ------------------------------------------------------------


def chi2_survival(x: float, dof: int) -> float:
    """P(X > x) for X ~ chi-square with an integer ``dof`` >= 1, in closed form.

    S_1(x) = erfc(sqrt(x/2)), S_2(x) = exp(-x/2) and
    S_{k+2}(x) = S_k(x) + (x/2)^{k/2} exp(-x/2) / Gamma(k/2 + 1).
    """
    if x <= 0.0:
        return 1.0
    h = 0.5 * x
    s, k = (math.erfc(math.sqrt(h)), 1) if dof % 2 else (math.exp(-h), 2)
    while k < dof:
        s += math.exp(0.5 * k * math.log(h) - h - math.lgamma(0.5 * k + 1.0))
        k += 2
    return s


def chi2_quantile(alpha: float, dof: int) -> float:
    """The chi-square(``dof``) quantile of 1 - alpha, so that P(X > q) = alpha.

    Bisection on :func:`chi2_survival` to a relative 1e-12; ``alpha = 0`` gives inf
    (a gate that never fires). For dof = 2 it is -2 ln(alpha).
    """
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f'alpha must be in [0, 1), not {alpha!r}')
    if alpha == 0.0:
        return math.inf
    lo, hi = 0.0, 1.0
    while chi2_survival(hi, dof) > alpha:
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2_survival(mid, dof) > alpha else (lo, mid)
    return 0.5 * (lo + hi)


def eigenvalues_2x2(cov) -> Tuple[float, float]:
    """Eigenvalues (lo, hi) of the symmetric part of a 2x2 matrix, without overflow.

    ``(a + c)/2 -/+ hypot((a - c)/2, b)`` in Python floats: entries up to 1e308
    give finite eigenvalues and no numpy overflow warning.
    """
    return _eigenvalues_floats(*np.asarray(cov, float).reshape(4).tolist())


def _eigenvalues_floats(a: float, b: float, b2: float, c: float) -> Tuple[float, float]:
    """:func:`eigenvalues_2x2` of the row-major entries (Python floats)."""
    half = 0.5 * a + 0.5 * c
    rad = math.hypot(0.5 * a - 0.5 * c, 0.5 * b + 0.5 * b2)
    return half - rad, half + rad


def covariance_in_gate(cov, c_min: float, c_max: float, factor: float) -> bool:
    """Whether every eigenvalue of ``cov`` [m^2] lies in [c_min / factor, factor c_max].

    Assumption 1's bounds widened by ``factor`` >= 1: a covariance outside them is
    not a localization a robot could have (with c_max = 0.01 m^2 and factor 1e3, a
    standard deviation above 3.2 m, the arena's size, or below 32 um).
    """
    lo, hi = eigenvalues_2x2(cov)
    return bool(lo >= c_min / factor and hi <= factor * c_max)


def check_quaternion(x: float, y: float, z: float, w: float,
                     tol: float = QUATERNION_TOLERANCE) -> Optional[str]:
    """Reason an orientation quaternion is unusable (| |q|^2 - 1 | > tol), or None."""
    n2 = float(x) * x + float(y) * y + float(z) * z + float(w) * w
    return None if abs(n2 - 1.0) <= tol else QUATERNION


def outside_arena(x: float, y: float, arena: Sequence[float], margin: float) -> bool:
    """Whether a fix (x, y) [m] lies outside ``arena`` (xmin, xmax, ymin, ymax) by > margin."""
    xmin, xmax, ymin, ymax = arena
    return not (xmin - margin <= x <= xmax + margin and ymin - margin <= y <= ymax + margin)


def range_bound(cov_i, cov_j, range_noise: float, q3: float, slack: float = 0.0) -> float:
    """Largest honest | ||m_j - m_i|| - r_ij | [m]: the range gate of two beliefs.

    With independent estimate errors e_i ~ N(0, C_i), e_j ~ N(0, C_j) and a range
    error b ~ N(0, sigma_r^2), the triangle inequality gives
    | ||m_j - m_i|| - r_ij | <= ||a|| + |b| with a = e_j - e_i ~ N(0, C_i + C_j), and
    Cauchy-Schwarz ||a|| + |b| <= sqrt(lambda + sigma_r^2) sqrt(a^T (C_i + C_j)^-1 a
    + b^2 / sigma_r^2), lambda = lambda_max(C_i + C_j); the last root is chi-square
    with 3 dof. So the bound ``sqrt(q3 (lambda + sigma_r^2)) + slack``, q3 the
    chi-square(3) quantile of 1 - alpha, is exceeded with probability <= alpha.
    ``slack`` [m] covers motion between the stamps of the beliefs and the range.
    """
    a, b, b2, d = (p + q for p, q in zip(np.asarray(cov_i, float).ravel().tolist(),
                                         np.asarray(cov_j, float).ravel().tolist()))
    return range_bound_floats(a, b, b2, d, range_noise, q3, slack)


def range_bound_floats(a: float, b: float, b2: float, d: float, range_noise: float,
                       q3: float, slack: float = 0.0) -> float:
    """:func:`range_bound` from the entries (row-major, Python floats) of C_i + C_j."""
    # eigenvalues_2x2's larger root, in Python floats (the same sums).
    lam = (0.5 * a + 0.5 * d) + math.hypot(0.5 * a - 0.5 * d, 0.5 * b + 0.5 * b2)
    return math.sqrt(q3 * (lam + range_noise ** 2)) + slack


def check_range(mean_i, cov_i, mean_j, cov_j, measured: float, range_noise: float,
                q3: float, slack: float = 0.0) -> Optional[str]:
    """Reason a neighbour's claimed mean is inconsistent with the measured range, or None.

    See :func:`range_bound`; ``measured`` is r_ij [m] from this robot's range sensor.
    """
    (xj, yj), (xi, yi) = (np.asarray(m, float).tolist() for m in (mean_j, mean_i))
    claimed = math.hypot(xj - xi, yj - yi)
    if abs(claimed - measured) > range_bound(cov_i, cov_j, range_noise, q3, slack):
        return RANGE_MISMATCH
    return None


def detection_ranges(ids: Sequence[int], ranges: Sequence[float], own_id: int,
                     n_robots: int) -> dict:
    """Measured range [m] per detected id; empty when the sensor gives no ranges.

    Only ids :func:`clean_detections` keeps, with a finite range >= 0; when an id
    appears twice, its first range.
    """
    if len(ranges) != len(ids):
        return {}
    out = {}
    for j, r in zip(ids, ranges):
        j, r = int(j), float(r)
        if 0 <= j < n_robots and j != own_id and j not in out and math.isfinite(r) \
                and r >= 0.0:
            out[j] = r
    return out
