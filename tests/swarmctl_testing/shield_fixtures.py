"""Shared pieces of the shield tests: a world that stays put, a hypothesis strategy of 2-D points, and the safety
parameters the tests fly under (2 m/s, 1 m apart, a 20 m fence)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from swarmctl.safety.rules import SafetyParams

TEST_SAFETY = SafetyParams(max_speed_m_s=2.0, min_separation_m=1.0, control_period_s=0.3, fence_min_m=(-10.0, -10.0),
                           fence_max_m=(10.0, 10.0), telemetry_timeout_s=1.0, hold_grace_s=5.0, max_accel_m_s2=3.0)
"""The monitor's parameters in the shield tests (every other field at its default: breaker and avoidance off)."""


def xy(n: int, lo: float, hi: float) -> st.SearchStrategy[np.ndarray]:
    """n points, each coordinate in [lo, hi]: an (n, 2) array."""
    return st.lists(st.tuples(st.floats(lo, hi), st.floats(lo, hi)), min_size=n, max_size=n).map(
        lambda v: np.array(v, dtype=np.float64).reshape(n, 2))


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
