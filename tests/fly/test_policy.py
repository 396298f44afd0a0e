"""The torch-free numpy policy: export, equality with the torch actors, mission checks, bad files."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.policy_files import all_nan_npz, overflowing_npz, write_npz, wrong_inner_shape_npz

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


# ------------------------------------------------------------------------------------ a policy is checked whole
def _layers(sizes=(12, 8, 6, 2), a=3, seed=0):
    rng = np.random.default_rng(seed)
    return {
        **{f"w{i}": rng.normal(size=(a, n_in, n_out)).astype(np.float32)
           for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True))},
        **{f"b{i}": rng.normal(size=(a, o)).astype(np.float32) for i, o in enumerate(sizes[1:])},
    }


def _meta(sizes=(12, 8, 6, 2), **kw):
    return {"format": "swarmctl-numpy-policy", "version": 1, "num_layers": len(sizes) - 1,
            "observation_mode": "joint", "num_drones": 3, "obs_dim": sizes[0], "joint_obs_dim": 12, "act_dim": 2,
            "actor_sizes": list(sizes), "max_speed_m_s": 2.0, **kw}


def test_a_valid_hand_written_file_loads(tmp_path) -> None:
    # the fixture the refusals below start from: without it they could pass by refusing everything
    pol = NumpyPolicy.load(write_npz(tmp_path / "ok.npz", _meta(), _layers()))
    assert pol.act(np.zeros((3, 12))).shape == (3, 2)


def test_wrong_inner_shape_is_refused_at_load_naming_the_key(tmp_path) -> None:
    # The hostile tester's file: a hidden layer of the wrong size, the input and output sizes right. It used to
    # load, and the matmul failed in the air.
    path = wrong_inner_shape_npz(tmp_path / "inner.npz")
    with pytest.raises(CheckpointError, match=r"inner.npz: 'w1' has shape \(3, 48, 32\), so it takes 48 inputs, "
                                              r"but 'w0' gives 64") as err:
        NumpyPolicy.load(path)
    assert "swarmctl export" in (err.value.hint or "")


def test_all_nan_policy_is_refused_at_load_naming_the_key(tmp_path) -> None:
    with pytest.raises(CheckpointError, match=r"nan.npz: 'w0' holds 2304 non-finite value\(s\) of 2304"):
        NumpyPolicy.load(all_nan_npz(tmp_path / "nan.npz"))


CORRUPTIONS = ("nan", "inf", "-inf", "int dtype", "one more drone", "one less input", "one more output", "extra axis")


@settings(max_examples=60, deadline=None)
@given(key=st.sampled_from(["w0", "b0", "w1", "b1", "w2", "b2"]), how=st.sampled_from(CORRUPTIONS), data=st.data())
def test_any_single_corrupted_array_is_refused_naming_it(key: str, how: str, data: st.DataObject) -> None:
    arrays = _layers()
    arr = arrays[key]
    if how in ("nan", "inf", "-inf"):
        arr = arr.copy()
        idx = tuple(data.draw(st.integers(0, n - 1)) for n in arr.shape)
        arr[idx] = float(how)
    elif how == "int dtype":
        arr = arr.astype(np.int32)
    elif how == "one more drone":
        arr = np.concatenate([arr, arr[:1]], axis=0)
    elif how == "one less input":
        arr = arr[:, :-1]  # w: one input fewer; b: one output fewer
    elif how == "one more output":
        arr = np.concatenate([arr, arr[..., :1]], axis=-1)
    else:
        arr = arr[..., None]
    arrays[key] = arr
    with tempfile.TemporaryDirectory() as d:
        path = write_npz(Path(d) / "p.npz", _meta(), arrays)
        with pytest.raises(CheckpointError) as err:
            NumpyPolicy.load(path)
    assert f"'{key}'" in str(err.value) and "p.npz" in str(err.value)


@pytest.mark.parametrize(("change", "match"), [
    ({"obs_dim": 8, "actor_sizes": [8, 8, 6, 2]}, "'joint' observations of size 8 for 3 drones"),
    ({"observation_mode": "sideways"}, "'observation_mode' is 'sideways'"),
    ({"num_drones": 0}, "'num_drones' is 0"),
    ({"max_speed_m_s": float("nan")}, "'max_speed_m_s' is nan"),
    ({"act_dim": 3}, "'act_dim' is 3"),
    ({"actor_sizes": [12, 64, 6, 2]}, r"'actor_sizes' is \[12, 64, 6, 2\], the arrays are \[12, 8, 6, 2\]"),
    ({"num_layers": 2}, "has arrays it does not name: 'b2', 'w2'"),
    ({"num_layers": 4}, "lacks 'b3', 'w3'"),
])
def test_metadata_that_contradicts_the_file_is_refused(tmp_path, change, match) -> None:
    with pytest.raises(CheckpointError, match=match):
        NumpyPolicy.load(write_npz(tmp_path / "p.npz", _meta(**change), _layers()))


def test_last_layer_must_give_two_actions(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="the last layer 'w1' .* gives 3 outputs, not 2 actions"):
        NumpyPolicy.load(write_npz(tmp_path / "p.npz", _meta((12, 8, 3)), _layers((12, 8, 3))))


def test_finite_weights_that_overflow_give_nan_actions_without_warnings(tmp_path) -> None:
    # NumpyPolicy.act does not hide the NaN: the flight runtime must see it (and land, tests/fly/).
    pol = NumpyPolicy.load(overflowing_npz(tmp_path / "o.npz"))
    obs = np.zeros((3, 12))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.isfinite(pol.act(obs)).all()
        obs[:, 2] = 1.2  # uav_0 east at 1.2 m/s
        assert np.isnan(pol.act(obs)[0]).all()
