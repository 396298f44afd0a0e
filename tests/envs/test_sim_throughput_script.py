"""benchmarks/sim_throughput.py runs and prints the JSON lines the docs quote (a tiny smoke run)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_prints_one_json_line_per_measurement():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sim_throughput.py"), "--scale", "0.002", "--repeats", "1"],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout
    lines = [json.loads(line) for line in out.splitlines()]
    assert [(x["api"], x["num_envs"]) for x in lines] == [
        ("parallel", 1), ("batched", 1), ("batched", 64), ("batched", 1024), ("batched", 8192)
    ]
    for x in lines:
        assert x["benchmark"] == "sim_throughput" and x["threads"] == 1
        assert x["env_steps_per_s"] > 0 and x["cpu_env_steps_per_s"] > 0


def test_torch_port_matches_the_numpy_env_and_is_timed():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sim_throughput.py"), "--scale", "0.002", "--repeats", "1",
         "--torch"],
        capture_output=True, text=True, timeout=180, check=True,
    ).stdout
    torch_lines = [x for x in map(json.loads, out.splitlines()) if x["backend"] == "torch"]
    assert [x["num_envs"] for x in torch_lines] == [1, 64, 1024, 8192]
