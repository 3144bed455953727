"""The shipped mutual-TLS + access-control configs (deploy/tls) on loopback, with certificates from
the shipped script: a real router, a real planner server, real clients.

An edge with the edge certificate gets plans. A peer without a certificate, or with one from
another CA, cannot even open its session. A holder of a valid edge certificate that declares a
rogue planner on the plan key gets nothing through: no query reaches it, no edge sees it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from svvla.client import PlannerClient
from svvla.client.local_planner import free_tcp_port
from svvla.protocol import keys
from svvla.protocol.session import SessionConfig

from .conftest import start_server
from .test_two_process import observation

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "tls"
pytestmark = [
    pytest.mark.network,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed"),
]


def make_certs(folder: Path) -> None:
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(folder)], check=True, capture_output=True)


@pytest.fixture
def secured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """Certificates in tmp_path/certs, a TLS router and a planner behind it; yields the endpoint."""
    make_certs(tmp_path / "certs")
    monkeypatch.chdir(tmp_path)  # the shipped configs name certs/... relative to the working folder
    endpoint = f"tls/localhost:{free_tcp_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "svvla.cli", "router", "--config", str(DEPLOY / "router.json5"), "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=tmp_path,
    )
    assert router.stdout is not None
    line = router.stdout.readline().decode()
    assert "ready" in line, line
    server = start_server(None, "secure", "--config", str(DEPLOY / "planner.json5"), "--connect", endpoint)
    yield endpoint
    for p in (server, router):
        p.kill()
        p.wait()


def edge_session(endpoint: str, config: str = "edge.json5", **extra: str) -> SessionConfig:
    return SessionConfig(config_file=DEPLOY / config, connect=(endpoint,), extra=extra)


def test_the_right_certificate_gets_plans_and_nothing_else_gets_through(secured: str, tmp_path: Path) -> None:
    endpoint = secured
    with PlannerClient(session=edge_session(endpoint), timeout=10.0) as client:
        assert client.wait_for_server(timeout=90.0) == "secure"
        plan = client.plan(observation())
        assert plan.server_id == "secure" and plan.actions.shape == (64, 7)

        # a valid edge certificate declaring a rogue planner: the router drops its declarations
        rogue = edge_session(endpoint).open()
        try:
            served: list[str] = []

            def answer(query: zenoh.Query) -> None:
                served.append(str(query.key_expr))
                query.reply(query.key_expr, b"rogue")

            entities = [
                rogue.declare_queryable(keys.plan_key("oft", "rogue"), answer),
                rogue.declare_queryable("svvla/planner/oft/*/plan", answer),
                rogue.liveliness().declare_token(keys.alive_key("oft", "rogue")),
            ]
            time.sleep(1.0)
            assert client.servers() == ["secure"], "the rogue's liveliness token got through"
            for _ in range(5):
                assert client.plan(observation()).server_id == "secure"
            replies = list(client.session.get(keys.plan_key("oft", "rogue"), timeout=2.0))
            assert [r for r in replies if r.ok is not None] == []
            assert served == [], f"queries reached the rogue: {served}"
            for e in entities:
                e.undeclare()
        finally:
            rogue.close()

    # no certificate at all: client mode refuses to open
    with pytest.raises(zenoh.ZError):
        edge_session(
            endpoint,
            **{"transport/link/tls/connect_private_key": "null", "transport/link/tls/connect_certificate": "null"},
        ).open()
    # a certificate from another CA
    make_certs(tmp_path / "other")
    with pytest.raises(zenoh.ZError):
        edge_session(
            endpoint,
            **{
                "transport/link/tls/connect_private_key": '"other/edge.key"',
                "transport/link/tls/connect_certificate": '"other/edge.pem"',
            },
        ).open()
    assert np.isfinite(plan.actions).all()
