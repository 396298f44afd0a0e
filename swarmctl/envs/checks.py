"""The FormationEnv contract as assertions (in the spirit of gymnasium's ``env_checker``).

``check_env(make_env)`` drives an env with random actions and raises ``EnvContractError`` quoting the bad
values when it breaks the contract of docs/surrogate.md and ``swarmctl.envs.formation``: shapes and dtypes,
``terminated`` and ``truncated`` never both, actions clipped to [-1, 1], the masked auto-reset with ``final_obs``, observations equal to
``swarmctl.sim.observations`` of the world's state, rewards equal to the sum of their terms, the speed limit,
returned arrays never overwritten later, and the same seed giving the same rollout. A new World (SITL, real)
can be checked with the same function.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from swarmctl.envs.formation import FormationEnv
from swarmctl.sim.observations import (
    actor_obs,
    drone_features,
    joint_obs,
    neighbour_index,
    neighbour_joint,
    with_last_command,
)

INFO_KEYS = ("success", "crashed", "out_of_bounds", "min_separation_m", "dist_m", "pos_m", "vel_m_s",
             "reward_terms", "ended", "final_obs", "final_joint_obs")


class EnvContractError(AssertionError):
    """The env broke its contract; the message quotes what was expected and what was seen."""


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise EnvContractError(message)


def _shape(name: str, a: np.ndarray, shape: tuple[int, ...], dtype: type | None = None) -> None:
    _require(isinstance(a, np.ndarray), f"{name} must be a numpy array, got {type(a).__name__}")
    _require(a.shape == shape, f"{name} has shape {a.shape}, expected {shape}")
    if dtype is not None:
        _require(a.dtype == dtype, f"{name} has dtype {a.dtype}, expected {np.dtype(dtype)}")


def _check_obs_matches_world(env: FormationEnv, obs: np.ndarray, where: str, last_cmd: np.ndarray) -> None:
    """``last_cmd``: the commands the observation must carry (``observation_last_command``): the clipped actions
    of the step, zeros for envs that (re)started."""
    pos, vel = env.world.pos_m, env.world.vel_m_s
    feats = drone_features(pos, vel, env.targets_m)
    want = actor_obs(feats, env.observation_mode, pos, vel, neighbours=env.neighbours)
    if env.observation_mode == "neighbours":
        want_joint = neighbour_joint(want, neighbour_index(pos, env.neighbours))
    else:
        want_joint = joint_obs(feats)
    if env.last_command:
        want, want_joint = with_last_command(want, want_joint, last_cmd, env.observation_mode)
    noise = max(env.obs_noise_m, env.obs_noise_m_s)
    if noise > 0:  # telemetry noise (dynamics.randomize): within 8 sigma of the exact observation, not equal
        _require(bool(np.abs(obs - want).max() <= 8 * noise), f"{where}: obs is further from observations of the "
                 f"world's state than its telemetry noise ({noise:g}) allows (max abs diff "
                 f"{np.abs(obs - want).max():.3g})")
        return
    _require(np.array_equal(obs, want), f"{where}: obs differs from observations of the world's state "
                                         f"(max abs diff {np.abs(obs - want).max():.3g})")
    joint = env.joint_obs()
    _require(np.array_equal(joint, want_joint), f"{where}: joint_obs() differs from the world's state")


def rollout(env: FormationEnv, actions: np.ndarray, seed: int) -> list[tuple[np.ndarray, ...]]:
    """Reset with ``seed`` and apply ``actions`` (T, E, A, 2); return every step's (obs, reward, term, trunc)."""
    obs, _ = env.reset(seed=seed)
    out: list[tuple[np.ndarray, ...]] = [(obs,)]
    for a in actions:
        o, r, te, tr, _ = env.step(a)
        out.append((o, r, te, tr))
    return out


