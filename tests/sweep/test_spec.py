"""Sweep files: the model, the expansion into trials, and every bad file refused before Ray starts (exit 2,
naming the path), with the mission loader's own messages."""

from __future__ import annotations

import math

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.sweeps import TINY, write_sweep
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.errors import MissionError
from swarmctl.mission import load_mission
from swarmctl.sweep.spec import SweepFile, expand_trials, load_sweep

runner = CliRunner()


def test_grid_times_seeds_with_stable_ids_and_the_values_in_each_mission(tmp_path):
    s = load_sweep(write_sweep(tmp_path, parameters={"training.gamma": {"grid": [0.8, 0.9]},
                                                    "training.lr_actor": {"grid": [1e-4, 2e-4, 4e-4]}},
                               seeds=[3, 4]))
    assert len(s.trials) == 2 * 3 * 2
    assert len({t.trial_id for t in s.trials}) == 12
    for t in s.trials:
        assert t.mission.training.gamma == t.params["training.gamma"]
        assert t.mission.training.lr_actor == t.params["training.lr_actor"]
        assert t.mission.training.seed == t.seed
    again = load_sweep(s.path)
    assert [t.trial_id for t in again.trials] == [t.trial_id for t in s.trials]  # what a rerun matches on


def test_a_list_valued_parameter_replaces_the_targets(tmp_path):
    sets = [[[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]], [[0.0, -6.0], [-5.0, 3.0], [5.0, 3.0]]]
    s = load_sweep(write_sweep(tmp_path, parameters={"formation.targets_m": {"grid": sets}}, seeds=[0]))
    assert [t.mission.targets_m.tolist() for t in s.trials] == sets


@settings(max_examples=25, deadline=None)
@given(lo=st.floats(1e-5, 1e-3), span=st.floats(1.0, 100.0), samples=st.integers(1, 6), seed=st.integers(0, 99))
def test_random_draws_stay_in_range_and_repeat_for_the_same_seed(lo, span, samples, seed):
    hi = min(lo * span, 1.0)
    spec = SweepFile.model_validate({"name": "r", "mission": str(TINY), "samples": samples, "sample_seed": seed,
                                     "parameters": {"training.lr_actor": {"log_uniform": [lo, hi]}}})
    base = load_mission(TINY)
    a, b = expand_trials(spec, base), expand_trials(spec, base)
    assert [t.params for t in a] == [t.params for t in b]
    for t in a:
        v = t.params["training.lr_actor"]
        assert lo * (1 - 1e-9) <= v <= hi * (1 + 1e-9) and math.isfinite(v)


BAD = [
    ({"parameters": {"training.gama": {"grid": [0.9]}}}, ["parameters.training.gama", "unknown mission path",
                                                         "'gama'"]),
    ({"parameters": {"training.gamma": {"grid": []}}}, ["parameters.training.gamma.grid", "at least 1"]),
    ({"parameters": {"training.gamma": {"grid": [0.9, 1.5]}}}, ["training.gamma", "less than 1", "1.5"]),
    ({"parameters": {"training.seed": {"grid": [1, 2]}}}, ["parameters.training.seed", "seeds:"]),
    ({"parameters": {"training.gamma": {"grid": [0.9], "uniform": [0.1, 0.2]}}}, ["exactly one of"]),
    ({"metrics": ["succes_rate"]}, ["metrics", "succes_rate"]),
    ({"mission": "nowhere.yaml"}, ["nowhere.yaml", "no such mission file"]),
    ({"run": "eval", "eval": {"policy": "nowhere.pt"}}, ["nowhere.pt"]),
]


