"""A 6-trial triangle sweep on a local Ray against the same 6 trials one after another, in one run: the ratio.

    .venv/bin/python benchmarks/sweep_speedup.py [--episodes N] [--eval-episodes 50] [--order aba|ab]
        [--out runs/sweep_speedup]

The trials: ``missions/triangle.yaml`` with seeds 0-5 and a sweep file's defaults (``--episodes N`` caps each
stage's episodes, for a quicker measurement; ``--eval-episodes N`` changes the final evaluation's 200 episodes),
each trained by ``swarmctl.pipeline.train.train_mission`` and scored on jittered starts. "Sequential" calls
``swarmctl.sweep.trial.run_trial`` for each, one after another, in this process; "sweep" runs the same trials with
``swarmctl.sweep.run.run_sweep`` on a local Ray with every core (its start-up and shutdown included in the time).

``--order aba`` (the default) interleaves the two halves so that a host whose speed drifts during the run (a
shared virtual machine) weighs on both alike: the first half of the trials runs sequentially, then the sweep of
all of them, then the second half sequentially; the sequential time is the sum of the two blocks, whose middle
lies at the sweep's middle, so a drift linear in time cancels out of the ratio. ``--order ab`` is the old order
(all sequential trials, then the sweep). The JSON line also carries each sequential block's own time and the
ratio it alone would give (``ratio_first_block``, ``ratio_last_block``: the sweep against that block's time
scaled up by its trials' share of the work, judged by the same trials' times in the sweep), so drift shows as
the two disagreeing.

One JSON line: both wall times, the ratio sweep/sequential (the target on a 2-core machine: <= 0.6), the cores,
the load average before and after, and where the sweep's time went: ``trials_span_s`` from the first trial's start
to the last one's end (in the workers), the rest (``ray_overhead_s``: Ray's start, the workers' first imports
before a trial starts, Ray's shutdown), and ``trial_s_sequential`` / ``trial_s_sweep``, each trial's own wall
time alone and beside another.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import yaml

from swarmctl.sweep.run import run_sweep
from swarmctl.sweep.spec import load_sweep
from swarmctl.sweep.trial import TrialTask, run_trial

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None, help="max episodes per stage (default: the mission's)")
    ap.add_argument("--eval-episodes", type=int, default=None, help="final evaluation episodes (default: 200, a sweep's)")
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--cpus-per-trial", type=float, default=None,
                    help="what each sweep trial reserves (the sweep file's eval.cpus_per_trial; default 1)")
    ap.add_argument("--order", choices=("aba", "ab"), default="aba",
                    help="aba: half the sequential trials, the sweep, the other half (drift cancels); ab: all, then the sweep")
    ap.add_argument("--out", type=Path, default=Path("runs/sweep_speedup"))
    args = ap.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    sweep_file = args.out / "sweep.yaml"
    sweep_file.write_text(yaml.safe_dump({
        "name": "sweep_speedup", "mission": str(ROOT / "missions" / "triangle.yaml"), "run": "train",
        "seeds": list(range(args.trials)),
        "train": {"episodes": args.episodes,
                  **({} if args.eval_episodes is None else {"eval_episodes": args.eval_episodes})},
        **({} if args.cpus_per_trial is None else {"eval": {"cpus_per_trial": args.cpus_per_trial}}),
    }))
    sweep = load_sweep(sweep_file)
    load_before = os.getloadavg()

    seq_dir = args.out / "sequential"
    options = sweep.spec.train.model_dump()
    trials = list(sweep.trials)
    first = trials[: len(trials) // 2] if args.order == "aba" else trials
    blocks = [first, trials[len(first):]]

    def sequential_block(block: list) -> tuple[float, list[float]]:
        t0 = time.perf_counter()
        walls = [run_trial(TrialTask(t.trial_id, t.params, t.seed, t.mission, seq_dir / t.trial_id, "train",
                                     options))["wall_s"] for t in block]
        return time.perf_counter() - t0, walls

    block_s, walls_first = sequential_block(blocks[0])
    t0 = time.perf_counter()
    sweep_t0_wall = time.time()
    res = run_sweep(sweep, args.out / "sweep")
    sweep_s = time.perf_counter() - t0
    block2_s, walls_second = sequential_block(blocks[1])
    sequential_s = block_s + block2_s
    seq_trial_s = walls_first + walls_second
    assert len(res.ran) == len(sweep.trials) and not res.failed, res.failed
    by_id = {r["trial"]: r for r in res.ran}
    recs = [by_id[t.trial_id] for t in sweep.trials]
    span_s = max(r["started_at"] + r["wall_s"] for r in recs) - min(r["started_at"] for r in recs)

    print(json.dumps({
        "trials": len(sweep.trials), "episodes_per_stage": args.episodes, "eval_episodes": sweep.spec.train.eval_episodes,
        "cpus": os.cpu_count(), "cpus_per_trial": sweep.cpus_per_trial, "sequential_s": round(sequential_s, 1), "sweep_s": round(sweep_s, 1),
        "ratio": round(sweep_s / sequential_s, 3), "target": 0.6, "order": args.order,
        "sequential_blocks_s": [round(block_s, 1), round(block2_s, 1)],
        **_block_ratios(sweep_s, [r["wall_s"] for r in recs], len(blocks[0]), block_s, block2_s),
        "trials_span_s": round(span_s, 1), "ray_overhead_s": round(sweep_s - span_s, 1),
        "trial_s_sequential": [round(x, 1) for x in seq_trial_s], "trial_s_sweep": [round(r["wall_s"], 1) for r in recs],
        # The schedule: each trial's worker and its start and end, in seconds from the sweep call's start.
        "schedule": [{"trial": r["trial"], "worker_pid": r["node"]["pid"],
                      "start_s": round(r["started_at"] - sweep_t0_wall, 2),
                      "end_s": round(r["started_at"] + r["wall_s"] - sweep_t0_wall, 2)} for r in recs],
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }), flush=True)


def _block_ratios(sweep_s: float, sweep_trial_s: list[float], n_first: int, first_s: float,
                  second_s: float) -> dict[str, float]:
    """The ratio each sequential block alone would give, had the whole sequential half run at that block's speed.

    A block's share of the work is its trials' share of the trials' wall times in the sweep (all run in one
    stretch, so drift between the blocks does not skew the shares). Ratios that agree mean the host held its speed.
    """
    if not (first_s and second_s and 0 < n_first < len(sweep_trial_s)):
        return {}
    share_first = sum(sweep_trial_s[:n_first]) / sum(sweep_trial_s)
    return {"ratio_first_block": round(sweep_s * share_first / first_s, 3),
            "ratio_last_block": round(sweep_s * (1.0 - share_first) / second_s, 3)}


if __name__ == "__main__":
    main()
