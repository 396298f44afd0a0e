"""Fixtures for flight tests: a surrogate-copter fleet started through the SITL launcher (``SitlFleet``),
and a test mission with timeouts sized for a shared, busy 2-core machine at SITL speedup."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import yaml

from swarmctl.mission import load_mission

REPO = Path(__file__).resolve().parents[2]
SPEEDUP = 8.0
"""Vehicle time runs this much faster than wall time in the flight tests."""


def write_mission(tmp_path: Path, name: str = "fly-test", **safety) -> Path:
    """The triangle mission with test-sized safety timeouts (vehicle seconds) and any overrides."""
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = name
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0, **safety}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    load_mission(path)  # fail here, not in the flight, if the override is invalid
    return path


async def start_fleet(mission_path: Path, run_dir: Path, speedup: float = SPEEDUP):  # noqa: ANN201
    """Start a surrogate fleet on free ports (``SitlFleet`` picks them); returns the entered SitlFleet."""
    from swarmctl.sitl.launcher import SitlFleet

    fleet = SitlFleet(load_mission(mission_path), run_dir=run_dir, surrogate=True, speedup=speedup,
                      mission_path=mission_path, flight_base_port=None, boot_delay_s=4.0, timeout_s=60.0)
    await fleet.__aenter__()
    return fleet


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    return write_mission(tmp_path)


@pytest.fixture
async def fleet(tmp_path: Path, mission_path: Path):  # noqa: ANN201
    """A running 3-drone surrogate fleet for ``mission_path``; stopped (by PID) and checked gone afterwards."""
    f = await start_fleet(mission_path, tmp_path / "sitl")
    pids = [i.pid for i in f.state.instances]
    try:
        yield f
    finally:
        for pid in pids:  # a test may have SIGSTOPped one: let it see the SIGTERM
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        await f.close()
        alive = []
        for pid in pids:
            try:
                os.kill(pid, 0)
                alive.append(pid)
            except ProcessLookupError:
                pass
        assert not alive, f"surrogate copters left running: {alive}"
