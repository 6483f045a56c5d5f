"""The whole-sequence loop of :func:`fast._kernel_loop` in C, compiled with the system's C
compiler on first use and loaded with :mod:`ctypes` (the ``c`` backend of
:func:`fast.run_sequence`).

It does the generated scalar code's floating-point operations in the same order, so its
results are the scalar loop's and the numba loop's bit for bit: the source is compiled
without ``-ffast-math`` and with ``-ffp-contract=off`` (no fused multiply-adds), and every
sum runs in ascending index order from 0.0 as in ``_kernel_loop``.  What it buys is start-up:
the shared object is built once (≈ 0.3 s with ``cc -O2``), cached beside the generated numba
kernels (``SANDWICH_CACHE_DIR``), and then loads in about a millisecond, where numba takes
≈ 0.7 s to import and load its loop.

Two sources, the same operations:

* :data:`SOURCE` (:func:`loop`): any orders up to :data:`MAX_STATES` states, the sizes
  read at run time; ≈ 0.18 µs a step at the X axis's 2+2 states, 1.5 µs at 6+6.
* :data:`ORDER_SOURCE` (:func:`order_loop`): compiled per model orders (up to
  :data:`MAX_ORDER_STATES` states; 0.3–0.8 s a build, once per orders on a machine), so
  that the compiler knows every size and computes each row 4 entries at a time (with
  ``-mavx2`` where the CPU has it): ≈ 0.08 µs a step at 2+2, 0.41 µs at 6+6.  It is what
  the ``c`` backend runs (:func:`loop_for`), with :func:`loop` where it cannot be had.

Every fresh build is checked against the Python loop, bit for bit, before it is used.
Nothing here is required: without a C compiler (or with ``SANDWICH_NO_CC=1``) :func:`loop`
is None and the callers take the numba or the pure-Python loop, with the same numbers.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: the largest state dimension the C loop takes (its work vectors are on the stack)
MAX_STATES = 64

#: how the shared object is built: IEEE arithmetic as written (no -ffast-math, no FMA)
FLAGS = ('-O2', '-ffp-contract=off', '-fno-fast-math', '-shared', '-fPIC')

#: what both loops share: their run()'s arguments, and the scalar parts of a sample (C
#: macros over the state array X: the loop for any orders keeps x itself, the loop for
#: fixed orders a padded copy xs)
SHARED = r'''
/* the arguments of both loops' run(), as load() lists them in its argtypes; NN and NN1
   name the state dimension and n1 */
#define RUN_ARGS(NN, NN1) \
    int mode, int NN, int NN1, const double *A, const double *B, const double *C, \
    const double *C1, const double *B22, const double *eta1, const double *eta3, \
    const double *Q, double R, double m1, double m2, double D1, double D2, \
    double *x, double *P, double *opv, int64_t N, const double *U, const double *Y, \
    const int64_t *TZ, const double *TV, int keepP, double *ox, double *oP, int64_t *oz, \
    double *ov, double *onu, double *oS, unsigned char *oupd
/* the gate of eq. (14) on the prior: no update in zone 1 or 3 (mkf_paper) */
#define GATE(X) \
    if (mode == 1 && have) { \
        double o = 0.0; \
        for (int c = 0; c < n1; ++c) o += C1[c] * (X)[c]; \
        double d = o - op; \
        if ((o > vp / m1 + D1 && d >= 0.0) || (o < vp / m2 - D2 && d < 0.0)) doit = 0; \
    }
/* o = C1 x1 of the posterior; the zone z and v of the sample, vpe the v[k-1] of eta_2 */
#define ZONE(X) \
    double o = 0.0, v, vpe = 0.0; \
    int64_t z; \
    for (int c = 0; c < n1; ++c) o += C1[c] * (X)[c]; \
    if (mode == 2) { z = 0; v = o; } \
    else if (mode == 3) { \
        z = TZ[k]; vpe = TV[k]; \
        v = z == 1 ? m1 * (o - D1) : (z == 3 ? m2 * (o + D2) : vpe); \
    } else { \
        double d = o - op; \
        vpe = vp; \
        if (o > vp / m1 + D1 && d >= 0.0) { z = 1; v = m1 * (o - D1); } \
        else if (o < vp / m2 - D2 && d < 0.0) { z = 3; v = m2 * (o + D2); } \
        else { z = 2; v = vp; } \
    } \
    oz[k] = z; ov[k] = v;
/* b of row i of x- = A_z x + b: B u, eta_1, eta_3, eta_2 = B22 v[k-1], or 0 (the kf) */
#define DRIVE(i) ((i) < n1 ? B[i] * u : z == 1 ? eta1[(i) - n1] : z == 3 ? eta3[(i) - n1] \
                  : z == 2 ? B22[(i) - n1] * vpe : 0.0)
'''

SOURCE = r'''
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
''' + SHARED + r'''/* The whole-sequence loop of sandwich_estimator.fast._kernel_loop, in C: the same
   operations in the same order (see there).  Returns 0, or -1 if out of memory. */
int run(RUN_ARGS(n, n1))
{
    double h[64], K[64], g[64], xn[64], acc[64];
    double *T = malloc(sizeof(double) * (size_t)(n * n * 2 + 4 * n * n));
    if (!T) return -1;
    double *G = T + n * n;
    double *AT = G + n * n;   /* AT[z][l][j] = A_z[j][l] in row j's structural range, else 0 */
    double op = opv[0], vp = opv[1];
    for (int z = 0; z < 4; ++z) {
        int lo2 = z == 2 ? n1 : 0;
        for (int i = 0; i < n * n; ++i) AT[z * n * n + i] = 0.0;
        for (int j = 0; j < n; ++j) {
            int lo = j >= n1 ? lo2 : 0, hi = j < n1 ? n1 : n;
            for (int l = lo; l < hi; ++l) AT[(z * n + l) * n + j] = A[(z * n + j) * n + l];
        }
    }
    for (int64_t k = 0; k < N; ++k) {
        double u = U[k], y = Y[k];
        int have = (y - y == 0.0), doit = have;
        GATE(x)
        for (int i = 0; i < n; ++i) h[i] = 0.0;      /* h = P C^T */
        for (int j = n1; j < n; ++j)
            for (int i = 0; i < n; ++i) h[i] += C[j] * P[j * n + i];
        double s = 0.0;
        for (int i = n1; i < n; ++i) s += C[i] * h[i];
        double S = s + R, cx = 0.0, nu;
        for (int j = n1; j < n; ++j) cx += C[j] * x[j];
        if (doit) {
            for (int i = 0; i < n; ++i) K[i] = h[i] / S;
            nu = y - cx;
            for (int i = 0; i < n; ++i) x[i] = x[i] + K[i] * nu;
            for (int i = 0; i < n; ++i)
                for (int j = 0; j < n; ++j) T[i * n + j] = P[i * n + j] - K[i] * h[j];
            for (int i = 0; i < n; ++i) g[i] = 0.0;
            for (int j = n1; j < n; ++j)
                for (int i = 0; i < n; ++i) g[i] += C[j] * (P[j * n + i] - K[i] * h[j]);
            for (int i = 0; i < n; ++i) {            /* Joseph form, upper triangle */
                double r = R * K[i];
                for (int j = i; j < n; ++j) P[i * n + j] = T[i * n + j] - g[i] * K[j] + r * K[j];
            }
            for (int i = 0; i < n; ++i)
                for (int j = 0; j < i; ++j) P[i * n + j] = P[j * n + i];
        } else {
            nu = have ? y - cx : NAN;
        }
        for (int i = 0; i < n; ++i) ox[k * n + i] = x[i];
        if (keepP)
            for (int i = 0; i < n * n; ++i) oP[k * n * n + i] = P[i];
        onu[k] = nu; oS[k] = S; oupd[k] = (unsigned char)doit;
        ZONE(x)
        const double *Az = A + z * n * n;            /* x- = A_z x + b,  G = A_z P */
        int lo2 = z == 2 ? n1 : 0;
        for (int i = 0; i < n; ++i) {
            int lo = i >= n1 ? lo2 : 0, hi = i < n1 ? n1 : n;
            double t = 0.0, b;
            for (int j = lo; j < hi; ++j) t += Az[i * n + j] * x[j];
            b = DRIVE(i);
            xn[i] = t + b;
            for (int l = 0; l < n; ++l) G[i * n + l] = 0.0;
            for (int j = lo; j < hi; ++j)
                for (int l = 0; l < n; ++l) G[i * n + l] += Az[i * n + j] * P[j * n + l];
        }
        for (int i = 0; i < n; ++i) x[i] = xn[i];
        const double *ATz = AT + z * n * n;          /* P- = G A_z^T + Q, upper part row i */
        for (int i = 0; i < n; ++i) {
            for (int j = i; j < n; ++j) acc[j] = 0.0;
            for (int l = 0; l < n; ++l)
                for (int j = i; j < n; ++j) acc[j] += ATz[l * n + j] * G[i * n + l];
            for (int j = i; j < n; ++j) {
                double e = acc[j] + Q[i * n + j];
                P[i * n + j] = e; P[j * n + i] = e;
            }
        }
        op = o; vp = v;
    }
    opv[0] = op; opv[1] = vp;
    free(T);
    return 0;
}
'''

#: the largest state dimension the C loop built for fixed orders takes (its work arrays, a
#: few times n² doubles, are on the stack); beyond it the loop above serves
MAX_ORDER_STATES = 32

#: how the loop for fixed orders is built: as :data:`FLAGS`, at -O3 (it unrolls the loops
#: over the now constant sizes); :func:`order_flags` adds -mavx2 where the CPU has it
ORDER_FLAGS = ('-O3', '-ffp-contract=off', '-fno-fast-math', '-shared', '-fPIC')

ORDER_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>
""" + SHARED + r"""/* The loop of SOURCE for the orders FN = n1 + n2 and FN1 = n1, fixed when it is compiled
   (defined before this text).  The same operations in the same order, element by element;
   what differs is the layout: the matrices are kept as rows of NV vectors of 4 doubles
   (padded with zeros, which never enter a real entry), so that the compiler, knowing every
   size, computes 4 entries of a row at once (each still its own sum, in ascending order). */
#define NV ((FN + 3) / 4)
#define W (NV * 4)
typedef double v4 __attribute__((vector_size(32)));
#define bc(a) ((v4){(a), (a), (a), (a)})          /* a in every entry */
#define L(V, i) ((V)[(i) / 4][(i) % 4])       /* entry i of a row of vectors */
#define E(M, i, j) L((M)[i], j)

/* G = A_z P (rows i >= n1 from column LO2 of A_z: n1 in zone 2, else 0), then
   P- = G A_z^T + Q, upper part, row by row.  Of the terms l < n1 only the vectors below WA
   are summed (those above hold only the exact zeros of A21 in zone 2), of the terms
   l >= n1 only the vectors from n1/4 on (those below hold only the zeros of A12): a sum
   of finite terms is the same without its exact zeros, as the generated scalar code,
   which leaves out every zero of the model, has it. */
#define PREDICT(LO2, WA) { \
    for (int i = 0; i < n; ++i) { \
        int lo = i >= n1 ? (LO2) : 0, hi = i < n1 ? n1 : n; \
        v4 acc[NV]; \
        for (int w = 0; w < NV; ++w) acc[w] = bc(0.0); \
        for (int j = lo; j < hi; ++j) { \
            v4 a = bc(Az[i * n + j]); \
            for (int w = 0; w < NV; ++w) acc[w] += a * Pp[j][w]; \
        } \
        for (int w = 0; w < NV; ++w) G[i][w] = acc[w]; \
    } \
    for (int i = 0; i < n; ++i) { \
        v4 acc[NV]; \
        for (int w = 0; w < NV; ++w) acc[w] = bc(0.0); \
        for (int l = 0; l < n1; ++l) { \
            v4 gl = bc(L(G[i], l)); \
            for (int w = 0; w < (WA); ++w) acc[w] += AT[z][l][w] * gl; \
        } \
        for (int l = n1; l < n; ++l) { \
            v4 gl = bc(L(G[i], l)); \
            for (int w = n1 / 4; w < NV; ++w) acc[w] += AT[z][l][w] * gl; \
        } \
        for (int j = i; j < n; ++j) { \
            double e = L(acc, j) + Q[i * n + j]; \
            E(Pp, i, j) = e; E(Pp, j, i) = e; \
        } \
    } }

int run(RUN_ARGS(n_arg, n1_arg))
{
    enum { n = FN, n1 = FN1 };
    if (n_arg != n || n1_arg != n1) return -2;
    /* AT[z][l][j] = A_z[j][l] in row j's structural range, else 0 */
    v4 Pp[n][NV], G[n][NV], T[n][NV], AT[4][n][NV], h[NV], K[NV], g[NV];
    double xs[W], xn[W];
    memset(Pp, 0, sizeof Pp); memset(T, 0, sizeof T); memset(AT, 0, sizeof AT);
    memset(h, 0, sizeof h); memset(K, 0, sizeof K); memset(g, 0, sizeof g);
    for (int i = 0; i < W; ++i) xs[i] = i < n ? x[i] : 0.0;
    for (int i = 0; i < n; ++i) for (int j = 0; j < n; ++j) E(Pp, i, j) = P[i * n + j];
    for (int z = 0; z < 4; ++z) {
        int lo2 = z == 2 ? n1 : 0;
        for (int j = 0; j < n; ++j) {
            int lo = j >= n1 ? lo2 : 0, hi = j < n1 ? n1 : n;
            for (int l = lo; l < hi; ++l) E(AT[z], l, j) = A[(z * n + j) * n + l];
        }
    }
    double op = opv[0], vp = opv[1];
    for (int64_t k = 0; k < N; ++k) {
        double u = U[k], y = Y[k];
        int have = (y - y == 0.0), doit = have;
        GATE(xs)
        for (int w = 0; w < NV; ++w) h[w] = bc(0.0); /* h = P C^T */
        for (int j = n1; j < n; ++j) {
            v4 c = bc(C[j]);
            for (int w = 0; w < NV; ++w) h[w] += c * Pp[j][w];
        }
        double s = 0.0;
        for (int i = n1; i < n; ++i) s += C[i] * L(h, i);
        double S = s + R, cx = 0.0, nu;
        for (int j = n1; j < n; ++j) cx += C[j] * xs[j];
        if (doit) {
            v4 Sv = bc(S);
            for (int w = 0; w < NV; ++w) K[w] = h[w] / Sv;
            nu = y - cx;
            for (int i = 0; i < n; ++i) xs[i] = xs[i] + L(K, i) * nu;
            for (int i = 0; i < n; ++i) {            /* T = P - K h^T */
                v4 ki = bc(L(K, i));
                for (int w = 0; w < NV; ++w) T[i][w] = Pp[i][w] - ki * h[w];
            }
            for (int w = 0; w < NV; ++w) g[w] = bc(0.0);
            for (int j = n1; j < n; ++j) {           /* g = T C^T */
                v4 c = bc(C[j]), hj = bc(L(h, j));
                for (int w = 0; w < NV; ++w) g[w] += c * (Pp[j][w] - K[w] * hj);
            }
            for (int i = 0; i < n; ++i) {            /* Joseph form, whole rows */
                v4 r = bc(R * L(K, i)), gi = bc(L(g, i));
                for (int w = 0; w < NV; ++w) Pp[i][w] = T[i][w] - gi * K[w] + r * K[w];
            }
            for (int i = 0; i < n; ++i)              /* the upper triangle, mirrored */
                for (int j = 0; j < i; ++j) E(Pp, i, j) = E(Pp, j, i);
        } else {
            nu = have ? y - cx : NAN;
        }
        for (int i = 0; i < n; ++i) ox[k * n + i] = xs[i];
        if (keepP)
            for (int i = 0; i < n; ++i) memcpy(oP + (k * n + i) * n, Pp[i], sizeof(double) * n);
        onu[k] = nu; oS[k] = S; oupd[k] = (unsigned char)doit;
        ZONE(xs)
        const double *Az = A + z * n * n;            /* x- = A_z x + b */
        for (int i = 0; i < n; ++i) {
            int lo = i >= n1 && z == 2 ? n1 : 0, hi = i < n1 ? n1 : n;
            double t = 0.0, b;
            for (int j = lo; j < hi; ++j) t += Az[i * n + j] * xs[j];
            b = DRIVE(i);
            xn[i] = t + b;
        }
        if (z == 2) PREDICT(n1, (n1 + 3) / 4)        /* G = A_z P, P- = G A_z^T + Q */
        else PREDICT(0, NV)
        for (int i = 0; i < n; ++i) xs[i] = xn[i];
        op = o; vp = v;
    }
    for (int i = 0; i < n; ++i) x[i] = xs[i];
    for (int i = 0; i < n; ++i) for (int j = 0; j < n; ++j) P[i * n + j] = E(Pp, i, j);
    opv[0] = op; opv[1] = vp;
    return 0;
}
"""


