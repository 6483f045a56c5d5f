"""`sandwich identify` (issue 8): normalisation, the key-term machinery, the issue's figures
on the shipped bags and on bags of two further models, and bad records (one ERROR line).

The figures (fit within 1.2× of the true model, backlash within 10 % at the low and middle
noise levels, MKF within 1.2× on the L2 states) are asserted where they hold on these
records (the shipped bags, and bags of the further models written the same way, seed 0);
where they do not, the test is a strict xfail whose reason says how far and why, so it
fails loudly the day the figure is reached. They are single records: over seeds 0–9 the
fit held on all 80 records, the backlash within 10 % on 45 of the 60 at the low and
middle levels, and the MKF ratio, dominated by x22, within 1.2 on 19 of the 80
(doc/limits.md has them per row and seed).
"""

from __future__ import annotations

import contextlib
import io
import math
import re
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from _cli import run

import sandwich_estimator
from sandwich_estimator import bags
from sandwich_estimator import identify as ident_mod
from sandwich_estimator.errors import ConfigError, SandwichError
from sandwich_estimator.identify import (
    IdentifyError,
    SandwichParams,
    backlash_jacobian,
    backlash_run,
    compare_with_truth,
    count_reversals,
    identify,
    kts_step,
    lfilter,
    normalise,
    refine_projected,
    respond,
)
from sandwich_estimator.model import backlash_step, excitation_input, load_model
from sandwich_estimator.plant import simulate, simulate_noise_free

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / 'bags'
MODELS = Path(sandwich_estimator.__file__).resolve().parent / 'models'
FURTHER = ('motor1_load3', 'motor3_load2')
#: the further models' noise levels: their files' own (middle) and 1/100 Q, 1/10 R (low)
LEVELS = {'low': (1e-2, 1e-1), 'mid': (1.0, 1.0)}


def all_models() -> list[Any]:
    return [load_model('xaxis'), load_model('paper_sim'),
            *(load_model(MODELS / f'{name}.yaml') for name in FURTHER)]


# --------------------------------------------------------------------------- normalisation


def _is_companion(A: np.ndarray) -> bool:
    n = A.shape[0]
    top = A[:-1]
    want = np.zeros((n - 1, n))
    want[:, 1:] = np.eye(n - 1)
    return bool(np.array_equal(top, want))


@pytest.mark.parametrize('model', all_models(), ids=lambda m: m.name)
def test_normalise_gives_the_eq_22_24_form_and_keeps_the_input_output_behaviour(model: Any) -> None:
    nz = normalise(model)
    m = nz.model
    e1, e2 = np.eye(m.n1)[0], np.eye(m.n2)[0]
    assert np.array_equal(m.C1, e1) and np.array_equal(m.C2, e2)
    assert _is_companion(m.A11) and _is_companion(m.A22)
    assert m.backlash.m1 == 1.0 and m.B22[0] == pytest.approx(1.0, abs=1e-14)
    u = excitation_input(model.excitation, 1500)
    a, b = simulate_noise_free(model, u), simulate_noise_free(m, u)
    scale = float(np.max(np.abs(a.y)))
    assert np.max(np.abs(a.y - b.y)) <= 1e-10 * scale               # y unchanged
    assert np.array_equal(a.zone, b.zone)                              # zones unchanged
    assert np.max(np.abs(b.v - nz.beta * a.v)) <= 1e-10 * max(1.0, np.max(np.abs(b.v)))
    assert np.max(np.abs(b.o - nz.alpha * a.o)) <= 1e-10 * max(1.0, np.max(np.abs(b.o)))
    assert np.max(np.abs(b.x - a.x @ nz.T.T)) <= 1e-10 * max(1.0, np.max(np.abs(b.x)))  # x' = T x
    assert np.allclose(m.Q, nz.T @ model.Q @ nz.T.T, rtol=1e-12, atol=0)   # Q' = T Q Tᵀ
    again = normalise(m)                                               # idempotent
    assert np.allclose(again.T, np.eye(m.n), atol=1e-12)
    assert again.model.backlash == pytest.approx(m.backlash)
    # the transfer-function parameters give the same response
    r = respond(SandwichParams.from_model(m), u)
    assert np.max(np.abs(r.y - b.y)) <= 1e-10 * scale


def test_normalise_swaps_the_branches_when_l2_starts_negative() -> None:
    base = load_model(MODELS / 'motor1_load3.yaml')
    model = base.replace(B22=-base.B22)                 # C2 B22 < 0: β < 0
    nz = normalise(model)
    assert nz.swapped and nz.beta < 0
    m = nz.model
    assert m.backlash.m1 == 1.0 and m.B22[0] == pytest.approx(1.0)
    assert m.backlash.m2 == pytest.approx(base.backlash.m1 / base.backlash.m2)
    u = excitation_input('square_sine', 1500)
    a, b = simulate_noise_free(model, u), simulate_noise_free(m, u)
    assert np.max(np.abs(a.y - b.y)) <= 1e-10 * np.max(np.abs(a.y))
    swap = {1: 3, 2: 2, 3: 1}
    agree = np.mean([swap[int(z)] == int(w) for z, w in zip(a.zone, b.zone)])
    assert agree > 0.999                                   # up and down trade places


