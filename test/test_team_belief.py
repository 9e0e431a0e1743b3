"""Tests of the batched beliefs and gates (wasser_agent.team_belief).

Three checks: the closed-form EKF equals filterpy's (BeliefEstimator) to rounding;
the gates and counters equal a per-robot oracle written here from BeliefEstimator
and the gate functions of wasser_agent.inputs (the logic of today's
AgentCore.on_fix, which may itself come to wrap TeamBelief); a robot's numbers do
not depend on which robots share its batch.
"""
import copy
import math

import numpy as np
import pytest

from wasser_agent.agent_core import AgentConfig, FixRejected
from wasser_agent.belief import BeliefEstimator
from wasser_agent.inputs import (FIX_COVARIANCE, INNOVATION, OUTSIDE_ARENA, chi2_quantile,
                                 covariance_in_gate, outside_arena)
from wasser_agent.team_belief import (FIRST_REFUSED, INVALID, NOT_READY, OK, REFUSED, RESET,
                                      TeamBelief)
from wasser_agent.unicycle import unicycle_step, wrap_angle

TOL = 1e-12
CONFIG = AgentConfig(gate_reset_after=3, process_noise=0.002, process_heading_noise=0.01)


class _Robot:
    """One robot's fix handling: AgentCore.on_fix / refuse_fix of commit c5bb6dd."""

    def __init__(self, c):
        self.c = c
        self.est = None
        self.last_fix = None
        self.meeting = None
        self.rejection = None
        self.streak = 0
        self.resets = 0
        self.gate = chi2_quantile(c.gate_false_alarm, 2)

    def _init(self, z, R, heading, heading_var):
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))
                and math.isfinite(heading) and heading_var > 0):
            raise ValueError('first fix must be finite with a positive heading variance')
        c = self.c
        P0 = np.zeros((3, 3))
        P0[:2, :2] = 0.5 * (R + R.T)
        P0[2, 2] = heading_var
        old = self.est
        self.est = BeliefEstimator([z[0], z[1], heading], P0, pos_noise_std=c.process_noise,
                                   heading_noise_std=c.process_heading_noise,
                                   c_min=c.c_min, c_max=c.c_max)
        if old is not None:
            self.est.n_clamped += old.n_clamped
            self.est.n_above_c_max += old.n_above_c_max

    def refuse(self, reason):
        self.rejection = reason
        if self.est is None:
            raise FixRejected(reason)
        return REFUSED

    def on_fix(self, z, R, heading, heading_var):
        """The status TeamBelief.fuse should give; raises as AgentCore.on_fix does."""
        z = np.asarray(z, float).reshape(2)
        R = np.asarray(R, float).reshape(2, 2)
        c = self.c
        self.rejection = None
        if np.all(np.isfinite(z)) and np.all(np.isfinite(R)):
            if not covariance_in_gate(R, c.c_min, c.c_max, c.covariance_gate_factor):
                return self.refuse(FIX_COVARIANCE)
            if outside_arena(z[0], z[1], c.arena, c.arena_gate_margin):
                return self.refuse(OUTSIDE_ARENA)
            if self.est is not None and self.est.nis(z, R) > self.gate:
                self.streak += 1
                if self.streak < c.gate_reset_after:
                    return self.refuse(INNOVATION)
                self._init(z, R, heading, heading_var)
                self.resets += 1
                self.rejection = INNOVATION
                self.streak = 0
                self.last_fix = (z.copy(), 0.5 * (R + R.T))
                return RESET
        first = self.est is None
        if first:
            self._init(z, R, heading, heading_var)
        else:
            self.est.update(z, R)
            self.est.update_heading(heading, heading_var)
        self.last_fix = (z.copy(), 0.5 * (R + R.T))
        self.streak = 0
        if first:
            self.meeting = self.est.mean.copy()
        return OK


def _spd(rng, lo=1e-7, hi=2e-2):
    """A random 2x2 SPD covariance with eigenvalues log-uniform in [lo, hi] [m^2]."""
    lam = np.exp(rng.uniform(np.log(lo), np.log(hi), 2))
    a = rng.uniform(0.0, np.pi)
    U = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    C = (U * lam) @ U.T
    return 0.5 * (C + C.T)


def _heading(rng):
    """Headings [rad], a third of them within 1e-3 of +-pi."""
    if rng.random() < 0.35:
        return float(wrap_angle(np.pi + rng.uniform(-1e-3, 1e-3)))
    return float(rng.uniform(-np.pi, np.pi))


