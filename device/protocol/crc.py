"""CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, no reflection) and the E2E tables.

The frame CRC covers ``[id & 0xFF, id >> 8, byte1 .. byte7]`` (the frame id is the E2E data id).
Because a CRC with fixed length is affine in its input, the CRC of a frame is a per-id constant
XOR one table lookup per input chunk; `E2eTables` precomputes 16-bit tables for that.
"""

from __future__ import annotations

from dataclasses import dataclass

POLY = 0x1D
INIT = 0xFF
XOROUT = 0xFF
#: Bytes covered by the frame CRC: 2 bytes of data id + payload bytes 1..7.
CRC_INPUT_LEN = 9


def _byte_table() -> tuple[int, ...]:
    table = []
    for b in range(256):
        r = b
        for _ in range(8):
            r = ((r << 1) ^ POLY) & 0xFF if r & 0x80 else (r << 1) & 0xFF
        table.append(r)
    return tuple(table)


BYTE_TABLE = _byte_table()


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """Reference CRC-8/SAE-J1850 of ``data`` (table driven, byte at a time). Check: b"123456789" -> 0x4B."""
    r = INIT
    t = BYTE_TABLE
    for b in bytes(data):
        r = t[r ^ b]
    return r ^ XOROUT


def frame_crc(frame_id: int, data: bytes | bytearray | memoryview) -> int:
    """E2E CRC of an 8-byte frame: CRC-8/SAE-J1850 over id low byte, id high byte, data[1:8]."""
    return crc8_sae_j1850(bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF)) + bytes(data)[1:8])


def _position_table(position: int) -> bytes:
    """g(b) = crc(e_position(b)) ^ crc(0): contribution of byte value b at `position` of the 9-byte input."""
    zero = bytes(CRC_INPUT_LEN)
    base = crc8_sae_j1850(zero)
    out = bytearray(256)
    for b in range(256):
        msg = bytearray(CRC_INPUT_LEN)
        msg[position] = b
        out[b] = crc8_sae_j1850(msg) ^ base
    return bytes(out)


def _pair_table(lo: bytes, hi: bytes) -> bytes:
    """16-bit table for a little-endian word whose low byte sits where `lo` applies, high byte `hi`."""
    return bytes(lo[w & 0xFF] ^ hi[w >> 8] for w in range(65536))


@dataclass(frozen=True)
class E2eTables:
    """Tables for the CRC of an 8-byte frame read as ``<B H H H B`` (crc, w12, w34, w56, b7).

    ``crc = constant(id) ^ w12[w12] ^ w34[w34] ^ w56[w56] ^ b7[b7]``. Signed chunks work too:
    a negative index -x reads entry 65536 - x (or 256 - x), i.e. the two's-complement pattern.
    """

    w12: bytes
    w34: bytes
    w56: bytes
    b7: bytes
    zero_crc: int
    id_lo: bytes
    id_hi: bytes

    def constant(self, frame_id: int) -> int:
        """Part of the CRC fixed by the frame id (and init/xorout)."""
        return self.zero_crc ^ self.id_lo[frame_id & 0xFF] ^ self.id_hi[(frame_id >> 8) & 0xFF]


def build_e2e_tables() -> E2eTables:
    """Precompute the positional tables (about 0.1 s, once at start-up)."""
    pos = [_position_table(i) for i in range(CRC_INPUT_LEN)]
    # input position 0,1: id bytes; 2..8: frame bytes 1..7
    return E2eTables(
        w12=_pair_table(pos[2], pos[3]),
        w34=_pair_table(pos[4], pos[5]),
        w56=_pair_table(pos[6], pos[7]),
        b7=pos[8],
        zero_crc=crc8_sae_j1850(bytes(CRC_INPUT_LEN)),
        id_lo=pos[0],
        id_hi=pos[1],
    )
