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
    commanded velocity (itself clipped to ``max_speed_m_s``), integrated with ``p.substeps`` semi-implicit
    Euler steps; ``swarmctl sitl-identify`` fits the constants (docs/surrogate.md). Allocating wrapper around
    ``DynamicsStepper`` (the hot path steps in place).

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (..., A, 2), e.g. (E, A, 2). Returns new arrays of the same shape.
    """
    pos = np.array(pos_m, dtype=np.float64, order="C", copy=True)
    vel = np.array(vel_m_s, dtype=np.float64, order="C", copy=True)
    DynamicsStepper(p, pos.shape[:-1]).step(pos, vel, np.asarray(cmd_m_s, dtype=np.float64))
    return pos, vel


class DynamicsStepper:
    """In-place, allocation-free ``step_dynamics`` for a fixed batch shape.

    2-vectors are handled as complex numbers (a zero-copy view of the float (..., 2) arrays), which makes
    every norm one ``abs`` and keeps the op count per substep at seven; at small batch sizes numpy's
    per-call overhead, not arithmetic, is the cost.

    Shapes:
        batch_shape: e.g. (E, A). ``step`` takes pos_m, vel_m_s, cmd_m_s of batch_shape + (2,), C-contiguous
        float64 for pos/vel (updated in place).
    """

    def __init__(self, p: DynamicsParams, batch_shape: tuple[int, ...]) -> None:
        self.p = p
        self.dt_s = p.control_period_s / p.substeps
        # dt / tau > 1 would overshoot the command; cap the lag gain at 1 (reach the command in one substep).
        gain = min(1.0, self.dt_s / p.time_constant_s)
        self._max_dv = p.max_accel_m_s2 * self.dt_s
        # clip_norm(gain * e, max_dv) == e * max_dv / max(|e|, max_dv / gain)
        self._knee = self._max_dv / gain
        self._cmd = np.empty(batch_shape, dtype=np.complex128)
        self._err = np.empty(batch_shape, dtype=np.complex128)
        self._vsum = np.empty(batch_shape, dtype=np.complex128)
        self._mag = np.empty(batch_shape, dtype=np.float64)

    def step(self, pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray) -> None:
        """Advance ``pos_m`` and ``vel_m_s`` in place by one control period under command ``cmd_m_s``."""
        pos = pos_m.view(np.complex128)[..., 0]
        vel = vel_m_s.view(np.complex128)[..., 0]
        cmd, err, vsum, mag = self._cmd, self._err, self._vsum, self._mag
        vmax = self.p.max_speed_m_s
        cmd.real = cmd_m_s[..., 0]
        cmd.imag = cmd_m_s[..., 1]
        np.abs(cmd, out=mag)
        np.maximum(mag, vmax, out=mag)
        np.divide(vmax, mag, out=mag)
        cmd *= mag
        vsum.fill(0.0)
        for _ in range(self.p.substeps):
            np.subtract(cmd, vel, out=err)
            np.abs(err, out=mag)
            np.maximum(mag, self._knee, out=mag)
            np.divide(self._max_dv, mag, out=mag)
            err *= mag
            vel += err
            vsum += vel
        vsum *= self.dt_s
        pos += vsum
