"""The flight runtime: preflight, take off, fly to the starts, run the policy through the safety monitor, hold,
land. Async, at the vehicle edge; every decision about safety is ``swarmctl.safety.rules``'s.

Shape of a flight (``fly``)::

    try:
        async with TaskGroup():            # the flying: control loop (+ operator command listener)
            takeoff -> fly_to(starts) -> control loop -> hold
    finally:                               # outside the task group: always runs
        land (or RTL) every drone, wait until they are down

Ctrl-C and SIGTERM cancel the flying task (the ``finally`` lands). A policy that raises, or proposes non-finite
or misshaped actions, is a fault the safety monitor answers with LAND (``evaluate(policy_fault=...)``): none of
its commands is sent. Any other exception out of a control step ends the flight the same way: the drones land,
the summary says ``outcome: fault`` and the error is a ``FlightAborted`` (exit 4) whose message names the
exception; its traceback is in the flight log. No exception but a ``SwarmctlError`` leaves ``fly``.

The ``Watchdog`` thread watches the control loop's heartbeat; when it stalls (a hung policy, a blocked event
loop) it zeroes every setpoint through the blocking MAVSDK calls, and lands after ``hold_grace_s`` if the loop
does not come back. MAVSDK re-sends the last setpoint at 20 Hz, so without this a hung controller would keep a
copter flying its last velocity.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import itertools
import math
import signal
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.errors import (
    FlightAborted,
    Interrupted,
    MissionError,
    SwarmctlError,
    VehicleError,
)
from swarmctl.mission.sequence import FormationSequence
from swarmctl.safety.deadlock import StallTracker, shielded_drones
from swarmctl.safety.rules import (
    OPERATOR_KINDS,
    Action,
    MonitorState,
    SafetyParams,
    evaluate,
    fence_breaches,
    min_separation_m,
    shield_horizon_s,
)
from swarmctl.safety.shielded import counts_as_intervention
from swarmctl.safety.watchdog import Watchdog, stall_timeout_wall_s
from swarmctl.telemetry.flightlog import FlightLog
from swarmctl.telemetry.sink import NullSink, TelemetrySink
from swarmctl.vehicles.swarm import Swarm, rms

if TYPE_CHECKING:
    from swarmctl.mission import Mission
    from swarmctl.safety.rules import SwarmSnapshot, Verdict
    from swarmctl.vehicles.link import VehicleLink

DISARM_WAIT_WALL_S = 5.0
"""After landing, how long (wall seconds) a flight that publishes telemetry waits for the drones to disarm."""

PolicyFn = Callable[..., np.ndarray]
"""``act(pos_m (A, 2), vel_m_s (A, 2))`` -> normalized actions (A, 2) in [-1, 1]; with ``LoadedPolicy.last_command``
also the last commands sent, ``act(pos_m, vel_m_s, last_cmd (A, 2))``."""


# --------------------------------------------------------------------------------------------------- policies
@dataclass
class LoadedPolicy:
    """A policy ready for the control loop, and a label for logs."""

    act: PolicyFn
    label: str
    observation_mode: str | None = None
    last_command: bool = False
    """The policy also takes the last commands sent (``mission.observation_last_command``): ``act(pos, vel,
    last_cmd)`` with ``last_cmd`` (A, 2) normalized as actions, what the safety monitor let through."""
    takes_targets: bool = False
    """The policy takes the current targets, ``act(..., targets_m=(A, 2))`` (``ResolvedPolicy.for_flight``'s do), so
    it can fly a formation sequence; one without flies the mission's first formation only."""
    any_count: bool = False
    """The policy flies any number of drones (the built-in controllers, the shared deep-sets actor), so it can
    re-form without a lost drone (``safety.on_drone_lost: reform``); a fixed-size joint MLP cannot."""
    classical: bool = False
    """The policy is a classical built-in controller (greedy, orca): its avoidance is designed, not trained, so a
    deadlock it flies into is the mission's geometry (move the starts or targets), not a policy to train further."""


def check_reform_policy(mission: Mission, policy: LoadedPolicy) -> None:
    """Refuse ``safety.on_drone_lost: reform`` with a policy that cannot fly fewer drones than it was built for.

    Raises:
        MissionError: the mission asks to re-form and the policy is a fixed-size one (a trained joint MLP).
    """
    if mission.safety.on_drone_lost == "reform" and not policy.any_count:
        raise MissionError(
            f"mission {mission.name!r} says safety.on_drone_lost: reform, but {policy.label} is built for exactly "
            f"{mission.n_drones} drones and cannot fly the {mission.n_drones - 1} left after losing one",
            hint="fly a policy that flies any number of drones (greedy, orca, or a shared one trained with "
                 "training.network: deepsets), or set safety.on_drone_lost: land")


# --------------------------------------------------------------------------------------------------- preflight
@dataclass
class CheckRow:
    drone: str
    check: str
    value: str
    status: str  # ok | warn | fail


@dataclass
class Preflight:
    rows: list[CheckRow]
    param_family: list[str]

    @property
    def ok(self) -> bool:
        return all(r.status != "fail" for r in self.rows)

    def failures(self) -> list[CheckRow]:
        return [r for r in self.rows if r.status == "fail"]


MAVSDK_GCS_SYSID = 245
"""The sysid MAVSDK's ground-station configuration sends heartbeats as."""


DISTANCE_TO_START = "distance to start"
"""The preflight check a drone fails when it is not at its mission start (``fly`` names the flags that fix it)."""


async def preflight(swarm: Swarm, start_tolerance_m: float = 2.0, max_guid_timeout_s: float = 3.0,
                    require_gcs_failsafe: bool = False, *, return_to_start: bool = False) -> Preflight:
    """Per drone: connected, armable, GPS fix, battery, distance to its mission start, and the parameters
    swarmctl relies on (GUID_TIMEOUT, fence, GCS failsafe), reading either parameter family (4.5 or 4.7).

    With ``return_to_start`` a drone farther than ``start_tolerance_m`` from its start passes as long as it is
    inside the geofence: the flight takes off where it is and flies it back (``Swarm.fly_to``, layered).
    ``require_gcs_failsafe`` (onboard agents: the companion computer is the GCS, and if it dies only the
    autopilot's lost-link failsafe stops the drone) makes an off or missing ``FS_GCS_ENABLE`` a failure, not a
    warning."""
    mission = swarm.mission
    snap, _ = swarm.state()
    outside = fence_breaches(snap.pos_m, SafetyParams.from_mission(mission))
    rows: list[CheckRow] = []
    families: list[str] = []

    async def params(link: VehicleLink) -> dict[str, float | None]:
        names = ["MAV_SYSID", "SYSID_THISMAV", "MAV_GCS_SYSID", "SYSID_MYGCS", "GUID_TIMEOUT", "FENCE_ENABLE",
                 "FS_GCS_ENABLE", *(["FS_GCS_TIMEOUT"] if require_gcs_failsafe else [])]
        # One at a time per vehicle: concurrent reads on one system came back with wrong values (mavsdk 4.1
        # against the surrogate: MAV_SYSID read as 0), so only different vehicles are read in parallel.
        return {n: await link.get_param(n) for n in names}

    all_params = await asyncio.gather(*(params(link) for link in swarm.links))
    for k, link in enumerate(swarm.links):
        i = link.drone_id  # the mission's index: a swarm of one onboard agent holds drone i only
        s = link.snapshot()
        name = f"uav_{i}"
        p = all_params[k]
        rows.append(CheckRow(name, "connected", link.url, "ok" if s.connected else "fail"))
        rows.append(CheckRow(name, "armable", str(s.health.get("armable", False)), "ok" if s.health.get("armable") else "fail"))
        fix_ok = s.gps_fix in ("FIX_3D", "FIX_DGPS", "RTK_FLOAT", "RTK_FIXED")
        rows.append(CheckRow(name, "GPS fix", f"{s.gps_fix} ({s.num_satellites} sats)", "ok" if fix_ok else "fail"))
        if math.isfinite(s.battery_percent):
            pct = s.battery_percent * (100.0 if s.battery_percent <= 1.0 else 1.0)
            rows.append(CheckRow(name, "battery", f"{pct:.0f} %", "ok" if pct >= 30 else "fail"))
        else:
            rows.append(CheckRow(name, "battery", "not reported", "warn"))
        d = float(np.linalg.norm(snap.pos_m[k] - mission.starts_m[i]))
        if d <= start_tolerance_m:
            rows.append(CheckRow(name, DISTANCE_TO_START, f"{d:.2f} m (max {start_tolerance_m:g})", "ok"))
        elif return_to_start and not outside[k]:
            rows.append(CheckRow(name, DISTANCE_TO_START, f"{d:.2f} m: flies back to its start first", "ok"))
        elif return_to_start:
            rows.append(CheckRow(name, DISTANCE_TO_START, f"{d:.2f} m, outside the geofence: cannot fly back", "fail"))
        else:
            rows.append(CheckRow(name, DISTANCE_TO_START, f"{d:.2f} m (max {start_tolerance_m:g})", "fail"))
        if p["MAV_SYSID"] is not None:
            fam, gcs = "4.7+", p["MAV_GCS_SYSID"]
        elif p["SYSID_THISMAV"] is not None:
            fam, gcs = "4.5/4.6", p["SYSID_MYGCS"]
        else:
            fam, gcs = "unknown (no MAV_SYSID or SYSID_THISMAV)", None
        families.append(fam)
        rows.append(CheckRow(name, "param family", fam, "warn" if fam.startswith("unknown") else "ok"))
        hb_sysid = await link.heartbeat_sysid()
        rows.append(CheckRow(name, "sysid (heartbeat)", str(hb_sysid), "ok" if hb_sysid == i + 1 else "fail"))
        gt = p["GUID_TIMEOUT"]
        rows.append(CheckRow(name, "GUID_TIMEOUT", "missing" if gt is None else f"{gt:g} s",
                             "warn" if gt is None else ("ok" if gt <= max_guid_timeout_s else "fail")))
        fe = p["FENCE_ENABLE"]
        rows.append(CheckRow(name, "FENCE_ENABLE", "missing" if fe is None else f"{fe:g}",
                             "ok" if fe else "warn"))
        fs = p["FS_GCS_ENABLE"]
        if fs is None:
            rows.append(CheckRow(name, "FS_GCS_ENABLE", "missing", "fail" if require_gcs_failsafe else "warn"))
        elif fs and gcs is not None and int(gcs) != MAVSDK_GCS_SYSID:
            rows.append(CheckRow(name, "FS_GCS_ENABLE", f"{fs:g} but GCS sysid {gcs:g} != swarmctl's {MAVSDK_GCS_SYSID}",
                                 "fail"))
        else:
            rows.append(CheckRow(name, "FS_GCS_ENABLE", f"{fs:g}",
                                 "ok" if fs else ("fail" if require_gcs_failsafe else "warn")))
        if require_gcs_failsafe:  # how long the autopilot flies on after the agent died (vehicle seconds)
            ft = p["FS_GCS_TIMEOUT"]
            rows.append(CheckRow(name, "FS_GCS_TIMEOUT", "missing: this firmware has none" if ft is None
                                 else f"{ft:g} s", "warn" if ft is None else "ok"))
    return Preflight(rows, families)


# --------------------------------------------------------------------------------------------------- the flight
@dataclass
class FlyOptions:
    hold_s: float = 10.0
    end: str = "land"  # land | rtl
    max_steps: int = 200
    land_timeout_s: float = 90.0
    watchdog_timeout_wall_s: float | None = None
    """None: three control periods of vehicle time in wall seconds, at least ``WATCHDOG_MIN_WALL_S``."""


@dataclass
class FlightResult:
    outcome: str = "failed"  # formed | aborted | failed | fault
    formation_reached: bool = False
    time_to_formation_s: float | None = None
    steps: int = 0
    min_separation_m: float = math.inf
    final_rms_error_m: float = math.nan
    landed: bool = False
    landed_per_drone: list[bool] = field(default_factory=list)
    log: str = ""
    trips: list[str] = field(default_factory=list)
    """Reasons of the trips that ended or held the flight (shield interventions are only in the log)."""
    shield_interventions: int = 0
    deadlock: str | None = None
    """Set when the shields held drones still with no progress for ``swarmctl.safety.deadlock.DEADLOCK_S`` or
    longer before the formation was reached, in plain words (``the separation shield held uav_1 and uav_2 for
    50.1 s with no progress``)."""
    error: SwarmctlError | None = None
    interrupted: str | None = None
    policy_ms_per_step: dict[str, float] = field(default_factory=dict)
    trajectory_m: list = field(default_factory=list)
    lost_drones: list[int] = field(default_factory=list)
    """Drones dropped in flight (``safety.on_drone_lost: reform``); the others re-formed without them."""

    def summary(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome,
            "formation_reached": self.formation_reached,
            "time_to_formation_s": self.time_to_formation_s,
            "steps": self.steps,
            "min_separation_m": None if not math.isfinite(self.min_separation_m) else round(self.min_separation_m, 4),
            "final_rms_error_m": None if not math.isfinite(self.final_rms_error_m) else round(self.final_rms_error_m, 4),
            "landed": self.landed,
            "landed_per_drone": self.landed_per_drone,
            "log": self.log,
            "trips": self.trips,
            "shield_interventions": self.shield_interventions,
            "deadlock": self.deadlock,
            "interrupted": self.interrupted,
            "error": None if self.error is None else str(self.error),
            "exit_code": self.exit_code,
            "policy_ms_per_step": self.policy_ms_per_step,
            "lost_drones": self.lost_drones,
        }

    @property
    def exit_code(self) -> int:
        if self.error is not None:
            return self.error.exit_code
        return 0 if self.outcome == "formed" else 1


class Flight:
    """One flight's mutable state; ``fly`` is the entry point.

    The steps a flight takes on its vehicles are methods (``to_starts``, ``observe``, ``_apply``, ``_hold``,
    ``_hold_at``, ``before_policy``), so an onboard agent (``swarmctl.agent``) flies the same loop, monitor and
    landing on its one drone, seeing its peers through MQTT."""

    def __init__(self, swarm: Swarm, policy: LoadedPolicy, opts: FlyOptions, log: FlightLog, sink: TelemetrySink,
                 operator: asyncio.Queue | None, eval_command: str | None = None) -> None:
        self.swarm = swarm
        self.mission = swarm.mission
        self.own_ids = [link.drone_id for link in swarm.links]
        """The mission's drones this flight commands (all of them on the ground; one for an onboard agent)."""
        self.policy = policy
        self.opts = opts
        self.log = log
        self.sink = sink
        self.operator = operator
        self.clock = swarm.clock
        self.params = SafetyParams.from_mission(self.mission)
        self.state = MonitorState()
        self.result = FlightResult(log=str(log.path))
        self.threshold_m = float(self.mission.final_threshold_m)
        self.sequence = FormationSequence.for_mission(self.mission)
        """The formation being flown and its targets (``swarmctl.mission.sequence``): one, or a sequence."""
        if self.mission.is_sequence and not policy.takes_targets:
            raise MissionError(
                f"mission {self.mission.name!r} flies {self.sequence.num_phases} formations, but policy "
                f"{policy.label} cannot be given new targets",
                hint="load the policy with swarmctl.pipeline.policy.resolve_policy(...).for_flight()")
        check_reform_policy(self.mission, policy)
        if self.mission.is_sequence or self.mission.safety.on_drone_lost == "reform":
            import scipy.optimize  # noqa: F401  the assignment's (about 1 s): now, not mid-flight under the watchdog
        self.dropped: list[int] = []
        """Drones dropped from the formation (``safety.on_drone_lost: reform``): landing, never commanded again."""
        self._drop_tasks: list[asyncio.Future] = []
        self.t0 = self.clock.now_s()
        wd_s = opts.watchdog_timeout_wall_s
        if wd_s is None:
            wd_s = stall_timeout_wall_s(self.mission.control_period_s, self.clock.wall_s)
        self.watchdog = Watchdog(wd_s, self.clock.wall_s(self.params.hold_grace_s),
                                 on_stall=self._watchdog_hold, on_grace=self._watchdog_land)
        self.policy_ms: list[float] = []
        self.flight_id = f"{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}-{uuid.uuid4().hex[:6]}"
        """Published with every swarm status: a monitor drops the flight before's state when it changes."""
        self.phase = "takeoff"
        """takeoff, transit, control, hold, land, landed: published with every swarm status."""
        self.step: int | None = None
        """Control steps run so far (None before the policy starts)."""
        self._last_sent_m_s = np.zeros((self.mission.n_drones, 2))  # every drone's, as the monitor let it through
        self._hold_broken = False
        self._hold_keys: set[tuple[str, tuple[int, ...]]] = set()
        self.stalls = StallTracker(1, self.mission.n_drones)
        self.eval_command = eval_command

    def t(self) -> float:
        return self.clock.now_s() - self.t0

    @property
    def targets(self) -> np.ndarray:
        """Every drone's current target, (A, 2): the formation being flown (``self.sequence``)."""
        return self.sequence.targets_m[0]

    @property
    def formation(self) -> int:
        """Index of the formation being flown (0 for a single formation)."""
        return int(self.sequence.phase[0])

    def _watchdog_hold(self) -> None:
        errors = self.swarm.emergency_hold_blocking()
        self.log.event(self.t(), "trip", f"watchdog: {self.watchdog.tripped}", errors=errors)

    def _watchdog_land(self) -> None:
        errors = self.swarm.emergency_land_blocking()
        self.log.event(self.t(), "trip", f"watchdog: {self.watchdog.tripped}", errors=errors)

    def _operator_commands(self) -> tuple[str, ...]:
        if self.operator is None:
            return ()
        out = []
        while True:
            try:
                cmd = self.operator.get_nowait()
            except asyncio.QueueEmpty:
                break
            kind = getattr(cmd, "kind", cmd)
            if str(kind) not in OPERATOR_KINDS:  # e.g. an agents' `start`: not for the safety monitor
                self.log.event(self.t(), "operator", f"operator command {kind} ignored: not a flight command")
                continue
            out.append(str(kind))
            self.log.event(self.t(), "operator", f"operator command {kind}")
        return tuple(out)

    async def _wait_until(self, deadline_s: float) -> None:
        delay = self.clock.wall_s(deadline_s - self.clock.now_s())
        if delay > 0:
            await asyncio.sleep(delay)

    def _record(self, step: int, phase: str, snap: SwarmSnapshot, alt: np.ndarray, proposed: np.ndarray,
                verdict: Verdict) -> float:
        dist = np.linalg.norm(snap.pos_m - self.targets, axis=-1)
        sep = min_separation_m(snap.pos_m)
        if np.isfinite(sep):
            self.result.min_separation_m = min(self.result.min_separation_m, sep)
        err = rms(dist)
        ages = self.clock.now_s() - snap.stamp_s
        self.log.step(
            t_s=self.t(), step=step, phase=phase, pos_m=snap.pos_m, vel_m_s=snap.vel_m_s, alt_m=alt,
            proposed_m_s=proposed, cmd_m_s=verdict.cmd_m_s, verdict=verdict.to_json(), dist_m=dist,
            formation_error_m=err, min_separation_m=sep, telemetry_age_s=ages, formation=self.formation,
        )
        self.result.trajectory_m.append(snap.pos_m.copy())
        self._publish_drone_states(snap, alt, ages)
        self.phase, self.step = ("hold" if phase == "hold" else "control"), step + 1
        self.sink.swarm_status({"time_s": self.t(), "formation_error_m": err, "min_separation_m": sep,
                                "verdict": verdict.to_json(), **self._flight_fields()})
        self.result.final_rms_error_m = err
        return float(dist.max()) if dist.size else math.inf

    def _publish_drone_states(self, snap: SwarmSnapshot, alt: np.ndarray, ages: np.ndarray) -> None:
        for i, link in enumerate(self.swarm.links):
            ls = link.snapshot()  # mode, armed, battery as the link last heard them (NaN battery: unknown -> null)
            self.sink.drone_state(i, {"time_s": self.t(), "pos_m": [*snap.pos_m[i], alt[i]], "vel_m_s": snap.vel_m_s[i],
                                      "mode": None if ls.flight_mode == "UNKNOWN" else ls.flight_mode,
                                      "armed": ls.armed if ls.connected else None, "battery": ls.battery_percent,
                                      "link_age_s": ages[i]})

    def _flight_fields(self) -> dict[str, Any]:
        return {"phase": self.phase, "step": self.step, "flight_id": self.flight_id, "formation": self.formation}

    async def publish_states(self) -> None:
        """Drone states through the whole flight (takeoff, transit, landing too), at the mission's telemetry rate;
        the sink rate-limits them together with the control loop's own. Outside the control loop (which
        publishes its own, with the monitor's verdict) a swarm status too, so a monitor sees the phase."""
        period_s = 1.0 / float(self.mission.telemetry.rate_hz)
        while True:
            await asyncio.sleep(period_s)
            snap, alt = self.swarm.state()
            self._publish_drone_states(snap, alt, self.clock.now_s() - snap.stamp_s)
            if self.phase not in ("control", "hold"):
                self._publish_phase_status(snap)

    def _publish_phase_status(self, snap: SwarmSnapshot) -> None:
        """A swarm status outside the control loop: where the drones are, no verdict (no monitor is deciding)."""
        self.sink.swarm_status({
            "time_s": self.t(), "formation_error_m": rms(np.linalg.norm(snap.pos_m - self.targets, axis=-1)),
            "min_separation_m": min_separation_m(snap.pos_m), "verdict": None, **self._flight_fields(),
        })

    def _enter(self, phase: str) -> None:
        """Enter a phase outside the control loop, and say so at once (the sink's rate limit permitting)."""
        self.phase = phase
        with contextlib.suppress(Exception):  # runs in landing too, which must never raise
            self._publish_phase_status(self.swarm.state()[0])

    async def wait_disarmed(self, timeout_wall_s: float) -> None:
        """After landing: give the drones ``timeout_wall_s`` to disarm (ArduCopter does once LAND is complete)
        while the state pump keeps publishing, then one telemetry period more, so the last state a monitor
        gets says what the vehicle says now, not 'armed' from the moment it touched down."""
        period_s = 1.0 / float(self.mission.telemetry.rate_hz)
        deadline = time.monotonic() + timeout_wall_s
        while time.monotonic() < deadline:
            links = [link.snapshot() for link in self.swarm.links]
            if not any(s.armed and s.connected for s in links):
                break
            await asyncio.sleep(min(period_s, 0.1))
        await asyncio.sleep(2.0 * period_s)

    def observe(self) -> tuple[SwarmSnapshot, np.ndarray]:
        """What the monitor and the policy see this step: every drone of the mission (and altitudes)."""
        return self.swarm.state()

    async def _apply(self, verdict: Verdict) -> None:
        if verdict.action == Action.FLY:
            self._last_sent_m_s = np.array(verdict.cmd_m_s, dtype=np.float64)
            await self.swarm.send_velocities(verdict.cmd_m_s[self.own_ids], skip=self.dropped)
        elif verdict.action == Action.HOLD:
            self._last_sent_m_s = np.zeros_like(self._last_sent_m_s)
            await self._hold()

    async def _hold(self) -> None:
        """Zero velocity on every drone this flight commands (but a dropped one, landing)."""
        await self.swarm.hold_all(skip=self.dropped)

    async def _hold_at(self, xy_m: np.ndarray) -> None:
        """Position targets at ``xy_m`` (every drone of the mission, (A, 2)) for the drones this flight commands."""
        await self.swarm.hold_at(xy_m[self.own_ids], skip=self.dropped)

    async def _reform(self, verdict: Verdict, snap: SwarmSnapshot) -> None:
        """The monitor dropped a lost drone (``safety.on_drone_lost: reform``): land it (a drone that does not
        answer is left to its own failsafe), and give the others the formation for the drones left, clear of its
        fall zone. No room for them: the flight ends (every drone lands)."""
        r = float(self.mission.safety.fall_zone_m)
        for i, centre in zip(verdict.dropped, self.state.fall_zones_m, strict=False):
            self.dropped.append(i)
            self.result.lost_drones.append(i)
            # In the background: a dead drone's LAND waits for its timeout, and the control loop must not.
            task = asyncio.ensure_future(self.swarm.land_one(i))
            task.add_done_callback(functools.partial(self._landed_one, i))
            self._drop_tasks.append(task)
            self.log.event(self.t(), "reform", f"uav_{i} lost: landing it (if it does not answer, its own failsafe "
                           f"decides); the other {self.mission.n_drones - len(self.dropped)} re-form, its fall zone "
                           f"({centre[0]:.2f}, {centre[1]:.2f}) r {r:g} m kept clear",
                           drone=i, fall_zone_m=[centre[0], centre[1], r])
            if not self.sequence.reform(0, i, np.nan_to_num(snap.pos_m), np.asarray(centre), r):
                raise FlightAborted(
                    f"uav_{i} lost, and formation {self.formation} has no room for the other drones clear of its "
                    f"{r:g} m fall zone: landing all",
                    hint="a smaller safety.fall_zone_m, or a formation with spare room, lets the others re-form")
            self._change_formation(f"re-formed without uav_{i}")
        self.result.formation_reached = False
        self.result.time_to_formation_s = None

    def _landed_one(self, i: int, task: asyncio.Future) -> None:
        """Log how a dropped drone's LAND went (``_reform``'s background task)."""
        if task.cancelled() or task.exception() is not None:
            errors = [f"LAND not sent: {'cancelled' if task.cancelled() else task.exception()}"]
        else:
            errors = task.result()
        self.log.event(self.t(), "land", f"uav_{i} (lost): " + ("; ".join(errors) if errors else "LAND accepted"),
                       drone=i, errors=errors)

    async def to_starts(self) -> None:
        """Take off and fly to the mission's starts (layered)."""
        self._enter("takeoff")
        self.log.event(self.t(), "takeoff", f"arming and taking off to {self.mission.altitude_m:g} m")
        await self.swarm.takeoff()
        self._enter("transit")
        starts = np.asarray(self.mission.starts_m, dtype=np.float64)[self.own_ids]
        away_m = float(np.nan_to_num(np.linalg.norm(self.swarm.state()[0].pos_m - starts, axis=-1),
                                     nan=math.inf).max())
        self.log.event(self.t(), "transit", f"flying to the starts (layered), the farthest {away_m:.2f} m away")
        await self.swarm.fly_to(starts)
        self.log.event(self.t(), "starts", "at the starts; policy on")

    async def before_policy(self) -> bool:
        """Called at the starts, before the policy's first step; False ends the flight there (``result`` says
        why). A ground flight starts at once."""
        return True

    def _note_hold_trips(self, verdict: Verdict) -> None:
        """One summary line (result and log) per (monitor, drones) while a hold lasts; every step's numbers are
        in the log's step records."""
        for trip in verdict.trips:
            key = (trip.monitor, trip.drone_ids)
            if key not in self._hold_keys:
                self._hold_keys.add(key)
                self.result.trips.append(f"{trip.monitor}: {trip.reason}")
                self.log.event(self.t(), "hold", f"{trip.monitor}: {trip.reason}")

    def _end_by_verdict(self, verdict: Verdict) -> None:
        reasons = verdict.reasons
        self.result.trips.extend(reasons)
        for r in reasons:
            self.log.event(self.t(), "trip", r)
        if any(t.monitor == "policy" for t in verdict.trips):
            self.result.outcome = "fault"
            self.result.error = FlightAborted(
                "; ".join(reasons), hint=f"nothing of the faulty step was sent; the flight log has every step and "
                f"any traceback: {self.log.path}. Fix or retrain the policy (an earlier checkpoint may be sound)")
        elif verdict.aborted:
            self.result.outcome = "aborted"
            self.result.error = FlightAborted("; ".join(reasons) or "safety monitor ended the flight",
                                              hint=f"the flight log has every step: {self.log.path}")
        elif self.result.formation_reached:
            # An operator land/RTL during the hold: the formation was reached, the flight ends as planned, early.
            self.result.outcome = "formed"
        else:
            self.result.outcome = "failed"
            self.result.error = SwarmctlError(
                "; ".join(reasons) + " before the formation was reached",
                hint=f"the drones landed (or returned); the flight log has every step: {self.log.path}")

    def _propose(self, step: int, snap: SwarmSnapshot) -> tuple[np.ndarray, str | None]:
        """The policy's commands (m/s), or zeros and the reason it gave none (it raised, or proposed non-finite
        or misshaped actions): the safety monitor lands on such a fault."""
        a = snap.pos_m.shape[0]
        zeros = np.zeros((a, 2))
        # What the policy sees is finite (a missing sample reads as zero), so a NaN out of it is its own.
        pos, vel = np.nan_to_num(snap.pos_m), np.nan_to_num(snap.vel_m_s)
        if self.dropped:  # a dropped drone: at rest where it was lost (an obstacle; its own command is never sent)
            pos[self.dropped] = np.asarray(self.state.fall_zones_m, dtype=np.float64)
            vel[self.dropped] = 0.0
        c0 = time.perf_counter()
        args: tuple[np.ndarray, ...] = (pos, vel)
        if self.policy.last_command:
            args = (pos, vel, self._last_sent_m_s / self.mission.dynamics.max_speed_m_s)
        kwargs = {"targets_m": self.targets.copy()} if self.policy.takes_targets else {}
        try:
            actions = np.asarray(self.policy.act(*args, **kwargs), dtype=np.float64)
        except Exception as err:  # a policy is user code; whatever it raises, the monitor lands
            self.log.event(self.t(), "error", f"policy raised at step {step}", traceback=traceback.format_exc())
            return zeros, f"{self.policy.label} raised {type(err).__name__} at step {step}: {str(err)[:200]}"
        finally:
            self.policy_ms.append((time.perf_counter() - c0) * 1e3)
        if actions.shape != (a, 2):
            return zeros, (f"{self.policy.label} returned actions of shape {actions.shape} at step {step}, "
                           f"expected {(a, 2)}")
        bad = ~np.isfinite(actions).all(axis=-1)
        if bad.any():
            names = ", ".join(f"uav_{i}" for i in np.flatnonzero(bad))
            return zeros, f"{self.policy.label} proposed non-finite actions for {names} at step {step}"
        return np.clip(actions, -1.0, 1.0) * self.mission.dynamics.max_speed_m_s, None

    async def control(self) -> None:
        """Take off, fly to the starts, run the policy until the formation is reached, hold."""
        await self.to_starts()
        if not await self.before_policy():
            return
        self.phase, self.step = "control", 0
        period = float(self.mission.control_period_s)
        self.watchdog.beat()
        t_policy0 = self.clock.now_s()
        next_s = t_policy0
        held_since: float | None = None
        streak_t0_s = t_policy0
        final_hold_s = max(self.opts.hold_s, self.mission.phase_hold_s[-1])
        last_step_s = period
        prev_now: float | None = None
        for step in itertools.count():
            self.watchdog.beat()
            if self.watchdog.tripped:
                raise FlightAborted(f"watchdog: {self.watchdog.tripped}")
            now = self.clock.now_s()
            if prev_now is not None:
                last_step_s = now - prev_now
            prev_now = now
            snap, alt = self.observe()
            holding = held_since is not None
            fault = None
            if holding:
                proposed = np.zeros_like(snap.pos_m)
            else:
                proposed, fault = self._propose(step, snap)
            # The shields predict over the time these commands will really be in force: a control loop that
            # ran late (a busy computer, or SITL at speedup) is expected to be late again.
            horizon_s = shield_horizon_s(self.params, last_step_s)
            verdict, self.state = evaluate(self.state, snap, proposed, now, self.params, self._operator_commands(),
                                           horizon_s, policy_fault=fault)
            if verdict.action == Action.FLY and counts_as_intervention([t.monitor for t in verdict.trips]):
                self.result.shield_interventions += 1  # geofence or separation; a speed clamp alone is not one
            elif verdict.action == Action.HOLD:
                self._note_hold_trips(verdict)
            if verdict.action == Action.FLY:
                self._hold_keys.clear()
            if verdict.dropped:
                await self._reform(verdict, snap)
                held_since, self._hold_broken, holding = None, False, False
            self._follow_stalls(snap, proposed, verdict, active=not holding)
            worst = self._record(step, "hold" if holding else "policy", snap, alt, proposed, verdict)
            self.result.steps = step + 1
            if verdict.ends_flight:
                self._end_by_verdict(verdict)
                if verdict.action == Action.RTL:
                    self.opts.end = "rtl"
                return
            if holding and verdict.action == Action.FLY:
                if verdict.trips or self._hold_broken:
                    # A shield fired while holding position (e.g. a drone drifting toward another): brake
                    # instead, and stay braking for the rest of the hold.
                    self._hold_broken = True
                    await self._hold()
            else:
                await self._apply(verdict)
                if holding:  # a monitor hold (zero velocity) replaced the position hold
                    self._hold_broken = True
            # The formation rule (training's: inside the threshold for formation_hold_steps in a row, counted only
            # on steps the monitor let fly) and the sequence's changes are the sequence's (mission/sequence.py).
            seq = self.sequence
            change = seq.update(snap.pos_m[None], now, np.array([not holding and verdict.action == Action.FLY]))
            if seq.streak[0] == 1:
                streak_t0_s = now
            if change.reached[0] and seq.complete[0]:
                self.result.formation_reached = True
                self.result.time_to_formation_s = round(streak_t0_s - t_policy0, 3)
                self.log.event(self.t(), "formed", f"every drone within {self.threshold_m:g} m of its target; "
                               f"holding that position {final_hold_s:g} s", formation=self.formation)
                held_since = self.clock.now_s()
                self.phase = "hold"
                await self._hold_at(np.nan_to_num(snap.pos_m))
            elif change.reached[0] and not change.advanced[0]:  # a formation of the sequence, not the last
                self.log.event(self.t(), "formation reached",
                               f"formation {self.formation} reached; holding it {self.mission.phase_hold_s[self.formation]:g} s",
                               formation=self.formation)
                held_since = self.clock.now_s()
                self.phase = "hold"
                await self._hold_at(np.nan_to_num(snap.pos_m))
            if change.advanced[0]:
                self._change_formation()
                held_since, self._hold_broken = None, False
                self.phase = "control"
            if (seq.complete[0] and holding and held_since is not None
                    and self.clock.now_s() - held_since >= final_hold_s):
                self.result.outcome = "formed"
                return
            if not holding and step + 1 >= self.opts.max_steps:
                self.result.outcome = "failed"
                self.result.error = self._not_formed_error(worst)
                return
            next_s += period
            if self.clock.now_s() > next_s + period:  # overran by more than a period: don't try to catch up
                self.log.event(self.t(), "overrun", f"control step {step} overran by {self.clock.now_s() - next_s:.3f} s")
                next_s = self.clock.now_s()
            await self._wait_until(next_s)

    def _change_formation(self, why: str = "") -> None:
        """Log (and, through the swarm status, publish) that the targets changed: the sequence moved on (or the
        formation was re-formed without a lost drone), and the targets assigned to each drone from where it was."""
        k = self.formation
        self.log.event(self.t(), "formation", f"formation {k} of {self.sequence.num_phases}: new targets "
                       f"({self.mission.phase_fields[k]}{', ' + why if why else ''})", formation=k,
                       targets_m=self.targets)

    def _follow_stalls(self, snap: SwarmSnapshot, proposed: np.ndarray, verdict: Verdict, *, active: bool) -> None:
        """Feed the deadlock rule (``swarmctl.safety.deadlock``): which drones the shields acted on this period."""
        sep, fence = shielded_drones(verdict, proposed, self.params.max_speed_m_s)
        err = rms(np.linalg.norm(np.nan_to_num(snap.pos_m) - self.targets, axis=-1))
        self.stalls.update(sep[None], fence[None], np.asarray([err]), np.asarray([active]))

    def _not_formed_error(self, worst_m: float) -> SwarmctlError:
        """Why the flight ended unformed, and what to do: a deadlock says so (more steps would not help);
        otherwise the policy was too slow."""
        what = (f"formation not reached within {self.opts.max_steps} control periods "
                f"(worst drone {worst_m:.2f} m from its target, threshold {self.threshold_m:g} m)")
        stalls = self.stalls.longest()
        period = float(self.mission.control_period_s)
        if not bool(stalls.deadlocked(period)[0]):
            return SwarmctlError(what, hint="raise --max-steps, or train the policy further")
        self.result.deadlock = stalls.describe(0, period)
        self.log.event(self.t(), "deadlock", self.result.deadlock)
        check = self.eval_command or f"swarmctl eval MISSION --policy {self.policy.label}"
        if self.policy.classical:
            todo = "move the mission's starts or targets so that no pair has to pass head-on"
        else:
            todo = (f"`{check} --compare greedy` compares the baseline (its swirl steers around a head-on pair) "
                    "from the same starts; fly --policy greedy, or train the policy further until eval says GO")
        if self.mission.safety.deadlock_breaker == "off":
            todo += ("; or set safety.deadlock_breaker: right_hand in the mission, so the monitor turns a held pair "
                     "round each other (docs/safety.md, \"The deadlock breaker\")")
        return SwarmctlError(
            f"{what}: {self.result.deadlock}, a deadlock, not a slow policy",
            hint=f"raising --max-steps will not help. `{check}` flies the same safety monitor on the surrogate "
                 f"and shows the deadlock; {todo}",
        )

    async def land(self) -> None:
        """Land (or RTL) every drone and wait for them (runs in ``finally``; never raises)."""
        self.watchdog.disarm()
        swarm = self.swarm
        for task in self._drop_tasks:  # a dropped drone's own LAND, still waiting on a drone that does not answer
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(task), timeout=self.clock.wall_s(self.opts.land_timeout_s))
        self._enter("land")
        what = "rtl" if self.opts.end == "rtl" else "land"
        self.log.event(self.t(), what, f"{what} all")
        try:
            errors = await (swarm.rtl_all() if what == "rtl" else swarm.land_all())
            for e in errors:
                self.log.event(self.t(), "error", e)
            landed = await swarm.wait_landed(self.opts.land_timeout_s)
        except SwarmctlError as err:  # a broken link must not stop the others from landing
            self.log.event(self.t(), "error", str(err))
            landed = swarm.landed()
        except Exception as err:  # a bug here must not hide the flight's own outcome: log it, report who is down
            self.log.event(self.t(), "error", f"landing: {type(err).__name__}: {err}",
                           traceback=traceback.format_exc())
            landed = swarm.landed()
        self.result.landed_per_drone = [bool(x) for x in landed]
        self.result.landed = bool(np.all(landed))
        self._enter("landed")
        self.log.event(self.t(), "landed", f"landed: {self.result.landed_per_drone}")
        lost = [i for i, ok in enumerate(landed) if not ok]
        if lost:
            # A drone nobody can confirm on the ground is never a success, whatever the formation did.
            live = swarm.responsive()
            reasons = [f"uav_{i}: not confirmed landed ("
                       + ("still reporting, not down" if live[i] else "link lost or telemetry stale")
                       + ("; lost in flight, the others re-formed without it" if i in self.dropped else "") + ")"
                       for i in lost]
            self.result.trips.extend(r for r in reasons if r not in self.result.trips)
            for r in reasons:
                self.log.event(self.t(), "trip", r)
            if self.result.error is None:
                self.result.error = VehicleError(
                    "; ".join(reasons), hint=f"check those drones now (sitl-status, or by eye); flight log {self.log.path}")


