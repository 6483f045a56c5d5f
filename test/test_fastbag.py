"""The fast offline path: CDR read and written in bulk, MCAP chunks read and written whole,
whole-sequence pipeline stretches, a forked pipeline process.  Each is checked against the
message-by-message reference it replaces: the same samples, the same estimates and
counters, the same messages (payload bytes, log times, order) read back by both the
rosbags and the mcap readers; memory that does not grow with the bag.

No rclpy here.
"""

from __future__ import annotations

import math
import re
import struct
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _mcap import records

from sandwich_estimator import bags, cdr, cli, cloop, fast
from sandwich_estimator.filters import FilterConfig
from sandwich_estimator.model import load_model
from sandwich_estimator.pipeline import (
    BATCH_REJECTED,
    EstimationPipeline,
    PipelineConfig,
)

T_NS = 20_000_000
BASE = bags.BASE_STAMP_NS


# --------------------------------------------------------------------------- references


def reference_read(path: Path, joint: str = 'x_axis', topic: str = '/joint_states'
                   ) -> tuple[list[tuple[int, float, float, int]], Counter[str], int]:
    """The reading as it was: every message through the typestore and joint_sample."""
    rows, bad, total = [], Counter(), 0
    for _, msgtype, log, data in bags.iter_raw(path, [topic], fast=False):
        total += 1
        try:
            msg = bags.deserialize(data, msgtype)
        except Exception:  # noqa: BLE001
            bad['malformed'] += 1
            continue
        r = bags.joint_sample(msg, joint)
        if r.reason is not None:
            bad[r.reason] += 1
            continue
        rows.append((r.stamp_ns, r.u, r.velocity, log))
    return rows, bad, total


def same_floats(a: Any, b: Any) -> bool:
    return np.asarray(a, dtype=float).tobytes() == np.asarray(b, dtype=float).tobytes()


def assert_reads_like_reference(path: Path, **kw: Any) -> bags.JointSamples:
    rows, bad, total = reference_read(path, **kw)
    js = bags.read_joint_states(path, **{k: v for k, v in kw.items() if k != 'topic'},
                                topic=kw.get('topic'))
    assert js.messages == total and js.malformed == dict(bad)
    assert js.stamp_ns.tolist() == [r[0] for r in rows]
    assert same_floats(js.u, [r[1] for r in rows])            # NaN payloads too
    assert same_floats(js.velocity, [r[2] for r in rows])
    assert js.log_ns.tolist() == [r[3] for r in rows]
    return js


