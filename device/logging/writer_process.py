"""The MCAP writer process: the child `device.logging.McapLogger` starts for every log.

Run as ``python -m device.logging.writer_process DATA_FD STATUS_FD FILE_FD SHM_FD`` by the logger (never
by hand). It reads length-prefixed marshal records from the data pipe (`DATA_FD`), expands and JSON-encodes
them, and writes the MCAP file (`FILE_FD`, opened and truncated by the parent) with small chunks through
an unbuffered descriptor, so every finished chunk is in the OS page cache at once. It reports back on
`STATUS_FD` (JSON lines: failures, a full disk, flush acknowledgements, the final stats) and keeps live
counters in the shared page `SHM_FD` (see `SHM_*` below).

Why a process: the control process can die at any moment (SIGKILL, a crash). Everything it handed over
is then already in the pipe, which the kernel keeps for this reader; the writer reads it to EOF, writes
it, and finishes the file (summary, footer), so a SIGKILLed controller leaves a complete log that holds
every record the loop handed over. Only killing this process too leaves a torn file, which is then
readable to its last complete chunk (`device.logging.reader`). SIGINT, SIGTERM and SIGHUP are ignored
here: the writer ends when its producer is gone (EOF), after the producer's last record.

Records (marshal tuples, first element the kind): see `McapLogger` (`device.logging.writer`).
"""

from __future__ import annotations

import errno
import json
import marshal
import os
import select
import signal
import sys
import time
from typing import Any, Optional

# shared counter page (int64 slots), written by the parent (P) or this process (W)
SHM_HANDED_RECORDS = 0   # P: records handed over (accepted by log / log_cycle)
SHM_HANDED_RX = 1        # P: /can/rx messages handed over
SHM_RECEIVED = 2         # W: records read from the pipe
SHM_CHUNKS = 3           # W: chunks written
SHM_DURABLE = 4          # W: messages inside written chunks
SHM_BYTES = 5            # W: bytes in the file
SHM_SLOTS = 16

# record kinds
REC_CYCLE, REC_MESSAGE, REC_TOPIC, REC_FLUSH, REC_CLOSE, REC_DISK_FULL, REC_DISK_OK, REC_CONFIG = range(8)
HEADER = 4  # little-endian uint32 payload length before each marshal payload

_MESSAGE_RECORD_OVERHEAD = 31  # MCAP Message record: opcode, length, channel, sequence, two times
_CAN_TOPICS = ("/can/rx", "/can/tx")


class _FdStream:
    """Write-through file: every write goes to the OS immediately (mcap needs write/tell/flush).

    `reserve`: a hidden sibling file holding disk space (created by the parent): the first ENOSPC deletes
    it and the write is retried, so the record in flight is not torn and the log can still take the
    reason of the fault and its footer (`disk_full` says this happened).

    `simulate_full()` (fault injection for tests and the HIL fault matrix, the same law as
    `hil_sim.faults.FullDisk`): from then on a write fails with ENOSPC, except into the space freed by
    deleting the reserve (when `reserve_usable`), partial writes included, as on a real disk.
    """

    def __init__(self, fd: int, fsync: bool, reserve: Optional[str]) -> None:
        self.fd = fd
        self.pos = 0
        self.fsync = fsync
        self.disk_full: Optional[str] = None
        self.reserve = reserve if reserve and os.path.exists(reserve) else None
        self._sim: Optional[dict[str, Any]] = None

    def simulate_full(self, reserve_usable: bool = True) -> None:
        size = os.path.getsize(self.reserve) if self.reserve and reserve_usable else 0
        self._sim = {"free": 0, "watch": (self.reserve, size) if size else None, "refused": 0, "written": 0}

    def clear_simulation(self) -> None:
        self._sim = None

    def simulation(self) -> Optional[dict[str, int]]:
        s = self._sim
        return None if s is None else {"refused": s["refused"], "written": s["written"]}

    def _os_write(self, view: memoryview) -> int:
        s = self._sim
        if s is None:
            return os.write(self.fd, view)
        w = s["watch"]
        if w is not None and not os.path.exists(w[0]):   # the reserve was deleted: its blocks are free
            s["free"] += w[1]
            s["watch"] = None
        if s["free"] <= 0:
            s["refused"] += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = os.write(self.fd, view[: s["free"]])
        s["free"] -= n
        s["written"] += n
        return n

    def probe(self) -> None:
        """A zero-byte write (a flush with nothing to write): on a real disk a no-op; on a simulated full
        disk it meets the full disk like any write, so a flush right after the injection finds it."""
        if self._sim is None:
            return
        try:
            self._os_write(memoryview(b""))
        except OSError as e:
            if not (e.errno in (errno.ENOSPC, errno.EDQUOT) and self._release_reserve(e)):
                raise

    def _release_reserve(self, exc: OSError) -> bool:
        self.disk_full = self.disk_full or f"{type(exc).__name__}: {exc}"
        if self.reserve is None:
            return False
        try:
            os.unlink(self.reserve)
        except OSError:
            pass
        self.reserve = None
        return True

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            try:
                n = self._os_write(view)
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
                os.unlink(self.reserve)
            except OSError:
                pass
            self.reserve = None


