"""Formation envs over any World: the batched ``FormationEnv``, the surrogate world, a PettingZoo view.

``FormationParallelEnv`` needs pettingzoo and gymnasium (the ``dev`` extra), so it is imported on first use.
"""

from typing import Any

from swarmctl.envs.formation import START_MODES, FormationEnv, sample_starts
from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.envs.world import World

__all__ = ["START_MODES", "FormationEnv", "FormationParallelEnv", "SurrogateWorld", "World", "sample_starts"]


def __getattr__(name: str) -> Any:
    if name == "FormationParallelEnv":
        from swarmctl.envs.parallel import FormationParallelEnv

        return FormationParallelEnv
    raise AttributeError(f"module 'swarmctl.envs' has no attribute {name!r}")