def all_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, payload) in order, by rosbags; the mcap reader must agree."""
    from mcap.reader import make_reader

    ros = [(t, log, data) for t, _, log, data in bags.iter_raw(path, fast=False)]
    files = sorted(path.glob('*.mcap'))
    assert len(files) == 1
    with open(files[0], 'rb') as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == 'ros2'
        mc = [(ch.topic, m.log_time, bytes(m.data))
              for _, ch, m in reader.iter_messages(log_time_order=True)]
    with open(files[0], 'rb') as f:                    # and read as a stream, no index
        from mcap.records import Channel, Message
        from mcap.stream_reader import StreamReader
        chans: dict[int, str] = {}
        streamed = []
        for rec in StreamReader(f).records:
            if isinstance(rec, Channel):
                chans[rec.id] = rec.topic
            elif isinstance(rec, Message):
                streamed.append((chans[rec.channel_id], rec.log_time, bytes(rec.data)))
    assert mc == ros, 'the mcap reader reads other messages than rosbags'
    streamed.sort(key=lambda r: r[1])                  # file order, stably by log time
    assert streamed == ros, 'the file read as a stream gives other messages'
    return ros


def metadata(path: Path) -> dict[str, Any]:
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    for key in ('relative_file_paths',):
        meta[key] = None
    for f in meta['files']:
        f['path'] = None
    return meta


def _js(stamp: int, names=('x_axis',), velocity=(0.001,), effort=(0.5,), position=()) -> bytes:
    return bags.joint_state(stamp, list(names), velocity=list(velocity), effort=list(effort),
                            position=list(position))


# --------------------------------------------------------------------------- CDR layout


@pytest.mark.parametrize('names', [[], ['x_axis'], ['a', 'x_axis'], ['y', 'zz', 'x_axis', 'éé']])
@pytest.mark.parametrize('npos', [0, 1, 3])
@pytest.mark.parametrize('nvel', [0, 1, 2, 4])
def test_joint_state_layout_finds_every_field_the_typestore_reads(names, npos, nvel) -> None:
    rng = np.random.default_rng(len(names) * 100 + npos * 10 + nvel)
    pos, vel, eff = rng.normal(size=npos), rng.normal(size=nvel), rng.normal(size=max(nvel - 1, 0))
    data = bags.joint_state(BASE + 123, names, position=pos, velocity=vel, effort=eff)
    lay = cdr.joint_state_layout(data)
    msg = bags.deserialize(data, bags.JOINT_STATE)
    assert lay.stamp_ns == bags.stamp_ns_of(msg) and lay.size == len(data)
    assert list(lay.names) == list(msg.name) and lay.frame_id == msg.header.frame_id
    for (off, n), ref in ((lay.position, msg.position), (lay.velocity, msg.velocity),
                          (lay.effort, msg.effort)):
        assert n == len(ref)
        assert np.frombuffer(data, '<f8', count=n, offset=off).tolist() == list(ref)
    var = lay.variable()
    assert var[4:12].all() and var.sum() == 8 + 8 * (npos + nvel + max(nvel - 1, 0))


@pytest.mark.parametrize('damage', ['truncated', 'trailing', 'big_endian', 'no_nul', 'bad_utf8',
                                    'huge_count', 'empty'])
def test_joint_state_layout_refuses_what_it_does_not_know(damage: str) -> None:
    good = _js(BASE)
    bad = {
        'truncated': good[:-3],
        'trailing': good + b'\x00' * 8,
        'big_endian': b'\x00\x00' + good[2:],
        'no_nul': good[:28] + b'x_axis!' + good[35:],
        'bad_utf8': good[:28] + b'\xff_axis\x00' + good[35:],
        'huge_count': good[:20] + struct.pack('<I', 10 ** 6) + good[24:],
        'empty': b'',
    }[damage]
    with pytest.raises(cdr.CdrError):
        cdr.joint_state_layout(bad)


def test_diagnostic_array_is_the_typestores_bytes() -> None:
    rng = np.random.default_rng(0)
    alphabet = list('abcxyz_019 é')

    def text() -> str:
        return ''.join(rng.choice(alphabet, size=int(rng.integers(0, 10))))
    for _ in range(500):
        statuses = [(int(rng.integers(0, 4)), text(), text(), text(),
                     {text(): text() for _ in range(int(rng.integers(0, 5)))})
                    for _ in range(int(rng.integers(0, 4)))]
        stamp = int(rng.integers(1, 2 ** 31)) * 1_000_000_000 + int(rng.integers(0, 10 ** 9))
        assert cdr.diagnostic_array(stamp, statuses) == bags.diagnostic_array(stamp, statuses)


# --------------------------------------------------------------------------- reading in bulk


def _dirty_payloads() -> list[bytes]:
    """Every kind of joint_states message the reader has to tell apart."""
    s = [BASE + k * T_NS for k in range(40)]
    good = _js(s[0])
    msgs = [_js(s[k], velocity=[0.001 * k], effort=[0.1 * k]) for k in range(12)]
    msgs += [
        _js(s[12], names=['other']),
        _js(s[13], velocity=[], effort=[1.0]),
        _js(s[14], velocity=[0.1], effort=[]),
        _js(s[15])[:10],                                            # truncated
        _js(s[16], names=['y', 'x_axis'], velocity=[9.0, 0.003], effort=[9.0, 1.5]),
        _js(s[17], velocity=[math.nan], effort=[1.0]),
        _js(s[18], velocity=[0.2], effort=[math.inf]),
        _js(s[19]) + b'\x00' * 8,                                   # trailing bytes
        good[:17] + b'\x07' + good[18:],                            # non-zero padding byte
        b'\x00\x00' + good[2:],                                     # big-endian header
        _js(s[20], position=[1.0, 2.0]),
        _js(s[21], names=['x_axis', 'x_axis'], velocity=[0.5, 0.6], effort=[0.7, 0.8]),
        bytes(_js(s[22])[:4]) + struct.pack('<iI', -5, 7) + _js(s[22])[12:],   # sec < 0
        _js(s[23], names=['é', 'x_axis'], velocity=[0.1, 0.2], effort=[0.3, 0.4]),
        b'',
        _js(s[24], names=[]),
    ]
    msgs += [_js(s[25 + k], velocity=[0.01 * k], effort=[-0.1 * k]) for k in range(15)]
    return msgs


def test_the_bulk_parser_reads_every_message_as_the_typestore_does() -> None:
    msgs = _dirty_payloads() * 3
    parser = cdr.JointStateParser('x_axis', bags._joint_fallback('x_axis'))
    lengths = np.array([len(m) for m in msgs], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    res = parser.parse(cdr.as_uint8(b''.join(msgs)), starts, lengths)
    for k, data in enumerate(msgs):
        try:
            r = bags.joint_sample(bags.deserialize(data, bags.JOINT_STATE), 'x_axis')
            reason = r.reason
        except Exception:  # noqa: BLE001
            reason = 'malformed'
        assert cdr.REASONS[res.reason[k]] == reason, (k, data)
        if reason is None:
            assert res.stamp_ns[k] == r.stamp_ns
            assert same_floats(res.u[k], r.u) and same_floats(res.velocity[k], r.velocity)
    assert parser.templated > len(msgs) // 2          # the common kinds went by template
    assert res.other_names[0][1] == ('other',)


def test_a_deferred_template_is_verified_and_a_disagreement_refuses_the_fast_path(
        tmp_path: Path, monkeypatch: Any) -> None:
    msgs = [_js(BASE + k * T_NS, velocity=[0.01 * k]) for k in range(20)]
    lengths = np.array([len(m) for m in msgs], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    buf = cdr.as_uint8(b''.join(msgs))
    honest = bags._joint_fallback('x_axis')

    def liar(data: bytes) -> Any:
        r = honest(data)
        return (r[0], r[1] + 1, *r[2:])                    # another stamp than the bytes'
    for fallback, ok in ((honest, True), (liar, False)):
        parser = cdr.JointStateParser('x_axis', fallback, defer=True)
        res = parser.parse(buf, starts, lengths)
        assert (res.reason == 0).all() and parser.templated == 20
        assert parser.verify() is ok and parser.verify()   # checked once
        now = cdr.JointStateParser('x_axis', fallback)     # not deferred: never used
        assert now.parse(buf, starts, lengths).stamp_ns.tolist() == [
            fallback(m)[1] for m in msgs] and now.templated == (20 if ok else 0)
    path = _bag(tmp_path / 'b', msgs)
    monkeypatch.setattr(cdr.JointStateParser, 'verify', lambda self: False)
    stream = bags.JointStream(path, bags.bag_info(path), '/joint_states')
    with pytest.raises(bags._FastReadUnsupported, match='disagrees'):
        list(stream.blocks())
    assert_reads_like_reference(path)                      # read again, through rosbags


def _bag(path: Path, payloads: list[bytes], logs: list[int] | None = None,
         topic: str = '/joint_states') -> Path:
    with bags.BagWriter(path) as w:
        w.add_topic(topic, bags.JOINT_STATE)
        w.add_topic('/truth/zone', bags.UINT8)
        for k, data in enumerate(payloads):
            log = logs[k] if logs is not None else BASE + k * T_NS
            w.write(topic, log, data)
            if k % 3 == 0:
                w.write('/truth/zone', log, bags.uint8(2))
    return path


def test_read_joint_states_reads_a_dirty_bag_as_the_reference(tmp_path: Path) -> None:
    msgs = _dirty_payloads() * 200                    # several chunks
    logs = [BASE + k * T_NS for k in range(len(msgs))]
    logs[50], logs[51] = logs[51], logs[50]           # out of log-time order in a chunk
    logs[300] = logs[299]                             # equal log times: file order
    js = assert_reads_like_reference(_bag(tmp_path / 'dirty', msgs, logs))
    assert js.malformed['malformed'] > 0 and len(js) > 0
    # every topic, merged in rosbags' order (ties in file order), and one topic alone
    for wanted in (None, ['/truth/zone']):
        fast = list(bags.iter_raw(tmp_path / 'dirty', wanted))
        assert fast == list(bags.iter_raw(tmp_path / 'dirty', wanted, fast=False)) and fast
    stream = bags.JointStream(tmp_path / 'dirty', bags.bag_info(tmp_path / 'dirty'),
                              '/joint_states')
    assert sum(len(b) for b in stream.blocks()) == len(js) and stream.used_fast


def _mcap_file(path: Path, payloads: list[bytes], logs: list[int], **writer_kw: Any) -> Path:
    """A .mcap file written by the mcap library itself (its own chunking, indexes, CRCs)."""
    from mcap.writer import Writer

    msgdef, _ = bags.typestore().generate_msgdef(bags.JOINT_STATE, ros_version=2)
    with open(path, 'wb') as f:
        w = Writer(f, **writer_kw)
        w.start(profile='ros2', library='test')
        sid = w.register_schema(bags.JOINT_STATE, 'ros2msg', msgdef.encode())
        cid = w.register_channel('/joint_states', 'cdr', sid)
        for seq, (log, data) in enumerate(zip(logs, payloads)):
            w.add_message(cid, log_time=log, data=data, publish_time=log, sequence=seq)
        w.finish()
    return path


@pytest.mark.parametrize('kind', ['zstd', 'lz4', 'none', 'overlapping', 'no_index',
                                  'not_chunked', 'small_chunks'])
def test_mcap_files_of_other_writers_read_as_the_reference(tmp_path: Path, kind: str) -> None:
    from mcap.writer import CompressionType, IndexType

    msgs = _dirty_payloads() * 40
    logs = [BASE + k * T_NS for k in range(len(msgs))]
    kw: dict[str, Any] = {'chunk_size': 8192}
    if kind == 'lz4':
        kw['compression'] = CompressionType.LZ4
    elif kind == 'none':
        kw['compression'] = CompressionType.NONE
    elif kind == 'overlapping':               # later chunks reach back in time
        half = len(logs) // 2
        logs = logs[:half] + [t - T_NS * half // 2 + 1 for t in logs[half:]]
    elif kind == 'no_index':
        kw['index_types'] = IndexType.NONE
    elif kind == 'not_chunked':
        kw['use_chunking'] = False
    elif kind == 'small_chunks':
        kw['chunk_size'] = 200
    path = _mcap_file(tmp_path / f'{kind}.mcap', msgs, logs, **kw)
    try:
        reference_read(path)
    except bags.BagError:
        pytest.skip('rosbags itself cannot read it')
    _, _, total = reference_read(path)
    if total == 0:                            # rosbags reads no message of it: nor do we
        with pytest.raises(bags.BagError, match='has no messages'):
            bags.read_joint_states(path)
        return
    assert_reads_like_reference(path)
    assert list(bags.iter_raw(path)) == list(bags.iter_raw(path, fast=False))
    stream = bags.JointStream(path, bags.bag_info(path), '/joint_states')
    try:
        list(stream.blocks())
        used = stream.used_fast
    except bags._FastReadUnsupported:
        used = False
    assert used == (kind in ('zstd', 'lz4', 'none', 'small_chunks')), kind


def _drop_last_index_entry(mcap: Path, chunk: int, topic: str = '/joint_states') -> int:
    """Damage the message index of ``chunk`` (its position in the summary) so that it
    leaves the topic's last message out; the chunk's file offset."""
    from mcap.reader import make_reader

    data = bytearray(mcap.read_bytes())
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    ci = summary.chunk_indexes[chunk]
    cid = next(c.id for c in summary.channels.values() if c.topic == topic)
    at = ci.message_index_offsets[cid]
    (nbytes,) = struct.unpack_from('<I', data, at + 11)
    # drop the last entry: shift the length, keep the record size (the entry stays as padding)
    struct.pack_into('<I', data, at + 11, nbytes - 16)
    mcap.write_bytes(bytes(data))
    return int(ci.chunk_start_offset)


def test_a_chunk_whose_index_leaves_a_message_out_is_read_by_walking_its_records(
        tmp_path: Path) -> None:
    """rosbags walks a chunk's records whatever its index says, so it reads the message
    the index leaves out: so must we, and we walk that chunk's records too."""
    path = _bag(tmp_path / 'b', [_js(BASE + k * T_NS, velocity=[0.01 * k]) for k in range(50)])
    mcap = next(path.glob('*.mcap'))
    offset = _drop_last_index_entry(mcap, 0)
    info = bags.bag_info(path)
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader, open(mcap, 'rb') as f:
        [storage] = bags._storages(reader)
        [chunk] = storage.chunks
        at = chunk.chunk_start_offset + 9 + 40 + len(chunk.compression)
        plain = bags._decompress(mcap.read_bytes()[at:at + chunk.compressed_size],
                                 chunk.compression, chunk.uncompressed_size)
        with pytest.raises(bags._IndexUnusable, match='missing from the index'):
            bags._indexed_records(f, chunk, plain, cdr.as_uint8(plain), chunk.uncompressed_size,
                                  bags._channel_ids(reader, storage, '/joint_states'))
    walked: list[int] = []
    assert sum(len(s) for _, s, _, _ in bags._mcap_payloads(path, '/joint_states',
                                                            walked=walked)) == 50
    assert walked == [offset]
    stream = bags.JointStream(path, info, '/joint_states')
    assert sum(len(b) for b in stream.blocks()) == 50 and stream.used_fast
    assert stream.walked == [offset]
    assert_reads_like_reference(path)
    assert list(bags.iter_raw(path)) == list(bags.iter_raw(path, fast=False))


