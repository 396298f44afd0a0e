"""The deadlock breaker (``safety.deadlock_breaker``): the array rule against a plain loop, the shields still the
final arbiter, off changing nothing, and head-on pairs that deadlock without it and pass with it, closed loop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.head_on import DIAMOND_SWAP, straight_line_npz
from swarmctl_testing.loop_shields import breaker_loop, segment_min_distance, shield_envs_loop
from swarmctl_testing.shield_fixtures import TEST_SAFETY, StillWorld, xy

from swarmctl.mission import mission_from_dict
from swarmctl.safety.deadlock import shielded_drones
from swarmctl.safety.rules import (
    MonitorState,
    SafetyParams,
    SwarmSnapshot,
    breaker_stall_steps,
    clamp_speed,
    deadlock_breaker_batch,
    evaluate,
    geofence_shield,
    held_by_separation,
    min_separation_m,
    next_held_steps,
    separation_shield,
)
from swarmctl.safety.shielded import ShieldedWorld, counts_as_intervention
from swarmctl.sim.dynamics import DynamicsParams, step_dynamics

OFF = TEST_SAFETY
ON = replace(OFF, deadlock_breaker="right_hand")


def snap(pos: np.ndarray, vel: np.ndarray, now: float) -> SwarmSnapshot:
    a = pos.shape[0]
    return SwarmSnapshot(pos, vel, np.full(a, now), np.ones(a, dtype=bool))


def test_the_stall_count_and_what_counts_as_held() -> None:
    assert breaker_stall_steps(ON) == 7  # 2 s of 0.3 s periods, rounded up
    assert breaker_stall_steps(replace(ON, breaker_stall_s=0.01)) == 1
    named = np.array([True, True, True, False])
    asked = np.array([[2.0, 0.0], [2.0, 0.0], [0.0, 0.0], [2.0, 0.0]])
    sent = np.array([[1.0, 0.0], [1.2, 0.0], [0.0, 0.0], [0.0, 0.0]])
    # cut to half: held; slowed to 0.6: still getting somewhere; at rest: never held; not named: not held
    assert held_by_separation(named, asked, sent).tolist() == [True, False, False, False]
    assert next_held_steps(np.array([3, 3, 0]), np.array([True, False, True])).tolist() == [4, 0, 1]


@settings(max_examples=120, deadline=None)
@given(e=st.integers(1, 4), a=st.integers(2, 6), spread=st.sampled_from([1.5, 3.0, 6.0]), last=st.booleans(),
       data=st.data())
def test_the_array_breaker_matches_the_loop_over_envs_and_drones(e, a, spread, last, data):
    pos = np.stack([data.draw(xy(a, -spread, spread)) for _ in range(e)])
    vel = np.stack([data.draw(xy(a, -2.0, 2.0)) for _ in range(e)])
    cmd = clamp_speed(np.stack([data.draw(xy(a, -2.5, 2.5)) for _ in range(e)]).reshape(-1, 2), 2.0).reshape(e, a, 2)
    held = np.asarray(data.draw(st.lists(st.integers(0, 9), min_size=e * a, max_size=e * a))).reshape(e, a)
    prev = np.stack([data.draw(xy(a, -2.0, 2.0)) for _ in range(e)]) if last else None
    got = deadlock_breaker_batch(pos, vel, cmd, held, ON, 0.9, prev)
    want, acted, waits, blocker = breaker_loop(pos, vel, cmd, held, ON, 0.9, prev)
    np.testing.assert_allclose(got.cmd_m_s, want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.acted, acted)
    np.testing.assert_array_equal(got.waits, waits)
    np.testing.assert_array_equal(got.blocker, blocker)
    assert (np.linalg.norm(got.cmd_m_s, axis=-1) <= ON.max_speed_m_s + 1e-9).all()


@settings(max_examples=60, deadline=None)
@given(a=st.integers(2, 6), data=st.data())
def test_off_changes_nothing(a, data):
    pos = data.draw(xy(a, -2.0, 2.0))[None]
    cmd = data.draw(xy(a, -2.0, 2.0))[None]
    out = deadlock_breaker_batch(pos, np.zeros_like(pos), cmd, np.full((1, a), 100), OFF)
    assert not out.acted.any()
    np.testing.assert_array_equal(out.cmd_m_s, cmd)
    # The monitor with the breaker off, whatever it remembers of stalls: the verdict of a fresh monitor.
    s = snap(pos[0], np.zeros((a, 2)), 10.0)
    v_held, _ = evaluate(MonitorState(held_steps=np.full(a, 100)), s, cmd[0], 10.0, OFF)
    v_new, _ = evaluate(MonitorState(), s, cmd[0], 10.0, OFF)
    np.testing.assert_array_equal(v_held.cmd_m_s, v_new.cmd_m_s)
    assert v_held.trips == v_new.trips


@settings(max_examples=150, deadline=None)
@given(a=st.integers(2, 6), spread=st.sampled_from([1.5, 3.0, 6.0]), data=st.data())
def test_the_breaker_never_yields_a_command_the_shields_would_reject(a, spread, data):
    """Every drone stalled long enough for the breaker: what the monitor sends is what the geofence and separation
    shields let through unchanged, speeds stay under the cap, and no pair is predicted to close in below
    min(min separation, its distance now) (the shield's own tested property)."""
    pos = data.draw(xy(a, -spread, spread).filter(lambda p: min_separation_m(p) > 0.01))
    vel = data.draw(xy(a, -2.0, 2.0))
    cmd = data.draw(xy(a, -3.0, 3.0))
    last = data.draw(xy(a, -2.0, 2.0))
    state = MonitorState(last_cmd_m_s=last, held_steps=np.full(a, 50))
    verdict, nxt = evaluate(state, snap(pos, vel, 10.0), cmd, 10.0, ON, horizon_s=0.9)
    out = verdict.cmd_m_s
    assert (np.linalg.norm(out, axis=-1) <= ON.max_speed_m_s + 1e-9).all()
    again, _ = geofence_shield(pos, out, ON, 0.9, vel)
    again, trips = separation_shield(pos, vel, again, ON, 0.9, last)
    np.testing.assert_allclose(again, out, rtol=0, atol=1e-9)
    for i in range(a):
        for j in range(i + 1, a):
            r0 = pos[i] - pos[j]
            d_min = segment_min_distance(r0, out[i] - out[j], 0.9)
            assert d_min >= min(ON.min_separation_m, float(np.hypot(*r0))) - 1e-6
    acted = [t for t in verdict.trips if t.monitor == "deadlock breaker"]
    assert nxt.held_steps is not None
    for t in acted:  # a drone the breaker moved keeps its stall count going
        assert nxt.held_steps[t.drone_ids[0]] == 51


def _fly_head_on(p: SafetyParams, periods: int) -> tuple[np.ndarray, float, int]:
    """Two drones swap places along the x axis, each commanded straight at its target at full speed, through
    ``evaluate`` and the surrogate dynamics (finely integrated). Returns the final positions, the closest approach
    and how many periods the breaker acted."""
    targets = np.array([[4.0, 0.0], [-4.0, 0.0]])
    pos = -targets.copy()
    vel = np.zeros((2, 2))
    state = MonitorState()
    closest, broke = np.inf, 0
    dyn = DynamicsParams(2.0, 3.0, 0.35, 2, 0.05)
    for step in range(periods):
        cmd = targets - pos
        cmd *= np.minimum(1.0, 2.0 / np.maximum(np.linalg.norm(cmd, axis=-1), 1e-9))[:, None]
        verdict, state = evaluate(state, snap(pos, vel, step * 0.3), cmd, step * 0.3, p)
        broke += any(t.monitor == "deadlock breaker" for t in verdict.trips)
        if any(t.monitor == "deadlock breaker" for t in verdict.trips):
            assert counts_as_intervention([t.monitor for t in verdict.trips])
            sep, _ = shielded_drones(verdict, cmd, p.max_speed_m_s)
            assert sep.any()
        for _ in range(6):
            pos, vel = step_dynamics(pos[None], vel[None], verdict.cmd_m_s[None], dyn)
            pos, vel = pos[0], vel[0]
            closest = min(closest, min_separation_m(pos))
            if step > 5 and abs(pos[0, 0] - pos[1, 0]) < 0.05:  # passing: each is to its own right of the other
                assert pos[0, 1] < pos[1, 1]  # uav_0 heads east, its right is south
    return pos, closest, broke


def test_a_head_on_pair_deadlocks_without_the_breaker_and_passes_with_it_in_closed_loop():
    targets = np.array([[4.0, 0.0], [-4.0, 0.0]])
    pos, closest, broke = _fly_head_on(OFF, 120)
    assert broke == 0 and np.linalg.norm(pos - targets, axis=-1).min() > 3.0  # held about 1 m apart, 36 s
    pos, closest, broke = _fly_head_on(ON, 120)
    assert broke > 0
    assert np.linalg.norm(pos - targets, axis=-1).max() < 0.2
    assert closest >= ON.min_separation_m - 1e-6, closest


def test_the_shielded_world_breaks_like_the_loops():
    """A crowded world whose drones stay put: the world's breaker, shields and stall counts against the loops."""
    rng = np.random.default_rng(3)
    e, a = 6, 4
    pos = rng.uniform(-1.5, 1.5, (e, a, 2))
    vel = np.zeros((e, a, 2))
    world = StillWorld(pos, vel)
    shielded = ShieldedWorld(world, ON)
    last = np.zeros((e, a, 2))
    acted_any = False
    for _ in range(12):
        asked = clamp_speed(-pos.reshape(-1, 2) * 3.0, 2.0).reshape(e, a, 2)  # all at the middle
        held = shielded.held_steps.copy()
        shielded.step(asked)
        proposal, acted, _, _ = breaker_loop(pos, vel, asked, held, ON, shielded.horizon_s, last)
        want, hit, _, _ = shield_envs_loop(pos, vel, proposal, last, ON, shielded.horizon_s)
        np.testing.assert_allclose(world.sent[-1], want, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(shielded.breaker_now, acted)
        assert (shielded.separation_now | ~acted).all()  # a breaker action counts for the deadlock rule
        acted_any |= acted.any()
        last = want
    assert acted_any


@pytest.mark.parametrize("breaker", ["off", "right_hand"])
def test_eval_of_a_head_on_swap_deadlocks_without_the_breaker_and_forms_with_it(tmp_path, breaker):
    """The batched evaluation (ShieldedWorld over the vectorized surrogate, as ``swarmctl eval``): a policy blind to
    the others flies the diamond swap; off, every episode deadlocks; on, every one forms with no near-miss."""
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy

    raw = {**DIAMOND_SWAP, "safety": {"deadlock_breaker": breaker}}
    m = mission_from_dict(raw)
    npz = straight_line_npz(tmp_path / "straight.npz")
    s = evaluate_surrogate(m, resolve_policy(str(npz), m), EvalOptions(episodes=16, seed=3)).report.summary()
    assert s["collisions"] == 0 and s["near_misses"] == 0
    if breaker == "off":
        assert s["success_rate"] == 0.0 and s["deadlocks"] == 16
    else:
        assert s["success_rate"] == 1.0 and s["deadlocks"] == 0
        assert s["min_separation_m"] >= m.safety.min_separation_m
        assert s["shield_interventions_per_episode"] > 0
