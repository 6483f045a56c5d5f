"""Message building and parsing (no DDS: messages only, so no network namespace needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from sandwich_estimator.ros import conversions as conv

NS_MAX = (2**31 - 1) * conv.NS_PER_S + conv.NS_PER_S - 1
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
any_float = st.floats(width=64)


@given(st.integers(min_value=0, max_value=NS_MAX))
def test_stamp_round_trip(ns: int) -> None:
    stamp = conv.ns_to_stamp(ns)
    assert 0 <= stamp.nanosec < conv.NS_PER_S
    assert conv.stamp_to_ns(stamp) == ns


@pytest.mark.parametrize('ns', [-1, NS_MAX + 1])
def test_stamp_out_of_range_is_refused(ns: int) -> None:
    with pytest.raises(ValueError, match='stamp: expected'):
        conv.ns_to_stamp(ns)


@given(st.integers(min_value=1, max_value=NS_MAX), any_float, any_float)
def test_joint_sample_round_trip_is_bit_exact(ns: int, u: float, vel: float) -> None:
    msg = conv.joint_sample_msg(ns, 'x_axis', u, vel)
    assert list(msg.name) == ['x_axis']
    sample = conv.parse_joint_state(msg, 'x_axis')
    assert isinstance(sample, conv.JointSample)
    assert sample.stamp_ns == ns
    for got, want in ((sample.effort, u), (sample.velocity, vel)):
        assert (math.isnan(got) and math.isnan(want)) or got == want


def test_joint_is_picked_by_name_among_several() -> None:
    msg = JointState(name=['y_axis', 'x_axis', 'z_axis'], velocity=[1.0, 2.0, 3.0],
                     effort=[10.0, 20.0, 30.0])
    msg.header.stamp = conv.ns_to_stamp(5)
    assert conv.parse_joint_state(msg, 'x_axis') == conv.JointSample(5, 20.0, 2.0)
    assert conv.parse_joint_state(msg, 'z_axis') == conv.JointSample(5, 30.0, 3.0)


@pytest.mark.parametrize('names, velocity, effort, reason', [
    (['y_axis'], [1.0], [1.0], conv.OTHER_JOINT),
    ([], [], [], conv.OTHER_JOINT),
    (['y_axis', 'x_axis'], [1.0], [1.0, 2.0], conv.NO_VELOCITY),
    (['x_axis'], [1.0], [], conv.NO_EFFORT),
])
def test_unusable_joint_states_give_a_reason(names: list[str], velocity: list[float],
                                             effort: list[float], reason: str) -> None:
    msg = JointState(name=names, velocity=velocity, effort=effort)
    assert conv.parse_joint_state(msg, 'x_axis') == reason


@pytest.mark.parametrize('msg', [None, object(), 42, 'x_axis', JointState])
def test_parsers_never_raise_on_garbage(msg: object) -> None:
    assert conv.parse_joint_state(msg, 'x_axis') == conv.MALFORMED
    assert conv.parse_state(msg) == conv.MALFORMED
    assert conv.parse_covariance(msg) == conv.MALFORMED
    assert conv.parse_zone_probabilities(msg) == conv.MALFORMED


@given(st.lists(st.sampled_from(['x_axis', 'y_axis', '', 'x']), max_size=4),
       st.lists(any_float, max_size=4), st.lists(any_float, max_size=4))
def test_parse_joint_state_is_total(names: list[str], velocity: list[float],
                                    effort: list[float]) -> None:
    msg = JointState(name=names, velocity=velocity, effort=effort)
    result = conv.parse_joint_state(msg, 'x_axis')
    if isinstance(result, str):
        assert result in conv.PARSE_REASONS
    else:
        i = names.index('x_axis')
        assert result.velocity == velocity[i] or math.isnan(velocity[i])


@given(st.integers(min_value=1, max_value=6).flatmap(
    lambda n: st.lists(finite, min_size=n * n, max_size=n * n).map(
        lambda v: np.array(v).reshape(n, n))))
def test_covariance_round_trip(P: np.ndarray) -> None:
    msg = conv.covariance_msg(P)
    assert [d.label for d in msg.layout.dim] == ['rows', 'cols']
    n = P.shape[0]
    assert [(d.size, d.stride) for d in msg.layout.dim] == [(n, n * n), (n, n)]
    assert np.array_equal(conv.parse_covariance(msg), P)


def test_covariance_with_a_wrong_layout_is_refused() -> None:
    msg = conv.covariance_msg(np.eye(3))
    msg.layout.dim[0].label = 'height'
    assert conv.parse_covariance(msg) == conv.MALFORMED
    short = Float64MultiArray(data=[1.0, 2.0])
    short.layout.dim = [MultiArrayDimension(label='rows', size=2, stride=4),
                        MultiArrayDimension(label='cols', size=2, stride=2)]
    assert conv.parse_covariance(short) == conv.MALFORMED


def test_state_round_trip_and_shape_check() -> None:
    x = np.array([0.1, -0.2, 0.3, 4.0])
    msg = conv.state_msg(123, ['x11', 'x12', 'x21', 'x22'], x)
    parsed = conv.parse_state(msg)
    assert isinstance(parsed, conv.StateEstimate)
    assert parsed.stamp_ns == 123 and parsed.names == ['x11', 'x12', 'x21', 'x22']
    assert np.array_equal(parsed.x, x)
    msg.position = [1.0]
    assert conv.parse_state(msg) == conv.MALFORMED


@pytest.mark.parametrize('zone', [0, 1, 2, 3])
def test_zone_message(zone: int) -> None:
    assert conv.zone_msg(zone).data == zone


@pytest.mark.parametrize('zone', [-1, 4, 255])
def test_zone_out_of_range_is_refused(zone: int) -> None:
    with pytest.raises(ValueError, match='zone: expected 0'):
        conv.zone_msg(zone)


@given(st.lists(st.floats(min_value=0.0, max_value=1.0), min_size=3, max_size=3))
def test_zone_probabilities_round_trip(p: list[float]) -> None:
    msg = conv.zone_probabilities_msg(p)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [('zone', 3, 3)]
    assert msg.layout.data_offset == 0
    assert np.array_equal(conv.parse_zone_probabilities(msg), np.array(p))


def test_zone_probabilities_with_a_wrong_size_or_layout_are_refused() -> None:
    with pytest.raises(ValueError, match='zone probabilities: expected 3 values, found 2'):
        conv.zone_probabilities_msg([0.5, 0.5])
    msg = conv.zone_probabilities_msg([0.2, 0.3, 0.5])
    msg.layout.dim[0].label = 'rows'
    assert conv.parse_zone_probabilities(msg) == conv.MALFORMED
    assert conv.parse_zone_probabilities(conv.covariance_msg(np.eye(3))) == conv.MALFORMED


@given(st.integers(min_value=0, max_value=NS_MAX), st.integers(min_value=1, max_value=5),
       st.integers(min_value=0, max_value=3), finite, st.data())
def test_reused_estimate_messages_equal_freshly_built_ones(
        ns: int, n: int, zone: int, v: float, data: st.DataObject) -> None:
    """EstimateMessages.fill, twice on the same objects, leaves what the builders build."""
    names = [f'x{i}' for i in range(n)]
    vectors = st.lists(finite, min_size=n, max_size=n).map(np.array)
    msgs = conv.EstimateMessages(names, zone_probabilities=True)
    msgs.fill(1, np.ones(n), np.eye(n), 2, 0.5, np.array([0.1, 0.2, 0.7]))    # then reused
    x = data.draw(vectors)
    P = data.draw(st.lists(finite, min_size=n * n, max_size=n * n).map(
        lambda a: np.array(a).reshape(n, n)))
    probs = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3)))
    msgs.fill(ns, x, P, zone, v, probs)
    assert msgs.state == conv.state_msg(ns, names, x)
    assert msgs.covariance == conv.covariance_msg(P)
    assert msgs.zone == conv.zone_msg(zone)
    assert msgs.backlash_output == conv.float_msg(v)
    assert msgs.zone_probabilities == conv.zone_probabilities_msg(probs)


def test_estimate_messages_refuse_what_the_builders_refuse() -> None:
    msgs = conv.EstimateMessages(['a', 'b'])
    assert msgs.zone_probabilities is None
    with pytest.raises(ValueError, match='stamp: expected'):
        msgs.fill(-1, np.zeros(2), np.eye(2), 1, 0.0)
    with pytest.raises(ValueError, match='zone: expected 0'):
        msgs.fill(1, np.zeros(2), np.eye(2), 4, 0.0)
    with pytest.raises(ValueError, match=r'covariance: expected shape \(2, 2\)'):
        msgs.fill(1, np.zeros(2), np.eye(3), 1, 0.0)


def test_diagnostics_build_and_parse() -> None:
    status = conv.diagnostic_status('/estimator: state estimate', conv.LEVEL_WARN, 'gap',
                                    'x_axis', {'samples': 3, 'mean NIS': 1.234567891,
                                               'nan': math.nan, 'ok': True, 'zone': '-'})
    array = conv.diagnostic_array(7, [status])
    assert conv.stamp_to_ns(array.header.stamp) == 7
    got = array.status[0]
    assert conv.status_level(got) == conv.LEVEL_WARN and got.hardware_id == 'x_axis'
    assert conv.status_values(got) == {'samples': '3', 'mean NIS': '1.23457', 'nan': 'nan',
                                       'ok': 'true', 'zone': '-'}
    assert conv.LEVEL_NAMES == {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}
    with pytest.raises(ValueError, match='level: expected'):
        conv.diagnostic_status('x', 7, '', '', {})