def check_env(make_env: Callable[[], FormationEnv], num_steps: int = 300, seed: int = 0) -> None:
    """Check the FormationEnv contract on envs built by ``make_env`` (called twice, for the seed check).

    Raises:
        EnvContractError: the first broken rule, with the values involved.
    """
    env = make_env()
    num_envs, num_agents, dim = env.num_envs, env.num_agents, env.obs_dim
    rng = np.random.default_rng(seed)
    # Actions beyond [-1, 1] must be clipped, so sample a little wider.
    actions = rng.uniform(-1.3, 1.3, size=(num_steps, num_envs, num_agents, 2))

    obs, info = env.reset(seed=seed)
    _shape("reset obs", obs, (num_envs, num_agents, dim), np.float64)
    _require(np.isfinite(obs).all(), "reset obs has non-finite values")
    _shape("reset info['pos_m']", info["pos_m"], (num_envs, num_agents, 2))
    _check_obs_matches_world(env, obs, "after reset", np.zeros((num_envs, num_agents, 2)))
    _shape("joint_obs()", env.joint_obs(), (num_envs, env.joint_obs_dim), np.float64)
    _require(np.array_equal(env.episode_steps, np.zeros(num_envs)), "episode_steps must be 0 after reset")

    kept: list[tuple[np.ndarray, np.ndarray]] = []
    limit = env.max_speed_m_s * (1 + 1e-9)
    ended_any = False
    for t in range(num_steps):
        steps_before = env.episode_steps
        obs, rew, term, trunc, info = env.step(actions[t])
        _shape("obs", obs, (num_envs, num_agents, dim), np.float64)
        _shape("rewards", rew, (num_envs, num_agents), np.float64)
        _shape("terminated", term, (num_envs,), np.bool_)
        _shape("truncated", trunc, (num_envs,), np.bool_)
        missing = [k for k in INFO_KEYS if k not in info]
        _require(not missing, f"info lacks {missing}")
        _require(np.isfinite(rew).all(), f"step {t}: non-finite rewards {rew}")
        both = term & trunc
        _require(not both.any(), f"step {t}: envs {np.flatnonzero(both).tolist()} are terminated and truncated")
        ended = term | trunc
        _require(np.array_equal(info["ended"], ended), f"step {t}: info['ended'] != terminated | truncated")
        _shape("info['reward_terms']", info["reward_terms"], (num_envs, num_agents, len(env.term_names)))
        _require(np.allclose(info["reward_terms"].sum(axis=-1) + info.get("settle_reward", 0.0), rew, rtol=0,
                             atol=1e-9),
                 f"step {t}: rewards differ from the sum of their terms (and info['settle_reward'])")
        success_ends = info["success"] & env.success_truncates  # a success that is a truncation, not terminal
        _require(np.array_equal(term, info["crashed"] | (info["success"] & ~success_ends) |
                                (info["out_of_bounds"] & env.terminate_on_exit)),
                 f"step {t}: terminated must be crash | success (| out of bounds if terminate_on_exit)")
        truncated_want = ~term & ((steps_before + 1 >= env.max_steps) | success_ends)
        _require(np.array_equal(trunc, truncated_want),
                 f"step {t}: truncated {trunc.tolist()} but the time limit says {truncated_want.tolist()}")
        speed = np.linalg.norm(info["vel_m_s"], axis=-1)
        _require(speed.max() <= limit, f"step {t}: speed {speed.max():.6f} m/s above max {env.max_speed_m_s}")
        final_obs = info["final_obs"]
        _shape("info['final_obs']", final_obs, (num_envs, num_agents, dim))
        _shape("info['final_joint_obs']", info["final_joint_obs"], (num_envs, env.joint_obs_dim))
        live = ~ended
        _require(np.array_equal(final_obs[live], obs[live]),
                 f"step {t}: final_obs must equal obs for envs that did not end")
        sent = np.clip(actions[t], -1.0, 1.0)
        sent[ended] = 0.0  # a new episode starts with no command sent
        _check_obs_matches_world(env, obs, f"step {t}", sent)
        if env.last_command:  # an ended episode's last observation carries the step's commands, not zeros
            want_cmd = np.clip(actions[t], -1.0, 1.0).reshape(num_envs, -1)
            if env.observation_mode == "neighbours":  # the own command follows the slots in every actor's row
                start = 4 + 5 * env.neighbours
                got = info["final_obs"][..., start:start + 2].reshape(num_envs, -1)
            else:
                got = info["final_joint_obs"][:, -2 * num_agents:]
            _require(np.array_equal(got, want_cmd), f"step {t}: final_joint_obs lacks the step's commands")
        steps_now = env.episode_steps
        _require(np.array_equal(steps_now[ended], np.zeros(int(ended.sum()))),
                 f"step {t}: ended envs must restart at step 0, got {steps_now[ended].tolist()}")
        _require(np.array_equal(steps_now[live], steps_before[live] + 1), f"step {t}: step counter broken")
        if ended.any():
            ended_any = True
            _require(np.array_equal(info["episode_length"][ended], steps_before[ended] + 1),
                     f"step {t}: episode_length {info['episode_length'][ended].tolist()} != steps taken")
            _require(np.isfinite(info["episode_return"][ended]).all(), f"step {t}: episode_return not finite")
        kept.append((obs, obs.copy()))
        kept.append((rew, rew.copy()))
    for arr, snapshot in kept:
        _require(np.array_equal(arr, snapshot), "a returned array was overwritten by a later step")
    _require(ended_any or env.max_steps > num_steps,
             f"no episode ended in {num_steps} steps although max_steps is {env.max_steps}")

    a = rollout(make_env(), actions[:50], seed)
    b = rollout(make_env(), actions[:50], seed)
    for t, (x, y) in enumerate(zip(a, b, strict=True)):
        for u, v in zip(x, y, strict=True):
            _require(np.array_equal(u, v), f"same seed, different rollout at step {t}")
    c = rollout(make_env(), np.clip(actions[:50], -1.0, 1.0), seed)
    for t, (x, y) in enumerate(zip(a, c, strict=True)):
        for u, v in zip(x, y, strict=True):
            _require(np.array_equal(u, v), f"actions outside [-1, 1] are not clipped to it (step {t})")
