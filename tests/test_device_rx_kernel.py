"""The compiled receive path (`device.rx_kernel`) and the fused step kernel (`device.step_kernel`: the
receive kernel + observation + delay compensation + plausibility and range checks + the drain's log
events in one CPython-extension call) decide and compute exactly what the pure-Python reference path
of the loop does: two controllers, one on the Python path and one on a compiled path, get the same random frame streams
(valid, corrupted CRC, repeated / jumped counters, missing, late and duplicated frames, foreign and
29-bit ids, error frames, short payloads, random payload bits, MCU status, another node's e-stop,
fault resets) and must send, log and decide the same, with the same SI values bit for bit
(compared by `repr`, which round-trips every float exactly). Plus the fallback: without the kernel
(`AFO_DEVICE_KERNEL=python`) the loop runs on the Python path, and requiring the kernel then fails
with a clear error."""

from __future__ import annotations

import collections
import os
import random
import shutil
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_device_support import make_policy_onnx

from device import rx_kernel, step_kernel
from device.calibration import Calibration, ChannelCalibration, FsrCalibration
from device.config import config_from_dict
from device.localbus import LocalCanBus
from device.loop import Controller, SetupError, load_policy_for
from device.protocol import FrameError, load_contract
from device.protocol.crc import frame_crc

ROOT = Path(__file__).resolve().parents[1]
T0 = 10**10
PERIOD = 2_000_000

needs_kernel = pytest.mark.skipif(not rx_kernel.available(),
                                  reason=f"receive kernel unavailable: {rx_kernel.unavailable_reason()}")
needs_step = pytest.mark.skipif(not step_kernel.available(),
                                reason=f"fused step kernel unavailable: {step_kernel.unavailable_reason()}")
#: the compiled paths compared with the Python path: the receive kernel alone, and the fused step kernel
PATHS = [pytest.param("rx", id="rx_kernel"), pytest.param("step", id="step_kernel", marks=needs_step)]


@pytest.fixture(scope="module")
def codec():
    return load_contract()


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory) -> Path:
    return make_policy_onnx(tmp_path_factory.mktemp("policy") / "tiny.onnx")


class CaptureLogger:
    """A logger that keeps every period's events as text (floats exactly, by repr)."""

    def __init__(self) -> None:
        self.events: list[str] = []
        self.failure = None
        self.boom = False  # the next log_cycle raises (a log file that went away)

    def log_cycle(self, t_ns: int, ev: list) -> None:
        if self.boom:
            self.boom = False
            raise OSError(5, "Input/output error")
        self.events.append(f"{t_ns} {ev!r}")

    def log(self, topic: str, t_ns: int, msg: dict) -> None:
        self.events.append(f"{topic} {t_ns} {msg!r}")

    def counts(self) -> dict:
        return {}

    def close(self) -> None:
        pass


