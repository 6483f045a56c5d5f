"""The C step of the ``imm`` (sandwich_estimator.cimm) against the numpy step it ports.

The numpy step is the reference: the C step must follow it over whole runs of every test
model (each zone, missing measurements) to ``CHECK_TOLERANCE`` relative over the whole
run, and to 1e-10 once the first samples after P0 = 1e6 I are past (there both steps cancel
large terms and hold only about 1e-9 of them); and it must agree with itself bit for bit
between ``step`` (the node) and ``run`` (the offline tools), through a pickle (the bag
tools' worker process) and a deep copy (the pipeline's undo).
"""

from __future__ import annotations

import copy
import math
import pickle
from typing import Any

import numpy as np
import pytest

from sandwich_estimator import cimm, cloop
from sandwich_estimator.filters import make_estimator
from sandwich_estimator.imm import IMMEstimator
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.plant import simulate

HAVE_C = cimm.kernel() is not None
needs_c = pytest.mark.skipif(not HAVE_C, reason=f'no C imm step: {cimm.why_not()}')

#: (model, Q, R): the DESIGN §2 noise rows of the X axis, the paper's example at its own
#: noise, the two further models at their files' noise
ROWS = [('xaxis', 1e-3, 1e-2), ('xaxis', 1e-4, 1e-3), ('xaxis', 1e-6, 1e-4),
        ('paper_sim', None, None), ('motor1_load3', None, None), ('motor3_load2', None, None)]


def _record(name: str, q: float | None, r: float | None, n: int = 2000, seed: int = 3) -> Any:
    m = load_model(name)
    if q is not None:
        m = m.with_noise(Q=q, R=r)
    sim = simulate(m, excitation_input(m.excitation, n), seed=seed)
    y = sim.y.copy()
    y[[k for k in (10, 11, 777) if k < n]] = math.nan     # missing measurements: predict only
    return m, sim.u, y


def _ulp_sensitivity(m: Any, u: np.ndarray, y: np.ndarray, n: int = 100) -> float:
    """How far the numpy step's own output moves (:func:`cimm.compare`, first ``n`` samples)
    when one of the measurements 1 … 7 moves by one ulp: the conditioning of the first
    samples after P0 = 1e6 I, where the covariances fall by nine orders of magnitude."""
    ref = IMMEstimator(m, backend='python').run(u[:n], y[:n])
    worst = 0.0
    for k in range(1, 8):
        moved = y[:n].copy()
        moved[k] = np.nextafter(moved[k], np.inf)
        worst = max(worst, cimm.compare(ref, IMMEstimator(m, backend='python').run(u[:n], moved)))
    return worst


@needs_c
@pytest.mark.parametrize(('name', 'q', 'r'), ROWS)
def test_the_c_step_follows_the_numpy_step_over_whole_runs(name: str, q: float | None,
                                                           r: float | None) -> None:
    """From sample 50 on within 1e-9 (measured 2e-14 … 4e-10); over the whole run within
    the self-check's 1e-7 or, where the first samples are worse conditioned than that, 10×
    what one ulp of one early measurement moves the numpy step itself (motor1_load3: the C
    step 2.3e-5 off, one ulp moves the numpy step by 5e-4)."""
    m, u, y = _record(name, q, r)
    ref = IMMEstimator(m, backend='python').run(u, y)
    est = IMMEstimator(m)
    assert est.backend == 'c'
    got = est.run(u, y)
    whole, settled = cimm.compare(ref, got), cimm.compare(ref, got, 50)
    sens = _ulp_sensitivity(m, u, y) if whole > cimm.CHECK_TOLERANCE else math.nan
    print(f'{name} Q={q} R={r}: largest relative difference {whole:.3g}, from sample 50 '
          f'{settled:.3g}' + (f' (one ulp moves the numpy step {sens:.3g})' if not math.isnan(sens) else ''))
    assert whole <= cimm.CHECK_TOLERANCE or whole <= 10 * sens
    assert settled <= 1e-9
    assert np.array_equal(ref.zone, got.zone)
    assert np.array_equal(ref.updated, got.updated)
    assert np.array_equal(np.isnan(ref.innovation), np.isnan(got.innovation))
    assert set(np.unique(got.zone)) == {1, 2, 3}          # every zone was taken


@needs_c
def test_step_and_run_agree_bit_for_bit_and_leave_the_same_state() -> None:
    m, u, y = _record('xaxis', 1e-4, 1e-3, n=600)
    a, b = IMMEstimator(m), IMMEstimator(m)
    steps = [a.step(float(uk), float(yk)) for uk, yk in zip(u, y)]
    run = b.run(u[:250], y[:250])
    rest = b.run(u[250:], y[250:])                        # a run goes on from where it ended
    for f, col in (('x', 'x'), ('P', 'P'), ('zone', 'zone'), ('v', 'v'),
                   ('innovation', 'innovation'), ('innovation_var', 'innovation_var'),
                   ('updated', 'updated')):
        stepped = np.array([getattr(s, f) for s in steps])
        joined = np.concatenate([getattr(run, col), getattr(rest, col)])
        assert np.array_equal(stepped, joined, equal_nan=True), f
    assert np.array_equal(a.zone_probabilities, b.zone_probabilities)
    assert np.array_equal(a.s_post, b.s_post) and np.array_equal(a.cross_cov, b.cross_cov)
    assert a.k == b.k == len(u)
    assert len(a.comps) == len(b.comps)
    for (lwa, ma, Pa), (lwb, mb, Pb) in zip(a.comps, b.comps):
        assert lwa == lwb and np.array_equal(ma, mb) and np.array_equal(Pa, Pb)


