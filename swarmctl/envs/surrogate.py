"""The vectorized surrogate world: every drone of every env follows ``swarmctl.sim.dynamics``."""

from __future__ import annotations

import numpy as np

from swarmctl.sim.dynamics import DynamicsParams, DynamicsStepper


class SurrogateWorld:
    """E independent swarms of A point-mass copters with ArduCopter's velocity loop as a first-order lag.

    Stepping all envs is one batch of array ops (no loop over envs, drones or pairs). Implements ``World``.

    Shapes:
        pos_m, vel_m_s: (E, A, 2); reset(mask (E,), starts_m (E, A, 2)); step(cmd_m_s (E, A, 2)).
    """

    def __init__(self, params: DynamicsParams, num_envs: int, num_drones: int) -> None:
        if num_envs < 1 or num_drones < 1:
            raise ValueError(f"need num_envs >= 1 and num_drones >= 1, got {num_envs}, {num_drones}")
        self.params = params
        self._num_envs = num_envs
        self._num_drones = num_drones
        self._pos = np.zeros((num_envs, num_drones, 2), dtype=np.float64)
        self._vel = np.zeros((num_envs, num_drones, 2), dtype=np.float64)
        self._stepper = DynamicsStepper(params, (num_envs, num_drones))

    @property
    def num_envs(self) -> int:
        return self._num_envs

    @property
    def num_drones(self) -> int:
        return self._num_drones

    @property
    def pos_m(self) -> np.ndarray:
        return self._pos

    @property
    def vel_m_s(self) -> np.ndarray:
        return self._vel

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:
        """Place the masked envs' drones at ``starts_m`` at rest; the other envs are untouched."""
        if mask.all():
            self._pos[...] = starts_m
            self._vel.fill(0.0)
        else:
            self._pos[mask] = starts_m[mask]
            self._vel[mask] = 0.0

    def step(self, cmd_m_s: np.ndarray) -> None:
        """Track the commanded velocities (clipped to max speed) for one control period, in place."""
        self._stepper.step(self._pos, self._vel, cmd_m_s)
