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

    def url(
        self, user: str | None = "vehicle", password: str | None = None, prefix: str = "swarmctl", scheme: str = "mqtt"
    ) -> str:
        if user is None:
            return f"{scheme}://127.0.0.1:{self.port}/{prefix}"
        pw = USERS.get(user, "") if password is None else password
        return f"{scheme}://{user}:{pw}@127.0.0.1:{self.port}/{prefix}"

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


def _make_broker(binaries: tuple[str, str], workdir: Path, extra: list[str]) -> Broker:
    binary, passwd_bin = binaries
    workdir.mkdir(parents=True, exist_ok=True)
    passwd = workdir / "passwd"
    for i, (user, pw) in enumerate(USERS.items()):
        args = [passwd_bin, "-b"] + (["-c"] if i == 0 else []) + [str(passwd), user, pw]
        subprocess.run(args, check=True, capture_output=True, timeout=10)
    acl = workdir / "acl"
    acl.write_text(example_acl("swarmctl"))
    port = free_port()
    lines = [
        f"listener {port} 127.0.0.1",
        *extra,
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
    return b


@pytest.fixture
def broker(mosquitto_binaries: tuple[str, str], tmp_path: Path) -> Iterator[Broker]:
    """A running broker with users vehicle/operator/monitor (see USERS) and ``example_acl()``."""
    b = _make_broker(mosquitto_binaries, tmp_path / "mosquitto", [])
    try:
        yield b
    finally:
        b.stop()


@dataclass(frozen=True)
class Pki:
    """A throw-away CA with a server certificate for 127.0.0.1 and a client certificate."""

    ca: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path
    other_ca: Path


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    openssl = _find("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    d = tmp_path_factory.mktemp("pki")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True, timeout=30, cwd=d)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "other-ca"):
        run("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.crt", "-days", "2", "-subj", f"/CN={ca}")
    (d / "server.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    for name, ext in (("server", ["-extfile", "server.ext"]), ("client", [])):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.crt", "-days", "2", *ext)
    return Pki(d / "ca.crt", d / "server.crt", d / "server.key", d / "client.crt", d / "client.key",
               d / "other-ca.crt")


@pytest.fixture
def tls_broker(mosquitto_binaries: tuple[str, str], tmp_path: Path, pki: Pki) -> Iterator[Broker]:
    """Like ``broker``, but TLS only, and clients must present a certificate signed by ``pki.ca``."""
    extra = [
        f"cafile {pki.ca}",
        f"certfile {pki.server_cert}",
        f"keyfile {pki.server_key}",
        "require_certificate true",
    ]
    b = _make_broker(mosquitto_binaries, tmp_path / "mosquitto-tls", extra)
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


class PahoCollector:
    """A subscriber on paho's own network thread that reconnects (and resubscribes) by itself, so it keeps
    collecting across a broker restart while the test's main thread runs a timed loop."""

    def __init__(self, cfg: MqttConfig, topic: str) -> None:
        import threading

        import paho.mqtt.client as paho
        from paho.mqtt.enums import CallbackAPIVersion

        self.lock = threading.Lock()
        self.messages: list[tuple[float, str, Any]] = []
        self.connects = 0
        self._topic = topic
        self.client = paho.Client(callback_api_version=CallbackAPIVersion.VERSION2)
        self.client.username_pw_set(cfg.username, cfg.password)
        self.client.reconnect_delay_set(0.05, 0.2)
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message
        self._subscribed = threading.Event()
        self.client.connect(cfg.host, cfg.port, keepalive=5)
        self.client.loop_start()
        assert self._subscribed.wait(5.0), "paho subscriber did not connect"

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason_code: Any, properties: Any) -> None:
        if not reason_code.is_failure:
            self.connects += 1
            client.subscribe(self._topic, qos=0)
            self._subscribed.set()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        try:
            body = json.loads(msg.payload)
        except ValueError:
            body = msg.payload
        with self.lock:
            self.messages.append((time.monotonic(), msg.topic, body))

    def snapshot(self) -> list[tuple[float, str, Any]]:
        with self.lock:
            return list(self.messages)

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


@dataclass
class LoopRecord:
    """What a timed surrogate loop did: per-step work durations and when each step started."""

    durations_s: list[float]
    started_s: list[float]
    period_s: float


def surrogate_loop(
    sink: Any,
    *,
    steps: int,
    period_s: float,
    mission_file: str = "triangle.yaml",
    on_start: Callable[[float], None] | None = None,
) -> LoopRecord:
    """Step FormationEnv (greedy policy) in real time, publishing every drone's state and the swarm status
    each step, as a flight loop would. Measures the work of each step (env step + sink calls).
    ``on_start(t0)`` is called with the loop's ``perf_counter`` start, once everything is set up."""
    import numpy as np

    from swarmctl.envs import FormationEnv
    from swarmctl.mission import load_mission
    from swarmctl.sim.greedy import GreedyParams, greedy_actions

    m = load_mission(Path(__file__).resolve().parents[2] / "missions" / mission_file)
    env = FormationEnv(m, num_envs=1)
    gp = GreedyParams.from_mission(m)
    env.reset()
    rec = LoopRecord([], [], period_s)
    t_start = time.perf_counter()
    if on_start is not None:
        on_start(t_start)
    for k in range(steps):
        tick = t_start + k * period_s
        while (now := time.perf_counter()) < tick:
            time.sleep(min(tick - now, 0.005))
        t0 = time.perf_counter()
        actions = greedy_actions(env.world.pos_m, env.world.vel_m_s, env.targets_m, gp)
        _, _, _, _, info = env.step(actions)
        pos, vel = env.world.pos_m[0], env.world.vel_m_s[0]
        t_mission = k * period_s
        for i in range(m.n_drones):
            sink.drone_state(
                i,
                {
                    "time_s": t_mission,
                    "pos_m": [pos[i, 0], pos[i, 1], m.altitude_m],
                    "vel_m_s": vel[i],
                    "mode": "surrogate",
                    "armed": True,
                    "battery": None,
                    "link_age_s": 0.0,
                },
            )
        err = float(np.linalg.norm(pos - env.targets_m[0], axis=-1).mean())
        sink.swarm_status(
            {"time_s": t_mission, "formation_error_m": err, "min_separation_m": info["min_separation_m"][0],
             "verdict": "ok"}
        )
        rec.durations_s.append(time.perf_counter() - t0)
        rec.started_s.append(t0 - t_start)
    return rec


@pytest.fixture
def sim_loop() -> Callable[..., LoopRecord]:
    """``surrogate_loop`` (a fixture, so test modules need not import conftest)."""
    return surrogate_loop


@pytest.fixture
def paho_subscriber() -> Iterator[Callable[[MqttConfig, str], PahoCollector]]:
    """``paho_subscriber(cfg, topic)`` -> a self-reconnecting PahoCollector, closed after the test."""
    made: list[PahoCollector] = []

    def make(cfg: MqttConfig, topic: str) -> PahoCollector:
        c = PahoCollector(cfg, topic)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
