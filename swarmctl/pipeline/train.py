"""Train a mission end to end, or fine-tune a trained policy on a live swarm: one function, typed results.

``train_mission`` owns the run directory::

    RUN_DIR/mission.yaml, fingerprint     the mission the run trained on
    RUN_DIR/metrics.csv                   one row per episode
    RUN_DIR/stageK.pt                     the checkpoint at the end of stage K
    RUN_DIR/last.pt                       every ``checkpoint_every`` episodes, and on Ctrl-C or a monitor trip

Every checkpoint is written at the end of a batched step (``Trainer``'s ``on_step_end`` and ``on_stage_end``),
where the trainer's state is a complete resume state: ``opts.resume`` then continues bit-for-bit as the run
would have without the interruption (docs/training.md, "Interrupting and resuming").
    RUN_DIR/final.pt, policy.npz          the trained networks, and their torch-free actors
    RUN_DIR/curve_stageK_Dm.png           a training curve per stage
    RUN_DIR/eval.json, trajectory.png     the final evaluation on the surrogate

With ``TrainOptions(backend="sitl", init=...)`` it fine-tunes on a live swarm: one stage at the final threshold,
constant exploration sigma, updates from the first full batch, one env; every command goes through the safety
monitor (``swarmctl.vehicles.live.LiveWorld``), and the drones land when it ends, however it ends.

Nothing here prints: progress goes to ``on_event`` (``swarmctl.pipeline.events``).
"""

from __future__ import annotations

import csv
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from swarmctl.errors import CheckpointError, FlightAborted, Interrupted, MissionError, VehicleError
from swarmctl.pipeline.episode import eval_seed, eval_starts
from swarmctl.pipeline.evaluate import EvalOptions, EvalResult, evaluate_surrogate, live_step_publisher
from swarmctl.pipeline.events import (
    EpisodeDone,
    EventHandler,
    Landed,
    Note,
    Resumed,
    StageDone,
    TrainingDone,
    TrainingStarted,
    emit,
)
from swarmctl.pipeline.policy import file_sha256, policy_controller, policy_from_checkpoint, resolve_policy

if TYPE_CHECKING:
    from swarmctl.learn.trainer import EpisodeRecord, Stage, StageOutcome, Trainer
    from swarmctl.mission import Mission
    from swarmctl.telemetry.sink import TelemetrySink
    from swarmctl.vehicles.live import LiveWorld
    from swarmctl.vehicles.swarm import Endpoints

Backend = Literal["surrogate", "sitl"]
SITL_EPISODES = 20
"""A live fine-tune's default episode budget (each episode is up to a minute of vehicle time)."""
SITL_WARMUP_EPISODES = 2
"""A live fine-tune's default warm-up: the checkpoint already flies, so a short one fills the buffer."""


@dataclass(frozen=True)
class TrainOptions:
    """How to train (every field has the CLI flag of the same name).

    Attributes:
        seed: overrides ``training.seed``.
        curriculum: False trains directly at the final threshold (the paper's ablation).
        episodes: max episodes per stage (overrides the mission's).
        warmup_episodes: warm-up episodes per stage (default: the curriculum's, or 2 on a live swarm).
        init: a policy spec (a ``.pt`` or run directory) whose networks to start from.
        resume: continue ``run_dir`` from its ``last.pt``.
        backend: ``surrogate`` or ``sitl`` (fine-tune ``init`` on a live swarm; needs ``endpoints``).
        checkpoint_every: write ``last.pt`` every this many episodes.
        eval_episodes: episodes of the final evaluation on the surrogate (0: skip).
        eval_starts: its starts (``fixed``, ``jitter``, ``random``; default: the mission's ``training.starts``).
            Its seed is the training seed + 1000 (``swarmctl.pipeline.episode.eval_seed``), as ``eval``'s default.
    """

    seed: int | None = None
    curriculum: bool = True
    episodes: int | None = None
    warmup_episodes: int | None = None
    init: Path | None = None
    resume: bool = False
    backend: Backend = "surrogate"
    checkpoint_every: int = 100
    eval_episodes: int = 200
    eval_starts: str | None = None

    def __post_init__(self) -> None:
        if self.backend not in ("surrogate", "sitl"):
            raise MissionError(f"--backend {self.backend!r} is not surrogate or sitl")
        if self.init is not None and self.resume:
            raise MissionError(
                "--init and --resume exclude each other",
                hint="--resume continues a run from its own last.pt; --init starts a new run from another run's weights",
            )
        if self.eval_starts is not None:
            EvalOptions(starts=self.eval_starts)  # the same check as eval's --starts
        if self.live and self.init is None and not self.resume:
            raise MissionError(
                "--backend sitl fine-tunes a trained policy: it needs --init CHECKPOINT",
                hint="train on the surrogate first (swarmctl train MISSION), then pass --init runs/NAME",
            )

    @property
    def live(self) -> bool:
        return self.backend == "sitl"


