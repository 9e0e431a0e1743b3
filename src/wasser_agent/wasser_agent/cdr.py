"""Read fields of, and write, serialized ROS 2 messages (their CDR bytes) directly.

Nodes that subscribe raw keep the bytes they receive and decode only the fields they
use (:class:`CdrReader`); the agents also publish bytes they pack themselves
(:class:`CdrWriter`).  Building rclpy's message objects is what costs: a fix takes
40 us to deserialize and a Belief 9 us to serialize back to back, and 300 and 180 us
when called once per control period as a node does (cold caches on this shared
machine); a read or a pack here takes 1 to 5 us (30 us cold).

The layout is that of CDR (XCDR1, what ``rmw_fastrtps_cpp`` writes): a 4-byte
encapsulation header (``00 01`` little endian, ``00 00`` big endian), then the fields in
order, nested messages inline, each primitive aligned to its own size counted from the
end of that header, a string or a sequence as a ``uint32`` length then its elements (a
string's length counts its terminating NUL; an empty sequence has no padding).  The walk
is compiled once per message type from the type's own ``SLOT_TYPES``, so a field added
to a message moves the reader and the writer with it; bytes in any other encapsulation
go to the reader's ``fallback`` (the nodes pass ``rclpy.serialization.
deserialize_message``; no rclpy here: pure core).  The writer writes little endian.
"""
import importlib
import keyword
import struct
from types import SimpleNamespace
from typing import Iterator, List, Sequence, Tuple

import numpy as np
from rosidl_parser import definition as idl

#: Size [bytes] and struct code of each primitive (``BasicType.typename``).
_PRIMITIVES = {
    'boolean': (1, '?'), 'octet': (1, 'B'), 'char': (1, 'B'), 'uint8': (1, 'B'),
    'int8': (1, 'b'), 'uint16': (2, 'H'), 'int16': (2, 'h'), 'uint32': (4, 'I'),
    'int32': (4, 'i'), 'float': (4, 'f'), 'uint64': (8, 'Q'), 'int64': (8, 'q'),
    'double': (8, 'd'),
}
_ENDIAN = {b'\x00\x01': '<', b'\x00\x00': '>'}
#: What a read of bytes that are not the message's raises: ``struct.error`` (truncated),
#: ``ValueError`` (a string that is not UTF-8, a UnicodeDecodeError), ``IndexError``, and
#: RuntimeError (rclpy's RMWError, from the ``fallback`` deserializer on bytes in no CDR
#: encapsulation).  What a raw subscriber catches to drop such a sample.
READ_ERRORS = (struct.error, ValueError, IndexError, RuntimeError)
# Kinds of a step of the walk (kind, alignment, size [bytes], struct code or count).
(_SKIP, _SKIP_STRING, _SKIP_SEQ, _READ, _READ_ARRAY, _READ_STRING, _READ_SEQ,
 _SKIP_STRINGS, _READ_STRINGS) = range(9)


def _message_class(t: idl.NamespacedType):
    return getattr(importlib.import_module('.'.join(t.namespaces)), t.name)


def _primitive(t):
    if isinstance(t, idl.BasicType) and t.typename in _PRIMITIVES:
        return _PRIMITIVES[t.typename]
    return None


def _leaves(cls, prefix: str = '') -> Iterator[Tuple[str, object]]:
    """(dotted path, IDL type) of each value of ``cls`` in serialized order; nested
    messages are walked into, an array or sequence of primitives is one value."""
    for name, t in zip(cls.get_fields_and_field_types(), cls.SLOT_TYPES):
        path = prefix + name
        if isinstance(t, idl.NamespacedType):
            yield from _leaves(_message_class(t), path + '.')
        elif isinstance(t, idl.Array) and _primitive(t.value_type) is None:
            for k in range(t.size):
                if isinstance(t.value_type, idl.NamespacedType):
                    yield from _leaves(_message_class(t.value_type), f'{path}[{k}].')
                else:
                    yield f'{path}[{k}]', t.value_type
        else:
            yield path, t


def message_paths(cls) -> List[str]:
    """The dotted path of each value of ``cls`` in serialized order (what a
    :class:`CdrReader` of the whole message reads, and a :class:`CdrWriter` packs)."""
    return [path for path, _ in _leaves(cls)]


def fields_of(msg) -> dict:
    """``msg``'s values by :func:`message_paths` (arrays and sequences as tuples): the
    ``fields`` of :meth:`CdrWriter.pack_fields`, to refill and pack."""
    return {path: _get(msg, path) for path in message_paths(type(msg))}


