"""JSON encoding of log messages (in the writer process, and in `McapLogger.log()` for single messages).

Non-finite floats are not JSON: they are written as null and counted by the caller. numpy scalars
and arrays are written as numbers and lists, bytes as hex strings, dataclass-like objects as dicts.
"""

from __future__ import annotations

import json
import math
from typing import Any

_encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=lambda o: _default(o))


def _default(o: Any) -> Any:
    if isinstance(o, (bytes, bytearray, memoryview)):
        return bytes(o).hex()
    tolist = getattr(o, "tolist", None)  # numpy scalar or array
    if callable(tolist):
        return tolist()
    as_dict = getattr(o, "as_dict", None)
    if callable(as_dict):
        return as_dict()
    if hasattr(o, "__dataclass_fields__"):
        return {k: getattr(o, k) for k in o.__dataclass_fields__}
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    name = getattr(o, "name", None)  # enums
    if isinstance(name, str):
        return name
    raise TypeError(f"cannot log a {type(o).__name__} as JSON; convert it to numbers/strings/lists first")


def _sanitize(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _sanitize(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_sanitize(v) for v in o]
    tolist = getattr(o, "tolist", None)
    if callable(tolist):
        return _sanitize(tolist())
    return o


def encode_message(message: dict[str, Any]) -> tuple[bytes, bool]:
    """UTF-8 JSON bytes of `message`; the flag is True when non-finite numbers were replaced by null."""
    try:
        return _encoder.encode(message).encode(), False
    except ValueError:  # NaN / inf somewhere
        return _encoder.encode(_sanitize(message)).encode(), True
