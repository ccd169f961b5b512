"""Fault injection for the HIL simulator, scripted from YAML by time or by gait event.

A fault script is a YAML mapping `{faults: [ {kind, at, duration_s, ...}, ... ]}`; `at` is a time in
seconds (`2.0` or `{time_s: 2.0}`) or a gait event of the right foot (`{heel_strike: 2}`,
`{toe_off: 1}`, counted from 1 after the start). Kinds and their parameters:

| kind | effect (while active) | parameters |
|---|---|---|
| drop | matching frames are not sent | frames |
| delay | matching frames are held `delay_s` then sent | frames, delay_s |
| duplicate | matching frames are sent twice | frames |
| reorder | frames of one MCU sample are sent after the next sample's | frames |
| bad_crc | the CRC byte of matching frames is corrupted | frames |
| counter_jump | the alive counter of every matching frame skips `jump` values | frames, jump |
| stuck_sensor | the signal's code freezes at its value at injection | frame, signal |
| saturated_sensor | the signal's code sits at its field maximum | frame, signal |
| nan_code | the signal carries the 0x7FFF-style sentinel (max positive code) | frame, signal |
| bus_off | the MCU neither sends nor receives (optionally error frames) | error_frames |
| mcu_reset | the MCU reboots: counters restart, status boot for `boot_s`, actuator vented | boot_s |
| heartbeat_loss | the MCU ignores PC heartbeats (its watchdog must vent) | |
| actuator_stuck | the actuator ignores commands and vents (valve stuck) | |

Frames listed for the frame-level kinds may be MCU->PC (applied before sending) or PC->MCU (applied
at the MCU's receiver). Every fault is recorded (`FaultRecord`) with its injection time (sim s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from hil_sim.plant import SensorTruth
from hil_sim.sensor_models import SIGNAL_FIELDS, RawSample

FRAME_KINDS = ("drop", "delay", "duplicate", "reorder", "bad_crc", "counter_jump")
SENSOR_KINDS = ("stuck_sensor", "saturated_sensor", "nan_code")
MCU_KINDS = ("bus_off", "mcu_reset", "heartbeat_loss", "actuator_stuck")
FAULT_KINDS = FRAME_KINDS + SENSOR_KINDS + MCU_KINDS

SENSOR_FRAMES = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT")
MCU_TX_FRAMES = SENSOR_FRAMES + ("MCU_STATUS",)
PC_TX_FRAMES = ("PC_CONTROL", "ACT_COMMAND", "PC_HEARTBEAT")
EVENTS = ("heel_strike", "toe_off")
#: Sensor frame -> its raw signals (FSR_LEFT has the FSR_RIGHT layout).
FRAME_SIGNALS: dict[str, tuple[str, ...]] = {
    "ENCODER": ("EncCount",), "LOADCELL": ("LcCode",), "FT_CUFF": ("FxCode", "FyCode", "MzCode"),
    "FSR_RIGHT": ("HeelCode", "ForeCode"), "FSR_LEFT": ("HeelCode", "ForeCode"),
}
_ALLOWED_KEYS = {"kind", "at", "duration_s", "frames", "frame", "signal", "delay_s", "jump", "error_frames",
                 "boot_s", "name"}


class FaultScriptError(ValueError):
    """The fault script is malformed; the message says which entry and how to fix it."""


@dataclass(frozen=True)
class Trigger:
    """When a fault starts: at `time_s`, or at the n-th (1-based) right `event`."""

    time_s: float | None = None
    event: str | None = None
    n: int = 0

    def describe(self) -> str:
        return f"t={self.time_s:g}s" if self.time_s is not None else f"{self.event} #{self.n}"


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    trigger: Trigger
    duration_s: float = 0.1
    frames: tuple[str, ...] = SENSOR_FRAMES
    frame: str = "ENCODER"
    signal: str = "EncCount"
    delay_s: float = 0.02
    jump: int = 5
    error_frames: bool = False
    boot_s: float = 0.05
    name: str = ""

    @property
    def label(self) -> str:
        return self.name or self.kind


@dataclass
class FaultRecord:
    """One injected fault: when it started/ended (sim s) and when the safe state was reached."""

    kind: str
    label: str
    trigger: str
    injected_t: float
    cleared_t: float | None = None
    device_safe_t: float | None = None     # first device safety transition into a safe state
    mcu_vented_t: float | None = None      # first time the MCU had the actuator vented

    @property
    def time_to_safe_s(self) -> float | None:
        ts = [t for t in (self.device_safe_t, self.mcu_vented_t) if t is not None]
        return (min(ts) - self.injected_t) if ts else None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "label": self.label, "trigger": self.trigger, "injected_t": self.injected_t,
                "cleared_t": self.cleared_t, "device_safe_t": self.device_safe_t,
                "mcu_vented_t": self.mcu_vented_t, "time_to_safe_s": self.time_to_safe_s}


# ----------------------------------------------------------------------------- script parsing
def _parse_trigger(at, where: str) -> Trigger:
    if isinstance(at, bool) or at is None:
        raise FaultScriptError(f"{where}: 'at' is required: seconds (2.0) or {{heel_strike: n}} / {{toe_off: n}}")
    if isinstance(at, (int, float)):
        at = {"time_s": at}
    if not isinstance(at, dict) or len(at) != 1:
        raise FaultScriptError(f"{where}: 'at' must be one of time_s / heel_strike / toe_off, got {at!r}")
    (key, value), = at.items()
    if key == "time_s":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise FaultScriptError(f"{where}: at.time_s must be a number >= 0 (seconds), got {value!r}")
        return Trigger(time_s=float(value))
    if key in EVENTS:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise FaultScriptError(f"{where}: at.{key} must be an integer >= 1 (1 = first after start), got {value!r}")
        return Trigger(event=key, n=value)
    raise FaultScriptError(f"{where}: unknown trigger {key!r}; use time_s, heel_strike or toe_off")


def parse_faults(doc) -> list[FaultSpec]:
    """Validate a loaded fault script (`{faults: [...]}` or a bare list) into `FaultSpec`s."""
    if isinstance(doc, dict):
        unknown = set(doc) - {"faults"}
        if unknown:
            raise FaultScriptError(f"fault script: unknown top-level key(s) {sorted(unknown)}; only 'faults' is allowed")
        doc = doc.get("faults") or []
    if not isinstance(doc, list):
        raise FaultScriptError("fault script must be a list of faults or {faults: [...]}")
    specs = []
    for i, entry in enumerate(doc):
        where = f"faults[{i}]"
        if not isinstance(entry, dict):
            raise FaultScriptError(f"{where}: each fault is a mapping with at least 'kind' and 'at'")
        unknown = set(entry) - _ALLOWED_KEYS
        if unknown:
            raise FaultScriptError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_ALLOWED_KEYS)}")
        kind = entry.get("kind")
        if kind not in FAULT_KINDS:
            raise FaultScriptError(f"{where}: kind {kind!r} is not one of {list(FAULT_KINDS)}")
        kw: dict = {"kind": kind, "trigger": _parse_trigger(entry.get("at"), where)}
        for key in ("duration_s", "delay_s", "boot_s"):
            if key in entry:
                v = entry[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                    raise FaultScriptError(f"{where}: {key} must be a number >= 0 (seconds), got {v!r}")
                kw[key] = float(v)
        if "jump" in entry:
            if isinstance(entry["jump"], bool) or not isinstance(entry["jump"], int) or not 1 <= entry["jump"] <= 15:
                raise FaultScriptError(f"{where}: jump must be an integer 1..15 (alive counter is mod 16)")
            kw["jump"] = entry["jump"]
        if "error_frames" in entry:
            if not isinstance(entry["error_frames"], bool):
                raise FaultScriptError(f"{where}: error_frames must be true or false")
            kw["error_frames"] = entry["error_frames"]
        if "name" in entry:
            kw["name"] = str(entry["name"])
        if "frames" in entry:
            frames = entry["frames"]
            if isinstance(frames, str):
                frames = [frames]
            bad = [f for f in frames if f not in MCU_TX_FRAMES + PC_TX_FRAMES]
            if bad or not frames:
                raise FaultScriptError(f"{where}: frames {bad or frames} unknown; use names from {list(MCU_TX_FRAMES + PC_TX_FRAMES)}")
            kw["frames"] = tuple(frames)
        if kind in SENSOR_KINDS:
            frame = entry.get("frame", "ENCODER")
            if frame not in FRAME_SIGNALS:
                raise FaultScriptError(f"{where}: frame {frame!r} carries no sensor signal; use one of {list(FRAME_SIGNALS)}")
            signal = entry.get("signal", FRAME_SIGNALS[frame][0])
            if signal not in FRAME_SIGNALS[frame]:
                raise FaultScriptError(f"{where}: signal {signal!r} is not in frame {frame!r}; valid: {list(FRAME_SIGNALS[frame])}")
            kw["frame"], kw["signal"] = frame, signal
        specs.append(FaultSpec(**kw))
    return specs


def load_fault_script(path: str | Path) -> list[FaultSpec]:
    """Read and validate a YAML fault script (yaml.safe_load only)."""
    p = Path(path)
    if not p.is_file():
        raise FaultScriptError(f"fault script {p} not found; pass --faults with a YAML file")
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise FaultScriptError(f"{p}: not valid YAML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FaultScriptError(f"{p}: cannot read the fault script as UTF-8 text ({exc})") from None
    return parse_faults(doc)


# ----------------------------------------------------------------------------- gait events
class GaitEventDetector:
    """Right heel strikes / toe offs from the right vertical GRF, with hysteresis (N)."""

    def __init__(self, on_n: float = 30.0, off_n: float = 15.0):
        self.on_n, self.off_n = on_n, off_n
        self.contact: bool | None = None
        self.counts = {"heel_strike": 0, "toe_off": 0}

    def update(self, truth: SensorTruth) -> list[tuple[str, int]]:
        fz = truth.grf_r[1]
        if self.contact is None:      # a start in early stance is not a heel strike
            self.contact = fz > self.off_n
            return []
        if not self.contact and fz > self.on_n:
            self.contact = True
            self.counts["heel_strike"] += 1
            return [("heel_strike", self.counts["heel_strike"])]
        if self.contact and fz < self.off_n:
            self.contact = False
            self.counts["toe_off"] += 1
            return [("toe_off", self.counts["toe_off"])]
        return []


# ----------------------------------------------------------------------------- the injector
@dataclass
class _Active:
    spec: FaultSpec
    record: FaultRecord
    until: float
    stuck_code: int | None = None


Frame = tuple[int, str, bytes]   # (arbitration id, frame name, 8 data bytes)


class FaultInjector:
    """Activates `FaultSpec`s as their triggers fire and applies them to codes, frames and the MCU.

    Call `update(t, truth)` once per MCU sample before building frames. The MCU then asks
    `mutate_codes`, `counter_skip`, `tx` / `rx` (frame pipes) and `is_active(kind)`.
    """

    def __init__(self, specs: Sequence[FaultSpec] = ()):
        self.specs = list(specs)
        self.pending = list(self.specs)
        self.active: list[_Active] = []
        self.records: list[FaultRecord] = []
        self.events = GaitEventDetector()
        self._held_tx: list[tuple[float, Frame]] = []     # (release time, frame) for delay
        self._held_rx: list[tuple[float, Frame]] = []
        self._reorder_buffer: list[Frame] = []
        self.started: list[_Active] = []                  # activated in the last update()

    def reset(self) -> None:
        self.__init__(self.specs)

    def update(self, t: float, truth: SensorTruth) -> None:
        events = self.events.update(truth)
        self.started = []
        for spec in list(self.pending):
            tr = spec.trigger
            fire = (tr.time_s is not None and t >= tr.time_s) or (tr.event is not None and (tr.event, tr.n) in events)
            if fire:
                self.pending.remove(spec)
                rec = FaultRecord(kind=spec.kind, label=spec.label, trigger=tr.describe(), injected_t=t)
                act = _Active(spec=spec, record=rec, until=t + spec.duration_s)
                self.records.append(rec)
                self.active.append(act)
                self.started.append(act)
        for act in list(self.active):
            if t >= act.until and act not in self.started:   # a 0 s fault still hits one sample
                act.record.cleared_t = t
                self.active.remove(act)

    def is_active(self, kind: str) -> bool:
        return any(a.spec.kind == kind for a in self.active)

    def active_specs(self, kind: str) -> list[FaultSpec]:
        return [a.spec for a in self.active if a.spec.kind == kind]

    def just_started(self, kind: str) -> list[FaultSpec]:
        return [a.spec for a in self.started if a.spec.kind == kind]

    # -- sensor codes -------------------------------------------------------------------------------
    def mutate_codes(self, sample: RawSample) -> RawSample:
        acts = [a for a in self.active if a.spec.kind in SENSOR_KINDS]
        if not acts:
            return sample
        frames = {name: dict(sig) for name, sig in sample.frames.items()}
        for a in acts:
            sig = frames.get(a.spec.frame)
            if sig is None or a.spec.signal not in sig:
                continue
            _, bits, signed = SIGNAL_FIELDS[a.spec.signal]
            top = (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1
            if a.spec.kind == "stuck_sensor":
                if a.stuck_code is None:
                    a.stuck_code = sig[a.spec.signal]
                sig[a.spec.signal] = a.stuck_code
            else:   # saturated_sensor and nan_code both pin the field's top code (0x7FFF for 16 bit)
                sig[a.spec.signal] = top
        return RawSample(frames=frames)

    def counter_skip(self, name: str) -> int:
        """Extra alive-counter increments for the next `name` frame (every frame while active)."""
        skip = 0
        for a in self.active:
            if a.spec.kind == "counter_jump" and name in a.spec.frames:
                skip += a.spec.jump
        return skip

    # -- frame pipes --------------------------------------------------------------------------------
    def tx(self, t: float, frames: list[Frame]) -> list[Frame]:
        """MCU -> PC: what actually goes on the bus now (delayed frames released when due)."""
        out = self._release(t, self._held_tx)
        self._apply(t, frames, self._held_tx, out)
        return out

    def rx(self, t: float, frames: list[Frame]) -> list[Frame]:
        """PC -> MCU: what the MCU's receiver actually gets now."""
        out = self._release(t, self._held_rx)
        self._apply(t, frames, self._held_rx, out, allow_reorder=False)
        return out

    @staticmethod
    def _release(t: float, held: list[tuple[float, Frame]]) -> list[Frame]:
        due = [f for (tr, f) in held if tr <= t]
        held[:] = [(tr, f) for (tr, f) in held if tr > t]
        return due

    def _apply(self, t: float, frames: list[Frame], held: list[tuple[float, Frame]], out: list[Frame],
               allow_reorder: bool = True) -> bool:
        kinds: dict[str, list[FaultSpec]] = {}
        for a in self.active:
            if a.spec.kind in FRAME_KINDS and a.spec.kind != "counter_jump":
                kinds.setdefault(a.spec.kind, []).append(a.spec)

        def hit(kind: str, name: str) -> FaultSpec | None:
            return next((s for s in kinds.get(kind, ()) if name in s.frames), None)

        now: list[Frame] = []
        reorder_now: list[Frame] = []
        for fid, name, data in frames:
            if hit("drop", name):
                continue
            if hit("bad_crc", name):
                data = bytes([data[0] ^ 0x5A]) + data[1:]
            d = hit("delay", name)
            if d:
                held.append((t + d.delay_s, (fid, name, data)))
                continue
            if allow_reorder and hit("reorder", name):
                reorder_now.append((fid, name, data))
                continue
            now.append((fid, name, data))
            if hit("duplicate", name):
                now.append((fid, name, data))
        out.extend(now)
        if allow_reorder:
            # Hold one sample's frames and send them after the next sample's: pairwise swaps.
            if reorder_now and not self._reorder_buffer:
                self._reorder_buffer = reorder_now
            else:
                out.extend(reorder_now)
                out.extend(self._reorder_buffer)
                self._reorder_buffer = []
        return bool(reorder_now)


