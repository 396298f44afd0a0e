"""Tiny missions for fast learner tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from swarmctl.mission import mission_from_dict

torch.set_num_threads(1)  # as the trainer does: tiny nets, and two threads stall under load


@pytest.fixture(autouse=True)
def _flush_denormal():
    """As the trainer does, but only for these tests: flush-to-zero is process-wide CPU state, and left on it
    breaks every later test that draws floats with hypothesis (it refuses to run without subnormals)."""
    torch.set_flush_denormal(True)
    yield
    torch.set_flush_denormal(False)

TINY = yaml.safe_load((Path(__file__).with_name("tiny_mission.yaml")).read_text())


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