class Pair:
    """The same controller twice, Python path and kernel path, each on its own virtual channel."""

    def __init__(self, codec, policy_path: Path, tmp: Path, overrides: dict, calibration=None, path: str = "step",
                 logging: bool = True, transport: str = "virtual") -> None:
        self.ctls: list[Controller] = []
        self.tx: list[can.BusABC] = []
        self.buses: list[can.BusABC] = []
        self.logs: list[CaptureLogger] = []
        self.dirs: list[str] = []
        self.transport = transport
        self.hold_wire = False  # True: the MCU's end does not read the wire (its buffer fills), nor is it compared
        self.wire_ids: collections.Counter = collections.Counter()  # the ids of the frames compared on the wire
        for kernel in (False, True):
            channel = f"rxk-{uuid.uuid4().hex}"
            cfg = config_from_dict({"bus": {"interface": "virtual", "channel": channel},
                                    "policy": {"path": str(policy_path)}, **overrides}, tmp)
            if transport == "local":  # the afo-local bus: frames arrive as device.localbus.RxFrame tuples
                base = tempfile.mkdtemp(prefix="lb")  # short: unix socket paths are limited to 107 bytes
                self.dirs.append(base)
                bus = LocalCanBus(channel[:12], dir=base)
                tx = LocalCanBus(channel[:12], dir=base)  # (receiving: the command frames are compared too)
            else:
                bus = can.Bus(interface="virtual", channel=channel)
                tx = can.Bus(interface="virtual", channel=channel)
            lg = CaptureLogger()
            cal = calibration if calibration is not None else Calibration(body_weight_n=cfg.sensors.body_weight_n)
            fused = kernel and path == "step"
            ctl = Controller(cfg, bus, load_policy_for(cfg), codec, calibration=cal, logger=lg if logging else None,
                             rx_kernel=kernel, step_kernel=fused if kernel else False)
            assert ctl.rx_backend == ("c" if kernel else "python")
            assert ctl.step_backend == ("c" if fused else "python")
            self.ctls.append(ctl)
            self.tx.append(tx)
            self.buses += [bus, tx]
            self.logs.append(lg)

    def send(self, msgs: list[can.Message]) -> None:
        for tx in self.tx:
            for m in msgs:
                tx.send(m)

    def step(self, now_ns: int) -> None:
        outs = [c.step(now_ns) for c in self.ctls]
        a, b = self.ctls
        assert repr(outs[0]) == repr(outs[1])
        for attr in ("frames_received", "frames_sent", "e2e_errors", "bus_errors", "foreign_frames",
                     "foreign_unlogged", "samples", "sample_id", "policy_evaluations"):
            assert getattr(a, attr) == getattr(b, attr), attr
        assert repr(a.observation.si) == repr(b.observation.si)
        assert repr((a.obs, a.obs_policy, a.raw_action)) == repr((b.obs, b.obs_policy, b.raw_action))
        assert [(t.to_state, t.reason) for t in a.safety.transitions] == [
            (t.to_state, t.reason) for t in b.safety.transitions]
        assert self.logs[0].events == self.logs[1].events
        assert vars(a._inp) == vars(b._inp)  # what the supervisor saw: MCU state / reset count, times, checks
        # the supervisor's and the transmit schedule's own state (the kernel's tail sets them from C)
        assert _state(a) == _state(b)
        if not self.hold_wire:  # the frames on the wire, bit for bit, in order (either transport)
            wires = [_wire(tx) for tx in self.tx]
            assert wires[0] == wires[1]
            self.wire_ids.update(w[0] for w in wires[0])
        if self.transport == "local":  # frames a full peer buffer lost, peers dropped (device.localbus)
            assert (a.bus.tx_dropped, a.bus.peers_lost) == (b.bus.tx_dropped, b.bus.peers_lost)
        # the kernel sets attributes by name from C: a misspelt one would appear only on the kernel side
        assert set(vars(a)) == set(vars(b)) and set(vars(a.observation)) == set(vars(b.observation))

    def close(self) -> None:
        for bus in self.buses:
            bus.shutdown()
        for d in self.dirs:
            shutil.rmtree(d, ignore_errors=True)


_SAFETY_STATE = ("state", "reason", "command", "valve", "fault_count", "_t_start", "_t_stop", "_fade_from", "_last_ns",
                 "_reset_count")
_LOOP_STATE = ("_tx_counter", "_next_hb", "_next_ctl", "_last_ctl", "_reset_pulse", "_estop_request", "_stuck_reason",
               "_artifact_checked", "_log_failure", "_logged_transitions", "cycle", "last_output", "policy_evaluated",
               "_pending_overrun", "_ignore_mcu_fault_until", "_t0")


def _state(ctl: Controller) -> str:
    """The supervisor's, the vent check's, the error windows' and the transmit schedule's state, as text."""
    sf = ctl.safety
    return repr(([getattr(sf, k) for k in _SAFETY_STATE], [list(w._events) for w in (sf._e2e, sf._bus, sf._overruns)],
                 [(w._total) for w in (sf._e2e, sf._bus, sf._overruns)], ctl._vent_check._off_since,
                 [getattr(ctl, k) for k in _LOOP_STATE]))


def _wire(tx: can.BusABC) -> list:
    """Every frame the controller sent since the last call, as the MCU's end of the bus received it."""
    out = []
    while (m := tx.recv(timeout=0)) is not None:
        out.append((m.arbitration_id, bytes(m.data), m.is_extended_id, m.dlc))
    return out


