"""One run's recorded arrays, whether it came from a bag or from the reference runner.

Scoring, plots and sweeps take a :class:`RunData`, so a bag recorded by the ROS
system and a reference trajectory of the same scenario and seed are handled by
exactly the same code.
"""
from dataclasses import dataclass
from typing import Optional

import numpy as np

from wasser_eval.bag import BagError, read_bag

#: Topics a Wasser bag must hold for :func:`from_bag`.
RUN_TOPICS = r'/robot_\d+/(ground_truth|belief|safety_status)|/wasser/scenario'


@dataclass
class RunData:
    """Per-step arrays of a run of T steps and N robots (NaN where nothing was recorded).

    ``poses`` has T + 1 entries (initial pose, then after each step); the others T,
    indexed by the step whose fix they used.
    """

    scenario: dict            # the run's Scenario fields
    poses: np.ndarray         # (T+1, N, 3) true x [m], y [m], theta [rad]
    means: np.ndarray         # (T, N, 2) belief means [m]
    covs: np.ndarray          # (T, N, 2, 2) belief covariances [m^2]
    fixes: np.ndarray         # (T, N, 2) position fixes [m]
    fix_covs: np.ndarray      # (T, N, 2, 2) fix covariances [m^2]
    u_nom: np.ndarray         # (T, N, 2) nominal inputs [m/s]
    u: np.ndarray             # (T, N, 2) filtered inputs [m/s]
    fallback: np.ndarray      # (T, N) bool: the safety filter fell back
    min_barrier: np.ndarray   # (T, N) smallest barrier value [m]
    partial: bool = False     # the run stopped before its last step
    source: str = ''          # bag path, or 'reference'

    @property
    def positions(self) -> np.ndarray:
        """True positions (T+1, N, 2) [m]."""
        return self.poses[:, :, :2]

    @property
    def steps(self) -> int:
        return self.poses.shape[0] - 1

    @property
    def dt(self) -> float:
        return float(self.scenario['dt'])


def from_trajectory(traj) -> RunData:
    """Wrap a :class:`wasser_sim.reference.Trajectory`."""
    return RunData(traj.scenario.to_dict(), traj.poses, traj.means, traj.covs, traj.fixes,
                   traj.fix_covs, traj.u_nom, traj.u, traj.fallback, traj.min_barrier,
                   False, 'reference')


def _stamp_step(stamp, dt_ns: int) -> int:
    return int(round((int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)) / dt_ns))


def from_bag(path, bag=None) -> RunData:
    """Read a bag recorded by ``wasser run``.

    A bag that ends early (a stopped run, a recovered recorder) is cut at its last
    step with every robot's ground truth and marked ``partial``.

    Raises
    ------
    BagError
        When the bag cannot be read, holds no scenario, or not even two complete steps.
    """
    bag = bag if bag is not None else read_bag(path, RUN_TOPICS)
    scenario = bag.scenario
    if scenario is None:
        raise BagError(f'{path}: no scenario stored; not a bag recorded by wasser run')
    try:
        n, steps = int(scenario['n_robots']), int(scenario['steps'])
        dt_ns = int(round(float(scenario['dt']) * 1e9))
    except (KeyError, TypeError, ValueError) as exc:
        raise BagError(f'{path}: the stored scenario lacks a valid field: {exc}') from None

    def nan(*shape):
        return np.full(shape, np.nan)

    poses = nan(steps + 1, n, 3)
    means, fixes, u_nom, u = nan(steps, n, 2), nan(steps, n, 2), nan(steps, n, 2), \
        nan(steps, n, 2)
    covs, fix_covs = nan(steps, n, 2, 2), nan(steps, n, 2, 2)
    fallback = np.zeros((steps, n), bool)
    min_barrier = nan(steps, n)
    for i in range(n):
        for m in bag.topic_messages(f'/robot_{i}/ground_truth'):
            k = _stamp_step(m.msg.header.stamp, dt_ns)
            if 0 <= k <= steps:
                p, q = m.msg.pose.pose.position, m.msg.pose.pose.orientation
                poses[k, i] = p.x, p.y, 2.0 * np.arctan2(q.z, q.w)
        for m in bag.topic_messages(f'/robot_{i}/belief'):
            k = int(m.msg.step)
            if 0 <= k < steps:
                b = m.msg
                means[k, i] = b.x, b.y
                covs[k, i] = np.asarray(b.covariance, float).reshape(2, 2)
                fixes[k, i] = b.fix_x, b.fix_y
                fix_covs[k, i] = np.asarray(b.fix_covariance, float).reshape(2, 2)
        for m in bag.topic_messages(f'/robot_{i}/safety_status'):
            k = int(m.msg.step)
            if 0 <= k < steps:
                st = m.msg
                u_nom[k, i] = st.u_nominal
                u[k, i] = st.u_applied
                fallback[k, i] = bool(st.fallback)
                min_barrier[k, i] = st.min_barrier
    complete = np.isfinite(poses).all(axis=(1, 2))
    last = int(np.argmin(complete)) - 1 if not complete.all() else steps
    if last < 1:
        raise BagError(f'{path}: fewer than two steps with every robot\'s ground truth')
    partial = last < steps
    cut = slice(0, last)
    return RunData(scenario, poses[:last + 1], means[cut], covs[cut], fixes[cut],
                   fix_covs[cut], u_nom[cut], u[cut], fallback[cut], min_barrier[cut],
                   partial, str(path))


def optional_float(value) -> Optional[float]:
    """``None`` for NaN (JSON has no NaN), else a float."""
    value = float(value)
    return None if np.isnan(value) else value
