"""The control loop end to end: scripted MCU on a real python-can virtual bus, a real ONNX Runtime
policy, the real codec, and the MCAP log read back with the mcap library."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from test_device_support import make_policy_onnx

from device.config import config_from_dict
from device.logging import open_run_logger
from device.loop import Controller, build_controller
from device.protocol import load_contract
from device.safety import State
from device.scripted_mcu import GaitScript, ScriptedMcu

DT = 0.002
T0 = 10_000_000_000


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory) -> Path:
    return make_policy_onnx(tmp_path_factory.mktemp("policy") / "tiny.onnx")


@pytest.fixture(scope="module")
def nan_policy_path(tmp_path_factory) -> Path:
    return make_policy_onnx(tmp_path_factory.mktemp("policy") / "nan.onnx", nan=True)


class Rig:
    """Controller + scripted MCU on one virtual channel, stepped in lockstep every 2 ms."""

    def __init__(self, policy_file: Path, tmp: Path, log: bool = False, script: GaitScript | None = None,
                 **overrides) -> None:
        channel = f"afo-{uuid.uuid4().hex}"
        data = {"bus": {"channel": channel}, **overrides,
                "policy": {"path": str(policy_file), **overrides.get("policy", {})}}
        self.cfg = config_from_dict(data, tmp)
        self.buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
        self.mcu = ScriptedMcu(self.buses[1], script or GaitScript())
        self.panel = self.buses[2]  # a third node (operator panel) on the same bus
        self.log_path = tmp / f"{channel}.mcap"
        self.logger = open_run_logger(self.log_path) if log else None
        self.ctl: Controller = build_controller(self.cfg, bus=self.buses[0], logger=self.logger)
        self.dt = 1.0 / self.cfg.rate_hz
        self.k = 0
        self.outputs = []

    def step(self, n: int = 1, jitter=None) -> None:
        """`n` periods; `jitter(k)` (s) delays each wake-up behind its deadline, as a paced loop would."""
        for _ in range(n):
            t = self.k * self.dt
            self.mcu.step(t)
            deadline = T0 + int(round(t * 1e9))
            if jitter is None:
                out = self.ctl.step(deadline)
            else:
                out = self.ctl.step(deadline + int(jitter(self.k) * 1e9), deadline_ns=deadline)
            self.outputs.append((out.command, out.valve, out.state, out.sample_id))
            self.k += 1

    def step_until(self, cond, limit: int = 2000) -> int:
        for i in range(limit):
            self.step()
            if cond():
                return i
        raise AssertionError("condition not reached")

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()


@pytest.fixture
def rigs():
    made = []
    yield made
    for r in made:
        r.close()


def make_rig(rigs, *a, **kw) -> Rig:
    r = Rig(*a, **kw)
    rigs.append(r)
    return r


def last_mcu_command(rig: Rig):
    rig.mcu.poll(rig.k * rig.dt)
    return rig.mcu.commands[-1]


def read_mcap(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def test_end_to_end_with_mcap_read_back(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, log=True)
    rig.step(1100)  # 2.2 s of gait: two strides
    summary = rig.ctl.finish()
    assert summary.frames_received > 4 * 1100 and summary.frames_received == summary.frames_logged
    assert summary.faults == 0 and summary.e2e_errors == 0 and summary.samples == 1100
    log = read_mcap(rig.log_path)
    assert len(log["/can/rx"]) == summary.frames_received
    assert len(log["/can/tx"]) == summary.frames_sent
    assert all(m["ok"] for m in log["/can/rx"])
    assert len(log["/sensors"]) == 1100 and len(log["/observation"]) == 1100
    assert [m["state"] for m in log["/safety/state"]] == ["ARMED", "RUNNING"]
    assert log["/observation"][0]["names"][4] == "grf_r_vertical"
    assert log["/run/summary"][0]["frames_received"] == summary.frames_received
    # which code paths drove the run is on record (incident analysis)
    assert log["/run/summary"][0]["backends"] == {"rx": rig.ctl.rx_backend, "step": rig.ctl.step_backend,
                                                  "step_kernel_note": rig.ctl.step_kernel_note,
                                                  "tail": rig.ctl.tail_backend,
                                                  "tail_kernel_note": rig.ctl.tail_kernel_note}
    # every period one ACT_COMMAND, tagged with the sample id it was computed from
    cmds = rig.mcu.commands
    assert len(cmds) >= 1099
    sids = [c[3] for c in cmds[-100:]]
    assert sids == sorted(sids) and len(set(sids)) == 100
    # the policy assists during stance with a high ankle angle: the actuator pulled the cable
    act = [m["command"] for m in log["/action"]]
    assert max(act) > 0.5 and min(act[600:]) < 0.05
    assert max(m["cable_force"] for m in log["/sensors"]) > 100.0
    # 100 Hz PC heartbeat and 10 Hz PC_CONTROL (+ changes) reached the MCU
    names = [n for n, _ in rig.mcu.received]
    assert 215 <= names.count("PC_HEARTBEAT") <= 225
    assert 22 <= names.count("PC_CONTROL") <= 26


def test_lockstep_is_deterministic(policy_path, tmp_path, rigs):
    a = make_rig(rigs, policy_path, tmp_path)
    b = make_rig(rigs, policy_path, tmp_path)
    a.step(600)
    b.step(600)
    assert a.outputs == b.outputs
    assert any(c > 0.1 for c, *_ in a.outputs)


def test_crc_errors_beyond_budget_vent_in_the_same_period(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, safety={"e2e_error_budget": 5})
    rig.step_until(lambda: rig.outputs[-1][0] > 0.2)
    rig.mcu.corrupt_next_crc = 6  # 4 sensor frames this sample + 2 of the next
    rig.step()
    assert rig.outputs[-1][2] is State.RUNNING  # 4 errors: within budget
    rig.step()
    command, valve, state, _ = rig.outputs[-1]
    assert state is State.FAULT and (command, valve) == (0.0, 0)
    assert "E2E errors" in rig.ctl.safety.reason
    t, cmd, v, _ = last_mcu_command(rig)
    assert (cmd, v) == (0.0, 0)  # the frame of that very period already vents
    # 6 bad CRCs, plus the counter jumps they leave on the next good FT_CUFF and FSR_RIGHT frames
    assert rig.ctl.e2e_errors == 8


def test_silent_mcu_is_a_stale_sensor_fault_within_timeout(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path)
    rig.step(100)
    rig.mcu.silent = True
    n = rig.step_until(lambda: rig.outputs[-1][2] is State.FAULT, limit=50)
    assert "stale sensors" in rig.ctl.safety.reason
    assert n * DT <= rig.cfg.safety.stale_timeout_s + DT
    assert last_mcu_command(rig)[1:3] == (0.0, 0)


def test_missing_mcu_status_is_a_heartbeat_fault(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path)
    rig.step(100)
    rig.mcu.status_silent = True
    n = rig.step_until(lambda: rig.outputs[-1][2] is State.FAULT, limit=100)
    assert "MCU heartbeat lost" in rig.ctl.safety.reason
    assert n * DT <= rig.cfg.safety.heartbeat_timeout_s + 0.01 + DT


def test_estop_from_another_node_and_reset(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path)
    rig.step(300)
    assert rig.outputs[-1][2] is State.RUNNING
    codec = load_contract()
    frame = codec.encode("PC_CONTROL", {"Enable": 0, "EStop": 1, "ResetFault": 0}, counter=0)
    rig.panel.send(can.Message(arbitration_id=codec.frame_id("PC_CONTROL"), data=frame, is_extended_id=False))
    rig.step()
    assert rig.outputs[-1][:3] == (0.0, 0, State.FAULT) and "e-stop" in rig.ctl.safety.reason
    rig.step(50)
    assert rig.outputs[-1][2] is State.FAULT  # latched
    rig.ctl.request_reset()
    rig.step()
    assert rig.ctl.safety.state is State.CONFIGURED
    n = rig.step_until(lambda: rig.ctl.safety.state is State.RUNNING, limit=20)  # auto re-arm
    assert n <= 6  # as soon as a fresh MCU_STATUS (100 Hz) shows the MCU out of its fault
    rig.step()
    assert rig.mcu.state == 2  # and the MCU drives again
    resets = [s for n, s in rig.mcu.received if n == "PC_CONTROL" and s["ResetFault"] >= 0.5]
    assert len(resets) == 1


def test_operator_estop_request(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path)
    rig.step(200)
    rig.ctl.request_estop()
    rig.step()
    assert rig.outputs[-1][:3] == (0.0, 0, State.FAULT)
    rig.mcu.poll(rig.k * DT)
    assert rig.mcu.state == 4  # the MCU saw PC_CONTROL.EStop in that same period and faulted too


def test_policy_error_at_run_time_is_a_fault(nan_policy_path, tmp_path, rigs):
    script = GaitScript(angle_amplitude_rad=0.6)  # goes below -0.5 rad, where the policy yields NaN
    rig = make_rig(rigs, nan_policy_path, tmp_path, script=script)
    rig.step_until(lambda: rig.outputs[-1][2] is State.FAULT, limit=1000)
    assert "policy error" in rig.ctl.safety.reason and "non-finite" in rig.ctl.safety.reason
    assert rig.outputs[-1][:2] == (0.0, 0)


def test_out_of_range_sensor_is_a_fault(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, script=GaitScript(angle_amplitude_rad=0.8))
    rig.step_until(lambda: rig.outputs[-1][2] is State.FAULT, limit=1000)
    assert "sensor out of range: orthosis_angle" in rig.ctl.safety.reason


class ExplodingPolicy:
    def __init__(self, inner, after: int) -> None:
        self.inner, self.after, self.calls = inner, after, 0

    def run(self, obs):
        self.calls += 1
        if self.calls > self.after:
            raise MemoryError("simulated allocator failure")
        return self.inner.run(obs)


def test_nothing_raises_past_the_loop(policy_path, tmp_path, rigs):
    from device.loop import load_policy_for

    rig = make_rig(rigs, policy_path, tmp_path)
    rig.ctl.policy = ExplodingPolicy(load_policy_for(rig.cfg), after=60)  # 200 Hz: 80 calls in 200 periods
    rig.step(200)
    assert rig.ctl.safety.state is State.FAULT and "MemoryError" in rig.ctl.safety.reason
    rig.buses[0].shutdown()  # the controller's own bus dies under it
    rig.step(10)
    assert rig.ctl.bus_errors > 0 and rig.outputs[-1][:2] == (0.0, 0)


def test_bus_errors_fault(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, safety={"bus_error_budget": 0})
    rig.step(200)
    rig.buses[0].shutdown()
    rig.step()
    assert rig.ctl.safety.state is State.FAULT and "bus errors" in rig.ctl.safety.reason


def test_paced_run_stops_with_fade_out_and_vents(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, log=True,
                   safety={"overrun_burst": 1000, "stale_timeout_s": 0.5, "heartbeat_timeout_s": 0.5,
                           "mcu_active_grace_s": 0.5})
    rig.mcu.start()
    try:
        summary = rig.ctl.run(cycles=150, realtime=False)
    finally:
        rig.mcu.stop()
    summary = rig.ctl.finish()
    assert summary.timing is not None and summary.timing.cycles >= 150
    assert summary.frames_received == summary.frames_logged > 0
    log = read_mcap(rig.log_path)
    assert len(log["/timing"]) == summary.timing.cycles
    assert {"cycle", "period_error_us", "compute_us", "overrun"} <= set(log["/timing"][0])
    rig.mcu.poll(0.0)
    last = [s for n, s in rig.mcu.received if n == "ACT_COMMAND"][-1]
    assert last["Command"] == 0.0 and last["Valve"] == 0
    ctl = [s for n, s in rig.mcu.received if n == "PC_CONTROL"][-1]
    assert ctl["Enable"] == 0


class RecordingPolicy:
    """Wraps a policy; records the period index of every evaluation and what it returned."""

    def __init__(self, inner, rig: Rig) -> None:
        self.inner, self.rig, self.calls = inner, rig, []

    def run(self, obs):
        a = self.inner.run(obs)
        self.calls.append((self.rig.k, float(a[0])))
        return a


@pytest.mark.parametrize("rate_hz, intervals_ms", [(500, {4, 6}), (1000, {5})])
def test_policy_runs_at_its_trained_period_and_its_action_is_held(policy_path, tmp_path, rigs, rate_hz,
                                                                  intervals_ms):
    """A policy trained at 5 ms in a 2 ms / 1 ms loop: evaluated on its own 200 Hz grid (4 / 6 ms
    alternately at 500 Hz, every 5th period at 1 kHz), the action held in between; sensors, the
    observation (velocity filter), safety and the command frame still run every loop period."""
    from device.loop import load_policy_for

    rig = make_rig(rigs, policy_path, tmp_path, log=True, rate_hz=rate_hz, sensors={"mcu_rate_hz": rate_hz})
    rec = rig.ctl.policy = RecordingPolicy(load_policy_for(rig.cfg), rig)
    raws, evaluated = [], []
    for _ in range(int(2.2 * rate_hz)):  # two strides
        rig.step()
        raws.append(rig.ctl.raw_action)
        evaluated.append(rig.ctl.policy_evaluated)
    ks = [k for k, _ in rec.calls]
    gaps_ms = {round((b - a) * 1000 / rate_hz) for a, b in zip(ks, ks[1:])}
    assert gaps_ms == intervals_ms
    span_s = (ks[-1] - ks[0]) / rate_hz
    assert (len(ks) - 1) / span_s == pytest.approx(200.0, rel=0.01)  # the trained rate, no drift
    assert rig.ctl.policy_evaluations == len(ks) == sum(evaluated)
    # zero-order hold: between evaluations the raw action is the last evaluated one
    last = None
    calls = dict(rec.calls)
    for k, (raw, ev) in enumerate(zip(raws, evaluated)):
        if ev:
            last = calls[k]
        assert raw == (0.0 if last is None else last)
    assert max(raws) > 0.5  # it did assist
    # everything else at the loop rate
    n = len(raws)
    assert rig.ctl.samples == n
    summary = rig.ctl.finish()
    log = read_mcap(rig.log_path)
    assert len(log["/observation"]) == n and len(log["/action"]) == n
    assert sum(m["policy_evaluated"] for m in log["/action"]) == len(ks)
    vel = [m["values"][3] for m in log["/observation"]]
    assert sum(a != b for a, b in zip(vel, vel[1:])) > 0.95 * n  # the velocity filter ticks per sample
    assert len([c for c in rig.mcu.commands]) >= n - 1  # one ACT_COMMAND per loop period
    assert summary.faults == 0


def test_policy_schedule_follows_the_deadline_grid_not_the_wake_jitter(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, rate_hz=1000, sensors={"mcu_rate_hz": 1000},
                   safety={"stale_timeout_s": 0.05})
    rec = rig.ctl.policy = RecordingPolicy(rig.ctl.policy, rig)
    rng = __import__("random").Random(3)
    rig.step(1000, jitter=lambda k: rng.uniform(0.0, 0.0009))  # wake up to 0.9 ms late
    ks = [k for k, _ in rec.calls]
    assert {b - a for a, b in zip(ks, ks[1:])} == {5}


def test_policy_schedule_reanchors_after_missed_deadlines(policy_path, tmp_path, rigs):
    rig = make_rig(rigs, policy_path, tmp_path, rate_hz=1000, sensors={"mcu_rate_hz": 1000})
    rec = rig.ctl.policy = RecordingPolicy(rig.ctl.policy, rig)
    rig.step(100)
    ctl = rig.ctl
    t_late = T0 + 150_000_000  # the loop stalled for 50 ms: one evaluation now, no catch-up burst
    before = len(rec.calls)
    ctl.step(t_late)
    ctl.step(t_late + 1_000_000)
    assert len(rec.calls) == before + 1
    for i in range(2, 12):
        ctl.step(t_late + i * 1_000_000)
    assert len(rec.calls) == before + 3  # at +5 ms and +10 ms


def test_policy_period_equal_to_loop_period_evaluates_every_period(tmp_path, rigs):
    fast = make_policy_onnx(tmp_path / "fast.onnx", control_period_s=0.002)
    rig = make_rig(rigs, fast, tmp_path, policy={"control_period_s": 0.002})
    rec = rig.ctl.policy = RecordingPolicy(rig.ctl.policy, rig)
    rig.step(100)
    ks = [k for k, _ in rec.calls]
    assert ks == list(range(ks[0], 100))


def best_lead_s(ref: np.ndarray, out: np.ndarray, skip_s: float, max_s: float = 0.15) -> float:
    """The lead (s) that best aligns `out` with `ref` later: argmin_lag mean |out[k] - ref[k + lag]|."""
    k0, m = int(skip_s / DT), int(max_s / DT)
    n = len(ref) - m
    errs = [np.mean(np.abs(out[k0:n] - ref[k0 + lag:n + lag])) for lag in range(m + 1)]
    return int(np.argmin(errs)) * DT


@pytest.mark.parametrize("method, tol_s", [("phase", 0.002), ("poly", 0.012)])
def test_predictive_delay_mode_in_the_loop_advances_the_command_by_tau(policy_path, tmp_path, rigs, method,
                                                                       tol_s):
    """The same scripted gait through two controllers, one without compensation and one in the
    predictive mode (tau = 80 ms from config): the policy input is the measured observation tau later,
    and the policy's (decimated, held) action leads the uncompensated one by tau."""
    tau = 0.08
    plain = make_rig(rigs, policy_path, tmp_path, delay={"mode": "none"})
    pred = make_rig(rigs, policy_path, tmp_path, log=True,
                    delay={"mode": "predictive", "predictive": {"method": method, "tau_s": tau}})
    raw_plain, raw_pred = [], []
    for _ in range(int(5.5 / DT)):  # five strides
        plain.step()
        pred.step()
        raw_plain.append(plain.ctl.raw_action)
        raw_pred.append(pred.ctl.raw_action)
    assert pred.ctl.delay.tau_s == tau
    if method == "phase":
        assert pred.ctl.delay.used_template
    pred.ctl.finish()
    obs = read_mcap(pred.log_path)["/observation"]
    for i in (2, 4):  # orthosis angle, right vertical GRF
        measured = np.array([m["values"][i] for m in obs])
        fed = np.array([m["policy_input"][i] for m in obs])
        assert best_lead_s(measured, fed, skip_s=2.5) == pytest.approx(tau, abs=tol_s)
    lead = best_lead_s(np.array(raw_plain), np.array(raw_pred), skip_s=2.5)
    assert lead == pytest.approx(tau, abs=tol_s + 0.006)  # + the 4 / 6 ms policy grid
    assert max(raw_pred[1250:]) > 0.5
    assert plain.ctl.safety.fault_count == pred.ctl.safety.fault_count == 0


