"""Grid neighbour search: the same pairs and distances as comparing every pair."""
import numpy as np
import pytest

from wasser_agent.neighbors import pairs_within


def brute_force(p, radius):
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    adj = d <= radius
    np.fill_diagonal(adj, False)
    i, j = np.nonzero(adj)
    return i, j, d[i, j]


@pytest.mark.parametrize('n, side, seed', [(2, 0.5, 0), (10, 3.0, 1), (200, 6.0, 2),
                                           (500, 40.0, 3), (300, 0.2, 4)])
def test_pairs_equal_every_pair_compared(n, side, seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-side, side, (n, 2)) * np.array((1.0, 0.6))
    for radius in (0.1, 1.2, 5.0):
        got = pairs_within(p, radius)
        want = brute_force(p, radius)
        for a, b in zip(got, want):
            assert np.array_equal(a, b)


def test_boundary_duplicates_and_degenerate_sets():
    # Points exactly R_s apart on a grid of cells of side R_s, coincident points.
    p = np.array([[0.0, 0.0], [1.2, 0.0], [2.4, 0.0], [2.4, 0.0], [0.0, 1.2], [-1.2, -1.2]])
    for a, b in zip(pairs_within(p, 1.2), brute_force(p, 1.2)):
        assert np.array_equal(a, b)
    for pts in (np.zeros((0, 2)), np.zeros((1, 2))):
        i, j, d = pairs_within(pts, 1.0)
        assert len(i) == len(j) == len(d) == 0
    with pytest.raises(ValueError, match='radius'):
        pairs_within(p, 0.0)
    with pytest.raises(ValueError, match='finite'):
        pairs_within(np.array([[0.0, 0.0], [np.nan, 1.0]]), 1.0)
