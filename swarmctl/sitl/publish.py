"""``sitl-up --mqtt``: each instance's state, read from its status link, published to a ``TelemetrySink``.

In the foreground ``publish_fleet`` runs beside ``SitlFleet.watch()``: it binds every instance's status
port (as ``sitl-status`` does, so ``sitl-status`` reports those ports busy meanwhile), and publishes
each drone's state at the mission's ``telemetry.rate_hz`` until it is cancelled. With ``--detach``,
``publish_snapshot`` publishes one state per drone and returns.

A published state: ``time_s`` is the vehicle's time since boot (``time_boot_ms`` of its newest
GLOBAL_POSITION_INT, vehicle seconds, so it runs ``speedup`` times faster than the wall clock),
``pos_m`` [x east, y north, z up] in the mission frame, ``vel_m_s`` [vx, vy, vz] (ENU), ``mode``
(ArduCopter's name), ``armed``, ``battery`` (SYS_STATUS battery_remaining, null when the vehicle
does not know), ``link_age_s`` (wall seconds since the status link last heard the autopilot).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from swarmctl.errors import VehicleError
from swarmctl.sitl.probe import StatusLink
from swarmctl.telemetry.sink import TelemetrySink

if TYPE_CHECKING:
    from pymavlink.dialects.v20.ardupilotmega import MAVLink_message

    from swarmctl.sitl.launcher import FleetState, SitlFleet

OPEN_RETRY_S = 0.2
"""How often a busy status port is tried again (the fleet releases its own links when it starts watching)."""


class PublishingLink(StatusLink):
    """A ``StatusLink`` that also keeps what a drone-state message needs beyond the readiness facts."""

    def __init__(self, port: int, label: str) -> None:
        super().__init__(port, label)
        self.last_heard_s: float | None = None
        self.time_boot_s: float | None = None
        self.vel_enu_m_s: tuple[float, float, float] | None = None
        self.battery_percent: float | None = None

    def _on_message(self, msg: MAVLink_message) -> None:
        super()._on_message(msg)
        self.last_heard_s = time.monotonic()
        t = msg.get_type()
        if t == "GLOBAL_POSITION_INT":
            self.time_boot_s = msg.time_boot_ms * 1e-3
            # NED cm/s -> ENU m/s
            self.vel_enu_m_s = (msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01)
        elif t == "SYS_STATUS":
            self.battery_percent = float(msg.battery_remaining) if msg.battery_remaining >= 0 else None


def drone_state(link: PublishingLink, origin: tuple[float, float, float], now_s: float | None = None) -> dict[str, Any]:
    """The drone-state fields of one link's newest facts (``origin`` = the mission origin (lat, lon, alt))."""
    import pymap3d

    s = link.snapshot
    now_s = time.monotonic() if now_s is None else now_s
    pos = None
    if s.lat_deg is not None and s.alt_m is not None:
        e, n, u = pymap3d.geodetic2enu(s.lat_deg, s.lon_deg, s.alt_m, *origin)
        pos = [float(e), float(n), float(u)]
    heard = s.heartbeat_at is not None
    return {
        "time_s": link.time_boot_s,
        "pos_m": pos,
        "vel_m_s": list(link.vel_enu_m_s) if link.vel_enu_m_s is not None else None,
        "mode": s.mode,
        "armed": s.armed if heard else None,
        "battery": link.battery_percent,
        "link_age_s": None if link.last_heard_s is None else now_s - link.last_heard_s,
    }


async def open_links(ports: list[tuple[int, str]], timeout_s: float) -> list[PublishingLink]:
    """Bind every status port, retrying busy ones until ``timeout_s`` passed.

    Raises:
        VehicleError: a port stayed busy (names the drone and port).
    """
    links: list[PublishingLink] = []
    deadline = time.monotonic() + timeout_s
    try:
        for port, label in ports:
            while True:
                try:
                    links.append(await PublishingLink.open(port, label))
                    break
                except VehicleError:
                    if time.monotonic() > deadline:
                        raise
                    await asyncio.sleep(OPEN_RETRY_S)
    except BaseException:
        for link in links:
            link.close()
        raise
    return links


def _ports(state: FleetState) -> list[tuple[int, str]]:
    return [(inst.status_port, f"uav_{inst.drone_id}") for inst in state.instances]


async def publish_fleet(state: FleetState, sink: TelemetrySink, rate_hz: float, *,
                        open_timeout_s: float = 10.0) -> None:
    """Publish every instance's state at ``rate_hz`` until cancelled (foreground ``sitl-up --mqtt``).

    A drone is published once its status link has heard a heartbeat. The status ports are released on exit.
    """
    links = await open_links(_ports(state), open_timeout_s)
    ids = [inst.drone_id for inst in state.instances]
    period_s = 1.0 / rate_hz
    try:
        next_s = time.monotonic()
        while True:
            now = time.monotonic()
            for drone_id, link in zip(ids, links, strict=True):
                if link.snapshot.heartbeat_at is not None:
                    sink.drone_state(drone_id, drone_state(link, state.origin, now))
            next_s = max(next_s + period_s, now)
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))
    finally:
        for link in links:
            link.close()


async def publish_snapshot(state: FleetState, sink: TelemetrySink, timeout_s: float = 5.0) -> list[int]:
    """Publish one state per drone (``sitl-up --detach --mqtt``): listen until every link has a heartbeat and a
    position (or ``timeout_s`` passed), publish what each link knows, release the ports.

    Returns:
        The drone ids that had no heartbeat within ``timeout_s`` (nothing was published for them).
    """
    links = await open_links(_ports(state), timeout_s)
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(
                lk.snapshot.heartbeat_at is not None and lk.snapshot.lat_deg is not None and lk.time_boot_s is not None
                for lk in links
            ):
                break
            await asyncio.sleep(0.05)
        missing = []
        now = time.monotonic()
        for inst, link in zip(state.instances, links, strict=True):
            if link.snapshot.heartbeat_at is None:
                missing.append(inst.drone_id)
                continue
            sink.drone_state(inst.drone_id, drone_state(link, state.origin, now))
        return missing
    finally:
        for link in links:
            link.close()


async def watch_publishing(fleet: SitlFleet, sink: TelemetrySink, rate_hz: float, enabled: bool,
                           on_error: Callable[[str], None] | None = None) -> None:
    """``fleet.watch()``, with ``publish_fleet`` beside it when ``enabled``; a publisher error does not end the
    watch (it goes to ``on_error``).

    Raises:
        VehicleError: from ``fleet.watch()`` (an instance died).
    """
    if not enabled:
        await fleet.watch()
        return
    # watch() releases the fleet's own status links before its first await; publish_fleet retries until free.
    assert fleet.state is not None, "watch_publishing needs a started fleet"
    watcher = asyncio.ensure_future(fleet.watch())
    publisher = asyncio.ensure_future(publish_fleet(fleet.state, sink, rate_hz))
    try:
        await asyncio.wait({watcher, publisher}, return_when=asyncio.FIRST_COMPLETED)
        if publisher.done() and not publisher.cancelled() and publisher.exception() is not None:
            if on_error is not None:
                on_error(f"sitl-up stopped publishing drone states: {publisher.exception()}")
        await watcher
    finally:
        for task in (publisher, watcher):
            task.cancel()
        for task in (publisher, watcher):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
