"""Device behaviours the reliability campaign needed (issue 9): a policy file replaced mid-run and a
log that can no longer be written both lead to the safe state within one period, latched; the
controller runs a real ONNX Runtime policy against the scripted MCU on a python-can virtual bus."""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import can
import pytest
from test_device_support import make_policy_onnx

from device.config import config_from_dict
from device.logging import open_run_logger, read_log
from device.loop import build_controller
from device.policy import PolicyRunner
from device.safety import State
from device.scripted_mcu import GaitScript, ScriptedMcu

T0 = 10_000_000_000


class Rig:
    def __init__(self, policy: Path, tmp: Path, logger=None):
        channel = f"rel-{uuid.uuid4().hex}"
        self.cfg = config_from_dict({"policy": {"path": str(policy)}, "bus": {"channel": channel}}, tmp)
        self.buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
        self.mcu = ScriptedMcu(self.buses[1], GaitScript())
        self.ctl = build_controller(self.cfg, bus=self.buses[0], logger=logger)
        self.dt = 1.0 / self.cfg.rate_hz
        self.k = 0

    def step(self, n: int = 1):
        out = None
        for _ in range(n):
            t = self.k * self.dt
            self.mcu.step(t)
            out = self.ctl.step(T0 + int(round(t * 1e9)))
            self.k += 1
        return out

    def run_until_running(self, limit: int = 1000) -> None:
        for _ in range(limit):
            if self.step().state is State.RUNNING:
                return
        raise AssertionError(f"never RUNNING: {self.ctl.safety.state.name} ({self.ctl.safety.reason})")

    def close(self):
        for b in self.buses:
            b.shutdown()


@pytest.fixture
def policy_copy(tmp_path) -> Path:
    src = make_policy_onnx(tmp_path / "orig.onnx")
    dst = tmp_path / "policy.onnx"
    shutil.copy(src, dst)
    return dst


def test_artifact_changed_only_when_the_bytes_differ(policy_copy, tmp_path):
    runner = PolicyRunner.load(policy_copy)
    assert runner.artifact_changed() is None
    os.utime(policy_copy, ns=(1, 1))                      # touched: same bytes -> accepted again
    assert runner.artifact_changed() is None
    other = make_policy_onnx(tmp_path / "other.onnx", angle_threshold=0.3)
    os.replace(other, policy_copy)                        # atomic replacement by another file
    why = runner.artifact_changed()
    assert why is not None and "replaced while running" in why
    assert runner.artifact_changed() == why               # cached: no re-hash per period
    policy_copy.unlink()
    assert "disappeared" in runner.artifact_changed()


def test_policy_replaced_mid_run_is_a_latched_fault_in_the_same_period(policy_copy, tmp_path):
    log = tmp_path / "run.mcap"
    logger = open_run_logger(log)
    rig = Rig(policy_copy, tmp_path, logger)
    try:
        rig.run_until_running()
        rig.step(50)
        saved = policy_copy.read_bytes()
        policy_copy.write_bytes(make_policy_onnx(tmp_path / "evil.onnx", angle_threshold=0.0).read_bytes())
        out = rig.step()                                  # the very next period is safe
        assert out.state is State.FAULT and out.command == 0.0 and out.valve == 0
        assert "policy artifact changed" in rig.ctl.safety.reason
        rig.step(100)
        assert rig.ctl.safety.state is State.FAULT        # latched
        rig.ctl.request_reset()
        rig.step(20)
        assert rig.ctl.safety.state is State.FAULT        # the cause persists: the reset faults again
        policy_copy.write_bytes(saved)                    # the verified artifact is back
        rig.ctl.request_reset()
        rig.run_until_running()                           # recovers only after the explicit reset
    finally:
        rig.close()
        rig.ctl.finish()
    reasons = [m["reason"] for t, _, m in read_log(log) if t == "/safety/state" and m["state"] == "FAULT"]
    assert reasons and reasons[0].startswith("policy artifact changed")


