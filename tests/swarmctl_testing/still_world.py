"""A fake ``World`` for the shield tests: drones that stay where they are put and keep their velocities."""

from __future__ import annotations

import numpy as np


class StillWorld:
    """A World whose drones stay where they are put and keep their velocities; it records what it was sent."""

    def __init__(self, pos_m: np.ndarray, vel_m_s: np.ndarray) -> None:
        self.pos_m, self.vel_m_s = pos_m, vel_m_s
        self.num_envs, self.num_drones = pos_m.shape[0], pos_m.shape[1]
        self.sent: list[np.ndarray] = []

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:  # noqa: ARG002
        pass

    def step(self, cmd_m_s: np.ndarray) -> None:
        self.sent.append(np.array(cmd_m_s, copy=True))
