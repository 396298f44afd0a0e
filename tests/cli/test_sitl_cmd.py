"""``swarmctl sitl-up / sitl-status / sitl-down``: CliRunner for flags and errors, the installed command in
subprocesses for detach -> status -> down and for Ctrl-C in the foreground."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from swarmctl_testing.flying import free_base_port
from typer.testing import CliRunner, Result

from swarmctl.cli.app import app
from swarmctl.sitl.launcher import (
    FleetState,
    InstanceState,
    pid_alive,
    proc_start_ticks,
    read_state,
    state_path,
    write_state,
)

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
    assert f"error: no SITL swarm is running in {tmp_path} (--run-dir: no state.json there)" in r.stderr
    assert f"`swarmctl sitl-up MISSION --surrogate --detach --run-dir {tmp_path}`" in r.stderr


# ------------------------------------------------------------------------------------------ the current swarm (#15, 2)
def _plain(*args: str) -> subprocess.CompletedProcess:
    """A swarmctl command in a subprocess with this test's state dir (``$SWARMCTL_STATE_DIR``, tests/conftest.py)."""
    return subprocess.run([*swarmctl(), *args], capture_output=True, text=True, env=dict(os.environ), timeout=90)


def test_no_swarm_is_one_message_and_exit_3_for_status_fly_eval_and_identify() -> None:
    # #15 problem 2: sitl-status said exit 3, fly exit 2. Nothing recorded, nothing in the default run dir.
    default = Path(os.environ["SWARMCTL_STATE_DIR"]) / "sitl"
    expected = f"error: no SITL swarm is running in {default} (the default run dir; no current swarm is recorded"
    for cmd in (["fly", str(TRIANGLE), "--policy", "greedy", "--yes"], ["eval", str(TRIANGLE), "--policy", "greedy",
                "--backend", "sitl"], ["sitl-identify", str(TRIANGLE), "--yes"], ["sitl-status"]):
        r = runner.invoke(app, cmd)
        assert r.exit_code == 3, (cmd, r.output)
        assert expected in r.stderr, (cmd, r.stderr)
        mission = "MISSION" if cmd[0] == "sitl-status" else str(TRIANGLE)
        assert f"start one with `swarmctl sitl-up {mission} --surrogate --detach`" in r.stderr, (cmd, r.stderr)
        assert "Traceback" not in r.output


def test_sitl_up_with_a_run_dir_is_the_current_swarm_for_status_fly_and_down(tmp_path: Path) -> None:
    # #15 problem 2: `sitl-up --run-dir D` said status/down find it; plain sitl-status then exited 3 and plain
    # sitl-down said "nothing to stop" while the copters kept running.
    from swarmctl.mission import load_mission
    from swarmctl.vehicles.swarm import endpoints

    run_dir = tmp_path / "swarm-d"
    up = _plain("sitl-up", str(TRIANGLE), *FAST, "--detach", "--run-dir", str(run_dir), "--base-port",
                str(free_base_port()))
    assert up.returncode == 0, up.stderr
    pids = [i.pid for i in read_state(run_dir).instances]
    try:
        st = _plain("sitl-status", "--json")
        assert st.returncode == 0, st.stderr
        report = json.loads(st.stdout)
        assert report["run_dir"] == str(run_dir) and report["run_dir_source"] == "current"
        assert f"run dir: {run_dir} (the current swarm, started by sitl-up at " in st.stderr
        eps = endpoints(load_mission(TRIANGLE), None)  # what fly, eval --backend sitl and sitl-identify call
        assert eps.run_dir == run_dir and eps.surrogate and any(str(run_dir) in n for n in eps.notes)
        assert "It is the current swarm" in up.stdout
        from swarmctl.sitl.current import current_path, read_current

        rec, problem = read_current()
        assert problem is None and rec is not None and Path(rec.run_dir) == run_dir and rec.n_drones == 3
        down = _plain("sitl-down")
        assert down.returncode == 0, down.stderr
        assert "stopped 3 instances of triangle" in down.stdout and f"run dir: {run_dir} (the current swarm" in down.stderr
        assert not any(pid_alive(p) for p in pids) and not current_path().exists(), "sitl-down forgets the swarm"
        again = _plain("sitl-status")
        assert again.returncode == 3 and "no current swarm is recorded" in again.stderr
    finally:
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)


