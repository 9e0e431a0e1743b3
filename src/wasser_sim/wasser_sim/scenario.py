"""Scenarios: every setting of a run, with a default for each, validated on load.

A scenario file is YAML with any subset of the fields of :class:`Scenario`
(unknown fields are an error, so a typo never silently falls back to a
default).  Example::

    n_robots: 10
    controller: wasserstein     # wasserstein | distance | gps
    task: rendezvous            # rendezvous | formation | target
    noise: 0.05                 # largest fix standard deviation [m]
    obstacles: [[0.0, 0.0, 0.15]]   # x, y, radius [m]
    target: [1.2, 0.6]

Units follow REP 103: metres, seconds, radians.  The arena is the Robotarium's
3.2 m x 2 m, centred on the origin.
"""
import dataclasses
import math
from dataclasses import dataclass, field, fields
from statistics import NormalDist
from typing import List, Optional, Sequence

import numpy as np

from wasser_agent.agent_core import BELIEF_MODES, AgentConfig
from wasser_agent.laws import CONTROLLERS, LAWS, TASKS, assign_circle_slots
from wasser_agent.safety import kappa_eps
from wasser_agent.unicycle import MAPPINGS

#: Largest team a scenario describes (the reference runner is benchmarked to N = 1000).
MAX_ROBOTS = 2000


