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
import random

import can
import pytest
from test_device_rx_kernel import CLEAN, FAULTY, T0, Pair, Stream, needs_step
from test_device_support import make_policy_onnx

from device import step_kernel
from device.loop import load_policy_for
from device.protocol import load_contract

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

    def run(self, obs):
        self.calls += 1
        out = self.inner.run(obs)
        return [math.nan] if self.every and self.calls % self.every == 0 else out

    def artifact_changed(self):
        return self.inner.artifact_changed()


class FlakySender:
    """The loop's bus sender, raising a bus error (`can.CanError`) on some calls (by its own random stream) and,
    once `boom` is set, a non-bus error on the next call (RuntimeError: the "internal error while sending" fault)."""

    def __init__(self, send, seed: int) -> None:
        self.send = send
        self.rng = random.Random(seed)
        self.boom = False

    def __call__(self, msg) -> None:
        if self.boom:
            self.boom = False
            raise RuntimeError("driver bug")
        if self.rng.random() < 0.01:
            raise can.CanOperationError("tx FIFO full")
        self.send(msg)


class QuietLoadStream(Stream):
    """`Stream` with a load cell that mostly reads below the vent check's 100 N (so that the other faults get
    their turn; a stuck-open valve still shows up now and then)."""

    def _plausible(self, name: str) -> bytes:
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


def _drive(pair: Pair, stream: Stream, periods: int, rng: random.Random, flaky_send: bool) -> Counted:
    """`periods` steps of both controllers with the same injected conditions: random ones first, then a quiet
    end: reset, e-stop, reset, a sender failure (`flaky_send`), reset, a graceful stop (fade-out, ARMED), an
    e-stop and, in FAULT, a failing log."""
    a, b = pair.ctls
    assert b.tail_backend == "c", b.tail_kernel_note
    assert a.tail_backend == "python"
    counted = b._tail = Counted(b._tail)
    for c in pair.ctls:
        c.policy = FlakyPolicy(c.policy)
        if flaky_send:
            assert c._send_plain is None  # (virtual bus: the loop's sender)
            c._send_bus = FlakySender(c._send_bus, seed=11)
    sensor_gap = status_gap = 0
    overruns = 0
    quiet = periods - 360
    status_id = stream.codec.frame_id("MCU_STATUS")
    for k in range(periods):
        frames = stream.period()
        if k < quiet and sensor_gap == 0 and rng.random() < 0.006:
            sensor_gap = rng.randrange(5, 30)  # stale sensors after 10 periods (20 ms)
        if k < quiet and status_gap == 0 and rng.random() < 0.006:
            status_gap = rng.randrange(30, 60)  # MCU heartbeat lost after 25 periods (50 ms)
        if sensor_gap:
            sensor_gap -= 1
            frames = [m for m in frames if m.arbitration_id == status_id]
        if status_gap:
            status_gap -= 1
            frames = [m for m in frames if m.arbitration_id != status_id]
        pair.send(frames)
        if k < quiet and overruns == 0 and rng.random() < 0.002:
            overruns = rng.choice((1, 2, 6))  # 6 in a row: a burst (5 within 0.1 s latch FAULT)
        pre = rng.random() < 0.5
        estop = (k < quiet and rng.random() < 0.002) or k in (periods - 342, periods - 200)
        reset = (k < quiet and rng.random() < 0.012) or k in (periods - 350, periods - 335, periods - 318)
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
            if k == periods - 327 and flaky_send:
                c._send_bus.boom = True
            if k == periods - 300:
                c.request_stop()  # fade-out, then ARMED
            if k == periods - 230:  # (a new run on the same controller: auto-start again)
                c._stopping = False
                c._stop_request.clear()
            if k == periods - 150:
                c.logger.failure = "disk full"  # a log that is no longer written (in FAULT: latched, reported)
        overruns = max(0, overruns - 1)
        pair.step(T0 + k * PERIOD)
    return counted


def _reasons(ctl) -> set[str]:
    return {t.reason.split(":")[0].split(" (")[0] for t in ctl.safety.transitions}


