"""Beliefs of any set of robots at once: the plausibility gates and the unicycle EKF.

:class:`TeamBelief` holds the belief ``mu_i = N(m_i, C_i)`` (Sec. III-A) of n
robots as arrays and steps any subset of them: the same gates, filter and
counters as one robot's :meth:`wasser_agent.agent_core.AgentCore.on_fix` over a
:class:`wasser_agent.belief.BeliefEstimator` (filterpy's EKF with the unicycle
model of eq. (1)), written out in closed form by components.

Batch invariance: every quantity of robot i is computed from robot i's arrays
alone by elementwise numpy operations (2x2 and 3x3 products written as sums of
elementwise products, in a fixed order), so a robot's numbers are bit-identical
whether it is stepped alone or with others.  Against filterpy the numbers agree
to rounding (its 2x2 inverse is LAPACK's, here the adjugate).

Speed (the team step must fit in 1 ms at n = 10): the state is stored
component-major, ``(3, n)`` for x and ``(3, 3, n)`` for P (``x`` and ``P`` are
transposed views of it), so that a matrix entry of all robots is one contiguous
row and a stacked 3x3 product a few numpy calls whatever n.  The common step
(every robot ready, every fix through every gate) checks the gates of the whole
batch at once and updates the stored rows in place; anything else takes the
general path, which selects rows and calls the same kernels, so both paths give
the same bits.  Counts across robots (``np.count_nonzero``) only choose between
the paths, never enter a number.  The products drop the factors' exact zeros
and keep their exact ones as additions, so the numbers are those of the full
3x3 products, bit for bit (up to the sign of an exact zero).

Pure numpy, no ROS import, no randomness.  ``config`` is duck-typed (an
:class:`wasser_agent.agent_core.AgentConfig`): this module must not import
agent_core, which will import the team kernel that imports this module.
"""
import math
from typing import Optional

import numpy as np

from wasser_agent.belief import Belief, _check_spd
from wasser_agent.inputs import (FIX_COVARIANCE, INNOVATION, OUTSIDE_ARENA, chi2_quantile,
                                 covariance_in_gate)
from wasser_agent.unicycle import wrap_angle

__all__ = ['TeamBelief', 'FixRejected', 'OK', 'REFUSED', 'RESET', 'FIRST_REFUSED', 'INVALID',
           'NOT_READY']


class FixRejected(ValueError):
    """A plausibility gate refused a robot's first fix (``reason`` names the gate)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


#: Status of a row of :meth:`TeamBelief.fuse` / :meth:`TeamBelief.predict`.
OK = 0             # the fix was used (EKF update, or the first fix initialised the filter)
REFUSED = 1        # a gate refused the fix (rejection names it): the prediction is kept
RESET = 2          # the innovation streak reached gate_reset_after: re-initialised from it
FIRST_REFUSED = 3  # a gate refused the first fix (per robot: FixRejected(rejection))
INVALID = 4        # invalid input (per robot: ValueError(error)); see fuse for the state
NOT_READY = 5      # predict of a robot without a belief yet (no fix fused)

# Messages of the per-robot code's ValueErrors (belief.py, agent_core.py).
_FIRST_INVALID = 'first fix must be finite with a positive heading variance'
_Z_INVALID = 'z must be a finite array of shape (2,)'
_R_INFINITE = 'R must be finite'
_HEADING_INVALID = 'heading fix needs a finite theta and a finite var > 0'
_STEP_INFINITE = 'v, omega and dt must be finite'
_NOT_READY = 'no belief before the first fix'

# A computed eigenvalue this close to a bound (relative to the matrix's scale) is
# recomputed with math.hypot, as the per-robot code does: np.hypot and math.hypot
# differ in the last bit for ~0.2 % of arguments, which must not flip a decision.
_NEAR = 1e-13

# Constants as 0-d arrays: in small elementwise operations numpy takes them up
# faster than Python floats (same values, so the same results).
_C = np.array
_HALF, _ONE, _TWO, _ZERO = _C(0.5), _C(1.0), _C(2.0), _C(0.0)
_PI, _TWO_PI, _NEG_PI = _C(math.pi), _C(2.0 * math.pi), _C(-math.pi)
_NEAR0, _COND = _C(_NEAR), _C(1e-8)
# Component-major constants, shape (rows, cols, 1): they broadcast over the robots.
_EYE = np.eye(3)[:, :, None]
_ADJ_SIGN = np.array(((1.0, -1.0), (-1.0, 1.0)))[:, :, None]
_F_SIGN = np.array((-1.0, 1.0))[:, None]


def _wrap(a):
    """:func:`wasser_agent.unicycle.wrap_angle` of a float array, bit for bit, to (-pi, pi].

    Its formula, with the rare correction (mod() rounding up to exactly 2 pi)
    applied only where it is needed instead of by np.where.
    """
    w = _PI - np.mod(_PI - a, _TWO_PI)
    low = w <= _NEG_PI
    if np.count_nonzero(low):   # (count_nonzero: a cheaper any() of a bool array)
        w[low] += _TWO_PI
    return w


def _mm(A, B):
    """Stacked product ``A @ B`` of component-major (m, p, k) and (p, q, k) arrays.

    ``out[i, j] = sum_l A[i, l] * B[l, j]``, a sum of p elementwise products in
    index order, never BLAS: each robot's product is computed alike whatever the
    batch.  Robot r's matrices are ``A[:, :, r]``, ``B[:, :, r]``.
    """
    terms = A[:, :, None] * B                      # terms[i, l, j] = A[i, l] B[l, j]
    out = terms[:, 0] + terms[:, 1]
    for j in range(2, A.shape[1]):
        out += terms[:, j]
    return out


def _t(A):
    """Transpose of each matrix of a component-major stack (m, p, k) -> (p, m, k)."""
    return A.transpose(1, 0, 2)


def _finite(A):
    """Whether every entry of A is finite (of the whole batch: it only picks a formula).

    The products below drop the terms with a factor's exact zero.  Where every
    other factor of those terms is finite, that changes no number (x + 0 * y is
    x); where one is not, the full product has 0 * inf = nan, so the kernels
    check the intermediate those factors enter and then take the full products.
    """
    return np.count_nonzero(np.isfinite(A)) == A.size


def _matrix(k, cols, last):
    """Component-major (3, 3, k) matrices: columns 0 and 1 ``cols``, column 2 ``last``."""
    A = np.empty((3, 3, k))
    A[:, :2] = cols
    A[:, 2] = last
    return A


def _eig_refresh(a, c, off):
    """Eigenvalues (lo, hi) of [[a, off], [off, c]] by BeliefEstimator._refresh's formula."""
    half = _HALF * (a + c)
    rad = np.hypot(_HALF * (a - c), off)
    return half - rad, half + rad, half, rad


def _lift(a, c, off, lo, hi, c_min):
    """The 2x2 covariance with its eigenvalues lifted to c_min (eq. (12)), never cut.

    :func:`wasser_agent.belief.clamp_eigenvalues` with bounds ``[c_min, inf)``,
    batched: ``U diag(max(lam, c_min)) U^T`` with the eigenvector of the larger
    eigenvalue ``(cos phi, sin phi)``, ``phi = atan2(2 off, a - c) / 2``.

    Returns
    -------
    c00, c01, c11 : ndarray, shape (k,)
    """
    phi = 0.5 * np.arctan2(2.0 * off, a - c)
    cp, sp = np.cos(phi), np.sin(phi)
    l1 = np.maximum(lo, c_min)
    l2 = np.maximum(hi, c_min)
    return (l2 * (cp * cp) + l1 * (sp * sp), (l2 - l1) * (cp * sp),
            l2 * (sp * sp) + l1 * (cp * cp))


