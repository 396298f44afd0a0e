"""``swarmctl sitl-up | sitl-status | sitl-down``: a swarm of ArduCopter SITL instances (or surrogate copters)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from swarmctl.cli.boundary import cancel_on_stop_signals, reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, MqttUrlOption
from swarmctl.cli.options import MAX_WAIT_S, check_number
from swarmctl.errors import Interrupted

if TYPE_CHECKING:
    from rich.table import Table

    from swarmctl.sitl.current import RunDirChoice
    from swarmctl.sitl.launcher import FleetState, InstanceStatus

MIN_SPEEDUP, MAX_SPEEDUP = 0.01, 1_000.0
"""--speedup: vehicle time per wall time (ArduPilot SITL runs up to a few hundred times real time)."""
MAX_INSTANCE_BASE = 5_000
"""--instance-base: arducopter -I I listens on TCP 5760 + 10 I, which must stay a port."""

RunDir = Annotated[
    Path | None,
    typer.Option(
        "--run-dir",
        help="Where the instances' directories, logs and state file live (default: sitl-up's current swarm, "
        "else $XDG_STATE_HOME/swarmctl/sitl, i.e. ~/.local/state/swarmctl/sitl; $SWARMCTL_STATE_DIR moves both).",
        show_default=False,
    ),
]


def _run_dir(run_dir: Path | None) -> Path:
    """sitl-up's run directory (absolute): ``--run-dir``, else the default one (a new swarm never goes into the
    current swarm's); a path that is, or lies under, a file is a MissionError (exit 2)."""
    from swarmctl.sitl.launcher import check_run_dir, default_run_dir

    return check_run_dir((run_dir or default_run_dir()).absolute())


def _choose(run_dir: Path | None) -> RunDirChoice:
    """The run dir of an existing swarm (``--run-dir``, the current swarm, or the default), said on stderr."""
    from swarmctl.sitl.current import resolve_run_dir

    choice = resolve_run_dir(run_dir)
    for note in choice.notes:
        typer.echo(f"note: {note}", err=True)
    typer.echo(choice.describe(), err=True)
    return choice


def _status_table(statuses: Iterable[InstanceStatus], title: str) -> Table:
    from rich.table import Table

    t = Table(title=title)
    for col in ("drone", "sysid", "pid", "state", "mode", "pos_m (x, y)", "last message"):
        t.add_column(col)
    for st in statuses:
        pos = f"({st.pos_m[0]:.2f}, {st.pos_m[1]:.2f})" if st.pos_m else "-"
        state = f"[green]{st.stage}[/]" if st.ready else (f"[red]{st.stage}[/]" if st.exit_code is not None else st.stage)
        t.add_row(f"uav_{st.drone_id}", str(st.sysid), str(st.pid or "-"), state, st.mode or "-", pos,
                  (st.last_text or "")[:50])
    return t


