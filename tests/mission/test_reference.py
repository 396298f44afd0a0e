"""docs/missions.md explains every mission field: its reference section is exactly what the models render."""

from __future__ import annotations

import re
from pathlib import Path

from swarmctl.mission.models import Mission
from swarmctl.mission.reference import _models, render_reference

DOC = Path(__file__).resolve().parents[2] / "docs" / "missions.md"


def test_doc_reference_matches_the_models() -> None:
    text = DOC.read_text()
    m = re.search(r"<!-- reference -->\n(.*)<!-- /reference -->", text, flags=re.S)
    assert m, "docs/missions.md lost its reference markers"
    assert m.group(1) == render_reference(), (
        "docs/missions.md is out of date: run `python -m swarmctl.mission.reference docs/missions.md`"
    )


def test_every_field_has_a_description() -> None:
    for path, model in _models(Mission):
        for name, field in model.model_fields.items():
            assert field.description, f"{path or 'top level'}.{name} has no docstring"
