"""Observations, computed from world state only (any World: surrogate, SITL, real copters).

Every drone's feature vector is the paper's ``o_i = [dx, dy, vx, vy]`` with ``dx = x - x_target`` (metres) and
``vx`` its velocity (m/s), both in the mission frame (ENU: x east, y north). Values are raw SI units; nothing is
normalised here (a learner may scale them). Four actor layouts exist (``Mission.observation``):

- ``joint``: the paper's ``x = [o_1, ..., o_N]`` in agent order, identical for every agent (4A values).
- ``local``: the drone's own ``o_i`` only (4 values). Such a drone cannot see the others.
- ``relative``: own ``o_i``, then for every other drone j in agent order (self skipped)
  ``[x_j - x_i, y_j - y_i, vx_j - vx_i, vy_j - vy_i]`` (4 + 4(A-1) values).

- ``neighbours`` (K = ``Mission.observation_neighbours``): own ``o_i``, then K neighbour slots, nearest first,
  each ``[x_j - x_i, y_j - y_i, vx_j - vx_i, vy_j - vy_i, valid]`` (4 + 5K values, whatever the drone count).
  With fewer than K other drones the missing slots are zeros with ``valid = 0``. Ties in distance go to the
  lower agent index. This is the layout of the shared, permutation-invariant actor (``swarmctl.learn.deepsets``).

The critic's input is the joint vector (``joint_obs``): all drones' ``o_i`` in agent order. In ``neighbours``
mode it is instead every drone's actor observation in agent order, then every drone's K neighbour indices
(float, -1 for an empty slot), ``A * (obs_dim + K)`` values, so a pooled critic can look up its neighbours'
actions (``neighbour_index``).

With ``Mission.observation_last_command`` (swarmctl's addition; off in the paper) every layout also carries the
last velocity command sent to the drones it shows, normalized as actions (m/s over ``dynamics.max_speed_m_s``,
in [-1, 1]): ``joint`` appends all A commands in agent order, ``local`` the drone's own, ``relative`` its own then
the others' in the ``relative`` order; ``neighbours`` its own (2 values), then each slot's neighbour's (2K values,
zeros for an empty slot), after the slots; the critic's joint vector appends all A (``neighbours``: it is rebuilt
from the actor observations with the commands). The command is the one still in
flight behind the autopilot's delay, which position and velocity cannot show: without it the observation is not
Markov under a delay, and the policy cannot tell what it has already asked for (docs/training.md).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmctl.mission import Mission

OBSERVATION_MODES = ("joint", "local", "relative", "neighbours")
FEATURES_PER_DRONE = 4
SLOT_DIM = 5
"""Values per neighbour slot (``neighbours`` mode, without commands): relative position, velocity, valid flag."""
COMMAND_DIM = 2
"""Values per drone of the last command (``observation_last_command``): the normalized velocity command."""
_C128 = np.dtype(np.complex128)  # a dtype object: view() resolves a type object on every call


def obs_dim(mode: str, num_drones: int, last_command: bool = False, neighbours: int = 0) -> int:
    """Length of one actor observation for ``mode`` and ``num_drones`` drones (plus the last commands).

    ``neighbours`` is K, the slot count of the ``neighbours`` mode (its size does not depend on ``num_drones``).
    """
    if mode == "neighbours":
        if neighbours < 1:
            raise ValueError(f"observation mode 'neighbours' needs neighbours >= 1, got {neighbours}")
        return FEATURES_PER_DRONE + SLOT_DIM * neighbours + COMMAND_DIM * last_command * (1 + neighbours)
    if mode == "joint":
        return (FEATURES_PER_DRONE + COMMAND_DIM * last_command) * num_drones
    if mode == "local":
        return FEATURES_PER_DRONE + COMMAND_DIM * last_command
    if mode == "relative":
        return (FEATURES_PER_DRONE + COMMAND_DIM * last_command) * num_drones
    raise ValueError(f"unknown observation mode {mode!r}; expected one of {OBSERVATION_MODES}")


def own_command_column(mode: str, num_drones: int, neighbours: int = 0) -> tuple[int, int]:
    """Where agent i's own last command starts in its observation (``observation_last_command``):
    ``offset + stride * i`` (``joint``: all A commands in agent order; the other layouts: the own one first).

    Returns (offset, stride).
    """
    offset = obs_dim(mode, num_drones, False, neighbours)
    return offset, COMMAND_DIM if mode == "joint" else 0


def joint_obs_dim(num_drones: int, last_command: bool = False, mode: str = "joint", neighbours: int = 0) -> int:
    """Length of the joint (critic) observation: 4A, plus 2A with the last commands; in ``neighbours`` mode
    ``A * (obs_dim + K)`` (every actor observation, then every drone's neighbour indices)."""
    if mode == "neighbours":
        return num_drones * (obs_dim(mode, num_drones, last_command, neighbours) + neighbours)
    return (FEATURES_PER_DRONE + COMMAND_DIM * last_command) * num_drones


def neighbour_columns(neighbours: int, last_command: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Where a ``neighbours`` observation keeps each part: the own columns and every slot's columns.

    Returns:
        own: the columns of ``[dx, dy, vx, vy]`` (then the own command, with ``last_command``).
        slots: per slot, the columns of ``[rel x, rel y, rel vx, rel vy]`` (then that neighbour's command), and
            last the slot's valid flag.

    Shapes:
        own: (4 + 2c,); slots: (K, 5 + 2c), c = 1 with ``last_command`` else 0.
    """
    k = neighbours
    base = FEATURES_PER_DRONE + np.arange(k)[:, None] * SLOT_DIM  # (K, 1)
    own = list(range(FEATURES_PER_DRONE))
    slot = base + np.arange(4)[None, :]
    valid = base + 4
    if last_command:
        start = FEATURES_PER_DRONE + SLOT_DIM * k
        own += [start, start + 1]
        cmd = start + COMMAND_DIM + np.arange(k)[:, None] * COMMAND_DIM + np.arange(COMMAND_DIM)[None, :]
        slot = np.concatenate([slot, cmd], axis=1)
    return np.asarray(own, dtype=np.intp), np.concatenate([slot, valid], axis=1).astype(np.intp)


def neighbour_index(pos_m: np.ndarray, neighbours: int) -> np.ndarray:
    """Every drone's K nearest other drones, nearest first (ties: lower index), -1 for an empty slot.

    Shapes:
        pos_m: (E, A, 2). Returns (E, A, K) int.
    """
    e, a = pos_m.shape[0], pos_m.shape[1]
    k = neighbours
    out = np.full((e, a, k), -1, dtype=np.intp)
    if a < 2:
        return out
    diff = pos_m[:, None, :, :] - pos_m[:, :, None, :]  # [e, i, j] = p_j - p_i
    d2 = np.einsum("eijc,eijc->eij", diff, diff)
    d2[:, np.arange(a), np.arange(a)] = np.inf
    n = min(k, a - 1)
    out[..., :n] = np.argsort(d2, axis=-1, kind="stable")[..., :n]
    return out


def neighbour_obs(
    features: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, neighbours: int
) -> tuple[np.ndarray, np.ndarray]:
    """The ``neighbours`` actor observations (no commands) and the neighbour indices (``neighbour_index``).

    Shapes:
        features: (E, A, 4); pos_m, vel_m_s: (E, A, 2). Returns obs (E, A, 4 + 5K) and index (E, A, K).
    """
    e, a = pos_m.shape[0], pos_m.shape[1]
    k = neighbours
    idx = neighbour_index(pos_m, k)
    valid = idx >= 0
    safe = np.where(valid, idx, 0)
    rows = np.arange(e)[:, None, None]
    obs = np.zeros((e, a, FEATURES_PER_DRONE + SLOT_DIM * k))
    obs[..., :FEATURES_PER_DRONE] = features
    slots = obs[..., FEATURES_PER_DRONE:].reshape(e, a, k, SLOT_DIM)
    slots[..., 0:2] = (pos_m[rows, safe] - pos_m[:, :, None, :]) * valid[..., None]
    slots[..., 2:4] = (vel_m_s[rows, safe] - vel_m_s[:, :, None, :]) * valid[..., None]
    slots[..., 4] = valid
    return obs, idx


def neighbour_joint(obs: np.ndarray, index: np.ndarray) -> np.ndarray:
    """The ``neighbours`` critic vector: every actor observation in agent order, then every neighbour index.

    Shapes:
        obs: (E, A, D); index: (E, A, K). Returns (E, A * (D + K)), fresh.
    """
    e = obs.shape[0]
    return np.concatenate([obs.reshape(e, -1), index.reshape(e, -1).astype(np.float64)], axis=-1)


def joint_neighbour_index(joint: np.ndarray, num_drones: int, neighbours: int) -> np.ndarray:
    """The neighbour indices a ``neighbours`` critic vector ends with (``neighbour_joint``).

    Shapes:
        joint: (E, A * (D + K)). Returns (E, A, K) int (-1: empty slot).
    """
    e = joint.shape[0]
    tail = joint[:, joint.shape[1] - num_drones * neighbours:]
    return np.rint(tail).astype(np.intp).reshape(e, num_drones, neighbours)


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
        obs: (E, A, obs_dim(mode, A)); joint: (E, 4A) (``neighbours``: (E, A(D + K))); last_cmd: (E, A, 2).
        Returns obs (E, A, obs_dim(mode, A, True)) and joint (E, 6A) (``neighbours``: rebuilt), both fresh.
    """
    e, a = last_cmd.shape[0], last_cmd.shape[1]
    if mode == "neighbours":
        k = (joint.shape[1] // a - obs.shape[2])
        idx = joint_neighbour_index(joint, a, k)
        valid = idx >= 0
        nbr = last_cmd[np.arange(e)[:, None, None], np.where(valid, idx, 0)] * valid[..., None]  # (E, A, K, 2)
        out = np.concatenate([obs, last_cmd, nbr.reshape(e, a, COMMAND_DIM * k)], axis=-1)
        return out, neighbour_joint(out, idx)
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
    neighbours: int = 0,
) -> np.ndarray:
    """Every agent's actor observation in the layout ``mode`` (see the module docstring).

    Args:
        features: ``drone_features`` output.
        mode: ``joint``, ``local``, ``relative`` or ``neighbours``.
        pos_m, vel_m_s: needed by ``relative`` and ``neighbours`` only (relative positions are not recoverable from ``dx``
            when targets differ); defaults to None.
        out: optional float64 buffer to write into.
        neighbours: K, for ``neighbours``.

    Shapes:
        features: (E, A, 4); pos_m, vel_m_s: (E, A, 2). Returns (E, A, obs_dim(mode, A)).
    """
    num_envs, num_drones = features.shape[0], features.shape[1]
    dim = obs_dim(mode, num_drones, neighbours=neighbours)
    if mode == "neighbours":
        if pos_m is None or vel_m_s is None:
            raise ValueError("observation mode 'neighbours' needs pos_m and vel_m_s")
        obs, _ = neighbour_obs(features, pos_m, vel_m_s, neighbours)
        if out is None:
            return obs
        out[...] = obs
        return out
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
    neighbours: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Actor observations and the joint (critic) observation straight from world state.

    Equal to ``actor_obs(drone_features(...), mode, ...)`` and ``joint_obs(...)``, built with fewer and
    cheaper array ops (the env's per-step path): each drone's features are written as two complex numbers
    (``dx + i dy``, ``vx + i vy``) instead of four strided floats.

    ``delta`` (complex ``dx + i dy``, e.g. ``RewardResult.delta``) saves recomputing ``pos_m - targets_m``.
    ``neighbours`` is K for the ``neighbours`` mode.

    Shapes:
        pos_m, vel_m_s: (E, A, 2) float64; targets_m: (A, 2) or (E, A, 2); delta: (E, A) complex.
        Returns obs (E, A, obs_dim(mode, A)) and joint (E, joint_obs_dim), both fresh.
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
    if mode == "neighbours":
        nobs, idx = neighbour_obs(feats, pos_m, vel_m_s, neighbours)
        return nobs, neighbour_joint(nobs, idx)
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
    obs, joint = observe(pos_m, vel_m_s, targets, mission.observation, neighbours=mission.observation_neighbours)
    if mission.observation_last_command:
        cmd = np.zeros(pos_m.shape) if last_cmd is None else np.asarray(last_cmd, dtype=np.float64)
        obs, joint = with_last_command(obs, joint, cmd, mission.observation)
    return obs, joint
