"""CDR payloads and MCAP records in bulk: the byte-level half of the fast offline path.

:mod:`.bags` reads and writes the same messages one at a time with the rosbags typestore;
at 50 Hz that costs more than the filter itself (≈ 20 µs per message each way).  Here the
same bytes are read and built for whole blocks with numpy, and every shortcut is checked
against the rosbags path so it can never give other numbers:

* **Reading sensor_msgs/JointState.**  :func:`joint_state_layout` parses one little-endian
  CDR payload field by field (header stamp, frame_id, the name strings, the position,
  velocity and effort float64 sequences, each with its CDR alignment; nothing else may
  follow).  :class:`JointStateParser` takes the first message of a block as a template:
  every message of the same length whose bytes equal the template's outside the stamp and
  the float64 values has the template's structure, so its stamp and values are read by
  column.  A template is used only if the rosbags deserializer reads it to the same names,
  lengths, stamp and values (checked at once, or — ``defer`` — by :meth:`verify` before
  the caller goes on, reading again without shortcuts if it fails); any other message
  goes to that deserializer alone (the ``fallback``), so nothing unexpected is ever
  mis-parsed: a message that does not decode there is ``malformed``, as before.
* **Writing.**  :class:`PayloadTemplate` is a message serialised by the rosbags path with
  the offsets of the fields that change per message (stamp, float64 data, a byte);
  :class:`RecordRows` lays out several MCAP Message records (one per topic) per sample as
  one fixed-size row, filled for a whole block at once.  Both check themselves against the
  per-message serialisers when built.
* :func:`diagnostic_array` writes diagnostic_msgs/DiagnosticArray in plain Python
  (identical bytes to the typestore's, tested), and :func:`message_record` one MCAP
  Message record.

CDR (XCDR1, as ROS 2 uses it): a 4-byte encapsulation header (``00 01 00 00``: little
endian), then each primitive aligned to its size relative to the end of that header;
a string is a uint32 length (including the NUL), the bytes, the NUL; a sequence a uint32
count, then its elements (float64 elements aligned to 8 when there are any).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

#: CDR little endian, no options
CDR_LE = b'\x00\x01\x00\x00'

#: MCAP opcodes used here
OP_MESSAGE = 0x05

#: bytes of an MCAP Message record before its payload: opcode, record length (u64),
#: channel id (u16), sequence (u32), log time (u64), publish time (u64)
MESSAGE_HEADER = 1 + 8 + 2 + 4 + 8 + 8
_MESSAGE_HEAD = struct.Struct('<BQHIQQ')

#: JointParse.reason codes: 0 a sample, else the reason (bags.MALFORMED_REASONS)
REASONS = (None, 'malformed', 'other_joint', 'no_velocity', 'no_effort')
_REASON_CODE = {r: i for i, r in enumerate(REASONS)}

#: distinct templates tried per block and length before the rest go one by one
MAX_TEMPLATES = 8


class CdrError(ValueError):
    """A payload that is not what the fast parser expects (the caller falls back)."""


# =========================================================================== reading


@dataclass(frozen=True)
class JointStateLayout:
    """Where the fields of one sensor_msgs/JointState payload are (offsets into the payload)."""

    size: int
    sec: int
    nanosec: int
    frame_id: str
    names: tuple[str, ...]
    position: tuple[int, int]   #: (offset of the first float64, count)
    velocity: tuple[int, int]
    effort: tuple[int, int]

    @property
    def stamp_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec

    def variable(self) -> np.ndarray:
        """(size,) bool: the bytes that may differ between messages of this structure."""
        mask = np.zeros(self.size, dtype=bool)
        mask[4:12] = True                                   # header.stamp
        for off, count in (self.position, self.velocity, self.effort):
            mask[off:off + 8 * count] = True
        return mask


def _align(pos: int, size: int) -> int:
    """``pos`` moved up to a multiple of ``size`` counted from the end of the CDR header."""
    rel = pos - 4
    return 4 + (rel + size - 1) // size * size


class _Cursor:
    """Strict little-endian CDR reading from the end of the encapsulation header on; every
    malformed field is a CdrError."""

    def __init__(self, buf: bytes, pos: int) -> None:
        self.buf = buf
        self.end = len(buf)
        self.pos = pos

    def u32(self) -> int:
        self.pos = _align(self.pos, 4)
        if self.pos + 4 > self.end:
            msg = 'truncated'
            raise CdrError(msg)
        (value,) = struct.unpack_from('<I', self.buf, self.pos)
        self.pos += 4
        return int(value)

    def string(self) -> str:
        n = self.u32()
        if n < 1 or self.pos + n > self.end or self.buf[self.pos + n - 1] != 0:
            msg = 'bad string'
            raise CdrError(msg)
        try:
            text = self.buf[self.pos:self.pos + n - 1].decode('utf-8')
        except UnicodeDecodeError as err:
            raise CdrError(str(err)) from err
        if '\x00' in text:
            msg = 'NUL inside a string'
            raise CdrError(msg)
        self.pos += n
        return text

    def doubles(self) -> tuple[int, int]:
        """A float64 sequence: (offset of its first element, count)."""
        count = self.u32()
        if count == 0:
            return self.pos, 0
        self.pos = _align(self.pos, 8)
        if self.pos + 8 * count > self.end:
            msg = 'truncated'
            raise CdrError(msg)
        start = self.pos
        self.pos += 8 * count
        return start, count

    def done(self) -> None:
        if self.pos != self.end:
            msg = 'trailing bytes'
            raise CdrError(msg)


def joint_state_layout(data: bytes | memoryview) -> JointStateLayout:
    """Parse a little-endian CDR sensor_msgs/JointState strictly; CdrError if it is not one."""
    buf = bytes(data)
    end = len(buf)
    if end < 12 or buf[:4] != CDR_LE:
        msg = 'not little-endian CDR'
        raise CdrError(msg)
    sec, nanosec = struct.unpack_from('<iI', buf, 4)
    cur = _Cursor(buf, 12)
    frame_id = cur.string()
    count = cur.u32()
    if 4 * count > end - cur.pos:
        msg = 'bad name count'
        raise CdrError(msg)
    names = tuple(cur.string() for _ in range(count))
    position = cur.doubles()
    velocity = cur.doubles()
    effort = cur.doubles()
    cur.done()
    return JointStateLayout(end, int(sec), int(nanosec), frame_id, names, position, velocity,
                            effort)


def float64_array_layout(data: bytes | memoryview) -> tuple[int, int, int]:
    """Parse a little-endian CDR std_msgs/Float64MultiArray strictly: (offset of the first
    float64 of ``data``, their count, ``layout.data_offset``); CdrError if it is not one."""
    buf = bytes(data)
    if len(buf) < 12 or buf[:4] != CDR_LE:
        msg = 'not little-endian CDR'
        raise CdrError(msg)
    cur = _Cursor(buf, 4)
    dims = cur.u32()
    if 12 * dims > len(buf) - cur.pos:
        msg = 'bad dimension count'
        raise CdrError(msg)
    for _ in range(dims):
        cur.string()                                      # label
        cur.u32()                                         # size
        cur.u32()                                         # stride
    data_offset = cur.u32()
    start, count = cur.doubles()
    cur.done()
    return start, count, data_offset


class JointParse(NamedTuple):
    """One block of joint_states payloads, in order: a sample or a reason per message."""

    reason: np.ndarray      #: (n,) int8 codes into :data:`REASONS` (0: a sample)
    stamp_ns: np.ndarray    #: (n,) int64 (0 where malformed / other_joint)
    u: np.ndarray           #: (n,) effort of the joint (NaN where no sample)
    velocity: np.ndarray    #: (n,)
    other_names: list[tuple[int, tuple[str, ...]]]  #: (first message, names) of other_joint


#: what the fallback gives for one payload: (reason, stamp, effort, velocity, names or None)
Fallback = Callable[[bytes], tuple[str | None, int, float, float, Sequence[str] | None]]


class _Template(NamedTuple):
    reason: int
    fixed: list[tuple[int, int]]   #: ranges of the bytes that must equal the template's
    expect: np.ndarray      #: the template's bytes (all of them; the ranges count)
    vel: int                #: offset of the joint's velocity (−1: none)
    eff: int
    names: tuple[str, ...]


def gather(buf: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """(n, length) uint8: ``buf[s:s+length]`` for each start (a view when evenly spaced)."""
    n = starts.shape[0]
    if n == 0:
        return np.empty((0, length), dtype=np.uint8)
    first = int(starts[0])
    if n > 1:
        step = int(starts[1]) - first
        evenly = step > 0 and bool(np.all(np.diff(starts) == step))
    else:
        step, evenly = length, True
    if evenly and first + step * (n - 1) + length <= buf.shape[0]:
        return np.lib.stride_tricks.as_strided(buf[first:], shape=(n, length), strides=(step, 1),
                                               writeable=False)
    if buf.shape[0] < length:
        msg = f'gather: {length} bytes from a buffer of {buf.shape[0]}'
        raise IndexError(msg)
    # every window of ``length`` bytes as a view, indexed by start: a copy of n × length
    # bytes, no (n, length) index matrix (8× that)
    windows = np.lib.stride_tricks.as_strided(buf, shape=(buf.shape[0] - length + 1, length),
                                              strides=(buf.strides[0], buf.strides[0]),
                                              writeable=False)
    return windows[starts]


def _ranges(mask: np.ndarray) -> list[tuple[int, int]]:
    """The [start, end) ranges where ``mask`` is True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _f8(rows: np.ndarray, off: int) -> np.ndarray:
    return np.ascontiguousarray(rows[:, off:off + 8]).view('<f8').reshape(-1)


