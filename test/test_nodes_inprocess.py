"""The simulator and estimator nodes on one executor of a private Context, stepped per sample."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, UInt8
from std_srvs.srv import Trigger

from sandwich_estimator.evaluation import l2_rms
from sandwich_estimator.filters import PRACTICAL
from sandwich_estimator.model import ZONES, excitation_input, load_model
from sandwich_estimator.pipeline import EstimationPipeline, PipelineConfig
from sandwich_estimator.plant import simulate
from sandwich_estimator.ros import conversions as conv
from sandwich_estimator.ros.estimator_node import EstimatorNode
from sandwich_estimator.ros.params import NODE_FILTERS
from sandwich_estimator.ros.simulator_node import SimulatorNode
from sandwich_estimator.testing.harness import Collector, Harness, fresh_domain_id

pytestmark = pytest.mark.ros

SAMPLES = 3000
BURN_IN = 200
SEED = 1
#: DESIGN §2, xaxis at Q = 1e-4·I, R = 1e-3: KF 4.95 and MKF 1.40 times the oracle, less 10 %
MIN_KF_OVER_MKF = 4.95 / 1.40 * 0.9


@pytest.fixture
def harness() -> Iterator[Harness]:
    with Harness(domain_id=fresh_domain_id()) as h:
        yield h


def _stamps(c: Collector[JointState]) -> np.ndarray:
    return np.array([conv.stamp_to_ns(m.header.stamp) for m in c.messages], dtype=np.int64)


def _positions(c: Collector[JointState]) -> np.ndarray:
    return np.array([list(m.position) for m in c.messages], dtype=float)


def _offline(filter_name: str, samples: list[conv.JointSample]) -> list:
    """The core on the same samples the node received (the m/s values as they arrived)."""
    model = load_model('xaxis')
    pipeline = EstimationPipeline(model, PipelineConfig(filter=filter_name))
    return [pipeline.process(s.stamp_ns, s.effort, s.velocity) for s in samples]


@dataclass
class LiveRun:
    stamps: list[int]
    joint: Collector[JointState]
    truth: Collector[JointState]
    truth_zone: Collector[UInt8]
    state: dict[str, Collector[JointState]]
    cov: dict[str, Collector[Float64MultiArray]]
    zone: dict[str, Collector[UInt8]]
    v: dict[str, Collector[Float64]]


@pytest.fixture(scope='module')
def live_run() -> LiveRun:
    """simulator + mkf estimator + kf estimator, 3000 samples of xaxis, seed 1 (then closed)."""
    with Harness(domain_id=fresh_domain_id()) as h:
        sim = h.node(SimulatorNode, params={'model': 'xaxis', 'seed': SEED})
        sim.stop()
        estimators = {'mkf': h.node(EstimatorNode, params={'filter': 'mkf'}),
                      'kf': h.node(EstimatorNode, 'estimator_kf', params={'filter': 'kf'})}
        names = {'mkf': 'estimator', 'kf': 'estimator_kf'}
        run = LiveRun(
            stamps=[],
            joint=h.collect(JointState, 'joint_states'),
            truth=h.collect(JointState, 'truth/state'),
            truth_zone=h.collect(UInt8, 'truth/zone'),
            state={f: h.collect(JointState, f'/{n}/state') for f, n in names.items()},
            cov={f: h.collect(Float64MultiArray, f'/{n}/covariance') for f, n in names.items()},
            zone={f: h.collect(UInt8, f'/{n}/zone') for f, n in names.items()},
            v={f: h.collect(Float64, f'/{n}/backlash_output') for f, n in names.items()},
        )
        h.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 3
                     and all(e.pub_state.get_subscription_count() >= 1
                             for e in estimators.values()),
                     what='the nodes to discover each other')
        wait = [run.joint, run.truth, run.truth_zone, *run.state.values(), *run.cov.values(),
                *run.zone.values(), *run.v.values()]
        run.stamps = h.step(sim, SAMPLES, wait_for=wait, batch=10, timeout_sec=20.0)
    return run


def test_every_sample_arrives_once_with_the_simulator_stamp(live_run: LiveRun) -> None:
    stamps = np.array(live_run.stamps, dtype=np.int64)
    assert len(stamps) == SAMPLES
    assert np.all(np.diff(stamps) == 20_000_000)             # t0 + k·T, T = 20 ms
    assert np.array_equal(_stamps(live_run.joint), stamps)
    assert np.array_equal(_stamps(live_run.truth), stamps)
    for name in ('mkf', 'kf'):
        assert np.array_equal(_stamps(live_run.state[name]), stamps), name


def test_simulator_node_publishes_the_core_plant(live_run: LiveRun) -> None:
    """joint_states and truth equal core.simulate on the same excitation and seed."""
    model = load_model('xaxis')
    sim = simulate(model, excitation_input('square_sine', SAMPLES), seed=SEED)
    js = [conv.parse_joint_state(m, 'x_axis') for m in live_run.joint.messages]
    assert all(isinstance(s, conv.JointSample) for s in js)
    u = np.array([s.effort for s in js])
    vel = np.array([s.velocity for s in js])
    assert np.array_equal(u, sim.u)
    np.testing.assert_allclose(vel * model.velocity_scale, sim.y, rtol=1e-12, atol=1e-15)
    assert np.array_equal(_positions(live_run.truth), sim.x)
    assert [m.data for m in live_run.truth_zone.messages] == sim.zone.tolist()
    assert list(live_run.truth.messages[0].name) == model.state_names


@pytest.mark.parametrize('filter_name', ['mkf', 'kf'])
def test_live_estimates_equal_the_offline_core(live_run: LiveRun, filter_name: str) -> None:
    received = [conv.parse_joint_state(m, 'x_axis') for m in live_run.joint.messages]
    outputs = _offline(filter_name, received)           # type: ignore[arg-type]
    assert all(o is not None for o in outputs)
    x_off = np.array([o.result.x for o in outputs])
    P_off = np.array([o.result.P for o in outputs])
    x_live = _positions(live_run.state[filter_name])
    P_live = np.array([conv.parse_covariance(m) for m in live_run.cov[filter_name].messages])
    assert x_live.shape == x_off.shape == (SAMPLES, 4)
    print(f'{filter_name}: max |x̂ live − x̂ offline| = {np.max(np.abs(x_live - x_off)):.3g}, '
          f'max |P live − P offline| = {np.max(np.abs(P_live - P_off)):.3g}')
    assert np.max(np.abs(x_live - x_off)) <= 1e-9
    assert np.max(np.abs(P_live - P_off)) <= 1e-9
    v_live = np.array([m.data for m in live_run.v[filter_name].messages])
    assert np.max(np.abs(v_live - np.array([o.result.v for o in outputs]))) <= 1e-9
    zones = [m.data for m in live_run.zone[filter_name].messages]
    assert zones == [o.result.zone for o in outputs]
    if filter_name == 'kf':
        assert set(zones) == {0}                        # the conventional KF has no zone
    else:
        assert set(zones) <= set(ZONES) and len(set(zones)) == 3
    assert list(live_run.state[filter_name].messages[0].name) == ['x11', 'x12', 'x21', 'x22']


def test_mkf_beats_the_conventional_kf_by_the_design_factor(live_run: LiveRun) -> None:
    truth = _positions(live_run.truth)[BURN_IN:]
    l2 = {}
    for name in ('mkf', 'kf'):
        err = _positions(live_run.state[name])[BURN_IN:] - truth
        rmse = np.sqrt(np.mean(err ** 2, axis=0))
        l2[name] = l2_rms(rmse, n1=2)                       # RMS over x21, x22
    ratio = l2['kf'] / l2['mkf']
    print(f'L2 RMSE mkf {l2["mkf"]:.4g}, kf {l2["kf"]:.4g}, kf/mkf {ratio:.3f}')
    assert ratio >= MIN_KF_OVER_MKF, f'kf/mkf = {ratio:.3f} < {MIN_KF_OVER_MKF:.3f}'


# --------------------------------------------------------------------------- hand-made samples


def _sample(stamp_ns: int, u: float, vel: float, joint: str = 'x_axis') -> JointState:
    return conv.joint_sample_msg(stamp_ns, joint, u, vel)


def test_gaps_malformed_and_bad_values_are_counted_and_match_the_core(harness: Harness) -> None:
    est = harness.node(EstimatorNode, params={'filter': 'mkf'})
    pub = harness.listener.create_publisher(JointState, 'joint_states', 100)
    states = harness.collect(JointState, '/estimator/state')
    diags = harness.collect(DiagnosticArray, '/diagnostics')
    harness.spin_until(lambda: pub.get_subscription_count() >= 1
                       and est.pub_state.get_subscription_count() >= 1, what='discovery')
    est.publish_diagnostics()
    harness.spin_until(lambda: len(diags) >= 1, what='/diagnostics')
    assert conv.status_level(diags.last.status[0]) == conv.LEVEL_STALE

    T = 20_000_000
    t0 = 1_000 * 10**9
    u = excitation_input('square_sine', 20)
    y = simulate(load_model('xaxis'), u, seed=3).y / 1000.0
    good = [conv.JointSample(t0 + k * T, float(u[k]), float(y[k])) for k in range(20)]
    sent: list[JointState] = [_sample(*s) for s in good[:5]]
    bad_vel = _sample(good[5].stamp_ns, good[5].effort, math.nan)       # predicted only
    sent.append(bad_vel)
    sent += [_sample(*s) for s in good[6:9]]
    # samples 9, 10 lost (a gap of 3 periods), then other joints and malformed messages
    other = _sample(good[11].stamp_ns - 1, 0.0, 0.0, joint='y_axis')
    no_vel = _sample(good[11].stamp_ns - 2, 0.0, 0.0)
    no_vel.velocity = []
    sent += [other, no_vel]
    sent += [_sample(*s) for s in good[11:15]]
    sent.append(_sample(*good[13]))                                     # an old stamp
    sent += [_sample(*s) for s in good[15:20]]
    for msg in sent:
        pub.publish(msg)
    expected_states = 5 + 1 + 3 + 4 + 5
    harness.spin_until(lambda: len(states) >= expected_states, what='the estimates')

    received = [s for s in (conv.parse_joint_state(m, 'x_axis') for m in sent)
                if isinstance(s, conv.JointSample)]
    outputs = [o for o in _offline('mkf', received) if o is not None]
    assert len(outputs) == expected_states == len(states)
    assert [conv.stamp_to_ns(m.header.stamp) for m in states.messages] == [
        o.stamp_ns for o in outputs]
    x_live = _positions(states)
    assert np.max(np.abs(x_live - np.array([o.result.x for o in outputs]))) <= 1e-9
    assert np.all(np.isfinite(x_live))

    p = est.pipeline
    assert (p.gaps, p.lost) == (1, 2)
    assert p.rejected['bad_velocity'] == 1 and p.rejected['old_stamp'] == 1
    assert est.parse_skipped[conv.NO_VELOCITY] == 1
    assert est.parse_skipped[conv.OTHER_JOINT] == 1
    est.publish_diagnostics()
    harness.spin_until(lambda: len(diags) >= 2, what='/diagnostics')
    status = diags.last.status[0]
    values = conv.status_values(status)
    assert conv.status_level(status) == conv.LEVEL_WARN
    assert status.name == '/estimator: state estimate' and status.hardware_id == 'x_axis'
    assert values['gaps'] == '1' and values['lost'] == '2'
    assert values['skipped bad_velocity'] == '1' and values['skipped old_stamp'] == '1'
    assert values['skipped no_velocity'] == '1' and values['ignored other joints'] == '1'
    assert values['skipped'] == '3' and values['samples'] == str(len(received))
    assert values['filter'] == 'mkf' and values['zone'] in {'1', '2', '3'}
    assert math.isfinite(float(values['mean NIS']))
    assert float(values['latency p99 (ms)']) > 0
    # a clean period afterwards is OK again
    pub.publish(_sample(t0 + 20 * T, 0.1, 0.0))
    harness.spin_until(lambda: len(states) >= expected_states + 1, what='one more estimate')
    est.publish_diagnostics()
    harness.spin_until(lambda: len(diags) >= 3, what='/diagnostics')
    assert conv.status_level(diags.last.status[0]) == conv.LEVEL_OK


def test_reset_service_reinitialises_the_filter(harness: Harness) -> None:
    sim = harness.node(SimulatorNode, params={'seed': 2})
    sim.stop()
    est = harness.node(EstimatorNode, params={'filter': 'mkf'})
    joint = harness.collect(JointState, 'joint_states')
    states = harness.collect(JointState, '/estimator/state')
    harness.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 2
                       and est.pub_state.get_subscription_count() >= 1, what='discovery')
    harness.step(sim, 50, wait_for=[joint, states])
    client = harness.listener.create_client(Trigger, '/estimator/reset')
    response = harness.call(client, Trigger.Request())
    assert response.success and 're-initialised' in response.message
    assert est.manual_resets == 1
    harness.step(sim, 1, wait_for=[joint, states])
    first = conv.parse_joint_state(joint.last, 'x_axis')
    fresh = _offline('mkf', [first])[0]                  # type: ignore[list-item]
    np.testing.assert_allclose(_positions(states)[-1], fresh.result.x, rtol=0, atol=1e-12)


def test_simulator_follows_sim_time_with_a_stepped_clock(harness: Harness) -> None:
    """use_sim_time: the timer runs on /clock; no clock, no samples; stamps step by T."""
    sim = harness.node(SimulatorNode, params={'use_sim_time': True})
    clock = harness.listener.create_publisher(Clock, '/clock', 10)
    joint = harness.collect(JointState, 'joint_states')
    harness.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 1
                       and clock.get_subscription_count() >= 1, what='discovery')
    assert sim.publish_sample() is None                       # sim time still 0
    t_ns = 100 * 10**9

    def tick(ns: int) -> None:
        clock.publish(Clock(clock=conv.ns_to_stamp(ns)))
        harness.spin_until(lambda: sim.get_clock().now().nanoseconds == ns, what=f'/clock {ns}')
    tick(t_ns)
    for _ in range(25):
        t_ns += 20_000_000
        tick(t_ns)
        for _ in range(3):          # let a due timer callback run
            harness.executor.spin_once(timeout_sec=0.0)
    harness.spin_until(lambda: len(joint) >= 20, what='samples driven by /clock')
    stamps = _stamps(joint)
    assert 20 <= len(stamps) <= 26
    assert np.all(np.diff(stamps) == 20_000_000)
    assert 100 * 10**9 <= stamps[0] <= 100 * 10**9 + 40_000_000
    assert stamps[-1] <= t_ns


def test_simulator_topic_excitation_holds_the_latest_drive_voltage(harness: Harness) -> None:
    sim = harness.node(SimulatorNode, params={'excitation': 'topic'})
    sim.stop()
    drive = harness.listener.create_publisher(Float64, 'drive_voltage', 10)
    joint = harness.collect(JointState, 'joint_states')
    harness.spin_until(lambda: drive.get_subscription_count() >= 1
                       and sim.pub_joint.get_subscription_count() >= 1, what='discovery')
    harness.step(sim, 1, wait_for=[joint])
    drive.publish(Float64(data=0.75))
    harness.spin_until(lambda: sim.drive_voltage == 0.75, what='the drive voltage')
    harness.step(sim, 2, wait_for=[joint])
    drive.publish(Float64(data=math.inf))                 # refused, 0.75 held
    drive.publish(Float64(data=-0.5))
    harness.spin_until(lambda: sim.drive_voltage == -0.5, what='the drive voltage')
    harness.step(sim, 1, wait_for=[joint])
    assert [list(m.effort) for m in joint.messages] == [[0.0], [0.75], [0.75], [-0.5]]


def test_simulator_waits_for_subscribers_and_applies_speed_factor(harness: Harness) -> None:
    sim = harness.node(SimulatorNode, params={'wait_for_subscribers': 2, 'speed_factor': 2.0})
    assert sim.timer is not None and sim.timer.timer_period_ns == 10_000_000
    assert sim.publish_sample() is None                       # no subscriber yet
    result = sim.set_parameters([Parameter('speed_factor', value=10.0)])[0]
    assert result.successful, result.reason
    assert sim.timer.timer_period_ns == 2_000_000
    harness.collect(JointState, 'joint_states')
    harness.collect(JointState, '/joint_states')
    sim.stop()
    harness.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 2, what='2 subscribers')
    assert sim.publish_sample() is not None


def test_simulator_waits_for_truth_subscribers(harness: Harness) -> None:
    sim = harness.node(SimulatorNode, params={'wait_for_subscribers': 1,
                                              'wait_for_truth_subscribers': 1})
    sim.stop()
    harness.collect(JointState, 'joint_states')
    harness.collect(JointState, 'truth/state')
    harness.collect(UInt8, 'truth/zone')
    harness.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 1
                       and sim.pub_state.get_subscription_count() >= 1
                       and sim.pub_zone.get_subscription_count() >= 1, what='discovery')
    assert sim.publish_sample() is None                       # truth/backlash_output: none yet
    truth_v = harness.collect(Float64, 'truth/backlash_output')
    harness.spin_until(lambda: sim.pub_v.get_subscription_count() >= 1, what='discovery')
    assert sim.publish_sample() is not None
    harness.spin_until(lambda: len(truth_v) == 1, what='the first sample')



@pytest.mark.parametrize('filter_name', NODE_FILTERS)
def test_every_live_filter_equals_the_offline_core(harness: Harness, filter_name: str) -> None:
    """Each estimator the node offers, 300 samples: live = the core on the same samples,
    the zone probabilities of the filters that give them included."""
    assert set(PRACTICAL) < set(NODE_FILTERS) and 'pf' in NODE_FILTERS
    sim = harness.node(SimulatorNode, params={'seed': 5})
    sim.stop()
    est = harness.node(EstimatorNode, params={'filter': filter_name})
    joint = harness.collect(JointState, 'joint_states')
    states = harness.collect(JointState, '/estimator/state')
    zones = harness.collect(UInt8, '/estimator/zone')
    probs = harness.collect(Float64MultiArray, '/estimator/zone_probabilities')
    with_probs = filter_name in ('imm', 'pf')
    assert (est.pub_probs is not None) == with_probs
    harness.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 2
                       and est.pub_state.get_subscription_count() >= 1
                       and (not with_probs or probs.subscription.get_publisher_count() >= 1),
                       what='discovery')
    harness.step(sim, 300, wait_for=[joint, states, zones, *([probs] if with_probs else [])],
                 batch=10)
    received = [conv.parse_joint_state(m, 'x_axis') for m in joint.messages]
    pipeline = EstimationPipeline(load_model('xaxis'), PipelineConfig(filter=filter_name))
    outputs, offline_probs = [], []
    for sample in received:
        assert isinstance(sample, conv.JointSample)
        outputs.append(pipeline.process(sample.stamp_ns, sample.effort, sample.velocity))
        offline_probs.append(np.array(getattr(pipeline.estimator, 'zone_probabilities', [])))
    x_off = np.array([o.result.x for o in outputs])
    assert np.max(np.abs(_positions(states) - x_off)) <= 1e-9
    live_zones = [m.data for m in zones.messages]
    assert live_zones == [o.result.zone for o in outputs]
    assert set(live_zones) <= ({0} if filter_name == 'kf' else set(ZONES))
    if with_probs:
        live_p = np.array([conv.parse_zone_probabilities(m) for m in probs.messages])
        assert live_p.shape == (300, 3)
        assert np.max(np.abs(live_p - np.array(offline_probs))) <= 1e-9
    else:
        assert harness.listener.count_publishers('/estimator/zone_probabilities') == 0
        assert len(probs) == 0


def test_default_imm_publishes_zone_probabilities_once_per_state(harness: Harness) -> None:
    """The default filter is imm; a burst of 300 samples sent at once (taken several per
    callback) gives 300 states and 300 probability triples, finite, summing to 1, whose
    largest entry is the published zone."""
    sim = harness.node(SimulatorNode, params={'seed': 6})
    sim.stop()
    est = harness.node(EstimatorNode)
    assert est.filter == 'imm' and est.get_parameter('filter').value == 'imm'
    joint = harness.collect(JointState, 'joint_states')
    states = harness.collect(JointState, '/estimator/state')
    zones = harness.collect(UInt8, '/estimator/zone')
    probs = harness.collect(Float64MultiArray, '/estimator/zone_probabilities')
    harness.spin_until(lambda: sim.pub_joint.get_subscription_count() >= 2
                       and probs.subscription.get_publisher_count() >= 1, what='discovery')
    stamps = harness.step(sim, 300, wait_for=[joint, states, zones, probs], batch=300)
    harness.settle([states, probs], quiet_sec=0.2)
    assert len(states) == len(probs) == len(zones) == 300 and est.published == 300
    assert [conv.stamp_to_ns(m.header.stamp) for m in states.messages] == stamps
    assert all([(d.label, d.size, d.stride) for d in m.layout.dim] == [('zone', 3, 3)]
               for m in probs.messages)
    p = np.array([conv.parse_zone_probabilities(m) for m in probs.messages])
    assert p.shape == (300, 3) and np.all(np.isfinite(p)) and np.all(p >= 0.0)
    assert np.max(np.abs(p.sum(axis=1) - 1.0)) <= 1e-12
    assert [m.data for m in zones.messages] == (np.argmax(p, axis=1) + 1).tolist()
    assert len(set(np.argmax(p, axis=1))) == 3          # all three zones occur
