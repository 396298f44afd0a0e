"""The greedy baseline: bounded actions, reaches formations, resolves crossing and head-on conflicts."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.envs import FormationEnv
from swarmctl.mission import load_mission, mission_from_dict
from swarmctl.sim.greedy import GreedyParams, greedy_actions

GP = GreedyParams(max_speed_m_s=2.0, s2_m=0.5, repulse_radius_m=2.5)


@given(arrays(np.float64, st.tuples(st.integers(1, 3), st.integers(1, 5), st.just(2)), elements=st.floats(-30, 30)))
def test_actions_are_in_the_unit_box(pos):
    a = greedy_actions(pos, np.zeros_like(pos), np.zeros(pos.shape[1:]), GP)
    assert a.shape == pos.shape
    assert np.isfinite(a).all() and np.abs(a).max() <= 1.0


def test_points_at_the_target_when_alone():
    a = greedy_actions(np.array([[[3.0, 4.0]]]), np.zeros((1, 1, 2)), np.zeros((1, 2)), GP)
    np.testing.assert_allclose(a[0, 0], [-0.6, -0.8])  # saturated: unit speed toward the target


def run(mission, **kw):
    env = FormationEnv(mission, **kw)
    gp = GreedyParams.from_mission(mission)
    env.reset()
    min_sep = np.inf
    for _ in range(env.max_steps):
        a = greedy_actions(env.world.pos_m, env.world.vel_m_s, env.targets_m, gp)
        _, _, term, trunc, info = env.step(a)
        min_sep = min(min_sep, float(info["min_separation_m"].min()))
        if term[0] or trunc[0]:
            break
    return info, min_sep


def test_triangle_reaches_the_formation_without_crashing():
    m = load_mission("missions/triangle.yaml")
    info, min_sep = run(m)
    assert info["success"][0] and not info["crashed"][0]
    assert (info["dist_m"][0] < m.final_threshold_m).all()
    assert min_sep > m.reward.s2_m


def test_head_on_swap_is_resolved():
    # Two drones swapping places along one line: pure repulsion would stall them face to face.
    m = mission_from_dict({
        "name": "swap",
        "drones": [{"start_m": [-4.0, 0.0]}, {"start_m": [4.0, 0.0]}],
        "formation": {"targets_m": [[4.0, 0.0], [-4.0, 0.0]]},
    })
    info, min_sep = run(m)
    assert info["success"][0], info["dist_m"]
    assert min_sep > m.reward.s2_m