async def fly(
    swarm: Swarm,
    policy: LoadedPolicy,
    opts: FlyOptions,
    log: FlightLog,
    sink: TelemetrySink | None = None,
    operator: asyncio.Queue | None = None,
    header: dict[str, Any] | None = None,
    eval_command: str | None = None,
) -> FlightResult:
    """Fly one formation flight on ``swarm``; always lands (or RTLs) before returning.

    ``eval_command`` is the ``swarmctl eval ...`` command line that evaluates this mission and policy; the hint of
    a flight that ended in a deadlock (``swarmctl.safety.deadlock``) prints it.

    ``operator`` is an optional queue of accepted operator commands (``hold|resume|land|rtl|abort`` strings, or
    objects with a ``kind``). Returns the result; ``result.error`` holds the ``SwarmctlError`` that ended the
    flight (FlightAborted for a monitor trip, a policy fault or a bug in a control step, Interrupted for a
    signal, VehicleError for a broken link, a plain SwarmctlError for a formation not reached), which the CLI
    raises after printing the summary. ``result.outcome`` is ``formed``, ``failed``, ``aborted`` (a monitor,
    the watchdog, an operator abort, a signal) or ``fault`` (a policy fault, or a bug in a control step).
    """
    return await run_flight(Flight(swarm, policy, opts, log, sink or NullSink(), operator, eval_command), header)


