"""``swarmctl train``: parse the options, call ``swarmctl.pipeline.train.train_mission``, draw its events.

torch, matplotlib and rich's live display are imported inside the command, so ``swarmctl --help`` stays fast.
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Annotated, Any

import typer

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.mqtt_options import MqttCaOption, MqttCertOption, MqttKeyOption, MqttUrlOption
from swarmctl.cli.options import (
    STARTS_HELP,
    Backend,
    LiveRunDirOption,
    MissionFile,
    Starts,
    check_number,
    directory_option,
)


class StopOnSignal:
    """Ctrl-C (SIGINT) and SIGTERM, handled the same way while ``train_mission`` runs.

    While the training loop runs (``arm``), the first signal asks it to stop at the end of its current batched
    step: the core then saves ``last.pt``, a complete resume state, lands a live swarm and raises
    ``Interrupted``. A second signal gives up at once (``KeyboardInterrupt``: nothing more is saved, and the
    last periodic ``last.pt`` is still a resume point). Outside the loop (loading a resume state, connecting,
    taking off, the final evaluation) either signal interrupts at once, as a ``KeyboardInterrupt``.

    Installed explicitly, also for SIGINT: a process started in the background by a non-interactive shell
    inherits SIGINT as ignored, and Python then installs no Ctrl-C handler of its own.
    """

    def __init__(self) -> None:
        self.requested = False
        self.armed = False
        self._previous: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.requested

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if not self.armed or self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread() and not self._previous:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)

    def arm(self) -> None:
        """The training loop runs: a signal now stops it at the end of the step."""
        self.armed = True

    def disarm(self) -> None:
        """The training loop ended: a signal now interrupts at once."""
        self.armed = False

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def train(
    mission: MissionFile,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Run directory (default runs/<mission name>, or -2, -3... if taken)."),
    ] = None,
    seed: Annotated[int | None, typer.Option(
        help="Seed of the run: networks, noise, training starts (default: the mission's training.seed). The final "
             "evaluation's starts use it + 1000, as eval's default.", show_default=False)] = None,
    no_curriculum: Annotated[
        bool, typer.Option("--no-curriculum", help="Train directly at the final threshold (the paper's ablation).")
    ] = False,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")] = False,
    episodes: Annotated[
        int | None, typer.Option("--episodes", min=1, help="Max episodes per stage (overrides the mission's).")
    ] = None,
    eval_episodes: Annotated[int, typer.Option(min=0, help="Episodes of the final evaluation (0: skip).")] = 200,
    eval_starts: Annotated[Starts | None, typer.Option(
        help=f"Starts of the final evaluation: {STARTS_HELP}.", show_default=False)] = None,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="Write last.pt every this many episodes.")] = 100,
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
        Backend,
        typer.Option(help="surrogate: the vectorized surrogate sim. sitl: fine-tune --init's policy on a running "
                     "sitl-up swarm (or the mission's connect URLs), through the safety monitor; slow."),
    ] = "surrogate",
    run_dir: LiveRunDirOption = None,
    tensorboard: Annotated[
        Path | None,
        typer.Option("--tensorboard", help="Log the training curves and the final evaluation as TensorBoard "
                     "events in this directory (view: tensorboard --logdir DIR).", show_default=False),
    ] = None,
    mqtt: MqttUrlOption = None,
    mqtt_ca: MqttCaOption = None,
    mqtt_cert: MqttCertOption = None,
    mqtt_key: MqttKeyOption = None,
) -> None:
    """Train MADDPG with the mission's curriculum on the surrogate; checkpoints, metrics, plots and an eval report.

    Writes to the run directory: mission.yaml and fingerprint, metrics.csv (one row per episode), a checkpoint at
    each stage end (stageK.pt) and every --checkpoint-every episodes (last.pt), final.pt and policy.npz (the
    torch-free actors), a training-curve PNG per stage, eval.json and a trajectory PNG. Ctrl-C (or SIGTERM)
    finishes the current step, saves last.pt and exits (code 130); --resume continues from it exactly as the
    run would have gone on.

    --backend sitl --init C fine-tunes C on the live swarm: one stage at the final threshold (default
    20 episodes, 2 of them warm-up), constant exploration sigma (the mission's noise.sigma_end), updates from the first
    full batch, one env. Every command goes through the safety monitor, as in `swarmctl fly`; a monitor that
    ends the flight (exit 4) or a failed link (exit 3) lands all and saves last.pt. The drones land when training ends. See
    docs/training.md.
    """
    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary
    from swarmctl.cli.render import TrainingView, eval_table, make_console, verdict_lines
    from swarmctl.mission import load_mission
    from swarmctl.mission.models import MAX_EPISODES, MAX_SEED
    from swarmctl.pipeline.events import TrainingDone, TrainingStarted, fan_out, publish_events
    from swarmctl.pipeline.train import TrainOptions, default_run_dir, train_mission
    from swarmctl.telemetry.sink import NullSink

    check_number("--seed", seed, ge=0, le=MAX_SEED)
    check_number("--episodes", episodes, ge=1, le=MAX_EPISODES)
    check_number("--eval-episodes", eval_episodes, ge=0, le=MAX_EPISODES)
    check_number("--checkpoint-every", checkpoint_every, ge=1, le=MAX_EPISODES)
    check_number("--warmup-episodes", warmup_episodes, ge=0, le=MAX_EPISODES)
    console = make_console()
    m = load_mission(mission)
    opts = TrainOptions(seed=seed, curriculum=not no_curriculum, episodes=episodes, warmup_episodes=warmup_episodes,
                        init=init, resume=resume, backend=backend,
                        checkpoint_every=checkpoint_every, eval_episodes=eval_episodes, eval_starts=eval_starts)
    endpoints = None
    if opts.live:
        from swarmctl.vehicles.swarm import endpoints as find_endpoints

        endpoints = find_endpoints(m, run_dir, mission_path=mission)
        for note in endpoints.notes:
            console.print(f"[dim]{note}[/]")
    out_dir = directory_option(out, "--out") if out is not None else default_run_dir(m.name, resume)
    tb = None
    if tensorboard is not None:
        from swarmctl.pipeline.tracking import TensorboardLogger

        tb = TensorboardLogger(directory_option(tensorboard, "--tensorboard"), {"mission": m.name, "seed": seed})
    sink = open_sink_from_options(mqtt, mission=m, role="train", ca=mqtt_ca, cert=mqtt_cert, key=mqtt_key)
    publish = None if isinstance(sink, NullSink) else sink
    view = TrainingView(console)
    stop = StopOnSignal()

    def on_loop(event: Any) -> None:  # a signal stops the loop at a step's end only while the loop runs
        if isinstance(event, TrainingStarted):
            stop.arm()
        elif isinstance(event, TrainingDone):
            stop.disarm()

    handler = fan_out(view, on_loop, publish_events(publish) if publish is not None else None, tb)
    try:
        stop.install()
        result = train_mission(m, out_dir, opts, mission_path=mission, endpoints=endpoints, on_event=handler,
                               sink=publish, should_stop=stop)
    finally:
        stop.restore()
        view.stop()
        sink.close()
        if tb is not None:
            tb.close()
        if (line := sink_summary(sink)) is not None:
            typer.echo(line, err=True)
    if result.evaluation is not None:
        ctx = result.evaluation.report.context
        console.print(eval_table(result.evaluation.report, f"final policy on the surrogate: {eval_episodes} episodes, "
                                 f"{ctx['starts']} starts, seed {ctx['seed']}, success at {m.final_threshold_m:g} m",
                                 result.evaluation.verdict))
        if result.evaluation.verdict is not None:  # the same verdict `swarmctl eval` gives; training itself worked
            for line in verdict_lines(result.evaluation.verdict):
                console.print(line)
        console.print(f"metrics: {out_dir / 'eval.json'}")
        console.print(f"trajectory plot: {out_dir / 'trajectory.png'}")
    curves = ", ".join(p.name for p in result.curve_paths)
    console.print(f"checkpoint: {result.final_checkpoint}")
    console.print(f"numpy policy: {result.policy_path}")
    console.print(f"plots: {out_dir}/ ({curves}{', trajectory.png' if result.evaluation is not None else ''})")
    console.print(f"metrics: {result.metrics_path}")
    if tb is not None:
        console.print(f"tensorboard: {tb.log_dir} (tensorboard --logdir {tb.log_dir})")
    if opts.live:
        console.print(f"evaluate it on the swarm: swarmctl eval {mission} --policy {out_dir} --backend sitl")


def register(app: typer.Typer) -> None:
    """Add ``train`` to the root app."""
    app.command("train")(reports_user_errors(train))