def test_log_write_failure_is_the_safe_state(policy_copy, tmp_path, capsys):
    logger = open_run_logger(tmp_path / "run.mcap")
    rig = Rig(policy_copy, tmp_path, logger)
    try:
        rig.run_until_running()
        disk = logger.inject_disk_full(reserve_usable=False)   # every write of the log file fails
        try:
            for _ in range(200):                          # the writer process hits ENOSPC on its next chunk
                rig.step()
                logger.flush(timeout=0.2)
                if logger.failure is not None:
                    break
            assert logger.failure is not None and "No space left" in logger.failure
            assert rig.ctl.safety.state is not State.FAULT or "log write failed" in rig.ctl.safety.reason
            out = rig.step()
        finally:
            disk.remove()
        assert out.state is State.FAULT and out.command == 0.0 and out.valve == 0
        assert rig.ctl.safety.reason.startswith("log write failed")
        rig.ctl.request_reset()
        rig.step(50)
        assert rig.ctl.safety.state is State.FAULT        # no running without a log
    finally:
        rig.close()
    assert "log write failed" in capsys.readouterr().err


def test_log_disk_reserve_lifecycle(tmp_path):
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".old.mcap.reserve-{dead.pid}"
    stale.write_bytes(b"\0" * 10)
    lg = open_run_logger(tmp_path / "run.mcap")
    mine = tmp_path / f".run.mcap.reserve-{lg.writer_pid}"         # named after the writer process
    assert lg.reserve_path == mine
    assert mine.stat().st_size == 1 << 20 and not stale.exists()   # a killed run's reserve is reclaimed
    lg.close()
    assert not mine.exists()


def test_full_disk_uses_the_reserve_for_the_reason_and_the_footer(tmp_path):
    path = tmp_path / "run.mcap"
    lg = open_run_logger(path)
    for i in range(2000):
        lg.log("/can/rx", i + 1, {"id": 257, "data": "00" * 8, "ok": True, "error": None})
    lg.flush()
    with lg.inject_disk_full() as disk:   # FullDisk's law, in the writer process
        for i in range(2000):
            lg.log("/can/rx", 10_000 + i, {"id": 257, "data": "00" * 8, "ok": True, "error": None})
        lg.flush()
        assert lg.failure is not None and lg.failure.startswith("disk full")
        assert not lg.log("/can/rx", 20_000, {"id": 257, "data": "00", "ok": True, "error": None})  # refused
        assert lg.log("/safety/state", 20_001, {"state": "FAULT", "from": "RUNNING", "reason": "log write failed"})
        stats = lg.close()
        assert disk.refused >= 1 and disk.written > 0
    assert stats.writer_failed is None and stats.dropped["/can/rx"] >= 1
    r = read_log(path)
    msgs = r.read_all()
    assert r.complete, r.report()                            # footer written from the reserve
    assert msgs[-1][0] == "/safety/state" and msgs[-1][2]["reason"] == "log write failed"
    in_file = sum(t == "/can/rx" for t, _, _ in msgs)
    assert in_file == stats.written["/can/rx"] >= 2000
    # every /can/rx message is accounted for: written, or dropped (refused by log() once the disk was
    # known full, or not written by the writer, which keeps the reserve for the reason and the footer)
    assert in_file + stats.dropped["/can/rx"] == 4001 and stats.accepted["/can/rx"] >= in_file


def test_stuck_encoder_rule():
    from device.plausibility import StuckEncoderDetector

    bw = 700.0
    d = StuckEncoderDetector(bw, window_s=0.1, load_change_bw=0.1)
    ms = 1_000_000
    # walking: the angle moves every sample, the load swings: never stuck
    assert all(d.update(k * ms, 0.001 * (k % 50), 350.0 * (k % 2)) is None for k in range(500))
    # standing still: angle frozen, load steady: nothing concluded
    assert all(d.update((600 + k) * ms, 0.2, 700.0 + (k % 3)) is None for k in range(300))
    # frozen while the foot unloads by 0.3 BW: stuck once 100 ms have passed
    out = [d.update((1000 + k) * ms, 0.2, 700.0 - 2.0 * k) for k in range(150)]
    first = next(i for i, r in enumerate(out) if r is not None)
    assert 0 < first <= 101 and "sensor stuck" in out[first]
    assert d.update(1200 * ms, 0.2001, 300.0) is None           # moving again: cleared