def test_overrun_burst_in_the_paced_loop_is_a_fault(policy_path, tmp_path, rigs):
    """Periods that run past their deadline (here: 2.5 ms of co-simulated work in a 2 ms period) are
    counted as overruns by `run()`; a burst of them latches FAULT and the command frames vent."""
    import time

    rig = make_rig(rigs, policy_path, tmp_path, safety={"overrun_burst": 5, "overrun_window_s": 0.1})
    t0 = time.monotonic_ns()
    slow = {"on": False}

    def before_step(wake_ns: int) -> None:
        rig.mcu.step((wake_ns - t0) * 1e-9)
        if rig.ctl.safety.state is State.RUNNING:
            slow["on"] = True
        if slow["on"]:
            time.sleep(0.0025)

    summary = rig.ctl.run(duration_s=2.0, realtime=False, before_step=before_step)
    assert summary.timing is not None and summary.timing.overruns >= 5
    assert summary.final_state == "FAULT" and "overrun burst" in summary.final_reason
    assert [t.to_state for t in rig.ctl.safety.transitions][-1] is State.FAULT
    rig.mcu.poll(0.0)
    acts = [s for n, s in rig.mcu.received if n == "ACT_COMMAND"]
    assert acts[-1]["Command"] == 0.0 and acts[-1]["Valve"] == 0


