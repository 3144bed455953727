#!/usr/bin/env bash
# Install what the tests need into .venv, lint, and run the test suite (slow runs are skipped;
# SVVLA_SLOW=1 includes them).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test,viz
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -q "$@"
