"""The generalist's training loop over a task family: a tiny-budget smoke run in the default suite."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from swarmctl_testing.missions import tiny_mission

from swarmctl.learn.generalist import GeneralistTrainer

TASK = {"drones": [2, 3, 4], "shapes": ["circle", "line", "v", "random"], "spacing_m": [2.0, 3.0],
        "starts": ["random", "rows"], "start_box_m": 10.0, "start_spacing_m": 2.0}


def _mission(**training):
    return tiny_mission(
        observation="neighbours", observation_neighbours=3, observation_last_command=True, task=TASK,
        arena={"x_min_m": -12.0, "x_max_m": 12.0, "y_min_m": -12.0, "y_max_m": 12.0},
        training={"network": "deepsets", "phi_hidden": [8], "actor_hidden": [16], "critic_hidden": [16],
                  "batch_size": 16, "learning_starts": 16, "max_steps_per_episode": 8, "num_envs": 3,
                  "starts": "jitter", **training},
    )


def test_a_tiny_generalist_run_trains_one_policy_over_several_drone_counts(tmp_path):
    from swarmctl.pipeline.policy import export_policy, resolve_policy
    from swarmctl.pipeline.train import TrainOptions, train_mission

    m = _mission()
    result = train_mission(m, tmp_path / "run", TrainOptions(eval_episodes=0))
    tr = result.trainer
    assert isinstance(tr, GeneralistTrainer) and tr.finished
    assert len(tr.buffers) >= 2  # transitions of more than one drone count were stored, each in its own buffer
    assert tr.updates > 0 and tr.episodes >= sum(s.max_episodes for s in tr.stages) // 2
    _, pol = export_policy(tmp_path / "run", tmp_path / "policy.npz")
    xs = [float(x) for x in range(-4, 5, 2)]
    five = tiny_mission(
        observation="neighbours", observation_neighbours=3, observation_last_command=True,
        drones=[{"start_m": [x, 0.0]} for x in xs], formation={"targets_m": [[x, 5.0] for x in xs]},
        training={"network": "deepsets", "phi_hidden": [8], "actor_hidden": [16], "critic_hidden": [16]})
    flying = resolve_policy(tmp_path / "run", five)
    actions = flying.act(five.starts_m[None], np.zeros((1, 5, 2)))
    assert actions.shape == (1, 5, 2) and np.isfinite(actions).all()
    assert pol.metadata["network"] == "deepsets"


def test_the_same_seed_draws_the_same_tasks():
    a, b = GeneralistTrainer(_mission()), GeneralistTrainer(_mission())
    for _ in range(5):
        ta, tb = a.draw_task()[0], b.draw_task()[0]
        assert ta.num_drones == tb.num_drones and np.array_equal(ta.targets_m, tb.targets_m)


def test_a_task_family_needs_the_shared_networks():
    from swarmctl.errors import MissionError

    with pytest.raises(MissionError, match="needs training.network: deepsets"):
        tiny_mission(task=TASK)


EVAL_MISSIONS = sorted((Path(__file__).resolve().parents[2] / "missions" / "generalist_eval").glob("*.yaml"))


@pytest.mark.parametrize("path", EVAL_MISSIONS, ids=[p.stem for p in EVAL_MISSIONS])
def test_every_generalist_eval_mission_loads_and_runs_ten_steps_in_the_generalists_layout(path):
    from swarmctl.envs.formation import FormationEnv
    from swarmctl.mission import load_mission

    gen = load_mission(path.parents[1] / "generalist.yaml")
    m = load_mission(path)
    assert (m.observation, m.observation_neighbours, m.observation_last_command) == (
        gen.observation, gen.observation_neighbours, gen.observation_last_command)
    env = FormationEnv(m, num_envs=2, starts="jitter", seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        obs, *_ = env.step(np.zeros((2, m.n_drones, 2)))
    assert obs.shape == (2, m.n_drones, env.obs_dim) and np.isfinite(obs).all()
