"""Algorithm 1's curriculum: stages of shrinking success radius, promotion by windowed success rate.

Stage j > 1 starts from stage j-1's networks (actors, critics, targets; the trainer keeps them in memory and
also saves them at every stage end). Each stage first runs ``warmup_episodes`` episodes with exploration noise
and no network updates, filling the (cleared) replay buffer with transitions whose rewards use the new
threshold. A stage ends when the success rate over the last ``success_window`` episodes reaches
``promote_success_rate`` (converged, but not before ``min_episodes``, default 0), or after ``max_episodes``
episodes (not converged). Warm-up episodes count towards all three. ``--no-curriculum`` is one stage at the final threshold (the paper's ablation) with the whole
curriculum's episode budget.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from swarmctl.mission import Mission


@dataclass(frozen=True)
class Stage:
    """One stage of the plan (plain numbers, from the mission's ``curriculum``)."""

    index: int
    threshold_m: float
    max_episodes: int
    success_window: int
    promote_success_rate: float
    warmup_episodes: int
    min_episodes: int = 0
    """The stage may not converge before this many episodes (``StageSpec.min_episodes``)."""


def plan_stages(mission: Mission, curriculum: bool = True, max_episodes: int | None = None,
                warmup_episodes: int | None = None) -> list[Stage]:
    """The stages to train.

    Args:
        mission: a ``Mission``.
        curriculum: False trains directly at the final threshold (one stage, the final stage's promotion rule,
            and the sum of all stages' ``max_episodes`` as its budget).
        max_episodes: overrides every stage's ``max_episodes`` (``swarmctl train --episodes N``).
        warmup_episodes: overrides ``curriculum.warmup_episodes`` (``swarmctl train --warmup-episodes N``).
    """
    c = mission.curriculum
    specs = list(c.stages)
    warmup = c.warmup_episodes if warmup_episodes is None else int(warmup_episodes)
    if curriculum:
        stages = [
            Stage(
                index=i,
                threshold_m=s.threshold_m,
                max_episodes=max_episodes if max_episodes is not None else s.max_episodes,
                success_window=s.success_window,
                promote_success_rate=s.promote_success_rate,
                warmup_episodes=warmup,
                min_episodes=s.min_episodes,
            )
            for i, s in enumerate(specs)
        ]
    else:
        last = specs[-1]
        budget = max_episodes if max_episodes is not None else sum(s.max_episodes for s in specs)
        stages = [
            Stage(
                index=0,
                threshold_m=last.threshold_m,
                max_episodes=budget,
                success_window=last.success_window,
                promote_success_rate=last.promote_success_rate,
                warmup_episodes=warmup,
                min_episodes=last.min_episodes,
            )
        ]
    return stages


@dataclass
class StageOutcome:
    """How a stage ended (``converged`` False means it stopped at ``max_episodes``)."""

    index: int
    threshold_m: float
    episodes: int
    converged: bool
    episodes_to_converge: int | None
    final_success_rate: float
    updates: int
    wall_s: float
    policy_checks: list = field(default_factory=list)
    """(stage episode, noise-free success rate) of every promotion check."""

    def to_dict(self) -> dict:
        return asdict(self)


class StageTracker:
    """Counts a stage's episodes and decides promotion.

    Promotion needs the success rate over the last ``success_window`` training episodes (with exploration noise)
    to reach ``promote_success_rate`` *and*, if a ``check`` is given to ``record``, the noise-free policy to reach
    it too on ``check()``'s fresh episodes. Noisy training episodes alone overstate the policy: measured here, a
    policy that succeeded in 90 % of its noisy episodes could stall just outside the radius without the noise.
    After a failed check the next one waits ``success_window // 2`` episodes.
    """

    def __init__(self, stage: Stage) -> None:
        self.stage = stage
        self.episodes = 0
        self.window: deque[bool] = deque(maxlen=stage.success_window)
        self.converged_at: int | None = None
        self.next_check = 0
        self.checks: list[tuple[int, float]] = []

    @property
    def in_warmup(self) -> bool:
        """True while the stage's first ``warmup_episodes`` episodes are running (no updates)."""
        return self.episodes < self.stage.warmup_episodes

    @property
    def success_rate(self) -> float:
        """Success rate over the window so far (0 with no episodes)."""
        return sum(self.window) / len(self.window) if self.window else 0.0

    @property
    def criterion_met(self) -> bool:
        """The window is full and its success rate reaches the promotion rate."""
        return (
            len(self.window) == self.stage.success_window
            and self.success_rate >= self.stage.promote_success_rate
        )

    @property
    def done(self) -> bool:
        """Converged, or out of episodes."""
        return self.converged_at is not None or self.episodes >= self.stage.max_episodes

    def record(self, success: bool, check: Callable[[], float] | None = None) -> None:
        """Count one finished episode of this stage; promote if the rule (and the optional check) says so."""
        if self.done:
            raise RuntimeError("episode recorded after the stage ended")
        self.episodes += 1
        self.window.append(bool(success))
        if not self.criterion_met or self.episodes < max(self.next_check, self.stage.min_episodes):
            return
        if check is not None:
            rate = float(check())
            self.checks.append((self.episodes, rate))
            if rate < self.stage.promote_success_rate:
                self.next_check = self.episodes + max(1, self.stage.success_window // 2)
                return
        self.converged_at = self.episodes

    def state_dict(self) -> dict:
        return {
            "episodes": self.episodes,
            "window": list(self.window),
            "converged_at": self.converged_at,
            "next_check": self.next_check,
            "checks": [list(c) for c in self.checks],
        }

    def load_state_dict(self, state: dict) -> None:
        self.episodes = int(state["episodes"])
        self.window = deque((bool(v) for v in state["window"]), maxlen=self.stage.success_window)
        self.converged_at = None if state["converged_at"] is None else int(state["converged_at"])
        self.next_check = int(state.get("next_check", 0))
        self.checks = [(int(e), float(r)) for e, r in state.get("checks", [])]
