"""Draw a recorded run into its bag: the Foxglove scene, /tf and the markers, from step 0.

:func:`add_scene` reads a bag's ground truth, beliefs, detections and safety statuses,
draws every step as :mod:`wasser_eval.foxglove_scene` does for the live server, and
rewrites the bag with these topics added (CDR, full definitions in the MCAP schemas, so
Foxglove, ``rosbags`` and :func:`wasser_eval.bag.read_bag` read them like any other):

=======================  ==================================  =========================
``/wasser/scene``        ``foxglove_msgs/msg/SceneUpdate``   the live server's scene
``/wasser/transforms``   ``foxglove_msgs/msg/FrameTransforms``  ``<frame>`` -> robot_<i>
``/tf``                  ``tf2_msgs/msg/TFMessage``          the same, for RViz users
``/wasser/team``         ``wasser_eval/msg/TeamSeries``      the live time series
``/wasser/safety``       ``wasser_eval/msg/TeamSafety``      the live safety table
``/wasser/markers``      ``visualization_msgs/msg/MarkerArray``  :mod:`wasser_eval.markers`
=======================  ==================================  =========================

A step is drawn at the stamp of its ground truth, from each robot's state up to that
stamp, so the first array is step 0 with every robot (a live marker node misses the
steps it was not yet matched for; a ``/wasser/markers`` already in the bag is replaced).
Each message's log time is the latest log time of the step's ground truth.  The
``foxglove_msgs`` definitions are those of Foxglove's ROS 2 package, written out here
(that package is not on PyPI); the ``wasser_eval/msg`` types exist only in bags.
"""
import os
import shutil
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from wasser_eval import foxglove_scene as fs
from wasser_eval.bag import BagError, read_bag, resolve_bag_path
from wasser_eval.markers import MarkerSettings, step_markers

#: Topics :func:`add_scene` writes (and replaces when the bag already has them).
SCENE_TOPICS = {
    fs.TOPIC_SCENE: 'foxglove_msgs/msg/SceneUpdate',
    fs.TOPIC_TRANSFORMS: 'foxglove_msgs/msg/FrameTransforms',
    '/tf': 'tf2_msgs/msg/TFMessage',
    fs.TOPIC_TEAM: 'wasser_eval/msg/TeamSeries',
    fs.TOPIC_SAFETY: 'wasser_eval/msg/TeamSafety',
    '/wasser/markers': 'visualization_msgs/msg/MarkerArray',
}
_INPUTS = r'/robot_\d+/(ground_truth|belief|detections|safety_status)|/wasser/scenario'

