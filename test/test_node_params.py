"""Node parameters: descriptors, refusal of bad values (run time and start-up), start-up errors."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import pytest
import yaml
from _colcon import REPO_ROOT
from rclpy.parameter import Parameter

from sandwich_estimator.errors import SandwichError
from sandwich_estimator.ros.estimator_node import EstimatorNode
from sandwich_estimator.ros.params import ESTIMATOR_PARAMETERS, SIMULATOR_PARAMETERS
from sandwich_estimator.ros.simulator_node import SimulatorNode
from sandwich_estimator.testing.harness import Harness, fresh_domain_id

pytestmark = pytest.mark.ros


class Case(NamedTuple):
    node: str                   # 'estimator' or 'simulator'
    name: str
    wrong_type: Any
    out_of_range: Any
    valid: Any                  # another acceptable value (applied at run time if not read-only)


CASES = [
    Case('estimator', 'model', 5, '', 'paper_sim'),
    Case('estimator', 'joint', 1.5, '', 'y_axis'),
    Case('estimator', 'filter', 3, 'ukf', 'kf'),
    Case('estimator', 'q', 'abc', -1.0, 1e-3),
    Case('estimator', 'r', 'abc', 2e6, 1e-2),
    Case('estimator', 'gap_factor', 'wide', 0.5, 3.0),
    Case('estimator', 'max_fill', 1.5, -1, 10),
    Case('estimator', 'qos', 1, 'best_effort', 'sensor_data'),
    Case('estimator', 'qos_depth', 'deep', 0, 500),
    Case('estimator', 'diagnostics_period', 'often', 0.0, 0.5),
    Case('estimator', 'stale_timeout', True, -1.0, 5.0),
    Case('estimator', 'nis_gate', 'tight', -1.0, 8.81),
    Case('estimator', 'gate_limit', 2.5, 0, 10),
    Case('estimator', 'psd_every', 'often', -1, 4),
    Case('estimator', 'backward_restart', 'soon', -0.5, 5.0),
    Case('simulator', 'model', 5, '', 'paper_sim'),
    Case('simulator', 'joint', 7, '', 'y_axis'),
    Case('simulator', 'excitation', 1, 'chirp', 'sine'),
    Case('simulator', 'q', 'abc', -0.1, 1e-3),
    Case('simulator', 'r', 'abc', -0.1, 1e-2),
    Case('simulator', 'seed', 1.5, -1, 7),
    Case('simulator', 'speed_factor', 'fast', 0.0, 4.0),
    Case('simulator', 'wait_for_subscribers', 0.5, -3, 2),
    Case('simulator', 'wait_for_truth_subscribers', 'all', -1, 1),
]
SPECS = {'estimator': ESTIMATOR_PARAMETERS, 'simulator': SIMULATOR_PARAMETERS}
CLASSES = {'estimator': EstimatorNode, 'simulator': SimulatorNode}


def _case_id(case: Case) -> str:
    return f'{case.node}-{case.name}'


def test_the_table_covers_every_declared_parameter() -> None:
    for node, specs in SPECS.items():
        assert {c.name for c in CASES if c.node == node} == {s.name for s in specs}, node


@pytest.fixture(scope='module')
def nodes() -> Iterator[dict[str, Any]]:
    with Harness(domain_id=fresh_domain_id()) as h:
        yield {'estimator': h.node(EstimatorNode), 'simulator': h.node(SimulatorNode)}


def _spec(case: Case) -> Any:
    return next(s for s in SPECS[case.node] if s.name == case.name)


@pytest.mark.parametrize('case', CASES, ids=_case_id)
def test_descriptor_has_description_limits_and_read_only(nodes: dict[str, Any], case: Case) -> None:
    spec = _spec(case)
    d = nodes[case.node].describe_parameter(case.name)
    assert d.description and d.read_only == spec.read_only
    assert d.additional_constraints
    if isinstance(spec.default, float):
        assert len(d.floating_point_range) == 1
    elif isinstance(spec.default, int):
        assert len(d.integer_range) == 1
    else:
        assert spec.choices or spec.nonempty


@pytest.mark.parametrize('case', CASES, ids=_case_id)
def test_run_time_change_refuses_wrong_type_and_out_of_range(nodes: dict[str, Any],
                                                              case: Case) -> None:
    node = nodes[case.node]
    before = node.get_parameter(case.name).value
    for bad in (case.wrong_type, case.out_of_range):
        result = node.set_parameters([Parameter(case.name, value=bad)])[0]
        assert not result.successful, f'{case.name} = {bad!r} accepted'
        assert result.reason
        if _spec(case).read_only:
            assert 'read-only' in result.reason
        assert node.get_parameter(case.name).value == before
    assert (node.set_parameters([Parameter(case.name, value=case.wrong_type)])[0].reason
            .startswith(('Wrong parameter type', f'{case.name} is read-only',
                         'Trying to set a read-only')))


@pytest.mark.parametrize('case', CASES, ids=_case_id)
def test_start_up_refuses_wrong_type_and_out_of_range(case: Case) -> None:
    with Harness(domain_id=fresh_domain_id()) as h:
        for bad in (case.wrong_type, case.out_of_range):
            with pytest.raises(SandwichError, match=case.name):
                h.node(CLASSES[case.node], params={case.name: bad})
        node = h.node(CLASSES[case.node], params={case.name: case.valid})
        assert node.get_parameter(case.name).value == case.valid


def test_run_time_changes_that_are_allowed_take_effect(nodes: dict[str, Any]) -> None:
    est, sim = nodes['estimator'], nodes['simulator']
    for name, value in (('gap_factor', 3.0), ('max_fill', 10)):
        assert est.set_parameters([Parameter(name, value=value)])[0].successful
    assert est.pipeline.config.gap_factor == 3.0 and est.pipeline.config.max_fill == 10
    assert est.set_parameters([Parameter('diagnostics_period', value=0.5)])[0].successful
    assert est.diag_timer.timer_period_ns == 500_000_000
    # in range for the descriptor but refused by the core's PipelineConfig (gap_factor > 1)
    result = est.set_parameters([Parameter('gap_factor', value=1.0)])[0]
    assert not result.successful and 'gap_factor' in result.reason and '> 1' in result.reason
    assert sim.set_parameters([Parameter('joint', value='y_axis')])[0].successful
    assert sim.settings.joint == 'y_axis'


def test_example_parameter_file_is_what_the_node_runs_with() -> None:
    path = REPO_ROOT / 'config' / 'estimator.params.yaml'
    values = yaml.safe_load(path.read_text(encoding='utf-8'))['/**']['ros__parameters']
    assert set(values) == {s.name for s in ESTIMATOR_PARAMETERS}
    with Harness(domain_id=fresh_domain_id(), args=['--ros-args', '--params-file', str(path),
                       '-p', 'filter:=kf', '-p', 'gap_factor:=2.5']) as h:
        node = h.node(EstimatorNode)
        for name, value in values.items():
            expected = {'filter': 'kf', 'gap_factor': 2.5}.get(name, value)
            assert node.get_parameter(name).value == expected, name
        assert node.filter == 'kf'


def test_default_filter_is_imm_documented_and_in_the_example_file(nodes: dict[str, Any]) -> None:
    est = nodes['estimator']
    assert est.filter == 'imm' and est.pipeline.estimator.name == 'imm'
    d = est.describe_parameter('filter')
    assert 'imm (the default' in d.description
    assert d.additional_constraints == ('one of: mkf, mkf_paper, kf, mkf_aug, imm, pf; '
                                        'read-only (set at start-up)')
    path = REPO_ROOT / 'config' / 'estimator.params.yaml'
    values = yaml.safe_load(path.read_text(encoding='utf-8'))['/**']['ros__parameters']
    assert values['filter'] == 'imm'


# --------------------------------------------------------------------------- start-up errors


BROKEN_SHAPE = """
name: broken
sample_time: 0.02
L1: {A: [[0.0, 1.0], [0.4, 0.1]], B: [0.1, 0.2, 0.3], C: [1.0, 0.0]}
backlash: {m1: 1.0, m2: 1.0, D1: 0.1, D2: 0.1}
L2: {A: [[0.5]], B: [1.0], C: [1.0]}
noise: {Q: 1.0e-4, R: 1.0e-3}
"""


@pytest.mark.parametrize('node, args, needle', [
    ('estimator', ['model:=no_such_model'], 'no_such_model'),
    ('simulator', ['model:=no_such_model'], 'no_such_model'),
    ('estimator', ['model:={broken}'], 'L1.B'),
    ('simulator', ['model:={broken}'], 'L1.B'),
    ('estimator', ['model:={not_yaml}'], 'not valid YAML'),
    ('estimator', ['q:=abc'], 'q'),
    ('estimator', ['filter:=ukf'], 'filter'),
    ('simulator', ['speed_factor:=0.0'], 'speed_factor'),
], ids=lambda v: v if isinstance(v, str) else None)
def test_start_up_error_is_one_clear_line_and_a_non_zero_exit(
        ros_install: Any, tmp_path: Path, node: str, args: list[str],
        needle: str) -> None:
    broken = tmp_path / 'broken.yaml'
    broken.write_text(BROKEN_SHAPE, encoding='utf-8')
    not_yaml = tmp_path / 'not_yaml.yaml'
    not_yaml.write_text('L1: {A: [[0.0, 1.0]\n  B: ]]\n', encoding='utf-8')
    ros_args = []
    for a in args:
        ros_args += ['-p', a.format(broken=broken, not_yaml=not_yaml)]
    proc = subprocess.run([ros_install.exe(f'{node}_node'), '--ros-args', *ros_args],
                          env=ros_install.env, cwd=tmp_path, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=60, check=False)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode != 0
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith('ERROR: ') and needle in lines[0], lines[0]
    assert 'Traceback' not in proc.stderr + proc.stdout
