"""The plant simulator: the equations of DESIGN §1, seeds, noise statistics, excitations."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sandwich_estimator.model import (
    ZONE_DOWN,
    ZONE_MEMORY,
    ZONE_UP,
    SandwichModel,
    excitation_input,
    excitation_sample,
    load_model,
)
from sandwich_estimator.plant import Plant, simulate, simulate_noise_free

VECTORS = Path(__file__).resolve().parents[2] / 'shared' / 'vectors'
if not VECTORS.is_dir():
    VECTORS = Path('/work/shared/vectors')
STATES = ('x11', 'x12', 'x21', 'x22')
#: the simulation noise of each reference file (vectors/README.md)
VECTOR_NOISE = {'paper_sim': (1e-4, 1e-4), 'xaxis': (1e-4, 1e-3)}


def hand_loop(model: SandwichModel, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """Eq. (1)–(7) with plain numpy, sub-system by sub-system (not through A_i, η_i)."""
    bl = model.backlash
    x1 = np.zeros(model.n1)
    x2 = np.zeros(model.n2)
    o_prev = None
    v_prev = 0.0
    xs, ys, zones, vs = [], [], [], []
    for uk in u:
        o = float(model.C1 @ x1)                              # o = C1 x1
        d_o = 0.0 if o_prev is None else o - o_prev
        if o > v_prev / bl.m1 + bl.D1 and d_o >= 0:           # up-linear
            zone, v = 1, bl.m1 * (o - bl.D1)
        elif o < v_prev / bl.m2 - bl.D2 and d_o < 0:          # down-linear
            zone, v = 3, bl.m2 * (o + bl.D2)
        else:                                                 # memory
            zone, v = 2, v_prev
        xs.append(np.r_[x1, x2])
        ys.append(float(model.C2 @ x2))                       # y = C2 x2
        zones.append(zone)
        vs.append(v)
        x1 = model.A11 @ x1 + model.B11 * uk                  # eq. (1)
        x2 = model.A22 @ x2 + model.B22 * v                   # eq. (2)
        o_prev, v_prev = o, v
    return np.array(xs), np.array(ys), np.array(zones), np.array(vs)


@pytest.mark.parametrize('name', ['paper_sim', 'xaxis'])
def test_noise_free_simulation_matches_hand_loop(name: str) -> None:
    m = load_model(name)
    u = excitation_input(m.excitation, 1500)
    sim = simulate_noise_free(m, u)
    xs, ys, zones, vs = hand_loop(m, u)
    scale = max(1.0, float(np.max(np.abs(xs))))
    np.testing.assert_allclose(sim.x, xs, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(sim.y, ys, rtol=0, atol=1e-12 * scale)
    np.testing.assert_array_equal(sim.zone, zones)
    np.testing.assert_allclose(sim.v, vs, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(sim.o, xs[:, :m.n1] @ m.C1, rtol=0, atol=1e-12 * scale)
    assert set(np.unique(sim.zone)) == {ZONE_UP, ZONE_MEMORY, ZONE_DOWN}
    # and simulate(noise=False) is the same function
    again = simulate(m, u, noise=False, seed=123)
    np.testing.assert_array_equal(again.x, sim.x)


def test_noise_free_paper_sim_stays_in_the_band() -> None:
    """Noise-free from x = 0, v = 0: m1(o − D1) ≤ v ≤ m2(o + D2) where that band is not empty.

    With m1 = 0.8 < m2 = 1 the band is empty for o < −0.19, which the sine reaches.
    """
    m = load_model('paper_sim')
    sim = simulate_noise_free(m, excitation_input('sine', 2000))
    bl = m.backlash
    lo, hi = bl.m1 * (sim.o - bl.D1), bl.m2 * (sim.o + bl.D2)
    band = lo <= hi
    assert band.any() and not band.all()                 # both kinds of sample occur
    assert np.all(sim.v[band] >= lo[band] - 1e-12)
    assert np.all(sim.v[band] <= hi[band] + 1e-12)


def test_step_equals_simulate() -> None:
    m = load_model('xaxis')
    u = excitation_input('square_sine', 300)
    sim = simulate(m, u, seed=9)
    plant = Plant(m, seed=9)
    for k, uk in enumerate(u):
        y, x, zone, v, o = plant.step(float(uk))
        assert (y, zone, v, o) == (sim.y[k], sim.zone[k], sim.v[k], sim.o[k])
        np.testing.assert_array_equal(x, sim.x[k])
    plant.reset()
    assert plant.step(float(u[0]))[0] == sim.y[0]           # reset restarts the noise


def test_same_seed_same_sequence_other_seed_differs() -> None:
    m = load_model('paper_sim')
    u = excitation_input('sine', 500)
    a = simulate(m, u, seed=42)
    b = simulate(m, u, seed=42)
    c = simulate(m, u, seed=43)
    for key in ('y', 'x', 'zone', 'v', 'o'):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert not np.allclose(a.y, c.y)
    assert not np.allclose(a.x[1:], c.x[1:])
    np.testing.assert_array_equal(a.u, u)
    np.testing.assert_array_equal(a.v_prev, np.r_[0.0, a.v[:-1]])
    assert a.truth[0] is a.zone and a.truth[1] is a.v


_RECORD_DIGEST = """
import hashlib
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.plant import simulate
h = hashlib.sha256()
for name in ('paper_sim', 'motor1_load3', 'motor3_load2'):
    m = load_model(name)
    s = simulate(m, excitation_input(m.excitation, 600), seed=3)
    h.update(s.y.tobytes() + s.x.tobytes())
