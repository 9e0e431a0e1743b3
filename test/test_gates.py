"""Input plausibility gates: each against an independent computation, a kidnapped robot,
the default runs that must never trip them, and one live team under injected inputs.

Run as ``python test_gates.py N_ROBOTS FRAME`` this file is also the live test's
injector: a node that publishes one implausible input of each kind in turn at a
running team, until it is stopped.
"""
import json
import math
import sys
import time
import warnings

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.distance import mahalanobis

from wasser_agent.agent_core import AgentConfig, AgentCore, FixRejected, NeighborBelief
from wasser_agent.belief import BeliefEstimator
from wasser_agent.inputs import (BELIEF_COVARIANCE, FIX_COVARIANCE, INNOVATION, OUTSIDE_ARENA,
                                 QUATERNION, QUATERNION_TOLERANCE, RANGE_MISMATCH,
                                 check_belief, check_covariance, check_fix, check_quaternion,
                                 check_range, chi2_quantile, chi2_survival, covariance_in_gate,
                                 detection_ranges, eigenvalues_2x2, outside_arena, range_bound)
from wasser_agent.unicycle import unicycle_step
from wasser_sim.scenario import ScenarioError, load_scenario

ALPHA = AgentConfig().gate_false_alarm
R_FIX = 4e-4 * np.eye(2)          # a 2 cm fix
HEADING_VAR = 4e-4


def _core(**changes):
    return AgentCore(0, AgentConfig(**changes))


# -- the chi-square quantiles -----------------------------------------------------------

@pytest.mark.parametrize('dof', [1, 2, 3, 4, 5])
def test_chi2_quantile_and_survival_match_scipy(dof):
    for alpha in (0.5, 1e-2, 1e-6, 1e-9, 1e-12):
        assert chi2_quantile(alpha, dof) == pytest.approx(stats.chi2.isf(alpha, dof), rel=1e-9)
    for x in (0.1, 1.0, 9.2, 27.6, 60.0):
        assert chi2_survival(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-9)
    assert chi2_quantile(0.0, dof) == math.inf      # alpha = 0: the gate is off
    with pytest.raises(ValueError):
        chi2_quantile(1.0, dof)


def test_the_default_gate_is_the_stated_quantile():
    core = _core()
    assert core.nis_gate == pytest.approx(-2.0 * math.log(1e-6), rel=1e-9)   # 27.63
    assert core.range_gate_q3 == pytest.approx(stats.chi2.isf(1e-6, 3), rel=1e-9)   # 30.66


# -- the innovation gate and the kidnapped robot -------------------------------------

def test_nis_is_the_mahalanobis_distance_of_the_innovation():
    rng = np.random.default_rng(3)
    for _ in range(50):
        A = rng.normal(size=(3, 3))
        P0 = A @ A.T + 0.1 * np.eye(3)
        B = rng.normal(size=(2, 2))
        R = B @ B.T + 0.05 * np.eye(2)
        est = BeliefEstimator(rng.normal(size=3), P0, pos_noise_std=0.01,
                              heading_noise_std=0.01, c_min=1e-6, c_max=1.0)
        est.predict(0.2, 0.5, 0.033)
        z = rng.normal(size=2)
        S = est.state_cov[:2, :2] + R
        expected = mahalanobis(z, est.mean, np.linalg.inv(S)) ** 2
        assert est.nis(z, R) == pytest.approx(expected, rel=1e-9)


def _stepped_core(n_fixes=20, **changes):
    """A core that fused ``n_fixes`` fixes at (-0.8, 0) and predicted after each."""
    core = _core(**changes)
    for _ in range(n_fixes):
        core.on_fix((-0.8, 0.0), R_FIX, 0.0, HEADING_VAR)
        core.decide([])
    return core


def test_the_innovation_gate_fires_exactly_at_the_chi_square_quantile():
    threshold = stats.chi2.isf(ALPHA, 2)
    for t, refused in ((0.999 * threshold, False), (1.001 * threshold, True)):
        core = _stepped_core()
        m = core.estimator.mean
        L = np.linalg.cholesky(core.estimator.state_cov[:2, :2] + R_FIX)
        z = m + L @ (math.sqrt(t) * np.array([0.6, 0.8]))      # NIS = t exactly
        before = core.belief().mean
        after = core.on_fix(z, R_FIX, 0.0, HEADING_VAR).mean
        assert (core.fix_rejection == INNOVATION) is refused
        assert np.array_equal(after, before) is refused        # refused: the prediction stays


