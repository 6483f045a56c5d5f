"""Fixed-interval (Rauch–Tung–Striebel) smoothing over the switched model (numpy only).

For post-experiment analysis: a forward pass of ``mkf`` or ``mkf_aug`` stores, per sample,
the posterior x̂[k|k], P[k|k], the zone i_k it chose and the prediction x̂[k+1|k],
P[k+1|k] it made with ``A_{i_k}`` (``F_{i_k}`` for the augmented state).  With that zone
sequence fixed the model is linear, and the backward pass is the RTS smoother::

    G_k     = P[k|k] A_kᵀ P[k+1|k]⁻¹  = C_kᵀ P[k+1|k]⁻¹,   C_k = Cov(x[k+1], x[k] | y_0..k)
    x̂s[k]   = x̂[k|k] + G_k (x̂s[k+1] − x̂[k+1|k])
    Ps[k]   = P[k|k] + G_k (Ps[k+1] − P[k+1|k]) G_kᵀ

starting from x̂s[N−1] = x̂[N−1|N−1].  ``filter='imm'`` runs the same backward pass as a
Gaussian (assumed-density) smoother over the imm's augmented state: x̂[k|k], x̂[k+1|k] are
its mixtures collapsed to one Gaussian and C_k = Σ_i π_i (F_i P_i + μ'_i (μ_i − μ)ᵀ) is
the exact cross-covariance of that mixture step, so no zone is ever forced.

The paper's other filters smooth the same way: ``mkf_paper`` (its skipped updates are
predict-only steps of the same switched model) and ``kf`` (one linear model, A21 = B22 C1).
The particle filter ``pf`` has no smoother here (a particle smoother is another method).

The result is a :class:`RunResult` whose ``x``, ``P`` and ``v`` are the smoothed ones;
``zone``, ``innovation``, ``innovation_var`` and ``updated`` are the forward filter's.

The forward pass is recorded by a :class:`Trace`, which an
:class:`~sandwich_estimator.pipeline.EstimationPipeline` keeps too (``sandwich estimate
--smooth``): there the record is of the steps the filter actually took — the
predict-only steps that fill a gap and those of rejected samples included, a prior
inflated by the innovation gate as inflated — and a re-initialisation (a long silence,
an unhealthy filter) ends one smoothing interval and starts the next, since the filter
itself carried nothing across it.  Memory: the record holds per step x̂[k|k], P[k|k],
x̂[k+1|k], P[k+1|k] (and, for imm, the cross-covariance) over the filter's state of
dimension d (n, n + 1 for mkf_aug, n + 2 for imm): (2d + 2d² (+ d²)) · 8 bytes, 0.33 kB
for the 4-state xaxis mkf, 0.97 kB for its imm; a 1 h bag at 50 Hz (180 000 samples)
needs about 60 MB resp. 175 MB, and the smoothed result another (d + d²) · 8 bytes per step
(``sandwich estimate --smooth``, which also holds the online estimates until the end,
measured ≈ 1 kB per sample for mkf, ≈ 1.9 kB for imm).

Measured (issue 7, 5 seeds): below its own online filter on every DESIGN §2 row, by 24–30 %
on the xaxis rows (mkf_aug, imm) but only 0.2 % on paper_sim Q = 1e-6·I, R = 1e-4: there
x1 is unobserved and x2 is driven by noise the future measurements barely reveal; even
the oracle's own RTS smoother gains only about 0.3 % there.
"""

from __future__ import annotations

import itertools
from typing import Any, NamedTuple

import numpy as np

from .augmented import AugmentedConfig, AugmentedMKF
from .errors import ConfigError
from .filters import (
    SMOOTHABLE,
    FilterConfig,
    RunResult,
    StepResult,
    SwitchedKalmanFilter,
)
from .imm import IMMEstimator
from .model import ZONE_DOWN, ZONE_UP, SandwichModel


