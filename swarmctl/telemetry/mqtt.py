"""MQTT telemetry: broker URLs, the topic layout, and ``MqttSink``, a ``TelemetrySink`` that never blocks.

``MqttSink`` takes messages from any thread (the trainer's, the flight loop's), throttles per-drone state to
``rate_hz``, converts each message to plain JSON values at once (so later mutation of the caller's arrays
cannot leak in), and appends it to a bounded queue. When the queue is full the OLDEST message is dropped and
counted. A publisher coroutine drains the queue to the broker; it runs either in a background thread with
its own asyncio loop (``start()``; what sync callers such as the trainer use) or as a task in a loop the
caller already runs (``await sink.run()``). A broker that goes away is logged and reconnected with
exponential backoff; the caller never sees it, and publishing resumes after the reconnect.

aiomqtt is imported only inside the publisher coroutine, so importing this module stays cheap.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import logging
import math
import os
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from swarmctl.errors import MissionError, VehicleError
from swarmctl.telemetry.schemas import SCHEMA_VERSION

log = logging.getLogger(__name__)

ENV_URL = "SWARMCTL_MQTT_URL"
"""Environment variable holding the broker URL when no ``--mqtt`` flag is given."""
ENV_PASSWORD = "SWARMCTL_MQTT_PASSWORD"
"""Password for a URL that names a user but no password (keeps secrets out of mission files)."""
ENV_CA, ENV_CERT, ENV_KEY = "SWARMCTL_MQTT_CA", "SWARMCTL_MQTT_CERT", "SWARMCTL_MQTT_KEY"
"""TLS files for ``mqtts://`` when no ``--mqtt-ca/--mqtt-cert/--mqtt-key`` flag is given."""
DEFAULT_PREFIX = "swarmctl"
CONNECT_TIMEOUT_S = 2.0
"""How long one connection attempt may wait for the broker's CONNACK, seconds. A broker on the ground station's
network answers in milliseconds; a longer wait only delays the next attempt (a relay that accepts and closes
the connection, or a link that drops SYNs, leaves an attempt hanging until this timeout: with aiomqtt's 5 s
a 2 s outage cost 6 s of telemetry, benchmarks/soak.py)."""
RECONNECT_BACKOFF_MAX_S = 2.0
"""Reconnect delays double from 0.25 s up to this, seconds: after an outage, telemetry and operator commands
are back within about this plus one connect timeout."""


class BrokerError(VehicleError):
    """The MQTT broker refused us or could not be reached (exit code 3, like other link problems)."""


@dataclasses.dataclass(frozen=True)
class MqttConfig:
    """Where and how to connect: parsed from ``mqtt://user:pass@host:port/prefix`` or ``mqtts://...``."""

    host: str
    """Broker host name or address."""
    port: int
    """Broker TCP port (default 1883, or 8883 for mqtts)."""
    tls: bool = False
    """Whether to use TLS (``mqtts://``)."""
    username: str | None = None
    """User name for the broker's password file, or None for anonymous."""
    password: str | None = dataclasses.field(default=None, repr=False)
    """Password (never printed)."""
    prefix: str = DEFAULT_PREFIX
    """Topic prefix: every topic starts ``<prefix>/swarm/<mission>/``."""
    ca_path: Path | None = None
    """CA certificate (PEM) to verify the broker with; None means the system's CAs."""
    cert_path: Path | None = None
    """Client certificate (PEM) for brokers that require one."""
    key_path: Path | None = None
    """Private key (PEM) of the client certificate."""

    def redacted_url(self) -> str:
        """The URL with the password replaced by ``***``: safe for logs and error messages."""
        user = ""
        if self.username is not None:
            user = self.username + (":***" if self.password is not None else "") + "@"
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}/{self.prefix}"

    def topics(self, mission: str) -> Topics:
        """The topic names for one mission under this prefix."""
        return Topics(self.prefix, mission)


