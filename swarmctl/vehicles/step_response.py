"""Velocity step tests on a connected swarm, recorded for ``swarmctl.sim.identify`` (``swarmctl sitl-identify``).

Every drone flies the same sequence of horizontal velocity steps at the same time (so the formation only
translates and no two drones get closer than they started), with a setpoint every control period, while a
recorder samples each drone's velocity: with its own vehicle time when the sitl-up status links are
available (``StepTestResult.timing``), else with the arrival stamp of the swarm's telemetry. The plan is a list of
(east, north) velocities in the mission frame, each held ``step_s`` vehicle seconds; the default one steps
each axis to +v, -v, 0, then to +v/2, -v/2, 0, so the drones end where they began, and the first sign of
each axis is chosen to keep the excursion inside the geofence.

Flight: take off (if needed), fly to the mission's start positions, hover, run the steps, hover, and land.
Landing (after a hold) is in a ``finally``: an error, a stale or lost link, a geofence exit or Ctrl-C all
end with the drones landing.

The step log (JSONL) records every setpoint and sample, so a test can be fitted again offline
(``swarmctl sitl-identify MISSION --from-log steps.jsonl``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, Self

import numpy as np

from swarmctl.errors import FlightAborted, MissionError, VehicleError
from swarmctl.safety.rules import SafetyParams
from swarmctl.sim.identify import StepRecord

if TYPE_CHECKING:
    from pymavlink.dialects.v20.ardupilotmega import MAVLink_message

    from swarmctl.mission import Mission
    from swarmctl.sitl.probe import VehicleSnapshot
    from swarmctl.vehicles.link import VehicleClock
    from swarmctl.vehicles.swarm import Swarm

LOG_FORMAT = "swarmctl-step-test/1"
GEOFENCE_MARGIN_M = 1.0
"""The planned excursion must stay this far inside the geofence."""


@dataclass(frozen=True)
class StepPlan:
    """The velocity steps every drone flies, in the mission frame.

    Shapes:
        steps_m_s: (S, 2) (east, north), each held ``step_s`` vehicle seconds.
    """

    steps_m_s: np.ndarray
    step_s: float
    control_period_s: float
    settle_s: float = 2.0
    """Hover before the first step (recorded: the fit starts from rest) and after the last."""

    @property
    def periods_per_step(self) -> int:
        return max(1, round(self.step_s / self.control_period_s))

    @property
    def duration_s(self) -> float:
        """Vehicle seconds of the recorded part (settle, steps, settle)."""
        return 2 * self.settle_s + len(self.steps_m_s) * self.periods_per_step * self.control_period_s

    def displacement_m(self) -> np.ndarray:
        """Where the drones would be after each step if they flew the commands exactly (the worst case:
        lag and the speed cap only shorten the path, and each step starts from the previous end).

        Shapes:
            returns (S + 1, 2), the origin first.
        """
        dt = self.periods_per_step * self.control_period_s
        return np.vstack([np.zeros((1, 2)), np.cumsum(self.steps_m_s * dt, axis=0)])


def default_plan(speed_m_s: float, step_s: float, control_period_s: float, *, east_sign: float = 1.0,
                 north_sign: float = 1.0) -> StepPlan:
    """+v, -v, 0 on east, then north, then the same at v/2 (12 steps; returns to where it started).

    The reversals (+v to -v) are the steps that pin the acceleration limit down: they ask for twice the speed
    change, so the loop stays acceleration-limited for a good part of a second; the steps from and to rest
    show the lag and, at v above the cap, the speed cap.
    """
    if not speed_m_s > 0:
        raise MissionError(f"--speed-m-s must be > 0, got {speed_m_s}", hint="e.g. --speed-m-s 2.5")
    if not step_s >= control_period_s:
        raise MissionError(
            f"--step-s must be at least one control period ({control_period_s:g} s), got {step_s}",
            hint="give the loop time to settle: a few time constants, e.g. --step-s 2",
        )
    rows: list[tuple[float, ...]] = []
    for amp in (speed_m_s, speed_m_s / 2):
        for axis, sign in ((0, east_sign), (1, north_sign)):
            unit = np.zeros(2)
            unit[axis] = sign * amp
            rows += [tuple(unit), tuple(-unit), (0.0, 0.0)]
    return StepPlan(np.asarray(rows, dtype=np.float64), float(step_s), float(control_period_s))


def default_step_speed_m_s(mission: Mission) -> float:
    """The step test's default speed: the flight's speed clamp (the lower of ``safety.max_speed_m_s`` and
    ``dynamics.max_speed_m_s``).

    Above it the surrogate is never flown, and ``dynamics.max_speed_m_s`` is also the policy's action scale: a
    cap fitted from faster steps (only a lower bound, where ArduCopter tracks them) would move it. A copter that
    cannot reach the clamp still shows its cap.
    """
    return SafetyParams.from_mission(mission).max_speed_m_s


def plan_for_mission(mission: Mission, speed_m_s: float, step_s: float, starts_m: np.ndarray | None = None) -> StepPlan:
    """The default plan with per-axis signs that keep every drone inside the mission geofence.

    Raises:
        MissionError: neither sign fits on some axis (names the drone, the axis and the room it has).
    """
    starts = mission.starts_m if starts_m is None else np.asarray(starts_m, dtype=np.float64)
    fence = mission.geofence
    lo = np.array([fence.x_min_m, fence.y_min_m]) + GEOFENCE_MARGIN_M
    hi = np.array([fence.x_max_m, fence.y_max_m]) - GEOFENCE_MARGIN_M
    signs = []
    probe = default_plan(speed_m_s, step_s, mission.control_period_s)
    reach = float(np.abs(probe.displacement_m()).max())
    for axis, name in ((0, "east"), (1, "north")):
        room_plus = float((hi[axis] - starts[:, axis]).min())
        room_minus = float((starts[:, axis] - lo[axis]).min())
        if reach <= room_plus and room_plus >= room_minus:
            signs.append(1.0)
        elif reach <= room_minus:
            signs.append(-1.0)
        elif reach <= room_plus:
            signs.append(1.0)
        else:
            i = int(np.argmin(np.minimum(hi[axis] - starts[:, axis], starts[:, axis] - lo[axis])))
            raise MissionError(
                f"the step test reaches {reach:.1f} m {name} of the starts ({speed_m_s:g} m/s for "
                f"{probe.periods_per_step * mission.control_period_s:g} s), but uav_{i} has only "
                f"{max(room_plus, room_minus):.1f} m to the geofence (with a {GEOFENCE_MARGIN_M:g} m margin)",
                hint="lower --speed-m-s or --step-s (the reach is speed x step time)",
            )
    return default_plan(speed_m_s, step_s, mission.control_period_s, east_sign=signs[0], north_sign=signs[1])


@dataclass
class _Recording:
    cmd_t: list[list[float]]
    cmd: list[list[tuple[float, float]]]
    t: list[list[float]]
    vel: list[list[tuple[float, float]]]

    @classmethod
    def empty(cls, n: int) -> _Recording:
        return cls([[] for _ in range(n)], [[] for _ in range(n)], [[] for _ in range(n)], [[] for _ in range(n)])

    def records(self) -> list[StepRecord]:
        out = []
        for i in range(len(self.t)):
            t = np.asarray(self.t[i])
            keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
            out.append(StepRecord(
                drone_id=i,
                cmd_t_s=np.asarray(self.cmd_t[i], dtype=np.float64),
                cmd_m_s=np.asarray(self.cmd[i], dtype=np.float64).reshape(-1, 2),
                t_s=t[keep],
                vel_m_s=np.asarray(self.vel[i], dtype=np.float64).reshape(-1, 2)[keep],
            ))
        return out


LOCAL_POSITION_NED_ID = 32
SET_MESSAGE_INTERVAL = 511
MAX_DELAY_P90_S = 0.1
"""Telemetry delays above this (90th percentile, vehicle seconds) make the test's timing suspect."""
VEHICLE_TIMING_RATE_HZ = 20.0
"""LOCAL_POSITION_NED rate asked of each status link during the test, Hz of vehicle time."""


