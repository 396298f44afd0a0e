"""Pure parts of the swarm: where endpoints come from."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from swarmctl.errors import MissionError, VehicleError
from swarmctl.mission import load_mission
from swarmctl.vehicles.swarm import endpoints

REPO = Path(__file__).resolve().parents[2]


def test_endpoints_from_mission_urls_when_no_fleet(tmp_path):
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    for i, d in enumerate(raw["drones"]):
        d["connect"] = f"udpin://0.0.0.0:{14541 + i}"
    p = tmp_path / "real.yaml"
    p.write_text(yaml.safe_dump(raw))
    eps = endpoints(load_mission(p), tmp_path / "no-fleet")
    assert [e.url for e in eps.drones] == ["udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542", "udpin://0.0.0.0:14543"]
    assert eps.speedup == 1.0 and eps.source == "mission drones[i].connect"


def test_endpoints_without_fleet_or_urls_is_the_no_swarm_vehicle_error(tmp_path):
    # exit 3, as sitl-status for the same mistake (#15 problem 2; it was a MissionError, exit 2)
    with pytest.raises(VehicleError, match=r"no SITL swarm is running in .* and drones\[0\]\.connect is not set"):
        endpoints(load_mission(REPO / "missions" / "triangle.yaml"), tmp_path)


def test_endpoints_with_only_some_urls_is_a_mission_error(tmp_path):
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["drones"][0]["connect"] = "udpin://0.0.0.0:14541"
    p = tmp_path / "partial.yaml"
    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(MissionError, match=r"drones\[1\]\.connect is not set .* though other drones have one"):
        endpoints(load_mission(p), tmp_path / "no-fleet")
