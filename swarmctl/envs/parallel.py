"""A PettingZoo ``ParallelEnv`` view of one formation episode (E = 1), for tools that speak PettingZoo.

Dicts keyed by agent name (``uav_0`` ..), every agent ends together (a crash, a success or the time limit
ends the episode for the whole swarm), and ``state()`` is the joint observation the centralized critic sees.
On the step an episode ends the observations are that episode's last ones (the batched env's ``final_obs``);
call ``reset()`` to start the next.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from swarmctl.envs.formation import FormationEnv
from swarmctl.envs.world import World

if TYPE_CHECKING:
    from swarmctl.mission import Mission


class FormationParallelEnv(ParallelEnv):
    """PettingZoo parallel API over a one-env ``FormationEnv``.

    Args:
        mission: the mission.
        threshold_m, starts, seed, world: as for ``FormationEnv`` (``world`` must have one env).

    Shapes:
        observations[agent]: (obs_dim,); actions[agent]: (2,) in [-1, 1]; state(): (joint_obs_dim,): 4A, or 6A with the last commands.
    """

    metadata = {"name": "swarmctl_formation_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        mission: Mission,
        threshold_m: float | None = None,
        starts: str | None = None,
        seed: int | None = None,
        world: World | None = None,
    ) -> None:
        self.env = FormationEnv(mission, num_envs=1, world=world, threshold_m=threshold_m, starts=starts,
                                seed=seed)
        if self.env.num_envs != 1:
            raise ValueError(f"FormationParallelEnv needs a one-env world, got {self.env.num_envs} envs")
        self.possible_agents = list(self.env.agent_names)
        self.agents: list[str] = []
        self.render_mode = None
        self._obs_spaces = {
            a: spaces.Box(-np.inf, np.inf, shape=(self.env.obs_dim,), dtype=np.float64) for a in self.possible_agents
        }
        self._act_spaces = {a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(self.env.joint_obs_dim,), dtype=np.float64)
        self._actions = np.zeros((1, self.env.num_agents, 2), dtype=np.float64)
        self._index = list(enumerate(self.possible_agents))
        self._action_rows = [(a, self._actions[0, i]) for i, a in self._index]  # views, filled each step
        self._state: np.ndarray | None = None
        self.last_info: dict[str, Any] = {}

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode; ``seed`` seeds the starts and the action spaces' samplers. ``options`` is unused."""
        del options
        obs, info = self.env.reset(seed=seed)
        if seed is not None:
            for i, a in self._index:
                self._act_spaces[a].seed(seed + i)
        self.agents = self.possible_agents[:]
        self._state = self.env.joint_obs()[0]
        self.last_info = info
        o = obs[0]
        return {a: o[i] for i, a in self._index}, {a: {} for a in self.possible_agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[
        dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]
    ]:
        """Step every agent at once; all agents end together."""
        if not self.agents:
            raise RuntimeError("FormationParallelEnv.step() called with no live agents; call reset() first")
        try:
            for a, row in self._action_rows:
                row[...] = actions[a]
        except KeyError as err:
            raise ValueError(f"missing action for agent {err.args[0]!r}; every live agent acts each step") from None
        obs, rew, term, trunc, info = self.env.step(self._actions)
        self.last_info = info
        agents = self.agents
        t, u = bool(term[0]), bool(trunc[0])
        self._state = info["final_joint_obs"][0]
        if t or u:
            obs = info["final_obs"]
            self.agents = []
        o, r = obs[0], rew[0].tolist()
        # Comprehensions over indices: zip() over an ndarray's rows costs several times more at this size.
        return (
            {a: o[i] for i, a in self._index},
            {a: r[i] for i, a in self._index},
            dict.fromkeys(agents, t),
            dict.fromkeys(agents, u),
            {a: {} for a in agents},
        )

    def state(self) -> np.ndarray:
        """The joint observation ``[o_1, ..., o_N]`` (the critic's input), (4A,)."""
        if self._state is None:
            raise RuntimeError("FormationParallelEnv.state() called before reset()")
        return self._state

    def render(self) -> None:
        """No rendering; use ``swarmctl sim --plot`` or ``swarmctl.plots``."""
        return None

    def close(self) -> None:
        """Nothing to release (idempotent)."""
