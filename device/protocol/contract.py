"""The CAN contract at runtime: `load_contract()` -> `Contract` with encode/decode by name or id."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from device.protocol.crc import build_e2e_tables
from device.protocol.dbc import DbcDatabase, FrameSpec, load_dbc
from device.protocol.errors import UnknownId
from device.protocol.layout import CompiledFrame, Decoded, compile_frame

#: The packaged contract, ``device/afo.dbc``.
DEFAULT_DBC = Path(__file__).resolve().parent.parent / "afo.dbc"


class Contract:
    """Compiled CAN contract. Build it with `load_contract`.

    ``encode(name, signals, counter, sample_id) -> bytes`` takes SI values; ``encode_raw`` takes the
    integer codes an MCU would send; ``decode(arbitration_id, data) -> Decoded`` checks length and
    CRC and raises only `FrameError` subclasses.
    """

    def __init__(self, db: DbcDatabase, path: Path | None = None) -> None:
        tables = build_e2e_tables()
        self.path = path
        self.db = db
        self._by_name: dict[str, CompiledFrame] = {}
        self._by_id: dict[int, CompiledFrame] = {}
        for spec in db.frames:
            cf = compile_frame(spec, tables)
            self._by_name[spec.name] = cf
            self._by_id[spec.frame_id] = cf
        self._decoders = {fid: cf.decode for fid, cf in self._by_id.items()}
        self._encoders = {name: cf.encode for name, cf in self._by_name.items()}
        self._raw_encoders = {name: cf.encode_raw for name, cf in self._by_name.items()}

    # -- look-ups ---------------------------------------------------------------------------------
    @property
    def frames(self) -> tuple[FrameSpec, ...]:
        """All frame specs, in DBC order."""
        return self.db.frames

    def _compiled(self, key: str | int) -> CompiledFrame:
        cf = self._by_name.get(key) if isinstance(key, str) else self._by_id.get(key)
        if cf is None:
            raise UnknownId(self._unknown(key))
        return cf

    def _unknown(self, key: Any) -> str:
        if isinstance(key, str):
            return f"no frame named {key!r} in the CAN contract; known: {sorted(self._by_name)}"
        ids = ", ".join(f"{i:#05x}" for i in sorted(self._by_id))
        shown = f"{key:#05x}" if isinstance(key, int) else repr(key)
        return f"arbitration id {shown} is not in the CAN contract (known ids: {ids})"

    def frame(self, key: str | int) -> FrameSpec:
        """Spec of a frame by name or arbitration id."""
        return self._compiled(key).spec

    def frame_id(self, name: str) -> int:
        """Arbitration id of the frame called `name`."""
        return self._compiled(name).spec.frame_id

    def frame_name(self, frame_id: int) -> str:
        """Name of the frame with arbitration id `frame_id`."""
        return self._compiled(frame_id).spec.name

    def source(self, key: str | int) -> str:
        """The generated Python source of a frame's codec (for review and debugging)."""
        return self._compiled(key).source

    def decoder(self, key: str | int):
        """The compiled ``decode(data) -> Decoded`` closure of one frame (skips the id dispatch)."""
        return self._compiled(key).decode

    def encoder(self, name: str):
        """The compiled ``encode(signals, counter=0, sample_id=0) -> bytes`` closure of one frame."""
        return self._compiled(name).encode

    def encoder_args(self, name: str):
        """``encode_args(v0, v1, ..., counter=0, sample_id=0) -> bytes``: `encoder` with the SI values as
        positional arguments in the frame's payload order (`frame(name).signals` without the E2E header)."""
        return self._compiled(name).encode_args

    # -- codec ------------------------------------------------------------------------------------
    def decode(self, arbitration_id: int, data: Any) -> Decoded:
        """Decode one frame: length and E2E CRC checked; SI signal values. Raises only FrameError."""
        try:
            dec = self._decoders[arbitration_id]
        except (KeyError, TypeError):
            raise UnknownId(self._unknown(arbitration_id)) from None
        return dec(data)

    def encode(self, name: str, signals: Mapping[str, float], counter: int = 0, sample_id: int = 0) -> bytes:
        """Encode SI signal values to 8 bytes with the E2E header (CRC filled). Raises FrameError."""
        try:
            enc = self._encoders[name]
        except (KeyError, TypeError):
            raise UnknownId(self._unknown(name)) from None
        return enc(signals, counter, sample_id)

    def encode_raw(self, name: str, codes: Mapping[str, int], counter: int = 0, sample_id: int = 0) -> bytes:
        """Encode integer raw codes (as an MCU sends them) to 8 bytes with the E2E header."""
        try:
            enc = self._raw_encoders[name]
        except (KeyError, TypeError):
            raise UnknownId(self._unknown(name)) from None
        return enc(codes, counter, sample_id)


def load_contract(path: str | Path | None = None) -> Contract:
    """Parse a DBC (default: the packaged ``device/afo.dbc``) and compile every frame's codec."""
    p = Path(path) if path is not None else DEFAULT_DBC
    return Contract(load_dbc(p), p)
