"""The envs training flies, torch-free (``swarmctl sim`` uses them too, on a Raspberry Pi without torch).

``training_env`` is ``FormationEnv``'s own surrogate world, or, with ``training.shielded``, that world wrapped in the
flight's clamp and shields (``swarmctl.safety.shielded.ShieldedWorld``), as ``swarmctl eval`` and ``fly`` send
commands. It lives here and not in ``swarmctl.learn.trainer`` because the trainer imports torch.
"""

from __future__ import annotations

from swarmctl.envs.formation import FormationEnv, surrogate_world
from swarmctl.mission import Mission
from swarmctl.safety.rules import SafetyParams
from swarmctl.safety.shielded import ShieldedWorld


def training_env(mission: Mission, num_envs: int, *, threshold_m: float, starts: str, seed: int) -> FormationEnv:
    """``num_envs`` surrogate envs to train (or check a policy) on: ``FormationEnv``'s own surrogate world
    (``swarmctl.envs.formation.surrogate_world``), with ``training.shielded`` wrapped in the flight's clamp and
    shields (``ShieldedWorld`` with the mission's ``safety:``, as ``swarmctl eval`` and ``fly`` send commands)."""
    if not mission.training.shielded:
        return FormationEnv(mission, num_envs=num_envs, threshold_m=threshold_m, starts=starts, seed=seed)
    world = ShieldedWorld(surrogate_world(mission, num_envs, seed), SafetyParams.from_mission(mission))
    return FormationEnv(mission, world=world, threshold_m=threshold_m, starts=starts, seed=seed)


__all__ = ["training_env"]
