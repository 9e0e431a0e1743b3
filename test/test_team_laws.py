"""The batched laws (wasser_agent.team_laws): a robot's outputs do not depend on its batch.

Every test steps random teams, with neighbour counts from 0 up, once as a whole and
once robot by robot, and requires bit-identical results (np.array_equal).  The
agreement with the per-robot laws' own semantics is what test_laws.py and
test_uncertainty_law.py test, through ``nominal_control``, which is this module
with one robot.
"""
import dataclasses
import math

import numpy as np
import pytest

import wasser_agent.team_laws as team_laws
from wasser_agent.laws import CONTROLLERS, LAWS, TASKS, LawGains, nominal_control
from wasser_agent.qp2 import solve_qp2
from wasser_agent.team_laws import team_meeting, team_nominal, team_spacing
from wasser_agent.uncertainty_law import information_meeting, rest_lengths


def random_cov(rng, k):
    L = rng.normal(scale=10 ** rng.uniform(-3, -1), size=(k, 2, 2))
    return L @ np.swapaxes(L, -1, -2) + 1e-6 * np.eye(2)


def random_team(rng, controller, task):
    """A team on a jittered hexagonal lattice (contacts) or scattered, with edges by range.

    Rest lengths at or a hair off the pair distances make neighbours touch; some
    robots have no edge, some sit on an obstacle's margin, some share a mean.
    """
    n = int(rng.integers(1, 14))
    s = 0.2
    if rng.random() < 0.6:
        k = int(np.ceil(np.sqrt(n))) + 1
        lattice = np.array([(i + 0.5 * j, j * np.sqrt(3) / 2) for i in range(-k, k)
                            for j in range(-k, k)]) * s
        p = lattice[np.argsort(np.hypot(*lattice.T))][:n]
        p = p + rng.normal(scale=rng.choice([0.0, 0.002]), size=(n, 2))
        p[: n // 4] *= 1.6                                   # a few outliers
    else:
        p = rng.uniform(-0.8, 0.8, (n, 2))
    if n > 2 and rng.random() < 0.2:
        p[1] = p[0]
    reach = rng.choice([0.0, 0.3, 0.7, 10.0])
    adj = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1)) <= reach
    np.fill_diagonal(adj, False)
    owner, nb = np.nonzero(adj)
    E = len(owner)
    dist = np.hypot(*(p[owner] - p[nb]).T)
    spacing = (dist - rng.choice([0.0, 0.005, 0.02, -0.01], E) if rng.random() < 0.6
               else float(s))
    obstacles = None
    if rng.random() < 0.4:
        ang = rng.uniform(0, 2 * np.pi, (n, 2))
        r = rng.uniform(0.05, 0.2, (n, 2))
        d = r + rng.choice([0.0, 0.005, 0.3], (n, 2))
        obstacles = np.stack((p[:, None, 0] + d * np.cos(ang), p[:, None, 1] + d * np.sin(ang),
                              r), -1)
        obstacles[rng.random(n) < 0.2, :, 2] = -np.inf       # none for these robots
    target = None
    if task == 'target' or rng.random() < 0.7:
        shape = 2 if rng.random() < 0.5 else (n, 2)      # shared, or one per robot
        target = rng.uniform(-0.5, 0.5, shape)
    C = random_cov(rng, n)
    slots = rng.normal(scale=0.4, size=(n, 2))
    return dict(controller=controller, task=task, p_i=p, C_i=C, owner=owner, p_j=p[nb],
                C_j=C[nb], d_th=0.15, d_des=rng.uniform(0.1, 1.0, E), target=target,
                spacing=spacing, lone_spacing=0.19 if rng.random() < 0.5 else None,
                slots=(slots, slots[nb]), obstacles=obstacles,
                team_size=int(rng.choice([4, 50])) if rng.random() < 0.5 else None,
                roll_sign=rng.choice([-1.0, 1.0], n))


def robot_alone(x, i):
    """Robot ``i`` of team ``x`` as a batch of one."""
    e = np.flatnonzero(x['owner'] == i)
    one = dict(x, p_i=x['p_i'][i:i + 1], C_i=x['C_i'][i:i + 1], owner=np.zeros(len(e), int),
               p_j=x['p_j'][e], C_j=x['C_j'][e], d_des=x['d_des'][e],
               slots=(x['slots'][0][i:i + 1], x['slots'][1][e]), roll_sign=x['roll_sign'][i:i + 1])
    if np.ndim(x['spacing']):
        one['spacing'] = x['spacing'][e]
    if x['target'] is not None and np.ndim(x['target']) == 2:
        one['target'] = x['target'][i:i + 1]
    if x['obstacles'] is not None:
        one['obstacles'] = x['obstacles'][i:i + 1]
    return one, e


