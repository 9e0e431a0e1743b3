"""Gaussian belief estimator: an EKF over the unicycle state (x, y, theta).

Each robot keeps a Gaussian belief ``mu_i = N(m_i, C_i)`` over its planar
position (Sec. III-A). The belief comes from an extended Kalman filter whose
motion model is the noise-free discrete unicycle of eq. (1) and whose
measurements are absolute position fixes with a time-varying covariance.

Assumption 1 requires every eigenvalue of ``C_i`` to stay in
``[c_min, c_max]``. The estimator enforces this on the *exposed* belief only;
see :class:`BeliefEstimator` for why the filter's own covariance is left
untouched.

Pure maths: no ROS import, no randomness.
"""

import math
import functools
from typing import NamedTuple

import numpy as np

from wasser_agent.unicycle import unicycle_step, wrap_angle

# Measurement model of a position fix: z = H x + noise, H = [I_2 0].
H_POS = np.array([[1.0, 0.0, 0.0],
                  [0.0, 1.0, 0.0]])
H_HEADING = np.array([[0.0, 0.0, 1.0]])


def _angle_residual(a, b):
    """Innovation of a heading measurement, wrapped to (-pi, pi]."""
    return wrap_angle(a - b)


def unicycle_jacobian(x, v, dt):
    """Jacobian of eq. (1), :func:`wasser_agent.unicycle.unicycle_step`, in the state.

    Parameters
    ----------
    x : array_like, shape (3,)
        State ``(x [m], y [m], theta [rad])`` at which to linearise.
    v : float
        Linear velocity [m/s].
    dt : float
        Sampling period [s].

    Returns
    -------
    ndarray, shape (3, 3)
        ``F = d f / d x`` of eq. (1).
    """
    th = float(np.asarray(x, dtype=float).reshape(3)[2])
    return np.array([[1.0, 0.0, -v * np.sin(th) * dt],
                     [0.0, 1.0, v * np.cos(th) * dt],
                     [0.0, 0.0, 1.0]])


def clamp_eigenvalues(C, c_min, c_max):
    """Clip the eigenvalues of a symmetric matrix to ``[c_min, c_max]``.

    Implements the bound of Assumption 1, eq. (12), on a covariance.

    Parameters
    ----------
    C : array_like, shape (n, n)
        Symmetric matrix (a covariance [m^2]); it is symmetrised first.
    c_min, c_max : float
        Eigenvalue bounds [m^2], ``0 < c_min <= c_max``.

    Returns
    -------
    C_clamped : ndarray, shape (n, n)
        Symmetric matrix with the same eigenvectors and clipped eigenvalues.
    clamped : bool
        True iff some eigenvalue lay outside ``[c_min, c_max]``.
    """
    C = np.asarray(C, dtype=float)
    C = 0.5 * (C + C.T)
    lam, U = np.linalg.eigh(C)
    if np.all(lam >= c_min) and np.all(lam <= c_max):
        return C, False
    lam = np.clip(lam, c_min, c_max)
    C_c = (U * lam) @ U.T
    return 0.5 * (C_c + C_c.T), True


def _check_spd(M, name):
    """Raise ValueError unless M is a finite, symmetric, positive-definite matrix."""
    if not np.all(np.isfinite(M)):
        raise ValueError(f'{name} must be finite')
    scale = max(1.0, float(np.max(np.abs(M))))
    if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * scale):
        raise ValueError(f'{name} must be symmetric')
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        raise ValueError(f'{name} must be positive definite') from None


