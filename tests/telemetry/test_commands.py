"""Operator command authentication without a broker: HMAC, time window, replay, shape. ``now_s`` is given."""

from __future__ import annotations

import json

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.errors import MissionError
from swarmctl.telemetry.commands import (
    CommandRejected,
    CommandVerifier,
    canonical_bytes,
    load_secret,
    sign_command,
)
from swarmctl.telemetry.schemas import COMMAND_KINDS, COMMAND_SCHEMA

SECRET = b"0123456789abcdef-shared-secret"
NOW_S = 1_800_000_000.0


def _verifier(**kw) -> CommandVerifier:
    return CommandVerifier(SECRET, "tri", **kw)


def _reject(v: CommandVerifier, payload: bytes | str, now_s: float = NOW_S) -> str:
    with pytest.raises(CommandRejected) as err:
        v.verify(payload, now_s=now_s)
    return err.value.reason


@pytest.mark.parametrize("kind", COMMAND_KINDS)
def test_signed_command_is_accepted(kind: str) -> None:
    start = NOW_S + 20.0 if kind == "start" else None  # a start carries the formation's start time
    payload = sign_command(kind, "tri", SECRET, now_s=NOW_S, operator="alice", start_unix_s=start)
    jsonschema.validate(json.loads(payload), COMMAND_SCHEMA)
    cmd = _verifier().verify(payload, now_s=NOW_S + 1.0)
    assert (cmd.kind, cmd.mission, cmd.operator) == (kind, "tri", "alice")
    assert cmd.issued_unix_s == NOW_S and cmd.received_unix_s == NOW_S + 1.0
    assert cmd.start_unix_s == start


def test_without_the_secret_is_refused() -> None:
    forged = sign_command("land", "tri", b"not-the-secret-at-all!!", now_s=NOW_S)
    assert _reject(_verifier(), forged) == "bad-signature"


def test_tampering_breaks_the_signature() -> None:
    fields = json.loads(sign_command("hold", "tri", SECRET, now_s=NOW_S))
    fields["kind"] = "abort"
    assert _reject(_verifier(), json.dumps(fields)) == "bad-signature"


def test_replay_is_refused() -> None:
    v = _verifier()
    payload = sign_command("hold", "tri", SECRET, now_s=NOW_S)
    v.verify(payload, now_s=NOW_S)
    assert _reject(v, payload, now_s=NOW_S + 0.5) == "replayed"
    # ... also after the nonce was forgotten: by then it is outside the window.
    assert _reject(v, payload, now_s=NOW_S + 60.0) == "stale"
    assert len(v._seen) == 0  # forgotten once outside the window


def test_forged_messages_do_not_use_up_nonces() -> None:
    v = _verifier()
    nonce = "ab" * 16
    assert _reject(v, sign_command("hold", "tri", b"wrong-secret-wrong-secret", now_s=NOW_S, nonce=nonce)) == (
        "bad-signature"
    )
    v.verify(sign_command("hold", "tri", SECRET, now_s=NOW_S, nonce=nonce), now_s=NOW_S)


def test_time_window() -> None:
    v = _verifier(window_s=5.0)
    assert _reject(v, sign_command("hold", "tri", SECRET, now_s=NOW_S - 5.1)) == "stale"
    assert _reject(v, sign_command("hold", "tri", SECRET, now_s=NOW_S + 5.1)) == "future"
    v.verify(sign_command("hold", "tri", SECRET, now_s=NOW_S - 4.9), now_s=NOW_S)
    v.verify(sign_command("hold", "tri", SECRET, now_s=NOW_S + 4.9), now_s=NOW_S)


def test_commands_signed_before_the_listener_started_are_refused() -> None:
    # The nonce memory dies with the process; not_before_s closes the replay-after-restart gap.
    old = sign_command("land", "tri", SECRET, now_s=NOW_S - 1.0)
    assert _reject(_verifier(not_before_s=NOW_S), old, now_s=NOW_S + 0.5) == "before-start"
    _verifier(not_before_s=NOW_S).verify(sign_command("land", "tri", SECRET, now_s=NOW_S + 0.1), now_s=NOW_S + 0.5)


def test_wrong_mission() -> None:
    assert _reject(_verifier(), sign_command("hold", "other", SECRET, now_s=NOW_S)) == "wrong-mission"


