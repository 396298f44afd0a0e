"""The shared deep-sets actor's export: torch-free, equal to torch within 1e-5, and flying any drone count."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from swarmctl_testing.missions import tiny_mission

from swarmctl.errors import CheckpointError
from swarmctl.fly.policy import DeepSetsPolicy, NumpyPolicy
from swarmctl.mission import load_mission
from swarmctl.sim.observations import observe, with_last_command

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
SHARED = {"observation": "neighbours", "observation_neighbours": 4, "observation_last_command": True,
          "training": {"network": "deepsets", "phi_hidden": [16, 16], "actor_hidden": [32, 16],
                       "critic_hidden": [32, 16], "batch_size": 16}}


def _trained_checkpoint(tmp_path: Path, mission, updates: int = 10) -> Path:
    """A checkpoint of the mission's learner after a few updates on real observations (not the initial weights)."""
    import torch

    from swarmctl.learn.buffer import ReplayBuffer
    from swarmctl.learn.checkpoint import build_checkpoint, layout_of, save_checkpoint
    from swarmctl.learn.maddpg import learner_for_mission
    from swarmctl.pipeline.train import network_sizes

    lay = layout_of(mission)
    learner = learner_for_mission(mission, lay["obs_dim"], lay["joint_obs_dim"], seed=3)
    rng = np.random.default_rng(0)
    a, n = mission.n_drones, 200
    pos, vel = rng.uniform(-6, 6, (n, a, 2)), rng.uniform(-1, 1, (n, a, 2))
    cmd = rng.uniform(-1, 1, (n, a, 2))
    obs, joint = with_last_command(*observe(pos, vel, mission.targets_m, "neighbours", neighbours=4), cmd,
                                   "neighbours")
    buf = ReplayBuffer(n, a, lay["joint_obs_dim"], lay["obs_dim"], shares_joint_obs=False)
    buf.add(joint, cmd, rng.normal(size=(n, a)), np.zeros(n, bool), joint, obs, obs)
    gen = torch.Generator().manual_seed(0)
    for _ in range(updates):
        learner.update(buf.sample(learner.cfg.batch_size, gen))
    actor_sizes, critic_sizes, phi = network_sizes(learner)
    ckpt = build_checkpoint(mission, learner.state_dict(), actor_sizes, critic_sizes, phi_sizes=phi,
                            stage_index=1, threshold_m=1.0, num_stages=2, finished=True)
    return save_checkpoint(tmp_path / "final.pt", ckpt)


def _obs(a: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pos, vel, cmd = rng.uniform(-8, 8, (5, a, 2)), rng.uniform(-1, 1, (5, a, 2)), rng.uniform(-1, 1, (5, a, 2))
    obs, joint = observe(pos, vel, rng.uniform(-8, 8, (a, 2)), "neighbours", neighbours=4)
    return with_last_command(obs, joint, cmd, "neighbours")[0]


def test_export_matches_torch_within_1e5_on_any_drone_count(tmp_path) -> None:
    import torch

    from swarmctl.learn.checkpoint import deepsets_networks, load_checkpoint
    from swarmctl.pipeline.policy import export_policy

    mission = tiny_mission(**SHARED)
    cpath = _trained_checkpoint(tmp_path, mission)
    npz, _ = export_policy(tmp_path, tmp_path / "policy.npz")
    pol = NumpyPolicy.load(npz)
    assert isinstance(pol, DeepSetsPolicy) and pol.metadata["network"] == "deepsets"
    ckpt = load_checkpoint(cpath)
    actor, _ = deepsets_networks(ckpt)
    torch.nn.utils.vector_to_parameters(ckpt["learner"]["actor_params"], actor.parameters())
    for a in (1, 3, 6, 12):
        obs = _obs(a, a)
        with torch.no_grad():
            want = torch.tanh(actor(torch.from_numpy(obs).float().transpose(0, 1))).transpose(0, 1).numpy()
        got = pol.act(obs)
        assert got.shape == (5, a, 2)
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
        assert np.abs(want).max() > 0.05  # not a degenerate all-zero comparison
        np.testing.assert_allclose(pol.act(obs[0]), want[0], atol=1e-5, rtol=0)  # one swarm: (A, D)


def test_a_shared_policy_flies_other_drone_counts_and_a_fixed_one_is_still_refused(tmp_path) -> None:
    from swarmctl.pipeline.policy import resolve_policy

    shared = tiny_mission(**SHARED)
    _trained_checkpoint(tmp_path / "shared", shared)
    hexagon = load_mission(MISSIONS / "hexagon6.yaml").model_copy(
        update={k: v for k, v in SHARED.items() if k != "training"})
    pol = resolve_policy(tmp_path / "shared", hexagon)  # a 3-drone-trained shared actor, six drones
    assert pol.act(hexagon.starts_m[None], np.zeros((1, 6, 2))).shape == (1, 6, 2)

    fixed = tiny_mission(observation="neighbours", observation_neighbours=4, observation_last_command=True)
    _trained_checkpoint(tmp_path / "fixed", fixed, updates=2)
    with pytest.raises(CheckpointError, match="trained for 3 drones, mission 'hexagon6' has 6"):
        resolve_policy(tmp_path / "fixed", hexagon)
    other = hexagon.model_copy(update={"observation_neighbours": 3})
    with pytest.raises(CheckpointError, match="expects 'neighbours' observations"):
        resolve_policy(tmp_path / "shared", other)


def test_a_damaged_shared_policy_is_refused_naming_the_array(tmp_path) -> None:
    from swarmctl.pipeline.policy import export_policy

    _trained_checkpoint(tmp_path, tiny_mission(**SHARED), updates=1)
    npz, pol = export_policy(tmp_path, tmp_path / "policy.npz")
    assert isinstance(pol, DeepSetsPolicy)
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["rho_w1"] = arrays["rho_w1"][:-1]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(CheckpointError, match="rho_w1"):
        NumpyPolicy.load(bad)
    arrays = {k: v for k, v in arrays.items() if k != "phi_b0"}
    np.savez(bad, **arrays)
    with pytest.raises(CheckpointError, match="phi_b0"):
        NumpyPolicy.load(bad)


def test_the_hard_missions_benchmark_flies_a_shared_policy_in_its_own_layout(tmp_path) -> None:
    # The hard missions are written in the paper's joint layout; benchmarks/hard_missions.py flies a shared policy
    # on them in the policy's own (neighbours) layout rather than refusing it (docs/results.md, "Hard missions").
    import json
    import subprocess
    import sys

    from swarmctl.pipeline.policy import export_policy

    _trained_checkpoint(tmp_path, tiny_mission(**SHARED), updates=2)
    npz, _ = export_policy(tmp_path, tmp_path / "policy.npz")
    root = MISSIONS.parent
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "hard_missions.py"), "--episodes", "2",
                          "--missions", "missions/hard/swap4.yaml", "--policy", str(npz)],
                         capture_output=True, text=True, timeout=120, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    (line,) = [json.loads(x) for x in out.stdout.splitlines() if x.startswith("{")]
    assert line["mission"] == "hard-swap4" and line["policy"] == str(npz) and line["episodes"] == 2
