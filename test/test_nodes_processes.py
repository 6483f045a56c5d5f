"""The installed executables as separate processes, at real time, observed from this process."""

from __future__ import annotations

import json
import math
import shutil
import signal
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import JointState
from std_msgs.msg import UInt8
from std_srvs.srv import Trigger

from sandwich_estimator import bags
from sandwich_estimator.cli_live import DemoResult, demo_commands, format_demo
from sandwich_estimator.ros import conversions as conv
from sandwich_estimator.testing.harness import (
    Harness,
    NodeProcess,
    domain_env,
    fresh_domain_id,
)

pytestmark = pytest.mark.ros

RUN_SECONDS = 5.0


def _alive(*procs: NodeProcess) -> bool:
    """True while every process runs; an AssertionError with its stderr once one has ended."""
    for p in procs:
        if p.returncode is not None:
            raise AssertionError(f'{p.name} ended early\n{p.describe()}')
    return True


def _clean_exit(p: NodeProcess, code: int) -> None:
    assert code == 0, p.describe()
    assert 'Traceback' not in p.stderr() + p.stdout(), p.describe()


def test_simulator_and_estimator_processes_live(ros_install: Any, tmp_path: Path) -> None:
    domain = fresh_domain_id()
    env = domain_env(domain, ros_install.env)
    with Harness(domain_id=domain) as h:
        joint = h.collect(JointState, '/joint_states')
        state = h.collect(JointState, '/estimator/state')
        zone = h.collect(UInt8, '/estimator/zone')
        diag = h.collect(DiagnosticArray, '/diagnostics')
        est = NodeProcess('estimator', [ros_install.exe('estimator_node')],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        h.spin_until(lambda: _alive(est) and state.subscription.get_publisher_count() >= 1
                     and diag.subscription.get_publisher_count() >= 1, timeout_sec=30.0,
                     what='the estimator process to match this listener')
        # the estimator and this listener: no sample is published before both are matched
        sim = NodeProcess('simulator', [ros_install.exe('simulator_node'), '--ros-args',
                                        '-p', 'wait_for_subscribers:=2', '-p', 'seed:=4'],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        procs = (sim, est)
        codes: dict[str, int] = {}
        try:
            h.spin_until(lambda: _alive(*procs) and len(state) > 0, timeout_sec=30.0,
                         what='the first estimate')
            start = time.monotonic()
            h.spin_until(lambda: _alive(*procs) and time.monotonic() - start >= RUN_SECONDS,
                         timeout_sec=RUN_SECONDS + 5.0, what=f'{RUN_SECONDS} s of samples')
            n_before = len(state)
            response = h.call(h.listener.create_client(Trigger, '/estimator/reset'),
                              Trigger.Request())
            h.spin_until(lambda: _alive(*procs) and len(state) >= n_before + 10,
                         what='estimates after the reset')
            h.spin_until(lambda: _alive(*procs) and any(
                conv.status_values(m.status[0]).get('manual resets') == '1'
                for m in diag.messages[-3:] if m.status), timeout_sec=5.0,
                what='/diagnostics counting the reset')
        finally:
            t_stop = time.monotonic_ns()
            for p in procs:
                codes[p.name] = p.stop(signal.SIGINT)
        h.settle([joint, state, zone, diag])
    for p in procs:
        _clean_exit(p, codes[p.name])
    assert response.success, response.message

    input_stamps = {conv.stamp_to_ns(m.header.stamp) for m in joint.messages}
    states = [conv.parse_state(m) for m in state.messages]
    assert all(isinstance(s, conv.StateEstimate) for s in states)
    for s in states:
        assert s.stamp_ns in input_stamps, f'estimate stamped {s.stamp_ns}: no such input'
        assert np.all(np.isfinite(s.x)) and s.names == ['x11', 'x12', 'x21', 'x22']
    assert {m.data for m in zone.messages} <= {1, 2, 3}

    # real time: 50 Hz of samples, stamps 20 ms apart (the rate over what arrived while
    # this listener spun; what it takes after the stops arrives as late as they took)
    stamps = np.array(sorted(input_stamps))
    assert np.all(np.diff(stamps) == 20_000_000)
    running = [t for t in joint.arrivals_ns if t <= t_stop]
    span = (running[-1] - running[0]) / 1e9
    rate = (len(running) - 1) / span
    assert 45.0 <= rate <= 55.0, f'{rate:.1f} Hz'
    assert len(state) == len(joint)         # nothing lost: the listener matched beforehand

    # /diagnostics at 1 Hz from the estimator
    mine = [(t, m.status[0]) for t, m in zip(diag.arrivals_ns, diag.messages)
            if m.status and m.status[0].name == '/estimator: state estimate']
    assert len(mine) >= int(RUN_SECONDS) - 1
    intervals = np.diff([t for t, _ in mine]) / 1e9
    assert 0.9 <= statistics.median(intervals) <= 1.1, intervals
    t_last, status = mine[-1]
    last = conv.status_values(status)
    assert conv.status_level(status) == conv.LEVEL_OK, last
    assert last['manual resets'] == '1' and last['skipped'] == '0' and last['gaps'] == '0'
    received_before = sum(1 for t in joint.arrivals_ns if t <= t_last)
    assert abs(int(last['samples']) - received_before) <= 3, (last['samples'], received_before)
    print(f'{len(joint)} samples at {rate:.2f} Hz, {len(state)} estimates, diagnostics every '
          f'{statistics.median(intervals):.3f} s, estimator latency p50 '
          f'{last["latency p50 (ms)"]} ms, p99 {last["latency p99 (ms)"]} ms')


def test_sigterm_ends_both_cleanly_in_an_axis_namespace(ros_install: Any, tmp_path: Path) -> None:
    """Both nodes under ``__ns:=/axis_x``; SIGTERM ends them with exit code 0."""
    ns = ['--ros-args', '-r', '__ns:=/axis_x']
    domain = fresh_domain_id()
    env = domain_env(domain, ros_install.env)
    with Harness(domain_id=domain) as h:
        state = h.collect(JointState, '/axis_x/estimator/state')
        est = NodeProcess('estimator', [ros_install.exe('estimator_node'), *ns],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        sim = NodeProcess('simulator', [ros_install.exe('simulator_node'), *ns,
                                        '-p', 'speed_factor:=4.0'],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        codes: dict[str, int] = {}
        try:
            h.spin_until(lambda: _alive(sim, est) and len(state) >= 20, timeout_sec=30.0,
                         what='estimates on /axis_x/estimator/state')
        finally:
            for p in (sim, est):
                codes[p.name] = p.stop(signal.SIGTERM)
    for p in (sim, est):
        _clean_exit(p, codes[p.name])
    assert all(math.isfinite(v) for m in state.messages for v in m.position)


def test_sigusr1_prints_the_stacks_of_a_running_node_which_goes_on(ros_install: Any,
                                                                   tmp_path: Path) -> None:
    """``kill -USR1`` makes a node print where each thread is (what
    :meth:`NodeProcess.stacks` reports for a process that does not end); the node goes on
    estimating and still ends cleanly."""
    domain = fresh_domain_id()
    env = domain_env(domain, ros_install.env)
    with Harness(domain_id=domain) as h:
        state = h.collect(JointState, '/estimator/state')
        est = NodeProcess('estimator', [ros_install.exe('estimator_node')],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        sim = NodeProcess('simulator', [ros_install.exe('simulator_node'),
                                        '--ros-args', '-p', 'speed_factor:=4.0'],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        codes: dict[str, int] = {}
        try:
            h.spin_until(lambda: _alive(sim, est) and len(state) >= 20, timeout_sec=30.0,
                         what='estimates on /estimator/state')
            report = est.stacks()
            h.spin_until(lambda: 'most recent call first' in est.stderr(), timeout_sec=10.0,
                         what='the Python stacks on stderr')
            before = len(state)
            h.spin_until(lambda: _alive(sim, est) and len(state) >= before + 20,
                         timeout_sec=30.0, what='estimates after SIGUSR1')
        finally:
            for p in (sim, est):
                codes[p.name] = p.stop(signal.SIGINT)
    assert 'spin_until_signal' in est.stderr(), est.describe()
    assert 'native stacks' in report
    if shutil.which('gdb') is not None:
        assert '\nThread 1 ' in report and '\n#0 ' in report, report[-3000:]
    for p in (sim, est):
        _clean_exit(p, codes[p.name])


# --------------------------------------------------------------------------- the commands

MAIN = 'import sys; from sandwich_estimator.cli import main; sys.exit(main(sys.argv[1:]))'


def _sandwich(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-c', MAIN, *args], env=domain_env(fresh_domain_id()),
                          stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=timeout, check=False)


def test_demo_command_runs_the_nodes_live_records_a_bag_and_reports(tmp_path: Path) -> None:
    bag = tmp_path / 'out' / 'demo'
    proc = _sandwich('demo', '--seconds', '4', '--burn-in', '50', '--record', str(bag), '--json',
                     timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    r = json.loads(proc.stdout)
    n = r['samples']
    assert n >= 190 and 45 <= r['rate_hz'] <= 55
    assert r['estimates'] == {'mkf': n, 'kf': n, 'imm': n}
    assert r['zone_probabilities'] == {'imm': n}
    assert set(r['offline_max_diff']) == {'mkf', 'kf', 'imm'}
    assert all(v <= 1e-9 for v in r['offline_max_diff'].values()), r['offline_max_diff']
    assert r['l2']['mkf'] < r['l2']['kf'] and r['l2']['imm'] < r['l2']['kf']
    assert r['l2']['oracle'] > 0
    for shares in r['zone_shares'].values():
        assert math.isclose(sum(shares.values()), 1.0)
    assert r['latency_node']['mkf']['p50'] > 0 and not r['problems']

    # the bag the recorder finished on SIGINT: metadata.yaml, read back with rosbags
    assert r['bag']['path'] == str(bag) and (bag / 'metadata.yaml').is_file()
    assert not list(bag.parent.glob('.*')), 'a temporary directory was left behind'
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'mcap'
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == r['bag']['counts'] and meta['message_count'] == sum(counts.values())
    store = bags.typestore()
    read: Counter[str] = Counter()
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)
            read[conn.topic] += 1
    assert dict(read) == counts
    expected = {f'/{t}': n for t in ('joint_states', 'truth/state', 'truth/zone',
                                      'truth/backlash_output')}
    for f in ('mkf', 'kf', 'imm'):
        expected.update({f'/{f}/{t}': n for t in ('state', 'covariance', 'zone',
                                                  'backlash_output')})
    expected['/imm/zone_probabilities'] = n
    assert {t: c for t, c in counts.items() if t != '/diagnostics'} == expected
    assert counts['/diagnostics'] >= 3                  # 1 Hz from each of the estimators
    # what it prints to evaluate the bag works (the model is in the bag's metadata)
    assert r['bag']['commands'][0] == f'sandwich evaluate {bag} --truth {bag}'
    res = bags.evaluate_bag(bag, bag, burn_in=50)
    assert set(res['estimators']) == {'mkf', 'kf', 'imm'} and res['oracle_l2_rms'] > 0
    for e in res['estimators'].values():
        assert e['accuracy']['samples'] == n - 50


def test_demo_text_names_the_bag_and_the_commands() -> None:
    r = DemoResult(model='xaxis', seconds=1.0, seed=1, network='test', domain_id='1',
                   bag={'path': 'out/demo_x', 'messages': 10, 'counts': {'/joint_states': 10},
                        'commands': demo_commands('out/demo_x')})
    text = format_demo(r)
    assert 'out/demo_x: 10 messages on 1 topics (/joint_states 10' in text
    assert '    sandwich evaluate out/demo_x --truth out/demo_x\n' in text
    assert 'sandwich plot out/demo_x --truth out/demo_x --dir out/demo_x/figures' in text


def test_latency_command_prints_figures() -> None:
    proc = _sandwich('latency', '--samples', '60', '--warmup', '10', timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert 'receive joint_states → publish ~/state' in proc.stdout
    assert 'estimates received: 60 of 60' in proc.stdout
