"""Project-wide test settings. Fixtures specific to a package live in that package's tests/ folder."""

import os
import shutil
import sys
import tempfile
from pathlib import Path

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


_STATE_DIR: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    """swarmctl's state directory (the current-swarm record, the default SITL run dir) goes to a temporary folder
    for the whole run, before any test module copies ``os.environ``: a test never reads or replaces the user's
    current swarm, nor another test run's on this shared machine."""
    path = tempfile.mkdtemp(prefix="swarmctl-state-")
    _STATE_DIR.append(path)
    os.environ["SWARMCTL_STATE_DIR"] = path


def pytest_unconfigure(config: pytest.Config) -> None:
    for path in _STATE_DIR:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(autouse=True)
def _own_state_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Each test its own swarmctl state directory (``$SWARMCTL_STATE_DIR``): no current swarm unless it records one."""
    path = tmp_path_factory.mktemp("swarmctl-state")
    monkeypatch.setenv("SWARMCTL_STATE_DIR", str(path))
    return path
