"""Codec round trips against cantools on random values, for every frame; encode errors."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from device.protocol import (
    DEFAULT_DBC,
    BadSignal,
    Decoded,
    FrameError,
    RangeError,
    UnknownId,
    frame_crc,
    load_contract,
)

DB = load_contract()
REF = cantools.database.load_file(str(DEFAULT_DBC))
FRAMES = [f.name for f in DB.frames]
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def payload(name):
    return DB.frame(name).payload


def raw_codes(name):
    return st.fixed_dictionaries({s.name: st.integers(*s.encode_limits) for s in payload(name)})


def si_values(name):
    return st.fixed_dictionaries(
        {s.name: st.floats(s.minimum, s.maximum, allow_nan=False, allow_infinity=False) for s in payload(name)}
    )


counters = st.integers(0, 15)
sample_ids = st.integers(0, 4095)


def cantools_encode(name, si, counter, sample_id):
    """cantools bytes for the same values, with the E2E CRC filled by our reference CRC."""
    m = REF.get_message_by_name(name)
    data = bytearray(m.encode({"CRC": 0, "Counter": counter, "SampleId": sample_id, **si}))
    data[0] = frame_crc(m.frame_id, data)
    return bytes(data)


@pytest.mark.parametrize("name", FRAMES)
def test_raw_round_trip_vs_cantools(name):
    @SETTINGS
    @given(raw_codes(name), counters, sample_ids)
    def check(codes, counter, sample_id):
        data = DB.encode_raw(name, codes, counter=counter, sample_id=sample_id)
        assert isinstance(data, bytes) and len(data) == 8
        ref = REF.decode_message(name, data, decode_choices=False, scaling=False)
        assert ref == {"CRC": frame_crc(DB.frame_id(name), data), "Counter": counter, "SampleId": sample_id,
                       **codes}
        msg = DB.decode(DB.frame_id(name), data)
        ref_si = REF.decode_message(name, data, decode_choices=False)
        assert msg == Decoded(name, counter, sample_id, {k: ref_si[k] for k in codes})
        # SI -> bytes again, ours and cantools
        assert DB.encode(name, msg.signals, counter=counter, sample_id=sample_id) == data
        assert cantools_encode(name, msg.signals, counter, sample_id) == data

    check()


@pytest.mark.parametrize("name", FRAMES)
def test_si_encode_vs_cantools(name):
    @SETTINGS
    @given(si_values(name), counters, sample_ids)
    def check(si, counter, sample_id):
        ours = DB.encode(name, si, counter, sample_id)
        assert ours == cantools_encode(name, si, counter, sample_id)
        decoded = DB.decode(DB.frame_id(name), ours).signals
        for s in payload(name):  # quantisation error at most half a step
            assert abs(decoded[s.name] - si[s.name]) <= abs(s.factor) / 2 * (1 + 1e-9)

    check()


def test_interfaces_example():
    data = DB.encode("ENCODER", {"EncCount": 0.12}, counter=3, sample_id=17)
    msg = DB.decode(0x101, data)
    assert (msg.name, msg.counter, msg.sample_id) == ("ENCODER", 3, 17)
    assert msg.signals["EncCount"] == pytest.approx(0.12, abs=math.pi / 16384)
    assert DB.frame_id("ENCODER") == 0x101


def test_command_full_scale_and_decoder_closure():
    data = DB.encode("ACT_COMMAND", {"Command": 1.0, "Valve": 1}, counter=15, sample_id=4095)
    assert data[3:5] == b"\xff\xff"
    msg = DB.decoder("ACT_COMMAND")(data)
    assert msg.signals == {"Command": 1.0, "Valve": 1}
    assert DB.encoder("ACT_COMMAND")({"Command": 0.0, "Valve": 0}) == DB.encode(
        "ACT_COMMAND", {"Command": 0.0, "Valve": 0})


@pytest.mark.parametrize(
    "name, signals, err, needle",
    [
        ("ACT_COMMAND", {"Command": 1.01, "Valve": 1}, RangeError, r"Command: 1.01 1 outside \[0, 1\]"),
        ("ACT_COMMAND", {"Command": -0.01, "Valve": 1}, RangeError, "clamp it"),
        ("ENCODER", {"EncCount": 13.0}, RangeError, "EncCount"),
        ("FT_CUFF", {"FxCode": 0, "FyCode": 0, "MzCode": 41.0}, RangeError, "MzCode"),
        ("ACT_COMMAND", {"Command": float("nan"), "Valve": 1}, BadSignal, "finite number"),
        ("ACT_COMMAND", {"Command": float("inf"), "Valve": 1}, BadSignal, "finite number"),
        ("ACT_COMMAND", {"Command": "0.5", "Valve": 1}, BadSignal, "finite number"),
        ("ACT_COMMAND", {"Command": 0.5}, BadSignal, r"missing signals \['Valve'\]"),
        ("ACT_COMMAND", {"Command": 0.5, "Valve": 1, "Valv": 0}, BadSignal, r"unknown signals \['Valv'\]"),
        ("ACT_COMMAND", [0.5, 1], BadSignal, "must be a dict"),
    ],
)
def test_encode_errors(name, signals, err, needle):
    with pytest.raises(err, match=needle):
        DB.encode(name, signals)


@pytest.mark.parametrize("counter, sample_id", [(16, 0), (-1, 0), (0, 4096), (0, -1), (1.0, 0), (0, None)])
def test_encode_header_range(counter, sample_id):
    with pytest.raises(RangeError, match="% 16 and % 4096"):
        DB.encode("ENCODER", {"EncCount": 0.0}, counter=counter, sample_id=sample_id)


def test_encode_raw_errors():
    with pytest.raises(RangeError, match="raw code 4096 outside"):
        DB.encode_raw("FSR_RIGHT", {"HeelCode": 4096, "ForeCode": 0})
    with pytest.raises(BadSignal, match="integer raw code"):
        DB.encode_raw("FSR_RIGHT", {"HeelCode": 1.5, "ForeCode": 0})


def test_unknown_names_and_ids():
    with pytest.raises(UnknownId, match="no frame named 'ENCODR'"):
        DB.encode("ENCODR", {})
    with pytest.raises(UnknownId, match="0x7ff"):
        DB.decode(0x7FF, bytes(8))
    with pytest.raises(UnknownId):
        DB.frame_id("nope")
    for bad in (None, "ENCODER", [1], -1, 2**40, 0x101 | 0x80000000):
        with pytest.raises(UnknownId):
            DB.decode(bad, bytes(8))
    assert issubclass(UnknownId, FrameError)


SYNTHETIC = """
BU_: A B

