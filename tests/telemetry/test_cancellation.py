"""A cancelled MQTT loop ends, even when aiomqtt turns the cancellation into an MqttError.

aiomqtt 2.5's ``Client.__aexit__`` waits for the disconnect with the client's timeout; when that runs out (a slow
broker, a loaded machine) it raises ``MqttError("Operation timed out")`` in place of the task's
``CancelledError``. The reconnect loops catch ``MqttError`` to retry, so without
``swarmctl.telemetry.mqtt.raise_if_cancelling`` they swallowed the cancellation and ran on, and whoever cancelled
them waited for ever (seen once as a 300 s hang of tests/telemetry/test_command_stream.py in CI). The fake below
is a client with exactly that ``__aexit__``; no broker is involved.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import aiomqtt
import pytest

from swarmctl.telemetry.commands import CommandVerifier, command_stream
from swarmctl.telemetry.mqtt import parse_mqtt_url, raise_if_cancelling
from swarmctl.telemetry.peers import PeerListener


class SlowDisconnectClient:
    """An aiomqtt.Client whose disconnect outlasts its timeout: cancelled inside ``async with``, it raises
    ``MqttError`` instead of letting the ``CancelledError`` out. Subscribing works; no message ever arrives."""

    entered = 0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.messages = self._never()

    async def __aenter__(self) -> SlowDisconnectClient:
        if SlowDisconnectClient.entered:  # a loop that swallowed its cancellation comes back: end it, loudly
            raise AssertionError("the loop reconnected after it was cancelled (it swallowed the cancellation)")
        SlowDisconnectClient.entered += 1
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        if exc_type is asyncio.CancelledError:
            raise aiomqtt.MqttError("Operation timed out")

    async def subscribe(self, *args: Any, **kwargs: Any) -> None:
        return None

    async def publish(self, *args: Any, **kwargs: Any) -> None:
        return None

    @staticmethod
    async def _never() -> AsyncIterator[Any]:
        await asyncio.Event().wait()
        yield None  # pragma: no cover - never reached


@pytest.fixture
def slow_client(monkeypatch: pytest.MonkeyPatch) -> type[SlowDisconnectClient]:
    SlowDisconnectClient.entered = 0
    monkeypatch.setattr(aiomqtt, "Client", SlowDisconnectClient)
    return SlowDisconnectClient


CFG = parse_mqtt_url("mqtt://127.0.0.1:1")


async def _cancel_and_join(task: asyncio.Task[Any]) -> None:
    task.cancel()
    done, _ = await asyncio.wait({task}, timeout=2.0)
    assert task in done, "the cancelled loop did not end"
    if not task.cancelled():
        raise AssertionError(f"the loop ended with {task.exception()!r}, not cancelled")


async def test_cancelled_command_stream_ends(slow_client: type[SlowDisconnectClient]) -> None:
    subscribed = asyncio.Event()

    async def consume() -> None:
        verifier = CommandVerifier(b"test-secret-0123456789abcdef", "tri")
        async for _ in command_stream(CFG, verifier, backoff_initial_s=0.01, backoff_max_s=0.01,
                                      on_subscribed=subscribed.set):
            pass

    task = asyncio.create_task(consume())
    await asyncio.wait_for(subscribed.wait(), 2.0)
    await _cancel_and_join(task)
    assert slow_client.entered == 1  # it never reconnected


async def test_cancelled_peer_listener_ends(slow_client: type[SlowDisconnectClient]) -> None:
    peers = PeerListener(CFG, "tri", own_id=0, backoff_initial_s=0.01, backoff_max_s=0.01)
    task = asyncio.create_task(peers.run())
    await asyncio.wait_for(peers.subscribed.wait(), 2.0)
    await _cancel_and_join(task)
    assert slow_client.entered == 1


async def test_raise_if_cancelling_only_in_a_cancelled_task() -> None:
    raise_if_cancelling(aiomqtt.MqttError("x"))  # not cancelled: nothing happens
    seen: list[str] = []

    async def victim() -> None:
        try:
            await asyncio.Event().wait()
        except asyncio.CancelledError:
            try:
                raise aiomqtt.MqttError("Operation timed out")
            except aiomqtt.MqttError as err:
                seen.append("mqtt")
                raise_if_cancelling(err)
                seen.append("swallowed")  # pragma: no cover - the line above raises

    task = asyncio.create_task(victim())
    await asyncio.sleep(0)
    await _cancel_and_join(task)
    assert seen == ["mqtt"]
