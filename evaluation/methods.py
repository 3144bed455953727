"""The execution methods `svvla eval` compares, by name (paper Tables 1-3).

A method is an `EdgeConfig` (what the edge runs), the checker it needs, the planner that serves it and,
for real time, how it hides latency. The listed ones (`METHODS`) are named here; any other point of sv's
grid is named by `EdgeConfig`'s own name parts (`client/config.py`): `sv-gate-tau0.1-miss0.2-backoff8`.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field, replace
from typing import Any

from svvla.client.config import EdgeConfig, RealtimeConfig, parse_settings, parts_pattern, parts_settings
from svvla.client.gate import GATE_BACKOFF, GATE_CONFIG_FILE, GATE_CORRECT_MIN, OperatingPoint

SPEC_DECODING = (("decoding", "speculative"), ("gamma", "4"), ("relax", "0"))  # Spec-VLA, exact acceptance
DEFAULT = "default"
"""What `svvla-edge` runs by default, by that name: the shipped gate's operating point (`edge_default()`)."""


@dataclass(frozen=True)
class Method:
    """How the edge executes chunks (`edge`), which checker it needs (None: none), which planner serves it,
    and (real time only) how it hides the planner's latency (`pacing`: prefetch, keep_moving, stretch, align)."""

    name: str
    edge: EdgeConfig
    verifier: str | None = None  # "full", "no-context", "no-image", "plan", "gate"; "self": a fresh plan (a bound)
    pacing: RealtimeConfig = field(default_factory=RealtimeConfig)
    overrides: tuple[tuple[str, Any], ...] = ()  # EdgeConfig fields set by name (`--set key=value`)
    planner: str = "oft"  # which planner serves it: "oft", or "ar" (autoregressive, `svvla eval --ar-planner`)
    decoding: tuple[tuple[str, str], ...] = ()  # the ar planner's server options (decoding, gamma, relax)

    def edge_config(self, plan_timeout: float) -> EdgeConfig:
        """The runtime's config for this method; `overrides` (from `--set`) win over the name's settings."""
        return replace(self.edge, plan_timeout=plan_timeout, **dict(self.overrides))

    @property
    def hides_latency(self) -> bool:
        """Whether it asks or moves while a plan computes: a real-time-only method."""
        return self.pacing != RealtimeConfig()


def _m(name: str, verifier: str | None = None, **edge: Any) -> Method:
    return Method(name, EdgeConfig(**edge), verifier=verifier)


_GATE = {"replan_backoff": GATE_BACKOFF}  # a replan gate runs with the backoff chosen on the selection seeds

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        _m("base-k8", policy="open-loop", execute_horizon=8),
        _m("base-k64", policy="open-loop", execute_horizon=64),
        _m("base-k1", policy="open-loop", execute_horizon=1),  # replan every step: sv when E_t > tau each step
        _m("sv", "full"),
        _m("sv-tau0.1", "full", tau=0.1),
        _m("sv-tau0.4", "full", tau=0.4),
        _m("sv-every4", "full", verify_every=4),
        _m("sv-every8", "full", verify_every=8),  # the official code's setting
        _m("sv-no-context", "no-context"),
        _m("sv-no-image", "no-image"),
        _m("sv-no-replan", "full", policy="verifier-action"),
        _m("sv-plan", "plan"),  # extension: the verifier sees the planned a_t
        # bound: a fresh plan per check as the reference, i.e. a verifier that knows what a replan would do
        _m("sv-self", "self"),
        # the replan gate: P(a fresh plan differs by > tau) against its threshold calibrated for a 10% miss rate,
        # with the replan gap doubling after quick replans up to 16 actions (svvla-edge's default with a gate)
        _m("sv-gate", "gate", **_GATE),
        # the same gate, and between its replans every action past a chunk's first moved to its correction head's
        # estimate of a fresh plan's, at the paper's tau
        _m("sv-gate-correct", "gate", **_GATE, gate_correct=True, correct_min=GATE_CORRECT_MIN),
        # the paper's speculative-decoding family on the autoregressive planner: chunks of 4 actions executed
        # open loop, decoded greedily token by token, or drafted 4 tokens at a time and verified exactly
        replace(_m("ar", policy="open-loop"), planner="ar", decoding=(("decoding", "greedy"),)),
        replace(_m("spec-decoding", policy="open-loop"), planner="ar", decoding=SPEC_DECODING),
    )
}


