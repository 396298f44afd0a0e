"""mqtts:// with a CA and a client certificate, against a real TLS-only mosquitto that requires one."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

import aiomqtt
import pytest

from swarmctl.telemetry.mqtt import MqttSink, client_kwargs, parse_mqtt_url

if TYPE_CHECKING:
    from .conftest import Broker, Pki

pytestmark = pytest.mark.mqtt


def _url(broker: Broker, user: str) -> str:
    return broker.url(user, scheme="mqtts")


async def test_sink_over_tls_with_client_certificate(tls_broker: Broker, pki: Pki, subscribe) -> None:
    monitor = parse_mqtt_url(_url(tls_broker, "monitor"), ca=pki.ca, cert=pki.client_cert, key=pki.client_key, env={})
    col = await subscribe(monitor, "swarmctl/#")
    cfg = parse_mqtt_url(_url(tls_broker, "vehicle"), ca=pki.ca, cert=pki.client_cert, key=pki.client_key, env={})
    sink = MqttSink(cfg, "tri", role="fly").start()
    try:
        assert sink.wait_connected(5.0), sink.stats()
        sink.training_progress({"stage": 2, "episode": 3})
        await col.wait_for(lambda ms: any(t.endswith("/training") for t, _, _ in ms))
    finally:
        sink.close()
    assert col.on("/training")[0]["stage"] == 2


@pytest.mark.parametrize("case", ["no client certificate", "untrusted CA", "plain mqtt"])
async def test_tls_misconfigurations_cannot_connect(tls_broker: Broker, pki: Pki, case: str) -> None:
    url = _url(tls_broker, "vehicle")
    if case == "no client certificate":
        cfg = parse_mqtt_url(url, ca=pki.ca, env={})
    elif case == "untrusted CA":
        cfg = parse_mqtt_url(url, ca=pki.other_ca, cert=pki.client_cert, key=pki.client_key, env={})
    else:
        cfg = parse_mqtt_url(url.replace("mqtts://", "mqtt://"), env={})
    with pytest.raises(aiomqtt.MqttError):
        async with asyncio.timeout(10):
            async with aiomqtt.Client(**client_kwargs(cfg), timeout=0.5):
                pass
