"""`swarmctl train --backend sitl --init C`: MADDPG fine-tuning on a live swarm (the surrogate copter fleet).

The same trainer and FormationEnv code as on the surrogate; the world is ``LiveWorld``, so every command goes
through the safety monitor and the drones really take off, fly the episodes and land."""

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
from swarmctl.mission import load_mission

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    """The flight-test triangle with short episodes and one small batch, so a few live episodes do updates."""
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = "finetune-test"
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0}  # as tests/fly/conftest.py's missions
    raw["training"] = {"max_steps_per_episode": 12, "batch_size": 8, "num_envs": 4, "buffer_size": 2000,
                       "learning_starts": 32}
    raw["curriculum"] = {"warmup_episodes": 1,
                         "stages": [{"threshold_m": 3.0, "max_episodes": 3, "success_window": 3},
                                    {"threshold_m": 1.0, "max_episodes": 3, "success_window": 3}]}
    path = tmp_path / "finetune-test.yaml"
    path.write_text(yaml.safe_dump(raw))
    load_mission(path)
    return path


@pytest.fixture
def base(mission_path: Path, tmp_path: Path) -> Path:
    """A policy trained on the surrogate for the test mission (seconds): the checkpoint to fine-tune."""
    out = tmp_path / "base"
    r = runner.invoke(app, ["train", str(mission_path), "--out", str(out), "--eval-episodes", "0"])
    assert r.exit_code == 0, r.output
    return out


def _disturb_after_first_episode(argv: list[str], out: Path, disturb) -> tuple[int, str, str]:
    """Run ``swarmctl train ARGV`` (with ``--checkpoint-every 1``), call ``disturb()`` once its first live
    episode is saved, and return (exit code, stdout, stderr); the process is never left running."""
    proc = subprocess.Popen([sys.executable, "-m", "swarmctl", "train", *argv, "--checkpoint-every", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        deadline = time.monotonic() + 120
        while not (out / "last.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert (out / "last.pt").exists(), "the first live episode never finished"
        disturb(proc)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, stdout, stderr


def test_fine_tuning_on_the_live_swarm_updates_the_policy_and_lands(fleet, mission_path: Path, base: Path,
                                                                     tmp_path: Path):
    init = torch.load(base / "final.pt", weights_only=True)

    out = tmp_path / "ft"
    r = runner.invoke(app, ["train", str(mission_path), "--backend", "sitl", "--init", str(base), "--run-dir",
                            str(fleet.run_dir), "--out", str(out), "--episodes", "3", "--warmup-episodes", "1",
                            "--eval-episodes", "5"])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "training finetune-test on the sitl" in text and "1 env(s)" in text
    assert "landed: [True, True, True]" in text
    assert "swarmctl eval" in text and "--backend sitl" in text

    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in rows] == [1, 2, 3]
    assert rows[0]["warmup"] == "True" and int(rows[0]["updates"]) == 0  # the warm-up episode only collects
    assert int(rows[-1]["updates"]) > 0, "live transitions fed gradient updates"
    assert {float(r["threshold_m"]) for r in rows} == {1.0}  # one stage, at the final threshold
    assert {float(r["sigma"]) for r in rows} == {0.05}  # the mission's noise.sigma_end, constant

    ckpt = torch.load(out / "final.pt", weights_only=True)
    assert ckpt["provenance"]["backend"] == "sitl"
    assert ckpt["provenance"]["init"] == str(base / "final.pt")
    assert str(fleet.run_dir) in ckpt["provenance"]["swarm"]
    assert not torch.equal(ckpt["learner"]["actor_params"], init["learner"]["actor_params"])
    for name in ("policy.npz", "eval.json", "last.pt"):
        assert (out / name).is_file(), name


def test_ctrl_c_lands_saves_and_resume_continues_on_the_live_swarm(fleet, mission_path: Path, base: Path,
                                                                   tmp_path: Path):
    out = tmp_path / "ft"
    common = ["--backend", "sitl", "--run-dir", str(fleet.run_dir), "--out", str(out), "--episodes", "4",
              "--warmup-episodes", "1", "--eval-episodes", "0"]
    rc, stdout, stderr = _disturb_after_first_episode(
        [str(mission_path), "--init", str(base), *common], out, lambda proc: proc.send_signal(signal.SIGINT))
    assert rc == 130, stderr[-3000:]
    assert "training interrupted" in stderr and "--resume --backend sitl" in " ".join(stderr.split())
    assert "landed: [True, True, True]" in " ".join(stdout.split())
    with open(out / "metrics.csv") as f:
        done = [int(r["episode"]) for r in csv.DictReader(f)]
    assert done and done == list(range(1, len(done) + 1)) and len(done) < 4

    r = runner.invoke(app, ["train", str(mission_path), "--resume", *common])
    assert r.exit_code == 0, r.output
    with open(out / "metrics.csv") as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]
    ckpt = torch.load(out / "final.pt", weights_only=True)
    assert ckpt["provenance"]["init"] == str(base / "final.pt")  # kept through the resume


def test_a_vehicle_killed_mid_fine_tune_lands_the_others_and_saves(fleet, mission_path: Path, base: Path,
                                                                    tmp_path: Path):
    out = tmp_path / "ft"
    saved: list[int] = []

    def kill_uav_1(proc) -> None:
        saved.append((out / "last.pt").stat().st_mtime_ns)
        os.kill(fleet.state.instances[1].pid, signal.SIGKILL)

    rc, stdout, stderr = _disturb_after_first_episode(
        [str(mission_path), "--backend", "sitl", "--init", str(base), "--run-dir", str(fleet.run_dir), "--out",
         str(out), "--episodes", "6", "--eval-episodes", "0"], out, kill_uav_1)
    # The safety monitor ends it (stale telemetry, exit 4), or, when the kill lands in the transit to the next
    # episode's start, the dead link does (exit 3). Either way the others land and the training is saved.
    assert rc in (3, 4), stdout[-2000:] + stderr[-3000:]
    text = " ".join(stderr.split())
    assert "uav_1" in text and "the training so far saved to last.pt" in text
    assert "landed: [True, False, True]" in text  # the dead one cannot report landing; the others did
    assert "Traceback" not in stderr
    assert (out / "last.pt").stat().st_mtime_ns >= saved[0] and not (out / "final.pt").exists()
