"""The safety monitor: pure functions, property-tested."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.mission import load_mission
from swarmctl.safety.rules import (
    Action,
    MonitorState,
    SafetyParams,
    SwarmSnapshot,
    evaluate,
    min_separation_m,
    segment_min_distance,
    separation_shield,
    shield_horizon_s,
    watchdog_stalled,
)
from swarmctl.sim.dynamics import DynamicsParams, step_dynamics

P = SafetyParams(
    max_speed_m_s=2.0,
    min_separation_m=1.0,
    control_period_s=0.3,
    fence_min_m=(-10.0, -10.0),
    fence_max_m=(10.0, 10.0),
    telemetry_timeout_s=1.0,
    hold_grace_s=5.0,
    max_accel_m_s2=3.0,
)

xy = st.floats(-6.0, 6.0, allow_nan=False)
speed = st.floats(-4.0, 4.0, allow_nan=False)


def snap(pos, vel=None, stamp=None, connected=None, now=10.0):
    pos = np.asarray(pos, dtype=float)
    a = pos.shape[0]
    return SwarmSnapshot(
        pos_m=pos,
        vel_m_s=np.zeros((a, 2)) if vel is None else np.asarray(vel, float),
        stamp_s=np.full(a, now) if stamp is None else np.asarray(stamp, float),
        connected=np.ones(a, bool) if connected is None else np.asarray(connected, bool),
    )


def _apart(p):
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p))
    return bool((d >= 0.01).all())


def arrays(a, coord=xy):
    """A drones' positions, pairwise at least 1 cm apart (coincident drones have no direction between them)."""
    return st.lists(st.tuples(coord, coord), min_size=a, max_size=a).map(np.array).filter(_apart)


# The "pull closer" properties compare a swarm with a contracted copy of itself. The shield's closing test is an
# exact sign, so the contraction must be exact too: in floats, pos[0] + k * (pos - pos[0]) rounds, and with k = 1
# it once moved a drone 1e-308 m *away* (a subnormal y rounded to 0), which is no contraction at all. Positions on
# a 1/1024 m grid and k a multiple of 1/1024 make every product and sum exact (under 2**53).
grid_xy = st.integers(-6 * 1024, 6 * 1024).map(lambda n: n / 1024.0)


def grid_k(lo: float) -> st.SearchStrategy[float]:
    return st.integers(int(np.ceil(lo * 1024)), 1024).map(lambda n: n / 1024.0)


def cmds(a, lo=-4.0, hi=4.0):
    return st.lists(st.tuples(st.floats(lo, hi), st.floats(lo, hi)), min_size=a, max_size=a).map(np.array)


@given(a=st.integers(1, 5), data=st.data())
def test_never_outputs_speed_above_max(a, data):
    pos = data.draw(arrays(a))
    vel = data.draw(cmds(a, -2, 2))
    cmd = data.draw(cmds(a, -50, 50))
    verdict, _ = evaluate(MonitorState(), snap(pos, vel), cmd, 10.0, P)
    assert np.linalg.norm(verdict.cmd_m_s, axis=-1).max() <= P.max_speed_m_s + 1e-9


def test_nan_and_inf_commands_become_zero():
    verdict, _ = evaluate(MonitorState(), snap([[0, 0], [5, 5]]), np.array([[np.nan, 1.0], [np.inf, 0.0]]), 10.0, P)
    np.testing.assert_array_equal(verdict.cmd_m_s, 0.0)


@given(a=st.integers(1, 5), data=st.data())
def test_a_policy_fault_lands_all_whatever_else_holds_and_latches(a, data):
    # A policy that raised or proposed NaN: none of its commands is sent, the swarm lands, the flight ends
    # (aborted), and no later command (operator resume, a good-looking proposal) brings it back.
    pos = data.draw(arrays(a))
    cmd = data.draw(cmds(a, -2, 2))
    operator = tuple(data.draw(st.lists(st.sampled_from(["hold", "resume"]), max_size=2)))
    stale = data.draw(st.booleans())
    s = snap(pos, stamp=np.full(a, 0.0 if stale else 10.0))
    verdict, state = evaluate(MonitorState(), s, cmd, 10.0, P, operator, policy_fault="policy p raised at step 3")
    assert verdict.action == Action.LAND and verdict.ends_flight and verdict.aborted
    assert [t.monitor for t in verdict.trips] == ["policy"]
    assert verdict.reasons == ["policy: policy p raised at step 3: landing all"]
    assert not verdict.cmd_m_s.any()
    again, _ = evaluate(state, snap(pos), cmd, 10.3, P, ("resume",))
    assert again.action == Action.LAND and again.aborted and not again.cmd_m_s.any()


