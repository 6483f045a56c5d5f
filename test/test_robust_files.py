"""Hostile or broken model files (issue 5, item 10, the model-file half; the bag half is the
bag tools').

Each file goes through ``sandwich compare --model FILE`` (``cli.main``), in a child process
with its address space limited to 1 GiB, each case in a fork of its own ended by an alarm
after 10 s, so a regression (an alias bomb expanded after all) fails its case instead of
taking the machine down.
Every case must end with exit code 2 and exactly one line on stderr, ``ERROR: FILE: …``,
naming the file and the reason; no traceback, nothing on stdout; under 30 s (the alarm
makes it 10) and 200 MiB of peak resident memory each.  Measured: each case
under 0.25 s and 36 MiB resident; the shipped model, as
the control, exits 0.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from sandwich_estimator.errors import ModelError
from sandwich_estimator.model import MAX_MODEL_DEPTH, MAX_MODEL_FILE_BYTES, load_model

GOOD = (Path(__file__).resolve().parents[1] / 'sandwich_estimator' / 'models'
        / 'xaxis.yaml').read_text(encoding='utf-8')
MATRIX = '[[0.0, 1.0], [0.4084, 0.0943]]'          # L1.A of the shipped file

_LAUGHS = ['&a0 [' + ', '.join(['1.0'] * 10) + ']'] + [
    f'&a{i} [' + ', '.join([f'*a{i - 1}'] * 10) + ']' for i in range(1, 10)]
#: "billion laughs": ten lists of ten aliases of the list before, 10¹⁰ numbers expanded
BOMB = '[' + ', '.join(_LAUGHS) + ']'


def _cases(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name → (file, a regex the ERROR line must match after ``ERROR: <file>: ``)."""
    pwned = tmp / 'pwned'
    texts: dict[str, tuple[str | bytes, str]] = {
        'python_object': (GOOD.replace('name: xaxis', f'name: !!python/object/apply:os.mkdir '
                                       f'["{pwned}"]'),
                          (r'not valid YAML: could not determine a constructor for the tag '
                           r"'tag:yaml\.org,2002:python/object/apply:os\.mkdir'")),
        'python_name': (GOOD.replace('name: xaxis', 'name: !!python/name:os.system'),
                        r"not valid YAML: .*python/name:os\.system"),
        'bomb_in_L1_A': (GOOD.replace(MATRIX, BOMB, 1), r'YAML expands to more than 100000 nodes'),
        'bomb_in_Q': (GOOD.replace('Q: 1.0e-4', f'Q: {BOMB}'), r'YAML expands to more'),
        'bomb_as_name': (GOOD.replace('name: xaxis', f'name: {BOMB}'), r'YAML expands to more'),
        'bomb_unused_key': ('lol: ' + BOMB + '\n' + GOOD, r'YAML expands to more'),
        'recursive_alias': (GOOD.replace(MATRIX, '&r [*r]', 1),
                            r'YAML alias refers to a node that contains it'),
        'deep_flow_nesting': (GOOD.replace(MATRIX, '[' * 200_000 + ']' * 200_000, 1),
                              rf'YAML nested deeper than {MAX_MODEL_DEPTH} levels'),
        'deep_block_nesting': ('x:\n' + ''.join(' ' * i + 'a:\n' for i in range(1, 1000)),
                               r'YAML nested too deeply to parse'),
        'nesting_past_the_limit': (GOOD.replace(MATRIX, '[' * 40 + '1' + ']' * 40, 1),
                                   rf'YAML nested deeper than {MAX_MODEL_DEPTH} levels'),
        'int_of_5000_digits': (GOOD.replace('sample_time: 0.02', 'sample_time: 1' + '0' * 5000),
                               r'YAML value cannot be read: Exceeds the limit'),
        'int_beyond_float': (GOOD.replace(MATRIX, '[[1' + '0' * 400 + ', 1.0], [0.4, 0.1]]', 1),
                             r'L1\.A: expected a numeric matrix, found \[\[1000.*characters\)'),
        'nan_slope': (GOOD.replace('m1: 1.0', 'm1: .nan'),
                      r'backlash\.m1: expected a finite number > 0, found nan'),
        'inf_in_matrix': (GOOD.replace(MATRIX, '[[0.0, .inf], [0.4, 0.1]]', 1),
                          r'L1\.A: expected finite values'),
        'wrong_length_B': (GOOD.replace('B: [0.1589, 0.2581]', 'B: [0.1589, 0.2581, 1.0]'),
                           r'L1\.B: expected shape \(2,\), found \(3,\)'),
        'non_square_A': (GOOD.replace(MATRIX, '[[0.0, 1.0, 0.0], [0.4, 0.1, 0.0]]', 1),
                         r'L1\.A: expected a square matrix, found shape \(2, 3\)'),
        'Q_wrong_shape': (GOOD.replace('Q: 1.0e-4', 'Q: [[1.0, 0.0], [0.0, 1.0]]'),
                          r'noise\.Q: expected a number, a list of 4 or a 4x4 matrix'),
        'Q_not_psd': (GOOD.replace('Q: 1.0e-4', 'Q: [1.0e-4, -1.0e-4, 1.0e-4, 1.0e-4]'),
                      r'noise\.Q: expected positive semi-definite'),
        'initial_x_short': (GOOD.replace('x: [0.0, 0.0, 0.0, 0.0]', 'x: [0.0, 0.0]'),
                            r'initial\.x: expected shape \(4,\), found \(2,\)'),
        'unknown_key': (GOOD.replace('noise: {Q: 1.0e-4, R: 1.0e-3}',
                                     'noise: {Q: 1.0e-4, R: 1.0e-3, S: 1}'),
                        r'noise\.S: unknown key'),
        'not_a_mapping': ('- 1\n- 2\n', r'model: expected a mapping at the top level, found list'),
        'empty': ('', r'model: expected a mapping at the top level, found NoneType'),
        'bad_syntax': (GOOD.replace('L1: {', 'L1: {{', 1), r'not valid YAML'),
        'unhashable_key': ('? [1, 2]\n: 3\n', r'not valid YAML: .*unhashable'),
        'not_utf8': (b'name: \xff\xfe\n' + GOOD.encode(), r'cannot read model file'),
        'too_large': ('#' * (MAX_MODEL_FILE_BYTES + 1) + '\n' + GOOD,
                      rf'model file larger than {MAX_MODEL_FILE_BYTES} bytes'),
    }
    out = {}
    for name, (text, want) in texts.items():
        path = tmp / f'{name}.yaml'
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding='utf-8')
        out[name] = (path, want)
    directory = tmp / 'a_directory.yaml'
    directory.mkdir()
    out['a_directory'] = (directory, r'no such model file or built-in model')
    out['missing'] = (tmp / 'missing.yaml', r'no such model file or built-in model')
    return out


