"""Fast kernels for the switched Kalman filters of :mod:`sandwich_estimator.filters`.

The kernels compute exactly the DESIGN §2 step of
:class:`~sandwich_estimator.filters.SwitchedKalmanFilter` (``mkf``, ``mkf_paper``, ``kf``,
``oracle``, a mode flag); the straightforward numpy code in ``filters`` stays the reference
they are tested against (to 1e-12, ``reference=True``):

* :class:`ScalarKernel` — Python source generated per model and compiled with
  :func:`compile` on first use: plain floats, every matrix line unrolled, zeros of the model
  skipped, P kept as its upper triangle.  It backs ``step`` (what the node calls) and,
  without numba, ``run``.  Used up to :data:`MAX_SCALAR_ORDER` states (numpy is faster
  beyond).
* :func:`run_sequence` with numba (the optional extra ``fast``) — one compiled loop over a
  whole sequence: :func:`unrolled_loop`, written out for the model's orders (up to
  :data:`MAX_UNROLLED_ORDER` states; compiled once, 1–25 s, then cached on disk), or
  :func:`_kernel_loop` for any orders.  Without numba, the scalar kernel's loop.
* the same loop in C (:mod:`.cloop`, backend ``c``), built with the system's C compiler on
  first use (once per model orders) and loaded with ctypes in about a millisecond: what
  ``auto`` takes for long sequences, unless numba is loaded and the model has at most 4
  states (:func:`auto_backend`).
* :func:`run_batch` — many independent runs (Monte Carlo): the numba loop per run, or
  numpy vectorised over the batch.

Every kernel but the numpy batch performs the same floating-point operations in the same
order, so ``step`` and ``run`` agree bit for bit whichever runs.  For one sample (h, K, T,
g, G are work values)::

    h = P Cᵀ                      S = C h + R
    K = h / S                     ν = y − C x,  x⁺ = x + K ν
    T = P − K hᵀ                  (= (I − K C) P)
    g = T Cᵀ                      P⁺ = T − g Kᵀ + (R K) Kᵀ   (Joseph form, upper triangle)
    x⁻ = A_i x⁺ + b,  b = B u + η_i
    G = A_i P⁺                    P⁻ = G A_iᵀ + Q

with every sum taken in ascending index order from 0.0 (the model's zeros add exact zeros).
``SANDWICH_NO_NUMBA=1`` in the environment disables numba; ``SANDWICH_CACHE_DIR`` sets where
the generated loops are kept (default ``~/.cache/sandwich_estimator``).
"""

from __future__ import annotations

import math
import os
import struct
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .errors import ConfigError
from .filters import RunResult, StepResult
from .model import SandwichModel

#: mode → the integer code the kernels take
MODE_CODES = {'mkf': 0, 'mkf_paper': 1, 'kf': 2, 'oracle': 3}

#: the scalar (generated) kernel is used up to this many states; numpy is faster beyond
MAX_SCALAR_ORDER = 8

#: ``run`` with backend ``auto`` imports numba for sequences at least this long (or once
#: it is loaded); shorter ones take the scalar loop (≈ 2.5 µs/sample, no import)
NUMBA_MIN_SAMPLES = 20000

#: StepResult arrays are views into blocks of this many slots (one allocation per block)
_BLOCK_SLOTS = 64


# --------------------------------------------------------------------------- the model as numbers


@dataclass(frozen=True, eq=False)
class KernelSpec:
    """Everything a kernel needs, as plain arrays: the model's matrices and the filter's noise.

    ``A[0]`` is the conventional KF's matrix (A21 = B22 C1), ``A[1..3]`` the zones' A_i —
    the very arrays the reference uses.
    """

    n1: int
    n2: int
    A: np.ndarray      #: (4, n, n)
    B: np.ndarray      #: (n,) B = [B11; 0]
    C: np.ndarray      #: (n,) C = [0, C2]
    C1: np.ndarray     #: (n1,)
    B22: np.ndarray    #: (n2,)
    eta1: np.ndarray   #: (n2,) η_1 lower part, B22 (−m1 D1)
    eta3: np.ndarray   #: (n2,) η_3 lower part, B22 (m2 D2)
    Q: np.ndarray      #: (n, n)
    R: float
    m1: float
    m2: float
    D1: float
    D2: float

    @property
    def n(self) -> int:
        return self.n1 + self.n2

    @classmethod
    def of(cls, model: SandwichModel, Q: np.ndarray, R: float) -> KernelSpec:
        n1 = model.n1
        bl = model.backlash
        A = np.empty((4, model.n, model.n))
        A[0] = model.A_kf
        A[1:] = model.A[1:]
        return cls(
            n1=n1, n2=model.n2, A=A,
            B=np.array(model.B, dtype=float), C=np.array(model.C, dtype=float),
            C1=np.array(model.C1, dtype=float), B22=np.array(model.B22, dtype=float),
            eta1=np.array(model.eta(1, 0.0)[n1:]), eta3=np.array(model.eta(3, 0.0)[n1:]),
            Q=np.array(Q, dtype=float), R=float(R),
            m1=float(bl.m1), m2=float(bl.m2), D1=float(bl.D1), D2=float(bl.D2))


def c1_dot(spec: KernelSpec, x: Any) -> float:
    """ô = C1 x̂1 summed as every kernel sums it (ascending, from 0.0)."""
    s = 0.0
    for c, xi in zip(spec.C1.tolist(), np.asarray(x, dtype=float)[:spec.n1].tolist()):
        s += c * xi
    return s


# --------------------------------------------------------------------------- code generation


def _lit(c: float) -> str:
    return repr(float(c))


def _dot(pairs: list[tuple[float, str]]) -> str:
    """Σ c·name in the given order, zero coefficients skipped, 1·name written as name."""
    terms = [name if c == 1.0 else f'{_lit(c)}*{name}' for c, name in pairs if c != 0.0]
    return ' + '.join(terms) if terms else '0.0'


