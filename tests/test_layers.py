"""The layers point one way: protocol <- server, protocol <- client, the simulator alone, train and evaluation
above them, the umbrella (`svvla`: the CLI, shipping) above all; nothing reads a checkpoint at import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = {
    "protocol": "protocol",
    "server": "server",
    "client": "client",
    "sim": "sim_client",
    "testing": "testing",
    "train": "train",
    "evaluation": "evaluation",
}
ALLOWED = {
    "protocol": {"protocol"},
    "testing": {"testing"},
    "sim": {"sim"},
    "server": {"protocol", "server", "checkpoints"},
    "client": {"protocol", "client", "checkpoints"},
    "train": {"protocol", "server", "client", "sim", "train", "checkpoints"},
    "evaluation": {"protocol", "client", "sim", "evaluation", "checkpoints"},
}
"""What each subpackage may import of svvla (`checkpoints`: `svvla.checkpoints`, the neutral place they live)."""
APPLICATIONS = {"client/cli.py": {"sim"}, "client/edge_session.py": {"sim"}}
"""The edge's application modules (`svvla-edge`, the session that opens its environment) also drive the
simulator; the edge library itself (config, checks, step rule, runtime, client) does not."""


def _imports(path: Path) -> set[str]:
    """The svvla subpackages a module imports, at its top or inside functions alike."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "svvla" and len(parts) > 1:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("package", sorted(FOLDERS))
def test_a_subpackage_imports_only_the_layers_below_it(package: str) -> None:
    wrong = {}
    for path in sorted((ROOT / FOLDERS[package]).glob("*.py")):
        name = str(path.relative_to(ROOT))
        extra = _imports(path) - ALLOWED[package] - APPLICATIONS.get(name, set())
        if extra:
            wrong[name] = sorted(extra)
    assert wrong == {}


def test_importing_the_method_grammar_reads_no_checkpoint(tmp_path: Path) -> None:
    """`svvla.evaluation.methods` with no checkpoints at all: it imports, and only naming `default` looks."""
    code = (
        "import svvla.evaluation.methods as m, svvla.evaluation.report, svvla.client.cli\n"
        "print(m.method_named('base-k8').edge.execute_horizon)\n"
    )
    env = {"SVVLA_CHECKPOINTS": str(tmp_path / "none"), "PATH": "/usr/bin:/bin"}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "8", run.stderr
