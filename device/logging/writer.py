"""MCAP logger that keeps all file work off the control thread.

The control loop calls `McapLogger.log(topic, t_mono_ns, message)`: a dict look-up and a deque
append (no lock, no I/O, never blocks). When the bounded queue is full the message is dropped and
counted. A writer thread drains the queue, encodes JSON, and writes MCAP with small chunks through an
unbuffered file descriptor, so every finished chunk is in the OS page cache at once: a SIGKILL loses
at most the chunk being filled. Chunks are also closed after `max_chunk_age_s` so a quiet log is
durable too. The writer gives the GIL back (``time.sleep(0)``) after at most `yield_after_us` of work,
so the control thread waits at most about that long for the GIL when it wakes. (Without that, a busy
thread keeps the GIL up to ``sys.getswitchinterval()``, 5 ms by default; a real-time loop should also
lower that interval.)
"""

from __future__ import annotations

import atexit
import errno
import json
import os
import socket
import threading
import time
import weakref
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from mcap.writer import CompressionType, Writer

from device.logging.cycle import expand_event
from device.logging.encode import encode_message
from device.logging.schemas import STANDARD_TOPICS, check_schema, generic_schema

_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
PROFILE = "afo-device"
_OPEN: weakref.WeakSet[McapLogger] = weakref.WeakSet()
#: Topics still accepted once the disk is full and the writer lives on its reserve (see `reserve_bytes`).
ESSENTIAL_TOPICS = frozenset({"/safety/state", "/run/summary"})
_MESSAGE_RECORD_OVERHEAD = 31  # MCAP Message record: opcode, length, channel, sequence, two times
_TYPICAL_MESSAGE_BYTES = 400
FLUSH_OVERDUE_NS = 20_000_000  # a chunk-closing write deferred this long starts in any open window  # upper end of one standard-topic message record (JSON), bytes


@atexit.register
def _close_open_loggers() -> None:
    """At interpreter exit, finish every log that was not closed (queued messages, footer)."""
    for lg in list(_OPEN):
        lg.close(timeout=5.0)


class LogError(RuntimeError):
    """The log file cannot be created or written; the message says what to change."""


class UnknownTopic(ValueError):
    """`log()` on a topic that was never registered."""


@dataclass
class LogStats:
    """Per-topic message counts and writer totals.

    accepted: queued by `log()`; dropped: refused because the queue was full or the log closed;
    written: handed to the MCAP writer; errors: could not be encoded (first reason in `first_error`);
    sanitized: had NaN/inf written as null; durable: messages inside chunks already written to the OS.
    """

    accepted: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    written: dict[str, int] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    sanitized: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    durable: int = 0
    bytes_written: int = 0
    first_error: Optional[str] = None
    writer_failed: Optional[str] = None

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}

    def format(self) -> str:
        dropped = sum(self.dropped.values())
        lines = [f"log: {sum(self.written.values())} messages written, {dropped} dropped, "
                 f"{sum(self.errors.values())} unencodable, {self.chunks} chunks, {self.bytes_written} bytes"]
        for t in sorted(self.accepted):
            lines.append(f"  {t:16s} accepted {self.accepted[t]:8d}  written {self.written.get(t, 0):8d}  "
                         f"dropped {self.dropped.get(t, 0):6d}")
        return "\n".join(lines)


def _remove_stale_reserves(directory: Path) -> None:
    """Delete disk reserves left by killed processes (``.<log>.reserve-<pid>`` whose pid is gone)."""
    try:
        stale = list(directory.glob(".*.reserve-*"))
    except OSError:
        return
    for p in stale:
        try:
            pid = int(p.name.rsplit("-", 1)[1])
            os.kill(pid, 0)
        except ValueError:
            continue
        except ProcessLookupError:
            try:
                p.unlink()
            except OSError:
                pass
        except OSError:   # alive (EPERM: someone else's process)
            continue


