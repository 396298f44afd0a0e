"""``swarmctl monitor`` (a live terminal view of a swarm, read from the broker) and ``swarmctl mqtt-command``
(send a signed operator command and wait for the vehicle side's acknowledgement)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, config_from_options
from swarmctl.cli.options import MAX_WAIT_S, check_number
from swarmctl.errors import MissionError, SwarmctlError, VehicleError

if TYPE_CHECKING:
    from swarmctl.telemetry.mqtt import MqttConfig
    from swarmctl.telemetry.watch import MissionView, SwarmView

MqttRequired = Annotated[
    str | None,
    typer.Option(
        "--mqtt",
        help="Broker URL, mqtt://user:pass@host:1883/prefix or mqtts://... (default: $SWARMCTL_MQTT_URL).",
        show_default=False,
    ),
]


def render_view(view: SwarmView, now_unix_s: float, connection: str) -> Any:
    """A rich renderable of ``view``: the connection line, then one table (and status lines) per mission."""
    from rich.console import Group
    from rich.text import Text

    items: list[Any] = [Text(f"{connection}  ({view.messages} messages)", style="bold")]
    if not view.missions:
        items.append(Text("waiting for messages ...", style="dim"))
    for name, mission in sorted(view.missions.items()):
        items.extend(_mission_items(name, mission, now_unix_s))
    return Group(*items)


def _mission_items(name: str, view: MissionView, now_unix_s: float) -> list[Any]:
    """One mission's drone table, then a line each for the swarm status, training and the last command."""
    from rich.table import Table
    from rich.text import Text

    st = view.status or {}
    title = f"{name}: {st.get('state', '?')}"
    if st:
        title += f" ({st.get('role', '?')}, {st.get('reason', '?')})"
    table = Table(title=title, title_justify="left", expand=False)
    for col in ("drone", "pos_m", "vel_m_s", "mode", "armed", "battery %", "link age s", "msg age s"):
        table.add_column(col, justify="left" if col == "mode" else "right")
    yes_no: dict[bool | None, str] = {True: "yes", False: "no"}
    for drone_id, d in sorted(view.drones.items()):
        table.add_row(
            f"uav_{drone_id}",
            _vec(d.get("pos_m")),
            _vec(d.get("vel_m_s")),
            str(d.get("mode") or "-"),
            yes_no.get(d.get("armed"), "-"),
            _num(d.get("battery"), 0),
            _num(d.get("link_age_s"), 2),
            _num(_age(d, now_unix_s), 1),
        )
    items: list[Any] = [table]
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
    return items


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


def _require_config(mqtt: str | None, ca: Path | None, cert: Path | None, key: Path | None) -> MqttConfig:
    cfg = config_from_options(mqtt, ca=ca, cert=cert, key=key)
    if cfg is None:
        raise MissionError("no broker given", hint="pass --mqtt mqtt://user:pass@host:1883/prefix or set SWARMCTL_MQTT_URL")
    return cfg


async def _monitor(cfg: MqttConfig, mission: str | None, duration_s: float, live: bool) -> SwarmView:
    """Watch the broker for ``duration_s``, redrawing a live view meanwhile when ``live``."""
    from rich.console import Console
    from rich.live import Live

    from swarmctl.telemetry.watch import SwarmView, watch_swarm, watch_topic

    view = SwarmView(cfg.prefix)
    if not live:
        return await watch_swarm(cfg, mission, duration_s=duration_s, view=view)
    topic = watch_topic(cfg, mission)

    def screen() -> Any:
        if view.link_error is not None:
            connection = f"lost {cfg.redacted_url()} ({view.link_error}); reconnecting"
        else:
            connection = f"connected to {cfg.redacted_url()}, topic {topic}"
        return render_view(view, time.time(), connection)

    with Live(screen(), console=Console(), refresh_per_second=4) as live_view:
        return await watch_swarm(
            cfg, mission, duration_s=duration_s, view=view, on_tick=lambda _: live_view.update(screen())
        )


MAX_MONITOR_S = 7 * 86_400.0
"""--duration: a week (0 runs until Ctrl-C)."""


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

    check_number("--duration", duration_s, ge=0, le=MAX_MONITOR_S)
    if plain and duration_s <= 0:
        raise MissionError("--plain needs --duration", hint="e.g. --plain --duration 5")
    cfg = _require_config(mqtt, mqtt_ca, mqtt_cert, mqtt_key)
    try:
        view = asyncio.run(_monitor(cfg, _mission_name(mission), duration_s, live=not plain))
    except KeyboardInterrupt:
        return
    if plain:
        Console(width=120).print(render_view(view, time.time(), f"snapshot from {cfg.redacted_url()}"))


@reports_user_errors
def mqtt_command(
    kind: Annotated[str, typer.Argument(help="start (onboard agents), hold, resume, land, rtl or abort.",
                                        show_default=False)],
    mqtt: MqttRequired = None,
    mission: Annotated[str, typer.Option(help="Mission name, or a mission file to take the name from.")] = "",
    operator: Annotated[str, typer.Option(help="Operator name recorded in the command.")] = "operator",
    wait_s: Annotated[float, typer.Option("--wait", help="Seconds to wait for the acknowledgement (0: don't).")] = 5.0,
    start_in_s: Annotated[float | None, typer.Option("--start-in", help="start only: the agents begin the "
                                                     "formation this many seconds after signing (wall clock; "
                                                     "time to take off and reach the starts).",
                                                     show_default=False)] = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Send a signed operator command to the whole swarm (HMAC with $SWARMCTL_CMD_SECRET); wait for the answer."""
    import asyncio

    from swarmctl.telemetry.commands import load_secret, send_command, sign_command

    check_number("--wait", wait_s, ge=0, le=MAX_WAIT_S)
    if start_in_s is not None:
        from swarmctl.telemetry.commands import MAX_START_AHEAD_S

        check_number("--start-in", start_in_s, ge=0, le=MAX_START_AHEAD_S)
    name = _mission_name(mission) if mission else None
    if not name:
        raise MissionError("--mission is required", hint="give the mission name or its file")
    cfg = _require_config(mqtt, mqtt_ca, mqtt_cert, mqtt_key)
    secret = load_secret()
    if kind == "start" and start_in_s is None:
        raise MissionError("start needs --start-in SECONDS", hint="e.g. --start-in 30: time to take off and reach "
                           "the starts (docs/onboard.md)")
    if kind != "start" and start_in_s is not None:
        raise MissionError(f"--start-in goes with start only, not {kind}")
    now = time.time()
    payload = sign_command(kind, name, secret, now_s=now, operator=operator,
                           start_unix_s=None if start_in_s is None else now + start_in_s)
    nonce = json.loads(payload)["nonce"]
    ack = asyncio.run(send_command(cfg, name, payload, wait_s=wait_s))
    if wait_s <= 0:
        typer.echo(f"sent {kind} to {cfg.topics(name).cmd} (nonce {nonce}); not waiting for an answer")
    elif ack is None:
        raise VehicleError(
            f"no vehicle acknowledged the command on {cfg.topics(name).ack} within {wait_s:g} s",
            hint="is `swarmctl fly` running with --mqtt for this mission? (--wait 0 sends without waiting)",
        )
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