_STATE: dict[str, Any] = {}


def disabled() -> bool:
    """``SANDWICH_NO_CC=1`` in the environment: the C loop is never built or used."""
    return os.environ.get('SANDWICH_NO_CC', '') not in ('', '0')


def compiler() -> str | None:
    """The C compiler: ``$CC`` if set, else ``cc``, ``gcc`` or ``clang`` on PATH."""
    cc = os.environ.get('CC')
    if cc:
        return shutil.which(cc)
    return shutil.which('cc') or shutil.which('gcc') or shutil.which('clang')


def _library(cc: str, source: str = SOURCE, stem: str = 'sandwich_cloop',
             flags: tuple[str, ...] = FLAGS) -> Path:
    """Where the shared object for this source, these flags and this compiler is kept."""
    from .fast import _cache_dir

    real = os.path.realpath(cc)
    try:
        stamp = f'{real}:{os.stat(real).st_mtime_ns}'
    except OSError:
        stamp = real
    machine = os.uname().machine if hasattr(os, 'uname') else sys.platform
    key = hashlib.sha256('\0'.join((source, *flags, stamp, machine)).encode())
    return _cache_dir() / f'{stem}_{key.hexdigest()[:16]}.so'


def build(cc: str, lib: Path, flags: tuple[str, ...] = FLAGS, source: str = SOURCE) -> None:
    """Compile ``source`` (:data:`SOURCE`) into ``lib`` (atomically: a concurrent build is
    harmless); OSError if the compiler fails."""
    tag = f'{os.getpid()}.tmp'
    src = lib.with_suffix(f'.{tag}.c')
    out = lib.with_suffix(f'.{tag}.so')
    try:
        src.write_text(source)
        proc = subprocess.run([cc, *flags, '-o', str(out), str(src)], capture_output=True,
                              text=True, timeout=120, check=False)
        if proc.returncode != 0:
            msg = f'{cc} failed ({proc.returncode}): {proc.stderr.strip()[-300:]}'
            raise OSError(msg)
        os.replace(out, lib)
    finally:
        for p in (src, out):
            p.unlink(missing_ok=True)


