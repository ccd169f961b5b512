"""CAN contract codec: the DBC parser, compiled struct layouts, E2E CRC and alive counters.

    db = load_contract()                     # parses device/afo.dbc and compiles every frame
    data = db.encode("ENCODER", {"EncCount": 0.12}, counter=3, sample_id=17)
    msg = db.decode(0x101, data)             # Decoded(name, counter, sample_id, signals)
"""

from device.protocol.contract import DEFAULT_DBC, Contract, load_contract
from device.protocol.counter import JUMPED, OK, REPEATED, CounterChecker, CounterStats, CounterVerdict
from device.protocol.crc import crc8_sae_j1850, frame_crc
from device.protocol.dbc import DbcDatabase, FrameSpec, SignalSpec, load_dbc, parse_dbc
from device.protocol.errors import BadCrc, BadLength, BadSignal, DbcError, FrameError, RangeError, UnknownId
from device.protocol.layout import Decoded

__all__ = [
    "DEFAULT_DBC", "Contract", "load_contract", "CounterChecker", "CounterStats", "CounterVerdict", "OK",
    "REPEATED", "JUMPED", "crc8_sae_j1850", "frame_crc", "DbcDatabase", "FrameSpec", "SignalSpec",
    "load_dbc", "parse_dbc", "BadCrc", "BadLength", "BadSignal", "DbcError", "FrameError", "RangeError",
    "UnknownId", "Decoded",
]
