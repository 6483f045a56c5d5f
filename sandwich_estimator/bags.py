"""rosbag2 (MCAP) reading and writing for the sandwich topics, with ``rosbags`` (no rclpy).

What lives here, each a plain function the command line (:mod:`.cli_bags`) only calls:

- messages: the DESIGN §5 types built and parsed with rosbags: the Jazzy definitions of the
  types written here alone (:func:`message_store`), other types through the whole Jazzy
  typestore (:func:`typestore`);
- reading: ``joint_states`` into numpy arrays (the joint picked by name, malformed
  messages counted with a reason), streamed in blocks by :class:`JointStream` (MCAP
  chunks read directly where their indexes vouch for every message, the CDR parsed in
  bulk by :mod:`.cdr`, anything else through rosbags); the ``truth/*`` topics, an
  estimator's topics;
- writing: :class:`BagWriter`, a rosbag2 directory (storage ``mcap``, zstd-compressed
  chunks, metadata version 9 as Jazzy writes it) built in a temporary sibling directory
  and renamed into place only when complete; message by message, or (``bulk``) whole
  chunks of pre-built records (:class:`_BulkMcap`);
- experiments: the shipped bags (:data:`SCENARIOS`), made from :func:`plant.simulate`;
- offline estimation: :func:`estimate_bag` feeds every ``joint_states`` sample to
  :meth:`pipeline.EstimationPipeline.process` as the live estimator node does (a block
  at a time, :meth:`~pipeline.EstimationPipeline.process_many`: the same outputs), and
  writes the estimates as rows of MCAP records with the per-message serialisers' bytes;
- evaluation: accuracy against truth and innovation statistics (:func:`evaluate_bag`).

Innovation topic.  Besides DESIGN §5's ``~/state``, ``~/covariance``, ``~/zone`` and
``~/backlash_output``, an estimate bag carries ``~/innovation`` (sensor_msgs/JointState,
``name = [innovation, innovation_variance]``, ``position = [ν_k, S_k]`` with
ν_k = y_k − C x̂[k|k−1] and S_k = C P[k|k−1] Cᵀ + R, stamped like the input), which is
what ``sandwich evaluate`` needs for the NIS ν²/S without the input bag or the model.
Topics without a header (covariance, zone, backlash output) are tied to the state of the
same sample by their log time: equal in bags written here, nearest in recorded live runs.

Zone probabilities and smoothed estimates.  For imm and pf an estimate bag carries
``~/zone_probabilities`` as the live node publishes it (Float64MultiArray, one dim ``zone``
of size 3: p(up), p(memory), p(down), the estimator's after the sample).  ``sandwich
estimate --smooth`` adds, per estimator, the fixed-interval RTS smoothed estimates under
``~/smoothed/state``, ``~/smoothed/covariance`` and ``~/smoothed/backlash_output`` (no
zone, no innovation: those are the filter's), one per online estimate and stamped like it;
:func:`read_estimates` gives them as the namespace ``<ns>/smoothed`` with
``smoothed_from = <ns>``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import shutil
import stat
import statistics
import struct
import sys
import tempfile
import zlib
from collections import Counter, deque
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from . import cdr, fast, heap, topics
from .errors import BagError, ConfigError, SandwichError
from .filters import FilterConfig, make_estimator
from .model import ZONES, SandwichModel, excitation_input, load_model, model_from_dict
from .pipeline import Batch, Counters, EstimationPipeline, PipelineConfig
from .plant import simulate

if TYPE_CHECKING:
    from types import TracebackType

    from rosbags.interfaces import Connection
    from rosbags.rosbag2 import Writer
    from rosbags.typesys.store import Typestore

#: rosbag2 metadata version Jazzy (rosbag2 0.26) writes and reads
BAG_VERSION: Literal[9] = 9
STORAGE = 'mcap'

JOINT_STATE = 'sensor_msgs/msg/JointState'
UINT8 = 'std_msgs/msg/UInt8'
FLOAT64 = 'std_msgs/msg/Float64'
FLOAT64_ARRAY = 'std_msgs/msg/Float64MultiArray'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'
CLOCK = 'rosgraph_msgs/msg/Clock'

#: the estimate bag's extra topic (see the module docstring)
EST_INNOVATION = 'innovation'
INNOVATION_NAMES = ('innovation', 'innovation_variance')

#: keys of metadata.yaml ``custom_data`` this package writes (values are strings)
META_KIND = 'sandwich_estimator.kind'            # 'experiment' | 'estimate'
META_MODEL = 'sandwich_estimator.model'          # JSON of the DESIGN §4 model mapping
META_SCENARIO = 'sandwich_estimator.scenario'
META_COMMAND = 'sandwich_estimator.command'
META_SEED = 'sandwich_estimator.seed'
META_FILTERS = 'sandwich_estimator.filters'      # JSON {namespace: filter}
META_CONFIG = 'sandwich_estimator.filter_config'  # JSON of FilterConfig fields
META_SOURCE = 'sandwich_estimator.source'

#: first sample stamp of the generated bags: 2016-01-01T00:00:00Z (the paper's year)
BASE_STAMP_NS = 1_451_606_400 * 1_000_000_000

#: reasons a joint_states message is not a sample (keys of JointSamples.malformed)
MALFORMED_REASONS = ('malformed', 'other_joint', 'no_velocity', 'no_effort')


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The rosbags typestore of ROS 2 Jazzy (message classes, CDR (de)serialisation)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _own_fielddefs() -> dict[str, Any]:
    """ROS 2 Jazzy's field definitions (as rosbags' store has them; a test compares) of the
    message types this package writes and of the types inside them."""
    from rosbags.interfaces import Nodetype

    base, name, seq = Nodetype.BASE, Nodetype.NAME, Nodetype.SEQUENCE

    def f64s(field: str) -> tuple[str, Any]:
        return (field, (seq, ((base, ('float64', 0)), 0)))

    def text(field: str) -> tuple[str, Any]:
        return (field, (base, ('string', 0)))
    header = ('header', (name, 'std_msgs/msg/Header'))
    return {
        'std_msgs/msg/Header': ([], [('stamp', (name, 'builtin_interfaces/msg/Time')),
                                     text('frame_id')]),
        JOINT_STATE: ([], [header, ('name', (seq, ((base, ('string', 0)), 0))),
                           f64s('position'), f64s('velocity'), f64s('effort')]),
        'std_msgs/msg/MultiArrayDimension': ([], [text('label'), ('size', (base, ('uint32', 0))),
                                                  ('stride', (base, ('uint32', 0)))]),
        'std_msgs/msg/MultiArrayLayout': ([], [
            ('dim', (seq, ((name, 'std_msgs/msg/MultiArrayDimension'), 0))),
            ('data_offset', (base, ('uint32', 0)))]),
        FLOAT64_ARRAY: ([], [('layout', (name, 'std_msgs/msg/MultiArrayLayout')), f64s('data')]),
        UINT8: ([], [('data', (base, ('uint8', 0)))]),
        FLOAT64: ([], [('data', (base, ('float64', 0)))]),
        'diagnostic_msgs/msg/KeyValue': ([], [text('key'), text('value')]),
        'diagnostic_msgs/msg/DiagnosticStatus': (
            [('OK', 'byte', 0), ('WARN', 'byte', 1), ('ERROR', 'byte', 2), ('STALE', 'byte', 3)],
            [('level', (base, ('byte', 0))), text('name'), text('message'), text('hardware_id'),
             ('values', (seq, ((name, 'diagnostic_msgs/msg/KeyValue'), 0)))]),
        DIAGNOSTIC_ARRAY: ([], [header, ('status', (
            seq, ((name, 'diagnostic_msgs/msg/DiagnosticStatus'), 0)))]),
        CLOCK: ([], [('clock', (name, 'builtin_interfaces/msg/Time'))]),
    }


@lru_cache(maxsize=1)
def message_store() -> Typestore:
    """A typestore of the message types this package writes alone (:func:`_own_fielddefs`,
    Jazzy's definitions, so the same bytes, schemas and type hashes as :func:`typestore`):
    built in ≈ 5 ms, where the whole Jazzy store takes 0.15–0.35 s to import (its module
    imports every earlier distribution's); the messages here go through it."""
    from rosbags.typesys.store import Typestore
    from rosbags.typesys.stores import empty

    store = Typestore(empty)
    store.register({k: v for k, v in _own_fielddefs().items() if k not in store.fielddefs})
    return store


def store_for(msgtype: str) -> Typestore:
    """:func:`message_store` for the types it has, else the whole :func:`typestore`."""
    store = message_store()
    return store if msgtype in store.fielddefs else typestore()


# =========================================================================== messages


def _stamp(stamp_ns: int) -> Any:
    t = message_store().types['builtin_interfaces/msg/Time']
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return t(sec=sec, nanosec=nsec)


def _header(stamp_ns: int, frame_id: str = '') -> Any:
    return message_store().types['std_msgs/msg/Header'](stamp=_stamp(stamp_ns), frame_id=frame_id)


def stamp_ns_of(msg: Any) -> int:
    """``header.stamp`` in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def serialize(msg: Any) -> bytes:
    return bytes(store_for(msg.__msgtype__).serialize_cdr(msg, msg.__msgtype__))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    return store_for(msgtype).deserialize_cdr(data, msgtype)


def joint_state(stamp_ns: int, names: Sequence[str], *, position: ArrayLike = (),
                velocity: ArrayLike = (), effort: ArrayLike = ()) -> bytes:
    """A serialised sensor_msgs/JointState."""
    cls = message_store().types[JOINT_STATE]
    return serialize(cls(
        header=_header(stamp_ns), name=list(names),
        position=np.asarray(position, dtype=np.float64).reshape(-1),
        velocity=np.asarray(velocity, dtype=np.float64).reshape(-1),
        effort=np.asarray(effort, dtype=np.float64).reshape(-1)))


def uint8(value: int) -> bytes:
    return serialize(message_store().types[UINT8](data=int(value)))


def float64(value: float) -> bytes:
    return serialize(message_store().types[FLOAT64](data=float(value)))


def covariance_array(P: np.ndarray) -> bytes:
    """std_msgs/Float64MultiArray of P, row-major, dims labelled ``rows``, ``cols``."""
    types = message_store().types
    dim = types['std_msgs/msg/MultiArrayDimension']
    n_rows, n_cols = P.shape
    layout = types['std_msgs/msg/MultiArrayLayout'](
        dim=[dim(label=topics.COVARIANCE_DIMS[0], size=n_rows, stride=n_rows * n_cols),
             dim(label=topics.COVARIANCE_DIMS[1], size=n_cols, stride=n_cols)],
        data_offset=0)
    return serialize(types[FLOAT64_ARRAY](
        layout=layout, data=np.ascontiguousarray(P, dtype=np.float64).reshape(-1)))


def zone_probabilities_array(p: ArrayLike) -> bytes:
    """std_msgs/Float64MultiArray of ``~/zone_probabilities``: (p(up), p(memory), p(down)),
    one dim labelled ``zone`` of size 3, as the live node publishes it."""
    types = message_store().types
    dim = types['std_msgs/msg/MultiArrayDimension']
    data = np.ascontiguousarray(p, dtype=np.float64).reshape(-1)
    if data.shape != (3,):
        msg = f'zone probabilities: expected 3 values, found {data.size}'
        raise ValueError(msg)
    layout = types['std_msgs/msg/MultiArrayLayout'](
        dim=[dim(label=topics.ZONE_PROBABILITIES_DIM, size=3, stride=3)], data_offset=0)
    return serialize(types[FLOAT64_ARRAY](layout=layout, data=data))


def diagnostic_array(stamp_ns: int, statuses: Sequence[tuple[int, str, str, str, Mapping[str, str]]]
                     ) -> bytes:
    """diagnostic_msgs/DiagnosticArray of ``(level, name, message, hardware_id, values)``."""
    types = message_store().types
    status = types['diagnostic_msgs/msg/DiagnosticStatus']
    kv = types['diagnostic_msgs/msg/KeyValue']
    return serialize(types[DIAGNOSTIC_ARRAY](header=_header(stamp_ns), status=[
        status(level=int(level), name=name, message=message, hardware_id=hw,
               values=[kv(key=str(k), value=str(v)) for k, v in values.items()])
        for level, name, message, hw, values in statuses]))


def clock(stamp_ns: int) -> bytes:
    return serialize(message_store().types[CLOCK](clock=_stamp(stamp_ns)))


class JointReading(NamedTuple):
    """One joint_states message read for a joint: the sample, or why there is none."""

    stamp_ns: int
    u: float
    velocity: float
    reason: str | None


def joint_sample(msg: Any, joint: str) -> JointReading:
    """Sample ``(stamp, effort, velocity)`` of ``joint`` from a JointState-like message.

    The same rule as the live node's ``ros.conversions.parse_joint_state`` (which this
    module cannot import: it needs rclpy's message classes): the joint is picked by name
    (its first entry); ``reason`` is ``other_joint`` if it is not named, ``no_velocity``,
    then ``no_effort`` if that array has no entry at its index, ``malformed`` otherwise.
    Values themselves (NaN, inf) are passed on: the pipeline counts those.
    """
    try:
        names = list(msg.name)
        if joint not in names:
            return JointReading(0, math.nan, math.nan, 'other_joint')
        i = names.index(joint)
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        if len(msg.velocity) <= i:
            return JointReading(stamp, math.nan, math.nan, 'no_velocity')
        if len(msg.effort) <= i:
            return JointReading(stamp, math.nan, math.nan, 'no_effort')
        return JointReading(stamp, float(msg.effort[i]), float(msg.velocity[i]), None)
    except (AttributeError, TypeError, ValueError, IndexError, OverflowError):
        return JointReading(0, math.nan, math.nan, 'malformed')


# =========================================================================== reading


@dataclass(frozen=True)
class TopicEntry:
    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class BagInfo:
    """What a bag's metadata says: topics with types and counts, and custom_data."""

    path: Path
    topics: dict[str, TopicEntry]
    message_count: int
    start_ns: int
    duration_ns: int
    custom: dict[str, str]

    def model(self) -> SandwichModel | None:
        """The model recorded in the bag's metadata (bags made by this package), if any."""
        text = self.custom.get(META_MODEL)
        if not text:
            return None
        try:
            return model_from_dict(json.loads(text))
        except (ValueError, SandwichError) as err:
            msg = f'{self.path}: the model in metadata.yaml is invalid: {err}'
            raise BagError(msg) from err


#: the MCAP magic, at the start and the end of a file
MCAP_MAGIC = b'\x89MCAP0\r\n'
#: the Footer record (opcode, length 20, summary start, summary offset start, crc) + magic
_FOOTER_HEAD = b'\x02\x14\x00\x00\x00\x00\x00\x00\x00'
#: metadata.yaml larger than this is refused before any YAML is read (Jazzy's for a bag
#: of a thousand topics and files is < 1 MB)
MAX_METADATA_BYTES = 4 << 20
#: nesting of metadata.yaml refused beyond this (rosbag2 writes 6 levels)
MAX_METADATA_DEPTH = 32
#: an MCAP chunk declaring more uncompressed bytes than this is refused (rosbag2 writes
#: ≈ 1 MiB chunks): a lying size field cannot make a reader allocate more
MAX_CHUNK_BYTES = 256 << 20


def _partial_recordings(path: Path) -> list[Path]:
    """Unfinished recordings of ``path`` (a writer's ``.<name>.*.partial/<name>``)."""
    try:
        return sorted(p / path.name for p in path.parent.glob(f'.{path.name}.*.partial')
                      if (p / path.name).is_dir())
    except OSError:
        return []


def _check_path(path: Path) -> None:
    """BagError unless ``path`` is a bag whose files may be handed to rosbags.

    Nothing outside the bag is opened: metadata.yaml is read only if small, has no YAML
    aliases and is shallow; each of its ``relative_file_paths`` must name a regular file
    in the bag directory (no absolute path, no ``..``, no link leading out of it); each
    MCAP file must start with the MCAP magic and end with a footer, else it is refused as
    truncated with the byte offset where its records break and what lies whole before
    it (:func:`scan_mcap`; :func:`recover_bag` writes that into a new bag).
    """
    if not path.exists():
        partial = _partial_recordings(path)
        hint = (f' (an unfinished recording of it is in {partial[0]}: `sandwich recover '
                f'{path}` rebuilds the bag from it)' if partial else '')
        msg = f'{path}: no such bag{hint}'
        raise BagError(msg)
    if path.is_dir():
        if not (path / 'metadata.yaml').is_file():
            found = sorted(p.name for p in path.glob('*.mcap'))[:3]
            hint = (f' (it holds {", ".join(found)}: give the .mcap file itself, or '
                    f'`sandwich recover {path}` writes a complete bag)' if found else '')
            msg = f'{path}: not a rosbag2 directory (no metadata.yaml){hint}'
            raise BagError(msg)
        for file in _metadata_files(path):
            _check_storage_file(file, path)
        return
    if path.suffix != '.mcap':
        msg = f'{path}: not a rosbag2 directory or .mcap file'
        raise BagError(msg)
    _check_storage_file(path, path)


def _metadata_yaml(path: Path) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of ``path/metadata.yaml``, read defensively."""
    import yaml  # type: ignore[import-untyped, unused-ignore]

    meta = path / 'metadata.yaml'
    where = f'{path}: metadata.yaml'
    try:
        if not meta.is_file() or meta.stat().st_size > MAX_METADATA_BYTES:
            msg = f'{where}: larger than {MAX_METADATA_BYTES} bytes or not a regular file'
            raise BagError(msg)
        text = meta.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        if isinstance(err, BagError):
            raise
        msg = f'{where}: cannot read: {err}'
        raise BagError(msg) from err
    try:
        loader_cls = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
        depth = 0
        for event in yaml.parse(text, Loader=loader_cls):   # events only: nothing built
            if isinstance(event, yaml.AliasEvent):
                msg = f'{where}: YAML aliases are not allowed in bag metadata (rosbag2 writes none)'
                raise BagError(msg)
            if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > MAX_METADATA_DEPTH:
                    msg = f'{where}: YAML nested deeper than {MAX_METADATA_DEPTH} levels'
                    raise BagError(msg)
            elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
        data = yaml.load(text, Loader=loader_cls)      # a safe loader (C or Python)
    except yaml.YAMLError as err:
        msg = f'{where}: not valid YAML: {err}'.replace('\n', ' ')
        raise BagError(msg) from err
    info = data.get('rosbag2_bagfile_information') if isinstance(data, dict) else None
    if not isinstance(info, dict):
        msg = f'{where}: no rosbag2_bagfile_information mapping'
        raise BagError(msg)
    return info


def _metadata_files(path: Path) -> list[Path]:
    """The storage files metadata.yaml names, each checked to be a file inside ``path``."""
    where = f'{path}: metadata.yaml'
    info = _metadata_yaml(path)
    rel = info.get('relative_file_paths')
    if not isinstance(rel, list) or not all(isinstance(r, str) for r in rel):
        msg = f'{where}: relative_file_paths: expected a list of file names'
        raise BagError(msg)
    mode = str(info.get('compression_mode') or '').lower()
    if mode == 'file':
        msg = (f'{where}: compression_mode file (whole files zstd-compressed) is not read '
               f'here: decompress the bag first (ros2 bag convert, or zstd -d on each file)')
        raise BagError(msg)
    root = path.resolve()
    files = []
    for r in rel:
        pure = PurePosixPath(r)
        if not r or pure.is_absolute() or '..' in pure.parts or '\\' in r or '\x00' in r:
            msg = (f'{where}: relative_file_paths: {r!r} is not a file name inside the bag '
                   f'directory (absolute and ../ paths are refused)')
            raise BagError(msg)
        file = path / pure.name          # what rosbags opens (pre-v4 paths began bagname/)
        try:
            real = file.resolve()
            st = file.stat()
        except OSError:
            msg = f'{path}: {file.name}: missing (named in metadata.yaml)'
            raise BagError(msg) from None
        if real.parent != root:
            msg = f'{path}: {file.name}: leads out of the bag directory (to {real}); not opened'
            raise BagError(msg)
        if not stat.S_ISREG(st.st_mode):
            msg = f'{path}: {file.name}: not a regular file; not opened'
            raise BagError(msg)
        files.append(file)
    return files


def _file_name(file: Path, bag: Path) -> str:
    """How an error names a file of a bag: ``BAG: NAME`` (or the file given itself)."""
    return str(file) if file == bag or file.parent != bag else f'{bag}: {file.name}'


def _check_storage_file(file: Path, bag: Path) -> None:
    """BagError unless ``file`` (MCAP) starts with the magic and ends with a footer."""
    if file.suffix != '.mcap':
        return                                    # sqlite3: rosbags' own checks
    where = _file_name(file, bag)
    try:
        st = file.stat()
        if not stat.S_ISREG(st.st_mode):
            msg = f'{where}: not a regular file; not opened'
            raise BagError(msg)
        with file.open('rb') as f:
            head = f.read(8)
            tail = b''
            if st.st_size >= 8 + 37:
                f.seek(st.st_size - 37)
                tail = f.read(37)
    except OSError as err:
        if isinstance(err, BagError):
            raise
        msg = f'{where}: cannot read: {err.strerror or err}'
        raise BagError(msg) from err
    if st.st_size == 0:
        msg = f'{where}: empty file (0 bytes), not an MCAP file'
        raise BagError(msg)
    if head != MCAP_MAGIC[:len(head)] or len(head) < 8:
        what = 'cut short inside the MCAP magic' if head == MCAP_MAGIC[:len(head)] else \
            'does not start with the MCAP magic'
        msg = f'{where}: not an MCAP file ({st.st_size} bytes; {what})'
        raise BagError(msg)
    if tail[:9] != _FOOTER_HEAD or tail[-8:] != MCAP_MAGIC:
        scan = scan_mcap(file, check=False)     # nothing decompressed: memory of a record
        msg = scan.refusal(bag)
        raise BagError(msg)


def _open_error(path: Path, err: BaseException) -> BagError:
    text = str(err).strip() or type(err).__name__
    return BagError(f'{path}: cannot read bag: {text}'.replace('\n', ' '))


#: what reading a damaged bag can raise inside rosbags and its decompressors
_READ_ERRORS: tuple[type[BaseException], ...] = (
    OSError, ValueError, KeyError, IndexError, TypeError, AttributeError, EOFError,
    struct.error, AssertionError, RuntimeError, UnicodeDecodeError, MemoryError,
)


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag2 import ReaderError

    extra: list[type[BaseException]] = []
    with contextlib.suppress(ImportError):    # what rosbags' zstd raises on a damaged chunk
        from backports.zstd import ZstdError
        extra.append(ZstdError)
    return (ReaderError, zlib.error, *extra, *_READ_ERRORS)


def bag_info(path: str | Path) -> BagInfo:
    """Topics, counts and custom_data of a rosbag2 directory or .mcap file."""
    path = Path(path)
    _check_path(path)
    from rosbags.rosbag2 import Reader

    try:
        with Reader(path) as reader:
            entries = {name: TopicEntry(name, info.msgtype or '', info.msgcount)
                       for name, info in reader.topics.items()}
            count, start, duration = reader.message_count, reader.start_time, reader.duration
            custom = dict(getattr(reader.storage.metadata, 'custom', None) or {})
    except _reader_errors() as err:
        raise _open_error(path, err) from err
    return BagInfo(path, entries, count, start if count else 0, duration if count else 0,
                   {str(k): str(v) for k, v in custom.items()})


def iter_raw(path: str | Path, wanted: Iterable[str] | None = None, *, fast: bool = True
             ) -> Iterator[tuple[str, str, int, bytes]]:
    """``(topic, msgtype, log_time_ns, cdr bytes)`` in log-time order, the order rosbags'
    reader gives; errors are BagError, also (after the last message) if a topic gave
    other than the count its index lists.

    ``fast`` (default): an MCAP bag's chunks are read directly, one at a time
    (:func:`_mcap_payloads_many`, its records walked where its message index is damaged),
    so memory is one chunk's; rosbags' reader holds each chunk's messages as objects
    (measured: ≈ 8× the chunk).  Where that cannot give rosbags' order (chunks that
    overlap in time, an unindexed file, not MCAP) the bag is read through rosbags."""
    path = Path(path)
    _check_path(path)
    names = None if wanted is None else set(wanted)
    if fast:
        try:
            listed, chunks = _fast_raw(path, names)
        except _FastReadUnsupported:
            chunks = None
        if chunks is not None:
            seen: Counter[str] = Counter()
            try:
                for messages in chunks:
                    for item in messages:
                        seen[item[0]] += 1
                        yield item
            except _FastReadUnsupported as err:     # damage rosbags cannot read either
                raise _open_error(path, err) from err
            _check_counts(path, listed, seen)
            return
    yield from _rosbags_raw(path, names)


def _fast_raw(path: Path, names: set[str] | None
              ) -> tuple[dict[str, int], Iterator[Iterator[tuple[str, str, int, bytes]]]]:
    """The counts the index lists per topic, and per chunk (read when its turn comes) its
    messages in rosbags' order; :class:`_FastReadUnsupported` here, before any message is
    given, where rosbags' order cannot be given."""
    info = bag_info(path)
    topics_ = [t for t in info.topics if names is None or t in names]
    listed = {t: info.topics[t].count for t in topics_}
    types = {t: info.topics[t].msgtype for t in topics_}
    if not all(types.values()):                 # connections of one topic disagree on it
        raise _FastReadUnsupported('a topic of several types')
    if not topics_:
        return listed, iter(())
    source = _mcap_payloads_many(path, topics_, None, merged=True)
    first = next(source, None)                  # the plan, the first chunk: may refuse

    def messages(per_topic: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
                 ) -> Iterator[tuple[str, str, int, bytes]]:
        parts: list[Any] = [(t, v) for t, v in per_topic.items() if v[1].shape[0]]
        per_topic.clear()
        if not parts:
            return
        raw = parts[0][1][0]
        names_ = [t for t, _ in parts]
        # the topics' messages gathered into one set of arrays, each topic's dropped once
        # copied; offsets and lengths as int32 (a chunk is at most MAX_CHUNK_BYTES): 18 bytes
        # a message where int64 copies beside the topics' own came to 56
        n = sum(v[1].shape[0] for _, v in parts)
        owner = np.empty(n, dtype=np.uint16 if len(parts) < 1 << 16 else np.int64)
        starts = np.empty(n, dtype=np.int32)
        lengths = np.empty(n, dtype=np.int32)
        logs = np.empty(n, dtype=np.int64)
        a = 0
        for i in range(len(parts)):
            v = parts[i][1]
            parts[i] = None
            b = a + v[1].shape[0]
            owner[a:b] = i
            starts[a:b] = v[1]
            lengths[a:b] = v[2]
            logs[a:b] = v[3]
            a = b
            v = None
        order = np.lexsort((starts, logs))         # by log time, ties in file order
        mv = raw.data                               # a memoryview of the chunk
        for a in range(0, order.shape[0], 1024):    # Python ints for 1024 at a time
            at = order[a:a + 1024]
            for i, s_, n_, log in zip(owner[at].tolist(), starts[at].tolist(),
                                      lengths[at].tolist(), logs[at].tolist()):
                yield names_[i], types[names_[i]], log, mv[s_:s_ + n_].tobytes()

    def chunks() -> Iterator[Iterator[tuple[str, str, int, bytes]]]:
        nonlocal first
        per = first
        first = None
        while per is not None:
            yield messages(per)
            per = next(source, None)

    return listed, chunks()


def _check_counts(path: Path, listed: Mapping[str, int], seen: Mapping[str, int]) -> None:
    """BagError if a topic gave other than the count its index lists: a damaged chunk
    whose records no longer tile it reads short, never silently."""
    short = [f'{seen.get(t, 0)} of the {n} listed on {t}' for t, n in sorted(listed.items())
             if n and seen.get(t, 0) != n]
    if short:
        msg = f'{path}: messages read: {", ".join(short)}: the bag is damaged'
        raise BagError(msg)


def _rosbags_raw(path: Path, names: set[str] | None) -> Iterator[tuple[str, str, int, bytes]]:
    """:func:`iter_raw` through rosbags' reader."""
    from rosbags.rosbag2 import Reader

    seen: Counter[str] = Counter()
    listed: dict[str, int] = {}
    try:
        with Reader(path) as reader:
            conns = [c for c in reader.connections if names is None or c.topic in names]
            if not conns:
                return
            listed = {c.topic: reader.topics[c.topic].msgcount for c in conns}
            for conn, log_ns, data in reader.messages(connections=conns):
                seen[conn.topic] += 1
                yield conn.topic, conn.msgtype, int(log_ns), bytes(data)
    except _reader_errors() as err:
        raise _open_error(path, err) from err
    _check_counts(path, listed, seen)


@dataclass(frozen=True)
class JointSamples:
    """The samples of one joint from a ``joint_states`` topic, in bag order."""

    topic: str
    joint: str
    stamp_ns: np.ndarray    #: (N,) int64 header stamps
    u: np.ndarray           #: (N,) effort [V]
    velocity: np.ndarray    #: (N,) velocity [m/s]
    log_ns: np.ndarray      #: (N,) int64 bag log times
    messages: int           #: messages on the topic
    malformed: dict[str, int] = field(default_factory=dict)  #: reason → count

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def find_joint_states_topic(info: BagInfo, topic: str | None = None) -> str:
    """The joint_states topic: ``topic`` if given, else ``/joint_states``, else the one
    JointState topic whose name ends in ``joint_states``."""
    if topic is not None:
        name = topic if topic.startswith('/') else '/' + topic
        if name not in info.topics:
            msg = f'{info.path}: no topic {name} (topics: {", ".join(sorted(info.topics)) or "none"})'
            raise BagError(msg)
        if info.topics[name].msgtype != JOINT_STATE:
            msg = (f'{info.path}: topic {name} has type {info.topics[name].msgtype}, '
                   f'expected {JOINT_STATE}')
            raise BagError(msg)
        return name
    default = '/' + topics.JOINT_STATES
    if default in info.topics and info.topics[default].msgtype == JOINT_STATE:
        return default
    found = sorted(t for t, e in info.topics.items()
                   if e.msgtype == JOINT_STATE and t.endswith(topics.JOINT_STATES)
                   and '/truth/' not in t)
    if len(found) == 1:
        return found[0]
    if not found:
        msg = (f'{info.path}: no {JOINT_STATE} topic named joint_states '
               f'(topics: {", ".join(sorted(info.topics)) or "none"})')
    else:
        msg = f'{info.path}: several joint_states topics ({", ".join(found)}); choose one with --topic'
    raise BagError(msg)


def read_joint_states(path: str | Path, *, joint: str | None = None,
                      topic: str | None = None) -> JointSamples:
    """The samples of ``joint`` (default ``x_axis``) from the bag's joint_states topic.

    Messages that cannot be decoded or lack the joint, its effort or its velocity are
    counted in ``malformed`` by reason and left out; a bag with none usable is an error.
    """
    path = Path(path)
    info = bag_info(path)
    reader = JointStream(path, info, find_joint_states_topic(info, topic), joint)
    try:
        parts = list(reader.blocks())
    except _FastReadUnsupported:
        reader.fast = False
        parts = list(reader.blocks())
    reader.finish()

    def cat(attr: str, dtype: Any) -> np.ndarray:
        return np.concatenate([getattr(b, attr) for b in parts]).astype(dtype, copy=False)
    samples = JointSamples(reader.topic, reader.joint, cat('stamp_ns', np.int64),
                           cat('u', float), cat('velocity', float), cat('log_ns', np.int64),
                           reader.messages, dict(reader.malformed))
    parts.clear()
    heap.give_back()
    return samples


class JointBlock(NamedTuple):
    """Consecutive usable samples of a joint_states topic, in bag order."""

    stamp_ns: np.ndarray    #: (n,) int64 header stamps
    u: np.ndarray           #: (n,) effort [V]
    velocity: np.ndarray    #: (n,) velocity [m/s]
    log_ns: np.ndarray      #: (n,) int64 bag log times

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass
class JointStats:
    """What the reading of a joint_states topic found (no samples kept)."""

    topic: str
    joint: str
    samples: int = 0
    messages: int = 0
    malformed: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return self.samples


class _FastReadUnsupported(Exception):  # a signal, not an error
    """The fast MCAP reader cannot vouch for this bag; the rosbags reader takes it."""


#: messages per block when a topic's payloads are gathered one message at a time (through
#: rosbags, or where the fast reader refused mid-way; the fast reader gives one block per
#: chunk): each a bytes object until its block is joined, so ≈ 140 kB of them at a time
#: (10 000 held 1.4 MB, more than the input chunk itself)
READ_BLOCK = 1024


def _joint_fallback(joint: str) -> cdr.Fallback:
    """One payload through the typestore and :func:`joint_sample`: the reference reading."""
    def read(data: bytes) -> tuple[str | None, int, float, float, Sequence[str] | None]:
        msg = deserialize(data, JOINT_STATE)
        r = joint_sample(msg, joint)
        try:
            names = [str(n) for n in msg.name]
        except (AttributeError, TypeError):
            names = None
        return r.reason, r.stamp_ns, r.u, r.velocity, names
    return read


#: payloads per call of the joint_states parser (:meth:`JointStream._parse`)
PARSE_ROWS = 1024


class JointStream:
    """The usable samples of ``joint`` on a joint_states topic, streamed block by block.

    :meth:`blocks` yields :class:`JointBlock` in the bag's log-time order (the rosbags
    reader's, ties in file order), counting the messages that are not samples by reason
    as :func:`read_joint_states` does (it is built on this); :meth:`finish` raises its
    errors for a topic without usable samples.  Payloads are read in bulk
    (:class:`cdr.JointStateParser`); with ``fast`` (default) the MCAP chunks are read
    directly (:func:`_mcap_payloads`: by their message indexes where those vouch for
    every message, else by walking the chunk's records, :attr:`walked`), else through
    rosbags.  Memory is one block's: no chunk is held while its block is out.
    """

    def __init__(self, path: Path, info: BagInfo, topic: str, joint: str | None = None, *,
                 fast: bool = True) -> None:
        self.path = path
        self.info = info
        self.topic = topic
        self.joint = joint or topics.DEFAULT_JOINT
        self.fast = fast
        self.stats = JointStats(self.topic, self.joint)
        self.names_seen: set[str] = set()
        self.malformed: Counter[str] = Counter()
        self.parser = cdr.JointStateParser(self.joint, _joint_fallback(self.joint))
        self.used_fast = False
        #: file offsets of the chunks whose message indexes could not vouch for every
        #: message, read by walking their records (:func:`_chunk_split`)
        self.walked: list[int] = []

    @property
    def messages(self) -> int:
        return self.stats.messages

    @property
    def samples(self) -> int:
        return self.stats.samples

    def _reset(self) -> None:
        self.walked = []
        self.stats = JointStats(self.topic, self.joint)
        self.names_seen = set()
        self.malformed = Counter()

    def blocks(self) -> Iterator[JointBlock]:
        """The blocks of samples; the fast reader's refusal mid-way raises
        :class:`_FastReadUnsupported` (callers start again with ``fast=False``).

        On the fast path the payload templates are checked against the typestore after
        their block is handed out, when the caller asks for the next (so the first block
        can go to the pipelines before the typestore is loaded): a disagreement is such a
        refusal.
        """
        self._reset()
        if self.fast:
            self.parser = cdr.JointStateParser(self.joint, _joint_fallback(self.joint),
                                               defer=True)
            try:
                source = _mcap_payloads(self.path, self.topic, walked=self.walked)
                first = next(source, None)
            except _FastReadUnsupported:
                source, first = None, None
            if source is not None:
                self.used_fast = True
                # no chunk is held here while its block is out (memory is one chunk's)
                block = self._parse(*first) if first is not None else None
                first = None
                while block is not None:
                    yield block
                    block = None        # not held while the next chunk is decompressed
                    if not self.parser.verify():
                        msg = 'a payload template disagrees with the typestore'
                        raise _FastReadUnsupported(msg)
                    item = next(source, None)
                    block = self._parse(*item) if item is not None else None
                    item = None
                return
        self.used_fast = False
        self.parser = cdr.JointStateParser(self.joint, _joint_fallback(self.joint))
        for item in _rosbags_payloads(self.path, self.topic):
            block = self._parse(*item)
            item = None
            yield block

    def _parse(self, buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
               logs: np.ndarray) -> JointBlock:
        """A chunk's payloads, parsed :data:`PARSE_ROWS` at a time (the parser's working
        arrays are a slice's, not the chunk's)."""
        n = int(starts.shape[0])
        parts = [self._parse_slice(buf, starts[a:a + PARSE_ROWS], lengths[a:a + PARSE_ROWS],
                                   logs[a:a + PARSE_ROWS]) for a in range(0, n, PARSE_ROWS)]
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return self._parse_slice(buf, starts, lengths, logs)
        return JointBlock(*(np.concatenate(cols) for cols in zip(*parts)))

    def _parse_slice(self, buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
                     logs: np.ndarray) -> JointBlock:
        res = self.parser.parse(buf, starts, lengths)
        n = int(starts.shape[0])
        self.stats.messages += n
        counts = np.bincount(res.reason, minlength=len(cdr.REASONS)).tolist()
        for code, count in enumerate(counts):
            if code and count:
                self.malformed[cdr.REASONS[code]] += count   # type: ignore[index]
        for _, names in res.other_names:
            if len(self.names_seen) < 20:
                self.names_seen.update(names)
        ok = res.reason == 0
        self.stats.samples += int(np.count_nonzero(ok))
        self.stats.malformed = dict(self.malformed)
        return JointBlock(res.stamp_ns[ok], res.u[ok], res.velocity[ok],
                          logs[ok].astype(np.int64, copy=False))

    def finish(self) -> JointStats:
        """The counts; BagError if no message was a usable sample, or if fewer or more
        messages were read than the bag's index lists (a damaged chunk whose records no
        longer tile it: never a silently shorter reading)."""
        listed = self.info.topics[self.topic].count if self.topic in self.info.topics else 0
        if listed and self.stats.messages != listed:
            msg = (f'{self.path}: {self.stats.messages} messages on {self.topic} could be read, '
                   f'its index lists {listed}: the bag is damaged')
            raise BagError(msg)
        if not self.stats.samples:
            path, name, total, malformed = self.path, self.topic, self.stats.messages, self.malformed
            if total == 0:
                msg = f'{path}: topic {name} has no messages'
            elif malformed.get('other_joint') and set(malformed) <= {'other_joint', 'malformed'}:
                found = ', '.join(sorted(self.names_seen)) or 'none'
                msg = (f"{path}: no {name} message has joint '{self.joint}' (joints found: "
                       f'{found}); choose one with --joint')
            else:
                why = ', '.join(f'{k} {v}' for k, v in sorted(malformed.items()))
                msg = f'{path}: none of the {total} messages on {name} is usable ({why})'
            raise BagError(msg)
        return self.stats


def _rosbags_payloads(path: Path, topic: str, block: int = READ_BLOCK
                      ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``(buf, starts, lengths, log_ns)`` per block of messages, read by rosbags."""
    datas: list[bytes] = []
    logs: list[int] = []

    def pack() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        lengths = np.fromiter((len(d) for d in datas), dtype=np.int64, count=len(datas))
        starts = np.zeros(len(datas), dtype=np.int64)
        np.cumsum(lengths[:-1], out=starts[1:])
        buf = cdr.as_uint8(b''.join(datas))
        return buf, starts, lengths, np.array(logs, dtype=np.int64)

    for _, _, log_ns, data in iter_raw(path, [topic]):
        datas.append(data)
        logs.append(log_ns)
        if len(datas) >= block:
            yield pack()
            datas, logs = [], []
    if datas:
        yield pack()


# --------------------------------------------------------------------------- fast MCAP reading


def _zstd_module() -> Any:
    """The zstd module rosbags brings (``backports.zstd``; ``compression.zstd`` from
    Python 3.14): the fallback where zstandard (the mcap package's) is missing, and
    :func:`_chunk_records`' streaming decompressor."""
    if sys.version_info >= (3, 14):
        from compression import zstd  # type: ignore[import-not-found]
    else:
        from backports import zstd  # type: ignore[import-not-found,no-redef]
    return zstd


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == '':
        return data
    if compression == 'zstd':
        # zstandard (the mcap package's) decompresses a frame that states its size into one
        # buffer of that size; backports.zstd (rosbags') grows its output in blocks and
        # joins them: twice the chunk at the end (measured: 3.7 MB against 1.95 MB for
        # 1.85 MB of chunks)
        try:
            import zstandard
        except ImportError:  # pragma: no cover - mcap depends on zstandard
            d = _zstd_module().ZstdDecompressor()   # bounded: a lying size cannot blow up
            out = bytes(d.decompress(data, max_length=size))
            if not d.eof or d.unused_data:
                msg = f'the data does not decompress to {size} bytes'
                raise ValueError(msg) from None
            return out
        # bounded: a frame stating another size than the chunk's is refused before any
        # allocation (its stated size is what zstandard allocates); one without a size gets
        # the chunk's; a frame that ends early, or with bytes after it, fails
        stated = zstandard.frame_content_size(data)
        if stated not in (-1, size):
            msg = f'the data states {stated} bytes, not {size}'
            raise ValueError(msg)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size,
                                                       allow_extra_data=False)
    if compression == 'lz4':
        from lz4.frame import LZ4FrameDecompressor  # type: ignore[import-untyped]
        return bytes(LZ4FrameDecompressor().decompress(data, max_length=size))
    raise _FastReadUnsupported(compression)


def _storages(reader: Any) -> list[Any]:
    """The MCAP storages of a rosbags reader, in the order rosbags reads them."""
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader

    storage = reader.storage
    if isinstance(storage, McapReader):
        return [storage]
    if isinstance(storage, DirectoryReader):
        if storage.metadata.compression_mode == 'message':
            raise _FastReadUnsupported('message compression')
        if not all(isinstance(s, McapReader) for s in storage.storages):
            raise _FastReadUnsupported('not mcap')
        return list(storage.storages)
    raise _FastReadUnsupported('storage')


def _channel_ids(reader: Any, storage: Any, topic: str,
                 msgtypes: Collection[str] | None = (JOINT_STATE,)) -> set[int]:
    """Channel ids in ``storage`` whose messages rosbags gives for ``topic`` (its own
    matching); _FastReadUnsupported for a type not in ``msgtypes`` (None: any)."""
    wanted = [c for c in reader.connections if c.topic == topic]
    ids = set()
    for x in storage.connections:
        for y in wanted:
            if (y.topic == x.topic and y.msgtype == x.msgtype and y.ext == x.ext
                    and (not x.digest or not y.digest or y.digest == x.digest)):
                if msgtypes is not None and x.msgtype not in msgtypes:
                    raise _FastReadUnsupported('type')
                ids.add(int(x.id))
                break
    return ids


def _u64(raw: np.ndarray, at: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(cdr.gather(raw, at, 8)).view('<u8').reshape(-1)


def _mcap_payloads(path: Path, topic: str, msgtypes: Collection[str] = (JOINT_STATE,), *,
                   walked: list[int] | None = None
                   ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``(chunk, starts, lengths, log_ns)`` of ``topic``'s messages per MCAP chunk, in the
    order the rosbags reader gives them, read from the chunks and their message indexes.

    rosbags' own index of the bag (its reader's summary, channel matching and chunk
    selection) picks the chunks; the message index records after each chunk give the
    records' offsets.  Those are checked to cover the whole chunk (every record indexed is
    a message of its channel; whatever lies between is a record that is not a message, or
    a message of another topic), so no message of the topic can be missed; where they
    cannot vouch for that, the chunk's records are walked as rosbags walks them (its
    offset appended to ``walked``).  Anything else — overlapping chunks, an unindexed
    file, a bad checksum, records that rosbags cannot read either — raises
    :class:`_FastReadUnsupported` (before or while reading; no payload is given twice).
    """
    for per_topic in _mcap_payloads_many(path, [topic], msgtypes, walked=walked):
        yield per_topic.pop(topic)            # this frame keeps no chunk while suspended


def _mcap_payloads_many(path: Path, names: Sequence[str], msgtypes: Collection[str] | None,
                        *, walked: list[int] | None = None, merged: bool = False
                        ) -> Iterator[dict[str, tuple[np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray]]]:
    """:func:`_mcap_payloads` of several topics in one pass: per chunk (each read and
    checked once) the payloads of every topic the chunk holds, each topic's chunks in the
    order :func:`_mcap_payloads` gives them.  ``msgtypes`` None: of any type.  ``merged``:
    the chunks of all the topics together must not overlap in time either (so that one
    chunk after the other is rosbags' order of all their messages, :func:`iter_raw`).
    ``walked``: see :func:`_chunk_split`."""
    from rosbags.rosbag2 import Reader

    try:
        reader_cm = Reader(path)
        reader = reader_cm.__enter__()
    except _reader_errors() as err:
        raise _FastReadUnsupported(str(err)) from err
    try:
        plan = []
        for storage in _storages(reader):
            groups = {}
            order: dict[int, Any] = {}                # chunk offset → chunk, of any topic
            for topic in names:
                ids = _channel_ids(reader, storage, topic, msgtypes)
                if not ids:
                    continue
                if not storage.chunks:
                    raise _FastReadUnsupported('unindexed mcap')
                chunks = [c for c in storage.chunks if any(c.channel_count.get(i, 0) for i in ids)]
                _check_sequential(chunks)
                groups[topic] = (ids, {c.chunk_start_offset for c in chunks})
                order.update((c.chunk_start_offset, c) for c in chunks)
            if groups:
                union = _check_sequential(list(order.values())) if merged else sorted(
                    order.values(), key=_chunk_order)
                plan.append((Path(storage.path), groups, union))
        for file, groups, union in plan:
            with open(file, 'rb') as f:
                for chunk in union:
                    here = {t: ids for t, (ids, offsets) in groups.items()
                            if chunk.chunk_start_offset in offsets}
                    yield _chunk_split(f, chunk, here, walked)
    except (_FastReadUnsupported, BagError):      # (a BagError is an OSError)
        raise
    except _reader_errors() as err:               # zlib.error among them
        raise _FastReadUnsupported(str(err)) from err
    finally:
        with contextlib.suppress(Exception):
            reader_cm.__exit__(None, None, None)


def _chunk_order(chunk: Any) -> tuple[int, int]:
    """rosbags' order of a storage's chunks: message start time, then file offset."""
    return chunk.message_start_time, chunk.chunk_start_offset


def _check_sequential(chunks: list[Any]) -> list[Any]:
    """``chunks`` in rosbags' order (:func:`_chunk_order`); :class:`_FastReadUnsupported`
    if any two overlap in time (rosbags then merges their messages)."""
    chunks = sorted(chunks, key=_chunk_order)
    for a, b in itertools.pairwise(chunks):
        if not (a.message_end_time < b.message_start_time or (
                a.message_end_time == b.message_start_time
                and a.chunk_start_offset < b.chunk_start_offset)):
            raise _FastReadUnsupported('overlapping chunks')
    return chunks


class _IndexUnusable(Exception):
    """A chunk's message indexes cannot vouch for every message it holds."""


def _indexed_records(f: Any, chunk: Any, plain: bytes, raw: np.ndarray, usize: int,
                     ids: set[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(offset, channel id, record length)`` of the message records the chunk's message
    indexes list, in file order, checked to leave out no message of the channels ``ids``
    (every record indexed is a message of its channel, and whatever lies between is a
    record that is not a message, or a message of another channel); :class:`_IndexUnusable`
    where they cannot vouch for that.  Each index record is read from the file in turn,
    and offsets are int32 (a chunk holds at most :data:`MAX_CHUNK_BYTES`): ≈ 30 bytes per
    record at the peak."""
    base = chunk.chunk_start_offset + chunk.chunk_length
    region_end = base + chunk.message_index_length
    offs: list[np.ndarray] = []
    owners: list[np.ndarray] = []
    for cid, at in chunk.message_index_offsets.items():
        if at < base or at + 15 > region_end:
            raise _IndexUnusable('message index outside its region')
        f.seek(at)
        head = f.read(15)
        if len(head) != 15:
            raise _IndexUnusable('message index outside its region')
        rop, rlen, rcid, nbytes = struct.unpack('<BQHI', head)
        if rop != 0x07 or rcid != cid or nbytes % 16 or 15 + nbytes > 9 + rlen or \
                at + 15 + nbytes > region_end:
            raise _IndexUnusable('bad message index')
        body = f.read(nbytes)
        if len(body) != nbytes:
            raise _IndexUnusable('bad message index')
        if not nbytes:
            continue
        o64 = np.frombuffer(body, dtype='<u8')[1::2]          # (log time, offset) pairs
        if int(o64.max()) + cdr.MESSAGE_HEADER > usize:
            raise _IndexUnusable('message index offsets')
        o = o64.astype(np.int32)
        del o64, body
        o.sort()
        # per channel the records are usually evenly spaced: strided views, no gathering
        if not np.all(raw[o] == cdr.OP_MESSAGE):
            raise _IndexUnusable('indexed record is not a message')
        if np.any(cdr.gather(raw, o + 9, 2).copy().view('<u2').reshape(-1) != cid):
            raise _IndexUnusable('indexed message of another channel')
        offs.append(o)
        owners.append(np.full(o.size, cid, dtype=np.uint16))
    if not offs:
        raise _IndexUnusable('no message index')
    off = np.concatenate(offs)
    del offs
    order = np.argsort(off, kind='stable')
    off = off[order]
    owner = np.concatenate(owners)[order]
    del owners, order
    if np.any(off[1:] == off[:-1]):
        raise _IndexUnusable('message index offsets')
    rlen64 = _u64(raw, off + 1)
    if np.any(rlen64 < 22) or np.any(rlen64 > usize):
        raise _IndexUnusable('message index offsets')
    rlen = rlen64.astype(np.int32)
    del rlen64
    ends = off + 9 + rlen                     # < 2 × MAX_CHUNK_BYTES: fits int32
    if ends[-1] > usize or np.any(ends[:-1] > off[1:]):
        raise _IndexUnusable('overlapping records')
    gaps = [(0, int(off[0]))] + [(int(ends[i]), int(off[i + 1]))
                                 for i in np.flatnonzero(ends[:-1] != off[1:]).tolist()]
    gaps.append((int(ends[-1]), usize))
    del ends
    for a, b in gaps:                         # what the indexes leave out: no message of ours
        while a < b:
            if a + 9 > b:
                raise _IndexUnusable('bad record')
            rop, rl = struct.unpack_from('<BQ', plain, a)
            if rop == cdr.OP_MESSAGE and (rl < 2 or struct.unpack_from('<H', plain, a + 9)[0] in ids):
                raise _IndexUnusable('message missing from the index')
            a += 9 + rl
        if a != b:
            raise _IndexUnusable('records do not tile the chunk')
    return off, owner, rlen


def _walked_records(plain: bytes, usize: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(offset, channel id, record length)`` of every message record of a decompressed
    chunk, found by walking its records from the start as rosbags' reader does (its
    ``msgsrc``): the same messages, and :class:`_FastReadUnsupported` exactly where it
    fails (a length cut short, a message record overrunning the chunk or shorter than its
    22-byte head); a record of another kind overrunning the end ends the walk, as there."""
    from array import array

    # no Python object per record; int32 offsets and lengths (a chunk holds at most
    # MAX_CHUNK_BYTES) and uint16 channel ids, as the indexed path gives them: 10 bytes a
    # record where int64 took 24
    offs, owners, lens = array('i'), array('H'), array('i')
    unpack = struct.unpack_from
    a = 0
    while a < usize:
        if a + 9 > usize:
            raise _FastReadUnsupported(f'truncated record at offset {a} of the chunk')
        op, rl = unpack('<BQ', plain, a)
        if op == cdr.OP_MESSAGE:
            if a + 9 + rl > usize or rl < 22:
                raise _FastReadUnsupported(f'bad message record at offset {a} of the chunk')
            offs.append(a)
            owners.append(unpack('<H', plain, a + 9)[0])
            lens.append(rl)
        a += 9 + rl
    return (np.frombuffer(offs, dtype=np.int32), np.frombuffer(owners, dtype=np.uint16),
            np.frombuffer(lens, dtype=np.int32))


def _chunk_split(f: Any, chunk: Any, groups: Mapping[Any, set[int]],
                 walked: list[int] | None = None
                 ) -> dict[Any, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """One chunk read, decompressed and checked once; per group (a topic's channel ids)
    its messages, as :func:`_mcap_payloads` gives them.  Where the chunk's message indexes
    cannot vouch for every message (damaged, incomplete), its records are walked instead,
    as rosbags reads every chunk (:func:`_walked_records`), and its offset is appended to
    ``walked``."""
    ids = set().union(*groups.values())
    f.seek(chunk.chunk_start_offset)
    head = f.read(9 + 28)
    if len(head) != 37:
        raise _FastReadUnsupported('truncated chunk')
    op, _length, _start, _end, usize, crc = struct.unpack('<BQQQQI', head)
    (clen,) = struct.unpack('<I', f.read(4))
    compression = f.read(clen).decode('utf-8', 'replace')
    (csize,) = struct.unpack('<Q', f.read(8))
    if (op != 0x06 or compression != chunk.compression or csize != chunk.compressed_size
            or usize != chunk.uncompressed_size):
        raise _FastReadUnsupported('chunk record disagrees with its index')
    if usize > MAX_CHUNK_BYTES:                  # (offsets within it are int32)
        raise _FastReadUnsupported(f'a chunk of {usize} bytes')
    data = f.read(csize)
    if len(data) != csize:
        raise _FastReadUnsupported('truncated chunk')
    try:
        plain = _decompress(data, compression, usize)
    except _FastReadUnsupported:
        raise
    except Exception as err:                  # whatever the decompressor raises
        raise _FastReadUnsupported(str(err)) from err
    if len(plain) != usize or (crc and zlib.crc32(plain) != crc):
        raise _FastReadUnsupported('chunk size or checksum')
    del data                                  # the compressed bytes: no longer needed
    raw = cdr.as_uint8(plain)
    try:
        off, owner, rlen = _indexed_records(f, chunk, plain, raw, usize, ids)
    except _IndexUnusable:
        # rosbags walks the chunk's records whatever its index says: so does this
        off, owner, rlen = _walked_records(plain, usize)
        if walked is not None:
            walked.append(int(chunk.chunk_start_offset))
    out = {}
    for key, group in groups.items():
        mine = np.zeros(owner.shape, dtype=bool)  # np.isin, without its np.unique (numpy.ma)
        for cid in group:
            mine |= owner == cid
        g_off, g_len = off[mine], rlen[mine]
        logs = _u64(raw, g_off + 15).astype(np.int64) if g_off.size else np.zeros(0, dtype=np.int64)
        # rosbags reads [message_start_time, message_end_time + 1) of the chunk's index
        # entry, which holds every message of an intact chunk (its earliest and latest log
        # time): a message outside it is damage, and rosbags would leave it out, so the
        # topic would read short of its count.  Refused here, as soon as it is read, rather
        # than after the whole bag has been estimated.
        outside = (logs < chunk.message_start_time) | (logs > chunk.message_end_time)
        if outside.any():
            msg = (f'{f.name}: {int(np.count_nonzero(outside))} of the {int(logs.shape[0])} '
                   f'messages on {key} in the chunk at byte {chunk.chunk_start_offset} have '
                   f'log times outside the chunk\'s own range: the bag is damaged')
            raise BagError(msg)
        order = np.argsort(logs, kind='stable')   # by log time, ties in file order
        g_off, g_len, logs = g_off[order], g_len[order], logs[order]
        out[key] = (raw, g_off.astype(np.int64) + cdr.MESSAGE_HEADER,
                    g_len.astype(np.int64) - 22, logs)
    return out


# --------------------------------------------------------------------------- damaged MCAP files

_OP_NAMES = {0x01: 'header', 0x02: 'footer', 0x03: 'schema', 0x04: 'channel', 0x05: 'message',
             0x06: 'chunk', 0x07: 'message index', 0x08: 'chunk index', 0x09: 'attachment',
             0x0A: 'attachment index', 0x0B: 'statistics', 0x0C: 'metadata',
             0x0D: 'metadata index', 0x0E: 'summary offset', 0x0F: 'data end'}


@dataclass(frozen=True)
class McapScan:
    """What :func:`scan_mcap` found reading an MCAP file's records from the start."""

    path: Path
    size: int               #: bytes in the file
    complete: bool          #: the records reach a footer and the end magic
    chunks: int             #: chunks read whole (decompressed, sizes and checksums right)
    messages: int           #: messages in them and outside chunks
    good_end: int           #: the byte after the last record read whole
    problem: str | None     #: why the reading stopped before the footer (None: complete)
    #: whether the chunks were decompressed and checked; if not (``check=False``), they
    #: are the chunk records found whole and ``messages`` those their message indexes list
    checked: bool = True

    def refusal(self, bag: Path) -> str:
        """The one-line error for a file that is not complete (see :func:`_check_path`)."""
        recover = f'sandwich recover {bag}'
        if not self.checked:
            return (f'{_file_name(self.path, bag)}: incomplete MCAP file (no valid footer), '
                    f'not read: {self.problem}; before byte {self.good_end} of {self.size}: '
                    f'{self.chunks} whole chunk records, {self.messages} messages in their '
                    f'indexes (`{recover}` checks them and writes them into a new bag)')
        return (f'{_file_name(self.path, bag)}: incomplete MCAP file (no valid footer), not read: '
                f'{self.problem}; readable before byte {self.good_end} of {self.size}: '
                f'{self.chunks} complete chunks, {self.messages} messages '
                f'(`{recover}` writes them into a new bag)')


class _Stop(Exception):
    # the end of a scan, not an error
    """Where and why :func:`scan_mcap` stops."""


#: bytes read and decompressed at a time when a chunk is walked record by record
_PIECE = 1 << 16


#: chunks up to this size may be decompressed in one call by :func:`_chunk_records`
_WHOLE_MAX = 16 << 20


def _whole_frame(f: Any, csize: int, usize: int, at: int) -> memoryview | None:
    """A chunk's zstd frame decompressed in one call where its window is the chunk itself
    (a single-segment frame stating ``usize``: streaming would hold a window as large, plus
    its pieces): ``f`` is positioned at the frame and left after it.  None (``f`` where it
    was) where the frame streams in less, or zstandard is missing."""
    try:
        import zstandard
    except ImportError:  # pragma: no cover - mcap depends on zstandard
        return None
    start = f.tell()
    head = f.read(min(csize, 18))
    f.seek(start)
    try:
        params = zstandard.get_frame_parameters(head)
    except zstandard.ZstdError:
        return None                            # the streaming path says what is wrong
    if params.content_size != usize or params.window_size < usize:
        return None
    data = f.read(csize)
    if len(data) != csize:
        raise _Stop(f'the chunk at byte {at} is cut short')
    try:
        return memoryview(_decompress(data, 'zstd', usize))
    except Exception as err:                   # whatever the decompressor raises
        raise _Stop(f'the chunk at byte {at} does not decompress (zstd: '
                    f'{str(err) or type(err).__name__})') from err


def _chunk_header(f: Any, at: int, length: int) -> tuple[int, int, str, int]:
    """A Chunk record's header (``f`` after the record's 9-byte head, left at its
    compressed data): (uncompressed size, CRC, compression, compressed size); :class:`_Stop`
    where its lengths do not add up, its compression is unknown or it declares more than
    :data:`MAX_CHUNK_BYTES`."""
    if length < 40:
        raise _Stop(f'the chunk record at byte {at} is too short ({length} bytes)')
    head = f.read(32)
    _start, _end, usize, crc, clen = struct.unpack('<QQQII', head)
    if 32 + clen + 8 > length:
        raise _Stop(f'the chunk record at byte {at} is damaged (compression name)')
    compression = f.read(clen).decode('utf-8', 'replace')
    (csize,) = struct.unpack('<Q', f.read(8))
    if 40 + clen + csize != length:
        raise _Stop(f'the chunk record at byte {at} is damaged (compressed size)')
    if usize > MAX_CHUNK_BYTES:
        raise _Stop(f'the chunk at byte {at} declares {usize} uncompressed bytes, more '
                    f'than {MAX_CHUNK_BYTES}')
    if compression not in ('zstd', 'lz4', ''):
        raise _Stop(f'the chunk at byte {at} has an unknown compression {compression!r}')
    return usize, crc, compression, csize


def _index_entries(body: bytes, at: int) -> int:
    """How many messages a Message Index record lists (channel id, then an array of
    (log time, offset) pairs); :class:`_Stop` where its lengths do not add up."""
    if len(body) < 6:
        raise _Stop(f'the message index record at byte {at} is damaged')
    (size,) = struct.unpack_from('<I', body, 2)
    if 6 + size != len(body) or size % 16:
        raise _Stop(f'the message index record at byte {at} is damaged')
    return size // 16


def _chunk_records(f: Any, at: int, length: int, keep: bool) -> tuple[int, list[tuple[int, bytes]]]:
    """Walk the Chunk record of ``length`` bytes at file offset ``at`` (``f`` positioned
    after its 9-byte head), decompressing a piece at a time: its message count and, with
    ``keep``, its inner records ``(opcode, body)``.  :class:`_Stop` unless it decompresses
    to exactly its declared size (and CRC, if any) and its records tile it.  Memory is a
    piece and one record (plus the records kept); for a zstd frame whose window is the
    chunk itself (rosbag2's and rosbags' chunks), where streaming would hold a window as
    large as the chunk, it is decompressed in one call (:func:`_whole_frame`): the chunk."""
    usize, crc, compression, csize = _chunk_header(f, at, length)
    # the streaming decompressor, made (and its module imported) only where the frame is
    # streamed
    make: Callable[[], Any] | None
    if compression == 'zstd':
        def make() -> Any:
            return _zstd_module().ZstdDecompressor()
    elif compression == 'lz4':
        from lz4.frame import LZ4FrameDecompressor
        make = LZ4FrameDecompressor
    else:                           # '': _chunk_header refuses any other compression
        make = None
    left = csize
    produced = 0
    check = 0
    buf = b''                       # decompressed bytes not yet walked
    messages = 0
    kept: list[tuple[int, bytes]] = []

    def pieces() -> Iterator[bytes | memoryview]:
        nonlocal left
        if compression == 'zstd' and 0 < usize <= _WHOLE_MAX:
            whole = _whole_frame(f, left, usize, at)
            if whole is not None:                  # the frame's window is the chunk itself
                left = 0
                for i in range(0, usize, _PIECE):
                    yield whole[i:i + _PIECE]
                return
        dec = make() if make is not None else None
        while left:
            data = f.read(min(left, _PIECE))
            if not data:
                raise _Stop(f'the chunk at byte {at} is cut short')
            left -= len(data)
            if dec is None:
                yield data
                continue
            try:
                out = dec.decompress(data, max_length=_PIECE)
                yield out
                while not dec.needs_input and not dec.eof:
                    yield dec.decompress(b'', max_length=_PIECE)
            except _Stop:
                raise
            except Exception as err:       # whatever the decompressor raises
                raise _Stop(f'the chunk at byte {at} does not decompress ({compression}: '
                            f'{str(err) or type(err).__name__})') from err
        if dec is not None and (not dec.eof or dec.unused_data):
            raise _Stop(f'the chunk at byte {at} does not decompress to one whole frame')

    for out in pieces():
        produced += len(out)
        if produced > usize:
            raise _Stop(f'the chunk at byte {at} decompresses to more than the {usize} bytes '
                        f'it declares')
        if crc:
            check = zlib.crc32(out, check)
        buf += out
        pos = 0
        while len(buf) - pos >= 9:
            op, rlen = struct.unpack_from('<BQ', buf, pos)
            if op in (0x01, 0x02, 0x06) or rlen > usize:
                raise _Stop(f'the records in the chunk at byte {at} are damaged')
            if len(buf) - pos < 9 + rlen:
                break
            messages += op == 0x05
            if keep and op in (0x03, 0x04, 0x05):
                kept.append((op, buf[pos + 9:pos + 9 + rlen]))
            pos += 9 + rlen
        buf = buf[pos:]
    if produced != usize:
        raise _Stop(f'the chunk at byte {at} decompresses to {produced} bytes, not the '
                    f'{usize} it declares')
    if buf:
        raise _Stop(f'the records in the chunk at byte {at} are damaged')
    if crc and check != crc:
        raise _Stop(f'the chunk at byte {at} fails its CRC-32 check')
    return messages, kept


def scan_mcap(path: str | Path, visit: Callable[[int, bytes], None] | None = None, *,
              check: bool = True) -> McapScan:
    """Read an MCAP file's records in order from the start, without its index or summary.

    ``check=False`` (a refusal's summary, :func:`_check_path`) decompresses nothing: a chunk
    counts where its record is whole and its header adds up, and the messages are those its
    Message Index records list.  Memory is then a few records, whatever the chunks hold
    (a 1 MiB chunk of a 0.25 MB file would otherwise need its megabyte).

    Reading stops at the footer, or at the first record that is cut short or damaged (a
    chunk that does not decompress to its declared size, fails its CRC or whose inner
    records do not tile it): what lies before it counts.  ``visit(opcode, body)`` is
    called for every Schema (0x03), Channel (0x04) and Message (0x05) record read, those
    of a chunk only once the whole chunk has been read.  Memory is a 64 KiB piece and one
    record (with ``visit``, also one chunk's records; a chunk declares at most
    :data:`MAX_CHUNK_BYTES`).
    """
    path = Path(path)
    size = path.stat().st_size
    chunks = messages = 0
    good = 0
    problem: str | None = None
    complete = False
    unchecked = not check and visit is None       # chunks counted, not decompressed
    with path.open('rb') as f:
        try:
            if f.read(8) != MCAP_MAGIC:
                raise _Stop('it does not start with the MCAP magic')
            good = 8
            while True:
                at = good
                head = f.read(9)
                if not head:
                    raise _Stop(f'the file ends at byte {at} without a footer')
                if len(head) < 9:
                    raise _Stop(f'a record header at byte {at} is cut short')
                op, length = struct.unpack('<BQ', head)
                name = _OP_NAMES.get(op, f'opcode 0x{op:02x}')
                if length > size - at - 9:
                    raise _Stop(f'the {name} record at byte {at} ({length} bytes) is cut short '
                                f'by the end of the file at byte {size}')
                if op == 0x02:
                    rest = f.read(length + 8)
                    if length != 20 or rest[-8:] != MCAP_MAGIC or at + 9 + 28 != size:
                        raise _Stop(f'the footer at byte {at} is damaged')
                    good, complete = size, True
                    break
                if op == 0x07 and unchecked:      # a message index: what its chunk holds
                    messages += _index_entries(f.read(length), at)
                    good = at + 9 + length
                    continue
                if op not in (0x03, 0x04, 0x05, 0x06):
                    f.seek(length, 1)             # indexes, summary, attachments: not needed
                    good = at + 9 + length
                    continue
                if op == 0x06 and unchecked:
                    _usize, _crc, _comp, csize = _chunk_header(f, at, length)
                    f.seek(csize, 1)
                    chunks += 1
                    good = at + 9 + length
                    continue
                if op == 0x06:
                    n, inner = _chunk_records(f, at, length, visit is not None)
                    messages += n
                    for iop, ibody in inner:
                        visit(iop, ibody)           # type: ignore[misc]
                    chunks += 1
                    good = at + 9 + length
                    continue
                body = f.read(length)           # a schema, channel or message outside chunks
                messages += op == 0x05
                if visit is not None:
                    visit(op, body)
                good = at + 9 + length
        except _Stop as stop:
            problem = str(stop)
    return McapScan(path, size, complete, chunks, messages, good, problem,
                    checked=not unchecked)


#: custom_data key of a recovered bag: what was read and where reading stopped
META_RECOVERED = 'sandwich_estimator.recovered'


@dataclass(frozen=True)
class RecoverSummary:
    """What :func:`recover_bag` read and wrote."""

    path: Path                      #: the bag written
    scans: list[McapScan]           #: one per MCAP file read
    counts: dict[str, int]          #: topic → messages written
    skipped: dict[str, int]         #: reason → messages not written
    first_ns: int                   #: smallest log time written (0: none)
    last_ns: int                    #: largest log time written

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def recover_sources(src: str | Path) -> tuple[list[Path], dict[str, str], Path]:
    """The MCAP files to recover from ``src``, its custom_data and the default output.

    ``src`` is a ``.mcap`` file (output ``<stem>_recovered`` beside it); a bag directory,
    with or without metadata.yaml (its files; output ``<src>_recovered``); or the output
    path of a recording that never finished (a writer killed before closing leaves
    ``.<name>.*.partial/<name>`` beside it, without metadata.yaml: output ``src`` itself).
    """
    src = Path(src)
    if src.is_file():
        if src.suffix != '.mcap':
            msg = f'{src}: not an .mcap file or bag directory'
            raise BagError(msg)
        return [src], {}, src.with_name(f'{src.stem}_recovered')
    if src.is_dir():
        custom: dict[str, str] = {}
        if (src / 'metadata.yaml').is_file():
            info = _metadata_yaml(src)
            files = _metadata_files(src)
            raw = info.get('custom_data')
            if isinstance(raw, dict):
                custom = {str(k): str(v) for k, v in raw.items()}
        else:
            files = sorted(p for p in src.glob('*.mcap') if p.is_file() and not p.is_symlink())
            subs = [d for d in src.iterdir() if d.is_dir() and not d.is_symlink()]
            if not files and len(subs) == 1:      # a writer's .<name>.*.partial directory
                files = sorted(p for p in subs[0].glob('*.mcap')
                               if p.is_file() and not p.is_symlink())
        if not files:
            msg = f'{src}: no .mcap file to recover'
            raise BagError(msg)
        return files, custom, src.with_name(f'{src.name}_recovered')
    partial = _partial_recordings(src)
    if not partial:
        msg = f'{src}: no such bag, .mcap file or unfinished recording of it'
        raise BagError(msg)
    if len(partial) > 1:
        msg = (f'{src}: several unfinished recordings of it ({", ".join(map(str, partial))}); '
               f'give one of them')
        raise BagError(msg)
    files = sorted(p for p in partial[0].glob('*.mcap') if p.is_file() and not p.is_symlink())
    if not files:
        msg = f'{partial[0]}: no .mcap file to recover'
        raise BagError(msg)
    return files, {}, src


def recover_bag(src: str | Path, out: str | Path | None = None, *, overwrite: bool = False,
                custom_data: Mapping[str, str] | None = None) -> RecoverSummary:
    """Rewrite the readable records of a truncated or unfinished bag into a complete one.

    Each MCAP file of ``src`` (see :func:`recover_sources`) is read by :func:`scan_mcap`
    from the start up to the first record cut short or damaged; every message before it
    (whole chunks only) goes, in file order with its log time, into a new bag ``out``
    (default: see there) written by :class:`BagWriter` (atomically: nothing on error), with
    the source's custom_data (plus ``custom_data`` and :data:`META_RECOVERED`).  Messages
    of a channel whose schema is not ROS 2 ``.msg``/``.idl``, not CDR, or unknown to the
    Jazzy typestore are counted in ``skipped``.  BagError if no message is readable.
    """
    files, custom, default_out = recover_sources(src)
    out = Path(out) if out is not None else default_out
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str] | None] = {}   # id → (topic, type), None: skipped
    skipped: Counter[str] = Counter()
    scans: list[McapScan] = []
    span = [0, 0]
    custom = {**custom, **(custom_data or {})}
    custom.setdefault(META_KIND, 'recording')
    custom[META_RECOVERED] = ', '.join(str(f) for f in files)
    with BagWriter(out, overwrite=overwrite, custom_data=custom) as bag:
        for file in files:
            schemas.clear()
            channels.clear()

            def visit(op: int, body: bytes) -> None:
                if op == 0x03:
                    sid, n = struct.unpack_from('<HI', body, 0)
                    name = body[6:6 + n].decode('utf-8', 'replace')
                    (m,) = struct.unpack_from('<I', body, 6 + n)
                    enc = body[10 + n:10 + n + m].decode('utf-8', 'replace')
                    schemas[sid] = name if enc in ('ros2msg', 'ros2idl') else ''
                elif op == 0x04:
                    cid, sid, n = struct.unpack_from('<HHI', body, 0)
                    topic = body[8:8 + n].decode('utf-8', 'replace')
                    (m,) = struct.unpack_from('<I', body, 8 + n)
                    enc = body[12 + n:12 + n + m].decode('utf-8', 'replace')
                    msgtype = schemas.get(sid, '')
                    channels[cid] = (topic, msgtype) if msgtype and enc == 'cdr' else None
                    if channels[cid] is not None:
                        try:
                            bag.add_topic(topic, msgtype)
                        except Exception:  # noqa: BLE001 - a type rosbags cannot describe
                            channels[cid] = None
                elif op == 0x05:
                    cid, _seq, log_ns, _pub = struct.unpack_from('<HIQQ', body, 0)
                    ch = channels.get(cid)
                    if ch is None:
                        skipped['unknown channel or type' if cid not in channels
                                else 'channel not ROS 2 CDR or type unknown'] += 1
                        return
                    bag.write(ch[0], log_ns, body[22:])
                    span[0] = log_ns if not span[0] else min(span[0], log_ns)
                    span[1] = max(span[1], log_ns)

            try:
                scans.append(scan_mcap(file, visit))
            except (OSError, struct.error) as err:
                if isinstance(err, BagError):
                    raise
                msg = f'{file}: cannot read: {err}'
                raise BagError(msg) from err
        counts = {t: c for t, c in bag.counts.items() if c}
        if not counts:
            why = '; '.join(f'{s.path}: {s.problem or "complete"}' for s in scans)
            msg = f'{src}: no message is readable ({why})'
            raise BagError(msg)
    return RecoverSummary(out, scans, counts, dict(skipped), span[0], span[1])


def _attach(log_ns: np.ndarray, ref_log: np.ndarray) -> np.ndarray:
    """Index into ``ref_log`` (sorted) of the nearest log time, for each of ``log_ns``."""
    if ref_log.size == 0:
        return np.zeros(log_ns.shape, dtype=np.int64)
    j = np.clip(np.searchsorted(ref_log, log_ns), 1, max(ref_log.size - 1, 1))
    j = np.minimum(j, ref_log.size - 1)
    left = np.maximum(j - 1, 0)
    use_left = np.abs(log_ns - ref_log[left]) <= np.abs(ref_log[j] - log_ns)
    return np.where(use_left, left, j).astype(np.int64)


class _Rows:
    """The messages of one topic reduced to numbers as they are read: per message its log
    time, an integer (a header stamp, a uint8), a row of float64 (a JointState's position,
    an array's data from its ``data_offset`` on) and, for the message with the smallest log
    time, its names.  Rows of the first message's width are kept in flat ``array``s (8 bytes
    a number, where the deserialised message takes 1–2 kB); rows of any other width aside.
    Nothing is lost against keeping the messages: the readers below select and place rows
    exactly as they did with them."""

    def __init__(self) -> None:
        from array import array

        self.logs = array('q')
        self.ints = array('q')
        self.values = array('d')
        self.width: int | None = None
        self.other: list[tuple[int, int, int, np.ndarray]] = []   #: (order, log, int, row)
        self.first: tuple[int, list[str]] | None = None            #: (log, names)
        self.count = 0

    def add(self, log_ns: int, integer: int, row: Any, names: Sequence[str] = ()) -> None:
        vals = np.asarray(row, dtype=float).reshape(-1)
        if self.width is None:
            self.width = vals.shape[0]
        if self.first is None or log_ns < self.first[0]:
            self.first = (log_ns, list(names))
        if vals.shape[0] == self.width:
            self.logs.append(log_ns)
            self.ints.append(integer)
            self.values.extend(vals.tolist())
        else:
            self.other.append((self.count, log_ns, integer, vals))
        self.count += 1

    def add_many(self, log_ns: np.ndarray, ints: np.ndarray, rows: np.ndarray,
                 names: Sequence[str] = ()) -> None:
        """Messages of one structure at once (all named ``names``), as :meth:`add` each."""
        m = int(log_ns.shape[0])
        if m == 0:
            return
        if self.width is None:
            self.width = int(rows.shape[1])
        at = int(np.argmin(log_ns))                    # the first of the smallest log time
        if self.first is None or int(log_ns[at]) < self.first[0]:
            self.first = (int(log_ns[at]), list(names))
        if rows.shape[1] == self.width:
            # through a byte view of each array: no bytes copy of it on the way
            self.logs.frombytes(_byte_view(log_ns, '<i8'))
            self.ints.frombytes(_byte_view(ints, '<i8'))
            self.values.frombytes(_byte_view(rows, '<f8'))
        else:
            self.other.extend((self.count + k, int(lg), int(i), np.array(r, dtype=float))
                              for k, (lg, i, r) in enumerate(zip(log_ns.tolist(),
                                                                 ints.tolist(), rows)))
        self.count += m

    def table(self, width: int | None = None, *, at_least: bool = False
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(log_ns, ints, rows)`` in arrival order, of the rows ``width`` wide (or, with
        ``at_least``, at least that wide, cut to it); ``width`` None: the first row's."""
        w = self.width if width is None else width
        logs = np.frombuffer(self.logs, dtype=np.int64) if self.logs else np.empty(0, np.int64)
        ints = np.frombuffer(self.ints, dtype=np.int64) if self.ints else np.empty(0, np.int64)
        main_w = self.width or 0
        if w is None:
            return logs, ints, np.empty((0, 0))
        rows = (np.frombuffer(self.values, dtype=np.float64).reshape(-1, main_w)
                if self.values and main_w else np.empty((logs.shape[0], main_w)))
        keep_main = main_w == w or (at_least and main_w >= w)
        extra = [(o, lg, i, r[:w]) for o, lg, i, r in self.other
                 if r.shape[0] == w or (at_least and r.shape[0] >= w)]
        if not extra:
            if keep_main:
                return logs.copy(), ints.copy(), rows[:, :w].copy()
            return np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, w))
        # rows aside are rare (a damaged or odd bag): merge them back in arrival order
        n_main = logs.shape[0] if keep_main else 0
        aside = {o for o, *_ in self.other}
        main_order = np.array([k for k in range(self.count) if k not in aside][:n_main],
                              dtype=np.int64)
        order = np.concatenate([main_order, np.array([o for o, *_ in extra], dtype=np.int64)])
        all_logs = np.concatenate([logs[:n_main], np.array([lg for _, lg, _, _ in extra], np.int64)])
        all_ints = np.concatenate([ints[:n_main], np.array([i for _, _, i, _ in extra], np.int64)])
        all_rows = np.concatenate([rows[:n_main, :w].reshape(n_main, w),
                                   np.array([r for *_, r in extra]).reshape(len(extra), w)])
        arrival = np.argsort(order, kind='stable')
        return all_logs[arrival], all_ints[arrival], all_rows[arrival]


def _byte_view(values: np.ndarray, dtype: str) -> memoryview:
    """The bytes of ``values`` as ``dtype``, C-ordered: a view where they already are."""
    return np.ascontiguousarray(values, dtype=dtype).reshape(-1).view(np.uint8).data


#: rows of a chunk's payloads whose fixed bytes :meth:`_TemplateRows.reduce` compares at once
CHECK_ROWS = 512

#: how each kind of topic is reduced to a :class:`_Rows` row: (integer, float64 row, names)
_JOINT_ROW = 'joint'          #: header stamp, position, names
_ARRAY_ROW = 'array'          #: 0, data[data_offset:]
_SCALAR_ROW = 'scalar'        #: int(data) for a uint8, else 0; [float(data)]


def _reduce(msg: Any, kind: str) -> tuple[int, Any, Sequence[str]]:
    if kind == _JOINT_ROW:
        return stamp_ns_of(msg), msg.position, msg.name
    if kind == _ARRAY_ROW:
        return 0, msg.data[int(msg.layout.data_offset):], ()
    value = msg.data
    return (int(value) if isinstance(value, (int, np.integer)) else 0), [float(value)], ()


class _TemplateRows:
    """One topic's payloads reduced by column (:func:`_reduce`'s numbers without the
    typestore): the topic's first payload is the template; a payload of its length whose
    bytes equal the template's outside the value fields (a header stamp and a JointState's
    positions, an array's float64 data, a scalar) has its structure, so its numbers are read
    from those fields.  The template is used only if the typestore reads it to the same
    numbers (:meth:`of`); any other payload goes through the typestore alone."""

    def __init__(self, template: bytes, variable: np.ndarray, msgtype: str, kind: str,
                 extract: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                 names: Sequence[str]) -> None:
        self.length = len(template)
        self.msgtype = msgtype
        self.kind = kind
        self.fixed = ~variable
        self.expect = np.frombuffer(template, dtype=np.uint8)[self.fixed]
        self.extract = extract
        self.names = list(names)

    @classmethod
    def of(cls, template: bytes, msgtype: str, kind: str) -> _TemplateRows | None:
        """The reducer for payloads like ``template``, or None (another structure, or
        one the typestore reads otherwise)."""
        L = len(template)
        variable = np.zeros(L, dtype=bool)
        names: Sequence[str] = ()
        extract: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
        try:
            if kind == _JOINT_ROW and msgtype == JOINT_STATE:
                lay = cdr.joint_state_layout(template)
                off, count = lay.position
                variable[4:12] = True
                variable[off:off + 8 * count] = True
                names = lay.names
                extract = partial(_joint_columns, off=off, count=count)
            elif kind == _ARRAY_ROW and msgtype == FLOAT64_ARRAY:
                start, count, data_offset = cdr.float64_array_layout(template)
                variable[start:start + 8 * count] = True
                extract = partial(_array_columns, start=start, count=count,
                                  skip=min(data_offset, count))
            elif kind == _SCALAR_ROW and msgtype == FLOAT64 and L == 12:
                variable[4:12] = True
                extract = _float64_columns
            elif kind == _SCALAR_ROW and msgtype == UINT8 and 5 <= L <= 8:   # 8: rmw pads
                variable[4] = True
                extract = _uint8_columns
            else:
                return None
            if template[:4] != cdr.CDR_LE:
                return None
            reducer = cls(template, variable, msgtype, kind, extract, names)
            # the typestore must read the template to the same numbers
            integer, row, want_names = _reduce(deserialize(template, msgtype), kind)
        except Exception:  # noqa: BLE001 - a template the typestore cannot read: not used
            return None
        ints, vals = extract(np.frombuffer(template, dtype=np.uint8)[None, :])
        want = np.asarray(row, dtype=float).reshape(-1)
        if (int(ints[0]) != integer or vals.shape[1] != want.shape[0]
                or not np.array_equal(vals[0], want, equal_nan=True)
                or list(want_names) != list(names)):
            return None
        return reducer

    def reduce(self, buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
               log_ns: np.ndarray, rows: _Rows) -> int:
        """Add one chunk's payloads to ``rows`` in their order; the count that the typestore
        could not read (they are left out, as the typestore path counts them)."""
        n = starts.shape[0]
        ok = lengths == self.length
        idx = np.flatnonzero(ok)                  # the payloads of the template's length
        M = cdr.gather(buf, starts[idx], self.length)
        # the bytes outside the value fields compared a block of rows at a time: the copy
        # and the comparison of all of a chunk's rows at once took twice M's size again
        for r in range(0, idx.shape[0], CHECK_ROWS):
            ok[idx[r:r + CHECK_ROWS]] = np.all(M[r:r + CHECK_ROWS][:, self.fixed] == self.expect,
                                               axis=1)
        bad = 0
        k = 0
        edges = np.flatnonzero(np.diff(np.concatenate([[-1], ok.astype(np.int8), [-1]])))
        for a, b in zip(edges[:-1].tolist(), edges[1:].tolist()):
            if a >= n:
                break
            if ok[a]:                             # a run of conforming payloads: rows of M
                at = int(np.searchsorted(idx, a))
                ints, vals = self.extract(M[at:at + b - a])
                rows.add_many(log_ns[a:b], ints, vals, self.names)
            else:
                for j in range(a, b):
                    data = bytes(buf[int(starts[j]):int(starts[j]) + int(lengths[j])])
                    try:
                        integer, row, names = _reduce(deserialize(data, self.msgtype), self.kind)
                    except Exception:  # noqa: BLE001 - a damaged payload: counted
                        bad += 1
                        continue
                    rows.add(int(log_ns[j]), integer, row, names)
            k = b
        assert k == n
        return bad


def _joint_columns(rows: np.ndarray, off: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (ns) and positions of JointState payloads of one structure."""
    sec = np.ascontiguousarray(rows[:, 4:8]).view('<i4').reshape(-1)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view('<u4').reshape(-1)
    stamp = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
    vals = np.ascontiguousarray(rows[:, off:off + 8 * count]).view('<f8')
    return stamp, vals.reshape(rows.shape[0], count)


def _array_columns(rows: np.ndarray, start: int, count: int, skip: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The data from ``data_offset`` on of Float64MultiArray payloads of one structure."""
    vals = np.ascontiguousarray(rows[:, start:start + 8 * count]).view('<f8')
    return np.zeros(rows.shape[0], dtype=np.int64), vals.reshape(rows.shape[0], count)[:, skip:]


def _float64_columns(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vals = np.ascontiguousarray(rows[:, 4:12]).view('<f8').reshape(-1, 1)
    return np.zeros(rows.shape[0], dtype=np.int64), vals


def _uint8_columns(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ints = rows[:, 4].astype(np.int64)
    return ints, ints.astype(float).reshape(-1, 1)


def _fast_decode(path: Path, info: BagInfo, wanted: Mapping[str, str]) -> dict[str, _Rows] | None:
    """:func:`_decode_all`'s result read from the MCAP chunks and reduced by column
    (:class:`_TemplateRows`); None where that cannot be vouched for (not an indexed MCAP,
    a template the typestore reads otherwise, a payload it cannot read, a count other
    than the index lists): the caller then reads through the typestore."""
    rows = {t: _Rows() for t in wanted}
    reducers: dict[str, _TemplateRows] = {}
    seen: Counter[str] = Counter()
    types = (JOINT_STATE, FLOAT64_ARRAY, FLOAT64, UINT8)
    try:
        for per_topic in _mcap_payloads_many(path, list(wanted), types):
            for topic, (buf, starts, lengths, log_ns) in per_topic.items():
                if not starts.shape[0]:
                    continue
                if topic not in reducers:
                    first = bytes(buf[int(starts[0]):int(starts[0]) + int(lengths[0])])
                    reducer = _TemplateRows.of(first, info.topics[topic].msgtype, wanted[topic])
                    if reducer is None:
                        return None
                    reducers[topic] = reducer
                if reducers[topic].reduce(buf, starts, lengths, log_ns, rows[topic]):
                    return None
                seen[topic] += int(starts.shape[0])
            # no chunk held while the next is read (memory is one chunk's)
            per_topic = buf = starts = lengths = log_ns = None  # type: ignore[assignment]
    except _FastReadUnsupported:
        return None
    if any(seen[t] != info.topics[t].count for t in wanted):
        return None
    return rows


def _decode_all(path: Path, wanted: Mapping[str, str], info: BagInfo | None = None
                ) -> dict[str, _Rows]:
    """The messages of each topic in ``wanted`` (topic → kind, see :func:`_reduce`) reduced
    to :class:`_Rows` as they are read; BagError naming the topic, the count and the first
    log time if any message does not decode (a damaged bag: the figures made of it would
    silently lack samples).  Read by column where it can be (:func:`_fast_decode`, the same
    numbers), else message by message through the typestore."""
    if info is not None and wanted:
        fast_rows = _fast_decode(path, info, wanted)
        if fast_rows is not None:
            return fast_rows
    out: dict[str, _Rows] = {t: _Rows() for t in wanted}
    bad: Counter[str] = Counter()
    first_bad: dict[str, int] = {}
    for name, msgtype, log_ns, data in iter_raw(path, out):
        try:
            integer, row, names = _reduce(deserialize(data, msgtype), wanted[name])
        except Exception:  # noqa: BLE001 - whatever a damaged payload makes the decoder raise
            bad[name] += 1
            first_bad.setdefault(name, log_ns)
            continue
        out[name].add(log_ns, integer, row, names)
    if bad:
        what = ', '.join(f'{n} of {n + out[t].count} on {t} (the first at log time '
                         f'{first_bad[t]} ns)' for t, n in sorted(bad.items()))
        msg = f'{path}: messages that do not decode: {what}; the bag is damaged'
        raise BagError(msg)
    return out


def _placement(logs: np.ndarray, ref_log: np.ndarray) -> np.ndarray:
    """Row of the reference samples for each message of a headerless topic.

    One message per reference sample (the publisher sends them together, and a topic keeps
    its order): by position in log-time order.  Otherwise by the nearest log time.
    """
    if logs.size == ref_log.size:
        return np.arange(logs.size)
    return _attach(logs, ref_log)


def _headerless(rows: _Rows, ref_log: np.ndarray, n: int, fill: Any, dtype: Any) -> np.ndarray:
    """Values of a headerless scalar topic (uint8: its integer, float64: its value) placed
    on the reference samples (see :func:`_placement`); later messages on a row win."""
    out = np.full(n, fill, dtype=dtype)
    if not rows.count or n == 0:
        return out
    logs, ints, vals = rows.table(1)
    order = np.argsort(logs, kind='stable')
    idx = _placement(logs[order], ref_log)
    src = ints[order] if np.dtype(dtype).kind in 'iu' else vals[order, 0]
    for i, value in zip(idx.tolist(), src.tolist()):
        out[i] = value
    return out


def _placed_rows(rows: _Rows, width: int, ref_log: np.ndarray, n: int) -> np.ndarray | None:
    """(n, width) rows of an array topic (the first ``width`` values from its
    ``data_offset``; shorter ones skipped) placed on the reference samples, NaN where none;
    None if the topic has no message."""
    if not rows.count:
        return None
    out = np.full((n, width), math.nan)
    logs, _, vals = rows.table(width, at_least=True)
    if logs.shape[0]:
        order = np.argsort(logs, kind='stable')
        idx = _placement(logs[order], ref_log)
        for i, k in zip(idx.tolist(), order.tolist()):
            out[i] = vals[k]
    return out


def _joint_rows(rows: _Rows) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """A JointState topic's rows in log-time order, those as long as the first's names:
    ``(names, stamp_ns, log_ns, position)``."""
    assert rows.first is not None
    names = rows.first[1]
    n = len(names)
    logs, stamps, pos = rows.table(n)
    order = np.argsort(logs, kind='stable')
    return names, stamps[order], logs[order], pos[order].reshape(-1, n)


@dataclass(frozen=True)
class TruthSeries:
    """The simulator's ground truth, one row per sample (by the truth/state stamps)."""

    stamp_ns: np.ndarray    #: (N,) int64
    names: list[str]
    x: np.ndarray           #: (N, n)
    zone: np.ndarray        #: (N,) int (0: missing)
    v: np.ndarray           #: (N,) backlash output (NaN: missing)


def read_truth(path: str | Path, *, namespace: str = '') -> TruthSeries:
    """``truth/state``, ``truth/zone``, ``truth/backlash_output`` of a bag."""
    path = Path(path)
    info = bag_info(path)
    prefix = '/' + '/'.join(p for p in (namespace.strip('/'),) if p)
    prefix = prefix.rstrip('/') + '/'
    state_t = prefix + topics.TRUTH_STATE
    if state_t not in info.topics:
        msg = f'{path}: no {state_t} topic: not a bag with ground truth (a simulated experiment)'
        raise BagError(msg)
    zone_t, v_t = prefix + topics.TRUTH_ZONE, prefix + topics.TRUTH_BACKLASH
    data = _decode_all(path, {t: k for t, k in ((state_t, _JOINT_ROW), (zone_t, _SCALAR_ROW),
                                                (v_t, _SCALAR_ROW)) if t in info.topics}, info)
    if not data[state_t].count:
        msg = f'{path}: topic {state_t} has no messages'
        raise BagError(msg)
    names, stamps, ref_log, x = _joint_rows(data.pop(state_t))
    zone = _headerless(data.pop(zone_t, _Rows()), ref_log, len(stamps), 0, np.int64)
    v = _headerless(data.pop(v_t, _Rows()), ref_log, len(stamps), math.nan, float)
    del data, ref_log
    if not np.all(stamps[1:] >= stamps[:-1]):   # by stamp; in order already: no copies
        order = np.argsort(stamps, kind='stable')
        stamps, x, zone, v = stamps[order], x[order], zone[order], v[order]
    heap.give_back()
    return TruthSeries(stamps, names, x, zone, v)


@dataclass(frozen=True)
class EstimateSeries:
    """One estimator's topics from an estimate bag, one row per estimate."""

    namespace: str          #: e.g. ``estimator``, ``mkf``
    stamp_ns: np.ndarray    #: (N,) int64 header stamps of ``~/state``
    names: list[str]
    x: np.ndarray           #: (N, n) x̂[k|k]
    P: np.ndarray | None    #: (N, n, n) P[k|k] (NaN rows where missing)
    zone: np.ndarray | None  #: (N,) i_k (0 for the conventional KF or missing)
    v: np.ndarray | None    #: (N,) v̂_k
    innovation: np.ndarray | None      #: (N,) ν_k
    innovation_var: np.ndarray | None  #: (N,) S_k
    filter: str | None = None          #: the filter, from the bag's metadata
    #: (N, 3) p(up), p(memory), p(down) of ``~/zone_probabilities`` (imm, pf; NaN rows where
    #: missing), else None
    zone_probabilities: np.ndarray | None = None
    #: for the smoothed estimates ``/<ns>/smoothed/…`` of ``sandwich estimate --smooth``:
    #: ``ns``, the namespace of the online filter they smooth; else None
    smoothed_from: str | None = None

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def estimator_namespaces(info: BagInfo) -> list[str]:
    """Namespaces ``ns`` with a ``/ns/state`` JointState topic (excluding ``truth``)."""
    out = []
    for name, entry in info.topics.items():
        if entry.msgtype == JOINT_STATE and name.endswith('/' + topics.EST_STATE):
            ns = name[1:-len(topics.EST_STATE) - 1]
            if ns and ns.split('/')[-1] != 'truth':
                out.append(ns)
    return sorted(out)


def _last_index_of(keys: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """For each of ``wanted``, the last position of that value in ``keys`` (−1: absent)."""
    if not keys.size:
        return np.full(wanted.shape, -1, dtype=np.int64)
    uniq, first_rev = np.unique(keys[::-1], return_index=True)
    last = keys.size - 1 - first_rev
    at = np.minimum(np.searchsorted(uniq, wanted), uniq.size - 1)
    return np.where(uniq[at] == wanted, last[at], -1).astype(np.int64)


def read_estimates(path: str | Path, *, covariance: bool = True) -> dict[str, EstimateSeries]:
    """Every estimator's topics in an estimate bag (or a recorded live run).

    ``covariance=False`` skips ``~/covariance`` (``P`` is then None), which is faster.
    """
    path = Path(path)
    info = bag_info(path)
    spaces = estimator_namespaces(info)
    if not spaces:
        msg = f'{path}: no estimator topics (…/state of type {JOINT_STATE}) in the bag'
        raise BagError(msg)
    try:
        filters = json.loads(info.custom.get(META_FILTERS, '{}'))
    except ValueError:
        filters = {}
    kinds = {topics.EST_STATE: _JOINT_ROW, topics.EST_COVARIANCE: _ARRAY_ROW,
             topics.EST_ZONE: _SCALAR_ROW, topics.EST_BACKLASH: _SCALAR_ROW,
             EST_INNOVATION: _JOINT_ROW, topics.EST_ZONE_PROBABILITIES: _ARRAY_ROW}
    wanted = {f'/{ns}/{t}': kind for ns in spaces for t, kind in kinds.items()
              if covariance or t != topics.EST_COVARIANCE}
    data = _decode_all(path, {t: k for t, k in wanted.items() if t in info.topics}, info)
    empty = _Rows()
    out: dict[str, EstimateSeries] = {}
    for ns in spaces:
        def get(t: str, _ns: str = ns) -> _Rows:
            return data.get(f'/{_ns}/{t}', empty)
        if not get(topics.EST_STATE).count:
            continue
        names, stamps, ref_log, x = _joint_rows(get(topics.EST_STATE))
        n = len(names)
        N = stamps.shape[0]
        P = _placed_rows(get(topics.EST_COVARIANCE), n * n, ref_log, N)
        if P is not None:
            P = P.reshape(N, n, n)                    # row-major n×n from data_offset on
        zone = v = nu = S = None
        if get(topics.EST_ZONE).count:
            zone = _headerless(get(topics.EST_ZONE), ref_log, N, 0, np.int64)
        if get(topics.EST_BACKLASH).count:
            v = _headerless(get(topics.EST_BACKLASH), ref_log, N, math.nan, float)
        inn = get(EST_INNOVATION)
        if inn.count:
            nu = np.full(N, math.nan)
            S = np.full(N, math.nan)
            _, inn_stamps, inn_rows = inn.table(2, at_least=True)  # ν, S: the first two
            # each innovation to the (last) state of its stamp, the last innovation of a
            # state winning: vectorised, no per-message Python objects
            k = _last_index_of(stamps, inn_stamps)
            hit = np.flatnonzero(k >= 0)
            rows_k = k[hit]
            last = rows_k.size - 1 - np.unique(rows_k[::-1], return_index=True)[1]
            nu[rows_k[last]] = inn_rows[hit[last], 0]
            S[rows_k[last]] = inn_rows[hit[last], 1]
        probs = _placed_rows(get(topics.EST_ZONE_PROBABILITIES), 3, ref_log, N)
        # by stamp; where the stamps are in order already (a bag this package wrote), the
        # arrays as they are: no second copy of the covariances (N·n² floats)
        order = None if np.all(stamps[1:] >= stamps[:-1]) else np.argsort(stamps, kind='stable')
        parent = ns[:-len(topics.EST_SMOOTHED) - 1] if ns.endswith('/' + topics.EST_SMOOTHED) else None
        source = parent if parent in spaces else None

        def take(a: Any, _o: np.ndarray | None = order) -> Any:
            return a if a is None or _o is None else a[_o]
        out[ns] = EstimateSeries(ns, take(stamps), names, take(x), take(P), take(zone),
                                 take(v), take(nu), take(S),
                                 filters.get(source if source is not None else ns),
                                 take(probs), source)
    data.clear()
    heap.give_back()
    return out


# =========================================================================== writing


def _is_bag_dir(path: Path) -> bool:
    return path.is_dir() and ((path / 'metadata.yaml').is_file() or not any(path.iterdir()))


def check_output(path: Path, overwrite: bool) -> None:
    """BagError unless a bag may be written to ``path`` (new, or a bag to replace)."""
    if path.exists() or path.is_symlink():
        if not overwrite:
            msg = f'{path}: already exists (remove it or choose another output)'
            raise BagError(msg)
        if not _is_bag_dir(path):
            msg = f'{path}: exists and is not a bag directory; not replacing it'
            raise BagError(msg)


class BagWriter:
    """A rosbag2 directory (MCAP, metadata v9) written atomically.

    Everything goes to ``.<name>.XXXX.partial/<name>`` beside ``path`` and is renamed to
    ``path`` by :meth:`close` only when complete; an error or interrupt leaves nothing.
    ``overwrite`` replaces an existing bag directory (never any other directory).
    ``bulk``: the storage takes whole chunks of records too (:class:`_BulkMcap`),
    compressed on a worker thread unless ``threaded`` is False.
    """

    def __init__(self, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                 custom_data: Mapping[str, str] | None = None, bulk: bool = False,
                 threaded: bool = True) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        self.compress = compress
        self.bulk = bulk            # the bulk MCAP storage (write_chunk; see _BulkMcap)
        self.threaded = threaded    # bulk: chunks compressed on a worker thread (_BulkMcap)
        self.custom_data = dict(custom_data or {})
        self._tmp: Path | None = None
        self._writer: Writer | None = None
        self._conns: dict[str, Connection] = {}
        self.counts: Counter[str] = Counter()

    # life cycle -----------------------------------------------------------------------
    def open(self) -> BagWriter:
        from rosbags.rosbag2 import Writer, WriterError
        from rosbags.rosbag2.enums import (
            CompressionFormat,
            CompressionMode,
            StoragePlugin,
        )

        check_output(self.path, self.overwrite)
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._tmp = Path(tempfile.mkdtemp(prefix=f'.{self.path.name}.', suffix='.partial',
                                              dir=parent))
            cls = _bulk_writer_class() if self.bulk else Writer
            writer = cls(self._tmp / self.path.name, version=BAG_VERSION,
                         storage_plugin=StoragePlugin.MCAP)
            if self.compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in self.custom_data.items():
                writer.set_custom_data(key, value)
            writer.open()
            if self.bulk:
                writer.storage.threaded = self.threaded
        except (OSError, WriterError) as err:
            self.abort()
            msg = f'{self.path}: cannot write bag: {err}'
            raise BagError(msg) from err
        self._writer = writer
        return self

    def __enter__(self) -> BagWriter:  # noqa: PYI034 - Self needs Python 3.11
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def add_topic(self, topic: str, msgtype: str) -> None:
        assert self._writer is not None, 'BagWriter not open'
        if topic in self._conns:
            return
        self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=store_for(msgtype))

    def write(self, topic: str, log_ns: int, data: bytes) -> None:
        assert self._writer is not None, 'BagWriter not open'
        self._writer.write(self._conns[topic], int(log_ns), data)
        self.counts[topic] += 1

    def write_chunk(self, data: bytes | Sequence[Any],
                    index: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                    more: bool = False) -> None:
        """MCAP message records in bulk (``bulk`` writers only): ``data`` bytes or buffers
        one after the other, ``index`` per topic the records' log times and offsets in
        ``data``; ``more``: the chunk stays open for the next call's records
        (:meth:`_BulkMcap.write_chunk`), else this ends it."""
        assert self._writer is not None and self.bulk, 'BagWriter not open in bulk mode'
        for topic, (logs, _) in index.items():
            self.counts[topic] += int(logs.size)
        bulk: Any = self._writer                  # a _bulk_writer_class() instance
        bulk.write_chunk(data, {self._conns[t].id: v for t, v in index.items()}, more=more)

    def close(self) -> Path:
        """Finish the bag and move it into place; returns its path."""
        from rosbags.rosbag2 import WriterError

        if self._writer is None:
            msg = f'{self.path}: bag writer is not open'
            raise BagError(msg)
        writer, self._writer = self._writer, None
        assert self._tmp is not None
        built = self._tmp / self.path.name
        try:
            writer.close()
            if self.path.exists():
                old = self._tmp / (self.path.name + '.old')
                os.replace(self.path, old)
            os.replace(built, self.path)
        except (OSError, WriterError) as err:
            self.abort()
            msg = f'{self.path}: cannot write bag: {err}'
            raise BagError(msg) from err
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None
        return self.path

    def abort(self) -> None:
        """Drop everything written so far."""
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.abort()
            except Exception:  # noqa: BLE001, S110 - best effort before removing the files
                pass
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


# --------------------------------------------------------------------------- bulk MCAP writing

#: uncompressed bytes per MCAP chunk (rosbags' writer closes its chunks past 1 MiB too)
CHUNK_BYTES = 1 << 20

#: zstd level of the bulk writer's chunks (1: ≈ 1.6× faster than the default 3, 15 % larger)
ZSTD_LEVEL = 1


def _zstd_compressor(level: int) -> Callable[[bytes], bytes]:
    """One-shot zstd compression (the frame states its size)."""
    try:
        import zstandard
    except ImportError:  # pragma: no cover - mcap depends on zstandard
        zstd = _zstd_module()
        return lambda data: bytes(zstd.compress(data, level=level))
    return zstandard.ZstdCompressor(level=level).compress


def _zstd_stream(level: int) -> Callable[[], Any]:
    """A maker of streaming zstd compressors (``compress(piece)``, ``flush()``): one
    frame per chunk, its pieces compressed as they come (never joined)."""
    try:
        import zstandard
    except ImportError:  # pragma: no cover - mcap depends on zstandard
        zstd = _zstd_module()
        return lambda: zstd.ZstdCompressor(level=level)
    c = zstandard.ZstdCompressor(level=level)
    return c.compressobj


def _with_content_size(packed: list[bytes], size: int) -> list[bytes]:
    """A streamed zstd frame (``packed``, in pieces) with its content size written into
    its header, as a frame compressed in one go states it (RFC 8878 §3.1.1.1: the
    Frame_Content_Size field, 8 bytes, after the window descriptor): a reader then
    decompresses it into one buffer of that size, where a frame without it costs the
    reader a window buffer as large again (measured with zstandard: 2.06 MB against
    1.15 MB for a 1 MiB chunk).  The compressed blocks are unchanged."""
    head = b''
    while packed and len(head) < 18:
        head += packed.pop(0)
    if len(head) < 6 or head[:4] != b'\x28\xb5\x2f\xfd':
        msg = 'internal error: not a zstd frame'
        raise AssertionError(msg)
    fhd = head[4]
    if fhd >> 6 or fhd & 0x20:                  # it states a size already (or one segment)
        return [head, *packed]
    end = 6 + (0, 1, 2, 4)[fhd & 3]             # magic, descriptor, window, dictionary id
    return [head[:4] + bytes([fhd | 0xC0]) + head[5:end] + struct.pack('<Q', size)
            + head[end:], *packed]


class _Plain:
    """The compressor of uncompressed chunks."""

    def compress(self, piece: Any) -> bytes:
        return bytes(piece)

    def flush(self) -> bytes:
        return b''


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack('<BQ', op, len(body)) + body


def _str(text: str) -> bytes:
    data = text.encode()
    return struct.pack('<I', len(data)) + data


class _BulkMcap:
    """An MCAP storage for rosbags' ``Writer`` (its storage protocol) that takes whole chunks.

    The file has the layout rosbags' own MCAP writer gives (profile ``ros2``, zstd chunks
    with message indexes, the ``rosbag2`` metadata record, a summary with schemas,
    channels, chunk indexes, metadata index and statistics, summary offsets), except that
    schemas and channels precede the chunks instead of opening the first one.  Records come
    from :meth:`write_chunk` in bulk (built as rows, :class:`_ChunkStream`): a whole chunk
    at once, or piece by piece into an open chunk compressed as they come; or from
    :meth:`write` one message at a time.  A worker thread compresses and writes them in
    order (compression releases the GIL), at most two tasks waiting, unless
    :attr:`threaded` is False (they are then compressed and written in the caller's
    thread); every chunk's frame states its content size (:func:`_with_content_size`).
    """

    #: whether a worker thread compresses and writes the chunks.  Off for a small bag
    #: (:data:`LEAN_INPUT_BYTES`): the thread gains nothing measurable there (a 110 000-sample
    #: bag: 1.00-1.16 s either way), and without it (and its malloc arena) the peak memory
    #: of estimating a 0.8 MB bag came 0.6-0.9 MiB lower (fresh processes)
    threaded = True

    def __init__(self, path: Path, compression: Any) -> None:
        from importlib.metadata import version

        from rosbags.rosbag2.enums import CompressionMode

        self.path = path / f'{path.name}.mcap'
        self.bio = self.path.open('xb')
        self.bio.write(b'\x89MCAP0\r\n')
        self.bio.write(_rec(0x01, _str('ros2') + _str(f'rosbags-{version("rosbags")}')))
        self.compression = 'zstd' if compression == CompressionMode.STORAGE else ''
        self._compressobj: Callable[[], Any] = (
            _zstd_stream(ZSTD_LEVEL) if self.compression else _Plain)
        self._compress: Callable[[bytes], bytes] = (
            _zstd_compressor(ZSTD_LEVEL) if self.compression else bytes)
        self.schemas: list[tuple[int, str, bytes]] = []     # (id, name, record)
        self.channels: list[tuple[int, bytes]] = []        # (id, record)
        self.chunk_indexes: list[bytes] = []
        self.start = 2 ** 63 - 1
        self.end = 0
        self.channel_stats: dict[int, int] = {}
        self._pending: list[tuple[int, int, bytes]] = []   # per-message writes: (cid, log, record)
        self._pending_size = 0
        self._pool: Any = None
        self._futures: deque[Any] = deque()
        # the open chunk: the main thread's account of it (index, times, size) …
        self._open_index: dict[int, list[np.ndarray]] = {}
        self._open_start = 2 ** 63 - 1
        self._open_end = 0
        self._open_size = 0
        # … and the worker's (its compressor, the compressed bytes so far)
        self._stream: Any = None
        self._packed: list[bytes] = []

    # the storage protocol ---------------------------------------------------------------
    def add_msgtype(self, connection: Connection) -> None:
        from rosbags.interfaces import MessageDefinitionFormat

        self._wait()                      # the worker writes to the file too
        sid = len(self.schemas) + 1
        fmt = 'ros2msg' if connection.msgdef.format == MessageDefinitionFormat.MSG else 'ros2idl'
        rec = _rec(0x03, struct.pack('<H', sid) + _str(connection.msgtype) + _str(fmt)
                   + _str(connection.msgdef.data))
        self.schemas.append((sid, connection.msgtype, rec))
        self.bio.write(rec)

    def add_connection(self, connection: Connection, offered_qos_profiles: str) -> None:
        self._wait()
        meta = _str('offered_qos_profiles') + _str(offered_qos_profiles)
        sid = next(i for i, name, _ in self.schemas if name == connection.msgtype)
        rec = _rec(0x04, struct.pack('<HH', connection.id, sid) + _str(connection.topic)
                   + _str(connection.ext.serialization_format)  # type: ignore[union-attr]
                   + struct.pack('<I', len(meta)) + meta)
        self.channels.append((connection.id, rec))
        self.channel_stats[connection.id] = 0
        self.bio.write(rec)

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        rec = cdr.message_record(connection.id, int(timestamp), bytes(data))
        self._pending.append((connection.id, int(timestamp), rec))
        self._pending_size += len(rec)
        if self._pending_size > CHUNK_BYTES:
            self._flush_pending()

    def _flush_pending(self) -> None:
        if not self._pending:
            return
        pending, self._pending, self._pending_size = self._pending, [], 0
        index: dict[int, tuple[list[int], list[int]]] = {}
        pos = 0
        for cid, log, rec in pending:
            logs, offs = index.setdefault(cid, ([], []))
            logs.append(log)
            offs.append(pos)
            pos += len(rec)
        self.write_chunk(b''.join(r for _, _, r in pending),
                         {cid: (np.array(lg, dtype=np.int64), np.array(of, dtype=np.int64))
                          for cid, (lg, of) in index.items()})

    def write_chunk(self, data: bytes | Sequence[Any],
                    index: Mapping[int, tuple[np.ndarray, np.ndarray]], *,
                    more: bool = False) -> None:
        """Message records into the open chunk (one is opened if none is); ``data``: bytes,
        or buffers that follow one another (compressed one by one, never joined);
        ``index``: channel → (log times, offsets of its records in ``data``); ``more``:
        the chunk stays open for the next call's records, else it is finished."""
        whole = data if (not more and not self._open_size
                         and isinstance(data, bytes)) else None
        pieces: list[Any] = ([data] if isinstance(data, (bytes, bytearray, memoryview))
                             else list(data))
        size = sum(memoryview(p).nbytes for p in pieces)
        base = self._open_size
        for cid in sorted(index):
            logs, offs = index[cid]
            if not logs.size:
                continue
            self._open_start = min(self._open_start, int(logs.min()))
            self._open_end = max(self._open_end, int(logs.max()))
            self.channel_stats[cid] += int(logs.size)
            pairs = np.empty((logs.size, 2), dtype='<u8')
            pairs[:, 0] = logs
            pairs[:, 1] = offs + base
            self._open_index.setdefault(cid, []).append(pairs)
        self._open_size += size
        if whole is not None and size:   # a chunk in one piece: compressed in one call
            self._end_chunk(whole)
            return
        if size:
            self._submit(self._feed, pieces)
        if not more:
            self._end_chunk()

    def _end_chunk(self, whole: bytes | None = None) -> None:
        """Finish the open chunk: its record and message indexes written by the worker
        (``whole``: all its records, compressed there in one call)."""
        if not self._open_size:
            return
        entries = [(cid, b''.join(p.tobytes() for p in parts))
                   for cid, parts in sorted(self._open_index.items())]
        start, end, usize = self._open_start, self._open_end, self._open_size
        self.start, self.end = min(self.start, start), max(self.end, end)
        self._open_index, self._open_size = {}, 0
        self._open_start, self._open_end = 2 ** 63 - 1, 0
        self._submit(self._emit, entries, start, end, usize, whole)

    def _submit(self, fn: Callable[..., None], *args: Any) -> None:
        """``fn(*args)`` on the worker thread, in order; at most two waiting (memory).  Here
        and now where the storage is not :attr:`threaded`."""
        if not self.threaded:
            fn(*args)
            return
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix='mcap-chunks')
        while len(self._futures) >= 2:
            self._futures.popleft().result()
        self._futures.append(self._pool.submit(fn, *args))

    def _feed(self, pieces: list[Any]) -> None:
        """Compress records into the open chunk (the worker thread): the pieces of one
        call joined, so one compression call each (the thread must take the GIL back after
        every call: measured, a call per piece made the worker the bottleneck)."""
        if self._stream is None:
            self._stream = self._compressobj()
        out = self._stream.compress(pieces[0] if len(pieces) == 1 else b''.join(pieces))
        if out:
            self._packed.append(out)

    def _emit(self, entries: list[tuple[int, bytes]], start: int, end: int, usize: int,
              whole: bytes | None = None) -> None:
        """Write the open chunk with its message indexes (the worker thread)."""
        if whole is not None:
            self._packed = [self._compress(whole)]
            del whole
        elif self._stream is not None:
            self._packed.append(self._stream.flush())
            self._stream = None
        packed, self._packed = self._packed, []
        if self.compression == 'zstd':
            packed = _with_content_size(packed, usize)
        csize = sum(len(p) for p in packed)
        body = (struct.pack('<QQQI', start, end, usize, 0) + _str(self.compression)
                + struct.pack('<Q', csize))
        bio = self.bio
        chunk_start = bio.tell()
        bio.write(struct.pack('<BQ', 0x06, len(body) + csize))
        bio.write(body)
        for p in packed:
            bio.write(p)
        del packed
        chunk_end = bio.tell()
        offsets = []
        for cid, pairs in entries:
            offsets.append(struct.pack('<HQ', cid, bio.tell()))
            bio.write(_rec(0x07, struct.pack('<HI', cid, len(pairs)) + pairs))
        index_len = bio.tell() - chunk_end
        self.chunk_indexes.append(_rec(0x08, struct.pack(
            '<QQQQ', start, end, chunk_start, chunk_end - chunk_start)
            + struct.pack('<I', 10 * len(offsets)) + b''.join(offsets)
            + struct.pack('<Q', index_len) + _str(self.compression)
            + struct.pack('<QQ', csize, usize)))

    def _wait(self) -> None:
        """Until every chunk handed to the worker is written."""
        while self._futures:
            self._futures.popleft().result()

    def _drain(self) -> None:
        self._wait()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def close(self, version: int, metadata: str) -> None:
        """Finish the file as rosbags' McapWriter does (``version`` unused there too)."""
        _ = version
        self._flush_pending()
        self._end_chunk()
        self._drain()
        bio = self.bio
        metadata_start = bio.tell()
        entry = _str('serialized_metadata') + _str(metadata)
        bio.write(_rec(0x0C, _str('rosbag2') + struct.pack('<I', len(entry)) + entry))
        metadata_end = bio.tell()
        bio.write(_rec(0x0F, struct.pack('<I', 0)))
        schema_start = bio.tell()
        for _, _, rec in self.schemas:
            bio.write(rec)
        channel_start = bio.tell()
        for _, rec in self.channels:
            bio.write(rec)
        chunk_start = bio.tell()
        for rec in self.chunk_indexes:
            bio.write(rec)
        metadata_index_start = bio.tell()
        bio.write(_rec(0x0D, struct.pack('<QQ', metadata_start, metadata_end - metadata_start)
                       + _str('rosbag2')))
        statistics_start = bio.tell()
        stats = sorted(self.channel_stats.items())
        bio.write(_rec(0x0B, struct.pack(
            '<QHIIIIQQ', sum(self.channel_stats.values()), len(self.schemas), len(self.channels),
            0, 1, len(self.chunk_indexes), self.start, self.end)
            + struct.pack('<I', 10 * len(stats)) + b''.join(struct.pack('<HQ', *s) for s in stats)))
        summary_offset_start = bio.tell()
        for op, a, b in ((0x03, schema_start, channel_start), (0x04, channel_start, chunk_start),
                         (0x08, chunk_start, metadata_index_start),
                         (0x0D, metadata_index_start, statistics_start),
                         (0x0B, statistics_start, summary_offset_start)):
            if b != a or op in (0x0D, 0x0B):
                bio.write(_rec(0x0E, struct.pack('<BQQ', op, a, b - a)))
        bio.write(_rec(0x02, struct.pack('<QQI', schema_start, summary_offset_start, 0)))
        bio.write(b'\x89MCAP0\r\n')
        bio.close()

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._drain()
        self.bio.close()


def _bulk_writer_class() -> type:
    """rosbags' ``Writer`` with :class:`_BulkMcap` as its MCAP storage (metadata.yaml,
    connections, QoS and hashes stay rosbags' own), plus :meth:`write_chunk`."""
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin

    class BulkWriter(Writer):  # type: ignore[misc]
        STORAGE_PLUGINS = {StoragePlugin.MCAP: _BulkMcap}  # noqa: RUF012

        def write_chunk(self, data: bytes | Sequence[Any],
                        index: Mapping[int, tuple[np.ndarray, np.ndarray]], *,
                        more: bool = False) -> None:
            """``index``: connection id → (log times, offsets of its records in ``data``);
            ``more``: see :meth:`_BulkMcap.write_chunk`."""
            if self.storage is None:
                from rosbags.rosbag2 import WriterError

                msg = 'Bag was not opened.'
                raise WriterError(msg)
            for cid, (logs, _) in index.items():
                if logs.size:
                    self.counts[cid] += int(logs.size)
                    self.min_timestamp = min(int(logs.min()), self.min_timestamp)
                    self.max_timestamp = max(int(logs.max()), self.max_timestamp)
            storage: Any = self.storage         # a _BulkMcap (STORAGE_PLUGINS)
            storage.write_chunk(data, index, more=more)

    return BulkWriter


class _ChunkStream:
    """Message records into MCAP chunks of about :data:`CHUNK_BYTES`, in order: blocks of
    rows of fixed-size records (:class:`cdr.RecordRows`, one row per sample) with single
    records between them, or single records alone.  A chunk stays open from one block to
    the next until it is full (or the bag is closed), so chunks keep their size however
    small the blocks are; each block's rows go to the writer as they are (compressed
    there, never joined).  With ``lean=False`` each block ends its chunks instead, each
    joined and compressed in one call (:data:`LEAN_INPUT_BYTES`)."""

    def __init__(self, bag: BagWriter, layout: cdr.RecordRows, topics_: Sequence[str], *,
                 lean: bool = True) -> None:
        self.bag = bag
        self.layout = layout
        self.columns = list(zip(topics_, layout.offsets))
        self.fill = 0                 # bytes in the open chunk
        #: False: each block ends its chunks, each joined here and compressed in one call
        #: (faster: one hand-over to the compressing thread per chunk; memory: a chunk more)
        self.lean = lean

    def block(self, rows: np.ndarray, logs: np.ndarray,
              inserts: Sequence[tuple[int, str, int, bytes]]) -> None:
        """``rows`` (m, width) with their log times; ``inserts``: (q, topic, log, payload),
        a record to come before row q (q = m: after the last), q non-decreasing."""
        m = rows.shape[0]
        W = self.layout.width
        recs = [(q, t, log, cdr.message_record(self.bag._conns[t].id, log, data))
                for q, t, log, data in inserts]
        a = 0
        i = 0
        while a < m or i < len(recs):
            b = min(m, a + max(1, (CHUNK_BYTES - self.fill) // W))   # the rows that fit
            # the inserts before rows a … b−1 (and those after the last row, with it)
            j = i
            while j < len(recs) and (recs[j][0] < b or (b == m and recs[j][0] <= m)):
                j += 1
            mine = recs[i:j]
            pieces: list[Any] = []
            index: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
            extra = np.zeros(b - a, dtype=np.int64)   # insert bytes before each row
            at = a
            size = 0
            for q, t, log, rec in mine:
                if q > at:
                    pieces.append(rows[at:q].reshape(-1))
                    size += (q - at) * W
                    at = q
                ls, os_ = index.setdefault(t, ([], []))
                ls.append(np.array([log], dtype=np.int64))
                os_.append(np.array([size], dtype=np.int64))
                pieces.append(rec)
                size += len(rec)
                if q < b:
                    extra[q - a:] += len(rec)
            if at < b:
                pieces.append(rows[at:b].reshape(-1))
                size += (b - at) * W
            if b > a:
                start = np.arange(b - a, dtype=np.int64) * W + extra
                lg = logs[a:b]
                for t, off in self.columns:
                    ls, os_ = index.setdefault(t, ([], []))
                    ls.append(lg)
                    os_.append(start + off)
            self.fill += size
            full = self.fill + W > CHUNK_BYTES            # no other row fits
            last = b >= m and j >= len(recs)
            if not self.lean:
                full = full or last
            self.bag.write_chunk(pieces if self.lean else b''.join(pieces), {
                t: (np.concatenate(ls), np.concatenate(os_)) for t, (ls, os_) in index.items()},
                more=not full)
            if full:
                self.fill = 0
            a, i = b, j
            if a >= m and i >= len(recs):
                break


# =========================================================================== experiments


@dataclass(frozen=True)
class Scenario:
    """A shipped experiment bag: the model, its noise, the input, the seed, the length."""

    name: str
    model: str
    Q: float
    R: float
    samples: int
    seed: int
    description: str

    def build_model(self) -> SandwichModel:
        return load_model(self.model).with_noise(Q=self.Q, R=self.R)

    @property
    def command(self) -> str:
        return f'sandwich make-bags --only {self.name}'


#: the shipped bags (bags/README.md); regenerate with ``sandwich make-bags``
SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario('xaxis_square_sine', 'xaxis', 1e-4, 1e-3, 6000, 0,
             'X axis, square-plus-sine drive, middle noise (Q = 1e-4·I, R = 1e-3)'),
    Scenario('xaxis_low_noise', 'xaxis', 1e-6, 1e-4, 6000, 0,
             'X axis, low noise (Q = 1e-6·I, R = 1e-4): backlash dominates'),
    Scenario('xaxis_high_noise', 'xaxis', 1e-3, 1e-2, 6000, 0,
             'X axis, high noise (Q = 1e-3·I, R = 1e-2)'),
    Scenario('paper_sim', 'paper_sim', 0.005, 2e-4, 2000, 0,
             "the paper's simulation example with its own noise (Q = 0.005·I, R = 2e-4), "
             'x̂0 = 0.5·1, P0 = 1e6·I'),
)}


@dataclass(frozen=True)
class WriteSummary:
    path: Path
    counts: dict[str, int]
    samples: int


def write_experiment(path: str | Path, scenario: Scenario, *, overwrite: bool = True,
                     joint: str = topics.DEFAULT_JOINT, samples: int | None = None,
                     progress: Callable[[int, int], None] | None = None) -> WriteSummary:
    """Simulate ``scenario`` with :func:`plant.simulate` and write its experiment bag.

    Sample k is stamped ``BASE_STAMP_NS + k·T`` (header and log time) on ``/joint_states``
    (``effort = [u_k]`` V, ``velocity = [y_k / velocity_scale]`` m/s) and on the
    ``/truth/state`` (x_k), ``/truth/zone`` (i_k), ``/truth/backlash_output`` (v_k) topics.
    """
    model = scenario.build_model()
    N = scenario.samples if samples is None else samples
    u = excitation_input(model.excitation, N)
    sim = simulate(model, u, seed=scenario.seed)
    period = round(model.sample_time * 1e9)
    names = model.state_names
    custom = {
        META_KIND: 'experiment',
        META_SCENARIO: scenario.name,
        META_MODEL: json.dumps(model.to_dict(), sort_keys=True),
        META_SEED: str(scenario.seed),
        META_COMMAND: scenario.command,
    }
    js, ts, tz, tv = ('/' + t for t in (topics.JOINT_STATES, topics.TRUTH_STATE,
                                         topics.TRUTH_ZONE, topics.TRUTH_BACKLASH))
    with BagWriter(path, overwrite=overwrite, custom_data=custom) as bag:
        for topic, msgtype in ((js, JOINT_STATE), (ts, JOINT_STATE), (tz, UINT8), (tv, FLOAT64)):
            bag.add_topic(topic, msgtype)
        for k in range(N):
            stamp = BASE_STAMP_NS + k * period
            bag.write(js, stamp, joint_state(stamp, [joint], velocity=[sim.y[k] / model.velocity_scale],
                                             effort=[sim.u[k]]))
            bag.write(ts, stamp, joint_state(stamp, names, position=sim.x[k]))
            bag.write(tz, stamp, uint8(int(sim.zone[k])))
            bag.write(tv, stamp, float64(float(sim.v[k])))
            if progress is not None and (k % 500 == 0 or k == N - 1):
                progress(k + 1, N)
        counts = dict(bag.counts)
    return WriteSummary(Path(path), counts, N)


# =========================================================================== offline estimation


def filter_config_to_json(cfg: FilterConfig) -> str:
    def plain(v: Any) -> Any:
        return v.tolist() if isinstance(v, np.ndarray) else v
    return json.dumps({k: plain(getattr(cfg, k)) for k in ('Q', 'R', 'x0', 'P0')}, sort_keys=True)


def namespaces_for(filters: Sequence[str]) -> dict[str, str]:
    """Output namespace per filter: ``estimator`` for one filter, the filter names for several."""
    if len(filters) == 1:
        return {topics.DEFAULT_ESTIMATOR: filters[0]}
    return {f: f for f in filters}


def diagnostic_status(ns: str, pipe: EstimationPipeline | Counters, joint: str
                      ) -> tuple[int, str, str, str, dict[str, str]]:
    """A DiagnosticStatus tuple of one pipeline's counters (what ``/diagnostics`` carries);
    ``pipe`` may be a :class:`pipeline.Counters` snapshot."""
    c = pipe if isinstance(pipe, Counters) else pipe.counters()
    level = 0 if not c.skipped and not c.resets else 1
    message = 'ok' if level == 0 else f'{c.skipped} samples rejected, {c.resets} resets'
    values = {
        'filter': c.filter,
        'samples': str(c.samples),
        'steps': str(c.steps),
        'gaps': str(c.gaps),
        'lost': str(c.lost),
        'resets': str(c.resets),
        'rejected': str(c.skipped),
        **{f'rejected_{k}': str(v) for k, v in sorted(c.rejected.items())},
        'mean_nis': f'{c.mean_nis:.6g}',
    }
    return level, f'{ns}: estimator', message, joint, values


@dataclass(frozen=True)
class EstimateSummary:
    path: Path
    joint: JointStats | JointSamples   #: what the input topic held (counts)
    namespaces: dict[str, str]
    counts: dict[str, int]
    pipelines: dict[str, EstimationPipeline]


#: sample-filter steps from which the offline path loads numba's compiled loop (≈ 0.6 s
#: to import and load, in the pipeline process if there is one) instead of the generated
#: scalar loop (≈ 2.5 µs per step)
NUMBA_BAG_STEPS = 300_000


def estimate_bag(
    source: str | Path,
    out: str | Path,
    *,
    model: SandwichModel,
    filters: Sequence[str] = ('mkf',),
    filter_config: FilterConfig | None = None,
    gap_factor: float = 1.5,
    max_fill: int = 1000,
    joint: str | None = None,
    topic: str | None = None,
    overwrite: bool = False,
    diagnostics_period: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
    bulk: bool = True,
    parallel: bool | None = None,
    info: BagInfo | None = None,
    smooth: bool = False,
    nis_gate: float | None = None,
    gate_limit: int = 50,
    psd_every: int = 16,
    backward_restart: float = 1.0,
) -> EstimateSummary:
    """Run the estimators over a bag's joint_states and write an estimate bag.

    Each sample goes to :meth:`EstimationPipeline.feed` ``(stamp, u, velocity)``, the
    call the live node makes; every returned estimate is written, stamped (header and log
    time) with its input's stamp, under ``/<ns>/state``, ``covariance``, ``zone``,
    ``backlash_output`` and ``innovation``, and for a filter with zone probabilities (imm,
    pf) ``zone_probabilities``, the estimator's after the sample as the live node
    publishes them; ``/diagnostics`` every ``diagnostics_period`` seconds of bag time and
    after the last sample.  ``nis_gate``, ``gate_limit``, ``psd_every``,
    ``backward_restart``: the
    :class:`pipeline.PipelineConfig` fields of the same names (the node's parameters).

    ``smooth``: also the fixed-interval RTS smoothed estimates of every filter (each must
    be one of :data:`smoother.SMOOTHABLE`), beside the online ones under
    ``/<ns>/smoothed/state``, ``…/covariance``, ``…/backlash_output``, one per online
    estimate with its stamp.  The smoother runs over the very steps the pipeline took —
    the predict-only steps of gaps and rejected samples included, each re-initialisation
    ending one smoothing interval — (:class:`smoother.Trace`), so every sample goes
    through :meth:`EstimationPipeline.process` (the same numbers, no whole-sequence
    runs), in this process, and the output is written once the bag is read: memory grows
    with the bag (the smoother's record, :mod:`.smoother`, and the online estimates held
    until then; measured: ≈ 1 kB per sample for the xaxis mkf, a peak of 240 MB for a 1 h
    bag at 50 Hz against 70 MB without, ≈ 1.9 kB per sample for its imm).

    ``bulk`` (default): the same, a block at a time with memory that does not grow with
    the bag — the input's CDR read by :class:`JointStream`, the samples through
    :meth:`EstimationPipeline.process_many` (the same outputs and counters as ``process``
    per sample), the messages built as rows of MCAP records (:class:`cdr.RecordRows`)
    with the very bytes of :func:`joint_state` and the others, and written as whole
    chunks (:class:`_BulkMcap`).  ``parallel`` (default: on Linux with two or more CPUs,
    for :data:`PARALLEL_MIN_SAMPLES` samples or more, unless every filter runs in the C
    loop, :func:`_compiled_in_c`) runs the pipelines in a forked
    process beside the reading and writing (:class:`_PipelineRunner`; the same calls, so
    the same numbers).  ``bulk=False`` is the message-by-message reference.  ``info``:
    the source's :func:`bag_info`, if the caller has it already.
    """
    if not filters:
        msg = 'filter: expected at least one'
        raise BagError(msg)
    if len(set(filters)) != len(filters):
        msg = f'filter: given more than once ({", ".join(filters)})'
        raise BagError(msg)
    if smooth:
        from .smoother import SMOOTHABLE

        rough = [f for f in filters if f not in SMOOTHABLE]
        if rough:
            msg = (f'smooth: {", ".join(rough)} has no smoother (filters with one: '
                   f'{", ".join(SMOOTHABLE)})')
            raise ConfigError(msg)
    cfg = filter_config or FilterConfig()
    spaces = namespaces_for(filters)
    custom = {
        META_KIND: 'estimate',
        META_MODEL: json.dumps(model.to_dict(), sort_keys=True),
        META_FILTERS: json.dumps(spaces, sort_keys=True),
        META_CONFIG: filter_config_to_json(cfg),
        META_SOURCE: Path(source).name,
    }
    pconf = {ns: PipelineConfig(filter=f, filter_config=cfg, gap_factor=gap_factor,
                                max_fill=max_fill, nis_gate=nis_gate, gate_limit=gate_limit,
                                psd_every=psd_every, backward_restart=backward_restart)
             for ns, f in spaces.items()}
    diag_every = max(1, round(diagnostics_period / model.sample_time)) if diagnostics_period > 0 else 0
    if not bulk:
        return _estimate_per_message(source, out, model, spaces, pconf, custom, joint, topic,
                                     overwrite, diag_every, progress, smooth)
    source = Path(source)
    check_output(Path(out), overwrite)    # before any work (BagWriter checks again)
    if info is None or Path(info.path) != source:
        info = bag_info(source)
    name = find_joint_states_topic(info, topic)
    total = info.topics[name].count
    if parallel is None:
        parallel = _parallel_default(total, model, list(spaces.values()))
    for fast_read in (True, False):
        try:
            return _estimate_bulk(source, Path(out), info, name, model, spaces, pconf, custom,
                                  joint, overwrite, diag_every, progress, fast_read,
                                  parallel and not smooth, smooth)
        except _FastReadUnsupported:      # the bag is read again through rosbags
            continue
    msg = f'{source}: cannot read bag'    # pragma: no cover - the rosbags pass never signals
    raise BagError(msg)


#: an estimate bag's topics per namespace, relative to it, with their types, in the order of
#: each sample's records: the online ones, ``zone_probabilities`` (imm, pf), the smoothed ones
_SMOOTHED_STATE = f'{topics.EST_SMOOTHED}/{topics.EST_STATE}'
_SMOOTHED_COVARIANCE = f'{topics.EST_SMOOTHED}/{topics.EST_COVARIANCE}'
_SMOOTHED_BACKLASH = f'{topics.EST_SMOOTHED}/{topics.EST_BACKLASH}'
_ESTIMATE_TYPES = {
    topics.EST_STATE: JOINT_STATE, topics.EST_COVARIANCE: FLOAT64_ARRAY, topics.EST_ZONE: UINT8,
    topics.EST_BACKLASH: FLOAT64, EST_INNOVATION: JOINT_STATE,
    topics.EST_ZONE_PROBABILITIES: FLOAT64_ARRAY,
    _SMOOTHED_STATE: JOINT_STATE, _SMOOTHED_COVARIANCE: FLOAT64_ARRAY, _SMOOTHED_BACKLASH: FLOAT64,
}


def _estimate_topics(ns: str, *, probabilities: bool = False, smoothed: bool = False
                     ) -> dict[str, str]:
    """Relative name → absolute topic of namespace ``ns``, in the order of the records."""
    names = [topics.EST_STATE, topics.EST_COVARIANCE, topics.EST_ZONE, topics.EST_BACKLASH,
             EST_INNOVATION]
    if probabilities:
        names.append(topics.EST_ZONE_PROBABILITIES)
    if smoothed:
        names += [_SMOOTHED_STATE, _SMOOTHED_COVARIANCE, _SMOOTHED_BACKLASH]
    return {t: topics.estimator_topic(ns, t) for t in names}


def _add_estimate_topics(bag: BagWriter, spaces: Mapping[str, str], diag: bool, *,
                         probabilities: Collection[str] = (), smoothed: Collection[str] = ()
                         ) -> None:
    for ns in spaces:
        for rel, name in _estimate_topics(ns, probabilities=ns in probabilities,
                                          smoothed=ns in smoothed).items():
            bag.add_topic(name, _ESTIMATE_TYPES[rel])
    if diag:
        bag.add_topic(topics.DIAGNOSTICS, DIAGNOSTIC_ARRAY)


def _check_template(tpl: cdr.PayloadTemplate, fill: Callable[[np.ndarray, Any], None],
                    reference: Callable[[Any], bytes], value: Any) -> None:
    """The template filled with ``value`` must be the reference serialiser's bytes."""
    row = np.frombuffer(tpl.data, dtype=np.uint8).copy()[None, :]
    fill(row, value)
    if row.tobytes() != reference(value):
        msg = 'internal error: a bulk message template differs from the serialiser'
        raise AssertionError(msg)


class _EstimateRows:
    """The records per sample of every namespace (:func:`_estimate_topics`) as one row
    (:class:`cdr.RecordRows`), each payload a template of the per-message serialisers,
    filled from a :class:`pipeline.Batch` per namespace (and the smoothed estimates of the
    namespaces in ``smoothed``)."""

    def __init__(self, model: SandwichModel, spaces: Sequence[str], *,
                 probabilities: Collection[str] = (), smoothed: Collection[str] = ()) -> None:
        n = model.n
        names = model.state_names
        stamp = BASE_STAMP_NS + 987_654_321
        state = cdr.joint_state_template(joint_state(0, names, position=np.zeros(n)))
        inn = cdr.joint_state_template(joint_state(0, INNOVATION_NAMES, position=[0.0, 0.0]))
        cov0 = covariance_array(np.zeros((n, n)))
        cov = cdr.PayloadTemplate(cov0, {'data': (len(cov0) - 8 * n * n, '<f8', n * n)})
        zone = cdr.PayloadTemplate(uint8(0), {'data': (4, 'u1', 1)})
        back = cdr.PayloadTemplate(float64(0.0), {'data': (4, '<f8', 1)})
        prob0 = zone_probabilities_array(np.zeros(3))
        prob = cdr.PayloadTemplate(prob0, {'data': (len(prob0) - 24, '<f8', 3)})
        # each template against its serialiser (values that fill every byte: square roots of
        # either sign; numpy.random would cost ≈ 35 ms to import)
        vals = np.sqrt(np.arange(2.0, 2 + n + n * n)) * np.where(np.arange(n + n * n) % 2, -1.0, 1.0)
        x, P = vals[:n], vals[n:].reshape(n, n)

        def fill_js(tpl: cdr.PayloadTemplate) -> Callable[[np.ndarray, Any], None]:
            def fill(row: np.ndarray, v: Any) -> None:
                sec, nsec = divmod(v[0], 1_000_000_000)
                off = tpl.fields['sec'][0]
                row[:, off:off + 4].view('<i4')[:] = sec
                row[:, off + 4:off + 8].view('<u4')[:] = nsec
                po = tpl.fields['position'][0]
                row[:, po:po + 8 * len(v[1])].view('<f8')[:] = v[1]
            return fill

        def fill_data(tpl: cdr.PayloadTemplate, dt: str) -> Callable[[np.ndarray, Any], None]:
            def fill(row: np.ndarray, v: Any) -> None:
                off, _, count = tpl.fields['data']
                row[:, off:off + np.dtype(dt).itemsize * count].view(dt)[:] = np.ravel(v)
            return fill
        _check_template(state, fill_js(state), lambda v: joint_state(v[0], names, position=v[1]),
                        (stamp, x))
        _check_template(inn, fill_js(inn), lambda v: joint_state(v[0], INNOVATION_NAMES,
                                                                 position=v[1]),
                        (stamp, [1.5, math.nan]))
        _check_template(cov, fill_data(cov, '<f8'), covariance_array, P)
        _check_template(zone, fill_data(zone, 'u1'), uint8, 3)
        _check_template(back, fill_data(back, '<f8'), float64, -0.125)
        _check_template(prob, fill_data(prob, '<f8'), zone_probabilities_array, [0.25, 0.5, 0.25])
        self.spaces = list(spaces)
        templates = {topics.EST_STATE: state, topics.EST_COVARIANCE: cov, topics.EST_ZONE: zone,
                     topics.EST_BACKLASH: back, EST_INNOVATION: inn,
                     topics.EST_ZONE_PROBABILITIES: prob, _SMOOTHED_STATE: state,
                     _SMOOTHED_COVARIANCE: cov, _SMOOTHED_BACKLASH: back}
        #: (namespace, relative name, absolute topic, template) per record of a row
        self.columns = [(ns, rel, name, templates[rel]) for ns in self.spaces
                        for rel, name in _estimate_topics(ns, probabilities=ns in probabilities,
                                                          smoothed=ns in smoothed).items()]
        self.n = n

    def layout(self, bag: BagWriter) -> tuple[cdr.RecordRows, list[str]]:
        parts = [(bag._conns[name].id, tpl) for _, _, name, tpl in self.columns]
        return cdr.RecordRows(parts), [name for _, _, name, _ in self.columns]

    def fill(self, layout: cdr.RecordRows, batches: Sequence[Batch],
             smoothed: Mapping[str, Any] | None = None) -> np.ndarray:
        """The rows of records for the estimates of one block (same samples in every batch);
        ``smoothed``: namespace → the smoothed (x, P, v) of the block's rows
        (:class:`smoother.Smoothed`)."""
        ref = batches[0]
        m = len(ref)
        n = self.n
        rows = layout.empty(m)
        layout.set_log_time(rows, ref.stamp_ns)
        by_ns = dict(zip(self.spaces, batches))
        for p, (ns, rel, _, _) in enumerate(self.columns):
            b = by_ns[ns]
            if rel == topics.EST_STATE:
                layout.set_stamp(rows, p, b.stamp_ns)
                layout.field(rows, p, 'position')[:] = b.x
            elif rel == topics.EST_COVARIANCE:
                layout.field(rows, p, 'data')[:] = b.P.reshape(m, n * n)
            elif rel == topics.EST_ZONE:
                layout.field(rows, p, 'data')[:, 0] = b.zone.astype(np.uint8)
            elif rel == topics.EST_BACKLASH:
                layout.field(rows, p, 'data')[:, 0] = b.v
            elif rel == EST_INNOVATION:
                layout.set_stamp(rows, p, b.stamp_ns)
                pos = layout.field(rows, p, 'position')
                pos[:, 0] = b.innovation
                pos[:, 1] = b.innovation_var
            elif rel == topics.EST_ZONE_PROBABILITIES:
                layout.field(rows, p, 'data')[:] = b.probabilities
            else:
                sm = (smoothed or {})[ns]
                if rel == _SMOOTHED_STATE:
                    layout.set_stamp(rows, p, b.stamp_ns)
                    layout.field(rows, p, 'position')[:] = sm.x
                elif rel == _SMOOTHED_COVARIANCE:
                    layout.field(rows, p, 'data')[:] = sm.P.reshape(m, n * n)
                else:
                    layout.field(rows, p, 'data')[:, 0] = sm.v
        return rows


#: samples from which :func:`estimate_bag` runs the pipelines in a forked process beside
#: the reading and writing (Linux, two or more usable CPUs); below (about one chunk of
#: input, nothing to overlap) all in one
PARALLEL_MIN_SAMPLES = 4000


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _compiled_in_c(model: SandwichModel, filters: Collection[str]) -> bool:
    """Whether every filter runs its sequences in the C loop (:mod:`.cloop`, the switched
    KFs up to :data:`fast.MAX_SCALAR_ORDER` states, where it can be built): ≈ 0.08 µs per
    step at 4 states, so little that a pipeline process does not pay for its hand-over
    (measured on a 1 h bag with the loop for any orders, 0.35 µs a step: 0.68 s in one
    process against 0.74 s with the fork)."""
    from . import cloop
    from .filters import SwitchedKalmanFilter

    return (bool(filters) and all(f in SwitchedKalmanFilter.MODES for f in filters)
            and model.n <= fast.MAX_SCALAR_ORDER and cloop.loop_for(model.n1, model.n2) is not None)


def _parallel_default(samples: int, model: SandwichModel | None = None,
                      filters: Collection[str] = ()) -> bool:
    """Fork only where it pays and is safe: Linux, two CPUs, no other Python thread
    running here (a host with threads, e.g. a ROS executor, keeps everything in-process),
    and filters that are not all in the C loop (:func:`_compiled_in_c`)."""
    import threading

    return (sys.platform.startswith('linux') and _usable_cpus() >= 2
            and samples >= PARALLEL_MIN_SAMPLES and threading.active_count() == 1
            and not (model is not None and _compiled_in_c(model, filters)))


def _pipeline_worker(pipes: dict[str, EstimationPipeline], jobs: Any, results: Any,
                     numba: bool) -> None:
    """The forked process of :class:`_PipelineRunner`: blocks in, batches out, then the
    pipelines themselves (their counters and filter state) when the input ends."""
    try:
        if numba:
            fast.have_numba()             # loaded: the whole-sequence runs take its loop
        while True:
            job = jobs.get()
            if job is None:
                results.put(('done', pipes))
                return
            stamp, u, vel, diag_at = job
            results.put(('batches', [p.process_many(stamp, u, vel, snapshots=diag_at)
                                     for p in pipes.values()]))
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        results.put(('error', f'{type(err).__name__}: {err}'))


class _PipelineRunner:
    """:meth:`EstimationPipeline.process_many` of every pipeline, a block at a time, here
    or (``parallel``) in a forked child process, so that the filters run beside the
    reading and writing: the same calls on the same samples, so the same batches.

    :meth:`submit` hands a block over and returns the blocks finished by then, in order
    (at most ``ahead`` are in the child at a time, so memory stays bounded); :meth:`drain`
    the rest; :meth:`finish` the pipelines (the child's, with their counters).
    """

    def __init__(self, pipes: dict[str, EstimationPipeline], parallel: bool, ahead: int = 3,
                 *, numba: bool = False) -> None:
        self.pipes = pipes
        self.ahead = ahead
        self._pending: deque[Any] = deque()
        self._proc: Any = None
        if numba and not parallel:
            fast.have_numba()             # loaded: the whole-sequence runs take its loop
        if parallel:
            import multiprocessing

            ctx = multiprocessing.get_context('fork')
            self._jobs = ctx.Queue()       # put() returns at once (a feeder thread sends)
            self._results = ctx.Queue()
            self._proc = ctx.Process(target=_pipeline_worker,
                                     args=(pipes, self._jobs, self._results, numba),
                                     name='sandwich-pipelines', daemon=True)
            self._proc.start()

    @property
    def parallel(self) -> bool:
        return self._proc is not None

    def _get(self) -> Any:
        import queue

        while True:
            try:
                kind, value = self._results.get(timeout=1.0)
            except queue.Empty:
                if not self._proc.is_alive():
                    msg = f'the pipeline process ended ({self._proc.exitcode})'
                    raise BagError(msg) from None
                continue
            if kind == 'error':
                msg = f'the pipeline process failed: {value}'
                raise BagError(msg)
            return kind, value

    def submit(self, meta: Any, stamp: np.ndarray, u: np.ndarray, vel: np.ndarray,
               diag_at: list[int]) -> list[tuple[Any, list[Batch]]]:
        if self._proc is None:
            return [(meta, [p.process_many(stamp, u, vel, snapshots=diag_at)
                            for p in self.pipes.values()])]
        self._jobs.put((stamp, u, vel, diag_at))
        self._pending.append(meta)
        done = []
        while len(self._pending) >= self.ahead:
            done.append((self._pending.popleft(), self._get()[1]))
        return done

    def drain(self) -> list[tuple[Any, list[Batch]]]:
        done = []
        while self._pending:
            done.append((self._pending.popleft(), self._get()[1]))
        return done

    def finish(self) -> dict[str, EstimationPipeline]:
        """The pipelines after the last block (the child's own, sent back; it then ends)."""
        if self._proc is not None:
            self.drain()
            self._jobs.put(None)
            kind, pipes = self._get()
            assert kind == 'done'
            self._proc.join(timeout=10)
            self._proc = None
            self.pipes = pipes
        return self.pipes

    def close(self) -> None:
        """Stop the child if it still runs (after an error)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            with contextlib.suppress(Exception):
                proc.terminate()
                proc.join(timeout=5)


#: samples per block handed to the pipelines by :func:`estimate_bag` for a bag under
#: :data:`LEAN_INPUT_BYTES` (an input chunk holds ≈ 3000): the estimates and the rows of
#: records made of them are a block's, ≈ 1 kB per sample of it
FEED_ROWS = 512

#: input bags of fewer bytes are estimated lean (blocks of :data:`FEED_ROWS` samples, output
#: chunks compressed as the blocks come, :class:`_ChunkStream`), so that memory stays under
#: twice their size; larger ones a whole input chunk per block, each output chunk joined and
#: compressed in one call: ≈ 1 kB per sample of a chunk more memory (a few MB, small beside
#: such a bag), 0.4 s less on a 1 h bag (measured: 0.60 s against 1.00 s in-process)
LEAN_INPUT_BYTES = 16 << 20


def _lean(source: Path) -> bool:
    """Whether :func:`estimate_bag` reads ``source`` (a bag directory or .mcap file) lean."""
    try:
        files = [source] if source.is_file() else list(source.glob('*.mcap'))
        return sum(f.stat().st_size for f in files) < LEAN_INPUT_BYTES
    except OSError:
        return True


def _sub_blocks(blocks: Iterator[JointBlock], most: int) -> Iterator[JointBlock]:
    """``blocks`` cut into blocks of at most ``most`` samples, in order."""
    for blk in blocks:
        n = len(blk)
        if n <= most:
            yield blk
            del blk
            continue
        # the last piece yielded is the caller's, but its base arrays go with ``blk``:
        # neither is held while the next block is read (a chunk decompressed)
        last = (n - 1) // most * most
        for a in range(0, last, most):
            yield JointBlock(*(f[a:a + most] for f in blk))
        tail = JointBlock(*(f[last:].copy() for f in blk))
        del blk
        yield tail
        del tail


def _estimate_bulk(source: Path, out: Path, info: BagInfo, name: str, model: SandwichModel,
                   spaces: dict[str, str], pconf: Mapping[str, PipelineConfig],
                   custom: Mapping[str, str], joint: str | None, overwrite: bool,
                   diag_every: int, progress: Callable[[int, int], None] | None,
                   fast_read: bool, parallel: bool, smooth: bool = False) -> EstimateSummary:
    """:func:`estimate_bag` a block at a time (see there); ``fast_read``: MCAP chunks read
    directly (raises :class:`_FastReadUnsupported` where that cannot be vouched for).
    ``smooth``: every pipeline keeps a :class:`smoother.Trace` (in this process: pass
    ``parallel=False``), and the blocks are written after the last, with the smoothed rows."""
    pipes = {ns: EstimationPipeline(model, pconf[ns]) for ns in spaces}
    probabilities = _with_probabilities(pipes)
    if smooth:
        from .smoother import Trace

        for pipe in pipes.values():
            pipe.trace = Trace(pipe.estimator)
    stream_in = JointStream(source, info, name, joint, fast=fast_read)
    total = info.topics[name].count
    jname = stream_in.joint
    # numba's loop costs ≈ 0.6 s to import and load, the scalar loop ≈ 2.5 µs per step
    runner = _PipelineRunner(pipes, parallel, numba=not smooth and (
        total * len(spaces) >= NUMBA_BAG_STEPS) and not _compiled_in_c(model, spaces.values()))
    k0 = 0                        # samples handed over so far

    def feed(blk: JointBlock) -> list[tuple[tuple[int, list[int]], list[Batch]]]:
        """Hand a block to the pipelines; the blocks they have finished by then."""
        nonlocal k0
        N = len(blk)
        done = []
        if N:
            first = (-(k0 + 1)) % diag_every if diag_every else N
            diag_at = list(range(first, N, diag_every)) if diag_every else []
            done = runner.submit((k0, diag_at), blk.stamp_ns, blk.u, blk.velocity, diag_at)
            k0 += N
        if progress is not None:
            progress(min(stream_in.messages, total), total)
        return done

    try:
        lean = _lean(source)
        blocks = _sub_blocks(stream_in.blocks(), FEED_ROWS) if lean else stream_in.blocks()
        # the first block goes to the pipelines before the output is set up (the message store,
        # the templates): with a pipeline process both go on at once
        first_block = next(blocks, None)
        early = feed(first_block) if first_block is not None else []
        rows_of = _EstimateRows(model, list(spaces), probabilities=probabilities,
                                smoothed=spaces if smooth else ())
        with BagWriter(out, overwrite=overwrite, custom_data=custom, bulk=True,
                       threaded=not lean) as bag:
            _add_estimate_topics(bag, spaces, bool(diag_every), probabilities=probabilities,
                                 smoothed=spaces if smooth else ())
            layout, row_topics = rows_of.layout(bag)
            out_chunks = _ChunkStream(bag, layout, row_topics, lean=lean)
            last_stamp = 0
            last_diag = -1        # the sample after which /diagnostics was last written
            deferred: list[tuple[tuple[int, list[int]], list[Batch]]] = []

            def write(meta: tuple[int, list[int]], batches: list[Batch],
                      smoothed: Mapping[str, Any] | None = None) -> None:
                nonlocal last_stamp, last_diag
                if smooth and smoothed is None:   # written when the smoother has run
                    deferred.append((meta, batches))
                    return
                b0, diag_at = meta        # the block's first sample, its /diagnostics points
                ref = batches[0]
                if any(not np.array_equal(b.index, ref.index) for b in batches[1:]):
                    msg = 'internal error: the pipelines returned estimates for different samples'
                    raise AssertionError(msg)   # process drops samples by stamp alone
                rows = rows_of.fill(layout, batches, smoothed)
                logs = ref.stamp_ns
                # the latest stamp so far (stamps go back where the pipelines restarted)
                latest = np.maximum.accumulate(logs) if diag_at and len(logs) else logs
                inserts = []
                for j, p in enumerate(diag_at):
                    q = int(np.searchsorted(ref.index, p, side='right'))
                    if q:
                        last_stamp = max(last_stamp, int(latest[q - 1]))
                    if last_stamp:
                        inserts.append((q, topics.DIAGNOSTICS, last_stamp, cdr.diagnostic_array(
                            last_stamp, [diagnostic_status(ns, b.snapshots[j], jname)
                                         for ns, b in zip(spaces, batches)])))
                    last_diag = b0 + p
                out_chunks.block(rows, logs, inserts)
                if len(ref):
                    last_stamp = max(last_stamp, int(logs.max()))

            def write_all(done: list[tuple[Any, list[Batch]]]) -> None:
                """Write the finished blocks, each let go once written (no loop variable
                keeps the last one while the next block is read)."""
                done.reverse()
                while done:
                    write(*done.pop())

            write_all(early)
            del first_block               # memory is one block's
            for blk in blocks:
                done = feed(blk)
                del blk               # not held while the next block is read
                write_all(done)
            write_all(runner.drain())
            pipes = runner.finish()
            if smooth:
                sm = {ns: p.trace.smoothed() for ns, p in pipes.items()}
                r0 = 0
                for meta, batches in deferred:
                    r1 = r0 + len(batches[0])
                    write(meta, batches, {ns: type(s_)(*(a[r0:r1] for a in s_))
                                          for ns, s_ in sm.items()})
                    r0 = r1
                if any(len(s_.x) != r0 for s_ in sm.values()):
                    msg = 'internal error: the smoother has other samples than the pipelines'
                    raise AssertionError(msg)
                deferred.clear()
            stats = stream_in.finish()
            if diag_every and last_diag != k0 - 1 and last_stamp:
                out_chunks.block(layout.empty(0), np.zeros(0, dtype=np.int64), [(
                    0, topics.DIAGNOSTICS, last_stamp, cdr.diagnostic_array(
                        last_stamp, [diagnostic_status(ns, p, jname) for ns, p in pipes.items()]))])
            counts = dict(bag.counts)
    finally:
        runner.close()
    return EstimateSummary(out, stats, spaces, counts, pipes)


def _estimate_per_message(source: str | Path, out: str | Path, model: SandwichModel,
                          spaces: dict[str, str], pconf: Mapping[str, PipelineConfig],
                          custom: Mapping[str, str], joint: str | None, topic: str | None,
                          overwrite: bool, diag_every: int,
                          progress: Callable[[int, int], None] | None,
                          smooth: bool = False) -> EstimateSummary:
    """:func:`estimate_bag` one message at a time: the reference for the bulk path.

    Every sample goes through the pipelines first (what each returned, the diagnostics
    as they were), then the smoother runs (``smooth``) and the messages are written."""
    pipes = {ns: EstimationPipeline(model, pconf[ns]) for ns in spaces}
    probabilities = _with_probabilities(pipes)
    if smooth:
        from .smoother import Trace

        for pipe in pipes.values():
            pipe.trace = Trace(pipe.estimator)
    samples = read_joint_states(source, joint=joint, topic=topic)
    names = model.state_names
    N = len(samples)
    diag_topic = topics.DIAGNOSTICS
    last_stamp = 0
    # per sample: (ns, stamp, result, zone probabilities) of each estimate, then diagnostics
    events: list[tuple[str, Any]] = []
    stamps, us, vels = samples.stamp_ns.tolist(), samples.u.tolist(), samples.velocity.tolist()
    for k in range(N):
        stamp = stamps[k]
        for ns, pipe in pipes.items():
            for _, out_k in pipe.feed(stamp, us[k], vels[k]):
                if out_k is None:
                    continue
                probs = out_k.probabilities if ns in probabilities else None
                events.append(('estimate', (ns, out_k.stamp_ns, out_k.result, probs)))
                last_stamp = max(last_stamp, out_k.stamp_ns)
        if diag_every and ((k + 1) % diag_every == 0 or k == N - 1) and last_stamp:
            events.append(('diagnostics', (last_stamp, [p.counters() for p in pipes.values()])))
        if progress is not None and (k % 200 == 0 or k == N - 1):
            progress(k + 1, N)
    sm = {ns: p.trace.smoothed() for ns, p in pipes.items()} if smooth else {}
    row = dict.fromkeys(spaces, 0)
    with BagWriter(out, overwrite=overwrite, custom_data=custom) as bag:
        _add_estimate_topics(bag, spaces, bool(diag_every), probabilities=probabilities,
                             smoothed=spaces if smooth else ())
        tnames = {ns: _estimate_topics(ns, probabilities=ns in probabilities, smoothed=smooth)
                  for ns in spaces}
        for kind, value in events:
            if kind == 'diagnostics':
                stamp, counters = value
                bag.write(diag_topic, stamp, diagnostic_array(
                    stamp, [diagnostic_status(ns, c, samples.joint) for ns, c in zip(spaces, counters)]))
                continue
            ns, stamp, r, probs = value
            t = tnames[ns]
            bag.write(t[topics.EST_STATE], stamp, joint_state(stamp, names, position=r.x))
            bag.write(t[topics.EST_COVARIANCE], stamp, covariance_array(r.P))
            bag.write(t[topics.EST_ZONE], stamp, uint8(r.zone))
            bag.write(t[topics.EST_BACKLASH], stamp, float64(r.v))
            bag.write(t[EST_INNOVATION], stamp, joint_state(
                stamp, INNOVATION_NAMES, position=[r.innovation, r.innovation_var]))
            if probs is not None:
                bag.write(t[topics.EST_ZONE_PROBABILITIES], stamp, zone_probabilities_array(probs))
            if smooth:
                s_, i = sm[ns], row[ns]
                bag.write(t[_SMOOTHED_STATE], stamp, joint_state(stamp, names, position=s_.x[i]))
                bag.write(t[_SMOOTHED_COVARIANCE], stamp, covariance_array(s_.P[i]))
                bag.write(t[_SMOOTHED_BACKLASH], stamp, float64(s_.v[i]))
            row[ns] += 1
        counts = dict(bag.counts)
    return EstimateSummary(Path(out), samples, spaces, counts, pipes)


def _with_probabilities(pipes: Mapping[str, EstimationPipeline]) -> set[str]:
    """The namespaces whose estimator gives zone probabilities (imm, pf): the live node's test."""
    return {ns for ns, p in pipes.items() if p.has_probabilities}


# =========================================================================== evaluation


def chi2_quantile(p: float, dof: int) -> float:
    """Quantile of χ²_dof: exact for dof = 1, Wilson–Hilferty otherwise.

    χ²₁(p) = Φ⁻¹((1 + p)/2)²;  χ²_k(p) ≈ k (1 − 2/(9k) + z_p √(2/(9k)))³.
    """
    if dof < 1:
        msg = f'dof: expected an integer ≥ 1, found {dof}'
        raise ValueError(msg)
    nd = statistics.NormalDist()
    if dof == 1:
        return nd.inv_cdf((1.0 + p) / 2.0) ** 2
    z = nd.inv_cdf(p)
    c = 2.0 / (9.0 * dof)
    return dof * max(1.0 - c + z * math.sqrt(c), 0.0) ** 3


def innovation_stats(nu: np.ndarray, S: np.ndarray) -> dict[str, Any]:
    """NIS ν²/S over the samples with a measurement: its mean with the 95% band of the mean
    of N χ²₁ values, [χ²_N(0.025)/N, χ²_N(0.975)/N], and the share of samples whose NIS
    lies in the χ²₁ 95% band [χ²₁(0.025), χ²₁(0.975)] (0.95 for a consistent filter)."""
    ok = np.isfinite(nu) & np.isfinite(S) & (S > 0)
    n = int(np.sum(ok))
    if n == 0:
        return {'samples': 0}
    nis = nu[ok] ** 2 / S[ok]
    lo1, hi1 = chi2_quantile(0.025, 1), chi2_quantile(0.975, 1)
    z = nu[ok] / np.sqrt(S[ok])
    lag1 = float(np.corrcoef(z[:-1], z[1:])[0, 1]) if n > 2 and np.std(z) > 0 else math.nan
    return {
        'samples': n,
        'mean_innovation': float(np.mean(nu[ok])),
        'std_innovation': float(np.std(nu[ok])),
        'mean_nis': float(np.mean(nis)),
        'mean_nis_band': [chi2_quantile(0.025, n) / n, chi2_quantile(0.975, n) / n],
        'nis_band': [lo1, hi1],
        'share_in_band': float(np.mean((nis >= lo1) & (nis <= hi1))),
        'lag1_autocorrelation': lag1,
    }


#: the confidence above which :func:`zone_probability_stats` checks the calibration
CALIBRATION_LEVEL = 0.9


def zone_probability_stats(p: np.ndarray, true_zone: np.ndarray, *,
                           level: float = CALIBRATION_LEVEL) -> dict[str, Any]:
    """How well zone probabilities (N, 3) match the true zones (N,) (1, 2, 3).

    ``confident_share``: the share of samples where max p ≥ ``level``; ``calibration``:
    among those, the share where that zone is the true one (≥ ``level`` for calibrated
    probabilities); ``zone_agreement``: the share where the most probable zone is the true
    one; ``mean_p_true``: the mean probability given to the true zone; ``brier``: the mean
    of Σ_i (p_i − [zone = i])².  Rows with a NaN are left out.
    """
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    tz = np.asarray(true_zone).reshape(-1)
    ok = np.isfinite(p).all(axis=1) & np.isin(tz, ZONES)
    p, tz = p[ok], tz[ok].astype(np.intp)
    n = int(tz.size)
    if n == 0:
        return {'samples': 0, 'level': level}
    best = p.argmax(axis=1) + 1
    sure = p.max(axis=1) >= level
    onehot = np.zeros_like(p)
    onehot[np.arange(n), tz - 1] = 1.0
    return {
        'samples': n,
        'level': level,
        'confident_share': float(np.mean(sure)),
        'calibration': float(np.mean(best[sure] == tz[sure])) if np.any(sure) else math.nan,
        'zone_agreement': float(np.mean(best == tz)),
        'mean_p_true': float(np.mean(p[np.arange(n), tz - 1])),
        'brier': float(np.mean(np.sum((p - onehot) ** 2, axis=1))),
    }


def dwell_times(zone: np.ndarray, period_s: float) -> dict[str, dict[str, float]]:
    """Per zone: the number of stays, their mean and longest duration (s)."""
    out: dict[str, dict[str, float]] = {}
    if zone.size == 0:
        return out
    change = np.flatnonzero(np.diff(zone)) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [zone.size]]))
    values = zone[starts]
    for z in ZONES:
        sel = lengths[values == z]
        out[str(z)] = {
            'stays': int(sel.size),
            'mean_s': float(np.mean(sel) * period_s) if sel.size else 0.0,
            'max_s': float(np.max(sel) * period_s) if sel.size else 0.0,
            'share': float(np.sum(sel) / zone.size),
        }
    return out


def _rmse(err: np.ndarray) -> list[float]:
    if err.shape[0] == 0:
        return [math.nan] * err.shape[1]
    return np.sqrt(np.mean(err ** 2, axis=0)).tolist()


def accuracy(est: EstimateSeries, truth: TruthSeries, *, burn_in: int, n1: int,
             period_s: float) -> dict[str, Any]:
    """Errors of one estimator against the truth on the common stamps after ``burn_in``."""
    first = truth.stamp_ns[min(burn_in, truth.stamp_ns.size - 1)] if truth.stamp_ns.size else 0
    common, ie, it = np.intersect1d(est.stamp_ns, truth.stamp_ns, return_indices=True)
    keep = common >= first
    ie, it = ie[keep], it[keep]
    if ie.size == 0:
        msg = 'no estimate shares a stamp with the truth after the burn-in'
        raise BagError(msg)
    err = est.x[ie] - truth.x[it]
    rmse = _rmse(err)
    tz = truth.zone[it]
    res: dict[str, Any] = {
        'samples': int(ie.size),
        'rmse': rmse,
        'max_abs_error': np.max(np.abs(err), axis=0).tolist(),
        'l2_rms': float(np.sqrt(np.mean(np.asarray(rmse[n1:]) ** 2))),
        'rmse_by_zone': {str(z): {'samples': int(np.sum(tz == z)),
                                  'rmse': _rmse(err[tz == z])} for z in ZONES},
    }
    if est.v is not None and np.any(np.isfinite(truth.v[it])):
        ev = est.v[ie] - truth.v[it]
        ev = ev[np.isfinite(ev)]
        res['backlash_output'] = {'rmse': float(np.sqrt(np.mean(ev ** 2))) if ev.size else math.nan,
                                  'max_abs_error': float(np.max(np.abs(ev))) if ev.size else math.nan}
    if est.zone_probabilities is not None:
        res['zone_probabilities'] = zone_probability_stats(est.zone_probabilities[ie], tz)
    if est.zone is not None and np.any(est.zone[ie] > 0):
        ez = est.zone[ie]
        conf = [[int(np.sum((tz == a) & (ez == b))) for b in ZONES] for a in ZONES]
        res['zone_confusion'] = conf
        res['zone_agreement'] = float(np.mean(tz == ez))
        res['dwell_estimated'] = dwell_times(ez, period_s)
    return res


def oracle_l2_rms(truth_bag: str | Path, truth: TruthSeries, model: SandwichModel,
                  cfg: FilterConfig, *, burn_in: int, joint: str | None = None) -> float | None:
    """L2-state RMS of the oracle KF (told the true zones) on the truth bag's samples.

    DESIGN §2's reference: ``ratio`` = an estimator's L2 RMS over this.  ``None`` when the
    bag's samples are not a clean sequence matching the truth one to one.
    """
    try:
        js = read_joint_states(truth_bag, joint=joint)
    except BagError:
        return None
    if js.malformed or len(js) != truth.stamp_ns.size or not np.array_equal(js.stamp_ns, truth.stamp_ns):
        return None
    if np.any(truth.zone == 0) or not np.all(np.isfinite(truth.v)):
        return None
    est = make_estimator('oracle', model, cfg)
    # a block at a time (run() goes on from the state, bit for bit as one run): memory is
    # a block's estimates and covariances, not the bag's
    y = js.velocity * model.velocity_scale
    total = np.zeros(model.n)
    count = 0
    for a in range(0, len(js), ORACLE_BLOCK):
        b = min(len(js), a + ORACLE_BLOCK)
        res = est.run(js.u[a:b], y[a:b], truth=(truth.zone[a:b], truth.v[a:b],
                                                truth.v[a - 1] if a else 0.0))
        lo = max(a, burn_in)
        if lo < b:
            total += np.sum((res.x[lo - a:] - truth.x[lo:b]) ** 2, axis=0)
            count += b - lo
    rmse = np.sqrt(total / count) if count else np.full(model.n, math.nan)
    return float(np.sqrt(np.mean(rmse[model.n1:] ** 2)))


#: samples per block of :func:`oracle_l2_rms`'s run
ORACLE_BLOCK = 1024


def _json_config(text: str | None) -> FilterConfig:
    if not text:
        return FilterConfig()
    try:
        data = json.loads(text)
    except ValueError:
        return FilterConfig()
    return FilterConfig(**{k: data.get(k) for k in ('Q', 'R', 'x0', 'P0')})


def evaluate_bag(estimate: str | Path, truth: str | Path | None = None, *, burn_in: int = 200,
                 oracle: bool = True, model: SandwichModel | None = None) -> dict[str, Any]:
    """Innovation statistics per estimator; with a truth bag also the accuracy figures.

    ``model`` (default: the one in the estimate bag's metadata, else the truth bag's) gives
    the sample time, which states are L2's, and the oracle.  Returns a JSON-ready mapping
    ``{'estimate', 'truth', 'burn_in', 'estimators': {ns: …}, …}``.
    """
    estimate = Path(estimate)
    info = bag_info(estimate)
    series = read_estimates(estimate, covariance=False)
    if model is None:
        model = info.model()
    if model is None and truth is not None:
        model = bag_info(truth).model()
    period_s = model.sample_time if model is not None else _median_period(series)
    result: dict[str, Any] = {'estimate': str(estimate), 'truth': None if truth is None else str(truth),
                              'burn_in': burn_in, 'sample_time': period_s, 'estimators': {}}
    tr: TruthSeries | None = None
    if truth is not None:
        tr = read_truth(truth)
        result['states'] = tr.names
        result['dwell_true'] = dwell_times(tr.zone[burn_in:], period_s)
        n1 = model.n1 if model is not None else len(tr.names) // 2
        result['n1'] = n1
        if oracle and model is not None:
            result['oracle_l2_rms'] = oracle_l2_rms(truth, tr, model,
                                                    _json_config(info.custom.get(META_CONFIG)),
                                                    burn_in=burn_in)
    for ns, est in series.items():
        entry: dict[str, Any] = {'filter': est.filter, 'estimates': len(est)}
        if est.smoothed_from is not None:
            entry['smoothed_from'] = est.smoothed_from
        if est.innovation is not None and est.innovation_var is not None:
            entry['innovation'] = innovation_stats(est.innovation[burn_in:],
                                                   est.innovation_var[burn_in:])
        if tr is not None:
            if est.names != tr.names:
                msg = (f'{estimate}: the states of /{ns}/state ({", ".join(est.names)}) differ '
                       f"from the truth's ({', '.join(tr.names)})")
                raise BagError(msg)
            acc = accuracy(est, tr, burn_in=burn_in, n1=result['n1'], period_s=period_s)
            oracle_rms = result.get('oracle_l2_rms')
            if oracle_rms:
                acc['ratio'] = acc['l2_rms'] / oracle_rms
            entry['accuracy'] = acc
        result['estimators'][ns] = entry
    if tr is not None:
        for entry in result['estimators'].values():
            online = result['estimators'].get(entry.get('smoothed_from'))
            if online is not None and online['accuracy']['l2_rms'] > 0:
                # the smoothed L2 RMS over its online filter's (below 1: the smoother helps)
                entry['accuracy']['l2_rms_over_online'] = (entry['accuracy']['l2_rms']
                                                           / online['accuracy']['l2_rms'])
    return result


def _median_period(series: Mapping[str, EstimateSeries]) -> float:
    for est in series.values():
        if len(est) > 1:
            return float(np.median(np.diff(est.stamp_ns))) * 1e-9
    return math.nan
