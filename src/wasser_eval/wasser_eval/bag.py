"""Wasser's bags: rosbag2 directories holding one MCAP file, written durably and read back.

A bag is what ``ros2 bag record -s mcap`` makes (``metadata.yaml`` plus ``<name>.mcap``,
full message definitions in the MCAP schemas), so ``rosbags``, the ``mcap`` readers,
``ros2 bag`` and Foxglove open it.  Three Wasser additions make a bag describe itself
and survive a killed recorder:

* ``custom_data['wasser.scenario']`` in ``metadata.yaml`` holds the scenario YAML text,
  and ``scenario.yaml`` beside the MCAP file holds the same text from the first second
  on (``metadata.yaml`` is only written when the recording closes);
* :class:`BagWriter` closes the pending MCAP chunk and hands it to the OS on every
  :meth:`BagWriter.flush`, so a SIGKILL loses only what arrived since the last flush;
* :func:`recover_bag` rewrites a bag whose recorder died (an MCAP file without summary
  or footer and no ``metadata.yaml``) into a complete one, keeping every whole chunk.

No rclpy here: the recorder node feeds :class:`BagWriter` with serialized messages, and
evaluation code reads bags with :func:`read_bag` without a ROS environment.
"""
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import yaml
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, Nodetype, Qos
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

#: custom_data key (metadata.yaml) of the scenario YAML text.
SCENARIO_KEY = 'wasser.scenario'
#: Topic on which a run may publish its scenario (std_msgs/msg/String, transient local).
SCENARIO_TOPIC = '/wasser/scenario'
#: Sidecar file in the bag directory with the scenario text, written when recording starts.
SCENARIO_FILE = 'scenario.yaml'
#: custom_data key set by :func:`recover_bag`.
RECOVERED_KEY = 'wasser.recovered'

_METADATA = 'metadata.yaml'
_RECOVERY_DIR = '.recovering'
_IDL_SEPARATOR = '=' * 80 + '\n'


class BagError(Exception):
    """A path is not a readable Wasser/rosbag2 bag, or a bag cannot be written."""


# --------------------------------------------------------------------------- types

def wasser_msg_dir() -> Optional[Path]:
    """Folder with wasser_msgs' ``.msg`` files: the source tree's, else the installed one.

    Returns ``None`` when neither exists (reading bags still works from the definitions
    stored in them).
    """
    source = Path(__file__).resolve().parents[2] / 'wasser_msgs' / 'msg'
    if source.is_dir():
        return source
    share = _share_directory('wasser_msgs')
    if share is not None and (share / 'msg').is_dir():
        return share / 'msg'
    return None


