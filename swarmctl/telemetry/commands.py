"""Operator commands over MQTT (start, hold, resume, land, rtl, abort), authenticated twice.

1. The broker: the operator's user may publish to ``.../cmd``, the vehicle's user may only read it
   (``swarmctl.telemetry.mqtt.example_acl``).
2. The message: ``hmac`` is HMAC-SHA256 with a shared secret (``$SWARMCTL_CMD_SECRET``) over the canonical
   JSON of every other field, which include the mission, ``issued_ms`` and a random ``nonce``. The verifier
   rejects a command outside a time window around ``now_s`` and a nonce it has already accepted, so a
   recorded command cannot be replayed.

Unknown, malformed, unauthenticated, stale and replayed commands are rejected and logged, and acknowledged
with the reason on ``.../ack``; they are never yielded. Accepted commands are yielded to the caller, the flight
runtime, which passes them through its safety monitor like every other input. Verification is a pure
function of the message, the secret and ``now_s`` (plus the nonces seen), so tests are deterministic.

The operator side signs with ``sign_command`` and publishes with ``send_command``, which waits for the ack.

``start`` is for onboard agents (``swarmctl agent``): it carries ``start_ms``, the Unix time at which every agent
begins the formation (after taking off and flying to its start), covered by the HMAC like every field. Only a
``start`` has it, and it must lie between its ``issued_ms`` and ``MAX_START_AHEAD_S`` after it. The ground
runtime (``swarmctl fly``) ignores a ``start``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import hmac
import json
import logging
import os
import re
import secrets
import time
from collections.abc import AsyncIterator, Callable, Mapping
from typing import Any, Literal

from swarmctl.errors import MissionError
from swarmctl.telemetry.mqtt import (
    CONNECT_TIMEOUT_S,
    RECONNECT_BACKOFF_MAX_S,
    MqttConfig,
    client_kwargs,
    connect_failure,
    describe_connect_error,
    is_refusal,
    raise_if_cancelling,
)
from swarmctl.telemetry.schemas import COMMAND_KINDS, SCHEMA_VERSION

log = logging.getLogger(__name__)

ENV_SECRET = "SWARMCTL_CMD_SECRET"
"""Environment variable with the shared command secret (at least ``MIN_SECRET_CHARS`` characters)."""
MIN_SECRET_CHARS = 16

CommandKind = Literal["start", "hold", "resume", "land", "rtl", "abort"]
MAX_START_AHEAD_S = 3600.0
"""A ``start`` may name a formation start at most this long after it was signed."""
_NONCE = re.compile(r"^[0-9a-f]{16,64}$")
_HMAC = re.compile(r"^[0-9a-f]{64}$")
_OPERATOR = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_FIELDS = {"v", "kind", "mission", "operator", "issued_ms", "nonce", "hmac"}
_START_FIELDS = _FIELDS | {"start_ms"}


class CommandRejected(Exception):
    """A command that must not be acted on; ``reason`` is a short machine-readable word plus detail."""

    def __init__(self, reason: str, detail: str, *, nonce: str | None = None, kind: str | None = None) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.nonce = nonce
        self.kind = kind


@dataclasses.dataclass(frozen=True)
class OperatorCommand:
    """An authenticated, fresh operator command."""

    kind: CommandKind
    """hold (stop and hover), resume (continue the mission), land, rtl (return to launch), abort (land now
    and end the flight with FlightAborted)."""
    mission: str
    """Mission name the command was signed for."""
    operator: str
    """Who signed it (free text from the message, authenticated by the HMAC)."""
    issued_unix_s: float
    """When the operator signed it, Unix seconds."""
    nonce: str
    """The command's unique nonce."""
    received_unix_s: float
    """When the verifier accepted it (its ``now_s``)."""
    start_unix_s: float | None = None
    """``start`` only: when the agents begin the formation, Unix seconds."""