def why_not() -> str | None:
    """Why :func:`loop` is None, else None."""
    if loop() is not None:
        return None
    reason: str | None = _STATE.get('reason')
    return reason


def loaded(n1: int | None = None, n2: int | None = None) -> bool:
    """Whether a C loop for these orders (:func:`loop_for`; without orders, any C loop) is
    loaded in this process: then a call costs no more than the loop itself, however short
    the sequence."""
    if n1 is None or n2 is None:
        return _STATE.get('loop') is not None or any(
            st.get('loop') is not None for st in _ORDER_STATE.values())
    st = _ORDER_STATE.get((n1, n2))
    if st is None or 'loop' not in st:                # not tried yet: it may need a build
        return n1 + n2 > MAX_ORDER_STATES and _STATE.get('loop') is not None
    return st['loop'] is not None or _STATE.get('loop') is not None


def loop() -> Callable[..., tuple[float, float]] | None:
    """The C loop with :func:`fast._kernel_loop`'s signature, or None (no compiler, the build
    failed, ``SANDWICH_NO_CC=1``); built on the first call on this machine, then cached."""
    fn: Callable[..., tuple[float, float]] | None = built(
        _STATE, 'the C loop', SOURCE, 'sandwich_cloop', load, _self_check, 'bit-identical')
    return fn