def call(x, gains):
    kw = {k: v for k, v in x.items() if k not in ('controller', 'task', 'p_i', 'C_i', 'owner',
                                                  'p_j', 'C_j')}
    return team_nominal(x['controller'], x['task'], x['p_i'], x['C_i'], x['owner'], x['p_j'],
                        x['C_j'], gains=gains, **kw)


@pytest.fixture
def branches(monkeypatch):
    """Counts of the robots that went through the contact, roll and obstacle code."""
    seen = {'contacts': 0, 'roll': 0, 'obstacles': 0, 'cone': 0, 'contacts_one': 0,
            'roll_one': 0}
    for name, key in (('_contacts', 'contacts'), ('_roll_sense', 'roll'),
                      ('_skirt_obstacles', 'obstacles'), ('_cone_rows', 'cone'),
                      ('_contacts_one', 'contacts_one'), ('_roll_one', 'roll_one')):
        def spy(*args, _f=getattr(team_laws, name), _k=key):
            seen[_k] += 1
            return _f(*args)
        monkeypatch.setattr(team_laws, name, spy)
    return seen


@pytest.mark.parametrize('law', LAWS)
@pytest.mark.parametrize('task', TASKS)
@pytest.mark.parametrize('controller', CONTROLLERS)
def test_a_robot_decides_the_same_in_any_batch(controller, task, law, branches):
    rng = np.random.default_rng([CONTROLLERS.index(controller), TASKS.index(task),
                                 LAWS.index(law)])
    gains = LawGains(law=law, k_target=1.5, v_max=0.3, w_max=50.0 if task == 'target' else None)
    degrees = set()
    for _ in range(25):
        x = random_team(rng, controller, task)
        team = call(x, gains)
        n = len(x['p_i'])
        assert team.u.shape == (n, 2) and team.n_saturated.shape == (n,)
        assert team.weights.shape == team.distances.shape == (len(x['owner']),)
        for i in range(n):
            one, e = robot_alone(x, i)
            alone = call(one, gains)
            degrees.add(len(e))
            assert np.array_equal(alone.u[0], team.u[i]), (i, alone.u, team.u[i])
            assert np.array_equal(alone.weights, team.weights[e])
            assert np.array_equal(alone.distances, team.distances[e])
            assert alone.n_saturated[0] == team.n_saturated[i]
    assert 0 in degrees and max(degrees) >= 6
    if law == 'spacing' and task != 'formation':
        assert branches['contacts'] and branches['cone'] and branches['obstacles']
        if task == 'rendezvous':
            assert branches['roll']
            assert branches['contacts_one']     # a robot alone: _spacing_one (floats)


@pytest.mark.parametrize('controller', CONTROLLERS)
def test_a_robot_alone_in_floats_is_the_robot_in_its_batch(controller, branches, monkeypatch):
    """team_laws._spacing_one (the 'spacing' rendezvous of a robot alone, in Python
    floats) gives the batch's numbers bit for bit, through its contact and roll
    branches too."""
    rng = np.random.default_rng([7, CONTROLLERS.index(controller)])
    gains = LawGains(law='spacing', k_target=1.5, v_max=0.3)
    fast = []
    real = team_laws._spacing_one

    def spy(*args):
        out = real(*args)
        fast.append(out is not None)
        return out
    monkeypatch.setattr(team_laws, '_spacing_one', spy)
    for _ in range(150):
        x = dict(random_team(rng, controller, 'rendezvous'), obstacles=None,
                 team_size=int(rng.choice([3, 4, 7, 50])))
        if x['target'] is None:
            x['target'] = rng.uniform(-0.5, 0.5, 2)
        if x['lone_spacing'] is None:
            x['lone_spacing'] = 0.19      # else a robot without edges is the batch's case
        team = call(x, gains)
        for i in range(len(x['p_i'])):
            one, e = robot_alone(x, i)
            alone = call(one, gains)
            assert np.array_equal(alone.u[0], team.u[i]), (i, alone.u, team.u[i])
            assert np.array_equal(alone.weights, team.weights[e])
            assert np.array_equal(alone.distances, team.distances[e])
    assert all(fast)
    assert branches['contacts_one'] > 20 and branches['roll_one'] > 5, branches