def _safe_level(name: str) -> str:
    """One topic level made from a mission name: no '/', '+', '#' or blanks."""
    out = "".join(c if c.isalnum() or c in "_.-" else "_" for c in name.strip())
    return out or "_"


@dataclasses.dataclass(frozen=True)
class Topics:
    """The topic layout (docs/mqtt.md): everything for a mission lives under ``<prefix>/swarm/<mission>/``."""

    prefix: str
    """Topic prefix from the URL's path."""
    mission: str
    """Mission name (sanitised into one topic level)."""

    @property
    def base(self) -> str:
        """``<prefix>/swarm/<mission>``."""
        return f"{self.prefix}/swarm/{_safe_level(self.mission)}"

    def drone_state(self, drone_id: int) -> str:
        """Per-drone state topic."""
        return f"{self.base}/drone/{int(drone_id)}/state"

    @property
    def swarm(self) -> str:
        """Swarm status topic."""
        return f"{self.base}/swarm"

    @property
    def training(self) -> str:
        """Training progress topic."""
        return f"{self.base}/training"

    @property
    def status(self) -> str:
        """Retained online/offline topic (with the last will)."""
        return f"{self.base}/status"

    @property
    def cmd(self) -> str:
        """Operator command topic."""
        return f"{self.base}/cmd"

    @property
    def ack(self) -> str:
        """Command acknowledgement topic."""
        return f"{self.base}/ack"


def _tls_file(value: str | Path | None, what: str) -> Path | None:
    if value is None or value == "":
        return None
    p = Path(value).expanduser()
    if not p.is_file():
        raise MissionError(f"{what} {str(value)!r}: no such file", hint="give the path of a PEM file")
    return p


def parse_mqtt_url(
    url: str,
    *,
    source: str = "--mqtt",
    ca: str | Path | None = None,
    cert: str | Path | None = None,
    key: str | Path | None = None,
    env: Mapping[str, str] | None = None,
) -> MqttConfig:
    """Parse a broker URL into an ``MqttConfig``.

    Accepts ``mqtt://[user[:password]@]host[:port][/prefix]`` and the same with ``mqtts://``. TLS files come
    from the arguments, else from the URL's query (``?ca=...&cert=...&key=...``), else from the environment
    (``SWARMCTL_MQTT_CA/CERT/KEY``). A user without a password takes ``SWARMCTL_MQTT_PASSWORD``.

    Args:
        url: The URL.
        source: What the URL came from, named in error messages (a flag, an env var, a mission field).
        ca, cert, key: TLS files from the command line; they win over the query and the environment.
        env: The environment (default ``os.environ``).

    Raises:
        MissionError: the URL or a TLS file is bad; the message names ``source`` and never the password.
    """
    env = os.environ if env is None else env
    shown = url
    try:
        parts = urlsplit(url.strip())
        if parts.password is not None:
            shown = url.replace(":" + parts.password + "@", ":***@", 1)
        port = parts.port
    except ValueError as err:
        raise MissionError(f"{source} {shown!r} is not a valid URL: {err}", hint=_URL_HINT) from None
    if parts.scheme not in ("mqtt", "mqtts"):
        raise MissionError(
            f"{source} {shown!r}: the scheme must be mqtt:// or mqtts://, got {parts.scheme or 'none'!r}",
            hint=_URL_HINT,
        )
    if not parts.hostname:
        raise MissionError(f"{source} {shown!r} names no broker host", hint=_URL_HINT)
    tls = parts.scheme == "mqtts"
    prefix = parts.path.strip("/") or DEFAULT_PREFIX
    if any(c in prefix for c in "+#") or "//" in prefix or any(c.isspace() for c in prefix):
        raise MissionError(
            f"{source} {shown!r}: the topic prefix {prefix!r} may not contain '+', '#', blanks or empty levels",
            hint=_URL_HINT,
        )
    query = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    unknown = set(query) - {"ca", "cert", "key"}
    if unknown:
        raise MissionError(f"{source} {shown!r}: unknown query parameter(s) {sorted(unknown)}", hint=_URL_HINT)
    ca = ca if ca is not None else query.get("ca", env.get(ENV_CA))
    cert = cert if cert is not None else query.get("cert", env.get(ENV_CERT))
    key = key if key is not None else query.get("key", env.get(ENV_KEY))
    ca_path, cert_path, key_path = (
        _tls_file(ca, "--mqtt-ca"),
        _tls_file(cert, "--mqtt-cert"),
        _tls_file(key, "--mqtt-key"),
    )
    if not tls and (ca_path or cert_path or key_path):
        raise MissionError(
            f"{source} {shown!r}: TLS files were given but the URL is mqtt://, not mqtts://",
            hint="use mqtts://host:8883/... to connect with TLS",
        )
    if key_path is not None and cert_path is None:
        raise MissionError("--mqtt-key was given without --mqtt-cert", hint="a client key needs its certificate")
    username = unquote(parts.username) if parts.username else None
    password = unquote(parts.password) if parts.password is not None else None
    if username is not None and password is None:
        password = env.get(ENV_PASSWORD)
    return MqttConfig(
        host=parts.hostname,
        port=port or (8883 if tls else 1883),
        tls=tls,
        username=username,
        password=password,
        prefix=prefix,
        ca_path=ca_path,
        cert_path=cert_path,
        key_path=key_path,
    )