def test_a_kidnapped_robot_is_refused_k_times_then_reinitialised_and_tracks():
    k = AgentConfig().gate_reset_after
    core = _core()
    rng = np.random.default_rng(0)
    L = np.linalg.cholesky(R_FIX)
    truth = np.array([-0.8, 0.0, 0.3])
    causes = []
    for step in range(200):
        if step == 60:
            truth[0] += 2.0                                    # kidnapped: 2 m along x
        z = truth[:2] + L @ rng.standard_normal(2)
        own = core.on_fix(z, R_FIX, truth[2], HEADING_VAR)
        causes.append(core.fix_rejection)
        if step in range(60, 60 + k - 1):
            # Coasting on the prediction, still where the robot was.
            assert np.linalg.norm(own.mean - (truth[:2] - (2.0, 0.0))) < 0.05
            assert core.estimator_resets == 0
        if step == 60 + k - 1:
            assert core.estimator_resets == 1
            assert np.allclose(own.mean, z, atol=1e-12)      # re-initialised from the fix
        if step >= 60 + k:
            assert np.linalg.norm(own.mean - truth[:2]) < 0.05   # tracking again
        d = core.decide([])
        truth = unicycle_step(truth, d.v, d.omega, core.config.dt)
    assert causes[:60] == [None] * 60
    assert causes[60:60 + k] == [INNOVATION] * k
    assert causes[60 + k:] == [None] * (200 - 60 - k)
    assert core.estimator_resets == 1


def test_isolated_outliers_are_refused_but_never_reset_the_estimator():
    core = _stepped_core()
    for _ in range(3 * core.config.gate_reset_after):
        core.on_fix((0.8, 0.5), R_FIX, 0.0, HEADING_VAR)       # 1.7 m off
        assert core.fix_rejection == INNOVATION
        core.decide([])
        core.on_fix((-0.8, 0.0), R_FIX, 0.0, HEADING_VAR)
        assert core.fix_rejection is None
        core.decide([])
    assert core.estimator_resets == 0


# -- the arena gate --------------------------------------------------------------------

def test_fixes_outside_the_arena_by_the_margin_are_refused():
    arena, margin = (-1.6, 1.6, -1.0, 1.0), 1.0
    assert not outside_arena(2.59, 0.0, arena, margin)
    assert outside_arena(2.61, 0.0, arena, margin)
    assert outside_arena(0.0, -2.01, arena, margin)
    assert not outside_arena(-2.59, 1.99, arena, margin)    # just inside the widened edge
    core = _stepped_core()
    before = core.belief().mean
    assert np.array_equal(core.on_fix((0.0, 2.1), R_FIX, 0.0, HEADING_VAR).mean, before)
    assert core.fix_rejection == OUTSIDE_ARENA
    with pytest.raises(FixRejected) as err:                  # nothing to coast on yet
        _core().on_fix((5.0, 0.0), R_FIX, 0.0, HEADING_VAR)
    assert err.value.reason == OUTSIDE_ARENA


# -- the quaternion gate -----------------------------------------------------------------

def test_quaternions_off_unit_norm_by_the_tolerance_are_refused():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        q = rng.normal(size=4)
        q *= rng.uniform(0.9, 1.1) / np.linalg.norm(q)
        off = bool(abs(np.linalg.norm(q) ** 2 - 1.0) > QUATERNION_TOLERANCE)
        assert (check_quaternion(*q) == QUATERNION) is off
    assert check_quaternion(0.0, 0.0, 0.0, 0.0) == QUATERNION       # zero: always refused
    assert check_quaternion(0.0, 0.0, math.nan, 1.0) == QUATERNION
    assert check_quaternion(0.0, 0.0, math.sin(0.4), math.cos(0.4)) is None
    with pytest.raises(FixRejected):
        _core().refuse_fix(QUATERNION)


# -- the covariance gate -------------------------------------------------------------------

