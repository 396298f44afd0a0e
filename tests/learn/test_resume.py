"""Resume is exact: a trainer stopped at any step and restored from its saved state is the uninterrupted run.

The mission exercises every piece of state a step depends on: jittered starts, dynamics randomization (each
env's acceleration, time constant and command delay, so the guided model's delay line and acceleration state
matter), telemetry noise, OU exploration noise, a formation hold, a replay buffer small enough to wrap around, a
stage that converges through the noise-free policy check (its own env and RNGs) and one that runs out of episodes.
"""

from __future__ import annotations

import io
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from swarmctl_testing.missions import tiny_mission

from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.learn.trainer import EpisodeRecord, Trainer
from swarmctl.mission import Mission
from swarmctl.sim.dynamics import DynamicsParams

SEED = 10
TIMING = ("wall_s", "updates_per_s")
"""Measured time, not training: the only columns that differ between two runs, interrupted or not."""


def resume_mission() -> Mission:
    return tiny_mission(
        training={"starts": "jitter", "noise": {"kind": "ou"}, "buffer_size": 96, "success_hold_s": 0.6},
        curriculum={
            "warmup_episodes": 2,
            "stages": [
                {"threshold_m": 6.0, "max_episodes": 10, "success_window": 3, "promote_success_rate": 0.6},
                {"threshold_m": 3.0, "max_episodes": 8, "success_window": 3},
            ],
        },
        dynamics={"randomize": {"max_accel_m_s2": [2.0, 3.0], "time_constant_s": [0.35, 0.6],
                                "delay_s": [0.1, 0.35], "obs_noise_m": 0.05, "obs_noise_m_s": 0.05}},
    )


@dataclass
class Boundary:
    """What the uninterrupted run looked like at the end of one of its steps."""

    step: int
    stage: int
    warmup: bool
    updates: int
    env_steps: int
    all_mid_episode: bool
    check_env: bool


@dataclass
class Reference:
    trainer: Trainer
    records: list[EpisodeRecord]
    boundaries: list[Boundary]


def _rows(records: list[EpisodeRecord]) -> list[tuple[str, ...]]:
    # repr: NaN losses (before the first update) compare equal, and floats compare bit for bit
    return [tuple(repr(v) for k, v in asdict(r).items() if k not in TIMING) for r in records]


def _outcomes(tr: Trainer) -> list[dict[str, Any]]:
    return [{k: v for k, v in o.to_dict().items() if k != "wall_s"} for o in tr.outcomes]


def _assert_same_training(got: Trainer, got_records: list[EpisodeRecord], ref: Reference) -> None:
    want = ref.trainer
    assert got.finished and want.finished
    assert _rows(got_records) == _rows(ref.records)
    assert _outcomes(got) == _outcomes(want)
    assert (got.episodes, got.env_steps, got.updates, got.update_credit) == (
        want.episodes, want.env_steps, want.updates, want.update_credit)
    for name in ("params", "targets"):
        assert torch.equal(getattr(got.learner, name), getattr(want.learner, name)), name
    for opt in ("actor_opt", "critic_opt"):
        for key, value in getattr(got.learner, opt).state_dict().items():
            assert torch.equal(value, getattr(want.learner, opt).state_dict()[key]), (opt, key)
    assert (len(got.buffer), got.buffer.pos) == (len(want.buffer), want.buffer.pos)
    assert torch.equal(got.buffer.data[: len(got.buffer)], want.buffer.data[: len(want.buffer)])
    assert got.rng.bit_generator.state == want.rng.bit_generator.state
    assert torch.equal(got.sample_gen.get_state(), want.sample_gen.get_state())
    # the envs end in the same state too (the episodes cut off by the end of training, every env RNG)
    assert got._check_env is not None and want._check_env is not None
    _assert_same_state(got.env.state_dict(), want.env.state_dict())
    _assert_same_state(got._check_env.state_dict(), want._check_env.state_dict())
    np.testing.assert_array_equal(got.noise.state, want.noise.state)


def _assert_same_state(got: Any, want: Any, where: str = "state") -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for key in want:
            _assert_same_state(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray) and got.dtype == want.dtype, where
        np.testing.assert_array_equal(got, want, err_msg=where)
    else:
        assert got == want, where


@pytest.fixture(scope="module")
def reference() -> Reference:
    records: list[EpisodeRecord] = []
    boundaries: list[Boundary] = []
    tr: Trainer

    def at_step_end() -> None:
        boundaries.append(Boundary(
            step=len(boundaries) + 1, stage=tr.stage_index, warmup=tr.tracker.in_warmup, updates=tr.updates,
            env_steps=tr.env_steps, all_mid_episode=bool((tr.env.episode_steps > 0).all()), check_env=tr._check_env is not None))

    tr = Trainer(resume_mission(), seed=SEED, on_episode=records.append, on_step_end=at_step_end)
    assert tr.run().finished
    # the mission covers what it should: a converged stage (a failed policy check, then one that passes), an
    # unconverged one, a buffer that wrapped around in the last stage, and steps with two updates
    checks = tr.outcomes[0].policy_checks
    assert tr.outcomes[0].converged and len(checks) == 2 and checks[0][1] < 0.6 and not tr.outcomes[1].converged
    last_stage_start = next(x.env_steps for x in boundaries if x.stage == 1)
    assert tr.env_steps - last_stage_start > tr.buffer.capacity and tr.updates > 2 * len(tr.stages)
    return Reference(tr, records, boundaries)


