"""The sample pipeline shared by the live node and the bag tools (no ROS needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sandwich_estimator.errors import ConfigError
from sandwich_estimator.filters import FilterConfig, make_estimator
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.pipeline import EstimationPipeline, PipelineConfig
from sandwich_estimator.plant import simulate

T0 = 1_700_000_000_000_000_000            # a plausible wall-clock stamp, ns


def _sim(name: str = 'xaxis', N: int = 300, seed: int = 0):
    m = load_model(name)
    return m, simulate(m, excitation_input(m.excitation, N), seed=seed)


def _assert_same(a, b, tol: float = 1e-12) -> None:
    scale = max(1.0, float(np.max(np.abs(b.x))))
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=tol * scale)
    np.testing.assert_allclose(a.P, b.P, rtol=tol, atol=tol * max(1.0, float(np.max(np.abs(b.P)))))
    assert a.zone == b.zone and a.updated == b.updated
    assert a.v == pytest.approx(b.v, rel=tol, abs=tol * scale)


@pytest.mark.parametrize('filt', ['mkf', 'mkf_paper', 'kf'])
def test_clean_sequence_equals_estimator_run(filt: str) -> None:
    """velocity_scale = 1024 (exact in binary): the pipeline is estimator.run to 1e-12."""
    m, sim = _sim()
    m = m.replace(velocity_scale=1024.0)
    pipe = EstimationPipeline(m, PipelineConfig(filter=filt))
    period = pipe.period_ns
    assert period == 20_000_000
    outs = [pipe.process(T0 + k * period, float(u), float(y) / 1024.0)
            for k, (u, y) in enumerate(zip(sim.u, sim.y))]
    ref = make_estimator(filt, m).run(sim.u, sim.y)
    for k, out in enumerate(outs):
        assert out is not None and out.rejected is None and out.stamp_ns == T0 + k * period
        np.testing.assert_allclose(out.result.x, ref.x[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.result.P, ref.P[k], rtol=1e-12, atol=1e-12)
        assert out.result.zone == ref.zone[k]
    assert (pipe.samples, pipe.steps, pipe.gaps, pipe.lost, pipe.resets, pipe.skipped) == (
        len(sim.u), len(sim.u), 0, 0, 0, 0)
    updated = ref.updated
    assert pipe.nis_count == int(updated.sum())
    assert pipe.mean_nis == pytest.approx(float(np.mean(ref.nis[updated])), rel=1e-12)


def test_velocity_scale_converts_m_per_s_to_model_units() -> None:
    """xaxis: velocity_scale = 1000, JointState velocity in m/s, the model in mm/s."""
    m, sim = _sim()
    assert m.velocity_scale == 1000.0
    pipe = EstimationPipeline(m)
    ref = make_estimator('mkf', m)
    xs = []
    for k, (u, y) in enumerate(zip(sim.u, sim.y)):
        out = pipe.process(T0 + k * pipe.period_ns, float(u), float(y) / 1000.0)
        _assert_same(out.result, ref.step(float(u), float(y)), tol=1e-9)
        xs.append(out.result.x)
    # unscaled it would be a different filter altogether
    wrong = make_estimator('mkf', m).run(sim.u, sim.y / 1000.0)
    assert np.max(np.abs(wrong.x - np.array(xs))) > 1.0


def test_gap_of_three_periods_is_two_predict_steps_with_held_input() -> None:
    m, sim = _sim(N=12)
    pipe = EstimationPipeline(m)
    T = pipe.period_ns
    u, y = sim.u, sim.y
    stamps = [T0, T0 + T, T0 + 2 * T, T0 + 5 * T, T0 + 6 * T]   # 2T → 5T: a jump of 3 periods
    idx = [0, 1, 2, 5, 6]
    outs = [pipe.process(s, float(u[i]), float(y[i]) / 1000.0) for s, i in zip(stamps, idx)]
    hand = make_estimator('mkf', m)
    want = [hand.step(float(u[0]), float(y[0])), hand.step(float(u[1]), float(y[1])),
            hand.step(float(u[2]), float(y[2]))]
    hand.step(float(u[2]), None)                 # lost sample 3: predict, u held
    hand.step(float(u[2]), None)                 # lost sample 4
    want += [hand.step(float(u[5]), float(y[5])), hand.step(float(u[6]), float(y[6]))]
    for out, w in zip(outs, want):
        _assert_same(out.result, w, tol=1e-9)
    assert (pipe.gaps, pipe.lost, pipe.steps, pipe.samples, pipe.skipped) == (1, 2, 5, 5, 0)
    # one sample's jitter (1.4 T, under gap_factor 1.5) is not a gap
    pipe.process(T0 + 6 * T + int(1.4 * T), float(u[7]), float(y[7]) / 1000.0)
    assert (pipe.gaps, pipe.lost) == (1, 2)


def test_duplicate_and_older_stamps_are_dropped_and_counted() -> None:
    m, sim = _sim(N=10)
    pipe = EstimationPipeline(m)
    T = pipe.period_ns
    u, y = sim.u, sim.y / 1000.0
    hand = make_estimator('mkf', m)
    assert pipe.process(T0, float(u[0]), float(y[0])) is not None
    hand.step(float(u[0]), float(sim.y[0]))
    assert pipe.process(T0 + T, float(u[1]), float(y[1])) is not None
    hand.step(float(u[1]), float(sim.y[1]))
    assert pipe.process(T0 + T, 99.0, 99.0) is None            # duplicate
    assert pipe.process(T0, 99.0, 99.0) is None                # older
    assert pipe.process(T0 - 5 * T, 99.0, 99.0) is None        # much older
    assert pipe.process(0, 99.0, 99.0) is None                 # no stamp
    assert pipe.rejected['duplicate_stamp'] == 1
    assert pipe.rejected['old_stamp'] == 2
    assert pipe.rejected['zero_stamp'] == 1
    assert (pipe.samples, pipe.steps, pipe.skipped, pipe.lost) == (6, 2, 4, 0)
    out = pipe.process(T0 + 2 * T, float(u[2]), float(y[2]))  # the filter never saw the 99s
    _assert_same(out.result, hand.step(float(u[2]), float(sim.y[2])), tol=1e-9)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_bad_velocity_and_voltage_are_rejected_with_finite_results(bad: float) -> None:
    m, sim = _sim(N=40)
    pipe = EstimationPipeline(m)
    T = pipe.period_ns
    hand = make_estimator('mkf', m)
    u, y = sim.u, sim.y
    for k in range(40):
        uk, vk = float(u[k]), float(y[k]) / 1000.0
        hand_u, hand_y = uk, float(y[k])
        reason = None
        if k in (5, 6, 20):                   # no velocity: predict-only with this input
            vk, hand_y, reason = bad, None, 'bad_velocity'
        if k in (10, 30):                     # no voltage: the last input held, y unused
            uk, hand_u, hand_y, reason = bad, float(u[k - 1]), None, 'bad_voltage'
        out = pipe.process(T0 + k * T, uk, vk)
        assert out is not None and out.rejected == reason
        assert np.all(np.isfinite(out.result.x)) and np.all(np.isfinite(out.result.P))
        assert out.result.updated == (reason is None)
        _assert_same(out.result, hand.step(hand_u, hand_y), tol=1e-9)
    assert pipe.rejected['bad_velocity'] == 3
    assert pipe.rejected['bad_voltage'] == 2
    assert (pipe.steps, pipe.skipped, pipe.resets) == (40, 5, 0)
    assert pipe.nis_count == 35


def test_long_silence_reinitialises_the_filter() -> None:
    m, sim = _sim(N=10)
    pipe = EstimationPipeline(m, PipelineConfig(max_fill=5))
    T = pipe.period_ns
    for k in range(3):
        pipe.process(T0 + k * T, float(sim.u[k]), float(sim.y[k]) / 1000.0)
    out = pipe.process(T0 + 100 * T, float(sim.u[3]), float(sim.y[3]) / 1000.0)
    assert (pipe.gaps, pipe.resets, pipe.lost) == (1, 1, 0)
    fresh = make_estimator('mkf', m).step(float(sim.u[3]), float(sim.y[3]))
    _assert_same(out.result, fresh, tol=1e-9)
    pipe.reset()
    assert pipe.last_stamp_ns is None
    assert pipe.samples == 4                               # counters survive a reset


def test_pipeline_config_errors() -> None:
    with pytest.raises(ConfigError, match="filter: expected one of .*found 'oracle'"):
        PipelineConfig(filter='oracle')                   # the oracle needs the truth
    with pytest.raises(ConfigError, match="filter: expected one of .*found 'ukf'"):
        PipelineConfig(filter='ukf')
    with pytest.raises(ConfigError, match='gap_factor: expected a finite number > 1, found 1.0'):
        PipelineConfig(gap_factor=1.0)
    with pytest.raises(ConfigError, match='max_fill: expected an integer ≥ 0, found -1'):
        PipelineConfig(max_fill=-1)


def test_filter_config_reaches_the_estimator() -> None:
    m, sim = _sim(N=50)
    cfg = FilterConfig(Q=1e-6, R=1e-4, x0=[1.0, 0, 0, 0], P0=10.0)
    pipe = EstimationPipeline(m, PipelineConfig(filter='kf', filter_config=cfg))
    ref = make_estimator('kf', m, cfg)
    for k in range(50):
        out = pipe.process(T0 + k * pipe.period_ns, float(sim.u[k]), float(sim.y[k]) / 1000.0)
        _assert_same(out.result, ref.step(float(sim.u[k]), float(sim.y[k])), tol=1e-9)


@pytest.mark.parametrize(('name', 'q', 'r', 'p0'), [
    ('xaxis', None, None, 1e6),          # the built-in model as shipped
    ('xaxis', 1e-6, 1e-4, 1e6),
    ('xaxis', 1e-8, 1e-8, 1e6),
    ('paper_sim', 1e-6, 1e-6, 1e8),
])
def test_a_healthy_filter_is_never_reset(name: str, q, r, p0: float) -> None:
    """Rounding must not make P look asymmetric to the health check (P0 = 1e6·I, small R).

    Before P was kept symmetric, the shipped xaxis model was reset 10 times in 3000
    samples, and the low-noise cases on most samples.
    """
    m = load_model(name).with_noise(Q=q, R=r)
    sim = simulate(m, excitation_input(m.excitation, 3000), seed=0)
    pipe = EstimationPipeline(m, PipelineConfig(filter_config=FilterConfig(P0=p0)))
    for k, (u, y) in enumerate(zip(sim.u, sim.y)):
        pipe.process(T0 + k * pipe.period_ns, float(u), float(y) / m.velocity_scale)
    assert (pipe.resets, pipe.skipped, pipe.steps) == (0, 0, 3000), dict(pipe.rejected)
