"""Operator commands through a real broker: only authentic, fresh, new commands come out of command_stream;
every message is acknowledged with its verdict; the stream survives a broker restart; the CLI sends them."""

from __future__ import annotations

import asyncio
import json
import time
from typing import TYPE_CHECKING

import aiomqtt
import jsonschema
import pytest
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.telemetry.commands import (
    CommandVerifier,
    OperatorCommand,
    canonical_bytes,
    command_stream,
    sign_command,
)
from swarmctl.telemetry.mqtt import client_kwargs
from swarmctl.telemetry.schemas import ACK_SCHEMA

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt

SECRET = b"test-secret-0123456789abcdef"
CMD = "swarmctl/swarm/tri/cmd"


class Listener:
    """command_stream running as a task, as the flight runtime would run it."""

    def __init__(self, broker: Broker) -> None:
        self.accepted: list[OperatorCommand] = []
        self.subscribed = asyncio.Event()
        self.verifier = CommandVerifier(SECRET, "tri", window_s=10.0)
        self._cfg = broker.cfg("vehicle")
        self.task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        stream = command_stream(self._cfg, self.verifier, backoff_initial_s=0.05, backoff_max_s=0.2,
                                on_subscribed=self.subscribed.set)
        async for cmd in stream:
            self.accepted.append(cmd)

    async def stop(self) -> None:
        self.task.cancel()
        await asyncio.gather(self.task, return_exceptions=True)


async def _publish(broker: Broker, *payloads: bytes | str, user: str = "operator") -> None:
    async with aiomqtt.Client(**client_kwargs(broker.cfg(user)), timeout=5.0) as client:
        for p in payloads:
            await client.publish(CMD, p, qos=1)


def _signed_unknown_kind() -> str:
    import hashlib
    import hmac

    fields = json.loads(sign_command("hold", "tri", SECRET, now_s=time.time()))
    fields["kind"] = "selfdestruct"
    fields["hmac"] = hmac.new(SECRET, canonical_bytes(fields), hashlib.sha256).hexdigest()
    return json.dumps(fields)


async def test_only_authentic_fresh_new_commands_are_yielded(broker: Broker, subscribe) -> None:
    acks = await subscribe(broker.cfg("operator"), "swarmctl/swarm/tri/ack")
    listener = Listener(broker)
    try:
        await asyncio.wait_for(listener.subscribed.wait(), 5.0)
        now = time.time()
        hold = sign_command("hold", "tri", SECRET, now_s=now, operator="alice")
        await _publish(
            broker,
            hold,
            hold,  # replay
            sign_command("land", "tri", b"guessed-secret-guessed-secret", now_s=now),  # no secret
            sign_command("abort", "tri", SECRET, now_s=now - 60.0),  # stale
            sign_command("rtl", "other-mission", SECRET, now_s=now),
            "{not json",
            _signed_unknown_kind(),
            sign_command("land", "tri", SECRET, now_s=now, operator="bob"),
        )
        await acks.wait_for(lambda ms: len(ms) >= 8)
        # The stream acknowledges a command before it yields it: the last ack can arrive first.
        async with asyncio.timeout(5.0):
            while len(listener.accepted) < 2:
                await asyncio.sleep(0.02)
    finally:
        await listener.stop()
    assert [(c.kind, c.operator) for c in listener.accepted] == [("hold", "alice"), ("land", "bob")]
    bodies = [b for _, b, _ in acks.messages]
    for b in bodies:
        jsonschema.validate(b, ACK_SCHEMA)
    assert [b["reason"] for b in bodies] == [
        "accepted",
        "replayed",
        "bad-signature",
        "stale",
        "wrong-mission",
        "malformed",
        "unknown-kind",
        "accepted",
    ]
    assert [b["accepted"] for b in bodies] == [True] + [False] * 6 + [True]


async def test_command_stream_survives_a_broker_restart(broker: Broker) -> None:
    listener = Listener(broker)
    try:
        await asyncio.wait_for(listener.subscribed.wait(), 5.0)
        await _publish(broker, sign_command("hold", "tri", SECRET, now_s=time.time()))
        listener.subscribed.clear()
        broker.kill()
        await asyncio.sleep(0.3)
        broker.start()
        await asyncio.wait_for(listener.subscribed.wait(), 5.0)  # it came back and resubscribed by itself
        await _publish(broker, sign_command("resume", "tri", SECRET, now_s=time.time()))
        async with asyncio.timeout(5.0):
            while len(listener.accepted) < 2:
                await asyncio.sleep(0.02)
    finally:
        await listener.stop()
    assert [c.kind for c in listener.accepted] == ["hold", "resume"]


def _cli(args: list[str], secret: str) -> object:
    return CliRunner().invoke(app, args, env={"SWARMCTL_CMD_SECRET": secret, "SWARMCTL_MQTT_URL": ""})


async def test_mqtt_command_cli(broker: Broker) -> None:
    listener = Listener(broker)
    try:
        await asyncio.wait_for(listener.subscribed.wait(), 5.0)
        url = broker.url("operator")
        ok = await asyncio.to_thread(_cli, ["mqtt-command", "tri", "hold", "--mqtt", url], SECRET.decode())
        assert ok.exit_code == 0, ok.output
        assert "accepted: hold" in ok.output
        bad = await asyncio.to_thread(
            _cli, ["mqtt-command", "tri", "land", "--mqtt", url], "some-other-secret-value"
        )
        assert bad.exit_code == 1 and "the vehicle side rejected land: bad-signature" in bad.output
        nobody = await asyncio.to_thread(
            _cli, ["mqtt-command", "nobody", "land", "--mqtt", url, "--wait-s", "0.5"], SECRET.decode()
        )
        assert nobody.exit_code == 3 and "no vehicle acknowledged" in nobody.output
        wrong_pw = await asyncio.to_thread(
            _cli, ["mqtt-command", "tri", "land", "--mqtt", broker.url("operator", "nope")], SECRET.decode()
        )
        assert wrong_pw.exit_code == 3 and "refused the connection" in wrong_pw.output and "nope" not in wrong_pw.output
    finally:
        await listener.stop()
    assert [c.kind for c in listener.accepted] == ["hold"]


async def test_operator_commands_queue_for_the_flight_runtime(broker: Broker, capsys) -> None:
    from swarmctl.cli.mqtt_options import operator_commands
    from swarmctl.mission import mission_from_dict

    m = mission_from_dict(
        {"name": "tri", "drones": [{"start_m": [0, 0]}, {"start_m": [0, 3]}], "formation": {"targets_m": [[2, 2], [4, 4]]}},
        source="t",
    )
    async with operator_commands(None, m) as none:
        assert none is None
    async with operator_commands(broker.cfg("vehicle"), m, env={}) as none:
        assert none is None
    assert "operator commands over MQTT are off: SWARMCTL_CMD_SECRET is not set" in capsys.readouterr().err
    subscribed = asyncio.Event()
    env = {"SWARMCTL_CMD_SECRET": SECRET.decode()}
    async with operator_commands(broker.cfg("vehicle"), m, env=env, on_subscribed=subscribed.set) as queue:
        assert queue is not None
        await asyncio.wait_for(subscribed.wait(), 5.0)
        before_start = sign_command("land", "tri", SECRET, now_s=time.time() - 3.0)
        await _publish(broker, before_start, sign_command("abort", "tri", SECRET, now_s=time.time(), operator="op"))
        cmd = await asyncio.wait_for(queue.get(), 5.0)
    assert (cmd.kind, cmd.operator) == ("abort", "op")  # the one signed before the listener started was refused
    assert queue.empty()