class Stream:
    """An MCU-like frame source with injected faults (probabilities in `p`)."""

    SENSORS = ("ENCODER", "LOADCELL", "FT_CUFF", "FSR_RIGHT", "FSR_LEFT")

    def __init__(self, codec, rng: random.Random, p: dict) -> None:
        self.codec = codec
        self.rng = rng
        self.p = p
        self.sid = rng.randrange(4096)
        self.counter = {f.frame_id: rng.randrange(16) for f in codec.frames}
        self.recent: list[can.Message] = []
        self.reset_count = 0
        self.rng_reset = random.Random(self.sid * 7919 + 1)  # its own stream: the others' draws stay as they were

    def _frame(self, name: str, sid: int, payload: bytes | None = None) -> can.Message:
        rng = self.rng
        fid = self.codec.frame_id(name)
        c = self.counter[fid]
        self.counter[fid] = (c + 1) & 15
        if rng.random() < self.p["counter"]:
            c = rng.randrange(16)  # repeated or jumped (or, by chance, right)
        data = bytearray(payload if payload is not None else rng.randbytes(8))
        w12 = c | (sid << 4)
        data[1], data[2] = w12 & 0xFF, w12 >> 8
        data[0] = frame_crc(fid, data)
        if rng.random() < self.p["crc"]:
            bit = rng.randrange(64)
            data[bit // 8] ^= 1 << (bit % 8)
        return can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False)

    def _plausible(self, name: str) -> bytes:
        """A payload inside the sensor limits most of the time (so the controllers reach RUNNING)."""
        rng = self.rng
        codes = {"ENCODER": {"EncCount": rng.uniform(-0.5, 0.5)}, "LOADCELL": {"LcCode": rng.uniform(0, 500)},
                 "FT_CUFF": {"FxCode": rng.uniform(-50, 50), "FyCode": rng.uniform(-50, 50),
                             "MzCode": rng.uniform(-5, 5)},
                 "FSR_RIGHT": {"HeelCode": rng.randrange(2000), "ForeCode": rng.randrange(2000)},
                 "FSR_LEFT": {"HeelCode": rng.randrange(2000), "ForeCode": rng.randrange(2000)}}[name]
        return self.codec.encode(name, codes, 0, 0)

    def period(self) -> list[can.Message]:
        rng, p = self.rng, self.p
        out: list[can.Message] = []
        for _ in range(rng.choice((0, 1, 1, 1, 2))):  # samples sent this period
            self.sid = (self.sid + (rng.randrange(2, 6) if rng.random() < p["sid_jump"] else 1)) % 4096
            names = [n for n in self.SENSORS if n != "FSR_LEFT" or rng.random() < 0.5]
            rng.shuffle(names)
            for name in names:
                if rng.random() < p["drop"]:
                    continue
                payload = None if rng.random() < p["random_bits"] else self._plausible(name)
                out.append(self._frame(name, self.sid, payload))
        if rng.random() < 0.3:
            state = rng.choice((2, 2, 2, 1, 3, 4)) if rng.random() < p["mcu_state"] else 2
            if self.rng_reset.random() < 0.2 * p["mcu_state"]:  # an MCU reset (the controller must notice the count)
                self.reset_count = (self.reset_count + 1) & 0xFF
            payload = self.codec.encode("MCU_STATUS", {"McuState": state, "FaultFlags": 0,
                                                       "ResetCount": self.reset_count,
                                                       "UptimeMs": rng.randrange(65536)}, 0, 0)
            out.append(self._frame("MCU_STATUS", rng.randrange(4096), payload))
        if rng.random() < p["estop"]:
            payload = self.codec.encode("PC_CONTROL", {"Enable": 1, "EStop": 1, "ResetFault": 0}, 0, 0)
            out.append(self._frame("PC_CONTROL", 0, payload))
        if self.recent and rng.random() < p["dup"]:  # a late duplicate or a frame of an older sample
            out.insert(rng.randrange(len(out) + 1), rng.choice(self.recent))
        if rng.random() < p["odd"]:
            kind = rng.randrange(5)
            fid = rng.choice([f.frame_id for f in self.codec.frames])
            if kind == 0:
                out.append(can.Message(arbitration_id=0x7A5, data=rng.randbytes(8), is_extended_id=False))
            elif kind == 1:
                out.append(can.Message(arbitration_id=fid, data=rng.randbytes(8), is_extended_id=True))
            elif kind == 2:
                out.append(can.Message(arbitration_id=0, is_error_frame=True, data=b""))
            elif kind == 3:
                out.append(can.Message(arbitration_id=fid, data=rng.randbytes(rng.randrange(8)),
                                       is_extended_id=False))
            else:
                m = self._frame(rng.choice(self.SENSORS), self.sid)
                out.append(m)
        self.recent = (self.recent + out)[-12:]
        return out


