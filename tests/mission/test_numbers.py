"""Every number in a mission is finite, strictly a number, and inside a range a copter can fly (issue #11).

The resolved triangle (missions/triangle.yaml with every default filled in) is the test bed: each of its leaves is
mutated to non-finite values, booleans, strings and out-of-range numbers, and every mutant must either be refused
with the field's path or load and then simulate to finite states.
"""

from __future__ import annotations

import copy
import itertools
import math
import types
import typing
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from annotated_types import Ge, Gt, Le, Lt
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import Strict

from swarmctl.errors import MissionError
from swarmctl.mission import dump_mission, load_mission, mission_from_dict, mission_from_yaml
from swarmctl.mission.load import format_loc
from swarmctl.mission.models import (
    CONTROL_PERIOD_RANGE_S,
    MAX_ACCEL_M_S2,
    MAX_COORD_M,
    MAX_DELAY_S,
    MAX_SPEED_M_S,
    MAX_STEPS,
    TIME_CONSTANT_RANGE_S,
    Mission,
)
from swarmctl.mission.reference import _models

ROOT = Path(__file__).resolve().parents[2]
TRIANGLE = ROOT / "missions" / "triangle.yaml"
RESOLVED: dict[str, Any] = yaml.safe_load(dump_mission(load_mission(TRIANGLE)))
"""The resolved triangle as plain data (what `swarmctl mission show` prints)."""

Path_ = tuple[str | int, ...]


def leaves(x: Any, path: Path_ = ()) -> list[tuple[Path_, Any]]:
    """Every scalar (or null) leaf of nested dicts and lists, with its path."""
    if isinstance(x, dict):
        return [leaf for k, v in x.items() for leaf in leaves(v, (*path, k))]
    if isinstance(x, list):
        return [leaf for i, v in enumerate(x) for leaf in leaves(v, (*path, i))]
    return [(path, x)]


def is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


NUMERIC = [p for p, v in leaves(RESOLVED) if is_number(v)]
NULLS = [p for p, v in leaves(RESOLVED) if v is None]  # optional fields, several of them numbers
FLOAT_NULLS = [("formation", "circumradius_m"), ("formation", "side_m"), ("formation", "spacing_m"),
               ("reward", "near_radius_m")]
ALL_LEAVES = [p for p, _ in leaves(RESOLVED)]


def mutated(changes: dict[Path_, Any]) -> dict[str, Any]:
    """A deep copy of the resolved triangle with the leaves at ``changes``' paths replaced."""
    data: dict[str, Any] = copy.deepcopy(RESOLVED)
    for path, value in changes.items():
        node: Any = data
        for part in path[:-1]:
            node = node[part]
        node[path[-1]] = value
    return data


def refusal(changes: dict[Path_, Any], tmp_path: Path | None = None) -> MissionError:
    """The MissionError the mutant must raise: validated as data (fast), or written to a file and loaded."""
    source = "mutant.yaml"
    with pytest.raises(MissionError) as ei:
        if tmp_path is None:
            mission_from_dict(mutated(changes), source=source)
        else:
            p = tmp_path / source
            p.write_text(yaml.safe_dump(mutated(changes), sort_keys=False))
            source = str(p)
            load_mission(p)
    assert ei.value.exit_code == 2
    assert str(ei.value).startswith(f"{source}: "), "the error names the file"
    return ei.value


def test_the_walk_sees_the_whole_resolved_mission() -> None:
    # Guards the walks below: a resolved mission has ~100 numbers (targets, starts, ranges, origin, ...).
    assert len(NUMERIC) >= 90
    for inside_a_list in (("formation", "targets_m", 1, 0), ("drones", 2, "start_m", 1),
                          ("dynamics", "randomize", "delay_s", 1), ("origin", "alt_m"), ("safety", "hold_grace_s")):
        assert inside_a_list in NUMERIC


def test_every_nonfinite_mutation_of_the_resolved_triangle_is_refused(tmp_path: Path) -> None:
    refused = 0
    for path, bad in itertools.product(NUMERIC + NULLS, (math.inf, -math.inf, math.nan)):
        err = refusal({path: bad})
        assert f"  {format_loc(path)}: " in str(err), (path, bad, str(err))
        if path in NUMERIC or path in FLOAT_NULLS:
            assert "finite number" in str(err) or "valid integer" in str(err), (path, str(err))
        refused += 1
    assert refused == 3 * len(NUMERIC + NULLS) >= 300
    # The same through a file, as `swarmctl mission validate` reads it (YAML .inf / -.inf / .nan).
    for path in (("altitude_m",), ("safety", "telemetry_timeout_s"), ("formation", "targets_m", 1, 0)):
        for bad in (math.inf, -math.inf, math.nan):
            assert f"  {format_loc(path)}: Input should be a finite number" in str(refusal({path: bad}, tmp_path))


