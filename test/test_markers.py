"""The markers of a step: ellipses against an eigendecomposition, links against detections,
safety discs against eq. (8), and the namespaces a viewer gets."""
import math

import numpy as np
import pytest
from wasser_agent.safety import d_eff, kappa_eps
from wasser_eval import markers as M


def random_spd(rng, scale=0.01):
    A = rng.normal(size=(2, 2)) * math.sqrt(scale)
    return A @ A.T + 1e-6 * np.eye(2)


def quaternion_yaw(q):
    x, y, z, w = q
    assert abs(x) < 1e-15 and abs(y) < 1e-15 and abs(math.hypot(z, w) - 1.0) < 1e-12
    return 2.0 * math.atan2(z, w)


def test_marker_constants_are_visualization_msgs():
    from visualization_msgs.msg import Marker
    assert (M.ARROW, M.CUBE, M.SPHERE, M.CYLINDER, M.LINE_STRIP, M.LINE_LIST) == (
        Marker.ARROW, Marker.CUBE, Marker.SPHERE, Marker.CYLINDER, Marker.LINE_STRIP,
        Marker.LINE_LIST)
    assert (M.ADD, M.DELETE) == (Marker.ADD, Marker.DELETE)


def test_chi2_quantile_is_95_percent():
    # chi2(2) cdf is 1 - exp(-x / 2).
    assert 1.0 - math.exp(-M.CHI2_2DOF_95 / 2.0) == pytest.approx(0.95, abs=1e-15)
    assert M.CHI2_2DOF_95 == pytest.approx(5.991, abs=5e-4)


def test_ellipse_axes_and_orientation_match_the_eigendecomposition():
    rng = np.random.default_rng(4)
    for _ in range(200):
        C = random_spd(rng)
        major, minor, yaw = M.covariance_ellipse(C)
        lam, vec = np.linalg.eigh(C)  # ascending
        assert major == pytest.approx(math.sqrt(M.CHI2_2DOF_95 * lam[1]), rel=1e-9)
        assert minor == pytest.approx(math.sqrt(M.CHI2_2DOF_95 * lam[0]), rel=1e-6, abs=1e-9)
        axis = np.array([math.cos(yaw), math.sin(yaw)])
        assert abs(axis @ vec[:, 1]) == pytest.approx(1.0, abs=1e-9)  # same line
        # The ellipse's boundary points are at Mahalanobis radius^2 = chi2.
        for t in np.linspace(0.0, 2 * math.pi, 7):
            R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
            p = R @ np.array([major * math.cos(t), minor * math.sin(t)])
            assert p @ np.linalg.solve(C, p) == pytest.approx(M.CHI2_2DOF_95, rel=1e-6)


def test_ellipse_of_axis_aligned_and_isotropic_covariances():
    major, minor, yaw = M.covariance_ellipse(np.diag([0.04, 0.01]))
    assert (major, minor, yaw) == pytest.approx((0.2 * math.sqrt(M.CHI2_2DOF_95),
                                                 0.1 * math.sqrt(M.CHI2_2DOF_95), 0.0))
    major, minor, yaw = M.covariance_ellipse(np.diag([0.01, 0.04]))
    assert abs(yaw) == pytest.approx(math.pi / 2)
    major, minor, _ = M.covariance_ellipse(np.eye(2) * 0.01)
    assert major == pytest.approx(minor)


def test_ellipse_marker_is_a_flattened_cylinder_oriented_by_the_major_axis():
    rng = np.random.default_rng(5)
    covs = {i: random_spd(rng) for i in range(4)}
    means = {i: (0.5 * i, -0.2 * i) for i in range(4)}
    markers = [m for m in M.step_markers(M.MarkerSettings(), means=means, covs=covs)
               if m.ns == M.NS_ELLIPSES]
    assert [m.id for m in markers] == [0, 1, 2, 3]
    for m in markers:
        C = covs[m.id]
        lam, vec = np.linalg.eigh(C)
        assert m.type == M.CYLINDER
        assert m.position[:2] == pytest.approx(means[m.id])
        assert m.scale[0] == pytest.approx(2 * math.sqrt(M.CHI2_2DOF_95 * lam[1]))
        assert m.scale[1] == pytest.approx(2 * math.sqrt(M.CHI2_2DOF_95 * lam[0]))
        assert m.scale[2] < 0.01
        # The quaternion turns the cylinder's x axis onto the major eigenvector.
        yaw = quaternion_yaw(m.orientation)
        assert abs(np.array([math.cos(yaw), math.sin(yaw)]) @ vec[:, 1]) == \
            pytest.approx(1.0, abs=1e-9)