class _Gen:
    """Writes the body of one DESIGN §2 step as Python lines over scalar variables.

    State names: ``x{i}`` (x̂), ``p{i}_{j}`` (P, i ≤ j), ``op`` (ô[k−1]), ``vp`` (v̂[k−1]).
    """

    def __init__(self, spec: KernelSpec, mode: str) -> None:
        self.s = spec
        self.mode = mode
        self.n = spec.n
        self.lines: list[str] = []
        self.ind = 1

    # helpers -------------------------------------------------------------------------
    def emit(self, line: str) -> None:
        self.lines.append('    ' * self.ind + line)

    @staticmethod
    def p(i: int, j: int) -> str:
        return f'p{min(i, j)}_{max(i, j)}'

    def state_names(self) -> list[str]:
        n = self.n
        return [f'x{i}' for i in range(n)] + [self.p(i, j) for i in range(n) for j in range(i, n)]

    def full_P(self) -> list[str]:
        return [self.p(i, j) for i in range(self.n) for j in range(self.n)]

    def o_expr(self) -> str:
        """ô = C1 x̂1."""
        return _dot([(self.s.C1[c], f'x{c}') for c in range(self.s.n1)])

    def zone_test(self) -> tuple[str, str]:
        """The backlash rule's two conditions (DESIGN §1), over ``o``, ``dlt``, ``vp``."""
        s = self.s
        up = f'o > vp / {_lit(s.m1)} + {_lit(s.D1)} and dlt >= 0.0'
        down = f'o < vp / {_lit(s.m2)} - {_lit(s.D2)} and dlt < 0.0'
        return up, down

    # the parts of a step -------------------------------------------------------------
    def gate(self) -> None:
        """mkf_paper: Φ = 1 only if the prior's zone is the memory zone (eq. 14)."""
        up, down = self.zone_test()
        self.emit('do = have')
        self.emit('if have:')
        self.ind += 1
        self.emit(f'o = {self.o_expr()}')
        self.emit('dlt = o - op')
        self.emit(f'if {up}:')
        self.emit('    do = False')
        self.emit(f'elif {down}:')
        self.emit('    do = False')
        self.ind -= 1

    def measurement(self) -> None:
        """The step's use of y_k: gated by Φ for ``mkf_paper``, else whenever it is there."""
        if self.mode == 'mkf_paper':
            self.gate()
            self.update('do')
        else:
            self.update('have')

    def update(self, do: str) -> None:
        """The Joseph-form measurement update, or the innovation alone."""
        s, n, p = self.s, self.n, self.p
        supp = [j for j in range(n) if s.C[j] != 0.0]
        cx = _dot([(s.C[j], f'x{j}') for j in range(n)])
        for i in range(n):                                           # h = P Cᵀ
            self.emit(f'h{i} = {_dot([(s.C[j], p(i, j)) for j in range(n)])}')
        self.emit(f'S = {_dot([(s.C[i], f"h{i}") for i in range(n)])} + {_lit(s.R)}')  # S = C h + R
        self.emit(f'if {do}:')
        self.ind += 1
        for i in range(n):
            self.emit(f'K{i} = h{i} / S')                            # K = h / S
        self.emit(f'nu = y - ({cx})')                                # ν = y − C x
        for i in range(n):
            self.emit(f'x{i} = x{i} + K{i}*nu')                       # x⁺ = x + K ν
        need = sorted({(i, l) for i in range(n) for l in supp})
        for i, j in need:
            self.emit(f't{i}_{j} = {p(i, j)} - K{i}*h{j}')            # T = P − K hᵀ (for g)
        for i in range(n):
            self.emit(f'g{i} = {_dot([(s.C[l], f"t{i}_{l}") for l in range(n)])}')  # g = T Cᵀ
            self.emit(f'r{i} = {_lit(s.R)}*K{i}')                     # R K
        for i in range(n):
            for j in range(i, n):                                    # P⁺ = T − g Kᵀ + R K Kᵀ
                t = f't{i}_{j}' if j in supp else f'{p(i, j)} - K{i}*h{j}'
                self.emit(f'{p(i, j)} = {t} - g{i}*K{j} + r{i}*K{j}')
        self.emit('upd = True')
        self.ind -= 1
        self.emit('else:')
        self.ind += 1
        self.emit('upd = False')
        self.emit(f'nu = (y - ({cx})) if have else nan')
        self.ind -= 1

    def predict(self, z: int, eta: str) -> None:
        """x⁻ = A_z x + b, P⁻ = A_z P Aᵀ_z + Q; ``eta``: 'lit' (η from the spec), 'vp' or 'none'."""
        s, n, p = self.s, self.n, self.p
        A = s.A[z]
        n1 = s.n1
        for i in range(n):
            row = _dot([(A[i, j], f'x{j}') for j in range(n)])
            if i < n1:
                b = f'{_lit(s.B[i])}*u' if s.B[i] != 0.0 else None       # b = B u
            elif eta == 'lit':
                e = (s.eta1 if z == 1 else s.eta3)[i - n1]
                b = _lit(e) if e != 0.0 else None                     # b = η_i
            elif eta == 'vp':
                b = f'{_lit(s.B22[i - n1])}*vpe' if s.B22[i - n1] != 0.0 else None  # B22 v[k−1]
            else:
                b = None
            if b is None:
                expr = row
            elif row == '0.0':
                expr = b
            else:
                expr = f'{row} + {b}'
            self.emit(f'nx{i} = {expr}')                              # x⁻ = A x + b
        for i in range(n):
            for l in range(n):                                       # G = A P
                self.emit(f'q{i}_{l} = {_dot([(A[i, m], p(m, l)) for m in range(n)])}')
        for i in range(n):
            for j in range(i, n):                                    # P⁻ = G Aᵀ + Q
                expr = _dot([(A[j, l], f'q{i}_{l}') for l in range(n)])
                if s.Q[i, j] != 0.0:
                    expr = f'{expr} + {_lit(s.Q[i, j])}' if expr != '0.0' else _lit(s.Q[i, j])
                self.emit(f'n{p(i, j)} = {expr}')

    def zone_and_predict(self, tail: Callable[[], None]) -> None:
        """Zone i_k and v̂_k from the posterior, then the prediction; ``tail`` ends each branch."""
        s = self.s
        self.emit(f'o = {self.o_expr()}')
        if self.mode == 'kf':
            self.emit('zone = 0')
            self.emit('v = o')                                       # v = o: backlash ignored
            self.predict(0, 'none')
            tail()
            return
        if self.mode == 'oracle':
            self.emit('vpe = tvp')
            for k, z in enumerate((1, 3, 2)):
                head = 'if' if k == 0 else 'elif'
                self.emit(f'{head} zone == {z}:' if z != 2 else 'else:')
                self.ind += 1
                if z == 1:
                    self.emit(f'v = {_lit(s.m1)} * (o - {_lit(s.D1)})')  # v = m1 (ô − D1)
                elif z == 3:
                    self.emit(f'v = {_lit(s.m2)} * (o + {_lit(s.D2)})')  # v = m2 (ô + D2)
                else:
                    self.emit('v = tvp')                             # v = v[k−1]
                self.predict(z, 'vp' if z == 2 else 'lit')
                tail()
                self.ind -= 1
            return
        up, down = self.zone_test()
        self.emit('dlt = o - op')
        self.emit('vpe = vp')
        for k, (z, cond) in enumerate(((1, up), (3, down), (2, None))):
            self.emit(f'if {cond}:' if k == 0 else (f'elif {cond}:' if cond else 'else:'))
            self.ind += 1
            self.emit(f'zone = {z}')
            if z == 1:
                self.emit(f'v = {_lit(s.m1)} * (o - {_lit(s.D1)})')      # zone 1: v = m1 (ô − D1)
            elif z == 3:
                self.emit(f'v = {_lit(s.m2)} * (o + {_lit(s.D2)})')      # zone 3: v = m2 (ô + D2)
            else:
                self.emit('v = vp')                                  # zone 2: v = v[k−1]
            self.predict(z, 'vp' if z == 2 else 'lit')
            tail()
            self.ind -= 1


def _step_source(spec: KernelSpec, mode: str) -> str:
    """Source of ``step(self, u, y, truth)`` for one model and mode."""
    g = _Gen(spec, mode)
    n = spec.n
    names = g.state_names()
    slot = n + n * n
    g.emit(f'({", ".join(names)},) = self._s')
    g.emit('op = self.o_prev')
    g.emit('vp = self.v_prev')
    g.emit('u = float(u)')
    g.emit('if u - u != 0.0:')                        # a non-finite input: the reference path
    g.emit('    return self._reference_step(u, y, truth)')
    g.emit('if y is None:')
    g.emit('    have = False')
    g.emit('else:')
    g.emit('    y = float(y)')
    g.emit('    have = y - y == 0.0')
    if mode == 'oracle':
        g.emit('if truth is None:')
        g.emit('    raise ConfigError(ORACLE_MSG)')
        g.emit('zone = int(truth.zone)')
        g.emit('tvp = float(truth.v_prev)')
        g.emit('if zone != 1 and zone != 2 and zone != 3:')
        g.emit('    return self._reference_step(u, y, truth)')
    g.measurement()

    def tail() -> None:
        g.emit(f'self._s = ({", ".join("n" + nm for nm in names)},)')

    g.zone_and_predict(tail)
    g.emit('i = self._slot')
    g.emit(f'if i == {_BLOCK_SLOTS}:')
    g.emit('    new_block(self)')
    g.emit('    i = 0')
    g.emit('self._slot = i + 1')
    g.emit(f'pack(self._mv, i*{8 * slot}, {", ".join([f"x{i}" for i in range(n)] + g.full_P())})')
    g.emit('res = new(StepResult, (self._bx[i], self._bP[i], zone, v, nu, S, upd))')
    g.emit('self.o_prev = o')
    g.emit('self.v_prev = v')
    g.emit('self.k += 1')
    g.emit('return res')
    return 'def step(self, u, y, truth=None):\n' + '\n'.join(g.lines) + '\n'