_URL_HINT = "write it like mqtt://user:password@host:1883/prefix or mqtts://user@host:8883/prefix"


def resolve_mqtt_config(
    flag_url: str | None,
    *,
    mission_url: str | None = None,
    mission_source: str = "mission telemetry.mqtt_url",
    ca: str | Path | None = None,
    cert: str | Path | None = None,
    key: str | Path | None = None,
    env: Mapping[str, str] | None = None,
) -> MqttConfig | None:
    """The broker to use: ``--mqtt``, else ``$SWARMCTL_MQTT_URL``, else the mission's ``telemetry.mqtt_url``.

    Returns None when none of them is set (telemetry off). Raises ``MissionError`` naming whichever was used.
    """
    env = os.environ if env is None else env
    for url, source in ((flag_url, "--mqtt"), (env.get(ENV_URL), ENV_URL), (mission_url, mission_source)):
        if url:
            return parse_mqtt_url(url, source=source, ca=ca, cert=cert, key=key, env=env)
    if ca or cert or key:
        raise MissionError("--mqtt-ca/--mqtt-cert/--mqtt-key were given without a broker URL", hint="add --mqtt")
    return None


def client_kwargs(cfg: MqttConfig) -> dict[str, Any]:
    """Keyword arguments for ``aiomqtt.Client`` (host, port, credentials, TLS)."""
    kwargs: dict[str, Any] = {"hostname": cfg.host, "port": cfg.port}
    if cfg.username is not None:
        kwargs["username"] = cfg.username
        kwargs["password"] = cfg.password
    if cfg.tls:
        import aiomqtt

        kwargs["tls_params"] = aiomqtt.TLSParameters(
            ca_certs=str(cfg.ca_path) if cfg.ca_path else None,
            certfile=str(cfg.cert_path) if cfg.cert_path else None,
            keyfile=str(cfg.key_path) if cfg.key_path else None,
        )
    return kwargs


def describe_connect_error(err: BaseException, cfg: MqttConfig) -> str:
    """A one-line description of why connecting failed, for logs and ``BrokerError``."""
    from aiomqtt.exceptions import MqttConnectError

    if isinstance(err, MqttConnectError):
        rc = getattr(err.rc, "value", err.rc)
        why = str(getattr(err, "rc", "")) if hasattr(err.rc, "value") else str(err)
        return f"MQTT broker {cfg.redacted_url()} refused the connection: {why} (reason code {rc})"
    text = str(err) or type(err).__name__
    return f"MQTT broker {cfg.redacted_url()}: {text}"