def _predict_rows(X, P, v, omega, dt, Q):
    """EKF time update in place of component-major blocks X (3, k), P (3, 3, k).

    The mean by :func:`wasser_agent.unicycle.unicycle_step`, then ``F P F^T + Q``
    with ``F = I + f02 e_0 e_2^T + f12 e_1 e_2^T``, ``f02 = -v sin(theta) dt``,
    ``f12 = v cos(theta) dt`` (the mean's steps), then ``0.5 (M + M^T)``: rows 0
    and 1 of ``F P`` and the upper-left block of ``F P F^T`` as stacked products,
    those with F's zeros dropped and its ones kept as the entries themselves
    (row 2 of ``F P`` is P's; (0, 2) and (1, 2) of ``F P F^T`` are those of
    ``F P``, (2, 2) is P's).  P must be symmetric (it always is).  ``v``,
    ``omega`` (k,) are the commands, ``dt`` a 0-d array and ``Q`` the process
    noise, component-major (3, 3, 1).
    """
    th = X[2]
    step = np.empty((2, len(th)))
    np.cos(th, out=step[0])
    np.sin(th, out=step[1])
    step = v * step * dt                           # (dx, dy) = (f12, -f02)
    F = step[::-1] * _F_SIGN                       # (f02, f12)
    FP = P[:2] + F[:, None] * P[2]                 # rows 0, 1 of F P
    X[:2] += step
    X[2] = _wrap(th + omega * dt)
    if not _finite(FP):                            # an overflow (see _finite)
        Fm = _matrix(F.shape[1], _EYE[:, :2], _EYE[:, 2])
        Fm[:2, 2] = F
        M = _mm(_mm(Fm, P), _t(Fm)) + Q
        np.multiply(_HALF, M + _t(M), out=P)
        return
    M = FP[:, :2] + FP[:, 2, None] * F             # [:2, :2] of F P F^T
    M += Q[:2, :2]
    np.multiply(_HALF, M + _t(M), out=P[:2, :2])
    # (0, 2), (1, 2) and (2, 2) are symmetric: their halving is the identity but
    # for an overflow of the sum, which the full symmetrisation keeps.
    P[:2, 2] = P[2, :2] = _HALF * (FP[:, 2] + FP[:, 2])
    p22 = P[2, 2] + Q[2, 2]
    P[2, 2] = _HALF * (p22 + p22)


def _predict_one(X, P, v, omega, dt, Q) -> bool:
    """:func:`_predict_rows` of a block of one robot (k = 1), in Python floats.

    The same operations in the same order on the same numbers (IEEE sums and
    products, ``np.cos``/``np.sin`` of the same argument, ``np.mod``'s remainder
    as Python's ``%`` computes it), so the same bits; False, with nothing written,
    where the products overflow (``_predict_rows`` then takes its full form).
    ``v``, ``omega``, ``dt`` are floats, ``Q`` the (3, 3, 1) process noise.
    """
    th = float(X[2, 0])
    cs = np.empty(3)                               # the heading, its cosine and sine
    cs[0] = th
    np.cos(cs[:1], out=cs[1:2])
    np.sin(cs[:1], out=cs[2:3])
    dx = v * float(cs[1]) * dt                     # f12
    dy = v * float(cs[2]) * dt                     # -f02
    f02, f12 = dy * -1.0, dx * 1.0
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = P[:, :, 0].tolist()
    fp00, fp01, fp02 = p00 + f02 * p20, p01 + f02 * p21, p02 + f02 * p22
    fp10, fp11, fp12 = p10 + f12 * p20, p11 + f12 * p21, p12 + f12 * p22
    if not math.isfinite(fp00 + fp01 + fp02 + fp10 + fp11 + fp12):
        return False
    x0, x1 = float(X[0, 0]), float(X[1, 0])
    X[0, 0], X[1, 0] = x0 + dx, x1 + dy
    X[2, 0] = _wrap_one(th + omega * dt)
    m00 = fp00 + fp02 * f02 + float(Q[0, 0, 0])
    m01 = fp01 + fp02 * f12 + float(Q[0, 1, 0])
    m10 = fp10 + fp12 * f02 + float(Q[1, 0, 0])
    m11 = fp11 + fp12 * f12 + float(Q[1, 1, 0])
    P[0, 0, 0], P[1, 1, 0] = 0.5 * (m00 + m00), 0.5 * (m11 + m11)
    P[0, 1, 0], P[1, 0, 0] = 0.5 * (m01 + m10), 0.5 * (m10 + m01)
    P[0, 2, 0] = P[2, 0, 0] = 0.5 * (fp02 + fp02)
    P[1, 2, 0] = P[2, 1, 0] = 0.5 * (fp12 + fp12)
    q22 = p22 + float(Q[2, 2, 0])
    P[2, 2, 0] = 0.5 * (q22 + q22)
    return True


def _wrap_one(a: float) -> float:
    """:func:`_wrap` of one float: the same operations (``np.mod`` is Python's ``%``)."""
    w = math.pi - (math.pi - a) % (2.0 * math.pi)
    return w + 2.0 * math.pi if w <= -math.pi else w


def _update_pos_rows(X, P, z, Rs, S):
    """EKF update in place of blocks X (3, k), P (3, 3, k) with position fixes, H = [I_2 0].

    filterpy's update: ``S = H P H^T + sym(R)``, its adjugate inverse,
    ``K = P H^T S^-1``, ``x += K (z - H x)`` (heading wrapped), Joseph form
    ``P = (I - K H) P (I - K H)^T + K sym(R) K^T``, then symmetrised.  ``z`` (2, k)
    are the fixes, ``Rs`` (2, 2, k) their symmetrised covariances and ``S`` (2, 2, k)
    is ``P[:2, :2] + Rs``, which the caller has at hand.
    """
    N = S / (S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0])
    SI = _t(N[::-1, ::-1]) * _ADJ_SIGN             # [[s11, -s01], [-s10, s00]] / det
    K = _mm(P[:, :2], SI)                          # (3, 2, k) = P H^T S^-1
    y = z - X[:2]
    X += K[:, 0] * y[0] + K[:, 1] * y[1]
    X[2] = _wrap(X[2])
    # I - K H = [A2 | e_2], A2 = I[:, :2] - K: the products with e_2's zeros are
    # dropped, its one is an addition (the sums in the order of the 3x3 products).
    A2 = _EYE[:, :2] - K
    AP = _mm(A2, P[:2])
    AP[2] += P[2]
    if _finite(AP):
        T = _mm(AP[:, :2], _t(A2))                 # (I - K H) P (I - K H)^T
        T[:, 2] += AP[:, 2]
    else:                                          # see _finite
        A = _matrix(A2.shape[2], A2, _EYE[:, 2])
        T = _mm(_mm(A, P), _t(A))
    T += _mm(_mm(K, Rs), _t(K))
    np.multiply(_HALF, T + _t(T), out=P)


