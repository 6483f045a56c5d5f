"""rosbag2 (MCAP) reading and writing for the sandwich topics, with ``rosbags`` (no rclpy).

What lives here, each a plain function the command line (:mod:`.cli_bags`) only calls:

- messages: the DESIGN §5 types built and parsed with the rosbags Jazzy typestore;
- reading: ``joint_states`` into numpy arrays (the joint picked by name, malformed
  messages counted with a reason), the ``truth/*`` topics, an estimator's topics;
- writing: :class:`BagWriter`, a rosbag2 directory (storage ``mcap``, zstd-compressed
  chunks, metadata version 9 as Jazzy writes it) built in a temporary sibling directory
  and renamed into place only when complete;
- experiments: the shipped bags (:data:`SCENARIOS`), made from :func:`plant.simulate`;
- offline estimation: :func:`estimate_bag` feeds every ``joint_states`` sample to
  :meth:`pipeline.EstimationPipeline.process` as the live estimator node does;
- evaluation: accuracy against truth and innovation statistics (:func:`evaluate_bag`).

Innovation topic.  Besides DESIGN §5's ``~/state``, ``~/covariance``, ``~/zone`` and
``~/backlash_output``, an estimate bag carries ``~/innovation`` (sensor_msgs/JointState,
``name = [innovation, innovation_variance]``, ``position = [ν_k, S_k]`` with
ν_k = y_k − C x̂[k|k−1] and S_k = C P[k|k−1] Cᵀ + R, stamped like the input), which is
what ``sandwich evaluate`` needs for the NIS ν²/S without the input bag or the model.
Topics without a header (covariance, zone, backlash output) are tied to the state of the
same sample by their log time: equal in bags written here, nearest in recorded live runs.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import struct
import tempfile
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from . import topics
from .errors import BagError, SandwichError
from .filters import FilterConfig, make_estimator
from .model import ZONES, SandwichModel, excitation_input, load_model, model_from_dict
from .pipeline import EstimationPipeline, PipelineConfig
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


# =========================================================================== messages


def _stamp(stamp_ns: int) -> Any:
    t = typestore().types['builtin_interfaces/msg/Time']
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return t(sec=sec, nanosec=nsec)


def _header(stamp_ns: int, frame_id: str = '') -> Any:
    return typestore().types['std_msgs/msg/Header'](stamp=_stamp(stamp_ns), frame_id=frame_id)


def stamp_ns_of(msg: Any) -> int:
    """``header.stamp`` in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def serialize(msg: Any) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    return typestore().deserialize_cdr(data, msgtype)


def joint_state(stamp_ns: int, names: Sequence[str], *, position: ArrayLike = (),
                velocity: ArrayLike = (), effort: ArrayLike = ()) -> bytes:
    """A serialised sensor_msgs/JointState."""
    cls = typestore().types[JOINT_STATE]
    return serialize(cls(
        header=_header(stamp_ns), name=list(names),
        position=np.asarray(position, dtype=np.float64).reshape(-1),
        velocity=np.asarray(velocity, dtype=np.float64).reshape(-1),
        effort=np.asarray(effort, dtype=np.float64).reshape(-1)))


def uint8(value: int) -> bytes:
    return serialize(typestore().types[UINT8](data=int(value)))


def float64(value: float) -> bytes:
    return serialize(typestore().types[FLOAT64](data=float(value)))


def covariance_array(P: np.ndarray) -> bytes:
    """std_msgs/Float64MultiArray of P, row-major, dims labelled ``rows``, ``cols``."""
    types = typestore().types
    dim = types['std_msgs/msg/MultiArrayDimension']
    n_rows, n_cols = P.shape
    layout = types['std_msgs/msg/MultiArrayLayout'](
        dim=[dim(label=topics.COVARIANCE_DIMS[0], size=n_rows, stride=n_rows * n_cols),
             dim(label=topics.COVARIANCE_DIMS[1], size=n_cols, stride=n_cols)],
        data_offset=0)
    return serialize(types[FLOAT64_ARRAY](
        layout=layout, data=np.ascontiguousarray(P, dtype=np.float64).reshape(-1)))


