"""The evaluation's GO/NO-GO verdict (``swarmctl.pipeline.evaluate.judge``): each rule on hand-made
trajectories, the worst episodes the plot shows, and problem 1 of issue #15 through the library API (a policy
object that flies straight at the targets: a deadlock with the flight's safety monitor in the loop, collisions
without it)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from swarmctl_testing.head_on import DIAMOND_SWAP

from swarmctl.learn.evaluate import Rollouts, evaluate_rollouts
from swarmctl.mission import mission_from_dict
from swarmctl.pipeline.evaluate import (
    EvalOptions,
    evaluate_surrogate,
    judge,
    success_bar,
    worst_episodes,
)
from swarmctl.pipeline.policy import ResolvedPolicy

PAIR = mission_from_dict({"name": "pair", "drones": [{"start_m": [-3.0, 0.0]}, {"start_m": [3.0, 0.0]}],
                          "formation": {"targets_m": [[-3.0, 5.0], [3.0, 5.0]]},
                          "curriculum": {"stages": [{"threshold_m": 1.0, "promote_success_rate": 0.75}]}})


def _episode(gap_m: float, formed: bool = True, x_shift_m: float = 0.0) -> np.ndarray:
    """Two drones flying north side by side ``gap_m`` apart at the middle step, to the targets (or 3 m short)."""
    t = np.linspace(0.0, 1.0, 21)[:, None]
    y = t * (5.0 if formed else 2.0)
    half = np.where(np.abs(t - 0.5) < 1e-9, gap_m / 2, 3.0)
    p = np.stack([np.concatenate([-half + x_shift_m, y], -1), np.concatenate([half + x_shift_m, y], -1)], axis=1)
    return p


def _judge(*episodes: np.ndarray):
    pos = np.stack(episodes)
    ro = Rollouts(pos, np.repeat(np.asarray(PAIR.starts_m)[None], len(episodes), 0))
    rep = evaluate_rollouts(PAIR, ro)
    return rep, judge(PAIR, rep, ro, safety=True)


def test_a_clean_run_at_the_bar_is_go() -> None:
    _, v = _judge(_episode(6.0), _episode(6.0), _episode(6.0), _episode(6.0, formed=False))
    assert v.go and v.label == "GO" and v.exit_code == 0 and v.reasons == ()
    assert success_bar(PAIR) == 0.75  # 3 of 4 formed: exactly the bar is enough


def test_each_rule_gives_its_reason() -> None:
    rep, v = _judge(_episode(0.3), _episode(0.8), _episode(6.0, x_shift_m=8.0), _episode(6.0, formed=False))
    assert not v.go and v.label == "NO-GO" and v.exit_code == 1
    got = dict(r.split(":", 1) for r in v.reasons)
    assert set(got) == {"collisions", "near-misses", "geofence", "success"}, v.reasons
    assert "1 of 4 episodes had a pair within reward.s2_m = 0.5 m (closest 0.30 m, episode 0)" in got["collisions"]
    assert "1 of 4 episodes passed below safety.min_separation_m = 1 m (closest 0.80 m, episode 1)" in got["near-misses"]
    assert "episode 2" in got["geofence"]
    assert "2 of 4 episodes reached the formation (50.0 %), below the mission's bar of 75 %" in got["success"]
    # The collision, the failures (episode 2 flew 8 m east of its targets too; a tie keeps the start order),
    # then the near-miss.
    assert worst_episodes(rep, 4) == [0, 2, 3, 1]


def test_the_verdict_travels_in_the_json() -> None:
    from swarmctl.pipeline.evaluate import EvalResult

    pos = np.stack([_episode(0.3)])
    ro = Rollouts(pos, np.asarray(PAIR.starts_m)[None])
    rep = evaluate_rollouts(PAIR, ro)
    d = json.loads(json.dumps(EvalResult(rep, ro, verdict=judge(PAIR, rep, ro, safety=False)).summary()))
    assert d["verdict"] == "NO-GO" and d["safety_monitor"] is False and d["success_bar"] == 0.75
    assert d["verdict_reasons"][0].startswith("collisions: 1 of 1 episode had")


def _straight(mission):
    def controller(obs, pos, vel, targets):  # noqa: ARG001  straight at the current targets
        return np.clip(targets - pos, -1.0, 1.0)

    return ResolvedPolicy("zero", "straight", controller, mission)


def test_problem_1_through_the_library_deadlock_with_the_monitor_collisions_without() -> None:
    m = mission_from_dict(DIAMOND_SWAP, source="<diamond swap>")
    on = evaluate_surrogate(m, _straight(m), EvalOptions(episodes=4, seed=3))
    off = evaluate_surrogate(m, _straight(m), EvalOptions(episodes=4, seed=3, safety=False))
    np.testing.assert_array_equal(on.rollouts.starts_m, off.rollouts.starts_m)
    assert on.verdict is not None and off.verdict is not None
    assert not on.verdict.go and on.verdict.safety
    assert [r.split(":")[0] for r in on.verdict.reasons] == ["deadlocks", "success"]
    assert "the separation shield held uav_0 and uav_1 for" in on.verdict.reasons[0]
    s = on.summary()
    assert s["deadlocks"] == 4 and s["longest_stall_s"] >= 10.0 and s["min_separation_m"] >= 1.0 - 1e-6
    assert off.report.summary()["success_rate"] == 1.0 and not off.verdict.go and not off.verdict.safety
    assert off.verdict.reasons[0].startswith("collisions:") and off.summary()["deadlocks"] is None


def test_a_drone_pinned_to_the_fence_is_a_geofence_deadlock() -> None:
    m = mission_from_dict({"name": "f", "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, 3.0]}],
                           "formation": {"targets_m": [[12.0, 0.0], [0.0, -3.0]]},
                           "arena": {"x_min_m": -10.0, "x_max_m": 15.0, "y_min_m": -10.0, "y_max_m": 10.0},
                           "safety": {"geofence": {"x_min_m": -10.0, "x_max_m": 8.0, "y_min_m": -10.0,
                                                   "y_max_m": 10.0}}})
    ev = evaluate_surrogate(m, _straight(m), EvalOptions(episodes=2, starts="fixed"))
    assert ev.verdict is not None and not ev.verdict.go
    dead = next(r for r in ev.verdict.reasons if r.startswith("deadlocks:"))
    assert "the geofence shield held uav_0 for" in dead, ev.verdict.reasons


def test_the_plot_draws_the_worst_episodes(tmp_path) -> None:
    m = mission_from_dict(DIAMOND_SWAP, source="<diamond swap>")
    ev = evaluate_surrogate(m, _straight(m), EvalOptions(episodes=6, seed=1, safety=False))
    worst = worst_episodes(ev.report, 4)
    sep = ev.report.metrics.min_separation_m
    assert len(worst) == 4 and sep[worst[0]] == pytest.approx(sep.min())
    assert all(sep[a] <= sep[b] for a, b in zip(worst, worst[1:], strict=False))  # all collided: by separation
    png = ev.plot(m, tmp_path / "worst.png", "t")
    assert png.is_file() and png.stat().st_size > 10_000
