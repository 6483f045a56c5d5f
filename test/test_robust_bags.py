"""Hostile or broken bags (issue 5, item 10, the bag half; the model-file half is
test_robust_files.py).

Every damaged bag goes through each reader entry point a user meets: ``sandwich estimate``,
``sandwich identify``, ``sandwich evaluate`` (the damaged bag as ``--truth``, or as the
estimate bag), ``sandwich plot`` (the damaged estimate bags) and the replay node's loader
(``replay_node.ReplaySource``, which reads the bag through once at start).  One child process
imports everything once, then runs each (case, entry point) in a fork of its own, with its
address space limited to 3 GiB and ended by an alarm after 30 s, an audit hook recording
every file opened, two jobs at a time; it reports exit code, output, time and peak resident
memory (``ru_maxrss``; ``VmHWM`` in a fresh process).  A case whose bag may be read whole
(the good .mcap, the flipped bytes) runs instead in a fresh process, as ``sandwich …`` runs
(against a baseline run the same way, the median of three runs): a fork's peak is not the
command's memory.  It starts from the parent's heap, whose free space absorbs what the job
allocates (the same estimate measured +0.0 and +2.4 MiB above its baseline, by what the
parent had run before), and it counts a page of library code only once the fork itself
runs it (evaluate: 1.0 MiB of libcrypto's, touched by one hash).

The cases: a bag written as rosbags and recorder_node write it (6000 samples, ≈ 0.8 MB,
zstd chunks without CRC) cut at 10 points of its record structure, with 10 single-byte
flips (fixed seed), without metadata.yaml, with absolute, ``../`` and symlinked storage
paths, a FIFO for its file, an empty file, empty, aliased and deeply nested metadata; a
directory that is not a bag; an .mcap file given directly (good: read; cut short:
refused); an estimate bag cut short or with flipped bytes.

Policy checked: a bag cut short is refused (exit 2, one ``ERROR: <file>: …`` line naming
the file, the byte where its records break and what lies whole before it, pointing at
``sandwich recover``); whatever a flipped byte does, the result is that kind of refusal or
a run whose outputs are all finite; never a traceback, a partial output bag, a file
opened outside the inputs; each under 30 s and under 2× the input's size in memory above
the same command on a small valid bag.
"""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _mcap import records

from sandwich_estimator import bags

SAMPLES = 6000
SMALL = 700                         #: the memory baseline's bag (identify needs ≥ 500)
TINY = 60                           #: the estimate bag evaluated against a damaged truth
FLIP_SEED = 20261214
FLIPS = 10
#: for damaged input bags (evaluate: the damaged bag as the truth of a small estimate bag)
ENTRY_POINTS = ('estimate', 'identify', 'evaluate', 'replay')
#: for damaged estimate bags
ESTIMATE_ENTRY_POINTS = ('evaluate_estimate', 'plot')
#: how many of the flipped bags go through the slower entry points (≈ 1 s each)
FLIPS_THROUGH = {'identify': 3, 'evaluate': 4}
PLOT_FLIPS = 1              #: flipped estimate bags also plotted (≈ 2 s each)
PAYLOAD_FLIPS = 4           #: joint_states values damaged (uncompressed bag)
#: runs of each baseline in fresh processes, their median the baseline: one run's peak
#: varies by up to ±150 kB (address-space randomisation, the page cache's state of the
#: libraries), and a single low one had put every case of its run 0.1-0.15 of the limit
#: higher (2026-12-15: 1.07 where the other runs of the same clone gave 0.91-0.97)
BASELINE_RUNS = 3


def _cut_points(data: bytes) -> dict[str, int]:
    """Ten places to cut an MCAP file: in the magic, after the header, in and after chunks,
    in a message index, in the summary, in and just before the footer."""
    recs = records(data)
    chunks = [(p, n) for p, op, n in recs if op == 0x06]
    index = next(p for p, op, _ in recs if op == 0x07)
    data_end = next(p for p, op, _ in recs if op == 0x0F)
    summary = next(p for p, op, _ in recs if op == 0x08 and p > data_end)
    footer = next(p for p, op, _ in recs if op == 0x02)
    assert len(chunks) >= 2
    return {
        'cut_in_magic': 4,
        'cut_after_header': chunks[0][0],
        'cut_in_first_chunk': chunks[0][0] + chunks[0][1] // 2,
        'cut_after_first_chunk': chunks[0][0] + 9 + chunks[0][1],
        'cut_in_message_index': index + 30,
        'cut_in_last_chunk': chunks[-1][0] + chunks[-1][1] // 3,
        'cut_before_data_end': data_end,
        'cut_in_summary': summary + 20,
        'cut_in_footer': footer + 12,
        'cut_before_end_magic': len(data) - 8,
    }


