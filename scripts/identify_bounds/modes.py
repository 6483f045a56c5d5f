"""The two modes of the imm's likelihood along the gain split (doc/limits.md).

Run:  .venv/bin/python scripts/identify_bounds/modes.py [--row ROW] [--start F]... [SEED ...]

For each seed (default 0 1 5 6 8) of the row (default xaxis_square_sine, the X axis at the
middle noise level; records as rows.py builds them), from each start F (default 1.0 and
0.42: the normalised truth rescaled along the split to F times L1's DC gain and refined by
the equation error with that gain held, identify.refine_projected), the imm's innovation
likelihood on the training part is maximised over every parameter and the noise
(identify.refine_likelihood). Printed per start: where it ends (L1's gain over the truth's,
D1 error, the MKF ratio of identify.compare_with_truth with the noise refitted for the MKF
as identify does) and −ln L.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rows import build_row

from sandwich_estimator.identify import (
    SandwichParams,
    _scaled,
    compare_with_truth,
    estimate_noise,
    l1_gain,
    normalise,
    refine_likelihood,
    refine_projected,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('seeds', nargs='*', type=int, default=[0, 1, 5, 6, 8])
    ap.add_argument('--row', default='xaxis_square_sine')
    ap.add_argument('--start', type=float, action='append',
                    help='a start, as a multiple of the truth\'s gain (repeat; default 1 and 0.42)')
    args = ap.parse_args()
    args.start = args.start or [1.0, 0.42]
    for seed in args.seeds:
        r = build_row(args.row, seed)
        n = r.n_train
        ut, yt = r.u[:n], r.y[:n]
        truth = SandwichParams.from_model(normalise(r.truth).model)
        g0 = l1_gain(truth)
        ends = []
        for f in args.start:
            t0 = time.monotonic()
            start = refine_projected(_scaled(truth, f), ut, yt, max_iter=60, gain=f * g0).params
            scale = float(np.var(yt)) * 1e-3
            mk = estimate_noise(start, ut, yt, scale=scale)
            im = estimate_noise(start, ut, yt, scale=scale, kind='imm', start=mk)
            p, noise = refine_likelihood(start, im, ut, yt)
            mkf = estimate_noise(p, ut, yt, scale=max(noise.q2, noise.r))
            model = p.to_model(name='mode', sample_time=r.truth.sample_time,
                               velocity_scale=r.truth.velocity_scale, Q=mkf.Q(p.n1, p.n2), R=mkf.r)
            comp = compare_with_truth(model, r.truth, r.u, r.y, n_train=n, x_true=r.x)
            ends.append(noise.nll)
            print(f'{args.row} seed {seed}, start {f:g}× the gain: ends at {l1_gain(p) / g0:.2f}× '
                  f'the gain, D1 {comp.backlash_error["D1"]:+.1%}, MKF {comp.mkf_ratio:.2f}×, '
                  f'−ln L {noise.nll:.1f} ({noise.evaluations} imm runs, '
                  f'{time.monotonic() - t0:.0f} s)', flush=True)
        if len(ends) == 2:
            print(f'  the second start\'s end ahead by {ends[0] - ends[1]:+.1f} nats', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
