"""Remark 2 mapping and the discrete unicycle model, eq. (1)."""
import numpy as np
import pytest

from wasser_agent.unicycle import (GRITSBOT_OMEGA_MAX, GRITSBOT_V_MAX, to_unicycle,
                                   unicycle_step, wrap_angle)


def test_aligned_heading():
    rng = np.random.default_rng(0)
    theta = rng.uniform(-np.pi, np.pi, 100)
    speed = rng.uniform(0.0, 0.19, 100)
    u = speed[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)
    v, omega = to_unicycle(u, theta, k_omega=4.0)
    np.testing.assert_allclose(v, speed, atol=1e-15)
    np.testing.assert_allclose(omega, 0.0, atol=1e-15)


def test_perpendicular_heading():
    # Heading +x; desired velocity +y (to the left) turns counter-clockwise.
    v, omega = to_unicycle(np.array([0.0, 0.1]), 0.0, k_omega=2.0)
    assert isinstance(v, float) and isinstance(omega, float)
    assert v == pytest.approx(0.0, abs=1e-15) and omega == pytest.approx(0.2)
    v, omega = to_unicycle(np.array([0.0, -0.1]), 0.0, k_omega=2.0)
    assert v == pytest.approx(0.0, abs=1e-15) and omega == pytest.approx(-0.2)
    # Heading +y; desired +x is to the right: clockwise.
    v, omega = to_unicycle(np.array([0.1, 0.0]), np.pi / 2, k_omega=2.0)
    assert v == pytest.approx(0.0, abs=1e-15) and omega < 0.0


def test_backwards_and_saturation():
    v, omega = to_unicycle(np.array([-1.0, 0.0]), 0.0, k_omega=1.0)
    assert v == -GRITSBOT_V_MAX and omega == 0.0
    v, omega = to_unicycle(np.array([5.0, 0.0]), 0.0, k_omega=1.0)
    assert v == GRITSBOT_V_MAX
    v, omega = to_unicycle(np.array([0.0, 5.0]), 0.0, k_omega=1.0)
    assert omega == GRITSBOT_OMEGA_MAX
    v, omega = to_unicycle(np.array([0.0, 5.0]), 0.0, k_omega=1.0, v_max=0.1, omega_max=1.0)
    assert omega == 1.0


def test_limits_never_exceeded():
    rng = np.random.default_rng(1)
    u = rng.normal(scale=3.0, size=(10000, 2))
    theta = rng.uniform(-10, 10, 10000)
    v, omega = to_unicycle(u, theta, k_omega=20.0)
    assert v.shape == omega.shape == (10000,)
    assert np.all(np.abs(v) <= GRITSBOT_V_MAX) and np.all(np.abs(omega) <= GRITSBOT_OMEGA_MAX)
    # Unsaturated values are the exact projections of Remark 2.
    v, omega = to_unicycle(u * 1e-3, theta, k_omega=1.0)
    np.testing.assert_allclose(v, 1e-3 * (u[:, 0] * np.cos(theta) + u[:, 1] * np.sin(theta)))
    np.testing.assert_allclose(omega,
                               1e-3 * (-u[:, 0] * np.sin(theta) + u[:, 1] * np.cos(theta)))


def test_wrap_angle():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 7.0, -7.0,
                  np.nextafter(-np.pi, 0.0), np.pi + 1e-16])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert wrap_angle(-np.pi) == np.pi


def test_step_matches_discrete_closed_form():
    x0, y0, th0 = 0.3, -0.4, 2.9
    v, omega, dt, k = 0.15, 0.7, 0.033, 400
    pose = np.array([x0, y0, th0])
    for _ in range(k):
        pose = unicycle_step(pose, v, omega, dt)
    a = omega * dt
    # Forward Euler sum: sum_{n<k} cos(th0 + n a) = sin(k a/2)/sin(a/2) cos(th0 + (k-1) a/2).
    g = np.sin(k * a / 2) / np.sin(a / 2)
    mid = th0 + (k - 1) * a / 2
    np.testing.assert_allclose(pose[0], x0 + v * dt * g * np.cos(mid), atol=1e-12)
    np.testing.assert_allclose(pose[1], y0 + v * dt * g * np.sin(mid), atol=1e-12)
    np.testing.assert_allclose(pose[2], wrap_angle(th0 + k * a), atol=1e-12)
    assert -np.pi < pose[2] <= np.pi


