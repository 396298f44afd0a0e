"""The ``swarmctl`` Typer app. Each command group lives in its own module and registers itself here.

Heavy imports (torch, mavsdk, aiomqtt) happen inside commands, so ``swarmctl --help`` stays fast.
"""

from __future__ import annotations

import typer

from swarmctl import __version__

app = typer.Typer(
    name="swarmctl",
    help="Train, check and fly drone formations from one mission file: MADDPG on a fast surrogate sim, "
    "ArduPilot SITL swarms, real copters over MAVSDK, telemetry over MQTT.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"swarmctl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """swarmctl: mission file -> trained policy -> SITL check -> real flight."""


# Command groups register themselves; keep one line per module.
from swarmctl.cli import fly_cmd  # noqa: E402
from swarmctl.cli import identify_cmd  # noqa: E402
from swarmctl.cli import mission_cmd  # noqa: E402
from swarmctl.cli import monitor_cmd  # noqa: E402
from swarmctl.cli import plot_cmd  # noqa: E402
from swarmctl.cli import sim_cmd  # noqa: E402
from swarmctl.cli import sitl_cmd  # noqa: E402
from swarmctl.cli import sitl_fetch_cmd  # noqa: E402
from swarmctl.cli import train_cmd  # noqa: E402

identify_cmd.register(app)
fly_cmd.register(app)
mission_cmd.register(app)
monitor_cmd.register(app)
plot_cmd.register(app)
sim_cmd.register(app)
sitl_cmd.register(app)
sitl_fetch_cmd.register(app)
train_cmd.register(app)


def main() -> None:
    """Console-script entry point."""
    app()