def _steps(seed, n, n_steps, faults=True, missing=0.05):
    """Random fix, refusal and predict events for n robots.

    Yields ``(rows, z, R, heading, heading_var, refused, v, omega)``: the fixes of
    robots ``rows``, the robots refused without a fix, and every robot's command.
    A robot has no fix with probability ``missing``.  Faults: outliers, kidnappings
    (the streak resets the filter), covariances beyond the gate, fixes outside the
    arena, non-finite or asymmetric fixes, bad heading variances.
    """
    rng = np.random.default_rng(seed)
    truth = np.column_stack((rng.uniform(-1.4, 1.4, n), rng.uniform(-0.8, 0.8, n),
                             [_heading(rng) for _ in range(n)]))
    for step in range(n_steps):
        rows, z, R, th, hv = [], [], [], [], []
        refused = []
        for i in range(n):
            u = rng.random()
            if u < missing:
                continue
            if u < missing + 0.02 and faults:
                refused.append(i)
                continue
            Ri = _spd(rng)
            zi = truth[i, :2] + rng.multivariate_normal(np.zeros(2), Ri)
            hi = float(wrap_angle(truth[i, 2] + 0.02 * rng.standard_normal()))
            hvi = float(np.exp(rng.uniform(np.log(1e-6), np.log(1e-1))))
            e = rng.random() if faults else 1.0
            if faults and step < 5 and rng.random() < 0.6:
                e = rng.uniform(0.06, 0.15)   # bad first fixes: refused or invalid
            if e < 0.04:
                zi = zi + rng.uniform(0.3, 0.6, 2) * rng.choice((-1.0, 1.0), 2)
            elif e < 0.06:
                truth[i, :2] = rng.uniform((-1.4, -0.8), (1.4, 0.8))
            elif e < 0.08:
                Ri = rng.choice((20.0, 1e-13)) * np.eye(2)
            elif e < 0.10:
                zi = np.array((rng.choice((-4.0, 4.0)), 0.0))
            elif e < 0.11:
                zi[rng.integers(2)] = rng.choice((np.nan, np.inf))
            elif e < 0.12:
                Ri[rng.integers(2), rng.integers(2)] = np.nan
            elif e < 0.14:
                hvi = float(rng.choice((0.0, -1.0, np.nan, np.inf)))
            elif e < 0.15:
                hi = np.nan
            elif e < 0.17:
                Ri = Ri.copy()
                Ri[0, 1] *= rng.choice((1.0 + 1e-12, 1.1))
            rows.append(i)
            z.append(zi)
            R.append(Ri)
            th.append(hi)
            hv.append(hvi)
        v = rng.uniform(-0.2, 0.2, n)
        omega = rng.uniform(-3.6, 3.6, n)
        yield (np.array(rows, np.intp), np.array(z).reshape(-1, 2), np.array(R).reshape(-1, 2, 2),
               np.array(th), np.array(hv), np.array(refused, np.intp), v, omega)
        # The truth moves as commanded, with the model's noise.
        truth = unicycle_step(truth, v, omega, CONFIG.dt)
        truth[:, :2] += 0.002 * rng.standard_normal((n, 2))
        truth[:, :2] = np.clip(truth[:, :2], (-1.5, -0.9), (1.5, 0.9))


def _rel(a, b):
    """Largest |a - b| relative to the larger magnitude of b (at least 1e-300)."""
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


class _Errors:
    """Largest deviations seen: positions [m], headings [rad], covariances (relative)."""

    def __init__(self):
        self.pos = self.head = self.P = self.cov = 0.0

    def check(self, team, i, est):
        x = team.x[i]
        self.pos = max(self.pos, float(np.max(np.abs(x[:2] - est.mean))))
        self.head = max(self.head, abs(float(wrap_angle(x[2] - est.heading))))
        self.P = max(self.P, _rel(team.P[i], est.state_cov))
        self.cov = max(self.cov, _rel(team._cov[i], est.cov))
        assert team.clamped[i] == est.clamped
        assert team.above_c_max[i] == est.above_c_max
        assert team.n_clamped[i] == est.n_clamped
        assert team.n_above_c_max[i] == est.n_above_c_max

    def assert_small(self, tol_pos=TOL, tol_cov=TOL):
        assert max(self.pos, self.head) <= tol_pos, vars(self)
        assert max(self.P, self.cov) <= tol_cov, vars(self)


