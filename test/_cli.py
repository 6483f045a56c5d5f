"""Run the ``sandwich`` command line in this process, for the tests."""

from __future__ import annotations

import contextlib
import io

from sandwich_estimator import cli


def run(argv: list[str]) -> tuple[int, str, str]:
    """``sandwich ARGV...``: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()
