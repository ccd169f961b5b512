"""A small DBC parser for the CAN contract (no cantools at runtime).

Supports what the contract uses: ``BU_``, ``BO_``, ``SG_`` (Intel byte order, no multiplexing),
``CM_`` comments, ``VAL_`` value tables and the ``GenMsgCycleTime`` attribute. Anything else in the
file is ignored. Physical value = raw * factor + offset (SI units as written in the unit string).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from device.protocol.errors import DbcError


@dataclass(frozen=True)
class SignalSpec:
    """One signal: bits [start, start + length) of the little-endian 64-bit frame."""

    name: str
    start: int
    length: int
    signed: bool
    factor: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    receivers: tuple[str, ...]
    comment: str = ""
    choices: dict[int, str] = field(default_factory=dict)

    @property
    def raw_min(self) -> int:
        """Smallest raw value the bit field holds."""
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        """Largest raw value the bit field holds."""
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def encode_limits(self) -> tuple[int, int]:
        """Raw range accepted on encode: the DBC [min|max] in raw units, within the bit field.

        A DBC range of [0|0] means "none given": the whole bit field.
        """
        if self.minimum == 0 and self.maximum == 0:
            return self.raw_min, self.raw_max
        a = round((self.minimum - self.offset) / self.factor)
        b = round((self.maximum - self.offset) / self.factor)
        return max(min(a, b), self.raw_min), min(max(a, b), self.raw_max)


@dataclass(frozen=True)
class FrameSpec:
    """One CAN frame (message) of the contract."""

    frame_id: int
    name: str
    length: int
    sender: str
    signals: tuple[SignalSpec, ...]
    comment: str = ""
    cycle_time_ms: int | None = None

    @property
    def payload(self) -> tuple[SignalSpec, ...]:
        """The signals after the E2E header (everything but CRC, Counter, SampleId)."""
        return tuple(s for s in self.signals if s.name not in ("CRC", "Counter", "SampleId"))

    def signal(self, name: str) -> SignalSpec:
        """The signal called `name`; KeyError names the available ones."""
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"frame {self.name} has no signal {name!r}; it has {[s.name for s in self.signals]}")


@dataclass(frozen=True)
class DbcDatabase:
    """Parsed DBC: nodes and frames in file order."""

    nodes: tuple[str, ...]
    frames: tuple[FrameSpec, ...]
    comment: str = ""


_BO = re.compile(r"^BO_\s+(\d+)\s+(\w+)\s*:\s*(\d+)\s+(\w+)\s*$")
_SG = re.compile(
    r"^SG_\s+(\w+)\s*(M|m\d+M?)?\s*:\s*(\d+)\|(\d+)@([01])([+-])\s*"
    r"\(\s*([^,\s]+)\s*,\s*([^)\s]+)\s*\)\s*\[\s*([^|\s]+)\s*\|\s*([^\]\s]+)\s*\]\s*\"([^\"]*)\"\s*(.*)$"
)
_CM = re.compile(
    r"CM_\s+(?:BU_\s+(?P<bu>\w+)\s+|BO_\s+(?P<bo>\d+)\s+|SG_\s+(?P<sgid>\d+)\s+(?P<sg>\w+)\s+|EV_\s+\w+\s+)?"
    r"\"(?P<text>(?:[^\"\\]|\\.)*)\"\s*;",
    re.S,
)
_BA_CYCLE = re.compile(r"BA_\s+\"GenMsgCycleTime\"\s+BO_\s+(\d+)\s+(\d+)\s*;")
_VAL = re.compile(r"VAL_\s+(\d+)\s+(\w+)\s+((?:-?\d+\s+\"[^\"]*\"\s*)*);")
_VAL_PAIR = re.compile(r"(-?\d+)\s+\"([^\"]*)\"")


def _num(text: str, what: str, lineno: int) -> float:
    try:
        return float(text)
    except ValueError:
        raise DbcError(f"line {lineno}: {what} {text!r} is not a number") from None


def _parse_signal(line: str, lineno: int, frame_len: int) -> SignalSpec:
    m = _SG.match(line)
    if not m:
        raise DbcError(f"line {lineno}: cannot parse signal definition {line!r}")
    name, mux, start, length, order, sign, factor, offset, lo, hi, unit, rx = m.groups()
    if mux:
        raise DbcError(f"line {lineno}: signal {name}: multiplexing is not supported by the contract codec")
    if order != "1":
        raise DbcError(f"line {lineno}: signal {name}: only Intel byte order (@1) is supported")
    start_i, length_i = int(start), int(length)
    if length_i < 1 or start_i + length_i > 8 * frame_len:
        raise DbcError(
            f"line {lineno}: signal {name} (bits {start_i}..{start_i + length_i - 1}) "
            f"does not fit the {frame_len}-byte frame"
        )
    factor_f = _num(factor, "factor", lineno)
    if factor_f == 0:
        raise DbcError(f"line {lineno}: signal {name}: factor must not be 0")
    receivers = tuple(r for r in re.split(r"[\s,]+", rx.strip()) if r and r != "Vector__XXX")
    return SignalSpec(
        name=name,
        start=start_i,
        length=length_i,
        signed=sign == "-",
        factor=factor_f,
        offset=_num(offset, "offset", lineno),
        minimum=_num(lo, "minimum", lineno),
        maximum=_num(hi, "maximum", lineno),
        unit=unit,
        receivers=receivers,
    )


def _check_overlap(frame: FrameSpec) -> None:
    used = 0
    for s in frame.signals:
        mask = ((1 << s.length) - 1) << s.start
        if used & mask:
            raise DbcError(f"frame {frame.name}: signal {s.name} overlaps another signal")
        used |= mask


def parse_dbc(text: str) -> DbcDatabase:
    """Parse DBC source text. Raises `DbcError` naming the line and the problem."""
    nodes: tuple[str, ...] = ()
    raw_frames: list[dict] = []
    current: dict | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line.startswith("BU_"):
            nodes = tuple(line.split(":", 1)[1].split()) if ":" in line else ()
            current = None
        elif line.startswith("BO_ ") or line.startswith("BO_\t"):
            m = _BO.match(line)
            if not m:
                raise DbcError(f"line {lineno}: cannot parse frame definition {line!r}")
            fid, name, dlc, sender = m.groups()
            fid_i = int(fid)
            if fid_i & 0x80000000 or fid_i > 0x7FF:
                raise DbcError(f"line {lineno}: frame {name}: id {fid_i:#x} is not an 11-bit standard id")
            current = {"frame_id": fid_i, "name": name, "length": int(dlc), "sender": sender, "signals": []}
            raw_frames.append(current)
        elif line.startswith("SG_"):
            if current is None:
                raise DbcError(f"line {lineno}: signal outside a BO_ frame definition")
            current["signals"].append(_parse_signal(line, lineno, current["length"]))
        elif not line:
            current = None

    frame_comments: dict[int, str] = {}
    signal_comments: dict[tuple[int, str], str] = {}
    db_comment = ""
    for m in _CM.finditer(text):
        body = m.group("text").replace('\\"', '"')
        if m.group("bo"):
            frame_comments[int(m.group("bo"))] = body
        elif m.group("sg"):
            signal_comments[(int(m.group("sgid")), m.group("sg"))] = body
        elif m.group("bu") is None:
            db_comment = body
    cycle = {int(m.group(1)): int(m.group(2)) for m in _BA_CYCLE.finditer(text)}
    choices: dict[tuple[int, str], dict[int, str]] = {}
    for m in _VAL.finditer(text):
        choices[(int(m.group(1)), m.group(2))] = {int(k): v for k, v in _VAL_PAIR.findall(m.group(3))}

    frames = []
    seen_ids: dict[int, str] = {}
    seen_names: set[str] = set()
    for f in raw_frames:
        fid, name = f["frame_id"], f["name"]
        if fid in seen_ids:
            raise DbcError(f"frame {name}: id {fid:#x} already used by {seen_ids[fid]}")
        if name in seen_names:
            raise DbcError(f"frame name {name} defined twice")
        seen_ids[fid] = name
        seen_names.add(name)
        names = [s.name for s in f["signals"]]
        if len(set(names)) != len(names):
            raise DbcError(f"frame {name}: duplicate signal names {names}")
        sigs = tuple(
            SignalSpec(**{**s.__dict__, "comment": signal_comments.get((fid, s.name), ""),
                          "choices": choices.get((fid, s.name), {})})
            for s in f["signals"]
        )
        frame = FrameSpec(
            frame_id=fid,
            name=name,
            length=f["length"],
            sender=f["sender"],
            signals=sigs,
            comment=frame_comments.get(fid, ""),
            cycle_time_ms=cycle.get(fid) or None,
        )
        _check_overlap(frame)
        frames.append(frame)
    if not frames:
        raise DbcError("the DBC defines no frames (BO_ lines)")
    return DbcDatabase(nodes=nodes, frames=tuple(frames), comment=db_comment)


def load_dbc(path: str | Path) -> DbcDatabase:
    """Read and parse a DBC file (ASCII/UTF-8/Latin-1)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise DbcError(f"cannot read DBC file {p}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_dbc(text)
