"""``swarmctl fly``: preflight, then fly a formation on SITL or real copters with the safety monitor on."""

from __future__ import annotations

import json
import shlex
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, MqttUrlOption
from swarmctl.cli.options import MAX_WAIT_S, CheckpointOption, check_number, policy_option
from swarmctl.errors import SwarmctlError

if TYPE_CHECKING:
    from rich.console import Console

    from swarmctl.fly.runtime import FlightResult, FlyOptions, Preflight
    from swarmctl.mission import Mission
    from swarmctl.telemetry.sink import TelemetrySink
    from swarmctl.vehicles.swarm import Swarm


class EndAction(StrEnum):
    land = "land"
    rtl = "rtl"


def _default_log(mission_name: str, run_dir: Path | None) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    base = run_dir if run_dir is not None else Path("runs")
    return base / "flights" / f"{mission_name}-{stamp}.jsonl"


def render_preflight(pre: Preflight, console: Console) -> None:
    from rich.table import Table

    table = Table(title="preflight", show_lines=False)
    for col in ("drone", "check", "value", "status"):
        table.add_column(col)
    style = {"ok": "green", "warn": "yellow", "fail": "bold red"}
    for r in pre.rows:
        table.add_row(r.drone, r.check, r.value, f"[{style[r.status]}]{r.status}[/]")
    console.print(table)


def render_plan(mission: Mission, swarm: Swarm, policy_label: str, opts: FlyOptions, console: Console) -> None:
    import numpy as np

    layers = swarm.layer_altitudes_m()
    console.print(f"plan: {mission.n_drones} drones flying {policy_label}, control period {mission.control_period_s:g} s, "
                  f"at most {opts.max_steps} steps, hold {opts.hold_s:g} s, then {opts.end}")
    for i in range(mission.n_drones):
        s = np.asarray(mission.starts_m[i])
        t = np.asarray(mission.targets_m[i])
        console.print(f"  uav_{i}: take off to {mission.altitude_m:g} m, transit layer {layers[i]:g} m, "
                      f"start ({s[0]:.2f}, {s[1]:.2f}) -> target ({t[0]:.2f}, {t[1]:.2f})")
    sp = mission.safety
    g = mission.geofence
    console.print(f"  safety: max speed {min(sp.max_speed_m_s, mission.dynamics.max_speed_m_s):g} m/s, min separation "
                  f"{sp.min_separation_m:g} m, fence x [{g.x_min_m:g}, {g.x_max_m:g}] y [{g.y_min_m:g}, {g.y_max_m:g}], "
                  f"telemetry timeout {sp.telemetry_timeout_s:g} s, hold grace {sp.hold_grace_s:g} s")


async def _fly_async(
    mission_path: Path, policy: str | None, checkpoint: Path | None, dry_run: bool, yes: bool, opts: FlyOptions,
    run_dir: Path | None, log_path: Path | None, start_tolerance_m: float, connect_timeout_s: float,
    ready_timeout_s: float, console: Console, sink: TelemetrySink | None = None, return_to_start: bool | None = None,
) -> dict:
    import asyncio

    from swarmctl.cli.options import one_policy
    from swarmctl.fly.runtime import check_reform_policy, fly, preflight
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.policy import resolve_policy
    from swarmctl.telemetry.flightlog import FlightLog
    from swarmctl.vehicles.swarm import endpoints, open_swarm

    m = load_mission(mission_path)
    # Before connecting: a bad policy never touches a vehicle. A run directory flies its torch-free policy.npz.
    spec = one_policy(policy, checkpoint)
    resolved = resolve_policy(spec, m)
    for note in resolved.notes:
        console.print(f"[yellow]note:[/] {note}")
    pol = resolved.for_flight()
    check_reform_policy(m, pol)  # safety.on_drone_lost: reform needs a policy for any number of drones
    eps = endpoints(m, run_dir, mission_path=mission_path)
    for note in eps.notes:
        console.print(f"[dim]{note}[/]")
    console.print(f"swarm: {len(eps.drones)} drones from {eps.source} (speedup {eps.speedup:g})")
    # A sitl-up swarm flies back to its starts by default (its copters land where the last flight ended);
    # real copters (the mission's connect: URLs) only when asked.
    back = eps.run_dir is not None if return_to_start is None else return_to_start
    async with open_swarm(m, eps, connect_timeout_s=connect_timeout_s, ready_timeout_s=ready_timeout_s) as swarm:
        pre = await preflight(swarm, start_tolerance_m=start_tolerance_m, return_to_start=back)
        render_preflight(pre, console)
        render_plan(m, swarm, pol.label, opts, console)
        if dry_run:
            out: dict = {"outcome": "dry-run", "preflight_ok": pre.ok,
                         "failures": [f"{r.drone} {r.check}: {r.value}" for r in pre.failures()]}
            if not pre.ok:
                out["hint"] = _preflight_hint(pre, mission_path, policy, checkpoint, run_dir, back, start_tolerance_m)
            return out
        if not pre.ok:
            from swarmctl.errors import VehicleError

            bad = "; ".join(f"{r.drone} {r.check}: {r.value}" for r in pre.failures())
            raise VehicleError(f"preflight failed, nothing armed: {bad}",
                               hint=_preflight_hint(pre, mission_path, policy, checkpoint, run_dir, back,
                                                    start_tolerance_m))
        if not yes:
            ok = await asyncio.to_thread(typer.confirm, f"arm and fly {m.n_drones} drones?", default=False)
            if not ok:
                raise SwarmctlError("not confirmed: nothing armed", hint="pass --yes to skip the question")
        if log_path is None:
            log_path = _default_log(m.name, eps.run_dir)
        log = FlightLog(log_path)
        from swarmctl.cli.mqtt_options import operator_commands, sink_config

        async with operator_commands(sink_config(sink), m) as operator:  # None without a broker or a secret
            result = await fly(swarm, pol, opts, log, sink=sink, operator=operator, header={"backend": eps.source},
                               eval_command=f"swarmctl eval {shlex.quote(str(mission_path))} --policy {shlex.quote(spec)}")
        return {"result": result}