def rts(x_post: np.ndarray, P_post: np.ndarray, x_pred: np.ndarray, P_pred: np.ndarray,
        cross: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (Gaussian) RTS backward pass.

    ``x_post[k]``, ``P_post[k]``: x̂[k|k], P[k|k]; ``x_pred[k]``, ``P_pred[k]``: x̂[k+1|k],
    P[k+1|k]; ``cross[k]``: Cov(x[k+1], x[k] | y_0..k), which is ``A_k P[k|k]`` for a linear
    step with transition A_k.  Returns (x̂s, Ps).
    """
    N = x_post.shape[0]
    xs = x_post.copy()
    Ps = P_post.copy()
    for k in range(N - 2, -1, -1):
        AP = cross[k]                                            # A_k P[k|k]
        try:
            G = np.linalg.solve(P_pred[k], AP).T                 # G = P Aᵀ P[k+1|k]⁻¹
        except np.linalg.LinAlgError:
            G = (np.linalg.pinv(P_pred[k]) @ AP).T
        xs[k] = x_post[k] + G @ (xs[k + 1] - x_pred[k])          # x̂s = x̂ + G (x̂s' − x̂⁻)
        Pk = P_post[k] + G @ (Ps[k + 1] - P_pred[k]) @ G.T       # Ps = P + G (Ps' − P⁻) Gᵀ
        Ps[k] = 0.5 * (Pk + Pk.T)
    return xs, Ps


def smoother_kind(estimator: Any) -> str:
    """``linear`` (the paper's filters), ``aug`` (mkf_aug) or ``imm``; ConfigError otherwise."""
    if type(estimator) is SwitchedKalmanFilter and estimator.name in ('mkf', 'mkf_paper', 'kf'):
        return 'linear'
    if type(estimator) is AugmentedMKF:
        return 'aug'
    if type(estimator) is IMMEstimator:
        return 'imm'
    name = getattr(estimator, 'name', type(estimator).__name__)
    msg = f'filter: expected one of {", ".join(SMOOTHABLE)} for smoothing, found {name!r}'
    raise ConfigError(msg)


class _Column:
    """A growing stack of equal-shape rows (capacity doubled as needed)."""

    def __init__(self, shape: tuple[int, ...], dtype: Any = float) -> None:
        self.data = np.empty((64, *shape), dtype=dtype)
        self.size = 0

    def append(self, value: Any) -> None:
        if self.size == self.data.shape[0]:
            grown = np.empty((2 * self.size, *self.data.shape[1:]), dtype=self.data.dtype)
            grown[:self.size] = self.data
            self.data = grown
        self.data[self.size] = value
        self.size += 1

    def view(self) -> np.ndarray:
        return self.data[:self.size]

    def __getstate__(self) -> dict[str, Any]:
        return {'data': self.data[:self.size].copy(), 'size': self.size}


class Smoothed(NamedTuple):
    """Smoothed estimates of the output steps of a :class:`Trace` (one row per output)."""

    x: np.ndarray       #: (M, n) x̂[k|N−1]
    P: np.ndarray       #: (M, n, n) P[k|N−1]
    v: np.ndarray       #: (M,) v̂_k from the smoothed states (see :func:`smooth`)


class Trace:
    """The forward pass as the RTS backward pass needs it, recorded step by step.

    :meth:`step` after every estimator step that stands (``output=False`` for a
    predict-only step that fills a gap: it is smoothed through, but has no row in the
    result), :meth:`reset` after every re-initialisation of the estimator (the next step
    starts a new smoothing interval), :meth:`prior_changed` when the prior x̂[k+1|k],
    P[k+1|k] left by the last step was changed before the next one used it (the
    innovation gate's inflation).  :meth:`smoothed` runs the backward pass over each
    interval.  Memory: see the module docstring.
    """

    def __init__(self, estimator: Any) -> None:
        self.kind = smoother_kind(estimator)
        self.estimator = estimator
        m = estimator.model
        self.model: SandwichModel = m
        n = m.n
        d = {'linear': n, 'aug': n + 1, 'imm': n + 2}[self.kind]
        self.d = d
        self.x_post = _Column((d,))
        self.P_post = _Column((d, d))
        self.x_pred = _Column((d,))
        self.P_pred = _Column((d, d))
        self.cross = _Column((d, d)) if self.kind == 'imm' else None
        self.zone = _Column((), np.int8)
        self.v = _Column(())
        self.output = _Column((), bool)
        self.starts = [0]           # step indices where a smoothing interval begins
        self._fresh = True          # no step since the last reset

    @property
    def steps(self) -> int:
        return self.x_post.size

    def reset(self) -> None:
        """The estimator was re-initialised: the next step starts a new interval."""
        if not self._fresh:
            self.starts.append(self.steps)
        self._fresh = True

    def step(self, result: StepResult, output: bool = True) -> None:
        """Record the step that just stood (its result, the estimator's state after it)."""
        est = self.estimator
        if self.kind == 'linear':
            self.x_post.append(result.x)                       # x̂[k|k]
            self.P_post.append(result.P)                       # P[k|k]
        elif self.kind == 'aug':
            self.x_post.append(est.z_post)                     # ẑ[k|k] = [x̂; v̂[k−1]]
            self.P_post.append(est.P_post)
        else:
            self.x_post.append(est.s_post)                     # collapsed posterior mixture
            self.P_post.append(est.P_s_post)
            self.cross.append(est.cross_cov)                   # type: ignore[union-attr]
        x_pred, P_pred = est.prior                             # x̂[k+1|k], P[k+1|k]
        self.x_pred.append(x_pred)
        self.P_pred.append(P_pred)
        self.zone.append(result.zone)
        self.v.append(result.v)
        self.output.append(output)
        self._fresh = False

    def prior_changed(self) -> None:
        """The prior left by the last step was changed (inflated): record it as used."""
        if self._fresh:             # the initial prior: the backward pass never reads it
            return
        x_pred, P_pred = self.estimator.prior
        self.x_pred.data[self.steps - 1] = x_pred
        self.P_pred.data[self.steps - 1] = P_pred

    def _cross(self, a: int, b: int) -> np.ndarray:
        """Cov(s[k+1], s[k] | y_0..k) for steps a … b−1: F_{i_k} P[k|k] for a linear step."""
        if self.cross is not None:
            return self.cross.view()[a:b]
        m = self.model
        zone = self.zone.view()[a:b].astype(np.intp)
        P = self.P_post.view()[a:b]
        if self.kind == 'aug':
            table = self.estimator.aug.F                        # F_i (index 0 unused)
        else:
            table = np.zeros((4, m.n, m.n))
            table[0] = m.A_kf                                   # kf: zone 0, A21 = B22 C1
            for i in (1, 2, 3):
                table[i] = m.A[i]                               # A_i
        return np.matmul(table[zone], P)                        # A_{i_k} P[k|k]

    def smoothed(self) -> Smoothed:
        """The backward pass over each interval; the rows of the output steps."""
        m = self.model
        n = m.n
        N = self.steps
        xs = np.empty((N, self.d))
        Ps = np.empty((N, self.d, self.d))
        v = np.empty(N)
        bl = m.backlash
        zone_all = self.zone.view()
        v_filter = self.v.view()
        bounds = [*self.starts, N] if N else [0]
        for a, b in itertools.pairwise(bounds):
            if b <= a:
                continue
            xs[a:b], Ps[a:b] = rts(self.x_post.view()[a:b], self.P_post.view()[a:b],
                                   self.x_pred.view()[a:b], self.P_pred.view()[a:b],
                                   self._cross(a, b))
            if self.kind == 'linear':
                o_s = xs[a:b, :m.n1] @ m.C1
                if self.estimator.name == 'kf':
                    v[a:b] = o_s                                # v = o: the backlash ignored
                    continue
                # v from the smoothed ô and the forward zones: m1 (ô − D1) | v[k−1] | m2 (ô + D2)
                v_prev = 0.0
                for k in range(b - a):
                    z = int(zone_all[a + k])
                    v_prev = (bl.m1 * (o_s[k] - bl.D1) if z == ZONE_UP else
                              bl.m2 * (o_s[k] + bl.D2) if z == ZONE_DOWN else v_prev)
                    v[a + k] = v_prev
            else:
                # v[k] is the augmented state v[k] of step k+1; the interval's last: the filter's
                v[a:b - 1] = xs[a + 1:b, n]
                v[b - 1] = v_filter[b - 1]
        out = self.output.view()
        return Smoothed(xs[out, :n].copy(), Ps[out][:, :n, :n].copy(), v[out].copy())


def smooth(model: SandwichModel, u: np.ndarray, y: np.ndarray, filter: str = 'mkf',
           config: FilterConfig | None = None) -> RunResult:
    """Fixed-interval smoothed estimates of a whole sequence (see the module docstring).

    ``filter``: ``mkf``, ``mkf_paper``, ``kf`` (the paper's filters: v̂ from the smoothed
    ô and the forward zones), ``mkf_aug`` (v[k−1] as a state, so it is smoothed too) or
    ``imm`` (the Gaussian smoother over the imm's collapsed mixtures).  ``config`` goes to
    the filter.  Missing measurements (NaN) are predict-only steps.
    """
    if filter not in SMOOTHABLE:
        msg = f'filter: expected one of {", ".join(SMOOTHABLE)} for smoothing, found {filter!r}'
        raise ConfigError(msg)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        msg = f'smooth: expected u and y of the same shape (N,), found {u.shape} and {y.shape}'
        raise ValueError(msg)
    N = u.shape[0]
    n = model.n
    est: Any
    if filter in ('mkf', 'mkf_paper', 'kf'):
        est = SwitchedKalmanFilter(model, filter, config)
    elif filter == 'mkf_aug':
        est = AugmentedMKF(model, config if config is not None else AugmentedConfig())
    else:
        est = IMMEstimator(model, config)
    if N == 0:
        return est.run(u, y)
    trace = Trace(est)
    steps = []
    for k in range(N):
        res = est.step(float(u[k]), float(y[k]))
        trace.step(res)
        steps.append(res)
    filt = RunResult.stack(steps, n)
    sm = trace.smoothed()
    return RunResult(x=sm.x, P=sm.P, zone=filt.zone, v=sm.v, innovation=filt.innovation,
                     innovation_var=filt.innovation_var, updated=filt.updated)
