"""FormationEnv: the contract (via swarmctl.envs.checks), episode semantics, auto-reset, starts, seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.envs import FormationEnv, SurrogateWorld, World, sample_starts
from swarmctl.envs.checks import check_env
from swarmctl.errors import MissionError
from swarmctl.mission import load_mission, mission_from_dict
from swarmctl.sim.dynamics import DynamicsParams
from swarmctl.sim.observations import observe
from swarmctl.sim.rewards import pairwise_distances, settle_reward

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = sorted((ROOT / "missions").rglob("*.yaml"))  # missions/hard/ too
TRIANGLE = load_mission(ROOT / "missions" / "triangle.yaml")


def mission(**overrides):
    data = {
        "name": "t",
        "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]}, {"start_m": [0.0, 3.0]}],
        "formation": {"targets_m": [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]},
    }
    for key, value in overrides.items():
        data[key] = value
    return mission_from_dict(data)


def test_shipped_missions_exist():
    assert len(MISSIONS) >= 5
    assert {"swap4", "swap6", "swap8", "swap12", "cross8", "shuffle12"} <= {
        p.stem for p in MISSIONS if p.parent.name == "hard"}


@pytest.mark.parametrize("path", MISSIONS, ids=[str(p.relative_to(ROOT / "missions")) for p in MISSIONS])
def test_every_shipped_mission_loads_and_runs_ten_steps(path):
    m = load_mission(path)
    env = FormationEnv(m, num_envs=2)
    obs, _ = env.reset()
    assert obs.shape == (2, m.n_drones, env.obs_dim)
    rng = np.random.default_rng(0)
    for _ in range(10):
        obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, (2, m.n_drones, 2)))
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        assert rew.shape == (2, m.n_drones)


@pytest.mark.parametrize("observation", ["joint", "local", "relative"])
@pytest.mark.parametrize("starts", ["fixed", "jitter", "random"])
def test_contract_holds(observation, starts):
    m = mission(observation=observation, training={"max_steps_per_episode": 30})
    check_env(lambda: FormationEnv(m, num_envs=8, starts=starts, seed=3), num_steps=80)


def test_contract_holds_with_terminate_on_exit_and_a_small_arena():
    m = mission(arena={"x_min_m": -6, "x_max_m": 6, "y_min_m": -6, "y_max_m": 6, "terminate_on_exit": True},
                training={"max_steps_per_episode": 40})
    check_env(lambda: FormationEnv(m, num_envs=8, starts="random", seed=1), num_steps=120)


def test_zero_actions_truncate_at_the_time_limit():
    m = mission(training={"max_steps_per_episode": 7})
    env = FormationEnv(m, num_envs=3)
    env.reset()
    for t in range(7):
        obs, rew, term, trunc, info = env.step(np.zeros((3, 3, 2)))
        assert not term.any()
        assert trunc.all() == (t == 6)
    assert np.array_equal(info["episode_length"], [7, 7, 7])
    assert not info["success"].any()
    # the returned obs is the new episode's first obs; final_obs is the old episode's last obs
    assert np.array_equal(env.episode_steps, [0, 0, 0])
    np.testing.assert_allclose(info["final_obs"], obs)  # drones never moved: same state either way


def drive_into_each_other(env):
    # drones 1 and 2 start 6 m apart on x = 0; fly them at each other
    a = np.zeros((env.num_envs, 3, 2))
    a[:, 1, 1] = 1.0
    a[:, 2, 1] = -1.0
    for _ in range(20):
        obs, rew, term, trunc, info = env.step(a)
        if term.any():
            return obs, rew, term, trunc, info
    raise AssertionError("no crash")


def test_crash_terminates_with_the_crash_penalty_and_auto_resets():
    env = FormationEnv(mission(), num_envs=1)
    env.reset()
    obs, rew, term, trunc, info = drive_into_each_other(env)
    assert term[0] and not trunc[0] and info["crashed"][0] and not info["success"][0]
    assert info["min_separation_m"][0] <= TRIANGLE.reward.s2_m
    assert info["reward_terms"][0, 1, 1] <= -TRIANGLE.reward.r_crash
    # the final obs shows the crash; obs is the fresh episode at the fixed starts
    final_pos = info["pos_m"][0]
    assert pairwise_distances(final_pos[None]).min() <= TRIANGLE.reward.s2_m
    want_obs, _ = observe(TRIANGLE.starts_m[None], np.zeros((1, 3, 2)), TRIANGLE.targets_m, "joint")
    np.testing.assert_array_equal(obs, want_obs)
    assert not np.array_equal(info["final_obs"], obs)
    np.testing.assert_allclose(env.world.pos_m[0], TRIANGLE.starts_m)


def test_masked_auto_reset_leaves_the_other_envs_alone():
    env = FormationEnv(mission(), num_envs=2)
    env.reset()
    a = np.zeros((2, 3, 2))
    a[0, 1, 1], a[0, 2, 1] = 1.0, -1.0  # env 0 crashes, env 1 drifts east
    a[1, :, 0] = 0.3
    for _ in range(20):
        before = env.world.pos_m.copy()
        obs, rew, term, trunc, info = env.step(a)
        if term[0]:
            break
    assert term[0] and not term[1] and not trunc[1]
    np.testing.assert_array_equal(info["final_obs"][1], obs[1])
    np.testing.assert_array_equal(env.world.pos_m[1], info["pos_m"][1])
    assert (env.world.pos_m[1, :, 0] > before[1, :, 0]).all()
    np.testing.assert_array_equal(env.world.pos_m[0], TRIANGLE.starts_m)
    assert np.isnan(info["episode_return"][1]).all() and info["episode_length"][1] == 0
    assert env.episode_steps[0] == 0 and env.episode_steps[1] > 0


def test_success_terminates_with_the_bonus():
    # start every drone within the success radius of its target: the first step is a success
    m = mission(drones=[{"start_m": [0.0, -4.8]}, {"start_m": [-4.2, 2.4]}, {"start_m": [4.3, 2.6]}])
    env = FormationEnv(m)
    env.reset()
    obs, rew, term, trunc, info = env.step(np.zeros((1, 3, 2)))
    assert term[0] and info["success"][0] and not trunc[0]
    assert (info["reward_terms"][0, :, 2] == m.reward.r_done).all()


def test_out_of_bounds_is_penalised_and_terminates_only_if_the_mission_says_so():
    for terminate in (False, True):
        m = mission(arena={"x_min_m": -6, "x_max_m": 6, "y_min_m": -6, "y_max_m": 6,
                           "terminate_on_exit": terminate})
        env = FormationEnv(m)
        env.reset()
        a = np.zeros((1, 3, 2))
        a[0, 0, 0] = 1.0  # drone 0 flies east, out of the 6 m arena
        for _ in range(30):
            obs, rew, term, trunc, info = env.step(a)
            if info["out_of_bounds"][0]:
                break
        assert info["out_of_bounds"][0]
        assert info["reward_terms"][0, 0, 3] == -m.reward.r_bound
        assert term[0] == terminate


def test_same_seed_same_rollout_and_different_seed_differs():
    def roll(seed):
        env = FormationEnv(mission(training={"max_steps_per_episode": 15}), num_envs=4, starts="random", seed=seed)
        obs, _ = env.reset()
        out = [obs]
        rng = np.random.default_rng(0)
        for _ in range(40):
            obs, rew, *_ = env.step(rng.uniform(-1, 1, (4, 3, 2)))
            out += [obs, rew]
        return out

    a, b, c = roll(5), roll(5), roll(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_reset_seed_reseeds():
    env = FormationEnv(mission(), num_envs=3, starts="random")
    first, _ = env.reset(seed=11)
    env.reset(seed=12)
    again, _ = env.reset(seed=11)
    np.testing.assert_array_equal(first, again)


@settings(max_examples=30)
@given(st.sampled_from(["jitter", "random"]), st.integers(0, 10_000), st.floats(0.0, 2.0))
def test_sampled_starts_are_inside_and_apart(mode, seed, jitter):
    m = TRIANGLE
    starts = sample_starts(mode, m.starts_m, 64, np.random.default_rng(seed), jitter_m=jitter,
                           bounds_min_m=(-10, -10), bounds_max_m=(10, 10), s1_m=m.reward.s1_m, s2_m=m.reward.s2_m)
    assert starts.shape == (64, 3, 2)
    assert (np.abs(starts) <= 10).all()
    assert pairwise_distances(starts).min() > m.reward.s1_m
    if mode == "jitter":
        assert np.abs(starts - m.starts_m).max() <= jitter


def test_impossible_random_starts_are_a_mission_error():
    # 2.4 m x 6.4 m: after the margin no three points are 3 m apart
    m = mission(arena={"x_min_m": -1.2, "x_max_m": 1.2, "y_min_m": -3.2, "y_max_m": 3.2},
                drones=[{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]}, {"start_m": [0.0, 3.0]}],
                formation={"targets_m": [[0.0, -3.0], [0.0, 0.5], [0.0, 3.0]]},
                reward={"s1_m": 3.0, "s2_m": 0.5})
    with pytest.raises(MissionError, match="could not place 3 drones with 'random' starts at least 3 m apart"):
        FormationEnv(m, starts="random").reset()


def test_bad_arguments():
    with pytest.raises(MissionError, match="unknown start mode 'spiral'"):
        FormationEnv(TRIANGLE, starts="spiral")
    with pytest.raises(MissionError, match="threshold must be > 0 m, got -1"):
        FormationEnv(TRIANGLE, threshold_m=-1)
    world = SurrogateWorld(DynamicsParams.from_mission(TRIANGLE), 2, 4)
    with pytest.raises(MissionError, match="the world has 4 drones but mission 't' has 3"):
        FormationEnv(mission(), world=world)
    with pytest.raises(RuntimeError, match="before reset"):
        FormationEnv(TRIANGLE).step(np.zeros((1, 3, 2)))


def test_set_threshold_changes_success():
    env = FormationEnv(mission(drones=[{"start_m": [0.0, -3.0]}, {"start_m": [-4.33, 0.5]},
                                       {"start_m": [4.33, 0.5]}]), threshold_m=1.0)
    env.reset()
    *_, info = env.step(np.zeros((1, 3, 2)))
    assert not info["success"][0]
    env.set_threshold(3.0)
    assert env.threshold_m == 3.0
    *_, info = env.step(np.zeros((1, 3, 2)))
    assert info["success"][0]


def test_surrogate_is_a_world_and_resets_only_masked_envs():
    w = SurrogateWorld(DynamicsParams.from_mission(TRIANGLE), 3, 3)
    assert isinstance(w, World)
    starts = np.arange(18, dtype=np.float64).reshape(3, 3, 2)
    w.reset(np.ones(3, bool), starts)
    w.step(np.ones((3, 3, 2)))
    moved = w.pos_m.copy()
    w.reset(np.array([False, True, False]), starts * 0)
    np.testing.assert_array_equal(w.pos_m[[0, 2]], moved[[0, 2]])
    np.testing.assert_array_equal(w.pos_m[1], 0.0)
    np.testing.assert_array_equal(w.vel_m_s[1], 0.0)
    assert (w.vel_m_s[[0, 2]] != 0).all()


def test_actions_are_clipped_to_the_unit_box():
    env_a, env_b = FormationEnv(TRIANGLE), FormationEnv(TRIANGLE)
    env_a.reset(), env_b.reset()
    big = np.full((1, 3, 2), 7.0)
    oa, *_ = env_a.step(big)
    ob, *_ = env_b.step(np.ones((1, 3, 2)))
    np.testing.assert_array_equal(oa, ob)


def test_targets_are_read_only_and_set_targets_moves_them():
    env = FormationEnv(mission(), num_envs=2)
    env.reset()
    with pytest.raises(ValueError, match="read-only"):
        env.targets_m[0, 0, 0] = 1.0
    new = np.array([[1.0, 1.0], [5.0, 5.0], [-5.0, 5.0]])
    env.set_targets(new)
    np.testing.assert_array_equal(env.targets_m[1], new)
    obs, rew, *_ , info = env.step(np.zeros((2, 3, 2)))
    np.testing.assert_allclose(info["dist_m"][0], np.linalg.norm(env.world.pos_m[0] - new, axis=-1))
    np.testing.assert_allclose(obs[0, 0, :2], env.world.pos_m[0, 0] - new[0])
    with pytest.raises(MissionError, match="finite"):
        env.set_targets(np.full((3, 2), np.nan))


class StridedWorld(SurrogateWorld):
    """A world whose position array is a non-contiguous view that is updated in place (like a live world)."""

    def __init__(self, *args):
        super().__init__(*args)
        self._big = np.zeros((self.num_envs, self.num_drones, 4))

    @property
    def pos_m(self):
        self._big[..., ::2] = super().pos_m
        return self._view

    def reset(self, mask, starts_m):
        super().reset(mask, starts_m)
        self._view = self._big[..., ::2]


def test_a_world_with_strided_state_gives_the_same_rollout():
    m = mission()
    a = FormationEnv(m, num_envs=2, starts="random", seed=2)
    b = FormationEnv(m, world=StridedWorld(DynamicsParams.from_mission(m), 2, 3), starts="random", seed=2)
    oa, _ = a.reset()
    ob, _ = b.reset()
    rng = np.random.default_rng(0)
    for _ in range(60):
        act = rng.uniform(-1, 1, (2, 3, 2))
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)


@pytest.mark.parametrize("observation", ["joint", "local", "relative"])
def test_batched_env_equals_each_env_alone(observation):
    m = mission(observation=observation, training={"max_steps_per_episode": 12})
    batched = FormationEnv(m, num_envs=4, starts="fixed")
    alone = [FormationEnv(m, num_envs=1, starts="fixed") for _ in range(4)]
    batched.reset()
    for env in alone:
        env.reset()
    rng = np.random.default_rng(7)
    for _ in range(60):
        a = rng.uniform(-1, 1, (4, 3, 2))
        obs, rew, term, trunc, info = batched.step(a)
        for k, env in enumerate(alone):
            o1, r1, te1, tr1, i1 = env.step(a[k : k + 1])
            assert np.array_equal(o1[0], obs[k]) and np.array_equal(r1[0], rew[k])
            assert te1[0] == term[k] and tr1[0] == trunc[k]
            assert np.array_equal(i1["final_obs"][0], info["final_obs"][k])
            assert np.array_equal(i1["final_joint_obs"][0], info["final_joint_obs"][k])


@pytest.mark.parametrize("observation", ["joint", "local", "relative"])
def test_contract_holds_with_the_last_command(observation):
    m = mission(observation=observation, observation_last_command=True, training={"max_steps_per_episode": 30})
    check_env(lambda: FormationEnv(m, num_envs=8, starts="jitter", seed=3), num_steps=80)


def test_the_last_command_is_the_clipped_action_and_zero_at_an_episode_start():
    m = mission(observation_last_command=True, training={"max_steps_per_episode": 3})
    env = FormationEnv(m, num_envs=2, starts="fixed")
    assert env.obs_dim == 6 * 3 and env.joint_obs_dim == 6 * 3
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[..., 12:], 0.0)
    act = np.array([[[2.0, -0.5], [0.1, 0.2], [-3.0, 0.0]]] * 2)
    obs, *_ = env.step(act)
    want = np.clip(act, -1, 1).reshape(2, 6)
    np.testing.assert_array_equal(obs[:, 0, 12:], want)  # joint layout: every agent sees every command
    np.testing.assert_array_equal(env.joint_obs()[:, 12:], want)
    env.step(act)
    obs, _, _, trunc, info = env.step(act)  # the time limit: both envs end and restart
    assert trunc.all()
    np.testing.assert_array_equal(info["final_joint_obs"][:, 12:], want)
    np.testing.assert_array_equal(obs[..., 12:], 0.0)


def test_without_the_field_the_observation_is_the_papers():
    env = FormationEnv(mission(), num_envs=1)
    assert env.obs_dim == 12 and env.joint_obs_dim == 12 and not env.last_command


@pytest.mark.parametrize("settle_radius_m", [None, 2.5])
def test_settle_precision_arrival_and_command_terms_are_off_by_default(settle_radius_m):
    spec = mission().reward
    assert (spec.c_settle, spec.c_precision, spec.c_arrival, spec.c_command) == (0.0, 0.0, 0.0, 0.0)
    assert spec.settle_radius_m is None
    # off, the reward is the paper's six terms; on, it adds exactly settle_reward's terms
    coefs = {"c_settle": 2.0, "c_precision": 5.0, "c_arrival": 3.0, "c_command": 4.0}
    off = FormationEnv(mission(), num_envs=4, seed=3)
    on = FormationEnv(mission(reward={**coefs, "settle_radius_m": settle_radius_m}), num_envs=4, seed=3)
    off.reset(), on.reset()
    radius = on.threshold_m if settle_radius_m is None else settle_radius_m
    rng = np.random.default_rng(0)
    added = 0.0
    for _ in range(40):  # toward the targets, with noise: the drones enter d_done, move inside it, some leave
        toward = np.clip(off.targets_m - off.world.pos_m, -1, 1)
        actions = toward + rng.uniform(-0.8, 0.8, (4, 3, 2))
        prev_dist = np.ascontiguousarray(off._prev_dist.T)
        _, r_off, *_, i_off = off.step(actions)
        _, r_on, *_, i_on = on.step(actions)
        assert np.allclose(r_off, i_off["reward_terms"].sum(axis=-1))
        assert np.array_equal(i_off["pos_m"], i_on["pos_m"])
        extra = settle_reward(i_on["dist_m"], prev_dist, i_on["vel_m_s"], radius, actions=np.clip(actions, -1, 1),
                              **coefs)
        np.testing.assert_allclose(r_on, r_off + extra, rtol=1e-12, atol=1e-12)
        added += float(np.abs(extra).sum())
    assert added > 0  # the terms did fire: the drones came within the radius


def test_success_truncates_ends_a_success_as_a_truncation_and_is_off_by_default():
    starts = [{"start_m": [0.0, -4.8]}, {"start_m": [-4.2, 2.4]}, {"start_m": [4.3, 2.6]}]
    assert mission().training.success_truncates is False
    for truncates in (False, True):
        env = FormationEnv(mission(drones=starts, training={"success_truncates": truncates}))
        env.reset()
        _, _, term, trunc, info = env.step(np.zeros((1, 3, 2)))
        assert info["success"][0] and info["ended"][0]
        assert (term[0], trunc[0]) == (not truncates, truncates)


def test_contract_holds_when_a_success_truncates():
    # a 6 m radius: random actions succeed often, and crashes still terminate
    m = mission(training={"max_steps_per_episode": 30, "success_truncates": True},
                curriculum={"stages": [{"threshold_m": 6.0}]})
    check_env(lambda: FormationEnv(m, num_envs=8, starts="jitter", seed=3), num_steps=80)


def test_contract_holds_with_the_settle_terms_on():
    m = mission(training={"max_steps_per_episode": 30},
                reward={"c_settle": 1.0, "c_precision": 2.0, "c_arrival": 1.0, "c_command": 3.0},
                curriculum={"stages": [{"threshold_m": 6.0}]})
    check_env(lambda: FormationEnv(m, num_envs=8, starts="jitter", seed=3), num_steps=40)
