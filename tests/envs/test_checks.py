"""The env checker catches broken envs (so a passing check means something)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmctl.envs import FormationEnv
from swarmctl.envs.checks import EnvContractError, check_env
from swarmctl.mission import load_mission

TRIANGLE = load_mission(Path(__file__).resolve().parents[2] / "missions" / "triangle.yaml")


class BothFlags(FormationEnv):
    def step(self, actions):
        obs, rew, term, trunc, info = super().step(actions)
        return obs, rew, term, trunc | term, info


class NoClip(FormationEnv):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._lo, self._hi = np.array(-np.inf), np.array(np.inf)  # only the world's speed clip remains


class ReusedBuffer(FormationEnv):
    _buf = None

    def step(self, actions):
        obs, rew, term, trunc, info = super().step(actions)
        if self._buf is None:
            self._buf = np.empty_like(rew)
        self._buf[...] = rew
        return obs, self._buf, term, trunc, info


class StaleObs(FormationEnv):
    def step(self, actions):
        obs, rew, term, trunc, info = super().step(actions)
        return obs + 1e-3, rew, term, trunc, info


@pytest.mark.parametrize(
    ("cls", "message"),
    [
        (BothFlags, "terminated and truncated"),
        (NoClip, r"actions outside \[-1, 1\] are not clipped"),
        (ReusedBuffer, "overwritten by a later step"),
        (StaleObs, "final_obs must equal obs|obs differs from observations of the world's state"),
    ],
)
def test_broken_envs_are_caught(cls, message):
    paper = TRIANGLE.model_copy(update={"observation_last_command": False})  # each rule on its own
    with pytest.raises(EnvContractError, match=message):
        check_env(lambda: cls(paper, num_envs=4, starts="random", seed=0), num_steps=400)


def test_unclipped_actions_show_in_the_last_commands():
    # With the last commands observed (the shipped triangle), unclipped actions are caught where they show first.
    with pytest.raises(EnvContractError, match="final_joint_obs lacks the step's commands"):
        check_env(lambda: NoClip(TRIANGLE, num_envs=4, starts="random", seed=0), num_steps=400)


class ForgetsTheCommands(FormationEnv):
    """Observes zeros for the last commands all along."""

    def step(self, actions):
        obs, rew, term, trunc, info = super().step(actions)
        obs = obs.copy()
        obs[..., -6:] = 0.0
        return obs, rew, term, trunc, info


def test_an_env_that_forgets_the_last_commands_is_caught():
    with pytest.raises(EnvContractError, match="obs differs from observations of the world's state|final_obs"):
        check_env(lambda: ForgetsTheCommands(TRIANGLE, num_envs=4, starts="random", seed=0), num_steps=50)


def test_the_real_env_passes():
    check_env(lambda: FormationEnv(TRIANGLE, num_envs=4, starts="random", seed=0), num_steps=150)


def test_an_env_without_telemetry_noise_is_checked_exactly():
    """square4 has no randomization: the observations must equal those of the world's state, bit for bit."""
    square = load_mission(Path(__file__).resolve().parents[2] / "missions" / "square4.yaml")
    assert not square.dynamics.randomize.active
    check_env(lambda: FormationEnv(square, num_envs=4, starts="random", seed=0), num_steps=150)
    with pytest.raises(EnvContractError, match="obs differs from observations of the world's state"):
        check_env(lambda: _Offset(square, num_envs=4, starts="random", seed=0), num_steps=20)


class _Offset(FormationEnv):
    def reset(self, seed=None):
        obs, info = super().reset(seed)
        return obs + 1e-3, info