def test_covariance_eigenvalues_and_gate_against_numpy():
    rng = np.random.default_rng(2)
    c_min, c_max, factor = 1e-6, 0.01, 1e3
    for _ in range(500):
        A = rng.normal(size=(2, 2)) * 10.0 ** rng.uniform(-6, 1)
        C = A @ A.T
        lam = np.linalg.eigvalsh(C)
        assert np.allclose(eigenvalues_2x2(C), lam, rtol=1e-9, atol=1e-15 * lam[-1])
        inside = lam[0] >= c_min / factor and lam[-1] <= factor * c_max
        if min(abs(lam[0] - c_min / factor), abs(lam[-1] - factor * c_max)) > 1e-6 * lam[-1]:
            assert covariance_in_gate(C, c_min, c_max, factor) is bool(inside)
    assert covariance_in_gate(np.diag([1.01e-9, 9.99]), c_min, c_max, factor)
    assert not covariance_in_gate(np.diag([1.01e-9, 10.01]), c_min, c_max, factor)
    assert not covariance_in_gate(np.diag([0.99e-9, 1.0]), c_min, c_max, factor)


def _belief_msg(cov):
    from wasser_msgs.msg import Belief
    b = Belief()
    b.header.frame_id, b.robot_id = 'map', 1
    b.x, b.y, b.fix_x, b.fix_y = 0.1, 0.2, 0.1, 0.2
    b.covariance = list(cov)
    b.fix_covariance = [1e-4, 0.0, 0.0, 1e-4]
    return b


@pytest.mark.parametrize('big', [1e300, 1e308])
def test_huge_covariances_are_refused_without_a_numpy_warning(big):
    flat = [big, 0.0, 0.0, big]
    cov6 = np.zeros(36)
    cov6[[0, 7, 14, 21, 28, 35]] = big, big, 1e6, 1e6, 1e6, 4e-4
    with warnings.catch_warnings(), np.errstate(all='raise'):
        warnings.simplefilter('error')
        assert check_covariance(flat) is None                  # a valid matrix ...
        assert check_covariance([big, big, big, big]) == 'covariance not positive definite'
        assert check_fix('map', 'map', 0.0, 0.0, cov6, 0.0) is None
        assert not covariance_in_gate(flat, 1e-6, 0.01, 1e3)   # ... beyond the gate
        core = _stepped_core()
        core.on_fix((-0.8, 0.0), np.diag([big, big]), 0.0, HEADING_VAR)
        assert core.fix_rejection == FIX_COVARIANCE
        assert check_belief(_belief_msg(flat), 1, 0, 3, 'map', 1e-6, 0.01, 1e3) == (
            None, BELIEF_COVARIANCE)
        assert check_belief(_belief_msg([1e-12, 0, 0, 1e-4]), 1, 0, 3, 'map', 1e-6, 0.01,
                            1e3) == (None, BELIEF_COVARIANCE)      # below c_min / factor
        checked, reason = check_belief(_belief_msg([0.05, 0, 0, 0.05]), 1, 0, 3, 'map', 1e-6,
                                       0.01, 1e3)
        assert reason is None and checked.clamped              # above c_max: kept, flagged


def _fuzzed_beliefs(rng, n):
    """Beliefs of robots 0..4 with every kind of fault the gates name, and clean ones."""
    from wasser_msgs.msg import Belief
    out = []
    for _ in range(n):
        b = Belief()
        b.header.frame_id = 'map' if rng.random() > 0.1 else 'odom'
        b.robot_id = int(rng.integers(0, 5))
        b.header.stamp.sec, b.header.stamp.nanosec = 3, int(rng.integers(0, 10 ** 9))
        b.x, b.y, b.fix_x, b.fix_y = rng.normal(0.0, 0.5, 4)
        b.heading = float(rng.uniform(-3, 3))
        b.meeting_point = list(rng.normal(0.0, 0.5, 2))
        a = 10.0 ** rng.uniform(-13, 1.5, 2)
        off = rng.uniform(-1.0, 1.0) * math.sqrt(a[0] * a[1])
        cov = [a[0], off, off, a[1]]
        fix_cov = [1e-4, 0.0, 0.0, 1e-4]
        fault = rng.integers(0, 12)
        if fault == 0:
            b.x = math.nan
        elif fault == 1:
            b.heading = math.inf
        elif fault == 2:
            b.meeting_point = [0.0, math.nan]
        elif fault == 3:
            cov[1] += 1e-3                       # asymmetric
        elif fault == 4:
            cov = [-1e-4, 0.0, 0.0, 1e-4]
        elif fault == 5:
            fix_cov = [1e-4, 2e-4, 2e-4, 1e-4]   # not positive definite
        elif fault == 6:
            fix_cov = [math.inf, 0.0, 0.0, 1e-4]
        elif fault == 7:
            cov = [0.0, 0.0, 0.0, 0.0]
        b.covariance = [float(v) for v in cov]
        b.fix_covariance = [float(v) for v in fix_cov]
        out.append(b)
    return out


