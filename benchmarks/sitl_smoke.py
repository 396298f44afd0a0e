"""Fly one copter of a running SITL swarm with MAVSDK 4.x and print what the vehicle did.

Start a swarm first (real ArduCopter or surrogate), then::

    swarmctl sitl-up missions/triangle.yaml --binary PATH/arducopter --detach --run-dir /tmp/run
    .venv/bin/python benchmarks/sitl_smoke.py --run-dir /tmp/run --drone 0
    swarmctl sitl-down --run-dir /tmp/run

Steps (each printed with wall time, the raw ArduCopter custom mode from the status link, and the altitude):
connect (mavsdk.asyncio), wait for health, arm, take off to 3 m, offboard velocity ``--speed`` m/s north for
``--fly-s`` wall seconds (displacement measured from LOCAL_POSITION_NED via ``position_velocity_ned``), then
``action.hold()`` (which mode, does it keep its altitude?), offboard again, then ``offboard.stop()`` (which
mode, does it descend?), then ``action.land()`` until disarmed. Positions are wall-clock samples; the vehicle
runs at the swarm's --speedup, so divide wall seconds by nothing and multiply by the speedup for vehicle time.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from pathlib import Path


async def main(run_dir: Path, drone: int, speed_m_s: float, fly_s: float, watch_s: float) -> int:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import VelocityNedYaw

    from swarmctl.sitl.launcher import read_state
    from swarmctl.sitl.probe import StatusLink

    state = read_state(run_dir)
    inst = state.instances[drone]
    link = await StatusLink.open(inst.status_port, f"uav_{drone}")
    t0 = time.monotonic()

    def log(what: str, alt_m: float | None = None) -> None:
        s = link.snapshot
        alt = f"{alt_m:6.2f}" if alt_m is not None else (f"{s.relative_alt_m:6.2f}" if s.relative_alt_m is not None
                                                          else "     -")
        print(f"{time.monotonic() - t0:7.2f} s  mode {s.custom_mode!s:>3} {s.mode or '-':<10} alt {alt} m  "
              f"armed {s.armed!s:<5}  {what}", flush=True)

    async def watch(label: str, seconds: float) -> list[tuple[float, int | None, float | None]]:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            await asyncio.sleep(0.5)
            s = link.snapshot
            out.append((time.monotonic() - t0, s.custom_mode, s.relative_alt_m))
            log(label)
        return out

    try:
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
            await sdk.add_any_connection(inst.mavsdk_url)
            system = None
            async with asyncio.timeout(10):
                while system is None:
                    for s in await sdk.get_systems():
                        if await s.has_autopilot() and await s.get_system_id() == inst.sysid:
                            system = s
                    await asyncio.sleep(0.1)
            log(f"connected to sysid {inst.sysid} on {inst.mavsdk_url}")
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            async with asyncio.timeout(60):
                async for ok in tel.subscribe_health_all_ok():
                    if ok:
                        break
            log("health all ok")
            await act.set_takeoff_altitude(3.0)
            await act.arm()
            log("armed")
            await act.takeoff()
            log("takeoff sent")
            async with asyncio.timeout(30):
                async for pos in tel.subscribe_position():
                    if pos.relative_altitude_m > 2.8:
                        break
            log("at 2.8 m")
            heading = (await tel.heading()).heading_deg
            start = await tel.position_velocity_ned()
            await off.set_velocity_ned(VelocityNedYaw(speed_m_s, 0.0, 0.0, heading))
            await off.start()
            log(f"offboard started: {speed_m_s:g} m/s north for {fly_s:g} wall s")
            await asyncio.sleep(fly_s)
            now = await tel.position_velocity_ned()
            north_m = now.position.north_m - start.position.north_m
            east_m = now.position.east_m - start.position.east_m
            log(f"moved north {north_m:.2f} m, east {east_m:.2f} m; velocity north {now.velocity.north_m_s:.2f} m/s")
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, heading))
            await asyncio.sleep(2.0)
            await act.hold()
            log("action.hold() returned")
            hold = await watch("after hold()", watch_s)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, heading))
            await off.start()
            log("offboard started again (zero velocity)")
            await watch("offboard zero velocity", 2.0)
            await off.stop()
            log("offboard.stop() returned")
            stop = await watch("after offboard.stop()", watch_s)
            await act.land()
            log("land sent")
            async with asyncio.timeout(60):
                async for armed in tel.subscribe_armed():
                    if not armed:
                        break
            log("disarmed")
    finally:
        link.close()
    for name, rows in (("hold()", hold), ("offboard.stop()", stop)):
        modes = sorted({m for _, m, _ in rows if m is not None})
        alts = [a for _, _, a in rows if a is not None]
        print(f"summary {name}: modes {modes}, altitude {alts[0]:.2f} -> {alts[-1]:.2f} m over {watch_s:g} wall s")
    print(f"summary offboard: {speed_m_s:g} m/s north for {fly_s:g} wall s moved {north_m:.2f} m north "
          f"(speedup {state.speedup:g})")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, required=True)
    ap.add_argument("--drone", type=int, default=0)
    ap.add_argument("--speed", type=float, default=2.0, help="offboard north velocity, m/s")
    ap.add_argument("--fly-s", type=float, default=5.0, help="wall seconds of offboard velocity")
    ap.add_argument("--watch-s", type=float, default=5.0, help="wall seconds to watch after hold()/stop()")
    args = ap.parse_args()
    raise SystemExit(asyncio.run(main(args.run_dir, args.drone, args.speed, args.fly_s, args.watch_s)))
