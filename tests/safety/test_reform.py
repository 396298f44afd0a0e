"""``safety.on_drone_lost: reform``: the monitor drops one lost drone after ``hold_grace_s`` (a second loss, two at
once, or ``land`` land everyone, as before), and keeps its fall zone clear as a fixed obstacle; the slots for the
drones left (``clear_slots``) avoid the fall zone and are the nearest in total."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.mission.formations import clear_slots
from swarmctl.safety.rules import (
    Action,
    MonitorState,
    SafetyParams,
    SwarmSnapshot,
    evaluate,
    fall_zone_shield,
    segment_min_distance,
)
from swarmctl.sim.dynamics import DynamicsParams, step_dynamics
from swarmctl.sim.greedy import GreedyParams, greedy_actions

P = SafetyParams(max_speed_m_s=2.0, min_separation_m=1.0, control_period_s=0.3, fence_min_m=(-10.0, -10.0),
                 fence_max_m=(10.0, 10.0), telemetry_timeout_s=1.0, hold_grace_s=2.0, max_accel_m_s2=3.0,
                 on_drone_lost="reform", fall_zone_m=2.0)
POS = np.array([[0.0, -5.0], [0.0, 0.0], [4.0, 4.0]])


def snap(pos, stamp, now):
    pos = np.asarray(pos, dtype=float)
    return SwarmSnapshot(pos, np.zeros_like(pos), np.asarray(stamp, float), np.ones(len(pos), bool))


def test_one_lost_drone_is_dropped_after_the_grace_and_the_others_fly_on():
    cmd = np.full((3, 2), 0.5)
    state = MonitorState()
    v, state = evaluate(state, snap(POS, [10.0, 8.5, 10.0], 10.0), cmd, 10.0, P)
    assert v.action is Action.HOLD and not v.dropped  # first everyone holds, as with land
    v, state = evaluate(state, snap(POS, [11.9, 8.5, 11.9], 11.9), cmd, 11.9, P)
    assert v.action is Action.HOLD and not v.dropped
    v, state = evaluate(state, snap(POS, [12.0, 8.5, 12.0], 12.0), cmd, 12.0, P)
    assert v.action is Action.HOLD and v.dropped == (1,) and not v.aborted
    assert state.dropped == (1,) and state.fall_zones_m == ((0.0, 0.0),)
    assert any("landing it, the other 2 re-form" in r for r in v.reasons)
    # from then on the others fly; the dropped drone's stale telemetry no longer holds them, it gets no command
    v, state = evaluate(state, snap(POS, [12.3, 8.5, 12.3], 12.3), cmd, 12.3, P)
    assert v.action is Action.FLY and not v.dropped
    np.testing.assert_array_equal(v.cmd_m_s[1], 0.0)
    assert v.cmd_m_s[[0, 2]].any()


def test_land_is_still_the_default_and_lands_everyone():
    p = replace(P, on_drone_lost="land")
    state = MonitorState()
    for now in (10.0, 12.0):
        v, state = evaluate(state, snap(POS, [now, 8.5, now], now), np.zeros((3, 2)), now, p)
    assert v.action is Action.LAND and v.aborted and not v.dropped


def test_two_lost_at_once_or_a_second_loss_lands_everyone():
    state = MonitorState()
    for now in (10.0, 12.0):
        v, state = evaluate(state, snap(POS, [now, 8.5, 8.5], now), np.zeros((3, 2)), now, P)
    assert v.action is Action.LAND and not v.dropped
    state = MonitorState(dropped=(1,), fall_zones_m=((0.0, 0.0),))
    for now in (10.0, 12.0):
        v, state = evaluate(state, snap(POS, [8.5, 8.5, now], now), np.zeros((3, 2)), now, P)
    assert v.action is Action.LAND and not v.dropped


@settings(max_examples=80, deadline=None)
@given(x=st.floats(-6, 6), y=st.floats(-6, 6), cx=st.floats(-8, 8), cy=st.floats(-8, 8),
       speed=st.floats(0.0, 2.0), vx=st.floats(-2, 2), vy=st.floats(-2, 2))
def test_after_the_fall_zone_shield_no_drone_heads_into_a_zone(x, y, cx, cy, speed, vx, vy):
    """A drone outside a zone: its shielded command never points into the zone while it is predicted to come
    within the zone's radius plus its braking distance; a drone flying away is left alone."""
    pos = np.array([[x, y]])
    c = np.array([[cx, cy]])
    r0 = pos - c
    d = float(np.linalg.norm(r0))
    if d <= P.fall_zone_m + 1e-3:
        return
    to_c = -r0 / d
    cmd = speed * to_c + np.array([[vx, vy]]) * 0.2
    out, trips = fall_zone_shield(pos, np.zeros((1, 2)), cmd, c, P, 0.9)
    inward = float(np.dot(out[0], to_c[0]))
    if trips:
        assert inward <= 1e-9  # the part of the command toward the zone is gone
        assert np.linalg.norm(out[0]) <= np.linalg.norm(cmd[0]) + 1e-9
    else:
        assert segment_min_distance(r0, cmd, 0.9)[0] >= P.fall_zone_m or inward <= 0
        np.testing.assert_array_equal(out, cmd)


