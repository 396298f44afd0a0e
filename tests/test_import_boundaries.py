"""Dependency direction (docs/architecture.md): the sim, the learner and the mission code never import the
vehicle or broker libraries, and `swarmctl --help` does not pay for torch."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

FORBIDDEN = ("mavsdk", "pymavlink", "aiomqtt", "paho")
PURE_MODULES = [
    "swarmctl.mission",
    "swarmctl.sim.dynamics",
    "swarmctl.sim.observations",
    "swarmctl.sim.rewards",
    "swarmctl.sim.greedy",
    "swarmctl.envs.formation",
    "swarmctl.learn.maddpg",
    "swarmctl.learn.trainer",
    "swarmctl.safety.rules",
    "swarmctl.safety.watchdog",
    "swarmctl.fly.policy",
    "swarmctl.sim.identify",
]


def test_numpy_policy_runs_without_torch() -> None:
    """The flight policy is what runs on a Raspberry Pi: it must not need torch."""
    loaded = loaded_after_import("swarmctl.fly.policy")
    assert "torch" not in loaded


def loaded_after_import(module: str) -> set[str]:
    code = f"import json, sys; import {module}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return {name.split(".")[0] for name in json.loads(out.stdout)}


@pytest.mark.parametrize("module", PURE_MODULES)
def test_pure_modules_do_not_import_vehicle_or_broker_libraries(module: str) -> None:
    bad = loaded_after_import(module) & set(FORBIDDEN)
    assert not bad, f"{module} pulls in {sorted(bad)}"


def test_cli_app_import_is_light() -> None:
    loaded = loaded_after_import("swarmctl.cli.app")
    heavy = loaded & {"torch", "mavsdk", "pymavlink", "aiomqtt", "matplotlib"}
    assert not heavy, f"`swarmctl --help` imports {sorted(heavy)}; import them inside the commands"


def test_the_live_world_imports_no_flight_code() -> None:
    """The live World runs the safety rules and the watchdog (swarmctl.safety), never the flight runtime."""
    code = ("import json, sys; import swarmctl.vehicles.live; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('swarmctl.fly'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(out.stdout) == []
