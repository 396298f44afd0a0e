"""Formation sequences: which formation E swarms are flying, and each drone's current target.

This is the one place a flight's "current targets" live. ``swarmctl sim``, the evaluation rollout (surrogate and
live, ``swarmctl.learn.evaluate.rollout``) and the flight runtime (``swarmctl.fly.runtime.Flight``) each keep one
``FormationSequence`` and ask it every control period; none of them sequences formations on its own.

The rule (docs/flying.md, "Formation sequences"): a phase's formation is *reached* by the mission's success rule
(every drone within ``threshold_m`` of its target for ``hold_steps`` control periods in a row, counted by
``swarmctl.mission.streak.SuccessStreak``, the counter training's ``FormationEnv`` uses too). Once reached, the
drones hold for the phase's ``hold_s``; then the next phase starts and its slots are assigned from where the
drones are at that moment (Hungarian, ``assign_slots``) unless the phase says ``assignment: fixed``. The last
phase never advances: once it is reached the sequence is ``complete`` and the flight ends as a single formation's
does. A mission with one ``formation:`` is a sequence of one phase.

After a lost drone (``safety.on_drone_lost: reform``) ``reform`` drops it: the others get the current formation
for the drones left, clear of its fall zone (``formations.clear_slots``), and so does every later phase.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmctl.mission.formations import (
    FormationShape,
    assign_slots,
    clear_slots,
    resolve_targets,
    shape_slots,
)
from swarmctl.mission.streak import SuccessStreak

if TYPE_CHECKING:
    from swarmctl.mission.models import Mission


@dataclass(frozen=True)
class SequenceStep:
    """What one ``FormationSequence.update`` changed, per env.

    Shapes:
        reached, advanced: (E,) bool.
    """

    reached: np.ndarray
    """Envs whose current formation was reached at this update (before any advance it caused)."""
    advanced: np.ndarray
    """Envs that moved on to their next formation at this update (their ``targets_m`` changed)."""


class FormationSequence:
    """The formation phase and the targets of E swarms of A drones.

    Args:
        phases: the formations in flying order (``Mission.phases``).
        hold_s: each phase's hold once reached, seconds (``Mission.phase_hold_s``).
        first_targets_m: phase 0's targets (``Mission.targets_m``: assigned from the mission's starts).
        threshold_m: the success radius.
        hold_steps: control periods in a row inside ``threshold_m`` for a formation to count as reached.
        num_envs: E.

    Shapes:
        first_targets_m: (A, 2) or (E, A, 2). ``targets_m``: (E, A, 2); ``phase``: (E,) int.
    """

    def __init__(self, phases: Sequence[FormationShape], hold_s: Sequence[float], first_targets_m: np.ndarray, *,
                 threshold_m: float, hold_steps: int, num_envs: int = 1) -> None:
        if len(phases) != len(hold_s) or not phases:
            raise ValueError(f"need one hold time per phase, got {len(phases)} phases and {len(hold_s)} holds")
        first = np.asarray(first_targets_m, dtype=np.float64)
        self.num_envs = int(num_envs)
        self.num_drones = int(first.shape[-2])
        self.phases = tuple(phases)
        self.hold_s = np.asarray(hold_s, dtype=np.float64)
        self.threshold_m = float(threshold_m)
        self.hold_steps = max(1, int(hold_steps))
        self._first = np.broadcast_to(first, (self.num_envs, self.num_drones, 2)).copy()
        self.targets_m = self._first.copy()
        self.phase = np.zeros(self.num_envs, dtype=np.int64)
        self._streak = SuccessStreak(self.num_envs, self.hold_steps)
        self.reached_at_s = np.full(self.num_envs, np.nan)
        self.active = np.ones((self.num_envs, self.num_drones), dtype=bool)
        """Drones still in the formation (``reform`` drops a lost one), (E, A) bool."""
        self.keep_out_m: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        """Per env, the fall zones' centres every later target keeps clear of (``reform``)."""
        self.keep_out_radius_m = 0.0

    @classmethod
    def for_mission(cls, mission: Mission, num_envs: int = 1, threshold_m: float | None = None,
                    starts_m: np.ndarray | None = None) -> FormationSequence:
        """The mission's formations (one or a sequence) with its success rule.

        Args:
            starts_m: each env's own starts, to assign the first formation from (its ``assignment``: Hungarian
                for ``optimal``, slot i for ``fixed``); None: the mission's ``targets_m``, assigned from its starts.

        Shapes:
            starts_m: (E, A, 2).
        """
        if starts_m is None:
            first = np.asarray(mission.targets_m, dtype=np.float64)
        else:
            first = np.stack([resolve_targets(mission.phases[0], np.asarray(s, dtype=np.float64))
                              for s in np.asarray(starts_m, dtype=np.float64)])
        return cls(mission.phases, mission.phase_hold_s, first,
                   threshold_m=float(mission.final_threshold_m if threshold_m is None else threshold_m),
                   hold_steps=mission.formation_hold_steps, num_envs=num_envs)

    @property
    def num_phases(self) -> int:
        """Number of formations in the sequence."""
        return len(self.phases)

    @property
    def last_phase(self) -> int:
        """Index of the last formation."""
        return len(self.phases) - 1

    @property
    def streak(self) -> np.ndarray:
        """Control periods in a row each env's current formation has been inside (0 once reached), (E,) int."""
        return self._streak.count

    @property
    def reached(self) -> np.ndarray:
        """Envs whose current formation has been reached (and which are holding it), (E,) bool."""
        return ~np.isnan(self.reached_at_s)

    @property
    def complete(self) -> np.ndarray:
        """Envs that reached their last formation, (E,) bool."""
        return self.reached & (self.phase == self.last_phase)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start the sequence over (phase 0, its first targets) in the envs of ``mask`` (default: all)."""
        m = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.phase[m] = 0
        self._streak.reset(m)
        self.reached_at_s[m] = np.nan
        self.targets_m[m] = self._first[m]
        self.active[m] = True
        for e in np.flatnonzero(m):
            self.keep_out_m[e] = []

    def slots_for(self, phase: int, pos_m: np.ndarray, env: int = 0) -> np.ndarray | None:
        """Phase ``phase``'s targets for drones at ``pos_m``: its slots, assigned optimally from ``pos_m`` unless
        the phase's assignment is ``fixed``. After a ``reform`` the drones left get slots clear of the fall zones
        (``clear_slots``), and a dropped drone keeps its target (its fall zone's centre); None when the phase
        has no room for them.

        Shapes:
            pos_m: (A, 2). Returns (A, 2) or None.
        """
        spec = self.phases[phase]
        act = self.active[env]
        if not act.all():
            out = self.targets_m[env].copy()
            slots = clear_slots(spec, self.num_drones, np.asarray(pos_m)[act], np.asarray(self.keep_out_m[env]),
                                self.keep_out_radius_m)
            if slots is None:
                return None
            out[act] = slots
            return out
        slots = shape_slots(spec, self.num_drones)
        if spec.assignment == "fixed":
            return slots.copy()
        return assign_slots(np.nan_to_num(np.asarray(pos_m, dtype=np.float64)), slots)

    def update(self, pos_m: np.ndarray, now_s: float, counts: np.ndarray | None = None) -> SequenceStep:
        """One control period: count the success streak, mark formations reached, and move the envs whose hold is
        over to their next formation (new targets from ``pos_m``).

        Args:
            pos_m: where the drones are now (a NaN position is never inside).
            now_s: the time now, seconds (vehicle time; any clock that ``hold_s`` is measured in).
            counts: envs whose step may count toward the streak (default: all); e.g. ``fly`` counts only steps
                the safety monitor let fly.

        Shapes:
            pos_m: (E, A, 2); counts: (E,) bool.
        """
        pos = np.asarray(pos_m, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            near = np.linalg.norm(pos - self.targets_m, axis=-1) < self.threshold_m
        inside = (near | ~self.active).all(axis=-1)  # a dropped drone (``reform``) no longer counts
        if counts is not None:
            inside &= np.asarray(counts, dtype=bool)
        fresh = ~self.reached
        reached = self._streak.update(inside & fresh)  # a reached formation counts no further
        self.reached_at_s[reached] = now_s
        with np.errstate(invalid="ignore"):
            held = now_s - self.reached_at_s >= self.hold_s[self.phase] - 1e-9
        advanced = self.reached & held & (self.phase < self.last_phase)
        for e in np.flatnonzero(advanced):  # a loop over the envs that change formation now, never over drones
            nxt = self.slots_for(int(self.phase[e]) + 1, pos[e], int(e))
            if nxt is None:  # no room for the drones left beside the fall zones: stay (the flight decides)
                advanced[e] = False
                continue
            self.phase[e] += 1
            self.targets_m[e] = nxt
        self.reached_at_s[advanced] = np.nan
        self._streak.reset(advanced)
        return SequenceStep(reached=reached, advanced=advanced)

    def reform(self, env: int, lost: int, pos_m: np.ndarray, fall_center_m: np.ndarray, fall_zone_m: float) -> bool:
        """Drop drone ``lost`` from env ``env``'s formation and give the others the current formation's slots for
        the drones left, clear of its fall zone (``fall_center_m``, radius ``fall_zone_m``) and of earlier ones;
        the formation counts from scratch. False (nothing changed) when there is no such room.

        Shapes:
            pos_m: (A, 2); fall_center_m: (2,).
        """
        before = (self.active[env].copy(), list(self.keep_out_m[env]), self.keep_out_radius_m)
        self.active[env, lost] = False
        self.keep_out_m[env].append(np.asarray(fall_center_m, dtype=np.float64).copy())
        self.keep_out_radius_m = max(self.keep_out_radius_m, float(fall_zone_m))
        tg = self.slots_for(int(self.phase[env]), pos_m, env)
        if tg is None or not self.active[env].any():
            self.active[env], self.keep_out_m[env], self.keep_out_radius_m = before
            return False
        tg[lost] = fall_center_m  # the dropped drone's row: where it was lost (never counted again)
        self.targets_m[env] = tg
        self.reached_at_s[env] = np.nan
        self._streak.reset(np.arange(self.num_envs) == env)
        return True
