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



# ----------------------------------------------------------------------------------------------- guided model
from swarmctl.sim.dynamics import GuidedStepper, make_stepper  # noqa: E402


def reference_sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """ArduPilot's ``sqrt_controller`` (AP_Math/control.cpp), transcribed for a non-negative error."""
    linear_dist = second_ord_lim / p**2
    if error > linear_dist:
        rate = np.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
    else:
        rate = error * p
    return min(rate, abs(error) / dt)


def reference_guided(pos, vel, cmds, p: DynamicsParams):
    """The guided model written plainly, drone by drone and substep by substep, with the delay as a time
    shift of the command sequence: ``cmds[k]`` is sent at the start of period k, the copter acts at time t on
    the last command sent at or before ``t - delay`` (zero before the first), and a substep flies the mean of
    that over the substep.

    Shapes:
        pos, vel: (A, 2); cmds: (K, A, 2). Returns the trajectory (K, A, 2) of positions and velocities.
    """
    dt = p.control_period_s / p.substeps
    d = p.delay_s / dt
    full = int(np.floor(d + 1e-9))
    frac = d - full if d - full > 1e-9 else 0.0
    jerk = p.max_accel_m_s2 / p.time_constant_s

    def sent_cmd(s: int, i: int) -> np.ndarray:  # the command in force in substep s (global index)
        return clip_norm(cmds[s // p.substeps, i], p.max_speed_m_s) if s >= 0 else np.zeros(2)

    a = pos.shape[0]
    pos, vel = pos.astype(float).copy(), vel.astype(float).copy()
    acc = np.zeros((a, 2))
    out_p, out_v = [], []
    for k in range(cmds.shape[0]):
        for j in range(p.substeps):
            s = k * p.substeps + j - full  # the substep index whose command is in force
            for i in range(a):
                c = (1 - frac) * sent_cmd(s, i) + frac * sent_cmd(s - 1, i)
                w = c - vel[i]
                e = float(np.hypot(*w))
                mag = min(reference_sqrt_controller(e, 1.0 / p.time_constant_s, jerk, dt), p.max_accel_m_s2)
                target = w / e * mag if e > 0 else np.zeros(2)
                acc[i] = acc[i] + clip_norm(target - acc[i], jerk * dt)
                vel[i] = vel[i] + acc[i] * dt
                pos[i] = pos[i] + vel[i] * dt
        out_p.append(pos.copy())
        out_v.append(vel.copy())
    return np.stack(out_p), np.stack(out_v)


guided_params = st.builds(
    DynamicsParams,
    max_speed_m_s=st.floats(0.5, 6),
    max_accel_m_s2=st.floats(0.5, 8),
    time_constant_s=st.floats(0.05, 1.5),
    substeps=st.integers(1, 8),
    control_period_s=st.sampled_from([0.1, 0.2, 0.3]),
    model=st.just("guided"),
    delay_s=st.one_of(st.sampled_from([0.0, 0.075, 0.15, 0.3]), st.floats(0.0, 0.45)),
)


@given(guided_params, st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_guided_matches_the_plain_reference(p, a, seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-5, 5, (a, 2))
    cmds = rng.uniform(-8, 8, (12, a, 2))
    stepper = GuidedStepper(p, (1, a))
    got_p, got_v = [], []
    pp, vv = pos[None].copy(), np.zeros((1, a, 2))
    for k in range(cmds.shape[0]):
        stepper.step(pp, vv, np.ascontiguousarray(cmds[k][None]))
        got_p.append(pp[0].copy())
        got_v.append(vv[0].copy())
    want_p, want_v = reference_guided(pos, np.zeros((a, 2)), cmds, p)
    np.testing.assert_allclose(np.stack(got_v), want_v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.stack(got_p), want_p, rtol=0, atol=1e-9)


@given(guided_params, st.integers(1, 5), st.integers(1, 3), st.integers(0, 2**31 - 1))
def test_a_batched_guided_step_equals_stepping_each_env_alone(p, e, a, seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-5, 5, (e, a, 2))
    vel = np.zeros((e, a, 2))
    cmds = rng.uniform(-8, 8, (6, e, a, 2))
    batch = GuidedStepper(p, (e, a))
    alone = [GuidedStepper(p, (1, a)) for _ in range(e)]
    bp, bv = pos.copy(), vel.copy()
    ap = [pos[i : i + 1].copy() for i in range(e)]
    av = [vel[i : i + 1].copy() for i in range(e)]
    for k in range(cmds.shape[0]):
        batch.step(bp, bv, np.ascontiguousarray(cmds[k]))
        for i in range(e):
            alone[i].step(ap[i], av[i], np.ascontiguousarray(cmds[k, i : i + 1]))
    np.testing.assert_array_equal(bp, np.concatenate(ap))
    np.testing.assert_array_equal(bv, np.concatenate(av))


@given(states())
def test_the_lag_model_behind_a_zero_delay_line_is_the_lag_stepper(s):
    p, pos, vel, cmd = s
    want_p, want_v = step_dynamics(pos, vel, cmd, p)
    gp, gv = pos.copy(), vel.copy()
    GuidedStepper(p, pos.shape[:-1], lag=True).step(gp, gv, cmd)
    np.testing.assert_allclose(gv, want_v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(gp, want_p, rtol=0, atol=1e-9)


def test_a_command_acts_exactly_delay_later():
    p = DynamicsParams(2.0, 2.5, 0.5, 4, 0.3, "guided", 0.375)  # 5 substeps of 0.075 s
    stepper = make_stepper(p, (1, 1))
    pos, vel = np.zeros((1, 1, 2)), np.zeros((1, 1, 2))
    moved = []
    for k in range(3):
        stepper.step(pos, vel, np.array([[[2.0 if k == 0 else 0.0, 0.0]]]))
        moved.append(float(pos[0, 0, 0]))
    # Sent at t = 0, acting from t = 0.375 s: nothing moves in period 0; in period 1 the last 3 substeps move.
    assert moved[0] == 0.0 and moved[1] > 0.0
    ref_p, _ = reference_guided(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[[2.0, 0.0]], [[0.0, 0.0]], [[0, 0]]]), p)
    np.testing.assert_allclose(moved, ref_p[:, 0, 0], atol=1e-12)


def test_guided_decelerates_smoothly_and_settles():
    """A stop command: the jerk limit ramps the deceleration, so the copter coasts on, then settles at rest."""
    p = DynamicsParams(2.0, 2.5, 0.5, 8, 0.3, "guided", 0.0)
    stepper = make_stepper(p, (1, 1))
    pos, vel = np.zeros((1, 1, 2)), np.zeros((1, 1, 2))
    for _ in range(20):
        stepper.step(pos, vel, np.array([[[2.0, 0.0]]]))
    assert abs(vel[0, 0, 0] - 2.0) < 0.05  # at the commanded speed
    x0 = pos[0, 0, 0]
    for _ in range(20):
        stepper.step(pos, vel, np.zeros((1, 1, 2)))
    stop_m = pos[0, 0, 0] - x0
    assert 2.0**2 / (2 * 2.5) < stop_m < 2.0 * 0.5 + 2.0**2 / (2 * 2.5) + 0.3  # more than a hard-braking stop
    assert abs(vel[0, 0, 0]) < 1e-3


def test_per_env_constants_change_only_their_env():
    p = DynamicsParams(2.0, 2.5, 0.5, 4, 0.3, "guided", 0.0)
    st_ = GuidedStepper(p, (2, 1), max_delay_s=0.6)
    st_.set_env_params(np.array([2.5, 1.0]), np.array([0.5, 0.2]), np.array([0.0, 0.6]))
    pos, vel = np.zeros((2, 1, 2)), np.zeros((2, 1, 2))
    st_.step(pos, vel, np.full((2, 1, 2), 1.0))
    alone = GuidedStepper(p, (1, 1))
    p1, v1 = np.zeros((1, 1, 2)), np.zeros((1, 1, 2))
    alone.step(p1, v1, np.full((1, 1, 2), 1.0))
    np.testing.assert_array_equal(pos[0], p1[0])
    assert (pos[1] == 0).all()  # its command is still 0.6 s away
