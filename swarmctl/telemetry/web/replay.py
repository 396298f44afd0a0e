"""Replaying a flight log into a ``SwarmView``: the web map draws a recorded flight exactly as it draws a live one.

Each ``step`` line of the log (``swarmctl.telemetry.flightlog``) becomes what ``fly`` published at that step: a
drone-state message per drone and a swarm status (phase ``control`` or ``hold``, the step, the verdict, the
formation error and the minimum separation); ``takeoff``, ``transit``, ``land``/``rtl`` and ``landed`` events
set the phase. Messages are stamped with the wall clock as they are fed, ``speed`` times the flight's own
pace (its ``t_s``, vehicle seconds). The log does not record modes or the armed state: they go out as null.
After the last line nothing more is fed, so the drones go stale, as they would when a live feed stops.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

from swarmctl.errors import MissionError
from swarmctl.telemetry.watch import SwarmView
from swarmctl.telemetry.web.server import MapInfo

_EVENT_PHASE = {"takeoff": "takeoff", "transit": "transit", "land": "land", "rtl": "land", "landed": "landed"}


def read_log_lines(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The header and the step/event lines of a flight log, in order.

    Raises:
        MissionError: the file is missing, not JSON lines (a cut-off last line is fine), or has no header.
    """
    p = Path(path)
    if not p.is_file():
        raise MissionError(f"--replay {p}: no such file", hint="fly writes its log under --run-dir (the summary's 'log')")
    header: dict[str, Any] | None = None
    lines: list[dict[str, Any]] = []
    text = p.read_text(encoding="utf-8", errors="replace").splitlines()
    for n, line in enumerate(text, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except ValueError:
            if n == len(text):
                break  # the last line of a log from a killed process may be cut off
            raise MissionError(f"--replay {p}:{n}: not a JSON line", hint="is this a swarmctl flight log?") from None
        if not isinstance(obj, dict):
            continue
        if obj.get("type") == "header":
            header = obj
        elif obj.get("type") in ("step", "event"):
            lines.append(obj)
    if header is None:
        raise MissionError(f"--replay {p} has no header line", hint="is this a swarmctl flight log (fly --log)?")
    return header, lines


def map_info(header: dict[str, Any]) -> MapInfo:
    """The page's geometry from a flight log's header."""
    fence = header.get("geofence")
    return MapInfo(mission=str(header.get("mission") or "replay"), targets_m=header.get("targets_m") or [],
                   starts_m=header.get("starts_m") or [], geofence_m=fence if isinstance(fence, list) else None,
                   min_separation_m=header.get("min_separation_m"))


def messages(header: dict[str, Any], line: dict[str, Any], phase: str | None,
             flight_id: str) -> list[tuple[str, dict[str, Any]]]:
    """The (topic below the mission, body without the stamp) a ``step`` line stands for."""
    out: list[tuple[str, dict[str, Any]]] = []
    pos, vel, alt = line.get("pos_m") or [], line.get("vel_m_s") or [], line.get("alt_m") or []
    ages = line.get("telemetry_age_s") or []
    for i, p in enumerate(pos):
        z = alt[i] if i < len(alt) else None
        out.append((f"drone/{i}/state", {
            "drone_id": i, "agent": f"uav_{i}", "time_s": line.get("t_s"),
            "pos_m": [*p, z] if z is not None else p, "vel_m_s": vel[i] if i < len(vel) else None,
            "mode": None, "armed": None, "battery": None, "link_age_s": ages[i] if i < len(ages) else None,
        }))
    out.append(("swarm", {
        "time_s": line.get("t_s"), "formation_error_m": line.get("formation_error_m"),
        "min_separation_m": line.get("min_separation_m"), "verdict": line.get("verdict"),
        "phase": "hold" if line.get("phase") == "hold" else (phase if phase in ("control", "hold") else "control"),
        "step": (line.get("step") or 0) + 1, "flight_id": flight_id,
    }))
    return out


async def replay(path: str | Path, view: SwarmView, *, speed: float = 1.0, loop: bool = False) -> None:
    """Feed the flight log at ``path`` into ``view`` (its prefix, mission from the header), in time.

    Args:
        path: A flight log (``fly --log``).
        view: The view the web map draws.
        speed: Replay pace, times the flight's own (its ``t_s``).
        loop: Start again after the end (a new flight id each time) instead of stopping.

    Raises:
        MissionError: not a flight log, or a speed that is not positive.
    """
    if not speed > 0:
        raise MissionError(f"replay speed must be positive, got {speed}")
    header, lines = read_log_lines(path)
    mission = str(header.get("mission") or "replay")
    base = f"{view.prefix}/swarm/{mission}"
    seq = 0
    rounds = 0
    while True:
        flight_id = f"{header.get('flight_id') or 'replay'}-{rounds}"
        view.update(f"{base}/status", json.dumps({"v": 1, "mission": mission, "state": "online",
                                                  "reason": "connected", "role": "replay",
                                                  "client_id": f"replay-{rounds}", "stamp_unix_s": time.time()}))
        t0_log = next((float(ln["t_s"]) for ln in lines if isinstance(ln.get("t_s"), int | float)), 0.0)
        t0_wall = time.monotonic()
        phase: str | None = None
        last_step: int | None = None
        for ln in lines:
            t = ln.get("t_s")
            if isinstance(t, int | float):
                delay = t0_wall + (float(t) - t0_log) / speed - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            if ln["type"] == "event":
                new = _EVENT_PHASE.get(str(ln.get("kind")))
                if new is not None:
                    phase = new
                    body = {"time_s": t, "formation_error_m": None, "min_separation_m": None, "verdict": None,
                            "phase": phase, "step": last_step, "flight_id": flight_id}
                    view.update(f"{base}/swarm", json.dumps(_stamp(body, mission, seq)))
                    seq += 1
                continue
            phase = "hold" if ln.get("phase") == "hold" else "control"
            last_step = int(ln.get("step") or 0) + 1
            for topic, body in messages(header, ln, phase, flight_id):
                view.update(f"{base}/{topic}", json.dumps(_stamp(body, mission, seq)))
                seq += 1
        rounds += 1
        if not loop:
            view.update(f"{base}/status", json.dumps({"v": 1, "mission": mission, "state": "offline",
                                                      "reason": "closed", "role": "replay",
                                                      "client_id": f"replay-{rounds - 1}",
                                                      "stamp_unix_s": time.time()}))
            return
        await asyncio.sleep(2.0)


def _stamp(body: dict[str, Any], mission: str, seq: int) -> dict[str, Any]:
    return {"v": 1, "mission": mission, "seq": seq, "stamp_unix_s": round(time.time(), 3), **body}
