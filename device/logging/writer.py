"""MCAP logger whose file work runs in its own process, off the control thread and out of its GIL.

The control loop calls `McapLogger.log_cycle(t_mono_ns, events)` once per period (or
`log(topic, t_mono_ns, message)` for single messages): the record is encoded with `marshal` (events)
or JSON (single messages) and written to a pipe in one non-blocking system call, a few µs. A writer
process (`device.logging.writer_process`, started by the logger) reads the pipe, expands, encodes and
writes MCAP with small chunks through an unbuffered descriptor.

Durability: what the loop handed over is in the kernel's pipe buffer at once, so a SIGKILLed (or crashed)
controller loses nothing it handed over: the writer reads to EOF, writes it all and finishes the file
(summary, footer), and records in the file's ``afo_log_stats`` how much the controller had handed over
(``handed_over_records``, ``handed_over_can_rx``, from a page both processes share) and that the producer
vanished (``producer_closed: false``). Only killing the writer too leaves a torn file, readable to its
last complete chunk; chunks are also closed after `max_chunk_age_s`, so a quiet log is durable too.

Back-pressure: at most `queue_size` records in flight (handed over, not yet read by the writer); more
are refused and counted as dropped, never blocking. A full pipe (1 MiB) spills into a bounded buffer in
this process that the next calls push on (`spill_bytes`). A full disk, a failed writer or a writer that
died is reported by `failure` (a plain attribute, read by the loop every period: a status thread fills
it from the writer's reports), so the loop latches the safe state.
"""

from __future__ import annotations

import atexit
import fcntl
import json
import marshal
import mmap
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from device.logging import writer_process as wp
from device.logging.encode import encode_message
from device.logging.schemas import STANDARD_TOPICS, check_schema, generic_schema

_COMPRESSIONS = ("none", "lz4", "zstd")
PROFILE = "afo-device"
_OPEN: weakref.WeakSet[McapLogger] = weakref.WeakSet()
#: Topics still accepted once the disk is full and the writer lives on its reserve (see `reserve_bytes`).
ESSENTIAL_TOPICS = frozenset({"/safety/state", "/run/summary"})
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
SPILL_PUSH_BYTES = 256 * 1024   # spilled bytes one call moves on at most (bounds its cost to ~0.1 ms)


@atexit.register
def _close_open_loggers() -> None:
    """At interpreter exit, finish every log that was not closed (queued messages, footer)."""
    for lg in list(_OPEN):
        lg.close(timeout=5.0)


def _after_fork_in_child() -> None:
    # a forked copy of this process must not hold the pipes' write ends open: the writer would never
    # see EOF while the copy lives
    for lg in list(_OPEN):
        lg._forget_after_fork()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


class LogError(RuntimeError):
    """The log file cannot be created or written; the message says what to change."""


class UnknownTopic(ValueError):
    """`log()` on a topic that was never registered."""


