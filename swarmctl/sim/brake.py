"""The braked P-controller: what a drone that knows only its own state does to arrive and stop.

Drone i, at ``d_i = t_i - p_i`` from its target (distance ``d``, direction ``u = d_i / d``) with velocity ``v_i``,
commands

    c_i = sat(kp * d_i)                                  (P-control toward its own target, at most max speed)
    c_i <- c_i + (min(c_i . u, cap) - c_i . u) u,        cap = sqrt(2 a max(d - lag * max(v_i . u, 0), 0))

The second line is the *approach brake*: the command's component toward the target is capped at the speed from
which the drone could still stop at the target, decelerating at ``a`` after ``lag`` seconds in which it keeps
going (the command's delay and the velocity loop's lag). Only the component toward the target is capped; a
drone beside its target is not held back.

It needs only the drone's own ``[dx, dy, vx, vy]`` (``swarmctl.sim.observations``: ``dx = x - x_target``), so
it is what any decentralised actor could compute onboard. It is the demonstrator of ``training.bc_weight``
(behaviour cloning near the target; docs/training.md, "Settling by demonstration"); ``benchmarks/approach_brake.py``
flies it (and greedy with the brake) as a controller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmctl.mission import Mission


@dataclass(frozen=True, slots=True)
class BrakeParams:
    """Gains of the braked P-controller (see the module docstring)."""

    max_speed_m_s: float
    """Speed at action magnitude 1 (the mission's ``dynamics.max_speed_m_s``); the P-command saturates here."""
    kp_per_s: float = 1.0
    """P gain: commanded speed = kp * distance, until max speed, 1/s."""
    accel_m_s2: float = 2.0
    """a: the deceleration the brake plans with, m/s^2."""
    lag_s: float = 0.5
    """The time the drone keeps going before it decelerates (command delay plus velocity-loop lag), seconds."""

    @classmethod
    def from_mission(cls, mission: Mission) -> BrakeParams:
        """The mission's ``training.bc_*`` gains, at its ``dynamics.max_speed_m_s``."""
        t = mission.training
        return cls(max_speed_m_s=float(mission.dynamics.max_speed_m_s), kp_per_s=float(t.bc_kp_per_s),
                   accel_m_s2=float(t.bc_brake_accel_m_s2), lag_s=float(t.bc_brake_lag_s))


def approach_brake(cmd_m_s: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray,
                   accel_m_s2: float, lag_s: float) -> np.ndarray:
    """Cap each command's component toward its drone's target at the speed it could still stop from.

    Shapes:
        cmd_m_s, pos_m, vel_m_s, targets_m: (..., 2), broadcast together. Returns the commands' shape.
    """
    d_vec = targets_m - pos_m
    d = np.linalg.norm(d_vec, axis=-1, keepdims=True)
    u = d_vec / np.maximum(d, 1e-9)
    toward = (cmd_m_s * u).sum(-1, keepdims=True)
    v_toward = np.maximum((vel_m_s * u).sum(-1, keepdims=True), 0.0)
    cap = np.sqrt(2.0 * accel_m_s2 * np.maximum(d - v_toward * lag_s, 0.0))
    out: np.ndarray = cmd_m_s + (np.minimum(toward, cap) - toward) * u
    return out


def braked_p_actions(features: np.ndarray, params: BrakeParams) -> np.ndarray:
    """Normalized braked P-control actions from each drone's own ``[dx, dy, vx, vy]``.

    Shapes:
        features: (..., 4), ``dx = x - x_target`` in metres, velocities in m/s. Returns (..., 2) in [-1, 1]
        (velocity over ``max_speed_m_s``).
    """
    f = np.asarray(features, dtype=np.float64)
    d_vec = -f[..., 0:2]
    vmax = params.max_speed_m_s
    cmd = params.kp_per_s * d_vec
    cmd = cmd * (vmax / np.maximum(np.linalg.norm(cmd, axis=-1, keepdims=True), vmax))
    cmd = approach_brake(cmd, np.zeros_like(d_vec), f[..., 2:4], d_vec, params.accel_m_s2, params.lag_s)
    out: np.ndarray = np.clip(cmd / vmax, -1.0, 1.0)
    return out
