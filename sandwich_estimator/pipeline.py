"""The sample-processing pipeline shared by the live node and the offline bag tools.

Both paths hand it ``(stamp_ns, u [V], velocity [m/s])`` per received sample and publish or
write what it returns, so live and offline give the same numbers by construction.  It owns
everything between a raw sample and the estimator: unit scaling, ordering of stamps, lost
samples (gaps), non-finite values and the health of the filter, each counted with a reason.
"""

from __future__ import annotations

import copy
import math
import numbers
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import accumulate
from typing import Any, NamedTuple

import numpy as np

from . import fast
from .errors import ConfigError
from .filters import (
    ESTIMATORS,
    Estimator,
    FilterConfig,
    StepResult,
    SwitchedKalmanFilter,
    make_estimator,
)
from .model import SandwichModel

#: reasons a sample is not used as it came (keys of :attr:`EstimationPipeline.rejected`)
REJECT_REASONS = ('bad_velocity', 'bad_voltage', 'old_stamp', 'duplicate_stamp', 'zero_stamp',
                  'outlier', 'unhealthy')


@dataclass(frozen=True)
class PipelineConfig:
    """How raw samples become estimator steps.

    filter: estimator name; gap_factor: a stamp step above ``gap_factor`` sample times counts
    as lost samples, filled with predict steps holding the last input (at most
    ``max_fill`` of them; a longer silence re-initialises the filter at the next sample).

    nis_gate: the innovation gate, a threshold on ν²/S (χ²₁ 99.7 %: 8.81 rejects 0.3 % of
    good samples for a consistent filter: ``mkf_aug``, ``imm``; the ``mkf``, whose NIS
    averages 1.47, loses 2.6–3.6 % of its good samples to it); a sample above it is an
    ``outlier``, taken as predict-only.  None or 0: no gate (the default).  gate_limit:
    after this many outliers in a row the filter, not the data, is taken to be wrong:
    P[k|k−1] is inflated so that the sample's ν²/S equals the gate and the sample is used
    (counted in ``inflations``), instead of locking out for good.
    psd_every: every this many steps P[k|k] must pass a Cholesky test of positive
    semi-definiteness (smallest eigenvalue > −1e-12 · max diag P) besides the every-step
    finite and symmetric tests; 0: never.  A failed test re-initialises the filter
    (``unhealthy``).
    max_abs_voltage (V), max_abs_velocity (m/s): a sample value beyond is as unusable as a
    non-finite one (a flipped exponent bit, a driver's sentinel such as 1e300) and counted
    the same way (``bad_voltage``, ``bad_velocity``); the defaults, 1e6, are far above any
    stage's and far below where the filter's arithmetic would overflow.
    backward_restart (s): time going back starts a new timeline (:meth:`EstimationPipeline.feed`):
    :data:`RESTART_CONFIRM` samples in a row stamped more than this before the last one,
    each later than the one before (a restarted source, a looped bag), or one such sample
    after :meth:`~EstimationPipeline.clock_went_back`; 0: never (they are old stamps).
    """

    filter: str = 'mkf'
    filter_config: FilterConfig = field(default_factory=FilterConfig)
    gap_factor: float = 1.5
    max_fill: int = 1000
    nis_gate: float | None = None
    gate_limit: int = 50
    psd_every: int = 16
    backward_restart: float = 1.0
    max_abs_voltage: float = 1e6
    max_abs_velocity: float = 1e6

    def __post_init__(self) -> None:
        if not isinstance(self.filter, str) or self.filter not in ESTIMATORS or (
                self.filter == 'oracle'):
            names = ', '.join(n for n in ESTIMATORS if n != 'oracle')
            msg = f'filter: expected one of {names}, found {self.filter!r}'
            raise ConfigError(msg)
        if not isinstance(self.filter_config, FilterConfig):
            msg = f'filter_config: expected a FilterConfig, found {self.filter_config!r}'
            raise ConfigError(msg)
        if not (_real(self.gap_factor) and math.isfinite(self.gap_factor)
                and self.gap_factor > 1.0):
            msg = f'gap_factor: expected a finite number > 1, found {self.gap_factor!r}'
            raise ConfigError(msg)
        for key, low in (('max_fill', 0), ('gate_limit', 1), ('psd_every', 0)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                msg = f'{key}: expected an integer ≥ {low}, found {value!r}'
                raise ConfigError(msg)
        for key in ('max_abs_voltage', 'max_abs_velocity'):
            value = getattr(self, key)
            if not (_real(value) and math.isfinite(value) and value > 0.0):
                msg = f'{key}: expected a finite number > 0, found {value!r}'
                raise ConfigError(msg)
        back = self.backward_restart
        if not (_real(back) and math.isfinite(back) and back >= 0.0):
            msg = f'backward_restart: expected a finite number ≥ 0 (s; 0: never), found {back!r}'
            raise ConfigError(msg)
        gate = self.nis_gate
        if gate is not None and not (_real(gate) and math.isfinite(gate) and gate >= 0.0):
            msg = f'nis_gate: expected None, 0 (no gate) or a finite number > 0, found {gate!r}'
            raise ConfigError(msg)


def _real(value: Any) -> bool:
    """A real number, not a bool (a bool is an int to Python)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


class Output(NamedTuple):
    """One estimate to publish: the input sample's stamp and the step's result."""

    stamp_ns: int
    result: StepResult
    rejected: str | None    #: why the sample's measurement or input was not used, else None
    #: the estimator's zone probabilities after the step (imm, pf), else None
    probabilities: np.ndarray | None = None


#: samples in a row stamped ``backward_restart`` before the last one that restart the filter
RESTART_CONFIRM = 3


class _Held(NamedTuple):
    """A sample held by :meth:`EstimationPipeline.feed` as the possible start of a new timeline."""

    stamp_ns: int
    u: float
    velocity: float
    tag: Any


#: codes of :attr:`Batch.rejected` (0: the sample was used as it came)
BATCH_REJECTED = (None, 'bad_velocity', 'bad_voltage', 'outlier')

#: clean stretches shorter than this go through :meth:`EstimationPipeline.process` anyway
#: (the whole-sequence call costs more than a few steps)
MIN_STRETCH = 16


class Counters(NamedTuple):
    """The pipeline's counters at one moment (what ``/diagnostics`` reports)."""

    filter: str
    samples: int
    steps: int
    gaps: int
    lost: int
    resets: int
    rejected: dict[str, int]
    nis_sum: float
    nis_count: int
    inflations: int = 0      #: gate lock-outs ended by inflating P (:class:`PipelineConfig`)
    restarts: int = 0        #: new timelines: time went back (:meth:`EstimationPipeline.feed`)

    @property
    def skipped(self) -> int:
        return sum(self.rejected.values())

    @property
    def mean_nis(self) -> float:
        return self.nis_sum / self.nis_count if self.nis_count else math.nan


class Batch(NamedTuple):
    """What :meth:`EstimationPipeline.process_many` gives: one row per returned estimate.

    Row r is what :meth:`~EstimationPipeline.process` returns for sample ``index[r]`` of
    the block (samples that return None have no row).
    """

    #: (m,) int64 positions in the block (the field shadows ``tuple.index``)
    index: np.ndarray  # type: ignore[assignment]
    stamp_ns: np.ndarray        #: (m,) int64
    x: np.ndarray               #: (m, n) x̂[k|k]
    P: np.ndarray               #: (m, n, n) P[k|k]
    zone: np.ndarray            #: (m,) int64
    v: np.ndarray               #: (m,)
    innovation: np.ndarray      #: (m,)
    innovation_var: np.ndarray  #: (m,)
    updated: np.ndarray         #: (m,) bool
    rejected: np.ndarray        #: (m,) int8 codes into :data:`BATCH_REJECTED`
    snapshots: list[Counters]   #: the counters after each requested position
    #: (m, 3) the estimator's ``zone_probabilities`` after each sample (imm, pf), else None
    probabilities: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.index.shape[0])


