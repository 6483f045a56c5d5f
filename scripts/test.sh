#!/usr/bin/env bash
# README command 2: install the package with its test extras into .venv, then run the test
# suite inside a loopback-only network namespace (scripts/ros_sandbox.sh).
#
#   bash scripts/test.sh [PYTEST_ARG...]     e.g. bash scripts/test.sh test/test_package.py -x
#
# With no test path among the arguments, the whole of test/ runs. A run that collects no
# test fails (pytest exit code 5 becomes 1).
set -euo pipefail
cd "$(dirname "$0")/.."

. scripts/_venv.sh
venv_install ros,test

have_path=0
for arg in "$@"; do
    case $arg in
        -*) ;;
        *) [ -e "${arg%%::*}" ] && have_path=1 ;;
    esac
done
if [ "$have_path" -eq 0 ]; then
    set -- test "$@"
fi

echo "==> pytest $*"
rc=0
bash scripts/ros_sandbox.sh .venv/bin/python -m pytest -q "$@" || rc=$?
if [ "$rc" -eq 5 ]; then
    echo "ERROR: pytest collected no tests (exit code 5); a test command that runs no test is a defect." >&2
    exit 1
fi
exit "$rc"
