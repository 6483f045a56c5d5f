"""`sandwich compare`: the JSON object, the table, and one ERROR line for a user's mistake."""

from __future__ import annotations

import json

import pytest
import yaml

from sandwich_estimator.cli import main
from sandwich_estimator.evaluation import compare
from sandwich_estimator.model import load_model

PAPER = ('mkf', 'mkf_paper', 'kf')
SMALL = ['--seeds', '0,1', '--samples', '400', '--burn-in', '100']


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize('model', ['xaxis', 'paper_sim'])
def test_compare_json(capsys, model: str) -> None:
    code, out, err = _run(capsys, 'compare', '--model', model, '--json',
                          '--filters', ','.join(PAPER), *SMALL)
    assert code == 0, err
    data = json.loads(out)
    est = data['estimators']
    assert set(est) == {*PAPER, 'oracle'}
    for name, entry in est.items():
        assert len(entry['rmse']) == 4 and all(e > 0 for e in entry['rmse']), name
        assert entry['ratio'] > 0
    assert est['oracle']['ratio'] == 1.0
    assert data['states'] == ['x11', 'x12', 'x21', 'x22']
    assert data['seeds'] == [0, 1] and data['samples'] == 400 and data['burn_in'] == 100
    assert data['excitation'] == ('sine' if model == 'paper_sim' else 'square_sine')
    # the same numbers as the library call
    ref = compare(load_model(model), estimators=list(PAPER), seeds=(0, 1), samples=400,
                  burn_in=100)
    for name in est:
        assert est[name]['rmse'] == pytest.approx(ref.rmse[name], rel=1e-12)
        assert est[name]['ratio'] == pytest.approx(ref.ratio(name), rel=1e-12)


def test_compare_noise_and_excitation_overrides(capsys) -> None:
    code, out, _ = _run(capsys, 'compare', '--model', 'paper_sim', '--json', '--q', '1e-6',
                        '--r', '1e-4', '--excitation', 'square_sine', '--filters', 'kf',
                        '--seeds', '3', '--samples', '300', '--burn-in', '50')
    assert code == 0
    data = json.loads(out)
    assert (data['Q'], data['R'], data['excitation'], data['seeds']) == (
        1e-6, 1e-4, 'square_sine', [3])
    assert set(data['estimators']) == {'kf', 'oracle'}


def test_compare_table(capsys) -> None:
    code, out, _ = _run(capsys, 'compare', '--model', 'xaxis', '--filters', 'mkf,kf', *SMALL)
    assert code == 0
    assert out.startswith('model xaxis, excitation square_sine')
    lines = out.splitlines()
    assert any(line.startswith('mkf ') for line in lines)
    assert any(line.startswith('kf ') for line in lines)
    assert any(line.startswith('oracle ') and '1.000' in line for line in lines)


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith('ERROR: ')
    assert 'Traceback' not in err
    return lines[0]


def test_unknown_model_is_one_error_line(capsys) -> None:
    code, out, err = _run(capsys, 'compare', '--model', 'no_such_model', *SMALL)
    assert code != 0
    assert out == ''
    line = _one_error_line(err)
    assert 'no_such_model' in line and 'built-in models: xaxis, paper_sim' in line


def test_bad_model_file_is_one_error_line(capsys, tmp_path) -> None:
    data = load_model('xaxis').to_dict()
    data['backlash']['m1'] = -1.0
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    code, out, err = _run(capsys, 'compare', '--model', str(path), *SMALL)
    assert code != 0 and out == ''
    assert 'backlash.m1: expected a finite number > 0, found -1.0' in _one_error_line(err)


def test_unknown_filter_is_one_error_line(capsys) -> None:
    code, out, err = _run(capsys, 'compare', '--filters', 'mkf,ukf', *SMALL)
    assert code != 0 and out == ''
    assert "'ukf'" in _one_error_line(err)


def test_model_file_path_works(capsys, tmp_path) -> None:
    path = tmp_path / 'my_axis.yaml'
    data = load_model('xaxis').to_dict()
    data['name'] = 'my_axis'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    code, out, _ = _run(capsys, 'compare', '--model', str(path), '--json', '--filters', 'mkf',
                        *SMALL)
    assert code == 0
    assert json.loads(out)['model'] == 'my_axis'
