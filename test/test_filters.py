"""The estimators: reference vectors, the DESIGN §2 ordering, step = run, P invariants."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sandwich_estimator.errors import ConfigError
from sandwich_estimator.filters import (
    FilterConfig,
    SwitchedKalmanFilter,
    Truth,
    kalman_predict,
    kalman_update,
    make_estimator,
)
from sandwich_estimator.model import (
    ZONE_MEMORY,
    Backlash,
    SandwichModel,
    backlash_step,
    load_model,
    model_from_dict,
)
from sandwich_estimator.plant import simulate

VECTORS = Path(__file__).resolve().parents[2] / 'shared' / 'vectors'
if not VECTORS.is_dir():                          # a checkout outside /work
    VECTORS = Path('/work/shared/vectors')

#: filter settings of each reference file (vectors/README.md)
VECTOR_SETUP = {
    'paper_sim': FilterConfig(Q=1e-4, R=1e-4, x0=[0.5] * 4, P0=1e6),
    'xaxis': FilterConfig(Q=1e-4, R=1e-3, x0=[0.0] * 4, P0=1e6),
}
STATES = ('x11', 'x12', 'x21', 'x22')
ALL = ('mkf', 'mkf_paper', 'kf', 'oracle')   # the paper's estimators and the oracle


def load_vectors(name: str) -> np.ndarray:
    path = VECTORS / f'{name}.csv'
    if not path.is_file():
        pytest.skip(f'reference vectors not found at {path}')
    return np.genfromtxt(path, delimiter=',', names=True)


# --------------------------------------------------------------------------- reference vectors

@pytest.mark.parametrize('filt', ['mkf', 'mkf_paper', 'kf'])
@pytest.mark.parametrize('name', ['paper_sim', 'xaxis'])
def test_reference_vectors(name: str, filt: str) -> None:
    d = load_vectors(name)
    assert len(d) == {'paper_sim': 400, 'xaxis': 600}[name]
    est = make_estimator(filt, load_model(name), VECTOR_SETUP[name])
    res = est.run(d['u'], d['y'])
    want = np.column_stack([d[f'{filt}_{s}'] for s in STATES])
    scale = max(1.0, float(np.max(np.abs(want))))
    err = float(np.max(np.abs(res.x - want)))
    assert err <= 1e-9 * scale, f'{name} {filt}: max |x̂ − ref| = {err:.3g}'
    np.testing.assert_array_equal(res.zone, d[f'{filt}_zone'].astype(int))
    if filt != 'kf':
        assert set(np.unique(res.zone)) == {1, 2, 3}       # every zone is exercised


def test_reference_vectors_tell_the_filters_apart() -> None:
    """The three filters differ on the vectors by far more than the tolerance."""
    d = load_vectors('xaxis')
    cols = {f: np.column_stack([d[f'{f}_{s}'] for s in STATES]) for f in ('mkf', 'mkf_paper', 'kf')}
    assert np.max(np.abs(cols['mkf'] - cols['kf'])) > 1e-2
    assert np.max(np.abs(cols['mkf'] - cols['mkf_paper'])) > 1e-2


# --------------------------------------------------------------------------- the ordering


def hand_filter(model: SandwichModel, mode: str, cfg: FilterConfig, u, y):
    """DESIGN §2 written out once more with plain numpy, independent of the class."""
    n1 = model.n1
    Q, R, x, P = cfg.resolve(model)
    bl = model.backlash
    C = model.C
    o_prev, v_prev = float(model.C1 @ x[:n1]), 0.0
    xs, zones, vs = [], [], []
    for uk, yk in zip(u, y):
        if mode == 'mkf_paper':                    # 1. the gate from the prior's zone
            gate = backlash_step(float(model.C1 @ x[:n1]), o_prev, v_prev,
                                 bl.m1, bl.m2, bl.D1, bl.D2)[0] == 2
        else:
            gate = True
        if gate and math.isfinite(yk):             # 2. Joseph update
            S = C @ P @ C + R
            K = P @ C / S
            x = x + K * (yk - C @ x)
            I_KC = np.eye(model.n) - np.outer(K, C)
            P = I_KC @ P @ I_KC.T + R * np.outer(K, K)
        o = float(model.C1 @ x[:n1])
        if mode == 'kf':
            zone, v = 0, o
            A = model.A_kf
            b = model.B * uk
        else:                                      # 3. zone from the posterior
            zone, v = backlash_step(o, o_prev, v_prev, bl.m1, bl.m2, bl.D1, bl.D2)
            A = model.A[zone]
            b = model.B * uk + model.eta(zone, v_prev)
        xs.append(x.copy())
        zones.append(zone)
        vs.append(v)
        x, P = A @ x + b, A @ P @ A.T + Q           # 4. prediction
        o_prev, v_prev = o, v
    return np.array(xs), np.array(zones), np.array(vs)


@pytest.mark.parametrize('mode', ['mkf', 'mkf_paper', 'kf'])
@pytest.mark.parametrize('name', ['paper_sim', 'xaxis'])
def test_class_equals_hand_written_ordering(name: str, mode: str) -> None:
    m = load_model(name)
    sim = simulate(m, np.sin(0.07 * np.arange(300)) * (5 if name == 'paper_sim' else 1), seed=3)
    y = sim.y.copy()
    y[[10, 11, 50, 200]] = np.nan
    cfg = FilterConfig(Q=1e-4, R=1e-3)
    res = make_estimator(mode, m, cfg).run(sim.u, y)
    xs, zones, vs = hand_filter(m, mode, cfg, sim.u, y)
    # P0 = 1e6·I amplifies rounding (the class symmetrises P, the hand loop does not):
    # the tolerance of the reference vectors, far below what a wrong ordering changes
    scale = max(1.0, float(np.max(np.abs(xs))))
    np.testing.assert_allclose(res.x, xs, rtol=0, atol=1e-9 * scale)
    np.testing.assert_array_equal(res.zone, zones)
    np.testing.assert_allclose(res.v, vs, rtol=0, atol=1e-9 * scale)


def test_mkf_paper_updates_only_in_the_memory_zone_of_the_prior() -> None:
    m = load_model('xaxis')
    d = load_vectors('xaxis')
    est = make_estimator('mkf_paper', m, VECTOR_SETUP['xaxis'])
    bl = m.backlash
    o_prev, v_prev = float(m.C1 @ est.prior[0][:2]), 0.0
    gated = 0
    for uk, yk in zip(d['u'], d['y']):
        x_prior, P_prior = est.prior
        zone_prior = bl.step(float(m.C1 @ x_prior[:2]), o_prev, v_prev)[0]
        r = est.step(float(uk), float(yk))
        assert r.updated == (zone_prior == ZONE_MEMORY)
        if not r.updated:
            gated += 1
            np.testing.assert_array_equal(r.x, x_prior)     # Φ = 0: no update at all
            np.testing.assert_array_equal(r.P, P_prior)
        o_prev, v_prev = float(m.C1 @ r.x[:2]), r.v
    assert 0 < gated < len(d)


def test_step_exposes_innovation_and_its_variance() -> None:
    m = load_model('paper_sim')
    est = make_estimator('mkf', m, FilterConfig(Q=1e-4, R=1e-4))
    sim = simulate(m, 5 * np.sin(0.05 * np.arange(50)), Q=1e-4, R=1e-4, seed=1)
    for uk, yk in zip(sim.u, sim.y):
        x_prior, P_prior = est.prior
        r = est.step(float(uk), float(yk))
        assert r.innovation == pytest.approx(yk - m.C @ x_prior, rel=1e-12, abs=1e-15)
        assert r.innovation_var == pytest.approx(m.C @ P_prior @ m.C + 1e-4, rel=1e-12)
        assert r.updated
        assert r.zone in (1, 2, 3)
        assert r.P.shape == (4, 4) and r.x.shape == (4,)


def test_pure_functions() -> None:
    """Joseph form equals the textbook (I − K C) P for the optimal gain; predict is A x + b."""
    rng = np.random.default_rng(7)
    L = rng.normal(size=(4, 4))
    P = L @ L.T + np.eye(4)
    C = rng.normal(size=4)
    x = rng.normal(size=4)
    x1, P1, nu, S = kalman_update(x, P, 0.3, C, 0.2)
    S_ref = C @ P @ C + 0.2
    K = P @ C / S_ref
    assert S == pytest.approx(S_ref, rel=1e-14)
    assert nu == pytest.approx(0.3 - C @ x, rel=1e-14)
    np.testing.assert_allclose(x1, x + K * nu, rtol=1e-13)
    np.testing.assert_allclose(P1, (np.eye(4) - np.outer(K, C)) @ P, rtol=1e-10, atol=1e-12)
    A = rng.normal(size=(4, 4))
    b = rng.normal(size=4)
    x2, P2 = kalman_predict(x, P, A, b, 0.5 * np.eye(4))
    np.testing.assert_allclose(x2, A @ x + b, rtol=1e-14)
    np.testing.assert_allclose(P2, A @ P @ A.T + 0.5 * np.eye(4), rtol=1e-14)


# --------------------------------------------------------------------------- step = run


def _truths(sim) -> list[Truth]:
    return [Truth(int(z), float(vp)) for z, vp in zip(sim.zone, sim.v_prev)]


@pytest.mark.parametrize('mode', ALL)
@pytest.mark.parametrize('name', ['paper_sim', 'xaxis'])
def test_step_by_step_equals_run(name: str, mode: str) -> None:
    m = load_model(name)
    u = np.array([5 * math.sin(0.05 * k) if name == 'paper_sim' else math.sin(0.1 * k)
                  for k in range(400)])
    sim = simulate(m, u, seed=11)
    y = sim.y.copy()
    missing = np.zeros(len(y), dtype=bool)
    missing[[0, 5, 6, 7, 100, 250, 399]] = True          # NaN → predict-only
    y[missing] = np.nan
    whole = make_estimator(mode, m).run(sim.u, y, truth=sim.truth)
    est = make_estimator(mode, m)
    truths = _truths(sim)
    for k in range(len(u)):
        x_prior, P_prior = est.prior
        r = est.step(float(u[k]), None if k == 399 else float(y[k]), truths[k])
        np.testing.assert_allclose(r.x, whole.x[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.P, whole.P[k], rtol=1e-12, atol=1e-12)
        assert r.zone == whole.zone[k]
        assert r.v == pytest.approx(whole.v[k], rel=1e-12, abs=1e-12)
        assert r.updated == whole.updated[k]
        if missing[k]:
            assert not r.updated
            assert math.isnan(r.innovation)
            np.testing.assert_array_equal(r.x, x_prior)      # the posterior is the prior
            np.testing.assert_array_equal(r.P, P_prior)
            assert r.innovation_var == pytest.approx(m.C @ P_prior @ m.C + m.R, rel=1e-12)
    assert not whole.updated[missing].any()
    if mode != 'mkf_paper':
        assert whole.updated[~missing].all()
    assert np.isnan(whole.nis[missing]).all()
    assert np.all(whole.nis[whole.updated] >= 0)


def test_reset_restarts_identically() -> None:
    m = load_model('xaxis')
    sim = simulate(m, np.sin(0.1 * np.arange(200)), seed=2)
    est = make_estimator('mkf', m)
    first = est.run(sim.u, sim.y)
    est.reset()
    again = est.run(sim.u, sim.y)
    np.testing.assert_array_equal(first.x, again.x)
    np.testing.assert_array_equal(first.zone, again.zone)


def test_oracle_uses_the_true_zone_and_v() -> None:
    m = load_model('paper_sim')
    sim = simulate(m, 5 * np.sin(0.05 * np.arange(300)), seed=4)
    res = make_estimator('oracle', m).run(sim.u, sim.y, truth=sim.truth)
    np.testing.assert_array_equal(res.zone, sim.zone)
    with pytest.raises(ConfigError, match='oracle: needs'):
        make_estimator('oracle', m).run(sim.u, sim.y)
    with pytest.raises(ConfigError, match='oracle: needs'):
        make_estimator('oracle', m).step(0.0, 0.0)


def test_estimator_configuration_errors() -> None:
    m = load_model('xaxis')
    with pytest.raises(ConfigError, match="filter: expected one of mkf, mkf_paper, kf, oracle.* found 'ukf'"):
        make_estimator('ukf', m)
    with pytest.raises(ConfigError, match="filter: expected one of .* found 'ekf'"):
        SwitchedKalmanFilter(m, 'ekf')
    with pytest.raises(ConfigError, match='R: expected a finite number > 0, found 0'):
        make_estimator('mkf', m, FilterConfig(R=0))
    with pytest.raises(ConfigError, match=r'x0: expected 4 finite numbers, found \[0, 0\]'):
        make_estimator('mkf', m, FilterConfig(x0=[0, 0]))
    with pytest.raises(ValueError, match='P0: expected positive definite'):
        make_estimator('mkf', m, FilterConfig(P0=0.0))
    with pytest.raises(ValueError, match='run: expected u and y of the same shape'):
        make_estimator('mkf', m).run(np.zeros(3), np.zeros(4))


# --------------------------------------------------------------------------- properties


def random_model(draw, *, backlash: Backlash | None = None) -> SandwichModel:
    """A random model: orders 1..3, stable-ish A, random B, C, backlash, wide Q, R, P0."""
    n1 = draw(st.integers(1, 3))
    n2 = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)

    def stable(n: int) -> np.ndarray:
        A = rng.normal(size=(n, n))
        radius = max(float(np.max(np.abs(np.linalg.eigvals(A)))), 1e-12)
        return A * (draw(st.floats(0.05, 0.99)) / radius)   # spectral radius < 1

    n = n1 + n2
    q_scale = 10.0 ** draw(st.floats(-8, 1))
    if draw(st.booleans()):
        G = rng.normal(size=(n, n))
        Q = (q_scale * (G @ G.T) / n).tolist()              # full, correlated
    else:
        Q = (q_scale * 10.0 ** rng.uniform(-2, 2, size=n)).tolist()   # diagonal
    p_scale = 10.0 ** draw(st.floats(-4, 7))
    G = rng.normal(size=(n, n))
    P0 = (p_scale * (G @ G.T + 0.1 * np.eye(n)) / n).tolist()
    if backlash is None:
        bl = {k: 10.0 ** draw(st.floats(-2, 0.7)) for k in ('m1', 'm2')}
        bl.update({k: 10.0 ** draw(st.floats(-3, 0)) for k in ('D1', 'D2')})
    else:
        bl = {'m1': backlash.m1, 'm2': backlash.m2, 'D1': backlash.D1, 'D2': backlash.D2}
    data = {
        'name': 'random', 'sample_time': 0.01,
        'L1': {'A': stable(n1).tolist(), 'B': rng.normal(size=n1).tolist(),
               'C': rng.normal(size=n1).tolist()},
        'backlash': bl,
        'L2': {'A': stable(n2).tolist(), 'B': rng.normal(size=n2).tolist(),
               'C': rng.normal(size=n2).tolist()},
        'noise': {'Q': Q, 'R': 10.0 ** draw(st.floats(-8, 2))},
        'initial': {'x': (rng.normal(size=n) * draw(st.floats(0, 10))).tolist(), 'P': P0},
    }
    return model_from_dict(data)


def random_input(draw, rng: np.random.Generator, N: int) -> np.ndarray:
    amp = 10.0 ** draw(st.floats(-2, 1.5))
    k = np.arange(N)
    u = amp * (np.sin(2 * np.pi * k / draw(st.floats(4, 200)))
               + np.sign(np.sin(2 * np.pi * k / draw(st.floats(10, 300))))
               + 0.3 * rng.normal(size=N))
    hold = rng.random(N) < 0.2
    u[hold] = np.roll(u, 1)[hold]                            # repeated inputs
    return u


@st.composite
def scenarios(draw):
    model = random_model(draw)
    N = draw(st.integers(20, 120))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    u = random_input(draw, rng, N)
    sim = simulate(model, u, seed=int(rng.integers(2**31)))
    y = sim.y.copy()
    y[rng.random(N) < draw(st.sampled_from([0.0, 0.1, 0.5]))] = np.nan
    return model, sim, y


def _assert_symmetric_psd(P: np.ndarray, where: str) -> None:
    assert np.all(np.isfinite(P)), where
    scale = max(float(np.max(np.abs(P))), 1e-300)
    asym = float(np.max(np.abs(P - P.T)))
    assert asym <= 1e-9 * scale, f'{where}: |P − Pᵀ| = {asym:.3g}, max |P| = {scale:.3g}'
    smallest = float(np.min(np.linalg.eigvalsh(0.5 * (P + P.T))))
    assert smallest >= -1e-9 * scale, f'{where}: smallest eigenvalue {smallest:.3g}, max |P| = {scale:.3g}'


@settings(max_examples=60, deadline=None, derandomize=True)
@given(scenarios())
def test_P_stays_symmetric_psd(scenario) -> None:
    model, sim, y = scenario
    for mode in ALL:
        est = make_estimator(mode, model)
        truths = _truths(sim)
        for k in range(len(y)):
            _assert_symmetric_psd(est.prior[1], f'{mode} prior k={k}')
            r = est.step(float(sim.u[k]), float(y[k]), truths[k])
            _assert_symmetric_psd(r.P, f'{mode} posterior k={k}')
            assert np.all(np.isfinite(r.x))
            assert r.innovation_var > 0


@settings(max_examples=60, deadline=None, derandomize=True)
@given(scenarios())
def test_run_equals_steps_on_random_models(scenario) -> None:
    model, sim, y = scenario
    for mode in ALL:
        whole = make_estimator(mode, model).run(sim.u, y, truth=sim.truth)
        est = make_estimator(mode, model)
        for k, t in enumerate(_truths(sim)):
            r = est.step(float(sim.u[k]), float(y[k]), t)
            scale = max(1.0, float(np.max(np.abs(whole.P[k]))))
            np.testing.assert_allclose(r.x, whole.x[k], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(r.P, whole.P[k], rtol=1e-12, atol=1e-12 * scale)
            assert r.zone == whole.zone[k]


@st.composite
def tiny_backlash_scenarios(draw):
    model = random_model(draw, backlash=Backlash(m1=1.0, m2=1.0, D1=1e-12, D2=1e-12))
    N = draw(st.integers(20, 150))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    u = np.cumsum(10.0 ** draw(st.floats(-2, 1)) * rng.random(N))   # monotone increasing
    sim = simulate(model, u, seed=int(rng.integers(2**31)))
    # x̂1[0|−1] = 0, so ô[−1] = 0 = v̂[−1]: a consistent start
    x0 = np.array(model.x0)
    x0[:model.n1] = 0.0
    return model, sim, x0


@settings(max_examples=60, deadline=None, derandomize=True)
@given(tiny_backlash_scenarios())
def test_tiny_backlash_mkf_equals_kf(scenario) -> None:
    """m1 = m2 = 1, D1 = D2 = 1e-12 (D must be > 0): the MKF is the conventional KF.

    With unit slopes A_1 = A_3 = A_kf exactly and η_1, η_3 = O(1e-12); from a consistent
    start (ô[−1] = v̂[−1] = 0) v̂ stays in the band ô − D1 ≤ v̂ ≤ ô + D2, so the memory
    zone (A21 = 0, which would change P) needs |Δô| ≤ D1 + D2, which a moving input does
    not produce.
    """
    model, sim, x0 = scenario
    cfg = FilterConfig(x0=x0)
    mkf = make_estimator('mkf', model, cfg).run(sim.u, sim.y)
    kf = make_estimator('kf', model, cfg).run(sim.u, sim.y)
    assert not np.any(mkf.zone == ZONE_MEMORY)
    scale = max(1.0, float(np.max(np.abs(kf.x))))
    np.testing.assert_allclose(mkf.x, kf.x, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(mkf.v, kf.v, rtol=0, atol=1e-6 * scale)
