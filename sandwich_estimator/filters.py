"""Estimators for the backlash sandwich system (numpy only, no ROS).

``mkf``        switched model (eq. 13), measurement update on every sample (the default)
``mkf_paper``  exactly as printed: the update gated by Φ of eq. (14), only in the memory zone
``kf``         the paper's conventional baseline: no switching, backlash ignored (v = o)
``oracle``     a linear KF told the true zone and the true v[k−1] (simulation only)

Every estimator processes sample k (input u_k, measurement y_k) in the order of DESIGN §2:

1. (``mkf_paper`` only) the gate Φ: update only if the zone of the prior x̂[k|k−1] is 2;
2. the Joseph-form update with y_k gives x̂[k|k], P[k|k];
3. the zone i_k and v̂_k from ô_k = C1 x̂1[k|k], ô[k−1], v̂[k−1] (DESIGN §1 rules);
4. the prediction x̂[k+1|k] = A_i x̂[k|k] + B u_k + η_i(v̂[k−1]), P = A_i P A_iᵀ + Q.

A sample whose measurement is missing (None or NaN) is a predict-only step.
"""

from __future__ import annotations

import math
import numbers
import types
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from .errors import ConfigError, ModelError
from .model import ZONE_MEMORY, SandwichModel, backlash_step, covariance_matrix

#: The paper's estimators; more register themselves in :data:`ESTIMATORS`.
PAPER_FILTERS = ('mkf', 'mkf_paper', 'kf')


class StepResult(NamedTuple):
    """What one sample gives: the posterior and how it was reached."""

    x: np.ndarray            #: x̂[k|k], the estimate after the update with y_k
    P: np.ndarray            #: P[k|k]
    zone: int                #: i_k, the zone used for the prediction k → k+1 (0: none)
    v: float                 #: v̂_k, the estimated backlash output
    innovation: float        #: y_k − C x̂[k|k−1] (NaN without a measurement)
    innovation_var: float    #: S = C P[k|k−1] Cᵀ + R
    updated: bool            #: whether the measurement update ran


@dataclass(frozen=True)
class RunResult:
    """A whole sequence of :class:`StepResult`, stacked."""

    x: np.ndarray               #: (N, n)
    P: np.ndarray               #: (N, n, n)
    zone: np.ndarray            #: (N,) int
    v: np.ndarray               #: (N,)
    innovation: np.ndarray      #: (N,)
    innovation_var: np.ndarray  #: (N,)
    updated: np.ndarray         #: (N,) bool

    @property
    def nis(self) -> np.ndarray:
        """Normalised innovation squared ν² / S per sample (NaN where no measurement)."""
        return self.innovation ** 2 / self.innovation_var

    @classmethod
    def stack(cls, steps: Sequence[StepResult], n: int) -> RunResult:
        if not steps:
            return cls(np.zeros((0, n)), np.zeros((0, n, n)), np.zeros(0, dtype=np.int64),
                       np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool))
        return cls(
            x=np.array([s.x for s in steps]),
            P=np.array([s.P for s in steps]),
            zone=np.array([s.zone for s in steps], dtype=np.int64),
            v=np.array([s.v for s in steps]),
            innovation=np.array([s.innovation for s in steps]),
            innovation_var=np.array([s.innovation_var for s in steps]),
            updated=np.array([s.updated for s in steps], dtype=bool),
        )


class Truth(NamedTuple):
    """What the oracle is told at sample k: the true zone i_k and the true v[k−1]."""

    zone: int
    v_prev: float


# --------------------------------------------------------------------------- pure functions


