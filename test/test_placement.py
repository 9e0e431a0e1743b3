"""Random initial placement drawn a block at a time equals drawing one by one."""
import numpy as np
import pytest

from wasser_sim.scenario import initial_separation, load_scenario, obstacle_clearance
from wasser_sim.world import _place


def one_by_one(pts, rng, lo, hi, sep, reach, clear, max_tries):
    """The placement loop as written before blocks: one candidate per draw."""
    count, tries = 1, 0
    while count < len(pts) and tries < max_tries:
        tries += 1
        cand = rng.uniform(lo, hi)
        d = np.linalg.norm(pts[:count] - cand, axis=1)
        if d.min() >= sep and d.min() <= reach and clear(cand):
            pts[count] = cand
            count += 1
    return count


@pytest.mark.parametrize('n, seed, obstacles', [
    (5, 0, []), (20, 1, []), (45, 2, []), (50, 3, []),
    (30, 4, [[0.0, 0.3, 0.15], [0.6, -0.2, 0.12]]),
])
def test_blocks_place_the_same_robots_and_leave_the_generator_alike(n, seed, obstacles):
    s = load_scenario(n_robots=n, seed=seed, obstacles=obstacles)
    lo = np.array(s.arena[::2]) + s.boundary_margin
    hi = np.array(s.arena[1::2]) - s.boundary_margin
    sep = initial_separation(s)
    reach = max(sep * 1.01, 0.9 * s.sensing_range)
    ob = s.obstacle_array

    def clear(p):
        return not len(ob) or bool(np.all(np.linalg.norm(ob[:, :2] - p, axis=1)
                                          >= ob[:, 2] + obstacle_clearance(s)))
    for max_tries in (7, 300, 500 * n):
        results = []
        for place in (_place, one_by_one):
            rng = np.random.default_rng(seed)
            pts = np.full((n, 2), np.nan)
            pts[0] = rng.uniform(lo, hi)
            count = place(pts, rng, lo, hi, sep, reach, clear, max_tries)
            results.append((count, pts, rng.uniform(size=4)))
        (c1, p1, r1), (c2, p2, r2) = results
        assert c1 == c2 and np.array_equal(p1, p2, equal_nan=True) and np.array_equal(r1, r2)
    assert c1 > 1
