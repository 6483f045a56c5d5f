"""Identification of a backlash sandwich model from u and y alone (numpy only, no ROS).

``sandwich identify BAG --orders N1 N2 --out MODEL.yaml`` (issue 8) estimates L1 (order
N1), the backlash (m1, m2, D1, D2) and L2 (order N2) from the drive voltage u and the
velocity y, and writes a DESIGN §4 model file in the paper's eq. (22)–(24) form.

**Form and normalisation.** Only the product of the gains of L1, the backlash and L2 is
identifiable, so the model is normalised (:func:`normalise`): m1 = 1 and L2's first Markov
parameter B22[0] = C2 B22 = 1; each linear part is in the observable companion form of
eq. (22)/(24) (C = [1, 0, …], A a companion matrix, B its Markov parameters)::

    o = B1(q)/A1(q) u,   v = Bl(o; 1, m2, D1, D2),   y = B2(q)/A2(q) v,   b21 = 1
    Aj(q) = 1 + aj1 q^-1 + … ,   Bj(q) = bj1 q^-1 + … (:class:`SandwichParams`)

**Method: key-term separation** (the paper's reference [12], Dong & Tan 2011). Because
b21 = 1, the key term v[k−1] enters the output equation with a known coefficient,

    y[k] = −Σ a2i y[k−i] + v[k−1] + Σ_(j≥2) b2j v[k−j] + ε[k],

and v[k−1] is written with the model's switching functions (f1 up, f2 down, f3 linear):
v[k−1] = f1 (o − D1) + f2 m2 (o + D2) + (1 − f3) v[k−2], o from L1. The internal signals
ô, v̂ are estimated alternately (:func:`kts_step`: ô and v̂ from the current L1 and
backlash, least squares for L2 given v̂, then L1 and the backlash given L2 on the
linear-zone rows), and the same criterion ε = A2 y − B2 v̂ is then minimised jointly by
Levenberg–Marquardt with L2 solved exactly at every step (:func:`refine_projected`, variable
projection). The criterion is not convex: :func:`search` starts from a grid of L1 pole
radii and backlash widths and, from the best, tries rescalings along the gain-split
direction (o, D1, D2 and so v scaled together, which B22[0] = 1 determines least well).
Where the search still runs away along that direction (L2's numerator past
:data:`DEGENERATE_SPLIT`, ô ≈ 0), :func:`split_profile` holds L1's DC gain at a grid of
values and keeps the lowest criterion, with a warning giving the band of gains it cannot
tell apart. The criterion can have several minima along the split, equally low within the
noise; :func:`select_split` refines from the model rescaled along it and keeps the minimum
whose ``imm`` innovations are the most likely (the ``imm`` filters the zone consistently,
so its likelihood counts L1's process noise, which the equation error leaves out). The
fit of the other criterion (below) is a candidate of that choice as well. Where the
profile was needed, the kept model is then refined by the ``imm``'s likelihood itself
(:func:`refine_likelihood`), from it and from it rescaled along the split and across the
criterion's band (:func:`refine_along_split`): the most likely end is kept.

**Noise.** The equation error is the maximum-likelihood criterion when the noise enters
L2 (process noise, the output noise coloured by L2's poles). When the output noise is
nearly white (measurement noise dominating) it is biased; then the moving-average noise
model A2 y = B2 v + Cn(q) e is added (``armax``). ``criterion='auto'`` fits both and keeps
``armax`` when its noise model says the output noise is nearly white: κ = Σ_(k≥1) h_k² <
:data:`WHITE_NOISE_KAPPA`, h the impulse response of Cn/A2 (h0 = 1), unless the ``imm``'s
likelihood prefers the other by more than :data:`SPLIT_MARGIN` (:func:`select_split`;
with ``criterion`` given, the other is not a candidate). The model file's Q
(blockdiag(q1 I_n1, q2 I_n2)) and R maximise the likelihood of the MKF's innovations on the
training data (:func:`estimate_noise`); x̂0 = 0, P0 = 10⁶ I.

**Checks.** Training is the first ``train_fraction`` (70 %) of the record, validation the
rest. Reported: the training residuals (prediction error, its whiteness, the simulated
output error) and the validation fit: normalised RMSE = RMSE / std(y) of the noise-free
simulation from rest over the whole input, scored on the validation samples. A record
that is too short, whose input never reverses (the backlash is then unidentifiable), or
that holds non-finite samples is refused with :class:`IdentifyError` (non-finite samples
are not dropped: the dynamics need a gap-free record; cut it with ``--start``/``--stop``).

**Limits (measured, issue 8).** With B22[0] = 1 the backlash widths move with the gain
split (o, D and v scaled together against L2's one-step gain), which a record pins only
as well as it pins L2's fast dynamics against its slow ones: for the X axis (4200
training samples) to about ±3 % at the low noise level, while at the middle level the
criterion is flat along that direction (its lowest minimum had D −33 … −37 % on four
seeds of five, another within 0.5 % D −8 … −12 %: :func:`select_split` tells them apart
by the ``imm``'s likelihood, though not on every seed: that likelihood itself has a
second mode there at about 0.45× the gain, within a few nats; at high noise D is
−7 … −83 % over ten seeds; doc/limits.md has the figures per row and seed). The MKF's
second L2 state x22 = ŷ[k+1] − v[k] moves with
the same direction, so the MKF with an identified model usually trails the true model's
on x22 (x21, the velocity, fares better: 0.94 … 1.3× on the shipped bags).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .cli import command
from .errors import ConfigError, ModelError, SandwichError
from .model import Backlash, SandwichModel


class IdentifyError(SandwichError, ValueError):
    """The record cannot identify a model (too short, never reversing, non-finite, …)."""


# --------------------------------------------------------------------------- linear filters


def companion(den: np.ndarray) -> np.ndarray:
    """The companion matrix of z^n + a1 z^(n−1) + … + an (ones above the diagonal,
    last row [−an, …, −a1]): the A of the paper's eq. (22)/(24)."""
    n = den.shape[0]
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -den[::-1]
    return A


