"""``swarmctl agent``: one drone's onboard runtime (docs/onboard.md): its own flight controller, its actor, its
safety monitor, its peers over MQTT; it flies on a signed ``start``."""

from __future__ import annotations

import contextlib
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.fly_cmd import EndAction, render_preflight, report_flight
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, MqttUrlOption
from swarmctl.cli.options import MAX_WAIT_S, check_number
from swarmctl.errors import MissionError

if TYPE_CHECKING:
    from rich.console import Console

    from swarmctl.agent.runtime import AgentOptions, AgentResult
    from swarmctl.telemetry.sink import TelemetrySink

UNIT_TEMPLATE = "swarmctl-agent.service"
"""The systemd unit template (package data, ``swarmctl/data/``)."""


def systemd_unit(argv: list[str], *, mission: str, drone_id: int, user: str, workdir: str) -> str:
    """The systemd unit that runs ``argv`` (the agent's own command line, without ``--print-systemd-unit``)."""
    from importlib.resources import files

    template = files("swarmctl").joinpath("data", UNIT_TEMPLATE).read_text(encoding="utf-8")
    return template.format(drone=f"uav_{drone_id}", mission=mission, user=user, workdir=workdir,
                           exec_start=shlex.join(argv))


def _unit_argv(raw: list[str]) -> list[str]:
    """This command line as systemd should run it: the absolute ``swarmctl`` beside this Python, absolute paths,
    no ``--print-systemd-unit``."""
    exe = Path(sys.executable).with_name("swarmctl")
    out = [str(exe) if exe.exists() else f"{sys.executable} -m swarmctl"]
    args = [a for a in raw if a != "--print-systemd-unit"]
    for a in args:
        p = Path(a)
        out.append(str(p.resolve()) if (p.suffix in (".yaml", ".yml", ".npz") and p.exists()) else a)
    return shlex.split(out[0]) + out[1:]


async def _agent_async(mission_path: Path, drone_id: int, connect: str, policy: str, opts: AgentOptions,
                       speedup: float, log_path: Path | None, start_tolerance_m: float, connect_timeout_s: float,
                       ready_timeout_s: float, console: Console, sink: TelemetrySink) -> AgentResult:
    from datetime import UTC, datetime

    from swarmctl.agent.runtime import fly_agent
    from swarmctl.cli.mqtt_options import operator_commands, sink_config
    from swarmctl.errors import VehicleError
    from swarmctl.fly.runtime import preflight
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.policy import resolve_policy
    from swarmctl.telemetry.flightlog import FlightLog
    from swarmctl.telemetry.peers import PeerListener
    from swarmctl.vehicles.swarm import Endpoint, Endpoints, open_swarm

    m = load_mission(mission_path)
    resolved = resolve_policy(policy, m)  # before connecting: a bad policy never touches the vehicle
    for note in resolved.notes:
        console.print(f"[yellow]note:[/] {note}")
    pol = resolved.for_flight()
    cfg = sink_config(sink)
    assert cfg is not None  # checked by the command
    eps = Endpoints((Endpoint(drone_id, connect),), speedup, "agent --connect")
    console.print(f"agent uav_{drone_id} of {m.n_drones}: {connect} (speedup {speedup:g}), broker "
                  f"{cfg.redacted_url()}, policy {pol.label}")
    async with open_swarm(m, eps, connect_timeout_s=connect_timeout_s, ready_timeout_s=ready_timeout_s) as swarm:
        pre = await preflight(swarm, start_tolerance_m=start_tolerance_m, require_gcs_failsafe=True)
        render_preflight(pre, console)
        if not pre.ok:
            bad = "; ".join(f"{r.drone} {r.check}: {r.value}" for r in pre.failures())
            raise VehicleError(f"preflight failed, nothing armed: {bad}",
                               hint="fix the vehicle or its parameters (docs/onboard.md, preflight checklist)")
        if log_path is None:
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
            log_path = Path("runs") / "flights" / f"{m.name}-uav_{drone_id}-{stamp}.jsonl"
        log = FlightLog(log_path)
        import asyncio

        peers = PeerListener(cfg, m.name, drone_id)
        peer_task = asyncio.create_task(peers.run(), name="swarmctl-peers")
        try:
            def listening() -> None:
                print(f"uav_{drone_id}: listening for operator commands", file=sys.stderr, flush=True)

            async with operator_commands(cfg, m, on_subscribed=listening) as operator:
                console.print(f"uav_{drone_id}: waiting for `swarmctl mqtt-command {m.name} start --start-in-s S`")
                return await fly_agent(swarm, pol, opts, log, sink, operator, peers,
                                       header={"backend": eps.source, "connect": connect})
        finally:
            peer_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await peer_task


