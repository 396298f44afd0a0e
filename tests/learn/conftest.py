"""Tiny missions for fast learner tests."""

from __future__ import annotations

import pytest
import torch

from swarmctl.mission import mission_from_dict

torch.set_num_threads(1)  # as the trainer does: tiny nets, and two threads stall under load


@pytest.fixture(autouse=True)
def _flush_denormal():
    """As the trainer does, but only for these tests: flush-to-zero is process-wide CPU state, and left on it
    breaks every later test that draws floats with hypothesis (it refuses to run without subnormals)."""
    torch.set_flush_denormal(True)
    yield
    torch.set_flush_denormal(False)

TINY = {
    "name": "tiny",
    "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]}, {"start_m": [0.0, 3.0]}],
    "formation": {"targets_m": [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]},
    "curriculum": {
        "warmup_episodes": 2,
        "stages": [
            {"threshold_m": 3.0, "max_episodes": 6, "success_window": 3},
            {"threshold_m": 1.0, "max_episodes": 6, "success_window": 3},
        ],
    },
    "training": {"max_steps_per_episode": 15, "num_envs": 4, "learning_starts": 64, "buffer_size": 2000},
}


def tiny_mission(**overrides):
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in TINY.items()}
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return mission_from_dict(data, source="<tiny test mission>")


@pytest.fixture
def tiny():
    return tiny_mission()
