"""The ``VehicleLink`` protocol: one connected copter, as the swarm code sees it.

Only ``swarmctl.vehicles.mavsdk_link`` implements it over MAVSDK (and is the only module that imports mavsdk).
A link keeps a timestamped telemetry snapshot up to date from pump tasks; control code reads ``snapshot()``
and never touches a stream. Positions are in the vehicle's own NED about its EKF origin; the swarm converts
them to the mission frame (``swarmctl.geo``).

Time: every stamp is on a ``VehicleClock``: wall-clock monotonic seconds times the SITL speedup (1 for real
copters), so "one control period" and "telemetry older than the timeout" mean vehicle time everywhere.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

from swarmctl.geo import GeoPoint


class VehicleClock:
    """Vehicle time in seconds: ``time.monotonic() * speedup`` (SITL runs ``speedup`` times faster than wall)."""

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)

    def now_s(self) -> float:
        return time.monotonic() * self.speedup

    def wall_s(self, vehicle_s: float) -> float:
        """How many wall seconds ``vehicle_s`` of vehicle time take."""
        return vehicle_s / self.speedup


@dataclass(frozen=True)
class TelemetrySnapshot:
    """The latest of everything a link heard, each with the vehicle time it arrived (NaN: never)."""

    drone_id: int
    stamp_s: float = float("nan")
    """When the last position/velocity sample arrived: the age the safety monitor checks."""
    pos_ned_m: tuple[float, float, float] = (float("nan"),) * 3
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heading_deg: float = 0.0
    relative_alt_m: float = float("nan")
    armed: bool = False
    in_air: bool = False
    flight_mode: str = "UNKNOWN"
    landed_state: str = "UNKNOWN"
    battery_percent: float = float("nan")
    battery_voltage_v: float = float("nan")
    gps_fix: str = "UNKNOWN"
    num_satellites: int = 0
    health: dict[str, bool] = field(default_factory=dict)
    connected: bool = False
    origin: GeoPoint | None = None
    """The EKF origin (GPS_GLOBAL_ORIGIN): the vehicle's NED is about it."""


class VehicleLink(Protocol):
    """One copter. Every awaitable has a timeout and raises ``VehicleError`` naming the drone and URL."""

    drone_id: int
    url: str

    def snapshot(self) -> TelemetrySnapshot:
        """The latest telemetry (never blocks)."""
        ...

    async def wait_ready(self, timeout_s: float) -> None:
        """Wait for armable, GPS, home and EKF origin (and the first position sample)."""
        ...

    async def heartbeat_sysid(self) -> int:
        """The sysid in the vehicle's heartbeats."""
        ...

    async def get_param(self, name: str) -> float | None:
        """A parameter's value, or None if the vehicle does not have it."""
        ...

    async def arm(self) -> None: ...

    async def takeoff(self, relative_alt_m: float) -> None:
        """Switch to GUIDED and take off to ``relative_alt_m`` above home (returns once commanded)."""
        ...

    async def start_guided_control(self) -> None:
        """Start streaming setpoints (MAVSDK offboard, which is GUIDED on ArduCopter) with a zero velocity."""
        ...

    async def goto_ned(self, north_m: float, east_m: float, down_m: float) -> None:
        """Position target in the vehicle's NED, yaw held at the current heading."""
        ...

    async def set_velocity_ned(self, north_m_s: float, east_m_s: float, down_m_s: float = 0.0) -> None:
        """Velocity target in NED, yaw held at the current heading."""
        ...

    async def hold(self) -> None:
        """Zero velocity, staying in GUIDED (not offboard.stop(): that is LOITER, which lands a SITL copter)."""
        ...

    async def land(self, timeout_s: float = 10.0) -> None:
        """Switch to LAND (returns once the vehicle acknowledged, within ``timeout_s`` wall seconds)."""
        ...

    async def return_to_launch(self, timeout_s: float = 10.0) -> None: ...

    def emergency_hold_blocking(self) -> None:
        """Zero the setpoint from another thread, without the event loop (the watchdog's lever)."""
        ...

    def emergency_land_blocking(self) -> None:
        """Command LAND from another thread, without the event loop."""
        ...

    async def close(self) -> None:
        """Stop the pumps (idempotent)."""
        ...
