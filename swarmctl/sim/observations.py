"""Observations, computed from world state only (any World: surrogate, SITL, real copters).

Every drone's feature vector is the paper's ``o_i = [dx, dy, vx, vy]`` with ``dx = x - x_target`` (metres) and
``vx`` its velocity (m/s), both in the mission frame (ENU: x east, y north). Values are raw SI units; nothing is
normalised here (a learner may scale them). Three actor layouts exist (``Mission.observation``):

- ``joint``: the paper's ``x = [o_1, ..., o_N]`` in agent order, identical for every agent (4A values).
- ``local``: the drone's own ``o_i`` only (4 values). Such a drone cannot see the others.
- ``relative``: own ``o_i``, then for every other drone j in agent order (self skipped)
  ``[x_j - x_i, y_j - y_i, vx_j - vx_i, vy_j - vy_i]`` (4 + 4(A-1) values).

The critic's input is always the joint vector (``joint_obs``).

With ``Mission.observation_last_command`` (swarmctl's addition; off in the paper) every layout also carries the
last velocity command sent to the drones it shows, normalized as actions (m/s over ``dynamics.max_speed_m_s``,
in [-1, 1]): ``joint`` appends all A commands in agent order, ``local`` the drone's own, ``relative`` its own then
the others' in the ``relative`` order; the critic's joint vector appends all A. The command is the one still in
flight behind the autopilot's delay, which position and velocity cannot show: without it the observation is not
Markov under a delay, and the policy cannot tell what it has already asked for (docs/training.md).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmctl.mission import Mission

OBSERVATION_MODES = ("joint", "local", "relative")
FEATURES_PER_DRONE = 4
COMMAND_DIM = 2
"""Values per drone of the last command (``observation_last_command``): the normalized velocity command."""
_C128 = np.dtype(np.complex128)  # a dtype object: view() resolves a type object on every call


def obs_dim(mode: str, num_drones: int, last_command: bool = False) -> int:
    """Length of one actor observation for ``mode`` and ``num_drones`` drones (plus the last commands)."""
    if mode == "joint":
        return (FEATURES_PER_DRONE + COMMAND_DIM * last_command) * num_drones
    if mode == "local":
        return FEATURES_PER_DRONE + COMMAND_DIM * last_command
    if mode == "relative":
        return (FEATURES_PER_DRONE + COMMAND_DIM * last_command) * num_drones
    raise ValueError(f"unknown observation mode {mode!r}; expected one of {OBSERVATION_MODES}")


def joint_obs_dim(num_drones: int, last_command: bool = False) -> int:
    """Length of the joint (critic) observation: 4A, plus 2A with the last commands."""
    return (FEATURES_PER_DRONE + COMMAND_DIM * last_command) * num_drones


def with_last_command(
    obs: np.ndarray, joint: np.ndarray, last_cmd: np.ndarray, mode: str
) -> tuple[np.ndarray, np.ndarray]:
    """Append the last commands to actor observations and the joint observation (module docstring).

    Args:
        obs, joint: ``observe``'s output (without commands).
        last_cmd: the last velocity command each drone was sent, normalized as actions (zeros at an
            episode's start).
        mode: the layout of ``obs``.

    Shapes:
        obs: (E, A, obs_dim(mode, A)); joint: (E, 4A); last_cmd: (E, A, 2).
        Returns obs (E, A, obs_dim(mode, A, True)) and joint (E, 6A), both fresh.
    """
    e, a = last_cmd.shape[0], last_cmd.shape[1]
    flat = last_cmd.reshape(e, COMMAND_DIM * a)
    joint_out = np.concatenate([joint, flat], axis=-1)
    if mode == "joint":
        own_first = np.broadcast_to(flat[:, None, :], (e, a, COMMAND_DIM * a))
    elif mode == "local":
        own_first = last_cmd
    elif mode == "relative":
        order = np.concatenate([np.arange(a)[:, None], _others_index(a)], axis=1)  # (A, A): self, then others
        own_first = last_cmd[:, order].reshape(e, a, COMMAND_DIM * a)
    else:
        raise ValueError(f"unknown observation mode {mode!r}; expected one of {OBSERVATION_MODES}")
    return np.concatenate([obs, own_first], axis=-1), joint_out


def drone_features(
    pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """Per-drone features ``[dx, dy, vx, vy]`` with ``dx = x - x_target``.

    Args:
        pos_m: positions, metres.
        vel_m_s: velocities, m/s.
        targets_m: each drone's target; broadcasts against ``pos_m`` (e.g. (A, 2) or (E, A, 2)).
        out: optional float64 buffer to write into.

    Shapes:
        pos_m, vel_m_s: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A, 4).
    """
    if out is None:
        out = np.empty(pos_m.shape[:-1] + (FEATURES_PER_DRONE,), dtype=np.float64)
    np.subtract(pos_m, targets_m, out=out[..., 0:2])
    out[..., 2:4] = vel_m_s
    return out


def joint_obs(features: np.ndarray) -> np.ndarray:
    """The joint observation ``[o_1, ..., o_N]`` (the critic's x), a view when ``features`` is contiguous.

    Shapes:
        features: (E, A, 4). Returns (E, 4A).
    """
    return features.reshape(features.shape[0], -1)


@lru_cache(maxsize=64)
def _others_index(num_drones: int) -> np.ndarray:
    """For each drone i, the other drones' indices in agent order, self skipped. Shape (A, A-1)."""
    idx = np.array([[j for j in range(num_drones) if j != i] for i in range(num_drones)], dtype=np.intp)
    idx = idx.reshape(num_drones, max(num_drones - 1, 0))
    idx.setflags(write=False)
    return idx


def actor_obs(
    features: np.ndarray,
    mode: str,
    pos_m: np.ndarray | None = None,
    vel_m_s: np.ndarray | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Every agent's actor observation in the layout ``mode`` (see the module docstring).

    Args:
        features: ``drone_features`` output.
        mode: ``joint``, ``local`` or ``relative``.
        pos_m, vel_m_s: needed by ``relative`` only (relative positions are not recoverable from ``dx``
            when targets differ); defaults to None.
        out: optional float64 buffer to write into.

    Shapes:
        features: (E, A, 4); pos_m, vel_m_s: (E, A, 2). Returns (E, A, obs_dim(mode, A)).
    """
    num_envs, num_drones = features.shape[0], features.shape[1]
    dim = obs_dim(mode, num_drones)
    if out is None:
        out = np.empty((num_envs, num_drones, dim), dtype=np.float64)
    if mode == "joint":
        out[...] = features.reshape(num_envs, 1, dim)
    elif mode == "local":
        out[...] = features
    else:  # relative (obs_dim already rejected unknown modes)
        if pos_m is None or vel_m_s is None:
            raise ValueError("observation mode 'relative' needs pos_m and vel_m_s")
        out[..., 0:4] = features
        if num_drones > 1:
            others = _others_index(num_drones)
            rel = out[..., 4:].reshape(num_envs, num_drones, num_drones - 1, 4)
            # rel[e, i, k] = state[e, others[i, k]] - state[e, i]
            np.subtract(pos_m[:, others], pos_m[:, :, None, :], out=rel[..., 0:2])
            np.subtract(vel_m_s[:, others], vel_m_s[:, :, None, :], out=rel[..., 2:4])
    return out


def observe(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    targets_m: np.ndarray,
    mode: str,
    delta: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Actor observations and the joint (critic) observation straight from world state.

    Equal to ``actor_obs(drone_features(...), mode, ...)`` and ``joint_obs(...)``, built with fewer and
    cheaper array ops (the env's per-step path): each drone's features are written as two complex numbers
    (``dx + i dy``, ``vx + i vy``) instead of four strided floats.

    ``delta`` (complex ``dx + i dy``, e.g. ``RewardResult.delta``) saves recomputing ``pos_m - targets_m``.

    Shapes:
        pos_m, vel_m_s: (E, A, 2) float64; targets_m: (A, 2) or (E, A, 2); delta: (E, A) complex.
        Returns obs (E, A, obs_dim(mode, A)) and joint (E, 4A), both fresh.
    """
    num_envs, num_drones = pos_m.shape[0], pos_m.shape[1]
    feats = np.empty((num_envs, num_drones, FEATURES_PER_DRONE))
    fc = feats.view(_C128)
    if delta is None:
        np.subtract(_complex(pos_m), _complex(targets_m), out=fc[..., 0])
    else:
        fc[..., 0] = delta
    fc[..., 1] = _complex(vel_m_s)
    joint = feats.reshape(num_envs, FEATURES_PER_DRONE * num_drones)
    if mode == "joint":
        obs = np.empty((num_envs, num_drones, FEATURES_PER_DRONE * num_drones))
        obs[...] = joint[:, None, :]
        return obs, joint
    if mode == "local":
        return feats.copy(), joint
    return actor_obs(feats, mode, pos_m, vel_m_s), joint


def _complex(xy: np.ndarray) -> np.ndarray:
    if xy.flags.c_contiguous and xy.dtype == np.float64:
        return xy.view(_C128)[..., 0]
    return np.ascontiguousarray(xy, dtype=np.float64).view(np.complex128)[..., 0]


def observe_mission(
    mission: Mission, pos_m: np.ndarray, vel_m_s: np.ndarray, last_cmd: np.ndarray | None = None,
    targets_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``observe`` in ``mission``'s layout toward ``targets_m`` (default: the mission's first formation), with the
    last commands where the mission asks for them (``observation_last_command``; None: no command sent yet,
    zeros). What every backend's policy sees; a formation sequence passes its current targets
    (``swarmctl.mission.sequence``).

    Shapes:
        pos_m, vel_m_s, last_cmd: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns obs (E, A, obs_dim) and joint
        (E, joint_obs_dim).
    """
    tg = mission.targets_m if targets_m is None else targets_m
    targets = np.broadcast_to(np.asarray(tg, dtype=np.float64), pos_m.shape)
    obs, joint = observe(pos_m, vel_m_s, targets, mission.observation)
    if mission.observation_last_command:
        cmd = np.zeros(pos_m.shape) if last_cmd is None else np.asarray(last_cmd, dtype=np.float64)
        obs, joint = with_last_command(obs, joint, cmd, mission.observation)
    return obs, joint