def test_the_float_maximum_and_minimum_are_numpys():
    """_npmax and _npmin (the float path's np.maximum and np.minimum) give numpy's value
    and sign on every pair of special values (Python's max and min do not on -0.0
    and on a NaN second argument)."""
    values = [-0.0, 0.0, math.nan, math.inf, -math.inf, 1.0, -1.0, 1e-300]
    for x in values:
        for y in values:
            for ours, theirs in ((team_laws._npmax, np.maximum), (team_laws._npmin, np.minimum)):
                got, want = ours(x, y), float(theirs(x, y))
                assert (math.isnan(got) and math.isnan(want)) or (
                    got == want and math.copysign(1.0, got) == math.copysign(1.0, want)), \
                    (ours.__name__, x, y, got, want)


def test_nominal_control_is_the_batch_of_one():
    """The per-robot API returns the team's numbers for the robot (K-vectors, an int)."""
    rng = np.random.default_rng(11)
    for controller in CONTROLLERS:
        for task in TASKS:
            x = random_team(rng, controller, task)
            x['lone_spacing'] = None
            team = call(x, LawGains())
            for i in range(len(x['p_i'])):
                one, e = robot_alone(x, i)
                obstacles = None if x['obstacles'] is None else x['obstacles'][i]
                if obstacles is not None:
                    obstacles = obstacles[np.isfinite(obstacles[:, 2])]
                g = dataclasses.replace(LawGains(), roll_sign=float(x['roll_sign'][i]))
                res = nominal_control(controller, task, x['p_i'][i], x['C_i'][i], one['p_j'],
                                      one['C_j'], gains=g, d_th=x['d_th'], d_des=one['d_des'],
                                      target=None if one['target'] is None
                                      else np.reshape(one['target'], -1),
                                      spacing=one['spacing'],
                                      slots=(x['slots'][0][i], one['slots'][1]),
                                      obstacles=obstacles if obstacles is None or len(obstacles)
                                      else None, team_size=x['team_size'])
                assert res.u.shape == (2,) and isinstance(res.n_saturated, int)
                assert np.array_equal(res.u, team.u[i])
                assert np.array_equal(res.weights, team.weights[e])


@pytest.mark.parametrize('law', LAWS)
@pytest.mark.parametrize('task', TASKS)
def test_j_rows_and_a_zero_cap_change_no_number(task, law):
    """W2's roots taken once per robot (``j_rows``, some neighbours outside the batch)
    give the numbers of the roots per edge; a zero cohesion cap is still batch-invariant."""
    rng = np.random.default_rng([7, TASKS.index(task), LAWS.index(law)])
    gains = LawGains(law=law, k_target=1.5, v_max=0.3, target_cohesion=0.0)
    for _ in range(20):
        x = random_team(rng, 'wasserstein', task)
        # The neighbour of each edge as a robot of the batch: C_j is C_i[nb] exactly.
        nb = np.argmax((x['C_j'][:, None] == x['C_i'][None]).all((2, 3)), 1)
        assert np.array_equal(x['C_i'][nb], x['C_j'])
        out = np.where(rng.random(len(nb)) < 0.3, -1, nb)      # not in the batch
        team = call(x, gains)
        for j_rows in (nb, out):
            other = call(dict(x, j_rows=j_rows), gains)
            for a, b in zip(team, other):
                assert np.array_equal(a, b)
        for i in range(len(x['p_i'])):
            one, e = robot_alone(x, i)
            alone = call(dict(one, j_rows=np.full(len(e), -1)), gains)
            assert np.array_equal(alone.u[0], team.u[i])
            assert np.array_equal(alone.distances, team.distances[e])


def test_a_lone_robot_packs_at_lone_spacing():
    """Per-edge rest lengths: a robot without edges packs at ``lone_spacing`` (default d_th),
    as nominal_control does with a scalar spacing (or none) for it."""
    g = LawGains()
    p_i = np.array([[0.5, 0.0]])
    empty = np.zeros((0, 2))
    kw = dict(gains=g, d_th=0.15, target=np.zeros(2), team_size=50)
    for lone in (None, 0.3):
        team = team_nominal('distance', 'rendezvous', p_i, None, np.zeros(0, int), empty, None,
                            spacing=np.zeros(0), lone_spacing=lone, **kw)
        ref = nominal_control('distance', 'rendezvous', p_i[0], None, empty, None,
                              spacing=0.15 if lone is None else lone, **kw)
        assert np.array_equal(team.u[0], ref.u)
    with pytest.raises(ValueError, match='lone_spacing'):
        team_nominal('distance', 'rendezvous', p_i, None, np.zeros(0, int), empty, None,
                     gains=g, d_th=np.zeros(0), target=np.zeros(2))
    with pytest.raises(ValueError, match='ascending'):
        team_nominal('distance', 'rendezvous', np.zeros((2, 2)), None, [1, 0], np.ones((2, 2)),
                     None, gains=g, d_th=0.1)


