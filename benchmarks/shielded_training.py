"""Train a mission variant over seeds with ``swarmctl train``, then score it with ``swarmctl eval`` (docs/training.md,
"Training through the shields").

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/shielded_training.py MISSION --label NAME [--set KEY=VALUE ...]
        [--seeds 0 1 2] [--eval MISSION ...] [--episodes 200] [--policy greedy] [--out runs/shield]

For each seed S it writes ``MISSION`` with every ``--set`` applied (dotted keys, YAML values:
``--set training.shielded=true --set reward.c_shield=1``) to ``OUT/NAME.yaml``, runs
``swarmctl train OUT/NAME.yaml --seed S --out OUT/NAME-sS --eval-episodes 0``, then, for the variant itself and for
every ``--eval`` mission, ``swarmctl eval EVAL --policy OUT/NAME-sS --episodes N --seed S+1000 --json ...`` (the
safety monitor in the loop, as by default; the same starts as train's own final evaluation). With ``--policy
greedy`` (or ``orca``) nothing is trained: the baseline is evaluated on the same starts. Prints one JSON line per
seed and evaluated mission:

    {"benchmark": "shielded_training", "label": NAME, "seed": S, "mission": EVAL, "stages": "440 / 47 / 164",
     "train_cpu_s": x, "train_wall_s": x, "success_rate": x, "time_to_formation_s": x, "overshoot_m": x,
     "in_formation_at_end": x, "shield_interventions_per_episode": x, "deadlocks": n, "collisions": n,
     "near_misses": n}

``stages``: for each curriculum stage, the episodes after which it converged, or ``no`` where it ran to its
``max_episodes`` (read from the run's ``final.pt``). ``train_cpu_s`` is the training process's CPU time (user +
system), the figure to compare on a shared machine; ``train_wall_s`` its wall time. ``--table`` ends with the
markdown rows of docs/training.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
SWARMCTL = [sys.executable, "-m", "swarmctl"]
KEYS = ("success_rate", "time_to_formation_s", "overshoot_m", "in_formation_at_end",
        "shield_interventions_per_episode", "deadlocks", "collisions", "near_misses")


def with_overrides(text: str, sets: list[str]) -> dict[str, Any]:
    """The mission's YAML with every ``KEY=VALUE`` applied (dotted keys; values parsed as YAML)."""
    doc = yaml.safe_load(text)
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        *parents, leaf = key.split(".")
        node = doc
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = yaml.safe_load(value)
    return doc


def children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cmd: list[str]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode not in (0, 1):  # eval exits 1 on a NO-GO verdict, which still writes its JSON
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}")


def stages(run_dir: Path) -> str:
    """Per stage: the episodes after which it converged, or ``no``."""
    import torch

    ckpt = torch.load(run_dir / "final.pt", map_location="cpu", weights_only=True)
    outcomes = ckpt["trainer"]["outcomes"] if "trainer" in ckpt else ckpt["outcomes"]
    return " / ".join(str(o["episodes_to_converge"]) if o["converged"] else "no" for o in outcomes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", type=Path)
    ap.add_argument("--label", required=True)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--eval", dest="evals", type=Path, action="append", default=[], metavar="MISSION")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--policy", choices=("greedy", "orca"), default=None)
    ap.add_argument("--out", type=Path, default=Path("runs/shield"))
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()

    out = args.out if args.out.is_absolute() else ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    variant = out / f"{args.label}.yaml"
    variant.write_text(yaml.safe_dump(with_overrides(args.mission.read_text(), args.sets), sort_keys=False))
    lines: list[dict[str, Any]] = []
    for seed in args.seeds:
        run_dir = out / f"{args.label}-s{seed}"
        row: dict[str, Any] = {"benchmark": "shielded_training", "label": args.label, "seed": seed}
        if args.policy is None:
            c0, w0 = children_cpu_s(), time.perf_counter()
            run([*SWARMCTL, "train", str(variant), "--seed", str(seed), "--out", str(run_dir),
                 "--eval-episodes", "0"])
            row.update(train_cpu_s=round(children_cpu_s() - c0, 1), train_wall_s=round(time.perf_counter() - w0, 1),
                       stages=stages(run_dir))
        policy = args.policy or str(run_dir)
        for mission in [variant, *args.evals]:
            path = out / f"{args.label}-s{seed}-{mission.stem}.json"
            run([*SWARMCTL, "eval", str(mission), "--policy", policy, "--episodes", str(args.episodes),
                 "--seed", str(seed + 1000), "--json", str(path), "--plot", str(path.with_suffix(".png"))])
            report = json.loads(path.read_text())
            line = {**row, "mission": str(mission if mission != variant else args.mission),
                    **{k: report.get(k) for k in KEYS}}
            lines.append(line)
            print(json.dumps(line), flush=True)
    if args.table:
        for ln in lines:
            def pct(x: float | None) -> str:
                return "-" if x is None else f"{100 * x:.1f} %"
            ttf = ln["time_to_formation_s"]
            print(f"| {ln['label']} | {Path(ln['mission']).stem} | {ln['seed']} | {ln.get('stages', '-')} | "
                  f"{pct(ln['success_rate'])} | {'-' if ttf is None else f'{ttf:.2f} s'} | "
                  f"{pct(ln['in_formation_at_end'])} | {ln['overshoot_m']:.2f} m | "
                  f"{ln['shield_interventions_per_episode']:.1f} | {ln['deadlocks']} | "
                  f"{ln.get('train_cpu_s', '-')} |")


if __name__ == "__main__":
    main()
