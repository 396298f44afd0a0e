"""``VehicleLink`` over MAVSDK 4.x (the native binding, ``mavsdk.asyncio``): the only module importing mavsdk.

One ``Mavsdk`` instance serves the whole swarm (``MavsdkHub``); each drone gets its own connection, and its
``System`` is found by sysid (``drone_id + 1``). Facts this code relies on (docs/flying.md, FLIGHT_STACK.md):

- mavsdk 4.x runs every plugin call in the event loop's default executor, so the hub gives the loop its own
  (``DaemonExecutor``): up to 32 threads (a few drones times a few concurrent calls starve the stock 6 on 2
  cores), and none of them can keep the process from exiting when a dead vehicle's call never returns.
- ArduCopter streams nothing until asked (SRn_* default 0): a stream that does not arrive within
  ``STREAM_WAIT_S`` gets its rate requested (position/velocity 10 Hz); streams a parameter file already set
  are left alone (see ``start`` for the ArduCopter SITL crash this avoids).
- MAVSDK maps ArduCopter's GUIDED to OFFBOARD. ``offboard.stop()`` switches to LOITER, which lands a SITL
  copter with no RC; "hold" here is a zero velocity in GUIDED. MAVSDK re-sends the last setpoint at 20 Hz,
  so a hung controller keeps the copter moving: the runtime's watchdog thread uses the *blocking* plugin
  objects (``emergency_hold_blocking``), which work while the event loop is stuck.
- ``arm`` switches a disarmed copter to GUIDED first unless it is in a mode ArduCopter arms in: mavsdk 4.1's
  ``action.arm()`` would otherwise switch a copter left in LAND/RTL by the last flight to its "hold", which
  it maps to BRAKE, and ArduCopter (4.7.0-dev) refuses to arm in BRAKE ("Arm: Mode not armable (BRAKE)").
- ``set_velocity_ned`` sends type_mask 2503: yaw is an absolute heading, so every setpoint carries the
  heading the drone had when guided control started.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import math
import queue
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any, ParamSpec, TypeVar

from mavsdk import logging as mavsdk_logging
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkDirectError, MavlinkMessage
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionNedYaw, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync, TelemetryError
from mavsdk.exceptions import MavsdkError
from mavsdk.plugins.param import ParamResult

from swarmctl.errors import VehicleError
from swarmctl.geo import GeoPoint
from swarmctl.vehicles.link import TelemetrySnapshot, VehicleClock

P = ParamSpec("P")
T = TypeVar("T")

POSITION_RATE_HZ = 10.0
SLOW_RATE_HZ = 2.0
LINK_LOST_AFTER_S = 1.0
"""Wall seconds of MAVSDK reporting the system disconnected before the link counts as lost."""
STREAM_WAIT_S = 1.5
"""Wall seconds a new link waits for streams to arrive unasked before it requests their rates."""
CALL_TIMEOUT_S = 10.0
"""Wall-clock limit for one MAVSDK command (arm, takeoff, mode change, param read)."""
COPTER_GUIDED = 4
"""ArduCopter's custom-mode number for GUIDED (HEARTBEAT.custom_mode)."""
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                    5: "IN_PROGRESS", 6: "CANCELLED"}
ARMABLE_MODES = frozenset({"OFFBOARD", "STABILIZED", "ALTCTL", "POSCTL", "ACRO"})
"""MAVSDK's names for ArduCopter modes that ArduCopter arms in: GUIDED (which MAVSDK calls OFFBOARD),
STABILIZE, ALT_HOLD, POSHOLD, ACRO. "HOLD" is left out on purpose: MAVSDK may show LOITER (armable) or BRAKE
(not armable) under it, and ``arm`` switches anything else to GUIDED, where the takeoff happens anyway."""


def _name(drone_id: int) -> str:
    return f"uav_{drone_id}"


