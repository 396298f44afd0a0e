"""``safety.avoidance: orca`` on board: three ``swarmctl agent`` processes, each running the monitor (ORCA stage
included) for its own drone from its peers' shared telemetry, fly the triangle with greedy on the surrogate-copter
fleet through a real mosquitto, form it and land."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
from swarmctl_testing import flying
from swarmctl_testing.agents import SECRET, SPEEDUP, Agents, send_and_collect_acks, write_mission

from swarmctl.mission import load_mission
from swarmctl.telemetry.commands import sign_command


@pytest.mark.slow
async def test_three_agents_with_orca_avoidance_form_the_triangle_and_land(tmp_path: Path, broker):
    mission_path = write_mission(tmp_path, name="agent-test", avoidance="orca")
    assert load_mission(mission_path).safety.avoidance == "orca"
    fleet = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl", SPEEDUP)
    agents = Agents(mission_path, tmp_path / "agents")
    agents.workdir.mkdir()
    try:
        agents.start(fleet, broker.url("vehicle"), "--policy", "greedy", "--hold-s", "2")
        await asyncio.to_thread(agents.wait_listening)
        now = time.time()
        payload = sign_command("start", "agent-test", SECRET.encode(), now_s=now, start_unix_s=now + 4.0)
        acks = await send_and_collect_acks(broker.cfg("operator"), "agent-test", payload)
        assert [a["reason"] for a in acks] == ["accepted"] * 3, acks
        codes = await asyncio.to_thread(agents.wait_exit)
        assert codes == {0: 0, 1: 0, 2: 0}, {i: agents.stderr(i)[-2000:] for i in codes}
        for i in range(3):
            s = agents.summary(i)
            assert s["outcome"] == "formed" and s["formation_reached"] and s["landed"], s
            assert s["min_separation_m"] >= 1.0
    finally:
        agents.stop_all()
        await flying.close_fleet_checked(fleet)
