"""The period's tail in C (`device.step_kernel`, ``tail``: e-stop / stop / auto-start requests, `_watch`, the
safety supervisor's update, the command range check, `_transmit` with the alive counters, E2E CRCs and the
heartbeat / control-frame schedule, `_emit`, `_flush_transitions`) decides and sends exactly what the Python
tail does: a controller on the Python path and one on the fused kernel get the same fault-laden streams
(stale sensors, heartbeat loss, operator and other-node e-stops, a policy that returns NaN, out-of-range
samples, overrun bursts, rate-limit and clamp hits, soft start, fade-out, resets, a changed policy file, a
failing log, a sender that raises bus and non-bus errors) and every period must give the same command frames
on the wire (bit for bit), outputs, safety state and transitions, counters, log events and transmit
schedule (`test_device_rx_kernel.Pair`). Plus: the C tail really ran (most steady periods) and handed the
unusual ones over; and a mutation check: one-line mistakes in the tail's C source must each fail."""

from __future__ import annotations

import math
import os
import random
import re
import shutil
import socket
import subprocess
from pathlib import Path

import can
import pytest
from test_device_rx_kernel import (
    CLEAN,
    FAULTY,
    ROOT,
    T0,
    CaptureLogger,
    Pair,
    Stream,
    _state,
    _wire,
    needs_step,
)
from test_device_support import make_policy_onnx

from device import step_kernel
from device.cbuild import build_library
from device.loop import load_policy_for
from device.protocol import load_contract
from device.rx_kernel import _CFLAGS as RX_CFLAGS

PERIOD = 2_000_000
TIGHT = {"safety": {"max_rate_per_s": 4.0, "command_max": 0.6, "soft_start_s": 0.2, "fade_out_s": 0.1}}


@pytest.fixture(scope="module")
def codec():
    return load_contract()


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    # fires often on the stream's plausible samples (angle ~U(-0.5, 0.5), GRF ~0..1 BW): commands all over 0..1
    return make_policy_onnx(tmp_path_factory.mktemp("policy") / "tail.onnx", angle_threshold=0.0, grf_threshold=0.2,
                            gain=8.0)


class FlakyPolicy:
    """The real ONNX policy, but every `every`-th evaluation returns NaN (the same calls on both paths)."""

    def __init__(self, inner, every: int = 61) -> None:
        self.inner = inner
        self.every = every  # 0: never NaN
        self.calls = 0
        self.nan_next = False  # the next evaluation returns NaN

    def run(self, obs):
        self.calls += 1
        out = self.inner.run(obs)
        if self.nan_next:
            self.nan_next = False
            return [math.nan]
        return [math.nan] if self.every and self.calls % self.every == 0 else out

    def artifact_changed(self):
        return self.inner.artifact_changed()


class FlakySender:
    """The loop's bus sender, raising a bus error (`can.CanError`) on some calls (by its own random stream) and,
    once `boom` is set, a non-bus error on the next call (RuntimeError: the "internal error while sending" fault);
    `fail_ctl` = n: a non-bus error on each of the next n PC_CONTROL sends. `bus_errors` False: no bus errors
    (they count toward the bus-error budget, and the C tail leaves RUNNING periods with errors in its window to
    the Python path, for the window's 1 s)."""

    def __init__(self, send, seed: int) -> None:
        self.send = send
        self.rng = random.Random(seed)
        self.boom = False
        self.fail_ctl = 0
        self.bus_errors = True
        self.ctl_id = load_contract().frame_id("PC_CONTROL")

    def __call__(self, msg) -> None:
        if self.boom:
            self.boom = False
            raise RuntimeError("driver bug")
        if self.fail_ctl and msg.arbitration_id == self.ctl_id:
            self.fail_ctl -= 1
            raise RuntimeError("driver bug (PC_CONTROL)")
        if self.rng.random() < 0.01 and self.bus_errors:
            raise can.CanOperationError("tx FIFO full")
        self.send(msg)


class QuietLoadStream(Stream):
    """`Stream` with a load cell that mostly reads below the vent check's 100 N (so that the other faults get
    their turn; a stuck-open valve still shows up now and then)."""

    stuck = 0  # > 0: the encoder repeats one reading (for that many more sensor payloads)

    def _plausible(self, name: str) -> bytes:
        if name == "ENCODER" and self.stuck:
            self.stuck -= 1
            return self.codec.encode(name, {"EncCount": 0.1234}, 0, 0)
        if name == "LOADCELL":
            force = 300.0 if self.rng.random() < 0.003 else self.rng.uniform(0, 99.0)
            return self.codec.encode(name, {"LcCode": force}, 0, 0)
        return super()._plausible(name)


class Counted:
    """Counts the periods the C tail took (a result) and handed over (None)."""

    def __init__(self, tail) -> None:
        self.tail = tail
        self.took = self.handed = 0

    def __call__(self, ctl, now_ns):
        out = self.tail(ctl, now_ns)
        if out is None:
            self.handed += 1
        else:
            self.took += 1
        return out


def _mcu_status(stream: Stream, state: int) -> can.Message:
    """An MCU_STATUS frame of `stream`'s MCU (its alive counter, its reset count) reporting McuState `state`."""
    payload = stream.codec.encode("MCU_STATUS", {"McuState": state, "FaultFlags": 0, "ResetCount": stream.reset_count,
                                                 "UptimeMs": 1234}, 0, 0)
    rng, stream.rng = stream.rng, random.Random(state)  # (the stream's own draws stay as they were)
    try:
        return stream._frame("MCU_STATUS", 0, payload)
    finally:
        stream.rng = rng


