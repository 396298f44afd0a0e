"""Against a real mosquitto: messages arrive and match their schemas; status and last will; credentials; ACL."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from typing import TYPE_CHECKING

import aiomqtt
import jsonschema
import numpy as np
import pytest
from aiomqtt.exceptions import MqttConnectError

from swarmctl.errors import MissionError
from swarmctl.telemetry.commands import CommandVerifier, sign_command
from swarmctl.telemetry.mqtt import BrokerError, MqttSink, client_kwargs
from swarmctl.telemetry.schemas import SCHEMAS

if TYPE_CHECKING:
    from .conftest import Broker

SECRET = b"test-secret-0123456789abcdef"

pytestmark = pytest.mark.mqtt


async def test_messages_arrive_and_match_the_schemas(broker: Broker, subscribe) -> None:
    col = await subscribe(broker.cfg("monitor"), "swarmctl/#")
    sink = MqttSink(broker.cfg("vehicle"), "tri", role="fly", rate_hz=50.0).start()
    try:
        assert sink.wait_connected(5.0), sink.stats()
        for step in range(5):
            t = step * 0.3
            for i in range(3):
                sink.drone_state(
                    i,
                    {
                        "time_s": t,
                        "pos_m": np.array([i, -t, 5.0]),
                        "vel_m_s": np.array([0.5, 0.0, 0.0]),
                        "mode": "GUIDED",
                        "armed": True,
                        "battery": 90.0,
                        "link_age_s": 0.05,
                    },
                )
            sink.swarm_status({"time_s": t, "formation_error_m": 2.0 - t, "min_separation_m": 1.7, "verdict": "ok"})
            await asyncio.sleep(0.03)
        sink.training_progress({"stage": 0, "threshold_m": 3.0, "episode": 10, "success_rate": 0.4, "mean_reward": -5})
        await col.wait_for(lambda ms: len([m for m in ms if m[0].endswith("/state")]) >= 15 and any(
            m[0].endswith("/training") for m in ms))
    finally:
        sink.close()
    await col.wait_for(lambda ms: any(m[0].endswith("/status") and m[1]["state"] == "offline" for m in ms))

    by_type = {"drone state": "/state", "swarm status": "/swarm", "training progress": "/training",
               "publisher status": "/status"}
    for name, suffix in by_type.items():
        received = col.on(suffix)
        assert received, f"no {name} message arrived"
        for body in received:
            jsonschema.validate(body, SCHEMAS[name])
    topics = {t for t, _, _ in col.messages}
    assert {f"swarmctl/swarm/tri/drone/{i}/state" for i in range(3)} <= topics
    states = [b for b in col.on("/drone/1/state")]
    assert [s["time_s"] for s in states] == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.2])
    assert states[-1]["pos_m"] == pytest.approx([1.0, -1.2, 5.0]) and states[-1]["mode"] == "GUIDED"
    assert [s["state"] for s in col.on("/status")] == ["online", "offline"]
    assert col.on("/status")[-1]["reason"] == "closed"
    assert sink.stats().dropped == 0 and sink.stats().sent == 21  # 15 states, 5 swarm, 1 training


async def test_status_is_retained_for_late_subscribers(broker: Broker, subscribe) -> None:
    sink = MqttSink(broker.cfg("vehicle"), "tri", role="train").start()
    try:
        assert sink.wait_connected(5.0)
        await asyncio.sleep(0.2)
        col = await subscribe(broker.cfg("monitor"), "swarmctl/swarm/tri/status")
        await col.wait_for(lambda ms: len(ms) >= 1)
        topic, body, retained = col.messages[0]
        assert retained and body["state"] == "online" and body["role"] == "train"
        jsonschema.validate(body, SCHEMAS["publisher status"])
    finally:
        sink.close()


async def test_last_will_says_offline_when_the_publisher_dies(broker: Broker, subscribe) -> None:
    col = await subscribe(broker.cfg("monitor"), "swarmctl/swarm/willtest/status")
    code = (
        "import sys, time\n"
        "from swarmctl.telemetry.mqtt import open_mqtt_sink\n"
        f"s = open_mqtt_sink({broker.url('vehicle')!r}, 'willtest', role='fly', keepalive_s=2)\n"
        "assert s.wait_connected(10)\n"
        "print('up', flush=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"up", proc.stderr.read()
        await col.wait_for(lambda ms: any(b["state"] == "online" for _, b, _ in ms))
        os.kill(proc.pid, signal.SIGKILL)  # no clean close: the broker must send the will
        proc.wait(5)
        await col.wait_for(lambda ms: ms[-1][1]["state"] == "offline", timeout_s=10.0)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
    will = col.messages[-1][1]
    assert will["reason"] == "lost" and will["role"] == "fly"
    jsonschema.validate(will, SCHEMAS["publisher status"])


@pytest.mark.parametrize(("user", "password"), [("vehicle", "wrong"), ("nobody", "x"), (None, None)])
async def test_wrong_credentials_cannot_connect(broker: Broker, user, password) -> None:
    with pytest.raises(MqttConnectError):
        async with aiomqtt.Client(**client_kwargs(broker.cfg(user, password)), timeout=5.0):
            pass


def test_sink_with_wrong_password_is_a_user_error(broker: Broker) -> None:
    from swarmctl.cli.mqtt_options import open_sink_from_options

    with pytest.raises(BrokerError, match=r"127.0.0.1:\d+/swarmctl refused the connection: (Not authorized|Bad user name or password) \(reason code \d+\)") as err:
        open_sink_from_options(broker.url("vehicle", "wrong"), mission_name="tri", role="fly")
    assert "wrong" not in str(err.value)  # never print the password


def test_sink_bad_url_names_the_flag() -> None:
    from swarmctl.cli.mqtt_options import open_sink_from_options

    with pytest.raises(MissionError, match="^--mqtt 'tcp://x'"):
        open_sink_from_options("tcp://x", mission_name="tri", role="fly")


async def test_acl_only_the_operator_may_publish_commands(broker: Broker, subscribe) -> None:
    col = await subscribe(broker.cfg("vehicle"), "swarmctl/swarm/tri/cmd")
    forged_by_vehicle = sign_command("land", "tri", SECRET, now_s=time.time(), operator="vehicle")
    by_monitor = sign_command("abort", "tri", SECRET, now_s=time.time(), operator="monitor")
    by_operator = sign_command("hold", "tri", SECRET, now_s=time.time(), operator="op")
    for user, payload in (("vehicle", forged_by_vehicle), ("monitor", by_monitor), ("operator", by_operator)):
        async with aiomqtt.Client(**client_kwargs(broker.cfg(user)), timeout=5.0) as client:
            await client.publish("swarmctl/swarm/tri/cmd", payload, qos=1)  # PUBACK: the broker has handled it
    await col.wait_for(lambda ms: len(ms) >= 1)
    await asyncio.sleep(0.2)
    operators = [body["operator"] for _, body, _ in col.messages]
    assert operators == ["op"]  # the broker dropped the vehicle's and the monitor's
    CommandVerifier(SECRET, "tri").verify(json.dumps(col.messages[0][1]), now_s=time.time())


async def test_acl_monitor_cannot_publish_telemetry(broker: Broker, subscribe) -> None:
    col = await subscribe(broker.cfg("operator"), "swarmctl/#")
    fake = MqttSink(broker.cfg("monitor"), "tri", role="fake").start()
    real = MqttSink(broker.cfg("vehicle"), "tri", role="real").start()
    try:
        assert fake.wait_connected(5.0) and real.wait_connected(5.0)
        fake.training_progress({"stage": 9, "episode": 1})
        await asyncio.sleep(0.2)
        real.training_progress({"stage": 1, "episode": 2})
        await col.wait_for(lambda ms: any(t.endswith("/training") for t, _, _ in ms))
    finally:
        fake.close()
        real.close()
    assert [b["stage"] for b in col.on("/training")] == [1]
    assert {b["role"] for b in col.on("/status")} == {"real"}


async def test_sink_as_a_task_in_an_existing_loop(broker: Broker, subscribe) -> None:
    col = await subscribe(broker.cfg("monitor"), "swarmctl/swarm/tri/#")
    sink = MqttSink(broker.cfg("vehicle"), "tri", role="fly")
    task = asyncio.create_task(sink.run())
    async with asyncio.timeout(5.0):
        while not sink.stats().connected:
            await asyncio.sleep(0.01)
    sink.swarm_status({"time_s": 1.0, "verdict": "hold"})
    sink.close()
    await asyncio.wait_for(task, 5.0)
    await col.wait_for(lambda ms: any(t.endswith("/status") and b["state"] == "offline" for t, b, _ in ms))
    assert [b["verdict"] for b in col.on("/swarm")] == ["hold"]  # flushed before the offline status
    assert [t.rsplit("/", 1)[1] for t, _, _ in col.messages] == ["status", "swarm", "status"]
