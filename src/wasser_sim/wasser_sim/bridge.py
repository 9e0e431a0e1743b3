"""Real-robot bridge, the pure part: robots file, command limits, watchdog, detections.

The bridge node (:mod:`wasser_sim.bridge_node`) takes the simulator's place on
hardware.  Everything it decides lives here, without rclpy, so that it can be
tested alone:

- :func:`load_robots_file` reads the YAML that maps robot ids to real topics
  (see ``config/robots.example.yaml``) and names the field of any error;
- :func:`limit_command` enforces the velocity limits on an agent's command;
- :class:`Watchdog` and :class:`CommandGate` decide, per robot, whether the
  agent's command goes through or the robot is commanded zero (watchdog
  timeout, emergency stop, not running);
- :func:`planar_fix` turns a 3-D localization (pose and 6x6 covariance) into the
  planar fix the agents expect; :func:`detections_from_positions` computes the
  range sensor's output from the localized positions;
- :func:`bridge_scenario` makes a scenario agree with the robots file.

Units follow REP 103: metres, seconds, radians.
"""
import math
from dataclasses import dataclass
from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np

#: Localization message kinds, by the name used in the robots file.
LOCALIZATION_TYPES = {
    'odometry': 'nav_msgs/msg/Odometry',
    'pose_with_covariance': 'geometry_msgs/msg/PoseWithCovarianceStamped',
}
#: Command message kinds, by the name used in the robots file.
COMMAND_TYPES = {
    'twist': 'geometry_msgs/msg/Twist',
    'twist_stamped': 'geometry_msgs/msg/TwistStamped',
}
#: Variance reported for the pose dimensions a planar fix does not measure [m^2, rad^2].
UNMEASURED_VARIANCE = 1e6

#: Per-robot topics of a run under /robot_<i>, the bridge's and the agent's.
_AGENT_TOPICS = ('fix', 'detections', 'ground_truth', 'belief', 'cmd_vel', 'safety_status')
_GLOBAL_REQUIRED = ('sensing_range', 'v_max', 'omega_max', 'watchdog_timeout', 'rate', 'frame')
_GLOBAL_OPTIONAL = {
    'localization_timeout': 1.0,
    'detections_timeout': 0.5,
    'estop_topic': '/wasser/estop',
    'min_position_std': 0.005,
    'min_heading_std': 0.01,
}
_ROBOT_REQUIRED = ('localization_topic', 'localization_type', 'command_topic', 'command_type')
_ROBOT_OPTIONAL = {
    'detections_topic': None,
    'ground_truth_topic': None,
    'ground_truth_type': 'odometry',
    'command_frame': 'base_link',
    'noise_scale': 1.0,
    'noise_axis_ratio': 1.0,
    'noise_orientation': 0.0,
}


class BridgeConfigError(ValueError):
    """A field of the robots file is missing, of the wrong type or out of range."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f'robots file field {field_name!r}: {message}')
        self.field = field_name


@dataclass(frozen=True)
class RobotSpec:
    """Where one robot's data lives on the real system."""

    robot_id: int
    localization_topic: str       # robot_localization, AMCL, mocap ...
    localization_type: str        # a key of LOCALIZATION_TYPES
    command_topic: str            # the base's velocity command
    command_type: str             # a key of COMMAND_TYPES
    detections_topic: Optional[str] = None    # external wasser_msgs/Detections; None: computed
    ground_truth_topic: Optional[str] = None  # true pose (mocap); None: the localization
    ground_truth_type: str = 'odometry'       # a key of LOCALIZATION_TYPES
    command_frame: str = 'base_link'          # frame_id of TwistStamped commands
    # uneven localization: this robot's covariance floor is min_position_std times
    # noise_scale along its major axis, noise_axis_ratio times that along the minor one
    noise_scale: float = 1.0                  # multiplier of min_position_std (> 0)
    noise_axis_ratio: float = 1.0             # minor / major floor std, in (0, 1]
    noise_orientation: float = 0.0            # major axis angle in the map frame [rad]