@functools.cache
def shipped_operating_point() -> OperatingPoint:
    """Where `svvla-edge` runs the shipped (correcting) gate by default: the operating point stored in its folder,
    or the defaults' for a gate without one (or none shipped). Read when first asked, not at import."""
    from svvla.checkpoints import default_verifier_checkpoint

    path = default_verifier_checkpoint("gate")
    meta = json.loads((path / GATE_CONFIG_FILE).read_text()) if path is not None else {}
    return OperatingPoint(**meta.get("operating_point", {}))


def edge_default() -> str:
    """The method `svvla-edge` runs by default with the shipped (correcting) gate, by its grid name
    (`svvla eval --methods default` runs it under the name `default`)."""
    return shipped_operating_point().method()


# Any other point of sv's grid by name: `sv`, a checker variant (-plan, -no-image, -no-context, -self, -gate,
# -gate-correct), then EdgeConfig's name parts in order, each optional: -gripcheck (E_t on the gripper alone),
# -rel (E_t relative to the verifier's disagreement with the chunk's first action), -tau0.3, -miss0.2 (a gate's
# calibrated miss rate), -every8 (check every 8th action), -gap16 (no replan of a chunk younger than 16 actions),
# -backoff8 (double the replan gap after each quick replan, up to 8 actions), -budget6r24 (at most 6 deviation
# replans in a burst, one more earned every 24 steps), -confirm0.2 (a replan its own plan shows unneeded doubles
# the gap), -k16 (replan after 16 actions even without a deviation).
_SV_GRID = re.compile(r"sv(?P<variant>-plan|-no-image|-no-context|-self|-gate-correct|-gate)?" + parts_pattern())


# Open-loop execution of any horizon: base-k2, base-k16, ... (the clock sv's replans compete with).
_BASE_K = re.compile(r"base-k(?P<k>[1-9]\d*)")


VGRIP = "-vgrip"
PREFETCH = "+prefetch"
MOVING = "+moving"
_CREEP = re.compile(r"(?P<base>.+)\+creep(?P<n>[1-9]\d*)")
ALIGN = "+align"


# spec-decoding with other settings: spec-decoding-gamma6, spec-decoding-relax2, spec-decoding-gamma6-relax2
# (gamma: draft tokens per target pass; relax: a draft token within this many bins of the target's is accepted)
_SPEC = re.compile(r"spec-decoding(?:-gamma(?P<gamma>[1-9]\d*))?(?:-relax(?P<relax>\d+))?")


