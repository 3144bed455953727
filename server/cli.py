"""`svvla-planner-server`: serve a planner model on Zenoh until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import zenoh
from svvla.protocol.session import DEFAULT_ENDPOINT, add_session_args, session_config_from_args
from svvla.server import plugins
from svvla.server.padded import PaddedPlanner
from svvla.server.service import PlannerService, ServiceConfig

log = logging.getLogger("svvla.server")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="svvla-planner-server", description=__doc__)
    p.add_argument(
        "--model",
        default="oft",
        help="planner: oft (built in), a name from the svvla.planners entry points, or module:Class",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="checkpoint folder (default: the shipped one if present, else a fresh untrained model)",
    )
    p.add_argument(
        "--model-config",
        type=Path,
        default=None,
        help="JSON of OFTConfig fields for a fresh (untrained) model, e.g. a larger size for a GPU",
    )
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of a plugin planner, repeatable (ar: decoding=greedy|speculative, gamma=G, relax=R)",
    )
    p.add_argument("--device", default="cpu", help="torch device: cpu or cuda[:N]")
    p.add_argument("--server-id", default=None, help="id under which this server is reachable (default: host-pid)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--seed", type=int, default=0, help="init seed of a fresh (untrained) model")
    p.add_argument("--max-batch", type=int, default=8, help="most requests gathered into one forward pass")
    p.add_argument(
        "--max-wait-ms",
        type=float,
        default=3.0,
        help="how long to wait to fill a batch while several edges are active (a lone edge never waits)",
    )
    p.add_argument("--max-queue", type=int, default=64, help="queued requests beyond this get 'overloaded'")
    p.add_argument(
        "--min-latency-ms",
        type=float,
        default=0.0,
        help="make every forward pass take at least this long (e.g. 1373 for the paper's 7B VLA call)",
    )
    p.add_argument("--log-level", default="INFO")
    add_session_args(p)
    return p


def load_planner(
    model: str,
    checkpoint: Path | None,
    device: str,
    seed: int,
    model_config: Path | None = None,
    options: dict[str, str] | None = None,
):
    """The planner to serve, and a sentence saying what it is (trained or not)."""
    import torch
    from svvla.checkpoints import default_planner_checkpoint
    from svvla.server.oft import OFTConfig, OFTPlanner

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {device}: CUDA is not available on this machine")
    if model != "oft":
        if model_config is not None:
            raise ValueError("--model-config sizes the built-in oft planner only")
        planner = plugins.load(model, checkpoint, device, seed, options)
        spec = planner.spec()
        state = f"trained checkpoint {spec.checkpoint}" if spec.trained else "UNTRAINED"
        return planner, f"{spec.model} from {model} ({state})"
    if options:
        raise ValueError("--option sets a plugin planner; the built-in oft planner takes none")
    if checkpoint is not None and model_config is not None:
        raise ValueError("--model-config sizes a fresh model; a checkpoint brings its own config")
    path = checkpoint or (None if model_config else default_planner_checkpoint())
    if path is not None:
        planner = OFTPlanner.load(path, device=device)
        return planner, f"trained checkpoint {path}"
    cfg = OFTConfig.model_validate_json(model_config.read_text()) if model_config else None
    planner = OFTPlanner.fresh(cfg, seed=seed, device=device)
    return planner, f"UNTRAINED: freshly initialised {model} (seed {seed}); no checkpoint given or shipped"


PARENT_ENV = "SVVLA_PARENT_PID"  # set by `LocalPlanner`: this server lives only as long as that process


def _exit_with_parent() -> None:
    """A server started for one process (an edge, `svvla eval`) must not outlive it, even when that
    process is SIGKILLed and cannot stop it: Linux delivers SIGTERM (a graceful stop) on its death."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != int(parent):  # it died before the request took effect
        sys.exit(0)


def main(argv: list[str] | None = None) -> int:
    _exit_with_parent()
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    server_id = args.server_id or f"{os.uname().nodename.split('.')[0]}-{os.getpid()}"
    try:
        default_listen = () if args.connect or args.config else (DEFAULT_ENDPOINT,)  # a config file has its own
        session = session_config_from_args(args, listen=default_listen)
        config = ServiceConfig(
            server_id=server_id,
            session=session,
            max_queue=args.max_queue,
            max_batch=args.max_batch,
            max_wait_ms=args.max_wait_ms,
        )
        options = plugins.parse_options(args.option)
        planner, what = load_planner(args.model, args.checkpoint, args.device, args.seed, args.model_config, options)
        if args.min_latency_ms > 0:
            planner = PaddedPlanner(planner, args.min_latency_ms)
            what += f", padded to >= {args.min_latency_ms:g} ms per forward pass"
    except (ValueError, OSError) as exc:
        print(f"svvla-planner-server: {exc}", file=sys.stderr)
        return 2
    service = PlannerService(planner, config)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        service.start()
    except zenoh.ZError as exc:
        print(f"svvla-planner-server: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 2
    if session.listen:
        where = "listening on " + ", ".join(session.listen)
    else:
        where = "connected to " + (", ".join(session.connect) or f"the endpoints of {args.config}")
    print(f"svvla planner '{service.model}' server_id={server_id} ready, {where}; model: {what}", flush=True)
    stop.wait()
    service.stop()
    print(
        f"svvla planner server_id={server_id} stopped: served {service.stats.served}, errors {service.stats.errors}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
