"""How the edge executes chunks (`EdgeConfig`): the one schema the runtime, `svvla-edge` and `svvla eval` share.

Each field is declared once, with what it means (`knob`): that text is its `svvla-edge` flag's help (for
the fields that have a flag), `--set key=value` reaches every field, and a field with a name part is how
`svvla eval`'s method names spell it (`sv-gate-tau0.1-miss0.2-backoff16`): the name grammar
(`evaluation/methods.py`), the gate's operating-point names and the flags are all read from here. The
rules of what goes together are `__post_init__`'s, the one place they are checked.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Literal, get_args

Policy = Literal["sv", "open-loop", "verifier-action"]
Align = Literal["time", "position"]


def knob(
    default: Any,
    doc: str,
    *,
    flag: str | None = None,
    part: str | None = None,
    then: tuple[str, str] | None = None,
    zero: bool = False,
) -> Any:
    """An `EdgeConfig` field: its default and meaning; `flag`: its `svvla-edge` flag ("" for `--<name>`);
    `part`: how a method name spells it (`-tau`, then the value; a bool's part alone); `then`: (a letter, a
    field) whose value follows this one's in the same part (`-budget6r24`: ("r", "budget_refill")); `zero`:
    an int part may spell 0 (`-gap0`)."""
    return field(default=default, metadata={"doc": doc, "flag": flag, "part": part, "then": then, "zero": zero})


@dataclass(frozen=True)
class EdgeConfig:
    """How the edge executes chunks. The fields with a name part come in the order method names spell them."""

    policy: Policy = knob(
        "sv", "sv: verify every step (SV-VLA); open-loop: BASE; verifier-action: the no-replanning ablation", flag=""
    )
    gripper_check: bool = knob(
        False, "sv: E_t compares the gripper command alone (where the verifier is sharpest)", flag="", part="-gripcheck"
    )
    relative_check: bool = knob(
        False,
        "sv: E_t measures how far a'_t - a_t has moved since the chunk's first action (one more verifier call per "
        "chunk), so a verifier that disagrees with every fresh plan does not replan each step",
        flag="",
        part="-rel",
    )
    tau: float = knob(0.2, "the deviation threshold in (0, 1) (a replan gate: the head it reads)", flag="", part="-tau")
    gate_miss: float = knob(
        0.1,
        "a replan gate: the share of needed replans its calibrated threshold may miss",
        flag="--miss-rate",
        part="-miss",
    )
    verify_every: int = knob(
        1, "sv: check every N-th action of a chunk (the paper's official code: 8)", flag="", part="-every"
    )
    min_replan_gap: int = knob(
        0,
        "sv: never replan a chunk younger than this many actions; a rejected action executes the verifier's a'_t "
        "(a gate leaves them unchecked, a correcting gate corrects them; 0: every rejection replans, as in the paper)",
        flag="",
        part="-gap",
        zero=True,
    )
    replan_backoff: int = knob(
        0,
        "sv: after a replan of a chunk no older than the current gap, double the gap (1, 2, 4, ... up to this many "
        "actions; 0: off) and check no chunk younger than it; a chunk that outlives it resets it",
        flag="",
        part="-backoff",
    )
    replan_budget: int = knob(
        0,
        "sv: a token bucket of deviation replans: at most this many in a burst (0: no budget), one more earned "
        "every budget_refill steps; a replan it denies is deferred (the chunk runs on, corrected by a correcting "
        "gate). A used-up chunk is replanned whatever the budget",
        part="-budget",
        then=("r", "budget_refill"),
    )
    budget_refill: int = knob(24, "the replan budget earns one replan every this many steps")
    confirm_tau: float = knob(
        0.0,
        "sv with a backoff: a deviation replan whose own plan lies within this of the a_t it replaced (E*_t, known "
        "when it arrives, at no extra call) was a false alarm and doubles the gap as a quick replan does (0: off)",
        part="-confirm",
    )
    execute_horizon: int | None = knob(
        None,
        "actions executed per chunk at most (default: chunk; open-loop: BASE's horizon; sv: replan after them "
        "even without a deviation)",
        flag="",
        part="-k",
    )
    chunk: int = knob(64, "at most this many actions of each plan are used", flag="")
    verifier_gripper: bool = knob(False, "every executed action takes its gripper command from the verifier")
    gate_correct: bool = knob(
        False,
        "a replan gate with a correction head: every action of a chunk past its first executes the gate's estimate "
        "of what a fresh plan would do now (the planned a_t plus a residual); replans as before",
    )
    correct_min: float = knob(0.0, "gate_correct: keep a_t as planned where the correction moves it by E_t <= this")
    plan_timeout: float = knob(5.0, "seconds to wait for one chunk")
    max_consecutive_faults: int = knob(100, "hold steps in a row before the episode is given up")
    gripper_index: int = knob(6, "the gripper command's place in an action")

    def __post_init__(self) -> None:
        if self.policy not in get_args(Policy):
            raise ValueError(f"policy must be 'sv', 'open-loop' or 'verifier-action', not {self.policy!r}")
        if not 0.0 < self.tau < 1.0:
            raise ValueError("tau must lie in (0, 1)")
        if self.chunk < 1:
            raise ValueError("chunk must be >= 1")
        if self.execute_horizon is not None and not 1 <= self.execute_horizon <= self.chunk:
            raise ValueError("execute_horizon must lie in [1, chunk]")
        if not 1 <= self.verify_every <= self.chunk:
            raise ValueError("verify_every must lie in [1, chunk]")
        if not 0 <= self.min_replan_gap <= self.chunk:
            raise ValueError("min_replan_gap must lie in [0, chunk]")
        if not 0 <= self.replan_backoff <= self.chunk:
            raise ValueError("replan_backoff must lie in [0, chunk]")
        if not 0.0 <= self.confirm_tau < 1.0:
            raise ValueError("confirm_tau must lie in [0, 1)")
        if self.confirm_tau and not self.replan_backoff:
            raise ValueError("confirm_tau moves the replan backoff: it needs replan_backoff")
        if self.replan_budget < 0 or self.budget_refill < 1:
            raise ValueError("replan_budget must be >= 0 and budget_refill >= 1")
        if self.replan_budget and self.policy != "sv":
            raise ValueError("replan_budget limits deviation replans: it needs policy 'sv'")
        if self.relative_check and self.policy != "sv":
            raise ValueError("relative_check is a way of checking: it needs policy 'sv'")
        if not 0.0 <= self.gate_miss < 1.0:
            raise ValueError("gate_miss must lie in [0, 1)")
        if self.gate_correct and (self.policy != "sv" or self.verifier_gripper or self.relative_check):
            raise ValueError(
                "gate_correct (a correcting replan gate) runs with policy 'sv' only, and has no reference action "
                "for verifier_gripper or relative_check"
            )
        if not 0.0 <= self.correct_min < 1.0:
            raise ValueError("correct_min must lie in [0, 1)")
        if self.gripper_check and self.verifier_gripper:
            raise ValueError("gripper_check compares the gripper alone; verifier_gripper leaves it out: pick one")

    @property
    def horizon(self) -> int:
        return self.execute_horizon or self.chunk


@dataclass(frozen=True)
class RealtimeConfig:
    """Wall-clock pacing: the environment steps at `hz` whatever the planner does."""

    hz: float = 20.0
    prefetch: bool = False
    lead_steps: int | None = None  # prefetch this many actions before the chunk's end (None: from the measured latency)
    # sv: on a deviation, ask for a new chunk but keep executing the current one (unchecked) until it arrives,
    # then start the new one where the robot is (index = moves since the request); hold only past its end
    keep_moving: bool = False
    # where a late chunk starts: "time", at the index of the moves made since its observation (right when
    # the robot stood still or ran that chunk's own prefix); "position", at the action whose planned
    # end-effector position (the observation's, plus the chunk's position deltas) is nearest where the
    # robot is now (right when it ran another chunk meanwhile: keep_moving, prefetch)
    align: Align = "time"
    # with prefetch or keep_moving: each action executed while the next chunk computes is spread over this many
    # steps (its motion split in equal parts, the gripper as planned), so the robot creeps along the chunk it
    # holds and uses fewer of its actions before the new one arrives (1: at full speed)
    stretch: int = 1
    position_scale: float = 0.05  # metres per unit of an action's first three dimensions (LIBERO's OSC_POSE)

    def __post_init__(self) -> None:
        if self.hz <= 0:
            raise ValueError("hz must be positive")
        if self.align not in ("time", "position"):
            raise ValueError(f"align must be 'time' or 'position', not {self.align!r}")
        if self.position_scale <= 0:
            raise ValueError("position_scale must be positive")
        if self.stretch < 1:
            raise ValueError("stretch must be >= 1")
        if self.stretch > 1 and not (self.keep_moving or self.prefetch):
            raise ValueError("stretch slows moves made while the next chunk computes: it needs prefetch or keep_moving")
        if self.lead_steps is not None and self.lead_steps < 1:
            raise ValueError("lead_steps must be >= 1")


SETTABLE = {f.name: f for f in fields(EdgeConfig) if f.name not in ("plan_timeout",)}
"""EdgeConfig fields `--set key=value` reaches (the plan timeout has its own flag)."""


def _kind(name: str) -> type:
    """The type a field's values take (an int that may be None counts as int)."""
    default = SETTABLE[name].default
    if isinstance(default, bool):
        return bool
    if isinstance(default, int) or default is None:
        return int
    return type(default)