def run_row(n: int) -> int:
    """Values per row the generated ``run`` packs: x̂ (n), P's upper triangle row by row
    (n (n + 1) / 2), zone, v̂, ν, S, updated."""
    return n + n * (n + 1) // 2 + 5


def _run_source(spec: KernelSpec, mode: str) -> str:
    """Source of ``run(s, op, vp, U, Y, TZ, TV, mv)``: the step in a loop, rows
    (:func:`run_row`) packed into mv.  Each branch of the prediction packs the posterior
    (still in the state names) and then moves the prior into them, one assignment each: no
    tuples built per step (≈ 15 % of the loop's time)."""
    g = _Gen(spec, mode)
    n = spec.n
    names = g.state_names()
    width = 8 * run_row(n)
    g.emit(f'({", ".join(names)},) = s')
    if mode == 'oracle':
        g.emit('for k, u, y, zone, tvp in zip(range(len(U)), U, Y, TZ, TV):')
    else:
        g.emit('for k, u, y in zip(range(len(U)), U, Y):')
    g.ind += 1
    g.emit('have = y - y == 0.0')
    g.measurement()

    def tail() -> None:
        g.emit(f'pack(mv, k*{width}, {", ".join(names)}, float(zone), v, nu, S, '
               '1.0 if upd else 0.0)')
        for nm in names:
            g.emit(f'{nm} = n{nm}')

    g.zone_and_predict(tail)
    g.emit('op = o')
    g.emit('vp = v')
    g.ind -= 1
    g.emit(f'return ({", ".join(names)},), op, vp')
    return 'def run(s, op, vp, U, Y, TZ, TV, mv):\n' + '\n'.join(g.lines) + '\n'


ORACLE_MSG = 'oracle: needs the true zone and v[k−1] at every step'


def new_block(est: Any) -> None:
    """Give ``est`` a fresh block of StepResult slots: ``_mv`` (bytes), ``_bx``, ``_bP`` views."""
    n = est.model.n
    blk = np.empty((_BLOCK_SLOTS, n + n * n))
    est._mv = blk.data.cast('B')
    est._bx = blk[:, :n]
    est._bP = blk[:, n:].reshape(_BLOCK_SLOTS, n, n)
    est._slot = 0
_CODE_CACHE: dict[str, Any] = {}


def _compile(source: str, name: str, fmt: str) -> Any:
    """Compile generated source once (cached by its text)."""
    key = source
    fn = _CODE_CACHE.get(key)
    if fn is None:
        namespace: dict[str, Any] = {
            'nan': math.nan, 'pack': struct.Struct(fmt).pack_into, 'new': tuple.__new__,
            'StepResult': StepResult, 'ConfigError': ConfigError, 'ORACLE_MSG': ORACLE_MSG,
            'new_block': new_block,
        }
        exec(compile(source, f'<sandwich_estimator.fast {name}>', 'exec'), namespace)  # noqa: S102
        fn = namespace[name]
        if len(_CODE_CACHE) > 256:
            _CODE_CACHE.clear()
        _CODE_CACHE[key] = fn
    return fn


class ScalarKernel:
    """Generated scalar code for one model, mode and noise: ``step`` and ``run``."""

    def __init__(self, spec: KernelSpec, mode: str) -> None:
        self.spec = spec
        self.mode = mode
        self._iu = np.triu_indices(spec.n)
        self._step: Callable[..., StepResult] | None = None
        self._run: Callable[..., Any] | None = None

    # the code, generated and compiled on first use (a filter that never steps costs nothing)
    @property
    def step_source(self) -> str:
        return _step_source(self.spec, self.mode)

    @property
    def run_source(self) -> str:
        return _run_source(self.spec, self.mode)

    @property
    def step(self) -> Callable[..., StepResult]:
        """``step(est, u, y, truth)``: one sample, on the state tuple ``est._s``."""
        if self._step is None:
            n = self.spec.n
            self._step = _compile(self.step_source, 'step', f'<{n + n * n}d')
        return self._step

    @property
    def run_loop(self) -> Callable[..., Any]:
        """``run(s, op, vp, U, Y, TZ, TV, mv)``: the step over lists, rows packed into ``mv``."""
        if self._run is None:
            n = self.spec.n
            self._run = _compile(self.run_source, 'run', f'<{run_row(n)}d')
        return self._run

    def o_of(self, x: Any) -> float:
        """ô = C1 x̂1 as the generated code computes it."""
        return c1_dot(self.spec, x)

    # state conversion ------------------------------------------------------------------
    def pack_state(self, x: np.ndarray, P: np.ndarray) -> tuple[float, ...]:
        """(x..., P upper triangle row by row) as Python floats."""
        return tuple(np.asarray(x, dtype=float).tolist()) + tuple(
            np.asarray(P, dtype=float)[self._iu].tolist())

    def state_x(self, s: tuple[float, ...]) -> np.ndarray:
        return np.array(s[:self.spec.n])

    def state_P(self, s: tuple[float, ...]) -> np.ndarray:
        n = self.spec.n
        P = np.empty((n, n))
        P[self._iu] = s[n:]
        P.T[self._iu] = s[n:]
        return P


# --------------------------------------------------------------------------- health check


def healthy(result: StepResult) -> bool:
    """``EstimationPipeline._healthy`` without numpy calls (same answer, ≈ 8× faster at n = 4).

    Finite x̂, P and v̂, and P symmetric to 1e-9 of its largest entry.  A finite sum proves
    every entry finite; exact symmetry (what the fast step gives) settles the second test.
    """
    if not math.isfinite(result.v):
        return False
    xs = result.x.tolist()
    rows = result.P.tolist()
    total = sum(xs)
    for row in rows:
        total += sum(row)
    if not math.isfinite(total) and not (               # a non-finite entry, or an overflow
            all(map(math.isfinite, xs)) and all(math.isfinite(a) for row in rows for a in row)):
        return False
    n = len(rows)
    for i in range(n):
        ri = rows[i]
        for j in range(i + 1, n):
            if ri[j] != rows[j][i]:
                break
        else:
            continue
        break
    else:
        return True                                    # exactly symmetric
    scale = max(abs(a) for row in rows for a in row)
    asym = max(abs(rows[i][j] - rows[j][i]) for i in range(n) for j in range(n))
    return asym <= 1e-9 * max(scale, 1e-300)


def psd_ok(P: Any) -> bool:
    """Whether a symmetric P is positive semi-definite to rounding: its smallest eigenvalue
    > −δ, δ = 1e-12 · max diag P (≤ 1e-12 ‖P‖), tested as a Cholesky factorisation of P + δI
    (≈ 4 µs at n = 4; the pipeline runs it every ``psd_every`` steps).  Non-finite: False.

    ``pipeline._psd_rows`` is this over a stack, with the same operations in the same order.
    """
    rows = P.tolist() if isinstance(P, np.ndarray) else [list(r) for r in P]
    n = len(rows)
    scale = 0.0
    for i in range(n):
        scale = max(scale, rows[i][i])          # a NaN is skipped: it fails below
    delta = 1e-12 * scale
    L = [[0.0] * n for _ in range(n)]
    for j in range(n):
        Lj = L[j]
        s = rows[j][j] + delta                  # s = P_jj + δ − Σ_q L_jq²
        for q in range(j):
            s = s - Lj[q] * Lj[q]
        if not s > 0.0:
            return False
        d = math.sqrt(s)                        # L_jj = √s
        Lj[j] = d
        for i in range(j + 1, n):
            Li = L[i]
            t = rows[i][j]                      # L_ij = (P_ij − Σ_q L_iq L_jq) / L_jj
            for q in range(j):
                t = t - Li[q] * Lj[q]
            Li[j] = t / d
    return True


# --------------------------------------------------------------------------- numba loop


