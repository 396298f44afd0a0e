"""Sweep files over the tiny mission, for the sweep and CLI tests (``swarmctl_testing.sweeps``)."""

from __future__ import annotations

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "tests" / "learn" / "tiny_mission.yaml"


def write_sweep(tmp_path: Path, name: str = "tiny-sweep", **fields) -> Path:
    """A sweep file over the tiny mission (absolute path), 2 gammas x 2 seeds, a 5-episode final eval."""
    data = {"name": name, "mission": str(TINY), "run": "train",
            "parameters": {"training.gamma": {"grid": [0.8, 0.9]}}, "seeds": [0, 1],
            "train": {"eval_episodes": 5}, **fields}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p