def wasser_typestore(msg_dir: Optional[Path] = None):
    """Return a rosbags typestore with ROS 2 Jazzy's types and wasser_msgs' messages.

    Parameters
    ----------
    msg_dir : path, optional
        Folder with ``<Name>.msg`` files of package ``wasser_msgs``; default
        :func:`wasser_msg_dir`.  The recorder passes the installed share folder.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    msg_dir = Path(msg_dir) if msg_dir is not None else wasser_msg_dir()
    if msg_dir is not None:
        types = {}
        for path in sorted(msg_dir.glob('*.msg')):
            types.update(get_types_from_msg(path.read_text(), f'wasser_msgs/msg/{path.stem}'))
        typestore.register(types)
    return typestore


def installed_definition(msgtype: str) -> Optional[Path]:
    """Path of the installed ``.msg`` file of ``msgtype`` (``pkg/msg/Name``), if any."""
    parts = msgtype.split('/')
    if len(parts) != 3:
        return None
    share = _share_directory(parts[0])
    if share is None:
        return None
    path = share / parts[1] / f'{parts[2]}.msg'
    return path if path.is_file() else None


def ensure_type(typestore, msgtype: str,
                locate: Callable[[str], Optional[Path]] = installed_definition):
    """Register ``msgtype`` and every type it refers to, from ``.msg`` files found by ``locate``.

    Types already in ``typestore`` are kept.  Raises :class:`BagError` when a definition
    cannot be found, so the caller can skip the topic with a clear message.
    """
    pending, seen = [msgtype], set()
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in typestore.fielddefs:
            path = locate(name)
            if path is None:
                raise BagError(f'no .msg definition found for {name}')
            typestore.register(get_types_from_msg(Path(path).read_text(), name))
        pending.extend(_referenced_types(typestore.fielddefs[name]))


def _referenced_types(fielddef) -> Iterable[str]:
    _, fields = fielddef
    for _, (nodetype, detail) in fields:
        if nodetype == Nodetype.NAME:
            yield detail
        elif nodetype in (Nodetype.ARRAY, Nodetype.SEQUENCE) and detail[0][0] == Nodetype.NAME:
            yield detail[0][1]


def _share_directory(package: str) -> Optional[Path]:
    try:
        from ament_index_python.packages import (PackageNotFoundError,
                                                 get_package_share_directory)
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(package))
    except (PackageNotFoundError, ValueError, LookupError):
        return None


# --------------------------------------------------------------------------- writing

class BagWriter:
    """Write a rosbag2/MCAP bag from serialized messages, durable at every :meth:`flush`.

    rosbags' MCAP writer keeps the open chunk (and every schema and channel added since the
    last chunk) in memory until the chunk reaches 1 MiB or the bag closes.  :meth:`flush`
    closes the pending chunk early and flushes the file, so what was written before it is
    in the OS and survives the death of the process (not a power cut: no fsync).  A bag
    whose writer never reached :meth:`close` has no ``metadata.yaml`` and no MCAP summary;
    :func:`recover_bag` completes it.

    Parameters
    ----------
    path : path
        Bag directory to create; it must not exist or be an empty directory.
    typestore : rosbags Typestore
        Knows every message type that :meth:`add_topic` will be given; their full
        definitions are stored in the bag.
    scenario_yaml : str
        Scenario description stored as ``custom_data['wasser.scenario']`` and, at once,
        in the sidecar ``scenario.yaml``.
    custom_data : dict of str to str, optional
        More ``metadata.yaml`` custom data.
    """

    def __init__(self, path, typestore, scenario_yaml: str = '',
                 custom_data: Optional[Dict[str, str]] = None):
        self.path = Path(path)
        if self.path.exists():
            if not self.path.is_dir() or any(self.path.iterdir()):
                raise BagError(f'output {str(self.path)!r} exists and is not empty: '
                               'refusing to write a bag into it')
            self.path.rmdir()  # rosbags' Writer creates the directory itself
        self._typestore = typestore
        self._writer = Writer(self.path, version=Writer.VERSION_LATEST,
                              storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        storage = self._writer.storage
        if not all(hasattr(storage, name) for name in ('close_chunk', 'chunk', 'bio')):
            self._writer.abort()
            raise BagError('this rosbags version has no MCAP chunk/file attributes that '
                           'BagWriter.flush needs (written against rosbags 0.11)')
        self._storage = storage
        self._counts: Dict[str, int] = {}
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, value)
        if scenario_yaml:
            self._writer.set_custom_data(SCENARIO_KEY, scenario_yaml)
            _write_atomically(self.path / SCENARIO_FILE, scenario_yaml)

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> Connection:
        """Add a topic (one connection) and return the handle :meth:`write` takes."""
        connection = self._writer.add_connection(topic, msgtype, typestore=self._typestore,
                                                 serialization_format='cdr',
                                                 offered_qos_profiles=list(offered_qos))
        self._counts.setdefault(topic, 0)
        return connection

    def write(self, connection: Connection, log_time_ns: int, rawdata: bytes):
        """Append one CDR-serialized message with its log (receive) time [ns]."""
        self._writer.write(connection, log_time_ns, rawdata)
        self._counts[connection.topic] += 1

    def flush(self):
        """Put every message written so far into a closed chunk in the OS's hands."""
        if self._storage.chunk.msgs:
            self._storage.close_chunk()
        self._storage.bio.flush()

    def close(self) -> Dict[str, int]:
        """Write the MCAP summary and ``metadata.yaml``; return the messages per topic."""
        self._writer.close()
        return dict(self._counts)

    @property
    def counts(self) -> Dict[str, int]:
        """Messages written per topic so far."""
        return dict(self._counts)


