"""Can a classical controller meet #10's surrogate target? Greedy with a braking envelope, on a grid of gains.

    .venv/bin/python benchmarks/approach_brake.py [--mission missions/triangle.yaml] [--episodes 200]

The greedy baseline (``swarmctl.sim.greedy``, P-control at ``kp_per_s`` plus repulsion), then an *approach
brake* on its command: the command's component toward the drone's target is capped at
``sqrt(2 * a * max(d - lag * v_toward, 0))`` (d: distance to the target, v_toward: the drone's velocity toward it),
the speed from which it could still stop at the target decelerating at ``a`` after ``lag`` seconds. Each row is
``swarmctl eval``'s surrogate evaluation (jittered starts, seed 0, the flight's clamp and shields, hold after the
formation) of one (kp, a, lag); ``a = null`` is greedy without the brake. One JSON line per row.

This is a probe, not a shipped controller: it gives the reference the learned policy is measured against (the
fidelity issue asks MADDPG for greedy's time to formation or better with an overshoot of at most 0.3 m on the
surrogate). See docs/training.md, "A braking envelope and a residual actor (2026-12-25)".
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from swarmctl.learn.evaluate import EpisodeMetrics, evaluate_rollouts, rollout_surrogate
from swarmctl.mission import load_mission
from swarmctl.mission.models import Mission
from swarmctl.sim.brake import approach_brake
from swarmctl.sim.greedy import GreedyParams, greedy_actions


def with_last_stage_min_episodes(mission: Mission, min_episodes: int) -> Mission:
    """The mission with its last curriculum stage's ``min_episodes`` set (the probes' longer last stage)."""
    stages = list(mission.curriculum.stages)
    stages[-1] = stages[-1].model_copy(update={"min_episodes": min_episodes})
    return Mission.model_validate({**mission.model_dump(),
                                   "curriculum": {**mission.curriculum.model_dump(),
                                                  "stages": [s.model_dump() for s in stages]}})


def metric_fields(m: EpisodeMetrics) -> dict[str, float | None]:
    """The evaluation's means, as both probes print them."""
    return {
        "success_rate": float(m.success.mean()),
        "time_to_formation_s": round(float(np.nanmean(m.time_to_formation_s)), 3),
        "overshoot_m": round(float(m.overshoot_m.mean()), 3),
        "in_formation_at_end": float(m.in_formation_at_end.mean()),
        "shield_interventions_per_episode": None if m.shield_interventions is None
        else round(float(np.mean(m.shield_interventions)), 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=Path("missions/triangle.yaml"))
    ap.add_argument("--episodes", type=int, default=200)
    args = ap.parse_args()
    mission = load_mission(args.mission)
    vmax = mission.dynamics.max_speed_m_s
    rows: list[tuple[float, float | None, float]] = [(kp, None, 0.0) for kp in (1.0, 2.0, 3.0)]
    rows += list(itertools.product((1.0, 2.0, 3.0), (1.0, 1.5, 2.0), (0.3, 0.5, 0.8)))
    for kp, accel, lag in rows:
        params = GreedyParams.from_mission(mission, kp_per_s=kp)

        def act(obs: np.ndarray, pos: np.ndarray, vel: np.ndarray, tgt: np.ndarray,
                params: GreedyParams = params, accel: float | None = accel, lag: float = lag) -> np.ndarray:
            g = greedy_actions(pos, vel, tgt, params)
            if accel is None:
                return g
            braked = approach_brake(g * vmax, pos, vel, np.broadcast_to(tgt, pos.shape), accel, lag)
            return np.clip(braked / vmax, -1.0, 1.0)

        m = evaluate_rollouts(mission, rollout_surrogate(mission, act, args.episodes, seed=0)).metrics
        print(json.dumps({
            "benchmark": "approach_brake", "kp_per_s": kp, "brake_accel_m_s2": accel, "brake_lag_s": lag,
            "episodes": args.episodes, **metric_fields(m),
        }), flush=True)


if __name__ == "__main__":
    main()