@dataclass(frozen=True)
class BridgeConfig:
    """A team of real robots and the bridge's limits (see ``robots.example.yaml``)."""

    robots: Tuple[RobotSpec, ...]
    sensing_range: float              # R_s of the computed detections [m]
    v_max: float                      # linear speed limit [m/s]
    omega_max: float                  # angular speed limit [rad/s]
    watchdog_timeout: float           # an agent silent this long gets its robot stopped [s]
    rate: float                       # fixes, detections and /clock per second [Hz]
    frame: str                        # common world frame of every localization ('' any)
    localization_timeout: float = 1.0     # an older localization is not sent as a fix [s]
    detections_timeout: float = 0.5       # older on-board detections give way to computed [s]
    estop_topic: str = '/wasser/estop'    # std_msgs/Bool, true = stop until false
    min_position_std: float = 0.005       # floor of the reported position std [m]
    min_heading_std: float = 0.01         # floor of the reported heading std [rad]

    @property
    def n_robots(self) -> int:
        return len(self.robots)

    @property
    def dt(self) -> float:
        """The bridge's step [s]."""
        return 1.0 / self.rate


# -- robots file -------------------------------------------------------------------


def load_robots_file(path) -> BridgeConfig:
    """Read and validate a robots file.

    Raises
    ------
    BridgeConfigError
        Naming the offending field (``robots.2.command_topic``) for unknown
        fields, missing ones, wrong types and bad values.
    """
    import yaml

    try:
        with open(path) as handle:
            data = yaml.safe_load(handle)
    except yaml.YAMLError as exc:
        raise BridgeConfigError('<file>', f'{path} is not valid YAML: {exc}') from None
    except OSError as exc:
        raise BridgeConfigError('<file>', f'cannot read {path}: {exc.strerror}') from None
    return bridge_config_from_dict(data)


def bridge_config_from_dict(data) -> BridgeConfig:
    """Build a validated :class:`BridgeConfig` from plain data (the parsed YAML)."""
    if not isinstance(data, dict):
        raise BridgeConfigError('<file>', 'a robots file must be a mapping with a robots entry')
    known = ('robots',) + _GLOBAL_REQUIRED + tuple(_GLOBAL_OPTIONAL)
    for key in data:
        if key not in known:
            raise BridgeConfigError(str(key), f'unknown field (known: {", ".join(sorted(known))})')
    values = {}
    for key in _GLOBAL_REQUIRED:
        if key not in data:
            raise BridgeConfigError(key, 'missing (required)')
    for key in _GLOBAL_REQUIRED + tuple(_GLOBAL_OPTIONAL):
        value = data.get(key, _GLOBAL_OPTIONAL.get(key))
        if key in ('frame', 'estop_topic'):
            if not isinstance(value, str):
                raise BridgeConfigError(key, f'must be a string, not {value!r}')
        else:
            value = _positive(key, value)
        values[key] = value
    if values['estop_topic'] and not values['estop_topic'].startswith('/'):
        raise BridgeConfigError('estop_topic', 'must be an absolute topic name (start with /)')
    if values['watchdog_timeout'] < 2.0 / values['rate']:
        raise BridgeConfigError(
            'watchdog_timeout', f'must be at least two periods of rate ({2.0 / values["rate"]:.3f}'
            f' s): the agents command once per period, so a shorter one trips between commands')
    robots = _robots(data.get('robots'))
    _check_topic_clashes(robots, values['estop_topic'])
    return BridgeConfig(robots=robots, **values)


