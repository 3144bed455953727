#!/usr/bin/env bash
# openpi's own serving loop for the bridge's tests, in a venv of its own (.venv-openpi): openpi-client pins
# numpy<2, which svvla's environment does not share. Idempotent; `scripts/test.sh` runs it.
set -euo pipefail
cd "$(dirname "$0")/.."
check="import openpi_server.websocket_policy_server, openpi_client.websocket_client_policy"
if [ ! -x .venv-openpi/bin/python ] || ! .venv-openpi/bin/python -c "$check" 2>/dev/null; then
  python3 -m venv .venv-openpi
  # typing-extensions: openpi-client's websocket client imports it without declaring it
  .venv-openpi/bin/python -m pip install -qq "openpi-server==0.1.0" "openpi-client==0.1.2" typing-extensions
fi
