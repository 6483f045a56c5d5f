"""Node parameters: declared with descriptors, validated through the core configuration objects.

Each node lists its parameters as :class:`ParamSpec` rows (type from the default, range or
choices, description, read-only where a change needs a restart). :func:`declare` declares
them and raises :class:`~sandwich_estimator.errors.ConfigError` on a bad start-up value;
:func:`on_set_callback` refuses a bad run-time value with a reason. Both end in the same
builder (:func:`estimator_settings`, :func:`simulator_settings`), which goes through
``load_model``, ``FilterConfig``, ``PipelineConfig`` and ``covariance_matrix``, so a ROS
parameter, a YAML file and the command line are checked by the same code.

A value of 0 for ``q`` or ``r`` means "the model's noise" (``noise.Q``, ``noise.R``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterException, ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..errors import ConfigError, ModelError
from ..filters import PRACTICAL, FilterConfig
from ..model import EXCITATIONS, SandwichModel, covariance_matrix, load_model
from ..pipeline import PipelineConfig
from ..topics import DEFAULT_JOINT

ParamValue = bool | int | float | str

_TYPE_NAMES = {bool: 'a bool', int: 'an integer', float: 'a double', str: 'a string'}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: name, default (which fixes the type), description, limits."""

    name: str
    default: ParamValue
    description: str
    read_only: bool = False
    low: float | None = None        #: inclusive range, numbers only
    high: float | None = None
    choices: tuple[str, ...] = ()   #: allowed strings
    nonempty: bool = False          #: a string that must not be empty

    @property
    def type(self) -> type:
        return type(self.default)

    def _range(self) -> str:
        fmt = (lambda v: str(int(v))) if self.type is int else (lambda v: f'{v:g}')
        return f'{fmt(self.low)} … {fmt(self.high)}'

    def constraints(self) -> str:
        parts = []
        if self.low is not None and self.high is not None:
            parts.append(self._range())
        if self.choices:
            parts.append('one of: ' + ', '.join(self.choices))
        if self.nonempty:
            parts.append('non-empty')
        if self.read_only:
            parts.append('read-only (set at start-up)')
        return '; '.join(parts)

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(description=self.description, read_only=self.read_only,
                                additional_constraints=self.constraints())
        if self.low is not None and self.high is not None:
            if self.type is float:
                d.floating_point_range = [FloatingPointRange(
                    from_value=float(self.low), to_value=float(self.high), step=0.0)]
            elif self.type is int:
                d.integer_range = [IntegerRange(
                    from_value=int(self.low), to_value=int(self.high), step=1)]
        return d

    def check(self, value: Any) -> str | None:
        """Why ``value`` is not acceptable (type, range, choices), else None."""
        want = self.type
        if type(value) is not want:
            hint = f' (write {value}.0)' if want is float and type(value) is int else ''
            return (f'{self.name}: expected {_TYPE_NAMES[want]}, found '
                    f'{_TYPE_NAMES.get(type(value), type(value).__name__)} {value!r}{hint}')
        number = cast(float, value)
        in_range = (self.low is None or self.high is None or want not in (int, float)
                    or (math.isfinite(number) and self.low <= number <= self.high))
        if not in_range:
            return f'{self.name}: expected {self._range()}, found {value!r}'
        if self.choices and value not in self.choices:
            return f'{self.name}: expected one of {", ".join(self.choices)}, found {value!r}'
        if self.nonempty and not value:
            return f'{self.name}: expected a non-empty string, found {value!r}'
        return None


# --------------------------------------------------------------------------- the tables

#: what the estimator node's ``filter`` accepts: every practical estimator and the pf
NODE_FILTERS: tuple[str, ...] = (*PRACTICAL, 'pf')
#: the node's default filter: the most accurate one that keeps up with the rig's 50 Hz
#: (issue 7; about 50 µs per sample with its C step, 0.5 ms with the numpy one)
DEFAULT_FILTER = 'imm'

