"""A network namespace joined to this one by a veth pair, with optional random packet loss (iptables).

The far end (a planner, say) runs inside the namespace; this process stays where it is (MuJoCo's EGL
rendering does not initialise inside a fresh network namespace here). Loss rules live inside the
namespace only, so the host's own firewall is never touched.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

SEEN = "svvla-seen"  # comment on the rules that count every packet crossing the link


def _run(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def netns_unavailable() -> str | None:
    """Why namespace pairs with loss cannot be made here (None when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed"
    probe = f"svvla-probe-{os.getpid()}"
    try:
        _run("ip", "netns", "add", probe)
        _run("ip", "netns", "exec", probe, "iptables", "-L", "-n")
        # the loss rules need the statistic and comment matches (kernel modules some hosts lack)
        probe_rule = ["-m", "comment", "--comment", SEEN, "-m", "statistic", "--mode", "random", "--probability", "0.5"]
        _run("ip", "netns", "exec", probe, "iptables", "-A", "OUTPUT", *probe_rule, "-j", "DROP")
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"cannot make a namespace with iptables' statistic and comment matches: {getattr(exc, 'stderr', exc)}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


class NetnsPair:
    """Namespace `<name>` (10.<n>.0.2) linked by veth to this namespace (10.<n>.0.1)."""

    def __init__(self, name: str, subnet: int = 77) -> None:
        self.ns = name
        self.ip_here, self.ip_there = f"10.{subnet}.0.1", f"10.{subnet}.0.2"
        self.veth_here, self.veth_there = f"{name[:10]}h", f"{name[:10]}t"

    def up(self) -> NetnsPair:
        _run("ip", "netns", "add", self.ns)
        try:
            _run("ip", "link", "add", self.veth_here, "type", "veth", "peer", "name", self.veth_there)
            _run("ip", "link", "set", self.veth_there, "netns", self.ns)
            _run("ip", "addr", "add", f"{self.ip_here}/24", "dev", self.veth_here)
            _run("ip", "link", "set", self.veth_here, "up")
            _run("ip", "-n", self.ns, "addr", "add", f"{self.ip_there}/24", "dev", self.veth_there)
            _run("ip", "-n", self.ns, "link", "set", self.veth_there, "up")
            _run("ip", "-n", self.ns, "link", "set", "lo", "up")
        except subprocess.CalledProcessError:
            self.down()
            raise
        return self

    def _iptables(self, *args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["ip", "netns", "exec", self.ns, "iptables", *args], capture_output=True, text=True)

    def set_loss(self, probability: float) -> None:
        """Drop each packet crossing the link, either way, with `probability`; count every packet first."""
        for chain in ("INPUT", "OUTPUT"):
            self._iptables("-F", chain)
        count = ["-m", "comment", "--comment", SEEN]
        drop = ["-m", "statistic", "--mode", "random", "--probability", f"{probability:.4f}", "-j", "DROP"]
        for chain, side in (("INPUT", "-i"), ("OUTPUT", "-o")):
            for rule in (count, drop) if probability > 0 else (count,):
                done = self._iptables("-A", chain, side, self.veth_there, *rule)
                if done.returncode != 0:
                    raise RuntimeError(f"iptables: {done.stderr.strip()}")

    def _counted(self, marker: str) -> int:
        total = 0
        for chain in ("INPUT", "OUTPUT"):
            for line in self._iptables("-L", chain, "-v", "-n", "-x").stdout.splitlines():
                if marker in line:
                    total += int(line.split()[0])
        return total

    def dropped(self) -> int:
        """Packets the loss rules have dropped so far."""
        return self._counted("DROP")

    def crossed(self) -> int:
        """Packets that reached the link, either way, since the last `set_loss` (dropped ones included)."""
        return self._counted(SEEN)

    def exec_args(self, cmd: Sequence[str]) -> list[str]:
        """`cmd` run inside the namespace."""
        return ["ip", "netns", "exec", self.ns, *cmd]

    def down(self) -> None:
        subprocess.run(["ip", "link", "del", self.veth_here], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)

    def __enter__(self) -> NetnsPair:
        return self.up()

    def __exit__(self, *exc: object) -> None:
        self.down()