@dataclass(frozen=True)
class StepTestResult:
    """What a step test recorded.

    ``timing`` says which clock the records use: ``vehicle`` (each sample's own ``time_boot_ms`` from
    LOCAL_POSITION_NED on the instance's status link, setpoint stamps mapped onto that clock) or ``arrival``
    (the swarm's vehicle clock at the moment each telemetry sample reached the link; noisier under load and at
    high speedups).
    """

    records: list[StepRecord]
    timing: str
    notes: tuple[str, ...] = ()


class _TimedLink(Protocol):
    """What the step test uses of a ``TimedStatusLink`` (a ``StatusLink``; the class is built lazily, in
    ``_timed_status_link_class``, so that pymavlink stays out of plain imports)."""

    port: int
    peer: tuple[str, int] | None
    snapshot: VehicleSnapshot
    clock: VehicleClock | None
    samples: list[tuple[float, float, float, float, float]]

    @classmethod
    async def open(cls, port: int, label: str) -> Self: ...

    async def command_long(self, command: int, params: list[float], timeout_s: float = ...) -> int | None: ...

    def close(self) -> None: ...


def _timed_status_link_class() -> type[_TimedLink]:
    from swarmctl.sitl.probe import StatusLink

    class TimedStatusLink(StatusLink):
        """A status link that also keeps every LOCAL_POSITION_NED with its vehicle time and arrival time.

        (Extends ``StatusLink._on_message``, the probe's per-message hook.)"""

        def __init__(self, port: int, label: str) -> None:
            super().__init__(port, label)
            self.clock: VehicleClock | None = None
            self.samples: list[tuple[float, float, float, float, float]] = []
            """(arrival on the swarm clock, time_boot_s, v_north, v_east, v_down)"""

        def _on_message(self, msg: MAVLink_message) -> None:
            super()._on_message(msg)
            if msg.get_type() == "LOCAL_POSITION_NED" and self.clock is not None:
                self.samples.append((self.clock.now_s(), msg.time_boot_ms / 1000.0, msg.vx, msg.vy, msg.vz))

    return TimedStatusLink


