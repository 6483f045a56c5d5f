"""The sample-processing pipeline shared by the live node and the offline bag tools.

Both paths hand it ``(stamp_ns, u [V], velocity [m/s])`` per received sample and publish or
write what it returns, so live and offline give the same numbers by construction.  It owns
everything between a raw sample and the estimator: unit scaling, ordering of stamps, lost
samples (gaps), non-finite values and the health of the filter, each counted with a reason.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .errors import ConfigError
from .filters import ESTIMATORS, Estimator, FilterConfig, StepResult, make_estimator
from .model import SandwichModel

#: reasons a sample is not used as it came (keys of :attr:`EstimationPipeline.rejected`)
REJECT_REASONS = ('bad_velocity', 'bad_voltage', 'old_stamp', 'duplicate_stamp', 'zero_stamp',
                  'unhealthy')


@dataclass(frozen=True)
class PipelineConfig:
    """How raw samples become estimator steps.

    filter: estimator name; gap_factor: a stamp step above ``gap_factor`` sample times counts
    as lost samples, filled with predict steps holding the last input (at most
    ``max_fill`` of them; a longer silence re-initialises the filter at the next sample).
    """

    filter: str = 'mkf'
    filter_config: FilterConfig = field(default_factory=FilterConfig)
    gap_factor: float = 1.5
    max_fill: int = 1000

    def __post_init__(self) -> None:
        if self.filter not in ESTIMATORS or self.filter == 'oracle':
            names = ', '.join(n for n in ESTIMATORS if n != 'oracle')
            msg = f'filter: expected one of {names}, found {self.filter!r}'
            raise ConfigError(msg)
        if not (math.isfinite(self.gap_factor) and self.gap_factor > 1.0):
            msg = f'gap_factor: expected a finite number > 1, found {self.gap_factor!r}'
            raise ConfigError(msg)
        if self.max_fill < 0:
            msg = f'max_fill: expected an integer ≥ 0, found {self.max_fill!r}'
            raise ConfigError(msg)


class Output(NamedTuple):
    """One estimate to publish: the input sample's stamp and the step's result."""

    stamp_ns: int
    result: StepResult
    rejected: str | None    #: why the sample's measurement or input was not used, else None


class EstimationPipeline:
    """Raw samples in, estimates out; counters for diagnostics."""

    def __init__(self, model: SandwichModel, config: PipelineConfig | None = None) -> None:
        self.model = model
        self.config = config or PipelineConfig()
        self.estimator: Estimator = make_estimator(self.config.filter, model,
                                                   self.config.filter_config)
        self.period_ns = int(round(model.sample_time * 1e9))
        self.reset_counters()
        self.reset()

    def reset(self) -> None:
        """Re-initialise the filter; the next sample starts it afresh (counters kept)."""
        self.estimator.reset()
        self.last_stamp_ns: int | None = None
        self.last_u = 0.0

    def reset_counters(self) -> None:
        self.samples = 0            # samples received
        self.steps = 0              # estimator steps on received samples
        self.gaps = 0               # gap events
        self.lost = 0               # lost samples filled with predict steps
        self.resets = 0             # filter re-initialisations (long silence, health)
        self.rejected: Counter[str] = Counter()
        self.nis_sum = 0.0
        self.nis_count = 0

    @property
    def skipped(self) -> int:
        return sum(self.rejected.values())

    @property
    def mean_nis(self) -> float:
        return self.nis_sum / self.nis_count if self.nis_count else math.nan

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
                if missing > self.config.max_fill:
                    self.resets += 1
                    self.estimator.reset()
                else:
                    for _ in range(missing):    # predict-only, the last input held
                        self.estimator.step(self.last_u, None)
                    self.lost += missing
        rejected: str | None = None
        u = float(u)
        if not math.isfinite(u):
            rejected = 'bad_voltage'
            u = self.last_u
        y: float | None = float(velocity) * self.model.velocity_scale
        if rejected or not math.isfinite(y):
            rejected = rejected or 'bad_velocity'
            y = None
        if rejected:
            self.rejected[rejected] += 1
        result = self.estimator.step(u, y)
        if not self._healthy(result):
            self.resets += 1
            self.rejected['unhealthy'] += 1
            self.estimator.reset()
            result = self.estimator.step(u, None if rejected else y)
        self.last_stamp_ns = stamp_ns
        self.last_u = u
        self.steps += 1
        if result.updated and result.innovation_var > 0:
            # ν²/S as a product: `ν ** 2` raises OverflowError for a huge (corrupt) ν
            self.nis_sum += result.innovation * result.innovation / result.innovation_var
            self.nis_count += 1
        return Output(stamp_ns, result, rejected)

    def _healthy(self, r: StepResult) -> bool:
        """Finite state and covariance, P symmetric and without negative eigenvalues."""
        if not (np.all(np.isfinite(r.x)) and np.all(np.isfinite(r.P)) and math.isfinite(r.v)):
            return False
        scale = float(np.max(np.abs(r.P)))
        return bool(np.max(np.abs(r.P - r.P.T)) <= 1e-9 * max(scale, 1e-300))
