"""The executor next to the plant: applies published plans step by step (clock.executor = "plant").

On the real-time clock a step is 1 ms, and a round trip plant -> controller ->
plant over the bus in Python takes most of it.  With this executor the
controller publishes Plans (the inputs of steps ahead, indexed by absolute
plant step) and the plant applies them itself, so no step waits for an answer.

The swap rule is the anytime controller's (spikeloop/anytime.py): a plan is
applied only to the steps it was made for; one that arrives after its first
step was taken is discarded, never shifted; a newer plan replaces the older
ones from its first step on; a plan of zero steps withdraws every earlier one
from its first step on (or at once, when that step is already past: zero
current rather than a stale plan).  Plans are judged by
spikeloop.safety.validate_plan before they get here.

Per step the executor does a lookup among the few plans it holds and returns
a view of one row: nothing is allocated per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Held:
    first: int  # plant step of rows[0]
    end: int  # rows apply to steps first .. end - 1 (end shrinks when a newer plan takes over)
    rows: np.ndarray  # (steps, n_ctrl)
    made_at: int  # plant step of the observation it was predicted from
    lead: int  # steps between its arrival (the step the plant was about to take) and its first step
    solve_ms: float
    plan_id: int


class PlanExecutor:
    """The plans the plant holds, and the entry for each step."""

    def __init__(self) -> None:
        self.plans: list[Held] = []  # oldest first; their step ranges do not overlap
        self.installed = 0
        self.withdrawn = 0
        self.cut = -1  # the step from which the latest withdrawal applies

    def install(self, first: int, rows: np.ndarray, made_at: int, awaited: int, solve_ms: float = 0.0,
                plan_id: int = 0) -> Held | None:
        """A valid plan that arrived while the plant was about to take step `awaited`.

        A plan whose first step is past is refused by validate_plan; a
        withdrawal (no rows) of a past step takes effect at `awaited`.
        """
        start = max(first, awaited) if rows.shape[0] == 0 else first
        kept = []
        for p in self.plans:
            p.end = min(p.end, start)
            if p.end > max(p.first, awaited):
                kept.append(p)
        self.plans = kept
        if rows.shape[0] == 0:
            self.withdrawn += 1
            self.cut = max(self.cut, start)
            return None
        held = Held(first, first + rows.shape[0], rows, made_at, first - awaited, float(solve_ms), int(plan_id))
        self.plans.append(held)
        self.installed += 1
        return held

    def entry(self, s: int) -> tuple[Held, np.ndarray] | None:
        """The plan in use at step s and its row for s, or None where no plan covers s."""
        plans = self.plans
        while plans and plans[0].end <= s:  # steps are taken in order: what ended is gone for good
            plans.pop(0)
        for p in reversed(plans):
            if p.first <= s < p.end:
                return p, p.rows[s - p.first]
        return None

    def withdrawn_since(self, since: int, s: int) -> bool:
        """A withdrawal took effect after step `since` and by step s (no hold may bridge it)."""
        return since < self.cut <= s

    def clear(self) -> None:
        """Drop every plan (the controller is lost: nothing it sent may be applied later)."""
        self.plans = []

    def covered_until(self) -> int:
        """The first step past every plan held (0 when none)."""
        return max((p.end for p in self.plans), default=0)


def render(summary: dict) -> list[str]:
    """The plant's executor figures of a run's summary (none for the controller executor)."""
    lines = []
    lead, age, busy = (summary.get(k) or {} for k in ("plan_lead_steps", "plan_age_steps", "step_busy_ms"))
    if summary.get("executor") == "plant":
        if summary.get("start_wait_ms") is not None:
            lines.append(f"control clock started after {summary['start_wait_ms']:.0f} ms waiting for the first plan "
                         "(clock.start_on_plan)")
        if lead.get("n"):
            lines.append(
                f"plan lead [steps] over {lead['n']} applied steps (plant: plan arrived -> its first step): "
                f"p50 {lead['p50']:g}, p90 {lead['p90']:g}, p99 {lead['p99']:g}, max {lead['max']:g}"
            )
            lines.append(
                f"plan age at the plant [steps] (observation -> applied step): p50 {age['p50']:g}, "
                f"p90 {age['p90']:g}, p99 {age['p99']:g}, max {age['max']:g}"
            )
        else:
            lines.append("plan lead [steps]: no step applied from a plan")
    if busy.get("n"):
        lines.append(
            f"plant step work [ms] (a step's wall time less its waiting): p50 {busy['p50']:.3f}, "
            f"p90 {busy['p90']:.3f}, p99 {busy['p99']:.3f}, max {busy['max']:.2f}"
        )
    return lines
