"""The Monte Carlo comparison: DESIGN §2's table, determinism, the figure of merit."""

from __future__ import annotations

import numpy as np
import pytest

from sandwich_estimator.errors import ConfigError
from sandwich_estimator.evaluation import compare, l2_rms
from sandwich_estimator.filters import FilterConfig, make_estimator
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.plant import simulate

#: DESIGN §2: (model, Q, R, samples) → ratios (MKF as printed, MKF, conventional KF)
DESIGN_TABLE = [
    ('paper_sim', 0.005, 2e-4, 2000, {'mkf_paper': 1.69, 'mkf': 1.02, 'kf': 1.01}),
    ('paper_sim', 1e-4, 1e-4, 2000, {'mkf_paper': 1.22, 'mkf': 1.05, 'kf': 1.86}),
    ('paper_sim', 1e-6, 1e-4, 2000, {'mkf_paper': 1.03, 'mkf': 1.03, 'kf': 28.6}),
    ('xaxis', 1e-3, 1e-2, 3000, {'mkf_paper': 2.81, 'mkf': 1.41, 'kf': 1.73}),
    ('xaxis', 1e-4, 1e-3, 3000, {'mkf_paper': 2.80, 'mkf': 1.40, 'kf': 4.95}),
    ('xaxis', 1e-6, 1e-4, 3000, {'mkf_paper': 2.01, 'mkf': 1.44, 'kf': 90.1}),
]


@pytest.mark.parametrize(('name', 'q', 'r', 'samples', 'want'), DESIGN_TABLE,
                         ids=[f'{n}-Q{q:g}-R{r:g}' for n, q, r, _, _ in DESIGN_TABLE])
def test_design_table_row(name: str, q: float, r: float, samples: int, want: dict) -> None:
    res = compare(load_model(name), estimators=['mkf_paper', 'mkf', 'kf'], Q=q, R=r,
                  seeds=range(5), samples=samples, burn_in=200)
    assert res.excitation == ('sine' if name == 'paper_sim' else 'square_sine')
    assert (res.Q, res.R, res.samples, res.burn_in, res.seeds) == (q, r, samples, 200,
                                                                    (0, 1, 2, 3, 4))
    got = {f: res.ratio(f) for f in want}
    print(name, q, r, {f: round(v, 3) for f, v in got.items()})
    for f, ratio in want.items():
        assert got[f] == pytest.approx(ratio, rel=0.10), f'{f}: {got[f]:.3f} vs DESIGN {ratio}'
    assert res.ratio('oracle') == 1.0
    assert res.zone_agreement['oracle'] == 1.0          # told the true zones
    assert res.zone_agreement['kf'] is None
    assert all(0.0 < res.zone_agreement[f] < 1.0 for f in ('mkf', 'mkf_paper'))


def test_compare_is_deterministic_and_matches_a_hand_computation() -> None:
    m = load_model('xaxis')
    kw = {'estimators': ['mkf', 'mkf_paper', 'kf'], 'Q': 1e-4, 'R': 1e-3, 'seeds': (3, 8),
          'samples': 400, 'burn_in': 50}
    a = compare(m, **kw)
    b = compare(m, **kw)

    def figures(c: object) -> dict:
        # the accuracy figures; wall-clock time per step is not reproducible
        out = c.to_json()  # type: ignore[attr-defined]
        for entry in out['estimators'].values():
            assert entry.pop('us_per_step') > 0
        return out

    assert figures(a) == figures(b)
    assert list(a.rmse) == ['mkf', 'mkf_paper', 'kf', 'oracle']
    # the figure of merit written out: pooled RMSE per state after the burn-in
    model = m.with_noise(Q=1e-4, R=1e-3)
    u = excitation_input('square_sine', 400)
    sq = np.zeros(4)
    for seed in (3, 8):
        sim = simulate(model, u, seed=seed)
        res = make_estimator('mkf', model, FilterConfig()).run(sim.u, sim.y)
        sq += np.sum((res.x[50:] - sim.x[50:]) ** 2, axis=0)
    rmse = np.sqrt(sq / (2 * 350))
    np.testing.assert_allclose(a.rmse['mkf'], rmse, rtol=1e-12)
    assert l2_rms(rmse, 2) == pytest.approx(np.sqrt((rmse[2] ** 2 + rmse[3] ** 2) / 2), rel=1e-14)
    assert a.ratio('mkf') == pytest.approx(l2_rms(rmse, 2) / l2_rms(a.rmse['oracle'], 2),
                                           rel=1e-12)
    c = compare(m, **{**kw, 'seeds': (4, 9)})
    assert c.rmse['mkf'] != a.rmse['mkf']                # other seeds, other noise


def test_compare_output_forms() -> None:
    res = compare(load_model('paper_sim'), estimators=['kf'], seeds=(0,), samples=300,
                  burn_in=100)
    assert list(res.rmse) == ['kf', 'oracle']            # the oracle is always added
    assert res.Q == 0.005 and res.R == 2e-4              # the model's own noise by default
    js = res.to_json()
    assert js['states'] == ['x11', 'x12', 'x21', 'x22']
    assert set(js['estimators']) == {'kf', 'oracle'}
    for entry in js['estimators'].values():
        assert len(entry['rmse']) == 4 and entry['ratio'] > 0
    table = res.table()
    assert 'kf' in table and 'oracle' in table and '1.000' in table


def test_compare_argument_errors() -> None:
    m = load_model('xaxis')
    with pytest.raises(ConfigError, match='samples: expected more than burn_in=200, found 200'):
        compare(m, samples=200, burn_in=200)
    with pytest.raises(ConfigError, match="estimator: expected one of .*found 'ukf'"):
        compare(m, estimators=['ukf'], samples=300)