#: runs in the child: every file through cli.main in a fork of its own (a 10 s alarm, the
#: 1 GiB address-space limit inherited), one JSON line of figures per file
_CHILD = textwrap.dedent('''
    import contextlib, io, json, os, resource, signal, sys, time, traceback
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
    from sandwich_estimator import cli
    cli._load_commands()
    for path in sys.argv[1:]:
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:                           # the case, alone
            os.close(r)
            signal.alarm(10)                   # SIGALRM ends the fork, even in C code
            out, err = io.StringIO(), io.StringIO()
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    rc = cli.main(['compare', '--model', path, '--seeds', '0',
                                   '--samples', '300', '--filters', 'kf'])
                except BaseException:          # what must not happen: report it
                    rc = 'raised'
                    err.write(traceback.format_exc())
            row = {'path': path, 'rc': rc, 'stdout': out.getvalue(), 'stderr': err.getvalue(),
                   'seconds': time.perf_counter() - t0,
                   'maxrss_kb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}
            with os.fdopen(w, 'w') as f:
                f.write(json.dumps(row))
            os._exit(0)
        os.close(w)
        with os.fdopen(r) as f:
            data = f.read()
        _, status = os.waitpid(pid, 0)
        row = json.loads(data) if data else {'path': path, 'rc': f'killed, status {status}',
                                             'stdout': '', 'stderr': '', 'seconds': None,
                                             'maxrss_kb': None}
        print(json.dumps(row), flush=True)
''')


