"""The library core without the CLI: train the tiny mission end to end, then fine-tune it on a live swarm (the
surrogate-copter fleet), with events instead of printing."""

from __future__ import annotations

import csv
import json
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


RESUMED = {**TINY, "training": {**TINY["training"], "batch_size": 8, "starts": "jitter"},
           "dynamics": {"randomize": {"max_accel_m_s2": [2.0, 3.0], "time_constant_s": [0.35, 0.6],
                                      "delay_s": [0.1, 0.35], "obs_noise_m": 0.05, "obs_noise_m_s": 0.05}}}
"""The tiny mission with every source of randomness the surrogate has (starts, dynamics, telemetry)."""
TIMING_COLUMNS = ("wall_s", "updates_per_s")
RESUME_OPTS = dict(seed=3, eval_episodes=4, checkpoint_every=2)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The resume mission's file, and the run directory of its uninterrupted training."""
    root = tmp_path_factory.mktemp("uninterrupted")
    path = root / "resumed.yaml"
    path.write_text(yaml.safe_dump(RESUMED))
    out = train_mission(load_mission(path), root / "run", TrainOptions(**RESUME_OPTS), mission_path=path)
    assert out.trainer.finished and out.trainer.updates > 0
    return path, out.run_dir


def _metrics(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(f)]


def _assert_same_run(got: Path, want: Path) -> None:
    """Everything a run produces is the same, except measured time and the run directory's own name."""
    assert _metrics(got) == _metrics(want)
    names = sorted(p.name for p in want.iterdir())
    assert sorted(p.name for p in got.iterdir()) == names
    for name in [n for n in names if n.endswith(".pt")]:
        a, b = (torch.load(d / name, weights_only=True) for d in (got, want))
        for key, value in b["learner"].items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(a["learner"][key], value), (name, key)
            else:  # Adam states
                for k, v in value.items():
                    assert torch.equal(a["learner"][key][k], v), (name, key, k)
        strip = [{k: v for k, v in o.items() if k != "wall_s"} for o in b["trainer"]["outcomes"]]
        assert [{k: v for k, v in o.items() if k != "wall_s"} for o in a["trainer"]["outcomes"]] == strip, name
    with np.load(got / "policy.npz") as a, np.load(want / "policy.npz") as b:
        for key in b.files:
            if key != "metadata":  # it names the checkpoint file and its hash
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    untimed = [{k: v for k, v in json.loads((d / "eval.json").read_text()).items()
                if k not in ("eval_wall_s", "checkpoint")} for d in (got, want)]
    assert untimed[0] == untimed[1]
    for png in [n for n in names if n.startswith("curve_stage")]:
        assert (got / png).read_bytes() == (want / png).read_bytes(), png


@pytest.mark.parametrize("stop_after_episode", [1, 5, 9])  # in the first stage's warm-up, mid-stage, the second
def test_stopped_and_resumed_run_is_the_uninterrupted_run(uninterrupted: tuple[Path, Path], tmp_path: Path,
                                                           stop_after_episode: int) -> None:
    path, want = uninterrupted
    m = load_mission(path)
    seen = {"episode": 0}

    def count(event: ev.Event) -> None:
        if isinstance(event, ev.EpisodeDone):
            seen["episode"] = event.record.episode

    run = tmp_path / "run"
    with pytest.raises(Interrupted, match="checkpoint saved to"):
        train_mission(m, run, TrainOptions(**RESUME_OPTS), mission_path=path, on_event=count,
                      should_stop=lambda: seen["episode"] >= stop_after_episode)
    assert (run / "last.pt").is_file() and not (run / "final.pt").exists()
    done = train_mission(m, run, TrainOptions(**RESUME_OPTS, resume=True), mission_path=path)
    assert done.trainer.finished
    _assert_same_run(run, want)


def test_a_hard_interrupt_mid_step_resumes_exactly_from_the_last_periodic_checkpoint(
        uninterrupted: tuple[Path, Path], tmp_path: Path) -> None:
    # A KeyboardInterrupt in the middle of a step (a second Ctrl-C; the first only asks the loop to stop) saves
    # nothing: the last.pt written at the end of an earlier step (every 2 episodes here) is the resume point.
    path, want = uninterrupted
    m = load_mission(path)

    def ctrl_c_at_episode_7(event: ev.Event) -> None:
        if isinstance(event, ev.EpisodeDone) and event.record.episode == 7:
            raise KeyboardInterrupt

    run = tmp_path / "run"
    with pytest.raises(Interrupted, match="training interrupted"):
        train_mission(m, run, TrainOptions(**RESUME_OPTS), mission_path=path, on_event=ctrl_c_at_episode_7)
    saved = torch.load(run / "last.pt", weights_only=True)["trainer"]
    assert 4 <= saved["episodes"] < 7 and "in_flight" in saved  # written at the end of the step of episode 6 (or 4)
    assert len(_metrics(run)) >= 7  # the rows after it were written too, and are dropped on resume
    done = train_mission(m, run, TrainOptions(**RESUME_OPTS, resume=True), mission_path=path)
    assert done.trainer.finished
    _assert_same_run(run, want)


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