def test_cone_projection_is_qp2():
    """The dense solver of eq. (S2)'s cone gives solve_qp2's answer bit for bit, with
    padded rows, zero rows, (near-)parallel rows and more rows than its dense limit."""
    rng = np.random.default_rng(3)
    for trial in range(300):
        R, m = int(rng.integers(1, 8)), int(rng.integers(1, 11))
        ang = rng.uniform(0, 2 * np.pi, (R, m))
        if trial % 3 == 1:
            ang[:, 1:] = ang[:, :1] + rng.choice([0.0, 1e-13, 2e-12, 1e-9, np.pi,
                                                  np.pi + 1e-12], (R, m - 1))
        A = -np.stack((np.cos(ang), np.sin(ang)), -1)
        A[rng.random((R, m)) < 0.1] = 0.0
        rows = rng.integers(1, m + 1, R)
        A[np.arange(m)[None] >= rows[:, None]] = 0.0           # padding
        u0 = rng.normal(size=(R, 2)) * rng.choice([1e-6, 1.0], (R, 1))
        if trial % 3 == 2:
            u0 = -A[:, 0] * rng.uniform(0.1, 3.0, (R, 1))      # straight into a row
        got = team_laws._cone_projection(A[..., 0].T.copy(), A[..., 1].T.copy(), u0)
        for i in range(R):
            ref = solve_qp2(A[i, :rows[i]], np.zeros(rows[i]), u0[i]).u
            assert np.array_equal(got[i], ref), (trial, i, got[i], ref)


def test_meeting_and_rest_lengths_do_not_depend_on_the_batch():
    rng = np.random.default_rng(5)
    kw = dict(kappa=1.645, buffer=0.0096, process_noise=1e-3, sigmas=3.0, gamma=4.0, dt=0.033)
    for _ in range(40):
        n = int(rng.integers(1, 9))
        K = rng.integers(0, 6, n)
        owner = np.repeat(np.arange(n), K)
        E = len(owner)
        C_i, C_j, R_i, R_j = (random_cov(rng, k) for k in (n, E, n, E))
        meet, z_j = rng.normal(size=(n, 2)), rng.normal(size=(E, 2))
        has = rng.random(E) < 0.8
        starts = np.concatenate(([0], np.cumsum(K)))
        for controller in CONTROLLERS:
            team = team_meeting(meet, owner, z_j, has, controller=controller, C_i=C_i, C_j=C_j)
            rest = team_spacing(controller, 0.2, C_i, owner, C_j, R_i, R_j, **kw)
            for i in range(n):
                e = slice(starts[i], starts[i + 1])
                one = team_meeting(meet[i:i + 1], np.zeros(K[i], int), z_j[e], has[e],
                                   controller=controller, C_i=C_i[i:i + 1], C_j=C_j[e])
                assert np.array_equal(one[0], team[i])
                own = team_spacing(controller, 0.2, C_i[i:i + 1], np.zeros(K[i], int), C_j[e],
                                   R_i[i:i + 1], R_j[e], **kw)
                if np.ndim(rest) == 0:
                    assert own == rest == 0.2
                else:
                    assert np.array_equal(own, rest[e])
                if controller == 'uncertainty':
                    known = has[e]
                    ref = information_meeting(meet[i], C_i[i], z_j[e][known], C_j[e][known])
                    assert np.array_equal(ref, team[i])
                    assert np.array_equal(own, rest_lengths(C_i[i], R_i[i], C_j[e], R_j[e],
                                                            base=0.2, **kw))


def test_row_sums_are_the_same_over_many_edges(monkeypatch):
    """_sums adds both rows in one bincount for a few edges, row by row for many:
    the same sums, in edge order, bit for bit."""
    rng = np.random.default_rng(4)
    n = 50
    owner = np.sort(rng.integers(0, n, 3000))
    V = rng.normal(size=(2, 3000)) * 10.0 ** rng.integers(-8, 8, (2, 3000))
    many = team_laws._sums(owner, n, V)
    monkeypatch.setattr(team_laws, '_MANY_EDGES', 10 ** 9)
    few = team_laws._sums(owner, n, V)
    for row in range(2):
        ref = np.bincount(owner, weights=V[row], minlength=n)
        assert np.array_equal(many[row], ref) and np.array_equal(few[row], ref)
