"""Probe (not a shipped feature): how much the last stage's policy changes from snapshot to snapshot, and whether a
validation score picks a snapshot that is better on held-out starts.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/snapshot_probe.py [--mission missions/triangle.yaml] [--seed 0]
        [--min-episodes 400] [--every 40] [--val-episodes 100] [--test-episodes 200]

Trains the mission with ``swarmctl.learn.trainer.Trainer`` (as ``swarmctl train`` does), the last stage with
``min_episodes`` (so it keeps training after it first converges), and copies the actors' weights every ``--every``
episodes of that stage, and at the end (the policy ``train`` would ship). Each snapshot is then scored on the
surrogate with the flight's shields and the hold after the formation, on two sets of jittered starts: validation
(seed S+500) and test (seed S+1000, the starts ``swarmctl train``'s own final evaluation uses). One JSON line per
snapshot: the stage episode, then the metrics on both sets.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from swarmctl.learn.evaluate import evaluate_rollouts, rollout_surrogate
from swarmctl.learn.trainer import Trainer
from swarmctl.mission import load_mission
from swarmctl.pipeline.train import setup_torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from approach_brake import metric_fields, with_last_stage_min_episodes  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=ROOT / "missions" / "triangle.yaml")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-episodes", type=int, default=400, help="the last stage's min_episodes")
    ap.add_argument("--every", type=int, default=40, help="snapshot every this many episodes of the last stage")
    ap.add_argument("--val-episodes", type=int, default=100)
    ap.add_argument("--test-episodes", type=int, default=200)
    args = ap.parse_args()

    setup_torch()
    mission = load_mission(args.mission)
    mission = with_last_stage_min_episodes(mission, args.min_episodes)
    last = len(mission.curriculum.stages) - 1
    snaps: list[tuple[int, object]] = []
    ref: list[Trainer] = []

    def on_step_end() -> None:
        tr = ref[0]
        if tr.stage_index == last and tr.tracker.episodes >= (len(snaps) + 1) * args.every:
            snaps.append((tr.tracker.episodes, tr.learner.actor_params.clone()))

    trainer = Trainer(mission, seed=args.seed, on_step_end=on_step_end)
    ref.append(trainer)
    trainer.run()
    learner = trainer.learner
    snaps.append((-1, learner.actor_params.clone()))  # -1: the final policy, as shipped
    outcome = trainer.outcomes[-1]

    def act(obs: np.ndarray, pos: np.ndarray, vel: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        return learner.act(obs)

    for episode, params in snaps:
        learner.actor_params.copy_(params)  # type: ignore[arg-type]
        row: dict[str, object] = {"benchmark": "snapshot_probe", "seed": args.seed, "stage_episode": episode,
                                  "stage_converged_at": outcome.episodes_to_converge,
                                  "stage_episodes": outcome.episodes}
        for name, n, seed in (("val", args.val_episodes, args.seed + 500), ("test", args.test_episodes,
                                                                            args.seed + 1000)):
            m = evaluate_rollouts(mission, rollout_surrogate(mission, act, n, seed=seed)).metrics
            row.update({f"{name}_{k}": v for k, v in metric_fields(m).items()})
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
