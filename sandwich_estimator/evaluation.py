"""Accuracy figures: Monte Carlo comparison of the estimators against the simulated truth.

The figure of merit is DESIGN §2's: the RMSE of each state against the *actual* simulated
state, pooled over seeds after a burn-in, and the ratio of the RMS over the L2 states to the
oracle's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ConfigError
from .filters import ESTIMATORS, FilterConfig, make_estimator
from .model import SandwichModel, excitation_input
from .plant import simulate
from .smoother import SMOOTHABLE
from .smoother import smooth as smooth_run


def l2_rms(rmse: Sequence[float], n1: int) -> float:
    """RMS over the L2 states of a per-state RMSE list: √(mean(rmse[n1:]²))."""
    tail = np.asarray(rmse, dtype=float)[n1:]
    return float(np.sqrt(np.mean(tail ** 2)))


@dataclass(frozen=True)
class Comparison:
    """The result of :func:`compare`: per estimator the per-state RMSE and the L2 ratio."""

    model: str
    excitation: str
    Q: float | list[Any]
    R: float
    seeds: tuple[int, ...]
    samples: int
    burn_in: int
    state_names: list[str]
    n1: int
    rmse: dict[str, list[float]] = field(default_factory=dict)
    zone_agreement: dict[str, float | None] = field(default_factory=dict)
    us_per_step: dict[str, float] = field(default_factory=dict)

    def ratio(self, name: str) -> float:
        """L2-state RMS of ``name`` over the oracle's."""
        return l2_rms(self.rmse[name], self.n1) / l2_rms(self.rmse['oracle'], self.n1)

    def to_json(self) -> dict[str, Any]:
        return {
            'model': self.model,
            'excitation': self.excitation,
            'Q': self.Q,
            'R': self.R,
            'seeds': list(self.seeds),
            'samples': self.samples,
            'burn_in': self.burn_in,
            'states': self.state_names,
            'estimators': {
                name: {
                    'rmse': rmse,
                    'l2_rms': l2_rms(rmse, self.n1),
                    'ratio': self.ratio(name),
                    'zone_agreement': self.zone_agreement.get(name),
                    'us_per_step': self.us_per_step.get(name),
                }
                for name, rmse in self.rmse.items()
            },
        }

    def table(self) -> str:
        """A plain-text table, one row per estimator."""
        head = ['estimator', *(f'rmse {s}' for s in self.state_names), 'L2 rms', 'ratio', 'zone ok',
                'µs/step']
        rows = []
        for name, rmse in self.rmse.items():
            agree = self.zone_agreement.get(name)
            rows.append([name, *(f'{e:.4g}' for e in rmse), f'{l2_rms(rmse, self.n1):.4g}',
                         f'{self.ratio(name):.3f}', '-' if agree is None else f'{agree:.1%}',
                         f'{self.us_per_step.get(name, math.nan):.3g}'])
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        lines = ['  '.join(h.ljust(w) for h, w in zip(head, widths))]
        lines.append('  '.join('-' * w for w in widths))
        lines += ['  '.join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
        return '\n'.join(lines)


def compare(
    model: SandwichModel,
    *,
    estimators: Sequence[str] | None = None,
    excitation: str | None = None,
    Q: Any = None,
    R: float | None = None,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    samples: int = 3000,
    burn_in: int = 200,
    smooth: bool = False,
) -> Comparison:
    """Monte Carlo RMSE per state of each estimator against the simulated truth.

    The simulation and the filters use the same noise: ``Q``, ``R`` if given, else the
    model's. The filters start from the model's ``initial`` x̂0 and P0.  With ``smooth``,
    the fixed-interval smoothers of the smoothable estimators are added as ``smooth_<name>``.
    Time per step is wall-clock time of the whole-sequence run over the samples.
    """
    if samples <= burn_in:
        msg = f'samples: expected more than burn_in={burn_in}, found {samples}'
        raise ConfigError(msg)
    names = list(estimators or ESTIMATORS)
    if 'oracle' not in names:
        names.append('oracle')
    for name in names:
        if name not in ESTIMATORS:
            msg = f'estimator: expected one of {", ".join(ESTIMATORS)}, found {name!r}'
            raise ConfigError(msg)
    model = model.with_noise(Q=Q, R=R)
    kind = excitation or model.excitation
    u = excitation_input(kind, samples)
    smoothed = [name for name in names if smooth and name in SMOOTHABLE]
    labels = names + [f'smooth_{name}' for name in smoothed]
    sq_err = {name: np.zeros(model.n) for name in labels}
    agree = {name: 0 for name in labels}
    seconds = {name: 0.0 for name in labels}
    count = 0
    for seed in seeds:
        sim = simulate(model, u, seed=seed)
        count += samples - burn_in
        runs = []
        for name in names:
            est = make_estimator(name, model, FilterConfig())
            start = time.perf_counter()
            runs.append((name, est.run(sim.u, sim.y, truth=sim.truth)))
            seconds[name] += time.perf_counter() - start
        for name in smoothed:
            start = time.perf_counter()
            runs.append((f'smooth_{name}', smooth_run(model, sim.u, sim.y, filter=name)))
            seconds[f'smooth_{name}'] += time.perf_counter() - start
        for name, res in runs:
            err = res.x[burn_in:] - sim.x[burn_in:]
            sq_err[name] += np.sum(err ** 2, axis=0)
            agree[name] += int(np.sum(res.zone[burn_in:] == sim.zone[burn_in:]))
    names = labels
    rmse = {name: np.sqrt(sq_err[name] / count).tolist() for name in names}
    us_per_step = {name: 1e6 * seconds[name] / (samples * len(seeds)) for name in names}
    zone_agreement: dict[str, float | None] = {
        name: (agree[name] / count if name not in ('kf', 'smooth_kf') else None) for name in names}
    q_out: float | list[Any] = float(model.Q[0, 0]) if np.allclose(
        model.Q, model.Q[0, 0] * np.eye(model.n)) else model.Q.tolist()
    return Comparison(model=model.name, excitation=kind, Q=q_out, R=model.R,
                      seeds=tuple(int(s) for s in seeds), samples=samples, burn_in=burn_in,
                      state_names=model.state_names, n1=model.n1, rmse=rmse,
                      zone_agreement=zone_agreement, us_per_step=us_per_step)
