"""Issue #15, problem 4: a mistyped key or choice in a mission file gets "did you mean" with the closest name."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.errors import MissionError
from swarmctl.mission import load_mission, mission_from_dict

BASE = {
    "name": "t",
    "drones": [{"start_m": [0, 0]}, {"start_m": [0, -3]}, {"start_m": [0, 3]}],
    "formation": {"shape": "triangle", "circumradius_m": 5},
}


def _error(data: dict) -> str:
    with pytest.raises(MissionError) as err:
        mission_from_dict(data, source="m.yaml")
    return str(err.value)


def test_a_mistyped_key_names_the_field_it_meant_at_every_depth(tmp_path: Path) -> None:
    p = tmp_path / "m.yaml"
    p.write_text("name: t\ndrones:\n  - start_m: [0, 0]\n  - {start_m: [0, -3]}\n  - {strat_m: [0, 3]}\n"
                 "formation: {shape: triangle, circumradius_m: 5, rotaton_deg: 10}\n"
                 "trainng: {seed: 1}\nsafety: {min_separaton_m: 1}\n")
    with pytest.raises(MissionError) as err:
        load_mission(p)
    text = str(err.value)
    assert "formation.rotaton_deg: unknown field (did you mean `rotation_deg`?)" in text
    assert "trainng: unknown field (did you mean `training`?)" in text
    assert "safety.min_separaton_m: unknown field (did you mean `min_separation_m`?)" in text
    assert "drones[2].strat_m: unknown field (did you mean `start_m`?)" in text
    assert str(p) in text


def test_a_key_like_nothing_gets_no_guess() -> None:
    text = _error({**BASE, "zzzqqq": 1})
    assert "zzzqqq: unknown field (check the spelling)" in text and "did you mean" not in text


def test_a_mistyped_choice_names_the_choice_it_meant() -> None:
    text = _error({**BASE, "formation": {"shape": "triangel", "circumradius_m": 5},
                   "training": {"starts": "jiter"}})
    assert "formation.shape: Input should be 'triangle', 'line', 'circle', 'grid' or 'v', got 'triangel' " \
           "(did you mean `triangle`?)" in text
    assert "training.starts: Input should be 'fixed', 'jitter' or 'random', got 'jiter' (did you mean `jitter`?)" \
        in text


@given(st.sampled_from(["rotation_deg", "min_separation_m", "start_jitter_m", "circumradius_m"]),
       st.integers(min_value=0, max_value=30))
def test_one_dropped_letter_is_always_recovered(name: str, at: int) -> None:
    from swarmctl.mission.load import did_you_mean

    i = at % len(name)
    assert did_you_mean(name[:i] + name[i + 1:], ["rotation_deg", "min_separation_m", "start_jitter_m",
                                                  "circumradius_m", "seed"]) == f" (did you mean `{name}`?)"
