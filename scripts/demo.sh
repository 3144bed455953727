#!/usr/bin/env bash
# The main job on the embedded default: a planner server on loopback in its own process, the edge
# runtime, a few MuJoCo episodes with per-step verification, and a summary. Extra args go to svvla-edge.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh video
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/svvla-edge --sim mujoco --episodes 3 --report runs/demo/report.json "$@"