def _signed_fields(**changes) -> str:
    """A correctly signed message with some fields changed, then re-signed (so only the shape is wrong)."""
    fields = json.loads(sign_command("hold", "tri", SECRET, now_s=NOW_S))
    fields.update(changes)
    for k in [k for k, v in changes.items() if v is ...]:
        del fields[k]
    import hashlib
    import hmac

    fields["hmac"] = hmac.new(SECRET, canonical_bytes(fields), hashlib.sha256).hexdigest()
    return json.dumps(fields)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xff\xfe", "malformed"),
        ("not json", "malformed"),
        ("[1, 2]", "malformed"),
        ("{}", "malformed"),
        (_signed_fields(kind="selfdestruct"), "unknown-kind"),
        (_signed_fields(extra=1), "malformed"),
        (_signed_fields(nonce=...), "malformed"),
        (_signed_fields(v=2), "malformed"),
        (_signed_fields(v=True), "malformed"),
        (_signed_fields(issued_ms=1.5e12), "malformed"),
        (_signed_fields(issued_ms="now"), "malformed"),
        (_signed_fields(nonce="short"), "malformed"),
        (_signed_fields(nonce="Z" * 32), "malformed"),
        (_signed_fields(drones=[0]), "malformed"),
        (_signed_fields(operator="a b"), "malformed"),
        (_signed_fields(mission=""), "malformed"),
    ],
)
def test_malformed_is_refused(payload: bytes | str, reason: str) -> None:
    assert _reject(_verifier(), payload) == reason


def test_control_signed_fields_helper_makes_valid_messages() -> None:
    # The malformed cases above only fail because of the field they change.
    _verifier().verify(_signed_fields(), now_s=NOW_S)


@given(st.binary(max_size=300))
def test_random_bytes_never_accepted(payload: bytes) -> None:
    with pytest.raises(CommandRejected):
        _verifier().verify(payload, now_s=NOW_S)


@given(st.dictionaries(st.sampled_from(sorted(COMMAND_SCHEMA["properties"])), st.from_type(int) | st.text(max_size=70)))
def test_random_objects_never_accepted(fields: dict) -> None:
    with pytest.raises(CommandRejected):
        _verifier().verify(json.dumps(fields), now_s=NOW_S)


def test_secret_from_env() -> None:
    assert load_secret({"SWARMCTL_CMD_SECRET": "x" * 16}) == b"x" * 16
    with pytest.raises(MissionError, match="SWARMCTL_CMD_SECRET is not set"):
        load_secret({})
    with pytest.raises(MissionError, match="at least 16"):
        load_secret({"SWARMCTL_CMD_SECRET": "short"})


def test_sign_rejects_unknown_kind() -> None:
    with pytest.raises(MissionError, match="unknown command 'explode'"):
        sign_command("explode", "tri", SECRET, now_s=NOW_S)


def test_canonical_form_is_stable() -> None:
    fields = {"b": 1, "a": [1, 2], "hmac": "ignored", "c": None}
    assert canonical_bytes(fields) == b'{"a":[1,2],"b":1,"c":null}'


@given(
    st.sampled_from(["v", "kind", "mission", "operator", "issued_ms", "nonce"]),
    st.one_of(st.integers(), st.text(max_size=20), st.none(), st.booleans()),
)
def test_any_changed_field_is_refused(field: str, value) -> None:
    fields = json.loads(sign_command("hold", "tri", SECRET, now_s=NOW_S))
    if fields[field] == value and type(fields[field]) is type(value):
        return  # not a change
    fields[field] = value
    with pytest.raises(CommandRejected):
        _verifier().verify(json.dumps(fields), now_s=NOW_S)


def test_start_carries_a_signed_start_time() -> None:
    payload = sign_command("start", "tri", SECRET, now_s=NOW_S, start_unix_s=NOW_S + 30.0)
    fields = json.loads(payload)
    assert fields["start_ms"] == int((NOW_S + 30.0) * 1000)
    fields["start_ms"] += 1000  # a moved start time breaks the signature
    assert _reject(_verifier(), json.dumps(fields)) == "bad-signature"


def test_start_replayed_stale_or_without_a_time_is_refused() -> None:
    v = _verifier(window_s=5.0)
    payload = sign_command("start", "tri", SECRET, now_s=NOW_S, start_unix_s=NOW_S + 10.0)
    assert v.verify(payload, now_s=NOW_S).start_unix_s == NOW_S + 10.0
    assert _reject(v, payload, now_s=NOW_S + 1.0) == "replayed"
    old = sign_command("start", "tri", SECRET, now_s=NOW_S - 6.0, start_unix_s=NOW_S + 10.0)
    assert _reject(v, old) == "stale"
    # a start without its time, or another command with one, is malformed even when correctly signed
    from swarmctl.telemetry.commands import _mac

    for kind, extra in (("start", {}), ("hold", {"start_ms": int(NOW_S * 1000)})):
        fields = {k: val for k, val in json.loads(sign_command("hold", "tri", SECRET, now_s=NOW_S)).items()
                  if k != "hmac"}
        fields.update(kind=kind, nonce=("cd" if kind == "start" else "ef") * 16, **extra)
        fields["hmac"] = _mac(SECRET, fields)
        assert _reject(v, json.dumps(fields)) == "malformed"
    # a start time before the command, or too far ahead, is refused by the signer and the verifier
    with pytest.raises(MissionError):
        sign_command("start", "tri", SECRET, now_s=NOW_S, start_unix_s=NOW_S - 1.0)
    with pytest.raises(MissionError):
        sign_command("hold", "tri", SECRET, now_s=NOW_S, start_unix_s=NOW_S + 1.0)