@reports_user_errors
def agent_command(
    mission: Annotated[Path, typer.Argument(help="Mission YAML file (the same file on every drone).",
                                            show_default=False)],
    drone_id: Annotated[int, typer.Option("--drone-id", help="This drone's index in the mission (0-based; its "
                                          "autopilot's sysid is this + 1).", show_default=False)],
    connect: Annotated[str, typer.Option("--connect", help="This drone's flight controller: "
                                         "serial:///dev/ttyAMA0:921600, udpin://0.0.0.0:14540, ...",
                                         show_default=False)],
    mqtt: MqttUrlOption = None,
    policy: Annotated[str, typer.Option("--policy", help="The actor: a policy .npz (swarmctl export), "
                                        "greedy or orca.")] = "greedy",
    speedup: Annotated[float, typer.Option("--speedup", help="SITL only: vehicle time per wall time (SITL "
                                           "--speedup); 1 on real drones.")] = 1.0,
    hold_s: Annotated[float, typer.Option("--hold-s", help="Hold the formation this long (vehicle seconds).")] = 10.0,
    end: Annotated[EndAction, typer.Option("--end", help="How the flight ends: land where it is, or RTL.")] = EndAction.land,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Control periods allowed to reach the formation.")] = 200,
    start_timeout_s: Annotated[float, typer.Option("--start-timeout-s", help="Wall seconds to wait on the ground "
                                                   "for `start` (0: no limit).")] = 0.0,
    log: Annotated[Path | None, typer.Option("--log", help="Flight log path (default: runs/flights/).",
                                             show_default=False)] = None,
    start_tolerance_m: Annotated[float, typer.Option(help="Preflight: the drone within this of its mission start.")] = 2.0,
    connect_timeout_s: Annotated[float, typer.Option(help="Connection timeout, wall seconds.")] = 15.0,
    ready_timeout_s: Annotated[float, typer.Option(help="Health (GPS, EKF, armable) timeout, wall seconds.")] = 120.0,
    print_systemd_unit: Annotated[bool, typer.Option("--print-systemd-unit", help="Print a systemd unit that runs "
                                                     "this command line at boot, and exit.")] = False,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Run one drone's onboard agent: preflight (including the lost-link failsafe parameters), wait for a signed
    `start`, take off, fly to its start, begin the formation at the start time with its own actor and safety
    monitor (peers' states over MQTT), hold, land. A stale peer or a lost broker holds, then lands after
    hold_grace_s; Ctrl-C/SIGTERM lands. The last stdout line is a JSON summary with the peers' ages. Exit codes
    as fly: 0 formed, 1 not reached, 2 bad mission/policy/flag, 3 vehicle/preflight/broker problem, 4 a safety
    monitor ended the flight (landed), 130 interrupted (landed)."""
    import asyncio
    import getpass

    from rich.console import Console

    from swarmctl.agent.runtime import AgentOptions, check_agent_mission
    from swarmctl.mission import load_mission
    from swarmctl.mission.models import MAX_COORD_M, MAX_HOLD_S, MAX_STEPS

    m = load_mission(mission)
    check_agent_mission(m)
    check_number("--hold-s", hold_s, ge=0, le=MAX_HOLD_S)
    check_number("--max-steps", max_steps, ge=1, le=MAX_STEPS)
    check_number("--speedup", speedup, gt=0, le=100)
    check_number("--start-timeout-s", start_timeout_s, ge=0, le=7 * 86_400)
    check_number("--start-tolerance-m", start_tolerance_m, ge=0, le=MAX_COORD_M)
    check_number("--connect-timeout-s", connect_timeout_s, gt=0, le=MAX_WAIT_S)
    check_number("--ready-timeout-s", ready_timeout_s, gt=0, le=MAX_WAIT_S)
    check_number("--drone-id", drone_id, ge=0, le=m.n_drones - 1)  # its index in the mission's drones
    if print_systemd_unit:
        typer.echo(systemd_unit(_unit_argv(sys.argv[1:]), mission=m.name, drone_id=drone_id,
                                user=getpass.getuser(), workdir=str(Path.cwd())), nl=False)
        return
    from swarmctl.cli.mqtt_options import config_from_options, open_sink_from_options, sink_summary
    from swarmctl.telemetry.commands import ENV_SECRET, load_secret

    if config_from_options(mqtt, mission=m, ca=mqtt_ca, cert=mqtt_cert, key=mqtt_key) is None:
        raise MissionError("an agent needs a broker: its peers and its start come over MQTT",
                           hint="pass --mqtt mqtt://user@host:1883/prefix (or set $SWARMCTL_MQTT_URL)")
    import os

    if not os.environ.get(ENV_SECRET):
        raise MissionError(f"{ENV_SECRET} is not set: the agent flies on a signed start command only",
                           hint=f"export {ENV_SECRET}=... (the operator's secret; docs/onboard.md)")
    load_secret()  # too short: a MissionError now, not after connecting
    console = Console(highlight=False, soft_wrap=True, stderr=False)
    opts = AgentOptions(hold_s=hold_s, end=end.value, max_steps=max_steps,
                        start_timeout_s=start_timeout_s or None)
    # Own state on every autopilot sample and at least at twice the control rate (vehicle time): the sink's rate
    # limit must let both through (in wall Hz).
    from swarmctl.vehicles.mavsdk_link import POSITION_RATE_HZ

    rate_hz = 1.2 * speedup * max(2.0 / float(m.control_period_s), POSITION_RATE_HZ)
    rate_hz = max(m.telemetry.rate_hz, rate_hz)
    sink = open_sink_from_options(mqtt, mission=m, role=f"agent-{drone_id}", ca=mqtt_ca, cert=mqtt_cert,
                                  key=mqtt_key, rate_hz=rate_hz)
    try:
        result = asyncio.run(_agent_async(mission, drone_id, connect, policy, opts, speedup, log,
                                          start_tolerance_m, connect_timeout_s, ready_timeout_s, console, sink))
    finally:
        sink.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)
    report_flight(result)


def register(app: typer.Typer) -> None:
    """Add ``agent`` to the root app."""
    app.command("agent")(agent_command)
