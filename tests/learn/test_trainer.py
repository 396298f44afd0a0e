"""Trainer: curriculum plan and promotion, stored transitions, and resume continuity."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from swarmctl_testing.missions import tiny_mission

from swarmctl.learn.checkpoint import build_checkpoint, load_checkpoint, save_checkpoint
from swarmctl.learn.curriculum import Stage, StageTracker, plan_stages
from swarmctl.learn.trainer import Trainer


def test_plan_stages_curriculum_direct_and_override() -> None:
    m = tiny_mission()
    st = plan_stages(m)
    assert [s.threshold_m for s in st] == [3.0, 1.0] and [s.max_episodes for s in st] == [6, 6]
    assert all(s.warmup_episodes == 2 for s in st)
    direct = plan_stages(m, curriculum=False)
    assert len(direct) == 1 and direct[0].threshold_m == 1.0 and direct[0].max_episodes == 12
    assert [s.max_episodes for s in plan_stages(m, max_episodes=4)] == [4, 4]


def test_stage_tracker_promotes_on_a_full_window_only() -> None:
    tr = StageTracker(
        Stage(0, 3.0, max_episodes=10, success_window=3, promote_success_rate=2 / 3, warmup_episodes=1)
    )
    assert tr.in_warmup
    tr.record(True)
    assert not tr.in_warmup
    tr.record(True)
    assert not tr.done  # 2/2 but the window is not full
    tr.record(False)
    assert tr.done and tr.converged_at == 3  # 2/3 >= 2/3
    with pytest.raises(RuntimeError):
        tr.record(True)
    slow = StageTracker(
        Stage(0, 3.0, max_episodes=4, success_window=2, promote_success_rate=1.0, warmup_episodes=0)
    )
    for s in (True, False, True, False):
        slow.record(s)
    assert slow.done and slow.converged_at is None


def test_transitions_store_termination_not_truncation() -> None:
    # No success possible (tiny threshold), so episodes end by the time limit: all stored as not terminated,
    # and the row of each episode's last step holds that episode's final observation, not the reset one.
    m = tiny_mission(
        curriculum={
            "warmup_episodes": 100,
            "stages": [{"threshold_m": 0.001, "max_episodes": 4, "success_window": 2}],
        },
        training={"max_steps_per_episode": 5, "num_envs": 2, "learning_starts": 10_000},
    )
    tr = Trainer(m, seed=0)
    res = tr.run()
    assert res.finished and tr.updates == 0
    n = len(tr.buffer)
    assert n == 2 * 5 * 2  # 2 waves of 2 envs x 5 steps (episodes end together here)
    rows = tr.buffer.data[:n]
    lay = tr.buffer.layout
    assert torch.all(rows[:, lay.not_terminated] == 1.0)
    # env 0's 5th step (row 8) ended the episode: its next x is not the start state (zero velocity, start offset)
    start_x = torch.as_tensor(
        np.concatenate([np.r_[s - t, 0.0, 0.0] for s, t in zip(m.starts_m, m.targets_m, strict=True)]),
        dtype=torch.float32,
    )
    last_next = rows[8, lay.next_x]
    assert not torch.allclose(last_next, start_x, atol=1e-3)
    # ... and the next row (the new episode's first step) starts from the mission's start state again
    torch.testing.assert_close(rows[10, lay.x], start_x, atol=1e-5, rtol=0)


def test_crash_is_stored_as_terminated() -> None:
    # Start two drones just outside s2 and head-on: the first steps crash.
    m = tiny_mission(
        drones=[{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -0.8]}, {"start_m": [0.0, 3.0]}],
        curriculum={
            "warmup_episodes": 100,
            "stages": [{"threshold_m": 1.0, "max_episodes": 3, "success_window": 2}],
        },
        training={"max_steps_per_episode": 30, "num_envs": 1, "learning_starts": 10_000},
    )
    tr = Trainer(m, seed=0)

    def head_on(obs: np.ndarray) -> np.ndarray:
        a = np.zeros((obs.shape[0], 3, 2), dtype=np.float32)
        a[:, 0, 1], a[:, 1, 1] = -1.0, 1.0
        return a

    tr.learner.act = head_on  # a fake actor; the noise is tiny relative to it
    tr.schedule.sigma_start = tr.schedule.sigma_end = 0.0
    tr.run()
    lay = tr.buffer.layout
    term = 1.0 - tr.buffer.data[: len(tr.buffer), lay.not_terminated][:, 0]
    assert term.sum() == 3  # each of the 3 episodes ended by a crash, stored as terminated
    assert len(tr.buffer) < 3 * 30


def _train_state(tr: Trainer) -> tuple:
    return (tr.learner.params.clone(), tr.learner.targets.clone(), tr.episodes, tr.updates, tr.stage_index)


def test_resumed_trainer_continues_exactly_where_the_interrupted_one_stopped(tmp_path) -> None:
    m = tiny_mission()
    # The interrupted run: stop after 5 episodes, checkpoint, then let the same process carry on.
    a = Trainer(m, seed=3)
    a.run(should_stop=lambda: a.episodes >= 5)
    assert 5 <= a.episodes < 12 and not a.finished and a.updates > 0
    ckpt = build_checkpoint(
        m,
        a.learner.state_dict(),
        a.learner.actor.sizes,
        a.learner.critic.sizes,
        stage_index=a.stage_index,
        threshold_m=a.stage.threshold_m,
        num_stages=2,
        finished=False,
        trainer_state=a.state_dict(),
    )
    path = save_checkpoint(tmp_path / "last.pt", ckpt)
    stopped = _train_state(a)
    stopped_buffer = a.buffer.data[: len(a.buffer)].clone()
    a.run()
    # The resumed run: a new process (trainer) from the file.
    b = Trainer(m, seed=3)
    state = load_checkpoint(path)["trainer"]
    b.load_state_dict(state)
    assert _train_state(b)[2:] == stopped[2:]
    assert torch.equal(b.learner.params, stopped[0]) and torch.equal(b.learner.targets, stopped[1])
    assert torch.equal(b.buffer.data[: len(b.buffer)], stopped_buffer)
    b.run()
    assert a.finished and b.finished
    assert torch.equal(a.learner.params, b.learner.params)
    assert torch.equal(a.learner.targets, b.learner.targets)
    assert (a.episodes, a.updates) == (b.episodes, b.updates)
    assert [o.episodes for o in a.outcomes] == [o.episodes for o in b.outcomes]
    # and the continuation really trained past the checkpoint
    assert not torch.equal(stopped[0], b.learner.params)


def test_same_seed_same_training_other_seed_differs() -> None:
    m = tiny_mission()
    runs = []
    for seed in (1, 1, 2):
        t = Trainer(m, seed=seed, max_episodes=4)
        t.run()
        runs.append(t.learner.params.clone())
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], runs[2])


def test_promotion_waits_for_the_noise_free_check() -> None:
    st = Stage(0, 3.0, max_episodes=50, success_window=4, promote_success_rate=0.75, warmup_episodes=0)
    tr = StageTracker(st)
    rates = iter([0.5, 1.0])
    calls = []

    def check() -> float:
        calls.append(tr.episodes)
        return next(rates)

    for _ in range(4):
        tr.record(True, check=check)
    assert calls == [4] and not tr.done  # criterion met, check failed: keep training
    tr.record(True, check=check)  # next check only after window // 2 = 2 more episodes
    assert calls == [4]
    tr.record(True, check=check)
    assert calls == [4, 6] and tr.converged_at == 6
    assert tr.checks == [(4, 0.5), (6, 1.0)]
    restored = StageTracker(st)
    restored.load_state_dict(tr.state_dict())
    assert (
        restored.checks == tr.checks and restored.converged_at == 6 and restored.next_check == tr.next_check
    )


@pytest.mark.parametrize("mode", ["relative", "local"])
def test_other_observation_layouts_train_and_store_actor_obs(mode: str) -> None:
    m = tiny_mission(observation=mode)
    tr = Trainer(m, seed=0)
    res = tr.run()
    assert res.finished and tr.updates > 0
    lay = tr.buffer.layout
    assert not lay.shares_joint_obs and lay.obs_dim == tr.env.obs_dim
    rows = tr.buffer.data[: len(tr.buffer)]
    # own features [dx, dy, vx, vy] lead each actor's observation: equal to the joint obs' block for that drone
    a = m.n_drones
    obs = rows[:, lay.obs].view(-1, a, lay.obs_dim)
    x = rows[:, lay.x].view(-1, a, 4)
    torch.testing.assert_close(obs[:, :, :4], x)


def test_init_learner_state_starts_from_those_networks_and_fine_tune_options_apply(tiny) -> None:
    donor = Trainer(tiny, seed=3)
    donor.run(max_wall_s=0.5)  # some updates, so its weights are not an initialisation
    state = donor.learner.state_dict()
    tr = Trainer(tiny, seed=4, init_learner_state=state, sigma=0.07, learning_starts=0, policy_check=False)
    for name in ("actor_params", "critic_params", "actor_target", "critic_target"):
        assert torch.equal(getattr(tr.learner, name), state[name]), name
    fresh = Trainer(tiny, seed=4)
    assert not torch.equal(fresh.learner.actor_params, state["actor_params"])
    assert tr.schedule.sigma(0) == tr.schedule.sigma(500) == 0.07
    assert tr.learning_starts == tiny.training.batch_size  # never below one batch
    assert tr.policy_check is False and fresh.policy_check is True


def test_a_stage_does_not_converge_before_its_min_episodes():
    m = tiny_mission(curriculum={"stages": [{"threshold_m": 2.0}, {"threshold_m": 1.0, "min_episodes": 7}]})
    assert [s.min_episodes for s in plan_stages(m)] == [0, 7]  # off by default: the paper's rule
    assert plan_stages(m, curriculum=False)[0].min_episodes == 7
    eager = StageTracker(Stage(0, 3.0, max_episodes=20, success_window=2, promote_success_rate=1.0,
                               warmup_episodes=0))
    patient = StageTracker(Stage(0, 3.0, max_episodes=20, success_window=2, promote_success_rate=1.0,
                                 warmup_episodes=0, min_episodes=5))
    for _ in range(4):
        if not eager.done:
            eager.record(True)
        patient.record(True)
    assert eager.converged_at == 2 and not patient.done
    patient.record(True)
    assert patient.converged_at == 5
