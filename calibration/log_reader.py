"""Read the device's MCAP logs (INTERFACES.md section 5) into numpy columns for calibration.

Only the topics calibration needs are decoded: ``/sensors`` (one message per assembled MCU sample,
SI signals by name) and ``/action`` (the command after safety). Times are ``t_mono`` in seconds.
All messages of a topic are decoded with one ``json.loads`` call (fast on long 1 kHz logs).
"""

from __future__ import annotations

import hashlib
import json
import operator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from calibration.errors import CalibrationError
from calibration.signals import FSR_F_HALF_N, fsr_code

MCAP_MAGIC = b"\x89MCAP0\r\n"
SENSORS_TOPIC = "/sensors"
ACTION_TOPIC = "/action"

# Logical sensor channel -> accepted /sensors keys (first present wins): the device logger's SI names
# (device.observation.sample_to_si) first, then raw DBC signal names (frame-qualified for the FSRs).
SENSOR_KEYS: dict[str, tuple[str, ...]] = {
    "angle": ("orthosis_angle", "EncCount", "ENCODER.EncCount"),
    "force": ("cable_force", "LcCode", "LOADCELL.LcCode"),
    "heel_r": ("FSR_RIGHT.HeelCode", "FSR_RIGHT_HeelCode", "HeelCode"),
    "fore_r": ("FSR_RIGHT.ForeCode", "FSR_RIGHT_ForeCode", "ForeCode"),
    "heel_l": ("FSR_LEFT.HeelCode", "FSR_LEFT_HeelCode"),
    "fore_l": ("FSR_LEFT.ForeCode", "FSR_LEFT_ForeCode"),
}
# FSR channels the device logs as forces (N, nominal law, zero code 0): converted back to ADC codes.
FSR_FORCE_KEYS: dict[str, str] = {
    "heel_r": "grf_r_heel", "fore_r": "grf_r_fore", "heel_l": "grf_l_heel", "fore_l": "grf_l_fore",
}
REQUIRED_SENSORS = ("angle", "heel_r", "fore_r")


@dataclass(frozen=True)
class TrialLog:
    """Columns of one log. ``sensors`` maps logical channel (SENSOR_KEYS) -> values at ``sensor_t`` (s);
    ``command`` (0..1) at ``action_t`` (s); both sorted by time."""

    path: Path
    sha256: str
    sensor_t: np.ndarray
    sensors: dict[str, np.ndarray]
    action_t: np.ndarray
    command: np.ndarray
    truncated: bool = False

    @property
    def duration_s(self) -> float:
        return float(self.sensor_t[-1] - self.sensor_t[0]) if self.sensor_t.size > 1 else 0.0

    @property
    def has_left_fsr(self) -> bool:
        return "heel_l" in self.sensors and "fore_l" in self.sensors


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _collect(path: Path, allow_truncated: bool) -> tuple[dict[str, list[bytes]], bool]:
    wanted = {SENSORS_TOPIC, ACTION_TOPIC}
    try:
        with open(path, "rb") as f:
            fast = _collect_indexed(f, wanted)
            if fast is not None:
                return fast, False
            out: dict[str, list[bytes]] = {SENSORS_TOPIC: [], ACTION_TOPIC: []}
            f.seek(0)
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=list(wanted), log_time_order=False):
                out[channel.topic].append(message.data)
        return out, False
    except Exception as exc:  # noqa: BLE001 - any failure of the indexed read means a damaged file
        first_error = exc
    # The summary at the end is missing or corrupt: the file is truncated (logger killed or still open).
    out = {SENSORS_TOPIC: [], ACTION_TOPIC: []}
    try:
        with open(path, "rb") as f:
            for record in _stream_messages(f, wanted):
                out[record[0]].append(record[1])
    except Exception:  # noqa: BLE001 - reading stops at the first damaged record, as intended
        pass
    n = len(out[SENSORS_TOPIC])
    if n == 0:
        raise CalibrationError(
            f"{path}: the MCAP file is truncated or damaged ({type(first_error).__name__}: {first_error}) and "
            "0 /sensors messages are readable before the damage; nothing can be recovered: copy the log again "
            "from the device or re-record the trial"
        )
    if not allow_truncated:
        raise CalibrationError(
            f"{path}: the MCAP file is truncated or damaged ({type(first_error).__name__}: {first_error}); "
            f"{n} /sensors messages are readable before the damage. Was the logger stopped cleanly? "
            "Re-run afo-calibrate with --allow-truncated to calibrate from the readable part."
        )
    return out, True


_U64 = np.dtype("<u8")


