"""The team as Foxglove shows it: one step as a scene, frame transforms and time series.

Pure: no rclpy and no Foxglove SDK.  :class:`TeamState` holds the latest known state of
every robot (true pose and speed, belief, detections, safety status); the functions
below turn it into plain data in the JSON form of the Foxglove schemas, which
:mod:`wasser_eval.foxglove_server` serves live and :mod:`wasser_eval.foxglove_bag`
writes into bags as ``foxglove_msgs`` ROS 2 messages.

======================  =========================  =========================================
topic                   schema                     content
======================  =========================  =========================================
``/wasser/scene``       ``foxglove.SceneUpdate``   entity ``robot_<i>`` (true disc and
                                                   heading arrow), ``belief_<i>`` (mean,
                                                   95 % ellipse, d_eff ring: red when eq. (8)
                                                   fails), ``links``, ``obstacles``,
                                                   ``target``, ``arena``
``/wasser/transforms``  ``foxglove.FrameTransforms``  ``<frame>`` -> ``robot_<i>`` (true pose)
``/wasser/team``        ``wasser.TeamSeries``      Hcost (eq. 22), all-pairs disagreement,
                                                   lambda_2, smallest pair distance, QP
                                                   recoveries (this step, in total), speeds
``/wasser/safety``      ``wasser.TeamSafety``      one row per robot of its safety status
======================  =========================  =========================================

Timestamps are ``{'sec', 'nsec'}`` (Foxglove's JSON form); the step's simulation time.
Units: metres, radians, metres per second; z up, the ground at z = 0.
"""
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from wasser_eval import metrics as M
from wasser_eval.markers import (MarkerSettings, covariance_ellipse, margin_radius,
                                 robot_color, sensing_pairs, unsafe_robots, yaw_quaternion)

TOPIC_SCENE = '/wasser/scene'
TOPIC_TRANSFORMS = '/wasser/transforms'
TOPIC_TEAM = '/wasser/team'
TOPIC_SAFETY = '/wasser/safety'
#: foxglove.LinePrimitive types.
LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2
#: Points of a d_eff ring.
RING_POINTS = 32

_HEIGHT = 0.04          # robot disc height [m]
_FLAT = 0.002           # thickness of ellipses [m]


@dataclass
class RobotSafety:
    """The fields of one robot's ``wasser_msgs/SafetyStatus`` that the table shows."""

    solver_status: str = ''
    recovery: bool = False
    fallback: bool = False
    min_barrier: float = float('nan')
    n_neighbors: int = 0
    rejected_messages: int = 0


@dataclass
class TeamState:
    """Latest known state of every robot; each input replaces that robot's entry."""

    poses: Dict[int, tuple] = field(default_factory=dict)       # (x, y, theta) [m, rad]
    speeds: Dict[int, float] = field(default_factory=dict)      # |v| [m/s]
    means: Dict[int, tuple] = field(default_factory=dict)       # (x, y) [m]
    covs: Dict[int, np.ndarray] = field(default_factory=dict)   # (2, 2) [m^2]
    detections: Dict[int, List[int]] = field(default_factory=dict)
    safety: Dict[int, RobotSafety] = field(default_factory=dict)
    recoveries_total: int = 0      # robot-steps with a recovering filter so far


# ------------------------------------------------------------------ inputs
# Duck-typed on the ROS field names: rclpy messages and rosbags' dataclasses alike.