async def _open_vehicle_timing(swarm: Swarm, status_ports: list[int], notes: list[str]) -> list[_TimedLink] | None:
    """Bind every status link and ask it for LOCAL_POSITION_NED at ``VEHICLE_TIMING_RATE_HZ``; None (and a note)
    if any of that fails, in which case the test uses arrival stamps."""
    cls = _timed_status_link_class()
    links: list[_TimedLink] = []
    try:
        for i, port in enumerate(status_ports):
            link = await cls.open(port, f"uav_{i}")
            link.clock = swarm.clock
            links.append(link)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 5.0
        while any(lk.snapshot.sysid is None or lk.peer is None for lk in links) and loop.time() < deadline:
            await asyncio.sleep(0.05)
        for i, lk in enumerate(links):
            if lk.snapshot.sysid != i + 1:
                raise VehicleError(f"uav_{i}: status port {lk.port} heard sysid {lk.snapshot.sysid}, not {i + 1}")
            result = await lk.command_long(SET_MESSAGE_INTERVAL,
                                           [float(LOCAL_POSITION_NED_ID), 1e6 / VEHICLE_TIMING_RATE_HZ])
            if result != 0:
                raise VehicleError(f"uav_{i}: SET_MESSAGE_INTERVAL on the status link answered {result}")
    except VehicleError as err:
        notes.append(f"vehicle timing unavailable ({err.message}); using arrival stamps")
        for lk in links:
            lk.close()
        return None
    return links


async def _close_vehicle_timing(links: list[_TimedLink]) -> None:
    for lk in links:
        try:
            await lk.command_long(SET_MESSAGE_INTERVAL, [float(LOCAL_POSITION_NED_ID), 0.0])  # back to its default
        finally:
            lk.close()


