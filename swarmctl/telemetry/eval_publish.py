"""What ``swarmctl eval --mqtt`` publishes, for both backends (numpy only; the sink does the I/O).

- ``--backend surrogate``: the evaluation flies every episode at once on the vectorized surrogate, far
  faster than real time. ``SurrogateEvalPublisher.wrap`` wraps the controller and, while the rollout
  runs, publishes the *first* episode's drone states and swarm status (the sink's rate limit,
  ``telemetry.rate_hz`` of wall time, samples it: a fast evaluation gives a few samples, not every
  step). The verdict is ``"none"``: no safety monitor runs on the surrogate.
- ``--backend sitl``: ``publish_live_step`` publishes every drone's state (mode, armed, battery and link
  age from its link) and the swarm status with the safety monitor's real verdict each control period
  of every episode (rate-limited the same way), and ``publish_eval_progress`` one message per
  finished episode.
- Both: ``publish_eval_progress`` on the ``training`` topic, ``stage`` null, ``episode`` = episodes
  evaluated so far, ``success_rate`` over them, ``extra.phase`` = ``"eval"``, and with ``final`` the
  evaluation's summary in ``extra.summary``.

Times (``time_s``) are seconds of the episode (surrogate: step x control period; live: vehicle time).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from swarmctl.safety.rules import min_separation_m
from swarmctl.telemetry.sink import TelemetrySink

if TYPE_CHECKING:
    from swarmctl.mission import Mission
    from swarmctl.safety.rules import SwarmSnapshot


class StepController(Protocol):
    """What ``SurrogateEvalPublisher.wrap`` takes and returns: one batched policy step, ``(obs (E, A, D),
    pos_m (E, A, 2), vel_m_s (E, A, 2), targets_m (E, A, 2)) -> actions (E, A, 2)``.

    The same call as ``swarmctl.learn.evaluate.Controller``, declared here because telemetry sits below learn
    and may not import it.
    """

    def __call__(self, obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray, /) -> np.ndarray:
        """Actions in [-1, 1] for every env and drone."""


class LinkState(Protocol):
    """What ``publish_live_step`` reads of a link's snapshot (``swarmctl.vehicles.link.TelemetrySnapshot``)."""

    @property
    def flight_mode(self) -> str | None: ...
    @property
    def armed(self) -> bool: ...
    @property
    def connected(self) -> bool: ...
    @property
    def battery_percent(self) -> float: ...


class HasLinkState(Protocol):
    """A ``swarmctl.vehicles.link.VehicleLink`` as ``publish_live_step`` sees it (telemetry sits below vehicles
    and may not import it)."""

    def snapshot(self) -> LinkState: ...


def formation_error_m(pos_m: np.ndarray, targets_m: np.ndarray) -> float:
    """RMS over drones of the distance to the slot, as ``swarmctl fly`` reports it (NaN positions skipped).

    Shapes:
        pos_m, targets_m: (A, 2).
    """
    d = np.linalg.norm(np.asarray(pos_m, dtype=np.float64) - np.asarray(targets_m, dtype=np.float64), axis=-1)
    d = d[np.isfinite(d)]
    return float(math.sqrt(np.mean(d * d))) if d.size else float("nan")


def min_known_separation_m(pos_m: np.ndarray) -> float:
    """``swarmctl.safety.rules.min_separation_m`` over the drones with a known position: inf when fewer than
    two are known (no pair), which the sink publishes as null.

    Shapes:
        pos_m: (A, 2).
    """
    p = np.asarray(pos_m, dtype=np.float64)
    return min_separation_m(p[np.isfinite(p).all(axis=-1)])