def test_a_stale_current_swarm_is_forgotten_with_a_note(tmp_path: Path) -> None:
    from swarmctl.sitl.current import current_path, read_current, record_current

    gone_dir = tmp_path / "stopped"
    with victims(["true"]) as (gone,):
        gone.wait()
        _write_fleet(gone_dir, _record(gone.pid, pid_start_ticks=1))
    record_current(read_state(gone_dir), detached=True)
    # Its processes are dead: status says so and names the command that clears it; fly refuses plainly.
    st = runner.invoke(app, ["sitl-status", "--timeout-s", "0.2"])
    assert st.exit_code == 0, st.output
    assert f"1 of 1 instances are not running; `swarmctl sitl-down --run-dir {gone_dir}` clears the swarm" in st.stderr
    fly = runner.invoke(app, ["fly", str(TRIANGLE), "--policy", "greedy", "--yes"])
    assert fly.exit_code == 3
    assert f"error: the SITL swarm in {gone_dir} (the current swarm" in fly.stderr
    assert f"uav_0: pid {gone.pid} had already exited" in fly.stderr and f"`swarmctl sitl-down --run-dir {gone_dir}`" in fly.stderr
    # Its folder lost the state file (stopped behind swarmctl's back): the record is forgotten with a note.
    state_path(gone_dir).unlink()
    r = runner.invoke(app, ["sitl-status"])
    assert r.exit_code == 3
    assert f"note: the current swarm recorded by sitl-up (triangle, {gone_dir}) is gone (no state file there" in r.stderr
    assert read_current() == (None, None) and not current_path().exists()
    # A record that is not one swarmctl wrote is ignored, said so, and left for the next sitl-up to replace.
    current_path().write_text("{not json")
    r = runner.invoke(app, ["sitl-down"])
    assert r.exit_code == 0 and f"the current-swarm record {current_path()} is not one this swarmctl wrote" in r.stderr


def test_sitl_down_with_nothing_to_stop_names_the_swarms_running_elsewhere(tmp_path: Path) -> None:
    run_dir, empty = tmp_path / "running", tmp_path / "empty"
    up = _plain("sitl-up", str(TRIANGLE), *FAST, "--detach", "--run-dir", str(run_dir), "--base-port",
                str(free_base_port()))
    assert up.returncode == 0, up.stderr
    state = read_state(run_dir)
    pids = [i.pid for i in state.instances]
    try:
        r = runner.invoke(app, ["sitl-down", "--run-dir", str(empty)])
        assert r.exit_code == 0, r.output
        assert f"no SITL swarm in {empty} (--run-dir): no state.json there; nothing to stop" in r.stdout
        assert f"in {run_dir} (pids {', '.join(map(str, pids))}): `swarmctl sitl-status --run-dir {run_dir}`, " \
               f"`swarmctl sitl-down --run-dir {run_dir}`" in r.stdout
        # Without its state file sitl-down cannot stop them: it prints the kill of their process groups.
        state_path(run_dir).rename(run_dir / "state.json.aside")
        r = runner.invoke(app, ["sitl-down", "--run-dir", str(empty)])
        groups = " ".join(f"-{p}" for p in sorted(pids))  # each instance leads its own group
        assert f"3 surrogate copters from {run_dir}, whose state file is gone" in r.stdout
        assert f"`kill -TERM -- {groups}`" in r.stdout
        (run_dir / "state.json.aside").rename(state_path(run_dir))
        assert runner.invoke(app, ["sitl-down", "--run-dir", str(run_dir)]).exit_code == 0
    finally:
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)


def test_down_without_a_swarm_is_a_no_op(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path)])
    assert r.exit_code == 0 and "nothing to stop" in r.stdout