def clock_map(arrival_s: np.ndarray, boot_s: np.ndarray, windows: int = 16) -> tuple[float, float]:
    """(rate, offset) with ``arrival ~= rate * boot + offset + delay``, delay >= 0, fitted to the lower envelope.

    Delays are one-sided and their level drifts with the machine's load (a starved process can fall seconds
    behind its socket), so a least-squares line through every sample tilts. Instead: take the least-delayed
    sample of each of ``windows`` equal stretches of vehicle time, keep the better half of those (the
    stretches the client kept up; ranked against a rate of 1, then against the first estimate), take the
    median of their pairwise slopes (Theil-Sen) as the rate, and put the line through the least-delayed
    sample overall.

    Shapes:
        arrival_s, boot_s: (K,), K >= 2.
    """
    arrival_s = np.asarray(arrival_s, dtype=np.float64)
    boot_s = np.asarray(boot_s, dtype=np.float64)
    lag = arrival_s - boot_s
    edges = np.linspace(boot_s.min(), boot_s.max(), windows + 1)
    picked: list[int] = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = np.flatnonzero((boot_s >= lo) & (boot_s <= hi))
        if inside.size:
            picked.append(int(inside[np.argmin(lag[inside])]))
    picks = np.asarray(sorted(set(picked)))
    rate = 1.0
    for _ in range(2):  # the second pass ranks the stretches against the first pass's line
        resid = arrival_s[picks] - rate * boot_s[picks]
        good = picks[resid <= np.median(resid)]
        if good.size < 2:
            break
        i, j = np.triu_indices(good.size, k=1)
        db = boot_s[good][j] - boot_s[good][i]
        slopes = (arrival_s[good][j] - arrival_s[good][i])[db > 0] / db[db > 0]
        if slopes.size:
            rate = float(np.median(slopes))
    offset = float(np.min(arrival_s - rate * boot_s))
    return rate, offset


def delay_percentiles_s(arrival_s: np.ndarray, boot_s: np.ndarray, rate: float, offset: float) -> np.ndarray:
    """The 50th, 90th and 99th percentile of how late samples arrived, vehicle seconds (0: the best one).

    Shapes:
        arrival_s, boot_s: (K,). Returns (3,).
    """
    return np.percentile(np.asarray(arrival_s) - (rate * np.asarray(boot_s) + offset), [50, 90, 99])


def _vehicle_time_records(swarm: Swarm, rec: _Recording, links: list[_TimedLink], window: tuple[float, float],
                          notes: list[str]) -> list[StepRecord] | None:
    """Records on each vehicle's own clock from the status-link samples (None if a drone has too few)."""
    from swarmctl.geo import vehicle_vel_ned_to_mission

    out = []
    for i, lk in enumerate(links):
        s = np.asarray(lk.samples, dtype=np.float64).reshape(-1, 5)
        origin = swarm.links[i].snapshot().origin
        inside = (s[:, 0] >= window[0]) & (s[:, 0] <= window[1])
        if inside.sum() < 10 or origin is None:
            notes.append(f"uav_{i}: only {int(inside.sum())} LOCAL_POSITION_NED samples on its status link; "
                         "using arrival stamps")
            return None
        rate, offset = clock_map(s[:, 0], s[:, 1])
        p50, p90, p99 = delay_percentiles_s(s[inside, 0], s[inside, 1], rate, offset)
        if p90 > MAX_DELAY_P90_S:
            notes.append(
                f"uav_{i}: telemetry reached swarmctl late (delay p50 {p50:.2f} s, p90 {p90:.2f} s, p99 {p99:.2f} s "
                "of vehicle time): the machine did not keep up with this speedup, so setpoints were late too and "
                "the fit is unreliable; run sitl-up with a lower --speedup")
        boot = s[inside, 1]
        keep = np.concatenate([[True], np.diff(boot) > 0])
        vel = vehicle_vel_ned_to_mission(s[inside][keep][:, 2:5], origin, swarm.mission.origin)[:, :2]
        cmd_t = (np.asarray(rec.cmd_t[i]) - offset) / rate
        out.append(StepRecord(i, cmd_t, np.asarray(rec.cmd[i], dtype=np.float64).reshape(-1, 2), boot[keep], vel))
    return out