def _run(pair: Pair, stream: Stream, periods: int, rng: random.Random, reset_p: float) -> None:
    for k in range(periods):
        pair.send(stream.period())
        if rng.random() < reset_p:
            for c in pair.ctls:
                c.request_reset()
        pair.step(T0 + k * PERIOD)


CLEAN = {"counter": 0.0, "crc": 0.0, "sid_jump": 0.0, "drop": 0.0, "random_bits": 0.0, "mcu_state": 0.0,
         "estop": 0.0, "dup": 0.0, "odd": 0.0}
FAULTY = {"counter": 0.03, "crc": 0.03, "sid_jump": 0.05, "drop": 0.05, "random_bits": 0.05, "mcu_state": 0.05,
          "estop": 0.005, "dup": 0.05, "odd": 0.05}


@needs_kernel
@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("probs, overrides", [
    (CLEAN, {}),
    (FAULTY, {}),
    (FAULTY, {"sensors": {"required_frames": ["ENCODER", "FSR_RIGHT", "FSR_LEFT"], "left_grf": "fsr"}}),
    (FAULTY, {"sensors": {"mcu_rate_hz": 500, "left_grf": "zero"}, "delay": {"mode": "none"}}),
    (FAULTY, {"delay": {"scale_shift": {"angle_scale": 1.3, "angle_shift_rad": 0.02, "grf_scale": 1.2,
                                        "grf_shift_bw": -0.05}},
              "safety": {"sensor_limits": {"orthosis_angle": [-0.45, 0.45], "cable_force": [-100.0, 400.0],
                                           "grf_r_vertical": [-0.1, 2.5], "cuff_fx": [-40.0, 40.0]}}}),
], ids=["clean", "faulty", "fsr-left-required", "fixed-rate", "scale-shift-tight-limits"])
def test_the_kernel_path_equals_the_python_path(codec, policy_path, tmp_path, probs, overrides, path):
    rng = random.Random(len(repr(overrides)) * 7 + (probs is FAULTY))
    pair = Pair(codec, policy_path, tmp_path, overrides, path=path)
    try:
        _run(pair, Stream(codec, rng, probs), 1500, rng, reset_p=0.01 if probs is FAULTY else 0.0)
        a, b = pair.ctls
        if probs is CLEAN:
            assert a.samples > 1000 and a.e2e_errors == 0, a.safety.reason
            assert a.safety.state.name == "RUNNING", a.safety.reason
        else:  # the faults were really exercised
            assert a.e2e_errors > 20 and a.foreign_frames > 0 and a.bus_errors > 0 and a.safety.fault_count > 0
        ks = b._rx.assembler_stats()
        assert ks["completed"] == a.assembler.completed
        assert ks["dropped_partial"] == a.assembler.dropped_partial
        assert ks["stale_frames"] == a.assembler.stale_frames
        stats = {fid: (s.ok, s.repeated, s.jumped, s.lost) for fid, s in a.counters.stats.items() if
                 (s.ok, s.repeated, s.jumped, s.lost) != (0, 0, 0, 0)}
        assert b._rx.counter_stats() == stats
        assert b._rx.last_counters() == a.counters.last
    finally:
        pair.close()


