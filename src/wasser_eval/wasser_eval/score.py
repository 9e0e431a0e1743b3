"""Score a run: the headline metrics from a bag or from a reference trajectory.

Both paths end in :func:`score_arrays`, so a recorded lockstep run and the
reference runner's trajectory of the same scenario and seed score the same.
"""
import math
from typing import Dict, Optional

import numpy as np

from wasser_agent.safety import kappa_eps, lambda_max_2x2
from wasser_eval import metrics as M
from wasser_eval.bag import BagError, read_bag


def largest_margin(scenario: dict, covs: np.ndarray) -> float:
    """Largest margin the CBF enforced over the run [m]: d_eff (8) plus the safety buffer."""
    lam = lambda_max_2x2(covs).max() if covs.size else 0.0
    # lambda_max(C_i + C_j) <= lambda_max(C_i) + lambda_max(C_j) <= 2 max lambda_max.
    return (scenario['d_th'] + scenario.get('safety_buffer', 0.0)
            + kappa_eps(scenario['eps']) * math.sqrt(2.0 * max(lam, 0.0)))


def score_arrays(scenario: dict, P: np.ndarray, covs: np.ndarray,
                 fallbacks: int = 0, partial: bool = False) -> Dict[str, object]:
    """Headline metrics of a run.

    Parameters
    ----------
    scenario : dict
        The run's scenario fields (``Scenario.to_dict()`` or a bag's stored one).
    P : ndarray, shape (T+1, N, 2)
        True positions at every step [m].
    covs : ndarray, shape (T, N, 2, 2)
        Published belief covariances [m^2] (for the run's largest d_eff).
    fallbacks : int
        Safety-filter fallbacks over the run.
    """
    R_s, d_th = scenario['sensing_range'], scenario['d_th']
    n = P.shape[1]
    hc = M.hcost(P, R_s)
    A = M.adjacency(P, R_s)
    comps = M.n_components(A)
    lam2 = M.algebraic_connectivity(P, R_s)
    d_eff = largest_margin(scenario, covs)
    spread = float(np.linalg.norm(P[-1] - P[-1].mean(0), axis=1).max())
    collisions = M.collisions(P, scenario['collision_distance'])
    out = {
        'task': scenario['task'], 'controller': scenario['controller'], 'n_robots': n,
        'steps': P.shape[0] - 1, 'dt': scenario['dt'], 'noise': scenario['noise'],
        'seed': scenario['seed'],
        'hcost_initial': float(hc[0]), 'hcost_final': float(hc[-1]),
        'disagreement_all_pairs_final': float(M.disagreement_all_pairs(P[-1])),
        'lambda2_initial': float(lam2[0]), 'lambda2_min': float(lam2.min()),
        'lambda2_final': float(lam2[-1]),
        'components_final': int(comps[-1]), 'ever_disconnected': bool((comps > 1).any()),
        'min_pair_distance': float(M.min_pair_distance(P).overall),
        'collisions': int(collisions.events),
        'chance_violation_rate': float(M.chance_violation_rate(P, R_s, d_th)),
        'qp_fallbacks': int(fallbacks),
        'd_eff_max': d_eff,
        'max_distance_to_centroid_final': spread,
        # Theorem 1 (ii): a d_eff-safe consensus set; every robot within sqrt(N) d_eff
        # of the centroid (the criterion) and the team in one piece.
        'converged': bool(spread <= math.sqrt(n) * d_eff and comps[-1] == 1),
    }
    if partial:
        out['partial'] = True
    return out


def bag_arrays(bag) -> Dict[str, np.ndarray]:
    """Ground-truth positions, belief covariances and fallbacks of a Wasser bag."""
    scenario = bag.scenario
    if scenario is None:
        raise BagError(f'{bag.path}: no scenario stored; not a bag recorded by wasser run')
    n, dt_ns = scenario['n_robots'], int(round(scenario['dt'] * 1e9))
    steps = scenario['steps']
    P = np.full((steps + 1, n, 2), np.nan)
    covs = np.full((steps, n, 2, 2), np.nan)
    fallbacks = 0
    for i in range(n):
        for m in bag.topic_messages(f'/robot_{i}/ground_truth'):
            k = _step_of(m.msg.header.stamp, dt_ns)
            if 0 <= k <= steps:
                P[k, i] = m.msg.pose.pose.position.x, m.msg.pose.pose.position.y
        for m in bag.topic_messages(f'/robot_{i}/belief'):
            k = int(m.msg.step)
            if 0 <= k < steps:
                covs[k, i] = np.asarray(m.msg.covariance, float).reshape(2, 2)
        fallbacks += sum(bool(m.msg.fallback)
                         for m in bag.topic_messages(f'/robot_{i}/safety_status'))
    return {'scenario': scenario, 'P': P, 'covs': covs, 'fallbacks': fallbacks}


def _step_of(stamp, dt_ns: int) -> int:
    return int(round((int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)) / dt_ns))


def score_bag(path, topic_regex: str = r'/robot_\d+/(ground_truth|belief|safety_status)'
              r'|/wasser/scenario') -> Dict[str, object]:
    """Score one bag; a bag missing steps at the end is scored up to its last complete one.

    Raises
    ------
    BagError
        When the bag cannot be read or holds no Wasser run.
    """
    bag = read_bag(path, topic_regex)
    arrays = bag_arrays(bag)
    P, covs = arrays['P'], arrays['covs']
    complete = np.flatnonzero(np.isfinite(P).all(axis=(1, 2)))
    if complete.size == 0:
        raise BagError(f'{path}: no step with every robot\'s ground truth')
    last = int(complete.max())
    first_gap: Optional[int] = next((k for k in range(last + 1) if k not in set(complete)), None)
    if first_gap is not None:
        last = first_gap - 1
    if last < 1:
        raise BagError(f'{path}: fewer than two complete steps recorded')
    partial = last < P.shape[0] - 1
    covs = covs[:last]
    covs = covs[np.isfinite(covs).all(axis=(1, 2, 3))]
    out = score_arrays(arrays['scenario'], P[:last + 1], covs, arrays['fallbacks'], partial)
    out['bag'] = str(path)
    return out


def score_trajectory(traj) -> Dict[str, object]:
    """Score a reference-runner :class:`~wasser_sim.reference.Trajectory`."""
    return score_arrays(traj.scenario.to_dict(), traj.positions, traj.covs,
                        int(traj.fallback.sum()))