@dataclass
class TrainResult:
    """A finished training run.

    Attributes:
        run_dir: where everything went. final_checkpoint, policy_path, metrics_path: its files.
        trainer: the trainer (its learner, stages, outcomes and counters).
        wall_s: wall time of the training loop, this invocation.
        evaluation: the final surrogate evaluation (None with ``eval_episodes=0``).
        landed: who landed at the end of a live fine-tune ([] on the surrogate).
        provenance: what the run started from (backend, init, swarm), as recorded in its checkpoints.
    """

    run_dir: Path
    final_checkpoint: Path
    policy_path: Path
    metrics_path: Path
    trainer: Trainer
    wall_s: float
    evaluation: EvalResult | None = None
    landed: list[bool] = field(default_factory=list)
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def curve_paths(self) -> list[Path]:
        return sorted(self.run_dir.glob("curve_stage*.png"))


def default_run_dir(mission_name: str, resume: bool, root: Path = Path("runs")) -> Path:
    """``runs/NAME``, or ``runs/NAME-2``, ``-3``... when that one is taken (never for a resume)."""
    base = root / mission_name
    if resume or not base.exists() or not any(base.iterdir()):
        return base
    k = 2
    while (base.parent / f"{base.name}-{k}").exists():
        k += 1
    return base.parent / f"{base.name}-{k}"


def setup_torch() -> None:
    """One torch thread: these networks are tiny, and with two threads small ops stall under load (measured).

    (The trainer flushes subnormal floats itself while it runs, and restores IEEE floats after: Trainer.run.)
    """
    import torch

    torch.set_num_threads(1)


def stage_plot(run_dir: Path, records: list[EpisodeRecord], stage: Stage) -> Path:
    """The training-curve PNG of one stage (reward and window success per episode)."""
    from swarmctl.plots import plot_training_curves

    sel = [r for r in records if r.stage == stage.index]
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


class _RunFiles:
    """The run directory's checkpoints and metrics, written as the trainer goes."""

    def __init__(self, mission: Mission, run_dir: Path, provenance: dict[str, Any]) -> None:
        self.mission = mission
        self.run_dir = run_dir
        self.provenance = provenance
        self.metrics_path = run_dir / "metrics.csv"
        self.last_path = run_dir / "last.pt"
        self.records: list[EpisodeRecord] = []
        self.pending: list[EpisodeRecord] = []
        self.save_due = False  # last.pt is due at the end of the current step

    def create(self, mission_path: Path | None) -> None:
        from swarmctl.learn.trainer import write_metrics_header

        self.run_dir.mkdir(parents=True, exist_ok=True)
        if mission_path is not None:
            shutil.copyfile(mission_path, self.run_dir / "mission.yaml")
        else:
            from swarmctl.mission.load import dump_mission

            (self.run_dir / "mission.yaml").write_text(dump_mission(self.mission))
        (self.run_dir / "fingerprint").write_text(self.mission.fingerprint() + "\n")
        write_metrics_header(self.metrics_path)

    def checkpoint(self, tr: Trainer) -> dict[str, Any]:
        from swarmctl.learn.checkpoint import build_checkpoint

        st = tr.stages[min(tr.stage_index, len(tr.stages) - 1)]
        actor_sizes, critic_sizes, phi_sizes = network_sizes(tr.learner)
        return build_checkpoint(
            self.mission,
            tr.learner.state_dict(),
            actor_sizes,
            critic_sizes,
            phi_sizes=phi_sizes,
            stage_index=tr.stage_index,
            threshold_m=st.threshold_m,
            num_stages=len(tr.stages),
            finished=tr.finished,
            trainer_state=tr.state_dict(),
            provenance=self.provenance,
        )

    def save(self, tr: Trainer, name: str) -> Path:
        from swarmctl.learn.checkpoint import save_checkpoint

        return save_checkpoint(self.run_dir / name, self.checkpoint(tr))

    def flush(self) -> None:
        from swarmctl.learn.trainer import append_metrics

        if self.pending:
            append_metrics(self.metrics_path, self.pending)
            self.pending.clear()

    def save_last(self, tr: Trainer) -> Path:
        self.flush()
        self.save_due = False
        return self.save(tr, "last.pt")


