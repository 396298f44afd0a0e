"""The flight safety monitor: pure functions from (state, telemetry, commands, now_s) to a ``Verdict``.

Nothing here sleeps, reads a clock or touches a vehicle: time is the ``now_s`` argument and the monitor's
memory is an immutable ``MonitorState`` passed in and returned, so every rule is deterministic and
property-tested (tests/fly/test_safety.py). The runtime (``swarmctl.fly.runtime``) calls ``evaluate`` once per
control period *after* the policy proposed its commands, and sends only what the verdict allows. The watchdog
(``swarmctl.safety.watchdog.Watchdog``, deciding with ``watchdog_stalled`` here) runs outside the control loop, in
a thread, because MAVSDK re-sends the last setpoint at 20 Hz:
a hung controller would otherwise keep a copter flying its last velocity and GUID_TIMEOUT would never fire.

The monitors, in the order ``evaluate`` applies them (docs/safety.md has the table):

0. a policy fault (the policy raised, or proposed non-finite or misshaped actions; the runtime reports it)
   -> all land, and the flight ends: a broken policy's commands are never sent;
1. operator commands (hold / resume / land / rtl / abort);
2. lost link and stale telemetry -> all hold, then land after ``hold_grace_s``; with ``on_drone_lost: reform``
   and one drone lost, after ``hold_grace_s`` that drone is dropped (``Verdict.dropped``: the runtime lands it
   and re-forms the others) and from then on its fall zone is a fixed obstacle (``fall_zone_shield``);
3. geofence breach (a drone outside the fence) -> all land;
4. speed clamp: every command is clipped to ``max_speed_m_s``;
4a. avoidance (``safety.avoidance``, off by default): ``orca`` replaces each command by the velocity ORCA picks
   closest to it from every drone's position and velocity; a proposal, like the breaker (``avoidance_batch``);
4b. deadlock breaker (``safety.deadlock_breaker``, off by default): a drone the separation shield has held for
   ``breaker_stall_s`` is turned right (or the way it and its blocker lean) round the drone blocking it, or made
   to wait; only a proposal: the shields below judge it like any command (``deadlock_breaker_batch``);
5. geofence shield: a command that would leave the fence within one control period loses its outward part;
6. separation shield: a pair predicted to come within ``min_separation_m`` (plus a braking margin) during the
   next control period is slowed, or stopped;
7. a final check: a pair still predicted too close after the shield is stopped (both commands zero).

Actions are ordered FLY < HOLD < LAND/RTL; LAND and RTL latch (a flight never resumes after them).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from swarmctl.sim.dynamics import clip_norm
from swarmctl.sim.orca import RADIUS_FACTOR, OrcaParams, orca_filter, turn_clockwise

if TYPE_CHECKING:
    from swarmctl.mission import Mission


class Action(enum.IntEnum):
    """What the swarm does this control period; a larger value is more severe."""

    FLY = 0
    """Send the (shielded) commands."""
    HOLD = 1
    """Stay in GUIDED with zero velocity."""
    LAND = 2
    """Land every drone where it is."""
    RTL = 3
    """Return every drone to launch."""


OPERATOR_KINDS = ("hold", "resume", "land", "rtl", "abort")


@dataclass(frozen=True, slots=True)
class Trip:
    """One monitor firing: which monitor, why, and which drones (0-based ids)."""

    monitor: str
    """``policy``, ``operator``, ``link``, ``telemetry``, ``geofence``, ``speed``, ``separation``, ``fall zone``,
    ``deadlock breaker``, ``watchdog``."""
    reason: str
    """Plain words with the numbers, e.g. ``uav_1 telemetry 1.42 s old > 1.00 s``."""
    drone_ids: tuple[int, ...] = ()
    action: Action = Action.FLY
    """The action this trip asks for (FLY for a shield that only changed a command)."""

    def to_json(self) -> dict:
        return {"monitor": self.monitor, "reason": self.reason, "drones": list(self.drone_ids), "action": self.action.name}


@dataclass(frozen=True)
class Verdict:
    """The monitor's decision for one control period."""

    action: Action
    cmd_m_s: np.ndarray
    """Commanded horizontal velocity per drone in the mission frame, (A, 2); zeros unless ``action`` is FLY."""
    trips: tuple[Trip, ...] = ()
    aborted: bool = False
    """The flight is ending because of a monitor or an operator abort (the CLI exits 4)."""
    dropped: tuple[int, ...] = ()
    """Drones dropped from the formation this period (``on_drone_lost: reform``): land them, re-form the rest."""

    @property
    def reasons(self) -> list[str]:
        return [f"{t.monitor}: {t.reason}" for t in self.trips]

    @property
    def ends_flight(self) -> bool:
        return self.action >= Action.LAND

    def to_json(self) -> dict:
        return {"action": self.action.name, "aborted": self.aborted, "trips": [t.to_json() for t in self.trips]}


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Plain numbers the monitor needs (built from the mission by ``from_mission``)."""

    max_speed_m_s: float
    min_separation_m: float
    control_period_s: float
    fence_min_m: tuple[float, float]
    """Geofence south-west corner (x_min, y_min), mission frame metres."""
    fence_max_m: tuple[float, float]
    """Geofence north-east corner (x_max, y_max)."""
    telemetry_timeout_s: float
    hold_grace_s: float
    max_accel_m_s2: float = 3.0
    """Used for the braking margin of the separation shield."""
    time_constant_s: float = 0.35
    """The velocity loop's lag (the mission's ``dynamics``), also part of the braking margin."""
    fence_margin_m: float = 0.5
    """The fence shield keeps predicted positions this far inside the fence."""
    command_latency_s: float = 0.3
    """Vehicle seconds a new setpoint may take to reach a copter, during which it still flies the last one
    (MAVLink over a radio or serial link; at SITL speedup a few wall milliseconds become tenths of a second)."""
    on_drone_lost: str = "land"
    """``land`` (all land after ``hold_grace_s``) or ``reform`` (one lost drone is dropped, the rest fly on)."""
    fall_zone_m: float = 2.0
    """Radius of a dropped drone's fall zone, kept clear by ``fall_zone_shield``, metres."""
    deadlock_breaker: str = "off"
    """``off`` or ``right_hand``: a drone the separation shield has held for ``breaker_stall_s`` turns round the
    neighbour blocking it, to the right unless the pair leans left (``deadlock_breaker_batch``)."""
    breaker_stall_s: float = 2.0
    """How long the separation shield must hold a drone, without a break, before the breaker acts, seconds."""
    breaker_speed_m_s: float = 1.0
    """The least speed of a command the breaker turns, m/s."""
    avoidance: str = "off"
    """``off`` or ``orca``: each command becomes the ORCA velocity closest to it (``avoidance_batch``)."""

    @classmethod
    def from_mission(cls, mission: Mission) -> SafetyParams:
        s = mission.safety
        g = mission.geofence
        return cls(
            max_speed_m_s=min(s.max_speed_m_s, mission.dynamics.max_speed_m_s),
            min_separation_m=s.min_separation_m,
            control_period_s=mission.control_period_s,
            fence_min_m=(g.x_min_m, g.y_min_m),
            fence_max_m=(g.x_max_m, g.y_max_m),
            telemetry_timeout_s=s.telemetry_timeout_s,
            hold_grace_s=s.hold_grace_s,
            max_accel_m_s2=mission.dynamics.max_accel_m_s2,
            time_constant_s=mission.dynamics.time_constant_s,
            on_drone_lost=s.on_drone_lost,
            fall_zone_m=s.fall_zone_m,
            deadlock_breaker=s.deadlock_breaker,
            breaker_stall_s=s.breaker_stall_s,
            breaker_speed_m_s=s.breaker_speed_m_s,
            avoidance=s.avoidance,
        )


