"""MAVSDK links against real surrogate-copter processes: clear errors for bad URLs and wrong sysids, and the
mission-frame view of a connected drone."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from swarmctl.errors import VehicleError
from swarmctl.vehicles.link import VehicleClock
from swarmctl.vehicles.mavsdk_link import MavsdkHub


async def test_wrong_sysid_is_a_clear_error(copter_sysid_7):
    url = f"udpin://127.0.0.1:{copter_sysid_7}"
    async with MavsdkHub(VehicleClock(5.0)) as hub:
        with pytest.raises(VehicleError, match=rf"uav_0: the vehicle on {url} has sysid 7, expected 1"):
            await hub.connect(0, url, timeout_s=20.0)


async def test_the_right_sysid_connects_and_reports(copter_sysid_7):
    url = f"udpin://127.0.0.1:{copter_sysid_7}"
    async with MavsdkHub(VehicleClock(5.0)) as hub:
        link = await hub.connect(6, url, timeout_s=20.0)
        await link.wait_ready(30.0)
        s = link.snapshot()
        assert s.origin is not None and s.connected and s.health["armable"]
        assert np.isfinite(s.pos_ned_m).all()
        assert await link.heartbeat_sysid() == 7
        assert await link.get_param("GUID_TIMEOUT") == pytest.approx(3.0)
        assert await link.get_param("NO_SUCH_PARAM_X") is None


async def test_silent_url_times_out_naming_drone_and_url(free_port):
    url = f"udpin://127.0.0.1:{free_port}"
    async with MavsdkHub(VehicleClock(1.0)) as hub:
        with pytest.raises(VehicleError, match=rf"uav_2: no heartbeat from an autopilot on {url} within 1 s"):
            await hub.connect(2, url, timeout_s=1.0)


@pytest.mark.parametrize("url", ["nope://127.0.0.1:1", "udpin://not a host:x"])
async def test_malformed_url_is_a_clear_error(url):
    async with MavsdkHub(VehicleClock(1.0)) as hub:
        with pytest.raises(VehicleError, match=r"uav_1: cannot open connection"):
            await asyncio.wait_for(hub.connect(1, url, timeout_s=2.0), 10.0)
