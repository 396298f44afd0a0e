"""``swarmctl sitl-identify``: CliRunner for flags, errors and fitting a step log; end to end (slow) against a
surrogate-copter swarm started by ``sitl-up --surrogate --detach``, whose dynamics are known."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from swarmctl_testing import flying
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.mission import load_mission
from swarmctl.sim.dynamics import DynamicsParams, make_stepper
from swarmctl.sim.identify import StepRecord
from swarmctl.sitl.launcher import (
    FleetState,
    InstanceState,
    pid_alive,
    proc_start_ticks,
    read_state,
    write_state,
)
from swarmctl.vehicles.step_response import default_plan, write_step_log

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"
runner = CliRunner()


def swarmctl() -> list[str]:
    exe = Path(sys.executable).parent / "swarmctl"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "swarmctl"]


def write_mission(tmp_path: Path, name: str, dynamics: dict) -> Path:
    """The triangle with a roomier arena (steps of 3+ m/s fit) and the given dynamics block."""
    raw = yaml.safe_load(TRIANGLE.read_text())
    raw["name"] = name
    raw["arena"] = {"x_min_m": -20.0, "x_max_m": 20.0, "y_min_m": -20.0, "y_max_m": 20.0}
    raw["dynamics"] = dynamics
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def fitted_block(stdout: str) -> dict:
    """The ``dynamics:`` block the command printed last."""
    text = stdout[stdout.rindex("dynamics:\n"):]
    return yaml.safe_load(text)["dynamics"]


def synthetic_log(tmp_path: Path, true: DynamicsParams, drones: int = 3) -> Path:
    """A step log as ``run_step_test`` writes it, from the surrogate's stepper for ``true`` (its model,
    acceleration state and delay line kept across periods; exact, no noise)."""
    plan = default_plan(1.3 * true.max_speed_m_s, 2.1, true.control_period_s)
    records = []
    for d in range(drones):
        pos, vel = np.zeros((1, 2)), np.zeros((1, 2))
        stepper = make_stepper(true, (1,))
        cmd_t, cmd, t, v = [], [], [0.0], [(0.0, 0.0)]
        k = 0
        for row in [np.zeros(2)] * 5 + [r for r in plan.steps_m_s for _ in range(plan.periods_per_step)]:
            cmd_t.append(k * true.control_period_s)
            cmd.append(row)
            stepper.step(pos, vel, np.asarray(row, dtype=np.float64)[None])
            k += 1
            t.append(k * true.control_period_s)
            v.append(tuple(vel[0]))
        records.append(StepRecord(d, np.array(cmd_t), np.array(cmd), np.array(t), np.array(v)))
    return write_step_log(tmp_path / "steps.jsonl", records, plan, {"mission": "synthetic", "timing": "vehicle"})


def test_help_lists_every_option() -> None:
    r = runner.invoke(app, ["sitl-identify", "--help"])
    assert r.exit_code == 0
    for opt in ("--run-dir", "--speed-m-s", "--step-s", "--yes", "--out", "--log", "--from-log"):
        assert opt in r.stdout


def test_no_swarm_is_exit_3_naming_the_run_dir_with_the_sitl_up_hint(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-identify", str(TRIANGLE), "--run-dir", str(tmp_path), "--yes"])
    assert r.exit_code == 3, r.output
    assert f"error: no SITL swarm is running in {tmp_path}" in r.stderr
    assert f"swarmctl sitl-up {TRIANGLE} --surrogate --detach --run-dir {tmp_path}" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_step_test_that_leaves_the_geofence_is_refused_before_connecting(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-identify", str(TRIANGLE), "--run-dir", str(tmp_path), "--speed-m-s", "6",
                            "--step-s", "3", "--yes"])
    assert r.exit_code == 2, r.output
    assert "the step test reaches 18.0 m east of the starts (6 m/s for 3 s)" in r.stderr
    assert "lower --speed-m-s or --step-s" in r.stderr


def test_without_yes_a_no_arms_nothing(tmp_path: Path) -> None:
    # A state file for a fleet that runs (surrogate copters the checks verify as sitl-up's) but has no links: the
    # command must ask before it connects to anything. (A fleet whose copters are gone is refused before that.)
    argvs = [(sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "-I", str(i), "--serial0", "none", "--serial1",
              "none") for i in range(3)]
    procs = [subprocess.Popen(a, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for a in argvs]
    try:
        instances = [InstanceState(i, i + 1, p.pid, p.pid, proc_start_ticks(p.pid), i, str(tmp_path),
                                   str(tmp_path / "log"), 1, 2, f"udpin://127.0.0.1:{40000 + i}", "x", "x",
                                   (0.0, 0.0, 0.0), a) for i, (p, a) in enumerate(zip(procs, argvs, strict=True))]
        write_state(tmp_path, FleetState(str(tmp_path), "surrogate", "v", 5.0, True, str(TRIANGLE), "triangle",
                                         (0.0, 0.0, 0.0), True, 999999, 0.0, tuple(instances)))
        r = runner.invoke(app, ["sitl-identify", str(TRIANGLE), "--run-dir", str(tmp_path)], input="n\n")
    finally:
        for p in procs:
            os.killpg(p.pid, signal.SIGKILL)  # its own group (start_new_session): nothing else is in it
            p.wait()
    assert r.exit_code == 1, r.output
    assert "arm and fly 3 drones?" in r.stdout and "12 steps of 2.1 s at up to 2 m/s" in r.stdout  # the clamp
    assert "error: not confirmed: nothing armed" in r.stderr and "--yes" in r.stderr


def test_fitting_a_step_log_recovers_its_constants_and_writes_the_mission(tmp_path: Path) -> None:
    true = DynamicsParams(2.6, 4.5, 0.45, 4, 0.3, "guided", 0.15)  # the mission's model, with a delay
    log = synthetic_log(tmp_path, true)
    out = tmp_path / "fitted.yaml"
    r = runner.invoke(app, ["sitl-identify", str(TRIANGLE), "--from-log", str(log), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "velocity fit error" in r.stdout and "uav_2" in r.stdout and "before" in r.stdout
    got = fitted_block(r.stdout)
    assert got["max_speed_m_s"] == pytest.approx(2.6, rel=0.01)
    assert got["max_accel_m_s2"] == pytest.approx(4.5, rel=0.01)
    assert got["time_constant_s"] == pytest.approx(0.45, rel=0.01)
    assert got["delay_s"] == pytest.approx(0.15, abs=0.3 / 4)  # to within one substep (tests/sim/test_identify.py)
    assert got["model"] == "guided" and got["substeps"] == 4
    m = re.search(r"RMS velocity error (\d+\.\d+) -> (\d+\.\d+) m/s", r.stdout)
    assert m and float(m.group(2)) < 0.01 < float(m.group(1))
    fitted = load_mission(out)
    assert fitted.dynamics.max_speed_m_s == got["max_speed_m_s"]
    assert fitted.dynamics.time_constant_s == got["time_constant_s"]
    assert fitted.dynamics.delay_s == got["delay_s"]
    assert fitted.formation == load_mission(TRIANGLE).formation


def test_a_log_with_another_drone_count_is_exit_2(tmp_path: Path) -> None:
    log = synthetic_log(tmp_path, DynamicsParams(2.0, 3.0, 0.35, 4, 0.3), drones=2)
    r = runner.invoke(app, ["sitl-identify", str(TRIANGLE), "--from-log", str(log)])
    assert r.exit_code == 2
    assert f"step log {log} has 2 drones but mission 'triangle' has 3" in r.stderr


def test_an_out_path_in_a_missing_folder_is_exit_2(tmp_path: Path) -> None:
    log = synthetic_log(tmp_path, DynamicsParams(2.0, 3.0, 0.35, 4, 0.3))
    r = runner.invoke(app, ["sitl-identify", str(TRIANGLE), "--from-log", str(log), "--out",
                            str(tmp_path / "nope" / "fitted.yaml")])
    assert r.exit_code == 2 and "folder" in r.stderr and "does not exist" in r.stderr


@pytest.mark.slow
def test_end_to_end_the_fit_recovers_the_surrogate_copters_dynamics(tmp_path: Path) -> None:
    # The fleet flies with known, non-default dynamics (the surrogate copter moves with step_dynamics); the
    # identification starts from the defaults and must find the fleet's constants. 12 substeps keep the
    # surrogate's integration tick (and so its telemetry's time resolution) at 25 ms; speedup 5 leaves a
    # shared 2-core machine time to keep up.
    truth = {"max_speed_m_s": 2.5, "max_accel_m_s2": 4.0, "time_constant_s": 0.5, "delay_s": 0.2, "substeps": 12}
    fleet_mission = write_mission(tmp_path, "identify-truth", truth)
    start_mission = write_mission(tmp_path, "identify-start", {"substeps": 12})
    run_dir = tmp_path / "sitl"
    up = subprocess.run(
        [*swarmctl(), "sitl-up", str(fleet_mission), "--surrogate", "--detach", "--speedup", "5", "--boot-delay-s",
         "4", "--timeout-s", "60", "--run-dir", str(run_dir), "--base-port", str(flying.free_base_port())],
        capture_output=True, text=True, timeout=120,
    )
    assert up.returncode == 0, up.stderr
    pids = [i.pid for i in read_state(run_dir).instances]
    try:
        r = subprocess.run(
            [*swarmctl(), "sitl-identify", str(start_mission), "--run-dir", str(run_dir), "--yes", "--speed-m-s",
             "3.2", "--log", str(tmp_path / "steps.jsonl"), "--out", str(tmp_path / "fitted.yaml")],
            capture_output=True, text=True, timeout=240,
        )
        assert r.returncode == 0, r.stdout + r.stderr
        assert "timing: each sample's own vehicle time" in r.stdout
        got = fitted_block(r.stdout)
        assert got["max_speed_m_s"] == pytest.approx(2.5, rel=0.03), r.stdout
        assert got["max_accel_m_s2"] == pytest.approx(4.0, rel=0.10), r.stdout
        assert got["time_constant_s"] == pytest.approx(0.5, rel=0.05), r.stdout
        # The copter's own delay, plus what the link and its telemetry timing add (tens of ms at speedup 5).
        assert 0.2 - 0.025 <= got["delay_s"] <= 0.2 + 0.1, r.stdout
        m = re.search(r"RMS velocity error (\d+\.\d+) -> (\d+\.\d+) m/s", r.stdout)
        assert m and float(m.group(2)) < 0.5 * float(m.group(1)), r.stdout
        assert load_mission(tmp_path / "fitted.yaml").dynamics.max_accel_m_s2 == got["max_accel_m_s2"]
        # The drones landed and disarmed at the end (the fleet is still running, on the ground).
        st = subprocess.run([*swarmctl(), "sitl-status", "--json", "--run-dir", str(run_dir)],
                            capture_output=True, text=True, timeout=60)
        assert st.returncode == 0, st.stderr
        assert [i["armed"] for i in json.loads(st.stdout)["instances"]] == [False, False, False]
    finally:
        down = subprocess.run([*swarmctl(), "sitl-down", "--run-dir", str(run_dir)], capture_output=True, text=True,
                              timeout=60)
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)
    assert down.returncode == 0, down.stderr
    assert not any(pid_alive(p) for p in pids), "no surrogate copter is left running"


@pytest.mark.slow
def test_sigterm_mid_test_lands_every_drone_and_exits_130(tmp_path: Path) -> None:
    import time

    run_dir = tmp_path / "sitl"
    up = subprocess.run(
        [*swarmctl(), "sitl-up", str(TRIANGLE), "--surrogate", "--detach", "--speedup", "5", "--boot-delay-s", "4",
         "--timeout-s", "60", "--run-dir", str(run_dir), "--base-port", str(flying.free_base_port())],
        capture_output=True, text=True, timeout=120,
    )
    assert up.returncode == 0, up.stderr
    pids = [i.pid for i in read_state(run_dir).instances]
    proc = None
    try:
        proc = subprocess.Popen([*swarmctl(), "sitl-identify", str(TRIANGLE), "--run-dir", str(run_dir), "--yes"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        log = run_dir / "uav_0" / "sitl.log"
        end = time.monotonic() + 90
        while "armed in" not in log.read_text() and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.2)
        assert "armed in" in log.read_text(), "the step test never armed"
        time.sleep(2.0)  # airborne, somewhere in the transit or the steps
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, out + err
        assert "interrupted: the step test was stopped and the drones told to land" in err
        st = subprocess.run([*swarmctl(), "sitl-status", "--json", "--run-dir", str(run_dir)],
                            capture_output=True, text=True, timeout=60)
        assert [i["armed"] for i in json.loads(st.stdout)["instances"]] == [False, False, False], st.stdout
        for i in range(3):
            assert "mode LAND" in (run_dir / f"uav_{i}" / "sitl.log").read_text()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        subprocess.run([*swarmctl(), "sitl-down", "--run-dir", str(run_dir)], capture_output=True, timeout=60)
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)
    assert not any(pid_alive(p) for p in pids)


@pytest.mark.sitl
@pytest.mark.skipif(not os.environ.get("SWARMCTL_SITL_BINARY"), reason="SWARMCTL_SITL_BINARY is not set")
def test_real_arducopter_swarm_is_identified(tmp_path: Path) -> None:
    # ArduCopter's GUIDED loop is not the surrogate's model, so there are no true constants to compare with:
    # the command must finish, use vehicle time, constrain all three constants and improve on the defaults.
    import random

    run_dir = tmp_path / "sitl"
    up = subprocess.run(
        [*swarmctl(), "sitl-up", str(TRIANGLE), "--binary", os.environ["SWARMCTL_SITL_BINARY"], "--detach",
         "--speedup", "2", "--timeout-s", "240", "--run-dir", str(run_dir), "--base-port",
         str(flying.free_base_port()), "--instance-base", str(random.randrange(10, 60))],
        capture_output=True, text=True, timeout=300,
    )
    assert up.returncode == 0, up.stderr
    pids = [i.pid for i in read_state(run_dir).instances]
    try:
        r = subprocess.run([*swarmctl(), "sitl-identify", str(TRIANGLE), "--run-dir", str(run_dir), "--yes",
                            "--log", str(tmp_path / "steps.jsonl")], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "timing: each sample's own vehicle time" in r.stdout
        m = re.search(r"RMS velocity error (\d+\.\d+) -> (\d+\.\d+) m/s", r.stdout)
        assert m and float(m.group(2)) <= float(m.group(1)), r.stdout
        # Seen on ArduCopter 4.7.0-dev: GUIDED velocity targets are not capped at WPNAV_SPEED, so the default
        # steps (the flight's clamp, 2 m/s; 1.25 x that before) never saturate and the speed cap can't be
        # measured. The lag and the acceleration limit must be; the speed cap may only be reported as unmeasured,
        # never as a fitted value below what the copter was seen to fly (the step speed, within the 2 % that
        # `excited` allows).
        for constant in ("max_accel_m_s2", "time_constant_s"):
            assert f"{constant} is not constrained" not in r.stdout, r.stdout
        got = fitted_block(r.stdout)
        assert 0.3 < got["max_accel_m_s2"] < 30 and got["time_constant_s"] < 3
        if "max_speed_m_s is not constrained" in r.stdout:
            step_m_s = float(re.search(r"at up to (\d+(?:\.\d+)?) m/s", r.stdout).group(1))  # type: ignore[union-attr]
            assert step_m_s == 2.0  # the triangle's clamp, safety.max_speed_m_s
            assert got["max_speed_m_s"] >= 0.98 * step_m_s
        else:
            assert 0.5 < got["max_speed_m_s"] < 4.0
    finally:
        subprocess.run([*swarmctl(), "sitl-down", "--run-dir", str(run_dir)], capture_output=True, timeout=60)
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)
    assert not any(pid_alive(p) for p in pids)
