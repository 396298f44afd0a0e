"""The state file of a launched swarm, ``RUN_DIR/state.json``: a typed, frozen model and its one reader.

``sitl-up`` writes it (``write_state``); ``sitl-status``, ``sitl-down``, ``fly`` and the other live commands
read it (``read_state``). The file is input like any other: it may be stale, hand-edited or garbage, so it is
validated here (types, ranges, no unknown keys), and a file that does not parse or validate is one plain
``VehicleError`` naming the file and the instance. Whether a recorded process is still the one ``sitl-up``
started is a separate question, answered before any signal by ``swarmctl.sitl.processes.check_instance``.

The models are pydantic dataclasses (not ``BaseModel``) so that they keep the positional constructors and
``dataclasses.asdict``/``replace`` their callers use.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Annotated, Any, Final, Literal

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass

from swarmctl.errors import MissionError, VehicleError

STATE_NAME = "state.json"
STATE_SCHEMA: Final = 1

_CONFIG = ConfigDict(extra="forbid")
Pid = Annotated[int, Field(gt=1)]
"""A process id swarmctl may signal: never 0 or -1 (``kill`` would reach a whole group or every process), never
init."""
Port = Annotated[int, Field(ge=1, le=65535)]
Triple = tuple[float, float, float]


@dataclass(frozen=True, config=_CONFIG)
class InstanceState:
    """One instance as ``sitl-up`` started it.

    ``pid`` is the process ``sitl-up`` started (the surrogate copter itself, or the ``/bin/sh`` that keeps a
    real ``arducopter`` its parent); it leads its own session and process group, so ``pgid == pid``.
    ``pid_start_ticks`` is its start time (``/proc/PID/stat`` field 22, clock ticks since boot); ``argv`` is the
    instance's command line (without the shell prefix).
    """

    drone_id: Annotated[int, Field(ge=0)]
    sysid: Annotated[int, Field(ge=1, le=255)]
    pid: Pid
    pgid: Pid
    pid_start_ticks: Annotated[int, Field(ge=0)] | None
    instance: Annotated[int, Field(ge=0)]
    workdir: str
    log_path: str
    flight_port: Port
    status_port: Port
    mavsdk_url: str
    pymavlink_url: str
    status_url: str
    home: Triple
    argv: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return f"uav_{self.drone_id}"


@dataclass(frozen=True, config=_CONFIG)
class FleetState:
    """A launched swarm: what ``sitl-status``, ``sitl-down`` and ``fly`` read from ``run_dir/state.json``."""

    run_dir: str
    binary: str
    version: str
    speedup: Annotated[float, Field(gt=0)]
    surrogate: bool
    mission_path: str | None
    mission_name: str
    origin: Triple
    detached: bool
    owner_pid: int
    created_unix: float
    instances: tuple[InstanceState, ...]
    stopping: bool = False
    schema: Literal[1] = STATE_SCHEMA

    def to_json(self) -> str:
        return _ADAPTER.dump_json(self, indent=2).decode()


_ADAPTER: TypeAdapter[FleetState] = TypeAdapter(FleetState)


def check_run_dir(run_dir: Path) -> Path:
    """``run_dir``, if it is a directory or could be created as one.

    Raises:
        MissionError: ``run_dir``, or the nearest of its parents that exists, is not a directory (exit 2).
    """
    run_dir = Path(run_dir)
    for p in (run_dir, *run_dir.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file, not a directory" if p == run_dir else f"cannot be created: {p} is not a directory"
                raise MissionError(f"the run directory {run_dir} {what}",
                                   hint="pass --run-dir a directory (sitl-up creates a missing one), or move that "
                                   "file away")
            break
    return run_dir


def state_path(run_dir: Path) -> Path:
    """Where the state file of a swarm in ``run_dir`` lives.

    Raises:
        MissionError: ``run_dir`` is not (and cannot become) a directory (exit 2).
    """
    return check_run_dir(run_dir) / STATE_NAME


def write_state(run_dir: Path, state: FleetState) -> Path:
    """Write the state file atomically (temp file + rename)."""
    path = state_path(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(state.to_json())
    os.replace(tmp, path)
    return path


def _where(loc: tuple[int | str, ...], raw: Any) -> str:
    """``('instances', 1, 'pid')`` -> ``instances[1] (uav_1): pid`` (the drone named when the file says it)."""
    if len(loc) >= 2 and loc[0] == "instances" and isinstance(loc[1], int):
        name = f"instances[{loc[1]}]"
        with contextlib.suppress(AttributeError, IndexError, KeyError, TypeError):
            drone_id = raw["instances"][loc[1]]["drone_id"]
            if isinstance(drone_id, int):
                name += f" (uav_{drone_id})"
        rest = ".".join(str(part) for part in loc[2:])
        return f"{name}: {rest}" if rest else name
    return ".".join(str(part) for part in loc) or "the file"


def read_state(run_dir: Path) -> FleetState:
    """Read and validate ``run_dir/state.json``.

    Raises:
        MissionError: ``run_dir`` is not a directory (exit 2).
        VehicleError: no swarm there; or a state file that cannot be read, is not JSON, or is not one this
            swarmctl wrote (names the path, and the instance and field at fault; exit 3).
    """
    path = state_path(run_dir)
    hint = (f"sitl-down signals nothing it cannot verify. Find the swarm's processes (`ps -o pid,pgid,args -p PID`), "
            f"stop them by hand, and remove {path}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise VehicleError(
            f"no SITL swarm state in {Path(run_dir)}",
            hint=f"start one with `swarmctl sitl-up MISSION --surrogate --detach --run-dir {Path(run_dir)}` (drop "
            "--surrogate for ArduPilot SITL)",
        ) from None
    except OSError as err:
        raise VehicleError(f"cannot read the SITL state file {path}: {err.strerror}", hint=hint) from None
    try:
        return _ADAPTER.validate_json(data)
    except ValidationError as err:
        problems = err.errors(include_url=False)
        if any(p["type"] == "json_invalid" for p in problems):
            raise VehicleError(f"cannot read the SITL state file {path}: it is not JSON ({problems[0]['msg']})",
                               hint=hint) from None
        try:
            raw: Any = json.loads(data)
        except ValueError:  # validate_json accepted it as JSON; json.loads may still differ (e.g. a BOM)
            raw = None
        lines = [f"{_where(tuple(p['loc']), raw)}: {p['msg']}" for p in problems[:5]]
        more = f"\n  ... and {len(problems) - 5} more" if len(problems) > 5 else ""
        raise VehicleError(
            f"the SITL state file {path} is not one this swarmctl wrote:\n  " + "\n  ".join(lines) + more, hint=hint,
        ) from None


def remove_state(run_dir: Path) -> None:
    """Remove the state file if it is there."""
    with contextlib.suppress(FileNotFoundError):
        state_path(run_dir).unlink()