class _Writer:
    """MCAP side of the writer process: records in, messages into chunks, counters out."""

    def __init__(self, cfg: dict, file_fd: int, status_fd: int, shm: memoryview) -> None:
        from mcap.writer import CompressionType, Writer

        from device.logging import cycle
        from device.logging.encode import encode_message

        comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
        if cfg.get("observation_names"):
            cycle.set_observation_names(cfg["observation_names"])
        self._expand = cycle.expand_event
        self._encode = encode_message
        self.shm = shm
        self.status_fd = status_fd
        self.schemas: dict[str, dict] = dict(cfg["schemas"])
        self.essential = frozenset(cfg["essential_topics"])
        self.chunk_age_s = float(cfg["max_chunk_age_s"])
        self.written: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.sanitized: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.first_error: Optional[str] = None
        self.writer_failed: Optional[str] = None
        self.chunks = 0
        self.durable = 0
        self.received = 0
        self.received_rx = 0
        self.pending = 0
        self.chunk_opened = 0.0
        self.closed_by_producer: Optional[dict] = None
        self._reported_full = False
        self.stream = _FdStream(file_fd, bool(cfg["fsync"]), cfg.get("reserve"))
        self.mcap = Writer(self.stream, chunk_size=int(cfg["chunk_size"]), compression=comp[cfg["compression"]])
        self.mcap.start(profile=cfg["profile"], library="afo-controller device.logging")
        self.mcap.add_metadata("afo_run", {str(k): str(v) for k, v in cfg["metadata"].items()})
        self.channels: dict[str, int] = {}
        self._update_shm()

    # ------------------------------------------------------------------ status
    def _update_shm(self) -> None:
        shm = self.shm
        shm[SHM_RECEIVED] = self.received
        shm[SHM_CHUNKS] = self.chunks
        shm[SHM_DURABLE] = self.durable
        shm[SHM_BYTES] = self.stream.pos

    def stats(self) -> dict[str, Any]:
        return {"written": self.written, "errors": self.errors, "sanitized": self.sanitized,
                "dropped": self.dropped, "chunks": self.chunks, "durable": self.durable,
                "bytes_written": self.stream.pos, "first_error": self.first_error,
                "writer_failed": self.writer_failed, "disk_full": self.stream.disk_full,
                "received_records": self.received, "received_can_rx": self.received_rx,
                "disk_simulation": self.stream.simulation()}

    def report(self, **extra: Any) -> None:
        """One JSON line to the parent (best effort: a dead parent is no error)."""
        self._update_shm()
        line = (json.dumps({**self.stats(), **extra}) + "\n").encode()
        try:
            view = memoryview(line)
            while view:
                view = view[os.write(self.status_fd, view):]
        except OSError:
            pass

    def _check_disk(self) -> None:
        if self.stream.disk_full and not self._reported_full:
            self._reported_full = True
            self.report(event="disk_full")

    # ------------------------------------------------------------------ records
    def _channel(self, topic: str) -> int:
        ch = self.channels.get(topic)
        if ch is None:
            from device.logging.schemas import generic_schema

            schema = self.schemas.get(topic) or generic_schema(topic)
            sid = self.mcap.register_schema(name=str(schema.get("title", topic)), encoding="jsonschema",
                                            data=json.dumps(schema).encode())
            ch = self.channels[topic] = self.mcap.register_channel(topic, "json", sid)
        return ch

    def _error(self, topic: str, e: BaseException) -> None:
        self.errors[topic] = self.errors.get(topic, 0) + 1
        if self.first_error is None:
            self.first_error = f"{topic}: {type(e).__name__}: {e}"

    def _add(self, topic: str, t: int, data: bytes) -> None:
        if self.stream.disk_full is not None and topic not in self.essential:
            self.dropped[topic] = self.dropped.get(topic, 0) + 1   # the reserve is kept for the essentials
            return
        before = self.stream.pos
        self.mcap.add_message(self._channel(topic), log_time=t, data=data, publish_time=t)
        self.written[topic] = self.written.get(topic, 0) + 1
        self.pending += 1
        if self.pending == 1:
            self.chunk_opened = time.monotonic()
        if self.stream.pos != before:  # the chunk (including this message) went to the file
            self._chunk_done()
        self._check_disk()

    def _chunk_done(self) -> None:
        self.chunks += 1
        self.durable += self.pending
        self.pending = 0
        self.stream.flush()
        self._update_shm()

    def close_chunk(self) -> None:
        if self.pending:
            self.mcap.flush()
            self._chunk_done()
            self._check_disk()

    def chunk_due(self) -> Optional[float]:
        """Seconds until the open chunk must be closed (None: no open chunk)."""
        if not self.pending:
            return None
        return max(0.0, self.chunk_opened + self.chunk_age_s - time.monotonic())

    def handle(self, rec: tuple) -> bool:
        """One record; False = the producer closed the log."""
        kind = rec[0]
        if kind == REC_CYCLE:
            self.received += 1
            t_rec = rec[1]
            for ev in rec[2]:
                topic = ev[0]
                if topic == "/can/rx":
                    self.received_rx += 1
                try:
                    topic, t, msg = self._expand(t_rec, ev)
                    if topic not in _CAN_TOPICS:
                        _no_raw_bytes(msg)
                    data, sanitized = self._encode(msg)
                except Exception as e:  # noqa: BLE001 - one bad event must not stop the log
                    self._error(str(topic), e)
                    continue
                if sanitized:
                    self.sanitized[topic] = self.sanitized.get(topic, 0) + 1
                self._add(topic, int(t), data)
        elif kind == REC_MESSAGE:
            self.received += 1
            if rec[1] == "/can/rx":
                self.received_rx += 1
            self._add(rec[1], rec[2], rec[3])
        elif kind == REC_TOPIC:
            self.schemas[rec[1]] = json.loads(rec[2])
        elif kind == REC_FLUSH:
            if self.pending:
                self.close_chunk()
            else:
                self.stream.probe()
                self._check_disk()
            self.report(flushed=rec[1])
        elif kind == REC_CLOSE:
            self.closed_by_producer = json.loads(rec[1]) if len(rec) > 1 and rec[1] else {}
            return False
        elif kind == REC_DISK_FULL:
            self.stream.simulate_full(bool(rec[1]))
        elif kind == REC_DISK_OK:
            self.stream.clear_simulation()
        else:
            self._error("record", ValueError(f"unknown record kind {kind!r}"))
        return True

    def finish(self, handed: tuple[int, int]) -> None:
        self.close_chunk()
        meta = dict(self.stats())
        if self.closed_by_producer is not None:   # the parent's counters: accepted, its drops and errors
            parent = dict(self.closed_by_producer)
            for key in ("dropped", "errors", "sanitized"):
                merged = dict(meta[key])
                for k, v in (parent.pop(key, None) or {}).items():
                    if v:
                        merged[k] = merged.get(k, 0) + v
                meta[key] = merged
            if meta.get("first_error") is None:
                meta["first_error"] = parent.get("first_error")
            parent.pop("first_error", None)
            meta.update(parent)
            meta["producer_closed"] = True
        else:  # EOF without a close record: the controller died (SIGKILL, crash) mid-run
            meta["producer_closed"] = False
        meta["handed_over_records"], meta["handed_over_can_rx"] = handed
        self.mcap.add_metadata("afo_log_stats", {k: json.dumps(v) for k, v in meta.items()})
        self.mcap.finish()
        self._update_shm()