class _FdStream:
    """Write-through file: every write goes to the OS immediately (mcap needs write/tell/flush).

    With `reserve_bytes` > 0 a hidden sibling ``.<log>.reserve-<pid>`` of that size holds disk space
    (deleted at close; one left by a killed process is removed by the next logger in that directory): the first
    ENOSPC deletes it and the write is retried, so the record in flight is not torn and the log can
    still take the reason of the fault and its footer (`disk_full` says this happened).
    """

    def __init__(self, path: Path, fsync: bool, reserve_bytes: int = 0) -> None:
        try:
            self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as e:
            raise LogError(f"cannot create log file {path}: {e.strerror}; choose a writable log directory") from None
        self.pos = 0
        self.fsync = fsync
        self.disk_full: Optional[str] = None
        self.reserve: Optional[Path] = None
        if reserve_bytes > 0:
            _remove_stale_reserves(path.parent)
            rp = path.with_name(f".{path.name}.reserve-{os.getpid()}")
            try:
                rfd = os.open(rp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                try:
                    os.posix_fallocate(rfd, 0, reserve_bytes)
                finally:
                    os.close(rfd)
                self.reserve = rp
            except OSError:   # no space even for the reserve, or no fallocate: run without one
                try:
                    rp.unlink()
                except OSError:
                    pass

    def _release_reserve(self, exc: OSError) -> bool:
        self.disk_full = self.disk_full or f"{type(exc).__name__}: {exc}"
        if self.reserve is None:
            return False
        try:
            self.reserve.unlink()
        except OSError:
            pass
        self.reserve = None
        return True

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except OSError as e:
                if e.errno in (errno.ENOSPC, errno.EDQUOT) and self._release_reserve(e):
                    continue
                raise
            view = view[n:]
        self.pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        if self.fsync:
            os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        if self.reserve is not None:
            try:
                self.reserve.unlink()
            except OSError:
                pass
            self.reserve = None


class McapLogger:
    """Non-blocking MCAP logger (JSON messages, jsonschema schemas). Open = started; call `close()`.

    path: output ``.mcap`` file (created/truncated). topics: extra ``{topic: schema}`` besides the
    standard ones. queue_size: messages buffered before drops. chunk_size: bytes per MCAP chunk
    (what a SIGKILL can lose). max_chunk_age_s: close a chunk at the latest this long after its first
    message. compression: ``none`` | ``lz4`` | ``zstd``. fsync: also fsync each chunk (power loss).
    metadata: strings stored in the file's ``afo_run`` metadata record. poll_s: writer's idle wait.
    yield_after_us: longest stretch of writer work between GIL hand-backs. reserve_bytes: disk space held
    in a hidden sibling file for a full disk: once used, only `ESSENTIAL_TOPICS` are accepted (the rest are
    counted as dropped) and `failure` reports it, so the loop goes safe and the log still shows why.
    writer_nice: nice increment
    of the writer thread only (Linux). Default 0: a de-prioritised writer can be preempted while it
    holds the GIL, which then delays the control thread (priority inversion). flush_window_us: inside a
    write window (`write_window`), the write that closes a chunk (0.2-2 ms of Python) starts only with at
    least this much window left.
    `log_cycle` takes one control period's compact record (`device.logging.cycle`); `queue_size` counts
    queue entries (a message or a whole record).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        topics: Optional[Mapping[str, dict]] = None,
        queue_size: int = 65536,
        chunk_size: int = 64 * 1024,
        max_chunk_age_s: float = 1.0,
        compression: str = "none",
        fsync: bool = False,
        metadata: Optional[Mapping[str, str]] = None,
        poll_s: float = 0.002,
        yield_after_us: float = 100.0,
        writer_nice: int = 0,
        reserve_bytes: int = 0,
        flush_window_us: float = 500.0,
    ) -> None:
        if compression not in _COMPRESSION:
            raise LogError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if queue_size < 1 or chunk_size < 1024 or not max_chunk_age_s > 0:
            raise LogError("queue_size must be >= 1, chunk_size >= 1024 bytes, max_chunk_age_s > 0")
        self.path = Path(path)
        self._schemas: dict[str, dict] = dict(STANDARD_TOPICS)
        for t, s in (topics or {}).items():
            self._schemas[t] = check_schema(t, s)
        self._cap = queue_size
        self._queue: deque = deque()
        self._stats = LogStats()
        self._accepted = self._stats.accepted
        self._dropped = self._stats.dropped
        for t in self._schemas:
            self._accepted[t] = 0
            self._dropped[t] = 0
        self._closed = False
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._flush_request = threading.Event()
        # write window (see `write_window`): None = write whenever there is work
        self._window_end: Optional[int] = None
        self._window_open = threading.Event()
        self._chunk_age = max_chunk_age_s
        self._poll = poll_s
        self._yield_ns = int(yield_after_us * 1000)
        self._nice = writer_nice
        self.nice_note: Optional[str] = None
        self.writer_tid: Optional[int] = None
        self._stream = _FdStream(self.path, fsync, reserve_bytes)
        try:
            self._writer = Writer(self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression])
            self._writer.start(profile=PROFILE, library="afo-controller device.logging")
            meta = {
                "wall_time_ns_at_open": str(time.time_ns()),
                "monotonic_ns_at_open": str(time.monotonic_ns()),
                "host": socket.gethostname(),
                "pid": str(os.getpid()),
            }
            meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
            self._writer.add_metadata("afo_run", meta)
        except Exception as e:
            self._stream.close()
            raise LogError(f"cannot start the MCAP log {self.path}: {e}") from e
        self._channels: dict[str, int] = {}
        self._chunk_size = chunk_size
        self._chunk_bytes = 0  # message bytes in the open chunk (predicts the write that closes it)
        self._flush_budget_ns = int(flush_window_us * 1000)
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        _OPEN.add(self)

    # ------------------------------------------------------------------ control-thread API
    def log(self, topic: str, t_mono_ns: int, message: dict) -> bool:
        """Queue one message (never blocks). False = dropped (queue full or closed), counted.

        Meant for one producer thread (the control loop); counts from concurrent producers may be off.

        The dict is handed over: do not change it afterwards. A message without ``t_mono`` gets
        ``t_mono = t_mono_ns``. An unregistered topic raises `UnknownTopic`.
        """
        acc = self._accepted
        if topic not in acc:
            raise UnknownTopic(f"log topic {topic!r} is not registered; call register_topic({topic!r}, schema) "
                               f"first (registered: {sorted(acc)})")
        if self._closed or len(self._queue) >= self._cap or (
            self._stream.disk_full is not None and topic not in ESSENTIAL_TOPICS
        ):
            self._dropped[topic] += 1
            return False
        self._queue.append((topic, t_mono_ns, message))
        acc[topic] += 1
        return True

    def log_cycle(self, t_mono_ns: int, events: list) -> bool:
        """Queue one control period's compact record (never blocks): the event tuples of
        `device.logging.cycle`, expanded by the writer thread into the standard messages (one queue
        entry for all of them). False = dropped (queue full, closed, or disk full), counted per topic.

        The list is handed over: do not change it afterwards. Per-topic `counts()` are updated here, so
        they are exact while the record is still queued.
        """
        acc = self._accepted
        if self._closed or len(self._queue) >= self._cap or self._stream.disk_full is not None:
            dropped = self._dropped
            for ev in events:
                dropped[ev[0]] += 1
            return False
        self._queue.append((None, t_mono_ns, events))
        for ev in events:
            acc[ev[0]] += 1
        return True

    def register_topic(self, topic: str, schema: Optional[dict] = None) -> None:
        """Add a topic (with its JSON schema, or a permissive one). Idempotent for the same schema."""
        schema = check_schema(topic, schema if schema is not None else generic_schema(topic))
        old = self._schemas.get(topic)
        if old is not None and old != schema:
            raise ValueError(f"topic {topic} is already registered with a different schema")
        self._schemas[topic] = schema
        self._accepted.setdefault(topic, 0)
        self._dropped.setdefault(topic, 0)

    def counts(self) -> dict[str, int]:
        """Messages logged (accepted into the log) per topic; dropped ones are not counted here."""
        return dict(self._accepted)

    def stats(self) -> LogStats:
        """A snapshot of all counters."""
        s = self._stats
        return LogStats(**{k: (dict(v) if isinstance(v, dict) else v) for k, v in s.__dict__.items()})

    @property
    def failure(self) -> Optional[str]:
        """Why the writer stopped writing the file (e.g. ``OSError: [Errno 28] No space left on
        device``), or None while it works. Cheap: the control loop reads it every period."""
        return self._stats.writer_failed or (
            None if self._stream.disk_full is None else f"disk full ({self._stream.disk_full}); writing on the reserve"
        )

    @property
    def topics(self) -> dict[str, dict]:
        return dict(self._schemas)

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until everything queued so far is written and its chunk closed. False on timeout."""
        if self._closed or not self._thread.is_alive():
            return self._closed
        self._idle.clear()
        self._flush_request.set()
        return self._idle.wait(timeout)

    def write_window(self, until_ns: Optional[int]) -> None:
        """Let the writer thread work only until `until_ns` (`time.monotonic_ns` clock), then wait for
        the next window; None lifts the restriction. The paced control loop opens a window each time
        it goes to sleep and closes it before its next wake-up, so the writer's Python work (JSON, MCAP
        records) never competes with `step()` for the GIL. A writer kept out for 50 ms writes anyway
        (the log must not fall behind when the loop stalls)."""
        self._window_end = until_ns
        self._window_open.set()

    def close(self, timeout: float = 10.0) -> LogStats:
        """Stop accepting, write what is queued, finish the MCAP file (summary, footer). Idempotent."""
        if not self._closed:
            self.write_window(None)
            self._closed = True
            self._stop.set()
            self._thread.join(timeout)
            if self._thread.is_alive():
                self._stats.writer_failed = self._stats.writer_failed or f"writer did not finish within {timeout} s"
        return self.stats()

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread
    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            schema = self._schemas[topic]
            sid = self._writer.register_schema(
                name=str(schema.get("title", topic)), encoding="jsonschema", data=json.dumps(schema).encode()
            )
            ch = self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        return ch

    def _write_one(self, topic: str, t_ns: int, message: Any) -> None:
        st = self._stats
        try:
            if not isinstance(message, dict):
                raise TypeError(f"message must be a dict, got {type(message).__name__}")
            if "t_mono" not in message:
                message = {"t_mono": t_ns, **message}
            data, sanitized = encode_message(message)
            t = int(t_ns)
            if t < 0:
                raise ValueError(f"t_mono_ns must be >= 0 (monotonic ns), got {t_ns!r}")
        except Exception as e:  # noqa: BLE001 - one bad message must not stop the log
            self._record_error(topic, e)
            return
        if sanitized:
            st.sanitized[topic] = st.sanitized.get(topic, 0) + 1
        before = self._stream.pos
        self._writer.add_message(self._channel(topic), log_time=t, data=data, publish_time=t)
        self._chunk_bytes += _MESSAGE_RECORD_OVERHEAD + len(data)
        st.written[topic] = st.written.get(topic, 0) + 1
        self._pending += 1
        if self._pending == 1:
            self._chunk_opened = time.monotonic()
        if self._stream.pos != before:  # the chunk (including this message) went to the file
            self._chunk_done()

    def _chunk_full_next(self) -> bool:
        """Whether the next message will probably close the chunk (the costly write)."""
        return self._chunk_bytes + _TYPICAL_MESSAGE_BYTES > self._chunk_size

    def _record_error(self, topic: str, e: BaseException) -> None:
        st = self._stats
        st.errors[topic] = st.errors.get(topic, 0) + 1
        if st.first_error is None:
            st.first_error = f"{topic}: {type(e).__name__}: {e}"

    def _chunk_done(self) -> None:
        self._chunk_bytes = 0
        st = self._stats
        st.chunks += 1
        st.durable += self._pending
        st.bytes_written = self._stream.pos
        self._pending = 0
        self._stream.flush()

    def _close_chunk(self) -> None:
        if self._pending:
            self._writer.flush()
            self._chunk_done()

    def _lower_priority(self) -> None:
        self.writer_tid = threading.get_native_id()
        if not self._nice or not hasattr(os, "setpriority"):
            return
        try:  # on Linux PRIO_PROCESS with a thread id changes that thread only
            tid = self.writer_tid
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + self._nice)
        except OSError as e:
            self.nice_note = f"writer thread priority unchanged: {e.strerror}"

    def _run(self) -> None:
        self._lower_priority()
        q = self._queue
        pop = q.popleft
        local: deque = deque()  # messages expanded from a cycle record, written one by one
        lpop = local.popleft
        clock = time.perf_counter_ns
        slice_ns = self._yield_ns
        flush_ns = self._flush_budget_ns
        self._pending = 0
        self._chunk_opened = 0.0
        deferred_since: Optional[int] = None  # since when a chunk-closing write waits for a long window
        try:
            mono = time.monotonic_ns
            window = self._window_open
            while True:
                t_yield = clock()
                forced_until = 0
                while q or local:
                    end = self._window_end
                    if end is not None and clock() >= forced_until:
                        now = mono()
                        # a write that closes the chunk takes ~0.2-2 ms: start it only with that much
                        # window left, so it never runs into the control thread's critical section;
                        # deferred for FLUSH_OVERDUE_NS, it takes whatever window there is
                        need = 0
                        if self._chunk_full_next():
                            if deferred_since is None:
                                deferred_since = now
                            if now - deferred_since < FLUSH_OVERDUE_NS:
                                need = flush_ns
                        if now >= end - need:
                            window.clear()
                            end = self._window_end
                            if end is not None and mono() >= end - need:
                                # outside the window: no GIL until it opens; kept out 50 ms: write a slice
                                if not window.wait(0.05):
                                    forced_until = clock() + slice_ns
                            t_yield = clock()
                            continue
                    item = lpop() if local else pop()
                    if item[0] is None:  # a cycle record: expand, then write its messages one by one
                        t_rec = item[1]
                        try:
                            local.extend(expand_event(t_rec, ev) for ev in item[2])
                        except Exception as e:  # noqa: BLE001 - one bad record must not stop the log
                            self._record_error("cycle record", e)
                        continue
                    self._write_one(*item)
                    if deferred_since is not None and not self._chunk_full_next():
                        deferred_since = None
                    if clock() - t_yield >= slice_ns:
                        time.sleep(0)  # give the GIL back to the control thread
                        t_yield = clock()
                end = self._window_end
                if end is not None and mono() >= end and not self._flush_request.is_set() and not self._stop.is_set():
                    window.clear()
                    if window.wait(0.05) or not self._pending:
                        continue             # (a chunk kept waiting 50 ms may close below)
                if self._pending and time.monotonic() - self._chunk_opened >= self._chunk_age:
                    self._close_chunk()
                if self._flush_request.is_set() and not q:
                    self._flush_request.clear()
                    self._close_chunk()
                    self._idle.set()
                if self._stop.is_set() and not q:
                    break
                self._stop.wait(self._poll)
            self._close_chunk()
            # values as JSON text (MCAP metadata is string -> string)
            self._writer.add_metadata("afo_log_stats", {k: json.dumps(v) for k, v in self._stats.as_dict().items()})
            self._writer.finish()
            self._stats.bytes_written = self._stream.pos
        except Exception as e:  # noqa: BLE001 - disk full etc.: report, keep what is written
            self._stats.writer_failed = f"{type(e).__name__}: {e}"
            self._closed = True
        finally:
            self._stream.close()
            self._idle.set()


def open_run_logger(path: str | Path, **options: Any) -> McapLogger:
    """The device's run log: standard topics, 64 KiB chunks, 1 MiB disk reserve (see `McapLogger`)."""
    options.setdefault("reserve_bytes", 1 << 20)
    return McapLogger(path, **options)
