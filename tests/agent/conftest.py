"""Fixtures for the onboard-agent tests: a real mosquitto (the telemetry tests' broker fixture, loaded from
tests/telemetry/conftest.py), a surrogate-copter fleet (the flight tests' helpers), and ``agents``: one
``swarmctl agent`` subprocess per drone (``swarmctl_testing.agents.Agents``), stopped by PID and checked gone."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from swarmctl_testing import flying
from swarmctl_testing.agents import REPO, SPEEDUP, Agents, write_mission


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


_telemetry = _load("_agent_telemetry_conftest", REPO / "tests" / "telemetry" / "conftest.py")
mosquitto_binaries = _telemetry.mosquitto_binaries
broker = _telemetry.broker
Broker = _telemetry.Broker


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    return write_mission(tmp_path)


@pytest.fixture
async def fleet(tmp_path: Path, mission_path: Path):
    f = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl", SPEEDUP)
    try:
        yield f
    finally:
        await flying.close_fleet_checked(f)


@pytest.fixture
def agents(tmp_path: Path, mission_path: Path):
    a = Agents(mission_path, tmp_path / "agents")
    a.workdir.mkdir()
    try:
        yield a
    finally:
        a.stop_all()