def diagnostic_array(stamp_ns: int, statuses: Sequence[tuple[int, str, str, str, Mapping[str, str]]]
                     ) -> bytes:
    """diagnostic_msgs/DiagnosticArray of ``(level, name, message, hardware_id, values)``."""
    types = typestore().types
    status = types['diagnostic_msgs/msg/DiagnosticStatus']
    kv = types['diagnostic_msgs/msg/KeyValue']
    return serialize(types[DIAGNOSTIC_ARRAY](header=_header(stamp_ns), status=[
        status(level=int(level), name=name, message=message, hardware_id=hw,
               values=[kv(key=str(k), value=str(v)) for k, v in values.items()])
        for level, name, message, hw, values in statuses]))


def clock(stamp_ns: int) -> bytes:
    return serialize(typestore().types[CLOCK](clock=_stamp(stamp_ns)))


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


def _check_path(path: Path) -> None:
    if not path.exists():
        msg = f'{path}: no such bag'
        raise BagError(msg)
    if path.is_dir() and not (path / 'metadata.yaml').is_file():
        msg = f'{path}: not a rosbag2 directory (no metadata.yaml)'
        raise BagError(msg)
    if not path.is_dir() and path.suffix != '.mcap':
        msg = f'{path}: not a rosbag2 directory or .mcap file'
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

    return (ReaderError, *_READ_ERRORS)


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


def iter_raw(path: str | Path, wanted: Iterable[str] | None = None
             ) -> Iterator[tuple[str, str, int, bytes]]:
    """``(topic, msgtype, log_time_ns, cdr bytes)`` in log-time order; errors are BagError."""
    path = Path(path)
    _check_path(path)
    from rosbags.rosbag2 import Reader

    names = None if wanted is None else set(wanted)
    try:
        with Reader(path) as reader:
            conns = [c for c in reader.connections if names is None or c.topic in names]
            if not conns:
                return
            for conn, log_ns, data in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, int(log_ns), bytes(data)
    except _reader_errors() as err:
        raise _open_error(path, err) from err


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
    name = find_joint_states_topic(info, topic)
    joint = joint or topics.DEFAULT_JOINT
    stamps: list[int] = []
    us: list[float] = []
    vels: list[float] = []
    logs: list[int] = []
    malformed: Counter[str] = Counter()
    names_seen: set[str] = set()
    total = 0
    for _, msgtype, log_ns, data in iter_raw(path, [name]):
        total += 1
        try:
            msg = deserialize(data, msgtype)
        except Exception:  # noqa: BLE001 - any decoding failure is one malformed message
            malformed['malformed'] += 1
            continue
        reading = joint_sample(msg, joint)
        if reading.reason is not None:
            malformed[reading.reason] += 1
            if reading.reason == 'other_joint' and len(names_seen) < 20:
                names_seen.update(str(n) for n in msg.name)
            continue
        stamps.append(reading.stamp_ns)
        us.append(reading.u)
        vels.append(reading.velocity)
        logs.append(log_ns)
    if not stamps:
        if total == 0:
            msg = f'{path}: topic {name} has no messages'
        elif malformed.get('other_joint') and set(malformed) <= {'other_joint', 'malformed'}:
            found = ', '.join(sorted(names_seen)) or 'none'
            msg = (f"{path}: no {name} message has joint '{joint}' (joints found: {found}); "
                   'choose one with --joint')
        else:
            why = ', '.join(f'{k} {v}' for k, v in sorted(malformed.items()))
            msg = f'{path}: none of the {total} messages on {name} is usable ({why})'
        raise BagError(msg)
    return JointSamples(name, joint, np.array(stamps, dtype=np.int64), np.array(us),
                        np.array(vels), np.array(logs, dtype=np.int64), total, dict(malformed))


def _attach(log_ns: np.ndarray, ref_log: np.ndarray) -> np.ndarray:
    """Index into ``ref_log`` (sorted) of the nearest log time, for each of ``log_ns``."""
    if ref_log.size == 0:
        return np.zeros(log_ns.shape, dtype=np.int64)
    j = np.clip(np.searchsorted(ref_log, log_ns), 1, max(ref_log.size - 1, 1))
    j = np.minimum(j, ref_log.size - 1)
    left = np.maximum(j - 1, 0)
    use_left = np.abs(log_ns - ref_log[left]) <= np.abs(ref_log[j] - log_ns)
    return np.where(use_left, left, j).astype(np.int64)