def markov_from_tf(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """h1 … hn of B(q)/A(q) = Σ h_j q^-j:  h_j = b_j − Σ_{i<j} a_i h_(j−i)."""
    n = den.shape[0]
    h = np.zeros(n)
    for j in range(n):
        h[j] = num[j] - sum(den[i] * h[j - 1 - i] for i in range(j))
    return h


def tf_from_markov(h: np.ndarray, den: np.ndarray) -> np.ndarray:
    """b_j = h_j + Σ_{i<j} a_i h_(j−i), the inverse of :func:`markov_from_tf`."""
    n = den.shape[0]
    return np.array([h[j] + sum(den[i] * h[j - 1 - i] for i in range(j)) for j in range(n)])


_DEN_CACHE: dict[tuple[bytes, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _den_blocks(den: np.ndarray, L: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, A^0 … A^(L−1), A^L) of the companion form of den, F[i] = C A^i; cached (the
    search filters many signals through the same denominators)."""
    key = (np.ascontiguousarray(den, dtype=float).tobytes(), L)
    hit = _DEN_CACHE.get(key)
    if hit is not None:
        return hit
    n = den.shape[0]
    A = companion(den)
    Apow = np.empty((L, n, n))
    Apow[0] = np.eye(n)
    for i in range(1, L):
        Apow[i] = Apow[i - 1] @ A
    F = Apow[:, 0, :].copy()                 # C A^i with C = [1, 0, …]
    AL = Apow[-1] @ A
    if len(_DEN_CACHE) > 256:
        _DEN_CACHE.clear()
    _DEN_CACHE[key] = (F, Apow, AL)
    return F, Apow, AL


@dataclass(frozen=True)
class _BlockFilter:
    """Exact zero-state response of a strictly proper SISO system, computed in blocks.

    Within a block of L samples the response is the forced part (a lower-triangular
    Toeplitz product with the impulse response) plus the free response of the state at
    the block start; the block-start states follow from s[b+1] = A^L s[b] + G u_block.
    """

    L: int
    T: np.ndarray       #: (L, L) forced response, T[i, j] = h_(i−j) for i > j
    G: np.ndarray       #: (L, n) rows A^(L−1−j) B
    F: np.ndarray       #: (L, n) rows C A^i
    AL: np.ndarray      #: A^L

    @classmethod
    def of(cls, num: np.ndarray, den: np.ndarray, L: int) -> _BlockFilter:
        F, Apow, AL = _den_blocks(den, L)
        B = markov_from_tf(num, den)
        h = np.concatenate([[0.0], F @ B])   # h[i] = C A^(i−1) B, h[0] = 0 (strictly proper)
        lag = np.subtract.outer(np.arange(L), np.arange(L))
        T = h[np.clip(lag, 0, L)]            # T[i, j] = h_(i−j), zero for i ≤ j
        G = (Apow @ B)[::-1]                 # row j: A^(L−1−j) B
        return cls(L, T, G, F, AL)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """y = B(q)/A(q) x for x of shape (N,) or (N, m), zero initial state."""
        x = np.asarray(x, dtype=float)
        vec = x.ndim == 1
        X = x.reshape(x.shape[0], -1)
        N, m = X.shape
        L = self.L
        nb = -(-N // L)
        pad = np.zeros((nb * L, m))
        pad[:N] = X
        cols = pad.reshape(nb, L, m).transpose(1, 0, 2).reshape(L, nb * m)  # block b, signal j
        out = self.T @ cols                                  # forced: Σ_j T[i,j] u_j
        drive = (self.G.T @ cols).reshape(-1, nb, m)         # Σ_j A^(L−1−j) B u_j
        n = self.AL.shape[0]
        s = np.zeros((n, nb, m))
        for b in range(1, nb):
            s[:, b] = self.AL @ s[:, b - 1] + drive[:, b - 1]  # s[b+1] = A^L s[b] + G u
        out += self.F @ s.reshape(n, nb * m)                 # + C A^i s[b]
        y = out.reshape(L, nb, m).transpose(1, 0, 2).reshape(nb * L, m)[:N]
        return y[:, 0] if vec else y


def lfilter(num: np.ndarray, den: np.ndarray, x: np.ndarray, *, block: int = 32) -> np.ndarray:
    """y = B(q)/A(q) x, B = b1 q^-1 + … + bn q^-n, A = 1 + a1 q^-1 + … + an q^-n,
    zero initial conditions (y[k] = Σ b_j x[k−j] − Σ a_i y[k−i])."""
    num = np.asarray(num, dtype=float)
    den = np.asarray(den, dtype=float)
    x = np.asarray(x, dtype=float)
    # small blocks when filtering many columns: large products go multi-threaded in BLAS,
    # which costs more than it saves on a loaded machine
    L = max(1, min(block if x.ndim == 1 else block // 2, x.shape[0]))
    return _BlockFilter.of(num, den, L)(x)


# --------------------------------------------------------------------------- the parameters


@dataclass(frozen=True, eq=False)
class SandwichParams:
    """The normalised sandwich in transfer-function form (m1 = 1, L2's first Markov
    parameter = 1)::

        o = B1(q)/A1(q) u,   v = Bl(o; 1, m2, D1, D2),   y = B2(q)/A2(q) v
        Aj(q) = 1 + aj1 q^-1 + … + ajn q^-n,   Bj(q) = bj1 q^-1 + … + bjn q^-n,  b21 = 1
    """

    a1: np.ndarray
    b1: np.ndarray
    m2: float
    D1: float
    D2: float
    a2: np.ndarray
    b2: np.ndarray

    @property
    def n1(self) -> int:
        return int(self.a1.shape[0])

    @property
    def n2(self) -> int:
        return int(self.a2.shape[0])

    def to_model(self, *, name: str = 'identified', sample_time: float = 1.0,
                 velocity_scale: float = 1.0, Q: np.ndarray | float = 1e-4, R: float = 1e-3,
                 ) -> SandwichModel:
        """The eq. (22)–(24) state-space form: companion A, Markov-parameter B, C = [1, 0, …]."""
        n1, n2 = self.n1, self.n2
        n = n1 + n2
        e1, e2 = np.zeros(n1), np.zeros(n2)
        e1[0] = e2[0] = 1.0
        Qm = np.asarray(Q, dtype=float)
        return SandwichModel(
            name=name, sample_time=float(sample_time), velocity_scale=float(velocity_scale),
            A11=companion(self.a1), B11=markov_from_tf(self.b1, self.a1), C1=e1,
            backlash=Backlash(1.0, float(self.m2), float(self.D1), float(self.D2)),
            A22=companion(self.a2), B22=markov_from_tf(self.b2, self.a2), C2=e2,
            Q=Qm * np.eye(n) if Qm.ndim == 0 else Qm, R=float(R),
            x0=np.zeros(n), P0=1.0e6 * np.eye(n))

    @classmethod
    def from_model(cls, model: SandwichModel) -> SandwichParams:
        """The parameters of a model already in the normalised form (see :func:`normalise`)."""
        a1 = -model.A11[-1, ::-1].copy()
        a2 = -model.A22[-1, ::-1].copy()
        bl = model.backlash
        return cls(a1, tf_from_markov(model.B11, a1), bl.m2, bl.D1, bl.D2,
                   a2, tf_from_markov(model.B22, a2))


class Response(NamedTuple):
    """A noise-free simulation of :class:`SandwichParams`."""

    o: np.ndarray       #: backlash input
    v: np.ndarray       #: backlash output
    y: np.ndarray       #: output
    zone: np.ndarray    #: zone per sample (1 up, 2 memory, 3 down)
    hold: np.ndarray    #: index of the last linear-zone sample ≤ k (−1: none yet)


def backlash_run(o: np.ndarray, m1: float, m2: float, D1: float, D2: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DESIGN §1's backlash over a sequence, o[−1] = o[0], v[−1] = 0 (as :mod:`plant`).

    Returns (v, zone, hold), hold[k] the last linear-zone sample ≤ k (−1 if none).
    """
    N = o.shape[0]
    v = np.empty(N)
    zone = np.empty(N, dtype=np.int64)
    hold = np.empty(N, dtype=np.int64)
    ol = o.tolist()
    o_prev = ol[0] if N else 0.0
    v_prev = 0.0
    h = -1
    for k in range(N):
        ok = ol[k]
        d_o = ok - o_prev
        if ok > v_prev / m1 + D1 and d_o >= 0.0:       # zone 1: v = m1 (o − D1)
            v_prev = m1 * (ok - D1)
            zone[k] = 1
            h = k
        elif ok < v_prev / m2 - D2 and d_o < 0.0:      # zone 3: v = m2 (o + D2)
            v_prev = m2 * (ok + D2)
            zone[k] = 3
            h = k
        else:                                          # zone 2: v = v[k−1]
            zone[k] = 2
        v[k] = v_prev
        hold[k] = h
        o_prev = ok
    return v, zone, hold


def respond(p: SandwichParams, u: np.ndarray) -> Response:
    """The noise-free response of the normalised sandwich to u from rest."""
    o = lfilter(p.b1, p.a1, u)
    v, zone, hold = backlash_run(o, 1.0, p.m2, p.D1, p.D2)
    y = lfilter(p.b2, p.a2, v)
    return Response(o, v, y, zone, hold)


# --------------------------------------------------------------------------- normalisation


class Normalised(NamedTuple):
    """A model brought to the identifiable form, and the map of its states: x' = T x."""

    model: SandwichModel
    T: np.ndarray       #: (n, n) block-diagonal: x1' = α O1 x1, x2' = O2 x2
    alpha: float        #: o' = α o
    beta: float         #: v' = β v
    swapped: bool       #: β < 0: the up and down branches trade places (zones 1 ↔ 3)


def _observable_form(A: np.ndarray, B: np.ndarray, C: np.ndarray, key: str
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(den, Markov parameters, O) of (A, B, C): x' = O x gives A' = companion(den),
    B' = [h1 … hn], C' = [1, 0, …], with O = [C; CA; …; CA^(n−1)]."""
    n = A.shape[0]
    O = np.empty((n, n))
    row = C.astype(float).copy()
    for i in range(n):
        O[i] = row
        row = row @ A
    if np.linalg.matrix_rank(O) < n:
        msg = f'{key}: not observable from its C (rank of [C; CA; …] below {n}): no eq. (22)–(24) form'
        raise ModelError(msg)
    h = O @ B                                   # h_(i+1) = C A^i B
    Ac = O @ A @ np.linalg.inv(O)               # A' = O A O⁻¹, a companion matrix
    den = -Ac[-1, ::-1].copy()
    return den, h, O


def normalise(model: SandwichModel) -> Normalised:
    """The model in the paper's eq. (22)–(24) form with m1 = 1 and B22[0] = 1.

    Each linear part goes to its observable companion form (x' = O x, O = [C; CA; …]),
    so C1 = C2 = [1, 0, …] and B holds the Markov parameters. The gains are then moved so
    m1 = 1 and h1(L2) = C2 B22 = 1: with β = C2 B22 (v' = β v) and α = β m1 (o' = α o),
    L2' = L2/β, L1' = α L1, m2' = m2/m1, D' = α D. If β < 0 the branches swap
    (α = β m2, m2' = m1/m2, D1' = |α| D2, D2' = |α| D1). Input-output behaviour, zones
    (up to the swap) and the noise (Q' = T Q Tᵀ) are unchanged.
    """
    bl = model.backlash
    den1, h1, O1 = _observable_form(model.A11, model.B11, model.C1, 'L1')
    den2, h2, O2 = _observable_form(model.A22, model.B22, model.C2, 'L2')
    beta = float(h2[0])
    if not abs(beta) > 1e-12 * max(1.0, float(np.max(np.abs(h2)))):
        msg = 'L2: C2 B22 = 0 (relative degree above 1): B22[0] = 1 cannot be normalised'
        raise ModelError(msg)
    swapped = beta < 0
    if not swapped:
        alpha = beta * bl.m1
        backlash = Backlash(1.0, bl.m2 / bl.m1, alpha * bl.D1, alpha * bl.D2)
    else:
        alpha = beta * bl.m2
        backlash = Backlash(1.0, bl.m1 / bl.m2, abs(alpha) * bl.D2, abs(alpha) * bl.D1)
    n1, n2 = model.n1, model.n2
    T = np.zeros((model.n, model.n))
    T[:n1, :n1] = alpha * O1
    T[n1:, n1:] = O2
    e1, e2 = np.zeros(n1), np.zeros(n2)
    e1[0] = e2[0] = 1.0
    Q = T @ model.Q @ T.T                          # Q' = T Q Tᵀ
    P0 = T @ model.P0 @ T.T                        # P0' = T P0 Tᵀ
    out = model.replace(
        A11=companion(den1), B11=alpha * h1, C1=e1, backlash=backlash,
        A22=companion(den2), B22=h2 / beta, C2=e2,
        Q=0.5 * (Q + Q.T), P0=0.5 * (P0 + P0.T), x0=T @ model.x0)
    return Normalised(out, T, alpha, beta, swapped)


# --------------------------------------------------------------------------- signal helpers


def _shift(x: np.ndarray, j: int) -> np.ndarray:
    """x[k − j] (zeros before the start), along the first axis."""
    if j == 0:
        return x
    out = np.zeros_like(x)
    out[j:] = x[:-j]
    return out


def _lags(x: np.ndarray, lags: range) -> np.ndarray:
    """Columns x[k − j] for j in ``lags``."""
    if not len(lags):
        return np.zeros((x.shape[0], 0))
    return np.stack([_shift(x, j) for j in lags], axis=1)


def _fir(coef: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Σ_j coef_j x[k − j], j = 1 … len(coef), along the first axis."""
    out = np.zeros_like(x)
    for j, c in enumerate(coef, start=1):
        out[j:] += c * x[:-j]
    return out


def _monic_filter(num: np.ndarray, den: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(1 + Σ num_i q^-i) / (1 + Σ den_i q^-i) applied to x (zero initial conditions)."""
    n = max(num.shape[0], den.shape[0])
    if n == 0:
        return x.copy()
    nu = np.zeros(n)
    de = np.zeros(n)
    nu[:num.shape[0]] = num
    de[:den.shape[0]] = den
    return x + lfilter(nu - de, de, x)


def _impulse_filter(den: np.ndarray, x: np.ndarray) -> np.ndarray:
    """q^-1 / A(q) applied to x."""
    e = np.zeros(den.shape[0])
    e[0] = 1.0
    return lfilter(e, den, x)


def _lsq(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """argmin ‖A X − B‖ by column-scaled normal equations (AᵀA X = AᵀB), which are much
    cheaper than an SVD for these tall, thin problems; the SVD if they are singular."""
    s = np.sqrt(np.sum(A * A, axis=0))
    s[s == 0] = 1.0
    As = A / s
    G = As.T @ As
    try:
        X = np.linalg.solve(G, As.T @ B)
        if not np.all(np.isfinite(X)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        X = np.linalg.lstsq(As, B, rcond=None)[0]
    return X / (s if X.ndim == 1 else s[:, None])


def _stable(den: np.ndarray, margin: float = 0.9999) -> bool:
    """Whether 1 + Σ den_i q^-i has all its roots inside |z| < margin."""
    if den.shape[0] == 0:
        return True
    if not np.all(np.isfinite(den)):
        return False
    return bool(np.all(np.abs(np.roots(np.concatenate([[1.0], den]))) < margin))


def _pack(p: SandwichParams) -> np.ndarray:
    """θ = [a1, b1, ln m2, ln D1, ln D2, a2, b22 … b2n] (logs keep m2, D1, D2 positive)."""
    return np.concatenate([p.a1, p.b1, np.log([p.m2, p.D1, p.D2]), p.a2, p.b2[1:]])


def _unpack(theta: np.ndarray, n1: int, n2: int) -> SandwichParams:
    a1 = theta[:n1]
    b1 = theta[n1:2 * n1]
    m2, D1, D2 = np.exp(np.clip(theta[2 * n1:2 * n1 + 3], -40.0, 40.0))
    a2 = theta[2 * n1 + 3:2 * n1 + 3 + n2]
    b2 = np.concatenate([[1.0], theta[2 * n1 + 3 + n2:]])
    return SandwichParams(a1.copy(), b1.copy(), float(m2), float(D1), float(D2), a2.copy(), b2)


def _respond_v(p: SandwichParams, u: np.ndarray) -> Response:
    """:func:`respond` without L2's output (the key-term criterion needs only ô, v̂)."""
    o = lfilter(p.b1, p.a1, u)
    v, zone, hold = backlash_run(o, 1.0, p.m2, p.D1, p.D2)
    return Response(o, v, np.zeros(0), zone, hold)


# --------------------------------------------------------------------------- key-term separation


def backlash_jacobian(p: SandwichParams, u: np.ndarray, r: Response) -> np.ndarray:
    """∂v̂/∂θ1 for θ1 = [a1, b1, ln m2, ln D1, ln D2], shape (N, 2 n1 + 3).

    L1:  ∂o/∂b1j = q^-j/A1 u,  ∂o/∂a1i = −q^-i/A1 o
    Bl:  in a linear zone (f3 = 1) v = m_k (o − D1 f1 + D2 f2), so ∂v = m_k ∂o plus the
         backlash terms; in the memory zone ∂v[k] = ∂v[k−1], i.e. the value at the last
         linear sample (``hold``). The backlash is Lipschitz in θ; this is its derivative
         wherever the zones do not change.
    """
    n1 = p.n1
    N = u.shape[0]
    w = _impulse_filter(p.a1, u)
    z = _impulse_filter(p.a1, r.o)
    up = r.zone == 1
    down = r.zone == 3
    g = np.zeros((N + 1, 2 * n1 + 3))                   # row N stays 0: hold = −1
    slope = np.where(down, p.m2, 1.0)                   # m_k = m1 + (m2 − m1) f_k, m1 = 1
    for i in range(n1):
        g[:N, i] = -slope * _shift(z, i)               # ∂v/∂a1i = −m_k q^-i/A1 o
        g[:N, n1 + i] = slope * _shift(w, i)           # ∂v/∂b1j = m_k q^-j/A1 u
    g[:N, 2 * n1] = np.where(down, r.v, 0.0)           # ∂v/∂ln m2 = m2 (o + D2)
    g[:N, 2 * n1 + 1] = np.where(up, -p.D1, 0.0)       # ∂v/∂ln D1 = −D1
    g[:N, 2 * n1 + 2] = np.where(down, p.m2 * p.D2, 0.0)  # ∂v/∂ln D2 = m2 D2
    return g[r.hold]                                    # held through the memory zone


class Fit(NamedTuple):
    """The result of :func:`refine_projected`."""

    params: SandwichParams
    noise_c: np.ndarray  #: Cn(q) = 1 + Σ c_i q^-i (empty: plain equation error)
    cost: float          #: mean ε² after the warm-up
    eps: np.ndarray      #: the prediction errors ε (zero before the warm-up)
    iterations: int


#: equation-error samples skipped at the start (initial transient of A2 y − B2 v̂)
WARMUP = 50


def _l2_least_squares(y: np.ndarray, v: np.ndarray, n2: int, mask: np.ndarray,
                      c: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """L2 given v̂, the key term v[k−1] (coefficient b21 = 1) moved to the left:

        y[k] − v̂[k−1] = −Σ a2i y[k−i] + Σ_(j≥2) b2j v̂[k−j] + Cn(q) e[k],

    both sides filtered by 1/Cn if given. Returns (a2, b2, Φ, t), t ≈ Φ θ2 (masked)."""
    Phi = np.hstack([-_lags(y, range(1, n2 + 1)), _lags(v, range(2, n2 + 1))])
    t = y - _shift(v, 1)
    if c is not None and c.shape[0]:
        Phi = _monic_filter(np.zeros(0), c, Phi)
        t = _monic_filter(np.zeros(0), c, t)
    Phi = Phi * mask[:, None]
    t = t * mask
    sol = _lsq(Phi, t)
    return sol[:n2], np.concatenate([[1.0], sol[n2:]]), Phi, t


def refine_projected(p: SandwichParams, u: np.ndarray, y: np.ndarray, *,
                     noise: int | np.ndarray = 0, warmup: int = WARMUP, max_iter: int = 100,
                     tol: float = 1e-8, gain: float | None = None) -> Fit:
    """Minimise Σ_(k≥warmup) ε² of the key-term prediction error

        ε = (A2(q) y − B2(q) v̂(θ1)) / Cn(q),   θ1 = (a1, b1, ln m2, ln D1, ln D2)

    by Levenberg–Marquardt with L2 projected out: ε is linear in θ2 = (a2, b22 …) for
    given θ1 and Cn, so θ2 is the least-squares solution at every θ1 (variable projection,
    Golub & Pereyra 1973) and the steps solve (JᵀJ + λ diag JᵀJ) δ = −Jᵀε for (θ1, c) with
    Kaufman's Jacobian J = P⊥ ∂ε/∂(θ1, c), P⊥ = I − Φ Φ⁺ (Φ the filtered L2 regressors).
    ``noise``: the order of Cn (0: plain equation error) or its starting coefficients.
    Steps making A1 or Cn unstable, or raising the cost, are refused (λ grows).
    ``gain``: L1's DC gain B1(1)/A1(1) held at this value (b11 = gain·A1(1) − Σ_(j≥2) b1j
    follows the other parameters; see :func:`split_profile`).
    """
    n1, n2 = p.n1, p.n2
    k1 = 2 * n1 + 3
    # θ1 = T θr + t: with ``gain``, θr is θ1 without b11 (the identity otherwise)
    T = np.eye(k1)
    t1 = np.zeros(k1)
    if gain is not None:
        T = np.delete(T, n1, axis=1)
        T[n1, :n1] = gain                      # b11 = gain (1 + Σ a1i) − Σ_(j≥2) b1j
        T[n1, n1:2 * n1 - 1] = -1.0
        t1[n1] = gain
    kr = T.shape[1]

    def full(th: np.ndarray) -> np.ndarray:
        return th if gain is None else T @ th + t1

    c0 = np.zeros(noise) if isinstance(noise, int) else np.asarray(noise, dtype=float)
    nc = c0.shape[0]
    mask = np.zeros(y.shape[0])
    mask[warmup:] = 1.0

    def evaluate(th: np.ndarray
                 ) -> tuple[float, SandwichParams, Response, np.ndarray, np.ndarray] | None:
        q = _unpack(np.concatenate([full(th[:kr]), np.zeros(2 * n2 - 1)]), n1, n2)
        c = th[kr:]
        if not (_stable(q.a1) and _stable(c)):
            return None
        r = _respond_v(q, u)
        if not np.all(np.isfinite(r.v)):
            return None
        a2, b2, Phi, t = _l2_least_squares(y, r.v, n2, mask, c)
        eps = t - Phi @ np.concatenate([a2, b2[1:]])             # ε = P⊥ t
        cost = float(eps @ eps)
        q = SandwichParams(q.a1, q.b1, q.m2, q.D1, q.D2, a2, b2)
        return (cost, q, r, Phi, eps) if math.isfinite(cost) else None

    theta1 = _pack(p)[:k1]
    theta = np.concatenate([theta1 if gain is None else np.delete(theta1, n1), c0])
    out = evaluate(theta)
    if out is None:
        msg = 'the starting model is unstable'
        raise IdentifyError(msg)
    cost, q, r, Phi, eps = out
    lam = 1e-3
    it = 0
    stall = 0
    for it in range(1, max_iter + 1):
        c = theta[kr:]
        J = np.empty((y.shape[0], kr + nc))
        Jv = backlash_jacobian(q, u, r)
        J[:, :kr] = -_fir(q.b2, Jv if gain is None else Jv @ T)       # ∂(A2 y − B2 v̂)/∂θr
        if nc:
            J[:, :kr] = _monic_filter(np.zeros(0), c, J[:, :kr])      # … / Cn
            zc = _impulse_filter(c, eps)
            for i in range(nc):
                J[:, kr + i] = -_shift(zc, i)                         # ∂ε/∂ci = −q^-i/Cn ε
        J *= mask[:, None]
        coef = _lsq(Phi, J)
        J -= Phi @ coef                                               # J = P⊥ ∂ε (Kaufman)
        H = J.T @ J                                                   # JᵀJ
        g = -J.T @ eps                                                # −Jᵀε
        dg = np.maximum(np.diag(H), 1e-12 * max(1.0, float(np.max(np.diag(H), initial=0.0))))
        improved = False
        for _ in range(12):
            try:
                step = np.linalg.solve(H + lam * np.diag(dg), g)       # (JᵀJ + λ D) δ = −Jᵀε
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            cand = evaluate(theta + step)
            if cand is not None and cand[0] < cost:
                rel = (cost - cand[0]) / max(cost, 1e-300)
                theta = theta + step
                cost, q, r, Phi, eps = cand
                lam = max(lam / 3.0, 1e-9)
                improved = True
                stall = stall + 1 if rel < tol else 0
                break
            lam *= 4.0
        if not improved or stall >= 3:
            break
    return Fit(q, theta[kr:].copy(), cost / max(1, y.shape[0] - warmup), eps, it)


def kts_step(p: SandwichParams, u: np.ndarray, y: np.ndarray) -> SandwichParams:
    """One round of key-term separation (Dong & Tan 2011): the internal signals alternately.

    1. ô = B1/A1 u and v̂ = Bl(ô) with the current estimate (zones, switching functions);
    2. L2 from v̂ by least squares, with the key term v[k−1] (coefficient b21 = 1) moved to
       the left:  y[k] − v̂[k−1] = −Σ a2i y[k−i] + Σ_(j≥2) b2j v̂[k−j];
    3. L1 and the backlash from y with L2 fixed: the key term, written with the switching
       functions of the model, v[k−1] = f1 (o − D1) + f2 m2 (o + D2) + (1 − f3) v[k−2],
       with o[k−1] = −Σ a1i ô[k−1−i] + Σ b1j u[k−1−j], gives on the linear-zone samples
         up:    A2 y[k] − Σ_(j≥2) b2j v̂[k−j]        = o[k−1] − D1
         down: (A2 y[k] − Σ_(j≥2) b2j v̂[k−j]) / m2   = o[k−1] + D2,
       least squares in (a1, b1, D1, D2); then m2 from the down rows with the new ô.
    """
    n1, n2 = p.n1, p.n2
    r = _respond_v(p, u)
    k0 = max(n1, n2) + 2
    # 2. L2 given v̂ (equation error)
    X = np.hstack([-_lags(y, range(1, n2 + 1)), _lags(r.v, range(2, n2 + 1))])
    sol = _lsq(X[k0:], (y - _shift(r.v, 1))[k0:])
    a2, b2 = sol[:n2], np.concatenate([[1.0], sol[n2:]])
    if not _stable(a2):
        a2, b2 = p.a2, p.b2
    # 3. L1 and the backlash given L2: the key term v[k−1] on the linear-zone rows
    key = y + _fir(a2, y) - _fir(b2[1:], _shift(r.v, 1))     # A2 y[k] − Σ_(j≥2) b2j v̂[k−j]
    zone = _shift(r.zone, 1)                                  # the zone of sample k−1
    up = zone == 1
    down = zone == 3
    up[:k0] = down[:k0] = False
    if np.count_nonzero(up) < 2 * n1 + 2 or np.count_nonzero(down) < 2:
        return SandwichParams(p.a1, p.b1, p.m2, p.D1, p.D2, a2, b2)
    rows = up | down
    X = np.hstack([-_lags(_shift(r.o, 1), range(1, n1 + 1)),   # −ô[k−1−i]
                   _lags(_shift(u, 1), range(1, n1 + 1)),      # u[k−1−j]
                   -up[:, None].astype(float), down[:, None].astype(float)])
    sol = _lsq(X[rows], np.where(down, key / p.m2, key)[rows])
    a1, b1 = sol[:n1], sol[n1:2 * n1]
    D1, D2 = float(sol[2 * n1]), float(sol[2 * n1 + 1])
    if not _stable(a1):
        a1, b1 = p.a1, p.b1
    od = _shift(lfilter(b1, a1, u), 1)[down] + D2
    m2 = float(od @ key[down] / (od @ od)) if od @ od > 0 else p.m2
    scale = max(float(np.std(lfilter(b1, a1, u))), 1e-12)
    D1 = min(max(D1, 1e-4 * scale), 2 * scale)
    D2 = min(max(D2, 1e-4 * scale), 2 * scale)
    m2 = min(max(m2, 0.2), 5.0) if math.isfinite(m2) else p.m2
    return SandwichParams(a1, b1, m2, D1, D2, a2, b2)


# --------------------------------------------------------------------------- the search

#: the pole radius of L1 at the starting points (all its poles at one radius)
START_POLES = (0.0, 0.3, 0.6, 0.9)
#: the backlash widths D1 = D2 at the starting points, as a fraction of the spread of ô
START_WIDTHS = (0.03, 0.2)
#: key-term separation rounds per starting point before Levenberg–Marquardt
KTS_ROUNDS = 2
#: samples of the training data the starting points are explored on
EXPLORE_SAMPLES = 2000
#: candidates refined on all the training samples
KEEP = 2
#: the gain-split scalings tried from the best candidate (see :func:`search`)
VALLEY_SCALES = (0.5, 0.7, 1.4, 2.0)
#: a model whose L2 numerator coefficient b2j (j ≥ 2) exceeds this, against b21 = 1, gets a
#: warning that the gain split is degenerate, and first makes :func:`identify` profile the
#: criterion along it (measured: 0.15–0.7 on every test row the split is fixed on, the
#: truths 0.15–0.7; 5.9e4 from the search on the shipped xaxis_high_noise bag, std(ô)
#: 1.1e-5 against 0.58, where the profile finds a 1 % lower equation error at b22 0.61)
DEGENERATE_SPLIT = 100.0
#: L1 DC gains :func:`split_profile` holds, times the starting points' median |gain|, each sign
PROFILE_GAINS = tuple(2.0 ** (k / 2) for k in range(-6, 7))
#: Levenberg–Marquardt steps per starting point and gain in :func:`split_profile`
PROFILE_ITER = 30


class Candidate(NamedTuple):
    start: tuple[float, float]   #: L1's pole radius and the width fraction it started from
    fit: Fit


def starting_points(u: np.ndarray, y: np.ndarray, n1: int, n2: int
                    ) -> list[tuple[tuple[float, float], SandwichParams]]:
    """A grid of starts: L1's poles at one radius (:data:`START_POLES`), B1 = g q^-1 with
    the gain g of a linear least-squares fit (backlash off), D1 = D2 a fraction
    (:data:`START_WIDTHS`) of the spread of ô, m2 = 1; L2 by least squares given v̂."""
    e1 = np.zeros(n1)
    e1[0] = 1.0
    mask = np.zeros(y.shape[0])
    mask[min(WARMUP, y.shape[0] // 4):] = 1.0
    out = []
    for r1 in START_POLES:
        a1 = np.real(np.poly(np.full(n1, r1)))[1:]
        o = lfilter(e1, a1, u)
        # y[k] = −Σ a2i y[k−i] + g (o[k−1] + Σ_(j≥2) β_j o[k−j]): g, the o[k−1] coefficient
        X = np.hstack([-_lags(y, range(1, n2 + 1)), _lags(o, range(1, n2 + 1))]) * mask[:, None]
        sol = _lsq(X, y * mask)
        g = float(sol[n2]) if math.isfinite(sol[n2]) and sol[n2] != 0 else 1.0
        spread = max(float(np.std(o)) * abs(g), 1e-12)
        for frac in START_WIDTHS:
            p = SandwichParams(a1, g * e1, 1.0, frac * spread, frac * spread, np.zeros(n2),
                               np.concatenate([[1.0], np.zeros(n2 - 1)]))
            a2, b2, _, _ = _l2_least_squares(y, _respond_v(p, u).v, n2, mask)
            out.append(((r1, frac), SandwichParams(p.a1, p.b1, 1.0, p.D1, p.D2, a2, b2)))
    return out


def _scaled(p: SandwichParams, s: float) -> SandwichParams:
    """o, D1, D2 (and so v) times s: the direction the gain split of eq. (22)–(24) is
    least determined in (L2's first Markov parameter is held at 1)."""
    return SandwichParams(p.a1, p.b1 * s, p.m2, p.D1 * s, p.D2 * s, p.a2, p.b2)


def held_along_split(p: SandwichParams, f: float, u: np.ndarray, y: np.ndarray) -> Fit:
    """``p`` rescaled along the gain split by ``f`` (:func:`_scaled`) and refined by the
    equation error for 60 steps with L1's DC gain held at ``f`` times its own: a start
    away from ``p`` along the split (:func:`split_candidates`,
    :func:`refine_along_split`)."""
    return refine_projected(_scaled(p, f), u, y, max_iter=60, gain=f * l1_gain(p))


def _projected_cost(p: SandwichParams, u: np.ndarray, y: np.ndarray) -> float:
    """Mean ε² of the key-term equation error with L2 re-solved by least squares."""
    mask = np.zeros(y.shape[0])
    mask[WARMUP:] = 1.0
    r = _respond_v(p, u)
    if not np.all(np.isfinite(r.v)):
        return math.inf
    a2, b2, Phi, t = _l2_least_squares(y, r.v, p.n2, mask)
    eps = t - Phi @ np.concatenate([a2, b2[1:]])
    return float(eps @ eps) / max(1.0, float(mask.sum()))


def search(u: np.ndarray, y: np.ndarray, n1: int, n2: int, *, keep: int = KEEP,
           tick: Callable[[], None] | None = None) -> list[Candidate]:
    """Candidates for the key-term equation error, best first.

    Each starting point gets :data:`KTS_ROUNDS` rounds of key-term separation
    (:func:`kts_step`), then 30 steps of :func:`refine_projected` on the first
    :data:`EXPLORE_SAMPLES` samples; the ``keep`` best (on all of u, y) are refined on all
    the samples. From the best, the gain-split rescalings :data:`VALLEY_SCALES` are tried
    (15 steps each) and the best continued while that lowers the cost. ``tick`` is called
    after each start and each refinement.
    """
    sub = min(EXPLORE_SAMPLES, u.shape[0])
    us, ys = u[:sub], y[:sub]
    explored: list[tuple[float, tuple[float, float], SandwichParams]] = []
    for start, p in starting_points(us, ys, n1, n2):
        for _ in range(KTS_ROUNDS):
            p = kts_step(p, us, ys)
        try:
            f = refine_projected(p, us, ys, max_iter=30)
        except IdentifyError:
            f = None
        if f is not None:
            cost = _projected_cost(f.params, u, y)
            if math.isfinite(cost):
                explored.append((cost, start, f.params))
        if tick is not None:
            tick()
    if not explored:
        msg = 'no starting point gave a stable model: the record does not fit a sandwich of these orders'
        raise IdentifyError(msg)
    explored.sort(key=lambda t: t[0])
    out = []
    for _, start, p in explored[:keep]:
        out.append(Candidate(start, refine_projected(p, u, y, max_iter=100)))
        if tick is not None:
            tick()
    out.sort(key=lambda c: c.fit.cost)
    for _ in range(4):
        best = out[0]
        trials = []
        for s in VALLEY_SCALES:
            try:
                trials.append(refine_projected(_scaled(best.fit.params, s), u, y, max_iter=15))
            except IdentifyError:
                continue
        better = [f for f in trials if f.cost < best.fit.cost * (1.0 - 1e-6)]
        if not better:
            break
        f = min(better, key=lambda f: f.cost)
        out.insert(0, Candidate(best.start, refine_projected(f.params, u, y, max_iter=100)))
    if tick is not None:
        tick()
    return out


def l1_gain(p: SandwichParams) -> float:
    """L1's DC gain B1(1)/A1(1): the gain split (o, D and v scale with it against B22[0] = 1)."""
    return float(np.sum(p.b1) / (1.0 + np.sum(p.a1)))


def l2_split(p: SandwichParams) -> float:
    """max |b2j| (j ≥ 2) against b21 = 1: about 1 where the record fixes the gain split."""
    return float(np.max(np.abs(p.b2[1:]))) if p.n2 > 1 else 0.0


def degenerate(p: SandwichParams) -> bool:
    """Whether L2's numerator has run away along the gain split (:data:`DEGENERATE_SPLIT`)."""
    return l2_split(p) > DEGENERATE_SPLIT


class Profile(NamedTuple):
    """What :func:`split_profile` found."""

    fit: Fit                            #: the best, refined on all the samples
    gains: list[tuple[float, float]]    #: (L1 DC gain held, equation error on all samples)


def split_profile(u: np.ndarray, y: np.ndarray, n1: int, n2: int, *,
                  tick: Callable[[], None] | None = None) -> Profile:
    """The equation error profiled along the gain split, for a record whose search ended on
    a degenerate split (:func:`degenerate`: L2's gain run away, ô ≈ 0).

    L1's DC gain is held (:func:`refine_projected` ``gain=``) at each of ± :data:`PROFILE_GAINS`
    times the median |gain| of the starting points' linear fits; every starting point of
    that sign, rescaled to it (B1, D1, D2 times the same factor; L2 is solved within), gets
    :data:`PROFILE_ITER` steps on the first :data:`EXPLORE_SAMPLES` samples. The best of
    each gain is scored on all the samples; the best gain is refined there, held, then
    freely (kept if it does not run away again). ``tick`` is called after each gain.
    """
    sub = min(EXPLORE_SAMPLES, u.shape[0])
    us, ys = u[:sub], y[:sub]
    starts = [p for _, p in starting_points(us, ys, n1, n2)]
    gains0 = [l1_gain(p) for p in starts]
    scale = float(np.median(np.abs(gains0)))
    gains: list[tuple[float, float]] = []
    best: tuple[float, float, SandwichParams] | None = None
    for sign in (1.0, -1.0):
        for factor in PROFILE_GAINS:
            g = sign * scale * factor
            fits = []
            for p, g0 in zip(starts, gains0):
                if not (g0 * g > 0 and math.isfinite(g0)):
                    continue
                try:                 # (refine_projected solves L2 itself at every step)
                    fits.append(refine_projected(_scaled(p, g / g0), us, ys,
                                                 max_iter=PROFILE_ITER, gain=g))
                except IdentifyError:
                    continue
            if fits:
                f = min(fits, key=lambda f: f.cost)
                cost = _projected_cost(f.params, u, y)
                if math.isfinite(cost):
                    gains.append((g, cost))
                    if best is None or cost < best[0]:
                        best = (cost, g, f.params)
            if tick is not None:
                tick()
    if best is None:
        msg = 'no gain along the split gave a stable model'
        raise IdentifyError(msg)
    _, g, p = best
    held = refine_projected(p, u, y, max_iter=100, gain=g)
    free = refine_projected(held.params, u, y, max_iter=100)
    fit = free if free.cost <= held.cost and not degenerate(free.params) else held
    return Profile(fit, sorted(gains))


# --------------------------------------------------------------------------- noise

#: ``auto`` keeps the moving-average noise model when κ (see the module docstring) is below
WHITE_NOISE_KAPPA = 0.25


def noise_colour(c: np.ndarray, a2: np.ndarray, *, length: int = 2000) -> float:
    """κ = Σ_(k≥1) h_k² of the impulse response h of Cn(q)/A2(q) (h0 = 1): 0 for white
    output noise, large when the noise is coloured by L2's poles (process noise)."""
    imp = np.zeros(length)
    imp[0] = 1.0
    h = _monic_filter(c, a2, imp)
    return float(np.sum(h[1:] ** 2))


class NoiseEstimate(NamedTuple):
    """Q = blockdiag(q1·I_n1, q2·I_n2), R = r, by maximum likelihood of the MKF innovations."""

    q1: float
    q2: float
    r: float
    nll: float           #: −ln L of the training innovations after the warm-up
    evaluations: int

    def Q(self, n1: int, n2: int) -> np.ndarray:
        return np.diag([self.q1] * n1 + [self.q2] * n2)


def _innovations(model: SandwichModel, u: np.ndarray, y: np.ndarray, kind: str = 'mkf'
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The innovations ν, S of the ``mkf`` (or the ``imm``: its collapsed ν, S) on u, y."""
    if kind == 'imm':
        from .imm import IMMEstimator

        run = IMMEstimator(model).run(u, y)
        return run.innovation, run.innovation_var
    from .filters import SwitchedKalmanFilter

    res = SwitchedKalmanFilter(model, 'mkf').run(u, y)
    return res.innovation, res.innovation_var


def mkf_nll(model: SandwichModel, u: np.ndarray, y: np.ndarray, *, warmup: int = WARMUP) -> float:
    """−ln L = ½ Σ_(k≥warmup) (ν²/S + ln 2πS) of the MKF's innovations ν, S (DESIGN §2)."""
    nu, S = _innovations(model, u, y)
    return _nll(nu[warmup:], S[warmup:])


def _nll(nu: np.ndarray, S: np.ndarray) -> float:
    with np.errstate(all='ignore'):
        value = 0.5 * float(np.sum(nu ** 2 / S + np.log(2.0 * math.pi * S)))
    return value if math.isfinite(value) else math.inf


Innovations = tuple[np.ndarray, np.ndarray]


def _fisher_scoring(run: Callable[[np.ndarray], Innovations | None], x: np.ndarray,
                    cur: Innovations, *, h: Callable[[np.ndarray], np.ndarray], max_iter: int,
                    tol: float, tries: int, grow: float, lam_min: float,
                    trial: Callable[[np.ndarray, np.ndarray], np.ndarray] = np.add,
                    ) -> tuple[np.ndarray, float]:
    """Minimise −ln L = ½ Σ (ν²/S + ln 2πS) over x, ``run(x)`` giving (ν, S) (None: −ln L
    = ∞), from x with ``cur = run(x)``, by Fisher scoring with Levenberg–Marquardt damping:
    with ∂ν, ∂S by forward differences (steps ``h(x)``),

        g = Σ ν/S ∂ν + ½ (1/S − ν²/S²) ∂S,   F = Σ ∂ν ∂νᵀ/S + ½ ∂S ∂Sᵀ/S²,
        (F + λ diag F) δ = −g,  x ← ``trial(x, δ)`` if −ln L falls (λ /= 4, at least
        ``lam_min``), else λ ×= ``grow``, up to ``tries`` times;

    until a step gains less than ``tol`` nats or after ``max_iter`` steps. Returns the
    point and its −ln L (:func:`estimate_noise`, :func:`refine_likelihood`)."""
    best = _nll(*cur)
    lam = 1e-2
    k = x.shape[0]
    for _ in range(max_iter):
        nu, S = cur
        hx = h(x)
        dnu = np.zeros((nu.shape[0], k))
        dS = np.zeros((nu.shape[0], k))
        for i in range(k):
            d = np.zeros(k)
            d[i] = hx[i]
            out = run(x + d)
            if out is not None:
                dnu[:, i] = (out[0] - nu) / hx[i]
                dS[:, i] = (out[1] - S) / hx[i]
        g = dnu.T @ (nu / S) + 0.5 * dS.T @ (1.0 / S - nu ** 2 / S ** 2)     # ∂(−ln L)/∂x
        a = dnu / np.sqrt(S)[:, None]
        b = dS / S[:, None]
        F = a.T @ a + 0.5 * b.T @ b                                          # Fisher information
        gain = 0.0
        for _ in range(tries):
            try:
                step = -np.linalg.solve(F + lam * np.diag(np.diag(F) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= grow
                continue
            xt = trial(x, step)
            out = run(xt)
            value = _nll(*out) if out is not None else math.inf
            if out is not None and value < best:
                gain = best - value
                x, cur, best = xt, out, value
                lam = max(lam / 4.0, lam_min)
                break
            lam *= grow
        if gain < tol:
            break
    return x, best


#: the starts of :func:`estimate_noise`, as multiples of its ``scale``
NOISE_STARTS = (1.0, 1e-2)


def estimate_noise(p: SandwichParams, u: np.ndarray, y: np.ndarray, *, scale: float,
                   max_iter: int = 12, kind: str = 'mkf',
                   start: NoiseEstimate | None = None) -> NoiseEstimate:
    """Q = blockdiag(q1 I, q2 I) and R maximising the likelihood of the MKF innovations
    (``kind='imm'``: the imm's, see :func:`select_split`)
    (x̂0 = 0, P0 = 10⁶ I) on u, y, by Fisher scoring on x = ln (q1, q2, r) from
    q1 = s/10, q2 = r = s for each s = ``scale`` × :data:`NOISE_STARTS` (the best kept):
    with ∂ν, ∂S by finite differences (h = 10⁻³),

        g = Σ ν/S ∂ν + ½ (1/S − ν²/S²) ∂S,   F = Σ ∂ν ∂νᵀ/S + ½ ∂S ∂Sᵀ/S²,
        (F + λ diag F) δ = −g,  accepted if −ln L falls (else λ grows).

    ``start``: climb from that estimate's (q1, q2, r) instead of the first start.

    The likelihood is not concave in x: from ``scale`` alone (the equation error's
    variance) the scoring stalled 760 nats short on xaxis_high_noise, above even the
    likelihood at the simulation's own noise levels; from a hundredth of it, it did not.
    """
    n1, n2 = p.n1, p.n2
    scale = max(scale, 1e-300)
    lo, hi = math.log(scale) - 35.0, math.log(scale) + 12.0
    evals = 0

    def run(x: np.ndarray) -> Innovations | None:
        nonlocal evals
        evals += 1
        q1, q2, r = np.exp(np.clip(x, lo, hi))
        try:
            model = p.to_model(Q=np.diag([q1] * n1 + [q2] * n2), R=float(r))
        except ModelError:
            return None
        nu, S = _innovations(model, u, y, kind)
        nu, S = nu[WARMUP:], S[WARMUP:]
        return (nu, S) if np.all(np.isfinite(nu)) and np.all(S > 0) else None

    def climb(x: np.ndarray, cur: Innovations) -> tuple[np.ndarray, float]:
        return _fisher_scoring(
            run, x, cur, h=lambda x: np.full(3, 1e-3), max_iter=max_iter, tol=1e-3, tries=8,
            grow=8.0, lam_min=1e-6,
            trial=lambda x, step: np.clip(x + np.clip(step, -3.0, 3.0), lo, hi))

    found: tuple[np.ndarray, float] | None = None
    starts = [np.log([scale * f * 0.1, scale * f, scale * f]) for f in NOISE_STARTS]
    if start is not None:                    # that estimate's point instead of the first
        starts[0] = np.clip(np.log(np.maximum([start.q1, start.q2, start.r], 1e-300)), lo, hi)
    for x0 in starts:
        cur = run(x0)
        if cur is None:
            continue
        x, value = climb(x0, cur)
        if found is None or value < found[1]:
            found = (x, value)
    if found is None:
        msg = f'the {kind.upper()} with the identified model diverges on the training data'
        raise IdentifyError(msg)
    x, best = found
    q1, q2, r = (float(v) for v in np.exp(x))
    return NoiseEstimate(q1, q2, r, best, evals)


# --------------------------------------------------------------------------- the split

#: L1's DC gain held at these multiples of the criterion's own, for :func:`split_candidates`
SPLIT_FACTORS = (0.6, 0.8, 1.25, 1.5, 1.8)
#: candidates whose L1 gains differ by less than this (relative) are the same minimum
SPLIT_DISTINCT = 0.02
#: a gain of the criterion's band is a start of :func:`refine_along_split` unless it lies this
#: close (relative) to a start already there
BAND_DISTINCT = 0.1
#: another minimum replaces the criterion's own if its imm −ln L is lower by more (nats)
SPLIT_MARGIN = 5.0


def split_candidates(fit: Fit, u: np.ndarray, y: np.ndarray, *,
                     tick: Callable[[], None] | None = None) -> list[Fit]:
    """The local minima of the equation error along the gain split near ``fit``.

    ``fit`` first; then, for each of :data:`SPLIT_FACTORS`, its model rescaled along the
    split (:func:`_scaled`) and refined with L1's DC gain held at that multiple of its own
    (60 steps), then freely (100 steps). A minimum is kept if it is stable, not degenerate,
    and new (its L1 gain :data:`SPLIT_DISTINCT` from every kept one's). ``tick`` is called
    after each factor.
    """
    out = [fit]
    p = fit.params
    for f in SPLIT_FACTORS:
        try:
            held = held_along_split(p, f, u, y)
            free = refine_projected(held.params, u, y, max_iter=100)
        except IdentifyError:
            free = None
        if free is not None:
            q = free.params
            if (_stable(q.a2) and not degenerate(q)
                    and all(abs(l1_gain(q) / l1_gain(c.params) - 1.0) > SPLIT_DISTINCT
                            for c in out)):
                out.append(free)
        if tick is not None:
            tick()
    return out


class SplitChoice(NamedTuple):
    """What :func:`select_split` found."""

    fit: Fit                     #: the kept candidate
    noise: NoiseEstimate         #: its MKF noise fit (:func:`estimate_noise`)
    kept: int                    #: its index in ``scores`` (0: the criterion's own)
    scores: list[tuple[float, float, float]]   #: (L1 gain, its criterion's cost, imm −ln L)
    kinds: tuple[str, ...] = ()  #: each candidate's criterion (``equation`` or ``armax``)
    minima: int = 0              #: how many of them are the minima along the split (the rest: ``others``)
    imm_noise: NoiseEstimate | None = None   #: the kept candidate's noise fit for the ``imm``


def select_split(fit: Fit, u: np.ndarray, y: np.ndarray, *, scale: float,
                 kind: str = 'equation', others: Sequence[tuple[Fit, str]] = (),
                 tick: Callable[[], None] | None = None) -> SplitChoice:
    """Among the equation error's minima along the gain split (:func:`split_candidates`),
    the one whose ``imm`` innovations are the most likely on u, y.

    The equation error cannot tell those minima apart: on the X axis at the middle noise
    level (seeds 1–4) its lowest had D −33 … −37 % and the MKF 4.6–5.4× the true model's,
    while another minimum 0.004–0.5 % higher had D −8 … −12 % and 0.95–1.31×. The ``imm``
    filters the backlash's zone consistently (issue 7), so its likelihood is that of the
    model, L1's process noise included, which the equation error leaves out; it preferred
    the second on each of those seeds, by 14–28 nats. Each candidate's noise is fitted for
    the ``imm`` (:func:`estimate_noise` ``kind='imm'``, from its MKF fit, which is kept for
    the model file). Another candidate replaces the criterion's own only if its −ln L is
    lower by more than :data:`SPLIT_MARGIN`. Over the 40 test records (8 rows, seeds 0–4)
    the four switches above won by 14–28 nats; the candidates ahead by less (0.3–3.9 nats,
    on four other records) were no better, or worse (motor1_load3 low, seed 4: 5.9×
    against the criterion's 2.2×); paper_sim seed 3 switched, by 24 nats, to no effect
    (D1 −100 % either way). ``tick`` is called after each factor and each candidate
    scored.

    ``kind`` is ``fit``'s criterion (the minima along the split are the equation
    error's); ``others`` are further candidates scored alike, with their criteria: the
    fit of the criterion that :func:`identify`'s whiteness rule did not choose. On
    motor1_load3 at the middle noise level (seed 0) the equation error has D1 +15 % and
    the MKF 2.69× the true model's, while armax, 22.6 nats more likely for the ``imm``,
    has 1.14×. Over the 40 records that candidate was kept on seven: the MKF better on
    five, worse on xaxis_high_noise seeds 0 and 1 (1.78 → 1.94×, 1.89 → 3.27×), where
    the ``imm``'s likelihood is known not to point at the truth along the split.
    """
    cands = split_candidates(fit, u, y, tick=tick)
    minima = len(cands)
    kinds = [kind] + ['equation'] * (minima - 1)
    for other, other_kind in others:
        if _stable(other.params.a2) and not degenerate(other.params):
            cands.append(other)
            kinds.append(other_kind)
    scores: list[tuple[float, float, float]] = []
    noises: list[NoiseEstimate | None] = []
    imm_noises: list[NoiseEstimate | None] = []
    for i, c in enumerate(cands):
        try:
            mk: NoiseEstimate | None = estimate_noise(c.params, u, y, scale=scale)
        except IdentifyError:
            if i == 0:                       # the MKF diverges with the criterion's own model
                raise
            mk = None
        value = math.inf
        im: NoiseEstimate | None = None
        if mk is not None:
            with contextlib.suppress(IdentifyError):
                im = estimate_noise(c.params, u, y, scale=scale, kind='imm', start=mk)
                value = im.nll
        scores.append((l1_gain(c.params), c.cost, value))
        noises.append(mk)
        imm_noises.append(im)
        if tick is not None:
            tick()
    kept = 0
    best = min(range(len(cands)), key=lambda i: scores[i][2])
    if math.isfinite(scores[0][2]) and scores[best][2] < scores[0][2] - SPLIT_MARGIN:
        kept = best
    noise = noises[kept]
    assert noise is not None
    return SplitChoice(cands[kept], noise, kept, scores, tuple(kinds), minima, imm_noises[kept])


def refine_likelihood(p: SandwichParams, noise: NoiseEstimate, u: np.ndarray, y: np.ndarray,
                      *, max_iter: int = 40) -> tuple[SandwichParams, NoiseEstimate]:
    """(p, noise) moved to a maximum of the ``imm``'s innovation likelihood on u, y.

    Over every parameter θ = (a1, b1, ln m2, ln D1, ln D2, a2, b22 …) and ln (q1, q2, r)
    together, by Fisher scoring with Levenberg–Marquardt damping as in
    :func:`estimate_noise`: ∂ν, ∂S by forward differences (h = 10⁻⁴ |θi|, at least
    10⁻⁷; 10⁻³ on the noise logs), a step kept only if −ln L falls, until it falls by less
    than 0.01 nats. Unstable L1 or L2 and a diverging filter count as −ln L = ∞. The
    noise logs stay within the range :func:`estimate_noise` searches, 35 below and 12
    above the start's largest level (unbounded, on paper_sim q1 ran down to 0 and r to
    10⁻³²⁰, and from another start a level overflowed to ∞).
    :func:`identify` uses it where the equation error cannot fix the gain split (its
    profile was needed), from several starts (:func:`refine_along_split`): on
    xaxis_high_noise it moves the MKF from 1.94× to 1.10× the true model's and D1 from
    −41 % to −1.4 %. Elsewhere it is not used: as the last step from ``identify``'s model
    on the 40 test records it met the MKF goal on 6 against ``identify``'s 10
    (doc/limits.md).
    """
    n1, n2 = p.n1, p.n2
    theta = _pack(p)
    nt = theta.shape[0]
    x = np.concatenate([theta, np.log(np.maximum([noise.q1, noise.q2, noise.r], 1e-300))])
    x[nt:] = np.maximum(x[nt:], math.log(max(noise.r, 1e-300)) - 20.0)
    # the noise logs stay within the range estimate_noise searches about the largest level
    top = math.log(max(noise.q1, noise.q2, noise.r, 1e-300))
    lo, hi = top - 35.0, top + 12.0
    x[nt:] = np.clip(x[nt:], lo, hi)
    evals = 0

    def run(x: np.ndarray) -> Innovations | None:
        nonlocal evals
        evals += 1
        q = _unpack(x[:nt], n1, n2)
        if not (np.all(np.isfinite(x)) and _stable(q.a1) and _stable(q.a2)):
            return None
        q1, q2, r = np.exp(x[nt:])       # finite and > 0: the logs are clipped (trial)
        try:
            model = q.to_model(Q=np.diag([q1] * n1 + [q2] * n2), R=float(r))
        except ModelError:
            return None
        nu, S = _innovations(model, u, y, 'imm')
        nu, S = nu[WARMUP:], S[WARMUP:]
        return (nu, S) if np.all(np.isfinite(nu)) and np.all(S > 0) else None

    cur = run(x)
    if cur is None:
        msg = 'the IMM with the identified model diverges on the training data'
        raise IdentifyError(msg)

    def steps(x: np.ndarray) -> np.ndarray:
        h = 1e-4 * np.maximum(np.abs(x), 1e-3)
        h[nt:] = 1e-3
        return h

    def trial(x: np.ndarray, step: np.ndarray) -> np.ndarray:
        xt = x + step
        xt[nt:] = np.clip(xt[nt:], lo, hi)
        return xt

    x, best = _fisher_scoring(run, x, cur, h=steps, max_iter=max_iter, tol=1e-2, tries=10,
                              grow=6.0, lam_min=1e-7, trial=trial)
    q1, q2, r = (float(v) for v in np.exp(x[nt:]))
    return _unpack(x[:nt], n1, n2), NoiseEstimate(q1, q2, r, best, evals)


def band_text(gains: Sequence[tuple[float, float]], near: Sequence[float]) -> str:
    """The gains of a profile's band as the weak-split warning gives them: 'lo … hi' from
    the profile's points in the band, or, where only one of them is (the band narrower
    than the grid's step), 'between' its neighbours on the grid."""
    if len(near) > 1:
        return f'{min(near):.3g} … {max(near):.3g}'
    g = near[0]
    held = sorted(x for x, _ in gains)
    below = [x for x in held if x < g]
    above = [x for x in held if x > g]
    lo = below[-1] if below else g
    hi = above[0] if above else g
    return f'between {lo:.3g} and {hi:.3g} (of the gains held, only {g:.3g} lies in it)'


def _cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                  # not on Linux
        return os.cpu_count() or 1


class Refinement(NamedTuple):
    """What :func:`refine_along_split` found."""

    params: SandwichParams
    noise: NoiseEstimate               #: the ``imm``'s noise at the kept optimum
    factor: float                      #: the start it came from (1: the model itself)
    ends: list[tuple[float, float, float]]   #: per start: (factor, L1 gain at its end, −ln L)


def refine_along_split(p: SandwichParams, noise: NoiseEstimate, u: np.ndarray, y: np.ndarray,
                       *, scale: float, factors: Sequence[float] = SPLIT_FACTORS,
                       workers: int | None = None,
                       tick: Callable[[], None] | None = None) -> Refinement:
    """:func:`refine_likelihood` from ``p`` (with ``noise``) and from ``p`` rescaled along
    the gain split by each of ``factors`` (L1's DC gain held at that multiple of its own,
    the equation error refined 60 steps, the ``imm``'s noise fitted there); the most
    likely end is kept.

    The likelihood has several optima along the split where the criterion cannot fix it,
    and the climb from the model alone stops at the nearest. On xaxis_high_noise (seed 0),
    from the armax fit (L1's gain 0.534), it stopped at 0.675 (D1 −6.6 %, the MKF 1.23×
    the true model's), while the start with the gain held at 1.8× ends at 0.721, 8.1 nats
    more likely (D1 −1.4 %, 1.10×); on seeds 1 and 8 of that row likewise (3.24 → 1.01×,
    1.45 → 0.97×), seed 5 stays at 3.29×. The optima can be close: on seed 0 another, at
    1.19 (D1 +36 %), is 0.7 nats behind, on seed 8 one at 0.269 (D1 −66 %) 0.1 nats.
    The climbs run in ``workers`` threads (default: the CPUs this process may use); the
    result does not depend on their number. ``tick`` is called after each climb.
    """
    starts = (1.0, *factors)

    def climb(f: float) -> tuple[SandwichParams, NoiseEstimate] | None:
        try:
            if f == 1.0:
                start, start_noise = p, noise
            else:
                start = held_along_split(p, f, u, y).params
                start_noise = estimate_noise(start, u, y, scale=scale, kind='imm')
            return refine_likelihood(start, start_noise, u, y)
        except IdentifyError:
            return None

    # the climbs are independent and spend their time in the imm's C run, which ctypes
    # calls without the GIL: threads run them side by side, each with the same result
    results: list[tuple[SandwichParams, NoiseEstimate] | None] = [None] * len(starts)
    workers = max(1, min(len(starts), workers or _cpus()))
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = {pool.submit(climb, f): i for i, f in enumerate(starts)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if tick is not None:
                tick()
    finally:                                # on an error or Ctrl-C: no climb not yet begun
        pool.shutdown(wait=True, cancel_futures=True)
    best: tuple[SandwichParams, NoiseEstimate, float] | None = None
    ends: list[tuple[float, float, float]] = []
    for f, found in zip(starts, results):
        if found is None:
            continue
        q, im = found
        if not degenerate(q) and math.isfinite(im.nll):
            ends.append((f, l1_gain(q), im.nll))
            if best is None or im.nll < best[1].nll:
                best = (q, im, f)
    if best is None:
        msg = "the imm's likelihood could not be refined from any start along the split"
        raise IdentifyError(msg)
    return Refinement(best[0], best[1], best[2], ends)


def equation_error(p: SandwichParams, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """ε = A2(q) y − B2(q) v̂ of ``p`` (v̂ simulated from u), the key-term equation error."""
    v = _respond_v(p, u).v
    return y + _fir(p.a2, y) - _fir(p.b2, v)


# --------------------------------------------------------------------------- the record

#: the shortest record identified
MIN_SAMPLES = 500
#: direction reversals of u (by at least :data:`REVERSAL_BAND` of its range) needed in
#: the training part, and in the validation part
MIN_REVERSALS = 4
MIN_REVERSALS_VALIDATION = 1
REVERSAL_BAND = 0.1
MAX_ORDER = 6


def count_reversals(x: np.ndarray, band: float) -> int:
    """Direction reversals of x: moves back by more than ``band`` from the last extreme."""
    if x.shape[0] == 0 or not band > 0:
        return 0
    count = 0
    direction = 0
    hi = lo = float(x[0])
    for value in x.tolist():
        if direction == 0:                       # no direction yet: watch both ways
            hi, lo = max(hi, value), min(lo, value)
            if value > lo + band:
                direction, hi = 1, value
            elif value < hi - band:
                direction, lo = -1, value
        elif direction > 0:
            if value > hi:
                hi = value
            elif value < hi - band:
                count += 1
                direction, lo = -1, value
        elif value < lo:
            lo = value
        elif value > lo + band:
            count += 1
            direction, hi = 1, value
    return count


def check_record(u: np.ndarray, y: np.ndarray, n1: int, n2: int, *, train_fraction: float) -> int:
    """The number of training samples, or an :class:`IdentifyError` saying why not.

    Refused: orders outside 1 … :data:`MAX_ORDER`, u and y of different lengths,
    non-finite samples (counted: never dropped, the dynamics need a gap-free record), a
    record shorter than :data:`MIN_SAMPLES`, a constant output, and an input that reverses
    direction (by :data:`REVERSAL_BAND` of its range) fewer than :data:`MIN_REVERSALS` times
    in the training part or never in the validation part: the backlash is then
    unidentifiable.
    """
    for key, n in (('N1', n1), ('N2', n2)):
        if not 1 <= n <= MAX_ORDER:
            msg = f'--orders: {key} must be 1 … {MAX_ORDER}, found {n}'
            raise ConfigError(msg)
    if not 0.3 <= train_fraction <= 0.95:
        msg = f'--train-fraction: expected 0.3 … 0.95, found {train_fraction}'
        raise ConfigError(msg)
    if u.shape != y.shape or u.ndim != 1:
        msg = f'u and y: expected two sequences of one length, found {u.shape} and {y.shape}'
        raise IdentifyError(msg)
    N = u.shape[0]
    bad_u = ~np.isfinite(u)
    bad_y = ~np.isfinite(y)
    bad = bad_u | bad_y
    if bad.any():
        first = int(np.argmax(bad))
        msg = (f'{int(bad.sum())} of {N} samples are not finite (u: {int(bad_u.sum())}, '
               f'y: {int(bad_y.sum())}; first at sample {first}): identification needs a '
               f'gap-free record, so none are dropped; cut the record with --start/--stop')
        raise IdentifyError(msg)
    if N < MIN_SAMPLES:
        msg = f'{N} samples: too short a record to identify (at least {MIN_SAMPLES})'
        raise IdentifyError(msg)
    n_train = round(train_fraction * N)
    if not np.std(y[:n_train]) > 0:
        msg = 'the output y never changes in the training part: nothing to identify'
        raise IdentifyError(msg)
    lo, hi = np.percentile(u, [1.0, 99.0])
    band = REVERSAL_BAND * float(hi - lo)
    rev_train = count_reversals(u[:n_train], band)
    rev_val = count_reversals(u[n_train:], band)
    if rev_train < MIN_REVERSALS or rev_val < MIN_REVERSALS_VALIDATION:
        msg = (f'the input reverses direction {rev_train} times in the training part and '
               f'{rev_val} in the validation part (by {REVERSAL_BAND:.0%} of its range; at '
               f'least {MIN_REVERSALS} and {MIN_REVERSALS_VALIDATION} needed): the backlash '
               f'is unidentifiable without reversals; record an excitation that changes '
               f'direction repeatedly (e.g. the square wave plus sine of DESIGN §3)')
        raise IdentifyError(msg)
    return n_train


# --------------------------------------------------------------------------- identification


def nrmse(y_hat: np.ndarray, y: np.ndarray) -> float:
    """Normalised RMSE: RMSE(y − ŷ) / std(y)."""
    return float(np.sqrt(np.mean((y - y_hat) ** 2)) / np.std(y))


def simulated_output(model: SandwichModel, u: np.ndarray) -> np.ndarray:
    """The model's noise-free output from rest (x = 0, v[−1] = 0) driven by u."""
    from .plant import simulate_noise_free

    return simulate_noise_free(model, u, x0=np.zeros(model.n)).y


def validation_nrmse(model: SandwichModel, u: np.ndarray, y: np.ndarray, n_train: int) -> float:
    """The held-out fit: the noise-free simulation over the whole input (its state at the
    validation start comes from the earlier input), scored on samples n_train … N−1."""
    return nrmse(simulated_output(model, u)[n_train:], y[n_train:])


def _acf(e: np.ndarray, lags: int) -> np.ndarray:
    e = e - e.mean()
    denom = float(e @ e)
    if denom <= 0:
        return np.zeros(lags)
    return np.array([float(e[:-k] @ e[k:]) / denom for k in range(1, lags + 1)])


@dataclass(frozen=True, eq=False)
class Identification:
    """An identified model and the figures that go with it (see :func:`identify`)."""

    model: SandwichModel
    params: SandwichParams
    criterion: str               #: ``equation`` or ``armax``
    kappa: float                 #: the whiteness measure κ of the armax noise model
    noise_c: np.ndarray          #: Cn of the criterion (empty for ``equation``)
    noise: NoiseEstimate
    samples: int
    n_train: int
    start: tuple[float, float]   #: the starting point the winner came from
    residual_std: float          #: std of the training prediction errors ε
    residual_acf: np.ndarray     #: their autocorrelation at lags 1 … 20
    train_rmse: float            #: RMSE of the simulated output on the training part
    train_nrmse: float
    val_rmse: float              #: the same on the validation part (the held-out fit)
    val_nrmse: float
    val_nis: float               #: mean ν²/S of the MKF over the validation part
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()   #: what the user should know of this model (WARNING lines)

    def summary(self) -> list[str]:
        """Lines for the terminal and the model file's header."""
        p, m, nz = self.params, self.model, self.noise
        n1, n2 = p.n1, p.n2
        band = 1.96 / math.sqrt(max(1, self.n_train - WARMUP))
        crit = ('key-term equation error A2 y − B2 v̂' if self.criterion == 'equation' else
                'key-term equation error with a moving-average noise model (A2 y − B2 v̂)/Cn')
        kappa = (f'κ = {self.kappa:.3g}; armax below {WHITE_NOISE_KAPPA}'
                 if math.isfinite(self.kappa) else 'chosen on the command line')
        kinds = self.extra.get('split_kinds') or ()
        if kinds and kinds[int(self.extra.get('split_kept', 0))] != kinds[0]:
            how = 'by that rule' if math.isfinite(self.kappa) else 'as given'
            kappa += (f"; {kinds[0]} {how}, {self.criterion} by the imm's likelihood "
                      f'(gain split, below)')
        poles1 = ', '.join(_fmt_root(z) for z in np.roots(np.concatenate([[1.0], p.a1])))
        poles2 = ', '.join(_fmt_root(z) for z in np.roots(np.concatenate([[1.0], p.a2])))
        return [
            (f'samples: {self.samples} at T = {m.sample_time:.6g} s; training 0 … '
             f'{self.n_train - 1}, validation {self.n_train} … {self.samples - 1}'),
            (f'orders: N1 = {n1}, N2 = {n2}; normalised m1 = 1, B22[0] = 1, C1 = C2 = [1, 0, …] '
             f'(eq. 22–24)'),
            (f'criterion: {crit} ({kappa}); '
             f'best start: L1 poles at {self.start[0]}, D = {self.start[1]:.0%} of the spread of ô'),
            (f'L1 poles {poles1}; backlash m1 = 1, m2 = {p.m2:.6g}, D1 = {p.D1:.6g}, '
             f'D2 = {p.D2:.6g}; L2 poles {poles2}'),
            (f'residuals (training): prediction error std {self.residual_std:.4g}, '
             f'autocorrelation max |r_k| (k = 1 … 20) {np.max(np.abs(self.residual_acf)):.3f} '
             f'(white: within ±{band:.3f}); simulated output error RMS {self.train_rmse:.4g} '
             f'(normalised {self.train_nrmse:.4g})'),
            (f'fit (validation, noise-free simulation): normalised RMSE {self.val_nrmse:.4g} '
             f'(RMSE {self.val_rmse:.4g}, std(y) {self.val_rmse / self.val_nrmse:.4g})'),
            (f'noise (MKF innovation likelihood, training): Q = blockdiag({nz.q1:.4g}·I{n1}, '
             f'{nz.q2:.4g}·I{n2}), R = {nz.r:.4g}; MKF mean NIS on validation {self.val_nis:.3f}'),
            *self._split_lines(),
            *self._refined_lines(),
            *(f'WARNING: {w}' for w in self.warnings),
        ]

    def _refined_lines(self) -> list[str]:
        ref = self.extra.get('likelihood_refined')
        if not ref:
            return []
        g0, g1, v0, v1 = ref
        factor = float(self.extra.get('likelihood_start', 1.0))
        start = ('the model itself' if factor == 1.0 else
                 f"the model with L1's DC gain held at {factor * g0:.3g}")
        ends = self.extra.get('likelihood_ends') or []
        rivals = [(v, g) for _, g, v in ends if abs(g / g1 - 1.0) > SPLIT_DISTINCT]
        rival = ''
        if rivals:
            v, g = min(rivals)
            rival = f'; the next optimum: gain {g:.3g}, {v - v1:.1f} nats behind'
        return [(f"refined by the imm's innovation likelihood, every parameter and the noise "
                 f'together (the criterion cannot fix the split here), from {len(ends)} starts '
                 f'along the split (the model; it rescaled by '
                 f'{SPLIT_FACTORS[0]:g} … {SPLIT_FACTORS[-1]:g} and to the gains of the '
                 f"criterion's band): the most likely end from {start}, L1's DC gain "
                 f'{g0:.3g} → {g1:.3g}, −ln L {v0:.1f} → {v1:.1f}{rival}')]

    def _split_lines(self) -> list[str]:
        scores = self.extra.get('split_scores')
        if not scores:
            return []
        minima = int(self.extra.get('split_minima', len(scores)))
        return [split_text(scores, int(self.extra.get('split_kept', 0)), minima,
                           tuple(self.extra.get('split_kinds', ())) or ('equation',) * len(scores))]


def split_text(scores: Sequence[tuple[float, float, float]], kept: int, minima: int,
               kinds: Sequence[str]) -> str:
    """The ``gain split:`` line of :func:`select_split`'s choice: ``scores`` (L1 gain,
    criterion's cost, ``imm`` −ln L) of the search's minimum (first), the other minima
    along the split (up to ``minima``) and the other criterion's fit; ``kept`` the index
    kept; ``kinds`` each one's criterion."""
    def name(i: int) -> str:
        g = f'{scores[i][0]:.3g}'
        return g if i < minima else f'the {kinds[i]} fit ({g})'

    gains = ', '.join(f'{g:.3g}' for g, _, _ in sorted(scores[:minima]))
    also = ''.join(f', and {name(i)}' for i in range(minima, len(scores)))
    lowest = min(range(minima), key=lambda i: scores[i][1])
    where = f'; the lowest {name(lowest)}' if minima > 1 else ''
    own = scores[0][2]
    # unscored, the search's own is kept whatever the others (select_split): none ranked
    others = ([(v, i) for i, (_, _, v) in enumerate(scores) if i != kept and math.isfinite(v)]
              if math.isfinite(own) else [])
    if not math.isfinite(own):
        choice = (f"keeps the search's minimum, {name(0)}: its noise fit for the imm "
                  'failed, so no other may replace it')
    elif kept == 0:
        choice = f"keeps the search's minimum, {name(0)}"
    else:
        choice = (f'switches to {name(kept)}, {own - scores[kept][2]:.1f} nats more likely '
                  f"than the search's minimum ({name(0)})")
    if others:
        v, i = min(others)
        d = v - scores[kept][2]
        if d < 0:                            # kept == 0: ahead, but within the margin
            choice += (f': {name(i)} is {-d:.1f} nats more likely, short of the '
                       f'{SPLIT_MARGIN:g} a switch needs')
        elif not (kept and i == 0):          # (the search's own: said above)
            choice += f', {d:.1f} nats ahead of the next ({name(i)})'
    return (f'gain split: {minima} minim{"a" if minima > 1 else "um"} of the '
            f"criterion along it (L1's DC gain {gains}{where}){also}; the imm's innovation "
            f'likelihood {choice}')


def _fmt_root(z: complex) -> str:
    if abs(z.imag) < 1e-9:
        return f'{z.real:.4g}'
    return f'{z.real:.4g}{z.imag:+.4g}j'


Progress = Callable[[int, int], None]


def identify(u: np.ndarray, y: np.ndarray, n1: int, n2: int, *, sample_time: float,
             velocity_scale: float = 1.0, name: str = 'identified', train_fraction: float = 0.7,
             criterion: str = 'auto', progress: Progress | None = None) -> Identification:
    """Identify the normalised sandwich (orders n1, n2) from u and y (model units).

    Trains on the first ``train_fraction`` of the record and validates on the rest (see
    the module docstring for the method). ``criterion``: ``auto``, ``equation`` or
    ``armax``. ``progress(done, total)`` is called as the stages complete.
    """
    if criterion not in ('auto', 'equation', 'armax'):
        msg = f'--criterion: expected auto, equation or armax, found {criterion!r}'
        raise ConfigError(msg)
    t0 = time.monotonic()
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    n_train = check_record(u, y, n1, n2, train_fraction=train_fraction)
    ut, yt = u[:n_train], y[:n_train]
    total = len(START_POLES) * len(START_WIDTHS) + KEEP + 4
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(min(done, total), total)

    cands = search(ut, yt, n1, n2, tick=tick)
    best = cands[0]
    profile: Profile | None = None                  # the split profile, where it is kept
    split0 = l2_split(best.fit.params)
    if degenerate(best.fit.params):
        # the search ran away along the gain split: profile the criterion along it
        total += 2 * len(PROFILE_GAINS)
        try:
            found: Profile | None = split_profile(ut, yt, n1, n2, tick=tick)
        except IdentifyError:
            found = None
        if found is not None and found.fit.cost < best.fit.cost:
            best, profile = Candidate(best.start, found.fit), found
    ee = best.fit
    armax: Fit | None = None
    if criterion != 'equation':
        try:
            armax = refine_projected(ee.params, ut, yt, noise=n2, max_iter=80)
        except IdentifyError:
            armax = None
    tick()
    kappa = noise_colour(armax.noise_c, armax.params.a2) if armax is not None else math.nan
    if criterion == 'armax' or (criterion == 'auto' and kappa < WHITE_NOISE_KAPPA):  # nan: False
        if armax is None:
            msg = 'the moving-average noise model did not fit (try --criterion equation)'
            raise IdentifyError(msg)
        chosen, kind = armax, 'armax'
    else:
        chosen, kind = ee, 'equation'
    p = chosen.params
    if not _stable(p.a2):
        msg = (f'the identified L2 is unstable (poles {np.roots(np.concatenate([[1.0], p.a2]))}): '
               f'the record does not fit a sandwich of orders {n1} {n2}')
        raise IdentifyError(msg)
    choice: SplitChoice | None = None
    scale = max(float(np.var(chosen.eps[WARMUP:])), 1e-12 * float(np.var(yt)))
    if not degenerate(p):
        other = ee if kind == 'armax' else armax
        others = ([(other, 'equation' if kind == 'armax' else 'armax')]
                  if other is not None and criterion == 'auto' else [])
        total += 2 * len(SPLIT_FACTORS) + 1 + len(others)
        choice = select_split(chosen, ut, yt, scale=scale, kind=kind, others=others, tick=tick)
        for _ in range(len(SPLIT_FACTORS) + 1 + len(others) - len(choice.scores)):
            tick()                           # the minima found again: nothing to score
        if choice.kept:
            chosen, kind = choice.fit, choice.kinds[choice.kept]
            p = chosen.params
    refined: tuple[float, float, float, float] | None = None
    refinement: Refinement | None = None
    near: list[float] = []
    if profile is not None:
        # the gains whose criterion is within the 95 % likelihood-ratio band of the best
        # (the equation error taken as a Gaussian likelihood: ½ N ln(c / c_min) ≤ 1.92)
        c_min = min(c for _, c in profile.gains)
        m = n_train - WARMUP
        near = [g for g, c in profile.gains if 0.5 * m * math.log(c / c_min) <= 1.92]
    if profile is not None and choice is not None and choice.imm_noise is not None:
        # the equation error cannot fix the split here: the imm's likelihood refines it,
        # from the model rescaled along the split and across the criterion's band
        g_p = l1_gain(p)
        factors = list(SPLIT_FACTORS)
        for g in near:
            f = g / g_p
            if f > 0 and all(abs(f / h - 1.0) > BAND_DISTINCT for h in (1.0, *factors)):
                factors.append(f)
        total += 1 + len(factors)
        climbed: Refinement | None = None
        with contextlib.suppress(IdentifyError):
            climbed = refine_along_split(p, choice.imm_noise, ut, yt, scale=scale,
                                         factors=factors, tick=tick)
        if climbed is not None and climbed.noise.nll < choice.imm_noise.nll:
            refinement = climbed
            refined = (l1_gain(p), l1_gain(climbed.params), choice.imm_noise.nll,
                       climbed.noise.nll)
            p = climbed.params
    r = respond(p, ut)
    if np.count_nonzero(r.zone == 1) < 2 or np.count_nonzero(r.zone == 3) < 2:
        msg = ('the identified backlash input ô never moves through the backlash in both '
               'directions: the backlash is unidentifiable from this record')
        raise IdentifyError(msg)
    eps = chosen.eps[WARMUP:] if refined is None else equation_error(p, ut, yt)[WARMUP:]
    noise = (choice.noise if choice is not None and refined is None else
             estimate_noise(p, ut, yt, scale=scale))
    tick()
    model = p.to_model(name=name, sample_time=sample_time, velocity_scale=velocity_scale,
                       Q=noise.Q(n1, n2), R=noise.r)
    resp = respond(p, u)
    y_sim = resp.y
    from .filters import SwitchedKalmanFilter

    run = SwitchedKalmanFilter(model, 'mkf').run(u, y)
    tick()
    warnings = []
    split = l2_split(p)
    if profile is not None and not degenerate(p):
        lowest = l1_gain(profile.fit.params)
        if refined is not None:
            kept = f"({l1_gain(p):.3g} after the imm's likelihood chose and refined it)"
        elif choice is not None and choice.kept:
            kept = f"({l1_gain(p):.3g} kept by the imm's likelihood)"
        else:
            kept = '(kept)'
        warnings.append(
            f"weak gain split: the search first ran away along it (L2's numerator to "
            f'{split0:.3g}, ô ≈ 0); held at {len(profile.gains)} values of L1\'s DC gain, the '
            f'equation error is lowest near {lowest:.3g} {kept}, but within its 95 % '
            f'likelihood-ratio band for gains {band_text(profile.gains, near)}: ô, D1, D2 and '
            f"the MKF's x22 = ŷ[k+1] − v[k] are that uncertain (record with less noise or "
            f'more excitation)')
    if split > DEGENERATE_SPLIT:
        warnings.append(
            f"degenerate gain split: L2's numerator coefficient reaches {split:.3g} against "
            f'B22[0] = 1 (about 1 where the record fixes the split): the record is too noisy '
            f'to tell how the gain divides between L1 and L2, so ô (std {float(np.std(resp.o)):.3g}), '
            f"D1, D2 and the MKF's x22 = ŷ[k+1] − v[k] have no meaning; the fit and x21 may "
            f'(record with less noise or more excitation)')
    return Identification(
        model=model, params=p, criterion=kind, kappa=kappa,
        noise_c=chosen.noise_c, noise=noise, samples=u.shape[0], n_train=n_train,
        start=best.start, residual_std=float(np.std(eps)), residual_acf=_acf(eps, 20),
        train_rmse=float(np.sqrt(np.mean((yt - y_sim[:n_train]) ** 2))),
        train_nrmse=nrmse(y_sim[:n_train], yt),
        val_rmse=float(np.sqrt(np.mean((y[n_train:] - y_sim[n_train:]) ** 2))),
        val_nrmse=nrmse(y_sim[n_train:], y[n_train:]),
        val_nis=float(np.mean(run.nis[n_train:])),
        seconds=time.monotonic() - t0,
        extra={'equation_cost': ee.cost, 'armax_cost': armax.cost if armax else math.nan,
               **({'split_profile': profile.gains} if profile is not None else {}),
               **({'split_scores': choice.scores, 'split_kept': choice.kept,
                   'split_kinds': choice.kinds, 'split_minima': choice.minima}
                  if choice is not None else {}),
               **({'likelihood_refined': refined, 'likelihood_start': refinement.factor,
                   'likelihood_ends': refinement.ends}
                  if refinement is not None else {})},
        warnings=tuple(warnings))


# --------------------------------------------------------------------------- against a known truth


@dataclass(frozen=True)
class TruthComparison:
    """An identified model against the true one (a simulation), both normalised.

    ``fit_ratio``: validation NRMSE of the identified model over the true model's (both
    noise-free simulations, :func:`validation_nrmse`); ``backlash_error``: relative errors
    of m2, D1, D2 against the normalised truth; ``mkf_ratio``: RMS error over the L2 states
    of the MKF with the identified model (its Q, R) over that of the MKF with the true
    model (Q' = T Q Tᵀ, R), both run on the validation samples from x̂0 = 0, P0 = 10⁶ I,
    the first ``burn_in`` dropped, against the true states mapped by x' = T x.
    """

    fit_identified: float
    fit_true: float
    backlash_error: dict[str, float]
    mkf_identified: list[float] | None = None   #: per L2 state
    mkf_true: list[float] | None = None

    @property
    def fit_ratio(self) -> float:
        return self.fit_identified / self.fit_true

    @property
    def mkf_ratio(self) -> float | None:
        if self.mkf_identified is None or self.mkf_true is None:
            return None
        a = np.asarray(self.mkf_identified)
        b = np.asarray(self.mkf_true)
        return float(np.sqrt(np.mean(a ** 2)) / np.sqrt(np.mean(b ** 2)))

    def lines(self) -> list[str]:
        err = ', '.join(f'{k} {v:+.1%}' for k, v in self.backlash_error.items())
        out = [(f'fit: normalised RMSE {self.fit_identified:.4g} against the true model\'s '
                f'{self.fit_true:.4g} (ratio {self.fit_ratio:.3f})'),
               f'backlash against the normalised truth: {err}']
        ratio = self.mkf_ratio
        if ratio is not None and self.mkf_identified is not None and self.mkf_true is not None:
            per = ', '.join(f'{a / b:.2f}' for a, b in zip(self.mkf_identified, self.mkf_true))
            out.append(f'MKF on the L2 states (validation): RMSE ratio {ratio:.3f} '
                       f'(per state {per})')
        return out


def mkf_l2_rmse(model: SandwichModel, u: np.ndarray, y: np.ndarray, x_true: np.ndarray, *,
                burn_in: int = 200) -> list[float]:
    """Per-L2-state RMSE of the MKF (x̂0 = 0, P0 = 10⁶ I) on u, y against x_true."""
    from .filters import FilterConfig, SwitchedKalmanFilter

    run = SwitchedKalmanFilter(model, 'mkf', FilterConfig(x0=np.zeros(model.n), P0=1e6)).run(u, y)
    err = run.x[burn_in:, model.n1:] - x_true[burn_in:, model.n1:]
    return np.sqrt(np.mean(err ** 2, axis=0)).tolist()


def compare_with_truth(model: SandwichModel, truth: SandwichModel, u: np.ndarray,
                       y: np.ndarray, *, n_train: int, x_true: np.ndarray | None = None,
                       burn_in: int = 200) -> TruthComparison:
    """The issue-8 figures of an identified ``model`` (trained on samples 0 … n_train−1)
    against the true model of a simulation (see :class:`TruthComparison`)."""
    nz = normalise(truth)
    tb = nz.model.backlash
    ib = model.backlash
    comp = TruthComparison(
        fit_identified=validation_nrmse(model, u, y, n_train),
        fit_true=validation_nrmse(truth, u, y, n_train),
        backlash_error={'m2': ib.m2 / tb.m2 - 1.0, 'D1': ib.D1 / tb.D1 - 1.0,
                        'D2': ib.D2 / tb.D2 - 1.0})
    if x_true is None or model.n2 != truth.n2 or model.n1 != truth.n1:
        return comp
    n = n_train
    xt = np.asarray(x_true)[n:] @ nz.T.T                  # x' = T x
    return TruthComparison(
        comp.fit_identified, comp.fit_true, comp.backlash_error,
        mkf_identified=mkf_l2_rmse(model, u[n:], y[n:], xt, burn_in=burn_in),
        mkf_true=mkf_l2_rmse(nz.model, u[n:], y[n:], xt, burn_in=burn_in))


# --------------------------------------------------------------------------- the model file


def model_file_text(ident: Identification, *, header: Sequence[str] = (),
                    footer: Sequence[str] = ()) -> str:
    """The DESIGN §4 YAML of the identified model; ``header``, the summary and ``footer``
    as comments above it."""
    import yaml  # type: ignore[import-untyped, unused-ignore]

    m = ident.model
    bl = m.backlash
    data = {
        'name': m.name,
        'sample_time': m.sample_time,
        'velocity_scale': m.velocity_scale,
        'L1': {'A': m.A11.tolist(), 'B': m.B11.tolist(), 'C': m.C1.tolist()},
        'backlash': {'m1': bl.m1, 'm2': bl.m2, 'D1': bl.D1, 'D2': bl.D2},
        'L2': {'A': m.A22.tolist(), 'B': m.B22.tolist(), 'C': m.C2.tolist()},
        'noise': {'Q': np.diag(m.Q).tolist(), 'R': m.R},
        'initial': {'x': [0.0] * m.n, 'P': 1.0e6},
    }
    body = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    comments = ''.join(f'# {line}\n' for line in [*header, *ident.summary(), *footer])
    return comments + body


# --------------------------------------------------------------------------- command line


class _Bar:
    """A small progress bar on stderr (on a terminal, unless disabled)."""

    def __init__(self, label: str, *, enabled: bool | None = None, width: int = 30) -> None:
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.width = width
        self.t0 = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        frac = min(done / total, 1.0)
        filled = round(frac * self.width)
        bar = '#' * filled + '.' * (self.width - filled)
        sys.stderr.write(f'\r{self.label} [{bar}] {frac:4.0%} {time.monotonic() - self.t0:.1f} s')
        if frac >= 1.0:
            sys.stderr.write('\n')
        sys.stderr.flush()


class Record(NamedTuple):
    """u, y (model units) of a bag's joint, with the sample time and where they came from."""

    u: np.ndarray
    y: np.ndarray
    sample_time: float
    velocity_scale: float
    truth: SandwichModel | None    #: the model a simulated experiment recorded, if any
    topic: str
    joint: str
    messages: int
    first: int                     #: index of the first sample kept (``start``)


def read_record(path: str | Path, *, joint: str | None = None, topic: str | None = None,
                velocity_scale: float | None = None, start: int = 0, stop: int | None = None
                ) -> Record:
    """The joint's samples from a bag's joint_states, u = effort, y = velocity ·
    velocity_scale (default: the scale of the model the bag records, else 1), cut to
    samples start … stop−1. Stamps must increase; a gap of more than 1.5 sample times
    (a lost message) is refused, since the identification needs uniform sampling."""
    from . import bags

    path = Path(path)
    info = bags.bag_info(path)
    truth: SandwichModel | None
    try:
        truth = info.model()
    except SandwichError:
        truth = None
    samples = bags.read_joint_states(path, joint=joint, topic=topic)
    N = len(samples)
    stop = N if stop is None else stop
    if not 0 <= start < stop <= N:
        msg = f'--start/--stop: expected 0 ≤ start < stop ≤ {N}, found {start} and {stop}'
        raise ConfigError(msg)
    stamps = samples.stamp_ns[start:stop]
    if stamps.shape[0] < 2:
        msg = f'{path}: {stamps.shape[0]} joint_states samples: too short a record to identify'
        raise IdentifyError(msg)
    d = np.diff(stamps)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0)) + start + 1
        msg = f'{path}: joint_states stamps do not increase (sample {k}): cannot identify'
        raise IdentifyError(msg)
    T_ns = float(np.median(d))
    gaps = d > 1.5 * T_ns
    if gaps.any():
        k = int(np.argmax(gaps)) + start + 1
        msg = (f'{path}: {int(gaps.sum())} gaps in the record (lost samples; the first before '
               f'sample {k}, {d[gaps].max() / 1e9:.3g} s long, sample time {T_ns / 1e9:.3g} s): '
               f'identification needs uniform sampling; cut the record with --start/--stop')
        raise IdentifyError(msg)
    scale = velocity_scale if velocity_scale is not None else (
        truth.velocity_scale if truth is not None else 1.0)
    if not (math.isfinite(scale) and scale > 0):
        msg = f'--velocity-scale: expected a number > 0, found {scale}'
        raise ConfigError(msg)
    return Record(samples.u[start:stop].copy(), samples.velocity[start:stop] * scale,
                  T_ns / 1e9, float(scale), truth, samples.topic, samples.joint,
                  samples.messages, start)


def _identify_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('bag', help='rosbag2 directory or .mcap file with joint_states (effort = u, velocity = y)')
    p.add_argument('--orders', nargs=2, type=int, metavar=('N1', 'N2'), required=True,
                   help='orders of the input (L1) and output (L2) linear parts')
    p.add_argument('--out', required=True, help='model file to write (DESIGN §4 YAML)')
    p.add_argument('--joint', default=None, help='joint name (default x_axis)')
    p.add_argument('--topic', default=None, help='JointState topic (default joint_states)')
    p.add_argument('--name', default=None, help="model name (default: the bag's name + _identified)")
    p.add_argument('--velocity-scale', type=float, default=None,
                   help="model output units per m/s (default: the bag's recorded model's, else 1)")
    p.add_argument('--train-fraction', type=float, default=0.7,
                   help='fraction of the record to train on; the rest validates (0.7)')
    p.add_argument('--criterion', choices=('auto', 'equation', 'armax'), default='auto',
                   help='key-term criterion: equation error, with a moving-average noise '
                        'model (armax), or chosen by the noise colour (auto, default)')
    p.add_argument('--start', type=int, default=0, help='first sample to use (0)')
    p.add_argument('--stop', type=int, default=None, help='one past the last sample to use (all)')
    p.add_argument('--quiet', action='store_true', help='no progress bar')


@command('identify', 'Identify a sandwich model (L1, backlash, L2) from a bag of u and y',
         _identify_args)
def cmd_identify(args: argparse.Namespace) -> int:
    rec = read_record(args.bag, joint=args.joint, topic=args.topic,
                      velocity_scale=args.velocity_scale, start=args.start, stop=args.stop)
    n1, n2 = args.orders
    name = args.name or f'{Path(args.bag).resolve().name.removesuffix(".mcap")}_identified'
    print(f'{args.bag}: {rec.topic}, joint {rec.joint}, {rec.u.shape[0]} samples at '
          f'T = {rec.sample_time:.6g} s, y = velocity · {rec.velocity_scale:g}', flush=True)
    ident = identify(rec.u, rec.y, n1, n2, sample_time=rec.sample_time,
                     velocity_scale=rec.velocity_scale, name=name,
                     train_fraction=args.train_fraction, criterion=args.criterion,
                     progress=_Bar('identifying', enabled=False if args.quiet else None))
    footer: list[str] = []
    if rec.truth is not None:
        x_true = None
        try:
            from .bags import read_truth

            truth = read_truth(args.bag)
            if truth.x.shape[0] >= rec.first + rec.u.shape[0]:
                x_true = truth.x[rec.first:rec.first + rec.u.shape[0]]
        except SandwichError:
            x_true = None
        comp = compare_with_truth(ident.model, rec.truth, rec.u, rec.y,
                                  n_train=ident.n_train, x_true=x_true)
        footer = [f'against the model recorded in the bag ({rec.truth.name}): {line}'
                  for line in comp.lines()]
    header = [(f'Identified by `sandwich identify {args.bag} --orders {n1} {n2}` from '
               f'{rec.topic} ({rec.joint}), samples {rec.first} … '
               f'{rec.first + rec.u.shape[0] - 1}'),
              'Method: key-term separation (Dong & Tan 2011); see sandwich_estimator/identify.py']
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(model_file_text(ident, header=header, footer=footer), encoding='utf-8')
    except OSError as err:
        msg = f'{out}: cannot write the model file: {err}'
        raise ConfigError(msg) from err
    for line in [*ident.summary(), *footer]:
        print(line)
    print(f'wrote {out} ({ident.seconds:.1f} s)')
    return 0
