"""Score a run: every metric of the paper and of our two traps, from a :class:`RunData`.

A bag recorded by the ROS system and a reference trajectory of the same scenario
and seed go through the same :func:`score_run`, so they score the same.

Success criteria (``converged``), all on the true positions at the end of the run
and all in units of the spacing the CBF enforced then (:func:`enforced_spacing`, s):

* rendezvous: one component, and every robot within ``PACKING_SLACK`` times the
  radius of the tightest hexagonal packing of N robots s apart
  (:func:`wasser_eval.metrics.hex_packing_radius`) of the centroid;
* formation: one component, and the RMS over all pairs of the error of the pair
  distance to the circle's chord within :func:`formation_error_bound`;
* target: one component, and the centroid within :func:`target_radius` of the target.
"""
import math
from typing import Dict

import numpy as np

from wasser_agent.barriers import (kappa_eps, lambda_max_2x2, lookahead_step_error,
                                   resolve_buffer)
from wasser_agent.gaussian import bures_sq
from wasser_agent.laws import circle_distances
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
    'max_distance_to_centroid_final', 'partial',
    # Task-aware success criteria (see the module docstring): distances [m] and the
    # chance violation rate against the threshold the CBF enforces.
    'enforced_spacing', 'packing_radius', 'formation_rms_error_final',
    'formation_error_bound', 'target_radius', 'chance_violation_rate_enforced',
    # Steps on which a robot's filter had to recover a negative barrier, per robot-step.
    'recovery_fraction',
    # Control effort and recoveries (issue 16): the team's commanded path (sum of
    # ||u|| dt) and true path [m], and recovery steps per robot (mean, worst robot).
    'path_length', 'path_length_true', 'recovery_steps_per_robot', 'recovery_steps_max')

#: Safety and health keys every task's headline shows, after its own.
_HEADLINE_COMMON = ('min_pair_distance', 'collisions', 'components_final', 'qp_fallbacks',
                    'recovery_fraction', 'converged')
#: The headline metrics of a run, by task: what ``wasser run`` prints and ``wasser score``
#: tabulates.  Each task leads with the quantity its success criterion judges.
HEADLINE_KEYS = {
    'rendezvous': ('hcost_initial', 'hcost_final', 'max_distance_to_centroid_final',
                   'packing_radius') + _HEADLINE_COMMON,
    'formation': ('formation_error_final', 'formation_rms_error_final',
                  'formation_error_bound') + _HEADLINE_COMMON,
    'target': ('target_time_s', 'target_radius', 'max_distance_to_centroid_final')
    + _HEADLINE_COMMON,
}


def headline_keys(task: str):
    """The headline score keys of ``task`` (see :data:`HEADLINE_KEYS`; rendezvous's else)."""
    return HEADLINE_KEYS.get(task, HEADLINE_KEYS['rendezvous'])


#: A rendezvous has converged when every robot is within this many hexagonal packing
#: radii of the centroid. The ideal lattice is the tightest the filter allows; the slack
#: leaves a quarter for packing defects and true positions off their beliefs, while a
#: team that never moved (over 2.2 radii even when it fills the arena) or split is far out.
PACKING_SLACK = 1.25
#: Slot tolerance of a formation, as a fraction of the enforced threshold: every robot
#: within an eighth of it of its slot puts no pair distance off by more than a quarter.
FORMATION_TOLERANCE = 0.25


def enforced_threshold(scenario: dict) -> float:
    """Physical threshold the CBF enforces between robots [m]: ``d_th`` of eq. (7) plus the buffer.

    The one place that says how the filter's threshold follows from the scenario:
    the buffer is the scenario's ``safety_buffer`` or, when negative, the one
    derived from the model (docs/safety.md, eq. B1), as the agents resolve it.
    Scenarios recorded before those fields existed get the defaults of then.
    """
    return float(scenario['d_th']) + _buffer(scenario)