def _preflight_hint(pre: Preflight, mission_path: Path, policy: str | None, checkpoint: Path | None,
                    run_dir: Path | None, return_to_start: bool, start_tolerance_m: float) -> str:
    """The hint of a failed preflight, with the exact command to run next. Drones away from their starts (where
    the last flight landed them): the return-to-start flag, a wider --start-tolerance-m, and --end rtl for the
    next flights."""
    import math
    import re
    import shlex

    from swarmctl.fly.runtime import DISTANCE_TO_START

    again = ["swarmctl", "fly", str(mission_path),
             *(["--policy", policy] if policy is not None else ["--checkpoint", str(checkpoint)] if checkpoint else []),
             *(["--run-dir", str(run_dir)] if run_dir is not None else [])]
    away = [r for r in pre.failures() if r.check == DISTANCE_TO_START]
    others = [r for r in pre.failures() if r.check != DISTANCE_TO_START]
    parts = []
    if away and not return_to_start:
        worst_m = max(float(m.group(1)) if (m := re.match(r"([0-9.]+) m", r.value)) else 0.0 for r in away)
        wider = max(math.ceil(worst_m + 0.5), math.ceil(start_tolerance_m) + 1)
        parts.append(
            f"{', '.join(r.drone for r in away)} {'is not at its' if len(away) == 1 else 'are not at their'} mission "
            f"start (where the last flight landed?): fly back to the starts first with "
            f"`{shlex.join([*again, '--return-to-start'])}`, or accept where they are with "
            f"`{shlex.join([*again, '--start-tolerance-m', str(wider)])}`; a flight ended with --end rtl lands "
            "at the starts (a SITL copter's home)")
    elif away:
        parts.append(f"{', '.join(r.drone for r in away)}: outside the geofence, so not flown back; move "
                     "them inside it (on SITL: `swarmctl sitl-down`, then `swarmctl sitl-up "
                     f"{mission_path} --surrogate --detach` starts them at their starts)")
    if others or not parts:
        parts.append(f"fix the vehicles or parameters (see docs/flying.md), then re-check with "
                     f"`{shlex.join([*again, '--dry-run'])}`")
    return "; ".join(parts)


