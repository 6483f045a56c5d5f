"""The sandwich model: eq. (21) of the paper, the backlash zones of DESIGN §1, model files."""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from sandwich_estimator.errors import ModelError
from sandwich_estimator.model import (
    BUILTIN_MODELS,
    ZONE_DOWN,
    ZONE_MEMORY,
    ZONE_UP,
    Backlash,
    SandwichModel,
    backlash_step,
    covariance_matrix,
    load_model,
    model_from_dict,
)

# --------------------------------------------------------------------------- eq. (21)

#: The paper's eq. (21) exactly as printed (paper/…md, "其中:" after eq. 20).
A1_PRINTED = [[0.25, 0, 0, 0],
              [0.1, 0.75, 0, 0],
              [0.288, 0.36, 0.5, 0],
              [0, 0, 0.3, 0.4]]
# The printed A2 has only three rows: the third row [0, 0, 0.5, 0] (A21_2 = 0, then A22's
# first row) is missing from the print. The intended A2 is
# [[.25, 0, 0, 0], [.1, .75, 0, 0], [0, 0, .5, 0], [0, 0, .3, .4]].
A2_PRINTED = [[0.25, 0, 0, 0],
              [0.1, 0.75, 0, 0],
              [0, 0, 0.3, 0.4]]
A2_MISSING_ROW = [0, 0, 0.5, 0]
A3_PRINTED = [[0.25, 0, 0, 0],
              [0.1, 0.75, 0, 0],
              [0.36, 0.45, 0.5, 0],
              [0, 0, 0.3, 0.4]]
# B and η3 are printed with a spurious fifth entry (the state has 4 components):
# the intended B = [0.05, 0, 0, 0] and η3 = [0, 0, 0.027, 0].
B_PRINTED = [0.05, 0, 0, 0, 0]
ETA1_PRINTED = [0, 0, -0.0072, 0]
ETA2_PRINTED_COEF = [0, 0, 0.9, 0]          # η2 = [0, 0, 0.9 v[k−1], 0]
ETA3_PRINTED = [0, 0, 0, 0.027, 0]
C_PRINTED = [0, 0, 0.3, 0.2]


@pytest.fixture(scope='module')
def paper() -> SandwichModel:
    return load_model('paper_sim')


def test_eq21_A1_A3(paper: SandwichModel) -> None:
    np.testing.assert_allclose(paper.A_zone(ZONE_UP), A1_PRINTED, rtol=0, atol=1e-12)
    np.testing.assert_allclose(paper.A_zone(ZONE_DOWN), A3_PRINTED, rtol=0, atol=1e-12)


def test_eq21_A2_printed_rows_and_the_missing_row(paper: SandwichModel) -> None:
    A2 = paper.A_zone(ZONE_MEMORY)
    assert A2.shape == (4, 4)
    # printed rows 1, 2, 3 are the model's rows 1, 2, 4
    np.testing.assert_allclose(A2[[0, 1, 3]], A2_PRINTED, rtol=0, atol=1e-12)
    np.testing.assert_allclose(A2[2], A2_MISSING_ROW, rtol=0, atol=1e-12)


def test_eq21_B_C(paper: SandwichModel) -> None:
    assert paper.B.shape == (4,)
    assert B_PRINTED[4] == 0                 # the spurious fifth entry, dropped
    np.testing.assert_allclose(paper.B, B_PRINTED[:4], rtol=0, atol=1e-12)
    np.testing.assert_allclose(paper.C, C_PRINTED, rtol=0, atol=1e-12)