def test_link_list_pairs_match_the_detections():
    detections = {0: [1, 3], 1: [0], 2: [], 3: [0, 4], 4: [3]}
    assert M.sensing_pairs(detections) == [(0, 1), (0, 3), (3, 4)]
    assert M.sensing_pairs({0: [2], 2: []}) == [(0, 2)]  # one-sided detection counts
    poses = {i: (float(i), 10.0 * i, 0.0) for i in range(5)}
    markers = M.step_markers(M.MarkerSettings(), poses=poses, detections=detections)
    links = [m for m in markers if m.ns == M.NS_LINKS]
    assert len(links) == 1 and links[0].type == M.LINE_LIST and links[0].action == M.ADD
    points = links[0].points
    segments = [(points[k], points[k + 1]) for k in range(0, len(points), 2)]
    assert [(int(a[0]), int(b[0])) for a, b in segments] == [(0, 1), (0, 3), (3, 4)]
    assert all(a[1] == 10.0 * a[0] and b[1] == 10.0 * b[0] for a, b in segments)
    # Without truth the links join belief means; without detections the marker is deleted.
    means = {0: (1.0, 2.0), 1: (3.0, 4.0)}
    link = M.links_marker([(0, 1)], {}, means)
    assert link.points == ((1.0, 2.0, 0.01), (3.0, 4.0, 0.01))
    assert M.links_marker([], poses, means).action == M.DELETE


def test_disjoint_safety_discs_imply_eq_8():
    rng = np.random.default_rng(6)
    d_th, eps = 0.15, 0.05
    kappa = kappa_eps(eps)
    checked = 0
    for _ in range(2000):
        Ci, Cj = random_spd(rng), random_spd(rng)
        ri, rj = M.margin_radius(Ci, d_th, kappa), M.margin_radius(Cj, d_th, kappa)
        dist = (ri + rj) * (1.0 + 1e-12)   # the discs just touch
        assert dist >= float(d_eff(d_th, Ci, Cj, eps))
        checked += 1
    assert checked == 2000
    C = np.diag([0.0025, 0.0001])
    assert M.margin_radius(C, d_th, kappa) == pytest.approx(0.075 + kappa * 0.05)


def test_unsafe_robots_are_those_closer_than_d_eff():
    settings = M.MarkerSettings(d_th=0.15, eps=0.05)
    C = np.eye(2) * 1e-4
    limit = float(d_eff(0.15, C, C, 0.05))
    means = {0: (0.0, 0.0), 1: (limit - 1e-3, 0.0), 2: (5.0, 0.0)}
    covs = {i: C for i in means}
    assert M.unsafe_robots(means, covs, settings.d_th, settings.kappa) == [0, 1]
    means[1] = (limit + 1e-3, 0.0)
    assert M.unsafe_robots(means, covs, settings.d_th, settings.kappa) == []
    means[1] = (limit - 1e-3, 0.0)
    margins = {m.id: m for m in M.step_markers(settings, means=means, covs=covs)
               if m.ns == M.NS_MARGINS}
    assert margins[0].color == margins[1].color != margins[2].color
    assert margins[2].scale[0] == pytest.approx(2 * M.margin_radius(C, 0.15, settings.kappa))


def test_a_full_step_has_every_namespace_once_per_robot():
    scenario = {'n_robots': 3, 'task': 'target', 'target': [1.0, 0.5], 'd_th': 0.2,
                'eps': 0.1, 'obstacles': [[0.0, 0.0, 0.1], [0.5, 0.5, 0.2]],
                'arena': [-2, 2, -1, 1], 'collision_distance': 0.12}
    settings = M.MarkerSettings.from_scenario(scenario)
    assert settings.target == (1.0, 0.5) and settings.d_th == 0.2
    assert settings.kappa == pytest.approx(kappa_eps(0.1))
    poses = {i: (0.3 * i, 0.0, 0.5 * i) for i in range(3)}
    means = {i: (0.3 * i + 0.01, 0.0) for i in range(3)}
    covs = {i: np.eye(2) * 1e-3 for i in range(3)}
    markers = M.step_markers(settings, poses, means, covs, {0: [1], 1: [0, 2], 2: [1]})
    assert M.namespace_counts(markers) == {
        'robots': 3, 'headings': 3, 'beliefs': 3, 'ellipses': 3, 'margins': 3, 'links': 1,
        'obstacles': 2, 'target': 1, 'arena': 1}
    heading = next(m for m in markers if m.ns == M.NS_HEADINGS and m.id == 2)
    assert quaternion_yaw(heading.orientation) == pytest.approx(1.0)
    robot = next(m for m in markers if m.ns == M.NS_ROBOTS and m.id == 1)
    assert robot.scale[:2] == (0.12, 0.12) and robot.position[:2] == (0.3, 0.0)
    obstacle = next(m for m in markers if m.ns == M.NS_OBSTACLES and m.id == 1)
    assert obstacle.position[:2] == (0.5, 0.5) and obstacle.scale[:2] == (0.4, 0.4)
    arena = next(m for m in markers if m.ns == M.NS_ARENA)
    assert arena.points[0] == arena.points[-1] == (-2.0, -1.0, 0.0)
    # No target marker outside the target task; missing layers are simply absent.
    settings = M.MarkerSettings.from_scenario({'task': 'rendezvous'})
    counts = M.namespace_counts(M.step_markers(settings, poses=poses))
    assert counts == {'robots': 3, 'headings': 3, 'arena': 1}