@needs_kernel
@pytest.mark.parametrize("path", PATHS)
def test_a_drain_of_256_or_more_samples_equals_the_python_path(codec, policy_path, tmp_path, path):
    """A backlog (e.g. after a stall) can complete >= 256 samples in one drain: the kernel's return value
    encodes the sample count in its low 8 bits, so the count must come from the per-frame codes then."""
    rng = random.Random(5)
    pair = Pair(codec, policy_path, tmp_path, {"realtime": {"max_frames_per_cycle": 1024},
                                               "sensors": {"required_frames": ["ENCODER", "FSR_RIGHT"]}}, path=path)
    try:
        st = Stream(codec, rng, CLEAN)
        for k in range(50):
            pair.send(st.period())
            pair.step(T0 + k * PERIOD)
        before = pair.ctls[0].samples
        burst = []
        for _ in range(300):  # 300 complete samples, 600 frames, one drain
            st.sid = (st.sid + 1) % 4096
            for name in ("ENCODER", "FSR_RIGHT"):
                burst.append(st._frame(name, st.sid, st._plausible(name)))
        pair.send(burst)
        for k in range(50, 60):
            pair.step(T0 + k * PERIOD)
            pair.send(st.period())
        assert pair.ctls[0].samples - before >= 300
    finally:
        pair.close()


@needs_kernel
@pytest.mark.parametrize("transport", ["virtual", "local"])
@pytest.mark.parametrize("path", PATHS)
def test_a_drain_at_the_config_maximum_equals_the_python_path(codec, policy_path, tmp_path, path, transport):
    """`realtime.max_frames_per_cycle` at its maximum (4096) and a backlog that fills it: the fused kernel's
    per-frame object buffers (heap, sized by max_frames) hold a whole drain, on both drain forms (message
    objects on the virtual bus, wire records on afo-local); the rest waits for the next drains."""
    rng = random.Random(9)
    pair = Pair(codec, policy_path, tmp_path, {"realtime": {"max_frames_per_cycle": 4096},
                                               "sensors": {"required_frames": ["ENCODER", "FSR_RIGHT"]}}, path=path,
                transport=transport)
    try:
        st = Stream(codec, rng, CLEAN)
        for k in range(20):
            pair.send(st.period())
            pair.step(T0 + k * PERIOD)
        before = pair.ctls[0].frames_received
        burst = []
        for _ in range(2100):  # 4200 frames: one full drain of 4096, the rest next time
            st.sid = (st.sid + 1) % 4096
            for name in ("ENCODER", "FSR_RIGHT"):
                burst.append(st._frame(name, st.sid, st._plausible(name)))
        pair.send(burst)
        pair.step(T0 + 20 * PERIOD)
        took = pair.ctls[0].frames_received - before
        # afo-local: one recv per peer per drain (64 KiB = 2730 records), the rest in the next drains
        assert took == 4096 if transport == "virtual" else 2000 < took <= 4096, took
        for k in range(21, 30):
            pair.step(T0 + k * PERIOD)
            pair.send(st.period())
        assert pair.ctls[0].frames_received - before > 4200
    finally:
        pair.close()


@needs_kernel
@pytest.mark.parametrize("path", PATHS)
def test_a_long_sample_gap_restarts_the_velocity_filter_on_both_paths(codec, policy_path, tmp_path, path):
    """A sample-id jump of 1500 steps (3 s at 500 Hz) exceeds the velocity filter's gap limit: both paths
    restart it the same way (LowPassDifferentiator's rule, mirrored in the fused kernel)."""
    rng = random.Random(9)
    pair = Pair(codec, policy_path, tmp_path, {}, path=path)
    try:
        st = Stream(codec, rng, CLEAN)
        for k in range(60):
            if k == 40:
                st.sid = (st.sid + 1500) % 4096
            pair.send(st.period())
            pair.step(T0 + k * PERIOD)
    finally:
        pair.close()