class EstimationPipeline:
    """Raw samples in, estimates out; counters for diagnostics."""

    def __init__(self, model: SandwichModel, config: PipelineConfig | None = None) -> None:
        self.model = model
        self.config = config or PipelineConfig()
        self.estimator: Estimator = make_estimator(self.config.filter, model,
                                                   self.config.filter_config)
        self.period_ns = int(round(model.sample_time * 1e9))
        self._gate = float(self.config.nis_gate or 0.0)      # 0.0: no gate
        self._psd_every = int(self.config.psd_every)
        #: None, or a recorder told of every estimator step that stands and every
        #: re-initialisation (:class:`.smoother.Trace`: what the RTS smoother needs)
        self.trace: Any = None
        #: whether the estimator gives zone probabilities (imm, pf): then each Output has them
        self.has_probabilities = getattr(self.estimator, 'zone_probabilities', None) is not None
        back = self.config.backward_restart
        self._restart_ns = int(back * 1e9) if back > 0 else None
        self._held: list[_Held] = []
        self._clock_back = False
        self.reset_counters()
        self.reset()

    def reset(self) -> None:
        """Re-initialise the filter; the next sample starts it afresh (counters kept)."""
        self.estimator.reset()
        if self.trace is not None:
            self.trace.reset()
        self.last_stamp_ns: int | None = None
        self.last_u = 0.0
        self.outliers_in_row = 0    # consecutive gate rejections
        self._held = []             # samples held as a possible new timeline (feed)
        self._clock_back = False    # the clock went back; the data has not yet

    def reset_counters(self) -> None:
        self.samples = 0            # samples received
        self.steps = 0              # estimator steps on received samples
        self.gaps = 0               # gap events
        self.lost = 0               # lost samples filled with predict steps
        self.resets = 0             # filter re-initialisations (long silence, health)
        self.rejected: Counter[str] = Counter()
        self.nis_sum = 0.0
        self.nis_count = 0
        self.inflations = 0         # gate lock-outs ended by inflating P
        self.restarts = 0           # new timelines (time went back)

    @property
    def skipped(self) -> int:
        return sum(self.rejected.values())

    @property
    def mean_nis(self) -> float:
        return self.nis_sum / self.nis_count if self.nis_count else math.nan

    # ------------------------------------------------------------------ time going back
    @property
    def held(self) -> int:
        """Samples :meth:`feed` holds now as the possible start of a new timeline."""
        return len(self._held)

    def feed(self, stamp_ns: int, u: float, velocity: float, tag: Any = None
             ) -> list[tuple[Any, Output | None]]:
        """:meth:`process` with the restart rule for time going back; what it gives for
        this sample and any held before it, as ``(tag, output or None)`` in order.

        A sample stamped more than ``backward_restart`` before the last one is held (nothing
        returned yet); :data:`RESTART_CONFIRM` of them in a row, each later than the one
        before, or one after :meth:`clock_went_back`, start a new timeline: the filter is
        re-initialised (``restarts``) and the held samples are its first ones, so a looped
        bag gives the same estimates in every loop.  A sample that does not continue them
        (a single corrupt stamp far back) lets them go to :meth:`process` as the old
        stamps they are (dropped, ``old_stamp``).  This is what the live node and the bag
        tools call.
        """
        back = self._restart_ns
        last = self.last_stamp_ns
        held = self._held
        far_back = back is not None and last is not None and 0 < stamp_ns < last - back
        if not held and not far_back:
            self._clock_back = False            # (the data did not go back with the clock)
            return [(tag, self.process(stamp_ns, u, velocity))]
        if far_back and (not held or stamp_ns > held[-1].stamp_ns):
            held.append(_Held(stamp_ns, u, velocity, tag))
            if self._clock_back or len(held) >= RESTART_CONFIRM:
                return self.restart()
            return []
        self._held = []
        out = [(h.tag, self.process(h.stamp_ns, h.u, h.velocity)) for h in held]
        out.append((tag, self.process(stamp_ns, u, velocity)))
        return out

    def restart(self) -> list[tuple[Any, Output | None]]:
        """A new timeline: re-initialise the filter (``restarts``), then take the held
        samples (what :meth:`process` gives for each, as :meth:`feed`)."""
        held = self._held
        self.reset()
        self.restarts += 1
        return [(h.tag, self.process(h.stamp_ns, h.u, h.velocity)) for h in held]

    def clock_went_back(self) -> list[tuple[Any, Output | None]]:
        """The clock the samples are stamped on jumped back (the live node's clock jump
        callback): restart now with the held samples, or at the next sample stamped
        ``backward_restart`` back; nothing happens if the data's stamps do not go back."""
        if self._restart_ns is None:
            return []
        if self._held:
            return self.restart()
        if self.last_stamp_ns is not None:
            self._clock_back = True
        return []

    def process(self, stamp_ns: int, u: float, velocity: float) -> Output | None:
        """Handle one received sample; ``None`` if it was dropped (counted in ``rejected``)."""
        self.samples += 1
        if stamp_ns <= 0:
            self.rejected['zero_stamp'] += 1
            return None
        last = self.last_stamp_ns
        if last is not None:
            if stamp_ns == last:
                self.rejected['duplicate_stamp'] += 1
                return None
            if stamp_ns < last:
                self.rejected['old_stamp'] += 1
                return None
            steps = int(round((stamp_ns - last) / self.period_ns))
            if (stamp_ns - last) > self.config.gap_factor * self.period_ns and steps > 1:
                self.gaps += 1
                missing = steps - 1
                trace = self.trace
                if missing > self.config.max_fill:
                    self.resets += 1
                    self.estimator.reset()
                    if trace is not None:
                        trace.reset()
                else:
                    for _ in range(missing):    # predict-only, the last input held
                        filled = self.estimator.step(self.last_u, None)
                        if trace is not None:
                            trace.step(filled, output=False)
                    self.lost += missing
        rejected: str | None = None
        u = float(u)
        if not abs(u) <= self.config.max_abs_voltage:          # NaN fails it too
            rejected = 'bad_voltage'
            u = self.last_u
        y: float | None = float(velocity) * self.model.velocity_scale
        if rejected or not abs(float(velocity)) <= self.config.max_abs_velocity:
            rejected = rejected or 'bad_velocity'
            y = None
        if rejected:
            self.rejected[rejected] += 1
        if self._gate and y is not None:
            result, rejected = self._gated_step(u, y)
        else:
            result = self.estimator.step(u, y)
        every = self._psd_every
        if not self._healthy(result) or (
                every and (self.steps + 1) % every == 0 and not fast.psd_ok(result.P)):
            self.resets += 1
            self.rejected['unhealthy'] += 1
            self.estimator.reset()
            if self.trace is not None:
                self.trace.reset()
            result = self.estimator.step(u, None if rejected else y)
        if self.trace is not None:
            self.trace.step(result, output=True)
        self.last_stamp_ns = stamp_ns
        self.last_u = u
        self.steps += 1
        if result.updated and result.innovation_var > 0:
            # ν²/S as a product: `ν ** 2` raises OverflowError for a huge (corrupt) ν
            self.nis_sum += result.innovation * result.innovation / result.innovation_var
            self.nis_count += 1
        if self.has_probabilities:
            probs = self.estimator.zone_probabilities  # type: ignore[attr-defined]
            return Output(stamp_ns, result, rejected, None if probs is None else probs.copy())
        return Output(stamp_ns, result, rejected)

    def _gated_step(self, u: float, y: float) -> tuple[StepResult, str | None]:
        """The step with the innovation gate: ν²/S above ``nis_gate`` makes it predict-only
        (``outlier``), unless ``gate_limit`` samples in a row were: then P[k|k−1] is inflated
        by f = (ν²/gate − R)/(S − R), so that this sample's ν²/S is the gate, and it is used.

        The step is taken, and undone if it must not stand: ν and S are the prior's, which
        is what the step computes first anyway.
        """
        est = self.estimator
        saved = _snapshot(est)
        result = est.step(u, y)
        nu, S = result.innovation, result.innovation_var
        if not result.updated or not nu * nu > self._gate * S:   # within the gate (or unused)
            self.outliers_in_row = 0
            return result, None
        _restore(est, saved)
        if self.outliers_in_row < self.config.gate_limit:
            self.outliers_in_row += 1
            self.rejected['outlier'] += 1
            return est.step(u, None), 'outlier'
        R = float(getattr(est, 'R', 0.0))
        factor = (nu * nu / self._gate - R) / (S - R) if S > R else math.inf
        if _inflate(est, max(factor, 1.0) if math.isfinite(factor) else 1e6):
            self.inflations += 1
            if self.trace is not None:
                self.trace.prior_changed()
        self.outliers_in_row = 0
        return est.step(u, y), None

    # ------------------------------------------------------------------ whole blocks
    def counters(self) -> Counters:
        """A snapshot of the counters."""
        return Counters(self.config.filter, self.samples, self.steps, self.gaps, self.lost,
                        self.resets, dict(self.rejected), self.nis_sum, self.nis_count,
                        self.inflations, self.restarts)

    def _whole_sequence_ok(self) -> bool:
        """Whether the estimator's ``run`` is its ``step`` in a loop, bit for bit: the paper's
        filters with the generated scalar step (up to ``fast.MAX_SCALAR_ORDER`` states), whose
        whole-sequence loops do the same operations in the same order, and the ``imm`` with
        its C step (:mod:`.cimm`, whose ``run`` loops over that step).  Other estimators
        (and larger models, whose step is the numpy reference) take every sample alone."""
        from .imm import IMMEstimator

        est = self.estimator
        fast_run = ((type(est) is SwitchedKalmanFilter and est.name in ('mkf', 'mkf_paper', 'kf')
                     and getattr(est, '_scalar', None) is not None)
                    or (type(est) is IMMEstimator and est.backend == 'c'))
        return (fast_run
                and not self._gate              # the gate decides sample by sample
                and self.trace is None)         # the smoother's record, step by step

    def process_many(self, stamp_ns: Any, u: Any, velocity: Any,
                     snapshots: Sequence[int] = ()) -> Batch:
        """:meth:`process` over a block of samples, in order, giving the same estimates, state
        and counters; ``snapshots``: positions after which to record :meth:`counters`.

        Stretches that :meth:`process` would take without any special case (stamp > 0 and
        one sample time after the previous one, within ``gap_factor``; finite input and
        measurement) go to the estimator's whole-sequence ``run``, the same arithmetic as
        its ``step`` (see :mod:`.fast`); an unhealthy result inside one sends the stretch
        back to where it occurred, so the reset happens as in :meth:`process`.  Everything
        else is :meth:`process` itself.
        """
        stamps = np.ascontiguousarray(stamp_ns, dtype=np.int64).reshape(-1)
        us = np.ascontiguousarray(u, dtype=float).reshape(-1)
        vel = np.ascontiguousarray(velocity, dtype=float).reshape(-1)
        N = stamps.shape[0]
        if us.shape != (N,) or vel.shape != (N,):
            msg = f'process_many: expected arrays of one length, found {N}, {us.shape}, {vel.shape}'
            raise ValueError(msg)
        n = self.model.n
        ys = vel * self.model.velocity_scale               # what process computes per sample
        out_x = np.empty((N, n))
        out_P = np.empty((N, n, n))
        out_z = np.empty(N, dtype=np.int64)
        out_v = np.empty(N)
        out_nu = np.empty(N)
        out_S = np.empty(N)
        out_upd = np.empty(N, dtype=bool)
        out_rej = np.zeros(N, dtype=np.int8)
        # the zone probabilities (imm, pf) after each sample, as the live node publishes them
        out_p = np.empty((N, 3)) if self.has_probabilities else None
        have = np.zeros(N, dtype=bool)
        snaps = sorted(int(p) for p in snapshots if 0 <= int(p) < N)
        taken: list[Counters] = []
        si = 0                                             # next snapshot to take

        def snap_through(last: int) -> None:
            """Snapshots at positions ≤ last, with the counters as they are now."""
            nonlocal si
            while si < len(snaps) and snaps[si] <= last:
                taken.append(self.counters())
                si += 1

        #: outputs given at position k for other samples than k alone (a restart takes
        #: the held samples: :meth:`feed`), in order; they get the row position k
        extra: dict[int, list[Output]] = {}

        def one(k: int) -> None:
            outs = self.feed(int(stamps[k]), float(us[k]), float(vel[k]), k)
            if len(outs) == 1 and outs[0][0] == k:
                o = outs[0][1]
                if o is not None:
                    r = o.result
                    out_x[k] = r.x
                    out_P[k] = r.P
                    out_z[k] = r.zone
                    out_v[k] = r.v
                    out_nu[k] = r.innovation
                    out_S[k] = r.innovation_var
                    out_upd[k] = r.updated
                    out_rej[k] = BATCH_REJECTED.index(o.rejected)
                    if out_p is not None:
                        out_p[k] = o.probabilities
                    have[k] = True
            elif outs:
                extra[k] = [o for _, o in outs if o is not None]
            snap_through(k)

        k = 0
        if self._whole_sequence_ok() and N >= MIN_STRETCH:
            period = self.period_ns
            limit = self.config.gap_factor * period
            with np.errstate(invalid='ignore'):    # NaN fails the bounds, as in process
                good = ((stamps > 0) & (np.abs(us) <= self.config.max_abs_voltage)
                        & (np.abs(vel) <= self.config.max_abs_velocity))
            d = stamps[1:] - stamps[:-1]
            with np.errstate(invalid='ignore', over='ignore'):
                steps = np.rint(d / period)
            # a step that process takes as it comes: later, and not a gap (|d| < 2⁵² keeps
            # the float tests exact, as process's int/float ones are)
            plain = (d > 0) & (d < 2 ** 52) & ~((d > limit) & (steps > 1))
            follows = np.zeros(N, dtype=bool)              # sample k is clean after sample k−1
            follows[1:] = good[1:] & plain
            breaks = np.flatnonzero(~follows)              # where a clean stretch must stop
            while k < N:
                if good[k] and self._takes_plainly(int(stamps[k])):
                    j = int(breaks[np.searchsorted(breaks, k, side='right')]) if (
                        breaks.size and breaks[-1] > k) else N
                    if j - k >= MIN_STRETCH:
                        stop = self._stretch(k, j, stamps, us, ys, out_x, out_P, out_z, out_v,
                                             out_nu, out_S, out_upd, out_p, have, snaps, taken,
                                             si)
                        si = len(taken)
                        if stop < j:                       # unhealthy there: process resets
                            one(stop)
                            stop += 1
                        k = stop
                        continue
                    for i in range(k, j):
                        one(i)
                    k = j
                    continue
                one(k)
                k += 1
        for i in range(k, N):
            one(i)
        idx = np.flatnonzero(have)
        if extra:
            return self._with_extra(idx, extra, stamps, out_x, out_P, out_z, out_v, out_nu,
                                    out_S, out_upd, out_rej, out_p, taken)
        return Batch(idx, stamps[idx], out_x[idx], out_P[idx], out_z[idx], out_v[idx],
                     out_nu[idx], out_S[idx], out_upd[idx], out_rej[idx], taken,
                     None if out_p is None else out_p[idx])

    @staticmethod
    def _with_extra(idx: np.ndarray, extra: dict[int, list[Output]], stamps: np.ndarray,
                    *cols: Any) -> Batch:
        """The :class:`Batch` of :meth:`process_many` when restarts gave several outputs
        at one position (rows in output order; their ``index`` is that position)."""
        out_x, out_P, out_z, out_v, out_nu, out_S, out_upd, out_rej, out_p, taken = cols
        rows: list[tuple[int, int, Any, Any, int, float, float, float, bool, int, Any]] = []
        for k in idx:
            k = int(k)
            rows.append((k, int(stamps[k]), out_x[k], out_P[k], int(out_z[k]), out_v[k],
                         out_nu[k], out_S[k], bool(out_upd[k]), int(out_rej[k]),
                         None if out_p is None else out_p[k]))
        for k, outs in extra.items():
            for o in outs:
                r = o.result
                rows.append((k, o.stamp_ns, r.x, r.P, int(r.zone), r.v, r.innovation,
                             r.innovation_var, bool(r.updated), BATCH_REJECTED.index(o.rejected),
                             o.probabilities))
        rows.sort(key=lambda row: row[0])         # stable: the outputs at k stay in order
        n = out_x.shape[1]
        m = len(rows)
        return Batch(
            np.array([r[0] for r in rows], dtype=np.int64),
            np.array([r[1] for r in rows], dtype=np.int64),
            np.array([r[2] for r in rows], dtype=float).reshape(m, n),
            np.array([r[3] for r in rows], dtype=float).reshape(m, n, n),
            np.array([r[4] for r in rows], dtype=np.int64),
            np.array([r[5] for r in rows], dtype=float),
            np.array([r[6] for r in rows], dtype=float),
            np.array([r[7] for r in rows], dtype=float),
            np.array([r[8] for r in rows], dtype=bool),
            np.array([r[9] for r in rows], dtype=np.int8),
            taken,
            None if out_p is None else np.array([r[10] for r in rows], dtype=float).reshape(m, 3))

    def _takes_plainly(self, stamp_ns: int) -> bool:
        """Whether :meth:`process` takes a sample at this stamp without any special case."""
        if stamp_ns <= 0 or self._held or self._clock_back:
            return False
        last = self.last_stamp_ns
        if last is None:
            return True
        if stamp_ns <= last:
            return False
        steps = int(round((stamp_ns - last) / self.period_ns))
        return not ((stamp_ns - last) > self.config.gap_factor * self.period_ns and steps > 1)

    def _stretch(self, k: int, j: int, stamps: np.ndarray, us: np.ndarray, ys: np.ndarray,
                 out_x: np.ndarray, out_P: np.ndarray, out_z: np.ndarray, out_v: np.ndarray,
                 out_nu: np.ndarray, out_S: np.ndarray, out_upd: np.ndarray,
                 out_p: np.ndarray | None, have: np.ndarray, snaps: list[int],
                 taken: list[Counters], si: int) -> int:
        """Samples k … j−1, clean, in one ``run``; returns where to go on (j, or the first
        unhealthy sample, which :meth:`process` then takes)."""
        est = self.estimator
        saved: Any
        if isinstance(est, SwitchedKalmanFilter):          # its run writes x and P in place
            saved = (est.x.copy(), est.P.copy(), est.o_prev, est.v_prev, est.k)
        else:
            saved = _snapshot(est)
        res = est.run(us[k:j], ys[k:j])
        ok = _healthy_rows(res.x, res.P, res.v)
        every = self._psd_every
        if every:                                          # the steps process tests for PSD
            first = (-(self.steps + 1)) % every            # row r is step self.steps + r + 1
            ok[first::every] &= _psd_rows(res.P[first::every])
        bad = np.flatnonzero(~ok)
        if bad.size:                                       # back to before it; run up to it
            stop = int(bad[0])
            if isinstance(est, SwitchedKalmanFilter):
                est.x, est.P, est.o_prev, est.v_prev, est.k = saved
            else:
                _restore(est, saved)
            if stop:
                res = est.run(us[k:k + stop], ys[k:k + stop])
            j = k + stop
        L = j - k
        if L:
            sl = slice(k, j)
            out_x[sl] = res.x[:L]
            out_P[sl] = res.P[:L]
            out_z[sl] = res.zone[:L]
            out_v[sl] = res.v[:L]
            out_nu[sl] = res.innovation[:L]
            out_S[sl] = res.innovation_var[:L]
            out_upd[sl] = res.updated[:L]
            if out_p is not None:
                out_p[sl] = res.zone_probabilities[:L]     # type: ignore[attr-defined]
            have[sl] = True
            nu, S, upd = res.innovation[:L], res.innovation_var[:L], res.updated[:L]
            with np.errstate(all='ignore'):
                counted = upd & (S > 0)
                terms = np.where(counted, nu * nu / np.where(counted, S, 1.0), 0.0)
            # ν²/S summed one by one as process does (float addition in order)
            nis = list(accumulate(terms[counted].tolist(), initial=self.nis_sum))
            ncount = np.cumsum(counted)
            base_samples, base_steps, base_count = self.samples, self.steps, self.nis_count
            while si < len(snaps) and snaps[si] < j:
                p = snaps[si] - k                          # within the stretch
                c = int(ncount[p])
                taken.append(Counters(self.config.filter, base_samples + p + 1, base_steps + p + 1,
                                      self.gaps, self.lost, self.resets, dict(self.rejected),
                                      nis[c], base_count + c, self.inflations))
                si += 1
            self.samples += L
            self.steps += L
            self.nis_sum = nis[-1]
            self.nis_count += int(ncount[-1])
            self.last_stamp_ns = int(stamps[j - 1])
            self.last_u = float(us[j - 1])
        return j

    @staticmethod
    def _healthy(r: StepResult) -> bool:
        """Finite x̂, P and v̂, P symmetric to 1e-9 of its largest entry (:func:`fast.healthy`)."""
        return fast.healthy(r)