@pytest.mark.parametrize('r_lo, r_hi, tol_pos, tol_cov', [
    (1e-6, 1e-2, TOL, TOL),
    # Fixes 1e4 times sharper than the belief, 500 sigma off: the Joseph form's
    # cancellation costs both filters ~eps cond(S) (filterpy is itself ~3e-12 off
    # the exact posterior here), so they agree to that, not to the last bits.
    (1e-8, 5e-2, 2e-11, 2e-10)])
def test_ekf_equals_filterpy(r_lo, r_hi, tol_pos, tol_cov):
    """Predict, position and heading updates in random order match BeliefEstimator."""
    rng = np.random.default_rng(7)
    # Bounds the fixes cross both ways: the lift and the c_max report both run.
    n, c = 6, AgentConfig(c_min=1e-5, c_max=1e-4, process_noise=0.01)
    team = TeamBelief(n, c)
    refs = []
    x0 = np.column_stack((rng.uniform(-1, 1, (n, 2)), [_heading(rng) for _ in range(n)]))
    R0 = np.array([_spd(rng) for _ in range(n)])
    hv0 = rng.uniform(1e-4, 1e-2, n)
    assert np.all(team.fuse(x0[:, :2], R0, x0[:, 2], hv0) == OK)
    for i in range(n):
        P0 = np.zeros((3, 3))
        P0[:2, :2], P0[2, 2] = R0[i], hv0[i]
        refs.append(BeliefEstimator(x0[i], P0, pos_noise_std=c.process_noise,
                                    heading_noise_std=c.process_heading_noise,
                                    c_min=c.c_min, c_max=c.c_max))
    err = _Errors()
    lifted = above = 0
    for _ in range(1500):
        rows = np.flatnonzero(rng.random(n) < 0.7)
        kind = rng.integers(3)
        if kind == 0:
            v, omega = rng.uniform(-0.2, 0.2, len(rows)), rng.uniform(-3.6, 3.6, len(rows))
            dt = float(rng.uniform(0.01, 0.1))
            assert np.all(team.predict(v, omega, dt, rows) == OK)
            for r, i in enumerate(rows):
                refs[i].predict(v[r], omega[r], dt)
        elif kind == 1:
            R = np.array([_spd(rng, r_lo, r_hi) for _ in rows]).reshape(-1, 2, 2)
            z = team.x[rows, :2] + rng.normal(0.0, 0.05, (len(rows), 2))
            assert np.all(team.update(z, R, rows) == OK)
            for r, i in enumerate(rows):
                refs[i].update(z[r], R[r])
        else:
            th = np.array([_heading(rng) for _ in rows])
            var = np.exp(rng.uniform(np.log(1e-7), np.log(1.0), len(rows)))
            assert np.all(team.update_heading(th, var, rows) == OK)
            for r, i in enumerate(rows):
                refs[i].update_heading(th[r], var[r])
        for i in range(n):
            err.check(team, i, refs[i])
            lifted += refs[i].raw_cov[0, 0] != refs[i].cov[0, 0]
            above += refs[i].above_c_max
    err.assert_small(tol_pos, tol_cov)
    assert lifted > 50 and above > 50   # both branches of the exposed covariance ran


def test_nis_equals_belief_estimator():
    rng = np.random.default_rng(3)
    n = 20
    team = TeamBelief(n, CONFIG)
    x0 = rng.uniform(-1, 1, (n, 3))
    R0 = np.array([_spd(rng) for _ in range(n)])
    team.fuse(x0[:, :2], R0, x0[:, 2], np.full(n, 1e-2))
    z = rng.uniform(-1, 1, (n, 2))
    R = np.array([_spd(rng) for _ in range(n)])
    R[0] = -np.eye(2)   # S not positive definite: inf
    got = team.nis(z, R)
    for i in range(n):
        P0 = np.zeros((3, 3))
        P0[:2, :2], P0[2, 2] = R0[i], 1e-2
        est = BeliefEstimator(team.x[i], P0, pos_noise_std=0.0, heading_noise_std=0.0,
                              c_min=1e-6, c_max=1e-2)
        assert got[i] == est.nis(z[i], R[i])
    assert got[0] == math.inf
    assert np.all(TeamBelief(2, CONFIG).nis(z[:2], R[:2]) == math.inf)   # no belief yet


def _outcome(robot, *fix):
    try:
        return robot.on_fix(*fix), None
    except FixRejected as exc:
        return FIRST_REFUSED, exc.reason
    except ValueError as exc:
        return INVALID, str(exc)


