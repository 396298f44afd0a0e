"""The library core without the CLI: train the tiny mission end to end, then fine-tune it on a live swarm (the
surrogate-copter fleet), with events instead of printing."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from swarmctl_testing import flying
from swarmctl_testing.missions import TINY

from swarmctl.errors import CheckpointError, Interrupted, MissionError
from swarmctl.mission import load_mission
from swarmctl.pipeline import events as ev
from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
from swarmctl.pipeline.policy import resolve_policy
from swarmctl.pipeline.train import TrainOptions, fine_tune, train_mission
from swarmctl.vehicles.swarm import endpoints


@pytest.fixture
def tiny_path(tmp_path: Path) -> Path:
    """The tiny mission as a file, with the flight tests' safety timeouts and a small batch (the fine-tune flies
    it, and its two live episodes must feed updates)."""
    raw = {**TINY, "safety": {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0},
           "training": {**TINY["training"], "batch_size": 8}}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_train_mission_writes_the_run_and_reports_through_events(tiny_path: Path, tmp_path: Path) -> None:
    m = load_mission(tiny_path)
    seen: list[ev.Event] = []
    out = train_mission(m, tmp_path / "run", TrainOptions(seed=3, eval_episodes=4), mission_path=tiny_path,
                        on_event=seen.append)
    kinds = [type(e).__name__ for e in seen]
    assert kinds[0] == "TrainingStarted" and "TrainingDone" in kinds and kinds[-1] == "EvalProgress"
    assert kinds.count("StageDone") == len(m.curriculum.stages)
    episodes = [e.record.episode for e in seen if isinstance(e, ev.EpisodeDone)]
    assert episodes == list(range(1, out.trainer.episodes + 1))
    for name in ("mission.yaml", "fingerprint", "metrics.csv", "final.pt", "last.pt", "policy.npz", "eval.json",
                 "trajectory.png"):
        assert (out.run_dir / name).is_file(), name
    with open(out.metrics_path) as f:
        assert len(list(csv.DictReader(f))) == out.trainer.episodes
    assert out.evaluation is not None and out.evaluation.report.episodes == 4
    # The run directory resolves to the same actors, torch-free, through its policy.npz.
    pol = resolve_policy(out.run_dir, m)
    assert pol.kind == "checkpoint" and pol.numpy_policy is not None
    assert pol.numpy_policy.metadata["checkpoint_sha256"]
    again = evaluate_surrogate(m, pol, EvalOptions(4, "jitter", out.trainer.seed + 1000))
    assert again.summary()["success_rate"] == out.evaluation.summary()["success_rate"]


def test_should_stop_saves_last_and_resume_continues(tiny_path: Path, tmp_path: Path) -> None:
    m = load_mission(tiny_path)
    calls = {"n": 0}

    def stop_soon() -> bool:
        calls["n"] += 1
        return calls["n"] > 40

    with pytest.raises(Interrupted, match="checkpoint saved to"):
        train_mission(m, tmp_path / "run", TrainOptions(eval_episodes=0), should_stop=stop_soon)
    assert (tmp_path / "run" / "last.pt").is_file()
    done = train_mission(m, tmp_path / "run", TrainOptions(eval_episodes=0, resume=True))
    assert done.trainer.finished and done.final_checkpoint.is_file()


def test_bad_options_and_inits_are_plain_errors(tiny_path: Path, tmp_path: Path) -> None:
    m = load_mission(tiny_path)
    with pytest.raises(MissionError, match="needs --init"):
        TrainOptions(backend="sitl")
    with pytest.raises(MissionError, match="exclude each other"):
        TrainOptions(init=tmp_path, resume=True)
    with pytest.raises(MissionError, match="--init needs a checkpoint"):
        train_mission(m, tmp_path / "r", TrainOptions(init=Path("greedy")))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        train_mission(m, tmp_path / "r", TrainOptions(init=tmp_path / "bad.pt"))


async def test_fine_tune_on_the_surrogate_fleet_through_the_core(tiny_path: Path, tmp_path: Path) -> None:
    m = load_mission(tiny_path)
    base = train_mission(m, tmp_path / "base", TrainOptions(eval_episodes=0))
    fleet = await flying.start_surrogate_fleet(tiny_path, tmp_path / "sitl", 8.0)
    try:
        seen: list[ev.Event] = []
        import asyncio

        out = await asyncio.to_thread(
            fine_tune, m, base.run_dir, tmp_path / "ft", endpoints(m, fleet.run_dir), episodes=2,
            warmup_episodes=1, eval_episodes=0, on_event=seen.append,
        )
    finally:
        await flying.close_fleet_checked(fleet)
    assert out.landed == [True] * m.n_drones
    assert any(isinstance(e, ev.Landed) for e in seen)
    started = next(e for e in seen if isinstance(e, ev.TrainingStarted))
    assert started.backend == "sitl" and started.num_envs == 1 and started.init == str(base.final_checkpoint)
    assert out.trainer.episodes == 2 and out.provenance["backend"] == "sitl"
    before = torch.load(base.final_checkpoint, weights_only=True)["learner"]["actor_params"]
    after = torch.load(out.final_checkpoint, weights_only=True)["learner"]["actor_params"]
    assert not torch.equal(before, after), "the live transitions updated the actors"
    assert np.isfinite(after.numpy()).all()
