"""The openpi bridge's cost per call against a bare openpi client, side by side on one loopback openpi server
(openpi's own `WebsocketPolicyServer`, a policy that answers at once, in `.venv-openpi`): the bare client is
openpi-client's `WebsocketClientPolicy` in that venv; the bridge path is `PlannerClient` -> Zenoh ->
`svvla-planner-server --model openpi` -> websocket -> the same server.

    scripts/setup-openpi.sh && python bench/openpi_bridge.py --calls 200
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OPENPI = ROOT / ".venv-openpi" / "bin" / "python"
SERVER = """
import sys, numpy as np
from openpi_client import base_policy
from openpi_server.websocket_policy_server import WebsocketPolicyServer
class Policy(base_policy.BasePolicy):
    def infer(self, obs):
        return {"actions": np.zeros((50, 7))}
WebsocketPolicyServer(Policy(), host="127.0.0.1", port=int(sys.argv[1])).serve_forever()
"""
BARE = """
import sys, time, json, numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy
policy = WebsocketClientPolicy("127.0.0.1", int(sys.argv[1]))
rng = np.random.default_rng(0)
obs = {"observation/image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
       "observation/wrist_image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
       "observation/state": np.zeros(8, np.float32), "prompt": "go"}
times = []
for i in range(int(sys.argv[2]) + 20):
    t = time.perf_counter(); policy.infer(obs); times.append((time.perf_counter() - t) * 1000)
print(json.dumps(times[20:]))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=200)
    args = p.parse_args()
    if not OPENPI.is_file():
        sys.exit("run scripts/setup-openpi.sh first (openpi's server in .venv-openpi)")
    from svvla.client import PlannerClient
    from svvla.client.local_planner import LocalPlanner

    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "server.py").write_text(SERVER)
        (Path(tmp) / "bare.py").write_text(BARE)
        policy = subprocess.Popen([str(OPENPI), str(Path(tmp) / "server.py"), str(port)], stderr=subprocess.DEVNULL)
        try:
            time.sleep(3.0)
            bare = json.loads(
                subprocess.run(
                    [str(OPENPI), str(Path(tmp) / "bare.py"), str(port), str(args.calls)],
                    capture_output=True,
                    text=True,
                    check=True,
                ).stdout
            )
            extra = ["--model", "openpi", "--option", f"url=ws://127.0.0.1:{port}", "--threads", "1"]
            with LocalPlanner(extra) as local, PlannerClient(model="openpi", connect=[local.endpoint]) as client:
                client.wait_for_server(timeout=60)
                rng = np.random.default_rng(0)
                obs = {
                    "images": {c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
                    "proprio": np.zeros(8, np.float32),
                    "instruction": "go",
                }
                bridged = []
                for _ in range(args.calls + 20):
                    t = time.perf_counter()
                    client.plan(obs)
                    bridged.append((time.perf_counter() - t) * 1000)
                bridged = bridged[20:]
        finally:
            policy.kill()
    b, s = np.median(bare), np.median(bridged)
    print(f"bare openpi client: p50 {b:.2f} ms, p90 {np.percentile(bare, 90):.2f} ms ({args.calls} calls)")
    print(f"through the bridge: p50 {s:.2f} ms, p90 {np.percentile(bridged, 90):.2f} ms ({args.calls} calls)")
    print(f"bridge / bare (p50): {s / b:.2f}; the bridge adds {s - b:.2f} ms a call")


if __name__ == "__main__":
    main()
