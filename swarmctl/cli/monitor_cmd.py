"""``swarmctl monitor`` (a live terminal view of a swarm, read from the broker) and ``swarmctl mqtt-command``
(send a signed operator command and wait for the vehicle side's acknowledgement)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, config_from_options
from swarmctl.cli.options import MAX_WAIT_S, check_number
from swarmctl.errors import MissionError, SwarmctlError, VehicleError

if TYPE_CHECKING:
    from swarmctl.telemetry.mqtt import MqttConfig
    from swarmctl.telemetry.watch import MissionView, SwarmView

CommandKind = Literal["start", "hold", "resume", "land", "rtl", "abort"]
"""The operator commands (``swarmctl.telemetry.commands``)."""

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
    """One mission's drone table, then a line each for the swarm status, training and the last command.

    Nothing stale is shown as current: a drone state older than ``STALE_AFTER_S`` has its age marked STALE and
    its last armed state marked ``(stale)`` (the vehicle may have disarmed since), and an old swarm status says
    how old it is.
    """
    from rich.table import Table
    from rich.text import Text

    from swarmctl.telemetry.watch import armed_now, is_stale, message_age_s

    st = view.status or {}
    title = f"{name}: {st.get('state', '?')}"
    if st:
        title += f" ({st.get('role', '?')}, {st.get('reason', '?')})"
    if view.swarm is not None:
        title += f"  phase {view.phase or '-'}  step {'-' if view.step is None else view.step}"
        if view.flight_id:
            title += f"  flight {view.flight_id}"
    table = Table(title=title, title_justify="left", expand=False)
    for col in ("drone", "pos_m", "vel_m_s", "mode", "armed", "battery %", "link age s", "msg age s"):
        table.add_column(col, justify="left" if col == "mode" else "right")
    yes_no: dict[bool | None, str] = {True: "yes", False: "no"}
    for drone_id, d in sorted(view.drones.items()):
        stale = is_stale(d, now_unix_s)
        armed = armed_now(d, now_unix_s)
        last = d.get("armed")
        armed_text = f"{yes_no[last]} (stale)" if stale and isinstance(last, bool) else yes_no.get(armed, "-")
        age = _num(message_age_s(d, now_unix_s), 1)
        table.add_row(
            f"uav_{drone_id}",
            _vec(d.get("pos_m")),
            _vec(d.get("vel_m_s")),
            str(d.get("mode") or "-"),
            armed_text,
            _num(d.get("battery"), 0),
            _num(d.get("link_age_s"), 2),
            f"{age} STALE" if stale else age,
            style="dim" if stale else None,
        )
    items: list[Any] = [table]
    if view.swarm:
        s = view.swarm
        line = (f"  swarm: formation error {_num(s.get('formation_error_m'), 2)} m, "
                f"min separation {_num(s.get('min_separation_m'), 2)} m, verdict {_verdict(s.get('verdict'))}")
        if is_stale(s, now_unix_s):
            line += f" (STALE, {_num(message_age_s(s, now_unix_s), 1)} s old)"
        items.append(Text(line, style="dim" if is_stale(s, now_unix_s) else ""))
    elif view.drones:
        items.append(Text("  swarm: no status yet for this flight", style="dim"))
    if view.trips:
        items.append(Text("  trips: " + "; ".join(f"{t.get('monitor')}: {t.get('reason')}" for t in view.trips[-3:])))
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
"""--duration-s: a week (0 runs until Ctrl-C)."""


@reports_user_errors
def monitor(
    mission: Annotated[str | None, typer.Argument(
        help="Only this mission: a mission file, or its name (default: every mission).", show_default=False)] = None,
    mqtt: MqttRequired = None,
    duration_s: Annotated[float, typer.Option("--duration-s", help="Stop after this many seconds (0: run until Ctrl-C).")] = 0.0,
    plain: Annotated[bool, typer.Option("--plain", help="No live view: print one snapshot when --duration-s ends.")] = False,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
    web: Annotated[
        bool, typer.Option("--web", help="Serve a live web map on 127.0.0.1 instead of the terminal view (docs/monitor.md).")
    ] = False,
    port: Annotated[int, typer.Option(help="The web map's port (0: any free one; it is printed).")] = 8765,
    replay: Annotated[
        Path | None,
        typer.Option(help="Serve the web map replaying this flight log (FLIGHTLOG.jsonl from fly); no broker needed.",
                     show_default=False),
    ] = None,
) -> None:
    """Live terminal view of running swarms (drone states, swarm status, training, commands), read from MQTT;
    with --web a live web map of one, or with --replay a flight log replayed on the same map."""
    import asyncio

    from swarmctl.cli.render import make_console

    check_number("--duration-s", duration_s, ge=0, le=MAX_MONITOR_S)
    check_number("--port", port, ge=0, le=65535)
    if plain and duration_s <= 0:
        raise MissionError("--plain needs --duration-s", hint="e.g. --plain --duration-s 5")
    if web or replay is not None:
        if plain:
            raise MissionError("--plain is the terminal view's; --web and --replay serve a page",
                               hint="drop --plain, or drop --web/--replay")
        _serve_web(mqtt, mission, duration_s, port, replay, mqtt_ca, mqtt_cert, mqtt_key)
        return
    cfg = _require_config(mqtt, mqtt_ca, mqtt_cert, mqtt_key)
    try:
        view = asyncio.run(_monitor(cfg, _mission_name(mission), duration_s, live=not plain))
    except KeyboardInterrupt:
        return
    if plain:
        make_console(min_width=120).print(render_view(view, time.time(), f"snapshot from {cfg.redacted_url()}"))


def _serve_web(mqtt: str | None, mission: str | None, duration_s: float, port: int, replay: Path | None,
               ca: Path | None, cert: Path | None, key: Path | None) -> None:
    """``monitor --web`` / ``--replay``: serve the page until --duration or Ctrl-C, printing its URL."""
    import asyncio

    from swarmctl.telemetry.web.run import mission_map_info, serve_live, serve_replay

    def ready(server: Any) -> None:
        what = f"replaying {replay}" if replay is not None else "live"
        typer.echo(f"web map ({what}): {server.url}  (Ctrl-C stops)", err=True)

    try:
        if replay is not None:
            asyncio.run(serve_replay(replay, port=port, duration_s=duration_s, on_ready=ready))
            return
        cfg = _require_config(mqtt, ca, cert, key)
        loaded = None
        if mission is not None and Path(mission).suffix in (".yaml", ".yml"):
            from swarmctl.mission import load_mission

            loaded = load_mission(Path(mission))
        name = loaded.name if loaded is not None else mission
        asyncio.run(serve_live(cfg, name, mission_map_info(loaded, name), port=port, duration_s=duration_s,
                               on_ready=ready))
    except KeyboardInterrupt:
        return


@reports_user_errors
def mqtt_command(
    mission: Annotated[str, typer.Argument(help="The mission: its file, or its name.", show_default=False)],
    kind: Annotated[CommandKind, typer.Argument(help="The command (start: onboard agents).", show_default=False)],
    mqtt: MqttRequired = None,
    operator: Annotated[str, typer.Option(help="Operator name recorded in the command.")] = "operator",
    wait_s: Annotated[float, typer.Option("--wait-s", help="Seconds to wait for the acknowledgement (0: don't).")] = 5.0,
    start_in_s: Annotated[float | None, typer.Option("--start-in-s", help="start only: the agents begin the "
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

    check_number("--wait-s", wait_s, ge=0, le=MAX_WAIT_S)
    if start_in_s is not None:
        from swarmctl.telemetry.commands import MAX_START_AHEAD_S

        check_number("--start-in-s", start_in_s, ge=0, le=MAX_START_AHEAD_S)
    name = _mission_name(mission) if mission else None
    if not name:
        raise MissionError("no mission given", hint="swarmctl mqtt-command MISSION KIND: the mission file or its name")
    cfg = _require_config(mqtt, mqtt_ca, mqtt_cert, mqtt_key)
    secret = load_secret()
    if kind == "start" and start_in_s is None:
        raise MissionError("start needs --start-in-s SECONDS", hint="e.g. --start-in-s 30: time to take off and reach "
                           "the starts (docs/onboard.md)")
    if kind != "start" and start_in_s is not None:
        raise MissionError(f"--start-in-s goes with start only, not {kind}")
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
            hint="is `swarmctl fly` running with --mqtt for this mission? (--wait-s 0 sends without waiting)",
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