def test_a_damaged_index_half_way_through_is_walked_and_estimated_as_the_reference(
        tmp_path: Path) -> None:
    N = 3000
    mcap = _mcap_file(tmp_path / 'b.mcap', [
        _js(BASE + k * T_NS, velocity=[1e-4 * k], effort=[0.01 * k]) for k in range(N)],
        [BASE + k * T_NS for k in range(N)], chunk_size=60_000)
    offset = _drop_last_index_entry(mcap, 2)
    stream = bags.JointStream(mcap, bags.bag_info(mcap), '/joint_states')
    assert sum(len(b) for b in stream.blocks()) == N
    assert stream.used_fast and stream.walked == [offset]
    assert len(assert_reads_like_reference(mcap)) == N
    _estimate_both(mcap, tmp_path, 'walked', filters=['mkf'])


def _narrow_chunk_range(mcap: Path, chunk: int) -> int:
    """Damage the summary's index entry of ``chunk`` so that its time range ends one
    nanosecond before its last message; the chunk's file offset."""
    from mcap.reader import make_reader

    data = bytearray(mcap.read_bytes())
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    ci = summary.chunk_indexes[chunk]
    [pos] = [p for p, op, _ in records(data)           # the chunk index record of that chunk
             if op == 0x08 and struct.unpack_from('<Q', data, p + 25)[0] == ci.chunk_start_offset]
    struct.pack_into('<Q', data, pos + 17, ci.message_end_time - 1)
    mcap.write_bytes(bytes(data))
    return int(ci.chunk_start_offset)


