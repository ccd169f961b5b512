"""MCU emulator: the orthosis microcontroller, as the PC sees it over CAN.

Every MCU sample (`tick(t)`, default 1 kHz) it
  1. reads what the PC sent (ACT_COMMAND, PC_CONTROL, PC_HEARTBEAT), checking E2E like firmware:
     a frame with a bad CRC / length / id or a repeated alive counter is ignored and counted;
  2. runs its state machine and the heartbeat watchdog (vents when PC heartbeats stop);
  3. applies the latest command to the plant's actuator (Valve 1 = drive, 0 = vent);
  4. samples the plant's truth through the sensor models and sends ENCODER, LOADCELL, FT_CUFF,
     FSR_RIGHT (and FSR_LEFT) with one shared SampleId, plus MCU_STATUS at 100 Hz.
Fault injection (`hil_sim.faults`) hooks into steps 1, 3 and 4.

States (MCU_STATUS.McuState): 0 boot, 1 ready, 2 active, 3 vented (watchdog / command timeout, latched
until PC_CONTROL.ResetFault or an Enable 0 -> 1 edge), 4 fault (e-stop, latched until ResetFault).
The actuator is driven only in `active`. `FaultFlags` bits are the `FLAG_*` constants below.
Times are the simulation clock in seconds (`t`), passed in by the pacing loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import IntEnum

import can

from device.protocol import CounterChecker, FrameError, load_contract
from hil_sim.faults import FaultInjector, Frame
from hil_sim.plant import Plant, SensorTruth
from hil_sim.sensor_models import SensorSuite

FLAG_HEARTBEAT_TIMEOUT = 0x01   # PC heartbeats stopped for > heartbeat_timeout_s: vented
FLAG_COMMAND_TIMEOUT = 0x02     # no valid ACT_COMMAND for > command_timeout_s while active: vented
FLAG_E2E_ERROR = 0x04           # a PC frame failed the E2E check since the last ResetFault
FLAG_ESTOP = 0x08               # PC_CONTROL.EStop seen: fault state
FLAG_RESET = 0x10               # the MCU rebooted since the last ResetFault


class McuMode(IntEnum):
    BOOT = 0
    READY = 1
    ACTIVE = 2
    VENTED = 3
    FAULT = 4


@dataclass(frozen=True)
class McuConfig:
    """MCU emulator settings. Rates in Hz, times in s."""

    rate_hz: float = 1000.0
    status_rate_hz: float = 100.0
    heartbeat_timeout_s: float = 0.05
    command_timeout_s: float = 0.1
    boot_s: float = 0.02
    send_fsr_left: bool = True
    assist: bool = True            # False: commands are acknowledged but never drive the actuator

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.status_rate_hz <= 0 or self.status_rate_hz > self.rate_hz:
            raise ValueError(f"need 0 < status_rate_hz <= rate_hz, got {self.status_rate_hz}, {self.rate_hz}")
        if self.heartbeat_timeout_s <= 0 or self.command_timeout_s <= 0 or self.boot_s < 0:
            raise ValueError("timeouts must be > 0 and boot_s >= 0")


@dataclass
class McuStats:
    frames_sent: int = 0
    frames_received: int = 0          # every frame read from the bus (good or bad)
    rx_bad: int = 0                   # failed decode (CRC, length, unknown id)
    rx_repeated: int = 0              # alive counter repeated: ignored
    rx_jumped: int = 0                # alive counter jumped: accepted, counted
    commands_applied: int = 0
    commands_ignored: int = 0         # valid ACT_COMMAND outside the active state
    watchdog_trips: int = 0
    samples: int = 0
    error_frames_sent: int = 0


class McuEmulator:
    """One emulated MCU on `bus`, driving `plant`. Call `tick(t)` once per MCU period."""

    SENSOR_FRAMES = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT")

    def __init__(self, bus: can.BusABC, plant: Plant, sensors: SensorSuite | None = None,
                 config: McuConfig | None = None, faults: FaultInjector | None = None, contract=None):
        self.bus = bus
        self.plant = plant
        self.sensors = sensors or SensorSuite()
        self.cfg = config or McuConfig()
        self.faults = faults or FaultInjector()
        self.db = contract or load_contract()
        self._ids = {f.name: f.frame_id for f in self.db.frames}
        self._id_act = self._ids["ACT_COMMAND"]
        self._enc = {n: (self._ids[n], self._raw_encoder(n)) for n in self.SENSOR_FRAMES + ("MCU_STATUS",)}
        self._status_every = max(1, int(round(self.cfg.rate_hz / self.cfg.status_rate_hz)))
        self.stats = McuStats()
        self.reset_count = 0
        #: sample id -> wall time (time.time(), s) its last sensor frame was sent. End-to-end latency =
        #: bus timestamp of the ACT_COMMAND carrying that sample id (time.time() at the PC's send on
        #: virtual / remote buses) minus this; `poll_latencies_ns` is measured when this MCU reads it.
        self.sent_wall: dict[int, float] = {}
        self.latencies_ns: list[int] = []
        self.poll_latencies_ns: list[int] = []
        self._rx_stamp: dict[bytes, float] = {}
        self.command_log: list[tuple[float, int, float, int]] = []   # (t, sample_id, command, valve)
        self._power_up(0.0)
        self.reset_count = 0

    # ------------------------------------------------------------------ lifecycle
    def _power_up(self, t: float) -> None:
        self.mode = McuMode.BOOT
        self.t_boot = t
        self._now = t
        self._boot_s = self.cfg.boot_s
        self.flags = 0
        self.counters = {n: 0 for n in self._ids}
        self.sample_id = 0
        self._tick_index = 0
        self.rx_counters = CounterChecker()
        self.last_heartbeat_t: float | None = None
        self.last_command_t: float | None = None
        self.enable = False
        self.command = 0.0
        self.valve = 0
        self.vented_since: float | None = t
        self.plant.vent()

    def _reset(self, t: float, boot_s: float) -> None:
        self._power_up(t)
        self.reset_count = (self.reset_count + 1) % 256
        self.flags |= FLAG_RESET
        self._boot_s = boot_s

    @property
    def uptime_ms(self) -> int:
        return int(round((self._now - self.t_boot) * 1000.0)) % 65536

    # ------------------------------------------------------------------ one MCU period
    def tick(self, t: float, truth: SensorTruth | None = None) -> None:
        """Run one MCU period at sim time `t` (s): receive, supervise, actuate, sample and send."""
        self._now = t
        truth = truth or self.plant.truth()
        f = self.faults
        f.update(t, truth)
        for spec in f.just_started("mcu_reset"):
            self._reset(t, spec.boot_s)
        bus_off = f.is_active("bus_off")
        self._receive(t, bus_off)
        self._supervise(t)
        self._actuate(t)
        if self.vented_since is not None:
            for rec in f.records:
                if rec.mcu_vented_t is None:
                    rec.mcu_vented_t = max(t, rec.injected_t)
        if bus_off:
            if any(s.error_frames for s in f.active_specs("bus_off")):
                self.bus.send(can.Message(is_error_frame=True, is_extended_id=False, dlc=0))
                self.stats.error_frames_sent += 1
            self._tick_index += 1
            return
        frames: list[Frame] = []
        if self.mode is not McuMode.BOOT:
            frames += self._sensor_frames(truth)
        if self._tick_index % self._status_every == 0:
            frames.append(self._status_frame())
        self._send(f.tx(t, frames))
        self._tick_index += 1

    def drain(self, t: float) -> None:
        """Read and apply what the PC sent, without sampling or sending (end of a lockstep run)."""
        self._now = t
        self._receive(t, self.faults.is_active("bus_off"))
        self._supervise(t)
        self._actuate(t)

    # ------------------------------------------------------------------ receive side
    def _receive(self, t: float, bus_off: bool) -> None:
        batch: list[Frame] = []
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            self.stats.frames_received += 1
            if bus_off or msg.is_error_frame:
                continue
            data = bytes(msg.data)
            if msg.arbitration_id == self._id_act:
                self._rx_stamp[data] = msg.timestamp
            batch.append((msg.arbitration_id, "", data))
        named = []
        for fid, _, data in batch:
            try:
                name = self.db.frame_name(fid)
            except FrameError:
                name = ""
            named.append((fid, name, data))
        for fid, _name, data in self.faults.rx(t, named):
            self._handle(t, fid, data)

    def _handle(self, t: float, fid: int, data: bytes) -> None:
        try:
            dec = self.db.decode(fid, data)
        except FrameError:
            self.stats.rx_bad += 1
            self.flags |= FLAG_E2E_ERROR
            return
        if dec.name not in ("ACT_COMMAND", "PC_CONTROL", "PC_HEARTBEAT"):
            return   # another MCU frame (e.g. a second simulator); not for us
        verdict = self.rx_counters.check(fid, dec.counter)
        if verdict.kind == "repeated":
            self.stats.rx_repeated += 1
            self.flags |= FLAG_E2E_ERROR
            return
        if verdict.kind == "jumped":
            self.stats.rx_jumped += 1
        s = dec.signals
        if dec.name == "PC_HEARTBEAT":
            if not self.faults.is_active("heartbeat_loss"):
                self.last_heartbeat_t = t
        elif dec.name == "PC_CONTROL":
            self._control(t, bool(s["Enable"]), bool(s["EStop"]), bool(s["ResetFault"]))
        else:
            stamp = self._rx_stamp.pop(data, None)
            sent = self.sent_wall.pop(dec.sample_id, None)
            if sent is not None:
                now = time.time()
                self.poll_latencies_ns.append(int((now - sent) * 1e9))
                if stamp and sent <= stamp <= now:
                    self.latencies_ns.append(int((stamp - sent) * 1e9))
            if self.mode is not McuMode.ACTIVE:
                self.stats.commands_ignored += 1
            self.last_command_t = t
            self.command = float(s["Command"])
            self.valve = int(s["Valve"])
            self.command_log.append((t, dec.sample_id, self.command, self.valve))

    def _control(self, t: float, enable: bool, estop: bool, reset_fault: bool) -> None:
        rising = enable and not self.enable
        self.enable = enable
        if estop:
            self.mode = McuMode.FAULT
            self.flags |= FLAG_ESTOP
            return
        if reset_fault and self.mode in (McuMode.VENTED, McuMode.FAULT, McuMode.READY, McuMode.ACTIVE):
            self.flags = 0
            if self.mode in (McuMode.VENTED, McuMode.FAULT):
                self.mode = McuMode.READY
        if self.mode is McuMode.VENTED and rising:
            self.flags &= ~(FLAG_HEARTBEAT_TIMEOUT | FLAG_COMMAND_TIMEOUT)
            self.mode = McuMode.READY
        if self.mode is McuMode.READY and enable and self._heartbeat_fresh(t):
            self.mode = McuMode.ACTIVE
            self.last_command_t = t
        elif self.mode is McuMode.ACTIVE and not enable:
            self.mode = McuMode.READY

    def _heartbeat_fresh(self, t: float) -> bool:
        return self.last_heartbeat_t is not None and t - self.last_heartbeat_t <= self.cfg.heartbeat_timeout_s

    # ------------------------------------------------------------------ state machine + actuator
    def _supervise(self, t: float) -> None:
        if self.mode is McuMode.BOOT:
            if t - self.t_boot >= self._boot_s:
                self.mode = McuMode.READY
            return
        if self.mode is McuMode.ACTIVE:
            if not self._heartbeat_fresh(t):
                self.mode = McuMode.VENTED
                self.flags |= FLAG_HEARTBEAT_TIMEOUT
                self.stats.watchdog_trips += 1
            elif self.last_command_t is None or t - self.last_command_t > self.cfg.command_timeout_s:
                self.mode = McuMode.VENTED
                self.flags |= FLAG_COMMAND_TIMEOUT
                self.stats.watchdog_trips += 1

    def _actuate(self, t: float) -> None:
        if self.faults.is_active("actuator_stuck"):
            return                                   # the valve does not move, whatever we ask
        if self.mode is McuMode.ACTIVE and self.valve == 1:
            # Unassisted baseline (assist=False): the command is acknowledged, the actuator stays empty.
            self.plant.set_actuator_command(self.command if self.cfg.assist else 0.0)
            self.stats.commands_applied += 1
            self.vented_since = None
        elif self.vented_since is None:
            self.plant.vent()
            self.vented_since = t

    # ------------------------------------------------------------------ transmit side
    def _raw_encoder(self, name: str):
        enc = getattr(self.db, "encode_raw", None)
        if enc is None:   # pragma: no cover - older codec: SI path reproduces the same codes
            spec = self.db.frame(name)
            factors = {s.name: s.factor for s in spec.signals}
            return lambda codes, c, s: self.db.encode(name, {k: v * factors[k] for k, v in codes.items()}, c, s)
        return lambda codes, c, s: enc(name, codes, c, s)

    def _next_counter(self, name: str) -> int:
        c = (self.counters[name] + self.faults.counter_skip(name)) % 16
        self.counters[name] = (c + 1) % 16
        return c

    def _sensor_frames(self, truth: SensorTruth) -> list[Frame]:
        raw = self.faults.mutate_codes(self.sensors.sample(truth))
        sid = self.sample_id
        self.sample_id = (sid + 1) % 4096
        self.stats.samples += 1
        out = []
        for name, codes in raw.frames.items():
            if name == "FSR_LEFT" and not self.cfg.send_fsr_left:
                continue
            fid, enc = self._enc[name]
            out.append((fid, name, enc(codes, self._next_counter(name), sid)))
        self._last_sid = sid
        return out

    def _status_frame(self) -> Frame:
        fid, enc = self._enc["MCU_STATUS"]
        codes = {"McuState": int(self.mode), "FaultFlags": self.flags & 0xFF, "ResetCount": self.reset_count,
                 "UptimeMs": self.uptime_ms}
        sid = (self.sample_id - 1) % 4096
        return (fid, "MCU_STATUS", enc(codes, self._next_counter("MCU_STATUS"), sid))

    def _send(self, frames: list[Frame]) -> None:
        last_sensor_sid = None
        for fid, name, data in frames:
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            self.stats.frames_sent += 1
            if name in self.SENSOR_FRAMES:
                last_sensor_sid = (data[1] >> 4) | (data[2] << 4)
        if last_sensor_sid is not None:
            self.sent_wall[last_sensor_sid] = time.time()
            if len(self.sent_wall) > 4096:
                self.sent_wall.pop(next(iter(self.sent_wall)))
        if len(self._rx_stamp) > 256:
            self._rx_stamp.clear()
