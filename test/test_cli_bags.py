"""The bag commands: make-bags (bit-for-bit), estimate + evaluate on the shipped bags
(DESIGN §2's ordering, the README's table), plot, and bad input (one ERROR line)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from _cli import run

from sandwich_estimator import bags, cli, cli_bags

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / 'bags'
FILTERS = ('mkf_paper', 'mkf', 'kf')


def _metadata(path: Path) -> dict[str, Any]:
    return yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']


# --------------------------------------------------------------------------- make-bags


@pytest.mark.parametrize(('argv', 'loaded'), [
    (['estimate'], {'sandwich_estimator.cli_bags'}),
    (['recover'], {'sandwich_estimator.cli_recover'}),
    (['--help'], set(cli.COMMAND_MODULES)),
    (['no-such-command'], set(cli.COMMAND_MODULES)),
])
def test_only_the_subcommands_module_is_imported(argv: list[str], loaded: set[str]) -> None:
    code = ('import sys; from sandwich_estimator import cli; cli._load_commands(sys.argv[1:]); '
            'print(sorted(m for m in cli.COMMAND_MODULES if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code, *argv], capture_output=True, text=True,
                         check=True, cwd=REPO).stdout
    assert out.strip() == str(sorted(loaded))
    # and the table names every command the modules register
    cli._load_commands()
    named = {c for names in cli.COMMAND_MODULES.values() for c in names}
    assert named <= set(cli.COMMANDS)


def test_make_bags_regenerates_every_shipped_bag_with_identical_payloads(tmp_path: Path) -> None:
    rc, out, _ = run(['make-bags', '--out', str(tmp_path), '--quiet'])
    assert rc == 0
    for name in bags.SCENARIOS:
        assert f'{tmp_path / name}: ' in out
        new = list(bags.iter_raw(tmp_path / name))
        old = list(bags.iter_raw(SHIPPED / name))
        assert len(new) == len(old) > 0
        assert new == old, f'{name}: regenerated payloads differ from the shipped bag'
        a, b = _metadata(tmp_path / name), _metadata(SHIPPED / name)
        assert a['custom_data'] == b['custom_data']
        assert a['topics_with_message_count'] == b['topics_with_message_count']
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(bags.SCENARIOS)


def test_make_bags_only_one(tmp_path: Path) -> None:
    rc, _, _ = run(['make-bags', '--out', str(tmp_path), '--only', 'paper_sim', '--quiet'])
    assert rc == 0 and [p.name for p in tmp_path.iterdir()] == ['paper_sim']


@pytest.mark.parametrize('name', list(bags.SCENARIOS))
def test_shipped_bags_are_what_the_readme_says(name: str) -> None:
    sc = bags.SCENARIOS[name]
    path = SHIPPED / name
    size = sum(p.stat().st_size for p in path.iterdir())
    assert size < 3e6, f'{name}: {size / 1e6:.1f} MB is too big for git'
    info = bags.bag_info(path)
    assert {t: e.msgtype for t, e in info.topics.items()} == {
        '/joint_states': bags.JOINT_STATE, '/truth/state': bags.JOINT_STATE,
        '/truth/zone': bags.UINT8, '/truth/backlash_output': bags.FLOAT64}
    assert {e.count for e in info.topics.values()} == {sc.samples}
    model = info.model()
    assert model is not None and model.name == sc.model
    assert model.Q.tolist() == (sc.Q * np.eye(4)).tolist() and model.R == sc.R
    assert info.custom[bags.META_COMMAND] == f'sandwich make-bags --only {name}'
    js = bags.read_joint_states(path)
    period = round(model.sample_time * 1e9)
    assert (js.stamp_ns[1:] - js.stamp_ns[:-1] == period).all()
    if sc.model == 'xaxis':
        assert period == 20_000_000 and info.duration_ns >= 119.98e9    # ≥ 120 s of samples
    meta = _metadata(path)
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == 4 * sc.samples


# --------------------------------------------------------------------------- estimate + evaluate


@pytest.fixture(scope='module')
def shipped_results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """`sandwich estimate` (three filters) + `sandwich evaluate --truth --json` on every bag."""
    work = tmp_path_factory.mktemp('estimates')
    results = {}
    for name in bags.SCENARIOS:
        out = work / name
        rc, _, err = run(['estimate', str(SHIPPED / name), '--out', str(out),
                          '--filter', ','.join(FILTERS), '--quiet'])
        assert rc == 0, err
        rc, text, err = run(['evaluate', str(out), '--truth', str(SHIPPED / name), '--json'])
        assert rc == 0, err
        results[name] = json.loads(text)
    return results


@pytest.mark.parametrize('name', list(bags.SCENARIOS))
def test_estimate_and_evaluate_reproduce_the_design_ordering(
        shipped_results: dict[str, dict[str, Any]], name: str) -> None:
    res = shipped_results[name]
    ratios = {f: res['estimators'][f]['accuracy']['ratio'] for f in FILTERS}
    design = cli_bags.DESIGN_RATIOS[name]
    assert sorted(ratios, key=ratios.get) == sorted(design, key=design.get), (ratios, design)
    for f in FILTERS:   # one seed per bag against DESIGN's five: within 15 %
        assert ratios[f] == pytest.approx(design[f], rel=0.15), (f, ratios, design)
    for f in FILTERS:
        inn = res['estimators'][f]['innovation']
        assert inn['samples'] == bags.SCENARIOS[name].samples - 200
        assert 0.0 < inn['share_in_band'] <= 1.0


def test_the_readme_table_is_the_one_the_commands_print(
        shipped_results: dict[str, dict[str, Any]]) -> None:
    rows = [{'bag': n, 'scenario': bags.SCENARIOS[n], 'result': r} for n, r in shipped_results.items()]
    table = cli_bags.report_markdown(rows, burn_in=200)
    readme = (SHIPPED / 'README.md').read_text(encoding='utf-8')
    section = readme.split(cli_bags.REPORT_BEGIN, 1)[1].split(cli_bags.REPORT_END, 1)[0]
    assert section.strip() == table.strip(), (
        'bags/README.md is stale: run `sandwich bags-report --figures bags/figures`')
    for fig in ('states_mkf', 'errors', 'mkf_vs_kf', 'zones', 'characteristic'):
        for name in bags.SCENARIOS:
            assert (SHIPPED / 'figures' / name / f'{fig}.png').is_file()


def test_estimate_prints_a_summary_and_evaluate_text_tables(tmp_path: Path) -> None:
    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=600)
    rc, out, err = run(['estimate', str(src), '--out', str(tmp_path / 'e'), '--quiet'])
    assert rc == 0 and 'model xaxis (from the bag' in err
    assert "600 samples of 'x_axis' from /joint_states" in out
    assert '/estimator/…  mkf: 600 estimates' in out
    rc, out, _ = run(['evaluate', str(tmp_path / 'e'), '--truth', str(src)])
    assert rc == 0
    for heading in ('accuracy', 'RMSE per true zone', 'zone confusion', 'dwell times', 'innovations'):
        assert heading in out
    rc, out, _ = run(['evaluate', str(tmp_path / 'e')])
    assert rc == 0 and 'innovations' in out and 'accuracy' not in out


def test_estimate_reads_the_estimator_nodes_parameter_file(tmp_path: Path) -> None:
    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=100)
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'q': 1e-3}},
                                      'estimator': {'ros__parameters': {
                                          'filter': 'kf', 'model': 'xaxis', 'r': 0.5,
                                          'qos_depth': 10}}}))
    rc, _, err = run(['estimate', str(src), '--out', str(tmp_path / 'e'), '--params', str(params),
                      '--quiet'])
    assert rc == 0, err
    info = bags.bag_info(tmp_path / 'e')
    assert json.loads(info.custom[bags.META_FILTERS]) == {'estimator': 'kf'}
    assert json.loads(info.custom[bags.META_CONFIG]) == {'P0': None, 'Q': 0.001, 'R': 0.5, 'x0': None}
    assert info.topics['/estimator/zone'].count == 100
    # the command line wins over the file
    rc, _, err = run(['estimate', str(src), '--out', str(tmp_path / 'e2'), '--params', str(params),
                      '--filter', 'mkf', '--quiet'])
    assert rc == 0
    assert json.loads(bags.bag_info(tmp_path / 'e2').custom[bags.META_FILTERS]) == {'estimator': 'mkf'}
    params.write_text('estimator:\n  ros__parameters:\n    flter: kf\n')
    rc, _, err = run(['estimate', str(src), '--out', str(tmp_path / 'e3'), '--params', str(params)])
    assert rc == 2 and err.startswith(f"ERROR: {params}: unknown estimator parameter 'flter'")


def test_plot_writes_the_figures(tmp_path: Path) -> None:
    src = tmp_path / 'exp'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=600)
    run(['estimate', str(src), '--out', str(tmp_path / 'e'), '--filter', 'mkf,kf', '--quiet'])
    rc, out, err = run(['plot', str(tmp_path / 'e'), '--truth', str(src), '--dir', str(tmp_path / 'fig'),
                        '--duration', '4'])
    assert rc == 0, err
    names = sorted(p.name for p in (tmp_path / 'fig').iterdir())
    assert names == ['characteristic.png', 'errors.png', 'mkf_vs_kf.png', 'states_kf.png',
                     'states_mkf.png', 'zones.png']
    for p in (tmp_path / 'fig').iterdir():
        assert p.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and p.stat().st_size > 5000
        assert str(p) in out


# --------------------------------------------------------------------------- bad input


def _corrupt(tmp_path: Path) -> Path:
    path = tmp_path / 'corrupt'
    shutil.copytree(SHIPPED / 'paper_sim', path)
    mcap = path / 'paper_sim.mcap'
    mcap.write_bytes(mcap.read_bytes()[:5000])
    return path


@pytest.mark.parametrize('case', ['missing', 'corrupt', 'not_a_bag', 'exists', 'no_joint',
                                  'no_truth', 'no_estimates', 'bad_model'])
def test_bad_input_is_one_error_line_naming_the_file_and_no_output(tmp_path: Path, case: str) -> None:
    out = tmp_path / 'out' / 'est'
    src = SHIPPED / 'paper_sim'
    argv = ['estimate', str(src), '--out', str(out), '--quiet']
    named = str(src)
    if case == 'missing':
        named = str(tmp_path / 'nope')
        argv[1] = named
    elif case == 'corrupt':
        named = str(_corrupt(tmp_path))
        argv[1] = named
    elif case == 'not_a_bag':
        (tmp_path / 'dir').mkdir()
        named = str(tmp_path / 'dir')
        argv[1] = named
    elif case == 'exists':
        out.mkdir(parents=True)
        (out / 'keep.txt').write_text('x')
        named = str(out)
    elif case == 'no_joint':
        argv += ['--joint', 'y_axis']
    elif case == 'no_truth':
        run(['estimate', str(src), '--out', str(tmp_path / 'e'), '--quiet'])
        argv = ['evaluate', str(tmp_path / 'e'), '--truth', str(tmp_path / 'e')]
        named = str(tmp_path / 'e')
    elif case == 'no_estimates':
        argv = ['evaluate', str(src)]
    elif case == 'bad_model':
        argv += ['--model', str(tmp_path / 'nomodel.yaml')]
        named = str(tmp_path / 'nomodel.yaml')
    rc, _, err = run(argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert lines[-1].startswith('ERROR: ') and named in lines[-1], err
    assert 'Traceback' not in err and len([ln for ln in lines if ln.startswith('ERROR')]) == 1
    if case == 'exists':
        assert sorted(p.name for p in out.iterdir()) == ['keep.txt']
    else:
        assert not out.exists()
    if out.parent.exists():   # no temporary directory left beside the output
        assert all(not p.name.endswith('.partial') for p in out.parent.iterdir())


def test_force_replaces_an_existing_estimate(tmp_path: Path) -> None:
    src = SHIPPED / 'paper_sim'
    out = tmp_path / 'e'
    assert run(['estimate', str(src), '--out', str(out), '--filter', 'kf', '--quiet'])[0] == 0
    assert run(['estimate', str(src), '--out', str(out), '--quiet'])[0] == 2
    assert run(['estimate', str(src), '--out', str(out), '--force', '--quiet'])[0] == 0
    assert json.loads(bags.bag_info(out).custom[bags.META_FILTERS]) == {'estimator': 'mkf'}
    assert [p.name for p in tmp_path.iterdir()] == ['e']


# --------------------------------------------------------------------------- helpers


def test_replace_section_is_idempotent_and_appends_when_missing() -> None:
    text = 'head\n'
    once = cli_bags.replace_section(text, 'T1')
    assert once.startswith('head\n') and once.count(cli_bags.REPORT_BEGIN) == 1 and 'T1' in once
    twice = cli_bags.replace_section(once + 'tail\n', 'T2')
    assert 'T1' not in twice and 'T2' in twice and twice.endswith('tail\n')


def test_progress_bar_draws_on_stderr_and_ends_the_line(capsys: pytest.CaptureFixture[str]) -> None:
    bar = cli_bags.Progress('work', enabled=True, width=10)
    for k in range(0, 101, 10):
        bar(k, 100)
    err = capsys.readouterr().err
    assert '\rwork [##########] 100% 100/100' in err and err.endswith('\n')
    quiet = cli_bags.Progress('work', enabled=False)
    quiet(1, 2)
    assert capsys.readouterr().err == ''


class _Decided(Exception):
    """Raised where main has made its heap decision (its first import of the commands)."""


def test_a_command_reading_small_bags_keeps_its_heap_lean(tmp_path: Path, monkeypatch: Any) -> None:
    """A command that reads bags, run as the process's own command (``sandwich …``), fixes
    glibc's malloc thresholds where every file or bag it names is under LEAN_HEAP_BYTES;
    a larger bag, another command, or ``cli.main(argv)`` (a library call: someone else's
    process) leave the allocator as it is.  On this glibc the call succeeds."""
    small = tmp_path / 'small'
    small.mkdir()
    (small / 'small.mcap').write_bytes(b'\0' * 1000)
    (small / 'metadata.yaml').write_text('x: 1\n')
    large = tmp_path / 'large'
    large.mkdir()
    with open(large / 'large.mcap', 'wb') as f:
        f.truncate(cli.LEAN_HEAP_BYTES)                 # sparse: no disk, its size counts
    assert cli._largest_named([str(small), str(large / 'large.mcap'), '--out',
                               str(tmp_path / 'missing')]) == cli.LEAN_HEAP_BYTES
    assert cli._largest_named([str(small)]) == 1005
    calls: list[int] = []
    monkeypatch.setattr(cli, '_lean_heap', lambda: bool(calls.append(1)) or True)

    def decided(argv: Any = None) -> None:
        raise _Decided
    monkeypatch.setattr(cli, '_load_commands', decided)
    for argv, lean in ((['estimate', str(small), '--out', str(tmp_path / 'o')], True),
                       (['evaluate', str(small), '--truth', str(small)], True),
                       (['plot', str(small), '--truth', str(large)], False),
                       (['identify', str(large), '--orders', '2', '2'], False),
                       (['bench'], False), (['make-bags', str(small)], False)):
        calls.clear()
        monkeypatch.setattr(sys, 'argv', ['sandwich', *argv])
        with pytest.raises(_Decided):
            cli.main()
        assert calls == ([1] if lean else []), argv
        calls.clear()
        with pytest.raises(_Decided):
            cli.main(argv)
        assert calls == [], argv
    code = 'from sandwich_estimator import cli; print(cli._lean_heap())'
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == 'True'


def test_the_whole_bag_readers_give_free_memory_back_only_in_a_lean_heap(
        tmp_path: Path, monkeypatch: Any) -> None:
    """``read_truth``, ``read_joint_states`` and ``read_estimates`` trim the heap as they
    return (``heap.give_back``), which does nothing unless ``heap.lean`` succeeded in the
    process; in a fresh process on this glibc ``heap.lean`` succeeds and gets the trim."""
    from sandwich_estimator import heap

    trims: list[int] = []
    monkeypatch.setattr(heap, '_trim', lambda pad: trims.append(pad) or 1)
    src = tmp_path / 'src'
    bags.write_experiment(src, bags.SCENARIOS['xaxis_square_sine'], samples=300)
    est = tmp_path / 'est'
    assert cli.main(['estimate', str(src), '--out', str(est), '--quiet']) == 0
    trims.clear()
    bags.read_truth(src)
    assert trims == [0]
    bags.read_joint_states(src)
    bags.read_estimates(est)
    assert trims == [0, 0, 0]
    monkeypatch.setattr(heap, '_trim', None)
    heap.give_back()                                   # no lean heap: nothing to call
    code = ('from sandwich_estimator import heap; '
            'before = heap._trim; ok = heap.lean(); '
            'print(before is None, ok, heap._trim is not None)')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ['True', 'True', 'True']
