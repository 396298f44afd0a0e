"""Drawing the library core's results and events with rich: eval tables, the sim gap, training progress."""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table

    from swarmctl.learn.evaluate import EvalReport
    from swarmctl.pipeline.evaluate import GoNoGo, SimGap
    from swarmctl.pipeline.events import Event


PIPE_WIDTH = 400
"""Columns a console draws into when its stream is not a terminal (a pipe, a file, a CI log), and no $COLUMNS is
set: wide enough that no table or line is wrapped or cut off at rich's default of 80 (docs/cli.md)."""


def make_console(*, stderr: bool = False, min_width: int = 0, **kwargs: Any) -> Console:
    """The console a command prints with: the terminal's width on a terminal (at least ``min_width``), and
    ``PIPE_WIDTH`` with no soft wrapping when its output goes to a pipe or file (unless $COLUMNS says otherwise)."""
    from rich.console import Console

    probe = Console(stderr=stderr)
    if probe.is_terminal or os.environ.get("COLUMNS"):
        return Console(stderr=stderr, width=max(min_width, probe.width), **kwargs)
    return Console(stderr=stderr, width=PIPE_WIDTH, **{"soft_wrap": True, **kwargs})


def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}{unit}"


def eval_rows(report: EvalReport, verdict: GoNoGo | None = None) -> list[tuple[str, str]]:
    """The evaluation summary as (metric, value) rows, the verdict last."""
    s = report.summary()
    rows = [
        ("episodes", str(s["episodes"])),
    ]
    ctx = report.context
    if "starts" in ctx or "seed" in ctx:
        rows.append(("starts (seed)", f"{ctx.get('starts', '-')} (seed {ctx.get('seed', '-')})"))
    rows += [
        (f"success rate (all within {report.threshold_m:g} m)", f"{100 * s['success_rate']:.1f} %"),
        ("time to formation (successful)", _fmt(s["time_to_formation_s"], " s")),
        ("final formation RMS error", _fmt(s["final_rms_error_m"], " m", 3)),
        ("in formation at the end", f"{100 * s['in_formation_at_end_rate']:.1f} %"),
        ("min pairwise separation (worst / mean)", f"{s['min_separation_m']:.2f} / {s['min_separation_mean_m']:.2f} m"),
        ("collisions (episodes)", str(s["collisions"])),
        ("near-misses (episodes)", str(s["near_misses"])),
        ("boundary exits (episodes)", str(s["boundary_exits"])),
        ("overshoot (mean / max)", f"{s['overshoot_m']:.2f} / {s['overshoot_max_m']:.2f} m"),
    ]
    if s.get("shield_interventions_per_episode") is not None:
        rows.append(("shield interventions per episode (mean / max)",
                     f"{s['shield_interventions_per_episode']:.1f} / {s['shield_interventions_max']}"))
    if s.get("deadlocks") is not None:
        rows.append(("deadlocks (episodes; longest stall)", f"{s['deadlocks']} ({s['longest_stall_s']:.1f} s)"))
    rows.append(("path length per drone", _fmt(s["path_length_m"], " m")))
    if verdict is not None:
        rows.append(("safety monitor in the loop", "on (clamp + shields, as fly)" if verdict.safety
                     else "off (raw policy; fly flies with it)"))
        rows.append((f"verdict (success bar {100 * verdict.success_bar:g} %)", verdict.label))
    return rows


def eval_table(report: EvalReport, title: str = "evaluation", verdict: GoNoGo | None = None) -> Table:
    """The evaluation summary as a table, ending with the verdict when one is given (its reasons:
    ``verdict_lines``)."""
    from rich.table import Table

    t = Table(title=title, show_header=True, header_style="bold")
    t.add_column("metric")
    t.add_column("value", justify="right")
    for metric, value in eval_rows(report, verdict):
        t.add_row(metric, _verdict_style(value) if metric.startswith("verdict") else value)
    return t


def compare_table(columns: list[tuple[str, EvalReport, GoNoGo | None]], title: str = "comparison") -> Table:
    """Several evaluations side by side (the same metrics, one column each, the verdicts last)."""
    from rich.table import Table

    t = Table(title=title, show_header=True, header_style="bold")
    t.add_column("metric")
    rows = [eval_rows(report, verdict) for _, report, verdict in columns]
    for label, _, _ in columns:
        t.add_column(label, justify="right")
    for i, (metric, _) in enumerate(rows[0]):
        values = [r[i][1] for r in rows]
        t.add_row(metric, *(_verdict_style(v) if metric.startswith("verdict") else v for v in values))
    return t


def _verdict_style(label: str) -> str:
    return "[bold green]GO[/]" if label == "GO" else "[bold red]NO-GO[/]" if label == "NO-GO" else label


def verdict_lines(verdict: GoNoGo, who: str = "") -> list[str]:
    """The verdict and every reason, one line each (for under the table)."""
    head = f"verdict{' for ' + who if who else ''}: {_verdict_style(verdict.label)}"
    if verdict.go:
        extra = "" if verdict.safety else " (without the safety monitor: fly flies with it; check again with it on)"
        return [f"{head}: no collision, no pass below the minimum separation, no deadlock, success at or above "
                f"{100 * verdict.success_bar:g} %{extra}"]
    return [head, *(f"  - {r}" for r in verdict.reasons)]


