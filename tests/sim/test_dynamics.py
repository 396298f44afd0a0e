"""Invariants of the surrogate's velocity-loop model."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.sim.dynamics import DynamicsParams, DynamicsStepper, clip_norm, step_dynamics

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)

params = st.builds(
    DynamicsParams,
    max_speed_m_s=st.floats(0.2, 10),
    max_accel_m_s2=st.floats(0.2, 20),
    time_constant_s=st.floats(0.01, 2),
    substeps=st.integers(1, 12),
    control_period_s=st.floats(0.02, 1),
)


def reference_step(pos, vel, cmd, p: DynamicsParams):
    """The model written plainly: substep by substep, vector by vector."""
    dt = p.control_period_s / p.substeps
    cmd = clip_norm(cmd, p.max_speed_m_s)
    pos, vel = pos.copy(), vel.copy()
    gain = min(1.0, dt / p.time_constant_s)
    for _ in range(p.substeps):
        vel = vel + clip_norm((cmd - vel) * gain, p.max_accel_m_s2 * dt)
        pos = pos + vel * dt
    return pos, vel


@st.composite
def states(draw, num_envs=None):
    p = draw(params)
    e = num_envs or draw(st.integers(1, 6))
    a = draw(st.integers(1, 5))
    pos = draw(arrays(np.float64, (e, a, 2), elements=finite))
    vel = clip_norm(draw(arrays(np.float64, (e, a, 2), elements=st.floats(-20, 20))), p.max_speed_m_s)
    cmd = draw(arrays(np.float64, (e, a, 2), elements=st.floats(-30, 30)))
    return p, pos, vel, cmd


@given(states())
def test_speed_limit_holds(s):
    p, pos, vel, cmd = s
    for _ in range(3):
        pos, vel = step_dynamics(pos, vel, cmd, p)
        assert np.linalg.norm(vel, axis=-1).max() <= p.max_speed_m_s * (1 + 1e-12)


@given(states())
def test_matches_the_plain_reference(s):
    p, pos, vel, cmd = s
    got_pos, got_vel = step_dynamics(pos, vel, cmd, p)
    want_pos, want_vel = reference_step(pos, vel, cmd, p)
    np.testing.assert_allclose(got_vel, want_vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got_pos, want_pos, rtol=0, atol=1e-9)


@given(states())
def test_batched_step_equals_each_env_alone(s):
    p, pos, vel, cmd = s
    all_pos, all_vel = step_dynamics(pos, vel, cmd, p)
    for e in range(pos.shape[0]):
        one_pos, one_vel = step_dynamics(pos[e : e + 1], vel[e : e + 1], cmd[e : e + 1], p)
        assert np.array_equal(one_pos[0], all_pos[e])
        assert np.array_equal(one_vel[0], all_vel[e])


@given(states())
def test_rest_with_zero_command_stays_at_rest(s):
    p, pos, _, _ = s
    vel = np.zeros_like(pos)
    new_pos, new_vel = step_dynamics(pos, vel, np.zeros_like(pos), p)
    assert np.array_equal(new_pos, pos)
    assert np.array_equal(new_vel, vel)


@given(states())
def test_acceleration_limit_holds(s):
    p, pos, vel, cmd = s
    _, new_vel = step_dynamics(pos, vel, cmd, p)
    dv = np.linalg.norm(new_vel - vel, axis=-1)
    assert dv.max() <= p.max_accel_m_s2 * p.control_period_s * (1 + 1e-9) + 1e-12


def test_velocity_converges_to_a_reachable_command():
    p = DynamicsParams(2.0, 3.0, 0.35, 4, 0.3)
    pos, vel = np.zeros((1, 1, 2)), np.zeros((1, 1, 2))
    cmd = np.array([[[1.2, -0.5]]])
    for _ in range(40):
        pos, vel = step_dynamics(pos, vel, cmd, p)
    np.testing.assert_allclose(vel, cmd, atol=1e-6)
    # a command beyond max speed is met at max speed, in its direction
    cmd = np.array([[[30.0, 40.0]]])
    for _ in range(40):
        pos, vel = step_dynamics(pos, vel, cmd, p)
    np.testing.assert_allclose(vel, [[[1.2, 1.6]]], atol=1e-6)


def test_stepper_updates_in_place_and_accepts_strided_commands():
    p = DynamicsParams(2.0, 3.0, 0.35, 4, 0.3)
    pos, vel = np.zeros((2, 3, 2)), np.zeros((2, 3, 2))
    cmd = np.ones((2, 3, 4))[..., ::2]  # not C-contiguous
    want_pos, want_vel = step_dynamics(pos, vel, np.ascontiguousarray(cmd), p)
    DynamicsStepper(p, (2, 3)).step(pos, vel, cmd)
    assert np.array_equal(pos, want_pos) and np.array_equal(vel, want_vel)

