"""The real trainer (tiny budget) publishing its progress through a real broker; messages match the schema."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import jsonschema
import pytest
import yaml

from swarmctl.mission import mission_from_dict
from swarmctl.telemetry.mqtt import MqttSink
from swarmctl.telemetry.schemas import TRAINING_SCHEMA

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt

REPO = Path(__file__).resolve().parents[2]


async def test_training_progress_arrives(broker: Broker, subscribe, tmp_path: Path) -> None:
    """The core's training events reach the broker through ``publish_events`` (no CLI in between)."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from swarmctl.pipeline.events import publish_events
    from swarmctl.pipeline.train import TrainOptions, train_mission

    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = "train-mqtt"
    raw["training"] = {**raw.get("training", {}), "max_steps_per_episode": 5, "learning_starts": 8, "batch_size": 8}
    m = mission_from_dict(raw, source="test")
    col = await subscribe(broker.cfg("monitor"), "swarmctl/swarm/train-mqtt/training")
    sink = MqttSink(broker.cfg("vehicle"), m.name, role="train").start()
    try:
        assert sink.wait_connected(5.0)
        out = train_mission(m, tmp_path / "run", TrainOptions(episodes=2, eval_episodes=0),
                            on_event=publish_events(sink))
        result = out.trainer
        await col.wait_for(lambda ms: len(ms) >= result.episodes, timeout_s=10.0)
    finally:
        sink.close()
    bodies = col.on("/training")
    assert len(bodies) == result.episodes >= 2 * len(m.curriculum.stages)
    for b in bodies:
        jsonschema.validate(b, TRAINING_SCHEMA)
    assert [b["threshold_m"] for b in bodies][0] == m.curriculum.stages[0].threshold_m
    assert bodies[-1]["threshold_m"] == m.final_threshold_m
    assert [b["episode"] for b in bodies] == sorted(b["episode"] for b in bodies)
    assert all(b["success_rate"] is None or 0 <= b["success_rate"] <= 1 for b in bodies)


def test_train_cli_publishes_with_mqtt(broker: Broker, paho_subscriber, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from swarmctl.cli.app import app

    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = "train-cli"
    raw["training"] = {**raw.get("training", {}), "max_steps_per_episode": 5, "learning_starts": 8, "batch_size": 8}
    raw["curriculum"] = {"stages": [{"threshold_m": 3.0}]}
    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump(raw))
    sub = paho_subscriber(broker.cfg("monitor"), "swarmctl/swarm/train-cli/#")
    result = CliRunner().invoke(
        app,
        ["train", str(mission), "--episodes", "2", "--eval-episodes", "3", "--out", str(tmp_path / "run"),
         "--mqtt", broker.url("vehicle")],
        env={"SWARMCTL_MQTT_URL": ""},
    )
    assert result.exit_code == 0, result.output
    assert "telemetry: 0 messages sent" not in result.output and ", 0 dropped" in result.output
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not any(t.endswith("/status") and b["reason"] == "closed"
                                                   for _, t, b in sub.snapshot()):
        time.sleep(0.05)
    msgs = sub.snapshot()
    training = [b for _, t, b in msgs if t.endswith("/training")]
    assert [b["episode"] for b in training if "phase" not in b.get("extra", {})] == [1, 2]
    # the final evaluation publishes on the same topic, phase "eval", ending with its summary
    final = [b for b in training if b.get("extra", {}).get("phase") == "eval" and b["extra"]["final"]]
    assert len(final) == 1 and final[0]["extra"]["episodes"] == 3 and final[0]["extra"]["backend"] == "surrogate"
    assert [(b["state"], b["role"]) for _, t, b in msgs if t.endswith("/status")] == [
        ("online", "train"), ("offline", "train")]
