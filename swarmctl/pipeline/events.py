"""What the library core reports while it works: typed events to one callback.

The core prints nothing. ``swarmctl train`` and ``eval`` draw these events with rich (``swarmctl.cli``), and
``publish_events(sink)`` turns the ones that have an MQTT message into it (``docs/mqtt.md``), so a sweep, a
benchmark or a test can run the same pipeline with its own handler, or none.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from swarmctl.learn.trainer import EpisodeRecord, StageOutcome
    from swarmctl.telemetry.sink import TelemetrySink


@dataclass(frozen=True)
class Note:
    """A line worth showing (``warning``: e.g. a checkpoint that does not quite fit the mission)."""

    text: str
    level: Literal["info", "warning"] = "info"


@dataclass(frozen=True)
class TrainingStarted:
    """The trainer is built and about to run."""

    mission: str
    backend: str
    num_drones: int
    thresholds_m: tuple[float, ...]
    curriculum: bool
    num_envs: int
    updates_per_step: float
    seed: int
    init: str | None
    run_dir: Path
    stage_max_episodes: tuple[int, ...]


@dataclass(frozen=True)
class Resumed:
    """``--resume`` restored a run."""

    run_dir: Path
    stage: int
    num_stages: int
    episodes: int
    updates: int
    buffer: int


@dataclass(frozen=True)
class EpisodeDone:
    """One finished training episode (the ``metrics.csv`` row)."""

    record: EpisodeRecord


@dataclass(frozen=True)
class StageDone:
    """A curriculum stage ended; its checkpoint is written."""

    outcome: StageOutcome
    checkpoint: Path


@dataclass(frozen=True)
class TrainingDone:
    """The trainer finished every stage (before the final evaluation)."""

    wall_s: float
    loop_wall_s: float
    episodes: int
    updates: int
    outcomes: Sequence[StageOutcome]


@dataclass(frozen=True)
class Landed:
    """A live world landed its drones (``who``: per drone)."""

    who: list[bool]


@dataclass(frozen=True)
class EvalProgress:
    """Evaluation progress; ``summary`` is set on the last one (the result)."""

    episodes_done: int
    episodes: int
    successes: int
    threshold_m: float
    backend: str
    summary: dict[str, Any] | None = field(default=None)


Event = Note | TrainingStarted | Resumed | EpisodeDone | StageDone | TrainingDone | Landed | EvalProgress
EventHandler = Callable[[Event], None]


def emit(handler: EventHandler | None, event: Event) -> None:
    """Send ``event`` to ``handler`` if there is one."""
    if handler is not None:
        handler(event)


def fan_out(*handlers: EventHandler | None) -> EventHandler:
    """One handler that calls each of ``handlers`` in order (None entries are skipped)."""
    live = [h for h in handlers if h is not None]

    def handle(event: Event) -> None:
        for h in live:
            h(event)

    return handle


def publish_events(sink: TelemetrySink) -> EventHandler:
    """The events that have an MQTT message, published through ``sink`` (training progress, eval progress)."""
    from swarmctl.telemetry.eval_publish import publish_eval_progress

    def handle(event: Event) -> None:
        if isinstance(event, EpisodeDone):
            r = event.record
            sink.training_progress({"stage": r.stage, "threshold_m": r.threshold_m, "episode": r.episode,
                                    "stage_episode": r.stage_episode, "success_rate": r.success_rate,
                                    "mean_reward": r.reward, "updates_per_s": r.updates_per_s})
        elif isinstance(event, EvalProgress):
            publish_eval_progress(sink, episodes_done=event.episodes_done, episodes=event.episodes,
                                  successes=event.successes, threshold_m=event.threshold_m, backend=event.backend,
                                  summary=event.summary)

    return handle