def test_the_column_form_belief_check_is_the_per_belief_check():
    """check_belief_rows (the relay's TeamBeliefs, all at once) gives each belief the
    reason, covariance and flag check_belief gives it alone, faults of every kind
    included; and the relay's packing round-trips every field."""
    from rclpy.serialization import deserialize_message, serialize_message
    from wasser_agent.belief_relay_node import pack_team_beliefs, unpack_team_beliefs
    from wasser_agent.inputs import check_belief_rows
    from wasser_msgs.msg import TeamBeliefs
    rng = np.random.default_rng(7)
    beliefs = _fuzzed_beliefs(rng, 400)
    msg = deserialize_message(serialize_message(pack_team_beliefs(9, beliefs)), TeamBeliefs)
    back = unpack_team_beliefs(msg)
    for b, u in zip(beliefs, back):
        b.step = 9
        assert serialize_message(b) == serialize_message(u)
    reasons, cov, clamped = check_belief_rows(
        msg.robot_id, msg.frame_id, msg.x, msg.y, msg.covariance, msg.heading, msg.fix_x,
        msg.fix_y, msg.fix_covariance, msg.meeting_point, 2, 4, 'map', 1e-6, 0.01, 1e3)
    kinds = set()
    for i, b in enumerate(beliefs):
        checked, reason = check_belief(b, int(b.robot_id), 2, 4, 'map', 1e-6, 0.01, 1e3)
        assert reasons[i] == reason, i
        kinds.add(reason)
        if reason is None:
            assert np.array_equal(cov[i], checked.cov) and clamped[i] == checked.clamped
    assert len(kinds) >= 10, kinds      # every check was exercised
    assert any(clamped[i] and reasons[i] is None for i in range(len(beliefs)))
    # Only good ones: the all-good shortcut gives the same (clamped ones among them).
    good = [b for i, b in enumerate(beliefs) if reasons[i] is None]
    msg = deserialize_message(serialize_message(pack_team_beliefs(9, good)), TeamBeliefs)
    reasons_g, cov_g, clamped_g = check_belief_rows(
        msg.robot_id, msg.frame_id, msg.x, msg.y, msg.covariance, msg.heading, msg.fix_x,
        msg.fix_y, msg.fix_covariance, msg.meeting_point, 2, 4, 'map', 1e-6, 0.01, 1e3)
    assert reasons_g == [None] * len(good) and any(clamped_g)
    for i, b in enumerate(good):
        checked, _ = check_belief(b, int(b.robot_id), 2, 4, 'map', 1e-6, 0.01, 1e3)
        assert np.array_equal(cov_g[i], checked.cov) and clamped_g[i] == checked.clamped
    # ... and one bad belief among them sends every row through the row-by-row checks.
    bad = next(b for i, b in enumerate(beliefs) if reasons[i] is not None)
    msg = deserialize_message(serialize_message(pack_team_beliefs(9, good + [bad])),
                              TeamBeliefs)
    reasons_b, _, _ = check_belief_rows(
        msg.robot_id, msg.frame_id, msg.x, msg.y, msg.covariance, msg.heading, msg.fix_x,
        msg.fix_y, msg.fix_covariance, msg.meeting_point, 2, 4, 'map', 1e-6, 0.01, 1e3)
    assert reasons_b[:-1] == [None] * len(good)
    assert reasons_b[-1] == check_belief(bad, int(bad.robot_id), 2, 4, 'map', 1e-6, 0.01,
                                         1e3)[1]


# -- the range gate ------------------------------------------------------------------------

def test_the_range_bound_is_the_stated_formula():
    rng = np.random.default_rng(4)
    q3 = chi2_quantile(ALPHA, 3)
    for _ in range(100):
        A, B = rng.normal(size=(2, 2, 2)) * 0.05
        Ci, Cj = A @ A.T, B @ B.T
        sr, slack = rng.uniform(0, 0.05), rng.uniform(0, 0.01)
        lam = np.linalg.eigvalsh(Ci + Cj)[-1]
        expected = math.sqrt(stats.chi2.isf(ALPHA, 3) * (lam + sr ** 2)) + slack
        assert range_bound(Ci, Cj, sr, q3, slack) == pytest.approx(expected, rel=1e-9)


