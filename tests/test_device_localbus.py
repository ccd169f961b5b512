"""`device.localbus`: the afo-local CAN bus between processes (unix-domain sockets, no server)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from device.busio import make_drain
from device.localbus import LocalBusError, LocalCanBus, RxFrame, channel_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def base():
    d = tempfile.mkdtemp(prefix="lb")  # short: unix socket paths are limited to 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _ch() -> str:
    return f"t-{uuid.uuid4().hex[:8]}"


def _settle(*buses: LocalCanBus) -> None:
    """Each node reads once, so that it has seen the HELLO of every node that joined after it."""
    for b in buses:
        b.drain(1000)


def _drain_until(bus: LocalCanBus, n: int, timeout_s: float = 10.0) -> list:
    out: list = []
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out += bus.drain(10_000)
        time.sleep(0.001)
    return out


def test_frames_reach_every_other_node_in_order_with_their_flags(base):
    ch = _ch()
    a, b, c = (LocalCanBus(ch, dir=base) for _ in range(3))
    try:
        assert (a.peer_count, b.peer_count, c.peer_count) == (0, 1, 2)  # joins connect to the earlier nodes
        _settle(a, b, c)
        assert (a.peer_count, b.peer_count, c.peer_count) == (2, 2, 2)
        a.send(can.Message(arbitration_id=0x101, data=b"\x01\x02", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x1ABCDEF0, data=bytes(range(8)), is_extended_id=True))
        a.send(can.Message(is_error_frame=True, is_extended_id=False, dlc=0))
        for node in (b, c):
            got = _drain_until(node, 3)
            assert [f.arbitration_id for f in got] == [0x101, 0x1ABCDEF0, 0]
            assert got[0].data == b"\x01\x02" and got[0].dlc == 2 and not got[0].is_extended_id
            assert got[1].data == bytes(range(8)) and got[1].is_extended_id
            assert got[2].is_error_frame and not got[0].is_error_frame
            assert all(isinstance(f, RxFrame) for f in got)
        assert a.drain(100) == []  # never its own frames
        c.send(can.Message(arbitration_id=0x090, data=b"\xaa" * 8, is_extended_id=False))
        msg = a.recv(timeout=5.0)  # the python-can API gives can.Message objects
        assert isinstance(msg, can.Message) and msg.arbitration_id == 0x090 and bytes(msg.data) == b"\xaa" * 8
        assert b.recv(timeout=5.0).arbitration_id == 0x090
        assert a.recv(timeout=0) is None
    finally:
        for x in (a, b, c):
            x.shutdown()
    assert not list(channel_dir(ch, base).glob("*.sock"))  # listeners removed at shutdown


def test_drain_respects_the_bound_and_keeps_the_rest_in_order(base):
    ch = _ch()
    a, b = LocalCanBus(ch, dir=base), LocalCanBus(ch, dir=base)
    try:
        _settle(a, b)
        b.send_many([can.Message(arbitration_id=0x200 + i, data=bytes([i]) * 8, is_extended_id=False)
                     for i in range(10)])
        time.sleep(0.05)  # in the socket by now (one write)
        first = a.drain(4)
        rest = a.drain(100)
        assert len(first) == 4
        assert [f.arbitration_id for f in first + rest] == [0x200 + i for i in range(10)]
        assert make_drain(a) == a.drain
    finally:
        a.shutdown()
        b.shutdown()


def test_a_send_only_node_is_sent_nothing_and_its_frames_arrive(base):
    ch = _ch()
    rx = LocalCanBus(ch, dir=base)
    tx = LocalCanBus(ch, dir=base, receive=False)
    try:
        _settle(rx)
        for _ in range(20):
            rx.send(can.Message(arbitration_id=0x050, data=bytes(8), is_extended_id=False))
        assert rx.tx_dropped == 0
        tx.send(can.Message(arbitration_id=0x333, data=b"x" * 8, is_extended_id=False))
        assert [f.arbitration_id for f in _drain_until(rx, 1)] == [0x333]
        assert tx.drain(100) == []
    finally:
        rx.shutdown()
        tx.shutdown()


def test_frames_from_another_process_all_arrive_and_none_is_invented(base):
    ch = _ch()
    rx = LocalCanBus(ch, dir=base)
    n = 3000
    code = textwrap.dedent(f"""
        import can
        from device.localbus import LocalCanBus
        b = LocalCanBus({ch!r}, dir={base!r}, receive=False)
        for k in range(0, {n}, 50):
            b.send_many([can.Message(arbitration_id=0x400 + (i % 256), data=i.to_bytes(8, "little"),
                                     is_extended_id=False) for i in range(k, k + 50)])
        print(b.tx_dropped)
        b.shutdown()
    """)
    try:
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        got = _drain_until(rx, n, 30)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0 and out.strip() == "0"
        assert [int.from_bytes(f.data, "little") for f in got] == list(range(n))
        assert rx.drain(100) == []
        time.sleep(0.05)
        rx.drain(100)  # reads the end of the connection
        assert rx.peer_count == 0 and rx.peers_lost == 1
    finally:
        rx.shutdown()


def _drain_all(bus: LocalCanBus) -> int:
    """Frames `bus` can read now, read to the end (a drain that finds nothing: its sockets are empty, or
    hold only part of a record). No clock involved: for frames sent by this process, whose sends have
    returned, every byte is already in the receiving socket."""
    n = 0
    while True:
        got = bus.drain(1 << 20)
        if not got:
            return n
        n += len(got)


def test_a_full_peer_loses_frames_without_blocking_or_raising(base):
    ch = _ch()
    slow, fast = LocalCanBus(ch, dir=base), LocalCanBus(ch, dir=base)
    try:
        _settle(slow, fast)
        assert fast.peer_count == 1 and all(not p.sock.getblocking() for p in fast._peers)
        msg = can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False)
        box: dict = {}

        def flood() -> None:
            try:
                for _ in range(1000):
                    fast.send_many([msg] * 500)  # 500 000 frames (12 MB); `slow` never reads
            except BaseException as exc:  # noqa: BLE001 - reported below
                box["error"] = exc
            box["done"] = True

        th = threading.Thread(target=flood, daemon=True)
        th.start()
        th.join(600)  # a blocking send would never return (slow never reads): only a hang guard
        assert box.get("done") and "error" not in box, box
        assert fast.tx_dropped > 0
        got = _drain_all(slow)
        assert 0 < got < 500_000
        fast.send(msg)  # completes a record left half-written (if any), then this one
        got += _drain_all(slow)
        assert got + fast.tx_dropped == 500_001  # every frame either arrived whole or is counted lost
        assert all(not p.buf for p in slow._peers)  # nothing left half-received
    finally:
        slow.shutdown()
        fast.shutdown()


def test_a_killed_nodes_socket_file_is_removed_by_the_next_join(base):
    ch = _ch()
    d = channel_dir(ch, base)
    d.mkdir(parents=True)
    stale = d / "00000000000000000001-1-0000.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # bound, never listening: what SIGKILL leaves behind
    b = LocalCanBus(ch, dir=base)
    try:
        assert not stale.exists() and b.peer_count == 0
    finally:
        b.shutdown()


def test_bad_channel_names_and_unsupported_options_are_clear_errors(base):
    for bad in ("", "a/b", "../x", "x" * 65, 3):
        with pytest.raises(LocalBusError, match="afo-local channel"):
            LocalCanBus(bad, dir=base)
    with pytest.raises(LocalBusError, match="receive_own_messages"):
        LocalCanBus(_ch(), dir=base, receive_own_messages=True)
    b = LocalCanBus(_ch(), dir=base)
    b.shutdown()
    with pytest.raises(can.CanOperationError):
        b.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    with pytest.raises(can.CanOperationError):
        b.drain(1)


def test_the_device_opens_it_from_its_config(base, monkeypatch):
    from device.config import config_from_dict
    from device.loop import open_bus

    monkeypatch.setenv("AFO_LOCALBUS_DIR", base)
    ch = _ch()
    cfg = config_from_dict({"bus": {"interface": "afo-local", "channel": ch}}, ROOT / "device")
    dev = open_bus(cfg)
    other = LocalCanBus(ch)
    try:
        assert isinstance(dev, LocalCanBus) and Path(base) in channel_dir(ch).parents
        _settle(dev)
        other.send(can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False))
        assert [f.arbitration_id for f in _drain_until(dev, 1)] == [0x101]
    finally:
        dev.shutdown()
        other.shutdown()
    assert os.environ["AFO_LOCALBUS_DIR"] == base
