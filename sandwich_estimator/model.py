"""The backlash sandwich model L1 → backlash → L2 (numpy only, no ROS).

Li, Tan, Dong, Li (2016), eq. (1)–(12)::

    x1[k+1] = A11 x1[k] + B11 u[k],   o[k] = C1 x1[k]                (1)
    x2[k+1] = A22 x2[k] + B22 v[k],   y[k] = C2 x2[k]                (2)
    v[k]    = Bl(o[k], o[k−1], v[k−1])                               (3)–(7)
    x[k+1]  = A_i x[k] + B u[k] + η_i + w[k],  y[k] = C x[k] + r[k]  (12)

The zone index ``i`` is the paper's: 1 up-linear, 2 memory, 3 down-linear.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import ModelError

ZONE_UP = 1
ZONE_MEMORY = 2
ZONE_DOWN = 3
ZONES = (ZONE_UP, ZONE_MEMORY, ZONE_DOWN)

BUILTIN_MODELS = ('xaxis', 'paper_sim', 'motor1_load3', 'motor3_load2')
EXCITATIONS = ('square_sine', 'sine')


@dataclass(frozen=True)
class Backlash:
    """Backlash with slopes ``m1`` (up) and ``m2`` (down), widths ``D1``, ``D2``."""

    m1: float
    m2: float
    D1: float
    D2: float

    def __post_init__(self) -> None:
        for key in ('m1', 'm2', 'D1', 'D2'):
            value = getattr(self, key)
            f = _finite(value)
            if f is None or not f > 0:
                msg = f'backlash.{key}: expected a finite number > 0, found {_brief(value)}'
                raise ModelError(msg)

    def step(self, o: float, o_prev: float, v_prev: float) -> tuple[int, float]:
        """Zone and output ``(i, v[k])`` for input ``o[k]`` (DESIGN §1, eq. 3–7)."""
        return backlash_step(o, o_prev, v_prev, self.m1, self.m2, self.D1, self.D2)


def backlash_step(
    o: float, o_prev: float, v_prev: float, m1: float, m2: float, D1: float, D2: float
) -> tuple[int, float]:
    """The backlash rule of DESIGN §1 as a plain function.

    zone 1 (up):     o > v[k−1]/m1 + D1 and Δo ≥ 0  →  v = m1 (o − D1)
    zone 3 (down):   o < v[k−1]/m2 − D2 and Δo < 0  →  v = m2 (o + D2)
    zone 2 (memory): otherwise                       →  v = v[k−1]
    """
    d_o = o - o_prev
    if o > v_prev / m1 + D1 and d_o >= 0.0:
        return ZONE_UP, m1 * (o - D1)
    if o < v_prev / m2 - D2 and d_o < 0.0:
        return ZONE_DOWN, m2 * (o + D2)
    return ZONE_MEMORY, v_prev


def _brief(value: Any, limit: int = 200) -> str:
    """``repr(value)``, cut to ``limit`` characters (error messages stay one short line)."""
    text = repr(value)
    return text if len(text) <= limit else f'{text[:limit]}… ({len(text)} characters)'


def _finite(value: Any) -> float | None:
    """``float(value)`` for a real number (not a bool) that is finite as a float, else None
    (an int beyond the float range included)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        f = float(value)
    except (OverflowError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _as_matrix(value: Any, key: str, shape: tuple[int | None, int | None]) -> np.ndarray:
    """A finite float matrix of the given shape (None = any), or a ModelError naming ``key``."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError, RecursionError) as err:
        msg = f'{key}: expected a numeric matrix, found {_brief(value)}'
        raise ModelError(msg) from err
    if arr.ndim == 1 and shape[0] is not None and shape[0] == 1 and shape[1] is not None:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or any(s is not None and s != f for s, f in zip(shape, arr.shape)):
        want = 'x'.join('n' if s is None else str(s) for s in shape)
        msg = f'{key}: expected shape {want}, found {arr.shape if arr.ndim != 0 else "a scalar"}'
        raise ModelError(msg)
    if not np.all(np.isfinite(arr)):
        msg = f'{key}: expected finite values, found {_brief(arr.tolist())}'
        raise ModelError(msg)
    return arr


def _as_vector(value: Any, key: str, n: int | None = None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError, RecursionError) as err:
        msg = f'{key}: expected a list of numbers, found {_brief(value)}'
        raise ModelError(msg) from err
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n) or arr.shape[0] == 0:
        want = f'({n},)' if n is not None else '(n,) with n ≥ 1'
        msg = f'{key}: expected shape {want}, found {arr.shape if arr.ndim != 0 else "a scalar"}'
        raise ModelError(msg)
    if not np.all(np.isfinite(arr)):
        msg = f'{key}: expected finite values, found {_brief(arr.tolist())}'
        raise ModelError(msg)
    return arr


def covariance_matrix(value: Any, key: str, n: int, *, definite: bool = False) -> np.ndarray:
    """A covariance from a scalar (·I), a diagonal list, or a full n×n matrix.

    Checked symmetric (to 1e-9 relative) and positive semi-definite (or definite).
    """
    if isinstance(value, bool):
        msg = f'{key}: expected a number, a list of {n} or a {n}x{n} matrix, found {value!r}'
        raise ModelError(msg)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError, RecursionError) as err:
        msg = (f'{key}: expected a number, a list of {n} or a {n}x{n} matrix, '
               f'found {_brief(value)}')
        raise ModelError(msg) from err
    if arr.ndim == 0:
        mat = float(arr) * np.eye(n)
    elif arr.ndim == 1 and arr.shape[0] == n:
        mat = np.diag(arr)
    elif arr.ndim == 2 and arr.shape == (n, n):
        mat = arr.copy()
    else:
        msg = f'{key}: expected a number, a list of {n} or a {n}x{n} matrix, found shape {arr.shape}'
        raise ModelError(msg)
    if not np.all(np.isfinite(mat)):
        msg = f'{key}: expected finite values, found {_brief(np.asarray(value).tolist())}'
        raise ModelError(msg)
    scale = max(float(np.max(np.abs(mat))), 1e-300)
    if np.max(np.abs(mat - mat.T)) > 1e-9 * scale:
        msg = f'{key}: expected a symmetric matrix, found {_brief(mat.tolist())}'
        raise ModelError(msg)
    mat = 0.5 * (mat + mat.T)
    smallest = float(np.min(np.linalg.eigvalsh(mat)))
    if definite and smallest <= 0.0:
        msg = f'{key}: expected positive definite, found smallest eigenvalue {smallest:.3g}'
        raise ModelError(msg)
    if smallest < -1e-12 * scale:
        msg = f'{key}: expected positive semi-definite, found smallest eigenvalue {smallest:.3g}'
        raise ModelError(msg)
    return mat


@dataclass(frozen=True, eq=False)
class SandwichModel:
    """A validated sandwich model: L1 (A11, B11, C1), backlash, L2 (A22, B22, C2), noise, start.

    All shapes are checked when built; ``Q`` and ``P0`` are full n×n matrices, ``R`` a scalar.
    """

    name: str
    sample_time: float
    velocity_scale: float
    A11: np.ndarray
    B11: np.ndarray
    C1: np.ndarray
    backlash: Backlash
    A22: np.ndarray
    B22: np.ndarray
    C2: np.ndarray
    Q: np.ndarray
    R: float
    x0: np.ndarray
    P0: np.ndarray
    excitation: str = 'square_sine'
    # Derived whole-system matrices (eq. 9–11), filled in __post_init__.
    A: np.ndarray = field(init=False, repr=False)
    A_kf: np.ndarray = field(init=False, repr=False)
    B: np.ndarray = field(init=False, repr=False)
    C: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n1 = self.A11.shape[0]
        n2 = self.A22.shape[0]
        n = n1 + n2
        checks = [
            ('L1.A', self.A11, (n1, n1)),
            ('L1.B', self.B11, (n1,)),
            ('L1.C', self.C1, (n1,)),
            ('L2.A', self.A22, (n2, n2)),
            ('L2.B', self.B22, (n2,)),
            ('L2.C', self.C2, (n2,)),
            ('initial.x', self.x0, (n,)),
            ('noise.Q', self.Q, (n, n)),
            ('initial.P', self.P0, (n, n)),
        ]
        for key, arr, shape in checks:
            if arr.shape != shape:
                msg = f'{key}: expected shape {shape}, found {arr.shape}'
                raise ModelError(msg)
        for key, value in (('sample_time', self.sample_time), ('velocity_scale', self.velocity_scale),
                           ('noise.R', self.R)):
            if not (math.isfinite(value) and value > 0):
                msg = f'{key}: expected a finite number > 0, found {value!r}'
                raise ModelError(msg)
        if self.excitation not in EXCITATIONS:
            msg = f'excitation: expected one of {", ".join(EXCITATIONS)}, found {self.excitation!r}'
            raise ModelError(msg)
        bl = self.backlash
        A = np.zeros((4, n, n))  # index 0: unused; 1, 2, 3: the zones
        for i, a21 in ((ZONE_UP, bl.m1 * np.outer(self.B22, self.C1)),  # A21_1 = m1 B22 C1
                       (ZONE_MEMORY, np.zeros((n2, n1))),               # A21_2 = 0
                       (ZONE_DOWN, bl.m2 * np.outer(self.B22, self.C1))):  # A21_3 = m2 B22 C1
            A[i, :n1, :n1] = self.A11
            A[i, n1:, :n1] = a21
            A[i, n1:, n1:] = self.A22
        A_kf = A[ZONE_UP].copy()
        A_kf[n1:, :n1] = np.outer(self.B22, self.C1)   # conventional KF: v = o, A21 = B22 C1
        for arr in (A, A_kf):
            arr.setflags(write=False)
        object.__setattr__(self, 'A', A)
        object.__setattr__(self, 'A_kf', A_kf)
        B = np.concatenate([self.B11, np.zeros(n2)])    # B = [B11; 0]
        C = np.concatenate([np.zeros(n1), self.C2])     # C = [0, C2]
        for arr in (B, C, self.A11, self.B11, self.C1, self.A22, self.B22, self.C2,
                    self.Q, self.x0, self.P0):
            arr.setflags(write=False)
        object.__setattr__(self, 'B', B)
        object.__setattr__(self, 'C', C)

    @property
    def n1(self) -> int:
        return int(self.A11.shape[0])

    @property
    def n2(self) -> int:
        return int(self.A22.shape[0])

    @property
    def n(self) -> int:
        return self.n1 + self.n2

    @property
    def state_names(self) -> list[str]:
        return [f'x1{j + 1}' for j in range(self.n1)] + [f'x2{j + 1}' for j in range(self.n2)]

    def A_zone(self, zone: int) -> np.ndarray:
        """A_i = [[A11, 0], [A21_i, A22]] (eq. 10)."""
        if zone not in ZONES:
            msg = f'zone: expected 1, 2 or 3, found {zone!r}'
            raise ValueError(msg)
        return self.A[zone]

    def eta(self, zone: int, v_prev: float) -> np.ndarray:
        """η_1 = [0; −m1 D1 B22], η_2 = [0; B22 v[k−1]], η_3 = [0; m2 D2 B22] (eq. 11)."""
        out = np.zeros(self.n)
        out[self.n1:] = self.B22 * self.eta_scale(zone, v_prev)
        return out

    def eta_scale(self, zone: int, v_prev: float) -> float:
        """The scalar c with η_i = [0; B22 c]."""
        bl = self.backlash
        if zone == ZONE_UP:
            return -bl.m1 * bl.D1
        if zone == ZONE_MEMORY:
            return v_prev
        if zone == ZONE_DOWN:
            return bl.m2 * bl.D2
        msg = f'zone: expected 1, 2 or 3, found {zone!r}'
        raise ValueError(msg)

    def with_noise(self, *, Q: Any = None, R: float | None = None) -> SandwichModel:
        """A copy with other noise (Q as scalar, diagonal or matrix)."""
        return self.replace(
            Q=self.Q if Q is None else covariance_matrix(Q, 'noise.Q', self.n),
            R=self.R if R is None else _positive(R, 'noise.R'),
        )

    def replace(self, **changes: Any) -> SandwichModel:
        fields = {k: getattr(self, k) for k in (
            'name', 'sample_time', 'velocity_scale', 'A11', 'B11', 'C1', 'backlash',
            'A22', 'B22', 'C2', 'Q', 'R', 'x0', 'P0', 'excitation')}
        fields.update(changes)
        return SandwichModel(**fields)

    def to_dict(self) -> dict[str, Any]:
        """The DESIGN §4 schema, ready for yaml.safe_dump."""
        bl = self.backlash
        return {
            'name': self.name,
            'sample_time': self.sample_time,
            'velocity_scale': self.velocity_scale,
            'L1': {'A': self.A11.tolist(), 'B': self.B11.tolist(), 'C': self.C1.tolist()},
            'backlash': {'m1': bl.m1, 'm2': bl.m2, 'D1': bl.D1, 'D2': bl.D2},
            'L2': {'A': self.A22.tolist(), 'B': self.B22.tolist(), 'C': self.C2.tolist()},
            'noise': {'Q': self.Q.tolist(), 'R': self.R},
            'initial': {'x': self.x0.tolist(), 'P': self.P0.tolist()},
            'excitation': self.excitation,
        }


def _positive(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        msg = f'{key}: expected a number > 0, found {_brief(value)}'
        raise ModelError(msg)
    f = _finite(value)
    if f is None or not f > 0:
        msg = f'{key}: expected a finite number > 0, found {_brief(value)}'
        raise ModelError(msg)
    return f


#: the keys each section of a model file may hold (DESIGN §4)
_SECTION_KEYS = {'L1': ('A', 'B', 'C'), 'L2': ('A', 'B', 'C'),
                 'backlash': ('m1', 'm2', 'D1', 'D2'), 'noise': ('Q', 'R'), 'initial': ('x', 'P')}


def _check_keys(sec: Mapping[str, Any], key: str) -> None:
    """A misspelt key inside a section is an error, not silently ignored."""
    known = _SECTION_KEYS[key]
    unknown = sorted(set(map(str, sec)) - set(known))
    if unknown:
        msg = f'{key}.{unknown[0]}: unknown key (expected {", ".join(known)})'
        raise ModelError(msg)


def _section(data: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    if key not in data:
        msg = f'{key}: missing'
        raise ModelError(msg)
    sec = data[key]
    if not isinstance(sec, Mapping):
        msg = f'{key}: expected a mapping, found {type(sec).__name__}'
        raise ModelError(msg)
    _check_keys(sec, key)
    return sec


def _get(sec: Mapping[str, Any], prefix: str, key: str) -> Any:
    if key not in sec:
        msg = f'{prefix}.{key}: missing'
        raise ModelError(msg)
    return sec[key]


def model_from_dict(data: Any, *, default_name: str = 'model') -> SandwichModel:
    """Build and validate a model from the DESIGN §4 mapping; errors name the key."""
    if not isinstance(data, Mapping):
        msg = f'model: expected a mapping at the top level, found {type(data).__name__}'
        raise ModelError(msg)
    known = {'name', 'sample_time', 'velocity_scale', 'L1', 'backlash', 'L2', 'noise',
             'initial', 'excitation'}
    unknown = sorted(set(map(str, data)) - known)
    if unknown:
        msg = f'{unknown[0]}: unknown key (expected {", ".join(sorted(known))})'
        raise ModelError(msg)
    l1 = _section(data, 'L1')
    l2 = _section(data, 'L2')
    A11 = _as_matrix(_get(l1, 'L1', 'A'), 'L1.A', (None, None))
    if A11.shape[0] != A11.shape[1] or A11.shape[0] == 0:
        msg = f'L1.A: expected a square matrix, found shape {A11.shape}'
        raise ModelError(msg)
    n1 = A11.shape[0]
    A22 = _as_matrix(_get(l2, 'L2', 'A'), 'L2.A', (None, None))
    if A22.shape[0] != A22.shape[1] or A22.shape[0] == 0:
        msg = f'L2.A: expected a square matrix, found shape {A22.shape}'
        raise ModelError(msg)
    n2 = A22.shape[0]
    n = n1 + n2
    bl = _section(data, 'backlash')
    backlash = Backlash(**{k: _positive(_get(bl, 'backlash', k), f'backlash.{k}')
                           for k in ('m1', 'm2', 'D1', 'D2')})
    noise = _section(data, 'noise')
    initial = data.get('initial', {'x': [0.0] * n, 'P': 1.0e6})
    if not isinstance(initial, Mapping):
        msg = f'initial: expected a mapping, found {type(initial).__name__}'
        raise ModelError(msg)
    _check_keys(initial, 'initial')
    name = data.get('name', default_name)
    if not isinstance(name, str) or not name:
        msg = f'name: expected a non-empty string, found {_brief(name)}'
        raise ModelError(msg)
    excitation = data.get('excitation', 'square_sine')
    if not isinstance(excitation, str):
        msg = f'excitation: expected one of {", ".join(EXCITATIONS)}, found {_brief(excitation)}'
        raise ModelError(msg)
    return SandwichModel(
        name=name,
        sample_time=_positive(data['sample_time'] if 'sample_time' in data
                              else _missing('sample_time'), 'sample_time'),
        velocity_scale=_positive(data.get('velocity_scale', 1.0), 'velocity_scale'),
        A11=A11,
        B11=_as_vector(_get(l1, 'L1', 'B'), 'L1.B', n1),
        C1=_as_vector(_get(l1, 'L1', 'C'), 'L1.C', n1),
        backlash=backlash,
        A22=A22,
        B22=_as_vector(_get(l2, 'L2', 'B'), 'L2.B', n2),
        C2=_as_vector(_get(l2, 'L2', 'C'), 'L2.C', n2),
        Q=covariance_matrix(_get(noise, 'noise', 'Q'), 'noise.Q', n),
        R=_positive(_get(noise, 'noise', 'R'), 'noise.R'),
        x0=_as_vector(initial.get('x', [0.0] * n), 'initial.x', n),
        P0=covariance_matrix(initial.get('P', 1.0e6), 'initial.P', n, definite=True),
        excitation=excitation,
    )


def _missing(key: str) -> Any:
    msg = f'{key}: missing'
    raise ModelError(msg)


MAX_MODEL_FILE_BYTES = 1 << 20
#: a model file's YAML, expanded (every alias counted as a copy of what it names), may hold
#: at most this many nodes, nested at most this deep; a model of order 20 needs about 1 000
MAX_MODEL_NODES = 100_000
MAX_MODEL_DEPTH = 32


def _check_node_graph(root: yaml.Node) -> None:
    """Refuse a composed YAML graph whose expansion would be large (an alias bomb, "billion
    laughs": ``yaml.safe_load`` builds shared objects, but every consumer expands them),
    recursive (an alias inside what it names) or deeply nested, before anything is built.

    One iterative pass over the distinct nodes: expanded size = 1 + Σ children's sizes.
    """
    size: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, int, bool]] = [(root, 1, False)]
    while stack:
        node, depth, done = stack.pop()
        key = id(node)
        kids: list[yaml.Node] = []
        if isinstance(node, yaml.SequenceNode):
            kids = list(node.value)
        elif isinstance(node, yaml.MappingNode):
            kids = [item for pair in node.value for item in pair]
        if done:
            on_path.discard(key)
            total = 1 + sum(size[id(k)] for k in kids)
            if total > MAX_MODEL_NODES:
                msg = (f'YAML expands to more than {MAX_MODEL_NODES} nodes (anchors and '
                       'aliases used as an alias bomb?)')
                raise ModelError(msg)
            size[key] = total
            continue
        if key in size:
            continue
        if key in on_path:
            msg = 'YAML alias refers to a node that contains it (a recursive structure)'
            raise ModelError(msg)
        if depth > MAX_MODEL_DEPTH:
            msg = f'YAML nested deeper than {MAX_MODEL_DEPTH} levels'
            raise ModelError(msg)
        on_path.add(key)
        stack.append((node, depth, True))
        stack.extend((k, depth + 1, False) for k in kids if id(k) not in size)


def _flow_depth(text: str) -> int:
    """The deepest run of open flow brackets (``[``, ``{``) in the text, wherever they stand.

    A cheap look before parsing: the YAML scanner takes seconds on 10⁵ nested brackets
    (about 3 s at 2·10⁵, far longer under a memory tracer), the composer then fails anyway.
    Brackets in comments or strings count too; balanced ones change nothing.
    """
    depth = top = 0
    for ch in re.sub(r'[^\[\]{}]+', '', text):
        if ch in '[{':
            depth += 1
            top = max(top, depth)
        elif depth:
            depth -= 1
    return top


def _safe_yaml(text: str) -> Any:
    """``yaml.safe_load`` with :func:`_check_node_graph` between composing and building.

    Every failure is a ModelError: YAML errors, python/* tags (the safe loader has no
    constructor for them), integers of more digits than Python converts, nesting deeper
    than the parser's stack.
    """
    if _flow_depth(text) > MAX_MODEL_DEPTH:
        msg = f'YAML nested deeper than {MAX_MODEL_DEPTH} levels'
        raise ModelError(msg)
    loader = yaml.SafeLoader(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError as err:
            msg = 'YAML nested too deeply to parse'
            raise ModelError(msg) from err
        if node is None:
            return None
        _check_node_graph(node)
        try:
            return loader.construct_document(node)
        except (ValueError, OverflowError, RecursionError) as err:
            if isinstance(err, yaml.YAMLError):
                raise
            msg = f'YAML value cannot be read: {err}'
            raise ModelError(msg) from err
    finally:
        loader.dispose()


def load_model(name_or_path: str | Path) -> SandwichModel:
    """A built-in model by name (``xaxis``, ``paper_sim``) or a model YAML file by path.

    The file is parsed with the safe loader (no Python object tags), at most
    :data:`MAX_MODEL_FILE_BYTES` long, and its node graph checked before anything is built
    (:func:`_check_node_graph`: alias bombs, recursive aliases, deep nesting are refused).
    """
    text: str
    source: str
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_MODELS:
        source = f'built-in model {name_or_path!r}'
        text = resources.files('sandwich_estimator').joinpath(
            'models', f'{name_or_path}.yaml').read_text(encoding='utf-8')
    else:
        path = Path(name_or_path)
        source = str(path)
        if not path.is_file():
            hint = f' (built-in models: {", ".join(BUILTIN_MODELS)})'
            msg = f'{path}: no such model file or built-in model{hint}'
            raise ModelError(msg)
        if path.stat().st_size > MAX_MODEL_FILE_BYTES:
            msg = f'{path}: model file larger than {MAX_MODEL_FILE_BYTES} bytes'
            raise ModelError(msg)
        try:
            text = path.read_text(encoding='utf-8')
        except (OSError, UnicodeDecodeError) as err:
            msg = f'{path}: cannot read model file: {err}'
            raise ModelError(msg) from err
    try:
        data = _safe_yaml(text)
    except yaml.YAMLError as err:
        msg = f'{source}: not valid YAML: {err}'.replace('\n', ' ')
        raise ModelError(msg) from err
    except ModelError as err:
        msg = f'{source}: {err}'.replace('\n', ' ')
        raise ModelError(msg) from err
    default_name = Path(str(name_or_path)).stem
    try:
        return model_from_dict(data, default_name=default_name)
    except ModelError as err:
        msg = f'{source}: {err}'
        raise ModelError(msg) from err


def excitation_input(kind: str, samples: int) -> np.ndarray:
    """The paper's inputs (DESIGN §3), samples 0 … samples−1; see :func:`excitation_sample`.

    Computed sample by sample with ``math.sin`` so a live simulator that calls
    :func:`excitation_sample` produces bit-identical inputs.
    """
    if kind not in EXCITATIONS:
        msg = f'excitation: expected one of {", ".join(EXCITATIONS)}, found {kind!r}'
        raise ValueError(msg)
    return np.array([excitation_sample(kind, k) for k in range(samples)], dtype=float)


def excitation_sample(kind: str, k: int) -> float:
    """Sample k of the paper's inputs (DESIGN §3).

    ``sine``:        u_k = 5 sin(0.05 k)
    ``square_sine``: u_k = −0.02005 + 0.6 s_k + 0.47305 sin(2π k / 50),
                     s_k = +1 if k mod 250 < 125 else −1
    """
    if kind == 'sine':
        return 5.0 * math.sin(0.05 * k)
    if kind == 'square_sine':
        s = 1.0 if k % 250 < 125 else -1.0
        return -0.02005 + 0.6 * s + 0.47305 * math.sin(2.0 * math.pi * k / 50.0)
    msg = f'excitation: expected one of {", ".join(EXCITATIONS)}, found {kind!r}'
    raise ValueError(msg)


def random_model(n1: int, n2: int, seed: int = 0) -> SandwichModel:
    """A stable random sandwich model of the given orders: dense subsystems (spectral radius
    0.8), for the benchmark's order sweep and the C loop's self-check at those orders."""
    rng = np.random.default_rng(seed)

    def stable(n: int) -> np.ndarray:
        A = rng.normal(size=(n, n))
        return A * 0.8 / max(1e-9, float(np.max(np.abs(np.linalg.eigvals(A)))))

    n = n1 + n2
    return SandwichModel(
        name=f'random_{n1}x{n2}', sample_time=0.01, velocity_scale=1.0,
        A11=stable(n1), B11=rng.normal(size=n1), C1=rng.normal(size=n1) / math.sqrt(n1),
        backlash=Backlash(1.0, 0.9, 0.1, 0.12), A22=stable(n2), B22=rng.normal(size=n2),
        C2=rng.normal(size=n2), Q=1e-4 * np.eye(n), R=1e-3, x0=np.zeros(n), P0=np.eye(n))