def _collect_indexed(f, wanted: set[str]) -> dict[str, list[bytes]] | None:
    """Message payloads of the wanted topics via the summary's chunk and message indexes.

    Much faster than record-by-record parsing on long logs. Returns None when the file has no chunk
    or message indexes (the caller then uses the library's generic reader).
    """
    summary = make_reader(f).get_summary()
    if summary is None or not summary.chunk_indexes:
        return None
    ids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
    out: dict[str, list[bytes]] = {topic: [] for topic in wanted}
    for ci in summary.chunk_indexes:
        if not ci.message_index_offsets:
            return None
        need = [cid for cid in ids if cid in ci.message_index_offsets]
        if not need:
            continue
        f.seek(ci.chunk_start_offset)
        raw = f.read(ci.chunk_length)
        if len(raw) != ci.chunk_length or raw[0] != 0x06:
            raise ValueError(f"chunk at byte {ci.chunk_start_offset} is damaged")
        pos = 9 + 8 + 8
        size = int.from_bytes(raw[pos: pos + 8], "little")
        pos += 8 + 4
        clen = int.from_bytes(raw[pos: pos + 4], "little")
        compression = raw[pos + 4: pos + 4 + clen].decode()
        pos += 4 + clen
        dlen = int.from_bytes(raw[pos: pos + 8], "little")
        data = raw[pos + 8: pos + 8 + dlen]
        if compression == "zstd":
            import zstandard

            buf = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame

            buf = lz4.frame.decompress(data)
        elif compression == "":
            buf = data
        else:
            return None
        arr = np.frombuffer(buf, dtype=np.uint8)
        for cid in need:
            f.seek(ci.message_index_offsets[cid])
            head = f.read(15)
            if len(head) != 15 or head[0] != 0x07:
                raise ValueError("message index is damaged")
            nbytes = int.from_bytes(head[11:15], "little")
            entries = np.frombuffer(f.read(nbytes), dtype=_U64).reshape(-1, 2)
            offs = entries[:, 1].astype(np.int64)
            if offs.size == 0:
                continue
            length = arr[offs[:, None] + 1 + np.arange(8)].copy().view(_U64).ravel().astype(np.int64)
            starts = (offs + 31).tolist()
            ends = (offs + 9 + length).tolist()
            out[ids[cid]].extend([buf[a:b] for a, b in zip(starts, ends)])
    return out


def _stream_messages(f, wanted: set[str]):
    """Yield (topic, data) of wanted messages in file order, up to the first damaged record."""
    channels: dict[int, str] = {}
    for record in StreamReader(f, validate_crcs=True).records:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message) and channels.get(record.channel_id) in wanted:
            yield channels[record.channel_id], record.data


def _decode(raw: list[bytes], topic: str, path: Path) -> list[dict]:
    if not raw:
        return []
    try:
        msgs = json.loads(b"[" + b",".join(raw) + b"]")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(
            f"{path}: {topic} messages are not JSON ({exc}); calibration reads the JSON-encoded device logs "
            "of INTERFACES.md section 5"
        ) from None
    if not all(isinstance(m, dict) for m in msgs[:1]):
        raise CalibrationError(f"{path}: {topic} messages must be JSON objects")
    return msgs


def _column(msgs: list[dict], key: str) -> np.ndarray:
    nan = float("nan")
    try:
        return np.fromiter(map(operator.itemgetter(key), msgs), dtype=float, count=len(msgs))
    except (KeyError, TypeError, ValueError):
        vals = [m.get(key, nan) for m in msgs]
        return np.asarray([v if isinstance(v, (int, float)) else nan for v in vals], dtype=float)