#: one build at a time (see :func:`built`)
_BUILD_LOCK = threading.Lock()


def built(state: dict[str, Any], what: str, source: str, stem: str,
          load_fn: Callable[[Path], Any], check: Callable[[Any], str], promise: str,
          flags: tuple[str, ...] = FLAGS) -> Any:
    """What ``load_fn`` makes of the shared object of ``source``, or None; built on the first
    call on this machine and cached (``stem`` names the file), loaded once per process into
    ``state['loop']``, with ``state['reason']`` saying why not.  A fresh build must pass
    ``check`` ('' when it gives the Python code's numbers, else what differs); one that does
    not is kept aside as ``.rejected`` and never loaded. Thread-safe: a thread that asks
    while another builds waits for it (else it would get None, the Python code, meanwhile).
    """
    if disabled():
        state['reason'] = 'SANDWICH_NO_CC is set'
        return None
    loop_ = state.get('loop')
    if loop_ is not None:
        return loop_
    with _BUILD_LOCK:
        return _built(state, what, source, stem, load_fn, check, promise, flags)


def _built(state: dict[str, Any], what: str, source: str, stem: str,
           load_fn: Callable[[Path], Any], check: Callable[[Any], str], promise: str,
           flags: tuple[str, ...]) -> Any:
    """:func:`built`'s work, under its lock (``SANDWICH_NO_CC`` already checked there)."""
    if 'loop' not in state:
        state['loop'] = None
        cc = compiler()
        if cc is None:
            state['reason'] = 'no C compiler (cc, gcc or clang) on PATH'
            return None
        try:
            lib = _library(cc, source, stem, flags)
            rejected = lib.with_suffix('.rejected')
            if rejected.is_file():
                state['reason'] = f'{what} built by {cc} was not {promise} ({rejected})'
                return None
            fresh = not lib.is_file()
            if fresh:
                build(cc, lib, flags, source)
            try:
                fn = load_fn(lib)
            except OSError:                           # damaged in the cache: once more
                build(cc, lib, flags, source)
                fn, fresh = load_fn(lib), True
        except (OSError, subprocess.SubprocessError) as err:
            state['reason'] = f'{what} could not be built or loaded: {err}'
            return None
        bad = check(fn) if fresh else ''              # checked once, when built
        if bad:
            os.replace(lib, rejected)
            state['reason'] = f'{what} built by {cc} is not {promise}: {bad}'
            return None
        state['loop'] = fn
    return state['loop']