class ScenarioError(ValueError):
    """A scenario field is missing, of the wrong type or out of range."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f'scenario field {field_name!r}: {message}')
        self.field = field_name


@dataclass(frozen=True)
class Scenario:
    """All settings of a run.  Every field has a default.

    Attributes are grouped as team, timing, task, localization noise, sensing
    and safety, control gains and robot limits; see each comment for units.
    """

    # team
    n_robots: int = 10                  # N
    seed: int = 0                       # seeds the world's one random generator
    arena: Sequence[float] = (-1.6, 1.6, -1.0, 1.0)   # xmin, xmax, ymin, ymax [m]
    frame: str = 'map'                  # world frame of every fix, belief and pose (REP 105)
    initial_poses: Optional[List[List[float]]] = None  # [[x, y, theta], ...]; None: random
    # timing
    dt: float = 0.033                   # step [s]
    steps: int = 600
    # task
    controller: str = 'wasserstein'     # wasserstein | distance | gps
    task: str = 'rendezvous'            # rendezvous | formation | target
    belief: str = 'ekf'                 # ekf: filtered beliefs; raw: the fix itself (paper)
    law: str = 'spacing'                # spacing: weights vanish at the safe spacing; paper
    formation_radius: float = 0.5       # circle formation radius [m]
    formation_centre: Optional[Sequence[float]] = None   # pinned circle centre [m]; None: free
    # circle slot of each robot (a permutation of 0..N-1); None: each robot gets the slot
    # in its own direction (assign_circle_slots on the initial poses; run by the runners)
    formation_slots: Optional[List[int]] = None
    target: Optional[Sequence[float]] = None   # common target [m]; default (1.2, 0.6)
    obstacles: List[List[float]] = field(default_factory=list)  # [[x, y, r], ...] [m]
    # localization noise (fixes); covariance re-drawn each step (paper Sec. V)
    noise: float = 0.05                 # largest fix standard deviation [m]
    noise_min_ratio: float = 0.2        # smallest std as a fraction of `noise`
    heading_noise: float = 0.02         # heading fix standard deviation [rad]
    process_noise: float = 0.001        # position process noise std per step [m]
    process_heading_noise: float = 0.005  # heading process noise std per step [rad]
    # uneven localization (docs/uncertainty_law.md): one entry per robot; None: even
    noise_scale: Optional[List[float]] = None       # multiplier of robot i's fix std (> 0)
    noise_axis_ratio: Optional[List[float]] = None  # minor/major fix std in (0, 1]; None: random
    noise_orientation: Optional[List[float]] = None  # major axis angle [rad]; None: random
    c_min: float = 1e-6                 # Assumption 1 eigenvalue bounds [m^2]
    c_max: float = 0.01
    # input plausibility gates (docs/safety.md, "Input plausibility gates")
    gate_false_alarm: float = 1e-6      # false-alarm probability per chi-square test (0: off)
    gate_reset_after: int = 10          # EKF re-initialised after this many innovation rejects
    arena_gate_margin: float = 1.0      # fixes farther outside the arena are refused [m]
    covariance_gate_factor: float = 1e3   # eigenvalues beyond [c_min/f, f c_max] refused
    range_noise: float = 0.0            # range-sensor std the range gate allows (sim: exact) [m]
    # sensing and safety
    sensing_range: float = 1.2          # R_s [m]
    d_th: float = 0.15                  # threshold distance of eqs. (3), (6), (7) [m]
    eps: float = 0.05                   # chance-constraint level of eq. (7)
    safety_buffer: float = -1.0         # margin added to d_th in the CBF [m]; < 0: derived
    barrier_sigmas: float = 3.0         # belief-jitter std devs the derived buffer absorbs
    spacing_slack: float = 0.0          # 'spacing' law rest length beyond the CBF margin [m]
    cbf_gain: float = 4.0               # alpha(h) = cbf_gain * h [1/s]
    connectivity: bool = True           # enforce connectivity preservation
    connectivity_margin: float = 0.05   # keep ||m_i - m_j|| <= R_s - margin [m]
    boundary_margin: float = 0.1        # keep means this far inside the arena [m]
    obstacle_d_th: float = 0.08         # clearance to obstacle surfaces [m]
    safety: bool = True                 # the CBF-QP filter on/off (off: for comparisons)
    clip_speed: bool = True             # clip v so the unicycle's motion meets the CBF rows
    collision_distance: float = 0.11    # true distance counted as a collision [m]
    # control gains
    k_consensus: float = 1.0            # gain on the consensus / formation sum (paper law)
    k_spacing: float = 2.0              # spring gain of the 'spacing' law [1/s]
    k_target: float = 1.0               # target attraction gain [1/s]
    target_speed_cap: float = 0.1       # cap on the target attraction [m/s]
    weight_floor: float = 1e-3          # denominator floor of 1/(W2 - d_th) [m]
    k_omega: float = 20.0               # Remark 2 heading gain [rad/m]
    unicycle_mapping: str = 'lookahead'  # lookahead: control a point ahead; remark2: paper
    lookahead: float = 0.01             # look-ahead distance l of the controlled point [m]
    # robot limits (Robotarium GRITSbot)
    v_max: float = 0.2                  # [m/s]
    omega_max: float = 3.6              # [rad/s]

    def __post_init__(self):
        _validate(self)

    @property
    def target_point(self) -> np.ndarray:
        """Target position [m] (the default when none is set)."""
        return np.asarray(self.target if self.target is not None else (1.2, 0.6), float)

    @property
    def obstacle_array(self) -> np.ndarray:
        """Obstacles as an (K, 3) array of x, y, radius [m]."""
        return np.asarray(self.obstacles, float).reshape(-1, 3)

    def replace(self, **changes) -> 'Scenario':
        """Return a copy with ``changes`` applied (and validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-data form, suitable for YAML and for storing in a bag."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out


def _validate(s: Scenario):
    def need(name, ok, message):
        if not ok:
            raise ScenarioError(name, message)

    for f in fields(s):
        value = getattr(s, f.name)
        if f.type in (float, 'float'):
            need(f.name, isinstance(value, (int, float)) and not isinstance(value, bool)
                 and math.isfinite(value), f'must be a finite number, not {value!r}')
        elif f.type in (int, 'int'):
            need(f.name, isinstance(value, int) and not isinstance(value, bool),
                 f'must be an integer, not {value!r}')
        elif f.type in (bool, 'bool'):
            need(f.name, isinstance(value, bool), f'must be true or false, not {value!r}')
    need('n_robots', 1 <= s.n_robots <= MAX_ROBOTS,
         f'must be in [1, {MAX_ROBOTS}], not {s.n_robots}')
    need('seed', s.seed >= 0, 'must be >= 0')
    need('steps', s.steps >= 1, 'must be >= 1')
    need('controller', s.controller in CONTROLLERS,
         f'must be one of {", ".join(CONTROLLERS)}, not {s.controller!r}')
    need('task', s.task in TASKS, f'must be one of {", ".join(TASKS)}, not {s.task!r}')
    need('law', s.law in LAWS, f'must be one of {", ".join(LAWS)}, not {s.law!r}')
    need('unicycle_mapping', s.unicycle_mapping in MAPPINGS,
         f'must be one of {", ".join(MAPPINGS)}, not {s.unicycle_mapping!r}')
    need('cbf_gain', s.cbf_gain * s.dt <= 1.0,
         f'cbf_gain * dt must be <= 1 (discrete-time CBF), not {s.cbf_gain * s.dt:.3g}')
    need('frame', isinstance(s.frame, str) and s.frame.strip() == s.frame and s.frame != ''
         and not s.frame.startswith('/') and ' ' not in s.frame,
         f"must be a frame id such as 'map' (non-empty, no spaces, no leading '/'), "
         f'not {s.frame!r}')
    need('belief', s.belief in BELIEF_MODES,
         f'must be one of {", ".join(BELIEF_MODES)}, not {s.belief!r}')
    arena = list(s.arena) if isinstance(s.arena, (list, tuple)) else None
    need('arena', arena is not None and len(arena) == 4
         and all(isinstance(a, (int, float)) for a in arena)
         and arena[0] < arena[1] and arena[2] < arena[3],
         f'must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax, not {s.arena!r}')
    for name in ('dt', 'sensing_range', 'd_th', 'cbf_gain', 'v_max', 'omega_max', 'k_omega',
                 'lookahead', 'c_max', 'c_min', 'weight_floor', 'collision_distance'):
        need(name, getattr(s, name) > 0, f'must be > 0, not {getattr(s, name)}')
    for name in ('noise', 'heading_noise', 'process_noise', 'process_heading_noise',
                 'connectivity_margin', 'boundary_margin', 'barrier_sigmas', 'spacing_slack',
                 'obstacle_d_th',
                 'k_consensus', 'k_spacing', 'k_target', 'target_speed_cap', 'formation_radius'):
        need(name, getattr(s, name) >= 0, f'must be >= 0, not {getattr(s, name)}')
    need('noise_min_ratio', 0 < s.noise_min_ratio <= 1, 'must be in (0, 1]')
    need('c_max', s.c_min <= s.c_max, f'must be >= c_min ({s.c_min})')
    need('gate_false_alarm', 0 <= s.gate_false_alarm < 1, 'must be in [0, 1)')
    need('gate_reset_after', s.gate_reset_after >= 1, 'must be >= 1')
    need('range_noise', s.range_noise >= 0, 'must be >= 0')
    need('arena_gate_margin', s.arena_gate_margin >= 0, 'must be >= 0')
    need('covariance_gate_factor', s.covariance_gate_factor >= 1, 'must be >= 1')
    _validate_uneven_noise(s, need)
    top = largest_fix_std(s)
    need('covariance_gate_factor', top ** 2 <= s.covariance_gate_factor * s.c_max,
         f'factor * c_max must be >= (noise * max noise_scale)^2 = {top ** 2:.3g} m^2, or '
         'every fix this noise draws may be refused')
    if s.gate_false_alarm > 0:
        # An honest fix leaves the arena by the margin with probability <= gate_false_alarm.
        z = NormalDist().inv_cdf(1.0 - s.gate_false_alarm)
        need('arena_gate_margin', s.arena_gate_margin >= z * top,
             f'must be >= {z:.2f} noise * max noise_scale = {z * top:.3f} m (honest fixes '
             f'would be refused more often than gate_false_alarm), not {s.arena_gate_margin}')
    need('eps', 0 < s.eps < 0.5, f'must be in (0, 0.5), not {s.eps}')
    need('sensing_range', s.sensing_range > s.d_th + s.connectivity_margin,
         'must exceed d_th + connectivity_margin')
    need('obstacles', isinstance(s.obstacles, (list, tuple))
         and all(isinstance(o, (list, tuple)) and len(o) == 3 and o[2] > 0
                 for o in s.obstacles), 'must be a list of [x, y, radius > 0]')
    if s.target is not None:
        need('target', isinstance(s.target, (list, tuple)) and len(s.target) == 2,
             'must be [x, y]')
    if s.formation_centre is not None:
        c = s.formation_centre
        need('formation_centre', isinstance(c, (list, tuple)) and len(c) == 2
             and all(isinstance(v, (int, float)) and math.isfinite(v) for v in c),
             f'must be [x, y] or null, not {c!r}')
        if arena is not None and len(arena) == 4:
            fits = (arena[0] + s.boundary_margin <= c[0] - s.formation_radius
                    and c[0] + s.formation_radius <= arena[1] - s.boundary_margin
                    and arena[2] + s.boundary_margin <= c[1] - s.formation_radius
                    and c[1] + s.formation_radius <= arena[3] - s.boundary_margin)
            need('formation_centre', fits,
                 f'the circle of radius {s.formation_radius} m about {list(c)} leaves the '
                 f'arena {list(arena)} (less its boundary_margin {s.boundary_margin} m)')
    if s.formation_slots is not None:
        slots = s.formation_slots
        need('formation_slots', isinstance(slots, (list, tuple))
             and all(isinstance(k, int) and not isinstance(k, bool) for k in slots)
             and sorted(slots) == list(range(s.n_robots)),
             f'must be a permutation of 0..{s.n_robots - 1} (one slot per robot) or null, '
             f'not {slots!r}')
    if s.initial_poses is not None:
        poses = s.initial_poses
        need('initial_poses', isinstance(poses, (list, tuple)) and len(poses) == s.n_robots
             and all(isinstance(p, (list, tuple)) and len(p) == 3 for p in poses),
             f'must be a list of n_robots ({s.n_robots}) [x, y, theta] triples')
        xy = np.asarray(poses, float)[:, :2]
        need('initial_poses', np.all(np.isfinite(xy)), 'must be finite')
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(s.n_robots) * 1e9
        need('initial_poses', d.min() >= initial_separation(s),
             f'robots closer than d_eff + margin = {initial_separation(s):.3f} m violate '
             f'Assumption 2 (closest pair {d.min():.3f} m apart)')
    # A team that cannot fit in the arena at the Assumption 2 spacing is rejected early.
    from wasser_sim.world import lattice_capacity
    capacity = lattice_capacity(s)
    need('n_robots', s.n_robots <= capacity,
         f'{s.n_robots} robots do not fit in the arena at the Assumption 2 spacing of '
         f'{initial_separation(s):.3f} m (at most {capacity} at this noise, d_th and eps)')


def _validate_uneven_noise(s: Scenario, need):
    """The per-robot localization fields: None, or one finite number per robot."""
    for name, ok, what in (
            ('noise_scale', lambda v: v > 0, 'numbers > 0'),
            ('noise_axis_ratio', lambda v: 0 < v <= 1, 'numbers in (0, 1]'),
            ('noise_orientation', lambda v: True, 'finite angles [rad]')):
        values = getattr(s, name)
        if values is None:
            continue
        need(name, isinstance(values, (list, tuple)) and len(values) == s.n_robots
             and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                     and math.isfinite(v) and ok(v) for v in values),
             f'must be null or a list of n_robots ({s.n_robots}) {what}, not {values!r}')
    need('noise_orientation', s.noise_orientation is None or s.noise_axis_ratio is not None,
         'needs noise_axis_ratio (an orientation of a random ellipse means nothing)')


