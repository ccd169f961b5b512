"""Compile a `FrameSpec` into fast encode/decode closures (generated once at start-up).

A frame is read with one ``struct.unpack('<BHHHB')``: CRC byte, the 16-bit header word (Counter in
bits 0-3, SampleId in bits 4-15) and three payload chunks (bytes 3-4, 5-6, 7); a chunk that one signed
signal fills exactly is read signed (``h``/``b``) and used as is. Each signal is
extracted from the chunks it spans with shifts and masks; the CRC is checked with the per-position
tables of `device.protocol.crc`. The generated Python source is kept on the result (``source``) so
the exact code that runs can be read and tested.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from device.protocol.crc import E2eTables
from device.protocol.dbc import FrameSpec, SignalSpec
from device.protocol.errors import BadCrc, BadLength, BadSignal, DbcError, RangeError

FRAME_LEN = 8
HEADER = (("CRC", 0, 8), ("Counter", 8, 4), ("SampleId", 12, 12))
HEADER_NAMES = frozenset(h[0] for h in HEADER)
PAYLOAD_START = 24
COUNTER_MAX = 15
SAMPLE_ID_MAX = 4095
# payload chunks: (first bit, number of bits, variable name, CRC table attribute)
_CHUNKS = ((24, 16, "a", "w34"), (40, 16, "b", "w56"), (56, 8, "d", "b7"))


class Decoded(NamedTuple):
    """A decoded frame: name, alive counter (0..15), sample id (0..4095), payload signals in SI."""

    name: str
    counter: int
    sample_id: int
    signals: dict[str, float]


@dataclass(frozen=True)
class CompiledFrame:
    """Closures for one frame. ``decode(data) -> Decoded``; ``encode(signals, counter, sample_id) -> bytes``;
    ``encode_args(v0, v1, ..., counter, sample_id)``: `encode` with the SI values as positional arguments
    in DBC payload order (no dict: the control loop encodes its command frames with it)."""

    spec: FrameSpec
    decode: Callable[[Any], Decoded]
    encode: Callable[..., bytes]
    encode_raw: Callable[..., bytes]
    source: str
    encode_args: Callable[..., bytes] = None  # type: ignore[assignment]


def check_header(spec: FrameSpec) -> None:
    """The contract's E2E header must open every frame; payload signals start at bit 24."""
    if spec.length != FRAME_LEN:
        raise DbcError(f"frame {spec.name}: length {spec.length}, the contract uses {FRAME_LEN}-byte frames")
    by_name = {s.name: s for s in spec.signals}
    for name, start, length in HEADER:
        s = by_name.get(name)
        if s is None or s.start != start or s.length != length or s.signed or s.factor != 1 or s.offset != 0:
            raise DbcError(f"frame {spec.name}: E2E header signal {name} must be {start}|{length}@1+ (1,0)")
    for s in spec.signals:
        if s.name not in HEADER_NAMES and s.start < PAYLOAD_START:
            raise DbcError(f"frame {spec.name}: payload signal {s.name} starts inside the E2E header (bit < 24)")


def _extract(s: SignalSpec, signed_chunks: set[str]) -> str:
    """Python expression for the raw value of `s` from the chunk variables."""
    end = s.start + s.length
    pieces = []
    for cstart, clen, var, _ in _CHUNKS:
        cend = cstart + clen
        lo, hi = max(s.start, cstart), min(end, cend)
        if lo >= hi:
            continue
        if var in signed_chunks:  # the signal is exactly this chunk, read signed by struct
            return var
        expr = var
        if lo > cstart:
            expr = f"({expr} >> {lo - cstart})"
        if hi < cend:
            expr = f"({expr} & {(1 << (hi - lo)) - 1})"
        if lo > s.start:
            expr = f"({expr} << {lo - s.start})"
        pieces.append(expr)
    raw = " | ".join(pieces) if len(pieces) > 1 else pieces[0]
    if s.signed:
        sb = 1 << (s.length - 1)
        raw = f"((({raw}) ^ {sb}) - {sb})"
    return raw


