"""Preflight for an onboard agent (``require_gcs_failsafe``): a swarm of one link, drone ``i`` of the mission, whose
GCS failsafe must be on; ``fly`` (the default) only warns. Links are fakes answering the parameter reads."""

from __future__ import annotations

import numpy as np
import pytest
from swarmctl_testing.agents import REPO

from swarmctl.fly.runtime import preflight
from swarmctl.geo import GeoPoint, mission_to_vehicle_ned
from swarmctl.mission import load_mission
from swarmctl.vehicles.link import TelemetrySnapshot, VehicleClock
from swarmctl.vehicles.swarm import Swarm

MISSION = load_mission(REPO / "missions" / "triangle.yaml")
GOOD = {"MAV_SYSID": 2.0, "MAV_GCS_SYSID": 245.0, "GUID_TIMEOUT": 1.0, "FENCE_ENABLE": 1.0, "FS_GCS_ENABLE": 5.0,
        "FS_GCS_TIMEOUT": 5.0}


class FakeLink:
    """Drone ``drone_id`` on the ground at its mission start, answering ``params``."""

    def __init__(self, drone_id: int, params: dict[str, float]) -> None:
        self.drone_id = drone_id
        self.url = "udpin://127.0.0.1:1"
        self.params = params
        o = MISSION.origin
        self.origin = GeoPoint(o.lat_deg, o.lon_deg, o.alt_m)
        start = np.array([*MISSION.starts_m[drone_id], 0.0])
        self.ned = tuple(float(x) for x in mission_to_vehicle_ned(start, MISSION.origin, self.origin))

    def snapshot(self) -> TelemetrySnapshot:
        return TelemetrySnapshot(self.drone_id, stamp_s=0.0, pos_ned_m=self.ned, connected=True, gps_fix="FIX_3D",
                                 num_satellites=12, battery_percent=0.9, health={"armable": True}, origin=self.origin)

    async def get_param(self, name: str) -> float | None:
        return self.params.get(name)

    async def heartbeat_sysid(self) -> int:
        return self.drone_id + 1


async def _rows(params: dict[str, float | None], **kw) -> dict[str, tuple[str, str]]:
    link = FakeLink(1, {k: v for k, v in params.items() if v is not None})
    pre = await preflight(Swarm(MISSION, [link], VehicleClock()), **kw)
    assert all(r.drone == "uav_1" for r in pre.rows)  # the mission's index, not the link's position
    return {r.check: (r.value, r.status) for r in pre.rows}


async def test_an_agents_drone_passes_with_the_failsafe_on():
    rows = await _rows(GOOD, require_gcs_failsafe=True)
    assert rows["distance to start"][1] == "ok" and rows["sysid (heartbeat)"] == ("2", "ok")
    assert rows["FS_GCS_ENABLE"] == ("5", "ok") and rows["FS_GCS_TIMEOUT"] == ("5 s", "ok")


@pytest.mark.parametrize("value", [0.0, None])
async def test_an_agent_fails_with_the_failsafe_off_or_missing_where_fly_warns(value):
    agent = await _rows({**GOOD, "FS_GCS_ENABLE": value}, require_gcs_failsafe=True)
    ground = await _rows({**GOOD, "FS_GCS_ENABLE": value})
    assert agent["FS_GCS_ENABLE"][1] == "fail" and ground["FS_GCS_ENABLE"][1] == "warn"
    assert "FS_GCS_TIMEOUT" not in ground  # fly reads what it always read


async def test_a_failsafe_listening_to_another_gcs_fails():
    rows = await _rows({**GOOD, "MAV_GCS_SYSID": 255.0}, require_gcs_failsafe=True)
    assert rows["FS_GCS_ENABLE"][1] == "fail" and "245" in rows["FS_GCS_ENABLE"][0]
