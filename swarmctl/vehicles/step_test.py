"""Velocity step tests on a connected swarm, recorded for ``swarmctl.sim.identify`` (``swarmctl sitl-identify``).

Every drone flies the same sequence of horizontal velocity steps at the same time (so the formation only
translates and no two drones get closer than they started), with a setpoint every control period, while a
recorder task samples each drone's velocity telemetry with its arrival stamp. The plan is a list of
(east, north) velocities in the mission frame, each held ``step_s`` vehicle seconds; the default one steps
each axis to +v, 0, -v, 0, then to +v/2, 0, -v/2, 0, so the drones end where they began, and the first sign
of each axis is chosen to keep the excursion inside the geofence.

Flight: take off (if needed), fly to the mission's start positions, hover, run the steps, hover, and land.
Landing (after a hold) is in a ``finally``: an error, a stale or lost link, a geofence exit or Ctrl-C all
end with the drones landing.

The step log (JSONL) records every setpoint and sample, so a test can be fitted again offline
(``swarmctl sitl-identify MISSION --from-log steps.jsonl``).
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmctl.errors import FlightAborted, MissionError, VehicleError
from swarmctl.sim.identify import StepRecord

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
    """+v, 0, -v, 0 on east, then north, then the same at v/2 (16 steps; returns to where it started)."""
    if not speed_m_s > 0:
        raise MissionError(f"--speed-m-s must be > 0, got {speed_m_s}", hint="e.g. --speed-m-s 2.5")
    if not step_s >= control_period_s:
        raise MissionError(
            f"--step-s must be at least one control period ({control_period_s:g} s), got {step_s}",
            hint="give the loop time to settle: a few time constants, e.g. --step-s 2",
        )
    rows: list[tuple[float, float]] = []
    for amp in (speed_m_s, speed_m_s / 2):
        for axis, sign in ((0, east_sign), (1, north_sign)):
            unit = np.zeros(2)
            unit[axis] = sign * amp
            rows += [tuple(unit), (0.0, 0.0), tuple(-unit), (0.0, 0.0)]
    return StepPlan(np.asarray(rows, dtype=np.float64), float(step_s), float(control_period_s))


def plan_for_mission(mission, speed_m_s: float, step_s: float, starts_m: np.ndarray | None = None) -> StepPlan:  # noqa: ANN001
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
    pos: list[list[tuple[float, float]]]

    @classmethod
    def empty(cls, n: int) -> _Recording:
        return cls(*([[] for _ in range(n)] for _ in range(5)))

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


async def run_step_test(swarm, plan: StepPlan, *, fly_to_starts: bool = True,  # noqa: ANN001 - a vehicles.swarm.Swarm
                        log_path: Path | None = None, meta: dict | None = None) -> list[StepRecord]:
    """Fly ``plan`` on every drone of ``swarm`` and return one ``StepRecord`` per drone.

    Takes off if needed, flies to the mission starts (``fly_to_starts``), hovers ``plan.settle_s``, steps, hovers,
    then holds and lands (always, in a ``finally``). Times are the swarm's vehicle clock: a setpoint is
    stamped just before it is sent, a sample when its telemetry arrived.

    Raises:
        FlightAborted: a drone's link was lost, its telemetry went stale, or it left the geofence (all land).
        VehicleError: a flight action failed (all land).
    """
    mission = swarm.mission
    clock = swarm.clock
    a = swarm.num_drones
    rec = _Recording.empty(a)
    fence = mission.geofence
    stale_s = mission.safety.telemetry_timeout_s
    recording = asyncio.Event()
    stop = asyncio.Event()

    async def recorder() -> None:
        last = np.full(a, -math.inf)
        while not stop.is_set():
            snap, _ = swarm.state()
            if recording.is_set():
                for i in range(a):
                    if snap.stamp_s[i] > last[i] and np.isfinite(snap.vel_m_s[i]).all():
                        last[i] = snap.stamp_s[i]
                        rec.t[i].append(float(snap.stamp_s[i]))
                        rec.vel[i].append((float(snap.vel_m_s[i, 0]), float(snap.vel_m_s[i, 1])))
                        rec.pos[i].append((float(snap.pos_m[i, 0]), float(snap.pos_m[i, 1])))
            # Telemetry comes at 10 Hz of vehicle time; poll well above that so arrival stamps stay sharp.
            await asyncio.sleep(clock.wall_s(0.01))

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
        t = clock.now_s()
        await swarm.send_velocities(cmd_m_s)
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

    rec_task = asyncio.create_task(recorder(), name="step-test-recorder")
    try:
        await swarm.takeoff()
        if fly_to_starts:
            await swarm.fly_to(mission.starts_m)
        settle_periods = max(1, round(plan.settle_s / mission.control_period_s))
        recording.set()
        next_t = clock.now_s()
        next_t = await hold_for(np.zeros(2), settle_periods, next_t)
        for row in plan.steps_m_s:
            next_t = await hold_for(row, plan.periods_per_step, next_t)
        await hold_for(np.zeros(2), settle_periods, next_t)
        recording.clear()
    finally:
        stop.set()
        rec_task.cancel()
        try:
            await rec_task
        except asyncio.CancelledError:
            pass
        try:
            await swarm.hold_all()
        finally:
            await swarm.land_all()
            await swarm.wait_landed(60.0)
        if log_path is not None:
            write_step_log(log_path, rec, plan, meta or {})
    try:
        return rec.records()
    except ValueError as err:
        raise VehicleError(f"the step test recorded too little to fit: {err}",
                           hint="is velocity telemetry streaming (>= 10 Hz)?") from None


def write_step_log(path: Path, rec: _Recording, plan: StepPlan, meta: dict) -> Path:
    """JSONL: a header line, then one line per setpoint (``cmd``) and per sample (``vel``), per drone."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write(json.dumps({"kind": "header", "format": LOG_FORMAT, "num_drones": len(rec.t),
                            "step_s": plan.step_s, "control_period_s": plan.control_period_s,
                            "steps_m_s": plan.steps_m_s.tolist(), **meta}) + "\n")
        for i in range(len(rec.t)):
            for t, c in zip(rec.cmd_t[i], rec.cmd[i], strict=True):
                f.write(json.dumps({"kind": "cmd", "drone_id": i, "t_s": t, "cmd_m_s": list(c)}) + "\n")
            for t, v, p in zip(rec.t[i], rec.vel[i], rec.pos[i], strict=True):
                f.write(json.dumps({"kind": "vel", "drone_id": i, "t_s": t, "vel_m_s": list(v),
                                    "pos_m": list(p)}) + "\n")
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
                rec.pos[i].append((float(row["pos_m"][0]), float(row["pos_m"][1])))
            else:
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