ESTIMATOR_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec('model', 'xaxis', 'Built-in model (xaxis, paper_sim) or the path of a model '
              'YAML file (DESIGN §4).', read_only=True, nonempty=True),
    ParamSpec('joint', DEFAULT_JOINT, 'The joint picked by name from joint_states.',
              read_only=True, nonempty=True),
    ParamSpec('filter', DEFAULT_FILTER, f'Estimator, one of {", ".join(NODE_FILTERS)}. '
              'imm (the default: the most accurate filter that keeps up with the sample rate, '
              'about 50 us per sample, 0.5 ms without a C compiler) mixes the three zone models and publishes '
              '~/zone_probabilities; mkf is the switched model with an update on every '
              'sample, mkf_paper the update gated as printed (eq. 14), kf the conventional '
              'filter (backlash ignored; it has no zone and publishes ~/zone 0), mkf_aug the '
              'MKF with v[k-1] as a state, pf the particle filter (the near-optimal yardstick, '
              'with its 10000 particles, about 1 ms per sample, as offline; publishes '
              '~/zone_probabilities).',
              read_only=True, choices=NODE_FILTERS),
    ParamSpec('q', 0.0, "Filter process noise Q = q·I; 0 takes the model's noise.Q.",
              read_only=True, low=0.0, high=1.0e6),
    ParamSpec('r', 0.0, "Filter measurement noise R in model units²; 0 takes the model's "
              'noise.R.', read_only=True, low=0.0, high=1.0e6),
    ParamSpec('gap_factor', 1.5, 'A stamp step above gap_factor sample times (> 1) counts as '
              'lost samples, filled with predict steps holding the last input.',
              low=1.0, high=1000.0),
    ParamSpec('max_fill', 1000, 'At most this many predict steps fill a gap; a longer '
              'silence re-initialises the filter.', low=0, high=1_000_000),
    ParamSpec('qos', 'reliable', 'QoS of the joint_states subscription: reliable (KEEP_LAST, '
              'qos_depth deep) or sensor_data (best effort, depth 5).',
              read_only=True, choices=('reliable', 'sensor_data')),
    ParamSpec('qos_depth', 1000, 'History depth of the reliable joint_states subscription and '
              'of the published topics.', read_only=True, low=1, high=100_000),
    ParamSpec('diagnostics_period', 1.0, 'Seconds between /diagnostics messages.',
              low=0.1, high=3600.0),
    ParamSpec('stale_timeout', 2.0, 'Seconds without a sample, on the node clock (sim time '
              'with use_sim_time), before /diagnostics reports STALE; a diagnostics period '
              'without samples before that is WARN.', low=0.1, high=3600.0),
    ParamSpec('nis_gate', 0.0, 'Innovation gate on nu^2/S: a sample above it is an outlier, '
              'taken as predict-only (8.81 = chi2(1) 99.7 %); 0: no gate.',
              read_only=True, low=0.0, high=1.0e6),
    ParamSpec('gate_limit', 50, 'After this many outliers in a row the filter is taken to be '
              'wrong: P is inflated so that the sample passes the gate, and it is used '
              '(counted as inflations).', read_only=True, low=1, high=1_000_000),
    ParamSpec('psd_every', 16, 'Every this many steps P must pass a Cholesky test of positive '
              'semi-definiteness (else the filter is re-initialised, unhealthy); 0: never.',
              read_only=True, low=0, high=1_000_000),
    ParamSpec('backward_restart', 1.0, 'Seconds: a backward jump of the node clock by more than '
              'this (a looped bag under use_sim_time), or samples stamped more than this before '
              'the last one (three in a row, each later than the one before), start a new '
              'timeline: the filter is re-initialised and those samples taken; smaller steps '
              'back are old samples, dropped. 0: never (every earlier stamp is dropped).',
              read_only=True, low=0.0, high=1.0e6),
)

#: simulator excitations: the model's own, the two of DESIGN §3, or a drive_voltage topic
SIM_EXCITATIONS = ('model', *EXCITATIONS, 'topic')

SIMULATOR_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec('model', 'xaxis', 'Built-in model (xaxis, paper_sim) or the path of a model '
              'YAML file (DESIGN §4).', read_only=True, nonempty=True),
    ParamSpec('joint', DEFAULT_JOINT, 'Joint name written into joint_states.', nonempty=True),
    ParamSpec('excitation', 'model', "Drive voltage: model (the model's excitation), "
              'square_sine (the rig, DESIGN §3), sine (the paper\'s simulation) or topic (the '
              'latest std_msgs/Float64 on drive_voltage, 0 V until one arrives).',
              read_only=True, choices=SIM_EXCITATIONS),
    ParamSpec('q', 0.0, "Process noise Q = q·I of the plant; 0 takes the model's noise.Q.",
              read_only=True, low=0.0, high=1.0e6),
    ParamSpec('r', 0.0, "Measurement noise R of the plant in model units²; 0 takes the "
              "model's noise.R.", read_only=True, low=0.0, high=1.0e6),
    ParamSpec('seed', 0, 'Seed of the plant noise (numpy default_rng).',
              read_only=True, low=0, high=2**31 - 1),
    ParamSpec('speed_factor', 1.0, 'Samples are published speed_factor times faster than '
              'the sample time; stamps still step by the sample time.', low=0.01, high=1000.0),
    ParamSpec('wait_for_subscribers', 0, 'Publish the first sample only once joint_states has '
              'this many subscribers (0: start at once).', low=0, high=1000),
    ParamSpec('wait_for_truth_subscribers', 0, 'And only once each truth/* topic has this '
              'many subscribers (a recorder of the ground truth; 0: do not wait).',
              low=0, high=1000),
)


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class EstimatorSettings:
    """What the estimator node runs with, built from its parameters by :func:`estimator_settings`."""

    model: SandwichModel
    joint: str
    pipeline: PipelineConfig
    qos: str
    qos_depth: int
    diagnostics_period: float
    stale_timeout: float


@dataclass(frozen=True)
class SimulatorSettings:
    """What the simulator node runs with, built by :func:`simulator_settings`."""

    model: SandwichModel
    joint: str
    excitation: str          #: square_sine, sine or topic (``model`` resolved)
    Q: np.ndarray
    R: float
    seed: int
    speed_factor: float
    wait_for_subscribers: int
    wait_for_truth_subscribers: int = 0

    @property
    def timer_period(self) -> float:
        """Wall (or sim) seconds between samples: the sample time over the speed factor."""
        return self.model.sample_time / self.speed_factor