@pytest.mark.parametrize('v_prev', [0.0, 1.0, -0.37, 2.5, 1e3])
def test_eq21_eta(paper: SandwichModel, v_prev: float) -> None:
    np.testing.assert_allclose(paper.eta(ZONE_UP, v_prev), ETA1_PRINTED, rtol=0, atol=1e-12)
    np.testing.assert_allclose(paper.eta(ZONE_MEMORY, v_prev),
                               np.array(ETA2_PRINTED_COEF) * v_prev, rtol=0, atol=1e-12)
    # printed [0, 0, 0, 0.027, 0]: the intended η3 = [0, 0, 0.027, 0] (spurious 0 dropped)
    eta3_intended = ETA3_PRINTED[:2] + ETA3_PRINTED[3:]
    assert eta3_intended == [0, 0, 0.027, 0]
    np.testing.assert_allclose(paper.eta(ZONE_DOWN, v_prev), eta3_intended, rtol=0, atol=1e-12)


def test_eq20_zone_thresholds(paper: SandwichModel) -> None:
    """Eq. (20): up if y1 > v/0.8 + 0.01 and Δy1 ≥ 0; down if y1 < v − 0.03 and Δy1 < 0."""
    bl = paper.backlash
    v = 0.4
    assert bl.step(v / 0.8 + 0.01 + 1e-9, 0.0, v)[0] == ZONE_UP
    assert bl.step(v / 0.8 + 0.01 - 1e-9, 0.0, v)[0] == ZONE_MEMORY
    assert bl.step(v - 0.03 - 1e-9, 1.0, v)[0] == ZONE_DOWN
    assert bl.step(v - 0.03 + 1e-9, 1.0, v)[0] == ZONE_MEMORY


@pytest.mark.parametrize(('n1', 'n2'), [(1, 1), (1, 3), (3, 1), (2, 3)])
def test_block_structure_any_orders(n1: int, n2: int) -> None:
    """A_i = [[A11, 0], [A21_i, A22]], A21_1 = m1 B22 C1, A21_2 = 0, A21_3 = m2 B22 C1."""
    rng = np.random.default_rng(100 * n1 + n2)
    data = {
        'name': 'rand', 'sample_time': 0.01,
        'L1': {'A': rng.normal(size=(n1, n1)).tolist(), 'B': rng.normal(size=n1).tolist(),
               'C': rng.normal(size=n1).tolist()},
        'backlash': {'m1': 0.7, 'm2': 1.3, 'D1': 0.2, 'D2': 0.05},
        'L2': {'A': rng.normal(size=(n2, n2)).tolist(), 'B': rng.normal(size=n2).tolist(),
               'C': rng.normal(size=n2).tolist()},
        'noise': {'Q': 1e-3, 'R': 1e-2},
    }
    m = model_from_dict(data)
    A11, B11, C1 = (np.array(data['L1'][k]) for k in 'ABC')
    A22, B22, C2 = (np.array(data['L2'][k]) for k in 'ABC')
    assert (m.n1, m.n2, m.n) == (n1, n2, n1 + n2)
    for zone, a21 in ((ZONE_UP, 0.7 * np.outer(B22, C1)), (ZONE_MEMORY, np.zeros((n2, n1))),
                      (ZONE_DOWN, 1.3 * np.outer(B22, C1))):
        A = m.A_zone(zone)
        np.testing.assert_allclose(A[:n1, :n1], A11, atol=1e-12)
        np.testing.assert_array_equal(A[:n1, n1:], 0.0)
        np.testing.assert_allclose(A[n1:, :n1], a21, atol=1e-12)
        np.testing.assert_allclose(A[n1:, n1:], A22, atol=1e-12)
    np.testing.assert_allclose(m.A_kf[n1:, :n1], np.outer(B22, C1), atol=1e-12)
    np.testing.assert_allclose(m.B, np.r_[B11, np.zeros(n2)], atol=0)
    np.testing.assert_allclose(m.C, np.r_[np.zeros(n1), C2], atol=0)
    np.testing.assert_allclose(m.eta(ZONE_UP, 9.0), np.r_[np.zeros(n1), -0.7 * 0.2 * B22], atol=1e-12)
    np.testing.assert_allclose(m.eta(ZONE_MEMORY, 9.0), np.r_[np.zeros(n1), 9.0 * B22], atol=1e-12)
    np.testing.assert_allclose(m.eta(ZONE_DOWN, 9.0), np.r_[np.zeros(n1), 1.3 * 0.05 * B22], atol=1e-12)
    assert m.state_names == [f'x1{j + 1}' for j in range(n1)] + [f'x2{j + 1}' for j in range(n2)]
    assert m.P0.shape == (n1 + n2, n1 + n2) and np.all(np.diag(m.P0) == 1e6)   # default P
    with pytest.raises(ValueError, match='zone: expected 1, 2 or 3, found 4'):
        m.A_zone(4)
    with pytest.raises(ValueError, match='zone: expected 1, 2 or 3, found 0'):
        m.eta(0, 0.0)