def test_normalise_refuses_an_l2_without_direct_response() -> None:
    m = load_model('xaxis')
    with pytest.raises(SandwichError, match='C2 B22 = 0'):
        normalise(m.replace(B22=np.array([0.0, 1.0])))


# --------------------------------------------------------------------------- building blocks


def test_lfilter_equals_the_difference_equation() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((300, 2))
    num, den = np.array([0.3, -0.1, 0.05]), np.array([-1.2, 0.5, -0.06])
    ref = np.zeros_like(x)
    for k in range(x.shape[0]):             # y[k] = Σ b_j x[k−j] − Σ a_i y[k−i]
        for j in range(1, 4):
            if k - j >= 0:
                ref[k] += num[j - 1] * x[k - j] - den[j - 1] * ref[k - j]
    assert np.max(np.abs(lfilter(num, den, x) - ref)) < 1e-12
    assert np.max(np.abs(lfilter(num, den, x[:37, 0]) - ref[:37, 0])) < 1e-12


def test_backlash_run_equals_the_model_rule() -> None:
    rng = np.random.default_rng(2)
    o = np.cumsum(rng.standard_normal(400)) * 0.1
    v, zone, hold = backlash_run(o, 1.0, 1.2, 0.3, 0.2)
    v_prev, o_prev = 0.0, o[0]
    for k in range(o.shape[0]):
        z, v_k = backlash_step(o[k], o_prev, v_prev, 1.0, 1.2, 0.3, 0.2)
        assert (z, v_k) == (zone[k], v[k])
        v_prev, o_prev = v_k, o[k]
    linear = np.flatnonzero(zone != 2)
    assert hold[linear[0]] == linear[0] and np.all(hold[:linear[0]] == -1)


def test_backlash_jacobian_matches_finite_differences() -> None:
    p = SandwichParams.from_model(normalise(load_model('xaxis')).model)
    u = excitation_input('square_sine', 600)
    J = backlash_jacobian(p, u, respond(p, u))
    theta = ident_mod._pack(p)
    for i in range(2 * p.n1 + 3):
        d = np.zeros_like(theta)
        d[i] = 1e-7
        up = respond(ident_mod._unpack(theta + d, p.n1, p.n2), u).v
        dn = respond(ident_mod._unpack(theta - d, p.n1, p.n2), u).v
        fd = (up - dn) / 2e-7
        assert np.linalg.norm(J[:, i] - fd) <= 1e-5 * np.linalg.norm(fd)


def test_key_term_separation_then_levenberg_marquardt_recover_from_a_poor_start() -> None:
    m = load_model('xaxis').with_noise(Q=1e-6, R=1e-4)
    u = excitation_input('square_sine', 2000)
    y = simulate(m, u, seed=3).y
    p0 = SandwichParams.from_model(normalise(m).model)
    start = SandwichParams(np.array([-0.3, -0.2]), p0.b1, 1.0, 0.3 * p0.D1, 0.3 * p0.D2,
                           p0.a2, p0.b2)

    def cost(p: SandwichParams) -> float:
        return float(np.mean((y - respond(p, u).y)[50:] ** 2))

    def d_error(p: SandwichParams) -> float:
        return max(abs(p.D1 / p0.D1 - 1), abs(p.D2 / p0.D2 - 1))

    p = start
    for _ in range(12):                 # the alternating scheme: slow, but on its way
        p = kts_step(p, u, y)
    assert cost(p) < 0.5 * cost(start)
    assert d_error(p) < 0.5 * d_error(start)
    fit = refine_projected(p, u, y)      # the joint Gauss–Newton form finishes the job
    assert d_error(fit.params) < 0.05
    assert cost(fit.params) < 1.5 * cost(p0)


def test_count_reversals() -> None:
    k = np.arange(1000)
    assert count_reversals(np.sin(2 * np.pi * k / 100), 0.2) == 20   # 10 periods, rising again at the end
    assert count_reversals(k.astype(float), 0.2) == 0
    assert count_reversals(0.01 * np.sin(k), 0.2) == 0        # dithering below the band


# --------------------------------------------------------------------------- the figures


class Case(NamedTuple):
    name: str
    level: str                  # low | mid | high | paper
    model: Any                  # the identified model
    truth: Any
    u: np.ndarray
    y: np.ndarray
    x: np.ndarray
    n_train: int
    warnings: tuple[str, ...] = ()
    summary: tuple[str, ...] = ()       #: identify's summary lines (not on the command-line path)
    extra: Any = None                   #: identify's ``extra`` (not on the command-line path)


_CACHE: dict[str, Case] = {}

