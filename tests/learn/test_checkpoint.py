"""Checkpoints: round trip, weights-only loading, corrupt/truncated/foreign files, mission mismatches."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from swarmctl_testing.missions import tiny_mission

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
    with pytest.raises(CheckpointError, match="corrupt, truncated or not a swarmctl checkpoint"):
        load_checkpoint(path)
    assert not marker.exists()


def test_run_directory_resolves_to_final_then_last(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="no final.pt or last.pt"):
        resolve_checkpoint_path(tmp_path)
    (tmp_path / "last.pt").write_bytes(b"x")
    assert resolve_checkpoint_path(tmp_path) == tmp_path / "last.pt"
    (tmp_path / "final.pt").write_bytes(b"x")
    assert resolve_checkpoint_path(tmp_path) == tmp_path / "final.pt"
    assert resolve_checkpoint_path(tmp_path / "x.pt") == tmp_path / "x.pt"
