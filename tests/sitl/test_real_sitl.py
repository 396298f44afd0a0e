"""The same launch as test_launcher.py against a real arducopter: run with
``SWARMCTL_SITL_BINARY=/path/to/arducopter pytest -m sitl tests/sitl/test_real_sitl.py``.

Skipped (with that reason) when SWARMCTL_SITL_BINARY is not set. ArduCopter needs its copter defaults
(``copter.parm`` beside the binary or in its source tree, see docs/sitl-binaries.md) to pass the pre-arm checks.
"""

from __future__ import annotations

import asyncio
import importlib.util
import os
import random
from pathlib import Path

import pytest

from swarmctl.mission import load_mission
from swarmctl.sitl import launcher as L

_spec = importlib.util.spec_from_file_location("sitl_flying", Path(__file__).with_name("flying.py"))
assert _spec is not None and _spec.loader is not None
flying = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(flying)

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
