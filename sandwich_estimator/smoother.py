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

The result is a :class:`RunResult` whose ``x``, ``P`` and ``v`` are the smoothed ones;
``zone``, ``innovation``, ``innovation_var`` and ``updated`` are the forward filter's.

Measured (issue 7, 5 seeds): below its own online filter on every DESIGN §2 row, by 24–30 %
on the xaxis rows (mkf_aug, imm) but only 0.2 % on paper_sim Q = 1e-6·I, R = 1e-4: there
x1 is unobserved and x2 is driven by noise the future measurements barely reveal; even
the oracle's own RTS smoother gains only about 0.3 % there.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .augmented import AugmentedConfig, AugmentedMKF
from .errors import ConfigError
from .filters import FilterConfig, RunResult, SwitchedKalmanFilter
from .imm import IMMEstimator
from .model import ZONE_DOWN, ZONE_UP, SandwichModel

SMOOTHABLE = ('mkf', 'mkf_aug', 'imm')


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


def smooth(model: SandwichModel, u: np.ndarray, y: np.ndarray, filter: str = 'mkf',
           config: FilterConfig | None = None) -> RunResult:
    """Fixed-interval smoothed estimates of a whole sequence (see the module docstring).

    ``filter``: ``mkf`` (the switched model, v̂ a tracked number), ``mkf_aug`` (v[k−1] as
    a state, so it is smoothed too) or ``imm`` (the Gaussian smoother over the imm's
    collapsed mixtures).  ``config`` goes to the filter.  Missing measurements (NaN) are
    predict-only steps.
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
    if filter == 'mkf':
        est = SwitchedKalmanFilter(model, 'mkf', config)
    elif filter == 'mkf_aug':
        est = AugmentedMKF(model, config if config is not None else AugmentedConfig())
    else:
        est = IMMEstimator(model, config)
    if N == 0:
        return est.run(u, y)
    d = {'mkf': n, 'mkf_aug': n + 1, 'imm': n + 2}[filter]
    x_post = np.zeros((N, d))
    P_post = np.zeros((N, d, d))
    x_pred = np.zeros((N, d))
    P_pred = np.zeros((N, d, d))
    cross = np.zeros((N, d, d))     # Cov(x[k+1], x[k] | y_0..k)
    steps = []
    for k in range(N):
        res = est.step(float(u[k]), float(y[k]))
        steps.append(res)
        if filter == 'mkf':
            x_post[k], P_post[k] = res.x, res.P
            cross[k] = model.A[res.zone] @ res.P                       # A_{i_k} P[k|k]
            x_pred[k], P_pred[k] = est.prior
        elif filter == 'mkf_aug':
            x_post[k], P_post[k] = est.z_post, est.P_post
            cross[k] = est.aug.F[res.zone] @ est.P_post                # F_{i_k} P[k|k]
            x_pred[k], P_pred[k] = est.prior
        else:
            x_post[k], P_post[k] = est.s_post, est.P_s_post          # collapsed posterior
            cross[k] = est.cross_cov                                   # Σ_i π_i (F_i P_i + …)
            x_pred[k], P_pred[k] = est.prior                           # collapsed prior
    filt = RunResult.stack(steps, n)
    xs, Ps = rts(x_post, P_post, x_pred, P_pred, cross)
    bl = model.backlash
    if filter == 'mkf':
        # v from the smoothed ô and the forward zones: v = m1 (ô − D1) | v[k−1] | m2 (ô + D2)
        o_s = xs[:, :model.n1] @ model.C1
        v = np.empty(N)
        v_prev = 0.0
        for k in range(N):
            z = int(filt.zone[k])
            v_prev = (bl.m1 * (o_s[k] - bl.D1) if z == ZONE_UP else
                      bl.m2 * (o_s[k] + bl.D2) if z == ZONE_DOWN else v_prev)
            v[k] = v_prev
    else:
        # v[k] is the augmented state of sample k+1; the last one is the filter's
        v = np.concatenate([xs[1:, n], filt.v[-1:]])
    return RunResult(x=xs[:, :n].copy(), P=Ps[:, :n, :n].copy(), zone=filt.zone, v=v,
                     innovation=filt.innovation, innovation_var=filt.innovation_var,
                     updated=filt.updated)