def load_secret(env: Mapping[str, str] | None = None) -> bytes:
    """The shared command secret from ``$SWARMCTL_CMD_SECRET``.

    Raises:
        MissionError: it is unset or shorter than 16 characters.
    """
    env = os.environ if env is None else env
    value = env.get(ENV_SECRET, "")
    if not value:
        raise MissionError(
            f"{ENV_SECRET} is not set: operator commands need a shared secret",
            hint=f"export {ENV_SECRET}=$(openssl rand -hex 32) on the vehicle side and the operator's machine",
        )
    if len(value) < MIN_SECRET_CHARS:
        raise MissionError(
            f"{ENV_SECRET} is {len(value)} characters long; it must have at least {MIN_SECRET_CHARS}",
            hint="use a long random value, e.g. openssl rand -hex 32",
        )
    return value.encode()


def canonical_bytes(fields: Mapping[str, Any]) -> bytes:
    """The bytes the HMAC covers: every field but ``hmac`` as JSON, keys sorted, no blanks, ASCII only."""
    body = {k: v for k, v in fields.items() if k != "hmac"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def _mac(secret: bytes, fields: Mapping[str, Any]) -> str:
    return hmac.new(secret, canonical_bytes(fields), hashlib.sha256).hexdigest()


def sign_command(
    kind: str,
    mission: str,
    secret: bytes,
    *,
    now_s: float,
    operator: str = "operator",
    nonce: str | None = None,
    start_unix_s: float | None = None,
) -> bytes:
    """Build a signed command message (JSON bytes) for ``.../cmd``. Commands apply to the whole swarm.

    Args:
        start_unix_s: for ``start`` (required there, refused elsewhere): when the formation begins, Unix
            seconds, between ``now_s`` and ``MAX_START_AHEAD_S`` after it.

    Raises:
        MissionError: an unknown kind, a bad operator name, or a missing or misplaced start time.
    """
    if kind not in COMMAND_KINDS:
        raise MissionError(f"unknown command {kind!r}", hint=f"use one of {', '.join(COMMAND_KINDS)}")
    if not _OPERATOR.match(operator):
        raise MissionError(f"--operator {operator!r} must be 1-64 of A-Z a-z 0-9 _ . -")
    if (kind == "start") != (start_unix_s is not None):
        raise MissionError(f"a start time goes with `start` only, and `start` needs one (command {kind!r})",
                           hint="swarmctl mqtt-command MISSION start --start-in-s SECONDS")
    if start_unix_s is not None and not 0.0 <= start_unix_s - now_s <= MAX_START_AHEAD_S:
        raise MissionError(f"the start time is {start_unix_s - now_s:.1f} s from now; it must be 0 to "
                           f"{MAX_START_AHEAD_S:g} s ahead", hint="--start-in-s SECONDS")
    fields: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "kind": kind,
        "mission": mission,
        "operator": operator,
        "issued_ms": int(round(now_s * 1000)),
        "nonce": nonce if nonce is not None else secrets.token_hex(16),
    }
    if start_unix_s is not None:
        fields["start_ms"] = int(round(start_unix_s * 1000))
    fields["hmac"] = _mac(secret, fields)
    return json.dumps(fields, sort_keys=True).encode()