def test_honest_beliefs_fail_the_range_gate_at_most_alpha_of_the_time():
    """Monte Carlo at alpha = 1e-2 (where it can be measured): the bound is conservative."""
    rng = np.random.default_rng(5)
    alpha, n = 1e-2, 20000
    q3 = chi2_quantile(alpha, 3)
    Ci = np.array([[4e-4, 1.5e-4], [1.5e-4, 1e-4]])
    Cj = np.array([[1e-4, 0.0], [0.0, 9e-4]])
    sr = 0.01
    pi, pj = np.array([0.0, 0.0]), np.array([0.2, 0.1])      # close: nonlinear ranges
    mi = pi + rng.multivariate_normal(np.zeros(2), Ci, n)
    mj = pj + rng.multivariate_normal(np.zeros(2), Cj, n)
    r = np.linalg.norm(pj - pi) + sr * rng.standard_normal(n)
    failed = sum(check_range(mi[k], Ci, mj[k], Cj, r[k], sr, q3) is not None for k in range(n))
    assert failed / n <= alpha
    # ... and a claim 0.3 m off the measured range always fails.
    assert all(check_range(mi[k], Ci, mj[k] + (0.3, 0.0), Cj, r[k], sr, q3) == RANGE_MISMATCH
               for k in range(100))


def test_detection_ranges_follow_their_ids():
    assert detection_ranges([2, 0, 2, 9, 1], [0.5, 0.4, 0.7, 0.1, math.nan], 1, 4) == {
        2: 0.5, 0: 0.4}
    assert detection_ranges([2, 3], [], 0, 4) == {}           # a sensor without ranges


def test_a_spoofed_belief_is_kept_clear_of_at_its_range_but_not_used_by_the_law():
    core, twin = _stepped_core(), _stepped_core()
    own = core.belief()
    true_j = own.mean + np.array([0.3, 0.2])
    honest = NeighborBelief(3, true_j, 1e-4 * np.eye(2), true_j, 1e-4 * np.eye(2), 0.0,
                            true_j.copy())
    measured = float(np.linalg.norm(true_j - own.mean))
    nb, reason = core.screen_neighbor(honest, measured)
    assert reason is None and nb is honest
    spoof = honest._replace(mean=own.mean + np.array([1.0, -0.4]), meeting=np.zeros(2))
    obstacle, reason = core.screen_neighbor(spoof, measured)
    assert reason == RANGE_MISMATCH
    # At the measured range, on the bearing of the last consistent belief.
    assert np.allclose(obstacle.mean, true_j, atol=1e-12)
    assert np.allclose(obstacle.cov, core.config.c_max * np.eye(2))
    assert obstacle.meeting is None
    # The law never sees it: the nominal is the one without that neighbour at all ...
    used = core.decide([], keep_clear=[obstacle])
    alone = twin.decide([])
    assert np.array_equal(used.u_nom, alone.u_nom) and used.n_neighbors == 0
    # ... which it would not be had the spoof been taken as a neighbour.
    fooled = _stepped_core().decide([spoof])
    assert not np.allclose(fooled.u_nom, alone.u_nom)
    # No range measured (a sensor without ranges): nothing to check against.
    nb, reason = core.screen_neighbor(spoof, None)
    assert nb is spoof and reason is None


def test_screening_neighbours_at_once_is_screening_each():
    """screen_neighbors (the agent node's, all of a step's neighbours in numpy) gives the
    reason and stand-in screen_neighbor gives each, honest, spoofed and unranged."""
    rng = np.random.default_rng(11)
    one, many = _stepped_core(), _stepped_core()
    own = one.belief()
    for _ in range(20):
        nbs, ranges, slacks = [], [], []
        for j in range(1, 12):
            true_j = own.mean + rng.uniform(-1.0, 1.0, 2)
            cov = 10.0 ** rng.uniform(-6, -2) * np.eye(2)
            claim = true_j + (rng.uniform(-1.0, 1.0, 2) if rng.random() < 0.4 else 0.0)
            nbs.append(NeighborBelief(j, claim, cov, claim, cov, 0.0, claim.copy()))
            ranges.append(None if rng.random() < 0.2 else float(np.linalg.norm(true_j - own.mean)))
            slacks.append(float(rng.uniform(0.0, 0.01)))
        each = [one.screen_neighbor(nb, r, sl) for nb, r, sl in zip(nbs, ranges, slacks)]
        together = many.screen_neighbors(nbs, ranges, slacks)
        assert [r for _, r in each] == [r for _, r in together]
        for (a, _), (b, _) in zip(each, together):
            assert a.robot_id == b.robot_id and np.allclose(a.mean, b.mean, atol=1e-15)
            assert np.array_equal(a.cov, b.cov)
    assert {r for _, r in together} == {None, RANGE_MISMATCH}


