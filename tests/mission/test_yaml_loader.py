"""The mission YAML reader: duplicate keys, nesting and alias bombs, and unbuildable values are plain errors."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from swarmctl.errors import MissionError
from swarmctl.mission import load_mission, mission_from_yaml
from swarmctl.mission.load import MAX_DEPTH, MAX_FILE_BYTES, MAX_NODES, parse_mission_yaml

TRIANGLE = (Path(__file__).resolve().parents[2] / "missions" / "triangle.yaml").read_text()


def refused(text: str, tmp_path: Path) -> str:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    with pytest.raises(MissionError) as ei:
        load_mission(p)
    assert ei.value.exit_code == 2 and str(ei.value).startswith(f"{p}: invalid YAML")
    return str(ei.value)


def test_duplicate_key_is_refused(tmp_path: Path) -> None:
    # PyYAML keeps the last of two equal keys without a word; a mission file must not.
    line = TRIANGLE.splitlines().index("altitude_m: 5.0") + 1
    text = TRIANGLE + "altitude_m: 50.0\n"
    msg = refused(text, tmp_path)
    assert f"at line {len(TRIANGLE.splitlines()) + 1}, column 1: duplicate key 'altitude_m' (first given at line {line})" in msg


def test_nested_duplicate_keys_are_refused(tmp_path: Path) -> None:
    nested = TRIANGLE.replace("training:\n", "training:\n  seed: 1\n  batch_size: 8\n  seed: 2\n")
    assert "duplicate key 'seed' (first given at line" in refused(nested, tmp_path)
    flow = TRIANGLE.replace("arena: {x_min_m: -10.0,", "arena: {x_min_m: -10.0, x_min_m: -9.0,")
    assert "duplicate key 'x_min_m'" in refused(flow, tmp_path)
    in_a_list = TRIANGLE.replace("    - {threshold_m: 2.0}", "    - {threshold_m: 2.0, threshold_m: 2.5}")
    assert "duplicate key 'threshold_m'" in refused(in_a_list, tmp_path)


def test_merge_keys_may_be_overridden() -> None:
    # `<<: *anchor` then a key of the anchor is YAML's override, not a duplicate.
    text = TRIANGLE.replace("arena: {x_min_m: -10.0, x_max_m: 10.0, y_min_m: -10.0, y_max_m: 10.0}",
                            "arena: &box {x_min_m: -10.0, x_max_m: 10.0, y_min_m: -10.0, y_max_m: 10.0}")
    assert "\nsafety:\n" in text  # the triangle's own safety section, after the arena: the anchor is defined
    text = text.replace("\nsafety:\n", "\nsafety:\n  geofence:\n    <<: *box\n    x_max_m: 9.0\n")
    m = mission_from_yaml(text)
    assert m.safety.geofence is not None and (m.safety.geofence.x_min_m, m.safety.geofence.x_max_m) == (-10.0, 9.0)


@pytest.mark.parametrize("opener", ["[", "{a: ", "- "])
def test_deep_nesting_is_a_plain_error(opener: str, tmp_path: Path) -> None:
    # 100,000 levels ran PyYAML's recursive composer out of stack: a RecursionError traceback.
    n = 100_000 if opener != "- " else 500  # block nesting needs n^2 characters of indentation
    if opener == "- ":
        text = "name: t\ndrones:\n" + "".join("  " * i + "- \n" for i in range(n))
    else:
        closer = "]" if opener == "[" else "}"
        text = "name: " + opener * n + "1" + closer * n + "\n"
    t0 = time.perf_counter()
    msg = refused(text, tmp_path)
    assert f"nested deeper than {MAX_DEPTH} levels" in msg
    assert time.perf_counter() - t0 < 5


def test_nesting_limit_is_exact() -> None:
    # The top-level mapping is level 1 and a scalar counts: `name: [[1]]` is 4 deep.
    def nested(levels: int) -> str:
        return "name: " + "[" * (levels - 2) + "1" + "]" * (levels - 2) + "\n"

    assert parse_mission_yaml(nested(MAX_DEPTH))["name"] is not None
    with pytest.raises(MissionError, match="nested deeper than"):
        parse_mission_yaml(nested(MAX_DEPTH + 1))


def test_billion_laughs_is_a_plain_error(tmp_path: Path) -> None:
    # Ten aliases of ten aliases of ... expands to 10^9 leaves: refused from the node graph, nothing expanded.
    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 10)]
    t0 = time.perf_counter()
    msg = refused("\n".join(lines) + "\n", tmp_path)
    assert f"expands to more than {MAX_NODES:,}".replace(",", "") in msg.replace(",", "")
    assert time.perf_counter() - t0 < 2


def test_aliases_nested_past_the_depth_limit_are_refused(tmp_path: Path) -> None:
    depth = MAX_DEPTH // 2
    lines = ["a0: &a0 " + "[" * depth + "1" + "]" * depth]
    lines += [f"a{i}: &a{i} " + "[" * depth + f"*a{i - 1}" + "]" * depth for i in range(1, 3)]
    assert "nests deeper than" in refused("\n".join(lines) + "\n", tmp_path)


def test_a_recursive_alias_is_a_plain_error(tmp_path: Path) -> None:
    assert "an alias refers to a node that contains it" in refused("name: &a [*a]\n", tmp_path)


@pytest.mark.parametrize(("value", "problem"), [
    ("1" * 5000, "Exceeds the limit"),  # Python refuses to build a 5,000-digit int from text
    ("2024-13-45", "month must be in 1..12"),  # a YAML timestamp with no 13th month
])
def test_values_python_cannot_build_are_plain_errors(value: str, problem: str, tmp_path: Path) -> None:
    msg = refused(TRIANGLE.replace("altitude_m: 5.0", f"altitude_m: {value}"), tmp_path)
    assert "can't read this value" in msg and problem in msg and "at line 6, column 13" in msg


def test_a_huge_file_is_refused_before_parsing(tmp_path: Path) -> None:
    p = tmp_path / "m.yaml"
    p.write_text(TRIANGLE + "#" * MAX_FILE_BYTES + "\n")
    with pytest.raises(MissionError, match=r"m\.yaml: the file is larger than 1 MiB"):
        load_mission(p)
