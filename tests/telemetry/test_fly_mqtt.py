"""``swarmctl fly --mqtt`` end to end: a surrogate-copter fleet (real processes speaking MAVLink), a real broker
that is SIGKILLed and restarted mid-flight, and signed operator commands that reach the safety monitor.
The flight must form and land as usual, publishing must resume after the restart, and every message received
must match its schema."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import aiomqtt
import jsonschema
import pytest
import yaml
from swarmctl_testing import flying

from swarmctl.telemetry.commands import sign_command
from swarmctl.telemetry.mqtt import client_kwargs
from swarmctl.telemetry.schemas import SCHEMAS

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt

REPO = Path(__file__).resolve().parents[2]
SECRET = "fly-test-secret-0123456789"
NAME = "fly-mqtt"
SCHEMA_BY_SUFFIX = {"/state": "drone state", "/swarm": "swarm status", "/status": "publisher status",
                    "/cmd": "operator command", "/ack": "command acknowledgement"}


def _mission(tmp_path: Path) -> Path:
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = NAME
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0}  # sized for a busy machine at speedup 8
    path = tmp_path / f"{NAME}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _wait(pred, timeout_s: float, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        if proc.poll() is not None:
            raise AssertionError(f"fly exited ({proc.returncode}) before {what}: {proc.stderr.read()[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


async def _command(broker: Broker, kind: str, sub: Any, proc: subprocess.Popen) -> None:
    """Sign and send ``kind`` until the flight acknowledges it as accepted (its listener may be reconnecting)."""
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        payload = sign_command(kind, NAME, SECRET.encode(), now_s=time.time(), operator="test")
        nonce = json.loads(payload)["nonce"]
        async with aiomqtt.Client(**client_kwargs(broker.cfg("operator")), timeout=5.0) as client:
            await client.publish(f"swarmctl/swarm/{NAME}/cmd", payload, qos=1)
        for _ in range(20):
            acks = [b for _, t, b in sub.snapshot() if t.endswith("/ack") and b.get("nonce") == nonce]
            if acks:
                assert acks[0]["accepted"], acks[0]
                return
            if proc.poll() is not None:
                raise AssertionError(f"fly exited ({proc.returncode}) before acknowledging {kind}")
            time.sleep(0.05)
    raise AssertionError(f"{kind} was never acknowledged")


async def test_fly_with_mqtt_survives_a_broker_restart(broker: Broker, paho_subscriber, tmp_path: Path) -> None:
    mission_path = _mission(tmp_path)
    fleet = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl")
    sub = paho_subscriber(broker.cfg("monitor"), f"swarmctl/swarm/{NAME}/#")
    log = tmp_path / "flight.jsonl"
    # --hold-s 56 vehicle seconds = 7 s wall at speedup 8: the window for the restart and the commands.
    argv = [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--run-dir", str(fleet.run_dir), "--yes",
            "--log", str(log), "--policy", "greedy", "--hold-s", "56", "--mqtt", broker.url("vehicle")]
    env = {**os.environ, "SWARMCTL_CMD_SECRET": SECRET, "SWARMCTL_MQTT_URL": ""}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        def states() -> list[tuple[float, dict]]:
            return [(t, b) for t, topic, b in sub.snapshot() if topic.endswith("/drone/0/state")]

        _wait(lambda: len(states()) >= 3, 90.0, proc, "the first drone states")
        broker.kill()
        killed_at = time.monotonic()
        time.sleep(1.0)
        broker.start()
        restarted_at = time.monotonic()
        last_before = max(b["time_s"] for t, b in states() if t < killed_at)
        _wait(lambda: any(t > restarted_at and b["time_s"] > last_before for t, b in states()), 30.0, proc,
              "drone states through the restarted broker")
        await _command(broker, "hold", sub, proc)

        def held() -> bool:
            return any(t.endswith("/swarm") and isinstance(b["verdict"], dict) and b["verdict"].get("action") == "HOLD"
                       for _, t, b in sub.snapshot())

        _wait(held, 10.0, proc, "a HOLD verdict in the swarm status")  # the monitor acted on it
        await _command(broker, "resume", sub, proc)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGINT)
            proc.communicate(timeout=60)
        await flying.close_fleet_checked(fleet)
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["outcome"] == "formed" and summary["landed"], summary
    assert "telemetry:" in err and "reconnects" in err

    # The operator's commands went through the flight runtime's monitor (its log records them).
    events = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    operator = [e.get("message", e.get("msg", "")) for e in events if e.get("kind") == "operator"]
    assert any("hold" in str(m) for m in operator) and any("resume" in str(m) for m in operator), operator

    msgs = sub.snapshot()
    onlines = [b for _, t, b in msgs if t.endswith("/status") and b["state"] == "online"]
    assert len(onlines) >= 2 and onlines[0]["role"] == "fly"
    assert [b for _, t, b in msgs if t.endswith("/status")][-1]["reason"] == "closed"
    for _, topic, body in msgs:
        suffix = next(s for s in SCHEMA_BY_SUFFIX if topic.endswith(s))
        jsonschema.validate(body, SCHEMAS[SCHEMA_BY_SUFFIX[suffix]])
    states = [b for _, t, b in msgs if t.endswith("/state")]
    # mode, armed and battery come from each drone's link (the surrogate copter reports a battery).
    assert states and all(s["mode"] and s["armed"] is not None and s["battery"] is not None for s in states), [
        s for s in states if not (s["mode"] and s["armed"] is not None and s["battery"] is not None)][:3]
    # drone states cover the whole flight, not only the control loop: the landing is seen too
    assert any(s["mode"] == "LAND" for s in states), sorted({s["mode"] for s in states})
    swarm = [b for _, t, b in msgs if t.endswith("/swarm")]
    # a verdict only from the control loop; takeoff, transit and landing say where the drones are, no verdict
    assert all(isinstance(b["verdict"], dict) for b in swarm if b["phase"] in ("control", "hold"))
    assert all(b["verdict"] is None for b in swarm if b["phase"] not in ("control", "hold"))
    hold = [b["verdict"] for b in swarm if isinstance(b["verdict"], dict) and b["verdict"]["action"] == "HOLD"]
    assert any(trip["monitor"] == "operator" and trip["reason"] == "hold" for trip in hold[0]["trips"]), hold[0]
