"""Errors raised by the CAN codec. Decoding raises only `FrameError` subclasses."""

from __future__ import annotations


class FrameError(Exception):
    """Base class: a CAN frame could not be encoded or decoded."""


class UnknownId(FrameError):
    """The arbitration id (or frame name) is not in the CAN contract."""


class BadLength(FrameError):
    """The payload is not exactly the frame's length (8 bytes) or not a bytes-like object."""


class BadCrc(FrameError):
    """The E2E CRC-8 in byte 0 does not match the frame's id and bytes 1..7."""


class RangeError(FrameError):
    """Encode: a value does not fit its signal's range (after scaling and rounding)."""


class BadSignal(FrameError):
    """Encode: a signal is missing, unknown to the frame, or not a number."""


class DbcError(ValueError):
    """The DBC file is malformed or does not follow the contract's rules."""