def _kernel_loop(mode: int, A: np.ndarray, B: np.ndarray, C: np.ndarray, C1: np.ndarray,
                 B22: np.ndarray, eta1: np.ndarray, eta3: np.ndarray, Q: np.ndarray, R: float,
                 m1: float, m2: float, D1: float, D2: float, n1: int,
                 x: np.ndarray, P: np.ndarray, op: float, vp: float,
                 U: np.ndarray, Y: np.ndarray, TZ: np.ndarray, TV: np.ndarray,
                 ox: np.ndarray, oP: np.ndarray, oz: np.ndarray, ov: np.ndarray,
                 onu: np.ndarray, oS: np.ndarray, oupd: np.ndarray) -> tuple[float, float]:
    """The whole-sequence loop for any orders (compiled with numba; also plain Python).

    ``x``, ``P`` (the prior, P symmetric) are updated in place; returns ``(ô, v̂)`` of the
    last sample.  ``oP`` of length 0 skips storing the covariances.  Every sum runs in
    ascending index order from 0.0 over the structurally non-zero range (C = [0, C2],
    A12 = 0, and A21 = 0 in zone 2); the model's other zeros add exact zeros.  That is the
    generated scalar code's order, so both give bit-identical results.

    The loops are ordered so that the innermost one runs along a row (contiguous, and
    independent from one index to the next, so the compiler vectorises it) while each
    element's own sum still takes its terms in that order: P Cᵀ and P⁻ = (A P) Aᵀ are
    accumulated row by row (P symmetric: column i of P is its row i), the latter over the
    rows of A_z transposed, with the entries outside a row's structural range set to 0.0
    (adding an exact zero leaves a sum as it is).
    """
    n = x.shape[0]
    N = U.shape[0]
    keep_P = oP.shape[0] > 0
    h = np.empty(n)
    K = np.empty(n)
    g = np.empty(n)
    T = np.empty((n, n))
    G = np.empty((n, n))
    xn = np.empty(n)
    acc = np.empty(n)
    # AT[z, l, j] = A[z, j, l] inside row j's structural range, else 0.0
    AT = np.zeros((4, n, n))
    for z in range(4):
        lo2 = n1 if z == 2 else 0
        for j in range(n):
            lo = lo2 if j >= n1 else 0
            hi = n1 if j < n1 else n
            for ll in range(lo, hi):
                AT[z, ll, j] = A[z, j, ll]
    nan = np.nan
    for k in range(N):
        u = U[k]
        y = Y[k]
        have = y - y == 0.0
        do = have
        if mode == 1 and have:                        # the gate Φ of eq. (14) on the prior
            o = 0.0
            for c in range(n1):
                o += C1[c] * x[c]
            dlt = o - op
            if (o > vp / m1 + D1 and dlt >= 0.0) or (o < vp / m2 - D2 and dlt < 0.0):
                do = False                            # zone 1 or 3: no update
        for i in range(n):                            # h = P Cᵀ (row by row: P = Pᵀ)
            h[i] = 0.0
        for j in range(n1, n):
            c = C[j]
            Pj = P[j]
            for i in range(n):
                h[i] += c * Pj[i]
        s = 0.0
        for i in range(n1, n):                        # S = C h + R
            s += C[i] * h[i]
        S = s + R
        cx = 0.0
        for j in range(n1, n):
            cx += C[j] * x[j]
        if do:
            for i in range(n):
                K[i] = h[i] / S                       # K = h / S
            nu = y - cx                               # ν = y − C x
            for i in range(n):
                x[i] = x[i] + K[i] * nu               # x⁺ = x + K ν
            for i in range(n):
                ki = K[i]
                for j in range(n):
                    T[i, j] = P[i, j] - ki * h[j]     # T = P − K hᵀ
            for i in range(n):
                g[i] = 0.0
            for j in range(n1, n):                    # g = T Cᵀ; T[i, j] = P[j, i] − K[i] h[j]
                c = C[j]
                hj = h[j]
                for i in range(n):
                    g[i] += c * (P[j, i] - K[i] * hj)
            for i in range(n):
                r = R * K[i]
                gi = g[i]
                for j in range(i, n):                 # P⁺ = T − g Kᵀ + R K Kᵀ (upper part)
                    P[i, j] = T[i, j] - gi * K[j] + r * K[j]
            for i in range(n):
                for j in range(i):
                    P[i, j] = P[j, i]
            upd = True
        else:
            nu = y - cx if have else nan
            upd = False
        for i in range(n):
            ox[k, i] = x[i]
        if keep_P:
            for i in range(n):
                for j in range(n):
                    oP[k, i, j] = P[i, j]
        onu[k] = nu
        oS[k] = S
        oupd[k] = upd
        # zone i_k and v̂_k from the posterior
        o = 0.0
        for c in range(n1):
            o += C1[c] * x[c]
        if mode == 2:
            z = 0
            v = o                                     # kf: v = o
            vpe = 0.0
        elif mode == 3:
            z = TZ[k]
            vpe = TV[k]
            if z == 1:
                v = m1 * (o - D1)
            elif z == 3:
                v = m2 * (o + D2)
            else:
                v = vpe
        else:
            dlt = o - op
            vpe = vp
            if o > vp / m1 + D1 and dlt >= 0.0:
                z = 1
                v = m1 * (o - D1)
            elif o < vp / m2 - D2 and dlt < 0.0:
                z = 3
                v = m2 * (o + D2)
            else:
                z = 2
                v = vp
        oz[k] = z
        ov[k] = v
        # the prediction with A_z (A[0]: the conventional KF)
        lo2 = n1 if z == 2 else 0
        for i in range(n):
            lo = lo2 if i >= n1 else 0
            hi = n1 if i < n1 else n
            s = 0.0
            for j in range(lo, hi):
                s += A[z, i, j] * x[j]
            if i < n1:
                b = B[i] * u                          # b = B u
            elif z == 1:
                b = eta1[i - n1]                      # η_1
            elif z == 3:
                b = eta3[i - n1]                      # η_3
            elif z == 2:
                b = B22[i - n1] * vpe                 # η_2 = B22 v[k−1]
            else:
                b = 0.0
            xn[i] = s + b                             # x⁻ = A x + b
            Gi = G[i]
            for ll in range(n):                       # G = A P
                Gi[ll] = 0.0
            for j in range(lo, hi):
                a = A[z, i, j]
                Pj = P[j]
                for ll in range(n):
                    Gi[ll] += a * Pj[ll]
        for i in range(n):
            x[i] = xn[i]
        for i in range(n):                            # P⁻ = G Aᵀ + Q (upper part, row i)
            for j in range(i, n):
                acc[j] = 0.0
            for ll in range(n):
                gl = G[i, ll]
                ATl = AT[z, ll]
                for j in range(i, n):
                    acc[j] += ATl[j] * gl
            for j in range(i, n):
                e = acc[j] + Q[i, j]
                P[i, j] = e
                P[j, i] = e
        op = o
        vp = v
    return op, vp


# --------------------------------------------------------------------------- numba, per order


#: orders n = n1 + n2 up to this get a numba loop generated for them (unrolled, scalars in
#: registers); larger ones use the generic loop
MAX_UNROLLED_ORDER = 8