def test_skipped_deadlines_count_as_overruns_and_a_burst_faults(policy_path, tmp_path, rigs):
    """A thread that does not get the CPU for whole periods (here: a 5 ms stall after each step in a
    2 ms period, so deadlines are skipped although each step itself is quick) overruns: the command
    went stale. The burst rule of the config (5 within 0.1 s) latches FAULT."""
    import time

    rig = make_rig(rigs, policy_path, tmp_path, safety={"overrun_burst": 5, "overrun_window_s": 0.1,
                                                          "stale_timeout_s": 1.0, "heartbeat_timeout_s": 1.0})
    t0 = time.monotonic_ns()

    def mcu(deadline_ns: int) -> None:
        rig.mcu.step((deadline_ns - t0) * 1e-9)

    def stall(deadline_ns: int) -> None:
        if rig.ctl.safety.state is State.RUNNING:
            time.sleep(0.005)

    summary = rig.ctl.run(duration_s=2.0, realtime=False, before_deadline=mcu, after_step=stall)
    assert summary.timing is not None and summary.timing.missed_deadlines >= 5
    assert summary.timing.overruns >= 5
    assert summary.final_state == "FAULT" and "overrun burst" in summary.final_reason


def test_gc_manual_keeps_automatic_gc_off_inside_run_only(policy_path, tmp_path, rigs):
    """`realtime.gc_manual`: no automatic collection can stall a step inside `run()` (the young
    generations are collected in the slack); GC is back on when `run()` returns."""
    import gc
    import time

    rig = make_rig(rigs, policy_path, tmp_path)
    t0 = time.monotonic_ns()
    seen = []

    def after_step(deadline_ns: int) -> None:
        seen.append(gc.isenabled())
        rig.mcu.step((deadline_ns + rig.ctl.period_ns - t0) * 1e-9)

    counts = []
    cb = lambda phase, info: counts.append(info["generation"]) if phase == "start" else None  # noqa: E731
    gc.callbacks.append(cb)
    try:
        rig.ctl.run(duration_s=0.3, realtime=False, after_step=after_step)
    finally:
        gc.callbacks.remove(cb)
    assert gc.isenabled()
    assert seen and not any(seen)
    assert counts and max(counts) <= 1  # young generations only, collected by the loop