@needs_kernel
@pytest.mark.parametrize("path", PATHS)
def test_the_kernel_path_equals_the_python_path_with_a_calibrated_sensor_model(codec, policy_path, tmp_path, path):
    cal = Calibration(body_weight_n=650.0, fsr=FsrCalibration(zero_heel_code=41, zero_fore_code=7),
                      channels={"orthosis_angle": ChannelCalibration(scale=1.1, offset=-0.01),
                                "grf_r_vertical": ChannelCalibration(scale=0.9, offset=0.02)})
    overrides = {"sensors": {"loadcell_zero_code": 120, "encoder_zero_rad": 0.05, "encoder_sign": -1,
                             "fsr_f_half_n": 450.0}}
    rng = random.Random(11)
    pair = Pair(codec, policy_path, tmp_path, overrides, calibration=cal, path=path)
    try:
        _run(pair, Stream(codec, rng, FAULTY), 800, rng, reset_p=0.01)
        assert pair.ctls[0].samples > 300
    finally:
        pair.close()


@needs_kernel
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1),
       p=st.fixed_dictionaries({k: st.sampled_from((0.0, 0.02, 0.1, 0.3)) for k in CLEAN}),
       reset_p=st.sampled_from((0.0, 0.02, 0.2)),
       path=st.sampled_from(("rx", "step") if step_kernel.available() else ("rx",)),
       logging=st.booleans())
def test_hypothesis_streams_give_the_same_decisions_on_both_paths(codec, policy_path, tmp_path, seed, p, reset_p,
                                                                  path, logging):
    rng = random.Random(seed)
    pair = Pair(codec, policy_path, tmp_path, {}, path=path, logging=logging)
    try:
        _run(pair, Stream(codec, rng, p), 120, rng, reset_p)
    finally:
        pair.close()


@needs_kernel
@pytest.mark.parametrize("path", PATHS)
def test_the_kernel_paths_equal_the_python_path_on_the_afo_local_bus(codec, policy_path, tmp_path, path):
    """Frames drained from the `afo-local` bus are `RxFrame` tuples, not `can.Message`s: same decisions."""
    rng = random.Random(23)
    pair = Pair(codec, policy_path, tmp_path, {}, path=path, transport="local")
    b = pair.ctls[1]
    took = []
    if path == "step":  # the fused kernel reads the bus's wire records (LocalCanBus.drain_records)
        assert b._drain_records is not None
        records = b._drain_records

        def counted(n):
            got = records(n)
            took.append(got is not None and got[1] > 0)
            return got

        b._drain_records = counted
    try:
        _run(pair, Stream(codec, rng, FAULTY), 600, rng, reset_p=0.01)
        a = pair.ctls[0]
        assert a.samples > 300 and a.e2e_errors > 5 and a.foreign_frames > 0
        if path == "step":  # both ways were taken: records, and frames for the odd ones
            assert 100 < sum(took) < len(took), (sum(took), len(took))
    finally:
        pair.close()


@needs_step
def test_predictive_delay_keeps_the_receive_kernel_path_and_requiring_the_fused_kernel_fails_clearly(
        codec, policy_path, tmp_path):
    cfg = config_from_dict({"bus": {"interface": "virtual", "channel": f"p-{uuid.uuid4().hex}"},
                            "policy": {"path": str(policy_path)}, "delay": {"mode": "predictive"}}, tmp_path)
    bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
    try:
        ctl = Controller(cfg, bus, load_policy_for(cfg), codec)
        assert (ctl.rx_backend, ctl.step_backend) == ("c", "python")
        assert "delay.mode 'predictive'" in ctl.step_kernel_note
        with pytest.raises(SetupError, match="fused step kernel was required but cannot be used: delay.mode"):
            Controller(cfg, bus, load_policy_for(cfg), codec, step_kernel=True)
        with pytest.raises(SetupError, match="needs the compiled receive path"):
            Controller(cfg, bus, load_policy_for(cfg), codec, rx_kernel=False, step_kernel=True)
    finally:
        bus.shutdown()


