"""Reading swarms back from the broker: what ``swarmctl monitor`` shows.

``SwarmView`` keeps the newest message of every kind, per mission, from the topics under ``<prefix>/swarm/``
(the layout of docs/mqtt.md), and the current flight's trails, plot history and trips; it drops a flight's
state when the next flight starts. ``is_stale`` and ``armed_now`` say what a monitor may still show as
current (docs/monitor.md). ``watch_swarm`` subscribes, feeds the view every message, and reconnects when the
broker goes away after the first connection; rendering the view is the caller's business (the terminal
table in ``swarmctl.cli.monitor_cmd``, the web map in ``swarmctl.telemetry.web``).

aiomqtt is imported only inside ``watch_swarm``, so importing this module stays cheap.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import math
import time
from collections.abc import Callable
from typing import Any

from swarmctl.telemetry.mqtt import MqttConfig, client_kwargs, connect_failure, raise_if_cancelling

STALE_AFTER_S = 1.0
"""A drone state or swarm status older than this (seconds, by its ``stamp_unix_s``) is stale: at the default
5 Hz that is five messages missed. A monitor marks it, and never shows a stale ``armed`` as a fact."""

TRAIL_POINTS = 150
"""Positions kept per drone for the web map's trail (30 s at 5 Hz)."""

HISTORY_POINTS = 1500
"""Swarm-status samples kept per flight for the formation-error and separation plots (5 min at 5 Hz)."""

PHASES = ("takeoff", "transit", "control", "hold", "land", "landed")
"""The phases ``fly`` publishes in its swarm status, in flight order."""


@dataclasses.dataclass
class MissionView:
    """What a monitor shows of one mission: the newest message of each kind, and the current flight's history.

    Everything that belongs to one flight (drone states, the swarm status, trails, the plots' history, the
    trips) is dropped when a new flight starts: a swarm status with a new ``flight_id``, or a publisher coming
    online with a new client id. So a monitor never shows a previous flight's numbers as the current ones.
    """

    status: dict[str, Any] | None = None
    """The retained online/offline message."""
    drones: dict[int, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """Newest state per drone id."""
    swarm: dict[str, Any] | None = None
    """Newest swarm status."""
    training: dict[str, Any] | None = None
    """Newest training (or evaluation) progress."""
    last_ack: dict[str, Any] | None = None
    """Newest command acknowledgement."""
    last_cmd_kind: str | None = None
    """Kind of the newest operator command seen on the ``cmd`` topic."""
    flight_id: str | None = None
    """The current flight's id (from its swarm status), None before one is known."""
    flights: int = 0
    """New flights (or publisher runs) seen, after the first: how often per-flight state was dropped."""
    trails: dict[int, collections.deque[tuple[float, float]]] = dataclasses.field(default_factory=dict)
    """Per drone, its recent (x, y) positions in the mission frame, metres."""
    history: collections.deque[tuple[float, float | None, float | None]] = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=HISTORY_POINTS))
    """(stamp_unix_s, formation_error_m, min_separation_m) of this flight's swarm statuses."""
    trips: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    """The safety monitor's trips seen this flight, each once per (monitor, reason), oldest first."""

    @property
    def phase(self) -> str | None:
        """The flight phase from the newest swarm status (takeoff, transit, control, hold, land, landed)."""
        return None if self.swarm is None else self.swarm.get("phase")

    @property
    def step(self) -> int | None:
        """The control step counter from the newest swarm status."""
        return None if self.swarm is None else self.swarm.get("step")

    def new_flight(self) -> None:
        """Drop everything that belongs to the flight before."""
        self.drones.clear()
        self.swarm = None
        self.trails.clear()
        self.history.clear()
        self.trips.clear()
        self.flight_id = None
        self.flights += 1

    def take_status(self, body: dict[str, Any]) -> None:
        old = self.status
        if (body.get("state") == "online" and old is not None
                and body.get("client_id") != old.get("client_id") and (self.drones or self.swarm)):
            self.new_flight()  # a new publisher run: what the last one said is history
        self.status = body

    def take_swarm(self, body: dict[str, Any]) -> None:
        fid = body.get("flight_id")
        if isinstance(fid, str) and fid != self.flight_id:
            if self.flight_id is not None or self.swarm is not None:
                self.new_flight()
            self.flight_id = fid
        self.swarm = body
        stamp = body.get("stamp_unix_s")
        if isinstance(stamp, int | float):
            self.history.append((float(stamp), _finite(body.get("formation_error_m")),
                                 _finite(body.get("min_separation_m"))))
        verdict = body.get("verdict")
        if isinstance(verdict, dict):
            for trip in verdict.get("trips") or []:
                if not isinstance(trip, dict):
                    continue
                key = (trip.get("monitor"), trip.get("reason"))
                if all((t.get("monitor"), t.get("reason")) != key for t in self.trips):
                    self.trips.append({**trip, "stamp_unix_s": stamp, "step": body.get("step")})

    def take_drone(self, drone_id: int, body: dict[str, Any]) -> None:
        self.drones[drone_id] = body
        pos = body.get("pos_m")
        if isinstance(pos, list) and len(pos) >= 2 and all(isinstance(c, int | float) for c in pos[:2]):
            trail = self.trails.setdefault(drone_id, collections.deque(maxlen=TRAIL_POINTS))
            trail.append((float(pos[0]), float(pos[1])))

    def publisher_offline(self) -> bool:
        """Whether the retained status says the publisher is gone (closed or lost)."""
        return self.status is not None and self.status.get("state") == "offline"