def test_a_message_outside_its_chunks_range_refuses_the_bag_when_that_chunk_is_read(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """rosbags leaves out a message whose log time lies outside its chunk's range (damage:
    an intact chunk's range is its messages' earliest and latest), so the topic reads
    short of its count: refused when that chunk is read, not after the whole bag has been
    estimated; the rosbags path refuses it too, on the count."""
    N = 3000
    mcap = _mcap_file(tmp_path / 'b.mcap', [
        _js(BASE + k * T_NS, velocity=[1e-4 * k], effort=[0.01 * k]) for k in range(N)],
        [BASE + k * T_NS for k in range(N)], chunk_size=60_000)
    offset = _narrow_chunk_range(mcap, 2)
    want = (rf'b\.mcap: 1 of the \d+ messages on /joint_states in the chunk at byte {offset} '
            r"have log times outside the chunk's own range: the bag is damaged")
    given = 0
    stream = bags.JointStream(mcap, bags.bag_info(mcap), '/joint_states')
    with pytest.raises(bags.BagError, match=want):
        for _ in stream.blocks():
            given += 1
    assert given == 2                     # the two chunks before it
    with pytest.raises(bags.BagError, match=want):
        list(bags.iter_raw(mcap))
    with pytest.raises(bags.BagError, match=f'messages read: {N - 1} of the {N} listed'):
        list(bags.iter_raw(mcap, fast=False))
    capsys.readouterr()
    assert cli.main(['estimate', str(mcap), '--out', str(tmp_path / 'est'), '--quiet']) == 2
    [line] = [x for x in capsys.readouterr().err.splitlines() if x.startswith('ERROR')]
    assert re.search(want, line) and 'Traceback' not in line
    assert not (tmp_path / 'est').exists()


def test_a_refusal_half_way_through_reads_and_estimates_the_bag_again_through_rosbags(
        tmp_path: Path, monkeypatch: Any) -> None:
    """The fast reader gives up after two chunks (a payload template the typestore reads
    otherwise, here made so): the reading starts again through rosbags, with the same
    samples and estimates as the reference."""
    N = 3000
    mcap = _mcap_file(tmp_path / 'b.mcap', [
        _js(BASE + k * T_NS, velocity=[1e-4 * k], effort=[0.01 * k]) for k in range(N)],
        [BASE + k * T_NS for k in range(N)], chunk_size=60_000)
    real = cdr.JointStateParser.verify

    def verify(self: cdr.JointStateParser) -> bool:    # each parser's third check fails
        self.checks = getattr(self, 'checks', 0) + 1
        return bool(real(self)) and self.checks != 3
    monkeypatch.setattr(cdr.JointStateParser, 'verify', verify)
    given = 0
    stream = bags.JointStream(mcap, bags.bag_info(mcap), '/joint_states')
    with pytest.raises(bags._FastReadUnsupported, match='disagrees'):
        for _ in stream.blocks():
            given += 1
    assert given == 3
    assert len(assert_reads_like_reference(mcap)) == N
    _estimate_both(mcap, tmp_path, 'again', filters=['mkf'])


# --------------------------------------------------------------------------- whole-sequence pipeline


def _dirty_samples(N: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = BASE + T_NS * np.arange(N)
    u = rng.normal(size=N)
    v = rng.normal(scale=0.01, size=N)
    for k in rng.choice(np.arange(20, N - 20), size=N // 150, replace=False):
        kind = int(rng.integers(0, 9))
        if kind == 0:
            stamps[k] = stamps[k - 1]                     # duplicate
        elif kind == 1:
            stamps[k] = stamps[k - 5]                     # old
        elif kind == 2:
            stamps[k:] += T_NS * int(rng.integers(1, 5))  # a gap
        elif kind == 3:
            stamps[k:] += T_NS * 2000                     # a silence: reset
        elif kind == 4:
            u[k] = np.nan
        elif kind == 5:
            v[k] = np.inf
        elif kind == 6:
            v[k], v[k + 1] = 1.7e305, -1.7e305            # absurd: bad_velocity by default;
            #                                               let through, overflow: unhealthy
        elif kind == 7:
            stamps[k] = stamps[k - 1] + T_NS // 2 + 1     # early but later
        else:
            stamps[k] = 0                                 # zero stamp
    return stamps, u, v


def _per_sample(pipe: EstimationPipeline, stamps: np.ndarray, u: np.ndarray, v: np.ndarray,
                snaps: set[int]) -> tuple[list[tuple[int, Any]], list[Any]]:
    outs, taken = [], []
    for k, (s, uu, vv) in enumerate(zip(stamps.tolist(), u.tolist(), v.tolist())):
        o = pipe.process(s, uu, vv)
        if o is not None:
            outs.append((k, o))
        if k in snaps:
            taken.append(pipe.counters())
    return outs, taken


def _compare_pipelines(filter_: str, stamps: np.ndarray, u: np.ndarray, v: np.ndarray,
                       block: int) -> EstimationPipeline:
    model = load_model('xaxis')
    # velocities up to 1e308 m/s let through, so that the overflow makes the filter unhealthy
    # (the default max_abs_velocity, 1e6, refuses them before: bad_velocity)
    cfg = PipelineConfig(filter=filter_, filter_config=FilterConfig(Q=1e-4, R=1e-3),
                         max_abs_velocity=1e308)
    a, b = EstimationPipeline(model, cfg), EstimationPipeline(model, cfg)
    N = stamps.size
    snaps = set(range(37, N, 50))
    outs, taken = _per_sample(a, stamps, u, v, snaps)
    got = []
    got_snaps = []
    for i in range(0, N, block):
        sl = slice(i, i + block)
        bt = b.process_many(stamps[sl], u[sl], v[sl], snapshots=[s - i for s in snaps
                                                                 if i <= s < i + block])
        got.append((bt.index + i, bt))
        got_snaps += bt.snapshots
    idx = np.concatenate([ix for ix, _ in got])
    assert idx.tolist() == [k for k, _ in outs]

    def cat(f: str) -> np.ndarray:
        return np.concatenate([getattr(bt, f) for _, bt in got])
    for field, get in (('x', lambda r: r.x), ('P', lambda r: r.P), ('v', lambda r: r.v),
                       ('innovation', lambda r: r.innovation),
                       ('innovation_var', lambda r: r.innovation_var)):
        exp = np.array([get(o.result) for _, o in outs])
        # identical arithmetic: equal bit for bit (well within the 1e-12 asked)
        assert same_floats(cat(field), exp), field
    if outs and outs[0][1].probabilities is not None:      # imm: what ~/zone_probabilities gets
        assert same_floats(cat('probabilities'), np.array([o.probabilities for _, o in outs]))
    assert cat('zone').tolist() == [o.result.zone for _, o in outs]
    assert cat('updated').tolist() == [o.result.updated for _, o in outs]
    assert [BATCH_REJECTED[r] for r in cat('rejected')] == [o.rejected for _, o in outs]
    assert got_snaps == taken
    assert b.counters() == a.counters()
    assert (b.last_stamp_ns, b.last_u) == (a.last_stamp_ns, a.last_u)
    est_a, est_b = a.estimator, b.estimator
    if hasattr(est_a, 'P'):
        assert same_floats(est_a.x, est_b.x) and same_floats(est_a.P, est_b.P)
        assert (est_a.o_prev, est_a.v_prev, est_a.k) == (est_b.o_prev, est_b.v_prev, est_b.k)
    if hasattr(est_a, 'comps'):                              # imm: the mixture it goes on from
        assert est_a.k == est_b.k and len(est_a.comps) == len(est_b.comps)
        for (la, ma, Pa), (lb, mb, Pb) in zip(est_a.comps, est_b.comps):
            assert la == lb and same_floats(ma, mb) and same_floats(Pa, Pb)
    return a


@pytest.mark.parametrize('filter_', ['mkf', 'mkf_paper', 'kf', 'mkf_aug', 'imm'])
@pytest.mark.parametrize('dirty', [False, True])
def test_process_many_is_process_per_sample(filter_: str, dirty: bool) -> None:
    N = 3000
    stamps, u, v = _dirty_samples(N, seed=7)
    if not dirty:
        stamps, u, v = BASE + T_NS * np.arange(N), np.sin(np.arange(N) * 0.05), np.cos(
            np.arange(N) * 0.03) * 0.01
    with np.errstate(all='ignore'):
        pipe = _compare_pipelines(filter_, stamps, u, v, block=700)
    if dirty and filter_ != 'mkf_paper':
        assert pipe.resets >= 2 and pipe.gaps >= 2 and pipe.rejected['unhealthy'] >= 1
        assert {'duplicate_stamp', 'old_stamp', 'bad_voltage', 'bad_velocity'} <= set(pipe.rejected)


def test_process_many_with_the_compiled_loop_is_process_per_sample() -> None:
    if not fast.have_numba():
        pytest.skip('numba not installed')
    stamps, u, v = _dirty_samples(30_000, seed=11)
    with np.errstate(all='ignore'):
        _compare_pipelines('mkf', stamps, u, v, block=25_000)   # ≥ NUMBA_MIN_SAMPLES per run


# --------------------------------------------------------------------------- estimate bags


def _joint_bag(path: Path, stamps: np.ndarray, u: np.ndarray, v: np.ndarray,
               logs: np.ndarray | None = None, truth: bool = False) -> Path:
    """A joint_states bag written in bulk (the estimate path's own writer)."""
    tpl = cdr.PayloadTemplate(_js(0, velocity=[0.0], effort=[0.0]), {})
    lay = cdr.joint_state_layout(tpl.data)
    tpl = cdr.PayloadTemplate(tpl.data, {'sec': (4, '<i4', 1), 'nanosec': (8, '<u4', 1),
                                         'vel': (lay.velocity[0], '<f8', 1),
                                         'eff': (lay.effort[0], '<f8', 1)})
    logs = stamps if logs is None else logs
    with bags.BagWriter(path, bulk=True) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        rows = cdr.RecordRows([(w._conns['/joint_states'].id, tpl)])
        chunk = 4000                  # ≈ 0.4 MB: chunks like a recorded bag's
        for a in range(0, stamps.size, chunk):
            sl = slice(a, a + chunk)
            r = rows.empty(stamps[sl].size)
            rows.set_log_time(r, logs[sl])
            rows.set_stamp(r, 0, stamps[sl])
            rows.field(r, 0, 'vel')[:, 0] = v[sl]
            rows.field(r, 0, 'eff')[:, 0] = u[sl]
            w.write_chunk(r.tobytes(), {'/joint_states': (
                np.asarray(logs[sl], dtype=np.int64),
                np.arange(r.shape[0], dtype=np.int64) * rows.width)})
    return path


def test_the_bulk_joint_states_writer_writes_what_the_serialiser_does(tmp_path: Path) -> None:
    stamps, u, v = _dirty_samples(500, seed=3)
    path = _joint_bag(tmp_path / 'j', np.abs(stamps) + 1, u, v, logs=BASE + T_NS * np.arange(500))
    msgs = all_messages(path)
    assert [d for _, _, d in msgs] == [_js(int(s), velocity=[float(b)], effort=[float(a)])
                                       for s, a, b in zip(np.abs(stamps) + 1, u, v)]
    assert metadata(path)['message_count'] == 500


def _estimate_both(src: Path, tmp_path: Path, name: str, **kw: Any) -> tuple[Any, Any]:
    """The bulk estimate (serial and with the forked pipelines) and the per-message one:
    every output message the same, metadata and counters too."""
    model = kw.pop('model', None) or load_model('xaxis')
    ref = bags.estimate_bag(src, tmp_path / f'{name}_ref', model=model, bulk=False, **kw)
    want = all_messages(tmp_path / f'{name}_ref')
    for parallel in (False, True):
        out = tmp_path / f'{name}_{parallel}'
        got = bags.estimate_bag(src, out, model=model, parallel=parallel, **kw)
        msgs = all_messages(out)
        assert len(msgs) == len(want)
        for k, (m, w) in enumerate(zip(msgs, want)):
            assert m == w, (k, m[:2], w[:2])
        assert metadata(out) == metadata(tmp_path / f'{name}_ref')
        assert got.counts == ref.counts
        for ns, pipe in ref.pipelines.items():
            assert got.pipelines[ns].counters() == pipe.counters()
        assert len(got.joint) == len(ref.joint) and got.joint.malformed == ref.joint.malformed
        assert got.joint.messages == ref.joint.messages
    return got, ref


def test_estimate_writes_the_reference_messages_for_an_experiment(tmp_path: Path) -> None:
    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=2500)
    got, _ = _estimate_both(src, tmp_path, 'exp', filters=['mkf'])
    assert got.counts['/estimator/state'] == 2500 and got.counts['/diagnostics'] == 50


def test_a_large_input_is_estimated_a_chunk_at_a_time_with_the_same_messages(
        tmp_path: Path, monkeypatch: Any) -> None:
    """Bags from LEAN_INPUT_BYTES on go a whole input chunk per block, each output chunk
    joined and compressed in one call on the writer's worker thread (smaller ones are
    compressed as the blocks come, in the caller's thread): the very messages of the
    reference; every output chunk states its size (one-shot and streamed frames alike)."""
    import threading

    import zstandard
    from mcap.reader import make_reader

    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=7000)
    # where each output chunk is written: the caller's thread for a lean input (no worker
    # thread, no malloc arena of its own), the worker thread for a large one
    writers: dict[str, set[str]] = {'lean': set(), 'whole': set()}
    mode = 'lean'
    emit = bags._BulkMcap._emit

    def spy(self: Any, *args: Any) -> None:
        writers[mode].add(threading.current_thread().name)
        emit(self, *args)
    monkeypatch.setattr(bags._BulkMcap, '_emit', spy)
    assert bags._lean(src)
    lean = tmp_path / 'lean'
    bags.estimate_bag(src, lean, model=load_model('xaxis'), filters=['mkf', 'kf'])
    mode = 'whole'
    monkeypatch.setattr(bags, 'LEAN_INPUT_BYTES', 0)
    assert not bags._lean(src)
    _estimate_both(src, tmp_path, 'whole', filters=['mkf', 'kf'])
    assert writers['lean'] == {threading.main_thread().name}
    assert writers['whole'] and all(n.startswith('mcap-chunks') for n in writers['whole'])
    assert all_messages(lean) == all_messages(tmp_path / 'whole_False')
    for out in (lean, tmp_path / 'whole_False'):
        mcap = next(out.glob('*.mcap'))
        data = mcap.read_bytes()
        with open(mcap, 'rb') as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        assert len(chunks) > 2
        for c in chunks:
            at = c.chunk_start_offset + 9 + 40 + len(c.compression)
            assert zstandard.frame_content_size(data[at:at + c.compressed_size]) == \
                c.uncompressed_size


@pytest.mark.parametrize('lean', [True, False])
def test_no_earlier_block_is_held_while_the_next_chunk_is_read(tmp_path: Path, monkeypatch: Any,
                                                               lean: bool) -> None:
    """``sandwich estimate`` holds one block of samples: when a chunk is read (decompressed),
    no array of an earlier block is alive (JointStream, the lean path's sub-blocks, the
    feeding loop), lean (sub-blocks of FEED_ROWS) or a chunk per block."""
    import weakref

    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=16000)
    if not lean:
        monkeypatch.setattr(bags, 'LEAN_INPUT_BYTES', 0)
    assert bags._lean(src) is lean
    alive: list[weakref.ref[np.ndarray]] = []
    held: list[int] = []                  # per chunk read: earlier blocks' arrays alive
    parse = bags.JointStream._parse
    payloads = bags._mcap_payloads

    def spy_parse(self: Any, *args: Any) -> bags.JointBlock:
        blk = parse(self, *args)
        alive.extend(weakref.ref(f) for f in blk)
        return blk

    def spy_payloads(*args: Any, **kw: Any) -> Any:
        for item in payloads(*args, **kw):
            held.append(sum(r() is not None for r in alive))
            yield item
            item = None
    monkeypatch.setattr(bags.JointStream, '_parse', spy_parse)
    monkeypatch.setattr(bags, '_mcap_payloads', spy_payloads)
    bags.estimate_bag(src, tmp_path / 'out', model=load_model('xaxis'), filters=['mkf'],
                      parallel=False)
    assert len(held) > 2                  # several input chunks
    assert held == [0] * len(held)