def test_model_arrays_are_read_only(paper: SandwichModel) -> None:
    with pytest.raises(ValueError):
        paper.A[1][0, 0] = 1.0
    with pytest.raises(ValueError):
        paper.Q[0, 0] = 1.0


# --------------------------------------------------------------------------- DESIGN §1 zones

# Exactly representable parameters: m1 = 0.5, m2 = 2, D1 = 0.25, D2 = 0.5.
# With v[k−1] = 2 the memory band is v/m2 − D2 = 0.5 ≤ o ≤ v/m1 + D1 = 4.25.
M1, M2, D1, D2 = 0.5, 2.0, 0.25, 0.5
ZONE_CASES = [
    # (o, o_prev, v_prev, zone, v, why)
    (5.0, 4.0, 2.0, ZONE_UP, M1 * (5.0 - D1), 'above the band, rising'),
    (5.0, 5.0, 2.0, ZONE_UP, M1 * (5.0 - D1), 'above the band, Δo = 0 (Δo ≥ 0 suffices)'),
    (4.25, 4.0, 2.0, ZONE_MEMORY, 2.0, 'o exactly v/m1 + D1, rising: not strictly above'),
    (4.25, 4.25, 2.0, ZONE_MEMORY, 2.0, 'o exactly v/m1 + D1, Δo = 0'),
    (5.0, 6.0, 2.0, ZONE_MEMORY, 2.0, 'above the band but falling'),
    (0.0, 1.0, 2.0, ZONE_DOWN, M2 * (0.0 + D2), 'below the band, falling'),
    (0.5, 1.0, 2.0, ZONE_MEMORY, 2.0, 'o exactly v/m2 − D2, falling: not strictly below'),
    (0.0, 0.0, 2.0, ZONE_MEMORY, 2.0, 'below the band, Δo = 0: down needs Δo < 0'),
    (0.0, -1.0, 2.0, ZONE_MEMORY, 2.0, 'below the band but rising'),
    (2.0, 1.0, 2.0, ZONE_MEMORY, 2.0, 'inside the band, rising'),
    (2.0, 3.0, 2.0, ZONE_MEMORY, 2.0, 'inside the band, falling'),
    (2.0, 2.0, 2.0, ZONE_MEMORY, 2.0, 'inside the band, Δo = 0'),
    (0.25, 0.0, 0.0, ZONE_MEMORY, 0.0, 'v = 0: o exactly D1'),
    (0.5, 0.0, 0.0, ZONE_UP, M1 * (0.5 - D1), 'v = 0: o above D1, rising'),
    (-0.5, 0.0, 0.0, ZONE_MEMORY, 0.0, 'v = 0: o exactly −D2, falling'),
    (-1.0, 0.0, 0.0, ZONE_DOWN, M2 * (-1.0 + D2), 'v = 0: o below −D2, falling'),
    # an inconsistent v[k−1] = −2: band −1.5 ≤ o ≤ −3.75 is empty, Δo decides
    (-2.0, -3.0, -2.0, ZONE_UP, M1 * (-2.0 - D1), 'empty band, rising'),
    (-2.0, -1.0, -2.0, ZONE_DOWN, M2 * (-2.0 + D2), 'empty band, falling'),
]


@pytest.mark.parametrize(('o', 'o_prev', 'v_prev', 'zone', 'v', 'why'), ZONE_CASES,
                         ids=[c[-1] for c in ZONE_CASES])