def _saved(tr: Trainer) -> dict[str, Any]:
    """``state_dict()`` through a file's round trip, loaded weights-only as ``--resume`` loads it."""
    f = io.BytesIO()
    torch.save(tr.state_dict(), f)
    f.seek(0)
    return torch.load(f, weights_only=True)


def _interrupted_run(stops: list[int]) -> tuple[Trainer, list[EpisodeRecord], list[dict[str, Any]]]:
    """Train, stopping at the end of each step in ``stops`` (counted from the start of training), saving and
    restoring into a new trainer each time; returns the last trainer, every record and the states."""
    records: list[EpisodeRecord] = []
    states: list[dict[str, Any]] = []
    steps = [0]

    def count() -> None:
        steps[0] += 1

    tr = Trainer(resume_mission(), seed=SEED, on_episode=records.append, on_step_end=count)
    for stop in stops:
        tr.run(should_stop=lambda stop=stop: steps[0] >= stop)
        assert steps[0] == stop and not tr.finished
        states.append(_saved(tr))
        tr = Trainer(resume_mission(), seed=SEED, on_episode=records.append, on_step_end=count)
        tr.load_state_dict(states[-1])
    tr.run()
    return tr, records, states


@settings(max_examples=6, deadline=None)
@given(data=st.data())
def test_stopped_anywhere_and_resumed_it_is_the_uninterrupted_run(reference: Reference, data: st.DataObject) -> None:
    last = len(reference.boundaries) - 1  # the final step ends training: there is nothing to interrupt after it
    stops = sorted(data.draw(st.sets(st.integers(1, last), min_size=1, max_size=2), label="stops"))
    tr, records, states = _interrupted_run(stops)
    assert all("in_flight" in s for s in states)
    _assert_same_training(tr, records, reference)