def test_estimate_writes_the_reference_messages_for_dirty_input(tmp_path: Path) -> None:
    stamps, u, v = _dirty_samples(2500, seed=5)
    src = _joint_bag(tmp_path / 'dirty', stamps, u, v, logs=BASE + T_NS * np.arange(2500))
    with np.errstate(all='ignore'):
        _, ref = _estimate_both(src, tmp_path, 'dirty',
                                  filters=['mkf_paper', 'mkf', 'kf', 'mkf_aug'],
                                  diagnostics_period=0.7)
    pipe = ref.pipelines['mkf']
    # the absurd velocities are refused as bad (the unhealthy path: test_process_many_…)
    assert pipe.resets >= 1 and pipe.rejected['zero_stamp'] and pipe.rejected['bad_velocity'] >= 4
    assert 'unhealthy' not in pipe.rejected


def test_estimate_with_numbas_loop_writes_the_reference_messages(tmp_path: Path,
                                                                 monkeypatch: Any) -> None:
    if not fast.have_numba():
        pytest.skip('numba not installed')
    monkeypatch.setattr(bags, 'NUMBA_BAG_STEPS', 0)    # numba's loop however short the bag
    monkeypatch.setattr(fast, 'NUMBA_MIN_SAMPLES', 100)
    stamps, u, v = _dirty_samples(3000, seed=8)
    src = _joint_bag(tmp_path / 'dirty', stamps, u, v, logs=BASE + T_NS * np.arange(3000))
    with np.errstate(all='ignore'):
        _estimate_both(src, tmp_path, 'numba', filters=['mkf', 'kf'])


