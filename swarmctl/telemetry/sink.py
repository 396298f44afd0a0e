"""The telemetry sink contract every publisher implements (MQTT, or nothing).

The control loop, the trainer and the SITL launcher call these methods; they must never block or raise.
A sink that can't keep up drops messages (and counts the drops); it never slows the caller.
"""

from __future__ import annotations

from typing import Any, Protocol


class TelemetrySink(Protocol):
    """Where swarmctl reports what is happening. All methods are non-blocking and never raise."""

    def drone_state(self, drone_id: int, state: dict[str, Any]) -> None:
        """Per-drone state: time_s, pos_m [x, y, z] (mission frame), vel_m_s, mode, armed, battery, link_age_s."""

    def swarm_status(self, status: dict[str, Any]) -> None:
        """Swarm status: formation_error_m, min_separation_m, verdict (the safety monitor's), time_s."""

    def training_progress(self, progress: dict[str, Any]) -> None:
        """Training progress: stage, threshold_m, episode, success_rate, mean_reward, updates_per_s."""

    def close(self) -> None:
        """Flush what can be flushed quickly and stop. Idempotent."""


class NullSink:
    """A sink that drops everything: the default when no ``--mqtt`` is given."""

    def drone_state(self, drone_id: int, state: dict[str, Any]) -> None:
        return None

    def swarm_status(self, status: dict[str, Any]) -> None:
        return None

    def training_progress(self, progress: dict[str, Any]) -> None:
        return None

    def close(self) -> None:
        return None
