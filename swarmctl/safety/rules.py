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
from typing import TYPE_CHECKING

import numpy as np

from swarmctl.sim.dynamics import clip_norm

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
    """``policy``, ``operator``, ``link``, ``telemetry``, ``geofence``, ``speed``, ``separation``, ``watchdog``."""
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


def segment_min_distance(r0: np.ndarray, w: np.ndarray, horizon_s: float) -> np.ndarray:
    """Smallest ``|r0 + w t|`` over ``t`` in [0, horizon_s] (closest approach of a pair moving at constant
    relative velocity ``w`` from relative position ``r0``).

    Shapes:
        r0, w: (..., 2). Returns (...).
    """
    ww = np.einsum("...i,...i->...", w, w)
    t = np.where(ww > 1e-18, -np.einsum("...i,...i->...", r0, w) / np.maximum(ww, 1e-18), 0.0)
    t = np.clip(t, 0.0, horizon_s)
    closest = r0 + w * t[..., None]
    return np.sqrt(np.einsum("...i,...i->...", closest, closest))


def _pair_required_m(
    pos_m: np.ndarray, vel_m_s: np.ndarray, i: int, j: int, p: SafetyParams, last_cmd_m_s: np.ndarray | None = None
) -> float:
    """min_separation plus the distance the pair needs to brake from its worst-case closing speed.

    A copter tracks the last command it got until the new one arrives (command latency, and the velocity
    loop's lag), so each drone's velocity is taken as the worse, for this pair, of its measured velocity and
    the command it was last sent."""
    r = pos_m[i] - pos_m[j]
    d = float(np.hypot(*r))
    n = r / d if d > 1e-9 else np.zeros(2)
    cand_i = [vel_m_s[i]] if last_cmd_m_s is None else [vel_m_s[i], last_cmd_m_s[i]]
    cand_j = [vel_m_s[j]] if last_cmd_m_s is None else [vel_m_s[j], last_cmd_m_s[j]]
    closing_m_s = max(0.0, max(-float(np.dot(u, n)) for u in cand_i) + max(float(np.dot(u, n)) for u in cand_j))
    # Without this margin a head-on pair at 2 m/s each ends up ~0.85 m apart with min_separation_m = 1 (see the
    # closed-loop tests in tests/fly/test_safety.py).
    return p.min_separation_m + _brake_m(closing_m_s, p)


def _brake_m(closing_m_s: float, p: SafetyParams) -> float:
    """Distance a pair closing at ``closing_m_s`` covers before it has stopped: the stop command may take
    ``command_latency_s`` to arrive, the velocity loop lags (about closing * tau), then decelerates at most at
    max_accel (closing^2 / 2a; one drone's worth, although both brake)."""
    return closing_m_s * (p.command_latency_s + p.time_constant_s) + closing_m_s**2 / (2.0 * p.max_accel_m_s2)


def _pair_violates(r0: np.ndarray, w: np.ndarray, required_m: float, horizon_s: float, p: SafetyParams) -> bool:
    """The pair is closing in (``r0 . w < 0``) and is, or during the horizon comes, closer than it could still
    stop from: ``required_m`` (min separation plus braking from the velocities it already has), raised to
    min separation plus braking from the commanded closing speed ``-w . r0/|r0|``.

    A pair that is not closing in never violates, so moving apart (or sideways) is always allowed. The
    closing test is an exact sign, with no tolerance: a tolerance on distances made the rule non-monotone at
    the boundary (found by the property test)."""
    dot = float(r0[0] * w[0] + r0[1] * w[1])
    if not dot < 0.0:
        return False
    d_now = float(np.hypot(*r0))
    closing_cmd = -dot / max(d_now, 1e-12)
    req = max(required_m, p.min_separation_m + _brake_m(closing_cmd, p))
    if d_now < req:
        return True
    return float(segment_min_distance(r0, w, horizon_s)) < req


