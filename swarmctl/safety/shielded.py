"""A ``World`` wrapper that flies every command through the flight's speed clamp and shields.

``swarmctl fly`` and the live world send only what ``swarmctl.safety.rules.evaluate`` allows: each command
clamped to ``max_speed_m_s``, its outward part removed near the fence, pairs predicted too close slowed or
stopped, and (``safety.deadlock_breaker``) a drone the separation shield keeps holding turned round its blocker
(or told to wait), which those shields then judge. ``ShieldedWorld`` applies the same rules, in the same order and
with the same code, to any world, the vectorized surrogate included, so a surrogate evaluation sees the limits a
flight imposes, and counts shield interventions the way a live evaluation does.

A **shield intervention** is one control period of one env in which the geofence or the separation shield
changed a command, or the deadlock breaker acted (a speed clamp alone is not one: it is the action's scale, not a
safety event). The live world counts the same thing (``LiveWorld.shield_interventions``).

The shields run as array code over every env and every pair at once (``geofence_shield_batch``,
``separation_shield_batch``; tests/safety/test_vectorized.py checks them against the per-env, per-pair loops they
replaced). A pre-check skips every env whose drones are all far from each other and from the fence, which is
nearly every step of a small formation's flight, so the cost is paid only where a shield could act.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from swarmctl.envs.world import ResumableWorld, World, as_resumable
from swarmctl.safety.rules import (
    SafetyParams,
    avoidance_batch,
    clamp_speed,
    deadlock_breaker_batch,
    geofence_shield_batch,
    held_by_separation,
    next_held_steps,
    separation_shield_batch,
    shield_horizon_s,
)
from swarmctl.sim.rewards import pairwise_distances

SHIELD_MONITORS = ("geofence", "separation", "fall zone", "deadlock breaker")
"""The monitors whose trips count as shield interventions."""


def counts_as_intervention(monitors: list[str] | tuple[str, ...]) -> bool:
    """Whether a control period whose trips came from ``monitors`` is a shield intervention."""
    return any(m in SHIELD_MONITORS for m in monitors)


class ShieldedWorld:
    """``world`` with every command passed through the flight's clamp and shields. Implements ``World``.

    Attributes:
        interventions: shield interventions per env since the env's last reset, (E,) int.
        total_interventions: over the whole life of the world.
        separation_now, geofence_now: the drones whose command the separation (geofence) shield changed in the
            last ``step``, (E, A) bool (what ``swarmctl.safety.deadlock.StallTracker`` follows); separation_now
            also holds the drones the deadlock breaker acted on (a breaker that circles without progress
            is still a deadlock).
        breaker_now: the drones the deadlock breaker acted on in the last ``step``, (E, A) bool.
        held_steps: per drone, control periods in a row the separation shield or the breaker changed its command,
            (E, A) int (``swarmctl.safety.rules.next_held_steps``: what the breaker acts on).
        resumable: whether ``state_dict`` can save this world (the wrapped world is a ``ResumableWorld``);
            ``FormationEnv`` reads it, so a shielded training run resumes exactly (``training.shielded``).

    Shapes:
        pos_m, vel_m_s: (E, A, 2); reset(mask (E,), starts_m (E, A, 2)); step(cmd_m_s (E, A, 2)).
    """

    def __init__(self, world: World, params: SafetyParams) -> None:
        self.world = world
        self.params = params
        self.resumable = as_resumable(world) is not None
        self.horizon_s = shield_horizon_s(params)
        e, a = world.num_envs, world.num_drones
        self.interventions = np.zeros(e, dtype=np.int64)
        self.total_interventions = 0
        self.separation_now = np.zeros((e, a), dtype=bool)
        self.geofence_now = np.zeros((e, a), dtype=bool)
        self.breaker_now = np.zeros((e, a), dtype=bool)
        self.held_steps = np.zeros((e, a), dtype=np.int64)
        self._last_cmd = np.zeros((e, a, 2))
        self._cmd = np.zeros((e, a, 2))
        # Drones closer than this (or this close to the fence) may be shielded within one period: min
        # separation, the braking margin at the largest closing speed (two drones head-on at the speed cap,
        # plus 25 % for a measured velocity above the cap), and the ground both cover in the horizon. Envs with
        # no pair and no drone that close skip the Python shields (a test checks they would not have acted).
        v = 2.5 * params.max_speed_m_s
        brake = v * (params.command_latency_s + params.time_constant_s) + v**2 / (2.0 * params.max_accel_m_s2)
        self._pair_radius_m = params.min_separation_m + brake + v * self.horizon_s
        vf = 1.25 * params.max_speed_m_s  # a drone's outward speed: the clamped command, or a measured velocity
        fence_reach = (vf * self.horizon_s + vf * (params.command_latency_s + params.time_constant_s)
                       + vf**2 / (2.0 * params.max_accel_m_s2))
        self._fence_lo = np.asarray(params.fence_min_m) + params.fence_margin_m + fence_reach
        self._fence_hi = np.asarray(params.fence_max_m) - params.fence_margin_m - fence_reach

    @property
    def last_command_m_s(self) -> np.ndarray:
        """The commands last sent to the world, after the clamp and shields (zeros after a reset), (E, A, 2)."""
        return self._last_cmd.copy()

    @property
    def num_envs(self) -> int:
        return self.world.num_envs

    @property
    def num_drones(self) -> int:
        return self.world.num_drones

    @property
    def pos_m(self) -> np.ndarray:
        return self.world.pos_m

    @property
    def vel_m_s(self) -> np.ndarray:
        return self.world.vel_m_s

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:
        self.world.reset(mask, starts_m)
        self.interventions[mask] = 0
        self.held_steps[mask] = 0
        self._last_cmd[mask] = 0.0

    def state_dict(self) -> dict[str, Any]:
        """The wrapped world's state and the shields' own (the commands in flight, the counts); copies.
        TypeError if the wrapped world cannot be saved (``resumable`` False)."""
        if not self.resumable:
            raise TypeError(f"a ShieldedWorld over a {type(self.world).__name__} cannot be saved")
        return {
            "world": cast(ResumableWorld, self.world).state_dict(),
            "interventions": self.interventions.copy(),
            "total_interventions": self.total_interventions,
            "separation_now": self.separation_now.copy(),
            "geofence_now": self.geofence_now.copy(),
            "breaker_now": self.breaker_now.copy(),
            "held_steps": self.held_steps.copy(),
            "last_cmd": self._last_cmd.copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` into a ShieldedWorld of the same shape and params."""
        if not self.resumable:
            raise TypeError(f"a ShieldedWorld over a {type(self.world).__name__} cannot be restored")
        cast(ResumableWorld, self.world).load_state_dict(state["world"])
        self.interventions[...] = np.asarray(state["interventions"])
        self.total_interventions = int(state["total_interventions"])
        self.separation_now[...] = np.asarray(state["separation_now"])
        self.geofence_now[...] = np.asarray(state["geofence_now"])
        self.breaker_now[...] = np.asarray(state["breaker_now"])
        self.held_steps[...] = np.asarray(state["held_steps"])
        self._last_cmd[...] = np.asarray(state["last_cmd"])

    def _near(self, pos: np.ndarray) -> np.ndarray:
        """Envs where a shield could act this period, (E,) bool."""
        near_fence = ((pos < self._fence_lo) | (pos > self._fence_hi)).any(axis=(1, 2))
        if pos.shape[1] < 2:
            return np.asarray(near_fence)
        return np.asarray(near_fence | (pairwise_distances(pos).min(axis=(1, 2)) < self._pair_radius_m))

    def _shield(self, cmd_m_s: np.ndarray, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                     np.ndarray, np.ndarray, np.ndarray]:
        """The monitor's commands for ``cmd_m_s`` in this state, written into ``cmd`` (E, A, 2); changes no state.

        Returns the near envs' indices (N,), which of them a shield acted in (N,) bool, and for those envs the
        drones whose command the geofence changed, the drones the separation shield changed or the breaker
        acted on, the breaker's drones and the drones held (each (N, A) bool).
        """
        p = self.params
        pos, vel = self.world.pos_m, self.world.vel_m_s
        e, a = pos.shape[0], pos.shape[1]
        flat = np.asarray(cmd_m_s, dtype=np.float64).reshape(e * a, 2)
        cmd[...] = clamp_speed(flat, p.max_speed_m_s).reshape(e, a, 2)
        if p.avoidance != "off":  # a proposal (safety.avoidance), judged by the breaker and shields below
            cmd[...] = avoidance_batch(pos, vel, cmd, p)
        near = np.flatnonzero(self._near(pos))
        none = np.zeros((near.size, a), dtype=bool)
        if not near.size:
            return near, np.zeros(0, dtype=bool), none, none, none, none
        # The breaker proposes (only where a stalled drone is: a stall needs a shield, so a near env); the
        # geofence and separation shields judge its commands as any other.
        brk = deadlock_breaker_batch(pos[near], vel[near], cmd[near], self.held_steps[near], p, self.horizon_s,
                                     self._last_cmd[near])
        asked = brk.cmd_m_s
        c0, outward = geofence_shield_batch(pos[near], asked, p, self.horizon_s, vel[near])
        sep = separation_shield_batch(pos[near], vel[near], c0, p, self.horizon_s, self._last_cmd[near])
        sep_changed = sep.drones() & (np.abs(sep.cmd_m_s - c0) > 1e-9).any(axis=-1)
        hit = outward.any(axis=-1) | sep.acted.any(axis=-1) | brk.acted.any(axis=-1)
        # The drones a shield named whose command it really changed (a pair's other drone may be at rest).
        geo = outward & (np.abs(c0 - asked) > 1e-9).any(axis=-1)
        held = held_by_separation(sep.drones(), c0, sep.cmd_m_s) | brk.acted
        cmd[near] = clamp_speed(sep.cmd_m_s, p.max_speed_m_s)
        sep_or_brk = np.asarray(sep_changed | brk.acted)
        return near, np.asarray(hit), np.asarray(geo), sep_or_brk, brk.acted, np.asarray(held)

    def preview(self, cmd_m_s: np.ndarray) -> np.ndarray:
        """What ``step(cmd_m_s)`` would send to the world now, without stepping or counting anything.

        ``training.bc_shield_target`` ``policy`` and ``closing`` ask it for the actors' own noise-free commands as
        each training step is collected (``swarmctl.learn.trainer``).

        Shapes:
            cmd_m_s: (E, A, 2). Returns (E, A, 2), metres per second.
        """
        out = np.zeros_like(self._cmd)
        self._shield(cmd_m_s, out)
        return out

    def step(self, cmd_m_s: np.ndarray) -> None:
        """Clamp every command, shield the envs that need it, count interventions, step the world."""
        cmd = self._cmd
        near, hit, geo, sep, brk, held_near = self._shield(cmd_m_s, cmd)
        self.separation_now[...] = False
        self.geofence_now[...] = False
        self.breaker_now[...] = False
        held = np.zeros_like(self.separation_now)
        if near.size:
            self.interventions[near[hit]] += 1
            self.total_interventions += int(hit.sum())
            self.geofence_now[near[hit]] = geo[hit]
            self.separation_now[near[hit]] = sep[hit]
            self.breaker_now[near] = brk
            held[near] = held_near
        self.held_steps[...] = next_held_steps(self.held_steps, held)
        self._last_cmd[...] = cmd
        self.world.step(cmd)
