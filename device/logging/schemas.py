"""JSON schemas (jsonschema, draft 2020-12) of the standard log topics, INTERFACES.md section 5.

``t_mono`` everywhere is the PC's ``time.monotonic_ns()`` (integer ns); the MCAP log and publish
times of a message are the same value. Extra fields are allowed on every topic.
"""

from __future__ import annotations

import json
from typing import Any

_T = {"type": "integer", "description": "PC monotonic clock, ns"}
_NUM = {"type": ["number", "null"]}


def _obj(title: str, description: str, props: dict[str, Any], required: list[str]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"t_mono": _T, **props},
        "required": ["t_mono", *required],
        "additionalProperties": True,
    }


STANDARD_TOPICS: dict[str, dict[str, Any]] = {
    "/can/rx": _obj(
        "afo.CanRx", "Every CAN frame received, good or bad",
        {
            "id": {"type": "integer", "description": "arbitration id (-1: bus error, no frame)"},
            "data": {"type": "string", "description": "payload bytes, hex"},
            "ok": {"type": "boolean", "description": "decoded and passed the E2E checks"},
            "error": {"type": ["string", "null"], "description": "why not ok"},
        },
        ["id", "data", "ok"],
    ),
    "/can/tx": _obj(
        "afo.CanTx", "Every CAN frame sent",
        {
            "id": {"type": "integer", "description": "arbitration id"},
            "data": {"type": "string", "description": "payload bytes, hex"},
            "error": {"type": ["string", "null"], "description": "send failure, if any"},
        },
        ["id", "data"],
    ),
    "/sensors": {
        **_obj(
            "afo.Sensors", "One assembled sensor sample, physical SI values by name (rad, N, N*m)",
            {"sample_id": {"type": "integer", "description": "12-bit sample id"}},
            ["sample_id"],
        ),
        "additionalProperties": _NUM,
    },
    "/observation": _obj(
        "afo.Observation", "The policy observation of one cycle (contract units: rad, rad/s, BW)",
        {
            "sample_id": {"type": "integer"},
            "values": {"type": "array", "items": _NUM},
            "names": {"type": "array", "items": {"type": "string"}},
        },
        ["sample_id", "values", "names"],
    ),
    "/action": _obj(
        "afo.Action", "Policy output and the command sent after safety (0..1 activation)",
        {"sample_id": {"type": "integer"}, "raw": _NUM, "command": _NUM,
         "policy_evaluated": {"type": "boolean",
                              "description": "the policy ran this period (else raw is the held action)"}},
        ["sample_id", "raw", "command"],
    ),
    "/safety/state": _obj(
        "afo.SafetyState", "A lifecycle transition",
        {"state": {"type": "string"}, "reason": {"type": "string"}},
        ["state", "reason"],
    ),
    "/timing": _obj(
        "afo.Timing", "Per-cycle timing",
        {
            "cycle": {"type": "integer"},
            "period_error_us": _NUM,
            "compute_us": _NUM,
            "overrun": {"type": "boolean"},
        },
        ["cycle", "period_error_us", "compute_us", "overrun"],
    ),
    "/run/summary": _obj(
        "afo.RunSummary", "At close: frames received/logged/sent, timing statistics",
        {
            "frames_received": {"type": "integer"},
            "frames_logged": {"type": "integer"},
            "frames_sent": {"type": "integer"},
            "timing": {"type": ["object", "null"]},
            "backends": {"type": "object", "description": "code paths that ran: rx / step (c or python), note"},
        },
        [],
    ),
}


def generic_schema(topic: str) -> dict[str, Any]:
    """A permissive object schema for a caller's topic that brings no schema of its own."""
    return _obj(f"afo{topic.replace('/', '.')}", f"messages of {topic}", {}, [])


def check_schema(topic: str, schema: Any) -> dict[str, Any]:
    """Validate a schema given for `topic` (an object schema as a dict); returns it."""
    if not isinstance(topic, str) or not topic.startswith("/"):
        raise ValueError(f"topic must be a string starting with '/', got {topic!r}")
    if not isinstance(schema, dict) or schema.get("type") != "object":
        raise ValueError(f"schema of {topic} must be a JSON schema dict with \"type\": \"object\"")
    try:
        json.dumps(schema)
    except (TypeError, ValueError) as e:
        raise ValueError(f"schema of {topic} is not JSON-serialisable ({e}); use dicts, lists, strings, numbers") from None
    return schema