def _unrolled_source(n1: int, n2: int) -> str:
    """:func:`_kernel_loop` written out for fixed orders: the same operations in the same order.

    Loops over indices become straight-line code on scalars; matrix entries are still read
    from the arrays (so one compiled loop serves every model of these orders).  Sums run
    densely from 0.0 in ascending order over the generic loop's ranges, or over ranges that
    only add the exact zeros of A21 in zone 2, so the results are bit-identical.
    """
    n = n1 + n2
    L: list[str] = []

    def e(ind: int, line: str) -> None:
        L.append('    ' * ind + line)

    def p(i: int, j: int) -> str:
        return f'p{min(i, j)}_{max(i, j)}'

    def acc(terms: list[str]) -> str:
        return '0.0' + ''.join(f' + {t}' for t in terms)

    hi = [n1 if i < n1 else n for i in range(n)]     # A12 = 0: rows of L1 stop at n1
    e(0, f'def run_{n1}x{n2}(mode, A, B, C, C1, B22, eta1, eta3, Q, R, m1, m2, D1, D2, n1,')
    e(0, '               x, P, op, vp, U, Y, TZ, TV, ox, oP, oz, ov, onu, oS, oupd):')
    e(1, 'N = U.shape[0]')
    e(1, 'keep_P = oP.shape[0] > 0')
    e(1, 'nan = np.nan')
    for i in range(n):
        e(1, f'x{i} = x[{i}]')
        for j in range(i, n):
            e(1, f'{p(i, j)} = P[{i}, {j}]')
    for j in range(n1, n):
        e(1, f'c{j} = C[{j}]')
    for c in range(n1):
        e(1, f'd{c} = C1[{c}]')
        e(1, f'b{c} = B[{c}]')
    for r in range(n2):
        e(1, f'e1_{r} = eta1[{r}]')
        e(1, f'e3_{r} = eta3[{r}]')
        e(1, f'bb{r} = B22[{r}]')
    for i in range(n):
        for j in range(i, n):
            e(1, f'q{i}_{j} = Q[{i}, {j}]')
    o_expr = acc([f'd{c} * x{c}' for c in range(n1)])
    e(1, 'for k in range(N):')
    e(2, 'u = U[k]')
    e(2, 'y = Y[k]')
    e(2, 'have = y - y == 0.0')
    e(2, 'do = have')
    e(2, 'if mode == 1 and have:')
    e(3, f'o = {o_expr}')
    e(3, 'dlt = o - op')
    e(3, 'if (o > vp / m1 + D1 and dlt >= 0.0) or (o < vp / m2 - D2 and dlt < 0.0):')
    e(4, 'do = False')
    for i in range(n):
        e(2, f'h{i} = {acc([f"c{j} * {p(i, j)}" for j in range(n1, n)])}')
    e(2, f'S = {acc([f"c{i} * h{i}" for i in range(n1, n)])} + R')
    e(2, f'cx = {acc([f"c{j} * x{j}" for j in range(n1, n)])}')
    e(2, 'if do:')
    for i in range(n):
        e(3, f'K{i} = h{i} / S')
    e(3, 'nu = y - cx')
    for i in range(n):
        e(3, f'x{i} = x{i} + K{i} * nu')
    for i in range(n):
        for j in range(n):
            e(3, f't{i}_{j} = {p(i, j)} - K{i} * h{j}')
    for i in range(n):
        e(3, f'g{i} = {acc([f"c{j} * t{i}_{j}" for j in range(n1, n)])}')
    for i in range(n):
        e(3, f'r{i} = R * K{i}')
        for j in range(i, n):
            e(3, f'{p(i, j)} = t{i}_{j} - g{i} * K{j} + r{i} * K{j}')
    e(3, 'upd = True')
    e(2, 'else:')
    e(3, 'nu = y - cx if have else nan')
    e(3, 'upd = False')
    for i in range(n):
        e(2, f'ox[k, {i}] = x{i}')
    e(2, 'if keep_P:')
    for i in range(n):
        for j in range(n):
            e(3, f'oP[k, {i}, {j}] = {p(i, j)}')
    e(2, 'onu[k] = nu')
    e(2, 'oS[k] = S')
    e(2, 'oupd[k] = upd')
    e(2, f'o = {o_expr}')
    e(2, 'if mode == 2:')
    e(3, 'z = 0')
    e(3, 'v = o')
    e(3, 'vpe = 0.0')
    e(2, 'elif mode == 3:')
    e(3, 'z = TZ[k]')
    e(3, 'vpe = TV[k]')
    e(3, 'if z == 1:')
    e(4, 'v = m1 * (o - D1)')
    e(3, 'elif z == 3:')
    e(4, 'v = m2 * (o + D2)')
    e(3, 'else:')
    e(4, 'v = vpe')
    e(2, 'else:')
    e(3, 'dlt = o - op')
    e(3, 'vpe = vp')
    e(3, 'if o > vp / m1 + D1 and dlt >= 0.0:')
    e(4, 'z = 1')
    e(4, 'v = m1 * (o - D1)')
    e(3, 'elif o < vp / m2 - D2 and dlt < 0.0:')
    e(4, 'z = 3')
    e(4, 'v = m2 * (o + D2)')
    e(3, 'else:')
    e(4, 'z = 2')
    e(4, 'v = vp')
    e(2, 'oz[k] = z')
    e(2, 'ov[k] = v')
    for i in range(n1):
        e(2, f'bv{i} = b{i} * u')
    for z, src in ((1, 'e1_'), (3, 'e3_'), (2, None), (0, None)):
        head = 'if' if z == 1 else ('elif' if z != 0 else 'else')
        e(2, f'{head} z == {z}:' if z != 0 else 'else:')
        for r in range(n2):
            if src is not None:
                e(3, f'bv{n1 + r} = {src}{r}')
            elif z == 2:
                e(3, f'bv{n1 + r} = bb{r} * vpe')
            else:
                e(3, f'bv{n1 + r} = 0.0')
    for i in range(n):
        e(2, f'xn{i} = {acc([f"A[z, {i}, {j}] * x{j}" for j in range(hi[i])])} + bv{i}')
        for ll in range(n):
            e(2, f'G{i}_{ll} = {acc([f"A[z, {i}, {j}] * {p(j, ll)}" for j in range(hi[i])])}')
    for i in range(n):
        e(2, f'x{i} = xn{i}')
    for j in range(n):
        for i in range(j + 1):
            terms = [f'A[z, {j}, {ll}] * G{i}_{ll}' for ll in range(hi[j])]
            e(2, f'{p(i, j)} = {acc(terms)} + q{i}_{j}')
    e(2, 'op = o')
    e(2, 'vp = v')
    for i in range(n):
        e(1, f'x[{i}] = x{i}')
        for j in range(n):
            e(1, f'P[{i}, {j}] = {p(i, j)}')
    e(1, 'return op, vp')
    return 'import numpy as np\n\n\n' + '\n'.join(L) + '\n'


def _cache_dir() -> Path:
    """Where generated kernels live (numba caches their machine code beside them)."""
    base = os.environ.get('SANDWICH_CACHE_DIR') or os.path.join(
        os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache'),
        'sandwich_estimator')
    path = Path(base) / 'kernels'
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / '.write_test'
        probe.write_text('')
        probe.unlink()
    except OSError:
        path = Path(tempfile.gettempdir()) / f'sandwich_estimator-{os.getuid()}' / 'kernels'
        path.mkdir(parents=True, exist_ok=True)
    return path


def _unrolled_path(n1: int, n2: int) -> tuple[str, str, Path]:
    src = _unrolled_source(n1, n2)
    import hashlib

    name = f'sandwich_kernel_{n1}x{n2}_{hashlib.sha256(src.encode()).hexdigest()[:12]}'
    return src, name, _cache_dir() / f'{name}.py'


def unrolled_ready(n1: int, n2: int) -> bool:
    """Whether the loop for these orders is loaded or compiled on disk (cheap to use)."""
    if f'unrolled_{n1}x{n2}' in _NUMBA:
        return True
    if n1 + n2 > MAX_UNROLLED_ORDER:
        return False
    _, name, path = _unrolled_path(n1, n2)
    return any((path.parent / '__pycache__').glob(f'{name}.*.nbi'))


def unrolled_loop(n1: int, n2: int) -> Callable[..., tuple[float, float]] | None:
    """The numba loop generated for orders (n1, n2), compiled on first call and cached on
    disk; None without numba or beyond :data:`MAX_UNROLLED_ORDER` states."""
    if n1 + n2 > MAX_UNROLLED_ORDER or numba_loop() is None:
        return None
    key = f'unrolled_{n1}x{n2}'
    if key not in _NUMBA:
        import importlib.util

        import numba

        src, name, path = _unrolled_path(n1, n2)
        if not path.is_file() or path.read_text() != src:
            tmp = path.with_suffix(f'.{os.getpid()}.tmp')
            tmp.write_text(src)
            os.replace(tmp, path)
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module                    # numba's cache finds it by name
        spec.loader.exec_module(module)
        _NUMBA[key] = numba.njit(cache=True, nogil=True)(getattr(module, f'run_{n1}x{n2}'))
    loop: Callable[..., tuple[float, float]] = _NUMBA[key]
    return loop


