"""The current swarm: which run dir ``sitl-up`` last started a swarm in, so later commands find it without
``--run-dir``.

``sitl-up`` records its run dir in ``STATE_DIR/current.json`` once every instance is ready
(``record_current``); ``sitl-down`` of that swarm, and a foreground ``sitl-up`` that stops its own, clear it
(``clear_current``). ``sitl-status``, ``sitl-down``, ``fly``, ``eval --backend sitl``, ``train --backend
live`` and ``sitl-identify`` call ``resolve_run_dir``: ``--run-dir`` when given, else the current swarm, else
the default run dir, and say which.

``STATE_DIR`` is ``$SWARMCTL_STATE_DIR`` when set (the tests point it at a temporary folder), else
``$XDG_STATE_HOME/swarmctl`` (default ``~/.local/state/swarmctl``). The default run dir lies in it
(``STATE_DIR/sitl``).

The record is a cache of swarmctl's own, not a user's input: one that is unreadable is reported in a note and
ignored; one whose run dir no longer holds a state file (the swarm was stopped, or the folder removed) is
stale, and is forgotten with a note.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from swarmctl.errors import VehicleError
from swarmctl.sitl.processes import FoundCopter, find_copters
from swarmctl.sitl.state import STATE_NAME, FleetState, check_run_dir, state_path

STATE_DIR_ENV = "SWARMCTL_STATE_DIR"
CURRENT_NAME = "current.json"


def state_dir(env: Mapping[str, str] | None = None) -> Path:
    """``$SWARMCTL_STATE_DIR``, else ``$XDG_STATE_HOME/swarmctl``, else ``~/.local/state/swarmctl``."""
    env = os.environ if env is None else env
    if env.get(STATE_DIR_ENV):
        return Path(env[STATE_DIR_ENV])
    base = env.get("XDG_STATE_HOME") or str(Path(env.get("HOME", str(Path.home()))) / ".local" / "state")
    return Path(base) / "swarmctl"


def default_run_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where ``sitl-up`` puts a swarm without ``--run-dir``: ``STATE_DIR/sitl``."""
    return state_dir(env) / "sitl"


def current_path(env: Mapping[str, str] | None = None) -> Path:
    """The record's file, ``STATE_DIR/current.json``."""
    return state_dir(env) / CURRENT_NAME