def _positive(key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value <= 0:
        raise BridgeConfigError(key, f'must be a finite number > 0, not {value!r}')
    return float(value)


def _topic(key: str, value) -> str:
    if not isinstance(value, str) or not value.startswith('/') or value.endswith('/') \
            or any(c.isspace() for c in value):
        raise BridgeConfigError(key, f'must be an absolute topic name such as /tb3_0/odom, '
                                     f'not {value!r}')
    return value


def _kind(key: str, value, kinds) -> str:
    """A message kind by its short name or full ROS type (nav_msgs/msg/Odometry)."""
    if isinstance(value, str):
        for name, full in kinds.items():
            if value in (name, full, full.replace('/msg/', '/')):
                return name
    choices = ', '.join(f'{n} ({t})' for n, t in kinds.items())
    raise BridgeConfigError(key, f'must be one of {choices}, not {value!r}')


def _robots(entries) -> Tuple[RobotSpec, ...]:
    if not isinstance(entries, dict) or not entries:
        raise BridgeConfigError('robots', 'missing or empty: give a mapping of robot id '
                                          '(0, 1, ...) to its topics')
    for rid in entries:
        if isinstance(rid, bool) or not isinstance(rid, int):
            raise BridgeConfigError(f'robots.{rid}', 'robot ids must be integers 0 .. N-1')
    ids = sorted(entries)
    if ids != list(range(len(ids))):
        raise BridgeConfigError('robots', f'robot ids must be 0 .. {len(ids) - 1} without gaps '
                                          f'(the agents are robot_0 .. robot_<N-1>), not {ids}')
    specs = []
    known = _ROBOT_REQUIRED + tuple(_ROBOT_OPTIONAL)
    for rid in ids:
        entry = entries[rid]
        where = f'robots.{rid}'
        if not isinstance(entry, dict):
            raise BridgeConfigError(where, 'must be a mapping of localization_topic, '
                                           'localization_type, command_topic, command_type')
        for key in entry:
            if key not in known:
                raise BridgeConfigError(f'{where}.{key}',
                                        f'unknown field (known: {", ".join(sorted(known))})')
        for key in _ROBOT_REQUIRED:
            if key not in entry:
                raise BridgeConfigError(f'{where}.{key}', 'missing (required)')
        v = {**_ROBOT_OPTIONAL, **entry}
        for key in ('localization_topic', 'command_topic'):
            _topic(f'{where}.{key}', v[key])
        for key in ('detections_topic', 'ground_truth_topic'):
            if v[key] is not None:
                _topic(f'{where}.{key}', v[key])
        if not isinstance(v['command_frame'], str):
            raise BridgeConfigError(f'{where}.command_frame', 'must be a string')
        _positive(f'{where}.noise_scale', v['noise_scale'])
        ratio = _positive(f'{where}.noise_axis_ratio', v['noise_axis_ratio'])
        if ratio > 1.0:
            raise BridgeConfigError(f'{where}.noise_axis_ratio',
                                    f'must be in (0, 1] (minor over major axis), not {ratio!r}')
        angle = v['noise_orientation']
        if isinstance(angle, bool) or not isinstance(angle, (int, float)) \
                or not math.isfinite(angle):
            raise BridgeConfigError(f'{where}.noise_orientation',
                                    f'must be a finite angle [rad], not {angle!r}')
        specs.append(RobotSpec(
            robot_id=rid, localization_topic=v['localization_topic'],
            localization_type=_kind(f'{where}.localization_type', v['localization_type'],
                                    LOCALIZATION_TYPES),
            command_topic=v['command_topic'],
            command_type=_kind(f'{where}.command_type', v['command_type'], COMMAND_TYPES),
            detections_topic=v['detections_topic'], ground_truth_topic=v['ground_truth_topic'],
            ground_truth_type=_kind(f'{where}.ground_truth_type', v['ground_truth_type'],
                                    LOCALIZATION_TYPES),
            command_frame=v['command_frame'], noise_scale=float(v['noise_scale']),
            noise_axis_ratio=float(v['noise_axis_ratio']),
            noise_orientation=float(v['noise_orientation'])))
    for key in ('localization_topic', 'command_topic'):
        seen = {}
        for s in specs:
            topic = getattr(s, key)
            if topic in seen:
                raise BridgeConfigError(f'robots.{s.robot_id}.{key}',
                                        f'{topic} is also robot {seen[topic]}\'s')
            seen[topic] = s.robot_id
    return tuple(specs)


def _check_topic_clashes(robots, estop_topic: str):
    """Refuse a robots file whose topics collide with each other or with the run's own.

    One clear error, naming the field, instead of a raw ``RCLError ... incompatible
    type`` at start-up (two types on one topic) or a loop that does not fail at all
    (a command topic that is an agent's own ``cmd_vel``: the bridge would republish
    the agent's command to itself). A robot's ground truth may be its localization
    topic when the types agree (the localization is then the best truth there is).
    """
    own = {'/clock': 'the run\'s clock', '/wasser/scenario': 'the run\'s scenario',
           '/wasser/events': 'the run\'s events'}
    if estop_topic:
        own[estop_topic] = 'the e-stop (estop_topic)'
    for spec in robots:
        for name in _AGENT_TOPICS:
            own[f'/robot_{spec.robot_id}/{name}'] = (
                f"the run's own /robot_{spec.robot_id}/{name} (agent {spec.robot_id}'s "
                f"{'output' if name in ('belief', 'cmd_vel', 'safety_status') else 'input'})")
    used = {}   # topic -> (field, message type, robot id)
    for spec in robots:
        where = f'robots.{spec.robot_id}'
        roles = [('localization_topic', spec.localization_topic,
                  LOCALIZATION_TYPES[spec.localization_type]),
                 ('command_topic', spec.command_topic, COMMAND_TYPES[spec.command_type])]
        if spec.detections_topic:
            roles.append(('detections_topic', spec.detections_topic,
                          'wasser_msgs/msg/Detections'))
        if spec.ground_truth_topic:
            roles.append(('ground_truth_topic', spec.ground_truth_topic,
                          LOCALIZATION_TYPES[spec.ground_truth_type]))
        for key, topic, kind in roles:
            field = f'{where}.{key}'
            if topic in own:
                raise BridgeConfigError(field, f'{topic} is {own[topic]}; use the '
                                               "robot's own topic")
            if topic in used:
                other, other_kind, rid = used[topic]
                same_robot_truth = (rid == spec.robot_id and kind == other_kind
                                    and {key, other.rsplit('.', 1)[1]}
                                    == {'localization_topic', 'ground_truth_topic'})
                if same_robot_truth:
                    continue
                what = (f'a type clash: {kind} here, {other_kind} there' if kind != other_kind
                        else 'each topic can serve one purpose')
                raise BridgeConfigError(field, f'{topic} is also {other} ({what})')
            used[topic] = (field, kind, spec.robot_id)


def recorded_topics(config: BridgeConfig, extra: Iterable[str] = ()) -> List[str]:
    """The topics a bridge run records: the run's own and the robots file's, sorted.

    Not everything on the domain: real robots also publish scans, images and TF.
    """
    topics = {'/clock', '/wasser/scenario', '/wasser/events', *extra}
    if config.estop_topic:
        topics.add(config.estop_topic)
    for s in config.robots:
        ns = f'/robot_{s.robot_id}'
        topics.update(f'{ns}/{name}' for name in _AGENT_TOPICS)
        topics.update(t for t in (s.localization_topic, s.command_topic, s.detections_topic,
                                  s.ground_truth_topic) if t)
    return sorted(topics)


def bridge_scenario(scenario, config: BridgeConfig, duration_s: float):
    """The scenario a bridge run records: team, step, length and limits from the robots file.

    ``n_robots``, ``dt`` (1 / rate), ``steps`` (``duration_s`` at that rate),
    ``sensing_range``, ``v_max`` and ``omega_max`` are the hardware's; the
    agents get the same values, so they plan with the limits the bridge enforces.
    ``initial_poses`` is dropped (the robots start where they are), and the robots
    file's ``frame`` (unless ``''``, any) becomes the scenario's, so the agents
    accept the fixes the bridge stamps with it.

    Returns
    -------
    Scenario, list of str
        The scenario and one line per field that changed.
    """
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s)
            and duration_s > 0):
        raise ValueError(f'duration_s must be a number > 0, not {duration_s!r}')
    changes = {
        'n_robots': config.n_robots, 'dt': config.dt,
        'steps': max(1, int(round(duration_s * config.rate))),
        'sensing_range': config.sensing_range, 'v_max': config.v_max,
        'omega_max': config.omega_max, 'initial_poses': None,
    }
    if config.frame:
        # The frame comes from one place: the robots file's reaches every node.
        changes['frame'] = config.frame
    notes = [f'{k}: {getattr(scenario, k)!r} -> {v!r} (robots file)'
             for k, v in changes.items()
             if k != 'steps' and getattr(scenario, k) != v and v is not None]
    return scenario.replace(**changes), notes


