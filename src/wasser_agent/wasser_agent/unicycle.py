"""Unicycle kinematics: the Remark 2 mapping and the discrete model eq. (1).

The laws in :mod:`wasser_agent.laws` output a planar velocity ``u`` for a
single integrator; the robots are unicycles (Robotarium GRITSbots).
"""
import numpy as np

__all__ = ['GRITSBOT_V_MAX', 'GRITSBOT_OMEGA_MAX', 'wrap_angle', 'to_unicycle',
           'unicycle_step']

#: GRITSbot linear speed limit (m/s).
GRITSBOT_V_MAX = 0.2
#: GRITSbot angular speed limit (rad/s).
GRITSBOT_OMEGA_MAX = 3.6


def wrap_angle(a):
    """Wrap angles to ``(-pi, pi]`` (rad)."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
    # mod() can round up to exactly 2 pi for inputs just below pi + 2 pi k.
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def _out(x):
    return float(x) if np.ndim(x) == 0 else x


def to_unicycle(u, theta, k_omega, v_max=GRITSBOT_V_MAX, omega_max=GRITSBOT_OMEGA_MAX):
    """Map a desired planar velocity to unicycle commands (Remark 2).

    ``v = u_x cos(theta) + u_y sin(theta)`` and
    ``omega = k_omega (-u_x sin(theta) + u_y cos(theta))``, each clipped to
    ``[-v_max, v_max]`` and ``[-omega_max, omega_max]``. A negative ``v``
    (driving backwards) is kept: it is the projection Remark 2 prescribes.

    Parameters
    ----------
    u : array_like, shape (..., 2)
        Desired planar velocity (m/s), e.g. ``(N, 2)`` or ``(2,)``.
    theta : array_like, shape (...)
        Heading (rad).
    k_omega : float
        Heading gain (rad/m), ``> 0``.
    v_max : float, optional
        Linear speed limit (m/s); default GRITSbot 0.2 m/s.
    omega_max : float, optional
        Angular speed limit (rad/s); default GRITSbot 3.6 rad/s.

    Returns
    -------
    v : numpy.ndarray or float, shape (...)
        Linear velocity (m/s).
    omega : numpy.ndarray or float, shape (...)
        Angular velocity (rad/s).
    """
    u = np.asarray(u, dtype=float)
    c = np.cos(theta)
    s = np.sin(theta)
    v = np.clip(u[..., 0] * c + u[..., 1] * s, -v_max, v_max)
    omega = np.clip(k_omega * (-u[..., 0] * s + u[..., 1] * c), -omega_max, omega_max)
    return _out(v), _out(omega)


def unicycle_step(pose, v, omega, dt):
    """One noise-free step of the discrete unicycle model, eq. (1).

    ``x += v cos(theta) dt``, ``y += v sin(theta) dt``, ``theta += omega dt``
    (forward Euler, using the heading at the start of the step), with the new
    heading wrapped to ``(-pi, pi]``.

    Parameters
    ----------
    pose : array_like, shape (..., 3)
        ``(x, y, theta)`` in m, m, rad.
    v : float or array_like, shape (...)
        Linear velocity (m/s).
    omega : float or array_like, shape (...)
        Angular velocity (rad/s).
    dt : float
        Sampling period (s).

    Returns
    -------
    numpy.ndarray, shape (..., 3)
        Next pose.
    """
    pose = np.asarray(pose, dtype=float)
    th = pose[..., 2]
    out = np.empty(np.broadcast_shapes(pose.shape, np.shape(v) + (1,), np.shape(omega) + (1,)))
    out[..., 0] = pose[..., 0] + v * np.cos(th) * dt
    out[..., 1] = pose[..., 1] + v * np.sin(th) * dt
    out[..., 2] = wrap_angle(th + omega * dt)
    return out