def test_sample_ids_restarting_after_an_mcu_reboot_are_accepted_after_a_reset():
    from device.observation import SampleAssembler

    a = SampleAssembler(("ENCODER", "FSR_RIGHT"))
    for name in ("ENCODER", "FSR_RIGHT"):
        s = a.add(name, 1320, {"x": 1.0}, 1)
    assert s is not None and a.last_id == 1320
    assert a.add("ENCODER", 0, {"x": 1.0}, 2) is None and a.stale_frames == 1   # reads as old
    a.reset()                                                                   # the explicit fault reset
    a.add("ENCODER", 0, {"x": 1.0}, 3)
    assert a.add("FSR_RIGHT", 0, {"x": 1.0}, 3).sample_id == 0


def test_matrix_mcu_reset_recovers_right_after_the_reset_late_in_a_run(tmp_path):
    """A reboot 1.3 s into the run (sample ids far from 0): back to RUNNING within 20 ms of the reset."""
    from hil_sim.fault_matrix import MatrixOptions, run_lockstep_case

    res = run_lockstep_case("mcu_reset", tmp_path, MatrixOptions(t_inject_s=1.3, hold_s=0.1, tail_s=0.3))
    assert res.latched and res.recovered_t is not None and res.recovered_t - res.reset_t < 0.02


def test_actuator_vent_rule():
    from device.plausibility import ActuatorVentDetector

    d = ActuatorVentDetector(max_vented_force_n=100.0, window_s=0.3, off_command=0.05)
    ms = 1_000_000
    assert all(d.update(k * ms, 0.8, 1, 450.0) is None for k in range(500))           # driving: force is fine
    # the command drops: the force decays within the window (a working valve)
    assert all(d.update((500 + k) * ms, 0.0, 1, 450.0 * 0.98 ** k) is None for k in range(600))
    # drive again, then off with the force held (stuck open): stuck once 300 ms have passed
    d.update(1200 * ms, 0.8, 1, 450.0)
    out = [d.update((1201 + k) * ms, 0.01, 1, 440.0) for k in range(400)]
    first = next(i for i, r in enumerate(out) if r is not None)
    assert 299 <= first <= 301 and "not venting" in out[first]
    assert d.update(1700 * ms, 0.5, 1, 440.0) is None                                  # commanded again: cleared


def test_policy_replaced_during_a_paced_run_faults_in_the_next_period(policy_copy, tmp_path):
    """The paced `run()` checks the file just before each deadline (`precheck_artifact`, outside the
    period's compute): a replacement is the safe state in the period right after it."""
    import time

    rig = Rig(policy_copy, tmp_path)
    # wall-clock run on a shared machine: only the artifact may fault it (no timing or staleness faults)
    cfg = config_from_dict({"policy": {"path": str(policy_copy)}, "bus": {"channel": rig.cfg.bus.channel},
                            "safety": {"overrun_burst": 10**6, "stale_timeout_s": 1.0,
                                       "heartbeat_timeout_s": 1.0}}, tmp_path)
    rig.ctl = build_controller(cfg, bus=rig.buses[0])
    t0 = time.monotonic_ns()
    seen = {"replaced_at": None, "fault_at": None}
    evil = make_policy_onnx(tmp_path / "evil.onnx", angle_threshold=0.0).read_bytes()

    def after_step(deadline_ns: int) -> None:
        if rig.ctl.safety.state is State.FAULT and seen["fault_at"] is None:
            seen["fault_at"] = rig.ctl.cycle  # steps run so far
        if rig.ctl.safety.state is State.RUNNING and seen["replaced_at"] is None and rig.ctl.cycle > 200:
            policy_copy.write_bytes(evil)
            seen["replaced_at"] = rig.ctl.cycle
        rig.mcu.step((deadline_ns + rig.ctl.period_ns - t0) * 1e-9)

    try:
        rig.mcu.step(0.0)
        summary = rig.ctl.run(duration_s=1.5, realtime=False, after_step=after_step)
    finally:
        rig.close()
    assert seen["replaced_at"] is not None
    fault = next(t for t in rig.ctl.safety.transitions if t.to_state is State.FAULT)
    assert fault.reason.startswith("policy artifact changed")
    assert summary.final_state == "FAULT"
    assert seen["fault_at"] == seen["replaced_at"] + 1  # the very next step is safe