@given(a=st.integers(2, 5), data=st.data())
def test_after_shield_no_pair_is_predicted_to_close_in(a, data):
    pos = data.draw(arrays(a))
    vel = data.draw(cmds(a, -2, 2))
    cmd = data.draw(cmds(a, -2, 2))
    out, _ = separation_shield(pos, vel, cmd, P)
    for i in range(a):
        for j in range(i + 1, a):
            r0 = pos[i] - pos[j]
            d_now = np.hypot(*r0)
            d_min = segment_min_distance(r0, out[i] - out[j], P.control_period_s)
            assert d_min >= min(P.min_separation_m, d_now) - 1e-6


@given(p0=st.tuples(grid_xy, grid_xy), p1=st.tuples(grid_xy, grid_xy), k=grid_k(0.05), data=st.data())
def test_pulling_two_drones_closer_never_relaxes_the_verdict(p0, p1, k, data):
    vel = data.draw(cmds(2, -2, 2))
    cmd = data.draw(cmds(2, -2, 2))
    far = np.array([p0, p1], dtype=float)
    near = far.copy()
    near[1] = far[0] + k * (far[1] - far[0])
    v_far, _ = evaluate(MonitorState(), snap(far, vel), cmd, 10.0, P)
    v_near, _ = evaluate(MonitorState(), snap(near, vel), cmd, 10.0, P)
    assert v_near.action >= v_far.action
    sep_far = any(t.monitor == "separation" for t in v_far.trips)
    sep_near = any(t.monitor == "separation" for t in v_near.trips)
    assert sep_near or not sep_far
    assert np.all(np.linalg.norm(v_near.cmd_m_s, axis=-1) <= np.linalg.norm(v_far.cmd_m_s, axis=-1) + 1e-6)


@given(a=st.integers(3, 4), k=grid_k(0.1), data=st.data())
def test_pulling_a_swarm_together_never_removes_the_separation_verdict(a, k, data):
    """With more than two drones the shield's passes interact (slowing one drone changes its other pairs), so
    which pairs end up named can change; that the separation shield fires, and the action, cannot relax."""
    pos = data.draw(arrays(a, grid_xy))
    vel = data.draw(cmds(a, -2, 2))
    cmd = data.draw(cmds(a, -2, 2))
    near = pos[0] + k * (pos - pos[0])
    v_far, _ = evaluate(MonitorState(), snap(pos, vel), cmd, 10.0, P)
    v_near, _ = evaluate(MonitorState(), snap(near, vel), cmd, 10.0, P)
    assert v_near.action >= v_far.action
    fired_far = any(t.monitor == "separation" for t in v_far.trips)
    fired_near = any(t.monitor == "separation" for t in v_near.trips)
    assert fired_near or not fired_far


def test_head_on_pair_is_stopped_before_min_separation_in_closed_loop():
    """Two drones flown at each other at full speed through the shield and the surrogate dynamics."""
    pos = np.array([[-3.0, 0.0], [3.0, 0.0]])
    vel = np.zeros((2, 2))
    state = MonitorState()
    closest = np.inf
    trips = 0
    for step in range(60):
        cmd = np.array([[2.0, 0.0], [-2.0, 0.0]])  # straight at each other
        verdict, state = evaluate(state, snap(pos, vel, now=step * 0.3), cmd, step * 0.3, P)
        trips += sum(t.monitor == "separation" for t in verdict.trips)
        # Fine integration so the closest approach between control steps is seen too.
        for _ in range(6):
            pos, vel = step_dynamics(pos[None], vel[None], verdict.cmd_m_s[None], DynamicsParams(2.0, 3.0, 0.35, 2, 0.05))
            pos, vel = pos[0], vel[0]
            closest = min(closest, min_separation_m(pos))
    assert trips > 0
    assert closest >= P.min_separation_m - 1e-6, closest
    assert closest < 3.0  # they did approach: the shield slowed them, it did not freeze them at the start