def _self_check(fn: Callable[..., tuple[float, float]], model: Any = None) -> str:
    """'' if ``fn`` gives the pure-Python loop's numbers bit for bit on a short switched
    run of ``model`` (default the X axis model; every zone, a missing measurement, each
    mode), else what differs: a compiler that fuses or reorders operations is caught here,
    not in the results."""
    from .fast import MODE_CODES, KernelSpec, _kernel_loop
    from .model import load_model

    model = model or load_model('xaxis')
    sp = KernelSpec.of(model, model.Q + 1e-6, 1e-3)      # a Q with off-diagonal terms
    n = sp.n
    N = 60 if n <= 12 else 12                            # the Python loop's time grows as n³
    k = np.arange(N)
    U = np.sign(np.sin(k * 0.3)) * 2.0
    Y = np.sin(k * 0.2) * 0.3
    Y[7] = math.nan
    TZ = (k % 3 + 1).astype(np.int64)
    TV = np.cos(k * 0.1)
    for mode in MODE_CODES.values():
        outs = []
        for loop in (fn, _kernel_loop):
            x = np.full(n, 0.1)
            P = np.eye(n)
            o = [np.empty((N, n)), np.empty((N, n, n)), np.empty(N, dtype=np.int64),
                 np.empty(N), np.empty(N), np.empty(N), np.empty(N, dtype=np.bool_)]
            end = loop(mode, sp.A, sp.B, sp.C, sp.C1, sp.B22, sp.eta1, sp.eta3, sp.Q, sp.R,
                       sp.m1, sp.m2, sp.D1, sp.D2, sp.n1, x, P, 0.0, 0.0, U, Y, TZ, TV, *o)
            outs.append((end, x, P, o))
        (e1, x1, P1, o1), (e2, x2, P2, o2) = outs
        same = e1 == e2 and all(np.array_equal(a, b, equal_nan=True)
                                for a, b in zip([x1, P1, *o1], [x2, P2, *o2]))
        if not same:
            return f'mode {mode} differs from the Python loop'
    return ''


