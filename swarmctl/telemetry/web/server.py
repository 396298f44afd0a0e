"""The web map's server: stdlib asyncio HTTP, the page from the package, and a Server-Sent Events stream.

Routes (all on one host and port, 127.0.0.1 by default):

- ``GET /``, ``GET /app.js``, ``GET /style.css``: the page, read from this package (``static/``); it fetches
  nothing else, from nowhere else.
- ``GET /api/config``: what the page needs once: the mission name, targets, starts, geofence, whether signed
  commands can be forwarded, the staleness threshold, live or replay.
- ``GET /api/events``: Server-Sent Events, one ``snapshot`` (JSON) every ``tick_s``: every drone (position,
  velocity, mode, ``armed`` as a monitor may state it (null when stale), ``armed_last`` (the last value
  heard), age, stale), its trail, the swarm status with the phase and
  step, the formation error and minimum separation of this flight so far, the trips, the last command's ack.
- ``POST /api/command``: a command the page signed (HMAC in the browser, WebCrypto); the server checks its
  shape and mission, publishes it on ``.../cmd`` and answers with the vehicle's acknowledgement. It never
  sees the secret, and cannot sign anything itself.

Requests whose ``Host`` is not this server's own address are refused (a web page elsewhere cannot reach the
API through DNS rebinding), and so is a ``POST`` whose ``Origin`` is another site's.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from swarmctl.telemetry.schemas import COMMAND_KINDS, SCHEMA_VERSION
from swarmctl.telemetry.watch import (
    STALE_AFTER_S,
    MissionView,
    SwarmView,
    armed_now,
    is_stale,
    message_age_s,
)

STATIC = {"/": ("index.html", "text/html; charset=utf-8"),
          "/index.html": ("index.html", "text/html; charset=utf-8"),
          "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8")}
"""Path -> (file in ``static/``, content type)."""

MAX_BODY_BYTES = 4096
"""A signed command is about 300 bytes; anything far larger is refused unread."""

TRAIL_SENT = 25
"""Trail points per drone in each snapshot (5 s at 5 Hz)."""

HISTORY_SENT = 600
"""Formation-error / separation samples in each snapshot (2 min at 5 Hz)."""

_COMMAND_FIELDS = {"v", "kind", "mission", "operator", "issued_ms", "nonce", "hmac"}
_HEX = re.compile(r"^[0-9a-f]+$")

CommandForwarder = Callable[[bytes], Awaitable[dict[str, Any] | None]]
"""Publishes a signed command and returns the vehicle's acknowledgement (None: none came)."""


def static_file(name: str) -> bytes:
    """A file of the page, from the installed package."""
    return resources.files(__package__).joinpath("static", name).read_bytes()


@dataclass
class MapInfo:
    """What the page draws besides the drones: the mission's geometry (all mission frame, metres)."""

    mission: str | None = None
    targets_m: list[list[float]] = field(default_factory=list)
    starts_m: list[list[float]] = field(default_factory=list)
    geofence_m: list[list[float]] | None = None
    """``[[x_min, y_min], [x_max, y_max]]``."""
    min_separation_m: float | None = None


def pick_mission(view: SwarmView, name: str | None) -> tuple[str | None, MissionView | None]:
    """The mission to show: ``name`` if given, else the one with the most recent drone or swarm message."""
    if name is not None:
        return name, view.missions.get(name)
    best: tuple[float, str] | None = None
    for mname, m in view.missions.items():
        stamps = [d.get("stamp_unix_s") for d in m.drones.values()]
        stamps.append(None if m.swarm is None else m.swarm.get("stamp_unix_s"))
        newest = max((s for s in stamps if isinstance(s, int | float)), default=-math.inf)
        if best is None or newest > best[0]:
            best = (newest, mname)
    return (None, None) if best is None else (best[1], view.missions[best[1]])


