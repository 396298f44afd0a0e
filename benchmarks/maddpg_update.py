"""Benchmark: full 3-agent MADDPG updates per second on one thread (batch 64, the paper's networks).

Prints one JSON line per implementation: ``swarmctl`` (``swarmctl.learn.maddpg.MADDPG``: agents stacked,
hand-written gradients, fused flat Adam; as the trainer calls it), ``swarmctl+losses`` (the same, also computing
both losses every update), ``swarmctl-autograd`` (the same learner and networks on its general path,
``MADDPGConfig(fast_path=False)``: autograd and ``torch.optim.Adam``, what any other network gets) and
``reference`` (the per-agent-loop autograd version in ``benchmarks/reference_maddpg.py``). ``path`` says which
update path each line ran. Each update includes sampling the minibatch from a filled 15,000-row replay buffer.
Subnormal floats are flushed to zero, as the trainer does while it runs.

    .venv/bin/python benchmarks/maddpg_update.py [--seconds 3] [--repeats 3] [--threads 1]

The machine is shared: the best of ``--repeats`` timed runs is reported, with the spread.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_maddpg import ReferenceMADDPG  # noqa: E402

from swarmctl.learn.buffer import ReplayBuffer  # noqa: E402
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig  # noqa: E402


def _filled_buffer(cfg: MADDPGConfig, size: int, seed: int) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    a, j = cfg.num_agents, cfg.joint_obs_dim
    buf = ReplayBuffer(size, a, j, cfg.obs_dim, shares_joint_obs=True)
    buf.add(
        rng.normal(size=(size, j)),
        rng.uniform(-1, 1, (size, a, 2)),
        rng.normal(size=(size, a)),
        rng.random(size) < 0.05,
        rng.normal(size=(size, j)),
    )
    return buf


def _rate(update, buf: ReplayBuffer, gen: torch.Generator, seconds: float, batch: int) -> float:
    slot = buf.new_batch(batch)
    for _ in range(20):  # warm-up
        update(buf.sample_into(slot, gen))
    n = 0
    t0 = time.perf_counter()
    while True:
        for _ in range(25):
            update(buf.sample_into(slot, gen))
        n += 25
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n / dt


def _without_losses(learner: MADDPG):
    """``learner.update`` as the trainer calls it on most updates."""
    return lambda batch: learner.update(batch, with_losses=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="timed seconds per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--skip-reference", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    # As the trainer does while it runs: Adam's second moments go subnormal, which stalls the FPU.
    torch.set_flush_denormal(True)
    a = args.agents
    cfg = MADDPGConfig(num_agents=a, obs_dim=4 * a, joint_obs_dim=4 * a, batch_size=args.batch)
    buf = _filled_buffer(cfg, 15000, seed=0)
    # "swarmctl": the update as the trainer calls it (the losses, two extra reductions, are only computed on the
    # last update of each batched env step); "swarmctl+losses": the losses on every update too.
    autograd_cfg = dataclasses.replace(cfg, fast_path=False)
    impls = {
        "swarmctl": ("hand-written", lambda: _without_losses(MADDPG(cfg, seed=0))),
        "swarmctl+losses": ("hand-written", lambda: MADDPG(cfg, seed=0).update),
        "swarmctl-autograd": ("autograd", lambda: _without_losses(MADDPG(autograd_cfg, seed=0))),
    }
    if not args.skip_reference:
        impls["reference"] = ("per-agent autograd", lambda: ReferenceMADDPG(MADDPG(cfg, seed=0)).update)
    for name, (path, make) in impls.items():
        update = make()
        gen = torch.Generator().manual_seed(0)
        rates = [_rate(update, buf, gen, args.seconds, args.batch) for _ in range(args.repeats)]
        print(
            json.dumps(
                {
                    "benchmark": "maddpg_update",
                    "impl": name,
                    "path": path,
                    "updates_per_s": round(max(rates), 1),
                    "updates_per_s_all": [round(r, 1) for r in rates],
                    "agents": a,
                    "batch": args.batch,
                    "actor": list(MADDPG(cfg).actor.sizes),
                    "critic": list(MADDPG(cfg).critic.sizes),
                    "threads": args.threads,
                    "torch": torch.__version__,
                    "cpu": platform.processor() or platform.machine(),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