print(h.hexdigest())
"""


@pytest.mark.skipif(platform.machine().lower() not in ('x86_64', 'amd64'),
                    reason='OPENBLAS_CORETYPE names x86-64 kernels')
def test_a_seed_gives_the_same_record_whatever_blas_kernel_runs() -> None:
    """numpy's OpenBLAS picks its kernels for the CPU at run time, and they round matrix
    products differently in the last bit: with ``A @ x`` the paper_sim record came out
    differently under the Haswell and the Prescott kernel (and on an Intel machine), so
    ``make-bags`` did not reproduce the shipped bag everywhere. The plant sums term by
    term; the records are the same bits under the default kernel and Prescott's (SSE3,
    which any x86-64 CPU runs)."""
    digests = set()
    for core in (None, 'Prescott'):
        env = {k: v for k, v in os.environ.items() if k != 'OPENBLAS_CORETYPE'}
        if core:
            env['OPENBLAS_CORETYPE'] = core
        out = subprocess.run([sys.executable, '-c', _RECORD_DIGEST], env=env, capture_output=True,
                             text=True, check=True, timeout=120)
        digests.add(out.stdout.strip())
    assert len(digests) == 1, digests


def process_noise(model: SandwichModel, sim) -> tuple[np.ndarray, np.ndarray]:
    """w_k = x[k+1] − A_i x[k] − B u[k] − η_i(v[k−1]) and r_k = y[k] − C x[k]."""
    v_prev = np.r_[0.0, sim.v[:-1]]
    pred = np.array([model.A[z] @ x + model.B * u + model.eta(int(z), vp)
                     for x, u, z, vp in zip(sim.x[:-1], sim.u[:-1], sim.zone[:-1], v_prev[:-1])])
    return sim.x[1:] - pred, sim.y - sim.x @ model.C


def test_noise_statistics_match_Q_and_R() -> None:
    """Over 40 000 samples, cov(w) ≈ Q (full, correlated) and var(r) ≈ R within a few %."""
    m = load_model('paper_sim')
    G = np.array([[1.0, 0.0, 0.0, 0.0], [0.5, 1.0, 0.0, 0.0],
                  [0.0, -0.3, 0.8, 0.0], [0.2, 0.0, 0.4, 0.6]])
    Q = 1e-3 * G @ G.T
    R = 3e-4
    N = 40_000
    sim = simulate(m, excitation_input('sine', N), Q=Q.tolist(), R=R, seed=5)
    w, r = process_noise(m, sim)
    assert np.max(np.abs(w.mean(axis=0))) < 4 * math.sqrt(np.max(np.diag(Q)) / N)
    S = np.cov(w.T)
    # std of a sample covariance entry ≈ √((Q_ii Q_jj + Q_ij²)/N) ≈ 0.7 % of the diagonal here
    np.testing.assert_allclose(np.diag(S), np.diag(Q), rtol=0.03)
    d = np.sqrt(np.diag(Q))
    np.testing.assert_allclose(S / np.outer(d, d), Q / np.outer(d, d), rtol=0, atol=0.03)
    assert np.var(r) == pytest.approx(R, rel=0.03)
    assert abs(np.mean(r)) < 4 * math.sqrt(R / N)
    # w and r are independent, and white
    assert abs(np.corrcoef(w[:, 2], r[:-1])[0, 1]) < 0.03
    assert abs(np.corrcoef(r[1:], r[:-1])[0, 1]) < 0.03


def test_semi_definite_Q_puts_noise_only_where_Q_has_it() -> None:
    m = load_model('xaxis')
    sim = simulate(m, excitation_input('square_sine', 20_000), Q=[0.0, 0.0, 4e-4, 0.0], R=1e-3,
                   seed=1)
    w, r = process_noise(m, sim)
    scale = max(1.0, float(np.max(np.abs(sim.x))))
    np.testing.assert_allclose(w[:, [0, 1, 3]], 0.0, atol=1e-12 * scale)
    assert np.var(w[:, 2]) == pytest.approx(4e-4, rel=0.04)
    assert np.var(r) == pytest.approx(1e-3, rel=0.04)


def test_plant_arguments() -> None:
    m = load_model('xaxis')
    with pytest.raises(ValueError, match='R: expected a finite number ≥ 0'):
        Plant(m, R=-1.0)
    with pytest.raises(ValueError, match='Q: expected positive semi-definite'):
        Plant(m, Q=-1.0)
    sim = simulate(m, np.zeros(5), R=0.0, Q=0.0, x0=[1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(sim.x[0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(sim.y, sim.x @ m.C)        # R = 0: no measurement noise
    assert simulate(m, np.zeros(0)).x.shape == (0, 4)


# --------------------------------------------------------------------------- the vectors


def load_vectors(name: str) -> np.ndarray:
    path = VECTORS / f'{name}.csv'
    if not path.is_file():
        pytest.skip(f'reference vectors not found at {path}')
    return np.genfromtxt(path, delimiter=',', names=True)


@pytest.mark.parametrize('name', ['paper_sim', 'xaxis'])
def test_vectors_follow_the_backlash_rule(name: str) -> None:
    """The true zone and v columns follow from the true states (o[−1] = o[0], v[−1] = 0)."""
    m = load_model(name)
    d = load_vectors(name)
    x = np.column_stack([d[s] for s in STATES])
    o = x[:, :m.n1] @ m.C1
    o_prev, v_prev = float(o[0]), 0.0
    for k in range(len(d)):
        zone, v = m.backlash.step(float(o[k]), o_prev, v_prev)
        assert zone == int(d['zone'][k]), k
        assert v == pytest.approx(d['v'][k], rel=1e-12, abs=1e-14), k
        o_prev, v_prev = float(o[k]), v
    assert set(np.unique(d['zone']).astype(int)) == {1, 2, 3}


@pytest.mark.parametrize('name', ['paper_sim', 'xaxis'])
def test_vectors_follow_the_plant_equations(name: str) -> None:
    """x[k+1] − (A_i x + B u + η_i) and y − C x of the vectors are noise of variance Q, R.

    400 / 600 samples: a sample variance is within ±30 % at about 4 σ. A wrong A_i or η_i
    leaves residuals of the size of the states (≈ 0.3 resp. ≈ 20) instead of √Q = 0.01.
    """
    m = load_model(name)
    d = load_vectors(name)
    q, r_var = VECTOR_NOISE[name]
    np.testing.assert_array_equal(d['u'], excitation_input(m.excitation, len(d)))

    class Sim:
        x = np.column_stack([d[s] for s in STATES])
        u = d['u']
        y = d['y']
        zone = d['zone'].astype(int)
        v = d['v']

    np.testing.assert_array_equal(Sim.x[0], np.zeros(4))      # x0 = 0
    w, r = process_noise(m, Sim)
    np.testing.assert_allclose(np.var(w, axis=0), q, rtol=0.3)
    np.testing.assert_allclose(np.cov(w.T) - np.diag(np.var(w, axis=0, ddof=1)), 0.0,
                               atol=0.3 * q)
    assert np.var(r) == pytest.approx(r_var, rel=0.3)


# --------------------------------------------------------------------------- excitations


def test_sine_excitation() -> None:
    u = excitation_input('sine', 300)
    np.testing.assert_allclose(u, 5 * np.sin(0.05 * np.arange(300)), rtol=0, atol=1e-14)


def test_square_sine_excitation() -> None:
    N = 1000
    u = excitation_input('square_sine', N)
    k = np.arange(N)
    s = np.where(k % 250 < 125, 1.0, -1.0)
    np.testing.assert_allclose(u, -0.02005 + 0.6 * s + 0.47305 * np.sin(2 * np.pi * k / 50),
                               rtol=0, atol=1e-14)
    # between −1.0931 V and 1.053 V (DESIGN §3), reached to within the sampling of the sine
    assert u.min() >= -1.0931 - 1e-12 and u.max() <= 1.053 + 1e-12
    assert u.min() < -1.09 and u.max() > 1.05
    assert [excitation_sample('square_sine', j) for j in range(N)] == u.tolist()
    with pytest.raises(ValueError, match="excitation: expected one of square_sine, sine, found 'chirp'"):
        excitation_input('chirp', 3)
    with pytest.raises(ValueError, match='excitation: expected one of'):
        excitation_sample('chirp', 3)