# -- commands ----------------------------------------------------------------------


def limit_command(v: float, omega: float, v_max: float, omega_max: float) -> Tuple[float, float]:
    """Enforce |v| <= v_max and |omega| <= omega_max on a unicycle command.

    Both are scaled by the same factor, so the commanded path keeps its
    curvature omega / v (the one the agent's safety filter checked); a
    non-finite command becomes zero.

    Parameters
    ----------
    v, omega : float
        Linear [m/s] and angular [rad/s] velocity asked for.
    v_max, omega_max : float
        The limits [m/s], [rad/s].

    Returns
    -------
    (float, float)
        The command to send.
    """
    if not (math.isfinite(v) and math.isfinite(omega)):
        return 0.0, 0.0
    scale = 1.0
    if abs(v) > v_max:
        scale = v_max / abs(v)
    if abs(omega) > omega_max:
        scale = min(scale, omega_max / abs(omega))
    # Clip as well: scaling alone can leave a rounding ulp above the limit.
    return (max(-v_max, min(v_max, v * scale)),
            max(-omega_max, min(omega_max, omega * scale)))


class Watchdog:
    """Trips when no command was fed for longer than ``timeout`` seconds.

    Time is whatever monotonic clock the caller passes [s].  Until
    :meth:`arm` or :meth:`feed` is called it is tripped.
    """

    def __init__(self, timeout: float):
        if not timeout > 0:
            raise ValueError(f'watchdog timeout must be > 0, not {timeout}')
        self.timeout = float(timeout)
        self.last: Optional[float] = None
        self.tripped = True

    def arm(self, now: float):
        """Start counting at ``now`` (as if a command had just arrived)."""
        self.last = now
        self.tripped = False

    def feed(self, now: float) -> bool:
        """A command arrived at ``now``; True when this ends a trip."""
        resumed = self.tripped and self.last is not None
        self.last = now
        self.tripped = False
        return resumed

    def expired(self, now: float) -> bool:
        """True when the last command is more than ``timeout`` old (or none came)."""
        return self.last is None or now - self.last > self.timeout

    def poll(self, now: float) -> bool:
        """Update the trip state at ``now``; True when it trips just now."""
        if not self.tripped and self.expired(now):
            self.tripped = True
            return True
        return False


