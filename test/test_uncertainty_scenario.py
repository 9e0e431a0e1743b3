"""Uneven localization: the scenario's per-robot noise fields, the simulator's fixes and
the bridge's covariance floor (issue 16, docs/uncertainty_law.md)."""
import math

import numpy as np
import pytest

from wasser_sim.bridge import BridgeConfigError, bridge_config_from_dict, covariance_floor, \
    planar_fix
from wasser_sim.scenario import ScenarioError, initial_separation, load_scenario, \
    scenario_from_dict
from wasser_sim.world import World


def _fix_errors(s, steps=400):
    world = World(s)
    err, covs = [], []
    for _ in range(steps):
        fx = world.fixes()
        err.append(fx.z - world.positions)
        covs.append(fx.R)
    return np.array(err), np.array(covs)


def test_defaults_are_even_and_explicit_ones_draw_the_same_fixes():
    s = load_scenario(None, n_robots=4)
    assert s.noise_scale is None and s.noise_axis_ratio is None and s.noise_orientation is None
    a, ra = _fix_errors(s, 20)
    b, rb = _fix_errors(s.replace(noise_scale=[1.0] * 4), 20)
    assert np.array_equal(a, b) and np.array_equal(ra, rb)


def test_one_robot_at_ten_times_the_noise():
    poses = [[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.8, 0.0]]
    s = load_scenario(None, n_robots=4, noise=0.02, noise_scale=[10, 1, 1, 1],
                      initial_poses=poses)
    err, covs = _fix_errors(s)
    std = err.reshape(-1, 4, 2).std(axis=0).mean(axis=1)
    assert 8.0 < std[0] / std[1:].mean() < 12.0
    # The reported covariance says so too: the largest std is noise * scale.
    top = np.sqrt(np.linalg.eigvalsh(covs[:, 0]).max())
    assert 0.15 < top <= 0.2 + 1e-12
    assert np.sqrt(np.linalg.eigvalsh(covs[:, 1:]).max()) <= 0.02 + 1e-12
    # The noise draws are shared: from the same poses, robots 1-3's errors are the
    # same with and without robot 0's scale.
    even, _ = _fix_errors(s.replace(noise_scale=None))
    assert np.allclose(even[:, 1:], err[:, 1:])


def test_anisotropic_noise_has_its_ratio_and_orientation():
    s = load_scenario(None, n_robots=3, noise=0.05, noise_axis_ratio=[0.2, 1.0, 0.5],
                      noise_orientation=[0.4, 0.0, -1.0])
    err, covs = _fix_errors(s, 3000)
    lam, vec = np.linalg.eigh(np.cov(err[:, 0].T))
    assert math.sqrt(lam[0] / lam[1]) == pytest.approx(0.2, abs=0.03)
    major = math.atan2(vec[1, 1], vec[0, 1]) % math.pi
    assert major == pytest.approx(0.4, abs=0.03)
    lam_r = np.linalg.eigvalsh(covs[:, 0])
    assert np.allclose(np.sqrt(lam_r[:, 0] / lam_r[:, 1]), 0.2)
    lam_r = np.linalg.eigvalsh(covs[:, 1])
    assert np.allclose(lam_r[:, 0], lam_r[:, 1])   # ratio 1: round


@pytest.mark.parametrize('changes, field', [
    (dict(noise_scale=[1.0, 2.0]), 'noise_scale'),                 # wrong length
    (dict(noise_scale=[1.0, 0.0, 1.0]), 'noise_scale'),            # not > 0
    (dict(noise_scale=[1.0, float('nan'), 1.0]), 'noise_scale'),
    (dict(noise_scale='ten'), 'noise_scale'),
    (dict(noise_scale=[1.0, True, 1.0]), 'noise_scale'),
    (dict(noise_axis_ratio=[1.0, 1.5, 1.0]), 'noise_axis_ratio'),  # above 1
    (dict(noise_axis_ratio=[1.0, 0.0, 1.0]), 'noise_axis_ratio'),
    (dict(noise_orientation=[0.0, 0.0, 0.0]), 'noise_orientation'),   # without a ratio
    (dict(noise_axis_ratio=[1.0] * 3, noise_orientation=[0.0, math.inf, 0.0]),
     'noise_orientation'),
    # The gates follow the noisiest robot: its honest fixes must pass them.
    (dict(noise=0.05, noise_scale=[10.0, 1.0, 1.0]), 'arena_gate_margin'),
    (dict(noise=0.05, noise_scale=[10.0, 1.0, 1.0], arena_gate_margin=3.0,
          covariance_gate_factor=20.0), 'covariance_gate_factor'),
])
def test_bad_uneven_noise_is_refused_naming_the_field(changes, field):
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict({'n_robots': 3, **changes})
    assert info.value.field == field


