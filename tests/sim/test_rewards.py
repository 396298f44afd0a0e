"""The paper's reward terms: equal to a plain per-drone/per-pair reference, with the signs and monotonicity
the paper gives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.sim.rewards import TERM_NAMES, RewardParams, compute_rewards, pairwise_distances, settle_reward

P = RewardParams(
    c1=0.1, c2=2.0, s1_m=1.5, s2_m=0.5, r_crash=50.0, r_done=20.0, r_bound=5.0, near_radius_m=None,
    near_enter=1.0, near_stay=0.2, near_leave=-1.0, progress_improving=0.05, progress_worsening=-0.05,
    bounds_min_m=(-10.0, -10.0), bounds_max_m=(10.0, 10.0),
)
T = {name: k for k, name in enumerate(TERM_NAMES)}


def reference(pos, targets, prev_dist, prev_near, d_done, p: RewardParams):
    """The reward table written plainly, one drone and one pair at a time."""
    num_envs, num_drones = pos.shape[:2]
    terms = np.zeros((num_envs, num_drones, 6))
    for e in range(num_envs):
        for i in range(num_drones):
            dx, dy = pos[e, i] - targets[i]
            dist = math.hypot(dx, dy)
            terms[e, i, 0] = -p.c1 * (abs(dx) + abs(dy))
            for j in range(num_drones):
                if j == i:
                    continue
                d = math.dist(pos[e, i], pos[e, j])
                if d <= p.s2_m:
                    terms[e, i, 1] += -p.r_crash
                elif d < p.s1_m:
                    terms[e, i, 1] += -p.c2 * (p.s1_m - d)
            terms[e, i, 2] = p.r_done if dist < d_done else 0.0
            x, y = pos[e, i]
            outside = not (p.bounds_min_m[0] <= x <= p.bounds_max_m[0] and p.bounds_min_m[1] <= y <= p.bounds_max_m[1])
            terms[e, i, 3] = -p.r_bound if outside else 0.0
            radius = d_done if p.near_radius_m is None else p.near_radius_m
            near, was = dist < radius, bool(prev_near[e, i])
            terms[e, i, 4] = (p.near_stay if was else p.near_enter) if near else (p.near_leave if was else 0.0)
            if dist < prev_dist[e, i]:
                terms[e, i, 5] = p.progress_improving
            elif dist > prev_dist[e, i]:
                terms[e, i, 5] = p.progress_worsening
    return terms


def one(pos_xy, targets_xy, prev_dist=None, prev_near=None, d_done=1.0, p=P):
    pos = np.asarray(pos_xy, dtype=np.float64)[None]
    targets = np.asarray(targets_xy, dtype=np.float64)
    a = pos.shape[1]
    prev_dist = np.full((1, a), np.inf) if prev_dist is None else np.asarray(prev_dist, dtype=np.float64)[None]
    prev_near = np.zeros((1, a), bool) if prev_near is None else np.asarray(prev_near, dtype=bool)[None]
    return compute_rewards(pos, targets, prev_dist, prev_near, d_done, p)


coord = st.floats(-12, 12, allow_nan=False)


@given(
    arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(1, 5), st.just(2)), elements=coord),
    st.floats(0.2, 4),
    st.booleans(),
    st.data(),
)
def test_equals_the_plain_reference(pos, d_done, own_near_radius, data):
    e, a = pos.shape[:2]
    targets = data.draw(arrays(np.float64, (a, 2), elements=st.floats(-8, 8)))
    prev_dist = data.draw(arrays(np.float64, (e, a), elements=st.floats(0, 20)))
    prev_near = data.draw(arrays(np.bool_, (e, a)))
    # the variant also has asymmetric progress constants
    variant = {"near_radius_m": 2.5, "progress_improving": 0.07, "progress_worsening": -0.02}
    p = RewardParams(**{**{f: getattr(P, f) for f in P.__slots__}, **(variant if own_near_radius else {})})
    # A distance within rounding of a threshold or of the previous distance may classify either way (the
    # reference's math.hypot and the code's complex abs differ in the last bit): keep clear of such ties.
    dist_m = np.hypot(*(pos - targets).transpose(2, 0, 1))
    radius = p.near_radius_m if p.near_radius_m is not None else d_done
    assume(np.all(np.abs(dist_m - prev_dist) > 1e-9) and np.all(np.abs(dist_m - d_done) > 1e-9)
           and np.all(np.abs(dist_m - radius) > 1e-9))
    r = compute_rewards(pos, targets, prev_dist, prev_near, d_done, p)
    want = reference(pos, targets, prev_dist, prev_near, d_done, p)
    np.testing.assert_allclose(r.terms, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.total, want.sum(axis=-1), rtol=0, atol=1e-9)
    dist = np.linalg.norm(pos - targets, axis=-1)
    np.testing.assert_allclose(r.dist_m, dist, rtol=0, atol=1e-12)
    assert np.array_equal(r.success, (dist < d_done).all(axis=-1))
    if a > 1:
        sep = pairwise_distances(pos).min(axis=(1, 2))
        assert np.array_equal(r.crashed, sep <= p.s2_m)
    else:
        assert not r.crashed.any()


@given(st.floats(0, 15), st.floats(0.01, 5), st.floats(0, 2 * math.pi))
def test_target_term_is_more_negative_farther_away(d, extra, angle):
    u = np.array([math.cos(angle), math.sin(angle)])
    near = one([u * d], [[0.0, 0.0]]).terms[0, 0, T["target"]]
    far = one([u * (d + extra)], [[0.0, 0.0]]).terms[0, 0, T["target"]]
    assert near <= 0 and far < near
    assert near == pytest.approx(-P.c1 * d * (abs(u[0]) + abs(u[1])), abs=1e-9)


def danger(d: float) -> float:
    return float(one([[0.0, 0.0], [d, 0.0]], [[0.0, 0.0], [0.0, 5.0]]).terms[0, 0, T["danger"]])


@given(st.floats(P.s1_m, 30))
def test_apf_is_zero_at_and_beyond_s1(d):
    assert danger(d) == 0.0


@given(st.floats(P.s2_m, P.s1_m, exclude_min=True, exclude_max=True), st.floats(0.001, 0.5))
def test_apf_is_negative_and_grows_as_the_pair_closes_in(d, step):
    closer = max(d - step, P.s2_m + 1e-6)
    assert danger(d) < 0
    assert danger(d) == pytest.approx(-P.c2 * (P.s1_m - d))
    if closer < d:
        assert danger(closer) < danger(d)


@given(st.floats(0, P.s2_m))
def test_apf_is_minus_r_crash_at_or_within_s2(d):
    r = one([[0.0, 0.0], [d, 0.0]], [[0.0, 0.0], [0.0, 5.0]])
    assert r.terms[0, 0, T["danger"]] == -P.r_crash
    assert r.terms[0, 1, T["danger"]] == -P.r_crash
    assert r.crashed[0]


def test_apf_sums_over_the_other_drones():
    r = one([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0]], [[0, 5], [5, 5], [-5, 5]])
    assert r.terms[0, 0, T["danger"]] == pytest.approx(2 * -P.c2 * 0.5)
    assert r.terms[0, 1, T["danger"]] == pytest.approx(-P.c2 * 0.5)  # 2 m from drone 2: beyond s1


@given(st.floats(0, 0.999), st.floats(1.0, 20))
def test_done_bonus_only_inside_d_done(inside, outside):
    assert one([[inside, 0.0]], [[0.0, 0.0]]).terms[0, 0, T["done"]] == P.r_done
    assert one([[outside, 0.0]], [[0.0, 0.0]]).terms[0, 0, T["done"]] == 0.0


@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(0.001, 5), st.integers(0, 3))
def test_boundary_penalty_only_outside_the_arena(x, y, beyond, side):
    assert one([[x, y]], [[0.0, 0.0]]).terms[0, 0, T["bound"]] == 0.0
    outside = [[10 + beyond, y], [-10 - beyond, y], [x, 10 + beyond], [x, -10 - beyond]][side]
    r = one([outside], [[0.0, 0.0]])
    assert r.terms[0, 0, T["bound"]] == -P.r_bound
    assert r.out_of_bounds[0, 0]


@pytest.mark.parametrize(
    ("was_near", "now_dist", "want"),
    [(False, 0.5, P.near_enter), (True, 0.5, P.near_stay), (True, 1.5, P.near_leave), (False, 1.5, 0.0)],
    ids=["enter", "stay", "leave", "outside"],
)
def test_near_term_enter_stay_leave(was_near, now_dist, want):
    r = one([[now_dist, 0.0]], [[0.0, 0.0]], prev_near=[was_near], prev_dist=[1.0])
    assert r.terms[0, 0, T["near"]] == want


def test_near_zone_radius_can_differ_from_d_done():
    p = RewardParams(**{**{f: getattr(P, f) for f in P.__slots__}, "near_radius_m": 3.0})
    r = one([[2.0, 0.0]], [[0.0, 0.0]], prev_near=[False], d_done=1.0, p=p)
    assert r.near[0, 0] and r.terms[0, 0, T["near"]] == P.near_enter and r.terms[0, 0, T["done"]] == 0.0


@given(st.floats(0, 15), st.floats(0.001, 5))
def test_progress_term_improving_worsening(d, change):
    better = one([[d, 0.0]], [[0.0, 0.0]], prev_dist=[d + change]).terms[0, 0, T["progress"]]
    worse = one([[d + change, 0.0]], [[0.0, 0.0]], prev_dist=[d]).terms[0, 0, T["progress"]]
    same = one([[d, 0.0]], [[0.0, 0.0]], prev_dist=[d]).terms[0, 0, T["progress"]]
    assert better == P.progress_improving > 0
    assert worse == P.progress_worsening < 0
    assert same == 0.0


def test_success_needs_every_drone_inside_at_once():
    targets = [[0.0, 0.0], [5.0, 0.0]]
    assert one([[0.2, 0.0], [5.3, 0.0]], targets).success[0]
    assert not one([[0.2, 0.0], [6.3, 0.0]], targets).success[0]


@given(
    # up to 11 drones: 10 pairs per drone, past numpy's 8-element pairwise-summation block
    st.integers(1, 11).flatmap(
        lambda a: arrays(np.float64, st.tuples(st.integers(2, 9), st.just(a), st.just(2)), elements=coord)
    ),
    st.data(),
)
def test_batched_rewards_equal_each_env_alone(pos, data):
    e, a = pos.shape[:2]
    targets = data.draw(arrays(np.float64, (a, 2), elements=st.floats(-8, 8)))
    prev_dist = data.draw(arrays(np.float64, (e, a), elements=st.floats(0, 20)))
    prev_near = data.draw(arrays(np.bool_, (e, a)))
    r = compute_rewards(pos, targets, prev_dist, prev_near, 1.0, P)
    for k in range(e):
        one_env = compute_rewards(pos[k : k + 1], targets, prev_dist[k : k + 1], prev_near[k : k + 1], 1.0, P)
        assert np.array_equal(one_env.terms[0], r.terms[k])
        assert np.array_equal(one_env.min_separation_m[0], r.min_separation_m[k])


def settle_reference(dist, prev_dist, vel, d_done, c_settle, c_precision, c_arrival, actions, c_command):
    """swarmctl's settle, precision, arrival and command terms written plainly, one drone at a time."""
    out = np.zeros(dist.shape)
    for e in range(dist.shape[0]):
        for i in range(dist.shape[1]):
            speed = math.hypot(*vel[e, i])
            if dist[e, i] < d_done:
                out[e, i] -= c_settle * speed + c_precision * dist[e, i]
                out[e, i] -= c_command * (actions[e, i, 0] ** 2 + actions[e, i, 1] ** 2)
                if not prev_dist[e, i] < d_done:
                    out[e, i] -= c_arrival * speed
    return out


