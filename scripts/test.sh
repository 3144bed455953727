#!/usr/bin/env bash
# Install what the tests need into .venv, lint, and run the whole test suite: every tier (`-m ""`; a bare
# `pytest` runs the fast tier only). Trainings, full evaluations and benchmarks are commands, not tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test,viz,libero,openpi
scripts/setup-openpi.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -q -m "" "$@"
