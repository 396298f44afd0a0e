"""The hard missions: greedy, ORCA and any other policy on every ``missions/hard/`` mission, from the same starts.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/hard_missions.py [--episodes 200] [--policy SPEC ...]
        [--missions FILE ...] [--starts jitter] [--seed S] [--safety] [--table] [--out FILE.jsonl]

For each mission (default: every ``missions/hard/*.yaml``) and each policy spec (default ``greedy`` and
``orca``; ``--policy`` replaces them and is repeatable: ``--policy greedy --policy orca --policy runs/x``) it
runs ``swarmctl.pipeline.evaluate.evaluate_surrogate`` -- the code behind ``swarmctl eval`` -- with the same
starts for every policy (``--starts``, ``--seed``; default seed: the mission's ``training.seed + 1000``, as
``eval``), and prints one JSON line:

    {"benchmark": "hard_missions", "mission": "hard-swap8", "policy": "orca", "episodes": N, "safety": false,
     "starts": "jitter", "seed": S, "success_rate": x, "collisions": n, "near_misses": n,
     "near_miss_rate": x, "below_min_separation_rate": x, "min_separation_m": x, "time_to_formation_s": x,
     "deadlocks": n | null, "wall_s": x}

``near_misses`` / ``near_miss_rate`` are episodes whose closest pair passed below ``safety.min_separation_m``
without colliding (``eval``'s near-miss); ``below_min_separation_rate`` counts collisions too.
``min_separation_m`` is the closest pair over all episodes; ``time_to_formation_s`` the mean over the
successful episodes (null when none succeeded). By default the raw policy flies (its own avoidance; no
safety monitor); ``--safety`` puts the flight's monitor in the loop as ``fly`` does (slow: the shields'
deadlocks run every such episode to its time limit; ``deadlocks`` counts them, null without the monitor).
A shared (deepsets) policy, which reads the ``neighbours`` layout, flies each mission in its own observation layout
(the same drones, formation and safety). ``--table`` ends with a markdown table of the lines; ``--table-from FILE`` prints the table of an earlier
``--out FILE`` without running anything.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
HARD = ROOT / "missions" / "hard"
ORDER = ("swap4", "swap6", "swap8", "swap12", "cross8", "shuffle12")
"""The table's order; any other file in missions/hard/ comes after them."""


def _shown(path: Path) -> str:
    """A mission path as the lines record it: relative to the repository when it is inside it."""
    p = path.resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def _in_policy_layout(m: Any, spec: str) -> Any:
    """``m`` as a shared (deepsets) policy sees it: the same drones, formation and safety, in the policy's
    observation layout (the hard missions are written in the paper's joint layout, which such a policy does not
    read). Any other policy: ``m`` unchanged."""
    from swarmctl.fly.policy import NumpyPolicy
    from swarmctl.pipeline.policy import BUILTIN

    if spec in BUILTIN:
        return m
    path = Path(spec) / "policy.npz" if Path(spec).is_dir() else Path(spec)
    if path.suffix != ".npz" or not path.is_file():
        return m
    meta = NumpyPolicy.load(path).metadata
    if meta.get("network") != "deepsets":
        return m
    return m.model_copy(update={
        "observation": meta["observation_mode"],
        "observation_last_command": bool(meta.get("observation_last_command", False)),
        "observation_neighbours": int(meta["observation_neighbours"]),
        "training": m.training.model_copy(update={"network": "deepsets"}),
    })


def measure(mission_path: Path, spec: str, episodes: int, starts: str, seed: int | None,
            safety: bool) -> dict[str, Any]:
    """One mission x policy: its JSON line."""
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.episode import eval_seed
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy

    m = _in_policy_layout(load_mission(mission_path), spec)
    opts = EvalOptions(episodes=episodes, starts=starts, seed=eval_seed(m) if seed is None else seed, safety=safety)
    t0 = time.perf_counter()
    s = evaluate_surrogate(m, resolve_policy(spec, m), opts).report.summary()
    n = int(s["episodes"])
    return {
        "benchmark": "hard_missions", "mission": m.name, "file": _shown(mission_path), "policy": spec,
        "episodes": n, "safety": safety, "starts": opts.starts, "seed": opts.seed,
        "success_rate": s["success_rate"], "collisions": s["collisions"], "near_misses": s["near_misses"],
        "near_miss_rate": s["near_misses"] / n, "below_min_separation_rate": (s["near_misses"] + s["collisions"]) / n,
        "min_separation_m": s["min_separation_m"], "min_separation_limit_m": float(m.safety.min_separation_m),
        "time_to_formation_s": s["time_to_formation_s"], "deadlocks": s["deadlocks"],
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def table(lines: list[dict[str, Any]]) -> str:
    """The lines as the markdown table docs/results.md quotes."""
    out = ["| mission | policy | success | collision episodes | near-miss episodes | below min separation (either) "
           "| min separation | time to formation | deadlock episodes |",
           "|---|---|---|---|---|---|---|---|---|"]
    for x in lines:
        t = "-" if x["time_to_formation_s"] is None else f"{x['time_to_formation_s']:.1f} s"
        out.append(f"| {x['mission']} | {x['policy']} | {100 * x['success_rate']:.1f} % | "
                   f"{100 * x['collisions'] / x['episodes']:.1f} % | {100 * x['near_miss_rate']:.1f} % | "
                   f"{100 * x['below_min_separation_rate']:.1f} % | {x['min_separation_m']:.3f} m | {t} | "
                   f"{'-' if x['deadlocks'] is None else x['deadlocks']} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--policy", action="append", default=None,
                    help="a policy spec (greedy, orca, zero, .npz, .pt, run directory); repeatable "
                         "(default: greedy and orca)")
    ap.add_argument("--missions", nargs="+", type=Path, default=None, help="default: missions/hard/*.yaml")
    ap.add_argument("--starts", default="jitter", choices=("fixed", "jitter", "random"))
    ap.add_argument("--seed", type=int, default=None, help="default: each mission's training.seed + 1000")
    ap.add_argument("--safety", action="store_true", help="fly the flight's safety monitor in the loop")
    ap.add_argument("--table", action="store_true", help="end with a markdown table")
    ap.add_argument("--out", type=Path, default=None, help="also append the JSON lines to this file")
    ap.add_argument("--table-from", type=Path, default=None,
                    help="run nothing: print the markdown table of the JSON lines in this file (an earlier --out)")
    args = ap.parse_args(argv)
    if args.table_from is not None:
        print(table([json.loads(x) for x in args.table_from.read_text().splitlines() if x.strip()]))
        return 0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    policies = args.policy or ["greedy", "orca"]
    if any(p not in ("greedy", "orca", "zero") for p in policies):
        from swarmctl.pipeline.train import setup_torch

        setup_torch()
    missions = args.missions or sorted(HARD.glob("*.yaml"), key=lambda p: (
        ORDER.index(p.stem) if p.stem in ORDER else len(ORDER), p.name))
    lines = []
    for path in missions:
        for spec in policies:
            x = measure(path, spec, args.episodes, args.starts, args.seed, args.safety)
            lines.append(x)
            text = json.dumps(x)
            print(text, flush=True)
            if args.out is not None:
                with args.out.open("a") as f:
                    f.write(text + "\n")
    if args.table:
        print(table(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
