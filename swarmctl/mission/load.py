"""The one function that turns a mission file into a ``Mission``.

Every way a file can be bad becomes one ``MissionError`` naming the file: unreadable, invalid YAML (with
the line and column), larger than 1 MiB, or invalid fields (all of them at once, each with its dotted path such as
``drones[2].start_m``).

The YAML is read by ``MissionYamlLoader``, PyYAML's safe loader made strict for mission files: a key given twice
in one mapping is an error (PyYAML keeps the last one silently), nesting deeper than ``MAX_DEPTH`` or aliases that
expand past ``MAX_NODES`` nodes (a "billion laughs" file) are refused before anything is built, and a value
Python can't build (a 5,000-digit integer, a 13th month) is an error at its line, not a traceback.
"""

from __future__ import annotations

import difflib
import math
import re
import types
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError

from swarmctl.errors import MissionError
from swarmctl.mission.models import Mission

FIELD_HINT = "see docs/missions.md for every field, or run `swarmctl mission schema`"
MAX_DEPTH = 32
"""Deepest nesting a mission file may have (a real one is 5 deep: mission > formation > targets_m > point > x)."""
MAX_NODES = 100_000
"""Most YAML nodes a mission file may have once aliases are expanded (254 drones take about 2,000)."""
MAX_FILE_BYTES = 1 << 20
"""Largest mission file read: 1 MiB (a resolved 254-drone mission is about 13 kB; pure-Python PyYAML parses on the
order of 100 kB/s)."""

_MERGE_TAG = "tag:yaml.org,2002:merge"


class MissionYamlLoader(yaml.SafeLoader):
    """PyYAML's ``SafeLoader`` made strict for mission files (see the module docstring).

    It also reads ``5e-4`` and ``1.0e3`` as floats, as YAML 1.2 does: PyYAML's YAML 1.1 rules read a float
    without a dot or without an exponent sign as a string, and a string is not a number in a mission.
    """

    _depth = 0

    def compose_node(self, parent: yaml.Node | None, index: object) -> yaml.Node:
        """Refuse nesting deeper than ``MAX_DEPTH`` before PyYAML's recursive composer runs out of stack."""
        if self._depth >= MAX_DEPTH:
            raise ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", self.peek_event().start_mark)
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_document(self, node: yaml.Node) -> Any:
        """Check the document's size with its aliases expanded, then build it."""
        _check_expanded_size(node)
        return super().construct_document(node)

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        """Build one node; a value Python refuses (``ValueError``, ``OverflowError``) becomes a YAML error there."""
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, OverflowError) as err:
            raise ConstructorError(None, None, f"can't read this value ({err})", node.start_mark) from None

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict[Any, Any]:
        """A key given twice in one mapping is an error naming both lines (keys merged in with ``<<`` may be
        overridden, which is what merging is for)."""
        if isinstance(node, yaml.MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    if key in first_line:
                        raise ConstructorError(None, None, f"duplicate key {key!r} (first given at line "
                                               f"{first_line[key]})", key_node.start_mark)
                    first_line[key] = key_node.start_mark.line + 1
                except TypeError:  # an unhashable key: PyYAML's own check below reports it
                    continue
        return super().construct_mapping(node, deep=deep)


MissionYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _check_expanded_size(root: yaml.Node) -> None:
    """Count the nodes and the depth of the document as the constructor would expand it (an alias counts its
    whole target again), without expanding anything: iterative, memoized per node.

    Raises:
        ComposerError: more than ``MAX_NODES`` nodes, deeper than ``MAX_DEPTH``, or an alias inside its own anchor.
    """
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        key = id(node)
        if children_done:
            kids = _children(node)
            size[key] = 1 + sum(size[id(k)] for k in kids)
            depth[key] = 1 + max((depth[id(k)] for k in kids), default=0)
            open_nodes.discard(key)
            if size[key] > MAX_NODES:
                raise ComposerError(None, None, f"the document expands to more than {MAX_NODES} nodes "
                                    "(through its aliases)", node.start_mark)
            if depth[key] > MAX_DEPTH:
                raise ComposerError(None, None, f"the document nests deeper than {MAX_DEPTH} levels "
                                    "(through its aliases)", node.start_mark)
            continue
        if key in size:
            continue
        if key in open_nodes:
            raise ComposerError(None, None, "an alias refers to a node that contains it", node.start_mark)
        open_nodes.add(key)
        stack.append((node, True))
        stack.extend((k, False) for k in _children(node) if id(k) not in size)


def format_loc(loc: tuple[int | str, ...]) -> str:
    """Render a pydantic error location as a dotted path: ``('drones', 2, 'start_m')`` -> ``drones[2].start_m``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def yaml_repr(value: object) -> str:
    """A value as a mission file spells it: ``.inf``, ``-.inf``, ``.nan``, ``true``, or Python's repr."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return ".nan" if math.isnan(value) else (".inf" if value > 0 else "-.inf")
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def did_you_mean(word: str, candidates: typing.Iterable[str]) -> str:
    """`` (did you mean `x`?)`` for the closest of ``candidates`` to ``word`` (difflib), or ``""`` when none is
    close. The mission loader's unknown keys and bad choices, and the CLI's bad choice values, all use it."""
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean `{close[0]}`?)" if close else ""


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through Optional, unions, lists, dicts and Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    if typing.get_origin(annotation) is not None or isinstance(annotation, types.UnionType):
        for arg in typing.get_args(annotation):
            out.extend(_models_in(arg))
    return out


