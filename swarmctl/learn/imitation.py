"""Settling by demonstration: the braked P-controller's actions on a minibatch, in torch, for the actor loss.

``training.bc_weight`` (docs/training.md, "Settling by demonstration") adds a behaviour-cloning term to each
actor's loss (TD3+BC's form, Fujimoto and Gu 2021): ``bc_weight * mean_B |Q_i| * mean_B w (mu_i - e_i)^2``, where
``e_i`` is the braked P-controller's action (``swarmctl.sim.brake``, the numpy reference these functions are
tested against) from drone i's own ``[dx, dy, vx, vy]`` in its observation, and ``w`` is 1 on the samples whose
drone is within ``bc_radius_m`` of its target, else 0.

``training.bc_shield_weight`` (docs/training.md, "The shield count") adds a second demonstrator:
on the samples where the flight's monitor changed drone i's command beyond its speed clamp (a separation or
geofence shield, the deadlock breaker, avoidance) in a shielded training step, the target is the command it sent
instead, read back from the next observation's last command (``observation_last_command``), with this weight.
A policy that has learned it asks for what the shields would let through, so they no longer need to act. On
those samples it replaces the braked P-controller's target. With ``training.bc_shield_target: policy`` the
correction is instead the one the monitor would have made to the actors' own noise-free actions in that state,
worked out as the step was collected and stored in the buffer's extra columns (``POLICY_EXTRA``); and
``training.bc_shield_margin`` scales the taught command below the corrected one. ``bc_shield_target: closing``
takes the same corrections but teaches another command: the noise-free action with only its part toward the
drone's nearest neighbour cut (by the shield's factor times the margin), its part across kept, so a drone the
shield slowed learns to step aside rather than to wait.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from swarmctl.sim.observations import FEATURES_PER_DRONE

POLICY_EXTRA = 3
"""Extra buffer columns per drone for ``bc_shield_target`` ``policy`` and ``closing``: the command to teach (2,
normalized as the actions) and whether the monitor corrected the noise-free action at all (1: 1.0 or 0.0), worked
out once as the step is collected (``policy_extra``) rather than at every update that samples it."""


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
    demo_weight: float = 1.0
    """The braked P-controller's samples' weight, relative to the loss's own (``MADDPGConfig.bc_scale``): 1, or 0
    where only the shields' corrections are demonstrated (``training.bc_weight`` 0)."""
    shield_weight: float = 0.0
    """The corrected samples' weight, relative to the loss's own: ``training.bc_shield_weight`` over it (0: off)."""
    command_offset: int = -1
    """Where each agent's own last command sits in its observation: at ``command_offset + command_stride * i``
    (``swarmctl.sim.observations.own_command_column``); -1 where the observation has no commands."""
    command_stride: int = 0
    clamp_ratio: float = 1.0
    """The monitor's speed clamp over ``max_speed_m_s``: a command that only the clamp shortened is no
    correction."""
    slowed_only: bool = True
    """Demonstrate only the corrections that slowed a command along its own direction (the separation shield's
    scaling), not a stop, a turn (the deadlock breaker, the geofence's projection, avoidance)."""
    changed_tol: float = 1e-4
    """A sent command further than this from the clamped action (normalized units, per axis) was corrected."""
    shield_target: str = "sent"
    """``sent``: the command sent for the action taken (the next observation's); ``policy``: the one the monitor
    would have sent for the noise-free action (the buffer's extra columns); ``closing``: that action with only its
    part toward the nearest neighbour cut."""
    shield_margin: float = 1.0
    """The taught command over the corrected one (``training.bc_shield_margin``)."""

    @property
    def shield(self) -> bool:
        """Whether the shields' corrections are demonstrated."""
        return self.shield_weight > 0

    @property
    def noise_free(self) -> bool:
        """Whether the shields' corrections are of the noise-free actions (``policy``, ``closing``), read from the
        buffer's extra columns rather than from the next observation."""
        return self.shield and self.shield_target != "sent"

    @property
    def extra_dim_per_drone(self) -> int:
        """The buffer's extra columns per drone these params need (``POLICY_EXTRA``, or 0)."""
        return POLICY_EXTRA if self.noise_free else 0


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


