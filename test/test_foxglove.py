"""Foxglove: a live run served over the Foxglove WebSocket protocol, read by our own client
(the `websockets` package speaking the protocol, not the SDK's client), and the scene
drawn into the bag, read back by rosbags and by our readers."""
import copy
import json
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from wasser_eval.bag import read_bag
from wasser_eval.foxglove_bag import add_scene, scene_typestore
from wasser_sim.launch import DomainReservation, ProcessGroup, ros_env

ROOT = Path(__file__).resolve().parents[1]
N_ROBOTS, STEPS = 3, 300
#: The replay's speed factor: slow, so that its length does not depend on the recording's.
REPLAY_RATE = 0.25
SUBPROTOCOL = 'foxglove.sdk.v1'
CHANNELS = {'/wasser/scene': 'foxglove.SceneUpdate',
            '/wasser/transforms': 'foxglove.FrameTransforms',
            '/wasser/team': 'wasser.TeamSeries', '/wasser/safety': 'wasser.TeamSafety'}
_PORT_RE = re.compile(r'on ws://127\.0\.0\.1:(\d+) ')
# Binary server opcodes of the protocol.
MESSAGE_DATA, TIME = 0x01, 0x02


class FoxgloveClient:
    """A minimal client of the Foxglove WebSocket protocol (JSON control, binary data)."""

    def __init__(self, ws):
        self.ws = ws
        self.server_info = None
        self.channels = {}          # topic -> advertised channel
        self.subscriptions = {}     # subscription id -> topic
        self.messages = {}          # topic -> [(log time ns, decoded JSON)]
        self.times = []             # server time broadcasts [ns]

    def receive(self, timeout: float) -> bool:
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return True
        except ConnectionClosed:
            return False
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg['op'] == 'serverInfo':
                self.server_info = msg
            elif msg['op'] == 'advertise':
                for channel in msg['channels']:
                    self.channels[channel['topic']] = channel
        elif frame[0] == MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from('<IQ', frame, 1)
            topic = self.subscriptions[sub_id]
            self.messages.setdefault(topic, []).append((log_time, json.loads(frame[13:])))
        elif frame[0] == TIME:
            self.times.append(struct.unpack_from('<Q', frame, 1)[0])
        return True

    def subscribe(self, topics):
        subs = []
        for k, topic in enumerate(topics, start=1):
            self.subscriptions[k] = topic
            subs.append({'id': k, 'channelId': self.channels[topic]['id']})
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))


def wait_for_port(log: Path, proc, timeout: float) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists():
            found = _PORT_RE.search(log.read_text(errors='replace'))
            if found:
                return int(found.group(1))
        assert proc.poll() is None, 'the run ended before its Foxglove server listened'
        time.sleep(0.05)
    pytest.fail(f'no Foxglove server in {log} after {timeout} s')


