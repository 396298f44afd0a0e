"""``swarmctl eval --mqtt`` against a real broker, for both backends: the surrogate evaluation publishes its first
episode (drone states, swarm status with verdict "none") and its result on the training topic; ``--backend sitl``
(surrogate copters) publishes drone states with mode/armed/battery from the links, the safety monitor's verdict
every control period, and per-episode progress. Every message received must match its schema."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jsonschema
import numpy as np
import pytest
import yaml
from swarmctl_testing import flying

from swarmctl.mission import load_mission
from swarmctl.telemetry.schemas import SCHEMAS

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt

REPO = Path(__file__).resolve().parents[2]
SCHEMA_BY_SUFFIX = {"/state": "drone state", "/swarm": "swarm status", "/status": "publisher status",
                    "/training": "training progress"}


def _mission(tmp_path: Path, name: str, steps: int) -> Path:
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = name
    raw["training"] = {**raw.get("training", {}), "max_steps_per_episode": steps}
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0}  # sized for a busy machine at speedup 8
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _eval(mission_path: Path, broker: Broker, tmp_path: Path, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    out_json = tmp_path / "eval.json"
    argv = [sys.executable, "-m", "swarmctl", "eval", str(mission_path), "--policy", "greedy", "--starts", "fixed",
            "--json", str(out_json), "--mqtt", broker.url("vehicle"), *extra]
    r = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env={**os.environ, "SWARMCTL_MQTT_URL": ""},
                       timeout=90)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "telemetry:" in r.stderr and "messages sent" in r.stderr
    return r, json.loads(out_json.read_text())


def _wait_offline(sub: Any, timeout_s: float = 5.0) -> list[tuple[float, str, Any]]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msgs = sub.snapshot()
        if any(t.endswith("/status") and b["state"] == "offline" for _, t, b in msgs):
            return msgs
        time.sleep(0.05)
    raise AssertionError("no 'offline' status after eval exited")


def _validate(msgs: list[tuple[float, str, Any]]) -> None:
    assert msgs
    for _, topic, body in msgs:
        suffix = next(s for s in SCHEMA_BY_SUFFIX if topic.endswith(s))
        jsonschema.validate(body, SCHEMAS[SCHEMA_BY_SUFFIX[suffix]])
    statuses = [b for _, t, b in msgs if t.endswith("/status")]
    assert statuses[0]["state"] == "online" and statuses[0]["role"] == "eval", statuses
    assert statuses[-1]["state"] == "offline" and statuses[-1]["reason"] == "closed", statuses


def test_surrogate_eval_publishes_first_episode_and_result(broker: Broker, paho_subscriber, tmp_path: Path) -> None:
    name = "eval-mqtt-sur"
    mp = _mission(tmp_path, name, 60)
    m = load_mission(mp)
    sub = paho_subscriber(broker.cfg("monitor"), f"swarmctl/swarm/{name}/#")
    _, report = _eval(mp, broker, tmp_path, "--episodes", "20", "--plot", str(tmp_path / "eval.png"))
    msgs = _wait_offline(sub)
    _validate(msgs)

    # Episode 0 from its first step: the rate limit always lets the first sample of each stream through.
    for i in range(3):
        states = [b for _, t, b in msgs if t.endswith(f"/drone/{i}/state")]
        assert states, f"no state of uav_{i}"
        first = states[0]
        assert first["time_s"] == 0.0 and first["mode"] == "surrogate" and first["extra"]["episode"] == 0
        np.testing.assert_allclose(first["pos_m"], [*m.starts_m[i], m.altitude_m], atol=1e-4)
        assert first["vel_m_s"] == [0.0, 0.0]
        assert all(s["time_s"] < 60 * m.control_period_s for s in states)  # never beyond episode 0
    swarm = [b for _, t, b in msgs if t.endswith("/swarm")]
    assert swarm and all(s["verdict"] == "none" for s in swarm)
    d0 = np.linalg.norm(m.starts_m - m.targets_m, axis=-1)
    assert swarm[0]["formation_error_m"] == pytest.approx(float(np.sqrt((d0**2).mean())), abs=1e-3)
    assert swarm[0]["min_separation_m"] == pytest.approx(3.0, abs=1e-3)  # the starts are 3 m apart

    training = [b for _, t, b in msgs if t.endswith("/training")]
    assert len(training) == 1, training
    result = training[0]
    assert result["stage"] is None and result["episode"] == 20 and result["extra"]["phase"] == "eval"
    assert result["extra"]["final"] is True and result["extra"]["backend"] == "surrogate"
    assert result["success_rate"] == pytest.approx(report["success_rate"])
    assert result["threshold_m"] == pytest.approx(report["threshold_m"])
    assert result["extra"]["summary"]["final_rms_error_m"] == pytest.approx(report["final_rms_error_m"], abs=1e-6)


async def test_sitl_eval_publishes_live_states_verdicts_and_progress(broker: Broker, paho_subscriber,
                                                                     tmp_path: Path) -> None:
    name = "eval-mqtt-sitl"
    mp = _mission(tmp_path, name, 30)
    m = load_mission(mp)
    fleet = await flying.start_surrogate_fleet(mp, tmp_path / "sitl")
    sub = paho_subscriber(broker.cfg("monitor"), f"swarmctl/swarm/{name}/#")
    try:
        _, report = _eval(mp, broker, tmp_path, "--episodes", "1", "--backend", "sitl", "--run-dir",
                          str(fleet.run_dir))
    finally:
        await flying.close_fleet_checked(fleet)
    msgs = _wait_offline(sub)
    _validate(msgs)
    assert report["episodes"] == 1 and report["landed"] == [True, True, True]

    for i in range(3):
        states = [b for _, t, b in msgs if t.endswith(f"/drone/{i}/state")]
        # 30 control periods of 0.3 vehicle s at speedup 8 is ~1.1 s of wall time: several samples at 5 Hz.
        assert len(states) >= 2, f"uav_{i}: {len(states)} states"
        for s in states:
            # MAVSDK's name for ArduCopter's GUIDED is OFFBOARD (the link reports what MAVSDK says).
            assert s["mode"] in ("OFFBOARD", "GUIDED") and s["armed"] is True and s["battery"] is not None, s
            assert 0 <= s["link_age_s"] < 4.0 and s["extra"]["episode"] == 0, s
            assert abs(s["pos_m"][2] - m.altitude_m) < 1.0, s  # flying at the mission altitude
        times = [s["time_s"] for s in states]
        assert times == sorted(times) and times[-1] <= 30 * m.control_period_s + 1.0, times
    swarm = [b for _, t, b in msgs if t.endswith("/swarm")]
    # The monitor's own verdict objects (a stale-telemetry HOLD on a very busy machine is a verdict too).
    assert swarm and all(isinstance(s["verdict"], dict) and {"action", "aborted", "trips"} <= set(s["verdict"])
                         for s in swarm), swarm
    assert any(s["verdict"]["action"] == "FLY" for s in swarm) and all(s["extra"]["backend"] == "sitl" for s in swarm)
    assert all(s["min_separation_m"] > 1.0 for s in swarm)

    training = [b for _, t, b in msgs if t.endswith("/training")]
    assert [t["extra"]["final"] for t in training] == [False, True], training
    progress, result = training
    assert progress["episode"] == 1 and result["episode"] == 1 and result["extra"]["backend"] == "sitl"
    assert progress["success_rate"] == result["success_rate"] == pytest.approx(report["success_rate"])
    assert result["extra"]["summary"]["landed"] == [True, True, True]
