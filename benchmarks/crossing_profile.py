"""How a policy's drones leave their starts: per-drone arrival and speed over the first seconds, and each pair's
closest pass, over surrogate episodes with the flight's safety monitor in the loop (docs/training.md, "The
noise-free correction").

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/crossing_profile.py MISSION --policy RUN [RUN ...]
        [--episodes 200] [--seed 1000] [--steps 12]

For each policy (a run directory, ``greedy`` or ``orca``) it evaluates ``--episodes`` jittered episodes from
``--seed`` (as ``swarmctl eval --seed``; benchmarks/shielded_training.py evaluates seed S on S + 1000) and prints
one JSON line:

    {"benchmark": "crossing_profile", "policy": RUN, "episodes": N, "time_to_formation_s": x,
     "shield_interventions_per_episode": x, "arrival_s": [per drone], "speed_m_s": [[per step, first --steps
     control periods] per drone], "closest_pass_m": {"0-1": x, ...}, "closest_pass_at_s": {"0-1": x, ...}}

``arrival_s`` is each drone's mean time to come first within the mission's final threshold of its target;
``speed_m_s`` the mean ground speed over each control period; ``closest_pass_m`` each pair's mean closest distance
and ``closest_pass_at_s`` when it happened, averaged over episodes.
"""

from __future__ import annotations

import argparse
import json
from itertools import combinations

import numpy as np

from swarmctl.mission import load_mission
from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
from swarmctl.pipeline.policy import resolve_policy


def profile(mission_path: str, policy: str, episodes: int, seed: int, steps: int) -> dict:
    m = load_mission(mission_path)
    need = f"{mission_path}: crossing_profile needs one formation with targets_m and fixed assignment"
    if m.formation.targets_m is None or m.formation.assignment != "fixed":
        raise SystemExit(need)  # before the evaluation, which is the run's cost
    res = evaluate_surrogate(m, resolve_policy(policy, m), EvalOptions(episodes=episodes, seed=seed))
    if res.rollouts.phases is not None:
        raise SystemExit(need)
    s = res.summary()
    dt = float(m.control_period_s)
    pos = np.asarray(res.rollouts.pos_m)  # (E, T, A, 2)
    targets = np.asarray(m.formation.targets_m, dtype=np.float64)[None, None]  # (1, 1, A, 2)
    dist = np.linalg.norm(pos - targets, axis=-1)  # (E, T, A)
    within = dist < float(m.final_threshold_m)
    arrival = np.where(within.any(axis=1), within.argmax(axis=1), pos.shape[1]) * dt  # (E, A)
    speed = np.linalg.norm(np.diff(pos, axis=1), axis=-1) / dt  # (E, T-1, A)
    closest, at = {}, {}
    for i, j in combinations(range(pos.shape[2]), 2):
        d = np.linalg.norm(pos[:, :, i] - pos[:, :, j], axis=-1)
        closest[f"{i}-{j}"] = round(float(d.min(axis=1).mean()), 3)
        at[f"{i}-{j}"] = round(float(d.argmin(axis=1).mean() * dt), 2)
    return {
        "benchmark": "crossing_profile", "policy": policy, "episodes": episodes,
        "time_to_formation_s": s["time_to_formation_s"],
        "shield_interventions_per_episode": s["shield_interventions_per_episode"],
        "arrival_s": [round(float(x), 2) for x in arrival.mean(axis=0)],
        "speed_m_s": [[round(float(x), 2) for x in speed[:, :steps, k].mean(axis=0)] for k in range(pos.shape[2])],
        "closest_pass_m": closest, "closest_pass_at_s": at,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission")
    ap.add_argument("--policy", nargs="+", required=True)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=12)
    args = ap.parse_args()
    for policy in args.policy:
        print(json.dumps(profile(args.mission, policy, args.episodes, args.seed, args.steps)), flush=True)


if __name__ == "__main__":
    main()
