"""Build this repository with colcon into a scratch directory (for tests).

``build_install(dest)`` copies the repository (without virtualenvs, build output and VCS
data) to ``dest/src/sandwich_estimator``, runs ``colcon build`` with the colcon of the
running interpreter's environment, and returns the isolated install prefix
``dest/install/sandwich_estimator`` -- the layout ``ros2 run`` resolves
(``<prefix>/lib/sandwich_estimator/<executable>``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

PACKAGE = 'sandwich_estimator'
REPO_ROOT = Path(__file__).resolve().parents[1]

# Top-level entries of the repository that the build never needs.
_SKIP_TOP = frozenset({
    '.venv', 'venv', 'build', 'install', 'log', 'out', 'bags', '.git',
    '.hypothesis', '.pytest_cache', '.mypy_cache', '.ruff_cache',
})
# Entries skipped at any depth.
_SKIP_ANY = frozenset({'__pycache__'})


class ColconBuildError(RuntimeError):
    """``colcon build`` failed or timed out."""


def _ignore(directory: str, names: list[str]) -> set[str]:
    top = Path(directory).resolve() == REPO_ROOT
    return {
        n for n in names
        if n in _SKIP_ANY or n.endswith('.egg-info') or (top and n in _SKIP_TOP)
    }


def colcon_executable() -> Path:
    """The ``colcon`` beside the running interpreter (the venv's), else the one on PATH."""
    beside = Path(sys.executable).parent / 'colcon'
    if beside.is_file():
        return beside
    found = shutil.which('colcon')
    if found is None:
        msg = f"colcon not found beside {sys.executable} nor on PATH; install colcon-common-extensions"
        raise ColconBuildError(msg)
    return Path(found)


def build_install(dest: Path, *, timeout: float = 600.0) -> Path:
    """Build the repository with colcon under ``dest``; return the package's install prefix."""
    dest = Path(dest)
    src = dest / 'src' / PACKAGE
    shutil.copytree(REPO_ROOT, src, ignore=_ignore)

    env = dict(os.environ)
    env['PATH'] = os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')])
    env['COLCON_HOME'] = str(dest / 'colcon_home')  # no user defaults (e.g. symlink-install)
    env['COLCON_LOG_PATH'] = str(dest / 'log')
    env.pop('PYTHONPATH', None)
    cmd = [
        str(colcon_executable()), 'build',
        '--base-paths', str(dest / 'src'),
        '--build-base', str(dest / 'build'),
        '--install-base', str(dest / 'install'),
    ]
    try:
        proc = subprocess.run(
            cmd, cwd=dest, env=env, stdin=subprocess.DEVNULL, capture_output=True,
            text=True, timeout=timeout, check=False,
        )
    except subprocess.TimeoutExpired as err:
        msg = f'colcon build timed out after {timeout} s: {" ".join(cmd)}'
        raise ColconBuildError(msg) from err
    if proc.returncode != 0:
        msg = (
            f'colcon build failed with exit code {proc.returncode}: {" ".join(cmd)}\n'
            f'--- stdout ---\n{proc.stdout[-6000:]}\n--- stderr ---\n{proc.stderr[-6000:]}'
        )
        raise ColconBuildError(msg)
    prefix = dest / 'install' / PACKAGE
    if not prefix.is_dir():
        msg = f'colcon build succeeded but {prefix} is missing:\n{proc.stdout[-3000:]}'
        raise ColconBuildError(msg)
    return prefix