@functools.lru_cache(maxsize=None)
def unicycle_ekf_class():
    """:class:`UnicycleEKF`, built on first use.

    filterpy imports scipy.stats (about 0.6 s of CPU): an agent, whose filter is
    the batched :class:`wasser_agent.team_belief.TeamBelief`, never pays for it;
    this filterpy filter is the reference that one is tested against.
    """
    from filterpy.kalman import ExtendedKalmanFilter

    class UnicycleEKF(ExtendedKalmanFilter):
        """filterpy EKF with the unicycle motion model of eq. (1).

        filterpy's ``predict()`` propagates ``F x + B u``; here ``predict_x`` is
        replaced by the nonlinear unicycle step and ``F`` is reset to its
        Jacobian at the prior state before every prediction, so that
        ``P <- F P F^T + Q`` is the EKF covariance prediction.

        The control is ``u = (v [m/s], omega [rad/s])``; the step length is the
        attribute ``dt`` [s], set by :meth:`predict`.
        """

        def __init__(self):
            super().__init__(dim_x=3, dim_z=2, dim_u=2)
            self.dt = 0.0

        def predict_x(self, u=0):
            """Propagate the state mean by eq. (1) with the current ``dt``.

            Parameters
            ----------
            u : array_like, shape (2,)
                ``(v [m/s], omega [rad/s])``.
            """
            v, omega = np.asarray(u, dtype=float).reshape(2)
            self.x = unicycle_step(self.x.reshape(3), v, omega, self.dt).reshape(3, 1)

        def predict(self, u=0, dt=None):
            """EKF prediction over one step of length ``dt``.

            Parameters
            ----------
            u : array_like, shape (2,)
                ``(v [m/s], omega [rad/s])``.
            dt : float, optional
                Step length [s]; defaults to the current ``self.dt``.
            """
            if dt is not None:
                self.dt = float(dt)
            v = float(np.asarray(u, dtype=float).reshape(2)[0])
            # Linearise at the prior mean, before predict_x moves it.
            self.F = unicycle_jacobian(self.x, v, self.dt)
            super().predict(u)
            self.P = 0.5 * (self.P + self.P.T)

    return UnicycleEKF


def __getattr__(name):
    # ``from wasser_agent.belief import UnicycleEKF`` still works, lazily.
    if name == 'UnicycleEKF':
        return unicycle_ekf_class()
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')


class Belief(NamedTuple):
    """Snapshot of a robot's Gaussian belief ``N(m_i, C_i)``.

    Attributes
    ----------
    mean : ndarray, shape (2,)
        Mean position ``m_i`` [m].
    cov : ndarray, shape (2, 2)
        Position covariance ``C_i`` [m^2], lifted to Assumption 1's c_min, never cut.
    heading : float
        Heading estimate [rad] in (-pi, pi].
    heading_var : float
        Heading variance [rad^2].
    clamped : bool
        True iff an eigenvalue of the filter's covariance lies outside
        ``[c_min, c_max]`` (below: lifted in ``cov``; above: reported only).
    """

    mean: np.ndarray
    cov: np.ndarray
    heading: float
    heading_var: float
    clamped: bool


