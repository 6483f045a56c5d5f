"""``pf``: a particle filter over (x, v[k−1], o[k−1]) — the near-optimal yardstick.

It sees only u and y and simulates the plant's own rule (DESIGN §1, including the Δo
condition) for every particle, so with enough particles it approaches the Bayesian optimum
that no practical filter can beat on average; the gap oracle → pf is what not knowing the
zones costs, the gap pf → a practical filter what that filter's approximations cost.

Per sample k (the DESIGN §2 order):

1. weights ``log w += log N(y_k; C x, S)`` (log space; no change if y_k is missing);
2. outputs from the weighted particles: x̂ = Σ w x, P = Σ w (x − x̂)(x − x̂)ᵀ (+ P2, below),
   v̂ = Σ w v, zone = the zone with the largest total weight; ESS = 1/Σw²;
3. systematic resampling when ESS < ``resample_threshold`` · N;
4. propagation: each particle's zone and v[k] from its own (o, o[k−1], v[k−1]), then
   ``x1' = A11 x1 + B11 u + w1``, ``x2' = A22 x2 + B22 v[k] + w2`` (w ~ N(0, Q)).

Rao-Blackwellisation (``rao_blackwell=True``, the default).  Given a particle's x1 path,
its o, v path is fixed and x2 is linear-Gaussian, so x2 need not be sampled: each particle
carries the Kalman mean of x2 and all share one covariance P2 (A22, C2, Q and R are the
same for all), with ``w2 | w1 ~ N(Q21 Q11⁻¹ w1, Q22 − Q21 Q11⁻¹ Q12)``; the weight is the
marginal likelihood ``N(y_k; C2 m2, C2 P2 C2ᵀ + R)``.  That is the same particle filter
with lower Monte Carlo variance.  ``rao_blackwell=False`` is the plain bootstrap filter
over the whole (x, v[k−1], o[k−1]).

Initialisation.  With the models' P0 = 1e6·I a bootstrap prior would put almost every
particle millions of units from the truth.  So for the first ``init_samples`` samples the
filter runs the ``imm`` estimator (a Gaussian-mixture filter over the same augmented
state) and reports its outputs; after that sample's update it draws the particles from the
imm's predicted mixture over s[k+1] = [x; v[k]; o[k]] with every covariance multiplied by
``init_inflation`` (so the particle prior is wider than the imm's, never narrower), and
runs as a particle filter from then on.  The default (50 samples) is long enough for the
imm's covariance to shrink from 1e6 to the noise level on the built-in models and well
inside the evaluation's 200-sample burn-in.  The random generator is seeded (``seed``).

Cost.  Every step is a fixed number of numpy operations on arrays of N, so the time per
step is about 0.1 ms + 0.09 ms per 1000 particles (2 000: 0.22 ms, 10 000: 0.94 ms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .augmented import AugmentedConfig
from .errors import ConfigError
from .filters import FilterConfig, StepResult, Truth, _missing
from .imm import IMMEstimator, IMMRunResult, run_with_probabilities
from .model import SandwichModel


@dataclass(frozen=True)
class ParticleConfig(AugmentedConfig):
    """:class:`AugmentedConfig` plus the particle filter's options.

    particles: N; seed: of the filter's own random generator; resample_threshold: resample
    when ESS < threshold·N; init_samples: samples run by the imm before the particles are
    drawn (≥ 1); init_inflation: covariance factor for that draw (≥ 1); rao_blackwell: carry
    x2 per particle as a Kalman mean (shared covariance) instead of sampling it.
    """

    particles: int = 10000
    seed: int | None = 0
    resample_threshold: float = 0.5
    init_samples: int = 50
    init_inflation: float = 4.0
    rao_blackwell: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.particles, bool) or not isinstance(self.particles, int) or (
                self.particles < 2):
            msg = f'particles: expected an integer ≥ 2, found {self.particles!r}'
            raise ConfigError(msg)
        if not (0.0 <= self.resample_threshold <= 1.0):
            msg = f'resample_threshold: expected a number in [0, 1], found {self.resample_threshold!r}'
            raise ConfigError(msg)
        if isinstance(self.init_samples, bool) or not isinstance(self.init_samples, int) or (
                self.init_samples < 1):
            msg = f'init_samples: expected an integer ≥ 1, found {self.init_samples!r}'
            raise ConfigError(msg)
        if not (math.isfinite(self.init_inflation) and self.init_inflation >= 1.0):
            msg = f'init_inflation: expected a number ≥ 1, found {self.init_inflation!r}'
            raise ConfigError(msg)


def _sqrt_psd(P: np.ndarray) -> np.ndarray:
    """L with L Lᵀ = P for a symmetric PSD P (negative round-off eigenvalues clipped)."""
    evals, evecs = np.linalg.eigh(0.5 * (P + P.T))
    return evecs * np.sqrt(np.clip(evals, 0.0, None))


class ParticleFilter:
    """``pf``: see the module docstring.  After each step, :attr:`zone_probabilities` and
    :attr:`ess` describe the particle cloud; the result of :meth:`run` carries the zone
    probabilities as ``zone_probabilities`` (N, 3)."""

    def __init__(self, model: SandwichModel, config: FilterConfig | None = None) -> None:
        self.name = 'pf'
        self.model = model
        self.config = config if isinstance(config, ParticleConfig) else ParticleConfig(
            **({} if config is None else {k: getattr(config, k) for k in ('Q', 'R', 'x0', 'P0')}))
        cfg = self.config
        self.Q, self.R, self.x0, self.P0 = cfg.resolve(model)
        self.N = cfg.particles
        self._LQ = _sqrt_psd(self.Q)                 # L Lᵀ = Q
        bl = model.backlash
        self._bl = (bl.m1, bl.m2, bl.D1, bl.D2)
        # Rao-Blackwellised x2: given the x1 path, w1 is known and
        # w2 | w1 ~ N(Q21 Q11⁺ w1, Q22 − Q21 Q11⁺ Q12)
        n1 = model.n1
        Q11, Q21, Q22 = self.Q[:n1, :n1], self.Q[n1:, :n1], self.Q[n1:, n1:]
        self._L1 = _sqrt_psd(Q11)                    # L1 L1ᵀ = Q11
        self._Kw = Q21 @ np.linalg.pinv(Q11)         # E[w2 | w1] = Kw w1
        Q2c = Q22 - self._Kw @ Q21.T                 # Q22|1
        self._Q2c = 0.5 * (Q2c + Q2c.T)
        self.reset()

    def reset(self) -> None:
        cfg = self.config
        self.rng = np.random.default_rng(cfg.seed)
        self.imm: IMMEstimator | None = IMMEstimator(self.model, cfg)
        self.X = np.zeros((self.model.n, 0))   # (n, N): particle j is column j
        self.Vp = np.zeros(0)                  # v[k−1] per particle
        self.Op = np.zeros(0)                  # o[k−1] per particle
        self.logw = np.zeros(0)
        self.P2 = np.zeros((self.model.n2, self.model.n2))  # shared x2 covariance (RB)
        self.zone_probabilities = np.array([0.0, 1.0, 0.0])
        self.ess = float(self.N)
        self.resamples = 0
        self.k = 0

    @property
    def weights(self) -> np.ndarray:
        """The normalised particle weights (N,)."""
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    # ------------------------------------------------------------------------------------
    def _draw_from_imm(self, imm: IMMEstimator) -> None:
        """Particles from the imm's predicted mixture over [x; v[k−1]; o[k−1]] (inflated)."""
        n, N = self.model.n, self.N
        lws = np.array([c[0] for c in imm.comps])
        w = np.exp(lws - lws.max())
        w /= w.sum()
        which = self.rng.choice(len(w), size=N, p=w)
        S = np.empty((n + 2, N))
        for j, (_, mu, P) in enumerate(imm.comps):
            sel = which == j
            L = _sqrt_psd(self.config.init_inflation * P)
            S[:, sel] = mu[:, None] + L @ self.rng.standard_normal((n + 2, int(sel.sum())))
        self.X = np.ascontiguousarray(S[:n])
        self.Vp = S[n].copy()
        self.Op = S[n + 1].copy()
        self.logw = np.zeros(N)
        self.P2 = np.zeros((self.model.n2, self.model.n2))   # x2 drawn: known per particle

    def step(self, u: float, y: float | None, truth: Truth | None = None) -> StepResult:
        if self.imm is not None:
            res = self.imm.step(u, y)
            self.zone_probabilities = self.imm.zone_probabilities.copy()
            self.k += 1
            if self.k >= self.config.init_samples:
                self._draw_from_imm(self.imm)
                self.imm = None
            return res
        m = self.model
        m1, m2, D1, D2 = self._bl
        X = self.X                   # (n, N): x1 sampled; x2 sampled or (RB) its mean
        n1 = m.n1
        rb = self.config.rao_blackwell
        P2 = self.P2
        C2 = m.C2
        # prior predictive (innovation, S) from the current weights
        w = self.weights
        yp = C2 @ X[n1:]                                     # C x per particle
        y_mean = float(w @ yp)
        S2 = float(C2 @ P2 @ C2) + self.R if rb else self.R  # per-particle S (shared)
        S = float(w @ (yp - y_mean) ** 2) + S2               # S = Var[C x] + E[S_i]
        # 1. weights × likelihood (and, RB, the Kalman update of every x2 mean)
        if not _missing(y):
            assert y is not None
            nu = float(y) - y_mean
            nus = float(y) - yp                              # ν_i = y − C x_i
            logw = self.logw - (0.5 / S2) * nus * nus        # log w += log N(y; C x_i, S)
            if rb:
                K2 = P2 @ C2 / S2                            # K = P2 C2ᵀ / S
                X = X.copy()
                X[n1:] += K2[:, None] * nus                  # m2 += K ν_i
                IKC = np.eye(m.n2) - np.outer(K2, C2)
                P2 = IKC @ P2 @ IKC.T + self.R * np.outer(K2, K2)  # Joseph form
                P2 = 0.5 * (P2 + P2.T)
            w = np.exp(logw - logw.max())
            w /= w.sum()
            updated = True
        else:
            nu = math.nan
            updated = False
        # 2. outputs
        x_hat = X @ w                                        # x̂ = Σ w x
        dev = X - x_hat[:, None]
        P = (dev * w) @ dev.T                                # P = Σ w (x − x̂)(x − x̂)ᵀ
        if rb:
            P[n1:, n1:] += P2                                # + the shared x2 covariance
        P = 0.5 * (P + P.T)
        o = m.C1 @ X[:n1]                                    # o = C1 x1 per particle
        Vp = self.Vp
        rising = o >= self.Op                                # Δo ≥ 0
        up = rising & (o > Vp / m1 + D1)                     # zone 1
        down = ~rising & (o < Vp / m2 - D2)                  # zone 3
        v = np.where(up, m1 * (o - D1), np.where(down, m2 * (o + D2), Vp))
        p_up, p_down = float(w @ up), float(w @ down)
        probs = np.array([p_up, max(0.0, 1.0 - p_up - p_down), p_down])
        self.zone_probabilities = probs
        zone = int(np.argmax(probs)) + 1
        v_hat = float(w @ v)
        self.ess = 1.0 / float(w @ w)
        # 3. systematic resampling
        if self.ess < self.config.resample_threshold * self.N:
            positions = (self.rng.random() + np.arange(self.N)) / self.N
            cdf = np.cumsum(w)
            cdf[-1] = 1.0
            idx = np.searchsorted(cdf, positions)
            X, v, o = X[:, idx], v[idx], o[idx]
            self.logw = np.zeros(self.N)
            self.resamples += 1
        else:
            self.logw = np.log(np.maximum(w, 1e-300))
        # 4. propagation x' = A_i x + B u + η_i + w, written as x2' = A22 x2 + B22 v[k]
        Xn = np.empty_like(X)
        Xn[:n1] = m.A11 @ X[:n1] + (m.B11 * u)[:, None]      # x1' = A11 x1 + B11 u
        Xn[n1:] = m.A22 @ X[n1:] + m.B22[:, None] * v        # x2' = A22 x2 + B22 v[k]
        if rb:
            w1 = self._L1 @ self.rng.standard_normal((n1, self.N))   # w1 ~ N(0, Q11)
            Xn[:n1] += w1
            Xn[n1:] += self._Kw @ w1                         # + E[w2 | w1]
            P2 = m.A22 @ P2 @ m.A22.T + self._Q2c            # P2' = A22 P2 A22ᵀ + Q22|1
        else:
            Xn += self._LQ @ self.rng.standard_normal((m.n, self.N))  # w ~ N(0, Q)
        self.X, self.Vp, self.Op, self.P2 = Xn, v, o, P2
        self.k += 1
        return StepResult(x_hat, P, zone, v_hat, nu, S, updated)

    def run(self, u: np.ndarray, y: np.ndarray, truth: Any = None) -> IMMRunResult:
        """Step through a whole sequence; the result carries ``zone_probabilities`` (N, 3)."""
        return run_with_probabilities(self, u, y)


def make_pf(model: SandwichModel, config: FilterConfig | None = None) -> ParticleFilter:
    """Factory for :data:`sandwich_estimator.filters.ESTIMATORS`."""
    return ParticleFilter(model, config)
