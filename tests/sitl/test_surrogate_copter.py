"""The surrogate copter as a real process on real UDP sockets, driven with pymavlink (MAVSDK: test_launcher.py)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from swarmctl.sim.dynamics import DynamicsParams, make_stepper  # noqa: E402
from swarmctl.sitl import surrogate_copter as sc  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SWARM_PARM = REPO / "swarmctl" / "data" / "swarm.parm"  # sitl/swarm.parm links here
GUIDED, LOITER, STABILIZE = 4, 5, 0
VELOCITY_ONLY = 3527  # type_mask: ignore position, acceleration, yaw and yaw rate


class Copter:
    """A surrogate copter process and a pymavlink client on its SERIAL0."""

    def __init__(self, tmp_path: Path, *extra: str, speedup: float = 10.0, boot_delay_s: float = 3.0,
                 sysid: int = 3, defaults: list[Path] | None = None) -> None:
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        port = self.conn.port.getsockname()[1]
        self.sysid = sysid
        self.speedup = speedup
        argv = [sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "-I", "0", "--sysid", str(sysid),
                "--speedup", str(speedup), "--boot-delay-s", str(boot_delay_s),
                "--serial0", f"udpclient:127.0.0.1:{port}", *extra]
        if defaults:
            argv += ["--defaults", ",".join(str(p) for p in defaults)]
        self.log_path = tmp_path / f"copter{sysid}.log"
        self.proc = subprocess.Popen(argv, stdout=open(self.log_path, "wb"), stderr=subprocess.STDOUT)
        self.texts: list[str] = []

    def recv(self, types: str | list[str], timeout_s: float = 3.0):
        end = time.monotonic() + timeout_s
        types = [types] if isinstance(types, str) else types
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            if m.get_type() in types:
                return m
        return None

    def latest(self, msg_type: str, wall_s: float = 0.3):
        """The newest message of a type after draining what is queued for ``wall_s``."""
        last = None
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            m = self.recv(msg_type, timeout_s=end - time.monotonic())
            if m is not None:
                last = m
        return last

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int | None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.recv("COMMAND_ACK", timeout_s=end - time.monotonic())
            if m is not None and m.command == command:
                return m.result
        return None

    def set_mode(self, mode: int) -> int | None:
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def set_interval(self, msg_id: int, hz: float) -> int | None:
        return self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz if hz > 0 else -1)

    def wait_position_ok(self, timeout_s: float = 5.0) -> None:
        """Until the pre-arm bit (it comes with the EKF's position), then GUIDED. A disarmed ArduCopter accepts
        GUIDED at any time, so an accepted mode change says nothing about the position."""
        end = time.monotonic() + timeout_s
        self.set_interval(mav.MAVLINK_MSG_ID_SYS_STATUS, 10)
        while time.monotonic() < end:
            m = self.recv("SYS_STATUS", 0.2)
            if m is not None and m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK:
                assert self.set_mode(GUIDED) == mav.MAV_RESULT_ACCEPTED
                return
        raise AssertionError("no pre-arm bit")

    def velocity(self, vn: float, ve: float, vd: float = 0.0, mask: int = VELOCITY_ONLY) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, self.sysid, 1, mav.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
        )

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(5)
        finally:
            self.conn.close()


@pytest.fixture
def copter(tmp_path):
    c = Copter(tmp_path)
    assert c.recv("HEARTBEAT") is not None
    yield c
    c.stop()


def take_off(c: Copter, alt_m: float = 5.0) -> None:
    c.set_interval(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    c.wait_position_ok()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m) == mav.MAV_RESULT_ACCEPTED
    end = time.monotonic() + 5
    while time.monotonic() < end:
        m = c.recv("GLOBAL_POSITION_INT")
        if m is not None and m.relative_alt > (alt_m - 0.2) * 1000:
            return
    raise AssertionError("takeoff did not reach the altitude")


def test_heartbeat_streams_and_requests(copter: Copter) -> None:
    hb = copter.recv("HEARTBEAT")
    assert (hb.autopilot, hb.type, hb.custom_mode) == (mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav.MAV_TYPE_QUADROTOR, 0)
    assert hb.get_srcSystem() == 3 and hb.get_srcComponent() == 1
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    seen: set[str] = set()
    end = time.monotonic() + 0.8  # 8 s of vehicle time
    while time.monotonic() < end:
        m = copter.recv(["HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "ATTITUDE"], 0.1)
        if m is not None:
            seen.add(m.get_type())
    assert seen == {"HEARTBEAT"}, "stream rates default to 0: only HEARTBEAT (and event messages)"
    # SET_MESSAGE_INTERVAL starts one message, interval -1 stops it
    assert copter.set_interval(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5) == mav.MAV_RESULT_ACCEPTED
    assert copter.recv("GLOBAL_POSITION_INT", 2) is not None
    assert copter.set_interval(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0) == mav.MAV_RESULT_ACCEPTED
    copter.latest("GLOBAL_POSITION_INT", 0.2)
    assert copter.recv("GLOBAL_POSITION_INT", 0.5) is None
    # REQUEST_DATA_STREAM sets a stream group's rate
    copter.conn.mav.request_data_stream_send(copter.sysid, 1, mav.MAV_DATA_STREAM_EXTENDED_STATUS, 4, 1)
    st = copter.recv("SYS_STATUS", 2)
    assert st is not None and st.onboard_control_sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK
    # REQUEST_MESSAGE: the ack and the message
    copter.conn.mav.command_long_send(copter.sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                      mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    got = {}
    while len(got) < 2:
        m = copter.recv(["COMMAND_ACK", "AUTOPILOT_VERSION"])
        assert m is not None, got
        got[m.get_type()] = m
    assert got["COMMAND_ACK"].result == mav.MAV_RESULT_ACCEPTED
    av = got["AUTOPILOT_VERSION"]
    assert av.flight_sw_version >> 24 == 4
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert copter.command(mav.MAV_CMD_DO_MOTOR_TEST) == mav.MAV_RESULT_UNSUPPORTED, "not modelled: unsupported"


def test_before_position_arming_refused_mode_changes_accepted_while_disarmed(tmp_path: Path) -> None:
    # As a real ArduCopter 4.7.0-dev SITL does (docs/sitl.md): disarmed, GUIDED is accepted before the EKF uses
    # GPS (ArduCopter skips mode checks while disarmed); arming is refused with a PreArm text;
    # an armed copter without a position is refused GUIDED ("Mode change to GUIDED failed: requires position").
    c = Copter(tmp_path, speedup=1.0, boot_delay_s=60.0)
    try:
        assert c.recv("HEARTBEAT") is not None
        assert c.set_mode(GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert c.recv("HEARTBEAT").custom_mode == GUIDED
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
        # the SET_MODE message too; ArduPilot acks it with the message id (11) as the command
        c.conn.mav.set_mode_send(c.sysid, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, STABILIZE)
        ack = c.recv("COMMAND_ACK")
        assert (ack.command, ack.result) == (mav.MAVLINK_MSG_ID_SET_MODE, mav.MAV_RESULT_ACCEPTED)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
        c.latest("STATUSTEXT", 0.2)
        assert any(t.startswith("PreArm: ") for t in c.texts), c.texts
        # force-armed in STABILIZE without a position: now the mode checks apply
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == mav.MAV_RESULT_ACCEPTED
        assert c.set_mode(GUIDED) == mav.MAV_RESULT_FAILED
        c.conn.mav.set_mode_send(c.sysid, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        ack = c.recv("COMMAND_ACK")
        assert (ack.command, ack.result) == (mav.MAVLINK_MSG_ID_SET_MODE, mav.MAV_RESULT_FAILED)
        assert c.recv("HEARTBEAT").custom_mode == STABILIZE
        c.latest("STATUSTEXT", 0.2)
        assert any("Mode change to GUIDED failed: requires position" in t for t in c.texts), c.texts
        c.conn.mav.set_mode_send(c.sysid, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)  # LAND needs no position
        ack = c.recv("COMMAND_ACK")
        assert (ack.command, ack.result) == (mav.MAVLINK_MSG_ID_SET_MODE, mav.MAV_RESULT_ACCEPTED)
        # no position is sent before the EKF uses GPS, even when asked for
        c.set_interval(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10)
        assert c.recv("LOCAL_POSITION_NED", 0.5) is None
        # ...and GPS_GLOBAL_ORIGIN / HOME_POSITION only exist once the origin is set
        assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == mav.MAV_RESULT_FAILED
    finally:
        assert c.stop() == 0


def test_boot_timeline_position_then_prearm(tmp_path: Path) -> None:
    c = Copter(tmp_path, speedup=10.0, boot_delay_s=10.0)  # position and pre-arm at 10 s vehicle time
    try:
        assert c.recv("HEARTBEAT") is not None
        t0 = time.monotonic()
        c.set_interval(mav.MAVLINK_MSG_ID_SYS_STATUS, 10)
        c.set_interval(mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 10)
        prearm_s = position_s = None
        while time.monotonic() - t0 < 3 and (position_s is None or prearm_s is None):
            m = c.recv(["SYS_STATUS", "EKF_STATUS_REPORT"], 0.5)
            if m is None:
                continue
            if m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK:
                prearm_s = prearm_s or time.monotonic() - t0
            if m.get_type() == "EKF_STATUS_REPORT" and m.flags & mav.EKF_POS_HORIZ_ABS:
                position_s = position_s or time.monotonic() - t0
        assert prearm_s is not None and position_s is not None
        # ArduCopter 4.7.0-dev SITL: the pre-arm bit comes with the EKF using GPS, not before (docs/sitl.md)
        assert prearm_s >= position_s - 0.15, (prearm_s, position_s)
        assert 0.3 < position_s < 1.5  # 10 s of vehicle time at 10x, from the first heartbeat
    finally:
        c.stop()


def test_flight_velocity_guid_timeout_position_target_loiter_landing_sigterm(copter: Copter) -> None:
    take_off(copter)
    copter.set_interval(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10)
    start = copter.latest("LOCAL_POSITION_NED")
    for _ in range(10):  # 2 m/s north at 20 Hz wall for 0.5 s = 5 s of vehicle time
        copter.velocity(2.0, 0.0)
        time.sleep(0.05)
    moving = copter.latest("LOCAL_POSITION_NED", 0.05)
    assert moving.vx > 1.5 and abs(moving.vy) < 0.05
    assert moving.x - start.x > 4.0
    # No new setpoint: after GUID_TIMEOUT (3 s default = 0.3 s wall) it brakes to a hover.
    time.sleep(1.0)
    held = copter.latest("LOCAL_POSITION_NED", 0.3)
    assert abs(held.vx) < 0.1 and abs(held.vy) < 0.1
    assert abs(held.z + 5.0) < 0.3, "it holds the altitude"
    # A position target: it goes there (position targets never time out).
    position_only = 0b110111111000  # 3576: use x, y, z
    copter.conn.mav.set_position_target_local_ned_send(
        0, copter.sysid, 1, mav.MAV_FRAME_LOCAL_NED, position_only, 3.0, -4.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    time.sleep(1.5)  # 15 s of vehicle time
    m = copter.latest("LOCAL_POSITION_NED", 0.2)
    assert math.hypot(m.x - 3.0, m.y + 4.0) < 0.3
    # LOITER: setpoints are ignored outside GUIDED...
    assert copter.set_mode(LOITER) == mav.MAV_RESULT_ACCEPTED
    for _ in range(5):
        copter.velocity(2.0, 0.0)
        time.sleep(0.05)
    m = copter.latest("LOCAL_POSITION_NED", 0.1)
    assert abs(m.vx) < 0.2, "SET_POSITION_TARGET_LOCAL_NED is ignored outside GUIDED"
    # ...and with no RC input its throttle is at minimum: it descends (2.5 m/s) and lands within ~3 s.
    end = time.monotonic() + 3
    landed = False
    while time.monotonic() < end and not landed:
        g = copter.recv("GLOBAL_POSITION_INT", 0.5)
        landed = g is not None and g.relative_alt < 50
    assert landed
    # It disarms after DISARM_DELAY (10 s) on the ground.
    end = time.monotonic() + 3
    disarmed = False
    while time.monotonic() < end and not disarmed:
        hb = copter.recv("HEARTBEAT", 0.5)
        disarmed = hb is not None and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert disarmed
    # SIGTERM: a clean, quick exit.
    t0 = time.monotonic()
    assert copter.stop() == 0
    assert time.monotonic() - t0 < 2
    assert "stopped" in copter.log_path.read_text()


def test_params_read_set_and_47_names(tmp_path: Path) -> None:
    extra = tmp_path / "x.parm"
    extra.write_text("SYSID_THISMAV 9\nWPNAV_SPEED 250\nMAV1_POSITION 4\nMY_EXTRA_PARAM 7\n")
    c = Copter(tmp_path, sysid=6, defaults=[SWARM_PARM, extra])
    try:
        hb = c.recv("HEARTBEAT")
        assert hb.get_srcSystem() == 6, "--sysid wins over SYSID_THISMAV from a defaults file"
        assert c.recv("GLOBAL_POSITION_INT", 2) is not None, "MAV1_POSITION (4.7 name of SR0_POSITION) is a rate"

        def read(name: str):
            c.conn.mav.param_request_read_send(6, 1, name.encode(), -1)
            return c.recv("PARAM_VALUE")

        assert read("WP_SPD").param_value == pytest.approx(2.5)  # 4.7 name, m/s
        assert read("WPNAV_SPEED").param_value == pytest.approx(250)
        assert read("MY_EXTRA_PARAM").param_value == 7
        assert read("GUID_TIMEOUT").param_value == pytest.approx(1.0)  # from sitl/swarm.parm
        c.conn.mav.param_set_send(6, 1, b"GUID_TIMEOUT", 0.5, mav.MAV_PARAM_TYPE_REAL32)
        v = c.recv("PARAM_VALUE")
        assert v.param_id == "GUID_TIMEOUT" and v.param_value == pytest.approx(0.5)
        c.conn.mav.param_set_send(6, 1, b"MAV_SYSID", 7, mav.MAV_PARAM_TYPE_INT16)
        assert c.recv("PARAM_VALUE").param_id == "MAV_SYSID"
        assert read("SYSID_THISMAV").param_value == 7
        c.conn.mav.param_request_list_send(6, 1)
        names = set()
        first = c.recv("PARAM_VALUE")
        names.add(first.param_id)
        for _ in range(first.param_count - 1):
            m = c.recv("PARAM_VALUE", 1)
            assert m is not None
            names.add(m.param_id)
        assert {"SYSID_THISMAV", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FENCE_ENABLE", "SR0_POSITION"} <= names
    finally:
        c.stop()


def test_bad_flags_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert sc.main(["--serial0", "tcp:0:wait"]) == 2
    assert "not modelled" in capsys.readouterr().err
    assert sc.main(["--home", "nowhere"]) == 2
    assert "--home" in capsys.readouterr().err
    assert sc.main(["--dynamics", "2,3,0.35"]) == 2
    assert "--dynamics" in capsys.readouterr().err


@pytest.mark.parametrize(("model", "delay_s"), [("lag", 0.0), ("guided", 0.0), ("guided", 0.15)])
def test_horizontal_motion_is_the_surrogate_sims_dynamics(model: str, delay_s: float) -> None:
    """In GUIDED velocity flight the copter follows the surrogate's stepper exactly, tick by tick: the mission's
    model, its acceleration state, and its command delay (here 2 ticks)."""
    p = DynamicsParams(max_speed_m_s=2.0, max_accel_m_s2=3.0, time_constant_s=0.35, substeps=4, control_period_s=0.3,
                       model=model, delay_s=delay_s)
    c = sc.SurrogateCopter(home=sc.DEFAULT_HOME, sysid=1, instance=0, speedup=1.0, defaults=[], serials={},
                           boot_delay_s=0.0, dynamics=p)
    c.params.set("WPNAV_SPEED", 200)
    s = c.s
    s.armed, s.mode, s.alt_m = True, GUIDED, 5.0
    s.guided_kind, s.guided_vel_enu_m_s, s.guided_vel_at_s = "vel", np.array([1.5, -2.5, 0.0]), 0.0
    pos, vel = np.zeros((1, 2)), np.zeros((1, 2))
    cmd = np.array([[1.5, -2.5]])
    stepper = make_stepper(p, (1,))
    t = 0.0
    for _ in range(3):  # three control periods of four substeps each
        stepper.step(pos, vel, cmd)
        for _ in range(p.substeps):
            c.tick(c.tick_s, t)
            t += c.tick_s
    np.testing.assert_allclose(s.pos_en_m, pos, atol=1e-9)
    np.testing.assert_allclose(s.vel_en_m_s, vel, atol=1e-9)
    assert np.hypot(*s.vel_en_m_s[0]) <= 2.0 + 1e-9, "speed capped at WPNAV_SPEED"


def test_param_store_aliases() -> None:
    ps = sc.ParamStore()
    assert ps.set("WP_SPD", 3.0) and ps.get("WPNAV_SPEED") == pytest.approx(300)
    assert ps.set("MAV3_EXTRA1", 4) and ps.get("SR2_EXTRA1") == 4
    assert ps.set("SR0_POSITION", 2.6) and ps.get("SR0_POSITION") == 3, "int params round"
    assert not ps.set("NO_SUCH_PARAM", 1)
    with pytest.raises(KeyError):
        ps.get("NO_SUCH_PARAM")


def _flying_copter(**params: float) -> sc.SurrogateCopter:
    """An in-process copter (no links) hovering at 5 m in GUIDED, for deterministic mode logic."""
    p = DynamicsParams(max_speed_m_s=2.0, max_accel_m_s2=3.0, time_constant_s=0.35, substeps=4, control_period_s=0.3)
    c = sc.SurrogateCopter(home=sc.DEFAULT_HOME, sysid=1, instance=0, speedup=1.0, defaults=[], serials={},
                           boot_delay_s=0.0, dynamics=p)
    for name, value in params.items():
        assert c.params.set(name, value)
    assert c.set_mode(GUIDED, 0.0) == (True, "")
    assert c.arm(True, False, 0.0) == (True, "")
    assert c.takeoff(5.0, 0.0) == (True, "")
    run(c, 0.0, 10.0)
    assert abs(c.s.alt_m - 5.0) < 0.15 and c.s.takeoff_alt_m is None
    return c


def run(c: sc.SurrogateCopter, t0: float, t1: float) -> float:
    t = t0
    while t < t1:
        c.tick(c.tick_s, t)
        t += c.tick_s
    return t


def test_gcs_failsafe_lands_after_the_timeout_once_a_gcs_was_heard() -> None:
    c = _flying_copter(FS_GCS_ENABLE=5, FS_GCS_TIMEOUT=5.0)
    t = run(c, 10.0, 30.0)
    assert c.s.mode == GUIDED, "no failsafe before the first GCS heartbeat (ArduCopter behaves so)"
    c.s.gcs_heartbeat_s = t
    t = run(c, t, t + 4.9)
    assert c.s.mode == GUIDED
    t = run(c, t, t + 0.3)
    assert c.s.mode == 9 and c.s.gcs_failsafe, "FS_GCS_ENABLE 5: land"
    run(c, t, t + 30.0)
    assert c.s.alt_m == 0.0 and not c.s.armed, "landed and disarmed"


def test_fence_breach_lands_and_rtl_returns_home() -> None:
    c = _flying_copter(FENCE_ENABLE=1, FENCE_TYPE=3, FENCE_ACTION=2, FENCE_RADIUS=30.0)
    c.s.guided_kind, c.s.guided_pos_enu_m = "pos", np.array([40.0, 0.0, 5.0])
    run(c, 10.0, 40.0)
    assert c.s.fence_breached and c.s.mode == 9
    assert 30.0 < c.s.pos_en_m[0, 0] < 33.0, "it stopped just past the circle"
    r = _flying_copter(RTL_ALT=800)
    r.s.guided_kind, r.s.guided_pos_enu_m = "pos", np.array([6.0, 8.0, 5.0])
    t = run(r, 10.0, 25.0)
    assert r.set_mode(6, t) == (True, "")
    peak = 0.0
    while t < 80.0 and r.s.armed:
        t = run(r, t, t + 0.5)
        peak = max(peak, r.s.alt_m)
    assert not r.s.armed and abs(peak - 8.0) < 0.3, "climbed to RTL_ALT, came home, landed, disarmed"
    assert np.hypot(*r.s.pos_en_m[0]) < 1.0