class CurrentSwarm(BaseModel):
    """What ``sitl-up`` recorded about the swarm it started last."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    run_dir: str
    mission_name: str
    mission_path: str | None
    n_drones: int
    surrogate: bool
    detached: bool
    sitl_up_pid: int
    recorded_unix: float
    schema_version: Literal[1] = 1

    def recorded_utc(self) -> str:
        """When it was recorded, ``HH:MM:SS UTC``."""
        return time.strftime("%H:%M:%S UTC", time.gmtime(self.recorded_unix))


def record_current(state: FleetState, *, detached: bool, env: Mapping[str, str] | None = None) -> Path:
    """Record ``state``'s run dir as the current swarm (atomically: temp file, then rename); returns the file.

    Raises:
        OSError: the state directory cannot be created or written (the caller reports it as a warning: the
            swarm runs regardless).
    """
    path = current_path(env)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = CurrentSwarm(
        run_dir=str(Path(state.run_dir).absolute()), mission_name=state.mission_name, mission_path=state.mission_path,
        n_drones=len(state.instances), surrogate=state.surrogate, detached=detached, sitl_up_pid=os.getpid(),
        recorded_unix=time.time(),
    )
    tmp = path.with_name(f".{CURRENT_NAME}.{os.getpid()}.tmp")
    tmp.write_text(rec.model_dump_json(indent=2))
    os.replace(tmp, path)
    return path


def read_current(env: Mapping[str, str] | None = None) -> tuple[CurrentSwarm | None, str | None]:
    """The record and None; or None and None when there is none; or None and a note saying why the file there
    cannot be used (it is left alone: the next ``sitl-up`` replaces it)."""
    path = current_path(env)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None, None
    except OSError as err:
        return None, f"cannot read the current-swarm record {path} ({err.strerror}); ignoring it"
    try:
        return CurrentSwarm.model_validate_json(data), None
    except ValidationError:
        return None, (f"the current-swarm record {path} is not one this swarmctl wrote; ignoring it "
                      "(the next sitl-up replaces it)")


def clear_current(run_dir: Path, env: Mapping[str, str] | None = None) -> bool:
    """Forget the current swarm if it is the one in ``run_dir``; returns whether it was."""
    rec, _ = read_current(env)
    if rec is None or Path(rec.run_dir) != Path(run_dir).absolute():
        return False
    with contextlib.suppress(FileNotFoundError):
        current_path(env).unlink()
    return True


RunDirSource = Literal["--run-dir", "current", "default"]


@dataclass(frozen=True)
class RunDirChoice:
    """The run dir a command uses, how it was chosen, and notes for the user (a stale record forgotten)."""

    path: Path
    source: RunDirSource
    notes: tuple[str, ...] = ()
    record: CurrentSwarm | None = None

    @property
    def how(self) -> str:
        """``--run-dir``, ``the current swarm, started by sitl-up at 16:10:02 UTC`` or ``the default run dir``."""
        if self.source == "current" and self.record is not None:
            return f"the current swarm, started by sitl-up at {self.record.recorded_utc()}"
        return "--run-dir" if self.source == "--run-dir" else "the default run dir; no current swarm is recorded"

    def describe(self) -> str:
        """One line for the user: ``run dir: /path (the current swarm, ...)``."""
        return f"run dir: {self.path} ({self.how})"

    def flag(self) -> str:
        """`` --run-dir PATH`` for a command to print, empty when the path is the default one."""
        return "" if self.source == "default" else f" --run-dir {self.path}"


def resolve_run_dir(run_dir: Path | None, env: Mapping[str, str] | None = None) -> RunDirChoice:
    """``--run-dir`` when given; else the current swarm's run dir while its state file is there; else the
    default run dir. A current-swarm record whose run dir has no state file any more is forgotten (with a note).

    Raises:
        MissionError: the chosen path is, or lies under, a file (exit 2).
    """
    if run_dir is not None:
        return RunDirChoice(check_run_dir(Path(run_dir).absolute()), "--run-dir")
    rec, problem = read_current(env)
    notes = [problem] if problem else []
    if rec is not None:
        rd = Path(rec.run_dir)
        if rd.is_dir() and state_path(rd).exists():
            return RunDirChoice(rd, "current", tuple(notes), rec)
        why = "the folder is gone" if not rd.exists() else "no state file there: it was stopped"
        notes.append(f"the current swarm recorded by sitl-up ({rec.mission_name}, {rd}) is gone ({why}); "
                     "forgetting it")
        clear_current(rd, env)
    return RunDirChoice(check_run_dir(default_run_dir(env).absolute()), "default", tuple(notes))


def no_swarm_error(choice: RunDirChoice, *, mission: str | None = None, also: str = "") -> VehicleError:
    """The one error for "no SITL swarm there" (``sitl-status``, ``fly``, ``eval --backend sitl``,
    ``sitl-identify``; exit 3), naming where it looked and how it chose that place, with the exact command that
    starts one there, and the ``--run-dir`` of any swarmctl copters running elsewhere (``find_copters``).

    Args:
        choice: where the command looked.
        mission: the mission file, for the ``sitl-up`` command in the hint (``MISSION`` when not known).
        also: a clause added to the message (e.g. that the mission has no ``connect:`` URLs either).
    """
    start = f"swarmctl sitl-up {mission or 'MISSION'} --surrogate --detach{choice.flag()}"
    hint = f"start one with `{start}` (drop --surrogate for ArduPilot SITL)"
    elsewhere = swarms_elsewhere(choice.path)
    if elsewhere:
        hint += "; swarmctl copters are running elsewhere: " + "; ".join(elsewhere)
    return VehicleError(f"no SITL swarm is running in {choice.path} ({choice.how}: no {STATE_NAME} there){also}",
                        hint=hint)


def swarms_elsewhere(run_dir: Path) -> list[str]:
    """One line per group of swarmctl copters running outside ``run_dir`` (``find_copters``), each with the
    exact command that reaches it: ``sitl-status``/``sitl-down --run-dir D`` where D still has its state file,
    else the ``kill`` of their process groups (``sitl-down`` signals nothing without a state file)."""
    groups: dict[Path | None, list[FoundCopter]] = {}
    for c in find_copters():
        if c.run_dir is None or c.run_dir != Path(run_dir).absolute():
            groups.setdefault(c.run_dir, []).append(c)
    lines = []
    for rd, copters in groups.items():
        kinds = sorted({c.kind for c in copters})
        what = f"{len(copters)} {'/'.join(kinds)} {'copter' if len(copters) == 1 else 'copters'}"
        pids = ", ".join(str(c.pid) for c in copters)
        if rd is not None and copters[0].has_state:
            lines.append(f"{what} in {rd} (pids {pids}): `swarmctl sitl-status --run-dir {rd}`, "
                         f"`swarmctl sitl-down --run-dir {rd}`")
        else:
            where = f"from {rd}, whose state file is gone" if rd is not None else "of no known run dir"
            groups_ = " ".join(f"-{pg}" for pg in sorted({c.pgid for c in copters}))
            lines.append(f"{what} {where} (pids {pids}): stop them with `kill -TERM -- {groups_}` if they are yours")
    return lines
