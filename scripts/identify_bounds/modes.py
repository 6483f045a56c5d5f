"""The two modes of the imm's likelihood along the gain split (doc/limits.md).

Run:  .venv/bin/python scripts/identify_bounds/modes.py [--row ROW] [--start F]... [SEED ...]

For each seed (default 0 1 5 6 8) of the row (default xaxis_square_sine, the X axis at the
middle noise level; records as rows.py builds them), from each start F (default 1.0 and
0.42: the normalised truth rescaled along the split to F times L1's DC gain and refined by
the equation error with that gain held, identify.refine_projected), the imm's innovation
likelihood on the training part is maximised over every parameter θ = identify._pack(p)
and the noise x = ln(q1, q2, r) (Q = blockdiag(q1 I, q2 I)), by Levenberg–Marquardt on
Fisher scoring with finite-difference derivatives of ν and S (as identify.estimate_noise
does for the noise alone). Printed per start: where it ends (L1's gain over the truth's,
D1 error, the MKF ratio of identify.compare_with_truth with the noise refitted for the MKF
as identify does) and −ln L.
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

from sandwich_estimator.errors import ModelError
from sandwich_estimator.identify import (
    WARMUP,
    NoiseEstimate,
    SandwichParams,
    _innovations,
    _nll,
    _pack,
    _scaled,
    _stable,
    _unpack,
    compare_with_truth,
    estimate_noise,
    l1_gain,
    normalise,
    refine_projected,
)


def maximise(p: SandwichParams, noise: NoiseEstimate, u: np.ndarray, y: np.ndarray, *,
             velocity_scale: float, max_iter: int = 30) -> tuple[SandwichParams, NoiseEstimate]:
    """The imm's −ln L minimised over (θ, ln q1, ln q2, ln r) from (p, noise)."""
    n1, n2 = p.n1, p.n2
    theta = _pack(p)
    nt = theta.shape[0]
    x = np.concatenate([theta, np.log(np.maximum([noise.q1, noise.q2, noise.r], 1e-300))])
    x[nt:] = np.maximum(x[nt:], math.log(noise.r) - 20.0)
    evals = 0

    def run(x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        nonlocal evals
        evals += 1
        q = _unpack(x[:nt], n1, n2)
        if not (_stable(q.a1) and _stable(q.a2)):
            return None
        q1, q2, r = np.exp(x[nt:])
        try:
            model = q.to_model(Q=np.diag([q1] * n1 + [q2] * n2), R=float(r),
                               velocity_scale=velocity_scale)
        except ModelError:
            return None
        nu, S = _innovations(model, u, y, 'imm')
        nu, S = nu[WARMUP:], S[WARMUP:]
        return (nu, S) if np.all(np.isfinite(nu)) and np.all(S > 0) else None

    cur = run(x)
    if cur is None:
        msg = 'the imm diverges from this start'
        raise RuntimeError(msg)
    best = _nll(*cur)
    lam = 1e-2
    k = x.shape[0]
    for _ in range(max_iter):
        nu, S = cur
        h = 1e-4 * np.maximum(np.abs(x), 1e-3)
        h[nt:] = 1e-3
        dnu = np.zeros((nu.shape[0], k))
        dS = np.zeros((nu.shape[0], k))
        for i in range(k):
            d = np.zeros(k)
            d[i] = h[i]
            out = run(x + d)
            if out is not None:
                dnu[:, i] = (out[0] - nu) / h[i]
                dS[:, i] = (out[1] - S) / h[i]
        g = dnu.T @ (nu / S) + 0.5 * dS.T @ (1.0 / S - nu ** 2 / S ** 2)
        a = dnu / np.sqrt(S)[:, None]
        b = dS / S[:, None]
        F = a.T @ a + 0.5 * b.T @ b
        gain = 0.0
        for _ in range(10):
            step = -np.linalg.solve(F + lam * np.diag(np.diag(F) + 1e-12), g)
            out = run(x + step)
            value = _nll(*out) if out is not None else math.inf
            if out is not None and value < best:
                gain = best - value
                x, cur, best = x + step, out, value
                lam = max(lam / 4.0, 1e-7)
                break
            lam *= 6.0
        if gain < 1e-2:
            break
    q1, q2, r = (float(v) for v in np.exp(x[nt:]))
    return _unpack(x[:nt], n1, n2), NoiseEstimate(q1, q2, r, best, evals)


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
            p, noise = maximise(start, im, ut, yt, velocity_scale=r.truth.velocity_scale)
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