@given(
    arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(1, 5)), elements=st.floats(0, 4)),
    st.floats(0.2, 3),
    st.tuples(*[st.sampled_from([0.0, 0.5, 7.0]) for _ in range(4)]),
    st.data(),
)
def test_settle_reward_equals_the_plain_reference(dist, d_done, coefs, data):
    prev_dist = data.draw(arrays(np.float64, dist.shape, elements=st.floats(0, 4)))
    vel = data.draw(arrays(np.float64, dist.shape + (2,), elements=st.floats(-3, 3)))
    actions = data.draw(arrays(np.float64, dist.shape + (2,), elements=st.floats(-1, 1)))
    c_settle, c_precision, c_arrival, c_command = coefs
    got = settle_reward(dist, prev_dist, vel, d_done, c_settle=c_settle, c_precision=c_precision,
                        c_arrival=c_arrival, actions=actions, c_command=c_command)
    want = settle_reference(dist, prev_dist, vel, d_done, c_settle, c_precision, c_arrival, actions, c_command)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_precision_pays_more_at_the_target_and_arrival_charges_only_the_entering_step():
    vel = np.array([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]])
    dist = np.array([[0.1, 0.8, 1.5]])  # inside, inside, outside a 1 m radius
    kw = {"c_settle": 0.0, "c_arrival": 0.0}
    precision = settle_reward(dist, dist, vel, 1.0, c_precision=10.0, **kw)[0]
    assert precision[0] > precision[1] and precision[0] < 0 and precision[2] == 0
    entering = settle_reward(dist, np.array([[2.0, 0.9, 2.0]]), vel, 1.0, c_settle=0.0, c_precision=0.0,
                             c_arrival=3.0)[0]
    assert entering.tolist() == [-3.0, 0.0, 0.0]  # entered, was already inside, still outside


def test_the_command_term_needs_the_actions():
    z = np.zeros((1, 1))
    with pytest.raises(ValueError, match="actions"):
        settle_reward(z, z, np.zeros((1, 1, 2)), 1.0, c_settle=0.0, c_precision=0.0, c_arrival=0.0, c_command=1.0)


@given(arrays(bool, st.tuples(st.integers(1, 5), st.integers(1, 6))), st.data(),
       st.floats(0.0, 100.0, allow_nan=False))
def test_the_shield_penalty_is_one_charge_per_overridden_drone(sep, data, c):
    from swarmctl.sim.rewards import shield_penalty

    geo = data.draw(arrays(bool, sep.shape))
    out = shield_penalty(sep, geo, c)
    assert out.shape == sep.shape
    for e in range(sep.shape[0]):
        for i in range(sep.shape[1]):
            assert out[e, i] == (-c if (sep[e, i] or geo[e, i]) else 0.0)
