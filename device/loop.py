"""The soft real-time control loop.

`Controller.step(now_ns)` is one control period: drain the bus (non-blocking), decode and check E2E,
assemble consistent samples, build the observation, compensate the actuator delay, run the policy,
apply safety, and send ACT_COMMAND (every period, tagged with the sample id it was computed from),
PC_HEARTBEAT (100 Hz) and PC_CONTROL (on change and at 10 Hz). `run()` paces `step()` on absolute
deadlines; a HIL lockstep driver calls `step()` directly with its own clock.

Two rates. The loop rate (`rate_hz`) drives everything per sample and per period: decoding, the
observation (velocity filters integrate every sample), delay compensation, the NaN / range checks,
safety (rate limits, timeouts) and the command frame. The policy runs at the period it was trained at
(`policy.control_period_s`, e.g. 0.005 s = 200 Hz) on its own absolute grid, at the loop period
nearest each policy deadline (within half a loop period before it), and its action is held (zero-order
hold, as in training) in between. With a 2 ms loop and a 5 ms policy that is 4 / 6 ms alternately,
200 Hz on average, never drifting; with a 1 ms loop exactly every 5th period. A policy period no longer
than the loop period (within 5 %) evaluates every period.

Nothing raises out of `step()` or `run()`: any exception becomes a latched fault with the safe output
(command 0, Valve = 0 vent) in the same period, and is logged.
Times: host monotonic clock, integer ns. Commands: activation 0..1.
"""

from __future__ import annotations

import gc
import math
import os
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Optional, Protocol

import can

from device.busio import make_drain, make_send
from device.calibration import Calibration
from device.config import DeviceConfig
from device.delay import DelayCompensator, make_compensator
from device.logging.cycle import expand_cycle
from device.observation import OBSERVATION_NAMES, ObservationBuilder, Sample, SampleAssembler
from device.plausibility import ActuatorVentDetector, StuckEncoderDetector
from device.protocol import Contract, CounterChecker, FrameError
from device.protocol.counter import JUMPED, REPEATED
from device.protocol.counter import OK as COUNTER_OK
from device.safety import CycleInputs, SafetySupervisor, State, first_limit_violation, first_non_finite
from device.timing import (
    DeadlinePacer,
    SchedulingState,
    TimingStats,
    TimingSummary,
    apply_realtime,
    set_thread_fifo,
)

__all__ = [
    "Controller",
    "CycleOutput",
    "Logger",
    "Policy",
    "RunSummary",
    "SetupError",
    "build_controller",
    "load_calibration_for",
    "load_policy_for",
    "open_bus",
]

HEARTBEAT_PERIOD_NS = 10_000_000  # PC_HEARTBEAT at 100 Hz
CONTROL_PERIOD_NS = 100_000_000  # PC_CONTROL refresh at 10 Hz (plus on change)
FOREIGN_LOG_PER_S = 100  # foreign frames logged per second at most (a flood must not crowd ours out of the log)
_STATE_NAMES = {st: st.name for st in State}  # (Enum.name is a slow descriptor)
GC_YOUNG_PERIOD_NS = 20_000_000  # realtime.gc_manual: generation 0 collected every 20 ms, in the slack
GC_OLD_EVERY = 10  # ... and generation 1 every 10th time (200 ms)
WARM_MARGIN_NS = 20_000  # realtime.warm_spin: the last dry run ends at least this long before the deadline
WRITER_GUARD_NS = 50_000  # the log writer's window closes this long before the pre-deadline wake-up
MCU_RESET_GRACE_NS = 50_000_000  # after a fault reset, MCU FAULT reports this young are stale
SENSOR_FRAMES = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT")
_ZERO8 = bytes(8)
_IDS_STRUCTS: dict[int, struct.Struct] = {}


class _NoTail(Exception):
    """(Never raised: `Controller._tail_committed` where no compiled tail runs.)"""


def _ids_struct(n: int) -> struct.Struct:
    """``struct.Struct('<nH')``, cached per n (the receive kernel's id array)."""
    st = _IDS_STRUCTS.get(n)
    if st is None:
        st = _IDS_STRUCTS[n] = struct.Struct(f"<{n}H")
    return st


class Policy(Protocol):
    """What the loop needs of a policy: the action vector for one observation (contract units)."""

    def run(self, obs: Any) -> Any: ...


class Logger(Protocol):
    """What the loop needs of the logger: non-blocking `log(topic, t_ns, message_dict)`."""

    def log(self, topic: str, t_ns: int, message: dict) -> Any: ...


class CycleOutput(NamedTuple):
    """What one `step()` sent: command (0..1), valve (1 drive / 0 vent), lifecycle state, sample id.
    (A tuple: built every period, ~4x cheaper than a dataclass.)"""

    command: float
    valve: int
    state: State
    sample_id: int


@dataclass
class RunSummary:
    """Counts and timing of a run (`/run/summary`)."""

    frames_received: int
    frames_logged: int
    frames_sent: int
    e2e_errors: int
    bus_errors: int
    samples: int
    final_state: str
    final_reason: str
    faults: int
    timing: Optional[TimingSummary] = None
    realtime_notes: list[str] = field(default_factory=list)
    foreign_frames: int = 0  # received with ids outside the contract (ignored)
    foreign_unlogged: int = 0  # of those, not logged (beyond FOREIGN_LOG_PER_S); received = logged + this
    backends: dict[str, Optional[str]] = field(default_factory=dict)  # which code paths ran: rx, step, note

    def as_dict(self) -> dict:
        return {
            "frames_received": self.frames_received,
            "frames_logged": self.frames_logged,
            "frames_sent": self.frames_sent,
            "e2e_errors": self.e2e_errors,
            "bus_errors": self.bus_errors,
            "samples": self.samples,
            "final_state": self.final_state,
            "final_reason": self.final_reason,
            "faults": self.faults,
            "timing": None if self.timing is None else self.timing.as_dict(),
            "realtime_notes": list(self.realtime_notes),
            "foreign_frames": self.foreign_frames,
            "foreign_unlogged": self.foreign_unlogged,
            "backends": dict(self.backends),
        }


