"""The launcher: pinned argv builders and parameter files, port checks, the state file, process handling, and a
real launch of three surrogate copters flown with pymavlink and mavsdk."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pymap3d
import pytest
from swarmctl_testing import flying
from swarmctl_testing.flying import free_base_port

from swarmctl.errors import MissionError, VehicleError
from swarmctl.mission import load_mission
from swarmctl.sitl import launcher as L
from swarmctl.sitl.binaries import ResolvedBinary
from swarmctl.sitl.params import read_param_file

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"
SWARM_PARM = REPO / "swarmctl" / "data" / "swarm.parm"  # sitl/swarm.parm links here


@pytest.fixture(scope="module")
def triangle():
    return load_mission(TRIANGLE)


# ------------------------------------------------------------------------------------------ pure builders
def test_build_argv_pinned() -> None:
    argv = L.build_argv(
        "/opt/ardupilot/arducopter", instance=2, home=(-35.3632620, 149.1652370, 584.0, 0.0), sysid=3, speedup=5,
        defaults=["/c/copter.parm", "/s/swarm.parm", "/run/uav_2/swarmctl.parm"], flight_port=14542,
        status_port=14642, gcs_spec="udpclient:127.0.0.1:14550",
    )
    assert argv == [
        "/opt/ardupilot/arducopter", "-I", "2", "--model", "quad", "--speedup", "5",
        "--home", "-35.3632620,149.1652370,584.000,0", "--sysid", "3",
        "--defaults", "/c/copter.parm,/s/swarm.parm,/run/uav_2/swarmctl.parm",
        "--serial0", "udpclient:127.0.0.1:14542", "--serial1", "udpclient:127.0.0.1:14642",
        "--serial2", "udpclient:127.0.0.1:14550", "-w",
    ]
    no_gcs = L.build_argv("a", instance=0, home=(1, 2, 3, 0), sysid=1, speedup=1.5, defaults=["d"], flight_port=1,
                          status_port=2)
    # Without --gcs SERIAL2 is "none": a stock 4.7 binary otherwise listens on TCP 5763+10*I (all interfaces).
    assert no_gcs[no_gcs.index("--serial2") + 1] == "none" and no_gcs[no_gcs.index("--speedup") + 1] == "1.5"
    assert not any(a.startswith("tcp:") for a in no_gcs), "no TCP listener that would block the boot"


def test_plan_fleet_homes_sysids_ports_and_defaults(triangle, tmp_path: Path) -> None:
    plans = L.plan_fleet(triangle, tmp_path, binary=Path("/opt/arducopter"), copter_defaults=Path("/c/copter.parm"),
                         speedup=5, flight_base_port=15000)
    assert [p.sysid for p in plans] == [1, 2, 3]
    assert [(p.flight_port, p.status_port) for p in plans] == [(15000, 15100), (15001, 15101), (15002, 15102)]
    assert plans[1].mavsdk_url == "udpin://127.0.0.1:15001"
    assert [p.workdir for p in plans] == [tmp_path.absolute() / f"uav_{i}" for i in range(3)]
    o = triangle.origin
    for p, start in zip(plans, triangle.starts_m, strict=True):
        e, n, _ = pymap3d.geodetic2enu(p.home[0], p.home[1], p.home[2], o.lat_deg, o.lon_deg, o.alt_m)
        assert abs(e - start[0]) < 0.01 and abs(n - start[1]) < 0.01, "each home is the drone's mission start"
    argv = list(plans[1].argv)
    assert argv[:3] == ["/opt/arducopter", "-I", "1"]
    assert argv[argv.index("--defaults") + 1] == f"/c/copter.parm,{SWARM_PARM},{tmp_path.absolute()}/uav_1/swarmctl.parm"
    assert argv[argv.index("--sysid") + 1] == "2"
    # the surrogate gets the same flags, plus its own
    sur = L.plan_fleet(triangle, tmp_path, binary=None, speedup=5, flight_base_port=15000, boot_delay_s=3)
    s_argv = list(sur[1].argv)
    assert s_argv[1:3] == ["-m", "swarmctl.sitl.surrogate_copter"]
    surrogate_defaults = f"{SWARM_PARM},{tmp_path.absolute()}/uav_1/swarmctl.parm"  # no copter.parm needed
    expected = [surrogate_defaults if a.startswith("/c/copter.parm,") else a for a in argv[1:]]
    assert s_argv[3:-4] == expected, "the surrogate takes arducopter's flags"
    assert s_argv[-4:] == ["--boot-delay-s", "3", "--dynamics", "2,2.54,0.46,4,0.3,guided,0.19"], "the mission's dynamics"
    assert L.plan_fleet(triangle, tmp_path, binary=None, instance_base=4)[2].argv[4] == "6"


def test_instance_params_pinned_with_47_names(triangle, tmp_path: Path) -> None:
    assert L.instance_params(triangle, 1, 10.0) == {
        "SYSID_THISMAV": 2, "MAV_SYSID": 2.0,
        "WPNAV_SPEED": 200.0, "WP_SPD": 2.0,
        "FENCE_RADIUS": 30.0, "FENCE_ALT_MAX": 15.0,
        "GUID_TIMEOUT": 2.0, "FS_GCS_TIMEOUT": 30.0,
    }
    fast = L.instance_params(triangle, 0, 50.0)
    assert fast["FS_GCS_ENABLE"] == 0 and "FS_GCS_TIMEOUT" not in fast, "above 40x the GCS failsafe is off"
    assert fast["GUID_TIMEOUT"] == 5.0
    plans = L.plan_fleet(triangle, tmp_path, binary=None)
    L.write_param_files(triangle, plans, 10.0)
    lines = {ln.name: ln.value for ln in read_param_file(plans[2].parm_path)}
    assert lines["SYSID_THISMAV"] == 3 and lines["MAV_SYSID"] == 3
    assert "SYSID_THISMAV 3\nMAV_SYSID 3\n" in plans[2].parm_path.read_text()


def test_swarm_parm_lists_both_name_families() -> None:
    params = {ln.name: ln.value for ln in read_param_file(SWARM_PARM)}
    for name, value in params.items():
        if name.startswith("SR"):
            n, group = int(name[2]), name[4:]
            assert params[f"MAV{n + 1}_{group}"] == value, name
    assert params["SYSID_MYGCS"] == params["MAV_GCS_SYSID"] == 245, "MAVSDK's own sysid is the GCS"
    assert params["SR0_POSITION"] >= 5, "position fast enough for a 0.3 s control period"
    assert params["FS_GCS_ENABLE"] == 5 and params["FENCE_ENABLE"] == 1
    assert 0.1 <= params["GUID_TIMEOUT"] <= 5


def test_gcs_url() -> None:
    assert L.gcs_serial_spec("udp://127.0.0.1:14550") == "udpclient:127.0.0.1:14550"
    assert L.gcs_serial_spec("udpout://10.0.0.2:14551") == "udpclient:10.0.0.2:14551"
    with pytest.raises(MissionError, match="not a UDP address"):
        L.gcs_serial_spec("tcp://127.0.0.1:5760")


def test_default_run_dir() -> None:
    assert L.default_run_dir({"XDG_STATE_HOME": "/x"}) == Path("/x/swarmctl/sitl")
    assert L.default_run_dir({"HOME": "/home/u"}) == Path("/home/u/.local/state/swarmctl/sitl")


# ------------------------------------------------------------------------------------------ ports, state, pids
def test_ports_in_use_are_reported_before_launch(triangle, tmp_path: Path) -> None:
    base = free_base_port()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", base + 101))
    try:
        fleet = L.SitlFleet(triangle, run_dir=tmp_path, surrogate=True, flight_base_port=base)
        with pytest.raises(VehicleError, match=rf"uav_1: udp 127\.0\.0\.1:{base + 101} \(status link\) is in use"):
            asyncio.run(fleet.start())
        assert fleet.procs == [] and not L.state_path(tmp_path).exists(), "nothing was started"
    finally:
        blocker.close()


def test_state_round_trip_and_errors(tmp_path: Path) -> None:
    inst = L.InstanceState(drone_id=0, sysid=1, pid=123, pgid=123, pid_start_ticks=5, instance=0, workdir="/w",
                           log_path="/w/sitl.log", flight_port=1, status_port=2, mavsdk_url="udpin://127.0.0.1:1",
                           pymavlink_url="udpin:127.0.0.1:1", status_url="udpin:127.0.0.1:2", home=(1.0, 2.0, 3.0))
    state = L.FleetState(run_dir=str(tmp_path), binary="b", version="v", speedup=2.0, surrogate=True,
                         mission_path=None, mission_name="m", origin=(1.0, 2.0, 3.0), detached=True, owner_pid=1,
                         created_unix=0.0, instances=[inst])
    L.write_state(tmp_path, state)
    assert L.read_state(tmp_path) == state
    assert json.loads(L.state_path(tmp_path).read_text())["instances"][0]["mavsdk_url"] == "udpin://127.0.0.1:1"
    with pytest.raises(VehicleError, match="no SITL swarm state in"):
        L.read_state(tmp_path / "nothing")
    L.state_path(tmp_path).write_text("{not json")
    with pytest.raises(VehicleError, match="cannot read the SITL state file .*: it is not JSON"):
        L.read_state(tmp_path)


def test_zombie_is_not_alive() -> None:
    z = subprocess.Popen(["true"])
    time.sleep(0.3)  # exited, not reaped: a zombie, which os.kill(pid, 0) still finds
    os.kill(z.pid, 0)
    assert not L.pid_alive(z.pid)
    z.wait()


def _instance(pid: int, ticks: int | None, drone_id: int = 0, status_port: int = 1) -> L.InstanceState:
    return L.InstanceState(drone_id=drone_id, sysid=drone_id + 1, pid=pid, pgid=pid, pid_start_ticks=ticks,
                           instance=drone_id, workdir="", log_path="", flight_port=1, status_port=status_port,
                           mavsdk_url="udpin://127.0.0.1:1", pymavlink_url="", status_url="", home=(0, 0, 0),
                           argv=(sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "-I", str(drone_id)))


def _state(tmp_path: Path, instances: list[L.InstanceState]) -> L.FleetState:
    return L.FleetState(run_dir=str(tmp_path), binary="b", version="v", speedup=1.0, surrogate=True,
                        mission_path=None, mission_name="m", origin=(0.0, 0.0, 0.0), detached=True, owner_pid=1,
                        created_unix=0.0, instances=instances)


def _idle_surrogate(instance: int = 0) -> subprocess.Popen:
    """A surrogate copter with no links: a process that passes sitl-up's identity checks, in its own session."""
    argv = [sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "-I", str(instance), "--serial0", "none"]
    return subprocess.Popen(argv, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_running_swarm_in_the_run_dir_is_not_overwritten(triangle, tmp_path: Path) -> None:
    live = _idle_surrogate()
    try:
        inst = replace(_instance(live.pid, L.proc_start_ticks(live.pid)), argv=tuple(live.args))
        L.write_state(tmp_path, _state(tmp_path, [inst]))
        fleet = L.SitlFleet(triangle, run_dir=tmp_path, surrogate=True, flight_base_port=free_base_port())
        with pytest.raises(VehicleError, match=r"is still running \(1 of its 1 instances\)"):
            asyncio.run(fleet.start())
        assert fleet.procs == [] and L.state_path(tmp_path).exists()
    finally:
        live.kill()
        live.wait()


def test_a_stale_state_file_naming_other_processes_is_replaced(triangle, tmp_path: Path) -> None:
    # The recorded pid is alive but is not a copter sitl-up started: it does not count as a running swarm, and
    # starting the new swarm signals nothing.
    other = subprocess.Popen(["sleep", "60"], start_new_session=True)
    try:
        L.write_state(tmp_path, _state(tmp_path, [_instance(other.pid, L.proc_start_ticks(other.pid))]))
        fleet = L.SitlFleet(triangle, run_dir=tmp_path, surrogate=True, flight_base_port=free_base_port(),
                            speedup=10, boot_delay_s=1, timeout_s=30)

        async def go() -> list[int]:
            async with fleet:
                return [i.pid for i in L.read_state(tmp_path).instances]

        pids = asyncio.run(go())
        assert other.pid not in pids and other.poll() is None, "the stranger was left alone"
        assert not any(L.pid_alive(p) for p in pids) and not L.state_path(tmp_path).exists()
    finally:
        other.kill()
        other.wait()


def test_status_of_a_dead_instance(tmp_path: Path) -> None:
    dead = subprocess.Popen(["sleep", "30"])
    ticks = L.proc_start_ticks(dead.pid)  # so a reuse of the pid cannot make it look alive
    dead.kill()
    dead.wait()
    reports = asyncio.run(L.query_fleet(_state(tmp_path, [_instance(dead.pid, ticks)]), timeout_s=0.5))
    assert reports[0].alive is False and reports[0].ready is False and reports[0].link == "down"
    assert reports[0].stage == "process not running" and reports[0].pos_m is None


# ------------------------------------------------------------------------------------------ failures while starting
def _fake_binary(tmp_path: Path, script: str, with_defaults: bool = True):
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\n" + script)
    exe.chmod(0o755)
    parm = tmp_path / "copter.parm"
    parm.write_text("FRAME_CLASS 1\n")
    return lambda _binary: ResolvedBinary(
        path=exe, defaults_parm_path=parm if with_defaults else None, version="custom", firmware_version=None,
        git_sha=None, sha256="0" * 64, source="flag",
    )


def test_real_binary_without_copter_defaults_is_refused(triangle, tmp_path: Path) -> None:
    fleet = L.SitlFleet(triangle, run_dir=tmp_path / "run", binary=Path("x"),
                        resolve=_fake_binary(tmp_path, "exit 0\n", with_defaults=False), flight_base_port=free_base_port())
    with pytest.raises(VehicleError, match="no copter.parm for .*arducopter: ArduCopter SITL does not pass"):
        asyncio.run(fleet.start())
    assert fleet.procs == []


def _assert_sysids_match_labels(message: str) -> None:
    named = re.findall(r"uav_(\d) \(sysid (\d),", message)
    assert named, message
    assert all(int(sysid) == int(i) + 1 for i, sysid in named), message


def test_free_ports_are_picked_and_a_taken_base_is_retried(
    triangle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_check, bases = L.check_ports, []

    def check_ports(plans, *, real_binary):  # the first base is "taken"
        bases.append(plans[0].flight_port)
        if len(bases) == 1:
            raise VehicleError("ports in use, nothing was started: uav_0: udp 127.0.0.1:1 (flight link) is in use")
        return real_check(plans, real_binary=real_binary)

    monkeypatch.setattr(L, "check_ports", check_ports)
    fleet = L.SitlFleet(triangle, run_dir=tmp_path / "run", binary=Path("x"), flight_base_port=None,
                        instance_base=random.randrange(10, 60),  # RC input ports (5501 + 10 n) stay free
                        resolve=_fake_binary(tmp_path, "exit 7\n"), timeout_s=10)

    async def go() -> None:
        async with fleet:
            pass

    with pytest.raises(VehicleError, match="exited with code 7"):  # started on the second base
        asyncio.run(go())
    assert len(bases) == 2 and bases[0] != bases[1]
    for p in fleet.plans:
        assert 20000 <= p.flight_port < 32000 + 3 and p.status_port == p.flight_port + 100  # below 32768
    assert [p.flight_port for p in fleet.plans] == [bases[1] + i for i in range(3)]


def test_crashed_instance_reported_with_exit_code_and_log(triangle, tmp_path: Path) -> None:
    resolve = _fake_binary(tmp_path, 'echo "fake arducopter $*"\necho "AP: no such frame"\nexit 7\n')
    fleet = L.SitlFleet(triangle, run_dir=tmp_path / "run", binary=Path("x"), resolve=resolve,
                        flight_base_port=free_base_port(), timeout_s=10)

    async def go() -> None:
        async with fleet:
            pass

    # All three exit; whichever the poll sees first is named (the order of death is the OS's, not ours).
    with pytest.raises(VehicleError, match=r"uav_\d \(sysid \d, pid \d+\) exited with code 7 while starting") as e:
        asyncio.run(go())
    _assert_sysids_match_labels(str(e.value))
    assert "AP: no such frame" in str(e.value) and "--serial0 udpclient:127.0.0.1:" in str(e.value)
    assert f"--defaults {tmp_path}/copter.parm," in str(e.value), "ArduPilot's copter defaults come first"
    assert not L.state_path(tmp_path / "run").exists()


def test_a_real_binary_killed_by_a_signal_is_reported_as_that_signal(triangle, tmp_path: Path) -> None:
    # The binary runs under the parent-keeping shell, which exits 128 + N when signal N kills it.
    resolve = _fake_binary(tmp_path, 'echo "about to be killed"\nkill -9 $$\n')
    fleet = L.SitlFleet(triangle, run_dir=tmp_path / "run", binary=Path("x"), resolve=resolve,
                        flight_base_port=free_base_port(), timeout_s=10)

    async def go() -> None:
        async with fleet:
            pass

    with pytest.raises(VehicleError, match=r"uav_\d \(sysid \d, pid \d+\) was killed by signal 9 while starting") as e:
        asyncio.run(go())
    _assert_sysids_match_labels(str(e.value))
    assert "about to be killed" in str(e.value)
    assert all(not L.group_alive(p.pid) for p in fleet.procs)

def test_a_binary_that_cannot_execute_is_reported_and_nothing_is_left(
    triangle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    resolve = _fake_binary(tmp_path, "exec sleep 30\n")
    real_popen, started = subprocess.Popen, []

    def popen(*args, **kwargs):  # drone 0 starts, drone 1's exec fails
        if started:
            raise OSError(errno.ENOEXEC, "Exec format error")
        started.append(real_popen(*args, **kwargs))
        return started[-1]

    monkeypatch.setattr(L.subprocess, "Popen", popen)
    fleet = L.SitlFleet(triangle, run_dir=tmp_path / "run", binary=Path("x"), resolve=resolve,
                        flight_base_port=free_base_port())

    async def go() -> None:
        async with fleet:
            pass

    with pytest.raises(VehicleError, match=r"uav_1: cannot start .*arducopter: Exec format error"):
        asyncio.run(go())
    assert len(started) == 1 and started[0].poll() is not None, "drone 0, already started, was stopped"


def test_readiness_timeout_names_the_drone_and_last_report(triangle, tmp_path: Path) -> None:
    fleet = L.SitlFleet(triangle, run_dir=tmp_path, surrogate=True, speedup=1, boot_delay_s=1000, timeout_s=2.5,
                        flight_base_port=free_base_port())

    async def go() -> None:
        async with fleet:
            pass

    with pytest.raises(VehicleError, match=r"not ready after 2\.5 s:\n  uav_0 \(sysid 1\): ") as e:
        asyncio.run(go())
    lines = str(e.value).splitlines()[1:4]
    for i, line in enumerate(lines):
        assert line.startswith(f"  uav_{i} (sysid {i + 1}): ")
        # a loaded machine may not even have started the process: either stage is the truth
        assert "no heartbeat yet" in line or "heartbeat, waiting for a GPS fix" in line, line
    assert all(not L.pid_alive(p.pid) for p in fleet.procs), "everything was stopped"


# ------------------------------------------------------------------------------------------ a real launch
async def test_three_surrogates_fly_with_pymavlink_and_mavsdk_then_crash_and_teardown(triangle, tmp_path) -> None:
    progress: list[list[str]] = []
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a ground station on --gcs
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    fleet = L.SitlFleet(
        triangle, run_dir=tmp_path, surrogate=True, speedup=10, boot_delay_s=3, timeout_s=30,
        mission_path=TRIANGLE, flight_base_port=free_base_port(), gcs=f"udp://127.0.0.1:{gcs.getsockname()[1]}",
        on_progress=lambda st: progress.append([s.stage for s in st]),
    )
    async with fleet:
        from pymavlink.dialects.v20 import ardupilotmega as mav

        parser, gcs_sysids = mav.MAVLink(None), set()
        parser.robust_parsing = True
        deadline = time.monotonic() + 3
        while gcs_sysids != {1, 2, 3} and time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                gcs_sysids |= {m.get_srcSystem() for m in parser.parse_buffer(gcs.recv(4096)) or []
                               if m.get_type() == "HEARTBEAT"}
        gcs.close()
        assert gcs_sysids == {1, 2, 3}, "every copter also talks to the --gcs output"
        state = L.read_state(tmp_path)
        assert [i.sysid for i in state.instances] == [1, 2, 3] and state.surrogate
        assert all(s.ready for s in fleet.status) and progress[-1] == ["ready"] * 3
        assert any("ready" not in stages for stages in progress), "the live table saw the boot stages"
        for st, start in zip(fleet.status, triangle.starts_m, strict=True):
            assert abs(st.pos_m[0] - start[0]) < 0.05 and abs(st.pos_m[1] - start[1]) < 0.05
        # status while up: every copter at its start in the mission frame
        fleet._release_links()
        reports = await L.query_fleet(state)
        assert [r.ready and r.alive for r in reports] == [True] * 3
        for r, start in zip(reports, triangle.starts_m, strict=True):
            assert abs(r.pos_m[0] - start[0]) < 0.05 and abs(r.pos_m[1] - start[1]) < 0.05
        # drone 0 with pymavlink, drones 1 and 2 with mavsdk
        east_m, alt_m = await asyncio.to_thread(flying.pymavlink_fly, state.instances[0].pymavlink_url, 1)
        assert 5.0 < east_m < 15.0 and abs(alt_m - 3.0) < 0.3  # ~0.5 s wall = ~5 s of vehicle time at 2 m/s
        moved = await flying.mavsdk_fly({i.sysid: i.mavsdk_url for i in state.instances[1:]},
                                        expect_params={"GUID_TIMEOUT": 2.0, "FS_GCS_TIMEOUT": 30.0})
        assert all(3.0 < m < 9.0 for m in moved.values()), moved  # ~6 s of vehicle time at 1 m/s
        # SIGKILL one copter: reported with the drone and the signal
        os.kill(state.instances[2].pid, signal.SIGKILL)
        with pytest.raises(VehicleError, match=r"uav_2 \(sysid 3, pid \d+\) was killed by signal 9"):
            await asyncio.wait_for(fleet.watch(poll_s=0.1), 5)
        pids = [i.pid for i in state.instances]
    assert not any(L.pid_alive(p) for p in pids), "no process is left"
    assert not L.state_path(tmp_path).exists()
    assert "EKF3 IMU0 is using GPS" in Path(state.instances[0].log_path).read_text()


# ------------------------------------------------------------------------------------------ detached parents
_PARENT_CHECKER = """#!/bin/sh
# like ArduPilot SITL (SITL_State::_fdm_input_step): remember the parent, exit if it is gone
parent=$PPID
sleep 1
if kill -0 "$parent" 2>/dev/null; then echo alive > "$1"; else echo orphaned > "$1"; fi
"""


def _launch_and_exit(tmp_path: Path, prefix: tuple[str, ...]) -> str:
    """A short-lived launcher process starts the checker in its own session and exits at once."""
    exe = tmp_path / "checker.sh"
    exe.write_text(_PARENT_CHECKER)
    exe.chmod(0o755)
    out = tmp_path / f"out{len(prefix)}"
    code = (f"import subprocess; subprocess.Popen({[*prefix, str(exe), str(out)]!r}, start_new_session=True, "
            "stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=10)
    end = time.monotonic() + 10
    while time.monotonic() < end and not (out.exists() and out.read_text().strip()):
        time.sleep(0.05)
    return out.read_text().strip()


def test_real_instances_keep_a_parent_after_sitl_up_exits(tmp_path: Path) -> None:
    # ArduPilot SITL exits when its parent process is gone, so a detached swarm needs a parent that stays.
    assert _launch_and_exit(tmp_path, ()) == "orphaned", "the check itself can fail"
    assert _launch_and_exit(tmp_path, L.PARENT_KEEPER) == "alive"
