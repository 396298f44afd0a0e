"""The runtime in-process against a surrogate fleet, with policies of the test's own: one that steers two
drones at each other (the separation shield must stop them), and one that hangs the event loop (the
watchdog thread must zero the setpoints and land)."""

from __future__ import annotations

import time

import numpy as np

from swarmctl.errors import FlightAborted
from swarmctl.fly.runtime import FlyOptions, LoadedPolicy, fly
from swarmctl.mission import load_mission
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog
from swarmctl.vehicles.swarm import endpoints, open_swarm


async def test_shield_stops_drones_steered_at_each_other(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    # uav_0 starts at (0, 0) and uav_1 at (0, -3): push them straight at each other at full speed.
    def collide(pos, vel):  # noqa: ARG001
        a = np.zeros((3, 2))
        a[0] = (0.0, -1.0)
        a[1] = (0.0, 1.0)
        return a

    log_path = tmp_path / "collide.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(collide, "collide"), FlyOptions(hold_s=0.0, max_steps=25),
                           FlightLog(log_path))
    rec = read_flightlog(log_path)
    sep01 = np.linalg.norm(rec.pos_m[:, 0] - rec.pos_m[:, 1], axis=-1)
    assert sep01[0] > 2.5  # they started apart
    assert sep01.min() >= m.safety.min_separation_m, sep01.min()
    assert sep01.min() < 2.0  # they did close in: stopped by the shield, not by never moving
    assert result.shield_interventions > 0
    steps = [ln for ln in log_path.read_text().splitlines() if '"type": "step"' in ln]
    assert any('"monitor": "separation"' in ln and '"drones": [0, 1]' in ln for ln in steps)
    assert result.outcome == "failed" and not result.formation_reached  # the policy never formed anything
    assert result.landed


async def test_watchdog_zeroes_setpoints_when_the_loop_hangs(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    calls = {"n": 0}

    def hang_on_step_5(pos, vel):  # noqa: ARG001
        calls["n"] += 1
        if calls["n"] == 5:
            time.sleep(3.0)  # blocks the event loop itself: only the watchdog thread can act
        a = np.zeros((3, 2))
        a[:, 0] = 0.5  # everyone east at 1 m/s
        return a

    log_path = tmp_path / "hang.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(hang_on_step_5, "hang"), FlyOptions(hold_s=0.0, max_steps=40),
                           FlightLog(log_path))
        speedup = swarm.clock.speedup
    assert isinstance(result.error, FlightAborted) and result.exit_code == 4
    assert "watchdog" in str(result.error)
    rec = read_flightlog(log_path)
    trips = [e for e in rec.events if e["kind"] == "trip" and e["message"].startswith("watchdog")]
    assert trips and "setpoints zeroed" in trips[0]["message"]
    # Without the watchdog the drones would have flown 1 m/s for the whole hang (3 s wall = 3 * speedup s).
    before, after = rec.pos_m[3], rec.pos_m[-1]
    moved = np.abs(after[:, 0] - before[:, 0]).max()
    assert moved < 0.5 * 1.0 * 3.0 * speedup, moved
    assert result.landed