def test_bad_flags_exit_2(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-up", str(TRIANGLE), "--surrogate", "--binary", "/bin/true", "--run-dir", str(tmp_path)])
    assert r.exit_code == 2 and "--surrogate and --binary exclude each other" in r.stderr
    assert f"`swarmctl sitl-up {TRIANGLE} --surrogate`" in " ".join(r.stderr.split())  # the command to run instead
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
    # status and down find it without --run-dir; $XDG_STATE_HOME places it ($SWARMCTL_STATE_DIR would override)
    env = {**{k: v for k, v in os.environ.items() if k != "SWARMCTL_STATE_DIR"}, "XDG_STATE_HOME": str(tmp_path / "state")}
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
        table = runner.invoke(app, ["sitl-status"], env={"XDG_STATE_HOME": env["XDG_STATE_HOME"],
                                                          "SWARMCTL_STATE_DIR": None})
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
    from swarmctl.sitl.current import current_path, read_current

    proc, pids = _start_foreground(tmp_path, sigint_ignored)
    try:
        assert all(pid_alive(p) for p in pids)
        assert read_state(tmp_path).detached is False, "the state file exists in the foreground too (for fly)"
        rec, _ = read_current()
        assert rec is not None and Path(rec.run_dir) == tmp_path and not rec.detached, "fly finds it as current"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130 and "every instance" in err
        assert not any(pid_alive(p) for p in pids) and not state_path(tmp_path).exists()
        assert not current_path().exists(), "the stopped foreground swarm is forgotten"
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


# ------------------------------------------------------------------------------------------ sitl-down stops only its own
SURROGATE = (sys.executable, "-m", "swarmctl.sitl.surrogate_copter")


@contextlib.contextmanager
def victims(*argvs: list[str]) -> Iterator[list[subprocess.Popen]]:
    """Harmless processes, each in its own session, that sitl-down must not signal; killed here at the end."""
    procs = [subprocess.Popen(a, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for a in argvs]
    try:
        yield procs
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)  # its own group (start_new_session): nothing else is in it
            p.wait()


def _record(pid: int, drone_id: int = 0, **fields: object) -> InstanceState:
    values: dict = dict(drone_id=drone_id, sysid=drone_id + 1, pid=pid, pgid=pid, pid_start_ticks=proc_start_ticks(pid),
                        instance=drone_id, workdir="/w", log_path="/w/sitl.log", flight_port=14540 + drone_id,
                        status_port=14640 + drone_id, mavsdk_url="udpin://127.0.0.1:14540", pymavlink_url="x",
                        status_url="x", home=(0.0, 0.0, 0.0), argv=(*SURROGATE, "-I", str(drone_id)))
    return InstanceState(**{**values, **fields})


def _write_fleet(run_dir: Path, *instances: InstanceState) -> None:
    write_state(run_dir, FleetState(str(run_dir), sys.executable, "surrogate copter (swarmctl)", 10.0, True, None,
                                    "triangle", (0.0, 0.0, 0.0), True, 999999, 0.0, tuple(instances)))


def _assert_refused(r: Result, run_dir: Path, *fragments: str) -> None:
    assert r.exit_code == 3, r.output
    assert "Traceback" not in r.output
    for fragment in fragments:
        assert fragment in r.stderr, r.stderr
    assert state_path(run_dir).exists(), "the state file is kept for what was not stopped"


def test_sitl_down_refuses_a_pid_with_null_start_ticks(tmp_path: Path) -> None:
    with victims(["sleep", "60"]) as (victim,):
        _write_fleet(tmp_path, _record(victim.pid, pid_start_ticks=None))
        r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path), "--grace-s", "0.2"])
        _assert_refused(r, tmp_path, f"uav_0: the state file records no start time for pid {victim.pid}",
                        "not stopping it")
        time.sleep(0.2)
        assert victim.poll() is None and pid_alive(victim.pid), "the victim is still alive"


@pytest.mark.parametrize("recorded_argv", ["a-surrogate-argv", "the-victims-own-argv"])
def test_sitl_down_refuses_an_unrelated_process_with_its_correct_start_ticks(tmp_path: Path, recorded_argv: str) -> None:
    with victims(["sleep", "60"]) as (victim,):
        argv = ("sleep", "60") if recorded_argv == "the-victims-own-argv" else (*SURROGATE, "-I", "0")
        _write_fleet(tmp_path, _record(victim.pid, argv=argv))
        r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path), "--grace-s", "0.2"])
        _assert_refused(r, tmp_path, f"uav_0: pid {victim.pid} is not the SITL copter sitl-up started (argv sleep 60)"
                        "; not stopping it")
        time.sleep(0.2)
        assert victim.poll() is None and pid_alive(victim.pid), "the victim is still alive"