def connect_failure(err: BaseException, cfg: MqttConfig) -> BrokerError:
    """The ``BrokerError`` for a one-shot client (monitor, operator command) that could not talk to the broker."""
    return BrokerError(
        describe_connect_error(err, cfg),
        hint="is the broker running, and are the user and password right? (see docs/mqtt.md)",
    )


def is_refusal(err: BaseException) -> bool:
    """Whether a connect error is the broker refusing us (bad credentials, not authorised): retrying won't help."""
    from aiomqtt.exceptions import MqttConnectError  # not re-exported by aiomqtt 2.5's top level

    return isinstance(err, MqttConnectError)


def raise_if_cancelling(err: BaseException | None = None) -> None:
    """Re-raise the cancellation an ``MqttError`` stands in for, so a reconnect loop cannot swallow it.

    When a task is cancelled inside ``async with aiomqtt.Client(...)``, the client's ``__aexit__`` waits for
    the disconnect with its timeout, and if that runs out it raises ``MqttError("Operation timed out")`` in
    place of the ``CancelledError`` (aiomqtt 2.5). A loop that catches ``MqttError`` to reconnect would then
    reconnect and run on forever, and whoever cancelled it (the flight's cleanup, ``stop()``) would wait for
    ever. Call this first in every such ``except aiomqtt.MqttError`` handler.

    Also call it (with no error) right after an await inside such a loop that may have swallowed a
    cancellation: Python 3.11's ``asyncio.wait_for``, which aiomqtt's ``publish`` uses, returns the result
    instead of raising when the awaited thing completes just as the task is cancelled (fixed in 3.12). The
    command stream's acknowledgement is such an await: its broker's PUBACK can arrive in the same loop turn as
    the cancellation, and the stream then went on waiting for the next command with the cancellation lost.

    Raises:
        asyncio.CancelledError: the current task has a cancellation pending (``Task.cancelling()``).
    """
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError from err


# ---------------------------------------------------------------------------------------------------------
# Message normalisation (runs in the caller's thread: cheap, never raises)


def _jsonable(x: Any, depth: int = 0) -> Any:
    """Plain JSON values: numpy arrays/scalars to lists/numbers, non-finite floats to None, the rest to str."""
    if x is None or isinstance(x, bool | str | int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if depth > 4:
        return str(x)
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v, depth + 1) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v, depth + 1) for v in x]
    tolist = getattr(x, "tolist", None)  # numpy arrays and scalars, torch tensors
    if callable(tolist):
        try:
            return _jsonable(tolist(), depth + 1)
        except (TypeError, ValueError, RuntimeError):
            return str(x)
    return str(x)


NUM_DECIMALS = 4
"""Known numeric fields are rounded to this many decimals (0.1 mm, 0.1 ms): smaller messages, and no
``-4.26e-10`` noise from the estimators."""


def _num(v: Any) -> float | None:
    v = _jsonable(v)
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return round(float(v), NUM_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0


def _int(v: Any) -> int | None:
    v = _jsonable(v)
    if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v) or v < 0:
        return None
    return int(v)


def _bool(v: Any) -> bool | None:
    v = _jsonable(v)
    return v if isinstance(v, bool) else None


def _str(v: Any) -> str | None:
    return None if v is None else str(v)


def _verdict(v: Any) -> Any:
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, Mapping):
        return _jsonable(v)
    return str(v)


def _vec(v: Any) -> list[float] | None:
    v = _jsonable(v)
    if not isinstance(v, list) or not 2 <= len(v) <= 3:
        return None
    out = [c for c in (_num(c) for c in v) if c is not None]
    return out if len(out) == len(v) else None


def _pct(v: Any) -> float | None:
    x = _num(v)
    return x if x is not None and 0 <= x <= 100 else None


def _rate(v: Any) -> float | None:
    x = _num(v)
    return x if x is not None and 0 <= x <= 1 else None


