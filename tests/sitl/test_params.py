"""Parameter files and the two ArduPilot parameter-name families (< 4.7 and 4.7+)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.errors import VehicleError
from swarmctl.sitl.params import (
    RENAMED_4_7,
    STREAM_GROUPS,
    both_families,
    format_value,
    new_name,
    old_name,
    read_param_file,
    write_param_file,
)

OLD_NAMES = sorted(RENAMED_4_7) + [f"SR{n}_{g}" for n in range(7) for g in STREAM_GROUPS]


def test_the_47_renames_pinned() -> None:
    assert new_name("SYSID_THISMAV") == ("MAV_SYSID", 1.0)
    assert new_name("SYSID_MYGCS") == ("MAV_GCS_SYSID", 1.0)
    assert new_name("WPNAV_SPEED") == ("WP_SPD", 0.01)
    assert new_name("RTL_ALT") == ("RTL_ALT_M", 0.01)
    assert new_name("SR0_POSITION") == ("MAV1_POSITION", 1.0)
    assert new_name("SR2_EXTRA3") == ("MAV3_EXTRA3", 1.0)
    assert new_name("GUID_TIMEOUT") is None and new_name("SR0_NOT_A_GROUP") is None
    assert old_name("MAV0_POSITION") is None, "MAVn counts from 1"


@given(st.sampled_from(OLD_NAMES), st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_rename_round_trip(name: str, value: float) -> None:
    new, factor = new_name(name)
    back, back_factor = old_name(new)
    assert back == name
    assert value * factor * back_factor == pytest.approx(value, rel=1e-12, abs=1e-9)


def test_both_families_keeps_order_and_units() -> None:
    assert both_families({"SYSID_THISMAV": 2, "GUID_TIMEOUT": 1.5, "WPNAV_SPEED": 250}) == {
        "SYSID_THISMAV": 2, "MAV_SYSID": 2.0, "GUID_TIMEOUT": 1.5, "WPNAV_SPEED": 250, "WP_SPD": 2.5,
    }


def test_write_then_read(tmp_path: Path) -> None:
    path = write_param_file(tmp_path / "a" / "x.parm", {"SYSID_THISMAV": 3, "GUID_TIMEOUT": 0.25},
                            header="line one\nline two")
    text = path.read_text()
    assert text == "# line one\n# line two\nSYSID_THISMAV 3\nGUID_TIMEOUT 0.25\n"
    assert [(p.name, p.value, p.line_no) for p in read_param_file(path)] == [
        ("SYSID_THISMAV", 3.0, 3), ("GUID_TIMEOUT", 0.25, 4)]
    assert format_value(5.0) == "5" and format_value(0.1) == "0.1"


def test_read_accepts_commas_and_comments_and_names_bad_lines(tmp_path: Path) -> None:
    p = tmp_path / "p.parm"
    p.write_text("# c\nfence_enable,1  # trailing\n\nFENCE_RADIUS\t30\n")
    assert [(x.name, x.value) for x in read_param_file(p)] == [("FENCE_ENABLE", 1.0), ("FENCE_RADIUS", 30.0)]
    p.write_text("GOOD 1\nLONELY\n")
    with pytest.raises(VehicleError, match=r"p\.parm:2: expected 'NAME VALUE', got 'LONELY'"):
        read_param_file(p)
    p.write_text("X abc\n")
    with pytest.raises(VehicleError, match=r"p\.parm:1: value of X is not a number: 'abc'"):
        read_param_file(p)
    with pytest.raises(VehicleError, match="cannot read parameter file"):
        read_param_file(tmp_path / "missing.parm")