async def run_step_test(swarm: Swarm, plan: StepPlan, *, status_ports: list[int] | None = None,
                        fly_to_starts: bool = True, log_path: Path | None = None,
                        meta: dict[str, Any] | None = None) -> StepTestResult:
    """Fly ``plan`` on every drone of ``swarm`` and return one ``StepRecord`` per drone.

    Takes off if needed, flies to the mission starts (``fly_to_starts``), hovers ``plan.settle_s``, steps, hovers,
    then holds and lands (always, in a ``finally``). A setpoint is stamped on the swarm clock halfway through
    sending it. Samples are the swarm's telemetry snapshots stamped on arrival, unless ``status_ports`` (each
    instance's sitl-up status link) are given and usable: then the records use each vehicle's own clock
    (``StepTestResult.timing``).

    Raises:
        FlightAborted: a drone's link was lost, its telemetry went stale, or it left the geofence (all land).
        VehicleError: a flight action failed (all land), or too little was recorded to fit.
    """
    mission = swarm.mission
    clock = swarm.clock
    a = swarm.num_drones
    rec = _Recording.empty(a)
    fence = mission.geofence
    stale_s = mission.safety.telemetry_timeout_s
    recording = asyncio.Event()
    stop = asyncio.Event()
    notes: list[str] = []
    window = [math.inf, -math.inf]

    async def recorder() -> None:
        last = np.full(a, -math.inf)
        while not stop.is_set():
            if recording.is_set():
                snap, _ = swarm.state()
                for i in range(a):
                    if snap.stamp_s[i] > last[i] and np.isfinite(snap.vel_m_s[i]).all():
                        last[i] = snap.stamp_s[i]
                        rec.t[i].append(float(snap.stamp_s[i]))
                        rec.vel[i].append((float(snap.vel_m_s[i, 0]), float(snap.vel_m_s[i, 1])))
            # Snapshots carry their own arrival stamps; polling at 4x the 10 Hz telemetry only avoids missing one.
            await asyncio.sleep(clock.wall_s(0.025))

    def check() -> None:
        snap, _ = swarm.state()
        ages = clock.now_s() - snap.stamp_s
        for i in range(a):
            if not snap.connected[i] or not ages[i] <= stale_s:
                raise FlightAborted(f"uav_{i}: link lost or telemetry {ages[i]:.1f} s old during the step test; "
                                    "landing all", hint=f"check {swarm.links[i].url}")
            x, y = snap.pos_m[i]
            if not (fence.x_min_m <= x <= fence.x_max_m and fence.y_min_m <= y <= fence.y_max_m):
                raise FlightAborted(f"uav_{i} left the geofence at ({x:.1f}, {y:.1f}) m during the step test; "
                                    "landing all", hint="lower --speed-m-s or --step-s")

    async def command(cmd_m_s: np.ndarray) -> None:
        check()
        t_before = clock.now_s()
        await swarm.send_velocities(cmd_m_s)
        t = 0.5 * (t_before + clock.now_s())
        if recording.is_set():
            for i in range(a):
                rec.cmd_t[i].append(t)
                rec.cmd[i].append((float(cmd_m_s[i, 0]), float(cmd_m_s[i, 1])))

    async def hold_for(cmd_row: np.ndarray, periods: int, next_t: float) -> float:
        cmd_all = np.repeat(np.asarray(cmd_row, dtype=np.float64)[None], a, axis=0)
        for _ in range(periods):
            await command(cmd_all)
            next_t += mission.control_period_s
            await asyncio.sleep(max(0.0, clock.wall_s(next_t - clock.now_s())))
        return next_t

    timing_links = None
    rec_task = asyncio.create_task(recorder(), name="step-test-recorder")
    try:
        if status_ports:
            timing_links = await _open_vehicle_timing(swarm, list(status_ports), notes)
        await swarm.takeoff()
        if fly_to_starts:
            await swarm.fly_to(mission.starts_m)
        settle_periods = max(1, round(plan.settle_s / mission.control_period_s))
        window[0] = clock.now_s()
        recording.set()
        next_t = clock.now_s()
        next_t = await hold_for(np.zeros(2), settle_periods, next_t)
        for row in plan.steps_m_s:
            next_t = await hold_for(row, plan.periods_per_step, next_t)
        await hold_for(np.zeros(2), settle_periods, next_t)
        recording.clear()
        window[1] = clock.now_s()
    except BaseException:
        if log_path is not None:  # keep what was recorded before the abort
            with contextlib.suppress(ValueError):
                write_step_log(log_path, rec.records(), plan, {**(meta or {}), "timing": "arrival",
                                                               "aborted": True})
        raise
    finally:
        stop.set()
        rec_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await rec_task
        try:
            await swarm.hold_all()
        finally:
            try:
                await swarm.land_all()
                await swarm.wait_landed(60.0)
            finally:
                if timing_links is not None:
                    await _close_vehicle_timing(timing_links)
    result = None
    if timing_links is not None:
        records = _vehicle_time_records(swarm, rec, timing_links, (window[0], window[1]), notes)
        if records is not None:
            result = StepTestResult(records, "vehicle", tuple(notes))
    if result is None:
        try:
            result = StepTestResult(rec.records(), "arrival", tuple(notes))
        except ValueError as err:
            raise VehicleError(f"the step test recorded too little to fit: {err}",
                               hint="is velocity telemetry streaming (>= 10 Hz)?") from None
    if log_path is not None:
        raw = None
        if result.timing == "vehicle":
            assert timing_links is not None  # "vehicle" records are built only from the status links
            raw = [np.asarray(lk.samples).reshape(-1, 5) for lk in timing_links]
        write_step_log(log_path, result.records, plan, {**(meta or {}), "timing": result.timing}, raw)
    return result


