"""The 'uncertainty' controller (docs/uncertainty_law.md): its terms against independent
computations, and its registration in the laws and the agent."""
import math

import numpy as np
import pytest

from wasser_agent.agent_core import AgentConfig, AgentCore, NeighborBelief
from wasser_agent.barriers import kappa_eps
from wasser_agent.laws import CONTROLLERS, LawGains, nominal_control
from wasser_agent.uncertainty_law import (correction_covariance, information_meeting,
                                          pair_weights, rest_lengths)

Q = 1e-3


def _steady(r):
    """Posterior variance of the scalar steady-state filter: P^2 = q^2 (P + r^2), C = P - q^2."""
    P = 0.5 * (Q ** 2 + math.sqrt(Q ** 4 + 4 * Q ** 2 * r ** 2))
    return P - Q ** 2


@pytest.mark.parametrize('r', [0.004, 0.02, 0.2])
def test_correction_is_q_squared_in_steady_state_whatever_the_fix_noise(r):
    C = _steady(r) * np.eye(2)
    assert np.allclose(correction_covariance(C, r * r * np.eye(2), Q), Q * Q * np.eye(2),
                       rtol=1e-9, atol=0)


def test_correction_covariance_against_monte_carlo_kalman_updates():
    rng = np.random.default_rng(4)
    C = np.array([[4e-4, 1e-4], [1e-4, 2e-4]])
    R = np.array([[0.01, -0.003], [-0.003, 0.004]])
    P = C + Q * Q * np.eye(2)
    K = P @ np.linalg.inv(P + R)
    n = 200_000
    prior_err = rng.multivariate_normal(np.zeros(2), P, n)
    fix_err = rng.multivariate_normal(np.zeros(2), R, n)
    step = (K @ (fix_err - prior_err).T).T          # the mean's change K (z - m^-)
    assert np.allclose(np.cov(step.T), correction_covariance(C, R, Q), rtol=0.02, atol=1e-7)
    # Raw beliefs move by the difference of two fixes.
    assert np.allclose(correction_covariance(C, R, Q, 'raw'), 2 * R)


KW = dict(base=0.2, buffer=0.0096, kappa=kappa_eps(0.05), process_noise=Q, sigmas=3.0,
          gamma=4.0, dt=0.033)


def test_rest_length_is_the_filters_margin_in_steady_state_and_larger_when_jittery():
    r = 0.02
    C = _steady(r) * np.eye(2)
    R = r * r * np.eye(2)
    margin = KW['base'] + KW['kappa'] * math.sqrt(2 * C[0, 0])
    steady = rest_lengths(C, R, [C], [R], **KW)
    assert steady[0] == pytest.approx(margin, abs=1e-12)
    # A neighbour on its first fix of 0.2 m: its mean will jump by ~0.14 m.
    R_bad = 0.04 * np.eye(2)
    jumpy = rest_lengths(C, R, [C, R_bad], [R, R_bad], **KW)
    assert jumpy[0] == pytest.approx(margin)
    rho = 1 - KW['gamma'] * KW['dt']
    J = correction_covariance(R_bad, R_bad, Q)[0, 0]
    beta = 3.0 * math.sqrt(Q * Q + J) / math.sqrt(1 - rho * rho)
    chance = KW['kappa'] * math.sqrt(C[0, 0] + R_bad[0, 0])
    assert jumpy[1] == pytest.approx(KW['base'] - KW['buffer'] + beta + chance, rel=1e-9)
    assert jumpy[1] > KW['base'] + chance + 0.1


def test_pair_weights_let_the_well_localized_anchor():
    same = pair_weights(np.eye(2) * 1e-4, [np.eye(2) * 1e-4] * 4)
    assert np.allclose(same, 0.25)
    precise = pair_weights(np.eye(2) * 1e-6, [np.eye(2) * 1e-4, np.eye(2) * 1e-6])
    assert precise[0] == pytest.approx((2 / 2) * 1e-2 / (1 + 1e-2))
    assert precise[1] == pytest.approx(0.5)
    vague = pair_weights(np.eye(2) * 1e-4, [np.eye(2) * 1e-6] * 3)
    assert np.all(vague > 0.6) and vague.sum() < 2


def test_information_meeting_is_the_precision_weighted_mean():
    z_i, z_j = np.array([0.0, 0.0]), np.array([[1.0, 0.0], [0.0, 2.0]])
    C = [np.eye(2) * 1e-4, np.eye(2) * 1e-4]
    assert np.allclose(information_meeting(z_i, np.eye(2) * 1e-4, z_j, C), [1 / 3, 2 / 3])
    w = np.array([1 / 2e-2, 1 / 2e-4, 1 / 2e-4])
    expect = (w[:, None] * np.vstack([z_i, z_j])).sum(0) / w.sum()
    assert np.allclose(information_meeting(z_i, np.eye(2) * 1e-2, z_j, C), expect)


def test_the_controller_is_registered_and_dispatched():
    assert 'uncertainty' in CONTROLLERS
    g = LawGains()
    m_j = np.array([[0.6, 0.0]])
    C = np.eye(2) * 1e-5
    res = nominal_control('uncertainty', 'rendezvous', np.zeros(2), C, m_j, C[None], gains=g,
                          d_th=0.15, spacing=np.array([0.2]), target=np.array([0.3, 0.0]),
                          team_size=2)
    ref = nominal_control('distance', 'rendezvous', np.zeros(2), C, m_j, C[None], gains=g,
                          d_th=0.15, spacing=np.array([0.2]), target=np.array([0.3, 0.0]),
                          team_size=2)
    assert np.allclose(res.u, ref.u) and res.u[0] > 0
    # Formation: a precise robot barely follows a vague neighbour's estimate.
    slots = (np.zeros(2), np.array([[0.5, 0.0]]))
    precise = nominal_control('uncertainty', 'formation', np.zeros(2), np.eye(2) * 1e-6,
                              [[0.6, 0.0]], [np.eye(2) * 1e-3], gains=g, d_th=0.15,
                              slots=slots)
    vague = nominal_control('uncertainty', 'formation', np.zeros(2), np.eye(2) * 1e-3,
                            [[0.6, 0.0]], [np.eye(2) * 1e-6], gains=g, d_th=0.15, slots=slots)
    assert 0 < precise.u[0] < 0.01 * vague.u[0]


def test_agent_gives_a_jittery_neighbour_room():
    cfg = AgentConfig(controller='uncertainty', n_robots=2)
    agent = AgentCore(0, cfg)
    agent.on_fix([0.0, 0.0], np.eye(2) * 4e-4, 0.0, 1e-4)
    calm = NeighborBelief(1, np.array([0.4, 0.0]), np.eye(2) * 1e-5, np.array([0.4, 0.0]),
                          np.eye(2) * 4e-4)
    jumpy = calm._replace(cov=np.eye(2) * 0.02, fix_cov=np.eye(2) * 0.04)
    own = agent.belief()

    def spacing(nb):
        return agent.kernel.spacing(own.cov[None], np.zeros(1, int), nb.cov[None],
                                    own.fix_cov[None], nb.fix_cov[None])
    s_calm, s_jumpy = spacing(calm), spacing(jumpy)
    assert s_jumpy[0] > s_calm[0] + 0.1
    d = agent.decide([calm])
    assert np.all(np.isfinite(d.u_nom)) and np.isfinite(d.v)
