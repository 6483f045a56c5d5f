"""Cramér–Rao bounds for the issue-8 rows, and what ±1σ_CRB along the gain split costs the MKF.

Run:  .venv/bin/python scripts/identify_bounds/crb.py [ROW ...] [--draws K] [--seed-check]

For each row (records exactly as the shipped bags / test_identify build them, rows.py):

* the normalised truth (identify.normalise: eq. 22-24 form, m1 = 1, B22[0] = 1) and its
  parameter vector θ = identify._pack(p) = [a1, b1, ln m2, ln D1, ln D2, a2, b22…b2n];
* three Fisher informations on the TRAINING part (first 70 %, what identify() fits on):
  OE     J = ∂y/∂θ of the noise-free simulation (identify.respond) by central differences,
         F = JᵀJ / R  (white measurement noise of the row's R; process noise ignored);
  GENIE  the same but J along the record's own noisy trajectory with the process noise
         w[k] of the record known (the plant's own draws, mapped x' = T x): since the
         law of w does not depend on θ, FIM(y) ≤ FIM(y, w) = E_w[J_wᵀJ_w]/R, so this is a
         rigorous lower bound on the variance (for this w realisation) when Q ≠ 0;
  INNOV  the Kalman innovation form on the record: MKF (the package's filter, true Q', R,
         x̂0 = 0, P0 = 1e6 I), F = Σ_(k≥50) ∂ν∂νᵀ/S + ½ ∂S∂Sᵀ/S² (∂ by central differences):
         the Gaussian-innovation (PEM/ML) information with process noise included; for this
         switched nonlinear plant the MKF is not the exact conditional mean, so this is an
         approximation of the true CRB, not a strict bound;
* CRB std of g = ln(L1 DC gain) = ln(Σb1/(1+Σa1)) (the gain split: o, D and v scale with it
  against B22[0] = 1), of ln D1, ln D2 (≈ relative std) — marginal, all other θ free;
* the split direction δ = F⁻¹∇g/σ_g (the 1σ move of g with every other parameter at its
  conditional best: the ridge of the likelihood); θ± = θ0 ± δ is still normalised;
  MKF L2-state RMSE ratio of the model at θ± over the true model, with the package's
  identify.compare_with_truth (validation part, burn-in 200, truth mapped x' = T x), the
  filter given the true Q' = T Q Tᵀ and R (parameter error only) and also Q, R re-fitted by
  identify.estimate_noise on the training part (as identify() does);
* K draws θ ~ N(θ0, F⁻¹) (an efficient unbiased estimator's spread): median / 90th
  percentile of the MKF ratio and the fraction ≤ 1.2.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rows import ROWS, build_row

from sandwich_estimator.filters import FilterConfig, SwitchedKalmanFilter
from sandwich_estimator.identify import (
    SandwichParams,
    _pack,
    _unpack,
    backlash_run,
    compare_with_truth,
    estimate_noise,
    mkf_l2_rmse,
    normalise,
    respond,
)
from sandwich_estimator.model import backlash_step
from sandwich_estimator.plant import Plant

WARM = 50          # innovation samples dropped (P0 = 1e6 transient), as identify.WARMUP
BURN = 200         # compare_with_truth's burn-in


def names_of(n1: int, n2: int) -> list[str]:
    return ([f'a1{i+1}' for i in range(n1)] + [f'b1{i+1}' for i in range(n1)]
            + ['ln m2', 'ln D1', 'ln D2'] + [f'a2{i+1}' for i in range(n2)]
            + [f'b2{i+2}' for i in range(n2 - 1)])


def model_of(theta, n1, n2, truth_n, Q=None, R=None):
    p = _unpack(theta, n1, n2)
    m = truth_n.model
    return p.to_model(name='perturbed', sample_time=m.sample_time,
                      velocity_scale=m.velocity_scale,
                      Q=m.Q if Q is None else Q, R=m.R if R is None else R)


def process_noise(truth, N, seed):
    """The plant's own draws (plant.Plant: w = L z, then r = √R z', every sample)."""
    pl = Plant(truth, seed=seed)
    rng = np.random.default_rng(seed)
    W = np.empty((N, truth.n))
    r = np.empty(N)
    for k in range(N):
        W[k] = pl._L @ rng.standard_normal(truth.n)
        r[k] = pl._sqrtR * float(rng.standard_normal())
    return W, r


def sim_w(model, u, W):
    """plant.Plant.step with a given process noise W (no measurement noise): y = C x."""
    n1, n = model.n1, model.n
    bl = model.backlash
    A, B, C, C1, B22 = model.A, model.B, model.C, model.C1, model.B22
    x = np.zeros(n)
    o_prev = None
    v_prev = 0.0
    y = np.empty(u.shape[0])
    for k in range(u.shape[0]):
        o = float(C1 @ x[:n1])
        op = o if o_prev is None else o_prev
        zone, v = backlash_step(o, op, v_prev, bl.m1, bl.m2, bl.D1, bl.D2)
        y[k] = float(C @ x)
        eta = np.zeros(n)
        eta[n1:] = B22 * model.eta_scale(zone, v_prev)
        x = A[zone] @ x + B * u[k] + eta + W[k]
        o_prev, v_prev = o, v
    return y


def central_jac(f, theta, h):
    cols = []
    for i in range(theta.shape[0]):
        d = np.zeros_like(theta)
        d[i] = h * max(1.0, abs(theta[i]))
        cols.append((f(theta + d) - f(theta - d)) / (2 * d[i]))
    return np.stack(cols, axis=-1)


def grad_g(theta, n1):
    """∇ of g = ln(L1 DC gain) = ln(Σ b1) − ln(1 + Σ a1)."""
    g = np.zeros_like(theta)
    a1, b1 = theta[:n1], theta[n1:2 * n1]
    g[:n1] = -1.0 / (1.0 + a1.sum())  # d ln|.| : sign-safe
    g[n1:2 * n1] = 1.0 / b1.sum()
    return g


def mkf_ratio(model, nz, row):
    n = row.n_train
    xt = row.x[n:] @ nz.T.T
    a = np.asarray(mkf_l2_rmse(model, row.u[n:], row.y[n:], xt, burn_in=BURN))
    b = np.asarray(mkf_l2_rmse(nz.model, row.u[n:], row.y[n:], xt, burn_in=BURN))
    return float(np.sqrt(np.mean(a ** 2)) / np.sqrt(np.mean(b ** 2))), (a / b).tolist()


def analyse(name: str, draws: int, seed: int = 0, quick: bool = False) -> dict:
    t0 = time.time()
    row = build_row(name, seed)
    truth = row.truth
    nz = normalise(truth)
    p0 = SandwichParams.from_model(nz.model)
    n1, n2 = p0.n1, p0.n2
    th0 = _pack(p0)
    n = row.n_train
    ut, yt = row.u[:n], row.y[:n]
    R = truth.R
    out: dict = {'row': name, 'seed': row.seed, 'R': R, 'sigma': math.sqrt(R),
                 'Q': float(truth.Q[0, 0]), 'n_train': n, 'n_val': row.u.shape[0] - n,
                 'params': names_of(n1, n2), 'theta0': th0.tolist(),
                 'D1': p0.D1, 'D2': p0.D2}
    # sanity: _unpack(_pack) and respond reproduce the noise-free truth
    y_nf = respond(p0, ut).y
    # ---------------- OE information
    f_oe = lambda th: respond(_unpack(th, n1, n2), ut).y
    J = central_jac(f_oe, th0, 1e-6)
    J2 = central_jac(f_oe, th0, 1e-5)
    F = {'OE': J.T @ J / R}
    F_oe_h2 = J2.T @ J2 / R
    # ---------------- genie: process noise known (the record's own realisation)
    W, r = process_noise(truth, row.u.shape[0], row.seed)
    Wn = W @ nz.T.T
    y_chk = sim_w(nz.model, ut, Wn[:n]) + r[:n]
    out['genie_reproduces_record'] = float(np.max(np.abs(y_chk - yt)))
    if not quick:
        f_g = lambda th: sim_w(model_of(th, n1, n2, nz), ut, Wn[:n])
        Jg = central_jac(f_g, th0, 1e-6)
        F['GENIE'] = Jg.T @ Jg / R
    # ---------------- genie-L1: the L1 process noise known, the rest the exact likelihood
    # Given w1, ô and v̂ are deterministic functions of θ, and y = L2(v) + L2 process noise
    # + r is linear Gaussian: the Kalman filter of L2 alone gives the exact likelihood.
    # FIM(y) ≤ E_w1[FIM(y | w1)] (the law of w1 does not depend on θ), so this bound is
    # rigorous (for this w1 realisation), unlike INNOV, and much tighter than GENIE.
    W1 = Wn[:n, :n1]
    Q22 = nz.model.Q[n1:, n1:].copy()

    def l2_innov(th_ext):
        th, s2 = th_ext[:th0.shape[0]], th_ext[th0.shape[0]:]
        pm = model_of(th, n1, n2, nz)
        A11, B11, C1 = pm.A11, pm.B11, pm.C1
        x1 = np.zeros(n1)
        o = np.empty(n)
        for k in range(n):
            o[k] = float(C1 @ x1)
            x1 = A11 @ x1 + B11 * ut[k] + W1[k]
        bl = pm.backlash
        v = backlash_run(o, bl.m1, bl.m2, bl.D1, bl.D2)[0]
        A22, B22, C2 = pm.A22, pm.B22, pm.C2
        Qx, Rx = Q22 * math.exp(s2[0]), R * math.exp(s2[1])
        x2 = np.zeros(n2)
        P = 1e6 * np.eye(n2)
        nu_ = np.empty(n)
        S_ = np.empty(n)
        for k in range(n):
            PC = P @ C2
            Sk = float(C2 @ PC) + Rx
            K = PC / Sk
            e = yt[k] - float(C2 @ x2)
            x2 = x2 + K * e
            IKC = np.eye(n2) - np.outer(K, C2)
            P = IKC @ P @ IKC.T + Rx * np.outer(K, K)
            x2 = A22 @ x2 + B22 * v[k]
            P = A22 @ P @ A22.T + Qx
            nu_[k], S_[k] = e, Sk
        return np.concatenate([nu_[WARM:], S_[WARM:]])

    if not quick:
        k0 = th0.shape[0]
        e0 = np.concatenate([th0, np.zeros(2)])
        base = l2_innov(e0)
        L = n - WARM
        out['genie_l1_mean_nis'] = float(np.mean(base[:L] ** 2 / base[L:]))
        Ji = central_jac(l2_innov, e0, 1e-6)
        a = Ji[:L] / np.sqrt(base[L:])[:, None]
        b = Ji[L:] / base[L:][:, None]
        Fe = a.T @ a + 0.5 * b.T @ b
        Ftt, Ftn, Fnn = Fe[:k0, :k0], Fe[:k0, k0:], Fe[k0:, k0:]
        F['GENIE_L1'] = Ftt - Ftn @ np.linalg.solve(Fnn, Ftn.T)
        F['GENIE_L1_knownQR'] = Ftt
    # ---------------- innovation form (MKF predictor, Q', R true)
    cfg = FilterConfig(x0=np.zeros(truth.n), P0=1e6)

    Q11 = nz.model.Q.copy()

    def noise_of(s3):
        """Q' with its L1 block times e^s1 and its L2 block times e^s2, R times e^sr."""
        sc = np.concatenate([np.full(n1, math.exp(0.5 * s3[0])), np.full(n2, math.exp(0.5 * s3[1]))])
        return Q11 * np.outer(sc, sc), R * math.exp(s3[2])

    def innov(th_ext):
        th, s3 = th_ext[:th0.shape[0]], th_ext[th0.shape[0]:]
        Qx, Rx = noise_of(s3)
        res = SwitchedKalmanFilter(model_of(th, n1, n2, nz, Q=Qx, R=Rx), 'mkf', cfg).run(ut, yt)
        return np.concatenate([res.innovation[WARM:], res.innovation_var[WARM:]])

    k0 = th0.shape[0]
    ext0 = np.concatenate([th0, np.zeros(3)])
    nu_S = innov(ext0)
    L = n - WARM
    nu, S = nu_S[:L], nu_S[L:]
    for tag, h in (('INNOV', 1e-6), ('INNOV_h1e-5', 1e-5)):
        Ji = central_jac(innov, ext0, h)
        dnu, dS = Ji[:L], Ji[L:]
        a = dnu / np.sqrt(S)[:, None]
        b = dS / S[:, None]
        Fe = a.T @ a + 0.5 * b.T @ b
        # noise levels (ln q1, ln q2, ln r) unknown: the Schur complement = the marginal
        # information of θ with the three nuisance parameters free
        Ftt, Ftn, Fnn = Fe[:k0, :k0], Fe[:k0, k0:], Fe[k0:, k0:]
        F[tag] = Ftt - Ftn @ np.linalg.solve(Fnn, Ftn.T)
        F[tag + '_knownQR'] = Ftt
    out['innov_mean_nis'] = float(np.mean(nu ** 2 / S))
    # ---------------- bounds
    gg = grad_g(th0, n1)
    iD1, iD2 = 2 * n1 + 1, 2 * n1 + 2
    out['bounds'] = {}
    for tag, Fm in list(F.items()) + [('OE_h1e-5', F_oe_h2)]:
        C = np.linalg.inv(Fm)
        sg = math.sqrt(float(gg @ C @ gg))
        out['bounds'][tag] = {
            'g_pct': 100 * sg, 'D1_pct': 100 * math.sqrt(C[iD1, iD1]),
            'D2_pct': 100 * math.sqrt(C[iD2, iD2]),
            'm2_pct': 100 * math.sqrt(C[2 * n1, 2 * n1]),
            'all_pct_or_abs': np.sqrt(np.diag(C)).tolist(),
            # how D1, D2 ride along g on the ridge: regression slope d lnD / d g
            'dlnD1_dg': float((C @ gg)[iD1] / sg ** 2), 'dlnD2_dg': float((C @ gg)[iD2] / sg ** 2),
            'cond': float(np.linalg.cond(Fm)),
        }
    # ---------------- the MKF at ±1σ along the split, and over draws from N(θ0, F⁻¹)
    out['mkf'] = {}
    eval_tags = ['OE', 'INNOV'] + ([] if quick else ['GENIE', 'GENIE_L1'])
    rng = np.random.default_rng(12345)
    for tag in eval_tags:
        C = np.linalg.inv(F[tag])
        sg = math.sqrt(float(gg @ C @ gg))
        delta = C @ gg / sg
        res = {}
        for sgn, lab in ((+1, '+1sigma'), (-1, '-1sigma')):
            th = th0 + sgn * delta
            m = model_of(th, n1, n2, nz)
            comp = compare_with_truth(m, truth, row.u, row.y, n_train=n, x_true=row.x)
            pe = _unpack(th, n1, n2)
            ent = {'ratio_trueQR': comp.mkf_ratio,
                   'per_state': [a_ / b_ for a_, b_ in zip(comp.mkf_identified, comp.mkf_true)],
                   'fit_ratio': comp.fit_ratio, 'backlash_error': comp.backlash_error,
                   'g_change_pct': 100 * (math.log(abs(pe.b1.sum() / (1 + pe.a1.sum())))
                                          - math.log(abs(p0.b1.sum() / (1 + p0.a1.sum()))))}
            if not quick:
                try:
                    scale = max(float(np.var(yt - respond(pe, ut).y)), 1e-12)
                    ne = estimate_noise(pe, ut, yt, scale=scale)
                    m2 = model_of(th, n1, n2, nz, Q=ne.Q(n1, n2), R=ne.r)
                    ent['ratio_fittedQR'] = mkf_ratio(m2, nz, row)[0]
                except Exception as err:  # noqa: BLE001
                    ent['ratio_fittedQR'] = f'failed: {err}'
            res[lab] = ent
        # also the plain o/D-scaling of identify._scaled by ±σ_g, nothing else moved
        for sgn, lab in ((+1, 'scaled+'), (-1, 'scaled-')):
            s = math.exp(sgn * sg)
            ps = SandwichParams(p0.a1, p0.b1 * s, p0.m2, p0.D1 * s, p0.D2 * s, p0.a2, p0.b2)
            res[lab] = {'ratio_trueQR': mkf_ratio(model_of(_pack(ps), n1, n2, nz), nz, row)[0]}
        # a scan along the ridge: the MKF ratio against the change of g
        scan = []
        grid = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8, 1, 1.25, 1.5, 2, 3)
        for t in [-x for x in grid[::-1]] + list(grid):
            try:
                scan.append((t, t * 100 * sg, mkf_ratio(model_of(th0 + t * delta, n1, n2, nz), nz, row)[0]))
            except Exception:  # noqa: BLE001
                scan.append((t, t * 100 * sg, math.inf))
        res['scan'] = scan
        res['delta'] = delta.tolist()
        res['C'] = C.tolist()
        # the |Δg| (%) along the ridge at which the ratio first reaches 1.2, each side
        tol = {}
        for side in (+1, -1):
            pts = [(0.0, 1.0)] + sorted([(abs(d), r) for t, d, r in scan if t * side > 0])
            hit = math.inf
            for (d0, r0), (d1, r1) in itertools.pairwise(pts):
                if r1 >= 1.2 > r0:
                    hit = d0 + (1.2 - r0) * (d1 - d0) / (r1 - r0)
                    break
            tol['+' if side > 0 else '-'] = hit
        res['g_tolerance_pct_for_1.2'] = tol
        # draws
        if draws:
            Lc = np.linalg.cholesky(0.5 * (C + C.T))
            ratios = []
            for _ in range(draws):
                th = th0 + Lc @ rng.standard_normal(th0.shape[0])
                try:
                    ratios.append(mkf_ratio(model_of(th, n1, n2, nz), nz, row)[0])
                except Exception:  # noqa: BLE001  (an unstable draw)
                    ratios.append(math.inf)
            ra = np.array(ratios)
            res['draws'] = {'K': draws, 'median': float(np.median(ra)),
                            'p10': float(np.percentile(ra, 10)),
                            'p90': float(np.percentile(ra, 90)),
                            'frac_le_1.2': float(np.mean(ra <= 1.2)),
                            'rms_of_ratio_minus_1': float(np.sqrt(np.mean((ra[np.isfinite(ra)] - 1) ** 2)))}
        out['mkf'][tag] = res
    out['seconds'] = time.time() - t0
    out['y_nf_max'] = float(np.max(np.abs(y_nf)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    ap.add_argument('rows', nargs='*', default=ROWS)
    ap.add_argument('--out', default='out/identify_bounds', help='directory of the JSON results')
    ap.add_argument('--draws', type=int, default=40)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--quick', action='store_true')
    a = ap.parse_args()
    Path(a.out).mkdir(parents=True, exist_ok=True)
    for name in a.rows:
        res = analyse(name, a.draws, a.seed, a.quick)
        tag = f'_s{a.seed}' if a.seed else ''
        with open(Path(a.out) / f'crb_{name}{tag}.json', 'w') as fh:
            json.dump(res, fh, indent=1)
        b = res['bounds']
        print(f"{name} seed {res['seed']}: n_train {res['n_train']} sigma {res['sigma']:.3g} "
              f"({res['seconds']:.0f} s)")
        for t, v in b.items():
            print(f"  CRB[{t:12s}] g {v['g_pct']:.3g} %  D1 {v['D1_pct']:.3g} %  D2 {v['D2_pct']:.3g} %"
                  f"  dlnD/dg {v['dlnD1_dg']:.2f} {v['dlnD2_dg']:.2f}")
        for t, v in res['mkf'].items():
            s = '  '.join(f"{k}: {e['ratio_trueQR']:.3f}" + (f"/{e['ratio_fittedQR']:.3f}" if isinstance(e.get('ratio_fittedQR'), float) else '')
                          for k, e in v.items() if k in ('+1sigma', '-1sigma', 'scaled+', 'scaled-'))
            d = v.get('draws')
            ds = (f"  draws med {d['median']:.3f} p90 {d['p90']:.3f} ≤1.2: {d['frac_le_1.2']:.0%}" if d else '')
            print(f"  MKF[{t}] {s}{ds}  |dg| for 1.2x: {v['g_tolerance_pct_for_1.2']}")
        sys.stdout.flush()


if __name__ == '__main__':
    main()