def test_step_batched():
    rng = np.random.default_rng(2)
    pose = rng.uniform(-1, 1, (6, 3))
    v, omega = rng.uniform(-0.2, 0.2, 6), rng.uniform(-3, 3, 6)
    out = unicycle_step(pose, v, omega, 0.05)
    assert out.shape == (6, 3)
    for i in range(6):
        np.testing.assert_allclose(out[i], unicycle_step(pose[i], v[i], omega[i], 0.05))
    np.testing.assert_allclose(out[:, 0], pose[:, 0] + v * np.cos(pose[:, 2]) * 0.05)
    # Straight line for omega = 0.
    out = unicycle_step(np.array([0.0, 0.0, 0.0]), 0.2, 0.0, 0.5)
    np.testing.assert_allclose(out, [0.1, 0.0, 0.0])


def test_the_one_robot_lookahead_mapping_is_the_arrays_bit_for_bit():
    """lookahead_to_unicycle (Python floats, an agent's step) against the array form the
    team kernel steps, on clipped and unclipped commands, ties at the limits included."""
    from wasser_agent.unicycle import lookahead_to_unicycle, lookahead_to_unicycle_array
    rng = np.random.default_rng(8)
    v_max, w_max = 0.2, 3.6
    u = rng.normal(size=(3000, 2)) * rng.choice([0.01, 0.2, 5.0], (3000, 1))
    u[:50] = (v_max, 0.0)                          # exactly at the speed limit
    theta = rng.uniform(-4.0, 4.0, 3000)
    for la in (0.01, v_max / w_max):
        v, w, realized = lookahead_to_unicycle_array(u, theta, la, v_max, w_max)
        for k in range(len(u)):
            got = lookahead_to_unicycle(u[k], theta[k], la, v_max, w_max)
            bits = np.array((got[0], got[1], *got[2])).view(np.int64)
            want = np.array((v[k], w[k], *realized[k])).view(np.int64)
            assert np.array_equal(bits, want), k


def test_lookahead_point_moves_at_u_exactly():
    """With l >= v_max / omega_max every |u| <= v_max is realized exactly by the point, and
    one Euler step of eq. (1) moves it by dt u up to lookahead_step_error."""
    from wasser_agent.barriers import lookahead_step_error
    from wasser_agent.unicycle import lookahead_to_unicycle
    rng = np.random.default_rng(3)
    v_max, w_max, dt = 0.2, 3.6, 0.033
    la = v_max / w_max
    bound = lookahead_step_error(la, w_max, dt)
    worst = 0.0
    for _ in range(2000):
        u = rng.normal(size=2)
        u *= rng.uniform(0, v_max) / np.linalg.norm(u)
        theta = rng.uniform(-np.pi, np.pi)
        v, w, realized = lookahead_to_unicycle(u, theta, la, v_max, w_max)
        np.testing.assert_allclose(realized, u, atol=1e-15)
        assert abs(v) <= v_max and abs(w) <= w_max + 1e-12
        pose = np.array([0.3, -0.2, theta])
        nxt = unicycle_step(pose, v, w, dt)
        point = lambda q: q[:2] + la * np.array([np.cos(q[2]), np.sin(q[2])])  # noqa: E731
        err = np.linalg.norm(point(nxt) - point(pose) - dt * u)
        assert err <= bound + 1e-15
        worst = max(worst, err)
    assert worst > 0.5 * bound   # the bound is tight, not vacuous
    # A turn faster than omega_max is clipped: the realized velocity says so.
    v, w, realized = lookahead_to_unicycle(np.array([0.0, 0.2]), 0.0, 0.02, v_max, w_max)
    assert w == w_max and realized[1] == pytest.approx(0.02 * w_max)
