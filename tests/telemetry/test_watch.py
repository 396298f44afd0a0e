"""``swarmctl.telemetry.watch`` against a real broker: one mission's topics only, and a watch that outlives a
broker restart."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import aiomqtt
import pytest

from swarmctl.telemetry.mqtt import BrokerError, client_kwargs
from swarmctl.telemetry.watch import SwarmView, watch_swarm, watch_topic

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt


async def _publish(broker: Broker, mission: str, seq: int) -> None:
    async with aiomqtt.Client(**client_kwargs(broker.cfg("vehicle")), timeout=2.0) as client:
        await client.publish(f"swarmctl/swarm/{mission}/swarm", json.dumps({"seq": seq}))


async def _publish_until(broker: Broker, mission: str, seq: int, done: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Publish a swarm status until ``done()``: the watch may not be subscribed yet, and QoS 0 is not kept."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, f"the watch never saw seq {seq} of {mission}"
        try:
            await _publish(broker, mission, seq)
        except aiomqtt.MqttError:
            pass  # the broker is still coming back
        await asyncio.sleep(0.1)


async def test_watch_keeps_to_its_mission_and_survives_a_broker_restart(broker: Broker) -> None:
    cfg = broker.cfg("monitor")
    assert watch_topic(cfg, "tri") == "swarmctl/swarm/tri/#" and watch_topic(cfg, None) == "swarmctl/swarm/+/#"
    view = SwarmView(cfg.prefix)
    links: list[str | None] = []
    task = asyncio.create_task(watch_swarm(cfg, "tri", duration_s=30.0, view=view,
                                           on_tick=lambda v: links.append(v.link_error), tick_s=0.05, retry_s=0.2))
    try:
        await _publish_until(broker, "tri", 1, lambda: view.messages > 0)
        await _publish(broker, "other", 1)  # not the watched mission: the subscription keeps it out
        await asyncio.to_thread(broker.kill)
        deadline = time.monotonic() + 10.0
        while view.link_error is None:
            assert time.monotonic() < deadline, "the watch did not notice the broker going away"
            await asyncio.sleep(0.05)
        await asyncio.to_thread(broker.start)

        def back() -> bool:
            swarm = view.missions["tri"].swarm
            return swarm is not None and swarm["seq"] == 2

        await _publish_until(broker, "tri", 2, back)
        assert view.link_error is None and not task.done()
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    assert set(view.missions) == {"tri"} and view.unreadable == 0
    assert None in links and any(links)  # ticks while connected, and at least one while the broker was gone


async def test_watch_raises_when_the_first_connection_is_refused(broker: Broker) -> None:
    with pytest.raises(BrokerError, match="refused the connection"):
        await watch_swarm(broker.cfg("monitor", "bad-password"), duration_s=2.0)