# ----------------------------------------------------------------------------- host-side faults
#: Faults of the controller's host rather than the bus or the MCU (`hil_sim.fault_matrix` injects them).
HOST_KINDS = ("policy_replaced", "log_disk_full", "overrun_burst")


class FullDisk:
    """A filesystem at capacity, for the device's log file only: while installed, `os.write` on the log's
    descriptor fails with ENOSPC, except for the space freed by deleting files (the logger's
    ``<log>.reserve``), which later writes may use up, partial writes included, as on a real disk.

    Process-wide (patches `os.write`); `remove()` restores it. Use as a context manager or install /
    remove around the faulty interval.
    """

    def __init__(self, fd: int, freed_by: tuple = ()):
        import os as _os

        self._os = _os
        self.fd = fd
        self.watch = [(p, _os.path.getsize(p)) for p in freed_by if _os.path.exists(p)]
        self.free = 0
        self.refused = 0
        self.written = 0
        self._real = None

    def install(self) -> FullDisk:
        import errno

        os_ = self._os
        real = self._real = os_.write

        def write(fd, data):
            if fd != self.fd:
                return real(fd, data)
            for item in list(self.watch):           # deleted since: its blocks are free again
                if not os_.path.exists(item[0]):
                    self.free += item[1]
                    self.watch.remove(item)
            if self.free <= 0:
                self.refused += 1
                raise OSError(errno.ENOSPC, os_.strerror(errno.ENOSPC))
            n = real(fd, bytes(memoryview(data)[: self.free]))
            self.free -= n
            self.written += n
            return n

        os_.write = write
        return self

    def remove(self) -> None:
        if self._real is not None:
            self._os.write = self._real
            self._real = None

    def __enter__(self) -> FullDisk:
        return self.install()

    def __exit__(self, *exc) -> None:
        self.remove()