def _update_heading_rows(X, P, theta, var):
    """EKF update in place of blocks X, P with heading fixes theta, var (k,), H = [0 0 1].

    The innovation is wrapped; Joseph form ``(I - K H) P (I - K H)^T + K var K^T``,
    then symmetrised.
    """
    K = P[:, 2] * (_ONE / (P[2, 2] + var))         # (3, k)
    X += K * _wrap(theta - X[2])
    X[2] = _wrap(X[2])
    # I - K H is I with column 2 set to e_2 - K: products with its zeros dropped,
    # with its ones kept as the entries themselves.
    a22 = _ONE - K[2]
    AP = np.empty(P.shape)                         # (I - K H) P
    np.subtract(P[:2], K[:2, None] * P[2], out=AP[:2])
    np.multiply(a22, P[2], out=AP[2])
    if _finite(AP):
        T = np.empty(P.shape)                      # (I - K H) P (I - K H)^T
        np.subtract(AP[:, :2], AP[:, 2, None] * K[:2], out=T[:, :2])
        np.multiply(AP[:, 2], a22, out=T[:, 2])
    else:                                          # see _finite
        A = _matrix(K.shape[1], _EYE[:, :2], -K)
        A[2, 2] = a22
        T = _mm(_mm(A, P), _t(A))
    T += (K * var)[:, None] * K
    np.multiply(_HALF, T + _t(T), out=P)


def _nis_rows(X, P, z, R):
    """``BeliefEstimator.nis`` of blocks X, P with fixes z (2, k), R (2, 2, k), by components.

    Returns the statistic, whether S is positive definite (a > 0, det > 0; where
    it is not, the statistic is meaningless and ``nis`` reports inf) and
    ``S = P[:2, :2] + R``.
    """
    nx, ny = z - X[:2]
    S = P[:2, :2] + R
    a, c = S[0, 0], S[1, 1]
    b = _HALF * (S[0, 1] + S[1, 0])
    det = a * c - b * b
    q = (c * nx * nx - _TWO * b * nx * ny + a * ny * ny) / det
    return q, (a > _ZERO) & (det > _ZERO), S


