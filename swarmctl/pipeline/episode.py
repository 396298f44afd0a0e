"""One recorded surrogate episode of any policy (``swarmctl sim``): the env's own episode end and outcome."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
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
    phase: np.ndarray | None = None
    """Each recorded step's formation index, (T + 1,) (``swarmctl.mission.sequence``)."""
    phase_targets_m: list[np.ndarray] = field(default_factory=list)
    """Each formation's targets as assigned in this episode, (A, 2) each (the ones reached so far and the current)."""
    phase_changes_s: list[float] = field(default_factory=list)
    """When each formation after the first was given, seconds of episode time."""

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
    """Run one surrogate episode (E = 1) of ``policy`` and record it.

    A formation sequence is flown as ``eval`` and ``fly`` fly it (``swarmctl.mission.sequence``): once a formation
    is reached the drones hold their positions for its ``hold_s`` (the position hold ``eval`` flies), then the
    next one's targets are given; only the last formation's success ends the episode. It flies the training world
    (``swarmctl.learn.worlds.training_env``): with ``training.shielded``, through the flight's clamp and shields."""
    from swarmctl.learn.evaluate import HOLD_GAIN_1_S, assigns_from_starts
    from swarmctl.learn.worlds import training_env
    from swarmctl.mission.sequence import FormationSequence
    from swarmctl.sim.dynamics import clip_norm

    env = training_env(mission, 1, threshold_m=mission.final_threshold_m if threshold_m is None else threshold_m,
                       starts=mission.training.starts if starts is None else starts,
                       seed=mission.training.seed if seed is None else seed)
    seq = FormationSequence.for_mission(mission, 1, env.threshold_m)
    if mission.is_sequence:
        env.set_success_counts(seq.phase == seq.last_phase)
    obs, info = env.reset()
    if assigns_from_starts(env.start_mode):  # random starts: the first formation assigned from this episode's own
        seq = FormationSequence.for_mission(mission, 1, env.threshold_m, info["pos_m"])
        if mission.is_sequence:
            env.set_success_counts(seq.phase == seq.last_phase)
        env.set_targets(seq.targets_m)
        obs = env.observation()
    path = [info["pos_m"][0]]
    phases = [0]
    phase_targets = [seq.targets_m[0].copy()]
    changes: list[float] = []
    hold_at = np.zeros((1, mission.n_drones, 2))
    min_sep = float(info["min_separation_m"][0])
    vmax = float(mission.dynamics.max_speed_m_s)
    for t in itertools.count():
        pos, vel = env.world.pos_m, env.world.vel_m_s
        change = seq.update(pos, t * env.control_period_s)
        hold_at[change.reached] = pos[change.reached]
        if change.advanced.any():
            env.set_targets(seq.targets_m)
            env.set_success_counts(seq.phase == seq.last_phase)
            obs = env.observation()
            changes.append(round(t * env.control_period_s, 6))
            phase_targets.append(seq.targets_m[0].copy())
        if seq.reached[0] and not seq.complete[0]:  # holding a formation of the sequence before the next one
            actions = clip_norm(HOLD_GAIN_1_S * (hold_at - pos), vmax) / vmax
        else:
            actions = policy.controller(obs, pos, vel, seq.targets_m)
        obs, _, terminated, truncated, info = env.step(actions)  # the env clips to [-1, 1]
        path.append(info["pos_m"][0])
        phases.append(int(seq.phase[0]))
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
        phase=np.asarray(phases, dtype=np.int64),
        phase_targets_m=phase_targets,
        phase_changes_s=changes,
    )
