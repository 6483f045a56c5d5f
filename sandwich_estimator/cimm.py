"""The ``imm`` step of :mod:`sandwich_estimator.imm` in C, compiled with the system's C
compiler on first use (as :mod:`.cloop`) and loaded with :mod:`ctypes`.

It computes what :meth:`IMMEstimator.step <sandwich_estimator.imm.IMMEstimator.step>`
computes, in the same order of operations where numpy's order is plain (sums from the first
term on), but it is not bit-identical to the numpy code: numpy's matrix products and
vectorised ``exp`` round differently in the last place.  It is tested against the Python
step over whole runs of every test model (``test/test_cimm.py``): within 1e-9 relative once
the first 50 samples are past; before, after P0 = 1e6 I, the problem itself is conditioned so
that one ulp of one measurement moves the Python step by up to 5e-4.  :func:`_self_check`
runs a short one when the library is built and refuses a build that misses
:data:`CHECK_TOLERANCE`.  The node and the offline
tools take the same backend on one machine, so what they publish agrees bit for bit; the
Python step is the reference, and what runs without a compiler or with ``SANDWICH_NO_CC=1``.

A whole-sequence run costs 6–10 µs per sample at the X axis's 6 augmented states (the numpy
step 0.5–1 ms); one ``step`` call from Python 15–30 µs.
"""

from __future__ import annotations

import ctypes
import functools
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import cloop

#: the largest augmented state (n + 2) the C step takes (its work arrays are on the stack)
MAX_DIM = 24

