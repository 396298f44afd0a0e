"""Benchmark: per-step latency of the torch-free NumpyPolicy (what runs on the companion computer).

    .venv/bin/python benchmarks/policy_latency.py [--policy runs/triangle/policy.npz] [--steps 20000]

Without --policy it builds one with the paper's actor sizes ([12, 64, 32, 16, 2], 3 drones, random weights:
latency does not depend on the values). Prints one JSON line per batch size: E = 1 is one swarm's control step.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from swarmctl.fly.policy import NumpyPolicy


def _paper_policy(num_drones: int = 3) -> NumpyPolicy:
    rng = np.random.default_rng(0)
    sizes = [4 * num_drones, 64, 32, 16, 2]
    layers = [
        (
            rng.normal(scale=1 / np.sqrt(i), size=(num_drones, i, o)).astype(np.float32),
            np.zeros((num_drones, o), np.float32),
        )
        for i, o in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    meta = {
        "observation_mode": "joint",
        "num_drones": num_drones,
        "obs_dim": sizes[0],
        "max_speed_m_s": 2.0,
        "actor_sizes": sizes,
    }
    return NumpyPolicy(layers, meta)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--policy", help="a policy.npz from swarmctl export (default: paper-sized random weights)"
    )
    ap.add_argument("--drones", type=int, help="drones per swarm, for a shared (deepsets) policy that flies any "
                    "count (default: the policy's own)")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    pol = NumpyPolicy.load(args.policy) if args.policy else _paper_policy()
    shared = pol.metadata.get("network") == "deepsets"
    if args.drones is not None and not shared and args.drones != pol.num_drones:
        ap.error(f"--drones {args.drones}: this policy is one MLP per drone, for {pol.num_drones} drones")
    n = pol.num_drones if args.drones is None else args.drones
    for e in (1, 8):
        obs = np.random.default_rng(1).normal(size=(e, n, pol.obs_dim)).astype(np.float32)
        for _ in range(200):
            pol.act(obs)
        per_step = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for _ in range(args.steps):
                pol.act(obs)
            per_step.append((time.perf_counter() - t0) / args.steps * 1e6)
        print(
            json.dumps(
                {
                    "benchmark": "policy_latency",
                    "impl": "numpy",
                    "swarms": e,
                    "drones": n,
                    "actor": pol.metadata.get("actor_sizes"),
                    "network": pol.metadata.get("network", "mlp"),
                    "us_per_step": round(min(per_step), 2),
                    "us_per_step_all": [round(v, 2) for v in per_step],
                    "numpy": np.__version__,
                    "cpu": platform.processor() or platform.machine(),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
