"""``swarmctl sweep`` and ``swarmctl sweep-report``: parse, call ``swarmctl.sweep``, render with rich.

Ray, torch and matplotlib are imported inside the commands, so ``swarmctl --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.options import directory_option

if TYPE_CHECKING:
    from rich.console import Console

    from swarmctl.sweep.report import SweepReport


def sweep(
    sweep_file: Annotated[Path, typer.Argument(help="Sweep YAML file (docs/sweeps.md).", show_default=False)],
    out: Annotated[
        Path | None, typer.Option("--out", help="Sweep directory (default runs/<sweep name>).", show_default=False),
    ] = None,
    address: Annotated[
        str | None,
        typer.Option("--address", help="An existing Ray cluster (ray start --head's address, or auto). Default: "
                     "a local Ray on every core of this machine, stopped at the end.", show_default=False),
    ] = None,
    num_cpus: Annotated[
        int | None,
        typer.Option("--num-cpus", min=1, max=4096, help="The local Ray's CPUs (default: this machine's cores).",
                     show_default=False),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Validate the file and list the trials; start nothing.")
    ] = False,
) -> None:
    """Run a sweep: every trial of SWEEP_FILE (parameters by dotted mission path x seeds) on Ray.

    The whole file is validated first, every trial's mission through the mission loader (a bad value exits 2
    naming the trial and the path), before Ray starts. Each trial trains (then evaluates on the surrogate) or
    evaluates a policy, through the same library calls as `swarmctl train` and `eval`, into OUT/TRIAL/, and
    reserves 1 CPU (a real-binary SITL trial 0.5 per drone); a SITL trial launches its own swarm on free ports
    and stops it at the end. OUT/results.jsonl gets one line per trial as it finishes: parameters, seed,
    metrics, wall time, node. A rerun skips the trials already done. Ctrl-C cancels the rest (a running SITL
    trial lands and stops its swarm), keeps every finished trial and exits 130; the same command resumes.
    Summarise with `swarmctl sweep-report OUT`.
    """
    from swarmctl.cli.render import make_console
    from swarmctl.sweep.spec import load_sweep

    console = make_console()
    s = load_sweep(sweep_file)
    if out is not None:
        out_dir = directory_option(out, "--out")
    else:
        from swarmctl.sweep.run import default_out_dir

        out_dir = default_out_dir(s)
    if dry_run:
        from swarmctl.sweep.run import done_trials

        done = done_trials(out_dir)
        console.print(f"sweep {s.name!r}: {len(s.trials)} trials ({s.spec.run}), {len(done & {t.trial_id for t in s.trials})} "
                      f"already done in {out_dir}; each reserves {s.cpus_per_trial:g} CPU")
        for t in s.trials:
            mark = "done" if t.trial_id in done else "todo"
            params = ", ".join(f"{k}={v!r}" for k, v in t.params.items()) or "(base mission)"
            console.print(f"  {mark}  {t.trial_id}  {params}  seed {t.seed}")
        return
    _run(console, s, out_dir, address, num_cpus)


def _run(console: Console, s: Any, out_dir: Path, address: str | None, num_cpus: int | None) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from swarmctl.cli.train_cmd import StopOnSignal
    from swarmctl.sweep.report import build_report
    from swarmctl.sweep.run import SweepStarted, TrialDone, TrialFailed, run_sweep

    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        console=console, transient=True)
    task_id: list[Any] = []
    shown = s.spec.metrics

    def on_event(event: Any) -> None:
        if isinstance(event, SweepStarted):
            if event.pending == 0:
                console.print(f"sweep {event.sweep!r}: all {event.total} trials already done in {event.out_dir}")
                return
            console.print(f"sweep {event.sweep!r}: {event.pending} of {event.total} trials to run "
                          f"({event.done} done before) on Ray {event.address}: {event.nodes} node(s), "
                          f"{event.cluster_cpus:g} CPUs, {event.cpus_per_trial:g} per trial")
            progress.start()
            task_id.append(progress.add_task("trials", total=event.pending))
        elif isinstance(event, TrialDone):
            r = event.record
            ms = ", ".join(f"{m} {_fmt(r['metrics'].get(m))}" for m in shown)
            params = ", ".join(f"{k}={v!r}" for k, v in r["params"].items())
            progress.console.print(f"  ok   {r['trial']}  {params} seed {r['seed']}: {ms}  ({r['wall_s']:.1f} s)")
            progress.advance(task_id[0])
        elif isinstance(event, TrialFailed):
            progress.console.print(f"  FAIL {event.trial_id}: {event.error}")
            progress.advance(task_id[0])

    stop = StopOnSignal()
    try:
        stop.install()
        stop.arm()  # the first Ctrl-C cancels what is not finished; a second stops waiting for it
        result = run_sweep(s, out_dir, address=address, num_cpus=num_cpus, on_event=on_event, should_stop=stop)
    finally:
        stop.restore()
        progress.stop()
    console.print(f"results: {result.results_path} ({len(result.ran)} ran now, {result.skipped} done before, "
                  f"{len(result.failed)} failed)")
    if result.ran or result.skipped:
        render_report(console, build_report(out_dir))
    console.print(f"report and plots: swarmctl sweep-report {out_dir}")
    if result.failed:
        from swarmctl.errors import SwarmctlError

        raise SwarmctlError(f"{len(result.failed)} trial(s) failed (their errors are in {result.results_path})",
                           hint="fix what they say and run the same command again: only those run")


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:.3g}"


def render_report(console: Console, report: SweepReport) -> None:
    from rich.table import Table

    from swarmctl.sweep.report import value_label

    table = Table(title=f"{report.sweep_dir}: {report.trials_ok} trials"
                  + (f", {report.trials_failed} failed" if report.trials_failed else "")
                  + f" on {report.nodes} node(s); mean ± std over seeds")
    for p in report.params:
        table.add_column(p)
    table.add_column("seeds", justify="right")
    for m in report.metrics:
        table.add_column(m, justify="right")
    table.add_column("wall s", justify="right")
    for g in report.groups:
        table.add_row(*[value_label(g.params.get(p)) for p in report.params], str(len(g.seeds)),
                      *[g.stats[m].text() for m in report.metrics], g.wall_s.text(2))
    console.print(table)


def sweep_report(
    sweep_dir: Annotated[Path, typer.Argument(help="A sweep directory (runs/NAME).", show_default=False)],
    plots: Annotated[
        Path | None,
        typer.Option("--plots", help="Where the PNGs go (default SWEEP_DIR/plots).", show_default=False),
    ] = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="The table only.")] = False,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the table as JSON here.", show_default=False),
    ] = None,
) -> None:
    """Summarise a sweep: a table of each metric's mean ± std over seeds, grouped by the other parameters,
    and a PNG per metric and parameter (the metric's mean ± std against the parameter's values).

    The metrics are the sweep file's `metrics:`; failed trials are counted, not averaged.
    """
    import json

    from swarmctl.cli.render import make_console
    from swarmctl.sweep.report import build_report, plot_report

    console = make_console()
    report = build_report(sweep_dir)
    render_report(console, report)
    if json_out is not None:
        rows = [{"params": g.params, "seeds": g.seeds,
                 **{m: {"mean": g.stats[m].mean, "std": g.stats[m].std, "n": g.stats[m].n} for m in report.metrics}}
                for g in report.groups]
        json_out.write_text(json.dumps(rows, indent=2, default=str) + "\n")
        console.print(f"json: {json_out}")
    if not no_plots:
        target = directory_option(plots, "--plots") if plots is not None else sweep_dir / "plots"
        written = plot_report(report, target)
        if written:
            console.print(f"plots: {target}/ ({', '.join(p.name for p in written)})")
        else:
            console.print("plots: none (the sweep varies no parameter, only seeds)")


def register(app: typer.Typer) -> None:
    """Add ``sweep`` and ``sweep-report`` to the root app."""
    app.command("sweep")(reports_user_errors(sweep))
    app.command("sweep-report")(reports_user_errors(sweep_report))