def _pair_scale(r0: np.ndarray, w: np.ndarray, required_m: float, horizon_s: float, p: SafetyParams) -> float:
    """Largest s in [0, 1] such that the pair moving at ``s * w`` does not violate (bisection; violation is
    monotone in s: a larger s only lengthens the same path and raises the commanded closing speed)."""
    if not _pair_violates(r0, w, required_m, horizon_s, p):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _pair_violates(r0, w * mid, required_m, horizon_s, p):
            hi = mid
        else:
            lo = mid
    return lo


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

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (A, 2). Returns the shielded commands (A, 2) and the trips.
    """
    a = pos_m.shape[0]
    cmd = np.array(cmd_m_s, dtype=np.float64, copy=True)
    horizon_s = p.control_period_s if horizon_s is None else max(horizon_s, p.control_period_s)
    required = {
        (i, j): _pair_required_m(pos_m, vel_m_s, i, j, p, last_cmd_m_s) for i in range(a) for j in range(i + 1, a)
    }
    trips: list[Trip] = []
    slowed: dict[tuple[int, int], float] = {}
    for _ in range(3):
        scale = np.ones(a)
        for (i, j), req in required.items():
            s = _pair_scale(pos_m[i] - pos_m[j], cmd[i] - cmd[j], req, horizon_s, p)
            if s < 1.0:
                scale[i] = min(scale[i], s)
                scale[j] = min(scale[j], s)
                slowed[(i, j)] = min(slowed.get((i, j), 1.0), s)
        if np.all(scale >= 1.0):
            break
        cmd *= scale[:, None]
    # Stopping one drone can make another pair (one that was following it) violate, so repeat to a fixed
    # point; every pass zeroes at least one more drone, so this ends within A passes.
    stopped: set[tuple[int, int]] = set()
    changed = True
    while changed:
        changed = False
        for (i, j), req in required.items():
            if _pair_violates(pos_m[i] - pos_m[j], cmd[i] - cmd[j], req, horizon_s, p):
                cmd[i] = 0.0
                cmd[j] = 0.0
                stopped.add((i, j))
                changed = True
    for (i, j), s in sorted(slowed.items()):
        d = float(np.hypot(*(pos_m[i] - pos_m[j])))
        what = "stopped" if (i, j) in stopped or s <= 1e-6 else f"slowed to {s:.2f}x"
        trips.append(
            Trip(
                "separation",
                f"uav_{i}-uav_{j} {d:.2f} m apart, predicted inside {required[(i, j)]:.2f} m within "
                f"{horizon_s:.2f} s: {what}",
                (i, j),
            )
        )
    for i, j in sorted(stopped - set(slowed)):
        trips.append(Trip("separation", f"uav_{i}-uav_{j} stopped (final check)", (i, j)))
    return cmd, tuple(trips)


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
    trips = tuple(
        Trip("geofence", f"uav_{i} would leave the fence (margin {p.fence_margin_m:g} m): outward command removed", (int(i),))
        for i in np.flatnonzero((out_lo | out_hi).any(axis=-1))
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
                                last_cmd_m_s=np.zeros((a, 2)))
                return Verdict(Action.HOLD, np.zeros((a, 2)), tuple(trips), False, dropped=(k,)), state
            trips.append(
                Trip("telemetry" if not lost.any() else "link",
                     f"no recovery within hold_grace_s={p.hold_grace_s:g} s: landing all", (), Action.LAND)
            )
            return _end(state, Action.LAND, tuple(trips), True, a)
        return Verdict(Action.HOLD, np.zeros((a, 2)), tuple(trips), False), replace(state, last_cmd_m_s=np.zeros((a, 2)))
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
                replace(state, last_cmd_m_s=np.zeros((a, 2))))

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
    cmd, gt = geofence_shield(pos, cmd, p, horizon_s, vel)
    trips.extend(gt)
    if state.fall_zones_m:
        cmd, ft = fall_zone_shield(pos, vel, cmd, np.asarray(state.fall_zones_m), p, horizon_s, gone)
        trips.extend(ft)
    cmd, st = separation_shield(pos, vel, cmd, p, horizon_s, last)
    trips.extend(st)
    cmd[gone] = 0.0
    # The shields only ever shrink commands, but re-clamp so the bound holds by construction.
    cmd = clamp_speed(cmd, p.max_speed_m_s)
    return Verdict(Action.FLY, cmd, tuple(trips)), replace(state, last_cmd_m_s=cmd.copy())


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
