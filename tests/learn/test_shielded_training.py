"""``training.shielded``: the trainers' worlds fly every command through the flight's clamp and shields, exactly as
the evaluation's ``ShieldedWorld`` does; ``reward.c_shield`` prices each drone a shield overrode."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.missions import tiny_mission

from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.learn.generalist import GeneralistTrainer
from swarmctl.learn.trainer import Trainer
from swarmctl.learn.worlds import training_env
from swarmctl.safety.rules import SafetyParams
from swarmctl.safety.shielded import ShieldedWorld
from swarmctl.sim.dynamics import DynamicsParams

# Three drones on a line, each pair 1.6 m apart: flown at each other the separation shield must act.
CLOSE = {"drones": [{"start_m": [0.0, -1.6]}, {"start_m": [0.0, 0.0]}, {"start_m": [0.0, 1.6]}]}


def _shielded(**overrides):
    training = {"shielded": True, **overrides.pop("training", {})}
    return tiny_mission(**CLOSE, training=training, **overrides)


def _converging(rng: np.random.Generator, e: int) -> np.ndarray:
    """Actions that fly the outer drones at the middle one, plus noise beyond the unit box (clipped by the env)."""
    base = np.array([[0.0, 1.0], [0.0, 0.0], [0.0, -1.0]])
    return base + rng.uniform(-0.6, 0.6, (e, 3, 2))


def _eval_world(mission, e: int) -> ShieldedWorld:
    """The world ``swarmctl eval`` flies on the surrogate (``rollout_surrogate``)."""
    return ShieldedWorld(SurrogateWorld(DynamicsParams.as_flown(mission), e, mission.n_drones),
                         SafetyParams.from_mission(mission))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans())
def test_the_shielded_training_env_moves_the_drones_as_the_evaluations_shielded_world(seed, last_command):
    m = _shielded(observation_last_command=last_command, training={"max_steps_per_episode": 200})
    e = 4
    env = training_env(m, e, threshold_m=m.final_threshold_m, starts="jitter", seed=seed)
    ref = _eval_world(m, e)
    _, info = env.reset()
    ref.reset(np.ones(e, dtype=bool), info["pos_m"])
    vmax = m.dynamics.max_speed_m_s
    rng = np.random.default_rng(seed)
    acted = 0
    for _ in range(25):
        actions = _converging(rng, e)
        obs, _, _, _, info = env.step(actions)
        ref.step(np.clip(actions, -1.0, 1.0) * vmax)  # what rollout() sends for a policy's raw actions
        if info["ended"].any():  # an auto-reset starts new episodes in the env only
            break
        np.testing.assert_array_equal(info["pos_m"], ref.pos_m)
        np.testing.assert_array_equal(info["vel_m_s"], ref.vel_m_s)
        np.testing.assert_array_equal(env.world.separation_now, ref.separation_now)
        np.testing.assert_array_equal(env.world.geofence_now, ref.geofence_now)
        if last_command:  # the actors see what was really sent, as the flight feeds them
            np.testing.assert_array_equal(env._last_cmd, ref.last_command_m_s / vmax)
        acted += int(ref.separation_now.sum())
    np.testing.assert_array_equal(env.world.interventions, ref.interventions)
    assert acted > 0, "the shields never acted: the test checks nothing"


def _step_both(m_on, m_off, steps: int = 15):
    """The same actions on the shielded and the plain training env (same starts); positions of each."""
    on = training_env(m_on, 2, threshold_m=1.0, starts="fixed", seed=0)
    off = training_env(m_off, 2, threshold_m=1.0, starts="fixed", seed=0)
    on.reset()
    off.reset()
    rng = np.random.default_rng(1)
    for _ in range(steps):
        a = _converging(rng, 2)
        _, _, _, _, i_on = on.step(a)
        _, _, _, _, i_off = off.step(a)
    return on, off, i_on["pos_m"], i_off["pos_m"]


def test_the_option_is_what_wraps_the_world_and_it_changes_the_flight():
    m_on, m_off = _shielded(), tiny_mission(**CLOSE)
    assert not m_off.training.shielded
    on, off, pos_on, pos_off = _step_both(m_on, m_off)
    assert isinstance(on.world, ShieldedWorld) and not isinstance(off.world, ShieldedWorld)
    assert on.world.total_interventions > 0
    assert not np.allclose(pos_on, pos_off)
    # Unshielded, the converging drones pass closer than the shield lets them.
    sep = lambda p: np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)[:, [0, 0, 1], [1, 2, 2]].min()  # noqa: E731
    assert sep(pos_on) > sep(pos_off)


def test_the_trainer_and_its_policy_check_train_through_the_shields():
    m = _shielded()
    tr = Trainer(m, seed=0)
    assert isinstance(tr.env.world, ShieldedWorld)
    assert tr.env.world.params == SafetyParams.from_mission(m)
    tr._policy_check()
    assert tr._check_env is not None and isinstance(tr._check_env.world, ShieldedWorld)
    tr.run()
    assert tr.finished and tr.env.world.total_interventions > 0
    # A resumed trainer rebuilds its check env shielded too.
    again = Trainer(m, seed=0)
    again.load_state_dict(tr.state_dict())
    assert again._check_env is not None and isinstance(again._check_env.world, ShieldedWorld)
    assert not isinstance(Trainer(tiny_mission(**CLOSE), seed=0).env.world, ShieldedWorld)  # off by default


def test_the_generalists_rounds_train_through_the_shields():
    task = {"drones": [2, 3], "shapes": ["circle", "line"], "spacing_m": [2.0, 3.0], "starts": ["random"],
            "start_box_m": 10.0, "start_spacing_m": 2.0}
    m = tiny_mission(
        observation="neighbours", observation_neighbours=2, observation_last_command=True, task=task,
        arena={"x_min_m": -12.0, "x_max_m": 12.0, "y_min_m": -12.0, "y_max_m": 12.0},
        training={"network": "deepsets", "phi_hidden": [8], "actor_hidden": [16], "critic_hidden": [16],
                  "batch_size": 16, "learning_starts": 16, "max_steps_per_episode": 8, "num_envs": 3,
                  "shielded": True},
        reward={"c_shield": 1.0},
    )
    tr = GeneralistTrainer(m, seed=0)
    _, tm = tr.draw_task()
    env = tr._env_for(tm, 3, 3.0)
    assert isinstance(env.world, ShieldedWorld) and env.world.num_drones == tm.n_drones
    assert env.world.params == SafetyParams.from_mission(tm)
    tr.run(max_wall_s=0.3)
    assert tr.episodes > 0


def test_the_shield_penalty_is_what_the_shields_did_and_nothing_else():
    """c_shield against a plain reference: the reward difference, drone by drone, is -c_shield where a shield
    changed the drone's command in that step."""
    c = 2.5
    m_pen, m_plain = _shielded(reward={"c_shield": c}), _shielded()
    pen = training_env(m_pen, 3, threshold_m=1.0, starts="jitter", seed=5)
    plain = training_env(m_plain, 3, threshold_m=1.0, starts="jitter", seed=5)
    pen.reset()
    plain.reset()
    rng = np.random.default_rng(2)
    hits = 0
    for _ in range(20):
        a = _converging(rng, 3)
        _, r_pen, _, _, info = pen.step(a)
        _, r_plain, _, _, info_plain = plain.step(a)
        assert "shield_reward" not in info_plain  # off (c_shield 0): the reward is the paper's terms only
        np.testing.assert_array_equal(info["pos_m"], info_plain["pos_m"])  # the penalty changes no flight
        sep, geo = pen.world.separation_now, pen.world.geofence_now
        expected = np.zeros((3, 3))
        for i in range(3):
            for j in range(3):
                if sep[i, j] or geo[i, j]:
                    expected[i, j] = -c
                    hits += 1
        np.testing.assert_allclose(r_pen - r_plain, expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(info["shield_reward"], expected)
    assert hits > 0, "the shields never acted: the test checks nothing"


def test_a_shield_penalty_without_a_shielded_world_is_refused():
    from swarmctl.envs.formation import FormationEnv
    from swarmctl.errors import MissionError

    with pytest.raises(MissionError, match=r"reward.c_shield 1 needs training.shielded: true"):
        tiny_mission(reward={"c_shield": 1.0})
    m = _shielded(reward={"c_shield": 1.0})
    with pytest.raises(MissionError, match="needs a world that reports its shields, not a SurrogateWorld"):
        FormationEnv(m, num_envs=2)
