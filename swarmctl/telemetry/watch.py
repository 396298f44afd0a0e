"""Reading swarms back from the broker: what ``swarmctl monitor`` shows.

``SwarmView`` keeps the newest message of every kind, per mission, from the topics under ``<prefix>/swarm/``
(the layout of docs/mqtt.md). ``watch_swarm`` subscribes, feeds the view every message, and reconnects when
the broker goes away after the first connection; rendering the view is the caller's business.

aiomqtt is imported only inside ``watch_swarm``, so importing this module stays cheap.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time
from collections.abc import Callable
from typing import Any

from swarmctl.telemetry.mqtt import MqttConfig, client_kwargs, connect_failure


@dataclasses.dataclass
class MissionView:
    """The newest message of each kind seen for one mission (the parsed JSON objects)."""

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


class SwarmView:
    """The newest message of every kind, per mission, from topics under ``<prefix>/swarm/``.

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
            view.status = body
        elif rest == ["swarm"]:
            view.swarm = body
        elif rest == ["training"]:
            view.training = body
        elif rest == ["ack"]:
            view.last_ack = body
        elif rest == ["cmd"]:
            view.last_cmd_kind = str(body.get("kind"))
        elif len(rest) == 3 and rest[0] == "drone" and rest[2] == "state" and rest[1].isdigit():
            view.drones[int(rest[1])] = body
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
            if not connected_once:
                raise connect_failure(err, cfg) from None
            view.link_error = str(err)
            if on_tick is not None:
                on_tick(view)
            await asyncio.sleep(retry_s)
    return view
