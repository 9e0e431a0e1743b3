"""World model: true unicycle poses, noisy position fixes and a range sensor.

One seeded generator drives everything random (initial poses, fix noise, process
noise), always drawn in the same order, so a run is reproducible from its seed:

1. at construction: initial poses (unless the scenario gives them);
2. each step, :meth:`World.fixes`: every robot's fix covariance, then its fix;
3. each step, :meth:`World.apply`: the process noise of eq. (1).
"""
from typing import NamedTuple

import numpy as np

from wasser_agent.neighbors import pairs_within
from wasser_agent.unicycle import wrap_angle
from wasser_sim.scenario import Scenario, initial_separation, noise_scales, obstacle_clearance

#: Smallest fix standard deviation [m]: keeps fix covariances SPD when noise = 0.
MIN_FIX_STD = 1e-4
#: Lattice spacing of dense placements, in units of the Assumption 2 separation.
LATTICE_FACTOR = 1.1


class Fixes(NamedTuple):
    """Position fixes of every robot at one step (what a localization system reports)."""

    z: np.ndarray             # (N, 2) measured positions [m]
    R: np.ndarray             # (N, 2, 2) their covariances [m^2]
    heading: np.ndarray       # (N,) measured headings [rad]
    heading_var: np.ndarray   # (N,) their variances [rad^2]


class Sensing(NamedTuple):
    """Range-sensor output on true positions: robot i detects j iff ||p_i - p_j|| <= R_s.

    One entry per detection, sorted by ``i`` then ``j`` (both orders of a pair).
    """

    i: np.ndarray             # (P,) detecting robot
    j: np.ndarray             # (P,) detected robot
    ranges: np.ndarray        # (P,) true distances [m]
    n: int                    # team size

    @property
    def adjacency(self) -> np.ndarray:
        """(N, N) bool: a_ij = 1 iff robot i detects robot j (zero diagonal)."""
        adj = np.zeros((self.n, self.n), bool)
        adj[self.i, self.j] = True
        return adj

    def detected(self, robot: int):
        """Ids (ascending) and true ranges [m] of the robots ``robot`` detects."""
        lo, hi = np.searchsorted(self.i, (robot, robot + 1))
        return self.j[lo:hi], self.ranges[lo:hi]


def random_initial_poses(s: Scenario, rng: np.random.Generator) -> np.ndarray:
    """Random poses (N, 3) satisfying Assumption 2 with a connected sensing graph.

    Robots are placed one by one at uniform random points, each accepted only if it
    is within 0.9 R_s of a robot already placed (so the sensing graph is connected
    by construction) and at least :func:`initial_separation` from every one (so
    every pair satisfies it); all are inside the arena by the boundary margin and
    clear of every obstacle by :func:`obstacle_clearance` beyond its radius.
    """
    xmin, xmax, ymin, ymax = s.arena
    lo = np.array([xmin + s.boundary_margin, ymin + s.boundary_margin])
    hi = np.array([xmax - s.boundary_margin, ymax - s.boundary_margin])
    sep = initial_separation(s)
    reach = max(sep * 1.01, 0.9 * s.sensing_range)
    obstacles = s.obstacle_array
    keep_out = obstacles[:, 2] + obstacle_clearance(s)

    def clear(p):
        return not len(obstacles) or bool(
            np.all(np.linalg.norm(obstacles[:, :2] - p, axis=1) >= keep_out))

    for _attempt in range(5):
        pts = np.empty((s.n_robots, 2))
        pts[0] = rng.uniform(lo, hi)
        while not clear(pts[0]):
            pts[0] = rng.uniform(lo, hi)
        count = _place(pts, rng, lo, hi, sep, reach, clear, 500 * s.n_robots)
        pts = pts[:count]
        if len(pts) == s.n_robots:
            theta = rng.uniform(-np.pi, np.pi, s.n_robots)
            return np.column_stack([np.asarray(pts), theta])
    return lattice_initial_poses(s, rng)


#: Candidates :func:`_place` draws at a time.
_PLACE_BLOCK = 256


