"""Frame conversions: mission ENU <-> geodetic <-> each vehicle's NED."""

import numpy as np
import pymap3d
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.geo import (
    GeoPoint,
    enu_to_geodetic,
    geodetic_to_enu,
    mission_to_vehicle_ned,
    mission_vel_to_vehicle_ned,
    vehicle_ned_to_mission,
    vehicle_vel_ned_to_mission,
)

MISSION = GeoPoint(-35.363262, 149.165237, 584.0)
coord = st.floats(-200.0, 200.0, allow_nan=False)
offset_deg = st.floats(-0.003, 0.003, allow_nan=False)


@given(x=coord, y=coord, z=st.floats(-20, 50), dlat=offset_deg, dlon=offset_deg, dalt=st.floats(-10, 10))
def test_enu_ned_round_trip_is_identity(x, y, z, dlat, dlon, dalt):
    vehicle = GeoPoint(MISSION.lat_deg + dlat, MISSION.lon_deg + dlon, MISSION.alt_m + dalt)
    enu = np.array([x, y, z])
    ned = mission_to_vehicle_ned(enu, MISSION, vehicle)
    back = vehicle_ned_to_mission(ned, vehicle, MISSION)
    assert np.abs(back - enu).max() < 1e-6


@given(vx=st.floats(-5, 5), vy=st.floats(-5, 5), vz=st.floats(-2, 2), dlat=offset_deg, dlon=offset_deg)
def test_velocity_round_trip_is_identity(vx, vy, vz, dlat, dlon):
    vehicle = GeoPoint(MISSION.lat_deg + dlat, MISSION.lon_deg + dlon, MISSION.alt_m)
    v = np.array([vx, vy, vz])
    back = vehicle_vel_ned_to_mission(mission_vel_to_vehicle_ned(v, MISSION, vehicle), vehicle, MISSION)
    assert np.abs(back - v).max() < 1e-9


def test_same_origin_is_an_axis_swap():
    ned = mission_to_vehicle_ned(np.array([3.0, 4.0, 5.0]), MISSION, MISSION)
    np.testing.assert_allclose(ned, [4.0, 3.0, -5.0], atol=1e-6)
    v = mission_vel_to_vehicle_ned(np.array([1.0, 2.0, 0.5]), MISSION, MISSION)
    np.testing.assert_allclose(v, [2.0, 1.0, -0.5], atol=1e-12)


def test_vehicle_origin_offset_shifts_ned():
    # A vehicle whose EKF origin is 10 m north of the mission origin sees the mission origin 10 m south.
    lat, lon, alt = pymap3d.enu2geodetic(0.0, 10.0, 0.0, MISSION.lat_deg, MISSION.lon_deg, MISSION.alt_m)
    vehicle = GeoPoint(float(lat), float(lon), float(alt))
    ned = mission_to_vehicle_ned(np.array([0.0, 0.0, 5.0]), MISSION, vehicle)
    np.testing.assert_allclose(ned, [-10.0, 0.0, -5.0], atol=1e-3)


def test_batched_shapes_and_geodetic_round_trip():
    enu = np.array([[[1.0, 2.0, 3.0], [-4.0, 5.0, 0.0]]])  # (E=1, A=2, 3)
    llh = enu_to_geodetic(enu, MISSION)
    assert llh.shape == (1, 2, 3)
    back = geodetic_to_enu(llh[..., 0], llh[..., 1], llh[..., 2], MISSION)
    np.testing.assert_allclose(back, enu, atol=1e-6)
