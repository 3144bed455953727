"""The execution methods `svvla eval` compares, by name (paper Tables 1-3)."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from typing import Any

from svvla.client.config import parse_settings
from svvla.client.gate import GATE_BACKOFF, GATE_CONFIG_FILE, GATE_CORRECT_MIN, OperatingPoint
from svvla.client.runtime import EdgeConfig

SPEC_DECODING = (("decoding", "speculative"), ("gamma", "4"), ("relax", "0"))  # Spec-VLA, exact acceptance


@dataclass(frozen=True)
class Method:
    """How the edge executes chunks, and which verifier variant it needs (None: no verifier)."""

    name: str
    policy: str
    horizon: int | None = None
    tau: float = 0.2
    verify_every: int = 1
    min_replan_gap: int = 0  # a younger chunk executes the verifier's a'_t on rejection, no replan
    verifier_gripper: bool = False  # every executed action takes the verifier's gripper command
    gripper_check: bool = False  # E_t compares the gripper command alone
    relative_check: bool = False  # E_t: the change of a'_t - a_t since the chunk's first action
    prefetch: bool = False  # real-time mode only: ask for the next chunk before this one runs out
    keep_moving: bool = False  # real-time sv only: on a deviation, go on with the chunk until the new one arrives
    stretch: int = 1  # real time with keep_moving: steps each action takes while the replan computes
    align_position: bool = False  # real time: a late chunk starts where its planned path is nearest the robot
    gate_miss: float = 0.1  # verifier "gate": the miss rate of its calibrated replan threshold
    replan_backoff: int = 0  # sv: double the replan gap after each quick replan, up to this many actions
    replan_budget: int = 0  # sv: a token bucket of deviation replans, this many in a burst (0: none) ...
    budget_refill: int = 24  # ... one more earned every this many steps
    confirm_tau: float = 0.0  # sv with a backoff: a replan its own plan shows unneeded (E*_t <= this) doubles the gap
    gate_correct: bool = False  # verifier "gate": execute its correction head's action between replans
    correct_min: float = 0.0  # gate_correct: a correction moving a_t by E_t <= this keeps a_t
    verifier: str | None = None  # "full", "no-context", "no-image", "plan", "gate"; "self": a fresh plan (a bound)
    overrides: tuple[tuple[str, Any], ...] = ()  # EdgeConfig fields set by name (`--set key=value`)
    planner: str = "oft"  # which planner serves it: "oft", or "ar" (autoregressive, `svvla eval --ar-planner`)
    decoding: tuple[tuple[str, str], ...] = ()  # the ar planner's server options (decoding, gamma, relax)

    def edge_config(self, plan_timeout: float) -> EdgeConfig:
        """The runtime's config for this method; `overrides` (from `--set`) win over the name's settings."""
        return replace(self._named_config(plan_timeout), **dict(self.overrides))

    def _named_config(self, plan_timeout: float) -> EdgeConfig:
        return EdgeConfig(
            policy=self.policy,  # type: ignore[arg-type]
            tau=self.tau,
            execute_horizon=self.horizon,
            verify_every=self.verify_every,
            min_replan_gap=self.min_replan_gap,
            verifier_gripper=self.verifier_gripper,
            gripper_check=self.gripper_check,
            relative_check=self.relative_check,
            gate_miss=self.gate_miss,
            replan_backoff=self.replan_backoff,
            replan_budget=self.replan_budget,
            budget_refill=self.budget_refill,
            confirm_tau=self.confirm_tau,
            gate_correct=self.gate_correct,
            correct_min=self.correct_min,
            plan_timeout=plan_timeout,
        )


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("base-k8", "open-loop", horizon=8),
        Method("base-k64", "open-loop", horizon=64),
        Method("base-k1", "open-loop", horizon=1),  # replan every step: what sv becomes when E_t > tau each step
        Method("sv", "sv", tau=0.2, verifier="full"),
        Method("sv-tau0.1", "sv", tau=0.1, verifier="full"),
        Method("sv-tau0.4", "sv", tau=0.4, verifier="full"),
        Method("sv-every4", "sv", tau=0.2, verify_every=4, verifier="full"),
        Method("sv-every8", "sv", tau=0.2, verify_every=8, verifier="full"),  # the official code's setting
        Method("sv-no-context", "sv", tau=0.2, verifier="no-context"),
        Method("sv-no-image", "sv", tau=0.2, verifier="no-image"),
        Method("sv-no-replan", "verifier-action", verifier="full"),
        Method("sv-plan", "sv", tau=0.2, verifier="plan"),  # extension: the verifier sees the planned a_t
        # bound: a fresh plan per check as the reference, i.e. a verifier that knows what a replan would do
        Method("sv-self", "sv", tau=0.2, verifier="self"),
        # the replan gate: P(a fresh plan differs by > tau) against its threshold calibrated for a 10% miss rate,
        # with the replan gap doubling after quick replans up to 16 actions (svvla-edge's default with a gate)
        Method("sv-gate", "sv", tau=0.2, verifier="gate", replan_backoff=GATE_BACKOFF),
        # the same gate, and between its replans every action past a chunk's first moved to its correction head's
        # estimate of a fresh plan's, at the paper's tau (svvla-edge's default: the gate's operating point)
        Method(
            "sv-gate-correct",
            "sv",
            tau=0.2,
            verifier="gate",
            replan_backoff=GATE_BACKOFF,
            gate_correct=True,
            correct_min=GATE_CORRECT_MIN,
        ),
        Method("base-k8+prefetch", "open-loop", horizon=8, prefetch=True),
        Method("base-k64+prefetch", "open-loop", horizon=64, prefetch=True),
        Method("sv+prefetch", "sv", tau=0.2, verifier="full", prefetch=True),
        # the paper's speculative-decoding family on the autoregressive planner: chunks of 4 actions executed
        # open loop, decoded greedily token by token, or drafted 4 tokens at a time and verified exactly
        Method("ar", "open-loop", planner="ar", decoding=(("decoding", "greedy"),)),
        Method("spec-decoding", "open-loop", planner="ar", decoding=SPEC_DECODING),
    )
}


def shipped_operating_point() -> OperatingPoint:
    """Where `svvla-edge` runs the shipped (correcting) gate by default: the operating point stored in its folder,
    or the constants' for a gate without one (or none shipped)."""
    from svvla.server.defaults import default_verifier_checkpoint

    path = default_verifier_checkpoint("gate")
    meta = json.loads((path / GATE_CONFIG_FILE).read_text()) if path is not None else {}
    return OperatingPoint.model_validate(meta.get("operating_point", {}))


