"""A scripted MCU on a python-can bus: synthetic periodic gait in, actuator command out.

Stands in for the orthosis MCU (or the HIL simulator) in tests and the early demo. It sends, per
sample, ENCODER, LOADCELL, FT_CUFF and FSR_RIGHT with one shared sample id (raw codes, INTERFACES.md
§6 nominal sensor models), MCU_STATUS at 100 Hz, and reacts to PC_CONTROL / ACT_COMMAND /
PC_HEARTBEAT like the firmware would: READY until enabled, ACTIVE while enabled, VENTED (valve open to
air, command ignored) when the PC heartbeat is missing for `pc_timeout_s`, FAULT on e-stop until a
ResetFault pulse. The cable force follows the command through a pure delay and a first-order lag.

Gait (stride `stride_s`, phase 0 at right heel strike): orthosis angle in rad (dorsiflexion +),
vertical GRF of the right foot in BW split into heel and forefoot.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Optional

import can

from device.busio import _virtual_send, make_drain
from device.protocol import Contract, FrameError, load_contract

__all__ = ["GaitScript", "ScriptedMcu", "gait_sample"]

FSR_F_HALF_N = 600.0


@dataclass(frozen=True)
class GaitScript:
    """Synthetic gait and actuator parameters (s, rad, N)."""

    stride_s: float = 1.1
    body_weight_n: float = 706.3
    stance_fraction: float = 0.6
    angle_amplitude_rad: float = 0.15
    actuator_delay_s: float = 0.08
    actuator_tau_s: float = 0.05
    max_cable_force_n: float = 600.0
    pc_timeout_s: float = 0.1


def gait_sample(t_s: float, g: GaitScript) -> tuple[float, float, float]:
    """(orthosis angle rad, right heel GRF N, right forefoot GRF N) at time `t_s`."""
    ph = (t_s / g.stride_s) % 1.0
    angle = g.angle_amplitude_rad * math.sin(2 * math.pi * ph) + 0.05 * math.sin(4 * math.pi * ph + 1.0)
    heel = fore = 0.0
    if ph < g.stance_fraction:
        s = ph / g.stance_fraction
        total = 1.1 * g.body_weight_n * math.sin(math.pi * s)
        heel, fore = total * (1.0 - s), total * s
    return angle, heel, fore


def _fsr_code(force_n: float) -> int:
    f = max(force_n, 0.0)
    return min(4095, int(round(4095 * f / (f + FSR_F_HALF_N))))


class ScriptedMcu:
    """The scripted MCU. Drive it with `step(t_s)` (lockstep) or `start()` / `stop()` (own thread)."""

    def __init__(self, bus: can.BusABC, script: GaitScript = GaitScript(), codec: Optional[Contract] = None,
                 rate_hz: float = 500.0) -> None:
        self.bus = bus
        self.g = script
        self.codec = codec or load_contract()
        self.rate_hz = rate_hz
        self.sample_id = 0
        self.counters: dict[str, int] = {}
        self.state = 1  # READY
        self.reset_count = 0
        self.enabled = False
        self.command = 0.0
        self.valve = 0
        self.cable_force = 0.0
        self.last_pc_s: Optional[float] = None
        self.frames_sent = 0
        self.received: list[tuple[str, dict]] = []
        self.commands: list[tuple[float, float, int, int]] = []  # (t, command, valve, sample_id)
        self._queue: deque[tuple[float, float]] = deque()
        self._next_status = 0.0
        self._t_last: Optional[float] = None
        self.corrupt_next_crc = 0  # fault injection: corrupt the CRC of this many next frames
        self.silent = False  # fault injection: send nothing
        self.status_silent = False  # fault injection: no MCU_STATUS
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        # the loop's own bus fast paths (device.busio): one drain per poll, and for a virtual bus a send
        # without python-can's deepcopy (lighter on the thread it shares with a co-simulated controller)
        self._encoders = {f.name: self.codec.encoder(f.name) for f in self.codec.frames}
        self._ids = {f.name: f.frame_id for f in self.codec.frames}
        self._fast_send = _virtual_send(bus)
        self._msg = can.Message(is_extended_id=False, dlc=8)
        self._drain = make_drain(bus)

    def _send(self, name: str, signals: dict, sample_id: int = 0) -> None:
        c = self.counters.get(name, 0)
        self.counters[name] = (c + 1) & 0xF
        data = self._encoders[name](signals, c, sample_id)
        if self.corrupt_next_crc > 0:
            self.corrupt_next_crc -= 1
            data = bytes((data[0] ^ 0x5A,)) + data[1:]
        if self._fast_send is not None:  # a virtual bus: what VirtualBus.send does, lighter (device.busio)
            msg = self._msg
            msg.arbitration_id = self._ids[name]
            msg.data = data
            self._fast_send(msg)
        else:
            self.bus.send(can.Message(arbitration_id=self._ids[name], data=bytearray(data), is_extended_id=False))
        self.frames_sent += 1

    def poll(self, t_s: float) -> None:
        """Handle every PC frame waiting on the bus."""
        for msg in self._drain(1 << 16):
            try:
                dec = self.codec.decode(msg.arbitration_id, bytes(msg.data))
            except FrameError:
                continue
            self.received.append((dec.name, dec.signals))
            s = dec.signals
            if dec.name in ("PC_HEARTBEAT", "ACT_COMMAND", "PC_CONTROL"):
                self.last_pc_s = t_s
            if dec.name == "PC_CONTROL":
                if s["EStop"] >= 0.5:
                    self.state = 4
                elif s["ResetFault"] >= 0.5 and self.state == 4:
                    self.state = 1
                self.enabled = s["Enable"] >= 0.5
            elif dec.name == "ACT_COMMAND":
                self.command, self.valve = s["Command"], int(s["Valve"])
                self.commands.append((t_s, self.command, self.valve, dec.sample_id))

    def _actuator(self, t_s: float) -> None:
        """Cable force: command delayed by actuator_delay_s, then a first-order lag."""
        drive = self.state == 2 and self.valve == 1
        self._queue.append((t_s, self.command if drive else 0.0))
        u = 0.0
        while self._queue and self._queue[0][0] <= t_s - self.g.actuator_delay_s:
            u = self._queue.popleft()[1]
        dt = 0.0 if self._t_last is None else t_s - self._t_last
        self._t_last = t_s
        target = u * self.g.max_cable_force_n
        a = 1.0 - math.exp(-dt / self.g.actuator_tau_s) if dt > 0 else 0.0
        self.cable_force += a * (target - self.cable_force)
        if not drive:
            self.cable_force = 0.0 if self.state in (3, 4) else self.cable_force

    def step(self, t_s: float) -> None:
        """One MCU sample at time `t_s` (s): handle PC frames, update state, send the sensor frames."""
        self.poll(t_s)
        if self.state != 4:
            pc_alive = self.last_pc_s is not None and t_s - self.last_pc_s <= self.g.pc_timeout_s
            if not pc_alive:
                self.state = 3 if self.last_pc_s is not None else 1
            else:
                self.state = 2 if self.enabled else 1
        self._actuator(t_s)
        if self.silent:
            return
        angle, heel, fore = gait_sample(t_s, self.g)
        sid = self.sample_id
        self.sample_id = (sid + 1) % 4096
        self._send("ENCODER", {"EncCount": angle}, sid)
        self._send("LOADCELL", {"LcCode": max(min(self.cable_force, 838.0), -838.0)}, sid)
        self._send("FT_CUFF", {"FxCode": 0.05 * self.cable_force, "FyCode": 0.0, "MzCode": 0.0}, sid)
        self._send("FSR_RIGHT", {"HeelCode": _fsr_code(heel), "ForeCode": _fsr_code(fore)}, sid)
        if t_s >= self._next_status and not self.status_silent:
            self._next_status = t_s + 0.01
            self._send("MCU_STATUS", {"McuState": self.state, "FaultFlags": 0, "ResetCount": self.reset_count,
                                      "UptimeMs": int(t_s * 1000) & 0xFFFF})

    # ------------------------------------------------------------------ own thread
    def start(self) -> None:
        """Run `step()` at `rate_hz` in a background thread until `stop()`."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="scripted-mcu", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            self.step(time.monotonic() - t0)
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
