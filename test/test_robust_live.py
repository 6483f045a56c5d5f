"""Issue 5, the live node: bad values, malformed messages, stamps, silence, time jumps, the
innovation gate and callback faults, through ``estimator_node`` on a private Context.

Every test feeds hand-made ``joint_states`` (from the core plant, seeded) and checks the
published estimates against the truth and against the core (``EstimationPipeline`` or the
bare estimator stepped by hand), and ``/diagnostics`` for the counts and the level.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sandwich_estimator import bags
from sandwich_estimator.evaluation import l2_rms
from sandwich_estimator.filters import FilterConfig, make_estimator
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.pipeline import (
    RESTART_CONFIRM,
    EstimationPipeline,
    PipelineConfig,
)
from sandwich_estimator.plant import Simulation, simulate
from sandwich_estimator.ros import conversions as conv
from sandwich_estimator.ros.estimator_node import EstimatorNode
from sandwich_estimator.ros.replay_node import ReplayNode
from sandwich_estimator.testing.harness import (
    Collector,
    Harness,
    fresh_domain_id,
    reliable_qos,
)

pytestmark = pytest.mark.ros

MODEL = load_model('xaxis')
T = 20_000_000                  #: the model's sample time, ns
T0 = 1_000 * 10**9              #: the first stamp
BURN_IN = 200
SCALE = MODEL.velocity_scale


def plant(samples: int, seed: int) -> Simulation:
    return simulate(MODEL, excitation_input('square_sine', samples), seed=seed)


def msg(stamp_ns: int, u: float, vel: float, joint: str = 'x_axis') -> JointState:
    return conv.joint_sample_msg(stamp_ns, joint, u, vel)


def positions(c: Collector[JointState]) -> np.ndarray:
    return np.array([list(m.position) for m in c.messages], dtype=float)


def stamps(c: Collector[JointState]) -> np.ndarray:
    return np.array([conv.stamp_to_ns(m.header.stamp) for m in c.messages], dtype=np.int64)


def covariances(c: Collector[Float64MultiArray]) -> np.ndarray:
    return np.array([conv.parse_covariance(m) for m in c.messages], dtype=float)


class Live:
    """An estimator node, a joint_states publisher and collectors of its outputs."""

    def __init__(self, h: Harness, params: dict[str, Any] | None = None, *,
                 clock: bool = False) -> None:
        self.h = h
        # /diagnostics only when the test asks (diagnostic_status covers the time since
        # the last call)
        self.est = h.node(EstimatorNode, params={'filter': 'mkf', 'diagnostics_period': 3600.0,
                                                 **(params or {})})
        self.pub = h.listener.create_publisher(JointState, 'joint_states', reliable_qos(1000))
        self.states = h.collect(JointState, '/estimator/state')
        self.covs = h.collect(Float64MultiArray, '/estimator/covariance')
        self.diags = h.collect(DiagnosticArray, '/diagnostics')
        self.clock = h.listener.create_publisher(Clock, '/clock', 10) if clock else None
        h.spin_until(lambda: self.pub.get_subscription_count() >= 1
                     and self.est.pub_state.get_subscription_count() >= 1
                     and self.est.pub_cov.get_subscription_count() >= 1
                     and self.diags.subscription.get_publisher_count() >= 1
                     and (self.clock is None or self.clock.get_subscription_count() >= 1),
                     what='discovery')
        self.sent = 0

    def send(self, messages: Sequence[JointState], *, batch: int = 250) -> None:
        """Publish, ``batch`` at a time; spin until the node took each one and every
        estimate it published has arrived here."""
        est = self.est
        for i in range(0, len(messages), batch):
            for m in messages[i:i + batch]:
                self.pub.publish(m)
            self.sent += len(messages[i:i + batch])
            self.h.spin_until(lambda: est.messages >= self.sent
                              and len(self.states) >= est.published
                              and len(self.covs) >= est.published,
                              timeout_sec=30.0, what=f'{self.sent} samples through the node')

    def tick(self, ns: int) -> None:
        """/clock := ns, spun until the node's clock reads it."""
        assert self.clock is not None
        self.clock.publish(Clock(clock=conv.ns_to_stamp(ns)))
        self.h.spin_until(lambda: self.est.get_clock().now().nanoseconds == ns,
                          what=f'/clock {ns}')

    def diagnostics(self) -> tuple[int, str, dict[str, str]]:
        """Publish /diagnostics now; (level, message, values) as received."""
        n = len(self.diags)
        self.est.publish_diagnostics()
        self.h.spin_until(lambda: len(self.diags) > n, what='/diagnostics')
        status = self.diags.last.status[0]
        return conv.status_level(status), status.message, conv.status_values(status)