class SurrogateEvalPublisher:
    """Publishes the first episode of a surrogate evaluation while ``rollout_surrogate`` runs it.

    ``rollout_surrogate`` calls its controller once per step with the batch's (E, A, ...) arrays, batch after
    batch, ``steps`` calls per batch; env 0 of the first batch is episode 0.

    Args:
        sink: Where to publish.
        mission: The mission (targets, control period, altitude).
        steps: Steps per episode the rollout runs (``training.max_steps_per_episode`` unless overridden).
    """

    def __init__(self, sink: TelemetrySink, mission: Mission, steps: int) -> None:
        self.sink = sink
        self.steps = int(steps)
        self.targets_m = np.asarray(mission.targets_m, dtype=np.float64)
        self.period_s = float(mission.control_period_s)
        self.altitude_m = float(mission.altitude_m)
        self.calls = 0

    def wrap(self, controller: StepController) -> StepController:
        """``controller``, publishing episode 0's state before each of its steps."""

        def act(obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
            if self.calls < self.steps:
                self.targets_m = np.asarray(targets_m[0], dtype=np.float64)
                self.publish(self.calls, pos_m[0], vel_m_s[0])
            self.calls += 1
            return controller(obs, pos_m, vel_m_s, targets_m)

        return act

    def publish(self, step: int, pos_m: np.ndarray, vel_m_s: np.ndarray) -> None:
        """One step of episode 0: every drone's state and the swarm status.

        Shapes:
            pos_m, vel_m_s: (A, 2).
        """
        t = step * self.period_s
        for i in range(pos_m.shape[0]):
            self.sink.drone_state(i, {"time_s": t, "pos_m": [pos_m[i, 0], pos_m[i, 1], self.altitude_m],
                                      "vel_m_s": vel_m_s[i], "mode": "surrogate", "armed": None, "battery": None,
                                      "link_age_s": None, "episode": 0, "step": step})
        self.sink.swarm_status({"time_s": t, "formation_error_m": formation_error_m(pos_m, self.targets_m),
                                "min_separation_m": min_known_separation_m(pos_m), "verdict": "none",
                                "episode": 0, "step": step, "backend": "surrogate"})


def publish_live_step(sink: TelemetrySink, links: Iterable[HasLinkState], snap: SwarmSnapshot, alt_m: np.ndarray,
                      targets_m: np.ndarray, verdict: Any, now_s: float, time_s: float, episode: int) -> None:
    """One control period of ``eval --backend sitl``: every drone's state and the swarm status.

    Args:
        links: The swarm's ``VehicleLink``s (mode, armed, battery from each ``snapshot()``).
        snap: The monitor's ``SwarmSnapshot`` (mission-frame ``pos_m``, ``vel_m_s``, ``stamp_s`` per drone).
        alt_m: Each drone's altitude in the mission frame.
        verdict: The safety monitor's verdict for this period (its ``to_json()`` is published).
        now_s: Vehicle time now (for the link ages); time_s: seconds into the episode.

    Shapes:
        alt_m: (A,); targets_m: (A, 2).
    """
    for i, link in enumerate(links):
        ls = link.snapshot()
        mode = None if ls.flight_mode in (None, "UNKNOWN") else ls.flight_mode
        sink.drone_state(i, {"time_s": time_s, "pos_m": [snap.pos_m[i, 0], snap.pos_m[i, 1], alt_m[i]],
                             "vel_m_s": snap.vel_m_s[i], "mode": mode, "armed": ls.armed if ls.connected else None,
                             "battery": ls.battery_percent, "link_age_s": now_s - snap.stamp_s[i],
                             "episode": episode})
    sink.swarm_status({"time_s": time_s, "formation_error_m": formation_error_m(snap.pos_m, targets_m),
                       "min_separation_m": min_known_separation_m(snap.pos_m), "verdict": verdict.to_json(),
                       "episode": episode, "backend": "sitl"})


def publish_eval_progress(sink: TelemetrySink, *, episodes_done: int, episodes: int, successes: int,
                          threshold_m: float, backend: str, summary: dict[str, Any] | None = None) -> None:
    """Evaluation progress on the ``training`` topic (``extra.phase`` = ``"eval"``); ``summary`` marks the end."""
    msg: dict[str, Any] = {
        "stage": None, "threshold_m": threshold_m, "episode": episodes_done,
        "success_rate": successes / episodes_done if episodes_done else None,
        "phase": "eval", "backend": backend, "episodes": episodes, "final": summary is not None,
    }
    if summary is not None:
        msg["summary"] = summary
    sink.training_progress(msg)