def _buffer(s: dict) -> float:
    look = _lookahead(s)
    dt = float(s['dt'])
    return resolve_buffer(float(s.get('safety_buffer', 0.0)), float(s['process_noise']),
                          float(s['cbf_gain']), dt, float(s.get('barrier_sigmas', 3.0)),
                          lookahead_step_error(look, float(s['omega_max']), dt))


def _lookahead(s: dict) -> float:
    """Look-ahead distance of the controlled points [m] (0 for the paper's mapping)."""
    return float(s.get('lookahead', 0.0)) if s.get('unicycle_mapping') == 'lookahead' else 0.0


def _margin(scenario: dict, covs: np.ndarray) -> float:
    """Eq. (8) on the enforced threshold with the largest finite covariance of ``covs``."""
    covs = np.asarray(covs, float)
    finite = covs[np.isfinite(covs).all(axis=(-1, -2))]
    lam = float(lambda_max_2x2(finite).max()) if finite.size else 0.0
    # lambda_max(C_i + C_j) <= lambda_max(C_i) + lambda_max(C_j) <= 2 max lambda_max.
    return enforced_threshold(scenario) + kappa_eps(scenario['eps']) * math.sqrt(
        2.0 * max(lam, 0.0))


def largest_margin(scenario: dict, covs: np.ndarray) -> float:
    """Largest margin the CBF enforced over the run [m]: d_eff (8) plus the safety buffer."""
    return _margin(scenario, covs)


def enforced_spacing(scenario: dict, covs_final: np.ndarray) -> float:
    """Spacing the CBF enforced between the robots at the end of the run [m].

    Eq. (8) on the final step's covariances: ``d_th + buffer + kappa_eps
    sqrt(2 max_i lambda_max(C_i))`` over the robots whose final covariance is finite
    (an upper bound on every pair's ``d_eff``, as ``lambda_max(C_i + C_j) <=
    2 max lambda_max``), plus ``2 l`` when the filter acts on points ``l`` ahead of
    the robots (docs/safety.md). A team packed by consensus under the filter sits
    about this far apart.

    Parameters
    ----------
    scenario : dict
        The run's scenario fields (``d_th``, ``safety_buffer``, ``eps``).
    covs_final : array_like, shape (N, 2, 2)
        Belief covariances of the final step [m^2]; NaN where none was recorded.

    Returns
    -------
    float
        Spacing [m].
    """
    return _margin(scenario, covs_final) + 2.0 * _lookahead(scenario)


def formation_error_bound(scenario: dict, covs_final: np.ndarray) -> float:
    """Largest RMS pair-distance error of a converged formation [m].

    The formation law (20) drives the belief means onto the circle; the true
    positions then miss their slots by the law's residual and by the estimation
    error. The bound allows for each:

    ``FORMATION_TOLERANCE * (d_th + buffer) + kappa_eps sqrt(2 max_i lambda_max(C_i))``

    The first term is the slot tolerance: every robot within an eighth of the
    enforced threshold of its slot changes no pair distance by more than a quarter
    of it, so no pair comes near the threshold and no robot near a neighbour's slot.
    The second is the noise part of eq. (8) on the final covariances
    (:func:`enforced_spacing` minus :func:`enforced_threshold`): the error of a pair
    distance ``n^T (e_i - e_j)`` has a variance of at most ``lambda_max(C_i + C_j)``,
    and stays within ``kappa_eps`` standard deviations with probability ``1 - eps``.

    Parameters
    ----------
    scenario : dict
        The run's scenario fields (``d_th``, ``safety_buffer``, ``eps``).
    covs_final : array_like, shape (N, 2, 2)
        Belief covariances of the final step [m^2]; NaN where none was recorded.

    Returns
    -------
    float
        Bound [m] on :func:`formation_rms_error`.
    """
    threshold = enforced_threshold(scenario)
    return FORMATION_TOLERANCE * threshold + _margin(scenario, covs_final) - threshold


