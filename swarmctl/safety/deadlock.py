"""Deadlocks: the shields holding drones still while the formation gets no closer.

One shield intervention (``swarmctl.safety.shielded``: a control period in which the geofence or the separation
shield changed a command) is a safety event, and a normal one. A long run of them with no progress is a
**deadlock**: the policy keeps steering two drones at each other (or a drone at the fence), the shield keeps them
apart, and the swarm stands still until the time runs out. More time does not help; a policy that steers around
the other drone does (greedy's swirl, or a retrained policy).

The rule, per env and control period, while the formation is not yet reached: a *stall* is a run of consecutive
shielded control periods. It starts again whenever the formation error (the RMS distance to the targets) has
fallen more than ``DEADLOCK_PROGRESS_M`` below its value where the run (last) started, so drones the shield only
slows while they still close in never stall for long. A stall of at least ``DEADLOCK_S`` seconds is a deadlock.

``swarmctl eval`` (a no-go reason, ``swarmctl.learn.evaluate``) and ``swarmctl fly`` (the hint when a flight
ends unformed, ``swarmctl.fly.runtime``) use this one tracker, so the two name the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from swarmctl.safety.rules import Action, clamp_speed

if TYPE_CHECKING:
    from swarmctl.safety.rules import Verdict

DEADLOCK_S = 10.0
"""A stall at least this long (seconds of vehicle time: control periods x the control period) is a deadlock."""
DEADLOCK_PROGRESS_M = 0.1
"""The formation error must fall by more than this (metres) during a stall for it to count as progress."""


def shielded_drones(verdict: Verdict, proposed_m_s: np.ndarray, max_speed_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Which drones the separation (or the deadlock breaker) and the geofence shield acted on in one monitor
    verdict: those a trip of
    theirs names whose command it really changed (the proposal, clamped, against what was sent; a pair's
    other drone may be at rest). Nothing for a verdict that holds or lands.

    Shapes:
        proposed_m_s: (A, 2). Returns (separation (A,) bool, geofence (A,) bool).
    """
    a = np.asarray(proposed_m_s).shape[0]
    sep = np.zeros(a, dtype=bool)
    fence = np.zeros(a, dtype=bool)
    if verdict.action != Action.FLY:
        return sep, fence
    for trip in verdict.trips:
        # A fall zone is a fixed obstacle: separation's kind. A breaker's action counts as a hold too, as in
        # ShieldedWorld: a breaker that circles with no progress is still a deadlock.
        if trip.monitor in ("separation", "fall zone", "deadlock breaker"):
            sep[list(trip.drone_ids)] = True
        elif trip.monitor == "geofence":
            fence[list(trip.drone_ids)] = True
    changed = (np.abs(verdict.cmd_m_s - clamp_speed(np.asarray(proposed_m_s, dtype=np.float64), max_speed_m_s))
               > 1e-9).any(axis=-1)
    return sep & changed, fence & changed


@runtime_checkable
class ReportsShields(Protocol):
    """A world that says which drones its shields acted on in its last step (``ShieldedWorld``, the live world).

    Shapes:
        separation_now, geofence_now: (E, A) bool.
    """

    separation_now: np.ndarray
    geofence_now: np.ndarray


@dataclass(frozen=True)
class Stalls:
    """The longest stall of each of N episodes (or flights), and who the shields held in it.

    Shapes:
        steps: (N,) control periods; separation, geofence: (N, A) bool, the drones whose commands the separation
        (or geofence) shield changed during that stall.
    """

    steps: np.ndarray
    separation: np.ndarray
    geofence: np.ndarray

    def seconds(self, control_period_s: float) -> np.ndarray:
        """Each stall's length in seconds, (N,)."""
        return np.asarray(self.steps, dtype=np.float64) * control_period_s

    def deadlocked(self, control_period_s: float) -> np.ndarray:
        """Which stalls are deadlocks (at least ``DEADLOCK_S``), (N,) bool."""
        return self.seconds(control_period_s) >= DEADLOCK_S - 1e-9

    def describe(self, k: int, control_period_s: float) -> str:
        """Plain words for stall ``k``, e.g. ``the separation shield held uav_1 and uav_2 for 50.1 s``."""
        parts = []
        for name, mask in (("separation", self.separation[k]), ("geofence", self.geofence[k])):
            ids = [f"uav_{i}" for i in np.flatnonzero(mask)]
            if ids:
                who = ids[0] if len(ids) == 1 else ", ".join(ids[:-1]) + " and " + ids[-1]
                parts.append(f"the {name} shield held {who}")
        what = " and ".join(parts) if parts else "the shields held the drones"
        return f"{what} for {float(self.seconds(control_period_s)[k]):.1f} s with no progress"

    @staticmethod
    def concat(parts: list[Stalls]) -> Stalls:
        """Episodes of several batches, in order."""
        return Stalls(np.concatenate([p.steps for p in parts]), np.concatenate([p.separation for p in parts]),
                      np.concatenate([p.geofence for p in parts]))


class StallTracker:
    """Follows the stalls of E envs step by step (the rule in the module docstring) and keeps the longest.

    Shapes:
        update(separation (E, A) bool, geofence (E, A) bool, error_m (E,), active (E,) bool).
    """

    def __init__(self, num_envs: int, num_drones: int, progress_m: float = DEADLOCK_PROGRESS_M) -> None:
        e, a = num_envs, num_drones
        self.progress_m = progress_m
        self.run_steps = np.zeros(e, dtype=np.int64)
        self._ref_m = np.zeros(e)
        self._run_sep = np.zeros((e, a), dtype=bool)
        self._run_fence = np.zeros((e, a), dtype=bool)
        self._longest = np.zeros(e, dtype=np.int64)
        self._longest_sep = np.zeros((e, a), dtype=bool)
        self._longest_fence = np.zeros((e, a), dtype=bool)

    def update(self, separation: np.ndarray, geofence: np.ndarray, error_m: np.ndarray, active: np.ndarray) -> None:
        """One control period: which drones each shield acted on, the formation error after it, and which envs
        count (not yet formed). An env that was not shielded, or does not count, ends its stall."""
        sep = np.asarray(separation, dtype=bool)
        fence = np.asarray(geofence, dtype=bool)
        err = np.asarray(error_m, dtype=np.float64)
        shielded = (sep | fence).any(axis=-1) & np.asarray(active, dtype=bool)
        restart = shielded & ((self.run_steps == 0) | (err < self._ref_m - self.progress_m))
        self.run_steps = np.where(shielded, np.where(restart, 1, self.run_steps + 1), 0)
        self._ref_m = np.where(restart, err, self._ref_m)
        self._run_sep = np.where(restart[:, None], sep, self._run_sep | sep) & shielded[:, None]
        self._run_fence = np.where(restart[:, None], fence, self._run_fence | fence) & shielded[:, None]
        longer = self.run_steps > self._longest
        self._longest = np.where(longer, self.run_steps, self._longest)
        self._longest_sep[longer] = self._run_sep[longer]
        self._longest_fence[longer] = self._run_fence[longer]

    def longest(self) -> Stalls:
        """The longest stall of each env so far (copies)."""
        return Stalls(self._longest.copy(), self._longest_sep.copy(), self._longest_fence.copy())