def snapshot(view: SwarmView, mission: str | None, now_unix_s: float, *, connection: str = "",
             stale_after_s: float = STALE_AFTER_S) -> dict[str, Any]:
    """The JSON object the page draws one frame from."""
    name, m = pick_mission(view, mission)
    out: dict[str, Any] = {"now_unix_s": now_unix_s, "connection": connection, "messages": view.messages,
                           "link_error": view.link_error, "mission": name, "drones": [], "swarm": None}
    if m is None:
        return out
    drones = []
    for drone_id, d in sorted(m.drones.items()):
        age = message_age_s(d, now_unix_s)
        drones.append({
            "id": drone_id,
            "pos_m": _round(d.get("pos_m")),
            "vel_m_s": _round(d.get("vel_m_s")),
            "mode": d.get("mode"),
            "armed": armed_now(d, now_unix_s, stale_after_s),
            "armed_last": d.get("armed") if isinstance(d.get("armed"), bool) else None,
            "battery": d.get("battery"),
            "age_s": None if age is None else round(age, 2),
            "stale": is_stale(d, now_unix_s, stale_after_s),
            "trail": [[round(x, 2), round(y, 2)] for x, y in list(m.trails.get(drone_id, ()))[-TRAIL_SENT:]],
        })
    swarm = None
    if m.swarm is not None:
        s = m.swarm
        age = message_age_s(s, now_unix_s)
        swarm = {"phase": s.get("phase"), "step": s.get("step"), "flight_id": s.get("flight_id"),
                 "formation_error_m": s.get("formation_error_m"), "min_separation_m": s.get("min_separation_m"),
                 "verdict": s.get("verdict"), "age_s": None if age is None else round(age, 2),
                 "stale": is_stale(s, now_unix_s, stale_after_s)}
    hist = list(m.history)[-HISTORY_SENT:]
    out.update({
        "status": m.status,
        "drones": drones,
        "swarm": swarm,
        "history": [[round(t - now_unix_s, 2), e, p] for t, e, p in hist],
        "trips": m.trips[-20:],
        "last_ack": m.last_ack,
        "flights": m.flights,
    })
    return out


def _round(v: Any, digits: int = 3) -> Any:
    if isinstance(v, list):
        return [round(c, digits) if isinstance(c, float) else c for c in v]
    return v


def check_command(body: Any, mission: str) -> bytes:
    """A signed command from the page, as bytes for ``.../cmd``; ``ValueError`` when it is not one.

    Only the shape is checked here (the fields, the kind, the mission this server shows): whether the HMAC is
    right is the vehicle's business (``CommandVerifier``), which has the secret.
    """
    if not isinstance(body, dict) or set(body) != _COMMAND_FIELDS:
        raise ValueError(f"a command has exactly the fields {sorted(_COMMAND_FIELDS)}")
    if body["kind"] not in COMMAND_KINDS:
        raise ValueError(f"unknown command kind {body['kind']!r}")
    if body["mission"] != mission:
        raise ValueError(f"this monitor shows mission {mission!r}, the command is for {body['mission']!r}")
    if body["v"] != SCHEMA_VERSION or not isinstance(body["issued_ms"], int):
        raise ValueError("bad schema version or issued_ms")
    for key, length in (("hmac", 64), ("nonce", None)):
        v = body[key]
        if not isinstance(v, str) or not _HEX.match(v) or (length is not None and len(v) != length):
            raise ValueError(f"{key} must be lower-case hex")
    return json.dumps(body, separators=(",", ":")).encode()


