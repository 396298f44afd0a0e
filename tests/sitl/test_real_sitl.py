"""The same launch as test_launcher.py against a real arducopter: run with
``SWARMCTL_SITL_BINARY=/path/to/arducopter pytest -m sitl tests/sitl/test_real_sitl.py``.

Skipped (with that reason) when SWARMCTL_SITL_BINARY is not set. ArduCopter needs its copter defaults
(``copter.parm`` beside the binary or in its source tree, see docs/sitl-binaries.md) to pass the pre-arm checks.
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from swarmctl_testing import flying

from swarmctl.mission import load_mission
from swarmctl.sitl import launcher as L

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"
SPEEDUP = 5.0

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.skipif(not os.environ.get("SWARMCTL_SITL_BINARY"), reason="SWARMCTL_SITL_BINARY is not set"),
]


async def test_three_real_arducopters_ready_at_their_starts_and_fly(tmp_path: Path) -> None:
    mission = load_mission(TRIANGLE)
    fleet = L.SitlFleet(
        mission, run_dir=tmp_path, surrogate=False, speedup=SPEEDUP, timeout_s=180, mission_path=TRIANGLE,
        flight_base_port=flying.free_base_port(), instance_base=random.randrange(10, 60),
    )
    async with fleet:
        state = L.read_state(tmp_path)
        assert not state.surrogate and state.version
        for st, start in zip(fleet.status, mission.starts_m, strict=True):
            assert st.ready
            assert abs(st.pos_m[0] - start[0]) < 0.5 and abs(st.pos_m[1] - start[1]) < 0.5
        east_m, alt_m = await asyncio.to_thread(flying.pymavlink_fly, state.instances[0].pymavlink_url, 1, 1.0)
        assert east_m > 3.0 and abs(alt_m - 3.0) < 0.5  # 1 s wall = 5 s of vehicle time at 2 m/s, after the ramp
        moved = await flying.mavsdk_fly({i.sysid: i.mavsdk_url for i in state.instances[1:]}, fly_wall_s=1.2,
                                        expect_params={"GUID_TIMEOUT": 1.0, "FS_GCS_TIMEOUT": 15.0})
        assert all(m > 2.0 for m in moved.values()), moved
        pids = [i.pid for i in state.instances]
    assert not any(L.pid_alive(p) for p in pids)


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def test_detach_status_down_as_separate_commands_on_real_arducopters(tmp_path: Path) -> None:
    # The CLI path of docs/sitl.md. A detached real swarm must outlive `sitl-up`: ArduPilot SITL exits when its
    # parent process is gone, which once killed every detached instance the moment sitl-up returned.
    exe = Path(sys.executable).parent / "swarmctl"
    cli = [str(exe)] if exe.exists() else [sys.executable, "-m", "swarmctl"]
    run = ["--run-dir", str(tmp_path / "run")]
    base, inst = flying.free_base_port(), random.randrange(10, 60)
    up = subprocess.run([*cli, "sitl-up", str(TRIANGLE), "--speedup", f"{SPEEDUP:g}", "--detach", "--timeout-s", "180",
                         "--base-port", str(base), "--instance-base", str(inst), *run],
                        capture_output=True, text=True, timeout=240)
    assert up.returncode == 0, up.stderr[-3000:]
    state = L.read_state(tmp_path / "run")
    groups = [i.pgid for i in state.instances]
    try:
        binaries = [c for i in state.instances for c in _children(i.pid)]
        assert len(binaries) == 3, "each instance runs under its parent-keeping shell"
        st = subprocess.run([*cli, "sitl-status", "--json", *run], capture_output=True, text=True, timeout=60)
        assert st.returncode == 0, st.stderr
        report = json.loads(st.stdout)
        assert report["all_ready"] is True and report["surrogate"] is False
        assert report["version"].startswith("ArduCopter V"), report["version"]
        for row, start in zip(report["instances"], mission_starts(), strict=True):
            assert row["alive"] and row["ready"] and row["mode"] == "STABILIZE" and row["armed"] is False
            assert abs(row["pos_m"][0] - start[0]) < 0.5 and abs(row["pos_m"][1] - start[1]) < 0.5, row
        down = subprocess.run([*cli, "sitl-down", *run], capture_output=True, text=True, timeout=60)
        assert down.returncode == 0 and "stopped 3 instances" in down.stdout, down.stderr
        assert not any(L.group_alive(g) for g in groups), "no shell and no arducopter left"
        assert not any(L.pid_alive(p) for p in binaries)
    finally:
        for g in groups:
            if L.group_alive(g):
                os.killpg(g, signal.SIGKILL)


def mission_starts() -> list[tuple[float, float]]:
    return [tuple(float(v) for v in row) for row in load_mission(TRIANGLE).starts_m]
