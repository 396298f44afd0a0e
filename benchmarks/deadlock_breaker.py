"""The deadlock breaker, off against on: each policy on each mission, 200 episodes, the safety monitor in the loop.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/deadlock_breaker.py --missions FILE ... --policy SPEC ...
        [--episodes 200] [--starts jitter] [--seed S] [--breaker-stall-s 2] [--breaker-speed-m-s 1]
        [--avoidance off|orca] [--out FILE.jsonl] [--table]

For every mission and policy it runs ``swarmctl.pipeline.evaluate.evaluate_surrogate`` (the code behind
``swarmctl eval``, shields in the loop) twice from the same starts: on the mission as it is (its own
``safety.deadlock_breaker``, ``off`` in every shipped mission) and on a copy with ``deadlock_breaker: right_hand``
(and the given stall time and least turned speed). ``--avoidance orca`` sets ``safety.avoidance: orca`` in both runs
(docs/safety.md, "Avoidance"). It prints one JSON line per run:

    {"benchmark": "deadlock_breaker", "mission": "triangle", "policy": "runs/triangle", "breaker": "off",
     "avoidance": "off", "episodes": 200, "starts": "jitter", "seed": S, "success_rate": x, "deadlocks": n, "collisions": n,
     "near_misses": n, "min_separation_m": x, "time_to_formation_s": x, "shield_interventions_per_episode": x,
     "wall_s": x, "cpu_s": x}

A shared (deepsets) policy flies each mission in its own observation layout, as in ``benchmarks/hard_missions.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from hard_missions import _in_policy_layout, _shown  # noqa: E402


def measure(mission_path: Path, spec: str, breaker: str | None, episodes: int, starts: str, seed: int | None,
            stall_s: float, speed_m_s: float, avoidance: str | None = None) -> dict[str, Any]:
    """One mission x policy x breaker setting (None: the mission's own): its JSON line."""
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.episode import eval_seed
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy

    m = _in_policy_layout(load_mission(mission_path), spec)
    if avoidance is not None:
        m = m.model_copy(update={"safety": m.safety.model_copy(update={"avoidance": avoidance})})
    if breaker is not None:
        m = m.model_copy(update={"safety": m.safety.model_copy(update={
            "deadlock_breaker": breaker, "breaker_stall_s": stall_s, "breaker_speed_m_s": speed_m_s})})
    opts = EvalOptions(episodes=episodes, starts=starts, seed=eval_seed(m) if seed is None else seed, safety=True)
    t0, c0 = time.perf_counter(), time.process_time()
    s = evaluate_surrogate(m, resolve_policy(spec, m), opts).report.summary()
    return {
        "benchmark": "deadlock_breaker", "mission": m.name, "file": _shown(mission_path), "policy": spec,
        "breaker": m.safety.deadlock_breaker, "breaker_stall_s": m.safety.breaker_stall_s,
        "breaker_speed_m_s": m.safety.breaker_speed_m_s, "avoidance": m.safety.avoidance,
        "episodes": int(s["episodes"]), "starts": starts,
        "seed": opts.seed, "success_rate": s["success_rate"], "deadlocks": s["deadlocks"],
        "collisions": s["collisions"], "near_misses": s["near_misses"], "min_separation_m": s["min_separation_m"],
        "min_separation_limit_m": float(m.safety.min_separation_m), "time_to_formation_s": s["time_to_formation_s"],
        "shield_interventions_per_episode": s["shield_interventions_per_episode"],
        "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2),
    }


def table(lines: list[dict[str, Any]]) -> str:
    """The lines as a markdown table."""
    out = ["| mission | policy | breaker | success | deadlock episodes | collisions | near-miss episodes | "
           "min separation | time to formation | shield interventions / episode |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for x in lines:
        t = "-" if x["time_to_formation_s"] is None else f"{x['time_to_formation_s']:.1f} s"
        out.append(f"| {x['mission']} | {x['policy']} | {x['breaker']} | {100 * x['success_rate']:.1f} % | "
                   f"{x['deadlocks']} | {x['collisions']} | {x['near_misses']} | {x['min_separation_m']:.2f} m | "
                   f"{t} | {x['shield_interventions_per_episode']:.1f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--missions", nargs="+", type=Path, required=True)
    ap.add_argument("--policy", action="append", required=True, help="a policy spec; repeatable")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--starts", default="jitter", choices=("fixed", "jitter", "random"))
    ap.add_argument("--seed", type=int, default=None, help="default: each mission's training.seed + 1000")
    ap.add_argument("--breaker-stall-s", type=float, default=2.0)
    ap.add_argument("--breaker-speed-m-s", type=float, default=1.0)
    ap.add_argument("--avoidance", choices=("off", "orca"), default=None,
                    help="set safety.avoidance in every run (default: each mission's own)")
    ap.add_argument("--only-on", action="store_true", help="skip the run with the mission's own setting")
    ap.add_argument("--out", type=Path, default=None, help="also append the JSON lines to this file")
    ap.add_argument("--table", action="store_true", help="end with a markdown table")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if any(p not in ("greedy", "orca", "zero") for p in args.policy):
        from swarmctl.pipeline.train import setup_torch

        setup_torch()
    lines = []
    for path in args.missions:
        for spec in args.policy:
            for breaker in ((None,) if not args.only_on else ()) + ("right_hand",):
                x = measure(path, spec, breaker, args.episodes, args.starts, args.seed, args.breaker_stall_s,
                            args.breaker_speed_m_s, args.avoidance)
                lines.append(x)
                print(json.dumps(x), flush=True)
                if args.out is not None:
                    with args.out.open("a") as f:
                        f.write(json.dumps(x) + "\n")
    if args.table:
        print(table(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