@pytest.fixture
def harness() -> Iterator[Harness]:
    with Harness(domain_id=fresh_domain_id()) as h:
        yield h


def offline(samples: Sequence[tuple[int, float, float]], **config: Any) -> list[Any]:
    """The core pipeline on the samples as received (None where it drops one)."""
    p = EstimationPipeline(MODEL, PipelineConfig(filter=config.pop('filter', 'mkf'), **config))
    return [p.process(s, u, v) for s, u, v in samples]


def l2_error(x: np.ndarray, truth: np.ndarray) -> float:
    return l2_rms(np.sqrt(np.mean((x - truth) ** 2, axis=0)), n1=MODEL.n1)


# --------------------------------------------------------------------------- 1. NaN / Inf


@pytest.mark.parametrize('filt', ['mkf', 'imm'])
def test_nan_and_inf_are_predict_only_steps_counted_and_cost_little_accuracy(
        harness: Harness, filt: str) -> None:
    """100 NaN and 50 ±Inf among 10 000 samples, in velocity or voltage; the ``mkf`` and the
    node's default ``imm``."""
    N = 10_000
    sim = plant(N, seed=7)
    rng = np.random.default_rng(11)
    bad = rng.choice(np.arange(1, N), size=150, replace=False)
    nan_vel, nan_u, inf_vel, inf_u = bad[:50], bad[50:100], bad[100:125], bad[125:]
    u = sim.u.copy()
    vel = sim.y / SCALE
    vel[nan_vel] = math.nan
    u[nan_u] = math.nan
    vel[inf_vel] = rng.choice([-math.inf, math.inf], size=25)
    u[inf_u] = rng.choice([-math.inf, math.inf], size=25)
    live = Live(harness, {'filter': filt})
    live.send([msg(T0 + k * T, u[k], vel[k]) for k in range(N)])

    assert live.est.published == N and len(live.states) == N
    assert dict(live.est.pipeline.rejected) == {'bad_velocity': 75, 'bad_voltage': 75}
    x, P = positions(live.states), covariances(live.covs)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    assert np.array_equal(stamps(live.states), T0 + np.arange(N) * T)

    # the bare estimator stepped by hand: a bad sample is predict-only, a bad voltage the
    # last good one held
    ref = make_estimator(filt, MODEL, FilterConfig())
    held = 0.0
    x_ref, P_ref, updated = [], [], []
    for k in range(N):
        good_u = math.isfinite(u[k])
        held = u[k] if good_u else held
        y = vel[k] * SCALE if good_u and math.isfinite(vel[k]) else None
        r = ref.step(held, y)
        x_ref.append(r.x)
        P_ref.append(r.P)
        updated.append(r.updated)
    assert np.flatnonzero(~np.array(updated)).tolist() == sorted(bad.tolist())
    dx = np.max(np.abs(x - np.array(x_ref)))
    dP = np.max(np.abs(P - np.array(P_ref)))
    assert dx <= 1e-9 and dP <= 1e-9

    level, message, values = live.diagnostics()
    assert level == conv.LEVEL_WARN and '150 sample(s) skipped' in message
    assert values['skipped bad_velocity'] == '75' and values['skipped bad_voltage'] == '75'
    assert values['skipped'] == '150' and values['estimates'] == str(N)

    # accuracy on the other samples against a clean run (the core on the clean samples;
    # the node equals the core, test_nodes_inprocess)
    clean = offline([(T0 + k * T, sim.u[k], sim.y[k] / SCALE) for k in range(N)],
                    filter=filt)
    x_clean = np.array([o.result.x for o in clean])
    rest = np.ones(N, dtype=bool)
    rest[bad] = False
    rest[:BURN_IN] = False
    l2_live, l2_clean = l2_error(x[rest], sim.x[rest]), l2_error(x_clean[rest], sim.x[rest])
    all_live = float(np.sqrt(np.mean((x[rest] - sim.x[rest]) ** 2)))
    all_clean = float(np.sqrt(np.mean((x_clean[rest] - sim.x[rest]) ** 2)))
    print(f'{filt}: 150 bad of {N}: rejected {dict(live.est.pipeline.rejected)}; max |Δ| vs hand-stepped '
          f'x {dx:.2g}, P {dP:.2g}; L2 RMSE {l2_live:.5g} vs clean {l2_clean:.5g} '
          f'(ratio {l2_live / l2_clean:.4f}); all states {all_live / all_clean:.4f}')
    assert l2_live <= 1.05 * l2_clean
    assert all_live <= 1.05 * all_clean


