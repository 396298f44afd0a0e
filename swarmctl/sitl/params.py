"""ArduCopter parameter files for a swarm: reading, writing, and the two parameter-name families.

ArduPilot 4.7 renamed several parameters that swarmctl writes (``SYSID_THISMAV -> MAV_SYSID``,
``SRn_* -> MAV(n+1)_*``, ``WPNAV_SPEED`` in cm/s ``-> WP_SPD`` in m/s, ...). A defaults file may hold both
families: a binary skips the names it does not know (ArduCopter 4.7.0-dev printed nothing about them), so one
file serves 4.5, 4.6 and 4.7 binaries. The renames did not land together: at git 2598e9d4 (4.7.0-dev) the
binary knew MAV_SYSID, MAV_GCS_SYSID and MAVn_* but still WPNAV_SPEED, WPNAV_ACCEL and RTL_ALT, not WP_SPD,
WP_ACC or RTL_ALT_M (docs/sitl.md). The surrogate copter accepts both families and maps them onto one value.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from swarmctl.errors import VehicleError

if TYPE_CHECKING:
    from swarmctl.mission import Mission

# ArduPilot < 4.7 name -> (4.7+ name, factor): value_new = value_old * factor.
RENAMED_4_7: dict[str, tuple[str, float]] = {
    "SYSID_THISMAV": ("MAV_SYSID", 1.0),
    "SYSID_MYGCS": ("MAV_GCS_SYSID", 1.0),
    "WPNAV_SPEED": ("WP_SPD", 0.01),  # cm/s -> m/s
    "WPNAV_ACCEL": ("WP_ACC", 0.01),  # cm/s/s -> m/s/s
    "RTL_ALT": ("RTL_ALT_M", 0.01),  # cm -> m
}

# MAVLink stream-rate groups of ArduCopter (SRn_<GROUP> before 4.7, MAV(n+1)_<GROUP> from 4.7).
STREAM_GROUPS = ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION", "EXTRA1", "EXTRA2", "EXTRA3", "PARAMS")

_SR_RE = re.compile(r"^SR(\d)_([A-Z0-9_]+)$")
_MAVN_RE = re.compile(r"^MAV(\d)_([A-Z0-9_]+)$")


def new_name(old: str) -> tuple[str, float] | None:
    """The 4.7+ name of a pre-4.7 parameter and the factor to its unit, or None if it was not renamed."""
    if old in RENAMED_4_7:
        return RENAMED_4_7[old]
    m = _SR_RE.match(old)
    if m and m.group(2) in STREAM_GROUPS:
        return f"MAV{int(m.group(1)) + 1}_{m.group(2)}", 1.0
    return None


def old_name(new: str) -> tuple[str, float] | None:
    """The pre-4.7 name of a 4.7+ parameter and the factor from its unit (value_old = value_new * factor)."""
    for old, (n, factor) in RENAMED_4_7.items():
        if n == new:
            return old, 1.0 / factor
    m = _MAVN_RE.match(new)
    if m and m.group(2) in STREAM_GROUPS and int(m.group(1)) >= 1:
        return f"SR{int(m.group(1)) - 1}_{m.group(2)}", 1.0
    return None


def both_families(params: Mapping[str, float]) -> dict[str, float]:
    """Add the 4.7+ name next to every renamed pre-4.7 name (insertion order kept, new name right after)."""
    out: dict[str, float] = {}
    for name, value in params.items():
        out[name] = value
        renamed = new_name(name)
        if renamed is not None:
            out[renamed[0]] = _tidy(value * renamed[1])
    return out


def _tidy(value: float) -> float:
    """Round away float noise from unit factors (500 * 0.01 -> 5.0, not 5.000000000000001)."""
    return float(round(value, 9))


@dataclass(frozen=True, slots=True)
class ParamLine:
    """One ``NAME VALUE`` line of a parameter file, with where it came from."""

    name: str
    value: float
    path: Path
    line_no: int


def read_param_file(path: Path) -> list[ParamLine]:
    """Parse an ArduPilot parameter file (``NAME VALUE`` or ``NAME,VALUE`` per line, ``#`` comments).

    Raises:
        VehicleError: the file is missing or a line is not ``NAME VALUE`` (names the file and line).
    """
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise VehicleError(f"cannot read parameter file {path}: {err.strerror}") from None
    out: list[ParamLine] = []
    for i, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = re.split(r"[\s,]+", line)
        if len(parts) < 2:
            raise VehicleError(f"{path}:{i}: expected 'NAME VALUE', got {raw.strip()!r}")
        try:
            value = float(parts[1])
        except ValueError:
            raise VehicleError(f"{path}:{i}: value of {parts[0]} is not a number: {parts[1]!r}") from None
        if not math.isfinite(value):
            raise VehicleError(f"{path}:{i}: value of {parts[0]} is not finite: {parts[1]!r}")
        out.append(ParamLine(parts[0].upper(), value, Path(path), i))
    return out


def format_value(value: float) -> str:
    """A parameter value as ArduPilot files write it: integers without a decimal point."""
    if float(value).is_integer():
        return str(int(value))
    return repr(float(value))


def write_param_file(path: Path, params: Iterable[tuple[str, float]] | Mapping[str, float], header: str = "") -> Path:
    """Write ``NAME VALUE`` lines (with an optional ``#`` header) and return the path."""
    items = params.items() if isinstance(params, Mapping) else params
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []
    lines += [f"{name} {format_value(value)}" for name, value in items]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


# ArduCopter's FENCE_RADIUS range starts at 30 m; FS_GCS_TIMEOUT's range ends at 120 s.
FENCE_RADIUS_MIN_M = 30.0
FS_GCS_TIMEOUT_MAX_S = 120.0


def instance_params(mission: Mission, drone_id: int, speedup: float) -> dict[str, float]:
    """The per-instance parameters of drone ``drone_id`` (both name families), on top of ``sitl/swarm.parm``.

    - sysid ``drone_id + 1`` as ``SYSID_THISMAV`` (< 4.7) and ``MAV_SYSID`` (4.7+);
    - ``WPNAV_SPEED``/``WP_SPD`` from the mission's ``dynamics.max_speed_m_s`` (GUIDED velocity obeys it);
    - ``FENCE_RADIUS`` covering the mission geofence from this drone's home (at least 30 m, ArduCopter's
      minimum) and ``FENCE_ALT_MAX`` 10 m above the mission altitude;
    - timeouts scaled by ``speedup``: the vehicle counts vehicle time, while MAVSDK re-sends setpoints at
      20 Hz and heartbeats at 1 Hz of wall time. ``GUID_TIMEOUT`` = clip(0.2 * speedup, 1, 5) s, and
      ``FS_GCS_TIMEOUT`` = max(5, 3 * speedup) s; above 40x the GCS failsafe cannot tell a slow heartbeat
      from a lost one, so it is turned off (``FS_GCS_ENABLE 0``).
    """
    start_x, start_y = (float(v) for v in mission.starts_m[drone_id])
    fence = mission.geofence
    corners = [(fence.x_min_m, fence.y_min_m), (fence.x_min_m, fence.y_max_m),
               (fence.x_max_m, fence.y_min_m), (fence.x_max_m, fence.y_max_m)]
    radius_m = max(math.hypot(cx - start_x, cy - start_y) for cx, cy in corners) + 5.0
    params: dict[str, float] = {
        "SYSID_THISMAV": drone_id + 1,
        "WPNAV_SPEED": round(mission.dynamics.max_speed_m_s * 100.0, 3),
        "FENCE_RADIUS": float(max(FENCE_RADIUS_MIN_M, math.ceil(radius_m))),
        "FENCE_ALT_MAX": float(max(10.0, math.ceil(mission.altitude_m + 10.0))),
        "GUID_TIMEOUT": round(min(5.0, max(1.0, 0.2 * speedup)), 3),
    }
    fs_timeout_s = max(5.0, 3.0 * speedup)
    if fs_timeout_s > FS_GCS_TIMEOUT_MAX_S:
        params["FS_GCS_ENABLE"] = 0
    else:
        params["FS_GCS_TIMEOUT"] = round(fs_timeout_s, 3)
    return both_families(params)