@dataclass(frozen=True)
class MonitorState:
    """What the monitor remembers between control periods (immutable; ``evaluate`` returns the next one)."""

    hold_since_s: float | None = None
    """When the current link/telemetry hold began (None: not holding for that)."""
    operator_hold: bool = False
    latched: Action | None = None
    """LAND or RTL once decided: it never goes back."""
    latched_aborted: bool = False
    latched_trips: tuple[Trip, ...] = field(default_factory=tuple)
    last_cmd_m_s: np.ndarray | None = None
    """The commands sent last period (zeros while holding): the vehicles still track them."""
    dropped: tuple[int, ...] = ()
    """Drones dropped from the formation (``on_drone_lost: reform``): no longer monitored or commanded."""
    fall_zones_m: tuple[tuple[float, float], ...] = ()
    """Each dropped drone's last known position [x, y], the centre of its fall zone (same order as ``dropped``)."""
    held_steps: np.ndarray | None = None
    """Per drone, how many control periods in a row the separation shield (or the deadlock breaker) has changed
    its command, (A,) int (``next_held_steps``); None after a hold."""


@dataclass(frozen=True)
class SwarmSnapshot:
    """What the monitor sees of the swarm at ``now_s`` (mission frame).

    Shapes:
        pos_m, vel_m_s: (A, 2); stamp_s: (A,) time each drone's telemetry was received; connected: (A,) bool.
    """

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    stamp_s: np.ndarray
    connected: np.ndarray


# ----------------------------------------------------------------------------------------------- shields


def clamp_speed(cmd_m_s: np.ndarray, max_speed_m_s: float) -> np.ndarray:
    """Clip every horizontal command to ``max_speed_m_s`` (direction kept; NaN/inf commands become zero).

    Shapes:
        cmd_m_s: (A, 2). Returns (A, 2).
    """
    cmd = np.where(np.isfinite(cmd_m_s), cmd_m_s, 0.0).astype(np.float64)
    cmd[~np.isfinite(cmd_m_s).all(axis=-1)] = 0.0
    return clip_norm(cmd, max_speed_m_s)


def _dot2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``u . v`` over the last axis of length 2. Shapes: u, v: (..., 2). Returns (...)."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


def segment_min_distance(r0: np.ndarray, w: np.ndarray, horizon_s: float) -> np.ndarray:
    """Smallest ``|r0 + w t|`` over ``t`` in [0, horizon_s] (closest approach of a pair moving at constant
    relative velocity ``w`` from relative position ``r0``).

    Shapes:
        r0, w: (..., 2). Returns (...).
    """
    ww = _dot2(w, w)
    t = np.where(ww > 1e-18, -_dot2(r0, w) / np.maximum(ww, 1e-18), 0.0)
    t = np.clip(t, 0.0, horizon_s)
    closest = r0 + w * t[..., None]
    return np.sqrt(_dot2(closest, closest))


