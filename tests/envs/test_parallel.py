"""The PettingZoo ParallelEnv view."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from swarmctl.envs import FormationEnv
from swarmctl.envs.parallel import FormationParallelEnv
from swarmctl.mission import load_mission

ROOT = Path(__file__).resolve().parents[2]
TRIANGLE = load_mission(ROOT / "missions" / "triangle.yaml")


@pytest.mark.parametrize("starts", ["fixed", "random"])
def test_pettingzoo_parallel_api(starts):
    parallel_api_test(FormationParallelEnv(TRIANGLE, starts=starts), num_cycles=300)


def test_agents_spaces_and_state():
    env = FormationParallelEnv(TRIANGLE)
    assert env.possible_agents == ["uav_0", "uav_1", "uav_2"]
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents and set(infos) == set(env.agents)
    # the shipped triangle observes the last commands too: 6 values per drone (docs/surrogate.md)
    assert env.observation_space("uav_0").shape == (18,)
    assert env.action_space("uav_1").shape == (2,)
    assert env.state().shape == env.state_space.shape == (18,)
    np.testing.assert_array_equal(env.state(), obs["uav_0"])  # joint mode: every agent sees the joint obs


def test_equals_the_batched_env_step_for_step():
    par = FormationParallelEnv(TRIANGLE, starts="jitter", seed=4)
    bat = FormationEnv(TRIANGLE, starts="jitter", seed=4)
    obs_p, _ = par.reset()
    obs_b, _ = bat.reset()
    rng = np.random.default_rng(1)
    for _ in range(TRIANGLE.training.max_steps_per_episode):
        a = rng.uniform(-1, 1, (1, 3, 2))
        obs_p, rew_p, term_p, trunc_p, _ = par.step({f"uav_{i}": a[0, i] for i in range(3)})
        obs_b, rew_b, term_b, trunc_b, info = bat.step(a)
        final = info["final_obs"]
        for i in range(3):
            np.testing.assert_array_equal(obs_p[f"uav_{i}"], final[0, i])
            assert rew_p[f"uav_{i}"] == rew_b[0, i]
            assert term_p[f"uav_{i}"] == term_b[0] and trunc_p[f"uav_{i}"] == trunc_b[0]
        np.testing.assert_array_equal(par.state(), info["final_joint_obs"][0])
        if term_b[0] or trunc_b[0]:
            assert par.agents == []
            break
    with pytest.raises(RuntimeError, match="no live agents"):
        par.step({})


def test_missing_action_names_the_agent():
    env = FormationParallelEnv(TRIANGLE)
    env.reset()
    with pytest.raises(ValueError, match="missing action for agent 'uav_2'"):
        env.step({"uav_0": np.zeros(2), "uav_1": np.zeros(2)})