class DaemonExecutor(concurrent.futures.ThreadPoolExecutor):
    """The event loop's default executor while a hub is open: daemon worker threads that shutdown does not
    wait for indefinitely.

    mavsdk 4.x runs every plugin call in the default executor. A call to a vehicle that died (LAND to a killed
    SITL instance) blocks its thread inside the native library long after our ``wait_for`` gave up; a
    ``ThreadPoolExecutor`` then keeps ``asyncio.run`` and the interpreter from exiting (seen: the fly process
    hung > 90 s after writing its summary). Here ``shutdown`` waits at most ``join_timeout_s`` and stuck
    threads die with the process. (A ThreadPoolExecutor subclass only because asyncio 3.11 insists on one;
    every method that runs work is replaced, so the base class never starts a thread.)
    """

    def __init__(self, max_workers: int = 32, join_timeout_s: float = 2.0) -> None:
        super().__init__(max_workers=1)
        self._max = max_workers
        self._join_timeout_s = join_timeout_s
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._workers: list[threading.Thread] = []  # (not the base class's `_threads`: that one is a set)
        self._idle = 0
        self._lock = threading.Lock()
        self._shutdown = False

    def submit(self, fn: Callable[P, T], /, *args: P.args, **kwargs: P.kwargs) -> concurrent.futures.Future[T]:
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot schedule new futures after shutdown")
            fut: concurrent.futures.Future[T] = concurrent.futures.Future()
            self._q.put((fut, fn, args, kwargs))
            if self._idle == 0 and len(self._workers) < self._max:
                t = threading.Thread(target=self._work, name=f"mavsdk-call-{len(self._workers)}", daemon=True)
                self._workers.append(t)
                t.start()
            else:
                self._idle -= 1
            return fut

    def _work(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fut, fn, args, kwargs = item
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn(*args, **kwargs))
                except BaseException as err:  # noqa: BLE001 - handed to the awaiting coroutine
                    fut.set_exception(err)
            with self._lock:
                self._idle += 1

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            self._shutdown = True
            threads = list(self._workers)
        for _ in threads:
            self._q.put(None)
        if wait:
            deadline = time.monotonic() + self._join_timeout_s
            for t in threads:
                t.join(max(0.0, deadline - time.monotonic()))


MAVSDK_LOG_ENV = "SWARMCTL_MAVSDK_LOG"
"""Lowest MAVSDK log level printed on stderr: ``debug``, ``info``, ``warn`` (the default) or ``error``."""


def _filter_mavsdk_log() -> None:
    """Keep MAVSDK's own stderr lines to warnings and errors (its debug and info lines, e.g. every discovered
    component and "land complete", drowned the CLI's output); ``$SWARMCTL_MAVSDK_LOG=debug`` shows them all."""
    import os

    levels = {"debug": 0, "info": 1, "warn": 2, "error": 3}
    floor = levels.get(os.environ.get(MAVSDK_LOG_ENV, "warn").strip().lower(), 2)

    def keep_or_drop(level: mavsdk_logging.LogLevel, message: str, file: str | None, line: int) -> bool:
        return int(level) < floor

    mavsdk_logging.log_subscribe(keep_or_drop)


class MavsdkHub:
    """The swarm's one ``Mavsdk`` instance. Use ``async with MavsdkHub() as hub: link = await hub.connect(...)``."""

    def __init__(self, clock: VehicleClock) -> None:
        self.clock = clock
        self._mavsdk: Mavsdk | None = None
        self._links: list[MavsdkLink] = []
        self._executor: DaemonExecutor | None = None

    async def __aenter__(self) -> MavsdkHub:
        loop = asyncio.get_running_loop()
        self._executor = DaemonExecutor(max_workers=32)
        loop.set_default_executor(self._executor)
        _filter_mavsdk_log()
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Stop every link's pumps and destroy the Mavsdk instance (idempotent)."""
        for link in self._links:
            await link.close()
        self._links.clear()
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
            mavsdk_logging.log_unsubscribe()  # no callback into Python once MAVSDK's threads are gone

    async def _sysids(self) -> dict[int, Any]:
        assert self._mavsdk is not None
        out = {}
        for s in await self._mavsdk.get_systems():
            out[await s.get_system_id()] = s
        return out

    async def connect(self, drone_id: int, url: str, timeout_s: float = 15.0) -> MavsdkLink:
        """Open ``url``, wait for an autopilot heartbeat on it and check it is sysid ``drone_id + 1``.

        Raises:
            VehicleError: a malformed or unusable URL, no heartbeat within ``timeout_s`` (wall seconds), a
                vehicle with another sysid on that URL, or a sysid already taken by another connection.
        """
        if self._mavsdk is None:
            raise RuntimeError("MavsdkHub used outside 'async with'")
        name = _name(drone_id)
        expected = drone_id + 1
        known = set(await self._sysids())
        if expected in known:
            raise VehicleError(
                f"{name}: sysid {expected} is already connected through another URL (before {url})",
                hint="every drone needs its own sysid (SYSID_THISMAV / MAV_SYSID = drone_id + 1)",
            )
        try:
            await asyncio.wait_for(self._mavsdk.add_any_connection(url), timeout_s)
        except MavsdkConnectionError as err:
            raise VehicleError(
                f"{name}: cannot open connection {url!r}: {err}",
                hint="URLs look like udpin://0.0.0.0:14541, tcpout://127.0.0.1:5760 or serial:///dev/ttyAMA0:921600",
            ) from None
        except TimeoutError:
            raise VehicleError(f"{name}: opening {url} took longer than {timeout_s:g} s") from None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            systems = await self._sysids()
            if expected in systems and await systems[expected].has_autopilot():
                break
            strangers = sorted(set(systems) - known - {expected})
            if strangers:
                raise VehicleError(
                    f"{name}: the vehicle on {url} has sysid {strangers[0]}, expected {expected}",
                    hint=f"set SYSID_THISMAV (MAV_SYSID on 4.7+) to {expected} on that vehicle, or fix drones[{drone_id}].connect",
                )
            if loop.time() > deadline:
                raise VehicleError(
                    f"{name}: no heartbeat from an autopilot on {url} within {timeout_s:g} s",
                    hint="is the vehicle (or sitl-up) running, and is the URL's port the one it sends to?",
                )
            await asyncio.sleep(0.05)
        link = MavsdkLink(drone_id, url, systems[expected], self.clock)
        self._links.append(link)
        await link.start()
        return link


