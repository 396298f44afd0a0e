"""``swarmctl fly`` against three real arducopter SITL processes: run with
``SWARMCTL_SITL_BINARY=/path/to/arducopter pytest -m sitl tests/fly/test_fly_sitl.py``.

Skipped, with that reason, when SWARMCTL_SITL_BINARY is not set. The binary needs ArduPilot's copter defaults
(copter.parm beside it or in its source tree; see docs/sitl-binaries.md) to pass the pre-arm checks.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from swarmctl_testing import flying

from swarmctl.telemetry.flightlog import read_flightlog

REPO = Path(__file__).resolve().parents[2]
POLICY = Path(__file__).parent / "data" / "triangle_policy.npz"

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.skipif(not os.environ.get("SWARMCTL_SITL_BINARY"), reason="SWARMCTL_SITL_BINARY is not set"),
]


async def start_real_fleet(tmp_path: Path):  # (Mission, Path, SitlFleet)
    """The runtime tests fly a fixed first-wave policy file and greedy: the formation counts at the first step
    inside (the paper's rule), as in tests/fly/conftest.py."""
    # the fixed policy file has the paper's layout: the triangle without the last commands
    return await flying.start_real_fleet(tmp_path, 5.0, success_hold_s=0.0, observation_last_command=False)


def fly(mission_path: Path, run_dir: Path, log: Path, *args: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--yes", "--run-dir", str(run_dir),
         "--log", str(log), *args],
        capture_output=True, text=True, timeout=400, cwd=REPO,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


async def test_fly_triangle_on_real_arducopter_sitl(tmp_path: Path) -> None:
    mission, mission_path, fleet = await start_real_fleet(tmp_path)
    try:
        log = tmp_path / "flight.jsonl"
        summary = fly(mission_path, fleet.run_dir, log, "--policy", str(POLICY), "--hold-s", "6")
        assert summary["outcome"] == "formed" and summary["landed"]
        rec = read_flightlog(log)
        assert rec.min_separation_m.min() >= mission.safety.min_separation_m
    finally:
        await fleet.close()


async def test_fly_a_formation_sequence_on_real_arducopter_sitl(tmp_path: Path) -> None:
    """missions/sequence3.yaml (triangle -> line -> V) with one ``fly`` on three real copters: every formation
    reached, each change logged, no pair below the minimum separation."""
    import numpy as np

    mission, mission_path, fleet = await flying.start_real_fleet(tmp_path, 5.0, mission="sequence3")
    try:
        log = tmp_path / "flight.jsonl"
        summary = fly(mission_path, fleet.run_dir, log, "--policy", "greedy", "--hold-s", "2", "--max-steps", "400")
        assert summary["outcome"] == "formed" and summary["landed"]
        rec = read_flightlog(log)
        assert [e["formation"] for e in rec.events if e["kind"] == "formation"] == [1, 2]
        assert [e["formation"] for e in rec.events if e["kind"] == "formation reached"] == [0, 1]
        assert set(rec.formation.tolist()) == {0, 1, 2}
        assert np.nanmin(rec.min_separation_m) >= mission.safety.min_separation_m
    finally:
        await fleet.close()


async def test_two_flights_in_a_row_on_real_arducopter_sitl(tmp_path: Path) -> None:
    """The second flight arms from the LAND the first ended in (mavsdk 4.1's bare ``arm()`` went through BRAKE
    there and ArduCopter 4.7.0-dev refused)."""
    _, mission_path, fleet = await start_real_fleet(tmp_path)
    try:
        # The second flight starts where the first landed (the formation), metres from the starts.
        for n, extra in ((1, []), (2, ["--start-tolerance-m", "30"])):
            summary = fly(mission_path, fleet.run_dir, tmp_path / f"flight{n}.jsonl", "--policy", "greedy",
                          "--hold-s", "2", *extra)
            assert summary["outcome"] == "formed" and summary["landed"], (n, summary)
    finally:
        await fleet.close()


async def test_fine_tune_on_real_arducopter_sitl(tmp_path: Path) -> None:
    """``train --backend sitl --init C`` on real ArduCopter: live episodes feed updates, and every copter lands."""
    import csv

    _, mission_path, fleet = await start_real_fleet(tmp_path)
    try:
        base, out = tmp_path / "base", tmp_path / "ft"
        quick = subprocess.run([sys.executable, "-m", "swarmctl", "train", str(mission_path), "--out", str(base),
                                "--episodes", "20", "--eval-episodes", "0"],
                               capture_output=True, text=True, timeout=300, cwd=REPO)
        assert quick.returncode == 0, quick.stderr[-3000:]
        proc = subprocess.run([sys.executable, "-m", "swarmctl", "train", str(mission_path), "--backend", "sitl",
                               "--init", str(base), "--run-dir", str(fleet.run_dir), "--out", str(out),
                               "--episodes", "4", "--warmup-episodes", "1", "--eval-episodes", "0"],
                              capture_output=True, text=True, timeout=500, cwd=REPO)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        assert "landed: [True, True, True]" in " ".join(proc.stdout.split())
        with open(out / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 4 and int(rows[-1]["updates"]) > 0
    finally:
        await fleet.close()