def _short_write(pair: Pair, k: int) -> None:
    """A short write on the afo-local bus, as a full socket buffer leaves one: the first bytes of a record reach
    the MCU's end, the rest is kept to be finished first (`LocalCanBus._plain_failed`); the next command frame
    goes the bus's `_write` way (and must arrive whole, after it)."""
    from device.localbus import RECORD

    rec = RECORD.pack(0.0, 0x7F0, 0, 8, bytes([k & 0xFF] * 8))
    for c in pair.ctls:
        peer = c.bus._senders[0]
        assert peer.sock.send(rec[:10]) == 10
        peer.out = rec[10:]
        c.bus._refresh_fds()


#: the scripted checks between the random periods and the quiet end of `_drive` (period offset: what)
SCRIPT = 600


def _drive(pair: Pair, stream: Stream, periods: int, rng: random.Random, flaky_send: bool,
           policy_file: Path | None = None) -> Counted:
    """`periods` steps of both controllers with the same injected conditions: random ones first (and two stalls
    of 13 ms; on afo-local two short writes and a peer whose buffer fills), then `SCRIPT` periods of scripted
    faults, each from a fresh start: stale sensors, an overrun burst, the MCU VENTED past its grace, a stuck
    encoder, the policy file replaced (and restored), a stall, a NaN action, a clock jump of 40 s (the
    heartbeat's UptimeMs past 32.8 s from then on); then a quiet end: reset, e-stop, reset, a sender failure
    (`flaky_send`), reset with its PC_CONTROL pulse failing twice (`flaky_send`), reset, a graceful stop
    (fade-out, ARMED), a new start, a log_cycle that raises (and a new logger), reset, the MCU reporting its
    FAULT state, in FAULT a failing log and a clock jump of 30 s (UptimeMs wraps); on afo-local finally the bus
    shut down. Half the periods' `now_ns` are jittered (0-0.4 ms), the others on the 2 ms grid."""
    a, b = pair.ctls
    assert b.tail_backend == "c", b.tail_kernel_note
    assert a.tail_backend == "python"
    counted = b._tail = Counted(b._tail)
    for c in pair.ctls:
        c.policy = FlakyPolicy(c.policy)
        if flaky_send:
            assert c._send_plain is None  # (virtual bus: the loop's sender)
            c._send_bus = FlakySender(c._send_bus, seed=11)
    local = pair.transport == "local"
    sensor_gap = status_gap = 0
    overruns = 0
    end = periods - 360  # the quiet end
    quiet = end - SCRIPT  # the scripted checks
    status_id = stream.codec.frame_id("MCU_STATUS")
    original = policy_file.read_bytes() if policy_file is not None else b""
    jitter = random.Random(periods)  # (its own stream: the other draws stay as they were)
    offset = 0
    for k in range(periods):
        j = k - quiet
        frames = stream.period()
        if k < quiet and sensor_gap == 0 and rng.random() < 0.006:
            sensor_gap = rng.randrange(5, 30)  # stale sensors after 10 periods (20 ms)
        if k < quiet and status_gap == 0 and rng.random() < 0.006:
            status_gap = rng.randrange(30, 60)  # MCU heartbeat lost after 25 periods (50 ms)
        if j == 0:  # (from here on the MCU stays ACTIVE, never resets, and no other node asserts an e-stop)
            stream.p = {**stream.p, "mcu_state": 0.0, "estop": 0.0}
        if j == 160:
            sensor_gap = 15
        if sensor_gap:
            sensor_gap -= 1
            frames = [m for m in frames if m.arbitration_id == status_id]
        if status_gap:
            status_gap -= 1
            frames = [m for m in frames if m.arbitration_id != status_id]
        if j == 320:  # (RUNNING for 120 ms: past the MCU's 100 ms grace) the MCU stops driving
            frames.append(_mcu_status(stream, 3))
        if j == 360:
            stream.stuck = 120  # > 100 ms of one encoder reading while the right foot's load changes
        if k == periods - 160:  # (RUNNING since the reset 30 periods ago, past the ResetFault pulse's 50 ms)
            frames.append(_mcu_status(stream, 4))  # the MCU reports its FAULT state: the e-stop
        pair.send(frames)
        if k < quiet and overruns == 0 and rng.random() < 0.002:
            overruns = rng.choice((1, 2, 6))  # 6 in a row: a burst (5 within 0.1 s latch FAULT)
        if j == 230:
            overruns = 6
        pre = rng.random() < 0.5
        if j in (500, 520):
            pre = j == 500  # the replaced file seen by precheck_artifact, then by the tail's own check
        estop = (k < quiet and rng.random() < 0.002) or k in (periods - 342, periods - 200)
        reset = (k < quiet and rng.random() < 0.012) or j in (5, 190, 260, 330, 490, 510, 550, 585) or k in (
            periods - 350, periods - 335, periods - 318, periods - 312, periods - 190)
        if policy_file is not None and j in (500, 520):
            policy_file.write_bytes(original + b"\0")  # replaced on disk (another sha256): the safe state
        if policy_file is not None and j in (505, 540):
            policy_file.write_bytes(original)  # the verified bytes again: accepted after a reset
        if k in (400, 1100) or j == 565:
            offset += 13_000_000  # a stall of 13 ms (no timeout yet; the heartbeat catches up)
        if j == 590 or k == periods - 100:
            offset += 40_000_000_000 if j == 590 else 30_000_000_000  # the clock jumps (stale: FAULT)
        if local and k in (300, 1300):
            _short_write(pair, k)
        if local and k in (600, 1400):
            pair.hold_wire = True  # the MCU's end stops reading: its (small) buffer fills, frames are lost
            for c in pair.ctls:
                c.bus._senders[0].sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        if local and k in (640, 1440):
            pair.hold_wire = False
        for c in pair.ctls:
            if overruns:
                c._pending_overrun = True
            if pre:
                c.precheck_artifact()  # as the paced loop does before each deadline
            if estop:
                c.request_estop()
            if reset:
                c.request_reset()
            if k == quiet:
                c.policy.every = 0
            if k == quiet - 520 and flaky_send:
                c._send_bus.bus_errors = False  # (their 1 s window is empty again when the scripted checks begin)
            if j == 575:
                c.policy.nan_next = True
            if k == periods - 327 and flaky_send:
                c._send_bus.boom = True
            if k == periods - 318 and flaky_send:
                c._send_bus.fail_ctl = 2  # the reset's PC_CONTROL (ResetFault pulse) fails, and its retry
            if k == periods - 300:
                c.request_stop()  # fade-out, then ARMED
            if k == periods - 230:  # (a new run on the same controller: auto-start again)
                c._stopping = False
                c._stop_request.clear()
            if k == periods - 215:
                c.logger.boom = True  # log_cycle raises: logging off, the safe state
            if k == periods - 205:  # (a new log)
                c.logger = pair.logs[pair.ctls.index(c)]
                c._log_failure = None
            if k == periods - 150:
                c.logger.failure = "disk full"  # a log that is no longer written (in FAULT: latched, reported)
            if k == periods - 130:  # (a new log again: the C tail takes the FAULT periods again)
                assert c._log_failure == "disk full"  # (latched since)
                c.logger.failure = c._log_failure = None
            if local and k == periods - 20:
                c.bus.shutdown()  # the controller's bus goes away under it: bus errors, receiving and sending
        overruns = max(0, overruns - 1)
        pair.step(T0 + k * PERIOD + offset + (jitter.randrange(400_000) if jitter.random() < 0.5 else 0))
    return counted