async def run_flight(flight: Flight, header: dict[str, Any] | None = None) -> FlightResult:
    """Fly ``flight`` (``fly``'s body, for any ``Flight``): signals, the task group, landing in ``finally``,
    the summary. Always lands (or RTLs) before returning."""
    swarm, log = flight.swarm, flight.log
    m = swarm.mission
    log.header(
        mission=m.name, fingerprint=m.fingerprint(), agent_names=m.agent_names, starts_m=m.starts_m,
        targets_m=m.targets_m, threshold_m=m.final_threshold_m, min_separation_m=m.safety.min_separation_m,
        control_period_s=m.control_period_s, altitude_m=m.altitude_m, policy=flight.policy.label,
        speedup=swarm.clock.speedup, started_utc=datetime.now(UTC).isoformat(timespec="seconds"),
        geofence=m.geofence.as_array(), flight_id=flight.flight_id, formations=len(m.phases), **(header or {}),
    )
    loop = asyncio.get_running_loop()
    flight.watchdog.start()
    pump = None if isinstance(flight.sink, NullSink) else asyncio.ensure_future(flight.publish_states())
    task = asyncio.current_task()
    fly_task: asyncio.Task | None = None
    landing = False

    def on_signal(name: str) -> None:
        if landing:
            log.event(flight.t(), "signal", f"{name} while landing: ignored, landing continues")
            return
        flight.result.interrupted = name
        log.event(flight.t(), "signal", f"{name}: landing all")
        if fly_task is not None:
            fly_task.cancel()

    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, on_signal, sig.name)
            installed.append(sig)
    try:
        async with asyncio.TaskGroup() as tg:
            fly_task = tg.create_task(flight.control(), name="swarmctl-fly")
    except* SwarmctlError as group:
        err = group.exceptions[0]
        while isinstance(err, ExceptionGroup):  # a group nested in the task group's: report its first error
            err = err.exceptions[0]
        flight.result.error = err
        flight.result.outcome = "aborted" if isinstance(err, FlightAborted) else "failed"
        flight.result.trips.append(str(err))
        log.event(flight.t(), "error", f"{type(err).__name__}: {err}")
    except* Exception as group:
        # Not a user error: a bug, or a library raising what it should not. The drones still land (finally),
        # the summary still prints; the traceback goes to the flight log instead of the operator's terminal.
        bug = group.exceptions[0]
        while isinstance(bug, ExceptionGroup):
            bug = bug.exceptions[0]
        log.event(flight.t(), "error", f"control loop: {type(bug).__name__}: {bug}",
                  traceback="".join(traceback.format_exception(bug)))
        if flight.result.error is None:
            flight.result.outcome = "fault"
            flight.result.error = FlightAborted(
                f"control loop failed: {type(bug).__name__}: {str(bug)[:300]}; drones landed",
                hint=f"this is a bug; the traceback is in the flight log {log.path}. Please report it with that log")
            flight.result.trips.append(f"control loop: {type(bug).__name__}: {str(bug)[:300]}")
    finally:
        landing = True
        if task is not None and task.cancelling():
            task.uncancel()
        await asyncio.shield(flight.land())
        flight.watchdog.stop()
        if pump is not None:
            with contextlib.suppress(Exception):
                await asyncio.shield(flight.wait_disarmed(DISARM_WAIT_WALL_S))
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await pump
        for sig in installed:
            loop.remove_signal_handler(sig)
    if flight.result.interrupted:
        flight.result.outcome = "aborted"
        landed_note = "drones landed" if flight.result.landed else "NOT every drone confirmed landed (see trips)"
        flight.result.error = Interrupted(f"{flight.result.interrupted}: flight stopped, {landed_note}",
                                          hint=f"flight log: {log.path}")
    if flight.policy_ms:
        a = np.asarray(flight.policy_ms)
        flight.result.policy_ms_per_step = {"mean": round(float(a.mean()), 4), "p95": round(float(np.percentile(a, 95)), 4),
                                            "max": round(float(a.max()), 4)}
    if flight.result.error is not None and not isinstance(flight.result.error, (FlightAborted, Interrupted)):
        # A drone dropped by reform that nobody can confirm down keeps the exit code 3 (VehicleError), but the
        # others' formation was still flown: the outcome says so.
        reformed = flight.result.formation_reached and bool(flight.dropped) and flight.result.outcome == "formed"
        if isinstance(flight.result.error, VehicleError) and not reformed:
            flight.result.outcome = "failed"
    log.summary(flight.result.summary())
    log.close()
    return flight.result
