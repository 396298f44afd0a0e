"""Two flights in a row on one fleet. After ``fly`` ends, the copters sit disarmed in LAND (or RTL), modes
ArduCopter will not arm in, and mavsdk 4.1's ``action.arm()`` would switch them to its "hold" (ArduCopter
BRAKE, not armable either): the next flight failed with "arm failed: FAILED" until ``MavsdkLink.arm`` switched
to GUIDED first. (RTL and BRAKE are covered, faster, in tests/vehicles/test_arm_modes.py.)

They also sit where the formation ended, metres from their starts: the next flight's preflight failed
(``uav_0 distance to start: 7.11 m (max 2)``, issue #15 problem 3) until ``fly`` flew a sitl-up swarm back to
its starts by default (``--return-to-start``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from swarmctl.sitl.current import record_current
from swarmctl.telemetry.flightlog import read_flightlog

REPO = Path(__file__).resolve().parents[2]


def run_fly(mission_path: Path, log: Path, *extra: str) -> subprocess.CompletedProcess:
    """``swarmctl fly`` without --run-dir: it finds the fleet as the current swarm (this test's state dir)."""
    argv = [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--yes", "--log", str(log), "--policy",
            "greedy", "--hold-s", "1", *extra]
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    return subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=REPO, env=env)


def fly(mission_path: Path, log: Path, *extra: str) -> tuple[dict, str]:
    proc = run_fly(mission_path, log, *extra)
    assert proc.returncode == 0, f"{log.stem}: exit {proc.returncode}: {proc.stderr[-3000:]}"
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["outcome"] == "formed", (log.stem, summary)
    assert summary["landed_per_drone"] == [True, True, True], (log.stem, summary)
    kinds = [e["kind"] for e in read_flightlog(log).events]
    assert kinds.index("takeoff") < kinds.index("transit") < kinds.index("formed"), (log.stem, kinds)
    return summary, proc.stdout


def transit_m(log: Path) -> float:
    """How far the farthest drone was from its start when the transit began (the flight log's transit event)."""
    (event,) = [e for e in read_flightlog(log).events if e["kind"] == "transit"]
    return float(event["message"].rsplit("the farthest ", 1)[1].split(" m away")[0])


def test_two_flights_in_a_row_on_one_fleet(fleet, mission_path, tmp_path):
    record_current(fleet.state, detached=True)  # as `sitl-up` does
    # 1: armed from boot (STABILIZE); ends with LAND at the formation, so the copters sit disarmed in LAND.
    first, out = fly(mission_path, tmp_path / "flight1.jsonl")
    assert f"run dir: {Path(fleet.run_dir).absolute()} (the current swarm, started by sitl-up at" in out
    assert transit_m(tmp_path / "flight1.jsonl") < 0.5  # sitl-up started them at their starts
    # Without flying back, the preflight refuses them where they landed, naming every flag that fixes it.
    refused = run_fly(mission_path, tmp_path / "refused.jsonl", "--no-return-to-start")
    assert refused.returncode == 3, refused.stderr
    assert "error: preflight failed, nothing armed: uav_" in refused.stderr and "distance to start" in refused.stderr
    hint = " ".join(refused.stderr.split())
    assert f"swarmctl fly {mission_path} --policy greedy --return-to-start`" in hint
    assert f"swarmctl fly {mission_path} --policy greedy --start-tolerance-m " in hint and "--end rtl" in hint
    assert not (tmp_path / "refused.jsonl").exists(), "nothing armed, no flight log"
    # 2: armed from LAND (the bug: "arm failed: FAILED" via BRAKE), metres from the starts: flown back first
    #    (layered transit) with no flag, and the formation forms again.
    second, out = fly(mission_path, tmp_path / "flight2.jsonl")
    assert "flies back to its start first" in out
    assert transit_m(tmp_path / "flight2.jsonl") > 2.0  # beyond --start-tolerance-m's default
    assert first["final_rms_error_m"] < 1.0 and second["final_rms_error_m"] < 1.0  # triangle.yaml: final 1 m
