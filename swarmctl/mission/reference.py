"""The mission field reference in docs/missions.md, rendered from the models themselves.

Each model's attribute docstrings are the single source of truth; a test checks that the committed doc
holds exactly what this renders, so the doc can't drift from the code (`swarmctl mission reference`).
"""

from __future__ import annotations

import json
import typing
from collections.abc import Callable

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from swarmctl.mission.models import Mission


def _type_name(annotation: object) -> str:
    text = str(annotation).replace("typing.", "").replace("swarmctl.mission.models.", "")
    text = text.replace("<class '", "").replace("'>", "")
    return text.replace("NoneType", "None").replace("|", "\\|")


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
    """Markdown: one table per section (path, field, type, default, meaning)."""
    lines: list[str] = []
    for path, model in _models(Mission):
        title = path or "top level"
        lines.append(f"### `{title}` ({model.__name__})")
        lines.append("")
        lines.append((model.__doc__ or "").strip().splitlines()[0])
        lines.append("")
        lines.append("| field | type | default | meaning |")
        lines.append("|---|---|---|---|")
        for name, field in model.model_fields.items():
            desc = " ".join((field.description or "").split()).replace("|", "\\|")
            lines.append(f"| `{name}` | `{_type_name(field.annotation)}` | {_default(field)} | {desc} |")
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
