"""Sim-to-SITL: a policy and the greedy baseline on the surrogate and on a running swarm, from the same starts.

    .venv/bin/python benchmarks/sim_to_sitl.py MISSION --policy RUN_DIR [--run-dir SITL_RUN_DIR]
        [--episodes 20] [--starts jitter] [--seed 0] [--out DIR] [--surrogate-only] [--policies maddpg greedy]

For each policy (the trained one, then ``greedy``) and each backend (``surrogate``, then ``sitl``: the swarm
``swarmctl sitl-up --run-dir SITL_RUN_DIR`` started, real ArduCopter or the surrogate copter) it runs
``swarmctl.pipeline.evaluate`` -- the code behind ``swarmctl eval`` -- with the same starts (``--starts``,
``--seed``), and prints one JSON line:

    {"benchmark": "sim_to_sitl", "policy": "maddpg"|"greedy", "backend": "surrogate"|"sitl", "episodes": N,
     "success_rate": x, "time_to_formation_s": x, "overshoot_m": x, "in_formation_at_end": x,
     "shield_interventions_per_episode": x, "sim_gap_rms_m": x, ...}

``sim_gap_rms_m`` is the mean over episodes and drones of the RMS distance between the live and the surrogate
trajectory of the same episode (null on the surrogate), ``sim_gap_rms_m_stderr`` its standard error over episodes
(each episode's mean over drones), to tell two gaps apart from the spread between episodes. The SITL lines also carry the swarm's speedup, the
live evaluation's wall time, and ``min_separation_m`` and ``near_misses`` (pairs closer than
``safety.min_separation_m``). With ``--out DIR`` each line's full summary goes to ``DIR/POLICY-BACKEND.json``
and a PNG of surrogate vs SITL trajectories of the first episodes to ``DIR/POLICY-sim-vs-sitl.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

KEYS = ("success_rate", "time_to_formation_s", "overshoot_m", "in_formation_at_end",
        "shield_interventions_per_episode")


def line(policy: str, backend: str, summary: dict[str, Any], **extra: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"benchmark": "sim_to_sitl", "policy": policy, "backend": backend,
                           "episodes": summary["episodes"]}
    out.update({k: summary.get(k) for k in KEYS})
    out["sim_gap_rms_m"] = summary.get("sim_gap_rms_m")
    out["sim_gap_rms_m_stderr"] = (summary.get("sim_gap") or {}).get("traj_rms_diff_m_stderr")
    out.update(min_separation_m=summary["min_separation_m"], near_misses=summary["near_misses"],
               collisions=summary["collisions"], **extra)
    return out


def plot_gap(path: Path, mission: Any, sur: Any, live: Any, title: str, k: int = 3) -> None:
    """Surrogate (dashed) vs SITL (solid) trajectories of the first ``k`` episodes, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    k = min(k, sur.pos_m.shape[0])
    fig, axes = plt.subplots(1, k, figsize=(4.2 * k, 4.2), squeeze=False)
    targets = np.asarray(mission.targets_m)
    for e in range(k):
        ax = axes[0, e]
        for i in range(mission.n_drones):
            c = f"C{i}"
            ax.plot(sur.pos_m[e, :, i, 0], sur.pos_m[e, :, i, 1], "--", color=c, lw=1, label=None if i else "surrogate")
            ax.plot(live.pos_m[e, :, i, 0], live.pos_m[e, :, i, 1], "-", color=c, lw=1.5, label=None if i else "SITL")
            ax.add_patch(plt.Circle(tuple(targets[i]), mission.final_threshold_m, color=c, fill=False, lw=0.8))
            ax.plot(*live.starts_m[e, i], "o", color=c, ms=4)
        ax.set_aspect("equal")
        ax.set_title(f"episode {e}")
        ax.grid(alpha=0.3)
        if e == 0:
            ax.legend(loc="best", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", type=Path)
    ap.add_argument("--policy", required=True, help="the trained policy: a run directory, .pt or .npz")
    ap.add_argument("--run-dir", type=Path, default=None, help="the sitl-up run directory (default: sitl-up's)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--starts", default="jitter")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--surrogate-only", action="store_true", help="skip the SITL backend")
    ap.add_argument("--policies", nargs="+", choices=("maddpg", "greedy"), default=["maddpg", "greedy"])
    args = ap.parse_args(argv)

    from swarmctl.mission import load_mission
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_live, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy
    from swarmctl.pipeline.train import setup_torch

    setup_torch()
    m = load_mission(args.mission)
    opts = EvalOptions(episodes=args.episodes, starts=args.starts, seed=args.seed)
    eps = None
    if not args.surrogate_only:
        from swarmctl.vehicles.swarm import endpoints

        eps = endpoints(m, args.run_dir)
    for name, spec in (("maddpg", args.policy), ("greedy", "greedy")):
        if name not in args.policies:
            continue
        pol = resolve_policy(spec, m)
        sur = evaluate_surrogate(m, pol, opts)
        print(json.dumps(line(name, "surrogate", sur.summary())), flush=True)
        if args.out is not None:
            sur.write_json(args.out / f"{name}-surrogate.json")
        if eps is None:
            continue
        t0 = time.perf_counter()
        live = evaluate_live(m, pol, opts, eps)
        wall_s = round(time.perf_counter() - t0, 1)
        print(json.dumps(line(name, "sitl", live.summary(), speedup=eps.speedup, wall_s=wall_s,
                              swarm=eps.source)), flush=True)
        if args.out is not None:
            live.write_json(args.out / f"{name}-sitl.json")
            plot_gap(args.out / f"{name}-sim-vs-sitl.png", m, sur.rollouts, live.rollouts,
                     f"{m.name}: {name}, surrogate (dashed) vs SITL (solid), same starts")
    return 0


if __name__ == "__main__":
    sys.exit(main())