def test_backlash_zone_table(o: float, o_prev: float, v_prev: float, zone: int, v: float,
                             why: str) -> None:
    assert backlash_step(o, o_prev, v_prev, M1, M2, D1, D2) == (zone, v)
    assert Backlash(M1, M2, D1, D2).step(o, o_prev, v_prev) == (zone, v)


@pytest.mark.parametrize('key', ['m1', 'm2', 'D1', 'D2'])
@pytest.mark.parametrize('bad', [0.0, -1.0, math.inf, math.nan])
def test_backlash_parameters_must_be_positive(key: str, bad: float) -> None:
    params = {'m1': 1.0, 'm2': 1.0, 'D1': 0.1, 'D2': 0.1, key: bad}
    with pytest.raises(ModelError, match=rf'backlash\.{key}: expected a finite number > 0, found'):
        Backlash(**params)


positive = st.floats(min_value=1e-3, max_value=1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(m1=positive, m2=positive, D1=positive, D2=positive,
       seed=st.integers(0, 2**32 - 1), start=st.floats(0.0, 1.0),
       scale=st.floats(1e-3, 1e3), steps=st.integers(1, 200))
def test_backlash_output_stays_in_band(m1: float, m2: float, D1: float, D2: float, seed: int,
                                       start: float, scale: float, steps: int) -> None:
    """From a consistent start, m1(o − D1) ≤ v ≤ m2(o + D2) wherever that band is not empty."""
    rng = np.random.default_rng(seed)
    # a random walk mixed with a sine and repeated values (Δo = 0)
    o_seq = scale * (np.cumsum(rng.normal(size=steps + 1))
                     + 3 * np.sin(0.1 * np.arange(steps + 1)))
    o_seq[rng.random(steps + 1) < 0.1] = 0.0
    o_seq = np.where(rng.random(steps + 1) < 0.2, np.roll(o_seq, 1), o_seq)
    o0 = float(o_seq[0])
    lo0, hi0 = m1 * (o0 - D1), m2 * (o0 + D2)
    if lo0 > hi0:
        o0 = 0.0                      # the band at o = 0 is never empty
        lo0, hi0 = -m1 * D1, m2 * D2
    v = lo0 + start * (hi0 - lo0)     # a consistent start: v0 inside the band of o0
    o_prev = o0
    for o in map(float, o_seq[1:]):
        zone, v = backlash_step(o, o_prev, v, m1, m2, D1, D2)
        lo, hi = m1 * (o - D1), m2 * (o + D2)
        if lo <= hi:
            tol = 1e-12 * max(abs(lo), abs(hi), abs(v), 1.0)
            assert lo - tol <= v <= hi + tol, (zone, o, o_prev, v, lo, hi)
        o_prev = o


# --------------------------------------------------------------------------- model files

def _xaxis_dict() -> dict:
    return copy.deepcopy(load_model('xaxis').to_dict())


def _write(tmp_path, data, name='model.yaml') -> str:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data), encoding='utf-8')
    return str(path)


def _set(data: dict, dotted: str, value) -> dict:
    *head, last = dotted.split('.')
    sec = data
    for key in head:
        sec = sec[key]
    sec[last] = value
    return data


def _drop(data: dict, dotted: str) -> dict:
    *head, last = dotted.split('.')
    sec = data
    for key in head:
        sec = sec[key]
    del sec[last]
    return data


