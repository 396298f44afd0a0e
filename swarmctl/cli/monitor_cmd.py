"""``swarmctl monitor`` (a live terminal view of a swarm, read from the broker) and ``swarmctl mqtt-command``
(send a signed operator command and wait for the vehicle side's acknowledgement)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, config_from_options
from swarmctl.errors import MissionError, SwarmctlError, VehicleError

MqttRequired = Annotated[
    str | None,
    typer.Option(
        "--mqtt",
        help="Broker URL, mqtt://user:pass@host:1883/prefix or mqtts://... (default: $SWARMCTL_MQTT_URL).",
        show_default=False,
    ),
]


@dataclasses.dataclass
class MissionView:
    """What the monitor knows about one mission."""

    status: dict[str, Any] | None = None
    drones: dict[int, dict[str, Any]] = dataclasses.field(default_factory=dict)
    swarm: dict[str, Any] | None = None
    training: dict[str, Any] | None = None
    last_ack: dict[str, Any] | None = None
    last_cmd_kind: str | None = None


class MonitorState:
    """The newest message of every kind, per mission, from topics under ``<prefix>/swarm/``."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.missions: dict[str, MissionView] = {}
        self.messages = 0
        self.unreadable = 0

    def update(self, topic: str, payload: bytes | str) -> None:
        """Take one message; unreadable ones are counted and ignored."""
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

    def render(self, now_unix_s: float, connection: str) -> Any:
        """A rich renderable: one table per mission, plus the connection line."""
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        items: list[Any] = [Text(f"{connection}  ({self.messages} messages)", style="bold")]
        if not self.missions:
            items.append(Text("waiting for messages ...", style="dim"))
        for name, view in sorted(self.missions.items()):
            st = view.status or {}
            state = st.get("state", "?")
            title = f"{name}: {state}"
            if st:
                title += f" ({st.get('role', '?')}, {st.get('reason', '?')})"
            table = Table(title=title, title_justify="left", expand=False)
            for col in ("drone", "pos_m", "vel_m_s", "mode", "armed", "battery %", "link age s", "msg age s"):
                table.add_column(col, justify="right" if col not in ("mode",) else "left")
            for drone_id, d in sorted(view.drones.items()):
                table.add_row(
                    f"uav_{drone_id}",
                    _vec(d.get("pos_m")),
                    _vec(d.get("vel_m_s")),
                    str(d.get("mode") or "-"),
                    {True: "yes", False: "no"}.get(d.get("armed"), "-"),
                    _num(d.get("battery"), 0),
                    _num(d.get("link_age_s"), 2),
                    _num(_age(d, now_unix_s), 1),
                )
            items.append(table)
            if view.swarm:
                s = view.swarm
                items.append(
                    Text(
                        f"  swarm: formation error {_num(s.get('formation_error_m'), 2)} m, "
                        f"min separation {_num(s.get('min_separation_m'), 2)} m, verdict {_verdict(s.get('verdict'))}"
                    )
                )
            if view.training:
                t = view.training
                items.append(
                    Text(
                        f"  training: stage {t.get('stage', '-')} (threshold {_num(t.get('threshold_m'), 1)} m), "
                        f"episode {t.get('episode', '-')}, success rate {_num(t.get('success_rate'), 2)}, "
                        f"mean reward {_num(t.get('mean_reward'), 1)}"
                    )
                )
            if view.last_ack:
                a = view.last_ack
                verdict = "accepted" if a.get("accepted") else f"REJECTED ({a.get('reason')})"
                items.append(Text(f"  last command: {a.get('kind') or '?'} {verdict}"))
        return Group(*items)


def _verdict(v: Any) -> str:
    """The monitor's verdict in a few words: the action, and why when a monitor tripped."""
    if isinstance(v, dict):
        text = str(v.get("action", "?"))
        reasons = [str(t.get("reason")) for t in v.get("trips") or [] if isinstance(t, dict)]
        if v.get("aborted"):
            text += " (aborted)"
        return text + (f": {'; '.join(reasons)}" if reasons else "")
    return str(v) if v else "-"