def _reasons(ctl) -> set[str]:
    return {t.reason.split(":")[0].split(" (")[0] for t in ctl.safety.transitions}


@needs_step
@pytest.mark.parametrize("transport, flaky_send", [("virtual", True), ("virtual", False), ("local", False)])
@pytest.mark.parametrize("probs", [CLEAN, FAULTY], ids=["clean", "faulty"])
def test_the_c_tail_equals_the_python_tail_on_fault_streams(codec, policy_path, tmp_path, probs, transport,
                                                            flaky_send):
    rng = random.Random(17 + (probs is FAULTY) + 2 * flaky_send + 4 * (transport == "local"))
    own = tmp_path / "tail.onnx"  # (its own copy: the drive replaces it on disk)
    shutil.copy(policy_path, own)
    pair = Pair(codec, own, tmp_path, TIGHT, transport=transport)
    try:
        counted = _drive(pair, QuietLoadStream(codec, rng, probs), 3000, rng, flaky_send, policy_file=own)
        a, b = pair.ctls
        # the C tail drove most steady periods, and the unusual ones went to the Python tail
        assert counted.took > 600 and counted.handed > 50, (counted.took, counted.handed)
        seen = _reasons(a)  # the conditions were really exercised (each parametrization covers all three timeouts)
        need = {"started", "e-stop requested", "fault reset"}
        need |= {"stop requested", "stopped", "non-finite value", "log write failed", "sensor stuck",
                 "policy artifact changed",
                 "MCU not driving", "e-stop", "stale sensors", "overrun burst"} if probs is CLEAN else {
            "E2E errors", "sensor out of range"}
        if flaky_send and probs is CLEAN:
            need.add("internal error while sending")
        assert need <= seen, (need - seen, seen)
        if probs is CLEAN:  # (the faulty stream's own faults leave the timeouts less room)
            assert seen & {"stale sensors", "MCU heartbeat lost", "overrun burst"}, seen
        if flaky_send:
            assert a.bus_errors >= 3, a.bus_errors
        assert a.frames_sent > 3000
        assert pair.wire_ids[codec.frame_id("ACT_COMMAND")] > 2000  # (compared on the wire, either transport)
        if transport == "local":  # the short writes were finished in order, the full buffer lost frames
            assert pair.wire_ids[0x7F0] == 2 and a.bus.tx_dropped > 0 and a.bus.peers_lost == 0
    finally:
        pair.close()


