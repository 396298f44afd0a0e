"""Pure parts of the swarm: where endpoints come from."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from swarmctl.errors import MissionError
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


def test_endpoints_without_fleet_or_urls_is_a_mission_error(tmp_path):
    with pytest.raises(MissionError, match=r"no running SITL fleet in .* and drones\[0\]\.connect is not set"):
        endpoints(load_mission(REPO / "missions" / "triangle.yaml"), tmp_path)