def method_named(name: str) -> Method:
    """The method a name stands for: `default`, a listed one, base-k<N>, or a point of sv's grid; any of
    them with `-vgrip` (the gripper command of every executed action from the (full) verifier) and then
    `+prefetch` (real time: ask for the next chunk before this one runs out), and then `+moving` (real time,
    sv: go on with the chunk while the replan after a deviation is computed) or `+creep<N>` (the same for sv,
    and each action executed while a prefetch or that replan computes spread over N steps), and then `+align`
    (real time: a late chunk starts at the action whose planned position is nearest the robot's)."""
    if name == DEFAULT:
        return replace(method_named(edge_default()), name=DEFAULT)
    if name in METHODS:
        return METHODS[name]
    if name.endswith("]") and "[" in name:  # a method with --set overrides, as result rows name it
        base_name, _, label = name[:-1].partition("[")
        return with_settings(method_named(base_name), parse_settings(label.split(",")))
    if name.endswith(ALIGN) and len(name) > len(ALIGN):
        base = method_named(name[: -len(ALIGN)])
        if base.pacing.align == "position":
            raise ValueError(f"method {name!r}: +align given twice")
        return replace(base, name=name, pacing=replace(base.pacing, align="position"))
    creep = _CREEP.fullmatch(name)
    if creep is not None:
        base = method_named(creep["base"])
        if base.pacing.keep_moving or not (base.edge.policy == "sv" or base.pacing.prefetch):
            raise ValueError(f"method {name!r}: +creep slows a chunk while the next computes: sv, or +prefetch")
        pacing = replace(base.pacing, keep_moving=base.edge.policy == "sv", stretch=int(creep["n"]))
        return replace(base, name=name, pacing=pacing)
    if name.endswith(MOVING) and len(name) > len(MOVING):
        base = method_named(name[: -len(MOVING)])
        if base.edge.policy != "sv" or base.pacing.keep_moving:
            raise ValueError(f"method {name!r}: +moving goes on with a chunk after a deviation: sv methods only")
        return replace(base, name=name, pacing=replace(base.pacing, keep_moving=True))
    if name.endswith(PREFETCH) and len(name) > len(PREFETCH):
        base = method_named(name[: -len(PREFETCH)])
        if base.pacing.prefetch or base.edge.policy == "verifier-action" or base.planner != "oft":
            raise ValueError(f"method {name!r}: {base.name} has no prefetching variant")
        return replace(base, name=name, pacing=replace(base.pacing, prefetch=True))
    if name.endswith(VGRIP) and len(name) > len(VGRIP):
        base = method_named(name[: -len(VGRIP)])
        if base.edge.gripper_check:
            raise ValueError(f"method {name!r}: -gripcheck compares the gripper alone, -vgrip leaves it out")
        edge = _edge(name, base.edge, verifier_gripper=True)
        return replace(base, name=name, edge=edge, verifier=base.verifier or "full")
    spec = _SPEC.fullmatch(name)
    if spec is not None:
        options = dict(SPEC_DECODING)
        options.update({k: spec[k] for k in ("gamma", "relax") if spec[k] is not None})
        return replace(METHODS["spec-decoding"], name=name, decoding=tuple(options.items()))
    base_k = _BASE_K.fullmatch(name)
    if base_k is not None:
        base = METHODS["base-k8"]
        return replace(base, name=name, edge=_edge(name, base.edge, execute_horizon=int(base_k["k"])))
    grid = _SV_GRID.fullmatch(name)
    if grid is None:
        known = ", ".join([DEFAULT, *METHODS])
        raise ValueError(
            f"unknown method {name!r}; known: {known}, base-k<N>, or "
            "sv[-plan|-no-image|-no-context|-self|-gate|-gate-correct][-gripcheck][-rel]-tau<X>[-miss<A>]-every<N>"
            "-gap<G>-backoff<B>-budget<C>r<R>-confirm<C>-k<K> (any of the parts), "
            "any of them with -vgrip and then +prefetch, +moving or +creep<N>, and then +align; "
            "spec-decoding[-gamma<G>][-relax<R>]"
        )
    settings = parts_settings(grid.groupdict())
    if "gate_miss" in settings and grid["variant"] not in ("-gate", "-gate-correct"):
        raise ValueError(f"method {name!r}: -miss sets the replan gate's miss rate (sv-gate-...)")
    base = METHODS["sv" + (grid["variant"] or "")]
    return replace(base, name=name, edge=_edge(name, base.edge, **settings))


def _edge(name: str, edge: EdgeConfig, **settings: Any) -> EdgeConfig:
    """`edge` with `settings`; what `EdgeConfig` refuses is said for the method's name."""
    try:
        return replace(edge, **settings)
    except ValueError as exc:
        raise ValueError(f"method {name!r}: {exc}") from None


def with_settings(method: Method, settings: dict[str, Any]) -> Method:
    """`method` with EdgeConfig fields overridden; its name says so (`sv-gate[gate_miss=0.2]`), so rows of
    the plain method and of the overridden one never mix. The combination is validated here."""
    if not settings:
        return method
    label = ",".join(f"{k}={v}" for k, v in settings.items())
    out = replace(method, name=f"{method.name}[{label}]", overrides=tuple(settings.items()))
    out.edge_config(1.0)  # EdgeConfig refuses what does not go together
    return out


def resolve(names: list[str], realtime: bool = False) -> list[Method]:
    """The methods named, in order; a clear error for unknown ones and for those this mode cannot run."""
    out = []
    for name in names:
        m = method_named(name)
        if m.hides_latency and not realtime:
            raise ValueError(f"method {name!r} runs only with --realtime (it hides real latency)")
        if realtime and m.verifier == "self":
            raise ValueError(f"method {name!r} checks with a planner pass per step: no real-time variant")
        if realtime and m.planner != "oft":
            raise ValueError(
                f"method {name!r}: real time pads each planner call to a latency, and an autoregressive chunk costs "
                "a pass per decoding step; its cost is projected from its passes instead (docs/speculative-decoding.md)"
            )
        if realtime and m.edge.policy == "verifier-action":
            raise ValueError(f"method {name!r} has no real-time variant")
        out.append(m)
    return out