def test_moving_apart_is_allowed_inside_min_separation():
    pos = np.array([[0.0, 0.0], [0.5, 0.0]])
    cmd = np.array([[-1.0, 0.0], [1.0, 0.0]])
    verdict, _ = evaluate(MonitorState(), snap(pos), cmd, 10.0, P)
    np.testing.assert_allclose(verdict.cmd_m_s, cmd)


def test_stale_telemetry_holds_then_lands_after_grace():
    pos = [[0.0, 0.0], [5.0, 0.0]]
    cmd = np.ones((2, 2))
    state = MonitorState()
    v, state = evaluate(state, snap(pos, stamp=[10.0, 8.5]), cmd, 10.0, P)
    assert v.action is Action.HOLD and not v.aborted
    np.testing.assert_array_equal(v.cmd_m_s, 0.0)
    assert "uav_1 telemetry 1.50 s old" in v.reasons[0]
    v, state = evaluate(state, snap(pos, stamp=[14.9, 8.5]), cmd, 14.9, P)
    assert v.action is Action.HOLD
    v, state = evaluate(state, snap(pos, stamp=[15.0, 8.5]), cmd, 15.0, P)
    assert v.action is Action.LAND and v.aborted
    assert any("hold_grace_s=5" in r for r in v.reasons)
    # latched: fresh telemetry never brings it back
    v, state = evaluate(state, snap(pos, now=20.0), cmd, 20.0, P)
    assert v.action is Action.LAND


def test_telemetry_recovering_within_grace_resumes():
    pos = [[0.0, 0.0], [5.0, 0.0]]
    cmd = np.full((2, 2), 0.1)
    v, s = evaluate(MonitorState(), snap(pos, stamp=[10.0, 7.0]), cmd, 10.0, P)
    assert v.action is Action.HOLD
    v, s = evaluate(s, snap(pos, now=11.0), cmd, 11.0, P)
    assert v.action is Action.FLY and s.hold_since_s is None
    np.testing.assert_allclose(v.cmd_m_s, cmd)