def _place(pts, rng, lo, hi, sep, reach, clear, max_tries) -> int:
    """Fill ``pts[1:]`` by random sequential placement; returns how many are placed.

    Candidate k is ``rng.uniform(lo, hi)``, accepted when its nearest placed robot
    is between ``sep`` and ``reach`` away and it is ``clear`` of the obstacles,
    until every robot is placed or ``max_tries`` candidates were drawn.  The
    candidates are drawn and measured against the robots placed so far a block at
    a time, then decided one by one (each one accepted measured against the rest of
    the block); the generator is left exactly where drawing them one by one leaves it.
    """
    n, count, tries = len(pts), 1, 0
    while count < n and tries < max_tries:
        state = rng.bit_generator.state
        block = rng.uniform(lo, hi, size=(min(_PLACE_BLOCK, max_tries - tries), 2))
        diff = pts[None, :count, :] - block[:, None, :]
        d_min = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]).min(axis=1)
        dist = d_min.tolist()
        used = 0
        for b in range(len(block)):
            if count >= n:
                break
            used = b + 1
            if sep <= dist[b] <= reach and clear(block[b]):
                pts[count] = block[b]
                count += 1
                # The rest of the block measured against the robot just placed.
                new = block[b] - block[b + 1:]
                dist[b + 1:] = np.minimum(d_min[b + 1:], np.sqrt(
                    new[:, 0] * new[:, 0] + new[:, 1] * new[:, 1]), out=d_min[b + 1:]).tolist()
        tries += used
        if used < len(block):
            # Give back the candidates never looked at: the stream goes on as if drawn
            # one by one.
            rng.bit_generator.state = state
            rng.uniform(lo, hi, size=(used, 2))
    return count


def _hex_lattice(s: Scenario) -> np.ndarray:
    """Points of a hexagonal lattice of spacing LATTICE_FACTOR * separation in the arena."""
    xmin, xmax, ymin, ymax = s.arena
    a = LATTICE_FACTOR * initial_separation(s)
    m = s.boundary_margin
    rows = np.arange(ymin + m, ymax - m + 1e-12, a * np.sqrt(3) / 2)
    pts = []
    for r, y in enumerate(rows):
        xs = np.arange(xmin + m + (a / 2 if r % 2 else 0.0), xmax - m + 1e-12, a)
        pts.extend((x, y) for x in xs)
    return np.asarray(pts, float).reshape(-1, 2)


def lattice_capacity(s: Scenario) -> int:
    """How many robots fit in the arena at the Assumption 2 spacing (lattice placement)."""
    return len(_hex_lattice(s))


def lattice_initial_poses(s: Scenario, rng: np.random.Generator) -> np.ndarray:
    """Dense-team placement: the N lattice points nearest a random centre, jittered.

    Used when random placement jams (random sequential placement fills at most
    about half the arena).  Lattice neighbours are LATTICE_FACTOR * separation
    apart and each point moves by at most 0.05 separation, so every pair keeps the
    separation; lattice neighbours are within R_s, so the graph is connected.
    """
    pts = _hex_lattice(s)
    obstacles = s.obstacle_array
    if len(obstacles):
        gap = np.linalg.norm(pts[:, None, :] - obstacles[None, :, :2], axis=-1)
        pts = pts[np.all(gap >= obstacles[:, 2] + obstacle_clearance(s), axis=1)]
    sep = initial_separation(s)
    if len(pts) < s.n_robots or LATTICE_FACTOR * sep > s.sensing_range:
        raise ValueError(f'could not place {s.n_robots} robots {sep:.3f} m apart with a '
                         f'connected sensing graph (R_s = {s.sensing_range} m) in the arena; '
                         'use fewer robots, a larger arena or explicit initial_poses')
    centre = pts[rng.integers(len(pts))]
    order = np.argsort(np.linalg.norm(pts - centre, axis=1), kind='stable')
    chosen = pts[order[:s.n_robots]]
    r = 0.05 * sep * np.sqrt(rng.uniform(0, 1, s.n_robots))
    a = rng.uniform(-np.pi, np.pi, s.n_robots)
    chosen = chosen + np.column_stack([r * np.cos(a), r * np.sin(a)])
    theta = rng.uniform(-np.pi, np.pi, s.n_robots)
    return np.column_stack([chosen, theta])


