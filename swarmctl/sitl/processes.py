"""The processes of a swarm: is a recorded pid still the instance ``sitl-up`` started, and stopping the ones that are.

Nothing here signals a process it has not verified. ``check_instance`` compares, for one ``InstanceState``
of the state file, what ``/proc`` says about the pid with what ``sitl-up`` recorded when it started it:

- the pid exists and is not a zombie (otherwise: *exited*, which is no error);
- its start time (``/proc/PID/stat`` field 22) equals ``pid_start_ticks``; a missing start time is a mismatch;
- it leads its own session and process group (``sitl-up`` starts every instance with ``start_new_session``),
  and that group is the recorded ``pgid``;
- its command line (``/proc/PID/cmdline``) is the one ``sitl-up`` launched, and that is a SITL copter: the
  recorded binary with ``-I N`` under the parent-keeping shell, or ``python -m swarmctl.sitl.surrogate_copter
  -I N``.

Any mismatch makes the instance *foreign*: it is reported, naming the drone, and never signalled.
``stop_instances`` stops the verified ones (SIGTERM to the group, SIGKILL after a grace period) and reports
what happened to each. Linux only (``/proc``), as is ArduPilot SITL.
"""

from __future__ import annotations

import os
import shlex
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from swarmctl.sitl.state import STATE_NAME, FleetState, InstanceState

TERM_GRACE_S = 5.0
KILL_WAIT_S = 2.0
# ArduPilot's SITL exits when its parent process is gone (SITL_State::_fdm_input_step: "make sure we die if our
# parent dies", kill(parent_pid, 0) on every physics step). A detached swarm outlives sitl-up, so each real
# instance runs under a /bin/sh that stays its parent and exits with the binary's status (128 + N if signal N
# killed it). The shell leads the instance's process group; sitl-down signals the whole group.
PARENT_KEEPER = ("/bin/sh", "-c", '"$@"; exit $?', "swarmctl-sitl-parent")
SURROGATE_MODULE = "swarmctl.sitl.surrogate_copter"


# ---------------------------------------------------------------------------------------------- /proc
@dataclass(frozen=True)
class ProcStat:
    """The fields of ``/proc/PID/stat`` this module reads."""

    state: str
    pgid: int
    sid: int
    start_ticks: int
    """Field 22, ``starttime``: clock ticks after boot."""

    @property
    def alive(self) -> bool:
        return self.state not in ("Z", "X")


def proc_stat(pid: int) -> ProcStat | None:
    """``/proc/PID/stat`` of ``pid``, None if there is no such process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (OSError, ValueError):
        return None
    # The command name (field 2) is in parentheses and may hold spaces and ')': split after the last ')'.
    fields = stat.rsplit(")", 1)[1].split()
    return ProcStat(state=fields[0], pgid=int(fields[2]), sid=int(fields[3]), start_ticks=int(fields[19]))


def proc_start_ticks(pid: int) -> int | None:
    """The start time of ``pid`` (clock ticks since boot, /proc/PID/stat field 22), None if it is gone."""
    st = proc_stat(pid)
    return None if st is None else st.start_ticks


def proc_cmdline(pid: int) -> tuple[str, ...] | None:
    """The argv of ``pid`` (``/proc/PID/cmdline``), None if it cannot be read."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    if not raw:
        return None  # a zombie or a kernel thread
    return tuple(part.decode(errors="surrogateescape") for part in raw.rstrip(b"\0").split(b"\0"))


def _settled_cmdline(pid: int, wait_s: float = 0.5) -> tuple[str, ...] | None:
    """``proc_cmdline`` of a live process, waiting out the moment inside ``execve`` when it reads empty.

    ``subprocess.Popen`` returns once the child's close-on-exec pipe closes, which the kernel does before it has
    set up the new program's arguments: in this project's tests a read right after ``Popen`` sometimes came back
    empty.
    """
    end = time.monotonic() + wait_s
    while True:
        argv = proc_cmdline(pid)
        if argv is not None or time.monotonic() > end or not pid_alive(pid):
            return argv
        time.sleep(0.005)


def pid_alive(pid: int, start_ticks: int | None = None) -> bool:
    """Whether ``pid`` is a live (not zombie) process, and the same one if ``start_ticks`` is given.

    Liveness only: whether it is the process ``sitl-up`` started is ``check_instance``'s question.
    """
    st = proc_stat(pid)
    return st is not None and st.alive and (start_ticks is None or st.start_ticks == start_ticks)