def test_edges_from_a_beliefs_floats_are_the_edges_from_its_arrays():
    """A batch's edge arrays read from the neighbours' FLAT floats (a received belief's,
    converted once) are those read from their arrays, bit for bit, with and without
    meeting points, neighbours with and without the floats side by side; and a
    neighbour's floats decide its range gate as its arrays do."""
    from wasser_agent.agent_core import _group_edges
    from wasser_agent.inputs import check_belief_values
    rng = np.random.default_rng(12)
    core = _stepped_core()
    own = core.belief()
    outcomes = set()
    for _ in range(30):
        inputs, nbs = [], []
        for b in range(int(rng.integers(1, 5))):
            fresh, clear = [], []
            for j in range(int(rng.integers(0, 6))):
                x, y, fx, fy, h, mx, my = (float(v) for v in rng.normal(0.0, 1.0, 7))
                a = 10.0 ** rng.uniform(-7.0, -2.0, 2)       # some below c_min: lifted
                off = float(rng.uniform(-0.9, 0.9) * math.sqrt(a[0] * a[1]))
                cov = (float(a[0]), off, off, float(a[1]))
                checked, reason = check_belief_values(
                    j + 1, j + 1, 'map', x, y, fx, fy, h, (mx, my), cov, cov[::-1], 0, 10,
                    'map', 1e-6, 0.25)
                assert reason is None
                nb = NeighborBelief(j + 1, checked.mean, checked.cov, checked.fix,
                                    checked.fix_cov, checked.heading, checked.meeting,
                                    checked.flat if rng.random() < 0.7 else None)
                if rng.random() < 0.3:      # a stale one: no meeting point, no floats
                    nb = NeighborBelief(nb.robot_id, nb.mean, 2.0 * nb.cov, nb.fix,
                                        nb.fix_cov, nb.heading)
                (clear if rng.random() < 0.3 else fresh).append(nb)
            inputs.append((fresh, clear))
            nbs += fresh + clear
        got = _group_edges(inputs)
        if not nbs:
            assert len(got.owner) == 0
            continue
        e = len(nbs)
        want = [np.array([nb.mean for nb in nbs]).reshape(e, 2),
                np.array([nb.cov for nb in nbs]).reshape(e, 2, 2),
                np.array([nb.fix for nb in nbs]).reshape(e, 2),
                np.array([nb.fix_cov for nb in nbs]).reshape(e, 2, 2),
                np.array([nb.heading for nb in nbs], float),
                np.array([nb.meeting if nb.meeting is not None else (np.nan, np.nan)
                          for nb in nbs]).reshape(e, 2)]
        for w, g in zip(want, (got.mean, got.cov, got.fix, got.fix_cov, got.heading,
                               got.meeting)):
            assert g.shape == w.shape and g.flags.c_contiguous
            assert np.array_equal(g, w, equal_nan=True)
        assert got.has_meeting.tolist() == [nb.meeting is not None for nb in nbs]
        assert got.robot_id.tolist() == [nb.robot_id for nb in nbs]
        # Each range within two gate widths of its claim: both outcomes come.
        ranges = [float(np.linalg.norm(nb.mean - own.mean)) + float(rng.uniform(-2.0, 2.0))
                  * math.sqrt(core.range_gate_q3 * np.linalg.eigvalsh(nb.cov + own.cov)[-1])
                  for nb in nbs]
        plain = [nb._replace(flat=None) for nb in nbs]
        gated = [r for _, r in core.screen_neighbors(nbs, ranges, [0.0] * e)]
        assert gated == [r for _, r in core.screen_neighbors(plain, ranges, [0.0] * e)]
        outcomes.update(gated)
    assert outcomes == {None, RANGE_MISMATCH}


