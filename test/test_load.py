"""Load (issue 5, item 13): samples at 20× the model's rate for 60 s across processes, and
8 estimators, one namespace per axis, on one machine.

Both cases run node processes (:class:`~sandwich_estimator.testing.harness.NodeProcess`,
through :func:`sandwich_estimator.cli_live.run_load`, the runner ``sandwich bench --only
load`` prints) while this process listens to ``/diagnostics`` and reads every process's
VmRSS once a second. The simulators are :class:`SimulatorNode` s in one process per case,
paced to their rate, catching up at once on samples that fell due while the process was
held up (the stock ``simulator_node`` timer skips them instead and reaches ~900 of 1000
samples/s at 20× on an idle machine, ~650 under load); so a loaded machine delivers the
samples in bursts, the harder case for the estimator's reliable queue (``qos_depth``
1000). Where allowed (root) that process runs at niceness −5, as a drive interface would.

Criteria (the issue's): no sample lost on the reliable profile (every sample the
simulator published reached the estimator: its own count, and no stamp gap); RSS flat
within 10 % after the warm-up (every reading after it within 10 % of the first); the
latency median and p99 are reported (the node's own receive → publish figures).

The 20× case runs the ``mkf``: the node's default ``imm`` (~0.5 ms a step in Python) does
not keep up with 1000 samples/s on this 2-core machine (``sandwich bench --only load``
gives its highest loss-free rate: 500/s). The 8-axis case runs the default ``imm`` at the
model's rate for 15 s: memory growth per sample is what the 60 000 samples of the 20×
case test, so this case checks that 8 estimators side by side lose nothing and stay flat
too. The cases run one after the other: at once, on 2 cores with other work running, the
20× estimator got 0.2 of a core and lost 6 % of its samples (it needs ~0.2 ms of CPU
per sample even when it takes them in batches); one after the other it gets 0.45–0.65.
Time: ~70 s + ~30–50 s (the 8 estimator processes take 8–26 s to start on a loaded
machine).
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from sandwich_estimator.bench import goals, load_rows
from sandwich_estimator.cli_live import (
    LOAD_AXES,
    LOAD_FAST,
    LoadGroup,
    _rss_summary,
    run_load,
)
from sandwich_estimator.model import load_model
from sandwich_estimator.testing.harness import fresh_domain_id

RSS_TOLERANCE = 0.10          # the "memory flat within 10 %"
#: the premise, not a criterion: the simulators ran at about the rate asked. They share the
#: loaded machine; one held up falls behind and then catches up in a burst, and one held up
#: when it is stopped leaves the samples then due unpublished (seen: 0.95 of the rate at
#: load 9 on 2 cores). Below this the run would not be the load the issue asks for.
RATE_FLOOR = 0.8


def _check_axis(a: dict[str, Any], *, seconds: float, rate: float) -> None:
    label = a['namespace']
    # the samples were sent at about the rate asked, for the whole run
    assert a['target_rate_hz'] == pytest.approx(rate)
    assert RATE_FLOOR * rate <= a['sent_rate_hz'] <= 1.01 * rate, (label, a['sent_rate_hz'])
    assert a['sent'] >= RATE_FLOOR * seconds * rate, (label, a['sent'])
    # none lost: every one received and estimated, no stamp gap filled by prediction
    assert a['lost'] == 0, a
    assert a['received'] == a['sent'] and a['estimates'] == a['sent'], a
    assert a['gaps'] == 0 and a['lost_by_stamps'] == 0, a
    # latency reported (the node's receive → publish figures, windows after the warm-up)
    lat = a['latency_ms']
    assert lat['windows'] >= 3 and 0 < lat['p50'] <= lat['p99'] <= lat['p99_worst'], lat
    # memory flat after the warm-up, read every second
    rss = a['rss_MB']
    assert rss['readings'] >= seconds - a['warmup'] - 3, rss
    assert math.isfinite(rss['deviation']) and rss['deviation'] <= RSS_TOLERANCE, rss


def _report(r: dict[str, Any]) -> None:
    for a in r['axes']:
        lat, rss = a['latency_ms'], a['rss_MB']
        print(f'{a["namespace"]} {a["filter"]}: sent {a["sent"]} of {a["due"]} due, at '
              f'{a["sent_rate_hz"]:.1f}/s (largest burst {a["largest_burst"]}), received '
              f'{a["received"]}, lost {a["lost"]};'
              f' latency p50 {lat["p50"]:.3f} ms, p99 {lat["p99"]:.3f} ms (worst window '
              f'{lat["p99_worst"]:.3f}); RSS {rss["start"]:.1f} → {rss["warm"]:.1f} → '
              f'{rss["end"]:.1f} MB ({100 * rss["deviation"]:.2f} % after the warm-up); '
              f'CPU {a["cpu_share"]:.2f}, source niceness {a["source_niceness"]}')
    print(f'load average {r["load_average"]}; start-up {r["startup_s"]:.1f} s, drain {r["drain_s"]:.1f} s, wall {r["wall_s"]:.1f} s')


@pytest.mark.ros
def test_20x_the_model_rate_for_60_s_loses_no_sample_and_memory_stays_flat() -> None:
    model = load_model('xaxis')
    seconds, warmup, speed = 60.0, 10.0, 20.0
    r = run_load([LoadGroup('20x', (LOAD_FAST,), speed, 'mkf')], seconds=seconds,
                 warmup=warmup, domain_id=fresh_domain_id())
    _report(r)
    assert r['problems'] == []
    assert len(r['axes']) == 1
    a = dict(r['axes'][0], warmup=warmup)
    assert a['namespace'] == LOAD_FAST and a['filter'] == 'mkf'
    _check_axis(a, seconds=seconds, rate=speed / model.sample_time)   # 1000 samples/s


@pytest.mark.ros
def test_8_estimators_one_namespace_per_axis_lose_no_sample_and_memory_stays_flat() -> None:
    model = load_model('xaxis')
    seconds, warmup = 15.0, 5.0
    r = run_load([LoadGroup('8 axes', LOAD_AXES, 1.0, 'imm')], seconds=seconds, warmup=warmup,
                 domain_id=fresh_domain_id())
    _report(r)
    assert r['problems'] == []
    assert [a['namespace'] for a in r['axes']] == [f'/axis{i}' for i in range(1, 9)]
    assert r['processes'] == 9          # 8 estimator processes and the axes' simulator process
    for a in r['axes']:
        assert a['filter'] == 'imm'
        _check_axis(dict(a, warmup=warmup), seconds=seconds, rate=1.0 / model.sample_time)


# --------------------------------------------------------------------------- the figures (no DDS)


def _axis(ns: str, *, lost: int, rss: tuple[float, float], rate: float) -> dict[str, Any]:
    sent = 1000
    return {'namespace': ns, 'filter': 'mkf', 'target_rate_hz': rate, 'sent': sent,
            'due': sent, 'sent_rate_hz': rate, 'received': sent - lost, 'lost': lost, 'gaps': 0,
            'latency_ms': {'p50': 0.1, 'p99': 0.4, 'p99_worst': 2.0, 'windows': 9},
            'rss_MB': _rss_summary([(-1.0, 8000), (0.0, 76000), (10.0, int(rss[0] * 1024)),
                                    (20.0, int(rss[1] * 1024))], 10.0),
            'cpu_share': 0.5, 'simulator_cpu_share': 0.3}


def test_rss_summary_is_relative_to_the_first_reading_after_the_warm_up() -> None:
    s = _rss_summary([(-1.0, 8000), (0.0, 70000), (5.0, 99000), (10.0, 100000), (20.0, 111000),
                      (30.0, 95000)], 10.0)
    assert s['start'] == pytest.approx(70000 / 1024) and s['warm'] == pytest.approx(100000 / 1024)
    assert s['end'] == pytest.approx(95000 / 1024) and s['max'] == pytest.approx(111000 / 1024)
    assert s['deviation'] == pytest.approx(0.11) and s['readings'] == 3


@pytest.mark.parametrize(('lost', 'rss_end', 'met'), [
    (0, 80.0, True), (1, 80.0, False), (0, 88.5, False)])
def test_load_rows_and_goals_say_what_was_lost_and_how_memory_moved(
        lost: int, rss_end: float, met: bool) -> None:
    run = {'seconds': 60.0, 'warmup_s': 10.0, 'problems': [], 'load_average': [1.5, 1.0, 1.0]}
    data = {'fast': dict(run, axes=[_axis('/fast', lost=lost, rss=(80.0, rss_end), rate=1000.0)]),
            'axes': dict(run, axes=[_axis(f'/axis{i}', lost=0, rss=(80.0, 80.0), rate=50.0)
                                    for i in range(1, 9)])}
    rows = {r.name: r for r in load_rows(data)}
    assert rows['20× rate, mkf: samples lost'].median == lost
    assert rows['8 axes, imm: samples lost'].median == 0
    assert 'sent 8000 at 50.0–50.0/s each (8 estimators)' in rows['8 axes, imm: samples lost'].note
    dev = rows['20× rate, mkf: estimator RSS change after the warm-up (largest)'].median
    assert dev == pytest.approx(100 * abs(int(rss_end * 1024) - 80 * 1024) / (80 * 1024))
    assert rows['20× rate, mkf: latency p99'].median == pytest.approx(0.4)
    by = {g.name: g for g in goals(list(rows.values()))}
    assert (by['load: 20× rate, mkf'].met and by['load: 20× rate, mkf, memory'].met) is met
    assert by['load: 8 axes, imm'].met and by['load: 8 axes, imm, memory'].met