#: the shipped bags and their noise levels; xaxis_low_noise goes through the command line
SHIPPED_CASES = {'xaxis_low_noise': 'low', 'xaxis_square_sine': 'mid',
                 'xaxis_high_noise': 'high', 'paper_sim': 'paper'}
FURTHER_CASES = {f'{m}_{lvl}': lvl for m in FURTHER for lvl in LEVELS}


def _shipped(name: str, tmp: Path) -> Case:
    path = SHIPPED / name
    truth = bags.bag_info(path).model()
    samples = bags.read_joint_states(path)
    u, y = samples.u, samples.velocity * truth.velocity_scale
    x = bags.read_truth(path).x
    if name == 'xaxis_low_noise':          # the bag path, end to end
        out = tmp / f'{name}.yaml'
        rc, stdout, stderr = run(['identify', str(path), '--orders', '2', '2', '--out',
                                  str(out), '--quiet'])
        assert rc == 0, stderr
        assert 'fit (validation, noise-free simulation)' in stdout and f'wrote {out}' in stdout
        text = out.read_text()
        assert text.startswith('# Identified by `sandwich identify')
        for key in ('# residuals (training)', '# fit (validation', '# noise (MKF',
                    '# against the model recorded in the bag'):
            assert key in text
        model = load_model(out)
        n_train = round(0.7 * len(u))
        warnings = tuple(ln.removeprefix('# WARNING: ') for ln in text.splitlines()
                         if ln.startswith('# WARNING: '))
    else:
        result = identify(u, y, truth.n1, truth.n2, sample_time=truth.sample_time,
                          velocity_scale=truth.velocity_scale, name=name)
        return Case(name, SHIPPED_CASES[name], result.model, truth, u, y, x, result.n_train,
                    result.warnings, tuple(result.summary()), result.extra)
    return Case(name, SHIPPED_CASES[name], model, truth, u, y, x, n_train, warnings)


def _further(name: str, tmp: Path) -> Case:
    """A further model at a noise level, written as an experiment bag like the shipped ones
    (:func:`bags.write_experiment`, seed 0) and identified from that bag."""
    base, level = name.rsplit('_', 1)
    qf, rf = LEVELS[level]
    m = load_model(MODELS / f'{base}.yaml')
    q = float(m.Q[0, 0])
    assert np.array_equal(m.Q, q * np.eye(m.n))                  # the file's Q is q·I
    path = tmp / name
    bags.write_experiment(path, bags.Scenario(name, base, q * qf, m.R * rf, 6000, 0,
                                              f'{base} at the {level} noise level'))
    record = ident_mod.read_record(path)
    truth = record.truth
    assert truth is not None and np.array_equal(truth.Q, m.Q * qf) and truth.R == m.R * rf
    result = identify(record.u, record.y, truth.n1, truth.n2, sample_time=record.sample_time,
                      velocity_scale=record.velocity_scale, name=name)
    return Case(name, level, result.model, truth, record.u, record.y, bags.read_truth(path).x,
                result.n_train, result.warnings, tuple(result.summary()), result.extra)


@pytest.fixture(scope='module')
def identified(tmp_path_factory: pytest.TempPathFactory) -> Any:
    tmp = tmp_path_factory.mktemp('identify')

    def get(name: str) -> Case:
        if name not in _CACHE:
            _CACHE[name] = _shipped(name, tmp) if name in SHIPPED_CASES else _further(name, tmp)
        return _CACHE[name]
    return get


def _xfail(reason: str) -> Any:
    return pytest.mark.xfail(strict=True, reason=reason)


GAIN_SPLIT = ('x22 = ŷ[k+1] − v[k] in the eq. (22)–(24) basis moves with the gain split '
              '(v scaled against B22[0] = 1), which the record fixes to a few per cent only')
ALL = [*SHIPPED_CASES, *FURTHER_CASES]
FIT_CASES = ALL
BACKLASH_CASES = [
    'xaxis_low_noise', 'xaxis_square_sine', 'motor1_load3_low',
    pytest.param('motor1_load3_mid', marks=_xfail(
        'D1 +16 % (D2 +7 %). The Cramér–Rao bound on D1 is 3.7–10.9 % (1σ), but D1 lies '
        "between −24 % and +16 % over seeds 0–4, records simulated from identify's model "
        "spread it by 15 % (1σ), and the imm likelihood's maximum on this record, Q free in "
        "identify's family (which holds the truth's here), has D1 +20 … +32 %, the particle "
        "filter's likelihood agreeing (+4.9 % with "
        "the truth's Q given up to a scale): with the noise levels to be fitted, the record "
        'does not pin D1 to 10 % (doc/limits.md)')),
    'motor3_load2_low', 'motor3_load2_mid']
