"""Learner test settings, and the tiny mission as a fixture (``swarmctl_testing.missions``)."""

from __future__ import annotations

import pytest
import torch
from swarmctl_testing.missions import tiny_mission

torch.set_num_threads(1)  # as the trainer does: tiny nets, and two threads stall under load


@pytest.fixture(autouse=True)
def _flush_denormal():
    """As the trainer does, but only for these tests: flush-to-zero is process-wide CPU state, and left on it
    breaks every later test that draws floats with hypothesis (it refuses to run without subnormals)."""
    torch.set_flush_denormal(True)
    yield
    torch.set_flush_denormal(False)


@pytest.fixture
def tiny():
    return tiny_mission()