def sample_times(t_arrival: np.ndarray, sample_id: np.ndarray, modulus: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Acquisition times (s) from the MCU's 12-bit sample ids, anchored to the arrival times.

    Arrival stamps are coarse (several samples can arrive in one control cycle); the sample id counts
    MCU samples exactly. The MCU period is estimated from short steps, wraps are resolved with the
    arrival times (also across gaps longer than one wrap). Returns (times, keep mask: drops
    repeated sample ids and non-finite entries).
    """
    ok = np.isfinite(t_arrival) & np.isfinite(sample_id)
    t = t_arrival[ok]
    sid = sample_id[ok].astype(np.int64)
    keep = ok.copy()
    if t.size < 3:
        return t_arrival[ok], keep
    d = np.mod(np.diff(sid), modulus)
    dt_arr = np.diff(t)
    short = (d > 0) & (d < modulus // 8) & (dt_arr < 0.5)
    if not short.any() or d[short].sum() == 0 or dt_arr[short].sum() <= 0:
        return t, keep
    period = float(dt_arr[short].sum() / d[short].sum())
    wraps = np.maximum(np.round((dt_arr / period - d) / modulus), 0.0)
    steps = d + modulus * wraps.astype(np.int64)
    idx = np.concatenate(([0], np.cumsum(steps)))
    fresh = np.concatenate(([True], steps > 0))
    # refine the period on every sample (least squares against the coarse arrival stamps)
    x = idx - idx.mean()
    period = float(np.dot(x, t - t.mean()) / np.dot(x, x)) if np.dot(x, x) > 0 else period
    t0 = float(np.median(t - period * idx))
    out = (t0 + period * idx)[fresh]
    kept = np.flatnonzero(ok)
    keep[kept[~fresh]] = False
    return out, keep


def _time_scale(t: np.ndarray) -> float:
    """Factor to seconds for ``t_mono``: integer-nanosecond stamps (steps > 100 "s") get 1e-9."""
    good = t[np.isfinite(t)]
    if good.size > 1 and (good.max() - good.min()) / (good.size - 1) > 100.0:
        return 1e-9
    return 1.0


def read_trial(path: str | Path, allow_truncated: bool = False, fsr_f_half_n: float = FSR_F_HALF_N) -> TrialLog:
    """Read one device log. Raises CalibrationError for a missing, non-MCAP, truncated or incomplete file.

    FSR channels logged as forces (device SI names) are mapped back to ADC codes with the FSR law of
    half-scale force ``fsr_f_half_n`` (N) and zero code 0 (a log recorded without FSR zero calibration).
    Times ``t_mono`` in integer nanoseconds (the device logger) are converted to seconds.
    """
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: log file not found; pass the .mcap files written by afo-device")
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise CalibrationError(
            f"{p}: not an MCAP file (it does not start with the MCAP magic bytes); pass the .mcap log "
            "written by the device, not a calibration, YAML or CSV file"
        )
    raw, truncated = _collect(p, allow_truncated)
    sensors_msgs = _decode(raw[SENSORS_TOPIC], SENSORS_TOPIC, p)
    action_msgs = _decode(raw[ACTION_TOPIC], ACTION_TOPIC, p)
    if not sensors_msgs:
        raise CalibrationError(
            f"{p}: no {SENSORS_TOPIC} messages; the log must be recorded with sensor logging on (afo-device "
            "writes one /sensors message per MCU sample)"
        )
    present = set(sensors_msgs[0])
    for m in sensors_msgs[1:50]:
        present |= set(m)
    sensors: dict[str, np.ndarray] = {}
    for logical, keys in SENSOR_KEYS.items():
        key = next((k for k in keys if k in present), None)
        if key is not None:
            sensors[logical] = _column(sensors_msgs, key)
        elif FSR_FORCE_KEYS.get(logical) in present:
            force = _column(sensors_msgs, FSR_FORCE_KEYS[logical])
            sensors[logical] = fsr_code(np.nan_to_num(force, nan=0.0), 0.0, fsr_f_half_n)
    missing = [c for c in REQUIRED_SENSORS if c not in sensors]
    if missing:
        wanted = {c: SENSOR_KEYS[c] for c in missing}
        raise CalibrationError(
            f"{p}: {SENSORS_TOPIC} lacks channel(s) {missing} (accepted keys: {wanted}; the log has "
            f"{sorted(present)}); record with the encoder and the right FSR insole connected"
        )
    t = _column(sensors_msgs, "t_mono")
    to_s = _time_scale(t)
    t = t * to_s
    order = np.argsort(t, kind="stable")
    t = t[order]
    sensors = {k: v[order] for k, v in sensors.items()}
    if action_msgs:
        at = _column(action_msgs, "t_mono") * to_s
        cmd = _column(action_msgs, "command")
        if "valve" in action_msgs[0]:  # valve 0 = vented: the actuator sees no command
            cmd = cmd * (_column(action_msgs, "valve") > 0.5)
        o = np.argsort(at, kind="stable")
        at, cmd = at[o], cmd[o]
    else:
        at, cmd = np.empty(0), np.empty(0)
    if "sample_id" in present:
        sid = _column(sensors_msgs, "sample_id")[order]
        t, keep = sample_times(t, sid)
        if not keep.all():
            sensors = {k: v[keep] for k, v in sensors.items()}
    good = np.isfinite(t)
    if not good.all():
        t = t[good]
        sensors = {k: v[good] for k, v in sensors.items()}
    return TrialLog(p, sha256_file(p), t, sensors, at, cmd, truncated)
