"""Robustness of the numerical core and the sample pipeline (issue 5; no ROS needed).

One test (or a small group) per safeguard of issue 5, items 1, 3, 4, 6, 7, 8 and 9; the
pass criteria of the issue are the assertions, and the figures they were measured at are in
the docstrings.  The live half of item 1 and items 2, 5, 11–13 are the nodes' (their tests
run under ``pytest.mark.ros``); item 10 is in ``test_robust_files.py``.
"""

from __future__ import annotations

import math
from collections import Counter
from statistics import NormalDist

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sandwich_estimator import fast
from sandwich_estimator.errors import ConfigError, ModelError
from sandwich_estimator.filters import (
    FilterConfig,
    SwitchedKalmanFilter,
    Truth,
    make_estimator,
)
from sandwich_estimator.imm import IMMEstimator
from sandwich_estimator.model import (
    Backlash,
    SandwichModel,
    excitation_input,
    load_model,
    model_from_dict,
)
from sandwich_estimator.pipeline import (
    REJECT_REASONS,
    EstimationPipeline,
    PipelineConfig,
    _psd_rows,
)
from sandwich_estimator.plant import Plant, simulate

T0 = 1_700_000_000_000_000_000            # a plausible wall-clock stamp, ns
GATE = 8.81                               # χ²₁ 99.7 %


def _xaxis(N: int, seed: int = 0):
    m = load_model('xaxis')
    return m, simulate(m, excitation_input(m.excitation, N), seed=seed)


def _feed(pipe: EstimationPipeline, stamps, u, vel) -> list:
    proc = pipe.process
    return [proc(int(s), float(a), float(b)) for s, a, b in zip(stamps, u, vel)]


def _stack(outs: list) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([o.result.x for o in outs]), np.array([o.result.P for o in outs]))


def _counters(pipe: EstimationPipeline) -> tuple:
    return (pipe.samples, pipe.steps, pipe.gaps, pipe.lost, pipe.resets, dict(pipe.rejected),
            pipe.nis_count, pipe.inflations)


def _rmse(x: np.ndarray, truth: np.ndarray) -> float:
    """RMSE pooled over all states."""
    return float(np.sqrt(np.mean((x - truth) ** 2)))


def _l2_err(x: np.ndarray, truth: np.ndarray, n1: int) -> np.ndarray:
    """‖x̂2 − x2‖ per sample."""
    return np.linalg.norm(x[:, n1:] - truth[:, n1:], axis=1)


def _assert_same_as_process_many(m, config: PipelineConfig, stamps, u, vel, outs, pipe) -> None:
    """The bulk path gives the same estimates and counters as process, sample by sample."""
    bulk = EstimationPipeline(m, config)
    b = bulk.process_many(np.asarray(stamps, dtype=np.int64), u, vel)
    have = [k for k, o in enumerate(outs) if o is not None]
    assert b.index.tolist() == have
    np.testing.assert_array_equal(b.x, np.array([outs[k].result.x for k in have]))
    np.testing.assert_array_equal(b.P, np.array([outs[k].result.P for k in have]))
    assert _counters(bulk) == _counters(pipe)


# --------------------------------------------------------------------------- item 1


@pytest.mark.parametrize('filt', ['mkf', 'imm'])
def test_nan_and_inf_samples_are_counted_predicted_only_and_cost_little_accuracy(
        filt: str) -> None:
    """100 NaN and 50 ±Inf among 10 000 samples, in the voltage or the velocity, for the
    pipeline's default ``mkf`` and the node's default ``imm``.

    Exactly 150 rejected; each a predict-only step (a bad voltage: the last good one held,
    and its velocity unused); the estimates are those of the estimator stepped by hand that
    way, bit for bit; all finite.  Measured (seed 0): pooled RMSE on the other samples
    1.003× the clean run's for ``mkf``, 1.002× for ``imm`` (seeds 0–4: 1.002–1.004×,
    1.002–1.006×; measured 2026-12-15).
    """
    N = 10_000
    m, sim = _xaxis(N)
    rng = np.random.default_rng(1)
    idx = rng.choice(np.arange(1, N), 150, replace=False)
    values = [math.nan] * 100 + [math.inf] * 25 + [-math.inf] * 25
    in_voltage = rng.random(150) < 0.5
    u = sim.u.copy()
    vel = sim.y / m.velocity_scale
    reason = [None] * N
    for k, value, volt in zip(idx, values, in_voltage):
        if volt:
            u[k] = value
        else:
            vel[k] = value
        reason[k] = 'bad_voltage' if volt else 'bad_velocity'
    pipe = EstimationPipeline(m, PipelineConfig(filter=filt))
    stamps = T0 + np.arange(N) * pipe.period_ns
    outs = _feed(pipe, stamps, u, vel)
    assert pipe.skipped == 150
    assert dict(pipe.rejected) == {'bad_voltage': int(in_voltage.sum()),
                                   'bad_velocity': int((~in_voltage).sum())}
    assert [o.rejected for o in outs] == reason
    assert [o.result.updated for o in outs] == [r is None for r in reason]
    x, P = _stack(outs)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    assert (pipe.steps, pipe.resets, pipe.nis_count) == (N, 0, N - 150)
    # the same as the estimator with the last good voltage held and no measurement there
    u_held = u.copy()
    for k in range(N):
        if not math.isfinite(u_held[k]):
            u_held[k] = u_held[k - 1]
    y_hand = vel * m.velocity_scale
    y_hand[[r is not None for r in reason]] = math.nan
    ref = make_estimator(filt, m).run(u_held, y_hand)
    np.testing.assert_array_equal(x, ref.x)
    np.testing.assert_array_equal(P, ref.P)
    # accuracy on the other samples, against a clean run
    clean = EstimationPipeline(m, PipelineConfig(filter=filt))
    xc, _ = _stack(_feed(clean, stamps, sim.u, sim.y / m.velocity_scale))
    rest = np.ones(N, dtype=bool)
    rest[idx] = False
    rest[:200] = False
    ratio = _rmse(x[rest], sim.x[rest]) / _rmse(xc[rest], sim.x[rest])
    print(filt, 'RMSE on the other samples / clean', ratio)
    assert 1.0 <= ratio <= 1.05, ratio
    _assert_same_as_process_many(m, PipelineConfig(filter=filt), stamps, u, vel, outs, pipe)


