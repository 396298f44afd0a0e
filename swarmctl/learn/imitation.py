"""Settling by demonstration: the braked P-controller's actions on a minibatch, in torch, for the actor loss.

``training.bc_weight`` (docs/training.md, "Settling by demonstration") adds a behaviour-cloning term to each
actor's loss (TD3+BC's form, Fujimoto and Gu 2021): ``bc_weight * mean_B |Q_i| * mean_B w (mu_i - e_i)^2``, where
``e_i`` is the braked P-controller's action (``swarmctl.sim.brake``, the numpy reference these functions are
tested against) from drone i's own ``[dx, dy, vx, vy]`` in its observation, and ``w`` is 1 on the samples whose
drone is within ``bc_radius_m`` of its target, else 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from swarmctl.sim.observations import FEATURES_PER_DRONE


@dataclass(frozen=True)
class DemoParams:
    """The demonstrator and where it applies (plain numbers, from the mission's ``training.bc_*``)."""

    max_speed_m_s: float
    kp_per_s: float = 1.0
    accel_m_s2: float = 2.0
    lag_s: float = 0.5
    radius_m: float = math.inf
    """Samples whose drone is at least this far from its target get no demonstration, metres."""
    own_stride: int = 0
    """Where each agent's own features sit in its observation: at ``own_stride * i`` for agent i (the ``joint``
    layout: 4), or first for every agent (0: ``local``, ``relative``, ``neighbours``)."""


def own_features(obs: torch.Tensor, own_stride: int) -> torch.Tensor:
    """Each agent's own ``[dx, dy, vx, vy]`` out of its observations.

    Shapes:
        obs: (A, B, D). Returns (A, B, 4).
    """
    if own_stride == 0:
        return obs[..., :FEATURES_PER_DRONE]
    a, b = obs.shape[0], obs.shape[1]
    cols = torch.arange(a)[:, None] * own_stride + torch.arange(FEATURES_PER_DRONE)[None, :]
    return obs.gather(2, cols[:, None, :].expand(a, b, FEATURES_PER_DRONE))


def braked_p_actions_t(own: torch.Tensor, p: DemoParams) -> torch.Tensor:
    """``swarmctl.sim.brake.braked_p_actions`` in torch (no gradient needed: it is a target).

    Shapes:
        own: (..., 4). Returns (..., 2) in [-1, 1].
    """
    d_vec = -own[..., 0:2]
    vel = own[..., 2:4]
    vmax = p.max_speed_m_s
    cmd = p.kp_per_s * d_vec
    cmd = cmd * (vmax / cmd.norm(dim=-1, keepdim=True).clamp_min(vmax))
    d = d_vec.norm(dim=-1, keepdim=True)
    u = d_vec / d.clamp_min(1e-9)
    toward = (cmd * u).sum(-1, keepdim=True)
    v_toward = (vel * u).sum(-1, keepdim=True).clamp_min(0.0)
    cap = (2.0 * p.accel_m_s2 * (d - v_toward * p.lag_s).clamp_min(0.0)).sqrt()
    cmd = cmd + (torch.minimum(toward, cap) - toward) * u
    return (cmd / vmax).clamp(-1.0, 1.0)


def demo_targets(obs: torch.Tensor, p: DemoParams) -> tuple[torch.Tensor, torch.Tensor]:
    """The demonstrator's actions and each sample's weight (1 within ``radius_m`` of the drone's target).

    Shapes:
        obs: (A, B, D). Returns actions (A, B, 2) and weights (A, B, 1).
    """
    with torch.no_grad():
        own = own_features(obs, p.own_stride)
        w = (own[..., 0:2].norm(dim=-1, keepdim=True) < p.radius_m).to(obs.dtype)
        return braked_p_actions_t(own, p), w