def noise_scales(s: Scenario) -> np.ndarray:
    """Per-robot multipliers (N,) of the fix standard deviation (all 1 when unset)."""
    if s.noise_scale is None:
        return np.ones(s.n_robots)
    return np.asarray(s.noise_scale, float)


def largest_fix_std(s: Scenario) -> float:
    """Largest standard deviation [m] of any robot's fix: ``noise`` times its largest scale."""
    return s.noise * float(noise_scales(s).max())


def initial_separation(s: Scenario) -> float:
    """Smallest initial pair distance [m]: Assumption 2, d_eff (8) plus a 0.05 m margin.

    At step 0 a belief is at most as uncertain as the first fix, whose standard
    deviation is at most ``noise`` times the robot's ``noise_scale``, so
    lambda_max(C_i + C_j) <= 2 (noise max_i scale_i)^2.
    """
    return s.d_th + kappa_eps(s.eps) * math.sqrt(2.0) * largest_fix_std(s) + 0.05


def obstacle_clearance(s: Scenario) -> float:
    """Smallest initial distance [m] from an obstacle's surface, as Assumption 2 for robots.

    The filter's obstacle margin at step 0 is at most ``obstacle_d_th + kappa_eps noise``
    (noise times the largest ``noise_scale``; plus the look-ahead), so a robot placed this
    far out starts inside the safe set.
    """
    return s.obstacle_d_th + kappa_eps(s.eps) * largest_fix_std(s) + s.lookahead + 0.05


