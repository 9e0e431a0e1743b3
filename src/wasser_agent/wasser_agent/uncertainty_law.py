"""The ``'uncertainty'`` controller: a law that uses the beliefs' covariances where they
change the outcome (derivation and assumptions: docs/uncertainty_law.md).

The Wasserstein law lets the covariances enter through the Bures term of W2, which
moves a pair distance by B / (2 d): millimetres at the spacings the safety filter
keeps.  This law puts them where the model says they act:

* **Jitter-aware rest lengths (U1).**  The filter's buffer beta (eq. B1 of
  docs/safety.md) absorbs a per-step belief jitter of q^2, the Kalman correction of a
  filter in steady state.  A robot whose localization is poor is far from steady
  state for hundreds of steps (its covariance falls as r^2 / k), and its mean jumps
  by much more than q per step.  The rest length of pair (i, j) is the filter's
  margin with B1 evaluated on the pair's own predicted correction covariances
  :func:`correction_covariance`, never less than the filter's: uncertain robots are
  given the room their jitter needs, instead of resting where it trips recoveries.
* **Information-weighted consensus (U2).**  The formation consensus (eq. S3) and the
  meeting point (eq. S5) weight a neighbour by its precision relative to this
  robot's, ``a_ij = 2 / K * p_j / (p_i + p_j)`` with ``p = 1 / tr C``: a well-localized
  robot barely follows a poorly localized neighbour's estimate, which follows it.

Pure maths: no rclpy.
"""
import math

import numpy as np

__all__ = ['correction_covariance', 'jitter_variance', 'rest_lengths', 'precision',
           'pair_weights', 'information_meeting', 'formation_control', 'uncertainty_control']


def _lambda_max(C):
    """Largest eigenvalue of symmetric 2x2 matrices (..., 2, 2)."""
    C = np.asarray(C, float)
    a, b, d = C[..., 0, 0], 0.5 * (C[..., 0, 1] + C[..., 1, 0]), C[..., 1, 1]
    return 0.5 * (a + d) + np.hypot(0.5 * (a - d), b)


def correction_covariance(C, R, process_noise, belief='ekf'):
    """Covariance of the next step's change of a belief mean [m^2], shape (..., 2, 2).

    EKF: the next prior is ``P = C + q^2 I`` and the fix (covariance ``R``, the last
    one's as its forecast) moves the mean by the Kalman correction ``K nu``, whose
    covariance is ``P (P + R)^-1 P``.  In steady state (scalar: ``P^2 = q^2 (P + r^2)``)
    it is ``q^2 I``, what the filter's buffer assumes; after ``k`` fixes of a robot
    started at ``C = R = r^2``, ``P ~ r^2 / k`` and it is ``~ r^2 / k^2``.
    Raw beliefs (the fix itself): two independent fixes differ by ``2 R``.
    """
    C = np.asarray(C, float)
    R = np.asarray(R, float)
    if belief == 'raw':
        return 2.0 * R
    P = C + process_noise ** 2 * np.eye(2)
    return P @ np.linalg.solve(P + R, P)


def jitter_variance(C, R, process_noise, belief='ekf'):
    """Largest per-step variance of a belief mean's change [m^2] (worst direction)."""
    return _lambda_max(correction_covariance(C, R, process_noise, belief))


def rest_lengths(C_i, R_i, C_j, R_j, *, base, buffer, kappa, process_noise, sigmas, gamma,
                 dt, belief='ekf'):
    """Rest lengths s_ij of eq. (U1) [m], shape (K,).

    ``s_ij = base - buffer + max(buffer, beta_ij) + kappa sqrt(lambda_max(C_i + C_j))``
    with ``beta_ij = sigmas sqrt(J_i + J_j) / sqrt(1 - (1 - gamma dt)^2)``: eq. (B1)
    with the pair's own jitter ``J = lambda_max`` of :func:`correction_covariance` in
    place of the steady state's ``q^2`` each.  ``base`` is the rest length of the
    baselines (``d_th + buffer + 2 l + spacing_slack``), so in steady state
    (``J = q^2``) this is the Wasserstein law's rest length: the filter's margin.
    """
    C_j = np.asarray(C_j, float).reshape(-1, 2, 2)
    R_j = np.asarray(R_j, float).reshape(-1, 2, 2)
    if not len(C_j):
        return np.zeros(0)
    rho = 1.0 - gamma * dt
    J_i = jitter_variance(C_i, R_i, process_noise, belief)
    J_j = jitter_variance(C_j, R_j, process_noise, belief)
    beta = sigmas * np.sqrt(J_i + J_j) / math.sqrt(max(1.0 - rho * rho, 1e-12))
    chance = kappa * np.sqrt(np.maximum(_lambda_max(np.asarray(C_i, float) + C_j), 0.0))
    return base - buffer + np.maximum(buffer, beta) + chance