def _checked(specs: Sequence[ParamSpec], values: Mapping[str, Any]) -> None:
    for spec in specs:
        reason = spec.check(values[spec.name])
        if reason:
            raise ConfigError(reason)


def estimator_settings(values: Mapping[str, Any], *,
                       model: SandwichModel | None = None) -> EstimatorSettings:
    """Validate estimator parameter values (``model`` is loaded unless given)."""
    _checked(ESTIMATOR_PARAMETERS, values)
    if model is None:
        model = load_model(values['model'])
    filter_config = FilterConfig(Q=values['q'] or None, R=values['r'] or None)
    filter_config.resolve(model)
    pipeline = PipelineConfig(filter=values['filter'], filter_config=filter_config,
                              gap_factor=values['gap_factor'], max_fill=values['max_fill'],
                              nis_gate=values['nis_gate'] or None,
                              gate_limit=values['gate_limit'], psd_every=values['psd_every'],
                              backward_restart=values['backward_restart'])
    return EstimatorSettings(model=model, joint=values['joint'], pipeline=pipeline,
                             qos=values['qos'], qos_depth=values['qos_depth'],
                             diagnostics_period=values['diagnostics_period'],
                             stale_timeout=values['stale_timeout'])


def simulator_settings(values: Mapping[str, Any], *,
                       model: SandwichModel | None = None) -> SimulatorSettings:
    """Validate simulator parameter values (``model`` is loaded unless given)."""
    _checked(SIMULATOR_PARAMETERS, values)
    if model is None:
        model = load_model(values['model'])
    excitation = model.excitation if values['excitation'] == 'model' else values['excitation']
    try:
        Q = model.Q if values['q'] == 0 else covariance_matrix(values['q'], 'q', model.n)
    except ModelError as err:
        raise ConfigError(str(err)) from err
    R = model.R if values['r'] == 0 else float(values['r'])
    return SimulatorSettings(model=model, joint=values['joint'], excitation=excitation,
                             Q=np.array(Q), R=R, seed=values['seed'],
                             speed_factor=values['speed_factor'],
                             wait_for_subscribers=values['wait_for_subscribers'],
                             wait_for_truth_subscribers=values['wait_for_truth_subscribers'])


# --------------------------------------------------------------------------- rclpy glue


def declare(node: Node, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` (overrides applied); their values, or a ConfigError."""
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            param = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        except (ParameterException, InvalidParameterException) as err:  # type, range, name
            given = _override(node, spec.name)
            reason = None if given is None else spec.check(given.value)
            msg = f'parameter {reason or f"{spec.name}: {_rclpy_reason(err, spec.name)}"}'
            raise ConfigError(msg) from err
        reason = spec.check(param.value)
        if reason:
            msg = f'parameter {reason}'
            raise ConfigError(msg)
        values[spec.name] = param.value
    return values


def _override(node: Node, name: str) -> Parameter | None:
    """The start-up value given for ``name`` (``-p``, a params file, parameter_overrides)."""
    overrides: Mapping[str, Any] = getattr(node, '_parameter_overrides', {}) or {}
    found = overrides.get(name)
    return found if isinstance(found, Parameter) else None


def _rclpy_reason(err: Exception, name: str) -> str:
    text = str(err)
    if 'Reason: ' in text:
        text = text.split('Reason: ', 1)[1]
    suffix = f': {name}'
    return text.removesuffix(suffix)


def unknown_overrides(node: Node, specs: Sequence[ParamSpec]) -> list[str]:
    """Names given to the node (``-p``, ``--params-file``, overrides) that it does not declare."""
    overrides: Mapping[str, Any] = getattr(node, '_parameter_overrides', {}) or {}
    known = {s.name for s in specs} | {'use_sim_time', 'start_type_description_service'}
    return sorted(n for n in overrides if n not in known and not n.startswith('qos_overrides.'))


def on_set_callback(
    specs: Sequence[ParamSpec],
    current: Callable[[], Mapping[str, Any]],
    validate: Callable[[Mapping[str, Any]], Any],
) -> Callable[[list[Parameter]], SetParametersResult]:
    """An ``add_on_set_parameters_callback`` callback: refuse bad values with a reason.

    ``current()`` gives the values now in force; ``validate(candidate)`` raises a
    ConfigError/ModelError for an unacceptable whole set of values.
    """
    by_name = {s.name: s for s in specs}

    def callback(params: list[Parameter]) -> SetParametersResult:
        candidate = dict(current())
        for param in params:
            spec = by_name.get(param.name)
            if spec is None:
                continue
            if spec.read_only:
                return SetParametersResult(
                    successful=False,
                    reason=f'{param.name} is read-only: a change needs a restart of the node')
            reason = spec.check(param.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            candidate[param.name] = param.value
        try:
            validate(candidate)
        except (ConfigError, ModelError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    return callback
