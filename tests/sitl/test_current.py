"""The current swarm (``swarmctl.sitl.current``) and finding swarmctl's copters in /proc
(``swarmctl.sitl.processes.find_copters``): issue #15, "a remembered swarm"."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.mission import load_mission
from swarmctl.sitl import current
from swarmctl.sitl.launcher import FleetState, plan_fleet, write_state
from swarmctl.sitl.processes import PARENT_KEEPER, _copter_kind, _run_dir_of, find_copters

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = load_mission(REPO / "missions" / "triangle.yaml")


def _fleet(run_dir: Path) -> FleetState:
    return FleetState(str(run_dir), sys.executable, "surrogate copter (swarmctl)", 10.0, True, "m.yaml", "triangle",
                      (0.0, 0.0, 0.0), True, 999999, 0.0, ())


def test_the_state_dir_is_swarmctl_state_dir_else_xdg_else_home() -> None:
    assert current.state_dir({"SWARMCTL_STATE_DIR": "/s", "XDG_STATE_HOME": "/x"}) == Path("/s")
    assert current.state_dir({"XDG_STATE_HOME": "/x"}) == Path("/x/swarmctl")
    assert current.state_dir({"HOME": "/home/u"}) == Path("/home/u/.local/state/swarmctl")
    assert current.default_run_dir({"SWARMCTL_STATE_DIR": "/s"}) == Path("/s/sitl")
    assert current.current_path({"SWARMCTL_STATE_DIR": "/s"}) == Path("/s/current.json")


def test_the_tests_never_use_the_users_state_dir() -> None:
    assert not str(current.state_dir()).startswith(str(Path.home() / ".local"))


def test_record_read_and_clear(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert current.read_current() == (None, None)
    current.record_current(_fleet(a), detached=True)
    rec, problem = current.read_current()
    assert problem is None and rec is not None
    assert (Path(rec.run_dir), rec.mission_name, rec.detached, rec.sitl_up_pid) == (a, "triangle", True, os.getpid())
    assert not current.clear_current(b) and current.current_path().exists(), "another swarm's down keeps it"
    assert current.clear_current(a) and not current.current_path().exists()
    assert not current.clear_current(a), "clearing twice is no error"


def test_resolve_prefers_the_flag_then_the_current_swarm_then_the_default(tmp_path: Path) -> None:
    flag, cur = tmp_path / "flag", tmp_path / "cur"
    choice = current.resolve_run_dir(None)
    assert choice.source == "default" and choice.path == current.default_run_dir() and choice.flag() == ""
    assert "no current swarm is recorded" in choice.describe()
    write_state(cur, _fleet(cur))
    current.record_current(_fleet(cur), detached=True)
    choice = current.resolve_run_dir(None)
    assert (choice.source, choice.path, choice.flag()) == ("current", cur, f" --run-dir {cur}")
    assert choice.describe().startswith(f"run dir: {cur} (the current swarm, started by sitl-up at ")
    choice = current.resolve_run_dir(flag)
    assert (choice.source, choice.path, choice.notes) == ("--run-dir", flag, ())


def test_a_record_whose_state_file_is_gone_is_forgotten_with_a_note(tmp_path: Path) -> None:
    cur = tmp_path / "cur"
    current.record_current(_fleet(cur), detached=True)  # no state file written: the swarm is gone
    choice = current.resolve_run_dir(None)
    assert choice.source == "default"
    assert choice.notes == (f"the current swarm recorded by sitl-up (triangle, {cur}) is gone (the folder is gone); "
                            "forgetting it",)
    assert not current.current_path().exists()


@pytest.mark.parametrize("text", ["{", '{"run_dir": 3}', ""])
def test_an_unreadable_record_is_a_note_not_an_error(text: str) -> None:
    current.current_path().parent.mkdir(parents=True, exist_ok=True)
    current.current_path().write_text(text)
    rec, problem = current.read_current()
    assert rec is None and problem is not None and "is not one this swarmctl wrote; ignoring it" in problem
    choice = current.resolve_run_dir(None)
    assert choice.source == "default" and choice.notes == (problem,)
    assert current.current_path().exists(), "left for the next sitl-up to replace"


@given(st.lists(st.text(st.characters(codec="ascii", exclude_characters="\0,/"), min_size=1, max_size=12),
                min_size=1, max_size=4), st.booleans())
def test_the_run_dir_is_read_back_from_any_launch_command(parts: list[str], real: bool) -> None:
    # The /proc scan finds a copter's run dir from its argv: that must hold for whatever plan_fleet builds.
    run_dir = Path("/", *parts).absolute()
    plans = plan_fleet(TRIANGLE, run_dir, binary=Path("/opt/arducopter") if real else None)
    for p in plans:
        argv = (*PARENT_KEEPER, *p.argv) if real else p.argv
        assert _copter_kind(argv) == ("arducopter" if real else "surrogate")
        assert _run_dir_of(argv) == run_dir
    assert _copter_kind(("/opt/arducopter", "-I", "0")) is None, "only under swarmctl's parent-keeping shell"
    assert _copter_kind(("python", "-c", "pass")) is None


def test_find_copters_lists_a_running_surrogate_copter_with_its_run_dir(tmp_path: Path) -> None:
    run_dir = tmp_path / "elsewhere"
    argv = [sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "-I", "7", "--defaults",
            f"{run_dir}/uav_7/swarmctl.parm", "--serial0", "none", "--serial1", "none"]
    proc = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 5.0  # Popen returns before the kernel shows the new argv (processes.py)
        while not (found := [c for c in find_copters() if c.pid == proc.pid]) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(found) == 1
        (c,) = found
        assert (c.kind, c.instance, c.run_dir, c.pgid, c.has_state) == ("surrogate", 7, run_dir, proc.pid, False)
        lines = [ln for ln in current.swarms_elsewhere(tmp_path / "here") if f"pids {proc.pid}" in ln]
        assert lines == [f"1 surrogate copter from {run_dir}, whose state file is gone (pids {proc.pid}): stop them "
                         f"with `kill -TERM -- -{proc.pid}` if they are yours"]
        assert not [ln for ln in current.swarms_elsewhere(run_dir) if f"pids {proc.pid}" in ln], "not elsewhere"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # its own group (start_new_session): nothing else is in it
        proc.wait()
