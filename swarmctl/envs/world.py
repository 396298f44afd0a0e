"""The ``World`` protocol: anything that moves drones (the surrogate, a SITL swarm, real copters).

``FormationEnv`` computes observations, rewards and episode ends from a world's state (``swarmctl.sim``), so a
policy trained on one world runs on the others and a reward is never written twice.
"""

from __future__ import annotations

from typing import Any, Protocol, cast, runtime_checkable

import numpy as np


@runtime_checkable
class World(Protocol):
    """A batch of ``num_envs`` independent swarms of ``num_drones`` drones in the 2-D mission frame.

    Shapes:
        mask: (E,) bool; starts_m, cmd_m_s, pos_m, vel_m_s: (E, A, 2) float64, mission frame (ENU m, m/s).
    """

    @property
    def num_envs(self) -> int:
        """E, the number of independent swarms."""
        ...

    @property
    def num_drones(self) -> int:
        """A, drones per swarm."""
        ...

    @property
    def pos_m(self) -> np.ndarray:
        """Current positions, (E, A, 2), metres. Callers must not write to it."""
        ...

    @property
    def vel_m_s(self) -> np.ndarray:
        """Current velocities, (E, A, 2), m/s. Callers must not write to it."""
        ...

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:
        """Place the drones of the envs where ``mask`` is True at ``starts_m`` (same envs' rows), at rest."""
        ...

    def step(self, cmd_m_s: np.ndarray) -> None:
        """Command every drone's horizontal velocity and advance one control period."""
        ...


class ResumableWorld(World, Protocol):
    """A ``World`` whose whole state can be saved and restored, so an episode in flight continues exactly
    (the surrogate; a live swarm cannot be put back where it was)."""

    def state_dict(self) -> dict[str, Any]:
        """The world's state: plain values and numpy arrays (copies)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()``."""
        ...


def as_resumable(world: World) -> ResumableWorld | None:
    """``world`` if its class has ``state_dict`` and ``load_state_dict`` (looked up on the class: an ``isinstance``
    against a runtime protocol would read every property of a live world, on Python 3.11) and it does not say
    ``resumable = False`` (a wrapper such as ``ShieldedWorld`` says whether what it wraps can be saved), else None."""
    cls = type(world)
    if callable(getattr(cls, "state_dict", None)) and callable(getattr(cls, "load_state_dict", None)) \
            and getattr(world, "resumable", True):
        return cast(ResumableWorld, world)
    return None