class ForeignTraffic:
    """Floods a bus with frames of other nodes (ids outside the CAN contract, 11- and 29-bit) at
    `rate_hz` frames per second from a thread, on an absolute schedule (a late wake-up sends the frames
    that are due). `sent` counts them; `start()` / `stop()`."""

    def __init__(self, bus, rate_hz: float = 5000.0, contract_ids=(), seed: int = 0, extended_share: float = 0.2):
        import random
        import threading

        self.bus, self.rate_hz = bus, rate_hz
        self.sent = 0
        self.errors = 0
        self._rng = random.Random(seed)
        taken = set(contract_ids)
        self._ids = [i for i in range(0x200, 0x7FF) if i not in taken]
        self._ext = extended_share
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foreign-traffic", daemon=True)
        self.wall_s = 0.0

    def start(self) -> ForeignTraffic:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        import time

        import can

        rng = self._rng
        msgs = []
        for _ in range(256):
            ext = rng.random() < self._ext
            msgs.append(can.Message(arbitration_id=rng.randrange(1 << 29) if ext else rng.choice(self._ids),
                                    is_extended_id=ext, data=bytes(rng.randrange(256) for _ in range(8))))
        t0 = time.perf_counter()
        k = 0
        send_many = getattr(self.bus, "send_many", None)  # device.localbus: what is due in one write
        while not self._stop.is_set():
            due = int((time.perf_counter() - t0) * self.rate_hz)
            if send_many is not None and k < due:
                try:
                    send_many([msgs[i & 255] for i in range(k, due)])
                    self.sent += due - k
                except Exception:  # noqa: BLE001 - counted; a flood must not stop on one error
                    self.errors += due - k
                k = due
            while k < due:
                try:
                    self.bus.send(msgs[k & 255])
                    self.sent += 1
                except Exception:  # noqa: BLE001 - counted; a flood must not stop on one error
                    self.errors += 1
                k += 1
            time.sleep(0.001)
        self.wall_s = time.perf_counter() - t0