@dataclass
class LogStats:
    """Per-topic message counts and writer totals.

    accepted: handed over by `log()` / `log_cycle()`; dropped: refused (too many in flight, closed, disk
    full) or, after a full disk, not written by the writer; written: put into the MCAP file; errors: could
    not be encoded (first reason in `first_error`); sanitized: had NaN/inf written as null; durable:
    messages inside chunks already written to the OS; in_flight: records handed over and not yet read by
    the writer process; writer_pid: that process; pipe_full: writes that found the pipe full (their
    records waited in the spill queue); spill_max: most bytes that ever waited there.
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
    in_flight: int = 0
    writer_pid: Optional[int] = None
    pipe_full: int = 0
    spill_max: int = 0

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


def _add_counts(a: Mapping[str, int], b: Mapping[str, int]) -> dict[str, int]:
    out = dict(a)
    for k, v in b.items():
        out[k] = out.get(k, 0) + v
    return out


def _remove_stale_reserves(directory: Path) -> None:
    """Delete disk reserves left by killed writers (``.<log>.reserve-<pid>`` whose pid is gone)."""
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


def _make_reserve(path: Path, pid: int, size: int) -> Optional[Path]:
    """A hidden sibling of `size` bytes named after the writer process (None: no space / no fallocate)."""
    _remove_stale_reserves(path.parent)
    rp = path.with_name(f".{path.name}.reserve-{pid}")
    try:
        rfd = os.open(rp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.posix_fallocate(rfd, 0, size)
        finally:
            os.close(rfd)
        return rp
    except OSError:
        try:
            rp.unlink()
        except OSError:
            pass
        return None


def _shared_page() -> int:
    """An fd of a zeroed page both processes map (memfd on Linux, else an unlinked temp file)."""
    size = wp.SHM_SLOTS * 8
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("afo-log-counters", 0)
    else:
        fd, name = tempfile.mkstemp(prefix="afo-log-counters-")
        os.unlink(name)
    os.ftruncate(fd, size)
    return fd


class DiskFullInjection:
    """Handle of `McapLogger.inject_disk_full()`: `remove()` ends it; `refused` / `written` are the
    writer's refused writes and bytes written since (as of its last report)."""

    def __init__(self, logger: McapLogger) -> None:
        self._logger = logger

    @property
    def refused(self) -> int:
        return int((self._logger._child.get("disk_simulation") or {}).get("refused", 0))

    @property
    def written(self) -> int:
        return int((self._logger._child.get("disk_simulation") or {}).get("written", 0))

    def remove(self) -> None:
        if not self._logger._closed:
            self._logger._control((wp.REC_DISK_OK,))

    def __enter__(self) -> DiskFullInjection:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.remove()