# --------------------------------------------------------------------------- 2. malformed


def js(names: list[str], velocity: list[float], effort: list[float], stamp_ns: int,
       position: list[float] | None = None) -> JointState:
    m = JointState(name=names, velocity=velocity, effort=effort, position=position or [])
    m.header.stamp = conv.ns_to_stamp(stamp_ns)
    return m


def test_malformed_joint_states_are_used_by_name_or_counted_with_their_reason(
        harness: Harness) -> None:
    N = 60
    sim = plant(N, seed=8)
    u, vel = sim.u, sim.y / SCALE
    live = Live(harness)
    # (message, what the node must make of it: a (u, velocity) sample or the reason)
    cases: list[tuple[Callable[[int, float, float], JointState], str | None]] = [
        (lambda s, a, v: js(['y_axis'], [v], [a], s), 'ignored other joints'),
        (lambda s, a, v: js([], [], [], s), 'ignored other joints'),
        (lambda s, a, v: js(['x_axis'], [], [a], s), 'skipped no_velocity'),
        (lambda s, a, v: js(['x_axis'], [v], [], s), 'skipped no_effort'),
        (lambda s, a, v: js(['y_axis', 'x_axis'], [v], [9.0, a], s), 'skipped no_velocity'),
        (lambda s, a, v: js(['y_axis', 'x_axis'], [9.0, v], [a], s), 'skipped no_effort'),
        (lambda s, a, v: js(['y_axis', 'x_axis', 'z_axis'], [9.0, v, 8.0], [7.0, a, 6.0], s),
         None),                                                    # picked by name
        (lambda s, a, v: js(['x_axis', 'x_axis'], [v, 99.0], [a, 99.0], s), None),  # the first
        (lambda s, a, v: js(['x_axis'], [v, 5.0], [a, 5.0], s), None),  # longer arrays: index
        (lambda s, a, v: js(['x_axis'], [v], [a], s, position=[1.0, 2.0, 3.0]), None),
    ]
    sent, used = [], []
    k = 0
    for make, reason in cases:
        for _ in range(4):                                  # good samples in between
            sent.append(msg(T0 + k * T, u[k], vel[k]))
            used.append((T0 + k * T, u[k], vel[k]))
            k += 1
        sent.append(make(T0 + k * T, u[k], vel[k]))
        if reason is None:
            used.append((T0 + k * T, u[k], vel[k]))
        k += 1
    live.send(sent)
    est = live.est
    # garbage that DDS cannot deliver, handed to the callback directly: counted, no raise
    est._on_joint_states(SimpleNamespace(name=['x_axis'], velocity=None, effort=None,  # type: ignore[arg-type]
                                         header=None))
    assert est.callback_errors == 0
    outputs = offline(used)
    assert all(o is not None for o in outputs)
    assert stamps(live.states).tolist() == [s for s, _, _ in used]
    assert np.max(np.abs(positions(live.states) - np.array([o.result.x for o in outputs]))) <= 1e-12
    level, message, values = live.diagnostics()
    expected = {'ignored other joints': 2, 'skipped no_velocity': 2, 'skipped no_effort': 2,
                'skipped malformed': 1}
    print('malformed:', {key: values[key] for key in expected}, '|', message)
    assert {key: int(values[key]) for key in expected} == expected
    assert level == conv.LEVEL_WARN and '5 sample(s) skipped' in message
    assert values['skipped'] == '5' and values['estimates'] == str(len(used))