@pytest.fixture(scope='module')
def refused(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict, str, Path]]:
    tmp = tmp_path_factory.mktemp('hostile')
    cases = _cases(tmp)
    good = tmp / 'good.yaml'
    good.write_text(GOOD, encoding='utf-8')
    paths = [str(p) for p, _ in cases.values()] + [str(good)]
    proc = subprocess.run([sys.executable, '-c', _CHILD, *paths], capture_output=True,
                          text=True, timeout=30 + 11 * len(paths), cwd=tmp, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = {r['path']: r for r in map(json.loads, proc.stdout.splitlines())}
    assert rows[str(good)]['rc'] == 0, rows[str(good)]        # the control: a good file runs
    assert not (tmp / 'pwned').exists()                       # no Python object was built
    return {name: (rows[str(path)], want, path) for name, (path, want) in cases.items()}


CASE_NAMES = sorted([
    'python_object', 'python_name', 'bomb_in_L1_A', 'bomb_in_Q', 'bomb_as_name',
    'bomb_unused_key', 'recursive_alias', 'deep_flow_nesting', 'deep_block_nesting',
    'nesting_past_the_limit',
    'int_of_5000_digits', 'int_beyond_float', 'nan_slope', 'inf_in_matrix', 'wrong_length_B',
    'non_square_A', 'Q_wrong_shape', 'Q_not_psd', 'initial_x_short', 'unknown_key',
    'not_a_mapping', 'empty', 'bad_syntax', 'unhashable_key', 'not_utf8', 'too_large',
    'a_directory', 'missing'])


@pytest.mark.parametrize('case', CASE_NAMES)
def test_hostile_model_file_gives_one_error_line_naming_it(refused, case: str) -> None:
    import re

    row, want, path = refused[case]
    assert row['rc'] == 2, row
    assert row['stdout'] == '', row
    lines = row['stderr'].splitlines()
    assert len(lines) == 1 and 'Traceback' not in row['stderr'], row['stderr'][-2000:]
    assert lines[0].startswith(f'ERROR: {path}: '), lines[0][:300]
    assert re.search(want, lines[0][len(f'ERROR: {path}: '):]), lines[0][:300]
    assert len(lines[0]) < 600, len(lines[0])                 # a short line, not a dump
    assert row['seconds'] < 30.0, row['seconds']
    assert row['maxrss_kb'] < 200 * 1024, row['maxrss_kb']     # peak resident memory


def test_the_case_table_is_complete(tmp_path: Path) -> None:
    assert sorted(_cases(tmp_path)) == CASE_NAMES


def test_anchors_and_aliases_of_reasonable_size_still_work(tmp_path: Path) -> None:
    """The guard refuses bombs, not anchors: a model file may reuse a matrix by an alias."""
    shared = tmp_path / 'shared.yaml'
    shared.write_text(GOOD.replace('L1: {A: [[0.0, 1.0], [0.4084, 0.0943]]',
                                   'L1: {A: &m [[0.0, 1.0], [0.4084, 0.0943]]').replace(
        'L2: {A: [[0.0, 1.0], [0.4981, 0.4771]]', 'L2: {A: *m'), encoding='utf-8')
    m = load_model(shared)
    assert m.A22.tolist() == m.A11.tolist() == [[0.0, 1.0], [0.4084, 0.0943]]


def test_load_model_errors_name_the_file(tmp_path: Path) -> None:
    bomb = tmp_path / 'bomb.yaml'
    bomb.write_text(GOOD.replace(MATRIX, BOMB, 1), encoding='utf-8')
    with pytest.raises(ModelError, match=rf'^{bomb}: YAML expands to more than'):
        load_model(bomb)
