#!/usr/bin/env bash
# README command 1: install the package with its ROS and plotting extras into .venv, then
# run `sandwich demo` inside a loopback-only network namespace (scripts/ros_sandbox.sh).
#
#   bash scripts/demo.sh [DEMO_ARG...]
set -euo pipefail
cd "$(dirname "$0")/.."

. scripts/_venv.sh
venv_install ros,plot

exec bash scripts/ros_sandbox.sh .venv/bin/sandwich demo "$@"