def group_members(pgid: int) -> list[int]:
    """The live (not zombie) processes in process group ``pgid``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        st = proc_stat(int(entry.name))
        if st is not None and st.pgid == pgid and st.alive:
            out.append(int(entry.name))
    return sorted(out)


def group_alive(pgid: int) -> bool:
    """Whether any live (not zombie) process is in process group ``pgid``."""
    return bool(group_members(pgid))


def describe_argv(argv: Sequence[str] | None, limit: int = 160) -> str:
    """A command line for a message: shell-quoted, cut to ``limit`` characters."""
    if argv is None:
        return "unreadable"
    text = shlex.join(argv)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------- identity
Verdict = Literal["ours", "exited", "foreign"]


@dataclass(frozen=True)
class InstanceCheck:
    """What ``check_instance`` found for one recorded instance."""

    inst: InstanceState
    verdict: Verdict
    """``ours``: the process sitl-up started, running; ``exited``: gone; ``foreign``: not ours, never signalled."""
    detail: str
    """One line naming the drone and the pid, e.g. ``uav_1: pid 1234 had already exited``."""


def launch_command(inst: InstanceState, *, surrogate: bool) -> tuple[str, ...]:
    """The command line ``sitl-up`` started for ``inst`` (a real binary runs under ``PARENT_KEEPER``)."""
    return tuple(inst.argv) if surrogate else (*PARENT_KEEPER, *inst.argv)


def _is_sitl_launch(inst: InstanceState, *, surrogate: bool, binary: str) -> bool:
    """Whether the recorded argv is one ``sitl-up`` builds: ``BINARY -I N ...`` or
    ``PYTHON -m swarmctl.sitl.surrogate_copter -I N ...`` with N the recorded instance."""
    a, n = tuple(inst.argv), str(inst.instance)
    if surrogate:
        return len(a) >= 5 and a[1:3] == ("-m", SURROGATE_MODULE) and a[3:5] == ("-I", n)
    return len(a) >= 3 and a[0] == binary and a[1:3] == ("-I", n)


def check_instance(inst: InstanceState, *, surrogate: bool, binary: str) -> InstanceCheck:
    """Whether ``inst``'s pid is still the instance ``sitl-up`` started (module docstring); reads ``/proc`` only.

    Args:
        surrogate: the fleet's ``surrogate`` flag (which command line to expect).
        binary: the fleet's ``binary`` (a real instance's argv[0]).
    """
    name, pid = inst.label, inst.pid

    def foreign(why: str) -> InstanceCheck:
        return InstanceCheck(inst, "foreign", f"{name}: {why}; not stopping it")

    st = proc_stat(pid)
    if st is None or not st.alive:
        left = group_members(inst.pgid) if inst.pgid == pid else []
        if left:
            return foreign(f"pid {pid} has exited, but its process group {inst.pgid} still has processes "
                           f"{', '.join(map(str, left))}, which cannot be checked against what sitl-up started")
        return InstanceCheck(inst, "exited", f"{name}: pid {pid} had already exited")
    if inst.pid_start_ticks is None:
        return foreign(f"the state file records no start time for pid {pid}, so it cannot be shown to be the "
                       "process sitl-up started")
    if st.start_ticks != inst.pid_start_ticks:
        return foreign(f"pid {pid} started at tick {st.start_ticks}, not at {inst.pid_start_ticks} as recorded: "
                       "it is another process")
    if inst.pgid != pid:
        return foreign(f"the state file puts pid {pid} in process group {inst.pgid}, but sitl-up starts every "
                       "instance as the leader of its own group (pgid = pid)")
    if st.pgid != inst.pgid or st.sid != pid:
        return foreign(f"pid {pid} is in process group {st.pgid} (session {st.sid}), not the group and session "
                       f"{pid} of its own that sitl-up started it in")
    argv = _settled_cmdline(pid)
    if not _is_sitl_launch(inst, surrogate=surrogate, binary=binary) or argv != launch_command(inst,
                                                                                                surrogate=surrogate):
        return foreign(f"pid {pid} is not the SITL copter sitl-up started (argv {describe_argv(argv)})")
    return InstanceCheck(inst, "ours", f"{name}: pid {pid} is running")


def check_fleet(state: FleetState) -> list[InstanceCheck]:
    """``check_instance`` for every instance of ``state``."""
    return [check_instance(i, surrogate=state.surrogate, binary=state.binary) for i in state.instances]


# ---------------------------------------------------------------------------------------------- stopping
@dataclass
class StopResult:
    """What ``stop_instances`` did, per instance."""

    stopped: list[InstanceState] = field(default_factory=list)
    exited: list[InstanceCheck] = field(default_factory=list)
    refused: list[InstanceCheck] = field(default_factory=list)
    """Foreign: reported, never signalled."""
    survived: list[InstanceState] = field(default_factory=list)
    """Verified and signalled, but still alive after SIGKILL (another user's, or stuck in the kernel)."""
    notes: list[str] = field(default_factory=list)
    """One line per instance, in the state file's order of events: stopped, killed, exited, refused, survived."""

    @property
    def complete(self) -> bool:
        """Nothing refused and nothing survived: every instance is gone."""
        return not self.refused and not self.survived


def _signal_group(inst: InstanceState, sig: int) -> bool:
    """``killpg`` the instance's group; False if not permitted. A vanished group is fine."""
    try:
        os.killpg(inst.pgid, sig)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return True


def _still_ours(inst: InstanceState) -> bool:
    """Before a SIGKILL after the grace period: the leader is gone (its group id cannot have been reused while
    group members remain) or still has the recorded start time."""
    st = proc_stat(inst.pid)
    return st is None or not st.alive or st.start_ticks == inst.pid_start_ticks


def stop_instances(
    instances: Sequence[InstanceState], *, surrogate: bool, binary: str, grace_s: float = TERM_GRACE_S
) -> StopResult:
    """Check every instance, then SIGTERM the process group of each verified one and SIGKILL what is left after
    ``grace_s``. Foreign instances are reported and left alone; exited ones are reported as such."""
    result = StopResult()
    checks = [check_instance(i, surrogate=surrogate, binary=binary) for i in instances]
    targets = [c.inst for c in checks if c.verdict == "ours"]
    for c in checks:
        if c.verdict == "exited":
            result.exited.append(c)
            result.notes.append(c.detail)
        elif c.verdict == "foreign":
            result.refused.append(c)
            result.notes.append(c.detail)
    denied = [i for i in targets if not _signal_group(i, signal.SIGTERM)]
    deadline = time.monotonic() + grace_s
    pending = [i for i in targets if i not in denied]
    while pending and time.monotonic() < deadline:
        time.sleep(0.05)
        pending = [i for i in pending if group_alive(i.pgid)]
    killed, replaced = [], []
    for inst in pending:
        if not _still_ours(inst):
            replaced.append(inst)
        elif _signal_group(inst, signal.SIGKILL):
            killed.append(inst)
        else:
            denied.append(inst)
    kill_deadline = time.monotonic() + KILL_WAIT_S
    while any(group_alive(i.pgid) for i in killed) and time.monotonic() < kill_deadline:
        time.sleep(0.05)
    for inst in targets:
        if inst in denied or inst in replaced or group_alive(inst.pgid):
            result.survived.append(inst)
            why = ("not permitted to signal it" if inst in denied else
                   "its pid now belongs to another process, which was not killed" if inst in replaced else
                   "still running after SIGKILL")
            result.notes.append(f"{inst.label}: pid {inst.pid} (process group {inst.pgid}): {why}")
        elif inst in killed:
            result.stopped.append(inst)
            result.notes.append(f"{inst.label}: pid {inst.pid} ignored SIGTERM for {grace_s:g} s, killed")
        else:
            result.stopped.append(inst)
            result.notes.append(f"{inst.label}: pid {inst.pid} stopped")
    return result


# ---------------------------------------------------------------------------------------------- finding copters
@dataclass(frozen=True)
class FoundCopter:
    """A SITL copter swarmctl started, found in ``/proc`` by its command line (``find_copters``)."""

    pid: int
    pgid: int
    kind: Literal["surrogate", "arducopter"]
    instance: int | None
    run_dir: Path | None
    """The run dir its per-instance parameter file lies in (``RUN_DIR/uav_i/swarmctl.parm``), if it says."""
    argv: tuple[str, ...]

    @property
    def has_state(self) -> bool:
        """Whether its run dir still holds a state file (so ``sitl-down --run-dir`` can stop it)."""
        return self.run_dir is not None and (self.run_dir / STATE_NAME).is_file()


def _copter_kind(argv: Sequence[str]) -> Literal["surrogate", "arducopter"] | None:
    """``surrogate`` for ``PYTHON -m swarmctl.sitl.surrogate_copter ...``, ``arducopter`` for a binary under
    ``PARENT_KEEPER`` (a real instance ``sitl-up`` started), else None."""
    if len(argv) >= 3 and tuple(argv[1:3]) == ("-m", SURROGATE_MODULE):
        return "surrogate"
    if len(argv) > len(PARENT_KEEPER) and tuple(argv[: len(PARENT_KEEPER)]) == PARENT_KEEPER:
        return "arducopter"
    return None


def _flag(argv: Sequence[str], name: str) -> str | None:
    with_value = [argv[k + 1] for k in range(len(argv) - 1) if argv[k] == name]
    return with_value[0] if with_value else None


def _run_dir_of(argv: Sequence[str]) -> Path | None:
    """``RUN_DIR`` from ``--defaults ...,RUN_DIR/uav_i/swarmctl.parm`` (``launcher.plan_fleet``'s layout)."""
    for item in (_flag(argv, "--defaults") or "").split(","):
        p = Path(item)
        if p.name == "swarmctl.parm" and p.parent.name.startswith("uav_"):
            return p.parent.parent
    return None


def find_copters() -> list[FoundCopter]:
    """Every live process (of any swarm, state file or not) whose command line is a SITL copter ``sitl-up``
    starts: a surrogate copter, or an ``arducopter`` under swarmctl's parent-keeping shell. Reads ``/proc`` only;
    processes whose command line cannot be read (another user's, on a hardened ``/proc``) are not listed."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        pid = int(entry.name)
        argv = proc_cmdline(pid)
        kind = None if argv is None else _copter_kind(argv)
        st = proc_stat(pid) if kind is not None else None
        if argv is None or kind is None or st is None or not st.alive:
            continue
        instance = _flag(argv, "-I")
        out.append(FoundCopter(pid=pid, pgid=st.pgid, kind=kind,
                               instance=int(instance) if instance is not None and instance.isdigit() else None,
                               run_dir=_run_dir_of(argv), argv=argv))
    return sorted(out, key=lambda c: (str(c.run_dir), c.instance if c.instance is not None else -1, c.pid))