def write_step_log(path: Path, records: list[StepRecord], plan: StepPlan, meta: dict,
                   raw: list[np.ndarray] | None = None) -> Path:
    """JSONL: a header line, then one line per setpoint (``cmd``) and per sample (``vel``), per drone, on the
    records' clock (``meta["timing"]``); with vehicle timing also every status-link sample as it came
    (``raw``: arrival on the swarm clock, time_boot, NED velocity), for checking the clock map."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write(json.dumps({"kind": "header", "format": LOG_FORMAT, "num_drones": len(records),
                            "step_s": plan.step_s, "control_period_s": plan.control_period_s,
                            "steps_m_s": plan.steps_m_s.tolist(), **meta}) + "\n")
        for r in records:
            for t, c in zip(r.cmd_t_s, r.cmd_m_s, strict=True):
                f.write(json.dumps({"kind": "cmd", "drone_id": r.drone_id, "t_s": float(t),
                                    "cmd_m_s": [float(c[0]), float(c[1])]}) + "\n")
            for t, v in zip(r.t_s, r.vel_m_s, strict=True):
                f.write(json.dumps({"kind": "vel", "drone_id": r.drone_id, "t_s": float(t),
                                    "vel_m_s": [float(v[0]), float(v[1])]}) + "\n")
        for i, samples in enumerate(raw or []):
            for row in samples:
                f.write(json.dumps({"kind": "raw", "drone_id": i, "arrival_s": float(row[0]), "boot_s": float(row[1]),
                                    "vel_ned_m_s": [float(x) for x in row[2:5]]}) + "\n")
    return path


def read_step_log(path: Path) -> tuple[dict, list[StepRecord]]:
    """The header and one ``StepRecord`` per drone of a step log written by ``run_step_test``.

    Raises:
        MissionError: the file is missing, not a step log, or a line is malformed (names the line).
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise MissionError(f"cannot read step log {path}: {err.strerror}",
                           hint="write one with `swarmctl sitl-identify MISSION --log steps.jsonl`") from None
    header: dict | None = None
    rec: _Recording | None = None
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if header is None:
                if row.get("kind") != "header" or row.get("format") != LOG_FORMAT:
                    raise MissionError(f"{path}:{n}: not a swarmctl step log (expected a {LOG_FORMAT} header)")
                header = row
                rec = _Recording.empty(int(row["num_drones"]))
                continue
            assert rec is not None
            i = int(row["drone_id"])
            if not 0 <= i < len(rec.t):
                raise MissionError(f"{path}:{n}: drone_id {i} outside 0..{len(rec.t) - 1}")
            if row["kind"] == "cmd":
                rec.cmd_t[i].append(float(row["t_s"]))
                rec.cmd[i].append((float(row["cmd_m_s"][0]), float(row["cmd_m_s"][1])))
            elif row["kind"] == "vel":
                rec.t[i].append(float(row["t_s"]))
                rec.vel[i].append((float(row["vel_m_s"][0]), float(row["vel_m_s"][1])))
            elif row["kind"] != "raw":  # raw status-link samples are for diagnosis only
                raise MissionError(f"{path}:{n}: unknown line kind {row['kind']!r}")
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, IndexError) as err:
            raise MissionError(f"{path}:{n}: malformed step-log line ({type(err).__name__}: {err})") from None
    if header is None or rec is None:
        raise MissionError(f"{path}: empty step log")
    try:
        records = rec.records()
    except ValueError as err:
        raise MissionError(f"{path}: unusable step log: {err}") from None
    return header, records
