"""One recorded surrogate episode of any policy (``swarmctl sim``): the env's own episode end and outcome."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmctl.pipeline.policy import ResolvedPolicy

if TYPE_CHECKING:
    from swarmctl.mission import Mission


EVAL_SEED_OFFSET = 1000
"""An evaluation's starts are seeded ``training seed + 1000`` unless told otherwise: held out from the starts the
policy trained on, and the same in ``sim``, ``eval``, ``train``'s final evaluation and a sweep's (docs/cli.md)."""


def eval_seed(mission: Mission, training_seed: int | None = None) -> int:
    """The default starts seed of an evaluation: ``training_seed`` (default: the mission's ``training.seed``)
    + ``EVAL_SEED_OFFSET``."""
    return int(mission.training.seed if training_seed is None else training_seed) + EVAL_SEED_OFFSET


def eval_starts(mission: Mission, starts: str | None = None) -> str:
    """The start mode of an evaluation: ``starts``, or the mission's ``training.starts``."""
    return str(mission.training.starts if starts is None else starts)


@dataclass(frozen=True)
class SimEpisode:
    """One recorded episode of ``FormationEnv`` (it ends at success, a crash, the arena's edge or the time limit).

    Shapes:
        pos_m: (T + 1, A, 2) (the start included); final_dist_m, episode_return: (A,).
    """

    pos_m: np.ndarray
    steps: int
    success: bool
    crashed: bool
    out_of_bounds: bool
    truncated: bool
    min_separation_m: float
    final_dist_m: np.ndarray
    episode_return: np.ndarray
    threshold_m: float
    control_period_s: float

    @property
    def outcome(self) -> str:
        """``success``, ``crash``, ``out of bounds`` or ``time limit``."""
        if self.success:
            return "success"
        if self.crashed:
            return "crash"
        if self.out_of_bounds and not self.truncated:
            return "out of bounds"
        return "time limit"


def run_episode(mission: Mission, policy: ResolvedPolicy, *, seed: int | None, starts: str | None,
                threshold_m: float | None) -> SimEpisode:
    """Run one surrogate episode (E = 1) of ``policy`` and record it."""
    from swarmctl.envs import FormationEnv

    env = FormationEnv(mission, num_envs=1, threshold_m=threshold_m, starts=starts, seed=seed)
    obs, info = env.reset()
    path = [info["pos_m"][0]]
    min_sep = float(info["min_separation_m"][0])
    while True:
        actions = policy.controller(obs, env.world.pos_m, env.world.vel_m_s)
        obs, _, terminated, truncated, info = env.step(actions)  # the env clips to [-1, 1]
        path.append(info["pos_m"][0])
        min_sep = min(min_sep, float(info["min_separation_m"][0]))
        if terminated[0] or truncated[0]:
            break
    return SimEpisode(
        pos_m=np.stack(path),
        steps=int(info["episode_length"][0]),
        success=bool(info["success"][0]),
        crashed=bool(info["crashed"][0]),
        out_of_bounds=bool(info["out_of_bounds"][0]),
        truncated=bool(truncated[0]),
        min_separation_m=min_sep,
        final_dist_m=info["dist_m"][0].copy(),
        episode_return=info["episode_return"][0].copy(),
        threshold_m=env.threshold_m,
        control_period_s=env.control_period_s,
    )