BAD_VALUES = [
    # (dotted key, value, expected message (a regular expression))
    ('L1.A', [[0.0, 1.0, 2.0], [0.4, 0.1, 0.0]],
     r'L1\.A: expected a square matrix, found shape \(2, 3\)'),
    ('L2.A', [[0.0, 1.0]], r'L2\.A: expected a square matrix, found shape \(1, 2\)'),
    ('L1.A', [1.0, 2.0], r'L1\.A: expected shape nxn, found \(2,\)'),
    ('L1.B', [0.1, 0.2, 0.3], r'L1\.B: expected shape \(2,\), found \(3,\)'),
    ('L1.C', 1.0, r'L1\.C: expected shape \(2,\), found a scalar'),
    ('L2.B', [[1.0, 0.63]], r'L2\.B: expected shape \(2,\), found \(1, 2\)'),
    ('L2.C', [1.0], r'L2\.C: expected shape \(2,\), found \(1,\)'),
    ('L2.C', ['a', 'b'], r"L2\.C: expected a list of numbers, found \['a', 'b'\]"),
    ('L1.A', [[0.0, 1.0], [0.4, math.nan]], r'L1\.A: expected finite values'),
    ('backlash.m1', 0.0, r'backlash\.m1: expected a finite number > 0, found 0\.0'),
    ('backlash.m1', -0.5, r'backlash\.m1: expected a finite number > 0, found -0\.5'),
    ('backlash.m2', 'big', r"backlash\.m2: expected a number > 0, found 'big'"),
    ('backlash.D2', -0.1, r'backlash\.D2: expected a finite number > 0, found -0\.1'),
    ('backlash.D1', 0, r'backlash\.D1: expected a finite number > 0, found 0'),
    ('noise.Q', [[1e-4, 2e-5, 0, 0], [0, 1e-4, 0, 0], [0, 0, 1e-4, 0], [0, 0, 0, 1e-4]],
     r'noise\.Q: expected a symmetric matrix, found \[\[0\.0001, 2e-05'),
    ('noise.Q', [1e-4, -1.0, 1e-4, 1e-4],
     r'noise\.Q: expected positive semi-definite, found smallest eigenvalue -1'),
    ('noise.Q', [[1, 2, 0, 0], [2, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
     r'noise\.Q: expected positive semi-definite, found smallest eigenvalue -1'),
    ('noise.Q', [1e-4, 1e-4], (r'noise\.Q: expected a number, a list of 4 or a 4x4 matrix, '
                               r'found shape \(2,\)')),
    ('noise.R', 0.0, r'noise\.R: expected a finite number > 0, found 0\.0'),
    ('noise.R', -1e-3, r'noise\.R: expected a finite number > 0, found -0\.001'),
    ('noise.R', [1e-3], r'noise\.R: expected a number > 0, found \[0\.001\]'),
    ('initial.P', [1.0, 1.0, 1.0, 0.0],
     r'initial\.P: expected positive definite, found smallest eigenvalue 0'),
    ('initial.P', -1.0, r'initial\.P: expected positive definite, found smallest eigenvalue -1'),
    ('initial.x', [0.0, 0.0, 0.0], r'initial\.x: expected shape \(4,\), found \(3,\)'),
    ('sample_time', 0.0, r'sample_time: expected a finite number > 0, found 0\.0'),
    ('velocity_scale', -1.0, r'velocity_scale: expected a finite number > 0, found -1\.0'),
    ('name', '', r"name: expected a non-empty string, found ''"),
    ('excitation', 'chirp', r"excitation: expected one of square_sine, sine, found 'chirp'"),
    ('L1', [1, 2], r'L1: expected a mapping, found list'),
]


@pytest.mark.parametrize(('key', 'value', 'message'), BAD_VALUES,
                         ids=[f'{k}={v!r}'[:40] for k, v, _ in BAD_VALUES])
def test_bad_model_file_values(tmp_path, key: str, value, message: str) -> None:
    path = _write(tmp_path, _set(_xaxis_dict(), key, value))
    with pytest.raises(ModelError, match=message) as info:
        load_model(path)
    assert str(info.value).startswith(f'{path}: ')      # the file is named too


@pytest.mark.parametrize(('key', 'message'), [
    ('L1', r'L1: missing'),
    ('L2', r'L2: missing'),
    ('backlash', r'backlash: missing'),
    ('noise', r'noise: missing'),
    ('sample_time', r'sample_time: missing'),
    ('L1.A', r'L1\.A: missing'),
    ('L2.C', r'L2\.C: missing'),
    ('backlash.D1', r'backlash\.D1: missing'),
    ('noise.Q', r'noise\.Q: missing'),
    ('noise.R', r'noise\.R: missing'),
])
def test_missing_keys(tmp_path, key: str, message: str) -> None:
    with pytest.raises(ModelError, match=message):
        load_model(_write(tmp_path, _drop(_xaxis_dict(), key)))


@pytest.mark.parametrize(('key', 'message'), [
    ('colour', r'colour: unknown key \(expected L1, L2, backlash'),
    ('L1.D', r'L1\.D: unknown key \(expected A, B, C\)'),
    ('backlash.m3', r'backlash\.m3: unknown key \(expected m1, m2, D1, D2\)'),
    ('noise.r', r'noise\.r: unknown key \(expected Q, R\)'),
    ('initial.P0', r'initial\.P0: unknown key \(expected x, P\)'),
])
def test_unknown_keys(tmp_path, key: str, message: str) -> None:
    """A misspelt key is an error, not silently ignored (``initial.P0`` would drop P)."""
    with pytest.raises(ModelError, match=message):
        load_model(_write(tmp_path, _set(_xaxis_dict(), key, 1.0)))


def test_optional_keys_take_their_defaults(tmp_path) -> None:
    data = _xaxis_dict()
    for key in ('initial', 'velocity_scale', 'excitation', 'name'):
        del data[key]
    m = load_model(_write(tmp_path, data, 'my_axis.yaml'))
    assert m.name == 'my_axis'                       # the file's stem
    assert m.velocity_scale == 1.0 and m.excitation == 'square_sine'
    np.testing.assert_array_equal(m.x0, np.zeros(4))
    np.testing.assert_array_equal(m.P0, 1e6 * np.eye(4))


def test_python_object_tag_is_refused(tmp_path) -> None:
    text = ('!!python/object/apply:os.system ["echo pwned"]\n')
    with pytest.raises(ModelError, match=r'not valid YAML: .*python/object'):
        load_model(_write(tmp_path, text))
    text = yaml.safe_dump(_xaxis_dict()).replace(
        'name: xaxis', 'name: !!python/object:collections.OrderedDict {}')
    assert '!!python/object' in text
    with pytest.raises(ModelError, match=r'not valid YAML'):
        load_model(_write(tmp_path, text, 'tagged.yaml'))


def test_not_yaml_and_not_a_mapping(tmp_path) -> None:
    with pytest.raises(ModelError, match=r'not valid YAML'):
        load_model(_write(tmp_path, 'L1: [unclosed\n'))
    with pytest.raises(ModelError, match=r'model: expected a mapping at the top level, found list'):
        load_model(_write(tmp_path, '- 1\n- 2\n', 'list.yaml'))


def test_unknown_builtin_name() -> None:
    with pytest.raises(ModelError, match=re.escape(
            'nosuch_model: no such model file or built-in model '
            '(built-in models: xaxis, paper_sim, motor1_load3, motor3_load2)')):
        load_model('nosuch_model')


def test_covariance_forms_agree() -> None:
    full = np.diag([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(covariance_matrix([1.0, 2.0, 3.0], 'Q', 3), full)
    np.testing.assert_array_equal(covariance_matrix(full.tolist(), 'Q', 3), full)
    np.testing.assert_array_equal(covariance_matrix(2.5, 'Q', 3), 2.5 * np.eye(3))
    np.testing.assert_array_equal(covariance_matrix(0.0, 'Q', 3), np.zeros((3, 3)))  # PSD ok
    with pytest.raises(ModelError, match='P: expected positive definite'):
        covariance_matrix(0.0, 'P', 3, definite=True)
    with pytest.raises(ModelError, match='Q: expected a number'):
        covariance_matrix(True, 'Q', 3)


EXPECTED_BUILTINS = {
    'xaxis': {'sample_time': 0.02, 'velocity_scale': 1000.0, 'excitation': 'square_sine',
              'A11': [[0, 1], [0.4084, 0.0943]], 'B11': [0.1589, 0.2581], 'C1': [1, 0],
              'backlash': (1.0, 0.9895, 0.1119, 0.1486),
              'A22': [[0, 1], [0.4981, 0.4771]], 'B22': [1, 0.63], 'C2': [1, 0],
              'x0': [0, 0, 0, 0]},
    'paper_sim': {'sample_time': 0.1, 'velocity_scale': 1.0, 'excitation': 'sine',
                  'A11': [[0.25, 0], [0.1, 0.75]], 'B11': [0.05, 0], 'C1': [0.4, 0.5],
                  'backlash': (0.8, 1.0, 0.01, 0.03),
                  'A22': [[0.5, 0], [0.3, 0.4]], 'B22': [0.9, 0], 'C2': [0.3, 0.2],
                  'x0': [0.5, 0.5, 0.5, 0.5]},
}


@pytest.mark.parametrize('name', sorted(EXPECTED_BUILTINS))
def test_builtin_models_match_design(name: str) -> None:
    m = load_model(name)
    want = EXPECTED_BUILTINS[name]
    assert m.name == name
    assert (m.sample_time, m.velocity_scale, m.excitation) == (
        want['sample_time'], want['velocity_scale'], want['excitation'])
    for key in ('A11', 'B11', 'C1', 'A22', 'B22', 'C2', 'x0'):
        np.testing.assert_array_equal(getattr(m, key), want[key], err_msg=key)
    bl = m.backlash
    assert (bl.m1, bl.m2, bl.D1, bl.D2) == want['backlash']
    np.testing.assert_array_equal(m.P0, 1e6 * np.eye(4))
    if name == 'paper_sim':
        np.testing.assert_array_equal(m.Q, 0.005 * np.eye(4))
        assert m.R == 0.0002


def _same_model(a: SandwichModel, b: SandwichModel) -> None:
    assert a.to_dict() == b.to_dict()
    for key in ('A', 'A_kf', 'B', 'C', 'Q', 'P0', 'x0'):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert (a.name, a.R, a.backlash, a.sample_time, a.velocity_scale, a.excitation) == (
        b.name, b.R, b.backlash, b.sample_time, b.velocity_scale, b.excitation)


@pytest.mark.parametrize('name', BUILTIN_MODELS)
def test_builtin_models_round_trip(tmp_path, name: str) -> None:
    m = load_model(name)
    _same_model(m, model_from_dict(m.to_dict()))
    # and through a YAML file, loaded by path
    path = _write(tmp_path, m.to_dict(), f'{name}_copy.yaml')
    _same_model(m, load_model(path))
    _same_model(m, load_model(tmp_path / f'{name}_copy.yaml'))   # a Path works too


def test_with_noise_and_replace_validate() -> None:
    m = load_model('xaxis')
    m2 = m.with_noise(Q=[1e-3, 2e-3, 3e-3, 4e-3], R=5e-2)
    np.testing.assert_array_equal(m2.Q, np.diag([1e-3, 2e-3, 3e-3, 4e-3]))
    assert m2.R == 5e-2
    np.testing.assert_array_equal(m.Q, 1e-4 * np.eye(4))       # the original is unchanged
    with pytest.raises(ModelError, match=r'noise\.R: expected a finite number > 0'):
        m.with_noise(R=0.0)
    with pytest.raises(ModelError, match=r'noise\.Q: expected positive semi-definite'):
        m.with_noise(Q=-1.0)
    with pytest.raises(ModelError, match=r'L2\.B: expected shape \(2,\), found \(3,\)'):
        m.replace(B22=np.ones(3))


@pytest.mark.parametrize('name', BUILTIN_MODELS)
def test_every_builtin_model_loads_and_round_trips(name: str) -> None:
    m = load_model(name)
    assert m.name == name
    again = model_from_dict(m.to_dict())
    for key in ('A11', 'B11', 'C1', 'A22', 'B22', 'C2', 'Q', 'P0', 'x0'):
        np.testing.assert_array_equal(getattr(again, key), getattr(m, key))
    assert again.backlash == m.backlash
