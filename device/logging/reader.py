"""Read a device MCAP log back, also one cut short by a crash or SIGKILL.

`read_log(path)` iterates ``(topic, t_ns, message_dict)`` in file order. It reads records with
mcap's `StreamReader`, and yields the messages of a chunk only once the whole chunk has been read
and its CRC checked, so a truncated file yields every complete chunk and then stops. Afterwards
the iterator's attributes say what happened (`complete`, `truncated`, `error`, counts).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Optional

from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

#: Larger records are treated as corruption (the device writes 64 KiB chunks).
RECORD_SIZE_LIMIT = 256 * 2**20


class LogReader:
    """Iterator over a log's messages; inspect its attributes after (or during) iteration.

    complete: the footer was reached (file closed properly). truncated: reading stopped early at a
    partial or corrupt record; `error` says why. messages / per_topic / chunks: what was yielded.
    metadata: the file's metadata records by name (``afo_run``, ``afo_log_stats``). bad_messages:
    messages whose JSON could not be parsed (skipped).
    """

    def __init__(self, path: str | Path, topics: Optional[set[str]] = None) -> None:
        self.path = Path(path)
        self.topics = topics
        self.complete = False
        self.truncated = False
        self.error: Optional[str] = None
        self.messages = 0
        self.chunks = 0
        self.bad_messages = 0
        self.per_topic: dict[str, int] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.schemas: dict[str, dict[str, Any]] = {}
        self._iter = self._read()

    def __iter__(self) -> LogReader:
        return self

    def __next__(self) -> tuple[str, int, dict[str, Any]]:
        return next(self._iter)

    def read_all(self) -> list[tuple[str, int, dict[str, Any]]]:
        """The remaining messages as a list (the attributes are final afterwards)."""
        return list(self._iter)

    def report(self) -> str:
        """One line: what was read and whether the file was complete."""
        state = "complete" if self.complete else f"TRUNCATED ({self.error})" if self.truncated else "not read"
        return f"{self.path}: {self.messages} messages in {self.chunks} chunks, {state}"

    def _read(self) -> Iterator[tuple[str, int, dict[str, Any]]]:
        try:
            f = open(self.path, "rb")
        except OSError as e:
            raise FileNotFoundError(f"cannot open log {self.path}: {e.strerror}") from None
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        with f:
            records = StreamReader(f, emit_chunks=True, validate_crcs=True,
                                   record_size_limit=RECORD_SIZE_LIMIT).records
            while True:
                try:
                    rec = next(records)
                    inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec]
                except StopIteration:
                    break
                except Exception as e:  # noqa: BLE001 - any damage ends the readable part
                    self.truncated = True
                    self.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                    return
                if isinstance(rec, Chunk):
                    self.chunks += 1
                for r in inner:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                        sch = schemas.get(r.schema_id)
                        if sch is not None and sch.encoding == "jsonschema":
                            try:
                                self.schemas[r.topic] = json.loads(sch.data)
                            except ValueError:
                                pass
                    elif isinstance(r, Message):
                        ch = channels.get(r.channel_id)
                        if ch is None:
                            self.bad_messages += 1
                            continue
                        if self.topics is not None and ch.topic not in self.topics:
                            continue
                        try:
                            msg = json.loads(r.data)
                        except ValueError:
                            self.bad_messages += 1
                            continue
                        self.messages += 1
                        self.per_topic[ch.topic] = self.per_topic.get(ch.topic, 0) + 1
                        yield ch.topic, r.log_time, msg
                    elif isinstance(r, Metadata):
                        self.metadata[r.name] = dict(r.metadata)
                    elif isinstance(r, Footer):
                        self.complete = True


def read_log(path: str | Path, topics: Optional[set[str] | list[str]] = None) -> LogReader:
    """Iterate ``(topic, t_ns, dict)`` of a device log (optionally only some topics); tolerates truncation."""
    return LogReader(path, set(topics) if topics is not None else None)
