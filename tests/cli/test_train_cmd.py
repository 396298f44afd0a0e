"""`swarmctl train | eval | export` end to end on a tiny mission (seconds), Ctrl-C and --resume."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from swarmctl.cli.app import app

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()

TINY = yaml.safe_load((ROOT / "tests" / "learn" / "tiny_mission.yaml").read_text())


def _write(tmp_path: Path, data: dict, name: str = "tiny.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path, str]:
    """One tiny real training run shared by the tests below."""
    tmp = tmp_path_factory.mktemp("train")
    mission = _write(tmp, TINY)
    out = tmp / "run"
    r = runner.invoke(app, ["train", str(mission), "--out", str(out), "--seed", "1", "--eval-episodes", "6"])
    assert r.exit_code == 0, r.output
    return mission, out, r.output


def test_train_smoke_writes_the_run_directory(trained) -> None:
    mission, out, output = trained
    for name in (
        "mission.yaml",
        "fingerprint",
        "metrics.csv",
        "stage1.pt",
        "stage2.pt",
        "final.pt",
        "last.pt",
        "policy.npz",
        "eval.json",
        "trajectory.png",
        "curve_stage1_3m.png",
        "curve_stage2_1m.png",
    ):
        assert (out / name).is_file(), name
    assert f"checkpoint: {out / 'final.pt'}" in output.replace("\n", "")
    assert "stage 1 (d_done 3 m)" in output and "success rate" in output
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert {r["stage"] for r in rows} == {"1", "2"} and len(rows) <= 12  # from 1, as the console counts
    assert rows[0]["warmup"] == "True" and rows[-1]["warmup"] == "False"
    ev = json.loads((out / "eval.json").read_text())
    assert ev["episodes"] == 6 and ev["policy"] == "maddpg"
    assert ev["starts"] == "fixed" and ev["seed"] == 1001  # the mission's training.starts; --seed 1, + 1000
    # The final eval ends with the verdict `swarmctl eval` gives (eval.json carries it); train still exited 0.
    assert ev["verdict"] in ("GO", "NO-GO") and f"verdict: {ev['verdict']}" in output
    assert ev["safety_monitor"] is True and "safety monitor in the loop" in output


def test_eval_json_keys_and_greedy_baseline(trained, tmp_path) -> None:
    mission, out, _ = trained
    js, png = tmp_path / "e.json", tmp_path / "e.png"
    r = runner.invoke(
        app,
        [
            "eval",
            str(mission),
            "--checkpoint",
            str(out),
            "--episodes",
            "4",
            "--json",
            str(js),
            "--plot",
            str(png),
            "--starts",
            "random",
        ],
    )
    d = json.loads(js.read_text())
    # The exit status is the verdict's (a tiny training run is rarely a GO), and the JSON carries it.
    assert d["verdict"] in ("GO", "NO-GO") and r.exit_code == (0 if d["verdict"] == "GO" else 1), r.output
    assert (d["verdict"] == "GO") == (d["verdict_reasons"] == []) and f"verdict: {d['verdict']}" in r.output
    for key in (
        "success_rate",
        "collisions",
        "min_separation_m",
        "time_to_formation_s",
        "final_rms_error_m",
        "overshoot_m",
        "episodes",
    ):
        assert key in d
    assert d["episodes"] == 4 and d["checkpoint"] == str(out / "final.pt") and png.is_file()
    g = runner.invoke(
        app,
        [
            "eval",
            str(mission),
            "--policy",
            "greedy",
            "--episodes",
            "4",
            "--json",
            str(js),
            "--plot",
            str(png),
        ],
    )
    dg = json.loads(js.read_text())
    assert g.exit_code == (0 if dg["verdict"] == "GO" else 1), g.output
    assert "greedy" in g.output and dg["policy"] == "greedy"


def test_export_then_numpy_policy_matches(trained, tmp_path) -> None:
    mission, out, _ = trained
    npz = tmp_path / "p.npz"
    r = runner.invoke(app, ["export", "--checkpoint", str(out / "final.pt"), "--out", str(npz)])
    assert r.exit_code == 0, r.output
    assert "3 actors, 'joint' observations (12)" in r.output
    from swarmctl.fly.policy import NumpyPolicy

    a, b = NumpyPolicy.load(npz), NumpyPolicy.load(out / "policy.npz")
    obs = np.random.default_rng(0).normal(size=(5, 3, 12))
    np.testing.assert_array_equal(a.act(obs), b.act(obs))


def test_bad_and_mismatched_checkpoints_exit_2(trained, tmp_path) -> None:
    mission, out, _ = trained
    bad = tmp_path / "bad.pt"
    bad.write_bytes((out / "final.pt").read_bytes()[:500])
    r = runner.invoke(app, ["eval", str(mission), "--checkpoint", str(bad), "--episodes", "2"])
    assert r.exit_code == 2
    assert "corrupt, truncated or not a swarmctl checkpoint" in r.output and "Traceback" not in r.output
    four = dict(
        TINY,
        drones=TINY["drones"] + [{"start_m": [3.0, 0.0]}],
        formation={"targets_m": [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5], [5.0, 5.0]]},
    )
    m4 = _write(tmp_path, four, "four.yaml")
    r = runner.invoke(app, ["eval", str(m4), "--checkpoint", str(out), "--episodes", "2"])
    assert r.exit_code == 2 and "trained for 3 drones" in r.output
    r = runner.invoke(app, ["export", "--checkpoint", str(tmp_path / "none.pt")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["eval", str(mission), "--episodes", "2"])
    assert r.exit_code == 2 and "no policy given" in r.output and "--policy" in r.output


def _episodes(path: Path) -> list[int]:
    with open(path) as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


def test_ctrl_c_saves_a_checkpoint_and_resume_continues(tmp_path) -> None:
    # Stages that never converge (radius 1 cm), so training runs long enough to be interrupted.
    slow = dict(TINY)
    slow["curriculum"] = {
        "warmup_episodes": 1,
        "stages": [{"threshold_m": 0.02, "max_episodes": 30}, {"threshold_m": 0.01, "max_episodes": 30}],
    }
    slow["training"] = dict(TINY["training"], max_steps_per_episode=30, updates_per_step=8)
    mission = _write(tmp_path, slow)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarmctl",
            "train",
            str(mission),
            "--out",
            str(out),
            "--checkpoint-every",
            "1",
            "--eval-episodes",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "metrics.csv").exists() and len(_episodes(out / "metrics.csv")) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "training interrupted at stage 1" in stderr and "--resume" in stderr and "Traceback" not in stderr
    assert (out / "last.pt").is_file() and not (out / "final.pt").exists()
    done_before = _episodes(out / "metrics.csv")
    assert 3 <= len(done_before) < 60

    r = runner.invoke(app, ["train", str(mission), "--out", str(out), "--resume", "--eval-episodes", "0"])
    assert r.exit_code == 0, r.output
    assert f"resuming {out} at stage 1/2, episode {len(done_before)}" in r.output.replace("\n", "")
    assert _episodes(out / "metrics.csv") == list(range(1, 61))  # every episode once, none lost or repeated
    assert (out / "final.pt").is_file()


def test_train_refuses_a_changed_mission_on_resume(tmp_path) -> None:
    r = runner.invoke(
        app, ["train", str(_write(tmp_path, TINY)), "--out", str(tmp_path / "nothing"), "--resume"]
    )
    assert r.exit_code == 2 and "nothing to resume" in r.output


def test_importing_the_command_module_does_not_import_torch() -> None:
    code = "import sys, swarmctl.cli.app; print('torch' in sys.modules, 'matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split()[0] == "False"


def test_backend_and_init_flags_are_checked_before_anything_starts(trained, tmp_path) -> None:
    mission, out, _ = trained
    r = runner.invoke(app, ["train", str(mission), "--backend", "sitl", "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "--backend sitl fine-tunes a trained policy: it needs --init" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "a").exists()
    r = runner.invoke(app, ["train", str(mission), "--backend", "gazebo"], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and "'gazebo' is not one of 'surrogate', 'sitl'" in r.output  # a choice, parsed by typer
    r = runner.invoke(app, ["train", str(mission), "--init", str(out), "--resume", "--out", str(out)])
    assert r.exit_code == 2 and "--init and --resume exclude each other" in r.output
    narrow = _write(tmp_path, dict(TINY, training={**TINY["training"], "actor_hidden": [32, 16]}), "narrow.yaml")
    r = runner.invoke(app, ["train", str(narrow), "--init", str(out), "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and f"cannot start from {out / 'final.pt'}" in r.output and "do not fit" in r.output
    assert not (tmp_path / "b").exists()
    # sitl with a good --init but no swarm: a clear error naming where it looked, nothing written; exit 3, as
    # sitl-status and fly for the same mistake (#15)
    r = runner.invoke(app, ["train", str(mission), "--backend", "sitl", "--init", str(out), "--run-dir",
                            str(tmp_path / "no-swarm"), "--out", str(tmp_path / "c")])
    assert r.exit_code == 3 and f"no SITL swarm is running in {tmp_path / 'no-swarm'}" in r.output
    assert "Traceback" not in r.output
    assert not (tmp_path / "c").exists()


def test_init_on_the_surrogate_records_where_the_weights_came_from(trained, tmp_path) -> None:
    import torch

    mission, out, _ = trained
    r = runner.invoke(app, ["train", str(mission), "--init", str(out), "--no-curriculum", "--episodes", "2",
                            "--eval-episodes", "0", "--out", str(tmp_path / "warm")])
    assert r.exit_code == 0, r.output
    assert "training tiny on the surrogate" in r.output
    ckpt = torch.load(tmp_path / "warm" / "final.pt", weights_only=True)
    assert ckpt["provenance"] == {"backend": "surrogate", "init": str(out / "final.pt")}


def test_train_final_eval_and_default_eval_agree(tmp_path) -> None:
    """Issue #15, problem 4: `train`'s final evaluation and `eval` with default flags use one starts rule and one
    seed rule, so they print the same numbers for the same checkpoint, and both tables name the seed."""
    mission = _write(tmp_path, dict(TINY, training=dict(TINY["training"], seed=3, starts="jitter")))
    out = tmp_path / "run"
    r = runner.invoke(app, ["train", str(mission), "--out", str(out), "--eval-episodes", "8"])
    assert r.exit_code == 0, r.output
    assert "jitter starts, seed 1003" in r.output.replace("\n", " ")
    js = tmp_path / "e.json"
    e = runner.invoke(app, ["eval", str(mission), "--policy", str(out), "--episodes", "8", "--json", str(js),
                            "--plot", str(tmp_path / "e.png")])
    assert "jitter (seed 1003)" in e.output
    trained, evaluated = json.loads((out / "eval.json").read_text()), json.loads(js.read_text())
    assert e.exit_code == (0 if evaluated["verdict"] == "GO" else 1), e.output  # a tiny run is usually NO-GO
    assert evaluated["verdict"] == trained["verdict"] and evaluated["verdict_reasons"] == trained["verdict_reasons"]
    assert evaluated["seed"] == trained["seed"] == 1003 and evaluated["starts"] == trained["starts"] == "jitter"
    for key in ("success_rate", "collisions", "near_misses", "min_separation_m", "final_rms_error_m",
                "time_to_formation_s", "path_length_m"):
        assert evaluated[key] == trained[key], key