class CommandVerifier:
    """Checks commands for one mission: shape, HMAC, time window, nonce reuse.

    Args:
        secret: The shared secret (``load_secret()``).
        mission: Only commands signed for this mission name are accepted.
        window_s: Accept commands issued at most this long before (or after, for clock skew) ``now_s``.
        max_nonces: Bound on remembered nonces; they are forgotten once outside the window (a replay of an
            older command is then refused as stale).
        not_before_s: Refuse commands signed before this Unix time (reason ``before-start``). Pass the time
            the listener starts: the nonce memory does not survive a restart of the process, and this stops a
            command captured just before a restart from being replayed after it.
    """

    def __init__(
        self,
        secret: bytes,
        mission: str,
        *,
        window_s: float = 10.0,
        max_nonces: int = 100_000,
        not_before_s: float | None = None,
    ) -> None:
        if len(secret) < MIN_SECRET_CHARS:
            raise MissionError(f"the command secret must have at least {MIN_SECRET_CHARS} characters")
        if not window_s > 0:
            raise MissionError(f"the command window must be positive, got {window_s} s")
        self._secret = secret
        self.mission = mission
        self.window_s = window_s
        self._max_nonces = max_nonces
        self._not_before_ms = None if not_before_s is None else int(round(not_before_s * 1000))
        self._seen: dict[str, int] = {}  # nonce -> issued_ms, for accepted commands inside the window

    def verify(self, payload: bytes | str, now_s: float) -> OperatorCommand:
        """Return the command if it is authentic, fresh and new; raise ``CommandRejected`` otherwise.

        Order: parse and shape (``malformed``), mission (``wrong-mission``), HMAC (``bad-signature``), time
        (``stale``/``future``/``before-start``), nonce (``replayed``). A nonce is remembered only after the HMAC checked out,
        so forged messages cannot fill the nonce store.
        """
        now_ms = int(round(now_s * 1000))
        self._forget_before(now_ms - int(self.window_s * 1000) - 1)
        try:
            fields = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as err:
            raise CommandRejected("malformed", f"not JSON ({err})") from None
        if not isinstance(fields, dict):
            raise CommandRejected("malformed", "not a JSON object")
        nonce = fields.get("nonce") if isinstance(fields.get("nonce"), str) else None
        kind = fields.get("kind") if isinstance(fields.get("kind"), str) else None
        self._check_shape(fields, nonce, kind)
        if fields["mission"] != self.mission:
            raise CommandRejected(
                "wrong-mission", f"signed for {fields['mission']!r}, not {self.mission!r}", nonce=nonce, kind=kind
            )
        if not hmac.compare_digest(_mac(self._secret, fields), fields["hmac"]):
            raise CommandRejected("bad-signature", "the HMAC does not match", nonce=nonce, kind=kind)
        age_s = (now_ms - fields["issued_ms"]) / 1000.0
        if age_s > self.window_s:
            raise CommandRejected("stale", f"issued {age_s:.1f} s ago (window {self.window_s:g} s)", nonce=nonce, kind=kind)
        if age_s < -self.window_s:
            raise CommandRejected(
                "future", f"issued {-age_s:.1f} s in the future (window {self.window_s:g} s)", nonce=nonce, kind=kind
            )
        if self._not_before_ms is not None and fields["issued_ms"] < self._not_before_ms:
            raise CommandRejected("before-start", "signed before this listener started", nonce=nonce, kind=kind)
        if fields["nonce"] in self._seen:
            raise CommandRejected("replayed", "this nonce was already accepted", nonce=nonce, kind=kind)
        if len(self._seen) >= self._max_nonces:
            raise CommandRejected("busy", "too many commands inside the window", nonce=nonce, kind=kind)
        self._seen[fields["nonce"]] = fields["issued_ms"]
        return OperatorCommand(
            kind=fields["kind"],
            mission=fields["mission"],
            operator=fields["operator"],
            issued_unix_s=fields["issued_ms"] / 1000.0,
            nonce=fields["nonce"],
            received_unix_s=now_s,
            start_unix_s=fields["start_ms"] / 1000.0 if "start_ms" in fields else None,
        )

    def _forget_before(self, cutoff_ms: int) -> None:
        # Anything issued before the window's start would be refused as stale anyway.
        for n in [n for n, t in self._seen.items() if t < cutoff_ms]:
            del self._seen[n]

    @staticmethod
    def _check_shape(fields: dict[str, Any], nonce: str | None, kind: str | None) -> None:
        def bad(detail: str, reason: str = "malformed") -> CommandRejected:
            return CommandRejected(reason, detail, nonce=nonce, kind=kind)

        want = _START_FIELDS if fields.get("kind") == "start" else _FIELDS
        missing = want - set(fields)
        if missing:
            raise bad(f"missing field(s) {sorted(missing)}")
        extra = set(fields) - want
        if extra:
            raise bad(f"unknown field(s) {sorted(extra)}")
        if fields["v"] != SCHEMA_VERSION or isinstance(fields["v"], bool):
            raise bad(f"version {fields['v']!r}, expected {SCHEMA_VERSION}")
        if fields["kind"] not in COMMAND_KINDS:
            raise bad(f"unknown command kind {fields['kind']!r}", reason="unknown-kind")
        if not isinstance(fields["mission"], str) or not fields["mission"]:
            raise bad("mission must be a non-empty string")
        if not isinstance(fields["operator"], str) or not _OPERATOR.match(fields["operator"]):
            raise bad("operator must be 1-64 of A-Z a-z 0-9 _ . -")
        t = fields["issued_ms"]
        if not isinstance(t, int) or isinstance(t, bool) or t < 0:
            raise bad("issued_ms must be a non-negative integer (Unix milliseconds)")
        if not isinstance(fields["nonce"], str) or not _NONCE.match(fields["nonce"]):
            raise bad("nonce must be 16-64 lower-case hex digits")
        if not isinstance(fields["hmac"], str) or not _HMAC.match(fields["hmac"]):
            raise bad("hmac must be 64 lower-case hex digits")
        if "start_ms" in fields:
            st = fields["start_ms"]
            if not isinstance(st, int) or isinstance(st, bool) or not 0 <= st - t <= MAX_START_AHEAD_S * 1000:
                raise bad(f"start_ms must be an integer (Unix milliseconds) from issued_ms to "
                          f"{MAX_START_AHEAD_S:g} s after it")


