"""The ``neighbours`` observation: own features, then K nearest-first neighbour slots with a valid mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.sim.observations import (
    joint_neighbour_index,
    joint_obs_dim,
    neighbour_columns,
    obs_dim,
    observe,
    with_last_command,
)


def _reference(pos, vel, targets, k, cmd=None):
    """A plain loop over envs and drones: the layout of the module docstring."""
    e, a = pos.shape[:2]
    out, index = [], []
    for n in range(e):
        rows, idx_rows = [], []
        for i in range(a):
            others = sorted((j for j in range(a) if j != i), key=lambda j: (float(np.sum((pos[n, j] - pos[n, i]) ** 2)), j))
            own = [*(pos[n, i] - targets[i]), *vel[n, i]]
            slots, cmds, idx = [], [], []
            for s in range(k):
                if s < len(others):
                    j = others[s]
                    slots += [*(pos[n, j] - pos[n, i]), *(vel[n, j] - vel[n, i]), 1.0]
                    cmds += [] if cmd is None else list(cmd[n, j])
                    idx.append(j)
                else:
                    slots += [0.0] * 5
                    cmds += [] if cmd is None else [0.0, 0.0]
                    idx.append(-1)
            extra = [] if cmd is None else [*cmd[n, i], *cmds]
            rows.append(own + slots + extra)
            idx_rows.append(idx)
        out.append(rows)
        index.append(idx_rows)
    return np.array(out), np.array(index)


STATES = st.integers(1, 7).flatmap(
    lambda a: st.tuples(
        arrays(np.float64, st.tuples(st.integers(1, 3), st.just(a), st.just(2)), elements=st.floats(-20, 20)),
        arrays(np.float64, (a, 2), elements=st.floats(-20, 20)),
        st.integers(1, 8),
    )
)


@given(STATES, st.booleans())
@settings(max_examples=60, deadline=None)
def test_neighbours_follow_the_documented_layout(state, last_command):
    pos, targets, k = state
    vel = np.tanh(pos[..., ::-1] * 0.1)
    cmd = np.tanh(pos * 0.3) if last_command else None
    obs, joint = observe(pos, vel, targets, "neighbours", neighbours=k)
    if last_command:
        obs, joint = with_last_command(obs, joint, cmd, "neighbours")
    want, want_idx = _reference(pos, vel, targets, k, cmd)
    e, a = pos.shape[:2]
    np.testing.assert_allclose(obs, want, rtol=0, atol=1e-12)
    assert obs.shape == (e, a, obs_dim("neighbours", a, last_command, k))
    assert joint.shape == (e, joint_obs_dim(a, last_command, "neighbours", k))
    np.testing.assert_array_equal(joint_neighbour_index(joint, a, k), want_idx)
    np.testing.assert_array_equal(joint[:, : a * obs.shape[2]], obs.reshape(e, -1))


@given(st.integers(1, 12), st.integers(1, 12), st.integers(1, 8), st.booleans())
def test_the_size_does_not_depend_on_the_drone_count(a, b, k, last_command):
    assert obs_dim("neighbours", a, last_command, k) == obs_dim("neighbours", b, last_command, k)


def test_columns_name_every_value_once():
    for k in (1, 3, 6):
        for last in (False, True):
            own, slots = neighbour_columns(k, last)
            cols = np.concatenate([own, slots.ravel()])
            assert sorted(cols.tolist()) == list(range(obs_dim("neighbours", 3, last, k)))
            assert (slots[:, -1] == 4 + 5 * np.arange(k) + 4).all()  # the valid flag is each slot's last column


def test_an_env_in_neighbours_mode_passes_the_contract():
    from swarmctl.envs.checks import check_env
    from swarmctl.envs.formation import FormationEnv
    from swarmctl.mission import load_mission

    square = load_mission(Path(__file__).resolve().parents[2] / "missions" / "square4.yaml")
    for last in (False, True):
        m = square.model_copy(update={"observation": "neighbours", "observation_neighbours": 2,
                                      "observation_last_command": last})
        check_env(lambda m=m: FormationEnv(m, num_envs=4, starts="random", seed=0), num_steps=120)


def test_telemetry_noise_reaches_the_own_features_and_the_critic_vector_alike():
    """With obs noise the own features are noisy, the slots stay exact differences, and the critic vector is
    the noisy actor observations followed by the neighbour indices."""
    from swarmctl.envs.formation import FormationEnv
    from swarmctl.mission import load_mission

    tri = load_mission(Path(__file__).resolve().parents[2] / "missions" / "triangle.yaml")
    assert tri.dynamics.randomize.obs_noise_m > 0
    m = tri.model_copy(update={"observation": "neighbours", "observation_neighbours": 2})
    env = FormationEnv(m, num_envs=3, starts="random", seed=0)
    obs, _ = env.reset(seed=1)
    obs, *_ = env.step(np.zeros((3, 3, 2)))
    pos, vel = env.world.pos_m, env.world.vel_m_s
    exact, exact_joint = observe(pos, vel, env.targets_m, "neighbours", neighbours=2)
    exact, exact_joint = with_last_command(exact, exact_joint, np.zeros((3, 3, 2)), "neighbours")
    assert not np.array_equal(obs[..., :4], exact[..., :4])
    assert np.abs(obs[..., :4] - exact[..., :4]).max() < 8 * 0.05
    np.testing.assert_array_equal(obs[..., 4:], exact[..., 4:])
    joint = env.joint_obs()
    np.testing.assert_array_equal(joint[:, : 3 * env.obs_dim], obs.reshape(3, -1))
    np.testing.assert_array_equal(joint[:, 3 * env.obs_dim :], exact_joint[:, 3 * env.obs_dim :])