def _step(t, read: bool):
    """The walk's step over (or reading) one value of IDL type ``t``."""
    prim = _primitive(t)
    if prim is not None:
        size, code = prim
        return (_READ, size, size, code) if read else (_SKIP, size, size, '')
    if _is_string(t):
        return (_READ_STRING if read else _SKIP_STRING, 4, 0, '')
    if isinstance(t, idl.Array) and _primitive(t.value_type) is not None:
        size, code = _primitive(t.value_type)
        return (_READ_ARRAY, size, size * t.size, f'{t.size}{code}') if read \
            else (_SKIP, size, size * t.size, '')
    if isinstance(t, idl.AbstractSequence) and _primitive(t.value_type) is not None:
        size, code = _primitive(t.value_type)
        return (_READ_SEQ if read else _SKIP_SEQ, size, size, code)
    if isinstance(t, idl.AbstractSequence) and _is_string(t.value_type):
        return (_READ_STRINGS if read else _SKIP_STRINGS, 4, 0, '')
    raise ValueError(f'no CDR walk over a {type(t).__name__}')


def _is_string(t) -> bool:
    return isinstance(t, idl.AbstractString) and not isinstance(t, idl.AbstractWString)


def _merge(steps: List[tuple]) -> List[tuple]:
    """Fold runs of fixed-size skips into one step each.

    A run that starts aligned to ``a`` keeps every later value of alignment ``<= a`` at a
    constant offset from its start (alignments are powers of two), so it is one skip.
    """
    out: List[tuple] = []
    for step in steps:
        kind, align, size, _ = step
        if kind == _SKIP and out and out[-1][0] == _SKIP and out[-1][1] >= align:
            _, run_align, run, _ = out[-1]
            out[-1] = (_SKIP, run_align, -(-run // align) * align + size, '')
        else:
            out.append(step)
    return out


class CdrReader:
    """Read the fields ``paths`` (dotted: ``'header.stamp.sec'``) of ``msg_type``'s CDR.

    Parameters
    ----------
    msg_type : type
        A generated ROS 2 message class (``wasser_msgs.msg.SafetyStatus``).
    paths : sequence of str
        Fields through nested messages, each a primitive, a string, or an array or
        sequence of primitives (read as a tuple).
    fallback : callable, optional
        ``fallback(raw, msg_type)`` deserializes bytes that are not plain CDR; without
        it they raise ValueError.

    Raises
    ------
    ValueError
        When a field does not exist or is not of those kinds, or a field before the last
        one read is of a kind the walk cannot step over (a sequence of strings or of
        messages).
    """

    def __init__(self, msg_type, paths: Sequence[str], fallback=None):
        self.msg_type, self.paths, self.fallback = msg_type, tuple(paths), fallback
        leaves = list(_leaves(msg_type))
        order = [name for name, _ in leaves]
        for path in self.paths:
            if path not in order:
                raise ValueError(f'{msg_type.__name__} has no primitive field {path!r}')
        if len(set(self.paths)) < len(self.paths):
            raise ValueError(f'{msg_type.__name__}: a field is named twice in {self.paths!r}')
        wanted = sorted(self.paths, key=order.index)
        last = order.index(wanted[-1])
        steps = [_step(t, name in self.paths) for name, t in leaves[:last + 1]]
        self._steps = _merge(steps)
        self._slot = [wanted.index(p) for p in self.paths]     # read order -> given order
        self._structs = {e: {code: struct.Struct(e + code) for *_, code in self._steps
                             if code} for e in _ENDIAN.values()}
        self._u32 = {e: struct.Struct(e + 'I') for e in _ENDIAN.values()}
        self._tree = _tree(self.paths)
        # The walk of little-endian bytes (what every ROS 2 host writes) as straight-line
        # code, compiled once; other bytes take the walk itself (_walk).
        self._values, self._message = _compiled(self)

    def values(self, raw: bytes) -> tuple:
        """The fields' values in ``raw`` (the serialized message, encapsulation included),
        in the order of ``paths``."""
        return self._values(raw)

    def _walk(self, raw: bytes) -> tuple:
        """:meth:`values` by walking :attr:`_steps` (any encapsulation)."""
        endian = _ENDIAN.get(bytes(raw[:2]))
        if endian is None:          # not plain CDR: deserialize the whole message
            if self.fallback is None:
                raise ValueError(f'not plain CDR (encapsulation {bytes(raw[:2]).hex()})')
            msg = self.fallback(bytes(raw), self.msg_type)
            return tuple(_get(msg, p) for p in self.paths)
        structs, u32 = self._structs[endian], self._u32[endian]
        out, pos = [], 0
        for kind, align, size, code in self._steps:
            if kind == _SKIP:
                pos = -(-pos // align) * align + size
            elif kind == _READ:
                pos = -(-pos // align) * align
                out.append(structs[code].unpack_from(raw, 4 + pos)[0])
                pos += size
            elif kind == _READ_ARRAY:
                pos = -(-pos // align) * align
                out.append(structs[code].unpack_from(raw, 4 + pos))
                pos += size
            else:                   # a uint32 length first
                pos = -(-pos // 4) * 4
                n = u32.unpack_from(raw, 4 + pos)[0]
                pos += 4
                if kind == _READ_STRING:
                    out.append(bytes(raw[4 + pos:4 + pos + max(n - 1, 0)]).decode())
                    pos += n
                elif kind == _SKIP_STRING:
                    pos += n
                elif kind >= _SKIP_STRINGS:     # n strings, each a uint32 length first
                    strings = []
                    for _ in range(n):
                        pos = -(-pos // 4) * 4
                        k = u32.unpack_from(raw, 4 + pos)[0]
                        if kind == _READ_STRINGS:
                            strings.append(bytes(raw[8 + pos:8 + pos + max(k - 1, 0)]).decode())
                        pos += 4 + k
                    if kind == _READ_STRINGS:
                        out.append(tuple(strings))
                elif n:
                    pos = -(-pos // align) * align
                    if kind == _READ_SEQ:
                        out.append(struct.unpack_from(f'{endian}{n}{code}', raw, 4 + pos))
                    pos += n * size
                elif kind == _READ_SEQ:
                    out.append(())
        return tuple(out[k] for k in self._slot)

    def message(self, raw: bytes) -> SimpleNamespace:
        """The fields read as attributes of nested namespaces, as a deserialized message
        would hold them (``m.header.stamp.sec``); other fields are absent."""
        return self._message(raw)


def _compiled(reader: CdrReader):
    """``(values, message)`` of ``reader`` as compiled functions.

    :meth:`CdrReader.values` for little-endian CDR is the walk of ``reader._steps``
    unrolled: offsets known until the first string or sequence are constants, each
    primitive read by its own ``struct.Struct``; any other encapsulation goes to
    :meth:`CdrReader._walk`.  :meth:`CdrReader.message` builds the namespaces of
    ``reader._tree`` in one expression.  The same reads as the walk, in the same
    order (so the same values, and the same errors on truncated bytes).
    """
    env = {'walk': reader._walk, 'NS': SimpleNamespace, 'U32': struct.Struct('<I').unpack_from,
           'unpack_from': struct.unpack_from, 'LE': b'\x00\x01'}
    body = ['    if bytes(raw[:2]) != LE:', '        return walk(raw)']
    static = 0          # the position while it is known, else None (in ``pos``)
    names = []

    def emit(*lines):
        body.extend('    ' + line for line in lines)

    def align(a):
        if a > 1:
            emit(f'pos = -(-pos // {a}) * {a}')

    for kind, a, size, code in reader._steps:
        if kind == _SKIP:
            if static is not None:
                static = -(-static // a) * a + size
            else:
                align(a)
                emit(f'pos += {size}')
            continue
        if kind in (_READ, _READ_ARRAY):
            v = f'v{len(names)}'
            names.append(v)
            env['S' + v] = struct.Struct('<' + code).unpack_from
            tail = '[0]' if kind == _READ else ''
            if static is not None:
                static = -(-static // a) * a
                emit(f'{v} = S{v}(raw, {4 + static}){tail}')
                static += size
            else:
                align(a)
                emit(f'{v} = S{v}(raw, 4 + pos){tail}', f'pos += {size}')
            continue
        # A uint32 length first.
        if static is not None:
            emit(f'pos = {static}')
            static = None
        align(4)
        emit('n = U32(raw, 4 + pos)[0]', 'pos += 4')
        reads = kind in (_READ_STRING, _READ_SEQ, _READ_STRINGS)
        v = f'v{len(names)}'
        if reads:
            names.append(v)
        if kind == _READ_STRING:
            emit(f'{v} = bytes(raw[4 + pos:4 + pos + max(n - 1, 0)]).decode()', 'pos += n')
        elif kind == _SKIP_STRING:
            emit('pos += n')
        elif kind >= _SKIP_STRINGS:
            if kind == _READ_STRINGS:
                emit('strings = []')
            emit('for _ in range(n):', '    pos = -(-pos // 4) * 4',
                 '    k = U32(raw, 4 + pos)[0]')
            if kind == _READ_STRINGS:
                emit('    strings.append(bytes(raw[8 + pos:8 + pos + max(k - 1, 0)]).decode())')
            emit('    pos += 4 + k')
            if kind == _READ_STRINGS:
                emit(f'{v} = tuple(strings)')
        else:
            emit('if n:')
            if a > 1:
                emit(f'    pos = -(-pos // {a}) * {a}')
            if kind == _READ_SEQ:
                emit(f"    {v} = unpack_from('<%d{code}' % n, raw, 4 + pos)")
            emit(f'    pos += n * {size}')
            if kind == _READ_SEQ:
                emit('else:', f'    {v} = ()')
    ordered = [names[k] for k in reader._slot]
    body.append(f'    return ({", ".join(ordered)},)' if ordered else '    return ()')
    index = {path: k for k, path in enumerate(reader.paths)}

    def build(tree):
        # Keywords where the names are identifiers, else a dict ('poses[0]', a keyword).
        items = [(name, f'p[{index[sub]}]' if isinstance(sub, str) else build(sub))
                 for name, sub in tree.items()]
        if all(name.isidentifier() and not keyword.iskeyword(name) for name, _ in items):
            return 'NS(' + ', '.join(f'{name}={value}' for name, value in items) + ')'
        return 'NS(**{' + ', '.join(f'{name!r}: {value}' for name, value in items) + '})'
    source = '\n'.join(['def values(raw):'] + body + [
        '', 'def message(raw):', '    p = values(raw)', f'    return {build(reader._tree)}'])
    exec(compile(source, f'<CdrReader {reader.msg_type.__name__}>', 'exec'), env)
    return env['values'], env['message']


# What the writer does with each leaf: a run of fixed-size values (primitives and
# arrays of primitives) packs at once; strings and sequences are written one by one.
_W_FIXED, _W_STRING, _W_SEQ, _W_STRINGS = range(4)


class CdrWriter:
    """Serialize a ``msg_type`` from its values, as ``serialize_message`` does.

    :meth:`pack` takes the values of :attr:`paths` (every primitive, string, array or
    sequence of the message, nested messages walked into, in serialized order), a
    fixed-size array's elements one by one in its place, a sequence as one sequence.
    Each run of fixed-size values between two strings or sequences is one
    ``struct.Struct`` per start alignment (compiled on first use).
    """

    def __init__(self, msg_type):
        self.msg_type = msg_type
        self.paths = []
        self._arrays = set()
        plan = []           # (kind, [(size, code, count), ...] or (size, code) or None)
        for path, t in _leaves(msg_type):
            self.paths.append(path)
            try:        # what the reader's walk makes of it (_step), read
                kind, size, total, code = _step(t, True)
            except ValueError:
                raise ValueError(f'no CDR writer for a {type(t).__name__} ({path})') from None
            if kind in (_READ, _READ_ARRAY):        # fixed size: joins the run before it
                if kind == _READ_ARRAY:
                    self._arrays.add(path)
                if not plan or plan[-1][0] != _W_FIXED:
                    plan.append((_W_FIXED, []))
                plan[-1][1].append((size, code[-1], total // size))
            elif kind == _READ_STRING:
                plan.append((_W_STRING, None))
            elif kind == _READ_SEQ:
                plan.append((_W_SEQ, (size, code)))
            else:                                   # _READ_STRINGS
                plan.append((_W_STRINGS, None))
        # (kind, run, number of values it takes) per step of the plan.
        self._plan = [(kind, arg, sum(c for _, _, c in arg) if kind == _W_FIXED else 1)
                      for kind, arg in plan]
        self._runs = {}     # (step index, start offset mod 8) -> struct.Struct

    def _run(self, k: int, start: int) -> struct.Struct:
        fmt, pos = ['<'], start
        for size, code, count in self._plan[k][1]:
            pad = -pos % size
            fmt.append('x' * pad + f'{count}{code}')
            pos += pad + size * count
        run = self._runs[(k, start)] = struct.Struct(''.join(fmt))
        return run

    def pack(self, values: Sequence) -> bytes:
        """The serialized message (encapsulation header included) of ``values``."""
        out = bytearray(b'\x00\x01\x00\x00')
        pos, i = 0, 0
        runs = self._runs
        for k, (kind, arg, n) in enumerate(self._plan):
            if kind == _W_FIXED:
                run = runs.get((k, pos & 7)) or self._run(k, pos & 7)
                out += run.pack(*values[i:i + n])
                pos += run.size
            elif kind == _W_STRING:
                pos = _put_string(out, pos, values[i])
            elif kind == _W_SEQ:
                seq = values[i]
                pad = -pos % 4
                out += b'\x00' * pad + struct.pack('<I', len(seq))
                pos += pad + 4
                if len(seq):
                    size, code = arg
                    pad = -pos % size
                    out += b'\x00' * pad + struct.pack(f'<{len(seq)}{code}', *seq)
                    pos += pad + size * len(seq)
            else:
                strings = values[i]
                pad = -pos % 4
                out += b'\x00' * pad + struct.pack('<I', len(strings))
                pos += pad + 4
                for text in strings:
                    pos = _put_string(out, pos, text)
            i += n
        if i != len(values):
            raise ValueError(f'{self.msg_type.__name__}: {len(values)} values for {i}')
        return bytes(out)

    def pack_fields(self, fields: dict) -> bytes:
        """:meth:`pack` of ``fields`` (path -> value, a fixed-size array as a sequence).

        Raises
        ------
        KeyError
            When a field of the message is not given.
        """
        values, arrays = [], self._arrays
        for path in self.paths:
            value = fields[path]
            if path in arrays:
                values.extend(value)
            else:
                values.append(value)
        return self.pack(values)


def _put_string(out: bytearray, pos: int, text: str) -> int:
    data = text.encode()
    pad = -pos % 4
    out += b'\x00' * pad + struct.pack('<I', len(data) + 1) + data + b'\x00'
    return pos + pad + 4 + len(data) + 1


def _get(msg, path: str):
    for name in path.split('.'):
        msg = getattr(msg, name)
    return tuple(msg) if not isinstance(msg, (str, bytes, bool, int, float)) else msg


def _tree(paths) -> dict:
    tree: dict = {}
    for path in paths:
        *parents, leaf = path.split('.')
        node = tree
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = path
    return tree


class StampReader:
    """``header.stamp`` [ns] of a ``msg_type``'s CDR bytes."""

    def __init__(self, msg_type, fallback=None):
        self._reader = CdrReader(msg_type, ['header.stamp.sec', 'header.stamp.nanosec'],
                                 fallback)

    def __call__(self, raw: bytes) -> int:
        sec, nanosec = self._reader.values(raw)
        return int(sec) * 1_000_000_000 + int(nanosec)


#: geometry_msgs/Pose in CDR: position (x, y, z), orientation (x, y, z, w), float64 each.
_POSE = struct.Struct('<7d')


def pose_array_bytes(sec: int, nanosec: int, frame_id: str, poses) -> bytes:
    """A serialized geometry_msgs/PoseArray (as ``serialize_message`` makes it) of
    ``poses``, each (x, y, z, qx, qy, qz, qw) [m, quaternion]: a team's poses in one
    message, without a Pose object each (a sequence of messages, which
    :class:`CdrWriter` does not write)."""
    out = bytearray(b'\x00\x01\x00\x00')
    out += struct.pack('<iI', sec, nanosec)
    pos = _put_string(out, 8, frame_id)
    pad = -pos % 4
    out += b'\x00' * pad + struct.pack('<I', len(poses))
    pos += pad + 4
    if len(poses):
        out += b'\x00' * (-pos % 8)
        for pose in poses:
            out += _POSE.pack(*pose)
    return bytes(out)


def read_pose_array(raw: bytes):
    """(sec, nanosec, frame_id, poses) of a serialized geometry_msgs/PoseArray, poses
    an (n, 7) array of (x, y, z, qx, qy, qz, qw).

    Raises one of READ_ERRORS when ``raw`` does not read as one."""
    if len(raw) < 4 or bytes(raw[:2]) != b'\x00\x01':
        raise ValueError('not a little-endian CDR encapsulation')
    body = memoryview(raw)[4:]
    sec, nanosec, length = struct.unpack_from('<iII', body, 0)
    if length < 1 or 12 + length > len(body) or body[12 + length - 1] != 0:
        raise ValueError('bad frame_id string')
    frame_id = bytes(body[12:12 + length - 1]).decode()
    pos = 12 + length
    pos += -pos % 4
    (n,) = struct.unpack_from('<I', body, pos)
    pos += 4
    if n:
        pos += -pos % 8
    if pos + 56 * n > len(body):
        raise ValueError(f'{n} poses in {len(body) - pos} bytes')
    poses = np.frombuffer(body, '<f8', 7 * n, pos).reshape(n, 7)
    return sec, nanosec, frame_id, poses