def _bag_copy(src: Path, dst: Path, mcap_bytes: bytes | None = None,
              meta: str | None = None) -> Path:
    """``src`` copied to ``dst`` with its MCAP file renamed ``<dst name>.mcap``."""
    dst.mkdir(parents=True)
    [old] = src.glob('*.mcap')
    new = dst / f'{dst.name}.mcap'
    text = (src / 'metadata.yaml').read_text() if meta is None else meta
    (dst / 'metadata.yaml').write_text(text.replace(old.name, new.name))
    new.write_bytes(old.read_bytes() if mcap_bytes is None else mcap_bytes)
    return dst


def _cases(tmp: Path, good: Path) -> dict[str, tuple[Path, str]]:
    """name → (the damaged input, a regex the ERROR line must match; '' = may be read)."""
    data = next(good.glob('*.mcap')).read_bytes()
    meta = (good / 'metadata.yaml').read_text()
    cases: dict[str, tuple[Path, str]] = {}
    incomplete = (r'incomplete MCAP file \(no valid footer\), not read: .*; before byte \d+ '
                  r'of \d+: \d+ whole chunk records, \d+ messages in their indexes '
                  r'\(`sandwich recover \S+` checks them ')
    for name, cut in _cut_points(data).items():
        want = r'not an MCAP file \(4 bytes; cut short inside the MCAP magic\)' \
            if name == 'cut_in_magic' else incomplete
        cases[name] = (_bag_copy(good, tmp / name, data[:cut]), want)
    rng = np.random.default_rng(FLIP_SEED)
    for i in range(FLIPS):
        at = int(rng.integers(len(data)))
        flipped = bytearray(data)
        flipped[at] ^= int(rng.integers(1, 256))
        cases[f'flip_{i}_at_{at}'] = (_bag_copy(good, tmp / f'flip_{i}', bytes(flipped)), '')
    outside = tmp / 'outside'
    outside.mkdir()
    (outside / 'secret.mcap').write_bytes(data)              # a valid file: must not be read
    for name, rel in (('absolute_path', str(outside / 'secret.mcap')),
                      ('dotdot_path', '../outside/secret.mcap')):
        d = tmp / name
        d.mkdir()
        (d / 'metadata.yaml').write_text(meta.replace(f'- {good.name}.mcap', f'- {rel}'))
        cases[name] = (d, (r"metadata\.yaml: relative_file_paths: '.*secret\.mcap' is not a file "
                           r'name inside the bag directory'))
    d = tmp / 'symlink_out'
    d.mkdir()
    (d / 'metadata.yaml').write_text(meta.replace(good.name, 'symlink_out'))
    (d / 'symlink_out.mcap').symlink_to(outside / 'secret.mcap')
    cases['symlink_out'] = (d, r'symlink_out\.mcap: leads out of the bag directory')
    d = tmp / 'fifo'
    d.mkdir()
    (d / 'metadata.yaml').write_text(meta.replace(good.name, 'fifo'))
    os.mkfifo(d / 'fifo.mcap')
    cases['fifo'] = (d, r'fifo\.mcap: not a regular file; not opened')
    d = _bag_copy(good, tmp / 'no_metadata')
    (d / 'metadata.yaml').unlink()
    cases['no_metadata'] = (d, (r'not a rosbag2 directory \(no metadata\.yaml\) \(it holds '
                                r'no_metadata\.mcap: give the \.mcap file itself, or `sandwich recover'))
    cases['empty_file'] = (_bag_copy(good, tmp / 'empty_file', b''),
                           r'empty_file\.mcap: empty file \(0 bytes\), not an MCAP file')
    (tmp / 'empty.mcap').write_bytes(b'')
    cases['empty_mcap_given'] = (tmp / 'empty.mcap', r'empty file \(0 bytes\)')
    cases['empty_metadata'] = (_bag_copy(good, tmp / 'empty_metadata', meta=''),
                               r'metadata\.yaml: no rosbag2_bagfile_information mapping')
    laughs = '[' + ', '.join(['&a0 [' + ', '.join(['1'] * 10) + ']'] + [
        f'&a{i} [' + ', '.join([f'*a{i - 1}'] * 10) + ']' for i in range(1, 10)]) + ']'
    cases['metadata_alias_bomb'] = (
        _bag_copy(good, tmp / 'metadata_alias_bomb',
                  meta=meta.replace('custom_data:', f'custom_data:\n    bomb: {laughs}')),
        r'YAML aliases are not allowed in bag metadata')
    cases['metadata_deep'] = (
        _bag_copy(good, tmp / 'metadata_deep',
                  meta=meta.replace('custom_data:', 'custom_data:\n    deep: '
                                    + '[' * 100_000 + ']' * 100_000)),
        r'YAML nested deeper than 32 levels|not valid YAML: .*exceeded maximum')
    (tmp / 'not_a_bag').mkdir()
    (tmp / 'not_a_bag' / 'notes.txt').write_text('stage run 3')
    cases['not_a_bag'] = (tmp / 'not_a_bag', r'not a rosbag2 directory \(no metadata\.yaml\)$')
    cases['mcap_given_directly'] = (next(good.glob('*.mcap')), '')
    cut = _cut_points(data)['cut_in_last_chunk']
    (tmp / 'cut.mcap').write_bytes(data[:cut])
    cases['cut_mcap_given_directly'] = (tmp / 'cut.mcap', incomplete)
    return cases