def test_in_closed_loop_a_drone_goes_around_the_fall_zone_it_would_fly_through():
    """uav_0 flies greedy from (0, -5) to (0.5, 5) past uav_1's fall zone at the origin (uav_1 dropped), through
    the monitor and the surrogate dynamics: it never enters the zone and still gets there. Without the drop the
    same flight passes within 1 m of the origin (the zone is on its way)."""
    gp = GreedyParams(max_speed_m_s=2.0, s2_m=0.5, repulse_radius_m=2.5)
    dyn = DynamicsParams(2.0, 3.0, 0.35, 2, 0.05)
    targets = np.array([[0.5, 5.0], [0.0, 0.0], [6.0, 6.0]])

    def fly(state, pos_obstacle):
        pos = np.array([[0.0, -5.0], pos_obstacle, [6.0, 6.0]])
        vel = np.zeros((3, 2))
        closest, now = np.inf, 0.0
        for _ in range(80):
            seen = pos.copy()
            act = greedy_actions(seen[None], vel[None], targets, gp)[0] * 2.0
            v, state = evaluate(state, snap(pos, [now] * 3, now), act, now, P)
            assert v.action is Action.FLY
            for _ in range(6):
                p2, v2 = step_dynamics(pos[None], vel[None], v.cmd_m_s[None], dyn)
                pos, vel = p2[0], v2[0]
                pos[1], vel[1] = pos_obstacle, 0.0
                closest = min(closest, float(np.linalg.norm(pos[0])))
            now += 0.3
        return closest, pos[0]

    free_closest, _ = fly(MonitorState(), np.array([9.0, -9.0]))  # uav_1 far away: nothing on the way
    assert free_closest < 1.0
    closest, end = fly(MonitorState(dropped=(1,), fall_zones_m=((0.0, 0.0),)), np.array([0.0, 0.0]))
    assert closest >= P.fall_zone_m, closest
    assert np.linalg.norm(end - targets[0]) < 1.0, end


pts = st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8)), min_size=4, max_size=4)


class _Slots:
    def __init__(self, slots):
        self.targets_m = [tuple(map(float, p)) for p in slots]
        self.shape = None


@settings(max_examples=60, deadline=None)
@given(slots=pts, pos=st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8)), min_size=3, max_size=3),
       zone=st.tuples(st.floats(-8, 8), st.floats(-8, 8)), radius=st.floats(0.5, 4.0))
def test_clear_slots_for_explicit_targets_are_the_nearest_clear_subset(slots, pos, zone, radius):
    s, p, z = np.asarray(slots), np.asarray(pos), np.asarray([zone])
    got = clear_slots(_Slots(s), 4, p, z, radius)
    clear = s[np.linalg.norm(s - z, axis=-1) > radius]
    if clear.shape[0] < 3:
        assert got is None
        return
    assert got is not None and got.shape == (3, 2)
    assert (np.linalg.norm(got - z, axis=-1) > radius).all()
    assert all(np.isclose(np.linalg.norm(clear - g, axis=-1), 0).any() for g in got)  # each a clear slot
    best = min(np.linalg.norm(p - clear[list(c)], axis=-1).sum()
               for c in itertools.permutations(range(clear.shape[0]), 3))
    assert np.linalg.norm(p - got, axis=-1).sum() <= best + 1e-9
