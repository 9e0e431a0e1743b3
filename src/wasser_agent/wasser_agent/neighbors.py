"""Pairs of points within a radius, in time linear in the number of points.

The range sensor and the team kernel need every pair of robots within the
sensing range R_s.  Comparing all pairs costs N^2 (a million distances per step
at N = 1000); binning the points into a uniform grid of cells of side R_s and
comparing each point only with the points of its own and the eight surrounding
cells costs N times the number of robots within about 2 R_s, which the robots'
spacing bounds (Assumption 2).

Pure numpy, no ROS.
"""
import numpy as np

#: Up to this many points every pair is compared (the grid's fixed cost is larger).
_DENSE_UP_TO = 128


def pairs_within(points, radius: float):
    """Ordered pairs ``(i, j)``, ``i != j``, with ``||p_i - p_j|| <= radius``.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Positions [m].
    radius : float
        Range [m], > 0.

    Returns
    -------
    i, j : numpy.ndarray of int, shape (P,)
        Both orders of every pair, sorted by ``i`` then ``j``.
    dist : numpy.ndarray, shape (P,)
        ``||p_i - p_j||`` [m], as :func:`numpy.linalg.norm` computes it.
    """
    p = np.asarray(points, float).reshape(-1, 2)
    n = len(p)
    if not radius > 0.0:
        raise ValueError(f'radius must be > 0, not {radius!r}')
    empty = np.zeros(0, np.intp)
    if n < 2 or not np.isfinite(p).all():
        if n >= 2:
            raise ValueError('points must be finite')
        return empty, empty, np.zeros(0)
    if n <= _DENSE_UP_TO:
        # A small team: comparing every pair is fewer numpy calls than the grid.
        diff = p[:, None, :] - p[None, :, :]
        dist = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])
        near = dist <= radius
        near.flat[::n + 1] = False                 # the diagonal
        flat = np.flatnonzero(near)
        i, j = np.divmod(flat, n)
        return i, j, dist.take(flat)
    cell = np.floor((p - p.min(axis=0)) / radius).astype(np.int64)
    width = int(cell[:, 1].max()) + 3            # keys of row-neighbours never collide
    key = (cell[:, 0] + 1) * width + (cell[:, 1] + 1)
    order = np.argsort(key, kind='stable')
    sorted_key = key[order]
    first_i, first_j = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            target = key + dx * width + dy
            lo = np.searchsorted(sorted_key, target, 'left')
            hi = np.searchsorted(sorted_key, target, 'right')
            count = hi - lo
            total = int(count.sum())
            if not total:
                continue
            owner = np.repeat(np.arange(n), count)
            start = np.repeat(lo - np.concatenate(([0], np.cumsum(count)[:-1])), count)
            first_i.append(owner)
            first_j.append(order[start + np.arange(total)])
    i = np.concatenate(first_i)
    j = np.concatenate(first_j)
    keep = i != j
    i, j = i[keep], j[keep]
    # sqrt(dx^2 + dy^2), as numpy.linalg.norm of p_i - p_j: one number for both orders.
    diff = p[i] - p[j]
    dist = np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1])
    keep = dist <= radius
    i, j, dist = i[keep], j[keep], dist[keep]
    sort = np.lexsort((j, i))
    return i[sort], j[sort], dist[sort]
