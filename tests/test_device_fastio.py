"""The afo-local bus's fast paths for the control loop: `LocalCanBus.drain_records` (the wire records handed
to the fused step kernel instead of a tuple per frame) and `LocalCanBus.plain_sender` (a command frame
written by one compiled call, `device.step_kernel.record_sender`). Each must deliver exactly what the
plain `drain` / `send` deliver: same frames, same order, nothing lost or invented, the same drop rules."""

from __future__ import annotations

import random
import shutil
import tempfile
import uuid

import can
import pytest

from device import step_kernel
from device.localbus import LocalCanBus

needs_step = pytest.mark.skipif(not step_kernel.available(),
                                reason=f"fused step kernel unavailable: {step_kernel.unavailable_reason()}")


@pytest.fixture()
def base():
    d = tempfile.mkdtemp(prefix="lb")  # short: unix socket paths are limited to 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _pair(base: str) -> tuple[LocalCanBus, LocalCanBus]:
    ch = f"f{uuid.uuid4().hex[:8]}"
    rx = LocalCanBus(ch, dir=base)
    tx = LocalCanBus(ch, dir=base)
    assert rx.drain(10) == [] and tx.drain(10) == []  # HELLOs read
    return rx, tx


def _msgs(rng: random.Random, n: int, odd: bool) -> list[can.Message]:
    out = []
    for _ in range(n):
        if odd and rng.random() < 0.2:
            kind = rng.randrange(3)
            if kind == 0:
                out.append(can.Message(arbitration_id=rng.randrange(1 << 29), data=rng.randbytes(8), is_extended_id=True))
            elif kind == 1:
                out.append(can.Message(arbitration_id=0, is_error_frame=True, data=b""))
            else:
                out.append(can.Message(arbitration_id=rng.randrange(2048), data=rng.randbytes(rng.randrange(8)),
                                       is_extended_id=False))
        else:
            out.append(can.Message(arbitration_id=rng.randrange(2048), data=rng.randbytes(8), is_extended_id=False))
    return out


def _key(f) -> tuple:
    return (f.arbitration_id, bytes(f.data), f.is_extended_id, f.is_error_frame, f.is_remote_frame, f.dlc)


@pytest.mark.parametrize("odd", [False, True], ids=["plain", "with-odd-frames"])
def test_drain_records_gives_what_drain_gives(base, odd):
    rng = random.Random(7 + odd)
    a_rx, a_tx = _pair(base)
    b_rx, b_tx = _pair(base)
    try:
        for _ in range(60):
            batch = _msgs(rng, rng.randrange(0, 12), odd)
            for m in batch:
                a_tx.send(m)
                b_tx.send(m)
            want = [_key(f) for f in a_rx.drain(256)]
            got = b_rx.drain_records(256)
            if got is None:  # not all plain: parsed into the pending queue for the next drain
                assert odd
                frames = b_rx.drain(256)
            else:
                blob, n = got
                assert len(blob) == 24 * n
                frames = b_rx.frames_of(blob)
            assert [_key(f) for f in frames] == want == [_key(m) for m in batch]
        # more than max_frames: the rest is kept, in order
        batch = _msgs(rng, 30, False)
        for m in batch:
            b_tx.send(m)
        assert b_rx.drain_records(10) is None
        assert [_key(f) for f in b_rx.drain(10) + b_rx.drain(100)] == [_key(m) for m in batch]
    finally:
        for bus in (a_rx, a_tx, b_rx, b_tx):
            bus.shutdown()


@needs_step
def test_the_plain_sender_delivers_what_send_delivers(base):
    rng = random.Random(3)
    rx, tx = _pair(base)
    other = LocalCanBus(rx._dir.name, dir=base)  # a third node: both peers get every frame
    try:
        rx.drain(10)
        tx.drain(10)
        assert len(tx._senders) == 2
        send = tx.plain_sender(step_kernel.record_sender())
        sent = []
        for _ in range(500):
            arb, data = rng.randrange(2048), rng.randbytes(8)
            if rng.random() < 0.5:
                send(arb, data)
            else:
                tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            sent.append((arb, data, False, False, False, 8))
        for node in (rx, other):
            got = []
            while True:
                fr = node.drain(1 << 20)
                if not fr:
                    break
                got += [_key(f) for f in fr]
            assert got == sent
        assert tx.tx_dropped == 0
        with pytest.raises(TypeError):
            send(0x90, b"short")
    finally:
        for bus in (rx, tx, other):
            bus.shutdown()


@needs_step
def test_the_plain_sender_loses_frames_to_a_full_peer_and_drops_a_gone_one_without_raising(base):
    rx, tx = _pair(base)
    try:
        send = tx.plain_sender(step_kernel.record_sender())
        n = 0
        while tx.tx_dropped == 0 and n < 2_000_000:  # nobody reads rx: its buffers fill up
            send(0x101, bytes(8))
            n += 1
        assert tx.tx_dropped >= 1
        assert all(not p.out for p in tx._senders) or tx._send_fds is None
        received = 0
        while True:
            fr = rx.drain(1 << 20)
            if not fr:
                break
            received += len(fr)
        assert received + tx.tx_dropped == n  # every frame either arrived whole or was counted as lost
        rx.shutdown()
        for _ in range(5):  # the peer went away: dropped, never raised
            send(0x101, bytes(8))
        assert tx.peer_count == 0
    finally:
        rx.shutdown()
        tx.shutdown()


@needs_step
def test_the_controller_on_afo_local_uses_both_fast_paths_and_runs(base, tmp_path):
    from device.config import config_from_dict
    from device.loop import build_controller
    from device.protocol import load_contract
    from device.scripted_mcu import ScriptedMcu

    ch = f"c{uuid.uuid4().hex[:8]}"
    cfg = config_from_dict({"bus": {"interface": "afo-local", "channel": ch, "kwargs": {"dir": base}}},
                           str(step_kernel.Path(step_kernel.__file__).parent))
    ctl = build_controller(cfg)
    mcu_bus = LocalCanBus(ch, dir=base)
    try:
        assert ctl.step_backend == "c" and ctl._drain_records is not None and ctl._send_plain is not None
        mcu = ScriptedMcu(mcu_bus)
        codec = load_contract()
        acts = 0
        for k in range(400):
            mcu.step(k * 0.002)
            ctl.step(10**10 + k * 2_000_000)
        for f in mcu_bus.drain(1 << 20):
            if f.arbitration_id == codec.frame_id("ACT_COMMAND"):
                codec.decode(f.arbitration_id, f.data)  # CRC and layout intact
                acts += 1
        assert ctl.safety.state.name == "RUNNING", ctl.safety.reason
        assert ctl.samples > 300 and ctl.frames_sent >= 400 and acts > 0
    finally:
        ctl.bus.shutdown()
        mcu_bus.shutdown()
