"""bags.py: messages, reading with reasons, atomic MCAP writing, offline estimation, metrics.

No rclpy here: the bag layer and the offline path must work without ROS.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import yaml

from sandwich_estimator import bags, topics
from sandwich_estimator.errors import BagError
from sandwich_estimator.filters import FilterConfig
from sandwich_estimator.model import load_model
from sandwich_estimator.pipeline import EstimationPipeline, PipelineConfig

T_NS = 20_000_000
BASE = bags.BASE_STAMP_NS


def _experiment(tmp_path: Path, samples: int = 300, name: str = 'xaxis_square_sine') -> Path:
    path = tmp_path / f'{name}_{samples}'
    bags.write_experiment(path, bags.SCENARIOS[name], samples=samples)
    return path


def _js(stamp: int, names=('x_axis',), velocity=(0.001,), effort=(0.5,)) -> bytes:
    return bags.joint_state(stamp, list(names), velocity=list(velocity), effort=list(effort))


# --------------------------------------------------------------------------- messages


def _fake(names, velocity, effort, sec=1, nanosec=5):
    return SimpleNamespace(name=names, velocity=velocity, effort=effort,
                           header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec)))


@pytest.mark.parametrize(('msg', 'reason'), [
    (_fake(['x_axis'], [0.1], [2.0]), None),
    (_fake(['y', 'x_axis'], [0.0, 0.1], [0.0, 2.0]), None),
    (_fake(['y'], [0.1], [2.0]), 'other_joint'),
    (_fake([], [0.1], [2.0]), 'other_joint'),
    (_fake(['y', 'x_axis'], [0.1], [1.0, 2.0]), 'no_velocity'),
    (_fake(['x_axis'], [], []), 'no_velocity'),
    (_fake(['x_axis'], [0.1], []), 'no_effort'),
    (_fake(['x_axis'], [0.1], [2.0], sec='bad'), 'malformed'),
    (SimpleNamespace(name=None), 'malformed'),
])
def test_joint_sample_picks_the_joint_by_name_or_gives_the_reason(msg, reason) -> None:
    r = bags.joint_sample(msg, 'x_axis')
    assert r.reason == reason
    if reason is None:
        assert (r.stamp_ns, r.u, r.velocity) == (1_000_000_005, 2.0, 0.1)


def test_joint_sample_passes_non_finite_values_on_to_the_pipeline() -> None:
    r = bags.joint_sample(_fake(['x_axis'], [math.nan], [math.inf]), 'x_axis')
    assert r.reason is None and math.isnan(r.velocity) and math.isinf(r.u)


def test_joint_sample_agrees_with_the_live_nodes_parser() -> None:
    conv = pytest.importorskip('sandwich_estimator.ros.conversions')
    cases = [_fake(['x_axis'], [0.1], [2.0]), _fake(['y'], [0.1], [2.0]),
             _fake(['x_axis'], [], [2.0]), _fake(['x_axis'], [0.1], []),
             _fake(['x_axis'], [], []), _fake(['a', 'x_axis'], [0.3, 0.4], [1.0, 2.0])]
    for msg in cases:
        live = conv.parse_joint_state(msg, 'x_axis')
        off = bags.joint_sample(msg, 'x_axis')
        if isinstance(live, str):
            assert off.reason == live
        else:
            assert off.reason is None
            assert (off.stamp_ns, off.u, off.velocity) == tuple(live)


def test_messages_round_trip_through_cdr() -> None:
    data = bags.joint_state(BASE + 7, ['a', 'b'], position=[1.5, -2.0])
    msg = bags.deserialize(data, bags.JOINT_STATE)
    assert bags.stamp_ns_of(msg) == BASE + 7
    assert list(msg.name) == ['a', 'b'] and msg.position.tolist() == [1.5, -2.0]
    P = np.arange(16.0).reshape(4, 4)
    cov = bags.deserialize(bags.covariance_array(P), bags.FLOAT64_ARRAY)
    assert [(d.label, d.size, d.stride) for d in cov.layout.dim] == [('rows', 4, 16), ('cols', 4, 4)]
    assert np.array_equal(np.asarray(cov.data).reshape(4, 4), P)
    assert bags.deserialize(bags.uint8(3), bags.UINT8).data == 3
    assert bags.deserialize(bags.float64(0.25), bags.FLOAT64).data == 0.25



@pytest.mark.parametrize('msgtype', [bags.JOINT_STATE, bags.UINT8, bags.FLOAT64, bags.FLOAT64_ARRAY,
                                     bags.DIAGNOSTIC_ARRAY, bags.CLOCK])
def test_message_store_is_jazzys_for_the_types_written(msgtype: str) -> None:
    own, jazzy = bags.message_store(), bags.typestore()
    assert bags.store_for(msgtype) is own
    # the type and everything in it: definitions, schema text, type hash
    for name in own.fielddefs:
        assert own.fielddefs[name] == jazzy.fielddefs[name], name
    assert own.generate_msgdef(msgtype, ros_version=2) == jazzy.generate_msgdef(msgtype, ros_version=2)
    assert own.hash_rihs01(msgtype) == jazzy.hash_rihs01(msgtype)
    # the bytes of a message of every type, serialised by Jazzy's store
    samples = {bags.JOINT_STATE: bags.joint_state(BASE + 9, ['a'], position=[0.5], effort=[1.0]),
               bags.UINT8: bags.uint8(2), bags.FLOAT64: bags.float64(-0.75),
               bags.FLOAT64_ARRAY: bags.covariance_array(np.arange(4.0).reshape(2, 2)),
               bags.DIAGNOSTIC_ARRAY: bags.diagnostic_array(BASE + 3, [(1, 'n', 'm', 'h', {'k': 'v'})]),
               bags.CLOCK: bags.clock(BASE + 11)}
    data = samples[msgtype]
    assert bytes(jazzy.serialize_cdr(jazzy.deserialize_cdr(data, msgtype), msgtype)) == data
    assert bags.store_for('geometry_msgs/msg/Twist') is jazzy

# --------------------------------------------------------------------------- writing


def test_bag_writer_writes_jazzy_metadata_and_an_mcap_file_both_readers_read(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path = tmp_path / 'b'
    with bags.BagWriter(path, custom_data={'k': 'v'}) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        w.add_topic('/truth/zone', bags.UINT8)
        for k in range(250):
            w.write('/joint_states', BASE + k * T_NS, _js(BASE + k * T_NS))
            if k % 2 == 0:
                w.write('/truth/zone', BASE + k * T_NS, bags.uint8(2))
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['relative_file_paths'] == ['b.mcap'] and (path / 'b.mcap').is_file()
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert counts == {'/joint_states': 250, '/truth/zone': 125}
    assert meta['message_count'] == 375 and meta['files'][0]['message_count'] == 375
    assert meta['custom_data'] == {'k': 'v'}
    assert meta['starting_time']['nanoseconds_since_epoch'] == BASE
    assert meta['duration']['nanoseconds'] == 249 * T_NS
    for t in meta['topics_with_message_count']:
        assert t['topic_metadata']['type_description_hash'].startswith('RIHS01_')
    # the mcap reader: same messages, zstd chunks, the ros2 profile
    with open(path / 'b.mcap', 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
        mcap_msgs = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]
    ros_msgs = [(t, log, data) for t, _, log, data in bags.iter_raw(path)]
    assert sorted(mcap_msgs) == sorted(ros_msgs) and len(ros_msgs) == 375
    assert list(tmp_path.iterdir()) == [path]     # no temporary directory left


def test_bag_writer_leaves_nothing_on_error_and_never_replaces_other_directories(tmp_path: Path) -> None:
    path = tmp_path / 'out'
    with pytest.raises(ZeroDivisionError), bags.BagWriter(path) as w:
        w.add_topic('/x', bags.UINT8)
        w.write('/x', BASE, bags.uint8(1))
        _ = 1 / 0
    assert list(tmp_path.iterdir()) == []
    with bags.BagWriter(path) as w:
        w.add_topic('/x', bags.UINT8)
        w.write('/x', BASE, bags.uint8(1))
    with pytest.raises(BagError, match=f'{path}: already exists'):
        bags.BagWriter(path).open()
    with bags.BagWriter(path, overwrite=True) as w:            # replacing a bag is allowed
        w.add_topic('/y', bags.UINT8)
        w.write('/y', BASE, bags.uint8(2))
    assert set(bags.bag_info(path).topics) == {'/y'}
    other = tmp_path / 'home'
    other.mkdir()
    (other / 'precious.txt').write_text('keep')
    with pytest.raises(BagError, match='not a bag directory; not replacing it'):
        bags.BagWriter(other, overwrite=True).open()
    assert (other / 'precious.txt').read_text() == 'keep'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['home', 'out']


# --------------------------------------------------------------------------- reading


def test_read_joint_states_counts_malformed_messages_by_reason(tmp_path: Path) -> None:
    path = tmp_path / 'js'
    with bags.BagWriter(path) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        stamps = [BASE + k * T_NS for k in range(8)]
        msgs = [
            _js(stamps[0], velocity=[0.002], effort=[1.0]),
            _js(stamps[1], names=['other']),
            _js(stamps[2], velocity=[], effort=[1.0]),
            _js(stamps[3], velocity=[0.1], effort=[]),
            _js(stamps[4])[:10],                                   # truncated CDR
            _js(stamps[5], names=['y', 'x_axis'], velocity=[9.0, 0.003], effort=[9.0, 1.5]),
            _js(stamps[6], velocity=[math.nan], effort=[1.0]),     # NaN: the pipeline counts it
            _js(stamps[7], velocity=[0.004], effort=[2.0]),
        ]
        for s, m in zip(stamps, msgs):
            w.write('/joint_states', s, m)
    js = bags.read_joint_states(path)
    assert js.topic == '/joint_states' and js.joint == 'x_axis' and js.messages == 8
    assert js.malformed == {'other_joint': 1, 'no_velocity': 1, 'no_effort': 1, 'malformed': 1}
    assert js.stamp_ns.tolist() == [stamps[0], stamps[5], stamps[6], stamps[7]]
    assert js.u.tolist() == [1.0, 1.5, 1.0, 2.0]
    assert js.velocity[[0, 1, 3]].tolist() == [0.002, 0.003, 0.004] and math.isnan(js.velocity[2])
    other = bags.read_joint_states(path, joint='other')
    assert len(other) == 1
    with pytest.raises(BagError, match=r"no /joint_states message has joint 'z' \(joints found: "
                                       r"other, x_axis, y\); choose one with --joint"):
        bags.read_joint_states(path, joint='z')


def test_read_joint_states_finds_a_namespaced_topic_or_names_the_choice(tmp_path: Path) -> None:
    path = tmp_path / 'ns'
    with bags.BagWriter(path) as w:
        for t in ('/x/joint_states', '/y/joint_states'):
            w.add_topic(t, bags.JOINT_STATE)
            w.write(t, BASE, _js(BASE))
    with pytest.raises(BagError, match='several joint_states topics .*choose one with --topic'):
        bags.read_joint_states(path)
    assert bags.read_joint_states(path, topic='y/joint_states').topic == '/y/joint_states'
    with pytest.raises(BagError, match='no topic /z'):
        bags.read_joint_states(path, topic='/z')


@pytest.mark.parametrize('damage', ['missing', 'no_metadata', 'garbage_mcap', 'truncated_mcap',
                                    'garbage_metadata', 'plain_file'])
def test_a_missing_or_corrupt_bag_is_one_bag_error_naming_the_file(tmp_path: Path, damage: str) -> None:
    good = _experiment(tmp_path, samples=2000)
    path = tmp_path / 'bad'
    if damage != 'missing':
        import shutil
        shutil.copytree(good, path)
        mcap = path / f'{good.name}.mcap'
        if damage == 'no_metadata':
            (path / 'metadata.yaml').unlink()
        elif damage == 'garbage_mcap':
            mcap.write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)) * 50)
        elif damage == 'truncated_mcap':
            data = mcap.read_bytes()
            mcap.write_bytes(data[:len(data) // 2])
        elif damage == 'garbage_metadata':
            (path / 'metadata.yaml').write_text('rosbag2_bagfile_information: [1, 2\n')
        elif damage == 'plain_file':
            import shutil
            shutil.rmtree(path)
            path.write_text('not a bag')
    with pytest.raises(BagError) as info:
        bags.read_joint_states(path)
    text = str(info.value)
    assert text.startswith(f'{path}: ') and '\n' not in text


def test_read_truth_gives_one_row_per_sample(tmp_path: Path) -> None:
    path = _experiment(tmp_path, samples=50)
    tr = bags.read_truth(path)
    assert tr.names == ['x11', 'x12', 'x21', 'x22'] and tr.x.shape == (50, 4)
    assert np.array_equal(tr.stamp_ns, BASE + T_NS * np.arange(50))
    assert set(np.unique(tr.zone)) <= {1, 2, 3} and np.all(np.isfinite(tr.v))
    with pytest.raises(BagError, match='no /truth/state topic'):
        bags.read_truth(_only_joint_states(tmp_path))


def _only_joint_states(tmp_path: Path) -> Path:
    path = tmp_path / 'only_js'
    with bags.BagWriter(path) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        w.write('/joint_states', BASE, _js(BASE))
    return path


def test_rows_keep_the_numbers_of_every_message_whatever_its_width() -> None:
    """The readers keep each message as numbers (bags._Rows): rows of the first message's
    width in flat arrays, others aside, merged back in arrival order when asked for."""
    rows = bags._Rows()
    rows.add(20, 7, [1.0, 2.0], ['a', 'b'])
    rows.add(10, 8, [3.0, 4.0, 5.0], ['c', 'd', 'e'])       # earlier log time: its names
    rows.add(30, 9, [6.0, 7.0])
    rows.add(40, 10, [8.0])
    assert rows.count == 4 and rows.first == (10, ['c', 'd', 'e'])
    logs, ints, vals = rows.table()                          # the first row's width
    assert logs.tolist() == [20, 30] and ints.tolist() == [7, 9]
    assert vals.tolist() == [[1.0, 2.0], [6.0, 7.0]]
    logs, ints, vals = rows.table(3)
    assert logs.tolist() == [10] and vals.tolist() == [[3.0, 4.0, 5.0]]
    logs, ints, vals = rows.table(2, at_least=True)          # cut to 2, in arrival order
    assert logs.tolist() == [20, 10, 30] and ints.tolist() == [7, 8, 9]
    assert vals.tolist() == [[1.0, 2.0], [3.0, 4.0], [6.0, 7.0]]
    logs, _, vals = rows.table(1, at_least=True)
    assert logs.tolist() == [20, 10, 30, 40] and vals[:, 0].tolist() == [1.0, 3.0, 6.0, 8.0]
    assert rows.table(4)[2].shape == (0, 4)
    empty = bags._Rows()
    assert empty.count == 0 and empty.table(3)[2].shape == (0, 3)


def test_rows_added_many_at_once_equal_rows_added_one_by_one() -> None:
    """``_Rows.add_many`` (a chunk's conforming payloads, from views into it: strided,
    of other integer widths, or no values at all) keeps what ``add`` keeps row by row."""
    rng = np.random.default_rng(3)
    block = rng.normal(size=(7, 6))
    for vals, logs, ints in ((block[:, ::2], np.arange(7, dtype=np.int32)[::-1],
                              np.arange(7, dtype=np.uint32) * 3),
                             (np.zeros((5, 0)), np.arange(5), np.arange(5))):
        many, one = bags._Rows(), bags._Rows()
        many.add_many(logs, ints, vals, ['n'] * vals.shape[1])
        for lg, i, r in zip(logs.tolist(), ints.tolist(), vals):
            one.add(lg, i, r, ['n'] * vals.shape[1])
        assert many.count == one.count == vals.shape[0] and many.first == one.first
        for a, b in zip(many.table(), one.table()):
            assert a.dtype == b.dtype and np.array_equal(a, b)


def _odd_estimate_bag(path: Path) -> Path:
    """An estimate bag as a recorder might leave it: most messages of one structure, some
    not (other names or lengths, a covariance with a data_offset, an unpadded and a padded
    uint8), a message missing here and there."""
    types = bags.message_store().types
    dim = types['std_msgs/msg/MultiArrayDimension']
    names = ['x11', 'x12', 'x21', 'x22']
    rng = np.random.default_rng(5)
    with bags.BagWriter(path, custom_data={bags.META_FILTERS: json.dumps({'est': 'mkf'})}) as w:
        for rel, kind in (('state', bags.JOINT_STATE), ('covariance', bags.FLOAT64_ARRAY),
                          ('zone', bags.UINT8), ('backlash_output', bags.FLOAT64),
                          ('innovation', bags.JOINT_STATE),
                          ('zone_probabilities', bags.FLOAT64_ARRAY)):
            w.add_topic(f'/est/{rel}', kind)
        for k in range(400):
            t = BASE + k * T_NS
            x = rng.normal(size=4)
            if k % 97 == 5:
                w.write('/est/state', t, bags.joint_state(t, names[:3], position=x[:3]))
            elif k != 7:
                w.write('/est/state', t, bags.joint_state(
                    t, names if k % 53 else ['a', 'b', 'c', 'd'], position=x,
                    velocity=[] if k % 61 else [1.0]))
            P = rng.normal(size=(4, 4))
            if k % 41 == 3:
                layout = types['std_msgs/msg/MultiArrayLayout'](
                    dim=[dim(label='rows', size=4, stride=16)], data_offset=2)
                w.write('/est/covariance', t, bags.serialize(types[bags.FLOAT64_ARRAY](
                    layout=layout, data=np.concatenate([[9.0, 9.0], P.ravel()]))))
            elif k != 11:
                w.write('/est/covariance', t, bags.covariance_array(P))
            z = bags.uint8(int(k % 3) + 1)
            w.write('/est/zone', t, z if k % 29 else z + b'\x00\x00\x00')
            w.write('/est/backlash_output', t, bags.float64(float(rng.normal())))
            w.write('/est/innovation', t, bags.joint_state(
                t, ['nu', 'S'], position=rng.normal(size=2 if k % 37 else 1)))
            w.write('/est/zone_probabilities', t, bags.zone_probabilities_array(
                rng.dirichlet([1.0, 1.0, 1.0])))
    return path


def test_estimates_read_by_column_equal_the_typestore_reads(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """read_estimates / read_truth read MCAP payloads by column where a topic's template
    holds (bags._fast_decode) and give exactly what reading every message through the
    typestore gives: on an estimate bag with odd messages and on a simulated experiment."""
    odd = _odd_estimate_bag(tmp_path / 'odd')
    exp = _experiment(tmp_path, samples=300)
    calls = []
    original = bags._fast_decode

    def spy(path: Path, info: Any, wanted: Any) -> Any:
        out = original(path, info, wanted)
        calls.append(out is not None)
        return out
    monkeypatch.setattr(bags, '_fast_decode', spy)
    fast_est, fast_truth = bags.read_estimates(odd), bags.read_truth(exp)
    assert calls == [True, True]                       # both by column
    monkeypatch.setattr(bags, '_fast_decode', lambda *a: None)
    slow_est, slow_truth = bags.read_estimates(odd), bags.read_truth(exp)
    assert fast_est.keys() == slow_est.keys() == {'est'}
    for a, b in ((fast_est['est'], slow_est['est']), (fast_truth, slow_truth)):
        for f in a.__dataclass_fields__:
            va, vb = getattr(a, f), getattr(b, f)
            if isinstance(va, np.ndarray):
                assert va.dtype == vb.dtype and np.array_equal(va, vb, equal_nan=True), f
            else:
                assert va == vb, f
    e = fast_est['est']
    assert len(e) == 400 - 1 - 5                       # one missing, five with 3 positions
    assert np.isnan(e.P).any() and np.isnan(e.innovation).any()


def test_placement_by_position_when_counts_match_else_by_nearest_log_time() -> None:
    ref = np.array([0, 10, 20, 30])
    # bunched arrival (a busy recorder): one per sample, so by position
    assert bags._placement(np.array([31, 32, 33, 34]), ref).tolist() == [0, 1, 2, 3]
    # one missing: nearest log time
    assert bags._placement(np.array([1, 19, 29]), ref).tolist() == [0, 2, 3]


# --------------------------------------------------------------------------- offline estimation


def test_estimate_bag_feeds_each_sample_to_the_pipeline_as_the_live_node_does(tmp_path: Path) -> None:
    src = tmp_path / 'irregular'
    model = load_model('xaxis')
    rng = np.random.default_rng(3)
    stamps = [BASE + k * T_NS for k in range(60)]
    stamps[10] = stamps[9]                         # duplicate stamp
    del stamps[30:33]                              # a gap of three samples
    stamps.insert(40, BASE)                        # an old stamp
    with bags.BagWriter(src) as w:
        w.add_topic('/joint_states', bags.JOINT_STATE)
        for i, s in enumerate(stamps):
            vel = math.nan if i == 20 else float(rng.normal(0.0, 0.01))
            w.write('/joint_states', BASE + i * T_NS,
                    _js(s, velocity=[vel], effort=[float(rng.normal())]))
    out = tmp_path / 'est'
    summary = bags.estimate_bag(src, out, model=model, filters=['mkf', 'kf'])
    js = bags.read_joint_states(src)
    estimates = bags.read_estimates(out)
    assert set(estimates) == {'mkf', 'kf'}
    for f in ('mkf', 'kf'):
        pipe = EstimationPipeline(model, PipelineConfig(filter=f))
        expected = [o for o in (pipe.process(int(s), float(u), float(v))
                                for s, u, v in zip(js.stamp_ns, js.u, js.velocity)) if o is not None]
        got = estimates[f]
        assert len(got) == len(expected) == len(stamps) - 2
        assert got.stamp_ns.tolist() == [o.stamp_ns for o in expected]
        assert np.array_equal(got.x, np.array([o.result.x for o in expected]))
        assert np.array_equal(got.P, np.array([o.result.P for o in expected]))
        assert got.zone.tolist() == [o.result.zone for o in expected]
        assert np.array_equal(got.v, np.array([o.result.v for o in expected]))
        nu = np.array([o.result.innovation for o in expected])
        assert np.array_equal(np.isnan(got.innovation), np.isnan(nu))
        assert summary.pipelines[f].rejected == pipe.rejected
        # the duplicate leaves one sample missing, the deletion three
        assert summary.pipelines[f].gaps == pipe.gaps == 2 and pipe.lost == 4
    assert dict(summary.pipelines['mkf'].rejected) == {'duplicate_stamp': 1, 'old_stamp': 1,
                                                       'bad_velocity': 1}
    info = bags.bag_info(out)
    assert json.loads(info.custom[bags.META_FILTERS]) == {'mkf': 'mkf', 'kf': 'kf'}
    assert info.model() is not None and info.model().name == 'xaxis'
    assert '/diagnostics' in info.topics


def test_one_filter_writes_the_live_nodes_topic_names_stamped_like_the_input(tmp_path: Path) -> None:
    src = _experiment(tmp_path, samples=120)
    out = tmp_path / 'est'
    bags.estimate_bag(src, out, model=load_model('xaxis'), filters=['mkf_paper'],
                      filter_config=FilterConfig(Q=1e-4, R=1e-3))
    info = bags.bag_info(out)
    names = {f'/{topics.DEFAULT_ESTIMATOR}/{t}': mt for t, mt in (
        (topics.EST_STATE, bags.JOINT_STATE), (topics.EST_COVARIANCE, bags.FLOAT64_ARRAY),
        (topics.EST_ZONE, bags.UINT8), (topics.EST_BACKLASH, bags.FLOAT64),
        (bags.EST_INNOVATION, bags.JOINT_STATE))}
    for name, msgtype in names.items():
        assert info.topics[name].msgtype == msgtype and info.topics[name].count == 120
    logs = [log for t, _, log, data in bags.iter_raw(out, ['/estimator/state'])]
    stamps = [bags.stamp_ns_of(bags.deserialize(data, bags.JOINT_STATE))
              for _, _, _, data in bags.iter_raw(out, ['/estimator/state'])]
    assert logs == stamps == [BASE + k * T_NS for k in range(120)]


# --------------------------------------------------------------------------- evaluation


@pytest.mark.parametrize(('p', 'dof', 'expected'), [
    (0.975, 1, 5.0239), (0.025, 1, 0.000982), (0.975, 100, 129.561), (0.025, 100, 74.222),
    (0.975, 5800, 6012.0),
])
def test_chi2_quantiles(p: float, dof: int, expected: float) -> None:
    assert bags.chi2_quantile(p, dof) == pytest.approx(expected, rel=2e-3)


def test_innovation_stats_of_a_consistent_filter_sit_in_their_bands() -> None:
    rng = np.random.default_rng(0)
    S = rng.uniform(0.5, 2.0, 20000)
    nu = rng.standard_normal(20000) * np.sqrt(S)
    s = bags.innovation_stats(nu, S)
    assert s['mean_nis_band'][0] < s['mean_nis'] < s['mean_nis_band'][1]
    assert s['share_in_band'] == pytest.approx(0.95, abs=0.005)
    assert abs(s['lag1_autocorrelation']) < 0.03
    bad = bags.innovation_stats(2.0 * nu, S)                 # innovations twice too large
    assert bad['mean_nis'] > 3.5 and bad['share_in_band'] < 0.8


def test_dwell_times_count_the_stays_in_each_zone() -> None:
    z = np.array([1, 1, 2, 2, 2, 3, 2, 1, 1, 1])
    d = bags.dwell_times(z, 0.5)
    assert d['1'] == {'stays': 2, 'mean_s': 1.25, 'max_s': 1.5, 'share': 0.5}
    assert d['2']['stays'] == 2 and d['2']['mean_s'] == 1.0
    assert d['3'] == {'stays': 1, 'mean_s': 0.5, 'max_s': 0.5, 'share': 0.1}


def test_evaluate_measures_a_known_error_and_confusion(tmp_path: Path) -> None:
    """An estimate = truth + a fixed offset, with zones shifted: the figures must show it."""
    src = _experiment(tmp_path, samples=400)
    tr = bags.read_truth(src)
    out = tmp_path / 'fake'
    offset = np.array([0.1, -0.2, 0.3, 0.0])
    est_zone = tr.zone.copy()
    est_zone[::4] = 2
    custom = {bags.META_MODEL: bags.bag_info(src).custom[bags.META_MODEL]}
    with bags.BagWriter(out, custom_data=custom) as w:
        for t, mt in (('/e/state', bags.JOINT_STATE), ('/e/zone', bags.UINT8),
                      ('/e/backlash_output', bags.FLOAT64), ('/e/innovation', bags.JOINT_STATE)):
            w.add_topic(t, mt)
        for k, s in enumerate(tr.stamp_ns.tolist()):
            w.write('/e/state', s, bags.joint_state(s, tr.names, position=tr.x[k] + offset))
            w.write('/e/zone', s, bags.uint8(int(est_zone[k])))
            w.write('/e/backlash_output', s, bags.float64(float(tr.v[k]) + 0.05))
            w.write('/e/innovation', s, bags.joint_state(s, bags.INNOVATION_NAMES, position=[1.0, 1.0]))
    res = bags.evaluate_bag(out, src, burn_in=100)
    acc = res['estimators']['e']['accuracy']
    assert acc['samples'] == 300
    assert np.allclose(acc['rmse'], np.abs(offset)) and np.allclose(acc['max_abs_error'], np.abs(offset))
    assert acc['l2_rms'] == pytest.approx(math.sqrt(0.3 ** 2 / 2))
    assert acc['backlash_output']['rmse'] == pytest.approx(0.05)
    conf = np.array(acc['zone_confusion'])
    tz, ez = tr.zone[100:], est_zone[100:]
    assert conf.sum() == 300 and conf[0, 0] == np.sum((tz == 1) & (ez == 1))
    assert acc['zone_agreement'] == pytest.approx(np.mean(tz == ez)) and acc['zone_agreement'] < 1.0
    for z in ('1', '2', '3'):
        assert np.allclose(acc['rmse_by_zone'][z]['rmse'], np.abs(offset))
    inn = res['estimators']['e']['innovation']
    assert inn['mean_nis'] == 1.0 and inn['samples'] == 300
    assert res['oracle_l2_rms'] > 0
    assert acc['ratio'] == pytest.approx(acc['l2_rms'] / res['oracle_l2_rms'])
    without = bags.evaluate_bag(out)                       # no truth: innovations only
    assert 'accuracy' not in without['estimators']['e'] and without['estimators']['e']['innovation']


def test_bags_and_the_offline_commands_never_import_rclpy(tmp_path: Path) -> None:
    src = _experiment(tmp_path, samples=50)
    code = (
        'import sys\n'
        'from sandwich_estimator import cli\n'
        f'rc = cli.main(["estimate", {str(src)!r}, "--out", {str(tmp_path / "o")!r}, "--quiet"])\n'
        f'rc |= cli.main(["evaluate", {str(tmp_path / "o")!r}, "--truth", {str(src)!r}, "--json"])\n'
        'ros = ("rclpy", "rosidl_runtime_py", "sensor_msgs")\n'
        'bad = [m for m in sys.modules if m.split(".")[0] in ros]\n'
        'assert not bad, bad\n'
        'sys.exit(rc)\n')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr


def test_innovations_go_to_the_last_state_of_their_stamp_the_last_one_winning() -> None:
    """read_estimates' matching of innovations to states, vectorised: what a dict of stamp
    → last state row, filled innovation by innovation, gives (duplicates, misses, empties)."""
    rng = np.random.default_rng(20261215)
    for _ in range(300):
        keys = rng.integers(0, 20, size=int(rng.integers(0, 30)))
        wanted = rng.integers(-2, 25, size=int(rng.integers(0, 30)))
        pos = {int(st): k for k, st in enumerate(keys.tolist())}
        assert bags._last_index_of(keys, wanted).tolist() == [pos.get(int(w), -1) for w in wanted]
