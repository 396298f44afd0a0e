"""``swarmctl train``, ``swarmctl eval`` and ``swarmctl export``: MADDPG with curriculum on the surrogate.

torch, matplotlib and rich's live display are imported inside the commands, so ``swarmctl --help`` stays fast.
"""

from __future__ import annotations

import shutil
import signal
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, MqttUrlOption
from swarmctl.errors import CheckpointError, Interrupted, MissionError

MissionFile = Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)]
STARTS = ("fixed", "jitter", "random")
LiveRunDirOption = Annotated[
    Path | None,
    typer.Option("--run-dir", help="--backend sitl: the sitl-up run directory (default: sitl-up's)."),
]
SITL_EPISODES = 20
"""``train --backend sitl``'s default episode budget (each episode is up to a minute of vehicle time)."""
SITL_WARMUP_EPISODES = 2
"""``train --backend sitl``'s default warm-up: the checkpoint already flies, so a short one fills the buffer."""


def _setup_torch() -> None:
    import torch

    # One thread: these networks are tiny, and with two threads small ops stall under load (measured).
    # (The trainer flushes subnormal floats itself while it runs, and restores IEEE floats after: Trainer.run.)
    torch.set_num_threads(1)


def _default_out(mission_name: str, resume: bool) -> Path:
    base = Path("runs") / mission_name
    if resume or not base.exists() or not any(base.iterdir()):
        return base
    k = 2
    while (base.parent / f"{base.name}-{k}").exists():
        k += 1
    return base.parent / f"{base.name}-{k}"


# ---------------------------------------------------------------------------------------------------- eval core
def run_evaluation(
    mission,  # noqa: ANN001
    *,
    policy: str,
    checkpoint: Path | None,
    episodes: int,
    starts: str,
    seed: int,
    json_path: Path | None,
    plot_path: Path | None,
    console,  # noqa: ANN001 - rich Console
    title: str | None = None,
    after_formation: str = "hold",
    sink: Any = None,
) -> Any:
    """Roll out ``episodes`` surrogate episodes of the policy, print the table, write the JSON and the plot.

    With a telemetry ``sink``, episode 0 is published while it runs and the result at the end
    (``swarmctl.telemetry.eval_publish``).
    """
    from swarmctl.learn.evaluate import (
        evaluate_rollouts,
        greedy_controller,
        policy_controller,
        rollout_surrogate,
    )

    context: dict[str, Any] = {
        "mission": mission.name,
        "policy": policy,
        "starts": starts,
        "seed": seed,
        "after_formation": after_formation,
    }
    if policy == "greedy":
        controller = greedy_controller(mission)
    else:
        from swarmctl.learn.checkpoint import check_compatible, load_checkpoint, resolve_checkpoint_path
        from swarmctl.learn.export import policy_from_checkpoint

        if checkpoint is None:
            raise MissionError(
                "--policy maddpg needs --checkpoint", hint="pass a .pt file or a run directory"
            )
        path = resolve_checkpoint_path(checkpoint)
        ckpt = load_checkpoint(path)
        for note in check_compatible(ckpt, mission, path):
            console.print(f"[yellow]note:[/] {note}")
        controller = policy_controller(policy_from_checkpoint(ckpt, str(path)))
        context["checkpoint"] = str(path)
    publisher = None
    if sink is not None:
        from swarmctl.telemetry.eval_publish import SurrogateEvalPublisher

        publisher = SurrogateEvalPublisher(sink, mission, int(mission.training.max_steps_per_episode))
        controller = publisher.wrap(controller)
    t0 = time.perf_counter()
    rollouts = rollout_surrogate(
        mission,
        controller,
        episodes,
        starts=starts,
        seed=seed,
        hold_after_formation=after_formation == "hold",
    )
    report = evaluate_rollouts(mission, rollouts, context=context)
    report.context["eval_wall_s"] = round(time.perf_counter() - t0, 3)
    if sink is not None:
        from swarmctl.telemetry.eval_publish import publish_eval_progress

        publish_eval_progress(sink, episodes_done=report.episodes, episodes=episodes,
                              successes=int(report.metrics.success.sum()), threshold_m=report.threshold_m,
                              backend="surrogate", summary=report.summary())
    console.print(report.table(title or f"{mission.name}: {policy}, {episodes} episodes, {starts} starts"))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(report.to_json() + "\n")
        console.print(f"metrics: {json_path}")
    if plot_path is not None:
        from swarmctl.plots import plot_trajectories

        plot_path.parent.mkdir(parents=True, exist_ok=True)
        a = mission.arena
        plot_trajectories(
            plot_path,
            rollouts.pos_m[0],
            rollouts.starts_m[0],
            mission.targets_m,
            report.threshold_m,
            title=f"{mission.name}: {policy}, first of {episodes} episodes ({starts} starts)",
            bounds_m=(a.x_min_m, a.x_max_m, a.y_min_m, a.y_max_m),
        )
        console.print(f"trajectory plot: {plot_path}")
    return report


