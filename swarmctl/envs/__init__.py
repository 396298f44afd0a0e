"""Formation envs over any World: the batched ``FormationEnv``, the surrogate world, a PettingZoo view."""

from swarmctl.envs.formation import START_MODES, FormationEnv, sample_starts
from swarmctl.envs.parallel import FormationParallelEnv
from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.envs.world import World

__all__ = ["START_MODES", "FormationEnv", "FormationParallelEnv", "SurrogateWorld", "World", "sample_starts"]
