"""Frames: the mission frame (ENU metres about a geodetic origin) <-> lat/lon/alt <-> each vehicle's NED.

The mission frame is x = east, y = north, z = up, in metres about ``mission.origin``. Every vehicle reports
``LOCAL_POSITION_NED`` about its own EKF origin (``GPS_GLOBAL_ORIGIN``), which differs per vehicle (SITL
instances get per-instance ``--home``; real copters set their origin where the EKF first got GPS). Mapping
goes through geodetic coordinates on WGS-84 (pymap3d), so it is exact for any origin offset, not only for the
small offsets a flat-earth approximation would handle.

Velocities are rotated between the two tangent planes (ECEF as the common frame); for origins a few hundred
metres apart the rotation is ~1e-5 rad, but doing it properly keeps the round trip exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
import pymap3d


class HasGeodetic(Protocol):
    """Anything with ``lat_deg``, ``lon_deg`` and ``alt_m`` (``GeoPoint``, the mission's ``Origin``)."""

    @property
    def lat_deg(self) -> float: ...
    @property
    def lon_deg(self) -> float: ...
    @property
    def alt_m(self) -> float: ...


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A WGS-84 point: latitude/longitude in degrees, altitude above the ellipsoid in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


def geodetic_to_enu(
    lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, alt_m: npt.ArrayLike, origin: HasGeodetic
) -> np.ndarray:
    """Geodetic points -> ENU metres about ``origin``.

    Shapes:
        lat_deg, lon_deg, alt_m: (...) (broadcast). Returns (..., 3) = [east, north, up].
    """
    e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)), axis=-1)


def enu_to_geodetic(enu_m: np.ndarray, origin: HasGeodetic) -> np.ndarray:
    """ENU metres about ``origin`` -> geodetic ``[lat_deg, lon_deg, alt_m]``.

    Shapes:
        enu_m: (..., 3). Returns (..., 3).
    """
    enu = np.asarray(enu_m, dtype=np.float64)
    lat, lon, alt = pymap3d.enu2geodetic(
        enu[..., 0], enu[..., 1], enu[..., 2], origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return np.stack([np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float)], axis=-1)


def _enu_vector_between(vec_enu: np.ndarray, src: HasGeodetic, dst: HasGeodetic) -> np.ndarray:
    """Rotate a free vector from the tangent plane at ``src`` into the one at ``dst`` (via ECEF)."""
    v = np.asarray(vec_enu, dtype=np.float64)
    x, y, z = pymap3d.enu2uvw(v[..., 0], v[..., 1], v[..., 2], src.lat_deg, src.lon_deg)
    e, n, u = pymap3d.uvw2enu(x, y, z, dst.lat_deg, dst.lon_deg)
    return np.stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)], axis=-1)


def mission_to_vehicle_ned(pos_enu_m: np.ndarray, mission_origin: HasGeodetic, vehicle_origin: HasGeodetic) -> np.ndarray:
    """Mission-frame positions (ENU about the mission origin) -> one vehicle's NED about its EKF origin.

    Shapes:
        pos_enu_m: (..., 3) = [x east, y north, z up]. Returns (..., 3) = [north, east, down].
    """
    llh = enu_to_geodetic(pos_enu_m, mission_origin)
    e, n, u = pymap3d.geodetic2enu(
        llh[..., 0], llh[..., 1], llh[..., 2], vehicle_origin.lat_deg, vehicle_origin.lon_deg, vehicle_origin.alt_m
    )
    return np.stack([np.asarray(n, float), np.asarray(e, float), -np.asarray(u, float)], axis=-1)


def vehicle_ned_to_mission(pos_ned_m: np.ndarray, vehicle_origin: HasGeodetic, mission_origin: HasGeodetic) -> np.ndarray:
    """One vehicle's NED about its EKF origin -> mission-frame ENU about the mission origin.

    Shapes:
        pos_ned_m: (..., 3) = [north, east, down]. Returns (..., 3) = [x east, y north, z up].
    """
    ned = np.asarray(pos_ned_m, dtype=np.float64)
    enu_vehicle = np.stack([ned[..., 1], ned[..., 0], -ned[..., 2]], axis=-1)
    llh = enu_to_geodetic(enu_vehicle, vehicle_origin)
    return geodetic_to_enu(llh[..., 0], llh[..., 1], llh[..., 2], mission_origin)


def mission_vel_to_vehicle_ned(vel_enu_m_s: np.ndarray, mission_origin: HasGeodetic, vehicle_origin: HasGeodetic) -> np.ndarray:
    """Mission-frame velocity [v_east, v_north, v_up] -> the vehicle's NED velocity [v_n, v_e, v_d].

    Shapes:
        vel_enu_m_s: (..., 3). Returns (..., 3).
    """
    e, n, u = np.moveaxis(_enu_vector_between(vel_enu_m_s, mission_origin, vehicle_origin), -1, 0)
    return np.stack([n, e, -u], axis=-1)


def vehicle_vel_ned_to_mission(vel_ned_m_s: np.ndarray, vehicle_origin: HasGeodetic, mission_origin: HasGeodetic) -> np.ndarray:
    """A vehicle's NED velocity [v_n, v_e, v_d] -> mission-frame velocity [v_east, v_north, v_up].

    Shapes:
        vel_ned_m_s: (..., 3). Returns (..., 3).
    """
    v = np.asarray(vel_ned_m_s, dtype=np.float64)
    enu = np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
    return _enu_vector_between(enu, vehicle_origin, mission_origin)
