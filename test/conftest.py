"""Shared fixtures, and the network rule (DESIGN §6) for every test that starts DDS.

Tests that start DDS (in-process nodes, node processes) carry ``pytest.mark.ros``. If any
is selected and this process is not inside a loopback-only network namespace, the run
stops at once with a clear message: the test command (``bash scripts/test.sh``) always
sets the namespace up, so being outside one is a mistake, not a reason to skip. As a
second guard, ``rclpy.context.Context.init`` refuses to run outside the namespace.
"""

from __future__ import annotations

import socket
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _colcon import build_install

NETNS_HINT = ('run the tests with `bash scripts/test.sh`, or inside the namespace with '
              '`scripts/ros_sandbox.sh python -m pytest ...` (DESIGN §6, network rule)')


def _interfaces() -> list[str]:
    return sorted(name for _, name in socket.if_nameindex())


def _private() -> bool:
    return set(_interfaces()) <= {'lo'}


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        'markers', 'ros: starts DDS (rclpy nodes or node processes); needs the loopback-only '
        'network namespace of scripts/ros_sandbox.sh')
    if _private():
        return
    try:
        import rclpy.context
    except ImportError:
        return
    original = rclpy.context.Context.init
    if getattr(original, '_sandwich_guard', False):
        return

    def guarded_init(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        msg = (f'rclpy.init in a test process that sees the network interfaces '
               f'{", ".join(_interfaces())}: {NETNS_HINT}')
        raise RuntimeError(msg)

    guarded_init._sandwich_guard = True  # type: ignore[attr-defined]
    rclpy.context.Context.init = guarded_init  # type: ignore[method-assign]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    ros_items = [item for item in items if item.get_closest_marker('ros')]
    if ros_items and not _private():
        pytest.exit(
            f'{len(ros_items)} selected tests start DDS (e.g. {ros_items[0].nodeid}), but this '
            f'process sees the network interfaces {", ".join(_interfaces())}: {NETNS_HINT}',
            returncode=3)


@pytest.fixture(scope='session')
def colcon_prefix(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Install prefix of one ``colcon build`` of a copy of this repository (per session)."""
    return build_install(tmp_path_factory.mktemp('colcon'))


@dataclass(frozen=True)
class RosInstall:
    """The colcon install tree: a sourced environment and ``ros2 run``-style executables."""

    prefix: Path
    env: dict[str, str]
    executables: dict[str, Path]

    def exe(self, name: str) -> str:
        return str(self.executables[name])


@pytest.fixture(scope='session')
def ros_install(colcon_prefix: Path) -> RosInstall:
    """``simulator_node`` and ``estimator_node`` resolved the way ``ros2 run`` resolves them."""
    from sandwich_estimator.testing.harness import install_env, resolve_executable

    env = install_env(colcon_prefix)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('AMENT_PREFIX_PATH', env['AMENT_PREFIX_PATH'])
        exes = {name: resolve_executable('sandwich_estimator', name)
                for name in ('simulator_node', 'estimator_node')}
    for path in exes.values():
        assert path.parent == colcon_prefix / 'lib' / 'sandwich_estimator', path
    return RosInstall(colcon_prefix, env, exes)
