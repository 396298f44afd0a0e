"""The flight log: one JSON object per line, written and flushed as the flight goes.

Line kinds (``"type"``):

- ``header``: mission name and fingerprint, agent names, starts, targets, success threshold, minimum
  separation, control period, the policy, the backend, the wall-clock start (UTC).
- ``step``: one control period: ``t_s`` (vehicle time since the policy started), ``pos_m`` / ``vel_m_s``
  (A, 2) mission frame, ``alt_m`` (A,), ``proposed_m_s`` (the policy's commands), ``cmd_m_s`` (what was
  sent after the safety monitor), ``verdict`` (action, trips with reasons), ``dist_m`` (A,) to the targets,
  ``formation_error_m`` (RMS of ``dist_m``), ``min_separation_m``, ``telemetry_age_s`` (A,), ``formation`` (the
  index of the formation being flown: 0 unless the mission lists a sequence).
- ``event``: takeoff, starts reached, formation reached, trips that ended the flight, land, errors. A formation
  sequence adds ``formation reached`` (one before the last) and ``formation`` (a change: ``formation``, the new
  ``targets_m`` (A, 2), at ``t_s``).
- ``summary``: the same object the CLI prints as its last line.

Every line is flushed when written, so a flight that dies still leaves a readable log. ``read_flightlog``
turns a log back into arrays for ``swarmctl plot``.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmctl.errors import MissionError


def _clean(x: Any) -> Any:
    """Make numpy values and non-finite floats JSON-safe (NaN/inf become null)."""
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (np.floating, float)):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


class FlightLog:
    """Append-only JSONL writer. ``close`` is idempotent; use as a context manager. Thread-safe: the
    runtime's watchdog thread logs its trips into the same file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("w", encoding="utf-8")
        self._lock = threading.Lock()

    def write(self, line_type: str, **fields: Any) -> None:
        line = json.dumps(_clean({"type": line_type, **fields}), allow_nan=False) + "\n"
        with self._lock:
            if self._f.closed:
                return
            self._f.write(line)
            self._f.flush()

    def header(self, **fields: Any) -> None:
        self.write("header", **fields)

    def step(self, **fields: Any) -> None:
        self.write("step", **fields)

    def event(self, t_s: float, kind: str, message: str, **fields: Any) -> None:
        self.write("event", t_s=t_s, kind=kind, message=message, **fields)

    def summary(self, summary: dict[str, Any]) -> None:
        self.write("summary", **summary)

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class FlightRecord:
    """A flight log read back as arrays.

    Shapes:
        t_s: (T,); pos_m, vel_m_s, cmd_m_s: (T, A, 2); formation_error_m, min_separation_m: (T,);
        starts_m, targets_m: (A, 2).
    """

    header: dict[str, Any]
    t_s: np.ndarray
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    cmd_m_s: np.ndarray
    formation_error_m: np.ndarray
    min_separation_m: np.ndarray
    actions: list[str]
    events: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    formation: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Each step's formation index, (T,) (0 throughout for a single formation)."""

    @property
    def targets_m(self) -> np.ndarray:
        """The targets of the last formation the flight was given, (A, 2) (the header's for a single formation)."""
        return self.formation_targets_m[-1]

    @property
    def formation_targets_m(self) -> list[np.ndarray]:
        """Each formation's targets in the order flown: the header's, then every ``formation`` event's, (A, 2) each."""
        out = [np.asarray(self.header.get("targets_m", []), dtype=np.float64)]
        out += [np.asarray(e["targets_m"], dtype=np.float64) for e in self.events
                if e.get("kind") == "formation" and e.get("targets_m") is not None]
        return out

    @property
    def formation_changes_s(self) -> list[float]:
        """When each formation after the first was given, vehicle seconds since the flight started (``t_s``)."""
        return [float(e["t_s"]) for e in self.events if e.get("kind") == "formation" and e.get("t_s") is not None]

    @property
    def starts_m(self) -> np.ndarray:
        return np.asarray(self.header.get("starts_m", []), dtype=np.float64)


def _arr(rows: list, a: int) -> np.ndarray:
    if not rows:
        return np.zeros((0, a, 2))
    return np.asarray([[[np.nan if v is None else v for v in p] for p in r] for r in rows], dtype=np.float64)


def read_flightlog(path: str | Path) -> FlightRecord:
    """Read a flight log written by ``FlightLog``.

    Raises:
        MissionError: the file is missing, not JSONL, or has no header line.
    """
    p = Path(path)
    if not p.is_file():
        raise MissionError(f"flight log {p} does not exist", hint="fly writes it under --run-dir (see the JSON summary's 'log')")
    header: dict[str, Any] | None = None
    steps: list[dict] = []
    events: list[dict] = []
    summary = None
    lines = p.read_text(encoding="utf-8").splitlines()
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            # The last line of a log from a killed process may be cut off; anything earlier is corruption.
            if n == len(lines):
                break
            raise MissionError(f"{p}:{n}: not a JSON line ({err.msg})", hint="is this a swarmctl flight log?") from None
        kind = obj.get("type")
        if kind == "header":
            header = obj
        elif kind == "step":
            steps.append(obj)
        elif kind == "event":
            events.append(obj)
        elif kind == "summary":
            summary = obj
    if header is None:
        raise MissionError(f"{p} has no header line", hint="is this a swarmctl flight log (fly --run-dir)?")
    a = len(header.get("agent_names", [])) or (len(steps[0]["pos_m"]) if steps else 0)
    nan = float("nan")
    return FlightRecord(
        header=header,
        t_s=np.asarray([s["t_s"] for s in steps], dtype=np.float64),
        pos_m=_arr([s["pos_m"] for s in steps], a),
        vel_m_s=_arr([s["vel_m_s"] for s in steps], a),
        cmd_m_s=_arr([s["cmd_m_s"] for s in steps], a),
        formation_error_m=np.asarray(
            [nan if s.get("formation_error_m") is None else s["formation_error_m"] for s in steps], dtype=np.float64
        ),
        min_separation_m=np.asarray(
            [nan if s.get("min_separation_m") is None else s["min_separation_m"] for s in steps], dtype=np.float64
        ),
        actions=[s.get("verdict", {}).get("action", "?") for s in steps],
        events=events,
        summary=summary,
        formation=np.asarray([int(s.get("formation") or 0) for s in steps], dtype=np.int64),
    )