@lru_cache(maxsize=64)
def pair_index(num_drones: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every unordered pair of ``num_drones`` drones once, in lexicographic order ((0, 1), (0, 2), ..., (1, 2), ...),
    and the pairs each drone is in (read-only, cached).

    Shapes:
        Returns pair_i, pair_j: (P,) with P = A(A-1)/2, pair_i < pair_j; pairs_of: (A, A-1), the indices into P of
        drone i's pairs, in the order of the other drone.
    """
    a = num_drones
    pair_i, pair_j = (np.asarray(x, dtype=np.intp) for x in np.triu_indices(a, k=1))
    table = np.zeros((a, a), dtype=np.intp)
    table[pair_i, pair_j] = np.arange(pair_i.size)
    table[pair_j, pair_i] = np.arange(pair_i.size)
    pairs_of = table[~np.eye(a, dtype=bool)].reshape(a, max(a - 1, 0))
    for arr in (pair_i, pair_j, pairs_of):
        arr.setflags(write=False)
    return pair_i, pair_j, pairs_of


def _brake_m(closing_m_s: np.ndarray | float, p: SafetyParams) -> np.ndarray | float:
    """Distance a pair closing at ``closing_m_s`` covers before it has stopped: the stop command may take
    ``command_latency_s`` to arrive, the velocity loop lags (about closing * tau), then decelerates at most at
    max_accel (closing^2 / 2a; one drone's worth, although both brake). Elementwise."""
    return closing_m_s * (p.command_latency_s + p.time_constant_s) + closing_m_s**2 / (2.0 * p.max_accel_m_s2)


def _pairs_required_m(
    r0: np.ndarray, dist_m: np.ndarray, vel_m_s: np.ndarray, last_cmd_m_s: np.ndarray | None,
    pair_i: np.ndarray, pair_j: np.ndarray, p: SafetyParams,
) -> np.ndarray:
    """min_separation plus the distance each pair needs to brake from its worst-case closing speed.

    A copter tracks the last command it got until the new one arrives (command latency, and the velocity
    loop's lag), so each drone's velocity is taken as the worse, for this pair, of its measured velocity and
    the command it was last sent. A non-finite velocity does not lower the closing speed below zero.

    Shapes:
        r0: (E, P, 2) pos_i - pos_j; dist_m: (E, P); vel_m_s, last_cmd_m_s: (E, A, 2). Returns (E, P).
    """
    apart = dist_m > 1e-9
    n = np.where(apart[..., None], r0 / np.where(apart, dist_m, 1.0)[..., None], 0.0)
    toward_j = -_dot2(vel_m_s[:, pair_i], n)  # drone i's speed toward j
    toward_i = _dot2(vel_m_s[:, pair_j], n)
    if last_cmd_m_s is not None:
        toward_j = np.maximum(toward_j, -_dot2(last_cmd_m_s[:, pair_i], n))
        toward_i = np.maximum(toward_i, _dot2(last_cmd_m_s[:, pair_j], n))
    # Without this margin a head-on pair at 2 m/s each ends up ~0.85 m apart with min_separation_m = 1 (see the
    # closed-loop tests in tests/fly/test_safety.py).
    return p.min_separation_m + np.asarray(_brake_m(np.fmax(0.0, toward_j + toward_i), p))


def _pairs_violate(r0: np.ndarray, w: np.ndarray, required_m: np.ndarray, horizon_s: float,
                   p: SafetyParams) -> np.ndarray:
    """Which pairs are closing in (``r0 . w < 0``) and are, or during the horizon come, closer than they could
    still stop from: ``required_m`` (min separation plus braking from the velocities they already have), raised
    to min separation plus braking from the commanded closing speed ``-w . r0/|r0|``.

    A pair that is not closing in never violates, so moving apart (or sideways) is always allowed. The
    closing test is an exact sign, with no tolerance: a tolerance on distances made the rule non-monotone at
    the boundary (found by the property test).

    Shapes:
        r0 (relative position), w (relative command): (..., 2); required_m: (...). Returns (...) bool.
    """
    dot = _dot2(r0, w)
    d_now = np.hypot(r0[..., 0], r0[..., 1])
    req = np.maximum(required_m, p.min_separation_m + _brake_m(-dot / np.maximum(d_now, 1e-12), p))
    return (dot < 0.0) & ((d_now < req) | (segment_min_distance(r0, w, horizon_s) < req))


def _pairs_scale(r0: np.ndarray, w: np.ndarray, required_m: np.ndarray, horizon_s: float,
                 p: SafetyParams) -> np.ndarray:
    """Largest s in [0, 1] such that each pair moving at ``s * w`` does not violate (bisection, 30 halvings, on
    the violating pairs at once; violation is monotone in s: a larger s only lengthens the same path and raises
    the commanded closing speed).

    Shapes:
        r0, w: (..., 2); required_m: (...). Returns (...).
    """
    scale = np.ones(required_m.shape)
    bad = _pairs_violate(r0, w, required_m, horizon_s, p)
    if bad.any():
        r0_b, w_b, req_b = r0[bad], w[bad], required_m[bad]
        lo, hi = np.zeros(req_b.shape), np.ones(req_b.shape)
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            still = _pairs_violate(r0_b, w_b * mid[:, None], req_b, horizon_s, p)
            hi = np.where(still, mid, hi)
            lo = np.where(still, lo, mid)
        scale[bad] = lo
    return scale


def stop_violating_pairs(cmd_m_s: np.ndarray, r0: np.ndarray, required_m: np.ndarray, horizon_s: float,
                         p: SafetyParams, envs: np.ndarray | None = None) -> np.ndarray:
    """The separation shield's final check, in place on ``cmd_m_s``: sweep the pairs in order and stop (zero both
    commands of) every pair that still violates, the commands it stops counting for the pairs after it; repeat
    the sweep until one stops nothing. Stopping one drone can make another pair (one that was following it)
    violate, hence the repeats; every stop zeroes at least one more drone, so this ends.

    That is a loop over the pairs in order; here it runs as "the next violating pair after the last stopped one"
    on every env at once: one array evaluation of all pairs per stop, at most A + 1 per sweep.

    Shapes:
        cmd_m_s: (E, A, 2), changed in place; r0: (E, P, 2) pos_i - pos_j in ``pair_index`` order; required_m:
        (E, P); envs: the envs to check (indices; default all). Returns which pairs were stopped, (E, P) bool.
    """
    e, a = cmd_m_s.shape[0], cmd_m_s.shape[1]
    pair_i, pair_j, _ = pair_index(a)
    n_pairs = pair_i.size
    stopped = np.zeros((e, n_pairs), dtype=bool)
    start = np.zeros(e, dtype=np.intp)  # where each env's sweep goes on
    changed = np.zeros(e, dtype=bool)  # whether its current sweep stopped a pair
    order = np.arange(n_pairs)
    rows = np.arange(e) if envs is None else np.asarray(envs, dtype=np.intp)
    if n_pairs == 0:
        rows = rows[:0]
    while rows.size:
        c = cmd_m_s[rows]
        bad = _pairs_violate(r0[rows], c[:, pair_i] - c[:, pair_j], required_m[rows], horizon_s, p)
        bad &= order >= start[rows][:, None]
        found = bad.any(axis=-1)
        q = bad.argmax(axis=-1)[found]
        hit = rows[found]
        cmd_m_s[hit, pair_i[q]] = 0.0
        cmd_m_s[hit, pair_j[q]] = 0.0
        stopped[hit, q] = True
        changed[hit] = True
        start[hit] = q + 1
        swept = rows[~found]  # at the end of a sweep: sweep again if it stopped anything, else done
        again = swept[changed[swept]]
        start[again] = 0
        changed[again] = False
        rows = np.concatenate([hit, again])
    return stopped


@dataclass(frozen=True)
class SeparationShielded:
    """What ``separation_shield_batch`` did to E envs' commands.

    Shapes:
        cmd_m_s: (E, A, 2) the shielded commands; dist_m, required_m, scale: (E, P) per pair (``pair_index``
        order): its distance now, the distance it needs, the smallest factor any pass slowed it to (1: never);
        stopped: (E, P) bool, stopped by the final check.
    """

    cmd_m_s: np.ndarray
    dist_m: np.ndarray
    required_m: np.ndarray
    scale: np.ndarray
    stopped: np.ndarray
    horizon_s: float

    @property
    def acted(self) -> np.ndarray:
        """Pairs the shield slowed or stopped, (E, P) bool."""
        return (self.scale < 1.0) | self.stopped

    def drones(self) -> np.ndarray:
        """Drones in a pair the shield acted on, (E, A) bool."""
        e, a = self.cmd_m_s.shape[:2]
        if a < 2:
            return np.zeros((e, a), dtype=bool)
        return np.asarray(self.acted[:, pair_index(a)[2]].any(axis=-1))

    def trips(self, k: int = 0) -> tuple[Trip, ...]:
        """Env ``k``'s separation trips: each slowed pair in pair order, then each pair only the final check
        stopped."""
        a = self.cmd_m_s.shape[1]
        pair_i, pair_j, _ = pair_index(a)
        scale, stopped = self.scale[k], self.stopped[k]
        out = []
        for q in np.flatnonzero(scale < 1.0):
            i, j, s = int(pair_i[q]), int(pair_j[q]), float(scale[q])
            what = "stopped" if stopped[q] or s <= 1e-6 else f"slowed to {s:.2f}x"
            out.append(Trip("separation", f"uav_{i}-uav_{j} {float(self.dist_m[k, q]):.2f} m apart, predicted inside "
                            f"{float(self.required_m[k, q]):.2f} m within {self.horizon_s:.2f} s: {what}", (i, j)))
        for q in np.flatnonzero(stopped & ~(scale < 1.0)):
            i, j = int(pair_i[q]), int(pair_j[q])
            out.append(Trip("separation", f"uav_{i}-uav_{j} stopped (final check)", (i, j)))
        return tuple(out)


def separation_shield_batch(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    cmd_m_s: np.ndarray,
    p: SafetyParams,
    horizon_s: float | None = None,
    last_cmd_m_s: np.ndarray | None = None,
) -> SeparationShielded:
    """``separation_shield`` for E envs at once, as array code over envs and pairs (the rule is there).

    The passes evaluate every pair of every env in one array expression each (the bisection halves all
    violating pairs at once); the final check is ``stop_violating_pairs``.

    Shapes:
        pos_m, vel_m_s, cmd_m_s, last_cmd_m_s: (E, A, 2).
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    vel = np.asarray(vel_m_s, dtype=np.float64)
    last = None if last_cmd_m_s is None else np.asarray(last_cmd_m_s, dtype=np.float64)
    e, a = pos.shape[0], pos.shape[1]
    cmd = np.array(cmd_m_s, dtype=np.float64, copy=True)
    horizon_s = p.control_period_s if horizon_s is None else max(horizon_s, p.control_period_s)
    pair_i, pair_j, pairs_of = pair_index(a)
    n_pairs = pair_i.size
    r0 = pos[:, pair_i] - pos[:, pair_j]  # (E, P, 2)
    dist = np.hypot(r0[..., 0], r0[..., 1])
    required = _pairs_required_m(r0, dist, vel, last, pair_i, pair_j, p)
    worst = np.ones((e, n_pairs))
    if n_pairs == 0:
        return SeparationShielded(cmd, dist, required, worst, np.zeros((e, 0), dtype=bool), horizon_s)
    # Up to three passes: every pair against the same commands, each drone slowed by its worst pair's factor.
    rows = np.arange(e)
    slowed = np.zeros(e, dtype=bool)
    for _ in range(3):
        c = cmd[rows]
        s = _pairs_scale(r0[rows], c[:, pair_i] - c[:, pair_j], required[rows], horizon_s, p)
        worst[rows] = np.minimum(worst[rows], s)
        scale = s[:, pairs_of].min(axis=-1)  # (R, A)
        slowing = (scale < 1.0).any(axis=-1)
        rows, scale = rows[slowing], scale[slowing]
        if rows.size == 0:
            break
        slowed[rows] = True
        cmd[rows] *= scale[..., None]
    # An env the first pass did not slow has no violating pair under these very commands: nothing to stop.
    stopped = stop_violating_pairs(cmd, r0, required, horizon_s, p, np.flatnonzero(slowed))
    return SeparationShielded(cmd, dist, required, worst, stopped, horizon_s)


def separation_shield(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    cmd_m_s: np.ndarray,
    p: SafetyParams,
    horizon_s: float | None = None,
    last_cmd_m_s: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[Trip, ...]]:
    """Slow or stop every pair predicted to come within the minimum separation during the next period.

    A pair (i, j) is predicted by moving both drones at their commands for one control period; it violates if
    its closest approach is below ``min_separation_m`` plus a braking margin (from the current closing speed)
    and below the distance it has now. Both commands of a violating pair are scaled by the largest factor that
    clears it; a drone in several pairs takes the smallest factor. A pair still violating after three passes
    is stopped (both commands zero, which cannot bring it closer). ``horizon_s`` (default: the control period)
    is how long the commands will be in force; the runtime passes the longer of the period and the time its
    last step really took, so a late control loop is predicted as late.

    Array code over all pairs (``separation_shield_batch`` with E = 1); tests/safety/test_vectorized.py checks
    it against the per-pair loop it replaced.

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (A, 2). Returns the shielded commands (A, 2) and the trips.
    """
    res = separation_shield_batch(
        np.asarray(pos_m, dtype=np.float64)[None], np.asarray(vel_m_s, dtype=np.float64)[None],
        np.asarray(cmd_m_s, dtype=np.float64)[None], p, horizon_s,
        None if last_cmd_m_s is None else np.asarray(last_cmd_m_s, dtype=np.float64)[None],
    )
    return res.cmd_m_s[0], res.trips(0)


# ----------------------------------------------------------------------------------------------- deadlock breaker

_BREAKER_TURNS_DEG = 15.0 * np.arange(1, 9)
"""The breaker's candidate turns, degrees, smallest first."""
BREAKER_LEAN_M_S = 0.2
"""A pair leans left (and the breaker turns its drones left) when their commands across the line between them
add up to more than this to the left, m/s; anything less, head-on included, turns right."""
BREAKER_CLEAR_M = 1.0
"""A turned command must not head toward any drone within its pair's required distance plus this, metres."""
BREAKER_HELD_FRACTION = 0.5
"""The separation shield *holds* a drone (for the breaker's stall count) when it cuts its command to at most this
fraction of its speed: a drone it only slows a little is still getting somewhere."""


def breaker_stall_steps(p: SafetyParams) -> int:
    """Control periods the separation shield must hold a drone in a row before the breaker acts on it (at
    least 1): ``breaker_stall_s`` rounded up to whole periods."""
    return max(1, math.ceil(p.breaker_stall_s / p.control_period_s - 1e-9))


def held_by_separation(named: np.ndarray, asked_m_s: np.ndarray, sent_m_s: np.ndarray) -> np.ndarray:
    """Which drones the separation shield held this period: named in a pair it acted on, and cut to at most
    ``BREAKER_HELD_FRACTION`` of the speed they were asked for (a drone at rest is never held).

    Shapes:
        named: (..., A) bool; asked_m_s (into the separation shield), sent_m_s (out of it): (..., A, 2).
        Returns (..., A) bool.
    """
    asked = np.hypot(asked_m_s[..., 0], asked_m_s[..., 1])
    sent = np.hypot(sent_m_s[..., 0], sent_m_s[..., 1])
    return np.asarray(named, dtype=bool) & (asked > 1e-9) & (sent <= BREAKER_HELD_FRACTION * asked + 1e-12)


def next_held_steps(held_steps: np.ndarray, held: np.ndarray) -> np.ndarray:
    """The breaker's stall count after one control period: one more for each drone the separation shield (or the
    breaker) changed the command of this period, zero for every other.

    Shapes:
        held_steps: (..., A) int; held: (..., A) bool. Returns (..., A) int.
    """
    return np.where(np.asarray(held, dtype=bool), np.asarray(held_steps, dtype=np.int64) + 1, 0)


@dataclass(frozen=True)
class BreakerProposal:
    """What ``deadlock_breaker_batch`` proposes for E envs.

    Shapes:
        cmd_m_s: (E, A, 2) the commands, turned (or zero) for the drones it acted on; acted: (E, A) bool, the drones
        it turned or told to wait; waits: (E, A) bool, those told to wait (zero); blocker: (E, A) int, the neighbour
        each one goes round or waits for (-1: none);
        dist_m: (E, A), its distance to that neighbour (nan: none).
    """

    cmd_m_s: np.ndarray
    acted: np.ndarray
    waits: np.ndarray
    blocker: np.ndarray
    dist_m: np.ndarray
    asked_m_s: np.ndarray
    """The commands it was given, (E, A, 2)."""

    def trips(self, held_steps: np.ndarray, p: SafetyParams, k: int = 0) -> tuple[Trip, ...]:
        """Env ``k``'s breaker trips, one per drone it acted on (``held_steps``: (E, A), the counts it acted on)."""
        out = []
        for i in np.flatnonzero(self.acted[k]):
            j = int(self.blocker[k, i])
            what = (f"no turn clear of its neighbours, waits for uav_{j}" if self.waits[k, i] else
                    f"turned {_turn_words(self.cmd_m_s[k, i], self.asked_m_s[k, i])} round uav_{j}")
            out.append(Trip("deadlock breaker", f"uav_{i} held {int(held_steps[k, i]) * p.control_period_s:.1f} s by "
                            f"the separation shield, {float(self.dist_m[k, i]):.2f} m from uav_{j}: {what}", (int(i),)))
        return tuple(out)


def _turn_words(sent_m_s: np.ndarray, asked_m_s: np.ndarray) -> str:
    """``right 45 deg`` / ``left 30 deg``: how far the breaker turned a command (from the one it was given)."""
    cross = float(asked_m_s[0] * sent_m_s[1] - asked_m_s[1] * sent_m_s[0])
    deg = math.degrees(math.atan2(abs(cross), float(asked_m_s[0] * sent_m_s[0] + asked_m_s[1] * sent_m_s[1])))
    return f"{'left' if cross > 0 else 'right'} {deg:.0f} deg"


AVOIDANCE_SWIRL_DEG = 20.0
"""``avoidance_batch``: how far a drone in an ORCA conflict turns its command clockwise before ORCA judges it
(the ORCA baseline's ``swirl_deg``)."""


@lru_cache(maxsize=16)
def _orca_params(p: SafetyParams) -> OrcaParams:
    return OrcaParams(max_speed_m_s=p.max_speed_m_s, action_scale_m_s=p.max_speed_m_s,
                      radius_m=RADIUS_FACTOR * p.min_separation_m / 2.0, time_step_s=p.control_period_s)


def avoidance_batch(pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, p: SafetyParams) -> np.ndarray:
    """``safety.avoidance``: with ``orca``, every drone's command replaced by the velocity ORCA picks closest to it
    (``swarmctl.sim.orca.orca_filter``, the ORCA baseline's radius ``RADIUS_FACTOR * min_separation_m / 2``,
    1 s horizon and 0.5 s look-ahead, within the speed limit), or, for a drone whose command ORCA had to change,
    closest to that command turned ``AVOIDANCE_SWIRL_DEG`` clockwise; with ``off``, the commands unchanged.

    A proposal only: the breaker and the shields judge what it returns like any command.

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (E, A, 2). Returns (E, A, 2), m/s.
    """
    cmd = np.asarray(cmd_m_s, dtype=np.float64)
    if p.avoidance == "off" or cmd.shape[-2] < 2:
        return cmd
    params = _orca_params(p)
    out = orca_filter(cmd, pos_m, vel_m_s, params)
    # A drone whose own command ORCA had to change is in a conflict: it takes that command turned
    # AVOIDANCE_SWIRL_DEG clockwise as its preference instead (as the ORCA baseline's swirl, and the breaker's right
    # hand: everyone keeps right), so a symmetric head-on pair, for which ORCA alone picks a standstill, passes.
    conflict = np.linalg.norm(out - clip_norm(cmd, p.max_speed_m_s), axis=-1) > 1e-6
    if conflict.any():
        turned = orca_filter(turn_clockwise(cmd, AVOIDANCE_SWIRL_DEG), pos_m, vel_m_s, params)
        out = np.where(conflict[..., None], turned, out)
    # ORCA's LP stays in the speed disc up to rounding (more for coincident drones): clip so the bound is exact
    return clip_norm(out, p.max_speed_m_s)


def deadlock_breaker_batch(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    cmd_m_s: np.ndarray,
    held_steps: np.ndarray,
    p: SafetyParams,
    horizon_s: float | None = None,
    last_cmd_m_s: np.ndarray | None = None,
    active: np.ndarray | None = None,
) -> BreakerProposal:
    """The deadlock breaker (``safety.deadlock_breaker: right_hand``): a proposal, which the geofence and
    separation shields then judge like any other command.

    A drone acts when the separation shield has held it (``held_by_separation``) for ``breaker_stall_steps``
    periods in a row (``held_steps``), and its own command still pushes it toward a neighbour in a pair the
    separation shield would cut (``_pairs_violate`` on these commands). Its *blocker* is the nearest such
    neighbour. Its command, at least ``breaker_speed_m_s`` fast (at most ``max_speed_m_s``), is turned by the
    smallest of 15, 30, ... 120 degrees that heads it away from every drone near enough for the shield to weigh
    the pair (its required distance plus ``BREAKER_CLEAR_M``). The turn is to the right, unless the drone and its
    blocker clearly lean left (their commands across the line between them add up to more than
    ``BREAKER_LEAN_M_S`` to the left: the same sum seen from either drone): every drone follows the one rule, so
    both drones of a pair turn the same way about each other, a head-on pair passing left side to left side, and
    their commands open the pair, which the shield does not cut. A drone with no clear turn that pushes toward a
    near drone that turns now waits (a zero command); any other is left to the shield. The turned command keeps
    the most of the drone's own progress that is clear, so once past, its own command is no longer cut and the
    breaker lets go (its stall count, which the breaker's own actions keep up, starts again from zero).

    Array code over envs, drones and candidate turns (the pairs once per env with a stalled drone);
    tests/safety/test_breaker.py checks it against a loop over envs and drones. ``active`` (E, A) bool leaves the
    other drones alone (a dropped drone). Off (``deadlock_breaker: off``), it returns the commands unchanged.

    Shapes:
        pos_m, vel_m_s, cmd_m_s, last_cmd_m_s: (E, A, 2); held_steps, active: (E, A).
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    asked = np.asarray(cmd_m_s, dtype=np.float64)
    cmd = asked.copy()
    e, a = pos.shape[0], pos.shape[1]
    acted = np.zeros((e, a), dtype=bool)
    waits = np.zeros((e, a), dtype=bool)
    blocker = np.full((e, a), -1, dtype=np.intp)
    dist_out = np.full((e, a), np.nan)
    if p.deadlock_breaker == "off" or a < 2:
        return BreakerProposal(cmd, acted, waits, blocker, dist_out, asked)
    stalled = np.asarray(held_steps) >= breaker_stall_steps(p)
    if active is not None:
        stalled &= np.asarray(active, dtype=bool)
    rows = np.flatnonzero(stalled.any(axis=-1))
    if rows.size == 0:
        return BreakerProposal(cmd, acted, waits, blocker, dist_out, asked)
    horizon_s = p.control_period_s if horizon_s is None else max(horizon_s, p.control_period_s)
    pair_i, pair_j, pairs_of = pair_index(a)
    pr, c = pos[rows], cmd[rows]
    vel = np.asarray(vel_m_s, dtype=np.float64)[rows]
    last = None if last_cmd_m_s is None else np.asarray(last_cmd_m_s, dtype=np.float64)[rows]
    r0 = pr[:, pair_i] - pr[:, pair_j]  # (R, P, 2)
    dist = np.hypot(r0[..., 0], r0[..., 1])
    required = _pairs_required_m(r0, dist, vel, last, pair_i, pair_j, p)
    cut = _pairs_violate(r0, c[:, pair_i] - c[:, pair_j], required, horizon_s, p) & (dist > 1e-9)  # (R, P)
    me = np.arange(a)[:, None]
    other = np.where(pair_i[pairs_of] == me, pair_j[pairs_of], pair_i[pairs_of])  # (A, A-1)
    to_other = pr[:, other] - pr[:, :, None]  # (R, A, A-1, 2) from each drone to each other drone
    d_other = dist[:, pairs_of]  # (R, A, A-1)
    pushes = _dot2(to_other, c[:, :, None, :]) > 0.0
    cand = cut[:, pairs_of] & pushes
    nearest = np.where(cand, d_other, np.inf).argmin(axis=-1)  # (R, A)
    d = np.take_along_axis(d_other, nearest[..., None], axis=-1)[..., 0]
    blocked = cand.any(axis=-1)
    u = np.take_along_axis(to_other, nearest[..., None, None], axis=2)[:, :, 0] / np.where(blocked, d, 1.0)[..., None]
    # Which way round: the way the drone and its blocker already lean, when they clearly lean (the sum of each
    # one's command across the line between them, to its own right: the same number for both drones of the
    # pair, so both turn the same way about each other); else to the right, the one convention for everybody
    # (a head-on pair then passes left side to left side). A parked blocker leaves it to the drone's own lean.
    right = np.stack([u[..., 1], -u[..., 0]], axis=-1)
    c_blk = np.take_along_axis(c, np.take(other, nearest + (a - 1) * np.arange(a)[None, :])[..., None], axis=1)
    lean = _dot2(c, right) - _dot2(c_blk, right)  # the blocker's own right is -right
    way = np.where(lean < -BREAKER_LEAN_M_S, -1.0, 1.0)  # +1: turn right (clockwise)
    # Candidates: the command, at least breaker_speed_m_s fast, turned that way by 15, 30, ... 120 degrees.
    speed = np.hypot(c[..., 0], c[..., 1])
    base = np.where((speed > 1e-9)[..., None], c / np.maximum(speed, 1e-9)[..., None], u)
    base = base * np.minimum(np.maximum(speed, p.breaker_speed_m_s), p.max_speed_m_s)[..., None]
    turns = np.deg2rad(_BREAKER_TURNS_DEG) * way[..., None]  # (R, A, K)
    cos, sin = np.cos(turns), np.sin(turns)
    cands = np.stack([base[..., None, 0] * cos + base[..., None, 1] * sin,
                      -base[..., None, 0] * sin + base[..., None, 1] * cos], axis=-1)  # (R, A, K, 2)
    # A candidate must head away from every drone close enough that the shield weighs the pair (its required
    # distance plus BREAKER_CLEAR_M): at the minimum separation a pair whose commands only slide past each other
    # still closes in while the two copters' lags differ (found by the closed-loop evaluation: 0.96 m with
    # min_separation_m = 1, from a turn that slid past a third drone).
    near = d_other < required[:, pairs_of] + BREAKER_CLEAR_M  # (R, A, A-1)
    heads = _dot2(to_other[:, :, None, :, :], cands[:, :, :, None, :]) >= 0.0  # (R, A, K, A-1)
    ok = ~(near[:, :, None, :] & heads).any(axis=-1)
    clear = ok.any(axis=-1)
    step = np.take_along_axis(cands, ok.argmax(axis=-1)[..., None, None], axis=2)[:, :, 0]
    turns_now = stalled[rows] & blocked & clear
    # A stalled drone with no clear turn that pushes toward a near drone that turns now waits (a zero command):
    # the shield would let it push on as soon as the turning drone moves off, and if that one is then stopped by
    # another pair, the pusher's lag carries it in (found by the closed-loop evaluation: 0.74 m). Any other is
    # left to the shield (waiting there too cost more formations than it saved).
    turning_near = near & np.take_along_axis(turns_now[:, None, :], other[None].repeat(len(rows), 0), axis=-1)
    waits_now = stalled[rows] & blocked & ~clear & (turning_near & (_dot2(to_other, c[:, :, None, :]) > 0.0)).any(-1)
    acts = turns_now | waits_now
    cmd[rows] = np.where(turns_now[..., None], step, np.where(waits_now[..., None], 0.0, c))
    acted[rows] = acts
    waits[rows] = waits_now
    blocker[rows] = np.where(acts, other[np.arange(a)[None, :], nearest], -1)
    dist_out[rows] = np.where(acts, d, np.nan)
    return BreakerProposal(cmd, acted, waits, blocker, dist_out, asked)


def geofence_shield_batch(
    pos_m: np.ndarray, cmd_m_s: np.ndarray, p: SafetyParams, horizon_s: float | None = None,
    vel_m_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``geofence_shield``'s commands, and which drones it removed an outward part of, for any leading axes
    (E envs at once); no trips.

    Shapes:
        pos_m, cmd_m_s, vel_m_s: (..., A, 2). Returns the shielded commands (..., A, 2) and (..., A) bool.
    """
    lo = np.asarray(p.fence_min_m) + p.fence_margin_m
    hi = np.asarray(p.fence_max_m) - p.fence_margin_m
    horizon_s = p.control_period_s if horizon_s is None else max(horizon_s, p.control_period_s)
    vel = np.zeros_like(cmd_m_s) if vel_m_s is None else np.nan_to_num(np.asarray(vel_m_s, dtype=np.float64))
    lag_s = p.command_latency_s + p.time_constant_s
    v_up = np.maximum(np.maximum(cmd_m_s, vel), 0.0)  # outward speeds toward the high and the low side
    v_dn = np.maximum(np.maximum(-cmd_m_s, -vel), 0.0)
    brake_up = v_up * lag_s + v_up**2 / (2.0 * p.max_accel_m_s2)
    brake_dn = v_dn * lag_s + v_dn**2 / (2.0 * p.max_accel_m_s2)
    pred = pos_m + cmd_m_s * horizon_s
    cmd = np.array(cmd_m_s, dtype=np.float64, copy=True)
    out_lo = (pred - brake_dn < lo) & (cmd < 0)
    out_hi = (pred + brake_up > hi) & (cmd > 0)
    cmd[out_lo | out_hi] = 0.0
    return cmd, (out_lo | out_hi).any(axis=-1)


def geofence_shield(
    pos_m: np.ndarray, cmd_m_s: np.ndarray, p: SafetyParams, horizon_s: float | None = None,
    vel_m_s: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[Trip, ...]]:
    """Remove the outward part of any command that would take a drone past the fence (less a margin): flown for
    ``horizon_s`` (default: one control period), then braked to a stop. Motion back inside is always allowed.

    The stop is not instant: the next command may take ``command_latency_s`` to arrive, and the velocity loop
    lags and decelerates at most at ``max_accel_m_s2`` (the separation shield's ``_brake_m``, per axis), from the
    larger outward speed of the command and, when given, the measured velocity. With ArduCopter's jerk-limited
    deceleration a copter at 2 m/s coasts about 1.6 m after a stop command (docs/surrogate.md): without the
    braking distance the shield let a copter at speed cross the fence.

    Shapes:
        pos_m, cmd_m_s, vel_m_s: (A, 2). Returns the shielded commands (A, 2) and the trips.
    """
    cmd, outward = geofence_shield_batch(pos_m, cmd_m_s, p, horizon_s, vel_m_s)
    trips = tuple(
        Trip("geofence", f"uav_{i} would leave the fence (margin {p.fence_margin_m:g} m): outward command removed", (int(i),))
        for i in np.flatnonzero(outward)
    )
    return cmd, trips


def fall_zone_shield(
    pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, zones_m: np.ndarray, p: SafetyParams,
    horizon_s: float | None = None, skip: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[Trip, ...]]:
    """Keep every drone out of the fall zones (``zones_m``, radius ``fall_zone_m``): fixed obstacles. A drone whose
    command would bring it, within ``horizon_s`` (and its braking distance), inside a zone loses the part of the
    command that points at the zone's centre; moving away or around is always allowed. Vectorized over drones and
    zones; ``skip`` drones (the dropped ones) are left alone.

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (A, 2); zones_m: (Z, 2); skip: (A,) bool. Returns (A, 2) and the trips.
    """
    cmd = np.array(cmd_m_s, dtype=np.float64, copy=True)
    zones = np.asarray(zones_m, dtype=np.float64).reshape(-1, 2)
    if not zones.size:
        return cmd, ()
    horizon_s = p.control_period_s if horizon_s is None else max(horizon_s, p.control_period_s)
    r0 = np.asarray(pos_m, dtype=np.float64)[:, None, :] - zones[None, :, :]  # (A, Z, 2) from each centre
    dist = np.sqrt(np.einsum("azi,azi->az", r0, r0))
    out = r0 / np.maximum(dist, 1e-9)[..., None]  # outward unit vectors
    vel = np.asarray(vel_m_s, dtype=np.float64)
    closing = np.maximum(0.0, np.maximum(-np.einsum("azi,ai->az", out, vel), -np.einsum("azi,ai->az", out, cmd)))
    brake = closing * (p.command_latency_s + p.time_constant_s) + closing**2 / (2.0 * p.max_accel_m_s2)
    ahead = segment_min_distance(r0, np.broadcast_to(cmd[:, None, :], r0.shape), horizon_s)
    inward = np.einsum("azi,ai->az", out, cmd) < 0
    hit = inward & (ahead < p.fall_zone_m + brake)
    if skip is not None:
        hit &= ~np.asarray(skip, dtype=bool)[:, None]
    trips = []
    for i, z in zip(*np.nonzero(hit), strict=True):  # only the drones the shield acts on, to name them
        radial = float(np.dot(cmd[i], out[i, z]))
        if radial < 0:
            cmd[i] -= radial * out[i, z]
        trips.append(Trip("fall zone", f"uav_{i} {dist[i, z]:.2f} m from fall zone {z} "
                          f"({zones[z, 0]:.2f}, {zones[z, 1]:.2f}), radius {p.fall_zone_m:g} m: kept out", (int(i),)))
    return cmd, tuple(trips)


def fence_breaches(pos_m: np.ndarray, p: SafetyParams) -> np.ndarray:
    """Which drones are outside the geofence now.

    Shapes:
        pos_m: (A, 2). Returns (A,) bool.
    """
    lo = np.asarray(p.fence_min_m)
    hi = np.asarray(p.fence_max_m)
    return ((pos_m < lo) | (pos_m > hi)).any(axis=-1) | ~np.isfinite(pos_m).all(axis=-1)


def min_separation_m(pos_m: np.ndarray) -> float:
    """Smallest pairwise distance (inf for one drone).

    Shapes:
        pos_m: (A, 2).
    """
    a = pos_m.shape[0]
    if a < 2:
        return float("inf")
    d = np.linalg.norm(pos_m[:, None, :] - pos_m[None, :, :], axis=-1)
    d[np.diag_indices(a)] = np.inf
    return float(d.min())


# ----------------------------------------------------------------------------------------------- evaluate


def _end(state: MonitorState, action: Action, trips: tuple[Trip, ...], aborted: bool, a: int) -> tuple[Verdict, MonitorState]:
    new = replace(state, latched=action, latched_aborted=aborted, latched_trips=trips)
    return Verdict(action, np.zeros((a, 2)), trips, aborted), new


def evaluate(
    state: MonitorState,
    snapshot: SwarmSnapshot,
    cmd_m_s: np.ndarray,
    now_s: float,
    p: SafetyParams,
    operator: tuple[str, ...] = (),
    horizon_s: float | None = None,
    policy_fault: str | None = None,
) -> tuple[Verdict, MonitorState]:
    """Run every monitor on one control period's proposed commands.

    Args:
        state: the previous ``MonitorState`` (``MonitorState()`` at the start of a flight).
        snapshot: the swarm's latest telemetry, mission frame.
        cmd_m_s: the policy's proposed velocity commands, mission frame.
        now_s: the current time on the same clock as ``snapshot.stamp_s``.
        p: the limits.
        operator: operator commands accepted since the last call, oldest first.
        horizon_s: how long these commands will be in force (default, and at least: one control period).
        policy_fault: why the policy produced no usable commands this period (it raised, or proposed
            non-finite or misshaped actions), else None. A fault lands every drone and ends the flight
            (aborted), whatever ``cmd_m_s`` holds.

    Returns:
        The verdict and the next state.

    Shapes:
        cmd_m_s: (A, 2).
    """
    a = snapshot.pos_m.shape[0]
    if state.latched is not None:
        return Verdict(state.latched, np.zeros((a, 2)), state.latched_trips, state.latched_aborted), state

    # 0. a policy fault: no command of a policy that raised or proposed NaN/inf is worth sending
    if policy_fault is not None:
        return _end(state, Action.LAND, (Trip("policy", f"{policy_fault}: landing all", (), Action.LAND),), True, a)

    # 1. operator commands
    for kind in operator:
        if kind == "hold":
            state = replace(state, operator_hold=True)
        elif kind == "resume":
            state = replace(state, operator_hold=False)
        elif kind == "land":
            return _end(state, Action.LAND, (Trip("operator", "commanded land", (), Action.LAND),), False, a)
        elif kind == "rtl":
            return _end(state, Action.RTL, (Trip("operator", "commanded RTL", (), Action.RTL),), False, a)
        elif kind == "abort":
            return _end(state, Action.LAND, (Trip("operator", "abort: landing all", (), Action.LAND),), True, a)
        else:
            raise ValueError(f"unknown operator command {kind!r}; expected one of {OPERATOR_KINDS}")

    # 2. lost link / stale telemetry (a drone dropped by ``reform`` is no longer watched)
    trips: list[Trip] = []
    gone = np.zeros(a, dtype=bool)
    gone[list(state.dropped)] = True
    age_s = now_s - np.asarray(snapshot.stamp_s, dtype=np.float64)
    lost = ~np.asarray(snapshot.connected, dtype=bool) & ~gone
    stale = ~(age_s <= p.telemetry_timeout_s) & ~gone  # NaN stamps count as stale
    for i in np.flatnonzero(lost):
        trips.append(Trip("link", f"uav_{i} link lost", (int(i),), Action.HOLD))
    for i in np.flatnonzero(stale & ~lost):
        trips.append(
            Trip("telemetry", f"uav_{i} telemetry {age_s[i]:.2f} s old > {p.telemetry_timeout_s:.2f} s", (int(i),), Action.HOLD)
        )
    if trips:
        since = state.hold_since_s if state.hold_since_s is not None else now_s
        state = replace(state, hold_since_s=since)
        if now_s - since >= p.hold_grace_s:
            bad = np.flatnonzero(lost | stale)
            centre = np.asarray(snapshot.pos_m, dtype=np.float64)[bad[0]] if bad.size else np.full(2, np.nan)
            if (p.on_drone_lost == "reform" and bad.size == 1 and not state.dropped and a > 1
                    and np.isfinite(centre).all()):
                k = int(bad[0])
                trips.append(Trip(trips[0].monitor, f"uav_{k} not back within hold_grace_s={p.hold_grace_s:g} s: "
                                  f"landing it, the other {a - 1} re-form; its fall zone ({centre[0]:.2f}, "
                                  f"{centre[1]:.2f}) r {p.fall_zone_m:g} m stays clear", (k,), Action.LAND))
                state = replace(state, hold_since_s=None, dropped=(k,),
                                fall_zones_m=((float(centre[0]), float(centre[1])),),
                                last_cmd_m_s=np.zeros((a, 2)), held_steps=None)
                return Verdict(Action.HOLD, np.zeros((a, 2)), tuple(trips), False, dropped=(k,)), state
            trips.append(
                Trip("telemetry" if not lost.any() else "link",
                     f"no recovery within hold_grace_s={p.hold_grace_s:g} s: landing all", (), Action.LAND)
            )
            return _end(state, Action.LAND, tuple(trips), True, a)
        return (Verdict(Action.HOLD, np.zeros((a, 2)), tuple(trips), False),
                replace(state, last_cmd_m_s=np.zeros((a, 2)), held_steps=None))
    state = replace(state, hold_since_s=None)

    # 3. geofence breach: a drone is outside the fence now
    breach = fence_breaches(np.asarray(snapshot.pos_m, dtype=np.float64), p) & ~gone
    if breach.any():
        bt = tuple(
            Trip("geofence", f"uav_{i} at ({snapshot.pos_m[i][0]:.2f}, {snapshot.pos_m[i][1]:.2f}) is outside the fence: "
                 "landing all", (int(i),), Action.LAND)
            for i in np.flatnonzero(breach)
        )
        return _end(state, Action.LAND, bt, True, a)

    if state.operator_hold:
        return (Verdict(Action.HOLD, np.zeros((a, 2)), (Trip("operator", "hold", (), Action.HOLD),)),
                replace(state, last_cmd_m_s=np.zeros((a, 2)), held_steps=None))

    # 4-7. shields
    proposed = np.asarray(cmd_m_s, dtype=np.float64)
    cmd = clamp_speed(proposed, p.max_speed_m_s)
    over = np.linalg.norm(np.where(np.isfinite(proposed), proposed, np.inf), axis=-1) > p.max_speed_m_s + 1e-9
    for i in np.flatnonzero(over):
        trips.append(Trip("speed", f"uav_{i} command clamped to {p.max_speed_m_s:g} m/s", (int(i),)))
    vel = np.asarray(snapshot.vel_m_s, dtype=np.float64)
    # Where the drones are now, not where their (up to telemetry_timeout_s old) samples say they were.
    pos = np.asarray(snapshot.pos_m, dtype=np.float64) + vel * np.clip(age_s, 0.0, p.telemetry_timeout_s)[:, None]
    last = state.last_cmd_m_s if state.last_cmd_m_s is not None and state.last_cmd_m_s.shape == (a, 2) else None
    if gone.any():  # a dropped drone: never commanded, and a fixed obstacle where it was lost
        cmd[gone] = 0.0
        pos[gone] = np.asarray(state.fall_zones_m, dtype=np.float64)
        vel = vel.copy()
        vel[gone] = 0.0
        if last is not None:
            last = last.copy()
            last[gone] = 0.0
    if p.avoidance != "off":  # a proposal, as the breaker's: the shields below judge it
        cmd = avoidance_batch(pos[None], vel[None], cmd[None], p)[0]
        cmd[gone] = 0.0
    held = state.held_steps
    if held is None or held.shape != (a,):
        held = np.zeros(a, np.int64)
    # The breaker only proposes: its turns go through the geofence and separation shields like any command.
    brk = deadlock_breaker_batch(pos[None], vel[None], cmd[None], held[None], p, horizon_s,
                                 None if last is None else last[None], ~gone[None])
    cmd = brk.cmd_m_s[0]
    trips.extend(brk.trips(held[None], p))
    cmd, gt = geofence_shield(pos, cmd, p, horizon_s, vel)
    trips.extend(gt)
    if state.fall_zones_m:
        cmd, ft = fall_zone_shield(pos, vel, cmd, np.asarray(state.fall_zones_m), p, horizon_s, gone)
        trips.extend(ft)
    asked = cmd
    sep = separation_shield_batch(pos[None], vel[None], cmd[None], p, horizon_s,
                                  None if last is None else last[None])
    cmd = sep.cmd_m_s[0]
    trips.extend(sep.trips(0))
    # The breaker's stall count, as ShieldedWorld keeps it.
    held_now = held_by_separation(sep.drones()[0], asked, cmd) | brk.acted[0]
    cmd[gone] = 0.0
    # The shields only ever shrink commands, but re-clamp so the bound holds by construction.
    cmd = clamp_speed(cmd, p.max_speed_m_s)
    return Verdict(Action.FLY, cmd, tuple(trips)), replace(state, last_cmd_m_s=cmd.copy(),
                                                           held_steps=next_held_steps(held, held_now & ~gone))


WATCHDOG_PERIODS = 3
"""The watchdog fires after this many control periods without a control step (at least 0.5 s wall)."""


def shield_horizon_s(p: SafetyParams, last_step_s: float | None = None) -> float:
    """How far ahead the shields predict: the longest a command can stay in force. That is until the watchdog
    would zero it (``WATCHDOG_PERIODS`` control periods), or longer if the last control step really took
    longer (1.5 times it: a loop that ran late is expected to run late again)."""
    h = WATCHDOG_PERIODS * p.control_period_s
    if last_step_s is not None and math.isfinite(last_step_s):
        h = max(h, 1.5 * last_step_s)
    return h


def watchdog_stalled(last_beat_s: float, now_s: float, timeout_s: float) -> bool:
    """Whether the control loop missed its heartbeat for longer than ``timeout_s``."""
    return not (now_s - last_beat_s <= timeout_s)
