"""Tiny missions for fast learner tests (tests/learn/tiny_mission.yaml, with overrides)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from swarmctl.mission import Mission, mission_from_dict

TINY: dict[str, Any] = yaml.safe_load((Path(__file__).resolve().parents[1] / "learn" / "tiny_mission.yaml").read_text())
"""The tiny mission as loaded from YAML (a dict; build a ``Mission`` with ``tiny_mission``)."""


def tiny_mission(**overrides: Any) -> Mission:
    """The tiny mission, with top-level fields replaced; a dict override is merged into that section."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in TINY.items()}
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return mission_from_dict(data, source="<tiny test mission>")
