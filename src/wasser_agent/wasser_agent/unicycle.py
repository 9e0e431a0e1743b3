"""Unicycle kinematics: the Remark 2 mapping and the discrete model eq. (1).

The laws in :mod:`wasser_agent.laws` output a planar velocity ``u`` for a
single integrator; the robots are unicycles (Robotarium GRITSbots).
"""

import numpy as np

__all__ = ['GRITSBOT_V_MAX', 'GRITSBOT_OMEGA_MAX', 'MAPPINGS', 'wrap_angle', 'to_unicycle',
           'lookahead_to_unicycle', 'lookahead_to_unicycle_array', 'unicycle_step']

#: Planar-velocity-to-unicycle mappings: ``'lookahead'`` (default) and the paper's ``'remark2'``.
MAPPINGS = ('lookahead', 'remark2')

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


def lookahead_to_unicycle(u, theta, lookahead, v_max=GRITSBOT_V_MAX,
                          omega_max=GRITSBOT_OMEGA_MAX):
    """Unicycle commands that move the look-ahead point at velocity ``u``.

    The point ``p = (x, y) + l (cos theta, sin theta)`` ahead of the wheel axis
    moves at ``dp/dt = v e + l omega e_perp`` (a near-identity diffeomorphism,
    as the Robotarium's ``si_to_uni``), so ``v = u . e`` and
    ``omega = (u . e_perp) / l`` realize ``u`` exactly, as long as neither limit
    clips.  With ``l >= v_max / omega_max`` no ``|u| <= v_max`` is clipped.

    Parameters
    ----------
    u : array_like, shape (2,)
        Desired velocity of the look-ahead point (m/s).
    theta : float
        Heading (rad).
    lookahead : float
        ``l`` (m), > 0.
    v_max, omega_max : float, optional
        Limits (m/s, rad/s).

    Returns
    -------
    v : float
        Linear velocity (m/s).
    omega : float
        Angular velocity (rad/s).
    realized : numpy.ndarray, shape (2,)
        The point's velocity these commands give (m/s): ``u`` unless a limit clipped.

    Notes
    -----
    :func:`lookahead_to_unicycle_array` for one robot, bit for bit: its operations in
    Python floats (its cosine and sine the same numpy calls on the same 1-element
    argument), the form a single agent's step takes.
    """
    th = np.asarray(theta, dtype=float).reshape(1)
    if not lookahead > 0.0:     # the array form's numpy warnings and infinities
        v, omega, realized = lookahead_to_unicycle_array(np.reshape(u, (1, 2)), th,
                                                         lookahead, v_max, omega_max)
        return float(v[0]), float(omega[0]), realized[0]
    cs = np.empty(2)
    np.cos(th, out=cs[0:1])
    np.sin(th, out=cs[1:2])
    c, s = cs.tolist()
    ux, uy = np.asarray(u, dtype=float).reshape(2).tolist()
    v = min(max(ux * c + uy * s, -v_max), v_max)
    omega = min(max((uy * c - ux * s) / lookahead, -omega_max), omega_max)
    lw = lookahead * omega
    return v, omega, np.array((v * c - lw * s, v * s + lw * c))


def lookahead_to_unicycle_array(u, theta, lookahead, v_max=GRITSBOT_V_MAX,
                                omega_max=GRITSBOT_OMEGA_MAX):
    """:func:`lookahead_to_unicycle` of a batch, elementwise (the kernel's mapping).

    Parameters
    ----------
    u : array_like, shape (n, 2)
        Desired velocities of the look-ahead points (m/s).
    theta : array_like, shape (n,)
        Headings (rad).
    lookahead : float
        ``l`` (m), > 0.
    v_max, omega_max : float, optional
        Limits (m/s, rad/s).

    Returns
    -------
    v, omega : numpy.ndarray, shape (n,)
        Linear (m/s) and angular (rad/s) velocities.
    realized : numpy.ndarray, shape (n, 2)
        The points' velocities these commands give (m/s).
    """
    u = np.asarray(u, dtype=float).reshape(-1, 2)
    theta = np.asarray(theta, dtype=float).reshape(-1)
    c, s = np.cos(theta), np.sin(theta)
    ux, uy = u[:, 0], u[:, 1]
    v = np.minimum(np.maximum(ux * c + uy * s, -v_max), v_max)
    omega = np.minimum(np.maximum((uy * c - ux * s) / lookahead, -omega_max), omega_max)
    lw = lookahead * omega
    realized = np.empty((len(v), 2))
    np.subtract(v * c, lw * s, out=realized[:, 0])
    np.add(v * s, lw * c, out=realized[:, 1])
    return v, omega, realized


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
