"""The one mission loader: every way a file can be bad gives one MissionError naming it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.errors import MissionError
from swarmctl.mission import dump_mission, load_mission, mission_from_dict

MISSIONS = sorted(Path(__file__).resolve().parents[2].joinpath("missions").rglob("*.yaml"))  # missions/hard/ too

BASE = {
    "name": "t",
    "drones": [{"start_m": [0, 0]}, {"start_m": [0, -3]}, {"start_m": [0, 3]}],
    "formation": {"targets_m": [[0, -5], [-4.33, 2.5], [4.33, 2.5]]},
}


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    return p


def test_shipped_missions_exist_and_load() -> None:
    assert len(MISSIONS) >= 7
    for p in MISSIONS:
        m = load_mission(p)
        assert m.targets_m.shape == (m.n_drones, 2)


def test_triangle_is_the_papers_experiment() -> None:
    m = load_mission(Path(__file__).resolve().parents[2] / "missions" / "triangle.yaml")
    np.testing.assert_allclose(m.starts_m, [[0, 0], [0, -3], [0, 3]])
    np.testing.assert_allclose(m.targets_m, [[0, -5], [-4.33, 2.5], [4.33, 2.5]])
    # The points form an equilateral triangle of circumradius 5 m (side 8.66 m), not side 5 m.
    np.testing.assert_allclose(np.linalg.norm(m.targets_m, axis=1), 5.0, atol=0.01)
    assert m.curriculum.thresholds_m == [3.0, 2.0, 1.0]
    t = m.training
    assert (t.batch_size, t.lr_actor, t.lr_critic, t.gamma, t.buffer_size, t.tau) == (64, 5e-4, 1e-3, 0.85, 15000, 0.005)
    assert (t.actor_hidden, t.critic_hidden) == ([64, 32, 16], [64, 32, 32])
    assert m.control_period_s == 0.3


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match=r"nope\.yaml: no such mission file"):
        load_mission(tmp_path / "nope.yaml")


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="is a directory"):
        load_mission(tmp_path)


def test_invalid_yaml_names_the_line(tmp_path: Path) -> None:
    p = write(tmp_path, "name: t\ndrones:\n  - start_m: [0, 0\nformation: {}\n")
    with pytest.raises(MissionError, match=r"m\.yaml: invalid YAML at line \d+, column \d+") as ei:
        load_mission(p)
    assert ei.value.exit_code == 2


def test_not_a_mapping(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="must be a YAML mapping"):
        load_mission(write(tmp_path, "- a\n- b\n"))


def test_three_bad_fields_are_all_listed_with_paths(tmp_path: Path) -> None:
    doc = yaml.safe_dump(
        {
            **BASE,
            "drones": [{"start_m": [0, 0]}, {"start_m": [0, -3]}, {"start_m": "north"}],
            "altitude_m": -5,
            "trainng": {"gamma": 0.9},
        }
    )
    with pytest.raises(MissionError) as ei:
        load_mission(write(tmp_path, doc))
    text = str(ei.value)
    assert "3 invalid fields" in text
    assert "drones[2].start_m:" in text
    assert "altitude_m: Input should be greater than 0" in text
    assert "trainng: unknown field" in text


@pytest.mark.parametrize(
    ("patch", "pattern"),
    [
        ({"formation": {"targets_m": [[0, -5], [1, 1]]}}, "targets_m has 2 points but there are 3 drones"),
        ({"drones": [{"start_m": [0, 0]}, {"start_m": [0, -3]}, {"start_m": [0, 30]}]}, r"drones\[2\]\.start_m \[0\.0, 30\.0\] is outside the arena"),
        ({"formation": {"targets_m": [[0, -5], [-4.33, 2.5], [40, 2.5]]}}, "formation target 2 .* is outside the arena"),
        ({"formation": {"targets_m": [[0, -5], [0, -5.2], [4.33, 2.5]]}}, r"formation slots 0 and 1 are 0\.200 m apart"),
        ({"curriculum": {"stages": [{"threshold_m": 2}, {"threshold_m": 3}]}}, "stage thresholds must strictly decrease"),
        ({"formation": {"targets_m": [[0, 1], [1, 0], [2, 2]], "shape": "line", "spacing_m": 2}}, "exactly one of targets_m or shape"),
        ({"formation": {"shape": "circle"}}, "needs exactly one of circumradius_m or side_m"),
        ({"formation": {"shape": "grid"}}, "needs spacing_m"),
        ({"reward": {"s1_m": 0.4, "s2_m": 0.5}}, "need s2_m < s1_m"),
        ({"arena": {"x_min_m": 5, "x_max_m": -5}}, "need x_min_m < x_max_m"),
        ({"observation": "global"}, "observation: Input should be 'joint', 'local', 'relative' or 'neighbours'"),
        ({"drones": [{"start_m": [0, 0]}, {"start_m": [0, 0.1]}, {"start_m": [0, 3]}]}, r"drones\[0\] and drones\[1\] start 0\.100 m apart"),
    ],
)
def test_cross_field_errors(patch: dict, pattern: str) -> None:
    with pytest.raises(MissionError, match=pattern):
        mission_from_dict({**BASE, **patch}, source="x.yaml")


def test_triangle_shape_needs_three_drones() -> None:
    data = {**BASE, "drones": [{"start_m": [0, 0]}, {"start_m": [0, 3]}], "formation": {"shape": "triangle", "side_m": 5}}
    with pytest.raises(MissionError, match="'triangle' needs 3 drones, the mission has 2"):
        mission_from_dict(data)


def test_models_are_frozen() -> None:
    m = mission_from_dict(BASE)
    with pytest.raises(Exception, match="frozen"):
        m.name = "other"  # type: ignore[misc]
    assert not m.targets_m.flags.writeable


finite = st.floats(-8, 8, allow_nan=False, allow_infinity=False)


@given(
    gamma=st.floats(0.5, 0.99),
    period=st.floats(0.05, 1.0),
    obs=st.sampled_from(["joint", "local", "relative"]),
    dx=finite,
    rot=st.floats(-180, 180),
    assignment=st.sampled_from(["fixed", "optimal"]),
)
def test_dump_and_load_round_trip(gamma: float, period: float, obs: str, dx: float, rot: float, assignment: str) -> None:
    data = {
        **BASE,
        "control_period_s": period,
        "observation": obs,
        "training": {"gamma": gamma},
        "drones": [{"start_m": [dx, 0]}, {"start_m": [dx, -3]}, {"start_m": [dx, 3], "connect": "udpin://0.0.0.0:14542"}],
        "formation": {"shape": "triangle", "circumradius_m": 5, "rotation_deg": rot, "assignment": assignment},
    }
    m = mission_from_dict(data)
    again = mission_from_dict(yaml.safe_load(dump_mission(m)))
    assert again == m
    np.testing.assert_array_equal(again.targets_m, m.targets_m)
    assert again.fingerprint() == m.fingerprint()


def test_fields_added_later_leave_the_recorded_fingerprints_alone() -> None:
    # The triangle's fingerprint as runs and checkpoints recorded it before the sequence, reform and settle fields
    # existed: fields added at their default must not change it (Mission.fingerprint, ADDED_AT_DEFAULT).
    m = load_mission(Path(__file__).resolve().parents[1] / "data" / "triangle_2026-12-18.yaml")
    assert m.fingerprint() == "cb72bf698377620e"
    # a field in a list element (curriculum.stages[].min_episodes) counts once it leaves its default
    stages = [s.model_copy(update={"min_episodes": 5}) for s in m.curriculum.stages]
    changed = m.model_copy(update={"curriculum": m.curriculum.model_copy(update={"stages": stages})})
    assert changed.fingerprint() != m.fingerprint()


def test_training_through_the_shields_is_off_by_default_and_changes_the_fingerprint_only_when_on() -> None:
    m = load_mission(Path(__file__).resolve().parents[1] / "data" / "triangle_2026-12-18.yaml")
    assert m.training.shielded is False and m.reward.c_shield == 0.0
    data = yaml.safe_load(dump_mission(m))
    data["training"]["shielded"] = False
    data["reward"]["c_shield"] = 0.0
    assert mission_from_dict(data).fingerprint() == "cb72bf698377620e"  # written at their defaults: unchanged
    data["training"]["shielded"] = True
    shielded = mission_from_dict(data)
    assert shielded.fingerprint() != m.fingerprint()
    data["reward"]["c_shield"] = 1.0
    assert mission_from_dict(data).fingerprint() not in (m.fingerprint(), shielded.fingerprint())
    data["training"]["shielded"] = False
    with pytest.raises(MissionError, match=r"reward.c_shield 1 needs training.shielded: true"):
        mission_from_dict(data)


def test_target_policy_smoothing_is_off_by_default_and_changes_the_fingerprint_only_when_on() -> None:
    m = load_mission(Path(__file__).resolve().parents[1] / "data" / "triangle_2026-12-18.yaml")
    assert m.training.target_noise_std == 0.0 and m.training.target_noise_clip == 0.5
    data = yaml.safe_load(dump_mission(m))
    data["training"]["target_noise_std"] = 0.0
    data["training"]["target_noise_clip"] = 0.5
    assert mission_from_dict(data).fingerprint() == "cb72bf698377620e"  # written at their defaults: unchanged
    data["training"]["target_noise_std"] = 0.2
    smoothed = mission_from_dict(data)
    assert smoothed.fingerprint() != m.fingerprint()
    data["training"]["target_noise_clip"] = 0.3
    assert mission_from_dict(data).fingerprint() not in (m.fingerprint(), smoothed.fingerprint())