MKF_CASES = [
    'xaxis_low_noise', 'xaxis_square_sine',
    'xaxis_high_noise',
    pytest.param('paper_sim', marks=_xfail(
        "≈ 1.45× (D1 −100 %): D1 is not identifiable from 1400 samples at the paper's noise "
        '(bound ≥ 48 %); models drawn from the bound reach ≤ 1.2× in 33–80 % of draws, but '
        "the imm likelihood's climb from the truth itself ends 1.2 nats above the truth "
        '(its noise fitted) at 0.63× its L1 gain, D1 +15 % and the MKF 1.40× (doc/limits.md)')),
    'motor1_load3_low', 'motor1_load3_mid',
    pytest.param('motor3_load2_low', marks=_xfail(
        f'≈ 1.6×; out of reach from this record: {GAIN_SPLIT}: the MKF stays within 1.2× '
        'only for a split error under 0.18 %, and its bound is 1.97 % (7×–7.7× at ±1σ)')),
    'motor3_load2_mid']


@pytest.mark.parametrize('name', FIT_CASES)
def test_identified_model_fits_held_out_data_within_1_2_of_the_true_model(identified: Any, name: str) -> None:
    c = identified(name)
    comp = compare_with_truth(c.model, c.truth, c.u, c.y, n_train=c.n_train)
    assert comp.fit_ratio <= 1.2, comp.lines()


@pytest.mark.parametrize('name', BACKLASH_CASES)
def test_backlash_within_10_percent_of_the_normalised_truth(identified: Any, name: str) -> None:
    c = identified(name)
    comp = compare_with_truth(c.model, c.truth, c.u, c.y, n_train=c.n_train)
    assert max(abs(e) for e in comp.backlash_error.values()) <= 0.10, comp.lines()


@pytest.mark.parametrize('name', MKF_CASES)
def test_mkf_with_the_identified_model_within_1_2_on_the_l2_states(identified: Any, name: str) -> None:
    c = identified(name)
    comp = compare_with_truth(c.model, c.truth, c.u, c.y, n_train=c.n_train, x_true=c.x)
    assert comp.mkf_ratio is not None and comp.mkf_ratio <= 1.2, comp.lines()


@pytest.mark.parametrize('name', ALL)
def test_a_weak_gain_split_is_warned_of_with_its_band(identified: Any, name: str) -> None:
    """xaxis_high_noise's record is too noisy to fix the gain split: the search runs away
    along it (b22 ≈ 6e4, ô ≈ 0), and the profile along L1's DC gain brings the model back
    (a lower equation error), with a warning that gives the band of gains the criterion
    cannot tell apart (measured 0.277 … 1.57, the truth's 0.808, lowest 0.578; the imm's
    likelihood keeps the armax fit's 0.534 and refines it to 0.721); every other row fixes
    the split (|b2j| ≤ 0.7) and gets no warning."""
    c = identified(name)
    p = SandwichParams.from_model(c.model)
    assert ident_mod.l2_split(p) < 1.0
    if name == 'xaxis_high_noise':
        [w] = c.warnings
        assert w.startswith('weak gain split: ') and 'x22' in w
        m = re.search(r"lowest near ([-\d.e+]+) \((?:kept|([-\d.e+]+) (?:kept by the imm's "
                      r"likelihood|after the imm's likelihood chose and refined it))\), .* "
                      r"for gains ([-\d.e+]+) … ([-\d.e+]+):", w)
        assert m, w
        kept = float(m.group(2) or m.group(1))           # the imm's choice, else the lowest
        lo, hi = float(m.group(3)), float(m.group(4))
        assert kept == pytest.approx(ident_mod.l1_gain(p), rel=1e-3)
        assert lo <= kept <= hi and hi / lo > 2
        truth = SandwichParams.from_model(normalise(c.truth).model)
        assert lo <= ident_mod.l1_gain(truth) <= hi          # the truth lies in the band
    else:
        assert not c.warnings


def test_the_band_of_the_weak_split_warning_is_given_between_grid_points_where_one_lies_in_it(
        ) -> None:
    """Where only one point of the profile's half-octave grid lies within the band (the
    band narrower than the step; xaxis_high_noise seed 1 said "0.591 … 0.591"), the
    warning gives the grid's neighbours around it instead."""
    grid = [(0.418, 2.0), (0.591, 1.0), (0.836, 2.5), (1.18, 3.0)]
    assert ident_mod.band_text(grid, [0.591]) == (
        'between 0.418 and 0.836 (of the gains held, only 0.591 lies in it)')
    assert ident_mod.band_text(grid, [0.418]) == (
        'between 0.418 and 0.591 (of the gains held, only 0.418 lies in it)')
    assert ident_mod.band_text(grid, [0.591, 0.836]) == '0.591 … 0.836'