# --------------------------------------------------------------------------- 3. stamps


def test_shuffled_duplicated_and_zero_stamps_are_dropped_by_reason(harness: Harness) -> None:
    """5 % of the samples late by 1–3 periods, 1 % sent twice, 0.5 % stamped 0."""
    N = 4000
    sim = plant(N, seed=9)
    rng = np.random.default_rng(12)
    picks = rng.choice(np.arange(1, N - 4), size=int(0.065 * N), replace=False)
    late, dup, zero = picks[:200], picks[200:240], picks[240:260]
    stamp = T0 + np.arange(N, dtype=np.int64) * T
    stamp[zero] = 0
    key = np.arange(N, dtype=float)
    key[late] += rng.integers(1, 4, size=late.size) + 0.5       # sent after 1–3 later ones
    order: list[int] = []
    for k in np.argsort(key, kind='stable'):
        order += [int(k)] * (2 if k in set(dup.tolist()) else 1)
    samples = [(int(stamp[k]), float(sim.u[k]), float(sim.y[k] / SCALE)) for k in order]
    live = Live(harness)
    live.send([msg(*s) for s in samples])

    # what must happen, sample by sample: zero, equal to or older than the last used stamp
    expected = {'zero_stamp': 0, 'duplicate_stamp': 0, 'old_stamp': 0}
    last = -1
    for s, _, _ in samples:
        if s == 0:
            expected['zero_stamp'] += 1
        elif s == last:
            expected['duplicate_stamp'] += 1
        elif s < last:
            expected['old_stamp'] += 1
        else:
            last = s
    est = live.est
    out = stamps(live.states)
    print(f'{len(samples)} sent: {expected}, estimates {len(out)}, gaps {est.pipeline.gaps}, '
          f'lost {est.pipeline.lost}')
    assert expected['zero_stamp'] == 20 and expected['duplicate_stamp'] == 40
    assert expected['old_stamp'] >= 150                     # late ones overtaken (a few are not)
    assert dict(est.pipeline.rejected) == expected
    assert np.all(np.diff(out) > 0)
    assert len(out) == len(samples) - sum(expected.values())
    ref = [o for o in offline(samples) if o is not None]
    assert np.max(np.abs(positions(live.states) - np.array([o.result.x for o in ref]))) <= 1e-9
    level, _, values = live.diagnostics()
    assert level == conv.LEVEL_WARN
    assert {r: int(values[f'skipped {r}']) for r in expected} == expected
    assert est.pipeline.restarts == 0


# --------------------------------------------------------------------------- 4. silence


