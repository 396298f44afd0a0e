"""``swarmctl sitl-identify``: fly velocity step tests on a SITL swarm and fit the surrogate's dynamics to them."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from swarmctl.cli.boundary import cancel_on_stop_signals, reports_user_errors
from swarmctl.cli.options import MAX_WAIT_S, check_number
from swarmctl.errors import Interrupted, MissionError, SwarmctlError

if TYPE_CHECKING:
    from rich.console import Console

    from swarmctl.mission import Mission
    from swarmctl.sim.identify import FitResult, StepRecord
    from swarmctl.vehicles.step_response import StepPlan, StepTestResult
    from swarmctl.vehicles.swarm import Endpoints

MissionArg = Annotated[Path, typer.Argument(help="Mission YAML file (its dynamics: block is the starting point).",
                                            show_default=False)]


@reports_user_errors
def sitl_identify(
    mission: MissionArg,
    run_dir: Annotated[Path | None, typer.Option(
        "--run-dir", help="The sitl-up run directory of the swarm (default: the current swarm, else sitl-up's "
        "default).")] = None,
    speed_m_s: Annotated[float | None, typer.Option(
        "--speed-m-s", help="Step speed, m/s (default: the flight's speed clamp, the lower of safety.max_speed_m_s "
        "and dynamics.max_speed_m_s: the fit covers what the monitor lets a drone fly, and a copter slower than "
        "that shows its cap; faster steps fit a cap the flight never reaches and move the policy's action scale, "
        "dynamics.max_speed_m_s).")] = None,
    step_s: Annotated[float, typer.Option("--step-s", help="How long each step is held, vehicle seconds.")] = 2.0,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Arm and fly without asking.")] = False,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Write a copy of the mission with the fitted dynamics here (YAML).")] = None,
    log: Annotated[Path | None, typer.Option(
        "--log", help="Write every setpoint and velocity sample here (JSONL), to fit again with --from-log.")] = None,
    from_log: Annotated[Path | None, typer.Option(
        "--from-log", help="Fit a step log written by --log instead of flying.")] = None,
    connect_timeout_s: Annotated[float, typer.Option(help="Per-drone connection timeout, wall seconds.")] = 15.0,
    ready_timeout_s: Annotated[float, typer.Option(help="Per-drone readiness timeout, wall seconds.")] = 120.0,
) -> None:
    """Fly velocity step tests on the SITL swarm, fit the surrogate's max speed, acceleration limit and time
    constant by least squares, and print the fitted dynamics: block with the fit error before and after."""
    from swarmctl.cli.render import make_console
    from swarmctl.mission import load_mission
    from swarmctl.mission.models import MAX_SPEED_M_S
    from swarmctl.sim.dynamics import DynamicsParams
    from swarmctl.sim.identify import fit_dynamics

    check_number("--speed-m-s", speed_m_s, gt=0, le=2 * MAX_SPEED_M_S)
    check_number("--step-s", step_s, gt=0, le=60.0)
    check_number("--connect-timeout-s", connect_timeout_s, gt=0, le=MAX_WAIT_S)
    check_number("--ready-timeout-s", ready_timeout_s, gt=0, le=MAX_WAIT_S)
    console = make_console(min_width=120)
    m = load_mission(mission)
    start = DynamicsParams.from_mission(m)
    if out is not None and not out.parent.exists():
        raise MissionError(f"cannot write {str(out)!r}: folder {str(out.parent)!r} does not exist",
                           hint="create the folder or pick another --out path")
    if from_log is not None:
        from swarmctl.vehicles.step_response import read_step_log

        header, records = read_step_log(from_log)
        if len(records) != m.n_drones:
            raise MissionError(f"step log {from_log} has {len(records)} drones but mission {m.name!r} has "
                               f"{m.n_drones}", hint="fit it with the mission it was flown with")
        source = f"step log {from_log} ({header.get('timing', 'arrival')} timing)"
    else:
        records, source = _fly(m, mission, run_dir, speed_m_s, step_s, yes, log, connect_timeout_s,
                               ready_timeout_s, console)
    with console.status("fitting"):
        fit = fit_dynamics(records, start)
    if out is not None:
        _write_fitted_mission(mission, out, fit, source)
        console.print(f"mission with the fitted dynamics written to {out}")
    render_fit(fit, m, source, console)  # last: the dynamics: block ends the output, ready to paste


def _write_fitted_mission(mission_path: Path, out: Path, fit: FitResult, source: str) -> None:
    """The mission file as written, with its ``dynamics:`` block set to the fit (nothing else added)."""
    import yaml

    from swarmctl.mission import load_mission

    raw = yaml.safe_load(mission_path.read_text())
    raw["dynamics"] = {**(raw.get("dynamics") or {}), **fit.as_dict()}
    out.write_text(f"# {raw.get('name', mission_path.stem)} with dynamics fitted by swarmctl sitl-identify from "
                   f"{source}\n" + yaml.safe_dump(raw, sort_keys=False))
    load_mission(out)  # what train will read: it must load as it is


def _fly(m: Mission, mission_path: Path, run_dir: Path | None, speed_m_s: float | None, step_s: float, yes: bool,
         log: Path | None, connect_timeout_s: float, ready_timeout_s: float,
         console: Console) -> tuple[list[StepRecord], str]:
    import asyncio

    from swarmctl.vehicles.step_response import default_step_speed_m_s, plan_for_mission

    speed = default_step_speed_m_s(m) if speed_m_s is None else speed_m_s
    plan = plan_for_mission(m, speed, step_s)  # a plan that cannot fit the geofence fails before connecting
    eps, status_ports = _sitl_endpoints(m, mission_path, run_dir)
    for note in eps.notes:
        console.print(f"[dim]{note}[/]")
    console.print(f"swarm: {len(eps.drones)} drones from {eps.source} (speedup {eps.speedup:g}"
                  f"{', surrogate copters' if eps.surrogate else ''})")
    console.print(f"plan: take off to {m.altitude_m:g} m, fly to the starts, then {len(plan.steps_m_s)} steps of "
                  f"{plan.periods_per_step * m.control_period_s:g} s at up to {speed:g} m/s (every drone the same, "
                  f"so the formation only translates), about {plan.duration_s:.0f} s of vehicle time, then land")
    if not yes:
        if not typer.confirm(f"arm and fly {m.n_drones} drones?", default=False):
            raise SwarmctlError("not confirmed: nothing armed", hint="pass --yes to skip the question")
    meta = {"mission": m.name, "source": eps.source, "speedup": eps.speedup, "surrogate": eps.surrogate}
    try:
        result = asyncio.run(_fly_async(m, eps, status_ports, plan, log, meta, connect_timeout_s, ready_timeout_s))
    except (KeyboardInterrupt, asyncio.CancelledError):
        raise Interrupted("interrupted: the step test was stopped and the drones told to land") from None
    for note in result.notes:
        console.print(f"note: {note}")
    console.print(f"timing: {_TIMING[result.timing]}")
    if log is not None:
        console.print(f"step log written to {log}")
    return result.records, eps.source


_TIMING = {
    "vehicle": "each sample's own vehicle time (LOCAL_POSITION_NED time_boot_ms on the status links)",
    "arrival": "arrival stamps on the swarm clock (noisier under load and at high speedups)",
}


async def _fly_async(m: Mission, eps: Endpoints, status_ports: list[int], plan: StepPlan, log: Path | None,
                     meta: dict[str, Any], connect_timeout_s: float, ready_timeout_s: float) -> StepTestResult:
    import asyncio

    from swarmctl.vehicles.step_response import run_step_test
    from swarmctl.vehicles.swarm import open_swarm

    # Ctrl-C and SIGTERM cancel the flight once, so run_step_test's finally lands the drones.
    cancel_on_stop_signals(asyncio.current_task())

    async with open_swarm(m, eps, connect_timeout_s=connect_timeout_s, ready_timeout_s=ready_timeout_s) as swarm:
        return await run_step_test(swarm, plan, status_ports=status_ports, log_path=log, meta=meta)


def _sitl_endpoints(m: Mission, mission_path: Path, run_dir: Path | None) -> tuple[Endpoints, list[int]]:
    """The swarm's flight endpoints and status ports: --run-dir, else the current swarm, else the default run dir
    (no swarm there: the same VehicleError as sitl-status and fly, exit 3)."""
    from swarmctl.sitl import launcher
    from swarmctl.vehicles.swarm import endpoints

    eps = endpoints(m, run_dir, prefer="sitl", mission_path=mission_path)
    assert eps.run_dir is not None  # prefer="sitl" returns a sitl-up swarm or raises
    state = launcher.read_state(eps.run_dir)
    ports = [inst.status_port for inst in sorted(state.instances, key=lambda inst: inst.drone_id)]
    return eps, ports


def render_fit(fit: FitResult, m: Mission, source: str, console: Console) -> None:
    """The before/after table, per drone and overall, the fitted constants and the dynamics: block."""
    from rich.table import Table

    from swarmctl.sim.identify import PARAM_NAMES, dynamics_yaml

    table = Table(title=f"{m.name}: velocity fit error (RMS, m/s) from {source}")
    for col in ("drone", "samples", "before", "after"):
        table.add_column(col, justify="right")
    for i, d in enumerate(fit.drone_ids):
        table.add_row(f"uav_{d}", str(int(fit.n_samples[i])), f"{fit.rms_before_m_s[i]:.3f}",
                      f"{fit.rms_after_m_s[i]:.3f}")
    table.add_row("all", str(int(fit.n_samples.sum())), f"{fit.overall_before_m_s:.3f}",
                  f"{fit.overall_after_m_s:.3f}", style="bold")
    console.print(table)

    params = Table(title="dynamics")
    for col in ("parameter", "mission", "fitted", "+/- (1 sigma)", "constrained"):
        params.add_column(col, justify="right")
    changed = []
    for name in (*PARAM_NAMES, "delay_s"):
        err = fit.stderr.get(name, float("inf"))
        before, after = getattr(fit.start, name), getattr(fit.fitted, name)
        excited = fit.excited.get(name, err < float("inf"))
        params.add_row(name, f"{before:.4g}", f"{after:.4g}", f"{err:.2g}" if err < float("inf") else "-",
                       "yes" if excited else "no")
        if f"{before:.4g}" != f"{after:.4g}":
            changed.append(f"{name} {before:.4g} -> {after:.4g}")
    console.print(params)
    if fit.latency_s < 0:
        console.print(f"note: the fitted delay is negative ({fit.latency_s:.3g} s): the setpoint and telemetry "
                      "clocks disagree; the surrogate's delay_s is 0")
    console.print(f"changed against the mission ({fit.fitted.model} model): "
                  + ("; ".join(changed) if changed else "nothing"), markup=False, highlight=False)
    for note in fit.notes:
        console.print(f"note: {note}")
    if fit.kept_start:
        console.print("note: no fit beat the mission's constants; they are kept")
    console.print(f"# fitted by swarmctl sitl-identify: RMS velocity error {fit.overall_before_m_s:.3f} -> "
                  f"{fit.overall_after_m_s:.3f} m/s", markup=False, highlight=False)
    console.print(dynamics_yaml(fit.fitted), end="", markup=False, highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``sitl-identify`` to the root app."""
    app.command("sitl-identify")(sitl_identify)