def test_estimate_of_a_dirty_bag_through_rosbags_and_without_diagnostics(tmp_path: Path) -> None:
    msgs = _dirty_payloads() * 30
    src = _bag(tmp_path / 'dirty', msgs)
    _estimate_both(src, tmp_path, 'd0', filters=['mkf'], diagnostics_period=0.0)
    mcap = _mcap_file(tmp_path / 'over.mcap', msgs,
                      [BASE + (k % 400) * T_NS for k in range(len(msgs))], chunk_size=4096)
    _estimate_both(mcap, tmp_path, 'over', filters=['kf', 'mkf'])   # overlapping: via rosbags


def test_estimate_errors_leave_nothing(tmp_path: Path) -> None:
    src = _bag(tmp_path / 'bad', [_js(BASE + k * T_NS, names=['y']) for k in range(30)])
    for bulk in (True, False):
        with pytest.raises(bags.BagError, match="no /joint_states message has joint 'x_axis'"):
            bags.estimate_bag(src, tmp_path / 'out', model=load_model('xaxis'), bulk=bulk)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bad']


def test_output_chunks_are_about_a_mebibyte_and_metadata_counts_every_message(tmp_path: Path
                                                                             ) -> None:
    from mcap.reader import make_reader

    N = 30_000
    src = _joint_bag(tmp_path / 'long', BASE + T_NS * np.arange(N), np.sin(np.arange(N) * 0.01),
                     0.001 * np.cos(np.arange(N) * 0.02))
    out = tmp_path / 'est'
    summary = bags.estimate_bag(src, out, model=load_model('xaxis'), filters=['mkf', 'kf'])
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert counts == summary.counts and sum(counts.values()) == meta['message_count'] == 10 * N + N // 50
    assert meta['starting_time']['nanoseconds_since_epoch'] == BASE
    assert meta['duration']['nanoseconds'] == (N - 1) * T_NS
    with open(next(out.glob('*.mcap')), 'rb') as f:
        s = make_reader(f).get_summary()
    sizes = [c.uncompressed_size for c in s.chunk_indexes]
    # rows up to CHUNK_BYTES, plus the /diagnostics records among them
    assert max(sizes) <= 1.02 * bags.CHUNK_BYTES and {c.compression for c in s.chunk_indexes} == {'zstd'}
    assert s.statistics.message_count == meta['message_count']


