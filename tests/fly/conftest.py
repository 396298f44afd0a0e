"""Fixtures for flight tests: a surrogate-copter fleet started through the SITL launcher (``SitlFleet``),
and a test mission with timeouts sized for a shared, busy 2-core machine at SITL speedup."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from swarmctl_testing import flying

from swarmctl.mission import load_mission

REPO = Path(__file__).resolve().parents[2]
SPEEDUP = 8.0
"""Vehicle time runs this much faster than wall time in the flight tests."""


def write_mission(tmp_path: Path, name: str = "fly-test", success_hold_s: float = 0.0, **safety) -> Path:
    """The triangle mission with test-sized safety timeouts (vehicle seconds) and any overrides. The formation
    counts as reached at the first step inside (``success_hold_s`` 0, the paper's rule) unless asked: the
    runtime tests fly a fixed policy file and greedy, and test the hold rule on its own
    (test_fly_e2e.py)."""
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = name
    raw["observation_last_command"] = False  # the paper's layout, which tests/fly/data/triangle_policy.npz has
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0, **safety}
    raw["training"] = {**raw.get("training", {}), "success_hold_s": success_hold_s}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    load_mission(path)  # fail here, not in the flight, if the override is invalid
    return path


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    return write_mission(tmp_path)


@pytest.fixture
async def fleet(tmp_path: Path, mission_path: Path):
    """A running 3-drone surrogate fleet for ``mission_path``; stopped (by PID) and checked gone afterwards."""
    f = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl", SPEEDUP)
    try:
        yield f
    finally:
        await flying.close_fleet_checked(f)