def own_commands(obs: torch.Tensor, p: DemoParams) -> torch.Tensor:
    """Each agent's own last command out of its observations (normalized, as the actions).

    Shapes:
        obs: (A, B, D). Returns (A, B, 2).
    """
    a, b = obs.shape[0], obs.shape[1]
    cols = p.command_offset + torch.arange(a)[:, None] * p.command_stride + torch.arange(2)[None, :]
    return obs.gather(2, cols[:, None, :].expand(a, b, 2))


def _clamped(asked: torch.Tensor, p: DemoParams) -> torch.Tensor:
    """The actions as the monitor's speed clamp leaves them (normalized units). Shapes: (..., 2) -> (..., 2)."""
    return asked * (p.clamp_ratio / asked.norm(dim=-1, keepdim=True).clamp_min(p.clamp_ratio))


def _along(sent: torch.Tensor, clamped: torch.Tensor) -> torch.Tensor:
    """``sent``'s length along ``clamped`` over ``clamped``'s (a slow-down's factor). Shapes: (..., 2) -> (..., 1)."""
    return (sent * clamped).sum(-1, keepdim=True) / clamped.square().sum(-1, keepdim=True).clamp_min(1e-12)


def corrections(asked: torch.Tensor, sent: torch.Tensor, p: DemoParams) -> torch.Tensor:
    """Which of the ``asked`` actions the monitor changed beyond its speed clamp in sending ``sent``.

    Shapes:
        asked, sent: (A, B, 2), normalized as the actions. Returns (A, B, 1) bool.
    """
    clamped = _clamped(asked, p)
    changed = ((sent - clamped).abs() > p.changed_tol).any(dim=-1, keepdim=True)
    if p.slowed_only:  # only a slow-down along the asked direction: sent = s * clamped with 0 < s < 1
        s = _along(sent, clamped)
        along = ((sent - s * clamped).abs() <= p.changed_tol).all(dim=-1, keepdim=True)
        changed = changed & along & (s > p.changed_tol)
    return changed


def shield_corrections(actions: torch.Tensor, next_obs: torch.Tensor, p: DemoParams) -> tuple[torch.Tensor, torch.Tensor]:
    """The commands the monitor really sent, and which of them it changed beyond its speed clamp.

    Args:
        actions: each agent's stored action (clipped to [-1, 1]), agent-major.
        next_obs: the observations after the step, whose last command is what was sent.

    Shapes:
        actions: (A, B, 2); next_obs: (A, B, D). Returns the sent commands (A, B, 2) and the mask (A, B, 1) bool.
    """
    sent = own_commands(next_obs, p)
    return sent, corrections(actions, sent, p)


