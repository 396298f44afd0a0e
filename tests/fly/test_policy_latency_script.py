"""benchmarks/policy_latency.py runs (a tiny smoke run) and prints the JSON lines docs/performance.md quotes, at
any drone count, for its paper MLP or any policy file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from swarmctl_testing.policy_files import TRIANGLE_POLICY

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "policy_latency.py"


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), "--steps", "20", "--repeats", "1", *args],
                          capture_output=True, text=True, timeout=120, check=check)


def test_times_the_paper_mlp_greedy_and_the_monitor_at_n_drones():
    lines = [json.loads(x) for x in run("--drones", "5").stdout.splitlines()]
    assert [(x["impl"], x["path"], x["swarms"]) for x in lines] == [
        ("numpy", "control_step", 1), ("numpy", "actor", 1), ("numpy", "actor", 8),
        ("greedy", "control_step", 1), ("safety_monitor", "control_step", 1), ("safety_monitor", "control_step", 1),
    ]
    assert "avoidance" not in lines[-2] and lines[-1]["avoidance"] == "orca"
    for x in lines:
        assert x["benchmark"] == "policy_latency" and x["drones"] == 5 and x["threads"] == 1
        assert x["us_per_step"] > 0 and x["cpu_us_per_step"] > 0
    assert all(x["actor"] == [20, 64, 32, 16, 2] for x in lines[:3])  # the joint 4N input at N = 5


def test_times_a_policy_file_at_its_own_drone_count():
    lines = [json.loads(x) for x in run("--policy", str(TRIANGLE_POLICY)).stdout.splitlines()]
    numpy_lines = [x for x in lines if x["impl"] == "numpy"]
    assert len(numpy_lines) == 3
    for x in numpy_lines:
        assert x["policy"] == str(TRIANGLE_POLICY) and x["drones"] == 3 and x["actor"] == [12, 64, 32, 16, 2]


def test_a_policy_for_another_drone_count_is_refused_with_the_reason():
    out = run("--policy", str(TRIANGLE_POLICY), "--drones", "4", check=False)
    assert out.returncode == 2
    assert "trained for 3 drones" in out.stderr and "Traceback" not in out.stderr