@pytest.mark.parametrize('filt', ['mkf', 'imm'])
def test_ten_seconds_of_silence_warn_stale_hold_and_reconverge(harness: Harness,
                                                               filt: str) -> None:
    """use_sim_time, /clock driven by the test: no sleeping for the 10 s; the ``mkf`` and
    the node's default ``imm``."""
    pre, gap, post = 1000, 500, 400
    N = pre + gap + post
    sim = plant(N, seed=10)
    vel = sim.y / SCALE
    live = Live(harness, {'filter': filt, 'use_sim_time': True, 'stale_timeout': 2.0},
                clock=True)
    before = [k for k in range(pre)]
    after = [k for k in range(pre + gap, N)]

    def feed(ks: list[int]) -> None:
        for i in range(0, len(ks), 50):
            chunk = ks[i:i + 50]
            live.tick(T0 + chunk[-1] * T)           # the clock runs with the samples
            live.send([msg(T0 + k * T, sim.u[k], vel[k]) for k in chunk])

    feed(before)
    level, _, _ = live.diagnostics()
    assert level == conv.LEVEL_OK
    t_last = T0 + (pre - 1) * T
    seen = []
    for half in range(1, 21):                       # 10 s of sim time, no samples
        live.tick(t_last + half * 500_000_000)
        level, message, values = live.diagnostics()
        seen.append((half / 2, level))
        expect = conv.LEVEL_WARN if half / 2 <= 2.0 else conv.LEVEL_STALE
        assert level == expect, (half / 2, message)
        assert float(values['last sample age (s)']) == pytest.approx(half / 2)
    assert len(live.states) == pre                  # nothing published while silent
    feed(after)
    level, message, values = live.diagnostics()
    assert level == conv.LEVEL_WARN and '1 gap(s), 500 lost sample(s)' in message, message
    feed([])
    live.tick(T0 + N * T)
    level, _, _ = live.diagnostics()
    assert level == conv.LEVEL_WARN                 # a period without samples

    x, P = positions(live.states), covariances(live.covs)
    assert x.shape == (pre + post, 4) and np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    eig = np.linalg.eigvalsh(P)
    assert eig.min() > 0
    # the hold policy, stepped by hand: 500 predict steps with the last input held
    ref = make_estimator(filt, MODEL, FilterConfig())
    for k in before:
        ref.step(sim.u[k], vel[k] * SCALE)
    P_pred = []
    for _ in range(gap):
        P_pred.append(ref.step(sim.u[pre - 1], None).P)
    first = ref.step(sim.u[pre + gap], vel[pre + gap] * SCALE)
    assert np.max(np.abs(x[pre] - first.x)) <= 1e-9 and np.max(np.abs(P[pre] - first.P)) <= 1e-9
    lam_pred = np.array([np.linalg.eigvalsh(p) for p in P_pred])
    assert np.all(np.isfinite(lam_pred)) and lam_pred.min() > 0
    steady = np.linalg.eigvalsh(P[pre - 1]).max()
    grown = lam_pred[-1].max()
    trace = np.trace(np.array(P_pred), axis1=1, axis2=2)
    # P grows through the silence: never below the last posterior, and bounded.  The mkf's
    # goes to the stationary prediction of the stable model (settled well before the 500th
    # step).  The imm's is a mixture's: it peaks (trace 0.104 after 258 steps, measured)
    # and then falls slowly (0.099 after 500, 0.082 after 2000) as the weight of its
    # zone-1 branch, far from the memory zone's, decays (0.011 after 100 steps, 0.001
    # after 2000)
    assert trace.min() > np.trace(P[pre - 1]) and grown > 5 * steady
    if filt == 'mkf':
        assert abs(trace[-1] - trace[-100]) <= 1e-3 * trace[-1]
    else:
        assert trace.max() < 1.0 and trace[-1] <= trace.max()
    # re-convergence: the L2 error over a 10-sample window back within 2× its steady value
    err = np.sqrt(np.mean((x[:, MODEL.n1:] - sim.x[before + after][:, MODEL.n1:]) ** 2, axis=1))
    steady_err = float(np.sqrt(np.mean(err[BURN_IN:pre] ** 2)))
    post_err = err[pre:]
    window = 10
    rms = np.sqrt(np.convolve(post_err ** 2, np.ones(window) / window, mode='valid'))
    back = int(np.argmax(rms <= 2 * steady_err)) + window
    print(f'{filt}, silence: levels {seen}; P λmax steady {steady:.3g}, after 500 predicts {grown:.3g} '
          f'(trace peak {trace.max():.3g}, final {trace[-1]:.3g}) '
          f'(λmin over all published {eig.min():.3g}); L2 error steady {steady_err:.4g}, first '
          f'post-gap {post_err[0]:.4g}, back within 2× after {back} samples, RMS of samples '
          f'100–400 after {np.sqrt(np.mean(post_err[100:] ** 2)):.4g}')
    assert rms.min() <= 2 * steady_err and back <= 100
    assert np.sqrt(np.mean(post_err[100:] ** 2)) <= 2 * steady_err


# --------------------------------------------------------------------------- 5. time jumps


