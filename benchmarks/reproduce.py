"""Reproduce the paper's experiments on the surrogate: the numbers in docs/results.md.

    .venv/bin/python benchmarks/reproduce.py [--seeds 0 1 2] [--only curriculum direct robustness
        generalization greedy] [--out runs/reproduce] [--direct-episodes 1500]

Every run trains in-process with ``swarmctl.pipeline.train.train_mission`` (what ``swarmctl train`` calls) on
``missions/triangle.yaml`` (or a variant of it) into ``OUT/NAME-seedS/``, then evaluates the final policy on 200
jittered-start episodes at the final threshold with ``swarmctl.pipeline.evaluate.evaluate_surrogate`` (what
``swarmctl eval`` calls): ``eval`` holds the drones once the formation is reached (as ``swarmctl fly`` does),
``eval_no_hold`` keeps the policy flying. One JSON line per run goes to ``OUT/results.jsonl``; a markdown summary
(mean +- std over seeds) is printed at the end; each run directory has its training-curve PNGs.

Experiments:
- ``curriculum``: the mission as shipped (3 m -> 2 m -> 1 m).
- ``direct``: ``--no-curriculum``, 1 m from scratch with ``--direct-episodes`` episodes (the paper: 1,500).
- ``robustness``: gamma 0.8 / 0.9 / 0.95; actor and critic learning rates halved / doubled.
- ``generalization``: 4 random target sets (seeded), same starts.
- ``greedy``: the classical baseline's eval on the same 200 starts.

The training experiments are also sweep files, run in parallel on Ray (docs/sweeps.md, docs/results.md):
``swarmctl sweep sweeps/paper_curriculum.yaml`` (curriculum, direct), ``sweeps/paper_robustness.yaml`` and
``sweeps/paper_generalization.yaml``; they train the same missions with the same seeds and score them on the same
starts (``tests/sweep/test_shipped.py``). This script stays for the second, no-hold evaluation and the greedy row.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import yaml

from swarmctl.mission import Mission, mission_from_dict
from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
from swarmctl.pipeline.policy import resolve_policy
from swarmctl.pipeline.train import TrainOptions, train_mission

ROOT = Path(__file__).resolve().parents[1]
TRIANGLE = ROOT / "missions" / "triangle.yaml"
EVAL_EPISODES = 200
EVAL_SEED = 12345


def _mission(overrides: dict | None = None) -> Mission:
    data = yaml.safe_load(TRIANGLE.read_text())
    for key, value in (overrides or {}).items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    return mission_from_dict(data, source=f"triangle + {overrides}")


def random_targets(k: int) -> list[list[float]]:
    """Target set k: 3 points in [-7, 7]^2, pairwise >= 3 m apart and >= 1 m from every start (seeded by k)."""
    rng = np.random.default_rng(1000 + k)
    starts = np.array([[0.0, 0.0], [0.0, -3.0], [0.0, 3.0]])
    while True:
        t = rng.uniform(-7.0, 7.0, size=(3, 2))
        d = np.linalg.norm(t[:, None] - t[None], axis=-1)[np.triu_indices(3, 1)]
        ds = np.linalg.norm(t[:, None] - starts[None], axis=-1)
        if d.min() >= 3.0 and ds.min() >= 1.0:
            return np.round(t, 2).tolist()


def run_one(
    name: str,
    overrides: dict | None,
    seed: int,
    out: Path,
    curriculum: bool = True,
    max_episodes: int | None = None,
) -> dict:
    m = _mission(overrides)
    run_dir = out / f"{name.replace(' ', '_').replace('#', '')}-seed{seed}"
    shutil.rmtree(run_dir, ignore_errors=True)
    res = train_mission(m, run_dir, TrainOptions(seed=seed, curriculum=curriculum, episodes=max_episodes,
                                                 eval_episodes=0))
    pol = resolve_policy(run_dir, m)
    ev = evaluate_surrogate(m, pol, EvalOptions(EVAL_EPISODES, "jitter", EVAL_SEED)).report.summary()
    ev_flying = evaluate_surrogate(
        m, pol, EvalOptions(EVAL_EPISODES, "jitter", EVAL_SEED, after_formation="policy")
    ).report.summary()
    tr = res.trainer
    return {
        "experiment": name,
        "seed": seed,
        "overrides": overrides or {},
        "curriculum": curriculum,
        "stages": [o.to_dict() for o in tr.outcomes],
        "episodes": tr.episodes,
        "updates": tr.updates,
        "train_wall_s": round(res.wall_s, 2),
        "run_dir": str(run_dir),
        "eval": ev,
        "eval_no_hold": ev_flying,
    }


def _fmt(xs: list[float], digits: int = 0) -> str:
    a = np.asarray(xs, dtype=float)
    return f"{a.mean():.{digits}f} ± {a.std():.{digits}f}" if a.size > 1 else f"{a.mean():.{digits}f}"


def summarize(rows: list[dict]) -> str:
    lines = [
        "| experiment | seeds | episodes per stage (mean ± std) | converged | train wall s | "
        "eval success @1 m | collisions | final RMS m |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["experiment"], []).append(r)
    for name, rs in groups.items():
        if name == "greedy":
            e = rs[0]["eval"]
            lines.append(
                f"| greedy baseline | - | - | - | - | {100 * e['success_rate']:.1f} % | {e['collisions']} | "
                f"{e['final_rms_error_m']:.2f} |"
            )
            continue
        n_st = len(rs[0]["stages"])
        per_stage = " / ".join(_fmt([r["stages"][j]["episodes"] for r in rs]) for j in range(n_st))
        conv = " / ".join(f"{sum(r['stages'][j]['converged'] for r in rs)}/{len(rs)}" for j in range(n_st))
        lines.append(
            f"| {name} | {','.join(str(r['seed']) for r in rs)} | {per_stage} | {conv} | "
            f"{_fmt([r['train_wall_s'] for r in rs], 1)} | {_fmt([100 * r['eval']['success_rate'] for r in rs], 1)} % | "
            f"{sum(r['eval']['collisions'] for r in rs)} | {_fmt([r['eval']['final_rms_error_m'] for r in rs], 2)} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument(
        "--only", nargs="+", default=["curriculum", "direct", "robustness", "generalization", "greedy"]
    )
    ap.add_argument("--out", type=Path, default=Path("runs/reproduce"))
    ap.add_argument("--direct-episodes", type=int, default=1500)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    out_jsonl = args.out / "results.jsonl"
    rows: list[dict] = []

    def record(row: dict) -> None:
        rows.append(row)
        with open(out_jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        st = " ".join(f"{s['episodes']}{'' if s['converged'] else '(x)'}" for s in row.get("stages", []))
        print(
            f"{row['experiment']:<22} seed {row['seed']}: stages {st:<18} "
            f"train {row.get('train_wall_s', 0):6.1f} s  eval success {100 * row['eval']['success_rate']:5.1f} %  "
            f"collisions {row['eval']['collisions']}",
            flush=True,
        )

    base = _mission().training
    plans: list[tuple[str, dict | None, dict]] = []
    if "curriculum" in args.only:
        plans.append(("curriculum", None, {}))
    if "direct" in args.only:
        plans.append(("direct", None, {"curriculum": False, "max_episodes": args.direct_episodes}))
    if "robustness" in args.only:
        for g in (0.8, 0.9, 0.95):
            plans.append((f"gamma={g}", {"training": {"gamma": g}}, {}))
        plans.append(
            ("lr x0.5", {"training": {"lr_actor": base.lr_actor / 2, "lr_critic": base.lr_critic / 2}}, {})
        )
        plans.append(
            ("lr x2", {"training": {"lr_actor": base.lr_actor * 2, "lr_critic": base.lr_critic * 2}}, {})
        )
    if "generalization" in args.only:
        for k in range(4):
            plans.append(
                (
                    f"targets #{k + 1}",
                    {"formation": {"targets_m": random_targets(k), "assignment": "fixed"}},
                    {},
                )
            )
    for name, overrides, kw in plans:
        for seed in args.seeds:
            record(run_one(name, overrides, seed, args.out, **kw))
    if "greedy" in args.only:
        m = _mission()
        ev = evaluate_surrogate(m, resolve_policy("greedy", m), EvalOptions(EVAL_EPISODES, "jitter", EVAL_SEED))
        ev = ev.report.summary()
        record({"experiment": "greedy", "seed": "-", "stages": [], "eval": ev})
    print()
    print(summarize(rows))


if __name__ == "__main__":
    main()
