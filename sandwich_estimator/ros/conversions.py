"""Build and parse the messages of the ROS interface (DESIGN §5).

Builders take plain numbers and arrays and return messages; parsers take messages and
return plain values, or a short *reason* string when a message cannot be used. Parsers
never raise: a malformed message from the network is counted and skipped, not a crash.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, UInt8

from ..topics import COVARIANCE_DIMS

NS_PER_S = 1_000_000_000
_INT32_MAX = 2**31 - 1

#: why a JointState sample is not used (see :func:`parse_joint_state`)
OTHER_JOINT = 'other_joint'     #: the message does not name our joint (normal on a shared topic)
NO_VELOCITY = 'no_velocity'     #: the joint is named but has no velocity entry
NO_EFFORT = 'no_effort'         #: the joint is named but has no effort entry
MALFORMED = 'malformed'         #: anything else that makes the message unreadable
PARSE_REASONS = (OTHER_JOINT, NO_VELOCITY, NO_EFFORT, MALFORMED)

#: the Float64MultiArray layout of ``~/zone_probabilities``: one dim, (p(up), p(memory), p(down))
ZONE_PROBABILITIES_DIM = 'zone'
ZONE_PROBABILITIES_SIZE = 3

#: DiagnosticStatus levels, as ints (the message field is a single byte)
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR, LEVEL_STALE = 0, 1, 2, 3
LEVEL_NAMES = {LEVEL_OK: 'OK', LEVEL_WARN: 'WARN', LEVEL_ERROR: 'ERROR', LEVEL_STALE: 'STALE'}


class JointSample(NamedTuple):
    """One sample of our joint: the input and the measurement, as received."""

    stamp_ns: int       #: header.stamp in ns
    effort: float       #: u, drive voltage [V]
    velocity: float     #: y in m/s (JointState units; the pipeline scales to model units)


class StateEstimate(NamedTuple):
    """A parsed state message (``~/state`` or ``truth/state``)."""

    stamp_ns: int
    names: list[str]
    x: np.ndarray


# --------------------------------------------------------------------------- time stamps


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time → integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (≥ 0, within int32 seconds) → builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), NS_PER_S)
    if not 0 <= sec <= _INT32_MAX:
        msg = f'stamp: expected 0 … {_INT32_MAX} s, found {ns} ns'
        raise ValueError(msg)
    return Time(sec=sec, nanosec=nanosec)


# --------------------------------------------------------------------------- joint_states


def joint_sample_msg(stamp_ns: int, joint: str, u: float, velocity: float) -> JointState:
    """``joint_states``: ``name=[joint]``, ``velocity=[y m/s]``, ``effort=[u V]``."""
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.name = [joint]
    msg.velocity = [float(velocity)]
    msg.effort = [float(u)]
    return msg


def parse_joint_state(msg: Any, joint: str) -> JointSample | str:
    """Our joint's sample from a JointState, or the reason (one of :data:`PARSE_REASONS`).

    The joint is picked by name (the first entry of that name); ``velocity`` and ``effort``
    must have an entry at its index. Non-finite numbers are passed on: the pipeline counts
    them (``bad_velocity``, ``bad_voltage``) and still runs a predict step.
    """
    try:
        names = list(msg.name)
        if joint not in names:
            return OTHER_JOINT
        i = names.index(joint)
        if len(msg.velocity) <= i:
            return NO_VELOCITY
        if len(msg.effort) <= i:
            return NO_EFFORT
        return JointSample(stamp_to_ns(msg.header.stamp), float(msg.effort[i]),
                           float(msg.velocity[i]))
    except (AttributeError, TypeError, ValueError, IndexError, OverflowError):
        return MALFORMED


# --------------------------------------------------------------------------- estimates


def state_msg(stamp_ns: int, names: Sequence[str], x: Iterable[float]) -> JointState:
    """``~/state`` / ``truth/state``: ``name`` = state names, ``position`` = x."""
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.name = list(names)
    msg.position = np.asarray(x, dtype=float).ravel().tolist()
    return msg


def parse_state(msg: Any) -> StateEstimate | str:
    """``(stamp_ns, names, x)`` from a state JointState, or a reason."""
    try:
        names = list(msg.name)
        x = np.array(msg.position, dtype=float)
        if x.shape != (len(names),):
            return MALFORMED
        return StateEstimate(stamp_to_ns(msg.header.stamp), names, x)
    except (AttributeError, TypeError, ValueError, OverflowError):
        return MALFORMED


def covariance_msg(P: np.ndarray) -> Float64MultiArray:
    """``~/covariance``: P row-major, layout dims ``rows`` (n, stride n²), ``cols`` (n, stride n)."""
    P = np.asarray(P, dtype=float)
    rows, cols = P.shape
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=COVARIANCE_DIMS[0], size=rows, stride=rows * cols),
        MultiArrayDimension(label=COVARIANCE_DIMS[1], size=cols, stride=cols),
    ]
    msg.layout.data_offset = 0
    msg.data = P.ravel().tolist()
    return msg


def parse_covariance(msg: Any) -> np.ndarray | str:
    """The n×n matrix of a ``~/covariance`` message, or a reason."""
    try:
        dims = list(msg.layout.dim)
        if len(dims) != 2 or tuple(d.label for d in dims) != COVARIANCE_DIMS:
            return MALFORMED
        rows, cols = int(dims[0].size), int(dims[1].size)
        offset = int(msg.layout.data_offset)
        data = np.array(msg.data, dtype=float)
        if data.shape[0] < offset + rows * cols:
            return MALFORMED
        return data[offset:offset + rows * cols].reshape(rows, cols)
    except (AttributeError, TypeError, ValueError, OverflowError):
        return MALFORMED


def zone_msg(zone: int) -> UInt8:
    """``~/zone`` / ``truth/zone``: 1 up, 2 memory, 3 down; 0 for a filter without zones (kf)."""
    zone = int(zone)
    if not 0 <= zone <= 3:
        msg = f'zone: expected 0 … 3, found {zone}'
        raise ValueError(msg)
    return UInt8(data=zone)


def float_msg(value: float) -> Float64:
    """``~/backlash_output`` / ``truth/backlash_output``."""
    return Float64(data=float(value))


def zone_probabilities_msg(p: Iterable[float]) -> Float64MultiArray:
    """``~/zone_probabilities``: (p(up), p(memory), p(down)), layout dim ``zone`` (size 3)."""
    data = np.asarray(p, dtype=float).ravel()
    if data.shape != (ZONE_PROBABILITIES_SIZE,):
        msg = f'zone probabilities: expected {ZONE_PROBABILITIES_SIZE} values, found {data.size}'
        raise ValueError(msg)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=ZONE_PROBABILITIES_DIM,
                                          size=ZONE_PROBABILITIES_SIZE,
                                          stride=ZONE_PROBABILITIES_SIZE)]
    msg.layout.data_offset = 0
    msg.data = data.tolist()
    return msg


def parse_zone_probabilities(msg: Any) -> np.ndarray | str:
    """The 3 probabilities (up, memory, down) of a ``~/zone_probabilities`` message, or a reason."""
    try:
        dims = list(msg.layout.dim)
        if len(dims) != 1 or dims[0].label != ZONE_PROBABILITIES_DIM or (
                int(dims[0].size) != ZONE_PROBABILITIES_SIZE):
            return MALFORMED
        offset = int(msg.layout.data_offset)
        data = np.array(msg.data, dtype=float)
        if data.shape[0] < offset + ZONE_PROBABILITIES_SIZE:
            return MALFORMED
        return data[offset:offset + ZONE_PROBABILITIES_SIZE]
    except (AttributeError, TypeError, ValueError, OverflowError):
        return MALFORMED


class EstimateMessages:
    """The estimator's output messages, built once and refilled for every sample.

    rclpy serialises a message inside ``publish``, so one object per topic serves every
    sample; refilling it costs a few attribute stores instead of building a JointState, a
    Header, a Time, a Float64MultiArray and its layout per sample. What :meth:`fill` leaves
    in the messages equals what :func:`state_msg`, :func:`covariance_msg`, :func:`zone_msg`,
    :func:`float_msg` and :func:`zone_probabilities_msg` build (a test checks it).
    """

    def __init__(self, state_names: Sequence[str], *, zone_probabilities: bool = False) -> None:
        n = len(state_names)
        self.n = n
        self.state = state_msg(0, state_names, np.zeros(n))
        self._stamp = self.state.header.stamp
        self.covariance = covariance_msg(np.zeros((n, n)))
        self.zone = zone_msg(0)
        self.backlash_output = float_msg(0.0)
        self.zone_probabilities = (zone_probabilities_msg([0.0, 1.0, 0.0])
                                   if zone_probabilities else None)

    def fill(self, stamp_ns: int, x: np.ndarray, P: np.ndarray, zone: int, v: float,
             probabilities: np.ndarray | None = None) -> None:
        """Put one estimate into the messages (x̂ (n,), P (n, n), zone 0 … 3, v̂, π (3,))."""
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        if not 0 <= sec <= _INT32_MAX:
            msg = f'stamp: expected 0 … {_INT32_MAX} s, found {stamp_ns} ns'
            raise ValueError(msg)
        self._stamp.sec = sec
        self._stamp.nanosec = nanosec
        self.state.position = array('d', np.asarray(x, dtype=float).ravel().tolist())
        P = np.asarray(P, dtype=float)
        if P.shape != (self.n, self.n):
            msg = f'covariance: expected shape ({self.n}, {self.n}), found {P.shape}'
            raise ValueError(msg)
        self.covariance.data = array('d', P.ravel().tolist())
        zone = int(zone)
        if not 0 <= zone <= 3:
            msg = f'zone: expected 0 … 3, found {zone}'
            raise ValueError(msg)
        self.zone.data = zone
        self.backlash_output.data = float(v)
        if self.zone_probabilities is not None and probabilities is not None:
            self.zone_probabilities.data = array(
                'd', np.asarray(probabilities, dtype=float).ravel().tolist())


# --------------------------------------------------------------------------- diagnostics


def _format_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.6g}'
    return str(value)


def diagnostic_status(name: str, level: int, message: str, hardware_id: str,
                      values: Mapping[str, Any]) -> DiagnosticStatus:
    """One DiagnosticStatus; ``values`` become key-value pairs (floats to 6 digits)."""
    if level not in LEVEL_NAMES:
        msg = f'level: expected one of {sorted(LEVEL_NAMES)}, found {level!r}'
        raise ValueError(msg)
    status = DiagnosticStatus()
    status.level = bytes([level])
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items()]
    return status


def diagnostic_array(stamp_ns: int, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.status = list(statuses)
    return msg


def status_level(status: Any) -> int:
    """The level of a DiagnosticStatus as an int (the field is a byte)."""
    level = status.level
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def status_values(status: Any) -> dict[str, str]:
    """The key-value pairs of a DiagnosticStatus as a dict."""
    return {kv.key: kv.value for kv in status.values}