@needs_step
def test_the_c_tail_hits_the_rate_limit_clamp_and_soft_start_like_python(codec, policy_path, tmp_path):
    """Commands of the steady RUNNING periods: the C tail's own shaping (rate limit, command_max clamp, soft
    start ramp) is what decides them, and equals the Python supervisor's."""
    rng = random.Random(5)
    pair = Pair(codec, policy_path, tmp_path, {"safety": {**TIGHT["safety"], "command_max": 0.3}})
    try:
        a, b = pair.ctls
        counted = b._tail = Counted(b._tail)
        stream = Stream(codec, rng, CLEAN)
        cmds = []
        for k in range(1500):
            pair.send(stream.period())
            pair.step(T0 + k * PERIOD)
            cmds.append(a.last_output.command)
        assert counted.took > 1400
        steps = [abs(y - x) for x, y in zip(cmds, cmds[1:])]
        limit = 4.0 * PERIOD * 1e-9
        assert max(cmds) == pytest.approx(0.3)  # the clamp
        assert sum(1 for d in steps if d == pytest.approx(limit, rel=1e-6)) > 50  # rate-limited periods
        started = next(t.t_ns for t in a.safety.transitions if t.reason == "started")
        k0 = (started - T0) // PERIOD
        ramp = [cmds[k] / (0.3 * (k - k0) * PERIOD / 0.2e9) for k in range(k0 + 1, k0 + 100) if cmds[k] > 0]
        assert ramp and max(ramp) <= 1.0 + 1e-9  # inside the soft-start envelope
    finally:
        pair.close()


#: wrong tails (each one small change in the tail's C source) the comparison must catch
TAIL_MUTATIONS = {
    "rate limit": ("if (target > prev + step) target = prev + step;", "if (target > prev + 2 * step) target = prev + step;"),
    "soft start": ("if (ramp < 1.0) target *= (0.0 > ramp ? 0.0 : ramp);", "if (ramp < 0.5) target *= (0.0 > ramp ? 0.0 : ramp);"),
    "command clamp": ("double target = raw < t->cmin ? t->cmin : (raw > t->cmax ? t->cmax : raw);", "double target = raw;"),
    "stale timeout": ("if (ls_none || SUB_OV(now_ns, last_sample, &d) || d > st_ns) goto handover;",
                      "if (ls_none || SUB_OV(now_ns, last_sample, &d) || d > 2 * st_ns) goto handover;"),
    "heartbeat timeout": ("if (lst_none || SUB_OV(now_ns, last_status, &d) || d > hb_ns) goto handover;",
                          "if (lst_none) goto handover;"),
    "overrun window": ("RD(rd_true(inp, t->n_overrun, &b)); if (b) goto handover;",
                       "RD(rd_true(inp, t->n_overrun, &b));"),
    "MCU reset count": ("if (!rc_none && !mrc_none && rc != mrc) goto handover;", "if (0) goto handover;"),
    "non-finite input": ("RD(rd_none(inp, t->n_non_finite, &none)); if (!none) goto handover;",
                         "RD(rd_none(inp, t->n_non_finite, &none));"),
    "alive counter": ("PyObject *nv = PyLong_FromLong((v + 1) & 0xF);", "PyObject *nv = PyLong_FromLong((v + 1) & 0x7);"),
    "E2E CRC": ("out[0] = (uint8_t)(r ^ 0xFF);", "out[0] = (uint8_t)r;"),
    "command encoding": ("r = (long long)nearbyint(x);", "r = (long long)x;"),
    "heartbeat schedule": ("if (sending && now_ns >= next_hb) {", "if (sending && now_ns > next_hb) {"),
    "heartbeat sample id": ("tx_encode(&t->hb, hv, hi, c, (int)sid, d8);",
                            "tx_encode(&t->hb, hv, hi, c, (int)(sid + 1) & 4095, d8);"),
    "control refresh": ("if (ne || now_ns >= next_ctl) {", "if (ne) {"),
    "control e-stop bit": ("const int enable = si_state == 2 || si_state == 3, estop = si_state == 4;",
                           "const int enable = si_state == 2 || si_state == 3, estop = 0;"),
    "bus error count": ("|| rd_i64(inp, t->n_bus_errors, &n, NULL) != 0 || setattr_i64(inp, t->n_bus_errors, n + 1) < 0) {",
                        "|| rd_i64(inp, t->n_bus_errors, &n, NULL) != 0 || setattr_i64(inp, t->n_bus_errors, n) < 0) {"),
    "send-error fault": ('"internal error while sending: %S: %S"', '"internal error: %S: %S"'),
    "vent check": ("else if (vent_none) { vent_write = 1; vent_none = 0; }",
                   "else if (vent_none) { vent_write = 0; vent_none = 0; }"),
    "log failure": ("if (!ok) goto handover;\n        if ((log_cycle", "(void)ok;\n        if ((log_cycle"),
    "FAULT output": ("CK(PyObject_SetAttr(safety, t->n_valve, vo), s_emit);",
                     "CK(PyObject_SetAttr(safety, t->n_valve, Py_True), s_emit);"),
    # (the review of 8e7be44: mutations the drive did not catch then)
    "artifact reason ignored": ("RD(rd_none(ctl, t->n_art_reason, &none)); if (!none) goto handover;",
                                "RD(rd_none(ctl, t->n_art_reason, &none));"),
    "artifact_changed ignored": ("if (art_why != Py_None) goto handover;", "(void)0;"),
    "logger_failed not called": ("r = exc == NULL ? NULL : PyObject_CallMethodOneArg(ctl, t->n_logger_failed, exc);",
                                 "r = exc == NULL ? NULL : Py_NewRef(Py_None);"),
    "stuck reason": ("RD(rd_none(ctl, t->n_stuck, &none)); if (!none) goto handover;",
                     "RD(rd_none(ctl, t->n_stuck, &none));"),
    "MCU not driving": ("if (!ms_none && ms != 2 && d > grace) goto handover;", "if (0) goto handover;"),
    "MCU FAULT state": ("if (!ms_none && ms == 4) goto handover;", "(void)ms;"),
    "vent fault": ("if (d >= window && force > maxf) goto handover;", "(void)maxf;"),
    "e-stop request": ("RD(rd_true(ctl, t->n_estop_req, &b)); if (b) goto handover;",
                       "RD(rd_true(ctl, t->n_estop_req, &b));"),
    "stop request": ("RD(rd_true(ctl, t->n_stopping, &b)); if (b) goto handover;",
                     "RD(rd_true(ctl, t->n_stopping, &b));"),
    "uptime wrap": ("floordiv(uptime_ns, 1000000) & 0xFFFF;", "floordiv(uptime_ns, 1000000) & 0x7FFF;"),
    "heartbeat catch-up": ("next_hb = hb_next <= now_ns ? hb_late : hb_next;", "next_hb = hb_next;"),
    "/action after a failed ACT send": ("if (sending && ev != NULL) {", "if (ev != NULL) {"),
    "reset pulse cleared on a non-bus error": (
        "if (r == 1) sending = 0;\n            else CK(PyObject_SetAttr(ctl, t->n_reset_pulse, Py_False), s_emit);",
        "if (r == 1) { PyObject *e1, *e2, *e3; PyErr_Fetch(&e1, &e2, &e3); PyObject_SetAttr(ctl, t->n_reset_pulse, "
        "Py_False); PyErr_Restore(e1, e2, e3); sending = 0; }\n"
        "            else CK(PyObject_SetAttr(ctl, t->n_reset_pulse, Py_False), s_emit);"),
    "FAULT keeps unseen bus errors": ("if (bus_new != 0) CK(setattr_i64(inp, t->n_bus_errors, 0), s_emit);", "(void)0;"),
}

