"""TensorBoard logging of a real (tiny) training: `swarmctl train --tensorboard DIR` writes the training curves
and the final evaluation as scalars that TensorBoard's own reader reads back."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from typer.testing import CliRunner

from swarmctl.cli.app import app

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "tests" / "learn" / "tiny_mission.yaml"


def _scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_train_tensorboard_logs_every_episode_and_the_eval(tmp_path):
    out, tb = tmp_path / "run", tmp_path / "tb"
    r = CliRunner().invoke(app, ["train", str(TINY), "--out", str(out), "--seed", "2", "--eval-episodes", "4",
                                 "--tensorboard", str(tb)])
    assert r.exit_code == 0, r.output
    s = _scalars(tb)
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    reward = s["train/reward"]
    assert [step for step, _ in reward] == [int(x["episode"]) for x in rows]  # one point per episode
    assert all(abs(v - float(x["reward"])) < 1e-3 * max(1.0, abs(v)) for (_, v), x in zip(reward, rows, strict=True))
    ev = json.loads((out / "eval.json").read_text())
    assert s["eval/success_rate"] == [(len(rows), ev["success_rate"])]
    assert len(s["stage/episodes"]) == 2  # the tiny mission's two stages


def test_tensorboard_into_a_file_is_refused_before_training(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = CliRunner().invoke(app, ["train", str(TINY), "--out", str(tmp_path / "run"), "--tensorboard", str(f)])
    assert r.exit_code == 2 and "--tensorboard" in r.output
    assert not (tmp_path / "run").exists()
