"""Peer states over MQTT for onboard agents (``swarmctl agent``): who else is flying, where, and how old that is.

Every agent publishes its own drone state through an ``MqttSink`` on the per-drone topic that ``swarmctl fly``
uses (``<prefix>/swarm/<mission>/drone/<id>/state``, the drone-state schema), with three fields in ``extra``:
``sample_unix_s`` (the wall-clock time its vehicle's position sample arrived, Unix seconds), ``phase`` (what the
agent is doing: ``ground``, ``takeoff``, ``ready``, ``policy``, ``hold``, ``landing``) and ``agent: true``.
``PeerListener`` subscribes to ``drone/+/state`` of the mission and keeps the newest state of every other drone.

The age of a peer's state is ``now - sample_unix_s`` on the wall clock (docs/onboard.md: clocks): the same clock
for agents on one machine (SITL), NTP/GPS-disciplined clocks on real drones. ``connected`` is False from the
moment the broker connection drops until it is back; the agent's safety monitor treats every peer as a lost
link then.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from swarmctl.telemetry.mqtt import (
    CONNECT_TIMEOUT_S,
    RECONNECT_BACKOFF_MAX_S,
    MqttConfig,
    client_kwargs,
    describe_connect_error,
    raise_if_cancelling,
)
from swarmctl.telemetry.schemas import SCHEMA_VERSION

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class PeerState:
    """The newest state one peer published (mission frame)."""

    drone_id: int
    pos_m: tuple[float, float]
    """Horizontal position (x east, y north), metres."""
    alt_m: float
    """Altitude in the mission frame, metres (NaN: not published)."""
    vel_m_s: tuple[float, float]
    """Horizontal velocity, m/s."""
    sample_unix_s: float
    """When the peer's vehicle sample arrived at the peer, Unix seconds (its wall clock)."""
    phase: str | None
    """The peer agent's phase (see the module docstring), or None."""
    received_unix_s: float
    """When this listener received it (its wall clock)."""
    cmd_m_s: tuple[float, float] | None = None
    """The velocity command the peer last sent its autopilot (after its monitor), m/s; None: not published."""


def parse_peer_state(payload: bytes | str, mission: str, own_id: int, received_unix_s: float) -> PeerState | None:
    """A peer's state from a drone-state message, or None when it is not one (another mission, this drone's own,
    malformed, no position or no sample time). Never raises."""
    try:
        msg = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(msg, dict) or msg.get("v") != SCHEMA_VERSION or msg.get("mission") != mission:
        return None
    drone_id, pos, vel = msg.get("drone_id"), msg.get("pos_m"), msg.get("vel_m_s")
    raw_extra = msg.get("extra")
    extra: dict[str, Any] = raw_extra if isinstance(raw_extra, dict) else {}
    sample = extra.get("sample_unix_s")
    if not isinstance(drone_id, int) or isinstance(drone_id, bool) or drone_id < 0 or drone_id == own_id:
        return None

    def vec(v: Any) -> list[float] | None:
        if not isinstance(v, list) or len(v) < 2:
            return None
        if not all(isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c) for c in v):
            return None
        return [float(c) for c in v]

    p, u = vec(pos), vec(vel)
    if p is None or not isinstance(sample, int | float) or isinstance(sample, bool) or not math.isfinite(sample):
        return None
    phase = extra.get("phase")
    c = vec(extra.get("cmd_m_s"))
    return PeerState(
        drone_id=drone_id,
        pos_m=(p[0], p[1]),
        alt_m=p[2] if len(p) > 2 else math.nan,
        vel_m_s=(u[0], u[1]) if u is not None else (0.0, 0.0),
        sample_unix_s=float(sample),
        phase=phase if isinstance(phase, str) else None,
        received_unix_s=received_unix_s,
        cmd_m_s=(c[0], c[1]) if c is not None else None,
    )


class PeerListener:
    """Subscribes to every drone state of a mission and keeps each peer's newest one; ``run()`` as a task.

    Args:
        cfg: broker settings (the vehicle user may read drone states: ``example_acl``).
        mission: the mission name.
        own_id: this agent's drone id (its own messages are skipped).
        clock: wall clock, Unix seconds (injectable for tests).
        backoff_initial_s, backoff_max_s: reconnect delays.
        keepalive_s: MQTT keepalive: a silently dead broker is noticed within about 1.5 times this.
    """

    def __init__(self, cfg: MqttConfig, mission: str, own_id: int, *, clock: Callable[[], float] = time.time,
                 backoff_initial_s: float = 0.25, backoff_max_s: float = RECONNECT_BACKOFF_MAX_S,
                 keepalive_s: int = 2) -> None:
        self.cfg = cfg
        self.mission = mission
        self.own_id = own_id
        self._clock = clock
        self._backoff = (backoff_initial_s, backoff_max_s)
        self._keepalive_s = keepalive_s
        self._peers: dict[int, PeerState] = {}
        self.connected = False
        self.connects = 0
        self.disconnects = 0
        self.last_error: str | None = None
        self.subscribed = asyncio.Event()

    def latest(self) -> Mapping[int, PeerState]:
        """Every peer's newest state (a copy)."""
        return dict(self._peers)

    def offer(self, payload: bytes | str) -> PeerState | None:
        """Take one message (what ``run`` does with each); returns the peer state it gave, if any."""
        state = parse_peer_state(payload, self.mission, self.own_id, self._clock())
        if state is not None:
            old = self._peers.get(state.drone_id)
            if old is None or state.sample_unix_s >= old.sample_unix_s:  # QoS 0 may reorder: keep the newest
                self._peers[state.drone_id] = state
        return state

    async def run(self) -> None:
        """Connect, subscribe, keep the peers' states, reconnect with backoff; never raises for broker trouble."""
        import aiomqtt

        topic = f"{self.cfg.topics(self.mission).base}/drone/+/state"
        delay_s = self._backoff[0]
        while True:
            try:
                async with aiomqtt.Client(**client_kwargs(self.cfg), keepalive=self._keepalive_s,
                                          timeout=CONNECT_TIMEOUT_S) as client:
                    await client.subscribe(topic, qos=0)
                    self.connected = True
                    self.connects += 1
                    self.subscribed.set()
                    delay_s = self._backoff[0]
                    if self.connects > 1:
                        log.warning("peers: reconnected to %s", self.cfg.redacted_url())
                    async for message in client.messages:
                        payload = message.payload if isinstance(message.payload, bytes | str) else b""
                        self.offer(payload)
            except aiomqtt.MqttError as err:
                raise_if_cancelling(err)
                self.last_error = describe_connect_error(err, self.cfg)
                if self.connected:
                    self.disconnects += 1
                    log.warning("peers: lost the broker (%s); retrying", self.last_error)
            finally:
                self.connected = False
                self.subscribed.clear()
            await asyncio.sleep(delay_s)
            delay_s = min(delay_s * 2.0, self._backoff[1])
