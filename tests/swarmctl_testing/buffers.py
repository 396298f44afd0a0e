"""A replay buffer full of random transitions, for the learner's tests."""

from __future__ import annotations

import numpy as np

from swarmctl.learn.buffer import ReplayBuffer
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig


def filled_buffer(cfg: MADDPGConfig, n: int = 400, seed: int = 0, term_rate: float = 0.2) -> ReplayBuffer:
    """``n`` random transitions in ``cfg``'s layout (standard-normal observations and rewards, uniform actions,
    a share ``term_rate`` terminated)."""
    rng = np.random.default_rng(seed)
    a, j = cfg.num_agents, cfg.joint_obs_dim
    shares = cfg.obs_dim == j
    buf = ReplayBuffer(n, a, j, cfg.obs_dim, shares_joint_obs=shares)
    obs = None if shares else rng.normal(size=(n, a, cfg.obs_dim))
    nobs = None if shares else rng.normal(size=(n, a, cfg.obs_dim))
    buf.add(
        rng.normal(size=(n, j)),
        rng.uniform(-1, 1, (n, a, 2)),
        rng.normal(size=(n, a)),
        rng.random(n) < term_rate,
        rng.normal(size=(n, j)),
        obs,
        nobs,
    )
    return buf


def both_paths_after(cfg: MADDPGConfig, steps: int, seed: int = 5, buf_seed: int = 3, gen_seed: int = 4
                     ) -> tuple[MADDPG, MADDPG, list[tuple[object, object]]]:
    """A hand-written-path learner and an autograd one (same seed), after ``steps`` updates on the same minibatches
    of a ``filled_buffer``; with each step's pair of ``update`` results (fast, autograd)."""
    import dataclasses

    import torch

    fast = MADDPG(cfg, seed=seed)
    auto = MADDPG(dataclasses.replace(cfg, fast_path=False), seed=seed)
    buf = filled_buffer(cfg, seed=buf_seed)
    gen = torch.Generator().manual_seed(gen_seed)
    slot = buf.new_batch(cfg.batch_size)
    results = []
    for _ in range(steps):
        buf.sample_into(slot, gen)
        results.append((fast.update(slot), auto.update(slot)))
    return fast, auto, results


def trained_on_random(cfg: MADDPGConfig, updates: int, seed: int = 7) -> tuple[MADDPG, object]:
    """A learner after ``updates`` updates on random minibatches of a ``filled_buffer`` (its seed too), and a
    minibatch slot holding that buffer's first 64 rows (to measure the actors on)."""
    import torch

    m = MADDPG(cfg, seed=seed)
    buf = filled_buffer(cfg, seed=seed)
    slot = buf.new_batch(64)
    gen = torch.Generator().manual_seed(seed + 1)
    for _ in range(updates):
        m.update(buf.sample_into(slot, gen))
    buf.gather_into(slot, torch.arange(64))
    return m, slot
