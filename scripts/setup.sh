#!/usr/bin/env bash
# Create .venv (if missing) and install svvla into it with the given extras, e.g. `scripts/setup.sh test`.
# torch is pinned first: this machine has the 2.13.0 CPU wheel locally; a bare `torch` would pull CUDA.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-video}"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -qq "torch==2.13.0"
.venv/bin/python -m pip install -qq -e ".[${extras}]"
# The network-fault tests need iptables inside namespaces (they skip, saying so, without it).
if [[ ",$extras," == *,test,* ]] && [ "$(id -u)" = 0 ] && ! command -v iptables >/dev/null && command -v apt-get >/dev/null; then
  apt-get install -y -qq iptables >/dev/null 2>&1 || echo "setup: could not install iptables; network-fault tests will skip"
fi
# The Rerun SDK collects usage analytics unless told not to; svvla sends nothing anywhere.
if [ -x .venv/bin/rerun ]; then
  .venv/bin/rerun analytics disable >/dev/null 2>&1 || true
fi
