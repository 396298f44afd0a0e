"""The ``--mqtt`` options every reporting command shares, and the one call that turns them into a sink.

Adding telemetry to a command::

    from swarmctl.cli.mqtt_options import MqttUrlOption, open_sink_from_options

    def train(mission: MissionFile, mqtt: MqttUrlOption = None) -> None:
        m = load_mission(mission)
        sink = open_sink_from_options(mqtt, mission=m, role="train")
        try:
            ...  # hand `sink` to whatever reports
        finally:
            sink.close()

TLS files come from ``--mqtt-ca/--mqtt-cert/--mqtt-key`` (add ``MqttCaOption`` etc. and pass them), from the
URL's query (``?ca=...``), or from ``$SWARMCTL_MQTT_CA/CERT/KEY``.

Operator commands for a flight (inside the flight's event loop)::

    async with operator_commands(sink_config(sink), m) as operator:   # None: no broker or no secret
        result = await fly(swarm, pol, opts, log, sink=sink, operator=operator)
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    import asyncio

    from swarmctl.mission import Mission
    from swarmctl.telemetry.mqtt import MqttConfig
    from swarmctl.telemetry.sink import TelemetrySink

_PANEL = "Telemetry (MQTT)"

MqttUrlOption = Annotated[
    str | None,
    typer.Option(
        "--mqtt",
        help="Publish telemetry to this broker: mqtt://user:pass@host:1883/prefix or mqtts://... "
        "(default: $SWARMCTL_MQTT_URL, then the mission's telemetry.mqtt_url). See docs/mqtt.md.",
        show_default=False,
        rich_help_panel=_PANEL,
    ),
]
MqttCaOption = Annotated[
    Path | None,
    typer.Option("--mqtt-ca", help="CA certificate (PEM) for mqtts://.", show_default=False, rich_help_panel=_PANEL),
]
MqttCertOption = Annotated[
    Path | None,
    typer.Option("--mqtt-cert", help="Client certificate (PEM) for mqtts://.", show_default=False, rich_help_panel=_PANEL),
]
MqttKeyOption = Annotated[
    Path | None,
    typer.Option("--mqtt-key", help="Client key (PEM) for --mqtt-cert.", show_default=False, rich_help_panel=_PANEL),
]


def config_from_options(
    mqtt: str | None,
    *,
    mission: Mission | None = None,
    ca: Path | None = None,
    cert: Path | None = None,
    key: Path | None = None,
) -> MqttConfig | None:
    """The broker config from the flags, the environment and the mission (None: telemetry off)."""
    from swarmctl.telemetry.mqtt import resolve_mqtt_config

    return resolve_mqtt_config(
        mqtt,
        mission_url=mission.telemetry.mqtt_url if mission is not None else None,
        ca=ca,
        cert=cert,
        key=key,
    )


def open_sink_from_options(
    mqtt: str | None,
    *,
    mission: Mission | None = None,
    mission_name: str | None = None,
    role: str,
    ca: Path | None = None,
    cert: Path | None = None,
    key: Path | None = None,
    connect_timeout_s: float = 3.0,
    rate_hz: float | None = None,
) -> TelemetrySink:
    """A started ``MqttSink`` when a broker is configured, else a ``NullSink``.

    Waits up to ``connect_timeout_s`` for the first connection so that a typo fails now, not silently:
    a broker that refuses the credentials is a ``BrokerError`` (exit 3). A broker that is merely not up
    yet gives one warning on stderr; the sink keeps retrying in the background and never blocks the caller.

    Raises:
        MissionError: a bad URL or TLS file (names the flag, env var or mission field).
        BrokerError: the broker refused the connection.
    """
    from swarmctl.telemetry.mqtt import BrokerError, MqttSink
    from swarmctl.telemetry.sink import NullSink

    cfg = config_from_options(mqtt, mission=mission, ca=ca, cert=cert, key=key)
    if cfg is None:
        return NullSink()
    name = mission_name or (mission.name if mission is not None else None)
    if not name:
        raise ValueError("open_sink_from_options needs mission or mission_name")
    spec = mission.telemetry if mission is not None else None
    sink = MqttSink(
        cfg,
        name,
        role=role,
        rate_hz=rate_hz if rate_hz is not None else spec.rate_hz if spec else 5.0,
        queue_size=spec.queue_size if spec else 1000,
    ).start()
    if not sink.wait_connected(connect_timeout_s):
        if sink.refused is not None:
            sink.close(timeout_s=0.5)
            raise BrokerError(
                f"{sink.refused}",
                hint="check the user and password in --mqtt (or $SWARMCTL_MQTT_PASSWORD) and the broker's ACL",
            )
        print(
            f"warning: telemetry: cannot reach the MQTT broker {cfg.redacted_url()} yet "
            f"({sink.stats().last_error or 'no answer'}); retrying in the background",
            file=sys.stderr,
        )
    return sink


def sink_summary(sink: TelemetrySink) -> str | None:
    """One line of publishing counters for an ``MqttSink`` (None for other sinks)."""
    stats = getattr(sink, "stats", None)
    if not callable(stats):
        return None
    s = stats()
    return (
        f"telemetry: {s.sent} messages sent, {s.dropped} dropped (queue full), {s.queued} unsent, "
        f"{max(s.connects - 1, 0)} reconnects"
    )


def sink_config(sink: TelemetrySink | None) -> MqttConfig | None:
    """The broker config an ``MqttSink`` publishes to (None for other sinks)."""
    return getattr(sink, "cfg", None)


@contextlib.asynccontextmanager
async def operator_commands(
    cfg: MqttConfig | None,
    mission: Mission,
    *,
    env: Mapping[str, str] | None = None,
    maxsize: int = 100,
    on_subscribed: Callable[[], None] | None = None,
) -> AsyncIterator[asyncio.Queue | None]:
    """An ``asyncio.Queue`` of accepted ``OperatorCommand``s from ``<prefix>/swarm/<mission>/cmd``, fed by a
    ``command_stream`` task for the duration of the block; the flight runtime passes each through its safety
    monitor. Yields None (and says why on stderr) when there is no broker or ``$SWARMCTL_CMD_SECRET`` is unset:
    then nobody can command the flight over MQTT. Commands signed before the block began are refused.

    Raises:
        MissionError: the secret is set but too short.
    """
    import asyncio
    import time

    from swarmctl.telemetry.commands import ENV_SECRET, CommandVerifier, command_stream, load_secret

    env = os.environ if env is None else env
    if cfg is None:
        yield None
        return
    if not env.get(ENV_SECRET):
        print(
            f"note: operator commands over MQTT are off: {ENV_SECRET} is not set (telemetry still publishes)",
            file=sys.stderr,
        )
        yield None
        return
    verifier = CommandVerifier(
        load_secret(env), mission.name, window_s=mission.telemetry.command_window_s, not_before_s=time.time()
    )
    queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)

    async def pump() -> None:
        async for cmd in command_stream(cfg, verifier, on_subscribed=on_subscribed):
            if queue.full():  # the runtime drains it every control period, so this means it is not running
                dropped = queue.get_nowait()
                print(f"warning: operator command queue full: dropped the oldest ({dropped.kind})", file=sys.stderr)
            queue.put_nowait(cmd)

    task = asyncio.create_task(pump(), name="swarmctl-operator-commands")
    try:
        yield queue
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
