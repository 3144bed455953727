"""The execution methods `svvla eval` compares, by name (paper Tables 1-3)."""

from __future__ import annotations

from dataclasses import dataclass

from svvla.client.runtime import EdgeConfig


@dataclass(frozen=True)
class Method:
    """How the edge executes chunks, and which verifier variant it needs (None: no verifier)."""

    name: str
    policy: str
    horizon: int | None = None
    tau: float = 0.2
    verify_every: int = 1
    prefetch: bool = False  # real-time mode only: ask for the next chunk before this one runs out
    verifier: str | None = None  # "full", "no-context", "no-image"
    missing: str | None = None  # why the method cannot run yet

    def edge_config(self, plan_timeout: float) -> EdgeConfig:
        return EdgeConfig(
            policy=self.policy,  # type: ignore[arg-type]
            tau=self.tau,
            execute_horizon=self.horizon,
            verify_every=self.verify_every,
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
        Method("base-k8+prefetch", "open-loop", horizon=8, prefetch=True),
        Method("base-k64+prefetch", "open-loop", horizon=64, prefetch=True),
        Method("sv+prefetch", "sv", tau=0.2, verifier="full", prefetch=True),
        Method("spec-decoding", "sv", missing="needs an autoregressive planner variant (its own issue)"),
    )
}


def resolve(names: list[str], realtime: bool = False) -> list[Method]:
    """The methods named, in order; a clear error for unknown or not-yet-runnable ones."""
    out = []
    for name in names:
        if name not in METHODS:
            raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
        if METHODS[name].missing:
            raise ValueError(f"method {name!r} cannot run: {METHODS[name].missing}")
        if METHODS[name].prefetch and not realtime:
            raise ValueError(f"method {name!r} runs only with --realtime (prefetching hides real latency)")
        if realtime and METHODS[name].policy == "verifier-action":
            raise ValueError(f"method {name!r} has no real-time variant")
        out.append(METHODS[name])
    return out