SOURCE = r'''
#include <math.h>
#include <stdint.h>
#include <string.h>
#define MAXD 24
#define MIN_MASS 1e-12
static const double TWO_PI = 6.283185307179586;
static const double SQRT2 = 1.4142135623730951;
static const double INV_SQRT2PI = 0.3989422804014327;
/* Gauss-Legendre half sets (imm._GL), n = 6, 12, 20 */
static const double GX6[3] = {0.9324695142031522, 0.6612093864662647, 0.2386191860831970};
static const double GW6[3] = {0.1713244923791705, 0.3607615730481384, 0.4679139345726904};
static const double GX12[6] = {0.9815606342467191, 0.9041172563704750, 0.7699026741943050,
    0.5873179542866171, 0.3678314989981802, 0.1252334085114692};
static const double GW12[6] = {0.04717533638651177, 0.1069393259953183, 0.1600783285433464,
    0.2031674267230659, 0.2334925365383547, 0.2491470458134029};
static const double GX20[10] = {0.9931285991850949, 0.9639719272779138, 0.9122344282513259,
    0.8391169718222188, 0.7463319064601508, 0.6360536807265150, 0.5108670019508271,
    0.3737060887154196, 0.2277858511416451, 0.07652652113349733};
static const double GW20[10] = {0.01761400713915212, 0.04060142980038694, 0.06267204833410906,
    0.08327674157670475, 0.1019301198172404, 0.1181945319615184, 0.1316886384491766,
    0.1420961093183821, 0.1491729864726037, 0.1527533871307259};

static double norm_cdf(double z) { return 0.5 * erfc(-z / SQRT2); }
static double norm_pdf(double z) { return INV_SQRT2PI * exp(-0.5 * z * z); }
static double clamp01(double p) { return p < 0.0 ? 0.0 : (p > 1.0 ? 1.0 : p); }

/* imm.bvnu: P(X > h, Y > k), standard bivariate normal with correlation r */
static double bvnu(double h, double k, double r)
{
    if (h == INFINITY || k == INFINITY) return 0.0;
    if (h == -INFINITY) return k == -INFINITY ? 1.0 : norm_cdf(-k);
    if (k == -INFINITY) return norm_cdf(-h);
    if (r == 0.0) return norm_cdf(-h) * norm_cdf(-k);
    double ar = fabs(r);
    const double *gx, *gw;
    int ng;
    if (ar < 0.3) { gx = GX6; gw = GW6; ng = 3; }
    else if (ar < 0.75) { gx = GX12; gw = GW12; ng = 6; }
    else { gx = GX20; gw = GW20; ng = 10; }
    double hk = h * k;
    if (ar < 0.925) {
        double hs = 0.5 * (h * h + k * k), asr = 0.5 * asin(r), bvn = 0.0;
        for (int s = 0; s < 2; ++s)
            for (int i = 0; i < ng; ++i) {
                double sn = sin(asr * (s == 0 ? 1.0 - gx[i] : 1.0 + gx[i]));
                bvn += exp((sn * hk - hs) / (1.0 - sn * sn)) * gw[i];
            }
        return clamp01(bvn * asr / TWO_PI + norm_cdf(-h) * norm_cdf(-k));
    }
    if (r < 0.0) { k = -k; hk = -hk; }
    double bvn = 0.0;
    if (ar < 1.0) {
        double as_ = 1.0 - r * r, a = sqrt(as_), bs = (h - k) * (h - k);
        double asr = -0.5 * (bs / as_ + hk);
        double c = (4.0 - hk) / 8.0, d = (12.0 - hk) / 80.0;
        if (asr > -100.0)
            bvn = a * exp(asr) * (1.0 - c * (bs - as_) * (1.0 - d * bs) / 3.0 + c * d * as_ * as_);
        if (hk > -100.0) {
            double b = sqrt(bs), sp = sqrt(TWO_PI) * norm_cdf(-b / a);
            bvn -= exp(-0.5 * hk) * sp * b * (1.0 - c * bs * (1.0 - d * bs) / 3.0);
        }
        a *= 0.5;
        double acc = 0.0;
        int any = 0;
        for (int s = 0; s < 2; ++s)
            for (int i = 0; i < ng; ++i) {
                double xi = a * (s == 0 ? 1.0 - gx[i] : 1.0 + gx[i]), xs = xi * xi;
                double asr_v = -0.5 * (bs / xs + hk);
                if (!(asr_v > -100.0)) continue;
                any = 1;
                double sp_v = 1.0 + c * xs * (1.0 + 5.0 * d * xs), rs = sqrt(1.0 - xs);
                double ep = exp(-0.5 * hk * xs / ((1.0 + rs) * (1.0 + rs))) / rs;
                acc += exp(asr_v) * (sp_v - ep) * gw[i];
            }
        bvn = any ? (a * acc - bvn) / TWO_PI : -bvn / TWO_PI;
    }
    if (r > 0.0) bvn += norm_cdf(-(h > k ? h : k));
    else if (h >= k) bvn = -bvn;
    else bvn = (h < 0.0 ? norm_cdf(k) - norm_cdf(h) : norm_cdf(-h) - norm_cdf(-k)) - bvn;
    return clamp01(bvn);
}

/* imm._tail_moments, imm._interval_moments: (mass, mean, variance) of a truncated N(0, 1) */
static double tail_moments(double t, double *m, double *v)
{
    double L = norm_cdf(-t);
    if (L <= 0.0) { *m = t; *v = 0.0; return 0.0; }
    double lam = norm_pdf(t) / L, var = 1.0 + t * lam - lam * lam;
    *m = lam; *v = var > 0.0 ? var : 0.0;
    return L;
}

static double interval_moments(double lo, double hi, double *m, double *v)
{
    *m = 0.5 * (lo + hi); *v = 0.0;
    if (hi <= lo) return 0.0;
    double L = lo > 0.0 ? norm_cdf(-lo) - norm_cdf(-hi) : norm_cdf(hi) - norm_cdf(lo);
    if (L <= 0.0) return 0.0;
    double plo = norm_pdf(lo), phi = norm_pdf(hi), mean = (plo - phi) / L;
    double ez2 = 1.0 + ((isfinite(lo) ? lo * plo : 0.0) - (isfinite(hi) ? hi * phi : 0.0)) / L;
    double var = ez2 - mean * mean;
    *m = mean; *v = var > 0.0 ? var : 0.0;
    return L;
}

/* imm._truncate: mass, mean and covariance of s ~ N(mu, Sig) where both forms f > 0, given
   mf = E f, SG = Sig G^T (d x 2, row-major), Sf = G Sig G^T (2 x 2).  On no mass: 0. */
static double truncate(int d, const double *mu, const double *Sig, const double *mf,
                       const double *SG, const double *Sf, const int *ties,
                       double *mean, double *cov)
{
    int live[2], nl = 0;
    for (int j = 0; j < 2; ++j) {
        if (Sf[3 * j] > 1e-20 * (1.0 + mf[j] * mf[j])) live[nl++] = j;
        else if (!(mf[j] > 0.0 || (mf[j] == 0.0 && ties[j]))) return 0.0;
    }
    if (nl == 0) {
        memcpy(mean, mu, sizeof(double) * (size_t)d);
        memcpy(cov, Sig, sizeof(double) * (size_t)(d * d));
        return 1.0;
    }
    double K[MAXD], L, m, v;
    if (nl == 2) {
        double sd0 = sqrt(Sf[0]), sd1 = sqrt(Sf[3]);
        double rho = Sf[1] / (sd0 * sd1);
        if (rho < -1.0) rho = -1.0;
        if (rho > 1.0) rho = 1.0;
        if (1.0 - fabs(rho) >= 1e-9) {
            double h = -mf[0] / sd0, k = -mf[1] / sd1;
            L = bvnu(h, k, rho);
            if (L <= 0.0) return 0.0;
            double s = sqrt(1.0 - rho * rho), ph = norm_pdf(h), pk = norm_pdf(k);
            double A1 = ph * norm_cdf((rho * h - k) / s);
            double A2 = pk * norm_cdf((rho * k - h) / s);
            double B = ph * norm_pdf((k - rho * h) / s);
            double e1 = (A1 + rho * A2) / L, e2 = (rho * A1 + A2) / L;
            double e11 = 1.0 + (h * A1 + rho * rho * k * A2 + rho * s * B) / L;
            double e22 = 1.0 + (k * A2 + rho * rho * h * A1 + rho * s * B) / L;
            double e12 = rho + (rho * h * A1 + rho * k * A2 + s * B) / L;
            /* M = Cov[Z|R] - R */
            double M00 = (e11 - e1 * e1) - 1.0, M01 = (e12 - e1 * e2) - rho;
            double M10 = (e12 - e1 * e2) - rho, M11 = (e22 - e2 * e2) - 1.0;
            double det = 1.0 - rho * rho;
            double R00 = 1.0 / det, R01 = -rho / det, R10 = -rho / det, R11 = 1.0 / det;
            double K0[MAXD], K1[MAXD], T0[MAXD], T1[MAXD];
            for (int i = 0; i < d; ++i) {
                double c0 = SG[2 * i] / sd0, c1 = SG[2 * i + 1] / sd1;
                K0[i] = c0 * R00 + c1 * R10;
                K1[i] = c0 * R01 + c1 * R11;
                mean[i] = mu[i] + (K0[i] * e1 + K1[i] * e2);
                T0[i] = K0[i] * M00 + K1[i] * M10;      /* (K M)[i][0] */
                T1[i] = K0[i] * M01 + K1[i] * M11;      /* (K M)[i][1] */
            }
            for (int i = 0; i < d; ++i)
                for (int j = 0; j < d; ++j)
                    cov[i * d + j] = Sig[i * d + j] + (T0[i] * K0[j] + T1[i] * K1[j]);
            for (int i = 0; i < d; ++i)
                for (int j = i + 1; j < d; ++j) {
                    double e = 0.5 * (cov[i * d + j] + cov[j * d + i]);
                    cov[i * d + j] = e; cov[j * d + i] = e;
                }
            return L;
        }
        if (rho > 0.0) {
            double t0 = -mf[0] / sd0, t1 = -mf[1] / sd1;
            L = tail_moments(t0 > t1 ? t0 : t1, &m, &v);
        } else {
            L = interval_moments(-mf[0] / sd0, mf[1] / sd1, &m, &v);
        }
        if (L <= 0.0) return 0.0;
        for (int i = 0; i < d; ++i) K[i] = SG[2 * i] / sd0;
    } else {
        int j = live[0];
        double sd = sqrt(Sf[3 * j]);
        L = tail_moments(-mf[j] / sd, &m, &v);
        if (L <= 0.0) return 0.0;
        for (int i = 0; i < d; ++i) K[i] = SG[2 * i + j] / sd;
    }
    for (int i = 0; i < d; ++i) {
        mean[i] = mu[i] + K[i] * m;
        for (int j = 0; j < d; ++j) cov[i * d + j] = Sig[i * d + j] + (v - 1.0) * (K[i] * K[j]);
    }
    return L;
}

/* IMMEstimator._mixture: moment match of nw Gaussians (means ms[j], covariances Ps[j]) with
   weights w summing to 1 */
static void mixture(int d, int nw, const double *w, const double *const *ms,
                    const double *const *Ps, double *mean, double *cov)
{
    for (int i = 0; i < d; ++i) {
        double s = 0.0;
        for (int j = 0; j < nw; ++j) s += w[j] * ms[j][i];
        mean[i] = s;
    }
    for (int i = 0; i < d; ++i)
        for (int l = 0; l < d; ++l) {
            double s = 0.0, t = 0.0;
            for (int j = 0; j < nw; ++j) s += w[j] * Ps[j][i * d + l];
            for (int j = 0; j < nw; ++j) t += (ms[j][i] - mean[i]) * w[j] * (ms[j][l] - mean[l]);
            cov[i * d + l] = s + t;
        }
    for (int i = 0; i < d; ++i)
        for (int l = i + 1; l < d; ++l) {
            double e = 0.5 * (cov[i * d + l] + cov[l * d + i]);
            cov[i * d + l] = e; cov[l * d + i] = e;
        }
}

static const int PZONE[4] = {1, 2, 2, 3};
static const int PI0[4] = {0, 0, 2, 2}, PI1[4] = {1, 1, 1, 1};
static const double PG0[4] = {1.0, -1.0, 1.0, -1.0}, PG1[4] = {1.0, 1.0, -1.0, -1.0};
static const int PT0[4] = {0, 1, 1, 0}, PT1[4] = {1, 1, 0, 0};

/* One IMMEstimator.step.  The mixture (nc <= 3 components: log weights lw, means mu (nc x d),
   covariances P (nc x d x d)) is replaced by the prediction for the next sample.
   out: x (n), Px (n x n), probs (3), s_post (d), Ps_post (d x d), cross (d x d);
   res: v, nu, S.  Returns the zone (1..3). */
int imm_step(int d, int n, const double *F, const double *c, const double *h, const double *dd,
             const double *G, const double *Cy, const double *Qa, double R,
             const double *forms, const double *form0,
             int *nc, double *lw, double *mu, double *P, double u, double y, int has_y,
             double *x, double *Px, double *res, double *probs, double *s_post,
             double *Ps_post, double *cross)
{
    int ncomp = *nc;
    double w[3], mean[MAXD], cov[MAXD * MAXD];
    double lmax = lw[0];
    for (int j = 1; j < ncomp; ++j) if (lw[j] > lmax) lmax = lw[j];
    double ws = 0.0;
    for (int j = 0; j < ncomp; ++j) { w[j] = exp(lw[j] - lmax); ws += w[j]; }
    for (int j = 0; j < ncomp; ++j) w[j] /= ws;
    const double *cm_[3], *cP_[3];
    for (int j = 0; j < ncomp; ++j) { cm_[j] = mu + j * d; cP_[j] = P + (size_t)j * d * d; }
    mixture(d, ncomp, w, cm_, cP_, mean, cov);             /* the prior mixture */
    double S = 0.0;
    for (int i = 0; i < d; ++i) {
        double t = 0.0;
        for (int l = 0; l < d; ++l) t += cov[i * d + l] * Cy[l];
        S += Cy[i] * t;
    }
    S += R;
    double nu = NAN;
    if (has_y) {                                           /* 1. each component updated */
        double cm = 0.0;
        for (int i = 0; i < d; ++i) cm += Cy[i] * mean[i];
        nu = y - cm;
        for (int j = 0; j < ncomp; ++j) {
            double *Pj = P + (size_t)j * d * d, *mj = mu + j * d;
            double PCt[MAXD], K[MAXD], IKC[MAXD * MAXD], T[MAXD * MAXD];
            for (int i = 0; i < d; ++i) {
                double t = 0.0;
                for (int l = 0; l < d; ++l) t += Pj[i * d + l] * Cy[l];
                PCt[i] = t;
            }
            double Sj = 0.0, cmj = 0.0;
            for (int i = 0; i < d; ++i) Sj += Cy[i] * PCt[i];
            Sj += R;
            for (int i = 0; i < d; ++i) K[i] = PCt[i] / Sj;
            for (int i = 0; i < d; ++i) cmj += Cy[i] * mj[i];
            double nuj = y - cmj;
            for (int i = 0; i < d; ++i)
                for (int l = 0; l < d; ++l) IKC[i * d + l] = (i == l ? 1.0 : 0.0) - K[i] * Cy[l];
            for (int i = 0; i < d; ++i)                     /* T = (I - K C) P */
                for (int l = 0; l < d; ++l) {
                    double t = 0.0;
                    for (int q = 0; q < d; ++q) t += IKC[i * d + q] * Pj[q * d + l];
                    T[i * d + l] = t;
                }
            for (int i = 0; i < d; ++i)                     /* P = T (I - K C)^T + R K K^T */
                for (int l = 0; l < d; ++l) {
                    double t = 0.0;
                    for (int q = 0; q < d; ++q) t += T[i * d + q] * IKC[l * d + q];
                    Pj[i * d + l] = t + R * (K[i] * K[l]);
                }
            for (int i = 0; i < d; ++i)
                for (int l = i + 1; l < d; ++l) {
                    double e = 0.5 * (Pj[i * d + l] + Pj[l * d + i]);
                    Pj[i * d + l] = e; Pj[l * d + i] = e;
                }
            lw[j] = lw[j] - 0.5 * (nuj * nuj / Sj + log(TWO_PI * Sj));
            for (int i = 0; i < d; ++i) mj[i] = mj[i] + K[i] * nuj;
        }
    }
    lmax = lw[0];                                          /* log-normalise */
    for (int j = 1; j < ncomp; ++j) if (lw[j] > lmax) lmax = lw[j];
    ws = 0.0;
    for (int j = 0; j < ncomp; ++j) ws += exp(lw[j] - lmax);
    double lnorm = lmax + log(ws);
    for (int j = 0; j < ncomp; ++j) w[j] = exp(lw[j] - lnorm);
    mixture(d, ncomp, w, cm_, cP_, s_post, Ps_post);       /* the posterior mixture */
    /* 2. the quadrant pieces of each component, by zone */
    double pm[12][MAXD], pP[12][MAXD * MAXD];           /* 12 pieces at most: 3 x 4 */
    double pw[12];
    int pz[12], np = 0;
    for (int j = 0; j < ncomp; ++j) {
        double wj = w[j];
        if (wj <= MIN_MASS) continue;
        const double *mj = mu + j * d, *Pj = P + (size_t)j * d * d;
        double mf_all[3], SG_all[MAXD * 3], Sf_all[9], sd_all[3];
        for (int f = 0; f < 3; ++f) {
            double t = 0.0;
            for (int i = 0; i < d; ++i) t += forms[f * d + i] * mj[i];
            mf_all[f] = t + form0[f];
        }
        for (int i = 0; i < d; ++i)
            for (int f = 0; f < 3; ++f) {
                double t = 0.0;
                for (int l = 0; l < d; ++l) t += Pj[i * d + l] * forms[f * d + l];
                SG_all[i * 3 + f] = t;
            }
        for (int f = 0; f < 3; ++f)
            for (int g = 0; g < 3; ++g) {
                double t = 0.0;
                for (int i = 0; i < d; ++i) t += forms[f * d + i] * SG_all[i * 3 + g];
                Sf_all[f * 3 + g] = t;
            }
        for (int f = 0; f < 3; ++f) sd_all[f] = Sf_all[f * 4] > 0.0 ? sqrt(Sf_all[f * 4]) : 0.0;
        for (int q = 0; q < 4; ++q) {
            int i0 = PI0[q], i1 = PI1[q];
            double g0 = PG0[q], g1 = PG1[q], bound = 1.0;
            if (sd_all[i0] > 0.0) {
                double b = norm_cdf(g0 * mf_all[i0] / sd_all[i0]);
                if (b < bound) bound = b;
            }
            if (sd_all[i1] > 0.0) {
                double b = norm_cdf(g1 * mf_all[i1] / sd_all[i1]);
                if (b < bound) bound = b;
            }
            if (wj * bound <= MIN_MASS) continue;
            double mf[2] = {g0 * mf_all[i0], g1 * mf_all[i1]}, SG[MAXD * 2], Sf[4];
            for (int i = 0; i < d; ++i) {
                SG[2 * i] = g0 * SG_all[i * 3 + i0];
                SG[2 * i + 1] = g1 * SG_all[i * 3 + i1];
            }
            double s01 = g0 * g1 * Sf_all[i0 * 3 + i1];
            Sf[0] = Sf_all[i0 * 4]; Sf[1] = s01; Sf[2] = s01; Sf[3] = Sf_all[i1 * 4];
            int ties[2] = {PT0[q], PT1[q]};
            double L = truncate(d, mj, Pj, mf, SG, Sf, ties, pm[np], pP[np]);
            if (wj * L > MIN_MASS) { pw[np] = wj * L; pz[np] = PZONE[q]; ++np; }
        }
    }
    double pi[3] = {0.0, 0.0, 0.0};
    for (int zi = 0; zi < 3; ++zi)
        for (int p = 0; p < np; ++p) if (pz[p] == zi + 1) pi[zi] += pw[p];
    double psum = pi[0] + pi[1] + pi[2];
    if (psum <= 0.0) {                                     /* numerically lost: memory */
        memcpy(pm[0], s_post, sizeof(double) * (size_t)d);
        memcpy(pP[0], Ps_post, sizeof(double) * (size_t)(d * d));
        pw[0] = 1.0; pz[0] = 2; np = 1;
        pi[0] = 0.0; pi[1] = 1.0; pi[2] = 0.0;
        psum = 1.0;
    }
    for (int zi = 0; zi < 3; ++zi) pi[zi] /= psum;
    /* 3. merge per zone, v = sum pi_i E[v | i], predict through zone i's map */
    double v_hat = 0.0;
    int out = 0;
    for (int i = 0; i < d * d; ++i) cross[i] = 0.0;
    for (int zi = 0; zi < 3; ++zi) {
        int zone = zi + 1, cnt = 0;
        double zw[12], ww = 0.0;
        const double *zm[12], *zP[12];
        for (int p = 0; p < np; ++p)
            if (pz[p] == zone) { zm[cnt] = pm[p]; zP[cnt] = pP[p]; zw[cnt] = pw[p]; ++cnt; }
        if (!cnt || pi[zi] <= MIN_MASS) continue;
        for (int p = 0; p < cnt; ++p) ww += zw[p];
        for (int p = 0; p < cnt; ++p) zw[p] /= ww;
        double mz[MAXD], Pz[MAXD * MAXD], FP[MAXD * MAXD];
        mixture(d, cnt, zw, zm, zP, mz, Pz);
        const double *Fz = F + (size_t)zone * d * d;
        double hv = 0.0;
        for (int i = 0; i < d; ++i) hv += h[zone * d + i] * mz[i];
        v_hat += pi[zi] * (hv + dd[zone]);
        double *mp = mu + out * d, *Pp = P + (size_t)out * d * d;
        for (int i = 0; i < d; ++i) {
            double t = 0.0;
            for (int l = 0; l < d; ++l) t += Fz[i * d + l] * mz[l];
            mp[i] = t + G[i] * u + c[zone * d + i];
        }
        for (int i = 0; i < d; ++i)
            for (int l = 0; l < d; ++l) {
                double t = 0.0;
                for (int q = 0; q < d; ++q) t += Fz[i * d + q] * Pz[q * d + l];
                FP[i * d + l] = t;
            }
        for (int i = 0; i < d; ++i)
            for (int l = 0; l < d; ++l) {
                double t = 0.0;
                for (int q = 0; q < d; ++q) t += FP[i * d + q] * Fz[l * d + q];
                Pp[i * d + l] = t + Qa[i * d + l];
            }
        for (int i = 0; i < d; ++i)
            for (int l = i + 1; l < d; ++l) {
                double e = 0.5 * (Pp[i * d + l] + Pp[l * d + i]);
                Pp[i * d + l] = e; Pp[l * d + i] = e;
            }
        for (int i = 0; i < d; ++i)
            for (int l = 0; l < d; ++l)
                cross[i * d + l] += pi[zi] * (FP[i * d + l] + mp[i] * (mz[l] - s_post[l]));
        lw[out] = log(pi[zi]);
        ++out;
    }
    *nc = out;
    int zone_out = 1;
    if (pi[1] > pi[zone_out - 1]) zone_out = 2;
    if (pi[2] > pi[zone_out - 1]) zone_out = 3;
    for (int i = 0; i < n; ++i) {
        x[i] = s_post[i];
        for (int l = 0; l < n; ++l) Px[i * n + l] = Ps_post[i * d + l];
    }
    for (int zi = 0; zi < 3; ++zi) probs[zi] = pi[zi];
    res[0] = v_hat; res[1] = nu; res[2] = S;
    return zone_out;
}

/* imm_step from the mixture block mix_in (lw (3), mu (3 x d), P (3 x d x d)) of nc_in
   components into the block mix (the same layout), the model given by ctx: d, n and the
   addresses of F, c, h, dd, G, Cy, Qa, forms, form0 (as int64), and R.  Outputs in one
   block: x (n), Px (n x n), res (v, nu, S, the new component count), probs (3), s_post (d),
   Ps_post (d x d), cross (d x d).  Returns the zone. */
int imm_step_from(const int64_t *ctx, double R, int nc_in, const double *mix_in, double *mix,
                  double u, double y, int has_y, double *out)
{
    int d = (int)ctx[0], n = (int)ctx[1], nc = nc_in;
    const double *F = (const double *)(intptr_t)ctx[2], *c = (const double *)(intptr_t)ctx[3];
    const double *h = (const double *)(intptr_t)ctx[4], *dd = (const double *)(intptr_t)ctx[5];
    const double *G = (const double *)(intptr_t)ctx[6], *Cy = (const double *)(intptr_t)ctx[7];
    const double *Qa = (const double *)(intptr_t)ctx[8];
    const double *forms = (const double *)(intptr_t)ctx[9];
    const double *form0 = (const double *)(intptr_t)ctx[10];
    memcpy(mix, mix_in, sizeof(double) * (size_t)(3 + 3 * d + 3 * d * d));
    double *x = out, *Px = x + n, *res = Px + n * n, *probs = res + 4, *s_post = probs + 3;
    double *Ps_post = s_post + d, *cross = Ps_post + d * d;
    int zone = imm_step(d, n, F, c, h, dd, G, Cy, Qa, R, forms, form0, &nc, mix, mix + 3,
                        mix + 3 + 3 * d, u, y, has_y, x, Px, res, probs, s_post, Ps_post,
                        cross);
    res[3] = (double)nc;
    return zone;
}

/* imm_step over a whole sequence; per sample: x, Px, zone, v, nu, S, updated, probs */
void imm_run(int d, int n, const double *F, const double *c, const double *h, const double *dd,
             const double *G, const double *Cy, const double *Qa, double R,
             const double *forms, const double *form0,
             int *nc, double *lw, double *mu, double *P, int64_t N, const double *U,
             const double *Y, double *ox, double *oP, int64_t *oz, double *ov, double *onu,
             double *oS, unsigned char *oupd, double *oprob, double *s_post, double *Ps_post,
             double *cross)
{
    double res[3];
    for (int64_t k = 0; k < N; ++k) {
        double y = Y[k];
        int has_y = isfinite(y);
        oz[k] = imm_step(d, n, F, c, h, dd, G, Cy, Qa, R, forms, form0, nc, lw, mu, P, U[k],
                         y, has_y, ox + k * n, oP + k * n * n, res, oprob + 3 * k, s_post,
                         Ps_post, cross);
        ov[k] = res[0]; onu[k] = res[1]; oS[k] = res[2]; oupd[k] = (unsigned char)has_y;
    }
}
'''