def test_sitl_down_refuses_a_foreign_process_group(tmp_path: Path) -> None:
    # The pid is a real (idle) surrogate copter with its true start time and argv; the recorded pgid is another
    # process's group. Neither may be signalled, and nothing says "stopped".
    copter_argv = [*SURROGATE, "-I", "0", "--serial0", "none"]
    with victims(copter_argv, ["sleep", "60"]) as (copter, bystander):
        _write_fleet(tmp_path, _record(copter.pid, pgid=bystander.pid, argv=tuple(copter_argv)))
        r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path), "--grace-s", "0.2"])
        _assert_refused(r, tmp_path, f"uav_0: the state file puts pid {copter.pid} in process group {bystander.pid}",
                        "not stopping it")
        assert "stopped\n" not in r.output and f"pid {copter.pid} stopped" not in r.output
        time.sleep(0.2)
        assert copter.poll() is None and bystander.poll() is None, "both victims are still alive"


def test_sitl_down_stops_what_verifies_and_names_what_it_left(tmp_path: Path) -> None:
    copter_argv = [*SURROGATE, "-I", "0", "--serial0", "none"]
    with victims(copter_argv, ["sleep", "60"], ["true"]) as (copter, victim, gone):
        gone.wait()
        _write_fleet(tmp_path, _record(copter.pid, argv=tuple(copter_argv)),
                     _record(victim.pid, drone_id=1, pid_start_ticks=None),
                     _record(gone.pid, drone_id=2, pid_start_ticks=12345))
        r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path), "--grace-s", "3"])
        _assert_refused(r, tmp_path, "sitl-down stopped 1 of the 3 instances", "left 1 alone",
                        f"uav_0: pid {copter.pid} stopped", f"uav_1: the state file records no start time for pid "
                        f"{victim.pid}", f"uav_2: pid {gone.pid} had already exited")
        assert copter.wait(5) is not None, "the verified copter was stopped"
        assert victim.poll() is None, "the unverified one is still alive"
        again = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path), "--grace-s", "0.2"])
        _assert_refused(again, tmp_path, f"uav_0: pid {copter.pid} had already exited")


