"""FormationEnv.state_dict / load_state_dict: a restored env continues its episodes in flight exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.missions import tiny_mission

from swarmctl.envs.formation import FormationEnv
from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.mission import Mission
from swarmctl.sim.dynamics import DynamicsParams


def _mission(model: str) -> Mission:
    return tiny_mission(
        training={"starts": "jitter", "success_hold_s": 0.6},
        dynamics={"model": model, "randomize": {"max_accel_m_s2": [2.0, 3.0], "time_constant_s": [0.35, 0.6],
                                                "delay_s": [0.1, 0.35], "obs_noise_m": 0.05,
                                                "obs_noise_m_s": 0.05}},
    )


@settings(max_examples=10, deadline=None)
@given(model=st.sampled_from(["guided", "lag"]), before=st.integers(0, 40), seed=st.integers(0, 2**16))
def test_a_restored_env_continues_its_episodes_exactly(model: str, before: int, seed: int) -> None:
    m = _mission(model)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(before + 30, 4, m.n_drones, 2))
    a = FormationEnv(m, num_envs=4, threshold_m=2.0, seed=seed)
    a.reset(seed=seed)
    for act in actions[:before]:
        a.step(act)
    b = FormationEnv(m, num_envs=4, threshold_m=5.0, seed=seed + 1)  # another seed and radius: all overwritten
    b.load_state_dict(a.state_dict())
    assert b.threshold_m == 2.0
    np.testing.assert_array_equal(b.joint_obs(), a.joint_obs())
    for act in actions[before:]:  # (the 15-step episodes end, and reset with randomized dynamics, in here)
        out_a, out_b = a.step(act), b.step(act)
        for x, y in zip(out_a[:4], out_b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        for key in ("success", "crashed", "ended", "pos_m", "vel_m_s", "final_joint_obs", "dist_m"):
            np.testing.assert_array_equal(out_a[4][key], out_b[4][key], err_msg=key)
    assert a.world.env_params is not None and b.world.env_params is not None
    for name, values in a.world.env_params.items():
        np.testing.assert_array_equal(values, b.world.env_params[name])


def test_the_state_needs_the_same_shape() -> None:
    m = _mission("guided")
    a = FormationEnv(m, num_envs=4)
    a.reset(seed=0)
    with pytest.raises(ValueError, match="does not fit"):
        FormationEnv(m, num_envs=3).load_state_dict(a.state_dict())


class _Unsaved:
    """A world without state_dict (as a live swarm): not a ResumableWorld."""

    def __init__(self, world: SurrogateWorld) -> None:
        self._w = world
        self.num_envs, self.num_drones = world.num_envs, world.num_drones
        self.reset, self.step = world.reset, world.step

    @property
    def pos_m(self) -> np.ndarray:
        return self._w.pos_m

    @property
    def vel_m_s(self) -> np.ndarray:
        return self._w.vel_m_s


def test_an_env_over_a_world_that_cannot_be_saved_keeps_its_rngs_only() -> None:
    m = _mission("guided")

    def make() -> FormationEnv:
        return FormationEnv(m, world=_Unsaved(SurrogateWorld(DynamicsParams.as_flown(m), 2, m.n_drones)))

    a = make()
    assert not a.resumable
    a.reset(seed=1)
    a.step(np.zeros((2, m.n_drones, 2)))
    state = a.state_dict()
    assert state["world"] is None and "steps" not in state
    b = make()
    b.load_state_dict(state)
    with pytest.raises(RuntimeError, match="before reset"):
        b.step(np.zeros((2, m.n_drones, 2)))  # no episodes in flight to continue
    # the telemetry noise's RNG carried over: the same noise on the same new episodes
    np.testing.assert_array_equal(a.reset(seed=2)[0], b.reset(seed=2)[0])
    with pytest.raises(ValueError, match="cannot restore"):
        b.load_state_dict(FormationEnv(m, num_envs=2).state_dict())