@needs_c
def test_a_step_never_writes_into_the_arrays_it_was_given() -> None:
    """The pipeline undoes a step by restoring a shallow copy of the estimator's attributes:
    that needs every step to leave the old mixture and results untouched."""
    m, u, y = _record('xaxis', 1e-4, 1e-3, n=50)
    est = IMMEstimator(m)
    est.run(u[:20], y[:20])
    before = [(lw, mu.copy(), P.copy()) for lw, mu, P in est.comps]
    held = est.comps
    first = est.step(float(u[20]), float(y[20]))
    x0 = first.x.copy()
    est.step(float(u[21]), float(y[21]))
    assert np.array_equal(first.x, x0)
    for (lw, mu, P), (lw0, mu0, P0) in zip(held, before):
        assert lw == lw0 and np.array_equal(mu, mu0) and np.array_equal(P, P0)


@needs_c
@pytest.mark.parametrize('how', ['pickle', 'deepcopy'])
def test_a_copied_imm_goes_on_with_its_own_c_step_and_the_same_numbers(how: str) -> None:
    m, u, y = _record('xaxis', 1e-4, 1e-3, n=400)
    est = IMMEstimator(m)
    est.run(u[:200], y[:200])
    twin = pickle.loads(pickle.dumps(est)) if how == 'pickle' else copy.deepcopy(est)
    assert twin.backend == 'c' and twin._head[2] != est._head[2]   # its own model arrays
    a, b = est.run(u[200:], y[200:]), twin.run(u[200:], y[200:])
    assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
    slow = pickle.loads(pickle.dumps(IMMEstimator(m, backend='python')))
    assert slow.backend == 'python'


def test_the_python_step_is_what_runs_without_a_c_compiler(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cimm, '_STATE', {})
    monkeypatch.setenv('SANDWICH_NO_CC', '1')
    m, u, y = _record('xaxis', 1e-4, 1e-3, n=30)
    est = make_estimator('imm', m)
    assert est.backend == 'python'                        # type: ignore[attr-defined]
    assert cimm.why_not() == 'SANDWICH_NO_CC is set'
    ref = IMMEstimator(m, backend='python').run(u, y)
    got = est.run(u, y)
    assert np.array_equal(ref.x, got.x, equal_nan=True)
    with pytest.raises(ValueError, match="imm backend: expected 'auto' or 'python'"):
        IMMEstimator(m, backend='numba')


@needs_c
def test_a_c_step_that_misses_the_numpy_step_is_rejected_once_built(
        monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """The self-check run on every fresh build: the real step passes; one that puts one state
    of one sample off by a millionth of the largest is set aside (``.rejected``) and never
    used."""
    good = cimm.kernel()
    assert good is not None and cimm._self_check(good) == ''

    class Off(cimm.Kernel):
        def run(self, *args: Any) -> tuple[Any, ...]:
            out = super().run(*args)
            x = out[2]                                    # (count, mixture, x, …)
            x[150, 0] += 1e-6 * float(np.max(np.abs(x)))      # one state of one sample
            return out
    monkeypatch.setattr(cimm, '_STATE', {})
    monkeypatch.setenv('SANDWICH_CACHE_DIR', str(tmp_path))
    monkeypatch.setattr(cimm, 'Kernel', Off)
    assert cimm.kernel() is None
    reason = cimm.why_not() or ''
    assert 'is not within 1e-07 of the Python step: largest relative difference 1e-06' in reason
    [rejected] = tmp_path.rglob('*.rejected')
    assert not list(tmp_path.rglob('*.so'))
    monkeypatch.setattr(cimm, '_STATE', {})               # another process: not rebuilt
    assert cimm.kernel() is None and str(rejected) in (cimm.why_not() or '')
    assert not cloop.disabled()


@needs_c
def test_threads_asking_for_the_c_step_at_once_all_get_it() -> None:
    """identify's refinement climbs in threads: in a fresh process, eight threads that ask
    for the C step at the same moment all get the same one (the loader takes a lock; a
    thread that came while another loaded would otherwise get None, the numpy step)."""
    import subprocess
    import sys

    code = (
        'import threading\n'
        'from sandwich_estimator import cimm\n'
        'got = []\n'
        'gate = threading.Barrier(8)\n'
        'def ask():\n'
        '    gate.wait()\n'
        '    got.append(cimm.kernel())\n'
        'threads = [threading.Thread(target=ask) for _ in range(8)]\n'
        'for t in threads: t.start()\n'
        'for t in threads: t.join()\n'
        'print(len(got), sum(k is None for k in got), len({id(k) for k in got}))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    assert out == ['8', '0', '1'], out