def message_age_s(body: dict[str, Any] | None, now_unix_s: float) -> float | None:
    """Seconds since a telemetry message was queued (its ``stamp_unix_s``); None without a stamp."""
    stamp = None if body is None else body.get("stamp_unix_s")
    return now_unix_s - stamp if isinstance(stamp, int | float) and not isinstance(stamp, bool) else None


def is_stale(body: dict[str, Any] | None, now_unix_s: float, stale_after_s: float = STALE_AFTER_S) -> bool:
    """Whether a message is older than ``stale_after_s`` (a message without a stamp is stale)."""
    age = message_age_s(body, now_unix_s)
    return age is None or age > stale_after_s


def armed_now(body: dict[str, Any], now_unix_s: float, stale_after_s: float = STALE_AFTER_S) -> bool | None:
    """A drone's armed state as a monitor may state it: None (unknown) when the message is stale."""
    armed = body.get("armed")
    if not isinstance(armed, bool) or is_stale(body, now_unix_s, stale_after_s):
        return None
    return armed


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) else None


class SwarmView:
    """What a monitor shows, per mission, from topics under ``<prefix>/swarm/``.

    Args:
        prefix: The broker URL's topic prefix.
    """

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.missions: dict[str, MissionView] = {}
        """Per mission (its topic level)."""
        self.messages = 0
        """Messages taken into the view."""
        self.unreadable = 0
        """Messages on a known prefix that were not a JSON object on a usable topic."""
        self.link_error: str | None = None
        """Why the connection was lost while reconnecting; None while connected (or not yet connected)."""

    def update(self, topic: str, payload: bytes | str) -> None:
        """Take one message; unreadable ones are counted and ignored, unknown topics skipped."""
        head = f"{self.prefix}/swarm/"
        if not topic.startswith(head):
            return
        parts = topic[len(head) :].split("/")
        try:
            body = json.loads(payload)
        except (ValueError, UnicodeDecodeError):
            self.unreadable += 1
            return
        if not isinstance(body, dict) or len(parts) < 2:
            self.unreadable += 1
            return
        self.messages += 1
        view = self.missions.setdefault(parts[0], MissionView())
        rest = parts[1:]
        if rest == ["status"]:
            view.take_status(body)
        elif rest == ["swarm"]:
            view.take_swarm(body)
        elif rest == ["training"]:
            view.training = body
        elif rest == ["ack"]:
            view.last_ack = body
        elif rest == ["cmd"]:
            view.last_cmd_kind = str(body.get("kind"))
        elif len(rest) == 3 and rest[0] == "drone" and rest[2] == "state" and rest[1].isdigit():
            view.take_drone(int(rest[1]), body)
        else:
            self.messages -= 1


def watch_topic(cfg: MqttConfig, mission: str | None) -> str:
    """The subscription: everything under one mission's topics, or under every mission's (``+``)."""
    return f"{cfg.topics(mission).base}/#" if mission else f"{cfg.prefix}/swarm/+/#"


async def watch_swarm(
    cfg: MqttConfig,
    mission: str | None = None,
    *,
    duration_s: float = 0.0,
    view: SwarmView | None = None,
    on_tick: Callable[[SwarmView], None] | None = None,
    tick_s: float = 0.25,
    retry_s: float = 1.0,
) -> SwarmView:
    """Subscribe to ``watch_topic(cfg, mission)`` and feed every message to a ``SwarmView`` until the end.

    Args:
        cfg: Broker connection settings (a user that may read the prefix).
        mission: Only this mission (its name); None watches every mission under the prefix.
        duration_s: Stop after this many seconds; 0 or less runs until cancelled.
        view: The view to feed (a new one by default); pass one to show it before the first message.
        on_tick: Called with the view every ``tick_s`` while connected and once when the connection is lost
            (a live display redraws from it).
        tick_s: Longest time between two ``on_tick`` calls while connected, seconds.
        retry_s: Wait before reconnecting after the connection was lost, seconds.

    Returns:
        The view, when ``duration_s`` has passed.

    Raises:
        BrokerError: the first connection failed (refused or unreachable). Losing the broker later is not an
            error: ``view.link_error`` says why, and the watch reconnects.
    """
    import aiomqtt

    view = SwarmView(cfg.prefix) if view is None else view
    topic = watch_topic(cfg, mission)
    deadline = time.monotonic() + duration_s if duration_s > 0 else None
    connected_once = False
    while deadline is None or time.monotonic() < deadline:
        try:
            async with aiomqtt.Client(**client_kwargs(cfg), timeout=5.0) as client:
                await client.subscribe(topic, qos=0)
                connected_once = True
                view.link_error = None
                while deadline is None or time.monotonic() < deadline:
                    wait_s = tick_s if deadline is None else min(tick_s, max(deadline - time.monotonic(), 0.0))
                    try:
                        async with asyncio.timeout(wait_s):
                            async for message in client.messages:
                                view.update(str(message.topic), message.payload)
                    except TimeoutError:
                        pass
                    if on_tick is not None:
                        on_tick(view)
        except aiomqtt.MqttError as err:
            raise_if_cancelling(err)
            if not connected_once:
                raise connect_failure(err, cfg) from None
            view.link_error = str(err)
            if on_tick is not None:
                on_tick(view)
            await asyncio.sleep(retry_s)
    return view
