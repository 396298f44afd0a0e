"""``safety.avoidance: orca`` in flight: on a surrogate-copter fleet uav_0 and uav_1 swap places head-on under a policy
that flies every drone straight at its target and knows nothing of the others, with the deadlock breaker off.
Without avoidance that is a deadlock (tests/fly/test_fly_breaker.py); with it the monitor's ORCA stage turns both
aside before the separation shield has to hold them, and the formation is reached (exit 0), never closer than the
shield allows. Flown in-process through ``fly``, the same monitor (``swarmctl.safety.rules.evaluate``) as always."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from swarmctl_testing import flying

from swarmctl.fly.runtime import FlyOptions, LoadedPolicy, fly
from swarmctl.mission import load_mission
from swarmctl.safety.deadlock import DEADLOCK_S
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog
from swarmctl.vehicles.swarm import endpoints, open_swarm

from .conftest import SPEEDUP, write_mission

SWAP_TARGETS_M = [[0.0, -3.5], [0.0, 0.5], [0.0, 3.0]]
"""uav_0 (starts at (0, 0)) goes to just past uav_1's start (0, -3), and uav_1 to just past uav_0's; uav_2 stays."""


def _straight(pos, vel):  # noqa: ARG001
    """Every drone straight at its target, at full speed until the last metre, blind to the others."""
    to = np.asarray(SWAP_TARGETS_M) - np.nan_to_num(pos)
    return to / np.maximum(1.0, np.linalg.norm(to, axis=-1))[:, None]


@pytest.mark.slow
async def test_a_head_on_swap_forms_with_orca_avoidance_and_no_breaker(tmp_path):
    path = write_mission(tmp_path, name="swap-orca", deadlock_breaker="off", avoidance="orca")
    raw = yaml.safe_load(path.read_text())
    raw["formation"] = {"targets_m": SWAP_TARGETS_M, "assignment": "fixed"}
    path.write_text(yaml.safe_dump(raw))
    m = load_mission(path)
    assert (m.safety.avoidance, m.safety.deadlock_breaker) == ("orca", "off")
    steps = int(np.ceil(1.6 * DEADLOCK_S / m.control_period_s))
    log_path = tmp_path / "flight.jsonl"
    fleet = await flying.start_surrogate_fleet(path, tmp_path / "sitl", SPEEDUP)
    try:
        async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
            result = await fly(swarm, LoadedPolicy(_straight, "straight", classical=True),
                               FlyOptions(hold_s=0.0, max_steps=steps), FlightLog(log_path))
    finally:
        await flying.close_fleet_checked(fleet)
    s = result.summary()
    assert result.outcome == "formed" and result.exit_code == 0, (s, result.error)
    assert result.formation_reached and result.summary()["deadlock"] is None
    assert result.landed
    rec = read_flightlog(log_path)
    sep01 = np.linalg.norm(rec.pos_m[:, 0] - rec.pos_m[:, 1], axis=-1)
    assert sep01.min() >= 0.95 * m.safety.min_separation_m, sep01.min()
    # They went round each other: uav_0 left the y axis on the way.
    assert np.abs(rec.pos_m[:, 0, 0]).max() > 0.3
