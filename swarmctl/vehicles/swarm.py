"""The swarm: every drone's link, in the mission frame, with swarm-wide actions.

``Swarm`` converts between the mission frame (ENU metres about ``mission.origin``) and each vehicle's NED about
its own EKF origin (``swarmctl.geo``), builds the ``SwarmSnapshot`` the safety monitor reads, and runs the
phases of a flight that are not the policy: take off, fly to the starts (layered, so no two drones' paths come
within the safety distance), hold, land, RTL.

Where the links come from (``endpoints``): a running ``sitl-up`` fleet's state file (its ``mavsdk_url`` per
instance and its speedup), or the mission's ``drones[i].connect`` URLs for real copters.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.errors import FlightAborted, MissionError, VehicleError
from swarmctl.geo import (
    mission_to_vehicle_ned,
    mission_vel_to_vehicle_ned,
    vehicle_ned_to_mission,
    vehicle_vel_ned_to_mission,
)
from swarmctl.safety.rules import SafetyParams, SwarmSnapshot, fence_breaches
from swarmctl.vehicles.link import VehicleClock, VehicleLink

if TYPE_CHECKING:
    from swarmctl.geo import GeoPoint
    from swarmctl.mission import Mission

POSITION_TOLERANCE_M = 0.35
"""A drone counts as at its waypoint within this distance (horizontal and vertical)."""
SETTLED_SPEED_M_S = 0.35
ALT_GAIN_PER_S = 1.0
"""Proportional gain of the altitude hold during velocity control, (m/s) per metre of error."""
MAX_CLIMB_M_S = 0.7
CALL_TIMEOUT_S = 10.0
UNRESPONSIVE_CALL_TIMEOUT_S = 2.0
"""Wall seconds to wait for a LAND/RTL answer from a drone whose telemetry already stopped."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """How to reach one drone."""

    drone_id: int
    url: str


@dataclass(frozen=True, slots=True)
class Endpoints:
    """Every drone's endpoint, plus the vehicle-time speedup (1 for real copters) and where they came from.

    ``run_dir`` is the ``sitl-up`` run dir they were read from (None for the mission's URLs), and ``notes``
    what the user should be told about how it was chosen (``swarmctl.sitl.current``): the run dir and why
    (``--run-dir``, the current swarm, or the default), and a stale current-swarm record that was forgotten.
    """

    drones: tuple[Endpoint, ...]
    speedup: float
    source: str
    surrogate: bool = False
    run_dir: Path | None = None
    notes: tuple[str, ...] = ()


def endpoints(
    mission: Mission, run_dir: Path | None, *, prefer: str = "auto", mission_path: Path | str | None = None,
) -> Endpoints:
    """Find the swarm: ``sitl-up``'s state file in ``run_dir`` (default: the current swarm that ``sitl-up``
    recorded, else its default run dir; ``swarmctl.sitl.current.resolve_run_dir``), or the mission's
    ``drones[i].connect`` URLs.

    Args:
        prefer: ``auto`` (a state file if one exists, else the mission's URLs), ``sitl`` or ``mission``.
        mission_path: the mission's file, for the commands the errors print.

    Raises:
        VehicleError: no state file (``sitl``), or none and not every drone has a URL (``auto``): one message
            naming where it looked and the command that starts a swarm there (exit 3, as ``sitl-status``); a
            state file that cannot be read; or a swarm whose copters are not running any more.
        MissionError: the fleet has another drone count than the mission, or only some drones have a URL.
    """
    from swarmctl.sitl import current, launcher

    choice = current.resolve_run_dir(run_dir)
    if prefer in ("auto", "sitl"):
        rd = choice.path
        notes = (*choice.notes, choice.describe())
        if launcher.state_path(rd).exists():
            state = launcher.read_state(rd)  # an unreadable file is a VehicleError naming it
            gone = [c for c in launcher.check_fleet(state) if c.verdict != "ours"]
            if gone:
                raise VehicleError(
                    f"the SITL swarm in {rd} ({choice.how}) is not running: " + "; ".join(c.detail for c in gone),
                    hint=f"clear it with `swarmctl sitl-down{choice.flag()}`, then start one with `swarmctl sitl-up "
                    f"{mission_path or 'MISSION'} --surrogate --detach{choice.flag()}`",
                )
            if len(state.instances) != mission.n_drones:
                raise MissionError(
                    f"the SITL fleet in {rd} has {len(state.instances)} drones but mission {mission.name!r} has "
                    f"{mission.n_drones}",
                    hint=f"fly mission {state.mission_name!r} on it, or stop it (`swarmctl sitl-down{choice.flag()}`) "
                    f"and start one from this mission: `swarmctl sitl-up {mission_path or 'MISSION'} --surrogate "
                    f"--detach{choice.flag()}`",
                )
            drones = tuple(Endpoint(i.drone_id, i.mavsdk_url) for i in sorted(state.instances, key=lambda i: i.drone_id))
            return Endpoints(drones, float(state.speedup), f"sitl-up state in {rd}", bool(state.surrogate), rd, notes)
        if prefer == "sitl":
            raise current.no_swarm_error(choice, mission=str(mission_path) if mission_path else None)
    urls = [d.connect for d in mission.drones]
    missing = [i for i, u in enumerate(urls) if not u]
    if missing and len(missing) < len(urls):
        raise MissionError(
            f"drones[{missing[0]}].connect is not set in mission {mission.name!r}, though other drones have one",
            hint=f"give every drone a connect: URL in {mission_path or 'the mission file'}, or none to fly a SITL "
            "swarm",
        )
    if missing:
        raise current.no_swarm_error(
            choice, mission=str(mission_path) if mission_path else None,
            also=f", and drones[{missing[0]}].connect is not set in mission {mission.name!r} for real copters",
        )
    # `if u` drops nothing (every URL is set, checked above); it narrows `str | None` for the type checker
    return Endpoints(tuple(Endpoint(i, u) for i, u in enumerate(urls) if u), 1.0, "mission drones[i].connect")


class Swarm:
    """Every drone's link plus the mission-frame view. Open with ``Swarm.connect`` (an async context manager).

    Shapes:
        every ``*_m`` / ``*_m_s`` array is (A, 2) in the mission frame unless it says otherwise.
    """

    def __init__(self, mission: Mission, links: Sequence[VehicleLink], clock: VehicleClock) -> None:
        self.mission = mission
        self.links = list(links)
        self.clock = clock
        self.num_drones = len(self.links)
        self.altitude_m = float(mission.altitude_m)
        self._guided = False
        self._safety = SafetyParams.from_mission(mission)

    # ----------------------------------------------------------------------------------------- frames
    def _origin(self, i: int) -> GeoPoint:
        o = self.links[i].snapshot().origin
        if o is None:
            raise VehicleError(f"uav_{i}: EKF origin unknown", hint="wait_ready() must succeed before flying")
        return o

    def state(self) -> tuple[SwarmSnapshot, np.ndarray]:
        """The monitor's view (mission frame) and each drone's altitude in the mission frame (A,)."""
        a = self.num_drones
        pos = np.full((a, 2), np.nan)
        vel = np.zeros((a, 2))
        alt = np.full(a, np.nan)
        stamp = np.full(a, np.nan)
        connected = np.zeros(a, dtype=bool)
        for i, link in enumerate(self.links):
            s = link.snapshot()
            connected[i] = s.connected
            stamp[i] = s.stamp_s
            if s.origin is None or not np.isfinite(s.pos_ned_m).all():
                continue
            enu = vehicle_ned_to_mission(np.asarray(s.pos_ned_m), s.origin, self.mission.origin)
            venu = vehicle_vel_ned_to_mission(np.asarray(s.vel_ned_m_s), s.origin, self.mission.origin)
            pos[i] = enu[:2]
            alt[i] = enu[2]
            vel[i] = venu[:2]
        return SwarmSnapshot(pos, vel, stamp, connected), alt

    def telemetry_ages_s(self) -> np.ndarray:
        now = self.clock.now_s()
        return np.asarray([now - link.snapshot().stamp_s for link in self.links])

    # ----------------------------------------------------------------------------------------- commands
    async def _all(self, what: str, coros: Iterable[Awaitable[Any]]) -> None:
        results = await asyncio.gather(*coros, return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for r in errors:
            if not isinstance(r, VehicleError | asyncio.CancelledError):
                raise r
        if errors:
            raise VehicleError(f"{what}: " + "; ".join(str(e) for e in errors))

    def check_links(self, what: str) -> None:
        """Raise ``FlightAborted`` when a drone's link is lost or its telemetry is older than
        ``safety.telemetry_timeout_s`` (vehicle seconds): the phases before the policy (arming, takeoff, transit)
        act on a stale drone as soon as the control loop's monitor would."""
        timeout_s = self.mission.safety.telemetry_timeout_s
        ages = self.telemetry_ages_s()
        for i, link in enumerate(self.links):
            if not link.snapshot().connected:
                raise FlightAborted(f"uav_{i}: link lost during {what}; landing all", hint=f"check {link.url}")
            if not ages[i] <= timeout_s:
                raise FlightAborted(
                    f"uav_{i}: telemetry {ages[i]:.2f} s old > {timeout_s:g} s during {what}; landing all",
                    hint=f"check {link.url}",
                )

    def check_fence(self, what: str) -> None:
        """Raise ``FlightAborted`` when a drone with a known position is outside the mission's geofence: the
        phases before the policy (takeoff, the layered transit, including the flight back to the starts from
        where the last flight landed) end on a breach, as the control loop's monitor does."""
        snap, _ = self.state()
        known = np.isfinite(snap.pos_m).all(axis=-1)
        out = fence_breaches(np.where(known[:, None], snap.pos_m, 0.0), self._safety) & known
        if out.any():
            i = int(np.flatnonzero(out)[0])
            x, y = snap.pos_m[i]
            g = self.mission.geofence
            raise FlightAborted(
                f"uav_{i}: at ({x:.2f}, {y:.2f}) m, outside the geofence x [{g.x_min_m:g}, {g.x_max_m:g}] "
                f"y [{g.y_min_m:g}, {g.y_max_m:g}] during {what}; landing all",
                hint=f"check uav_{i}'s position (`swarmctl sitl-status` on SITL) and the mission's geofence",
            )

    async def _phase(self, what: str, coros: Iterable[Awaitable[Any]]) -> None:
        """``_all`` for a flight phase's commands, watched by ``check_links`` every 0.1 vehicle seconds: a drone
        that dies while the commands wait for their acknowledgements aborts the phase at once, rather than when
        the command's own timeout ends (a SIGKILLed copter never acknowledges its arm)."""
        task = asyncio.ensure_future(self._all(what, coros))
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=self.clock.wall_s(0.1))
                if task in done:
                    task.result()
                    return
                self.check_links(what)
        finally:
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):  # the abort is what matters
                    await task

    async def send_velocities(self, cmd_m_s: np.ndarray, alt_target_m: float | None = None,
                              skip: Iterable[int] = ()) -> None:
        """Horizontal velocity per drone (mission frame) with an altitude hold at ``alt_target_m``; nothing to
        the links in ``skip`` (a drone dropped from the formation, landing)."""
        state, alt = self.state()
        target = self.altitude_m if alt_target_m is None else alt_target_m
        coros = []
        skipped = set(skip)
        for i, link in enumerate(self.links):
            if i in skipped:
                continue
            err_m = (alt[i] - target) if np.isfinite(alt[i]) else 0.0
            vd = float(np.clip(ALT_GAIN_PER_S * err_m, -MAX_CLIMB_M_S, MAX_CLIMB_M_S))  # above target: descend
            v = mission_vel_to_vehicle_ned(np.array([cmd_m_s[i, 0], cmd_m_s[i, 1], 0.0]), self.mission.origin, self._origin(i))
            coros.append(link.set_velocity_ned(float(v[0]), float(v[1]), vd))
        await self._all("velocity setpoints", coros)

    async def hold_at(self, xy_m: np.ndarray, alt_m: float | None = None, skip: Iterable[int] = ()) -> None:
        """Position targets at ``xy_m`` (mission frame) and the mission altitude, without waiting: holds a
        formation in place (a zero velocity only brakes, and the copters drift; position targets do not time
        out either). Nothing to the links in ``skip``."""
        alt = self.altitude_m if alt_m is None else alt_m
        coros = []
        skipped = set(skip)
        for i, link in enumerate(self.links):
            if i in skipped:
                continue
            ned = mission_to_vehicle_ned(np.array([xy_m[i, 0], xy_m[i, 1], alt]), self.mission.origin, self._origin(i))
            coros.append(link.goto_ned(float(ned[0]), float(ned[1]), float(ned[2])))
        await self._all("hold position", coros)

    async def hold_all(self, skip: Iterable[int] = ()) -> None:
        skipped = set(skip)
        await self._all("hold", [link.hold() for i, link in enumerate(self.links) if i not in skipped])

    async def land_one(self, i: int) -> list[str]:
        """Command LAND on link ``i`` only (a drone dropped from the formation); the errors, not raised."""
        t = self._end_timeouts_s()[i]
        return await self._best_effort([self.links[i].land(timeout_s=t)])

    def responsive(self) -> np.ndarray:
        """Per drone: connected and its telemetry no older than ``safety.telemetry_timeout_s`` (A,) bool."""
        ages = self.telemetry_ages_s()
        live = np.asarray([link.snapshot().connected for link in self.links])
        return live & (ages <= self.mission.safety.telemetry_timeout_s)

    def _end_timeouts_s(self) -> list[float]:
        # A vehicle that stopped answering gets a short wait (wall s), so the others are not held up by it.
        return [CALL_TIMEOUT_S if ok else UNRESPONSIVE_CALL_TIMEOUT_S for ok in self.responsive()]

    async def land_all(self) -> list[str]:
        """Command LAND on every drone; returns the errors instead of raising, since this runs while something
        may already have gone wrong."""
        return await self._best_effort(
            [link.land(timeout_s=t) for link, t in zip(self.links, self._end_timeouts_s(), strict=True)]
        )

    async def rtl_all(self) -> list[str]:
        return await self._best_effort(
            [link.return_to_launch(timeout_s=t) for link, t in zip(self.links, self._end_timeouts_s(), strict=True)]
        )

    async def _best_effort(self, coros: Iterable[Awaitable[Any]]) -> list[str]:
        results = await asyncio.gather(*coros, return_exceptions=True)
        out = []
        for r in results:
            if isinstance(r, VehicleError):
                out.append(str(r))
            elif isinstance(r, BaseException) and not isinstance(r, asyncio.CancelledError):
                out.append(f"{type(r).__name__}: {r}")
        return out

    def emergency_hold_blocking(self) -> list[str]:
        """Zero every setpoint without the event loop (watchdog thread)."""
        return self._blocking([link.emergency_hold_blocking for link in self.links])

    def emergency_land_blocking(self) -> list[str]:
        return self._blocking([link.emergency_land_blocking for link in self.links])

    @staticmethod
    def _blocking(calls: Iterable[Callable[[], object]]) -> list[str]:
        errors = []
        for call in calls:
            try:
                call()
            except Exception as err:  # noqa: BLE001 - the watchdog must reach every drone even if one fails
                errors.append(f"{type(err).__name__}: {err}")
        return errors

    # ----------------------------------------------------------------------------------------- phases
    async def wait_ready(self, timeout_s: float) -> None:
        await self._all("readiness", [link.wait_ready(timeout_s) for link in self.links])

    def in_air(self) -> np.ndarray:
        return np.asarray([link.snapshot().in_air and link.snapshot().armed for link in self.links])

    def landed(self) -> np.ndarray:
        """Per drone: disarmed, or reporting ON_GROUND (A,) bool."""
        out = []
        for link in self.links:
            s = link.snapshot()
            out.append((not s.armed) or s.landed_state == "ON_GROUND")
        return np.asarray(out, dtype=bool)

    async def takeoff(self, timeout_s: float = 60.0) -> None:
        """Arm and take off every drone that is not flying, to the mission altitude, and start guided control."""
        flying = self.in_air()
        todo = [i for i in range(self.num_drones) if not flying[i]]
        if todo:
            await self._phase("arm", [self.links[i].arm() for i in todo])
            # Take off to the mission altitude above each vehicle's home; the transit corrects the rest.
            await self._phase("takeoff", [self.links[i].takeoff(self.altitude_m) for i in todo])
            await self._wait(
                "takeoff",
                lambda: np.asarray([
                    (s := self.links[i].snapshot()).relative_alt_m >= 0.8 * self.altitude_m if i in todo else True
                    for i in range(self.num_drones)
                ]),
                timeout_s,
            )
        await self._phase("guided control", [link.start_guided_control() for link in self.links])
        self._guided = True

    async def goto(self, xy_m: np.ndarray, alt_m: np.ndarray, timeout_s: float = 90.0, what: str = "transit") -> None:
        """Send every drone a position target (mission frame) and wait until all are there and settled."""
        coros = []
        for i, link in enumerate(self.links):
            ned = mission_to_vehicle_ned(np.array([xy_m[i, 0], xy_m[i, 1], alt_m[i]]), self.mission.origin, self._origin(i))
            coros.append(link.goto_ned(float(ned[0]), float(ned[1]), float(ned[2])))
        await self._phase(what, coros)

        def arrived() -> np.ndarray:
            snap, alt = self.state()
            d = np.linalg.norm(snap.pos_m - xy_m, axis=-1)
            speed = np.linalg.norm(snap.vel_m_s, axis=-1)
            return (d < POSITION_TOLERANCE_M) & (np.abs(alt - alt_m) < POSITION_TOLERANCE_M) & (speed < SETTLED_SPEED_M_S)

        await self._wait(what, arrived, timeout_s)

    def layer_altitudes_m(self) -> np.ndarray:
        """Transit altitude per drone: the mission altitude plus one layer per drone, layers at least the
        safety distance (and 2 m) apart, so horizontal transits never cross within it."""
        spacing = max(2.0, self.mission.safety.min_separation_m + 1.0)
        # By mission index (each link's drone_id), so an onboard agent's swarm of one flies its own layer.
        return self.altitude_m + spacing * np.asarray([link.drone_id for link in self.links], dtype=np.float64)

    async def fly_to(self, starts_m: np.ndarray, timeout_s: float = 90.0) -> None:
        """Fly every drone to ``starts_m`` at the mission altitude: climb (vertical only) to its own layer,
        cross (horizontal only, each in its own layer), descend (vertical only) onto the start. Starts closer
        than the safety distance are refused. Skips the layers when every drone is already there."""
        starts_m = np.asarray(starts_m, dtype=np.float64)
        a = self.num_drones
        if a > 1:
            d = np.linalg.norm(starts_m[:, None] - starts_m[None], axis=-1) + np.eye(a) * 1e9
            if d.min() < self.mission.safety.min_separation_m:
                i, j = np.unravel_index(np.argmin(d), d.shape)
                raise MissionError(
                    f"starts of uav_{i} and uav_{j} are {d.min():.2f} m apart, inside safety.min_separation_m="
                    f"{self.mission.safety.min_separation_m:g}"
                )
        snap, alt = self.state()
        plane = np.full(a, self.altitude_m)
        here = np.linalg.norm(snap.pos_m - starts_m, axis=-1) < POSITION_TOLERANCE_M
        if here.all():
            await self.goto(starts_m, plane, timeout_s, "settle at the starts")
            return
        layers = self.layer_altitudes_m()
        await self.goto(snap.pos_m.copy(), layers, timeout_s, "climb to transit layers")
        await self.goto(starts_m, layers, timeout_s, "transit to the starts")
        await self.goto(starts_m, plane, timeout_s, "descend onto the starts")

    async def _wait(self, what: str, done: Callable[[], np.ndarray], timeout_s: float) -> None:
        """Poll ``done()`` (A,) bool until all True; vehicle-time timeout; aborts on a lost or stale drone
        (``check_links``) or one outside the geofence (``check_fence``)."""
        start = self.clock.now_s()
        while True:
            ok = done()
            if ok.all():
                return
            now = self.clock.now_s()
            self.check_links(what)
            self.check_fence(what)
            if now - start > timeout_s:
                late = ", ".join(f"uav_{i}" for i in np.flatnonzero(~ok))
                raise VehicleError(f"{what}: {late} not there after {timeout_s:g} s (vehicle time)")
            await asyncio.sleep(self.clock.wall_s(0.1))

    async def wait_landed(self, timeout_s: float) -> np.ndarray:
        """Wait (vehicle seconds) until every responsive drone is on the ground; returns who is known to be
        down (A,) bool (an unresponsive drone counts as not landed: nobody can tell)."""
        start = self.clock.now_s()
        while True:
            landed = self.landed()
            live = self.responsive()
            if landed[live].all() or self.clock.now_s() - start > timeout_s:
                return landed & live
            await asyncio.sleep(self.clock.wall_s(0.2))


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(math.sqrt(np.mean(x * x))) if x.size else float("nan")