def test_absurd_finite_values_are_counted_like_non_finite_ones() -> None:
    """A flipped exponent byte turns 0.5 V into ≈ 1e154 V; a driver may send 1e300 as a
    sentinel.  Beyond max_abs_voltage / max_abs_velocity (1e6) a value counts as bad, as
    NaN does: the same estimates as with NaN there, bit for bit, all of a physical size;
    the bulk path agrees."""
    N = 2000
    m, sim = _xaxis(N)
    u = sim.u.copy()
    vel = sim.y / m.velocity_scale
    u[[300, 900]] = [0.5 * 2.0 ** 510, -1e300]
    vel[[500, 1500]] = [1e7, -1e300]
    pipe = EstimationPipeline(m)
    stamps = T0 + np.arange(N) * pipe.period_ns
    outs = _feed(pipe, stamps, u, vel)
    assert dict(pipe.rejected) == {'bad_voltage': 2, 'bad_velocity': 2}
    x, P = _stack(outs)
    u_nan, vel_nan = u.copy(), vel.copy()
    u_nan[[300, 900]] = math.nan
    vel_nan[[500, 1500]] = math.nan
    xn, Pn = _stack(_feed(EstimationPipeline(m), stamps, u_nan, vel_nan))
    np.testing.assert_array_equal(x, xn)
    np.testing.assert_array_equal(P, Pn)
    assert np.max(np.abs(x)) < 1e3 and math.isfinite(pipe.mean_nis)
    _assert_same_as_process_many(m, PipelineConfig(), stamps, u, vel, outs, pipe)
    with pytest.raises(ConfigError, match=r'^max_abs_voltage: expected a finite number > 0'):
        PipelineConfig(max_abs_voltage=math.inf)


# --------------------------------------------------------------------------- item 3