@reports_user_errors
def sitl_up(
    mission: Annotated[Path, typer.Argument(help="Mission YAML file: one instance per drone.", show_default=False)],
    speedup: Annotated[float, typer.Option(help="Vehicle time per wall time (SITL --speedup).")] = 1.0,
    binary: Annotated[
        Path | None,
        typer.Option(help="arducopter SITL binary (default: $SWARMCTL_SITL_BINARY, the cache, or a download).",
                     show_default=False),
    ] = None,
    surrogate: Annotated[
        bool, typer.Option("--surrogate", help="Launch swarmctl's MAVLink surrogate copters instead of ArduPilot.")
    ] = False,
    detach: Annotated[
        bool, typer.Option("--detach", help="Return once every instance is ready; stop it later with sitl-down.")
    ] = False,
    gcs: Annotated[
        str | None,
        typer.Option(help="Extra MAVLink output for a ground station, e.g. udp://127.0.0.1:14550 (QGroundControl).",
                     show_default=False),
    ] = None,
    run_dir: RunDir = None,
    timeout_s: Annotated[float, typer.Option(help="Wall seconds to wait for every instance to be ready.")] = 120.0,
    base_port: Annotated[
        int, typer.Option(help="Flight link of drone i: UDP 127.0.0.1:BASE+i; status link: BASE+100+i.")
    ] = 14540,
    instance_base: Annotated[
        int, typer.Option(help="arducopter -I of drone i is INSTANCE_BASE+i (its own ports move by 10 per -I).")
    ] = 0,
    boot_delay_s: Annotated[
        float, typer.Option(help="--surrogate only: vehicle seconds until the position is available.")
    ] = 20.0,
    mqtt: MqttUrlOption = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Start one SITL copter per drone at the mission's start positions and wait until all are ready.

    Ready: heartbeat, pre-arm bit, 3D GPS fix, the EKF using GPS, and GUIDED accepted.

    In the foreground Ctrl-C stops every instance. With --detach the swarm keeps running;
    sitl-status and sitl-down find it through the state file in the run dir.

    Once ready, the swarm is recorded as the current swarm ($XDG_STATE_HOME/swarmctl/current.json):
    sitl-status, sitl-down, fly, eval --backend sitl and sitl-identify use it when --run-dir is not given.

    Flight clients connect to each drone's mavsdk_url, udpin://127.0.0.1:BASE+i. See docs/sitl.md.

    With --mqtt, the foreground publishes each instance's state (from its status link) at the mission's
    telemetry rate while it runs, so sitl-status finds those ports busy; --detach publishes one state per
    drone once all are ready, then closes. See docs/mqtt.md.
    """
    import asyncio

    from rich.console import Console
    from rich.live import Live

    from swarmctl.errors import MissionError
    from swarmctl.mission import load_mission
    from swarmctl.mission.models import MAX_DRONES
    from swarmctl.sitl.launcher import SitlFleet

    check_number("--speedup", speedup, ge=MIN_SPEEDUP, le=MAX_SPEEDUP)
    check_number("--timeout-s", timeout_s, gt=0, le=MAX_WAIT_S)
    check_number("--base-port", base_port, ge=1024, le=65535 - 100 - MAX_DRONES)
    check_number("--instance-base", instance_base, ge=0, le=MAX_INSTANCE_BASE)
    check_number("--boot-delay-s", boot_delay_s, ge=0, le=MAX_WAIT_S)
    if surrogate and binary is not None:
        raise MissionError("--surrogate and --binary exclude each other",
                           hint=f"`swarmctl sitl-up {mission} --surrogate` (stand-in copters) or "
                           f"`swarmctl sitl-up {mission} --binary {binary}` (real ArduCopter)")
    m = load_mission(mission)
    rd = _run_dir(run_dir)
    err_console = Console(stderr=True, width=max(120, Console(stderr=True).width))
    kind = "surrogate copters" if surrogate else "ArduCopter SITL instances"
    title = f"{m.name}: {m.n_drones} {kind}, speedup {speedup:g}"
    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary
    from swarmctl.sitl.publish import publish_snapshot, watch_publishing
    from swarmctl.telemetry.sink import NullSink

    # Opened before any instance starts: a broker that refuses us fails here, with nothing left running.
    sink = open_sink_from_options(mqtt, mission=m, role="sitl-up", ca=mqtt_ca, cert=mqtt_cert, key=mqtt_key)
    publishing = not isinstance(sink, NullSink)

    def telemetry_warning(text: str) -> None:
        typer.echo(f"warning: telemetry: {text}", err=True)

    recorded: list[bool] = []  # whether this sitl-up recorded its swarm as the current one

    async def main() -> FleetState | None:
        cancel_on_stop_signals(asyncio.current_task())
        live = Live(console=err_console, refresh_per_second=4, transient=False)
        with live:
            fleet = SitlFleet(
                m, run_dir=rd, surrogate=surrogate, binary=binary, mission_path=mission, speedup=speedup, gcs=gcs,
                flight_base_port=base_port, instance_base=instance_base, timeout_s=timeout_s,
                boot_delay_s=boot_delay_s, on_progress=lambda st: live.update(_status_table(st, title)),
            )
            async with fleet:
                live.stop()
                state = fleet.state
                assert state is not None  # set by fleet.start()
                for inst in state.instances:
                    typer.echo(f"uav_{inst.drone_id}  sysid {inst.sysid}  pid {inst.pid}  {inst.mavsdk_url}  "
                               f"log {inst.log_path}")
                recorded.append(_record_current(state, detach, rd))
                finds = (f"It is the current swarm: `swarmctl sitl-status`, `swarmctl fly {mission} --policy POLICY` "
                         "and `swarmctl sitl-down` find it without --run-dir.")
                if detach:
                    fleet.detach()
                    typer.echo(f"ready: {m.n_drones} {kind} detached; state file {rd / 'state.json'}. {finds}")
                    return state
                typer.echo(f"ready: {m.n_drones} {kind}; state file {rd / 'state.json'}. {finds} Ctrl-C stops them.")
                await watch_publishing(fleet, sink, m.telemetry.rate_hz, publishing, on_error=telemetry_warning)
                typer.echo("the swarm was stopped by sitl-down")
        return None

    try:
        try:
            detached_state = asyncio.run(main())
        except (KeyboardInterrupt, asyncio.CancelledError):
            raise Interrupted(f"sitl-up interrupted: every instance in {rd} was stopped") from None
        if detached_state is not None and publishing:
            from swarmctl.errors import VehicleError

            try:
                missing = asyncio.run(publish_snapshot(detached_state, sink))
            except KeyboardInterrupt:
                raise Interrupted("sitl-up interrupted while publishing the first states; the detached swarm "
                                  "keeps running (`swarmctl sitl-down` stops it)") from None
            except VehicleError as err:  # a status port busy (a sitl-status running): the swarm is fine
                missing = []
                telemetry_warning(f"published no states: {err}")
            if missing:
                telemetry_warning("no heartbeat on the status link of " + ", ".join(f"uav_{i}" for i in missing)
                                  + "; published no state for them")
    finally:
        if any(recorded) and not detach:  # the foreground swarm is gone (stopped here, or by sitl-down): forget it
            from swarmctl.sitl.current import clear_current

            clear_current(rd)
        sink.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)


def _record_current(state: FleetState, detached: bool, rd: Path) -> bool:
    """Record the swarm as the current one (False if that failed: a warning); say so on stderr if another swarm was
    current and still has a state file."""
    from swarmctl.sitl.current import read_current, record_current
    from swarmctl.sitl.launcher import state_path

    before, _ = read_current()
    try:
        record_current(state, detached=detached)
    except OSError as err:  # the swarm runs regardless; only the shortcut is lost
        typer.echo(f"warning: could not record the current swarm ({err}); pass --run-dir {rd} to later commands",
                   err=True)
        return False
    old = None if before is None else Path(before.run_dir)
    if old is not None and old != rd and old.is_dir() and state_path(old).exists():
        typer.echo(f"note: the swarm in {old} ({before.mission_name if before else ''}) was the current one and "
                   f"still has a state file; stop it with `swarmctl sitl-down --run-dir {old}`", err=True)
    return True


@reports_user_errors
def sitl_status(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    run_dir: RunDir = None,
    timeout_s: Annotated[float, typer.Option(help="Wall seconds to listen to each instance.")] = 3.0,
) -> None:
    """One row per instance of the swarm in the run dir: pid, alive, sysid, link, mode, armed, position.

    Positions are in the mission frame (x east, y north, metres).

    It listens on each instance's status link (UDP 127.0.0.1:BASE+100+i), not on the flight links.

    Without --run-dir it shows the current swarm (the one sitl-up started last), else the one in the default
    run dir, and says which on stderr. No swarm there is exit 3, as for fly.
    """
    import asyncio
    from dataclasses import asdict

    from swarmctl.sitl.launcher import query_fleet, read_state, state_path

    check_number("--timeout-s", timeout_s, gt=0, le=MAX_WAIT_S)
    choice = _choose(run_dir)
    rd = choice.path
    if not state_path(rd).exists():
        from swarmctl.sitl.current import no_swarm_error

        raise no_swarm_error(choice)
    state = read_state(rd)
    reports = asyncio.run(query_fleet(state, timeout_s=timeout_s))
    if as_json:
        typer.echo(json.dumps({
            "run_dir": str(rd), "run_dir_source": choice.source, "mission": state.mission_name, "surrogate": state.surrogate,
            "version": state.version, "speedup": state.speedup, "detached": state.detached,
            "all_ready": all(r.ready and r.alive for r in reports),
            "instances": [asdict(r) for r in reports],
        }, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{state.mission_name}: {state.version}, speedup {state.speedup:g} ({rd})")
    for col in ("drone", "pid", "alive", "sysid", "link", "mode", "armed", "ready", "pos_m (x, y)", "alt_m"):
        t.add_column(col)
    for r in reports:
        pos = f"({r.pos_m[0]:.2f}, {r.pos_m[1]:.2f})" if r.pos_m else "-"
        t.add_row(f"uav_{r.drone_id}", str(r.pid), "yes" if r.alive else "[red]no[/]", str(r.sysid), r.link,
                  r.mode or "-", "-" if r.armed is None else ("yes" if r.armed else "no"),
                  "yes" if r.ready else r.stage, pos, "-" if r.alt_m is None else f"{r.alt_m:.2f}")
    Console(width=max(120, Console().width)).print(t)
    dead = [r for r in reports if not r.alive]
    if dead:
        typer.echo(f"{len(dead)} of {len(reports)} instances are not running; `swarmctl sitl-down{choice.flag()}` "
                   "clears the swarm", err=True)


@reports_user_errors
def sitl_down(
    run_dir: RunDir = None,
    grace_s: Annotated[float, typer.Option(help="Seconds between SIGTERM and SIGKILL.")] = 5.0,
) -> None:
    """Stop the swarm in the run dir and remove its state file.

    Each process group sitl-up started (and nothing else) gets SIGTERM, then SIGKILL after the grace period.
    Before any signal every instance is checked: its pid, start time, process group and command line must be
    the ones sitl-up started. One that is not is named and left alone; the others are still stopped, the state
    file is kept, and the exit code is 3. Instances that had already exited are reported, not errors.

    Without --run-dir it stops the current swarm (the one sitl-up started last), else the one in the default
    run dir, and says which on stderr. With nothing to stop it says where it looked and lists any swarmctl
    copters running elsewhere on this machine (found in /proc), each with the command that stops them; that
    is exit 0, since no swarm is left there.
    """
    from swarmctl.sitl.current import clear_current, swarms_elsewhere
    from swarmctl.sitl.launcher import state_path, stop_fleet

    check_number("--grace-s", grace_s, ge=0, le=MAX_WAIT_S)
    choice = _choose(run_dir)
    rd = choice.path
    if not state_path(rd).exists():
        clear_current(rd)
        typer.echo(f"no SITL swarm in {rd} ({choice.how}): no {state_path(rd).name} there; nothing to stop")
        elsewhere = swarms_elsewhere(rd)
        if elsewhere:
            typer.echo("swarmctl copters are running elsewhere:")
            for line in elsewhere:
                typer.echo(f"  {line}")
        else:
            typer.echo("no swarmctl copters are running on this machine (searched /proc)")
        return
    state, result = stop_fleet(rd, grace_s)
    clear_current(rd)
    for note in result.notes:
        typer.echo(note)
    exited = f" ({len(result.exited)} had already exited)" if result.exited else ""
    typer.echo(f"stopped {len(result.stopped)} instances of {state.mission_name}{exited}; removed {state_path(rd)}")


def register(app: typer.Typer) -> None:
    """Add ``sitl-up``, ``sitl-status`` and ``sitl-down`` to the root app."""
    app.command("sitl-up")(sitl_up)
    app.command("sitl-status")(sitl_status)
    app.command("sitl-down")(sitl_down)