def test_nonfinite_numbers_name_their_path_and_value() -> None:
    with pytest.raises(MissionError) as ei:
        mission_from_dict(mutated({("formation", "targets_m", 1, 0): math.nan, ("safety", "hold_grace_s"): math.inf,
                                   ("origin", "alt_m"): -math.inf}), source="m.yaml")
    text = str(ei.value)
    assert "3 invalid fields" in text
    assert "formation.targets_m[1][0]: Input should be a finite number, got .nan" in text
    assert "safety.hold_grace_s: Input should be a finite number, got .inf" in text
    assert "origin.alt_m: Input should be a finite number, got -.inf" in text


def test_start_jitter_inf_is_refused(tmp_path: Path) -> None:
    # It used to reach numpy's uniform() and die there with an OverflowError traceback.
    err = refusal({("training", "start_jitter_m"): math.inf}, tmp_path)
    assert "training.start_jitter_m: Input should be a finite number" in str(err)
    err = refusal({("training", "start_jitter_m"): 1e300}, tmp_path)
    assert "training.start_jitter_m: Input should be less than or equal to 100" in str(err)


def test_bool_is_not_a_number(tmp_path: Path) -> None:
    # YAML `altitude_m: true` was taken as 1.0; every number field refuses booleans.
    for path in NUMERIC:
        err = refusal({path: True})
        assert f"  {format_loc(path)}: " in str(err) and "true is a boolean, not a number" in str(err), path
    p = tmp_path / "m.yaml"
    p.write_text(TRIANGLE.read_text().replace("altitude_m: 5.0", "altitude_m: true"))
    with pytest.raises(MissionError, match=r"altitude_m: Input should be a valid number: true is a boolean"):
        load_mission(p)


def test_number_is_not_a_bool() -> None:
    for value in (1, 0, 1.0, "true"):
        with pytest.raises(MissionError, match=r"arena\.terminate_on_exit: Input should be a valid boolean"):
            mission_from_dict(mutated({("arena", "terminate_on_exit"): value}))
    assert mission_from_yaml(TRIANGLE.read_text().replace("y_max_m: 10.0}", "y_max_m: 10.0, terminate_on_exit: yes}")
                             ).arena.terminate_on_exit is True


def test_strings_are_not_numbers_but_ints_are() -> None:
    with pytest.raises(MissionError, match=r"altitude_m: Input should be a valid number, got the string '5'"):
        mission_from_dict(mutated({("altitude_m",): "5"}))
    with pytest.raises(MissionError, match=r"training\.batch_size: Input should be a valid integer"):
        mission_from_dict(mutated({("training", "batch_size"): 64.0}))
    m = mission_from_dict(mutated({("altitude_m",): 7, ("formation", "targets_m", 0, 1): -5}))
    assert m.altitude_m == 7.0 and isinstance(m.altitude_m, float)


def test_yaml_exponents_without_a_dot_are_numbers() -> None:
    # PyYAML (YAML 1.1) reads 5e-4 as a string; with strict numbers that would refuse a learning rate.
    text = TRIANGLE.read_text().replace("training:\n", "training:\n  lr_actor: 5e-4\n  lr_critic: 1.0e-3\n")
    m = mission_from_yaml(text)
    assert (m.training.lr_actor, m.training.lr_critic) == (5e-4, 1e-3)


