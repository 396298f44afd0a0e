"""The ORCA baseline: equal to a plain port of RVO2, inside every half-plane when feasible, and the paper's cases
(a head-on pair, an antipodal circle) on the surrogate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from swarmctl_testing import rvo2_reference as ref

from swarmctl.envs import FormationEnv
from swarmctl.mission import load_mission, mission_from_dict
from swarmctl.pipeline.policy import resolve_policy
from swarmctl.sim.orca import OrcaParams, orca_actions, orca_lines, preferred_velocities, solve_velocities

OP = OrcaParams(max_speed_m_s=2.0, action_scale_m_s=2.0, radius_m=0.65, time_step_s=0.3, time_horizon_s=2.0,
                lookahead_s=0.0, swirl_deg=0.0)


@st.composite
def swarms(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = draw(st.integers(1, 2))
    a = draw(st.integers(1, 7))
    pos = draw(arrays(np.float64, (e, a, 2), elements=st.floats(-4, 4)))
    vel = draw(arrays(np.float64, (e, a, 2), elements=st.floats(-2.5, 2.5)))
    targets = draw(arrays(np.float64, (a, 2), elements=st.floats(-6, 6)))
    if a > 1:  # coincident drones have no ORCA line (RVO2 divides by zero)
        d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + np.eye(a) * 1e9
        assume(d.min() > 1e-3)
    return pos, vel, targets


@settings(max_examples=60, deadline=None)
@given(swarms(), st.sampled_from([math.inf, 3.0]), st.sampled_from([0.3, 0.65, 1.2]), st.sampled_from([1.0, 2.0, 5.0]))
def test_vectorized_orca_equals_the_plain_rvo2_port(swarm, neighbor_dist, radius, tau):
    pos, vel, targets = swarm
    p = OrcaParams(max_speed_m_s=2.0, action_scale_m_s=2.0, radius_m=radius, time_step_s=0.3, time_horizon_s=tau,
                   neighbor_dist_m=neighbor_dist, lookahead_s=0.0, swirl_deg=0.0)
    point, direction, active = orca_lines(pos, vel, p)
    pref = preferred_velocities(pos, targets, p)
    got, feasible = solve_velocities(point, direction, active, pref, p.max_speed_m_s)
    for e in range(pos.shape[0]):
        ps = [tuple(map(float, x)) for x in pos[e]]
        vs = [tuple(map(float, x)) for x in vel[e]]
        for i in range(pos.shape[1]):
            want, ok = ref.new_velocity(i, ps, vs, tuple(map(float, pref[e, i])), radius, tau, 0.3, 2.0, neighbor_dist)
            np.testing.assert_allclose(got[e, i], want, rtol=0, atol=1e-9, err_msg=f"env {e} drone {i}")
            assert bool(feasible[e, i]) == ok


@settings(max_examples=60, deadline=None)
@given(swarms())
def test_a_feasible_velocity_satisfies_every_half_plane_and_the_speed_limit(swarm):
    pos, vel, targets = swarm
    point, direction, active = orca_lines(pos, vel, OP)
    v, feasible = solve_velocities(point, direction, active, preferred_velocities(pos, targets, OP), OP.max_speed_m_s)
    assert np.isfinite(v).all()
    assert (np.linalg.norm(v, axis=-1) <= OP.max_speed_m_s + 1e-9).all()
    # permitted: det(direction, point - v) <= 0 (left of the line)
    rel = point - v[..., None, :]
    det = direction[..., 0] * rel[..., 1] - direction[..., 1] * rel[..., 0]
    assert (np.where(active & feasible[..., None], det, -1.0) <= 1e-9).all()


def test_the_half_plane_takes_half_the_velocity_change():
    # Head-on at 1 m/s each, 4 m apart: the ORCA line passes through v + u/2, u the change that leaves VO^tau.
    pos = np.array([[[-2.0, 0.0], [2.0, 0.0]]])
    vel = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    point, direction, active = orca_lines(pos, vel, OP)
    assert active.all()
    # the pair's lines are mirror images: each takes exactly half (reciprocity)
    np.testing.assert_allclose(point[0, 0, 0] - vel[0, 0], -(point[0, 1, 0] - vel[0, 1]), atol=1e-12)
    u = 2 * (point[0, 0, 0] - vel[0, 0])
    # u takes the relative velocity (2, 0) onto the leg of the cone around the 1.3 m disc 4 m away
    rel = np.array([2.0, 0.0]) + u
    leg_angle = math.asin(2 * OP.radius_m / 4.0)
    assert math.isclose(abs(math.atan2(rel[1], rel[0])), leg_angle, abs_tol=1e-9)


def test_the_swirl_turns_the_preferred_velocity_clockwise():
    p = OrcaParams(max_speed_m_s=2.0, action_scale_m_s=2.0, radius_m=0.65, time_step_s=0.3, swirl_deg=90.0)
    np.testing.assert_allclose(preferred_velocities(np.array([[[-5.0, 0.0]]]), np.zeros((1, 2)), p)[0, 0],
                               [0.0, -2.0], atol=1e-12)  # east, turned to the south


def test_alone_it_flies_greedys_preferred_velocity():
    a = orca_actions(np.array([[[3.0, 4.0]]]), np.zeros((1, 1, 2)), np.zeros((1, 2)), OP)
    np.testing.assert_allclose(a[0, 0], [-0.6, -0.8])  # saturated: unit speed toward the target
    near = orca_actions(np.array([[[0.3, 0.4]]]), np.zeros((1, 1, 2)), np.zeros((1, 2)), OP)
    np.testing.assert_allclose(near[0, 0], [-0.15, -0.2])  # kp * distance: slowing near the target


def test_radius_comes_from_the_min_separation():
    m = load_mission("missions/triangle.yaml")
    p = OrcaParams.from_mission(m)
    assert p.radius_m == pytest.approx(1.5 * m.safety.min_separation_m / 2)
    assert p.time_step_s == m.control_period_s
    assert p.max_speed_m_s == min(m.dynamics.max_speed_m_s, m.safety.max_speed_m_s)


# -- the paper's cases on the surrogate ------------------------------------------------------------------------

IDEAL = {"model": "lag", "time_constant_s": 0.005, "delay_s": 0.0, "max_accel_m_s2": 20.0, "max_speed_m_s": 0.5}
"""The surrogate as close to ORCA's model (velocities change at once) as it goes: no delay, a 5 ms lag, and at
20 m/s^2 a full 1 m/s reversal takes 0.05 s of the 0.3 s step."""
PAPER = {"lookahead_s": 0.0, "swirl_deg": 0.0, "time_horizon_s": 2.0}
"""The paper's ORCA: half-planes at the current positions, the preferred velocity straight at the target (and a 2 s
horizon: with the default 1 s, 12 drones pass 4 % inside 2 r on this velocity loop)."""


def antipodal(n: int, radius_m: float, dynamics: dict | None = None) -> dict:
    starts = [[radius_m * math.cos(2 * math.pi * i / n), radius_m * math.sin(2 * math.pi * i / n)] for i in range(n)]
    data = {"name": f"antipodal{n}", "drones": [{"start_m": s} for s in starts],
            "formation": {"targets_m": [[-x, -y] for x, y in starts], "assignment": "fixed"},
            "arena": {"x_min_m": -15, "x_max_m": 15, "y_min_m": -15, "y_max_m": 15},
            "training": {"max_steps_per_episode": 500, "start_jitter_m": 0.2}}
    if dynamics is not None:
        data["dynamics"] = dynamics
    return data


def fly(data: dict, num_envs: int, **overrides: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Every env's success and minimum separation over its first episode (jittered starts: like RVO2's Circle
    example, which perturbs the preferred velocities, a perfectly symmetric circle deadlocks)."""
    m = mission_from_dict(data)
    p = OrcaParams.from_mission(m, **overrides)
    env = FormationEnv(m, num_envs=num_envs, starts="jitter", seed=1)
    env.reset()
    sep = np.full(num_envs, np.inf)
    done = np.zeros(num_envs, bool)
    ok = np.zeros(num_envs, bool)
    for _ in range(env.max_steps):
        _, _, term, trunc, info = env.step(orca_actions(env.world.pos_m, env.world.vel_m_s, env.targets_m, p))
        sep = np.where(done, sep, np.minimum(sep, info["min_separation_m"]))
        ok |= ~done & info["success"]
        done |= term | trunc
        if done.all():
            break
    return ok, sep, 2 * p.radius_m