class BeliefEstimator:
    """Per-robot belief ``mu_i = N(m_i, C_i)`` from a unicycle EKF.

    Parameters
    ----------
    x0 : array_like, shape (3,)
        Initial state estimate ``(x [m], y [m], theta [rad])``.
    P0 : array_like, shape (3, 3)
        Initial state covariance (SPD) [m^2, m^2 rad, rad^2].
    pos_noise_std : float
        Process-noise standard deviation of each position coordinate per
        step, ``epsilon_x, epsilon_y`` of eq. (1) [m per step^(1/2)].
    heading_noise_std : float
        Process-noise standard deviation of the heading per step,
        ``epsilon_theta`` of eq. (1) [rad per step^(1/2)].
    c_min, c_max : float
        Eigenvalue bounds of Assumption 1, eq. (12) [m^2],
        ``0 < c_min <= c_max``.

    Notes
    -----
    The process noise ``Q = diag(pos^2, pos^2, heading^2)`` is added once per
    :meth:`predict` call, i.e. per step of eq. (1), independent of ``dt``.

    Assumption 1 bounds the covariance's eigenvalues to ``[c_min, c_max]``
    (eq. (12)).  The exposed covariance never claims more certainty than the
    filter has: an eigenvalue below ``c_min`` is lifted to it (a larger margin
    d_eff, never a smaller one), and an eigenvalue above ``c_max`` is kept as
    it is and *reported* (:attr:`above_c_max`, counted in
    :attr:`n_above_c_max`), not cut: cutting it would shrink the chance margin
    of eq. (8) below what the robot's real uncertainty needs.  The lift is
    never written back into the filter's ``P``.  ``clamped`` is true whenever
    the exposed covariance lies outside the bounds or was lifted.
    """

    def __init__(self, x0, P0, *, pos_noise_std, heading_noise_std, c_min, c_max):
        x0 = np.asarray(x0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        if x0.shape != (3,) or not np.all(np.isfinite(x0)):
            raise ValueError('x0 must be a finite array of shape (3,)')
        if P0.shape != (3, 3):
            raise ValueError('P0 must have shape (3, 3)')
        _check_spd(P0, 'P0')
        for name, val in (('pos_noise_std', pos_noise_std),
                          ('heading_noise_std', heading_noise_std)):
            if not np.isfinite(val) or val < 0.0:
                raise ValueError(f'{name} must be finite and >= 0')
        if not (np.isfinite(c_min) and np.isfinite(c_max) and 0.0 < c_min <= c_max):
            raise ValueError('need 0 < c_min <= c_max < inf')

        self.c_min = float(c_min)
        self.c_max = float(c_max)
        self.n_clamped = 0
        self.n_above_c_max = 0
        self._above = False
        self.ekf = unicycle_ekf_class()()
        self.ekf.x = x0.copy().reshape(3, 1)
        self.ekf.x[2, 0] = wrap_angle(self.ekf.x[2, 0])
        self.ekf.P = 0.5 * (P0 + P0.T)
        self.ekf.Q = np.diag([pos_noise_std ** 2, pos_noise_std ** 2,
                              heading_noise_std ** 2])
        self._refresh()

    # -- filter steps -----------------------------------------------------

    def predict(self, v, omega, dt):
        """Time update with the unicycle model, eq. (1).

        Parameters
        ----------
        v : float
            Commanded linear velocity [m/s].
        omega : float
            Commanded angular velocity [rad/s].
        dt : float
            Step length [s], > 0.

        Raises
        ------
        ValueError
            If ``dt <= 0`` or any argument is not finite.
        """
        if not (np.isfinite(v) and np.isfinite(omega) and np.isfinite(dt)):
            raise ValueError('v, omega and dt must be finite')
        if dt <= 0.0:
            raise ValueError(f'dt must be > 0, got {dt}')
        self.ekf.predict(np.array([v, omega], dtype=float), dt=dt)
        self._refresh()

    def update(self, z, R):
        """Measurement update with a position fix ``z = (x, y) + noise``.

        Parameters
        ----------
        z : array_like, shape (2,)
            Measured position [m].
        R : array_like, shape (2, 2)
            Covariance of this fix [m^2] (SPD); may change every call.

        Raises
        ------
        ValueError
            If ``z`` or ``R`` has the wrong shape, is not finite, or ``R`` is
            not symmetric positive definite. The filter is left unchanged.
        """
        z = np.asarray(z, dtype=float)
        R = np.asarray(R, dtype=float)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            raise ValueError('z must be a finite array of shape (2,)')
        if R.shape != (2, 2):
            raise ValueError('R must have shape (2, 2)')
        _check_spd(R, 'R')
        # filterpy subtracts Hx (2, 1) from z: z must be a column too.
        self.ekf.update(z.reshape(2, 1), lambda x: H_POS, lambda x: H_POS @ x,
                        R=0.5 * (R + R.T))
        self.ekf.x[2, 0] = wrap_angle(self.ekf.x[2, 0])
        self.ekf.P = 0.5 * (self.ekf.P + self.ekf.P.T)
        self._refresh()

    def nis(self, z, R):
        """Normalized innovation squared of a position fix against the prediction.

        ``nu^T S^-1 nu`` with ``nu = z - H x`` and ``S = H P H^T + R``, H = [I_2 0]:
        chi-square with 2 degrees of freedom when the filter is consistent
        (Bar-Shalom, Li and Kirubarajan 2001, Sec. 5.4), the statistic of the
        innovation gate (docs/safety.md, "Input plausibility gates").

        Parameters
        ----------
        z : array_like, shape (2,)
            Measured position [m].
        R : array_like, shape (2, 2)
            Its covariance [m^2].

        Returns
        -------
        float
            The statistic [-]; inf when S is not positive definite (a fix that
            cannot be weighed is not used).
        """
        nu = np.asarray(z, float).reshape(2) - self.ekf.x[:2, 0]
        S = self.ekf.P[:2, :2] + np.asarray(R, float).reshape(2, 2)
        a, b, c = float(S[0, 0]), 0.5 * float(S[0, 1] + S[1, 0]), float(S[1, 1])
        det = a * c - b * b
        if not (a > 0.0 and det > 0.0):
            return math.inf
        x, y = float(nu[0]), float(nu[1])
        return (c * x * x - 2.0 * b * x * y + a * y * y) / det

    def update_heading(self, theta, var):
        """Measurement update with a heading fix (compass, motion capture, odometry).

        The paper treats the heading as known (Sec. III-A); a robot's localization
        (and the simulator's fix) reports it with a variance, fused here so the
        Remark 2 mapping uses a filtered heading. The innovation is wrapped.

        Parameters
        ----------
        theta : float
            Measured heading [rad].
        var : float
            Its variance [rad^2], > 0.

        Raises
        ------
        ValueError
            If ``theta`` is not finite or ``var`` is not finite and positive.
        """
        if not np.isfinite(theta) or not (np.isfinite(var) and var > 0.0):
            raise ValueError('heading fix needs a finite theta and a finite var > 0')
        self.ekf.update(np.array([[float(theta)]]), lambda x: H_HEADING,
                        lambda x: H_HEADING @ x, R=np.array([[float(var)]]),
                        residual=_angle_residual)
        self.ekf.x[2, 0] = wrap_angle(self.ekf.x[2, 0])
        self.ekf.P = 0.5 * (self.ekf.P + self.ekf.P.T)
        self._refresh()

    # -- exposed belief ---------------------------------------------------

    def _refresh(self):
        """Recompute the exposed position covariance after a filter step (class notes)."""
        P = self.ekf.P
        a, c = float(P[0, 0]), float(P[1, 1])
        off = 0.5 * float(P[0, 1] + P[1, 0])
        half = 0.5 * (a + c)
        rad = math.hypot(0.5 * (a - c), off)
        lam_min, lam_max = half - rad, half + rad
        C = np.array(((a, off), (off, c)))
        self._above = lam_max > self.c_max
        if lam_min < self.c_min:
            C, _ = clamp_eigenvalues(C, self.c_min, math.inf)
        self._cov = C
        self._clamped = self._above or lam_min < self.c_min
        self.n_clamped += self._clamped
        self.n_above_c_max += self._above

    @property
    def state(self):
        """ndarray, shape (3,): full state estimate (x [m], y [m], theta [rad])."""
        return self.ekf.x.reshape(3).copy()

    @property
    def state_cov(self):
        """ndarray, shape (3, 3): the filter's unclamped state covariance."""
        return self.ekf.P.copy()

    @property
    def mean(self):
        """ndarray, shape (2,): mean position ``m_i`` [m]."""
        return self.ekf.x[:2, 0].copy()

    @property
    def cov(self):
        """ndarray, shape (2, 2): position covariance ``C_i`` [m^2], lifted to c_min (eq. (12))."""
        return self._cov.copy()

    @property
    def raw_cov(self):
        """ndarray, shape (2, 2): the filter's unclamped position covariance [m^2]."""
        return self.ekf.P[:2, :2].copy()

    @property
    def above_c_max(self):
        """bool: the exposed covariance exceeds c_max (reported, not cut)."""
        return self._above

    @property
    def clamped(self):
        """bool: whether the current exposed covariance was clamped."""
        return self._clamped

    @property
    def heading(self):
        """float: heading estimate [rad] in (-pi, pi]."""
        return float(self.ekf.x[2, 0])

    @property
    def heading_var(self):
        """float: heading variance [rad^2]."""
        return float(self.ekf.P[2, 2])

    def belief(self):
        """Return the current belief ``N(m_i, C_i)`` and heading.

        Returns
        -------
        Belief
            Copies of the mean [m], clamped covariance [m^2], heading [rad],
            heading variance [rad^2] and the clamp flag.
        """
        return Belief(self.mean, self.cov, self.heading, self.heading_var,
                      self._clamped)