def _payload_flip_cases(tmp: Path, good: Path) -> dict[str, tuple[Path, str]]:
    """An uncompressed copy of ``good`` with a byte flipped in the float64 values of one
    joint_states message each (seeded): what no chunk check can catch, a garbage number."""
    plain = tmp / 'plain'
    with bags.BagWriter(plain, compress=False, custom_data=bags.bag_info(good).custom) as w:
        for topic, msgtype, log_ns, data in bags.iter_raw(good):
            w.add_topic(topic, msgtype)
            w.write(topic, log_ns, data)
    data = next(plain.glob('*.mcap')).read_bytes()
    sample = bags.joint_state(0, ['x_axis'], velocity=[0.0], effort=[0.0])
    cid = bags.bag_info(plain)   # channel ids are 1, 2, … in the order the topics were added
    first_topic = next(t for t, _, _, _ in bags.iter_raw(plain))
    assert first_topic == '/joint_states' and cid.topics
    head = bytes([bags.cdr.OP_MESSAGE]) + struct.pack('<QH', 22 + len(sample), 1)
    # the payload ends: velocity (8 bytes), effort count (4), padding (4), effort (8)
    count = sample[-16:-12]
    starts = [m.start() for m in re.finditer(re.escape(head), data)
              if data[m.start() + 31 + len(sample) - 16:m.start() + 31 + len(sample) - 12] == count]
    assert len(starts) >= SAMPLES // 2, len(starts)
    rng = np.random.default_rng(FLIP_SEED + 2)
    end = len(sample) + 31                  # payload end, from the record's start
    # (bytes before the payload end, value set): the velocity's exponent byte flipped
    # (× 2^±512), the effort's, the velocity made a NaN, a seeded byte of the values
    damage = [((17,), None), ((1,), None), ((18, 17), b'\xf8\x7f'),
              ((int(rng.integers(1, 25)),), None)]
    out = {}
    for i, (back, value) in enumerate(damage):
        msg = starts[int(rng.integers(len(starts)))]
        flipped = bytearray(data)
        for j, b in enumerate(back):
            at = msg + end - b
            flipped[at] = value[j] if value else flipped[at] ^ 0x40 if i < 2 else \
                flipped[at] ^ int(rng.integers(1, 256))
        out[f'payload_flip_{i}_at_{msg + end - back[0]}'] = (
            _bag_copy(plain, tmp / f'payload_flip_{i}', bytes(flipped)), '')
    return out


def _estimate_cases(tmp: Path, est: Path) -> dict[str, tuple[Path, str]]:
    """Damaged estimate bags (written by `sandwich estimate`: the bulk writer)."""
    data = next(est.glob('*.mcap')).read_bytes()
    cut = _cut_points(data)['cut_in_last_chunk']
    out = {'estimate_cut': (_bag_copy(est, tmp / 'estimate_cut', data[:cut]),
                            r'incomplete MCAP file')}
    rng = np.random.default_rng(FLIP_SEED + 1)
    for i in range(3):
        at = int(rng.integers(len(data)))
        flipped = bytearray(data)
        flipped[at] ^= int(rng.integers(1, 256))
        out[f'estimate_flip_{i}_at_{at}'] = (_bag_copy(est, tmp / f'estimate_flip_{i}', bytes(flipped)), '')
    return out


