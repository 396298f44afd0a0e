"""One policy spec for every command: greedy, zero, .npz, .pt, run directory; loading never writes a file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from swarmctl_testing.missions import TINY
from swarmctl_testing.policy_files import (
    REPO,
    all_nan_checkpoint,
    all_nan_npz,
    overflowing_npz,
    read_npz,
    write_npz,
    wrong_inner_shape_npz,
)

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


def test_every_route_refuses_a_bad_policy_file_before_anything_flies(tmp_path: Path) -> None:
    # resolve_policy is the one loader (sim, eval, fly, train --init); export goes through the same _load.
    m = load_mission(REPO / "missions" / "triangle.yaml")
    inner = wrong_inner_shape_npz(tmp_path / "inner.npz")
    nan_npz = all_nan_npz(tmp_path / "nan.npz")
    nan_pt = all_nan_checkpoint(m, tmp_path / "nan.pt")
    for spec, key in ((inner, "'w1'"), (nan_npz, "'w0'"), (nan_pt, "'learner.actor_params'")):
        with pytest.raises(CheckpointError, match=key) as err:
            resolve_policy(spec, m)
        assert spec.name in str(err.value)
        with pytest.raises(CheckpointError, match=key):
            export_policy(spec, tmp_path / "out.npz")
        assert not (tmp_path / "out.npz").exists()
    # a run directory whose final.pt is NaN: no policy.npz is exported from it, and none is flown
    bad_run = tmp_path / "bad_run"
    bad_run.mkdir()
    os.link(nan_pt, bad_run / "final.pt")
    with pytest.raises(CheckpointError, match="final.pt: 'learner.actor_params'"):
        resolve_policy(bad_run, m)
    with pytest.raises(CheckpointError, match="final.pt: 'learner.actor_params'"):
        export_policy(bad_run, bad_run / "policy.npz")
    assert not (bad_run / "policy.npz").exists()


def test_finite_weights_that_overflow_at_the_starts_are_refused(tmp_path: Path) -> None:
    # the hand-made policy has the paper's layout: the triangle without the last commands
    m = load_mission(REPO / "missions" / "triangle.yaml").model_copy(update={"observation_last_command": False})
    # 3e38 * dy overflows float32 at the starts (dy is metres there), so the first control step would be NaN
    path = overflowing_npz(tmp_path / "o.npz")
    meta, arrays = read_npz(path)
    arrays["w0"][:, 1, 4] = 3.0e38  # uav_0's dy (5 m at its start) into an overflowing pair of units
    arrays["w0"][:, 1, 5] = 3.0e38
    write_npz(path, meta, arrays)
    with pytest.raises(CheckpointError, match=r"gives non-finite actions of shape \(1, 3, 2\) at mission "
                                              "'triangle''s starts"):
        resolve_policy(path, m)
    # the same file without that edit flies finite actions from rest (it blows up only in flight: tests/fly/)
    assert np.isfinite(resolve_policy(overflowing_npz(tmp_path / "ok.npz"), m).act(
        np.asarray(m.starts_m)[None], np.zeros((1, 3, 2)))).all()


def test_a_policy_says_whether_it_flies_any_drone_count_for_reform(tmp_path: Path) -> None:
    """``for_flight().any_count`` (what ``fly`` asks before it re-forms on a lost drone) comes from the policy: the
    built-in controllers and a shared deep-sets file fly any count, a joint MLP file only its own."""
    from swarmctl_testing.missions import tiny_mission
    from swarmctl_testing.policy_files import TRIANGLE_POLICY
    from swarmctl_testing.shared_policy import straight_to_target_npz

    from swarmctl.fly.runtime import check_reform_policy

    tri = load_mission(REPO / "missions" / "triangle.yaml").model_copy(update={"observation_last_command": False})
    reform = tri.model_copy(update={"safety": tri.safety.model_copy(update={"on_drone_lost": "reform"})})
    for spec in ("greedy", "orca", "zero"):
        assert resolve_policy(spec, reform).for_flight().any_count, spec
    joint = resolve_policy(TRIANGLE_POLICY, reform).for_flight()
    assert not joint.any_count
    with pytest.raises(MissionError, match="cannot fly the 2 left"):
        check_reform_policy(reform, joint)
    shared_m = tiny_mission(observation="neighbours", observation_neighbours=2, observation_last_command=False,
                            safety={"on_drone_lost": "reform"})
    shared = resolve_policy(straight_to_target_npz(shared_m, tmp_path / "shared.npz"), shared_m).for_flight()
    assert shared.any_count
    check_reform_policy(shared_m, shared)  # no error


def test_only_greedy_and_orca_say_they_are_classical_controllers() -> None:
    """``for_flight().classical`` (what ``fly``'s deadlock hint asks) is the policy's own word, not its label."""
    from swarmctl_testing.policy_files import TRIANGLE_POLICY

    tri = load_mission(REPO / "missions" / "triangle.yaml").model_copy(update={"observation_last_command": False})
    assert [resolve_policy(s, tri).for_flight().classical for s in ("greedy", "orca", "zero")] == [True, True, False]
    assert not resolve_policy(TRIANGLE_POLICY, tri).for_flight().classical
