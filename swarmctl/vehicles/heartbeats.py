"""Before MAVSDK connects: one vehicle per link (two heartbeats of one sysid on one link are refused).

MAVSDK (4.x) folds every heartbeat with one sysid into one ``System``, whatever address it came from, and its
API names no sender (a ``System`` has no remote address; the UDP connection only logs a changed remote). Two
copters answering as sysid 1 on one port then look like one vehicle whose telemetry jumps between two
positions, and the preflight passes (seen: two ``sitl-up`` swarms on one ``--base-port``, then
``fly --dry-run``). So before the hub opens a UDP link, ``check_one_vehicle_per_link`` binds the link's port
itself for a short window, parses what arrives with pymavlink, and records the source address of every
autopilot heartbeat. One autopilot (sysid, component) heard from two addresses is a ``VehicleError`` naming the
drone, the sysid, the port and, when they run on this machine, the two processes.

It only sees what comes from different addresses: two vehicles merged onto one address by a router, or two
vehicles with different sysids on one link (MAVSDK's own check refuses those: "has sysid N, expected M") are
not its business. Links that are not UDP listeners (``serial://``, ``tcpout://``, ``udpout://``) are skipped:
nothing else can send on them. A port that cannot be bound is left to MAVSDK, which reports it as before.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Sequence
from typing import Any, Protocol
from urllib.parse import urlparse

from swarmctl.errors import VehicleError

os.environ.setdefault("MAVLINK20", "1")

LISTEN_VEHICLE_S = 1.5
"""Vehicle seconds to listen: ArduCopter (and the surrogate) send HEARTBEAT at 1 Hz of vehicle time."""
MIN_LISTEN_WALL_S = 0.3
MAX_LISTEN_WALL_S = 3.0

Address = tuple[str, int]


class Drone(Protocol):
    """What this module needs of a drone's endpoint (``swarmctl.vehicles.swarm.Endpoint`` has it)."""

    @property
    def drone_id(self) -> int: ...

    @property
    def url(self) -> str: ...


def listen_window_s(speedup: float) -> float:
    """Wall seconds to listen on a link whose vehicle runs at ``speedup``: ``LISTEN_VEHICLE_S`` of vehicle time,
    at least ``MIN_LISTEN_WALL_S`` and at most ``MAX_LISTEN_WALL_S``."""
    return min(MAX_LISTEN_WALL_S, max(MIN_LISTEN_WALL_S, LISTEN_VEHICLE_S / max(speedup, 1e-6)))


def udp_listen_address(url: str) -> Address | None:
    """The address a UDP-listening MAVSDK URL binds (``udpin://127.0.0.1:14540``, ``udp://:14540``); None for
    every other kind of link, or a URL without a port."""
    u = urlparse(url)
    if u.scheme not in ("udpin", "udp"):
        return None
    try:
        port = u.port
    except ValueError:
        return None
    if port is None:
        return None
    return (u.hostname or "0.0.0.0", port)


class _Collector(asyncio.DatagramProtocol):
    """Source addresses of every autopilot heartbeat, per (sysid, component); one parser per source."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav

        self._mav = mav
        self._parsers: dict[Address, Any] = {}
        self.autopilots: dict[tuple[int, int], set[Address]] = {}
        self.duplicate = asyncio.Event()

    def datagram_received(self, data: bytes, addr: Address) -> None:
        mav = self._mav
        parser = self._parsers.get(addr)
        if parser is None:
            parser = self._parsers[addr] = mav.MAVLink(None)
            parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except mav.MAVError:
            return
        for msg in msgs:
            if msg.get_type() != "HEARTBEAT" or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                continue
            seen = self.autopilots.setdefault((msg.get_srcSystem(), msg.get_srcComponent()), set())
            seen.add((addr[0], addr[1]))
            if len(seen) > 1:
                self.duplicate.set()


async def listen_heartbeats(host: str, port: int, window_s: float) -> dict[tuple[int, int], set[Address]] | None:
    """Bind UDP ``host:port`` for ``window_s`` wall seconds (less once a duplicate is heard); returns, per
    autopilot (sysid, component), the addresses its heartbeats came from. None if the port cannot be bound."""
    loop = asyncio.get_running_loop()
    collector = _Collector()
    duplicate = collector.duplicate
    try:
        transport, _ = await loop.create_datagram_endpoint(lambda: collector, local_addr=(host, port))
    except OSError:
        return None
    try:
        end = time.monotonic() + window_s
        while time.monotonic() < end and not duplicate.is_set():
            try:
                await asyncio.wait_for(duplicate.wait(), max(0.0, end - time.monotonic()))
            except TimeoutError:
                break
    finally:
        transport.close()
    return collector.autopilots


def _who(addr: Address) -> str:
    """``127.0.0.1:40001`` plus, for a local sender, the process holding that port (when readable)."""
    from swarmctl.sitl.ports import udp_port_owner

    text = f"{addr[0]}:{addr[1]}"
    if addr[0].startswith("127."):
        owner = udp_port_owner(addr[1])
        if owner is not None:
            text += f" ({owner})"
    return text


async def check_one_vehicle_per_link(drones: Sequence[Drone], speedup: float) -> None:
    """Listen on every UDP link of ``drones`` at once (``listen_window_s(speedup)``), before any client binds them.

    Raises:
        VehicleError: a link where one autopilot sysid answers from two addresses (names the drone, sysid, port
            and senders; exit 3).
    """
    window_s = listen_window_s(speedup)
    links = [(ep, addr) for ep in drones if (addr := udp_listen_address(ep.url)) is not None]
    heard = await asyncio.gather(*(listen_heartbeats(host, port, window_s) for _, (host, port) in links))
    problems = []
    for (ep, (host, port)), autopilots in zip(links, heard, strict=True):
        for (sysid, compid), sources in sorted((autopilots or {}).items()):
            if len(sources) > 1:
                who = " and ".join(_who(a) for a in sorted(sources))
                problems.append(f"uav_{ep.drone_id}: two vehicles answer as sysid {sysid} (component {compid}) on "
                                f"{ep.url} (udp {host}:{port}): heartbeats from {who}")
    if problems:
        raise VehicleError(
            "more than one vehicle on a link, nothing was connected:\n  " + "\n  ".join(problems),
            hint="every vehicle needs its own link and sysid: is a second swarm or copter sending to that port? Stop "
            "it (`swarmctl sitl-down --run-dir DIR`) or start it on other ports (--base-port); on real copters give "
            "each its own port and SYSID_THISMAV (MAV_SYSID on 4.7+) = drone_id + 1",
        )
