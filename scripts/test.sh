#!/usr/bin/env bash
# Install what the tests need into .venv, lint, and run the whole test suite (CI runs every test;
# trainings, full evaluations and benchmarks are commands, not tests).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test,viz,libero
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -q "$@"
