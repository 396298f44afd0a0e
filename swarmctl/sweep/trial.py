"""One sweep trial, run through the library core: ``train_mission`` (then its surrogate evaluation), or an
evaluation of a policy on the surrogate or on a SITL swarm the trial launches for itself.

``run_trial`` is plain Python (no Ray): ``swarmctl.sweep.run`` calls it inside a Ray task, and a test or a
benchmark can call it directly. It prints nothing and returns the trial's record (``results.jsonl``'s line).
"""

from __future__ import annotations

import asyncio
import json
import random
import shutil
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from swarmctl.mission import Mission
from swarmctl.pipeline.events import EventHandler
from swarmctl.sweep.spec import METRICS

SITL_SUBDIR = "sitl"


@dataclass(frozen=True)
class TrialTask:
    """Everything a worker needs for one trial (picklable: the mission travels as a validated model).

    Attributes:
        trial_id, params, seed: the trial (``swarmctl.sweep.spec.Trial``).
        mission: its mission. trial_dir: ``SWEEP_DIR/TRIAL`` (emptied first: a partial one is from a killed run).
        run: ``train`` or ``eval``. options: the sweep file's ``train:`` or ``eval:`` section as a dict.
        policy: ``run: eval``: the policy spec. binary: a real arducopter (None: surrogate copters).
        tensorboard_dir: where this trial's TensorBoard events go (None: none).
    """

    trial_id: str
    params: dict[str, Any]
    seed: int
    mission: Mission
    trial_dir: Path
    run: Literal["train", "eval"]
    options: dict[str, Any]
    policy: str = "greedy"
    binary: Path | None = None
    tensorboard_dir: Path | None = None


def numeric_metrics(summary: dict[str, Any]) -> dict[str, float | None]:
    """The recorded metrics: those of ``METRICS`` in ``summary`` (None where the summary has None)."""
    out: dict[str, float | None] = {}
    for key in METRICS:
        if key in summary:
            v = summary[key]
            out[key] = None if v is None else float(v)
    return out