def _kernel_batch(loop: Any, mode: int, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                  C1: np.ndarray, B22: np.ndarray, eta1: np.ndarray, eta3: np.ndarray,
                  Q: np.ndarray, R: float, m1: float, m2: float, D1: float, D2: float, n1: int,
                  x0: np.ndarray, P0: np.ndarray, o0: float,
                  U: np.ndarray, Y: np.ndarray, TZ: np.ndarray, TV: np.ndarray,
                  ox: np.ndarray, oP: np.ndarray, oz: np.ndarray, ov: np.ndarray,
                  onu: np.ndarray, oS: np.ndarray, oupd: np.ndarray) -> None:
    """:func:`_kernel_loop` once per run (row of U), each from x0, P0, ô = o0, v̂ = 0."""
    for r in range(U.shape[0]):
        x = x0.copy()
        P = P0.copy()
        loop(mode, A, B, C, C1, B22, eta1, eta3, Q, R, m1, m2, D1, D2, n1, x, P, o0, 0.0,
             U[r], Y[r], TZ[r], TV[r], ox[r], oP[r], oz[r], ov[r], onu[r], oS[r], oupd[r])


def _numba_disabled() -> bool:
    return os.environ.get('SANDWICH_NO_NUMBA', '') not in ('', '0')


_NUMBA: dict[str, Any] = {}


def numba_loop() -> Callable[..., tuple[float, float]] | None:
    """The compiled whole-sequence loop, or None without numba (or SANDWICH_NO_NUMBA=1)."""
    if _numba_disabled():
        return None
    if 'loop' not in _NUMBA:
        try:
            import numba
        except ImportError:
            _NUMBA['loop'] = None
        else:
            compiled = numba.njit(cache=True, nogil=True)(_kernel_loop)
            _NUMBA['loop'] = compiled
            # not cached on disk: its argument is a compiled function, which numba's cache
            # does not tell apart (it would hand one order's loop to another); ≈ 1 s per process
            batch = numba.njit(nogil=True)(_kernel_batch)
            _NUMBA['batch_jit'] = batch
            _NUMBA['batch'] = lambda *args: batch(compiled, *args)
    loop: Callable[..., tuple[float, float]] | None = _NUMBA['loop']
    return loop


def numba_batch(n1: int = 0, n2: int = 0, *, unrolled: bool = False) -> Callable[..., None] | None:
    """The compiled loop over many runs (one call), or None without numba.

    ``unrolled``: with the loop compiled for orders (n1, n2) where there is one.
    """
    generic = numba_loop()
    if generic is None:
        return None
    loop = (unrolled_loop(n1, n2) if unrolled else None) or generic
    if loop is generic:
        batch: Callable[..., None] = _NUMBA['batch']
        return batch
    compiled = _NUMBA['batch_jit']
    return lambda *args: compiled(loop, *args)


def have_numba() -> bool:
    """Whether the compiled loop is available."""
    return numba_loop() is not None


# --------------------------------------------------------------------------- whole sequences


class SequenceOut(NamedTuple):
    result: RunResult
    x: np.ndarray       #: the prior x̂[N|N−1] after the last sample
    P: np.ndarray       #: P[N|N−1]
    o_prev: float
    v_prev: float


def _truth_arrays(mode: str, N: int, zones: Any, v_prev: Any) -> tuple[np.ndarray, np.ndarray]:
    if mode != 'oracle':
        return np.zeros(N, dtype=np.int64), np.zeros(N)
    tz = np.ascontiguousarray(zones, dtype=np.int64)
    tv = np.ascontiguousarray(v_prev, dtype=float)
    if tz.shape != (N,) or tv.shape != (N,):
        msg = f'oracle: expected truth arrays of shape ({N},), found {tz.shape} and {tv.shape}'
        raise ValueError(msg)
    return tz, tv


#: ``auto`` takes the C loop (:mod:`.cloop`) for sequences at least this long: loading it
#: costs ≈ 1 ms once built (the first build for the model's orders on a machine 0.3–0.8 s),
#: the scalar loop ≈ 2.5 µs per sample
C_MIN_SAMPLES = 1000


def auto_backend(spec: KernelSpec, N: int) -> str:
    """The backend ``auto`` picks for ``N`` samples (every one gives the same numbers, bit
    for bit): the C loop (:func:`cloop.loop_for`, compiled for the model's orders) for
    ``C_MIN_SAMPLES`` or more where it can be built, and for any number once it is loaded;
    but numba's loop written out for the orders where numba is loaded and the model has at
    most 4 states (there it is as fast or a little faster: ≈ 0.065 against 0.08 µs a step
    at the X axis's orders); else numba for long sequences (its import, ≈ 1 s, pays off
    only there); else the generated scalar loop."""
    from . import cloop

    loaded = _NUMBA.get('loop') is not None
    if not (loaded and spec.n <= 4) \
            and (N >= C_MIN_SAMPLES or cloop.loaded(spec.n1, spec.n2)) \
            and cloop.loop_for(spec.n1, spec.n2) is not None:
        return 'c'
    if (N >= NUMBA_MIN_SAMPLES or loaded) and have_numba():
        # compiling a loop for these orders takes 1–25 s once (then it is on disk)
        cheap = spec.n <= 4 or N >= 1_000_000 or unrolled_ready(spec.n1, spec.n2)
        return 'numba' if cheap else 'numba-generic'
    return 'scalar'


def run_sequence(spec: KernelSpec, mode: str, x: np.ndarray, P: np.ndarray, o_prev: float,
                 v_prev: float, u: np.ndarray, y: np.ndarray, *, zones: Any = None,
                 v_true_prev: Any = None, backend: str = 'auto',
                 scalar: ScalarKernel | None = None) -> SequenceOut:
    """Filter a whole sequence from the prior ``x``, ``P``, ``ô[k−1]``, ``v̂[k−1]``.

    ``backend``: ``c`` (the loop in C, :mod:`.cloop`, built with the system's compiler),
    ``numba`` (the loop compiled for these orders, :func:`unrolled_loop`, up to
    :data:`MAX_UNROLLED_ORDER` states, else the generic one), ``numba-generic`` (the compiled
    loop for any orders), ``scalar`` (the generated Python loop), ``python`` (the generic
    loop uncompiled; slow, for tests), ``auto`` (:func:`auto_backend`).  All give the same
    numbers bit for bit.  Inputs must be finite; NaN in ``y``
    marks a missing measurement.  For the oracle, ``zones`` and ``v_true_prev`` are the true
    i_k and v[k−1] per sample.
    """
    n = spec.n
    u = np.ascontiguousarray(u, dtype=float)
    y = np.ascontiguousarray(y, dtype=float)
    N = u.shape[0]
    tz, tv = _truth_arrays(mode, N, zones, v_true_prev)
    if mode == 'oracle' and N and not np.all((tz >= 1) & (tz <= 3)):
        bad = int(tz[~((tz >= 1) & (tz <= 3))][0])
        msg = f'zone: expected 1, 2 or 3, found {bad!r}'
        raise ValueError(msg)
    if backend == 'auto':
        backend = auto_backend(spec, N)
    if backend == 'scalar':
        kern = scalar or ScalarKernel(spec, mode)
        rows = np.empty((N, run_row(n)))
        s, op, vp = kern.run_loop(kern.pack_state(x, P), float(o_prev), float(v_prev),
                                  u.tolist(), y.tolist(), tz.tolist(), tv.tolist(),
                                  rows.data.cast('B'))
        t = n + n * (n + 1) // 2                       # P's upper triangle: rows[:, n:t]
        iu, ju = np.triu_indices(n)
        Pk = np.empty((N, n, n))
        Pk[:, iu, ju] = rows[:, n:t]
        Pk[:, ju, iu] = rows[:, n:t]                   # P symmetric, as the step keeps it
        res = RunResult(
            x=rows[:, :n], P=Pk, zone=rows[:, t].astype(np.int64), v=rows[:, t + 1],
            innovation=rows[:, t + 2], innovation_var=rows[:, t + 3], updated=rows[:, t + 4] != 0.0)
        return SequenceOut(res, kern.state_x(s), kern.state_P(s), op, vp)
    loop: Callable[..., tuple[float, float]] | None
    if backend == 'c':
        from . import cloop

        loop = cloop.loop_for(spec.n1, spec.n2)
        if loop is None:
            why = cloop.why_not() if spec.n <= cloop.MAX_STATES else None
            msg = f'backend c: {why or f"more than {cloop.MAX_STATES} states"}'
            raise ConfigError(msg)
    elif backend in ('numba', 'numba-generic'):
        loop = numba_loop()
        if backend == 'numba' and loop is not None:
            loop = unrolled_loop(spec.n1, spec.n2) or loop
        if loop is None:
            msg = 'backend numba: numba is not installed (pip install numba) or SANDWICH_NO_NUMBA is set'
            raise ConfigError(msg)
    elif backend == 'python':
        loop = _kernel_loop
    else:
        msg = f'backend: expected auto, c, numba, numba-generic, scalar or python, found {backend!r}'
        raise ConfigError(msg)
    xs = np.array(x, dtype=float)
    Ps = np.array(P, dtype=float)
    Ps = np.triu(Ps) + np.triu(Ps, 1).T                # the upper triangle, as the kernels use
    ox = np.empty((N, n))
    oP = np.empty((N, n, n))
    oz = np.empty(N, dtype=np.int64)
    ov = np.empty(N)
    onu = np.empty(N)
    oS = np.empty(N)
    oupd = np.empty(N, dtype=np.bool_)
    op, vp = loop(MODE_CODES[mode], spec.A, spec.B, spec.C, spec.C1, spec.B22, spec.eta1,
                  spec.eta3, spec.Q, spec.R, spec.m1, spec.m2, spec.D1, spec.D2, spec.n1,
                  xs, Ps, float(o_prev), float(v_prev), u, y, tz, tv,
                  ox, oP, oz, ov, onu, oS, oupd)
    res = RunResult(x=ox, P=oP, zone=oz, v=ov, innovation=onu, innovation_var=oS, updated=oupd)
    return SequenceOut(res, xs, Ps, float(op), float(vp))


