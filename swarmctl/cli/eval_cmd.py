"""``swarmctl eval`` and ``swarmctl export``: parse, call ``swarmctl.pipeline``, render."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, MqttUrlOption
from swarmctl.cli.options import (
    Backend,
    CheckpointOption,
    LiveRunDirOption,
    MissionFile,
    SeedOption,
    StartsOption,
    check_number,
    one_policy,
    policy_option,
)

if TYPE_CHECKING:
    from rich.console import Console

    from swarmctl.pipeline.evaluate import GoNoGo


def eval_cmd(
    mission: MissionFile,
    policy: Annotated[str | None, policy_option("Required (or --checkpoint).")] = None,
    checkpoint: CheckpointOption = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to roll out.")] = 200,
    starts: StartsOption = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the metrics as JSON here.")] = None,
    plot: Annotated[
        Path | None,
        typer.Option("--plot", help="Trajectory PNG of the worst episodes (default: next to the checkpoint)."),
    ] = None,
    seed: SeedOption = None,
    after_formation: Annotated[
        Literal["hold", "policy"],
        typer.Option(help="hold: stop the drones once the formation is reached (as `swarmctl fly` does); "
                     "policy: keep flying the policy to the end of the episode."),
    ] = "hold",
    backend: Annotated[
        Backend,
        typer.Option(help="surrogate, or sitl: fly the episodes on a running sitl-up swarm (or real copters) "
                     "and print a sim-gap report against the surrogate."),
    ] = "surrogate",
    run_dir: LiveRunDirOption = None,
    mqtt: MqttUrlOption = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
    safety: Annotated[
        bool,
        typer.Option("--safety/--no-safety",
                     help="Fly the flight's safety monitor in the loop (speed clamp, geofence and separation "
                     "shields), as `swarmctl fly` does; --no-safety scores the raw policy (surrogate only)."),
    ] = True,
    compare: Annotated[
        str | None,
        typer.Option("--compare", help="A second policy spec (e.g. greedy), evaluated from the same starts and "
                     "printed side by side; the exit code stays the first policy's.", show_default=False),
    ] = None,
) -> None:
    """Evaluate a policy (a trained one, or the greedy baseline) on the surrogate: success, timing, separation,
    overshoot, shield interventions and deadlocks, and a verdict.

    The table ends with a verdict: GO (exit 0), or NO-GO (exit 1) with each reason: any collision, any pass
    below safety.min_separation_m, a drone outside the geofence, a deadlock (the shields holding drones still
    with no progress), or a success rate below the mission's bar (the last curriculum stage's
    promote_success_rate). By default the flight's safety monitor flies in the loop, so what `swarmctl fly`
    will do is what the table shows. The plot shows the worst episodes.

    Episodes run the mission's full time limit. By default the drones hold once the formation is reached (as
    `swarmctl fly` does); --after-formation policy keeps the policy flying them. The starts and their seed default
    to the mission's training.starts and training.seed + 1000, as train's final evaluation; the table prints both.
    On the deterministic surrogate, --starts fixed repeats one episode.

    With --mqtt it publishes swarm status and drone states (surrogate: the first episode, sampled at the
    mission's telemetry rate; sitl: every episode, with the safety monitor's verdict), and the progress
    and result on the training topic (phase "eval"). See docs/mqtt.md.
    """
    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary
    from swarmctl.cli.render import (
        compare_table,
        eval_table,
        make_console,
        print_notes,
        sim_gap_table,
        verdict_lines,
    )
    from swarmctl.errors import MissionError
    from swarmctl.mission import load_mission
    from swarmctl.mission.models import MAX_EPISODES, MAX_SEED
    from swarmctl.pipeline.episode import eval_seed, eval_starts
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_live, evaluate_surrogate
    from swarmctl.pipeline.events import fan_out, publish_events
    from swarmctl.pipeline.policy import BUILTIN, resolve_policy
    from swarmctl.pipeline.train import setup_torch
    from swarmctl.telemetry.sink import NullSink

    check_number("--episodes", episodes, ge=1, le=MAX_EPISODES)
    check_number("--seed", seed, ge=0, le=MAX_SEED)
    spec = one_policy(policy, checkpoint)
    m = load_mission(mission)
    opts = EvalOptions(episodes=episodes, starts=eval_starts(m, starts), seed=eval_seed(m) if seed is None else seed,
                       safety=safety, after_formation=after_formation)
    if backend not in ("surrogate", "sitl"):
        raise MissionError(f"--backend {backend!r} is not surrogate or sitl")
    if backend == "sitl" and not safety:
        raise MissionError("--no-safety is for the surrogate only: a live swarm always flies through the safety "
                           "monitor", hint=f"swarmctl eval {mission} --policy {spec} --backend sitl")
    if backend == "sitl" and compare is not None:
        raise MissionError("--compare runs on the surrogate only (it would fly every episode twice)",
                           hint=f"swarmctl eval {mission} --policy {spec} --compare {compare}")
    if spec not in BUILTIN or (compare is not None and compare not in BUILTIN):
        setup_torch()
    pol = resolve_policy(spec, m)  # before any link opens: a bad policy never touches a vehicle
    other = resolve_policy(compare, m) if compare is not None else None
    console = make_console()
    sink = open_sink_from_options(mqtt, mission=m, role="eval", ca=mqtt_ca, cert=mqtt_cert, key=mqtt_key)
    publish = None if isinstance(sink, NullSink) else sink
    handler = fan_out(print_notes(console), publish_events(publish) if publish is not None else None)
    try:
        if backend == "sitl":
            from swarmctl.vehicles.swarm import endpoints

            eps = endpoints(m, run_dir, mission_path=mission)
            for note in eps.notes:
                console.print(f"[dim]{note}[/]")
            result = evaluate_live(m, pol, opts, eps, sink=publish, on_event=handler)
            console.print(eval_table(result.report, f"evaluation on the live swarm ({result.backend})",
                                     result.verdict))
            assert result.gap is not None
            console.print(sim_gap_table(result.gap, m.agent_names))
            g = result.gap.summary()
            console.print(f"sim gap: trajectory RMS difference mean {g['traj_rms_diff_m_mean']:.2f} m (max "
                          f"{g['traj_rms_diff_m_max']:.2f} m); success surrogate "
                          f"{100 * g['success_rate_surrogate']:.0f} % vs live {100 * g['success_rate_live']:.0f} %")
            if json_path is not None:
                result.write_json(json_path)
            _end_with_verdict(console, result.verdict, mission, spec)
            return
        result = evaluate_surrogate(m, pol, opts, sink=publish, on_event=handler)
        against = evaluate_surrogate(m, other, opts, on_event=handler) if other is not None else None
    finally:
        sink.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)
    title = f"{m.name}: {pol.label}, {episodes} episodes, {opts.starts} starts, seed {opts.seed}"
    if against is not None and other is not None:
        console.print(compare_table([(pol.label, result.report, result.verdict),
                                     (other.label, against.report, against.verdict)],
                                    f"{m.name}: {episodes} episodes from the same {opts.starts} starts "
                                    f"(seed {opts.seed})"))
        assert against.verdict is not None
        for line in verdict_lines(against.verdict, other.label):
            console.print(line)
    else:
        console.print(eval_table(result.report, title, result.verdict))
    if json_path is not None:
        if against is not None:
            result.extra["compare"] = against.summary()
        console.print(f"metrics: {result.write_json(json_path)}")
    if plot is None:
        if pol.checkpoint_path is not None:
            plot = pol.checkpoint_path.parent / f"eval_{opts.starts}.png"
        else:
            plot = Path(f"eval_{m.name}_{pol.kind}_{opts.starts}.png")
    path = result.plot(m, plot, f"{m.name}: {pol.label}, the worst of {episodes} episodes ({opts.starts} starts)")
    console.print(f"trajectory plot (worst episodes): {path}")
    _end_with_verdict(console, result.verdict, mission, spec, pol.label if against is not None else "")


def _end_with_verdict(console: Console, verdict: GoNoGo | None, mission: Path, spec: str, who: str = "") -> None:
    """Print the verdict and its reasons; a NO-GO exits 1."""
    from swarmctl.cli.render import verdict_lines

    if verdict is None:
        return
    for line in verdict_lines(verdict, who):
        console.print(line)
    if not verdict.go:
        if not verdict.safety:
            console.print(f"check it as fly flies it: swarmctl eval {mission} --policy {spec} --safety")
        elif spec != "greedy" and not who:  # who: a --compare already ran
            console.print(f"compare the baseline from the same starts: swarmctl eval {mission} --policy {spec} "
                          "--compare greedy")
        raise typer.Exit(verdict.exit_code)


def export_cmd(
    mission: Annotated[Path | None, typer.Argument(
        help="Check the policy against this mission file first (optional).", show_default=False)] = None,
    policy: Annotated[str | None, typer.Option(
        "--policy", help="The trained policy: a .pt checkpoint, a run directory (its final.pt) or a .npz.",
        show_default=False)] = None,
    checkpoint: CheckpointOption = None,
    out: Annotated[Path | None, typer.Option("--out", help="Output .npz (default: policy.npz next to it).")] = None,
) -> None:
    """Write a checkpoint's actors as a torch-free numpy policy (.npz) for `swarmctl fly` / a Raspberry Pi."""
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.policy import export_policy

    spec = Path(one_policy(policy, checkpoint))
    base = spec if spec.is_dir() else spec.parent
    dst = out if out is not None else base / "policy.npz"
    path, pol = export_policy(spec, dst, load_mission(mission) if mission is not None else None)
    if pol.metadata.get("network") == "deepsets":
        typer.echo(
            f"wrote {path}: one shared actor for any drone count (trained on {pol.num_drones}), "
            f"'{pol.observation_mode}' observations ({pol.obs_dim}), phi {pol.metadata.get('actor_phi_sizes')}, "
            f"rho {pol.metadata.get('actor_sizes')}, action scale {pol.max_speed_m_s:g} m/s"
        )
        return
    typer.echo(
        f"wrote {path}: {pol.num_drones} actors, '{pol.observation_mode}' observations ({pol.obs_dim}), "
        f"layers {pol.metadata.get('actor_sizes')}, action scale {pol.max_speed_m_s:g} m/s"
    )


def register(app: typer.Typer) -> None:
    """Add ``eval`` and ``export`` to the root app."""
    app.command("eval")(reports_user_errors(eval_cmd))
    app.command("export")(reports_user_errors(export_cmd))