def kalman_update(
    x: np.ndarray, P: np.ndarray, y: float, C: np.ndarray, R: float
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Scalar-measurement Kalman update in Joseph form.

    Returns ``(x⁺, P⁺, ν, S)``.
    """
    PCt = P @ C                               # P Cᵀ
    S = float(C @ PCt) + R                    # S = C P Cᵀ + R
    K = PCt / S                               # K = P Cᵀ S⁻¹
    nu = y - float(C @ x)                     # ν = y − C x
    x_new = x + K * nu                        # x⁺ = x + K ν
    IKC = np.eye(x.shape[0]) - np.outer(K, C)  # I − K C
    P_new = IKC @ P @ IKC.T + R * np.outer(K, K)  # P⁺ = (I − K C) P (I − K C)ᵀ + K R Kᵀ
    P_new = 0.5 * (P_new + P_new.T)           # P⁺ = (P⁺ + P⁺ᵀ)/2: rounding breaks symmetry
    return x_new, P_new, nu, S


def kalman_predict(
    x: np.ndarray, P: np.ndarray, A: np.ndarray, b: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """x⁻ = A x + b (b = B u + η), P⁻ = A P Aᵀ + Q."""
    P_new = A @ P @ A.T + Q                   # P⁻ = A P Aᵀ + Q
    return A @ x + b, 0.5 * (P_new + P_new.T)  # symmetrised against rounding


def innovation(x: np.ndarray, P: np.ndarray, y: float, C: np.ndarray, R: float) -> tuple[float, float]:
    """ν = y − C x, S = C P Cᵀ + R, without updating."""
    return y - float(C @ x), float(C @ P @ C) + R


# --------------------------------------------------------------------------- the estimators


@dataclass(frozen=True)
class FilterConfig:
    """The filter's own noise and start; each ``None`` takes the model's value.

    Q: scalar (·I), diagonal list or full matrix; P0 likewise; R a number > 0.
    """

    Q: Any = None
    R: float | None = None
    x0: Any = None
    P0: Any = None

    def __post_init__(self) -> None:
        """What can be checked without the model: types, finiteness, signs, Q PSD, P0 PD
        (the lengths against the model's order are checked by :meth:`resolve`)."""
        _check_R(self.R)
        for key, value, definite in (('Q', self.Q, False), ('P0', self.P0, True)):
            if value is not None:
                _covariance(value, key, None, definite=definite)
        if self.x0 is not None:
            _x0(self.x0, None)

    def resolve(self, model: SandwichModel) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        n = model.n
        Q = model.Q if self.Q is None else _covariance(self.Q, 'Q', n)
        R = model.R if self.R is None else _check_R(self.R)
        x0 = np.array(model.x0, dtype=float) if self.x0 is None else _x0(self.x0, n)
        P0 = model.P0 if self.P0 is None else _covariance(self.P0, 'P0', n, definite=True)
        return np.array(Q), R, x0, np.array(P0)


def _check_R(value: Any) -> float:
    """R: None passes (the model's), else a real number, finite and > 0."""
    if value is None:
        return math.nan
    msg = f'R: expected a finite number > 0, found {value!r}'
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(msg)
    try:
        R = float(value)
    except OverflowError as err:                 # an int beyond the float range
        raise ConfigError(msg) from err
    if not (math.isfinite(R) and R > 0):
        raise ConfigError(msg)
    return R


def _covariance(value: Any, key: str, n: int | None, *, definite: bool = False) -> np.ndarray:
    """:func:`~sandwich_estimator.model.covariance_matrix` as a ConfigError; ``n`` None: the
    order the value itself implies (a scalar 1, a list its length, a matrix its rows)."""
    if n is None:
        msg = f'{key}: expected a number, a list of numbers or a square matrix, found {value!r}'
        if isinstance(value, (bool, str, bytes)):
            raise ConfigError(msg)
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError, OverflowError) as err:   # ragged, not numbers
            raise ConfigError(msg) from err
        if arr.ndim > 2 or (arr.ndim == 2 and arr.shape[0] != arr.shape[1]) or arr.size == 0:
            raise ConfigError(msg)
        n = 1 if arr.ndim == 0 else arr.shape[0]
    try:
        return covariance_matrix(value, key, n, definite=definite)
    except ModelError as err:
        raise ConfigError(str(err)) from err


def _x0(value: Any, n: int | None) -> np.ndarray:
    """x0: a list of n (any n ≥ 1 if None) finite numbers."""
    want = f'{n}' if n is not None else 'n ≥ 1'
    msg = f'x0: expected {want} finite numbers, found {value!r}'
    if isinstance(value, (str, bytes, bool)):
        raise ConfigError(msg)
    try:
        x0 = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError) as err:
        raise ConfigError(msg) from err
    if (x0.shape != (n,) if n is not None else x0.shape[0] == 0) or not np.all(np.isfinite(x0)):
        raise ConfigError(msg)
    return x0


