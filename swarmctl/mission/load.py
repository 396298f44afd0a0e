"""The one function that turns a mission file into a ``Mission``.

Every way a file can be bad becomes one ``MissionError`` naming the file: unreadable, invalid YAML (with
the line and column), or invalid fields (all of them at once, each with its dotted path such as
``drones[2].start_m``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from swarmctl.errors import MissionError
from swarmctl.mission.models import Mission

FIELD_HINT = "see docs/missions.md for every field, or run `swarmctl mission schema`"


def format_loc(loc: tuple[int | str, ...]) -> str:
    """Render a pydantic error location as a dotted path: ``('drones', 2, 'start_m')`` -> ``drones[2].start_m``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def validation_lines(err: ValidationError) -> list[str]:
    """One ``path: message`` line per field error, in file order."""
    lines = []
    for e in err.errors():
        # Drop pydantic's tagged-union / function-name noise from the path.
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and ("[" in p or p.startswith("function-"))))
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field (check the spelling)"
        lines.append(f"{format_loc(loc)}: {msg}")
    return lines


def mission_from_dict(data: Any, source: str = "<mission>") -> Mission:
    """Validate already-parsed mission data; errors name ``source``."""
    if not isinstance(data, dict):
        raise MissionError(
            f"{source}: a mission file must be a YAML mapping (key: value), got {type(data).__name__}",
            hint=FIELD_HINT,
        )
    try:
        return Mission.model_validate(data)
    except ValidationError as err:
        lines = validation_lines(err)
        body = "\n".join(f"  {line}" for line in lines)
        raise MissionError(
            f"{source}: {len(lines)} invalid field{'s' if len(lines) != 1 else ''}\n{body}", hint=FIELD_HINT
        ) from None


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission YAML file.

    Raises:
        MissionError: the file can't be read, isn't valid YAML, or has invalid fields (all listed).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissionError(f"{p}: no such mission file", hint="check the path; shipped missions are in missions/") from None
    except IsADirectoryError:
        raise MissionError(f"{p}: is a directory, not a mission file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise MissionError(f"{p}: can't read the mission file ({err})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise MissionError(f"{p}: invalid YAML{where}: {problem}", hint="fix the YAML syntax there") from None
    return mission_from_dict(data, source=str(p))


def dump_mission(mission: Mission) -> str:
    """The resolved mission (defaults included) as YAML that ``load_mission`` reads back to an equal model."""
    return yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False)