def _boundary(reference: Reference, where: str) -> int:
    b = reference.boundaries
    if where == "warm-up":  # mid-episode in the first stage's warm-up, before any update
        hit = next(x for x in b if x.warmup and x.stage == 0 and x.updates == 0 and x.all_mid_episode)
    elif where == "stage boundary":  # the step in which the first stage ended (the next one's episodes started)
        hit = next(x for x, prev in zip(b[1:], b, strict=False) if x.stage != prev.stage)
    elif where == "mid-episode, after a policy check":  # the check env's RNGs carry on from the saved state
        hit = next(x for x in b if x.stage == 0 and x.check_env)
    else:  # "mid-episode, learning": every env mid-episode, in the second stage, after updates
        hit = next(x for x in b if x.stage == 1 and x.updates > b[-1].updates // 2 and x.all_mid_episode)
    return hit.step


@pytest.mark.parametrize("where", ["warm-up", "stage boundary", "mid-episode, after a policy check",
                                   "mid-episode, learning"])
def test_stopped_at_each_kind_of_point_and_resumed_it_is_the_uninterrupted_run(reference: Reference,
                                                                               where: str) -> None:
    step = _boundary(reference, where)
    tr, records, states = _interrupted_run([step])
    if where == "warm-up":
        assert int(states[0]["updates"]) == 0 and len(states[0]["buffer"]["data"]) < tr.learning_starts
    if where == "stage boundary":
        assert int(states[0]["stage_index"]) == 1 and int(states[0]["buffer"]["data"].shape[0]) == 0
    _assert_same_training(tr, records, reference)


def test_a_stop_requested_mid_update_finishes_the_step_and_resumes_exactly(reference: Reference) -> None:
    # A signal handler only sets the flag should_stop reads; here it is set inside the first of a step's two
    # updates (updates_per_step = 2), as a SIGINT arriving mid-update would.
    target = reference.trainer.updates // 2 + 1  # odd: the first update of a step
    assert target % 2 == 1 and reference.trainer.updates_per_step == 2
    records: list[EpisodeRecord] = []
    a = Trainer(resume_mission(), seed=SEED, on_episode=records.append)
    calls = [0]
    update = a.learner.update

    def update_and_signal(*args: Any, **kwargs: Any) -> Any:
        calls[0] += 1
        if calls[0] == target:
            requested[0] = True
        return update(*args, **kwargs)

    requested = [False]
    a.learner.update = update_and_signal  # type: ignore[method-assign]  # a fault injector around the real one
    a.run(should_stop=lambda: requested[0])
    assert a.updates == target + 1  # the step's second update ran too: stopped at the step's end
    b = Trainer(resume_mission(), seed=SEED, on_episode=records.append)
    b.load_state_dict(_saved(a))
    b.run()
    _assert_same_training(b, records, reference)


def test_state_taken_mid_step_has_no_episodes_in_flight_and_loses_nothing_learned() -> None:
    # An exception that escapes run() mid-step (a second Ctrl-C) leaves no consistent point to continue the
    # episodes from: the state then holds none, and keeps every transition and update made so far.
    class Boom(Exception):
        pass

    def explode(rec: EpisodeRecord) -> None:
        if rec.episode == 7:
            raise Boom

    a = Trainer(resume_mission(), seed=SEED, on_episode=explode)
    with pytest.raises(Boom):
        a.run()
    state = _saved(a)
    assert "in_flight" not in state
    assert torch.equal(state["buffer"]["data"], a.buffer.data[: len(a.buffer)]) and len(a.buffer) > 0
    assert torch.equal(state["learner"]["actor_params"], a.learner.actor_params)
    assert int(state["updates"]) == a.updates > 0 and int(state["episodes"]) == a.episodes == 7
    b = Trainer(resume_mission(), seed=SEED)
    b.load_state_dict(state)
    assert b.in_flight is None  # the next run starts fresh episodes
    assert b.run().finished and b.episodes > 7


class _UnsavedWorld:
    """A world that cannot save its state (as a live swarm cannot): the surrogate without ``state_dict``."""

    def __init__(self, mission: Mission, num_envs: int) -> None:
        self._w = SurrogateWorld(DynamicsParams.as_flown(mission), num_envs, mission.n_drones)
        self.num_envs, self.num_drones = num_envs, mission.n_drones

    @property
    def pos_m(self) -> np.ndarray:
        return self._w.pos_m

    @property
    def vel_m_s(self) -> np.ndarray:
        return self._w.vel_m_s

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:
        self._w.reset(mask, starts_m)

    def step(self, cmd_m_s: np.ndarray) -> None:
        self._w.step(cmd_m_s)


def test_a_world_that_cannot_be_saved_resumes_with_fresh_episodes_and_loses_nothing_learned() -> None:
    m = resume_mission()
    a = Trainer(m, seed=SEED, world=_UnsavedWorld(m, 2))
    assert not a.env.resumable
    a.run(should_stop=lambda: a.updates >= 6)
    state = _saved(a)
    assert "in_flight" not in state
    b = Trainer(m, seed=SEED, world=_UnsavedWorld(m, 2))
    b.load_state_dict(state)
    assert b.in_flight is None
    assert torch.equal(b.buffer.data[: len(b.buffer)], a.buffer.data[: len(a.buffer)]) and len(b.buffer) > 0
    assert torch.equal(b.learner.params, a.learner.params) and b.updates == a.updates
    # both go on the same way: fresh episodes in every env, from the same restored RNG
    a.in_flight = None
    a.run()
    b.run()
    assert torch.equal(a.learner.params, b.learner.params) and a.episodes == b.episodes


def test_episode_records_round_trip_through_metrics_rows(reference: Reference) -> None:
    from swarmctl.learn.trainer import METRIC_FIELDS

    for rec in reference.records[:5]:
        row = dict(zip(METRIC_FIELDS, (str(v) for v in rec.row()), strict=True))
        back = EpisodeRecord.from_row(row)
        assert _rows([back]) == _rows([rec]) and math.isnan(back.critic_loss) == math.isnan(rec.critic_loss)


def test_a_shielded_run_resumes_exactly_too() -> None:
    """``training.shielded``: the ShieldedWorld's state (the commands in flight the separation shield reads, its
    counts) is saved with the surrogate's, so a stopped shielded run resumes as the uninterrupted one."""
    from swarmctl.safety.shielded import ShieldedWorld

    def mission() -> Mission:
        m = resume_mission()
        return m.model_copy(update={"training": m.training.model_copy(update={"shielded": True})})

    want_records: list[EpisodeRecord] = []
    shielding: list[int] = []  # steps in which the separation shield acted in some env

    def record() -> None:
        if want.env.world.separation_now.any():
            shielding.append(want.env_steps // want.num_envs)

    want = Trainer(mission(), seed=SEED, on_episode=want_records.append, on_step_end=record)
    assert isinstance(want.env.world, ShieldedWorld) and want.env.resumable
    assert want.run().finished
    # Stop in the middle of a stretch of shielded steps: the next step's shield reads the commands in flight.
    stop = next(k for k in shielding if k > 20 and k + 1 in shielding)
    steps = [0]

    def count() -> None:
        steps[0] += 1

    records: list[EpisodeRecord] = []
    tr = Trainer(mission(), seed=SEED, on_episode=records.append, on_step_end=count)
    tr.run(should_stop=lambda: steps[0] >= stop)
    state = _saved(tr)
    assert "in_flight" in state and "last_cmd" in state["env"]["world"]
    tr = Trainer(mission(), seed=SEED, on_episode=records.append)
    tr.load_state_dict(state)
    tr.run()
    assert want.env.world.total_interventions > 0
    assert tr.env.world.total_interventions == want.env.world.total_interventions
    assert _rows(records) == _rows(want_records)
    assert torch.equal(tr.learner.params, want.learner.params)