#: mistakes only the afo-local drive (the kernel writes the records itself) can show
LOCAL_TAIL_MUTATIONS = {
    "afo-local record with the ACT id": ("PyObject *a[4] = {fds, id, data, tw};", "PyObject *a[4] = {fds, t->id_act, data, tw};"),
    "afo-local partial write dropped": ("if (bad != NULL && bad != Py_None) {", "if (0) {"),
    "afo-local closed bus ignored": ("if (!closed && PyTuple_CheckExact(fds)) {", "if (PyTuple_CheckExact(fds)) {"),
}

#: mistakes of the review findings' own tests (name: (old, new, the test that must fail and its argument))
TARGETED_TAIL_MUTATIONS = {
    "e-stop flag cleared by the commit": (
        "    CK(PyObject_SetAttr(inp, t->n_estop, Py_False), s_emit);\n",
        "    CK(PyObject_SetAttr(inp, t->n_estop, Py_False), s_emit);\n"
        "    CK(PyObject_SetAttr(ctl, t->n_estop_req, Py_False), s_emit);\n", "estop", "artifact_changed"),
    "BaseException while sending is a fault": ("return PyErr_ExceptionMatches(PyExc_Exception) ? 1 : -1;", "return 1;",
                                               "interrupt", "send"),
    "BaseException while deciding is swallowed": ("if (!PyErr_ExceptionMatches(PyExc_Exception)) goto done;",
                                                  "if (0) goto done;", "interrupt", "artifact_changed"),
    "an error after the commit began raises": (
        "if (r != NULL) { Py_DECREF(r); Py_XDECREF(exc); return 0; }",
        "if (r != NULL) { Py_DECREF(r); PyErr_SetObject((PyObject *)Py_TYPE(exc), exc); Py_XDECREF(exc); return -1; }",
        "commit", False),
    "carried send errors ignored": ("if (e2e_new != 0 || bus_new != 0) goto handover;", "if (e2e_new != 0) goto handover;",
                                    "budget", "virtual"),
}


#: the stream of the mutation check: clean frames, but MCU states other than ACTIVE, MCU resets, other-node e-stops
MUTATION_STREAM = {**CLEAN, "mcu_state": 0.3, "estop": 0.002}


def _targeted(check: str):
    return {"estop": lambda *a: test_an_estop_requested_while_the_tail_calls_python_code_is_not_lost(*a),
            "interrupt": lambda *a: test_a_keyboard_interrupt_leaves_step_on_both_paths(*a),
            "commit": lambda *a: test_an_error_after_the_tail_began_sends_the_period_once(*a),
            "budget": lambda *a: test_failed_sends_count_toward_the_bus_error_budget(*a)}[check]