def _age(d: dict[str, Any], now_unix_s: float) -> float | None:
    stamp = d.get("stamp_unix_s")
    return now_unix_s - stamp if isinstance(stamp, int | float) else None


def _num(x: Any, digits: int) -> str:
    return f"{x:.{digits}f}" if isinstance(x, int | float) and not isinstance(x, bool) else "-"


def _vec(v: Any) -> str:
    if not isinstance(v, list):
        return "-"
    return "[" + ", ".join(_num(c, 2) for c in v) + "]"


def _mission_name(mission: str | None) -> str | None:
    """A mission name, or the name inside a mission file."""
    if mission is None:
        return None
    p = Path(mission)
    if p.suffix in (".yaml", ".yml"):
        from swarmctl.mission import load_mission

        return load_mission(p).name
    return mission


def _require_config(mqtt: str | None, ca: Path | None, cert: Path | None, key: Path | None) -> Any:
    cfg = config_from_options(mqtt, ca=ca, cert=cert, key=key)
    if cfg is None:
        raise MissionError("no broker given", hint="pass --mqtt mqtt://user:pass@host:1883/prefix or set SWARMCTL_MQTT_URL")
    return cfg


async def _connect_error(err: Exception, cfg: Any) -> SwarmctlError:
    from swarmctl.telemetry.mqtt import BrokerError, describe_connect_error

    return BrokerError(
        describe_connect_error(err, cfg),
        hint="is the broker running, and are the user and password right? (see docs/mqtt.md)",
    )


async def _monitor(cfg: Any, mission: str | None, duration_s: float, live: bool) -> MonitorState:
    import asyncio

    import aiomqtt
    from rich.console import Console
    from rich.live import Live

    state = MonitorState(cfg.prefix)
    topic = f"{cfg.prefix}/swarm/{mission if mission else '+'}/#"
    deadline = time.monotonic() + duration_s if duration_s > 0 else None
    from swarmctl.telemetry.mqtt import client_kwargs

    console = Console()
    connection = f"connected to {cfg.redacted_url()}, topic {topic}"
    live_view = Live(state.render(time.time(), connection), console=console, refresh_per_second=4) if live else None
    if live_view is not None:
        live_view.start()
    try:
        first = True
        while deadline is None or time.monotonic() < deadline:
            try:
                async with aiomqtt.Client(**client_kwargs(cfg), timeout=5.0) as client:
                    await client.subscribe(topic, qos=0)
                    first = False
                    connection = f"connected to {cfg.redacted_url()}, topic {topic}"
                    while deadline is None or time.monotonic() < deadline:
                        left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
                        wait_s = 0.25 if left is None else min(0.25, left)
                        try:
                            async with asyncio.timeout(wait_s):
                                async for message in client.messages:
                                    state.update(str(message.topic), message.payload)  # type: ignore[arg-type]
                        except TimeoutError:
                            pass
                        if live_view is not None:
                            live_view.update(state.render(time.time(), connection))
            except aiomqtt.MqttError as err:
                if first:
                    raise await _connect_error(err, cfg) from None
                connection = f"lost {cfg.redacted_url()} ({err}); reconnecting"
                if live_view is not None:
                    live_view.update(state.render(time.time(), connection))
                await asyncio.sleep(1.0)
    finally:
        if live_view is not None:
            live_view.stop()
    return state