EDGE_DEFAULT = shipped_operating_point().method()
"""The method `svvla-edge` runs by default with the shipped (correcting) gate, by its grid name."""


# Any other point of sv's grid by name, parts in this order: sv-tau0.3, sv-every8, sv-gap8, sv-k16,
# sv-tau0.3-every8-gap16-k16 (tau; verify every N-th action; no replan of a chunk younger than G actions;
# replan after K actions even without a deviation: a clock with early cancel); sv-plan-..., sv-no-image-...,
# sv-no-context-..., sv-self-... the same with that verifier variant; sv-gripcheck-... E_t on the gripper command alone;
# sv-rel-... E_t relative to the verifier's disagreement with the chunk's first action; sv-gate-tau0.2-miss0.2 the
# replan gate at that tau with its threshold calibrated for that miss rate (-miss: the gate only); sv-gate-correct-...
# the same executing the gate's corrections between replans (a gate with a correction head); -backoff8 doubles
# the replan gap after each quick replan, up to 8 actions (replans that keep coming back cost no more than base-k8);
# -budget6r24 a replan budget: at most 6 deviation replans in a burst, one more earned every 24 steps;
# -confirm0.2 a replan its own plan shows unneeded (its first action within 0.2 of the a_t it replaced) doubles the gap.
_SV_GRID = re.compile(
    r"sv(?P<variant>-plan|-no-image|-no-context|-self|-gate-correct|-gate)?(?P<grip>-gripcheck)?(?P<rel>-rel)?"
    r"(?:-tau(?P<tau>0?\.\d+))?(?:-miss(?P<miss>0?\.\d+))?(?:-every(?P<every>[1-9]\d*))?"
    r"(?:-gap(?P<gap>\d+))?(?:-backoff(?P<backoff>[1-9]\d*))?"
    r"(?:-budget(?P<budget>[1-9]\d*)r(?P<refill>[1-9]\d*))?"
    r"(?:-confirm(?P<confirm>0?\.\d+))?"
    r"(?:-k(?P<k>[1-9]\d*))?"
)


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
    """The method a name stands for: a listed one, base-k<N>, or a point of sv's tau x verify-every x
    gap grid; any of them with `-vgrip` (the gripper command of every executed action from the (full)
    verifier) and then `+prefetch` (real time: ask for the next chunk before this one runs out), and then
    `+moving` (real time, sv: go on with the chunk while the replan after a deviation is computed) or
    `+creep<N>` (the same for sv, and each action executed while a prefetch or that replan computes spread
    over N steps), and then
    `+align` (real time: a late chunk starts at the action whose planned position is nearest the robot's)."""
    if name in METHODS:
        return METHODS[name]
    if name.endswith("]") and "[" in name:  # a method with --set overrides, as result rows name it
        base_name, _, label = name[:-1].partition("[")
        return with_settings(method_named(base_name), parse_settings(label.split(",")))
    if name.endswith(ALIGN) and len(name) > len(ALIGN):
        base = method_named(name[: -len(ALIGN)])
        if base.align_position:
            raise ValueError(f"method {name!r}: +align given twice")
        return replace(base, name=name, align_position=True)
    creep = _CREEP.fullmatch(name)
    if creep is not None:
        base = method_named(creep["base"])
        if base.keep_moving or not (base.policy == "sv" or base.prefetch):
            raise ValueError(f"method {name!r}: +creep slows a chunk while the next computes: sv, or +prefetch")
        return replace(base, name=name, keep_moving=base.policy == "sv", stretch=int(creep["n"]))
    if name.endswith(MOVING) and len(name) > len(MOVING):
        base = method_named(name[: -len(MOVING)])
        if base.policy != "sv" or base.keep_moving:
            raise ValueError(f"method {name!r}: +moving goes on with a chunk after a deviation: sv methods only")
        return replace(base, name=name, keep_moving=True)
    if name.endswith(PREFETCH) and len(name) > len(PREFETCH):
        base = method_named(name[: -len(PREFETCH)])
        if base.prefetch or base.policy == "verifier-action" or base.planner != "oft":
            raise ValueError(f"method {name!r}: {base.name} has no prefetching variant")
        return replace(base, name=name, prefetch=True)
    if name.endswith(VGRIP) and len(name) > len(VGRIP):
        base = method_named(name[: -len(VGRIP)])
        if base.gripper_check:
            raise ValueError(f"method {name!r}: -gripcheck compares the gripper alone, -vgrip leaves it out")
        return replace(base, name=name, verifier_gripper=True, verifier=base.verifier or "full")
    spec = _SPEC.fullmatch(name)
    if spec is not None:
        options = dict(SPEC_DECODING)
        options.update({k: spec[k] for k in ("gamma", "relax") if spec[k] is not None})
        return replace(METHODS["spec-decoding"], name=name, decoding=tuple(options.items()))
    base = _BASE_K.fullmatch(name)
    if base is not None:
        if int(base["k"]) > 64:
            raise ValueError(f"method {name!r}: the execution horizon must not exceed the chunk (64)")
        return replace(METHODS["base-k8"], name=name, horizon=int(base["k"]))
    grid = _SV_GRID.fullmatch(name)
    if grid is None:
        known = ", ".join(METHODS)
        raise ValueError(
            f"unknown method {name!r}; known: {known}, base-k<N>, or "
            "sv[-plan|-no-image|-no-context|-self|-gate|-gate-correct][-gripcheck][-rel]-tau<X>[-miss<A>]-every<N>"
            "-gap<G>"
            "-backoff<B>-budget<C>r<R>-confirm<C>-k<K> (any of the parts), "
            "any of them with -vgrip and then +prefetch, +moving or +creep<N>, and then +align; "
            "spec-decoding[-gamma<G>][-relax<R>]"
        )
    tau = float(grid["tau"]) if grid["tau"] else METHODS["sv"].tau
    every = int(grid["every"]) if grid["every"] else 1
    gap = int(grid["gap"]) if grid["gap"] else 0
    k = int(grid["k"]) if grid["k"] else None
    miss = float(grid["miss"]) if grid["miss"] else METHODS["sv-gate"].gate_miss
    if grid["miss"] and grid["variant"] not in ("-gate", "-gate-correct"):
        raise ValueError(f"method {name!r}: -miss sets the replan gate's miss rate (sv-gate-...)")
    if not 0.0 < tau < 1.0:
        raise ValueError(f"method {name!r}: tau must lie in (0, 1)")
    if max(gap, every, k or 0, int(grid["backoff"] or 0)) > 64:
        raise ValueError(f"method {name!r}: verify-every, gap, backoff and k must not exceed the chunk (64)")
    base = METHODS["sv" + (grid["variant"] or "")]
    return replace(
        base,
        name=name,
        tau=tau,
        verify_every=every,
        min_replan_gap=gap,
        horizon=k,
        gripper_check=bool(grid["grip"]),
        relative_check=bool(grid["rel"]),
        gate_miss=miss,
        replan_backoff=int(grid["backoff"]) if grid["backoff"] else base.replan_backoff,
        replan_budget=int(grid["budget"]) if grid["budget"] else base.replan_budget,
        budget_refill=int(grid["refill"]) if grid["refill"] else base.budget_refill,
        confirm_tau=float(grid["confirm"]) if grid["confirm"] else base.confirm_tau,
    )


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
        if (m.prefetch or m.keep_moving or m.align_position or m.stretch > 1) and not realtime:
            raise ValueError(f"method {name!r} runs only with --realtime (it hides real latency)")
        if realtime and m.verifier == "self":
            raise ValueError(f"method {name!r} checks with a planner pass per step: no real-time variant")
        if realtime and m.planner != "oft":
            raise ValueError(
                f"method {name!r}: real time pads each planner call to a latency, and an autoregressive chunk costs "
                "a pass per decoding step; its cost is projected from its passes instead (docs/speculative-decoding.md)"
            )
        if realtime and m.policy == "verifier-action":
            raise ValueError(f"method {name!r} has no real-time variant")
        out.append(m)
    return out
