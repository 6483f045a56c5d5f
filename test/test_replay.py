"""replay_node and recorder_node: live replay into estimator_node equals `sandwich estimate`
(in one process and across processes), recorded bags read back, replay options."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import UInt8

from sandwich_estimator import bags
from sandwich_estimator.errors import BagError, ConfigError
from sandwich_estimator.model import load_model
from sandwich_estimator.ros import conversions as conv
from sandwich_estimator.ros.estimator_node import EstimatorNode
from sandwich_estimator.ros.recorder_node import RecorderNode
from sandwich_estimator.ros.replay_node import ReplayNode
from sandwich_estimator.testing.harness import (
    Harness,
    NodeProcess,
    domain_env,
    fresh_domain_id,
    python_module_cmd,
)

pytestmark = pytest.mark.ros

N = 300                     #: samples of the test bag (6 s at 20 ms)
T_NS = 20_000_000
RATE = 5.0                  #: replay speed: 4 ms between samples
EST_TOPICS = [f'/estimator/{t}' for t in ('state', 'covariance', 'zone', 'backlash_output')]


@pytest.fixture(scope='module')
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('replay') / 'exp'
    bags.write_experiment(path, bags.SCENARIOS['xaxis_square_sine'], samples=N)
    return path


@pytest.fixture(scope='module')
def offline(bag: Path) -> bags.EstimateSeries:
    """`sandwich estimate BAG` (mkf, which the estimator nodes here are told to run, on the
    xaxis model they load by default)."""
    out = bag.parent / 'offline'
    bags.estimate_bag(bag, out, model=load_model('xaxis'), filters=['mkf'])
    return bags.read_estimates(out)['estimator']


@pytest.fixture
def harness() -> Iterator[Harness]:
    with Harness(domain_id=fresh_domain_id()) as h:
        yield h


def assert_same_estimates(live: bags.EstimateSeries, off: bags.EstimateSeries) -> None:
    assert len(live) == len(off) == N
    assert np.array_equal(live.stamp_ns, off.stamp_ns)
    assert np.max(np.abs(live.x - off.x)) <= 1e-9
    assert live.P is not None and off.P is not None and np.max(np.abs(live.P - off.P)) <= 1e-9
    assert live.zone is not None and np.array_equal(live.zone, off.zone)
    assert live.v is not None and off.v is not None and np.max(np.abs(live.v - off.v)) <= 1e-9


def check_recording(path: Path, counts: dict[str, int]) -> None:
    """metadata.yaml, rosbags and the mcap reader agree on what was recorded."""
    from mcap.reader import make_reader

    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    listed = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert listed == counts and meta['message_count'] == sum(counts.values())
    ros = list(bags.iter_raw(path))
    assert len(ros) == sum(counts.values())
    [mcap_file] = meta['relative_file_paths']
    with open(path / mcap_file, 'rb') as f:
        reader = make_reader(f)
        mc = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]
        stats = reader.get_summary().statistics
    assert sorted(mc) == sorted((t, log, d) for t, _, log, d in ros)
    assert stats.message_count == sum(counts.values())


# --------------------------------------------------------------------------- in one process


def test_replay_into_the_estimator_equals_sandwich_estimate_and_records_a_readable_bag(
        harness: Harness, bag: Path, offline: bags.EstimateSeries, tmp_path: Path) -> None:
    h = harness
    est = h.node(EstimatorNode, params={'filter': 'mkf'})
    rec = h.node(RecorderNode, params={'output': str(tmp_path / 'run'),
                                       'topics': [*EST_TOPICS, '/joint_states']})
    states = h.collect(JointState, '/estimator/state')
    h.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in (
        est.pub_cov, est.pub_zone, est.pub_v)) and est.pub_state.get_subscription_count() >= 2,
        what='the recorder and the collector to match the estimator')
    rep = h.node(ReplayNode, params={'bag': str(bag), 'rate': RATE, 'topics': ['/joint_states'],
                                     'wait_for_subscribers': 2})
    h.spin_until(lambda: len(states) >= N and rep.finished.is_set(), timeout_sec=60,
                 what=f'{N} estimates')
    h.spin_until(lambda: sum(rec.counts.values()) >= 5 * N, what='the recording')
    assert rep.published == N
    path = rec.close()
    assert path == tmp_path / 'run'
    # the live messages themselves
    live_x = np.array([list(m.position) for m in states.messages])
    assert [conv.stamp_to_ns(m.header.stamp) for m in states.messages] == offline.stamp_ns.tolist()
    assert np.max(np.abs(live_x - offline.x)) <= 1e-9
    # the recorded live run, read back with rosbags, equals `sandwich estimate`
    check_recording(path, {t: N for t in [*EST_TOPICS, '/joint_states']})
    assert_same_estimates(bags.read_estimates(path)['estimator'], offline)
    # replay publishes the recorded bytes unchanged
    sent = [d for _, _, _, d in bags.iter_raw(bag, ['/joint_states'])]
    got = [d for _, _, _, d in bags.iter_raw(path, ['/joint_states'])]
    assert got == sent
    # and `sandwich evaluate` reads the recording (no …/innovation live: no NIS)
    res = bags.evaluate_bag(path, bag, burn_in=50)
    assert res['estimators']['estimator']['accuracy']['samples'] == N - 50
    assert 'innovation' not in res['estimators']['estimator']


def test_replay_offset_topic_selection_clock_and_rate(harness: Harness, bag: Path) -> None:
    h = harness
    js = h.collect(JointState, '/joint_states')
    zones = h.collect(UInt8, '/truth/zone')
    clock = h.collect(Clock, '/clock')
    truth_state = h.collect(JointState, '/truth/state')
    rate, skip = 10.0, 50
    rep = h.node(ReplayNode, params={'bag': str(bag), 'rate': rate, 'start_offset': skip * T_NS / 1e9,
                                     'topics': ['/joint_states', 'truth/zone'], 'clock': True,
                                     'wait_for_subscribers': 1})
    last = bags.BASE_STAMP_NS + (N - 1) * T_NS

    def tick(m: Clock) -> int:
        return m.clock.sec * 10**9 + m.clock.nanosec
    h.spin_until(lambda: rep.finished.is_set() and len(js) >= N - skip and len(zones) >= N - skip
                 and len(clock) > 0 and tick(clock.last) == last, timeout_sec=60, what='the replay')
    stamps = [conv.stamp_to_ns(m.header.stamp) for m in js.messages]
    assert stamps == [bags.BASE_STAMP_NS + k * T_NS for k in range(skip, N)]
    assert len(zones) == N - skip and len(truth_state) == 0      # not selected
    ticks = [tick(m) for m in clock.messages]
    assert ticks == sorted(set(ticks)) and ticks[0] == stamps[0] and ticks[-1] == stamps[-1]
    span = (js.arrivals_ns[-1] - js.arrivals_ns[0]) * 1e-9
    expected = (N - skip - 1) * T_NS * 1e-9 / rate
    assert expected * 0.9 <= span <= expected * 3 + 1.0, (span, expected)


def test_replay_waits_for_subscribers_and_loops(harness: Harness, tmp_path: Path) -> None:
    h = harness
    short = tmp_path / 'short'
    bags.write_experiment(short, bags.SCENARIOS['paper_sim'], samples=10)    # 0.1 s samples
    rep = h.node(ReplayNode, params={'bag': str(short), 'rate': 20.0, 'loop': True,
                                     'topics': ['/joint_states']})
    h.spin_for(0.3)
    assert rep.published == 0, 'started before any subscriber was matched'
    js = h.collect(JointState, '/joint_states')
    h.spin_until(lambda: len(js) >= 25, timeout_sec=30, what='three loops')
    assert rep.loops >= 2
    stamps = [conv.stamp_to_ns(m.header.stamp) for m in js.messages[:20]]
    assert stamps[:10] == stamps[10:20]                          # the same bag again


@pytest.mark.parametrize(('params', 'error', 'match'), [
    ({'bag': ''}, ConfigError, 'replay: bag: required'),
    ({'bag': '/nonexistent/bag'}, BagError, 'replay: /nonexistent/bag: no such bag'),
    ({'rate': 0.0}, ConfigError, 'rate: expected a number > 0'),
    ({'topics': ['/nope']}, BagError, 'no topic /nope'),
    ({'start_offset': -1.0}, ConfigError, 'start_offset: expected a number ≥ 0'),
])
def test_replay_refuses_bad_parameters(harness: Harness, bag: Path, params: dict, error: type,
                                       match: str) -> None:
    with pytest.raises(error, match=match):
        harness.node(ReplayNode, params={'bag': str(bag), **params})


def test_recorder_refuses_an_existing_output_and_stops_after_max_messages(
        harness: Harness, bag: Path, tmp_path: Path) -> None:
    (tmp_path / 'taken').mkdir()
    (tmp_path / 'taken' / 'file').write_text('x')
    with pytest.raises(BagError, match='already exists'):
        harness.node(RecorderNode, params={'output': str(tmp_path / 'taken')})
    rec = harness.node(RecorderNode, params={'output': str(tmp_path / 'r'), 'topics': ['/truth/zone'],
                                             'max_messages': 40})
    harness.node(ReplayNode, params={'bag': str(bag), 'rate': 20.0, 'topics': ['/truth/zone']})
    harness.spin_until(rec.finished.is_set, timeout_sec=30, what='40 recorded messages')
    assert rec.path == tmp_path / 'r'
    check_recording(rec.path, {'/truth/zone': 40})


# --------------------------------------------------------------------------- across processes


def test_replay_estimator_and_recorder_processes_equal_sandwich_estimate(
        bag: Path, offline: bags.EstimateSeries, tmp_path: Path) -> None:
    """python -m … --ros-args: replay_node → estimator_node → recorder_node, stopped by SIGTERM."""
    logs = tmp_path / 'logs'
    out = tmp_path / 'live'
    mod = 'sandwich_estimator.ros.'
    domain = fresh_domain_id()
    env = domain_env(domain)
    procs = [
        NodeProcess('estimator', python_module_cmd(mod + 'estimator_node', '-p', 'filter:=mkf'),
                    log_dir=logs, env=env),
        NodeProcess('recorder', python_module_cmd(
            mod + 'recorder_node', '-p', f'output:={out}',
            '-p', f'topics:=[{",".join(EST_TOPICS)}]'), log_dir=logs, env=env),
    ]
    replay = None

    def logs_of_all() -> str:
        return '\n'.join(p.describe() for p in [*procs, *([replay] if replay else [])])
    try:
        with Harness(domain_id=domain) as h:
            node = h.listener
            try:
                h.spin_until(lambda: all(node.count_subscribers(t) >= 1 for t in EST_TOPICS)
                             and all(node.count_publishers(t) >= 1 for t in EST_TOPICS)
                             and node.count_subscribers('/joint_states') >= 1,
                             timeout_sec=60, what='the estimator and the recorder processes')
            except TimeoutError as err:
                raise AssertionError(f'{err}\n{logs_of_all()}') from err
            replay = NodeProcess('replay', python_module_cmd(
                mod + 'replay_node', '-p', f'bag:={bag}', '-p', f'rate:={RATE}',
                '-p', 'topics:=[/joint_states]'), log_dir=logs, env=env)
            deadline = time.monotonic() + 60
            while replay.returncode is None and time.monotonic() < deadline:
                h.spin_for(0.2)
            assert replay.returncode == 0, logs_of_all()
            h.spin_for(0.5)                 # the last estimates reach the recorder
        assert procs[1].stop(signal.SIGTERM) == 0, logs_of_all()
        assert procs[0].stop(signal.SIGINT) == 0, logs_of_all()
    finally:
        for p in [*procs, *([replay] if replay else [])]:
            if p.returncode is None:
                p.stop(signal.SIGKILL)
    assert out.is_dir(), logs_of_all()
    check_recording(out, {t: N for t in EST_TOPICS})
    assert_same_estimates(bags.read_estimates(out)['estimator'], offline)
    assert 'bag written' in procs[1].stderr()


def test_recorder_process_refuses_an_existing_output_with_one_error_line(tmp_path: Path) -> None:
    (tmp_path / 'x').mkdir()
    (tmp_path / 'x' / 'f').write_text('keep')
    p = NodeProcess('recorder', python_module_cmd('sandwich_estimator.ros.recorder_node',
                                                  '-p', f'output:={tmp_path / "x"}'),
                    log_dir=tmp_path / 'logs', env=domain_env(fresh_domain_id()))
    assert p.popen.wait(timeout=60) == 2
    err = p.stderr().strip().splitlines()
    assert err[-1].startswith('ERROR: recorder: ') and str(tmp_path / 'x') in err[-1]
    assert [ln for ln in err if 'ERROR' in ln] == [err[-1]]
    assert 'Traceback' not in p.stderr() and (tmp_path / 'x' / 'f').read_text() == 'keep'


# --------------------------------------------------------------------------- the source


def test_replay_source_streams_the_selection_on_every_pass_in_memory_of_one_chunk(
        bag: Path, tmp_path: Path) -> None:
    """ReplaySource gives iter_raw's messages (selected topics, from start_offset on) on
    every pass, and holds one chunk, not the bag: the peak traced memory of a pass over a
    bag 4× longer is the same, to a tenth of the longer bag's size on disk."""
    import tracemalloc

    from sandwich_estimator.ros.replay_node import ReplaySource

    every = [(t, log, d) for t, _, log, d in bags.iter_raw(bag)]
    src = ReplaySource(bag, ['joint_states', '/truth/zone'], 1.0)
    first = min(log for _, log, _ in every) + 1_000_000_000
    want = [r for r in every if r[0] in ('/joint_states', '/truth/zone') and r[1] >= first]
    assert len(src) == len(want) > 0 and src.first_log_ns == want[0][1]
    assert [tuple(r) for r in src] == want == [tuple(r) for r in src]     # two passes
    assert set(src.types) == {'/joint_states', '/truth/zone'}
    empty = ReplaySource(bag, None, 1e6)                 # nothing after the offset
    assert len(empty) == 0 and empty.first_log_ns is None and list(empty) == []
    with pytest.raises(BagError, match='no topic /nope'):
        ReplaySource(bag, ['/nope'], 0.0)

    def peak(path: Path) -> tuple[int, int]:
        tracemalloc.start()
        try:
            n = sum(1 for _ in ReplaySource(path, None, 0.0))
            return n, tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    small, big = tmp_path / 'small', tmp_path / 'big'
    bags.write_experiment(small, bags.SCENARIOS['xaxis_square_sine'], samples=10_000)
    bags.write_experiment(big, bags.SCENARIOS['xaxis_square_sine'], samples=40_000)
    (n_small, p_small), (n_big, p_big) = peak(small), peak(big)
    size_big = sum(f.stat().st_size for f in big.iterdir())
    print(f'ReplaySource peak traced memory: {n_small} messages {p_small / 2**20:.2f} MiB, '
          f'{n_big} messages {p_big / 2**20:.2f} MiB (bag {size_big / 2**20:.2f} MiB on disk)')
    assert n_big == 4 * n_small
    # both bags span many 1 MiB chunks: the peak is one chunk's, whatever the length
    # (holding the messages, as the loader once did, costs ≈ 200 B each: 24 MiB more here)
    assert abs(p_big - p_small) < 0.1 * size_big