# --------------------------------------------------------------------------- batches (Monte Carlo)


@dataclass(frozen=True)
class BatchResult:
    """Many runs of one estimator, stacked along a leading batch axis."""

    x: np.ndarray               #: (runs, N, n) x̂[k|k]
    zone: np.ndarray            #: (runs, N) int
    v: np.ndarray               #: (runs, N)
    innovation: np.ndarray      #: (runs, N) (NaN where no measurement)
    innovation_var: np.ndarray  #: (runs, N)
    updated: np.ndarray         #: (runs, N) bool
    P: np.ndarray | None        #: (runs, N, n, n) P[k|k] if ``keep_P``, else None


BATCH_BACKENDS = ('auto', 'numba', 'numba-generic', 'numpy', 'reference')


def run_batch(model: SandwichModel, mode: str, U: Any, Y: Any, *, truth: Any = None,
              config: Any = None, keep_P: bool = False, backend: str = 'auto') -> BatchResult:
    """Run ``mode`` over many sequences at once, each from the filter's initial state.

    ``U``, ``Y``: (runs, N) inputs and measurements (NaN: missing); for the oracle ``truth``
    is ``(zones, v)``, each (runs, N), the true zone and backlash output per sample (v[−1] = 0,
    as in :meth:`SwitchedKalmanFilter.run`).  ``config``: a
    :class:`~sandwich_estimator.filters.FilterConfig` (default: the model's noise and start).
    ``backend``: ``numba`` (the loop compiled for the model's orders, once per run, in one
    call), ``numba-generic`` (the loop for any orders), ``numpy`` (vectorised over the runs),
    ``reference`` (the numpy reference filter per run), ``auto`` (numba if available, else
    numpy).  Every backend gives the reference's numbers to about 1e-12 relative.
    """
    from .filters import FilterConfig, SwitchedKalmanFilter

    if mode not in MODE_CODES:
        msg = f'filter: expected one of {", ".join(MODE_CODES)}, found {mode!r}'
        raise ConfigError(msg)
    if backend not in BATCH_BACKENDS:
        msg = f'backend: expected one of {", ".join(BATCH_BACKENDS)}, found {backend!r}'
        raise ConfigError(msg)
    U = np.ascontiguousarray(U, dtype=float)
    Y = np.ascontiguousarray(Y, dtype=float)
    if U.ndim != 2 or U.shape != Y.shape:
        msg = f'run_batch: expected U and Y of the same shape (runs, N), found {U.shape} and {Y.shape}'
        raise ValueError(msg)
    if not np.all(np.isfinite(U)):
        msg = 'run_batch: expected finite inputs U'
        raise ValueError(msg)
    runs, N = U.shape
    TZ = TV = None
    if mode == 'oracle':
        if truth is None:
            msg = 'oracle: needs truth=(zones, v) arrays'
            raise ConfigError(msg)
        TZ = np.ascontiguousarray(truth[0], dtype=np.int64)
        V = np.asarray(truth[1], dtype=float)
        if TZ.shape != U.shape or V.shape != U.shape:
            msg = f'oracle: expected truth arrays of shape {U.shape}, found {TZ.shape} and {V.shape}'
            raise ValueError(msg)
        if not np.all((TZ >= 1) & (TZ <= 3)):
            msg = f'zone: expected 1, 2 or 3, found {int(TZ[(TZ < 1) | (TZ > 3)][0])!r}'
            raise ValueError(msg)
        TV = np.zeros_like(V)
        TV[:, 1:] = V[:, :-1]                          # v[k−1], v[−1] = 0
    cfg = config or FilterConfig()
    if backend == 'auto':
        backend = 'numpy'
        if have_numba():
            n1, n2 = model.n1, model.n2
            cheap = n1 + n2 <= 4 or runs * N >= 10_000_000 or unrolled_ready(n1, n2)
            backend = 'numba' if cheap else 'numba-generic'
    if backend == 'reference':
        outs = []
        for r in range(runs):
            est = SwitchedKalmanFilter(model, mode, cfg, reference=True)
            tr = None if TZ is None else (TZ[r], truth[1][r])
            outs.append(est.run(U[r], Y[r], truth=tr))
        return BatchResult(
            x=np.array([o.x for o in outs]).reshape(runs, N, model.n),
            zone=np.array([o.zone for o in outs], dtype=np.int64).reshape(runs, N),
            v=np.array([o.v for o in outs]).reshape(runs, N),
            innovation=np.array([o.innovation for o in outs]).reshape(runs, N),
            innovation_var=np.array([o.innovation_var for o in outs]).reshape(runs, N),
            updated=np.array([o.updated for o in outs], dtype=bool).reshape(runs, N),
            P=np.array([o.P for o in outs]).reshape(runs, N, model.n, model.n) if keep_P else None)
    est = SwitchedKalmanFilter(model, mode, cfg)
    spec = est._spec
    x0 = np.array(est.x0, dtype=float)
    P0 = np.array(est.P0, dtype=float)
    o0 = c1_dot(spec, x0)
    if backend in ('numba', 'numba-generic'):
        batch = numba_batch(spec.n1, spec.n2, unrolled=backend == 'numba')
        if batch is None:
            msg = 'backend numba: numba is not installed (pip install numba) or SANDWICH_NO_NUMBA is set'
            raise ConfigError(msg)
        return _batch_loop(batch, spec, mode, x0, P0, o0, U, Y, TZ, TV, keep_P)
    return _batch_numpy(spec, mode, x0, P0, o0, U, Y, TZ, TV, keep_P)