def _check_gates(team, robots, err):
    for i, rb in enumerate(robots):
        assert team.ready[i] == (rb.est is not None)
        assert team.rejection[i] == rb.rejection
        assert team.streak[i] == rb.streak
        assert team.resets[i] == rb.resets
        if rb.est is None:
            continue
        err.check(team, i, rb.est)
        assert np.array_equal(team.last_z[i], rb.last_fix[0])
        assert np.array_equal(team.last_R[i], rb.last_fix[1])
        assert np.array_equal(team.meeting[i], rb.meeting)


def test_gates_equal_per_robot_oracle():
    """Accepts, refusals, resets, exceptions and counters of fuse are on_fix's."""
    n, c = 8, CONFIG
    team = TeamBelief(n, c)
    robots = [_Robot(c) for _ in range(n)]
    err = _Errors()
    seen = {s: 0 for s in (OK, REFUSED, RESET, FIRST_REFUSED, INVALID)}
    rejections = set()
    for rows, z, R, th, hv, refused, v, omega in _steps(11, n, 600):
        status = team.fuse(z, R, th, hv, rows)
        for r, i in enumerate(rows):
            want, msg = _outcome(robots[i], z[r], R[r], th[r], hv[r])
            assert status[r] == want, (i, status[r], want, msg)
            seen[want] += 1
            rejections.add(team.rejection[i])
            if want == FIRST_REFUSED:
                with pytest.raises(FixRejected, match=msg):
                    team.raise_for(status[r:r + 1], rows[r:r + 1])
            elif want == INVALID:
                assert team.error[i] == msg
                with pytest.raises(ValueError) as exc:
                    team.raise_for(status[r:r + 1], rows[r:r + 1])
                assert str(exc.value) == msg
        got = team.refuse(refused, INNOVATION)
        for r, i in enumerate(refused):
            try:
                want = robots[i].refuse(INNOVATION)
            except FixRejected:
                want = FIRST_REFUSED
            assert got[r] == want
        _check_gates(team, robots, err)
        status = team.predict(v, omega, c.dt)
        for i in range(n):
            if robots[i].est is None:
                assert status[i] == NOT_READY
            else:
                assert status[i] == OK
                robots[i].est.predict(v[i], omega[i], c.dt)
        _check_gates(team, robots, err)
    err.assert_small()
    assert min(seen.values()) >= 3, seen
    assert {None, INNOVATION, FIX_COVARIANCE, OUTSIDE_ARENA} <= rejections


def test_invalid_predict_leaves_the_row():
    team = TeamBelief(3, CONFIG)
    team.fuse(np.zeros((2, 2)), np.tile(1e-4 * np.eye(2), (2, 1, 1)), np.zeros(2),
              np.full(2, 1e-3), rows=[0, 1])
    before = team.x.copy(), team.P.copy()
    status = team.predict([np.nan, 0.1, 0.1], [0.0, 0.0, 0.0], 0.1)
    assert list(status) == [INVALID, OK, NOT_READY]
    assert team.error[0] == 'v, omega and dt must be finite'
    assert np.array_equal(team.x[0], before[0][0]) and np.array_equal(team.P[0], before[1][0])
    before = team.x.copy(), team.P.copy()
    status = team.predict([np.nan, 0.1], [0.0, 0.0], 0.0, rows=[0, 1])
    assert list(status) == [INVALID, INVALID]
    assert list(team.error[:2]) == ['v, omega and dt must be finite', 'dt must be > 0, got 0.0']
    with pytest.raises(ValueError, match='dt must be > 0'):
        team.raise_for(status[1:], [1])
    with pytest.raises(RuntimeError):
        team.raise_for([NOT_READY], [2])
    assert list(team.update(np.zeros((2, 2)), np.tile(np.eye(2), (2, 1, 1)), [2, 0])) == [
        NOT_READY, OK]
    assert list(team.update_heading([0.0, np.nan], [1.0, 1.0], [2, 1])) == [NOT_READY, INVALID]
    before[0][0], before[1][0] = team.x[0], team.P[0]
    assert np.array_equal(team.x, before[0], equal_nan=True)
    assert np.array_equal(team.P, before[1], equal_nan=True)


def _arrays(team):
    return (team.x, team.P, team.ready, team.last_z, team.last_R, team.meeting, team.streak,
            team.resets, team.n_clamped, team.n_above_c_max, team._cov, team._clamped,
            team._above, team.rejection, team.error)


