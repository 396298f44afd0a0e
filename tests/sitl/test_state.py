"""The state file model and its one reader (``swarmctl.sitl.state``): whatever bytes are in ``state.json``, reading
it gives a validated ``FleetState`` or a ``VehicleError`` naming the file (and the instance at fault)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmctl.errors import MissionError, VehicleError
from swarmctl.sitl.state import FleetState, InstanceState, check_run_dir, read_state, state_path, write_state


def _instance(drone_id: int) -> InstanceState:
    return InstanceState(drone_id=drone_id, sysid=drone_id + 1, pid=1000 + drone_id, pgid=1000 + drone_id,
                         pid_start_ticks=5, instance=drone_id, workdir="/w", log_path="/w/sitl.log",
                         flight_port=14540 + drone_id, status_port=14640 + drone_id,
                         mavsdk_url="udpin://127.0.0.1:14540", pymavlink_url="udpin:127.0.0.1:14540",
                         status_url="udpin:127.0.0.1:14640", home=(1.0, 2.0, 3.0), argv=("python", "-m", "x"))


def _state(tmp_path: Path) -> FleetState:
    return FleetState(run_dir=str(tmp_path), binary="python", version="v", speedup=2.0, surrogate=True,
                      mission_path=None, mission_name="m", origin=(1.0, 2.0, 3.0), detached=True, owner_pid=1,
                      created_unix=0.0, instances=(_instance(0), _instance(1)))


def _raw(tmp_path: Path) -> dict:
    return json.loads(_state(tmp_path).to_json())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=300))
def test_any_bytes_read_as_a_state_or_a_plain_error(tmp_path: Path, data: bytes) -> None:
    state_path(tmp_path).write_bytes(data)
    try:
        read_state(tmp_path)
    except VehicleError as err:
        assert str(state_path(tmp_path)) in str(err)


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
                     lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
                     max_leaves=12)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(sorted(InstanceState.__dataclass_fields__)), value=_json)
def test_any_value_in_an_instance_field_validates_or_is_a_plain_error(tmp_path: Path, field: str, value: object) -> None:
    raw = _raw(tmp_path)
    raw["instances"][1][field] = value
    state_path(tmp_path).write_text(json.dumps(raw))
    try:
        state = read_state(tmp_path)
    except VehicleError as err:
        assert "instances[1]" in str(err) and field in str(err), str(err)
    else:
        assert isinstance(state.instances[1], InstanceState)
        assert state.instances[1].pid > 1 and state.instances[1].pgid > 1, "never a pid that kill() widens"


def test_random_bytes_are_a_plain_error_naming_the_file(tmp_path: Path) -> None:
    state_path(tmp_path).write_bytes(b"\xff\xfe" + os.urandom(64))  # not UTF-8, not JSON
    with pytest.raises(VehicleError, match=r"cannot read the SITL state file .*state\.json: it is not JSON"):
        read_state(tmp_path)


def test_an_invalid_instance_is_named_with_its_drone(tmp_path: Path) -> None:
    raw = _raw(tmp_path)
    raw["instances"][1]["pid"] = 0  # os.kill(0, ...) would signal the caller's own process group
    del raw["instances"][0]["pid_start_ticks"]
    state_path(tmp_path).write_text(json.dumps(raw))
    with pytest.raises(VehicleError) as e:
        read_state(tmp_path)
    text = str(e.value)
    assert f"the SITL state file {state_path(tmp_path)} is not one this swarmctl wrote" in text
    assert "instances[1] (uav_1): pid: Input should be greater than 1" in text
    assert "instances[0] (uav_0): pid_start_ticks: Field required" in text


def test_unknown_keys_and_schemas_are_refused(tmp_path: Path) -> None:
    raw = _raw(tmp_path)
    raw["kill_everything"] = True
    raw["schema"] = 2
    state_path(tmp_path).write_text(json.dumps(raw))
    with pytest.raises(VehicleError, match=r"kill_everything: Unexpected keyword argument") as e:
        read_state(tmp_path)
    assert "schema: Input should be 1" in str(e.value)


def test_round_trip(tmp_path: Path) -> None:
    write_state(tmp_path, _state(tmp_path))
    assert read_state(tmp_path) == _state(tmp_path)


def test_a_run_dir_that_is_a_file_is_a_mission_error(tmp_path: Path) -> None:
    f = tmp_path / "f"
    f.write_text("")
    for rd, what in ((f, "is a file, not a directory"), (f / "sub", f"cannot be created: {f} is not a directory")):
        with pytest.raises(MissionError, match=f"the run directory {rd} {what}"):
            read_state(rd)
        with pytest.raises(MissionError):
            state_path(rd)
    assert check_run_dir(tmp_path / "new" / "dir") == tmp_path / "new" / "dir"
