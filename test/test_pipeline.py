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


# --------------------------------------------------------------------------- time going back


def _looped(N: int = 120, plays: int = 3, seed: int = 3):
    """A record of N samples played ``plays`` times with its own stamps (a looped bag)."""
    m, sim = _sim(N=N, seed=seed)
    period = round(m.sample_time * 1e9)
    stamps = np.tile(T0 + period * np.arange(N, dtype=np.int64), plays)
    u = np.tile(sim.u, plays)
    vel = np.tile(sim.y / m.velocity_scale, plays)
    return m, stamps, u, vel


@pytest.mark.parametrize('filt', ['mkf', 'imm'])
def test_a_looped_record_restarts_the_filter_and_every_loop_equals_the_first(filt: str) -> None:
    """feed(): the three samples stamped > backward_restart back are held, then the filter
    starts afresh with them: every loop gives the first loop's estimates exactly."""
    N, plays = 120, 3
    m, stamps, u, vel = _looped(N, plays)
    pipe = EstimationPipeline(m, PipelineConfig(filter=filt))
    outs = []
    for k in range(len(stamps)):
        for tag, o in pipe.feed(int(stamps[k]), float(u[k]), float(vel[k]), k):
            assert o is not None
            outs.append((tag, o))
    assert pipe.restarts == plays - 1 and pipe.held == 0 and not pipe.rejected
    assert [tag for tag, _ in outs] == list(range(N * plays))
    xs = np.array([o.result.x for _, o in outs]).reshape(plays, N, -1)
    for loop in range(1, plays):
        assert np.max(np.abs(xs[loop] - xs[0])) == 0.0
    if filt == 'imm':
        probs = np.array([o.probabilities for _, o in outs]).reshape(plays, N, 3)
        assert np.max(np.abs(probs[2] - probs[0])) == 0.0
    assert pipe.counters().restarts == plays - 1


def test_a_single_stamp_far_back_is_an_old_stamp_not_a_restart() -> None:
    m, stamps, u, vel = _looped(N=60, plays=1)
    stamps = stamps.copy()
    stamps[40] -= 10 * 10**9                     # one corrupt stamp, 10 s back
    stamps[50] -= 10 * 10**9
    stamps[51] -= 10 * 10**9                     # two in a row: still not three
    pipe = EstimationPipeline(m, PipelineConfig(filter='mkf'))
    ref = EstimationPipeline(m, PipelineConfig(filter='mkf', backward_restart=0.0))
    got = [o for k in range(60) for _, o in pipe.feed(int(stamps[k]), float(u[k]), float(vel[k]))]
    want = [ref.process(int(stamps[k]), float(u[k]), float(vel[k])) for k in range(60)]
    assert pipe.restarts == 0 and dict(pipe.rejected) == {'old_stamp': 3} == dict(ref.rejected)
    assert [o is None for o in got] == [o is None for o in want]
    for a, b in zip(got, want):
        if a is not None:
            assert np.array_equal(a.result.x, b.result.x)


def test_a_clock_jump_restarts_at_the_first_sample_stamped_back() -> None:
    m, stamps, u, vel = _looped(N=100, plays=2)
    pipe = EstimationPipeline(m, PipelineConfig(filter='mkf'))
    for k in range(100):
        pipe.feed(int(stamps[k]), float(u[k]), float(vel[k]))
    assert pipe.clock_went_back() == []          # nothing held: wait for the data
    outs = pipe.feed(int(stamps[100]), float(u[100]), float(vel[100]))
    assert pipe.restarts == 1 and len(outs) == 1 and outs[0][1] is not None
    first = EstimationPipeline(m, PipelineConfig(filter='mkf')).process(
        int(stamps[0]), float(u[0]), float(vel[0]))
    assert np.array_equal(outs[0][1].result.x, first.result.x)
    # a clock jump while the data did not go back changes nothing
    pipe2 = EstimationPipeline(m, PipelineConfig(filter='mkf'))
    for k in range(100):
        pipe2.feed(int(stamps[k]), float(u[k]), float(vel[k]))
    pipe2.clock_went_back()
    pipe2.feed(int(stamps[99]) + pipe2.period_ns, 0.0, 0.0)
    assert pipe2.restarts == 0


@pytest.mark.parametrize('block', [7, 61, 119, 120, 121, 1000])
def test_process_many_takes_the_restarts_as_feed_does_for_any_block_split(block: int) -> None:
    """The bulk path (whole-sequence stretches) restarts where feed() does, also when the
    held samples straddle two blocks; the rows of a restart get its position as index."""
    N, plays = 120, 3
    m, stamps, u, vel = _looped(N, plays)
    ref = EstimationPipeline(m, PipelineConfig(filter='mkf'))
    want = [o for k in range(len(stamps))
            for _, o in ref.feed(int(stamps[k]), float(u[k]), float(vel[k]))]
    pipe = EstimationPipeline(m, PipelineConfig(filter='mkf'))
    got_stamps, got_x = [], []
    for b0 in range(0, len(stamps), block):
        sl = slice(b0, b0 + block)
        b = pipe.process_many(stamps[sl], u[sl], vel[sl])
        assert np.all(np.diff(b.index) >= 0)
        got_stamps.extend(b.stamp_ns.tolist())
        got_x.extend(b.x)
    assert pipe.restarts == ref.restarts == plays - 1
    assert got_stamps == [o.stamp_ns for o in want]
    assert np.max(np.abs(np.array(got_x) - np.array([o.result.x for o in want]))) <= 1e-9
