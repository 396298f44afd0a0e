"""Evaluation metrics on hand-built trajectories, and the report's JSON keys."""

from __future__ import annotations

import json

import numpy as np
import pytest

from swarmctl.learn.evaluate import (
    EvalReport,
    episode_metrics,
    overshoot,
    pairwise_min_distance,
)

TARGETS = np.array([[0.0, -5.0], [5.0, 0.0]])
STARTS = np.array([[0.0, 0.0], [0.0, 3.0]])


def _metrics(pos, **kw):
    args = dict(
        threshold_m=1.0,
        s2_m=0.5,
        min_separation_m=1.0,
        control_period_s=0.5,
        bounds_min_m=(-10.0, -10.0),
        bounds_max_m=(10.0, 10.0),
    )
    args.update(kw)
    return episode_metrics(pos, np.broadcast_to(STARTS, (pos.shape[0], 2, 2)), TARGETS, **args)


def _straight(n_steps: int = 11) -> np.ndarray:
    """Both drones move in a straight line from start to target, arriving at the last step."""
    f = np.linspace(0, 1, n_steps)[:, None, None]
    return (STARTS + f * (TARGETS - STARTS))[None]


def test_success_timing_error_and_path_length() -> None:
    pos = _straight()
    m = _metrics(pos)
    assert m.success[0] and m.in_formation_at_end[0]
    # drone 0 is within 1 m from step 9 (0.5 m left), drone 1 (5.83 m path) from step 9 too
    d = np.linalg.norm(pos[0] - TARGETS, axis=-1)
    first = int(np.argmax((d < 1.0).all(axis=-1)))
    assert m.time_to_formation_s[0] == pytest.approx(first * 0.5)
    assert m.final_rms_error_m[0] == pytest.approx(0.0, abs=1e-12)
    assert m.path_length_m[0] == pytest.approx((5.0 + np.hypot(5.0, 3.0)) / 2)
    assert m.overshoot_m[0] == pytest.approx(0.0, abs=1e-12)
    assert not m.collision[0] and not m.boundary_exit[0]


def test_failure_collision_near_miss_boundary_and_overshoot() -> None:
    pos = np.repeat(_straight(), 4, axis=0)
    pos[1, 5, 1] = pos[1, 5, 0] + [0.3, 0.0]  # collision (0.3 m <= s2)
    pos[2, 5, 1] = pos[2, 5, 0] + [0.8, 0.0]  # near-miss (0.8 m < 1.0 m)
    pos[3, 6, 0] = [0.0, -12.0]  # drone 0 leaves the arena, 7 m past its target
    pos[3, -1, 0] = [0.0, -7.5]  # and ends 2.5 m past it: no formation at the end
    m = _metrics(pos)
    assert m.collision.tolist() == [False, True, False, False]
    assert m.near_miss.tolist() == [False, False, True, False]
    assert m.boundary_exit.tolist() == [False, False, False, True]
    assert m.overshoot_m[3] == pytest.approx(7.0)
    assert not m.in_formation_at_end[3] and m.final_rms_error_m[3] == pytest.approx(np.sqrt(2.5**2 / 2))
    never = _metrics(pos[:1, :3])  # stopped after 3 steps, far away
    assert not never.success[0] and np.isnan(never.time_to_formation_s[0])


def test_overshoot_is_measured_along_the_approach_only() -> None:
    pos = _straight()[:, :, :1].copy()  # one drone
    pos[0, -1, 0] = TARGETS[0] + [0.7, 0.0]  # sideways at the end: not past the target
    assert overshoot(pos, STARTS[:1], TARGETS[:1])[0, 0] == pytest.approx(0.0, abs=1e-12)
    pos[0, -1, 0] = TARGETS[0] + [0.0, -0.4]  # beyond it along the approach (southwards)
    assert overshoot(pos, STARTS[:1], TARGETS[:1])[0, 0] == pytest.approx(0.4)


def test_pairwise_min_distance_single_drone_is_inf() -> None:
    assert np.isinf(pairwise_min_distance(np.zeros((4, 1, 2)))).all()


def test_report_json_has_the_documented_keys() -> None:
    rep = EvalReport(_metrics(np.repeat(_straight(), 3, axis=0)), threshold_m=1.0, context={"policy": "x"})
    d = json.loads(rep.to_json())
    for key in (
        "success_rate",
        "collisions",
        "min_separation_m",
        "time_to_formation_s",
        "final_rms_error_m",
        "overshoot_m",
        "episodes",
        "near_misses",
        "boundary_exits",
        "path_length_m",
    ):
        assert key in d
    assert d["episodes"] == 3 and d["success_rate"] == 1.0 and d["collisions"] == 0 and d["policy"] == "x"


