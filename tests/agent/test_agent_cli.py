"""``swarmctl agent`` before it touches anything: refusals (exit 2, nothing connected), the systemd unit, the
summary's peer-age statistics, and the torch-free import set (what a Pi without torch loads)."""

from __future__ import annotations

import configparser
import os
import subprocess
import sys
from pathlib import Path

import pytest
from swarmctl_testing.agents import REPO, write_mission

from swarmctl.agent.runtime import AgentResult

AGENT = [sys.executable, "-m", "swarmctl", "agent"]
ENV = {**os.environ, "SWARMCTL_CMD_SECRET": "a-long-enough-test-secret-0123"}


def run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*AGENT, *args], capture_output=True, text=True, timeout=60, cwd=REPO,
                          env=ENV if env is None else env)


@pytest.fixture
def mission(tmp_path: Path) -> Path:
    return write_mission(tmp_path)


@pytest.mark.parametrize(("args", "env_drop", "words"), [
    (["--drone-id", "3", "--connect", "udpin://0.0.0.0:1", "--mqtt", "mqtt://127.0.0.1:1/x"], None,
     "--drone-id must be <= 2, got 3"),
    (["--drone-id", "0", "--connect", "udpin://0.0.0.0:1"], None, "needs a broker"),
    (["--drone-id", "0", "--connect", "udpin://0.0.0.0:1", "--mqtt", "mqtt://127.0.0.1:1/x"], "SWARMCTL_CMD_SECRET",
     "SWARMCTL_CMD_SECRET is not set"),
    (["--drone-id", "0", "--connect", "udpin://0.0.0.0:1", "--mqtt", "mqtt://127.0.0.1:1/x", "--speedup", "0"], None,
     "--speedup"),
])
def test_refusals_exit_2_before_connecting(mission, args, env_drop, words):
    env = {k: v for k, v in ENV.items() if k not in ("SWARMCTL_MQTT_URL", env_drop)}
    proc = run(str(mission), *args, env=env)
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr and "Traceback" not in proc.stderr


def test_print_systemd_unit_runs_this_command_line(mission):
    proc = run(str(mission), "--drone-id", "1", "--connect", "serial:///dev/ttyAMA0:921600", "--mqtt",
               "mqtt://vehicle@10.0.0.1:1883/swarmctl", "--policy", "greedy", "--print-systemd-unit")
    assert proc.returncode == 0, proc.stderr
    unit = configparser.ConfigParser(interpolation=None, strict=True)
    unit.read_string(proc.stdout)
    exec_start = unit["Service"]["ExecStart"]
    assert "--print-systemd-unit" not in exec_start
    assert str(mission.resolve()) in exec_start  # an absolute path: systemd's working directory is not ours
    for part in ("agent", "--drone-id 1", "--connect serial:///dev/ttyAMA0:921600",
                 "--mqtt mqtt://vehicle@10.0.0.1:1883/swarmctl", "--policy greedy"):
        assert part in exec_start
    assert unit["Service"]["KillSignal"] == "SIGTERM"  # SIGTERM lands the drone
    assert "uav_1" in unit["Unit"]["Description"] and "agent-test" in unit["Unit"]["Description"]
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def test_peer_age_statistics():
    r = AgentResult(control_period_s=0.3, peer_ages_s=[0.1] * 18 + [0.2, 0.5, float("nan")])
    stats = r.summary()["peer_age_s"]
    assert stats["n"] == 20 and stats["p50"] == 0.1 and stats["max"] == 0.5 and stats["control_period_s"] == 0.3
    assert 0.2 <= stats["p95"] <= 0.5
    assert AgentResult().summary()["peer_age_s"]["n"] == 0


def test_the_agent_imports_no_torch():
    """What `swarmctl agent` loads (its runtime, the numpy policy through the one policy loader, the MQTT and
    MAVSDK code) never imports torch: the Pi's install has none."""
    code = (
        "import sys\n"
        "import swarmctl.cli.app, swarmctl.cli.agent_cmd, swarmctl.agent.runtime, swarmctl.telemetry.peers\n"
        "import swarmctl.fly.runtime, swarmctl.vehicles.mavsdk_link, swarmctl.pipeline.policy\n"
        "from swarmctl.mission import load_mission\n"
        "from swarmctl.pipeline.policy import resolve_policy\n"
        f"m = load_mission({str(REPO / 'missions' / 'triangle.yaml')!r})\n"
        "resolve_policy('greedy', m), resolve_policy('orca', m).act(m.starts_m[None], 0 * m.starts_m[None])\n"
        "paper = m.model_copy(update={'observation_last_command': False})  # the fixture policy's layout\n"
        f"resolve_policy({str(REPO / 'tests' / 'fly' / 'data' / 'triangle_policy.npz')!r}, paper)\n"
        "assert 'torch' not in sys.modules, sorted(k for k in sys.modules if k.startswith('torch'))[:5]\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