def load_scenario(path: Optional[str] = None, **overrides) -> Scenario:
    """Load a YAML scenario (or the defaults when ``path`` is None) and apply overrides.

    Raises
    ------
    ScenarioError
        Naming the offending field, for unknown fields, wrong types and bad values.
    """
    import yaml

    data = {}
    if path is not None:
        try:
            with open(path) as handle:
                loaded = yaml.safe_load(handle)
        except yaml.YAMLError as exc:
            detail = ' '.join(str(exc).split())
            raise ScenarioError('<file>', f'{path} is not valid YAML: {detail}') from None
        except OSError as exc:
            raise ScenarioError('<file>', f'cannot read {path}: {exc.strerror}') from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ScenarioError('<file>', f'{path} must hold a mapping of fields')
        data.update(loaded)
    data.update({k: v for k, v in overrides.items() if v is not None})
    return scenario_from_dict(data)


def scenario_from_dict(data: dict) -> Scenario:
    """Build a validated Scenario from plain data (YAML), naming any bad field."""
    if not isinstance(data, dict):
        raise ScenarioError('<file>', 'a scenario must be a mapping of fields')
    data = dict(data)
    known = {f.name: f for f in fields(Scenario)}
    for key in data:
        if key not in known:
            raise ScenarioError(key, f'unknown field (known: {", ".join(sorted(known))})')
    for key, value in list(data.items()):
        # YAML writes 1.0 as 1: accept integers where a float is expected.
        if known[key].type in (float, 'float') and isinstance(value, int) \
                and not isinstance(value, bool):
            data[key] = float(value)
        if key == 'arena' and isinstance(value, list):
            data[key] = tuple(value)
    return Scenario(**data)