class CommandGate:
    """What each robot's base is sent: the agent's limited command, or zero.

    A robot is held at zero while the bridge is not running (before the team
    connected, after the last step, on shutdown), while the emergency stop is
    engaged (latched: from a true until a false), and while its agent's
    commands are older than the watchdog timeout.

    Parameters
    ----------
    n : int
        Team size.
    v_max, omega_max : float
        Velocity limits [m/s], [rad/s].
    watchdog_timeout : float
        [s].
    """

    def __init__(self, n: int, v_max: float, omega_max: float, watchdog_timeout: float):
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        self.watchdogs = [Watchdog(watchdog_timeout) for _ in range(n)]
        self.running = False
        self.estop = False

    def start(self, now: float):
        """The run starts: every agent has ``watchdog_timeout`` to send its first command."""
        self.running = True
        for w in self.watchdogs:
            w.arm(now)

    def finish(self):
        """The run is over: every robot is held at zero from now on."""
        self.running = False

    def set_estop(self, stop: bool) -> bool:
        """Engage (True) or release (False) the emergency stop; True when it changed."""
        changed = bool(stop) != self.estop
        self.estop = bool(stop)
        return changed

    def stop_reason(self, i: int, now: float) -> Optional[str]:
        """Why robot ``i`` is held at zero at ``now``, or None when it is not."""
        if not self.running:
            return 'not running'
        if self.estop:
            return 'e-stop'
        if self.watchdogs[i].expired(now):
            return 'watchdog'
        return None

    def on_command(self, i: int, v: float, omega: float,
                   now: float) -> Tuple[Optional[Tuple[float, float]], bool]:
        """An agent command arrived.

        Returns
        -------
        command : (float, float) or None
            The limited command to send now, or None when the robot is held at zero.
        resumed : bool
            True when it ends a watchdog trip.
        """
        resumed = self.watchdogs[i].feed(now) and self.running
        if self.stop_reason(i, now) is not None:
            return None, resumed
        return limit_command(v, omega, self.v_max, self.omega_max), resumed

    def tick(self, now: float) -> Tuple[List[int], List[int]]:
        """Once per bridge period: the robots to command zero, and those that tripped now."""
        tripped = [i for i, w in enumerate(self.watchdogs) if w.poll(now) and self.running]
        held = [i for i in range(len(self.watchdogs)) if self.stop_reason(i, now) is not None]
        return held, tripped