def _decode_all(path: Path, wanted: Iterable[str]) -> dict[str, list[tuple[int, Any]]]:
    """Deserialised messages per topic, ``(log_ns, msg)``; undecodable ones skipped."""
    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in wanted}
    for name, msgtype, log_ns, data in iter_raw(path, out):
        try:
            out[name].append((log_ns, deserialize(data, msgtype)))
        except Exception:  # noqa: BLE001, S112 - a damaged message is skipped
            continue
    return out


def _placement(logs: np.ndarray, ref_log: np.ndarray) -> np.ndarray:
    """Row of the reference samples for each message of a headerless topic.

    One message per reference sample (the publisher sends them together, and a topic keeps
    its order): by position in log-time order.  Otherwise by the nearest log time.
    """
    if logs.size == ref_log.size:
        return np.arange(logs.size)
    return _attach(logs, ref_log)


def _headerless(series: list[tuple[int, Any]], ref_log: np.ndarray, n: int,
                value: Callable[[Any], Any], fill: Any, dtype: Any) -> np.ndarray:
    """Values of a headerless topic placed on the reference samples (see :func:`_placement`)."""
    out = np.full(n, fill, dtype=dtype)
    if not series or n == 0:
        return out
    series = sorted(series, key=lambda r: r[0])
    idx = _placement(np.array([t for t, _ in series], dtype=np.int64), ref_log)
    for i, (_, msg) in zip(idx, series):
        out[i] = value(msg)
    return out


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
    data = _decode_all(path, [state_t, zone_t, v_t])
    states = sorted(((stamp_ns_of(m), log, m) for log, m in data[state_t]), key=lambda r: r[1])
    if not states:
        msg = f'{path}: topic {state_t} has no messages'
        raise BagError(msg)
    names = list(states[0][2].name)
    n = len(names)
    rows = [(s, log, np.asarray(m.position, dtype=float)) for s, log, m in states
            if len(m.position) == n]
    stamps = np.array([s for s, _, _ in rows], dtype=np.int64)
    ref_log = np.array([log for _, log, _ in rows], dtype=np.int64)
    x = np.array([p for _, _, p in rows]).reshape(len(rows), n)
    zone = _headerless(data[zone_t], ref_log, len(rows), lambda m: int(m.data), 0, np.int64)
    v = _headerless(data[v_t], ref_log, len(rows), lambda m: float(m.data), math.nan, float)
    order = np.argsort(stamps, kind='stable')
    return TruthSeries(stamps[order], names, x[order], zone[order], v[order])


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
    wanted = [f'/{ns}/{t}' for ns in spaces for t in (
        topics.EST_STATE, topics.EST_COVARIANCE, topics.EST_ZONE, topics.EST_BACKLASH,
        EST_INNOVATION) if covariance or t != topics.EST_COVARIANCE]
    data = _decode_all(path, [w for w in wanted if w in info.topics])
    out: dict[str, EstimateSeries] = {}
    for ns in spaces:
        def get(t: str, _ns: str = ns) -> list[tuple[int, Any]]:
            return data.get(f'/{_ns}/{t}', [])
        states = sorted(get(topics.EST_STATE), key=lambda r: r[0])
        if not states:
            continue
        names = list(states[0][1].name)
        n = len(names)
        states = [(log, m) for log, m in states if len(m.position) == n]
        stamps = np.array([stamp_ns_of(m) for _, m in states], dtype=np.int64)
        ref_log = np.array([log for log, _ in states], dtype=np.int64)
        x = np.array([np.asarray(m.position, dtype=float) for _, m in states]).reshape(-1, n)
        N = len(states)
        P = zone = v = nu = S = None
        if get(topics.EST_COVARIANCE):
            P = np.full((N, n, n), math.nan)
            good = sorted(((log, m) for log, m in get(topics.EST_COVARIANCE)
                           if len(m.data) >= int(m.layout.data_offset) + n * n),
                          key=lambda r: r[0])
            if good:
                idx = _placement(np.array([log for log, _ in good], dtype=np.int64), ref_log)
                for i, (_, m) in zip(idx, good):
                    off = int(m.layout.data_offset)   # row-major n×n from data_offset on
                    P[i] = np.asarray(m.data[off:off + n * n], dtype=float).reshape(n, n)
        if get(topics.EST_ZONE):
            zone = _headerless(get(topics.EST_ZONE), ref_log, N, lambda m: int(m.data), 0, np.int64)
        if get(topics.EST_BACKLASH):
            v = _headerless(get(topics.EST_BACKLASH), ref_log, N, lambda m: float(m.data),
                            math.nan, float)
        if get(EST_INNOVATION):
            nu = np.full(N, math.nan)
            S = np.full(N, math.nan)
            pos = {s: k for k, s in enumerate(stamps.tolist())}
            for _, m in get(EST_INNOVATION):
                k = pos.get(stamp_ns_of(m))
                if k is not None and len(m.position) >= 2:
                    nu[k], S[k] = float(m.position[0]), float(m.position[1])
        order = np.argsort(stamps, kind='stable')

        def take(a: np.ndarray | None, _o: np.ndarray = order) -> np.ndarray | None:
            return None if a is None else a[_o]
        out[ns] = EstimateSeries(ns, stamps[order], names, x[order], take(P), take(zone),
                                 take(v), take(nu), take(S), filters.get(ns))
    return out