def watch(port: int, proc, timeout: float) -> FoxgloveClient:
    """Connect, subscribe to every channel, and read until the run ends (or timeout)."""
    with connect(f'ws://127.0.0.1:{port}', subprotocols=[SUBPROTOCOL], open_timeout=10,
                 max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        client = FoxgloveClient(ws)
        deadline = time.monotonic() + timeout
        while len(client.channels) < len(CHANNELS) and time.monotonic() < deadline:
            assert client.receive(1.0), 'the server closed before it advertised its channels'
        client.subscribe(sorted(CHANNELS))
        while time.monotonic() < deadline and proc.poll() is None:
            if not client.receive(0.5):
                break
        # What the server sent before it stopped is still to be read: read to the close.
        while time.monotonic() < deadline and client.receive(0.5):
            pass
    return client


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    """``wasser run --foxglove 0`` with a client watching it; (run folder, client)."""
    out = tmp_path_factory.mktemp('foxglove') / 'run'
    reservation = DomainReservation()
    group = ProcessGroup(env=ros_env(reservation.domain_id), grace_s=10.0)
    try:
        run = group.start('wasser_run', [
            sys.executable, str(ROOT / 'scripts' / 'wasser'), 'run', '--robots', str(N_ROBOTS),
            '--steps', str(STEPS), '--seed', '3', '--out', str(out), '--foxglove', '0',
            '--domain-id', str(reservation.domain_id)], expected_exit=True)
        # A recorded run is served by its recorder: no viewer process of its own.
        port = wait_for_port(out / 'logs' / 'recorder.log', run.popen, 90)
        client = watch(port, run.popen, 180)
        assert run.popen.wait(timeout=120) == 0
        assert not (out / 'logs' / 'foxglove.log').exists()
        yield out, client
    finally:
        group.stop()
        reservation.release()


def truth_by_stamp(bag_dir):
    bag = read_bag(bag_dir, r'/robot_\d+/ground_truth')
    out = {}
    for i in range(N_ROBOTS):
        for m in bag.topic_messages(f'/robot_{i}/ground_truth'):
            s = m.msg.header.stamp
            out[(i, s.sec * 10**9 + s.nanosec)] = m.msg.pose.pose.position
    return out


@pytest.mark.timeout(400)
def test_a_live_run_serves_its_channels_with_their_schemas(live_run):
    _, client = live_run
    assert client.server_info is not None and 'time' in client.server_info['capabilities']
    for topic, schema_name in CHANNELS.items():
        channel = client.channels[topic]
        assert channel['encoding'] == 'json' and channel['schemaEncoding'] == 'jsonschema'
        assert channel['schemaName'] == schema_name
        assert json.loads(channel['schema'])['title'] == schema_name


@pytest.mark.timeout(400)
def test_live_scene_robots_stand_where_the_bag_says(live_run):
    out, client = live_run
    truth = truth_by_stamp(out / 'bag')
    scenes = client.messages.get('/wasser/scene', [])
    # The node draws at most max_rate (20) steps per second of wall time, so how many
    # scenes a client gets depends on the machine's speed; each one must be exact.
    assert len(scenes) >= 3, f'only {len(scenes)} scenes received'
    dt_ns = round(0.033 * 1e9)
    for log_time, scene in scenes:
        robots = {e['id']: e for e in scene['entities'] if e['id'].startswith('robot_')}
        assert sorted(robots) == [f'robot_{i}' for i in range(N_ROBOTS)]
        for i in range(N_ROBOTS):
            entity = robots[f'robot_{i}']
            t = entity['timestamp']
            assert t['sec'] * 10**9 + t['nsec'] == log_time and log_time % dt_ns == 0
            p = entity['cylinders'][0]['pose']['position']
            position = truth[(i, log_time)]
            assert (p['x'], p['y']) == (position.x, position.y)
            assert entity['frame_id'] == 'map'
    # Sim time drives the server's clock: every broadcast time is a step's stamp.
    assert client.times and all(t % dt_ns == 0 and t <= STEPS * dt_ns for t in client.times)
    frames = client.messages['/wasser/transforms'][-1][1]['transforms']
    assert [f['child_frame_id'] for f in frames] == [f'robot_{i}' for i in range(N_ROBOTS)]
    series = client.messages['/wasser/team'][-1][1]
    assert len(series['speeds']) == N_ROBOTS and series['min_pair_distance'] > 0
    assert series['hcost'] > 0 and series['lambda2'] > 0
    table = client.messages['/wasser/safety'][-1][1]['robots']
    assert sorted(r['robot'] for r in table) == list(range(N_ROBOTS))


@pytest.mark.timeout(400)
def test_the_bag_carries_the_scene_tf_and_markers_from_step_0(live_run):
    out, _ = live_run
    bag_dir = out / 'bag'
    truth = truth_by_stamp(bag_dir)
    stamps = sorted({t for (_, t) in truth})
    with AnyReader([bag_dir]) as reader:      # rosbags alone, from the stored definitions
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types['/wasser/scene'] == 'foxglove_msgs/msg/SceneUpdate'
        assert types['/tf'] == 'tf2_msgs/msg/TFMessage'
        assert types['/wasser/markers'] == 'visualization_msgs/msg/MarkerArray'
        wanted = [c for c in reader.connections if c.topic in ('/wasser/scene', '/tf',
                                                               '/wasser/markers')]
        got = {'/wasser/scene': [], '/tf': [], '/wasser/markers': []}
        for connection, _, raw in reader.messages(connections=wanted):
            got[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    assert len(got['/wasser/scene']) == len(got['/tf']) == len(stamps) == STEPS + 1

    def ns(t):
        return t.sec * 10**9 + t.nanosec
    for k, (scene, tf, markers) in enumerate(zip(*got.values())):
        robots = {e.id: e for e in scene.entities if e.id.startswith('robot_')}
        for i in range(N_ROBOTS):
            position = truth[(i, stamps[k])]
            c = robots[f'robot_{i}'].cylinders[0].pose.position
            assert (c.x, c.y) == (position.x, position.y)
            transform = tf.transforms[i]
            assert ns(transform.header.stamp) == stamps[k]
            assert transform.header.frame_id == 'map'
            assert transform.child_frame_id == f'robot_{i}'
            assert transform.transform.translation.x == position.x
        drawn = [m for m in markers.markers if m.ns == 'robots']
        assert len(drawn) == N_ROBOTS, f'marker array {k} has {len(drawn)} robots'
        assert ns(markers.markers[0].header.stamp) == stamps[k]
    # Our readers still read the bag, and the run folder stands for it.
    score = subprocess.run([sys.executable, str(ROOT / 'scripts' / 'wasser'), 'score',
                            '--json', str(out)], capture_output=True, text=True, timeout=120)
    assert score.returncode == 0, score.stderr
    assert json.loads(score.stdout)['steps'] == STEPS


def test_drawing_twice_replaces_the_scene(live_run, tmp_path):
    import shutil
    out, _ = live_run
    copy = tmp_path / 'bag'
    shutil.copytree(out / 'bag', copy)
    before = read_bag(copy, '(?!)').counts
    assert add_scene(copy) == STEPS + 1
    after = read_bag(copy, '(?!)').counts
    assert after == before
    assert 'foxglove_msgs/msg/SceneUpdate' in scene_typestore().fielddefs


@pytest.mark.timeout(400)
def test_replay_serves_a_bag_to_foxglove(live_run, tmp_path):
    out, _ = live_run
    reservation = DomainReservation()
    log = tmp_path / 'replay.log'
    group = ProcessGroup(env=ros_env(reservation.domain_id), grace_s=10.0,
                         log_dir=str(tmp_path))
    try:
        replay = group.start('replay', [
            sys.executable, str(ROOT / 'scripts' / 'wasser'), 'replay', str(out),
            '--foxglove', '0', '--wait-timeout', '60', '--rate', str(REPLAY_RATE),
            '--topics', r'/robot_\d+/.*', '/wasser/scenario'], expected_exit=True)
        port = wait_for_port(log, replay.popen, 60)
        client = watch(port, replay.popen, 120)
        assert replay.popen.wait(timeout=60) == 0
    finally:
        group.stop()
        reservation.release()
    truth = truth_by_stamp(out / 'bag')
    scenes = client.messages.get('/wasser/scene', [])
    # The server draws at most 20 steps a second of the replay's wall time; the bag's
    # (a lockstep run's) own time is its recording's, a second or two for these steps on
    # a fast machine: slowed down REPLAY_RATE times, hundreds of steps could be drawn.
    served = re.search(r'served (\d+) steps to Foxglove', log.read_text())
    assert served is not None, log.read_text()[-2000:]
    # Every served step reaches the client, but for a few at the ends: one drawn while
    # the subscription of the scene had not yet taken, those still queued at the stop.
    assert int(served.group(1)) - 5 <= len(scenes) <= int(served.group(1))
    assert len(scenes) >= 20, len(scenes)
    for log_time, scene in scenes:
        for e in scene['entities']:
            if e['id'].startswith('robot_'):
                p = e['cylinders'][0]['pose']['position']
                position = truth[(int(e['id'][6:]), log_time)]
                assert (p['x'], p['y']) == (position.x, position.y)
    dt_ns = round(0.033 * 1e9)
    assert client.times and all(t % dt_ns == 0 for t in client.times)


def test_the_layout_is_generated_and_names_served_topics():
    import importlib.util
    from wasser_eval.foxglove_scene import SCHEMAS
    path = ROOT / 'docs' / 'foxglove' / 'make_layout.py'
    spec = importlib.util.spec_from_file_location('make_layout', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    committed = (ROOT / 'docs' / 'foxglove' / 'wasser.json').read_text()
    assert committed == module.layout().to_json() + '\n', 'rerun docs/foxglove/make_layout.py'
    text = json.dumps(json.loads(committed))
    used = set(re.findall(r'"(/wasser/\w+)', text))
    assert {'/wasser/scene', '/wasser/team', '/wasser/safety'} <= used
    assert used <= set(SCHEMAS) | {'/wasser/markers'}
    for field in re.findall(r'/wasser/team\.(\w+)', text):
        assert field in SCHEMAS['/wasser/team']['properties'], field
    assert '"panelType":"ThreeDee"' in committed and '"panelType":"Table"' in committed


# -- Reading fields straight from the CDR bytes (what the live node decodes) ------------

def _filled(msg, rng):
    """``msg`` with every field random: strings and sequences of random lengths, so that
    every alignment case of the walk comes up."""
    from rosidl_parser import definition as idl
    for name, t in zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES):
        if isinstance(t, idl.NamespacedType):
            _filled(getattr(msg, name), rng)
        elif isinstance(t, idl.AbstractString):
            setattr(msg, name, 'ab' * rng.randrange(0, 7))
        elif isinstance(t, idl.AbstractSequence) and \
                isinstance(t.value_type, idl.AbstractString):
            setattr(msg, name, ['c' * rng.randrange(0, 6) for _ in range(rng.randrange(0, 4))])
        elif isinstance(t, (idl.Array, idl.AbstractSequence)):
            n = t.size if isinstance(t, idl.Array) else rng.randrange(0, 6)
            kind = t.value_type.typename
            setattr(msg, name, [rng.random() if kind in ('double', 'float') else
                                rng.random() < 0.5 if kind == 'boolean' else
                                rng.randrange(0, 200) for _ in range(n)])
        elif t.typename == 'boolean':
            setattr(msg, name, rng.random() < 0.5)
        elif t.typename in ('double', 'float'):
            setattr(msg, name, rng.random() * 10 - 5)
        else:
            setattr(msg, name, rng.randrange(0, 200))
    return msg


def _field(msg, path):
    for name in path.split('.'):
        msg = getattr(msg, name)
    return msg if isinstance(msg, (str, bool, int, float)) else tuple(msg)


_CDR_TYPES = ['wasser_msgs/SafetyStatus', 'wasser_msgs/Belief', 'wasser_msgs/Detections',
              'wasser_msgs/TeamBeliefs', 'nav_msgs/Odometry', 'sensor_msgs/CameraInfo',
              'sensor_msgs/JointState', 'geometry_msgs/Twist',
              'geometry_msgs/PoseWithCovarianceStamped']


@pytest.mark.parametrize('type_name', _CDR_TYPES)
def test_cdr_reader_reads_every_field_as_deserialization_does(type_name):
    """Every field, alone and all together in either order, equals what
    deserialize_message gives (CameraInfo: a sequence and strings before fixed arrays)."""
    import importlib
    import random
    from rclpy.serialization import serialize_message
    from wasser_agent.cdr import CdrReader, StampReader, _leaves
    package, name = type_name.split('/')
    cls = getattr(importlib.import_module(f'{package}.msg'), name)
    paths = [path for path, _ in _leaves(cls)]
    readers = [CdrReader(cls, [path]) for path in paths]
    readers += [CdrReader(cls, paths), CdrReader(cls, paths[::-1])]
    stamp = StampReader(cls) if 'header.stamp.sec' in paths else None
    rng = random.Random(7)
    for _ in range(100):
        msg = _filled(cls(), rng)
        raw = serialize_message(msg)
        for reader in readers:
            assert reader.values(raw) == tuple(_field(msg, p) for p in reader.paths)
        if stamp is not None:
            assert stamp(raw) == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


@pytest.mark.parametrize('type_name', _CDR_TYPES)
def test_cdr_writer_writes_the_bytes_serialization_writes(type_name):
    """Random messages (strings and sequences of every length, so every alignment):
    the writer's bytes deserialize to the message, and the reader reads them back.
    They are serialize_message's but for the padding, which rclpy leaves uninitialised
    (the writer zeroes it), and for the trailing bytes rclpy's buffer sometimes has
    past the last field (an empty sequence's estimate)."""
    import importlib
    import random
    from rclpy.serialization import deserialize_message, serialize_message
    from rosidl_parser import definition as idl
    from wasser_agent.cdr import CdrReader, CdrWriter, _leaves
    package, name = type_name.split('/')
    cls = getattr(importlib.import_module(f'{package}.msg'), name)
    writer = CdrWriter(cls)
    fixed = {path for path, t in _leaves(cls) if isinstance(t, idl.Array)}
    reader = CdrReader(cls, writer.paths)
    rng = random.Random(11)
    for _ in range(100):
        msg = _filled(cls(), rng)
        values = []
        for path in writer.paths:
            value = _field(msg, path)
            values.extend(value) if path in fixed else values.append(value)
        raw = writer.pack(values)
        theirs = bytes(serialize_message(msg))
        assert deserialize_message(raw, cls) == msg and len(raw) <= len(theirs)
        assert raw[:4] == theirs[:4]
        assert reader.values(raw) == tuple(_field(msg, p) for p in writer.paths)
        assert writer.pack_fields({p: _field(msg, p) for p in writer.paths}) == raw
    with pytest.raises(ValueError, match='values for'):
        writer.pack(values + [0])
    with pytest.raises(KeyError):
        writer.pack_fields({p: _field(msg, p) for p in writer.paths[1:]})


@pytest.mark.parametrize('type_name', _CDR_TYPES)
def test_the_compiled_reader_reads_damaged_bytes_as_the_walk(type_name):
    """Truncated, overwritten and padded bytes: the compiled reader gives the walk's
    values, or raises where the walk raises (one of READ_ERRORS, the same class)."""
    import importlib
    import random
    from rclpy.serialization import serialize_message
    from wasser_agent.cdr import READ_ERRORS, CdrReader, _leaves
    package, name = type_name.split('/')
    cls = getattr(importlib.import_module(f'{package}.msg'), name)
    reader = CdrReader(cls, [path for path, _ in _leaves(cls)])
    rng = random.Random(13)

    def read(f, raw):
        try:
            return f(raw)
        except READ_ERRORS as exc:
            return type(exc)
    errors = 0
    for _ in range(150):
        raw = bytearray(serialize_message(_filled(cls(), rng)))
        how = rng.random()
        if how < 0.4:
            raw = raw[:rng.randrange(len(raw))]
        elif how < 0.8:
            for _ in range(rng.randrange(1, 5)):
                raw[rng.randrange(4, len(raw))] = rng.randrange(256)
        else:
            raw += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
        walked = read(reader._walk, bytes(raw))
        errors += isinstance(walked, type)
        # (repr: a damaged double may read as a NaN, which equals nothing)
        assert repr(read(reader.values, bytes(raw))) == repr(walked)
    assert errors > 10          # the damage did reach the error paths


def test_a_pose_array_packed_and_read_is_rclpys():
    """pose_array_bytes is serialize_message's PoseArray (what rclpy reads back, its
    length; frame ids of every length mod 4, 0-60 poses), read_pose_array reads rclpy's
    bytes back, and bytes cut short are refused as READ_ERRORS."""
    import random
    from geometry_msgs.msg import Pose, PoseArray
    from rclpy.serialization import deserialize_message, serialize_message
    from wasser_agent.cdr import READ_ERRORS, pose_array_bytes, read_pose_array
    rng = random.Random(3)
    for k in range(40):
        msg = PoseArray()
        msg.header.stamp.sec, msg.header.stamp.nanosec = rng.randrange(2 ** 31), \
            rng.randrange(10 ** 9)
        msg.header.frame_id = 'm' * (k % 7)
        values = []
        for _ in range(rng.choice([0, 1, 2, 7, 60])):
            v = [rng.uniform(-5, 5) for _ in range(7)]
            pose = Pose()
            (pose.position.x, pose.position.y, pose.position.z, pose.orientation.x,
             pose.orientation.y, pose.orientation.z, pose.orientation.w) = v
            msg.poses.append(pose)
            values.append(v)
        theirs = bytes(serialize_message(msg))
        raw = pose_array_bytes(msg.header.stamp.sec, msg.header.stamp.nanosec,
                               msg.header.frame_id, values)
        # (rclpy leaves its padding bytes as they were in memory: not compared)
        assert deserialize_message(raw, PoseArray) == msg and len(raw) == len(theirs)
        assert raw[:4] == theirs[:4]
        sec, nsec, frame, poses = read_pose_array(theirs)
        assert (sec, nsec, frame) == (msg.header.stamp.sec, msg.header.stamp.nanosec,
                                      msg.header.frame_id)
        assert poses.shape == (len(values), 7) and poses.tolist() == values
        if values:
            with pytest.raises(READ_ERRORS):
                read_pose_array(theirs[:-8])
    with pytest.raises(READ_ERRORS):
        read_pose_array(b'\x00\x01\x00\x00' + bytes(3))


def test_cdr_reader_refuses_what_it_cannot_walk():
    from sensor_msgs.msg import PointCloud2
    from wasser_agent.cdr import CdrReader, CdrWriter
    from wasser_msgs.msg import SafetyStatus
    with pytest.raises(ValueError, match='no primitive field'):
        CdrReader(SafetyStatus, ['no_such_field'])
    with pytest.raises(ValueError, match='named twice'):
        CdrReader(SafetyStatus, ['recovery', 'step', 'recovery'])
    with pytest.raises(ValueError, match='no CDR walk'):
        CdrReader(PointCloud2, ['is_bigendian'])     # after a sequence of messages
    with pytest.raises(ValueError, match='no CDR writer'):
        CdrWriter(PointCloud2)
    with pytest.raises(ValueError, match='not plain CDR'):
        CdrReader(SafetyStatus, ['recovery']).values(b'\x00\x07\x00\x00' + bytes(200))


def test_cdr_reader_hands_other_encapsulations_to_its_fallback():
    from rclpy.serialization import serialize_message
    from wasser_agent.cdr import CdrReader
    from wasser_msgs.msg import Detections
    msg = Detections(robot_id=4, ids=[1, 2])
    seen = []

    def fallback(raw, msg_type):
        seen.append(raw[:2])
        return msg
    reader = CdrReader(Detections, ['ids', 'robot_id'], fallback)
    assert reader.values(serialize_message(msg)) == ((1, 2), 4) and not seen
    assert reader.values(b'\x00\x07' + bytes(30)) == ((1, 2), 4) and seen == [b'\x00\x07']


def test_the_node_decodes_the_team_as_the_messages_say():
    """The node's partial decodes give the same team state as whole messages."""
    import random
    from rclpy.serialization import serialize_message
    from wasser_eval import foxglove_node as fn
    from wasser_eval import foxglove_scene as fs
    from nav_msgs.msg import Odometry
    from wasser_msgs.msg import Belief, Detections, SafetyStatus
    rng = random.Random(3)
    whole, partial = fs.TeamState(), fs.TeamState()
    for i in range(4):
        truth, belief = _filled(Odometry(), rng), _filled(Belief(), rng)
        belief.robot_id = i
        detections, safety = _filled(Detections(), rng), _filled(SafetyStatus(), rng)
        detections.robot_id = safety.robot_id = i
        fs.on_truth(whole, i, truth)
        fs.on_belief(whole, belief)
        fs.on_detections(whole, detections)
        fs.on_safety(whole, safety)
        fs.on_truth(partial, i, fn._TRUTH.message(serialize_message(truth)))
        fs.on_belief(partial, fn._BELIEF.message(serialize_message(belief)))
        fs.on_detections(partial, fn._DETECTIONS.message(serialize_message(detections)))
        fs.on_safety(partial, fn._SAFETY.message(serialize_message(safety)), count=False)
        partial.recoveries_total += fn._RECOVERY.values(serialize_message(safety))[0]
    covs = (whole.covs, partial.covs)
    whole.covs = partial.covs = {}
    assert whole == partial
    assert all((covs[0][i] == covs[1][i]).all() for i in covs[0]) and covs[0].keys() == \
        covs[1].keys()


class _Canvas:
    """A TeamServer stand-in: every step is due; each drawing is kept."""

    port, published = 0, 0

    def __init__(self):
        self.drawn = []

    def due(self, t_ns):
        return True

    def draw(self, settings, state, t_ns, frame, sensing_range):
        self.drawn.append((t_ns, copy.deepcopy(state)))


def test_the_live_view_draws_the_same_team_from_bytes_and_from_messages():
    """The recorder feeds serialized bytes, the monitor messages: the same drawings."""
    import random
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message
    from wasser_eval.foxglove_live import LiveView
    from wasser_eval.foxglove_node import RAW_DECODERS
    from wasser_msgs.msg import Belief, Detections, SafetyStatus
    rng = random.Random(5)
    canvases = _Canvas(), _Canvas()
    views = LiveView(canvases[0], 2, RAW_DECODERS), LiveView(canvases[1], 2)
    for step in range(3):
        for i in (1, 0):
            belief, detections = _filled(Belief(), rng), _filled(Detections(), rng)
            safety, truth = _filled(SafetyStatus(), rng), _filled(Odometry(), rng)
            belief.robot_id = detections.robot_id = safety.robot_id = i
            truth.header.stamp.sec, truth.header.stamp.nanosec = step, 0
            for view, wire in zip(views, (serialize_message, lambda m: m)):
                view.feed(f'/robot_{i}/belief', wire(belief))
                view.feed(f'/robot_{i}/detections', wire(detections))
                view.feed(f'/robot_{i}/safety_status', wire(safety))
                view.feed('/wasser/events', wire(belief))            # not a robot's: ignored
                view.feed(f'/robot_{i}/ground_truth', wire(truth))
            expected_recoveries = views[1].state.recoveries_total
    raw, whole = canvases[0].drawn, canvases[1].drawn
    # A step is drawn once both robots' ground truths of it are in, not before.
    assert [t for t, _ in raw] == [t for t, _ in whole] == [0, 10**9, 2 * 10**9]
    for (_, a), (_, b) in zip(raw, whole):
        covs = (a.covs, b.covs)
        a.covs = b.covs = {}
        assert a == b and sorted(a.poses) == [0, 1]
        assert all((covs[0][i] == covs[1][i]).all() for i in (0, 1))
    assert whole[-1][1].recoveries_total == expected_recoveries


@pytest.mark.timeout(400)
def test_a_run_without_a_bag_is_served_by_its_monitor(tmp_path):
    """``--no-record --foxglove``: the monitor serves the scene, and every robot in it
    stands where the reference runner puts it (the lockstep run equals it)."""
    import threading
    import numpy as np
    from wasser_sim.reference import run_reference
    from wasser_sim.scenario import load_scenario
    from wasser_sim.team import run_team
    scenario = load_scenario(n_robots=3, steps=150, seed=2)
    out = tmp_path / 'run'
    got, stop = {}, threading.Event()

    def client():
        log = out / 'logs' / 'monitor.log'
        deadline = time.monotonic() + 120
        while not stop.is_set() and time.monotonic() < deadline:
            found = _PORT_RE.search(log.read_text(errors='replace')) if log.exists() else None
            if found:
                with connect(f'ws://127.0.0.1:{found.group(1)}', subprotocols=[SUBPROTOCOL],
                             open_timeout=10, max_size=None) as ws:
                    c = got['client'] = FoxgloveClient(ws)
                    while len(c.channels) < len(CHANNELS) and c.receive(1.0):
                        pass
                    c.subscribe(['/wasser/scene'])
                    while c.receive(0.5) and not stop.is_set():
                        pass
                return
            time.sleep(0.05)
    watcher = threading.Thread(target=client, daemon=True)
    watcher.start()
    try:
        run_team(scenario, str(out), record=False, monitor=True, foxglove_port=0,
                 progress=False, timeout_s=600, command_timeout=60.0,
                 agent_params={'neighbor_timeout': 60.0})
    finally:
        stop.set()
        watcher.join(10)
    assert not (out / 'logs' / 'foxglove.log').exists()
    scenes = got['client'].messages.get('/wasser/scene', [])
    assert len(scenes) >= 3, f'only {len(scenes)} scenes received'
    reference = run_reference(scenario).positions
    dt_ns = round(scenario.dt * 1e9)
    for log_time, scene in scenes:
        robots = {e['id']: e for e in scene['entities'] if e['id'].startswith('robot_')}
        assert sorted(robots) == ['robot_0', 'robot_1', 'robot_2'] and log_time % dt_ns == 0
        drawn = [[robots[f'robot_{i}']['cylinders'][0]['pose']['position'][c]
                  for c in 'xy'] for i in range(3)]
        assert np.max(np.abs(np.array(drawn) - reference[log_time // dt_ns])) <= 1e-9


def test_a_step_is_drawn_with_its_own_ground_truths():
    """A robot's next step arriving before a teammate's current one does not move it in
    the current step's drawing."""
    from wasser_eval.foxglove_scene import StepGate
    gate = StepGate(2)
    assert not gate.truth(0, 10, 'r0 k10')
    assert not gate.truth(0, 20, 'r0 k20')
    assert gate.truth(1, 10, 'r1 k10')
    assert gate.payloads == {0: 'r0 k10', 1: 'r1 k10'}
    assert not gate.truth(0, 10, 'late') and gate.truth(1, 20, 'r1 k20')
    assert gate.payloads == {0: 'r0 k20', 1: 'r1 k20'}
