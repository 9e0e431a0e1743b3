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


class CheckedBelief(NamedTuple):
    """A neighbour belief that passed :func:`check_belief`."""

    mean: np.ndarray       # (2,) [m]
    cov: np.ndarray        # (2, 2) [m^2], lifted to Assumption 1's c_min (never cut)
    fix: np.ndarray        # (2,) [m]
    fix_cov: np.ndarray    # (2, 2) [m^2]
    clamped: bool
    heading: float         # [rad]
    meeting: np.ndarray    # (2,) the sender's meeting-point estimate, eq. (S5) [m]


def check_covariance(flat: Sequence[float], tol: float = 1e-9) -> Optional[str]:
    """Reason a row-major 2x2 covariance is unusable, or None."""
    c = np.asarray(flat, float)
    if c.shape != (4,) or not np.all(np.isfinite(c)):
        return 'non-finite covariance'
    if abs(c[1] - c[2]) > tol * max(1.0, abs(c[1]), abs(c[2])):
        return 'asymmetric covariance'
    if c[0] <= 0.0 or c[3] <= 0.0 or c[0] * c[3] - c[1] * c[2] <= 0.0:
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
                 c_min: float, c_max: float) -> Tuple[Optional[CheckedBelief], Optional[str]]:
    """Validate a wasser_msgs/Belief received on robot ``topic_id``'s belief topic.

    Returns ``(checked, None)`` or ``(None, reason)``. A covariance outside
    Assumption 1's bounds is flagged, not rejected: below c_min it is lifted,
    above c_max it is kept (cutting it would shrink the margin d_eff).
    """
    rid = int(msg.robot_id)
    if rid == own_id:
        return None, 'another publisher uses this robot id'
    if rid >= n_robots:
        return None, 'unknown robot id'
    if rid != topic_id:
        return None, 'robot id does not match its topic'
    if msg.header.frame_id != frame:
        return None, 'wrong frame'
    values = (msg.x, msg.y, msg.fix_x, msg.fix_y)
    if not all(math.isfinite(v) for v in values):
        return None, 'non-finite mean'
    if not math.isfinite(msg.heading):
        return None, 'non-finite heading'
    meeting = np.asarray(msg.meeting_point, float).reshape(2)
    if not np.all(np.isfinite(meeting)):
        return None, 'non-finite meeting point'
    reason = check_covariance(msg.covariance) or check_covariance(msg.fix_covariance)
    if reason:
        return None, reason
    cov = np.asarray(msg.covariance, float).reshape(2, 2)
    lam = np.linalg.eigvalsh(0.5 * (cov + cov.T))
    clamped = bool(lam[0] < c_min or lam[-1] > c_max)
    if lam[0] < c_min:
        cov, _ = clamp_eigenvalues(cov, c_min, math.inf)
    fix_cov = np.asarray(msg.fix_covariance, float).reshape(2, 2)
    return CheckedBelief(np.array([msg.x, msg.y]), cov, np.array([msg.fix_x, msg.fix_y]),
                         fix_cov, clamped, float(msg.heading), meeting), None


def check_fix(frame_id: str, frame: str, x: float, y: float, cov6: Sequence[float],
              heading: float) -> Optional[str]:
    """Reason a PoseWithCovarianceStamped fix is unusable, or None."""
    if frame_id != frame:
        return 'fix in the wrong frame'
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(heading)):
        return 'non-finite fix'
    c = np.asarray(cov6, float).reshape(6, 6)
    reason = check_covariance(c[:2, :2].reshape(4))
    if reason:
        return 'fix ' + reason
    if not (math.isfinite(c[5, 5]) and c[5, 5] > 0.0):
        return 'fix heading variance not positive'
    return None


def clean_detections(ids: Sequence[int], own_id: int, n_robots: int) -> Tuple[list, int]:
    """Detected ids that exist and are not this robot, sorted and unique; and how many dropped."""
    kept = sorted({int(i) for i in ids if 0 <= int(i) < n_robots and int(i) != own_id})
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
