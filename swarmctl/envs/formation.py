"""The batched formation env: E swarms stepped at once over any ``World``, with masked auto-reset.

Semantics (docs/surrogate.md):
- ``actions`` (E, A, 2) are clipped to [-1, 1] and scaled by ``mission.dynamics.max_speed_m_s`` to the
  commanded horizontal velocity (m/s); the world tracks it for one control period.
- rewards are ``swarmctl.sim.rewards.compute_rewards`` (the paper's six terms), observations
  ``swarmctl.sim.observations`` (layout ``mission.observation``), both from the world's state.
- ``terminated``: a crash (some pair at or within s2), a success (every drone within the stage's d_done at
  once, for ``training.success_hold_s``: the streak of ``swarmctl.mission.streak.SuccessStreak``, the counter eval
  and ``fly`` use too), or, if ``arena.terminate_on_exit``, a drone outside the arena.
  ``truncated``: the time limit ``training.max_steps_per_episode`` reached without termination, or, with
  ``training.success_truncates``, a success (then not a termination). Never both.
- envs that ended are reset inside ``step``: the returned obs is the new episode's first obs and
  ``info["final_obs"]`` / ``info["final_joint_obs"]`` hold the ended episode's last obs (equal to obs for envs
  that did not end), so a learner can bootstrap truncated episodes correctly.
- with ``reward.c_shield`` (needs a world that reports its shields: ``training.shielded``) each drone whose command
  a shield changed in the step also gets ``-c_shield`` (``swarmctl.sim.rewards.shield_penalty``;
  ``info["shield_reward"]``).
- with ``mission.observation_last_command`` every observation also carries each drone's last command (the
  clipped action of the step before; zeros at an episode's start): ``swarmctl.sim.observations.with_last_command``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.envs.surrogate import SurrogateWorld
from swarmctl.envs.world import World, as_resumable
from swarmctl.errors import MissionError
from swarmctl.mission.streak import SuccessStreak
from swarmctl.sim.dynamics import DynamicsParams
from swarmctl.sim.observations import (
    joint_neighbour_index,
    joint_obs_dim,
    neighbour_joint,
    obs_dim,
    observe,
    with_last_command,
)
from swarmctl.sim.rewards import (
    TERM_NAMES,
    RewardKernel,
    RewardParams,
    distances_to_targets,
    near_radius,
    pairwise_distances,
    settle_reward,
    shield_penalty,
)

if TYPE_CHECKING:
    from swarmctl.mission import Mission

START_MODES = ("fixed", "jitter", "random")
_MAX_START_ROUNDS = 200


def sample_starts(
    mode: str,
    base_starts_m: np.ndarray,
    num: int,
    rng: np.random.Generator,
    *,
    jitter_m: float,
    bounds_min_m: tuple[float, float],
    bounds_max_m: tuple[float, float],
    s1_m: float,
    s2_m: float,
) -> np.ndarray:
    """Start positions for ``num`` episodes.

    - ``fixed``: the mission's starts.
    - ``jitter``: the mission's starts plus uniform noise in [-jitter_m, jitter_m] per axis, resampled until
      every drone is inside the arena and every pair is farther apart than s1 (than s2 if the mission's own
      starts are closer than s1).
    - ``random``: uniform in the arena shrunk by a margin (1 m, or a quarter of the smaller side if that is
      less), resampled until every pair is farther apart than s1.

    Resampling redraws only the invalid rows, a bounded number of rounds; a mission where no valid start can
    be found raises ``MissionError``.

    Shapes:
        base_starts_m: (A, 2). Returns (num, A, 2).
    """
    num_drones = base_starts_m.shape[0]
    if mode == "fixed":
        return np.broadcast_to(base_starts_m, (num, num_drones, 2)).copy()
    lo = np.asarray(bounds_min_m, dtype=np.float64)
    hi = np.asarray(bounds_max_m, dtype=np.float64)
    if mode == "jitter":
        base_sep = pairwise_distances(base_starts_m[None]).min() if num_drones > 1 else np.inf
        spacing_m = s1_m if base_sep > s1_m else s2_m

        def draw(n: int) -> np.ndarray:
            return base_starts_m + rng.uniform(-jitter_m, jitter_m, size=(n, num_drones, 2))

        box_lo, box_hi = lo, hi
    elif mode == "random":
        margin_m = min(1.0, 0.25 * float((hi - lo).min()))
        box_lo, box_hi = lo + margin_m, hi - margin_m
        spacing_m = s1_m

        def draw(n: int) -> np.ndarray:
            return rng.uniform(box_lo, box_hi, size=(n, num_drones, 2))

    else:
        raise MissionError(f"unknown start mode {mode!r}", hint=f"use one of {', '.join(START_MODES)}")

    def invalid(s: np.ndarray) -> np.ndarray:
        bad: np.ndarray = np.asarray(((s < box_lo) | (s > box_hi)).any(axis=(1, 2)))
        if num_drones > 1:
            bad |= pairwise_distances(s).min(axis=(1, 2)) <= spacing_m
        return bad

    starts = draw(num)
    bad = invalid(starts)
    for _ in range(_MAX_START_ROUNDS):
        if not bad.any():
            return starts
        idx = np.flatnonzero(bad)
        starts[idx] = draw(idx.size)
        bad[idx] = invalid(starts[idx])
    raise MissionError(
        f"could not place {num_drones} drones with '{mode}' starts at least {spacing_m:g} m apart inside the "
        f"arena after {_MAX_START_ROUNDS} tries",
        hint="enlarge the arena, reduce training.start_jitter_m or reward.s1_m, or use starts: fixed",
    )


def surrogate_world(mission: Mission, num_envs: int, seed: int) -> SurrogateWorld:
    """The world a ``FormationEnv`` builds when it is given none: the vectorized surrogate with the mission's
    dynamics as flown, and its domain randomization (``dynamics.randomize``, drawn from ``[seed, 7]``) where it is
    on. A trainer that wraps the training world (``training.shielded``) wraps this one, so the two differ only by
    the wrapper."""
    randomize = mission.dynamics.randomize
    return SurrogateWorld(DynamicsParams.as_flown(mission), num_envs, mission.n_drones,
                          randomize=randomize if randomize.active else None, rng=np.random.default_rng([seed, 7]))


class FormationEnv:
    """E formation episodes over one ``World`` (default: the vectorized surrogate), stepped at once.

    Args:
        mission: the mission (targets, arena, dynamics, reward, observation layout, time limit).
        num_envs: E; defaults to the world's, or 1.
        world: what moves the drones; defaults to ``SurrogateWorld``.
        threshold_m: the success radius d_done; defaults to ``mission.final_threshold_m``.
        starts: ``fixed`` | ``jitter`` | ``random``; defaults to ``mission.training.starts``.
        seed: seeds the start sampler; defaults to ``mission.training.seed``.

    Shapes:
        reset() -> obs (E, A, obs_dim), info. step(actions (E, A, 2)) -> obs (E, A, obs_dim), rewards (E, A),
        terminated (E,), truncated (E,), info. Every returned array is fresh (never overwritten later).
    """

    def __init__(
        self,
        mission: Mission,
        num_envs: int | None = None,
        world: World | None = None,
        threshold_m: float | None = None,
        starts: str | None = None,
        seed: int | None = None,
    ) -> None:
        self.mission = mission
        self.num_agents = mission.n_drones
        self.agent_names = list(mission.agent_names)
        self.seed = mission.training.seed if seed is None else seed
        randomize = mission.dynamics.randomize
        if world is None:
            world = surrogate_world(mission, num_envs or 1, self.seed)
        elif num_envs is not None and num_envs != world.num_envs:
            raise ValueError(f"num_envs={num_envs} but the world has {world.num_envs} envs")
        if world.num_drones != self.num_agents:
            raise MissionError(
                f"the world has {world.num_drones} drones but mission {mission.name!r} has {self.num_agents}"
            )
        self.world = world
        self._resumable_world = as_resumable(world)
        self.num_envs = world.num_envs
        self.reward_params = RewardParams.from_mission(mission)
        rs = mission.reward
        self._settle = {"c_settle": float(rs.c_settle), "c_precision": float(rs.c_precision),
                        "c_arrival": float(rs.c_arrival), "c_command": float(rs.c_command)}
        self._settle_on = any(c > 0 for c in self._settle.values())
        self._settle_radius_m = None if rs.settle_radius_m is None else float(rs.settle_radius_m)
        self._c_shield = float(rs.c_shield)
        if self._c_shield > 0 and not all(hasattr(world, k) for k in ("separation_now", "geofence_now")):
            raise MissionError(
                f"reward.c_shield {self._c_shield:g} needs a world that reports its shields, not a "
                f"{type(world).__name__}",
                hint="set training.shielded: true (the trainer then wraps its world in the flight's shields)",
            )
        self.max_speed_m_s = float(mission.dynamics.max_speed_m_s)
        self.max_steps = int(mission.training.max_steps_per_episode)
        self.control_period_s = float(mission.control_period_s)
        self.observation_mode = mission.observation
        self.last_command = bool(mission.observation_last_command)
        self.neighbours = int(mission.observation_neighbours)
        self.obs_dim = obs_dim(self.observation_mode, self.num_agents, self.last_command, self.neighbours)
        self.joint_obs_dim = joint_obs_dim(self.num_agents, self.last_command, self.observation_mode,
                                           self.neighbours)
        self.action_dim = 2
        self.term_names = TERM_NAMES
        self.terminate_on_exit = bool(mission.arena.terminate_on_exit)
        self.success_truncates = bool(mission.training.success_truncates)
        self.start_mode = starts if starts is not None else mission.training.starts
        if self.start_mode not in START_MODES:
            raise MissionError(f"unknown start mode {self.start_mode!r}", hint=f"use one of {', '.join(START_MODES)}")
        self.start_jitter_m = float(mission.training.start_jitter_m)
        self.base_starts_m = np.array(mission.starts_m, dtype=np.float64)
        self._targets_m = np.broadcast_to(np.asarray(mission.targets_m, dtype=np.float64),
                                          (self.num_envs, self.num_agents, 2)).copy()
        self._targets_m.setflags(write=False)
        self.rng = np.random.default_rng(self.seed)
        self.hold_steps = mission.formation_hold_steps
        self._streak = SuccessStreak(self.num_envs, self.hold_steps)  # the success rule's counter
        self.obs_noise_m = float(randomize.obs_noise_m)
        self.obs_noise_m_s = float(randomize.obs_noise_m_s)
        self._noise_rng = np.random.default_rng([self.seed, 11])

        shape = (self.num_envs, self.num_agents)
        self._cmd = np.empty(shape + (2,), dtype=np.float64)
        self._last_cmd = np.zeros(shape + (2,), dtype=np.float64)  # normalized, as the actions
        # Agent-major (A, E), contiguous, owned here: the reward kernel's layout (see RewardKernel).
        self._prev_dist = np.full(shape[::-1], np.inf)
        self._prev_near = np.zeros(shape[::-1], dtype=bool)
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._return = np.zeros(shape)
        self._joint: np.ndarray | None = None
        self._all = np.ones(self.num_envs, dtype=bool)
        self._rewards = RewardKernel(self.reward_params, self.num_envs, self.num_agents)
        self._lo, self._hi = np.array(-1.0), np.array(1.0)
        self._vmax = np.array(self.max_speed_m_s)
        self._max_steps = np.array(self.max_steps, dtype=np.int64)
        self._one = np.array(1, dtype=np.int64)  # 0-d constants: numpy converts Python scalars on every call
        self._threshold_m = 0.0
        self.set_threshold(mission.final_threshold_m if threshold_m is None else threshold_m)
        self._success_counts: np.ndarray | None = None  # None: a success ends the episode in every env

    # -- configuration -------------------------------------------------------------------------------------
    @property
    def targets_m(self) -> np.ndarray:
        """Each env's drone targets, (E, A, 2), metres; read-only (change them with ``set_targets``)."""
        return self._targets_m

    def set_targets(self, targets_m: np.ndarray) -> None:
        """Give every env new targets ((A, 2), or (E, A, 2) per env); they take effect from the next step."""
        t = np.broadcast_to(np.asarray(targets_m, dtype=np.float64), (self.num_envs, self.num_agents, 2)).copy()
        if not np.isfinite(t).all():
            raise MissionError("targets must be finite numbers")
        t.setflags(write=False)
        self._targets_m = t
        self._prev_dist = np.ascontiguousarray(distances_to_targets(self.world.pos_m, t).T)
        self._prev_near = self._prev_dist < self._near_r

    def set_success_counts(self, counts: np.ndarray | None) -> None:
        """Which envs a success ends ((E,) bool; None: all, the default). A formation sequence
        (``swarmctl.mission.sequence``) lets only its last formation end an episode."""
        self._success_counts = None if counts is None else np.broadcast_to(np.asarray(counts, dtype=bool),
                                                                           (self.num_envs,)).copy()

    def observation(self) -> np.ndarray:
        """The current observation toward the current targets (after ``set_targets``), (E, A, obs_dim)."""
        if self._joint is None:
            raise RuntimeError("FormationEnv.observation() called before reset()")
        return self._observe()

    @property
    def threshold_m(self) -> float:
        """The current success radius d_done, metres."""
        return self._threshold_m

    def set_threshold(self, threshold_m: float) -> None:
        """Set the success radius d_done (the curriculum stage). Takes effect from the next step."""
        t = float(threshold_m)
        if not t > 0:
            raise MissionError(f"the success threshold must be > 0 m, got {threshold_m}",
                               hint="pass a positive --threshold-m")
        self._threshold_m = t
        self._near_r = near_radius(self.reward_params, t)
        # Re-evaluate "was near" against the new zone so the change itself earns no enter/leave reward.
        self._prev_near = self._prev_dist < self._near_r

    # -- episode API ---------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a new episode in every env. ``seed`` re-seeds the start sampler (same seed, same rollout)."""
        if seed is not None:
            self.seed = seed
            self.rng = np.random.default_rng(seed)
        self._reset_envs(self._all)
        obs = self._observe()
        pos = self.world.pos_m
        info = {
            "pos_m": pos.copy(),
            "dist_m": np.ascontiguousarray(self._prev_dist.T),
            "min_separation_m": self._min_separation(pos),
        }
        return obs, info

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply normalized actions in [-1, 1] to every drone of every env and advance one control period."""
        if self._joint is None:
            raise RuntimeError("FormationEnv.step() called before reset()")
        cmd = self._cmd
        np.maximum(actions, self._lo, out=cmd)
        np.minimum(cmd, self._hi, out=cmd)
        applied = cmd.copy() if self.last_command else None
        clipped = cmd.copy() if self._settle["c_command"] else None  # the normalized action, for c_command
        np.multiply(cmd, self._vmax, out=cmd)
        world = self.world
        world.step(cmd)
        if applied is not None:  # what was really sent: a shielded or live world's monitor may have changed it
            sent = getattr(world, "last_command_m_s", None)
            if sent is not None:
                applied = np.asarray(sent, dtype=np.float64) / self._vmax
        pos, vel = world.pos_m, world.vel_m_s

        r = self._rewards(pos, self._targets_m, self._prev_dist.T, self._prev_near.T, self._threshold_m)
        total = r.total
        if self._settle_on:  # swarmctl's settle / precision / arrival terms inside d_done (off: the paper)
            radius = self._threshold_m if self._settle_radius_m is None else self._settle_radius_m
            settle = settle_reward(r.dist_m, self._prev_dist.T, vel, radius, actions=clipped, **self._settle)
            total = total + settle
        if self._c_shield > 0:  # swarmctl's shield term: each drone a shield overrode this step (off: the paper)
            shield = shield_penalty(world.separation_now, world.geofence_now,  # type: ignore[attr-defined]
                                    self._c_shield)
            total = total + shield
        # No copy: the kernel only reads these, and _reset_envs copies before it writes (info shares them).
        self._prev_dist = r.dist_m.T
        self._prev_near = r.near.T
        steps = self._steps
        np.add(steps, self._one, out=steps)
        np.add(self._return, total, out=self._return)
        oob = r.any_out_of_bounds
        success = self._streak.update(r.success)  # once in formation for hold_steps steps in a row
        if self._success_counts is not None:
            success = success & self._success_counts
        if self.success_truncates:  # a success ends the episode, as a time limit does: not a terminal state
            terminated = r.crashed.copy()
            truncated = np.logical_or(np.greater_equal(steps, self._max_steps), success)
        else:
            terminated = np.logical_or(r.crashed, success)
            truncated = np.greater_equal(steps, self._max_steps)
        if self.terminate_on_exit:
            np.logical_or(terminated, oob, out=terminated)
        ended = np.logical_or(terminated, truncated)
        np.logical_xor(ended, terminated, out=truncated)  # truncated and not terminated

        info: dict[str, Any] = {
            "success": success,
            "in_formation": r.success,
            "crashed": r.crashed,
            "out_of_bounds": oob,
            "min_separation_m": r.min_separation_m,
            "dist_m": r.dist_m,
            "pos_m": pos.copy(),
            "vel_m_s": vel.copy(),
            "reward_terms": r.terms,
            "ended": ended,
        }
        if self._settle_on:  # the reward is the terms' sum plus these (E, A)
            info["settle_reward"] = settle
        if self._c_shield > 0:  # and these (E, A)
            info["shield_reward"] = shield
        obs, self._joint = observe(pos, vel, self._targets_m, self.observation_mode, r.delta, self.neighbours)
        if self.obs_noise_m > 0 or self.obs_noise_m_s > 0:
            obs, self._joint = self._noisy(obs, self._joint)
        if applied is not None:
            obs, self._joint = with_last_command(obs, self._joint, applied, self.observation_mode)
            self._last_cmd = applied
        if b"\x01" in ended.tobytes():  # ended.any() without its Python-level wrapper (a bool is one byte)
            info["final_obs"] = obs
            info["final_joint_obs"] = self._joint
            info["episode_return"] = np.where(ended[:, None], self._return, np.nan)
            info["episode_length"] = np.where(ended, steps, 0)
            self._reset_envs(ended)
            if ended.all():
                obs = self._observe()
            else:  # only the ended envs' rows change
                idx = np.flatnonzero(ended)
                pos, vel = world.pos_m, world.vel_m_s  # re-read: a World may return new arrays after reset
                new_obs, new_joint = observe(pos[idx], vel[idx], self.targets_m[idx], self.observation_mode,
                                              neighbours=self.neighbours)
                if self.obs_noise_m > 0 or self.obs_noise_m_s > 0:
                    new_obs, new_joint = self._noisy(new_obs, new_joint)
                if applied is not None:  # a new episode starts with no command sent
                    new_obs, new_joint = with_last_command(new_obs, new_joint, self._last_cmd[idx],
                                                           self.observation_mode)
                obs = obs.copy()
                obs[idx] = new_obs
                if self.observation_mode == "joint":
                    self._joint = obs[:, 0]
                else:
                    self._joint = self._joint.copy()
                    self._joint[idx] = new_joint
        else:
            info["final_obs"] = obs
            info["final_joint_obs"] = self._joint
        return obs, total, terminated, truncated, info

    def joint_obs(self) -> np.ndarray:
        """The current joint observation (the critic's x), (E, joint_obs_dim)."""
        if self._joint is None:
            raise RuntimeError("FormationEnv.joint_obs() called before reset()")
        return self._joint

    @property
    def episode_steps(self) -> np.ndarray:
        """Steps taken so far in each env's current episode, (E,)."""
        return self._steps.copy()

    # -- state (an exact resume) ---------------------------------------------------------------------------
    @property
    def resumable(self) -> bool:
        """Whether ``state_dict`` saves the episodes in flight: the world is a ``ResumableWorld``."""
        return self._resumable_world is not None

    def state_dict(self) -> dict[str, Any]:
        """The env's state (plain values and numpy arrays, copies): the start sampler's and the telemetry noise's
        RNGs, the threshold and targets, and, if the world is a ``ResumableWorld``, the episodes in flight (the
        world's state, step counters, formation-hold counters, the reward's previous distances, the current
        joint observation; else ``world`` is None)."""
        state: dict[str, Any] = {
            "num_envs": self.num_envs,
            "seed": self.seed,
            "rng": self.rng.bit_generator.state,
            "noise_rng": self._noise_rng.bit_generator.state,
            "threshold_m": self._threshold_m,
            "targets_m": self._targets_m.copy(),
            "world": None,
        }
        if self._resumable_world is not None:
            state.update({
                "world": self._resumable_world.state_dict(),
                "in_formation": self._streak.count.copy(),
                "prev_dist": self._prev_dist.copy(),
                "prev_near": self._prev_near.copy(),
                "steps": self._steps.copy(),
                "return": self._return.copy(),
                "joint": None if self._joint is None else self._joint.copy(),
                "last_cmd": self._last_cmd.copy(),
            })
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` into an env built for the same mission and number of envs. A state without the
        world's (``world`` None) restores the RNGs, threshold and targets only, and ``reset`` must start new
        episodes before ``step``. ValueError if the state does not fit this env."""
        if int(state["num_envs"]) != self.num_envs or np.shape(state["targets_m"]) != self._targets_m.shape:
            raise ValueError(f"env state of shape {np.shape(state['targets_m'])} does not fit this env's "
                             f"{self._targets_m.shape} ({self.num_envs} envs of {self.num_agents} drones)")
        world, resumable = state["world"], self._resumable_world
        if world is not None and resumable is None:
            raise ValueError(f"a {type(self.world).__name__} cannot restore a saved world state")
        self.seed = int(state["seed"])
        self.rng.bit_generator.state = state["rng"]
        self._noise_rng.bit_generator.state = state["noise_rng"]
        targets = np.array(state["targets_m"], dtype=np.float64)
        targets.setflags(write=False)
        self._targets_m = targets
        self.set_threshold(float(state["threshold_m"]))
        if world is None:
            self._joint = None  # no episodes in flight: step() refuses to run before reset()
            return
        assert resumable is not None  # checked above
        resumable.load_state_dict(world)
        # Fresh contiguous arrays where step() replaces them anyway, in place where it updates them in place.
        self._prev_dist = np.array(state["prev_dist"], dtype=np.float64)
        self._prev_near = np.array(state["prev_near"], dtype=bool)
        self._streak.count[...] = np.asarray(state["in_formation"])
        self._steps[...] = np.asarray(state["steps"])
        self._return[...] = np.asarray(state["return"])
        joint = state["joint"]
        self._joint = None if joint is None else np.array(joint, dtype=np.float64)
        if "last_cmd" in state:  # absent in states saved before observation_last_command existed (all zeros then)
            self._last_cmd = np.array(state["last_cmd"], dtype=np.float64)

    # -- internals -----------------------------------------------------------------------------------------
    def _observe(self) -> np.ndarray:
        obs, self._joint = observe(self.world.pos_m, self.world.vel_m_s, self.targets_m, self.observation_mode,
                                   neighbours=self.neighbours)
        if self.obs_noise_m > 0 or self.obs_noise_m_s > 0:
            obs, self._joint = self._noisy(obs, self._joint)
        if self.last_command:
            obs, self._joint = with_last_command(obs, self._joint, self._last_cmd, self.observation_mode)
        return obs

    def _noisy(self, obs: np.ndarray, joint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Telemetry noise (``dynamics.randomize``): the same per-drone noise in every layout that shows it."""
        e, a = obs.shape[0], self.num_agents
        scale = np.array([self.obs_noise_m, self.obs_noise_m, self.obs_noise_m_s, self.obs_noise_m_s])
        noise = self._noise_rng.standard_normal((e, a, 4)) * scale  # (E, A, [dx, dy, vx, vy])
        if self.observation_mode == "neighbours":  # own features noisy; the critic vector is rebuilt from them
            obs = obs.copy()
            obs[..., :4] += noise
            return obs, neighbour_joint(obs, joint_neighbour_index(joint, a, self.neighbours))
        joint = joint + noise.reshape(e, 4 * a)
        if self.observation_mode == "joint":
            return np.broadcast_to(joint[:, None, :], obs.shape).copy(), joint
        obs = obs.copy()
        obs[..., :4] += noise  # own features; "relative" peers' features stay exact differences
        return obs, joint

    def _min_separation(self, pos: np.ndarray) -> np.ndarray:
        if self.num_agents < 2:
            return np.full(self.num_envs, np.inf)
        return pairwise_distances(pos).min(axis=(1, 2))

    def _reset_envs(self, mask: np.ndarray) -> None:
        p = self.reward_params
        n = int(mask.sum())
        new = sample_starts(
            self.start_mode, self.base_starts_m, n, self.rng,
            jitter_m=self.start_jitter_m, bounds_min_m=p.bounds_min_m, bounds_max_m=p.bounds_max_m,
            s1_m=p.s1_m, s2_m=p.s2_m,
        )
        if n == self.num_envs:
            starts = new
        else:
            starts = np.zeros((self.num_envs, self.num_agents, 2))
            starts[mask] = new
        self.world.reset(mask, starts)
        self._streak.reset(mask)
        self._last_cmd[mask] = 0.0
        pos = self.world.pos_m
        if n == self.num_envs:
            self._prev_dist = np.ascontiguousarray(distances_to_targets(pos, self.targets_m).T)
            self._prev_near = self._prev_dist < self._near_r
            self._steps.fill(0)
            self._return.fill(0.0)
        else:
            idx = np.flatnonzero(mask)
            dist = distances_to_targets(pos[idx], self.targets_m[idx]).T
            self._prev_dist = self._prev_dist.copy()
            self._prev_near = self._prev_near.copy()
            self._prev_dist[:, idx] = dist
            self._prev_near[:, idx] = dist < self._near_r
            self._steps[idx] = 0
            self._return[idx] = 0.0