# --------------------------------------------------------------------------- fixed orders


#: per (n1, n2): :func:`built`'s state for the loop compiled for those orders
_ORDER_STATE: dict[tuple[int, int], dict[str, Any]] = {}

#: what was read of this CPU (once per process)
_CPU: dict[str, bool] = {}


def cpu_has_avx2(cpuinfo: str | None = None) -> bool:
    """Whether this CPU has AVX2, by the flags in ``/proc/cpuinfo`` (else False: no
    ``-mavx2`` where it cannot be told, so a cached build never holds instructions the CPU
    lacks; the flag is part of the cache key)."""
    if cpuinfo is None:
        if 'avx2' not in _CPU:
            try:
                _CPU['avx2'] = cpu_has_avx2(Path('/proc/cpuinfo').read_text(errors='replace'))
            except OSError:
                _CPU['avx2'] = False
        return _CPU['avx2']
    for line in cpuinfo.splitlines():
        if line.startswith('flags'):
            return 'avx2' in line.split(':', 1)[-1].split()
    return False


def order_flags(cpuinfo: str | None = None) -> tuple[str, ...]:
    """:data:`ORDER_FLAGS`, with ``-mavx2`` on an x86-64 CPU that has it (4 doubles per
    instruction instead of 2; no FMA, so the same numbers)."""
    machine = os.uname().machine if hasattr(os, 'uname') else ''
    wide = machine in ('x86_64', 'AMD64') and cpu_has_avx2(cpuinfo)
    return (*ORDER_FLAGS[:1], '-mavx2', *ORDER_FLAGS[1:]) if wide else ORDER_FLAGS


