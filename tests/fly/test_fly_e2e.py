"""End-to-end flights against a surrogate-copter fleet (real processes speaking MAVLink on real sockets),
started through the SITL launcher, flown by ``swarmctl fly`` in a subprocess (or by the runtime in-process
where a test needs a policy of its own). Every test checks the flight log, not only the exit code."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from swarmctl_testing.policy_files import overflowing_npz

from swarmctl.telemetry.flightlog import read_flightlog

from .conftest import write_mission

REPO = Path(__file__).resolve().parents[2]


def fly_argv(mission_path: Path, run_dir: Path, log: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--run-dir", str(run_dir), "--yes",
            "--log", str(log), *extra]


ENV = {**{k: v for k, v in os.environ.items() if k != "SWARMCTL_MAVSDK_LOG"}, "PYTHONFAULTHANDLER": "1"}


def communicate(proc: subprocess.Popen, timeout_s: float = 90.0) -> tuple[str, str]:
    """Wait for fly; if it hangs, SIGABRT makes faulthandler dump every thread's stack into the failure."""
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        out, err = proc.communicate(timeout=30)
        raise AssertionError(f"fly hung for {timeout_s:g} s; stacks:\n{err[-8000:]}") from None


def last_json(stdout: str) -> dict:
    lines = [ln for ln in stdout.strip().splitlines() if ln.strip()]
    assert lines, "no stdout"
    return json.loads(lines[-1])


def wait_for_log(log: Path, predicate, timeout_s: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log.exists():
            lines = [json.loads(ln) for ln in log.read_text().splitlines() if ln.strip().endswith("}")]
            if any(predicate(obj) for obj in lines):
                return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"fly exited early ({proc.returncode}): {proc.stdout.read() if proc.stdout else ''}")
        time.sleep(0.05)
    raise AssertionError(f"log {log} never showed what the test waited for")


POLICY = Path(__file__).parent / "data" / "triangle_policy.npz"
"""A MADDPG policy trained on the first wave's missions/triangle.yaml (the lag model, 3 curriculum stages down to
1 m) and exported with ``swarmctl export``: a fixed policy file for the runtime tests (its quality on the current
model is not what they test)."""