def away_from_nearest(pos_m: np.ndarray) -> np.ndarray:
    """Each drone's unit vector from its nearest other drone to itself (zeros where it has none).

    Shapes:
        pos_m: (E, A, 2). Returns (E, A, 2).
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    e, a = pos.shape[0], pos.shape[1]
    if a < 2:
        return np.zeros_like(pos)
    diff = pos[:, :, None, :] - pos[:, None, :, :]  # (E, A, A, 2): i minus j
    dist = np.hypot(diff[..., 0], diff[..., 1])
    dist[:, np.arange(a), np.arange(a)] = np.inf
    j = dist.argmin(axis=2)  # (E, A)
    ei, ai = np.arange(e)[:, None], np.arange(a)[None, :]
    d = dist[ei, ai, j][..., None]
    return np.asarray(diff[ei, ai, j] / np.maximum(d, 1e-9))


def noise_free_demo(asked: torch.Tensor, sent: torch.Tensor, away: torch.Tensor,
                    p: DemoParams) -> tuple[torch.Tensor, torch.Tensor]:
    """The command to teach where the monitor changed a noise-free action beyond its speed clamp, and which ones
    it changed (``corrections``).

    ``policy``: what the monitor would have sent, times ``shield_margin``. ``closing``: the clamped action with
    its part toward the nearest neighbour (along minus ``away``) scaled by the shield's factor times the margin,
    the rest kept; the factor is the sent command's length along the action over the action's (the separation
    shield's slow-down), and only an approaching part is cut.

    Shapes:
        asked, sent, away: (..., 2); asked and sent normalized as the actions, away a unit vector (or zeros).
        Returns the commands (..., 2) and the mask (..., 1) bool.
    """
    changed = corrections(asked, sent, p)
    if p.shield_target != "closing":
        return sent * p.shield_margin, changed
    clamped = _clamped(asked, p)
    factor = _along(sent, clamped).clamp(0.0, 1.0)
    toward = (clamped * away).sum(-1, keepdim=True).clamp_max(0.0)  # <= 0: the part flown at the neighbour
    return clamped - (1.0 - p.shield_margin * factor) * toward * away, changed


def policy_extra(asked: np.ndarray, sent: np.ndarray, away: np.ndarray, p: DemoParams) -> np.ndarray:
    """The buffer's extra columns for ``bc_shield_target`` ``policy`` and ``closing`` (``POLICY_EXTRA``): per drone
    ``noise_free_demo``'s command, then its mask as 1.0 or 0.0.

    Shapes:
        asked, sent, away: (E, A, 2); asked and sent normalized as the actions. Returns (E, A * POLICY_EXTRA).
    """
    with torch.no_grad():
        taught, changed = noise_free_demo(torch.from_numpy(np.asarray(asked, dtype=np.float64)),
                                          torch.from_numpy(np.asarray(sent, dtype=np.float64)),
                                          torch.from_numpy(np.asarray(away, dtype=np.float64)), p)
    e = asked.shape[0]
    return np.concatenate([taught.numpy(), changed.numpy().astype(np.float64)], axis=-1).reshape(e, -1)


def policy_corrections(extra: torch.Tensor, p: DemoParams) -> tuple[torch.Tensor, torch.Tensor]:
    """``policy_extra``'s columns on a minibatch: the commands to teach and where to teach them.

    Shapes:
        extra: (B, A * POLICY_EXTRA). Returns the commands (A, B, 2) and the mask (A, B, 1) bool.
    """
    b = extra.shape[0]
    cols = extra.reshape(b, -1, POLICY_EXTRA).transpose(0, 1)  # (A, B, 3)
    return cols[..., 0:2], cols[..., 2:3] > 0.5


def demo_targets(obs: torch.Tensor, p: DemoParams, next_obs: torch.Tensor | None = None,
                 actions: torch.Tensor | None = None,
                 extra: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The demonstrators' actions and each sample's weight (relative to the loss's own weight).

    The braked P-controller's, with weight ``demo_weight`` within ``radius_m`` of the drone's target; with
    ``shield_weight`` > 0, on the samples the monitor corrected, ``shield_margin`` times the command it sent
    instead, with weight ``shield_weight``: for the action taken (``shield_target`` ``sent``: ``next_obs`` and
    ``actions`` are then needed) or for the noise-free one (``policy``: the buffer's ``extra`` columns); or the
    noise-free action with its approach to the nearest neighbour cut (``closing``, ``policy_corrections``).

    Shapes:
        obs, next_obs: (A, B, D); actions: (A, B, 2); extra: (B, A * POLICY_EXTRA). Returns actions (A, B, 2)
        and weights (A, B, 1).
    """
    with torch.no_grad():
        own = own_features(obs, p.own_stride)
        target = braked_p_actions_t(own, p)
        w = (own[..., 0:2].norm(dim=-1, keepdim=True) < p.radius_m).to(obs.dtype) * p.demo_weight
        if not p.shield:
            return target, w
        if p.noise_free:
            if extra is None:
                raise ValueError(f"demo_targets: bc_shield_target {p.shield_target!r} needs the buffer's extra columns")
            taught, changed = policy_corrections(extra, p)
        else:
            if next_obs is None or actions is None:
                raise ValueError("demo_targets: the shields' corrections need next_obs and actions")
            sent, changed = shield_corrections(actions, next_obs, p)
            taught = sent * p.shield_margin
        return torch.where(changed, taught, target), torch.where(changed, p.shield_weight, w)