def agent_config(s: Scenario) -> AgentConfig:
    """The agents' configuration for a scenario (every field of the same name)."""
    values = {name: getattr(s, name) for name in AgentConfig.field_names()
              if name not in ('target', 'max_neighbors')}
    values['target'] = tuple(s.target_point)
    # Every neighbour gets its rows: rows that cannot bind are dropped before the
    # exact solve, and a dropped connectivity row can split the team.
    values['max_neighbors'] = max(1, s.n_robots - 1)
    values['arena'] = tuple(s.arena)
    values['formation_centre'] = tuple(s.formation_centre or ())
    values['formation_slots'] = tuple(s.formation_slots or ())
    return AgentConfig(**values)


def with_formation_slots(s: Scenario, positions) -> Scenario:
    """``s`` with its formation slots resolved from the robots' initial ``positions``.

    A formation scenario without ``formation_slots`` gives each robot the circle slot
    in its own direction from the circle's centre (``formation_centre``, else the
    centroid of ``positions``: :func:`wasser_agent.laws.assign_circle_slots`).  Every
    runner calls this once, before its agents start, so the agents, the bag and the
    score all see the same slots.  Other scenarios are returned as they are.
    """
    if s.task != 'formation' or s.formation_slots is not None:
        return s
    slots = assign_circle_slots(np.asarray(positions, float)[:, :2], s.formation_radius,
                                s.formation_centre)
    return dataclasses.replace(s, formation_slots=list(slots))
