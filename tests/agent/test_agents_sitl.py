"""Three ``swarmctl agent`` processes on three real arducopter SITL processes and a real mosquitto: run with
``SWARMCTL_SITL_BINARY=/path/to/arducopter pytest -m sitl tests/agent/test_agents_sitl.py``.

Skipped, with that reason, when SWARMCTL_SITL_BINARY is not set (docs/sitl-binaries.md)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from swarmctl_testing import flying
from swarmctl_testing.agents import Agents, events, send_start

pytestmark = [
    pytest.mark.sitl,
    pytest.mark.mqtt,
    pytest.mark.skipif(not os.environ.get("SWARMCTL_SITL_BINARY"), reason="SWARMCTL_SITL_BINARY is not set"),
]


async def test_three_agents_form_the_triangle_on_real_arducopter_sitl(tmp_path: Path, broker) -> None:
    import asyncio

    mission, mission_path, fleet = await flying.start_real_fleet(tmp_path, 5.0, success_hold_s=0.0)
    agents = Agents(mission_path, tmp_path / "agents")
    agents.workdir.mkdir()
    try:
        agents.start(fleet, broker.url("vehicle"), "--policy", "greedy", "--hold-s", "3")
        await asyncio.to_thread(agents.wait_listening, 240.0)
        sent = await asyncio.to_thread(send_start, broker, mission.name, 10.0)
        assert sent.returncode == 0, sent.stderr
        codes = await asyncio.to_thread(agents.wait_exit, 400.0)
        assert codes == {0: 0, 1: 0, 2: 0}, {i: agents.stderr(i)[-2000:] for i in codes}
        for i in range(3):
            s = agents.summary(i)
            assert s["outcome"] == "formed" and s["landed"] and s["min_separation_m"] >= mission.safety.min_separation_m
            assert s["peer_age_s"]["n"] > 0 and s["peer_age_s"]["max"] <= mission.safety.telemetry_timeout_s
            assert len(events(agents.log(i), "formation")) == 1
    finally:
        agents.stop_all()
        await fleet.close()