# -- scenario settings and normal runs ----------------------------------------------------

@pytest.mark.parametrize('overrides, field', [
    ({'gate_false_alarm': 1.0}, 'gate_false_alarm'),
    ({'gate_false_alarm': -1e-3}, 'gate_false_alarm'),
    ({'gate_reset_after': 0}, 'gate_reset_after'),
    ({'arena_gate_margin': 0.5, 'noise': 0.15}, 'arena_gate_margin'),
    ({'covariance_gate_factor': 0.5}, 'covariance_gate_factor'),
    ({'covariance_gate_factor': 2.0, 'noise': 0.15}, 'covariance_gate_factor'),
    ({'range_noise': -0.1}, 'range_noise'),
])
def test_bad_gate_settings_are_named(overrides, field):
    with pytest.raises(ScenarioError) as err:
        load_scenario(**overrides)
    assert err.value.field == field


@pytest.mark.parametrize('noise', [0.05, 0.15])
def test_the_default_ten_robot_run_never_trips_a_gate(noise, monkeypatch):
    """No fix refused and no range mismatch over 6000 fixes and ~50 000 range checks.

    The filter is consistent (mean NIS ~ 2, the chi-square(2) mean), so alpha = 1e-6 is
    the real false-alarm rate: 0.006 expected refused fixes per run.
    """
    from wasser_agent.team_belief import TeamBelief
    from wasser_sim.reference import run_reference
    nis, refused = [], []
    fuse = TeamBelief.fuse

    def recording(self, z, R, heading, heading_var, rows=None):
        if self.ready.all():
            nis.extend(self.nis(z, R, rows))
        out = fuse(self, z, R, heading, heading_var, rows)
        refused.extend(self.rejection)
        return out
    monkeypatch.setattr(TeamBelief, 'fuse', recording)
    scenario = load_scenario(n_robots=10, steps=600, seed=0, noise=noise)
    tr = run_reference(scenario)
    assert len(refused) == 6000 and not any(refused)
    assert 1.9 < np.mean(nis) < 2.1
    q3 = chi2_quantile(scenario.gate_false_alarm, 3)
    checks = 0
    for k in range(scenario.steps):
        p = tr.positions[k]
        for i, j in zip(*np.nonzero(tr.adjacency[k])):
            checks += 1
            assert check_range(tr.means[k, i], tr.covs[k, i], tr.means[k, j], tr.covs[k, j],
                               float(np.linalg.norm(p[j] - p[i])), 0.0, q3) is None, (k, i, j)
    assert checks > 30000


# -- a live team -----------------------------------------------------------------------------

GATE_FIELDS = ('rejected_innovation', 'rejected_outside_arena', 'rejected_quaternion',
               'rejected_covariance', 'rejected_range_mismatch')


def test_a_live_team_refuses_each_implausible_input_and_stays_safe(tmp_path):
    from rosproc import ros_processes
    from wasser_eval.bag import read_bag
    from wasser_eval.score import score_bag
    from wasser_sim.team import run_team

    scenario = load_scenario(n_robots=4, steps=450, seed=1)
    with ros_processes(tmp_path / 'injector') as procs:
        injector = procs.start('injector', [sys.executable, __file__, '4', scenario.frame])
        # run_team takes the injector's domain: explicit ids are not reserved twice.
        domain = int(procs.env['ROS_DOMAIN_ID'])
        result = run_team(scenario, str(tmp_path / 'run'), mode='realtime', progress=False,
                          timeout_s=240, domain_id=domain)
        assert injector.popen.poll() is None, procs.log_tail(injector)
        log = procs.log_tail(injector, lines=5)
    sent = json.loads([line for line in log.splitlines() if line.startswith('{')][-1])
    assert min(sent.values()) >= 3, sent
    bag = read_bag(result.bag)
    final = [bag.topic_messages(f'/robot_{i}/safety_status')[-1].msg for i in range(4)]
    totals = {f: sum(getattr(st, f) for st in final) for f in GATE_FIELDS}
    assert all(totals.values()), totals
    # Isolated implausible fixes are refused, never taken for a kidnapping.
    assert sum(st.estimator_resets for st in final) == 0
    for st in final:
        assert st.rejected_messages >= sum(getattr(st, f) for f in GATE_FIELDS)
    score = score_bag(result.bag)
    assert not score['partial'] and score['steps'] == 450
    assert score['collisions'] == 0, score


