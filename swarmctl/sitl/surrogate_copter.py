"""A MAVLink-speaking stand-in for one ``arducopter`` SITL process (``python -m swarmctl.sitl.surrogate_copter``).

It takes the command-line flags swarmctl passes to ArduCopter SITL (``-I``, ``--home``, ``--sysid``,
``--speedup``, ``--defaults``, ``--serialN``, ``--model``, ``-w``) and speaks MAVLink 2 (pymavlink) on UDP
client links the way ArduCopter does for everything swarmctl uses: HEARTBEAT with copter custom modes,
SYS_STATUS with the pre-arm bit after a boot delay, GPS and position messages, HOME_POSITION,
COMMAND_ACK, PARAM_VALUE; modes GUIDED/LOITER/RTL/LAND/BRAKE/STABILIZE, arming, takeoff, GUIDED position
and velocity targets with GUID_TIMEOUT, message intervals and stream-rate parameters.

Horizontal motion uses ``swarmctl.sim.dynamics`` (the mission's model of the GUIDED velocity loop, its delay
velocity loop), so a policy behaves here as on the surrogate. Vertical motion is a simple rate-limited
climb or descent. Time runs at ``speedup`` times wall time; every duration below is vehicle (sim) time.

It deliberately reproduces the ArduCopter behaviours that bite clients (checked against a real ArduCopter
4.7.0-dev SITL, docs/sitl.md): stream rates are 0 until requested (only HEARTBEAT and event messages are
sent), the pre-arm bit only comes once the EKF uses GPS after the boot delay, so nothing arms before the
position is available; a mode change is accepted while disarmed (as ArduCopter does) and, once armed,
GUIDED/LOITER/RTL/BRAKE are refused ("requires position") without a position; a velocity target times out
after GUID_TIMEOUT (the copter brakes to a hover, still in GUIDED), and LOITER without RC input descends and
lands. What it does not model is listed in docs/sitl.md.

This is a process entry point: it logs to stdout and exits 0 on SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import selectors
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from swarmctl.errors import SwarmctlError  # noqa: E402
from swarmctl.sim.dynamics import DynamicsParams, GuidedStepper  # noqa: E402
from swarmctl.sitl.params import STREAM_GROUPS, old_name, read_param_file  # noqa: E402

log = logging.getLogger("surrogate_copter")

# ArduCopter custom-mode numbers (the HEARTBEAT custom_mode field).
MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "POSHOLD": 16,
    "BRAKE": 17,
    "SMART_RTL": 21,
}
MODE_NAMES = {v: k for k, v in MODES.items()}
STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE = 0, 4, 5, 6, 9, 17
MODELLED_MODES = {STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE}
NEEDS_POSITION = {GUIDED, LOITER, RTL, BRAKE}
ARMABLE_MODES = {STABILIZE, GUIDED, LOITER}

ARM_FORCE_MAGIC = 2989
DISARM_FORCE_MAGIC = 21196
DEFAULT_HOME = (-35.363262, 149.165237, 584.0, 353.0)  # ArduPilot's SITL default (CMAC)
FIRMWARE_VERSION = (4, 5, 7)  # the ArduCopter release whose behaviour this imitates

# Stream-rate groups (SRn_<GROUP>) and the messages each one carries, as ArduCopter groups them.
STREAM_MESSAGES: dict[str, tuple[int, ...]] = {
    "EXT_STAT": (mav.MAVLINK_MSG_ID_SYS_STATUS, mav.MAVLINK_MSG_ID_GPS_RAW_INT),
    "POSITION": (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    "EXTRA1": (mav.MAVLINK_MSG_ID_ATTITUDE,),
    "EXTRA2": (mav.MAVLINK_MSG_ID_VFR_HUD,),
    "EXTRA3": (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mav.MAVLINK_MSG_ID_SYSTEM_TIME),
}
# REQUEST_DATA_STREAM stream ids -> groups.
DATA_STREAM_GROUPS: dict[int, tuple[str, ...]] = {
    mav.MAV_DATA_STREAM_ALL: STREAM_GROUPS,
    mav.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_SENS",),
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("EXT_STAT",),
    mav.MAV_DATA_STREAM_RC_CHANNELS: ("RC_CHAN",),
    mav.MAV_DATA_STREAM_RAW_CONTROLLER: ("RAW_CTRL",),
    mav.MAV_DATA_STREAM_POSITION: ("POSITION",),
    mav.MAV_DATA_STREAM_EXTRA1: ("EXTRA1",),
    mav.MAV_DATA_STREAM_EXTRA2: ("EXTRA2",),
    mav.MAV_DATA_STREAM_EXTRA3: ("EXTRA3",),
}
GROUP_OF_MESSAGE = {msg_id: g for g, ids in STREAM_MESSAGES.items() for msg_id in ids}
# Messages sent only on request (REQUEST_MESSAGE / SET_MESSAGE_INTERVAL) or on events.
REQUESTABLE = {
    mav.MAVLINK_MSG_ID_HEARTBEAT,
    mav.MAVLINK_MSG_ID_HOME_POSITION,
    mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    *GROUP_OF_MESSAGE,
}

# Sensor bits of SYS_STATUS.
_SENSORS_BASE = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    | mav.MAV_SYS_STATUS_LOGGING
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
)
_SENSORS_PRESENT = _SENSORS_BASE | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_PREARM_CHECK

_EKF_ATTITUDE_ONLY = mav.EKF_ATTITUDE | mav.EKF_CONST_POS_MODE
_EKF_GPS = (
    mav.EKF_ATTITUDE
    | mav.EKF_VELOCITY_HORIZ
    | mav.EKF_VELOCITY_VERT
    | mav.EKF_POS_HORIZ_REL
    | mav.EKF_POS_HORIZ_ABS
    | mav.EKF_POS_VERT_ABS
    | mav.EKF_PRED_POS_HORIZ_REL
    | mav.EKF_PRED_POS_HORIZ_ABS
)

# (default value, MAV_PARAM_TYPE) of every parameter the surrogate models, under its pre-4.7 name.
_I8, _I16, _I32, _F = (
    mav.MAV_PARAM_TYPE_INT8,
    mav.MAV_PARAM_TYPE_INT16,
    mav.MAV_PARAM_TYPE_INT32,
    mav.MAV_PARAM_TYPE_REAL32,
)
PARAM_DEFAULTS: dict[str, tuple[float, int]] = {
    "SYSID_THISMAV": (1, _I16),
    "SYSID_MYGCS": (255, _I16),
    "FORMAT_VERSION": (120, _I16),
    "FRAME_CLASS": (1, _I8),
    "FRAME_TYPE": (1, _I8),
    "ARMING_CHECK": (1, _I32),
    "DISARM_DELAY": (10, _I8),
    "GUID_TIMEOUT": (3.0, _F),
    "FS_GCS_ENABLE": (0, _I8),
    "FS_GCS_TIMEOUT": (5.0, _F),
    "FENCE_ENABLE": (0, _I8),
    "FENCE_TYPE": (7, _I8),
    "FENCE_ACTION": (1, _I8),
    "FENCE_RADIUS": (300.0, _F),
    "FENCE_ALT_MAX": (100.0, _F),
    "FENCE_MARGIN": (2.0, _F),
    "WPNAV_SPEED": (500.0, _F),
    "WPNAV_SPEED_UP": (250.0, _F),
    "WPNAV_SPEED_DN": (150.0, _F),
    "WPNAV_ACCEL": (250.0, _F),
    "PILOT_SPEED_UP": (250, _I16),
    "PILOT_SPEED_DN": (0, _I16),
    "LAND_SPEED": (50, _I16),
    "LAND_SPEED_HIGH": (0, _I16),
    "LAND_ALT_LOW": (1000, _I16),
    "RTL_ALT": (1500, _I32),
    "RTL_SPEED": (0, _I16),
    **{f"SR{n}_{g}": (0, _I16) for n in range(7) for g in STREAM_GROUPS},
}


class ParamStore:
    """The vehicle's parameters: pre-4.7 names are canonical, 4.7+ names are accepted as aliases.

    Names the surrogate does not model are kept (as REAL32) when they come from a defaults file, so
    clients can read back what they wrote; PARAM_SET of an unknown name is ignored, as ArduPilot does.
    """

    def __init__(self) -> None:
        self._values: dict[str, float] = {k: float(v) for k, (v, _) in PARAM_DEFAULTS.items()}
        self._types: dict[str, int] = {k: t for k, (_, t) in PARAM_DEFAULTS.items()}

    def resolve(self, name: str) -> tuple[str, float] | None:
        """(canonical name, factor) with value_as_named = canonical_value * factor, or None if unknown."""
        if name in self._values:
            return name, 1.0
        old = old_name(name)
        if old is not None and old[0] in self._values:
            return old[0], 1.0 / old[1]
        return None

    def get(self, name: str) -> float:
        """The value under ``name`` (either family). Raises KeyError for unknown names."""
        r = self.resolve(name)
        if r is None:
            raise KeyError(name)
        return self._values[r[0]] * r[1]

    def set(self, name: str, value: float, *, create: bool = False) -> bool:
        """Set a parameter by either name; returns False (and changes nothing) for an unknown name."""
        r = self.resolve(name)
        if r is None:
            if not create:
                return False
            old = old_name(name)
            canonical, factor = (old[0], 1.0 / old[1]) if old else (name, 1.0)
            self._values[canonical] = 0.0
            self._types[canonical] = _F
            r = (canonical, factor)
        canonical, factor = r
        v = float(value) / factor
        if self._types[canonical] != _F:
            v = float(round(v))
        self._values[canonical] = v
        return True

    def type_of(self, name: str) -> int:
        """MAV_PARAM_TYPE of a known parameter."""
        r = self.resolve(name)
        return self._types[r[0]] if r else _F

    def names(self) -> list[str]:
        """Canonical names in index order."""
        return list(self._values)

    def load_file(self, path: Path) -> tuple[int, list[str]]:
        """Apply a defaults file; returns (number applied, names it did not know but kept)."""
        kept: list[str] = []
        lines = read_param_file(path)
        for line in lines:
            if self.resolve(line.name) is None:
                kept.append(line.name)
            self.set(line.name, line.value, create=True)
        return len(lines), kept


@dataclass
class Link:
    """One MAVLink channel: a UDP client socket connected to ``dest`` (ArduPilot's ``udpclient:ip:port``)."""

    index: int
    spec: str
    dest: tuple[str, int]
    sock: socket.socket
    mav: mav.MAVLink
    intervals_s: dict[int, float | None] = field(default_factory=dict)  # SET_MESSAGE_INTERVAL overrides
    next_due_s: dict[int, float] = field(default_factory=dict)


def parse_serial_spec(spec: str) -> tuple[str, int] | None:
    """``udpclient:IP[:PORT]`` -> (ip, port); ``none`` -> None. Other ArduPilot specs are not modelled.

    Raises:
        ValueError: a spec the surrogate does not implement (tcp listeners, uarts, multicast).
    """
    if spec == "none":
        return None
    kind, _, rest = spec.partition(":")
    if kind != "udpclient" or not rest:
        raise ValueError(f"serial spec {spec!r} is not modelled; use udpclient:IP[:PORT] or none")
    host, _, port = rest.partition(":")
    return host, int(port) if port else 14550


def _i32(x: float) -> int:
    return int(round(x))


@dataclass
class VehicleState:
    """Kinematic and flight state; horizontal in ENU metres about the EKF origin (= home)."""

    pos_en_m: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    vel_en_m_s: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    alt_m: float = 0.0  # above home, up
    vz_up_m_s: float = 0.0
    yaw_rad: float = 0.0
    armed: bool = False
    armed_at_s: float = 0.0
    landed_since_s: float = 0.0
    mode: int = STABILIZE
    takeoff_alt_m: float | None = None
    takeoff_starts_s: float = 0.0
    guided_kind: str = "hold"  # hold | pos | vel | brake
    guided_pos_enu_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    guided_vel_enu_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    guided_vel_at_s: float = 0.0
    hold_enu_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rtl_phase: str = "climb"
    touchdown_s: float | None = None
    speed_override_m_s: float | None = None
    gcs_heartbeat_s: float | None = None
    gcs_failsafe: bool = False
    fence_breached: bool = False

    @property
    def on_ground(self) -> bool:
        return self.alt_m <= 0.0 and self.vz_up_m_s <= 0.0


class SurrogateCopter:
    """One simulated ArduCopter: parameters, boot timeline, flight modes, physics and MAVLink links."""

    def __init__(
        self,
        *,
        home: tuple[float, float, float, float],
        sysid: int | None,
        instance: int,
        speedup: float,
        defaults: Sequence[Path],
        serials: dict[int, str],
        boot_delay_s: float,
        dynamics: DynamicsParams,
    ) -> None:
        self.home = home
        self.instance = instance
        self.speedup = speedup
        self.params = ParamStore()
        self.params.set("WPNAV_SPEED", dynamics.max_speed_m_s * 100.0)
        for path in defaults:
            n, kept = self.params.load_file(path)
            log.info("loaded %d parameters from %s", n, path)
            if kept:
                log.info("kept %d parameters the surrogate does not model: %s", len(kept), " ".join(kept))
        if sysid is not None:
            self.params.set("SYSID_THISMAV", sysid)
        self.sysid = int(self.params.get("SYSID_THISMAV"))
        self.dynamics = dynamics
        self.tick_s = dynamics.control_period_s / dynamics.substeps
        self._stepper: GuidedStepper | None = None
        self._stepper_key: tuple[float, float] | None = None
        self._delay_line: list[tuple[float, np.ndarray]] = []
        self._delayed_cmd = np.zeros((1, 2))  # before the first command is old enough: hover
        # Boot timeline in vehicle seconds, proportioned like ArduCopter 4.7.0-dev SITL at speedup 1 (measured,
        # docs/sitl.md): GPS fix 10 s, EKF origin 20 s, EKF using GPS 42 s, and the pre-arm bit with it
        # ("PreArm: Need Position Estimate" until then; 4.5.7 had set it earlier, at ~24 s).
        self.boot_delay_s = boot_delay_s
        self.gps_fix_s = 0.24 * boot_delay_s
        self.origin_s = 0.48 * boot_delay_s
        self.position_s = boot_delay_s
        self.prearm_s = boot_delay_s
        self._events_done: set[str] = set()
        self.s = VehicleState(yaw_rad=math.radians(home[3]))
        self.links: list[Link] = []
        for index in sorted(serials):
            dest = parse_serial_spec(serials[index])
            if dest is None:
                continue
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1" if dest[0].startswith("127.") else "", 0))
            # Connected, as ArduPilot's udpclient is (HALSITL::UARTDriver::_udp_start_client): the socket then
            # shows the destination in /proc/net/udp (sitl-up's port check sees this copter there), and only
            # the client at that address is heard.
            sock.connect(dest)
            sock.setblocking(False)
            m = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
            m.robust_parsing = True
            self.links.append(Link(index, serials[index], dest, sock, m))
        self._t0_wall = time.monotonic()
        self._stop = False

    # ------------------------------------------------------------------ time and boot state
    def now_s(self) -> float:
        """Vehicle time since boot, seconds (wall time since start times speedup)."""
        return (time.monotonic() - self._t0_wall) * self.speedup

    def gps_ok(self, now_s: float) -> bool:
        return now_s >= self.gps_fix_s

    def home_set(self, now_s: float) -> bool:
        return now_s >= self.origin_s

    def prearm_ok(self, now_s: float) -> bool:
        return now_s >= self.prearm_s

    def position_ok(self, now_s: float) -> bool:
        return now_s >= self.position_s

    def request_stop(self, *_: object) -> None:
        self._stop = True

    # ------------------------------------------------------------------ geometry
    def geodetic(self, e_m: float, n_m: float, up_m: float) -> tuple[float, float, float]:
        import pymap3d

        lat, lon, alt = pymap3d.enu2geodetic(e_m, n_m, up_m, self.home[0], self.home[1], self.home[2])
        return float(lat), float(lon), float(alt)

    # ------------------------------------------------------------------ sending
    def _send(self, link: Link, msg: mav.MAVLink_message) -> None:
        try:
            link.sock.send(msg.pack(link.mav))
        except OSError as err:  # nobody listening yet, or a full buffer: ArduPilot drops too
            log.debug("send on serial%d failed: %s", link.index, err)

    def _send_all(self, build: Callable[[Link], mav.MAVLink_message]) -> None:
        for link in self.links:
            self._send(link, build(link))

    def statustext(self, severity: int, text: str) -> None:
        log.info("STATUSTEXT %s", text)
        self._send_all(lambda link: link.mav.statustext_encode(severity, text.encode()[:50]))

    def build(self, link: Link, msg_id: int, now_s: float) -> mav.MAVLink_message | None:
        """Encode message ``msg_id`` with the current state, or None if it cannot be sent now."""
        m, s = link.mav, self.s
        boot_ms = int(now_s * 1000) & 0xFFFFFFFF
        e, n = float(s.pos_en_m[0, 0]), float(s.pos_en_m[0, 1])
        ve, vn = float(s.vel_en_m_s[0, 0]), float(s.vel_en_m_s[0, 1])
        heading_cdeg = int(round(math.degrees(s.yaw_rad) % 360 * 100)) % 36000
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return m.heartbeat_encode(*self._heartbeat_fields())
        if msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS_BASE
            if self.gps_ok(now_s):
                health |= mav.MAV_SYS_STATUS_SENSOR_GPS
            if self.home_set(now_s):
                health |= mav.MAV_SYS_STATUS_AHRS
            if self.prearm_ok(now_s):
                health |= mav.MAV_SYS_STATUS_PREARM_CHECK
            return m.sys_status_encode(
                _SENSORS_PRESENT, _SENSORS_PRESENT, health, 200, 12600, 0, 100, 0, 0, 0, 0, 0, 0
            )
        if msg_id == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self.geodetic(e, n, s.alt_m)
            if not self.gps_ok(now_s):
                return m.gps_raw_int_encode(int(now_s * 1e6), mav.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 9999, 9999, 0, 0, 0)
            speed = math.hypot(ve, vn)
            cog = int(round(math.degrees(math.atan2(ve, vn)) % 360 * 100)) % 36000 if speed > 0.2 else 0
            return m.gps_raw_int_encode(
                int(now_s * 1e6), mav.GPS_FIX_TYPE_3D_FIX, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000),
                121, 200, int(round(speed * 100)), cog, 10,
            )
        if msg_id in (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            if not self.position_ok(now_s):  # ArduCopter sends no position until the EKF uses GPS
                return None
            if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                return m.local_position_ned_encode(boot_ms, n, e, -s.alt_m, vn, ve, -s.vz_up_m_s)
            lat, lon, alt = self.geodetic(e, n, s.alt_m)
            return m.global_position_int_encode(
                boot_ms, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), _i32(s.alt_m * 1000),
                _i32(vn * 100), _i32(ve * 100), _i32(-s.vz_up_m_s * 100), heading_cdeg,
            )
        if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
            return m.attitude_encode(boot_ms, 0.0, 0.0, _wrap_pi(s.yaw_rad), 0.0, 0.0, 0.0)
        if msg_id == mav.MAVLINK_MSG_ID_VFR_HUD:
            return m.vfr_hud_encode(
                0.0, float(math.hypot(ve, vn)), heading_cdeg // 100, 0 if s.on_ground else 50,
                self.home[2] + s.alt_m, s.vz_up_m_s,
            )
        if msg_id == mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            flags = _EKF_GPS if self.position_ok(now_s) else _EKF_ATTITUDE_ONLY
            return m.ekf_status_report_encode(flags, 0.01, 0.01, 0.01, 0.01, 0.0)
        if msg_id == mav.MAVLINK_MSG_ID_SYSTEM_TIME:
            return m.system_time_encode(int(time.time() * 1e6), boot_ms)
        if msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return m.extended_sys_state_encode(mav.MAV_VTOL_STATE_MC, self._landed_state())
        if msg_id in (mav.MAVLINK_MSG_ID_HOME_POSITION, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            if not self.home_set(now_s):
                return None
            lat, lon, alt = (_i32(self.home[0] * 1e7), _i32(self.home[1] * 1e7), _i32(self.home[2] * 1000))
            if msg_id == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                return m.gps_global_origin_encode(lat, lon, alt, int(now_s * 1e6))
            return m.home_position_encode(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                          int(now_s * 1e6))
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            major, minor, patch = FIRMWARE_VERSION
            caps = (
                mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            )
            sw = (major << 24) | (minor << 16) | (patch << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL
            return m.autopilot_version_encode(
                caps, sw, 0, 0, 0, list(b"surrogt"[:8].ljust(8, b"\0")), [0] * 8, [0] * 8, 0, 0, self.sysid
            )
        return None

    def _heartbeat_fields(self) -> tuple[int, int, int, int, int]:
        s = self.s
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if s.mode in (GUIDED, RTL, LAND):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if s.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if s.armed else mav.MAV_STATE_STANDBY
        if s.gcs_failsafe:
            status = mav.MAV_STATE_CRITICAL
        return mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, s.mode, status

    def _landed_state(self) -> int:
        s = self.s
        if s.on_ground:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if s.takeoff_alt_m is not None:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if s.mode == LAND or (s.mode == RTL and s.rtl_phase == "land"):
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def rate_hz(self, link: Link, msg_id: int) -> float:
        """The rate this link sends ``msg_id`` at: a SET_MESSAGE_INTERVAL override, else SR<n>_<group>."""
        if msg_id in link.intervals_s:
            interval = link.intervals_s[msg_id]
            return 0.0 if interval is None else 1.0 / interval
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return 1.0
        group = GROUP_OF_MESSAGE.get(msg_id)
        if group is None:
            return 0.0
        try:
            return max(0.0, self.params.get(f"SR{link.index}_{group}"))
        except KeyError:
            return 0.0

    def service_streams(self, now_s: float) -> float:
        """Send every message that is due; returns the vehicle time of the next one due."""
        next_due = now_s + 1.0
        for link in self.links:
            ids = {mav.MAVLINK_MSG_ID_HEARTBEAT, *GROUP_OF_MESSAGE, *link.intervals_s}
            for msg_id in ids:
                rate = self.rate_hz(link, msg_id)
                if rate <= 0:
                    link.next_due_s.pop(msg_id, None)
                    continue
                period = 1.0 / min(rate, 400.0)
                due = link.next_due_s.get(msg_id, now_s)
                if due <= now_s:
                    msg = self.build(link, msg_id, now_s)
                    if msg is not None:
                        self._send(link, msg)
                    due = due + period if due + period > now_s else now_s + period
                    link.next_due_s[msg_id] = due
                next_due = min(next_due, due)
        return next_due

    # ------------------------------------------------------------------ boot events
    def boot_events(self, now_s: float) -> None:
        def once(key: str, when_s: float, fn: Callable[[], object]) -> None:
            if key not in self._events_done and now_s >= when_s:
                self._events_done.add(key)
                fn()

        once("boot", 0.0, lambda: self.statustext(
            mav.MAV_SEVERITY_INFO, "ArduCopter V{}.{}.{} (swarmctl surrogate)".format(*FIRMWARE_VERSION)))
        once("gps", self.gps_fix_s, lambda: self.statustext(mav.MAV_SEVERITY_INFO, "GPS 1: detected, 3D fix"))
        once("origin", self.origin_s, self._on_origin)
        once("ekf", self.position_s, lambda: self.statustext(mav.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS"))

    def _on_origin(self) -> None:
        now = self.now_s()
        self.statustext(mav.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        for msg_id in (mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mav.MAVLINK_MSG_ID_HOME_POSITION):
            for link in self.links:
                msg = self.build(link, msg_id, now)
                if msg is not None:
                    self._send(link, msg)

    # ------------------------------------------------------------------ modes, arming, commands
    def set_mode(self, mode: int, now_s: float) -> tuple[bool, str]:
        """Try a mode change; returns (accepted, reason)."""
        s = self.s
        if mode not in MODE_NAMES:
            return False, f"Mode change failed: unknown mode {mode}"
        name = MODE_NAMES[mode]
        if mode not in MODELLED_MODES:
            return False, f"Mode change failed: {name} is not modelled by the surrogate copter"
        # ArduCopter skips its mode checks while disarmed (mode.cpp: ignore_checks = !armed; the arming
        # checks cover it): a disarmed copter enters GUIDED before the EKF uses GPS, an armed one does not.
        if mode in NEEDS_POSITION and s.armed and not self.position_ok(now_s):
            return False, f"Mode change to {name} failed: requires position"
        if mode == s.mode:
            return True, ""
        self._enter_mode(mode)
        log.info("mode %s", name)
        return True, ""

    def _enter_mode(self, mode: int) -> None:
        s = self.s
        s.mode = mode
        s.takeoff_alt_m = None
        here = np.array([s.pos_en_m[0, 0], s.pos_en_m[0, 1], s.alt_m])
        s.hold_enu_m = here
        s.guided_kind = "hold"
        s.guided_pos_enu_m = here.copy()
        s.rtl_phase = "climb"
        s.touchdown_s = None

    def arm(self, arm: bool, force: bool, now_s: float) -> tuple[bool, str]:
        s = self.s
        if arm:
            if s.armed:
                return True, ""
            if not force:
                if not self.gps_ok(now_s):
                    return False, "PreArm: GPS 1: Bad fix"
                if not self.prearm_ok(now_s):
                    return False, "PreArm: Need Position Estimate"
                if s.mode not in ARMABLE_MODES:
                    return False, f"Arm: Mode not armable ({MODE_NAMES[s.mode]})"
                if s.mode in NEEDS_POSITION and not self.position_ok(now_s):
                    return False, "Arm: Need Position Estimate"
            s.armed = True
            s.armed_at_s = now_s
            s.landed_since_s = now_s
            s.gcs_failsafe = False
            log.info("armed in %s", MODE_NAMES[s.mode])
            return True, ""
        if not s.armed:
            return True, ""
        if not s.on_ground and not force:
            return False, "Disarm: vehicle is flying"
        self._disarm("disarm command")
        return True, ""

    def _disarm(self, why: str) -> None:
        s = self.s
        s.armed = False
        s.takeoff_alt_m = None
        if s.alt_m > 0:  # a forced disarm in the air: it falls; the surrogate puts it on the ground
            s.alt_m = 0.0
        s.vz_up_m_s = 0.0
        s.vel_en_m_s[:] = 0.0
        self.statustext(mav.MAV_SEVERITY_INFO, f"Disarming motors ({why})")

    def takeoff(self, alt_m: float, now_s: float) -> tuple[bool, str]:
        s = self.s
        if s.mode != GUIDED:
            return False, "Takeoff: mode is not GUIDED"
        if not s.armed:
            return False, "Takeoff: not armed"
        if not s.on_ground:
            return False, "Takeoff: already flying"
        if not alt_m > 0:
            return False, "Takeoff: altitude must be positive"
        s.takeoff_alt_m = float(alt_m)
        s.takeoff_starts_s = now_s + 1.0  # motor spool-up
        s.guided_kind = "hold"
        s.guided_pos_enu_m = np.array([s.pos_en_m[0, 0], s.pos_en_m[0, 1], float(alt_m)])
        return True, ""

    def handle_command(self, link: Link, msg: mav.MAVLink_message, now_s: float) -> None:
        cmd = msg.command
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        result, text = self.command_result(link, cmd, p, now_s)
        if cmd != mav.MAV_CMD_REQUEST_MESSAGE:
            log.info("serial%d %s %d (%s) from %d/%d -> %s", link.index, msg.get_type(), cmd,
                     " ".join(f"{v:g}" for v in p), msg.get_srcSystem(), msg.get_srcComponent(),
                     _RESULT_NAMES.get(result, result))
        if text:
            self.statustext(mav.MAV_SEVERITY_WARNING if result != mav.MAV_RESULT_ACCEPTED else mav.MAV_SEVERITY_INFO,
                            text)
        self._send(link, link.mav.command_ack_encode(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def command_result(self, link: Link, cmd: int, p: list[float], now_s: float) -> tuple[int, str]:
        ok, failed = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_FAILED
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(p[1])) in (ARM_FORCE_MAGIC, DISARM_FORCE_MAGIC)
            accepted, text = self.arm(p[0] > 0.5, force, now_s)
            return (ok if accepted else failed), text
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return failed, "Mode change failed: only custom modes are supported"
            accepted, text = self.set_mode(int(p[1]), now_s)
            return (ok if accepted else failed), text
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            accepted, text = self.takeoff(p[6], now_s)
            return (ok if accepted else failed), text
        if cmd == mav.MAV_CMD_NAV_LAND:
            accepted, text = self.set_mode(LAND, now_s)
            return (ok if accepted else failed), text
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            accepted, text = self.set_mode(RTL, now_s)
            return (ok if accepted else failed), text
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                self.s.speed_override_m_s = float(p[1])
            return ok, ""
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if interval_us < 0:
                link.intervals_s[msg_id] = None
            elif interval_us == 0:
                link.intervals_s.pop(msg_id, None)
            else:
                link.intervals_s[msg_id] = interval_us / 1e6
            link.next_due_s.pop(msg_id, None)
            if msg_id not in REQUESTABLE:
                log.info("interval for message %d accepted but the surrogate never sends it", msg_id)
            return ok, ""
        if cmd in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_GET_HOME_POSITION):
            msg_id = {
                mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                mav.MAV_CMD_GET_HOME_POSITION: mav.MAVLINK_MSG_ID_HOME_POSITION,
            }.get(cmd, int(p[0]))
            out = self.build(link, msg_id, now_s)
            if out is None:
                return failed, ""
            self._send(link, out)
            return ok, ""
        return mav.MAV_RESULT_UNSUPPORTED, ""

    def handle_position_target(self, msg: mav.MAVLink_message, now_s: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: position or velocity targets, in GUIDED only (else ignored)."""
        s = self.s
        if s.mode != GUIDED or not s.armed:
            return
        mask = msg.type_mask
        use_pos = (mask & 0b111) != 0b111
        use_vel = (mask & 0b111000) != 0b111000
        frame = msg.coordinate_frame
        yaw_used = not mask & mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        if frame not in (
            mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED, mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED
        ) or not (use_pos or use_vel):
            s.guided_kind = "brake"  # ArduCopter stops on an unsupported frame or mask
            s.takeoff_alt_m = None
            return
        body = frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED)
        c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)

        def to_ned(x: float, y: float) -> tuple[float, float]:
            return (c * x - sn * y, sn * x + c * y) if body else (x, y)

        if yaw_used:
            s.yaw_rad = float(msg.yaw)
        s.takeoff_alt_m = None
        if use_pos:
            n, e = to_ned(msg.x, msg.y)
            if frame in (mav.MAV_FRAME_LOCAL_OFFSET_NED, mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_BODY_NED):
                n += float(s.pos_en_m[0, 1])
                e += float(s.pos_en_m[0, 0])
                up = s.alt_m - msg.z
            else:
                up = -msg.z
            s.guided_kind = "pos"
            s.guided_pos_enu_m = np.array([e, n, up])
        else:
            vn, ve = to_ned(msg.vx, msg.vy)
            s.guided_kind = "vel"
            s.guided_vel_enu_m_s = np.array([ve, vn, -msg.vz])
            s.guided_vel_at_s = now_s

    def handle_param(self, link: Link, msg: mav.MAVLink_message) -> None:
        t = msg.get_type()
        names = self.params.names()
        if t == "PARAM_REQUEST_LIST":
            for i, name in enumerate(names):
                self._send(link, link.mav.param_value_encode(
                    name.encode(), self.params.get(name), self.params.type_of(name), len(names), i))
            return
        if t == "PARAM_REQUEST_READ":
            name = _param_id(msg.param_id)
            if msg.param_index >= 0 and not name:
                if msg.param_index >= len(names):
                    return
                name = names[msg.param_index]
            r = self.params.resolve(name)
            if r is None:
                return
            self._send(link, link.mav.param_value_encode(
                name.encode(), self.params.get(name), self.params.type_of(name), len(names), names.index(r[0])))
            return
        if t == "PARAM_SET":
            name = _param_id(msg.param_id)
            if not self.params.set(name, msg.param_value):
                log.info("PARAM_SET of unknown parameter %s ignored", name)
                return
            canonical = self.params.resolve(name)[0]  # type: ignore[index]
            names = self.params.names()
            log.info("PARAM_SET %s = %s", name, self.params.get(name))
            value, ptype, index = self.params.get(name), self.params.type_of(name), names.index(canonical)
            self._send_all(lambda lk: lk.mav.param_value_encode(name.encode(), value, ptype, len(names), index))
            self._param_changed(canonical)

    def _param_changed(self, canonical: str) -> None:
        for link in self.links:
            if canonical.startswith(f"SR{link.index}_"):
                link.next_due_s.clear()

    def handle(self, link: Link, msg: mav.MAVLink_message, now_s: float) -> None:
        """Dispatch one received message."""
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.sysid):
            return
        if getattr(msg, "target_component", 0) not in (0, mav.MAV_COMP_ID_AUTOPILOT1):
            return  # addressed to another component of this system (a camera, a gimbal)
        if t == "HEARTBEAT":
            if msg.get_srcSystem() == int(self.params.get("SYSID_MYGCS")):
                self.s.gcs_heartbeat_s = now_s
                if self.s.gcs_failsafe:
                    self.s.gcs_failsafe = False
                    self.statustext(mav.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")
            return
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            self.handle_command(link, msg, now_s)
        elif t == "SET_MODE":
            if not msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                accepted, text = False, "Mode change failed: only custom modes are supported"
            else:
                accepted, text = self.set_mode(msg.custom_mode, now_s)
            if text:
                self.statustext(mav.MAV_SEVERITY_WARNING, text)
            result = mav.MAV_RESULT_ACCEPTED if accepted else mav.MAV_RESULT_FAILED
            # ArduPilot acks SET_MODE with the message id in the command field.
            self._send(link, link.mav.command_ack_encode(mav.MAVLINK_MSG_ID_SET_MODE, result, 0, 0,
                                                         msg.get_srcSystem(), msg.get_srcComponent()))
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self.handle_position_target(msg, now_s)
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self.handle_param(link, msg)
        elif t == "REQUEST_DATA_STREAM":
            rate = msg.req_message_rate if msg.start_stop else 0
            for group in DATA_STREAM_GROUPS.get(msg.req_stream_id, ()):
                self.params.set(f"SR{link.index}_{group}", rate)
            link.next_due_s.clear()

    # ------------------------------------------------------------------ physics
    def max_speed_m_s(self) -> float:
        if self.s.speed_override_m_s is not None:
            return self.s.speed_override_m_s
        return max(0.1, self.params.get("WPNAV_SPEED") / 100.0)

    def _horizontal_stepper(self, speed: float, dt: float) -> GuidedStepper:
        """The mission's dynamics model for one drone at this tick length (rebuilt, keeping the acceleration
        state, when WPNAV_SPEED or the tick changes)."""
        key = (speed, dt)
        if self._stepper is None or self._stepper_key != key:
            d = self.dynamics
            p = DynamicsParams(speed, d.max_accel_m_s2, d.time_constant_s, 1, dt, d.model, 0.0)
            stepper = GuidedStepper(p, (1,), lag=d.model == "lag")
            if self._stepper is not None:
                stepper.acc_m_s2[...] = self._stepper.acc_m_s2
            self._stepper, self._stepper_key = stepper, key
        return self._stepper

    def _delayed(self, cmd_en: np.ndarray, now_s: float) -> np.ndarray:
        """The horizontal command of ``dynamics.delay_s`` ago (the latency between a setpoint and the motion it
        causes, which sitl-identify fits)."""
        delay_s = self.dynamics.delay_s
        if delay_s <= 0.0:
            return cmd_en
        line = self._delay_line
        line.append((now_s, cmd_en.copy()))
        while line and line[0][0] <= now_s - delay_s + 1e-9:  # the newest command old enough is in force
            self._delayed_cmd = line.pop(0)[1]
        return self._delayed_cmd

    def tick(self, dt: float, now_s: float) -> None:
        """Advance the vehicle by ``dt`` vehicle seconds."""
        s = self.s
        cmd_en = np.zeros((1, 2))
        vz_want = 0.0
        here = np.array([s.pos_en_m[0, 0], s.pos_en_m[0, 1], s.alt_m])
        up_max = self.params.get("WPNAV_SPEED_UP") / 100.0
        dn_max = self.params.get("WPNAV_SPEED_DN") / 100.0
        speed = self.max_speed_m_s()

        def toward(target: np.ndarray, v_max: float) -> tuple[np.ndarray, float]:
            err = target - here
            h = err[:2] * 1.0
            nh = float(np.hypot(*h))
            if nh > v_max:
                h = h * (v_max / nh)
            return h[None, :], float(np.clip(err[2] * 1.0, -dn_max, up_max))

        if not s.armed:
            pass
        elif s.mode == GUIDED:
            if s.takeoff_alt_m is not None:
                if now_s >= s.takeoff_starts_s:
                    vz_want = float(np.clip(1.0 * (s.takeoff_alt_m - s.alt_m) + 0.2, -dn_max, up_max))
                    if abs(s.takeoff_alt_m - s.alt_m) < 0.1:
                        s.takeoff_alt_m = None
                        s.guided_kind = "pos"
                        s.guided_pos_enu_m = here.copy()
                cmd_en = self._hold_cmd(s.guided_pos_enu_m)
            elif s.guided_kind == "vel":
                # ArduCopter's ModeGuided::velaccel_control_run (mode_guided.cpp, 4.7.0-dev): a velocity target
                # older than get_timeout_ms() = MAX(GUID_TIMEOUT, 0.1) s is zeroed, the copter stays in GUIDED.
                if now_s - s.guided_vel_at_s > max(self.params.get("GUID_TIMEOUT"), 0.1):
                    s.guided_kind = "brake"
                    log.info("velocity target older than GUID_TIMEOUT: braking to a hover")
                else:
                    cmd_en = s.guided_vel_enu_m_s[None, :2].copy()
                    vz_want = float(np.clip(s.guided_vel_enu_m_s[2], -dn_max, up_max))
            elif s.guided_kind == "pos":
                cmd_en, vz_want = toward(s.guided_pos_enu_m, speed)
            elif s.guided_kind == "hold":
                cmd_en, vz_want = toward(s.guided_pos_enu_m, speed)
            if s.guided_kind == "brake":
                cmd_en = np.zeros((1, 2))
                vz_want = 0.0
            if s.on_ground and vz_want <= 0 and s.takeoff_alt_m is None:
                cmd_en = np.zeros((1, 2))
        elif s.mode == LOITER:
            # No RC input: SITL's throttle sits at minimum, so LOITER descends at the pilot's down speed.
            pilot_dn = self.params.get("PILOT_SPEED_DN") or self.params.get("PILOT_SPEED_UP")
            cmd_en = self._hold_cmd(s.hold_enu_m)
            vz_want = -pilot_dn / 100.0
        elif s.mode == BRAKE:
            vz_want = float(np.clip(s.hold_enu_m[2] - s.alt_m, -dn_max, up_max))
        elif s.mode == STABILIZE:
            vz_want = -3.0  # throttle at minimum: it comes down
        elif s.mode in (LAND, RTL):
            if s.mode == RTL and s.rtl_phase != "land":
                rtl_alt = max(self.params.get("RTL_ALT") / 100.0, 0.0)
                rtl_speed = self.params.get("RTL_SPEED") / 100.0 or speed
                if s.rtl_phase == "climb":
                    target_alt = max(rtl_alt, s.hold_enu_m[2])
                    vz_want = float(np.clip(target_alt - s.alt_m, -dn_max, up_max))
                    if s.alt_m >= target_alt - 0.2:
                        s.rtl_phase = "return"
                        s.hold_enu_m = np.array([0.0, 0.0, s.alt_m])
                    cmd_en = np.zeros((1, 2))
                else:
                    cmd_en, vz_want = toward(np.array([0.0, 0.0, s.hold_enu_m[2]]), rtl_speed)
                    if float(np.hypot(*s.pos_en_m[0])) < 1.0 and float(np.hypot(*s.vel_en_m_s[0])) < 0.3:
                        s.rtl_phase = "land"
            else:
                low_m = self.params.get("LAND_ALT_LOW") / 100.0
                high = (self.params.get("LAND_SPEED_HIGH") or self.params.get("WPNAV_SPEED_DN")) / 100.0
                vz_want = -(high if s.alt_m > low_m else self.params.get("LAND_SPEED") / 100.0)
                cmd_en = np.zeros((1, 2))

        # Horizontal: the surrogate sim's velocity-loop model (the mission's model, its acceleration state and
        # its command delay); only while off the ground.
        cmd_en = self._delayed(cmd_en, now_s)
        if s.armed and (not s.on_ground or vz_want > 0):
            stepper = self._horizontal_stepper(speed, dt)
            pos, vel = np.ascontiguousarray(s.pos_en_m), np.ascontiguousarray(s.vel_en_m_s)
            stepper.step(pos, vel, np.ascontiguousarray(cmd_en))
            s.pos_en_m, s.vel_en_m_s = pos, vel
        else:
            s.vel_en_m_s = np.zeros((1, 2))
            if self._stepper is not None:
                self._stepper.reset()
        # Vertical: rate-limited toward the wanted climb rate.
        max_dvz = 5.0 * dt
        s.vz_up_m_s += float(np.clip(vz_want - s.vz_up_m_s, -max_dvz, max_dvz))
        s.alt_m += s.vz_up_m_s * dt
        if s.alt_m <= 0.0:
            s.alt_m = 0.0
            s.vz_up_m_s = max(0.0, s.vz_up_m_s) if vz_want > 0 else 0.0
        self._after_tick(now_s)

    def _hold_cmd(self, target_enu: np.ndarray) -> np.ndarray:
        err = target_enu[:2] - self.s.pos_en_m[0]
        v = err * 1.0
        n = float(np.hypot(*v))
        vmax = self.max_speed_m_s()
        if n > vmax:
            v = v * (vmax / n)
        return v[None, :]

    def _after_tick(self, now_s: float) -> None:
        s = self.s
        if not s.armed:
            return
        if not s.on_ground or s.takeoff_alt_m is not None:
            s.landed_since_s = now_s
            s.touchdown_s = None
        elif s.mode == LAND or (s.mode == RTL and s.rtl_phase == "land"):
            if s.touchdown_s is None:
                s.touchdown_s = now_s
            elif now_s - s.touchdown_s >= 1.0:
                self._disarm("land complete")
                return
        delay = self.params.get("DISARM_DELAY")
        if s.on_ground and delay > 0 and now_s - s.landed_since_s >= delay:
            self._disarm("auto disarm: landed")
            return
        self._failsafes(now_s)

    def _failsafes(self, now_s: float) -> None:
        s = self.s
        fs = int(self.params.get("FS_GCS_ENABLE"))
        if (
            fs
            and not s.gcs_failsafe
            and s.gcs_heartbeat_s is not None  # ArduCopter only checks once it has heard its GCS
            and now_s - s.gcs_heartbeat_s > self.params.get("FS_GCS_TIMEOUT")
        ):
            s.gcs_failsafe = True
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "GCS Failsafe")
            if not s.on_ground:
                self._enter_mode(LAND if fs in (4, 5) else RTL)
        if int(self.params.get("FENCE_ENABLE")) and not s.fence_breached and not s.on_ground:
            ftype = int(self.params.get("FENCE_TYPE"))
            dist = float(np.hypot(*s.pos_en_m[0]))
            breach = (ftype & 1 and s.alt_m > self.params.get("FENCE_ALT_MAX")) or (
                ftype & 2 and dist > self.params.get("FENCE_RADIUS")
            )
            if breach:
                s.fence_breached = True
                self.statustext(mav.MAV_SEVERITY_CRITICAL, "Fence Breached")
                action = int(self.params.get("FENCE_ACTION"))
                if action == 2:
                    self._enter_mode(LAND)
                elif action == 4:
                    self._enter_mode(BRAKE)
                elif action != 0:
                    self._enter_mode(RTL)

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        """Serve until SIGTERM/SIGINT."""
        sel = selectors.DefaultSelector()
        for link in self.links:
            sel.register(link.sock, selectors.EVENT_READ, link)
        next_tick_s = 0.0
        while not self._stop:
            now = self.now_s()
            self.boot_events(now)
            steps = 0
            while next_tick_s <= now and steps < 2000:
                self.tick(self.tick_s, next_tick_s)
                next_tick_s += self.tick_s
                steps += 1
            if next_tick_s <= now:  # far behind (a stalled machine): drop the backlog
                next_tick_s = now + self.tick_s
            next_stream_s = self.service_streams(now)
            wait_s = max(0.0, (min(next_tick_s, next_stream_s) - self.now_s()) / self.speedup)
            for key, _ in sel.select(min(wait_s, 0.05)):
                self._drain(key.data)
        for link in self.links:
            link.sock.close()
        log.info("stopped")

    def _drain(self, link: Link) -> None:
        while True:
            try:
                data, _ = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # ICMP port unreachable from a client that went away
                log.debug("recv on serial%d: %s", link.index, err)
                return
            try:
                msgs = link.mav.parse_buffer(data) or []
            except mav.MAVError as err:
                log.debug("bad MAVLink on serial%d: %s", link.index, err)
                continue
            now = self.now_s()
            for msg in msgs:
                self.handle(link, msg, now)


_RESULT_NAMES = {num: entry.name for num, entry in mav.enums["MAV_RESULT"].items()}


def _param_id(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\0", 1)[0].strip().upper()


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m swarmctl.sitl.surrogate_copter",
        description="A MAVLink 2 stand-in for one arducopter SITL process (see docs/sitl.md).",
    )
    p.add_argument("-I", "--instance", type=int, default=0, help="instance number (logged only)")
    p.add_argument("--home", default=",".join(str(v) for v in DEFAULT_HOME), help="lat,lon,alt_m,yaw_deg")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (sets SYSID_THISMAV)")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicle time per wall time")
    p.add_argument("--defaults", default="", help="comma-separated parameter files, applied in order")
    p.add_argument("--model", default="quad", help="accepted for arducopter compatibility; always a quad")
    p.add_argument("-w", "--wipe", action="store_true", help="accepted for compatibility (nothing is stored)")
    for n in range(10):
        p.add_argument(f"--serial{n}", default=None, help="udpclient:IP[:PORT] or none" if n == 0 else argparse.SUPPRESS)
    p.add_argument("--boot-delay-s", type=float, default=10.0,
                   help="vehicle seconds until the position is available (GUIDED accepted); the GPS fix, "
                   "EKF origin and pre-arm bit come earlier in ArduCopter 4.5.7's proportions")
    p.add_argument("--dynamics", default=None, metavar="V,A,TAU,SUBSTEPS,PERIOD[,MODEL,DELAY]",
                   help="the surrogate sim's dynamics: max_speed_m_s,max_accel_m_s2,time_constant_s,substeps,"
                   "control_period_s[,model (guided|lag),delay_s] (what sitl-up passes, from the mission)")
    p.add_argument("--mission", type=Path, default=None,
                   help="mission YAML whose dynamics and control period drive the horizontal motion "
                   "(instead of --dynamics)")
    return p


def _join_values(argv: Sequence[str]) -> list[str]:
    """``--home -35.3,149.1,...`` -> ``--home=-35.3,...``: arducopter's getopt takes a value starting with '-',
    argparse would read it as an option."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in ("--home", "--defaults") or (a.startswith("--serial") and "=" not in a):
            nxt = next(it, None)
            out.append(a if nxt is None else f"{a}={nxt}")
        else:
            out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(_join_values(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(stream=sys.stdout, level=logging.INFO, format="%(asctime)s %(message)s")
    try:
        home_parts = [float(x) for x in args.home.split(",")]
    except ValueError:
        print(f"error: --home {args.home!r} is not lat,lon,alt,yaw", file=sys.stderr)
        return 2
    if len(home_parts) == 3:
        home_parts.append(0.0)
    if len(home_parts) != 4:
        print(f"error: --home {args.home!r} is not lat,lon,alt,yaw", file=sys.stderr)
        return 2
    if not args.speedup > 0:
        print(f"error: --speedup must be positive, got {args.speedup}", file=sys.stderr)
        return 2
    serials = {n: getattr(args, f"serial{n}") for n in range(10) if getattr(args, f"serial{n}")}
    if not serials:
        serials = {0: "udpclient:127.0.0.1:14550"}
    for n, spec in serials.items():
        try:
            parse_serial_spec(spec)
        except ValueError as err:
            print(f"error: --serial{n}: {err}", file=sys.stderr)
            return 2
    if args.dynamics is not None:
        try:
            fields = args.dynamics.split(",")
            if len(fields) not in (5, 7):
                raise ValueError(fields)
            v, a, tau, n, period = fields[:5]
            model, delay = (fields[5], float(fields[6])) if len(fields) == 7 else ("lag", 0.0)
            if model not in ("guided", "lag") or delay < 0:
                raise ValueError(model)
            dynamics = DynamicsParams(float(v), float(a), float(tau), int(n), float(period), model, delay)
        except ValueError:
            print(f"error: --dynamics {args.dynamics!r} is not V,A,TAU,SUBSTEPS,PERIOD[,guided|lag,DELAY]",
                  file=sys.stderr)
            return 2
        if min(dynamics.max_speed_m_s, dynamics.max_accel_m_s2, dynamics.time_constant_s,
               dynamics.substeps, dynamics.control_period_s) <= 0:
            print(f"error: --dynamics {args.dynamics!r}: every value must be positive", file=sys.stderr)
            return 2
    elif args.mission is not None:
        from swarmctl.mission import load_mission

        dynamics = DynamicsParams.from_mission(load_mission(args.mission))
    else:
        from swarmctl.mission.models import DynamicsSpec

        d = DynamicsSpec()
        dynamics = DynamicsParams(d.max_speed_m_s, d.max_accel_m_s2, d.time_constant_s, d.substeps, 0.3, d.model,
                                  d.delay_s)
    defaults = [Path(x) for x in args.defaults.split(",") if x]
    try:
        copter = SurrogateCopter(
            home=(home_parts[0], home_parts[1], home_parts[2], home_parts[3]),
            sysid=args.sysid,
            instance=args.instance,
            speedup=args.speedup,
            defaults=defaults,
            serials=serials,
            boot_delay_s=args.boot_delay_s,
            dynamics=dynamics,
        )
    except (OSError, ValueError, SwarmctlError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, copter.request_stop)
    signal.signal(signal.SIGINT, copter.request_stop)
    log.info(
        "surrogate copter: instance %d sysid %d home %s speedup %g boot delay %gs links %s",
        args.instance, copter.sysid, args.home, args.speedup, args.boot_delay_s,
        ", ".join(f"serial{lk.index}->{lk.dest[0]}:{lk.dest[1]}" for lk in copter.links),
    )
    copter.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
