"""The codec over a real python-can virtual bus: MCU-side encode, PC-side decode and counter checks."""

from __future__ import annotations

import can
import pytest

from device.protocol import BadCrc, CounterChecker, load_contract

DB = load_contract()
STEP = DB.frame("ENCODER").signal("EncCount").factor


@pytest.fixture
def buses():
    mcu = can.Bus(interface="virtual", channel="afo-test-protocol", receive_own_messages=False)
    pc = can.Bus(interface="virtual", channel="afo-test-protocol", receive_own_messages=False)
    yield mcu, pc
    mcu.shutdown()
    pc.shutdown()


def test_sensor_samples_over_virtual_bus(buses):
    mcu, pc = buses
    checker = CounterChecker()
    sent = []
    for k in range(40):
        if k == 25:  # the MCU "loses" one transmission of ENCODER (counter still advances)
            continue
        data = DB.encode_raw("ENCODER", {"EncCount": k * 10 - 200}, counter=k % 16, sample_id=(4090 + k) % 4096)
        mcu.send(can.Message(arbitration_id=DB.frame_id("ENCODER"), data=data, is_extended_id=False))
        sent.append(k)
    corrupt = bytearray(DB.encode_raw("FSR_RIGHT", {"HeelCode": 1, "ForeCode": 2}, 0, 0))
    corrupt[5] ^= 0x10
    mcu.send(can.Message(arbitration_id=DB.frame_id("FSR_RIGHT"), data=corrupt, is_extended_id=False))

    verdicts, ids = [], []
    for _ in sent:
        msg = pc.recv(timeout=1.0)
        assert msg is not None and msg.dlc == 8
        dec = DB.decode(msg.arbitration_id, msg.data)  # bytearray straight from python-can
        ids.append(dec.sample_id)
        verdicts.append(checker.check(msg.arbitration_id, dec.counter))
        k = (dec.sample_id - 4090) % 4096  # which transmission this was
        assert dec.signals["EncCount"] == pytest.approx((k * 10 - 200) * STEP)
    assert [v.kind for v in verdicts].count("jumped") == 1
    assert verdicts[25].lost == 1 and all(v.ok for i, v in enumerate(verdicts) if i != 25)
    assert ids[0] == 4090 and ids[6] == 0  # sample id wraps mod 4096
    bad = pc.recv(timeout=1.0)
    with pytest.raises(BadCrc):
        DB.decode(bad.arbitration_id, bad.data)


def test_pc_commands_over_virtual_bus(buses):
    mcu, pc = buses
    pc.send(can.Message(arbitration_id=0x090, is_extended_id=False,
                        data=DB.encode("ACT_COMMAND", {"Command": 0.75, "Valve": 1}, counter=9, sample_id=321)))
    pc.send(can.Message(arbitration_id=0x050, is_extended_id=False,
                        data=DB.encode("PC_CONTROL", {"Enable": 0, "EStop": 1, "ResetFault": 0}, 2, 321)))
    act = DB.decode(*_recv(mcu))
    ctl = DB.decode(*_recv(mcu))
    assert act.name == "ACT_COMMAND" and act.signals["Command"] == pytest.approx(0.75, abs=1 / 65535)
    assert (act.counter, act.sample_id, act.signals["Valve"]) == (9, 321, 1)
    assert ctl.signals == {"Enable": 0, "EStop": 1, "ResetFault": 0}


def _recv(bus):
    msg = bus.recv(timeout=1.0)
    assert msg is not None
    return msg.arbitration_id, msg.data
