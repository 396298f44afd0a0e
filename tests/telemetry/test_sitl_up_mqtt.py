"""``swarmctl sitl-up --mqtt`` with surrogate copters and a real broker: the foreground publishes every
instance's state while it runs (positions at the mission's starts, mode, armed, link age), ``--detach``
publishes one state per drone and closes; the retained status goes online, then offline. Every message
received must match its schema."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jsonschema
import pytest
from swarmctl_testing import flying

from swarmctl.sitl.launcher import pid_alive, read_state
from swarmctl.telemetry.schemas import SCHEMAS

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"
STARTS = [(0.0, 0.0), (0.0, -3.0), (0.0, 3.0)]  # triangle.yaml's starts, mission frame
FAST = ["--surrogate", "--speedup", "10", "--boot-delay-s", "3", "--timeout-s", "30"]
TOPIC = "swarmctl/swarm/triangle/#"
SCHEMA_BY_SUFFIX = {"/state": "drone state", "/status": "publisher status"}


def _argv(run_dir: Path, broker: Broker, *extra: str) -> list[str]:
    return [sys.executable, "-m", "swarmctl", "sitl-up", str(TRIANGLE), *FAST, "--run-dir", str(run_dir),
            "--base-port", str(flying.free_base_port()), "--mqtt", broker.url("vehicle"), *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "SWARMCTL_MQTT_URL": ""}


def _kill_groups(pids: list[int]) -> None:
    for p in pids:
        if pid_alive(p):
            os.killpg(p, signal.SIGKILL)


def _validate(msgs: list[tuple[float, str, object]]) -> None:
    for _, topic, body in msgs:
        suffix = next(s for s in SCHEMA_BY_SUFFIX if topic.endswith(s))
        jsonschema.validate(body, SCHEMAS[SCHEMA_BY_SUFFIX[suffix]])


def _check_state_at_start(body: dict, drone_id: int) -> None:
    x, y = STARTS[drone_id]
    assert body["drone_id"] == drone_id and body["agent"] == f"uav_{drone_id}"
    assert abs(body["pos_m"][0] - x) < 0.05 and abs(body["pos_m"][1] - y) < 0.05, body
    assert abs(body["pos_m"][2]) < 0.5, body  # on the ground at the mission origin's altitude
    assert body["mode"] == "STABILIZE" and body["armed"] is False, body
    assert body["battery"] == 100, body  # the surrogate copter's SYS_STATUS battery_remaining
    assert body["time_s"] is not None and body["time_s"] > 0, body  # vehicle seconds since boot
    assert body["vel_m_s"] is not None and max(abs(v) for v in body["vel_m_s"]) < 0.1, body
    assert 0 <= body["link_age_s"] < 2.0, body


def test_foreground_publishes_every_instance_until_ctrl_c(broker: Broker, paho_subscriber, tmp_path: Path) -> None:
    sub = paho_subscriber(broker.cfg("monitor"), TOPIC)
    proc = subprocess.Popen(_argv(tmp_path, broker), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, env=_env())
    pids: list[int] = []
    try:
        end = time.monotonic() + 40
        while time.monotonic() < end and not pids:
            line = proc.stdout.readline()
            if "Ctrl-C stops them" in line:
                pids = [i.pid for i in read_state(tmp_path).instances]
            elif not line and proc.poll() is not None:
                raise AssertionError(f"sitl-up exited ({proc.returncode}): {proc.stderr.read()[-2000:]}")
        assert pids, "sitl-up never became ready"
        ready_at = time.monotonic()

        def states(i: int) -> list[tuple[float, dict]]:
            return [(t, b) for t, topic, b in sub.snapshot() if topic.endswith(f"/drone/{i}/state")]

        def stamped(i: int) -> int:
            return sum(b["time_s"] is not None for _, b in states(i))

        # A drone is published from its first heartbeat; until its link has heard a position, its state has no
        # time (null, as the schema allows), which happens on a loaded machine (CI, 2026-12-25).
        while time.monotonic() < ready_at + 10 and not all(stamped(i) >= 4 for i in range(3)):
            time.sleep(0.05)
        for i in range(3):
            got = states(i)
            assert stamped(i) >= 4, f"uav_{i}: {stamped(i)} states with a time in 10 s"
            _check_state_at_start(got[-1][1], i)
            stamps = [b["time_s"] for _, b in got]
            first = next(k for k, t in enumerate(stamps) if t is not None)
            live = stamps[first:]
            assert None not in live, stamps  # once it has a time, every later state has one
            assert live == sorted(live) and live[-1] > live[0], stamps  # a live stream, not one sample
        # Paced by telemetry.rate_hz (5 Hz in triangle.yaml): not far more than 5 per second and drone.
        t0, t1 = states(0)[0][0], states(0)[-1][0]
        assert len(states(0)) <= 5 * (t1 - t0) + 3, (len(states(0)), t1 - t0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, err[-2000:]
        assert "telemetry:" in err and "messages sent" in err, err[-2000:]
        assert not any(pid_alive(p) for p in pids), "Ctrl-C leaves no copter behind"
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
        _kill_groups(pids)
    time.sleep(0.3)  # the 'offline' status may still be on its way
    msgs = sub.snapshot()
    _validate(msgs)
    statuses = [b for _, t, b in msgs if t.endswith("/status")]
    assert statuses[0]["state"] == "online" and statuses[0]["role"] == "sitl-up", statuses
    assert statuses[-1]["state"] == "offline" and statuses[-1]["reason"] == "closed", statuses


def test_detach_publishes_one_snapshot_per_drone_and_closes(broker: Broker, paho_subscriber, tmp_path: Path) -> None:
    sub = paho_subscriber(broker.cfg("monitor"), TOPIC)
    up = subprocess.run(_argv(tmp_path, broker, "--detach"), capture_output=True, text=True, cwd=REPO, env=_env(),
                        timeout=60)
    pids = [i.pid for i in read_state(tmp_path).instances] if (tmp_path / "state.json").exists() else []
    try:
        assert up.returncode == 0, up.stderr[-2000:]
        assert "detached" in up.stdout and "telemetry: " in up.stderr
        assert all(pid_alive(p) for p in pids), "the detached copters keep running"
        end = time.monotonic() + 5
        while time.monotonic() < end and not any(t.endswith("/status") and b["state"] == "offline"
                                                 for _, t, b in sub.snapshot()):
            time.sleep(0.05)
        msgs = sub.snapshot()
        _validate(msgs)
        for i in range(3):
            got = [b for _, t, b in msgs if t.endswith(f"/drone/{i}/state")]
            assert len(got) == 1, f"uav_{i}: {len(got)} states"
            _check_state_at_start(got[0], i)
        statuses = [b for _, t, b in msgs if t.endswith("/status")]
        assert [s["state"] for s in statuses] == ["online", "offline"], statuses
        assert statuses[-1]["reason"] == "closed" and statuses[-1]["role"] == "sitl-up"
    finally:
        _kill_groups(pids)


def test_a_refusing_broker_fails_before_any_instance_starts(broker: Broker, tmp_path: Path) -> None:
    argv = _argv(tmp_path, broker)
    argv[argv.index("--mqtt") + 1] = broker.url("vehicle", password="wrong")
    r = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env=_env(), timeout=60)
    assert r.returncode == 3, r.stderr[-2000:]
    assert "error:" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "state.json").exists() and not (tmp_path / "uav_0").exists(), "nothing was started"
