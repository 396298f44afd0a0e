"""The array shields against the plain per-pair loops they replaced (tests/swarmctl_testing/loop_shields.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.loop_shields import final_check_loop, separation_shield_loop, shield_envs_loop
from swarmctl_testing.shield_fixtures import TEST_SAFETY, StillWorld, xy

from swarmctl.safety.rules import (
    clamp_speed,
    pair_index,
    separation_shield,
    stop_violating_pairs,
)

P = TEST_SAFETY


def crowd(n: int, spread_m: float) -> st.SearchStrategy[np.ndarray]:
    """n positions in a square of side ``spread_m``: crowded enough that many pairs are shielded."""
    return xy(n, -spread_m / 2, spread_m / 2)


@settings(max_examples=150, deadline=None)
@given(a=st.integers(1, 9), spread=st.sampled_from([2.0, 5.0, 12.0]), last=st.booleans(),
       horizon=st.sampled_from([None, 0.9, 2.0]), data=st.data())
def test_separation_shield_matches_the_pair_loop(a, spread, last, horizon, data):
    pos = data.draw(crowd(a, spread))
    vel = data.draw(xy(a, -2.5, 2.5))
    cmd = data.draw(xy(a, -2.0, 2.0))
    last_cmd = data.draw(xy(a, -2.0, 2.0)) if last else None
    got_cmd, got_trips = separation_shield(pos, vel, cmd, P, horizon, last_cmd)
    want_cmd, want_trips = separation_shield_loop(pos, vel, cmd, P, horizon, last_cmd)
    np.testing.assert_allclose(got_cmd, want_cmd, rtol=0, atol=1e-12)
    assert got_trips == want_trips


def test_the_reference_and_the_array_shield_act_on_a_crowd_of_fifty():
    """At N = 50 (1,225 pairs) in a tight crowd both stop and slow drones, and agree."""
    rng = np.random.default_rng(5)
    pos = rng.uniform(-8, 8, (50, 2))
    vel = rng.uniform(-2, 2, (50, 2))
    cmd = rng.uniform(-2, 2, (50, 2))
    got_cmd, got_trips = separation_shield(pos, vel, cmd, P, 0.9, cmd)
    want_cmd, want_trips = separation_shield_loop(pos, vel, cmd, P, 0.9, cmd)
    assert any("stopped" in t.reason for t in want_trips) and any("slowed" in t.reason for t in want_trips)
    np.testing.assert_allclose(got_cmd, want_cmd, rtol=0, atol=1e-12)
    assert got_trips == want_trips


@given(a=st.integers(1, 12))
def test_pair_index_lists_each_pair_once_in_order_and_each_drones_pairs(a):
    pair_i, pair_j, pairs_of = pair_index(a)
    want = [(i, j) for i in range(a) for j in range(i + 1, a)]
    assert list(zip(pair_i.tolist(), pair_j.tolist(), strict=True)) == want
    for i in range(a):
        others = [j for j in range(a) if j != i]
        assert [want[q] for q in pairs_of[i]] == [tuple(sorted((i, j))) for j in others]


@settings(max_examples=150, deadline=None)
@given(e=st.integers(1, 4), a=st.integers(2, 9), data=st.data())
def test_the_final_check_matches_the_sequential_sweep(e, a, data):
    """On raw (unslowed) commands in a crowd many pairs violate, and the order of the stops matters: a stopped
    pair's drones are zero for the pairs after it in the same sweep. Every env of a batch gets the loop's
    result for it alone."""
    pos = np.stack([data.draw(crowd(a, 4.0)) for _ in range(e)])
    cmd = np.stack([data.draw(xy(a, -2.0, 2.0)) for _ in range(e)])
    req = np.stack([data.draw(st.lists(st.floats(1.0, 4.0), min_size=a * (a - 1) // 2,
                                       max_size=a * (a - 1) // 2)) for _ in range(e)])
    pair_i, pair_j, _ = pair_index(a)
    got = cmd.copy()
    stopped = stop_violating_pairs(got, pos[:, pair_i] - pos[:, pair_j], req, 0.9, P)
    for k in range(e):
        want, want_stopped = final_check_loop(
            pos[k], cmd[k], {(int(i), int(j)): float(r) for i, j, r in zip(pair_i, pair_j, req[k], strict=True)},
            0.9, P)
        np.testing.assert_array_equal(got[k], want)
        assert {(int(pair_i[q]), int(pair_j[q])) for q in np.flatnonzero(stopped[k])} == want_stopped


@settings(max_examples=60, deadline=None)
@given(e=st.integers(1, 5), a=st.integers(1, 7), data=st.data())
def test_the_shielded_world_matches_shielding_env_by_env(e, a, data):
    """Two steps (the second with the first's commands as the last ones sent): the commands, the interventions
    and the drones each shield acted on are those of the per-env loop, near the fence and in crowds."""
    from swarmctl.safety.shielded import ShieldedWorld

    pos = np.stack([data.draw(xy(a, -9.8, 9.8)) for _ in range(e)])
    pos[: e // 2] *= 0.3  # some crowded envs
    vel = np.stack([data.draw(xy(a, -2.5, 2.5)) for _ in range(e)])
    world = StillWorld(pos, vel)
    shielded = ShieldedWorld(world, P)
    last = np.zeros((e, a, 2))
    hits = np.zeros(e, dtype=np.int64)
    for _ in range(2):
        asked = np.stack([data.draw(xy(a, -3.0, 3.0)) for _ in range(e)])
        shielded.step(asked)
        want, hit, sep_now, fence_now = shield_envs_loop(pos, vel, clamp_speed(asked, P.max_speed_m_s), last, P,
                                                         shielded.horizon_s)
        np.testing.assert_allclose(world.sent[-1], want, rtol=0, atol=1e-12)
        hits += hit
        np.testing.assert_array_equal(shielded.interventions, hits)
        np.testing.assert_array_equal(shielded.separation_now, sep_now)
        np.testing.assert_array_equal(shielded.geofence_now, fence_now)
        last = want
    assert shielded.total_interventions == int(hits.sum())
