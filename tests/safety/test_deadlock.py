"""The deadlock rule (``swarmctl.safety.deadlock``) that eval and fly share: a run of shielded control periods
with no progress, restarted by progress, ended by an unshielded or inactive period; and the drones the
``ShieldedWorld`` reports for it."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.mission import mission_from_dict
from swarmctl.safety.deadlock import DEADLOCK_PROGRESS_M, DEADLOCK_S, StallTracker
from swarmctl.safety.rules import SafetyParams
from swarmctl.safety.shielded import ShieldedWorld
from swarmctl.sim.dynamics import DynamicsParams

A = 3


def _feed(tracker: StallTracker, shielded: list[bool], error_m: list[float], active: list[bool] | None = None,
          drone: int = 1) -> None:
    for k, (s, e) in enumerate(zip(shielded, error_m, strict=True)):
        sep = np.zeros((1, A), dtype=bool)
        sep[0, drone] = s
        tracker.update(sep, np.zeros((1, A), dtype=bool), np.asarray([e]),
                       np.asarray([True if active is None else active[k]]))


def test_a_shielded_run_without_progress_is_one_stall_and_names_the_drones() -> None:
    t = StallTracker(1, A)
    for k in range(40):  # uav_0 and uav_1 held, uav_2 by the fence in the middle of it
        sep = np.zeros((1, A), dtype=bool)
        sep[0, :2] = True
        fence = np.zeros((1, A), dtype=bool)
        fence[0, 2] = k == 20
        t.update(sep, fence, np.asarray([5.0 - 0.001 * k]), np.asarray([True]))
    s = t.longest()
    assert s.steps.tolist() == [40]
    assert s.deadlocked(0.3).tolist() == [True] and s.deadlocked(0.2).tolist() == [False]  # 12 s vs 8 s
    assert s.describe(0, 0.3) == ("the separation shield held uav_0 and uav_1 and the geofence shield held uav_2 "
                                  "for 12.0 s with no progress")


def test_progress_restarts_the_stall_and_a_free_or_inactive_period_ends_it() -> None:
    t = StallTracker(1, A)
    _feed(t, [True] * 30, [10.0 - 2 * DEADLOCK_PROGRESS_M * k for k in range(30)])  # closing in, only slowed
    assert t.longest().steps.tolist() == [1]
    t = StallTracker(1, A)
    _feed(t, [True] * 10 + [False] + [True] * 5, [3.0] * 16)
    assert t.longest().steps.tolist() == [10] and t.run_steps.tolist() == [5]
    t = StallTracker(1, A)
    _feed(t, [True] * 12, [3.0] * 12, active=[True] * 6 + [False] + [True] * 5)  # formed in between
    assert t.longest().steps.tolist() == [6]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=60))
def test_without_progress_the_longest_stall_is_the_longest_run_of_shielded_active_periods(steps) -> None:
    shielded = [s for s, _ in steps]
    active = [a for _, a in steps]
    t = StallTracker(1, A)
    _feed(t, shielded, [4.0] * len(steps), active)
    run = best = 0
    for s, a in steps:
        run = run + 1 if s and a else 0
        best = max(best, run)
    assert t.longest().steps.tolist() == [best]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=60))
def test_a_stall_never_outlasts_a_run_whose_error_keeps_falling_past_the_tolerance(errors) -> None:
    """However the error moves, a stall's start is the last step the error was above it by the tolerance; so a
    stall of n steps means the error never fell more than DEADLOCK_PROGRESS_M below its first value."""
    t = StallTracker(1, A)
    _feed(t, [True] * len(errors), errors)
    n = int(t.longest().steps[0])
    assert 1 <= n <= len(errors)
    ok = any(min(errors[i:i + n]) >= errors[i] - DEADLOCK_PROGRESS_M for i in range(len(errors) - n + 1))
    assert ok


def test_the_shielded_world_reports_only_drones_whose_command_a_shield_changed() -> None:
    m = mission_from_dict({"name": "s", "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]},
                                                  {"start_m": [0.0, 3.0]}],
                           "formation": {"targets_m": [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]}})
    w = ShieldedWorld(SurrogateWorld(DynamicsParams.as_flown(m), 1, 3), SafetyParams.from_mission(m))
    w.reset(np.ones(1, dtype=bool), np.asarray(m.starts_m)[None])
    cmd = np.zeros((1, 3, 2))
    cmd[0, 0] = (0.0, -2.0)  # uav_0 south, straight at uav_1, which is told to stay
    held = np.zeros((1, 3), dtype=bool)
    for _ in range(int(DEADLOCK_S / m.control_period_s)):
        w.step(cmd)
        held |= w.separation_now
    assert held.tolist() == [[True, False, False]]  # uav_1's zero command was never changed
    assert not w.geofence_now.any()
