"""``evaluate_live`` on a surrogate-copter fleet gives the same verdict as the surrogate evaluation: a policy that
steers uav_0 and uav_1 head-on is stopped by the live safety monitor, and the stall is a deadlock and a NO-GO
reason there too (issue #15, problem 1: what fly does is what eval shows)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.mission import load_mission
from swarmctl.pipeline.evaluate import EvalOptions, evaluate_live
from swarmctl.pipeline.policy import ResolvedPolicy
from swarmctl.safety.deadlock import DEADLOCK_S
from swarmctl.vehicles.swarm import endpoints

from .conftest import write_mission


@pytest.fixture
def mission_path(tmp_path):
    """The test mission with the deadlock breaker off: with it on (the shipped triangle), the breaker turns the
    pair round each other, the policy pushes both on into the geofence, and that stall lasts close to
    ``DEADLOCK_S``, so whether it counted as a deadlock came down to the machine's load (CI failed on it once,
    2026-12-25)."""
    return write_mission(tmp_path, deadlock_breaker="off")


def test_a_live_head_on_pair_is_a_deadlock_and_no_go(fleet, mission_path):
    m = load_mission(mission_path)
    assert m.safety.deadlock_breaker == "off"

    def head_on(obs, pos, vel, targets):  # noqa: ARG001  uav_0 (0, 0) south, uav_1 (0, -3) north, uav_2 stays
        a = np.zeros(pos.shape)
        a[:, 0, 1] = -1.0
        a[:, 1, 1] = 1.0
        return a

    steps = int(np.ceil(2.0 * DEADLOCK_S / m.control_period_s))  # the stall starts some 3 s in
    ev = evaluate_live(m, ResolvedPolicy("zero", "head-on", head_on, m),
                       EvalOptions(episodes=1, starts="fixed", steps=steps), endpoints(m, fleet.run_dir))
    s = ev.summary()
    assert s["landed"] == [True, True, True]
    assert ev.verdict is not None and not ev.verdict.go and ev.verdict.safety
    assert s["deadlocks"] == 1 and s["longest_stall_s"] >= DEADLOCK_S, s
    dead = next(r for r in ev.verdict.reasons if r.startswith("deadlocks:"))
    assert "the separation shield held uav_0 and uav_1 for" in dead, ev.verdict.reasons
    assert s["verdict"] == "NO-GO" and s["safety_monitor"] is True
