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
is full) without the generic `copy.deepcopy` machinery, `can.Message.__init__`'s argument handling
or `queue.Queue.put`'s Condition round trip (one lock; `notify` only when a receiver waits): about
1 us instead of 5.3-5.5 us per frame (bytes payload; 21 us with a bytearray payload, which `deepcopy`
pickles).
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
    wall = time.time
    new_message = can.Message.__new__
    message_cls = can.Message

    def put_for(q):
        """``put(item) -> bool`` doing what ``q.put(item, True, 0)`` does (False for queue.Full), without
        its per-call Condition machinery: one lock, and `notify` only when a receiver waits in `recv`."""
        mutex, dq, not_empty = q.mutex, q.queue, q.not_empty
        waiters = getattr(not_empty, "_waiters", None)
        if waiters is None or not hasattr(q, "unfinished_tasks"):  # not CPython's queue.Queue layout
            def put(item) -> bool:
                try:
                    q.put(item, True, 0)
                except Exception:  # noqa: BLE001 - queue.Full, as VirtualBus.send reports it
                    return False
                return True
            return put
        maxsize = q.maxsize

        def put(item) -> bool:
            with mutex:
                if 0 < maxsize <= len(dq):
                    return False
                dq.append(item)
                q.unfinished_tasks += 1
                if waiters:
                    not_empty.notify()
            return True
        return put

    puts: dict = {}  # receive queue -> its put (queues join and leave the channel over time)

    def send(msg: can.Message) -> None:
        check_open()
        stamp = msg.timestamp if bus.preserve_timestamps else wall()
        own = bus.queue
        skip_own = not bus.receive_own_messages
        data = msg.data
        arb, ext, rtr, err = msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame
        dlc, fd, brs, esi = msg.dlc, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator
        channel_id = bus.channel_id
        all_sent = True
        for q in bus.channel:
            if q is own and skip_own:
                continue
            # what can.Message(...) builds (data as a new bytearray), without its argument handling
            copy = new_message(message_cls)
            copy.timestamp = stamp
            copy.arbitration_id = arb
            copy.is_extended_id = ext
            copy.is_remote_frame = rtr
            copy.is_error_frame = err
            copy.channel = channel_id
            copy.is_fd = fd
            copy.is_rx = q is not own
            copy.bitrate_switch = brs
            copy.error_state_indicator = esi
            copy.data = bytearray() if data is None or rtr else bytearray(data)
            copy.dlc = dlc
            put = puts.get(q)
            if put is None:
                put = puts[q] = put_for(q)
                if len(puts) > 64:  # receivers come and go: forget the departed
                    for old in [k for k in puts if k not in bus.channel]:
                        del puts[old]
            if not put(copy):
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