@contextlib.asynccontextmanager
async def open_swarm(
    mission: Mission,
    eps: Endpoints,
    *,
    connect_timeout_s: float = 15.0,
    ready_timeout_s: float = 120.0,
) -> AsyncIterator[Swarm]:
    """Connect every drone over one MAVSDK instance, check sysids, wait for health; yields the ``Swarm``.

    Before MAVSDK opens anything, every UDP link is listened to for a moment (``vehicles.heartbeats``): two
    vehicles answering as one sysid on one link are refused (MAVSDK would merge them into one system).

    Timeouts are wall seconds. Closing stops the telemetry pumps and destroys the MAVSDK instance; it does not
    land anything (the flight runtime does that in its own ``finally``).

    Raises:
        VehicleError: two vehicles on one link, a link that cannot be opened, a wrong or missing sysid, or a
            vehicle not ready in time.
    """
    from swarmctl.vehicles.heartbeats import check_one_vehicle_per_link
    from swarmctl.vehicles.mavsdk_link import MavsdkHub

    await check_one_vehicle_per_link(eps.drones, eps.speedup)
    clock = VehicleClock(eps.speedup)
    async with MavsdkHub(clock) as hub:
        links = []
        for ep in eps.drones:
            links.append(await hub.connect(ep.drone_id, ep.url, connect_timeout_s))
        swarm = Swarm(mission, links, clock)
        await swarm.wait_ready(ready_timeout_s)
        yield swarm