def ack_payload(mission: str, *, accepted: bool, reason: str, nonce: str | None, kind: str | None) -> bytes:
    """The acknowledgement JSON published on ``.../ack`` (schema ``ACK_SCHEMA``)."""
    return json.dumps(
        {
            "v": SCHEMA_VERSION,
            "mission": mission,
            "nonce": nonce,
            "kind": kind,
            "accepted": accepted,
            "reason": reason,
            "stamp_unix_s": time.time(),
        }
    ).encode()


async def send_command(cfg: MqttConfig, mission: str, payload: bytes, *, wait_s: float) -> dict[str, Any] | None:
    """Publish a signed command (``sign_command``'s bytes) on the mission's ``cmd`` topic, then wait for its
    acknowledgement: the first message on ``ack`` that carries the command's nonce.

    Args:
        cfg: Broker settings (the operator's credentials: write ``cmd``, read ``ack``).
        mission: The mission name the command was signed for.
        payload: The signed command.
        wait_s: How long to wait for the acknowledgement; 0 or less publishes without waiting.

    Returns:
        The acknowledgement, or None when not waiting or when none came within ``wait_s``.

    Raises:
        BrokerError: the broker could not be reached, refused us, or went away.
    """
    import aiomqtt

    nonce = json.loads(payload)["nonce"]
    topics = cfg.topics(mission)
    try:
        async with aiomqtt.Client(**client_kwargs(cfg), timeout=5.0) as client:
            if wait_s > 0:
                await client.subscribe(topics.ack, qos=1)
            await client.publish(topics.cmd, payload, qos=1)
            if wait_s <= 0:
                return None
            try:
                async with asyncio.timeout(wait_s):
                    async for message in client.messages:
                        try:
                            ack = json.loads(message.payload)
                        except (ValueError, TypeError):
                            continue
                        if isinstance(ack, dict) and ack.get("nonce") == nonce:
                            return ack
            except TimeoutError:
                pass
            return None
    except aiomqtt.MqttError as err:
        raise_if_cancelling(err)
        raise connect_failure(err, cfg) from None


