"""Robots detected but never heard from: kept clear of by their range alone."""
import math

import numpy as np
import pytest

from wasser_agent.agent_core import AgentConfig, AgentCore
from wasser_agent.barriers import unseen_speed_cap
from wasser_agent.unicycle import unicycle_step


def test_cap_is_the_range_barrier_bound():
    gain, d_min, v_other = 4.0, 0.15, 0.2
    assert unseen_speed_cap([], d_min, gain, v_other) == math.inf
    ranges = [1.0, 0.3, 0.7]
    # The closest range binds: gain (r - d_min) - v_other, computed by hand.
    assert unseen_speed_cap(ranges, d_min, gain, v_other) == pytest.approx(
        4.0 * (0.3 - 0.15) - 0.2)
    # Within d_min + v_other / gain no motion is safe; nor with an unknown range.
    assert unseen_speed_cap([0.19], d_min, gain, v_other) == 0.0
    assert unseen_speed_cap([0.1], d_min, gain, v_other) == 0.0
    assert unseen_speed_cap([1.0, None], d_min, gain, v_other) == 0.0
    assert unseen_speed_cap([math.nan], d_min, gain, v_other) == 0.0


def _drive_at_a_silent_robot(with_range: bool, steps: int = 300):
    """Robot 0 sent to a target behind robot 1, which never publishes a belief: the
    smallest true centre distance, and the config."""
    config = AgentConfig(task='target', n_robots=2, target=(1.2, 0.0),
                         arena=(-1.6, 1.6, -1.0, 1.0))
    core = AgentCore(0, config)
    pose = np.array([-0.6, 0.0, 0.0])
    other = np.array([0.3, 0.0])        # stands still (the platform stops a silent robot)
    R = 1e-6 * np.eye(2)
    closest = math.inf
    for _ in range(steps):
        core.on_fix(pose[:2].copy(), R, float(pose[2]), 1e-6)
        r = float(np.hypot(*(other - pose[:2])))
        closest = min(closest, r)
        detected = r <= config.sensing_range
        d = core.decide([], [], (r,) if with_range and detected else ())
        pose = unicycle_step(pose, d.v, d.omega, config.dt)
    return closest, config


def test_a_robot_never_heard_from_is_not_run_into():
    closest, config = _drive_at_a_silent_robot(with_range=True)
    # The robot stops where the other could close the rest at v_max (d_th + v_max /
    # gain), not merely short of a collision, and never inside d_th.
    stop = config.d_th + config.v_max / config.cbf_gain
    assert config.d_th < stop - 0.005 <= closest <= stop + 1e-9


def test_without_the_range_the_same_drive_runs_through_it():
    # The test of the test: nothing else in the decision knows robot 1 is there.
    closest, config = _drive_at_a_silent_robot(with_range=False)
    assert closest < 0.05


def test_a_detection_without_a_range_stops_the_robot():
    config = AgentConfig(task='target', n_robots=2, target=(1.2, 0.0))
    core = AgentCore(0, config)
    core.on_fix([0.0, 0.0], 1e-6 * np.eye(2), 0.0, 1e-6)
    free = AgentCore(0, config)
    free.on_fix([0.0, 0.0], 1e-6 * np.eye(2), 0.0, 1e-6)
    assert abs(free.decide([], []).v) > 0.01
    d = core.decide([], [], (None,))
    assert d.v == 0.0 and d.speed_cap == 0.0
