"""Project-wide test settings. Fixtures specific to a package live in that package's tests/ folder."""

import sys

import pytest
from hypothesis import HealthCheck, settings

# The machine is small and shared: no per-example deadline, so property tests never fail on timing.
settings.register_profile("swarmctl", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("swarmctl")


@pytest.fixture(autouse=True)
def _restore_flush_denormal():
    """`swarmctl train` turns on flush-to-zero (Adam's subnormals are slow); when a test runs it in-process, turn it
    off again so later tests see IEEE floats (hypothesis refuses to draw floats without subnormals)."""
    yield
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_flush_denormal(False)
