"""One policy spec for every command: greedy, zero, .npz, .pt, run directory; loading never writes a file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from swarmctl_testing.missions import TINY

from swarmctl.errors import CheckpointError, MissionError
from swarmctl.mission import load_mission
from swarmctl.pipeline.policy import export_policy, resolve_policy
from swarmctl.pipeline.train import TrainOptions, train_mission


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("policy")
    path = tmp / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    train_mission(load_mission(path), tmp / "run", TrainOptions(eval_episodes=0), mission_path=path)
    return path, tmp / "run"


def _tree(d: Path) -> dict[str, float]:
    return {str(p.relative_to(d)): p.stat().st_mtime for p in d.rglob("*")}


def test_every_spec_resolves_and_acts_the_same_way(run: tuple[Path, Path], tmp_path: Path) -> None:
    path, run_dir = run
    m = load_mission(path)
    pos = np.asarray(m.starts_m, dtype=np.float64)[None]
    vel = np.zeros_like(pos)
    greedy, zero = resolve_policy("greedy", m), resolve_policy("zero", m)
    assert (greedy.kind, zero.kind) == ("greedy", "zero")
    assert np.abs(greedy.act(pos, vel)).max() > 0 and not zero.act(pos, vel).any()
    from_dir = resolve_policy(run_dir, m)
    from_pt = resolve_policy(run_dir / "final.pt", m)
    from_npz = resolve_policy(run_dir / "policy.npz", m)
    assert (from_dir.kind, from_pt.kind, from_npz.kind) == ("checkpoint", "checkpoint", "npz")
    assert from_dir.checkpoint_path == run_dir / "final.pt" and from_npz.checkpoint_path is None
    want = from_pt.act(pos, vel)
    np.testing.assert_allclose(from_dir.act(pos, vel), want, atol=1e-6)
    np.testing.assert_allclose(from_npz.act(pos, vel), want, atol=1e-6)
    assert from_pt.learner_state()["actor_params"] is not None
    with pytest.raises(MissionError, match="--init needs a checkpoint"):
        from_npz.learner_state()


def test_loading_never_writes_a_file(run: tuple[Path, Path], tmp_path: Path) -> None:
    path, run_dir = run
    m = load_mission(path)
    bare = tmp_path / "bare"  # a run directory with no policy.npz: the actors come from final.pt, in memory
    bare.mkdir()
    os.link(run_dir / "final.pt", bare / "final.pt")
    before, before_run = _tree(bare), _tree(run_dir)
    resolve_policy(bare, m)
    resolve_policy(run_dir, m)
    assert _tree(bare) == before and _tree(run_dir) == before_run


def test_bad_specs_are_plain_errors(run: tuple[Path, Path], tmp_path: Path) -> None:
    path, run_dir = run
    m = load_mission(path)
    with pytest.raises(MissionError, match="policy maddpg does not exist") as err:
        resolve_policy("maddpg", m)
    assert "run directory" in (err.value.hint or "")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(CheckpointError, match="junk.npz"):
        resolve_policy(tmp_path / "junk.npz", m)
    with pytest.raises(CheckpointError, match="no final.pt or last.pt"):
        resolve_policy(tmp_path, m)
    with pytest.raises(MissionError, match="built in"):
        export_policy("greedy", tmp_path / "x.npz")
    out, pol = export_policy(run_dir, tmp_path / "copy.npz", m)
    assert out.is_file() and pol.num_drones == m.n_drones
