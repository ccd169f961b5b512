"""Compact per-period log records and their expansion into the standard topics (INTERFACES.md §5).

The control loop does not build ~10-40 JSON-ready dicts per period any more: it appends one small tuple
per event to a list (`Event`) and hands the whole list to the logger once per period
(`McapLogger.log_cycle`). The writer process expands it with `expand_cycle` into exactly the messages the
loop used to log one by one, on the same topics with the same fields and schemas, so the MCAP file (and
every reader: `mcap`, Foxglove, `device.logging.reader`, calibration) is unchanged. A logger without
`log_cycle` gets the same expansion through its `log()` at the end of the period.

Event tuples (topic first; `t` = the record's time, PC monotonic ns):

* ``("/can/rx", id, data, error)``: a received frame (``data`` bytes-like; ``error`` None when it
  decoded and passed E2E, else why not; id -1 = bus error without a frame)
* ``("/can/tx", id, data, error)``: a sent frame (``error`` None, or the send failure)
* ``("/sensors", t_ns, sample_id, si)``: an assembled sample, ``si`` = SI values by name (own time)
* ``("/observation", sample_id, values, policy_input)``: observation (contract units) and what the
  policy was fed (after delay compensation)
* ``("/action", sample_id, raw, command, valve, state_name, policy_evaluated)``
* ``("/timing", cycle, period_error_us, compute_us, overrun)``
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

__all__ = ["CYCLE_TOPICS", "expand_cycle", "expand_event", "set_observation_names"]

# shared by every /observation message (never mutated); `device.observation.OBSERVATION_NAMES`, imported
# on first use (it pulls in numpy, which the log writer process does not need: its parent sends them)
_NAMES: list[str] | None = None


def set_observation_names(names: Sequence[str]) -> None:
    """The names every /observation message carries (default: `device.observation.OBSERVATION_NAMES`)."""
    global _NAMES
    _NAMES = [str(n) for n in names]


def _names() -> list[str]:
    if _NAMES is None:
        from device.observation import OBSERVATION_NAMES

        set_observation_names(OBSERVATION_NAMES)
    return _NAMES  # type: ignore[return-value]
CYCLE_TOPICS = frozenset({"/can/rx", "/can/tx", "/sensors", "/observation", "/action", "/timing"})


def expand_event(t_ns: int, ev: Sequence[Any]) -> tuple[str, int, dict]:
    """One event tuple of a record taken at `t_ns` -> ``(topic, t_mono_ns, message dict)``."""
    topic = ev[0]
    if topic == "/can/rx":
        err = ev[3]
        return topic, t_ns, {"t_mono": t_ns, "id": ev[1], "data": ev[2].hex(), "ok": err is None, "error": err}
    if topic == "/can/tx":
        msg = {"t_mono": t_ns, "id": ev[1], "data": ev[2].hex()}
        if ev[3] is not None:
            msg["error"] = ev[3]
        return topic, t_ns, msg
    if topic == "/sensors":
        t = ev[1]
        msg = {"t_mono": t, "sample_id": ev[2]}
        msg.update(ev[3])
        return topic, t, msg
    if topic == "/observation":
        return topic, t_ns, {"t_mono": t_ns, "sample_id": ev[1], "values": list(ev[2]), "names": _NAMES or _names(),
                             "policy_input": list(ev[3])}
    if topic == "/action":
        return topic, t_ns, {"t_mono": t_ns, "sample_id": ev[1], "raw": ev[2], "command": ev[3], "valve": ev[4],
                             "state": ev[5], "policy_evaluated": ev[6]}
    if topic == "/timing":
        return topic, t_ns, {"t_mono": t_ns, "cycle": ev[1], "period_error_us": ev[2], "compute_us": ev[3],
                             "overrun": ev[4]}
    raise ValueError(f"unknown cycle event topic {topic!r}; the events are listed in device.logging.cycle")


def expand_cycle(t_ns: int, events: Sequence[Sequence[Any]]) -> Iterator[tuple[str, int, dict]]:
    """All messages of one record, in the order the loop produced them."""
    for ev in events:
        yield expand_event(t_ns, ev)
