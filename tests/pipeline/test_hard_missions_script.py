"""benchmarks/hard_missions.py evaluates every policy on every hard mission from the same starts and prints the
JSON lines (and the table) docs/results.md quotes (a tiny smoke run)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run(*args: str) -> list[str]:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "hard_missions.py"), *args],
                          capture_output=True, text=True, timeout=120, check=True, cwd=ROOT).stdout.splitlines()


def test_one_line_per_mission_and_policy_from_the_same_starts():
    out = run("--episodes", "3", "--missions", "missions/hard/swap4.yaml", "missions/hard/cross8.yaml",
              "--policy", "greedy", "--policy", "orca", "--table")
    lines = [json.loads(x) for x in out if x.startswith("{")]
    assert [(x["mission"], x["policy"]) for x in lines] == [
        ("hard-swap4", "greedy"), ("hard-swap4", "orca"), ("hard-cross8", "greedy"), ("hard-cross8", "orca")]
    for x in lines:
        assert x["benchmark"] == "hard_missions" and x["episodes"] == 3 and x["safety"] is False
        assert x["seed"] == 1000 and x["starts"] == "jitter"  # the missions' eval seed, the same for both
        assert 0.0 <= x["success_rate"] <= 1.0 and x["min_separation_m"] > 0
        assert x["near_miss_rate"] == x["near_misses"] / 3
        assert x["below_min_separation_rate"] == (x["near_misses"] + x["collisions"]) / 3
        assert (x["below_min_separation_rate"] > 0) == (x["min_separation_m"] < x["min_separation_limit_m"])
    table = [x for x in out if x.startswith("| hard-")]
    assert len(table) == 4 and table[1].startswith("| hard-swap4 | orca |")


def test_table_from_an_earlier_out_file(tmp_path):
    jsonl = tmp_path / "lines.jsonl"
    run("--episodes", "2", "--missions", "missions/hard/swap4.yaml", "--policy", "zero", "--out", str(jsonl))
    x = json.loads(jsonl.read_text())
    assert x["success_rate"] == 0.0 and x["time_to_formation_s"] is None  # zero hovers at the starts
    rows = [r for r in run("--table-from", str(jsonl)) if r.startswith("| hard-")]
    assert rows == ["| hard-swap4 | zero | 0.0 % | 0.0 % | 0.0 % | 0.0 % | "
                    f"{x['min_separation_m']:.3f} m | - | - |"]


def test_default_runs_every_hard_mission_in_order():
    out = run("--episodes", "1", "--policy", "zero")
    names = [json.loads(x)["mission"] for x in out]
    assert names[:6] == ["hard-swap4", "hard-swap6", "hard-swap8", "hard-swap12", "hard-cross8", "hard-shuffle12"]
    assert len(names) == len(list((ROOT / "missions" / "hard").glob("*.yaml")))
