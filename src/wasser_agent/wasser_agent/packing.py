"""How tightly a team can pack: the hexagonal packing radius at a given spacing.

The one home of the spacing geometry: the target law stops its pull inside this
radius and the evaluation judges a rendezvous by it.
"""
import functools
import math

import numpy as np

__all__ = ['hex_packing_radius']


@functools.lru_cache(maxsize=256)
def _unit_radius(n: int) -> float:
    """Packing radius of ``n`` points of the unit-spacing triangular lattice."""
    if n <= 1:
        return 0.0
    k = int(math.ceil(math.sqrt(n))) + 2
    i, j = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1))
    pts = np.column_stack((i.ravel() + 0.5 * j.ravel(), j.ravel() * math.sqrt(3.0) / 2.0))
    # Candidate centres: a lattice point, an edge midpoint, a triangle centroid.
    centres = ((0.0, 0.0), (0.5, 0.0), (0.5, math.sqrt(3.0) / 6.0))
    best = math.inf
    for c in centres:
        d = np.sort(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]))
        best = min(best, float(d[n - 1]))
    return best


def hex_packing_radius(n: int, spacing: float) -> float:
    """Radius [m] of the smallest disc, about the best of three lattice centres, holding ``n``
    points of a triangular (hexagonal) lattice of pair distance ``spacing`` [m].

    The n-th smallest distance of the lattice points to a lattice point, an edge
    midpoint or a triangle centroid, whichever is least: 0 for n = 1,
    ``spacing / 2`` for 2, ``spacing / sqrt(3)`` for 3, ``spacing`` for 7; for
    large n about ``spacing * sqrt(n sqrt(3) / (2 pi))`` (the lattice's density).
    """
    n = int(n)
    if n < 1:
        raise ValueError(f'n must be >= 1, got {n}')
    return float(spacing) * _unit_radius(n)