class McapLogger:
    """Non-blocking MCAP logger (JSON messages, jsonschema schemas) with its own writer process.

    Open = started; call `close()` (also done at interpreter exit). path: output ``.mcap`` file
    (created/truncated here: a bad path raises `LogError` at once). topics: extra ``{topic: schema}``
    besides the standard ones. queue_size: records in flight (handed over, not yet read by the writer)
    before drops. chunk_size: bytes per MCAP chunk (what killing the writer too can lose).
    max_chunk_age_s: close a chunk at the latest this long after its first message. compression:
    ``none`` | ``lz4`` | ``zstd``. fsync: also fsync each chunk (power loss). metadata: strings stored
    in the file's ``afo_run`` metadata record. writer_nice: nice increment of the writer process.
    reserve_bytes: disk space held in a hidden sibling file for a full disk: once used, only
    `ESSENTIAL_TOPICS` are accepted (the rest are counted as dropped) and `failure` reports it, so the
    loop goes safe and the log still shows why. pipe_bytes: kernel pipe buffer asked for (Linux caps it
    at /proc/sys/fs/pipe-max-size). spill_bytes: bytes kept here while the pipe is full. rt_writer:
    expose the writer's pid as `writer_tid`, so that a loop under SCHED_FIFO puts the writer one
    priority below itself; off by default: the writer needs no real-time priority (nothing handed over
    is lost while it lags), and a FIFO writer competes with the loop for the CPUs. start_timeout_s: the
    constructor returns once the writer runs (start-up takes a core for ~0.2-0.5 s, which must not
    overlap a control loop's first periods); `LogError` if it does not within this time.

    The writer runs in its own session: with Linux autogroup scheduling (the default on desktops and this
    VM) a process shares its session's CPU share, and a writer in the controller's session took CPU time
    from the control loop under load (overrun bursts before any fault was injected). It also keeps a
    terminal's Ctrl-C away from it (it ignores SIGINT / SIGTERM / SIGHUP anyway and ends at EOF).

    `log_cycle` takes one control period's compact record (`device.logging.cycle`); its events must hold
    Python values only (int, float, bool, str, None, bytes, and lists / tuples / dicts of them), as the
    loop builds them: they cross to the writer with `marshal` (never pickle).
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
        writer_nice: int = 0,
        reserve_bytes: int = 0,
        pipe_bytes: int = 1 << 20,
        spill_bytes: int = 16 << 20,
        rt_writer: bool = False,
        start_timeout_s: float = 60.0,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise LogError(f"compression must be one of {sorted(_COMPRESSIONS)}, got {compression!r}")
        if queue_size < 1 or chunk_size < 1024 or not max_chunk_age_s > 0:
            raise LogError("queue_size must be >= 1, chunk_size >= 1024 bytes, max_chunk_age_s > 0")
        self.path = Path(path)
        self._schemas: dict[str, dict] = dict(STANDARD_TOPICS)
        for t, s in (topics or {}).items():
            self._schemas[t] = check_schema(t, s)
        self._cap = queue_size
        self._accepted: dict[str, int] = {t: 0 for t in self._schemas}
        self._dropped: dict[str, int] = {t: 0 for t in self._schemas}
        self._errors: dict[str, int] = {}
        self._sanitized: dict[str, int] = {}
        self._first_error: Optional[str] = None
        self._closed = False
        self._refuse = False          # closed, failed or disk full: log_cycle refuses
        self._disk_full: Optional[str] = None
        self._writer_failed: Optional[str] = None
        self._failure: Optional[str] = None
        self._child: dict[str, Any] = {}   # the writer's last report
        self._final = False
        self._ready = False
        self._flushed = 0
        self._token = 0
        self._cond = threading.Condition()
        self._send_lock = threading.RLock()
        self._spill: deque = deque()    # records (or their rest) not yet in the pipe, oldest first
        self._spill_len = 0
        self._spill_cap = spill_bytes
        self.pipe_full = 0              # writes that found the pipe full (records spilled)
        self.spill_max = 0              # most bytes ever waiting in the spill queue
        self._paced = False             # between write_window(until) and write_window(None)
        self._stash: deque = deque()    # cycle records put aside during a paced step (append / popleft:
        #                                 safe against another thread flushing at the same time)
        self._n_records = 0
        self.nice_note: Optional[str] = None
        self.writer_tid: Optional[int] = None   # set (= writer_pid) only with rt_writer
        self.writer_pid: Optional[int] = None
        try:
            file_fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as e:
            raise LogError(f"cannot create log file {self.path}: {e.strerror}; "
                           f"choose a writable log directory") from None
        fds: list[int] = [file_fd]   # handed to the writer (closed here once it runs)
        mine: list[int] = []         # kept here (closed here only if the start fails)
        try:
            data_r, self._w = os.pipe()
            fds.append(data_r)
            mine.append(self._w)
            status_r, status_w = os.pipe()
            fds.append(status_w)
            mine.append(status_r)
            shm_fd = _shared_page()
            fds.append(shm_fd)
            try:
                fcntl.fcntl(self._w, _F_SETPIPE_SZ, pipe_bytes)
            except OSError:
                pass   # the default pipe size (64 KiB) then; the spill buffer covers bursts
            os.set_blocking(self._w, False)
            self._mm = mmap.mmap(shm_fd, wp.SHM_SLOTS * 8)
            self._shm = memoryview(self._mm).cast("q")
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(p for p in (_PACKAGE_ROOT, env.get("PYTHONPATH")) if p)
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "device.logging.writer_process", str(data_r), str(status_w),
                 str(file_fd), str(shm_fd)],
                pass_fds=(data_r, status_w, file_fd, shm_fd), stdin=subprocess.DEVNULL, env=env,
                cwd=_PACKAGE_ROOT, start_new_session=True)   # own session: see the class docstring
        except OSError as e:
            for fd in fds + mine:
                os.close(fd)
            raise LogError(f"cannot start the MCAP log writer for {self.path}: {e}") from e
        for fd in fds:   # the writer holds them now
            os.close(fd)
        self.writer_pid = self._proc.pid
        self.writer_tid = self._proc.pid if rt_writer else None
        reserve = _make_reserve(self.path, self._proc.pid, reserve_bytes) if reserve_bytes > 0 else None
        self.reserve_path: Optional[Path] = reserve
        if writer_nice and hasattr(os, "setpriority"):
            try:
                pid = self._proc.pid
                os.setpriority(os.PRIO_PROCESS, pid, os.getpriority(os.PRIO_PROCESS, pid) + writer_nice)
            except OSError as e:
                self.nice_note = f"writer process priority unchanged: {e.strerror}"
        meta = {
            "wall_time_ns_at_open": str(time.time_ns()),
            "monotonic_ns_at_open": str(time.monotonic_ns()),
            "host": socket.gethostname(),
            "pid": str(os.getpid()),
            "writer_pid": str(self._proc.pid),
        }
        meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        names = None
        cyc = sys.modules.get("device.logging.cycle")
        if cyc is not None and getattr(cyc, "_NAMES", None):
            names = list(cyc._NAMES)
        else:
            obs = sys.modules.get("device.observation")
            if obs is not None:
                names = list(obs.OBSERVATION_NAMES)
        cfg = {"schemas": self._schemas, "essential_topics": sorted(ESSENTIAL_TOPICS), "chunk_size": chunk_size,
               "compression": compression, "fsync": fsync, "max_chunk_age_s": max_chunk_age_s,
               "metadata": meta, "profile": PROFILE, "reserve": str(reserve) if reserve else None,
               "observation_names": names}
        self._status = os.fdopen(status_r, "rb", buffering=0)
        self._reader = threading.Thread(target=self._read_status, name="mcap-writer-status", daemon=True)
        self._reader.start()
        self._control((wp.REC_CONFIG, json.dumps(cfg)))
        _OPEN.add(self)
        # wait until the writer runs: its start-up (interpreter, mcap) takes a core for ~0.2-0.5 s, which
        # must not overlap the first periods of a control loop started right after opening the log
        with self._cond:
            self._cond.wait_for(lambda: self._ready or self._final, start_timeout_s)
        if not self._ready:
            self.close(timeout=1.0)
            raise LogError(f"the MCAP log writer for {self.path} did not start within {start_timeout_s} s "
                           f"({self._failure or 'no report'}); see its message on stderr")

    # ------------------------------------------------------------------ control-thread API
    def log(self, topic: str, t_mono_ns: int, message: dict) -> bool:
        """Hand one message over (never blocks; JSON-encoded here). False = dropped (too many in flight,
        closed, or disk full and not an essential topic), counted.

        Meant for one producer thread (the control loop); counts from concurrent producers may be off.
        A message without ``t_mono`` gets ``t_mono = t_mono_ns``. An unregistered topic raises
        `UnknownTopic`. An unencodable message is accepted and counted in `errors` (not written).
        """
        acc = self._accepted
        if topic not in acc:
            raise UnknownTopic(f"log topic {topic!r} is not registered; call register_topic({topic!r}, schema) "
                               f"first (registered: {sorted(acc)})")
        if (self._closed or self._writer_failed is not None or self._n_records - self._shm[wp.SHM_RECEIVED] >= self._cap
                or (self._disk_full is not None and topic not in ESSENTIAL_TOPICS)):
            self._dropped[topic] += 1
            return False
        if self._stash:
            self._flush_stash()   # keep the file in call order
        acc[topic] += 1   # (also when unencodable: accepted, counted in errors)
        try:
            if not isinstance(message, dict):
                raise TypeError(f"message must be a dict, got {type(message).__name__}")
            if "t_mono" not in message:
                message = {"t_mono": t_mono_ns, **message}
            data, sanitized = encode_message(message)
            t = int(t_mono_ns)
            if t < 0:
                raise ValueError(f"t_mono_ns must be >= 0 (monotonic ns), got {t_mono_ns!r}")
        except Exception as e:  # noqa: BLE001 - one bad message must not stop the log
            self._errors[topic] = self._errors.get(topic, 0) + 1
            if self._first_error is None:
                self._first_error = f"{topic}: {type(e).__name__}: {e}"
            return True
        if sanitized:
            self._sanitized[topic] = self._sanitized.get(topic, 0) + 1
        shm = self._shm
        self._n_records += 1
        shm[wp.SHM_HANDED_RECORDS] = self._n_records   # before the write: a kill in between counts as lost
        if topic == "/can/rx":
            shm[wp.SHM_HANDED_RX] = acc[topic]
        payload = marshal.dumps((wp.REC_MESSAGE, topic, t, data))
        if self._send(len(payload).to_bytes(4, "little") + payload):
            return True
        self._n_records -= 1
        shm[wp.SHM_HANDED_RECORDS] = self._n_records
        acc[topic] -= 1
        if topic == "/can/rx":
            shm[wp.SHM_HANDED_RX] = acc[topic]
        self._dropped[topic] += 1
        return False

    def log_cycle(self, t_mono_ns: int, events: list) -> bool:
        """Hand one control period's compact record over (never blocks): the event tuples of
        `device.logging.cycle`, expanded by the writer process into the standard messages. False =
        dropped (too many in flight, closed, failed, or disk full), counted per topic.

        In a paced loop (after `write_window(until_ns)`, until `write_window(None)`) the record is only
        put aside here (a list append inside the control step) and encoded and written by the next
        `write_window` call, which the loop makes in its slack right after the step, or by any other
        call; otherwise it is written at once. The list must not be changed afterwards.
        """
        if self._paced:
            if self._refuse:
                return self._drop_cycle(events)
            self._stash.append((t_mono_ns, events))
            return True
        if self._stash:
            self._flush_stash()
        return self._write_cycles(((t_mono_ns, events),))

    def _flush_stash(self) -> None:
        stash = self._stash
        with self._send_lock:   # (re-entrant: _send takes it too) one flusher at a time, in order
            records = []
            while stash:
                records.append(stash.popleft())
            if records:
                self._write_cycles(records)

    def _write_cycles(self, records) -> bool:
        """Encode records (t, events) and write them in one system call; False if any was dropped."""
        acc = self._accepted
        shm = self._shm
        frames = []
        taken = []
        ok = True
        for t_ns, events in records:
            if self._refuse or self._n_records - shm[wp.SHM_RECEIVED] >= self._cap:
                ok = self._drop_cycle(events)
                continue
            try:
                payload = marshal.dumps((wp.REC_CYCLE, t_ns, events))
            except ValueError as e:   # an object marshal cannot take: the record is refused, counted
                self._errors["cycle record"] = self._errors.get("cycle record", 0) + 1
                if self._first_error is None:
                    self._first_error = (f"cycle record: {e} (events must hold Python values, "
                                         f"see device.logging.cycle)")
                ok = self._drop_cycle(events)
                continue
            for ev in events:
                acc[ev[0]] += 1
            self._n_records += 1
            frames.append(len(payload).to_bytes(4, "little"))
            frames.append(payload)
            taken.append(events)
        if not frames:
            return ok
        # handed-over counters before the write: a kill in between counts the records as lost
        shm[wp.SHM_HANDED_RECORDS] = self._n_records
        shm[wp.SHM_HANDED_RX] = acc["/can/rx"]
        if self._send(b"".join(frames)):
            return ok
        for events in taken:   # no room even in the spill buffer: dropped after all
            for ev in events:
                acc[ev[0]] -= 1
            self._drop_cycle(events)
        self._n_records -= len(taken)
        shm[wp.SHM_HANDED_RECORDS] = self._n_records
        shm[wp.SHM_HANDED_RX] = acc["/can/rx"]
        return False

    def _drop_cycle(self, events: list) -> bool:
        dropped = self._dropped
        for ev in events:
            dropped[ev[0]] += 1
        return False

    def _send(self, frame: bytes) -> bool:
        """Write length-prefixed records to the pipe without blocking; a full pipe: the rest waits in
        the spill queue (pushed on by the next calls, a bounded amount per call, in order). False = no
        room even there (dropped)."""
        with self._send_lock:
            if self._spill:
                self._push_spill(SPILL_PUSH_BYTES)
                if self._spill:
                    if self._spill_len + len(frame) > self._spill_cap:
                        return False
                    self._queue_spill(frame)
                    return True
            try:
                n = os.write(self._w, frame)
            except BlockingIOError:
                n = 0
            except OSError as e:
                self._writer_gone(e)
                return False
            if n < len(frame):
                self.pipe_full += 1
                self._queue_spill(memoryview(frame)[n:])
        return True

    def _queue_spill(self, data) -> None:
        self._spill.append(data)
        self._spill_len += len(data)
        if self._spill_len > self.spill_max:
            self.spill_max = self._spill_len

    def _push_spill(self, limit: Optional[int] = None) -> None:
        """Move spilled records into the pipe (up to about `limit` bytes, None: as much as fits); a
        partly written record keeps its rest at the head (no copying of what waits behind it)."""
        spill = self._spill
        moved = 0
        try:
            while spill and (limit is None or moved < limit):
                batch = [spill[i] for i in range(min(len(spill), 64))]
                n = os.writev(self._w, batch)
                moved += n
                self._spill_len -= n
                for item in batch:
                    if n >= len(item):
                        n -= len(item)
                        spill.popleft()
                    else:
                        spill[0] = memoryview(item)[n:]
                        return   # the pipe is full again
        except BlockingIOError:
            pass
        except OSError as e:
            self._writer_gone(e)

    def _writer_gone(self, e: BaseException) -> None:
        self._set_failure(f"log writer process gone ({type(e).__name__}: {e})", failed=True)

    def register_topic(self, topic: str, schema: Optional[dict] = None) -> None:
        """Add a topic (with its JSON schema, or a permissive one). Idempotent for the same schema."""
        schema = check_schema(topic, schema if schema is not None else generic_schema(topic))
        old = self._schemas.get(topic)
        if old is not None and old != schema:
            raise ValueError(f"topic {topic} is already registered with a different schema")
        if old is None:
            self._schemas[topic] = schema
            self._control((wp.REC_TOPIC, topic, json.dumps(schema)))
        self._accepted.setdefault(topic, 0)
        self._dropped.setdefault(topic, 0)

    def counts(self) -> dict[str, int]:
        """Messages logged per topic: accepted here, less those the writer then did not write (a full
        disk: it keeps the reserve for the essential topics; as of its last report, exact after `close`)."""
        if self._stash:
            self._flush_stash()
        out = dict(self._accepted)
        for topic, n in (self._child.get("dropped") or {}).items():
            if topic in out:
                out[topic] -= n
        return out

    def stats(self) -> LogStats:
        """A snapshot of all counters (the writer's per-topic figures as of its last report; exact after
        `flush()` and `close()`)."""
        if self._stash:
            self._flush_stash()
        c = self._child
        shm = self._shm if not self._final else None
        return LogStats(
            accepted=dict(self._accepted),
            dropped=_add_counts(self._dropped, c.get("dropped", {})),
            written=dict(c.get("written", {})),
            errors=_add_counts(self._errors, c.get("errors", {})),
            sanitized=_add_counts(self._sanitized, c.get("sanitized", {})),
            chunks=max(int(c.get("chunks", 0)), shm[wp.SHM_CHUNKS] if shm is not None else 0),
            durable=max(int(c.get("durable", 0)), shm[wp.SHM_DURABLE] if shm is not None else 0),
            bytes_written=max(int(c.get("bytes_written", 0)), shm[wp.SHM_BYTES] if shm is not None else 0),
            first_error=self._first_error or c.get("first_error"),
            writer_failed=self._writer_failed,
            in_flight=(self._n_records - shm[wp.SHM_RECEIVED]) if shm is not None else 0,
            writer_pid=self._proc.pid, pipe_full=self.pipe_full, spill_max=self.spill_max,
        )

    @property
    def failure(self) -> Optional[str]:
        """Why the log is no longer fully written (e.g. ``OSError: [Errno 28] No space left on device``,
        ``disk full (...); writing on the reserve``, the writer process gone), or None while it works.
        Cheap (an attribute): the control loop reads it every period."""
        return self._failure

    @property
    def topics(self) -> dict[str, dict]:
        return dict(self._schemas)

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until everything handed over so far is written and its chunk closed. False on timeout."""
        if self._closed or self._final:
            return self._closed
        if self._stash:
            self._flush_stash()
        with self._cond:
            self._token += 1
            token = self._token
        self._control((wp.REC_FLUSH, token), timeout)
        with self._cond:
            return self._cond.wait_for(lambda: self._flushed >= token or self._final, timeout) and not (
                self._flushed < token)

    def write_window(self, until_ns: Optional[int]) -> None:
        """The paced loop calls this in its slack after each step (until the next wake-up), and with None
        when it stops. Here it writes the records `log_cycle` put aside during the step, so their encoding
        and the system call never run inside `step()`. (The writer itself is another process and needs
        no window: it never takes this process's GIL.)"""
        self._paced = until_ns is not None
        if self._stash:
            self._flush_stash()

    def inject_disk_full(self, reserve_usable: bool = True) -> DiskFullInjection:
        """Fault injection (tests, the HIL fault matrix): from now on the writer's writes to the log fail
        with ENOSPC, except into the space freed by deleting its reserve (`reserve_usable`), partial
        writes included, as on a real full disk (`hil_sim.faults.FullDisk`'s law, inside the writer
        process). `remove()` on the handle frees the disk again."""
        self._control((wp.REC_DISK_FULL, bool(reserve_usable)))
        return DiskFullInjection(self)

    def close(self, timeout: float = 10.0) -> LogStats:
        """Stop accepting, let the writer write what was handed over and finish the MCAP file (summary,
        footer), wait for it to exit. Idempotent."""
        if not self._closed:
            if self._stash:
                self._flush_stash()
            self._closed = self._refuse = True
            parent = {"accepted": self._accepted, "dropped": self._dropped, "errors": self._errors,
                      "sanitized": self._sanitized, "first_error": self._first_error}
            self._control((wp.REC_CLOSE, json.dumps(parent)), timeout)
            try:
                os.close(self._w)   # EOF for the writer
            except OSError:
                pass
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._set_failure(f"writer did not finish within {timeout} s", failed=True)
            self._reader.join(timeout=max(1.0, timeout))
            _OPEN.discard(self)
        return self.stats()

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ plumbing
    def _control(self, rec: tuple, timeout: float = 5.0) -> None:
        """A control record (config, topic, flush, close, injection): pushed through even when the pipe is
        full (waits up to `timeout` for room), never refused."""
        payload = marshal.dumps(rec)
        frame = len(payload).to_bytes(4, "little") + payload
        end = time.monotonic() + timeout
        with self._send_lock:
            self._queue_spill(frame)
            while True:
                self._push_spill()
                left = end - time.monotonic()
                if not self._spill or self._writer_failed is not None or left <= 0:
                    break
                try:
                    select.select([], [self._w], [], min(left, 0.05))
                except (OSError, ValueError):
                    break

    def _set_failure(self, why: str, failed: bool = False, disk_full: bool = False) -> None:
        if failed and self._writer_failed is None:
            self._writer_failed = why
        if disk_full and self._disk_full is None:
            self._disk_full = why
        self._refuse = True if (self._writer_failed or self._disk_full or self._closed) else self._refuse
        if self._failure is None or failed:
            self._failure = (self._writer_failed if self._writer_failed is not None
                             else f"disk full ({self._disk_full}); writing on the reserve")

    def _read_status(self) -> None:
        f = self._status
        buf = b""
        try:
            while True:
                try:
                    chunk = f.read(65536)
                except OSError:
                    break
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    try:
                        rep = json.loads(line)
                    except ValueError:
                        continue
                    self._on_report(rep)
        finally:
            rc = self._proc.wait()
            with self._cond:
                if not self._final and not self._closed:
                    self._set_failure(f"log writer process ended unexpectedly (exit code {rc})", failed=True)
                self._final = True
                self._cond.notify_all()
            f.close()

    def _on_report(self, rep: dict) -> None:
        self._child = rep
        if rep.get("disk_full"):
            self._set_failure(rep["disk_full"], disk_full=True)
        if rep.get("writer_failed"):
            self._set_failure(rep["writer_failed"], failed=True)
        with self._cond:
            if "flushed" in rep:
                self._flushed = max(self._flushed, int(rep["flushed"]))
            if rep.get("event") == "ready":
                self._ready = True
            elif rep.get("event") == "final":
                self._final = True
            self._cond.notify_all()

    def _forget_after_fork(self) -> None:
        try:
            os.close(self._w)
        except OSError:
            pass
        self._closed = self._refuse = self._final = True


def open_run_logger(path: str | Path, **options: Any) -> McapLogger:
    """The device's run log: standard topics, 64 KiB chunks, 1 MiB disk reserve (see `McapLogger`)."""
    options.setdefault("reserve_bytes", 1 << 20)
    return McapLogger(path, **options)


__all__ = ["ESSENTIAL_TOPICS", "DiskFullInjection", "LogError", "LogStats", "McapLogger", "UnknownTopic",
           "open_run_logger"]