# ---------------------------------------------------------------------------------------------------- train
def _stage_plot(run_dir: Path, rows: list, stage) -> Path:  # noqa: ANN001
    import numpy as np

    from swarmctl.plots import plot_training_curves

    sel = [r for r in rows if r.stage == stage.index]
    out = run_dir / f"curve_stage{stage.index + 1}_{stage.threshold_m:g}m.png"
    if not sel:
        return out
    plot_training_curves(
        out,
        np.array([r.stage_episode for r in sel]),
        np.array([r.reward for r in sel]),
        np.array([r.success_rate for r in sel]),
        stage.threshold_m,
        title=f"stage {stage.index + 1}: d_done = {stage.threshold_m:g} m",
        warmup=np.array([r.warmup for r in sel]),
        promote_success_rate=stage.promote_success_rate,
    )
    return out


def train(
    mission: MissionFile,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Run directory (default runs/<mission name>, or -2, -3... if taken)."),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (default: the mission's training.seed).")] = None,
    no_curriculum: Annotated[
        bool,
        typer.Option("--no-curriculum", help="Train directly at the final threshold (the paper's ablation)."),
    ] = False,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")
    ] = False,
    episodes: Annotated[
        int | None,
        typer.Option("--episodes", min=1, help="Max episodes per stage (overrides the mission's)."),
    ] = None,
    eval_episodes: Annotated[
        int, typer.Option(min=0, help="Episodes of the final evaluation (0: skip).")
    ] = 200,
    eval_starts: Annotated[
        str, typer.Option(help="Starts of the final evaluation: fixed, jitter or random.")
    ] = "jitter",
    checkpoint_every: Annotated[
        int, typer.Option(min=1, help="Write last.pt every this many episodes.")
    ] = 100,
    warmup_episodes: Annotated[
        int | None,
        typer.Option("--warmup-episodes", min=0, help="Warm-up episodes per stage (noise, no updates); default: "
                     "the mission's curriculum.warmup_episodes, or 2 with --backend sitl."),
    ] = None,
    init: Annotated[
        Path | None,
        typer.Option("--init", help="Start from this checkpoint's networks (a .pt file or a run directory) "
                     "instead of fresh ones."),
    ] = None,
    backend: Annotated[
        str,
        typer.Option(
            help="surrogate: the vectorized surrogate sim. sitl: fine-tune --init's policy on a running "
            "sitl-up swarm (or the mission's connect URLs), through the safety monitor; slow."
        ),
    ] = "surrogate",
    run_dir: LiveRunDirOption = None,
    mqtt: MqttUrlOption = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Train MADDPG with the mission's curriculum on the surrogate; checkpoints, metrics, plots and an eval report.

    Writes to the run directory: mission.yaml and fingerprint, metrics.csv (one row per episode), a checkpoint at
    each stage end (stageK.pt) and every --checkpoint-every episodes (last.pt), final.pt and policy.npz (the
    torch-free actors), a training-curve PNG per stage, eval.json and a trajectory PNG. Ctrl-C (or SIGTERM)
    saves last.pt and exits (code 130); --resume continues from it.

    --backend sitl --init C fine-tunes C on the live swarm: one stage at the final threshold (default
    20 episodes, 2 of them warm-up), constant exploration sigma (the mission's noise.sigma_end), updates from the first
    full batch, one env. Every command goes through the safety monitor, as in `swarmctl fly`; a monitor that
    ends the flight (exit 4) or a failed link (exit 3) lands all and saves last.pt. The drones land when training ends. See
    docs/training.md.
    """
    from rich.console import Console

    from swarmctl.mission import load_mission

    console = Console(stderr=False)
    if eval_starts not in STARTS:
        raise MissionError(f"--eval-starts {eval_starts!r} is not one of {', '.join(STARTS)}")
    m = load_mission(mission)
    if backend not in ("surrogate", "sitl"):
        raise MissionError(f"--backend {backend!r} is not surrogate or sitl")
    if init is not None and resume:
        raise MissionError(
            "--init and --resume exclude each other",
            hint="--resume continues a run from its own last.pt; --init starts a new run from another run's weights",
        )
    live = backend == "sitl"
    if live and init is None and not resume:
        raise MissionError(
            "--backend sitl fine-tunes a trained policy: it needs --init CHECKPOINT",
            hint=f"train on the surrogate first (swarmctl train {mission}), then pass --init runs/{m.name}",
        )
    if live:  # fine-tuning: one stage at the final threshold
        no_curriculum = True
        episodes = SITL_EPISODES if episodes is None else episodes
        warmup_episodes = SITL_WARMUP_EPISODES if warmup_episodes is None else warmup_episodes
    _setup_torch()
    from swarmctl.learn.checkpoint import build_checkpoint, save_checkpoint
    from swarmctl.learn.export import policy_from_checkpoint
    from swarmctl.learn.trainer import Trainer, append_metrics, write_metrics_header

    run_dir_out = out if out is not None else _default_out(m.name, resume)
    provenance = {"backend": backend}
    init_state = None
    if init is not None:  # checked before any link opens: a bad checkpoint never gets a drone airborne
        init_path, init_state, notes = _load_init(m, init)
        provenance["init"] = str(init_path)
        for note in notes:
            console.print(f"[yellow]note:[/] {note}")
    metrics_path = run_dir_out / "metrics.csv"
    last_path = run_dir_out / "last.pt"
    records_all: list = []
    pending: list = []

    def ckpt_of(tr: Trainer, include_trainer: bool = True) -> dict:
        st = tr.stages[min(tr.stage_index, len(tr.stages) - 1)]
        return build_checkpoint(
            m,
            tr.learner.state_dict(),
            tr.learner.actor.sizes,
            tr.learner.critic.sizes,
            stage_index=tr.stage_index,
            threshold_m=st.threshold_m,
            num_stages=len(tr.stages),
            finished=tr.finished,
            trainer_state=tr.state_dict() if include_trainer else None,
            provenance=provenance,
        )

    def flush_metrics() -> None:
        if pending:
            append_metrics(metrics_path, pending)
            pending.clear()

    # progress display state
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(bar_width=24),
        TextColumn("ep {task.completed:>4.0f}/{task.total:.0f}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    tasks: dict[int, Any] = {}

    def task_for(tr: Trainer, stage_index: int) -> Any:
        if stage_index not in tasks:
            st = tr.stages[stage_index]
            tasks[stage_index] = progress.add_task(
                f"stage {stage_index + 1}/{len(tr.stages)} d_done {st.threshold_m:g} m",
                total=st.max_episodes,
                info="",
            )
        return tasks[stage_index]

    trainer_ref: list[Trainer] = []

    def on_episode(rec) -> None:  # noqa: ANN001
        records_all.append(rec)
        pending.append(rec)
        tr = trainer_ref[0]
        progress.update(
            task_for(tr, rec.stage),
            completed=rec.stage_episode,
            info=f"R {rec.reward:8.1f}  success {100 * rec.success_rate:5.1f}%  {rec.updates_per_s:6.0f} upd/s",
        )
        if rec.episode % checkpoint_every == 0:
            flush_metrics()
            save_checkpoint(last_path, ckpt_of(tr))

    def on_stage_end(outcome) -> None:  # noqa: ANN001
        tr = trainer_ref[0]
        st = tr.stages[outcome.index]
        flush_metrics()
        path = save_checkpoint(run_dir_out / f"stage{outcome.index + 1}.pt", ckpt_of(tr))
        _stage_plot(run_dir_out, [r for r in records_all if r.stage == outcome.index] or [], st)
        verdict = (
            f"converged after {outcome.episodes_to_converge} episodes"
            if outcome.converged
            else f"NOT converged within {outcome.episodes} episodes"
        )
        progress.update(task_for(tr, outcome.index), total=outcome.episodes, completed=outcome.episodes)
        progress.console.print(
            f"stage {outcome.index + 1} (d_done {outcome.threshold_m:g} m): {verdict}, final window success "
            f"{100 * outcome.final_success_rate:.0f}%, {outcome.updates} updates, {outcome.wall_s:.1f} s -> {path}"
        )

    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary
    from swarmctl.telemetry.sink import NullSink

    sink = open_sink_from_options(mqtt, mission=m, role="train", ca=mqtt_ca, cert=mqtt_cert, key=mqtt_key)
    publish = None if isinstance(sink, NullSink) else sink
    world = None
    try:
        if live:
            from swarmctl.vehicles.live import LiveWorld
            from swarmctl.vehicles.swarm import endpoints

            eps = endpoints(m, run_dir)
            provenance["swarm"] = eps.source
            console.print(f"live swarm: {len(eps.drones)} drones from {eps.source} (speedup {eps.speedup:g}); "
                          "every command goes through the safety monitor")
            world = LiveWorld(m, eps, sink=publish)
        t = m.training
        trainer = Trainer(
            m,
            seed=seed,
            curriculum=not no_curriculum,
            max_episodes=episodes,
            sink=sink,
            on_episode=on_episode,
            on_stage_end=on_stage_end,
            world=world,
            init_learner_state=init_state,
            sigma=t.noise.sigma_end if live else None,
            learning_starts=t.batch_size if live else None,
            policy_check=not live,
            warmup_episodes=warmup_episodes,
        )
        trainer_ref.append(trainer)
        if resume:
            last_path, was = _resume(trainer, m, mission, run_dir_out, backend, console)
            for key, value in was.items():  # e.g. the init the run started from
                provenance.setdefault(key, value)
        else:
            run_dir_out.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(mission, run_dir_out / "mission.yaml")
            (run_dir_out / "fingerprint").write_text(m.fingerprint() + "\n")
            write_metrics_header(metrics_path)
        start = f"from {provenance['init']}" if "init" in provenance else "from fresh networks"
        console.print(
            f"training {m.name} on the {backend}: {m.n_drones} drones, stages "
            f"{[s.threshold_m for s in trainer.stages]} m ({'curriculum' if not no_curriculum else 'no curriculum'}), "
            f"{trainer.num_envs} env(s), {trainer.updates_per_step:g} updates/step, seed {trainer.seed}, {start} "
            f"-> {run_dir_out}"
        )
        def on_abort() -> list[bool]:  # land first, then save
            landed = world.close() if world is not None else []
            flush_metrics()
            save_checkpoint(run_dir_out / "last.pt", ckpt_of(trainer))
            return landed

        result, wall = _run_trainer(trainer, progress, on_abort)
        if world is not None:
            landed = world.close()
            console.print(f"landed: {landed}")
        if not result.finished:
            flush_metrics()
            save_checkpoint(run_dir_out / "last.pt", ckpt_of(trainer))
            raise Interrupted(
                f"training interrupted at stage {trainer.stage_index + 1}, episode {trainer.episodes}; "
                f"checkpoint saved to {run_dir_out / 'last.pt'}",
                hint=f"continue with: swarmctl train {mission} --out {run_dir_out} --resume"
                + (" --backend sitl" if live else ""),
            )
        flush_metrics()
        final_ckpt = ckpt_of(trainer)
        final_path = save_checkpoint(run_dir_out / "final.pt", final_ckpt)
        save_checkpoint(run_dir_out / "last.pt", final_ckpt)
        policy_path = policy_from_checkpoint(final_ckpt).save(run_dir_out / "policy.npz")
        console.print(
            f"trained in {wall:.1f} s ({trainer.wall_s:.1f} s in the loop over the whole run), "
            f"{trainer.episodes} episodes, {trainer.updates} updates"
        )
        for o in trainer.outcomes:
            verdict = (
                f"converged at episode {o.episodes_to_converge}"
                if o.converged
                else f"not converged ({o.episodes})"
            )
            console.print(f"  stage {o.index + 1} d_done {o.threshold_m:g} m: {verdict}")
        try:
            if eval_episodes > 0:
                run_evaluation(
                    m,
                    policy="maddpg",
                    checkpoint=final_path,
                    episodes=eval_episodes,
                    starts=eval_starts,
                    seed=trainer.seed + 1000,
                    json_path=run_dir_out / "eval.json",
                    plot_path=run_dir_out / "trajectory.png",
                    console=console,
                    title=f"final policy on the surrogate: {eval_episodes} episodes, {eval_starts} starts, "
                    f"success at {m.final_threshold_m:g} m",
                    sink=publish,
                )
        except KeyboardInterrupt:
            raise Interrupted(
                f"interrupted during the final evaluation; training finished and is saved in {final_path}",
                hint=f"evaluate it with: swarmctl eval {mission} --checkpoint {run_dir_out}",
            ) from None
    except KeyboardInterrupt:  # before the loop's own handler (connecting, taking off), or a second Ctrl-C
        raise Interrupted(
            "training interrupted" + ("; every drone was told to land" if world is not None else ""),
            hint=f"last.pt in {run_dir_out}, if written, continues with --resume",
        ) from None
    finally:
        if world is not None:
            world.close()  # idempotent: lands every drone if anything above failed
        flush_metrics()
        sink.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)
    curves = ", ".join(p.name for p in sorted(run_dir_out.glob("curve_stage*.png")))
    console.print(f"checkpoint: {final_path}")
    console.print(f"numpy policy: {policy_path}")
    console.print(f"plots: {run_dir_out}/ ({curves}{', trajectory.png' if eval_episodes > 0 else ''})")
    console.print(f"metrics: {metrics_path}")
    if live:
        console.print(f"evaluate it on the swarm: swarmctl eval {mission} --checkpoint {run_dir_out} --backend sitl")


def _load_init(m, init: Path) -> tuple[Path, dict, list[str]]:  # noqa: ANN001
    """``--init``: the checkpoint's learner state, checked against the mission before anything else starts."""
    from swarmctl.learn.checkpoint import (
        check_compatible,
        layout_of,
        load_checkpoint,
        resolve_checkpoint_path,
    )
    from swarmctl.learn.maddpg import MADDPG, MADDPGConfig

    path = resolve_checkpoint_path(init)
    ckpt = load_checkpoint(path)
    notes = check_compatible(ckpt, m, path)
    lay = layout_of(m)
    try:
        MADDPG(MADDPGConfig.from_mission(m, lay["obs_dim"], lay["joint_obs_dim"])).load_state_dict(ckpt["learner"])
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(
            f"cannot start from {path}: its networks (actor {ckpt.get('actor_sizes')}, critic "
            f"{ckpt.get('critic_sizes')}) do not fit mission {m.name!r} ({err})",
            hint="set the mission's training.actor_hidden / critic_hidden to the checkpoint's, or drop --init",
        ) from None
    return path, ckpt["learner"], notes


def _resume(trainer, m, mission: Path, run_dir: Path, backend: str, console) -> tuple[Path, dict]:  # noqa: ANN001
    """``--resume``: restore the trainer from the run's last.pt (or final.pt); rewrite metrics.csv to match.
    Returns the checkpoint's path and provenance."""
    from swarmctl.learn.checkpoint import load_checkpoint
    from swarmctl.learn.trainer import METRIC_FIELDS, read_metrics, write_metrics_header

    last_path = run_dir / "last.pt"
    metrics_path = run_dir / "metrics.csv"
    if not last_path.is_file():
        final = run_dir / "final.pt"
        if not final.is_file():
            raise CheckpointError(
                f"nothing to resume in {run_dir}: no last.pt",
                hint="pass the --out directory of an interrupted `swarmctl train` run",
            )
        last_path = final
    ckpt = load_checkpoint(last_path)
    if ckpt.get("mission_fingerprint") != m.fingerprint():
        raise CheckpointError(
            f"{last_path} was trained on mission fingerprint {ckpt.get('mission_fingerprint')}, "
            f"{mission} now has {m.fingerprint()}",
            hint="resume with the mission file the run started with (a copy is in the run directory)",
        )
    was = ckpt.get("provenance", {}).get("backend", "surrogate")
    if was != backend:
        raise CheckpointError(f"{last_path} is from a --backend {was} run", hint=f"resume it with --backend {was}")
    if "trainer" not in ckpt:
        raise CheckpointError(f"{last_path} has no trainer state to resume from")
    try:
        trainer.load_state_dict(ckpt["trainer"])
    except (ValueError, KeyError) as err:
        raise CheckpointError(
            f"cannot resume from {last_path}: {err}",
            hint="resume with the same options (--no-curriculum, --episodes)",
        ) from None
    # metrics.csv may hold episodes written after the checkpoint: keep only those the checkpoint has seen.
    kept = (
        [r for r in read_metrics(metrics_path) if int(r["episode"]) <= trainer.episodes]
        if metrics_path.exists()
        else []
    )
    write_metrics_header(metrics_path)
    if kept:
        import csv

        with open(metrics_path, "a", newline="") as f:
            w = csv.writer(f)
            for r in kept:
                w.writerow([r[k] for k in METRIC_FIELDS])
    console.print(
        f"resuming {run_dir} at stage {trainer.stage_index + 1}/{len(trainer.stages)}, "
        f"episode {trainer.episodes}, {trainer.updates} updates, buffer {len(trainer.buffer)}"
    )
    return last_path, dict(ckpt.get("provenance", {}))


def _run_trainer(trainer, progress, on_abort):  # noqa: ANN001, ANN202
    """Run until done or stopped. The first Ctrl-C or SIGTERM asks the loop to stop after its current step (the
    caller lands and saves last.pt); a second Ctrl-C gives up at once. A safety monitor that ends a live flight,
    or a vehicle link that fails, calls ``on_abort`` (land, save last.pt) and re-raises (exit code 4 or 3)."""
    from swarmctl.errors import FlightAborted, VehicleError

    stop = {"requested": False}

    def on_signal(signum, frame) -> None:  # noqa: ANN001
        if stop["requested"] and signum == signal.SIGINT:  # a second Ctrl-C: give up at once
            raise KeyboardInterrupt
        stop["requested"] = True

    previous = {}
    if _in_main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    t0 = time.perf_counter()
    try:
        with progress:
            result = trainer.run(should_stop=lambda: stop["requested"])
    except (FlightAborted, VehicleError) as err:  # a monitor trip (exit 4), or a link that broke (exit 3)
        landed = on_abort()
        raise type(err)(f"{err.message}; the drones were told to land (landed: {landed}) and the training so far "
                        "saved to last.pt", hint=err.hint) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return result, time.perf_counter() - t0


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


# ---------------------------------------------------------------------------------------------------- eval
def eval_cmd(
    mission: MissionFile,
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="A .pt checkpoint, or a run directory (its final.pt).")
    ] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to roll out.")] = 200,
    starts: Annotated[
        str, typer.Option(help="fixed (the mission's starts), jitter (+-training.start_jitter_m) or random.")
    ] = "jitter",
    policy: Annotated[
        str, typer.Option(help="maddpg (needs --checkpoint) or greedy (the classical baseline).")
    ] = "maddpg",
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the metrics as JSON here.")] = None,
    plot: Annotated[
        Path | None,
        typer.Option("--plot", help="Trajectory PNG of the first episode (default: next to the checkpoint)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the start positions.")] = 0,
    after_formation: Annotated[
        str,
        typer.Option(
            help="hold: stop the drones once the formation is reached (as `swarmctl fly` does); "
            "policy: keep flying the policy to the end of the episode."
        ),
    ] = "hold",
    backend: Annotated[
        str,
        typer.Option(
            help="surrogate, or sitl: fly the episodes on a running sitl-up swarm (or real copters) "
            "and print a sim-gap report against the surrogate."
        ),
    ] = "surrogate",
    run_dir: LiveRunDirOption = None,
    mqtt: MqttUrlOption = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Evaluate a trained policy (or the greedy baseline) on the surrogate: success, timing, separation, overshoot.

    Episodes run the mission's full time limit. By default the drones hold once the formation is reached (as
    `swarmctl fly` does); --after-formation policy keeps the policy flying them. On the deterministic surrogate,
    --starts fixed repeats one episode; jitter is the default.

    With --mqtt it publishes swarm status and drone states (surrogate: the first episode, sampled at the
    mission's telemetry rate; sitl: every episode, with the safety monitor's verdict), and the progress
    and result on the training topic (phase "eval"). See docs/mqtt.md.
    """
    from swarmctl.mission import load_mission

    if starts not in STARTS:
        raise MissionError(f"--starts {starts!r} is not one of {', '.join(STARTS)}")
    if policy not in ("maddpg", "greedy"):
        raise MissionError(f"--policy {policy!r} is not maddpg or greedy")
    if after_formation not in ("hold", "policy"):
        raise MissionError(f"--after-formation {after_formation!r} is not hold or policy")
    m = load_mission(mission)
    if backend not in ("surrogate", "sitl"):
        raise MissionError(f"--backend {backend!r} is not surrogate or sitl")
    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary

    sink = open_sink_from_options(mqtt, mission=m, role="eval", ca=mqtt_ca, cert=mqtt_cert, key=mqtt_key)
    try:
        _eval_with_sink(m, sink, checkpoint=checkpoint, episodes=episodes, starts=starts, policy=policy,
                        json_path=json_path, plot=plot, seed=seed, after_formation=after_formation, backend=backend,
                        run_dir=run_dir)
    finally:
        sink.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)


def _eval_with_sink(m, sink, *, checkpoint: Path | None, episodes: int, starts: str, policy: str,  # noqa: ANN001
                    json_path: Path | None, plot: Path | None, seed: int, after_formation: str, backend: str,
                    run_dir: Path | None) -> None:
    """The body of ``eval`` once the mission is loaded and the telemetry sink is open."""
    from rich.console import Console

    from swarmctl.telemetry.sink import NullSink

    publish = None if isinstance(sink, NullSink) else sink
    if backend == "sitl":  # swarmctl.vehicles.live (helper E): same starts, same metrics, plus the sim gap
        from swarmctl.vehicles.live import run_live_evaluation

        run_live_evaluation(
            m,
            policy=policy,
            checkpoint=checkpoint,
            episodes=episodes,
            starts=starts,
            seed=seed,
            run_dir=run_dir,
            console=Console(),
            json_path=json_path,
            sink=publish,
        )
        return
    if plot is None:
        if policy == "maddpg" and checkpoint is not None:
            base = checkpoint if checkpoint.is_dir() else checkpoint.parent
            plot = base / f"eval_{starts}.png"
        else:
            plot = Path(f"eval_{m.name}_{policy}_{starts}.png")
    if policy == "maddpg":
        _setup_torch()
    run_evaluation(
        m,
        policy=policy,
        checkpoint=checkpoint,
        episodes=episodes,
        starts=starts,
        seed=seed,
        json_path=json_path,
        plot_path=plot,
        console=Console(),
        after_formation=after_formation,
        sink=publish,
    )


# ---------------------------------------------------------------------------------------------------- export
def export_cmd(
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A .pt checkpoint, or a run directory.")],
    out: Annotated[
        Path | None, typer.Option("--out", help="Output .npz (default: policy.npz next to it).")
    ] = None,
) -> None:
    """Write a checkpoint's actors as a torch-free numpy policy (.npz) for `swarmctl fly` / a Raspberry Pi."""
    from swarmctl.learn.checkpoint import resolve_checkpoint_path
    from swarmctl.learn.export import export_policy

    src = resolve_checkpoint_path(checkpoint)
    dst = out if out is not None else src.parent / "policy.npz"
    path = export_policy(src, dst)
    from swarmctl.fly.policy import NumpyPolicy

    pol = NumpyPolicy.load(path)
    typer.echo(
        f"wrote {path}: {pol.num_drones} actors, '{pol.observation_mode}' observations ({pol.obs_dim}), "
        f"layers {pol.metadata.get('actor_sizes')}, action scale {pol.max_speed_m_s:g} m/s"
    )


def register(app: typer.Typer) -> None:
    """Add ``train``, ``eval`` and ``export`` to the root app."""
    app.command("train")(reports_user_errors(train))
    app.command("eval")(reports_user_errors(eval_cmd))
    app.command("export")(reports_user_errors(export_cmd))