def test_assumption_2_spacing_follows_the_noisiest_robot():
    even = load_scenario(None, noise=0.02)
    uneven = even.replace(noise_scale=[10.0] + [1.0] * 9)
    assert initial_separation(uneven) - initial_separation(even) == pytest.approx(
        1.6448536 * math.sqrt(2.0) * 0.18, rel=1e-6)
    world = World(uneven)
    p = world.positions
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(10) * 9
    assert d.min() >= initial_separation(uneven)


def _loewner_ge(a, b):
    return np.linalg.eigvalsh(a - b).min() >= -1e-15


def test_covariance_floor_is_above_both_and_exact_where_it_does_not_bind():
    rng = np.random.default_rng(3)
    for _ in range(200):
        A = rng.normal(size=(2, 2)) * 0.05
        C = A @ A.T
        std, ratio, angle = rng.uniform(0.005, 0.05), rng.uniform(0.1, 1.0), rng.uniform(-3, 3)
        c, s = math.cos(angle), math.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        F = rot @ np.diag([std ** 2, (ratio * std) ** 2]) @ rot.T
        out = covariance_floor(C, std, ratio, angle)
        assert _loewner_ge(out, C) and _loewner_ge(out, F)
        assert np.allclose(covariance_floor(F + C, std, ratio, angle), F + C)
    # Ratio 1 is the eigenvalue floor of before.
    C = np.diag([1e-6, 4e-4])
    assert np.allclose(covariance_floor(C, 0.005), np.diag([0.005 ** 2, 4e-4]))


def test_planar_fix_floor_is_anisotropic_when_asked():
    f = planar_fix((0, 0), (0, 0, 0, 1), [0.0] * 36, 0.1, 0.01, 0.2, math.pi / 2)
    assert np.allclose(f.cov, np.diag([0.02 ** 2, 0.1 ** 2]))


def _robots_file(**robot0):
    data = {'sensing_range': 1.2, 'v_max': 0.22, 'omega_max': 2.84, 'watchdog_timeout': 0.5,
            'rate': 30.0, 'frame': 'map',
            'robots': {i: {'localization_topic': f'/tb3_{i}/odom',
                           'localization_type': 'odometry',
                           'command_topic': f'/tb3_{i}/cmd_vel', 'command_type': 'twist'}
                       for i in range(2)}}
    data['robots'][0].update(robot0)
    return data


def test_robots_file_takes_the_floor_of_each_robot():
    c = bridge_config_from_dict(_robots_file(noise_scale=10, noise_axis_ratio=0.5,
                                             noise_orientation=0.3))
    assert (c.robots[0].noise_scale, c.robots[0].noise_axis_ratio,
            c.robots[0].noise_orientation) == (10.0, 0.5, 0.3)
    assert (c.robots[1].noise_scale, c.robots[1].noise_axis_ratio) == (1.0, 1.0)


@pytest.mark.parametrize('robot0, field', [
    (dict(noise_scale=0), 'robots.0.noise_scale'),
    (dict(noise_scale='x'), 'robots.0.noise_scale'),
    (dict(noise_axis_ratio=1.5), 'robots.0.noise_axis_ratio'),
    (dict(noise_orientation=float('nan')), 'robots.0.noise_orientation'),
])
def test_bad_robot_floor_is_refused_naming_the_field(robot0, field):
    with pytest.raises(BridgeConfigError) as info:
        bridge_config_from_dict(_robots_file(**robot0))
    assert info.value.field == field