def _assert_identical(a, b):
    for u, w in zip(_arrays(a), _arrays(b)):
        if u.dtype == object:
            assert list(u) == list(w)
        else:
            assert np.array_equal(u, w, equal_nan=u.dtype.kind == 'f')


def test_batch_invariance():
    """Stepping the team at once, one robot at a time, or in random subsets: same bits."""
    n, c = 12, CONFIG
    whole, alone, split = TeamBelief(n, c), TeamBelief(n, c), TeamBelief(n, c)
    rng = np.random.default_rng(5)
    for rows, z, R, th, hv, refused, v, omega in _steps(23, n, 400):
        s_whole = whole.fuse(z, R, th, hv, rows)
        s_alone = np.concatenate([alone.fuse(z[r:r + 1], R[r:r + 1], th[r:r + 1],
                                             hv[r:r + 1], rows[r:r + 1])
                                  for r in range(len(rows))] or [np.zeros(0, np.int8)])
        half = rng.random(len(rows)) < 0.5
        s_split = np.empty(len(rows), np.int8)
        for part in (half, ~half):
            s_split[part] = split.fuse(z[part], R[part], th[part], hv[part], rows[part])
        assert np.array_equal(s_whole, s_alone) and np.array_equal(s_whole, s_split)
        for team in (whole, alone, split):
            team.refuse(refused, OUTSIDE_ARENA)
        perm = rng.permutation(n)
        p_whole = whole.predict(v, omega, c.dt)
        p_alone = np.array([alone.predict(v[i:i + 1], omega[i:i + 1], c.dt, [i])[0]
                            for i in range(n)])
        p_split = np.empty(n, np.int8)
        p_split[perm] = split.predict(v[perm], omega[perm], c.dt, perm)
        assert np.array_equal(p_whole, p_alone) and np.array_equal(p_whole, p_split)
        _assert_identical(whole, alone)
        _assert_identical(whole, split)
    assert whole.resets.sum() > 0 and whole.n_clamped.sum() > 0


def test_single_robot_team_matches_belief_snapshot():
    team = TeamBelief(1, CONFIG)
    with pytest.raises(FixRejected, match=OUTSIDE_ARENA):
        team.raise_for(team.fuse([[9.0, 0.0]], [1e-4 * np.eye(2)], [0.0], [1e-3]))
    assert not team.ready[0]
    assert team.fuse([[0.1, 0.2]], [1e-4 * np.eye(2)], [3.0], [1e-3])[0] == OK
    b = team.belief(0)
    assert np.array_equal(b.mean, [0.1, 0.2]) and b.heading == 3.0
    assert np.array_equal(b.cov, 1e-4 * np.eye(2)) and not b.clamped
    assert np.array_equal(team.meeting[0], [0.1, 0.2])


def _common_path_calls(team):
    """Count the fuse calls of ``team`` that take the common path (every gate passed)."""
    seen = []
    gate = team._all_pass

    def counted(*args):
        S = gate(*args)
        seen.append(S is not None)
        return S
    team._all_pass = counted
    return seen


def test_whole_team_step_equals_per_robot_oracle():
    """All robots fused at once (rows None), mostly on the common path, equal on_fix's."""
    n, c = 10, CONFIG
    team = TeamBelief(n, c)
    robots = [_Robot(c) for _ in range(n)]
    common = _common_path_calls(team)
    err = _Errors()
    for rows, z, R, th, hv, refused, v, omega in _steps(31, n, 300, faults=False, missing=0.0):
        assert len(rows) == n and not len(refused)
        status = team.fuse(z, R, th, hv)
        for i in range(n):
            want, msg = _outcome(robots[i], z[i], R[i], th[i], hv[i])
            assert status[i] == want, (i, status[i], want, msg)
        _check_gates(team, robots, err)
        assert np.all(team.predict(v, omega, c.dt) == OK)
        for i in range(n):
            robots[i].est.predict(v[i], omega[i], c.dt)
        _check_gates(team, robots, err)
    err.assert_small()
    assert sum(common) > 250 and not all(common)   # both paths ran


def _corrupt(rng, z, R, th, hv):
    """A copy of one robot's fix spoiled one way or another (a gate or a check refuses it)."""
    z, R = z.copy(), R.copy()
    kind = rng.integers(6)
    if kind == 0:
        z = z + 1.0                                 # an outlier: the innovation gate
    elif kind == 1:
        z = np.array((9.0, 0.0))                    # outside the arena
    elif kind == 2:
        R = 1e-13 * np.eye(2)                       # beyond the covariance gate
    elif kind == 3:
        R[0, 1] *= 1.0 + 1e-12                      # asymmetric: the exact SPD check
    elif kind == 4:
        th = np.nan                                 # invalid heading
    else:
        z[0] = np.inf                               # non-finite
    return z, R, th, hv