def test_two_drones_head_on_swap_without_collision():
    data = {"name": "swap", "drones": [{"start_m": [-4.0, 0.0]}, {"start_m": [4.0, 0.0]}],
            "formation": {"targets_m": [[4.0, 0.0], [-4.0, 0.0]]}, "training": {"start_jitter_m": 0.2}}
    ok, sep, two_r = fly({**data, "dynamics": IDEAL, "training": {"max_steps_per_episode": 200}}, 4, **PAPER)
    assert ok.all()
    assert (sep >= 0.99 * two_r).all(), sep
    # with the default (lagging, delayed) velocity loop too, above the mission's min separation
    ok, sep, _ = fly(data, 4)
    m = mission_from_dict(data)
    assert ok.all() and (sep >= m.safety.min_separation_m).all(), sep


@pytest.mark.parametrize("n", [8, 12])
def test_antipodal_circle_swaps_keeping_two_radii_apart(n):
    ok, sep, two_r = fly(antipodal(n, 6.0, IDEAL), 4, **PAPER)
    assert ok.all()
    # 2 % below 2 r at most: the residual of the surrogate's 0.05 s velocity ramp
    assert (sep >= 0.98 * two_r).all(), sep


@pytest.mark.parametrize("name", ["swap4", "cross8"])
def test_with_its_defaults_it_flies_a_hard_mission_without_a_near_miss(name):
    # the lagging, delayed default velocity loop, no safety monitor: ORCA's own avoidance
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate

    m = load_mission(f"missions/hard/{name}.yaml")
    s = evaluate_surrogate(m, resolve_policy("orca", m), EvalOptions(episodes=16, seed=3, safety=False)).report.summary()
    assert s["success_rate"] == 1.0 and s["collisions"] == 0 and s["near_misses"] == 0, s


def test_orca_resolves_as_a_policy_spec():
    m = load_mission("missions/triangle.yaml")
    pol = resolve_policy("orca", m)
    assert (pol.kind, pol.label) == ("orca", "orca")
    pos = np.asarray(m.starts_m)[None]
    a = pol.act(pos, np.zeros_like(pos))
    assert a.shape == pos.shape and np.isfinite(a).all() and np.abs(a).max() <= 1.0
