"""Process identity (``swarmctl.sitl.processes``): a recorded instance is only signalled when its pid, start time,
process group and command line are the ones sitl-up started. Every test starts its own harmless processes and
checks afterwards that the ones that must not be signalled are still alive."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmctl.sitl import processes as P
from swarmctl.sitl.state import InstanceState

SURROGATE = (sys.executable, "-m", "swarmctl.sitl.surrogate_copter")


@contextlib.contextmanager
def started(*argvs: list[str], **popen: object) -> Iterator[list[subprocess.Popen]]:
    """Start each argv in its own session (unless ``popen`` says otherwise); kill whatever is left at the end."""
    procs = []
    kw = {"start_new_session": True, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, **popen}
    try:
        for argv in argvs:
            procs.append(subprocess.Popen(argv, **kw))  # type: ignore[call-overload]
        yield procs
    finally:
        for p in procs:
            if kw["start_new_session"]:  # its own group: take its children too (pgid = its pid, ours alone)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
            elif p.poll() is None:
                p.kill()
            p.wait()


def record(proc: subprocess.Popen, *, ticks: int | None | str = "real", pgid: int | None = None,
           argv: tuple[str, ...] | None = None, instance: int = 0) -> InstanceState:
    """An InstanceState for ``proc``; by default exactly what sitl-up would have recorded for it."""
    return InstanceState(
        drone_id=instance, sysid=instance + 1, pid=proc.pid, pgid=proc.pid if pgid is None else pgid,
        pid_start_ticks=P.proc_start_ticks(proc.pid) if ticks == "real" else ticks,  # type: ignore[arg-type]
        instance=instance, workdir="/w", log_path="/w/sitl.log", flight_port=1, status_port=2,
        mavsdk_url="udpin://127.0.0.1:1", pymavlink_url="udpin:127.0.0.1:1", status_url="udpin:127.0.0.1:2",
        home=(0.0, 0.0, 0.0), argv=tuple(proc.args) if argv is None else argv,
    )


def idle_surrogate(instance: int = 0) -> list[str]:
    return [*SURROGATE, "-I", str(instance), "--serial0", "none"]


def test_a_surrogate_sitl_up_would_have_started_is_ours() -> None:
    with started(idle_surrogate(3)) as (copter,):
        check = P.check_instance(record(copter, instance=3), surrogate=True, binary=sys.executable)
        assert check.verdict == "ours", check.detail


def test_a_real_instance_is_checked_with_its_parent_keeping_shell(tmp_path: Path) -> None:
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\nexec sleep 60\n")
    exe.chmod(0o755)
    argv = (str(exe), "-I", "2", "--model", "quad")
    with started([*P.PARENT_KEEPER, *argv]) as (shell,):
        inst = record(shell, argv=argv, instance=2)
        assert P.check_instance(inst, surrogate=False, binary=str(exe)).verdict == "ours"
        other = P.check_instance(inst, surrogate=False, binary="/elsewhere/arducopter")
        assert other.verdict == "foreign" and "is not the SITL copter sitl-up started" in other.detail
        assert P.check_instance(inst, surrogate=True, binary=str(exe)).verdict == "foreign", \
            "a real instance is not a surrogate"


@pytest.mark.parametrize("ticks", [None, -1], ids=["no-ticks", "wrong-ticks"])
def test_start_time_missing_or_different_is_foreign(ticks: int | None) -> None:
    with started(idle_surrogate()) as (copter,):
        real = P.proc_start_ticks(copter.pid)
        assert real is not None
        inst = record(copter, ticks=None if ticks is None else real + 1)
        check = P.check_instance(inst, surrogate=True, binary=sys.executable)
        assert check.verdict == "foreign" and check.detail.startswith("uav_0: ")
        assert ("records no start time" if ticks is None else f"started at tick {real}") in check.detail


@pytest.mark.parametrize("recorded", ["surrogate-argv", "its-own-argv"])
def test_an_unrelated_process_with_correct_ticks_is_foreign(recorded: str) -> None:
    # Its own argv recorded verbatim still does not make `sleep` a SITL copter.
    with started(["sleep", "60"]) as (victim,):
        argv = (*SURROGATE, "-I", "0") if recorded == "surrogate-argv" else None
        check = P.check_instance(record(victim, argv=argv), surrogate=True, binary=sys.executable)
        assert check.verdict == "foreign"
        assert "is not the SITL copter sitl-up started (argv sleep 60)" in check.detail
        result = P.stop_instances([record(victim, argv=argv)], surrogate=True, binary=sys.executable, grace_s=0.2)
        assert result.refused and not result.stopped and not result.complete
        assert victim.poll() is None, "never signalled"


def test_a_foreign_process_group_is_foreign() -> None:
    with started(idle_surrogate(), ["sleep", "60"]) as (copter, bystander):
        inst = record(copter, pgid=bystander.pid)
        check = P.check_instance(inst, surrogate=True, binary=sys.executable)
        assert check.verdict == "foreign" and f"in process group {bystander.pid}" in check.detail
        result = P.stop_instances([inst], surrogate=True, binary=sys.executable, grace_s=0.2)
        assert [c.inst for c in result.refused] == [inst]
        time.sleep(0.2)
        assert copter.poll() is None and bystander.poll() is None, "neither the pid nor the named group was signalled"


def test_a_pid_that_does_not_lead_its_own_group_is_foreign() -> None:
    # A surrogate started by a shell that leads the group: right argv and ticks, but pgid != pid.
    with started(["/bin/sh", "-c", " ".join(idle_surrogate()) + " & wait"]) as (leader,):
        end = time.monotonic() + 10
        while len(P.group_members(leader.pid)) < 2 and time.monotonic() < end:
            time.sleep(0.02)
        member = next(p for p in P.group_members(leader.pid) if p != leader.pid)
        inst = InstanceState(**{**record(leader).__dict__, "pid": member, "pgid": member,
                                "pid_start_ticks": P.proc_start_ticks(member), "argv": tuple(idle_surrogate())})
        check = P.check_instance(inst, surrogate=True, binary=sys.executable)
        assert check.verdict == "foreign" and f"is in process group {leader.pid}" in check.detail, check.detail
        P.stop_instances([inst], surrogate=True, binary=sys.executable, grace_s=0.2)
        assert P.pid_alive(member) and leader.poll() is None, "neither was signalled"


def test_exited_is_reported_not_refused() -> None:
    with started(["true"]) as (gone,):
        inst = record(gone)
        gone.wait()
    check = P.check_instance(inst, surrogate=True, binary=sys.executable)
    assert check.verdict == "exited" and check.detail == f"uav_0: pid {gone.pid} had already exited"
    result = P.stop_instances([inst], surrogate=True, binary=sys.executable, grace_s=0.2)
    assert result.complete and result.exited and result.notes == [check.detail]


def test_an_exited_leader_with_processes_left_in_its_group_is_not_signalled() -> None:
    with started(["/bin/sh", "-c", "sleep 60 </dev/null >/dev/null & echo started; read x"], stdin=subprocess.PIPE,
                 stdout=subprocess.PIPE) as (leader,):
        assert leader.stdout is not None and leader.stdout.readline() == b"started\n"
        inst = record(leader, argv=tuple(idle_surrogate()))
        leader.communicate(b"\n", timeout=5)  # the leader exits; its `sleep` stays in the group
        (left,) = P.group_members(inst.pgid)
        check = P.check_instance(inst, surrogate=True, binary=sys.executable)
        assert check.verdict == "foreign" and f"still has processes {left}" in check.detail
        P.stop_instances([inst], surrogate=True, binary=sys.executable, grace_s=0.2)
        assert P.pid_alive(left), "the process left in the group was not signalled"


def test_stop_instances_stops_the_verified_and_leaves_the_rest() -> None:
    with started(idle_surrogate(0), ["sleep", "60"]) as (copter, victim):
        mine, stranger = record(copter), record(victim, argv=(*SURROGATE, "-I", "1"), instance=1)
        result = P.stop_instances([mine, stranger], surrogate=True, binary=sys.executable, grace_s=5)
        assert result.stopped == [mine] and [c.inst for c in result.refused] == [stranger]
        assert copter.wait(5) is not None and victim.poll() is None
        assert f"uav_0: pid {copter.pid} stopped" in result.notes
        assert any(n.startswith("uav_1: ") and n.endswith("not stopping it") for n in result.notes)


def test_a_process_that_ignores_sigterm_is_killed_after_the_grace_period(tmp_path: Path) -> None:
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\ntrap '' TERM\nwhile :; do sleep 0.1; done\n")
    exe.chmod(0o755)
    argv = (str(exe), "-I", "0")
    with started([*P.PARENT_KEEPER, *argv]) as (shell,):
        time.sleep(0.2)  # the trap is set
        result = P.stop_instances([record(shell, argv=argv)], surrogate=False, binary=str(exe), grace_s=0.5)
        assert result.notes == [f"uav_0: pid {shell.pid} ignored SIGTERM for 0.5 s, killed"]
        assert not P.group_alive(shell.pid)
