"""Experiment tracking: the core's events as TensorBoard scalars (``swarmctl train --tensorboard DIR``, sweeps).

``TensorboardLogger(log_dir)`` is an event handler (``swarmctl.pipeline.events``): pass it to ``train_mission``
or ``evaluate_surrogate`` as ``on_event`` (``fan_out`` with the CLI's own view). It writes

- ``train/*`` per training episode (x: the episode): reward, success, window success rate, length, critic and
  actor loss, exploration sigma, minimum separation, the stage's threshold;
- ``stage/converged`` and ``stage/episodes`` per curriculum stage (x: the stage, from 1);
- ``eval/*``: every number of the final evaluation's summary (x: the episodes trained);
- ``hparams`` text: the run's parameters, when given (sweeps pass the trial's).

torch's ``SummaryWriter`` needs the ``tensorboard`` package (in the dev extra); without it the logger raises a
``MissionError`` naming the flag and the install command, before anything trains.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from swarmctl.errors import MissionError
from swarmctl.pipeline.events import EpisodeDone, EvalProgress, StageDone

TRAIN_FIELDS = ("reward", "success", "success_rate", "length", "critic_loss", "actor_loss", "sigma",
                "min_separation_m", "threshold_m", "updates_per_s")


class TensorboardLogger:
    """Write the training curves and the evaluation of one run as TensorBoard event files in ``log_dir``.

    Args:
        log_dir: the directory (created); one run per directory.
        params: the run's parameters, logged once as JSON text (a sweep trial's values).
    """

    def __init__(self, log_dir: Path, params: dict[str, Any] | None = None) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as err:
            raise MissionError(
                f"--tensorboard needs the tensorboard package ({err})",
                hint='install it: .venv/bin/pip install tensorboard (or pip install -e ".[dev]")',
            ) from None
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._writer = SummaryWriter(log_dir=str(self.log_dir))
        self._episodes = 0
        if params:
            self._writer.add_text("hparams", json.dumps(params, sort_keys=True, default=str))

    def __call__(self, event: object) -> None:
        w = self._writer
        if isinstance(event, EpisodeDone):
            r = event.record
            self._episodes = r.episode
            for name in TRAIN_FIELDS:
                value = getattr(r, name)
                if value is not None and value == value:  # NaN losses before the first update: skipped
                    w.add_scalar(f"train/{name}", float(value), r.episode)
        elif isinstance(event, StageDone):
            o = event.outcome
            w.add_scalar("stage/converged", float(o.converged), o.index + 1)
            w.add_scalar("stage/episodes", float(o.episodes), o.index + 1)
        elif isinstance(event, EvalProgress) and event.summary is not None:
            for key, value in event.summary.items():
                if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
                    continue
                w.add_scalar(f"eval/{key}", float(value), self._episodes)
            w.flush()

    def close(self) -> None:
        """Flush and close the event file (idempotent)."""
        self._writer.flush()
        self._writer.close()
