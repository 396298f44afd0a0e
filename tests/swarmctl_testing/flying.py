"""Test helpers for SITL swarms: free ports, and flying one copter with pymavlink or several with mavsdk.

Imported as ``swarmctl_testing.flying`` by the sitl, cli, fly and telemetry tests.
"""

from __future__ import annotations

import asyncio
import os
import random
import socket
import time
from pathlib import Path


def free_base_port(n: int = 3) -> int:
    """A base port whose flight (base+i) and status (base+100+i) UDP ports are all free on 127.0.0.1, below the
    kernel's ephemeral range (``swarmctl.sitl.launcher.AUTO_PORT_RANGE``)."""
    from swarmctl.sitl.launcher import AUTO_PORT_RANGE

    for _ in range(200):
        base = random.randrange(*AUTO_PORT_RANGE)
        socks = []
        try:
            for port in [*range(base, base + n), *range(base + 100, base + 100 + n)]:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


def pymavlink_fly(url: str, sysid: int, fly_wall_s: float = 0.5) -> tuple[float, float]:
    """GUIDED, arm, take off to 3 m, fly 2 m/s east for ``fly_wall_s``; returns (east_m moved, alt_m)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav

    c = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    try:
        assert c.wait_heartbeat(timeout=5) is not None

        def cmd(command: int, *p: float) -> int | None:
            c.mav.command_long_send(sysid, 1, command, 0, *[*p, 0, 0, 0, 0, 0, 0, 0][:7])
            end = time.monotonic() + 3
            while time.monotonic() < end:
                m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
                if m is not None and m.command == command:
                    return m.result
            return None

        def local(wall_s: float = 0.3):
            last, end = None, time.monotonic() + wall_s
            while time.monotonic() < end:
                m = c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
                last = m or last
            return last

        assert cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 5
        while time.monotonic() < end and (m := local(0.1)) is not None and m.z > -2.8:
            pass
        start = local(0.1)
        for _ in range(round(fly_wall_s / 0.05)):
            c.mav.set_position_target_local_ned_send(0, sysid, 1, 1, 3527, 0, 0, 0, 0.0, 2.0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.05)
        end_pos = local(0.05)
        return end_pos.y - start.y, -end_pos.z
    finally:
        c.close()


async def mavsdk_fly(
    urls: dict[int, str], fly_wall_s: float = 0.6, expect_params: dict[str, float] | None = None
) -> dict[int, float]:
    """One Mavsdk, several connections: health, arm, take off, offboard velocity 1 m/s north; returns north moved."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import VelocityNedYaw

    moved: dict[int, float] = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        for url in urls.values():
            await sdk.add_any_connection(url)
        systems = {}
        async with asyncio.timeout(10):
            while len(systems) < len(urls):
                for s in await sdk.get_systems():
                    if await s.has_autopilot():
                        systems[await s.get_system_id()] = s
                await asyncio.sleep(0.1)
        assert set(systems) == set(urls)

        async def fly(sysid: int) -> None:
            s = systems[sysid]
            tel, act, off = TelemetryAsync(s), ActionAsync(s), OffboardAsync(s)
            for name, value in (expect_params or {}).items():  # the parameter files reached the vehicle
                got = await ParamAsync(s).get_param_float(name)
                assert abs(got - value) < 1e-6, (sysid, name, got, value)
            async with asyncio.timeout(10):
                async for ok in tel.subscribe_health_all_ok():
                    if ok:
                        break
            await act.set_takeoff_altitude(3.0)
            await act.arm()
            await act.takeoff()
            async with asyncio.timeout(10):
                async for pos in tel.subscribe_position():
                    if pos.relative_altitude_m > 2.8:
                        break
            start = await tel.position_velocity_ned()
            await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
            await off.start()
            await asyncio.sleep(fly_wall_s)
            now = await tel.position_velocity_ned()
            moved[sysid] = now.position.north_m - start.position.north_m
            await off.stop()
            await act.land()

        await asyncio.gather(*(fly(sysid) for sysid in urls))
    return moved


async def start_surrogate_fleet(mission_path, run_dir, speedup: float = 8.0):
    """A 3-drone surrogate-copter fleet for ``mission_path`` on free ports (``SitlFleet`` picks them), entered."""
    from swarmctl.mission import load_mission
    from swarmctl.sitl.launcher import SitlFleet

    fleet = SitlFleet(load_mission(mission_path), run_dir=run_dir, surrogate=True, speedup=speedup,
                      mission_path=mission_path, flight_base_port=None, boot_delay_s=4.0, timeout_s=60.0)
    await fleet.__aenter__()
    return fleet


async def close_fleet_checked(fleet) -> None:
    """Stop the fleet (by PID) and fail if any of its copters is still running. A test may have SIGSTOPped one:
    it gets SIGCONT first, so it sees the SIGTERM."""
    import signal

    pids = [i.pid for i in fleet.state.instances]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    await fleet.close()
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    assert not alive, f"surrogate copters left running: {alive}"


async def start_real_fleet(tmp_path: Path, speedup: float = 5.0, success_hold_s: float | None = None,
                           observation_last_command: bool | None = None,
                           mission: str = "triangle"):  # (Mission, Path, SitlFleet)
    """The triangle (or another shipped 3-drone ``mission``) with a looser telemetry timeout (real SITL on a small
    shared machine), on 3 real copters ($SWARMCTL_SITL_BINARY) at ``speedup``, on free ports and a random instance
    base, entered. ``success_hold_s`` overrides the mission's formation hold, ``observation_last_command`` its
    observation layout (None: as shipped)."""
    import random

    import yaml

    from swarmctl.mission import load_mission
    from swarmctl.sitl.launcher import SitlFleet

    repo = Path(__file__).resolve().parents[2]
    raw = yaml.safe_load((repo / "missions" / f"{mission}.yaml").read_text())
    raw["safety"] = {"telemetry_timeout_s": 3.0, "hold_grace_s": 3.0}
    if success_hold_s is not None:
        raw["training"] = {**raw.get("training", {}), "success_hold_s": success_hold_s}
    if observation_last_command is not None:
        raw["observation_last_command"] = observation_last_command
    mission_path = tmp_path / f"{mission}-sitl.yaml"
    mission_path.write_text(yaml.safe_dump(raw))
    loaded = load_mission(mission_path)
    fleet = SitlFleet(loaded, run_dir=tmp_path / "sitl", surrogate=False, speedup=speedup, timeout_s=240,
                      mission_path=mission_path, flight_base_port=None, instance_base=random.randrange(10, 60))
    await fleet.__aenter__()
    assert fleet is not None and fleet.state is not None
    return loaded, mission_path, fleet
