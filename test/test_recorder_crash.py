"""recorder_node stopped every way (issue 5, item 11): SIGKILL mid-run loses at most the
last chunk, and ``sandwich recover`` rebuilds a complete bag from what was written before
it; SIGINT and SIGTERM finish the bag (summary, chunk indexes, metadata.yaml).

One simulator process (the X axis at 4× speed: 200 samples/s) and three recorder
processes (``chunk_period`` 0.3 s) run at once on a private domain; the test waits until
each recorder's unfinished file holds ≥ 4 whole chunks (read with ``bags.scan_mcap``,
polled with a deadline), then stops them with SIGKILL, SIGTERM and SIGINT.  The test
process collects ``/joint_states`` itself: what was published.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _cli import run
from sensor_msgs.msg import JointState

from sandwich_estimator import bags
from sandwich_estimator.testing.harness import (
    Harness,
    NodeProcess,
    domain_env,
    fresh_domain_id,
    python_module_cmd,
    reliable_qos,
)

pytestmark = pytest.mark.ros

T_NS = 20_000_000                   #: the X axis' sample time
SPEED = 4.0                         #: simulator speed factor: 200 samples/s
CHUNK_PERIOD = 0.3                  #: s between the recorders' chunks
MIN_CHUNKS = 4                      #: whole chunks on disk before the recorders are stopped
TOPICS = ['/joint_states', '/truth/state', '/truth/zone', '/truth/backlash_output']
WAYS = ('kill', 'term', 'int')


def partial_file(out: Path) -> Path | None:
    """The MCAP file of the unfinished bag ``out`` (BagWriter's .<name>.*.partial/<name>)."""
    found = sorted(out.parent.glob(f'.{out.name}.*.partial/{out.name}/*.mcap'))
    return found[0] if found else None


def stamps(msgs: list[tuple[str, int, bytes]]) -> np.ndarray:
    return np.array([bags.stamp_ns_of(bags.deserialize(d, bags.JOINT_STATE))
                     for t, _, d in msgs if t == '/joint_states'], dtype=np.int64)


def same_samples(got: np.ndarray, pub: np.ndarray) -> bool:
    """``got`` holds exactly the published stamps between its first and last, over the span
    both saw (the test's subscription may match the simulator a few samples later)."""
    lo = max(int(got[0]), int(pub[0]))
    mine = got[got >= lo]
    return mine.size > 0 and np.array_equal(mine, pub[(pub >= lo) & (pub <= got[-1])])


def read_both(path: Path) -> list[tuple[str, int, bytes]]:
    """The bag's messages by rosbags, checked equal to the mcap library's reading (with its
    summary's statistics) and to metadata.yaml's counts."""
    from mcap.reader import make_reader

    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    ros = list(bags.iter_raw(path))
    [name] = meta['relative_file_paths']
    with open(path / name, 'rb') as f:
        reader = make_reader(f)
        mc = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]
        summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert sorted(mc) == sorted((t, log, d) for t, _, log, d in ros)
    assert summary.statistics.message_count == meta['message_count'] == len(ros)
    listed = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    counts: dict[str, int] = {}
    for t, _, _, _ in ros:
        counts[t] = counts.get(t, 0) + 1
    assert {t: c for t, c in listed.items() if c} == counts
    return [(t, log, d) for t, _, log, d in ros]