def sim_gap_table(gap: SimGap, agent_names: list[str]) -> Table:
    """Surrogate vs live, per episode and drone."""
    from rich.table import Table

    t = Table(title="sim gap: same policy, same starts (surrogate vs live)")
    t.add_column("episode")
    for name in agent_names:
        t.add_column(f"{name} RMS diff", justify="right")
    t.add_column("success sur/live")
    t.add_column("time to formation sur/live", justify="right")

    def ttf(v: float) -> str:
        return "-" if not math.isfinite(v) else f"{v:.1f} s"

    for k in range(gap.traj_rms_m.shape[0]):
        t.add_row(
            str(k), *[f"{v:.2f} m" for v in gap.traj_rms_m[k]],
            f"{'yes' if gap.success_surrogate[k] else 'no'}/{'yes' if gap.success_live[k] else 'no'}",
            f"{ttf(gap.ttf_surrogate_s[k])} / {ttf(gap.ttf_live_s[k])}",
        )
    return t


def print_notes(console: Console) -> Any:
    """An event handler that prints ``Note`` events (warnings as ``note:``) and ignores the rest."""
    from swarmctl.pipeline.events import Note

    def handle(event: Event) -> None:
        if isinstance(event, Note):
            console.print(f"[yellow]note:[/] {event.text}" if event.level == "warning" else event.text)

    return handle


class TrainingView:
    """Draws a training run's events: a progress bar per curriculum stage, and a line per milestone."""

    def __init__(self, console: Console) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = console
        self.live = console.is_terminal
        """On a terminal the bars redraw in place; to a pipe each stage's bar prints once, with its stage line."""
        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(bar_width=24),
            TextColumn("ep {task.completed:>4.0f}/{task.total:.0f}"),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=console,
            transient=False,
            disable=not self.live,
        )
        self._tasks: dict[int, Any] = {}
        self._stages: tuple[tuple[float, int], ...] = ()
        self._notes = print_notes(console)

    def _task(self, stage: int) -> Any:
        if stage not in self._tasks:
            threshold_m, max_episodes = self._stages[stage]
            self._tasks[stage] = self.progress.add_task(
                f"stage {stage + 1}/{len(self._stages)} d_done {threshold_m:g} m", total=max_episodes, info="")
        return self._tasks[stage]

    def stop(self) -> None:
        self.progress.stop()

    def __call__(self, event: Event) -> None:
        from swarmctl.pipeline import events as ev

        out = self.progress.console
        if isinstance(event, ev.Resumed):
            out.print(f"resuming {event.run_dir} at stage {event.stage + 1}/{event.num_stages}, episode "
                      f"{event.episodes}, {event.updates} updates, buffer {event.buffer}")
        elif isinstance(event, ev.TrainingStarted):
            self._stages = tuple(zip(event.thresholds_m, event.stage_max_episodes, strict=True))
            start = f"from {event.init}" if event.init is not None else "from fresh networks"
            out.print(f"training {event.mission} on the {event.backend}: {event.num_drones} drones, stages "
                      f"{list(event.thresholds_m)} m ({'curriculum' if event.curriculum else 'no curriculum'}), "
                      f"{event.num_envs} env(s), {event.updates_per_step:g} updates/step, seed {event.seed}, "
                      f"{start} -> {event.run_dir}")
            self.progress.start()
        elif isinstance(event, ev.EpisodeDone):
            r = event.record
            self.progress.update(self._task(r.stage), completed=r.stage_episode,
                                 info=f"R {r.reward:8.1f}  success {100 * r.success_rate:5.1f}%  "
                                      f"{r.updates_per_s:6.0f} upd/s")
        elif isinstance(event, ev.StageDone):
            o = event.outcome
            verdict = (f"converged after {o.episodes_to_converge} episodes" if o.converged
                       else f"NOT converged within {o.episodes} episodes")
            task = self._task(o.index)
            self.progress.update(task, total=o.episodes, completed=o.episodes)
            self.progress.stop_task(task)
            if not self.live:
                out.print(self.progress.make_tasks_table([t for t in self.progress.tasks if t.id == task]))
            out.print(f"stage {o.index + 1} (d_done {o.threshold_m:g} m): {verdict}, final window success "
                      f"{100 * o.final_success_rate:.0f}%, {o.updates} updates, {o.wall_s:.1f} s -> {event.checkpoint}")
        elif isinstance(event, ev.Landed):
            self.progress.stop()
            out.print(f"landed: {event.who}")
        elif isinstance(event, ev.TrainingDone):
            self.progress.stop()
            out.print(f"trained in {event.wall_s:.1f} s ({event.loop_wall_s:.1f} s in the loop over the whole run), "
                      f"{event.episodes} episodes, {event.updates} updates")
            for o in event.outcomes:
                verdict = f"converged at episode {o.episodes_to_converge}" if o.converged \
                    else f"not converged ({o.episodes})"
                out.print(f"  stage {o.index + 1} d_done {o.threshold_m:g} m: {verdict}")
        else:
            self._notes(event)
