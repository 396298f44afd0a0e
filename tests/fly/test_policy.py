"""The torch-free numpy policy: export, equality with the torch actors, mission checks, bad files."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from swarmctl.errors import CheckpointError
from swarmctl.fly.policy import NumpyPolicy
from swarmctl.mission import mission_from_dict

MISSION = {
    "name": "pol",
    "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]}, {"start_m": [0.0, 3.0]}],
    "formation": {"targets_m": [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]},
}


def _mission(**kw):
    return mission_from_dict({**MISSION, **kw})


@pytest.mark.parametrize("mode", ["joint", "relative", "local"])
def test_export_matches_torch_actors_within_1e5(tmp_path, mode: str) -> None:
    import torch

    from swarmctl.learn.buffer import ReplayBuffer
    from swarmctl.learn.checkpoint import build_checkpoint, save_checkpoint
    from swarmctl.learn.maddpg import MADDPG, MADDPGConfig
    from swarmctl.pipeline.policy import export_policy
    from swarmctl.sim.observations import obs_dim

    m = _mission(observation=mode)
    d = obs_dim(mode, 3)
    learner = MADDPG(MADDPGConfig(num_agents=3, obs_dim=d, joint_obs_dim=12), seed=4)
    # a few updates, so the weights are not just the initial ones
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(300, 3, 12, d, shares_joint_obs=mode == "joint")
    kw = (
        {}
        if mode == "joint"
        else {"obs": rng.normal(size=(300, 3, d)), "next_obs": rng.normal(size=(300, 3, d))}
    )
    buf.add(
        rng.normal(size=(300, 12)),
        rng.uniform(-1, 1, (300, 3, 2)),
        rng.normal(size=(300, 3)),
        np.zeros(300, bool),
        rng.normal(size=(300, 12)),
        **kw,
    )
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        learner.update(buf.sample(64, gen))
    ckpt = build_checkpoint(
        m,
        learner.state_dict(),
        learner.actor.sizes,
        learner.critic.sizes,
        stage_index=2,
        threshold_m=1.0,
        num_stages=3,
        finished=True,
    )
    cpath = save_checkpoint(tmp_path / "final.pt", ckpt)
    npz, _ = export_policy(tmp_path, tmp_path / "policy.npz")  # a run directory resolves to final.pt
    pol = NumpyPolicy.load(npz)
    assert pol.observation_mode == mode and pol.num_drones == 3 and pol.obs_dim == d
    assert pol.max_speed_m_s == m.dynamics.max_speed_m_s and pol.metadata["stage_index"] == 2
    obs = rng.normal(scale=4.0, size=(50, 3, d)).astype(np.float32)  # metre-scale inputs, as in flight
    want = learner.act(obs)
    got = pol.act(obs)
    assert got.shape == (50, 3, 2)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert np.abs(want).max() > 0.1  # not a degenerate all-zero comparison
    np.testing.assert_allclose(pol.act(obs[0]), want[0], atol=1e-5, rtol=0)  # one swarm: (A, D)
    pol.check_mission(m)
    assert cpath.exists()


def test_check_mission_refuses_other_layouts(tmp_path) -> None:
    layers = [
        (np.zeros((3, 12, 4), np.float32), np.zeros((3, 4), np.float32)),
        (np.zeros((3, 4, 2), np.float32), np.zeros((3, 2), np.float32)),
    ]
    meta = {"observation_mode": "joint", "num_drones": 3, "obs_dim": 12, "max_speed_m_s": 2.0}
    pol = NumpyPolicy(layers, meta)
    pol = NumpyPolicy.load(pol.save(tmp_path / "p.npz"))
    with pytest.raises(CheckpointError, match="expects 'joint' observations of size 12"):
        pol.check_mission(_mission(observation="local"))
    two = _mission(drones=MISSION["drones"][:2], formation={"targets_m": [[0.0, -5.0], [4.0, 2.0]]})
    with pytest.raises(CheckpointError, match="trained for 3 drones, mission 'pol' has 2"):
        pol.check_mission(two)
    with pytest.raises(ValueError, match="does not fit"):
        pol.act(np.zeros((1, 3, 4)))


def test_bad_policy_files(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        NumpyPolicy.load(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"\x00garbage" * 20)
    with pytest.raises(CheckpointError, match="corrupt or not a swarmctl policy"):
        NumpyPolicy.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(CheckpointError, match="corrupt or not a swarmctl policy"):
        NumpyPolicy.load(tmp_path / "other.npz")


def test_numpy_policy_does_not_import_torch() -> None:
    code = "import sys, swarmctl.fly.policy; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
