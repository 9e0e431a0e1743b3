"""Score a run: every metric of the paper and of our two traps, from a :class:`RunData`.

A bag recorded by the ROS system and a reference trajectory of the same scenario
and seed go through the same :func:`score_run`, so they score the same.
"""
import math
from typing import Dict

import numpy as np

from wasser_agent.gaussian import bures_sq
from wasser_agent.laws import circle_distances
from wasser_agent.safety import kappa_eps, lambda_max_2x2
from wasser_eval import metrics as M
from wasser_eval.run_data import RunData, from_bag, from_trajectory, optional_float

#: Keys of a score, in table order.
SCORE_KEYS = (
    'task', 'controller', 'n_robots', 'steps', 'dt', 'noise', 'seed', 'belief',
    'hcost_initial', 'hcost_final', 'disagreement_all_pairs_final', 'components_final',
    'ever_disconnected', 'formation_error_final', 'lambda2_initial', 'lambda2_min',
    'lambda2_final', 'min_pair_distance', 'collisions', 'chance_violation_rate',
    'qp_fallbacks', 'converged', 'settling_time_s', 'convergence_rate',
    'convergence_rate_bound', 'bures_to_distance_ratio', 'target_time_s', 'd_eff_max',
    'max_distance_to_centroid_final', 'partial')


def largest_margin(scenario: dict, covs: np.ndarray) -> float:
    """Largest margin the CBF enforced over the run [m]: d_eff (8) plus the safety buffer."""
    finite = covs[np.isfinite(covs).all(axis=(-1, -2))]
    lam = lambda_max_2x2(finite).max() if finite.size else 0.0
    # lambda_max(C_i + C_j) <= lambda_max(C_i) + lambda_max(C_j) <= 2 max lambda_max.
    return (scenario['d_th'] + scenario.get('safety_buffer', 0.0)
            + kappa_eps(scenario['eps']) * math.sqrt(2.0 * max(lam, 0.0)))


def bures_to_distance_ratio(means: np.ndarray, covs: np.ndarray, R_s: float) -> float:
    """Mean of (W2 - ||m_i - m_j||) / ||m_i - m_j|| over neighbouring pairs and steps.

    How much the Bures term of eq. (4) changes the pair distances the laws act on:
    where it is ~0, the Wasserstein and distance-based laws coincide.
    """
    n = means.shape[1]
    iu, ju = np.triu_indices(n, 1)
    ok = np.isfinite(means).all(axis=(1, 2)) & np.isfinite(covs).all(axis=(1, 2, 3))
    m, C = means[ok], covs[ok]
    d = np.linalg.norm(m[:, iu] - m[:, ju], axis=-1)
    near = (d <= R_s) & (d > 0)
    if not near.any():
        return float('nan')
    w = np.sqrt(d ** 2 + bures_sq(C[:, iu], C[:, ju]))
    return float(np.mean((w[near] - d[near]) / d[near]))


def score_run(run: RunData) -> Dict[str, object]:
    """Every headline metric of a run (see :data:`SCORE_KEYS`)."""
    s = run.scenario
    P = run.positions
    n, dt = P.shape[1], run.dt
    R_s, d_th = s['sensing_range'], s['d_th']
    hc = M.hcost(P, R_s)
    comps = M.n_components(M.adjacency(P, R_s))
    lam2 = M.algebraic_connectivity(P, R_s)
    d_eff = largest_margin(s, run.covs)
    spread = float(np.linalg.norm(P[-1] - P[-1].mean(0), axis=1).max())
    if s['task'] == 'formation':
        d_des = circle_distances(n, s['formation_radius'])
        error = M.formation_error(P, d_des, R_s)
        formation_final = float(error[-1])
    else:
        error = M.disagreement_v(P)
        formation_final = None
    settle = M.settling_time(error, dt)
    V = M.disagreement_v(P)
    try:
        bound = M.theorem1_bound(P[0], d_th, R_s, s['c_max'], s['c_min'],
                                 s.get('k_consensus', 1.0)).rate
    except ValueError:
        bound = float('nan')
    target_time = None
    if s['task'] == 'target':
        target = np.asarray(s.get('target') or (1.2, 0.6), float)
        centroid_dist = np.linalg.norm(P.mean(axis=1) - target, axis=1)
        reached = np.flatnonzero(centroid_dist <= s['formation_radius'])
        target_time = float(reached[0] * dt) if reached.size else None
    out = {
        'task': s['task'], 'controller': s['controller'], 'n_robots': n,
        'steps': run.steps, 'dt': dt, 'noise': s['noise'], 'seed': s['seed'],
        'belief': s.get('belief', 'ekf'),
        'hcost_initial': float(hc[0]), 'hcost_final': float(hc[-1]),
        'disagreement_all_pairs_final': float(M.disagreement_all_pairs(P[-1])),
        'components_final': int(comps[-1]), 'ever_disconnected': bool((comps > 1).any()),
        'formation_error_final': formation_final,
        'lambda2_initial': float(lam2[0]), 'lambda2_min': float(lam2.min()),
        'lambda2_final': float(lam2[-1]),
        'min_pair_distance': float(M.min_pair_distance(P).overall),
        'collisions': int(M.collisions(P, s['collision_distance']).events),
        'chance_violation_rate': optional_float(M.chance_violation_rate(P, R_s, d_th)),
        'qp_fallbacks': int(run.fallback.sum()),
        'settling_time_s': optional_float(settle.time),
        'convergence_rate': optional_float(M.convergence_rate(V, dt)),
        'convergence_rate_bound': optional_float(bound),
        'bures_to_distance_ratio': optional_float(
            bures_to_distance_ratio(run.means, run.covs, R_s)),
        'target_time_s': target_time,
        'd_eff_max': d_eff,
        'max_distance_to_centroid_final': spread,
        'partial': bool(run.partial),
    }
    # Theorem 1 (ii): a d_eff-safe consensus set, i.e. every robot within sqrt(N) d_eff
    # of the centroid and the team in one piece; a formation within 10% of its V_F scale.
    if s['task'] == 'formation':
        scale = float(np.sum(circle_distances(n, s['formation_radius'])))
        out['converged'] = bool(formation_final <= 0.1 * scale and comps[-1] == 1)
    else:
        out['converged'] = bool(spread <= math.sqrt(n) * d_eff and comps[-1] == 1)
    return out


def score_bag(path) -> Dict[str, object]:
    """Score one bag (see :func:`wasser_eval.run_data.from_bag` for partial bags)."""
    out = score_run(from_bag(path))
    out['bag'] = str(path)
    return out


def score_trajectory(traj) -> Dict[str, object]:
    """Score a reference-runner :class:`~wasser_sim.reference.Trajectory`."""
    return score_run(from_trajectory(traj))