class TeamBelief:
    """Beliefs and input gates of n robots, each as one robot's :class:`AgentCore` has them.

    Parameters
    ----------
    n : int
        Number of robots (rows 0..n-1; not robot ids).
    config : AgentConfig
        Read: ``c_min``, ``c_max`` [m^2], ``process_noise`` [m], ``process_heading_noise``
        [rad], ``gate_false_alarm``, ``gate_reset_after``, ``arena`` [m],
        ``arena_gate_margin`` [m], ``covariance_gate_factor``.

    Attributes
    ----------
    x : ndarray, shape (n, 3)
        State estimates ``(x [m], y [m], theta [rad])``; NaN before the first fix.
        A view of the component-major store (writes go through).
    P : ndarray, shape (n, 3, 3)
        The filters' state covariances (never clamped); NaN before the first fix.
        A view of the component-major store (writes go through; keep it symmetric).
    ready : ndarray of bool, shape (n,)
        Whether the robot's filter is initialised (a first fix was fused).
    last_z, last_R : ndarray, shapes (n, 2), (n, 2, 2)
        The last fix used [m] and its symmetrised covariance [m^2] (NaN before).
    meeting : ndarray, shape (n, 2)
        Meeting-point estimate of eq. (S5) [m], initialised to the first mean; the
        control law owns its updates.
    streak : ndarray of int, shape (n,)
        Consecutive innovation rejections (``AgentCore.innovation_streak``).
    resets : ndarray of int, shape (n,)
        Re-initialisations after a streak (``AgentCore.estimator_resets``).
    n_clamped, n_above_c_max : ndarray of int, shape (n,)
        ``BeliefEstimator``'s counters: filter steps (initialisation, predict,
        position update, heading update) after which the exposed covariance was
        clamped / above c_max; they run on across a re-initialisation.
    rejection : ndarray of object, shape (n,)
        The gate (a reason string of :mod:`wasser_agent.inputs`) that refused the
        last fix of :meth:`fuse`, or None (``AgentCore.fix_rejection``).
    error : ndarray of object, shape (n,)
        The ValueError message of a row's last INVALID status, or None.
    nis_gate : float
        Chi-square(2) quantile of 1 - ``gate_false_alarm`` (inf: no gate).
    """

    def __init__(self, n: int, config):
        self.n = n = int(n)
        self.config = c = config
        self.c_min = float(c.c_min)
        self.c_max = float(c.c_max)
        self.nis_gate = chi2_quantile(c.gate_false_alarm, 2)
        self.gate_reset_after = int(c.gate_reset_after)
        self.arena = tuple(float(v) for v in c.arena)
        self.arena_margin = float(c.arena_gate_margin)
        self.cov_factor = float(c.covariance_gate_factor)
        q_pos, q_head = float(c.process_noise), float(c.process_heading_noise)
        self.Q = np.diag([q_pos ** 2, q_pos ** 2, q_head ** 2])
        # BeliefEstimator validates these at every (re-)initialisation, after P0.
        self._config_error = None
        for name, val in (('pos_noise_std', q_pos), ('heading_noise_std', q_head)):
            if self._config_error is None and (not np.isfinite(val) or val < 0.0):
                self._config_error = f'{name} must be finite and >= 0'
        if self._config_error is None and not (
                np.isfinite(self.c_min) and np.isfinite(self.c_max)
                and 0.0 < self.c_min <= self.c_max):
            self._config_error = 'need 0 < c_min <= c_max < inf'
        # The gates' bounds, as fuse's per-robot checks compute them.
        xmin, xmax, ymin, ymax = self.arena
        m = self.arena_margin
        self._arena_lo = np.array((xmin - m, ymin - m))
        self._arena_hi = np.array((xmax + m, ymax + m))
        self._gate_lo = self.c_min / self.cov_factor
        self._gate_hi = self.cov_factor * self.c_max
        # 0-d copies for the common path (see _HALF).
        self._fast = {name: _C(val) for name, val in (
            ('c_min', self.c_min), ('c_max', self.c_max), ('gate_lo', self._gate_lo),
            ('gate_hi', min(self._gate_hi, 1e300)), ('nis_gate', self.nis_gate),
            ('x_lo', xmin - m), ('x_hi', xmax + m), ('y_lo', ymin - m), ('y_hi', ymax + m))}
        self._q0 = self.Q[:, :, None].copy()      # component-major (3, 3, 1)
        self._fast_f = {name: float(val) for name, val in self._fast.items()}

        # Component-major stores: row j of _xc is state entry j of every robot;
        # x, P and _cov are views of them, made on access (a stored view would
        # not survive a copy or a pickle of the object).
        self._xc = np.full((3, n), np.nan)
        self._Pc = np.full((3, 3, n), np.nan)
        self._Cc = np.full((2, 2, n), np.nan)
        self.ready = np.zeros(n, bool)
        self.last_z = np.full((n, 2), np.nan)
        self.last_R = np.full((n, 2, 2), np.nan)
        self.meeting = np.full((n, 2), np.nan)
        self.streak = np.zeros(n, np.int64)
        self.resets = np.zeros(n, np.int64)
        self.n_clamped = np.zeros(n, np.int64)
        self.n_above_c_max = np.zeros(n, np.int64)
        self.rejection = np.full(n, None, object)
        self.error = np.full(n, None, object)
        self._clamped = np.zeros(n, bool)
        self._above = np.zeros(n, bool)

    @property
    def x(self) -> np.ndarray:
        """ndarray, shape (n, 3): the state estimates, a view of the store (writable)."""
        return self._xc.T

    @x.setter
    def x(self, value):
        self._xc[...] = np.asarray(value, float).T

    @property
    def P(self) -> np.ndarray:
        """ndarray, shape (n, 3, 3): the state covariances, a view of the store (writable)."""
        return self._Pc.transpose(2, 0, 1)

    @P.setter
    def P(self, value):
        self._Pc[...] = np.asarray(value, float).transpose(1, 2, 0)

    @property
    def _cov(self) -> np.ndarray:
        """ndarray, shape (n, 2, 2): the exposed covariances, a view of the store."""
        return self._Cc.transpose(2, 0, 1)

    # -- helpers ---------------------------------------------------------------------

    def _rows(self, rows) -> np.ndarray:
        """Row indices of a call: ``rows`` as an int array, or all robots for None."""
        if rows is None:
            return np.arange(self.n)
        return np.asarray(rows, np.intp).reshape(-1)

    def _blocks(self, sel):
        """Component-major (x, P) of rows ``sel``: the stores themselves for None, else copies."""
        if sel is None:
            return self._xc, self._Pc
        return self._xc[:, sel], self._Pc[:, :, sel]

    def _store(self, sel, X, P):
        """Write back blocks from :meth:`_blocks` (nothing to do for the stores themselves)."""
        if sel is not None:
            self._xc[:, sel] = X
            self._Pc[:, :, sel] = P

    def _refresh(self, P, sel=None, expose=True):
        """Exposed covariance and counters of rows ``sel`` (None: all) after a filter step.

        ``BeliefEstimator._refresh``: eigenvalues by ``(a + c)/2 -/+ hypot``, an
        eigenvalue below c_min lifted in the exposed covariance, one above c_max
        reported; both counters incremented on every call.  ``P`` is the rows'
        component-major (3, 3, k) covariance.  ``expose=False`` updates the counters
        only, for a step whose exposed covariance the next step overwrites.
        """
        if P.shape[2]:
            self._refresh_steps(P[0:1, 0], P[1:2, 1], _HALF * (P[0:1, 1] + P[1:2, 0]), sel,
                                expose)

    def _refresh_steps(self, a, c, off, sel=None, expose=True):
        """:meth:`_refresh` after each of m filter steps of rows ``sel``, the last one exposed.

        ``a``, ``c``, ``off`` (m, k): ``P[0, 0]``, ``P[1, 1]`` and
        ``(P[0, 1] + P[1, 0]) / 2`` after each step, in order; the steps share the
        common case's test.
        """
        lo, hi, half, rad = _eig_refresh(a, c, off)
        tol = _NEAR0 * hi
        f = self._fast
        if np.count_nonzero((lo - f['c_min'] > tol) & (f['c_max'] - hi > tol)) == a.size:
            # The common case: no eigenvalue near or beyond a bound, so nothing is
            # clamped, the counters stay and the exposed covariance is P's block.
            # (Where the test holds, half >= 0, so tol is the per-robot margin
            # _NEAR (|half| + rad): see _all_pass.)
            if expose:
                self._expose(sel, a[-1], c[-1], off[-1])
                if sel is None:
                    self._above.fill(False)
                    self._clamped.fill(False)
                else:
                    self._above[sel] = False
                    self._clamped[sel] = False
            return
        m = len(a)
        for s in range(m):
            self._refresh_one(a[s], c[s], off[s], lo[s], hi[s], half[s], rad[s], sel,
                              expose and s == m - 1)

    def _refresh_one(self, a, c, off, lo, hi, half, rad, sel, expose):
        """:meth:`_refresh` of one step from the entries and eigenvalues, every case."""
        tol = _NEAR * (np.abs(half) + rad)
        near = ((np.abs(lo - self.c_min) <= tol) | (np.abs(hi - self.c_max) <= tol))
        for r in np.flatnonzero(near):
            # The per-robot formula in Python floats, so no decision flips on a last bit.
            h = 0.5 * (float(a[r]) + float(c[r]))
            d = math.hypot(0.5 * (float(a[r]) - float(c[r])), float(off[r]))
            lo[r], hi[r] = h - d, h + d
        above = hi > self.c_max
        low = lo < self.c_min
        clamped = above | low
        if sel is None:
            self.n_clamped += clamped
            self.n_above_c_max += above
        else:
            self.n_clamped[sel] += clamped
            self.n_above_c_max[sel] += above
        if not expose:
            return
        li = np.flatnonzero(low)
        self._expose(sel, a, c, off, li, _lift(a[li], c[li], off[li], lo[li], hi[li],
                                               self.c_min))
        if sel is None:
            self._above[...] = above
            self._clamped[...] = clamped
        else:
            self._above[sel] = above
            self._clamped[sel] = clamped

    def _expose(self, sel, a, c, off, li=(), lifted=None):
        """Set the exposed covariances of rows ``sel`` to [[a, off], [off, c]], rows li lifted."""
        C = self._Cc if sel is None else np.empty((2, 2, len(a)))
        C[0, 0], C[1, 1] = a, c
        C[0, 1] = C[1, 0] = off
        if len(li):
            c00, c01, c11 = lifted
            C[0, 0, li], C[1, 1, li] = c00, c11
            C[0, 1, li] = C[1, 0, li] = c01
        if sel is not None:
            self._Cc[:, :, sel] = C

    def _start(self, i, z, R, heading, heading_var) -> Optional[str]:
        """(Re-)start row i's filter from a fix, as ``AgentCore._initialise``; the error or None.

        Mean ``(z, heading)``, covariance ``diag(sym R, heading_var)``; the checks
        and messages of ``_initialise`` and ``BeliefEstimator.__init__``, in their order.
        """
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))
                and math.isfinite(heading) and heading_var > 0):
            return _FIRST_INVALID
        P0 = np.zeros((3, 3))
        P0[:2, :2] = 0.5 * (R + R.T)
        P0[2, 2] = heading_var
        try:
            _check_spd(P0, 'P0')
        except ValueError as exc:
            return str(exc)
        if self._config_error is not None:
            return self._config_error
        self.x[i] = (z[0], z[1], wrap_angle(heading))
        self.P[i] = 0.5 * (P0 + P0.T)
        self.ready[i] = True
        sel = np.array([i])
        self._refresh(self._Pc[:, :, sel], sel)
        return None

    def _update_pos(self, idx, z, R):
        """EKF update of rows ``idx`` with position fixes, H = [I_2 0] (filterpy, Joseph form)."""
        if not len(idx):
            return
        X, P = self._blocks(idx)
        Rc = np.ascontiguousarray(R.transpose(1, 2, 0))
        Rs = 0.5 * (Rc + _t(Rc))
        _update_pos_rows(X, P, np.ascontiguousarray(z.T), Rs, P[:2, :2] + Rs)
        self._store(idx, X, P)
        self._refresh(P, idx)

    def _update_heading(self, idx, theta, var):
        """EKF update of rows ``idx`` with heading fixes, H = [0 0 1], wrapped innovation."""
        if not len(idx):
            return
        X, P = self._blocks(idx)
        _update_heading_rows(X, P, theta, var)
        self._store(idx, X, P)
        self._refresh(P, idx)

    def _r_errors(self, R):
        """``_check_spd(R, 'R')`` of finite (k, 2, 2) fixes: the message or None per row."""
        out = np.full(len(R), None, object)
        a, b, b2, d = R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1]
        half = 0.5 * a + 0.5 * d
        rad = np.hypot(0.5 * a - 0.5 * d, 0.5 * b + 0.5 * b2)
        # Exactly symmetric and well conditioned: Cholesky cannot fail.
        sure = (b == b2) & (half - rad > 1e-8 * (half + rad))
        for r in np.flatnonzero(~sure):
            try:
                _check_spd(R[r], 'R')
            except ValueError as exc:
                out[r] = str(exc)
        return out

    # -- filter steps ----------------------------------------------------------------

    def predict(self, v, omega, dt, rows=None) -> np.ndarray:
        """EKF time update of robots ``rows`` with the unicycle model, eq. (1).

        ``BeliefEstimator.predict``: mean by :func:`wasser_agent.unicycle.unicycle_step`,
        ``P <- F P F^T + Q`` with F the model's Jacobian at the prior mean, P
        symmetrised; Q is added once per call.

        Parameters
        ----------
        v, omega : array_like, shape (k,)
            Commanded linear [m/s] and angular [rad/s] velocities.
        dt : float
            Step length [s], > 0.
        rows : array_like of int, shape (k,), optional
            Robots to step (unique); default all.

        Returns
        -------
        ndarray of int8, shape (k,)
            OK; INVALID (``error`` holds the per-robot ValueError's message: non-finite
            v, omega or dt, or dt <= 0) or NOT_READY, those rows unchanged.
        """
        sel = None if rows is None else np.asarray(rows, np.intp).reshape(-1)
        k = self.n if sel is None else len(sel)
        v = np.asarray(v, float).reshape(k)
        omega = np.asarray(omega, float).reshape(k)
        dt_given, dt = dt, float(dt)
        ready = self.ready if sel is None else self.ready[sel]
        # (count_nonzero: a cheaper all() of a bool array)
        if (math.isfinite(dt) and dt > 0.0 and np.count_nonzero(ready) == k
                and np.count_nonzero(np.isfinite(v)) == k
                and np.count_nonzero(np.isfinite(omega)) == k):
            # The common step: every robot moves, in place when all are stepped.
            X, P = self._blocks(sel)
            if k == 1 and _predict_one(X, P, float(v[0]), float(omega[0]), dt, self._q0):
                self._store(sel, X, P)
                a, c, off2 = float(P[0, 0, 0]), float(P[1, 1, 0]), float(P[0, 1, 0] + P[1, 0, 0])
                if self._inside_bounds(a, c, off2):
                    self._expose_one(0 if sel is None else sel[0], a, c, off2)
                else:
                    self._refresh(P, sel)
                return np.zeros(k, np.int8)
            _predict_rows(X, P, v, omega, _C(dt), self._q0)
            self._store(sel, X, P)
            self._refresh(P, sel)
            return np.zeros(k, np.int8)
        idx = self._rows(rows)
        status = np.zeros(k, np.int8)
        finite = np.isfinite(v) & np.isfinite(omega) & math.isfinite(dt)
        msg = _STEP_INFINITE
        if math.isfinite(dt) and dt <= 0.0:
            finite[:] = False   # the rows with finite v, omega get this message
            msg = None
        for r in np.flatnonzero(~finite):
            if msg is None and np.isfinite(v[r]) and np.isfinite(omega[r]):
                self.error[idx[r]] = f'dt must be > 0, got {dt_given}'
            else:
                self.error[idx[r]] = _STEP_INFINITE
            status[r] = INVALID
        status[finite & ~ready] = NOT_READY
        self.error[idx[finite & ~ready]] = _NOT_READY
        go = np.flatnonzero(finite & ready)
        if not len(go):
            return status
        sel = idx[go]
        X, P = self._blocks(sel)
        _predict_rows(X, P, v[go], omega[go], _C(dt), self._q0)
        self._store(sel, X, P)
        self._refresh(P, sel)
        return status

    def update(self, z, R, rows=None) -> np.ndarray:
        """EKF update with position fixes, no gates (``BeliefEstimator.update``).

        Parameters
        ----------
        z : array_like, shape (k, 2)
            Measured positions [m].
        R : array_like, shape (k, 2, 2)
            Their covariances [m^2] (SPD; symmetrised before use).
        rows : array_like of int, shape (k,), optional
            Robots (unique); default all.

        Returns
        -------
        ndarray of int8, shape (k,)
            OK, INVALID (``error`` holds the message) or NOT_READY (no belief yet);
            the rows that are not OK are unchanged.
        """
        idx = self._rows(rows)
        k = len(idx)
        z = np.asarray(z, float).reshape(k, 2)
        R = np.asarray(R, float).reshape(k, 2, 2)
        status, go = self._check_fix(idx, z, R)
        go = self._ready_only(idx, status, go)
        self._update_pos(idx[go], z[go], R[go])
        return status

    def _ready_only(self, idx, status, go):
        """Of the rows ``go``, those with a belief; the others get NOT_READY."""
        late = go[~self.ready[idx[go]]]
        status[late] = NOT_READY
        self.error[idx[late]] = _NOT_READY
        return go[self.ready[idx[go]]]

    def _check_fix(self, idx, z, R):
        """Rows whose fix ``update`` would refuse get INVALID; returns (status, usable rows)."""
        status = np.zeros(len(idx), np.int8)
        zok = np.all(np.isfinite(z), axis=1)
        rok = np.all(np.isfinite(R), axis=(1, 2))
        err = np.full(len(idx), None, object)
        err[~zok] = _Z_INVALID
        err[zok & ~rok] = _R_INFINITE
        fin = np.flatnonzero(zok & rok)
        with np.errstate(all='ignore'):
            err[fin] = self._r_errors(R[fin])
        bad = np.not_equal(err, None).astype(bool)
        status[bad] = INVALID
        self.error[idx[bad]] = err[bad]
        return status, np.flatnonzero(~bad)

    def update_heading(self, theta, var, rows=None) -> np.ndarray:
        """EKF update with heading fixes, no gates (``BeliefEstimator.update_heading``).

        Parameters
        ----------
        theta : array_like, shape (k,)
            Measured headings [rad]; the innovation is wrapped to (-pi, pi].
        var : array_like, shape (k,)
            Their variances [rad^2], > 0.
        rows : array_like of int, shape (k,), optional
            Robots (unique); default all.

        Returns
        -------
        ndarray of int8, shape (k,)
            OK, INVALID (non-finite theta, or var not finite and > 0) or NOT_READY;
            the rows that are not OK are unchanged.
        """
        idx = self._rows(rows)
        k = len(idx)
        theta = np.asarray(theta, float).reshape(k)
        var = np.asarray(var, float).reshape(k)
        good = np.isfinite(theta) & np.isfinite(var) & (var > 0.0)
        status = np.where(good, OK, INVALID).astype(np.int8)
        self.error[idx[~good]] = _HEADING_INVALID
        go = self._ready_only(idx, status, np.flatnonzero(good))
        self._update_heading(idx[go], theta[go], var[go])
        return status

    def nis(self, z, R, rows=None) -> np.ndarray:
        """Normalized innovation squared of position fixes (``BeliefEstimator.nis``).

        ``nu^T S^-1 nu``, ``nu = z - H x``, ``S = H P H^T + R``: chi-square(2) for a
        consistent filter, the statistic of the innovation gate.

        Parameters
        ----------
        z : array_like, shape (k, 2)
            Measured positions [m].
        R : array_like, shape (k, 2, 2)
            Their covariances [m^2].
        rows : array_like of int, shape (k,), optional
            Robots; default all.

        Returns
        -------
        ndarray, shape (k,)
            The statistic [-]; inf where S is not positive definite or the robot has
            no belief yet.
        """
        idx = self._rows(rows)
        k = len(idx)
        z = np.asarray(z, float).reshape(k, 2)
        R = np.asarray(R, float).reshape(k, 2, 2)
        X, P = self._blocks(idx)
        with np.errstate(all='ignore'):
            q, pd, _ = _nis_rows(X, P, z.T, R.transpose(1, 2, 0))
        return np.where(pd, q, np.inf)

    # -- the agent's fix -------------------------------------------------------------

    def _cov_in_gate(self, R):
        """``covariance_in_gate`` of each finite (k, 2, 2) fix, shape (k,) bool."""
        lo_b, hi_b = self._gate_lo, self._gate_hi
        a, b, b2, d = R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1]
        with np.errstate(all='ignore'):
            half = 0.5 * a + 0.5 * d
            rad = np.hypot(0.5 * a - 0.5 * d, 0.5 * b + 0.5 * b2)
            lo, hi = half - rad, half + rad
            ok = (lo >= lo_b) & (hi <= hi_b)
            scale = np.abs(half) + rad
            near = (np.abs(lo - lo_b) <= _NEAR * scale) | (np.abs(hi - hi_b) <= _NEAR * scale)
        for r in np.flatnonzero(near | ~np.isfinite(scale)):
            ok[r] = covariance_in_gate(R[r], self.c_min, self.c_max, self.cov_factor)
        return ok

    def _all_pass(self, sel, X, P, z, R, heading, heading_var):
        """``S = P[:2, :2] + R`` if all robots ``sel`` (None: all) pass, else None.

        "Passes": it has a belief and its fix every gate, so that :meth:`fuse` is,
        for its row, the position and heading updates (status OK).  A sufficient
        test, for the whole batch at once, on the blocks X, P of the rows and the
        component-major fixes z (2, k), R (2, 2, k): each row's part is the
        per-robot decision (the same formulas) with no margin case, so no decision
        is left to :func:`covariance_in_gate` in Python floats; the fix covariance
        is symmetric and well conditioned (its Cholesky cannot fail:
        ``_r_errors``) with eigenvalues below 1e300 (so that R is its own
        symmetrisation, bit for bit); the heading fix is valid and the NIS within
        the gate.  A non-finite entry fails a comparison.
        """
        k = len(heading)
        if np.count_nonzero(self.ready if sel is None else self.ready[sel]) != k:
            return None
        f = self._fast
        with np.errstate(all='ignore'):
            # Covariance gate (_cov_in_gate) and symmetry / conditioning (_r_errors).
            H = _HALF * R
            half = H[0, 0] + H[1, 1]
            rad = np.hypot(H[0, 0] - H[1, 1], H[0, 1] + H[1, 0])
            lo, hi = half - rad, half + rad
            # The margin _NEAR (|half| + rad) is _NEAR hi where the test can hold:
            # half < 0 gives lo < 0 and lo - gate_lo <= min(0, lo) <= _NEAR hi.
            tol = _NEAR0 * hi
            good = ((lo - f['gate_lo'] > tol) & (f['gate_hi'] - hi > tol)
                    & (R[0, 1] == R[1, 0]) & (lo > _COND * hi))
            # Heading fix: var > 0, both finite (a product that overflows only
            # sends the row to the general path).
            good &= (heading_var > _ZERO) & np.isfinite(heading * heading_var)
            # Arena gate.
            good &= ((f['x_lo'] <= z[0]) & (z[0] <= f['x_hi'])
                     & (f['y_lo'] <= z[1]) & (z[1] <= f['y_hi']))
            # Innovation gate: S positive definite and the NIS within the quantile.
            q, pd, S = _nis_rows(X, P, z, R)
            good &= pd & (q <= f['nis_gate'])
        return S if np.count_nonzero(good) == k else None

    def fuse(self, z, R, heading, heading_var, rows=None) -> np.ndarray:
        """Fuse this step's fixes of robots ``rows``: ``AgentCore.on_fix`` of each.

        The gates, in this order: the fix covariance within ``covariance_gate_factor``
        of [c_min, c_max], the position within ``arena_gate_margin`` of the arena,
        and (a robot with a belief) the NIS within the chi-square(2) quantile
        :attr:`nis_gate`. A refused fix keeps the prediction and ``rejection`` names
        the gate; ``gate_reset_after`` consecutive innovation rejections re-initialise
        the filter from the last of them (``resets`` += 1). A used fix is the
        position update, then the heading update; the first one initialises.

        Parameters
        ----------
        z : array_like, shape (k, 2)
            Position fixes [m].
        R : array_like, shape (k, 2, 2)
            Their covariances [m^2].
        heading : array_like, shape (k,)
            Heading fixes [rad].
        heading_var : array_like, shape (k,)
            Their variances [rad^2].
        rows : array_like of int, shape (k,), optional
            Robots (unique); default all (k = n).

        Returns
        -------
        ndarray of int8, shape (k,)
            Per row: OK (used), REFUSED, RESET (re-initialised; rejection is
            INNOVATION), FIRST_REFUSED (a gate refused a first fix: the per-robot
            code raises ``FixRejected(rejection)``; nothing changed) or INVALID (it
            raises ``ValueError(error)``). INVALID leaves the row as the per-robot
            code leaves it: unchanged, except that a streak that reached the reset
            stays counted when the re-initialisation fails, and a bad heading fix
            after a good position fix keeps the position update (two checks apart
            in ``on_fix``). :meth:`raise_for` raises the per-robot exception.
        """
        sel = None if rows is None else np.asarray(rows, np.intp).reshape(-1)
        k = self.n if sel is None else len(sel)
        z = np.asarray(z, float).reshape(k, 2)
        R = np.asarray(R, float).reshape(k, 2, 2)
        heading = np.asarray(heading, float).reshape(k)
        heading_var = np.asarray(heading_var, float).reshape(k)
        X, P = self._blocks(sel)
        if k == 1 and self._fuse_one(sel, X, P, z, R, heading, heading_var):
            return np.zeros(1, np.int8)
        zc = np.ascontiguousarray(z.T)
        Rc = np.ascontiguousarray(R.transpose(1, 2, 0))
        S = self._all_pass(sel, X, P, zc, Rc, heading, heading_var)
        if S is not None:
            # The common step: both updates of every row, in place when all are
            # fused.  R is symmetric (_all_pass): its own sym(R) and last_R.  W holds
            # the exposed covariance's entries after each update, for one refresh.
            W = np.empty((3, 2, k))
            _update_pos_rows(X, P, zc, Rc, S)
            W[0, 0], W[1, 0] = P[0, 0], P[1, 1]
            np.add(P[0, 1], P[1, 0], out=W[2, 0])
            _update_heading_rows(X, P, heading, heading_var)
            self._store(sel, X, P)
            W[0, 1], W[1, 1] = P[0, 0], P[1, 1]
            np.add(P[0, 1], P[1, 0], out=W[2, 1])
            W[2] *= _HALF
            self._refresh_steps(W[0], W[1], W[2], sel)
            if sel is None:
                self.rejection.fill(None)
                self.error.fill(None)
                self.last_z[...] = z
                self.last_R[...] = R
                self.streak.fill(0)
            else:
                self.rejection[sel] = None
                self.error[sel] = None
                self.last_z[sel] = z
                self.last_R[sel] = R
                self.streak[sel] = 0
            return np.zeros(k, np.int8)
        return self._fuse_rows(self._rows(rows), z, R, heading, heading_var)

    def _fuse_one(self, sel, X, P, z, R, heading, heading_var) -> bool:
        """:meth:`fuse`'s common step for one robot, in Python floats; False (nothing
        changed) where it is not that step (:meth:`_all_pass` fails, a product
        overflows, an eigenvalue is near a bound): :meth:`fuse` then goes on as for
        a batch.

        The operations of :meth:`_all_pass`, :func:`_update_pos_rows`,
        :func:`_update_heading_rows` and :meth:`_refresh_steps` on the one row, in
        their order (``np.hypot`` of the same arguments; a product's sum of terms
        left to right, as :func:`_mm` adds them), so the same bits.
        """
        if not self.ready[0 if sel is None else sel[0]]:
            return False
        f = self._fast_f
        z0, z1 = float(z[0, 0]), float(z[0, 1])
        (r00, r01), (r10, r11) = R[0].tolist()
        if not max(abs(r00), abs(r01), abs(r10), abs(r11)) <= 1e300:
            return False        # beyond the gate (gate_hi <= 1e300), or not finite
        th, hv = float(heading[0]), float(heading_var[0])
        # _all_pass
        h00, h01, h10, h11 = 0.5 * r00, 0.5 * r01, 0.5 * r10, 0.5 * r11
        half = h00 + h11
        rad = float(np.hypot(h00 - h11, h01 + h10))
        lo, hi = half - rad, half + rad
        tol = _NEAR * hi
        if not ((lo - f['gate_lo'] > tol) and (f['gate_hi'] - hi > tol) and r01 == r10
                and lo > 1e-8 * hi and hv > 0.0 and math.isfinite(th * hv)
                and f['x_lo'] <= z0 <= f['x_hi'] and f['y_lo'] <= z1 <= f['y_hi']):
            return False
        x0, x1, x2 = X[:, 0].tolist()
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = P[:, :, 0].tolist()
        y0, y1 = z0 - x0, z1 - x1                  # the innovation
        s00, s01, s10, s11 = p00 + r00, p01 + r01, p10 + r10, p11 + r11
        b = 0.5 * (s01 + s10)
        det = s00 * s11 - b * b
        if not (s00 > 0.0 and det > 0.0):
            return False
        q = (s11 * y0 * y0 - 2.0 * b * y0 * y1 + s00 * y1 * y1) / det
        if not q <= f['nis_gate']:
            return False
        # _update_pos_rows: K = P H^T S^-1 by the adjugate, Joseph form, symmetrised.
        d = s00 * s11 - s01 * s10
        if d == 0.0:
            return False
        n00, n01, n10, n11 = s00 / d, s01 / d, s10 / d, s11 / d
        i00, i01, i10, i11 = n11 * 1.0, n01 * -1.0, n10 * -1.0, n00 * 1.0
        k00, k01 = p00 * i00 + p01 * i10, p00 * i01 + p01 * i11
        k10, k11 = p10 * i00 + p11 * i10, p10 * i01 + p11 * i11
        k20, k21 = p20 * i00 + p21 * i10, p20 * i01 + p21 * i11
        x0 = x0 + (k00 * y0 + k01 * y1)
        x1 = x1 + (k10 * y0 + k11 * y1)
        x2 = _wrap_one(x2 + (k20 * y0 + k21 * y1))
        a00, a01, a10, a11, a20, a21 = 1.0 - k00, 0.0 - k01, 0.0 - k10, 1.0 - k11, \
            0.0 - k20, 0.0 - k21
        ap = [[a00 * p00 + a01 * p10, a00 * p01 + a01 * p11, a00 * p02 + a01 * p12],
              [a10 * p00 + a11 * p10, a10 * p01 + a11 * p11, a10 * p02 + a11 * p12],
              [a20 * p00 + a21 * p10 + p20, a20 * p01 + a21 * p11 + p21,
               a20 * p02 + a21 * p12 + p22]]
        if not math.isfinite(sum(sum(row) for row in ap)):
            return False
        A2 = ((a00, a01), (a10, a11), (a20, a21))
        K = ((k00, k01), (k10, k11), (k20, k21))
        Rs = ((r00, r01), (r10, r11))
        KR = [(kr[0] * Rs[0][0] + kr[1] * Rs[1][0], kr[0] * Rs[0][1] + kr[1] * Rs[1][1])
              for kr in K]
        # (I - K H) P (I - K H)^T: column 2 of I - K H is e_2, an addition.
        T = [[ap[i][0] * A2[j][0] + ap[i][1] * A2[j][1] for j in range(3)] for i in range(3)]
        for i in range(3):
            T[i][2] = T[i][2] + ap[i][2]
        T = [[T[i][j] + (KR[i][0] * K[j][0] + KR[i][1] * K[j][1]) for j in range(3)]
             for i in range(3)]
        P1 = [[0.5 * (T[i][j] + T[j][i]) for j in range(3)] for i in range(3)]
        e0 = (P1[0][0], P1[1][1], P1[0][1] + P1[1][0])
        # _update_heading_rows: K = P e_2 / (P22 + var), Joseph form, symmetrised.
        if P1[2][2] + hv == 0.0:
            return False
        inv = 1.0 / (P1[2][2] + hv)
        kh = [P1[i][2] * inv for i in range(3)]
        innov = _wrap_one(th - x2)
        x0, x1, x2 = x0 + kh[0] * innov, x1 + kh[1] * innov, x2 + kh[2] * innov
        x2 = _wrap_one(x2)
        a22 = 1.0 - kh[2]
        AP = [[P1[r][j] - kh[r] * P1[2][j] for j in range(3)] for r in range(2)]
        AP.append([a22 * P1[2][j] for j in range(3)])
        if not math.isfinite(sum(sum(row) for row in AP)):
            return False
        T = [[AP[i][j] - AP[i][2] * kh[j] for j in range(2)] + [AP[i][2] * a22]
             for i in range(3)]
        T = [[T[i][j] + (kh[i] * hv) * kh[j] for j in range(3)] for i in range(3)]
        P2 = [[0.5 * (T[i][j] + T[j][i]) for j in range(3)] for i in range(3)]
        e1 = (P2[0][0], P2[1][1], P2[0][1] + P2[1][0])
        if not (self._inside_bounds(*e0) and self._inside_bounds(*e1)):
            return False
        X[0, 0], X[1, 0], X[2, 0] = x0, x1, x2
        P[:, :, 0] = P2
        self._store(sel, X, P)
        r = 0 if sel is None else sel[0]
        self._expose_one(r, *e1)
        self.rejection[r] = self.error[r] = None
        self.last_z[r] = z[0]
        self.last_R[r] = R[0]
        self.streak[r] = 0
        return True

    def _inside_bounds(self, a, c, off2) -> bool:
        """:meth:`_refresh_steps`' common case for one robot's step, in floats: the
        eigenvalues of [[a, off], [off, c]] (``off2 = 2 off``, as P[0, 1] + P[1, 0])
        clear of c_min and c_max by the margin, so nothing is clamped or counted."""
        f = self._fast_f
        off = off2 * 0.5
        half = 0.5 * (a + c)
        rad = float(np.hypot(0.5 * (a - c), off))
        lo, hi = half - rad, half + rad
        tol = _NEAR * hi
        return lo - f['c_min'] > tol and f['c_max'] - hi > tol

    def _expose_one(self, r, a, c, off2):
        """:meth:`_expose` of row ``r`` in :meth:`_inside_bounds`' case."""
        C = self._Cc
        C[0, 0, r], C[1, 1, r] = a, c
        C[0, 1, r] = C[1, 0, r] = off2 * 0.5
        self._above[r] = self._clamped[r] = False

    def _fuse_rows(self, idx, z, R, heading, heading_var):
        """:meth:`fuse` of any rows: the gates row by row, then each row's outcome."""
        k = len(idx)
        status = np.zeros(k, np.int8)
        self.rejection[idx] = None
        self.error[idx] = None
        ready = self.ready[idx].copy()

        finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(R), axis=(1, 2))
        fin = np.flatnonzero(finite)
        cov_bad = np.zeros(k, bool)
        cov_bad[fin] = ~self._cov_in_gate(R[fin])
        lo_a, hi_a = self._arena_lo, self._arena_hi
        inside = ((lo_a[0] <= z[:, 0]) & (z[:, 0] <= hi_a[0])
                  & (lo_a[1] <= z[:, 1]) & (z[:, 1] <= hi_a[1]))
        arena_bad = finite & ~cov_bad & ~inside
        gated = finite & ~cov_bad & ~arena_bad & ready
        innov = np.zeros(k, bool)
        gi = np.flatnonzero(gated)
        innov[gi] = self.nis(z[gi], R[gi], idx[gi]) > self.nis_gate

        refused = cov_bad | arena_bad
        self.rejection[idx[cov_bad]] = FIX_COVARIANCE
        self.rejection[idx[arena_bad]] = OUTSIDE_ARENA
        status[refused & ready] = REFUSED
        status[refused & ~ready] = FIRST_REFUSED

        if innov.any():
            ii = np.flatnonzero(innov)
            self.streak[idx[ii]] += 1
            reset = self.streak[idx[ii]] >= self.gate_reset_after
            self.rejection[idx[ii[~reset]]] = INNOVATION
            status[ii[~reset]] = REFUSED
            for r in ii[reset]:
                i = idx[r]
                err = self._start(i, z[r], R[r], heading[r], heading_var[r])
                if err is not None:
                    status[r], self.error[i] = INVALID, err
                    continue
                self.resets[i] += 1
                self.rejection[i] = INNOVATION
                self.streak[i] = 0
                self._set_last(i, z[r], R[r])
                status[r] = RESET

        used = ~refused & ~innov
        for r in np.flatnonzero(used & ~ready):
            # A first fix (finite or not: _initialise raises for a non-finite one).
            i = idx[r]
            err = self._start(i, z[r], R[r], heading[r], heading_var[r])
            if err is not None:
                status[r], self.error[i] = INVALID, err
                continue
            self._set_last(i, z[r], R[r])
            self.streak[i] = 0
            self.meeting[i] = self.x[i, :2]   # eq. (S5) starts from the first mean
        up = np.flatnonzero(used & ready)
        if len(up):
            st, go = self._check_fix(idx[up], z[up], R[up])
            status[up] = st
            up = up[go]
            self._update_pos(idx[up], z[up], R[up])
            good = (np.isfinite(heading[up]) & np.isfinite(heading_var[up])
                    & (heading_var[up] > 0.0))
            bad = up[~good]
            status[bad] = INVALID
            self.error[idx[bad]] = _HEADING_INVALID
            up = up[good]
            self._update_heading(idx[up], heading[up], heading_var[up])
            self.last_z[idx[up]] = z[up]
            self.last_R[idx[up]] = 0.5 * (R[up] + R[up].transpose(0, 2, 1))
            self.streak[idx[up]] = 0
        return status

    def _set_last(self, i, z, R):
        """Record row i's fix as used (``AgentCore.last_fix``: z and its symmetrised R)."""
        self.last_z[i] = z
        self.last_R[i] = 0.5 * (R + R.T)

    def refuse(self, rows, reason: str) -> np.ndarray:
        """No usable fix this step for robots ``rows``: ``AgentCore.refuse_fix``.

        Sets ``rejection`` to ``reason`` and keeps the prediction.

        Returns
        -------
        ndarray of int8, shape (k,)
            REFUSED, or FIRST_REFUSED for a robot without a belief (the per-robot
            code raises ``FixRejected(reason)``).
        """
        idx = self._rows(rows)
        self.rejection[idx] = reason
        return np.where(self.ready[idx], REFUSED, FIRST_REFUSED).astype(np.int8)

    def raise_for(self, status, rows=None):
        """Raise what the per-robot code raises for the first failed row of ``status``.

        FIRST_REFUSED: ``FixRejected(rejection)``; INVALID: ``ValueError(error)``;
        NOT_READY: ``RuntimeError`` (the per-robot code has no estimator to predict).
        A set-of-one wrapper calls it after :meth:`fuse` or :meth:`predict`.
        """
        idx = self._rows(rows)
        for s, i in zip(np.asarray(status).reshape(-1), idx):
            if s == FIRST_REFUSED:
                raise FixRejected(self.rejection[i])
            if s == INVALID:
                raise ValueError(self.error[i])
            if s == NOT_READY:
                raise RuntimeError(_NOT_READY)

    # -- exposed belief --------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """ndarray, shape (n, 3): state estimates (x [m], y [m], theta [rad])."""
        return self.x.copy()

    @property
    def state_cov(self) -> np.ndarray:
        """ndarray, shape (n, 3, 3): the filters' unclamped state covariances."""
        return self.P.copy()

    @property
    def mean(self) -> np.ndarray:
        """ndarray, shape (n, 2): mean positions ``m_i`` [m]."""
        return self.x[:, :2].copy()

    @property
    def cov(self) -> np.ndarray:
        """ndarray, shape (n, 2, 2): position covariances ``C_i`` [m^2], lifted to c_min."""
        return self._cov.copy()

    def exposed(self, rows) -> tuple:
        """(mean, cov, heading, heading_var, clamped) of robots ``rows`` (an index
        array), as copies: those rows of :attr:`mean`, :attr:`cov`, :attr:`heading`,
        :attr:`heading_var` and :attr:`clamped`, without copying the others."""
        return (self.x[rows, :2], self._cov[rows], self._xc[2, rows], self._Pc[2, 2, rows],
                self._clamped[rows])

    @property
    def raw_cov(self) -> np.ndarray:
        """ndarray, shape (n, 2, 2): the filters' unclamped position covariances [m^2]."""
        return self.P[:, :2, :2].copy()

    @property
    def heading(self) -> np.ndarray:
        """ndarray, shape (n,): heading estimates [rad] in (-pi, pi]."""
        return self._xc[2].copy()

    @property
    def heading_var(self) -> np.ndarray:
        """ndarray, shape (n,): heading variances [rad^2]."""
        return self._Pc[2, 2].copy()

    @property
    def clamped(self) -> np.ndarray:
        """ndarray of bool, shape (n,): the exposed covariance is outside [c_min, c_max]."""
        return self._clamped.copy()

    @property
    def above_c_max(self) -> np.ndarray:
        """ndarray of bool, shape (n,): the exposed covariance exceeds c_max (not cut)."""
        return self._above.copy()

    def belief(self, i: int) -> Belief:
        """Robot i's belief as ``BeliefEstimator.belief`` returns it."""
        return Belief(self.x[i, :2].copy(), self._cov[i].copy(), float(self.x[i, 2]),
                      float(self.P[i, 2, 2]), bool(self._clamped[i]))
