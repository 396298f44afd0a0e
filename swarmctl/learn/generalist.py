"""Training over a task family (``mission.task``): the generalist's loop, one drawn task per round.

A *round* draws one task (``swarmctl.mission.tasks.TaskSampler``: drone count N, shape, spacing, rotation,
start layout, assignment), builds ``training.num_envs`` surrogate envs for it, and runs them until every env has
ended an episode (envs that end early start another episode of the same task, which is recorded too). Each
step's transitions go into the replay buffer *of that N*: one ``ReplayBuffer`` per drone count, so a row is one
joint transition of N drones and the critic sees the whole swarm's actions, as in MADDPG. The learner's networks
are the shared deep-sets actor and pooled critic (``swarmctl.learn.deepsets``), whose sizes do not depend on N:
every update samples one minibatch from the current round's buffer, and the same weights learn from every N.

The curriculum applies as before (``swarmctl.learn.curriculum``): each stage's success radius, warm-up, window,
promotion and policy check. A stage end clears every buffer (rewards depend on the radius). The policy check
runs the noise-free policy on ``success_window`` fresh episodes spread over up to four freshly drawn tasks.

A drawn task that does not fit the mission (a point outside the arena, slots within the collision distance) is
redrawn; ``TaskSampler.draw`` itself follows the spec's distributions exactly (tests/mission/test_tasks.py).

Resume: ``state_dict`` holds the weights, targets, Adam states, counters and RNGs, not the per-N buffers or the
round in flight, so a resumed run continues from the weights with fresh buffers (not bit-for-bit, unlike
``Trainer``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import pydantic

from swarmctl.envs.formation import FormationEnv
from swarmctl.learn.buffer import Batch, ReplayBuffer
from swarmctl.learn.maddpg import ExplorationNoise, noisy_actions
from swarmctl.learn.trainer import EpisodeRecord, Trainer, TrainResult
from swarmctl.learn.worlds import training_env
from swarmctl.mission.tasks import Task, TaskSampler, task_mission

if TYPE_CHECKING:
    from swarmctl.mission import Mission

_MAX_REDRAWS = 200


class GeneralistTrainer(Trainer):
    """``Trainer`` over ``mission.task`` (see the module docstring); the same arguments and callbacks.

    Attributes:
        sampler: draws the tasks (seeded from the run's seed).
        buffers: one replay buffer per drone count seen so far.
        redraws: tasks drawn that did not fit the mission and were drawn again.
    """

    def __init__(self, mission: Mission, **kwargs: Any) -> None:
        if mission.task is None:
            raise ValueError(f"mission {mission.name!r} has no task: family")
        if kwargs.get("world") is not None:
            raise ValueError("the generalist trains on the surrogate only")
        super().__init__(mission, **kwargs)
        a = mission.arena
        center = ((a.x_min_m + a.x_max_m) / 2, (a.y_min_m + a.y_max_m) / 2)
        self.sampler = TaskSampler(mission.task, center, np.random.default_rng([self.seed, 23]))
        self.buffers: dict[int, ReplayBuffer] = {mission.n_drones: self.buffer}
        self._batches: dict[int, Batch] = {mission.n_drones: self.batch}
        self.redraws = 0

    # ------------------------------------------------------------------ tasks
    def draw_task(self) -> tuple[Task, Mission]:
        """A task that fits the mission, and the mission for it (``task_mission``)."""
        for _ in range(_MAX_REDRAWS):
            task = self.sampler.draw()
            try:
                return task, task_mission(self.mission, task)
            except pydantic.ValidationError:
                self.redraws += 1
        raise ValueError(f"mission {self.mission.name!r}: {_MAX_REDRAWS} tasks in a row did not fit its arena "
                         "or collision distance; widen the arena or shrink task.spacing_m / task.start_box_m")

    def _env_for(self, mission: Mission, num_envs: int, threshold_m: float) -> FormationEnv:
        return training_env(mission, num_envs, threshold_m=threshold_m, starts=self.mission.training.starts,
                            seed=int(self.rng.integers(2**31 - 1)))

    def _buffer_for(self, n: int, env: FormationEnv) -> tuple[ReplayBuffer, Batch]:
        if n not in self.buffers:
            t = self.mission.training
            self.buffers[n] = ReplayBuffer(t.buffer_size, n, env.joint_obs_dim, env.obs_dim, shares_joint_obs=False)
            self._batches[n] = self.buffers[n].new_batch(t.batch_size)
        return self.buffers[n], self._batches[n]

    # ------------------------------------------------------------------ main loop
    def _run(self, should_stop: Callable[[], bool] | None, max_wall_s: float | None) -> TrainResult:
        records: list[EpisodeRecord] = []
        learner = self.learner
        rate_t0, rate_n0 = time.perf_counter(), self.updates
        updates_per_s = 0.0
        t_prev = time.perf_counter()
        stop = False
        while not self.finished and not stop:
            stage = self.stage
            assert stage is not None  # not finished
            _, tm = self.draw_task()
            e, n = self.num_envs, tm.n_drones
            env = self._env_for(tm, e, stage.threshold_m)
            buf, batch = self._buffer_for(n, env)
            noise = ExplorationNoise(self.mission.training.noise.kind, (e, n, 2),
                                     self.mission.training.noise.ou_theta, self.rng)
            obs, _ = env.reset(seed=int(self.rng.integers(2**31 - 1)))
            joint = env.joint_obs()
            ended_once = np.zeros(e, dtype=bool)
            ep_return, ep_len = np.zeros((e, n)), np.zeros(e, dtype=np.int64)
            ep_crash, ep_minsep = np.zeros(e, dtype=bool), np.full(e, np.inf)
            stage_index = self.stage_index
            while not ended_once.all() and self.stage_index == stage_index:
                self._at_boundary = False
                sigma = self.schedule.sigma(self.tracker.episodes)
                actions = noisy_actions(learner.act(obs), noise.sample(sigma))
                next_obs, rewards, terminated, _, info = env.step(actions)
                buf.add(joint, actions, rewards, terminated, info["final_joint_obs"], obs, info["final_obs"])
                self.env_steps += e
                ep_return += rewards
                ep_len += 1
                ep_crash |= info["crashed"]
                np.minimum(ep_minsep, info["min_separation_m"], out=ep_minsep)
                if not self.tracker.in_warmup and len(buf) >= self.learning_starts:
                    self._update_from(buf, batch)
                now = time.perf_counter()
                self.wall_s += now - t_prev
                self.stage_wall_s += now - t_prev
                t_prev = now
                if now - rate_t0 > 1.0:
                    updates_per_s = (self.updates - rate_n0) / (now - rate_t0)
                    rate_t0, rate_n0 = now, self.updates
                ended = info["ended"]
                self._record_ended(ended, info["success"], ep_return, ep_len, ep_crash, ep_minsep, sigma,
                                   updates_per_s, records)
                ended_once |= ended
                noise.reset(ended)
                if self.tracker.done:
                    self._end_stage()
                obs, joint = next_obs, env.joint_obs()
                self._at_boundary = True
                self._boundary()
                if self.finished or (should_stop is not None and should_stop()) or (
                        max_wall_s is not None and self.wall_s >= max_wall_s):
                    stop = not self.finished
                    break
        return TrainResult(list(self.outcomes), self.finished, self.episodes, self.updates, self.wall_s, records)

    def _end_stage(self) -> None:
        super()._end_stage()
        for buf in self.buffers.values():  # rewards and terminations depend on the radius: every N starts over
            buf.size = 0
            buf.pos = 0

    def _policy_check(self) -> float:
        """Success rate of the noise-free policy on ``success_window`` fresh episodes over up to four drawn tasks."""
        st = self.stage
        assert st is not None  # only the current stage's tracker calls this
        window = st.success_window
        tasks = min(4, window)
        sizes = [window // tasks + (i < window % tasks) for i in range(tasks)]
        hits = 0
        for size in sizes:
            _, tm = self.draw_task()
            env = self._env_for(tm, size, st.threshold_m)
            obs, _ = env.reset(seed=int(self.rng.integers(2**31 - 1)))
            done = np.zeros(size, dtype=bool)
            success = np.zeros(size, dtype=bool)
            for _ in range(env.max_steps):
                obs, _, _, _, info = env.step(self.learner.act(obs))
                new = info["ended"] & ~done
                success |= new & info["success"]
                done |= info["ended"]
                if done.all():
                    break
            hits += int(success.sum())
        return hits / window

    def state_dict(self, include_buffer: bool = True) -> dict:
        """``Trainer.state_dict`` without the buffers or episodes in flight (see the module docstring)."""
        state = super().state_dict(include_buffer=False)
        state.pop("in_flight", None)
        state["sampler_rng"] = self.sampler.rng.bit_generator.state
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        if "sampler_rng" in state:
            self.sampler.rng.bit_generator.state = state["sampler_rng"]
