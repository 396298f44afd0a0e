"""The ``swarmctl`` Typer app. Each command group lives in its own module and registers itself here.

Heavy imports (torch, mavsdk, aiomqtt) happen inside commands, so ``swarmctl --help`` stays fast.
"""

from __future__ import annotations

import typer

from swarmctl import __version__
from swarmctl.cli.grammar import SwarmctlGroup, apply_grammar

app = typer.Typer(
    name="swarmctl",
    help="Train, check and fly drone formations from one mission file: MADDPG on a fast surrogate sim, "
    "ArduPilot SITL swarms, real copters over MAVSDK, telemetry over MQTT.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=SwarmctlGroup,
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


# Command groups register themselves, in the order a user meets them: mission -> surrogate -> training ->
# SITL -> flight -> telemetry. `swarmctl --help` lists them in this order.
from swarmctl.cli import (  # noqa: E402
    agent_cmd,
    eval_cmd,
    fly_cmd,
    identify_cmd,
    mission_cmd,
    monitor_cmd,
    plot_cmd,
    sim_cmd,
    sitl_cmd,
    sitl_fetch_cmd,
    sweep_cmd,
    train_cmd,
)

for _module in (
    mission_cmd,
    sim_cmd,
    train_cmd,
    eval_cmd,
    sweep_cmd,
    sitl_fetch_cmd,
    sitl_cmd,
    identify_cmd,
    fly_cmd,
    agent_cmd,
    plot_cmd,
    monitor_cmd,
):
    _module.register(app)
apply_grammar(app)  # every command, a new one too, draws its help in one grammar (docs/cli.md)


def main() -> None:
    """Console-script entry point."""
    app()
