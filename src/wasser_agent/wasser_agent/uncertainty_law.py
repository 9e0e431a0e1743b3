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
           'pair_weights', 'information_meeting', 'uncertainty_control']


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
    # By components (no LAPACK, no stacked BLAS): a robot's value is the same in any
    # batch.  P = C + q^2 I, S = P + R, X = S^-1 P by the adjugate, then P X.
    q2 = process_noise ** 2
    p00, p01, p10, p11 = C[..., 0, 0] + q2, C[..., 0, 1], C[..., 1, 0], C[..., 1, 1] + q2
    s00, s01, s10, s11 = p00 + R[..., 0, 0], p01 + R[..., 0, 1], p10 + R[..., 1, 0], \
        p11 + R[..., 1, 1]
    det = s00 * s11 - s01 * s10
    x00, x01 = (s11 * p00 - s01 * p10) / det, (s11 * p01 - s01 * p11) / det
    x10, x11 = (s00 * p10 - s10 * p00) / det, (s00 * p11 - s10 * p01) / det
    return np.stack((np.stack((p00 * x00 + p01 * x10, p00 * x01 + p01 * x11), -1),
                     np.stack((p10 * x00 + p11 * x10, p10 * x01 + p11 * x11), -1)), -2)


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
    return _edge_pair_weights(float(precision(C_i)), p_j, len(p_j))


def _edge_pair_weights(p_i, p_j, k):
    """Eq. (U2) per edge from the precisions: own ``p_i``, neighbour ``p_j``, ``k`` = K_i."""
    return (2.0 / k) * p_j / (p_i + p_j)


def information_meeting(z_i, C_i, z_j, C_j):
    """Eq. (U2) for the meeting point: the precision-weighted mean of the estimates.

    ``z_i <- (p_i z_i + sum_j p_j z_j) / (p_i + sum_j p_j)`` with ``p = 1 / tr C`` of
    the robots' current beliefs: a convex combination with a positive own weight,
    equal-neighbour averaging (eq. S5) when the precisions are equal.
    """
    z_i = np.asarray(z_i, float)
    z_j = np.asarray(z_j, float).reshape(-1, 2)
    p_j = precision(np.asarray(C_j, float).reshape(-1, 2, 2)).reshape(-1)
    return _information_meeting(z_i.reshape(1, 2), precision(C_i).reshape(1),
                                np.zeros(len(z_j), np.intp), z_j, p_j)[0]


def _information_meeting(z_i, p_i, owner, z_j, p_j):
    """Eq. (U2) for ``n`` robots at once: z_i (n, 2), p_i (n,), edges owner, z_j, p_j (E,).

    Sums in edge order (:func:`numpy.bincount`); a robot without edges keeps ``z_i``.
    """
    n = len(z_i)
    count = np.bincount(owner, minlength=n)
    num = np.empty((n, 2))
    num[:, 0] = np.bincount(owner, weights=p_j * z_j[:, 0], minlength=n)
    num[:, 1] = np.bincount(owner, weights=p_j * z_j[:, 1], minlength=n)
    num = p_i[:, None] * z_i + num
    den = p_i + np.bincount(owner, weights=p_j, minlength=n)
    return np.where((count > 0)[:, None], num / den[:, None], z_i)


def uncertainty_control(task, m_i, C_i, m_j, C_j, *, gains, d_th, target=None, spacing=None,
                        slots=None, obstacles=None, team_size=None):
    """Nominal input of the ``'uncertainty'`` controller (see the module docstring).

    Rendezvous and target: the ``'spacing'`` law (S1, S2, S4, S5) on Euclidean
    distances with the rest lengths ``spacing`` of :func:`rest_lengths`.  Formation:
    eq. (S3) with the weights of eq. (U2) (and the pin of eq. S3' when ``target``).
    Returns a :class:`wasser_agent.laws.LawResult`; one robot of
    :func:`wasser_agent.team_laws.team_nominal`.
    """
    import dataclasses

    from wasser_agent.laws import nominal_control
    if task == 'formation':
        if slots is None:
            raise ValueError("the 'uncertainty' formation needs slots (own, neighbours)")
        return nominal_control('uncertainty', task, m_i, C_i, m_j, C_j,
                               gains=dataclasses.replace(gains, law='spacing'), d_th=d_th,
                               target=target, slots=slots)
    return nominal_control('distance', task, m_i, C_i, m_j, C_j, gains=gains, d_th=d_th,
                           target=target, spacing=spacing, obstacles=obstacles,
                           team_size=team_size)
