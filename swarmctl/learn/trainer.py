"""The training loop: collect from parallel surrogate envs -> update -> log -> checkpoint, stage by stage.

Collection: ``mission.training.num_envs`` FormationEnvs (E) are stepped at once. Every batched step the actors
act on all E observations (plus exploration noise), the E transitions go into the replay buffer, and
``updates_per_step`` gradient updates follow (fractions accumulate; the update-to-data ratio is
``updates_per_step / E`` updates per transition). No updates run during a stage's warm-up episodes or before the
buffer holds ``learning_starts`` transitions.

Transitions store the true termination flag only (crash or success; boundary exits if the arena ends
episodes); a time-limit truncation is stored as not terminated, with the ended episode's last observation as
the next observation (the env's ``final_joint_obs``), so the learner bootstraps through it.

Curriculum (``swarmctl.learn.curriculum``): each stage sets the envs' success radius, clears the replay buffer
(rewards and terminations depend on the radius), resets the noise schedule, runs the warm-up, then trains until
promotion or ``max_episodes``. The networks, targets and Adam states carry over from stage to stage.

Interruption and resume: ``run(should_stop=...)`` checks the callback after every batched step, at the step's
*boundary*: the step's transitions are stored, its updates done, its finished episodes recorded and, if a stage
ended, the next stage's episodes started. There ``state_dict()`` is a complete resume state: weights, targets,
Adam states, the replay buffer (rows and write position), counters, the stage's window, every RNG (noise, start
sampling, minibatch indices, dynamics randomization, telemetry noise), the exploration noise's state, and the
episodes in flight in every env (the world's positions, velocities and dynamics state, step counters, the
episodes' running returns). A trainer restored from it with ``load_state_dict`` continues bit-for-bit as the
uninterrupted run: the same weights, metrics and stage ends. ``on_stage_end`` and ``on_step_end`` are called at
the boundary too, so checkpoints saved from them are resume states. A ``state_dict()`` taken anywhere else (an
exception escaped ``run`` mid-step), or for a world that cannot be saved (a live swarm), holds no episodes in
flight: a trainer restored from it starts fresh episodes in every env.

Fine-tuning on a live swarm (``swarmctl train --backend sitl --init C``): pass ``world`` (a
``swarmctl.vehicles.live.LiveWorld``, E = 1), ``init_learner_state`` (the checkpoint's learner), and usually a
constant small ``sigma``, a ``learning_starts`` of one batch and ``policy_check=False``. The loop is the same
code; only the world moves real (or SITL) copters, through the safety monitor. The trainer never imports
the vehicle code: the world is handed in.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from swarmctl.envs.formation import FormationEnv
from swarmctl.envs.world import World
from swarmctl.learn.buffer import Batch, ReplayBuffer
from swarmctl.learn.curriculum import Stage, StageOutcome, StageTracker, plan_stages
from swarmctl.learn.imitation import away_from_nearest, policy_extra
from swarmctl.learn.maddpg import ExplorationNoise, NoiseSchedule, learner_for_mission, noisy_actions
from swarmctl.learn.worlds import training_env
from swarmctl.safety.shielded import ShieldedWorld

if TYPE_CHECKING:
    from swarmctl.mission import Mission

METRIC_FIELDS = (
    "episode",
    "stage",
    "threshold_m",
    "stage_episode",
    "warmup",
    "reward",
    "success",
    "length",
    "crashed",
    "min_separation_m",
    "success_rate",
    "sigma",
    "updates",
    "updates_per_s",
    "critic_loss",
    "actor_loss",
    "wall_s",
)
"""Columns of ``metrics.csv``: one row per finished episode. ``stage`` counts from 1, as the console does (the
record's own ``stage`` is the 0-based index). ``reward`` is the episode return averaged over the agents; ``success_rate`` the stage's windowed rate after this episode; ``wall_s`` training time so far."""


@dataclass
class EpisodeRecord:
    """One finished training episode (a ``metrics.csv`` row)."""

    episode: int
    stage: int
    threshold_m: float
    stage_episode: int
    warmup: bool
    reward: float
    success: bool
    length: int
    crashed: bool
    min_separation_m: float
    success_rate: float
    sigma: float
    updates: int
    updates_per_s: float
    critic_loss: float
    actor_loss: float
    wall_s: float

    def row(self) -> list:
        """The ``metrics.csv`` row: ``stage`` written from 1, as the console counts."""
        return [self.stage + 1 if f == "stage" else getattr(self, f) for f in METRIC_FIELDS]

    @classmethod
    def from_row(cls, row: dict[str, str]) -> EpisodeRecord:
        """A ``metrics.csv`` row (``read_metrics``) back as a record (floats round-trip exactly through ``repr``)."""
        values: dict[str, Any] = {}
        for f in fields(cls):
            text = row[f.name]
            values[f.name] = (text == "True") if f.type == "bool" else int(text) if f.type == "int" else float(text)
        values["stage"] -= 1  # the file counts from 1
        return cls(**values)


@dataclass
class InFlight:
    """The episodes in flight in every env, as the training loop carries them from step to step.

    Shapes:
        obs: (E, A, obs_dim), the actors' current observations. ep_return: (E, A); ep_len, ep_crash,
        ep_minsep: (E,).
    """

    obs: np.ndarray
    ep_return: np.ndarray
    ep_len: np.ndarray
    ep_crash: np.ndarray
    ep_minsep: np.ndarray


@dataclass
class TrainResult:
    """What a ``run`` did."""

    outcomes: list[StageOutcome]
    finished: bool
    """True when every stage ended (False: stopped early by ``should_stop``)."""
    episodes: int
    updates: int
    wall_s: float
    records: list[EpisodeRecord] = field(default_factory=list)


class Trainer:
    """MADDPG + curriculum on FormationEnvs for one mission.

    Args:
        mission: the mission (training hyperparameters, curriculum, env).
        seed: overrides ``mission.training.seed``.
        curriculum: False trains directly at the final threshold.
        max_episodes: overrides every stage's ``max_episodes``.
        on_episode: called with every ``EpisodeRecord`` (the CLI's progress display and CSV writer).
        on_stage_end: called with each ``StageOutcome`` when a stage ends (the CLI saves a checkpoint and plot),
            at the end of that step, once the next stage's episodes have started (a resume point).
        on_step_end: called after every batched step, where ``state_dict()`` is a complete resume state (the
            place to save periodic checkpoints).
        world: collect from this world instead of ``training.num_envs`` surrogate envs (a live swarm).
        init_learner_state: start from these networks, targets and Adam states (``MADDPG.state_dict()``, as in a
            checkpoint's ``learner``) instead of a fresh initialisation.
        sigma: a constant exploration sigma instead of the mission's decay schedule.
        learning_starts: overrides ``training.learning_starts`` (never below one batch).
        policy_check: promotion also needs the noise-free policy to succeed on fresh surrogate episodes (see
            ``StageTracker``). False for a live world: surrogate episodes say nothing about it.
        warmup_episodes: overrides ``curriculum.warmup_episodes`` for every stage.
    """

    def __init__(
        self,
        mission: Mission,
        *,
        seed: int | None = None,
        curriculum: bool = True,
        max_episodes: int | None = None,
        on_episode: Callable[[EpisodeRecord], None] | None = None,
        on_stage_end: Callable[[StageOutcome], None] | None = None,
        on_step_end: Callable[[], None] | None = None,
        world: World | None = None,
        init_learner_state: dict | None = None,
        sigma: float | None = None,
        learning_starts: int | None = None,
        policy_check: bool = True,
        warmup_episodes: int | None = None,
    ) -> None:
        t = mission.training
        self.mission = mission
        self.seed = t.seed if seed is None else int(seed)
        self.curriculum = curriculum
        self.stages: list[Stage] = plan_stages(mission, curriculum, max_episodes, warmup_episodes)
        self.on_episode = on_episode
        self.on_stage_end = on_stage_end
        self.on_step_end = on_step_end
        if world is None:
            self.env = training_env(mission, t.num_envs, threshold_m=self.stages[0].threshold_m, starts=t.starts,
                                    seed=self.seed)
        else:  # a live world already sends every command through the flight's monitor: never wrapped again
            self.env = FormationEnv(mission, world=world, threshold_m=self.stages[0].threshold_m, starts=t.starts,
                                    seed=self.seed)
        self.num_envs = self.env.num_envs
        a = mission.n_drones
        # A live world cannot say what it would have sent: there the shields' noise-free corrections are off
        # (MADDPGConfig.from_mission; swarmctl.pipeline.train says so to the user).
        shield_preview = isinstance(self.env.world, ShieldedWorld)
        self.learner = learner_for_mission(mission, self.env.obs_dim, self.env.joint_obs_dim, seed=self.seed,
                                           shield_preview=shield_preview)
        self.cfg = self.learner.cfg
        if init_learner_state is not None:
            self.learner.load_state_dict(init_learner_state)
        self.policy_check = policy_check
        self.shares_joint_obs = mission.observation == "joint"
        extra_per_drone = 0 if self.cfg.demo is None else self.cfg.demo.extra_dim_per_drone
        # bc_shield_target policy / closing: the shielded world is asked what it would send for the noise-free
        # actions, as each step is collected
        self._preview: ShieldedWorld | None = None
        if extra_per_drone:
            assert isinstance(self.env.world, ShieldedWorld)  # shield_preview above: off for any other world
            assert self.cfg.demo is not None  # extra_per_drone > 0 comes from it
            self._preview = self.env.world
            self._demo = self.cfg.demo
        self.buffer = ReplayBuffer(
            t.buffer_size, a, self.env.joint_obs_dim, self.env.obs_dim, shares_joint_obs=self.shares_joint_obs,
            extra_dim=a * extra_per_drone,
        )
        self.batch = self.buffer.new_batch(t.batch_size)
        self.rng = np.random.default_rng(self.seed + 1)  # noise and env reset seeds
        self.sample_gen = torch.Generator().manual_seed(self.seed + 2)  # minibatch indices
        self.noise = ExplorationNoise(t.noise.kind, (self.num_envs, a, 2), t.noise.ou_theta, self.rng)
        if sigma is None:
            self.schedule = NoiseSchedule(t.noise.sigma_start, t.noise.sigma_end, t.noise.decay_episodes)
        else:
            self.schedule = NoiseSchedule(float(sigma), float(sigma), 1)
        self.updates_per_step = float(t.updates_per_step)
        self.learning_starts = max(int(t.learning_starts if learning_starts is None else learning_starts),
                                   t.batch_size)
        # counters (all restored by load_state_dict)
        self.stage_index = 0
        self.tracker = StageTracker(self.stages[0])
        self.outcomes: list[StageOutcome] = []
        self.episodes = 0
        self.env_steps = 0
        self.updates = 0
        self.wall_s = 0.0
        self.stage_wall_s = 0.0
        self.stage_updates = 0
        self.update_credit = 0.0
        self.last_losses: tuple[float, ...] = (float("nan"), float("nan"))
        self._check_env: FormationEnv | None = None
        self.in_flight: InFlight | None = None
        """The episodes in flight (None: the next ``run`` starts fresh ones in every env)."""
        self._at_boundary = True  # False while a step runs: state_dict() then saves no episodes in flight
        self._ended: list[StageOutcome] = []  # stage ends of the current step, reported at its boundary

    # ------------------------------------------------------------------ properties
    @property
    def finished(self) -> bool:
        """Every stage has ended."""
        return self.stage_index >= len(self.stages)

    @property
    def stage(self) -> Stage | None:
        return None if self.finished else self.stages[self.stage_index]

    # ------------------------------------------------------------------ main loop
    def run(
        self, should_stop: Callable[[], bool] | None = None, max_wall_s: float | None = None
    ) -> TrainResult:
        """Train until every stage ends, ``should_stop()`` returns True, or ``max_wall_s`` of training time passed.

        A call continues the episodes in flight (the first call, or one after restoring a state without them,
        starts fresh episodes in every env), so calling ``run`` again, or on a trainer restored with
        ``load_state_dict``, continues the same training exactly (see the module docstring).

        While it runs, subnormal floats are flushed to zero (``torch.set_flush_denormal``): Adam's second moments
        underflow to subnormals, which are far slower on x86 (measured here: 85 us vs 3 us for one ``sqrt`` of
        the critic's moments). The setting is process-global CPU state, so it is switched off again on return.
        """
        torch.set_flush_denormal(True)
        try:
            return self._run(should_stop, max_wall_s)
        finally:
            torch.set_flush_denormal(False)

    def _start_episodes(self) -> InFlight:
        """Fresh episodes in every env at the current stage's radius (the reset seed comes from the trainer's RNG)."""
        assert self.stage is not None  # only called while a stage runs
        e, a = self.num_envs, self.mission.n_drones
        self.env.set_threshold(self.stage.threshold_m)
        obs, _ = self.env.reset(seed=int(self.rng.integers(2**31 - 1)))
        self.noise.reset(np.ones(e, dtype=bool))
        return InFlight(obs, np.zeros((e, a)), np.zeros(e, dtype=np.int64), np.zeros(e, dtype=bool),
                        np.full(e, np.inf))

    def _update_from(self, buf: ReplayBuffer, batch: Batch) -> None:
        """The learner updates one env step has earned (``updates_per_step``, fractions carried over), each on a
        minibatch sampled from ``buf`` into ``batch``; the losses of the last one are kept."""
        self.update_credit += self.updates_per_step
        n = int(self.update_credit)
        self.update_credit -= n
        for k in range(n):
            losses = self.learner.update(buf.sample_into(batch, self.sample_gen), with_losses=k == n - 1)
            if losses is not None:
                self.last_losses = (float(losses[0]), float(losses[1]))
        self.updates += n
        self.stage_updates += n

    def _record_ended(self, ended: np.ndarray, success: np.ndarray, ep_return: np.ndarray, ep_len: np.ndarray,
                      ep_crash: np.ndarray, ep_minsep: np.ndarray, sigma: float, updates_per_s: float,
                      records: list[EpisodeRecord]) -> None:
        """Record the episodes that ended this step with the stage's tracker (in env order, none after the stage
        is done: the rest are dropped), report each, and zero those envs' episode accumulators.

        Shapes:
            ended, success, ep_len, ep_crash, ep_minsep: (E,); ep_return: (E, A).
        """
        stage = self.stage
        # the loop runs while not finished, and the stage ends only after these records (_end_stage)
        assert stage is not None
        for i in np.flatnonzero(ended):
            if self.tracker.done:
                break  # the stage ended on an earlier env of this step: drop the rest
            self.tracker.record(bool(success[i]), check=self._policy_check if self.policy_check else None)
            self.episodes += 1
            rec = EpisodeRecord(
                episode=self.episodes,
                stage=self.stage_index,
                threshold_m=stage.threshold_m,
                stage_episode=self.tracker.episodes,
                warmup=self.tracker.episodes <= stage.warmup_episodes,
                reward=float(ep_return[i].mean()),
                success=bool(success[i]),
                length=int(ep_len[i]),
                crashed=bool(ep_crash[i]),
                min_separation_m=float(ep_minsep[i]),
                success_rate=self.tracker.success_rate,
                sigma=sigma,
                updates=self.updates,
                updates_per_s=updates_per_s,
                critic_loss=self.last_losses[0],
                actor_loss=self.last_losses[1],
                wall_s=self.wall_s,
            )
            records.append(rec)
            self._report(rec)
        ep_return[ended] = 0.0
        ep_len[ended] = 0
        ep_crash[ended] = False
        ep_minsep[ended] = np.inf

    def _run(self, should_stop: Callable[[], bool] | None, max_wall_s: float | None) -> TrainResult:
        records: list[EpisodeRecord] = []
        if self.finished:
            return TrainResult(list(self.outcomes), True, self.episodes, self.updates, self.wall_s, records)
        env, learner, buf, batch = self.env, self.learner, self.buffer, self.batch
        if self.in_flight is None:
            self.in_flight = self._start_episodes()
        fl = self.in_flight
        # Updated in place from here on (so fl always holds them); only fl.obs is replaced, every step.
        obs, ep_return, ep_len, ep_crash, ep_minsep = fl.obs, fl.ep_return, fl.ep_len, fl.ep_crash, fl.ep_minsep
        joint = env.joint_obs()
        e = self.num_envs
        rate_t0, rate_n0 = time.perf_counter(), self.updates
        updates_per_s = 0.0
        t_prev = time.perf_counter()

        while not self.finished:
            self._at_boundary = False
            tracker = self.tracker
            sigma = self.schedule.sigma(tracker.episodes)
            mu = learner.act(obs)
            extra = None
            if self._preview is not None:  # what the shields would send for the noise-free actions, normalized
                vmax = env.max_speed_m_s
                sent = self._preview.preview(np.clip(mu, -1.0, 1.0) * vmax) / vmax
                extra = policy_extra(mu, sent, away_from_nearest(self._preview.pos_m), self._demo)
            actions = noisy_actions(mu, self.noise.sample(sigma))
            next_obs, rewards, terminated, truncated, info = env.step(actions)
            final_joint = info["final_joint_obs"]
            buf.add(
                joint,
                actions,
                rewards,
                terminated,
                final_joint,
                None if self.shares_joint_obs else obs,
                None if self.shares_joint_obs else info["final_obs"],
                extra,
            )
            self.env_steps += e
            ep_return += rewards
            ep_len += 1
            ep_crash |= info["crashed"]
            np.minimum(ep_minsep, info["min_separation_m"], out=ep_minsep)

            if not tracker.in_warmup and len(buf) >= self.learning_starts:
                self._update_from(buf, batch)

            now = time.perf_counter()
            self.wall_s += now - t_prev
            self.stage_wall_s += now - t_prev
            t_prev = now
            if now - rate_t0 > 1.0:
                updates_per_s = (self.updates - rate_n0) / (now - rate_t0)
                rate_t0, rate_n0 = now, self.updates

            ended = info["ended"]
            if ended.any():
                self._record_ended(ended, info["success"], ep_return, ep_len, ep_crash, ep_minsep, sigma,
                                   updates_per_s, records)
                self.noise.reset(ended)
                if self.tracker.done:
                    self._end_stage()
                    if not self.finished:
                        # New stage: new threshold, fresh episodes everywhere.
                        assert self.stage is not None  # not finished: checked just above
                        env.set_threshold(self.stage.threshold_m)
                        next_obs, _ = env.reset(seed=int(self.rng.integers(2**31 - 1)))
                        self.noise.reset(np.ones(e, dtype=bool))
                        ep_return[:] = 0.0
                        ep_len[:] = 0
                        ep_crash[:] = False
                        ep_minsep[:] = np.inf
            fl.obs = obs = next_obs
            joint = env.joint_obs()
            # The step's boundary: everything above is done, so state_dict() is a resume state from here.
            self._at_boundary = True
            self._boundary()
            if self.finished:
                break
            if should_stop is not None and should_stop():
                break
            if max_wall_s is not None and self.wall_s >= max_wall_s:
                break
        return TrainResult(
            list(self.outcomes), self.finished, self.episodes, self.updates, self.wall_s, records
        )

    def _boundary(self) -> None:
        """The end of a step: report the stages that ended in it, then ``on_step_end``."""
        while self._ended:
            outcome = self._ended.pop(0)
            if self.on_stage_end is not None:
                self.on_stage_end(outcome)
        if self.on_step_end is not None:
            self.on_step_end()

    def _policy_check(self) -> float:
        """Success rate of the noise-free policy on ``success_window`` fresh episodes at the stage's radius.

        Uses its own env (training starts, episodes end as in training); its seed comes from the trainer's RNG,
        so runs stay reproducible and resumable.
        """
        st = self.stage
        assert st is not None  # only the current stage's tracker calls this, while that stage runs
        n = st.success_window
        if self._check_env is None or self._check_env.num_envs != n:
            self._check_env = training_env(self.mission, n, threshold_m=st.threshold_m,
                                           starts=self.mission.training.starts, seed=self.seed)
        env = self._check_env
        env.set_threshold(st.threshold_m)
        obs, _ = env.reset(seed=int(self.rng.integers(2**31 - 1)))
        done = np.zeros(n, dtype=bool)
        success = np.zeros(n, dtype=bool)
        for _ in range(self.env.max_steps):
            obs, _, _, _, info = env.step(self.learner.act(obs))
            new = info["ended"] & ~done
            success |= new & info["success"]
            done |= info["ended"]
            if done.all():
                break
        return float(success.mean())

    def _report(self, rec: EpisodeRecord) -> None:
        if self.on_episode is not None:
            self.on_episode(rec)

    def _end_stage(self) -> None:
        tr, st = self.tracker, self.stage
        assert st is not None  # called when the current stage's tracker is done, before stage_index moves on
        outcome = StageOutcome(
            index=st.index,
            threshold_m=st.threshold_m,
            episodes=tr.episodes,
            converged=tr.converged_at is not None,
            episodes_to_converge=tr.converged_at,
            final_success_rate=tr.success_rate,
            updates=self.stage_updates,
            wall_s=self.stage_wall_s,
            policy_checks=[list(c) for c in tr.checks],
        )
        self.outcomes.append(outcome)
        self.stage_index += 1
        self.stage_updates = 0
        self.stage_wall_s = 0.0
        self.update_credit = 0.0
        stage = self.stage
        if stage is not None:  # None: every stage has ended (finished)
            self.tracker = StageTracker(stage)
            # Rewards and terminations in the buffer were computed with the old radius: start the new task's data.
            self.buffer.size = 0
            self.buffer.pos = 0
        self._ended.append(outcome)  # reported at the step's boundary (_boundary)

    # ------------------------------------------------------------------ state
    def state_dict(self, include_buffer: bool = True) -> dict:
        """Everything ``load_state_dict`` needs to continue (plain types and tensors: weights-only loadable)."""
        state = {
            "learner": self.learner.state_dict(),
            "stage_index": self.stage_index,
            "tracker": self.tracker.state_dict(),
            "outcomes": [o.to_dict() for o in self.outcomes],
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_s": self.wall_s,
            "stage_wall_s": self.stage_wall_s,
            "stage_updates": self.stage_updates,
            "update_credit": self.update_credit,
            "last_losses": list(self.last_losses),
            "rng": self.rng.bit_generator.state,
            "sample_gen": self.sample_gen.get_state(),
            "seed": self.seed,
            "curriculum": self.curriculum,
            "stages": [vars(s).copy() for s in self.stages],
        }
        if include_buffer:
            state["buffer"] = self.buffer.state_dict()
        state["env"] = _to_tensors(self.env.state_dict())  # its RNGs, and the world's state where it has one
        fl = self.in_flight
        if fl is not None and self._at_boundary and self.env.resumable:
            state["in_flight"] = _to_tensors({
                "obs": fl.obs,
                "ep_return": fl.ep_return,
                "ep_len": fl.ep_len,
                "ep_crash": fl.ep_crash,
                "ep_minsep": fl.ep_minsep,
                "noise": self.noise.state,
            })
        if self._check_env is not None:
            state["check_env"] = _to_tensors(self._check_env.state_dict())
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict()``. The trainer must be built for the same mission and options."""
        stages = [Stage(**s) for s in state["stages"]]
        if stages != self.stages:
            raise ValueError(
                f"the checkpoint's stage plan {[s.threshold_m for s in stages]} (curriculum={state['curriculum']}) "
                f"differs from this run's {[s.threshold_m for s in self.stages]} (curriculum={self.curriculum})"
            )
        self.learner.load_state_dict(state["learner"])
        self.stage_index = int(state["stage_index"])
        self.outcomes = [StageOutcome(**o) for o in state["outcomes"]]
        stage = self.stage
        if stage is not None:  # None: every stage has ended (finished)
            self.tracker = StageTracker(stage)
            self.tracker.load_state_dict(state["tracker"])
        self.episodes = int(state["episodes"])
        self.env_steps = int(state["env_steps"])
        self.updates = int(state["updates"])
        self.wall_s = float(state["wall_s"])
        self.stage_wall_s = float(state["stage_wall_s"])
        self.stage_updates = int(state["stage_updates"])
        self.update_credit = float(state["update_credit"])
        self.last_losses = tuple(float(v) for v in state["last_losses"])
        self.rng.bit_generator.state = state["rng"]
        self.sample_gen.set_state(state["sample_gen"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])
        self._ended = []
        self._at_boundary = True
        self.in_flight = None  # without a saved one, the next run starts fresh episodes
        if "env" in state:  # (checkpoints before exact resume lack it)
            env_state = _to_arrays(state["env"])
            if not self.env.resumable:
                env_state["world"] = None  # a state taken on the surrogate, resumed on a live world: RNGs only
            self.env.load_state_dict(env_state)
        if "in_flight" in state and "env" in state and self.env.resumable and not self.finished:
            fl = _to_arrays(state["in_flight"])
            self.noise.state[...] = fl["noise"]
            self.in_flight = InFlight(fl["obs"], fl["ep_return"], fl["ep_len"], fl["ep_crash"], fl["ep_minsep"])
        self._check_env = None
        if "check_env" in state:
            check = _to_arrays(state["check_env"])
            self._check_env = training_env(self.mission, int(check["num_envs"]),
                                           threshold_m=self.mission.final_threshold_m,
                                           starts=self.mission.training.starts, seed=self.seed)
            self._check_env.load_state_dict(check)


def _to_tensors(obj: Any) -> Any:
    """numpy arrays (in nested dicts and lists) as tensors, so a checkpoint loads weights-only."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.array(obj))  # a writable, contiguous copy
    if isinstance(obj, dict):
        return {k: _to_tensors(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_tensors(v) for v in obj]
    return obj


def _to_arrays(obj: Any) -> Any:
    """``_to_tensors`` undone: tensors back as numpy arrays (copies)."""
    if isinstance(obj, torch.Tensor):
        return obj.numpy().copy()
    if isinstance(obj, dict):
        return {k: _to_arrays(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_arrays(v) for v in obj]
    return obj


def write_metrics_header(path: Path) -> None:
    """Start ``metrics.csv`` with its header row."""
    with open(path, "w", newline="") as f:
        csv.writer(f).writerow(METRIC_FIELDS)


def append_metrics(path: Path, records: list[EpisodeRecord]) -> None:
    """Append rows to ``metrics.csv``."""
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        for r in records:
            w.writerow(r.row())


def read_metrics(path: Path) -> list[dict[str, str]]:
    """``metrics.csv`` rows as dicts of strings."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
