"""``MavsdkLink.arm`` from the modes a finished flight leaves a copter in (LAND, RTL) and from BRAKE, against a
real surrogate-copter process: mavsdk 4.1's bare ``action.arm()`` fails there, the link's ``arm`` switches to
GUIDED first and arms."""

from __future__ import annotations

import asyncio
import json

import pytest

from swarmctl.vehicles.link import VehicleClock
from swarmctl.vehicles.mavsdk_link import MavsdkHub, MavsdkLink

LAND, RTL, BRAKE = 9, 6, 17  # ArduCopter custom modes


async def set_mode(link: MavsdkLink, custom_mode: int) -> str:
    """Put the disarmed copter in ``custom_mode`` (not through the code under test); returns MAVSDK's name."""
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

    fields = {"target_system": 1, "target_component": 1, "command": 176, "confirmation": 0,
              "param1": 1.0, "param2": float(custom_mode)}
    ack = await asyncio.wait_for(link.mavlink_direct.send_command(
        MavlinkMessage(message_name="COMMAND_LONG", target_system_id=1, target_component_id=1,
                       fields_json=json.dumps(fields))), 10.0)
    assert json.loads(ack.fields_json)["result"] == 0, ack.fields_json
    for _ in range(200):
        if link.snapshot().flight_mode not in ("OFFBOARD", "STABILIZED", "UNKNOWN"):
            return link.snapshot().flight_mode
        await asyncio.sleep(0.05)
    raise AssertionError(f"mode {custom_mode} never showed in telemetry: {link.snapshot().flight_mode}")


async def wait_armed(link: MavsdkLink, armed: bool) -> None:
    for _ in range(200):
        if link.snapshot().armed == armed:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"armed never became {armed}")


async def test_arm_switches_to_guided_from_land_rtl_and_brake(copter_port):
    from mavsdk.asyncio.plugins.action import ActionError

    url = f"udpin://127.0.0.1:{copter_port}"
    async with MavsdkHub(VehicleClock(5.0)) as hub:
        link = await hub.connect(0, url, timeout_s=20.0)
        await link.wait_ready(30.0)
        # What the fix is for: mavsdk's own arm from LAND goes through BRAKE and is refused.
        assert await set_mode(link, LAND) == "LAND"
        with pytest.raises(ActionError):
            await asyncio.wait_for(link.action.arm(), 10.0)
        assert not link.snapshot().armed
        for mode in (LAND, RTL, BRAKE):
            before = await set_mode(link, mode)
            await link.arm()
            await wait_armed(link, True)
            assert link.snapshot().flight_mode == "OFFBOARD", (mode, before)
            await asyncio.wait_for(link.action.disarm(), 10.0)
            await wait_armed(link, False)