#: one job, in a fork of the child or in a fresh process of its own: 3 GiB of address space
#: (set where this code starts, so once in the child for its forks), an alarm after 30 s,
#: an audit hook recording every file opened under ``root``, the row written to ``path``
_JOB = textwrap.dedent('''
    import contextlib, io, json, os, resource, signal, sys, time, traceback
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))   # (a fork inherits it)

    def run_job(job, path, root, fresh):
        signal.alarm(30)                       # SIGALRM ends the job, even in C code
        opened = []

        def hook(event, args):
            if event == 'open' and isinstance(args[0], (str, bytes)):
                p = os.fsdecode(args[0])
                if p.startswith(root):
                    opened.append(p)
        sys.addaudithook(hook)
        out, err = io.StringIO(), io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                from sandwich_estimator import cli
                from sandwich_estimator.errors import SandwichError
                if job['argv'][0] == 'replay':
                    from sandwich_estimator.ros import replay_node
                    try:
                        records = replay_node.ReplaySource(job['argv'][1], None, 0.0)
                        rc = 0
                        print(f'{len(records)} records')
                    except SandwichError as e:
                        rc = 2
                        print(f'ERROR: {e}', file=sys.stderr)
                elif fresh:                    # this process is the command, as `sandwich …`
                    sys.argv = ['sandwich', *job['argv']]
                    rc = cli.main()
                else:
                    rc = cli.main(job['argv'])
            except BaseException:              # what must not happen: report it
                rc = 'raised'
                err.write(traceback.format_exc())
        if fresh:      # ru_maxrss would keep the spawning process's peak across exec
            with open('/proc/self/status') as f:
                peak = next(int(x.split()[1]) for x in f if x.startswith('VmHWM:'))
        else:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        row = {'id': job['id'], 'rc': rc, 'stdout': out.getvalue(), 'stderr': err.getvalue(),
               'seconds': time.perf_counter() - t0, 'opened': sorted(set(opened)),
               'maxrss_kb': peak}
        with open(path + '.tmp', 'w') as f:
            f.write(json.dumps(row))
        os.replace(path + '.tmp', path)
''')

#: a job in a fresh process: ``python -c _FRESH JOB ROW ROOT``
_FRESH = _JOB + textwrap.dedent('''
    run_job(json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], True)
''')

#: runs in the child: each job through cli.main (or ReplaySource) in a fork of its own, or
#: (``fresh``) in a fresh process, as a user runs it; two at a time
_CHILD = _JOB + textwrap.dedent('''
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot
    from sandwich_estimator import bags, cli
    from sandwich_estimator.ros import replay_node  # noqa: F401  (loaded once, for the forks)
    cli._load_commands()
    bags.typestore()
    PARALLEL = 2                               # jobs at a time
    root, fresh_code = sys.argv[1], sys.argv[2]
    os.makedirs(os.path.join(root, 'rows'), exist_ok=True)
    running = {}                               # pid → (job, row file)

    def reap():
        pid, status = os.wait()
        job, path = running.pop(pid)
        try:
            with open(path) as f:
                row = json.load(f)
        except (OSError, ValueError):
            row = {'id': job['id'], 'rc': f'killed, status {status}', 'stdout': '', 'stderr': '',
                   'seconds': None, 'opened': [], 'maxrss_kb': None}
        print(json.dumps(row), flush=True)

    for n, line in enumerate(sys.stdin):
        job = json.loads(line)
        if job.get('warm'):                    # in this process: imports, caches
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                cli.main(job['argv'])
            continue
        while len(running) >= PARALLEL:
            reap()
        path = os.path.join(root, 'rows', f'{n}.json')
        if job.get('fresh'):
            env = {**os.environ, 'MPLBACKEND': 'Agg'}
            pid = os.posix_spawn(sys.executable, [sys.executable, '-c', fresh_code, json.dumps(job),
                                                  path, root], env)
        else:
            pid = os.fork()
            if pid == 0:                       # the job, alone
                run_job(job, path, root, False)
                os._exit(0)
        running[pid] = (job, path)
    while running:
        reap()
''')