def test_the_gain_split_line_says_what_was_kept_against_what_and_by_how_many_nats() -> None:
    """The README rig run (2026-12-22) read "keeps 0.000848 (the armax fit (0.000577) is 0.6
    nats ahead, within the 5 a switch needs) (the criterion's lowest: 0.000345)": which one
    was kept, against which, and why the one ahead was not taken, is now said in that order."""
    kinds = ('equation', 'equation', 'armax')
    # kept the search's own; another ahead, within the margin
    line = ident_mod.split_text([(0.000848, 1.0, -100.0), (0.000345, 0.9, -90.0),
                                 (0.000577, 1.1, -100.6)], 0, 2, kinds)
    assert line == ("gain split: 2 minima of the criterion along it (L1's DC gain 0.000345, "
                    "0.000848; the lowest 0.000345), and the armax fit (0.000577); the imm's "
                    "innovation likelihood keeps the search's minimum, 0.000848: the armax "
                    'fit (0.000577) is 0.6 nats more likely, short of the 5 a switch needs')
    # kept the search's own, the most likely
    line = ident_mod.split_text([(0.000849, 1.0, -100.3), (0.000345, 0.9, -90.0),
                                 (0.000577, 1.1, -100.0)], 0, 2, kinds)
    assert line.endswith("keeps the search's minimum, 0.000849, 0.3 nats ahead of the next "
                         '(the armax fit (0.000577))')
    # switched: by how much over the search's own, and over the next if another
    line = ident_mod.split_text([(0.512, 1.0, -100.0), (0.793, 1.001, -127.5),
                                 (0.6, 1.2, -120.0)], 1, 2, kinds)
    assert line.endswith("switches to 0.793, 27.5 nats more likely than the search's minimum "
                         '(0.512), 7.5 nats ahead of the next (the armax fit (0.6))')
    line = ident_mod.split_text([(0.512, 1.0, -100.0), (0.793, 1.001, -127.5)], 1, 2, kinds[:2])
    assert line.endswith("switches to 0.793, 27.5 nats more likely than the search's minimum "
                         '(0.512)')
    # the search's own unscored: kept, and the others are not ranked against it
    line = ident_mod.split_text([(0.512, 1.0, math.inf), (0.793, 1.001, -127.5)], 0, 2, kinds[:2])
    assert line.endswith("keeps the search's minimum, 0.512: its noise fit for the imm failed, "
                         'so no other may replace it')
    assert 'nats' not in line and 'inf' not in line
    # a single minimum: no "lowest"
    line = ident_mod.split_text([(0.512, 1.0, -100.0), (0.6, 1.2, -123.0)], 1, 1,
                                ('armax', 'equation'))
    assert line == ("gain split: 1 minimum of the criterion along it (L1's DC gain 0.512), and "
                    "the equation fit (0.6); the imm's innovation likelihood switches to the "
                    "equation fit (0.6), 23.0 nats more likely than the search's minimum (0.512)")