def _batch_loop(loop: Callable[..., Any], spec: KernelSpec, mode: str, x0: np.ndarray,
                P0: np.ndarray, o0: float, U: np.ndarray, Y: np.ndarray, TZ: Any, TV: Any,
                keep_P: bool) -> BatchResult:
    """The compiled whole-sequence loop once per run."""
    runs, N = U.shape
    n = spec.n
    ox = np.empty((runs, N, n))
    oP = np.empty((runs, N, n, n)) if keep_P else np.empty((runs, 0, n, n))
    oz = np.empty((runs, N), dtype=np.int64)
    ov = np.empty((runs, N))
    onu = np.empty((runs, N))
    oS = np.empty((runs, N))
    oupd = np.empty((runs, N), dtype=np.bool_)
    if TZ is None:
        TZ = np.zeros((runs, N), dtype=np.int64)
        TV = np.zeros((runs, N))
    Psym = np.triu(P0) + np.triu(P0, 1).T
    loop(MODE_CODES[mode], spec.A, spec.B, spec.C, spec.C1, spec.B22, spec.eta1, spec.eta3,
         spec.Q, spec.R, spec.m1, spec.m2, spec.D1, spec.D2, spec.n1, x0, Psym, o0, U, Y, TZ, TV,
         ox, oP, oz, ov, onu, oS, oupd)
    return BatchResult(x=ox, zone=oz, v=ov, innovation=onu, innovation_var=oS, updated=oupd,
                       P=oP if keep_P else None)


def _lin(terms: list[tuple[float, np.ndarray]], like: np.ndarray) -> np.ndarray:
    """Σ c·a over the terms (c = 1 taken as is), left to right; zeros if there are none."""
    out: np.ndarray | None = None
    for c, arr in terms:
        t = arr if c == 1.0 else c * arr
        out = t if out is None else out + t
    return np.zeros_like(like) if out is None else out


def _batch_numpy(spec: KernelSpec, mode: str, x0: np.ndarray, P0: np.ndarray, o0: float,
                 U: np.ndarray, Y: np.ndarray, TZ: Any, TV: Any, keep_P: bool) -> BatchResult:
    """numpy vectorised over the runs; arrays carry the run index last: x (n, runs), P (n, n, runs).

    A_i = A0 + a_i L with A0 = diag(A11, A22), L = [[0, 0], [B22 C1, 0]] and a_i = m1, 0, m2
    (zones 1, 2, 3) or 1 (conventional KF), so L x = [0; B22 ô] and the zone enters as a
    per-run scalar; A0 products are single BLAS calls over all runs.
    """
    runs, N = U.shape
    n, n1 = spec.n, spec.n1
    m1, m2, D1, D2, R = spec.m1, spec.m2, spec.D1, spec.D2, spec.R
    csupp = [(float(spec.C[j]), j) for j in range(n) if spec.C[j] != 0.0]
    c1supp = [(float(spec.C1[c]), c) for c in range(n1) if spec.C1[c] != 0.0]
    C1 = spec.C1
    B22c = spec.B22[:, None]
    B22cc = spec.B22[:, None, None]
    A0 = spec.A[2]                                     # zone 2: A21 = 0, i.e. diag(A11, A22)
    A0b = A0[None, :, :]
    Bc = spec.B[:, None]
    Qc = spec.Q[:, :, None]
    eta1s, eta3s = -m1 * D1, m2 * D2                   # η_1 = B22 (−m1 D1), η_3 = B22 (m2 D2)
    Ut = np.ascontiguousarray(U.T)
    Yt = np.ascontiguousarray(Y.T)
    x = np.repeat(x0[:, None], runs, axis=1)
    P = np.repeat((np.triu(P0) + np.triu(P0, 1).T)[:, :, None], runs, axis=2)
    op = np.full(runs, o0)
    vp = np.zeros(runs)
    zeros = np.zeros(runs)
    ox = np.empty((N, n, runs))
    oP = np.empty((N, n, n, runs)) if keep_P else None
    oz = np.empty((N, runs), dtype=np.int64)
    ov = np.empty((N, runs))
    onu = np.empty((N, runs))
    oS = np.empty((N, runs))
    oupd = np.empty((N, runs), dtype=bool)

    def c1x(x: np.ndarray) -> np.ndarray:
        """ô = C1 x̂1 summed in ascending order, as :func:`c1_dot` (so ties stay exact)."""
        return _lin([(c, x[i]) for c, i in c1supp], zeros)

    for k in range(N):
        u = Ut[k]
        y = Yt[k]
        have = np.isfinite(y)
        if mode == 'mkf_paper':                        # Φ: update only in the prior's zone 2
            o = c1x(x)
            d = o - op
            do = have & ~(((o > vp / m1 + D1) & (d >= 0.0)) | ((o < vp / m2 - D2) & (d < 0.0)))
        else:
            do = have
        h = _lin([(c, P[j]) for c, j in csupp], x)     # h = P Cᵀ (P symmetric: rows)
        S = _lin([(c, h[j]) for c, j in csupp], zeros) + R   # S = C h + R
        nu = y - _lin([(c, x[j]) for c, j in csupp], zeros)  # ν = y − C x
        K = (h / S) * do                               # K = h / S (0 without an update)
        x = x + K * np.where(do, nu, 0.0)              # x⁺ = x + K ν
        T = P - K[:, None, :] * h[None, :, :]          # T = P − K hᵀ
        g = _lin([(c, T[:, j]) for c, j in csupp], x)  # g = T Cᵀ
        P = T + (R * K - g)[:, None, :] * K[None, :, :]   # P⁺ = T − g Kᵀ + R K Kᵀ
        ox[k] = x
        if oP is not None:
            oP[k] = P
        onu[k] = np.where(have, nu, np.nan)
        oS[k] = S
        oupd[k] = do
        o = c1x(x)                                     # ô = C1 x̂1
        if mode == 'kf':
            a: Any = 1.0
            c: Any = 0.0
            v = o                                      # v = o
            oz[k] = 0
        else:
            if mode == 'oracle':
                z = TZ[:, k]
                up = z == 1
                down = z == 3
                vq = TV[:, k]
            else:
                d = o - op
                up = (o > vp / m1 + D1) & (d >= 0.0)
                down = (o < vp / m2 - D2) & (d < 0.0)   # excludes up: d ≥ 0 there
                vq = vp
                z = 2 - up.astype(np.int64) + down
            oz[k] = z
            a = up * m1 + down * m2                    # A21 = a B22 C1 (one term is 0)
            lin = up | down
            c = np.where(lin, up * eta1s + down * eta3s, vq)
            v = np.where(lin, np.where(up, m1 * (o - D1), m2 * (o + D2)), vq)
        ov[k] = v
        # x⁻ = A0 x + a [0; B22 ô] + B u + [0; B22 c]
        xn = A0 @ x + Bc * u
        xn[n1:] += B22c * (a * o + c)
        # G = A P = A0 P + a L P,  L P = [0; B22 (C1 P1)]
        G = (A0 @ P.reshape(n, n * runs)).reshape(n, n, runs)
        G[n1:] += B22cc * (a * (C1 @ P[:n1].reshape(n1, n * runs)).reshape(n, runs))[None, :, :]
        # P⁻ = G Aᵀ + Q = G A0ᵀ + a G Lᵀ + Q;  (G Lᵀ)_ij = B22_j (Σ_c G_ic C1_c)
        H = np.matmul(A0b, G)                          # H[i] = A0 G[i]: H_ij = Σ_l A0_jl G_il
        gc = _lin([(cc, G[:, i]) for cc, i in c1supp], x)
        H[:, n1:] += (a * gc)[:, None, :] * B22c[None, :, :]
        P = H + Qc
        x = xn
        op = o
        vp = v
    return BatchResult(
        x=np.ascontiguousarray(ox.transpose(2, 0, 1)), zone=np.ascontiguousarray(oz.T),
        v=np.ascontiguousarray(ov.T), innovation=np.ascontiguousarray(onu.T),
        innovation_var=np.ascontiguousarray(oS.T), updated=np.ascontiguousarray(oupd.T),
        P=None if oP is None else np.ascontiguousarray(oP.transpose(3, 0, 1, 2)))