def test_surrogate_rollout_holds_after_the_formation_by_default() -> None:
    from swarmctl.learn.evaluate import rollout_surrogate
    from swarmctl.mission import mission_from_dict
    from swarmctl.pipeline.policy import greedy_controller

    m = mission_from_dict(
        {
            "name": "h",
            "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, 3.0]}],
            "formation": {"targets_m": [[0.0, -5.0], [5.0, 3.0]]},
            "training": {"max_steps_per_episode": 60},
        }
    )
    greedy = greedy_controller(m)
    formed = {"mask": None}

    def greedy_then_east(obs, pos, vel, targets):  # greedy until formed, then east at full speed forever
        d = np.linalg.norm(pos - m.targets_m, axis=-1).max(axis=-1)
        if formed["mask"] is None:
            formed["mask"] = np.zeros(pos.shape[0], dtype=bool)
        formed["mask"] |= d < 1.0
        east = np.zeros(pos.shape)
        east[..., 0] = 1.0
        return np.where(formed["mask"][:, None, None], east, greedy(obs, pos, vel, targets))

    # shield=False: this is about holding; the fence shield would stop the eastward flight (next test)
    held = rollout_surrogate(m, greedy_then_east, 3, starts="jitter", seed=0, shield=False)
    formed["mask"] = None
    free = rollout_surrogate(m, greedy_then_east, 3, starts="jitter", seed=0, hold_after_formation=False,
                             shield=False)
    dist_held = np.linalg.norm(held.pos_m[:, -1] - m.targets_m, axis=-1)
    dist_free = np.linalg.norm(free.pos_m[:, -1] - m.targets_m, axis=-1)
    assert dist_held.max() < 1.5  # stopped near the targets (the velocity loop's lag carries it a little)
    assert dist_free.min() > 5.0  # kept flying east, away from the targets
    np.testing.assert_array_equal(held.starts_m, free.starts_m)


def test_the_surrogate_evaluation_flies_through_the_flight_shields() -> None:
    """Flying east forever: with the shields (the default) the drones stop inside the geofence, and every
    period the fence shield cut a command counts as an intervention; without them they leave."""
    from swarmctl.learn.evaluate import evaluate_rollouts, rollout_surrogate
    from swarmctl.mission import mission_from_dict

    m = mission_from_dict({"name": "f", "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, 3.0]}],
                           "formation": {"targets_m": [[0.0, -5.0], [5.0, 3.0]]},
                           "training": {"max_steps_per_episode": 80}})

    def east(obs, pos, vel, targets):  # noqa: ARG001
        out = np.zeros(pos.shape)
        out[..., 0] = 1.0
        return out

    fenced = rollout_surrogate(m, east, 2, starts="fixed", hold_after_formation=False)
    free = rollout_surrogate(m, east, 2, starts="fixed", hold_after_formation=False, shield=False)
    x_max = m.geofence.x_max_m
    assert fenced.pos_m[..., 0].max() <= x_max and free.pos_m[..., 0].max() > x_max
    assert fenced.shield_interventions is not None and (fenced.shield_interventions > 10).all()
    assert free.shield_interventions is None
    rep = evaluate_rollouts(m, fenced).summary()
    assert rep["shield_interventions_per_episode"] == float(fenced.shield_interventions.mean())


def test_a_policy_that_turns_nan_mid_episode_is_a_plain_error_not_a_metric() -> None:
    from swarmctl.errors import CheckpointError
    from swarmctl.learn.evaluate import rollout_surrogate
    from swarmctl.mission import mission_from_dict
    from swarmctl.pipeline.policy import greedy_controller

    m = mission_from_dict({"name": "n", "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, 3.0]}],
                           "formation": {"targets_m": [[0.0, -5.0], [5.0, 3.0]]}})
    greedy = greedy_controller(m)
    calls = {"n": 0}

    def nan_at_step_4(obs, pos, vel, targets):
        calls["n"] += 1
        out = greedy(obs, pos, vel, targets)
        if calls["n"] == 5:
            out = out.copy()
            out[0, 1, 0] = np.nan
        return out

    with pytest.raises(CheckpointError, match="non-finite action for uav_1 at step 4 of episode 0"):
        rollout_surrogate(m, nan_at_step_4, 2, starts="fixed", seed=0)


def test_the_rollout_feeds_a_last_command_policy_what_was_sent():
    """observation_last_command: every step's observation carries the commands sent the step before (zeros
    first), after the flight's clamp and shields, normalized as actions."""
    from swarmctl_testing.missions import tiny_mission

    from swarmctl.envs.surrogate import SurrogateWorld
    from swarmctl.learn.evaluate import rollout
    from swarmctl.safety.rules import SafetyParams
    from swarmctl.safety.shielded import ShieldedWorld
    from swarmctl.sim.dynamics import DynamicsParams

    m = tiny_mission(observation_last_command=True)
    world = ShieldedWorld(SurrogateWorld(DynamicsParams.as_flown(m), 2, 3), SafetyParams.from_mission(m))
    vmax = m.dynamics.max_speed_m_s
    checked = {"steps": 0, "changed": 0}
    asked = np.zeros((2, 3, 2))
    asked[:, 0], asked[:, 1] = (0.0, -1.0), (0.0, 1.0)  # uav_0 and uav_1 head-on: the shield must act

    def at_each_other(obs, pos, vel, targets):  # noqa: ARG001
        fed = obs[:, 0, 12:].reshape(2, 3, 2)  # the joint layout: every agent sees every command
        want = world.last_command_m_s / vmax if checked["steps"] else np.zeros((2, 3, 2))
        np.testing.assert_allclose(fed, want, atol=1e-12)
        checked["steps"] += 1
        checked["changed"] += int(checked["steps"] > 1 and not np.allclose(fed, asked))
        return asked

    starts = np.broadcast_to(np.asarray(m.starts_m), (2, 3, 2)).copy()
    rollout(m, world, at_each_other, starts, 12, hold_after_formation=False)
    assert checked["steps"] == 12
    assert world.total_interventions > 0 and checked["changed"] > 0  # what the shield sent, not what was asked