class JointStateParser:
    """sensor_msgs/JointState payloads of one joint, a block at a time (see the module doc)."""

    def __init__(self, joint: str, fallback: Fallback, *, defer: bool = False) -> None:
        """``defer``: take new templates on the strict parse alone and leave the check
        against the fallback to :meth:`verify` (whose False the caller must act on: read
        again without deferring)."""
        self.joint = joint
        self.fallback = fallback
        self.defer = defer
        self._templates: dict[tuple[int, bytes], _Template | None] = {}   # (size, mask + bytes)
        self._unverified: list[tuple[JointStateLayout, bytes, _Template]] = []
        self.templated = 0          #: messages read through a template
        self.single = 0             #: messages given to the fallback one by one

    def _template(self, row: np.ndarray) -> _Template | None:
        """The template this payload is an instance of, or None (its kind goes one by one)."""
        data = row.tobytes()
        try:
            lay = joint_state_layout(data)
        except CdrError:
            return None
        var = lay.variable()
        fixed = np.flatnonzero(~var)
        key = (lay.size, np.packbits(var).tobytes() + row[fixed].tobytes())
        if key in self._templates:
            return self._templates[key]
        tpl = self._layout_template(lay, _ranges(~var), np.array(row, dtype=np.uint8))
        kept: _Template | None = tpl
        if self.defer:
            self._unverified.append((lay, data, tpl))
        elif not self._agrees(lay, data, tpl):
            kept = None
        if len(self._templates) > 256:
            self._templates.clear()
        self._templates[key] = kept
        return kept

    def verify(self) -> bool:
        """Whether the fallback reads every deferred template as the strict parse did."""
        pending, self._unverified = self._unverified, []
        return all(self._agrees(lay, data, tpl) for lay, data, tpl in pending)

    def _layout_template(self, lay: JointStateLayout, fixed: list[tuple[int, int]],
                         expect: np.ndarray) -> _Template:
        """What the strict parse says of every message with these fixed bytes."""
        names = lay.names
        vel = eff = -1
        if self.joint not in names:
            reason = 'other_joint'
        else:
            i = names.index(self.joint)
            if lay.velocity[1] <= i:
                reason = 'no_velocity'
            elif lay.effort[1] <= i:
                reason = 'no_effort'
            else:
                reason = None
                vel = lay.velocity[0] + 8 * i
                eff = lay.effort[0] + 8 * i
        return _Template(_REASON_CODE[reason], fixed, expect, vel, eff, names)

    def _agrees(self, lay: JointStateLayout, data: bytes, tpl: _Template) -> bool:
        """Whether the fallback reads the template's own payload as the template says."""
        try:
            r_reason, r_stamp, r_u, r_vel, r_names = self.fallback(data)
        except Exception:  # noqa: BLE001 - a template the fallback cannot read is not used
            return False
        reason = REASONS[tpl.reason]
        if r_reason != reason:
            return False
        if r_names is not None and tuple(r_names) != tpl.names:
            return False
        if reason in (None, 'no_velocity', 'no_effort') and r_stamp != lay.stamp_ns:
            return False
        if reason is None:
            (u,) = struct.unpack_from('<d', data, tpl.eff)
            (v,) = struct.unpack_from('<d', data, tpl.vel)
            if struct.pack('<d', u) != struct.pack('<d', r_u) or \
                    struct.pack('<d', v) != struct.pack('<d', r_vel):
                return False
        return True

    def parse(self, buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> JointParse:
        """Payloads ``buf[starts[i]:starts[i] + lengths[i]]`` (buf: 1-D uint8), in order."""
        n = int(starts.shape[0])
        reason = np.zeros(n, dtype=np.int8)
        stamp = np.zeros(n, dtype=np.int64)
        u = np.full(n, np.nan)
        vel = np.full(n, np.nan)
        other: dict[tuple[str, ...], int] = {}
        starts = starts.astype(np.int64, copy=False)
        lengths = lengths.astype(np.int64, copy=False)
        for length in sorted(set(lengths.tolist())):     # np.unique: numpy.ma's import
            sel = np.flatnonzero(lengths == length)
            rows = gather(buf, starts[sel], length)
            todo = np.arange(sel.shape[0])
            tries = 0
            while todo.size and tries < MAX_TEMPLATES:
                tries += 1
                tpl = self._template(rows[todo[0]]) if length >= 12 else None
                if tpl is None:
                    self._one(buf, int(starts[sel[todo[0]]]), length, int(sel[todo[0]]),
                              reason, stamp, u, vel, other)
                    todo = todo[1:]
                    continue
                sub = rows if todo.size == rows.shape[0] else rows[todo]
                match = np.ones(sub.shape[0], dtype=bool)
                for a, b in tpl.fixed:
                    match &= np.all(sub[:, a:b] == tpl.expect[a:b], axis=1)
                if match.all():
                    hit = todo
                else:
                    hit = todo[match]
                    sub = sub[match]
                at = sel[hit]
                reason[at] = tpl.reason
                if tpl.reason in (0, _REASON_CODE['no_velocity'], _REASON_CODE['no_effort']):
                    sec = np.ascontiguousarray(sub[:, 4:8]).view('<i4').reshape(-1)
                    nsec = np.ascontiguousarray(sub[:, 8:12]).view('<u4').reshape(-1)
                    stamp[at] = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
                if tpl.reason == 0:
                    u[at] = _f8(sub, tpl.eff)
                    vel[at] = _f8(sub, tpl.vel)
                elif tpl.reason == _REASON_CODE['other_joint'] and at.size:
                    first = int(at[0])
                    if other.get(tpl.names, n) > first:
                        other[tpl.names] = first
                self.templated += int(at.size)
                todo = todo[~match]
            for t in todo.tolist():
                self._one(buf, int(starts[sel[t]]), length, int(sel[t]), reason, stamp, u, vel,
                          other)
        other_names = sorted(((k, names) for names, k in other.items()), key=lambda r: r[0])
        return JointParse(reason, stamp, u, vel, other_names)

    def _one(self, buf: np.ndarray, start: int, length: int, at: int, reason: np.ndarray,
             stamp: np.ndarray, u: np.ndarray, vel: np.ndarray,
             other: dict[tuple[str, ...], int]) -> None:
        self.single += 1
        try:
            r, s, uu, vv, names = self.fallback(buf[start:start + length].tobytes())
        except Exception:  # noqa: BLE001 - the fallback's own failure: one malformed message
            r, s, uu, vv, names = 'malformed', 0, np.nan, np.nan, None
        reason[at] = _REASON_CODE[r]
        if r in (None, 'no_velocity', 'no_effort'):
            stamp[at] = s
        if r is None:
            u[at] = uu
            vel[at] = vv
        elif r == 'other_joint' and names is not None:
            key = tuple(str(x) for x in names)
            if other.get(key, len(reason)) > at:
                other[key] = at


# =========================================================================== writing


class PayloadTemplate:
    """A serialised message whose per-message fields sit at known offsets."""

    def __init__(self, data: bytes, fields: Mapping[str, tuple[int, str, int]]) -> None:
        """``fields``: name → (offset, numpy dtype string, count)."""
        self.data = bytes(data)
        self.fields = dict(fields)
        for name, (off, dt, count) in self.fields.items():
            if off < 0 or off + np.dtype(dt).itemsize * count > len(self.data):
                msg = f'field {name} outside the payload'
                raise ValueError(msg)

    def __len__(self) -> int:
        return len(self.data)


def joint_state_template(sample: bytes) -> PayloadTemplate:
    """A JointState payload (as :func:`bags.joint_state` writes it): stamp and positions."""
    lay = joint_state_layout(sample)
    return PayloadTemplate(sample, {'sec': (4, '<i4', 1), 'nanosec': (8, '<u4', 1),
                                    'position': (lay.position[0], '<f8', lay.position[1])})


class RecordRows:
    """Fixed-size MCAP Message records of several channels, one row of them per sample.

    ``parts``: (channel id, payload template) per record, in the order they follow each
    other.  :meth:`empty` gives m rows with everything fixed filled in (opcode, lengths,
    channel ids, sequence 0, the templates' bytes); :meth:`field` a writable view of one
    field of one record across the rows; :meth:`set_log_time` sets log and publish time.
    """

    def __init__(self, parts: Sequence[tuple[int, PayloadTemplate]]) -> None:
        self.parts = list(parts)
        self.offsets: list[int] = []          #: where each record starts in a row
        row = bytearray()
        for cid, tpl in self.parts:
            self.offsets.append(len(row))
            row += _MESSAGE_HEAD.pack(OP_MESSAGE, MESSAGE_HEADER - 9 + len(tpl), cid, 0, 0, 0)
            row += tpl.data
        self.width = len(row)
        self.row = np.frombuffer(bytes(row), dtype=np.uint8)

    def empty(self, m: int) -> np.ndarray:
        rows = np.empty((m, self.width), dtype=np.uint8)
        rows[:] = self.row
        return rows

    def field(self, rows: np.ndarray, part: int, name: str) -> np.ndarray:
        """(m, count) view of field ``name`` of record ``part`` in every row."""
        off, dt, count = self.parts[part][1].fields[name]
        start = self.offsets[part] + MESSAGE_HEADER + off
        size = np.dtype(dt).itemsize * count
        return rows[:, start:start + size].view(dt)

    def set_log_time(self, rows: np.ndarray, log_ns: np.ndarray) -> None:
        log = np.asarray(log_ns, dtype='<u8')[:, None]
        for start in self.offsets:
            rows[:, start + 15:start + 23].view('<u8')[:] = log      # log time
            rows[:, start + 23:start + 31].view('<u8')[:] = log      # publish time

    def set_stamp(self, rows: np.ndarray, part: int, stamp_ns: np.ndarray) -> None:
        sec, nsec = np.divmod(np.asarray(stamp_ns, dtype=np.int64), 1_000_000_000)
        self.field(rows, part, 'sec')[:, 0] = sec.astype('<i4')
        self.field(rows, part, 'nanosec')[:, 0] = nsec.astype('<u4')


def message_record(cid: int, log_ns: int, data: bytes) -> bytes:
    """One MCAP Message record (sequence 0, publish time = log time, as rosbags writes)."""
    return _MESSAGE_HEAD.pack(OP_MESSAGE, MESSAGE_HEADER - 9 + len(data), cid, 0, log_ns,
                              log_ns) + data


# --------------------------------------------------------------------------- plain CDR writing


_STRINGS: dict[str, tuple[bytes, int]] = {}


def _cdr_string(text: str) -> tuple[bytes, int]:
    """A CDR string that starts 4-aligned, padded so that what follows is 4-aligned too;
    and the number of padding bytes (not part of the message if nothing follows)."""
    enc = _STRINGS.get(text)
    if enc is None:
        data = text.encode('utf-8')
        n = len(data) + 1
        pad = (-n) % 4
        enc = (struct.pack('<I', n) + data + b'\x00' * (1 + pad), pad)
        if len(_STRINGS) > 4096:
            _STRINGS.clear()
        _STRINGS[text] = enc
    return enc


def diagnostic_array(stamp_ns: int, statuses: Sequence[tuple[int, str, str, str, Mapping[str, str]]]
                     ) -> bytes:
    """diagnostic_msgs/DiagnosticArray, the bytes :func:`bags.diagnostic_array` gives.

    Strings and counts are 4-aligned, so the message is a concatenation of strings padded
    to 4; only a status's level byte (align 1) goes into the padding of the string before
    it, and the padding after the last string is not part of the message.
    """
    cache = _STRINGS
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    parts = [CDR_LE, struct.pack('<iI', sec, nsec), _cdr_string('')[0],
             struct.pack('<I', len(statuses))]
    append = parts.append
    pad = 0
    for level, name, message, hardware_id, values in statuses:
        byte = int(level) & 0xFF
        if pad:         # the level byte (align 1) sits in the last string's padding
            parts[-1] = parts[-1][:-pad] + bytes((byte,)) + b'\x00' * (pad - 1)
        else:
            append(struct.pack('<B3x', byte))
        for text in (name, message, hardware_id):
            enc, pad = cache.get(text) or _cdr_string(text)
            append(enc)
        append(struct.pack('<I', len(values)))
        pad = 0
        for key, value in values.items():
            enc, pad = cache.get(key) or _cdr_string(str(key))
            append(enc)
            enc, pad = cache.get(value) or _cdr_string(str(value))
            append(enc)
    data = b''.join(parts)
    return data[:len(data) - pad] if pad else data


def as_uint8(buf: Any) -> np.ndarray:
    """A 1-D uint8 view of a bytes-like object."""
    return np.frombuffer(buf, dtype=np.uint8)
