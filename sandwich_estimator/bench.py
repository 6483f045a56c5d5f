"""``sandwich bench``: the estimators' speed against peers, measured in one run (issue 6).

Sections (each a list of rows with median, spread and ratios):

* ``step``     per-sample cost of each estimator's step-by-step path (what the node calls),
  against FilterPy's ``KalmanFilter`` and a hand-written numpy Joseph step on the same
  linear model, and the pipeline the node wraps around it;
* ``sequence`` whole-sequence cost per sample (what bag processing calls): numba, the C
  loop (the ``c`` backend, :mod:`.cloop`) and the pure-Python fallback, against the numpy
  reference and the same C loop built for speed here (``cc -O3 -march=native``, the peer);
* ``batch``    Monte Carlo: cost per filter-step for a batch of 1000 runs;
* ``bag``      offline throughput of ``sandwich estimate`` on a one-hour bag it writes, against
  rosbags' own read + deserialize of that bag;
* ``live``     latency from the ``joint_states`` stamp to ``~/state`` received in another
  process, against a bare rclpy echo (in :data:`LIVE_ROUNDS` alternating blocks of each),
  inside a loopback-only network namespace;
* ``load``     (only when asked for: ``--only load`` or ``--only all``; issue 5 item 13)
  the simulator at 20× the model's rate into an ``mkf`` estimator process for 60 s, then
  8 axes (/axis1 … /axis8, the node's default ``imm``, the model's rate) each with its own
  estimator process; per case samples sent / received / lost, the estimators' own
  latency figures and their RSS over the run; ``imm``'s highest loss-free rate (20×,
  10×, 5×), and the rate the stock ``simulator_node`` timer reaches at 20×.

Timings are interleaved (every candidate once per repeat, in turn), so load from other
processes spreads over all of them; only ratios measured in the same run mean much.
FilterPy, numba and a C compiler are optional: a missing one gives a row "not measured".
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .cli import command

SECTIONS = ('step', 'sequence', 'batch', 'bag', 'live', 'load')
#: what runs without --only (``load`` takes ~3 minutes more: ask for it, or --only all)
DEFAULT_SECTIONS = ('step', 'sequence', 'batch', 'bag', 'live')

#: a bare echo slower than this (median, ms) means the machine was too loaded to judge latency
LIVE_SANE_ECHO_MS = 5.0

#: FilterPy's predict+update on this kind of machine when idle (issue 6's table), µs: a yardstick
#: for how much load from other processes slowed a run down
FILTERPY_IDLE_US = 19.0


@dataclass
class Row:
    """One measured (or not measured) figure."""

    section: str
    name: str
    unit: str                      #: 'us/step', 'us/filter-step', 'samples/s', 'ms', ...
    median: float | None = None
    lo: float | None = None        #: 10th percentile of the repeats
    hi: float | None = None        #: 90th percentile
    repeats: int = 0
    ratio: float | None = None     #: against ``ratio_to`` (how many times faster this row is)
    ratio_to: str = ''
    note: str = ''
    samples: list[float] = field(default_factory=list)

    def cells(self) -> list[str]:
        if self.median is None:
            return [self.name, '-', '-', self.unit, '-', self.note]
        ratio = '' if self.ratio is None else f'{_fmt(self.ratio)}× {self.ratio_to}'
        spread = ('' if self.lo is None or self.hi is None
                  else f'{_fmt(self.lo)}–{_fmt(self.hi)}')
        return [self.name, _fmt(self.median), spread, self.unit, ratio, self.note]


@dataclass
class Goal:
    """An issue-6 goal checked against the rows of the same run."""

    name: str
    target: str
    measured: str
    met: bool | None               #: None: not measured

    def cells(self) -> list[str]:
        state = 'not measured' if self.met is None else ('met' if self.met else 'MISSED')
        return [self.name, self.target, self.measured, state]


def _fmt(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return f'{v:g}'
    if abs(v) >= 1e5:
        return f'{v:,.0f}'
    if abs(v) >= 100:
        return f'{v:.0f}'
    if abs(v) >= 10:
        return f'{v:.1f}'
    if abs(v) >= 1:
        return f'{v:.2f}'
    return f'{v:.3g}'


def _quantiles(values: Sequence[float]) -> tuple[float, float, float]:
    vals = sorted(values)
    if len(vals) == 1:
        return vals[0], vals[0], vals[0]
    q = statistics.quantiles(vals, n=10, method='inclusive')
    return statistics.median(vals), q[0], q[-1]


def _row(section: str, name: str, unit: str, samples: Sequence[float], note: str = '') -> Row:
    med, lo, hi = _quantiles(samples)
    return Row(section, name, unit, med, lo, hi, len(samples), note=note, samples=list(samples))


def _missing(section: str, name: str, unit: str, reason: str) -> Row:
    return Row(section, name, unit, note=f'not measured: {reason}')


def interleaved(cands: dict[str, Callable[[], float]], repeats: int) -> dict[str, list[float]]:
    """Run each candidate once per repeat, in turn; each returns its cost per unit."""
    out: dict[str, list[float]] = {name: [] for name in cands}
    for name, fn in cands.items():            # warm-up (compilation, caches)
        fn()
    for _ in range(repeats):
        for name, fn in cands.items():
            out[name].append(fn())
    return out


# --------------------------------------------------------------------------- inputs


def _sequence(model: Any, samples: int, seed: int = 1) -> Any:
    """A simulated run with the model's excitation (repeated if longer than 3000 samples)."""
    from .model import excitation_input
    from .plant import simulate

    base = min(samples, 3000)
    sim = simulate(model, excitation_input(model.excitation, base), seed=seed)
    reps = -(-samples // base)
    return (np.tile(sim.u, reps)[:samples], np.tile(sim.y, reps)[:samples],
            np.tile(sim.zone, reps)[:samples], np.tile(sim.v, reps)[:samples])


# --------------------------------------------------------------------------- peers


def _numpy_joseph(model: Any) -> Callable[[float, float], None]:
    """A plain numpy linear KF (the conventional KF's model), Joseph form, as one would write it."""
    A, B, C, Q, R = model.A_kf, model.B, model.C, model.Q, model.R
    eye = np.eye(model.n)
    st = {'x': model.x0.copy(), 'P': model.P0.copy()}

    def step(u: float, y: float) -> None:
        x, P = st['x'], st['P']
        PCt = P @ C                                   # P Cᵀ
        S = C @ PCt + R                               # S = C P Cᵀ + R
        K = PCt / S                                   # K = P Cᵀ / S
        x = x + K * (y - C @ x)                       # x⁺ = x + K (y − C x)
        IKC = eye - np.outer(K, C)                    # I − K C
        P = IKC @ P @ IKC.T + R * np.outer(K, K)      # Joseph form
        st['x'] = A @ x + B * u                       # x⁻ = A x + B u
        st['P'] = A @ P @ A.T + Q                     # P⁻ = A P Aᵀ + Q
    return step


def _filterpy(model: Any) -> tuple[Callable[[float, float], None], Any] | str:
    """FilterPy's KalmanFilter on the conventional KF's model; or the reason it is missing."""
    try:
        from filterpy.kalman import KalmanFilter  # type: ignore[import-untyped]
    except ImportError:
        return 'filterpy not installed (pip install filterpy, or the bench extra)'
    n = model.n
    kf = KalmanFilter(dim_x=n, dim_z=1, dim_u=1)
    kf.F = np.array(model.A_kf)
    kf.B = np.array(model.B).reshape(n, 1)
    kf.H = np.array(model.C).reshape(1, n)
    kf.Q = np.array(model.Q)
    kf.R = np.array([[model.R]])
    kf.x = np.array(model.x0).reshape(n, 1)
    kf.P = np.array(model.P0)

    def step(u: float, y: float) -> None:
        kf.update(y)                                   # the same order as ours: update, then
        kf.predict(u=u)                                # predict with u_k
    return step, kf


#: the C peer's build: the package's C loop (:mod:`.cloop`, the same source) as a C
#: programmer would build it for speed, FMA contraction allowed
C_PEER_FLAGS = ('-O3', '-march=native', '-shared', '-fPIC')


def _c_loop(tmp: Path) -> Callable[..., Any] | str:
    """The C loop compiled with ``cc -O3 -march=native``; or the reason it is missing."""
    from . import cloop

    cc = cloop.compiler()
    if cc is None:
        return 'no C compiler (cc) on PATH'
    lib = tmp / 'loop_peer.so'
    try:
        cloop.build(cc, lib, C_PEER_FLAGS)
        return cloop.load(lib)
    except (subprocess.SubprocessError, OSError) as err:
        return f'cc failed: {err}'


def _c_runner(fn: Any, spec: Any, mode: str, x0: np.ndarray, P0: np.ndarray, o0: float,
              u: np.ndarray, y: np.ndarray) -> Callable[[], Any]:
    from .fast import MODE_CODES

    n = spec.n
    N = len(u)
    tz = np.zeros(N, dtype=np.int64)
    tv = np.zeros(N)
    out = {'x': np.empty((N, n)), 'P': np.empty((N, n, n)), 'z': np.empty(N, dtype=np.int64),
           'v': np.empty(N), 'nu': np.empty(N), 'S': np.empty(N),
           'upd': np.empty(N, dtype=np.bool_)}

    def call() -> dict[str, np.ndarray]:
        x = x0.copy()
        P = P0.copy()
        fn(MODE_CODES[mode], spec.A, spec.B, spec.C, spec.C1, spec.B22, spec.eta1, spec.eta3,
           spec.Q, spec.R, spec.m1, spec.m2, spec.D1, spec.D2, spec.n1, x, P, o0, 0.0, u, y,
           tz, tv, out['x'], out['P'], out['z'], out['v'], out['nu'], out['S'], out['upd'])
        return out
    return call


def _c_mkf(fn: Any, model: Any, u: np.ndarray, y: np.ndarray) -> Callable[[], Any]:
    """The C loop's mkf run over ``u``, ``y`` from the model's prior (:func:`_c_runner`)."""
    from .fast import c1_dot
    from .filters import SwitchedKalmanFilter

    est = SwitchedKalmanFilter(model, 'mkf')
    P0 = np.triu(est.P0) + np.triu(est.P0, 1).T
    return _c_runner(fn, est._spec, 'mkf', est.x0, P0, c1_dot(est._spec, est.x0),
                     np.ascontiguousarray(u), np.ascontiguousarray(y))


# --------------------------------------------------------------------------- sections


def bench_step(model: Any, repeats: int, *, quick: bool) -> tuple[list[Row], dict[str, Any]]:
    """Per-sample cost of the step-by-step paths, with FilterPy and numpy peers."""
    from .filters import SwitchedKalmanFilter, Truth
    from .pipeline import EstimationPipeline, PipelineConfig

    N = 500 if quick else 2000
    u, y, zone, v = _sequence(model, N)
    ul, yl = u.tolist(), y.tolist()
    truths = [Truth(int(z), float(vp)) for z, vp in zip(zone, np.concatenate([[0.0], v[:-1]]))]
    period = round(model.sample_time * 1e9)
    vel = (y / model.velocity_scale).tolist()
    cands: dict[str, Callable[[], float]] = {}
    names: dict[str, str] = {}

    def timed_steps(make: Callable[[], Callable[[int], Any]], count: int) -> Callable[[], float]:
        def run() -> float:
            f = make()
            t0 = time.perf_counter()
            for k in range(count):
                f(k)
            return (time.perf_counter() - t0) / count * 1e6
        return run

    for mode in SwitchedKalmanFilter.MODES:
        for ref in (False, True):
            label = f'{mode} estimator.step ({"numpy reference" if ref else "fast"})'

            def make(mode: str = mode, ref: bool = ref) -> Callable[[int], Any]:
                est = SwitchedKalmanFilter(model, mode, reference=ref)
                st = est.step
                if mode == 'oracle':
                    return lambda k: st(ul[k], yl[k], truths[k])
                return lambda k: st(ul[k], yl[k])
            cands[label] = timed_steps(make, N // 8 if ref else N)
            names[(mode, ref)] = label  # type: ignore[index]

    def make_pipe() -> Callable[[int], Any]:
        pipe = EstimationPipeline(model, PipelineConfig(filter='mkf'))
        proc = pipe.process
        return lambda k: proc((k + 1) * period, ul[k], vel[k])
    cands['mkf pipeline.process (node path)'] = timed_steps(make_pipe, N // 2)

    def make_pipe_fast() -> Callable[[int], Any]:
        from . import fast
        pipe = EstimationPipeline(model, PipelineConfig(filter='mkf'))
        if getattr(pipe._healthy, '__func__', None) is EstimationPipeline._healthy:
            pipe._healthy = fast.healthy  # type: ignore[assignment,method-assign]
        proc = pipe.process
        return lambda k: proc((k + 1) * period, ul[k], vel[k])
    cands['mkf pipeline.process, health check by fast.healthy'] = timed_steps(make_pipe_fast,
                                                                              N // 2)

    def make_np() -> Callable[[int], Any]:
        st = _numpy_joseph(model)
        return lambda k: st(ul[k], yl[k])
    cands['numpy Joseph KF step (peer, in bench)'] = timed_steps(make_np, N // 4)

    fp = _filterpy(model)
    extra: dict[str, Any] = {}
    if isinstance(fp, str):
        fp_row = _missing('step', 'FilterPy KalmanFilter update+predict (peer)', 'us/step', fp)
    else:
        fp_row = None

        def make_fp() -> Callable[[int], Any]:
            res = _filterpy(model)
            assert not isinstance(res, str)
            st = res[0]
            return lambda k: st(ul[k], yl[k])
        cands['FilterPy KalmanFilter update+predict (peer)'] = timed_steps(make_fp, N // 8)
        # the peer computes the same linear filter as our kf: check, to show it is a fair peer
        res = _filterpy(model)
        assert not isinstance(res, str)
        st, kf = res
        est = SwitchedKalmanFilter(model, 'kf')
        diff = 0.0
        for k in range(200):
            st(ul[k], yl[k])
            est.step(ul[k], yl[k])
            diff = max(diff, float(np.max(np.abs(kf.x.ravel() - est.x))))
        extra['filterpy_vs_kf_max_abs_diff'] = diff

    beyond = _beyond_step_candidates(model, ul, yl, vel, period, N)
    cands.update(beyond)
    samples = interleaved(cands, repeats)
    rows = [_row('step', name, 'us/step', s) for name, s in samples.items()]
    if fp_row is not None:
        rows.append(fp_row)
    by = {r.name: r for r in rows}
    fast_mkf = by['mkf estimator.step (fast)']
    for r in rows:
        if r.median is None or r is fast_mkf:
            continue
        if r.name.endswith('(fast)'):
            continue
        r.ratio = r.median / fast_mkf.median  # type: ignore[operator]
        r.ratio_to = 'slower than mkf fast step'
    for mode in SwitchedKalmanFilter.MODES:
        fr = by[f'{mode} estimator.step (fast)']
        rr = by[f'{mode} estimator.step (numpy reference)']
        rr.ratio = rr.median / fr.median  # type: ignore[operator]
        rr.ratio_to = f'slower than {mode} fast'
    for name in BEYOND:                  # the node's path: what the pipeline adds to the step
        srow, prow = by[beyond_label(name, 'step')], by[beyond_label(name, 'node')]
        if srow.median is not None and prow.median is not None:
            prow.note = f'{prow.median - srow.median:+.1f} µs over its estimator.step'
    extra['pf_particles'] = _pf_default().particles
    return rows, extra


#: the estimators beyond the paper (issue 7), timed in the step and sequence sections
BEYOND = ('mkf_aug', 'imm', 'pf')


def _pf_default() -> Any:
    from .particle import ParticleConfig

    return ParticleConfig()


def beyond_label(name: str, kind: str) -> str:
    """Row name of an issue-7 estimator: ``kind`` step (estimator.step), node
    (pipeline.process, what the node calls) or run (the whole-sequence ``run``)."""
    what = {'step': 'estimator.step', 'node': 'pipeline.process (node path)',
            'run': 'run (whole sequence)'}[kind]
    label = f'{name} {what}'
    if name == 'pf':
        label += f', {_pf_default().particles} particles (default)'
    return label


def _beyond_warmup() -> int:
    """Untimed samples before the timing: the pf runs the imm for its first
    ``init_samples`` samples, so every estimator is timed from a few samples after that."""
    return _pf_default().init_samples + 10


def _beyond_step_candidates(model: Any, ul: list[float], yl: list[float], vel: list[float],
                            period: int, N: int) -> dict[str, Callable[[], float]]:
    """Timers (µs per sample) of ``mkf_aug``, ``imm`` and ``pf``: estimator.step, and
    ``EstimationPipeline.process`` as the node calls it; each timed after the warm-up."""
    from .filters import make_estimator
    from .pipeline import EstimationPipeline, PipelineConfig

    warm = _beyond_warmup()
    counts = {'mkf_aug': N // 4, 'imm': N // 16, 'pf': N // 40}    # ~25 ms each per repeat
    out: dict[str, Callable[[], float]] = {}

    def timer(make: Callable[[], Callable[[int], Any]], count: int) -> Callable[[], float]:
        def run() -> float:
            f = make()
            t0 = time.perf_counter()
            for k in range(warm, warm + count):
                f(k)
            return (time.perf_counter() - t0) / count * 1e6
        return run

    for name in BEYOND:
        count = max(5, min(counts[name], N - warm))

        def make_step(name: str = name) -> Callable[[int], Any]:
            st = make_estimator(name, model).step
            for k in range(warm):
                st(ul[k], yl[k])
            return lambda k: st(ul[k], yl[k])

        def make_node(name: str = name) -> Callable[[int], Any]:
            proc = EstimationPipeline(model, PipelineConfig(filter=name)).process
            for k in range(warm):
                proc((k + 1) * period, ul[k], vel[k])
            return lambda k: proc((k + 1) * period, ul[k], vel[k])
        out[beyond_label(name, 'step')] = timer(make_step, count)
        out[beyond_label(name, 'node')] = timer(make_node, count)
    return out


def _slower_or_faster(row: Row, other: Row) -> None:
    """``row``'s ratio to ``other`` (both with a median), as "N× slower" or "N× faster than
    the <other's loop>", the loop named by what follows the first ", " in its name."""
    assert row.median and other.median
    slower = row.median >= other.median
    row.ratio = row.median / other.median if slower else other.median / row.median
    row.ratio_to = f'{"slower" if slower else "faster"} than the {other.name.split(", ")[1]}'


def bench_sequence(model: Any, repeats: int, *, quick: bool, tmp: Path) -> tuple[list[Row], dict[str, Any]]:
    """Whole-sequence cost per sample: numba, the Python fallback, the reference, C."""
    from . import fast
    from .filters import SwitchedKalmanFilter

    N = 20000 if quick else 100000
    n_fallback = 2000 if quick else 10000
    n_ref = 500 if quick else 2000
    u, y, zone, v = _sequence(model, N)
    extra: dict[str, Any] = {}
    rows: list[Row] = []
    cands: dict[str, Callable[[], float]] = {}
    numba_ok = fast.have_numba()
    from . import cloop

    c_ok = cloop.loop_for(model.n1, model.n2) is not None    # what the c backend runs

    def per_step(fn: Callable[[], Any], count: int) -> Callable[[], float]:
        def run() -> float:
            t0 = time.perf_counter()
            fn()
            return (time.perf_counter() - t0) / count * 1e6
        return run

    def runner(mode: str, backend: str, count: int, m: Any = model,
               seq: Any = None) -> Callable[[], Any]:
        uu, yy, zz, vv = seq if seq is not None else (u, y, zone, v)
        uu, yy, zz, vv = uu[:count], yy[:count], zz[:count], vv[:count]
        est = SwitchedKalmanFilter(m, mode, reference=(backend == 'reference'))
        vprev = np.concatenate([[0.0], vv[:-1]])

        def call() -> Any:
            if backend == 'reference':
                est.reset()
                return est.run(uu, yy, truth=(zz, vv))
            return fast.run_sequence(est._spec, mode, est.x0, est.P0, fast.c1_dot(est._spec, est.x0),
                                     0.0, uu, yy, zones=zz, v_true_prev=vprev, backend=backend,
                                     scalar=est._scalar)
        return call

    for mode in SwitchedKalmanFilter.MODES:
        if numba_ok:
            cands[f'{mode} run, numba loop'] = per_step(runner(mode, 'numba', N), N)
            cands[f'{mode} run, numba generic loop'] = per_step(runner(mode, 'numba-generic', N), N)
        else:
            for what in ('numba loop', 'numba generic loop'):
                rows.append(_missing('sequence', f'{mode} run, {what}', 'us/step',
                                     'numba not installed (pip install numba, the fast extra)'))
        if c_ok:
            cands[f'{mode} run, C loop (the c backend)'] = per_step(runner(mode, 'c', N), N)
        else:
            rows.append(_missing('sequence', f'{mode} run, C loop (the c backend)', 'us/step',
                                 cloop.why_not() or 'not built'))
        cands[f'{mode} run, pure-Python fallback'] = per_step(runner(mode, 'scalar', n_fallback),
                                                              n_fallback)
        cands[f'{mode} run, numpy reference'] = per_step(runner(mode, 'reference', n_ref), n_ref)
    c_fn = _c_loop(tmp)
    if isinstance(c_fn, str):
        rows.append(_missing('sequence', 'mkf run, C loop -O3 (peer)', 'us/step', c_fn))
    else:
        call = _c_mkf(c_fn, model, u, y)
        cands['mkf run, C loop -O3 (peer)'] = per_step(call, N)
        ref = SwitchedKalmanFilter(model, 'mkf', reference=True).run(u[:n_ref], y[:n_ref])
        got = call()
        extra['c_vs_reference_max_abs_x_diff'] = float(np.max(np.abs(got['x'][:n_ref] - ref.x)))
    # any subsystem orders: the numba loop on random models
    from .model import random_model

    orders = [(1, 1), (3, 3), (4, 4), (6, 6)] if not quick else [(1, 1), (4, 4)]
    for n1, n2 in orders:
        m = random_model(n1, n2)
        N_o = max(2000, int(N * 16 / (n1 + n2) ** 2))   # about the same time per call
        seq = _sequence(m, N_o)
        if numba_ok:
            if n1 + n2 <= fast.MAX_UNROLLED_ORDER:
                cands[f'mkf run, numba loop, orders {n1}+{n2}'] = per_step(
                    runner('mkf', 'numba', N_o, m, seq), N_o)
            cands[f'mkf run, numba generic loop, orders {n1}+{n2}'] = per_step(
                runner('mkf', 'numba-generic', N_o, m, seq), N_o)
        if c_ok:                                      # the c backend: the loop for the orders
            cands[f'mkf run, C loop (the c backend), orders {n1}+{n2}'] = per_step(
                runner('mkf', 'c', N_o, m, seq), N_o)
        if not isinstance(c_fn, str):                 # the C peer for the same orders
            cands[f'mkf run, C loop -O3, orders {n1}+{n2}'] = per_step(
                _c_mkf(c_fn, m, seq[0], seq[1]), N_o)
    # the estimators beyond the paper: mkf_aug's and pf's run is a loop over step, imm's
    # its C step in one call (cimm) where it builds; the imm's numpy step beside it
    from .filters import make_estimator
    from .imm import IMMEstimator

    warm = _beyond_warmup()
    imm_backend = IMMEstimator(model).backend
    for name, count in (('mkf_aug', n_ref), ('imm', n_ref), ('pf', n_ref // 20),
                        ('imm numpy', n_ref // 8)):
        def run_beyond(name: str = name, count: int = count) -> float:
            est = (IMMEstimator(model, backend='python') if name == 'imm numpy'
                   else make_estimator(name, model))
            est.run(u[:warm], y[:warm])              # untimed: the pf's imm start
            t0 = time.perf_counter()
            est.run(u[warm:warm + count], y[warm:warm + count])
            return (time.perf_counter() - t0) / count * 1e6
        label = ('imm run (whole sequence), numpy step (backend python)' if name == 'imm numpy'
                 else beyond_label(name, 'run'))
        cands[label] = run_beyond
    samples = interleaved(cands, repeats)
    rows += [_row('sequence', name, 'us/step', s) for name, s in samples.items()]
    by = {r.name: r for r in rows}
    mkf_loop = by.get('mkf run, numba loop')
    if mkf_loop is None or mkf_loop.median is None:
        mkf_loop = by['mkf run, pure-Python fallback']
    for name in BEYOND:
        r = by[beyond_label(name, 'run')]
        r.ratio = r.median / mkf_loop.median  # type: ignore[operator]
        r.ratio_to = f'slower than mkf {mkf_loop.name.split(", ", 1)[1]}'
        r.note = ('its C step in one call (cimm)' if name == 'imm' and imm_backend == 'c'
                  else 'a Python loop over estimator.step')
    slow = by['imm run (whole sequence), numpy step (backend python)']
    fast_imm = by[beyond_label('imm', 'run')]
    if slow.median is not None and fast_imm.median is not None:
        slow.ratio = slow.median / fast_imm.median
        slow.ratio_to = f'slower than the imm run with the {imm_backend} step'
        slow.note = 'the reference the C step is tested against'
    for mode in SwitchedKalmanFilter.MODES:
        base = by.get(f'{mode} run, numba loop')
        if base is None or base.median is None:
            base = by[f'{mode} run, pure-Python fallback']
        for name in (f'{mode} run, numba generic loop', f'{mode} run, pure-Python fallback',
                     f'{mode} run, numpy reference'):
            r = by[name]
            if r is not base and r.median is not None:
                r.ratio = r.median / base.median  # type: ignore[operator]
                r.ratio_to = f'slower than {base.name.split(", ", 1)[1]}'
    c_row = by.get('mkf run, C loop -O3 (peer)')
    nb = by.get('mkf run, numba loop')
    if c_row is not None and c_row.median is not None and nb is not None and nb.median is not None:
        c_row.ratio = c_row.median / nb.median
        c_row.ratio_to = 'slower than the numba loop'
    for n1, n2 in orders:
        un = by.get(f'mkf run, numba loop, orders {n1}+{n2}')
        ge = by.get(f'mkf run, numba generic loop, orders {n1}+{n2}')
        cb = by.get(f'mkf run, C loop (the c backend), orders {n1}+{n2}')
        co = by.get(f'mkf run, C loop -O3, orders {n1}+{n2}')
        if un is not None and ge is not None and un.median and ge.median:
            ge.ratio = ge.median / un.median
            ge.ratio_to = 'slower than the numba loop for these orders'
        if cb is not None and cb.median:
            other = un if un is not None and un.median else ge
            if other is not None and other.median:
                _slower_or_faster(cb, other)
        fastest = [r for r in (un, cb) if r is not None and r.median]
        best = min(fastest, key=lambda r: r.median or math.inf) if fastest else ge
        if co is not None and co.median and best is not None and best.median:
            _slower_or_faster(co, best)
    extra['unrolled_up_to_states'] = fast.MAX_UNROLLED_ORDER
    if c_ok:                                          # what the c backend's rows ran
        why = cloop.why_not_order(model.n1, model.n2)
        extra['c_backend'] = (f'for any orders ({why})' if why else
                              f'compiled for the orders, {" ".join(cloop.order_flags()[:2])}')
    return rows, extra


def bench_batch(model: Any, repeats: int, *, quick: bool) -> tuple[list[Row], dict[str, Any]]:
    """Monte Carlo: cost per filter-step of 1000 runs at once."""
    from . import fast
    from .model import excitation_input
    from .plant import simulate

    runs, N = 1000, (100 if quick else 300)
    u = excitation_input(model.excitation, N)
    sim = simulate(model, u, seed=2)
    rng = np.random.default_rng(0)
    U = np.tile(u, (runs, 1))
    Y = sim.y[None, :] + rng.normal(scale=math.sqrt(model.R), size=(runs, N))
    cands: dict[str, Callable[[], float]] = {}
    rows: list[Row] = []
    backends = ['numba', 'numba-generic', 'numpy'] if fast.have_numba() else ['numpy']
    if 'numba' not in backends:
        for be in ('numba', 'numba-generic'):
            rows.append(_missing('batch', f'mkf run_batch 1000 runs, {be}', 'us/filter-step',
                                 'numba not installed'))
    for be in backends:
        def call(be: str = be) -> float:
            t0 = time.perf_counter()
            fast.run_batch(model, 'mkf', U, Y, backend=be)
            return (time.perf_counter() - t0) / (runs * N) * 1e6
        cands[f'mkf run_batch 1000 runs, {be}'] = call
    samples = interleaved(cands, max(3, repeats // 2))
    rows += [_row('batch', name, 'us/filter-step', s) for name, s in samples.items()]
    return rows, {'runs': runs, 'samples_per_run': N}


# --------------------------------------------------------------------------- bag and live


def _module_ready(*names: str) -> str | None:
    """None if every module imports, else the reason."""
    import importlib

    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as err:
            return f'{name} not available ({err})'
    return None


def _module_found(*names: str) -> str | None:
    """None if every module can be found (without importing it), else the reason."""
    import importlib.util

    for name in names:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            return f'{name} not installed (the ros extra)' if name != names[-1] else (
                f'{name} not available')
    return None


# The process's own peak is VmHWM: ru_maxrss of RUSAGE_SELF keeps the peak of the process
# before its execve (here the bench's, hundreds of MB), VmHWM belongs to the new image.
_RSS_WRAPPER = (
    'import resource, sys\n'
    'from sandwich_estimator.cli import main\n'
    'code = main(sys.argv[1:])\n'
    'me = next(int(line.split()[1]) for line in open("/proc/self/status") '
    'if line.startswith("VmHWM:"))\n'
    'kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n'
    'sys.stderr.write(f"\\nMAXRSS_KB {me} {kids}\\n")\n'
    'sys.exit(code)\n')

BAG_ROW = 'sandwich estimate of a 50 Hz bag, 4 topics written'


def _estimate_cmd(src: Path, out: Path) -> tuple[float, int | None, str]:
    """Run ``sandwich estimate`` as its own process: (seconds, max RSS in kB, stderr tail).

    The RSS is the process's peak plus its children's (the pipeline process that
    ``estimate`` forks for long bags), an upper bound of the two together."""
    cmd = [sys.executable, '-c', _RSS_WRAPPER, 'estimate', str(src), '--out', str(out),
           '--force', '--quiet']
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
    dt = time.perf_counter() - t0
    rss = None
    for line in proc.stderr.splitlines():
        if line.startswith('MAXRSS_KB '):
            rss = sum(int(v) for v in line.split()[1:])
    if proc.returncode != 0:
        msg = f'sandwich estimate failed ({proc.returncode}): {proc.stderr.strip()[-400:]}'
        raise RuntimeError(msg)
    return dt, rss, proc.stderr


def bench_bag(repeats: int, *, quick: bool, tmp: Path) -> tuple[list[Row], dict[str, Any]]:
    """Offline throughput of ``sandwich estimate`` on a one-hour bag at 50 Hz it writes first."""
    names = (BAG_ROW, 'rosbags read + deserialize joint_states (peer)',
             'rosbags raw read joint_states (peer)')
    reason = _module_ready('sandwich_estimator.bags', 'sandwich_estimator.cli_bags',
                           'rosbags.highlevel')
    if reason is None:
        from .cli import COMMANDS, _load_commands
        _load_commands()
        if 'estimate' not in COMMANDS:
            reason = 'the `sandwich estimate` command is not registered'
    if reason is not None:
        return [_missing('bag', n, 'samples/s', reason) for n in names], {}
    from rosbags.highlevel import AnyReader

    from . import bags

    sc = bags.SCENARIOS['xaxis_square_sine']
    period = sc.build_model().sample_time
    samples = round((600 if quick else 3600) / period)
    short = round(300 / period) // (3 if quick else 1)
    src = tmp / 'hour'
    t0 = time.perf_counter()
    bags.write_experiment(src, sc, samples=samples)
    extra: dict[str, Any] = {'bag_samples': samples, 'bag_seconds': samples * period,
                             'bag_write_s': round(time.perf_counter() - t0, 1)}

    def read(deserialize: bool) -> float:
        t0 = time.perf_counter()
        count = 0
        with AnyReader([src]) as reader:
            conns = [c for c in reader.connections if c.topic == '/joint_states']
            for conn, _t, raw in reader.messages(connections=conns):
                if deserialize:
                    reader.deserialize(raw, conn.msgtype)
                count += 1
        return count / (time.perf_counter() - t0)

    est_rates: list[float] = []
    rss: list[int | None] = []
    peers: dict[str, list[float]] = {names[1]: [], names[2]: []}
    budget = time.monotonic() + (20 if quick else 45)    # ≥ 1 run; more while time allows
    for _ in range(repeats):
        dt, kb, _ = _estimate_cmd(src, tmp / 'estimate')
        est_rates.append(samples / dt)
        rss.append(kb)
        peers[names[1]].append(read(True))
        peers[names[2]].append(read(False))
        if time.monotonic() > budget:
            break
    shutil.rmtree(tmp / 'estimate', ignore_errors=True)
    # memory that does not grow with the bag's length: the same on a bag 6 times shorter
    short_src = tmp / 'short'
    bags.write_experiment(short_src, sc, samples=short)
    _, kb_short, _ = _estimate_cmd(short_src, tmp / 'estimate_short')
    rows = [_row('bag', BAG_ROW, 'samples/s', est_rates,
                 note=f'{samples * period / 3600:g} h = {samples} samples, end to end '
                      '(process start included)')]
    rows += [_row('bag', n, 'messages/s', v) for n, v in peers.items()]
    for r in rows[1:]:
        r.ratio = r.median / rows[0].median  # type: ignore[operator]
        r.ratio_to = "sandwich estimate's rate"
    extra['estimate_max_rss_MB'] = None if rss[0] is None else round(rss[0] / 1024, 1)
    extra['estimate_max_rss_MB_short_bag'] = None if kb_short is None else round(kb_short / 1024, 1)
    extra['short_bag_samples'] = short
    rows.append(Row('bag', f'sandwich estimate peak memory, {samples} vs {short} samples', 'MB',
                    None if rss[0] is None else rss[0] / 1024, note=(
                        '' if kb_short is None else f'{kb_short / 1024:.0f} MB on the short bag')))
    if rows[-1].median is not None:
        rows[-1].lo = rows[-1].hi = rows[-1].median
        rows[-1].repeats = 1
    return rows, extra


# --------------------------------------------------------------------------- live


LIVE_ROWS = ('bare rclpy echo latency, median, {rate}', 'estimator node latency, median, {rate}',
             'estimator node added latency, median, {rate}', 'bare rclpy echo latency, p99, {rate}',
             'estimator node latency, p99, {rate}')

#: blocks of echo and estimator samples, alternately, at each rate of the live section
LIVE_ROUNDS = 6

ECHO_NODE = """
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

rclpy.init()
node = Node('bench_echo')
qos = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
pub = node.create_publisher(JointState, '/bench/echo_out', qos)
node.create_subscription(JointState, '/bench/echo_in', pub.publish, qos)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def _netns_command(cmd: list[str]) -> tuple[list[str], dict[str, str]] | str:
    """``cmd`` inside a private loopback-only network namespace (DESIGN §6), or why not.

    Inside one already (SANDWICH_NETNS=1, as scripts/ros_sandbox.sh sets) it runs as it is.
    """
    import random

    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_STATIC_PEERS'] = ''
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 101)))
    if os.environ.get('SANDWICH_NETNS') == '1':
        return cmd, env
    unshare = shutil.which('unshare')
    ip = shutil.which('ip') or next((p for p in ('/usr/sbin/ip', '/sbin/ip', '/usr/bin/ip')
                                     if os.access(p, os.X_OK)), None)
    if unshare is None or ip is None:
        return ('needs a private network namespace (no unshare or ip here): run it inside '
                'scripts/ros_sandbox.sh, or set SANDWICH_NETNS=1 inside such a namespace')
    modes = (['-n', '-rn'] if os.geteuid() == 0 else ['-rn'])
    for mode in modes:
        try:
            ok = subprocess.run([unshare, mode, 'sh', '-c', f'{ip} link set lo up'],
                                capture_output=True, timeout=10, check=False).returncode == 0
        except (OSError, subprocess.SubprocessError):
            ok = False
        if ok:
            env['SANDWICH_NETNS'] = '1'
            return [unshare, mode, 'sh', '-c', f'{ip} link set lo up && exec "$@"', 'sh', *cmd], env
    return ('cannot create a private network namespace (unshare -n and -rn failed): run it '
            'inside scripts/ros_sandbox.sh, or set SANDWICH_NETNS=1 inside such a namespace')


def _run_child(flag: str, quick: bool, timeout: float, what: str
               ) -> tuple[dict[str, Any], list[str], dict[str, str]] | str:
    """Run ``python -m sandwich_estimator.bench FLAG`` in a loopback-only namespace (its
    own process group, so that a timeout ends the nodes it started as well): its JSON
    figures and the command, or why there are none."""
    reason = _module_found('rclpy', 'sensor_msgs', 'sandwich_estimator.ros.estimator_node')
    if reason is not None:
        return reason
    wrapped = _netns_command([sys.executable, '-m', 'sandwich_estimator.bench', flag,
                              json.dumps({'quick': quick})])
    if isinstance(wrapped, str):
        return wrapped
    cmd, env = wrapped
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        proc.communicate()
        return f'{what} timed out'
    try:
        return json.loads(stdout.strip().splitlines()[-1]), cmd, env
    except (IndexError, json.JSONDecodeError):
        tail = (stderr.strip() or stdout.strip())[-300:].replace('\n', ' | ')
        return f'{what} failed ({proc.returncode}): {tail}'


def bench_live(*, quick: bool) -> tuple[list[Row], dict[str, Any]]:
    """Latency joint_states stamp → ``~/state`` received elsewhere, vs a bare echo; max rate."""
    names = [n.format(rate=r) for r in ('50 Hz', '1 kHz') for n in LIVE_ROWS]
    names += ['estimator node, highest rate without loss',
              'estimator node, highest rate without loss, as asked of the sender']
    got = _run_child('--live-child', quick, 120 if quick else 240, 'the live measurement')
    if isinstance(got, str):
        return [_missing('live', n, 'ms' if 'rate' not in n else 'samples/s', got)
                for n in names], {}
    data, cmd, env = got
    if 'error' in data:
        return [_missing('live', n, 'ms', data['error']) for n in names], {}
    rows: list[Row] = []
    extra: dict[str, Any] = {'namespace': 'SANDWICH_NETNS' if os.environ.get('SANDWICH_NETNS') == '1'
                             else ' '.join(cmd[:2])}
    for rate_name, res in data['rates'].items():
        echo = np.array(res['echo_ms'])
        est = np.array(res['estimator_ms'])
        for label, kind, lat in (('bare rclpy echo', 'echo', echo),
                                 ('estimator node', 'estimator', est)):
            if len(lat) == 0:
                rows.append(_missing('live', f'{label} latency, median, {rate_name}', 'ms',
                                     'nothing received'))
                continue
            r = Row('live', f'{label} latency, median, {rate_name}', 'ms', float(np.median(lat)),
                    float(np.quantile(lat, 0.1)), float(np.quantile(lat, 0.9)), len(lat),
                    note=f'p99 {np.quantile(lat, 0.99):.3f} ms, {res[kind + "_lost"]} lost'
                    f' of {res["sent"]}')
            rows.append(r)
            rows.append(Row('live', f'{label} latency, p99, {rate_name}', 'ms',
                            float(np.quantile(lat, 0.99)), repeats=len(lat)))
        if len(echo) and len(est):
            added = float(np.median(est) - np.median(echo))
            rows.append(Row('live', f'estimator node added latency, median, {rate_name}', 'ms',
                            added, repeats=len(est), note='median(estimator) − median(echo)'))
    best = data.get('max_rate')
    rows.append(Row('live', 'estimator node, highest rate without loss', 'samples/s',
                    None if best is None else float(best),
                    note='; '.join(f'{r["rate"]:.0f}/s sent {r["sent_rate"]:.0f}/s: {r["lost"]} lost'
                                   for r in data.get('ramp', []))))
    asked = data.get('max_rate_asked')
    rows.append(Row('live', 'estimator node, highest rate without loss, as asked of the sender',
                    'samples/s', None if asked is None else float(asked),
                    note='the sender paces to the asked rate within about 0.1 %'))
    if best is None:
        rows[-1].note = 'not measured: every rate tried lost samples; ' + rows[-1].note
    extra['ros_domain_id'] = env.get('ROS_DOMAIN_ID')
    return rows, extra


def _live_child(opts: dict[str, Any]) -> dict[str, Any]:
    """Inside the namespace: an estimator process, an echo process and this driver."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState  # type: ignore[import-untyped]

    from .model import load_model
    from .ros import conversions as conv

    if os.environ.get('SANDWICH_NETNS') != '1' or os.environ.get(
            'ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        return {'error': 'refusing to start DDS outside a loopback-only namespace'}
    quick = bool(opts.get('quick'))
    model = load_model('xaxis')
    u, y, _z, _v = _sequence(model, 20000)
    vel = (y / model.velocity_scale).tolist()
    ul = u.tolist()
    logs = tempfile.mkdtemp(prefix='sandwich-bench-live-')
    procs = []
    # mkf, the filter of the goals (the node's default, imm, costs ~40 µs more per sample)
    for name, cmd in (('estimator', [sys.executable, '-m', 'sandwich_estimator.ros.estimator_node',
                                     '--ros-args', '-p', 'filter:=mkf']),
                      ('echo', [sys.executable, '-c', ECHO_NODE])):
        err = open(Path(logs) / f'{name}.log', 'w')     # noqa: SIM115 (closed with the process)
        procs.append((name, subprocess.Popen(cmd, stdout=err, stderr=subprocess.STDOUT), err))
    rclpy.init()
    node = Node('bench_driver')
    qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE)
    pub_js = node.create_publisher(JointState, '/joint_states', qos)
    pub_echo = node.create_publisher(JointState, '/bench/echo_in', qos)
    got: dict[str, list[tuple[int, int]]] = {'estimator': [], 'echo': []}

    def on(kind: str, index: int) -> Callable[[Any], None]:
        box = got[kind]

        def cb(msg: Any) -> None:
            box.append((conv.stamp_to_ns(msg.header.stamp), time.time_ns()))
            # and what else is waiting: one executor round per message would make this
            # driver, not the node measured, the limit above ~1 k messages/s
            sub = subs[index]
            for _ in range(64):
                with sub.handle:
                    taken = sub.handle.take_message(JointState, False)
                if taken is None:
                    return
                box.append((conv.stamp_to_ns(taken[0].header.stamp), time.time_ns()))
        return cb
    subs: list[Any] = []
    subs += [node.create_subscription(JointState, '/estimator/state', on('estimator', 0), qos),
             node.create_subscription(JointState, '/bench/echo_out', on('echo', 1), qos)]
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    k_sample = [0]

    def send(pub: Any, rate: float, count: int) -> tuple[set[int], float]:
        stamps: set[int] = set()
        period = 1.0 / rate
        t_next = time.perf_counter()
        t_first = t_next
        for _ in range(count):
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            k = k_sample[0] % len(ul)
            k_sample[0] += 1
            stamp = time.time_ns()
            pub.publish(conv.joint_sample_msg(stamp, 'x_axis', ul[k], vel[k]))
            stamps.add(stamp)
        return stamps, count / max(time.perf_counter() - t_first, 1e-9)

    def collect(kind: str, stamps: set[int], wait: float) -> list[float]:
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if sum(1 for s, _ in got[kind] if s in stamps) >= len(stamps):
                break
            time.sleep(0.05)
        return [(t - s) / 1e6 for s, t in list(got[kind]) if s in stamps]

    try:
        deadline = time.monotonic() + 60
        while not (pub_js.get_subscription_count() >= 1 and pub_echo.get_subscription_count() >= 1
                   and subs[0].get_publisher_count() >= 1 and subs[1].get_publisher_count() >= 1):
            for name, p, _ in procs:
                if p.poll() is not None:
                    text = (Path(logs) / f'{name}.log').read_text()[-300:]
                    return {'error': f'{name} process ended ({p.returncode}): {text}'}
            if time.monotonic() > deadline:
                return {'error': 'the estimator and echo processes did not match in 60 s'}
            time.sleep(0.1)
        out: dict[str, Any] = {'rates': {}}
        plan = (('50 Hz', 50.0, 100 if quick else 300), ('1 kHz', 1000.0, 1000 if quick else 3000))
        for rate_name, rate, count in plan:
            res: dict[str, Any] = {'echo_ms': [], 'estimator_ms': [], 'sent': 0,
                                   'echo_lost': 0, 'estimator_lost': 0}
            # alternate in LIVE_ROUNDS blocks each: a load that comes and goes on the
            # machine spreads over both (two blocks each gave the 50 Hz difference -0.10 …
            # 0.31 ms in three runs, six 0.16-0.27 ms in three, alternately)
            for rnd in range(LIVE_ROUNDS):
                for kind, pub in (('echo', pub_echo), ('estimator', pub_js)):
                    send(pub, rate, 20)        # warm-up (the estimator fills a stamp gap here)
                    time.sleep(0.2)
                    stamps, _ = send(pub, rate, count // LIVE_ROUNDS)
                    lat = collect(kind, stamps, 3.0)
                    res[f'{kind}_ms'] += lat
                    res[f'{kind}_lost'] += len(stamps) - len(lat)
                    if kind == 'echo':
                        res['sent'] += len(stamps)
                del rnd
            out['rates'][rate_name] = res
        ramp = []
        best = None
        for rate in (250.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0):
            send(pub_js, min(rate, 1000.0), 20)
            time.sleep(0.3)
            stamps, sent_rate = send(pub_js, rate, int(rate * (0.5 if quick else 1.0)))
            lat = collect('estimator', stamps, 5.0)
            lost = len(stamps) - len(lat)
            ramp.append({'rate': rate, 'sent_rate': sent_rate, 'lost': lost})
            if lost == 0:
                best = sent_rate
                out['max_rate_asked'] = rate
            else:
                break
            if sent_rate < 0.8 * rate:        # this driver cannot send faster
                break
        out['ramp'] = ramp
        out['max_rate'] = best
        return out
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        for _name, p, err in procs:
            p.send_signal(2)
        for _name, p, err in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            err.close()
        shutil.rmtree(logs, ignore_errors=True)


# --------------------------------------------------------------------------- load


#: the load section's cases: (key, seconds, quick seconds)
LOAD_FAST_S = (60.0, 15.0)
LOAD_AXES_S = (20.0, 10.0)
LOAD_IMM_S = (15.0, 8.0)
LOAD_STOCK_S = (10.0, 6.0)
#: imm's loss-free rate is looked for at these speed factors, fastest first
LOAD_IMM_SPEEDS = (20.0, 10.0, 5.0)


def _load_child(opts: dict[str, Any]) -> dict[str, Any]:
    """Inside the namespace: the load cases one after another (see :func:`bench_load`)."""
    from .cli_live import LOAD_AXES, LOAD_FAST, LoadGroup, run_load

    if os.environ.get('SANDWICH_NETNS') != '1' or os.environ.get(
            'ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        return {'error': 'refusing to start DDS outside a loopback-only network namespace'}
    q = 1 if opts.get('quick') else 0
    out: dict[str, Any] = {}

    def log(*a: Any) -> None:
        print(*a, file=sys.stderr, flush=True)
    try:
        out['fast'] = run_load([LoadGroup('20x', (LOAD_FAST,), 20.0, 'mkf')],
                               seconds=LOAD_FAST_S[q], warmup=10.0 if not q else 5.0, log=log)
        out['axes'] = run_load([LoadGroup('8 axes', LOAD_AXES, 1.0, 'imm')],
                               seconds=LOAD_AXES_S[q], warmup=5.0 if not q else 3.0, log=log)
        out['imm'] = []
        for speed in LOAD_IMM_SPEEDS:
            r = run_load([LoadGroup(f'imm {speed:g}x', (LOAD_FAST,), speed, 'imm')],
                         seconds=LOAD_IMM_S[q], warmup=3.0, log=log)
            out['imm'].append(r)
            if r['axes'][0]['lost'] == 0 and not r['problems']:
                break
        out['stock'] = run_load([LoadGroup('stock 20x', (LOAD_FAST,), 20.0, 'mkf', host='own')],
                                seconds=LOAD_STOCK_S[q], warmup=3.0, log=log)
    except Exception as err:      # noqa: BLE001 (reported as a row: what failed)
        out['error'] = f'{type(err).__name__}: {err}'
    return out


def bench_load(*, quick: bool) -> tuple[list[Row], dict[str, Any]]:
    """Issue 5 item 13: 20× the model's rate for 60 s, and 8 axes with an estimator each."""
    names = ('20× rate, mkf: samples lost', '8 axes, imm: samples lost')
    got = _run_child('--load-child', quick, 600, 'the load run')
    if isinstance(got, str):
        return [_missing('load', n, 'samples', got) for n in names], {}
    data = got[0]
    rows = load_rows(data)
    if 'error' in data:
        rows.append(_missing('load', 'load run', 'samples', data['error']))
    extra: dict[str, Any] = {'load_processes': sum(
        r.get('processes', 0) for k in ('fast', 'axes', 'stock') if isinstance(r := data.get(k), dict))}
    return rows, extra


def load_rows(data: dict[str, Any]) -> list[Row]:
    """The load section's rows from :func:`_load_child`'s figures."""
    rows: list[Row] = []

    def one(name: str, unit: str, value: float, note: str = '', ratio: float | None = None,
            ratio_to: str = '') -> None:
        r = Row('load', name, unit, value, value, value, 1, ratio=ratio, ratio_to=ratio_to,
                note=note)
        rows.append(r)

    def case(label: str, res: dict[str, Any]) -> None:
        axes = res['axes']
        sent = sum(a['sent'] for a in axes)
        lost = sum(a['lost'] for a in axes)
        gaps = sum(max(0, a['gaps']) for a in axes)
        rate = [a['sent_rate_hz'] for a in axes]
        target = axes[0]['target_rate_hz']
        per = '' if len(axes) == 1 else f' each ({len(axes)} estimators)'
        one(f'{label}: samples lost', 'samples', float(lost),
            f'sent {sent} at {min(rate):.1f}–{max(rate):.1f}/s{per} (asked {target:g}/s) over '
            f'{res["seconds"]:g} s; received {sum(a["received"] for a in axes)}; stamp gaps '
            f'{gaps}; reliable, qos_depth 1000; load {res["load_average"][0]}'
            + (f'; {"; ".join(res["problems"])}' if res['problems'] else ''))
        p50 = [a['latency_ms']['p50'] for a in axes]
        p99 = [a['latency_ms']['p99'] for a in axes]
        worst = [a['latency_ms']['p99_worst'] for a in axes]
        one(f'{label}: latency median (receive → publish, in the node)', 'ms',
            statistics.median(p50), (f'p99 {statistics.median(p99):.3g} ms (median of the '
                                     f'1000-sample windows after the warm-up), worst window '
                                     f'{max(worst):.3g} ms') + (
                '' if len(axes) == 1 else f'; medians over the {len(axes)} estimators, worst of all'))
        one(f'{label}: latency p99', 'ms', statistics.median(p99))
        dev = [a['rss_MB']['deviation'] for a in axes]
        warm = [a['rss_MB']['warm'] for a in axes]
        end = [a['rss_MB']['end'] for a in axes]
        start = [a['rss_MB']['start'] for a in axes]
        one(f'{label}: estimator RSS change after the warm-up (largest)', '%', 100 * max(dev),
            f'RSS {min(start):.1f}–{max(start):.1f} MB at the first sample, '
            f'{min(warm):.1f}–{max(warm):.1f} MB after {res["warmup_s"]:g} s, '
            f'{min(end):.1f}–{max(end):.1f} MB at the end')
        cpu = [a['cpu_share'] for a in axes]
        one(f'{label}: estimator CPU', 'cores', sum(cpu) / len(cpu),
            f'per estimator; simulator process {axes[0]["simulator_cpu_share"]:.2f}')

    if isinstance(data.get('fast'), dict):
        case('20× rate, mkf', data['fast'])
    if isinstance(data.get('axes'), dict):
        case('8 axes, imm', data['axes'])
    ramp = data.get('imm') or []
    if ramp:
        best = None
        parts = []
        for r in ramp:
            a = r['axes'][0]
            parts.append(f'{a["target_rate_hz"]:g}/s: {a["lost"]} of {a["sent"]} lost')
            if a['lost'] == 0 and not r['problems']:
                best = a['sent_rate_hz']
        one('imm estimator, highest loss-free rate tried', 'samples/s',
            math.nan if best is None else best,
            '; '.join(parts) + f' ({ramp[0]["seconds"]:g} s each, load '
            f'{ramp[-1]["load_average"][0]})')
        if best is None:
            rows[-1].median = None
            rows[-1].note = 'not measured: every rate tried lost samples; ' + rows[-1].note
    stock = data.get('stock')
    if isinstance(stock, dict):
        a = stock['axes'][0]
        one('stock simulator_node at speed_factor 20: rate reached', 'samples/s',
            a['sent_rate_hz'], f'its rclpy timer skips the periods it misses; '
            f'{a["lost"]} lost at the estimator', ratio=a['sent_rate_hz'] / a['target_rate_hz'],
            ratio_to=f'of the {a["target_rate_hz"]:g}/s asked')
    return rows


# --------------------------------------------------------------------------- goals and output


def goals(rows: list[Row]) -> list[Goal]:
    by = {r.name: r for r in rows}

    def med(name: str) -> float | None:
        r = by.get(name)
        return None if r is None else r.median

    out: list[Goal] = []
    step = med('mkf estimator.step (fast)')
    fp = med('FilterPy KalmanFilter update+predict (peer)')
    idle = ''
    if step is not None and fp is not None:   # issue 6 measured FilterPy at 19 µs on an idle machine
        idle = f' (≈ {step * FILTERPY_IDLE_US / fp:.2f} at FilterPy = {FILTERPY_IDLE_US:g} µs)'
    out.append(Goal('step-by-step MKF', '≤ 5 µs/step',
                    '-' if step is None else f'{step:.2f} µs/step{idle}',
                    None if step is None else step <= 5))
    out.append(Goal('step-by-step MKF vs FilterPy KF', '≥ 4× faster',
                    '-' if step is None or fp is None else f'{fp / step:.2f}×',
                    None if step is None or fp is None else fp / step >= 4))
    pipe = med('mkf pipeline.process (node path)')
    out.append(Goal('pipeline.process (mkf)', '≤ 5 µs/step (wish)',
                    '-' if pipe is None else f'{pipe:.2f} µs/step', None if pipe is None else pipe <= 5))
    base = med('mkf run, numba loop')
    out.append(Goal('whole-sequence MKF (numba)', '≤ 0.5 µs/step',
                    '-' if base is None else f'{base:.3f} µs/step',
                    None if base is None else base <= 0.5))
    # per order: the faster of the loops for it (numba's written out, the c backend's
    # compiled for the orders), else numba's generic one; and the C peer's time
    best: dict[str, float] = {}
    generic: dict[str, float] = {}
    c_orders: dict[str, float] = {}
    for row in rows:
        if row.section == 'sequence' and ', orders ' in row.name and row.median is not None:
            order = row.name.rsplit(' ', 1)[1]
            if 'C loop -O3' in row.name:
                c_orders[order] = row.median
            elif 'generic' in row.name:
                generic[order] = row.median
            else:
                best[order] = min(best.get(order, math.inf), row.median)
    best.update({o: v for o, v in generic.items() if o not in best})
    if best:
        out.append(Goal('whole-sequence MKF, other orders', '≤ 0.5 µs/step',
                        ', '.join(f'{o}: {v:.3f}' for o, v in best.items()),
                        all(v <= 0.5 for v in best.values())))
    if best and c_orders:
        ratios = {o: best[o] / c_orders[o] for o in best if o in c_orders}
        out.append(Goal('whole-sequence MKF vs the C loop, other orders', 'within 10×',
                        ', '.join(f'{o}: {r:.2f}×' for o, r in ratios.items()),
                        all(r <= 10 for r in ratios.values())))
    c = med('mkf run, C loop -O3 (peer)')
    gen = med('mkf run, numba generic loop')
    if c is not None and base is not None:
        out.append(Goal('whole-sequence MKF vs the C loop', 'within 10×',
                        f'{base / c:.2f}× the C time (generic loop: '
                        f'{"-" if gen is None else f"{gen / c:.2f}×"})', base / c <= 10))
    for be in ('numba', 'numba-generic', 'numpy'):
        b = med(f'mkf run_batch 1000 runs, {be}')
        out.append(Goal(f'Monte Carlo batch of 1000, {be}', '≤ 0.3 µs/filter-step',
                        '-' if b is None else f'{b:.3f} µs', None if b is None else b <= 0.3))
    bag = by.get(BAG_ROW)
    out.append(Goal('offline bag processing', '≥ 150 k samples/s',
                    '-' if bag is None or bag.median is None else f'{bag.median / 1e3:.0f} k/s',
                    None if bag is None or bag.median is None else bag.median >= 150e3))
    for rate in ('50 Hz', '1 kHz'):
        r = by.get(f'estimator node added latency, median, {rate}')
        echo = by.get(f'bare rclpy echo latency, median, {rate}')
        if r is not None and r.median is not None and echo is not None and echo.median is not None \
                and echo.median > LIVE_SANE_ECHO_MS:
            out.append(Goal(f'estimator node added latency ({rate})', '≤ 0.3 ms median over echo',
                            f'{r.median:.3f} ms, but the bare echo took {echo.median:.1f} ms: '
                            'overloaded machine, re-run', None))
            continue
        out.append(Goal(f'estimator node added latency ({rate})', '≤ 0.3 ms median over echo',
                        '-' if r is None or r.median is None else f'{r.median:.3f} ms',
                        None if r is None or r.median is None else r.median <= 0.3))
    for label in ('20× rate, mkf', '8 axes, imm'):         # issue 5 item 13, when measured
        lost, dev = by.get(f'{label}: samples lost'), by.get(
            f'{label}: estimator RSS change after the warm-up (largest)')
        if lost is not None and lost.median is not None:
            out.append(Goal(f'load: {label}', 'no sample lost (reliable)', f'{lost.median:.0f} lost',
                            lost.median == 0))
        if dev is not None and dev.median is not None:
            out.append(Goal(f'load: {label}, memory', 'RSS flat within 10 %',
                            f'{dev.median:.2f} % largest change after the warm-up', dev.median <= 10))
    r = by.get('estimator node, highest rate without loss')
    # the rate asked of the sender, met to 1 % (its pacing loses a sample per 2000 or so)
    asked = med('estimator node, highest rate without loss, as asked of the sender')
    out.append(Goal('estimator node keeps up', '≥ 2 k samples/s, no loss',
                    '-' if r is None or r.median is None else
                    f'{r.median:.0f} samples/s delivered, {asked or 0:.0f}/s asked',
                    None if r is None or r.median is None or asked is None
                    else asked >= 2000 and r.median >= 0.99 * asked))
    return out


def _markdown(head: list[str], rows: list[list[str]]) -> str:
    def esc(c: str) -> str:
        return c.replace('|', '\\|')
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    lines += ['| ' + ' | '.join(esc(c) for c in r) + ' |' for r in rows]
    return '\n'.join(lines)


def _table(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    lines = ['  '.join(h.ljust(w) for h, w in zip(head, widths)).rstrip(),
             '  '.join('-' * w for w in widths)]
    lines += ['  '.join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return '\n'.join(lines)


def machine() -> dict[str, Any]:
    info: dict[str, Any] = {
        'platform': platform.platform(), 'python': platform.python_version(),
        'cpus': os.cpu_count(), 'numpy': np.__version__,
    }
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                info['cpu'] = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import numba
        info['numba'] = numba.__version__
    except ImportError:
        info['numba'] = None
    try:
        import filterpy  # type: ignore[import-untyped]
        info['filterpy'] = filterpy.__version__
    except ImportError:
        info['filterpy'] = None
    for key in ('OPENBLAS_CORETYPE', 'OPENBLAS_L2_SIZE', 'OMP_NUM_THREADS', 'SANDWICH_NO_NUMBA'):
        if os.environ.get(key):
            info[key] = os.environ[key]
    return info


def _load() -> list[float] | None:
    try:
        return [float(v) for v in os.getloadavg()]
    except OSError:
        return None


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--model', default='xaxis', help='built-in model or model file (default xaxis)')
    p.add_argument('--repeats', type=int, default=9, help='repeats per figure (default 9)')
    p.add_argument('--quick', action='store_true', help='shorter runs, a 10-minute bag, fewer repeats (about a minute)')
    p.add_argument('--only', default=','.join(DEFAULT_SECTIONS),
                   help=f'comma-separated sections of {",".join(SECTIONS)}, or all '
                        f'(default {",".join(DEFAULT_SECTIONS)}; load takes ~3 min more)')
    p.add_argument('--json', action='store_true', help='print a JSON object instead of the table')
    p.add_argument('--markdown', action='store_true',
                   help='print Markdown tables (for the README) instead of plain text')


@command('bench', 'Speed of the estimators against peers (FilterPy, numpy, C, rosbags, rclpy echo)',
         _bench_args)
def cmd_bench(args: argparse.Namespace) -> int:
    from .model import load_model

    sections = [s for s in args.only.split(',') if s]
    if sections == ['all']:
        sections = list(SECTIONS)
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        print(f'ERROR: --only: unknown section {unknown[0]!r} (expected {", ".join(SECTIONS)})',
              file=sys.stderr)
        return 2
    repeats = max(3, args.repeats if not args.quick else min(args.repeats, 5))
    model = load_model(args.model)
    t_start = time.time()
    load_start = _load()
    rows: list[Row] = []
    extra: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix='sandwich-bench-') as tmpdir:
        tmp = Path(tmpdir)
        for section in sections:
            if not args.json:
                print(f'… {section}', file=sys.stderr, flush=True)
            if section == 'step':
                r, e = bench_step(model, repeats, quick=args.quick)
            elif section == 'sequence':
                r, e = bench_sequence(model, repeats, quick=args.quick, tmp=tmp)
            elif section == 'batch':
                r, e = bench_batch(model, repeats, quick=args.quick)
            elif section == 'bag':
                r, e = bench_bag(repeats, quick=args.quick, tmp=tmp)
            elif section == 'live':
                r, e = bench_live(quick=args.quick)
            else:
                r, e = bench_load(quick=args.quick)
            rows += r
            extra[section] = e
    gl = goals(rows)
    result = {
        'command': 'sandwich bench ' + ' '.join(sys.argv[2:] if sys.argv[1:2] == ['bench'] else []),
        'date': time.strftime('%Y-%m-%d %H:%M:%S %z'),
        'seconds': round(time.time() - t_start, 1),
        'model': model.name, 'machine': machine(),
        'load_average': {'start': load_start, 'end': _load()},
        'rows': [asdict(r) for r in rows],
        'goals': [asdict(g) for g in gl],
        'checks': extra,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    m = machine()
    load_end = _load()
    print(f'sandwich bench — model {model.name} (n = {model.n}), {result["date"]}, '
          f'{result["seconds"]} s')
    print(f'machine: {m.get("cpu", "?")}, {m["cpus"]} cpus, Python {m["python"]}, numpy '
          f'{m["numpy"]}, numba {m["numba"] or "absent"}, filterpy {m["filterpy"] or "absent"}; '
          f'load average {load_start and round(load_start[0], 2)} → '
          f'{load_end and round(load_end[0], 2)}')
    print('medians over interleaved repeats; spread = 10th–90th percentile; ratios from medians '
          'of the same run\n')
    head = ['what', 'median', 'spread', 'unit', 'ratio', 'note']
    fmt = _markdown if args.markdown else _table
    for section in sections:
        sec_rows = [r.cells() for r in rows if r.section == section]
        if sec_rows:
            print(f'**{section}**\n' if args.markdown else f'[{section}]')
            print(fmt(head, sec_rows))
            print()
    print('**goals (issue 6)**\n' if args.markdown else '[goals, issue 6]')
    print(fmt(['goal', 'target', 'measured', 'state'], [g.cells() for g in gl]))
    checks = {k: v for sec in extra.values() for k, v in sec.items()}
    if checks:
        print('\nchecks: ' + ', '.join(f'{k} = {v:.3g}' if isinstance(v, float) else f'{k} = {v}'
                                      for k, v in checks.items()))
    return 0


if __name__ == '__main__':
    if len(sys.argv) == 3 and sys.argv[1] == '--live-child':
        print(json.dumps(_live_child(json.loads(sys.argv[2]))))
        sys.exit(0)
    if len(sys.argv) == 3 and sys.argv[1] == '--load-child':
        print(json.dumps(_load_child(json.loads(sys.argv[2]))))
        sys.exit(0)
    from .cli import main
    sys.exit(main(['bench', *sys.argv[1:]]))