def test_shuffled_duplicated_and_zero_stamps_are_dropped_and_counted_per_reason() -> None:
    """5 % of the samples arrive up to 3 periods late, 1 % twice, 0.5 % with stamp 0.

    Late (older than the last used) and repeated stamps are dropped and counted as
    ``old_stamp`` / ``duplicate_stamp``, stamp 0 as ``zero_stamp``; the holes they leave are
    filled with predict steps (``lost``); the output stamps increase strictly.  Measured:
    485 old (the other 15 late ones still came after all before them), 100 duplicates, 50 zero,
    535 samples filled; pooled RMSE on the estimates 1.069× a clean run's.
    """
    N = 10_000
    m, sim = _xaxis(N)
    pipe = EstimationPipeline(m)
    T = pipe.period_ns
    rng = np.random.default_rng(2)
    picks = rng.permutation(np.arange(10, N - 10))
    late, dup, zero = picks[:500], picks[500:600], picks[600:650]
    vel = sim.y / m.velocity_scale
    arrivals: list[tuple[float, int, int]] = []            # (order key, stamp, sample)
    for k in range(N):
        arrivals.append((float(k), T0 + k * T, k))
    for k in late:
        arrivals[k] = (k + int(rng.integers(1, 4)) + 0.5, T0 + k * T, k)   # 1–3 periods late
    for k in zero:
        arrivals[k] = (float(k), 0, k)
    arrivals += [(k + 0.25, T0 + k * T, k) for k in dup]   # sent again right after
    arrivals.sort()
    stamps = [a[1] for a in arrivals]
    ks = [a[2] for a in arrivals]
    outs = _feed(pipe, stamps, sim.u[ks], vel[ks])
    # what the rule gives: drop a stamp not newer than the last used one
    want: Counter[str] = Counter()
    used: list[int] = []
    for s in stamps:
        if s <= 0:
            want['zero_stamp'] += 1
        elif used and s == used[-1]:
            want['duplicate_stamp'] += 1
        elif used and s < used[-1]:
            want['old_stamp'] += 1
        else:
            used.append(s)
    assert dict(pipe.rejected) == dict(want)
    assert (want['zero_stamp'], want['duplicate_stamp']) == (50, 100)
    assert want['old_stamp'] >= 450             # most late ones: newer samples came first
    out_stamps = np.array([o.stamp_ns for o in outs if o is not None])
    assert out_stamps.tolist() == used
    assert np.all(np.diff(out_stamps) > 0)
    assert pipe.samples == len(arrivals) == len(out_stamps) + pipe.skipped
    assert pipe.lost == int(np.sum(np.diff(out_stamps) // T - 1))
    good = [o for o in outs if o is not None]
    x, P = _stack(good)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    out_k = np.array([k for k, o in zip(ks, outs) if o is not None])
    clean = EstimationPipeline(m)
    xc, _ = _stack(_feed(clean, T0 + np.arange(N) * T, sim.u, vel))
    sel = out_k >= 200
    ratio = _rmse(x[sel], sim.x[out_k[sel]]) / _rmse(xc[out_k[sel]], sim.x[out_k[sel]])
    assert ratio < 1.15, ratio                  # 5.5 % of the samples lost: measured 1.069
    _assert_same_as_process_many(m, PipelineConfig(), stamps, sim.u[ks], vel[ks], outs, pipe)


# --------------------------------------------------------------------------- item 4


@pytest.mark.parametrize('max_fill', [1000, 100])
def test_ten_seconds_of_silence_then_data_again(max_fill: int) -> None:
    """10 s (500 samples at 50 Hz) without samples, then data again.

    The policy (:class:`PipelineConfig`): a silence of up to ``max_fill`` samples is filled
    with predict steps holding the last input; a longer one re-initialises the filter at the
    next sample.  During the fill P grows (trace 0.00093 → peak 0.022 → 0.0044 at its end,
    measured) but stays finite, symmetric, positive definite.  Either way the filter
    re-converges: the 10-sample RMS of the L2 error is within 2× its steady value 3–6
    samples after the data resume, and 100 samples after, the estimates are those of a run
    that never had the gap (to 4e-12, measured).
    """
    before, silent, after = 3000, 500, 1000
    N = before + silent + after
    m, sim = _xaxis(N)
    pipe = EstimationPipeline(m, PipelineConfig(max_fill=max_fill))
    T = pipe.period_ns
    est = pipe.estimator
    est.step(0.0, None)                 # bind the fast step first (it replaces itself once)
    est.reset()
    fill_P: list[np.ndarray] = []
    inner = est.step

    def recording_step(u, y, truth=None):
        r = inner(u, y, truth)
        if y is None:
            fill_P.append(est.P)                           # P[k+1|k] after a predict step
        return r
    est.step = recording_step
    ks = np.r_[0:before, before + silent:N]
    vel = sim.y / m.velocity_scale
    start_P = None
    outs = []
    for k in ks:
        if k == before + silent:
            start_P = est.P                                # the prior when the silence began
        outs.append(pipe.process(T0 + int(k) * T, float(sim.u[k]), float(vel[k])))
    _check_silence(pipe, m, sim, ks, outs, fill_P, before, silent)
    if fill_P:
        grown = np.trace(fill_P[-1]) / np.trace(start_P)
        assert grown > 2.0, grown
        assert max(np.trace(P) for P in fill_P) < 1.0


def _check_silence(pipe: EstimationPipeline, m, sim, ks: np.ndarray, outs: list,
                   fill_P: list[np.ndarray], before: int, silent: int) -> None:
    """What the two silence tests share: the counts of the policy (filled within
    ``max_fill``, else re-initialised), every prior of the fill finite, symmetric and
    positive definite, back within 2× the steady L2 error inside 100 samples, and 100
    samples after the data resume the estimates of a run of the same filter without the gap
    (to 1e-9 of their scale)."""
    x, _ = _stack(outs)
    assert np.all(np.isfinite(x))
    if pipe.config.max_fill >= silent:
        assert (pipe.gaps, pipe.lost, pipe.resets) == (1, silent, 0)
        assert len(fill_P) == silent
        for P in fill_P:
            assert np.all(np.isfinite(P))
            np.testing.assert_array_equal(P, P.T)
            np.linalg.cholesky(P)                          # positive definite
    else:
        assert (pipe.gaps, pipe.lost, pipe.resets) == (1, 0, 1)
        assert fill_P == []
    e = _l2_err(x, sim.x[ks], m.n1)
    steady = float(np.sqrt(np.mean(e[500:before] ** 2)))
    rolling = np.sqrt(np.convolve(e[before:] ** 2, np.ones(10) / 10, mode='valid'))
    back = int(np.argmax(rolling <= 2.0 * steady))
    print(f'{pipe.config.filter}, max_fill {pipe.config.max_fill}: back within 2x the '
          f'steady L2 error after {back + 10} samples')
    assert rolling[back] <= 2.0 * steady and back + 10 <= 100, back
    clean = EstimationPipeline(m, PipelineConfig(filter=pipe.config.filter))
    stamps = T0 + np.arange(len(ks) + silent) * pipe.period_ns
    xc, _ = _stack(_feed(clean, stamps, sim.u, sim.y / m.velocity_scale))
    np.testing.assert_allclose(x[before + 100:], xc[before + silent + 100:], rtol=0,
                               atol=1e-9 * float(np.max(np.abs(xc))))


@pytest.mark.parametrize('max_fill', [1000, 100])
def test_ten_seconds_of_silence_then_data_again_for_the_imm(max_fill: int) -> None:
    """Item 4 for the node's default ``imm``, the same record as above: filled (or
    re-initialised) as the policy says; during the fill the mixture's prior covariance
    grows but stays finite, symmetric and positive definite; back within 2× its steady L2
    error inside 100 samples, and 100 samples after the data resume the estimates are those
    of a run that never had the gap (to 1e-9 of their scale)."""
    before, silent, after = 3000, 500, 1000
    N = before + silent + after
    m, sim = _xaxis(N)
    pipe = EstimationPipeline(m, PipelineConfig(filter='imm', max_fill=max_fill))
    T = pipe.period_ns
    est = pipe.estimator
    fill_P: list[np.ndarray] = []
    inner = est.step

    def recording_step(u, y, truth=None):
        r = inner(u, y)
        if y is None:
            fill_P.append(est.collapsed_prior()[1])    # type: ignore[attr-defined]
        return r
    est.step = recording_step                           # type: ignore[method-assign]
    ks = np.r_[0:before, before + silent:N]
    vel = sim.y / m.velocity_scale
    outs = [pipe.process(T0 + int(k) * T, float(sim.u[k]), float(vel[k])) for k in ks]
    _check_silence(pipe, m, sim, ks, outs, fill_P, before, silent)
    if fill_P:
        assert np.trace(fill_P[-1]) > 2.0 * np.trace(fill_P[0])


# --------------------------------------------------------------------------- item 6


def _with_outliers(m, sim, share: float, sigmas: float, seed: int):
    rng = np.random.default_rng(seed)
    N = len(sim.y)
    idx = np.sort(rng.choice(np.arange(min(200, N // 4), N), int(share * N), replace=False))
    y = sim.y.copy()
    y[idx] += sigmas * math.sqrt(m.R) * rng.choice([-1.0, 1.0], idx.size)
    return idx, y


def test_innovation_gate_is_off_by_default() -> None:
    assert PipelineConfig().nis_gate is None
    assert 'outlier' in REJECT_REASONS
    N = 2000
    m, sim = _xaxis(N)
    _, y = _with_outliers(m, sim, 0.01, 20.0, seed=5)
    pipe = EstimationPipeline(m)
    outs = _feed(pipe, T0 + np.arange(N) * pipe.period_ns, sim.u, y / m.velocity_scale)
    assert pipe.skipped == 0 and all(o.result.updated for o in outs)


@pytest.mark.parametrize('filt', ['mkf_aug', 'imm'])
def test_innovation_gate_rejects_outliers_and_almost_no_good_samples(filt: str) -> None:
    """1 % of 10 000 samples at 20σ (σ = √R), gate ν²/S > 8.81, on ``mkf_aug`` and the
    node's default ``imm``.

    Every outlier is rejected (``outlier``, a predict-only step); ≤ 0.5 % of the good
    samples are (measured, ``mkf_aug``: 0.22 %, seeds 0–2: 0.22–0.34 %; ``imm`` 0.24 %);
    pooled RMSE on the good samples within 1.05× the clean ungated run's (measured 1.009×,
    ``imm`` 1.011×; without the gate 1.33×, 1.31×).

    The default ``mkf`` cannot be gated so: its NIS averages 1.47 (it carries v̂[k−1] as
    exact, see the consistency test), so 2.6–3.6 % of its good samples exceed 8.81 and the
    gate costs it 1.34× in RMSE (measured, seeds 0–2); ``kf`` (NIS ≈ 18) is useless gated.
    """
    N = 10_000
    m, sim = _xaxis(N)
    idx, y = _with_outliers(m, sim, 0.01, 20.0, seed=100)
    good = np.ones(N, dtype=bool)
    good[:200] = False
    good[idx] = False
    vel = y / m.velocity_scale
    stamps = T0 + np.arange(N) * 20_000_000
    rmse = {}
    for name, gate, v in (('clean', None, sim.y / m.velocity_scale), ('gated', GATE, vel),
                          ('ungated', None, vel)):
        pipe = EstimationPipeline(m, PipelineConfig(filter=filt, nis_gate=gate))
        outs = _feed(pipe, stamps, sim.u, v)
        x, P = _stack(outs)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
        rmse[name] = _rmse(x[good], sim.x[good])
        if name == 'gated':
            rejected = np.array([o.rejected == 'outlier' for o in outs])
            assert rejected[idx].all()                      # every outlier
            assert not any(o.result.updated for o, r in zip(outs, rejected) if r)
            assert pipe.rejected['outlier'] == int(rejected.sum())
            share_good = float(rejected[good].mean())
            print(filt, 'good samples gated', share_good)
            assert share_good <= 0.005, share_good
            assert pipe.inflations == 0
    assert rmse['gated'] <= 1.05 * rmse['clean'], rmse
    assert rmse['ungated'] > 1.2 * rmse['clean'], rmse       # the gate is what helps
    print(filt, 'RMSE gated / clean', rmse['gated'] / rmse['clean'], 'ungated / clean',
          rmse['ungated'] / rmse['clean'])
    if filt != 'mkf_aug':
        return
    # the mkf's figure (see the docstring): far more good samples gated
    mkf = EstimationPipeline(m, PipelineConfig(filter='mkf', nis_gate=GATE))
    outs = _feed(mkf, stamps, sim.u, vel)
    share_mkf = float(np.mean([o.rejected == 'outlier' for o, g in zip(outs, good) if g]))
    assert share_mkf > 0.01, share_mkf


@pytest.mark.parametrize('filt', ['mkf', 'mkf_aug', 'imm'])
def test_a_gated_sample_is_exactly_a_predict_only_step(filt: str) -> None:
    """The gate undoes the step it tried: the result is that of a sample without velocity."""
    N = 300 if filt == 'imm' else 600
    m, sim = _xaxis(N)
    idx, y = _with_outliers(m, sim, 0.02, 30.0, seed=7)
    gated = EstimationPipeline(m, PipelineConfig(filter=filt, nis_gate=GATE))
    stamps = T0 + np.arange(N) * gated.period_ns
    outs = _feed(gated, stamps, sim.u, y / m.velocity_scale)
    rejected = [k for k, o in enumerate(outs) if o.rejected == 'outlier']
    assert set(idx) <= set(rejected)
    vel = y / m.velocity_scale
    vel[rejected] = math.nan
    plain = EstimationPipeline(m, PipelineConfig(filter=filt))
    ref = _feed(plain, stamps, sim.u, vel)
    for o, r in zip(outs, ref):
        np.testing.assert_array_equal(o.result.x, r.result.x)
        np.testing.assert_array_equal(o.result.P, r.result.P)
        assert o.result.updated == r.result.updated


def _step_change(m, N: int, k0: int, jump: float, seed: int = 0):
    """The plant with its L2 state knocked by ``jump`` at sample k0 (y steps by ≈ 150σ)."""
    u = excitation_input(m.excitation, N)
    plant = Plant(m, seed=seed)
    y = np.empty(N)
    x = np.empty((N, m.n))
    for k in range(N):
        if k == k0:
            plant.x = plant.x + np.r_[np.zeros(m.n1), np.full(m.n2, jump)]
        y[k], x[k], *_ = plant.step(float(u[k]))
    return u, y, x


@pytest.mark.parametrize('filt', ['mkf', 'mkf_aug'])
def test_the_gate_inflates_P_after_50_rejections_instead_of_locking_out(filt: str) -> None:
    """A step change in the plant output (its L2 state knocked: y jumps by ≈ 150σ) at k0.

    With the gate every sample after k0 is first an outlier; after 50 in a row P is
    inflated (so that the sample's ν²/S is the gate) and the sample used: the RMS L2 error
    over the next 50 samples is within 2× its steady value (measured 1.32× mkf, 1.08×
    mkf_aug).  Without that rule (``gate_limit`` = 10⁹) the filter locks out until the
    knock has decayed into the gate: 161 (mkf) and 128 (mkf_aug) rejections in a row, and
    59× and 73× the steady error over the same 50 samples.
    """
    N, k0 = 2600, 2000
    m = load_model('xaxis')
    u, y, x_true = _step_change(m, N, k0, jump=5.0)
    stamps = T0 + np.arange(N) * 20_000_000
    runs = {}
    for limit in (50, 10 ** 9):
        pipe = EstimationPipeline(m, PipelineConfig(filter=filt, nis_gate=GATE, gate_limit=limit))
        outs = _feed(pipe, stamps, u, y / m.velocity_scale)
        x, P = _stack(outs)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
        rejected = np.array([o.rejected == 'outlier' for o in outs])
        in_a_row = int(np.argmax(~rejected[k0:]))
        e = _l2_err(x, x_true, m.n1)
        steady = float(np.sqrt(np.mean(e[500:k0] ** 2)))
        window = float(np.sqrt(np.mean(e[k0 + 50:k0 + 100] ** 2)))
        runs[limit] = (in_a_row, window / steady, pipe.inflations)
    in_a_row, ratio, inflations = runs[50]
    assert (in_a_row, inflations) == (50, 1), runs
    assert ratio <= 2.0, runs
    locked_in_a_row, locked_ratio, locked_inflations = runs[10 ** 9]
    assert locked_in_a_row >= 100 and locked_ratio > 10.0 and locked_inflations == 0, runs


# --------------------------------------------------------------------------- item 7


def _health(P: np.ndarray) -> tuple[float, float]:
    """(asymmetry relative to max |P|, smallest eigenvalue relative to ‖P‖₂)."""
    scale = float(np.max(np.abs(P)))
    asym = float(np.max(np.abs(P - P.T))) / scale if scale else 0.0
    ev = np.linalg.eigvalsh(0.5 * (P + P.T))
    big = float(np.max(np.abs(ev)))
    return asym, (float(ev[0]) / big if big else 0.0)


def _assert_healthy(P: np.ndarray, what: str) -> None:
    assert np.all(np.isfinite(P)), what
    asym, low = _health(P)
    assert asym <= 1e-12, (what, asym)
    assert low >= -1e-12, (what, low)


def _assert_all_healthy(Ps: np.ndarray, xs: np.ndarray) -> None:
    """A run's (N, n, n) covariances and (N, n) states: all finite, every P symmetric to
    1e-12 relative, its smallest eigenvalue ≥ −1e-12 ‖P‖ (the soaks' check)."""
    assert np.all(np.isfinite(Ps)) and np.all(np.isfinite(xs))
    scale = np.max(np.abs(Ps), axis=(1, 2))
    asym = np.max(np.abs(Ps - Ps.transpose(0, 2, 1)), axis=(1, 2))
    assert np.all(asym <= 1e-12 * scale)
    ev = np.linalg.eigvalsh(Ps)
    assert np.all(ev[:, 0] >= -1e-12 * np.abs(ev).max(axis=1))


def _random_model(rng: np.random.Generator, n1: int, n2: int, q: float, r: float, p0: float,
                  full: bool) -> SandwichModel:
    def stable(n: int) -> np.ndarray:
        A = rng.normal(size=(n, n))
        rho = float(np.max(np.abs(np.linalg.eigvals(A))))
        return A * (rng.uniform(0.0, 0.99) / rho if rho > 0 else 1.0)

    def cov(scale: float, definite: bool) -> np.ndarray:
        n = n1 + n2
        if not full:
            return scale * np.eye(n)
        G = rng.normal(size=(n, n))
        M = G @ G.T
        M = M / float(np.max(np.linalg.eigvalsh(M))) * scale       # largest eigenvalue = scale
        return M + (scale * 1e-6 * np.eye(n) if definite else 0.0)

    return SandwichModel(
        name='random', sample_time=0.01, velocity_scale=1.0,
        A11=stable(n1), B11=rng.normal(size=n1), C1=rng.normal(size=n1),
        backlash=Backlash(m1=float(rng.uniform(0.5, 2.0)), m2=float(rng.uniform(0.5, 2.0)),
                          D1=float(rng.uniform(1e-3, 1.0)), D2=float(rng.uniform(1e-3, 1.0))),
        A22=stable(n2), B22=rng.normal(size=n2), C2=rng.normal(size=n2),
        Q=cov(q, False), R=r, x0=np.zeros(n1 + n2),
        P0=cov(p0, True))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n1=st.integers(1, 3), n2=st.integers(1, 3), seed=st.integers(0, 2 ** 32 - 1),
       log_q=st.floats(-12, 6), log_r=st.floats(-12, 6), log_p0=st.floats(-12, 6),
       full=st.booleans(), mode=st.sampled_from(SwitchedKalmanFilter.MODES),
       reference=st.booleans())
def test_P_stays_symmetric_psd_and_finite_over_models_noise_and_zone_switching(
        n1, n2, seed, log_q, log_r, log_p0, full, mode, reference) -> None:
    """After every step: P symmetric to 1e-12 relative, smallest eigenvalue ≥ −1e-12 ‖P‖,
    all finite — for random stable models of orders 1–3 + 1–3, Q, R, P0 from 1e-12 to 1e6
    (scaled identity or full), random zone switching (the oracle told random zones; the
    others switching on random inputs and measurements), the fast step and the numpy
    reference; and the pipeline's health check (PSD test every step) never fires on them."""
    rng = np.random.default_rng(seed)
    m = _random_model(rng, n1, n2, 10.0 ** log_q, 10.0 ** log_r, 10.0 ** log_p0, full)
    est = SwitchedKalmanFilter(m, mode, reference=reference)
    N = 60
    u = rng.normal(size=N) * 3.0
    y = rng.normal(size=N) * 3.0
    y[rng.random(N) < 0.1] = math.nan                   # some predict-only steps
    zones = rng.integers(1, 4, N)
    v_prev = rng.normal(size=N)
    for k in range(N):
        truth = Truth(int(zones[k]), float(v_prev[k])) if mode == 'oracle' else None
        r = est.step(float(u[k]), None if math.isnan(y[k]) else float(y[k]), truth)
        _assert_healthy(r.P, f'P[k|k] at step {k}')
        _assert_healthy(est.P, f'P[k+1|k] at step {k}')
        assert np.all(np.isfinite(r.x)) and np.all(np.isfinite(est.x))
        assert fast.psd_ok(r.P)
    if mode != 'oracle':
        pipe = EstimationPipeline(m, PipelineConfig(filter=mode, psd_every=1))
        for k in range(N):
            pipe.process(T0 + k * pipe.period_ns, float(u[k]), float(y[k]))
        assert pipe.rejected['unhealthy'] == 0 and pipe.resets == 0


def test_a_million_steps_keep_P_healthy() -> None:
    """The 10⁶-step soak, on the whole-sequence kernels (numba if installed, else the
    generated scalar loop): ``mkf`` on xaxis (a 20 000-sample plant run, tiled) and the
    oracle told a random zone at every step.  Every step's P[k|k] finite, symmetric, with
    smallest eigenvalue ≥ −1e-12 ‖P‖ (measured: exactly symmetric, all eigenvalues > 0)."""
    m, sim = _xaxis(20_000)
    chunk, chunks = 100_000, 10
    U = np.tile(sim.u, chunk // 20_000)
    Y = np.tile(sim.y, chunk // 20_000)
    rng = np.random.default_rng(11)
    for mode in ('mkf', 'oracle'):
        est = SwitchedKalmanFilter(m, mode)
        x, P, op, vp = est.x, est.P, est.o_prev, est.v_prev
        zones_seen = np.zeros(4, dtype=np.int64)
        for _ in range(chunks):
            zones = v_true = None
            if mode == 'oracle':
                zones = rng.integers(1, 4, chunk)
                v_true = rng.normal(size=chunk)
            out = fast.run_sequence(est._spec, mode, x, P, op, vp, U, Y, zones=zones,
                                    v_true_prev=v_true, scalar=est._scalar)
            x, P, op, vp = out.x, out.P, out.o_prev, out.v_prev
            _assert_all_healthy(out.result.P, out.result.x)
            zones_seen += np.bincount(out.result.zone, minlength=4)
        assert min(zones_seen[1:]) > 0.2 * chunk * chunks, zones_seen   # all zones, often


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n1=st.integers(1, 3), n2=st.integers(1, 3), seed=st.integers(0, 2 ** 32 - 1),
       log_q=st.floats(-12, 6), log_r=st.floats(-12, 6), log_p0=st.floats(-12, 6),
       full=st.booleans(), backend=st.sampled_from(['auto', 'python']))
def test_the_imm_keeps_P_healthy_over_models_and_noise(n1, n2, seed, log_q, log_r, log_p0,
                                                       full, backend) -> None:
    """The node's default filter under the same draws as the paper's filters above (its C
    step where it builds, and the numpy step): after every step the mixture's P[k|k]
    symmetric to 1e-12 relative, smallest eigenvalue ≥ −1e-12 ‖P‖, x̂, P, v̂ and the zone
    probabilities finite, and the pipeline's health check (PSD test every step) never fires
    (measured beforehand on 1000 draws of each backend: none unhealthy)."""
    rng = np.random.default_rng(seed)
    m = _random_model(rng, n1, n2, 10.0 ** log_q, 10.0 ** log_r, 10.0 ** log_p0, full)
    est = make_estimator('imm', m) if backend == 'auto' else IMMEstimator(m, backend='python')
    N = 60
    u = rng.normal(size=N) * 3.0
    y = rng.normal(size=N) * 3.0
    y[rng.random(N) < 0.1] = math.nan                   # some predict-only steps
    for k in range(N):
        r = est.step(float(u[k]), None if math.isnan(y[k]) else float(y[k]))
        _assert_healthy(r.P, f'P[k|k] at step {k}')
        assert np.all(np.isfinite(r.x)) and math.isfinite(r.v)
        p = est.zone_probabilities                      # type: ignore[attr-defined]
        assert np.all(np.isfinite(p)) and abs(float(np.sum(p)) - 1.0) <= 1e-12
        assert fast.psd_ok(r.P)
    pipe = EstimationPipeline(m, PipelineConfig(filter='imm', psd_every=1))
    for k in range(N):
        pipe.process(T0 + k * pipe.period_ns, float(u[k]), float(y[k]))
    assert pipe.rejected['unhealthy'] == 0 and pipe.resets == 0


def test_a_million_imm_steps_keep_P_healthy() -> None:
    """The 10⁶-step soak of the node's default filter, through its whole-sequence run (the
    C step where it builds): the X axis at the middle noise (a 20 000-sample plant run,
    tiled).  Every step's P[k|k] finite, symmetric to 1e-12 relative, smallest eigenvalue
    ≥ −1e-12 ‖P‖; every zone often."""
    m, sim = _xaxis(20_000)
    chunk, chunks = 100_000, 10
    U = np.tile(sim.u, chunk // 20_000)
    Y = np.tile(sim.y, chunk // 20_000)
    est = make_estimator('imm', m)
    zones_seen = np.zeros(4, dtype=np.int64)
    for _ in range(chunks):
        out = est.run(U, Y)
        _assert_all_healthy(out.P, out.x)
        assert np.all(np.isfinite(out.zone_probabilities))  # type: ignore[attr-defined]
        zones_seen += np.bincount(out.zone, minlength=4)
    assert est.k == chunk * chunks                      # type: ignore[attr-defined]
    assert min(zones_seen[1:]) > 0.2 * chunk * chunks, zones_seen   # all zones, often


def _indefinite_like(P: np.ndarray) -> np.ndarray:
    """P with its smallest eigenvalue made −(largest) (still finite and symmetric)."""
    ev, V = np.linalg.eigh(P)
    ev[0] = -ev[-1]
    Q = (V * ev) @ V.T
    return 0.5 * (Q + Q.T)


@pytest.mark.parametrize(('fault', 'psd_every', 'k0'), [
    ('nan', 16, 200), ('indefinite', 16, 207), ('indefinite', 1, 200)])
def test_a_failed_health_check_resets_the_filter_instead_of_publishing_garbage(
        fault: str, psd_every: int, k0: int) -> None:
    """A corrupted covariance (NaN, or finite and symmetric but indefinite) is caught: the
    filter is re-initialised, counted as ``unhealthy`` (the node reports it as ERROR), and
    what is published stays finite.  Non-finite and asymmetric P are tested on every step;
    positive semi-definiteness every ``psd_every`` steps (default 16: +0.4 µs per sample
    against +6 µs for every step, measured; step 208 is one of the tested ones).  A one-off
    indefinite prior heals by itself within 1–2 steps (Q and the update; measured), so the
    PSD test is for a persistent fault.  The bulk path (process_many) resets at the same
    sample as process."""
    N = 400
    m, sim = _xaxis(N)
    vel = sim.y / m.velocity_scale
    cfg = PipelineConfig(psd_every=psd_every)
    results = []
    for bulk in (False, True):
        pipe = EstimationPipeline(m, cfg)
        stamps = T0 + np.arange(N) * pipe.period_ns
        if bulk:
            pipe.process_many(stamps[:k0], sim.u[:k0], vel[:k0])
        else:
            _feed(pipe, stamps[:k0], sim.u[:k0], vel[:k0])
        P = pipe.estimator.P
        pipe.estimator.P = np.full_like(P, math.nan) if fault == 'nan' else _indefinite_like(P)
        if bulk:
            b = pipe.process_many(stamps[k0:], sim.u[k0:], vel[k0:],
                                  snapshots=range(N - k0))
            xs, Ps = b.x, b.P
            unhealthy = [c.rejected.get('unhealthy', 0) for c in b.snapshots]
        else:
            outs, unhealthy = [], []
            for s, a, v in zip(stamps[k0:], sim.u[k0:], vel[k0:]):
                outs.append(pipe.process(int(s), float(a), float(v)))
                unhealthy.append(pipe.rejected['unhealthy'])
            xs, Ps = _stack(outs)
        assert np.all(np.isfinite(xs)) and np.all(np.isfinite(Ps))
        assert (pipe.rejected['unhealthy'], pipe.resets) == (1, 1)
        caught = unhealthy.index(1)                        # the sample the reset happened at
        assert caught == 0
        # the filter restarted from x̂0, P0 on that very sample
        fresh = make_estimator('mkf', m).step(float(sim.u[k0 + caught]),
                                              float(vel[k0 + caught]) * m.velocity_scale)
        np.testing.assert_allclose(xs[caught], fresh.x, rtol=1e-12, atol=1e-9)
        assert fast.psd_ok(Ps[-1])
        results.append((xs, Ps, _counters(pipe), caught))
    np.testing.assert_array_equal(results[0][0], results[1][0])
    assert results[0][2:] == results[1][2:]


def test_psd_check_is_the_eigenvalue_criterion_and_both_forms_agree() -> None:
    """``fast.psd_ok`` (per step) and ``pipeline._psd_rows`` (bulk) give the same answer on
    every matrix, and it is λ_min > −1e-12 · max diag P (so ≥ −1e-12 ‖P‖ when it passes)."""
    rng = np.random.default_rng(4)
    mats, want = [], []
    for n in (1, 2, 4, 6):
        for _ in range(60):
            V, _ = np.linalg.qr(rng.normal(size=(n, n)))
            ev = 10.0 ** rng.uniform(-12, 6, n)
            c = float(rng.choice([0.0, 0.5, 2.0, 1e3])) if n > 1 else 0.0
            if n > 1:
                ev[0] = 0.0                                  # singular, then pushed below 0
            P = (V * ev) @ V.T
            delta = 1e-12 * float(np.max(np.diag(P)))
            P = P - c * delta * np.outer(V[:, 0], V[:, 0])   # λ_min = −c δ
            P = 0.5 * (P + P.T)
            mats.append(P)
            want.append(c < 1.0)
    answers = [fast.psd_ok(P) for P in mats]
    for n in (1, 2, 4, 6):
        sel = [k for k, P in enumerate(mats) if P.shape[0] == n]
        assert _psd_rows(np.array([mats[k] for k in sel])).tolist() == [answers[k] for k in sel]
    wrong = [(k, w) for k, (a, w) in enumerate(zip(answers, want)) if a != w]
    assert not wrong, wrong
    assert not fast.psd_ok(np.full((3, 3), math.nan))


# --------------------------------------------------------------------------- item 8


def _nis_figures(nis: np.ndarray) -> tuple[float, float]:
    """(time-averaged NIS, share of per-sample NIS inside the χ²₁ 95 % band)."""
    lo = NormalDist().inv_cdf(0.5125) ** 2               # χ²₁ 2.5 % = 0.000982
    hi = NormalDist().inv_cdf(0.9875) ** 2               # χ²₁ 97.5 % = 5.0239
    return float(np.mean(nis)), float(np.mean((nis >= lo) & (nis <= hi)))


def test_consistency_over_50_monte_carlo_runs() -> None:
    """50 runs × 2000 samples, xaxis at the middle noise (Q = 1e-4 I, R = 1e-3), the filter's
    noise equal to the simulation's; every sample counted (no burn-in).

    Consistent, and tested: the oracle (mean NIS 0.996, 94.9 % in band), ``mkf_aug``
    (0.992, 94.8 %) and the node's default ``imm`` (0.988, 95.0 %; its C step, 0.2 s for
    the 100 000 samples, where the numpy step takes 60 s).
    Not consistent: the MKF (1.46, 91.1 %): it carries v̂[k−1] as if exact, with no variance,
    so the innovations also hold B22 (v − v̂) — its NIS is 1.03 where |v̂ − v| < 0.01 and 1.9
    where it is 0.01–0.05 (half the samples each); the conventional KF (17.7, 17.6 %).
    """
    m = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    runs, N = 50, 2000
    u = excitation_input(m.excitation, N)
    sims = [simulate(m, u, seed=s) for s in range(runs)]
    U = np.array([s.u for s in sims])
    Y = np.array([s.y for s in sims])
    Z = np.array([s.zone for s in sims])
    V = np.array([s.v for s in sims])
    figures = {}
    for mode in ('oracle', 'mkf', 'kf'):
        b = fast.run_batch(m, mode, U, Y, truth=(Z, V) if mode == 'oracle' else None)
        figures[mode] = _nis_figures(b.innovation ** 2 / b.innovation_var)
    nis = []
    for s in sims:
        r = make_estimator('mkf_aug', m).run(s.u, s.y)
        nis.append(r.nis)
    figures['mkf_aug'] = _nis_figures(np.array(nis))
    figures['imm'] = _nis_figures(np.array([make_estimator('imm', m).run(s.u, s.y).nis
                                            for s in sims]))
    print(figures)
    for name in ('oracle', 'mkf_aug', 'imm'):
        mean, share = figures[name]
        assert 0.97 <= mean <= 1.03, (name, figures)
        assert 0.94 <= share <= 0.96, (name, figures)
    assert figures['mkf'][0] > 1.2 and figures['mkf'][1] < 0.94, figures   # see the docstring
    assert figures['kf'][0] > 5.0, figures


# --------------------------------------------------------------------------- item 9


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'R': math.nan}, r'^R: expected a finite number > 0, found nan'),
    ({'R': -1e-3}, r'^R: expected a finite number > 0, found -0\.001'),
    ({'R': '1e-3'}, r"^R: expected a finite number > 0, found '1e-3'"),
    ({'R': True}, r'^R: expected a finite number > 0, found True'),
    ({'Q': math.nan}, r'^Q: expected finite values'),
    ({'Q': -1.0}, r'^Q: expected positive semi-definite'),
    ({'Q': [1e-4, -1e-4]}, r'^Q: expected positive semi-definite'),
    ({'Q': [[1.0, 2.0], [2.0, 1.0]]}, r'^Q: expected positive semi-definite'),
    ({'Q': [[1.0, 0.5], [0.0, 1.0]]}, r'^Q: expected a symmetric matrix'),
    ({'Q': 'big'}, r"^Q: expected a number, a list of numbers or a square matrix, found 'big'"),
    ({'Q': [[1.0, 0.0, 0.0]]}, r'^Q: expected a number, a list of numbers or a square matrix'),
    ({'Q': [1.0, [2.0]]}, r'^Q: expected a number, a list of numbers or a square matrix'),
    ({'P0': 0.0}, r'^P0: expected positive definite'),
    ({'P0': [[1.0, 0.0], [0.0, -1.0]]}, r'^P0: expected positive definite'),
    ({'P0': math.inf}, r'^P0: expected finite values'),
    ({'x0': [0.0, math.nan]}, r'^x0: expected n ≥ 1 finite numbers'),
    ({'x0': 'zero'}, r"^x0: expected n ≥ 1 finite numbers, found 'zero'"),
])
def test_bad_filter_config_values_are_refused_when_built(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        FilterConfig(**kwargs)


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'Q': [1e-4] * 3}, r'^Q: expected a number, a list of 4 or a 4x4 matrix, found shape \(3,\)'),
    ({'Q': np.eye(5).tolist()}, r'^Q: expected a number, a list of 4 or a 4x4 matrix'),
    ({'P0': [1.0, 1.0]}, r'^P0: expected a number, a list of 4 or a 4x4 matrix'),
    ({'x0': [0.0, 0.0]}, r'^x0: expected 4 finite numbers, found \[0\.0, 0\.0\]'),
])
def test_filter_config_of_the_wrong_length_for_the_model_is_refused(kwargs: dict,
                                                                    match: str) -> None:
    m = load_model('xaxis')
    cfg = FilterConfig(**kwargs)                # fine on its own: the length needs the model
    with pytest.raises(ConfigError, match=match):
        make_estimator('mkf', m, cfg)
    with pytest.raises(ConfigError, match=match):
        EstimationPipeline(m, PipelineConfig(filter_config=cfg))


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'filter': 'ukf'}, r"^filter: expected one of mkf, .*found 'ukf'"),
    ({'filter': 'oracle'}, r"^filter: expected one of .*found 'oracle'"),
    ({'filter': 3}, r'^filter: expected one of .*found 3'),
    ({'filter_config': {'R': 1e-3}}, r"^filter_config: expected a FilterConfig, found \{'R'"),
    ({'gap_factor': math.nan}, r'^gap_factor: expected a finite number > 1, found nan'),
    ({'gap_factor': 0.5}, r'^gap_factor: expected a finite number > 1, found 0\.5'),
    ({'gap_factor': '2'}, r"^gap_factor: expected a finite number > 1, found '2'"),
    ({'gap_factor': True}, r'^gap_factor: expected a finite number > 1, found True'),
    ({'max_fill': -1}, r'^max_fill: expected an integer ≥ 0, found -1'),
    ({'max_fill': 2.5}, r'^max_fill: expected an integer ≥ 0, found 2\.5'),
    ({'max_fill': '10'}, r"^max_fill: expected an integer ≥ 0, found '10'"),
    ({'nis_gate': -1.0}, r'^nis_gate: expected None, 0 \(no gate\) or a finite number > 0'),
    ({'nis_gate': math.nan}, r'^nis_gate: expected .*found nan'),
    ({'nis_gate': math.inf}, r'^nis_gate: expected .*found inf'),
    ({'nis_gate': 'high'}, r"^nis_gate: expected .*found 'high'"),
    ({'gate_limit': 0}, r'^gate_limit: expected an integer ≥ 1, found 0'),
    ({'gate_limit': 50.0}, r'^gate_limit: expected an integer ≥ 1, found 50\.0'),
    ({'psd_every': -16}, r'^psd_every: expected an integer ≥ 0, found -16'),
])
def test_bad_pipeline_config_values_are_refused_when_built(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        PipelineConfig(**kwargs)


def test_good_pipeline_config_values_pass() -> None:
    cfg = PipelineConfig(filter='mkf_aug', filter_config=FilterConfig(Q=1e-4, R=1e-3),
                         gap_factor=np.float64(2.0), max_fill=np.int64(10), nis_gate=0,
                         gate_limit=5, psd_every=0)
    assert EstimationPipeline(load_model('xaxis'), cfg)._gate == 0.0     # 0: no gate


_GOOD = load_model('xaxis').to_dict()


def _with(path: str, value) -> dict:
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in _GOOD.items()}
    head, _, tail = path.partition('.')
    if tail:
        data[head][tail] = value
    else:
        data[head] = value
    return data