class MavsdkLink:
    """One copter over MAVSDK. Implements ``swarmctl.vehicles.link.VehicleLink``."""

    def __init__(self, drone_id: int, url: str, system: Any, clock: VehicleClock) -> None:
        self.drone_id = drone_id
        self.url = url
        self.name = _name(drone_id)
        self.clock = clock
        self._system = system
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.param = ParamAsync(system)
        self.mavlink_direct = MavlinkDirectAsync(system)
        self._snap = TelemetrySnapshot(drone_id=drone_id, connected=True)
        self._tasks: list[asyncio.Task] = []
        self._hold_yaw_deg: float | None = None
        self.rate_warnings: list[str] = []
        self.rates_requested: list[str] = []
        self._seen: set[str] = set()
        self._pos_vel_count = 0
        self._closed = False

    # ---------------------------------------------------------------------------------------------- telemetry
    def snapshot(self) -> TelemetrySnapshot:
        return self._snap

    def _update(self, **fields: Any) -> None:
        self._snap = replace(self._snap, **fields)

    async def start(self) -> None:
        """Start one pump task per stream, then ask for the rates of the streams that stay silent."""
        pumps = {
            "pos_vel": self._pump_pos_vel,
            "position": self._pump_position,
            "heading": self._pump_heading,
            "armed": self._pump_armed,
            "in_air": self._pump_in_air,
            "landed": self._pump_landed,
            "mode": self._pump_mode,
            "battery": self._pump_battery,
            "gps": self._pump_gps,
            "health": self._pump_health,
            "connected": self._pump_connected,
        }
        for label, pump in pumps.items():
            self._tasks.append(asyncio.create_task(self._guard(pump), name=f"{self.name}-{label}"))
        # (MAVSDK stream, its pump, rate). Only LOCAL_POSITION_NED needs the control rate; the rest is status.
        rates = [
            ("position_velocity_ned", "pos_vel", POSITION_RATE_HZ),
            ("position", "position", SLOW_RATE_HZ),
            ("attitude_euler", "heading", SLOW_RATE_HZ),
            ("battery", "battery", SLOW_RATE_HZ),
            ("gps_info", "gps", SLOW_RATE_HZ),
            ("in_air", "in_air", SLOW_RATE_HZ),
            ("landed_state", "landed", SLOW_RATE_HZ),
            ("health", "health", SLOW_RATE_HZ),
        ]
        # Ask only for streams that do not arrive by themselves (SRn_*/MAVn_* parameters, e.g. sitl/swarm.parm).
        # Seen on an ArduCopter SITL dev build (4.7-dev, FPE traps on): MAV_CMD_SET_MESSAGE_INTERVAL for
        # GLOBAL_POSITION_INT at 2 Hz after the others aborted the instance ("Floating point exception"), so
        # a swarm whose parameters already set the rates gets no interval commands at all.
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        n0 = self._pos_vel_count
        while loop.time() < t0 + STREAM_WAIT_S:
            await asyncio.sleep(0.05)
        # Position/velocity must come at the control rate (vehicle time), whatever a parameter file says.
        pos_vel_hz = (self._pos_vel_count - n0) / (loop.time() - t0) / self.clock.speedup
        if pos_vel_hz < 0.8 * POSITION_RATE_HZ:
            self._seen.discard("pos_vel")
        for stream, seen_key, hz in rates:
            if seen_key in self._seen:
                continue
            try:
                await asyncio.wait_for(getattr(self.telemetry, f"set_rate_{stream}")(hz), CALL_TIMEOUT_S)
                self.rates_requested.append(f"{stream} {hz:g} Hz")
            except (TelemetryError, TimeoutError) as err:
                # Not fatal by itself: readiness needs position samples, and a missing stream shows as stale.
                self.rate_warnings.append(f"{stream} at {hz:g} Hz: {type(err).__name__} {err}")

    async def _guard(self, pump: Callable[[], Awaitable[None]]) -> None:
        # A pump that dies must not take the flight down with it: its data just goes stale, which the
        # safety monitor sees. MavsdkError covers the plugin errors; cancellation ends it normally.
        with contextlib.suppress(MavsdkError):
            await pump()

    async def _pump_pos_vel(self) -> None:
        async for pv in self.telemetry.subscribe_position_velocity_ned():
            self._seen.add("pos_vel")
            self._pos_vel_count += 1
            p, v = pv.position, pv.velocity
            self._update(
                stamp_s=self.clock.now_s(),
                pos_ned_m=(p.north_m, p.east_m, p.down_m),
                vel_ned_m_s=(v.north_m_s, v.east_m_s, v.down_m_s),
            )

    async def _pump_position(self) -> None:
        async for pos in self.telemetry.subscribe_position():
            self._seen.add("position")
            self._update(relative_alt_m=pos.relative_altitude_m)

    async def _pump_heading(self) -> None:
        async for att in self.telemetry.subscribe_attitude_euler():
            self._seen.add("heading")
            self._update(heading_deg=att.yaw_deg % 360.0)

    async def _pump_armed(self) -> None:
        async for armed in self.telemetry.subscribe_armed():
            self._seen.add("armed")
            self._update(armed=bool(armed))

    async def _pump_in_air(self) -> None:
        async for in_air in self.telemetry.subscribe_in_air():
            self._seen.add("in_air")
            self._update(in_air=bool(in_air))

    async def _pump_landed(self) -> None:
        async for state in self.telemetry.subscribe_landed_state():
            self._seen.add("landed")
            self._update(landed_state=state.name)

    async def _pump_mode(self) -> None:
        async for mode in self.telemetry.subscribe_flight_mode():
            self._seen.add("mode")
            self._update(flight_mode=mode.name)

    async def _pump_battery(self) -> None:
        async for b in self.telemetry.subscribe_battery():
            self._seen.add("battery")
            self._update(battery_percent=b.remaining_percent, battery_voltage_v=b.voltage_v)

    async def _pump_gps(self) -> None:
        async for g in self.telemetry.subscribe_gps_info():
            self._seen.add("gps")
            self._update(gps_fix=g.fix_type.name, num_satellites=int(g.num_satellites))

    async def _pump_health(self) -> None:
        async for h in self.telemetry.subscribe_health():
            # mavsdk emits health without SYS_STATUS too (all False); only a positive report proves the stream.
            if h.is_global_position_ok or h.is_armable:
                self._seen.add("health")
            self._update(
                health={
                    "armable": bool(h.is_armable),
                    "global_position_ok": bool(h.is_global_position_ok),
                    "home_position_ok": bool(h.is_home_position_ok),
                    "local_position_ok": bool(h.is_local_position_ok),
                }
            )

    async def _pump_connected(self) -> None:
        # Polled rather than subscribed. mavsdk 4.1's is_connected() flickers False for a moment now and then
        # (seen while other connections were added), so a link counts as lost only after LINK_LOST_AFTER_S of
        # continuous False; a really dead vehicle is caught sooner by its stale telemetry anyway.
        lost_since: float | None = None
        while True:
            now = time.monotonic()
            if await self._system.is_connected():
                lost_since = None
                if not self._snap.connected:
                    self._update(connected=True)
            else:
                lost_since = now if lost_since is None else lost_since
                if now - lost_since >= LINK_LOST_AFTER_S and self._snap.connected:
                    self._update(connected=False)
            await asyncio.sleep(0.1)

    # ---------------------------------------------------------------------------------------------- readiness
    async def wait_ready(self, timeout_s: float) -> None:
        """Wait (wall seconds) until armable, GPS ok, home ok, local position ok, EKF origin known and a
        position sample arrived. Raises ``VehicleError`` listing what is still missing."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            s = self._snap
            missing = [k for k in ("armable", "global_position_ok", "home_position_ok", "local_position_ok")
                       if not s.health.get(k, False)]
            if math.isnan(s.stamp_s):
                missing.append("position samples")
            if s.gps_fix == "UNKNOWN":
                missing.append("GPS_RAW_INT (fix type)")
            if s.origin is None and not missing:
                try:
                    o = await asyncio.wait_for(self.telemetry.get_gps_global_origin(), CALL_TIMEOUT_S)
                    self._update(origin=GeoPoint(o.latitude_deg, o.longitude_deg, o.altitude_m))
                except (TelemetryError, TimeoutError):
                    missing.append("EKF origin (GPS_GLOBAL_ORIGIN)")
            if not missing and self._snap.origin is not None:
                return
            if loop.time() > deadline:
                raise VehicleError(
                    f"{self.name} ({self.url}) not ready after {timeout_s:g} s: waiting for {', '.join(missing)}",
                    hint="a SITL copter needs ~40 s of sim time for its EKF to use GPS; a real one needs a 3D fix",
                )
            await asyncio.sleep(0.1)

    async def heartbeat_sysid(self) -> int:
        """The sysid the vehicle's heartbeats carry (what MAVSDK knows it by)."""
        return int(await self._system.get_system_id())

    async def get_param(self, name: str) -> float | None:
        for getter in (self.param.get_param_float, self.param.get_param_int):
            try:
                return float(await asyncio.wait_for(getter(name), CALL_TIMEOUT_S))
            except ParamError as err:
                if err.result == ParamResult.WRONG_TYPE:
                    continue
                # ArduPilot does not answer a read of a name it lacks: MAVSDK retries, then reports TIMEOUT.
                if err.result in (ParamResult.DOES_NOT_EXIST, ParamResult.TIMEOUT):
                    return None
                raise VehicleError(f"{self.name}: reading parameter {name} failed: {err.result.name}") from None
            except TimeoutError:
                raise VehicleError(f"{self.name}: reading parameter {name} timed out after {CALL_TIMEOUT_S:g} s") from None
        return None

    # ---------------------------------------------------------------------------------------------- actions
    async def _call(self, what: str, coro: Awaitable[Any], timeout_s: float = CALL_TIMEOUT_S) -> None:
        try:
            await asyncio.wait_for(coro, timeout_s)
        except (ActionError, OffboardError) as err:
            raise VehicleError(f"{self.name} ({self.url}): {what} failed: {err.result.name}") from None
        except TimeoutError:
            raise VehicleError(f"{self.name} ({self.url}): {what} got no answer within {timeout_s:g} s") from None

    async def arm(self) -> None:
        """Arm, switching to GUIDED first when the copter sits in a mode ArduCopter does not arm in.

        Forced by mavsdk 4.1.0 with ArduCopter 4.7.0-dev (and the surrogate copter, which copies it): after a
        flight ends with LAND or RTL the disarmed copter stays in that mode, and ``action.arm()`` then switches
        to MAVSDK's "hold", which it maps to ArduCopter BRAKE, where arming is refused ("Arm: Mode not armable
        (BRAKE)", ``arm failed: FAILED``). ArduCopter accepts any mode change while disarmed, so GUIDED is set
        here directly with MAV_CMD_DO_SET_MODE. (Not ``offboard.start()``: its velocity setpoints would cancel
        the GUIDED takeoff that follows.)
        """
        if self._snap.flight_mode not in ARMABLE_MODES:
            await self.set_guided_mode()
        await self._call("arm", self.action.arm())

    async def set_guided_mode(self, timeout_s: float = CALL_TIMEOUT_S) -> None:
        """Switch to ArduCopter GUIDED (custom mode 4) and wait (wall seconds) until telemetry shows it.

        Raises:
            VehicleError: no COMMAND_ACK, a refusal, or telemetry still not showing GUIDED ("OFFBOARD" in
                MAVSDK's names) within ``timeout_s``; the message names the drone, its URL and the mode it is in.
        """
        sysid = self.drone_id + 1
        fields = {"target_system": sysid, "target_component": 1, "command": MAV_CMD_DO_SET_MODE, "confirmation": 0,
                  "param1": float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), "param2": float(COPTER_GUIDED),
                  "param3": 0.0, "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0}
        command = MavlinkMessage(message_name="COMMAND_LONG", target_system_id=sysid, target_component_id=1,
                                 fields_json=json.dumps(fields))
        where = f"{self.name} ({self.url}): switching from {self._snap.flight_mode} to GUIDED before arming"
        hint = "ArduCopter takes any mode while disarmed; is the vehicle armed already, or not an ArduCopter?"
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        try:
            ack = await asyncio.wait_for(self.mavlink_direct.send_command(command), timeout_s)
        except MavlinkDirectError as err:
            raise VehicleError(f"{where} failed: {err.result.name} (no COMMAND_ACK)", hint=hint) from None
        except TimeoutError:
            raise VehicleError(f"{where} got no answer within {timeout_s:g} s", hint=hint) from None
        try:
            result = int(json.loads(ack.fields_json)["result"])
        except (ValueError, KeyError, TypeError):
            raise VehicleError(f"{where}: unreadable COMMAND_ACK {ack.fields_json!r}") from None
        if result != 0:
            raise VehicleError(f"{where} was refused: {MAV_RESULT_NAMES.get(result, result)}", hint=hint)
        while self._snap.flight_mode != "OFFBOARD":
            if loop.time() > deadline:
                raise VehicleError(
                    f"{where}: the mode change was accepted but telemetry still shows {self._snap.flight_mode} "
                    f"after {timeout_s:g} s",
                    hint="are HEARTBEATs still arriving on this link?",
                )
            await asyncio.sleep(0.05)

    async def takeoff(self, relative_alt_m: float) -> None:
        await self._call("set takeoff altitude", self.action.set_takeoff_altitude(float(relative_alt_m)))
        await self._call("takeoff", self.action.takeoff())

    def _yaw(self) -> float:
        if self._hold_yaw_deg is None:
            self._hold_yaw_deg = float(self._snap.heading_deg)
        return self._hold_yaw_deg

    async def start_guided_control(self) -> None:
        # MAVSDK needs a setpoint before offboard.start(); on ArduCopter start means GUIDED (already the mode
        # after takeoff), so this only begins the 20 Hz setpoint stream.
        self._hold_yaw_deg = float(self._snap.heading_deg)
        await self._call("first setpoint", self.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, self._yaw())))
        await self._call("offboard start (GUIDED)", self.offboard.start())

    async def goto_ned(self, north_m: float, east_m: float, down_m: float) -> None:
        await self._call(
            "position target", self.offboard.set_position_ned(PositionNedYaw(north_m, east_m, down_m, self._yaw()))
        )

    async def set_velocity_ned(self, north_m_s: float, east_m_s: float, down_m_s: float = 0.0) -> None:
        await self._call(
            "velocity setpoint",
            self.offboard.set_velocity_ned(VelocityNedYaw(float(north_m_s), float(east_m_s), float(down_m_s), self._yaw())),
        )

    async def hold(self) -> None:
        await self.set_velocity_ned(0.0, 0.0, 0.0)

    async def land(self, timeout_s: float = CALL_TIMEOUT_S) -> None:
        await self._call("land", self.action.land(), timeout_s)

    async def return_to_launch(self, timeout_s: float = CALL_TIMEOUT_S) -> None:
        await self._call("RTL", self.action.return_to_launch(), timeout_s)

    # mavsdk 4.1: each *Async plugin wraps the blocking plugin in ``._plugin``; calling it from the watchdog
    # thread needs no event loop, which is the point (the loop may be the thing that hung).
    def emergency_hold_blocking(self) -> None:
        self.offboard._plugin.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, self._yaw()))

    def emergency_land_blocking(self) -> None:
        self.action._plugin.land()

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, MavsdkError):
                await t
        self._tasks.clear()
