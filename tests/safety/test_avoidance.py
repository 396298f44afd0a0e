"""ORCA avoidance in the monitor (``safety.avoidance: orca``): the command ORCA keeps closest to each drone's own,
the same in ``evaluate`` (fly, the live world, the agent) and ``ShieldedWorld`` (eval), off changing nothing, and
a swap that a policy blind to the others deadlocks or crowds without it and forms cleanly with it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.head_on import DIAMOND_SWAP, straight_line_npz
from swarmctl_testing.shield_fixtures import TEST_SAFETY, StillWorld, xy

from swarmctl.mission import mission_from_dict
from swarmctl.safety.rules import MonitorState, SafetyParams, SwarmSnapshot, avoidance_batch, evaluate
from swarmctl.safety.shielded import ShieldedWorld
from swarmctl.sim.orca import OrcaParams, orca_filter

OFF = TEST_SAFETY
ON = replace(OFF, avoidance="orca")


@settings(max_examples=60, deadline=None)
@given(e=st.integers(1, 3), a=st.integers(1, 7), data=st.data())
def test_off_changes_nothing_and_orca_stays_in_the_speed_disc(e, a, data):
    pos = np.stack([data.draw(xy(a, -4.0, 4.0)) for _ in range(e)])
    vel = np.stack([data.draw(xy(a, -2.0, 2.0)) for _ in range(e)])
    cmd = np.stack([data.draw(xy(a, -1.4, 1.4)) for _ in range(e)])  # within 2 m/s, as the clamp leaves it
    np.testing.assert_array_equal(avoidance_batch(pos, vel, cmd, OFF), cmd)
    out = avoidance_batch(pos, vel, cmd, ON)
    assert out.shape == cmd.shape and np.isfinite(out).all()
    assert (np.linalg.norm(out, axis=-1) <= ON.max_speed_m_s + 1e-9).all()
    if a == 1:  # nobody to avoid
        np.testing.assert_array_equal(out, cmd)


def test_far_apart_drones_keep_their_commands_and_a_head_on_pair_sidesteps():
    far = np.array([[[0.0, 0.0], [9.0, 0.0], [0.0, 9.0]]])
    cmd = np.array([[[1.0, 0.5], [-0.3, 0.2], [0.0, -1.9]]])
    np.testing.assert_allclose(avoidance_batch(far, np.zeros_like(far), cmd, ON), cmd, rtol=0, atol=1e-12)
    # a pair at rest 1.5 m apart (ORCA's 2 r), each asked to fly at full speed through the other
    pos = np.array([[[-0.75, 0.0], [0.75, 0.0]]])
    vel = np.zeros_like(pos)
    cmd = np.array([[[2.0, 0.0], [-2.0, 0.0]]])
    params = OrcaParams(max_speed_m_s=2.0, action_scale_m_s=2.0, radius_m=0.75, time_step_s=0.3)
    plain = orca_filter(cmd, pos, vel, params)[0]
    np.testing.assert_allclose(plain, 0.0, atol=1e-9)  # ORCA alone: a standstill, for good (its symmetric deadlock)
    out = avoidance_batch(pos, vel, cmd, ON)[0]
    # each keeps to its right: uav_0 flies east (its right is south), uav_1 west (north); left side to left side
    assert out[0, 1] < -0.3 and out[1, 1] > 0.3
    assert out[0, 0] - out[1, 0] <= 1e-9  # and neither closes on the other


@settings(max_examples=40, deadline=None)
@given(a=st.integers(2, 6), data=st.data())
def test_the_monitor_and_the_shielded_world_avoid_first_then_shield(a, data):
    """In ``evaluate`` (what fly sends) and in ``ShieldedWorld`` (what eval sends) avoidance on is the same as
    avoidance off fed ORCA's commands: it runs right after the speed clamp, and everything after it judges them."""
    pos = data.draw(xy(a, -2.5, 2.5))
    vel = data.draw(xy(a, -2.0, 2.0))
    cmd = data.draw(xy(a, -1.4, 1.4))
    avoided = avoidance_batch(pos[None], vel[None], cmd[None], ON)[0]
    snap = SwarmSnapshot(pos, vel, np.zeros(a), np.ones(a, dtype=bool))
    on, _ = evaluate(MonitorState(), snap, cmd, 0.0, ON)
    off, _ = evaluate(MonitorState(), snap, avoided, 0.0, OFF)
    np.testing.assert_allclose(on.cmd_m_s, off.cmd_m_s, rtol=0, atol=1e-12)
    sent = []
    for p, c in ((ON, cmd), (OFF, avoided)):
        world = StillWorld(pos[None].copy(), vel[None].copy())
        ShieldedWorld(world, p).step(c[None])
        sent.append(world.sent[-1])
    np.testing.assert_allclose(sent[0], sent[1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("avoidance", ["off", "orca"])
def test_eval_of_a_head_on_swap_forms_with_orca_avoidance(tmp_path, avoidance):
    """A policy blind to the others flies the diamond swap (breaker off): every episode deadlocks against the
    separation shield without avoidance; with it every one forms, never below the minimum separation, and the
    shields step in less."""
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy

    m = mission_from_dict({**DIAMOND_SWAP, "safety": {"avoidance": avoidance}})
    assert m.safety.deadlock_breaker == "off"
    npz = straight_line_npz(tmp_path / "straight.npz")
    s = evaluate_surrogate(m, resolve_policy(str(npz), m), EvalOptions(episodes=16, seed=3)).report.summary()
    assert s["collisions"] == 0 and s["near_misses"] == 0
    if avoidance == "off":
        assert s["success_rate"] == 0.0 and s["deadlocks"] == 16
    else:
        assert s["success_rate"] == 1.0 and s["deadlocks"] == 0
        assert s["min_separation_m"] >= m.safety.min_separation_m


def test_the_mission_field_defaults_off_and_keeps_old_fingerprints():
    m = mission_from_dict(DIAMOND_SWAP)
    assert m.safety.avoidance == "off" and SafetyParams.from_mission(m).avoidance == "off"
    on = mission_from_dict({**DIAMOND_SWAP, "safety": {"avoidance": "orca"}})
    assert SafetyParams.from_mission(on).avoidance == "orca"
    assert on.fingerprint() != m.fingerprint()
    with pytest.raises(Exception, match="avoidance"):
        mission_from_dict({**DIAMOND_SWAP, "safety": {"avoidance": "rvo"}})
