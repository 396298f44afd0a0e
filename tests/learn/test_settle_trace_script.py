"""benchmarks/settle_trace.py prints one JSON line per drone, with the share of saturated commands docs quote."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _trace(policy: str) -> list[dict]:
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "settle_trace.py"), str(ROOT / "missions" / "triangle.yaml"),
         "--policy", policy, "--steps", "40"],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout
    return [json.loads(line) for line in out.splitlines()]


def test_greedy_arrives_and_never_saturates_after_arrival_and_zero_never_arrives():
    greedy = _trace("greedy")
    assert [x["drone"] for x in greedy] == ["uav_0", "uav_1", "uav_2"]
    assert all(x["first_arrival_step"] is not None and x["saturated_after_arrival"] == 0.0 for x in greedy)
    assert all(x["final_distance_m"] < 0.1 for x in greedy)
    zero = _trace("zero")
    assert all(x["first_arrival_step"] is None and "saturated_after_arrival" not in x for x in zero)