_STATE: dict[str, Any] = {}

#: the self-check's tolerance, relative to each output's largest magnitude: the first
#: samples after P0 = 1e6 I cancel large terms, where both steps hold only about 1e-9 of it
#: (2e-9 measured on the X axis), and a miscompiled step misses by far more
CHECK_TOLERANCE = 1e-7


class Kernel:
    """The two entry points of the shared object: :meth:`step` (one sample) and :meth:`run`
    (a sequence), on a model's constants packed once (:meth:`constants`)."""

    def __init__(self, lib: Path) -> None:
        so = ctypes.CDLL(str(lib))
        vp, i32, f64 = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        head: list[Any] = [i32, i32, *[vp] * 7, f64, vp, vp]
        self._step = so.imm_step_from
        self._step.restype = i32
        self._step.argtypes = [vp, f64, i32, vp, vp, f64, f64, i32, vp]
        self._run = so.imm_run
        self._run.restype = None
        self._run.argtypes = [*head, vp, vp, vp, vp, ctypes.c_int64, *[vp] * 13]

    @staticmethod
    def constants(aug: Any, Qa: np.ndarray, R: float, forms: np.ndarray,
                  form0: np.ndarray) -> tuple[list[np.ndarray], list[Any]]:
        """The model's arrays (kept alive by the caller, with the step's context block of
        their addresses last) and the leading arguments of a run (d, n, the arrays, R)."""
        f8 = np.float64
        arrays = [np.ascontiguousarray(a, dtype=f8) for a in (
            aug.F, aug.c, aug.h, aug.d, aug.G, aug.Cy, Qa, forms, form0)]
        ptrs = [a.ctypes.data for a in arrays]
        ctx = np.array([aug.dim, aug.n, *ptrs], dtype=np.int64)
        return [*arrays, ctx], [aug.dim, aug.n, *ptrs[:7], float(R), *ptrs[7:], ctx.ctypes.data]

    @staticmethod
    def pack(d: int, comps: list[tuple[float, np.ndarray, np.ndarray]]) -> np.ndarray:
        """The mixture as one block: log weights (3), means (3, d), covariances (3, d, d);
        the slots past ``len(comps)`` zero."""
        mix = np.zeros(3 + 3 * d + 3 * d * d)
        for j, (lw, mu, P) in enumerate(comps):
            mix[j] = lw
            mix[3 + j * d:3 + (j + 1) * d] = mu
            mix[3 + 3 * d + j * d * d:3 + 3 * d + (j + 1) * d * d] = np.ravel(P)
        return mix

    @staticmethod
    def unpack(d: int, nc: int, mix: np.ndarray) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The components of a block (views of it)."""
        mu = mix[3:3 + 3 * d].reshape(3, d)
        P = mix[3 + 3 * d:].reshape(3, d, d)
        return [(float(mix[j]), mu[j], P[j]) for j in range(nc)]

    @staticmethod
    @functools.lru_cache(maxsize=64)
    def layout(d: int, n: int) -> tuple[int, int]:
        """One step's buffer: the new mixture's block, then the outputs (x, Px, v, nu, S,
        probs, s_post, Ps_post, cross): (its length, where the outputs start)."""
        mix = 3 + 3 * d + 3 * d * d
        return mix + n + n * n + 7 + d + 2 * d * d, mix

    def step(self, head: list[Any], nc: int, mix: np.ndarray, u: float, y: float,
             has_y: bool) -> tuple[Any, ...]:
        """One sample from the mixture block ``mix`` (``nc`` components): (new count, new
        block, x, Px, zone, v, nu, S, probs, s_post, Ps_post, cross), every array a view of
        one new buffer (``mix`` is only read)."""
        d, n = head[0], head[1]
        total, at = self.layout(d, n)
        buf = np.empty(total)
        addr = buf.ctypes.data
        zone = self._step(head[12], head[9], nc, mix.ctypes.data, addr, u, y,
                          1 if has_y else 0, addr + 8 * at)
        x = buf[at:at + n]
        o = at + n
        Px = buf[o:o + n * n].reshape(n, n)
        o += n * n
        v, nu, S, count = buf[o:o + 4].tolist()
        probs = buf[o + 4:o + 7]
        o += 7
        s_post = buf[o:o + d]
        Ps_post = buf[o + d:o + d + d * d].reshape(d, d)
        cross = buf[o + d + d * d:].reshape(d, d)
        return (int(count), buf[:at], x, Px, zone, v, nu, S, probs, s_post, Ps_post, cross)

    def run(self, head: list[Any], nc: int, mix: np.ndarray, U: np.ndarray,
            Y: np.ndarray) -> tuple[Any, ...]:
        """A sequence from the mixture block ``mix`` (only read): (new count, new block, x,
        P, zone, v, nu, S, updated, probs, s_post, Ps_post, cross), the per-sample arrays of
        shape (N, …)."""
        d, n = head[0], head[1]
        N = U.shape[0]
        new = np.array(mix, dtype=np.float64)
        U = np.ascontiguousarray(U, dtype=np.float64)
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        out = [np.empty((N, n)), np.empty((N, n, n)), np.empty(N, dtype=np.int64), np.empty(N),
               np.empty(N), np.empty(N), np.empty(N, dtype=np.bool_), np.empty((N, 3))]
        post = [np.zeros(d), np.zeros((d, d)), np.zeros((d, d))]
        count = ctypes.c_int(nc)
        base = new.ctypes.data
        self._run(*head[:12], ctypes.byref(count), base, base + 24, base + 24 * (1 + d), N,
                  U.ctypes.data, Y.ctypes.data, *[a.ctypes.data for a in (*out, *post)])
        return (count.value, new, *out, *post)


def kernel() -> Kernel | None:
    """The C step, or None (no compiler, the build failed or missed the self-check,
    ``SANDWICH_NO_CC=1``); built on the first call on this machine, then cached."""
    k: Kernel | None = cloop.built(_STATE, 'the C imm step', SOURCE, 'sandwich_cimm', Kernel,
                                   _self_check,
                                   f'within {CHECK_TOLERANCE:g} of the Python step')
    return k


def why_not() -> str | None:
    """Why :func:`kernel` is None, else None."""
    if kernel() is not None:
        return None
    reason: str | None = _STATE.get('reason')
    return reason


def compare(a: Any, b: Any, start: int = 0) -> float:
    """The largest difference of two runs' outputs from sample ``start`` on, relative to each
    output's largest magnitude there (NaN where both are NaN counts as equal)."""
    worst = 0.0
    for f in ('x', 'P', 'v', 'innovation', 'innovation_var', 'zone_probabilities'):
        p = np.asarray(getattr(a, f), dtype=float)[start:]
        q = np.asarray(getattr(b, f), dtype=float)[start:]
        if p.shape != q.shape or not np.array_equal(np.isnan(p), np.isnan(q)):
            return math.inf
        ok = ~np.isnan(p)
        if ok.any():
            scale = max(float(np.max(np.abs(p[ok]))), 1e-300)
            worst = max(worst, float(np.max(np.abs(p[ok] - q[ok]))) / scale)
    return worst


def _self_check(k: Kernel) -> str:
    """'' if ``k`` follows the Python step on a short switched run of the X axis model (every
    zone, a missing measurement) to :data:`CHECK_TOLERANCE`, else what differs."""
    from .imm import IMMEstimator
    from .model import excitation_input, load_model
    from .plant import simulate

    model = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    sim = simulate(model, excitation_input(model.excitation, 300), seed=1)
    y = sim.y.copy()
    y[37] = math.nan
    ref = IMMEstimator(model, backend='python').run(sim.u, y)
    got = IMMEstimator(model, backend=k).run(sim.u, y)
    worst = compare(ref, got)
    zones = np.array_equal(ref.zone, got.zone)
    if worst > CHECK_TOLERANCE or not zones:
        return f'largest relative difference {worst:.3g}, zones {"equal" if zones else "differ"}'
    return ''