def test_a_degenerate_gain_split_is_warned_of_where_the_profile_cannot_help(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the profile (here made to fail) xaxis_high_noise's model is the search's
    degenerate one, and says so."""
    def fail(*args: Any, **kwargs: Any) -> Any:
        raise IdentifyError('no gain along the split gave a stable model')
    monkeypatch.setattr(ident_mod, 'split_profile', fail)
    truth = bags.bag_info(SHIPPED / 'xaxis_high_noise').model()
    samples = bags.read_joint_states(SHIPPED / 'xaxis_high_noise')
    res = identify(samples.u, samples.velocity * truth.velocity_scale, 2, 2,
                   sample_time=truth.sample_time)
    assert ident_mod.l2_split(res.params) > 1e3
    [w] = res.warnings
    assert w.startswith('degenerate gain split: ') and 'x22' in w
    assert 'split_profile' not in res.extra


def test_the_imm_likelihood_picks_among_the_criterions_minima_along_the_split(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The X axis at the middle noise level, seed 4 (the shipped bag's record but for the
    seed): the search ends at L1's DC gain 0.512 (truth 0.808), D −36.5 % and the MKF
    5.4× the true model's; another minimum along the split, at 0.793 and 0.05 % higher,
    has D −7.8 % and 0.96×, and the imm's innovation likelihood prefers it by 27.5 nats
    (also over the one at 0.335 that factors up to 3.2 find, by 3.2). Without the
    candidates (no factors) ``identify`` keeps the first.

    Seed 2 was this test's record until 2026-12-22, when it failed on an AMD machine: where
    the search lands there depends on the BLAS kernel (OpenBLAS picks one for the CPU),
    here at 0.314, where the imm's likelihood prefers that low mode by 12 nats even over
    the minimum near the truth. On seed 4 the same figures come with OpenBLAS's Haswell,
    Sandybridge and Prescott kernels (doc/limits.md)."""
    sc = bags.SCENARIOS['xaxis_square_sine']
    truth = sc.build_model()
    sim = simulate(truth, excitation_input(truth.excitation, sc.samples), seed=4)

    def run() -> tuple[Any, Any]:
        res = identify(sim.u, sim.y, 2, 2, sample_time=truth.sample_time,
                       velocity_scale=truth.velocity_scale)
        return res, compare_with_truth(res.model, truth, sim.u, sim.y, n_train=res.n_train,
                                       x_true=sim.x)

    res, comp = run()
    scores, kept = res.extra['split_scores'], res.extra['split_kept']
    assert kept != 0 and len(scores) >= 2
    assert scores[kept][1] > scores[0][1]                     # the criterion's lowest: not it
    assert scores[kept][2] < scores[0][2] - ident_mod.SPLIT_MARGIN
    assert max(abs(e) for e in comp.backlash_error.values()) <= 0.10, comp.lines()
    assert comp.mkf_ratio is not None and comp.mkf_ratio <= 1.2, comp.lines()
    assert any(line.startswith('gain split: ') for line in res.summary())

    monkeypatch.setattr(ident_mod, 'SPLIT_FACTORS', ())
    alone, comp_alone = run()
    assert alone.extra['split_kept'] == 0 and alone.extra['split_minima'] == 1
    assert alone.extra['split_kinds'][1:] == ('armax',)     # the other criterion's fit, not kept
    assert comp_alone.backlash_error['D1'] < -0.3, comp_alone.lines()
    assert comp_alone.mkf_ratio is not None and comp_alone.mkf_ratio > 3.0, comp_alone.lines()


def test_the_imm_likelihood_also_chooses_between_the_criteria(identified: Any) -> None:
    """motor1_load3 at the middle noise level: the whiteness rule keeps the equation error
    (D1 +15 %, MKF 2.7× the true model's); the armax fit, also a candidate of the imm's
    choice, is more likely by about 23 nats and has 1.14×. With the criterion given on the
    command line (``equation``), the other is not a candidate."""
    c = identified('motor1_load3_mid')
    scores, kept, kinds = (c.extra[k] for k in ('split_scores', 'split_kept', 'split_kinds'))
    assert kinds[0] == 'equation' and kinds[kept] == 'armax'
    assert kept >= c.extra['split_minima']                     # not a minimum along the split
    assert scores[kept][2] < scores[0][2] - ident_mod.SPLIT_MARGIN
    comp = compare_with_truth(c.model, c.truth, c.u, c.y, n_train=c.n_train, x_true=c.x)
    assert comp.mkf_ratio is not None and comp.mkf_ratio <= 1.2, comp.lines()
    assert any('the armax fit' in line for line in c.summary if line.startswith('gain split: '))
    assert any('armax by the imm' in line for line in c.summary if line.startswith('criterion: '))

    given = identify(c.u, c.y, c.truth.n1, c.truth.n2, sample_time=c.truth.sample_time,
                     criterion='equation')
    assert given.criterion == 'equation' and 'armax' not in given.extra['split_kinds']
    comp = compare_with_truth(given.model, c.truth, c.u, c.y, n_train=given.n_train, x_true=c.x)
    assert comp.mkf_ratio is not None and comp.mkf_ratio > 2.0, comp.lines()


def test_where_the_criterion_cannot_fix_the_split_the_imm_likelihood_refines_the_model(
        identified: Any) -> None:
    """xaxis_high_noise: after the split profile and the imm's choice (the armax fit, L1's
    gain 0.534, D1 −41 %, MKF 1.94× the true model's), every parameter and the noise are
    refined by the imm's likelihood, from nine starts along the split: −ln L falls by 44
    nats, L1's gain goes to 0.721 (the truth's 0.808), D1 to −1.4 % and the MKF to 1.10×.
    From the model alone the climb stopped at 0.675, 8.1 nats less likely (D1 −6.6 %,
    1.23×);
    another optimum, at 1.19 (D1 +36 %), is 0.7 nats behind, and the summary says so. On
    a row that fixes the split there is no refinement."""
    c = identified('xaxis_high_noise')
    g0, g1, before, after = c.extra['likelihood_refined']
    assert after < before - 20.0 and g1 > g0
    ends = c.extra['likelihood_ends']
    assert len(ends) >= 6 and after == min(v for _, _, v in ends)
    own = [v for f, _, v in ends if f == 1.0]                  # the climb from the model itself
    assert own and own[0] > after + 5.0
    [line] = [line for line in c.summary if line.startswith("refined by the imm's innovation")]
    m = re.search(r'the next optimum: gain ([\d.]+), ([\d.]+) nats behind', line)
    assert m and float(m.group(1)) > 1.4 * g1, line
    comp = compare_with_truth(c.model, c.truth, c.u, c.y, n_train=c.n_train, x_true=c.x)
    assert abs(comp.backlash_error['D1']) < 0.05, comp.lines()
    assert comp.mkf_ratio is not None and comp.mkf_ratio < 1.2, comp.lines()
    for name in ('xaxis_square_sine', 'motor1_load3_mid', 'paper_sim'):
        extra = identified(name).extra
        assert 'likelihood_refined' not in extra and 'split_profile' not in extra


def test_the_refinement_along_the_split_keeps_the_most_likely_end_whatever_the_threads(
        ) -> None:
    """refine_along_split climbs from the model and from it rescaled (here by 0.7 and 1.4);
    every end is listed, the most likely is kept, and one thread or three give the same
    numbers (the climbs are independent)."""
    m = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    u = excitation_input('square_sine', 1500)
    y = simulate(m, u, seed=4).y
    p0 = SandwichParams.from_model(normalise(m).model)
    scale = float(np.var(ident_mod.equation_error(p0, u, y)[ident_mod.WARMUP:]))
    noise = ident_mod.estimate_noise(p0, u, y, scale=scale, kind='imm')
    ticks: list[int] = []
    one = ident_mod.refine_along_split(p0, noise, u, y, scale=scale, factors=(0.7, 1.4),
                                       workers=1, tick=lambda: ticks.append(1))
    three = ident_mod.refine_along_split(p0, noise, u, y, scale=scale, factors=(0.7, 1.4),
                                         workers=3)
    assert len(ticks) == 3 and [f for f, _, _ in one.ends] == [1.0, 0.7, 1.4]
    assert one.ends == three.ends and one.factor == three.factor
    assert np.array_equal(ident_mod._pack(one.params), ident_mod._pack(three.params))
    assert one.noise.nll == min(v for _, _, v in one.ends) <= noise.nll


def test_the_likelihood_climb_keeps_the_noise_levels_in_range(identified: Any) -> None:
    """paper_sim: from identify's model (the imm's noise fitted), refine_likelihood's climb
    used to walk the noise logs without bound: here r ran down to 1e-74 and q1 to 1e-29
    (on the bag as made before 2026-12-22, a last bit apart, to 1.6e-320 and 0), and from
    the same model rebuilt from the rows of scripts/identify_bounds a step overflowed
    (Q = ∞ into the imm) and raised a ConfigError out of the climb. The logs now stay
    within the range estimate_noise searches (35 below and 12 above the largest level), and
    the climb ends finite, no less likely than its start."""
    c = identified('paper_sim')
    n = c.n_train
    u, y = c.u[:n], c.y[:n]
    p0 = SandwichParams.from_model(c.model)
    scale = float(np.var(ident_mod.equation_error(p0, u, y)[ident_mod.WARMUP:]))
    mk = ident_mod.estimate_noise(p0, u, y, scale=scale)
    start = ident_mod.estimate_noise(p0, u, y, scale=scale, kind='imm', start=mk)
    p, noise = ident_mod.refine_likelihood(p0, start, u, y)
    assert np.all(np.isfinite(ident_mod._pack(p)))
    levels = (noise.q1, noise.q2, noise.r)
    assert all(math.isfinite(v) for v in levels) and min(levels) >= max(levels) * 1e-21, noise
    assert noise.nll <= start.nll, (noise.nll, start.nll)


def test_refine_projected_holds_l1_s_dc_gain_where_asked() -> None:
    m = load_model('xaxis').with_noise(Q=1e-6, R=1e-4)
    u = excitation_input('square_sine', 2000)
    y = simulate(m, u, seed=3).y
    p0 = SandwichParams.from_model(normalise(m).model)
    g0 = ident_mod.l1_gain(p0)
    free = refine_projected(p0, u, y, max_iter=30)
    for factor in (0.8, 1.0, 1.25):
        held = refine_projected(p0, u, y, max_iter=30, gain=factor * g0)
        assert ident_mod.l1_gain(held.params) == pytest.approx(factor * g0, rel=1e-9)
        assert held.cost >= free.cost * (1 - 1e-6)        # a constraint costs, never gains
    assert refine_projected(p0, u, y, max_iter=30, gain=g0).cost == pytest.approx(
        free.cost, rel=1e-3)                             # at the truth's gain: as free


@pytest.mark.parametrize('name', ['xaxis_low_noise', 'xaxis_square_sine', 'xaxis_high_noise'])
def test_the_noise_fit_is_at_least_as_likely_as_the_simulations_own_noise(
        identified: Any, name: str) -> None:
    """The X-axis bags were simulated with Q = q I and R = r, a point of the family
    blockdiag(q1 I, q2 I), R that :func:`estimate_noise` searches, so its maximum of the
    MKF likelihood (with the identified dynamics) can be no lower than there. From the
    equation error's variance alone the scoring stalled on xaxis_high_noise at −ln L =
    −1638.9 against −1715.9 at (q, r) = (10⁻³, 10⁻²); from two starts it reaches −2401.0."""
    c = identified(name)
    n = c.n_train
    truth = normalise(c.truth).model
    q, r = float(truth.Q[0, 0]), float(truth.R)
    assert np.allclose(truth.Q, q * np.eye(truth.n))               # in the family
    at_truth = ident_mod.mkf_nll(c.model.with_noise(Q=truth.Q, R=r), c.u[:n], c.y[:n])
    fitted = ident_mod.mkf_nll(c.model, c.u[:n], c.y[:n])
    assert fitted <= at_truth, (fitted, at_truth)


def test_the_model_file_is_normalised_and_loads(identified: Any) -> None:
    m = identified('xaxis_low_noise').model
    assert m.backlash.m1 == 1.0 and m.B22[0] == 1.0
    assert np.array_equal(m.C1, [1.0, 0.0]) and np.array_equal(m.C2, [1.0, 0.0])
    assert _is_companion(m.A11) and _is_companion(m.A22)
    assert np.array_equal(m.x0, np.zeros(4)) and np.array_equal(m.P0, 1e6 * np.eye(4))
    assert m.sample_time == pytest.approx(0.02) and m.velocity_scale == 1000.0
    assert np.count_nonzero(m.Q - np.diag(np.diag(m.Q))) == 0 and m.R > 0


# --------------------------------------------------------------------------- bad records


def _square_sine(n: int) -> tuple[np.ndarray, np.ndarray]:
    m = load_model('xaxis')
    u = excitation_input('square_sine', n)
    return u, simulate(m, u, seed=0).y


def test_too_short_a_record_is_refused() -> None:
    u, y = _square_sine(300)
    with pytest.raises(IdentifyError, match=r'300 samples: too short a record'):
        identify(u, y, 2, 2, sample_time=0.02)


@pytest.mark.parametrize('kind', ['ramp', 'constant', 'dither'])
def test_an_input_that_never_reverses_is_refused(kind: str) -> None:
    k = np.arange(2000)
    u = {'ramp': 1e-3 * k, 'constant': np.full(2000, 0.5),
         'dither': 1e-3 * k + 1e-4 * np.sin(k)}[kind]
    y = simulate(load_model('xaxis'), u, seed=0).y
    with pytest.raises(IdentifyError, match='reverses direction 0 times.*backlash is unidentifiable'):
        identify(u, y, 2, 2, sample_time=0.02)


def test_non_finite_samples_are_counted_and_refused() -> None:
    u, y = _square_sine(1000)
    y[[10, 400, 401]] = np.nan
    u[900] = np.inf
    with pytest.raises(IdentifyError, match=r'4 of 1000 samples are not finite \(u: 1, y: 3; '
                                            r'first at sample 10\)'):
        identify(u, y, 2, 2, sample_time=0.02)


@pytest.mark.parametrize('orders', [(0, 2), (2, 7)])
def test_orders_out_of_range_are_refused(orders: tuple[int, int]) -> None:
    u, y = _square_sine(1000)
    with pytest.raises(ConfigError, match='--orders'):
        identify(u, y, *orders, sample_time=0.02)


def _small_bag(path: Path, y: np.ndarray, u: np.ndarray, *, skip: int | None = None) -> Path:
    period = 20_000_000
    with bags.BagWriter(path) as bag:
        bag.add_topic('/joint_states', bags.JOINT_STATE)
        for k in range(len(u)):
            if k == skip:
                continue
            stamp = bags.BASE_STAMP_NS + k * period
            bag.write('/joint_states', stamp, bags.joint_state(
                stamp, ['x_axis'], velocity=[y[k]], effort=[u[k]]))
    return path


@pytest.mark.parametrize('problem, pattern', [
    ('nan', r'^ERROR: 2 of 800 samples are not finite \(u: 0, y: 2; first at sample 100\)'),
    ('gap', r'^ERROR: .*: 1 gaps in the record \(lost samples; the first before sample 500'),
    ('short', r'^ERROR: 300 samples: too short a record to identify'),
])
def test_bad_bags_give_one_error_line(tmp_path: Path, problem: str, pattern: str) -> None:
    u, y = _square_sine(800)
    if problem == 'nan':
        y[[100, 200]] = np.nan
    bag = _small_bag(tmp_path / 'bag', y, u, skip=500 if problem == 'gap' else None)
    extra = ['--stop', '300'] if problem == 'short' else []
    out = tmp_path / 'model.yaml'
    rc, _, stderr = run(['identify', str(bag), '--orders', '2', '2', '--out', str(out),
                         '--quiet', *extra])
    assert rc == 2
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert re.search(pattern, stderr), stderr
    assert not out.exists()


def test_progress_reaches_the_end(monkeypatch: pytest.MonkeyPatch) -> None:
    # a smaller search keeps this quick; the bar itself is what is tested
    monkeypatch.setattr(ident_mod, 'START_POLES', (0.6,))
    monkeypatch.setattr(ident_mod, 'START_WIDTHS', (0.2,))
    monkeypatch.setattr(ident_mod, 'KEEP', 1)
    u, y = _square_sine(1500)
    calls: list[tuple[int, int]] = []
    identify(u, y, 2, 2, sample_time=0.02, progress=lambda d, t: calls.append((d, t)))
    done = [d for d, _ in calls]
    assert done == sorted(done) and calls[-1][0] == calls[-1][1]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        bar = ident_mod._Bar('identifying', enabled=True)
        bar(3, 6)
        bar(6, 6)
    assert '[' in err.getvalue() and '100%' in err.getvalue() and err.getvalue().endswith('\n')