class WebMonitor:
    """The page's HTTP server, drawing from a ``SwarmView`` that something else feeds (the broker or a replay).

    Args:
        view: The view to draw.
        info: The mission's geometry.
        mode: ``live`` or ``replay`` (the page says which).
        forward: Publishes a page-signed command; None: the page is view-only.
        connection: A callable giving the connection line (e.g. the broker URL, redacted).
        tick_s: Time between two snapshots on the event stream.
        stale_after_s: Messages older than this are drawn stale.
    """

    def __init__(self, view: SwarmView, info: MapInfo, *, mode: str = "live", forward: CommandForwarder | None = None,
                 connection: Callable[[], str] = lambda: "", tick_s: float = 0.1,
                 stale_after_s: float = STALE_AFTER_S) -> None:
        self.view = view
        self.info = info
        self.mode = mode
        self.forward = forward
        self.connection = connection
        self.tick_s = tick_s
        self.stale_after_s = stale_after_s
        self._server: asyncio.Server | None = None
        self.port = 0
        self.host = "127.0.0.1"
        self.clients = 0
        """Event streams open now."""

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> WebMonitor:
        """Listen on ``host:port`` (0: any free port; ``self.port`` says which).

        Raises:
            OSError: the port is taken (the CLI turns it into a user error).
        """
        self._server = await asyncio.start_server(self._handle, host, port)
        self.host = host
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)

    # -- HTTP ------------------------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            async with asyncio.timeout(10.0):
                head = await reader.readuntil(b"\r\n\r\n")
            lines = head.decode("latin-1").split("\r\n")
            method, target, _ = (lines[0].split(" ") + ["", "", ""])[:3]
            headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
            path = target.split("?", 1)[0]
            if not self._own_host(headers.get("host", "")):
                await self._send(writer, 421, b"wrong Host", "text/plain")
            elif method == "GET" and path in STATIC:
                name, ctype = STATIC[path]
                await self._send(writer, 200, static_file(name), ctype)
            elif method == "GET" and path == "/api/config":
                await self._send_json(writer, 200, self.config())
            elif method == "GET" and path == "/api/events":
                await self._events(writer)
            elif method == "POST" and path == "/api/command":
                await self._command(reader, writer, headers)
            else:
                await self._send(writer, 404, b"not found", "text/plain")
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ConnectionError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _own_host(self, host: str) -> bool:
        return host in {f"127.0.0.1:{self.port}", f"localhost:{self.port}", f"{self.host}:{self.port}"}

    def config(self) -> dict[str, Any]:
        i = self.info
        return {"mission": i.mission, "targets_m": i.targets_m, "starts_m": i.starts_m, "geofence_m": i.geofence_m,
                "min_separation_m": i.min_separation_m, "mode": self.mode, "commands": self.forward is not None,
                "stale_after_s": self.stale_after_s, "tick_s": self.tick_s, "schema_version": SCHEMA_VERSION,
                "command_kinds": list(COMMAND_KINDS)}

    async def _events(self, writer: asyncio.StreamWriter) -> None:
        writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n"
                     b"Connection: close\r\n\r\nretry: 1000\n\n")
        self.clients += 1
        try:
            while True:
                snap = snapshot(self.view, self.info.mission, time.time(), connection=self.connection(),
                                stale_after_s=self.stale_after_s)
                writer.write(b"event: snapshot\ndata: " + json.dumps(snap, separators=(",", ":")).encode() + b"\n\n")
                await writer.drain()
                await asyncio.sleep(self.tick_s)
        finally:
            self.clients -= 1

    async def _command(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                       headers: dict[str, str]) -> None:
        origin = headers.get("origin")
        if origin is not None and not self._own_host(origin.removeprefix("http://")):
            await self._send_json(writer, 403, {"error": f"commands only from this page, not from {origin}"})
            return
        if self.forward is None or self.info.mission is None:
            await self._send_json(writer, 403, {"error": "this monitor is view-only (replay, or no mission given)"})
            return
        try:
            length = int(headers.get("content-length", "0"))
        except ValueError:
            length = -1
        if not 0 < length <= MAX_BODY_BYTES:
            await self._send_json(writer, 413, {"error": f"a command is 1 to {MAX_BODY_BYTES} bytes"})
            return
        raw = await reader.readexactly(length)
        try:
            payload = check_command(json.loads(raw), self.info.mission)
        except ValueError as err:
            await self._send_json(writer, 400, {"error": str(err)})
            return
        try:
            ack = await self.forward(payload)
        except Exception as err:  # noqa: BLE001 - a broker problem is the answer, not a crash of the server
            await self._send_json(writer, 502, {"error": f"could not publish: {err}"})
            return
        if ack is None:
            await self._send_json(writer, 504, {"error": "no vehicle acknowledged the command: is fly running with "
                                                "--mqtt, and may this monitor's broker user publish commands?"})
            return
        await self._send_json(writer, 200, {"ack": ack})

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, status: int, body: bytes, ctype: str) -> None:
        reason = {200: "OK", 400: "Bad Request", 403: "Forbidden", 404: "Not Found", 413: "Payload Too Large",
                  421: "Misdirected Request", 502: "Bad Gateway", 504: "Gateway Timeout"}.get(status, "")
        writer.write(f"HTTP/1.1 {status} {reason}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
                     f"Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\n"
                     f"Content-Security-Policy: default-src 'self'\r\nConnection: close\r\n\r\n".encode() + body)
        await writer.drain()

    async def _send_json(self, writer: asyncio.StreamWriter, status: int, obj: Any) -> None:
        await self._send(writer, status, json.dumps(obj).encode(), "application/json")
