"""Noisy simulation of the sandwich plant (numpy only, no ROS).

    o[k]    = C1 x1[k]
    (i_k, v[k]) = Bl(o[k], o[k−1], v[k−1])            with o[−1] = o[0], v[−1] = v0
    x[k+1]  = A_i x[k] + B u[k] + η_i(v[k−1]) + w[k],  w ~ N(0, Q)
    y[k]    = C x[k] + r[k],                          r ~ N(0, R)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .model import SandwichModel, backlash_step, covariance_matrix


@dataclass(frozen=True)
class Simulation:
    """One simulated run; row k of each array is sample k."""

    u: np.ndarray       #: (N,) input
    y: np.ndarray       #: (N,) measurement y_k = C x_k + r_k
    x: np.ndarray       #: (N, n) true state x_k
    zone: np.ndarray    #: (N,) true zone i_k
    v: np.ndarray       #: (N,) true backlash output v_k
    o: np.ndarray       #: (N,) true backlash input o_k

    @property
    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(zone, v), what the oracle estimator is told."""
        return self.zone, self.v

    @property
    def v_prev(self) -> np.ndarray:
        """v[k−1] per sample, v[−1] = 0."""
        return np.concatenate([[0.0], self.v[:-1]])


def _dot(a: np.ndarray, x: np.ndarray) -> Any:
    """a @ x for a vector x, summed in index order without fused multiply-adds: the
    same bits on any CPU (elementwise products, then numpy's sequential sum of fewer
    than eight terms per row, pairwise beyond)."""
    p = a * x
    return p.sum(axis=-1) if a.ndim == 2 else float(p.sum())


def _one_hot(c: np.ndarray) -> int | None:
    """The index of the single 1 of c, if c is all zeros but that (else None)."""
    ones = np.flatnonzero(c == 1.0)
    return int(ones[0]) if ones.size == 1 and np.count_nonzero(c) == 1 else None


class Plant:
    """The sandwich plant, stepped one sample at a time (what the simulator node does).

    ``Q`` (scalar, diagonal or matrix) and ``R`` default to the model's noise; ``seed``
    fixes the noise.  Noise is drawn as w_k = L z (L Lᵀ = Q, z standard normal, n values)
    then r_k = √R z' (one value), in that order, every sample.

    The products with A, C and L are summed term by term in index order (:func:`_dot`),
    not by BLAS, whose kernel (chosen at run time for the CPU) may fuse or reorder them:
    with ``A @ x`` the paper_sim record differed in the last bit between an Intel and an
    AMD machine, and on the AMD one between OpenBLAS's Haswell and Sandybridge kernels.
    So a seed gives the same record on any machine, where Q is diagonal (every built-in
    model's: L is then exact); a full Q's L comes from LAPACK's eigendecomposition.
    """

    def __init__(self, model: SandwichModel, *, Q: Any = None, R: float | None = None,
                 seed: int | None = 0, x0: Any = None, noise: bool = True) -> None:
        self.model = model
        self.Q = model.Q if Q is None else covariance_matrix(Q, 'Q', model.n)
        self.R = model.R if R is None else float(R)
        if not (math.isfinite(self.R) and self.R >= 0):
            msg = f'R: expected a finite number ≥ 0, found {R!r}'
            raise ValueError(msg)
        # L with L Lᵀ = Q, robust to a singular (semi-definite) Q
        evals, evecs = np.linalg.eigh(self.Q)
        self._L = evecs * np.sqrt(np.clip(evals, 0.0, None))
        # a diagonal L (a diagonal Q) and one-hot C1, C (the eq. 22–24 form) need no sum:
        # the same values as _dot's, faster
        diag = np.diag(self._L)
        self._L_diag = diag.copy() if np.array_equal(self._L, np.diag(diag)) else None
        self._c1_at = _one_hot(model.C1)
        self._c_at = _one_hot(model.C)
        self._sqrtR = math.sqrt(self.R)
        self.noise = noise
        self.seed = seed
        self._x0 = np.zeros(model.n) if x0 is None else np.array(x0, dtype=float).reshape(model.n)
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.x = self._x0.copy()
        self.o_prev: float | None = None
        self.v_prev = 0.0
        self.k = 0

    def step(self, u: float) -> tuple[float, np.ndarray, int, float, float]:
        """Apply u_k: returns ``(y_k, x_k, i_k, v_k, o_k)`` and advances to k+1."""
        m = self.model
        bl = m.backlash
        x = self.x
        o = float(x[self._c1_at]) if self._c1_at is not None else _dot(m.C1, x[:m.n1])  # C1 x1
        o_prev = o if self.o_prev is None else self.o_prev
        zone, v = backlash_step(o, o_prev, self.v_prev, bl.m1, bl.m2, bl.D1, bl.D2)
        if self.noise:
            z = self.rng.standard_normal(m.n)
            w = self._L_diag * z if self._L_diag is not None else _dot(self._L, z)  # N(0, Q)
            r = self._sqrtR * float(self.rng.standard_normal())       # r ~ N(0, R)
        else:
            w, r = np.zeros(m.n), 0.0
        y = (float(x[self._c_at]) if self._c_at is not None else _dot(m.C, x)) + r  # C x + r
        x_next = _dot(m.A[zone], x) + m.B * u + m.eta(zone, self.v_prev) + w  # eq. (12)
        self.x = x_next
        self.o_prev = o
        self.v_prev = v
        self.k += 1
        return y, x, zone, v, o


def simulate(model: SandwichModel, u: np.ndarray, *, Q: Any = None, R: float | None = None,
             seed: int | None = 0, x0: Any = None, noise: bool = True) -> Simulation:
    """Simulate the plant over the input sequence ``u`` (see :class:`Plant`)."""
    plant = Plant(model, Q=Q, R=R, seed=seed, x0=x0, noise=noise)
    u = np.asarray(u, dtype=float).reshape(-1)
    N = u.shape[0]
    ys = np.empty(N)
    xs = np.empty((N, model.n))
    zones = np.empty(N, dtype=np.int64)
    vs = np.empty(N)
    os_ = np.empty(N)
    for k in range(N):
        ys[k], xs[k], zones[k], vs[k], os_[k] = plant.step(float(u[k]))
    return Simulation(u=u.copy(), y=ys, x=xs, zone=zones, v=vs, o=os_)


def simulate_noise_free(model: SandwichModel, u: np.ndarray, *, x0: Any = None) -> Simulation:
    """The noise-free trajectory (w = 0, r = 0)."""
    return simulate(model, u, x0=x0, noise=False)

