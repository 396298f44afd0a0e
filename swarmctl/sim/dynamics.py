"""The surrogate's model of ArduCopter's GUIDED velocity loop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class DynamicsParams:
    """Plain numbers for the hot path (built from ``DynamicsSpec`` and the control period)."""

    max_speed_m_s: float
    max_accel_m_s2: float
    time_constant_s: float
    substeps: int
    control_period_s: float

    @classmethod
    def from_mission(cls, mission) -> DynamicsParams:  # noqa: ANN001 - avoids importing pydantic models here
        d = mission.dynamics
        return cls(d.max_speed_m_s, d.max_accel_m_s2, d.time_constant_s, d.substeps, mission.control_period_s)


def clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale each 2-vector down to at most ``max_norm`` (direction kept).

    Shapes:
        v: (..., 2). Returns the same shape.
    """
    n = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    return v * np.minimum(1.0, max_norm / np.maximum(n, 1e-12))


def step_dynamics(
    pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, p: DynamicsParams
) -> tuple[np.ndarray, np.ndarray]:
    """Advance every drone in every env by one control period.

    ArduCopter's GUIDED velocity loop is modelled as an acceleration-limited first-order lag toward the
    commanded velocity (itself clipped to ``max_speed_m_s``), integrated with ``p.substeps`` explicit Euler
    steps; ``swarmctl sitl-identify`` fits the constants (docs/surrogate.md).

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (..., A, 2), e.g. (E, A, 2). Returns new arrays of the same shape.
    """
    dt = p.control_period_s / p.substeps
    cmd = clip_norm(cmd_m_s, p.max_speed_m_s)
    pos = pos_m.copy()
    vel = vel_m_s.copy()
    # dt / tau > 1 would overshoot the command; cap the lag gain at 1 (reach the command in one substep).
    gain = min(1.0, dt / p.time_constant_s)
    max_dv = p.max_accel_m_s2 * dt
    for _ in range(p.substeps):
        dv = clip_norm((cmd - vel) * gain, max_dv)
        vel += dv
        pos += vel * dt
    return pos, vel
