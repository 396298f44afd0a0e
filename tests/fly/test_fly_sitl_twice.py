"""Two ``swarmctl fly`` runs in a row on three real arducopter SITL processes: the second arms from the LAND
the first ended in (mavsdk 4.1's bare ``arm()`` went through BRAKE there and ArduCopter 4.7.0-dev refused).
Run with ``SWARMCTL_SITL_BINARY=/path/to/arducopter pytest -m sitl tests/fly/test_fly_sitl_twice.py``."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

from swarmctl.errors import VehicleError
from swarmctl.mission import load_mission

REPO = Path(__file__).resolve().parents[2]

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.skipif(not os.environ.get("SWARMCTL_SITL_BINARY"), reason="SWARMCTL_SITL_BINARY is not set"),
]


async def test_two_flights_in_a_row_on_real_arducopter_sitl(tmp_path: Path) -> None:
    import yaml

    from swarmctl.sitl.launcher import SitlFleet

    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["safety"] = {"telemetry_timeout_s": 3.0, "hold_grace_s": 3.0}
    mission_path = tmp_path / "triangle-sitl.yaml"
    mission_path.write_text(yaml.safe_dump(raw))
    mission = load_mission(mission_path)
    fleet = None
    for _ in range(6):
        base = random.randrange(20000, 40000, 10)
        fleet = SitlFleet(mission, run_dir=tmp_path / "sitl", surrogate=False, speedup=5.0, timeout_s=240,
                          mission_path=mission_path, flight_base_port=base, status_base_port=base + 5,
                          instance_base=random.randrange(10, 60))
        try:
            await fleet.__aenter__()
            break
        except VehicleError as err:
            if "ports in use" not in str(err):
                raise
    assert fleet is not None and fleet.state is not None
    try:
        # The second flight starts where the first landed (the formation), metres from the starts.
        for n, extra in ((1, []), (2, ["--start-tolerance-m", "30"])):
            log = tmp_path / f"flight{n}.jsonl"
            proc = subprocess.run(
                [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--policy", "greedy", "--yes",
                 "--hold-s", "2", "--run-dir", str(fleet.run_dir), "--log", str(log), *extra],
                capture_output=True, text=True, timeout=400, cwd=REPO,
            )
            assert proc.returncode == 0, f"flight {n}: " + proc.stdout[-3000:] + proc.stderr[-3000:]
            summary = json.loads(proc.stdout.strip().splitlines()[-1])
            assert summary["outcome"] == "formed" and summary["landed"], (n, summary)
    finally:
        await fleet.close()
