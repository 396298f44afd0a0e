"""``safety.deadlock_breaker`` in flight (issue #12/#10 follow-up): on a surrogate-copter fleet, uav_0 and uav_1 swap
places head-on under a policy that flies every drone straight at its target and knows nothing of the others.
Without the breaker the separation shield holds them about 1 m apart until the steps run out (a deadlock, exit 1);
with it they turn right round each other, pass, and the formation is reached (exit 0), never closer than the
shield allows. Flown in-process through ``fly``, the same monitor (``swarmctl.safety.rules.evaluate``) as always."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from swarmctl_testing import flying

from swarmctl.fly.runtime import FlightResult, FlyOptions, LoadedPolicy, fly
from swarmctl.mission import load_mission
from swarmctl.safety.deadlock import DEADLOCK_S
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog
from swarmctl.vehicles.swarm import endpoints, open_swarm

from .conftest import SPEEDUP, write_mission

SWAP_TARGETS_M = [[0.0, -3.5], [0.0, 0.5], [0.0, 3.0]]
"""uav_0 (starts at (0, 0)) goes to just past uav_1's start (0, -3), and uav_1 to just past uav_0's: a head-on
swap on the y axis. uav_2 stays at its start (0, 3)."""


def swap_mission(tmp_path: Path, breaker: str, **safety: str) -> Path:
    """The head-on swap mission with ``safety.deadlock_breaker: breaker`` and any other safety overrides."""
    path = write_mission(tmp_path, name=f"swap-{breaker}", deadlock_breaker=breaker, **safety)
    raw = yaml.safe_load(path.read_text())
    raw["formation"] = {"targets_m": SWAP_TARGETS_M, "assignment": "fixed"}
    path.write_text(yaml.safe_dump(raw))
    load_mission(path)
    return path


def straight(pos, vel):  # noqa: ARG001
    """Every drone straight at its target, at full speed until the last metre, blind to the others."""
    to = np.asarray(SWAP_TARGETS_M) - np.nan_to_num(pos)
    return to / np.maximum(1.0, np.linalg.norm(to, axis=-1))[:, None]


async def fly_swap(mission_path: Path, tmp_path: Path) -> tuple[FlightResult, Path]:
    """``fly`` the swap with ``straight`` on a surrogate-copter fleet for 1.6 deadlock times; the result and log."""
    m = load_mission(mission_path)
    steps = int(np.ceil(1.6 * DEADLOCK_S / m.control_period_s))
    log_path = tmp_path / "flight.jsonl"
    fleet = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl", SPEEDUP)
    try:
        async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
            result = await fly(swarm, LoadedPolicy(straight, "straight", classical=True),
                               FlyOptions(hold_s=0.0, max_steps=steps), FlightLog(log_path))
    finally:
        await flying.close_fleet_checked(fleet)
    return result, log_path


@pytest.mark.slow
@pytest.mark.parametrize("breaker", ["off", "right_hand"])
async def test_a_head_on_swap_deadlocks_without_the_breaker_and_forms_with_it(tmp_path, breaker):
    mission_path = swap_mission(tmp_path, breaker)
    m = load_mission(mission_path)
    result, log_path = await fly_swap(mission_path, tmp_path)
    rec = read_flightlog(log_path)
    sep01 = np.linalg.norm(rec.pos_m[:, 0] - rec.pos_m[:, 1], axis=-1)
    # The shield held them apart either way (on a loaded machine the live loop lets them drift a few tens of
    # micrometres inside it; see test_fly_deadlock.py).
    assert sep01.min() >= 0.95 * m.safety.min_separation_m, sep01.min()
    assert result.landed
    lines = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
    trips = [t for x in lines if x.get("type") == "step" for t in ((x.get("verdict") or {}).get("trips") or [])]
    broke = [t for t in trips if t["monitor"] == "deadlock breaker"]
    if breaker == "off":
        assert result.outcome == "failed" and result.exit_code == 1, result.summary()
        held = result.summary()["deadlock"]
        assert held.startswith("the separation shield held") and "uav_0" in held and "uav_1" in held, held
        assert not broke
        assert "safety.deadlock_breaker: right_hand" in result.error.hint, result.error.hint
    else:
        assert result.outcome == "formed" and result.exit_code == 0, result.summary()
        assert result.formation_reached and result.summary()["deadlock"] is None
        assert broke and {t["drones"][0] for t in broke} <= {0, 1}, broke
        assert result.shield_interventions > 0
        # They passed left side to left side: uav_0 (flying south) went round on its right, the west.
        passing = np.argmin(np.abs(rec.pos_m[:, 0, 1] - rec.pos_m[:, 1, 1]))
        assert rec.pos_m[passing, 0, 0] < rec.pos_m[passing, 1, 0]