DRONE_FIELDS: dict[str, Callable[[Any], Any]] = {
    "time_s": _num,
    "pos_m": _vec,
    "vel_m_s": _vec,
    "mode": _str,
    "armed": _bool,
    "battery": _pct,
    "link_age_s": _num,
}
SWARM_FIELDS: dict[str, Callable[[Any], Any]] = {
    "time_s": _num,
    "formation_error_m": _num,
    "min_separation_m": _num,
    "phase": _str,
    "step": _int,
    "formation": _int,
    "flight_id": _str,
    "verdict": _verdict,
}
TRAINING_FIELDS: dict[str, Callable[[Any], Any]] = {
    "stage": _int,
    "threshold_m": _num,
    "episode": _int,
    "success_rate": _rate,
    "mean_reward": _num,
    "updates_per_s": _num,
}


def _normalise(fields: Mapping[str, Callable[[Any], Any]], data: Mapping[str, Any]) -> dict[str, Any]:
    """Every known field (coerced to its schema type, None when missing or unusable) plus ``extra``."""
    out = {name: conv(data.get(name)) for name, conv in fields.items()}
    out["extra"] = {str(k): _jsonable(v) for k, v in data.items() if k not in fields}
    return out


# ---------------------------------------------------------------------------------------------------------
# The sink


@dataclasses.dataclass(frozen=True)
class SinkStats:
    """A snapshot of an ``MqttSink``'s counters."""

    queued: int
    """Messages waiting in the queue now."""
    sent: int
    """Messages handed to the broker connection."""
    dropped: int
    """Messages dropped because the queue was full (always the oldest)."""
    throttled: int
    """Drone-state / swarm-status calls skipped by the rate limit (by design, not a loss)."""
    invalid: int
    """Calls that could not be turned into a message (counted, never raised)."""
    connected: bool
    """Whether the publisher is connected to the broker now."""
    connects: int
    """Successful connections so far (1 + reconnects)."""
    failures: int
    """Failed connection attempts and lost connections so far."""
    last_error: str | None
    """The newest connection problem, if any."""


@dataclasses.dataclass
class _Item:
    topic: str
    payload: dict[str, Any]
    qos: int = 0
    retain: bool = False


