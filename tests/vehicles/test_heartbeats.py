"""One vehicle per link (``swarmctl.vehicles.heartbeats``): two surrogate copters answering as the same sysid on one
port are refused before MAVSDK (which would merge them into one system) connects; one copter per port passes."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.errors import VehicleError
from swarmctl.mission import load_mission
from swarmctl.sitl.ports import read_sockets
from swarmctl.vehicles.heartbeats import (
    check_one_vehicle_per_link,
    listen_heartbeats,
    listen_window_s,
    udp_listen_address,
)
from swarmctl.vehicles.swarm import Endpoint, Endpoints, open_swarm

REPO = Path(__file__).resolve().parents[2]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def copters(port: int, *sysids: int) -> Iterator[list[subprocess.Popen]]:
    """Surrogate copters, one per sysid, all sending to ``port``; back once each one's socket is there."""
    procs = [subprocess.Popen(
        [sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "--sysid", str(sysid), "--speedup", "10",
         "--boot-delay-s", "3", "--serial0", f"udpclient:127.0.0.1:{port}"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    ) for sysid in sysids]
    try:
        end = time.monotonic() + 20
        while sum(e.remote == ("127.0.0.1", port) for e in read_sockets("udp")) < len(procs):
            assert time.monotonic() < end, "the copters did not start"
            time.sleep(0.05)
        time.sleep(0.2)  # their first heartbeats
        yield procs
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def twins() -> Iterator[tuple[int, list[int]]]:
    """A port that two ready surrogate copters, both sysid 1, send to (what two swarms on one base port did), and
    their pids."""
    port = free_udp_port()
    with copters(port, 1, 1) as procs:
        yield port, [p.pid for p in procs]


def test_listen_window_follows_vehicle_time() -> None:
    assert listen_window_s(1.0) == 1.5 and listen_window_s(10.0) == 0.3 and listen_window_s(0.1) == 3.0


def test_only_udp_listening_urls_are_checked() -> None:
    assert udp_listen_address("udpin://127.0.0.1:14540") == ("127.0.0.1", 14540)
    assert udp_listen_address("udp://:14541") == ("0.0.0.0", 14541)
    for url in ("serial:///dev/ttyAMA0:921600", "tcpout://127.0.0.1:5760", "udpout://10.0.0.2:14550", "udpin://x"):
        assert udp_listen_address(url) is None, url


async def test_two_copters_with_one_sysid_on_one_port_are_refused(twins: tuple[int, list[int]]) -> None:
    twin_port, pids = twins
    with pytest.raises(VehicleError) as e:
        await check_one_vehicle_per_link([Endpoint(0, f"udpin://127.0.0.1:{twin_port}")], speedup=10.0)
    text = str(e.value)
    assert (f"uav_0: two vehicles answer as sysid 1 (component 1) on udpin://127.0.0.1:{twin_port} "
            f"(udp 127.0.0.1:{twin_port}): heartbeats from 127.0.0.1:") in text
    for pid in pids:
        assert f"(pid {pid} (" in text, "each sender's process is named"
    assert "sitl-down" in (e.value.hint or "") and "--base-port" in (e.value.hint or "")


async def test_one_copter_per_port_passes_and_is_heard() -> None:
    port = free_udp_port()
    with copters(port, 1):
        heard = await listen_heartbeats("127.0.0.1", port, 0.5)
        await check_one_vehicle_per_link([Endpoint(0, f"udpin://127.0.0.1:{port}")], speedup=10.0)
    assert heard is not None and list(heard) == [(1, 1)] and len(heard[(1, 1)]) == 1


async def test_open_swarm_refuses_before_mavsdk_connects(twins: tuple[int, list[int]]) -> None:
    twin_port, _ = twins
    eps = Endpoints((Endpoint(0, f"udpin://127.0.0.1:{twin_port}"), Endpoint(1, f"udpin://127.0.0.1:{free_udp_port()}")),
                    10.0, "test")
    t0 = time.monotonic()
    with pytest.raises(VehicleError, match="more than one vehicle on a link, nothing was connected"):
        async with open_swarm(load_mission(REPO / "missions" / "triangle.yaml"), eps, connect_timeout_s=5,
                              ready_timeout_s=5):
            pass
    assert time.monotonic() - t0 < 3.0, "refused in the listen window, not after a connect timeout"


def test_fly_dry_run_refuses_two_copters_with_one_sysid_on_one_link(tmp_path: Path,
                                                                    twins: tuple[int, list[int]]) -> None:
    twin_port, _ = twins
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    for d, p in zip(raw["drones"], [twin_port, free_udp_port(), free_udp_port()], strict=True):
        d["connect"] = f"udpin://127.0.0.1:{p}"
    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump(raw))
    r = CliRunner().invoke(app, ["fly", str(mission), "--policy", "greedy", "--dry-run", "--run-dir",
                                 str(tmp_path / "none")])
    assert r.exit_code == 3, r.output
    assert f"uav_0: two vehicles answer as sysid 1 (component 1) on udpin://127.0.0.1:{twin_port}" in r.stderr
    assert "Traceback" not in r.output and "preflight" not in r.stdout.lower()