def _write_atomically(path: Path, text: str):
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(text, 'utf8')
    os.replace(tmp, path)


# --------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class BagTopic:
    """One recorded topic: its type, message count and full message definition."""

    name: str
    msgtype: str
    count: int
    definition: str


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: ``msg`` is a rosbags dataclass with the ROS field names."""

    topic: str
    log_time_ns: int
    msg: Any


class BagData:
    """Everything :func:`read_bag` found in a bag; messages are deserialized on first use."""

    def __init__(self, path: Path, topics: Dict[str, BagTopic], custom_data: Dict[str, str],
                 raw: Dict[str, List[Tuple[int, bytes]]], typestore):
        self.path = path
        #: Recorded topics by name.
        self.topics = topics
        #: ``custom_data`` of ``metadata.yaml`` (of the MCAP's rosbag2 record for a bare file).
        self.custom_data = custom_data
        self._raw = raw
        self._typestore = typestore
        self._cache: Dict[str, List[BagMessage]] = {}

    @property
    def counts(self) -> Dict[str, int]:
        """Messages per topic."""
        return {name: topic.count for name, topic in self.topics.items()}

    @property
    def message_definitions(self) -> Dict[str, str]:
        """Full message definition stored in the bag, per message type."""
        return {topic.msgtype: topic.definition for topic in self.topics.values()}

    @property
    def scenario_yaml(self) -> Optional[str]:
        """Scenario text: custom data, else the last message on ``/wasser/scenario``."""
        text = self.custom_data.get(SCENARIO_KEY)
        if text:
            return text
        if SCENARIO_TOPIC in self._raw and self._raw[SCENARIO_TOPIC]:
            return self.topic_messages(SCENARIO_TOPIC)[-1].msg.data or None
        return None

    @property
    def scenario(self) -> Optional[dict]:
        """The scenario as a dict, or ``None`` when the bag carries none."""
        text = self.scenario_yaml
        if text is None:
            return None
        try:
            scenario = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise BagError(f'{self.path}: the stored scenario is not valid YAML: {err}') from None
        if not isinstance(scenario, dict):
            raise BagError(f'{self.path}: the stored scenario is not a YAML mapping')
        return scenario

    def topic_messages(self, topic: str) -> List[BagMessage]:
        """Messages of one topic in log-time order (empty for an unknown topic)."""
        if topic not in self._cache:
            msgtype = self.topics[topic].msgtype if topic in self.topics else None
            messages = []
            for log_time, rawdata in self._raw.get(topic, ()):
                try:
                    msg = self._typestore.deserialize_cdr(rawdata, msgtype)
                except Exception as err:  # rosbags raises several kinds on bad CDR
                    raise BagError(f'{self.path}: cannot deserialize a {msgtype} on {topic} '
                                   f'at {log_time} ns: {err}') from None
                messages.append(BagMessage(topic, log_time, msg))
            self._cache[topic] = messages
        return self._cache[topic]

    def messages(self, topic_regex: str = '.*') -> List[BagMessage]:
        """Messages of every topic whose full name matches ``topic_regex``, in log-time order."""
        pattern = re.compile(topic_regex)
        merged = [m for name in sorted(self._raw) if pattern.fullmatch(name)
                  for m in self.topic_messages(name)]
        merged.sort(key=lambda m: m.log_time_ns)
        return merged


def resolve_bag_path(path) -> Path:
    """The bag of ``path``: ``path`` itself, or ``path/bag`` for a ``wasser run`` folder.

    A run folder (what ``wasser run`` prints as ``output in ...``) holds its bag in
    ``bag/``; a folder that is itself a bag, or holds an MCAP file, is taken as it is.
    """
    path = Path(path)
    inner = path / 'bag'
    if (path.is_dir() and not (path / _METADATA).is_file() and not list(path.glob('*.mcap'))
            and inner.is_dir()):
        return inner
    return path


def read_bag(path, topic_regex: str = '.*') -> BagData:
    """Read a bag (directory, or a bare ``.mcap`` file) recorded by Wasser or ``ros2 bag``.

    Parameters
    ----------
    path : path
        Bag directory with ``metadata.yaml``, one ``.mcap`` file, or a ``wasser run``
        folder (its ``bag/``, see :func:`resolve_bag_path`).
    topic_regex : str
        Load only the messages of topics whose full name matches; every topic is still
        listed in :attr:`BagData.topics`.

    Raises
    ------
    BagError
        The path is no bag, a bag this reader cannot open (a ROS 1 bag, another tool's
        directory, a truncated or corrupt MCAP file), or a recording that never closed
        (then the message says to run :func:`recover_bag`).
    """
    path = resolve_bag_path(path)
    custom_data: Dict[str, str] = {}
    if not path.exists():
        raise BagError(f'{str(path)!r} does not exist')
    if path.is_dir():
        if not (path / _METADATA).is_file():
            if list(path.glob('*.mcap')):
                raise BagError(f'{str(path)!r} has an MCAP file but no metadata.yaml: its '
                               'recorder did not close it; run '
                               'wasser_eval.bag.recover_bag(path) first')
            raise BagError(f'{str(path)!r} is not a rosbag2 bag (no metadata.yaml)')
        custom_data = _custom_data(path)
    elif path.suffix != '.mcap':
        raise BagError(f'{str(path)!r} is not a rosbag2 bag: expected a bag directory or an '
                       '.mcap file')
    else:
        custom_data = _custom_data_in_mcap(path)
    pattern = re.compile(topic_regex)
    try:
        with AnyReader([path], default_typestore=wasser_typestore()) as reader:
            topics = {name: BagTopic(name, info.msgtype or '', info.msgcount,
                                     info.msgdef.data if info.msgdef else '')
                      for name, info in reader.topics.items()}
            wanted = [c for c in reader.connections if pattern.fullmatch(c.topic)]
            raw: Dict[str, List[Tuple[int, bytes]]] = {c.topic: [] for c in wanted}
            if wanted:
                for connection, log_time, rawdata in reader.messages(connections=wanted):
                    raw[connection.topic].append((log_time, bytes(rawdata)))
            typestore = reader.typestore
    except BagError:
        raise
    except Exception as err:  # rosbags raises many kinds on foreign or damaged files
        raise BagError(f'{str(path)!r} is not a readable rosbag2 bag: '
                       f'{type(err).__name__}: {err}') from None
    return BagData(path, topics, custom_data, raw, typestore)


def _custom_data(path: Path) -> Dict[str, str]:
    try:
        info = yaml.safe_load((path / _METADATA).read_text())['rosbag2_bagfile_information']
    except (OSError, yaml.YAMLError, TypeError, KeyError) as err:
        raise BagError(f'{str(path)!r} has no valid rosbag2 metadata.yaml: '
                       f'{type(err).__name__}: {err}') from None
    custom = info.get('custom_data') if isinstance(info, dict) else None
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


def _custom_data_in_mcap(path: Path) -> Dict[str, str]:
    """custom_data of the rosbag2 metadata record that a closed MCAP file carries."""
    from mcap.reader import make_reader
    try:
        with path.open('rb') as stream:
            for record in make_reader(stream).iter_metadata():
                if record.name == 'rosbag2':
                    return _custom_from_mcap_metadata(record.metadata)
    except Exception:  # not readable: AnyReader below says why
        pass
    return {}


# --------------------------------------------------------------------------- recovery

def recover_bag(path) -> int:
    """Complete a bag whose recorder was killed; return the number of messages it holds.

    Reads the MCAP file record by record up to the first incomplete record (the chunk
    that was being written when the process died is lost; every earlier chunk is kept),
    and writes a complete MCAP file and ``metadata.yaml`` in its place.  The scenario
    comes back from ``scenario.yaml``.  A bag that already opens is left unchanged.

    Raises
    ------
    BagError
        ``path`` is not a directory with exactly one ``.mcap`` file, or the file holds
        nothing recoverable.
    """
    path = Path(path)
    if not path.is_dir():
        raise BagError(f'{str(path)!r} is not a bag directory')
    if (path / _METADATA).is_file():
        try:
            return sum(read_bag(path, topic_regex='(?!)').counts.values())
        except BagError:
            pass  # metadata.yaml present but the bag does not open: rebuild it
    mcaps = sorted(path.glob('*.mcap'))
    if len(mcaps) != 1:
        raise BagError(f'{str(path)!r} must hold exactly one .mcap file to recover, '
                       f'found {len(mcaps)}')
    source = mcaps[0]
    scratch = path / _RECOVERY_DIR
    if scratch.exists():
        shutil.rmtree(scratch)  # left by a recovery that was itself interrupted
    target = scratch / source.stem  # rosbags names the MCAP file after its directory
    try:
        count, custom_data = _copy_complete_records(source, target)
        rebuilt_mcap = target / source.name
        os.replace(rebuilt_mcap, source)
        os.replace(target / _METADATA, path / _METADATA)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return count


def _copy_complete_records(source: Path, target: Path) -> Tuple[int, Dict[str, str]]:
    """Stream ``source``'s schemas, channels and messages into a new bag at ``target``."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    bag_dir = source.parent
    scenario_path = bag_dir / SCENARIO_FILE
    scenario_yaml = scenario_path.read_text() if scenario_path.is_file() else ''
    schemas: Dict[int, Any] = {}
    connections: Dict[int, Connection] = {}
    custom_data: Dict[str, str] = {}
    typestore = get_typestore(Stores.EMPTY)
    writer = Writer(target, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    count = 0
    try:
        with source.open('rb') as stream:
            try:
                for record in StreamReader(stream, record_size_limit=1 << 31).records:
                    if isinstance(record, Schema):
                        schemas.setdefault(record.id, record)
                    elif isinstance(record, Channel) and record.id not in connections:
                        connections[record.id] = _recovered_connection(
                            writer, typestore, record, schemas.get(record.schema_id))
                    elif isinstance(record, Message):
                        connection = connections.get(record.channel_id)
                        if connection is None:
                            raise BagError(f'{source}: a message on unknown channel '
                                           f'{record.channel_id}')
                        writer.write(connection, record.log_time, record.data)
                        count += 1
                    elif isinstance(record, Metadata) and record.name == 'rosbag2':
                        custom_data.update(_custom_from_mcap_metadata(record.metadata))
            except (McapError, EOFError, ValueError, OSError) as err:
                if not connections and not count:
                    raise BagError(f'{source}: nothing recoverable '
                                   f'({type(err).__name__}: {err})') from None
                # The record being written when the recorder died is incomplete: stop here.
        if scenario_yaml and not custom_data.get(SCENARIO_KEY):
            custom_data[SCENARIO_KEY] = scenario_yaml
        custom_data[RECOVERED_KEY] = (f'{count} messages recovered from a recording '
                                      'that did not close')
        for key, value in custom_data.items():
            writer.set_custom_data(key, value)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    return count, custom_data


def _recovered_connection(writer: Writer, typestore, channel, schema) -> Connection:
    if schema is None or not schema.data:
        raise BagError(f'channel {channel.topic} has no message definition: cannot recover it')
    text = schema.data.decode()
    if schema.encoding == 'ros2msg':
        typestore.register(get_types_from_msg(text, schema.name))
    elif schema.encoding == 'ros2idl':
        # Concatenated as '=' * 80, 'IDL: <type>', then the IDL text (as rosbags does).
        parts = ([p.split('\n', 1)[1] for p in text.split(_IDL_SEPARATOR)[1:]]
                 if text.startswith(_IDL_SEPARATOR) else [text])
        for part in parts:
            typestore.register(get_types_from_idl(part))
    else:
        raise BagError(f'channel {channel.topic}: unknown schema encoding {schema.encoding!r}')
    qos = parse_qos(channel.metadata.get('offered_qos_profiles', ''))
    return writer.add_connection(channel.topic, schema.name, msgdef=text,
                                 rihs01=typestore.hash_rihs01(schema.name),
                                 serialization_format=channel.message_encoding,
                                 offered_qos_profiles=qos)


def _custom_from_mcap_metadata(metadata: Dict[str, str]) -> Dict[str, str]:
    try:
        info = yaml.safe_load(metadata.get('serialized_metadata', '')) or {}
        custom = info.get('custom_data') or {}
        return {str(k): str(v) for k, v in custom.items()}
    except (yaml.YAMLError, AttributeError):
        return {}
