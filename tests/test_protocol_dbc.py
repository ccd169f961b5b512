"""The DBC file implements INTERFACES.md section 1, and our parser agrees with cantools on it."""

from __future__ import annotations

import math

import cantools
import pytest

from device.protocol import DEFAULT_DBC, DbcError, load_contract, load_dbc, parse_dbc

# INTERFACES.md section 1: id -> (name, sender, payload signals (name, start, length, signed, factor))
SPEC = {
    0x050: ("PC_CONTROL", "PC", [("Enable", 24, 1, False, 1), ("EStop", 25, 1, False, 1),
                                  ("ResetFault", 26, 1, False, 1)]),
    0x060: ("MCU_STATUS", "MCU", [("McuState", 24, 4, False, 1), ("FaultFlags", 28, 8, False, 1),
                                   ("ResetCount", 36, 8, False, 1), ("UptimeMs", 44, 16, False, 1)]),
    0x090: ("ACT_COMMAND", "PC", [("Command", 24, 16, False, 1 / 65535), ("Valve", 40, 1, False, 1)]),
    0x101: ("ENCODER", "MCU", [("EncCount", 24, 16, True, 2 * math.pi / 16384)]),
    0x102: ("LOADCELL", "MCU", [("LcCode", 24, 24, True, 0.0001)]),
    0x103: ("FT_CUFF", "MCU", [("FxCode", 24, 14, True, 0.1), ("FyCode", 38, 14, True, 0.1),
                                ("MzCode", 52, 12, True, 0.02)]),
    0x104: ("FSR_RIGHT", "MCU", [("HeelCode", 24, 12, False, 1), ("ForeCode", 36, 12, False, 1)]),
    0x105: ("FSR_LEFT", "MCU", [("HeelCode", 24, 12, False, 1), ("ForeCode", 36, 12, False, 1)]),
    0x180: ("PC_HEARTBEAT", "PC", [("PcState", 24, 4, False, 1), ("UptimeMs", 28, 16, False, 1)]),
}
HEADER = [("CRC", 0, 8, False, 1), ("Counter", 8, 4, False, 1), ("SampleId", 12, 12, False, 1)]


def test_dbc_matches_interfaces_section_1():
    db = load_dbc(DEFAULT_DBC)
    assert set(db.nodes) == {"MCU", "PC"}
    assert {f.frame_id for f in db.frames} == set(SPEC)
    for f in db.frames:
        name, sender, payload = SPEC[f.frame_id]
        assert (f.name, f.sender, f.length) == (name, sender, 8)
        got = [(s.name, s.start, s.length, s.signed) for s in f.signals]
        assert got == [(n, st, ln, sg) for n, st, ln, sg, _ in HEADER + payload]
        for s, (*_, factor) in zip(f.signals, HEADER + payload):
            assert s.factor == pytest.approx(factor, rel=1e-15)
            assert s.offset == 0
            assert s.comment, f"{f.name}.{s.name} has no comment"
            assert s.receivers == (("MCU",) if sender == "PC" else ("PC",))
        assert f.comment


def test_parser_agrees_with_cantools():
    ours = load_dbc(DEFAULT_DBC)
    ref = cantools.database.load_file(str(DEFAULT_DBC))
    assert len(ref.messages) == len(ours.frames)
    for f in ours.frames:
        m = ref.get_message_by_frame_id(f.frame_id)
        assert (m.name, m.length, m.senders, m.comment, m.cycle_time) == (
            f.name, f.length, [f.sender], f.comment, f.cycle_time_ms)
        assert [s.name for s in m.signals] == [s.name for s in f.signals]
        for s in f.signals:
            r = m.get_signal_by_name(s.name)
            assert r.byte_order == "little_endian"
            assert (r.start, r.length, r.is_signed, r.scale, r.offset, r.minimum, r.maximum) == (
                s.start, s.length, s.signed, s.factor, s.offset, s.minimum, s.maximum)
            assert (r.unit or "") == s.unit
            assert r.comment == s.comment
            assert sorted(r.receivers) == sorted(s.receivers)
            assert {int(k): str(v) for k, v in (r.choices or {}).items()} == s.choices


def test_frame_ids_and_names():
    db = load_contract()
    for fid, (name, _, _) in SPEC.items():
        assert db.frame_id(name) == fid
        assert db.frame_name(fid) == name
        assert db.frame(fid).name == name


_MIN = 'BO_ 257 ENCODER: 8 MCU\n SG_ CRC : 0|8@1+ (1,0) [0|255] "" PC\n SG_ Counter : 8|4@1+ (1,0) [0|15] "" PC\n' \
       ' SG_ SampleId : 12|12@1+ (1,0) [0|4095] "" PC\n'


@pytest.mark.parametrize(
    "text, needle",
    [
        (_MIN + ' SG_ X : 24|16@0- (1,0) [0|0] "" PC\n', "Intel"),
        (_MIN + ' SG_ X m1 : 24|16@1- (1,0) [0|0] "" PC\n', "multiplexing"),
        (_MIN + ' SG_ X : 60|16@1- (1,0) [0|0] "" PC\n', "does not fit"),
        (_MIN + ' SG_ X : 20|8@1+ (1,0) [0|0] "" PC\n', "overlaps"),
        (_MIN + ' SG_ X : 24|8@1+ (abc,0) [0|0] "" PC\n', "factor"),
        (_MIN + ' SG_ X : 24|8@1+ (0,0) [0|0] "" PC\n', "factor must not be 0"),
        (_MIN + ' SG_ X 24|8@1+ (1,0) [0|0] "" PC\n', "cannot parse signal"),
        ('BO_ 2147483905 EXT: 8 MCU\n', "11-bit"),
        (_MIN + "\n" + _MIN.replace("ENCODER", "OTHER"), "already used"),
        ('BU_: A B\n', "no frames"),
        (' SG_ X : 24|8@1+ (1,0) [0|0] "" PC\n', "outside a BO_"),
    ],
)
def test_parser_errors_name_the_problem(text, needle):
    with pytest.raises(DbcError, match=needle):
        parse_dbc(text)


def test_contract_rejects_frames_without_e2e_header(tmp_path):
    p = tmp_path / "bad.dbc"
    p.write_text('BO_ 257 ENCODER: 8 MCU\n SG_ EncCount : 24|16@1- (1,0) [0|0] "" PC\n')
    with pytest.raises(DbcError, match="E2E header signal CRC"):
        load_contract(p)
    p.write_text(_MIN.replace(": 8 MCU", ": 6 MCU").replace("12|12", "12|12"))
    with pytest.raises(DbcError, match="8-byte"):
        load_contract(p)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(DbcError, match="cannot read DBC file"):
        load_dbc(tmp_path / "nope.dbc")


def test_device_codec_logger_and_sensors_import_no_heavy_or_dev_modules():
    import json
    import subprocess
    import sys

    code = ("import sys, json, device.protocol, device.logging, device.sensors; device.protocol.load_contract(); "
            "print(json.dumps([m for m in ('torch', 'mujoco', 'cantools', 'hypothesis') if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert json.loads(out.stdout) == []
