"""MCAP run log written off the control thread (by a writer process), and a reader that tolerates
truncated files.

    log = open_run_logger("out/run.mcap")
    log.log("/timing", time.monotonic_ns(), {"cycle": 1, "period_error_us": 3.0, "compute_us": 20.0,
                                               "overrun": False})
    log.close()
    for topic, t_ns, msg in read_log("out/run.mcap"): ...

The names below are imported on first use, so the writer process (`device.logging.writer_process`)
starts without numpy or the rest of the device.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "LogReader": "reader", "read_log": "reader",
    "STANDARD_TOPICS": "schemas", "generic_schema": "schemas",
    "LogError": "writer", "LogStats": "writer", "McapLogger": "writer", "UnknownTopic": "writer",
    "open_run_logger": "writer",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'device.logging' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"device.logging.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