def target_radius(n: int, spacing: float) -> float:
    """How close the team's centroid must come to the target [m].

    The radius of the team's footprint when packed: the hexagonal packing radius of
    ``n`` robots ``spacing`` apart plus the half spacing each robot occupies. The
    centroid of a packed team within it of the target means the target lies under
    the team; a single robot must come within half a spacing.
    """
    return M.hex_packing_radius(n, spacing) + 0.5 * spacing


def formation_rms_error(P: np.ndarray, d_des: np.ndarray) -> float:
    """RMS over all unordered pairs of ``||p_i - p_j|| - d_ij^des`` [m], for one step.

    Unlike V_F (Sec. V-B, :func:`wasser_eval.metrics.formation_error`) it counts every
    pair, so a formation cannot look good by splitting out of sensing range.
    """
    n = P.shape[-2]
    if n < 2:
        return 0.0
    iu, ju = np.triu_indices(n, 1)
    err = M.pairwise_distances(P)[..., iu, ju] - np.asarray(d_des, float)[iu, ju]
    return float(np.sqrt(np.mean(err ** 2)))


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
    t, k = np.nonzero(near)     # only the neighbouring pairs need their Bures term
    dn = d[t, k]
    w = np.sqrt(dn ** 2 + bures_sq(C[t, iu[k]], C[t, ju[k]]))
    return float(np.mean((w - dn) / dn))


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
    spacing = enforced_spacing(s, run.covs[-1])
    packing = M.hex_packing_radius(n, spacing)
    spread = float(np.linalg.norm(P[-1] - P[-1].mean(0), axis=1).max())
    together = bool(comps[-1] == 1 and spread <= PACKING_SLACK * packing)
    formation_rms = formation_bound = None
    if s['task'] == 'formation':
        d_des = circle_distances(n, s['formation_radius'], s.get('formation_slots'))
        error = M.formation_error(P, d_des, R_s)
        formation_final = float(error[-1])
        formation_rms = formation_rms_error(P[-1], d_des)
        formation_bound = formation_error_bound(s, run.covs[-1])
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
    recoveries = M.recovery_steps_per_robot(run.fallback)
    target_time = radius = None
    if s['task'] == 'target':
        target = np.asarray(s.get('target') or (1.2, 0.6), float)
        radius = target_radius(n, spacing)
        centroid_dist = np.linalg.norm(P.mean(axis=1) - target, axis=1)
        reached = np.flatnonzero(centroid_dist <= radius)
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
        'enforced_spacing': spacing,
        'packing_radius': packing,
        'formation_rms_error_final': formation_rms,
        'formation_error_bound': formation_bound,
        'target_radius': radius,
        'chance_violation_rate_enforced': optional_float(
            M.chance_violation_rate(P, R_s, enforced_threshold(s))),
        'recovery_fraction': float(run.fallback.mean()) if run.fallback.size else 0.0,
        'path_length': M.commanded_path_length(run.u, dt),
        'path_length_true': M.path_length(P),
        'recovery_steps_per_robot': float(recoveries.mean()) if recoveries.size else 0.0,
        'recovery_steps_max': int(recoveries.max()) if recoveries.size else 0,
    }
    if s['task'] == 'formation':
        out['converged'] = bool(comps[-1] == 1 and formation_rms <= formation_bound)
    elif s['task'] == 'target':
        at_target = bool(np.linalg.norm(P[-1].mean(0) - target) <= radius)
        # The criterion: the team in one piece with its centroid on the target
        # (a team pressed into a corner by a target near the walls packs out of round).
        out['converged'] = bool(comps[-1] == 1) and at_target
    else:
        out['converged'] = together
    return out


def score_bag(path) -> Dict[str, object]:
    """Score one bag (see :func:`wasser_eval.run_data.from_bag` for partial bags)."""
    out = score_run(from_bag(path))
    out['bag'] = str(path)
    return out


def score_trajectory(traj) -> Dict[str, object]:
    """Score a reference-runner :class:`~wasser_sim.reference.Trajectory`."""
    return score_run(from_trajectory(traj))