# =========================================================================== writing


def _is_bag_dir(path: Path) -> bool:
    return path.is_dir() and ((path / 'metadata.yaml').is_file() or not any(path.iterdir()))


class BagWriter:
    """A rosbag2 directory (MCAP, metadata v9) written atomically.

    Everything goes to ``.<name>.XXXX.partial/<name>`` beside ``path`` and is renamed to
    ``path`` by :meth:`close` only when complete; an error or interrupt leaves nothing.
    ``overwrite`` replaces an existing bag directory (never any other directory).
    """

    def __init__(self, path: str | Path, *, overwrite: bool = False, compress: bool = True,
                 custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        self.compress = compress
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

        if self.path.exists() or self.path.is_symlink():
            if not self.overwrite:
                msg = f'{self.path}: already exists (remove it or choose another output)'
                raise BagError(msg)
            if not _is_bag_dir(self.path):
                msg = f'{self.path}: exists and is not a bag directory; not replacing it'
                raise BagError(msg)
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._tmp = Path(tempfile.mkdtemp(prefix=f'.{self.path.name}.', suffix='.partial',
                                              dir=parent))
            writer = Writer(self._tmp / self.path.name, version=BAG_VERSION,
                            storage_plugin=StoragePlugin.MCAP)
            if self.compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in self.custom_data.items():
                writer.set_custom_data(key, value)
            writer.open()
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
        self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())

    def write(self, topic: str, log_ns: int, data: bytes) -> None:
        assert self._writer is not None, 'BagWriter not open'
        self._writer.write(self._conns[topic], int(log_ns), data)
        self.counts[topic] += 1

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


def diagnostic_status(ns: str, pipe: EstimationPipeline, joint: str
                      ) -> tuple[int, str, str, str, dict[str, str]]:
    """A DiagnosticStatus tuple of one pipeline's counters (what ``/diagnostics`` carries)."""
    level = 0 if not pipe.skipped and not pipe.resets else 1
    message = 'ok' if level == 0 else f'{pipe.skipped} samples rejected, {pipe.resets} resets'
    values = {
        'filter': pipe.config.filter,
        'samples': str(pipe.samples),
        'steps': str(pipe.steps),
        'gaps': str(pipe.gaps),
        'lost': str(pipe.lost),
        'resets': str(pipe.resets),
        'rejected': str(pipe.skipped),
        **{f'rejected_{k}': str(v) for k, v in sorted(pipe.rejected.items())},
        'mean_nis': f'{pipe.mean_nis:.6g}',
    }
    return level, f'{ns}: estimator', message, joint, values