def stamp_of(msg) -> int:
    """``header.stamp`` of a message [ns]."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def on_truth(state: TeamState, i: int, msg) -> None:
    """A ``nav_msgs/Odometry`` ground truth of robot ``i``: pose and speed."""
    p, v = msg.pose.pose, msg.twist.twist.linear
    state.poses[i] = (float(p.position.x), float(p.position.y), _yaw(p.orientation))
    state.speeds[i] = math.hypot(float(v.x), float(v.y))


def on_belief(state: TeamState, msg) -> None:
    """A ``wasser_msgs/Belief``: mean and covariance of its robot."""
    i = int(msg.robot_id)
    state.means[i] = (float(msg.x), float(msg.y))
    state.covs[i] = np.asarray(msg.covariance, float).reshape(2, 2)


def on_detections(state: TeamState, msg) -> None:
    """A ``wasser_msgs/Detections``: the robots its robot sees."""
    state.detections[int(msg.robot_id)] = [int(j) for j in msg.ids]


def on_safety(state: TeamState, msg, count: bool = True) -> None:
    """A ``wasser_msgs/SafetyStatus``: the table row of its robot; counts recoveries
    (unless ``count`` is False: a caller that counted them from every message itself)."""
    state.safety[int(msg.robot_id)] = RobotSafety(
        str(msg.solver_status), bool(msg.recovery), bool(msg.fallback),
        float(msg.min_barrier), int(msg.n_neighbors), int(msg.rejected_messages))
    if count:
        state.recoveries_total += bool(msg.recovery)


#: What each robot input topic (its last name) updates in a :class:`TeamState`.
ON_INPUT = {'belief': on_belief, 'detections': on_detections, 'safety_status': on_safety}


class StepGate:
    """Tell when every robot's ground truth of a step has arrived (the step is drawn then).

    Steps are told apart by stamp; a stamp older than the last complete one is late and
    ignored, and at most ``keep`` incomplete steps are remembered.  Each robot's
    ``payload`` of the step (its message, or its bytes) is kept until the step is whole:
    :attr:`payloads` then holds exactly that step's, robot by robot.
    """

    def __init__(self, n_robots: int, keep: int = 50):
        self.n, self.keep = int(n_robots), keep
        self._seen: Dict[int, dict] = {}
        self.last = -1
        self.payloads: dict = {}

    def truth(self, i: int, t_ns: int, payload=None) -> bool:
        """Robot ``i``'s ground truth of stamp ``t_ns`` arrived; True when the step is whole."""
        if t_ns <= self.last or self.n <= 0:
            return False
        robots = self._seen.setdefault(t_ns, {})
        robots[i] = payload
        if len(robots) < self.n:
            if len(self._seen) > self.keep:
                del self._seen[min(self._seen)]
            return False
        self.last = t_ns
        self.payloads = robots
        for k in [k for k in self._seen if k <= t_ns]:
            del self._seen[k]
        return True


