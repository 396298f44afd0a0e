"""``swarmctl mission validate|show|schema|new``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.options import check_number
from swarmctl.errors import MissionError

mission_app = typer.Typer(help="Check, show and create mission files.", no_args_is_help=True)

MissionFile = Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)]


@mission_app.command()
@reports_user_errors
def validate(mission: MissionFile) -> None:
    """Check a mission file; print a one-line summary when it is valid (exit 2 and every bad field if not)."""
    from swarmctl.mission import load_mission

    m = load_mission(mission)
    targets = ", ".join(f"({x:g}, {y:g})" for x, y in m.targets_m.round(3).tolist())
    if m.is_sequence:  # the later formations are assigned in flight, from where the drones are
        targets += f", then {len(m.phases) - 1} more formations ({' -> '.join(str(p.shape or 'targets_m') for p in m.phases)})"
    typer.echo(
        f"ok  {m.name}: {m.n_drones} drones, targets {targets}, observation {m.observation}, "
        f"stages {m.curriculum.thresholds_m} m, fingerprint {m.fingerprint()}"
    )


@mission_app.command()
@reports_user_errors
def show(mission: MissionFile) -> None:
    """Print the resolved mission as YAML, every default included, plus the assigned targets."""
    from swarmctl.mission import dump_mission, load_mission

    m = load_mission(mission)
    typer.echo(dump_mission(m), nl=False)
    typer.echo("# resolved targets (drone i -> target i), mission frame metres"
               + (" (the first formation; the later ones are assigned in flight):" if m.is_sequence else ":"))
    for i, (x, y) in enumerate(m.targets_m.tolist()):
        typer.echo(f"#   uav_{i}: [{x:.3f}, {y:.3f}]")


@mission_app.command()
def schema() -> None:
    """Print the mission JSON schema (for editors such as VS Code's YAML extension)."""
    from swarmctl.mission import Mission

    typer.echo(json.dumps(Mission.model_json_schema(), indent=2))


TEMPLATE = """\
# swarmctl mission: {n} drones, {shape}. Every field is explained in docs/missions.md.
name: {name}
# Geodetic origin of the mission frame (ENU metres: x east, y north). Default: ArduPilot's SITL home.
origin: {{lat_deg: -35.363262, lon_deg: 149.165237, alt_m: 584.0}}
altitude_m: 5.0          # flight altitude of the 2-D formation plane, metres
control_period_s: 0.3    # one policy step (the paper: 0.3 s)
drones:                  # start_m in the mission frame; connect: a MAVSDK URL for real flight
{drones}
formation:
{formation}
  assignment: {assignment}  # fixed: drone i -> slot i; optimal: minimum total distance (Hungarian)
arena: {{x_min_m: -{half:g}, x_max_m: {half:g}, y_min_m: -{half:g}, y_max_m: {half:g}}}
curriculum:
  stages:                # success radius per stage, loosest first; each stage warm-starts from the last
    - {{threshold_m: 3.0}}
    - {{threshold_m: 2.0}}
    - {{threshold_m: 1.0}}
safety:
  min_separation_m: 1.0
  max_speed_m_s: 2.0
"""


@mission_app.command()
@reports_user_errors
def new(
    shape: Annotated[Literal["triangle", "line", "circle", "grid"], typer.Option(help="The formation's shape.")] = "triangle",
    n: Annotated[int, typer.Option("-n", "--drones", help="Number of drones.")] = 3,
    size_m: Annotated[float, typer.Option(help="Circumradius (triangle/circle) or spacing (line/grid), metres.")] = 5.0,
    name: Annotated[str, typer.Option(help="Mission name.")] = "my-formation",
    assignment: Annotated[Literal["fixed", "optimal"], typer.Option(
        help="fixed: drone i flies to slot i; optimal: the slots are assigned to minimise the total distance.")] = "optimal",
) -> None:
    """Print a commented mission template: `swarmctl mission new --shape triangle -n 3 > m.yaml`."""
    from swarmctl.mission import mission_from_yaml
    from swarmctl.mission.models import MAX_COORD_M, MAX_DRONES

    check_number("-n", n, ge=1, le=MAX_DRONES)
    check_number("--size-m", size_m, gt=0, le=MAX_COORD_M)
    if shape == "triangle" and n != 3:
        raise MissionError(f"--shape triangle needs -n 3, got {n}", hint="use --shape circle for other counts")
    # Starts on a line along y through the origin, 2.5 m apart: clear of every generated slot spacing.
    starts = [(0.0, round((i - (n - 1) / 2) * 2.5, 3)) for i in range(n)]
    drones = "\n".join(f"  - start_m: [{x}, {y}]" for x, y in starts)
    if shape in ("triangle", "circle"):
        formation = f"  shape: {shape}\n  circumradius_m: {size_m:g}\n  center_m: [0.0, 0.0]\n  rotation_deg: 0.0"
    else:
        formation = f"  shape: {shape}\n  spacing_m: {size_m:g}\n  center_m: [0.0, 0.0]\n  rotation_deg: 0.0"
    extent = max(abs(y) for _, y in starts) + size_m * max(1, n if shape == "line" else 1) + 3
    text = TEMPLATE.format(
        n=n, shape=shape, name=name, drones=drones, formation=formation, assignment=assignment, half=round(extent)
    )
    mission_from_yaml(text, source="<generated template>")  # never print a template that fails
    typer.echo(text, nl=False)


@mission_app.command()
def reference() -> None:
    """Print the mission field reference (the tables in docs/missions.md), rendered from the models."""
    from swarmctl.mission.reference import render_reference

    typer.echo(render_reference(), nl=False)


def register(app: typer.Typer) -> None:
    """Add the ``mission`` group to the root app."""
    app.add_typer(mission_app, name="mission")
