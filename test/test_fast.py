"""The fast kernels (sandwich_estimator.fast) against the numpy reference path, to 1e-12.

Random models of random orders, all four modes, missing measurements (NaN and None), the
printed gating of mkf_paper and the oracle's truth.  The numba cases are skipped where numba
is not importable; the pure-Python fallback is tested everywhere (SANDWICH_NO_NUMBA=1 forces
it where numba is installed).
"""

from __future__ import annotations

import copy
import math
import pickle
from typing import Any

import numpy as np
import pytest

from sandwich_estimator import cloop, fast
from sandwich_estimator.errors import ConfigError
from sandwich_estimator.filters import (
    FilterConfig,
    RunResult,
    SwitchedKalmanFilter,
    Truth,
    make_estimator,
)
from sandwich_estimator.model import Backlash, SandwichModel, load_model
from sandwich_estimator.pipeline import EstimationPipeline
from sandwich_estimator.plant import simulate

MODES = SwitchedKalmanFilter.MODES
HAVE_NUMBA = fast.have_numba()
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason='numba not importable')
HAVE_CC = cloop.loop() is not None
needs_cc = pytest.mark.skipif(not HAVE_CC, reason=f'no C loop: {cloop.why_not()}')
TOL = 1e-12


def _spd(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return q @ np.diag(rng.uniform(lo, hi, n)) @ q.T


def random_model(seed: int, n1: int | None = None, n2: int | None = None) -> SandwichModel:
    """A stable random model; orders drawn from 1–4 unless given."""
    rng = np.random.default_rng(seed)
    n1 = int(rng.integers(1, 5)) if n1 is None else n1
    n2 = int(rng.integers(1, 5)) if n2 is None else n2

    def stable(n: int) -> np.ndarray:
        A = rng.normal(size=(n, n))
        return A * rng.uniform(0.3, 0.95) / max(1e-9, float(np.max(np.abs(np.linalg.eigvals(A)))))

    n = n1 + n2
    return SandwichModel(
        name=f'random{seed}', sample_time=0.01, velocity_scale=1.0,
        A11=stable(n1), B11=rng.normal(size=n1), C1=rng.normal(size=n1),
        backlash=Backlash(*(float(v) for v in rng.uniform([0.5, 0.5, 0.01, 0.01],
                                                          [1.5, 1.5, 0.3, 0.3]))),
        A22=stable(n2), B22=rng.normal(size=n2), C2=rng.normal(size=n2),
        Q=_spd(rng, n, 1e-4, 1e-2), R=float(rng.uniform(1e-3, 1e-1)),
        x0=rng.normal(size=n), P0=_spd(rng, n, 0.1, 10.0))


def scenario(seed: int, N: int, model: SandwichModel | None = None):
    """(model, u, y, sim): a random walk input, 5 % of the measurements missing (NaN)."""
    m = model or random_model(seed)
    rng = np.random.default_rng(1000 + seed)
    u = np.cumsum(rng.normal(size=N)) * 0.3
    sim = simulate(m, u, seed=seed)
    y = sim.y.copy()
    y[rng.random(N) < 0.05] = np.nan
    if seed % 2:
        y[0] = np.nan              # the first update skipped: Δô = 0 exactly at k = 0
    return m, u, y, sim


def assert_runs_agree(got, want, *, exact: bool = False) -> None:
    """x to 1e-12 of the run's scale, P to 1e-12 of each step's scale, the rest exactly."""
    if exact:
        for field in ('x', 'P', 'v', 'innovation', 'innovation_var'):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
    xscale = 1.0 + float(np.max(np.abs(want.x)))
    assert float(np.max(np.abs(got.x - want.x))) <= TOL * xscale
    pscale = np.max(np.abs(want.P), axis=(1, 2))
    assert np.all(np.max(np.abs(got.P - want.P), axis=(1, 2)) <= TOL * pscale)
    vscale = 1.0 + float(np.max(np.abs(want.v)))
    assert float(np.max(np.abs(got.v - want.v))) <= TOL * vscale
    np.testing.assert_array_equal(np.isnan(got.innovation), np.isnan(want.innovation))
    ok = ~np.isnan(want.innovation)
    assert float(np.max(np.abs(got.innovation[ok] - want.innovation[ok]), initial=0.0)) <= TOL * (
        1.0 + float(np.max(np.abs(want.innovation[ok]), initial=0.0)))
    np.testing.assert_allclose(got.innovation_var, want.innovation_var, rtol=TOL, atol=0)
    np.testing.assert_array_equal(got.zone, want.zone)
    np.testing.assert_array_equal(got.updated, want.updated)


def reference_run(m: SandwichModel, mode: str, u, y, sim, config: FilterConfig | None = None):
    return SwitchedKalmanFilter(m, mode, config, reference=True).run(u, y, truth=sim.truth)


# --------------------------------------------------------------------------- step by step


@pytest.mark.parametrize('mode', MODES)
@pytest.mark.parametrize('seed', range(8))
def test_fast_step_equals_reference_step(seed: int, mode: str) -> None:
    m, u, y, sim = scenario(seed, 150)
    ref = SwitchedKalmanFilter(m, mode, reference=True)
    est = SwitchedKalmanFilter(m, mode)
    assert est._scalar is not None and ref._scalar is None
    truths = [Truth(int(z), float(vp)) for z, vp in zip(sim.zone, sim.v_prev)]
    steps_ref, steps = [], []
    for k in range(len(u)):
        yk = None if k == 7 else float(y[k])                 # None and NaN: predict only
        steps_ref.append(ref.step(float(u[k]), yk, truths[k]))
        steps.append(est.step(float(u[k]), yk, truths[k]))
    assert_runs_agree(RunResult.stack(steps, m.n), RunResult.stack(steps_ref, m.n))
    x, P = est.prior
    xr, Pr = ref.prior
    assert np.max(np.abs(x - xr)) <= TOL * (1 + np.max(np.abs(xr)))
    assert np.max(np.abs(P - Pr)) <= TOL * np.max(np.abs(Pr))
    assert est.o_prev == pytest.approx(ref.o_prev, rel=TOL, abs=TOL)
    assert est.v_prev == pytest.approx(ref.v_prev, rel=TOL, abs=TOL)
    assert est.k == ref.k == len(u)


def test_random_scenarios_exercise_every_branch() -> None:
    """The cases above switch zones, gate updates and miss measurements (else they prove little)."""
    zones: set[int] = set()
    gated = missing = 0
    for seed in range(8):
        m, u, y, sim = scenario(seed, 150)
        r = reference_run(m, 'mkf_paper', u, y, sim)
        zones |= set(reference_run(m, 'mkf', u, y, sim).zone.tolist())
        gated += int(np.sum(~r.updated & ~np.isnan(y)))
        missing += int(np.sum(np.isnan(y)))
    assert zones == {1, 2, 3}
    assert gated > 20 and missing > 20


# --------------------------------------------------------------------------- whole sequences


BACKENDS = ['scalar', 'python', pytest.param('numba-generic', marks=needs_numba),
            pytest.param('c', marks=needs_cc)]


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('mode', MODES)
@pytest.mark.parametrize('seed', range(4))
def test_run_sequence_backends_equal_reference(seed: int, mode: str, backend: str) -> None:
    N = 60 if backend == 'python' else 200
    m, u, y, sim = scenario(seed, N)
    want = reference_run(m, mode, u, y, sim)
    est = SwitchedKalmanFilter(m, mode)
    out = fast.run_sequence(est._spec, mode, est.x, est.P, est.o_prev, est.v_prev, u, y,
                            zones=sim.zone, v_true_prev=sim.v_prev, backend=backend,
                            scalar=est._scalar)
    assert_runs_agree(out.result, want)


@pytest.mark.parametrize('backend', ['python', pytest.param('numba-generic', marks=needs_numba),
                                     pytest.param('c', marks=needs_cc)])
@pytest.mark.parametrize('mode', MODES)
def test_generic_loop_is_bit_identical_to_the_generated_code(mode: str, backend: str) -> None:
    """The loop (any orders; in Python, numba and C) does the generated code's operations in
    the same order."""
    for seed in ((3, 4) if backend != 'c' else range(3, 15)):
        m, u, y, sim = scenario(seed, 80)
        est = SwitchedKalmanFilter(m, mode)
        args = (est._spec, mode, est.x, est.P, est.o_prev, est.v_prev, u, y)
        kw = {'zones': sim.zone, 'v_true_prev': sim.v_prev, 'scalar': est._scalar}
        a = fast.run_sequence(*args, backend='scalar', **kw)
        b = fast.run_sequence(*args, backend=backend, **kw)
        assert_runs_agree(b.result, a.result, exact=True)
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.P, b.P)
        assert (a.o_prev, a.v_prev) == (b.o_prev, b.v_prev)


