"""Probe (not a shipped feature): MADDPG trained as a residual over a classical controller, with a braking envelope.

    .venv/bin/python benchmarks/residual_probe.py [--base p|greedy|zero] [--scale 0.5] [--kp 2] [--brake-accel 1.5]
        [--brake-lag 0.5] [--full-speed-brake] [--residual-penalty C] [--stage3-min-episodes 400] [--seed 0] [--trace] [--out runs/residual_probe]

Each drone's command is ``base + scale * max_speed * actor``, clipped to max speed, then braked:
``benchmarks/approach_brake.py``'s cap on the component toward the target (or, with ``--full-speed-brake``, on
the whole speed, with a 0.3 m/s floor). ``--base p`` is P-control toward the drone's own target at ``--kp``
(saturated), ``--base greedy`` the greedy baseline at that gain (its repulsion included), ``--base zero`` no base
(with ``--scale 1``: the plain actor behind the brake). The mapping is applied
inside the training environment (``FormationEnv.step`` is wrapped: the actor's output is the "action" the
critic sees) and around the trained actor in the evaluation, so the policy trains and is scored with it.
The triangle as shipped, stage 3 with ``min_episodes`` (the base succeeds at once, so the curriculum would
otherwise promote before the actor learns). One JSON line: the training wall time and the surrogate
evaluation (200 jittered episodes, seed 0, the flight's shields, hold after the formation).

docs/training.md, "A braking envelope and a residual actor (2026-12-25)", has what it measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import swarmctl.envs.formation as formation
from swarmctl.learn.evaluate import evaluate_rollouts, rollout_surrogate
from swarmctl.mission import load_mission
from swarmctl.pipeline.policy import resolve_policy
from swarmctl.pipeline.train import TrainOptions, train_mission
from swarmctl.sim.brake import approach_brake
from swarmctl.sim.greedy import GreedyParams, greedy_actions

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from approach_brake import metric_fields, with_last_stage_min_episodes  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", choices=("p", "greedy", "zero"), default="p")
    ap.add_argument("--scale", type=float, default=0.5, help="the residual's authority, a fraction of max speed")
    ap.add_argument("--kp", type=float, default=2.0, help="the base's gain, 1/s")
    ap.add_argument("--brake-accel", type=float, default=1.5, help="m/s^2; 0: no brake")
    ap.add_argument("--brake-lag", type=float, default=0.5, help="s")
    ap.add_argument("--full-speed-brake", action="store_true")
    ap.add_argument("--speed-per-m", type=float, default=0.0,
                    help="K > 0: cap each command's speed at K times the drone's distance to its target (m/s per m)")
    ap.add_argument("--residual-penalty", type=float, default=0.0,
                    help="C: each drone's reward loses C * |actor output|^2 every step (the residual's size)")
    ap.add_argument("--stage3-min-episodes", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trace", action="store_true",
                    help="also print the first evaluation episode's positions every 3rd step (one JSON line each)")
    ap.add_argument("--out", type=Path, default=Path("runs/residual_probe"))
    args = ap.parse_args()

    mission = load_mission(ROOT / "missions" / "triangle.yaml")
    mission = with_last_stage_min_episodes(mission, args.stage3_min_episodes)
    vmax = mission.dynamics.max_speed_m_s
    gp = GreedyParams.from_mission(mission, kp_per_s=args.kp)

    def mapped(raw: np.ndarray, pos: np.ndarray, vel: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        tgt = np.broadcast_to(tgt, pos.shape)
        d_vec = tgt - pos
        d = np.linalg.norm(d_vec, axis=-1, keepdims=True)
        if args.base == "greedy":
            base = greedy_actions(pos, vel, tgt, gp) * vmax
        elif args.base == "zero":
            base = np.zeros_like(d_vec)
        else:
            base = args.kp * d_vec
            base = base * (vmax / np.maximum(np.linalg.norm(base, axis=-1, keepdims=True), vmax))
        cmd = base + args.scale * vmax * np.clip(raw, -1.0, 1.0)
        cmd = cmd * (vmax / np.maximum(np.linalg.norm(cmd, axis=-1, keepdims=True), vmax))
        if args.speed_per_m > 0:
            speed = np.linalg.norm(cmd, axis=-1, keepdims=True)
            cmd = cmd * np.minimum(1.0, args.speed_per_m * d / np.maximum(speed, 1e-9))
        if args.brake_accel > 0 and args.full_speed_brake:
            v = np.linalg.norm(vel, axis=-1, keepdims=True)
            cap = np.sqrt(2 * args.brake_accel * np.maximum(d - v * args.brake_lag, 0.0))
            speed = np.linalg.norm(cmd, axis=-1, keepdims=True)
            cmd = cmd * np.minimum(1.0, np.maximum(cap, 0.3) / np.maximum(speed, 1e-9))
        elif args.brake_accel > 0:
            cmd = approach_brake(cmd, pos, vel, tgt, args.brake_accel, args.brake_lag)
        return np.clip(cmd / vmax, -1.0, 1.0)

    step = formation.FormationEnv.step

    def residual_step(self: formation.FormationEnv, actions: np.ndarray) -> tuple:
        w = self.world
        out = step(self, mapped(actions, w.pos_m, w.vel_m_s, self.targets_m))
        if args.residual_penalty > 0:
            raw = np.clip(actions, -1.0, 1.0)
            out = (out[0], out[1] - args.residual_penalty * (raw**2).sum(-1), *out[2:])
        return out

    formation.FormationEnv.step = residual_step  # type: ignore[method-assign]
    t0 = time.perf_counter()
    train_mission(mission, args.out, TrainOptions(seed=args.seed))
    train_s = time.perf_counter() - t0
    formation.FormationEnv.step = step  # type: ignore[method-assign]
    policy = resolve_policy(str(args.out), mission)

    def act(obs: np.ndarray, pos: np.ndarray, vel: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        return mapped(policy.controller(obs, pos, vel, tgt), pos, vel, tgt)

    rollouts = rollout_surrogate(mission, act, 200, seed=0)
    m = evaluate_rollouts(mission, rollouts).metrics
    print(json.dumps({
        "benchmark": "residual_probe", "base": args.base, "scale": args.scale, "kp_per_s": args.kp,
        "brake_accel_m_s2": args.brake_accel, "brake_lag_s": args.brake_lag, "full_speed_brake": args.full_speed_brake,
        "speed_per_m": args.speed_per_m,
        "residual_penalty": args.residual_penalty,
        "seed": args.seed, "train_s": round(train_s, 1), **metric_fields(m),
    }), flush=True)
    if args.trace:
        for t in range(0, rollouts.pos_m.shape[1], 3):
            print(json.dumps({"episode": 0, "step": t, "t_s": round(t * mission.control_period_s, 2),
                              "pos_m": np.round(rollouts.pos_m[0, t], 2).tolist()}))


if __name__ == "__main__":
    main()