#: wrong kernels (each one small change in the C source) the comparison must catch
MUTATIONS = {
    "velocity sub-step": ("(int64_t)(k->wc * dt / 0.25) + 1", "(int64_t)(k->wc * dt / 0.26) + 1"),
    "scale-shift offset": ("p[2] = k->ss_as * obs[2] + k->ss_ab;", "p[2] = k->ss_as * obs[2];"),
    "stride median": ("k->median = a[n / 2];", "k->median = a[0];"),
    "mirror lag": ("return k->mv[k->mhead];", "return k->mv[(k->mhead + 1) % MIRROR_CAP];"),
    "SI range check": ("if (!(k->si_lim_lo[q] <= x && x <= k->si_lim_hi[q])) return 0;", "(void)x;"),
    "stuck-encoder window": ("held >= k->st_window &&", "held > 2 * k->st_window &&"),
    "another node's e-stop": ("k->q_estop, d) >= 0.5", "k->q_estop, d) >= 1.5"),
    "MCU state": ("k->a_mcu_state, PyLong_FromLong(state))", "k->a_mcu_state, PyLong_FromLong(2))"),
    "misspelt attribute": ('INTERN(a_estop_req, "_estop_request")', 'INTERN(a_estop_req, "_estop_requests")'),
    "MCU reset count": ("const long reset = (long)signal_value(k->s, slot, k->q_reset, d);", "const long reset = 0;"),
}


@needs_step
@pytest.mark.parametrize("mutation", list(MUTATIONS))
def test_a_wrong_fused_kernel_fails_the_comparison(codec, policy_path, tmp_path, monkeypatch, mutation):
    """Mutation check of the harness: the same comparison as above with a kernel built from a source with
    one small mistake must fail (a harness that passes a wrong kernel proves nothing)."""
    old, new = MUTATIONS[mutation]
    assert step_kernel._EXT.count(old) == 1, old
    monkeypatch.setattr(step_kernel, "_EXT", step_kernel._EXT.replace(old, new))
    monkeypatch.setattr(step_kernel, "_MOD", None)
    monkeypatch.setattr(step_kernel, "_ERROR", None)
    monkeypatch.setenv("AFO_DEVICE_KERNEL_CACHE", str(tmp_path / "cache"))
    assert step_kernel.available(), step_kernel.unavailable_reason()
    overrides = {"safety": {"sensor_limits": {"cable_force": [-100.0, 300.0]}}}
    if mutation == "scale-shift offset":
        overrides = {"delay": {"scale_shift": {"angle_scale": 1.2, "angle_shift_rad": 0.02}}}
    elif mutation in ("stuck-encoder window", "another node's e-stop", "MCU state"):
        overrides = {}
    rng = random.Random(3)
    pair = Pair(codec, policy_path, tmp_path, overrides)
    stream = Stream(codec, rng, {**CLEAN, "estop": 0.01, "mcu_state": 0.5})
    if mutation == "stuck-encoder window":  # an encoder that repeats its reading while the load changes
        enc = codec.encode("ENCODER", {"EncCount": 0.1}, 0, 0)
        plausible = stream._plausible
        stream._plausible = lambda name: enc if name == "ENCODER" else plausible(name)
    try:
        with pytest.raises(AssertionError):
            _run(pair, stream, 1500, rng, reset_p=0.05)
    finally:
        pair.close()