def parse_value(key: str, text: str) -> Any:
    """One field's value from text, typed by the field (an int field that may be None takes `none`)."""
    kind, text = _kind(key), text.strip()
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(text)
        return text.lower() in ("true", "1")
    if kind is int:
        return None if text.lower() == "none" and SETTABLE[key].default is None else int(text)
    return kind(text)


def parse_settings(items: list[str]) -> dict[str, Any]:
    """`key=value` strings -> EdgeConfig field values, typed by the field (int, float, bool, str, or an int
    that may be `none`); a clear error for an unknown key or a value of the wrong kind."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in SETTABLE:
            raise ValueError(f"--set {item!r}: want key=value with key one of {', '.join(sorted(SETTABLE))}")
        try:
            out[key] = parse_value(key, raw)
        except ValueError:
            raise ValueError(f"--set {item!r}: {key} takes a {_kind(key).__name__}") from None
    return out


def settings_of(fragment: Mapping[str, Any], what: str) -> dict[str, Any]:
    """A stored `EdgeConfig` fragment (a gate's operating point), its keys checked and its values typed."""
    unknown = sorted(set(fragment) - set(SETTABLE))
    if unknown:
        raise ValueError(f"{what}: {', '.join(unknown)} {'is' if len(unknown) == 1 else 'are'} not EdgeConfig fields")
    out = {}
    for key, value in fragment.items():
        try:
            out[key] = parse_value(key, value) if isinstance(value, str) else value
        except ValueError:
            raise ValueError(f"{what}: {key} takes a {_kind(key).__name__}, not {value!r}") from None
        if _kind(key) is float and isinstance(out[key], int) and not isinstance(out[key], bool):
            out[key] = float(out[key])
    return out


# ---- svvla-edge's flags, from the schema -------------------------------------------------------------


def flagged() -> list[Any]:
    """The fields `svvla-edge` has a flag for, in declaration order."""
    return [f for f in fields(EdgeConfig) if f.metadata.get("flag") is not None]


def add_flags(parser: argparse.ArgumentParser) -> None:
    """A flag for each flagged field (default: unset, so that only what the user gives overrides the
    checker's defaults), and `--set KEY=VALUE` for any field."""
    for f in flagged():
        flag = f.metadata["flag"] or "--" + f.name.replace("_", "-")
        default = f"default {f.default}" if f.default is not MISSING else ""
        doc = f"{f.metadata['doc']} ({default})" if f.default not in (None, False) else f.metadata["doc"]
        if _kind(f.name) is bool:
            parser.add_argument(flag, dest=f.name, action="store_const", const=True, default=None, help=doc)
        elif f.name == "policy":
            parser.add_argument(flag, dest=f.name, choices=get_args(Policy), help=doc)
        else:
            parser.add_argument(flag, dest=f.name, type=_kind(f.name), default=None, help=doc)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set any EdgeConfig field by name (e.g. --set gate_miss=0.2 --set verify_every=4); wins over the flags",
    )