def _keys_at(loc: tuple[int | str, ...]) -> set[str]:
    """The field names (and aliases) a mission file may write at ``loc``, the path of a mapping."""
    models: list[type[BaseModel]] = [Mission]
    for part in loc:
        if isinstance(part, int):
            continue
        nxt: list[type[BaseModel]] = []
        for m in models:
            f = m.model_fields.get(part)
            if f is not None:
                nxt.extend(_models_in(f.annotation))
        models = nxt
    return {name for m in models for k, f in m.model_fields.items() for name in (k, f.alias) if name}


_BOUND_ERRORS = ("greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number")


def validation_lines(err: ValidationError) -> list[str]:
    """One ``path: message`` line per field error, in file order."""
    lines = []
    for e in err.errors():
        # Drop pydantic's tagged-union / function-name noise from the path.
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and ("[" in p or p.startswith("function-"))))
        msg = e["msg"].removeprefix("Value error, ")
        value = e.get("input")
        if e["type"] == "extra_forbidden":
            hint = did_you_mean(str(loc[-1]), _keys_at(loc[:-1])) if loc else ""
            msg = f"unknown field{hint or ' (check the spelling)'}"
        elif e["type"] == "literal_error" and isinstance(value, str):
            choices = re.findall(r"'((?:[^'\\]|\\.)*)'", str((e.get("ctx") or {}).get("expected", "")))
            msg = f"{msg}, got {yaml_repr(value)}{did_you_mean(value, choices)}"
        elif e["type"] in ("float_type", "int_type") and isinstance(value, bool):
            msg = f"{msg}: {yaml_repr(value)} is a boolean, not a number"
        elif e["type"] == "bool_type" and isinstance(value, int | float):
            msg = f"{msg}: write true or false, not {yaml_repr(value)}"
        elif e["type"] in ("float_type", "int_type") and isinstance(value, str):
            msg = f"{msg}, got the string {yaml_repr(value)}"
        elif e["type"] in _BOUND_ERRORS:
            msg = f"{msg}, got {yaml_repr(value)}"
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


def parse_mission_yaml(text: str, source: str = "<mission>") -> Any:
    """Parse mission YAML with ``MissionYamlLoader`` (the data, not yet validated); errors name ``source``.

    Raises:
        MissionError: invalid YAML, a duplicate key, too deep or too large, or a value that can't be built.
    """
    loader = MissionYamlLoader(text)
    try:
        return loader.get_single_data()
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise MissionError(f"{source}: invalid YAML{where}: {problem}", hint="fix the YAML there") from None
    finally:
        loader.dispose()


def mission_from_yaml(text: str, source: str = "<mission>") -> Mission:
    """Parse and validate mission YAML text; errors name ``source``."""
    return mission_from_dict(parse_mission_yaml(text, source), source=source)


def read_yaml_file(path: Path, kind: str = "mission", shipped: str = "missions/") -> str:
    """The text of a YAML config file (a mission, a sweep), at most ``MAX_FILE_BYTES`` of it.

    Raises:
        MissionError: the file is missing, a directory, unreadable, not UTF-8, or larger than the limit; the
            message names the file and its ``kind``.
    """
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
        if len(raw) > MAX_FILE_BYTES:
            raise MissionError(f"{path}: the file is larger than {MAX_FILE_BYTES >> 20} MiB; it can't be a {kind}",
                               hint=f"check the path; a {kind} file is a few kilobytes of YAML")
        return raw.decode("utf-8")
    except FileNotFoundError:
        raise MissionError(f"{path}: no such {kind} file",
                           hint=f"check the path; shipped {kind}s are in {shipped}") from None
    except IsADirectoryError:
        raise MissionError(f"{path}: is a directory, not a {kind} file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise MissionError(f"{path}: can't read the {kind} file ({err})") from None


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission YAML file.

    Raises:
        MissionError: the file can't be read, isn't valid YAML, or has invalid fields (all listed).
    """
    p = Path(path)
    text = read_yaml_file(p)
    return mission_from_yaml(text, source=str(p))


def dump_mission(mission: Mission) -> str:
    """The resolved mission (defaults included) as YAML that ``load_mission`` reads back to an equal model."""
    return yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False)