# -- localization and detections -----------------------------------------------------


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading [rad] (rotation about z, in (-pi, pi]) of a unit quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class PlanarFix:
    """A localization reduced to what the agents use."""

    x: float                  # [m]
    y: float                  # [m]
    heading: float            # [rad]
    cov: np.ndarray           # (2, 2) position covariance [m^2]
    heading_var: float        # [rad^2]

    def covariance36(self) -> List[float]:
        """The row-major 6x6 pose covariance of a PoseWithCovariance (x, y, z, rx, ry, rz)."""
        cov = [0.0] * 36
        cov[0], cov[1] = float(self.cov[0, 0]), float(self.cov[0, 1])
        cov[6], cov[7] = float(self.cov[1, 0]), float(self.cov[1, 1])
        cov[14] = cov[21] = cov[28] = UNMEASURED_VARIANCE
        cov[35] = float(self.heading_var)
        return cov


def covariance_floor(C, std: float, axis_ratio: float = 1.0, orientation: float = 0.0):
    """``C`` (2x2) raised to at least the floor ellipse ``F`` in every direction [m^2].

    ``F = Rot(orientation) diag(std^2, (axis_ratio std)^2) Rot^T``.  Whitened by ``F``,
    the eigenvalues of ``C`` are raised to 1 and the result mapped back, so the result
    is >= both ``C`` and ``F`` (Loewner order) and equals ``C`` where ``C >= F``.  With
    ``axis_ratio`` 1 it is the eigenvalue floor ``max(lambda, std^2)``.
    """
    C = np.asarray(C, float)
    if axis_ratio == 1.0:
        lam, vec = np.linalg.eigh(C)
        return (vec * np.maximum(lam, std ** 2)) @ vec.T
    c, s = math.cos(orientation), math.sin(orientation)
    half = np.array([[c, -s], [s, c]]) * np.array([std, axis_ratio * std])   # F^1/2 Rot-wise
    inv = np.linalg.inv(half)
    lam, vec = np.linalg.eigh(inv @ C @ inv.T)
    out = half @ ((vec * np.maximum(lam, 1.0)) @ vec.T) @ half.T
    return 0.5 * (out + out.T)


def planar_fix(position: Sequence[float], quaternion: Sequence[float],
               covariance36: Sequence[float], min_position_std: float,
               min_heading_std: float, axis_ratio: float = 1.0,
               orientation: float = 0.0) -> PlanarFix:
    """Reduce a pose with covariance (REP 103 order x, y, z, rx, ry, rz) to a planar fix.

    The position covariance is the upper-left 2x2 block, symmetrized, raised to at
    least the floor ellipse of ``min_position_std`` (major axis at ``orientation``,
    minor ``axis_ratio`` times it: :func:`covariance_floor`; many odometry and
    mocap sources report zeros, which no Gaussian belief can be); the heading
    variance is element (5, 5), raised to at least ``min_heading_std**2``.

    Raises
    ------
    ValueError
        For a non-finite pose or covariance, or a negative variance (some
        drivers mark an unknown covariance with -1: never treat it as precise).
    """
    px, py = float(position[0]), float(position[1])
    q = [float(c) for c in quaternion]
    cov = np.asarray(covariance36, float)
    if cov.shape != (36,):
        raise ValueError(f'pose covariance must have 36 entries, not {cov.size}')
    cov = cov.reshape(6, 6)
    if not (math.isfinite(px) and math.isfinite(py) and all(math.isfinite(c) for c in q)):
        raise ValueError('non-finite pose')
    norm = math.sqrt(sum(c * c for c in q))
    if norm < 1e-9:
        raise ValueError('zero orientation quaternion')
    c2 = cov[:2, :2]
    if not (np.all(np.isfinite(c2)) and math.isfinite(cov[5, 5])):
        raise ValueError('non-finite covariance')
    if c2[0, 0] < 0 or c2[1, 1] < 0 or cov[5, 5] < 0:
        raise ValueError('negative variance in the covariance (unknown covariance?)')
    c2 = covariance_floor(0.5 * (c2 + c2.T), min_position_std, axis_ratio, orientation)
    heading = yaw_from_quaternion(*(c / norm for c in q))
    return PlanarFix(px, py, heading, c2, max(float(cov[5, 5]), min_heading_std ** 2))