def run_trial(task: TrialTask, on_event: EventHandler | None = None) -> dict[str, Any]:
    """Run one trial into ``task.trial_dir`` and return its record (without ``node``, which the caller adds).

    Raises:
        SwarmctlError: what the core raised (a bad checkpoint, a swarm that did not start, ...).
        Interrupted: Ctrl-C (a cancelled Ray task) reached it; a live swarm was landed and stopped.
    """
    from swarmctl.pipeline.events import fan_out
    from swarmctl.pipeline.train import setup_torch

    setup_torch()  # one torch thread per trial: each trial holds one CPU
    import torch

    threads = torch.get_num_threads()
    if task.trial_dir.exists():
        shutil.rmtree(task.trial_dir)  # left by a killed or failed run of this trial: it starts again
    task.trial_dir.mkdir(parents=True)
    logger = None
    if task.tensorboard_dir is not None:
        from swarmctl.pipeline.tracking import TensorboardLogger

        if task.tensorboard_dir.exists():
            shutil.rmtree(task.tensorboard_dir)
        logger = TensorboardLogger(task.tensorboard_dir, {**task.params, "seed": task.seed})
    handler = fan_out(on_event, logger)
    t0 = time.perf_counter()
    started_at = time.time()
    extra: dict[str, Any] = {}
    try:
        if task.run == "train":
            metrics = _train(task, handler)
        else:
            metrics, extra = _evaluate(task, handler)
    finally:
        if logger is not None:
            logger.close()
    record = {"trial": task.trial_id, "status": "ok", "params": task.params, "seed": task.seed,
              "metrics": metrics, "wall_s": round(time.perf_counter() - t0, 3), "started_at": started_at, "dir": str(task.trial_dir),
              "host": socket.gethostname(), "torch_threads": threads, **extra}
    (task.trial_dir / "trial.json").write_text(json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")
    return record


def _train(task: TrialTask, on_event: EventHandler) -> dict[str, float | None]:
    from swarmctl.pipeline.train import TrainOptions, train_mission

    o = task.options
    own_eval = o["eval_seed"] is not None or o["eval_after_formation"] != "hold"
    opts = TrainOptions(curriculum=o["curriculum"], episodes=o["episodes"], warmup_episodes=o["warmup_episodes"],
                        eval_episodes=0 if own_eval else o["eval_episodes"], eval_starts=o["eval_starts"])
    res = train_mission(task.mission, task.trial_dir, opts, on_event=on_event)
    evaluation = res.evaluation
    if own_eval and o["eval_episodes"] > 0:  # the sweep's own starts seed or after-formation rule
        from swarmctl.pipeline.episode import eval_seed, eval_starts
        from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
        from swarmctl.pipeline.policy import resolve_policy

        seed = o["eval_seed"] if o["eval_seed"] is not None else eval_seed(task.mission, res.trainer.seed)
        evaluation = evaluate_surrogate(task.mission, resolve_policy(res.final_checkpoint, task.mission),
                                        EvalOptions(o["eval_episodes"], eval_starts(task.mission, o["eval_starts"]),
                                                    seed,
                                                    after_formation=o["eval_after_formation"]), on_event=on_event)
        evaluation.write_json(task.trial_dir / "eval.json")
    metrics = numeric_metrics(evaluation.summary()) if evaluation is not None else {}
    metrics.update(train_episodes=float(res.trainer.episodes), train_updates=float(res.trainer.updates),
                   train_wall_s=round(res.wall_s, 3))
    for o_ in res.trainer.outcomes:
        metrics[f"stage{o_.index + 1}_episodes"] = float(o_.episodes)
        metrics[f"stage{o_.index + 1}_converged"] = float(o_.converged)
    return metrics


def _evaluate(task: TrialTask, on_event: EventHandler) -> tuple[dict[str, float | None], dict[str, Any]]:
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_live, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy

    o = task.options
    m = task.mission
    policy = resolve_policy(task.policy, m)
    opts = EvalOptions(episodes=o["episodes"], starts=o["starts"], seed=task.seed,
                       after_formation=o["after_formation"], steps=o["steps"])
    if o["backend"] == "surrogate":
        ev = evaluate_surrogate(m, policy, opts, on_event=on_event)
        ev.write_json(task.trial_dir / "eval.json")
        return numeric_metrics(ev.summary()), {}
    from swarmctl.sitl.launcher import SitlFleet
    from swarmctl.vehicles.swarm import endpoints

    run_dir = task.trial_dir / SITL_SUBDIR
    fleet = SitlFleet(m, run_dir=run_dir, surrogate=task.binary is None, binary=task.binary,
                      speedup=float(o["speedup"]), flight_base_port=None, instance_base=_instance_base(m, task),
                      timeout_s=120.0, boot_delay_s=4.0)
    loop = asyncio.new_event_loop()
    try:
        loop.run_until_complete(fleet.__aenter__())  # stops what it started if it fails
        assert fleet.state is not None
        swarm = {"flight_base_port": fleet.flight_base_port, "instance_base": fleet.instance_base,
                 "flight_ports": [i.flight_port for i in fleet.state.instances],
                 "status_ports": [i.status_port for i in fleet.state.instances],
                 "pids": [i.pid for i in fleet.state.instances], "surrogate_copters": task.binary is None}
        ev = evaluate_live(m, policy, opts, endpoints(m, run_dir, prefer="sitl"), on_event=on_event)
    finally:
        loop.run_until_complete(fleet.close())  # idempotent; every instance stopped by its pid
        loop.close()
    ev.write_json(task.trial_dir / "eval.json")
    return numeric_metrics(ev.summary()), {"swarm": swarm}


def _instance_base(mission: Mission, task: TrialTask) -> int:
    """A random SITL instance base (so real binaries' ``-I`` ports, 5501 + 10 I and 5760 + 10 I, differ between
    parallel trials); the launcher then refuses one in use (docs/sitl.md, "Port ownership")."""
    if task.binary is None:
        return 0  # surrogate copters bind no SITL ports: only their flight and status ports, picked free
    top = (65535 - 5760) // 10 - mission.n_drones
    return random.SystemRandom().randrange(0, top + 1)