@needs_kernel
def test_every_single_bit_flip_is_rejected_like_the_reference_decoder(codec):
    """Kernel-level: for random valid frames of every id, each of the 64 single-bit flips gets the same
    verdict from the kernel (code 2 = bad CRC) as from the reference decoder (BadCrc), and an intact
    frame is taken."""
    from device.config import SensorConfig
    from device.observation import sensor_model_for

    k = rx_kernel.RxKernel(codec, sensor_model_for(SensorConfig(), Calibration(body_weight_n=700.0)),
                           ("ENCODER", "FSR_RIGHT"), 65)
    with pytest.raises(ValueError, match="at most 65"):  # never past its buffers
        k.run(66, bytes(132), bytes(528))
    rng = random.Random(5)
    for _ in range(40):
        for spec in codec.frames:
            data = bytearray(rng.randbytes(8))
            data[0] = frame_crc(spec.frame_id, data)
            frames = [bytes(data)]
            for bit in range(64):
                d = bytearray(data)
                d[bit // 8] ^= 1 << (bit % 8)
                frames.append(bytes(d))
            n = len(frames)
            k.reset()
            k.run(n, bytes(b for _ in range(n) for b in spec.frame_id.to_bytes(2, "little")), b"".join(frames))
            codes = k.codes[:n]
            for d, c in zip(frames, codes):
                try:
                    codec.decoder(spec.frame_id)(d)
                    ref_bad = False
                except FrameError:
                    ref_bad = True
                assert ((c & 15) == 2) == ref_bad


def _in_subprocess(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=120)


def test_without_the_kernel_the_loop_runs_on_the_python_path_and_requiring_it_fails_clearly(tmp_path):
    code = f"""
import can, uuid
from device.config import config_from_dict
from device.localbus import LocalCanBus
from device.loop import build_controller, SetupError
from device.scripted_mcu import ScriptedMcu
from device import rx_kernel, step_kernel
ch = f"x-{{uuid.uuid4().hex}}"
cfg = config_from_dict({{"bus": {{"interface": "virtual", "channel": ch}}}}, {str(ROOT / "device")!r})
bus, mb = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
ctl = build_controller(cfg, bus=bus)
mcu = ScriptedMcu(mb)
for k in range(300):
    mcu.step(k * 0.002)
    ctl.step(10**10 + k * 2_000_000)
print("backend", ctl.rx_backend, ctl.samples > 200, ctl.safety.state.name)
print("reason", rx_kernel.unavailable_reason())
try:
    build_controller(cfg, bus=bus, rx_kernel=True)
except SetupError as exc:
    print("required:", exc)
bus.shutdown(); mb.shutdown()
"""
    r = _in_subprocess(code, {"AFO_DEVICE_KERNEL": "python"})
    assert r.returncode == 0, r.stderr
    assert "backend python True RUNNING" in r.stdout
    assert "reason disabled by AFO_DEVICE_KERNEL=python" in r.stdout
    assert "required: the compiled receive kernel was required but cannot be used: disabled by" in r.stdout
    # a missing compiler (empty cache, no cc on PATH) is the same fallback, with the reason
    r = _in_subprocess(code, {"AFO_DEVICE_KERNEL_CACHE": str(tmp_path / "cache"), "PATH": str(tmp_path),
                              "CC": ""})
    assert r.returncode == 0, r.stderr
    assert "backend python True RUNNING" in r.stdout
    assert "no C compiler" in r.stdout


@needs_kernel
def test_without_python_headers_the_loop_keeps_the_receive_kernel_path(tmp_path):
    """No `Python.h` (a lean install): the fused kernel cannot be built, the loop runs on the receive
    kernel with the reason noted, and requiring the fused kernel fails with it."""
    code = f"""
import can, sysconfig, uuid
real = sysconfig.get_paths
sysconfig.get_paths = lambda *a, **k: {{**real(*a, **k), "include": {str(tmp_path)!r}}}
from device import step_kernel
from device.config import config_from_dict
from device.loop import build_controller, SetupError
from device.scripted_mcu import ScriptedMcu
ch = f"x-{{uuid.uuid4().hex}}"
cfg = config_from_dict({{"bus": {{"interface": "virtual", "channel": ch}}}}, {str(ROOT / "device")!r})
bus, mb = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
ctl = build_controller(cfg, bus=bus)
mcu = ScriptedMcu(mb)
for k in range(300):
    mcu.step(k * 0.002)
    ctl.step(10**10 + k * 2_000_000)
print("backends", ctl.rx_backend, ctl.step_backend, ctl.samples > 200, ctl.safety.state.name)
print("note", ctl.step_kernel_note)
try:
    build_controller(cfg, bus=bus, step_kernel=True)
except SetupError as exc:
    print("required:", exc)
bus.shutdown(); mb.shutdown()
"""
    r = _in_subprocess(code, {"AFO_DEVICE_KERNEL_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr
    assert "backends c python True RUNNING" in r.stdout
    assert "note no Python headers" in r.stdout
    assert "required: the fused step kernel was required but cannot be used: no Python headers" in r.stdout
