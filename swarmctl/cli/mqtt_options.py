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
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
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
        rate_hz=spec.rate_hz if spec else 5.0,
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