_POSE = 'geometry_msgs/Pose pose\n'
_COLOR = 'foxglove_msgs/Color color\n'
#: ROS 2 definitions of the foxglove_msgs types the scene uses (Foxglove's schemas).
FOXGLOVE_MSGS = {
    'Color': 'float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n',
    'KeyValuePair': 'string key\nstring value\n',
    'ArrowPrimitive': (_POSE + 'float64 shaft_length\nfloat64 shaft_diameter\n'
                       'float64 head_length\nfloat64 head_diameter\n' + _COLOR),
    'CubePrimitive': _POSE + 'geometry_msgs/Vector3 size\n' + _COLOR,
    'SpherePrimitive': _POSE + 'geometry_msgs/Vector3 size\n' + _COLOR,
    'CylinderPrimitive': (_POSE + 'geometry_msgs/Vector3 size\nfloat64 bottom_scale\n'
                          'float64 top_scale\n' + _COLOR),
    'LinePrimitive': 'uint8 LINE_STRIP=0\nuint8 LINE_LOOP=1\nuint8 LINE_LIST=2\nuint8 type\n'
                     + _POSE + 'float64 thickness\nbool scale_invariant\n'
                     'geometry_msgs/Point[] points\n' + _COLOR
                     + 'foxglove_msgs/Color[] colors\nuint32[] indices\n',
    'TriangleListPrimitive': _POSE + 'geometry_msgs/Point[] points\n' + _COLOR
                             + 'foxglove_msgs/Color[] colors\nuint32[] indices\n',
    'TextPrimitive': _POSE + 'bool billboard\nfloat64 font_size\nbool scale_invariant\n'
                     + _COLOR + 'string text\n',
    'ModelPrimitive': (_POSE + 'geometry_msgs/Vector3 scale\n' + _COLOR
                       + 'bool override_color\nstring url\nstring media_type\nuint8[] data\n'),
    'SceneEntity': 'builtin_interfaces/Time timestamp\nstring frame_id\nstring id\n'
                   'builtin_interfaces/Duration lifetime\nbool frame_locked\n'
                   'foxglove_msgs/KeyValuePair[] metadata\n'
                   'foxglove_msgs/ArrowPrimitive[] arrows\n'
                   'foxglove_msgs/CubePrimitive[] cubes\n'
                   'foxglove_msgs/SpherePrimitive[] spheres\n'
                   'foxglove_msgs/CylinderPrimitive[] cylinders\n'
                   'foxglove_msgs/LinePrimitive[] lines\n'
                   'foxglove_msgs/TriangleListPrimitive[] triangles\n'
                   'foxglove_msgs/TextPrimitive[] texts\n'
                   'foxglove_msgs/ModelPrimitive[] models\n',
    'SceneEntityDeletion': 'uint8 MATCHING_ID=0\nuint8 ALL=1\n'
                           'builtin_interfaces/Time timestamp\nuint8 type\nstring id\n',
    'SceneUpdate': 'foxglove_msgs/SceneEntityDeletion[] deletions\n'
                   'foxglove_msgs/SceneEntity[] entities\n',
    'FrameTransform': 'builtin_interfaces/Time timestamp\nstring parent_frame_id\n'
                      'string child_frame_id\ngeometry_msgs/Vector3 translation\n'
                      'geometry_msgs/Quaternion rotation\n',
    'FrameTransforms': 'foxglove_msgs/FrameTransform[] transforms\n',
}
#: The time series and safety table in bags (same fields as the live JSON channels;
#: a missing value is NaN here, null there).
WASSER_EVAL_MSGS = {
    'TeamSeries': 'builtin_interfaces/Time timestamp\nfloat64 hcost\n'
                  'float64 disagreement_all_pairs\nfloat64 lambda2\n'
                  'float64 min_pair_distance\nint32 qp_recoveries\n'
                  'int32 qp_recoveries_total\nfloat64[] speeds\n',
    'RobotSafety': 'int32 robot\nstring solver_status\nbool recovery\nbool fallback\n'
                   'float64 min_barrier\nint32 n_neighbors\nint64 rejected_messages\n',
    'TeamSafety': 'builtin_interfaces/Time timestamp\nwasser_eval/RobotSafety[] robots\n',
}


def scene_typestore(base=None):
    """A typestore (default: ROS 2 Jazzy's) that also knows the scene's message types."""
    typestore = base if base is not None else get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for package, defs in (('foxglove_msgs', FOXGLOVE_MSGS),
                          ('wasser_eval', WASSER_EVAL_MSGS)):
        for name, text in defs.items():
            types.update(get_types_from_msg(text, f'{package}/msg/{name}'))
    typestore.register(types)
    return typestore


_NUMPY = {'float64': np.float64, 'float32': np.float32, 'uint8': np.uint8, 'int8': np.int8,
          'uint16': np.uint16, 'int16': np.int16, 'uint32': np.uint32, 'int32': np.int32,
          'uint64': np.uint64, 'int64': np.int64, 'bool': np.bool_}