class MqttSink:
    """A ``TelemetrySink`` publishing JSON to an MQTT broker. Producer methods are thread-safe, never block,
    never raise. See the module docstring for the threading model.

    Args:
        cfg: Broker connection settings.
        mission: Mission name (topic level and the ``mission`` field of every message).
        role: What is publishing (``train``, ``fly``, ...): goes into the retained status message.
        rate_hz: At most this many drone-state messages per drone, and swarm-status messages, per second.
        queue_size: Bound of the queue; when full the oldest message is dropped and counted.
        backoff_initial_s, backoff_max_s: Reconnect delays double from the first to the second.
        keepalive_s: MQTT keepalive; a silently dead broker is noticed within about 1.5 times this.
        clock: Monotonic clock used by the rate limit (injectable for tests).
    """

    def __init__(
        self,
        cfg: MqttConfig,
        mission: str,
        *,
        role: str = "swarmctl",
        rate_hz: float = 5.0,
        queue_size: int = 1000,
        backoff_initial_s: float = 0.25,
        backoff_max_s: float = RECONNECT_BACKOFF_MAX_S,
        keepalive_s: int = 10,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_hz > 0:
            raise MissionError(f"telemetry rate_hz must be positive, got {rate_hz}")
        if queue_size < 1:
            raise MissionError(f"telemetry queue_size must be at least 1, got {queue_size}")
        self.cfg = cfg
        self.mission = mission
        self.role = role
        self.topics = cfg.topics(mission)
        self.client_id = f"swarmctl-{role}-{uuid.uuid4().hex[:8]}"
        self._period_s = 1.0 / rate_hz
        self._backoff = (backoff_initial_s, backoff_max_s)
        self._keepalive_s = keepalive_s
        self._clock = clock
        self._lock = threading.Lock()
        self._queue: collections.deque[_Item] = collections.deque(maxlen=queue_size)
        self._last_drone_s: dict[int, float] = {}
        self._last_swarm_s = -math.inf
        self._seq = 0
        self._sent = self._dropped = self._throttled = self._invalid = 0
        self._connects = self._failures = 0
        self._connected = False
        self._last_error: str | None = None
        self._refused: str | None = None
        self._closing = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._waiting = False
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._connected_once = threading.Event()
        self._done = threading.Event()

    # -- producer side (any thread) -------------------------------------------------------------------
    def drone_state(self, drone_id: int, state: dict[str, Any]) -> None:
        """Queue one drone's state (rate-limited per drone). Never blocks or raises."""
        try:
            now = self._clock()
            drone_id = int(drone_id)
            with self._lock:
                if now - self._last_drone_s.get(drone_id, -math.inf) < self._period_s:
                    self._throttled += 1
                    return
                self._last_drone_s[drone_id] = now
            payload = {"drone_id": drone_id, "agent": f"uav_{drone_id}", **_normalise(DRONE_FIELDS, state)}
            self._offer(self.topics.drone_state(drone_id), payload)
        except Exception:  # noqa: BLE001 - the TelemetrySink contract: never raise into the control loop
            self._count_invalid("drone_state")

    def swarm_status(self, status: dict[str, Any]) -> None:
        """Queue the swarm status (rate-limited). Never blocks or raises."""
        try:
            now = self._clock()
            with self._lock:
                if now - self._last_swarm_s < self._period_s:
                    self._throttled += 1
                    return
                self._last_swarm_s = now
            self._offer(self.topics.swarm, _normalise(SWARM_FIELDS, status))
        except Exception:  # noqa: BLE001 - never raise into the caller
            self._count_invalid("swarm_status")

    def training_progress(self, progress: dict[str, Any]) -> None:
        """Queue a training progress report (not rate-limited). Never blocks or raises."""
        try:
            self._offer(self.topics.training, _normalise(TRAINING_FIELDS, progress))
        except Exception:  # noqa: BLE001 - never raise into the caller
            self._count_invalid("training_progress")

    def _count_invalid(self, what: str) -> None:
        with self._lock:
            self._invalid += 1
        log.debug("telemetry: could not turn a %s call into a message", what, exc_info=True)

    def _offer(self, topic: str, body: dict[str, Any], *, qos: int = 0, retain: bool = False) -> None:
        with self._lock:
            if self._closing:
                return
            payload = {"v": SCHEMA_VERSION, "mission": self.mission, "seq": self._seq,
                       "stamp_unix_s": round(time.time(), 3)}
            payload.update(body)
            self._seq += 1
            if len(self._queue) == self._queue.maxlen:
                self._dropped += 1  # deque(maxlen) discards the oldest on append
            self._queue.append(_Item(topic, payload, qos, retain))
            loop, wake = (self._loop, self._wake) if self._waiting else (None, None)
            self._waiting = False
        if loop is not None and wake is not None:
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:  # the publisher's loop already closed: nothing left to wake
                pass

    def stats(self) -> SinkStats:
        """The counters now."""
        with self._lock:
            return SinkStats(
                queued=len(self._queue),
                sent=self._sent,
                dropped=self._dropped,
                throttled=self._throttled,
                invalid=self._invalid,
                connected=self._connected,
                connects=self._connects,
                failures=self._failures,
                last_error=self._last_error,
            )

    # -- lifetime --------------------------------------------------------------------------------------
    def start(self) -> MqttSink:
        """Run the publisher in a daemon thread with its own asyncio loop; returns self."""
        if self._thread is None:
            import importlib.util

            if importlib.util.find_spec("aiomqtt") is None:
                raise MissionError("MQTT telemetry needs the aiomqtt package", hint="pip install 'aiomqtt>=2'")
            self._thread = threading.Thread(target=self._thread_main, name=f"mqtt-{self.role}", daemon=True)
            self._thread.start()
            self._started.wait(5.0)
        return self

    def _thread_main(self) -> None:
        try:
            asyncio.run(self.run())
        except Exception:  # noqa: BLE001 - a bug in the publisher must not take the caller down; log it
            log.exception("telemetry: the MQTT publisher thread crashed")
        finally:
            self._started.set()  # never leave start() waiting
            self._done.set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` for the first connection; True once connected."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._connected_once.wait(0.05):
                return True
            if self._refused is not None or self._done.is_set():
                return False
        return self._connected_once.is_set()

    @property
    def refused(self) -> str | None:
        """Why the broker refused our credentials, if it did (retrying continues, but will not help)."""
        return self._refused

    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is queued (up to ``timeout_s``), send the retained 'offline' status, stop. Idempotent.

        In task mode (``await sink.run()``), ``close()`` asks the task to finish; await the task afterwards.
        """
        with self._lock:
            if self._closing:
                already = True
            else:
                already = False
                self._closing = True
            loop, wake = self._loop, self._wake
        if not already and loop is not None and wake is not None:
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:
                pass
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s + 1.0)

    def __enter__(self) -> MqttSink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- publisher side (one asyncio loop) -------------------------------------------------------------
    def _status(self, state: str, reason: str) -> bytes:
        body = {
            "v": SCHEMA_VERSION,
            "mission": self.mission,
            "state": state,
            "reason": reason,
            "role": self.role,
            "client_id": self.client_id,
            "stamp_unix_s": round(time.time(), 3),
        }
        return json.dumps(body).encode()

    async def run(self) -> None:
        """Connect, publish until ``close()``, reconnecting with exponential backoff. Never raises for
        broker problems; returns after ``close()``."""
        import aiomqtt

        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._started.set()
        delay_s = self._backoff[0]
        while not self._closing:
            will = aiomqtt.Will(self.topics.status, self._status("offline", "lost"), qos=1, retain=True)
            client = aiomqtt.Client(
                **client_kwargs(self.cfg),
                identifier=self.client_id,
                will=will,
                keepalive=self._keepalive_s,
                timeout=CONNECT_TIMEOUT_S,
            )
            try:
                async with client:
                    with self._lock:
                        self._connected = True
                        self._connects += 1
                        self._refused = None
                    delay_s = self._backoff[0]
                    if self._connects > 1:
                        log.warning("telemetry: reconnected to %s", self.cfg.redacted_url())
                    await client.publish(self.topics.status, self._status("online", "connected"), qos=1, retain=True)
                    self._connected_once.set()
                    await self._pump(client)
                    await client.publish(
                        self.topics.status, self._status("offline", "closed"), qos=1, retain=True, timeout=1.0
                    )
                    with self._lock:
                        self._connected = False
                return
            except aiomqtt.MqttError as err:
                raise_if_cancelling(err)
                text = describe_connect_error(err, self.cfg)
                with self._lock:
                    was_connected = self._connected
                    self._connected = False
                    self._failures += 1
                    self._last_error = text
                    if is_refusal(err):
                        self._refused = text
                if was_connected:
                    log.warning("telemetry: lost the broker (%s); reconnecting", text)
                elif self._failures == 1 or is_refusal(err):
                    log.warning("telemetry: cannot connect (%s); retrying with backoff", text)
                else:
                    log.debug("telemetry: reconnect attempt failed: %s", text)
            except Exception as err:  # noqa: BLE001 - a client bug must not end telemetry for the whole run
                with self._lock:
                    self._connected = False
                    self._failures += 1
                    self._last_error = f"{type(err).__name__}: {err}"
                log.exception("telemetry: unexpected error in the MQTT publisher; reconnecting")
            await self._sleep_unless_closing(delay_s)
            delay_s = min(delay_s * 2.0, self._backoff[1])

    async def _sleep_unless_closing(self, delay_s: float) -> None:
        assert self._wake is not None
        with self._lock:
            if self._closing:
                return
            self._wake.clear()
        try:
            async with asyncio.timeout(delay_s):
                while not self._closing:
                    await self._wake.wait()
                    self._wake.clear()
        except TimeoutError:
            pass

    async def _pump(self, client: Any) -> None:
        """Drain the queue into ``client`` until closing (then flush) or until the connection breaks."""
        import aiomqtt

        assert self._wake is not None
        watchdog = asyncio.create_task(self._watch(client))
        try:
            while True:
                if watchdog.done():
                    watchdog.result()  # raises the MqttError that ended the connection
                with self._lock:
                    item = self._queue.popleft() if self._queue else None
                    if item is None:
                        if self._closing:
                            return
                        self._waiting = True
                        self._wake.clear()
                if item is None:
                    waiter = asyncio.ensure_future(self._wake.wait())
                    try:
                        await asyncio.wait({watchdog, waiter}, timeout=1.0, return_when=asyncio.FIRST_COMPLETED)
                    finally:
                        waiter.cancel()
                    continue
                try:
                    data = json.dumps(item.payload, allow_nan=False).encode()
                except (TypeError, ValueError):
                    with self._lock:
                        self._invalid += 1
                    continue
                try:
                    await client.publish(item.topic, data, qos=item.qos, retain=item.retain)
                except aiomqtt.MqttError:
                    with self._lock:  # put it back (unless newer messages filled the queue meanwhile)
                        if len(self._queue) < (self._queue.maxlen or 0):
                            self._queue.appendleft(item)
                        else:
                            self._dropped += 1
                    raise
                with self._lock:
                    self._sent += 1
        finally:
            with self._lock:
                self._waiting = False
            watchdog.cancel()
            try:
                await watchdog
            except (asyncio.CancelledError, aiomqtt.MqttError):
                pass

    @staticmethod
    async def _watch(client: Any) -> None:
        """Raise ``MqttError`` as soon as the connection drops (aiomqtt ends message iteration that way)."""
        async for _ in client.messages:  # we subscribe to nothing; this only waits for a disconnect
            pass


def open_mqtt_sink(
    cfg: MqttConfig | str,
    mission: str,
    *,
    role: str = "swarmctl",
    rate_hz: float = 5.0,
    queue_size: int = 1000,
    **kwargs: Any,
) -> MqttSink:
    """Start an ``MqttSink`` in its own thread and return it (it connects in the background).

    ``cfg`` may be a URL string (parsed as ``--mqtt``). Close it with ``sink.close()`` or use it as a context
    manager. For a sink inside an existing asyncio loop, build ``MqttSink(...)`` and run ``await sink.run()``
    as a task instead.
    """
    if isinstance(cfg, str):
        cfg = parse_mqtt_url(cfg)
    return MqttSink(cfg, mission, role=role, rate_hz=rate_hz, queue_size=queue_size, **kwargs).start()


def example_acl(
    prefix: str = DEFAULT_PREFIX,
    *,
    vehicle_user: str = "vehicle",
    operator_user: str = "operator",
    monitor_user: str = "monitor",
) -> str:
    """A mosquitto ACL file for the topic layout: the vehicle side publishes telemetry and reads commands,
    the operator publishes commands and reads everything, the monitor only reads. The vehicle side also reads
    drone states: onboard agents (``swarmctl agent``) see their peers there. The tests' broker uses it."""
    base = f"{prefix}/swarm/+"
    return (
        f"# swarmctl topic ACL (docs/mqtt.md)\n"
        f"user {vehicle_user}\n"
        f"topic readwrite {base}/drone/+/state\n"
        f"topic write {base}/swarm\n"
        f"topic write {base}/training\n"
        f"topic write {base}/status\n"
        f"topic write {base}/ack\n"
        f"topic read {base}/cmd\n"
        f"\n"
        f"user {operator_user}\n"
        f"topic write {base}/cmd\n"
        f"topic read {prefix}/#\n"
        f"\n"
        f"user {monitor_user}\n"
        f"topic read {prefix}/#\n"
    )