def explicit_settings(args: argparse.Namespace) -> dict[str, Any]:
    """What the user set: the flags given, then `--set` (which wins)."""
    given = {f.name: getattr(args, f.name) for f in flagged() if getattr(args, f.name, None) is not None}
    return {**given, **parse_settings(args.set)}


def resolve_config(defaults: Mapping[str, Any], explicit: Mapping[str, Any], **fixed: Any) -> EdgeConfig:
    """The one precedence rule: `EdgeConfig`'s defaults, then the checker's (`defaults`: a gate's backoff and
    operating point), then what the user set (`explicit`), then what the caller fixes (the plan timeout)."""
    return EdgeConfig(**{**defaults, **explicit, **fixed})


# ---- method names, from the schema ---------------------------------------------------------------------


def _value_pattern(name: str) -> str:
    kind = _kind(name)
    if kind is float:
        return r"0?\.\d+"
    return r"\d+" if SETTABLE[name].metadata.get("zero") else r"[1-9]\d*"


def _spell(name: str, value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def named_fields() -> list[Any]:
    """The fields method names spell, in the order they spell them."""
    return [f for f in fields(EdgeConfig) if f.metadata.get("part")]


def parts_pattern() -> str:
    """The regular expression of the name parts, each optional, in order (groups named by field)."""
    out = []
    for f in named_fields():
        part = re.escape(f.metadata["part"])
        if _kind(f.name) is bool:
            out.append(f"(?P<{f.name}>{part})?")
            continue
        then = f.metadata.get("then")
        tail = f"{then[0]}(?P<{then[1]}>{_value_pattern(then[1])})" if then else ""
        out.append(f"(?:{part}(?P<{f.name}>{_value_pattern(f.name)}){tail})?")
    return "".join(out)


def parts_settings(groups: Mapping[str, str | None]) -> dict[str, Any]:
    """The fields a name's parts set (a `parts_pattern` match's groups); a part left out sets nothing."""
    out: dict[str, Any] = {}
    for name, text in groups.items():
        if text is None or name not in SETTABLE:
            continue
        out[name] = True if _kind(name) is bool else parse_value(name, text)
    return out


def spell_parts(settings: Mapping[str, Any], base: Mapping[str, Any], always: tuple[str, ...] = ()) -> str:
    """The name parts of `settings` that differ from `base` (and those in `always`), in order."""
    out = []
    for f in named_fields():
        value = settings.get(f.name, base.get(f.name))
        then = f.metadata.get("then")
        later = settings.get(then[1], base.get(then[1])) if then else None
        if f.name not in always and value == base.get(f.name):
            if not then or later == base.get(then[1]):
                continue
        if _kind(f.name) is bool:
            out.append(f.metadata["part"] if value else "")
            continue
        tail = f"{then[0]}{_spell(then[1], later)}" if then else ""
        out.append(f"{f.metadata['part']}{_spell(f.name, value)}{tail}")
    return "".join(out)
