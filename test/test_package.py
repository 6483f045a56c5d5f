"""Packaging: package.xml, setup.py, pip's console scripts and a colcon (ament_python) build."""

from __future__ import annotations

import ast
import importlib.metadata
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from _colcon import PACKAGE, REPO_ROOT

EXECUTABLES = ('sandwich', 'simulator_node', 'estimator_node', 'replay_node', 'recorder_node')
MODELS = ('xaxis.yaml', 'paper_sim.yaml')


def _package_xml() -> ET.Element:
    return ET.parse(REPO_ROOT / 'package.xml').getroot()


def _setup_py_version() -> str:
    """The literal ``version=`` keyword of the ``setup(...)`` call in setup.py."""
    tree = ast.parse((REPO_ROOT / 'setup.py').read_text(encoding='utf-8'))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup':
            for kw in node.keywords:
                if kw.arg == 'version':
                    value = ast.literal_eval(kw.value)
                    assert isinstance(value, str)
                    return value
    msg = 'setup.py has no setup(version=...) literal'
    raise AssertionError(msg)


def test_package_xml_is_format3_ament_python() -> None:
    root = _package_xml()
    assert root.tag == 'package'
    assert root.get('format') == '3'
    assert root.findtext('name') == PACKAGE
    assert root.findtext('license') == 'Apache-2.0'
    assert root.findtext('export/build_type') == 'ament_python'
    exec_depends = {e.text for e in root.findall('exec_depend')}
    required = {'rclpy', 'std_msgs', 'sensor_msgs', 'diagnostic_msgs', 'std_srvs', 'python3-numpy'}
    assert required <= exec_depends, f'missing exec_depend: {sorted(required - exec_depends)}'


def test_setup_py_version_matches_package_xml() -> None:
    assert _setup_py_version() == _package_xml().findtext('version')


def test_pip_install_puts_console_scripts_on_the_environment_bin() -> None:
    """setup.cfg's install_scripts (for colcon) must not move pip's scripts out of bin/."""
    try:
        dist = importlib.metadata.distribution(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        pytest.skip(f'{PACKAGE} is not pip-installed in {sys.prefix} (scripts/test.sh installs it)')
    scripts = {ep.name for ep in dist.entry_points if ep.group == 'console_scripts'}
    assert scripts == set(EXECUTABLES)
    bindir = Path(sys.executable).parent
    for name in EXECUTABLES:
        exe = bindir / name
        assert exe.is_file(), f'{exe} missing'
        assert os.access(exe, os.X_OK), f'{exe} not executable'


def test_colcon_build_installs_the_ament_layout(
    colcon_prefix: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ament_index_python.packages import (
        get_package_prefix,
        get_package_share_directory,
    )

    monkeypatch.setenv('AMENT_PREFIX_PATH', str(colcon_prefix))
    assert Path(get_package_prefix(PACKAGE)) == colcon_prefix
    share = Path(get_package_share_directory(PACKAGE))
    assert share == colcon_prefix / 'share' / PACKAGE
    assert (share / 'package.xml').is_file()
    for model in MODELS:
        assert (share / 'models' / model).is_file(), f'share/{PACKAGE}/models/{model} missing'
    # What `ros2 run sandwich_estimator EXE` resolves.
    for name in EXECUTABLES:
        exe = colcon_prefix / 'lib' / PACKAGE / name
        assert exe.is_file(), f'{exe} missing'
        assert os.access(exe, os.X_OK), f'{exe} not executable'
    # The built-in models also sit inside the installed Python package (importlib.resources).
    site = colcon_prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}'
    for model in MODELS:
        hits = list(site.glob(f'*-packages/{PACKAGE}/models/{model}'))
        assert hits, f'{model} not installed as package data under {site}'


def test_colcon_installed_sandwich_runs(colcon_prefix: Path) -> None:
    """The colcon-installed `sandwich` imports the colcon-installed package and prints help."""
    site = next((colcon_prefix / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(colcon_prefix))
    proc = subprocess.run(
        [str(colcon_prefix / 'lib' / PACKAGE / 'sandwich'), '--help'],
        env=env, cwd=colcon_prefix, capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert 'usage' in proc.stdout.lower()
    # ...and that package is the colcon-installed copy, not the source tree or the venv's.
    proc = subprocess.run(
        [sys.executable, '-c', f'import {PACKAGE}; print({PACKAGE}.__file__)'],
        env=env, cwd=colcon_prefix, capture_output=True, text=True, timeout=60, check=True,
    )
    assert Path(proc.stdout.strip()).is_relative_to(site)