def _init_state(mission: Mission, init: Path, on_event: EventHandler | None) -> tuple[Path, dict[str, Any]]:
    """``--init``: the checkpoint's learner state, checked against the mission before anything else starts."""
    pol = resolve_policy(init, mission)
    state = pol.learner_state()
    for note in pol.notes:
        emit(on_event, Note(note, level="warning"))
    assert pol.checkpoint_path is not None  # learner_state() refused anything else
    return pol.checkpoint_path, state


def _resume(trainer: Trainer, mission: Mission, files: _RunFiles, backend: str) -> dict[str, Any]:
    """Restore the trainer from the run's last.pt (or final.pt); rewrite metrics.csv to match. Returns the
    checkpoint's provenance."""
    from swarmctl.learn.checkpoint import load_checkpoint
    from swarmctl.learn.trainer import METRIC_FIELDS, EpisodeRecord, read_metrics, write_metrics_header

    run_dir = files.run_dir
    path = run_dir / "last.pt"
    if not path.is_file():
        path = run_dir / "final.pt"
        if not path.is_file():
            raise CheckpointError(f"nothing to resume in {run_dir}: no last.pt",
                                  hint="pass the --out directory of an interrupted `swarmctl train` run")
    ckpt = load_checkpoint(path)
    if ckpt.get("mission_fingerprint") != mission.fingerprint():
        raise CheckpointError(
            f"{path} was trained on mission fingerprint {ckpt.get('mission_fingerprint')}, "
            f"the mission now has {mission.fingerprint()}",
            hint="resume with the mission file the run started with (a copy is in the run directory)",
        )
    was = ckpt.get("provenance", {}).get("backend", "surrogate")
    if was != backend:
        raise CheckpointError(f"{path} is from a --backend {was} run", hint=f"resume it with --backend {was}")
    if "trainer" not in ckpt:
        raise CheckpointError(f"{path} has no trainer state to resume from")
    try:
        trainer.load_state_dict(ckpt["trainer"])
    except (ValueError, KeyError) as err:
        raise CheckpointError(f"cannot resume from {path}: {err}",
                              hint="resume with the same options (--no-curriculum, --episodes)") from None
    # metrics.csv may hold episodes written after the checkpoint: keep only those the checkpoint has seen.
    metrics = files.metrics_path
    kept = [r for r in read_metrics(metrics) if int(r["episode"]) <= trainer.episodes] if metrics.exists() else []
    write_metrics_header(metrics)
    with open(metrics, "a", newline="") as f:
        w = csv.writer(f)
        for r in kept:
            w.writerow([r[k] for k in METRIC_FIELDS])
    # ... and the stage plots of the stages still to end draw the episodes before the interruption too.
    files.records = [EpisodeRecord.from_row(r) for r in kept]
    return dict(ckpt.get("provenance", {}))


def _run(trainer: Trainer, files: _RunFiles, world: LiveWorld | None,
         should_stop: Callable[[], bool] | None) -> tuple[Any, float]:
    """Run until done or stopped. A safety monitor that ends a live flight, or a vehicle link that fails, lands
    every drone, saves last.pt and re-raises (exit code 4 or 3)."""
    t0 = time.perf_counter()
    try:
        result = trainer.run(should_stop=should_stop)
    except (FlightAborted, VehicleError) as err:
        landed = world.close() if world is not None else []
        files.save_last(trainer)
        raise type(err)(f"{err.message}; the drones were told to land (landed: {landed}) and the training so far "
                        "saved to last.pt", hint=err.hint) from None
    return result, time.perf_counter() - t0


