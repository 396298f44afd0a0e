"""Two flights in a row on one fleet. After ``fly`` ends, the copters sit disarmed in LAND (or RTL), modes
ArduCopter will not arm in, and mavsdk 4.1's ``action.arm()`` would switch them to its "hold" (ArduCopter
BRAKE, not armable either): the next flight failed with "arm failed: FAILED" until ``MavsdkLink.arm`` switched
to GUIDED first. (RTL and BRAKE are covered, faster, in tests/vehicles/test_arm_modes.py.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from swarmctl.telemetry.flightlog import read_flightlog

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONFAULTHANDLER": "1"}


def fly(mission_path: Path, run_dir: Path, log: Path, *extra: str) -> dict:
    argv = [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--run-dir", str(run_dir), "--yes",
            "--log", str(log), "--policy", "greedy", "--hold-s", "1", *extra]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 0, f"{log.stem}: exit {proc.returncode}: {proc.stderr[-3000:]}"
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["outcome"] == "formed", (log.stem, summary)
    assert summary["landed_per_drone"] == [True, True, True], (log.stem, summary)
    kinds = [e["kind"] for e in read_flightlog(log).events]
    assert kinds.index("takeoff") < kinds.index("formed"), (log.stem, kinds)
    return summary


def test_two_flights_in_a_row_on_one_fleet(fleet, mission_path, tmp_path):
    # 1: armed from boot (STABILIZE); ends with LAND at the formation, so the copters sit disarmed in LAND.
    first = fly(mission_path, fleet.run_dir, tmp_path / "flight1.jsonl")
    # 2: armed from LAND (the bug: "arm failed: FAILED" via BRAKE). The drones are metres from their starts now,
    #    so the preflight's start tolerance is widened; the flight flies them back to the starts first.
    second = fly(mission_path, fleet.run_dir, tmp_path / "flight2.jsonl", "--start-tolerance-m", "30")
    assert first["final_rms_error_m"] < 1.0 and second["final_rms_error_m"] < 1.0  # triangle.yaml: final 1 m
