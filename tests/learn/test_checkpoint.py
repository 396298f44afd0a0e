"""Checkpoints: round trip, weights-only loading, corrupt/truncated/foreign files, mission mismatches."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
from swarmctl_testing.missions import tiny_mission
from swarmctl_testing.policy_files import all_nan_checkpoint

from swarmctl.errors import CheckpointError
from swarmctl.learn.checkpoint import (
    build_checkpoint,
    check_compatible,
    load_checkpoint,
    resolve_checkpoint_path,
    save_checkpoint,
)
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig


def _ckpt(mission, learner=None):
    learner = learner or MADDPG(MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12), seed=0)
    return build_checkpoint(
        mission,
        learner.state_dict(),
        learner.actor.sizes,
        learner.critic.sizes,
        stage_index=1,
        threshold_m=2.0,
        num_stages=3,
        finished=False,
    )


def test_round_trip_keeps_weights_layout_and_stage(tmp_path) -> None:
    m = tiny_mission()
    learner = MADDPG(MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12), seed=5)
    path = save_checkpoint(tmp_path / "a" / "c.pt", _ckpt(m, learner))
    got = load_checkpoint(path)
    assert torch.equal(got["learner"]["actor_params"], learner.actor_params)
    assert torch.equal(got["learner"]["critic_target"], learner.critic_target)
    assert got["observation_mode"] == "joint" and got["num_drones"] == 3 and got["obs_dim"] == 12
    assert got["max_speed_m_s"] == m.dynamics.max_speed_m_s and got["stage_index"] == 1
    assert got["mission_fingerprint"] == m.fingerprint()
    assert check_compatible(got, m, path) == []
    assert not (tmp_path / "a" / "c.pt.tmp").exists()  # written atomically


def test_mismatched_missions_are_refused(tmp_path) -> None:
    path = save_checkpoint(tmp_path / "c.pt", _ckpt(tiny_mission()))
    ckpt = load_checkpoint(path)
    four = tiny_mission(
        drones=[
            {"start_m": [0.0, 0.0]},
            {"start_m": [0.0, -3.0]},
            {"start_m": [0.0, 3.0]},
            {"start_m": [3.0, 0.0]},
        ],
        formation={"targets_m": [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5], [5.0, 5.0]]},
    )
    with pytest.raises(CheckpointError, match="trained for 3 drones, mission 'tiny' has 4"):
        check_compatible(ckpt, four, path)
    with pytest.raises(CheckpointError, match="expects 'joint' observations of size 12.*'relative'"):
        check_compatible(ckpt, tiny_mission(observation="relative"), path)
    notes = check_compatible(ckpt, tiny_mission(name="other", dynamics={"max_speed_m_s": 1.0}), path)
    assert any("fingerprint" in n for n in notes) and any("action scale" in n for n in notes)


def test_corrupt_truncated_and_foreign_files(tmp_path) -> None:
    good = save_checkpoint(tmp_path / "good.pt", _ckpt(tiny_mission()))
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all" * 10)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    for name in ("trunc.pt", "junk.pt"):
        with pytest.raises(
            CheckpointError, match=rf"{name} is corrupt, truncated or not a swarmctl checkpoint"
        ):
            load_checkpoint(tmp_path / name)
    with pytest.raises(CheckpointError, match="not a swarmctl checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


class _Evil:
    def __reduce__(self):
        return (Path.touch, (Path("/tmp/swarmctl-should-not-exist"),))


def test_arbitrary_objects_are_never_unpickled(tmp_path) -> None:
    ckpt = _ckpt(tiny_mission())
    ckpt["payload"] = _Evil()
    path = tmp_path / "evil.pt"
    torch.save(ckpt, path)
    marker = Path("/tmp/swarmctl-should-not-exist")
    marker.unlink(missing_ok=True)
    with pytest.raises(CheckpointError, match="evil.pt holds pickled Python objects") as err:
        load_checkpoint(path)
    assert not marker.exists()
    assert "weights_only" not in str(err.value) + (err.value.hint or "")


def test_run_directory_resolves_to_final_then_last(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="no final.pt or last.pt"):
        resolve_checkpoint_path(tmp_path)
    (tmp_path / "last.pt").write_bytes(b"x")
    assert resolve_checkpoint_path(tmp_path) == tmp_path / "last.pt"
    (tmp_path / "final.pt").write_bytes(b"x")
    assert resolve_checkpoint_path(tmp_path) == tmp_path / "final.pt"
    assert resolve_checkpoint_path(tmp_path / "x.pt") == tmp_path / "x.pt"


# ---------------------------------------------------------------------------- a checkpoint is checked whole
@pytest.mark.parametrize("key", ["actor_params", "critic_params", "actor_target", "critic_target"])
def test_a_non_finite_network_is_refused_naming_the_key(tmp_path, key) -> None:
    ckpt = _ckpt(tiny_mission())
    ckpt["learner"][key][3] = float("nan")
    torch.save(ckpt, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=rf"c.pt: 'learner.{key}' holds 1 non-finite value"):
        load_checkpoint(tmp_path / "c.pt")


def test_all_nan_checkpoint_is_refused(tmp_path) -> None:
    path = all_nan_checkpoint(tiny_mission(), tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match=r"nan.pt: 'learner.actor_params' holds \d+ non-finite") as err:
        load_checkpoint(path)
    assert "retrain" in (err.value.hint or "")


def test_a_non_finite_adam_moment_is_refused(tmp_path) -> None:
    ckpt = _ckpt(tiny_mission())
    ckpt["learner"]["critic_opt"]["exp_avg_sq"][0] = float("inf")
    torch.save(ckpt, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="'learner.critic_opt.exp_avg_sq' holds 1 non-finite"):
        load_checkpoint(tmp_path / "c.pt")


@pytest.mark.parametrize(("edit", "match"), [
    # the layer chain: hidden widths edited, so the flat parameters no longer fit them
    (lambda c: c.update(actor_sizes=[12, 32, 2]), r"'learner.actor_params' has shape \(\d+,\), the recorded"),
    (lambda c: c.update(critic_sizes=[18, 64, 1]), r"'learner.critic_params' has shape"),
    (lambda c: c.update(actor_sizes=[12, 64, 64, 3]), r"'actor_sizes' is \[12, 64, 64, 3\], but its layout needs "
                                                       "12 inputs and 2 outputs"),
    (lambda c: c["learner"].update(actor_target=c["learner"]["actor_target"][:-1]), "'learner.actor_target' has shape"),
    (lambda c: c["learner"]["actor_opt"].update(exp_avg=c["learner"]["actor_opt"]["exp_avg"][:5]),
     r"'learner.actor_opt.exp_avg' has shape \(5,\)"),
    (lambda c: c["learner"].update(actor_params=c["learner"]["actor_params"].int()), "'learner.actor_params' is dtype"),
    # the recorded observation layout
    (lambda c: c.update(obs_dim=4), "'obs_dim' is 4, but 'joint' observations of 3 drones have size 12"),
    (lambda c: c.update(observation_mode="sideways"), "'observation_mode' is 'sideways'"),
    (lambda c: c.update(num_drones=0), "'num_drones' is 0"),
    (lambda c: c.update(max_speed_m_s=float("inf")), "'max_speed_m_s' is inf"),
])
def test_an_inconsistent_checkpoint_is_refused(tmp_path, edit, match) -> None:
    ckpt = _ckpt(tiny_mission())
    edit(ckpt)
    torch.save(ckpt, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(tmp_path / "c.pt")


@pytest.mark.parametrize("legacy", [True, False])
def test_a_pickled_checkpoint_gets_our_message_without_torchs_weights_only_advice(tmp_path, legacy) -> None:
    # What an old torch.save(model) gives: pickled modules. torch's own refusal tells the user to re-run with
    # weights_only=False, i.e. to run whatever code the file holds.
    path = tmp_path / "model.pt"
    torch.save(torch.nn.Linear(12, 2), path, _use_new_zipfile_serialization=not legacy)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no torch warning on the way
        with pytest.raises(CheckpointError, match=r"model.pt holds pickled Python objects \(torch\.nn") as err:
            load_checkpoint(path)
    text = str(err.value) + (err.value.hint or "")
    assert "weights_only" not in text and "trust" not in text


def test_a_plain_pickle_is_corrupt_without_weights_only_advice(tmp_path) -> None:
    import pickle

    path = tmp_path / "p.pt"
    path.write_bytes(pickle.dumps({"format": "swarmctl-checkpoint", "x": [1, 2]}, protocol=4))
    with pytest.raises(CheckpointError, match="p.pt is corrupt, truncated or not a swarmctl checkpoint") as err:
        load_checkpoint(path)
    assert "weights_only" not in str(err.value) + (err.value.hint or "")