class Controller:
    """One device controller bound to a bus, a policy, a calibration, a codec and a logger."""

    def __init__(
        self,
        config: DeviceConfig,
        bus: can.BusABC,
        policy: Policy,
        codec: Contract,
        calibration: Optional[Calibration] = None,
        logger: Optional[Logger] = None,
        clock: Callable[[], int] = time.monotonic_ns,
        rx_kernel: Optional[bool] = None,
        step_kernel: Optional[bool] = None,
    ) -> None:
        """`rx_kernel`: use the compiled receive path (`device.rx_kernel`): None = where it is available
        (``AFO_DEVICE_KERNEL=python`` turns it off), False = never, True = required (raises
        `SetupError` where it cannot be used). `step_kernel`: on the compiled receive path, also fuse the
        observation, delay compensation, plausibility and range checks and the drain's log events into
        the same call (`device.step_kernel`, a CPython extension): None = where it is available and the
        config allows it (delay mode none / scale_shift), False = the `device.rx_kernel` path, True =
        required (`SetupError` where it cannot be used)."""
        self.config = config
        self.bus = bus
        self.policy = policy
        self.codec = codec
        self.calibration = calibration if calibration is not None else Calibration(
            body_weight_n=config.sensors.body_weight_n
        )
        self._log_cycle: Optional[Callable[[int, list], Any]] = None
        self.logger = logger  # (property: also binds the logger's log_cycle, if it has one)
        self._ev: list = []  # this period's log events (device.logging.cycle), handed over once per period
        self.clock = clock
        self.period_ns = config.period_ns
        sensors = config.sensors
        optional = tuple(f for f in SENSOR_FRAMES if f not in sensors.required_frames)
        self.assembler = SampleAssembler(sensors.required_frames, optional)
        nominal_dt = 1.0 / (sensors.mcu_rate_hz or config.rate_hz)
        self.observation = ObservationBuilder(sensors, self.calibration, nominal_dt)
        self.delay: DelayCompensator = make_compensator(
            config.delay,
            self.calibration.actuator.delay_s,
            nominal_dt,
            sensors.heel_strike_bw,
            sensors.default_stride_s,
        )
        self.safety = SafetySupervisor(config.safety, 1.0 / config.rate_hz)
        # policy decimation (see the module docstring): absolute policy deadlines, action held between
        self.policy_period_ns = int(round(config.policy.control_period_s * 1e9))
        self._policy_every_cycle = self.policy_period_ns <= 1.05 * self.period_ns
        self._policy_slack_ns = self.period_ns // 2
        self._next_policy_ns: Optional[int] = None
        self.policy_evaluations = 0
        self.policy_evaluated = False  # whether the last step() evaluated the policy
        self.counters = CounterChecker()
        self.stats = TimingStats()
        self._inp = CycleInputs()
        lim = config.safety.sensor_limits
        self._obs_limits = [(OBSERVATION_NAMES.index(k), lo, hi, k) for k, (lo, hi) in lim.items()
                            if k in OBSERVATION_NAMES]
        self._si_limits = {k: v for k, v in lim.items() if k not in OBSERVATION_NAMES}
        # ids
        fid = codec.frame_id
        self._id_status = fid("MCU_STATUS")
        self._id_pc_control = fid("PC_CONTROL")
        self._sensor_ids = {fid(n) for n in SENSOR_FRAMES}
        self._decoders = {f.frame_id: codec.decoder(f.frame_id) for f in codec.frames}
        self._enc_act, self._enc_hb, self._enc_ctl = command_encoders(codec)
        self._id_act = fid("ACT_COMMAND")
        self._id_hb = fid("PC_HEARTBEAT")
        self._id_ctl = fid("PC_CONTROL")
        self._tx_counter = {self._id_act: 0, self._id_hb: 0, self._id_ctl: 0}
        self._msg = can.Message(is_extended_id=False, dlc=8)
        self._drain_bus = make_drain(bus)
        self._send_bus = make_send(bus)
        self._max_frames = config.realtime.max_frames_per_cycle
        self._auto_start = config.safety.auto_start
        self._rx: Any = None  # device.rx_kernel.RxKernel, when the compiled receive path is used
        self.rx_kernel_note: Optional[str] = None  # why not, when it is not
        self._si_names: dict[int, tuple[str, ...]] = {}
        self._step: Any = None  # device.step_kernel.StepKernel, when the fused kernel is used
        self.step_kernel_note: Optional[str] = None  # why not, when it is not
        self._stuck = StuckEncoderDetector(self.calibration.body_weight_n)
        if rx_kernel is not False:
            self._setup_rx_kernel(sensors.required_frames, required=bool(rx_kernel))
        if step_kernel and rx_kernel is False:
            raise SetupError("step_kernel=True needs the compiled receive path (rx_kernel not False)")
        if step_kernel is not False and self._rx is not None:
            self._setup_step_kernel(required=bool(step_kernel))
        elif step_kernel:
            raise SetupError(f"the fused step kernel was required but cannot be used: no compiled receive "
                             f"path ({self.rx_kernel_note})")
        # the afo-local bus hands the fused kernel its wire records (no tuple per frame; device.localbus)
        # and takes the command frames as records written by one compiled call
        self._drain_records = getattr(bus, "drain_records", None) if (
            self._step is not None and callable(getattr(bus, "frames_of", None))) else None
        self._send_plain: Optional[Callable[[int, bytes], None]] = None
        if self._step is not None and callable(getattr(bus, "plain_sender", None)):
            from device.step_kernel import record_sender

            self._send_plain = bus.plain_sender(record_sender())
        # the period's tail (safety supervisor, _watch, _transmit, _emit) in the same extension, where the
        # fused kernel runs (device.step_kernel.Tail; the Python tail below stays the reference)
        self._tail: Optional[Callable[[Any, int], Optional[CycleOutput]]] = None
        self.tail_kernel_note: Optional[str] = None  # why not, when the fused kernel runs without it
        self._tail_committed: type = _NoTail  # device.step_kernel.TailCommitted where the C tail runs
        if self._step is not None:
            self._setup_tail()
        self._warm_frames: dict[int, Any] = {}  # last good payload per sensor id (see dry_run)
        self._warm_sample: Optional[Sample] = None
        # state
        self.frames_received = 0
        self.frames_sent = 0
        self.e2e_errors = 0
        self.bus_errors = 0
        self.foreign_frames = 0  # frames with ids outside the contract (ignored)
        self.foreign_unlogged = 0
        self._foreign_window = (0, 0)  # (second, foreign frames logged in it)
        self.samples = 0
        self.sample_id = 0
        self.obs: Optional[list[float]] = None
        self.obs_policy: Optional[list[float]] = None
        self.raw_action = 0.0
        self._t0: Optional[int] = None
        self._next_hb = 0
        self._next_ctl = 0
        self._last_ctl: Optional[tuple[int, int, int]] = None
        self._reset_pulse = False
        self._reset_pending = False
        self._ignore_mcu_fault_until = 0
        self._estop_request = False
        self._stop_request = threading.Event()
        self._stopping = False  # = _stop_request.is_set(), as a plain attribute for step()
        self._pending_overrun = False
        self._logged_transitions = 0
        self.cycle = 0
        self.last_output = CycleOutput(0.0, 0, self.safety.state, 0)
        self.realtime_notes: list[str] = []
        self._log_failure: Optional[str] = None  # the logger broke: latched fault (see _watch)
        self._stuck_reason: Optional[str] = None
        self._vent_check = ActuatorVentDetector()
        self._pacer: Optional[DeadlinePacer] = None
        self._artifact_checked = False  # precheck_artifact() ran for the next step
        self._artifact_reason: Optional[str] = None

    def _setup_rx_kernel(self, required_frames: tuple[str, ...], required: bool) -> None:
        from device import rx_kernel

        why = rx_kernel.unavailable_reason()
        if why is None:
            try:
                self._rx = rx_kernel.RxKernel(self.codec, self.observation.model, required_frames, self._max_frames)
                self._si_names = {m: rx_kernel.si_names(m) for m in range(32)}
            except (RuntimeError, ValueError, AttributeError, TypeError) as exc:
                why = f"{type(exc).__name__}: {exc}"
        if why is not None:
            self.rx_kernel_note = why
            if required:
                raise SetupError(f"the compiled receive kernel was required but cannot be used: {why}")

    def _setup_step_kernel(self, required: bool) -> None:
        from device import step_kernel

        why = step_kernel.unavailable_reason() or step_kernel.supports(self.config)
        if why is None:
            try:
                self._step = step_kernel.StepKernel(self._rx, self.config, self.observation, self.delay, self._stuck,
                                                    self._obs_limits, self._si_limits, self.codec)
            except (RuntimeError, ValueError, AttributeError, TypeError) as exc:
                why = f"{type(exc).__name__}: {exc}"
        if why is not None:
            self.step_kernel_note = why
            if required:
                raise SetupError(f"the fused step kernel was required but cannot be used: {why}")

    def _setup_tail(self) -> None:
        from device import step_kernel

        why = step_kernel.tail_unsupported(self.config, self.codec, (self._enc_act, self._enc_hb, self._enc_ctl))
        if why is None:
            try:
                plain = self._send_plain  # afo-local (device.localbus): the kernel writes the records itself
                direct = plain is not None and all(hasattr(self.bus, a) for a in ("_plain_failed", "_closed",
                                                                                  "_send_fds"))
                self._tail = step_kernel.make_tail(
                    self.codec, self.config.safety, self.safety.period_ns, HEARTBEAT_PERIOD_NS, CONTROL_PERIOD_NS,
                    tuple(State), tuple(_STATE_NAMES[st] for st in State), CycleOutput,
                    (can.CanError, OSError, ValueError), self.bus if direct else None, plain if direct else None)
                self._tail_committed = step_kernel.tail_committed_error()
            except (RuntimeError, ValueError, AttributeError, TypeError) as exc:
                why = f"{type(exc).__name__}: {exc}"
        self.tail_kernel_note = why

    @property
    def tail_backend(self) -> str:
        """``"c"`` (the period's tail, safety + transmit, in the fused kernel, `device.step_kernel`) or
        ``"python"``."""
        return "python" if self._tail is None else "c"

    @property
    def step_backend(self) -> str:
        """``"c"`` (the fused step kernel, `device.step_kernel`) or ``"python"`` (observation, delay and
        checks in Python, after either receive path)."""
        return "python" if self._step is None else "c"

    @property
    def rx_backend(self) -> str:
        """``"c"`` (compiled receive kernel) or ``"python"`` (the reference path)."""
        return "python" if self._rx is None else "c"

    # ------------------------------------------------------------------ external requests
    def request_estop(self) -> None:
        """Operator e-stop: the next period faults to the safe state (latched)."""
        self._estop_request = True

    def request_reset(self) -> None:
        """Explicit fault reset (next period); also pulses PC_CONTROL.ResetFault to the MCU."""
        self._reset_pending = True

    def request_stop(self) -> None:
        """Graceful stop: fade the command out, vent, and let `run()` return."""
        self._stopping = True
        self._stop_request.set()

    # ------------------------------------------------------------------ logging helpers
    @property
    def logger(self) -> Optional[Logger]:
        return self._logger

    @logger.setter
    def logger(self, lg: Optional[Logger]) -> None:
        self._logger = lg
        self._log_cycle = None if lg is None else getattr(lg, "log_cycle", None)

    def _emit(self, t_ns: int) -> None:
        """Hand this period's events to the logger: one `log_cycle` call (or, for a logger without it,
        the expanded messages through `log`)."""
        ev = self._ev
        if not ev:
            return
        self._ev = []
        lg = self._logger
        if lg is None:
            return
        try:
            lc = self._log_cycle
            if lc is not None:
                lc(t_ns, ev)
            else:
                log = lg.log
                for topic, t, msg in expand_cycle(t_ns, ev):
                    log(topic, t, msg)
        except Exception as exc:  # noqa: BLE001 - the logger must never take the loop down
            self._logger_failed(exc)

    def _log(self, topic: str, t_ns: int, msg: dict) -> None:
        lg = self.logger
        if lg is not None:
            try:
                lg.log(topic, t_ns, msg)
            except Exception as exc:  # noqa: BLE001 - the logger must never take the loop down
                self._logger_failed(exc)

    def _logger_failed(self, exc: BaseException) -> None:
        self.logger = None
        self._log_failure = f"logger raised {exc!r}"
        print(f"afo-device: logging disabled after error: {exc!r}", file=sys.stderr)

    def _watch(self, now_ns: int) -> None:
        """Faults no frame shows: a stuck encoder (device.plausibility), the verified policy file
        replaced on disk, and a log that is no longer written (disk full, I/O error). Each is the safe
        state, latched; while its cause persists a reset faults again."""
        if self._stuck_reason is not None:
            self.safety.fault(now_ns, self._stuck_reason)
            self._stuck_reason = None
        force = self.observation.si.get("cable_force") if self.samples else None
        if force is not None:
            last = self.last_output
            why = self._vent_check.update(now_ns, last.command, last.valve, force)
            if why is not None:
                self.safety.fault(now_ns, why)
        if self._artifact_checked:  # the paced loop checked the file before this period's deadline
            self._artifact_checked = False
            why = self._artifact_reason
        else:
            changed = getattr(self.policy, "artifact_changed", None)
            why = None if changed is None else changed()
        if why is not None:
            self.safety.fault(now_ns, f"policy artifact changed: {why}")
        why = self._log_failure
        if why is None and self.logger is not None:
            why = getattr(self.logger, "failure", None)
            if why is not None:
                self._log_failure = why
                print(f"afo-device: log write failed ({why}): safe state, latched", file=sys.stderr)
        if why is not None:
            self.safety.fault(now_ns, f"log write failed: {why}")

    def precheck_artifact(self) -> None:
        """Check the policy file now (one `os.stat`) for the next `step()`: the paced loop calls it just
        before the deadline, so the system call, which gives the GIL to other threads, is not inside
        the period's compute. Never raises."""
        changed = getattr(self.policy, "artifact_changed", None)
        try:
            self._artifact_reason = None if changed is None else changed()
        except Exception as exc:  # noqa: BLE001 - reported as the fault of the next step
            self._artifact_reason = f"check failed: {type(exc).__name__}: {exc}"
        self._artifact_checked = True

    def _flush_transitions(self) -> None:
        tr = self.safety.transitions
        while self._logged_transitions < len(tr):
            t = tr[self._logged_transitions]
            self._logged_transitions += 1
            self._log(
                "/safety/state",
                t.t_ns,
                {"t_mono": t.t_ns, "state": t.to_state.name, "from": t.from_state.name, "reason": t.reason},
            )

    # ------------------------------------------------------------------ bus I/O
    def _send(self, arb_id: int, data: bytes, now_ns: int) -> None:
        try:
            plain = self._send_plain
            if plain is not None:  # afo-local: the record written by the step kernel (device.localbus)
                plain(arb_id, data)
            else:
                msg = self._msg
                msg.arbitration_id = arb_id
                # immutable bytes (not a fresh bytearray): interfaces only read it, and the virtual bus's
                # per-receiver deepcopy of a bytes payload is a reference instead of a pickle round trip
                msg.data = data
                msg.timestamp = now_ns * 1e-9
                self._send_bus(msg)
        except (can.CanError, OSError, ValueError) as exc:
            self.bus_errors += 1
            self._inp.bus_errors += 1
            if self._logger is not None:
                self._ev.append(("/can/tx", arb_id, data, str(exc)))
            return
        self.frames_sent += 1
        if self._logger is not None:
            self._ev.append(("/can/tx", arb_id, data, None))

    def _next_counter(self, arb_id: int) -> int:
        c = self._tx_counter[arb_id]
        self._tx_counter[arb_id] = (c + 1) & 0xF
        return c

    def _rx_error(self, now_ns: int, arb: int, data: bytes, error: str, inp: CycleInputs, e2e: bool) -> None:
        if e2e:
            inp.e2e_errors += 1
            self.e2e_errors += 1
        else:
            inp.bus_errors += 1
            self.bus_errors += 1
        if self._logger is not None:
            self._ev.append(("/can/rx", arb, data, error))

    def _take_frames(self, now_ns: int, inp: CycleInputs) -> Optional[list]:
        """One non-blocking drain of at most `realtime.max_frames_per_cycle` frames; a bus error is
        recorded (`_rx_error`) and the frames taken before it are still returned."""
        try:
            return self._drain_bus(self._max_frames)
        except (can.CanError, OSError) as exc:
            self._rx_error(now_ns, -1, b"", f"bus error: {exc}", inp, e2e=False)
            return getattr(exc, "frames", None)

    def _drain(self, now_ns: int, inp: CycleInputs) -> Optional[Sample]:
        """Receive everything queued (at most `realtime.max_frames_per_cycle`, one non-blocking
        drain, see `device.busio`); returns the newest completed sample."""
        latest: Optional[Sample] = None
        frames = self._take_frames(now_ns, inp)
        if not frames:
            return None
        self.frames_received += len(frames)
        decoders = self._decoders
        check = self.counters.check
        last_counter = self.counters.last
        counter_stats = self.counters.stats
        sensor_ids = self._sensor_ids
        ev = self._ev if self._logger is not None else None
        add = self.assembler.add
        warm = self._warm_frames
        for msg in frames:
            data = msg.data
            arb = msg.arbitration_id
            if msg.is_error_frame:
                self._rx_error(now_ns, arb, data, "CAN error frame", inp, e2e=False)
                continue
            decode = decoders.get(arb)
            if decode is None or msg.is_extended_id:
                self._foreign(now_ns, arb, data, ev)
                continue
            try:
                dec = decode(data)
            except FrameError as exc:
                self._rx_error(now_ns, arb, data, f"{type(exc).__name__}: {exc}", inp, e2e=True)
                continue
            c = dec.counter
            prev = last_counter.get(arb)
            if prev is not None and c == ((prev + 1) & 15):  # the usual case, inline (CounterChecker.check)
                last_counter[arb] = c
                counter_stats[arb].ok += 1
                verdict = COUNTER_OK
            else:
                verdict = check(arb, c)
            if verdict is not COUNTER_OK:
                err = f"counter {verdict.kind}" + (f" ({verdict.lost} lost)" if verdict.lost else "")
                self._rx_error(now_ns, arb, data, err, inp, e2e=True)
                if verdict.kind == "repeated":
                    continue
            elif ev is not None:
                ev.append(("/can/rx", arb, data, None))
            if arb in sensor_ids:
                warm[arb] = data
                sample = add(dec.name, dec.sample_id, dec.signals, now_ns)
                if sample is not None:
                    self._consume_sample(sample, inp)
                    latest = sample
            else:
                self._other_frame(now_ns, arb, dec.signals, inp)
        return latest

    def _other_frame(self, now_ns: int, arb: int, sig: dict, inp: CycleInputs) -> None:
        """A good non-sensor frame: MCU_STATUS (health) or another node's PC_CONTROL (e-stop)."""
        if arb == self._id_status:
            state = int(sig["McuState"])
            if state == 4 and now_ns < self._ignore_mcu_fault_until:
                return  # sent before the MCU saw our ResetFault pulse
            inp.last_mcu_status_ns = now_ns
            inp.mcu_state = state
            inp.mcu_reset_count = int(sig["ResetCount"])
        elif arb == self._id_pc_control:  # another node (an operator panel) asserting e-stop
            if sig.get("EStop", 0) >= 0.5:
                self._estop_request = True

    def _drain_kernel(self, now_ns: int, inp: CycleInputs) -> Optional[Sample]:
        """`_drain` through the compiled receive kernel (`device.rx_kernel`): decode + E2E + counter +
        sample assembly + SI in one C call for the whole drain; then, in frame order, the log events,
        the errors, the samples (`_consume_sample`) and the non-sensor frames, as `_drain` does them.
        Frames the kernel does not take (error frames, 29-bit or foreign ids, payloads that are not
        8 bytes) go through `_rx_python`, the reference path's handling of them."""
        latest: Optional[Sample] = None
        frames = self._take_frames(now_ns, inp)
        if not frames:
            return None
        n = len(frames)
        self.frames_received += n
        ids = [m.arbitration_id for m in frames]
        datas = [m.data for m in frames]
        blob = b"".join(datas)
        idb = None
        if len(blob) == 8 * n and True not in [m.is_error_frame or m.is_extended_id for m in frames]:
            try:
                idb = _ids_struct(n).pack(*ids)
            except struct.error:  # an id beyond 16 bits on a standard frame: not ours either
                pass
        if idb is None:
            # rare: leave such frames to the Python path (id 0xFFFF), keep the others' slots 8 bytes
            kid = [0xFFFF if (m.is_error_frame or m.is_extended_id or len(d) != 8 or not 0 <= a < 2048) else a
                   for m, a, d in zip(frames, ids, datas)]
            blob = b"".join([d if k != 0xFFFF else _ZERO8 for k, d in zip(kid, datas)])
            idb = _ids_struct(n).pack(*kid)
        rx = self._rx
        r = rx.run(n, idb, blob)
        ev = self._ev if self._logger is not None else None
        samples = rx.read_sample  # (struct.unpack_from on the buffer: cheaper than slicing a ctypes array)
        if r < 256:  # the usual case: sensor frames only, counters ok; samples completed (r) or not
            pos = 0
            for k in range(r):
                vals = samples(k)
                i = int(vals[14]) + 1
                if ev is not None:
                    ev.extend([("/can/rx", a, d, None) for a, d in zip(ids[pos:i], datas[pos:i])])
                pos = i
                latest = self._kernel_sample(vals, now_ns, inp)
            if ev is not None and pos < n:
                ev.extend([("/can/rx", a, d, None) for a, d in zip(ids[pos:], datas[pos:])])
            return latest
        return self._kernel_walk(now_ns, inp, frames, ids, datas, rx.read_codes(n), ev,
                                 lambda k: self._kernel_sample(samples(k), now_ns, inp))

    def _kernel_walk(self, now_ns: int, inp: CycleInputs, frames: list, ids: list, datas: list, codes: tuple,
                     ev: Optional[list], take: Callable[[int], Any]) -> Any:
        """The frames of one kernel call in order, by their result codes (`device.rx_kernel`): log events,
        errors, non-sensor frames and, through `take(slot)`, the samples they completed, as `_drain`
        does them; returns the last `take` result (None: no sample)."""
        latest = None
        n = len(frames)
        decoders = self._decoders
        for i in range(n):
            c = codes[i]
            arb = ids[i]
            data = datas[i]
            if c & 0xFFFF == 0:
                if ev is not None:
                    ev.append(("/can/rx", arb, data, None))
                if c:
                    latest = take((c >> 16) - 1)
                continue
            kind = c & 15
            if kind >= 2:
                if kind == 2:  # bad CRC: the reference decoder words the error
                    try:
                        decoders[arb](data)
                        err = "BadCrc: E2E CRC mismatch (receive kernel)"
                    except FrameError as exc:
                        err = f"{type(exc).__name__}: {exc}"
                    self._rx_error(now_ns, arb, data, err, inp, e2e=True)
                else:
                    self._rx_python(now_ns, frames[i], inp, ev)
                continue
            verdict = (c >> 4) & 3
            if verdict:
                v = REPEATED if verdict == 1 else JUMPED[(c >> 8) & 15]
                err = f"counter {v.kind}" + (f" ({v.lost} lost)" if v.lost else "")
                self._rx_error(now_ns, arb, data, err, inp, e2e=True)
                if verdict == 1:
                    continue
            elif ev is not None:
                ev.append(("/can/rx", arb, data, None))
            if kind == 1:
                self._other_frame(now_ns, arb, decoders[arb](data).signals, inp)
                continue
            k = c >> 16
            if k:
                latest = take(k - 1)
        return latest

    def _drain_step(self, now_ns: int, inp: CycleInputs) -> bool:
        """`_drain` + `_consume_sample` + `_check` through the fused kernel (`device.step_kernel`): one C
        call for the whole drain when every frame is a good sensor frame; otherwise the kernel's result
        codes are walked here (`_kernel_walk`) and it consumes each completed sample. Returns whether
        the Python `_check` must still run (a sample came in and the kernel left the check to it)."""
        ev = self._ev if self._logger is not None else None
        k = self._step
        frames = None
        records = self._drain_records
        if records is not None:  # the afo-local bus: its wire records straight into the kernel
            try:
                got = records(self._max_frames)
            except (can.CanError, OSError) as exc:
                self._rx_error(now_ns, -1, b"", f"bus error: {exc}", inp, e2e=False)
                return False
            if got is not None:
                blob, n = got
                if not n:
                    return False
                r = k.drain_records(blob, now_ns, ev, self, inp)
                if r != -2:
                    self.frames_received += n
                    if r >= 0:
                        return r & 1 == 1
                frames = self.bus.frames_of(blob)
                if r == -1:
                    return self._step_walk(now_ns, inp, frames, ev)
        if frames is None:
            frames = self._take_frames(now_ns, inp)
        if not frames:
            return False
        if frames.__class__ is not list:
            frames = list(frames)
        self.frames_received += len(frames)
        r = k.drain(frames, now_ns, ev, self, inp)
        if r >= 0:
            return r & 1 == 1
        return self._step_walk(now_ns, inp, frames, ev)

    def _step_walk(self, now_ns: int, inp: CycleInputs, frames: list, ev: Optional[list]) -> bool:
        """The fused kernel left this drain to the frame-by-frame walk (`_kernel_walk` over its result
        codes, the kernel consuming each completed sample); whether a sample came in."""
        consume = self._step.consume
        latest = self._kernel_walk(now_ns, inp, frames, [m.arbitration_id for m in frames], [m.data for m in frames],
                                   self._step.codes(len(frames)), ev, lambda j: consume(j, now_ns, ev, self, inp) + 1)
        return latest is not None

    def _kernel_sample(self, vals: tuple, now_ns: int, inp: CycleInputs) -> Sample:
        """Consume one sample the receive kernel completed: `vals` is its result slot (`device.rx_kernel.SAMPLE_STRIDE`:
        sample id, present-frame mask, the SI values, at 14 its completing frame, at 15 the value count)."""
        sample = Sample(int(vals[0]), now_ns, None)
        self._consume_sample(sample, inp, dict(zip(self._si_names[int(vals[1])], vals[2:2 + int(vals[15])])))
        return sample

    def _foreign(self, now_ns: int, arb: int, data: Any, ev: Optional[list]) -> None:
        """Another node's frame (not in the contract, or a 29-bit id): counted, logged (at most
        `FOREIGN_LOG_PER_S` per second, the rest counted in `foreign_unlogged`), never decoded; foreign
        traffic on a shared bus is not an E2E error of ours."""
        self.foreign_frames += 1
        if ev is None:
            return
        sec, n = self._foreign_window
        if now_ns // 1_000_000_000 != sec:
            sec, n = now_ns // 1_000_000_000, 0
        if n < FOREIGN_LOG_PER_S:
            self._foreign_window = (sec, n + 1)
            ev.append(("/can/rx", arb, data, "foreign id (not in the CAN contract)"))
        else:
            self._foreign_window = (sec, n)
            self.foreign_unlogged += 1

    def _rx_python(self, now_ns: int, msg: Any, inp: CycleInputs, ev: Optional[list]) -> None:
        """A frame the receive kernel leaves to Python: an error frame, a foreign or 29-bit id, or a
        contract frame whose payload is not 8 bytes (as `_drain` handles them: none reaches the
        counters or the assembler)."""
        data = msg.data
        arb = msg.arbitration_id
        if msg.is_error_frame:
            self._rx_error(now_ns, arb, data, "CAN error frame", inp, e2e=False)
            return
        decode = self._decoders.get(arb)
        if decode is None or msg.is_extended_id:
            self._foreign(now_ns, arb, data, ev)
            return
        try:
            decode(data)
        except FrameError as exc:
            self._rx_error(now_ns, arb, data, f"{type(exc).__name__}: {exc}", inp, e2e=True)
            return
        # an 8-byte contract frame is always the kernel's: reaching here is a bug, never silent
        self._rx_error(now_ns, arb, data, "internal: frame not taken by the receive kernel", inp, e2e=True)

    def _consume_sample(self, sample: Sample, inp: CycleInputs, si: Optional[dict] = None) -> None:
        self._warm_sample = sample
        obs = self.observation.update(sample, si)
        self.samples += 1
        self.sample_id = sample.sample_id
        inp.last_sample_ns = sample.t_ns
        if self._logger is not None:  # (si is a fresh dict per sample, never changed afterwards)
            self._ev.append(("/sensors", sample.t_ns, sample.sample_id, self.observation.si))
        self.obs = obs
        self.obs_policy = self.delay.apply(self.observation.t_s, obs)
        si = self.observation.si
        stuck = self._stuck.update(sample.t_ns, si["orthosis_angle"], si["grf_r_total"])
        if stuck is not None:
            self._stuck_reason = stuck

    # ------------------------------------------------------------------ one control period
    def step(self, now_ns: int, deadline_ns: Optional[int] = None) -> CycleOutput:
        """One control period at time `now_ns`. Never raises; returns what was sent.

        `deadline_ns` (the paced loop passes it) is the period's deadline on the loop grid; the policy
        schedule uses it, so wake-up jitter never moves a policy evaluation to another period.
        """
        inp = self._inp
        inp.now_ns = now_ns
        # (inp.e2e_errors / bus_errors are zeroed once the supervisor has seen them, below: a send's bus error,
        #  counted after this period's update, is in the next period's)
        inp.overrun = self._pending_overrun
        self._pending_overrun = False
        safety = self.safety
        if self._t0 is None:
            self._t0 = now_ns
            self._next_hb = now_ns
            self._next_ctl = now_ns
        try:
            if self._reset_pending:
                self._reset_pending = False
                if safety.reset(now_ns):
                    self._reset_pulse = True
                    inp.e2e_errors = inp.bus_errors = 0  # (the error windows were cleared: so are those not yet seen)
                    self.counters.reset()
                    self.assembler.reset()  # sample ids restart when the MCU reboots
                    if self._rx is not None:
                        self._rx.reset()
                    # the MCU clears its own fault on our ResetFault pulse: forget its last status and
                    # ignore FAULT reports already in flight for a moment, then arm on a fresh status
                    inp.mcu_state = None
                    inp.last_mcu_status_ns = None
                    self._ignore_mcu_fault_until = now_ns + MCU_RESET_GRACE_NS
            if self._step is not None:
                if self._drain_step(now_ns, inp):
                    self._check(now_ns, inp)
            else:
                new = self._drain(now_ns, inp) if self._rx is None else self._drain_kernel(now_ns, inp)
                if new is not None:
                    self._check(now_ns, inp)
            self.policy_evaluated = False
            if self.obs_policy is not None and self._policy_due(now_ns if deadline_ns is None else deadline_ns):
                self._run_policy(inp)
            tail = self._tail
            if tail is not None:
                # the rest of this period in C when it is the steady RUNNING / FAULT one (the same decisions,
                # frames, events and counters as the code below); None: nothing done, the code below runs it
                out = tail(self, now_ns)
                if out is not None:
                    return out
            inp.estop = self._estop_request  # an event: the fault it causes is what latches
            self._estop_request = False
            if self._stopping:
                safety.stop(now_ns)
            elif self._auto_start and safety.state is not State.RUNNING:
                if safety.state is State.CONFIGURED:
                    safety.arm(inp)
                if safety.state is State.ARMED:
                    safety.start(inp)
            self._watch(now_ns)
            command, valve = safety.update(inp)
        except Exception as exc:  # noqa: BLE001 - the loop must never raise
            if type(exc) is self._tail_committed:  # the C tail failed after it had begun this period's transmit
                return self._tail_failed(now_ns, exc)
            safety.fault(now_ns, f"internal error: {type(exc).__name__}: {exc}")
            command, valve = 0.0, 0
        inp.e2e_errors = 0  # seen by the supervisor (or dropped with its error)
        inp.bus_errors = 0
        if not (0.0 <= command <= 1.0) or math.isnan(command):
            safety.fault(now_ns, f"internal error: command {command!r} outside 0..1")
            command, valve = 0.0, 0
        try:
            self._transmit(now_ns, command, valve)
        except Exception as exc:  # noqa: BLE001
            safety.fault(now_ns, f"internal error while sending: {type(exc).__name__}: {exc}")
        return self._end_period(now_ns, command, valve)

    def _end_period(self, now_ns: int, command: float, valve: int) -> CycleOutput:
        """The period's log events and transitions, the cycle count and its output (after the transmit)."""
        self._emit(now_ns)
        self._flush_transitions()
        self.cycle += 1
        out = self.last_output = CycleOutput(command, valve, self.safety.state, self.sample_id)
        return out

    def _tail_failed(self, now_ns: int, exc: Exception) -> CycleOutput:
        """The end of a period whose compiled tail raised `device.step_kernel.TailCommitted`: it had begun
        the period (the supervisor's state set, frames possibly sent) and could not finish it. Nothing is sent
        again (the MCU must not get a second command frame); the safe state, latched, and the period's end."""
        self.safety.fault(now_ns, f"internal error in tail: {exc}")
        return self._end_period(now_ns, 0.0, 0)

    def dry_run(self) -> None:
        """Run the hot path once without effect (no state changes, nothing sent or logged): decode the
        last sensor frames, convert the last sample, evaluate the policy on its current input, encode
        the command frame and check the health conditions. With `realtime.warm_spin` the paced loop
        repeats it through the spin before each deadline, so that the step finds its code and data
        in the caches. Never raises."""
        try:
            decoders = self._decoders
            for arb, data in self._warm_frames.items():
                decoders[arb](data)
            sample = self._warm_sample
            if sample is not None and sample.frames is not None:
                self.observation._to_si(sample.frames)
            pol = self.obs_policy
            buf = getattr(self.policy, "obs_buffer", None)
            if pol is not None and buf is not None:
                buf[:] = pol
                self.policy.run_in_place()
            last = self.last_output
            self._enc_act(last.command, last.valve, 0, last.sample_id)
            self.safety.health_problem(self._inp)
        except Exception:  # noqa: BLE001, S110 - warming is optional; the real step reports errors
            pass

    def _policy_will_run(self, t_ns: int) -> bool:
        """Whether `_policy_due(t_ns)` will be True (without advancing the schedule)."""
        if self._policy_every_cycle:
            return True
        nxt = self._next_policy_ns
        return nxt is None or t_ns >= nxt - self._policy_slack_ns

    def warm_policy(self) -> None:
        """One policy evaluation on the current policy input, without effect (nothing sent, logged or
        decided; the step's own evaluation overwrites the runner's input and output buffers): with
        `realtime.warm_policy` the paced loop calls it in the spin before a period that evaluates the
        policy. Never raises."""
        try:
            pol = self.obs_policy
            buf = getattr(self.policy, "obs_buffer", None)
            if pol is not None and buf is not None and self._inp.non_finite is None:
                buf[:] = pol
                self.policy.run_in_place()
        except Exception:  # noqa: BLE001, S110 - warming is optional; the real step reports errors
            pass

    def _policy_due(self, t_ns: int) -> bool:
        """Whether the policy runs this period (time `t_ns` on the loop grid); advances its schedule."""
        if self._policy_every_cycle:
            return True
        nxt = self._next_policy_ns
        slack = self._policy_slack_ns
        if nxt is not None and t_ns < nxt - slack:
            return False
        nxt = (t_ns if nxt is None else nxt) + self.policy_period_ns
        if nxt - slack <= t_ns:  # more than a policy period behind (missed deadlines): re-anchor
            nxt = t_ns + self.policy_period_ns
        self._next_policy_ns = nxt
        return True

    def _check(self, now_ns: int, inp: CycleInputs) -> None:
        """NaN/inf and range checks of the newest sample and observation (every sample)."""
        obs = self.obs
        pol_obs = self.obs_policy
        si = self.observation.si
        inp.non_finite = None
        if not math.isfinite(sum(si.values())):  # one C-level pass; find the name only on failure
            inp.non_finite = first_non_finite(si)
        elif not math.isfinite(sum(pol_obs)):
            i = next(i for i, v in enumerate(pol_obs) if not math.isfinite(v))
            inp.non_finite = f"observation {OBSERVATION_NAMES[i]}"
        inp.out_of_range = None
        for i, lo, hi, name in self._obs_limits:
            v = obs[i]
            if not lo <= v <= hi:
                inp.out_of_range = f"{name}={v:.4g} outside [{lo:g}, {hi:g}]"
                break
        else:
            inp.out_of_range = first_limit_violation(si, self._si_limits)
        if self._logger is not None:  # obs is a fresh list per sample; pol_obs may be a reused buffer
            self._ev.append(("/observation", self.sample_id, obs, tuple(pol_obs)))

    def _run_policy(self, inp: CycleInputs) -> None:
        """The policy on the newest (delay-compensated) observation; its action is held until the next
        evaluation. A non-finite observation is never fed to it (the safety check already faults)."""
        inp.policy_error = None
        if inp.non_finite is not None:
            inp.raw_command = self.raw_action = 0.0
            return
        raw = 0.0
        try:
            policy = self.policy
            buf = getattr(policy, "obs_buffer", None)
            if buf is not None:  # device.policy.PolicyRunner: write in place, skip a copy
                buf[:] = self.obs_policy
                raw = float(policy.run_in_place()[0])
            else:
                raw = float(policy.run(self.obs_policy)[0])
        except Exception as exc:  # noqa: BLE001 - any policy failure is a fault, not a crash
            inp.policy_error = f"{type(exc).__name__}: {exc}"
            raw = 0.0
        else:
            if not math.isfinite(raw):
                inp.non_finite = "policy action"
                raw = 0.0
        self.policy_evaluations += 1
        self.policy_evaluated = True
        inp.raw_command = raw
        self.raw_action = raw

    def _transmit(self, now_ns: int, command: float, valve: int) -> None:
        safety = self.safety
        sid = self.sample_id
        act = self._enc_act(command, valve, self._next_counter(self._id_act), sid)
        self._send(self._id_act, act, now_ns)
        if self._logger is not None:
            self._ev.append(("/action", sid, self.raw_action, command, valve, _STATE_NAMES[safety.state],
                             self.policy_evaluated))
        if now_ns >= self._next_hb:
            self._next_hb += HEARTBEAT_PERIOD_NS
            if self._next_hb <= now_ns:
                self._next_hb = now_ns + HEARTBEAT_PERIOD_NS
            uptime = ((now_ns - self._t0) // 1_000_000) & 0xFFFF
            hb = self._enc_hb(int(safety.state), uptime, self._next_counter(self._id_hb), sid)
            self._send(self._id_hb, hb, now_ns)
        st = safety.state
        enable = 1 if st is State.RUNNING or st is State.STOPPING else 0
        estop = 1 if st is State.FAULT else 0
        ctl = (enable, estop, 1 if self._reset_pulse else 0)
        if ctl != self._last_ctl or now_ns >= self._next_ctl:
            self._next_ctl = now_ns + CONTROL_PERIOD_NS
            self._last_ctl = ctl
            data = self._enc_ctl(ctl[0], ctl[1], ctl[2], self._next_counter(self._id_ctl), sid)
            self._send(self._id_ctl, data, now_ns)
            self._reset_pulse = False

    # ------------------------------------------------------------------ paced loop
    def run(
        self,
        duration_s: Optional[float] = None,
        cycles: Optional[int] = None,
        install_signal_handlers: bool = False,
        realtime: bool = True,
        before_step: Optional[Callable[[int], None]] = None,
        before_deadline: Optional[Callable[[int], None]] = None,
        after_step: Optional[Callable[[int], None]] = None,
    ) -> RunSummary:
        """Pace `step()` on absolute deadlines for `duration_s` seconds or `cycles` periods (or until
        `request_stop()` / SIGINT / SIGTERM), then fade out, vent and return the summary.

        Each period: the MCAP writer may work (its write window) while this thread sleeps, until
        `WRITER_GUARD_NS` before the wake-up at ``deadline - realtime.spin_us``; then, with the writer
        parked, `before_deadline(deadline_ns)` runs if given (a co-simulated MCU in benchmarks), the
        policy file is checked (`precheck_artifact`), and the thread busy-waits to the deadline (with
        `realtime.warm_spin`: repeating `dry_run()` while time is left) and runs `step()`. With `realtime.gc_manual` the
        automatic GC is off inside `run()` and the young generations are collected after a step.
        `before_step(wake_ns)`, if given, runs after the wake-up and before `step()` instead, and
        `after_step(deadline_ns)` after the period's timing is recorded, before the sleep. The time of
        the hooks counts in neither period error nor compute latency (unless one runs past the next
        wake-up, which is then lateness).
        """
        if install_signal_handlers and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.request_stop())
        sched = SchedulingState()
        writer_fifo: Optional[int] = None
        if realtime:
            self.realtime_notes = apply_realtime(self.config.realtime)
            prio = self.config.realtime.sched_fifo_priority
            tid = getattr(self.logger, "writer_tid", None)
            if prio > 0 and isinstance(tid, int) and hasattr(os, "SCHED_FIFO") and (
                os.sched_getscheduler(0) == os.SCHED_FIFO
            ):
                # a logger that names a writer thread (McapLogger only with rt_writer: its writer process's
                # tid) gets SCHED_FIFO just below this thread, so unrelated load cannot starve it
                note = set_thread_fifo(tid, max(prio - 1, 1))
                self.realtime_notes.append(f"log writer {note}")
                writer_fifo = tid if "not set" not in note else None
            for note in self.realtime_notes:
                print(f"afo-device: {note}", file=sys.stderr)
        clock = self.clock
        period = self.period_ns
        spin_ns = int(self.config.realtime.spin_us * 1e3)
        pacer = self._pacer = DeadlinePacer(period, spin_ns=spin_ns, clock=clock)
        end_ns = None if duration_s is None else pacer.start_ns + int(duration_s * 1e9)
        stop_deadline: Optional[int] = None
        stats = self.stats
        n = 0
        # the logger's write_window (McapLogger: writing the records log_cycle put aside) runs in this
        # thread's slack, closed WRITER_GUARD_NS before the pre-deadline wake-up
        window = getattr(self.logger, "write_window", None) if clock is time.monotonic_ns else None
        close_ns = spin_ns + WRITER_GUARD_NS
        warm = self.dry_run if self.config.realtime.warm_spin else None
        warm_ns = [WARM_MARGIN_NS]  # the longest recent dry run (decays slowly)
        warm_policy = self.config.realtime.warm_policy and warm is None

        def before_spin(deadline_ns: int) -> None:
            if before_deadline is not None:
                before_deadline(deadline_ns)
            self.precheck_artifact()
            if warm_policy and self._policy_will_run(deadline_ns):
                self.warm_policy()
            if warm is not None:
                # realtime.warm_spin: fill the spin with dry runs of the hot path instead of an idle
                # busy-wait (after the sleep a step ran ~2x slower than back to back: the code and data
                # it needs were no longer in the caches); the last one ends at least 1.5x the longest
                # recent dry run + a margin before the deadline, so it never delays the step
                t = clock()
                while deadline_ns - t > (3 * warm_ns[0]) // 2 + WARM_MARGIN_NS:
                    warm()
                    t2 = clock()
                    took, t = t2 - t, t2
                    warm_ns[0] = took if took > warm_ns[0] else warm_ns[0] - (warm_ns[0] >> 7)

        # automatic GC stalls a period for 1-20 ms (measured by bench.controller); instead collect the
        # young generations in the slack after a step, never inside one (a full collection after run())
        gc_manual = self.config.realtime.gc_manual and gc.isenabled()
        if gc_manual:
            gc.disable()
        gc_every = max(1, int(GC_YOUNG_PERIOD_NS // period))
        try:
            while True:
                if gc_manual and n % gc_every == 0 and n:
                    gc.collect(1 if n % (GC_OLD_EVERY * gc_every) == 0 else 0)
                if window is not None:
                    window(pacer.next_deadline() - close_ns)
                if cycles is not None and n >= cycles:
                    self.request_stop()
                missed_before = pacer.missed
                wake = pacer.wait(before_spin)
                if end_ns is not None and wake >= end_ns:
                    self.request_stop()
                if self._stop_request.is_set() and stop_deadline is None:
                    stop_deadline = wake + int((self.config.safety.fade_out_s + 0.05) * 1e9)
                start = wake
                if before_step is not None:
                    before_step(wake)
                    start = clock()
                self.step(wake, pacer.deadline_ns)
                done = clock()
                compute = done - start
                # an overrun: the work ran into the next period, or whole periods were skipped
                overrun = done > pacer.deadline_ns + period or pacer.missed > missed_before
                self._pending_overrun = overrun
                lateness = wake - pacer.deadline_ns
                stats.record(lateness, compute, overrun)
                if self._logger is not None:
                    self._ev.append(("/timing", self.cycle, lateness * 1e-3, compute * 1e-3, overrun))
                    self._emit(wake)
                if after_step is not None:
                    after_step(pacer.deadline_ns)
                n += 1
                if stop_deadline is not None and (
                    self.safety.state is not State.RUNNING and self.safety.state is not State.STOPPING
                    or wake >= stop_deadline
                ):
                    break
        except BaseException as exc:  # noqa: BLE001 - KeyboardInterrupt etc.: still end vented
            self.safety.fault(clock(), f"loop interrupted: {type(exc).__name__}: {exc}")
        finally:
            if window is not None:
                window(None)
            self._final_safe_frames()
            sched.restore()  # SCHED_FIFO / affinity were for the paced loop only
            if gc_manual:
                gc.enable()
            if writer_fifo is not None:
                try:
                    os.sched_setscheduler(writer_fifo, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass
        return self.summary(pacer.missed)

    def _final_safe_frames(self) -> None:
        """Command 0 + vent and Enable = 0, whatever state we are in (best effort)."""
        now = self.clock()
        try:
            if self.safety.state is State.RUNNING or self.safety.state is State.STOPPING:
                self.safety.fault(now, "shutdown before fade-out completed")
            act = self._enc_act(0.0, 0, self._next_counter(self._id_act), self.sample_id)
            self._send(self._id_act, act, now)
            ctl = self._enc_ctl(0, 0, 0, self._next_counter(self._id_ctl), self.sample_id)
            self._send(self._id_ctl, ctl, now)
        except Exception as exc:  # noqa: BLE001
            print(f"afo-device: could not send the final safe frames: {exc}", file=sys.stderr)
        self._emit(now)
        self._flush_transitions()

    def finish(self, close_logger: bool = True) -> RunSummary:
        """End of run: log `/run/summary`, close the logger (if asked) and return the final summary.

        `frames_logged` is re-read after the close, so it counts every `/can/rx` message the log took.
        """
        missed = self._pacer.missed if self._pacer is not None else 0
        summary = self.summary(missed)
        logger = self.logger
        if logger is not None:
            self._log("/run/summary", self.clock(), summary.as_dict())
            if close_logger:
                try:
                    logger.close()
                except Exception as exc:  # noqa: BLE001
                    print(f"afo-device: closing the log failed: {exc}", file=sys.stderr)
            summary.frames_logged = _logged_count(logger, "/can/rx")
        return summary

    def summary(self, missed_deadlines: int = 0) -> RunSummary:
        """Counts so far; `frames_logged` is what the logger accepted on `/can/rx`."""
        timing = self.stats.summary(missed_deadlines) if len(self.stats.compute_us) else None
        return RunSummary(
            frames_received=self.frames_received,
            frames_logged=_logged_count(self.logger, "/can/rx"),
            frames_sent=self.frames_sent,
            e2e_errors=self.e2e_errors,
            bus_errors=self.bus_errors,
            samples=self.samples,
            final_state=self.safety.state.name,
            final_reason=self.safety.reason,
            faults=self.safety.fault_count,
            timing=timing,
            realtime_notes=self.realtime_notes,
            foreign_frames=self.foreign_frames,
            foreign_unlogged=self.foreign_unlogged,
            backends={"rx": self.rx_backend, "step": self.step_backend, "step_kernel_note": self.step_kernel_note,
                      "tail": self.tail_backend, "tail_kernel_note": self.tail_kernel_note},
        )


#: the frames the loop sends and the order it passes their payload values in
COMMAND_PAYLOADS = (("ACT_COMMAND", ("Command", "Valve")), ("PC_HEARTBEAT", ("PcState", "UptimeMs")),
                    ("PC_CONTROL", ("Enable", "EStop", "ResetFault")))


def command_encoders(codec: Contract) -> tuple[Callable[..., bytes], ...]:
    """The loop's encoders of `COMMAND_PAYLOADS` (ACT_COMMAND, PC_HEARTBEAT, PC_CONTROL), see `_positional`."""
    return tuple(_positional(codec, name, order) for name, order in COMMAND_PAYLOADS)


def _positional(codec: Contract, name: str, order: tuple[str, ...]) -> Callable[..., bytes]:
    """``enc(*values_in_order, counter, sample_id)`` for frame `name`: the codec's positional encoder
    when the DBC's payload order is `order`, else the dict encoder behind the same call."""
    payload = tuple(s.name for s in codec.frame(name).signals if s.start >= 24)
    if payload == order and hasattr(codec, "encoder_args"):
        return codec.encoder_args(name)
    enc = codec.encoder(name)
    n = len(order)

    def by_name(*args: Any) -> bytes:
        return enc(dict(zip(order, args[:n])), *args[n:])

    return by_name


def _logged_count(logger: Any, topic: str) -> int:
    """Messages the logger accepted on `topic` (0 without a logger)."""
    if logger is None:
        return 0
    counts = getattr(logger, "counts", None)
    if callable(counts):
        counts = counts()
    if isinstance(counts, dict):
        return int(counts.get(topic, 0))
    return 0


# ---------------------------------------------------------------------------------------------------
# Building a controller from the config (the CLI and the HIL demo use this).


class SetupError(RuntimeError):
    """The controller cannot be built: the message names the config field or file and the fix."""


def load_calibration_for(config: DeviceConfig) -> Calibration:
    """The calibration the config names, or the identity calibration with `sensors.body_weight_n`."""
    from device.calibration import CalibrationFileError, load_calibration

    if config.calibration.path is None:
        return Calibration(body_weight_n=config.sensors.body_weight_n)
    try:
        return load_calibration(config.calibration.path)
    except CalibrationFileError as exc:
        raise SetupError(f"calibration.path: {exc}") from exc


def load_policy_for(config: DeviceConfig) -> Any:
    """Open and verify the policy artifact against the config (observations, period, sha256)."""
    from device.policy import ExpectedContract, PolicyError, PolicyRunner

    expected = ExpectedContract(
        control_period_s=config.policy.control_period_s, sha256=config.policy.sha256
    )
    try:
        return PolicyRunner.load(config.policy.path, expected)
    except PolicyError as exc:
        raise SetupError(f"policy.path: {exc}") from exc


def open_bus(config: DeviceConfig) -> can.BusABC:
    """`can.Bus(**config.bus.bus_kwargs())`; any python-can interface is configuration only, and
    ``interface: afo-local`` is the loopback bus between processes of this machine (`device.localbus`)."""
    kwargs = config.bus.bus_kwargs()
    try:
        if kwargs.get("interface") == "afo-local":
            from device.localbus import LocalCanBus

            local = {k: v for k, v in kwargs.items() if k not in ("interface", "bitrate")}
            return LocalCanBus(**local)
        return can.Bus(**kwargs)
    except Exception as exc:  # noqa: BLE001 - interfaces raise many types
        raise SetupError(
            f"bus: cannot open {kwargs} ({type(exc).__name__}: {exc}); check bus.interface / bus.channel "
            "and that the interface (or the remote server) is up"
        ) from exc


def build_controller(
    config: DeviceConfig,
    bus: Optional[can.BusABC] = None,
    logger: Optional[Logger] = None,
    policy: Optional[Policy] = None,
    clock: Callable[[], int] = time.monotonic_ns,
    rx_kernel: Optional[bool] = None,
    step_kernel: Optional[bool] = None,
) -> Controller:
    """A controller wired from `config`; pass `bus` / `logger` / `policy` to override them, `rx_kernel`
    and `step_kernel` as `Controller` takes them (None: the compiled paths where available)."""
    from device.protocol import load_contract

    calibration = load_calibration_for(config)
    policy = policy if policy is not None else load_policy_for(config)
    codec = load_contract()
    bus = bus if bus is not None else open_bus(config)
    return Controller(config, bus, policy, codec, calibration=calibration, logger=logger, clock=clock,
                      rx_kernel=rx_kernel, step_kernel=step_kernel)