def _scaled(raw: str, i: int, s: SignalSpec) -> str:
    expr = raw
    if s.factor != 1:
        expr = f"{expr} * F{i}"
    if s.offset != 0:
        expr = f"{expr} + O{i}"
    return expr


def _gen_source(spec: FrameSpec) -> tuple[str, dict[str, Any]]:
    payload = [s for s in spec.signals if s.name not in HEADER_NAMES]
    signed_chunks = {
        var for cstart, clen, var, _ in _CHUNKS for s in payload
        if s.signed and s.start == cstart and s.length == clen
    }
    fmt = "<BH" + "".join(
        (("h" if clen == 16 else "b") if var in signed_chunks else ("H" if clen == 16 else "B"))
        for _, clen, var, _ in _CHUNKS
    )
    env: dict[str, Any] = {"FRAME": spec.name}
    for i, s in enumerate(payload):
        env[f"F{i}"] = s.factor
        env[f"O{i}"] = s.offset
        env[f"LO{i}"], env[f"HI{i}"] = s.encode_limits
    env["FMT"] = fmt
    n = len(payload)
    crc = "K ^ T12[w12] ^ TA[a] ^ TB[b] ^ TC[d]"
    lines = [
        "def decode(data):",
        "    try:",
        "        c, w12, a, b, d = unpack(data)",
        "    except (StructError, TypeError):",
        "        raise bad_length(FRAME, data) from None",
        f"    if {crc} != c:",
        "        raise bad_crc(FRAME, data)",
        "    return tuple_new(Decoded, (FRAME, w12 & 15, w12 >> 4, {"
        + ", ".join(f"{s.name!r}: {_scaled(_extract(s, signed_chunks), i, s)}" for i, s in enumerate(payload))
        + "}))",
        "",
    ]
    for raw_mode, positional in ((False, False), (True, False), (False, True)):
        fname = "encode_args" if positional else ("encode_raw" if raw_mode else "encode")
        args = "".join(f"v{i}, " for i in range(n))
        lines += [f"def {fname}({args if positional else 'signals, '}counter=0, sample_id=0):", "    try:"]
        for i, s in enumerate(payload):
            if not positional:
                lines.append(f"        v{i} = signals[{s.name!r}]")
            if raw_mode:
                lines.append(f"        r{i} = v{i}.__index__()")
            else:
                num = f"v{i} - O{i}" if s.offset != 0 else f"v{i}"
                lines.append(f"        r{i} = round(({num}) / F{i})" if s.factor != 1 else f"        r{i} = round({num})")
        sig = f"dict(zip(NAMES, ({args})))" if positional else "signals"
        if n == 0:
            lines.append("        pass")
        lines += [
            "    except Exception as e:",
            f"        raise signal_error(FRAME, NAMES, {sig}, e, {raw_mode}) from None",
        ]
        for i in range(n):
            lines.append(f"    if not LO{i} <= r{i} <= HI{i}:")
            lines.append(f"        raise range_error(FRAME, SPECS[{i}], v{i}, r{i}, LO{i}, HI{i}, {raw_mode})")
        if not positional:
            lines += [
                f"    if len(signals) != {n}:",
                "        raise signal_error(FRAME, NAMES, signals, None, False)",
            ]
        lines += [
            "    if not (counter.__class__ is int and sample_id.__class__ is int",
            f"            and 0 <= counter <= {COUNTER_MAX} and 0 <= sample_id <= {SAMPLE_ID_MAX}):",
            "        raise header_error(FRAME, counter, sample_id)",
            "    w12 = counter | (sample_id << 4)",
        ]
        terms = []
        for i, s in enumerate(payload):
            t = f"(r{i} & {(1 << s.length) - 1})"
            if s.start > PAYLOAD_START:
                t = f"({t} << {s.start - PAYLOAD_START})"
            terms.append(t)
        lines.append(f"    p = {' | '.join(terms) if terms else '0'}")
        lines += [
            "    a = p & 65535",
            "    b = (p >> 16) & 65535",
            "    d = p >> 32",
            f"    return pack({crc}, w12, a, b, d)",
            "",
        ]
    return "\n".join(lines), env


