"""A shared deep-sets policy made by hand, for flight tests that need one that forms (a trained one takes minutes).

Imported as ``swarmctl_testing.shared_policy`` by the fly tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarmctl.fly.policy import DeepSetsPolicy
from swarmctl.mission import Mission
from swarmctl.sim.observations import joint_obs_dim, neighbour_columns, obs_dim


def straight_to_target_policy(mission: Mission, kp_1_m: float = 0.6, kd_s: float = 0.6) -> DeepSetsPolicy:
    """A ``DeepSetsPolicy`` for ``mission``'s ``neighbours`` layout whose every drone flies straight at its own
    target: ``tanh(-kp * (p - target) - kd * v)``. Its slot encoder is all zeros, so it ignores the others (only
    the safety monitor keeps them apart); any drone count flies, as with a trained shared actor.

    Shapes:
        act(obs (E, A, obs_dim)) -> (E, A, 2).
    """
    k, last = int(mission.observation_neighbours), bool(mission.observation_last_command)
    own, slots = neighbour_columns(k, last)
    phi = [(np.zeros((slots.shape[1] - 1, 4)), np.zeros(4))]
    w = np.zeros((own.shape[0] + 2 * 4, 2))
    w[0, 0] = w[1, 1] = -kp_1_m  # own [dx, dy, vx, vy]: dx = x - x_target
    w[2, 0] = w[3, 1] = -kd_s
    a = mission.n_drones
    meta = {"observation_mode": "neighbours", "observation_neighbours": k, "observation_last_command": last,
            "network": "deepsets", "num_drones": a, "obs_dim": obs_dim("neighbours", a, last, k),
            "joint_obs_dim": joint_obs_dim(a, last, "neighbours", k), "act_dim": 2,
            "max_speed_m_s": float(mission.dynamics.max_speed_m_s), "mission_name": mission.name,
            "mission_fingerprint": mission.fingerprint()}
    return DeepSetsPolicy(phi, [(w, np.zeros(2))], meta, "straight-to-target")


def straight_to_target_npz(mission: Mission, path: Path) -> Path:
    """``straight_to_target_policy(mission)`` written as a policy file (what ``fly --policy`` reads)."""
    return straight_to_target_policy(mission).save(path)