@needs_step
@pytest.mark.parametrize("mutation", [*TAIL_MUTATIONS, *LOCAL_TAIL_MUTATIONS, *TARGETED_TAIL_MUTATIONS])
def test_a_wrong_tail_fails_the_comparison(codec, policy_path, tmp_path, monkeypatch, mutation):
    """Mutation check of the harness above: a kernel built from a tail with one small mistake must fail (the
    drive on the virtual bus with a flaky sender; the afo-local drive; or the review finding's own test)."""
    old, new, *target = {**TAIL_MUTATIONS, **LOCAL_TAIL_MUTATIONS, **TARGETED_TAIL_MUTATIONS}[mutation]
    assert step_kernel._EXT.count(old) == 1, old
    monkeypatch.setattr(step_kernel, "_EXT", step_kernel._EXT.replace(old, new))
    monkeypatch.setattr(step_kernel, "_MOD", None)
    monkeypatch.setattr(step_kernel, "_ERROR", None)
    monkeypatch.setenv("AFO_DEVICE_KERNEL_CACHE", str(tmp_path / "cache"))
    assert step_kernel.available(), step_kernel.unavailable_reason()
    local = mutation in LOCAL_TAIL_MUTATIONS
    rng = random.Random(17 + 2 + 4 * local)
    own = tmp_path / "tail.onnx"  # (the drive replaces it on disk)
    shutil.copy(policy_path, own)
    pair = Pair(codec, own, tmp_path, TIGHT, transport="local" if local else "virtual")
    try:
        # the mutated kernel was built and runs the tail (outside the raises: a kernel that no longer builds, or
        # gives no tail, must not count as caught)
        assert pair.ctls[1].tail_backend == "c", pair.ctls[1].tail_kernel_note
        with pytest.raises((AssertionError, pytest.fail.Exception)):
            if target:
                check, arg = target
                _targeted(check)(codec, own, tmp_path, arg)
            else:
                _drive(pair, QuietLoadStream(codec, rng, MUTATION_STREAM), 3000, rng, flaky_send=not local,
                       policy_file=own)
    finally:
        pair.close()


def test_the_flaky_policy_wraps_the_real_session(policy_path, tmp_path):
    """(The test double above: NaN on its schedule, the real session's output otherwise.)"""
    from device.config import config_from_dict

    cfg = config_from_dict({"bus": {"interface": "virtual", "channel": "x"}, "policy": {"path": str(policy_path)}},
                           tmp_path)
    fp = FlakyPolicy(load_policy_for(cfg), every=3)
    outs = [float(fp.run([0.1] * 8)[0]) for _ in range(6)]
    assert math.isnan(outs[2]) and math.isnan(outs[5]) and all(0.0 <= x <= 1.0 for x in outs[:2])


# ---------------------------------------------------------------------------------------------- review findings
def _steady(codec, policy_path, tmp_path, transport: str = "virtual", seed: int = 3, warm: int = 400,
            overrides: dict = TIGHT):
    """A pair brought to steady RUNNING on the clean stream (compared every period); (pair, stream, next k)."""
    rng = random.Random(seed)
    pair = Pair(codec, policy_path, tmp_path, overrides, transport=transport)
    a, b = pair.ctls
    assert a.tail_backend == "python" and b.tail_backend == "c", b.tail_kernel_note
    b._tail = Counted(b._tail)
    stream = QuietLoadStream(codec, rng, CLEAN)
    for k in range(warm):
        pair.send(stream.period())
        pair.step(T0 + k * PERIOD)
    assert a.safety.state.name == "RUNNING" and b.safety.state.name == "RUNNING"
    return pair, stream, warm


class EstopFromAnotherThread:
    """The real policy, whose `artifact_changed` (an os.stat that gives the GIL away) is where another thread
    calls `request_estop()` (an operator's e-stop button) once `fire` is set."""

    def __init__(self, inner, ctl) -> None:
        self.inner, self.ctl, self.fire = inner, ctl, False

    def run(self, obs):
        return self.inner.run(obs)

    def artifact_changed(self):
        if self.fire:
            self.fire = False
            self.ctl.request_estop()
        return self.inner.artifact_changed()


class FailureFromAnotherThread(CaptureLogger):
    """A logger whose `failure` property is where another thread requests the e-stop."""

    ctl = None
    fire = False

    @property
    def failure(self):
        if self.fire:
            self.fire = False
            self.ctl.request_estop()
        return None

    @failure.setter
    def failure(self, value) -> None:
        pass


@needs_step
@pytest.mark.parametrize("where", ["artifact_changed", "logger.failure"])
def test_an_estop_requested_while_the_tail_calls_python_code_is_not_lost(codec, policy_path, tmp_path, where):
    """Review finding 1: an e-stop requested (by another thread) while the tail's decision phase runs Python code
    latches the safe state in the next period on both paths (the C tail used to clear it: RUNNING on)."""
    pair, stream, k = _steady(codec, policy_path, tmp_path)
    try:
        a, b = pair.ctls
        hooks = []
        for i, c in enumerate(pair.ctls):
            if where == "artifact_changed":
                c.policy = EstopFromAnotherThread(c.policy, c)
                hooks.append(c.policy)
            else:
                lg = FailureFromAnotherThread()
                lg.events = pair.logs[i].events
                lg.ctl = c
                c.logger = lg
                hooks.append(lg)
        took = b._tail.took
        for j in range(4):
            for h in hooks:
                h.fire = j == 0
            pair.send(stream.period())
            pair.step(T0 + (k + j) * PERIOD)  # (equal every period)
            if j == 0:
                assert b._tail.took == took + 1  # the C tail ran the period of the request
        for c in pair.ctls:
            assert c.safety.state.name == "FAULT" and c.safety.reason == "e-stop requested"
            assert c.safety.transitions[-1].t_ns == T0 + (k + 1) * PERIOD
    finally:
        pair.close()