def test_lost_link_holds_then_lands():
    pos = [[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]
    v, s = evaluate(MonitorState(), snap(pos, connected=[True, False, True]), np.zeros((3, 2)), 10.0, P)
    assert v.action is Action.HOLD and v.trips[0].monitor == "link" and v.trips[0].drone_ids == (1,)
    v, s = evaluate(s, snap(pos, connected=[True, False, True], now=16.0), np.zeros((3, 2)), 16.0, P)
    assert v.action is Action.LAND and v.aborted


def test_nan_stamp_counts_as_stale():
    v, _ = evaluate(MonitorState(), snap([[0, 0], [5, 0]], stamp=[10.0, np.nan]), np.zeros((2, 2)), 10.0, P)
    assert v.action is Action.HOLD


def test_geofence_breach_lands_all_and_aborts():
    v, _ = evaluate(MonitorState(), snap([[0.0, 0.0], [10.5, 0.0]]), np.zeros((2, 2)), 10.0, P)
    assert v.action is Action.LAND and v.aborted
    assert "uav_1 at (10.50, 0.00) is outside the fence" in v.reasons[0]


def test_geofence_shield_removes_outward_command_only():
    v, _ = evaluate(MonitorState(), snap([[9.3, 0.0], [0.0, 0.0]]), np.array([[1.0, 1.0], [1.0, 0.0]]), 10.0, P)
    assert v.action is Action.FLY
    np.testing.assert_allclose(v.cmd_m_s, [[0.0, 1.0], [1.0, 0.0]])
    assert v.trips[0].monitor == "geofence" and v.trips[0].drone_ids == (0,)


def test_operator_commands():
    pos = [[0.0, 0.0], [5.0, 0.0]]
    cmd = np.full((2, 2), 0.5)
    v, s = evaluate(MonitorState(), snap(pos), cmd, 10.0, P, operator=("hold",))
    assert v.action is Action.HOLD and s.operator_hold
    v, s = evaluate(s, snap(pos), cmd, 10.3, P)
    assert v.action is Action.HOLD
    v, s = evaluate(s, snap(pos), cmd, 10.6, P, operator=("resume",))
    assert v.action is Action.FLY
    v, _ = evaluate(s, snap(pos), cmd, 10.9, P, operator=("rtl",))
    assert v.action is Action.RTL and not v.aborted
    v, _ = evaluate(s, snap(pos), cmd, 10.9, P, operator=("land",))
    assert v.action is Action.LAND and not v.aborted
    v, _ = evaluate(s, snap(pos), cmd, 10.9, P, operator=("abort",))
    assert v.action is Action.LAND and v.aborted
    with pytest.raises(ValueError, match="unknown operator command 'explode'"):
        evaluate(s, snap(pos), cmd, 10.9, P, operator=("explode",))


@pytest.mark.parametrize("kind", ["hold", "land", "rtl", "abort"])
def test_an_operator_trip_names_the_monitor_once(kind: str) -> None:
    """Issue #15, problem 6: the summary's ``monitor: reason`` read "operator: operator hold"."""
    v, _ = evaluate(MonitorState(), snap([[0.0, 0.0], [5.0, 0.0]]), np.zeros((2, 2)), 10.0, P, operator=(kind,))
    (line,) = v.reasons
    assert line.startswith("operator: ") and line.count("operator") == 1, line


def test_speed_clamp_is_reported():
    v, _ = evaluate(MonitorState(), snap([[0.0, 0.0], [5.0, 5.0]]), np.array([[3.0, 4.0], [0.0, 0.0]]), 10.0, P)
    np.testing.assert_allclose(v.cmd_m_s[0], [1.2, 1.6])
    assert v.trips[0].monitor == "speed"


def test_params_from_mission_take_the_tighter_speed():
    m = load_mission("missions/triangle.yaml")
    p = SafetyParams.from_mission(m)
    assert p.max_speed_m_s == min(m.safety.max_speed_m_s, m.dynamics.max_speed_m_s)
    assert p.fence_min_m == (m.geofence.x_min_m, m.geofence.y_min_m)
    assert p.control_period_s == m.control_period_s


def test_watchdog_stalled():
    assert not watchdog_stalled(10.0, 10.5, 1.0)
    assert watchdog_stalled(10.0, 11.01, 1.0)
    assert watchdog_stalled(float("nan"), 11.0, 1.0)


def _closed_loop_min_separation(pos0, cmd_fn, periods, latency_s, age_s, p=P):
    """Fly drones through ``evaluate`` and the surrogate dynamics with late telemetry (``age_s``), late
    commands (``latency_s``) and irregular control periods; returns the smallest separation seen (0.01 s
    resolution) and the number of separation trips."""
    dt = 0.01
    fine = DynamicsParams(2.0, 3.0, 0.35, 1, dt)
    pos = np.array(pos0, dtype=float)
    vel = np.zeros_like(pos)
    history = [(0.0, pos.copy(), vel.copy())]
    active = np.zeros_like(pos)
    pending: list[tuple[float, np.ndarray]] = []
    state = MonitorState()
    t, closest, trips, last_period = 0.0, min_separation_m(pos), 0, p.control_period_s
    for period in periods:
        seen_t = max(0.0, t - age_s)
        _, seen_pos, seen_vel = min(history, key=lambda h: abs(h[0] - seen_t))
        s = SwarmSnapshot(seen_pos, seen_vel, np.full(len(pos), seen_t), np.ones(len(pos), bool))
        verdict, state = evaluate(state, s, cmd_fn(seen_pos), t, p, horizon_s=shield_horizon_s(p, last_period))
        trips += sum(tr.monitor == "separation" for tr in verdict.trips)
        pending.append((t + latency_s, verdict.cmd_m_s))
        for _ in range(int(round(period / dt))):
            while pending and pending[0][0] <= t:
                active = pending.pop(0)[1]
            pos, vel = step_dynamics(pos[None], vel[None], active[None], fine)
            pos, vel = pos[0], vel[0]
            t += dt
            history.append((t, pos.copy(), vel.copy()))
            closest = min(closest, min_separation_m(pos))
        last_period = period
    return closest, trips


@given(
    gap=st.floats(2.5, 8.0),
    angle=st.floats(0.0, 2 * np.pi),
    periods=st.lists(st.floats(0.3, 0.8), min_size=40, max_size=40),
    latency=st.floats(0.0, 0.3),
    age=st.floats(0.0, 0.3),
)
@settings(max_examples=25)
def test_head_on_with_late_telemetry_late_commands_and_slow_loop_keeps_separation(gap, angle, periods, latency, age):
    """The case the live test found: a loaded computer runs the control loop late, samples are old and
    commands land late. Extrapolating positions by their age, taking the last command as the velocity still
    being flown, braking from the commanded closing speed, and predicting over the watchdog's timeout (or
    longer, after slow steps) keeps the pair apart."""
    d = np.array([np.cos(angle), np.sin(angle)])
    pos0 = [-0.5 * gap * d, 0.5 * gap * d]

    def at_each_other(pos):
        v = pos[1] - pos[0]
        v = v / max(np.linalg.norm(v), 1e-9) * 2.0
        return np.array([v, -v])

    closest, trips = _closed_loop_min_separation(pos0, at_each_other, periods, latency, age)
    assert trips > 0
    # 1 cm: the shield lets a pair creep up to exactly min_separation_m, and the first period, longer than any
    # before it, is predicted short (seen: 2 mm). Before the latency-aware margin this case reached 0.955 m.
    assert closest >= P.min_separation_m - 0.01, closest


def test_the_fence_shield_leaves_room_to_brake() -> None:
    """A copter 1.8 m inside the fence at 2 m/s outward: one more period of the command, then the stop takes
    the latency, the lag and the deceleration (about 2 m at these constants), so the outward command goes now."""
    from swarmctl.safety.rules import geofence_shield

    x = P.fence_max_m[0] - 1.8
    pos, cmd, vel = np.array([[x, 0.0]]), np.array([[2.0, 0.0]]), np.array([[2.0, 0.0]])
    out, trips = geofence_shield(pos, cmd, P, None, vel)
    assert out[0, 0] == 0.0 and [t.monitor for t in trips] == ["geofence"]
    far = np.array([[P.fence_max_m[0] - 6.0, 0.0]])
    assert geofence_shield(far, cmd, P, None, vel)[0][0, 0] == 2.0  # far inside: untouched
    back, _ = geofence_shield(pos, -cmd, P, None, vel)  # inward is always allowed, even while moving out
    assert back[0, 0] == -2.0


def test_a_guided_copter_flying_at_the_fence_through_the_monitor_stays_inside() -> None:
    """Closed loop with the fitted ArduCopter model (delay and jerk-limited braking): full speed toward the
    fence, every command through ``evaluate``; the copter stops inside the fence."""
    from swarmctl.sim.dynamics import make_stepper

    dyn = DynamicsParams(2.0, 2.54, 0.46, 4, 0.3, "guided", 0.19)
    p = SafetyParams(max_speed_m_s=2.0, min_separation_m=1.0, control_period_s=0.3, fence_min_m=(-10.0, -10.0),
                     fence_max_m=(10.0, 10.0), telemetry_timeout_s=1.0, hold_grace_s=3.0, max_accel_m_s2=2.54,
                     time_constant_s=0.46)
    stepper = make_stepper(dyn, (1,))
    pos, vel = np.array([[0.0, 0.0]]), np.zeros((1, 2))
    state = MonitorState()
    for k in range(80):
        snap = SwarmSnapshot(pos.copy(), vel.copy(), np.full(1, k * 0.3), np.ones(1, dtype=bool))
        verdict, state = evaluate(state, snap, np.array([[2.0, 0.0]]), k * 0.3, p)
        assert not verdict.ends_flight, verdict.reasons
        stepper.step(pos, vel, np.ascontiguousarray(verdict.cmd_m_s))
        assert pos[0, 0] <= 10.0, f"crossed the fence at step {k}: x = {pos[0, 0]:.2f}"
    assert pos[0, 0] > 5.0  # it did fly toward the fence