def _healthy_rows(x: np.ndarray, P: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`fast.healthy` per row: finite x̂, P, v̂ and P symmetric to 1e-9 of its largest entry."""
    with np.errstate(invalid='ignore', over='ignore'):
        ok = np.isfinite(v) & np.isfinite(x).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
        aP = np.abs(P)
        scale = np.maximum(aP.max(axis=(1, 2), initial=0.0), 1e-300)
        asym = np.abs(P - P.transpose(0, 2, 1)).max(axis=(1, 2), initial=0.0)
    return ok & (asym <= 1e-9 * scale)


def _psd_rows(P: np.ndarray) -> np.ndarray:
    """:func:`fast.psd_ok` per row of a stack (m, n, n), the same operations in the same order
    (so the same answer bit for bit): a Cholesky factorisation of P + δI, δ = 1e-12 max diag P."""
    m, n = P.shape[0], P.shape[-1]
    ok = np.ones(m, dtype=bool)
    if not m:
        return ok
    with np.errstate(all='ignore'):
        diag = np.diagonal(P, axis1=1, axis2=2)
        delta = 1e-12 * np.maximum(diag.max(axis=1), 0.0)
        L = np.zeros_like(P)
        for j in range(n):
            sj = P[:, j, j] + delta
            for q in range(j):
                sj = sj - L[:, j, q] * L[:, j, q]
            ok &= sj > 0.0
            d = np.sqrt(np.where(ok, sj, 1.0))
            L[:, j, j] = d
            for i in range(j + 1, n):
                t = P[:, i, j]
                for q in range(j):
                    t = t - L[:, i, q] * L[:, j, q]
                L[:, i, j] = t / d
    return ok


def _snapshot(est: Estimator) -> dict[str, Any]:
    """What undoing one step needs.  The paper's filters, ``mkf_aug`` and ``imm`` replace
    their state at every step (a tuple, new arrays, a new list), never change it in place,
    so a copy of the attribute dict is enough; other estimators (the particle filter: its
    particles and random generator) get a deep copy, the model shared."""
    from .augmented import AugmentedMKF
    from .imm import IMMEstimator

    if type(est) in (SwitchedKalmanFilter, AugmentedMKF, IMMEstimator):
        return est.__dict__.copy()
    return copy.deepcopy(est.__dict__, {id(est.model): est.model})


def _restore(est: Estimator, saved: dict[str, Any]) -> None:
    est.__dict__.update(saved)


def _inflate(est: Estimator, factor: float) -> bool:
    """P[k|k−1] ← factor · P[k|k−1] for the estimators whose prior covariance is known here:
    the paper's filters (P), ``mkf_aug`` (Pz) and ``imm`` (each component's); False if none."""
    if isinstance(est, SwitchedKalmanFilter):
        est.P = factor * est.P
        return True
    if isinstance(getattr(est, 'Pz', None), np.ndarray):
        est.Pz = factor * est.Pz                           # type: ignore[attr-defined]
        return True
    comps = getattr(est, 'comps', None)
    if isinstance(comps, list) and all(isinstance(c, tuple) and len(c) == 3 for c in comps):
        est.comps = [(lw, mu, factor * P) for lw, mu, P in comps]  # type: ignore[attr-defined]
        return True
    return False
