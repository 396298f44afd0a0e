"""``swarmctl plot FLIGHTLOG``: draw a flight log (trajectories, formation error, minimum separation)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from swarmctl.cli.boundary import reports_user_errors


@reports_user_errors
def plot_command(
    flightlog: Annotated[Path, typer.Argument(help="A flight log written by swarmctl fly (JSONL).", show_default=False)],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Image to write (default: the log's name with "
                                              ".png).", show_default=False)] = None,
) -> None:
    """Draw a flight log: the trajectories in the mission frame, the formation error over time and the minimum
    separation over time (steps where the safety monitor held or landed are shaded)."""
    from swarmctl.plots import plot_flightlog
    from swarmctl.telemetry.flightlog import read_flightlog

    record = read_flightlog(flightlog)
    target = out if out is not None else flightlog.with_suffix(".png")
    plot_flightlog(target, record)
    s = record.summary or {}
    typer.echo(f"wrote {target}: {len(record.t_s)} steps, outcome {s.get('outcome', 'unknown (no summary line)')}")


def register(app: typer.Typer) -> None:
    """Add ``plot`` to the root app."""
    app.command("plot")(plot_command)
