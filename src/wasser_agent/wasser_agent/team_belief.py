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

__all__ = ['TeamBelief', 'OK', 'REFUSED', 'RESET', 'FIRST_REFUSED', 'INVALID', 'NOT_READY']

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


def _mm(A, B):
    """Stacked product ``A @ B`` of (k, m, p) and (k, p, q) arrays, by components.

    A sum of p elementwise products in index order, never BLAS: each robot's
    product is computed alike whatever the batch.
    """
    out = A[:, :, 0, None] * B[:, None, 0, :]
    for j in range(1, A.shape[2]):
        out = out + A[:, :, j, None] * B[:, None, j, :]
    return out


def _t(A):
    """Transpose of each matrix of a stack (k, m, p) -> (k, p, m)."""
    return A.transpose(0, 2, 1)


def _sym(A):
    """``0.5 (A + A^T)`` of each matrix of a stack, as the per-robot code symmetrises."""
    return 0.5 * (A + _t(A))


def _eig_refresh(a, c, off):
    """Eigenvalues (lo, hi) of [[a, off], [off, c]] by BeliefEstimator._refresh's formula."""
    half = 0.5 * (a + c)
    rad = np.hypot(0.5 * (a - c), off)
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
    P : ndarray, shape (n, 3, 3)
        The filters' state covariances (never clamped); NaN before the first fix.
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

        self.x = np.full((n, 3), np.nan)
        self.P = np.full((n, 3, 3), np.nan)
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
        self._cov = np.full((n, 2, 2), np.nan)
        self._clamped = np.zeros(n, bool)
        self._above = np.zeros(n, bool)

    # -- helpers ---------------------------------------------------------------------

    def _rows(self, rows) -> np.ndarray:
        """Row indices of a call: ``rows`` as an int array, or all robots for None."""
        if rows is None:
            return np.arange(self.n)
        return np.asarray(rows, np.intp).reshape(-1)

    def _refresh(self, idx):
        """Exposed covariance and counters of rows ``idx`` after a filter step.

        ``BeliefEstimator._refresh``: eigenvalues by ``(a + c)/2 -/+ hypot``, an
        eigenvalue below c_min lifted in the exposed covariance, one above c_max
        reported; both counters incremented on every call.
        """
        if not len(idx):
            return
        P = self.P[idx]
        a, c = P[:, 0, 0], P[:, 1, 1]
        off = 0.5 * (P[:, 0, 1] + P[:, 1, 0])
        lo, hi, half, rad = _eig_refresh(a, c, off)
        scale = np.abs(half) + rad
        near = ((np.abs(lo - self.c_min) <= _NEAR * scale)
                | (np.abs(hi - self.c_max) <= _NEAR * scale))
        for r in np.flatnonzero(near):
            # The per-robot formula in Python floats, so no decision flips on a last bit.
            h = 0.5 * (float(a[r]) + float(c[r]))
            d = math.hypot(0.5 * (float(a[r]) - float(c[r])), float(off[r]))
            lo[r], hi[r] = h - d, h + d
        above = hi > self.c_max
        low = lo < self.c_min
        C = np.empty((len(idx), 2, 2))
        C[:, 0, 0], C[:, 0, 1], C[:, 1, 0], C[:, 1, 1] = a, off, off, c
        if low.any():
            li = np.flatnonzero(low)
            c00, c01, c11 = _lift(a[li], c[li], off[li], lo[li], hi[li], self.c_min)
            C[li, 0, 0], C[li, 0, 1], C[li, 1, 0], C[li, 1, 1] = c00, c01, c01, c11
        clamped = above | low
        self._cov[idx] = C
        self._above[idx] = above
        self._clamped[idx] = clamped
        self.n_clamped[idx] += clamped
        self.n_above_c_max[idx] += above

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
        self._refresh(np.array([i]))
        return None

    def _update_pos(self, idx, z, R):
        """EKF update of rows ``idx`` with position fixes, H = [I_2 0] (filterpy, Joseph form)."""
        x, P = self.x[idx], self.P[idx]
        Rs = _sym(R)
        S = P[:, :2, :2] + Rs
        s00, s01, s10, s11 = S[:, 0, 0], S[:, 0, 1], S[:, 1, 0], S[:, 1, 1]
        det = s00 * s11 - s01 * s10
        SI = np.empty_like(S)
        SI[:, 0, 0], SI[:, 0, 1] = s11 / det, -s01 / det
        SI[:, 1, 0], SI[:, 1, 1] = -s10 / det, s00 / det
        K = _mm(P[:, :, :2], SI)                       # (k, 3, 2) = P H^T S^-1
        y = z - x[:, :2]
        x = x + (K[:, :, 0] * y[:, 0, None] + K[:, :, 1] * y[:, 1, None])
        A = np.zeros_like(P)
        A[:, 0, 0] = A[:, 1, 1] = A[:, 2, 2] = 1.0
        A[:, :, :2] = A[:, :, :2] - K                  # I - K H
        P = _mm(_mm(A, P), _t(A)) + _mm(_mm(K, Rs), _t(K))
        x[:, 2] = wrap_angle(x[:, 2])
        self.x[idx] = x
        self.P[idx] = _sym(P)
        self._refresh(idx)

    def _update_heading(self, idx, theta, var):
        """EKF update of rows ``idx`` with heading fixes, H = [0 0 1], wrapped innovation."""
        x, P = self.x[idx], self.P[idx]
        SI = 1.0 / (P[:, 2, 2] + var)
        K = P[:, :, 2] * SI[:, None]                   # (k, 3)
        y = wrap_angle(theta - x[:, 2])
        x = x + K * y[:, None]
        A = np.zeros_like(P)
        A[:, 0, 0] = A[:, 1, 1] = 1.0
        A[:, :, 2] = -K
        A[:, 2, 2] = 1.0 - K[:, 2]                     # I - K H
        Kc = K[:, :, None]
        P = _mm(_mm(A, P), _t(A)) + _mm(Kc * var[:, None, None], _t(Kc))
        x[:, 2] = wrap_angle(x[:, 2])
        self.x[idx] = x
        self.P[idx] = _sym(P)
        self._refresh(idx)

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
        idx = self._rows(rows)
        k = len(idx)
        v = np.asarray(v, float).reshape(k)
        omega = np.asarray(omega, float).reshape(k)
        dt_given, dt = dt, float(dt)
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
        ready = self.ready[idx]
        status[finite & ~ready] = NOT_READY
        self.error[idx[finite & ~ready]] = _NOT_READY
        go = np.flatnonzero(finite & ready)
        if not len(go):
            return status
        sel, v, omega = idx[go], v[go], omega[go]
        x, P = self.x[sel], self.P[sel]
        th = np.ascontiguousarray(x[:, 2])
        cos_th, sin_th = np.cos(th), np.sin(th)
        F = np.zeros_like(P)
        F[:, 0, 0] = F[:, 1, 1] = F[:, 2, 2] = 1.0
        F[:, 0, 2] = -v * sin_th * dt
        F[:, 1, 2] = v * cos_th * dt
        xn = np.empty_like(x)
        xn[:, 0] = x[:, 0] + v * cos_th * dt
        xn[:, 1] = x[:, 1] + v * sin_th * dt
        xn[:, 2] = wrap_angle(th + omega * dt)
        P = _mm(_mm(F, P), _t(F)) + self.Q
        self.x[sel] = xn
        self.P[sel] = _sym(P)
        self._refresh(sel)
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
        bad = np.array([e is not None for e in err], bool)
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
        x, P = self.x[idx], self.P[idx]
        with np.errstate(all='ignore'):
            nx, ny = z[:, 0] - x[:, 0], z[:, 1] - x[:, 1]
            a = P[:, 0, 0] + R[:, 0, 0]
            b = 0.5 * ((P[:, 0, 1] + R[:, 0, 1]) + (P[:, 1, 0] + R[:, 1, 0]))
            c = P[:, 1, 1] + R[:, 1, 1]
            det = a * c - b * b
            q = (c * nx * nx - 2.0 * b * nx * ny + a * ny * ny) / det
        return np.where((a > 0.0) & (det > 0.0), q, np.inf)

    # -- the agent's fix -------------------------------------------------------------

    def _cov_in_gate(self, R):
        """``covariance_in_gate`` of each finite (k, 2, 2) fix, shape (k,) bool."""
        lo_b, hi_b = self.c_min / self.cov_factor, self.cov_factor * self.c_max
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
        idx = self._rows(rows)
        k = len(idx)
        z = np.asarray(z, float).reshape(k, 2)
        R = np.asarray(R, float).reshape(k, 2, 2)
        heading = np.asarray(heading, float).reshape(k)
        heading_var = np.asarray(heading_var, float).reshape(k)
        status = np.zeros(k, np.int8)
        self.rejection[idx] = None
        self.error[idx] = None
        ready = self.ready[idx].copy()

        finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(R), axis=(1, 2))
        fin = np.flatnonzero(finite)
        cov_bad = np.zeros(k, bool)
        cov_bad[fin] = ~self._cov_in_gate(R[fin])
        xmin, xmax, ymin, ymax = self.arena
        m = self.arena_margin
        inside = ((xmin - m <= z[:, 0]) & (z[:, 0] <= xmax + m)
                  & (ymin - m <= z[:, 1]) & (z[:, 1] <= ymax + m))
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
            self.last_R[idx[up]] = _sym(R[up])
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
                # Imported here: agent_core imports the kernel that imports this module.
                from wasser_agent.agent_core import FixRejected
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

    @property
    def raw_cov(self) -> np.ndarray:
        """ndarray, shape (n, 2, 2): the filters' unclamped position covariances [m^2]."""
        return self.P[:, :2, :2].copy()

    @property
    def heading(self) -> np.ndarray:
        """ndarray, shape (n,): heading estimates [rad] in (-pi, pi]."""
        return self.x[:, 2].copy()

    @property
    def heading_var(self) -> np.ndarray:
        """ndarray, shape (n,): heading variances [rad^2]."""
        return self.P[:, 2, 2].copy()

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
