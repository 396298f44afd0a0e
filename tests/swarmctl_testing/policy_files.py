"""Hostile policy files for the loader, eval, export and fly tests: written the way a damaged or hand-edited file
would be (raw ``np.savez`` / ``torch.save``), never through the classes that validate them.

Imported as ``swarmctl_testing.policy_files`` by the fly, pipeline, learn and cli tests.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
TRIANGLE_POLICY = REPO / "tests" / "fly" / "data" / "triangle_policy.npz"
"""The fixed first-wave policy for missions/triangle.yaml: 3 drones, joint observations, layers 12-64-32-16-2."""


def read_npz(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(metadata, arrays) of a policy file, as stored."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["metadata"])), {k: z[k] for k in z.files if k != "metadata"}


def write_npz(path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> Path:
    """A policy file with exactly these arrays and metadata (the format's keys; no checks)."""
    with open(path, "wb") as f:
        np.savez(f, metadata=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    return path


def wrong_inner_shape_npz(path: Path) -> Path:
    """The triangle policy with its second layer's weight ``w1`` one of the wrong size: (3, 48, 32) where ``w0``
    gives 64. The input (``w0``: 12) and the output (``w3``: 2 actions) are right."""
    meta, arrays = read_npz(TRIANGLE_POLICY)
    arrays["w1"] = np.zeros((3, 48, 32), np.float32)
    return write_npz(path, meta, arrays)


def all_nan_npz(path: Path) -> Path:
    """The triangle policy with every weight and bias NaN."""
    meta, arrays = read_npz(TRIANGLE_POLICY)
    return write_npz(path, meta, {k: np.full_like(v, np.nan) for k, v in arrays.items()})


def all_nan_checkpoint(mission: Any, path: Path) -> Path:
    """A checkpoint for ``mission`` (torch) whose every learner tensor (actors, critics, targets, Adam moments) is
    NaN, as a diverged run would leave it; written with ``torch.save``, so nothing checks it on the way."""
    import torch

    from swarmctl.learn.checkpoint import build_checkpoint, layout_of
    from swarmctl.learn.maddpg import MADDPG, MADDPGConfig

    lay = layout_of(mission)
    learner = MADDPG(MADDPGConfig.from_mission(mission, lay["obs_dim"], lay["joint_obs_dim"]), seed=0)

    def nan(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: nan(v) for k, v in value.items()}
        if not value.is_floating_point():  # the target smoothing generator's state: bytes, not weights
            return value
        return torch.full_like(value, float("nan"))

    assert learner.actor is not None and learner.critic is not None
    ckpt = build_checkpoint(mission, nan(learner.state_dict()), learner.actor.sizes, learner.critic.sizes,
                            stage_index=2, threshold_m=1.0, num_stages=3, finished=True)
    torch.save(ckpt, path)
    return path


def overflowing_npz(path: Path, num_drones: int = 3, scale: float = 3.0e38) -> Path:
    """A finite-weight policy for ``num_drones`` drones (joint observations) that steers every drone at its target
    and gives finite actions at rest, but NaN actions once a drone flies faster than about 3.4e38 / ``scale``
    m/s (1.1 m/s by default): its hidden layer multiplies the drone's velocity by ``scale`` in two identical
    units that the output subtracts, which is 0 while finite and inf - inf = NaN once float32 overflows. What a
    diverged training can leave: every weight finite, the file loads, the actions blow up in flight."""
    a, d, hidden = num_drones, 4 * num_drones, 12
    w0 = np.zeros((a, d, hidden), np.float32)
    w1 = np.zeros((a, hidden, 2), np.float32)
    for i in range(a):
        dx, dy, vx, vy = 4 * i, 4 * i + 1, 4 * i + 2, 4 * i + 3
        # steering: action x = relu(-dx) - relu(dx) (dx = x - target), the same for y
        w0[i, dx, 0], w0[i, dx, 1], w0[i, dy, 2], w0[i, dy, 3] = -1.0, 1.0, -1.0, 1.0
        w1[i, 0, 0], w1[i, 1, 0], w1[i, 2, 1], w1[i, 3, 1] = 1.0, -1.0, 1.0, -1.0
        # the overflow: units 4..11 are relu(+-scale * v) in identical pairs, added and subtracted
        for k, (src, sign) in enumerate(((vx, 1.0), (vx, -1.0), (vy, 1.0), (vy, -1.0))):
            for u in (4 + 2 * k, 5 + 2 * k):
                w0[i, src, u] = sign * scale
            w1[i, 4 + 2 * k, k // 2], w1[i, 5 + 2 * k, k // 2] = 1.0, -1.0
    meta = {"format": "swarmctl-numpy-policy", "version": 1, "num_layers": 2, "observation_mode": "joint",
            "num_drones": a, "obs_dim": d, "joint_obs_dim": d, "act_dim": 2, "actor_sizes": [d, hidden, 2],
            "max_speed_m_s": 2.0, "mission_name": "triangle"}
    arrays = {"w0": w0, "b0": np.zeros((a, hidden), np.float32), "w1": w1, "b1": np.zeros((a, 2), np.float32)}
    return write_npz(path, meta, arrays)
