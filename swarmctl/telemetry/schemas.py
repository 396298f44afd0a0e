"""JSON schemas of every MQTT message swarmctl publishes or accepts, and the topic layout.

The schemas live here, in code; ``docs/mqtt.md`` embeds them verbatim (a test checks the two agree, and
``python -m swarmctl.telemetry.schemas docs/mqtt.md`` rewrites the doc's generated section). Tests validate
real messages received from a real broker against them.

Every telemetry message carries an envelope added by the publisher: ``v`` (schema version), ``mission``,
``seq`` (per-publisher counter: gaps mean messages were dropped), ``stamp_unix_s`` (wall clock when the
message was queued). Every field a message type knows is always present (``null`` when the caller did not
supply it), and fields the caller added beyond those go, JSON-converted, into ``extra``.
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any

SCHEMA_VERSION = 1
"""Bumped whenever a message layout changes incompatibly."""

_NUM_OR_NULL: dict[str, Any] = {"type": ["number", "null"]}
_VEC_OR_NULL: dict[str, Any] = {
    "type": ["array", "null"],
    "items": {"type": "number"},
    "minItems": 2,
    "maxItems": 3,
}


def _envelope() -> dict[str, Any]:
    return {
        "v": {"const": SCHEMA_VERSION, "description": "Schema version."},
        "mission": {"type": "string", "minLength": 1, "description": "Mission name (from the mission file)."},
        "seq": {"type": "integer", "minimum": 0, "description": "Per-publisher message counter; gaps are drops."},
        "stamp_unix_s": {"type": "number", "description": "Wall-clock time the message was queued, Unix seconds."},
    }


def _message_schema(title: str, description: str, fields: dict[str, Any]) -> dict[str, Any]:
    props = {**_envelope(), **fields, "extra": {"type": "object", "description": "Caller fields beyond these."}}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


DRONE_STATE_SCHEMA: dict[str, Any] = _message_schema(
    "drone state",
    "One drone's state, published at most telemetry.rate_hz times a second per drone.",
    {
        "drone_id": {"type": "integer", "minimum": 0, "description": "0-based drone index (sysid - 1)."},
        "agent": {"type": "string", "pattern": "^uav_[0-9]+$", "description": "Agent name uav_<drone_id>."},
        "time_s": {**_NUM_OR_NULL, "description": "Mission time of the sample, seconds."},
        "pos_m": {**_VEC_OR_NULL, "description": "Position [x, y] or [x, y, z] in the mission frame (ENU), metres."},
        "vel_m_s": {**_VEC_OR_NULL, "description": "Velocity [vx, vy] or [vx, vy, vz] (ENU), m/s."},
        "mode": {"type": ["string", "null"], "description": "Flight mode, e.g. GUIDED, LAND, or 'surrogate'."},
        "armed": {"type": ["boolean", "null"], "description": "Whether the motors are armed."},
        "battery": {
            "type": ["number", "null"],
            "minimum": 0,
            "maximum": 100,
            "description": "Remaining battery charge, percent.",
        },
        "link_age_s": {**_NUM_OR_NULL, "description": "Age of the newest telemetry sample from the vehicle, s."},
    },
)

SWARM_STATUS_SCHEMA: dict[str, Any] = _message_schema(
    "swarm status",
    "Swarm-level status, published at most telemetry.rate_hz times a second.",
    {
        "time_s": {**_NUM_OR_NULL, "description": "Mission time, seconds."},
        "formation_error_m": {**_NUM_OR_NULL, "description": "RMS distance of the drones to their slots (as fly and eval report it), m."},
        "min_separation_m": {
            **_NUM_OR_NULL,
            "description": "Smallest pairwise distance between drones, m; null when unknown, or when there is no pair (one drone).",
        },
        "phase": {
            "type": ["string", "null"],
            "description": "Where the flight is: takeoff, transit, control, hold, land, landed (null: not a flight).",
        },
        "step": {
            "type": ["integer", "null"],
            "minimum": 0,
            "description": "Control steps run so far in this flight (null before the policy starts).",
        },
        "formation": {
            "type": ["integer", "null"],
            "minimum": 0,
            "description": "Index of the formation being flown, 0-based: a mission's formations (a sequence) are "
                           "flown one after the other; 0 for a single formation (null: not a flight).",
        },
        "flight_id": {
            "type": ["string", "null"],
            "description": "One id per flight: a monitor drops what it kept of a flight when a new id appears.",
        },
        "verdict": {
            "type": ["object", "string", "null"],
            "description": "The safety monitor's verdict: its to_json() object (action, aborted, trips), or a word.",
            "properties": {
                "action": {"type": "string", "description": "FLY, HOLD, LAND, RTL, ..."},
                "aborted": {"type": "boolean"},
                "trips": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "properties": {
                            "monitor": {"type": "string"},
                            "reason": {"type": "string"},
                            "drones": {"type": "array", "items": {"type": "integer"}},
                            "action": {"type": "string"},
                        },
                    },
                },
            },
        },
    },
)

TRAINING_SCHEMA: dict[str, Any] = _message_schema(
    "training progress",
    "Training progress, one message per report from the trainer (not rate-limited).",
    {
        "stage": {"type": ["integer", "null"], "minimum": 0, "description": "Curriculum stage, 0-based."},
        "threshold_m": {**_NUM_OR_NULL, "description": "The stage's success radius, metres."},
        "episode": {"type": ["integer", "null"], "minimum": 0, "description": "Episodes finished so far."},
        "success_rate": {
            "type": ["number", "null"],
            "minimum": 0,
            "maximum": 1,
            "description": "Success rate over the promotion window.",
        },
        "mean_reward": {**_NUM_OR_NULL, "description": "Mean episode return over the window."},
        "updates_per_s": {**_NUM_OR_NULL, "description": "Gradient updates per second."},
    },
)

STATUS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "publisher status",
    "description": "Retained. 'online' on every (re)connect; 'offline' on a clean close, or as the broker-sent "
    "last will (reason 'lost') when the publisher vanishes.",
    "type": "object",
    "properties": {
        "v": {"const": SCHEMA_VERSION},
        "mission": {"type": "string", "minLength": 1},
        "state": {"enum": ["online", "offline"]},
        "reason": {"enum": ["connected", "closed", "lost"]},
        "role": {"type": "string", "description": "What publishes: train, eval, fly, sitl-up, ..."},
        "client_id": {"type": "string"},
        "stamp_unix_s": {"type": "number", "description": "When this status was made (for the will: connect time)."},
    },
    "required": ["v", "mission", "state", "reason", "role", "client_id", "stamp_unix_s"],
    "additionalProperties": False,
}

COMMAND_KINDS = ("start", "hold", "resume", "land", "rtl", "abort")
"""Operator commands, in the order the docs list them (``start`` is for onboard agents, ``swarmctl agent``)."""

COMMAND_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "operator command",
    "description": "Published by an operator to .../cmd; it applies to the whole swarm. hmac = hex HMAC-SHA256(secret, canonical JSON of every "
    "other field: keys sorted, separators ',' and ':', ASCII only).",
    "type": "object",
    "properties": {
        "v": {"const": SCHEMA_VERSION},
        "kind": {"enum": list(COMMAND_KINDS)},
        "mission": {"type": "string", "minLength": 1},
        "operator": {"type": "string", "pattern": "^[A-Za-z0-9_.-]{1,64}$"},
        "issued_ms": {"type": "integer", "minimum": 0, "description": "When it was signed, Unix milliseconds."},
        "nonce": {"type": "string", "pattern": "^[0-9a-f]{16,64}$", "description": "Random, never reused."},
        "start_ms": {"type": "integer", "minimum": 0, "description": "start only (and required there): when the "
                     "agents begin the formation, Unix milliseconds, at most an hour after issued_ms."},
        "hmac": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
    },
    "required": ["v", "kind", "mission", "operator", "issued_ms", "nonce", "hmac"],
    "additionalProperties": False,
}

ACK_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "command acknowledgement",
    "description": "Published by the vehicle side to .../ack for every command it received. accepted=true means "
    "the command was authentic and fresh and was handed to the flight runtime's safety monitor.",
    "type": "object",
    "properties": {
        "v": {"const": SCHEMA_VERSION},
        "mission": {"type": "string"},
        "nonce": {"type": ["string", "null"], "description": "The command's nonce, when it could be read."},
        "kind": {"type": ["string", "null"]},
        "accepted": {"type": "boolean"},
        "reason": {"type": "string", "description": "'accepted', or why it was rejected."},
        "stamp_unix_s": {"type": "number"},
    },
    "required": ["v", "mission", "nonce", "kind", "accepted", "reason", "stamp_unix_s"],
    "additionalProperties": False,
}

# (message type, topic below <prefix>/swarm/<mission>/, retained, QoS, schema, who publishes)
TOPICS: tuple[tuple[str, str, bool, int, dict[str, Any], str], ...] = (
    ("drone state", "drone/<drone_id>/state", False, 0, DRONE_STATE_SCHEMA, "vehicle side"),
    ("swarm status", "swarm", False, 0, SWARM_STATUS_SCHEMA, "vehicle side"),
    ("training progress", "training", False, 0, TRAINING_SCHEMA, "trainer"),
    ("publisher status", "status", True, 1, STATUS_SCHEMA, "every publisher (and its last will)"),
    ("operator command", "cmd", False, 1, COMMAND_SCHEMA, "operator"),
    ("command acknowledgement", "ack", False, 1, ACK_SCHEMA, "vehicle side"),
)

SCHEMAS: dict[str, dict[str, Any]] = {name: schema for name, _, _, _, schema, _ in TOPICS}
"""Message type -> JSON schema."""

BEGIN_MARK = "<!-- generated: schemas (python -m swarmctl.telemetry.schemas docs/mqtt.md) -->"
END_MARK = "<!-- /generated: schemas -->"


def schemas_markdown() -> str:
    """The topic table and every schema as Markdown: the generated section of ``docs/mqtt.md``."""
    lines = [
        "| message | topic below `<prefix>/swarm/<mission>/` | retained | QoS | published by |",
        "|---|---|---|---|---|",
    ]
    for name, topic, retained, qos, _, who in TOPICS:
        lines.append(f"| {name} | `{topic}` | {'yes' if retained else 'no'} | {qos} | {who} |")
    for name, topic, _, _, schema, _ in TOPICS:
        lines += ["", f"### {name} (`{topic}`)", "", "```json", json.dumps(schema, indent=2), "```"]
    return "\n".join(lines) + "\n"


def rewrite_doc(text: str) -> str:
    """Replace the generated section between the markers of a Markdown text with ``schemas_markdown()``."""
    pattern = re.compile(re.escape(BEGIN_MARK) + r".*?" + re.escape(END_MARK), re.DOTALL)
    if not pattern.search(text):
        raise ValueError("the markers of the generated schema section are missing")
    return pattern.sub(lambda _: BEGIN_MARK + "\n" + schemas_markdown() + END_MARK, text)


if __name__ == "__main__":  # pragma: no cover - a maintenance script
    from pathlib import Path

    doc = Path(sys.argv[1])
    doc.write_text(rewrite_doc(doc.read_text()))