@needs_step
@pytest.mark.parametrize("transport, flaky_send", [("virtual", True), ("virtual", False), ("local", False)])
@pytest.mark.parametrize("probs", [CLEAN, FAULTY], ids=["clean", "faulty"])
def test_the_c_tail_equals_the_python_tail_on_fault_streams(codec, policy_path, tmp_path, probs, transport,
                                                            flaky_send):
    rng = random.Random(17 + (probs is FAULTY) + 2 * flaky_send + 4 * (transport == "local"))
    pair = Pair(codec, policy_path, tmp_path, TIGHT, transport=transport)
    try:
        counted = _drive(pair, QuietLoadStream(codec, rng, probs), 2500, rng, flaky_send)
        a, b = pair.ctls
        # the C tail drove most steady periods, and the unusual ones went to the Python tail
        assert counted.took > 600 and counted.handed > 50, (counted.took, counted.handed)
        seen = _reasons(a)  # the conditions were really exercised (each parametrization covers all three timeouts)
        need = {"started", "e-stop requested", "fault reset"}
        need |= {"stop requested", "stopped", "non-finite value"} if probs is CLEAN else {"E2E errors",
                                                                                           "sensor out of range"}
        assert a._log_failure == "disk full"
        if flaky_send and probs is CLEAN:
            need.add("internal error while sending")
        assert need <= seen, (need - seen, seen)
        if probs is CLEAN:  # (the faulty stream's own faults leave the timeouts less room)
            assert seen & {"stale sensors", "MCU heartbeat lost", "overrun burst"}, seen
        if flaky_send:
            assert a.bus_errors > 5, a.bus_errors
        assert a.frames_sent > 2500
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
    "stale timeout": ("if (ls_none || now_ns - last_sample > st_ns) goto handover;",
                      "if (ls_none || now_ns - last_sample > 2 * st_ns) goto handover;"),
    "heartbeat timeout": ("if (lst_none || now_ns - last_status > hb_ns) goto handover;", "if (lst_none) goto handover;"),
    "overrun window": ("else { RD(rd_true(inp, t->n_overrun, &b)); if (b) goto handover; }",
                       "else { RD(rd_true(inp, t->n_overrun, &b)); }"),
    "MCU reset count": ("if (!rc_none && !mrc_none && rc != mrc) goto handover;", "if (0) goto handover;"),
    "non-finite input": ("RD(rd_none(inp, t->n_non_finite, &none)); if (!none) goto handover;",
                         "RD(rd_none(inp, t->n_non_finite, &none));"),
    "alive counter": ("PyObject *nv = PyLong_FromLong((v + 1) & 0xF);", "PyObject *nv = PyLong_FromLong((v + 1) & 0x7);"),
    "E2E CRC": ("out[0] = (uint8_t)(r ^ 0xFF);", "out[0] = (uint8_t)r;"),
    "command encoding": ("r = (long long)nearbyint(x);", "r = (long long)x;"),
    "heartbeat schedule": ("if (sending && now_ns >= next_hb) {", "if (sending && now_ns > next_hb) {"),
    "heartbeat sample id": ("tx_encode(&t->hb, hv, hi, c, (int)sid, d);", "tx_encode(&t->hb, hv, hi, c, (int)(sid + 1) & 4095, d);"),
    "control refresh": ("if (ne || now_ns >= next_ctl) {", "if (ne) {"),
    "control e-stop bit": ("const int enable = si_state == 2 || si_state == 3, estop = si_state == 4;",
                           "const int enable = si_state == 2 || si_state == 3, estop = 0;"),
    "bus error count": ("|| rd_i64(inp, t->n_bus_errors, &n, NULL) != 0 || setattr_i64(inp, t->n_bus_errors, n + 1) < 0) {",
                        "|| rd_i64(inp, t->n_bus_errors, &n, NULL) != 0 || setattr_i64(inp, t->n_bus_errors, n) < 0) {"),
    "send-error fault": ('"internal error while sending: %U: %S"', '"internal error: %U: %S"'),
    "vent check": ("else if (vent_none) { vent_write = 1; vent_none = 0; }",
                   "else if (vent_none) { vent_write = 0; vent_none = 0; }"),
    "log failure": ("if (!ok) goto handover;\n        if ((log_cycle", "(void)ok;\n        if ((log_cycle"),
    "FAULT output": ("CK(PyObject_SetAttr(safety, t->n_valve, vo));", "CK(PyObject_SetAttr(safety, t->n_valve, Py_True));"),
}


#: the stream of the mutation check: clean frames, but MCU states other than ACTIVE, MCU resets, other-node e-stops
MUTATION_STREAM = {**CLEAN, "mcu_state": 0.3, "estop": 0.002}


@needs_step
@pytest.mark.parametrize("mutation", list(TAIL_MUTATIONS))
def test_a_wrong_tail_fails_the_comparison(codec, policy_path, tmp_path, monkeypatch, mutation):
    """Mutation check of the harness above: a kernel built from a tail with one small mistake must fail."""
    old, new = TAIL_MUTATIONS[mutation]
    assert step_kernel._EXT.count(old) == 1, old
    monkeypatch.setattr(step_kernel, "_EXT", step_kernel._EXT.replace(old, new))
    monkeypatch.setattr(step_kernel, "_MOD", None)
    monkeypatch.setattr(step_kernel, "_ERROR", None)
    monkeypatch.setenv("AFO_DEVICE_KERNEL_CACHE", str(tmp_path / "cache"))
    assert step_kernel.available(), step_kernel.unavailable_reason()
    rng = random.Random(17 + 2)
    pair = Pair(codec, policy_path, tmp_path, TIGHT)
    try:
        with pytest.raises(AssertionError):
            _drive(pair, QuietLoadStream(codec, rng, MUTATION_STREAM), 2500, rng, flaky_send=True)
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