def test_sitl_down_reports_exited_instances_as_such_and_succeeds(tmp_path: Path) -> None:
    with victims(["true"]) as (gone,):
        gone.wait()
        _write_fleet(tmp_path, _record(gone.pid, pid_start_ticks=1))
    r = runner.invoke(app, ["sitl-down", "--run-dir", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert f"uav_0: pid {gone.pid} had already exited" in r.stdout
    assert "stopped 0 instances of triangle (1 had already exited)" in r.stdout and not state_path(tmp_path).exists()


@pytest.mark.parametrize("cmd", [["sitl-down"], ["sitl-status"], ["sitl-up", str(TRIANGLE), *FAST],
                                 ["fly", str(TRIANGLE), "--policy", "greedy", "--dry-run"],
                                 ["sitl-identify", str(TRIANGLE), "--yes"]], ids=lambda c: c[0])
def test_random_bytes_in_the_state_file_are_a_plain_error(tmp_path: Path, cmd: list[str]) -> None:
    state_path(tmp_path).write_bytes(b"\xff\xfe\x00" + os.urandom(200))
    r = runner.invoke(app, [*cmd, "--run-dir", str(tmp_path)])
    assert r.exit_code == 3, r.output
    assert f"error: cannot read the SITL state file {state_path(tmp_path)}: it is not JSON" in r.stderr
    assert "Traceback" not in r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), "a user error, not a crash"


_RUN_DIR_COMMANDS = {
    "sitl-up": ["sitl-up", str(TRIANGLE), *FAST, "--run-dir"],
    "sitl-down": ["sitl-down", "--run-dir"],
    "sitl-status": ["sitl-status", "--run-dir"],
    "fly": ["fly", str(TRIANGLE), "--policy", "greedy", "--dry-run", "--run-dir"],
    "sitl-identify": ["sitl-identify", str(TRIANGLE), "--yes", "--run-dir"],
    "eval": ["eval", str(TRIANGLE), "--policy", "greedy", "--backend", "sitl", "--run-dir"],
    "train": ["train", str(TRIANGLE), "--episodes", "1", "--out"],
}


@pytest.mark.parametrize("under", [False, True], ids=["the-file", "a-path-under-it"])
@pytest.mark.parametrize("name", sorted(_RUN_DIR_COMMANDS))
def test_a_run_dir_that_is_a_file_is_a_plain_error(tmp_path: Path, name: str, under: bool) -> None:
    f = tmp_path / "not-a-dir"
    f.write_text("x")
    path = f / "sub" if under else f
    r = runner.invoke(app, [*_RUN_DIR_COMMANDS[name], str(path)])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and not isinstance(r.exception, OSError)
    assert (f"{path} cannot be created: {f} is not a directory" if under else f"{path} is a file, not a directory") \
        in r.stderr
    assert f.read_text() == "x" and not (tmp_path / "uav_0").exists()


def test_a_refused_sitl_up_keeps_the_running_current_swarm(tmp_path: Path) -> None:
    from swarmctl.sitl.current import read_current, record_current

    with victims([*SURROGATE, "-I", "0", "--serial0", "none", "--serial1", "none"]) as (copter,):
        inst = _record(copter.pid, argv=(*SURROGATE, "-I", "0", "--serial0", "none", "--serial1", "none"))
        _write_fleet(tmp_path, inst)
        record_current(read_state(tmp_path), detached=True)
        r = runner.invoke(app, ["sitl-up", str(TRIANGLE), *FAST, "--run-dir", str(tmp_path)])
        assert r.exit_code == 3 and f"a swarm from {tmp_path} is still running" in r.stderr, r.output
        assert f"`swarmctl sitl-down --run-dir {tmp_path}`" in r.stderr
        rec, _ = read_current()
        assert rec is not None and Path(rec.run_dir) == tmp_path, "the running swarm is still the current one"


def test_a_second_sitl_up_on_the_same_base_port_is_refused_and_leaks_nothing(tmp_path: Path) -> None:
    base = free_base_port()
    first, second = tmp_path / "first", tmp_path / "second"
    up = subprocess.run([*swarmctl(), "sitl-up", str(TRIANGLE), *FAST, "--detach", "--base-port", str(base),
                         "--run-dir", str(first)], capture_output=True, text=True, timeout=60)
    assert up.returncode == 0, up.stderr
    pids = [i.pid for i in read_state(first).instances]
    try:
        again = subprocess.run([*swarmctl(), "sitl-up", str(TRIANGLE), *FAST, "--detach", "--base-port", str(base),
                                "--run-dir", str(second)], capture_output=True, text=True, timeout=60)
        assert again.returncode == 3, again.stdout + again.stderr
        assert "ports in use, nothing was started" in again.stderr and "Traceback" not in again.stderr
        for i, pid in enumerate(pids):
            for port, link in ((base + i, "flight link"), (base + 100 + i, "status link")):
                assert (f"uav_{i}: udp 127.0.0.1:{port} ({link}) is in use: another vehicle already sends to it from "
                        f"pid {pid} (") in again.stderr, again.stderr
        assert f"run dir {first}" in again.stderr, "the owner's run dir, for sitl-down --run-dir"
        assert not state_path(second).exists() and not (second / "uav_0").exists(), "the second wrote nothing"
        same_dir = runner.invoke(app, ["sitl-up", str(TRIANGLE), *FAST, "--run-dir", str(first), "--base-port",
                                       str(free_base_port())])
        assert same_dir.exit_code == 3 and "is still running (3 of its 3 instances)" in same_dir.stderr
        # the first swarm is untouched
        assert [i.pid for i in read_state(first).instances] == pids and all(pid_alive(p) for p in pids)
        st = runner.invoke(app, ["sitl-status", "--json", "--run-dir", str(first)])
        assert st.exit_code == 0 and json.loads(st.stdout)["all_ready"] is True, st.output
        down = runner.invoke(app, ["sitl-down", "--run-dir", str(first)])
        assert down.exit_code == 0 and "stopped 3 instances of triangle" in down.stdout, down.output
        assert not any(pid_alive(p) for p in pids)
    finally:
        for p in pids:
            if pid_alive(p):
                os.killpg(p, signal.SIGKILL)