def bad_length(frame: str, data: Any) -> BadLength:
    try:
        n = len(data)
    except TypeError:
        return BadLength(f"{frame}: data must be a bytes-like object of {FRAME_LEN} bytes, got {type(data).__name__}")
    return BadLength(f"{frame}: expected {FRAME_LEN} data bytes, got {n}; pad or drop the frame (classic CAN, DLC 8)")


def bad_crc(frame: str, data: Any) -> BadCrc:
    return BadCrc(f"{frame}: E2E CRC mismatch in {bytes(data).hex()} (corrupted frame or wrong id); drop it")


def signal_error(frame: str, names: tuple[str, ...], signals: Any, exc: BaseException | None, raw: bool) -> BadSignal:
    if not hasattr(signals, "keys"):
        return BadSignal(f"{frame}: signals must be a dict of {list(names)}, got {type(signals).__name__}")
    missing = [n for n in names if n not in signals]
    extra = [k for k in signals.keys() if k not in names]
    if missing or extra:
        return BadSignal(f"{frame}: missing signals {missing}, unknown signals {extra}; the frame takes {list(names)}")
    kind = "an integer raw code" if raw else "a finite number (SI units)"
    return BadSignal(f"{frame}: every signal value must be {kind}: {exc}")


def range_error(frame: str, s: SignalSpec, value: Any, raw: int, lo: int, hi: int, raw_mode: bool) -> RangeError:
    if raw_mode:
        return RangeError(f"{frame}.{s.name}: raw code {value} outside [{lo}, {hi}]; clamp it before encoding")
    plo, phi = sorted((lo * s.factor + s.offset, hi * s.factor + s.offset))
    return RangeError(
        f"{frame}.{s.name}: {value} {s.unit} outside [{plo:.6g}, {phi:.6g}] {s.unit} (raw {raw} not in "
        f"[{lo}, {hi}]); clamp it before encoding"
    )


def header_error(frame: str, counter: Any, sample_id: Any) -> RangeError:
    return RangeError(
        f"{frame}: counter must be an int 0..{COUNTER_MAX} and sample_id an int 0..{SAMPLE_ID_MAX} "
        f"(got {counter!r}, {sample_id!r}); wrap them with % 16 and % 4096"
    )


def compile_frame(spec: FrameSpec, tables: E2eTables) -> CompiledFrame:
    """Generate, compile and bind the closures for `spec`."""
    check_header(spec)
    source, env = _gen_source(spec)
    st = struct.Struct(env["FMT"])
    st_u = struct.Struct("<BHHHB")
    payload = tuple(s for s in spec.signals if s.name not in HEADER_NAMES)
    env.update(
        unpack=st.unpack,
        pack=st_u.pack,
        StructError=struct.error,
        K=tables.constant(spec.frame_id),
        T12=tables.w12,
        TA=tables.w34,
        TB=tables.w56,
        TC=tables.b7,
        tuple_new=tuple.__new__,
        Decoded=Decoded,
        NAMES=tuple(s.name for s in payload),
        SPECS=payload,
        bad_length=bad_length,
        bad_crc=bad_crc,
        signal_error=signal_error,
        range_error=range_error,
        header_error=header_error,
    )
    code = compile(source, f"<afo-codec {spec.name}>", "exec")
    exec(code, env)  # noqa: S102 - our own generated source, from the parsed DBC only
    return CompiledFrame(spec=spec, decode=env["decode"], encode=env["encode"], encode_raw=env["encode_raw"],
                         source=source, encode_args=env["encode_args"])
