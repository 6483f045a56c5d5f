#!/usr/bin/env bash
# README command 1: install the package with its ROS and plotting extras into .venv, then
# run `sandwich demo` inside a loopback-only network namespace (scripts/ros_sandbox.sh).
#
#   bash scripts/demo.sh [DEMO_ARG...]
set -euo pipefail
cd "$(dirname "$0")/.."

# pip here warns about every configured local index location it skips, and setuptools
# about every editable install (the lenient finder); hide only those two notices.
pip_quiet() {
    .venv/bin/python -W 'ignore:Editable installation' -m pip "$@" 2>&1 |
        { grep -v "^WARNING: Location '.*' is ignored" || true; }
}

if [ ! -x .venv/bin/python ]; then
    echo "==> creating .venv with ${PYTHON:-python3} ($("${PYTHON:-python3}" --version 2>&1))"
    "${PYTHON:-python3}" -m venv .venv
fi
echo "==> installing sandwich_estimator[ros,plot] into .venv"
pip_quiet install -q --upgrade pip
pip_quiet install -q -e '.[ros,plot]'

exec bash scripts/ros_sandbox.sh .venv/bin/sandwich demo "$@"
