"""A replay buffer full of random transitions, for the learner's tests."""

from __future__ import annotations

import numpy as np

from swarmctl.learn.buffer import ReplayBuffer
from swarmctl.learn.maddpg import MADDPGConfig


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
