"""E2E protection: CRC-8/SAE-J1850 with the data id, alive counters, lengths; decoder fuzz."""

from __future__ import annotations

import itertools

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device.protocol import (
    DEFAULT_DBC,
    JUMPED,
    OK,
    REPEATED,
    BadCrc,
    BadLength,
    CounterChecker,
    Decoded,
    FrameError,
    crc8_sae_j1850,
    frame_crc,
    load_contract,
)
from device.protocol.crc import build_e2e_tables

DB = load_contract()
REF = cantools.database.load_file(str(DEFAULT_DBC))
IDS = [f.frame_id for f in DB.frames]
TABLES = build_e2e_tables()


def _bitwise_crc(data: bytes) -> int:
    """Independent bit-at-a-time CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF)."""
    r = 0xFF
    for b in data:
        r ^= b
        for _ in range(8):
            r = ((r << 1) ^ 0x1D) & 0xFF if r & 0x80 else (r << 1) & 0xFF
    return r ^ 0xFF


def test_crc_catalogue_check_values():
    assert crc8_sae_j1850(b"123456789") == 0x4B  # catalogue check value of CRC-8/SAE-J1850
    assert crc8_sae_j1850(b"") == 0x00


@given(st.integers(0, 0x7FF), st.binary(min_size=8, max_size=8))
@settings(max_examples=300, deadline=None)
def test_frame_crc_covers_id_and_bytes_1_to_7(fid, data):
    expected = _bitwise_crc(bytes([fid & 0xFF, fid >> 8]) + data[1:])
    assert frame_crc(fid, data) == expected
    t = TABLES
    w12, w34, w56 = (int.from_bytes(data[i:i + 2], "little") for i in (1, 3, 5))
    assert t.constant(fid) ^ t.w12[w12] ^ t.w34[w34] ^ t.w56[w56] ^ t.b7[data[7]] == expected


def _valid(name, counter=5, sample_id=1234):
    spec = DB.frame(name)
    codes = {s.name: s.raw_max // 3 for s in spec.signals if s.name not in ("CRC", "Counter", "SampleId")}
    return DB.encode_raw(name, codes, counter, sample_id)


@pytest.mark.parametrize("name", [f.name for f in DB.frames])
def test_every_single_and_double_bit_flip_is_detected(name):
    fid = DB.frame_id(name)
    data = _valid(name)
    DB.decode(fid, data)  # the clean frame decodes
    for nbits in (1, 2):
        for bits in itertools.combinations(range(64), nbits):
            v = int.from_bytes(data, "little")
            for b in bits:
                v ^= 1 << b
            with pytest.raises(BadCrc):
                DB.decode(fid, v.to_bytes(8, "little"))


def test_frame_sent_under_another_id_is_detected():
    # The CRC is affine: a frame under id B instead of A always differs by K_A ^ K_B, so distinct
    # constants mean no payload of one id ever passes the CRC of another.
    t = TABLES
    assert len({t.constant(i) for i in IDS}) == len(IDS)
    for a, b in itertools.permutations(IDS, 2):
        with pytest.raises(BadCrc):
            DB.decode(b, _valid(DB.frame_name(a)))


@pytest.mark.parametrize("n", [0, 1, 7, 9, 64])
def test_bad_lengths(n):
    with pytest.raises(BadLength, match=f"got {n}"):
        DB.decode(0x101, bytes(n))


@pytest.mark.parametrize("data", [None, "abcdefgh", 12345678, [0] * 8, 3.5])
def test_non_bytes_data(data):
    with pytest.raises(BadLength):
        DB.decode(0x101, data)


def test_bytes_like_inputs_decode():
    data = _valid("LOADCELL")
    for d in (data, bytearray(data), memoryview(data)):
        assert DB.decode(0x102, d).sample_id == 1234


@given(st.one_of(st.sampled_from(IDS), st.integers(-10, 0x900)), st.binary(min_size=0, max_size=16))
@settings(max_examples=2000, deadline=None)
def test_fuzz_random_bytes_only_raise_frame_error(fid, data):
    try:
        msg = DB.decode(fid, data)
    except FrameError:
        return
    except Exception as e:  # pragma: no cover - the point of the test
        pytest.fail(f"decode raised {type(e).__name__}: {e}")
    assert isinstance(msg, Decoded) and len(data) == 8 and fid in IDS


@given(st.sampled_from(IDS), st.binary(min_size=8, max_size=8))
@settings(max_examples=1000, deadline=None)
def test_fuzz_random_payload_with_valid_crc_matches_cantools(fid, data):
    data = bytes([frame_crc(fid, data)]) + data[1:]
    msg = DB.decode(fid, data)
    ref = REF.decode_message(fid, data, decode_choices=False)
    assert (msg.counter, msg.sample_id) == (ref.pop("Counter"), ref.pop("SampleId"))
    ref.pop("CRC")
    assert msg.signals == ref


def test_counter_checker_classifies():
    cc = CounterChecker()
    assert cc.check(0x101, 7) is OK  # first seen
    assert cc.check(0x101, 8) is OK
    assert cc.check(0x101, 8) is REPEATED
    assert cc.check(0x101, 9) is OK  # repeat does not move the reference
    v = cc.check(0x101, 12)
    assert v is JUMPED[2] and v.kind == "jumped" and v.lost == 2 and not v.ok
    assert cc.check(0x102, 3) is OK  # ids are independent
    assert cc.check(0x101, 13) is OK
    for c in [14, 15, 0, 1]:  # wraps mod 16
        assert cc.check(0x101, c) is OK
    assert cc.check(0x101, 0) is JUMPED[14]
    st101 = cc.stats[0x101]
    assert (st101.ok, st101.repeated, st101.jumped, st101.lost) == (8, 1, 2, 16)
    cc.reset(0x101)
    assert cc.check(0x101, 9) is OK
    cc.reset()
    assert cc.check(0x102, 0) is OK


@given(st.lists(st.integers(1, 15), min_size=1, max_size=60), st.integers(0, 15))
@settings(max_examples=200, deadline=None)
def test_counter_checker_counts_lost_frames(steps, start):
    """Transmitted sequence with gaps: lost frames reported equal the frames actually skipped."""
    cc = CounterChecker()
    cc.check(0x60, start)
    c = start
    for step in steps:
        c = (c + step) % 16
        v = cc.check(0x60, c)
        assert v.lost == step - 1
        assert v.kind == ("ok" if step == 1 else "jumped")
    assert cc.stats[0x60].lost == sum(s - 1 for s in steps)