def precision(C):
    """Scalar precision ``1 / tr C`` [1/m^2] of covariances (..., 2, 2)."""
    C = np.asarray(C, float)
    return 1.0 / np.maximum(C[..., 0, 0] + C[..., 1, 1], 1e-18)


def pair_weights(C_i, C_j):
    """Consensus weights of eq. (U2): ``a_ij = (2 / K) p_j / (p_i + p_j)``, shape (K,).

    Equal precisions give ``1 / K`` (the equal-neighbour weights of eq. S3); each is in
    ``(0, 2 / K)``, so the sum of a row is below 2.
    """
    p_j = precision(np.asarray(C_j, float).reshape(-1, 2, 2))
    if not len(p_j):
        return np.zeros(0)
    p_i = float(precision(C_i))
    return (2.0 / len(p_j)) * p_j / (p_i + p_j)


def information_meeting(z_i, C_i, z_j, C_j):
    """Eq. (U2) for the meeting point: the precision-weighted mean of the estimates.

    ``z_i <- (p_i z_i + sum_j p_j z_j) / (p_i + sum_j p_j)`` with ``p = 1 / tr C`` of
    the robots' current beliefs: a convex combination with a positive own weight,
    equal-neighbour averaging (eq. S5) when the precisions are equal.
    """
    z_i = np.asarray(z_i, float)
    z_j = np.asarray(z_j, float).reshape(-1, 2)
    if not len(z_j):
        return z_i.copy()
    p_i = float(precision(C_i))
    p_j = precision(np.asarray(C_j, float).reshape(-1, 2, 2))
    return (p_i * z_i + p_j @ z_j) / (p_i + float(p_j.sum()))


def _cap(u, speed):
    norm = math.hypot(u[0], u[1])
    return u * (speed / norm) if norm > speed else u


def formation_control(m_i, C_i, m_j, C_j, slots, gains, centre=None):
    """Eq. (S3) with the weights of eq. (U2) (and the pin of eq. S3' when ``centre``)."""
    o_i, o_j = (np.asarray(o, float) for o in slots)
    m_j = np.asarray(m_j, float).reshape(-1, 2)
    a = pair_weights(C_i, C_j)
    u = gains.k_spacing * (a @ ((m_j - o_j.reshape(-1, 2)) - (m_i - o_i)).reshape(-1, 2)) \
        if len(m_j) else np.zeros(2)
    if centre is not None:
        pin = gains.k_target * (np.asarray(centre, float) - (m_i - o_i))
        u = _cap(u, gains.target_cohesion * gains.v_max) + _cap(pin, gains.v_max)
    return _cap(u, gains.v_max), a


def uncertainty_control(task, m_i, C_i, m_j, C_j, *, gains, d_th, target=None, spacing=None,
                        slots=None, obstacles=None, team_size=None):
    """Nominal input of the ``'uncertainty'`` controller (see the module docstring).

    Rendezvous and target: the ``'spacing'`` law (S1, S2, S4, S5) on Euclidean
    distances with the rest lengths ``spacing`` of :func:`rest_lengths`.  Formation:
    :func:`formation_control`.  Returns a :class:`wasser_agent.laws.LawResult`.
    """
    from wasser_agent.laws import LawResult, nominal_control
    m_i = np.asarray(m_i, float)
    m_j = np.asarray(m_j, float).reshape(-1, 2)
    dist = np.linalg.norm(m_i - m_j, axis=-1)
    if task == 'formation':
        if slots is None:
            raise ValueError("the 'uncertainty' formation needs slots (own, neighbours)")
        u, a = formation_control(m_i, C_i, m_j, C_j, slots, gains, target)
        return LawResult(u, a, dist, 0)
    return nominal_control('distance', task, m_i, C_i, m_j, C_j, gains=gains, d_th=d_th,
                           target=target, spacing=spacing, obstacles=obstacles,
                           team_size=team_size)
