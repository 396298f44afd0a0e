"""``swarmctl sim``: one episode of a classical policy on the surrogate, with an outcome table and a plot."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.errors import MissionError


class PolicyName(StrEnum):
    """Policies ``swarmctl sim`` can run without a checkpoint."""

    greedy = "greedy"
    zero = "zero"


class StartsName(StrEnum):
    """Start position modes (see docs/surrogate.md)."""

    fixed = "fixed"
    jitter = "jitter"
    random = "random"


@dataclass(frozen=True)
class EpisodeRecord:
    """One recorded episode.

    Shapes:
        pos_m: (T + 1, A, 2) (the start included); final_dist_m, episode_return: (A,).
    """

    pos_m: np.ndarray
    steps: int
    success: bool
    crashed: bool
    out_of_bounds: bool
    truncated: bool
    min_separation_m: float
    final_dist_m: np.ndarray
    episode_return: np.ndarray
    threshold_m: float
    control_period_s: float

    @property
    def outcome(self) -> str:
        """``success``, ``crash``, ``out of bounds`` or ``time limit``."""
        if self.success:
            return "success"
        if self.crashed:
            return "crash"
        if self.out_of_bounds and not self.truncated:
            return "out of bounds"
        return "time limit"


def run_episode(mission, policy: str, *, seed: int | None, starts: str | None,  # noqa: ANN001
                threshold_m: float | None) -> EpisodeRecord:
    """Run one surrogate episode (E = 1) of ``policy`` (``greedy`` or ``zero``) and record it."""
    from swarmctl.envs import FormationEnv
    from swarmctl.sim.greedy import GreedyParams, greedy_actions

    env = FormationEnv(mission, num_envs=1, threshold_m=threshold_m, starts=starts, seed=seed)
    gp = GreedyParams.from_mission(mission)
    _, info = env.reset()
    path = [info["pos_m"][0]]
    min_sep = float(info["min_separation_m"][0])
    zero = np.zeros((1, env.num_agents, 2))
    while True:
        if policy == "greedy":
            actions = greedy_actions(env.world.pos_m, env.world.vel_m_s, env.targets_m, gp)
        else:
            actions = zero
        _, _, terminated, truncated, info = env.step(actions)
        path.append(info["pos_m"][0])
        min_sep = min(min_sep, float(info["min_separation_m"][0]))
        if terminated[0] or truncated[0]:
            break
    return EpisodeRecord(
        pos_m=np.stack(path),
        steps=int(info["episode_length"][0]),
        success=bool(info["success"][0]),
        crashed=bool(info["crashed"][0]),
        out_of_bounds=bool(info["out_of_bounds"][0]),
        truncated=bool(truncated[0]),
        min_separation_m=min_sep,
        final_dist_m=info["dist_m"][0].copy(),
        episode_return=info["episode_return"][0].copy(),
        threshold_m=env.threshold_m,
        control_period_s=env.control_period_s,
    )


MissionArg = Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)]


@reports_user_errors
def sim(
    mission: MissionArg,
    policy: Annotated[PolicyName, typer.Option(help="greedy: P-control + APF repulsion; zero: hover.")] = (
        PolicyName.greedy
    ),
    plot: Annotated[Path | None, typer.Option(help="Write a trajectory plot here (PNG, SVG, PDF).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed for the start positions (default: training.seed).")] = None,
    starts: Annotated[
        StartsName | None, typer.Option(help="Start positions (default: training.starts).")
    ] = None,
    threshold_m: Annotated[
        float | None, typer.Option("--threshold-m", help="Success radius, m (default: the last stage's).")
    ] = None,
) -> None:
    """Run one episode of a classical policy on the surrogate; print the outcome, optionally plot it."""
    _run(mission, policy, plot, seed, starts, threshold_m)


def _run(mission_path: Path, policy: PolicyName, plot: Path | None, seed: int | None,
         starts: StartsName | None, threshold_m: float | None) -> None:
    from rich.console import Console
    from rich.table import Table

    from swarmctl.mission import load_mission

    m = load_mission(mission_path)
    if threshold_m is not None and not threshold_m > 0:
        raise MissionError(f"--threshold-m must be > 0, got {threshold_m}", hint="e.g. --threshold-m 1.0")
    if plot is not None and not plot.parent.exists():
        raise MissionError(f"cannot write the plot {str(plot)!r}: folder {str(plot.parent)!r} does not exist",
                           hint="create the folder or pick another --plot path")
    rec = run_episode(m, policy.value, seed=seed, starts=starts.value if starts else None,
                      threshold_m=threshold_m)

    console = Console(width=120)
    elapsed_s = rec.steps * rec.control_period_s
    summary = Table(title=f"{m.name}: policy {policy.value}, {m.n_drones} drones", show_header=False)
    summary.add_column("key", style="bold")
    summary.add_column("value")
    summary.add_row("outcome", rec.outcome)
    summary.add_row("steps", f"{rec.steps} x {rec.control_period_s:g} s = {elapsed_s:.1f} s")
    summary.add_row("time to formation", f"{elapsed_s:.1f} s" if rec.success else "not reached")
    summary.add_row("success radius", f"{rec.threshold_m:g} m")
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
            _xy(m.targets_m[i]),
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
            plot, rec.pos_m, rec.pos_m[0], m.targets_m, rec.threshold_m,
            title=f"{m.name}: {policy.value}, {rec.outcome} after {elapsed_s:.1f} s",
            bounds_m=(a.x_min_m, a.x_max_m, a.y_min_m, a.y_max_m),
        )
        console.print(f"plot written to {plot}")


def _xy(v: np.ndarray) -> str:
    return f"({v[0]:.2f}, {v[1]:.2f})"


def register(app: typer.Typer) -> None:
    """Add ``sim`` to the root app."""
    app.command("sim")(sim)