DetectionList = List[Tuple[List[int], List[float]]]


def detections_from_positions(positions, sensing_range: float) -> DetectionList:
    """The range sensor of every robot: the robots within R_s, ascending, and their ranges.

    a_ij = 1 iff ||p_i - p_j|| <= R_s (i != j), as the simulator's sensor, on the
    localized positions.  A robot with a NaN position (no localization) detects
    nobody and is detected by nobody.

    Parameters
    ----------
    positions : (N, 2) array_like
        Positions [m]; NaN rows for unknown.
    sensing_range : float
        R_s [m].

    Returns
    -------
    list of (ids, ranges)
        Per robot, the detected ids (ascending) and ranges [m] in the same order.
    """
    p = np.asarray(positions, float).reshape(-1, 2)
    n = len(p)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    known = np.isfinite(p).all(axis=1)
    near = (d <= sensing_range) & known[:, None] & known[None, :] & ~np.eye(n, dtype=bool)
    out = []
    for i in range(n):
        ids = [int(j) for j in np.flatnonzero(near[i])]
        out.append((ids, [float(d[i, j]) for j in ids]))
    return out


def sorted_detections(robot_id: int, ids: Iterable[int], ranges: Iterable[float],
                      n_robots: int) -> Tuple[List[int], List[float]]:
    """An external sensor's detections as the agents expect them.

    Ids ascending and unique, the robot itself and ids outside the team
    dropped; ranges (may be empty) follow their ids.

    Raises
    ------
    ValueError
        When ``ranges`` is neither empty nor as long as ``ids``.
    """
    ids, ranges = [int(j) for j in ids], [float(r) for r in ranges]
    if ranges and len(ranges) != len(ids):
        raise ValueError(f'{len(ids)} ids but {len(ranges)} ranges')
    keep = {}
    for k, j in enumerate(ids):
        if j != robot_id and 0 <= j < n_robots and j not in keep:
            keep[j] = ranges[k] if ranges else None
    order = sorted(keep)
    return order, ([keep[j] for j in order] if ranges else [])


def start_warnings(positions, scenario) -> List[str]:
    """What is wrong with where the robots stand at the start of a run, one line each.

    Checks that each robot is inside the scenario's arena by its boundary
    margin, that every pair is at least the Assumption 2 separation apart and
    that the sensing graph is connected (the laws assume all three at step 0).
    """
    from wasser_sim.scenario import initial_separation

    p = np.asarray(positions, float).reshape(-1, 2)
    out = []
    xmin, xmax, ymin, ymax = scenario.arena
    m = scenario.boundary_margin
    for i, (x, y) in enumerate(p):
        if not (xmin + m <= x <= xmax - m and ymin + m <= y <= ymax - m):
            out.append(f'robot {i} at ({x:.2f}, {y:.2f}) is outside the arena '
                       f'{list(scenario.arena)} less its {m} m margin')
    sep = initial_separation(scenario)
    n = len(p)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    for i in range(n):
        for j in range(i + 1, n):
            if d[i, j] < sep:
                out.append(f'robots {i} and {j} are {d[i, j]:.3f} m apart, closer than the '
                           f'Assumption 2 separation {sep:.3f} m')
    reached, frontier = {0}, [0]
    while frontier:
        i = frontier.pop()
        for j in np.flatnonzero(d[i] <= scenario.sensing_range):
            if int(j) not in reached:
                reached.add(int(j))
                frontier.append(int(j))
    if n and len(reached) < n:
        out.append(f'the sensing graph (R_s = {scenario.sensing_range} m) is not connected: '
                   f'robots {sorted(set(range(n)) - reached)} are out of reach of robot 0')
    return out
