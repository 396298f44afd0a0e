"""Probe (not a shipped feature): the generalist's actions as ORCA's preferred velocities, trained and scored that way.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/orca_filter_probe.py [--mission missions/generalist.yaml]
        [--seed 0] [--set PATH=VALUE ...] [--policy RUN] [--no-filter] [--episodes 200] [--out runs/orca_filter]

Each drone's command is what ORCA (``swarmctl.sim.orca``, the ``--policy orca`` baseline's reciprocal velocity
obstacles, with that baseline's radius, horizon and look-ahead) picks closest to the actor's command: the
actor's output, times the mission's max speed, replaces ORCA's own goal-seeking preferred velocity. The filter
sees every drone's position and velocity (RVO2's default neighbourhood: all drones), which a drone knows from
the swarm's shared telemetry. It is applied inside the training environment (``FormationEnv.step`` is wrapped,
so the critic sees the actor's output as the action) and around the actor in every evaluation, before the
flight's clamp, deadlock breaker and shields, which stay in the loop as in ``swarmctl eval``.

Without ``--policy`` it trains ``--mission`` (a task family; ``--set training.shielded=true`` etc. edit it) with
the filter, then scores the run. With ``--policy RUN`` it scores that run (``--no-filter``: the plain actor,
the same code path as the filtered one). Scoring: each mission of ``missions/hard/`` (deadlock breaker on, as
``benchmarks/deadlock_breaker.py``'s ``right_hand`` rows) and of ``missions/generalist_eval/`` (as shipped),
``--episodes`` jittered episodes at seed 1000. One JSON line per mission.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import swarmctl.envs.formation as formation
from swarmctl.learn.evaluate import evaluate_rollouts, rollout_surrogate
from swarmctl.mission import load_mission
from swarmctl.pipeline.policy import resolve_policy
from swarmctl.pipeline.train import TrainOptions, train_mission
from swarmctl.sim.orca import OrcaParams, orca_lines, solve_velocities

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from hard_missions import _in_policy_layout  # noqa: E402


def orca_filter(raw: np.ndarray, pos: np.ndarray, vel: np.ndarray, params: OrcaParams) -> np.ndarray:
    """ORCA's velocity nearest the actor's (normalized) command, normalized again.

    Shapes:
        raw, pos, vel: (E, A, 2). Returns (E, A, 2) in [-1, 1].
    """
    pref = np.clip(raw, -1.0, 1.0) * params.action_scale_m_s
    speed = np.linalg.norm(pref, axis=-1, keepdims=True)
    pref = pref * (params.max_speed_m_s / np.maximum(speed, params.max_speed_m_s))
    ahead = pos + params.lookahead_s * vel if params.lookahead_s else pos
    point, direction, active = orca_lines(ahead, vel, params)
    v, _ = solve_velocities(point, direction, active, pref, params.max_speed_m_s)
    out: np.ndarray = np.clip(v / params.action_scale_m_s, -1.0, 1.0)
    return out


def _with(mission: Any, sets: list[str]) -> Any:
    data = mission.model_dump()
    for item in sets:
        path, _, value = item.partition("=")
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = yaml.safe_load(value)
    return type(mission).model_validate(data)


def score(mission_path: Path, run: Path, filtered: bool, episodes: int, breaker: bool) -> dict[str, Any]:
    m = _in_policy_layout(load_mission(mission_path), str(run))
    if breaker:
        m = m.model_copy(update={"safety": m.safety.model_copy(update={"deadlock_breaker": "right_hand"})})
    policy = resolve_policy(str(run), m)
    params = OrcaParams.from_mission(m)

    def act(obs: np.ndarray, pos: np.ndarray, vel: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        raw = policy.controller(obs, pos, vel, tgt)
        return orca_filter(raw, pos, vel, params) if filtered else raw

    t0 = time.perf_counter()
    r = evaluate_rollouts(m, rollout_surrogate(m, act, episodes, seed=1000))
    x = r.metrics
    ok = x.success
    return {
        "benchmark": "orca_filter_probe", "mission": m.name, "policy": str(run), "filter": filtered,
        "episodes": episodes, "success_rate": float(ok.mean()),
        "near_miss_episodes": int(x.near_miss.sum()), "collisions": int(x.collision.sum()),
        "deadlocks": None if x.deadlock is None else int(x.deadlock.sum()),
        "min_separation_m": round(float(x.min_separation_m.min()), 3),
        "time_to_formation_s": round(float(np.nanmean(x.time_to_formation_s[ok])), 2) if ok.any() else None,
        "shield_interventions_per_episode": None if x.shield_interventions is None
        else round(float(np.mean(x.shield_interventions)), 1),
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--mission", type=Path, default=ROOT / "missions" / "generalist.yaml")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="PATH=VALUE, a mission edit (YAML value)")
    ap.add_argument("--policy", type=Path, default=None, help="score this run instead of training one")
    ap.add_argument("--no-filter", action="store_true", help="score the plain actor (with --policy)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("runs/orca_filter"))
    args = ap.parse_args()
    filtered = not args.no_filter
    run = args.policy
    if run is None:
        mission = _with(load_mission(args.mission), args.set)
        params = OrcaParams.from_mission(mission)
        step = formation.FormationEnv.step

        def filtered_step(self: formation.FormationEnv, actions: np.ndarray) -> tuple:
            w = self.world
            return step(self, orca_filter(actions, w.pos_m, w.vel_m_s, params))

        formation.FormationEnv.step = filtered_step  # type: ignore[method-assign]
        t0, c0 = time.perf_counter(), time.process_time()
        train_mission(mission, args.out, TrainOptions(seed=args.seed, eval_episodes=0))
        formation.FormationEnv.step = step  # type: ignore[method-assign]
        print(json.dumps({"benchmark": "orca_filter_probe", "trained": str(args.out), "seed": args.seed,
                          "set": args.set, "train_wall_s": round(time.perf_counter() - t0, 1),
                          "train_cpu_s": round(time.process_time() - c0, 1)}), flush=True)
        run = args.out
    for path in sorted((ROOT / "missions" / "hard").glob("*.yaml")):
        print(json.dumps(score(path, run, filtered, args.episodes, breaker=True)), flush=True)
    for path in sorted((ROOT / "missions" / "generalist_eval").glob("*.yaml")):
        if path.stem == "sequence3":
            continue
        print(json.dumps(score(path, run, filtered, args.episodes, breaker=False)), flush=True)


if __name__ == "__main__":
    main()
