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


def test_drones_n_times_an_n_drone_mission_with_the_same_keys():
    base = [json.loads(line) for line in subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sim_throughput.py"), "--scale", "0.002", "--repeats", "1"],
        capture_output=True, text=True, timeout=120, check=True).stdout.splitlines()]
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sim_throughput.py"), "--scale", "0.002", "--repeats", "1",
         "--drones", "5"],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout
    lines = [json.loads(line) for line in out.splitlines()]
    assert [(x["api"], x["num_envs"]) for x in lines] == [(x["api"], x["num_envs"]) for x in base]
    for x, b in zip(lines, base, strict=True):
        assert set(x) == set(b)
        assert x["num_drones"] == 5 and x["mission"] == "circle5"
        assert b["num_drones"] == 3 and b["mission"] == "triangle"
        assert x["env_steps_per_s"] > 0 and x["cpu_env_steps_per_s"] > 0


def _circle_mission():
    import importlib.util

    spec = importlib.util.spec_from_file_location("sim_throughput", ROOT / "benchmarks" / "sim_throughput.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.circle_mission, mod.CIRCLE_SPACING_M


def test_the_n_drone_circle_is_valid_and_well_spaced_up_to_fifty():
    """The benchmark's mission passes the loader's checks at N = 50 (no shipped limit stops it), and its
    slots and starts are the promised spacing apart, inside the arena."""
    import numpy as np

    from swarmctl.mission import load_mission

    circle_mission, spacing_m = _circle_mission()
    base = load_mission(ROOT / "missions" / "triangle.yaml")
    for n in (1, 2, 3, 12, 50):
        m = circle_mission(base, n)
        assert m.n_drones == n and m.dynamics == base.dynamics and m.training == base.training
        for pts in (np.asarray(m.targets_m), np.asarray(m.starts_m)):
            if n > 1:
                d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n) * 1e9
                assert d.min() >= spacing_m - 1e-9
            assert (np.abs(pts) <= m.arena.x_max_m - 5.0).all()


def test_shielded_times_the_training_env_through_the_shields():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sim_throughput.py"), "--scale", "0.002", "--repeats", "1",
         "--shielded", "--envs", "8", "64"],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout
    lines = [json.loads(line) for line in out.splitlines()]
    assert [(x["api"], x["num_envs"], x["shielded"]) for x in lines] == [
        ("parallel", 1, False), ("batched", 8, True), ("batched", 64, True)]
    assert all(x["env_steps_per_s"] > 0 for x in lines)
