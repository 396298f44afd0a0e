"""One surrogate copter process per test, for the link tests."""

from __future__ import annotations

import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_copter(sysid: int) -> Iterator[int]:
    """Start one surrogate copter with ``sysid`` sending to a free port; yield the port; stop it by PID."""
    port = free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl.sitl.surrogate_copter", "--sysid", str(sysid), "--speedup", "5",
         "--boot-delay-s", "2", "--serial0", f"udpclient:127.0.0.1:{port}"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        assert proc.poll() is not None


@pytest.fixture
def copter_port() -> Iterator[int]:
    """One surrogate copter (sysid 1)."""
    yield from run_copter(1)


@pytest.fixture
def copter_sysid_7() -> Iterator[int]:
    """One surrogate copter with sysid 7."""
    yield from run_copter(7)


@pytest.fixture
def free_port() -> int:
    """A UDP port on 127.0.0.1 that nothing listens on."""
    return free_udp_port()
