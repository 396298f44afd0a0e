"""``swarmctl sitl-up / sitl-status / sitl-down``: CliRunner for flags and errors, the installed command in
subprocesses for detach -> status -> down and for Ctrl-C in the foreground."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from swarmctl_testing.flying import free_base_port
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.sitl.launcher import pid_alive, read_state, state_path

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"
runner = CliRunner()


def swarmctl() -> list[str]:
    exe = Path(sys.executable).parent / "swarmctl"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "swarmctl"]


FAST = ["--surrogate", "--speedup", "10", "--boot-delay-s", "3", "--timeout-s", "30"]


@pytest.mark.parametrize("cmd", ["sitl-up", "sitl-status", "sitl-down"])
def test_help(cmd: str) -> None:
    r = runner.invoke(app, [cmd, "--help"])
    assert r.exit_code == 0 and "--run-dir" in r.output


def test_status_without_a_swarm_is_exit_3(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-status", "--run-dir", str(tmp_path)])
    assert r.exit_code == 3
    assert f"error: no SITL swarm state in {tmp_path}" in r.stderr and "sitl-up MISSION --detach" in r.stderr


def test_down_without_a_swarm_is_a_no_op(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path)])
    assert r.exit_code == 0 and "nothing to stop" in r.stdout


def test_bad_flags_exit_2(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-up", str(TRIANGLE), "--surrogate", "--binary", "/bin/true", "--run-dir", str(tmp_path)])
    assert r.exit_code == 2 and "--surrogate and --binary exclude each other" in r.stderr
    r = runner.invoke(app, ["sitl-up", str(TRIANGLE), "--surrogate", "--gcs", "tcp://x:1", "--run-dir", str(tmp_path)])
    assert r.exit_code == 2 and "--gcs 'tcp://x:1' is not a UDP address" in r.stderr
    r = runner.invoke(app, ["sitl-up", str(tmp_path / "nope.yaml"), "--surrogate", "--run-dir", str(tmp_path)])
    assert r.exit_code == 2


def test_port_in_use_is_exit_3_naming_drone_and_port(tmp_path: Path) -> None:
    base = free_base_port()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", base + 2))
    try:
        r = runner.invoke(app, ["sitl-up", str(TRIANGLE), *FAST, "--run-dir", str(tmp_path), "--base-port", str(base)])
    finally:
        blocker.close()
    assert r.exit_code == 3
    assert f"uav_2: udp 127.0.0.1:{base + 2} (flight link) is in use" in r.stderr and "Traceback" not in r.stderr
    assert not state_path(tmp_path).exists() and not (tmp_path / "uav_0" / "sitl.log").exists()


def test_detach_then_status_then_down_in_separate_processes(tmp_path: Path) -> None:
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}  # status and down find it without --run-dir
    base = free_base_port()
    up = subprocess.run([*swarmctl(), "sitl-up", str(TRIANGLE), *FAST, "--detach", "--base-port", str(base)],
                        capture_output=True, text=True, env=env, timeout=60)
    assert up.returncode == 0, up.stderr
    run_dir = tmp_path / "state" / "swarmctl" / "sitl"
    state = read_state(run_dir)
    pids = [i.pid for i in state.instances]
    try:
        assert "ready: 3 surrogate copters detached" in up.stdout
        assert f"udpin://127.0.0.1:{base + 1}" in up.stdout
        assert all(pid_alive(p) for p in pids), "sitl-up returned and the copters kept running"
        st = subprocess.run([*swarmctl(), "sitl-status", "--json"], capture_output=True, text=True, env=env, timeout=60)
        assert st.returncode == 0, st.stderr
        report = json.loads(st.stdout)
        assert report["all_ready"] is True and report["surrogate"] is True
        starts = [(0.0, 0.0), (0.0, -3.0), (0.0, 3.0)]
        for inst, (x, y), pid in zip(report["instances"], starts, pids, strict=True):
            assert {"drone_id", "pid", "alive", "ready", "sysid", "mode", "armed", "pos_m"} <= set(inst)
            assert inst["pid"] == pid and inst["alive"] and inst["ready"] and inst["sysid"] == inst["drone_id"] + 1
            assert inst["mode"] == "STABILIZE" and inst["armed"] is False
            assert abs(inst["pos_m"][0] - x) < 0.05 and abs(inst["pos_m"][1] - y) < 0.05
        table = runner.invoke(app, ["sitl-status"], env={"XDG_STATE_HOME": env["XDG_STATE_HOME"]})
        assert table.exit_code == 0 and "uav_2" in table.stdout and "STABILIZE" in table.stdout
        down = subprocess.run([*swarmctl(), "sitl-down"], capture_output=True, text=True, env=env, timeout=60)
        assert down.returncode == 0, down.stderr
        assert "stopped 3 instances of triangle" in down.stdout
        assert not any(pid_alive(p) for p in pids), "sitl-down leaves no process behind"
        assert not state_path(run_dir).exists()
    finally:
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)


def _start_foreground(tmp_path: Path, sigint_ignored: bool = False) -> tuple[subprocess.Popen, list[int]]:
    proc = subprocess.Popen(
        [*swarmctl(), "sitl-up", str(TRIANGLE), *FAST, "--run-dir", str(tmp_path), "--base-port", str(free_base_port())],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # A non-interactive shell starts background commands with SIGINT ignored (e.g. `.ci/run &`).
        preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None,
    )
    end = time.monotonic() + 60
    lines = []
    while time.monotonic() < end:
        line = proc.stdout.readline()
        lines.append(line)
        if "Ctrl-C stops them" in line:
            return proc, [i.pid for i in read_state(tmp_path).instances]
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"sitl-up never became ready: {lines} {proc.stderr.read()}")


@pytest.mark.parametrize("sigint_ignored", [False, True], ids=["sigint-default", "sigint-inherited-ignored"])
def test_foreground_ctrl_c_tears_everything_down(tmp_path: Path, sigint_ignored: bool) -> None:
    proc, pids = _start_foreground(tmp_path, sigint_ignored)
    try:
        assert all(pid_alive(p) for p in pids)
        assert read_state(tmp_path).detached is False, "the state file exists in the foreground too (for fly)"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130 and "every instance" in err
        assert not any(pid_alive(p) for p in pids) and not state_path(tmp_path).exists()
    finally:  # a failed test leaves nothing running
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)


@pytest.mark.slow
def test_foreground_ends_quietly_when_sitl_down_stops_it(tmp_path: Path) -> None:
    proc, pids = _start_foreground(tmp_path)
    r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path)])
    assert r.exit_code == 0, r.output
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "stopped by sitl-down" in out
    assert not any(pid_alive(p) for p in pids)
