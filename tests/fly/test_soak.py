"""The fault soak (``benchmarks/soak.py``) run for real: a surrogate-copter swarm from ``swarmctl sitl-up``, a
real mosquitto, and ``swarmctl fly`` subprocesses, each flight with a fault. The short version (one flight per
fault) runs by default; the full 50 flights are ``slow``. Plus the case the soak found: a copter killed while
the swarm arms must end the flight at once, not when the arm command times out."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import write_mission
from .test_fly_e2e import ENV, communicate, fly_argv, last_json, wait_for_log

REPO = Path(__file__).resolve().parents[2]
ZERO_KEYS = ("unexpected_exit_codes", "not_landed_or_dead", "drones_left_flying", "incomplete_logs", "tracebacks",
             "hung", "leaked_processes", "leaked_ports")


def _have_mosquitto() -> bool:
    return bool(shutil.which("mosquitto")) or os.access("/usr/sbin/mosquitto", os.X_OK)


needs_broker = pytest.mark.skipif(not _have_mosquitto() and os.environ.get("SWARMCTL_REQUIRE_MOSQUITTO") != "1",
                                  reason="needs Debian's mosquitto")


def run_soak(tmp_path: Path, *args: str, timeout_s: float) -> tuple[list[dict], dict]:
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "soak.py"), "--work-dir", str(tmp_path / "soak"),
                           *args], capture_output=True, text=True, timeout=timeout_s, cwd=REPO)
    lines = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines and lines[-1].get("summary"), proc.stderr[-3000:]
    return lines[:-1], lines[-1]


@needs_broker
@pytest.mark.mqtt
def test_soak_one_flight_per_fault_leaves_nothing_flying_or_running(tmp_path: Path) -> None:
    faults = "kill_vehicle,stop_vehicle,broker_restart,mqtt_drop,sigint"
    rows, summary = run_soak(tmp_path, "--flights", "6", "--schedule", "cycle", "--faults", faults, "--seed", "1",
                             "--settle-s", "20", timeout_s=280)
    assert [r["fault"] for r in rows] == ["none", *faults.split(",")]  # the first flight is clean
    for r in rows[1:]:
        assert r["applied"], r
        assert r["exit_code"] in r["expected_exit_codes"], r
        assert r["landed_or_dead"] and r["log_complete"] and r["tracebacks"] == 0, r
    for key in ZERO_KEYS:
        assert summary[key] == 0, (key, summary)
    # the monitor acted on the vehicle faults and the signal; the MQTT faults did not stop the flight
    assert all(r["detect_wall_s"] is not None for r in rows if r["fault"] in ("kill_vehicle", "stop_vehicle", "sigint"))
    for r in rows:
        if r["fault"] in ("broker_restart", "mqtt_drop"):
            assert r["outcome"] == "formed", r
            # telemetry is back soon after the outage (1 s broker restart, 2 s refused link): the reconnect
            # waits at most one 2 s connect timeout and one 2 s backoff (it once took 6 s for the 2 s drop)
            assert r["telemetry_gap_s"] < 5.0, r


@needs_broker
@pytest.mark.mqtt
@pytest.mark.slow
def test_soak_fifty_random_faults(tmp_path: Path) -> None:
    rows, summary = run_soak(tmp_path, "--flights", "50", "--seed", "0", timeout_s=1800)
    assert len(rows) == 50
    for key in ZERO_KEYS:
        assert summary[key] == 0, (key, summary)


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    # the shipped telemetry timeout's order (1 s), with room for a busy 2-core machine at speedup 8
    return write_mission(tmp_path, "soak-arm", telemetry_timeout_s=2.0)


def test_copter_killed_while_arming_ends_the_flight_at_once(fleet, mission_path: Path, tmp_path: Path) -> None:
    log = tmp_path / "flight.jsonl"
    proc = subprocess.Popen(fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    victim = fleet.state.instances[1]
    try:
        wait_for_log(log, lambda o: o.get("kind") == "takeoff", proc=proc)
        os.kill(victim.pid, signal.SIGKILL)
        out, err = communicate(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 4, err[-3000:]
    summary = last_json(out)
    assert summary["outcome"] == "aborted", summary
    trip = next(t for t in summary["trips"] if "uav_1" in t)
    assert "during" in trip and ("telemetry" in trip or "link lost" in trip), trip
    assert summary["landed_per_drone"] == [True, False, True], summary
    events = [json.loads(ln) for ln in log.read_text().splitlines() if '"type": "event"' in ln]
    t_takeoff = next(e["t_s"] for e in events if e["kind"] == "takeoff")
    t_error = next(e["t_s"] for e in events if e["kind"] == "error")
    # detected by the telemetry age (2 s) plus polling, not by the arm command's timeout
    assert t_error - t_takeoff < 2.0 + 1.5, (t_takeoff, t_error)