def test_a_bad_input_leaves_the_others_bits():
    """One robot's refused or invalid input changes no other robot's numbers.

    With every fix good, fuse and predict take the common path (the whole batch
    checked at once, updated in place); one bad row sends the batch through the
    general path (rows selected).  The other robots must not tell the difference.
    """
    n, c = 12, CONFIG
    team = TeamBelief(n, c)
    rng = np.random.default_rng(17)
    common = _common_path_calls(team)
    for rows, z, R, th, hv, refused, v, omega in _steps(41, n, 200, faults=False, missing=0.0):
        if not team.ready.all():
            team.fuse(z, R, th, hv)
            team.predict(v, omega, c.dt)
            continue
        j = int(rng.integers(n))
        other = np.arange(n) != j
        bad = copy.deepcopy(team)
        zb, Rb, thb, hvb = z.copy(), R.copy(), th.copy(), hv.copy()
        zb[j], Rb[j], thb[j], hvb[j] = _corrupt(rng, z[j], R[j], th[j], hv[j])
        s_good, s_bad = team.fuse(z, R, th, hv), bad.fuse(zb, Rb, thb, hvb)
        assert np.array_equal(s_good[other], s_bad[other])
        for u, w in zip(_arrays(team), _arrays(bad)):
            if u.dtype == object:
                assert list(u[other]) == list(w[other])
            else:
                assert np.array_equal(u[other], w[other], equal_nan=True)
        bad = copy.deepcopy(team)
        vb = v.copy()
        vb[j] = np.nan
        assert np.all(team.predict(v, omega, c.dt) == OK)
        assert list(np.flatnonzero(bad.predict(vb, omega, c.dt))) == [j]
        for u, w in zip(_arrays(team), _arrays(bad)):
            assert np.array_equal(u[other], w[other], equal_nan=u.dtype.kind == 'f')
    assert sum(common) > 150


def test_empty_rows_change_nothing():
    team = TeamBelief(3, CONFIG)
    team.fuse(np.zeros((3, 2)), np.tile(1e-4 * np.eye(2), (3, 1, 1)), np.zeros(3),
              np.full(3, 1e-3))
    before = copy.deepcopy(team)
    none = np.zeros(0, np.intp)
    assert team.fuse(np.zeros((0, 2)), np.zeros((0, 2, 2)), [], [], none).shape == (0,)
    assert team.predict([], [], CONFIG.dt, none).shape == (0,)
    assert team.update(np.zeros((0, 2)), np.zeros((0, 2, 2)), none).shape == (0,)
    assert team.update_heading([], [], none).shape == (0,)
    assert team.nis(np.zeros((0, 2)), np.zeros((0, 2, 2)), none).shape == (0,)
    _assert_identical(team, before)


def test_a_robot_alone_refuses_extreme_fixes_as_its_team_does_and_silently():
    """Fixes a batch of one takes off its float path (entries beyond the gate's 1e300,
    a singular innovation covariance, a zero heading variance): the same statuses and
    bits as the robot fused in a team, and no numpy warning either way."""
    import warnings
    alone, team = TeamBelief(1, CONFIG), TeamBelief(3, CONFIG)
    z0, R0 = np.array([[0.1, 0.2]]), np.array([np.eye(2) * 1e-3])
    for belief, rows in ((alone, None), (team, [1])):
        belief.fuse(z0, R0, [0.3], [1e-3], rows)
    extreme = [(R0[0] * 1e305, 1e-3), (np.array([[1e308, -1e308], [-1e308, 1e308]]), 1e-3),
               (np.zeros((2, 2)), 1e-3), (R0[0], 0.0), (R0[0], 1e-3)]
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        for R, hv in extreme:
            got = alone.fuse(z0, R[None], [0.3], [hv])
            want = team.fuse(z0, R[None], [0.3], [hv], [1])
            assert np.array_equal(got, want), (R, hv)
            assert alone.rejection[0] == team.rejection[1] and alone.error[0] == team.error[1]
            assert np.array_equal(alone.x[0], team.x[1]) and np.array_equal(alone.P[0], team.P[1])
            assert np.array_equal(alone.cov[0], team.cov[1])
    assert alone.rejection[0] is None              # the last, an ordinary fix, was used
