"""benchmarks/deadlock_breaker.py evaluates each policy on each mission with the breaker off (the mission's own) and
on, from the same starts, and prints the JSON lines docs/safety.md quotes (a tiny run on the diamond swap, which a
policy blind to the others deadlocks without the breaker)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from swarmctl_testing.head_on import straight_line_npz, write_diamond_swap

ROOT = Path(__file__).resolve().parents[2]


def test_off_then_on_from_the_same_starts(tmp_path):
    mission = write_diamond_swap(tmp_path)
    npz = straight_line_npz(tmp_path / "straight.npz")
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "deadlock_breaker.py"), "--episodes", "4",
                          "--missions", str(mission), "--policy", str(npz), "--out", str(tmp_path / "l.jsonl"),
                          "--table"], capture_output=True, text=True, timeout=120, check=True, cwd=ROOT).stdout
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    off, on = lines
    assert (off["breaker"], on["breaker"]) == ("off", "right_hand")
    assert off["seed"] == on["seed"] and off["episodes"] == on["episodes"] == 4
    assert off["deadlocks"] == 4 and off["success_rate"] == 0.0
    assert on["deadlocks"] == 0 and on["success_rate"] == 1.0 and on["near_misses"] == 0
    assert on["shield_interventions_per_episode"] > 0 and on["cpu_s"] >= 0
    assert [json.loads(x) for x in (tmp_path / "l.jsonl").read_text().splitlines()] == lines
    assert [r.split(" | ")[2] for r in out.splitlines() if r.startswith("| diamond-swap")] == ["off", "right_hand"]
