"""Issue 7, offline: ``sandwich estimate --smooth`` (fixed-interval RTS smoothed estimates
beside the online ones, over the very steps the pipeline took), the zone probabilities of
imm and pf written into estimate bags as the live node publishes them, ``sandwich
evaluate`` and ``plot`` for every filter, and issue 5 item 8's NIS figures in ``evaluate``.

No rclpy here except the one byte-level comparison with the live node's message
(skipped where the ROS message packages are missing).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _cli import run
from test_fastbag import all_messages, metadata
from test_robust_core import _nis_figures

from sandwich_estimator import bags, cli_bags, topics
from sandwich_estimator.errors import ConfigError
from sandwich_estimator.filters import FilterConfig
from sandwich_estimator.model import load_model
from sandwich_estimator.particle import ParticleConfig
from sandwich_estimator.pipeline import EstimationPipeline, PipelineConfig
from sandwich_estimator.smoother import SMOOTHABLE, Trace, smooth

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / 'bags'
T_NS = 20_000_000
BASE = bags.BASE_STAMP_NS


def _experiment(tmp_path: Path, samples: int, name: str = 'xaxis_square_sine') -> Path:
    path = tmp_path / f'{name}_{samples}'
    bags.write_experiment(path, bags.SCENARIOS[name], samples=samples)
    return path


def _js(stamp: int, velocity: float, effort: float) -> bytes:
    return bags.joint_state(stamp, ['x_axis'], velocity=[velocity], effort=[effort])


# --------------------------------------------------------------------------- smoothing


@pytest.mark.parametrize('filt', SMOOTHABLE)
def test_smoothed_topics_are_the_smoother_of_the_same_samples(tmp_path: Path, filt: str) -> None:
    """A clean bag: /<ns>/smoothed/… is smoother.smooth of the bag's u and y (to 1e-12), the
    online topics are those of the run without --smooth, byte for byte."""
    samples = 250 if filt == 'imm' else 400
    src = _experiment(tmp_path, samples)
    model = bags.bag_info(src).model()
    bags.estimate_bag(src, tmp_path / 'plain', model=model, filters=[filt])
    summary = bags.estimate_bag(src, tmp_path / 's', model=model, filters=[filt], smooth=True)
    assert summary.counts['/estimator/smoothed/state'] == samples
    est = bags.read_estimates(tmp_path / 's')
    assert set(est) == {'estimator', 'estimator/smoothed'}
    sm = est['estimator/smoothed']
    assert sm.smoothed_from == 'estimator' and sm.filter == filt
    assert sm.zone is None and sm.innovation is None          # those are the filter's
    js = bags.read_joint_states(src)
    want = smooth(model, js.u, js.velocity * model.velocity_scale, filt)
    np.testing.assert_allclose(sm.x, want.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sm.P, want.P, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sm.v, want.v, rtol=0, atol=1e-12)
    assert sm.stamp_ns.tolist() == js.stamp_ns.tolist()
    # the online estimates are untouched by --smooth
    assert all_messages(tmp_path / 'plain') == [
        m for m in all_messages(tmp_path / 's') if '/smoothed/' not in m[0]]


def _dirty_bag(tmp_path: Path, N: int = 260) -> tuple[Path, np.ndarray, np.ndarray]:
    """A gap of 3 samples after k = 49, NaN velocity at k = 80, a duplicate of k = 100, a
    silence of 10 samples after k = 149 (> max_fill = 5: the filter re-initialises)."""
    model = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    from sandwich_estimator.model import excitation_input
    from sandwich_estimator.plant import simulate

    sim = simulate(model, excitation_input(model.excitation, N), seed=4)
    vel = sim.y / model.velocity_scale
    vel[80] = math.nan
    path = tmp_path / 'dirty'
    with bags.BagWriter(path, custom_data={bags.META_MODEL: json.dumps(model.to_dict())}) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        for k in range(N):
            if 50 <= k <= 52 or 150 <= k <= 159:
                continue
            for _ in range(2 if k == 100 else 1):
                w.write('/joint_states', BASE + k * T_NS,
                        _js(BASE + k * T_NS, float(vel[k]), float(sim.u[k])))
    return path, sim.u, vel * model.velocity_scale


@pytest.mark.parametrize('filt', ['mkf', 'mkf_aug', 'imm'])
def test_smoothing_uses_only_the_steps_the_filter_took(tmp_path: Path, filt: str) -> None:
    """Gap fills (the last input held, no measurement) and the rejected sample are
    predict-only steps smoothed through; the fills have no row; the re-initialisation after
    the long silence splits the bag into two intervals smoothed apart."""
    src, u, y = _dirty_bag(tmp_path)
    model = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    summary = bags.estimate_bag(src, tmp_path / 's', model=model, filters=[filt], smooth=True,
                                max_fill=5)
    pipe = summary.pipelines['estimator']
    assert (pipe.gaps, pipe.lost, pipe.resets) == (2, 3, 1)
    assert dict(pipe.rejected) == {'bad_velocity': 1, 'duplicate_stamp': 1}
    assert pipe.trace.starts == [0, 150]              # 147 samples + 3 fills, then afresh
    # interval 1: samples 0…149 with the three fills (u[49] held, no y); interval 2: 160…
    u1 = np.concatenate([u[:50], [u[49]] * 3, u[53:150]])
    y1 = np.concatenate([y[:50], [math.nan] * 3, y[53:150]])
    first = smooth(model, u1, y1, filt)
    second = smooth(model, u[160:], y[160:], filt)
    keep = np.r_[0:50, 53:150]                        # the rows of real samples
    want_x = np.concatenate([first.x[keep], second.x])
    want_v = np.concatenate([first.v[keep], second.v])
    sm = bags.read_estimates(tmp_path / 's')['estimator/smoothed']
    assert len(sm) == 150 - 3 + 100
    np.testing.assert_allclose(sm.x, want_x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sm.v, want_v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sm.P, np.concatenate([first.P[keep], second.P]), rtol=0, atol=1e-12)
    # the message-by-message reference writes the same bag
    bags.estimate_bag(src, tmp_path / 'ref', model=model, filters=[filt], smooth=True, max_fill=5,
                      bulk=False)
    assert all_messages(tmp_path / 's') == all_messages(tmp_path / 'ref')
    assert metadata(tmp_path / 's') == metadata(tmp_path / 'ref')


def test_an_inflated_prior_is_recorded_as_the_filter_used_it() -> None:
    """The innovation gate's inflation changes P[k+1|k] after step k: the trace holds the
    inflated one.  mkf: P[k+1|k] = A_i P[k|k] A_iᵀ + Q except at each inflation, a factor > 1."""
    model = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    from sandwich_estimator.model import excitation_input
    from sandwich_estimator.plant import simulate

    sim = simulate(model, excitation_input(model.excitation, 300), seed=2)
    y = sim.y.copy()
    y[120:128] += 50.0                                # a burst of outliers
    pipe = EstimationPipeline(model, PipelineConfig(filter='mkf', nis_gate=8.81, gate_limit=3))
    pipe.trace = Trace(pipe.estimator)
    for k in range(300):
        pipe.process(BASE + k * T_NS, float(sim.u[k]), float(y[k] / model.velocity_scale))
    tr = pipe.trace
    assert pipe.inflations >= 1 and tr.steps == 300
    P, Pp, z = tr.P_post.view(), tr.P_pred.view(), tr.zone.view()
    Q = pipe.estimator.Q
    plain = np.array([model.A[int(z[k])] @ P[k] @ model.A[int(z[k])].T + Q for k in range(300)])
    off = [k for k in range(300) if not np.allclose(Pp[k], plain[k], rtol=1e-9, atol=1e-15)]
    assert len(off) == pipe.inflations
    for k in off:
        f = Pp[k][0, 0] / plain[k][0, 0]
        assert f > 1.0
        np.testing.assert_allclose(Pp[k], f * plain[k], rtol=1e-9)
    assert np.all(np.isfinite(tr.smoothed().x))


def test_smooth_refuses_a_filter_without_a_smoother(tmp_path: Path) -> None:
    src = _experiment(tmp_path, 50)
    with pytest.raises(ConfigError, match=r'^smooth: pf has no smoother \(filters with one: mkf'):
        bags.estimate_bag(src, tmp_path / 'o', model=load_model('xaxis'), filters=['mkf', 'pf'],
                          smooth=True)
    assert not (tmp_path / 'o').exists()
    rc, _, err = run(['estimate', str(src), '--out', str(tmp_path / 'o'), '--filter', 'pf',
                      '--smooth', '--quiet'])
    assert rc == 2 and err.startswith('ERROR: --smooth: pf has no smoother (filters with one: ')


#: the shipped bags' smoothed over online L2 RMS (``evaluate``), measured 2026-12-14
#: (mkf, mkf_aug): xaxis_square_sine 0.759, 0.762; xaxis_low_noise 0.766, 0.714;
#: xaxis_high_noise 0.746, 0.753; paper_sim 0.959, 0.965 (at the paper's own noise the
#: later samples say little about the past)
SHIPPED_MAX_RATIO = {'xaxis_square_sine': 0.8, 'xaxis_low_noise': 0.8, 'xaxis_high_noise': 0.8,
                     'paper_sim': 0.98}


@pytest.mark.parametrize('name', list(bags.SCENARIOS))
def test_smoothed_below_online_on_the_shipped_bags(tmp_path: Path, name: str) -> None:
    src = SHIPPED / name
    out = tmp_path / 'e'
    rc, _, err = run(['estimate', str(src), '--out', str(out), '--filter', 'mkf,mkf_aug',
                      '--smooth', '--quiet'])
    assert rc == 0, err
    res = bags.evaluate_bag(out, src, oracle=False)
    ests = res['estimators']
    assert set(ests) == {'mkf', 'mkf_aug', 'mkf/smoothed', 'mkf_aug/smoothed'}
    for f in ('mkf', 'mkf_aug'):
        on, sm = ests[f]['accuracy'], ests[f'{f}/smoothed']['accuracy']
        assert sm['samples'] == on['samples'] == bags.SCENARIOS[name].samples - 200
        assert sm['l2_rms_over_online'] == pytest.approx(sm['l2_rms'] / on['l2_rms'])
        assert sm['l2_rms_over_online'] < SHIPPED_MAX_RATIO[name], (f, sm['l2_rms'], on['l2_rms'])
        assert sm['backlash_output']['rmse'] < on['backlash_output']['rmse']
        assert 'innovation' not in ests[f'{f}/smoothed']


# --------------------------------------------------------------------------- zone probabilities


def test_zone_probabilities_msg_is_the_live_nodes() -> None:
    conv = pytest.importorskip('sandwich_estimator.ros.conversions')
    ser = pytest.importorskip('rclpy.serialization')
    from std_msgs.msg import Float64MultiArray

    p = [0.125, 0.75, 0.125]
    ours = bags.zone_probabilities_array(p)
    live = ser.serialize_message(conv.zone_probabilities_msg(p))
    assert len(ours) == len(live)                    # the same CDR (padding bytes aside)
    back = ser.deserialize_message(ours, Float64MultiArray)
    assert back == conv.zone_probabilities_msg(p)     # what the live node publishes
    assert isinstance(conv.parse_zone_probabilities(back), np.ndarray)
    theirs = bags.deserialize(live, bags.FLOAT64_ARRAY)
    assert [(d.label, d.size, d.stride) for d in theirs.layout.dim] == [('zone', 3, 3)]
    assert theirs.data.tolist() == p and theirs.layout.data_offset == 0
    assert topics.ZONE_PROBABILITIES_DIM == conv.ZONE_PROBABILITIES_DIM
    with pytest.raises(ValueError, match='expected 3 values, found 2'):
        bags.zone_probabilities_array([0.5, 0.5])


def test_zone_probabilities_are_what_the_live_node_publishes(tmp_path: Path) -> None:
    """imm and pf: /<ns>/zone_probabilities after every estimate, the estimator's
    ``zone_probabilities`` after ``process`` (what estimator_node publishes); the others
    have none.  Bulk and message-by-message write the same bag."""
    src, _, _ = _dirty_bag(tmp_path, N=120)
    model = load_model('xaxis').with_noise(Q=1e-4, R=1e-3)
    cfg = ParticleConfig(particles=200, init_samples=20)
    out = tmp_path / 'e'
    bags.estimate_bag(src, out, model=model, filters=['imm', 'pf', 'mkf'], filter_config=cfg,
                      max_fill=5)
    info = bags.bag_info(out)
    assert info.topics['/imm/zone_probabilities'].msgtype == bags.FLOAT64_ARRAY
    assert '/mkf/zone_probabilities' not in info.topics
    est = bags.read_estimates(out)
    js = bags.read_joint_states(src)
    for f in ('imm', 'pf'):
        pipe = EstimationPipeline(model, PipelineConfig(filter=f, filter_config=cfg, max_fill=5))
        want = []
        for s, u, v in zip(js.stamp_ns, js.u, js.velocity):
            if pipe.process(int(s), float(u), float(v)) is not None:
                want.append(pipe.estimator.zone_probabilities.copy())
        assert est[f].zone_probabilities is not None and len(want) == len(est[f]) == 117
        np.testing.assert_array_equal(est[f].zone_probabilities, np.array(want))
        np.testing.assert_allclose(est[f].zone_probabilities.sum(axis=1), 1.0, atol=1e-12)
        assert est[f].zone.tolist() == (np.argmax(want, axis=1) + 1).tolist()
    assert est['mkf'].zone_probabilities is None
    for _, _, _, data in bags.iter_raw(out, ['/imm/zone_probabilities']):
        msg = bags.deserialize(data, bags.FLOAT64_ARRAY)
        assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [('zone', 3, 3)]
        assert msg.layout.data_offset == 0
        break
    bags.estimate_bag(src, tmp_path / 'ref', model=model, filters=['imm', 'pf', 'mkf'],
                      filter_config=cfg, max_fill=5, bulk=False)
    assert all_messages(out) == all_messages(tmp_path / 'ref')


@pytest.fixture(scope='module')
def imm_square_sine(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """imm (smoothed too) over the shipped xaxis_square_sine bag, evaluated."""
    out = tmp_path_factory.mktemp('imm') / 'e'
    src = SHIPPED / 'xaxis_square_sine'
    rc, _, err = run(['estimate', str(src), '--out', str(out), '--filter', 'imm', '--smooth',
                      '--quiet'])
    assert rc == 0, err
    return out, bags.evaluate_bag(out, src)


def test_evaluate_reports_the_zone_probabilities_calibration(
        imm_square_sine: tuple[Path, dict[str, Any]]) -> None:
    """xaxis_square_sine, after 200 samples (measured 2026-12-14): max p ≥ 0.9 on 72.6 % of
    the samples, right there 97.8 %; the most probable zone right 90.6 %."""
    out, res = imm_square_sine
    acc = res['estimators']['estimator']['accuracy']
    z = acc['zone_probabilities']
    assert z['samples'] == 5800 and z['level'] == 0.9
    assert z['confident_share'] > 0.6
    assert z['calibration'] >= 0.9
    assert z['zone_agreement'] == acc['zone_agreement']      # imm's zone is the most probable
    assert 0.8 < z['mean_p_true'] < 1.0 and 0.0 < z['brier'] < 0.3
    # the figures by hand from the bag
    est = bags.read_estimates(out, covariance=False)['estimator']
    tr = bags.read_truth(SHIPPED / 'xaxis_square_sine')
    p, tz = est.zone_probabilities[200:], tr.zone[200:]
    sure = p.max(axis=1) >= 0.9
    assert z['calibration'] == np.mean(p[sure].argmax(axis=1) + 1 == tz[sure])
    assert z['confident_share'] == np.mean(sure)
    # and the smoothed imm is below the online one
    sm = res['estimators']['estimator/smoothed']['accuracy']
    assert sm['l2_rms_over_online'] < 0.8 and sm['ratio'] < 0.85
    text = cli_bags.format_evaluation(res)
    assert 'zone probabilities' in text and f"{z['calibration']:.1%}" in text
    assert f"estimator/smoothed: {sm['l2_rms']:.4g} vs estimator" in text


def test_zone_probability_stats_by_hand() -> None:
    p = np.array([[0.95, 0.05, 0.0], [0.1, 0.9, 0.0], [0.2, 0.3, 0.5], [0.0, 0.05, 0.95],
                  [math.nan, 0.5, 0.5]])
    tz = np.array([1, 1, 3, 3, 2])
    s = bags.zone_probability_stats(p, tz)
    assert s['samples'] == 4
    assert s['confident_share'] == 0.75 and s['calibration'] == pytest.approx(2 / 3)
    assert s['zone_agreement'] == 0.75
    assert s['mean_p_true'] == pytest.approx((0.95 + 0.1 + 0.5 + 0.95) / 4)
    brier = ((0.05 ** 2 + 0.05 ** 2) + (0.9 ** 2 + 0.9 ** 2 + 0.0) + (0.2 ** 2 + 0.3 ** 2 + 0.5 ** 2)
             + (0.05 ** 2 + 0.05 ** 2)) / 4
    assert s['brier'] == pytest.approx(brier)
    assert bags.zone_probability_stats(np.zeros((0, 3)), np.zeros(0))['samples'] == 0


# --------------------------------------------------------------------------- NIS (issue 5, item 8)


def test_evaluate_reports_the_nis_figures_of_the_consistency_test(tmp_path: Path) -> None:
    """The time-averaged NIS and the share of per-sample NIS in the χ²₁ 95 % band that
    ``evaluate`` reports are test_robust_core's figures of the same samples (ν²/S of each
    estimate ``process`` returns), and the text report prints both."""
    src = _experiment(tmp_path, 1200)
    model = bags.bag_info(src).model()
    out = tmp_path / 'e'
    bags.estimate_bag(src, out, model=model, filters=['mkf', 'mkf_aug'])
    res = bags.evaluate_bag(out, src, burn_in=0)
    js = bags.read_joint_states(src)
    for f in ('mkf', 'mkf_aug'):
        pipe = EstimationPipeline(model, PipelineConfig(filter=f))
        outs = [pipe.process(int(s), float(u), float(v))
                for s, u, v in zip(js.stamp_ns, js.u, js.velocity)]
        nis = np.array([o.result.innovation ** 2 / o.result.innovation_var for o in outs])
        mean, share = _nis_figures(nis)
        inn = res['estimators'][f]['innovation']
        assert inn['samples'] == 1200
        assert inn['mean_nis'] == pytest.approx(mean, rel=1e-12)
        assert inn['share_in_band'] == share
        assert inn['mean_nis'] == pytest.approx(pipe.mean_nis, rel=1e-12)   # /diagnostics' too
    aug = res['estimators']['mkf_aug']['innovation']
    assert 0.9 < aug['mean_nis'] < 1.1 and 0.93 < aug['share_in_band'] < 0.97
    rc, text, _ = run(['evaluate', str(out), '--truth', str(src), '--burn-in', '0'])
    assert rc == 0
    line = next(t for t in text.splitlines() if t.startswith('mkf_aug ') and '…' in t)
    assert f"{aug['mean_nis']:.3f}" in line and f"{aug['share_in_band']:.1%}" in line


# --------------------------------------------------------------------------- every filter


def test_estimate_evaluate_plot_with_every_filter(tmp_path: Path) -> None:
    src = _experiment(tmp_path, 300)
    rc, out, err = run(['estimate', str(src), '--out', str(tmp_path / 'a'), '--quiet', '--smooth',
                        '--filter', 'mkf,mkf_paper,kf,mkf_aug,imm'])
    assert rc == 0, err
    assert '/imm/smoothed/…  imm smoothed: 300 estimates' in out
    rc, out, err = run(['estimate', str(src), '--out', str(tmp_path / 'b'), '--quiet',
                        '--filter', 'pf', '--particles', '300'])
    assert rc == 0, err
    assert '/estimator/…  pf: 300 estimates' in out
    res = bags.evaluate_bag(tmp_path / 'a', src, burn_in=100)
    assert len(res['estimators']) == 10
    text = cli_bags.format_evaluation(res)
    assert 'zone probabilities' in text and 'kf/smoothed: ' in text
    rc, text, err = run(['evaluate', str(tmp_path / 'b'), '--truth', str(src), '--json',
                         '--burn-in', '100'])
    assert rc == 0, err
    b = json.loads(text)['estimators']
    assert list(b) == ['estimator'] and b['estimator']['filter'] == 'pf'
    assert b['estimator']['accuracy']['zone_probabilities']['samples'] == 200
    for e in [*res['estimators'].values(), *b.values()]:
        assert math.isfinite(e['accuracy']['l2_rms'])
    for bag in ('a', 'b'):
        rc, text, err = run(['plot', str(tmp_path / bag), '--truth', str(src), '--dir',
                             str(tmp_path / f'fig_{bag}'), '--duration', '3'])
        assert rc == 0, err
    names = sorted(p.name for p in (tmp_path / 'fig_a').iterdir())
    assert names == ['characteristic.png', 'errors.png', 'mkf_vs_kf.png', 'states_imm.png',
                     'states_kf.png', 'states_mkf.png', 'states_mkf_aug.png',
                     'states_mkf_paper.png', 'zone_probabilities.png', 'zones.png']
    assert sorted(p.name for p in (tmp_path / 'fig_b').iterdir()) == [
        'characteristic.png', 'errors.png', 'states_estimator.png', 'zone_probabilities.png',
        'zones.png']
    for p in [*(tmp_path / 'fig_a').iterdir(), *(tmp_path / 'fig_b').iterdir()]:
        assert p.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and p.stat().st_size > 5000


# --------------------------------------------------------------------------- parameters


def test_estimate_params_file_sets_the_gate_and_the_psd_test_as_the_node(tmp_path: Path) -> None:
    """nis_gate, gate_limit, psd_every from the node's parameter file reach the pipeline."""
    from sandwich_estimator.model import excitation_input
    from sandwich_estimator.plant import simulate

    model = load_model('xaxis')
    sim = simulate(model, excitation_input(model.excitation, 400), seed=1)
    vel = sim.y / model.velocity_scale
    vel[100:110] += 0.5                                # outliers
    src = tmp_path / 'spiky'
    with bags.BagWriter(src) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        for k in range(400):
            w.write('/joint_states', BASE + k * T_NS, _js(BASE + k * T_NS, float(vel[k]),
                                                          float(sim.u[k])))
    params = tmp_path / 'p.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        'filter': 'mkf_aug', 'nis_gate': 8.81, 'gate_limit': 4, 'psd_every': 0}}}))
    rc, out, err = run(['estimate', str(src), '--out', str(tmp_path / 'e'), '--params', str(params),
                        '--quiet'])
    assert rc == 0, err
    pipe = EstimationPipeline(model, PipelineConfig(filter='mkf_aug', nis_gate=8.81, gate_limit=4,
                                                    psd_every=0, filter_config=FilterConfig()))
    want = [o for o in (pipe.process(BASE + k * T_NS, float(sim.u[k]), float(vel[k]))
                        for k in range(400)) if o is not None]
    assert pipe.rejected['outlier'] >= 4 and pipe.inflations >= 1
    assert f"outlier {pipe.rejected['outlier']}" in out
    got = bags.read_estimates(tmp_path / 'e')['estimator']
    np.testing.assert_array_equal(got.x, np.array([o.result.x for o in want]))
    for key, value, match in (('gate_limit', 0, 'gate_limit: expected an integer ≥ 1, found 0'),
                              ('psd_every', -1, 'psd_every: expected an integer ≥ 0, found -1'),
                              ('psd_every', 2.5, 'psd_every: expected an integer ≥ 0, found 2.5'),
                              ('nis_gate', 'high', "nis_gate: expected a number ≥ 0, found 'high'"),
                              ('nis_gate', -1.0, 'nis_gate: expected a number ≥ 0, found -1.0')):
        params.write_text(yaml.safe_dump({key: value}))
        rc, _, err = run(['estimate', str(src), '--out', str(tmp_path / 'x'), '--params',
                          str(params)])
        assert rc == 2 and err.startswith(f'ERROR: {params}: {match}'), err


def test_the_shipped_parameter_file_is_understood() -> None:
    from sandwich_estimator.cli_bags import PARAM_IGNORED, PARAM_KEYS, load_params

    assert {'nis_gate', 'gate_limit', 'psd_every'} <= set(PARAM_KEYS)
    values = load_params(REPO / 'config' / 'estimator.params.yaml')
    raw = yaml.safe_load((REPO / 'config' / 'estimator.params.yaml').read_text())
    keys = set(raw['/**']['ros__parameters'])
    assert keys <= set(PARAM_KEYS) | set(PARAM_IGNORED)
    assert set(values) == keys & set(PARAM_KEYS)
    assert EstimationPipeline(load_model('xaxis')).trace is None   # the plain path records nothing