@pytest.mark.parametrize('loop', [pytest.param('numba', marks=needs_numba),
                                  pytest.param('c', marks=needs_cc), 'scalar'])
@pytest.mark.parametrize('mode', MODES)
def test_filter_run_equals_reference_and_steps(mode: str, loop: str,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """SwitchedKalmanFilter.run routes through the kernels (the numba, the C or the scalar
    loop); step after run continues exactly."""
    numba_allowed = loop == 'numba'
    if not numba_allowed:
        monkeypatch.setenv('SANDWICH_NO_NUMBA', '1')
    if loop != 'c':
        monkeypatch.setenv('SANDWICH_NO_CC', '1')
    monkeypatch.setattr(fast, '_NUMBA', {} if not numba_allowed else fast._NUMBA)
    monkeypatch.setattr(fast, 'NUMBA_MIN_SAMPLES', 0)   # the compiled loop even for a short run
    monkeypatch.setattr(fast, 'C_MIN_SAMPLES', 0)
    monkeypatch.setattr(fast, 'MAX_UNROLLED_ORDER', 0)  # the generic one (no compile per order)
    assert fast.have_numba() == numba_allowed
    spec = SwitchedKalmanFilter(load_model('xaxis'), mode)._spec
    assert fast.auto_backend(spec, 240).startswith(loop)
    m, u, y, sim = scenario(5, 240)
    want = reference_run(m, mode, u, y, sim)
    est = SwitchedKalmanFilter(m, mode)
    got = est.run(u, y, truth=sim.truth)
    assert_runs_agree(got, want)
    stepper = SwitchedKalmanFilter(m, mode)
    truths = [Truth(int(z), float(vp)) for z, vp in zip(sim.zone, sim.v_prev)]
    steps = [stepper.step(float(uk), float(yk), t) for uk, yk, t in zip(u, y, truths)]
    assert_runs_agree(RunResult.stack(steps, m.n), got, exact=True)   # step = run, bit for bit
    np.testing.assert_array_equal(stepper.x, est.x)
    np.testing.assert_array_equal(stepper.P, est.P)
    if mode != 'oracle':                                            # run() continues from the state
        tail = est.run(u[:30], y[:30])
        for k in range(30):
            r = stepper.step(float(u[k]), float(y[k]))
            np.testing.assert_array_equal(r.x, tail.x[k])
    else:                                   # with the v before the block, the oracle too
        tail = est.run(u[:30], y[:30], truth=(sim.zone[:30], sim.v[:30], sim.v[-1]))
        vp = np.concatenate([[sim.v[-1]], sim.v[:29]])
        for k in range(30):
            r = stepper.step(float(u[k]), float(y[k]), Truth(int(sim.zone[k]), float(vp[k])))
            np.testing.assert_array_equal(r.x, tail.x[k])
            np.testing.assert_array_equal(r.P, tail.P[k])


@needs_cc
@pytest.mark.parametrize('orders', [(6, 6), (1, 9), (2, 2)])
def test_c_loop_is_bit_identical_at_higher_orders_and_long_runs(orders: tuple[int, int]) -> None:
    """Beyond the scalar code's orders against the generic loop in Python; at the X axis's
    orders over 20 000 samples against the generated code."""
    m = load_model('xaxis') if orders == (2, 2) else random_model(11, *orders)
    N = 20_000 if orders == (2, 2) else 60
    m, u, y, sim = scenario(6, N, m)
    for mode in MODES:
        est = SwitchedKalmanFilter(m, mode)
        args = (est._spec, mode, est.x, est.P, est.o_prev, est.v_prev, u, y)
        kw = {'zones': sim.zone, 'v_true_prev': sim.v_prev, 'scalar': est._scalar}
        a = fast.run_sequence(*args, backend='scalar' if orders == (2, 2) else 'python', **kw)
        b = fast.run_sequence(*args, backend='c', **kw)
        assert_runs_agree(b.result, a.result, exact=True)
        np.testing.assert_array_equal(a.result.zone, b.result.zone)
        np.testing.assert_array_equal(a.result.updated, b.result.updated)
        np.testing.assert_array_equal(a.P, b.P)
        assert (a.o_prev, a.v_prev) == (b.o_prev, b.v_prev)


@needs_cc
@pytest.mark.parametrize('orders', [(1, 1), (2, 3), (4, 4), (1, 9), (6, 6), (16, 16)])
def test_the_c_loop_for_fixed_orders_equals_the_generic_c_loop_bit_for_bit(
        orders: tuple[int, int]) -> None:
    """The loop compiled for the model's orders (rows of 4-double vectors, padded where the
    order is not a multiple of 4; up to MAX_ORDER_STATES) against the loop for any orders,
    every output of every sample, each mode, the truth's zones for the oracle."""
    n1, n2 = orders
    assert n1 + n2 <= cloop.MAX_ORDER_STATES
    fixed, generic = cloop.order_loop(n1, n2), cloop.loop()
    assert fixed is not None and generic is not None, cloop.why_not_order(n1, n2)
    m, u, y, sim = scenario(7, 400, random_model(12, n1, n2))
    spec = SwitchedKalmanFilter(m, 'mkf')._spec
    vprev = np.asarray(sim.v_prev, dtype=float)
    for mode in MODES:
        outs = []
        for loop in (fixed, generic):
            x, P = m.x0.copy(), np.triu(m.P0) + np.triu(m.P0, 1).T
            o = [np.empty((len(u), m.n)), np.empty((len(u), m.n, m.n)),
                 np.empty(len(u), dtype=np.int64), np.empty(len(u)), np.empty(len(u)),
                 np.empty(len(u)), np.empty(len(u), dtype=np.bool_)]
            end = loop(fast.MODE_CODES[mode], spec.A, spec.B, spec.C, spec.C1, spec.B22,
                       spec.eta1, spec.eta3, spec.Q, spec.R, spec.m1, spec.m2, spec.D1,
                       spec.D2, n1, x, P, 0.0, 0.0, np.ascontiguousarray(u),
                       np.ascontiguousarray(y), np.asarray(sim.zone, dtype=np.int64),
                       vprev, *o)
            outs.append((end, x, P, o))
        (e1, x1, P1, o1), (e2, x2, P2, o2) = outs
        assert e1 == e2
        for a, b in zip([x1, P1, *o1], [x2, P2, *o2]):
            np.testing.assert_array_equal(a, b, err_msg=f'{orders} {mode}')
    assert len(set(o2[2].tolist())) >= 2              # the zones switched (mkf's, last mode)
    with pytest.raises(ValueError, match='built for other orders'):
        fixed(0, spec.A, spec.B, spec.C, spec.C1, spec.B22, spec.eta1, spec.eta3, spec.Q,
              spec.R, spec.m1, spec.m2, spec.D1, spec.D2, n1 + 1, x1, P1, 0.0, 0.0,
              u[:3].copy(), y[:3].copy(), np.ones(3, dtype=np.int64), np.zeros(3),
              *[a[:3] for a in o1])


@needs_cc
def test_the_c_backend_takes_the_loop_for_the_orders_else_the_generic_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Up to MAX_ORDER_STATES states the c backend runs the loop compiled for the orders;
    beyond, or where that cannot be built, the loop for any orders, with the same numbers."""
    assert cloop.loop_for(6, 6) is cloop.order_loop(6, 6) is not None
    big = (cloop.MAX_ORDER_STATES - 5, 6)
    assert cloop.order_loop(*big) is None and cloop.loop_for(*big) is cloop.loop()
    assert f'takes 2 to {cloop.MAX_ORDER_STATES}' in (cloop.why_not_order(*big) or '')
    m, u, y, _ = scenario(4, 150, random_model(3, 3, 2))
    est = SwitchedKalmanFilter(m, 'mkf')
    args = (est._spec, 'mkf', est.x, est.P, est.o_prev, est.v_prev, u, y)
    a = fast.run_sequence(*args, backend='c')
    monkeypatch.setattr(cloop, 'order_loop', lambda n1, n2: None)
    assert cloop.loop_for(3, 2) is cloop.loop()
    b = fast.run_sequence(*args, backend='c')
    assert_runs_agree(b.result, a.result, exact=True)
    np.testing.assert_array_equal(a.P, b.P)


@needs_cc
def test_a_compiler_without_vector_types_leaves_the_c_backend_its_loop_for_any_orders(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """A compiler that cannot build the loop for the orders (here: one that refuses GCC's
    vector types) is a reason, and the c backend runs the loop for any orders instead,
    with the same numbers."""
    real = cloop.compiler()
    fake = tmp_path / 'cc'
    fake.write_text('#!/bin/sh\nfor a; do case "$a" in *.c) if grep -q vector_size "$a"; then '
                    'echo "error: vector_size is not supported" >&2; exit 1; fi;; esac; done\n'
                    f'exec {real} "$@"\n')
    fake.chmod(0o755)
    m, u, y, _ = scenario(3, 120, load_model('xaxis'))
    est = SwitchedKalmanFilter(m, 'mkf')
    args = (est._spec, 'mkf', est.x, est.P, est.o_prev, est.v_prev, u, y)
    want = fast.run_sequence(*args, backend='scalar', scalar=est._scalar)
    monkeypatch.setenv('CC', str(fake))
    monkeypatch.setenv('SANDWICH_CACHE_DIR', str(tmp_path / 'cache'))
    monkeypatch.setattr(cloop, '_STATE', {})
    monkeypatch.setattr(cloop, '_ORDER_STATE', {})
    assert cloop.order_loop(2, 2) is None
    assert 'vector_size is not supported' in (cloop.why_not_order(2, 2) or '')
    generic = cloop.loop()
    assert generic is not None and cloop.loop_for(2, 2) is generic
    got = fast.run_sequence(*args, backend='c')
    assert_runs_agree(got.result, want.result, exact=True)
    [lib] = (tmp_path / 'cache').rglob('*.so')
    assert lib.name.startswith('sandwich_cloop_') and not lib.name.startswith('sandwich_cloop_2_2')


def test_the_loop_for_fixed_orders_is_built_for_avx2_only_where_the_cpu_has_it() -> None:
    """-mavx2 only on an x86-64 CPU whose /proc/cpuinfo flags name avx2; the flags are
    part of the cache key, so a cache shared with an older CPU never hands it AVX2 code."""
    import os
    with_avx2 = 'processor\t: 0\nflags\t\t: fpu sse2 avx fma avx2 bmi2\n'
    without = 'processor\t: 0\nflags\t\t: fpu sse2 avx\n'
    assert cloop.cpu_has_avx2(with_avx2) and not cloop.cpu_has_avx2(without)
    assert not cloop.cpu_has_avx2('processor\t: 0\n')
    assert '-mavx2' not in cloop.order_flags(without)
    x86 = os.uname().machine in ('x86_64', 'AMD64')
    assert ('-mavx2' in cloop.order_flags(with_avx2)) == x86
    for flags in (cloop.order_flags(with_avx2), cloop.order_flags(without)):
        assert {'-O3', '-ffp-contract=off', '-fno-fast-math'} <= set(flags)
    if x86 and cloop.compiler():
        cc = cloop.compiler()
        assert cc is not None
        keys = {cloop._library(cc, 'src', 'stem', cloop.order_flags(c)) for c in (with_avx2, without)}
        assert len(keys) == 2


@needs_cc
def test_auto_keeps_numba_once_loaded_up_to_4_states_and_the_c_loop_beyond(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With numba loaded its loop written out for the orders is the faster up to 4 states
    (≈ 0.065 against 0.08 µs a step at the X axis's); beyond, the C loop for the orders
    (0.41 µs at 6+6 against the generic numba loop's 1.5)."""
    monkeypatch.setattr(fast, '_NUMBA', {'loop': object()})    # as if numba were loaded
    monkeypatch.setattr(fast, 'have_numba', lambda: True)
    small = SwitchedKalmanFilter(load_model('xaxis'), 'mkf')._spec
    big = SwitchedKalmanFilter(random_model(1, 6, 6), 'mkf')._spec
    assert fast.auto_backend(small, fast.C_MIN_SAMPLES) == 'numba'
    assert fast.auto_backend(big, fast.C_MIN_SAMPLES) == 'c'
    assert fast.auto_backend(big, 10) == 'c'                     # its loop is loaded now
    monkeypatch.setenv('SANDWICH_NO_CC', '1')
    assert fast.auto_backend(big, fast.C_MIN_SAMPLES) in ('numba', 'numba-generic')


def test_auto_takes_the_c_loop_for_long_runs_and_falls_back_without_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    m = load_model('xaxis')
    spec = SwitchedKalmanFilter(m, 'mkf')._spec
    loaded = fast._NUMBA.get('loop') is not None
    if HAVE_CC and not loaded:
        assert fast.auto_backend(spec, fast.C_MIN_SAMPLES) == 'c'
        assert cloop.loaded() and fast.auto_backend(spec, 10) == 'c'   # loaded: short runs too
    with monkeypatch.context() as mp:                                  # not yet loaded
        mp.setattr(cloop, 'loaded', lambda: False)
        assert fast.auto_backend(spec, fast.C_MIN_SAMPLES - 1) in ('scalar', 'numba')
    monkeypatch.setenv('SANDWICH_NO_CC', '1')
    assert cloop.loop() is None and cloop.why_not() == 'SANDWICH_NO_CC is set'
    assert fast.auto_backend(spec, fast.C_MIN_SAMPLES) != 'c'
    with pytest.raises(ConfigError, match='backend c: SANDWICH_NO_CC is set'):
        fast.run_sequence(spec, 'mkf', m.x0, m.P0, 0.0, 0.0, np.zeros(3), np.zeros(3), backend='c')


def test_a_c_loop_that_cannot_be_built_is_a_reason_not_an_error(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setattr(cloop, '_STATE', {})
    monkeypatch.setenv('SANDWICH_CACHE_DIR', str(tmp_path))
    monkeypatch.setenv('CC', 'false')                   # a "compiler" that always fails
    assert cloop.loop() is None
    assert 'could not be built' in (cloop.why_not() or '')
    assert not list(tmp_path.rglob('*.so')) and not list(tmp_path.rglob('*.tmp*'))
    monkeypatch.setattr(cloop, '_STATE', {})
    monkeypatch.setenv('CC', 'no-such-compiler-here')
    assert cloop.loop() is None and 'no C compiler' in (cloop.why_not() or '')


@needs_cc
def test_a_c_loop_that_is_not_bit_identical_is_rejected_once_built(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """The self-check run on every fresh build: the real loop passes; one that differs in
    the last bit of one output is set aside (``.rejected``) and never used."""
    good = cloop.loop()
    assert good is not None and cloop._self_check(good) == ''

    def off_by_one_ulp(*args: Any) -> tuple[float, float]:
        end = good(*args)
        args[-3][5] = np.nextafter(args[-3][5], np.inf)      # one innovation, one ulp
        return end
    monkeypatch.setattr(cloop, '_STATE', {})
    monkeypatch.setenv('SANDWICH_CACHE_DIR', str(tmp_path))
    monkeypatch.setattr(cloop, 'load', lambda lib: off_by_one_ulp)
    assert cloop.loop() is None
    assert 'not bit-identical: mode 0 differs' in (cloop.why_not() or '')
    [rejected] = tmp_path.rglob('*.rejected')
    assert not list(tmp_path.rglob('*.so'))
    monkeypatch.setattr(cloop, '_STATE', {})                   # another process: not rebuilt
    assert cloop.loop() is None and str(rejected) in (cloop.why_not() or '')


@needs_cc
def test_a_c_loop_for_fixed_orders_that_is_not_bit_identical_is_rejected(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """Its fresh build is checked on a random model of its own orders; one that is off by
    an ulp is set aside, and the c backend then runs the loop for any orders."""
    from sandwich_estimator.model import random_model as model_of_orders
    good = cloop.order_loop(3, 2)
    assert good is not None and cloop._self_check(good, model_of_orders(3, 2)) == ''

    def off_by_one_ulp(*args: Any) -> tuple[float, float]:
        end = good(*args)
        args[-3][5] = np.nextafter(args[-3][5], np.inf)
        return end
    generic = cloop.loop()
    monkeypatch.setattr(cloop, '_ORDER_STATE', {})
    monkeypatch.setenv('SANDWICH_CACHE_DIR', str(tmp_path))
    monkeypatch.setattr(cloop, 'load', lambda lib: off_by_one_ulp)
    assert cloop.order_loop(3, 2) is None
    assert 'orders 3+2' in (cloop.why_not_order(3, 2) or '')
    assert 'not bit-identical: mode 0 differs' in (cloop.why_not_order(3, 2) or '')
    assert [p.name.startswith('sandwich_cloop_3_2_') for p in tmp_path.rglob('*.rejected')] == [True]
    assert cloop.loop_for(3, 2) is generic is not None


@needs_numba
@pytest.mark.parametrize('orders', [(2, 2), (2, 1)])
def test_loop_compiled_for_the_orders_is_bit_identical(orders: tuple[int, int]) -> None:
    """The numba loop written out for fixed orders equals the generic loop bit for bit."""
    m = load_model('xaxis') if orders == (2, 2) else random_model(8, *orders)
    m, u, y, sim = scenario(3, 300, m)
    modes = MODES if orders == (2, 2) else ('mkf', 'oracle')
    for mode in modes:
        est = SwitchedKalmanFilter(m, mode)
        args = (est._spec, mode, est.x, est.P, est.o_prev, est.v_prev, u, y)
        kw = {'zones': sim.zone, 'v_true_prev': sim.v_prev, 'scalar': est._scalar}
        a = fast.run_sequence(*args, backend='numba-generic', **kw)
        b = fast.run_sequence(*args, backend='numba', **kw)
        assert_runs_agree(b.result, a.result, exact=True)
        np.testing.assert_array_equal(a.P, b.P)
        assert (a.o_prev, a.v_prev) == (b.o_prev, b.v_prev)
    assert fast.unrolled_ready(*orders)
    U = np.tile(u, (3, 1))
    Y = np.tile(y, (3, 1))
    a_b = fast.run_batch(m, 'mkf', U, Y, keep_P=True, backend='numba-generic')
    b_b = fast.run_batch(m, 'mkf', U, Y, keep_P=True, backend='numba')
    np.testing.assert_array_equal(a_b.x, b_b.x)
    np.testing.assert_array_equal(a_b.P, b_b.P)


def test_reference_vectors_through_the_fast_path() -> None:
    """The shared reference vectors hold for the fast path too (they test the reference)."""
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / 'shared' / 'vectors' / 'xaxis.csv'
    if not path.is_file():
        path = Path('/work/shared/vectors/xaxis.csv')
    if not path.is_file():
        pytest.skip('reference vectors not found')
    d = np.genfromtxt(path, delimiter=',', names=True)
    cfg = FilterConfig(Q=1e-4, R=1e-3, x0=[0.0] * 4, P0=1e6)
    m = load_model('xaxis')
    for mode in ('mkf', 'mkf_paper', 'kf'):
        want = np.column_stack([d[f'{mode}_{s}'] for s in ('x11', 'x12', 'x21', 'x22')])
        for est in (make_estimator(mode, m, cfg), SwitchedKalmanFilter(m, mode, cfg)):
            res = est.run(d['u'], d['y'])
            assert float(np.max(np.abs(res.x - want))) <= 1e-9 * max(1.0, float(np.max(np.abs(want))))
            np.testing.assert_array_equal(res.zone, d[f'{mode}_zone'].astype(int))


# --------------------------------------------------------------------------- more states, batches


def test_many_states_use_numpy_step_and_the_loop_for_run() -> None:
    m, u, y, sim = scenario(2, 120, random_model(2, 6, 6))
    assert m.n > fast.MAX_SCALAR_ORDER
    for mode in MODES:
        est = SwitchedKalmanFilter(m, mode)
        assert est._scalar is None
        want = reference_run(m, mode, u, y, sim)
        assert_runs_agree(est.run(u, y, truth=sim.truth), want)
        if HAVE_NUMBA:
            out = fast.run_sequence(est._spec, mode, m.x0, m.P0, fast.c1_dot(est._spec, m.x0), 0.0,
                                    u, y, zones=sim.zone, v_true_prev=sim.v_prev, backend='python')
            assert_runs_agree(out.result, want)


@pytest.mark.parametrize('backend', ['numpy', pytest.param('numba-generic', marks=needs_numba)])
@pytest.mark.parametrize('mode', MODES)
def test_run_batch_equals_reference(mode: str, backend: str) -> None:
    for seed in (0, 1, 6):
        m = random_model(seed)
        runs, N = 4, 120
        rng = np.random.default_rng(seed)
        U = np.cumsum(rng.normal(size=(runs, N)), axis=1) * 0.3
        sims = [simulate(m, U[r], seed=r) for r in range(runs)]
        Y = np.array([s.y for s in sims])
        Y[rng.random(Y.shape) < 0.05] = np.nan
        Y[1, 0] = np.nan
        truth = (np.array([s.zone for s in sims]), np.array([s.v for s in sims]))
        want = fast.run_batch(m, mode, U, Y, truth=truth, keep_P=True, backend='reference')
        got = fast.run_batch(m, mode, U, Y, truth=truth, keep_P=True, backend=backend)
        for r in range(runs):
            assert_runs_agree(_run_of(got, r), _run_of(want, r))
        lean = fast.run_batch(m, mode, U, Y, truth=truth, backend=backend)
        assert lean.P is None
        np.testing.assert_array_equal(lean.x, got.x)


def _run_of(batch: fast.BatchResult, r: int) -> RunResult:
    assert batch.P is not None
    return RunResult(x=batch.x[r], P=batch.P[r], zone=batch.zone[r], v=batch.v[r],
                     innovation=batch.innovation[r], innovation_var=batch.innovation_var[r],
                     updated=batch.updated[r])


def test_run_batch_checks_its_arguments() -> None:
    m = load_model('xaxis')
    U = np.zeros((2, 5))
    with pytest.raises(ConfigError, match='filter: expected one of'):
        fast.run_batch(m, 'nope', U, U)
    with pytest.raises(ConfigError, match='backend: expected one of'):
        fast.run_batch(m, 'mkf', U, U, backend='gpu')
    with pytest.raises(ValueError, match='same shape'):
        fast.run_batch(m, 'mkf', U, U[:, :3])
    with pytest.raises(ConfigError, match='oracle: needs truth'):
        fast.run_batch(m, 'oracle', U, U)
    with pytest.raises(ValueError, match='zone: expected 1, 2 or 3, found 0'):
        fast.run_batch(m, 'oracle', U, U, truth=(np.zeros((2, 5), dtype=int), U))
    with pytest.raises(ValueError, match='finite inputs'):
        fast.run_batch(m, 'mkf', U + np.nan, U)


# --------------------------------------------------------------------------- the filter object


def test_state_properties_round_trip_and_results_are_independent() -> None:
    m = load_model('xaxis')
    est = make_estimator('mkf', m)
    assert isinstance(est, SwitchedKalmanFilter) and not est.reference
    rng = np.random.default_rng(0)
    L = rng.normal(size=(4, 4))
    P = L @ L.T + np.eye(4)
    est.x = np.array([0.1, -0.2, 0.3, 0.4])
    est.P = P
    np.testing.assert_array_equal(est.x, [0.1, -0.2, 0.3, 0.4])
    np.testing.assert_array_equal(est.P, np.triu(P) + np.triu(P, 1).T)
    ref = SwitchedKalmanFilter(m, 'mkf', reference=True)
    ref.x, ref.P, ref.o_prev = est.x, est.P, est.o_prev
    results = [est.step(0.5, 0.01 * k) for k in range(150)]          # > one block of slots
    for k, r in enumerate(results[:3]):
        rr = ref.step(0.5, 0.01 * k)
        np.testing.assert_allclose(r.x, rr.x, rtol=TOL, atol=TOL)
    first = results[0].x.copy()
    results[0].x[:] = 99.0                                           # a result is its own copy
    results[0].P[:] = 99.0
    assert not np.shares_memory(results[1].x, results[0].x)
    assert not np.any(results[1].x == 99.0) and float(first[0]) != 99.0
    est.reset()
    np.testing.assert_array_equal(est.x, m.x0)
    np.testing.assert_array_equal(est.P, m.P0)
    assert est.k == 0 and est.v_prev == 0.0


def test_pickle_and_copy_keep_the_state() -> None:
    est = SwitchedKalmanFilter(load_model('paper_sim'), 'mkf_paper')
    for k in range(10):
        est.step(math.sin(k), 0.1)
    copies = (pickle.loads(pickle.dumps(est)), copy.deepcopy(est))
    a = est.step(0.3, 0.2)
    for other in copies:
        b = other.step(0.3, 0.2)
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.P, b.P)
        assert other.k == est.k


@pytest.mark.filterwarnings('ignore:invalid value encountered:RuntimeWarning')
def test_non_finite_input_takes_the_reference_path() -> None:
    m = load_model('xaxis')
    est, ref = SwitchedKalmanFilter(m, 'mkf'), SwitchedKalmanFilter(m, 'mkf', reference=True)
    for e in (est, ref):
        e.step(0.2, 0.1)
        e.step(math.nan, 0.1)
    np.testing.assert_array_equal(np.isnan(est.x), np.isnan(ref.x))
    u = np.array([0.1, math.inf, 0.2])
    a = SwitchedKalmanFilter(m, 'kf').run(u, np.zeros(3))
    b = SwitchedKalmanFilter(m, 'kf', reference=True).run(u, np.zeros(3))
    np.testing.assert_array_equal(np.isnan(a.x), np.isnan(b.x))


def test_oracle_errors_match_the_reference() -> None:
    m = load_model('xaxis')
    for ref in (False, True):
        est = SwitchedKalmanFilter(m, 'oracle', reference=ref)
        with pytest.raises(ConfigError, match='oracle: needs the true zone'):
            est.step(0.1, 0.2)
        with pytest.raises(ValueError, match='zone: expected 1, 2 or 3, found 0'):
            est.step(0.1, 0.2, Truth(0, 0.0))
        with pytest.raises(ConfigError, match='oracle: needs truth'):
            est.run(np.zeros(3), np.zeros(3))
        with pytest.raises(ValueError, match='zone: expected 1, 2 or 3, found 0'):
            SwitchedKalmanFilter(m, 'oracle', reference=ref).run(
                np.zeros(3), np.zeros(3), truth=(np.array([2, 0, 2]), np.zeros(3)))


def test_pipeline_uses_the_fast_step() -> None:
    m = load_model('xaxis')
    pipe = EstimationPipeline(m)
    assert isinstance(pipe.estimator, SwitchedKalmanFilter) and pipe.estimator._scalar is not None
    ref = SwitchedKalmanFilter(m, 'mkf', reference=True)
    period = round(m.sample_time * 1e9)
    for k in range(50):
        out = pipe.process((k + 1) * period, 0.5 * math.sin(0.1 * k), 0.0001 * k)
        rr = ref.step(0.5 * math.sin(0.1 * k), 0.0001 * k * m.velocity_scale)
        assert out is not None
        assert np.max(np.abs(out.result.x - rr.x)) <= 1e-9 * (1 + np.max(np.abs(rr.x)))
        assert out.result.zone == rr.zone


def test_generated_code_skips_the_models_zeros() -> None:
    est = SwitchedKalmanFilter(load_model('xaxis'), 'mkf')
    src = est._scalar.step_source
    assert '0.0*' not in src and '1.0*x' not in src
    compile(src, 'step', 'exec')


def test_healthy_answers_as_the_pipeline_check() -> None:
    m = load_model('xaxis')
    pipe = EstimationPipeline(m)
    est = SwitchedKalmanFilter(m, 'mkf')
    rng = np.random.default_rng(3)
    cases = []
    for k in range(40):
        r = est.step(float(np.sin(k)), 0.1 * k)
        cases.append(r)
        P = r.P.copy()
        i, j = rng.integers(0, 4, 2)
        for bad in (math.nan, math.inf, -math.inf, 1e308):
            Q = P.copy()
            Q[i, j] = bad
            cases.append(r._replace(P=Q))
            xb = r.x.copy()
            xb[i] = bad
            cases.append(r._replace(x=xb))
        for eps in (1e-12, 1e-6):                 # asymmetric below and above the 1e-9 limit
            Q = P.copy()
            Q[0, 1] += eps * float(np.max(np.abs(P)))
            cases.append(r._replace(P=Q))
        cases.append(r._replace(v=math.nan))
        cases.append(r._replace(P=np.full((4, 4), 1e308)))
    answers = [fast.healthy(c) for c in cases]
    assert answers == [pipe._healthy(c) for c in cases]
    assert True in answers and False in answers
