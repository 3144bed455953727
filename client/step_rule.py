"""The edge's per-step decision, as one pure object: what to do with the chunk held this step.

`StepRule` knows nothing of planners, checkers, clocks or environments: given where the episode
stands (`ChunkState`) it says whether the chunk is used up, whether this step's action is checked,
how a check's score is judged (accept, correct with the verifier's a'_t, replan), how the replan
backoff moves (after a replan, and once its plan confirms or refutes it), and whether the replan
budget lets a replan go out. `EdgeRuntime` runs the same rule under any pacing (paused or wall clock).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from svvla.client.config import EdgeConfig

Use = Literal["none", "execute", "check", "adjust", "reference"]
"""What a step does with the chunk it holds: nothing (none held, or used up), execute the planned
action, check it first, execute the checker's correction of it without a verdict (a correcting gate
on a step the schedule does not check), or execute the verifier's a'_t instead (the no-replanning
ablation)."""

Verdict = Literal["accept", "correct", "replan"]


@dataclass(frozen=True)
class ChunkState:
    """Where the chunk held this step stands (`held` False: none)."""

    held: bool
    idx: int = 0  # index of the action due now
    first: int = 0  # index it started executing at (a late chunk in real time skips what ran meanwhile)
    gap: int = 1  # replan backoff: the youngest age that is checked

    @property
    def age(self) -> int:
        """Actions of this chunk executed so far."""
        return self.idx - self.first


class StepRule:
    """Algorithm 1's decisions, and the options beyond it, for one `EdgeConfig`."""

    def __init__(self, config: EdgeConfig, stands_in: bool = True, adjusts: bool = False) -> None:
        """`stands_in`: the checker gives a reference action a young chunk's rejected step can execute
        (the paper's verifier); a replan gate gives none, so it leaves chunks younger than the gap unchecked.
        `adjusts`: the checker corrects every planned action past a chunk's first (a gate's correction
        head), so a step the schedule leaves unchecked is adjusted rather than executed as planned."""
        self.config = config
        self.stands_in = stands_in
        self.adjusts = adjusts

    def exhausted(self, s: ChunkState) -> bool:
        """The chunk held has no action left within the execution horizon."""
        return s.held and s.idx >= self.config.horizon

    def use(self, s: ChunkState) -> Use:
        cfg = self.config
        if not s.held or self.exhausted(s):
            return "none"
        if s.idx <= s.first:  # a chunk's first action runs as planned: it was planned for now
            return "execute"
        if cfg.policy == "verifier-action":
            return "reference"
        if cfg.policy != "sv":
            return "execute"
        unchecked = bool(s.idx % cfg.verify_every) or s.age < self.youngest_checked(s)
        if unchecked:
            return "adjust" if self.adjusts else "execute"
        return "check"

    def judge(self, score: float, threshold: float, s: ChunkState) -> Verdict:
        """A check's verdict: its score against the threshold; a rejected step of a chunk younger than
        the replan gap executes the reference action instead, where the checker gives one."""
        if score <= threshold:
            return "accept"
        if self.stands_in and s.age < self.config.min_replan_gap:
            return "correct"
        return "replan"

    def youngest_checked(self, s: ChunkState) -> int:
        """The youngest age of the chunk held that is checked: the backoff's gap, and for a checker
        without a reference action (a replan gate) `min_replan_gap` too."""
        cfg = self.config
        floor = 0 if self.stands_in else cfg.min_replan_gap
        return max(s.gap if cfg.replan_backoff else 0, floor)

    def gap_after_replan(self, s: ChunkState) -> int:
        """The replan backoff's next gap: doubled (up to `replan_backoff`) after a quick replan (one made as
        soon as checks allowed), back to 1 after a chunk that outlived it. Without it a checker that never fires
        on the first few actions of a chunk (a replan gate) replans every few steps forever at gap 1. A gate's
        `min_replan_gap` is where the doubling starts (the checks begin there, so a replan there is quick)."""
        if not self.config.replan_backoff:
            return 1
        youngest = self.youngest_checked(s)
        return self._doubled(youngest) if s.age <= youngest else 1

    def _doubled(self, youngest: int) -> int:
        """The gap after a quick replan (or a false alarm) made when `youngest` was the youngest checked age."""
        return min(2 * max(youngest, 1), self.config.replan_backoff)

    def gap_after_plan(self, gap: int, youngest: int, needed: float) -> int:
        """The gap once a deviation replan's plan has arrived (`confirm_tau`): `needed` is its E*_t, the plan's
        first action against the a_t it replaced, and `youngest` the youngest checked age when it was asked. A
        false alarm (E*_t within `confirm_tau`) doubles the gap as a quick replan does; otherwise the age rule's
        `gap` stands."""
        if self.config.confirm_tau and needed <= self.config.confirm_tau:
            return max(gap, self._doubled(youngest))
        return gap

    @property
    def budget_full(self) -> int:
        """The replan budget's credit when full (an episode starts with it), in steps: `replan_budget` replans."""
        return self.config.replan_budget * self.config.budget_refill

    def budget_credit(self, credit: int, elapsed: int) -> int:
        """The replan budget's credit `elapsed` steps after it held `credit`, counted in steps (exact): one
        step earned per step, a replan costs `budget_refill`, never more than `budget_full`."""
        return min(self.budget_full, credit + elapsed)

    def budget_allows(self, credit: int) -> bool:
        """Whether a deviation replan may go out now (always, without a budget)."""
        return not self.config.replan_budget or credit >= self.config.budget_refill

    def budget_spend(self, credit: int, elapsed: int) -> tuple[bool, int]:
        """A deviation replan asked `elapsed` steps after the budget held `credit`: whether it may go out, and
        the credit after it (spent if it goes, earned either way)."""
        credit = self.budget_credit(credit, elapsed)
        if not self.budget_allows(credit):
            return False, credit
        return True, credit - (self.config.budget_refill if self.config.replan_budget else 0)