def order_loop(n1: int, n2: int) -> Callable[..., tuple[float, float]] | None:
    """The C loop compiled for the orders ``n1``, ``n2`` (:data:`ORDER_SOURCE`), with
    :func:`loop`'s signature for models of those orders; None beyond
    :data:`MAX_ORDER_STATES` states or where it cannot be built (:func:`why_not_order`).
    Built on the first call on this machine for these orders (0.3–0.8 s), then cached; a
    fresh build must give the Python loop's numbers bit for bit on a random model of these
    orders."""
    state = _ORDER_STATE.setdefault((n1, n2), {})
    fn: Callable[..., tuple[float, float]] | None = state.get('loop')
    if fn is not None and not disabled():             # loaded: what every call after the first takes
        return fn
    if not (1 <= n1 and 1 <= n2 and n1 + n2 <= MAX_ORDER_STATES):
        state['reason'] = f'{n1}+{n2} states: the loop for fixed orders takes 2 to {MAX_ORDER_STATES}'
        return None

    def check(fn: Callable[..., tuple[float, float]]) -> str:
        from .model import random_model
        return _self_check(fn, random_model(n1, n2, seed=n1 * 100 + n2))

    source = f'#define FN {n1 + n2}\n#define FN1 {n1}\n{ORDER_SOURCE}'
    fn = built(
        state, f'the C loop for orders {n1}+{n2}', source, f'sandwich_cloop_{n1}_{n2}', load,
        check, 'bit-identical', order_flags())
    return fn


