"""Estimators beyond the paper (issue 7): mkf_aug, imm, pf and the RTS smoother.

Fast (the whole file well under a minute) and seeded; the accuracy figures at the end are a
reduced-size version of the issue-7 comparison and assert the ordering it measured.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import sandwich_estimator
from sandwich_estimator.augmented import AugmentedConfig, AugmentedMKF
from sandwich_estimator.errors import ConfigError
from sandwich_estimator.evaluation import compare
from sandwich_estimator.filters import (
    ESTIMATORS,
    PRACTICAL,
    FilterConfig,
    make_estimator,
)
from sandwich_estimator.imm import IMMEstimator, bvnu, std_quadrant_moments, truncate
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.particle import ParticleConfig, ParticleFilter
from sandwich_estimator.plant import simulate
from sandwich_estimator.smoother import smooth

NEW = ('mkf_aug', 'imm', 'pf')
MODELS_DIR = Path(sandwich_estimator.__file__).parent / 'models'


def _sim(name: str = 'xaxis', samples: int = 400, seed: int = 0, Q: float = 1e-4,
         R: float = 1e-3):
    model = load_model(name).with_noise(Q=Q, R=R)
    return model, simulate(model, excitation_input(model.excitation, samples), seed=seed)


def _small_pf(model, config=None):
    return ParticleFilter(model, ParticleConfig(particles=300, init_samples=20))


def _make(name: str, model):
    """The estimator, with a small particle count for pf (speed)."""
    return _small_pf(model) if name == 'pf' else make_estimator(name, model)


def _l2_rmse(x: np.ndarray, truth: np.ndarray, n1: int, burn: int = 200) -> float:
    return float(np.sqrt(np.mean((x[burn:, n1:] - truth[burn:, n1:]) ** 2)))


# ------------------------------------------------------------------------------ registry

def test_registered_and_practical() -> None:
    for name in NEW:
        assert name in ESTIMATORS
    assert 'mkf_aug' in PRACTICAL and 'imm' in PRACTICAL
    assert 'pf' not in PRACTICAL and 'oracle' not in PRACTICAL
    model = load_model('xaxis')
    assert isinstance(make_estimator('mkf_aug', model), AugmentedMKF)
    assert isinstance(make_estimator('imm', model, FilterConfig()), IMMEstimator)
    assert isinstance(make_estimator('pf', model), ParticleFilter)


@pytest.mark.parametrize(('config', 'match'), [
    (AugmentedConfig(q_v=-1.0), 'q_v'),
    (AugmentedConfig(P0_v=math.nan), 'P0_v'),
    (AugmentedConfig(v0=math.inf), 'v0'),
])
def test_augmented_config_errors(config: AugmentedConfig, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        AugmentedMKF(load_model('xaxis'), config)


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'particles': 1}, 'particles'),
    ({'resample_threshold': 1.5}, 'resample_threshold'),
    ({'init_samples': 0}, 'init_samples'),
    ({'init_inflation': 0.5}, 'init_inflation'),
])
def test_particle_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ParticleConfig(**kwargs)


# ------------------------------------------------------------------- the estimator protocol

@pytest.mark.parametrize('name', NEW)
def test_step_equals_run(name: str) -> None:
    model, sim = _sim(samples=250)
    run = _make(name, model).run(sim.u, sim.y)
    est = _make(name, model)
    steps = [est.step(float(u), float(y)) for u, y in zip(sim.u, sim.y)]
    np.testing.assert_allclose(np.array([s.x for s in steps]), run.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array([s.P for s in steps]), run.P, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.array([s.zone for s in steps]), run.zone)
    np.testing.assert_allclose(np.array([s.v for s in steps]), run.v, rtol=0, atol=1e-12)
    # reset() starts afresh: the same run again
    est.reset()
    again = est.run(sim.u, sim.y)
    np.testing.assert_allclose(again.x, run.x, rtol=0, atol=1e-12)


def _prior_mean(est, n: int) -> np.ndarray:
    if isinstance(est, AugmentedMKF):
        return est.prior[0][:n]
    if isinstance(est, IMMEstimator):
        return est.collapsed_prior()[0][:n]
    return est.X @ est.weights


@pytest.mark.parametrize('name', NEW)
@pytest.mark.parametrize('missing', [None, math.nan])
def test_missing_measurement_is_predict_only(name: str, missing: float | None) -> None:
    model, sim = _sim(samples=120)
    est = _make(name, model)
    for k in range(100):
        est.step(float(sim.u[k]), float(sim.y[k]))
    prior = _prior_mean(est, model.n)
    res = est.step(float(sim.u[100]), missing)
    assert not res.updated
    assert math.isnan(res.innovation) and res.innovation_var > 0
    np.testing.assert_allclose(res.x, prior, rtol=0, atol=1e-12)   # posterior = prior
    # NaN inside run() is the same predict-only step
    y = sim.y.copy()
    y[100] = math.nan
    run = _make(name, model).run(sim.u[:101], y[:101])
    np.testing.assert_allclose(run.x[100], res.x, rtol=0, atol=1e-12)
    assert not run.updated[100] and run.updated[:100].all()


@pytest.mark.parametrize('name', NEW)
def test_covariance_symmetric_psd_and_finite(name: str) -> None:
    model, sim = _sim(samples=300, Q=1e-6, R=1e-4)
    y = sim.y.copy()
    y[150:160] = math.nan                       # a gap of predict-only steps
    res = _make(name, model).run(sim.u, y)
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.P)) and np.all(np.isfinite(res.v))
    assert set(np.unique(res.zone)) <= {1, 2, 3}
    for P in res.P[1:]:
        scale = float(np.max(np.abs(P)))
        assert np.max(np.abs(P - P.T)) <= 1e-12 * scale
        assert np.min(np.linalg.eigvalsh(P)) >= -1e-9 * scale


# --------------------------------------------------------------------------------- mkf_aug

def test_mkf_aug_without_v_noise_equals_mkf_while_in_memory() -> None:
    """q_v = 0, P0_v = 0, v̂[−1] = 0 exact: while the estimated zone stays 2, v̂ has no
    variance and no correlation, so mkf_aug is exactly the MKF (η_2 = B22 v̂[k−1])."""
    model = load_model('xaxis').with_noise(Q=1e-6, R=1e-4).replace(P0=1e-4 * np.eye(4))
    u = 0.02 * np.sin(0.1 * np.arange(300))      # |o| stays well inside the band (D ≈ 0.11)
    sim = simulate(model, u, seed=3)
    mkf = make_estimator('mkf', model).run(sim.u, sim.y)
    aug = AugmentedMKF(model, AugmentedConfig(q_v=0.0, P0_v=0.0)).run(sim.u, sim.y)
    assert np.all(mkf.zone == 2) and np.all(aug.zone == 2)
    np.testing.assert_allclose(aug.x, mkf.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(aug.P, mkf.P, rtol=0, atol=1e-12)
    np.testing.assert_allclose(aug.v, mkf.v, rtol=0, atol=1e-12)


def test_mkf_aug_corrects_v_after_a_linear_zone() -> None:
    """In zone 1 the next v[k−1] state is m1 (C1 x1 − D1): exactly, when q_v = 0."""
    model, sim = _sim(samples=300)
    est = AugmentedMKF(model, AugmentedConfig(q_v=0.0))
    bl = model.backlash
    seen = 0
    for u, y in zip(sim.u, sim.y):
        res = est.step(float(u), float(y))
        if res.zone == 1:
            o = float(model.C1 @ res.x[:model.n1])
            assert est.prior[0][model.n] == pytest.approx(bl.m1 * (o - bl.D1), abs=1e-12)
            seen += 1
    assert seen > 20


# ------------------------------------------------------------------------------------ imm

@pytest.mark.parametrize('rho', [-1.0, -0.99, -0.93, -0.5, -0.1, 0.0, 0.2, 0.6, 0.8, 0.95, 1.0])
def test_bvnu_at_the_origin(rho: float) -> None:
    """P(X > 0, Y > 0) = 1/4 + asin(ρ)/(2π) (Sheppard), every branch of the algorithm."""
    assert bvnu(0.0, 0.0, rho) == pytest.approx(0.25 + math.asin(rho) / (2 * math.pi), abs=1e-14)


@pytest.mark.parametrize(('h', 'k', 'rho'), [(0.3, -0.2, 0.5), (1.0, 1.0, 0.95),
                                             (-1.0, 0.5, -0.97), (2.0, -1.0, 0.999),
                                             (0.0, 0.0, 1.0 - 1e-12)])
def test_quadrant_moments_against_monte_carlo(h: float, k: float, rho: float) -> None:
    rng = np.random.default_rng(7)
    z = rng.standard_normal((400_000, 2))
    z[:, 1] = rho * z[:, 0] + math.sqrt(max(1 - rho * rho, 0.0)) * z[:, 1]
    inside = z[(z[:, 0] > h) & (z[:, 1] > k)]
    L, mean, cov = std_quadrant_moments(h, k, rho)
    assert L == pytest.approx(len(inside) / len(z), abs=3e-3)
    np.testing.assert_allclose(mean, inside.mean(axis=0), atol=1e-2)
    np.testing.assert_allclose(cov, np.cov(inside.T), atol=1.5e-2)


def test_truncate_against_monte_carlo() -> None:
    rng = np.random.default_rng(11)
    A = rng.standard_normal((4, 4))
    Sigma = A @ A.T
    mu = rng.standard_normal(4)
    G = rng.standard_normal((2, 4))
    g0 = np.array([0.3, -0.1])
    X = rng.multivariate_normal(mu, Sigma, 400_000)
    f = X @ G.T + g0
    inside = X[(f[:, 0] > 0) & (f[:, 1] > 0)]
    L, mean, cov = truncate(mu, Sigma, G, g0, (False, False))
    assert L == pytest.approx(len(inside) / len(X), abs=3e-3)
    np.testing.assert_allclose(mean, inside.mean(axis=0), atol=2e-2)
    np.testing.assert_allclose(cov, np.cov(inside.T), atol=0.1)


def test_imm_zone_probabilities() -> None:
    model, sim = _sim(samples=400)
    est = IMMEstimator(model)
    res = est.run(sim.u, sim.y)
    p = res.zone_probabilities
    assert p.shape == (400, 3)
    assert np.all(np.isfinite(p)) and np.all(p >= 0) and np.all(p <= 1)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(res.zone, p.argmax(axis=1) + 1)
    np.testing.assert_allclose(est.zone_probabilities, p[-1], atol=0)
    # sample 0: o[−1] = o[0], so Δo = 0 and zone 3 is impossible
    assert p[0, 2] == 0.0


# ------------------------------------------------------------------------------------- pf

def test_pf_reproducible_with_a_seed() -> None:
    model, sim = _sim(samples=150)
    cfg = ParticleConfig(particles=300, init_samples=20, seed=5)
    a = ParticleFilter(model, cfg).run(sim.u, sim.y)
    b = ParticleFilter(model, cfg).run(sim.u, sim.y)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    c = ParticleFilter(model, ParticleConfig(particles=300, init_samples=20, seed=6)).run(
        sim.u, sim.y)
    assert not np.array_equal(a.x[30:], c.x[30:])
    np.testing.assert_allclose(a.zone_probabilities.sum(axis=1), 1.0, atol=1e-12)


def test_pf_first_samples_are_the_imm() -> None:
    model, sim = _sim(samples=60)
    pf = ParticleFilter(model, ParticleConfig(particles=300, init_samples=20)).run(sim.u, sim.y)
    imm = IMMEstimator(model).run(sim.u, sim.y)
    np.testing.assert_allclose(pf.x[:20], imm.x[:20], rtol=0, atol=1e-12)
    assert not np.allclose(pf.x[20:], imm.x[20:], rtol=0, atol=1e-12)


@pytest.mark.parametrize('rao_blackwell', [True, False])
def test_pf_tracks(rao_blackwell: bool) -> None:
    model, sim = _sim(samples=600)
    cfg = ParticleConfig(particles=500, rao_blackwell=rao_blackwell)
    pf = ParticleFilter(model, cfg).run(sim.u, sim.y)
    mkf = make_estimator('mkf', model).run(sim.u, sim.y)
    assert _l2_rmse(pf.x, sim.x, model.n1) < _l2_rmse(mkf.x, sim.x, model.n1)


# ------------------------------------------------------------------------------- smoother

@pytest.mark.parametrize('filt', ['mkf', 'mkf_aug', 'imm'])
def test_smoother_below_its_filter(filt: str) -> None:
    model, sim = _sim(samples=1000, seed=1)
    online = make_estimator(filt, model).run(sim.u, sim.y)
    smoothed = smooth(model, sim.u, sim.y, filt)
    e_f = _l2_rmse(online.x, sim.x, model.n1)
    e_s = _l2_rmse(smoothed.x, sim.x, model.n1)
    assert e_s < 0.9 * e_f, (e_s, e_f)
    np.testing.assert_array_equal(smoothed.zone, online.zone)
    np.testing.assert_allclose(smoothed.x[-1], online.x[-1], rtol=0, atol=1e-12)  # x̂s[N−1]
    for P in smoothed.P[1:]:
        assert np.min(np.linalg.eigvalsh(P)) >= -1e-9 * float(np.max(np.abs(P)))


def test_smoother_handles_gaps_and_rejects_unknown_filters() -> None:
    model, sim = _sim(samples=300)
    y = sim.y.copy()
    y[100:110] = math.nan
    res = smooth(model, sim.u, y, 'mkf_aug')
    assert np.all(np.isfinite(res.x)) and not res.updated[100:110].any()
    with pytest.raises(ConfigError, match='filter'):
        smooth(model, sim.u, sim.y, 'pf')
    with pytest.raises(ValueError, match='same shape'):
        smooth(model, sim.u, sim.y[:-1])


# ------------------------------------------------------------------ the figures, reduced

def test_accuracy_ordering_xaxis_middle_noise() -> None:
    """xaxis, Q = 1e-4·I, R = 1e-3, seeds 0–1, 2000 samples: measured mkf 1.325,
    mkf_aug 1.078, imm 1.057 × oracle (full size, 5 seeds × 3000 samples: mkf 1.348,
    mkf_aug 1.073, imm 1.059, pf 1.059)."""
    c = compare(load_model('xaxis'), estimators=['mkf', 'mkf_aug', 'imm', 'oracle'],
                Q=1e-4, R=1e-3, seeds=(0, 1), samples=2000, burn_in=200)
    mkf, aug, imm = c.ratio('mkf'), c.ratio('mkf_aug'), c.ratio('imm')
    assert 1.25 < mkf < 1.40, mkf
    assert aug < 1.10 and aug < mkf - 0.2, (aug, mkf)
    assert imm < 1.07 and imm < aug - 0.01, (imm, aug)
    assert c.zone_agreement['imm'] >= c.zone_agreement['mkf']


def test_imm_near_the_particle_filter_and_calibrated() -> None:
    """One seed of the same row: imm within 2 % of pf (2000 particles), and where imm gives
    a zone p ≥ 0.9 that zone is right ≥ 90 % of the time."""
    model, sim = _sim(samples=1500, seed=2)
    imm = IMMEstimator(model).run(sim.u, sim.y)
    pf = ParticleFilter(model).run(sim.u, sim.y)
    e_imm = _l2_rmse(imm.x, sim.x, model.n1)
    e_pf = _l2_rmse(pf.x, sim.x, model.n1)
    assert e_imm < 1.02 * e_pf, (e_imm, e_pf)
    p = imm.zone_probabilities[200:]
    sure = p.max(axis=1) >= 0.9
    assert sure.mean() > 0.5
    assert np.mean(p[sure].argmax(axis=1) + 1 == sim.zone[200:][sure]) >= 0.9


@pytest.mark.parametrize('name', ['motor1_load3', 'motor3_load2'])
def test_further_models_load_and_imm_beats_mkf(name: str) -> None:
    model = load_model(MODELS_DIR / f'{name}.yaml')
    assert (model.n1, model.n2) == {'motor1_load3': (1, 3), 'motor3_load2': (3, 2)}[name]
    sim = simulate(model, excitation_input(model.excitation, 1200), seed=0)
    mkf = make_estimator('mkf', model).run(sim.u, sim.y)
    imm = make_estimator('imm', model).run(sim.u, sim.y)
    assert _l2_rmse(imm.x, sim.x, model.n1) < _l2_rmse(mkf.x, sim.x, model.n1)