BO_ 1536 MIXED: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ SampleId : 12|12@1+ (1,0) [0|4095] "" B
 SG_ Spans : 24|19@1- (0.5,-10) [-131082|131061.5] "m" B
 SG_ Flag : 43|1@1+ (1,0) [0|1] "" B
 SG_ Odd : 44|12@1+ (-0.25,3) [-1020.75|3] "" B
 SG_ Last : 56|8@1- (1,0) [-128|127] "" B

BO_ 1537 ALIGNED: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ SampleId : 12|12@1+ (1,0) [0|4095] "" B
 SG_ W1 : 24|16@1- (0.01,0) [-327.68|327.67] "" B
 SG_ W2 : 40|16@1+ (1,100) [100|65635] "" B
 SG_ B7 : 56|8@1+ (2,0) [0|510] "" B
"""


@pytest.mark.parametrize("name", ["MIXED", "ALIGNED"])
def test_generic_layouts_vs_cantools(tmp_path, name):
    """Chunk-spanning, offset, negative-factor and signed-8-bit-at-byte-7 signals compile correctly."""
    path = tmp_path / "synthetic.dbc"
    path.write_text(SYNTHETIC)
    db = load_contract(path)
    ref = cantools.database.load_file(str(path))
    frame = db.frame(name)

    @SETTINGS
    @given(st.fixed_dictionaries({s.name: st.integers(*s.encode_limits) for s in frame.payload}), counters,
           sample_ids)
    def check(codes, counter, sample_id):
        data = db.encode_raw(name, codes, counter, sample_id)
        got = ref.decode_message(name, data, scaling=False)
        assert got == {"CRC": frame_crc(frame.frame_id, data), "Counter": counter, "SampleId": sample_id, **codes}
        msg = db.decode(frame.frame_id, data)
        scaled = ref.decode_message(name, data)
        assert msg.signals == {k: scaled[k] for k in codes}
        assert db.encode(name, msg.signals, counter, sample_id) == data

    check()
    assert "unpack" in db.source(name)