class Estimator(Protocol):
    """What every estimator offers (what the nodes and the bag tools call)."""

    name: str
    model: SandwichModel

    def reset(self) -> None: ...

    def step(self, u: float, y: float | None, truth: Truth | None = None) -> StepResult: ...

    def run(self, u: np.ndarray, y: np.ndarray, truth: Any = None) -> RunResult: ...


def _missing(y: float | None) -> bool:
    return y is None or not math.isfinite(y)


class SwitchedKalmanFilter:
    """The paper's estimators over one switched-linear structure.

    ``mode`` is one of ``mkf``, ``mkf_paper``, ``kf``, ``oracle``.  The state between
    samples is the prior x̂[k|k−1], P[k|k−1], ô[k−1] and v̂[k−1].
    """

    MODES = ('mkf', 'mkf_paper', 'kf', 'oracle')

    def __init__(self, model: SandwichModel, mode: str = 'mkf',
                 config: FilterConfig | None = None, *, reference: bool = False) -> None:
        if mode not in self.MODES:
            msg = f'filter: expected one of {", ".join(self.MODES)}, found {mode!r}'
            raise ConfigError(msg)
        self.name = mode
        self.model = model
        self.config = config or FilterConfig()
        self.Q, self.R, self.x0, self.P0 = self.config.resolve(model)
        # reference=True: the plain numpy code below for step and run (what the fast
        # kernels of sandwich_estimator.fast are tested against, to 1e-12).  Otherwise
        # step runs generated scalar code (up to fast.MAX_SCALAR_ORDER states) and run the
        # compiled whole-sequence loop (numba) or, without numba, the scalar code's loop.
        self.reference = reference
        self._s: tuple[float, ...] = ()
        self._attach_kernels()
        self.reset()

    def _attach_kernels(self) -> None:
        """Build the fast kernels (not pickled; rebuilt on unpickling)."""
        from . import fast
        self._spec = fast.KernelSpec.of(self.model, self.Q, self.R)
        self._scalar = (None if self.reference or self.model.n > fast.MAX_SCALAR_ORDER
                        else fast.ScalarKernel(self._spec, self.name))
        self._slot = fast._BLOCK_SLOTS

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for key in ('step', '_scalar', '_spec', '_mv', '_bx', '_bP'):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._attach_kernels()

    # state ----------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """x̂[k|k−1] (with the scalar kernel a fresh copy: assign to change it)."""
        if self._scalar is None:
            return self._x
        return self._scalar.state_x(self._s)

    @x.setter
    def x(self, value: np.ndarray) -> None:
        if self._scalar is None:
            self._x = value
        else:
            x = np.asarray(value, dtype=float).reshape(self.model.n)
            self._s = tuple(x.tolist()) + self._s[self.model.n:]

    @property
    def P(self) -> np.ndarray:
        """P[k|k−1] (with the scalar kernel a fresh copy, taken symmetric: assign to change it)."""
        if self._scalar is None:
            return self._P
        return self._scalar.state_P(self._s)

    @P.setter
    def P(self, value: np.ndarray) -> None:
        if self._scalar is None:
            self._P = value
        else:
            n = self.model.n
            P = np.asarray(value, dtype=float).reshape(n, n)
            self._s = self._s[:n] + self._scalar.pack_state(np.zeros(n), P)[n:]

    def reset(self) -> None:
        """Back to x̂[0|−1] = x̂0, P = P0, ô[−1] = C1 x̂1[0|−1], v̂[−1] = 0."""
        m = self.model
        if self._scalar is not None:
            self._s = self._scalar.pack_state(self.x0, self.P0)
            self.o_prev = self._scalar.o_of(self.x0)  # summed as the kernels do: Δô = 0 exact
        else:
            self.x = self.x0.copy()
            self.P = self.P0.copy()
            self.o_prev = float(m.C1 @ self.x0[:m.n1])
        self.v_prev = 0.0
        self.k = 0

    @property
    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """x̂[k|k−1], P[k|k−1] for the next sample k."""
        return self.x.copy(), self.P.copy()

    def _zone(self, x: np.ndarray) -> tuple[int, float, float]:
        """(i, v̂, ô) from the estimate x via the backlash rules."""
        m = self.model
        bl = m.backlash
        o = float(m.C1 @ x[:m.n1])
        zone, v = backlash_step(o, self.o_prev, self.v_prev, bl.m1, bl.m2, bl.D1, bl.D2)
        return zone, v, o

    # one sample ----------------------------------------------------------------------
    def step(self, u: float, y: float | None, truth: Truth | None = None) -> StepResult:
        """One sample in the DESIGN §2 order: gate, update with y_k, zone, prediction."""
        kern = self._scalar
        if kern is not None:
            fast_step = kern.step                     # generated and compiled on first use
            if type(self).step is SwitchedKalmanFilter.step:
                # bound to this instance from now on: no dispatch on every sample
                self.step = types.MethodType(fast_step, self)  # type: ignore[method-assign]
            return fast_step(self, u, y, truth)
        return self._reference_step(u, y, truth)

    def _reference_step(self, u: float, y: float | None, truth: Truth | None = None) -> StepResult:
        """The reference step: the pure numpy functions above."""
        m = self.model
        x, P = self.x, self.P
        have_y = not _missing(y)
        # 1. the gate Φ of eq. (14): update only where the prior's zone is the memory zone
        do_update = have_y
        if have_y and self.name == 'mkf_paper':
            do_update = self._zone(x)[0] == ZONE_MEMORY
        # 2. the measurement update
        if do_update:
            assert y is not None
            x, P, nu, S = kalman_update(x, P, float(y), m.C, self.R)
        elif have_y:
            assert y is not None
            nu, S = innovation(x, P, float(y), m.C, self.R)
        else:
            nu, S = math.nan, float(m.C @ P @ m.C) + self.R
        # 3. zone i_k and v̂_k; 4. the prediction
        if self.name == 'kf':
            zone = 0
            o = float(m.C1 @ x[:m.n1])
            v = o                                   # v = o: the backlash ignored
            A = m.A_kf                              # A21 = B22 C1, η = 0
            b = m.B * u                             # b = B u
        else:
            if self.name == 'oracle':
                if truth is None:
                    msg = 'oracle: needs the true zone and v[k−1] at every step'
                    raise ConfigError(msg)
                zone, v_prev = int(truth.zone), float(truth.v_prev)
                o = float(m.C1 @ x[:m.n1])
                bl = m.backlash
                v = (bl.m1 * (o - bl.D1) if zone == 1 else         # v = m1 (ô − D1)
                     bl.m2 * (o + bl.D2) if zone == 3 else v_prev)  # v = m2 (ô + D2) | v[k−1]
            else:
                zone, v, o = self._zone(x)
                v_prev = self.v_prev
            A = m.A[zone]                           # A_i
            b = m.B * u + m.eta(zone, v_prev)       # b = B u + η_i(v[k−1])
        result = StepResult(x.copy(), P.copy(), zone, v, nu, S, do_update)
        self.x, self.P = kalman_predict(x, P, A, b, self.Q)  # x̂[k+1|k], P[k+1|k]
        self.o_prev = o
        self.v_prev = v
        self.k += 1
        return result

    # whole sequence ------------------------------------------------------------------
    def run(self, u: np.ndarray, y: np.ndarray, truth: Any = None) -> RunResult:
        """Step through a whole sequence from the current state.

        For ``oracle``, ``truth`` is ``(zone, v)``: the true zone and backlash output per
        sample; v[k−1] is taken from it with v[−1] = 0, from a reset filter; or ``(zone, v,
        v_before)``, v[−1] = ``v_before``, which goes on from any state (a sequence run a
        block at a time, each with the last v of the one before).  Unless ``reference``,
        one kernel call of :mod:`sandwich_estimator.fast` does the whole sequence (the same
        numbers as stepping, bit for bit); non-finite inputs take the reference path.
        """
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != y.shape or u.ndim != 1:
            msg = f'run: expected u and y of the same shape (N,), found {u.shape} and {y.shape}'
            raise ValueError(msg)
        zones = v_prev = None
        if self.name == 'oracle':
            if truth is None:
                msg = 'oracle: needs truth=(zone, v) arrays'
                raise ConfigError(msg)
            zones, v_true = (np.asarray(a) for a in truth[:2])
            v_before = float(truth[2]) if len(truth) > 2 else 0.0
            v_prev = np.concatenate([[v_before], v_true[:-1]])
            if self.k > 0 and len(truth) < 3:
                msg = 'oracle: run() starts from a reset filter (or give truth=(zone, v, v_before))'
                raise ConfigError(msg)
        if not self.reference and self._fast_run_ok(u, zones, v_prev):
            return self._fast_run(u, y, zones, v_prev)
        truths: list[Truth | None] = [None] * len(u)
        if zones is not None and v_prev is not None:
            truths = [Truth(int(z), float(vp)) for z, vp in zip(zones, v_prev)]
        steps = [self.step(float(uk), float(yk), tk) for uk, yk, tk in zip(u, y, truths)]
        return RunResult.stack(steps, self.model.n)

    def _fast_run_ok(self, u: np.ndarray, zones: Any, v_prev: Any) -> bool:
        """Whether a fast whole-sequence kernel applies (else the reference loop runs)."""
        from . import fast
        if not len(u) or not np.all(np.isfinite(u)):
            return False                 # a non-finite input: the reference's NaN propagation
        if self._scalar is None and not fast.have_numba():
            return False                 # many states and no numba: numpy is faster
        if zones is None:
            return True
        if zones.shape != u.shape or v_prev.shape != u.shape or zones.dtype.kind not in 'iuf':
            return False
        with np.errstate(invalid='ignore'):
            z = zones.astype(np.int64)
        return bool(np.all((z >= 1) & (z <= 3)) and np.all(np.isfinite(zones)))

    def _fast_run(self, u: np.ndarray, y: np.ndarray, zones: Any, v_prev: Any) -> RunResult:
        """The whole sequence in one kernel call (numba, else the scalar loop); state advanced."""
        from . import fast
        x, o_prev = self.x, self.o_prev
        if self._scalar is None and o_prev == float(self.model.C1 @ x[:self.model.n1]):
            o_prev = fast.c1_dot(self._spec, x)   # ô[k−1] of this very prior: the kernel's sum
        out = fast.run_sequence(
            self._spec, self.name, x, self.P, o_prev, self.v_prev, u, y,
            zones=None if zones is None else zones.astype(np.int64), v_true_prev=v_prev,
            backend='auto' if self._scalar is not None else 'numba', scalar=self._scalar)
        self.x, self.P = out.x, out.P
        self.o_prev, self.v_prev = out.o_prev, out.v_prev
        self.k += len(u)
        return out.result


