"""``mkf_aug``: the switched-model Kalman filter with v[k−1] as an extra state (numpy only).

The MKF of eq. (13) carries the backlash output v̂[k−1] as a plain number, so an error in it
is never corrected: in the memory zone the prediction ``x2[k+1] = A22 x2[k] + B22 v[k−1]``
keeps using the wrong value until the next linear zone.  Here v[k−1] is state number n+1,

    z[k] = [x[k]; v[k−1]],

with its own small process noise q_v, so the innovations correct it.  Per zone i (chosen
from the estimate exactly as in the MKF) the augmented dynamics are linear:

    zone 1 (up):     v[k] = m1 (C1 x1[k] − D1)
    zone 2 (memory): v[k] = v[k−1]
    zone 3 (down):   v[k] = m2 (C1 x1[k] + D2)
    x1[k+1] = A11 x1[k] + B11 u[k] + w1,  x2[k+1] = A22 x2[k] + B22 v[k] + w2,  v' = v[k] + w_v

i.e. ``z[k+1] = F_i z[k] + G u[k] + c_i + w``, ``w ~ N(0, blockdiag(Q, q_v))``, which is
DESIGN §1's ``x2[k+1] = A22 x2[k] + B22 v[k]`` with v[k] written through the state.

The default q_v is 0.01 × the mean diagonal of Q (tuned on the DESIGN §2 rows: 0 to 0.01
are equal within 0.1 %, 0.1 costs up to 0.5 %, 1 up to 8 %).  Measured (5 seeds): 1.07–1.17 ×
oracle on the xaxis rows (mkf 1.35–1.41), 1.01–1.04 on paper_sim.

This module also holds the augmented-model algebra that ``imm``, ``pf`` and the smoother
share (:class:`AugmentedModel`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError
from .filters import (
    FilterConfig,
    RunResult,
    StepResult,
    Truth,
    _missing,
    innovation,
    kalman_predict,
    kalman_update,
)
from .model import ZONE_DOWN, ZONE_MEMORY, ZONE_UP, ZONES, SandwichModel, backlash_step

#: default q_v relative to the mean diagonal of the filter's Q (tuned on the DESIGN §2 rows)
DEFAULT_QV_FACTOR = 0.01


def _nonneg(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value >= 0):
        msg = f'{key}: expected a finite number ≥ 0, found {value!r}'
        raise ConfigError(msg)
    return float(value)


@dataclass(frozen=True)
class AugmentedConfig(FilterConfig):
    """:class:`~sandwich_estimator.filters.FilterConfig` plus the options of v as a state.

    q_v: process-noise variance of v[k−1] (None: ``DEFAULT_QV_FACTOR`` × mean diag Q);
    P0_v: initial variance of v[−1] (None: ((m1 D1 + m2 D2) / 2)², the band's half width);
    v0: initial v̂[−1] (DESIGN §2: 0).
    """

    q_v: float | None = None
    P0_v: float | None = None
    v0: float = 0.0

    def resolve_v(self, model: SandwichModel, Q: np.ndarray) -> tuple[float, float, float]:
        """(q_v, P0_v, v0) with the defaults filled in."""
        bl = model.backlash
        q_v = (DEFAULT_QV_FACTOR * float(np.mean(np.diag(Q))) if self.q_v is None
               else _nonneg(self.q_v, 'q_v'))
        P0_v = (((bl.m1 * bl.D1 + bl.m2 * bl.D2) / 2.0) ** 2 if self.P0_v is None
                else _nonneg(self.P0_v, 'P0_v'))
        if isinstance(self.v0, bool) or not isinstance(self.v0, (int, float)) or not math.isfinite(
                self.v0):
            msg = f'v0: expected a finite number, found {self.v0!r}'
            raise ConfigError(msg)
        return q_v, P0_v, float(self.v0)


class AugmentedModel:
    """The per-zone linear maps of the augmented state ``s = [x; v[k−1]; o[k−1]]``.

    ``with_o=False`` drops o[k−1] (``mkf_aug``'s state ``[x; v[k−1]]``).  For zone i:

    * ``F[i]``, ``c[i]``: ``s[k+1] = F_i s[k] + G u[k] + c_i`` (noise-free part)
    * ``h[i]``, ``d[i]``: the backlash output ``v[k] = h_i · s[k] + d_i``
    * ``G``: the input column ``[B11; 0; 0 (; 0)]``
    * ``forms``: the linear forms whose signs decide the zone (DESIGN §1)::

        a = C1 x1 − v[k−1]/m1 − D1     zone 1 needs a > 0 and b ≥ 0
        b = C1 x1 − o[k−1]             (Δo)
        c = C1 x1 − v[k−1]/m2 + D2     zone 3 needs c < 0 and b < 0
    """

    def __init__(self, model: SandwichModel, *, with_o: bool = True) -> None:
        m = model
        bl = m.backlash
        n, n1 = m.n, m.n1
        self.model = model
        self.n = n
        self.iv = n                              # index of v[k−1]
        self.io = n + 1 if with_o else -1        # index of o[k−1]
        d = n + 2 if with_o else n + 1
        self.dim = d
        o_row = np.zeros(d)
        o_row[:n1] = m.C1                        # o = C1 x1
        self.o_row = o_row
        F = np.zeros((4, d, d))
        c = np.zeros((4, d))
        h = np.zeros((4, d))
        dd = np.zeros(4)
        # v[k] = h_i · s + d_i
        h[ZONE_UP] = bl.m1 * o_row               # zone 1: v = m1 (o − D1)
        dd[ZONE_UP] = -bl.m1 * bl.D1
        h[ZONE_MEMORY, self.iv] = 1.0            # zone 2: v = v[k−1]
        h[ZONE_DOWN] = bl.m2 * o_row             # zone 3: v = m2 (o + D2)
        dd[ZONE_DOWN] = bl.m2 * bl.D2
        for i in ZONES:
            F[i, :n1, :n1] = m.A11                               # x1' = A11 x1 (+ B11 u)
            F[i, n1:n, n1:n] = m.A22                             # x2' = A22 x2 + B22 v[k]
            F[i, n1:n, :] += np.outer(m.B22, h[i])
            c[i, n1:n] = m.B22 * dd[i]
            F[i, self.iv, :] = h[i]                              # v' = v[k]
            c[i, self.iv] = dd[i]
            if with_o:
                F[i, self.io, :] = o_row                         # o' = C1 x1
        G = np.zeros(d)
        G[:n1] = m.B11
        Cy = np.zeros(d)
        Cy[:n] = m.C                                             # y = C x
        self.F, self.c, self.h, self.d, self.G, self.Cy = F, c, h, dd, G, Cy
        if with_o:
            fa = o_row.copy()
            fa[self.iv] = -1.0 / bl.m1
            fb = o_row.copy()
            fb[self.io] = -1.0
            fc = o_row.copy()
            fc[self.iv] = -1.0 / bl.m2
            self.form_a, self.form_a0 = fa, -bl.D1
            self.form_b, self.form_b0 = fb, 0.0
            self.form_c, self.form_c0 = fc, bl.D2
        for arr in (F, c, h, dd, G, Cy, o_row):
            arr.setflags(write=False)

    def Q_aug(self, Q: np.ndarray, q_v: float, q_o: float = 0.0) -> np.ndarray:
        """blockdiag(Q, q_v (, q_o))."""
        out = np.zeros((self.dim, self.dim))
        out[:self.n, :self.n] = Q
        out[self.iv, self.iv] = q_v
        if self.io >= 0:
            out[self.io, self.io] = q_o
        return out


class AugmentedMKF:
    """``mkf_aug``: the MKF (update every sample, zone from the estimate) with v[k−1] as a state.

    Between samples it holds the prior ẑ[k|k−1] = [x̂; v̂[k−1]], its covariance and ô[k−1].
    ``StepResult.x``/``.P`` are the marginal over the n plant states; the augmented
    posterior is in :attr:`z_post` / :attr:`P_post` after each step.
    """

    def __init__(self, model: SandwichModel, config: FilterConfig | None = None) -> None:
        self.name = 'mkf_aug'
        self.model = model
        self.config = config if config is not None else AugmentedConfig()
        self.Q, self.R, self.x0, self.P0 = self.config.resolve(model)
        aug_cfg = self.config if isinstance(self.config, AugmentedConfig) else AugmentedConfig()
        self.q_v, self.P0_v, self.v0 = aug_cfg.resolve_v(model, self.Q)
        self.aug = AugmentedModel(model, with_o=False)
        self.Qa = self.aug.Q_aug(self.Q, self.q_v)
        self.reset()

    def reset(self) -> None:
        """Back to ẑ[0|−1] = [x̂0; v0], P = blockdiag(P0, P0_v), ô[−1] = C1 x̂1[0|−1]."""
        m = self.model
        n = m.n
        self.z = np.concatenate([self.x0, [self.v0]])
        self.Pz = np.zeros((n + 1, n + 1))
        self.Pz[:n, :n] = self.P0
        self.Pz[n, n] = self.P0_v
        self.o_prev = float(m.C1 @ self.x0[:m.n1])
        self.z_post = self.z.copy()
        self.P_post = self.Pz.copy()
        self.k = 0

    @property
    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """ẑ[k|k−1], P[k|k−1] (augmented) for the next sample k."""
        return self.z.copy(), self.Pz.copy()

    def step(self, u: float, y: float | None, truth: Truth | None = None) -> StepResult:
        m = self.model
        bl = m.backlash
        aug = self.aug
        n = m.n
        z, P = self.z, self.Pz
        # 1. the update with y_k (every sample, Joseph form), y = [C 0] z
        if not _missing(y):
            assert y is not None
            z, P, nu, S = kalman_update(z, P, float(y), aug.Cy, self.R)
            updated = True
        else:
            nu, S = math.nan, innovation(z, P, 0.0, aug.Cy, self.R)[1]
            updated = False
        # 2. zone i_k and v̂_k from ô = C1 x̂1[k|k], ô[k−1], v̂[k−1] = ẑ_{n+1}
        o = float(m.C1 @ z[:m.n1])
        zone, v = backlash_step(o, self.o_prev, float(z[n]), bl.m1, bl.m2, bl.D1, bl.D2)
        self.z_post, self.P_post = z.copy(), P.copy()
        result = StepResult(z[:n].copy(), P[:n, :n].copy(), zone, v, nu, S, updated)
        # 3. the prediction ẑ[k+1|k] = F_i ẑ + G u + c_i, P = F_i P F_iᵀ + blockdiag(Q, q_v)
        self.z, self.Pz = kalman_predict(z, P, aug.F[zone], aug.G * u + aug.c[zone], self.Qa)
        self.zone = zone
        self.o_prev = o
        self.k += 1
        return result

    def run(self, u: np.ndarray, y: np.ndarray, truth: Any = None) -> RunResult:
        """Step through a whole sequence from the current state."""
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != y.shape or u.ndim != 1:
            msg = f'run: expected u and y of the same shape (N,), found {u.shape} and {y.shape}'
            raise ValueError(msg)
        steps = [self.step(float(uk), float(yk)) for uk, yk in zip(u, y)]
        return RunResult.stack(steps, self.model.n)


def make_mkf_aug(model: SandwichModel, config: FilterConfig | None = None) -> AugmentedMKF:
    """Factory for :data:`sandwich_estimator.filters.ESTIMATORS`."""
    return AugmentedMKF(model, config)


__all__ = [
    'DEFAULT_QV_FACTOR',
    'ZONE_DOWN',
    'ZONE_MEMORY',
    'ZONE_UP',
    'AugmentedConfig',
    'AugmentedMKF',
    'AugmentedModel',
    'make_mkf_aug',
]