@pytest.mark.parametrize(("fields", "needles"), BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_a_bad_sweep_file_exits_2_naming_the_path_before_ray_starts(tmp_path, fields, needles):
    import ray

    assert not ray.is_initialized()
    path = write_sweep(tmp_path, **fields)
    with pytest.raises(MissionError):
        load_sweep(path)
    r = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2, r.output
    text = r.output.replace("\n", " ")
    for needle in needles:
        assert needle in text, (needle, r.output)
    assert "Traceback" not in r.output
    assert not ray.is_initialized()  # refused before Ray started
    assert not (tmp_path / "out" / "results.jsonl").exists()


def test_a_value_that_fails_mission_validation_names_the_trial_and_reads_as_the_loader_says(tmp_path):
    path = write_sweep(tmp_path, parameters={"training.gamma": {"grid": [1.5]}}, seeds=[0])
    with pytest.raises(MissionError) as ei:
        load_sweep(path)
    raw = yaml.safe_load(TINY.read_text())
    raw["training"]["gamma"] = 1.5
    mp = tmp_path / "m.yaml"
    mp.write_text(yaml.safe_dump(raw))
    with pytest.raises(MissionError) as direct:
        load_mission(mp)
    # the same field line as loading a mission with that value
    line = [ln for ln in direct.value.message.splitlines() if "training.gamma" in ln][0].strip()
    assert line in ei.value.message
    assert "training.gamma=1.5" in ei.value.message


def test_dry_run_lists_trials_and_starts_nothing(tmp_path):
    import ray

    r = runner.invoke(app, ["sweep", str(write_sweep(tmp_path)), "--out", str(tmp_path / "o"), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "4 trials" in r.output and r.output.count("todo") == 4
    assert not ray.is_initialized() and not (tmp_path / "o").exists()


def test_variants_cross_the_grid_and_change_paths_and_train_options_together(tmp_path):
    s = load_sweep(write_sweep(tmp_path, parameters={"training.gamma": {"grid": [0.8, 0.9]}}, seeds=[0], variants=[
        {"name": "lr x2", "set": {"training.lr_actor": 1e-3, "training.lr_critic": 2e-3}},
        {"name": "direct", "set": {"train.curriculum": False, "train.episodes": 7}},
    ]))
    assert len(s.trials) == 4
    lr = [t for t in s.trials if t.params["variant"] == "lr x2"]
    assert {t.params["training.gamma"] for t in lr} == {0.8, 0.9}
    assert all(t.mission.training.lr_actor == 1e-3 and t.mission.training.lr_critic == 2e-3 for t in lr)
    assert all(t.train_options["curriculum"] is True for t in lr)
    direct = [t for t in s.trials if t.params["variant"] == "direct"]
    assert all(t.train_options["curriculum"] is False and t.train_options["episodes"] == 7 for t in direct)
    assert all(t.mission.training.lr_actor != 1e-3 for t in direct)


@pytest.mark.parametrize(("variant", "needle"), [
    ({"name": "v", "set": {"training.gama": 0.9}}, "variants[0].set.training.gama: unknown mission path"),
    ({"name": "v", "set": {"train.episodes": 0}}, "variants[0] (v).set: train.episodes"),
    ({"name": "v", "set": {"training.gamma": 0.9}}, "also swept under parameters"),
    ({"name": "v", "set": {"training.gamma": 2.0}}, "training.gamma"),
])
def test_a_bad_variant_exits_2_naming_it(tmp_path, variant, needle):
    path = write_sweep(tmp_path, variants=[variant],
                       parameters={"training.gamma": {"grid": [0.8]}} if "also" in needle else {})
    r = runner.invoke(app, ["sweep", str(path), "--dry-run"])
    assert r.exit_code == 2 and needle in r.output.replace("\n", " "), r.output


def test_a_changed_budget_base_mission_or_policy_gives_new_trial_ids(tmp_path):
    ids = lambda s: {t.trial_id for t in s.trials}  # noqa: E731
    base = load_sweep(write_sweep(tmp_path, name="a"))
    assert ids(load_sweep(write_sweep(tmp_path, name="a"))) == ids(base)  # same file: same ids
    assert ids(load_sweep(write_sweep(tmp_path, name="a", train={"eval_episodes": 6}))).isdisjoint(ids(base))
    raw = yaml.safe_load(TINY.read_text())
    raw["training"]["max_steps_per_episode"] = 16
    edited = tmp_path / "edited.yaml"
    edited.write_text(yaml.safe_dump(raw))
    assert ids(load_sweep(write_sweep(tmp_path, name="a", mission=str(edited)))).isdisjoint(ids(base))
    # a retrained policy (same path, other bytes) changes the identity that goes into every eval trial's id
    from swarmctl.sweep.spec import SweepFile, _policy_identity

    run = tmp_path / "run"
    run.mkdir()
    spec = SweepFile.model_validate({"name": "e", "mission": str(TINY), "run": "eval", "eval": {"policy": "run"}})
    (run / "final.pt").write_bytes(b"one")
    first = _policy_identity(tmp_path / "s.yaml", spec)
    (run / "final.pt").write_bytes(b"two")
    assert _policy_identity(tmp_path / "s.yaml", spec) != first and first.startswith("run sha256:")


@pytest.mark.parametrize("builtin", ["greedy", "orca", "zero"])
def test_an_eval_sweep_takes_the_built_in_policies_by_name(tmp_path, builtin):
    from swarmctl.sweep.spec import _policy_identity

    sweep = load_sweep(write_sweep(tmp_path, run="eval", eval={"policy": builtin, "backend": "surrogate"}))
    assert sweep.policy_spec == builtin  # a name, not a path beside the sweep file
    assert _policy_identity(sweep.path, sweep.spec) == builtin