@dataclass(frozen=True)
class EstimateSummary:
    path: Path
    joint: JointSamples
    namespaces: dict[str, str]
    counts: dict[str, int]
    pipelines: dict[str, EstimationPipeline]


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
) -> EstimateSummary:
    """Run the estimators over a bag's joint_states and write an estimate bag.

    Each sample goes to :meth:`EstimationPipeline.process` ``(stamp, u, velocity)``, the
    call the live node makes; every returned estimate is written, stamped (header and log
    time) with its input's stamp, under ``/<ns>/state``, ``covariance``, ``zone``,
    ``backlash_output`` and ``innovation``; ``/diagnostics`` every ``diagnostics_period``
    seconds of bag time and after the last sample.
    """
    if not filters:
        msg = 'filter: expected at least one'
        raise BagError(msg)
    if len(set(filters)) != len(filters):
        msg = f'filter: given more than once ({", ".join(filters)})'
        raise BagError(msg)
    cfg = filter_config or FilterConfig()
    spaces = namespaces_for(filters)
    pipes = {ns: EstimationPipeline(model, PipelineConfig(filter=f, filter_config=cfg,
                                                          gap_factor=gap_factor, max_fill=max_fill))
             for ns, f in spaces.items()}
    samples = read_joint_states(source, joint=joint, topic=topic)
    custom = {
        META_KIND: 'estimate',
        META_MODEL: json.dumps(model.to_dict(), sort_keys=True),
        META_FILTERS: json.dumps(spaces, sort_keys=True),
        META_CONFIG: filter_config_to_json(cfg),
        META_SOURCE: Path(source).name,
    }
    names = model.state_names
    N = len(samples)
    diag_every = max(1, round(diagnostics_period / model.sample_time)) if diagnostics_period > 0 else 0
    diag_topic = topics.DIAGNOSTICS
    last_stamp = 0
    with BagWriter(out, overwrite=overwrite, custom_data=custom) as bag:
        tnames = {ns: {t: topics.estimator_topic(ns, t) for t in (
            topics.EST_STATE, topics.EST_COVARIANCE, topics.EST_ZONE, topics.EST_BACKLASH,
            EST_INNOVATION)} for ns in spaces}
        for ns in spaces:
            t = tnames[ns]
            bag.add_topic(t[topics.EST_STATE], JOINT_STATE)
            bag.add_topic(t[topics.EST_COVARIANCE], FLOAT64_ARRAY)
            bag.add_topic(t[topics.EST_ZONE], UINT8)
            bag.add_topic(t[topics.EST_BACKLASH], FLOAT64)
            bag.add_topic(t[EST_INNOVATION], JOINT_STATE)
        if diag_every:
            bag.add_topic(diag_topic, DIAGNOSTIC_ARRAY)
        stamps, us, vels = samples.stamp_ns.tolist(), samples.u.tolist(), samples.velocity.tolist()
        for k in range(N):
            stamp = stamps[k]
            for ns, pipe in pipes.items():
                out_k = pipe.process(stamp, us[k], vels[k])
                if out_k is None:
                    continue
                r = out_k.result
                t = tnames[ns]
                bag.write(t[topics.EST_STATE], stamp, joint_state(stamp, names, position=r.x))
                bag.write(t[topics.EST_COVARIANCE], stamp, covariance_array(r.P))
                bag.write(t[topics.EST_ZONE], stamp, uint8(r.zone))
                bag.write(t[topics.EST_BACKLASH], stamp, float64(r.v))
                bag.write(t[EST_INNOVATION], stamp, joint_state(
                    stamp, INNOVATION_NAMES, position=[r.innovation, r.innovation_var]))
                last_stamp = max(last_stamp, stamp)
            if diag_every and ((k + 1) % diag_every == 0 or k == N - 1) and last_stamp:
                bag.write(diag_topic, last_stamp, diagnostic_array(
                    last_stamp, [diagnostic_status(ns, p, samples.joint) for ns, p in pipes.items()]))
            if progress is not None and (k % 200 == 0 or k == N - 1):
                progress(k + 1, N)
        counts = dict(bag.counts)
    return EstimateSummary(Path(out), samples, spaces, counts, pipes)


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
    res = est.run(js.u, js.velocity * model.velocity_scale, truth=(truth.zone, truth.v))
    err = res.x[burn_in:] - truth.x[burn_in:]
    rmse = np.sqrt(np.mean(err ** 2, axis=0))
    return float(np.sqrt(np.mean(rmse[model.n1:] ** 2)))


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
    return result


def _median_period(series: Mapping[str, EstimateSeries]) -> float:
    for est in series.values():
        if len(est) > 1:
            return float(np.median(np.diff(est.stamp_ns))) * 1e-9
    return math.nan