_RSS = (
    'import resource, sys\n'
    'from pathlib import Path\n'
    'from sandwich_estimator import bags\n'
    'from sandwich_estimator.model import load_model\n'
    'bags.estimate_bag(Path(sys.argv[1]), Path(sys.argv[2]), model=load_model("xaxis"),\n'
    '                  parallel=sys.argv[3] == "1", overwrite=True)\n'
    'me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n'
    'kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n'
    'print(me, kids)\n')


def _peak_rss_kb(src: Path, out: Path, parallel: bool) -> tuple[int, int]:
    """Peak RSS (kB) of ``estimate_bag`` in a fresh process, and of its pipeline process."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, '-c', _RSS, str(src), str(out), str(int(parallel))],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    me, kids = proc.stdout.split()
    return int(me), int(kids)


def test_estimate_memory_does_not_grow_with_the_bag(tmp_path: Path) -> None:
    def bag(name: str, N: int) -> Path:
        k = np.arange(N)
        return _joint_bag(tmp_path / name, BASE + T_NS * k, np.sin(k * 0.01), 0.001 * np.cos(k * 0.02))
    short, long_ = bag('short', 30_000), bag('long', 240_000)
    for parallel in (False, True):
        s_me, s_kid = _peak_rss_kb(short, tmp_path / 'o1', parallel)
        l_me, l_kid = _peak_rss_kb(long_, tmp_path / 'o2', parallel)
        print(f'peak RSS (parallel={parallel}): {s_me / 1024:.0f} MB / child {s_kid / 1024:.0f} MB'
              f' (30 k samples), {l_me / 1024:.0f} MB / child {l_kid / 1024:.0f} MB (240 k)')
        # 8× the samples: the same working set (a block, a few chunks), not 8× of anything
        assert l_me < s_me + 6 * 1024, (s_me, l_me)
        if parallel:
            assert l_kid < s_kid + 6 * 1024, (s_kid, l_kid)


def test_estimate_runs_the_pipelines_in_a_process_for_long_bags_only(tmp_path: Path,
                                                                    monkeypatch: Any) -> None:
    started = []
    original = bags._PipelineRunner.__init__

    def spy(self: Any, pipes: Any, parallel: bool, ahead: int = 3, **kw: Any) -> None:
        started.append(parallel)
        original(self, pipes, parallel, ahead, **kw)
    monkeypatch.setattr(bags._PipelineRunner, '__init__', spy)
    monkeypatch.setattr(bags, 'PARALLEL_MIN_SAMPLES', 1000)
    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['paper_sim'], samples=1200)
    model = bags.bag_info(src).model()
    # the mkf in the C loop stays in this process; without the C loop, and for a filter
    # without it, a long bag forks
    monkeypatch.setenv('SANDWICH_NO_CC', '1')
    bags.estimate_bag(src, tmp_path / 'o', model=model)
    monkeypatch.delenv('SANDWICH_NO_CC')
    bags.estimate_bag(src, tmp_path / 'o1', model=model, filters=['mkf', 'mkf_aug'])
    bags.estimate_bag(src, tmp_path / 'o3', model=model)
    bags.write_experiment(src, bags.SCENARIOS['paper_sim'], samples=900)
    bags.estimate_bag(src, tmp_path / 'o2', model=bags.bag_info(src).model(),
                      filters=['mkf', 'mkf_aug'])
    linux2 = bags._parallel_default(1200)               # Linux, two CPUs, no other thread
    assert started == [linux2, linux2, linux2 and not cloop.loop(), False]
    assert bags._compiled_in_c(model, ['mkf', 'kf']) == (cloop.loop() is not None)
    assert not bags._compiled_in_c(model, ['mkf', 'mkf_aug'])


def test_bulk_writer_takes_single_messages_too(tmp_path: Path) -> None:
    def write(path: Path, bulk: bool) -> None:
        with bags.BagWriter(path, bulk=bulk, custom_data={'k': 'v'}) as w:
            w.add_topic('/joint_states', bags.JOINT_STATE)
            w.add_topic('/truth/zone', bags.UINT8)
            for k in range(3000):
                w.write('/joint_states', BASE + k * T_NS, _js(BASE + k * T_NS))
                if k % 2 == 0:
                    w.write('/truth/zone', BASE + k * T_NS, bags.uint8(2))

    path, ref = tmp_path / 'b', tmp_path / 'r'
    write(path, bulk=True)
    write(ref, bulk=False)
    assert all_messages(path) == all_messages(ref)
    assert metadata(path) == metadata(ref)


def test_estimate_of_a_looped_bag_restarts_as_the_node_does(tmp_path: Path) -> None:
    """A record played three times (its stamps going back 2.4 s each time): the bulk and
    per-message paths restart the filter on each loop (the pipeline's rule, the live
    node's too), and every loop's estimates equal the first's."""
    N, plays = 120, 3
    stamps = np.tile(BASE + T_NS * np.arange(N, dtype=np.int64), plays)
    u = np.tile(np.sin(0.3 * np.arange(N)), plays)
    v = np.tile(0.01 * np.cos(0.2 * np.arange(N)), plays)
    src = _joint_bag(tmp_path / 'looped', stamps, u, v, logs=BASE + T_NS * np.arange(N * plays))
    got, ref = _estimate_both(src, tmp_path, 'looped', filters=['mkf', 'imm'])
    for pipe in (*got.pipelines.values(), *ref.pipelines.values()):
        assert pipe.restarts == plays - 1 and not pipe.rejected
    est = bags.read_estimates(tmp_path / 'looped_False')
    for ns in ('mkf', 'imm'):
        s = est[ns]
        assert len(s) == N * plays
        by_stamp: dict[int, list[np.ndarray]] = {}
        for stamp, x in zip(s.stamp_ns.tolist(), s.x):
            by_stamp.setdefault(stamp, []).append(x)
        assert len(by_stamp) == N and all(len(xs) == plays for xs in by_stamp.values())
        assert max(float(np.max(np.abs(xs[j] - xs[0])))
                   for xs in by_stamp.values() for j in range(1, plays)) == 0.0
