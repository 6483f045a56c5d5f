"""``imm``: interacting multiple models over the three zones, with state-dependent switching.

The zone is not a Markov chain: it is a deterministic function of the augmented state

    s[k] = [x[k]; v[k−1]; o[k−1]]

through the signs of three linear forms (DESIGN §1)::

    a = C1 x1 − v[k−1]/m1 − D1,   b = C1 x1 − o[k−1] (= Δo),   c = C1 x1 − v[k−1]/m2 + D2
    zone 1: a > 0, b ≥ 0      zone 3: c < 0, b < 0      zone 2: a ≤ 0, b ≥ 0  or  c ≥ 0, b < 0

so a Gaussian belief over s gives each zone's probability as a bivariate-normal quadrant
probability, and the belief *given* the zone as the moments of that Gaussian truncated to
the quadrant (closed form, :func:`quadrant_moments`).  One step for sample k:

1. each component j (the zone i_{k−1} it came from) is updated with y_k; its weight is
   multiplied by its likelihood N(y_k; C x̂_j, S_j) (log space);
2. each updated component is split into the four quadrant pieces above; the zone
   probabilities are ``π_i = Σ_j μ_j P(zone i | j)`` (:attr:`zone_probabilities`);
3. the pieces of each zone are merged (moment matching) into one Gaussian, which is
   predicted through that zone's exact linear map ``s' = F_i s + G u + c_i`` (+ noise).

This is the IMM's interaction/merge cycle with the transition probabilities computed from
the state belief instead of a fixed Markov matrix: a fixed matrix cannot know that the
zone changes when o crosses v[k−1]/m1 + D1.  The outputs: x̂, P the mixture posterior
(marginal over the n plant states), zone = argmax π, v̂ = E[v[k]].  o[−1] = o[0] as in the
plant (so Δo[0] = 0 and zone 3 is impossible at sample 0).

Measured (issue 7, 5 seeds, the six DESIGN §2 rows and two further models): within 0.11 %
of the particle filter with 10 000 particles on every row (1.006–1.165 × oracle), i.e. at
the Bayesian limit within the particle filter's own Monte Carlo spread; where it gives a
zone p ≥ 0.9 that zone is right 93–100 % of the time.

The step runs in C (:mod:`.cimm`, built with the system's compiler on first use) where a
compiler is found: about 6–10 µs per sample in a whole-sequence ``run``, 15–30 µs per
``step`` call, against about 0.5 ms for the numpy step here, which stays the reference and the
fallback (``backend='python'``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .augmented import AugmentedConfig, AugmentedModel
from .filters import FilterConfig, RunResult, StepResult, Truth, _missing
from .model import ZONE_DOWN, ZONE_MEMORY, ZONE_UP, SandwichModel

#: default q_v relative to the mean diagonal of Q (the truth has none; tuned on DESIGN §2)
IMM_QV_FACTOR = 0.0
#: pieces lighter than this (relative mass) are dropped
MIN_MASS = 1e-12

_SQRT2 = math.sqrt(2.0)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)

# Gauss–Legendre nodes/weights on [−1, 1] (half sets; used for bvnu), n = 6, 12, 20
_GL = {
    6: (np.array([0.9324695142031522, 0.6612093864662647, 0.2386191860831970]),
        np.array([0.1713244923791705, 0.3607615730481384, 0.4679139345726904])),
    12: (np.array([0.9815606342467191, 0.9041172563704750, 0.7699026741943050,
                   0.5873179542866171, 0.3678314989981802, 0.1252334085114692]),
         np.array([0.04717533638651177, 0.1069393259953183, 0.1600783285433464,
                   0.2031674267230659, 0.2334925365383547, 0.2491470458134029])),
    20: (np.array([0.9931285991850949, 0.9639719272779138, 0.9122344282513259,
                   0.8391169718222188, 0.7463319064601508, 0.6360536807265150,
                   0.5108670019508271, 0.3737060887154196, 0.2277858511416451,
                   0.07652652113349733]),
         np.array([0.01761400713915212, 0.04060142980038694, 0.06267204833410906,
                   0.08327674157670475, 0.1019301198172404, 0.1181945319615184,
                   0.1316886384491766, 0.1420961093183821, 0.1491729864726037,
                   0.1527533871307259])),
}
_GL_FULL = {key: (np.concatenate([1.0 - x, 1.0 + x]), np.concatenate([w, w]))
            for key, (x, w) in _GL.items()}


def norm_cdf(z: float) -> float:
    """Φ(z) = erfc(−z/√2)/2 (accurate in the lower tail)."""
    return 0.5 * math.erfc(-z / _SQRT2)


def norm_pdf(z: float) -> float:
    """φ(z) = exp(−z²/2)/√(2π)."""
    return _INV_SQRT2PI * math.exp(-0.5 * z * z)


def bvnu(h: float, k: float, r: float) -> float:
    """P(X > h, Y > k) for standard bivariate normal (X, Y) with correlation r.

    The method of Drezner & Wesolowsky (1989), J. Statist. Comput. Simul. 35, 101–107, with
    A. Genz's double-precision changes for |r| near 1 (absolute error ≈ 1e-15).
    """
    if h == math.inf or k == math.inf:
        return 0.0
    if h == -math.inf:
        return 1.0 if k == -math.inf else norm_cdf(-k)
    if k == -math.inf:
        return norm_cdf(-h)
    if r == 0.0:
        return norm_cdf(-h) * norm_cdf(-k)
    two_pi = 2.0 * math.pi
    ar = abs(r)
    x, w = _GL_FULL[6 if ar < 0.3 else 12 if ar < 0.75 else 20]
    hk = h * k
    if ar < 0.925:
        # Φ2 = Φ(−h)Φ(−k) + 1/(2π) ∫₀^{asin r} exp(−(h² + k² − 2hk sin θ)/(2cos²θ)) dθ
        hs = 0.5 * (h * h + k * k)
        asr = 0.5 * math.asin(r)
        sn = np.sin(asr * x)
        bvn = float(np.exp((sn * hk - hs) / (1.0 - sn * sn)) @ w)
        p = bvn * asr / two_pi + norm_cdf(-h) * norm_cdf(-k)
        return min(1.0, max(0.0, p))
    if r < 0.0:
        k = -k
        hk = -hk
    bvn = 0.0
    if ar < 1.0:
        as_ = 1.0 - r * r
        a = math.sqrt(as_)
        bs = (h - k) ** 2
        asr = -0.5 * (bs / as_ + hk)
        c = (4.0 - hk) / 8.0
        d = (12.0 - hk) / 80.0
        if asr > -100.0:
            bvn = a * math.exp(asr) * (1.0 - c * (bs - as_) * (1.0 - d * bs) / 3.0
                                       + c * d * as_ * as_)
        if hk > -100.0:
            b = math.sqrt(bs)
            sp = math.sqrt(two_pi) * norm_cdf(-b / a)
            bvn -= math.exp(-0.5 * hk) * sp * b * (1.0 - c * bs * (1.0 - d * bs) / 3.0)
        a *= 0.5
        xs = (a * x) ** 2
        asr_v = -0.5 * (bs / xs + hk)
        keep = asr_v > -100.0
        if np.any(keep):
            xs = xs[keep]
            sp_v = 1.0 + c * xs * (1.0 + 5.0 * d * xs)
            rs = np.sqrt(1.0 - xs)
            ep = np.exp(-0.5 * hk * xs / (1.0 + rs) ** 2) / rs
            bvn = (a * float((np.exp(asr_v[keep]) * (sp_v - ep)) @ w[keep]) - bvn) / two_pi
        else:
            bvn = -bvn / two_pi
    if r > 0.0:
        bvn += norm_cdf(-max(h, k))
    elif h >= k:
        bvn = -bvn
    else:
        L = norm_cdf(k) - norm_cdf(h) if h < 0.0 else norm_cdf(-h) - norm_cdf(-k)
        bvn = L - bvn
    return min(1.0, max(0.0, bvn))


def _tail_moments(t: float) -> tuple[float, float, float]:
    """Z ~ N(0,1) given Z > t: (mass, mean, variance)."""
    L = norm_cdf(-t)
    if L <= 0.0:
        return 0.0, t, 0.0
    lam = norm_pdf(t) / L                        # Mills ratio λ = φ(t)/Φ(−t)
    return L, lam, max(1.0 + t * lam - lam * lam, 0.0)


def _interval_moments(lo: float, hi: float) -> tuple[float, float, float]:
    """Z ~ N(0,1) given lo < Z < hi: (mass, mean, variance)."""
    if hi <= lo:
        return 0.0, 0.5 * (lo + hi), 0.0
    L = norm_cdf(-lo) - norm_cdf(-hi) if lo > 0.0 else norm_cdf(hi) - norm_cdf(lo)
    if L <= 0.0:
        return 0.0, 0.5 * (lo + hi), 0.0
    plo, phi_ = norm_pdf(lo), norm_pdf(hi)
    mean = (plo - phi_) / L                                   # E = (φ(lo) − φ(hi))/L
    ez2 = 1.0 + ((lo * plo if math.isfinite(lo) else 0.0)
                 - (hi * phi_ if math.isfinite(hi) else 0.0)) / L  # E[Z²]
    return L, mean, max(ez2 - mean * mean, 0.0)


def std_quadrant_moments(h: float, k: float, rho: float) -> tuple[float, np.ndarray, np.ndarray]:
    """(Z1, Z2) standard bivariate normal, correlation ρ, given Z1 > h and Z2 > k.

    Returns (mass L, mean (2,), covariance (2, 2)).  With s = √(1−ρ²) and (Stein's lemma)::

        A1 = φ(h) Φ((ρh − k)/s),  A2 = φ(k) Φ((ρk − h)/s),  B = φ(h) φ((k − ρh)/s)
        L E[Z1] = A1 + ρ A2,                      L E[Z2] = ρ A1 + A2
        L E[Z1²] = L + h A1 + ρ² k A2 + ρ s B,    L E[Z2²] = L + k A2 + ρ² h A1 + ρ s B
        L E[Z1 Z2] = ρ L + ρ h A1 + ρ k A2 + s B

    |ρ| within 1e-9 of 1 is treated as Z2 = ±Z1 (a univariate truncation).
    """
    if 1.0 - abs(rho) < 1e-9:
        sgn = 1.0 if rho > 0 else -1.0
        if sgn > 0:                                   # Z2 = Z1: Z1 > max(h, k)
            L, m, v = _tail_moments(max(h, k))
        else:                                         # Z2 = −Z1: h < Z1 < −k
            L, m, v = _interval_moments(h, -k)
        mean = np.array([m, sgn * m])
        cov = v * np.array([[1.0, sgn], [sgn, 1.0]])
        return L, mean, cov
    L = bvnu(h, k, rho)
    if L <= 0.0:
        return 0.0, np.array([h, k]), np.zeros((2, 2))
    s = math.sqrt(1.0 - rho * rho)
    ph, pk = norm_pdf(h), norm_pdf(k)
    A1 = ph * norm_cdf((rho * h - k) / s)
    A2 = pk * norm_cdf((rho * k - h) / s)
    B = ph * norm_pdf((k - rho * h) / s)
    e1 = (A1 + rho * A2) / L
    e2 = (rho * A1 + A2) / L
    e11 = 1.0 + (h * A1 + rho * rho * k * A2 + rho * s * B) / L
    e22 = 1.0 + (k * A2 + rho * rho * h * A1 + rho * s * B) / L
    e12 = rho + (rho * h * A1 + rho * k * A2 + s * B) / L
    mean = np.array([e1, e2])
    cov = np.array([[e11 - e1 * e1, e12 - e1 * e2], [e12 - e1 * e2, e22 - e2 * e2]])
    return L, mean, cov


def truncate(mu: np.ndarray, Sigma: np.ndarray, forms: np.ndarray, offsets: np.ndarray,
             ties: tuple[bool, bool]) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass and moments of s ~ N(μ, Σ) restricted to f = forms s + offsets > 0 (both rows).

    ``ties[j]``: whether f_j = 0 counts as inside when f_j has no variance.  The moments of
    the whole state follow from those of f by the regression s = μ + K (f − μ_f) + e,
    e ⟂ f:  E[s|R] = μ + K (E[f|R] − μ_f),  Cov[s|R] = Σ + K (Cov[f|R] − S_f) Kᵀ.
    """
    SG = Sigma @ forms.T                           # Σ Gᵀ  (d×2)
    return _truncate(mu, Sigma, forms @ mu + offsets, SG, forms @ SG, ties)


def _truncate(mu: np.ndarray, Sigma: np.ndarray, mf: np.ndarray, SG: np.ndarray,
              Sf: np.ndarray, ties: tuple[bool, bool]) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`truncate` with μ_f, Σ Gᵀ and S_f = G Σ Gᵀ given."""
    live = []
    for j in range(2):
        if Sf[j, j] > 1e-20 * (1.0 + mf[j] * mf[j]):
            live.append(j)
        elif not (mf[j] > 0.0 or (mf[j] == 0.0 and ties[j])):
            return 0.0, mu, Sigma                  # a deterministic form outside: no mass
    if not live:
        return 1.0, mu, Sigma
    if len(live) == 2:
        sd0, sd1 = math.sqrt(Sf[0, 0]), math.sqrt(Sf[1, 1])
        rho = max(-1.0, min(1.0, float(Sf[0, 1]) / (sd0 * sd1)))
        if 1.0 - abs(rho) >= 1e-9:
            L, mz, Cz = std_quadrant_moments(-mf[0] / sd0, -mf[1] / sd1, rho)
            if L <= 0.0:
                return 0.0, mu, Sigma
            CsZ = SG / np.array([sd0, sd1])            # Cov(s, Z)  (d×2)
            det = 1.0 - rho * rho
            Rinv = np.array([[1.0, -rho], [-rho, 1.0]]) / det
            Kz = CsZ @ Rinv                            # K = Cov(s, Z) R⁻¹
            Rz = np.array([[1.0, rho], [rho, 1.0]])
            mean = mu + Kz @ mz                        # E[s|R] = μ + K E[Z|R]
            cov = Sigma + Kz @ (Cz - Rz) @ Kz.T        # Cov[s|R] = Σ + K (Cov[Z|R] − R) Kᵀ
            return L, mean, 0.5 * (cov + cov.T)
        # Z2 = ±Z1: one form carries all; truncate Z1 to the intersection
        if rho > 0:
            t = max(-mf[0] / sd0, -mf[1] / sd1)
            L, m, v = _tail_moments(t)                 # Z1 > max(h, k)
        else:
            L, m, v = _interval_moments(-mf[0] / sd0, mf[1] / sd1)  # h < Z1 < −k
        if L <= 0.0:
            return 0.0, mu, Sigma
        K = SG[:, 0] / sd0                             # Cov(s, Z1)
        return L, mu + K * m, Sigma + (v - 1.0) * np.outer(K, K)
    j = live[0]
    sd = math.sqrt(Sf[j, j])
    L, m, v = _tail_moments(-mf[j] / sd)               # Z > −μ_f/σ_f
    if L <= 0.0:
        return 0.0, mu, Sigma
    K = SG[:, j] / sd                                  # Cov(s, Z)
    return L, mu + K * m, Sigma + (v - 1.0) * np.outer(K, K)


@dataclass(frozen=True)
class IMMRunResult(RunResult):
    """:class:`RunResult` plus the zone probabilities (N, 3): columns zone 1, 2, 3."""

    zone_probabilities: np.ndarray   #: (N, 3)


def run_with_probabilities(estimator: Any, u: np.ndarray, y: np.ndarray) -> IMMRunResult:
    """Step ``estimator`` (``imm``, ``pf``: a ``step`` and a ``zone_probabilities`` after
    it) through a whole sequence; its :class:`RunResult` plus the probabilities (N, 3)."""
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        msg = f'run: expected u and y of the same shape (N,), found {u.shape} and {y.shape}'
        raise ValueError(msg)
    steps = []
    probs = np.zeros((len(u), 3))
    for k, (uk, yk) in enumerate(zip(u, y)):
        steps.append(estimator.step(float(uk), float(yk)))
        probs[k] = estimator.zone_probabilities
    base = RunResult.stack(steps, estimator.model.n)
    return IMMRunResult(**{f: getattr(base, f) for f in (
        'x', 'P', 'zone', 'v', 'innovation', 'innovation_var', 'updated')},
        zone_probabilities=probs)


class IMMEstimator:
    """``imm``: the zone-mixture filter described in the module docstring.

    Options come from :class:`~sandwich_estimator.augmented.AugmentedConfig` (q_v, P0_v,
    v0; q_v defaults to ``IMM_QV_FACTOR`` × mean diag Q).  After each step
    :attr:`zone_probabilities` holds (π_1, π_2, π_3) for the zone i_k.
    """

    def __init__(self, model: SandwichModel, config: FilterConfig | None = None, *,
                 backend: Any = 'auto') -> None:
        self.name = 'imm'
        self.model = model
        self.config = config if config is not None else AugmentedConfig()
        self.Q, self.R, self.x0, self.P0 = self.config.resolve(model)
        aug_cfg = (self.config if isinstance(self.config, AugmentedConfig)
                   else AugmentedConfig())
        if aug_cfg.q_v is None:      # the imm's own default, not mkf_aug's
            aug_cfg = dataclasses.replace(
                aug_cfg, q_v=IMM_QV_FACTOR * float(np.mean(np.diag(self.Q))))
        self.q_v, self.P0_v, self.v0 = aug_cfg.resolve_v(model, self.Q)
        self.aug = AugmentedModel(model, with_o=True)
        self.Qa = self.aug.Q_aug(self.Q, self.q_v)
        a = self.aug
        # The forms a, b, c as rows, and the four quadrant pieces as
        # (zone, (form index, sign) × 2, ties): the piece is {sign·f > 0 for both}.
        self._forms = np.array([a.form_a, a.form_b, a.form_c])
        self._form0 = np.array([a.form_a0, a.form_b0, a.form_c0])
        self._pieces = (
            (ZONE_UP, (0, 1), (1.0, 1.0), (False, True)),        # a > 0, b ≥ 0
            (ZONE_MEMORY, (0, 1), (-1.0, 1.0), (True, True)),    # a ≤ 0, b ≥ 0
            (ZONE_MEMORY, (2, 1), (1.0, -1.0), (True, False)),   # c ≥ 0, b < 0
            (ZONE_DOWN, (2, 1), (-1.0, -1.0), (False, False)),   # c < 0, b < 0
        )
        self._kernel, self._head, self._keep = self._backend(backend)
        self.reset()

    def _backend(self, backend: Any) -> tuple[Any, list[Any], list[np.ndarray]]:
        """``auto``: the C step (:mod:`.cimm`) where it builds and the augmented state fits,
        else the Python step; ``python``; or a :class:`~.cimm.Kernel` to use."""
        from . import cimm

        if isinstance(backend, str):
            if backend not in ('auto', 'python'):
                msg = f"imm backend: expected 'auto' or 'python', found {backend!r}"
                raise ValueError(msg)
            if backend == 'python' or self.aug.dim > cimm.MAX_DIM:
                return None, [], []
            backend = cimm.kernel()
            if backend is None:
                return None, [], []
        keep, head = cimm.Kernel.constants(self.aug, self.Qa, self.R, self._forms, self._form0)
        return backend, head, keep

    @property
    def comps(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The prior mixture for the next sample: (log weight, mean, covariance) per
        component (at most 3).  With the C step it is kept as one block (:attr:`_mix`, never
        written to once made), and these are views of it."""
        if self._kernel is None:
            return self._comps
        from .cimm import Kernel

        return Kernel.unpack(self.aug.dim, self._nc, self._mix)

    @comps.setter
    def comps(self, value: list[tuple[float, np.ndarray, np.ndarray]]) -> None:
        if self._kernel is None:
            self._comps = value
            return
        from .cimm import Kernel

        self._nc, self._mix = len(value), Kernel.pack(self.aug.dim, value)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled (to a pipeline's worker process) or deep-copied without the C step: its
        argument list holds this process's addresses, so the copy takes its own."""
        state = self.__dict__.copy()
        for key in ('_kernel', '_head', '_keep', '_nc', '_mix', '_comps'):
            state.pop(key, None)
        state['_use_c'] = self._kernel is not None
        state['_saved_comps'] = [(lw, mu.copy(), P.copy()) for lw, mu, P in self.comps]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        use_c = state.pop('_use_c')
        comps = state.pop('_saved_comps')
        self.__dict__.update(state)
        self._kernel, self._head, self._keep = self._backend('auto' if use_c else 'python')
        self.comps = comps

    @property
    def backend(self) -> str:
        """``c`` or ``python``: which step runs."""
        return 'python' if self._kernel is None else 'c'

    def reset(self) -> None:
        """One component: s = [x̂0; v0; C1 x̂1[0]] — o[−1] = o[0] as in the plant."""
        m = self.model
        n, d = m.n, self.aug.dim
        T = np.zeros((d, n))                         # s = T x + [0; v0; 0]
        T[:n, :n] = np.eye(n)
        T[self.aug.io, :m.n1] = m.C1
        mean = T @ self.x0
        mean[self.aug.iv] = self.v0
        cov = T @ self.P0 @ T.T
        cov[self.aug.iv, self.aug.iv] = self.P0_v
        self.comps = [(0.0, mean, cov)]
        self.zone_probabilities = np.array([0.0, 1.0, 0.0])
        self.k = 0

    @property
    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """ŝ[k|k−1], P[k|k−1] over s = [x; v[k−1]; o[k−1]]: the prior mixture collapsed."""
        return self.collapsed_prior()

    @property
    def prior_mixture(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The prior mixture (log weight, mean, covariance) over s[k] for the next sample."""
        return [(lw, mu.copy(), P.copy()) for lw, mu, P in self.comps]

    def collapsed_prior(self) -> tuple[np.ndarray, np.ndarray]:
        """The prior mixture over s[k] for the next sample, moment-matched to one Gaussian."""
        lws = np.array([c[0] for c in self.comps])
        w = np.exp(lws - lws.max())
        return self._mixture(w / w.sum(), [c[1] for c in self.comps], [c[2] for c in self.comps])

    @staticmethod
    def _mixture(weights: np.ndarray, means: list[np.ndarray],
                 covs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Moment match: x̄ = Σ w x_j, P̄ = Σ w (P_j + (x_j − x̄)(x_j − x̄)ᵀ)."""
        M = np.array(means)
        mean = weights @ M
        dev = M - mean
        cov = np.einsum('j,jab->ab', weights, np.array(covs)) + (dev.T * weights) @ dev
        return mean, 0.5 * (cov + cov.T)

    def step(self, u: float, y: float | None, truth: Truth | None = None) -> StepResult:
        if self._kernel is not None:
            yv = math.nan if y is None else float(y)
            has_y = math.isfinite(yv)                      # not _missing(y)
            (self._nc, self._mix, x, Px, zone, v_hat, nu, S, probs, self.s_post,
             self.P_s_post, self.cross_cov) = self._kernel.step(
                self._head, self._nc, self._mix, float(u), yv, has_y)
            self.zone_probabilities = probs
            self.k += 1
            return StepResult(x, Px, zone, v_hat, nu, S, has_y)
        return self._step_python(u, y)

    def _step_python(self, u: float, y: float | None) -> StepResult:
        """The step in numpy: the reference the C step is tested against."""
        m = self.model
        a = self.aug
        n = m.n
        Cy, R = a.Cy, self.R
        lws = np.array([c[0] for c in self.comps])
        w_prior = np.exp(lws - lws.max())
        w_prior /= w_prior.sum()
        means = [c[1] for c in self.comps]
        covs = [c[2] for c in self.comps]
        mu_p, P_p = self._mixture(w_prior, means, covs)
        S = float(Cy @ P_p @ Cy) + R                  # S = C P̄ Cᵀ + R (mixture prior)
        # 1. update each component with y_k; weights × likelihood (log space)
        if not _missing(y):
            assert y is not None
            nu = float(y) - float(Cy @ mu_p)
            new = []
            for lw, mu, P in self.comps:
                PCt = P @ Cy                              # P Cᵀ
                Sj = float(Cy @ PCt) + R                  # S_j = C P_j Cᵀ + R
                K = PCt / Sj                              # K = P Cᵀ / S_j
                nuj = float(y) - float(Cy @ mu)           # ν_j = y − C μ_j
                IKC = np.eye(a.dim) - np.outer(K, Cy)     # I − K C
                Pn = IKC @ P @ IKC.T + R * np.outer(K, K)  # Joseph form
                new.append((lw - 0.5 * (nuj * nuj / Sj + math.log(2.0 * math.pi * Sj)),
                            mu + K * nuj, 0.5 * (Pn + Pn.T)))
            self.comps = new
            updated = True
        else:
            nu = math.nan
            updated = False
        lws = np.array([c[0] for c in self.comps])
        lws = lws - (lws.max() + math.log(np.sum(np.exp(lws - lws.max()))))  # log-normalise
        w = np.exp(lws)
        means = [c[1] for c in self.comps]
        covs = [c[2] for c in self.comps]
        mu_post, P_post = self._mixture(w, means, covs)
        # 2. split into the quadrant pieces; zone probabilities π_i
        by_zone: dict[int, list[tuple[float, np.ndarray, np.ndarray]]] = {1: [], 2: [], 3: []}
        forms, form0 = self._forms, self._form0
        for wj, mu, P in zip(w, means, covs):
            if wj <= MIN_MASS:
                continue
            mf_all = forms @ mu + form0                  # μ of a, b, c
            SG_all = P @ forms.T                         # Σ Gᵀ
            Sf_all = forms @ SG_all                      # Cov of (a, b, c)
            sd_all = np.sqrt(np.maximum(np.diag(Sf_all), 0.0))
            for zone, (i0, i1), (g0, g1), ties in self._pieces:
                # cheap bound: P(both) ≤ min_j P(sign_j f_j > 0); skip negligible pieces
                bound = 1.0
                for idx, sg in ((i0, g0), (i1, g1)):
                    if sd_all[idx] > 0.0:
                        bound = min(bound, norm_cdf(sg * mf_all[idx] / sd_all[idx]))
                if wj * bound <= MIN_MASS:
                    continue
                mf = np.array([g0 * mf_all[i0], g1 * mf_all[i1]])
                SG = np.stack([g0 * SG_all[:, i0], g1 * SG_all[:, i1]], axis=1)
                s01 = g0 * g1 * Sf_all[i0, i1]
                Sf = np.array([[Sf_all[i0, i0], s01], [s01, Sf_all[i1, i1]]])
                L, mq, Pq = _truncate(mu, P, mf, SG, Sf, ties)
                if wj * L > MIN_MASS:
                    by_zone[zone].append((wj * L, mq, Pq))
        pi = np.array([sum(p[0] for p in by_zone[i]) for i in (1, 2, 3)])
        if pi.sum() <= 0.0:                           # numerically lost: fall back to memory
            by_zone[2] = [(1.0, mu_post, P_post)]
            pi = np.array([0.0, 1.0, 0.0])
        pi = pi / pi.sum()
        self.zone_probabilities = pi
        # 3. merge per zone, v̂ = Σ π_i E[v | i], predict through zone i's map
        comps = []
        v_hat = 0.0
        cross = np.zeros((a.dim, a.dim))
        for idx, zone in enumerate((1, 2, 3)):
            pieces = by_zone[zone]
            if not pieces or pi[idx] <= MIN_MASS:
                continue
            ww = np.array([p[0] for p in pieces])
            mz, Pz = self._mixture(ww / ww.sum(), [p[1] for p in pieces], [p[2] for p in pieces])
            v_hat += pi[idx] * (float(a.h[zone] @ mz) + float(a.d[zone]))
            F = a.F[zone]
            mp = F @ mz + a.G * u + a.c[zone]         # s' = F_i s + G u + c_i
            Pp = F @ Pz @ F.T + self.Qa               # P' = F_i P F_iᵀ + Q_aug
            comps.append((math.log(pi[idx]), mp, 0.5 * (Pp + Pp.T)))
            # Cov(s', s) = Σ_i π_i (F_i P_i + μ'_i (μ_i − μ)ᵀ), for the Gaussian smoother
            cross += pi[idx] * (F @ Pz + np.outer(mp, mz - mu_post))
        self.comps = comps
        #: Cov(s[k+1], s[k] | y_0..k) of the last step (what a Gaussian RTS smoother needs)
        self.cross_cov = cross
        zone_out = int(np.argmax(pi)) + 1
        self.s_post, self.P_s_post = mu_post, P_post
        self.k += 1
        return StepResult(mu_post[:n].copy(), P_post[:n, :n].copy(), zone_out, v_hat, nu, S,
                          updated)

    def run(self, u: np.ndarray, y: np.ndarray, truth: Any = None) -> IMMRunResult:
        """Step through a whole sequence; the result carries ``zone_probabilities`` (N, 3).
        With the C step, one call for the whole sequence (the same numbers as stepping)."""
        if self._kernel is None or len(u) == 0:
            return run_with_probabilities(self, u, y)
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != y.shape or u.ndim != 1:
            msg = f'run: expected u and y of the same shape (N,), found {u.shape} and {y.shape}'
            raise ValueError(msg)
        (self._nc, self._mix, x, P, zone, v, nu, S, upd, probs, self.s_post, self.P_s_post,
         self.cross_cov) = self._kernel.run(self._head, self._nc, self._mix, u, y)
        self.zone_probabilities = probs[-1].copy()
        self.k += len(u)
        return IMMRunResult(x=x, P=P, zone=zone, v=v, innovation=nu, innovation_var=S,
                            updated=upd, zone_probabilities=probs)


def make_imm(model: SandwichModel, config: FilterConfig | None = None) -> IMMEstimator:
    """Factory for :data:`sandwich_estimator.filters.ESTIMATORS` (the C step where it builds)."""
    return IMMEstimator(model, config)
