"""`EdgeSession`: everything one edge needs, opened and checked in one place, closed together.

An edge is a planner (a client of a server found on the network, or of one started here on loopback), a
checker (the paper's verifier or a replan gate) that must fit that planner, an `EdgeConfig` resolved by
one precedence rule (the checker's defaults, then what the user set), an environment whose images the
planner and the checker can read, and the `EdgeRuntime` that runs episodes of it. `svvla-edge` and
`svvla eval` are thin callers of this module: every refusal below is said here once, in one line.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from svvla.client.checkers import load_checker
from svvla.client.checks import Checker, check_images
from svvla.client.config import EdgeConfig, RealtimeConfig, resolve_config
from svvla.client.errors import PlannerUnavailable
from svvla.client.gate import GATE_BACKOFF, GATE_CORRECT_MIN, TorchGate
from svvla.client.local_planner import LocalPlanner
from svvla.client.plan_source import PlanSource
from svvla.client.planner_client import PlannerClient
from svvla.client.runtime import EdgeRuntime, EpisodeObserver, EventSink
from svvla.client.verifier import Verifier
from svvla.protocol import ServerInfo
from svvla.protocol.identity import PlannerIdentity
from svvla.protocol.session import DEFAULT_ENDPOINT, SessionConfig

log = logging.getLogger(__name__)

CheckerModel = Verifier | TorchGate


class EdgeRefused(ValueError):
    """What the user asked for cannot run; the message is one line that says why."""


@dataclass(frozen=True)
class PlannerSource:
    """Where the planner comes from: a `session` to servers already running, or a server started here
    (`checkpoint`, or the shipped one; `extra_args` for `svvla-planner-server`), or, with neither, whoever
    answers on the default endpoint, else a local server of the shipped checkpoint (the embedded default)."""

    session: SessionConfig | None = None
    model: str = "oft"
    server_id: str | None = None
    checkpoint: Path | None = None
    extra_args: tuple[str, ...] = ()
    timeout: float = 5.0  # seconds per chunk
    wait: float = 15.0  # seconds to wait for a planner given by `session`
    probe_default: bool = True  # with neither session nor checkpoint: try the default endpoint first


@dataclass
class PlannerLink:
    """A client of one planner service, the server process started for it (if any), and what it serves."""

    client: PlanSource  # a PlannerClient, or (data collection) a planner in this process
    info: ServerInfo
    local: LocalPlanner | None = None
    found: str = ""  # how it was reached, for the user

    @classmethod
    def open(cls, source: PlannerSource) -> PlannerLink:
        if source.session is not None:
            return cls._connect(source)
        if source.checkpoint is None and source.probe_default and not source.extra_args:
            probe = PlannerClient(
                model=source.model, connect=[DEFAULT_ENDPOINT], server_id=source.server_id, timeout=source.timeout
            )
            try:
                sid = probe.wait_for_server(timeout=1.5)
                return cls(probe, probe.info(), found=f"using planner {sid!r} found at {DEFAULT_ENDPOINT}")
            except PlannerUnavailable:
                probe.close()
        return cls._start(source)

    @classmethod
    def _connect(cls, source: PlannerSource) -> PlannerLink:
        assert source.session is not None
        client = PlannerClient(
            model=source.model, session=source.session, server_id=source.server_id, timeout=source.timeout
        )
        try:
            client.wait_for_server(timeout=source.wait)
            return cls(client, client.info())
        except PlannerUnavailable as exc:
            client.close()
            where = ", ".join(source.session.connect) or source.session.config_file or "the network"
            raise EdgeRefused(f"{exc} at {where}") from None

    @classmethod
    def _start(cls, source: PlannerSource) -> PlannerLink:
        args = ["--model", source.model] if source.model != "oft" else []
        if source.checkpoint is not None:
            exported = source.model not in ("oft", "ar") or (source.checkpoint / "config.json").is_file()
            if not exported:  # (a plugin's checkpoint is the plugin's to judge)
                raise EdgeRefused(f"--planner {source.checkpoint}: not an exported planner (no config.json)")
            args += ["--checkpoint", str(source.checkpoint)]
        local = LocalPlanner([*args, *source.extra_args], server_id=source.server_id).start()
        client = PlannerClient(
            connect=[local.endpoint], model=source.model, server_id=local.server_id, timeout=source.timeout
        )
        try:
            client.wait_for_server(timeout=120.0)
            info = client.info()
        except BaseException as exc:
            client.close()
            local.stop()
            if isinstance(exc, PlannerUnavailable):
                raise EdgeRefused(f"the local planner did not come up: {exc}") from None
            raise
        pid = local.process.pid if local.process else "?"
        return cls(client, info, local, found=f"started a local planner on {local.endpoint} (pid {pid})")

    def describe(self) -> str:
        info = self.info
        trained = f"trained checkpoint {info.checkpoint}" if info.trained else "UNTRAINED (freshly initialised)"
        return f"{info.model} server {info.server_id}: {trained}"

    def close(self) -> None:
        try:
            close = getattr(self.client, "close", None)
            if close is not None:
                close()
        finally:
            if self.local is not None:
                self.local.stop()


def open_checker(
    path: Path | None, info: ServerInfo, variant: str | None = None, allow_any: bool = False
) -> tuple[CheckerModel, str]:
    """The checker (`path`, or the shipped one of `variant`, `client/checkers.py`) and a line saying what it
    is, refused unless it fits the planner `info` describes: its F0 size, and the planner identity its
    training record names (`allow_any`: warned, not refused)."""
    try:
        model, what = load_checker(path, info.context_dim, variant, check_context=False)
        _check_identity(model, what, info, allow_any)  # first whose it is: another planner's F0 cannot fit either
        model.check_context(info.context_dim)
    except EdgeRefused:
        raise
    except ValueError as exc:
        raise EdgeRefused(str(exc)) from None
    return model, what


def _check_identity(model: CheckerModel, what: str, info: ServerInfo, allow_any: bool) -> None:
    trained_for = model.trained_for
    serving = PlannerIdentity.of(info)
    if trained_for is not None and not trained_for.matches(serving):
        message = f"the {what} was trained for planner {trained_for}, the server serves {serving}"
        if not allow_any:
            raise EdgeRefused(
                f"{message}; train one against it (svvla train verifier --planner-connect ENDPOINT, or "
                "svvla data rollouts + svvla train gate) or pass --any-planner"
            )
        log.warning("%s (--any-planner)", message)


def checker_defaults(model: CheckerModel | None, policy: str, correct: bool = True) -> dict[str, Any]:
    """What a checker brings to the config before the user's settings: a replan gate its backoff, and a
    correcting gate (policy sv, `correct`) its corrections and its stored operating point."""
    if not isinstance(model, TorchGate):
        return {}
    out: dict[str, Any] = {"replan_backoff": GATE_BACKOFF}
    if policy == "sv" and correct and model.corrects:
        out.update(gate_correct=True, correct_min=GATE_CORRECT_MIN, **model.operating_point.edge_settings())
    return out


def edge_config(
    model: CheckerModel | None,
    explicit: Mapping[str, Any],
    plan_timeout: float,
    correct: bool = True,
    chunk_size: int | None = None,
) -> EdgeConfig:
    """The one precedence rule, as `svvla-edge` runs it: EdgeConfig's defaults < the planner's and the checker's
    (a planner of shorter chunks uses all of each; a gate's backoff and operating point) < the user's."""
    policy = explicit.get("policy", EdgeConfig.policy)
    defaults = checker_defaults(model, policy, correct)
    if chunk_size is not None and chunk_size < EdgeConfig.chunk:
        defaults["chunk"] = chunk_size
    try:
        return resolve_config(defaults, explicit, plan_timeout=plan_timeout)
    except ValueError as exc:
        raise EdgeRefused(str(exc)) from None


def fit_chunk(config: EdgeConfig, chunk_size: int) -> EdgeConfig:
    """`config` on a planner of `chunk_size`-action chunks: a planner of shorter chunks than it names uses all
    of each (the ar planner's 4, a VLA's 10 or 50); a horizon longer than them is refused in one line."""
    if config.chunk <= chunk_size:
        return config
    try:
        return replace(config, chunk=chunk_size)
    except ValueError as exc:
        raise EdgeRefused(f"the planner's chunks are {chunk_size} actions: {exc}") from None


def planner_image_size(info: ServerInfo) -> int:
    """The one square image size every camera of the planner's `ServerInfo` has."""
    sizes = {tuple(shape[:2]) for shape in info.image_shapes.values()}
    if len(sizes) != 1 or len(set(next(iter(sizes)))) != 1:
        raise EdgeRefused(f"planner {info.server_id} asks for images of {sorted(sizes)}: give --image-size")
    return next(iter(sizes))[0]


@dataclass(frozen=True)
class SceneSpec:
    """The environment an edge drives (`svvla.sim.simulators.make_environment`)."""

    suite: str = "spatial"
    task: str | None = None
    image_size: int | None = None  # None: what the planner asks for
    max_steps: int | None = None
    dynamic: bool = False


def open_environment(scene: SceneSpec, info: ServerInfo) -> Any:
    """The environment, at the planner's image size unless the scene fixes one."""
    from svvla.sim.simulators import make_environment

    os.environ.setdefault("MUJOCO_GL", "egl")
    size = scene.image_size or planner_image_size(info)
    return make_environment(scene.suite, scene.task, image_size=size, max_steps=scene.max_steps, dynamic=scene.dynamic)


def check_fits(env: Any, info: ServerInfo, model: CheckerModel | Checker | None) -> None:
    """Refuse, in one line, a planner or checker that cannot read what the environment renders."""
    rendered = {cam: space.shape for cam, space in env.observation_space["images"].spaces.items()}
    for cam, shape in info.image_shapes.items():
        if rendered.get(cam) != tuple(shape):
            raise EdgeRefused(
                f"planner {info.server_id} expects {cam} images of {tuple(shape)}, "
                f"the environment renders {rendered.get(cam)} (see --image-size)"
            )
    if isinstance(model, Verifier | TorchGate):
        try:
            check_images(model, rendered)
        except ValueError as exc:
            raise EdgeRefused(str(exc)) from None


@dataclass
class EdgeSession:
    """One edge: a planner link, a checker, a resolved config, an environment and the runtime over them.
    What it opened itself (`owns_*`) it closes; a link or an environment handed in is the caller's."""

    link: PlannerLink
    env: Any
    checker: CheckerModel | Checker | None
    checker_what: str
    config: EdgeConfig
    runtime: EdgeRuntime
    owns_link: bool = True
    owns_env: bool = True

    @classmethod
    def open(
        cls,
        source: PlannerSource | PlannerLink,
        scene: SceneSpec | Any,
        *,
        checker: CheckerModel | Checker | Path | str | None = None,
        explicit: Mapping[str, Any] | None = None,
        plan_timeout: float = EdgeConfig.plan_timeout,
        correct: bool = True,
        allow_any: bool = False,
        realtime: RealtimeConfig | None = None,
        sinks: Sequence[EventSink] = (),
        observer: EpisodeObserver | None = None,
        config: EdgeConfig | None = None,
    ) -> EdgeSession:
        """Open (or take) the planner, then the checker (`checker`: a model, a folder, a variant name, or
        None for the shipped one; not loaded for an open-loop policy), resolve the config (or take `config`),
        open (or take) the environment and check it fits both, and make the runtime. `explicit`: the user's
        settings (the flags, `--set`); `plan_timeout`: seconds per chunk. Anything refused closes what was
        opened and raises `EdgeRefused`."""
        explicit = dict(explicit or {})
        owns_link = isinstance(source, PlannerSource)
        link = PlannerLink.open(source) if isinstance(source, PlannerSource) else source
        env = None
        owns_env = isinstance(scene, SceneSpec)
        try:
            policy = (config.policy if config is not None else None) or explicit.get("policy", EdgeConfig.policy)
            model: CheckerModel | Checker | None = None
            what = "not used (open-loop)"
            if policy != "open-loop":
                if isinstance(checker, Verifier | TorchGate | Checker):  # a model (or a checker) in hand
                    model, what = checker, getattr(checker, "checkpoint", None) or type(checker).__name__
                else:
                    path = Path(checker) if isinstance(checker, Path) else None
                    variant = checker if isinstance(checker, str) else None
                    model, what = open_checker(path, link.info, variant, allow_any)
            if config is None:
                config = edge_config(model, explicit, plan_timeout, correct, link.info.chunk_size)
            else:  # a config made for no planner in particular (a method's, a collector's)
                config = fit_chunk(config, link.info.chunk_size)
            env = open_environment(scene, link.info) if isinstance(scene, SceneSpec) else scene
            check_fits(env, link.info, model)
            try:
                runtime = EdgeRuntime(
                    env, link.client, model, config, link.info, tuple(sinks), realtime=realtime, observer=observer
                )
            except ValueError as exc:
                raise EdgeRefused(str(exc)) from None
        except BaseException:
            if owns_env and env is not None:
                env.close()
            if owns_link:
                link.close()
            raise
        return cls(link, env, model, what, config, runtime, owns_link, owns_env)

    @property
    def untrained(self) -> bool:
        """Whether a model in the loop is freshly initialised (success then means nothing)."""
        checker_untrained = self.checker is not None and not getattr(self.checker, "trained", True)
        return not self.link.info.trained or checker_untrained

    def close(self) -> None:
        try:
            if self.owns_env and self.env is not None:
                self.env.close()
        finally:
            if self.owns_link:
                self.link.close()

    def __enter__(self) -> EdgeSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