def why_not_order(n1: int, n2: int) -> str | None:
    """Why :func:`order_loop` is None for these orders, else None."""
    if order_loop(n1, n2) is not None:
        return None
    reason: str | None = _ORDER_STATE[(n1, n2)].get('reason')
    return reason


def loop_for(n1: int, n2: int) -> Callable[..., tuple[float, float]] | None:
    """What the ``c`` backend runs for a model of these orders: :func:`order_loop`, else
    :func:`loop` (any orders up to :data:`MAX_STATES`); None if neither can be had."""
    return order_loop(n1, n2) or (loop() if n1 + n2 <= MAX_STATES else None)


def load(lib: Path) -> Callable[..., tuple[float, float]]:
    """The loop in the shared object ``lib`` (built by :func:`build`), with
    :func:`fast._kernel_loop`'s signature; OSError if it does not load."""
    c_run = ctypes.CDLL(str(lib)).run
    c_run.restype = ctypes.c_int
    vp, i32, f64 = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    c_run.argtypes = [i32, i32, i32, *[vp] * 8, *[f64] * 5, vp, vp, vp, ctypes.c_int64,
                      vp, vp, vp, vp, i32, *[vp] * 7]

    def ptr(a: np.ndarray, dtype: Any) -> int:
        if a.dtype != dtype or not a.flags.c_contiguous:
            msg = f'C loop: expected a contiguous {np.dtype(dtype)} array, found {a.dtype}'
            raise TypeError(msg)
        return a.ctypes.data

    def run(mode: int, A: np.ndarray, B: np.ndarray, C: np.ndarray, C1: np.ndarray,
            B22: np.ndarray, eta1: np.ndarray, eta3: np.ndarray, Q: np.ndarray, R: float,
            m1: float, m2: float, D1: float, D2: float, n1: int,
            x: np.ndarray, P: np.ndarray, op: float, vp: float,
            U: np.ndarray, Y: np.ndarray, TZ: np.ndarray, TV: np.ndarray,
            ox: np.ndarray, oP: np.ndarray, oz: np.ndarray, ov: np.ndarray,
            onu: np.ndarray, oS: np.ndarray, oupd: np.ndarray) -> tuple[float, float]:
        n = x.shape[0]
        N = U.shape[0]
        if not 1 <= n <= MAX_STATES or P.shape != (n, n):
            msg = f'C loop: expected 1 to {MAX_STATES} states, found {n}'
            raise ValueError(msg)
        keep = oP.shape[0] > 0
        f8 = np.float64
        consts = [np.ascontiguousarray(a, dtype=f8) for a in (A, B, C, C1, B22, eta1, eta3, Q)]
        for arr, shape in ((U, (N,)), (Y, (N,)), (TZ, (N,)), (TV, (N,)), (ox, (N, n)),
                           (oz, (N,)), (ov, (N,)), (onu, (N,)), (oS, (N,)), (oupd, (N,))):
            if arr.shape != shape:
                msg = f'C loop: expected an array of shape {shape}, found {arr.shape}'
                raise ValueError(msg)
        if keep and oP.shape != (N, n, n):
            msg = f'C loop: expected oP of shape {(N, n, n)}, found {oP.shape}'
            raise ValueError(msg)
        opv = np.array([op, vp], dtype=f8)
        rc = c_run(int(mode), n, int(n1), *[ptr(c, f8) for c in consts],
                   float(R), float(m1), float(m2), float(D1), float(D2),
                   ptr(x, f8), ptr(P, f8), ptr(opv, f8), N, ptr(U, f8), ptr(Y, f8),
                   ptr(TZ, np.int64), ptr(TV, f8), 1 if keep else 0, ptr(ox, f8),
                   ptr(oP, f8) if keep else None, ptr(oz, np.int64), ptr(ov, f8),
                   ptr(onu, f8), ptr(oS, f8), ptr(oupd, np.bool_))
        if rc == -2:
            msg = f'C loop: built for other orders than {n1}+{n - n1}'
            raise ValueError(msg)
        if rc != 0:
            raise MemoryError('C loop: out of memory')
        return float(opv[0]), float(opv[1])

    return run