@needs_step
@pytest.mark.parametrize("where", ["send", "artifact_changed"])
def test_a_keyboard_interrupt_leaves_step_on_both_paths(codec, policy_path, tmp_path, where):
    """Review finding 2: a BaseException that is no Exception (Ctrl-C in the sender or in the policy file check)
    leaves `step()` on the C tail as on the Python path, neither a FAULT nor swallowed; the file checked once."""
    pair, stream, k = _steady(codec, policy_path, tmp_path)
    try:
        calls = []
        for c in pair.ctls:
            n = {"send": 0, "check": 0}
            calls.append(n)
            if where == "send":
                inner = c._send_bus

                def send(msg, inner=inner, n=n):
                    n["send"] += 1
                    if n["send"] == 1:
                        raise KeyboardInterrupt
                    inner(msg)
                c._send_bus = send
            else:
                class Check:
                    def __init__(self, inner, n) -> None:
                        self.inner, self.n = inner, n

                    def run(self, obs):
                        return self.inner.run(obs)

                    def artifact_changed(self):
                        self.n["check"] += 1
                        if self.n["check"] == 1:
                            raise KeyboardInterrupt
                        return self.inner.artifact_changed()
                c.policy = Check(c.policy, n)
                c._artifact_checked = False
        pair.send(stream.period())
        for c in pair.ctls:
            with pytest.raises(KeyboardInterrupt):
                c.step(T0 + k * PERIOD)
            assert c.safety.state.name == "RUNNING" and c.safety.fault_count == 0
        assert calls[0] == calls[1] and calls[0][where.replace("artifact_changed", "check")] == 1
    finally:
        pair.close()


@needs_step
@pytest.mark.parametrize("fault_fails", [False, True], ids=["faulted-in-c", "tail-committed"])
def test_an_error_after_the_tail_began_sends_the_period_once(codec, policy_path, tmp_path, fault_fails):
    """Review finding 3: an error inside the C tail after its first frame went out (here: the heartbeat's alive
    counter made a str by the sender) is the safe state, latched, and nothing of the period is sent again: one
    ACT_COMMAND, as on the Python path (it used to fault in the loop and transmit the period a second time). With
    `fault_fails` even recording that fault fails once: the loop ends the period (TailCommitted), still once."""
    pair, stream, k = _steady(codec, policy_path, tmp_path)
    try:
        a, b = pair.ctls
        act, hb = codec.frame_id("ACT_COMMAND"), codec.frame_id("PC_HEARTBEAT")
        for tx in pair.tx:
            _wire(tx)
        for c in pair.ctls:
            inner = c._send_bus

            def send(msg, inner=inner, c=c):
                inner(msg)
                if msg.arbitration_id == act:
                    c._tx_counter[hb] = "x"  # (what a bug elsewhere could do)
            c._send_bus = send
            c._next_hb = 0  # the heartbeat is due
        if fault_fails:
            real = b.safety.fault
            left = [1]

            def fault(t_ns, reason):
                if left[0]:
                    left[0] -= 1
                    raise MemoryError
                return real(t_ns, reason)
            b.safety.fault = fault
        pair.send(stream.period())
        cycles = [c.cycle for c in pair.ctls]
        took = b._tail.took
        outs = [c.step(T0 + k * PERIOD) for c in pair.ctls]
        wires = [_wire(tx) for tx in pair.tx]
        assert wires[0] == wires[1] and [w[0] for w in wires[1]] == [act], wires  # one command frame, once
        assert b._tail.took == took + (0 if fault_fails else 1)  # (the C tail ran it; raised TailCommitted)
        for c, out, n in zip(pair.ctls, outs, cycles):
            assert c.safety.state.name == "FAULT" and c.cycle == n + 1 and c.last_output is out
            assert out.state.name == "FAULT"
        assert a.safety.reason.startswith("internal error while sending: TypeError")
        assert b.safety.reason.startswith("internal error in tail: TypeError")
        if fault_fails:
            assert "could not be recorded" in b.safety.reason and out.valve == 0
        assert a.frames_sent == b.frames_sent
        # and the next periods are the safe state on both paths (the C tail's), the same frames
        for c in pair.ctls:
            c._tx_counter[hb] = 0
            c._send_bus = c.bus.send
        for j in range(1, 30):
            pair.send(stream.period())
            outs = [c.step(T0 + (k + j) * PERIOD) for c in pair.ctls]
            assert repr(outs[0]) == repr(outs[1]) and outs[0].valve == 0
            wires = [_wire(tx) for tx in pair.tx]
            assert wires[0] == wires[1]
        assert b._tail.took > took + 25
    finally:
        pair.close()