def stamp(ns: int) -> dict:
    """Foxglove time ``{'sec', 'nsec'}`` of ``ns`` nanoseconds."""
    return {'sec': int(ns // 1_000_000_000), 'nsec': int(ns % 1_000_000_000)}


def _pose(x, y, z, yaw=0.0) -> dict:
    qx, qy, qz, qw = yaw_quaternion(yaw)
    return {'position': {'x': float(x), 'y': float(y), 'z': float(z)},
            'orientation': {'x': qx, 'y': qy, 'z': qz, 'w': qw}}


def _color(rgba) -> dict:
    r, g, b, a = (float(v) for v in rgba)
    return {'r': r, 'g': g, 'b': b, 'a': a}


def _point(x, y, z=0.0) -> dict:
    return {'x': float(x), 'y': float(y), 'z': float(z)}


def _line(kind: int, points, rgba, thickness=0.01) -> dict:
    return {'type': kind, 'pose': _pose(0, 0, 0), 'thickness': thickness,
            'scale_invariant': False, 'points': [_point(*p) for p in points],
            'color': _color(rgba), 'colors': [], 'indices': []}


def _entity(t: dict, frame: str, entity_id: str, **primitives) -> dict:
    entity = {'timestamp': t, 'frame_id': frame, 'id': entity_id,
              'lifetime': {'sec': 0, 'nsec': 0}, 'frame_locked': False, 'metadata': []}
    for kind in ('arrows', 'cubes', 'spheres', 'cylinders', 'lines', 'triangles', 'texts',
                 'models'):
        entity[kind] = primitives.get(kind, [])
    return entity


def scene_update(settings: MarkerSettings, state: TeamState, t_ns: int,
                 frame: str = 'map') -> dict:
    """``foxglove.SceneUpdate`` of one step (JSON form); every entity replaces its last.

    Robots are drawn at their true poses (disc of diameter ``collision_distance`` and a
    heading arrow); beliefs at their means with the 95 % ellipse of ``N(m_i, C_i)``
    (:func:`wasser_eval.markers.covariance_ellipse`) and the d_eff ring of radius
    :func:`wasser_eval.markers.margin_radius`, red when eq. (8) fails for a pair.
    """
    t = stamp(t_ns)
    entities = []
    d = settings.collision_distance
    for i in sorted(state.poses):
        x, y, th = (float(v) for v in state.poses[i])
        entity = _entity(t, frame, f'robot_{i}', cylinders=[{
            'pose': _pose(x, y, 0.5 * _HEIGHT), 'size': _point(d, d, _HEIGHT),
            'bottom_scale': 1.0, 'top_scale': 1.0, 'color': _color(robot_color(i, 0.9))}],
            arrows=[{'pose': _pose(x, y, _HEIGHT, th), 'shaft_length': 0.06,
                     'shaft_diameter': 0.012, 'head_length': 0.03, 'head_diameter': 0.03,
                     'color': _color((0.4, 0.4, 0.4, 1.0))}])
        entity['metadata'] = [{'key': 'robot', 'value': str(i)}]
        entities.append(entity)
    unsafe = set(unsafe_robots(state.means, state.covs, settings.d_th, settings.kappa))
    for i in sorted(set(state.means) & set(state.covs)):
        x, y = (float(v) for v in state.means[i][:2])
        major, minor, yaw = covariance_ellipse(state.covs[i])
        r = margin_radius(state.covs[i], settings.d_th, settings.kappa)
        ring = [(x + r * math.cos(a), y + r * math.sin(a), 0.003)
                for a in np.linspace(0.0, 2 * math.pi, RING_POINTS, endpoint=False)]
        entities.append(_entity(
            t, frame, f'belief_{i}',
            spheres=[{'pose': _pose(x, y, _HEIGHT + 0.01), 'size': _point(0.02, 0.02, 0.02),
                      'color': _color(robot_color(i))}],
            cylinders=[{'pose': _pose(x, y, 2 * _FLAT, yaw),
                        'size': _point(2 * major, 2 * minor, _FLAT), 'bottom_scale': 1.0,
                        'top_scale': 1.0, 'color': _color(robot_color(i, 0.35))}],
            lines=[_line(LINE_LOOP, ring, (1.0, 0.1, 0.1, 0.9) if i in unsafe
                         else (0.2, 0.7, 0.2, 0.8), 0.004)]))
    points = []
    for i, j in sensing_pairs(state.detections):
        a = state.poses.get(i) or state.means.get(i)
        b = state.poses.get(j) or state.means.get(j)
        if a is not None and b is not None:
            points += [(a[0], a[1], 0.01), (b[0], b[1], 0.01)]
    links = [_line(LINE_LIST, points, (0.3, 0.3, 0.3, 0.6), 0.005)] if points else []
    entities.append(_entity(t, frame, 'links', lines=links))
    entities.append(_entity(t, frame, 'obstacles', cylinders=[
        {'pose': _pose(ox, oy, 0.05), 'size': _point(2 * r, 2 * r, 0.1), 'bottom_scale': 1.0,
         'top_scale': 1.0, 'color': _color((0.3, 0.3, 0.3, 0.8))}
        for ox, oy, r in settings.obstacles]))
    if settings.target is not None:
        tx, ty = settings.target
        entities.append(_entity(t, frame, 'target', spheres=[{
            'pose': _pose(tx, ty, 0.02), 'size': _point(0.05, 0.05, 0.05),
            'color': _color((0.85, 0.1, 0.1, 0.9))}]))
    xmin, xmax, ymin, ymax = settings.arena
    entities.append(_entity(t, frame, 'arena', lines=[_line(
        LINE_LOOP, [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)],
        (0.4, 0.4, 0.4, 1.0))]))
    return {'deletions': [], 'entities': entities}


def frame_transforms(state: TeamState, t_ns: int, frame: str = 'map') -> dict:
    """``foxglove.FrameTransforms``: ``frame`` -> ``robot_<i>`` at each true pose."""
    t = stamp(t_ns)
    out = []
    for i in sorted(state.poses):
        x, y, th = (float(v) for v in state.poses[i])
        qx, qy, qz, qw = yaw_quaternion(th)
        out.append({'timestamp': t, 'parent_frame_id': frame, 'child_frame_id': f'robot_{i}',
                    'translation': _point(x, y, 0.0),
                    'rotation': {'x': qx, 'y': qy, 'z': qz, 'w': qw}})
    return {'transforms': out}


def _finite(value) -> Optional[float]:
    value = float(value)
    return value if math.isfinite(value) else None


def team_series(state: TeamState, t_ns: int, sensing_range: float) -> dict:
    """``wasser.TeamSeries`` of one step, from the true positions and safety statuses.

    Hcost (eq. 22) and lambda_2 over the sensing graph of range ``sensing_range``; the
    all-pairs disagreement and the smallest pair distance over every pair
    (:mod:`wasser_eval.metrics`); ``qp_recoveries`` robots whose filter recovered a
    negative barrier on their latest step (``qp_recoveries_total`` robot-steps so far).
    Values that do not exist (fewer than two robots) are ``None``.
    """
    ids = sorted(state.poses)
    P = np.array([state.poses[i][:2] for i in ids], float).reshape(-1, 2)
    two = len(ids) >= 2
    return {
        'timestamp': stamp(t_ns),
        'hcost': _finite(M.hcost(P, sensing_range)) if two else None,
        'disagreement_all_pairs': _finite(M.disagreement_all_pairs(P)) if two else None,
        'lambda2': _finite(M.algebraic_connectivity(P, sensing_range)) if two else None,
        'min_pair_distance': _finite(M.min_pair_distance(P).overall) if two else None,
        'qp_recoveries': sum(1 for s in state.safety.values() if s.recovery),
        'qp_recoveries_total': int(state.recoveries_total),
        'speeds': [float(state.speeds.get(i, 0.0)) for i in ids],
    }


def team_safety(state: TeamState, t_ns: int) -> dict:
    """``wasser.TeamSafety``: one row per robot, for a table panel."""
    rows = []
    for i in sorted(state.safety):
        s = state.safety[i]
        rows.append({'robot': i, 'solver_status': s.solver_status, 'recovery': s.recovery,
                     'fallback': s.fallback, 'min_barrier': _finite(s.min_barrier),
                     'n_neighbors': int(s.n_neighbors),
                     'rejected_messages': int(s.rejected_messages)})
    return {'timestamp': stamp(t_ns), 'robots': rows}


# ------------------------------------------------------------------ JSON schemas

def _object(title: str, properties: dict) -> dict:
    out = {'type': 'object', 'properties': properties}
    if title:
        out['title'] = title
    return out


_TIME = _object('', {'sec': {'type': 'integer'}, 'nsec': {'type': 'integer'}})
_VEC = _object('', {k: {'type': 'number'} for k in 'xyz'})
_QUAT = _object('', {k: {'type': 'number'} for k in 'xyzw'})
_ARRAY = {'type': 'array', 'items': {'type': 'object'}}

#: JSON schemas of the live channels (Foxglove picks its panels by the title).
SCHEMAS = {
    TOPIC_SCENE: _object('foxglove.SceneUpdate', {
        'deletions': _ARRAY,
        'entities': {'type': 'array', 'items': _object('', {
            'timestamp': _TIME, 'frame_id': {'type': 'string'}, 'id': {'type': 'string'},
            'lifetime': _TIME, 'frame_locked': {'type': 'boolean'}, 'metadata': _ARRAY,
            **{k: _ARRAY for k in ('arrows', 'cubes', 'spheres', 'cylinders', 'lines',
                                   'triangles', 'texts', 'models')}})}}),
    TOPIC_TRANSFORMS: _object('foxglove.FrameTransforms', {
        'transforms': {'type': 'array', 'items': _object('', {
            'timestamp': _TIME, 'parent_frame_id': {'type': 'string'},
            'child_frame_id': {'type': 'string'}, 'translation': _VEC,
            'rotation': _QUAT})}}),
    TOPIC_TEAM: _object('wasser.TeamSeries', {
        'timestamp': _TIME, 'hcost': {'type': ['number', 'null']},
        'disagreement_all_pairs': {'type': ['number', 'null']},
        'lambda2': {'type': ['number', 'null']},
        'min_pair_distance': {'type': ['number', 'null']},
        'qp_recoveries': {'type': 'integer'}, 'qp_recoveries_total': {'type': 'integer'},
        'speeds': {'type': 'array', 'items': {'type': 'number'}}}),
    TOPIC_SAFETY: _object('wasser.TeamSafety', {
        'timestamp': _TIME, 'robots': {'type': 'array', 'items': _object('', {
            'robot': {'type': 'integer'}, 'solver_status': {'type': 'string'},
            'recovery': {'type': 'boolean'}, 'fallback': {'type': 'boolean'},
            'min_barrier': {'type': ['number', 'null']}, 'n_neighbors': {'type': 'integer'},
            'rejected_messages': {'type': 'integer'}})}}),
}