@reports_user_errors
def fly_command(
    mission: Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)],
    policy: Annotated[str | None, policy_option("Required (or --checkpoint). A run directory flies its "
                                                "torch-free policy.npz when that is its final.pt's export.")] = None,
    checkpoint: CheckpointOption = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Connect, run the preflight, print the plan, stop.")] = False,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask before arming.")] = False,
    hold_s: Annotated[float, typer.Option("--hold-s", help="Hold the formation this long (vehicle seconds).")] = 10.0,
    end: Annotated[EndAction, typer.Option("--end", help="How the flight ends: land where they are, or RTL.")] = EndAction.land,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Control periods allowed to reach the formation.")] = 200,
    run_dir: Annotated[Path | None, typer.Option("--run-dir", help="The sitl-up run directory to find a detached "
                                                  "fleet in (default: the current swarm, else sitl-up's default).",
                                                  show_default=False)] = None,
    log: Annotated[Path | None, typer.Option("--log", help="Flight log path (default: RUN_DIR/flights/ or "
                                              "runs/flights/).", show_default=False)] = None,
    start_tolerance_m: Annotated[float, typer.Option(help="Preflight: each drone within this of its mission start.")] = 2.0,
    return_to_start: Annotated[bool | None, typer.Option(
        "--return-to-start/--no-return-to-start",
        help="Take off where the drones are and fly them back to their starts (layered transit, the same "
        "monitors) when they are farther than --start-tolerance-m from them (default: on for a sitl-up swarm, "
        "off for real copters).", show_default=False)] = None,
    connect_timeout_s: Annotated[float, typer.Option(help="Per-drone connection timeout, wall seconds.")] = 15.0,
    ready_timeout_s: Annotated[float, typer.Option(help="Health (GPS, EKF, armable) timeout, wall seconds.")] = 120.0,
    mqtt: MqttUrlOption = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Fly a formation: preflight, take off, fly to the starts, run the policy through the safety monitor until
    the formation is reached, hold, land. The last stdout line is a JSON summary.

    The swarm: --run-dir, else the current swarm (the one sitl-up started last), else sitl-up's default run
    dir, else the mission's drones[i].connect URLs (real copters); the first lines say which. A sitl-up swarm
    flies back to its starts first when the last flight left it elsewhere (--no-return-to-start turns that off).

    Exit codes: 0 formed, 1 formation not reached, 2 bad mission/policy (refused before anything connects),
    3 vehicle/preflight problem, or a drone not confirmed landed at the end, or no swarm found (as sitl-status),
    4 a safety monitor ended the flight, or the control loop failed (the policy raised or proposed NaN: outcome
    fault; drones landed), 130 interrupted (drones landed)."""
    import asyncio

    from swarmctl.fly.runtime import FlyOptions
    from swarmctl.mission.models import MAX_COORD_M, MAX_HOLD_S, MAX_STEPS

    check_number("--hold-s", hold_s, ge=0, le=MAX_HOLD_S)
    check_number("--max-steps", max_steps, ge=1, le=MAX_STEPS)
    check_number("--start-tolerance-m", start_tolerance_m, ge=0, le=MAX_COORD_M)
    check_number("--connect-timeout-s", connect_timeout_s, gt=0, le=MAX_WAIT_S)
    check_number("--ready-timeout-s", ready_timeout_s, gt=0, le=MAX_WAIT_S)
    from swarmctl.cli.render import make_console

    console = make_console(highlight=False, soft_wrap=True)
    opts = FlyOptions(hold_s=hold_s, end=end.value, max_steps=max_steps)
    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary
    from swarmctl.mission import load_mission

    sink = open_sink_from_options(mqtt, mission=load_mission(mission), role="fly", ca=mqtt_ca, cert=mqtt_cert,
                                  key=mqtt_key)
    try:
        out = asyncio.run(_fly_async(mission, policy, checkpoint, dry_run, yes, opts, run_dir, log,
                                     start_tolerance_m, connect_timeout_s, ready_timeout_s, console, sink=sink,
                                     return_to_start=return_to_start))
    finally:
        sink.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)
    if "result" not in out:
        typer.echo(json.dumps(out))
        if not out["preflight_ok"]:
            typer.echo(f"preflight failed: {'; '.join(out['failures'])}\n  hint: {out['hint']}", err=True)
            raise typer.Exit(3)
        return
    report_flight(out["result"])


def report_flight(result: FlightResult) -> None:
    """Print a flown flight's JSON summary as the last stdout line, then end with its exit code: its error (a
    ``SwarmctlError``, for the boundary to print) or ``typer.Exit``. A flight that ran always gets here, whatever
    ended it: ``fly`` returns a result for every failure, and lands first."""
    typer.echo(json.dumps(result.summary()))
    if result.error is not None:
        raise result.error
    if result.exit_code != 0:
        raise typer.Exit(result.exit_code)


def register(app: typer.Typer) -> None:
    """Add ``fly`` to the root app."""
    app.command("fly")(fly_command)
