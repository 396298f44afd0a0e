"""The mission field reference in docs/missions.md, rendered from the models themselves.

Each model's attribute docstrings are the single source of truth; a test checks that the committed doc
holds exactly what this renders, so the doc can't drift from the code (`swarmctl mission reference`).
"""

from __future__ import annotations

import json
import types
import typing
from collections.abc import Callable

from annotated_types import Ge, Gt, Le, Lt, MaxLen, MinLen
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from swarmctl.mission.models import Mission


def _type_text(annotation: object) -> str:
    """A readable type: ``Annotated`` metadata dropped (the limits column shows it), unions with ``|``."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Annotated:
        return _type_text(args[0])
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_text(a) for a in args)
    if origin is typing.Literal:
        return f"Literal[{', '.join(repr(a) for a in args)}]"
    if origin is not None:
        return f"{getattr(origin, '__name__', str(origin))}[{', '.join(_type_text(a) for a in args)}]"
    if annotation is type(None):
        return "None"
    return getattr(annotation, "__name__", str(annotation))


def _type_name(annotation: object) -> str:
    return _type_text(annotation).replace("|", "\\|")


def _number(v: object) -> str:
    if isinstance(v, int | float) and float(v).is_integer():
        return f"{int(v):,}"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _bounds(metadata: typing.Iterable[object]) -> str | None:
    """``0 < x <= 120`` from annotated-types bounds, or None without any."""
    lo = hi = ""
    for m in metadata:
        if isinstance(m, Gt):
            lo = f"{_number(m.gt)} < "
        elif isinstance(m, Ge):
            lo = f"{_number(m.ge)} <= "
        elif isinstance(m, Lt):
            hi = f" < {_number(m.lt)}"
        elif isinstance(m, Le):
            hi = f" <= {_number(m.le)}"
    return f"{lo}x{hi}" if lo or hi else None


def _element_bounds(annotation: object) -> list[str]:
    """The bounds of the ``Annotated`` numbers inside a list or tuple type, each once."""
    out: list[str] = []
    for arg in typing.get_args(annotation):
        if typing.get_origin(arg) is typing.Annotated:
            b = _bounds(arg.__metadata__)
            found = [b] if b else []
        else:
            found = _element_bounds(arg)
        out.extend(f for f in found if f not in out)
    return out


def _limits(field: FieldInfo) -> str:
    """What the field accepts beyond its type: its range, its elements' range, its length."""
    parts = []
    if (b := _bounds(field.metadata)) is not None:
        parts.append(f"`{b}`")
    parts.extend(f"each `{b}`" for b in _element_bounds(field.annotation))
    lo = next((m.min_length for m in field.metadata if isinstance(m, MinLen)), None)
    hi = next((m.max_length for m in field.metadata if isinstance(m, MaxLen)), None)
    unit = "characters" if field.annotation is str else "entries"
    if hi is not None:
        parts.append(f"{_number(lo or 0)} to {_number(hi)} {unit}")
    elif lo is not None:
        parts.append("not empty" if lo == 1 else f"at least {_number(lo)} {unit}")
    return "; ".join(parts)


def _default(field: FieldInfo) -> str:
    if field.default is not PydanticUndefined:
        value = field.default
    elif field.default_factory is not None:
        # the models' factories take no arguments (none reads the validated data)
        value = typing.cast("Callable[[], object]", field.default_factory)()
    else:
        return "**required**"
    if isinstance(value, BaseModel):
        return "(section defaults)"
    if isinstance(value, list) and value and isinstance(value[0], BaseModel):
        return json.dumps([v.model_dump(mode="json", exclude_defaults=True) for v in value])
    return f"`{json.dumps(value)}`"


def _models(root: type[BaseModel]) -> list[tuple[str, type[BaseModel]]]:
    out: list[tuple[str, type[BaseModel]]] = []
    seen: set[type] = set()

    def walk(path: str, model: type[BaseModel]) -> None:
        if model in seen:
            return
        seen.add(model)
        out.append((path, model))
        for name, field in model.model_fields.items():
            for arg in [field.annotation, *typing.get_args(field.annotation)]:
                inner = typing.get_args(arg) or (arg,)
                for t in inner:
                    if isinstance(t, type) and issubclass(t, BaseModel):
                        walk(f"{path}.{name}" if path else name, t)

    walk("", root)
    return out


def render_reference() -> str:
    """Markdown: one table per section (path, field, type, default, limits, meaning)."""
    lines: list[str] = []
    for path, model in _models(Mission):
        title = path or "top level"
        lines.append(f"### `{title}` ({model.__name__})")
        lines.append("")
        lines.append((model.__doc__ or "").strip().splitlines()[0])
        lines.append("")
        lines.append("| field | type | default | limits | meaning |")
        lines.append("|---|---|---|---|---|")
        for name, field in model.model_fields.items():
            desc = " ".join((field.description or "").split()).replace("|", "\\|")
            lines.append(f"| `{name}` | `{_type_name(field.annotation)}` | {_default(field)} | {_limits(field)} | {desc} |")
        lines.append("")
    return "\n".join(lines)


def write_reference(doc_path: str) -> None:
    """Replace the section between ``<!-- reference -->`` markers in ``doc_path`` with the rendered reference."""
    import re
    from pathlib import Path

    p = Path(doc_path)
    text = p.read_text()
    new = re.sub(
        r"<!-- reference -->\n.*<!-- /reference -->",
        lambda _: "<!-- reference -->\n" + render_reference() + "<!-- /reference -->",
        text,
        flags=re.S,
    )
    p.write_text(new)


if __name__ == "__main__":  # python -m swarmctl.mission.reference docs/missions.md
    import sys

    write_reference(sys.argv[1] if len(sys.argv) > 1 else "docs/missions.md")
