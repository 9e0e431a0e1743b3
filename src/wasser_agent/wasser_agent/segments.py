"""Per-robot reductions over a team's edge list, independent of how robots are batched.

The team kernel stores what robot ``i`` knows about its neighbours as *edges*:
flat arrays whose entry ``e`` belongs to robot ``owner[e]``, sorted by owner.
A robot's results must not depend on which other robots share its batch (the
agent node steps a set of one, the reference runner the whole team, and a
lockstep ROS run must equal the reference run), so every reduction here visits
a robot's edges sequentially in edge order: :func:`numpy.bincount` accumulates
its weights in input order, and padding never enters a sum.

Pure numpy, no ROS.
"""
import numpy as np


def segment_sum(values, owner, n: int) -> np.ndarray:
    """Sum of ``values`` over each robot's edges, in edge order.

    Parameters
    ----------
    values : array_like, shape (E,) or (E, k)
        One value (or row of values) per edge.
    owner : array_like of int, shape (E,)
        Robot of each edge, in ``[0, n)``.
    n : int
        Number of robots.

    Returns
    -------
    numpy.ndarray, shape (n,) or (n, k)
        Zero for a robot without edges.
    """
    values = np.asarray(values, float)
    owner = np.asarray(owner, np.intp)
    if values.ndim == 1:
        return np.bincount(owner, weights=values, minlength=n)
    out = np.empty((n,) + values.shape[1:])
    flat = values.reshape(len(values), -1)
    for c in range(flat.shape[1]):
        out.reshape(n, -1)[:, c] = np.bincount(owner, weights=flat[:, c], minlength=n)
    return out


def segment_count(owner, n: int) -> np.ndarray:
    """Number of edges of each robot, shape (n,)."""
    return np.bincount(np.asarray(owner, np.intp), minlength=n)


def segment_any(mask, owner, n: int) -> np.ndarray:
    """Whether any of a robot's edges has ``mask`` set, shape (n,)."""
    mask = np.asarray(mask, bool)
    return np.bincount(np.asarray(owner, np.intp)[mask], minlength=n) > 0


def segment_min(values, owner, n: int, empty: float = np.inf) -> np.ndarray:
    """Smallest value over each robot's edges (``empty`` for a robot without edges)."""
    out = np.full(n, empty, float)
    np.minimum.at(out, np.asarray(owner, np.intp), np.asarray(values, float))
    return out


def segment_max(values, owner, n: int, empty: float = -np.inf) -> np.ndarray:
    """Largest value over each robot's edges (``empty`` for a robot without edges)."""
    out = np.full(n, empty, float)
    np.maximum.at(out, np.asarray(owner, np.intp), np.asarray(values, float))
    return out


def segment_starts(owner, n: int) -> np.ndarray:
    """Offsets (n + 1,): robot ``i``'s edges are ``starts[i]:starts[i + 1]`` (owner sorted)."""
    return np.concatenate(([0], np.cumsum(segment_count(owner, n))))


def rank_in_segment(owner, n: int) -> np.ndarray:
    """Position (E,) of each edge within its robot's edges: 0, 1, ... (owner sorted)."""
    owner = np.asarray(owner, np.intp)
    return np.arange(len(owner)) - segment_starts(owner, n)[owner]


def pad_segments(values, owner, n: int, width: int, fill) -> np.ndarray:
    """Scatter edge values into a padded (n, width, ...) array, ``fill`` elsewhere.

    Each robot's edges keep their order in the first slots of its row; ``width``
    must be at least the largest segment.
    """
    values = np.asarray(values)
    owner = np.asarray(owner, np.intp)
    out = np.full((n, width) + values.shape[1:], fill, dtype=np.result_type(values, fill))
    out[owner, rank_in_segment(owner, n)] = values
    return out