@pytest.fixture(scope='module')
def stopped(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp('crash')
    logs = tmp / 'logs'
    mod = 'sandwich_estimator.ros.'
    domain = fresh_domain_id()
    env = domain_env(domain)
    outs = {w: tmp / f'rec_{w}' for w in WAYS}
    recs = {w: NodeProcess(f'rec_{w}', python_module_cmd(
        mod + 'recorder_node', '-r', f'__node:=rec_{w}', '-p', f'output:={outs[w]}',
        '-p', f'topics:=[{",".join(TOPICS)}]', '-p', f'chunk_period:={CHUNK_PERIOD}'),
        log_dir=logs, env=env) for w in WAYS}
    sim: NodeProcess | None = None
    procs = list(recs.values())

    def describe() -> str:
        return '\n'.join(p.describe() for p in procs)
    try:
        with Harness(domain_id=domain) as h:
            published = h.collect(JointState, '/joint_states', qos=reliable_qos())
            node = h.listener
            try:
                h.spin_until(lambda: {f'rec_{w}' for w in WAYS} <= set(node.get_node_names()),
                             timeout_sec=60, what='the recorder processes')
                sim = NodeProcess('sim', python_module_cmd(
                    mod + 'simulator_node', '-p', f'speed_factor:={SPEED}'), log_dir=logs, env=env)
                procs.append(sim)

                def chunks_on_disk() -> dict[str, int]:
                    files = {w: partial_file(outs[w]) for w in WAYS}
                    return {w: bags.scan_mcap(f).chunks if f else 0 for w, f in files.items()}
                # this test's own subscription sees the samples too: a reference that must
                # overlap what the recorders hold before the kill.  It may match the
                # simulator later than the recorders do, so the chunks are counted from its
                # first sample on: two whole chunks written after it hold samples it saw.
                first: dict[str, int] = {}

                def ready() -> bool:
                    if not len(published):
                        return False
                    on_disk = chunks_on_disk()
                    if not first:
                        first.update(on_disk)
                    return len(published) >= 20 and all(
                        on_disk[w] >= max(MIN_CHUNKS, first[w] + 2) for w in WAYS)
                h.spin_until(ready, timeout_sec=60,
                             what=f'{MIN_CHUNKS} chunks from every recorder, 2 after the '
                                  'first sample this test saw')
            except TimeoutError as err:
                raise AssertionError(f'{err}\n{describe()}') from err
            before = bags.scan_mcap(partial_file(outs['kill']))     # type: ignore[arg-type]
            kill_ns = time.monotonic_ns()
            codes = {'kill': recs['kill'].stop(signal.SIGKILL)}
            after = bags.scan_mcap(partial_file(outs['kill']))      # type: ignore[arg-type]
            codes['term'] = recs['term'].stop(signal.SIGTERM)
            codes['int'] = recs['int'].stop(signal.SIGINT)
            assert sim.stop(signal.SIGINT) == 0, describe()
            h.settle([published])
            seen = np.array([bags.stamp_ns_of(m) for m in published.messages], dtype=np.int64)
            arrived = np.array(published.arrivals_ns, dtype=np.int64)
        yield {'outs': outs, 'codes': codes, 'before': before, 'after': after, 'recs': recs,
               'published': seen, 'before_kill': seen[arrived <= kill_ns], 'describe': describe}
    finally:
        for p in procs:
            if p.returncode is None:
                p.stop(signal.SIGKILL)


def test_sigkill_loses_at_most_the_last_chunk_and_recover_rebuilds_the_bag(stopped) -> None:
    out = stopped['outs']['kill']
    before, after = stopped['before'], stopped['after']
    assert stopped['codes']['kill'] == -signal.SIGKILL
    assert not out.exists() and not after.complete              # never finished
    assert before.chunks >= MIN_CHUNKS and after.chunks >= before.chunks
    # the reading commands refuse it, pointing at the recovery
    rc, _, err = run(['estimate', str(out), '--out', str(out.parent / 'est'), '--quiet'])
    assert rc == 2 and err.startswith(f'ERROR: {out}: no such bag (an unfinished recording')
    assert f'sandwich recover {out}' in err and 'Traceback' not in err
    rc, text, err = run(['recover', str(out)])
    assert rc == 0, err
    assert f'{after.path}: {after.chunks} chunks, {after.messages} messages' in text
    msgs = read_both(out)                                       # rosbags = mcap = metadata
    assert len(msgs) == after.messages >= before.messages
    got = stamps(msgs)
    pub = stopped['published']
    # a prefix of what was published: consecutive samples from the first recorded, exactly
    # the published ones up to the last (where this test's own subscription saw them)
    assert got.size >= 4 * CHUNK_PERIOD * 200 * 0.5 and np.all(np.diff(got) == T_NS), got
    assert same_samples(got, pub)
    lost = int(np.sum(stopped['before_kill'] > got[-1]))        # published before the kill
    print(f'SIGKILL: {after.chunks} chunks on disk ({before.chunks} at the poll), '
          f'{len(msgs)} messages recovered ({got.size} samples), {lost} samples published '
          f'before the kill lost, {after.size - after.good_end} bytes dropped')
    assert lost <= 200 * (CHUNK_PERIOD + 1.0)                   # the last chunk, and delivery


@pytest.mark.parametrize('way', ['term', 'int'])
def test_sigterm_and_sigint_finish_the_bag_with_summary_and_metadata(stopped, way: str) -> None:
    from mcap.reader import make_reader

    out = stopped['outs'][way]
    assert stopped['codes'][way] == 0, stopped['describe']()
    assert 'bag written' in stopped['recs'][way].stderr()
    assert partial_file(out) is None and (out / 'metadata.yaml').is_file()
    msgs = read_both(out)
    [mcap] = sorted(out.glob('*.mcap'))
    scan = bags.scan_mcap(mcap)
    assert scan.complete and scan.messages == len(msgs) and scan.chunks >= MIN_CHUNKS
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == scan.chunks
    got = stamps(msgs)
    pub = stopped['published']
    assert np.all(np.diff(got) == T_NS) and same_samples(got, pub)
    assert bags.read_joint_states(out).stamp_ns.size == got.size


def test_recover_of_a_finished_bag_is_the_same_messages(stopped, tmp_path: Path) -> None:
    src = stopped['outs']['term']
    rc, text, err = run(['recover', str(src), '--out', str(tmp_path / 'again')])
    assert rc == 0 and 'complete' in text, err
    assert read_both(tmp_path / 'again') == read_both(src)


def test_flush_chunk_puts_every_message_so_far_in_whole_chunks_on_disk(tmp_path: Path) -> None:
    from sandwich_estimator.ros.recorder_node import flush_chunk

    w = bags.BagWriter(tmp_path / 'b').open()
    try:
        w.add_topic('/truth/zone', bags.UINT8)
        [f] = sorted(tmp_path.glob('.b.*.partial/b/*.mcap'))
        assert bags.scan_mcap(f).chunks == 0 and not flush_chunk(w)     # nothing to write yet
        for k in range(1, 4):
            for i in range(50):
                w.write('/truth/zone', k * 1000 + i, bags.uint8(i % 3 + 1))
            assert flush_chunk(w) and not flush_chunk(w)
            scan = bags.scan_mcap(f)
            assert (scan.chunks, scan.messages, scan.complete) == (k, 50 * k, False)
    finally:
        w.abort()


@pytest.mark.parametrize('value', [-1.0, float('nan'), float('inf')])
def test_recorder_refuses_a_bad_chunk_period(tmp_path: Path, value: float) -> None:
    from sandwich_estimator.errors import ConfigError
    from sandwich_estimator.ros.recorder_node import RecorderNode

    with Harness(domain_id=fresh_domain_id()) as h, \
            pytest.raises(ConfigError, match='chunk_period: expected a number ≥ 0'):
        h.node(RecorderNode, params={'output': str(tmp_path / 'r'), 'chunk_period': value})
    assert not any(tmp_path.iterdir())