@pytest.mark.parametrize(
    ("path", "bad", "good"),
    [
        (("altitude_m",), 121.0, 120.0),
        (("altitude_m",), 0.0, 0.5),
        (("origin", "alt_m"), 9001.0, 8849.0),
        (("origin", "alt_m"), -501.0, -430.0),
        (("control_period_s",), CONTROL_PERIOD_RANGE_S[0] / 2, CONTROL_PERIOD_RANGE_S[0]),
        (("control_period_s",), CONTROL_PERIOD_RANGE_S[1] * 2, CONTROL_PERIOD_RANGE_S[1]),
        (("dynamics", "max_speed_m_s"), MAX_SPEED_M_S + 1, MAX_SPEED_M_S),
        (("safety", "max_speed_m_s"), 31.0, 12.0),
        (("dynamics", "max_accel_m_s2"), MAX_ACCEL_M_S2 + 1, 9.8),
        (("dynamics", "time_constant_s"), 0.001, TIME_CONSTANT_RANGE_S[0]),
        (("dynamics", "delay_s"), MAX_DELAY_S + 0.1, MAX_DELAY_S),
        (("dynamics", "randomize", "delay_s", 1), 3.0, 2.0),
        (("dynamics", "randomize", "max_accel_m_s2", 0), 0.0, 0.5),
        (("safety", "telemetry_timeout_s"), 61.0, 60.0),
        (("safety", "hold_grace_s"), 601.0, 600.0),
        (("safety", "min_separation_m"), 101.0, 2.0),
        (("telemetry", "command_window_s"), 3600.0, 60.0),
        (("training", "start_jitter_m"), 101.0, 1.0),
        (("training", "seed"), -1, 2**32 - 1),
        (("training", "num_envs"), 10**6, 64),
        (("training", "buffer_size"), 10**9, 10**6),
        (("training", "actor_hidden", 0), 10**6, 256),
        (("reward", "r_crash"), 1e7, 1e3),
        (("arena", "x_max_m"), MAX_COORD_M + 1, 50.0),
        (("curriculum", "stages", 0, "threshold_m"), 1e5, 4.0),
    ],
)
def test_out_of_range_numbers_are_refused_with_their_path(path: Path_, bad: float, good: float) -> None:
    with pytest.raises(MissionError) as ei:
        mission_from_dict(mutated({path: bad}), source="m.yaml")
    assert f"  {format_loc(path)}: Input should be " in str(ei.value) and ", got " in str(ei.value)
    mission_from_dict(mutated({path: good}))  # the limit itself, or a sane value near it, loads