@pytest.mark.parametrize(('path', 'value', 'match'), [
    ('sample_time', math.nan, r'^sample_time: expected a finite number > 0, found nan'),
    ('sample_time', -0.02, r'^sample_time: expected a finite number > 0, found -0\.02'),
    ('sample_time', '20 ms', r"^sample_time: expected a number > 0, found '20 ms'"),
    ('velocity_scale', 0, r'^velocity_scale: expected a finite number > 0, found 0'),
    ('backlash.m1', math.inf, r'^backlash\.m1: expected a finite number > 0, found inf'),
    ('backlash.D2', -0.1, r'^backlash\.D2: expected a finite number > 0, found -0\.1'),
    ('backlash.m2', True, r'^backlash\.m2: expected a number > 0, found True'),
    ('backlash.D1', 10 ** 400, r'^backlash\.D1: expected a finite number > 0, found 1000'),
    ('noise.R', -1e-3, r'^noise\.R: expected a finite number > 0, found -0\.001'),
    ('noise.Q', [[1e-4, 1.0, 0, 0], [1.0, 1e-4, 0, 0], [0, 0, 1e-4, 0], [0, 0, 0, 1e-4]],
     r'^noise\.Q: expected positive semi-definite, found smallest eigenvalue'),
    ('noise.Q', [1e-4, 1e-4, math.nan, 1e-4], r'^noise\.Q: expected finite values'),
    ('noise.Q', [1e-4] * 3, r'^noise\.Q: expected a number, a list of 4 or a 4x4 matrix'),
    ('L1.B', [0.1, 0.2, 0.3], r'^L1\.B: expected shape \(2,\), found \(3,\)'),
    ('L1.A', [[0.0, 1.0], [0.4, math.nan]], r'^L1\.A: expected finite values'),
    ('L1.A', [[0.0, 1.0, 2.0], [0.4, 0.1, 0.0]], r'^L1\.A: expected a square matrix'),
    ('L2.C', 'x21', r"^L2\.C: expected a list of numbers, found 'x21'"),
    ('L2.A', [[10 ** 400, 0.0], [0.0, 0.5]], r'^L2\.A: expected a numeric matrix'),
    ('initial.x', [0.0, 0.0], r'^initial\.x: expected shape \(4,\), found \(2,\)'),
    ('initial.P', 0.0, r'^initial\.P: expected positive definite'),
    ('name', ['x'] * 1000, r'^name: expected a non-empty string, found \[.*… \(5000 characters\)$'),
])
def test_bad_model_values_are_refused_naming_the_key(path: str, value, match: str) -> None:
    with pytest.raises(ModelError, match=match):
        model_from_dict(_with(path, value))
