#!/usr/bin/env bash
# Every table and plot of the evaluation in one folder: static and dynamic scenes with every method,
# and real time with the paper's 1.373 s planner, with and without prefetch (the autoregressive planner's
# methods, whose cost lies in their passes, run in the first two).
#   scripts/reproduce.sh small [OUT]   1 seed per suite, episodes capped at 40 steps (CI's smoke run)
#   scripts/reproduce.sh full  [OUT]   50 seeds per suite, the suites' own step limits (hours here)
# Rerunning resumes: finished episodes are kept in OUT/results.jsonl. Extra svvla-eval flags
# (e.g. --planner DIR --verifier DIR) may follow OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
budget="${1:-small}"
out="${2:-runs/reproduce-$budget}"
shift $(( $# > 2 ? 2 : $# ))
case "$budget" in
  small) episodes=1; limit=(--max-steps 40); rt_limit=(--max-steps 40) ;;
  full) episodes=50; limit=(); rt_limit=(--max-steps 800) ;;  # real time: long enough that stalls cut nothing
  *) echo "usage: scripts/reproduce.sh small|full [OUT] [svvla eval flags]" >&2; exit 2 ;;
esac
export MUJOCO_GL="${MUJOCO_GL:-egl}"
svvla=.venv/bin/svvla
[ -x "$svvla" ] || svvla=svvla
all=base-k8,base-k64,sv,sv-tau0.1,sv-tau0.4,sv-every4,sv-every8,sv-no-context,sv-no-image,sv-no-replan,sv-gate
all+=,default,sv-self,ar,spec-decoding  # what svvla-edge runs by default, the bound, the Spec-VLA baseline
common=(--suites spatial,object,goal --episodes "$episodes" --out "$out" "$@")
"$svvla" eval --methods "$all" "${limit[@]}" "${common[@]}"
"$svvla" eval --methods "$all" --dynamic "${limit[@]}" "${common[@]}"
"$svvla" eval --methods base-k8,base-k8+prefetch,sv,sv+prefetch,sv-gate --realtime --planner-latency-ms 1373 "${rt_limit[@]}" "${common[@]}"
echo "reproduce.sh: tables and figures in $out"