def train_mission(
    mission: Mission,
    run_dir: Path,
    opts: TrainOptions = TrainOptions(),
    *,
    mission_path: Path | None = None,
    endpoints: Endpoints | None = None,
    on_event: EventHandler | None = None,
    sink: TelemetrySink | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train ``mission`` into ``run_dir`` (see the module docstring), or fine-tune on a live swarm.

    Args:
        mission: the mission.
        run_dir: the run directory (created; for ``opts.resume``, the run to continue).
        opts: how to train.
        mission_path: the mission file, copied into the run directory as it is (else the mission is dumped).
        endpoints: the live swarm (``swarmctl.vehicles.swarm.endpoints``), for ``backend="sitl"``.
        on_event: progress (``swarmctl.pipeline.events``).
        sink: telemetry for drone states (the live world's, and the final evaluation's first episode); events
            reach MQTT through ``on_event`` (``publish_events``).
        should_stop: polled every step; True stops after the step (then last.pt is saved and ``Interrupted``
            raised, and ``opts.resume`` continues).

    Raises:
        MissionError: bad options. CheckpointError: an ``init`` or a resume that does not fit.
        FlightAborted, VehicleError: a live fine-tune's monitor or link ended it (drones landed, last.pt saved).
        Interrupted: ``should_stop`` said so, or Ctrl-C arrived before the loop (drones told to land).
    """
    from swarmctl.learn.trainer import Trainer

    live = opts.live
    if live and endpoints is None:
        raise MissionError("--backend sitl needs a live swarm", hint="start one with swarmctl sitl-up MISSION")
    setup_torch()
    episodes = (SITL_EPISODES if opts.episodes is None else opts.episodes) if live else opts.episodes
    warmup = (SITL_WARMUP_EPISODES if opts.warmup_episodes is None else opts.warmup_episodes) if live \
        else opts.warmup_episodes
    curriculum = opts.curriculum and not live  # fine-tuning: one stage at the final threshold
    provenance: dict[str, Any] = {"backend": opts.backend}
    init_state = None
    if opts.init is not None:  # checked before any link opens: a bad checkpoint never gets a drone airborne
        init_path, init_state = _init_state(mission, opts.init, on_event)
        provenance["init"] = str(init_path)
    files = _RunFiles(mission, run_dir, provenance)
    trainer_ref: list[Trainer] = []

    def on_episode(rec: EpisodeRecord) -> None:
        files.records.append(rec)
        files.pending.append(rec)
        emit(on_event, EpisodeDone(rec))
        if rec.episode % opts.checkpoint_every == 0:
            files.save_due = True  # at the end of this step (on_step_end), where the state is a resume point

    def on_step_end() -> None:
        if files.save_due:
            files.save_last(trainer_ref[0])

    def on_stage_end(outcome: StageOutcome) -> None:
        tr = trainer_ref[0]
        files.flush()
        path = files.save(tr, f"stage{outcome.index + 1}.pt")
        stage_plot(run_dir, files.records, tr.stages[outcome.index])
        emit(on_event, StageDone(outcome, path))

    world: LiveWorld | None = None
    try:
        if live:
            from swarmctl.vehicles.live import LiveWorld

            assert endpoints is not None
            provenance["swarm"] = endpoints.source
            emit(on_event, Note(f"live swarm: {len(endpoints.drones)} drones from {endpoints.source} (speedup "
                                f"{endpoints.speedup:g}); every command goes through the safety monitor"))
            world = LiveWorld(mission, endpoints, on_step=live_step_publisher(mission, sink))
        t = mission.training
        trainer_cls = Trainer
        if mission.task is not None:  # a task family: one drawn task per round (swarmctl.learn.generalist)
            if live:
                raise MissionError(f"mission {mission.name!r} has a task: family, which trains on the surrogate only",
                                   hint="drop --backend sitl, or fine-tune with a mission without task:")
            from swarmctl.learn.generalist import GeneralistTrainer

            trainer_cls = GeneralistTrainer
        trainer = trainer_cls(
            mission, seed=opts.seed, curriculum=curriculum, max_episodes=episodes, on_episode=on_episode,
            on_stage_end=on_stage_end, on_step_end=on_step_end, world=world, init_learner_state=init_state,
            sigma=t.noise.sigma_end if live else None, learning_starts=t.batch_size if live else None,
            policy_check=not live, warmup_episodes=warmup,
        )
        trainer_ref.append(trainer)
        if trainer.cfg.bc_shield_weight < t.bc_shield_weight:  # the trainer turned the term off (a live world)
            emit(on_event, Note(f"training.bc_shield_target {t.bc_shield_target!r} is off on a live swarm (only the "
                                "surrogate can say what the shields would have sent); the rest of the training "
                                "section applies"))
        if opts.resume:
            for key, value in _resume(trainer, mission, files, opts.backend).items():
                provenance.setdefault(key, value)  # e.g. the init the run started from
            emit(on_event, Resumed(run_dir, trainer.stage_index, len(trainer.stages), trainer.episodes,
                                   trainer.updates, len(trainer.buffer)))
        else:
            files.create(mission_path)
        emit(on_event, TrainingStarted(
            mission.name, opts.backend, mission.n_drones, tuple(s.threshold_m for s in trainer.stages), curriculum,
            trainer.num_envs, trainer.updates_per_step, trainer.seed, provenance.get("init"), run_dir,
            tuple(s.max_episodes for s in trainer.stages),
        ))
        result, wall = _run(trainer, files, world, should_stop)
        landed: list[bool] = []
        if world is not None:
            landed = world.close()
            emit(on_event, Landed(landed))
        if not result.finished:
            last = files.save_last(trainer)
            raise Interrupted(
                f"training interrupted at stage {trainer.stage_index + 1}, episode {trainer.episodes}; "
                f"checkpoint saved to {last}",
                hint=f"continue with: swarmctl train {mission_path or 'MISSION'} --out {run_dir} --resume"
                + (" --backend sitl" if live else ""),
            )
        files.flush()
        final_path = files.save(trainer, "final.pt")
        files.save(trainer, "last.pt")
        pol = policy_from_checkpoint(files.checkpoint(trainer), str(final_path), file_sha256(final_path))
        policy_path = pol.save(run_dir / "policy.npz")
        emit(on_event, TrainingDone(wall, trainer.wall_s, trainer.episodes, trainer.updates, trainer.outcomes))
        out = TrainResult(run_dir, final_path, policy_path, files.metrics_path, trainer, wall, landed=landed,
                          provenance=provenance)
        if opts.eval_episodes > 0:
            try:
                out.evaluation = _final_eval(mission, pol, opts, trainer.seed, run_dir, on_event, sink, final_path)
            except KeyboardInterrupt:
                raise Interrupted(
                    f"interrupted during the final evaluation; training finished and is saved in {final_path}",
                    hint=f"evaluate it with: swarmctl eval {mission_path or 'MISSION'} --policy {run_dir}",
                ) from None
        return out
    except KeyboardInterrupt:  # before the loop's own stop (connecting, taking off), or a second Ctrl-C
        raise Interrupted(
            "training interrupted" + ("; every drone was told to land" if world is not None else ""),
            hint=f"last.pt in {run_dir}, if written, continues with --resume",
        ) from None
    finally:
        if world is not None:
            world.close()  # idempotent: lands every drone if anything above failed
        files.flush()


def _final_eval(mission: Mission, pol: Any, opts: TrainOptions, seed: int, run_dir: Path,
                on_event: EventHandler | None, sink: TelemetrySink | None, final_path: Path) -> EvalResult:
    """The final policy on the surrogate: eval.json and trajectory.png in the run directory."""
    from swarmctl.pipeline.policy import ResolvedPolicy

    resolved = ResolvedPolicy("checkpoint", f"checkpoint {final_path}", policy_controller(pol), mission, pol,
                              final_path, any_count=pol.flies_any_count)
    starts = eval_starts(mission, opts.eval_starts)
    ev = evaluate_surrogate(mission, resolved, EvalOptions(opts.eval_episodes, starts, eval_seed(mission, seed)),
                            sink=sink, on_event=on_event)
    ev.write_json(run_dir / "eval.json")
    ev.plot(mission, run_dir / "trajectory.png",
            f"{mission.name}: maddpg, the worst of {opts.eval_episodes} episodes ({starts} starts)")
    return ev


def fine_tune(mission: Mission, init: Path, run_dir: Path, endpoints: Endpoints, *,
              episodes: int | None = None, on_event: EventHandler | None = None,
              should_stop: Callable[[], bool] | None = None, **options: Any) -> TrainResult:
    """Fine-tune the policy ``init`` (a ``.pt`` or run directory) on the live swarm ``endpoints``.

    The same as ``train_mission(mission, run_dir, TrainOptions(backend="sitl", init=init, ...))``.
    """
    opts = TrainOptions(backend="sitl", init=init, episodes=episodes, **options)
    return train_mission(mission, run_dir, opts, endpoints=endpoints, on_event=on_event, should_stop=should_stop)


def network_sizes(learner: Any) -> tuple[tuple[int, ...], tuple[int, ...], dict[str, tuple[int, ...]] | None]:
    """A learner's recorded widths: (actor, critic, None) for the stacked MLPs; for the shared deep-sets
    networks the heads' (rho) widths and ``{"actor": phi, "critic": phi}`` (``build_checkpoint``)."""
    from swarmctl.learn.deepsets import SharedDeepSetsActor, SharedPooledCritic

    actor, critic = learner.actor_net, learner.critic_net
    if isinstance(actor, SharedDeepSetsActor) and isinstance(critic, SharedPooledCritic):
        return actor.rho_sizes, critic.rho_sizes, {"actor": actor.phi_sizes, "critic": critic.phi_sizes}
    # the Trainer builds MADDPG's default StackedMLPNet networks otherwise, whose stacked shapes are known
    assert learner.actor is not None and learner.critic is not None
    return learner.actor.sizes, learner.critic.sizes, None
