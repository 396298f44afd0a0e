"""``swarmctl.telemetry.eval_publish`` without a broker: a recording sink sees exactly episode 0 of a real
surrogate rollout, and the wrapped controller flies the same trajectories as the bare one."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from swarmctl.learn.evaluate import rollout_surrogate
from swarmctl.mission import load_mission
from swarmctl.pipeline.policy import greedy_controller
from swarmctl.telemetry.eval_publish import (
    SurrogateEvalPublisher,
    formation_error_m,
    min_known_separation_m,
    publish_eval_progress,
)
from swarmctl.telemetry.mqtt import MqttSink, parse_mqtt_url
from swarmctl.telemetry.schemas import SWARM_STATUS_SCHEMA

TRIANGLE = Path(__file__).resolve().parents[2] / "missions" / "triangle.yaml"


class RecordingSink:
    def __init__(self) -> None:
        self.states: list[tuple[int, dict[str, Any]]] = []
        self.swarm: list[dict[str, Any]] = []
        self.training: list[dict[str, Any]] = []

    def drone_state(self, drone_id: int, state: dict[str, Any]) -> None:
        self.states.append((drone_id, state))

    def swarm_status(self, status: dict[str, Any]) -> None:
        self.swarm.append(status)

    def training_progress(self, progress: dict[str, Any]) -> None:
        self.training.append(progress)

    def close(self) -> None:
        return None


def test_formation_error_and_separation_skip_unknown_positions() -> None:
    targets = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    pos = np.array([[0.0, 1.0], [3.0, -1.0], [np.nan, np.nan]])
    assert formation_error_m(pos, targets) == pytest.approx(1.0)
    assert min_known_separation_m(pos) == pytest.approx(np.hypot(3.0, 2.0))
    assert min_known_separation_m(pos[::2]) == math.inf  # one known drone: no pair, as safety.rules says
    assert np.isnan(formation_error_m(pos[2:], targets[2:]))


def test_no_pair_is_published_as_null() -> None:
    # Never started: nothing drains the queue, so the queued message is exactly what would go out.
    sink = MqttSink(parse_mqtt_url("mqtt://127.0.0.1:1/p", env={}), "solo")
    sink.swarm_status({"min_separation_m": min_known_separation_m(np.array([[1.0, 2.0]]))})
    (item,) = sink._queue
    jsonschema.validate(json.loads(json.dumps(item.payload, allow_nan=False)), SWARM_STATUS_SCHEMA)
    assert item.payload["min_separation_m"] is None


def test_surrogate_publisher_sees_episode_zero_and_changes_nothing() -> None:
    m = load_mission(TRIANGLE)
    steps = 12
    bare = rollout_surrogate(m, greedy_controller(m), 5, starts="jitter", seed=3, steps=steps, batch=2)
    sink = RecordingSink()
    pub = SurrogateEvalPublisher(sink, m, steps)
    wrapped = rollout_surrogate(m, pub.wrap(greedy_controller(m)), 5, starts="jitter", seed=3, steps=steps, batch=2)
    np.testing.assert_array_equal(bare.pos_m, wrapped.pos_m)
    assert pub.calls == 3 * steps  # three batches (2 + 2 + 1 episodes), one call per step
    assert len(sink.swarm) == steps and len(sink.states) == 3 * steps  # only the first batch's env 0
    for t, status in enumerate(sink.swarm):
        pos = wrapped.pos_m[0, t]
        assert status["time_s"] == pytest.approx(t * m.control_period_s) and status["verdict"] == "none"
        assert status["formation_error_m"] == pytest.approx(float(np.sqrt(
            (np.linalg.norm(pos - m.targets_m, axis=-1) ** 2).mean())))
        assert status["min_separation_m"] == pytest.approx(min_known_separation_m(pos))
    for k, (drone_id, state) in enumerate(sink.states):
        t = k // 3
        assert drone_id == k % 3 and state["step"] == t and state["episode"] == 0
        np.testing.assert_allclose(state["pos_m"][:2], wrapped.pos_m[0, t, drone_id])


def test_progress_message_fields() -> None:
    sink = RecordingSink()
    publish_eval_progress(sink, episodes_done=4, episodes=10, successes=3, threshold_m=1.0, backend="sitl")
    publish_eval_progress(sink, episodes_done=0, episodes=10, successes=0, threshold_m=1.0, backend="sitl",
                          summary={"episodes": 0})
    first, last = sink.training
    assert first["success_rate"] == 0.75 and first["episode"] == 4 and first["final"] is False
    assert first["stage"] is None and first["phase"] == "eval"
    assert last["success_rate"] is None and last["final"] is True and last["summary"] == {"episodes": 0}
