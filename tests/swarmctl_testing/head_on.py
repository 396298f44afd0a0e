"""Issue #15's problem 1 in miniature: a 4-drone diamond whose east and west drones swap places, and a hand-made
policy file that flies every drone straight at its target (no avoidance at all).

Without the safety monitor the pair flies through each other and every episode "succeeds" (with collisions);
with it (as ``swarmctl fly`` flies) the separation shield stops the pair head-on, 1 m apart, until the time
runs out: a deadlock. Imported as ``swarmctl_testing.head_on`` by the cli and pipeline tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from swarmctl_testing.policy_files import write_npz

DIAMOND_SWAP = {
    "name": "diamond-swap",
    "drones": [{"start_m": [-4.0, 0.0]}, {"start_m": [4.0, 0.0]}, {"start_m": [0.0, 5.0]}, {"start_m": [0.0, -5.0]}],
    "formation": {"targets_m": [[4.0, 0.0], [-4.0, 0.0], [0.0, 6.0], [0.0, -6.0]], "assignment": "fixed"},
}
"""uav_0 and uav_1 trade places along the x axis; uav_2 and uav_3 move 1 m outward."""


def write_diamond_swap(directory: Path) -> Path:
    """The mission as a YAML file in ``directory``."""
    path = directory / "diamond-swap.yaml"
    path.write_text(yaml.safe_dump(DIAMOND_SWAP))
    return path


def straight_line_npz(path: Path, num_drones: int = 4, gain: float = 1.0) -> Path:
    """A one-layer numpy policy (joint observations) whose drone i commands ``tanh(-gain * (p_i - target_i))`` per
    axis: straight at its target at full speed, slowing inside the last metre or so, blind to the others."""
    a, d = num_drones, 4 * num_drones
    w0 = np.zeros((a, d, 2), np.float32)
    for i in range(a):
        w0[i, 4 * i, 0] = -gain
        w0[i, 4 * i + 1, 1] = -gain
    meta = {"format": "swarmctl-numpy-policy", "version": 1, "num_layers": 1, "observation_mode": "joint",
            "num_drones": a, "obs_dim": d, "joint_obs_dim": d, "act_dim": 2, "actor_sizes": [d, 2],
            "max_speed_m_s": 2.0, "mission_name": DIAMOND_SWAP["name"]}
    return write_npz(path, meta, {"w0": w0, "b0": np.zeros((a, 2), np.float32)})