@needs_step
@pytest.mark.parametrize("transport", ["virtual", "local"])
def test_failed_sends_count_toward_the_bus_error_budget(codec, policy_path, tmp_path, transport):
    """Review finding 4 (the Python reference and the C tail): bus errors of the *sends* count in the next
    period's update, so a bus that refuses every frame ends in the safe state (README: "bus errors ... end in the
    safe state"; default budget 3 in 1 s); they used to be zeroed before any update saw them (RUNNING for ever)."""
    pair, stream, k = _steady(codec, policy_path, tmp_path, transport=transport, overrides={})
    try:
        def refuse(*args):
            raise can.CanOperationError("tx FIFO full")
        for c in pair.ctls:
            c._send_bus = refuse  # (receiving goes on: only the sends fail)
            if c._send_plain is not None:  # (afo-local, the fused kernel's controller)
                c._send_plain = refuse
        for j in range(6):
            pair.send(stream.period())
            pair.step(T0 + (k + j) * PERIOD)
        for c in pair.ctls:
            assert c.safety.state.name == "FAULT", c.safety.reason
            assert c.safety.reason == "bus errors: more than 3 in 1 s"
            assert c.frames_sent == pair.ctls[0].frames_sent and c.bus_errors >= 4
    finally:
        pair.close()


#: C-API functions newer than 3.10 (3.11: PyType_GetName / GetQualName, PyFloat_Pack*; 3.12: the raised-exception
#: API, PyType_GetDict; 3.13: GetOptionalAttr, GetItemRef, PyLong_AsInt, PyList_Extend, Py_GetConstant, PyModule_Add)
_NEWER_C_API = ("PyType_GetName", "PyType_GetQualName", "PyFloat_Pack2", "PyFloat_Pack4", "PyFloat_Pack8",
                "PyErr_GetRaisedException", "PyErr_SetRaisedException", "PyType_GetDict", "PyObject_GetOptionalAttr",
                "PyDict_GetItemRef", "PyLong_AsInt", "PyList_Extend", "Py_GetConstant", "PyModule_Add",
                "PyThreadState_GetUnchecked")


def test_the_kernel_sources_use_no_c_api_newer_than_python_3_10():
    """Review finding 5: pyproject says requires-python >= 3.10; a C-API function from 3.11+ (PyType_GetName was)
    breaks the whole extension there. (The build under a real 3.10, where there is one: the next test.)"""
    src = step_kernel._EXT
    assert not [name for name in _NEWER_C_API if re.search(rf"\b{name}\s*\(", src)]
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'requires-python = ">=3.10"' in pyproject  # (widen the list above if this moves)


def _python310():
    cand = [os.environ.get("AFO_TEST_PYTHON310"), shutil.which("python3.10"),
            *sorted(str(p) for p in Path.home().glob(".pyenv/versions/3.10*/bin/python3.10"))]
    for exe in filter(None, cand):
        try:
            r = subprocess.run([exe, "-c", "import sysconfig; print(sysconfig.get_paths()['include'])"],
                               capture_output=True, text=True, timeout=30)
        except OSError:
            continue
        if r.returncode == 0 and (Path(r.stdout.strip()) / "Python.h").is_file():
            return exe, r.stdout.strip()
    return None


@needs_step
def test_the_fused_kernel_builds_and_loads_under_python_3_10(tmp_path):
    """Review finding 5, for real where a Python 3.10 with headers is found (AFO_TEST_PYTHON310, PATH, pyenv):
    the extension compiled against its headers imports there and makes a tail kernel's exception type."""
    found = _python310()
    if found is None:
        pytest.skip("no Python 3.10 with headers here (set AFO_TEST_PYTHON310)")
    exe, include = found
    lib = build_library("afo_step", step_kernel._EXT, (*RX_CFLAGS, f"-I{include}"), tmp_path)
    mod = tmp_path / "afo_step.so"
    shutil.copy(lib, mod)
    r = subprocess.run([exe, "-c", "import sys; sys.path.insert(0, sys.argv[1]); import afo_step; "
                        "print(sys.version_info[:2], afo_step.TailCommitted.__mro__[1].__name__, "
                        "callable(afo_step.new_tail))", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["(3,", "10)", "RuntimeError", "True"], r.stdout


@needs_step
@pytest.mark.parametrize("case", ["uptime-overflows-int64", "now-near-2**63"])
def test_clock_values_beyond_int64_arithmetic_go_to_the_python_path(codec, policy_path, tmp_path, case):
    """Review findings 9 and 10: a clock difference or sum that int64 cannot hold (a start time far in the past,
    a `now_ns` so near 2**63 that the next PC_CONTROL time is beyond it) is handed to the Python path, whose ints
    have no overflow: the same frames and decisions (the C tail used to compute a wrapped heartbeat uptime,
    undefined behaviour, and to raise for a `now_ns` >= 2**63, which the loop turned into an internal-error fault
    and a second transmit); a `now_ns` that is no exact int or beyond int64 is handed over, nothing changed."""
    pair, stream, k = _steady(codec, policy_path, tmp_path)
    try:
        b = pair.ctls[1]
        if case == "uptime-overflows-int64":
            for c in pair.ctls:
                c._t0 = -(2**63) + 5  # (an int64 still: now - t0 is not)
                c._next_hb = 0
            start = T0 + k * PERIOD
        else:
            start = 2**63 - 45 * PERIOD  # (now + the PC_CONTROL period overflows int64; now itself not yet)
            # not an int, an int subclass, beyond int64: handed over, nothing changed
            before = _state(b)
            for now in (2**63, 2**64 + 3, True, float(T0)):
                assert b._tail(b, now) is None
            assert _state(b) == before
        handed = b._tail.handed
        for j in range(20):
            pair.send(stream.period())
            pair.step(start + j * PERIOD)  # (equal every period, frames included)
        assert b._tail.handed > handed
    finally:
        pair.close()