@pytest.mark.parametrize('filt', ['mkf', 'imm'])
def test_a_bag_looped_under_sim_time_restarts_the_filter_on_every_loop(
        harness: Harness, tmp_path: Path, filt: str) -> None:
    """The paper's ``mkf`` and the node's default ``imm``."""
    N, plays = 300, 4
    bag = tmp_path / 'exp'
    bags.write_experiment(bag, bags.SCENARIOS['xaxis_square_sine'], samples=N)
    h = harness
    est = h.node(EstimatorNode, params={'filter': filt, 'use_sim_time': True})
    states = h.collect(JointState, '/estimator/state')
    diags = h.collect(DiagnosticArray, '/diagnostics')
    h.spin_until(lambda: est.pub_state.get_subscription_count() >= 1
                 and diags.subscription.get_publisher_count() >= 1, what='discovery')
    rep = h.node(ReplayNode, params={'bag': str(bag), 'rate': 10.0, 'loop': True,
                                     'play_count': plays, 'clock': True,
                                     'topics': ['/joint_states']})
    h.spin_until(lambda: rep.finished.is_set() and len(states) >= plays * N, timeout_sec=60,
                 what=f'{plays} plays')
    h.settle([states], quiet_sec=0.2)
    assert rep.loops == plays and len(states) == plays * N
    store = bags.typestore()
    recorded = [bags.joint_sample(store.deserialize_cdr(raw, bags.JOINT_STATE), 'x_axis')
                for _, _, _, raw in bags.iter_raw(bag, ['/joint_states'])]
    x = positions(states).reshape(plays, N, -1)
    st = stamps(states).reshape(plays, N)
    assert all(st[i].tolist() == [r.stamp_ns for r in recorded] for i in range(plays))
    diffs = [float(np.max(np.abs(x[i] - x[0]))) for i in range(1, plays)]
    core = offline([(r.stamp_ns, r.u, r.velocity) for r in recorded], filter=filt)
    d_core = float(np.max(np.abs(x[0] - np.array([o.result.x for o in core]))))
    est.publish_diagnostics()
    h.spin_until(lambda: len(diags) > 0 and conv.status_values(diags.last.status[0])
                 .get('restarts') == str(plays - 1), what='/diagnostics counting the restarts')
    print(f'{filt}: {plays} plays of {N}: restarts {est.pipeline.restarts}, clock jumps back {est.clock_jumps}, '
          f'max |Δx| loop i vs loop 1: {diffs}, loop 1 vs the core {d_core:.3g}')
    assert est.pipeline.restarts == plays - 1 and est.clock_jumps == plays - 1
    assert max(diffs) <= 1e-9 and d_core <= 1e-9
    assert dict(est.pipeline.rejected) == {}


def test_stamps_going_back_without_a_clock(harness: Harness) -> None:
    """A restarted source (the same 300 samples again, no /clock): a restart after three
    samples that continue from each other, the held ones taken; a single corrupt stamp 5 s
    back and a sample 3 periods late are old samples, dropped."""
    N = 300
    sim = plant(N, seed=13)
    vel = sim.y / SCALE
    live = Live(harness)
    first = [msg(T0 + k * T, sim.u[k], vel[k]) for k in range(N)]
    corrupt = msg(T0 + 200 * T - 5 * 10**9, 0.0, 0.0)
    late = msg(T0 + 197 * T, sim.u[197], vel[197])
    live.send([*first[:200], corrupt, late, *first[200:]])
    est = live.est
    assert est.pipeline.restarts == 0 and dict(est.pipeline.rejected) == {'old_stamp': 2}
    live.send(first)                                # the source restarted
    assert est.pipeline.restarts == 1 and len(live.states) == 2 * N
    x = positions(live.states)
    diff = float(np.max(np.abs(x[N:] - x[:N])))
    print(f'restart without /clock after {RESTART_CONFIRM} samples: restarts {est.pipeline.restarts}, '
          f'max |Δx| second run vs first {diff:.3g}')
    assert diff <= 1e-9
    assert np.array_equal(stamps(live.states)[N:], stamps(live.states)[:N])
    _, message, values = live.diagnostics()
    assert values['restarts'] == '1' and 'restarted 1 time' in message
    assert values['clock jumps back'] == '0'


