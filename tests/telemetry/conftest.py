"""A real mosquitto broker per test: 127.0.0.1, a free port, a password file and swarmctl's ACL.

Without Debian's mosquitto the broker tests skip, unless ``SWARMCTL_REQUIRE_MOSQUITTO=1`` (``.ci/run`` sets it),
where a missing broker fails them. The broker is stopped by its PID; ``kill()`` and ``start()`` let a test
take it away and bring it back on the same port.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from swarmctl.telemetry.mqtt import MqttConfig, client_kwargs, example_acl, parse_mqtt_url

USERS = {"vehicle": "vehicle-pw-1", "operator": "operator-pw-2", "monitor": "monitor-pw-3"}
SECRET = b"test-secret-0123456789abcdef"


def _find(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    for d in ("/usr/sbin", "/usr/local/sbin", "/usr/bin"):
        p = Path(d) / name
        if p.is_file() and os.access(p, os.X_OK):
            return str(p)
    return None


def free_port() -> int:
    """A TCP port nothing listens on right now (bind to port 0, then release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Broker:
    """One mosquitto process we started; stopped by PID only."""

    binary: str
    workdir: Path
    port: int
    proc: subprocess.Popen[bytes] | None = None
    starts: int = 0
    logs: list[Path] = field(default_factory=list)

    @property
    def conf(self) -> Path:
        return self.workdir / "mosquitto.conf"

    def url(self, user: str | None = "vehicle", password: str | None = None, prefix: str = "swarmctl") -> str:
        if user is None:
            return f"mqtt://127.0.0.1:{self.port}/{prefix}"
        pw = USERS.get(user, "") if password is None else password
        return f"mqtt://{user}:{pw}@127.0.0.1:{self.port}/{prefix}"

    def cfg(self, user: str | None = "vehicle", password: str | None = None, prefix: str = "swarmctl") -> MqttConfig:
        return parse_mqtt_url(self.url(user, password, prefix), env={})

    def start(self, timeout_s: float = 5.0) -> None:
        assert self.proc is None or self.proc.poll() is not None, "broker already running"
        self.starts += 1
        log = self.workdir / f"mosquitto.{self.starts}.log"
        self.logs.append(log)
        with open(log, "wb") as out:
            self.proc = subprocess.Popen([self.binary, "-c", str(self.conf)], stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited with {self.proc.returncode}:\n{log.read_text()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"mosquitto did not listen on 127.0.0.1:{self.port} within {timeout_s} s")

    def kill(self) -> None:
        """SIGKILL the broker (no clean shutdown, no wills sent) and reap it."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)

    def log_text(self) -> str:
        return "\n".join(p.read_text(errors="replace") for p in self.logs if p.exists())


@pytest.fixture(scope="session")
def mosquitto_binaries() -> tuple[str, str]:
    broker, passwd = _find("mosquitto"), _find("mosquitto_passwd")
    if broker is None or passwd is None:
        why = "Debian's mosquitto (mosquitto, mosquitto_passwd) is not installed"
        if os.environ.get("SWARMCTL_REQUIRE_MOSQUITTO") == "1":
            pytest.fail(f"{why}, and SWARMCTL_REQUIRE_MOSQUITTO=1 requires it")
        pytest.skip(f"{why}; apt-get install mosquitto (CI does)")
    return broker, passwd


@pytest.fixture
def broker(mosquitto_binaries: tuple[str, str], tmp_path: Path) -> Iterator[Broker]:
    """A running broker with users vehicle/operator/monitor (see USERS) and ``example_acl()``."""
    binary, passwd_bin = mosquitto_binaries
    workdir = tmp_path / "mosquitto"
    workdir.mkdir()
    passwd = workdir / "passwd"
    for i, (user, pw) in enumerate(USERS.items()):
        args = [passwd_bin, "-b"] + (["-c"] if i == 0 else []) + [str(passwd), user, pw]
        subprocess.run(args, check=True, capture_output=True, timeout=10)
    acl = workdir / "acl"
    acl.write_text(example_acl("swarmctl"))
    port = free_port()
    lines = [
        f"listener {port} 127.0.0.1",
        "allow_anonymous false",
        f"password_file {passwd}",
        f"acl_file {acl}",
        "persistence false",
        "log_type error",
        "log_type warning",
        "log_type notice",
        "log_dest stdout",
    ]
    if os.geteuid() == 0:  # as root mosquitto drops to user 'mosquitto', who can't read our tmp files
        lines.append("user root")
    (workdir / "mosquitto.conf").write_text("\n".join(lines) + "\n")
    b = Broker(binary=binary, workdir=workdir, port=port)
    b.start()
    try:
        yield b
    finally:
        b.stop()


class Collector:
    """Messages received by an aiomqtt subscriber, as (topic, decoded JSON or raw text, retain flag)."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, Any, bool]] = []
        self.new = asyncio.Event()

    def add(self, topic: str, payload: Any, retain: bool) -> None:
        try:
            body = json.loads(payload)
        except (ValueError, TypeError):
            body = payload
        self.messages.append((topic, body, retain))
        self.new.set()

    def on(self, suffix: str) -> list[Any]:
        return [b for t, b, _ in self.messages if t.endswith(suffix)]

    async def wait_for(self, pred: Callable[[list[tuple[str, Any, bool]]], bool], timeout_s: float = 5.0) -> None:
        async with asyncio.timeout(timeout_s):
            while not pred(self.messages):
                self.new.clear()
                await self.new.wait()


@pytest.fixture
async def subscribe() -> AsyncIterator[Callable[..., Any]]:
    """``await subscribe(cfg, topic)`` -> a Collector filled by a background task until the test ends."""
    import aiomqtt

    tasks: list[asyncio.Task[None]] = []

    async def _subscribe(cfg: MqttConfig, topic: str) -> Collector:
        col = Collector()
        ready = asyncio.Event()

        async def run() -> None:
            async with aiomqtt.Client(**client_kwargs(cfg), timeout=5.0) as client:
                await client.subscribe(topic, qos=1)
                ready.set()
                async for m in client.messages:
                    col.add(str(m.topic), m.payload, bool(m.retain))

        task = asyncio.create_task(run())
        tasks.append(task)
        waiter = asyncio.create_task(ready.wait())
        done, _ = await asyncio.wait({task, waiter}, timeout=5.0, return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            task.result()  # raises the connect error
        assert ready.is_set(), "subscriber did not subscribe within 5 s"
        return col

    yield _subscribe
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
