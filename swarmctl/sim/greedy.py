"""The classical baseline: a P-controller toward each drone's target plus artificial-potential repulsion.

The commanded velocity of drone i is

    v_i = sat(-kp * (p_i - t_i))                                        (attraction, saturated at max speed)
        + sum_{j != i, d_ij < R} max_speed * gain * w_ij * (u_ij + swirl * rot(u_ij))     (repulsion)

where the pair geometry uses positions predicted ``lookahead_s`` ahead (``q_i = p_i + lookahead_s * v_i``,
because the velocity loop lags and cannot stop at once): ``d_ij = |q_i - q_j|``, ``u_ij`` the unit vector
from q_j to q_i, ``w_ij = ((R - d_ij) / (R - s2))^2`` (1 at the collision distance), and ``rot`` a 90-degree
clockwise turn. The swirl makes both drones of a head-on pair turn the same way (each to its right), which
resolves the symmetric deadlock pure repulsion leaves in place (two drones meeting exactly head-on push
straight back and stall). Saturating the attraction first keeps the push stronger than the pull up close.
The sum is clipped to max speed and divided by it to give a normalized action in [-1, 1]^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmctl.sim.rewards import as_complex

if TYPE_CHECKING:
    from swarmctl.mission import Mission


@dataclass(frozen=True, slots=True)
class GreedyParams:
    """Gains of the greedy baseline (plain numbers; see the module docstring for the control law)."""

    max_speed_m_s: float
    """Speed at action magnitude 1 (the mission's ``dynamics.max_speed_m_s``)."""
    s2_m: float
    """Collision distance (the mission's ``reward.s2_m``); repulsion weight reaches 1 here."""
    repulse_radius_m: float
    """R: repulsion acts on (predicted) pairs closer than this, metres (default: s1 + 1 m)."""
    kp_per_s: float = 1.0
    """Attraction gain, 1/s: commanded speed = kp * distance, until max speed."""
    repulse_gain: float = 1.5
    """Repulsion speed at the collision distance, as a multiple of max speed."""
    swirl: float = 0.6
    """Sideways (clockwise) part of the repulsion, relative to its push-away part."""
    lookahead_s: float = 0.5
    """Repulsion acts on positions predicted this far ahead at the current velocity, seconds (the drones
    cannot stop at once: the velocity loop lags and is acceleration-limited)."""

    @classmethod
    def from_mission(cls, mission: Mission, **overrides: float) -> GreedyParams:
        values = {
            "max_speed_m_s": mission.dynamics.max_speed_m_s,
            "s2_m": mission.reward.s2_m,
            "repulse_radius_m": mission.reward.s1_m + 1.0,
        }
        values.update(overrides)
        return cls(**values)


def greedy_actions(
    pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray, params: GreedyParams
) -> np.ndarray:
    """Normalized greedy actions for every drone of every env.

        Shapes:
        pos_m, vel_m_s: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A, 2) in [-1, 1].
    """
    p = params
    pc = as_complex(pos_m + p.lookahead_s * vel_m_s)
    v = -p.kp_per_s * as_complex(pos_m - targets_m)
    # Saturate the attraction before adding repulsion, so that far from the target the pull cannot drown
    # the push (an unsaturated kp * distance would, and two drones would stall face to face).
    v = v * (p.max_speed_m_s / np.maximum(np.abs(v), p.max_speed_m_s))
    num_drones = pc.shape[-1]
    if num_drones > 1:
        diff = pc[:, :, None] - pc[:, None, :]  # p_i - p_j
        d = np.abs(diff)
        d[:, np.arange(num_drones), np.arange(num_drones)] = np.inf
        span = max(p.repulse_radius_m - p.s2_m, 1e-9)
        w = np.clip((p.repulse_radius_m - d) / span, 0.0, None) ** 2
        u = diff / np.maximum(d, 1e-9)
        # u + swirl * (-1j) * u: push away, plus a clockwise turn
        push = (w * u) * (1.0 - 1j * p.swirl)
        v = v + p.max_speed_m_s * p.repulse_gain * push.sum(axis=-1)
    speed = np.abs(v)
    v = v * (p.max_speed_m_s / np.maximum(speed, p.max_speed_m_s))
    out = np.empty(pos_m.shape, dtype=np.float64)
    out[..., 0] = v.real
    out[..., 1] = v.imag
    out /= p.max_speed_m_s
    np.clip(out, -1.0, 1.0, out=out)
    return out