# --------------------------------------------------------------------------- 6. the gate


def test_innovation_gate_parameters_reject_outliers_and_report_inflations(
        harness: Harness) -> None:
    N = 1500
    sim = plant(N, seed=14)
    rng = np.random.default_rng(15)
    y = sim.y.copy()
    spikes = rng.choice(np.arange(BURN_IN, 1000), size=20, replace=False)
    y[spikes] += rng.choice([-1.0, 1.0], size=20) * 50 * math.sqrt(MODEL.R)
    y[1200:] += 30 * math.sqrt(MODEL.R)              # a lasting offset: the gate locks out
    params = {'filter': 'mkf_aug', 'nis_gate': 8.81, 'gate_limit': 10, 'psd_every': 8}
    live = Live(harness, params)
    cfg = live.est.pipeline.config
    assert (cfg.nis_gate, cfg.gate_limit, cfg.psd_every) == (8.81, 10, 8)
    samples = [(T0 + k * T, float(sim.u[k]), float(y[k] / SCALE)) for k in range(N)]
    live.send([msg(*s) for s in samples])
    ref = offline(samples, filter='mkf_aug', nis_gate=8.81, gate_limit=10, psd_every=8)
    rejected = [k for k, o in enumerate(ref) if o.rejected == 'outlier']
    assert set(spikes.tolist()) <= set(rejected)
    p = live.est.pipeline
    assert np.max(np.abs(positions(live.states) - np.array([o.result.x for o in ref]))) <= 1e-9
    level, message, values = live.diagnostics()
    print(f'gate 8.81: outliers {p.rejected["outlier"]} (20 spikes injected), inflations '
          f'{p.inflations} | {message}')
    assert int(values['skipped outlier']) == p.rejected['outlier'] == len(rejected)
    assert int(values['inflations']) == p.inflations >= 1
    assert level == conv.LEVEL_WARN and 'outlier' in message and 'inflated' in message


# --------------------------------------------------------------------------- 7. faults


def test_an_exception_in_one_callback_of_a_thousand_is_counted_logged_and_survived(
        harness: Harness, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    N = 5_000
    sim = plant(N, seed=16)
    live = Live(harness)
    est = live.est
    real = est.pipeline.process
    calls = 0

    def faulty(stamp_ns: int, u: float, velocity: float) -> Any:
        nonlocal calls
        calls += 1
        if calls % 1000 == 0:
            raise RuntimeError(f'injected fault {calls}')
        return real(stamp_ns, u, velocity)

    monkeypatch.setattr(est.pipeline, 'process', faulty)
    samples = [(T0 + k * T, float(sim.u[k]), float(sim.y[k] / SCALE)) for k in range(N)]
    live.send([msg(*s) for s in samples])
    assert est.callback_errors == 5 and est.published == N - 5 == len(live.states)
    x, P = positions(live.states), covariances(live.covs)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    kept = [s for i, s in enumerate(samples) if (i + 1) % 1000]
    ref = offline(kept)
    assert np.max(np.abs(x - np.array([o.result.x for o in ref]))) <= 1e-9
    level, message, values = live.diagnostics()
    assert level == conv.LEVEL_ERROR and '5 callback error(s)' in message
    assert values['callback errors'] == '5'
    err = capfd.readouterr().err
    tracebacks = err.count('Traceback (most recent call last)')
    faults = re.findall(r'injected fault \d+', err)
    print(f'faults: 5 of {N} callbacks raised; published {est.published}; '
          f'{tracebacks} traceback(s) in the log (throttled to one per 5 s)')
    assert 1 <= tracebacks < 5 and faults and 'callback failed' in err
    # a clean period afterwards is OK again (the first sample closes the gap the last,
    # faulted one left)
    live.send([msg(T0 + N * T, 0.0, 0.0)])
    live.diagnostics()
    live.send([msg(T0 + (N + 1) * T, 0.0, 0.0)])
    assert live.diagnostics()[0] == conv.LEVEL_OK