#: name → factory(model, config) for every estimator the product offers
ESTIMATORS: dict[str, Any] = {
    mode: (lambda model, config=None, _mode=mode: SwitchedKalmanFilter(model, _mode, config))
    for mode in SwitchedKalmanFilter.MODES
}


def _lazy_factory(module: str, attr: str) -> Any:
    """A factory that imports ``sandwich_estimator.<module>`` on first use (no import cycle)."""
    def factory(model: SandwichModel, config: FilterConfig | None = None) -> Any:
        import importlib
        return getattr(importlib.import_module(f'{__package__}.{module}'), attr)(model, config)
    factory.__name__ = f'make_{attr}'
    return factory


# Estimators beyond the paper (issue 7): v as a state, interacting multiple models,
# and the particle-filter yardstick (offline reference, not meant for live use).
ESTIMATORS['mkf_aug'] = _lazy_factory('augmented', 'make_mkf_aug')
ESTIMATORS['imm'] = _lazy_factory('imm', 'make_imm')
ESTIMATORS['pf'] = _lazy_factory('particle', 'make_pf')

#: estimators that see only u and y (not the oracle), usable live
PRACTICAL = ('mkf', 'mkf_paper', 'kf', 'mkf_aug', 'imm')

#: the filters with a fixed-interval smoother (:mod:`.smoother`; ``pf`` has none)
SMOOTHABLE = ('mkf', 'mkf_paper', 'kf', 'mkf_aug', 'imm')


def make_estimator(name: str, model: SandwichModel, config: FilterConfig | None = None) -> Estimator:
    """An estimator by name (``mkf``, ``mkf_paper``, ``kf``, ``oracle``)."""
    if name not in ESTIMATORS:
        msg = f'filter: expected one of {", ".join(ESTIMATORS)}, found {name!r}'
        raise ConfigError(msg)
    est: Estimator = ESTIMATORS[name](model, config)
    return est
