"""A CAN bus between processes of one machine over unix-domain stream sockets (nothing on the network).

For HIL and load tests that put the MCU emulator and other nodes in their own processes (so they
share no interpreter and no GIL with the controller), on a machine without `vcan`. Config:
``bus: {interface: afo-local, channel: NAME}`` (`device.loop.open_bus` and `hil_sim.transport` open it;
python-can's own `can.Bus(interface=...)` does not know this name).

How it works: the nodes of channel ``NAME`` meet in the directory ``<base>/NAME/`` (`base`: the
``AFO_LOCALBUS_DIR`` environment variable, else ``<tmp>/afo-localbus-<uid>``, mode 0700). A node that
receives listens on a unix socket file in it; a joining node, under an `flock` of the directory (joins
are serialised, so each pair of nodes gets exactly one connection), connects to every listener already
there. Each connection carries frames both ways as fixed 24-byte records
``<d I B B 2x 8s`` (timestamp s, arbitration id, flags, dlc, data padded to 8 bytes; flags: 1 extended
id, 2 error frame, 4 remote frame, 0x80 a control record). The first record a joining node sends is a
HELLO control record saying whether it wants frames (a send-only node, e.g. a flooder, does not).
Like a CAN bus, a frame one node sends reaches every other node (not itself), in order per sender.

Never blocking: sockets are non-blocking with 4 MiB send buffers (~170 000 frames, seconds of a
flood). A peer whose buffer is full loses that frame (counted in `tx_dropped`, as a CAN node whose
receive FIFO overflows loses it; the sender is not told); a peer that went away is dropped. A stale
socket file left by a killed process is removed when a joining node finds it refusing connections.

Receiving: `drain(max_frames)` reads every connection once (one `recv` each, then `struct.iter_unpack`)
and returns `RxFrame` tuples with the attributes the control loop reads (`arbitration_id`, `data`,
`is_extended_id`, `is_error_frame`, `is_remote_frame`, `timestamp`, `dlc`); `recv(timeout)` (the
python-can API) returns `can.Message` objects. Measured on the shared 2-core VM at load ~3-4: a drain of
~21 frames (10 000 frames/s from another process, read every 2 ms) ~42 us, i.e. ~2 us per frame;
`send` ~7 us per frame to two peers; `send_many` packs a batch into one write per peer.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import select
import socket
import struct
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any, NamedTuple, Optional

import can

__all__ = ["INTERFACE", "LocalBusError", "LocalCanBus", "RxFrame", "channel_dir"]

INTERFACE = "afo-local"
RECORD = struct.Struct("<dIBB2x8s")
RECORD_SIZE = RECORD.size  # 24
F_EXTENDED, F_ERROR, F_REMOTE, F_CONTROL = 0x01, 0x02, 0x04, 0x80
HELLO_WANTS_FRAMES, HELLO_SEND_ONLY = 1, 0
BUFFER_BYTES = 4 << 20
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_PAD = bytes(8)
tuple_new = tuple.__new__


class LocalBusError(can.CanInitializationError):
    """The local bus could not be opened (bad channel name, directory not usable); the message says why."""


class RxFrame(NamedTuple):
    """One received frame, as the control loop reads it (a tuple: cheaper than a `can.Message`)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool
    is_error_frame: bool
    is_remote_frame: bool
    timestamp: float
    dlc: int


def channel_dir(channel: str, base: Optional[str | os.PathLike] = None) -> Path:
    """The directory where the nodes of `channel` meet."""
    if not isinstance(channel, str) or not _CHANNEL_RE.match(channel):
        raise LocalBusError(
            f"afo-local channel {channel!r}: use 1-64 characters of letters, digits, '.', '_' or '-' "
            "(it names a directory)"
        )
    if base is None:
        base = os.environ.get("AFO_LOCALBUS_DIR") or Path(tempfile.gettempdir()) / f"afo-localbus-{os.getuid()}"
    return Path(base) / channel


class _Peer:
    __slots__ = ("buf", "out", "sock", "wants")

    def __init__(self, sock: socket.socket, wants: Optional[bool]) -> None:
        self.sock = sock
        self.wants = wants  # None until the peer's HELLO arrived (accepted connections)
        self.buf = b""  # a partial record received
        self.out = b""  # the unsent tail of a record (a send wrote part of it)


def _tune(sock: socket.socket) -> None:
    sock.setblocking(False)
    for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, opt, BUFFER_BYTES)


