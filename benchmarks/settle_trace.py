"""How a policy settles: one fixed-start surrogate episode flown with no hold after the formation, per drone.

    .venv/bin/python benchmarks/settle_trace.py MISSION --policy RUN_DIR [--steps 60] [--seed 0]

For each drone it prints one JSON line: the step of its first arrival within the final threshold, then, from that
step to the end, the range of its error along its approach direction (start -> target; positive = past the
target) and the range of its speed, and ``saturated_after_arrival``: the fraction of those control periods in
which the policy commanded (nearly) full speed on some axis (``SATURATED``; a bang-bang policy is near 1). A
policy that settles ends near 0 m and 0 m/s; one in a limit cycle keeps swinging. The episode runs through the flight's speed clamp and shields, as ``swarmctl eval`` does.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from swarmctl.learn.evaluate import rollout_surrogate
from swarmctl.mission import load_mission
from swarmctl.pipeline.policy import resolve_policy

SATURATED = 0.95
"""A command axis at or above this fraction of ``dynamics.max_speed_m_s`` counts as saturated."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", type=Path)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    m = load_mission(args.mission)
    pol = resolve_policy(args.policy, m)
    sent: list[np.ndarray] = []  # the actor's normalized commands, one (A, 2) per control period

    def recorded(obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
        act = np.asarray(pol.controller(obs, pos_m, vel_m_s, targets_m))
        sent.append(np.clip(act[0], -1.0, 1.0))
        return act

    r = rollout_surrogate(m, recorded, 1, starts="fixed", seed=args.seed, hold_after_formation=False,
                          steps=args.steps)
    cmd = np.stack(sent)  # (T, A, 2)
    saturated = (np.abs(cmd) >= SATURATED).any(axis=-1)  # (T, A): some axis at (nearly) full speed
    tg = np.asarray(m.targets_m)
    pos, start = r.pos_m[0], r.starts_m[0]  # (T + 1, A, 2), (A, 2)
    u = (tg - start) / np.linalg.norm(tg - start, axis=-1, keepdims=True)
    along = ((pos - tg) * u).sum(-1)  # (T + 1, A)
    dist = np.linalg.norm(pos - tg, axis=-1)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) / m.control_period_s  # (T, A)
    for a, name in enumerate(m.agent_names):
        arrived = np.flatnonzero(dist[:, a] < m.final_threshold_m)
        out: dict[str, object] = {"benchmark": "settle_trace", "policy": pol.label, "drone": name,
                                  "control_period_s": m.control_period_s}
        if arrived.size:
            k = int(arrived[0])
            out.update(first_arrival_step=k, after_s=round((args.steps - k) * m.control_period_s, 1),
                       along_min_m=round(float(along[k:, a].min()), 2), along_max_m=round(float(along[k:, a].max()), 2),
                       speed_min_m_s=round(float(speed[k:, a].min()), 2),
                       speed_max_m_s=round(float(speed[k:, a].max()), 2),
                       final_distance_m=round(float(dist[-1, a]), 2),
                       saturated_after_arrival=round(float(saturated[k:, a].mean()), 2) if k < len(cmd) else None)
        else:
            out["first_arrival_step"] = None
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