def test_triangle_forms_with_the_exported_policy_and_lands(fleet, mission_path, tmp_path):
    log = tmp_path / "flight.jsonl"
    # A 6 s hold: with the fitted ArduCopter model a drone that reaches its target at speed coasts on for about
    # 1.6 m, and the position hold brings it back (2 s were enough for the first wave's stiffer model).
    proc = subprocess.run(fly_argv(mission_path, fleet.run_dir, log, "--policy", str(POLICY), "--hold-s", "6"),
                          capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = last_json(proc.stdout)
    assert summary["policy_ms_per_step"]["mean"] < 50.0  # a numpy MLP: well under a millisecond on a PC
    assert summary["outcome"] == "formed" and summary["formation_reached"] and summary["landed"]
    assert summary["landed_per_drone"] == [True, True, True]
    assert summary["log"] == str(log)
    assert "preflight" in proc.stdout
    # MAVSDK's own debug/info lines stay off the terminal unless asked for ($SWARMCTL_MAVSDK_LOG)
    assert "|Debug]" not in proc.stderr and "|Info ]" not in proc.stderr, proc.stderr[-2000:]
    rec = read_flightlog(log)
    threshold = rec.header["threshold_m"]
    # The log shows the formation: some logged step has every drone inside the final threshold.
    dist = np.linalg.norm(rec.pos_m - rec.targets_m[None], axis=-1)
    assert (dist.max(axis=1) < threshold).any()
    assert summary["final_rms_error_m"] < threshold
    assert rec.min_separation_m.min() >= rec.header["min_separation_m"]
    kinds = [e["kind"] for e in rec.events]
    assert kinds.index("takeoff") < kinds.index("starts") < kinds.index("formed") < kinds.index("land")
    assert rec.summary["outcome"] == "formed"
    # swarmctl plot draws it
    from typer.testing import CliRunner

    from swarmctl.cli.app import app

    out = tmp_path / "flight.png"
    res = CliRunner().invoke(app, ["plot", str(log), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "outcome formed" in res.output
    assert out.stat().st_size > 10_000


def test_orca_flies_the_triangle_and_lands(fleet, mission_path, tmp_path):
    # the ORCA baseline as a built-in spec: the same preflight, monitor and log as any policy
    log = tmp_path / "flight.jsonl"
    proc = subprocess.run(fly_argv(mission_path, fleet.run_dir, log, "--policy", "orca", "--hold-s", "2"),
                          capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = last_json(proc.stdout)
    assert summary["outcome"] == "formed" and summary["landed_per_drone"] == [True, True, True]
    assert "drones flying orca" in proc.stdout
    rec = read_flightlog(log)
    assert rec.min_separation_m.min() >= rec.header["min_separation_m"]
    dist = np.linalg.norm(rec.pos_m - rec.targets_m[None], axis=-1)
    assert (dist.max(axis=1) < rec.header["threshold_m"]).any()


def test_policy_blowing_up_mid_flight_lands_all_prints_summary_exit_4(fleet, mission_path, tmp_path):
    # Finite weights, so the file loads and the preflight passes; once a drone flies faster than ~1.1 m/s its
    # actions overflow to NaN. The safety monitor lands on the first NaN; nothing of it is sent.
    log = tmp_path / "flight.jsonl"
    policy = overflowing_npz(tmp_path / "blowup.npz")
    proc = subprocess.run(fly_argv(mission_path, fleet.run_dir, log, "--policy", str(policy)),
                          capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 4, proc.stderr[-3000:]
    summary = last_json(proc.stdout)
    assert summary["outcome"] == "fault" and summary["exit_code"] == 4 and not summary["formation_reached"]
    assert summary["landed"] and summary["landed_per_drone"] == [True, True, True]
    assert "proposed non-finite actions" in summary["error"]
    assert "error: policy: policy " in proc.stderr and "hint: " in proc.stderr
    for noise in ("Traceback", "ExceptionGroup", "RuntimeWarning"):
        assert noise not in proc.stderr, proc.stderr[-3000:]
    rec = read_flightlog(log)
    assert rec.actions[-1] == "LAND" and all(a == "FLY" for a in rec.actions[:-1]), rec.actions
    assert len(rec.actions) >= 2  # it flew (finite) before it blew up
    assert np.isfinite(rec.cmd_m_s).all() and not rec.cmd_m_s[-1].any()
    assert rec.summary["outcome"] == "fault"


def test_killed_vehicle_others_hold_then_land_exit_4(fleet, mission_path, tmp_path):
    log = tmp_path / "flight.jsonl"
    proc = subprocess.Popen(fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy", "--hold-s", "60"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    try:
        wait_for_log(log, lambda o: o.get("kind") == "formed", proc=proc)
        victim = fleet.state.instances[1]
        os.kill(victim.pid, signal.SIGKILL)
        out, err = communicate(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 4, err[-3000:]
    summary = last_json(out)
    assert summary["outcome"] == "aborted"
    assert summary["landed_per_drone"] == [True, False, True]
    assert any("uav_1" in t and ("telemetry" in t or "link" in t) for t in summary["trips"])
    assert "landing all" in err
    rec = read_flightlog(log)
    held = [i for i, a in enumerate(rec.actions) if a == "HOLD"]
    assert held, "no step was held"
    assert rec.actions[-1] == "LAND"
    # while held, nothing but zero velocity was sent
    assert np.all(rec.cmd_m_s[held] == 0.0)


def test_frozen_telemetry_holds_all(fleet, mission_path, tmp_path):
    log = tmp_path / "flight.jsonl"
    proc = subprocess.Popen(fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy", "--hold-s", "60"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    victim = fleet.state.instances[2]
    try:
        wait_for_log(log, lambda o: o.get("type") == "step" and o.get("step", 0) >= 2, proc=proc)
        os.kill(victim.pid, signal.SIGSTOP)
        wait_for_log(log, lambda o: o.get("type") == "step" and o["verdict"]["action"] == "HOLD", proc=proc)
        out, err = communicate(proc)
    finally:
        os.kill(victim.pid, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 4, err[-3000:]
    rec = read_flightlog(log)
    first_hold = rec.actions.index("HOLD")
    steps = [json.loads(ln) for ln in log.read_text().splitlines() if '"type": "step"' in ln]
    trip = steps[first_hold]["verdict"]["trips"][0]
    assert trip["monitor"] in ("telemetry", "link") and trip["drones"] == [2]
    # every drone held (zero commands) from then on, and the flight ended by landing
    assert np.all(rec.cmd_m_s[first_hold:] == 0.0)
    assert set(rec.actions[first_hold:]) <= {"HOLD", "LAND"}
    summary = last_json(out)
    assert summary["outcome"] == "aborted"
    assert summary["landed_per_drone"][:2] == [True, True]


def test_sigint_mid_flight_lands_all(fleet, mission_path, tmp_path):
    log = tmp_path / "flight.jsonl"
    proc = subprocess.Popen(fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy", "--hold-s", "60"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    try:
        wait_for_log(log, lambda o: o.get("type") == "step" and o.get("step", 0) >= 2, proc=proc)
        proc.send_signal(signal.SIGINT)
        out, err = communicate(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err[-3000:]
    summary = last_json(out)
    assert summary["interrupted"] == "SIGINT"
    assert summary["landed"] and summary["landed_per_drone"] == [True, True, True]
    assert "drones landed" in err
    kinds = [e["kind"] for e in read_flightlog(log).events]
    assert kinds.index("signal") < kinds.index("land") < kinds.index("landed")


@pytest.mark.slow  # ~15 s: two fly processes; the flights above already pass through the same preflight
def test_dry_run_prints_preflight_and_plan_and_arms_nothing(fleet, mission_path, tmp_path):
    log = tmp_path / "never.jsonl"
    argv = fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy", "--dry-run")
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for text in ("preflight", "armable", "GPS fix", "distance to start", "GUID_TIMEOUT", "FS_GCS_ENABLE", "plan:",
                 "transit layer"):
        assert text in proc.stdout
    summary = last_json(proc.stdout)
    assert summary == {"outcome": "dry-run", "preflight_ok": True, "failures": []}
    assert not log.exists()
    # without --yes it asks, and "no" arms nothing
    argv = [a for a in fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy") if a != "--yes"]
    proc = subprocess.run(argv, input="n\n", capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 1
    assert "arm and fly 3 drones?" in proc.stdout
    assert "not confirmed: nothing armed" in proc.stderr
    assert not log.exists()



async def test_fly_holds_only_after_the_formation_held_for_success_hold_s(tmp_path):
    """With ``training.success_hold_s`` 3 s (as missions/triangle.yaml ships) the runtime keeps flying the policy
    until every drone has been inside the threshold for 10 periods in a row, and only then holds; the time to
    formation is the start of that streak."""
    import asyncio

    import yaml
    from swarmctl_testing import flying

    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = "fly-hold-test"
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0}
    assert raw["training"]["success_hold_s"] == 3.0
    mission_path = tmp_path / "fly-hold-test.yaml"
    mission_path.write_text(yaml.safe_dump(raw))
    fleet = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl", 8.0)
    try:
        log = tmp_path / "flight.jsonl"
        proc = await asyncio.to_thread(
            subprocess.run, fly_argv(mission_path, fleet.run_dir, log, "--policy", "greedy", "--hold-s", "1"),
            capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV)
    finally:
        await flying.close_fleet_checked(fleet)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = last_json(proc.stdout)
    assert summary["outcome"] == "formed" and summary["landed"]
    rec = read_flightlog(log)
    inside = (np.linalg.norm(rec.pos_m - rec.targets_m[None], axis=-1) < rec.header["threshold_m"]).all(axis=1)
    formed_t = next(e["t_s"] for e in rec.events if e["kind"] == "formed")
    before = inside[rec.t_s <= formed_t + 1e-9]
    run = 0
    for x in before[::-1]:  # the streak of steps inside that ends at the "formed" event
        if not x:
            break
        run += 1
    assert run >= 10, f"held for only {run} steps before 'formed'"
    assert not before[: -run].all() if len(before) > run else True


def _reform_mission(tmp_path: Path) -> Path:
    """Two formations: uav_1 is lost while the first is held, at (0, 0); the second sends uav_0 from (0, -4) to
    (0.5, 4), straight across uav_1's fall zone (radius 2.5 m, more than the separation shield keeps off a drone at
    rest), so only the fall-zone shield keeps it out."""
    import yaml

    raw = yaml.safe_load(write_mission(tmp_path, "fly-reform", on_drone_lost="reform", fall_zone_m=2.5).read_text())
    raw["drones"] = [{"start_m": xy} for xy in ([0.0, -4.0], [0.0, 0.0], [6.0, 0.0])]
    raw.pop("formation")
    raw["formations"] = [
        {"targets_m": [[0.0, -4.0], [0.0, 0.0], [6.0, 0.0]], "assignment": "fixed", "hold_s": 12.0},
        {"targets_m": [[0.5, 4.0], [6.0, 4.0], [9.0, -8.0]], "hold_s": 0.0},
    ]
    path = tmp_path / "fly-reform.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _fly_and_kill_uav_1(path: Path, run_dir: Path, log: Path, pid: int) -> tuple[subprocess.Popen, str, str]:
    """``fly --policy greedy``; SIGKILL uav_1's copter (by PID) once the first formation is reached."""
    proc = subprocess.Popen(fly_argv(path, run_dir, log, "--policy", "greedy", "--hold-s", "2", "--max-steps", "900"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    try:
        wait_for_log(log, lambda o: o.get("kind") == "formation reached", proc=proc)
        os.kill(pid, signal.SIGKILL)
        out, err = communicate(proc, 150.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc, out, err


async def test_killed_vehicle_with_reform_the_others_reform_clear_of_its_fall_zone_exit_3(tmp_path):
    """safety.on_drone_lost: reform. uav_1 is SIGKILLed while the first formation is held: the others hold for
    hold_grace_s, then re-form without it and fly the second formation, whose way for uav_0 crosses uav_1's fall
    zone, without ever entering it (without the fall-zone shield uav_0 flies through: this test fails); the flight
    exits 3 only because uav_1 cannot be confirmed down. (The default, land, is
    test_killed_vehicle_others_hold_then_land_exit_4.)"""
    import asyncio

    from swarmctl_testing import flying

    from swarmctl.mission import load_mission
    from swarmctl.safety.rules import segment_min_distance

    path = _reform_mission(tmp_path)
    m = load_mission(path)
    log = tmp_path / "flight.jsonl"
    fleet = await flying.start_surrogate_fleet(path, tmp_path / "sitl", 8.0)
    try:
        proc, out, err = await asyncio.to_thread(_fly_and_kill_uav_1, path, fleet.run_dir, log,
                                                 fleet.state.instances[1].pid)
    finally:
        await flying.close_fleet_checked(fleet)
    assert proc.returncode == 3, err[-3000:]
    summary = last_json(out)
    assert summary["outcome"] == "formed" and summary["formation_reached"], summary
    assert summary["lost_drones"] == [1] and summary["landed_per_drone"] == [True, False, True]
    assert "uav_1: not confirmed landed" in summary["error"] and "re-formed without it" in summary["error"]
    rec = read_flightlog(log)
    reform = next(e for e in rec.events if e["kind"] == "reform")
    cx, cy, r = reform["fall_zone_m"]
    assert r == 2.5 and reform["drone"] == 1
    assert np.hypot(cx, cy) < 0.5  # lost where it held its first slot
    change = next(e for e in rec.events if e["kind"] == "formation" and e["t_s"] >= reform["t_s"]
                  and e["formation"] == 1)
    targets = np.asarray(change["targets_m"])
    others = [0, 2]
    np.testing.assert_allclose(targets[others], [[0.5, 4.0], [6.0, 4.0]])  # clear of the zone, nearest in total
    # The zone is on uav_0's way: the straight line from where it was to its new slot passes through it.
    at_change = int(np.searchsorted(rec.t_s, change["t_s"]))
    start = rec.pos_m[at_change][0]
    assert np.linalg.norm(start - [cx, cy]) > r
    assert segment_min_distance((start - [cx, cy])[None], (targets[0] - start)[None], 1.0)[0] < 0.5 * r
    # from the reform on, no other drone ever inside the fall zone, and the pair kept its separation
    after = rec.t_s >= reform["t_s"]
    d_zone = np.linalg.norm(rec.pos_m[after][:, others] - [cx, cy], axis=-1)
    assert d_zone.min() >= r, d_zone.min()
    pair = np.linalg.norm(rec.pos_m[after][:, 0] - rec.pos_m[after][:, 2], axis=-1)
    assert pair.min() >= m.safety.min_separation_m
    # and they reached their new slots, past the zone
    formed = next(e for e in rec.events if e["kind"] == "formed")
    at = int(np.searchsorted(rec.t_s, formed["t_s"]))
    assert np.linalg.norm(rec.pos_m[at - 1][others] - targets[others], axis=-1).max() < m.final_threshold_m