class LocalCanBus(can.BusABC):
    """One node on the local bus `channel` (see the module docstring).

    `receive=False`: a send-only node (it does not listen; peers send it nothing).
    `dir`: the base directory instead of the default. `receive_own_messages` is not supported.
    """

    def __init__(
        self,
        channel: Any = "afo",
        receive: bool = True,
        dir: Optional[str] = None,  # noqa: A002 - the config key
        can_filters: Any = None,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        if receive_own_messages:
            raise LocalBusError("afo-local: receive_own_messages is not supported")
        self._dir = channel_dir(channel, dir)
        try:
            self._dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            raise LocalBusError(f"afo-local: cannot create {self._dir}: {exc}; set AFO_LOCALBUS_DIR") from exc
        self.channel_info = f"afo-local {channel} ({self._dir})"
        self._receive = bool(receive)
        self._peers: list[_Peer] = []
        self._senders: list[_Peer] = []  # the peers that want frames (rebuilt on change)
        self._send_fds: Optional[tuple] = ()  # their fds (None while one has a partial write pending)
        self._pending: deque = deque()  # frames received beyond a drain's bound, or by recv()
        self._listener: Optional[socket.socket] = None
        self._listener_fd = -1
        self._poller = select.poll()
        self._by_fd: dict[int, _Peer] = {}
        self._path: Optional[Path] = None
        self.tx_dropped = 0  # frames a peer did not take (its buffer was full)
        self.peers_lost = 0
        self._closed = False
        self._join()
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------ membership
    def _join(self) -> None:
        lock_path = self._dir / ".lock"
        fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            existing = sorted(p for p in self._dir.glob("*.sock"))
            if self._receive:
                self._path = self._dir / f"{time.time_ns():020d}-{os.getpid()}-{id(self) & 0xFFFF:04x}.sock"
                lst = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    lst.bind(str(self._path))
                    lst.listen(64)
                except OSError as exc:
                    lst.close()
                    raise LocalBusError(f"afo-local: cannot listen on {self._path}: {exc}") from exc
                lst.setblocking(False)
                self._listener = lst
                self._listener_fd = lst.fileno()
                self._poller.register(self._listener_fd, select.POLLIN)
            hello = RECORD.pack(0.0, HELLO_WANTS_FRAMES if self._receive else HELLO_SEND_ONLY, F_CONTROL, 0, _PAD)
            for path in existing:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    s.connect(str(path))
                except OSError as exc:
                    s.close()
                    if exc.errno in (errno.ECONNREFUSED, errno.ENOENT):
                        with contextlib.suppress(OSError):
                            path.unlink()  # a killed node's socket file (joins hold the lock: no race)
                    continue
                _tune(s)
                try:
                    s.send(hello)
                except OSError:
                    s.close()
                    continue
                self._add(_Peer(s, True))  # a listener always wants frames
        finally:
            os.close(fd)
        self._rebuild()

    def _add(self, peer: _Peer) -> None:
        self._peers.append(peer)
        fd = peer.sock.fileno()
        self._by_fd[fd] = peer
        self._poller.register(fd, select.POLLIN)
        self._rebuild()

    def _rebuild(self) -> None:
        self._senders = [p for p in self._peers if p.wants]
        self._refresh_fds()

    def _refresh_fds(self) -> None:
        """The senders' fds for `plain_sender`'s compiled write, or None while a peer has a partial write
        pending (that one must be finished first, in order)."""
        snd = self._senders
        self._send_fds = None if any(p.out for p in snd) else tuple(p.sock.fileno() for p in snd)

    def _accept(self) -> list[_Peer]:
        """Accept every pending connection; the new peers."""
        new: list[_Peer] = []
        lst = self._listener
        while lst is not None:
            try:
                s, _ = lst.accept()
            except OSError:  # BlockingIOError: none left
                break
            _tune(s)
            p = _Peer(s, None)
            self._add(p)
            new.append(p)
        return new

    def _drop(self, peer: _Peer) -> None:
        with contextlib.suppress(ValueError):
            self._peers.remove(peer)
        fd = peer.sock.fileno()
        if self._by_fd.get(fd) is peer:
            del self._by_fd[fd]
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._poller.unregister(fd)
        with contextlib.suppress(OSError):
            peer.sock.close()
        self.peers_lost += 1
        self._rebuild()

    @property
    def peer_count(self) -> int:
        return len(self._peers)

    # ------------------------------------------------------------------ sending
    @staticmethod
    def pack(msg: can.Message) -> bytes:
        """The wire record of `msg` (see the module docstring)."""
        data = bytes(msg.data)
        n = len(data)
        if n > 8:
            raise can.CanOperationError(f"afo-local carries classic CAN frames (<= 8 data bytes), got {n}")
        flags = (F_EXTENDED if msg.is_extended_id else 0) | (F_ERROR if msg.is_error_frame else 0) | (
            F_REMOTE if msg.is_remote_frame else 0)
        return RECORD.pack(time.time(), msg.arbitration_id, flags, msg.dlc if n == 0 else n, data + _PAD[n:])

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """Send `msg` to every other node; never blocks (see the module docstring)."""
        if self._closed:
            raise can.CanOperationError("afo-local bus is shut down")
        self._write(self.pack(msg), 1)

    def send_many(self, msgs: Any) -> None:
        """Send several frames, in order, with one write per peer (fewer system calls and socket
        buffers than one `send` each: an MCU sends its whole sample, a flooder what is due, at once)."""
        if self._closed:
            raise can.CanOperationError("afo-local bus is shut down")
        recs = [self.pack(m) for m in msgs]
        if recs:
            self._write(b"".join(recs), len(recs))

    def plain_sender(self, send_record: Any) -> Any:
        """``send(arb, data)`` of a plain classic data frame (standard id, 8 data bytes) through
        `send_record(fds, arb, data, t)`, a compiled writer (`device.step_kernel.record_sender`: the record
        built and written to every peer in one call, one non-blocking send each); the same record, peers
        and rules as `send` (a peer with a partial write pending goes the `send` way; a short write is kept
        and finished first next time; a full buffer loses the frame, counted in `tx_dropped`; a broken
        peer is dropped). The control loop sends its command frames this way."""
        wall = time.time
        pack = RECORD.pack

        def send(arb: int, data: bytes) -> None:
            if self._closed:
                raise can.CanOperationError("afo-local bus is shut down")
            fds = self._send_fds
            if fds is None:
                self._write(pack(wall(), arb, 0, 8, data), 1)
                return
            bad = send_record(fds, arb, data, wall())
            if bad is not None:
                self._plain_failed(bad)

        return send

    def _plain_failed(self, bad: list) -> None:
        """The peers a compiled `send_record` did not write whole (``[(index, bytes_sent, errno, record)]``,
        index into `_send_fds`): a short write is kept and finished first next time, a full buffer loses
        the frame (`tx_dropped`), a broken peer is dropped. (`plain_sender`'s send and the fused step
        kernel's transmit, `device.step_kernel`, call it.)"""
        snd = self._senders
        for p, sent, err, rec in [(snd[i], sent, err, rec) for i, sent, err, rec in bad]:
            if sent:
                p.out = rec[sent:]
            elif err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                self.tx_dropped += 1
            else:
                self._drop(p)
        self._refresh_fds()

    def _write(self, blob: bytes, n: int) -> None:
        """`blob` (`n` whole records) to every peer that wants frames (a node that joined since this
        node's last read gets frames once that read has seen its HELLO)."""
        for p in self._senders:
            try:
                out = p.out
                if out:  # finish what an earlier write left half-written (keeps the framing)
                    k = p.sock.send(out)
                    p.out = out = out[k:]
                    if out:
                        self.tx_dropped += n
                        continue
                k = p.sock.send(blob)
                if k < len(blob):
                    p.out = blob[k:]
            except (BlockingIOError, InterruptedError):
                self.tx_dropped += n
            except OSError:
                self._drop(p)
        if self._send_fds is None or any(p.out for p in self._senders):
            self._refresh_fds()

    # ------------------------------------------------------------------ receiving
    def _read_chunks(self) -> list:
        """One non-blocking `poll` of every connection (and the listener), one read of each that has
        data; ``(peer, chunk)`` per read, each chunk whole records (a partial record is kept for the next
        read). (No exception-raising calls on idle sockets: a non-blocking `accept` / `recv` that finds
        nothing costs ~10-30 us on a loaded machine.)"""
        ready = self._poller.poll(0)
        if not ready:
            return []
        by_fd = self._by_fd
        peers = []
        for fd, _ev in ready:
            p = by_fd.get(fd)
            if p is not None:
                peers.append(p)
            elif fd == self._listener_fd:
                peers += self._accept()  # read at once: a joiner sends its HELLO right after connecting
        out = []
        for p in peers:
            try:
                chunk = p.sock.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self._drop(p)
                continue
            if not chunk:
                self._drop(p)
                continue
            if p.buf:
                chunk = p.buf + chunk
            cut = len(chunk) - len(chunk) % RECORD_SIZE
            if cut < len(chunk):
                p.buf = chunk[cut:]
                chunk = chunk[:cut]
            else:
                p.buf = b""
            if chunk:
                out.append((p, chunk))
        return out

    def _parse(self, p: _Peer, chunk: bytes, out: list) -> None:
        """The frames of one read from peer `p` appended to `out` (control records applied)."""
        for ts, arb, flags, dlc, payload in RECORD.iter_unpack(chunk):
            if flags & F_CONTROL:
                p.wants = arb == HELLO_WANTS_FRAMES
                self._rebuild()
                continue
            out.append(tuple_new(RxFrame, (arb, payload if dlc == 8 else payload[:dlc], flags & 1 == 1,
                                           flags & 2 == 2, flags & 4 == 4, ts, dlc)))

    def _read_all(self) -> list:
        """Every frame one `_read_chunks` gets, oldest first per peer."""
        out: list = []
        for p, chunk in self._read_chunks():
            self._parse(p, chunk, out)
        return out

    def drain_records(self, max_frames: int) -> Optional[tuple[bytes, int]]:
        """`drain` for the control loop's fused kernel (`device.step_kernel`), without building a tuple
        per frame: when everything one read gets is plain classic data frames (no flags, 8 data bytes),
        at most `max_frames`, and nothing is pending or filtered, the wire records themselves (24 bytes
        each, `RECORD`) and their count; otherwise None, with the frames parsed into the pending queue,
        so that the next `drain` returns them (nothing lost, same order). `frames_of(records)` turns
        such records into the `RxFrame`s `drain` would have returned. Never blocks."""
        if self._closed:
            raise can.CanOperationError("afo-local bus is shut down")
        if self._pending or self._filters is not None:
            return None
        chunks = self._read_chunks()
        if not chunks:
            return b"", 0
        blob = chunks[0][1] if len(chunks) == 1 else b"".join([c for _, c in chunks])
        n = len(blob) // RECORD_SIZE
        if n <= max_frames and not blob[12::RECORD_SIZE].strip(b"\0") and blob[13::RECORD_SIZE].count(8) == n:
            return blob, n
        pend = self._pending
        for p, chunk in chunks:
            self._parse(p, chunk, pend)
        return None

    @staticmethod
    def frames_of(records: bytes) -> list:
        """The `RxFrame`s of plain data-frame records (as `drain_records` returns them)."""
        return [tuple_new(RxFrame, (arb, payload, False, False, False, ts, 8))
                for ts, arb, _flags, _dlc, payload in RECORD.iter_unpack(records)]

    def drain(self, max_frames: int) -> list:
        """Every frame received so far (at most `max_frames`, the rest kept for the next call), as
        `RxFrame` tuples; never blocks. Software filters (`can_filters`) apply as in `recv`."""
        if self._closed:
            raise can.CanOperationError("afo-local bus is shut down")
        pend = self._pending
        new = self._read_all()
        if self._filters is not None:
            new = [f for f in new if self._matches_filters(f)]
        if pend:
            pend.extend(new)
            new = list(pend)
            pend.clear()
        if len(new) > max_frames:
            pend.extend(new[max_frames:])
            del new[max_frames:]
        return new

    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[can.Message], bool]:
        if self._closed:
            raise can.CanOperationError("afo-local bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if not self._pending:
                self._pending.extend(self._read_all())
            if self._pending:
                f = self._pending.popleft()
                msg = can.Message(timestamp=f.timestamp, arbitration_id=f.arbitration_id,
                                  is_extended_id=f.is_extended_id, is_error_frame=f.is_error_frame,
                                  is_remote_frame=f.is_remote_frame, dlc=f.dlc, data=f.data,
                                  channel=self.channel_info, is_rx=True)
                return msg, False
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None, False
            self._poller.poll(50 if left is None else max(1, min(int(left * 1000) + 1, 50)))

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        for p in self._peers:
            with contextlib.suppress(OSError):
                p.sock.close()
        self._peers.clear()
        self._senders = []
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()
            if self._path is not None:
                with contextlib.suppress(OSError):
                    self._path.unlink()
        super().shutdown()