def _size(path: Path) -> int:
    if path.is_file() or path.is_symlink():
        return path.lstat().st_size
    return sum(p.lstat().st_size for p in path.rglob('*'))


def _argv(entry: str, case: Path, out: Path, good: Path, est: Path) -> tuple[list[str], list[Path]]:
    """The command of ``entry`` on the damaged ``case``, and the inputs it reads."""
    if entry == 'estimate':
        return ['estimate', str(case), '--out', str(out / 'est'), '--quiet'], [case]
    if entry == 'identify':
        return ['identify', str(case), '--orders', '2', '2', '--out', str(out / 'model.yaml'),
                '--stop', '600', '--quiet'], [case]
    if entry == 'evaluate':                    # the damaged bag as the truth of a tiny one
        tiny = est.parent / 'tiny_est'
        return ['evaluate', str(tiny), '--truth', str(case), '--burn-in', '10'], [case, tiny]
    if entry == 'evaluate_estimate':           # the damaged bag as the estimate bag
        return ['evaluate', str(case), '--truth', str(good)], [case, good]
    if entry == 'plot':
        return ['plot', str(case), '--truth', str(good), '--dir', str(out / 'fig')], [case, good]
    return ['replay', str(case)], [case]


@pytest.fixture(scope='module')
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp('hostile_bags')
    inputs = tmp / 'in'
    inputs.mkdir()
    good = inputs / 'good'
    bags.write_experiment(good, bags.SCENARIOS['xaxis_square_sine'], samples=SAMPLES)
    small = inputs / 'small'
    bags.write_experiment(small, bags.SCENARIOS['xaxis_square_sine'], samples=SMALL)
    est = inputs / 'est'
    from sandwich_estimator.model import load_model
    bags.estimate_bag(good, est, model=load_model('xaxis'), filters=['mkf'])
    small_est = inputs / 'small_est'
    bags.estimate_bag(small, small_est, model=load_model('xaxis'), filters=['mkf'])
    tiny = inputs / 'tiny'
    bags.write_experiment(tiny, bags.SCENARIOS['xaxis_square_sine'], samples=TINY)
    bags.estimate_bag(tiny, inputs / 'tiny_est', model=load_model('xaxis'), filters=['mkf'])
    cases = _cases(inputs / 'bags', good)
    ecases = _estimate_cases(inputs / 'estimates', est)
    pcases = _payload_flip_cases(inputs / 'payload', good)
    jobs, meta = [], {}
    outs = tmp / 'out'
    jobs: list[dict[str, Any]] = []                  # one child, two forks at a time
    meta = {}
    for entry in ('estimate', 'identify', 'evaluate', 'evaluate_estimate', 'plot'):
        case = small_est if entry in ('evaluate_estimate', 'plot') else small
        argv, _ = _argv(entry, case, outs / f'warm_{entry}', good, small_est)
        jobs.append({'id': f'warm/{entry}', 'argv': argv, 'warm': True})
        (outs / f'warm_{entry}').mkdir(parents=True)
    for worker in ('0', 'fresh'):
        for entry in (*ENTRY_POINTS, 'evaluate_estimate', 'plot'):
            # the baseline: the same command with a small valid bag for the damaged one; in
            # fresh processes BASELINE_RUNS of it (their median is the baseline)
            case = small_est if entry in ('evaluate_estimate', 'plot') else small
            for run in range(BASELINE_RUNS if worker == 'fresh' else 1):
                jid = f'baseline{worker}/{entry}' if not run else f'baseline{worker}#{run}/{entry}'
                o = outs / f'baseline{worker}_{entry}' / str(run)
                argv, reads = _argv(entry, case, o, good, small_est)
                jobs.append({'id': jid, 'argv': argv, 'fresh': worker == 'fresh'})
                meta[jid] = {'reads': reads, 'out': o, 'worker': worker, 'case': case}
    for group, entries in ((cases, ENTRY_POINTS), (ecases, ESTIMATE_ENTRY_POINTS),
                           (pcases, ('estimate', 'evaluate'))):
        for name, (case, want) in group.items():
            for entry in entries:
                if name.startswith('flip_') and int(name.split('_')[1]) >= FLIPS_THROUGH.get(
                        entry, FLIPS):
                    continue
                if name.startswith('estimate_flip_') and entry == 'plot' and \
                        int(name.split('_')[2]) >= PLOT_FLIPS:
                    continue
                jid = f'{name}/{entry}'
                o = outs / name / entry
                argv, reads = _argv(entry, case, o, good, small_est)
                # a bag that may be read whole runs as a user runs it, in a process of its own
                # (its memory is then the command's, not a fork's: the module's docstring)
                worker = 'fresh' if _may_be_read(name) else '0'
                jobs.append({'id': jid, 'argv': argv, 'fresh': worker == 'fresh'})
                meta[jid] = {'case': case, 'want': want, 'reads': reads, 'out': o, 'entry': entry,
                             'worker': worker}
    for m in meta.values():
        m['out'].mkdir(parents=True)
    proc = subprocess.run([sys.executable, '-c', _CHILD, str(tmp), _FRESH],
                          capture_output=True, text=True,
                          input=''.join(json.dumps(j) + '\n' for j in jobs),
                          timeout=120 + 31 * len(jobs), cwd=tmp, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {r['id']: r for r in map(json.loads, proc.stdout.splitlines())}
    assert len(rows) == sum(1 for j in jobs if not j.get('warm'))
    for jid, m in meta.items():
        rows[jid].update(m)
        if 'entry' not in m:
            rows[jid]['entry'] = jid.split('/')[1]
    for jid, row in rows.items():
        if jid.startswith('baseline'):
            assert row['rc'] == 0, row
    for entry in (*ENTRY_POINTS, 'evaluate_estimate', 'plot'):
        runs = [rows[f'baselinefresh/{entry}']] + [rows[f'baselinefresh#{r}/{entry}']
                                                   for r in range(1, BASELINE_RUNS)]
        peaks = sorted(r['maxrss_kb'] for r in runs)
        runs[0]['maxrss_runs'] = peaks
        runs[0]['maxrss_kb'] = peaks[len(peaks) // 2]
    rows['_tmp'] = tmp
    if os.environ.get('ROBUST_BAGS_DUMP'):
        Path(os.environ['ROBUST_BAGS_DUMP']).write_text(json.dumps(
            {k: {**v, 'reads': [str(x) for x in v['reads']], 'out': str(v['out']),
                 'case': str(v.get('case', '')),
                 'size': _size(v['case']) if v.get('case') else 0}
             for k, v in rows.items() if isinstance(v, dict)}))
    rows['_outside'] = inputs / 'bags' / 'outside'
    return rows


def _case_ids() -> list[str]:
    cut = ['cut_in_magic', 'cut_after_header', 'cut_in_first_chunk', 'cut_after_first_chunk',
           'cut_in_message_index', 'cut_in_last_chunk', 'cut_before_data_end', 'cut_in_summary',
           'cut_in_footer', 'cut_before_end_magic']
    other = ['absolute_path', 'dotdot_path', 'symlink_out', 'fifo', 'no_metadata', 'empty_file',
             'empty_mcap_given', 'empty_metadata', 'metadata_alias_bomb', 'metadata_deep',
             'not_a_bag', 'mcap_given_directly', 'cut_mcap_given_directly']
    return [f'{c}/{e}' for c in [*cut, *other] for e in ENTRY_POINTS]


def _check_common(row: dict[str, Any], results: dict[str, Any]) -> None:
    """No traceback, nothing opened outside the inputs and the job's output, time, memory."""
    assert row['rc'] in (0, 2), row
    assert 'Traceback' not in row['stderr'], row['stderr'][-3000:]
    allowed = [str(p.resolve()) if p.is_dir() else str(p) for p in row['reads']] + [str(row['out'])]
    strays = [p for p in row['opened'] if not any(p == a or p.startswith(a + os.sep) for a in allowed)]
    assert not strays, strays
    assert not any(p.startswith(str(results['_outside'])) for p in row['opened']), row['opened']
    assert row['seconds'] < 30.0, row['seconds']


def _increase(row: dict[str, Any], results: dict[str, Any]) -> tuple[int, int]:
    """Peak resident memory above the baseline (the same command, a small valid bag for
    the damaged one, in the same child), and the damaged input's size, in bytes."""
    base = results[f"baseline{row['worker']}/{row['entry']}"]['maxrss_kb']
    return (row['maxrss_kb'] - base) * 1024, _size(row['case'])


def _check_refused(row: dict[str, Any]) -> None:
    import re

    case = str(row['case'])
    assert row['rc'] == 2, row
    lines = row['stderr'].strip().splitlines()
    errors = [ln for ln in lines if ln.startswith('ERROR')]
    assert len(errors) == 1 and lines[-1] == errors[0], row['stderr'][-2000:]
    assert errors[0].startswith(f'ERROR: {case}'), errors[0][:300]
    if row['want']:
        assert re.search(row['want'], errors[0]), errors[0][:600]
    assert len(errors[0]) < 800, len(errors[0])
    out = row['out']
    assert not any(out.iterdir()), sorted(out.iterdir())          # no output, no .partial


@pytest.mark.parametrize('job', _case_ids())
def test_a_broken_bag_is_refused_with_one_line_naming_the_file(results, job: str) -> None:
    row = results[job]
    _check_common(row, results)
    if job.startswith('mcap_given_directly/'):                    # the control: a good .mcap
        assert row['rc'] == 0, row
        return
    _check_refused(row)


def test_a_cut_bag_says_where_its_records_break_and_what_is_readable(results) -> None:
    """The refusal decompresses nothing (its memory is a record's, whatever the chunks
    hold): it counts the chunk records found whole and the messages their indexes list.
    Where those indexes are whole, that is what decompressing every chunk finds."""
    import re

    for name in ('cut_in_first_chunk', 'cut_after_first_chunk', 'cut_in_last_chunk',
                 'cut_before_data_end'):
        line = results[f'{name}/estimate']['stderr'].strip()
        m = re.search(r'before byte (\d+) of (\d+): (\d+) whole chunk records, (\d+) messages '
                      r'in their indexes', line)
        assert m, line
        good_end, size, chunks, messages = map(int, m.groups())
        mcap = next(results[f'{name}/estimate']['case'].glob('*.mcap'))
        assert size == mcap.stat().st_size and good_end <= size
        scan = bags.scan_mcap(mcap, check=False)
        assert not scan.checked
        assert (scan.good_end, scan.chunks, scan.messages) == (good_end, chunks, messages)
        full = bags.scan_mcap(mcap)                     # every chunk decompressed, checked
        assert full.checked and (full.good_end, full.chunks) == (good_end, chunks)
        if name in ('cut_in_last_chunk', 'cut_before_data_end'):   # their indexes whole
            assert full.messages == messages > 0
    first = results['cut_after_first_chunk/estimate']['stderr']
    assert ': 1 whole chunk records, 0 messages in their indexes' in first   # none follows
    assert 'the file ends at byte' in first
    assert ': 0 whole chunk records, 0 messages' in results['cut_in_first_chunk/estimate']['stderr']
    before_end = bags.scan_mcap(next(results['cut_before_data_end/estimate']['case'].glob('*.mcap')))
    assert before_end.messages == 4 * SAMPLES                   # every message, no summary


@pytest.mark.parametrize('job', [f'flip_{i}/{e}' for i in range(FLIPS) for e in ENTRY_POINTS
                                 if i < FLIPS_THROUGH.get(e, FLIPS)])
def test_a_flipped_byte_is_refused_or_read_to_finite_estimates(results, job: str) -> None:
    name, entry = job.split('/')
    [key] = [k for k in results if isinstance(k, str) and k.startswith(name + '_at_') and k.endswith('/' + entry)]
    row = results[key]
    _check_common(row, results)
    if row['rc'] == 2:
        _check_refused(row)
        return
    assert row['rc'] == 0
    if entry == 'estimate':
        series = bags.read_estimates(row['out'] / 'est')['estimator']
        assert len(series) > 0 and np.all(np.isfinite(series.x))
        assert series.P is not None and np.all(np.isfinite(series.P))
        assert 'samples of' in row['stdout'] and 'rejected: ' in row['stdout']   # the counts


@pytest.mark.parametrize('job', ['estimate_cut/evaluate_estimate', 'estimate_cut/plot',
                                 *[f'estimate_flip_{i}/{e}' for i in range(3)
                                   for e in ESTIMATE_ENTRY_POINTS if e != 'plot' or i < PLOT_FLIPS]])
def test_a_broken_estimate_bag_is_refused_or_evaluated(results, job: str) -> None:
    name, entry = job.split('/')
    [key] = [k for k in results if isinstance(k, str) and (k == job or (
        k.startswith(name + '_at_') and k.endswith('/' + entry)))]
    row = results[key]
    _check_common(row, results)
    if row['rc'] == 2 or name == 'estimate_cut':
        _check_refused(row)


def test_figures(results) -> None:
    """Print the per-case figures (exit code, error, time, memory increase vs input size)."""
    lines = []
    for jid, row in sorted((k, v) for k, v in results.items() if isinstance(k, str) and '/' in k):
        if jid.startswith('baseline'):
            lines.append(f"{jid:45s} rc={row['rc']} {row['seconds']:.2f} s "
                         f"maxrss {row['maxrss_kb'] / 1024:.1f} MiB")
            continue
        increase, size = _increase(row, results)
        err = (row['stderr'].strip().splitlines() or [''])[-1]
        lines.append(f"{jid:45s} rc={row['rc']} {row['seconds']:.2f} s "
                     f"+{increase / 2**20:.1f} MiB / input {size / 2**20:.2f} MiB  "
                     f"{err[:160]}")
    print('\n'.join(lines))
    assert len(lines) > 100


def _flipped(job: str) -> bool:
    return job.startswith(('flip_', 'estimate_flip_', 'payload_flip_'))


def _may_be_read(case: str) -> bool:
    """Whether a case's bag may be read whole (the good .mcap, a flipped byte): the cases
    whose memory :func:`test_memory_of_a_successful_read_is_under_twice_the_input` checks."""
    return case == 'mcap_given_directly' or _flipped(case)


@pytest.mark.parametrize('job', [
    f'payload_flip_{i}/{e}' for i in range(PAYLOAD_FLIPS) for e in ('estimate', 'evaluate')])
def test_a_garbage_value_is_counted_and_never_published(results, job: str) -> None:
    """A flipped byte inside a joint_states value decodes to another number (no CRC here):
    the run goes on, the sample is counted where the pipeline can tell (non-finite, beyond
    max_abs_voltage / max_abs_velocity, malformed), and every estimate written is finite
    and of a physical size."""
    name, entry = job.split('/')
    [key] = [k for k in results if isinstance(k, str) and k.startswith(name + '_at_')
             and k.endswith('/' + entry)]
    row = results[key]
    _check_common(row, results)
    assert row['rc'] == 0, row['stderr'][-2000:]
    if entry == 'estimate':
        series = bags.read_estimates(row['out'] / 'est')['estimator']
        print(key, row['stdout'].strip().splitlines()[-1])
        assert len(series) >= SAMPLES - 1 and np.all(np.isfinite(series.x))
        assert series.P is not None and np.all(np.isfinite(series.P))
        assert np.max(np.abs(series.x)) < 1e6, np.max(np.abs(series.x))     # not garbage


def test_memory_of_a_refusal_is_under_twice_the_input(results) -> None:
    """Every bag refused for its structure (cut short, paths, metadata): no message is
    read, a cut bag's chunks are walked 64 KiB at a time to count what is readable."""
    refused = [r for k, r in results.items() if isinstance(k, str) and '/' in k
               and not k.startswith('baseline') and not _flipped(k) and r['rc'] == 2]
    assert len(refused) == len(_case_ids()) - len(ENTRY_POINTS) + 2   # all but the good .mcap
    over = [(r['id'], *_increase(r, results)) for r in refused
            if _increase(r, results)[0] >= 2 * _increase(r, results)[1]]
    assert not over, over


def test_memory_of_a_successful_read_is_under_twice_the_input(results) -> None:
    """The good .mcap and the flipped bags (read whole, or refused after reading).

    Little margin, measured 2026-12-15 in fresh processes: the largest case of each run at
    0.80-0.96 of twice the input over 14 runs in a fresh install, 0.85-0.99 over 20 in
    another (the baseline the median of three runs), 0.83-0.97 over 3 in the development
    venv; the same command varies by up to 0.1 of it from run to run (address-space
    randomisation, the page cache). On an AMD EPYC, 2026-12-22: 0.90-0.97 (`evaluate`),
    0.82-0.87 over 5 runs since the whole-bag readers trim the heap (`estimate` and the
    replay loader the largest, `evaluate` 0.53-0.58), 0.79-0.87 over 4 in a fresh clone
    (the replay loader; `evaluate` 0.64-0.68). What is left is one decompressed
    1 MiB input chunk and its compressed copy (doc/limits.md)."""
    read = [r for k, r in results.items() if isinstance(k, str) and '/' in k
            and not k.startswith('baseline') and (r['rc'] == 0 or _flipped(k))]
    assert read
    over = [(r['id'], *_increase(r, results)) for r in read
            if _increase(r, results)[0] >= 2 * _increase(r, results)[1]]
    assert not over, over
