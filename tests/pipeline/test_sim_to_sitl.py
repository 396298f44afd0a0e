"""The sim-to-SITL flow on a real ArduCopter: ``benchmarks/sim_to_sitl.py`` and ``sitl-identify`` against three
real SITL copters. Run with ``SWARMCTL_SITL_BINARY=/path/to/arducopter pytest -m sitl tests/pipeline/test_sim_to_sitl.py``;
skipped, with that reason, when the variable is not set."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from swarmctl_testing import flying

REPO = Path(__file__).resolve().parents[2]

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.skipif(not os.environ.get("SWARMCTL_SITL_BINARY"), reason="SWARMCTL_SITL_BINARY is not set"),
]


async def test_the_benchmark_flow_and_the_fit_on_real_arducopter(tmp_path: Path) -> None:
    import asyncio

    mission, mission_path, fleet = await flying.start_real_fleet(tmp_path, 4.0)
    try:
        identify = await asyncio.to_thread(subprocess.run, [
            sys.executable, "-m", "swarmctl", "sitl-identify", str(mission_path), "--run-dir", str(fleet.run_dir),
            "--yes", "--step-s", "2.4"], capture_output=True, text=True, timeout=400, cwd=REPO)
        assert identify.returncode == 0, identify.stdout[-3000:] + identify.stderr[-3000:]
        block = yaml.safe_load(identify.stdout[identify.stdout.rindex("dynamics:\n"):])["dynamics"]
        # ArduCopter's defaults: WPNAV_ACCEL 2.5 m/s^2, accel / PSC_JERK_XY 0.5 s; some delay.
        assert block["model"] == "guided"
        assert 2.0 < block["max_accel_m_s2"] < 3.2 and 0.3 < block["time_constant_s"] < 0.7, block
        assert 0.05 < block["delay_s"] < 0.45, block
        m = re.search(r"RMS velocity error (\d+\.\d+) -> (\d+\.\d+) m/s", identify.stdout)
        assert m and float(m.group(2)) < 0.1, identify.stdout[-2000:]

        bench = await asyncio.to_thread(subprocess.run, [
            sys.executable, str(REPO / "benchmarks" / "sim_to_sitl.py"), str(mission_path), "--policy", "greedy",
            "--policies", "greedy", "--run-dir", str(fleet.run_dir), "--episodes", "2", "--out",
            str(tmp_path / "out")], capture_output=True, text=True, timeout=400, cwd=REPO)
        assert bench.returncode == 0, bench.stdout[-3000:] + bench.stderr[-3000:]
        lines = [json.loads(x) for x in bench.stdout.strip().splitlines()]
        assert [(x["policy"], x["backend"]) for x in lines] == [("greedy", "surrogate"), ("greedy", "sitl")]
        sitl = lines[1]
        for key in ("success_rate", "time_to_formation_s", "overshoot_m", "in_formation_at_end",
                    "shield_interventions_per_episode", "sim_gap_rms_m"):
            assert sitl[key] is not None, key
        assert sitl["episodes"] == 2 and sitl["success_rate"] == 1.0 and sitl["collisions"] == 0
        assert sitl["sim_gap_rms_m"] < 0.5  # greedy's surrogate and SITL trajectories agree (0.13 m measured)
        assert (tmp_path / "out" / "greedy-sim-vs-sitl.png").is_file()
    finally:
        await flying.close_fleet_checked(fleet)
