"""A small asyncio MAVLink listener for one SITL instance's status link (pymavlink parsing, UDP on 127.0.0.1).

An instance started with ``--serial1 udpclient:127.0.0.1:PORT`` sends to PORT; a ``StatusLink`` binds
127.0.0.1:PORT, keeps the latest facts the vehicle reported (``VehicleSnapshot``) and can send it
commands. ``sitl-up`` uses it to decide readiness, ``sitl-status`` to print one row per instance. Two
processes cannot bind the same port, so flight clients use the instance's other link (SERIAL0).
"""

from __future__ import annotations

import asyncio
import errno
import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Self

from swarmctl.errors import VehicleError

if TYPE_CHECKING:
    from pymavlink.dialects.v20.ardupilotmega import MAVLink_message

os.environ.setdefault("MAVLINK20", "1")

# The sysid swarmctl's status links use: not MAVSDK's 245 (the GCS failsafe's sysid in sitl/swarm.parm)
# and not a ground station's usual 255.
STATUS_SYSID = 254
STATUS_COMPID = 191

COPTER_MODE_NAMES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
    9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
    19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG",
    25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE",
}


@dataclass
class VehicleSnapshot:
    """The latest facts one vehicle reported on the status link (wall-clock times from ``time.monotonic``)."""

    sysid: int | None = None
    heartbeat_at: float | None = None
    custom_mode: int | None = None
    armed: bool = False
    prearm_ok: bool = False
    gps_fix_type: int = 0
    ekf_pos_ok: bool = False
    local_position_seen: bool = False
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    relative_alt_m: float | None = None
    last_text: str | None = None
    texts: list[str] = field(default_factory=list)

    @property
    def mode(self) -> str | None:
        """ArduCopter mode name from the last heartbeat, or None before the first."""
        if self.custom_mode is None:
            return None
        return COPTER_MODE_NAMES.get(self.custom_mode, f"MODE{self.custom_mode}")

    @property
    def position_ok(self) -> bool:
        """The EKF uses GPS (EKF_STATUS_REPORT has an absolute horizontal position, or LOCAL_POSITION_NED flows)
        and GLOBAL_POSITION_INT has said where the vehicle is."""
        return (self.ekf_pos_ok or self.local_position_seen) and self.lat_deg is not None

    @property
    def ready_without_guided(self) -> bool:
        """Heartbeat, pre-arm bit, a 3D GPS fix and the EKF's position (GUIDED not tried)."""
        return self.heartbeat_at is not None and self.prearm_ok and self.gps_fix_type >= 3 and self.position_ok

    def stage(self) -> str:
        """The furthest boot stage reached, in words (for tables and timeout messages)."""
        if self.heartbeat_at is None:
            return "no heartbeat yet"
        if self.gps_fix_type < 3:
            return "heartbeat, waiting for a GPS fix"
        if not self.prearm_ok:
            return "GPS fix, waiting for the pre-arm checks"
        if not self.position_ok:
            return "pre-arm ok, waiting for the EKF to use GPS"
        return "position ok"


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: StatusLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable after the vehicle exited
        self.link.last_error = exc


class StatusLink:
    """Bind 127.0.0.1:``port`` and follow the vehicle sending to it. Use ``await StatusLink.open(...)``."""

    def __init__(self, port: int, label: str) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav

        self._mav_mod = mav
        self.port = port
        self.label = label
        self.snapshot = VehicleSnapshot()
        self.peer: tuple[str, int] | None = None
        self.last_error: Exception | None = None
        self._mav = mav.MAVLink(None, srcSystem=STATUS_SYSID, srcComponent=STATUS_COMPID)
        self._mav.robust_parsing = True
        self._transport: asyncio.DatagramTransport | None = None
        self._acks: dict[int, asyncio.Future[int]] = {}
        self.changed = asyncio.Event()

    @classmethod
    async def open(cls, port: int, label: str) -> Self:
        """Bind the port; a port in use is a VehicleError naming ``label`` (e.g. ``uav_0``) and the port."""
        link = cls(port, label)
        loop = asyncio.get_running_loop()
        try:
            link._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(link), local_addr=("127.0.0.1", port)
            )
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise VehicleError(
                    f"{label}: status port udp 127.0.0.1:{port} is in use by another process",
                    hint="only one status client per instance at a time: is a `swarmctl sitl-status` or a "
                    "foreground `sitl-up` still watching it?",
                ) from None
            raise VehicleError(f"{label}: cannot bind udp 127.0.0.1:{port}: {err.strerror}") from None
        return link

    def close(self) -> None:
        """Release the port (idempotent)."""
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        for fut in self._acks.values():
            if not fut.done():
                fut.cancel()

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except self._mav_mod.MAVError:
            return
        for msg in msgs:
            if msg.get_srcComponent() != 1:  # only the autopilot
                continue
            self.peer = addr
            self._on_message(msg)
        self.changed.set()

    def _on_message(self, msg: MAVLink_message) -> None:
        mav, s = self._mav_mod, self.snapshot
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                return
            s.sysid = msg.get_srcSystem()
            s.heartbeat_at = time.monotonic()
            s.custom_mode = msg.custom_mode
            s.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "SYS_STATUS":
            s.prearm_ok = bool(msg.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK)
        elif t == "GPS_RAW_INT":
            s.gps_fix_type = msg.fix_type
        elif t == "EKF_STATUS_REPORT":
            s.ekf_pos_ok = bool(msg.flags & mav.EKF_POS_HORIZ_ABS) and not msg.flags & mav.EKF_CONST_POS_MODE
        elif t == "LOCAL_POSITION_NED":
            s.local_position_seen = True
        elif t == "GLOBAL_POSITION_INT":
            if msg.lat != 0 or msg.lon != 0:
                s.lat_deg, s.lon_deg = msg.lat * 1e-7, msg.lon * 1e-7
                s.alt_m, s.relative_alt_m = msg.alt * 1e-3, msg.relative_alt * 1e-3
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            s.last_text = text.rstrip("\0")
            s.texts = [*s.texts[-19:], s.last_text]
        elif t == "COMMAND_ACK":
            fut = self._acks.get(msg.command)
            if fut is not None and not fut.done():
                fut.set_result(msg.result)

    async def command_long(self, command: int, params: list[float], timeout_s: float = 2.0) -> int | None:
        """Send COMMAND_LONG to the vehicle; returns the MAV_RESULT of its ack, or None on a timeout."""
        if self._transport is None or self.peer is None or self.snapshot.sysid is None:
            return None
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        msg = self._mav.command_long_encode(self.snapshot.sysid, 1, command, 0, *p)
        fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._acks[command] = fut
        self._transport.sendto(msg.pack(self._mav), self.peer)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None
        finally:
            self._acks.pop(command, None)

    async def set_mode(self, custom_mode: int, timeout_s: float = 2.0) -> int | None:
        """MAV_CMD_DO_SET_MODE with a copter custom mode; returns the MAV_RESULT or None on a timeout."""
        mav = self._mav_mod
        return await self.command_long(
            mav.MAV_CMD_DO_SET_MODE, [float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode)], timeout_s
        )
