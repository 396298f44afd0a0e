"""``swarmctl sim``: one episode of a classical policy on the surrogate, with an outcome table and a plot."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.options import MissionFile, SeedOption, StartsOption, check_number, policy_option
from swarmctl.errors import MissionError


@reports_user_errors
def sim(
    mission: MissionFile,
    policy: Annotated[str, policy_option("greedy: P-control + APF repulsion; orca: reciprocal velocity obstacles; "
                                                   "zero: hover.")] = "greedy",
    plot: Annotated[Path | None, typer.Option(help="Write a trajectory plot here (PNG, SVG, PDF).")] = None,
    seed: SeedOption = None,
    starts: StartsOption = None,
    threshold_m: Annotated[
        float | None, typer.Option("--threshold-m", help="Success radius, m (default: the last stage's).")
    ] = None,
) -> None:
    """Run one surrogate episode of a policy (default: the greedy baseline); print the outcome, optionally plot it.

    A mission with a formation sequence flies all of it; the plot marks each formation's targets. It flies the
    training world: with training.shielded, through the flight's speed clamp and shields."""
    _run(mission, policy, plot, seed, starts, threshold_m)


def _run(mission_path: Path, policy: str, plot: Path | None, seed: int | None,
         starts: str | None, threshold_m: float | None) -> None:
    from rich.table import Table

    from swarmctl.cli.render import make_console
    from swarmctl.mission import load_mission
    from swarmctl.mission.models import MAX_COORD_M, MAX_SEED
    from swarmctl.pipeline.episode import eval_seed, eval_starts, run_episode
    from swarmctl.pipeline.policy import BUILTIN, resolve_policy

    check_number("--seed", seed, ge=0, le=MAX_SEED)
    check_number("--threshold-m", threshold_m, gt=0, le=MAX_COORD_M)
    m = load_mission(mission_path)
    if plot is not None and not plot.parent.exists():
        raise MissionError(f"cannot write the plot {str(plot)!r}: folder {str(plot.parent)!r} does not exist",
                           hint="create the folder or pick another --plot path")
    if policy not in BUILTIN:
        from swarmctl.pipeline.train import setup_torch

        setup_torch()
    pol = resolve_policy(policy, m)
    seed = eval_seed(m) if seed is None else seed
    starts = eval_starts(m, starts)
    rec = run_episode(m, pol, seed=seed, starts=starts, threshold_m=threshold_m)

    console = make_console()
    elapsed_s = rec.steps * rec.control_period_s
    summary = Table(title=f"{m.name}: {pol.label}, {m.n_drones} drones", show_header=False)
    summary.add_column("key", style="bold")
    summary.add_column("value")
    summary.add_row("starts (seed)", f"{starts} (seed {seed})")
    summary.add_row("outcome", rec.outcome)
    summary.add_row("steps", f"{rec.steps} x {rec.control_period_s:g} s = {elapsed_s:.1f} s")
    summary.add_row("time to formation", f"{elapsed_s:.1f} s" if rec.success else "not reached")
    summary.add_row("success radius", f"{rec.threshold_m:g} m")
    if m.is_sequence:
        reached = len(rec.phase_changes_s) + int(rec.success)
        at = ", ".join(f"{t:.1f} s" for t in rec.phase_changes_s) or "none"
        summary.add_row("formations", f"{reached} of {len(m.phases)} reached (changes at {at})")
    summary.add_row("min separation", f"{rec.min_separation_m:.2f} m (collision at {m.reward.s2_m:g} m)")
    console.print(summary)

    drones = Table(title="per drone")
    for col in ("drone", "start (m)", "target (m)", "final (m)", "final distance (m)", "within radius",
                "return"):
        drones.add_column(col, justify="right")
    final = rec.pos_m[-1]
    for i in range(m.n_drones):
        drones.add_row(
            f"uav_{i}",
            _xy(rec.pos_m[0, i]),
            _xy(rec.phase_targets_m[-1][i]),
            _xy(final[i]),
            f"{rec.final_dist_m[i]:.2f}",
            "yes" if rec.final_dist_m[i] < rec.threshold_m else "no",
            f"{rec.episode_return[i]:.1f}",
        )
    console.print(drones)

    if plot is not None:
        from swarmctl.plots import plot_trajectories

        a = m.arena
        plot_trajectories(
            plot, rec.pos_m, rec.pos_m[0], rec.phase_targets_m[-1], rec.threshold_m,
            title=f"{m.name}: {pol.label}, {rec.outcome} after {elapsed_s:.1f} s",
            bounds_m=(a.x_min_m, a.x_max_m, a.y_min_m, a.y_max_m),
            earlier_targets_m=rec.phase_targets_m[:-1],
        )
        console.print(f"plot written to {plot}")


def _xy(v: np.ndarray) -> str:
    return f"({v[0]:.2f}, {v[1]:.2f})"


def register(app: typer.Typer) -> None:
    """Add ``sim`` to the root app."""
    app.command("sim")(sim)