def to_ros(typestore, msgtype: str, data):
    """A rosbags message of ``msgtype`` from plain data with its field names.

    Foxglove's JSON time ``{'sec', 'nsec'}`` becomes ``builtin_interfaces`` ``nanosec``;
    a missing field is zero (empty); ``None`` in a float field is NaN.
    """
    cls = typestore.types[msgtype]
    _, fields = typestore.fielddefs[msgtype]
    data = data or {}
    if msgtype in ('builtin_interfaces/msg/Time', 'builtin_interfaces/msg/Duration'):
        return cls(sec=int(data.get('sec', 0)),
                   nanosec=int(data.get('nanosec', data.get('nsec', 0))))
    values = {}
    for name, (kind, spec) in fields:
        value = data.get(name)
        if kind == Nodetype.BASE:
            values[name] = _base(spec[0], value)
        elif kind == Nodetype.NAME:
            values[name] = to_ros(typestore, spec, value)
        else:   # SEQUENCE or ARRAY
            (inner_kind, inner), _ = spec
            items = list(value or ())
            if inner_kind == Nodetype.BASE:
                values[name] = np.array([_base(inner[0], v) for v in items],
                                        dtype=_NUMPY.get(inner[0], object))
            else:
                values[name] = [to_ros(typestore, inner, v) for v in items]
    return cls(**values)


def _base(kind: str, value):
    if kind == 'string':
        return '' if value is None else str(value)
    if kind == 'bool':
        return bool(value)
    if kind.startswith('float'):
        return float('nan') if value is None else float(value)
    return int(value or 0)


def _tf_message(transforms: dict) -> dict:
    """``tf2_msgs/TFMessage`` of a ``foxglove.FrameTransforms``."""
    return {'transforms': [{
        'header': {'stamp': t['timestamp'], 'frame_id': t['parent_frame_id']},
        'child_frame_id': t['child_frame_id'],
        'transform': {'translation': t['translation'], 'rotation': t['rotation']}}
        for t in transforms['transforms']]}


def _marker_array(settings: MarkerSettings, state: fs.TeamState, t_ns: int, frame: str):
    t = fs.stamp(t_ns)
    out = []
    for m in step_markers(settings, state.poses, state.means, state.covs,
                          state.detections or None):
        out.append({
            'header': {'stamp': t, 'frame_id': frame}, 'ns': m.ns, 'id': m.id,
            'type': m.type, 'action': m.action,
            'pose': {'position': dict(zip('xyz', m.position)),
                     'orientation': dict(zip('xyzw', m.orientation))},
            'scale': dict(zip('xyz', m.scale)), 'color': dict(zip('rgba', m.color)),
            'lifetime': {}, 'frame_locked': False,
            'points': [dict(zip('xyz', p)) for p in m.points]})
    return {'markers': out}


def draw_steps(bag) -> List[Tuple[int, int, Dict[str, dict]]]:
    """``(log time, stamp, {topic: plain message})`` of every step of a read bag."""
    scenario = bag.scenario or {}
    settings = MarkerSettings.from_scenario(scenario)
    frame = str(scenario.get('frame', 'map'))
    sensing_range = float(scenario.get('sensing_range', 1.2))
    n = int(scenario.get('n_robots', 0)) or len(
        [t for t in bag.topics if t.endswith('/ground_truth')])
    # Every input by stamp; within a stamp, the ground truth last (it closes the step).
    order = {'detections': 0, 'belief': 1, 'safety_status': 2, 'ground_truth': 3}
    events = []
    for m in bag.messages(_INPUTS):
        if m.topic == '/wasser/scenario':
            continue
        ns_kind = m.topic.rsplit('/', 1)[-1]
        robot = int(m.topic.split('/')[1].rsplit('_', 1)[-1])
        events.append((fs.stamp_of(m.msg), order[ns_kind], m.log_time_ns, ns_kind, robot,
                       m.msg))
    events.sort(key=lambda e: e[:3])
    state = fs.TeamState()
    gate = fs.StepGate(n, keep=1 << 30)
    log_times: Dict[int, int] = {}
    steps = []
    for t_ns, _, log_time, kind, robot, msg in events:
        if kind == 'ground_truth':
            log_times[t_ns] = max(log_times.get(t_ns, 0), log_time)
            if gate.truth(robot, t_ns, msg):
                for j, truth in gate.payloads.items():   # exactly that step's poses
                    fs.on_truth(state, j, truth)
                transforms = fs.frame_transforms(state, t_ns, frame)
                steps.append((log_times.pop(t_ns), t_ns, {
                    fs.TOPIC_SCENE: fs.scene_update(settings, state, t_ns, frame),
                    fs.TOPIC_TRANSFORMS: transforms,
                    '/tf': _tf_message(transforms),
                    fs.TOPIC_TEAM: fs.team_series(state, t_ns, sensing_range),
                    fs.TOPIC_SAFETY: fs.team_safety(state, t_ns),
                    '/wasser/markers': _marker_array(settings, state, t_ns, frame)}))
        else:
            fs.ON_INPUT[kind](state, msg)
    return steps