def _no_raw_bytes(o: Any) -> None:
    """A numpy value in a cycle record reaches marshal as raw bytes: refuse it instead of logging hex."""
    if isinstance(o, (bytes, bytearray)):
        raise TypeError("raw bytes in a non-CAN cycle event (a numpy scalar or array? log Python floats/lists)")
    if isinstance(o, dict):
        for v in o.values():
            _no_raw_bytes(v)
    elif isinstance(o, (list, tuple)):
        for v in o:
            _no_raw_bytes(v)


def _frames(buf: bytearray) -> tuple[list[bytes], int]:
    """Complete payloads at the front of `buf` and the bytes they took."""
    out = []
    pos = 0
    n = len(buf)
    while n - pos >= HEADER:
        size = int.from_bytes(buf[pos:pos + HEADER], "little")
        if n - pos - HEADER < size:
            break
        out.append(bytes(buf[pos + HEADER:pos + HEADER + size]))
        pos += HEADER + size
    return out, pos


def run(data_fd: int, status_fd: int, file_fd: int, shm_fd: int, poll_s: float = 0.004) -> int:
    import mmap

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    mm = mmap.mmap(shm_fd, SHM_SLOTS * 8)
    shm = memoryview(mm).cast("q")
    buf = bytearray()
    writer: Optional[_Writer] = None
    open_ = True
    eof = False
    try:
        while not eof:
            due = writer.chunk_due() if writer is not None else None
            ready, _, _ = select.select([data_fd], [], [], due if due is not None else None)
            if not ready:
                if writer is not None and writer.writer_failed is None:
                    writer.close_chunk()   # max_chunk_age_s reached: a quiet log is durable too
                continue
            data = os.read(data_fd, 1 << 20)
            if not data:
                eof = True
            buf += data
            payloads, used = _frames(buf)
            del buf[:used]
            for p in payloads:
                try:   # (marshal only builds values; a code object in a record is never run, just refused)
                    rec = marshal.loads(p)
                except (ValueError, EOFError, TypeError) as e:
                    rec = e
                if not (isinstance(rec, tuple) and rec and type(rec[0]) is int):
                    if writer is not None:
                        writer._error("record", ValueError(f"not a log record: {type(rec).__name__}"))
                    continue
                if writer is None:
                    if rec[0] != REC_CONFIG:
                        raise RuntimeError("the first record must be the configuration")
                    writer = _Writer(json.loads(rec[1]), file_fd, status_fd, shm)
                    writer.report(event="ready")   # the logger's constructor waits for this
                    continue
                if writer.writer_failed is not None:   # broken file: read on to EOF, count, write nothing
                    if rec[0] in (REC_CYCLE, REC_MESSAGE):
                        writer.received += 1
                    elif rec[0] == REC_FLUSH:
                        writer.report(flushed=rec[1])
                    elif rec[0] == REC_CLOSE:
                        open_ = False
                    continue
                try:
                    if not writer.handle(rec):
                        open_ = False
                except Exception as e:  # noqa: BLE001 - disk full without reserve, I/O error: report
                    writer.writer_failed = f"{type(e).__name__}: {e}"
                    writer.report(event="failed")
            if writer is not None:
                writer._update_shm()
            if not eof and open_ and len(data) < 65536:
                time.sleep(poll_s)   # batch: the producer's writes then wake nobody
        if writer is None:
            return 3
        if buf:   # a torn last record (the producer died inside a write): nothing to recover
            writer._error("record", ValueError(f"{len(buf)} bytes of an incomplete last record"))
        if writer.writer_failed is None:
            try:
                writer.finish((shm[SHM_HANDED_RECORDS], shm[SHM_HANDED_RX]))
            except Exception as e:  # noqa: BLE001
                writer.writer_failed = f"{type(e).__name__}: {e}"
        writer.report(event="final")
        return 0 if writer.writer_failed is None else 1
    finally:
        if writer is not None:
            writer.stream.close()
        shm.release()
        mm.close()


def main(argv: list[str]) -> int:
    if len(argv) != 4:
        print("usage: python -m device.logging.writer_process DATA_FD STATUS_FD FILE_FD SHM_FD "
              "(started by device.logging.McapLogger)", file=sys.stderr)
        return 2
    return run(*(int(a) for a in argv))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