def _inject(n_robots: int, frame: str) -> int:
    """The live test's injector: one implausible input every 0.2 s, each kind in turn.

    Fixes go to robots 0 .. n-2 (2 m jumps, far outside the arena, a zero quaternion,
    a 1e300 covariance); beliefs claim robot n-1 at 1e300 covariance or 0.8 m from
    where it is (a spoof, stamped 0.5 s ahead so it is the newest belief for a while).
    Prints the counts sent as JSON after every round.
    """
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from wasser_agent.stamps import stamp_ns, time_msg, yaw_quaternion
    from wasser_msgs.msg import Belief

    rclpy.init()
    node = rclpy.create_node('gate_injector')
    qos = QoSProfile(depth=50, reliability=QoSReliabilityPolicy.RELIABLE)
    clock, beliefs = [0], {}
    node.create_subscription(Clock, '/clock', lambda m: clock.__setitem__(0, stamp_ns(m.clock)),
                             qos)
    pub_fix, pub_belief = {}, {}
    for i in range(n_robots):
        node.create_subscription(Belief, f'/robot_{i}/belief',
                                 lambda m, i=i: beliefs.__setitem__(i, m), qos)
        pub_fix[i] = node.create_publisher(PoseWithCovarianceStamped, f'/robot_{i}/fix', qos)
        pub_belief[i] = node.create_publisher(Belief, f'/robot_{i}/belief', qos)

    def fix(b, x, y, quaternion=None, var=1e-4):
        f = PoseWithCovarianceStamped()
        f.header.stamp, f.header.frame_id = time_msg(clock[0]), frame
        f.pose.pose.position.x, f.pose.pose.position.y = float(x), float(y)
        o = f.pose.pose.orientation
        o.z, o.w = yaw_quaternion(b.heading) if quaternion is None else quaternion
        cov = [0.0] * 36
        cov[0] = cov[7] = var
        cov[14] = cov[21] = cov[28] = 1e6
        cov[35] = 4e-4
        f.pose.covariance = cov
        return f

    def belief(b, x, y, var, ahead_ns=0):
        out = Belief()
        out.header.stamp, out.header.frame_id = time_msg(clock[0] + ahead_ns), frame
        # A step no run reaches: the bag's run data (read by step) keeps only the agents'.
        out.robot_id, out.step = b.robot_id, 2 ** 63
        out.x, out.y, out.fix_x, out.fix_y = float(x), float(y), float(x), float(y)
        out.covariance = out.fix_covariance = [var, 0.0, 0.0, var]
        out.heading, out.heading_variance = b.heading, b.heading_variance
        out.meeting_point = [float(x), float(y)]
        return out

    def away(v, d):
        return v + d if v < 0 else v - d          # d [m] toward the arena's middle

    last = n_robots - 1
    kinds = {
        'innovation': lambda i, b: pub_fix[i].publish(fix(b, away(b.x, 2.0), b.y)),
        'outside_arena': lambda i, b: pub_fix[i].publish(fix(b, 9.0, b.y)),
        'quaternion': lambda i, b: pub_fix[i].publish(fix(b, b.x, b.y, (0.0, 0.0))),
        'fix_covariance': lambda i, b: pub_fix[i].publish(fix(b, b.x, b.y, var=1e300)),
        'belief_covariance': lambda i, b: pub_belief[last].publish(
            belief(beliefs[last], beliefs[last].x, beliefs[last].y, 1e300)),
        'spoof': lambda i, b: pub_belief[last].publish(
            belief(beliefs[last], away(beliefs[last].x, 0.8), beliefs[last].y, 1e-4,
                   ahead_ns=500_000_000)),
    }
    sent = dict.fromkeys(kinds, 0)
    due, count = time.monotonic(), 0
    try:
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.01)
            if clock[0] < 5e8 or len(beliefs) < n_robots or time.monotonic() < due:
                continue
            kind = list(kinds)[count % len(kinds)]
            target = (count // len(kinds)) % last     # every kind at every robot in turn
            kinds[kind](target, beliefs[target])
            sent[kind] += 1
            count += 1
            due = time.monotonic() + 0.2
            if count % len(kinds) == 0:
                print(json.dumps(sent), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(_inject(int(sys.argv[1]), sys.argv[2]))
