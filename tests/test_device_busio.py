"""`device.busio` on real python-can virtual buses: the one-call drain and the deepcopy-free send
behave like `recv(timeout=0)` / `VirtualBus.send`; other bus classes get the portable path."""

from __future__ import annotations

import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus

from device.busio import make_drain, make_send


@pytest.fixture
def pair():
    ch = f"busio-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    yield a, b
    a.shutdown()
    b.shutdown()


def _msg(i: int, ext: bool = False) -> can.Message:
    return can.Message(arbitration_id=0x100 + i, data=bytes([i & 0xFF] * 8), is_extended_id=ext)


def test_drain_takes_everything_queued_in_order_and_respects_the_bound(pair):
    a, b = pair
    drain = make_drain(b)
    assert drain(256) == []
    for i in range(10):
        a.send(_msg(i))
    first = drain(4)
    assert [m.arbitration_id for m in first] == [0x100 + i for i in range(4)]
    rest = drain(256)
    assert [m.arbitration_id for m in rest] == [0x100 + i for i in range(4, 10)]
    assert all(bytes(m.data) == bytes([i] * 8) for i, m in zip(range(4, 10), rest))
    assert b.recv(timeout=0) is None and drain(256) == []


def test_drain_applies_software_filters_like_recv():
    ch = f"busio-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch, can_filters=[{"can_id": 0x101, "can_mask": 0x7FF}])
    try:
        for i in range(4):
            a.send(_msg(i))
        assert [m.arbitration_id for m in make_drain(b)(256)] == [0x101]
    finally:
        a.shutdown()
        b.shutdown()


def test_drain_of_a_closed_bus_raises_a_can_error(pair):
    _, b = pair
    drain = make_drain(b)
    b.shutdown()
    with pytest.raises(can.CanError):
        drain(256)


class _Tagging(VirtualBus):
    """A subclass that changes receiving: must get the portable recv loop, not the queue drain."""

    def _recv_internal(self, timeout):
        msg, filtered = super()._recv_internal(timeout)
        if msg is not None:
            msg.dlc = 7
            msg.data = msg.data[:7]
        return msg, filtered


def test_a_bus_that_overrides_receiving_gets_the_recv_loop():
    ch = f"busio-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch)
    b = _Tagging(channel=ch)
    try:
        for i in range(3):
            a.send(_msg(i))
        got = make_drain(b)(256)
        assert [m.dlc for m in got] == [7, 7, 7]
    finally:
        a.shutdown()
        b.shutdown()


def test_fast_send_delivers_what_virtualbus_send_delivers(pair):
    a, b = pair
    send = make_send(a)
    m = _msg(5)
    m.data = bytes(range(8))  # the loop sends immutable bytes
    send(m)
    a.send(_msg(5))  # the reference
    fast, ref = b.recv(timeout=0), b.recv(timeout=0)
    for attr in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd",
                 "is_rx", "channel", "bitrate_switch", "error_state_indicator"):
        assert getattr(fast, attr) == getattr(ref, attr), attr
    assert bytes(fast.data) == bytes(range(8)) and isinstance(fast.data, bytearray)
    assert fast is not m and a.recv(timeout=0) is None  # no echo without receive_own_messages


def test_fast_send_echoes_with_receive_own_messages_and_reports_a_full_queue():
    ch = f"busio-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch, receive_own_messages=True)
    b = can.Bus(interface="virtual", channel=ch, rx_queue_size=1)
    try:
        send = make_send(a)
        send(_msg(1))
        own = a.recv(timeout=0)
        assert own is not None and own.is_rx is False
        with pytest.raises(can.CanOperationError):
            send(_msg(2))  # b's queue (size 1) is full: reported like VirtualBus.send does
    finally:
        a.shutdown()
        b.shutdown()


class _FailsAfterTwo(VirtualBus):
    """A bus whose third receive fails: the two frames taken before must not be lost."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.n = 0

    def _recv_internal(self, timeout):
        self.n += 1
        if self.n == 3:
            raise can.CanOperationError("bus off")
        return super()._recv_internal(timeout)


def test_an_error_after_some_frames_carries_them():
    ch = f"busio-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch)
    b = _FailsAfterTwo(channel=ch)
    try:
        for i in range(4):
            a.send(_msg(i))
        with pytest.raises(can.CanOperationError) as info:
            make_drain(b)(256)
        assert [m.arbitration_id for m in info.value.frames] == [0x100, 0x101]
        assert [m.arbitration_id for m in make_drain(b)(256)] == [0x102, 0x103]  # the failed receive took none
    finally:
        a.shutdown()
        b.shutdown()