def add_scene(path) -> int:
    """Add the scene topics to the bag at ``path`` (a run folder or bag); return its steps.

    The MCAP file is rewritten (every other record copied as it is, ``metadata.yaml``
    with it), in a scratch folder beside it first, so a failure leaves the bag as it was.

    Raises
    ------
    BagError
        When the bag cannot be read or has no complete step to draw.
    """
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    from wasser_eval.bag import _custom_from_mcap_metadata, _recovered_connection
    path = resolve_bag_path(path)
    bag = read_bag(path, _INPUTS)
    steps = draw_steps(bag)
    if not steps:
        raise BagError(f'{path}: no step with every robot\'s ground truth to draw')
    mcaps = sorted(Path(path).glob('*.mcap'))
    if len(mcaps) != 1:
        raise BagError(f'{path}: expected one .mcap file, found {len(mcaps)}')
    source = mcaps[0]
    typestore = scene_typestore()
    scratch = Path(path) / '.drawing'
    shutil.rmtree(scratch, ignore_errors=True)
    target = scratch / source.stem
    writer = Writer(target, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    try:
        added = {topic: writer.add_connection(topic, msgtype, typestore=typestore,
                                              serialization_format='cdr')
                 for topic, msgtype in SCENE_TOPICS.items()}
        pending = [(log_time, topic, typestore.serialize_cdr(
            to_ros(typestore, SCENE_TOPICS[topic], plain), SCENE_TOPICS[topic]))
            for log_time, _, messages in steps for topic, plain in messages.items()]
        pending.sort(key=lambda p: p[0])
        k = 0
        schemas, connections, custom = {}, {}, {}
        copy_types = get_typestore(Stores.EMPTY)
        with source.open('rb') as stream:
            for record in StreamReader(stream, record_size_limit=1 << 31).records:
                if isinstance(record, Schema):
                    schemas.setdefault(record.id, record)
                elif isinstance(record, Channel) and record.id not in connections:
                    connections[record.id] = (None if record.topic in SCENE_TOPICS else
                                              _recovered_connection(
                                                  writer, copy_types, record,
                                                  schemas.get(record.schema_id)))
                elif isinstance(record, Message):
                    connection = connections.get(record.channel_id)
                    while k < len(pending) and pending[k][0] <= record.log_time:
                        writer.write(added[pending[k][1]], pending[k][0], pending[k][2])
                        k += 1
                    if connection is not None:
                        writer.write(connection, record.log_time, record.data)
                elif isinstance(record, Metadata) and record.name == 'rosbag2':
                    custom.update(_custom_from_mcap_metadata(record.metadata))
        for log_time, topic, data in pending[k:]:
            writer.write(added[topic], log_time, data)
        for key, value in {**custom, **bag.custom_data}.items():
            writer.set_custom_data(key, value)
        writer.set_custom_data('wasser.scene', f'{len(steps)} steps drawn by '
                                               'wasser_eval.foxglove_bag')
        writer.close()
    except BaseException:
        writer.abort()
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    os.replace(target / source.name, source)
    os.replace(target / 'metadata.yaml', Path(path) / 'metadata.yaml')
    shutil.rmtree(scratch, ignore_errors=True)
    return len(steps)
