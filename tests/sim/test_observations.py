"""Observation layouts: joint (the paper), local, relative."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.sim.observations import actor_obs, drone_features, joint_obs, obs_dim, observe

POS = np.array([[[0.0, 0.0], [0.0, -3.0], [0.0, 3.0]]])
VEL = np.array([[[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]])
TARGETS = np.array([[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]])


def test_features_are_dx_dy_vx_vy():
    f = drone_features(POS, VEL, TARGETS)
    np.testing.assert_allclose(f[0, 1], [4.33, -5.5, 0.0, 1.0])


def test_joint_is_the_same_agent_ordered_vector_for_every_agent():
    f = drone_features(POS, VEL, TARGETS)
    obs = actor_obs(f, "joint")
    assert obs.shape == (1, 3, 12) == (1, 3, obs_dim("joint", 3))
    for i in range(3):
        np.testing.assert_array_equal(obs[0, i], np.concatenate([f[0, 0], f[0, 1], f[0, 2]]))
    np.testing.assert_array_equal(joint_obs(f)[0], obs[0, 0])


def test_local_is_own_features_only():
    f = drone_features(POS, VEL, TARGETS)
    obs = actor_obs(f, "local")
    assert obs.shape == (1, 3, 4)
    np.testing.assert_array_equal(obs, f)


def test_relative_is_own_features_then_the_others_in_agent_order():
    f = drone_features(POS, VEL, TARGETS)
    obs = actor_obs(f, "relative", POS, VEL)
    assert obs.shape == (1, 3, obs_dim("relative", 3)) == (1, 3, 12)
    # drone 1: own, then drone 0 and drone 2 relative to drone 1
    np.testing.assert_allclose(obs[0, 1, :4], f[0, 1])
    np.testing.assert_allclose(obs[0, 1, 4:8], [0.0, 3.0, 1.0, -1.0])
    np.testing.assert_allclose(obs[0, 1, 8:12], [0.0, 6.0, -1.0, -2.0])


def test_relative_needs_positions():
    with pytest.raises(ValueError, match="relative.*pos_m"):
        actor_obs(drone_features(POS, VEL, TARGETS), "relative")


def test_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match="unknown observation mode 'global'"):
        obs_dim("global", 3)


POS_TARGETS = st.integers(1, 4).flatmap(
    lambda a: st.tuples(
        arrays(np.float64, st.tuples(st.integers(1, 3), st.just(a), st.just(2)), elements=st.floats(-20, 20)),
        arrays(np.float64, (a, 2), elements=st.floats(-20, 20)),
    )
)
"""Positions (E, A, 2) and targets (A, 2) for 1-4 drones in 1-3 envs."""


@given(POS_TARGETS, st.sampled_from(["joint", "local", "relative"]))
def test_fast_observe_equals_the_building_blocks(pos_targets, mode):
    pos, targets = pos_targets
    vel = pos[..., ::-1] * 0.1
    obs, joint = observe(pos, vel, targets, mode)
    f = drone_features(pos, vel, targets)
    np.testing.assert_array_equal(obs, actor_obs(f, mode, pos, vel))
    np.testing.assert_array_equal(joint, joint_obs(f))
    assert obs.shape[-1] == obs_dim(mode, pos.shape[1])


def test_observe_with_a_precomputed_delta_is_the_same():
    delta = (POS - TARGETS).view(np.complex128)[..., 0]
    a = observe(POS, VEL, TARGETS, "joint")
    b = observe(POS, VEL, TARGETS, "joint", delta)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def _reference_with_commands(obs, joint, cmd, mode):
    """A plain loop over envs and drones: the layout of the module docstring."""
    e, a = cmd.shape[:2]
    out_obs, out_joint = [], []
    for k in range(e):
        out_joint.append(np.concatenate([joint[k], cmd[k].ravel()]))
        rows = []
        for i in range(a):
            if mode == "joint":
                extra = cmd[k].ravel()
            elif mode == "local":
                extra = cmd[k, i]
            else:
                extra = np.concatenate([cmd[k, i]] + [cmd[k, j] for j in range(a) if j != i])
            rows.append(np.concatenate([obs[k, i], extra]))
        out_obs.append(rows)
    return np.array(out_obs), np.array(out_joint)


@given(POS_TARGETS, st.sampled_from(["joint", "local", "relative"]))
def test_last_commands_follow_the_documented_layout(pos_targets, mode):
    from swarmctl.sim.observations import joint_obs_dim, with_last_command

    pos, targets = pos_targets
    vel = pos[..., ::-1] * 0.1
    cmd = np.tanh(pos * 0.3)
    obs, joint = observe(pos, vel, targets, mode)
    got_obs, got_joint = with_last_command(obs, joint, cmd, mode)
    want_obs, want_joint = _reference_with_commands(obs, joint, cmd, mode)
    np.testing.assert_array_equal(got_obs, want_obs)
    np.testing.assert_array_equal(got_joint, want_joint)
    assert got_obs.shape[-1] == obs_dim(mode, pos.shape[1], True)
    assert got_joint.shape[-1] == joint_obs_dim(pos.shape[1], True)


def test_observe_mission_adds_commands_only_where_the_mission_asks():
    from swarmctl_testing.missions import tiny_mission

    from swarmctl.sim.observations import observe_mission

    pos = np.zeros((1, 3, 2))
    plain = tiny_mission()
    assert observe_mission(plain, pos, pos, np.ones((1, 3, 2)))[0].shape[-1] == 12
    m = tiny_mission(observation_last_command=True)
    obs, joint = observe_mission(m, pos, pos)
    assert obs.shape[-1] == 18 and joint.shape[-1] == 18
    np.testing.assert_array_equal(obs[..., 12:], 0.0)  # nothing sent yet
    obs, _ = observe_mission(m, pos, pos, np.full((1, 3, 2), 0.5))
    np.testing.assert_array_equal(obs[..., 12:], 0.5)
