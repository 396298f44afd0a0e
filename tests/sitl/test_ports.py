"""Port ownership before a launch (``swarmctl.sitl.ports`` through ``launcher.check_ports``): real bind probes, the
senders a bind probe cannot see, and the owner named in the message."""

from __future__ import annotations

import os
import random
import socket
import sys
from pathlib import Path

import pytest
from swarmctl_testing.flying import free_base_port

from swarmctl.errors import MissionError, VehicleError
from swarmctl.mission import load_mission
from swarmctl.sitl import launcher as L
from swarmctl.sitl import ports

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"


@pytest.fixture(scope="module")
def triangle():
    return load_mission(TRIANGLE)


@pytest.mark.skipif(sys.byteorder != "little", reason="/proc/net prints addresses in host order")
def test_proc_net_addresses_decode() -> None:
    assert ports._decode("0100007F:38BC") == ("127.0.0.1", 14524)
    assert ports._decode("00000000:15B3") == ("0.0.0.0", 5555)
    assert ports._decode("0000000000000000FFFF00000100007F:0016") == ("127.0.0.1", 22)  # IPv4-mapped
    assert ports._decode("00000000000000000000000001000000:0016") == ("::1", 22)


def test_a_bound_flight_port_is_refused_naming_drone_port_and_owner(triangle, tmp_path: Path) -> None:
    base = free_base_port()
    plans = L.plan_fleet(triangle, tmp_path, binary=None, flight_base_port=base)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(("127.0.0.1", base + 1))
        with pytest.raises(VehicleError) as e:
            L.check_ports(plans, real_binary=False)
    text = str(e.value)
    assert f"uav_1: udp 127.0.0.1:{base + 1} (flight link) is in use by pid {os.getpid()} (" in text
    assert "uav_0" not in text and "uav_2" not in text, "only the taken port is named"
    assert "--base-port" in (e.value.hint or "") and "sitl-down" in (e.value.hint or "")


def test_a_vehicle_already_sending_to_a_link_is_refused(triangle, tmp_path: Path) -> None:
    # What a running swarm looks like when no client is attached: nothing is bound on its ports, but its
    # copters' connected UDP sockets have them as their destination.
    base = free_base_port()
    plans = L.plan_fleet(triangle, tmp_path, binary=None, flight_base_port=base)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        sender.bind(("127.0.0.1", 0))
        sender.connect(("127.0.0.1", base + 102))
        assert ports.probe("udp", "127.0.0.1", base + 102) is None, "a bind probe alone sees nothing"
        with pytest.raises(VehicleError) as e:
            L.check_ports(plans, real_binary=False)
    assert (f"uav_2: udp 127.0.0.1:{base + 102} (status link) is in use: another vehicle already sends to it from "
            f"pid {os.getpid()} (") in str(e.value)
    L.check_ports(plans, real_binary=False)  # and free again once that sender is gone


def test_real_sitl_ports_of_each_instance_are_probed(triangle, tmp_path: Path) -> None:
    n = random.randrange(100, 500)  # -I far from any SITL a developer runs
    plans = L.plan_fleet(triangle, tmp_path, binary=Path("/opt/arducopter"), flight_base_port=free_base_port(),
                         instance_base=n)
    needed = {(u.proto, u.host, u.port) for u in L.ports_needed(plans, real_binary=True)}
    for i in range(3):
        assert ("udp", "0.0.0.0", 5501 + 10 * (n + i)) in needed and ("tcp", "0.0.0.0", 5760 + 10 * (n + i)) in needed
    assert not any(u.port in (5501 + 10 * n, 5760 + 10 * n) for u in L.ports_needed(plans, real_binary=False)), \
        "surrogate copters open no SITL ports"
    rc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        rc.bind(("0.0.0.0", 5501 + 10 * (n + 1)))
        tcp.bind(("127.0.0.1", 5760 + 10 * (n + 2)))  # a listener on one address blocks the all-interfaces bind
        tcp.listen()
        with pytest.raises(VehicleError) as e:
            L.check_ports(plans, real_binary=True)
        L.check_ports(plans, real_binary=False)  # the surrogate does not need them
    finally:
        rc.close()
        tcp.close()
    text = str(e.value)
    assert f"uav_1 (-I {n + 1}): udp 0.0.0.0:{5501 + 10 * (n + 1)} (arducopter -I {n + 1} RC input) is in use" in text
    assert f"uav_2 (-I {n + 2}): tcp 0.0.0.0:{5760 + 10 * (n + 2)} (arducopter -I {n + 2} SERIAL0" in text
    assert text.count("is in use") == 2


def test_port_ranges_are_checked_before_any_socket(triangle, tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="--base-port 65534 gives ports outside 1-65535"):
        L.plan_fleet(triangle, tmp_path, binary=None, flight_base_port=65534)
    with pytest.raises(MissionError, match="--base-port 14540 gives ports outside 1-65535 or overlapping"):
        L.plan_fleet(triangle, tmp_path, binary=None, flight_base_port=14540, status_base_port=14541)
    with pytest.raises(MissionError, match="--instance-base 6000 is outside"):
        L.plan_fleet(triangle, tmp_path, binary=Path("/opt/arducopter"), instance_base=6000)
    with pytest.raises(MissionError, match="--instance-base -1 is negative"):
        L.plan_fleet(triangle, tmp_path, binary=None, instance_base=-1)