@reports_user_errors
def monitor(
    mqtt: MqttRequired = None,
    mission: Annotated[
        str | None, typer.Option(help="Only this mission (a name or a mission file); default: every mission.")
    ] = None,
    duration_s: Annotated[float, typer.Option("--duration", help="Stop after this many seconds (0: run until Ctrl-C).")] = 0.0,
    plain: Annotated[bool, typer.Option(help="No live view: print one snapshot when --duration ends.")] = False,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Live terminal view of running swarms (drone states, swarm status, training, commands), read from MQTT."""
    import asyncio

    from rich.console import Console

    if plain and duration_s <= 0:
        raise MissionError("--plain needs --duration", hint="e.g. --plain --duration 5")
    cfg = _require_config(mqtt, mqtt_ca, mqtt_cert, mqtt_key)
    try:
        state = asyncio.run(_monitor(cfg, _mission_name(mission), duration_s, live=not plain))
    except KeyboardInterrupt:
        return
    if plain:
        Console(width=120).print(state.render(time.time(), f"snapshot from {cfg.redacted_url()}"))


async def _send(cfg: Any, mission: str, payload: bytes, nonce: str, wait_s: float) -> dict[str, Any] | None:
    import asyncio

    import aiomqtt

    from swarmctl.telemetry.mqtt import client_kwargs

    topics = cfg.topics(mission)
    try:
        async with aiomqtt.Client(**client_kwargs(cfg), timeout=5.0) as client:
            if wait_s > 0:
                await client.subscribe(topics.ack, qos=1)
            await client.publish(topics.cmd, payload, qos=1)
            if wait_s <= 0:
                return None
            try:
                async with asyncio.timeout(wait_s):
                    async for message in client.messages:
                        try:
                            ack = json.loads(message.payload)  # type: ignore[arg-type]
                        except (ValueError, TypeError):
                            continue
                        if isinstance(ack, dict) and ack.get("nonce") == nonce:
                            return ack
            except TimeoutError:
                pass
            raise VehicleError(
                f"no vehicle acknowledged the command on {topics.ack} within {wait_s:g} s",
                hint="is `swarmctl fly` running with --mqtt for this mission? (--wait 0 sends without waiting)",
            )
    except aiomqtt.MqttError as err:
        raise await _connect_error(err, cfg) from None


@reports_user_errors
def mqtt_command(
    kind: Annotated[str, typer.Argument(help="hold, resume, land, rtl or abort.", show_default=False)],
    mqtt: MqttRequired = None,
    mission: Annotated[str, typer.Option(help="Mission name, or a mission file to take the name from.")] = "",
    operator: Annotated[str, typer.Option(help="Operator name recorded in the command.")] = "operator",
    wait_s: Annotated[float, typer.Option("--wait", help="Seconds to wait for the acknowledgement (0: don't).")] = 5.0,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Send a signed operator command to the whole swarm (HMAC with $SWARMCTL_CMD_SECRET); wait for the answer."""
    import asyncio

    from swarmctl.telemetry.commands import load_secret, sign_command

    name = _mission_name(mission) if mission else None
    if not name:
        raise MissionError("--mission is required", hint="give the mission name or its file")
    cfg = _require_config(mqtt, mqtt_ca, mqtt_cert, mqtt_key)
    secret = load_secret()
    payload = sign_command(kind, name, secret, now_s=time.time(), operator=operator)
    nonce = json.loads(payload)["nonce"]
    ack = asyncio.run(_send(cfg, name, payload, nonce, wait_s))
    if ack is None:
        typer.echo(f"sent {kind} to {cfg.topics(name).cmd} (nonce {nonce}); not waiting for an answer")
    elif ack.get("accepted"):
        typer.echo(f"accepted: {kind} (nonce {nonce})")
    else:
        raise CommandNotAccepted(
            f"the vehicle side rejected {kind}: {ack.get('reason')}",
            hint="check $SWARMCTL_CMD_SECRET and the clocks of both machines (docs/mqtt.md)",
        )


class CommandNotAccepted(SwarmctlError):
    """The vehicle side received the command and refused it; nothing was done (exit 1)."""


def register(app: typer.Typer) -> None:
    """Add ``monitor`` and ``mqtt-command`` to the root app."""
    app.command("monitor")(monitor)
    app.command("mqtt-command")(mqtt_command)