async def command_stream(
    cfg: MqttConfig,
    verifier: CommandVerifier,
    *,
    clock: Callable[[], float] = time.time,
    ack: bool = True,
    backoff_initial_s: float = 0.25,
    backoff_max_s: float = RECONNECT_BACKOFF_MAX_S,
    keepalive_s: int = 10,
    on_subscribed: Callable[[], None] | None = None,
) -> AsyncIterator[OperatorCommand]:
    """Yield accepted operator commands from ``<prefix>/swarm/<mission>/cmd`` for as long as it is iterated.

    Connects with ``cfg`` (the vehicle side's credentials: read ``cmd``, write ``ack``). Broker trouble is
    logged and retried with exponential backoff and never raised; rejected commands are logged at WARNING,
    acknowledged with their reason, and skipped. Run it in the flight runtime's loop and feed each command to
    the safety monitor::

        verifier = CommandVerifier(load_secret(), mission.name, not_before_s=time.time())
        async for cmd in command_stream(cfg, verifier):
            monitor.operator_command(cmd, now_s=time.monotonic())

    Args:
        cfg: Broker settings.
        verifier: Checks each message (its nonce memory survives reconnects).
        clock: Wall clock (Unix seconds) passed to ``verifier.verify`` as ``now_s``.
        ack: Publish an acknowledgement for every message received.
        backoff_initial_s, backoff_max_s: Reconnect delays.
        keepalive_s: MQTT keepalive.
        on_subscribed: Called after every (re)subscription (tests use it to know when to publish).
    """
    import aiomqtt

    topics = cfg.topics(verifier.mission)
    delay_s = backoff_initial_s
    failures = 0
    while True:
        try:
            async with aiomqtt.Client(**client_kwargs(cfg), keepalive=keepalive_s, timeout=CONNECT_TIMEOUT_S) as client:
                await client.subscribe(topics.cmd, qos=1)
                if failures:
                    log.warning("commands: reconnected to %s", cfg.redacted_url())
                failures = 0
                delay_s = backoff_initial_s
                if on_subscribed is not None:
                    on_subscribed()
                async for message in client.messages:
                    payload = message.payload if isinstance(message.payload, bytes | str) else b""
                    try:
                        cmd = verifier.verify(payload, now_s=clock())
                    except CommandRejected as rej:
                        log.warning("commands: rejected a command on %s: %s", topics.cmd, rej)
                        if ack:
                            await _ack(client, topics.ack, verifier.mission, False, rej.reason, rej.nonce, rej.kind)
                        continue
                    log.info("commands: accepted %s from %s (nonce %s)", cmd.kind, cmd.operator, cmd.nonce)
                    if ack:
                        await _ack(client, topics.ack, verifier.mission, True, "accepted", cmd.nonce, cmd.kind)
                    yield cmd
        except aiomqtt.MqttError as err:
            raise_if_cancelling(err)
            failures += 1
            text = describe_connect_error(err, cfg)
            if failures == 1 or is_refusal(err):
                log.warning("commands: broker problem (%s); retrying with backoff", text)
            else:
                log.debug("commands: reconnect attempt failed: %s", text)
        await asyncio.sleep(delay_s)
        delay_s = min(delay_s * 2.0, backoff_max_s)


async def _ack(
    client: Any, topic: str, mission: str, accepted: bool, reason: str, nonce: str | None, kind: str | None
) -> None:
    import aiomqtt

    try:
        await client.publish(
            topic, ack_payload(mission, accepted=accepted, reason=reason, nonce=nonce, kind=kind), qos=1, timeout=2.0
        )
    except aiomqtt.MqttError as err:  # an ack is a courtesy: losing one must not stop the command stream
        log.warning("commands: could not acknowledge on %s: %s", topic, err)
    raise_if_cancelling()  # Python 3.11's wait_for in publish may have swallowed a cancellation (see there)
