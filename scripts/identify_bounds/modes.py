"""The two modes of the imm's likelihood along the gain split (doc/limits.md).

Run:  .venv/bin/python scripts/identify_bounds/modes.py [--row ROW] [--start F]... [--identify]
          [--pf N] [SEED ...]

For each seed (default 0 1 5 6 8) of the row (default xaxis_square_sine, the X axis at the
middle noise level; records as rows.py builds them), from each start F (default 1.0 and
0.42: the normalised truth rescaled along the split to F times L1's DC gain and refined by
the equation error with that gain held, identify.held_along_split), the imm's innovation
likelihood on the training part is maximised over every parameter and the noise
(identify.refine_likelihood). Printed per start: where it ends (L1's gain over the truth's,
D1 error, the MKF ratio of identify.compare_with_truth with the noise refitted for the MKF
as identify does) and −ln L.

--identify adds a start from identify's own model (its imm noise fitted there). --pf N also
prints, for the truth and for each end, −ln L by the Rao-Blackwellised particle filter
(sandwich_estimator.particle, N particles, three runs with filter seeds 1, 2, 3): close to
the exact likelihood, where the imm's is an approximation.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rows import build_row

from sandwich_estimator.identify import (
    WARMUP,
    SandwichParams,
    compare_with_truth,
    equation_error,
    estimate_noise,
    held_along_split,
    identify,
    l1_gain,
    normalise,
    refine_likelihood,
)
from sandwich_estimator.particle import ParticleConfig, ParticleFilter


def pf_nll(model, u: np.ndarray, y: np.ndarray, particles: int, seed: int) -> float:
    """−ln L of y (samples from WARMUP on) by the particle filter: Σ −ln p(y_k | y_<k), the
    predictive a mixture over the particles (the imm's Gaussian while it runs first)."""
    pf = ParticleFilter(model, ParticleConfig(particles=particles, seed=seed,
                                              x0=np.zeros(model.n), P0=1e6))
    n1, C2 = model.n1, model.C2
    total = 0.0
    for k in range(u.shape[0]):
        if pf.imm is None:
            yp = C2 @ pf.X[n1:]
            S2 = float(C2 @ pf.P2 @ C2) + pf.R
            a = np.log(np.maximum(pf.weights, 1e-300)) - 0.5 * (y[k] - yp) ** 2 / S2
            top = float(a.max())
            ll = top + math.log(float(np.exp(a - top).sum())) - 0.5 * math.log(2 * math.pi * S2)
            pf.step(float(u[k]), float(y[k]))
        else:
            res = pf.step(float(u[k]), float(y[k]))
            S = res.innovation_var
            ll = -0.5 * (math.log(2 * math.pi * S) + res.innovation ** 2 / S)
        if k >= WARMUP:
            total -= ll
    return total


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('seeds', nargs='*', type=int, default=[0, 1, 5, 6, 8])
    ap.add_argument('--row', default='xaxis_square_sine')
    ap.add_argument('--start', type=float, action='append',
                    help='a start, as a multiple of the truth\'s gain (repeat; default 1 and 0.42)')
    ap.add_argument('--identify', action='store_true', help="also start from identify's model")
    ap.add_argument('--pf', type=int, default=0, metavar='N',
                    help="also the particle filter's −ln L (N particles) at the truth and each end")
    args = ap.parse_args()
    args.start = args.start or [1.0, 0.42]

    def pf_line(model) -> str:
        if not args.pf:
            return ''
        vals = [pf_nll(model, ut, yt, args.pf, s) for s in (1, 2, 3)]
        return ', particle filter −ln L ' + ' '.join(f'{v:.1f}' for v in vals)
    for seed in args.seeds:
        r = build_row(args.row, seed)
        n = r.n_train
        ut, yt = r.u[:n], r.y[:n]
        tn = normalise(r.truth).model
        truth = SandwichParams.from_model(tn)
        g0 = l1_gain(truth)
        if args.pf:
            print(f'{args.row} seed {seed}, the truth{pf_line(tn)}', flush=True)
        ends = []
        starts: list[float | None] = [*args.start, *([None] if args.identify else [])]
        for f in starts:
            t0 = time.monotonic()
            if f is None:
                start = identify(r.u, r.y, truth.n1, truth.n2, sample_time=r.truth.sample_time,
                                 velocity_scale=r.truth.velocity_scale).params
                scale = float(np.var(equation_error(start, ut, yt)[WARMUP:]))
            else:
                start = held_along_split(truth, f, ut, yt).params
                scale = float(np.var(yt)) * 1e-3
            mk = estimate_noise(start, ut, yt, scale=scale)
            im = estimate_noise(start, ut, yt, scale=scale, kind='imm', start=mk)
            p, noise = refine_likelihood(start, im, ut, yt)
            mkf = estimate_noise(p, ut, yt, scale=max(noise.q2, noise.r))
            model = p.to_model(name='mode', sample_time=r.truth.sample_time,
                               velocity_scale=r.truth.velocity_scale, Q=mkf.Q(p.n1, p.n2), R=mkf.r)
            comp = compare_with_truth(model, r.truth, r.u, r.y, n_train=n, x_true=r.x)
            ends.append(noise.nll)
            at = p.to_model(name='mode', Q=noise.Q(p.n1, p.n2), R=noise.r)  # the imm's noise
            where = "identify's model" if f is None else f'{f:g}× the gain'
            print(f'{args.row} seed {seed}, start {where}: ends at {l1_gain(p) / g0:.3f}× '
                  f'the gain, D1 {comp.backlash_error["D1"]:+.1%}, MKF {comp.mkf_ratio:.2f}×, '
                  f'−ln L {noise.nll:.1f} ({noise.evaluations} imm runs, '
                  f'{time.monotonic() - t0:.0f} s){pf_line(at)}', flush=True)
        if len(ends) == 2:
            print(f'  the second start\'s end ahead by {ends[0] - ends[1]:+.1f} nats', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