class World:
    """The true state of the team and the sensors that observe it.

    Parameters
    ----------
    scenario : Scenario
        Team size, arena, noise levels, limits and seed.
    """

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.rng = np.random.default_rng(scenario.seed)
        if scenario.initial_poses is not None:
            self.poses = np.asarray(scenario.initial_poses, float).copy()
            self.poses[:, 2] = wrap_angle(self.poses[:, 2])
        else:
            self.poses = random_initial_poses(scenario, self.rng)
        self.step_index = 0
        # Standard deviations of the process noise of x, y and the heading.
        self._noise_std = np.array([scenario.process_noise, scenario.process_noise,
                                    scenario.process_heading_noise])

    @property
    def n(self) -> int:
        return self.poses.shape[0]

    @property
    def positions(self) -> np.ndarray:
        """True positions (N, 2) [m]."""
        return self.poses[:, :2].copy()

    def fixes(self) -> Fixes:
        """Draw this step's fixes: covariances re-drawn at random (paper Sec. V).

        Each robot's fix covariance is R = Rot(phi) diag(s1^2, s2^2) Rot(phi)^T with
        s1, s2 ~ U[noise_min_ratio * noise, noise] and phi ~ U[0, pi); the fix is the
        true position plus a N(0, R) error.  Headings get N(0, heading_noise^2).

        Uneven localization: robot i's s1, s2 are multiplied by ``noise_scale[i]``;
        with ``noise_axis_ratio`` its ellipse keeps s2 = ratio_i s1 (anisotropic), at
        the fixed angle ``noise_orientation[i]`` when given.  The same numbers are
        drawn in the same order whatever these fields are, so every controller and
        regime of a seed sees the same noise draws.
        """
        s, n = self.scenario, self.n
        top = max(s.noise, MIN_FIX_STD)
        std = self.rng.uniform(max(s.noise_min_ratio * top, MIN_FIX_STD), top, size=(n, 2))
        phi = self.rng.uniform(0.0, np.pi, size=n)
        if s.noise_axis_ratio is not None:
            std[:, 1] = std[:, 0] * np.asarray(s.noise_axis_ratio, float)
        if s.noise_orientation is not None:
            phi = np.asarray(s.noise_orientation, float).copy()
        if s.noise_scale is not None or s.noise_axis_ratio is not None:
            std = np.maximum(std * noise_scales(s)[:, None], MIN_FIX_STD)
        c, si = np.cos(phi), np.sin(phi)
        rot = np.empty((n, 2, 2))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -si, si, c
        scaled = rot * std[:, None, :]                                        # Rot diag(std)
        R = scaled @ np.swapaxes(scaled, -1, -2)
        R = 0.5 * (R + np.swapaxes(R, -1, -2))
        z = self.poses[:, :2] + np.einsum('nij,nj->ni', scaled, self.rng.standard_normal((n, 2)))
        h_std = max(s.heading_noise, 1e-6)
        heading = wrap_angle(self.poses[:, 2] + h_std * self.rng.standard_normal(n))
        return Fixes(z, R, heading, np.full(n, h_std ** 2))

    def sensing(self) -> Sensing:
        """Range sensor on the true positions (grid search: linear in N)."""
        i, j, d = pairs_within(self.poses[:, :2], self.scenario.sensing_range)
        return Sensing(i, j, d, self.n)

    def apply(self, v, omega):
        """Advance one step of eq. (1) with the commands (N,), saturated at the limits.

        Non-finite commands are treated as a stop (a robot's motor controller would
        reject them); the process noise is drawn for every robot either way.
        """
        s, n = self.scenario, self.n
        v = np.asarray(v, float).reshape(n)
        omega = np.asarray(omega, float).reshape(n)
        v = np.where(np.isfinite(v), np.clip(v, -s.v_max, s.v_max), 0.0)
        omega = np.where(np.isfinite(omega), np.clip(omega, -s.omega_max, s.omega_max), 0.0)
        noise = self.rng.standard_normal((n, 3)) * self._noise_std
        old, th = self.poses, self.poses[:, 2]
        self.poses = np.empty((n, 3))
        self.poses[:, 0] = old[:, 0] + v * np.cos(th) * s.dt + noise[:, 0]
        self.poses[:, 1] = old[:, 1] + v * np.sin(th) * s.dt + noise[:, 1]
        self.poses[:, 2] = wrap_angle(th + omega * s.dt + noise[:, 2])
        self.step_index += 1
