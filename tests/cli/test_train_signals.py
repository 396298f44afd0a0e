"""A real SIGINT or SIGTERM to `swarmctl train`, then `--resume`: the same run as one never interrupted.

Slow (a subprocess that imports torch, trains, and a reference run): `pytest -m slow tests/cli/test_train_signals.py`.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

from swarmctl.cli.app import app

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()
TINY = yaml.safe_load((ROOT / "tests" / "learn" / "tiny_mission.yaml").read_text())
# Stages that never converge (radius 1-2 cm), so training runs long enough to be interrupted; every source of
# randomness the surrogate has (jittered starts, a randomized command delay, telemetry noise).
LONG = {
    **TINY,
    "training": {**TINY["training"], "starts": "jitter", "updates_per_step": 4},
    "curriculum": {"warmup_episodes": 1, "stages": [{"threshold_m": 0.02, "max_episodes": 40},
                                                   {"threshold_m": 0.01, "max_episodes": 40}]},
    "dynamics": {"randomize": {"delay_s": [0.1, 0.35], "obs_noise_m": 0.05}},
}
TIMING_COLUMNS = ("wall_s", "updates_per_s")


def _metrics(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The mission file and its uninterrupted run directory."""
    tmp = tmp_path_factory.mktemp("reference")
    mission = tmp / "long.yaml"
    mission.write_text(yaml.safe_dump(LONG))
    r = runner.invoke(app, ["train", str(mission), "--out", str(tmp / "run"), "--eval-episodes", "0"])
    assert r.exit_code == 0, r.output
    return mission, tmp / "run"


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_then_resume_is_the_uninterrupted_run(reference: tuple[Path, Path], tmp_path: Path,
                                                       sig: signal.Signals) -> None:
    mission, want = reference
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "train", str(mission), "--out", str(out), "--checkpoint-every", "1",
         "--eval-episodes", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "metrics.csv").exists() and len(_metrics(out)) >= 3:
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "training interrupted at stage" in stderr and "--resume" in stderr and "Traceback" not in stderr
    assert not (out / "final.pt").exists()
    stopped_at = torch.load(out / "last.pt", weights_only=True)["trainer"]
    assert "in_flight" in stopped_at and 3 <= stopped_at["episodes"] < 80

    r = runner.invoke(app, ["train", str(mission), "--out", str(out), "--resume", "--eval-episodes", "0"])
    assert r.exit_code == 0, r.output
    assert _metrics(out) == _metrics(want)
    for name in ("stage1.pt", "stage2.pt", "final.pt"):
        got, exp = (torch.load(d / name, weights_only=True)["learner"] for d in (out, want))
        for key in ("actor_params", "critic_params", "actor_target", "critic_target"):
            assert torch.equal(got[key], exp[key]), (name, key)
        for opt in ("actor_opt", "critic_opt"):
            for k, v in exp[opt].items():
                assert torch.equal(got[opt][k], v), (name, opt, k)