def test_too_many_drones_is_refused_before_the_pairwise_checks() -> None:
    # 255 drones: beyond MAVLink's sysids (and a 100,000-drone file would otherwise allocate 10^10 distances).
    data = {**RESOLVED, "drones": [{"start_m": [i % 10, i // 10]} for i in range(255)]}
    with pytest.raises(MissionError, match=r"drones: List should have at most 254 items"):
        mission_from_dict(data)


def _number_leaves(annotation: object, metadata: list[object]) -> list[tuple[type, list[object]]]:
    """Every float/int/bool inside a field's annotation, with the metadata that applies to it."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return _number_leaves(args[0], [*metadata, *annotation.__metadata__])  # type: ignore[attr-defined]
    if annotation in (float, int, bool):
        return [(typing.cast(type, annotation), metadata)]
    if origin in (typing.Union, types.UnionType):
        return [leaf for a in args for leaf in _number_leaves(a, metadata)]
    return [leaf for a in args for leaf in _number_leaves(a, [])]


def _schema_numbers() -> list[tuple[str, type, list[object]]]:
    out = []
    for path, model in _models(Mission):
        for name, field in model.model_fields.items():
            for t, meta in _number_leaves(field.annotation, list(field.metadata)):
                out.append((f"{path + '.' if path else ''}{name}", t, meta))
    return out


def test_every_number_field_is_strict_and_bounded_on_both_sides() -> None:
    # Guards new fields too: a bare `float` would take `true` as 1; a missing bound lets 1e300 through.
    numbers = _schema_numbers()
    assert len(numbers) >= 70
    for name, t, meta in numbers:
        assert any(isinstance(m, Strict) for m in meta), f"{name} ({t.__name__}) is not strict"
        if t is bool:
            continue
        assert any(isinstance(m, Gt | Ge) for m in meta), f"{name} has no lower bound"
        assert any(isinstance(m, Lt | Le) for m in meta), f"{name} has no upper bound"
    assert Mission.model_config.get("allow_inf_nan") is False


def test_every_shipped_and_test_mission_still_loads() -> None:
    for p in [*sorted((ROOT / "missions").rglob("*.yaml")), ROOT / "tests" / "learn" / "tiny_mission.yaml"]:
        load_mission(p)


# -- what loads, flies finitely -----------------------------------------------------------------------------

def simulate_finitely(m: Mission, steps: int) -> None:
    """A few greedy steps of the surrogate (2 envs); every state, observation, reward and metric is finite."""
    from swarmctl.envs import FormationEnv
    from swarmctl.pipeline.policy import resolve_policy

    env = FormationEnv(m, num_envs=2, seed=0)
    controller = resolve_policy("greedy", m).controller
    obs, info = env.reset()
    assert np.isfinite(obs).all() and np.isfinite(info["pos_m"]).all()
    for _ in range(steps):
        obs, rewards, _, _, info = env.step(controller(obs, env.world.pos_m, env.world.vel_m_s, env.targets_m))
        for name, arr in (("obs", obs), ("rewards", rewards), ("pos_m", env.world.pos_m),
                          ("vel_m_s", env.world.vel_m_s), ("dist_m", info["dist_m"]),
                          ("reward_terms", info["reward_terms"]), ("min_separation_m", info["min_separation_m"])):
            assert np.isfinite(arr).all(), f"{name} is not finite: {arr}"


LEAF_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e4, 1e4),
    st.floats(-2.0, 2.0),
    st.integers(-(2**40), 2**40),
    st.integers(-3, 300),
    st.sampled_from([0, 0.0, -0.0, 1e-300, 5e-324, 1e300, -1e300, 2**64, True, False, None, "", "5", ".inf", "nan"]),
    st.text(max_size=4),
)


def check_mutant(changes: dict[Path_, Any]) -> None:
    """The property: a mutant is refused with a field path, or loads and simulates finitely."""
    try:
        m = mission_from_dict(mutated(changes), source="mutant.yaml")
    except MissionError as err:
        assert err.exit_code == 2 and str(err).startswith("mutant.yaml: ")
        lines = [ln.strip() for ln in str(err).splitlines()[1:]]
        assert lines, f"no field lines in {err}"
        mutated_locs = [format_loc(p) for p in changes]
        for ln in lines:
            loc = ln.split(": ", 1)[0]
            # a field error is at a mutated path or a section holding one; a cross-field one names its fields
            assert any(m_loc == loc or m_loc.startswith((loc + ".", loc + "[")) for m_loc in mutated_locs) or (
                loc == "(top level)" and (any(k in ln for k in ("drones[", "formation", "reward.s2_m"))
                                          or any(m_loc in ln for m_loc in mutated_locs))
            ), (ln, mutated_locs)
        return
    try:
        simulate_finitely(m, steps=4)
    except MissionError as err:  # a plain, user-fixable refusal at the first reset is fine, a NaN is not
        assert "could not place" in str(err) and err.hint and "start_jitter_m" in err.hint, str(err)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(paths=st.lists(st.sampled_from(ALL_LEAVES), min_size=1, max_size=3, unique=True), data=st.data())
def test_any_mutant_is_refused_with_a_path_or_simulates_finitely(paths: list[Path_], data: st.DataObject) -> None:
    check_mutant({p: data.draw(LEAF_VALUES, label=format_loc(p)) for p in paths})


@pytest.mark.slow
@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(paths=st.lists(st.sampled_from(ALL_LEAVES), min_size=1, max_size=6, unique=True), data=st.data())
def test_any_mutant_is_refused_with_a_path_or_simulates_finitely_many(paths: list[Path_], data: st.DataObject) -> None:
    check_mutant({p: data.draw(LEAF_VALUES, label=format_loc(p)) for p in paths})


def corner_mission(model: str, period_s: float, tau_s: float, substeps: int, fast: bool) -> Mission:
    """The triangle at one corner of the accepted dynamics: fastest and hardest-accelerating with the longest
    delay (``fast``), or slowest and softest with none; randomized over the whole accepted ranges."""
    speed, accel, delay = (MAX_SPEED_M_S, MAX_ACCEL_M_S2, MAX_DELAY_S) if fast else (0.01, 0.01, 0.0)
    data = mutated({("control_period_s",): period_s, ("dynamics", "model"): model,
                    ("dynamics", "time_constant_s"): tau_s, ("dynamics", "substeps"): substeps,
                    ("dynamics", "max_speed_m_s"): speed, ("safety", "max_speed_m_s"): speed,
                    ("dynamics", "max_accel_m_s2"): accel, ("dynamics", "delay_s"): delay,
                    ("training", "max_steps_per_episode"): MAX_STEPS})
    data["dynamics"]["randomize"] = {"max_accel_m_s2": [0.01, MAX_ACCEL_M_S2], "delay_s": [0.0, MAX_DELAY_S],
                                     "time_constant_s": list(TIME_CONSTANT_RANGE_S)}
    return mission_from_dict(data)


CORNERS = list(itertools.product(["guided", "lag"], CONTROL_PERIOD_RANGE_S, TIME_CONSTANT_RANGE_S, [1, 100],
                                 [True, False]))


@pytest.mark.parametrize(("model", "period_s", "tau_s", "substeps", "fast"), CORNERS)
def test_dynamics_at_the_limits_stay_finite(model: str, period_s: float, tau_s: float, substeps: int,
                                            fast: bool) -> None:
    simulate_finitely(corner_mission(model, period_s, tau_s, substeps, fast), steps=15)


@pytest.mark.slow
@pytest.mark.parametrize(("model", "period_s", "tau_s", "substeps", "fast"), CORNERS)
def test_dynamics_at_the_limits_stay_finite_for_long(model: str, period_s: float, tau_s: float, substeps: int,
                                                     fast: bool) -> None:
    simulate_finitely(corner_mission(model, period_s, tau_s, substeps, fast), steps=1000)
