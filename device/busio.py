"""Non-blocking receive of every frame a python-can bus has queued, in one call per control period.

`make_drain(bus)` returns ``drain(max_frames) -> list[can.Message]`` (oldest first, at most
`max_frames`, never blocks). For python-can's own ``virtual`` interface (the benchmarks, the HIL
simulator and the tests) it takes the frames straight out of the bus's receive queue under the queue's
lock: about 0.05 us per frame instead of ~3 us per `recv(timeout=0)` plus ~5 us for the final empty
`recv` that raises and catches `queue.Empty`. Software filters (`can_filters`) are applied as
`BusABC.recv` would. Any other interface, or a subclass that overrides receiving, gets the portable
loop of `recv(timeout=0)` calls (on SocketCAN each is one non-blocking read of the kernel socket).
The `afo-local` bus between processes (`device.localbus`) has a drain of its own: one `recv` per
connection per call. Errors (`can.CanError`, `OSError`) propagate to the caller, which treats them as bus errors; an
error after some frames were already taken carries them (`exc.frames`), so none is lost.

`make_send(bus)` returns ``send(msg)`` (non-blocking): `bus.send(msg, timeout=0)`, except for an
unmodified virtual bus, where it does what `VirtualBus.send` does (one new `can.Message` per other
receiver on the channel, timestamped the same way, `CanOperationError` when a bounded receive queue
is full) without the generic `copy.deepcopy` machinery: 2.3-2.9 us instead of 5.3-5.5 us per frame
(bytes payload; 21 us with a bytearray payload, which `deepcopy` pickles).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

__all__ = ["make_drain", "make_send"]

Drain = Callable[[int], list]


def _recv_loop(bus: can.BusABC) -> Drain:
    recv = bus.recv

    def drain(max_frames: int) -> list:
        out: list = []
        for _ in range(max_frames):
            try:
                msg = recv(timeout=0)
            except (can.CanError, OSError) as exc:
                exc.frames = out  # what was received before the error (the caller still uses it)
                raise
            if msg is None:
                break
            out.append(msg)
        return out

    return drain


def _virtual_fast(bus: can.BusABC) -> Drain | None:
    """The queue drain for an unmodified `can.interfaces.virtual.VirtualBus`, else None."""
    try:
        from can.interfaces.virtual import VirtualBus
    except ImportError:  # pragma: no cover - part of python-can
        return None
    cls = type(bus)
    if not isinstance(bus, VirtualBus) or cls.recv is not can.BusABC.recv or (
        cls._recv_internal is not VirtualBus._recv_internal
    ):
        return None
    q = getattr(bus, "queue", None)
    if q is None or not hasattr(q, "mutex") or not hasattr(q, "queue"):
        return None
    mutex, dq, not_full = q.mutex, q.queue, q.not_full
    bounded = q.maxsize > 0
    check_open = bus._check_if_open
    matches = bus._matches_filters

    def drain(max_frames: int) -> list:
        check_open()
        if not dq:
            return []
        with mutex:
            n = len(dq)
            if n <= max_frames:
                out = list(dq)
                dq.clear()
            else:
                pop = dq.popleft
                out = [pop() for _ in range(max_frames)]
            if bounded:
                not_full.notify_all()
        if bus._filters is not None:
            out = [m for m in out if matches(m)]
        return out

    return drain


def make_drain(bus: can.BusABC) -> Drain:
    """``drain(max_frames) -> list[can.Message]`` for `bus` (see the module docstring); for the
    `device.localbus` bus its own `drain` (`RxFrame` tuples with the same attributes)."""
    from device.localbus import LocalCanBus

    if isinstance(bus, LocalCanBus):
        return bus.drain
    return _virtual_fast(bus) or _recv_loop(bus)


def _virtual_send(bus: can.BusABC) -> Callable[[can.Message], None] | None:
    try:
        from can.interfaces.virtual import VirtualBus
    except ImportError:  # pragma: no cover - part of python-can
        return None
    if not isinstance(bus, VirtualBus) or type(bus).send is not VirtualBus.send or not hasattr(bus, "channel"):
        return None
    check_open = bus._check_if_open
    message = can.Message
    wall = time.time

    def send(msg: can.Message) -> None:
        check_open()
        stamp = msg.timestamp if bus.preserve_timestamps else wall()
        own = bus.queue
        skip_own = not bus.receive_own_messages
        data = msg.data
        all_sent = True
        for q in bus.channel:
            if q is own and skip_own:
                continue
            copy = message(timestamp=stamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                           channel=bus.channel_id, dlc=msg.dlc, data=data, is_fd=msg.is_fd, is_rx=q is not own,
                           bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator)
            try:
                q.put(copy, True, 0)
            except Exception:  # noqa: BLE001 - queue.Full, as VirtualBus.send reports it
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    return send


def make_send(bus: can.BusABC) -> Callable[[can.Message], None]:
    """``send(msg)`` for `bus`, never blocking (see the module docstring)."""
    fast = _virtual_send(bus)
    if fast is not None:
        return fast
    bus_send = bus.send

    def send(msg: can.Message) -> None:
        bus_send(msg, timeout=0)

    return send
