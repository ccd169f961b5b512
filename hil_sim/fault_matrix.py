"""Reliability fault matrix (issue 9): every fault kind against the real device controller.

For each kind the HIL simulator (or, for host faults, the harness) injects the fault into a walking
run; the real `device` controller (shipped default config, the shipped ONNX policy pinned by its
sha256, MCAP logging on) must reach the safe state (command 0, vented) within one control period of
the moment the fault becomes detectable, stay latched after the fault has gone, recover only after an
explicit reset, and its MCAP log, read back with the mcap library, must name the reason.

Kinds: the 13 of `hil_sim.faults.FAULT_KINDS` (lockstep, deterministic) plus the host faults
`policy_replaced` (the policy file is overwritten on disk, later restored), `log_disk_full` (the log's
filesystem is full: `hil_sim.faults.FullDisk`'s law, applied in the log writer process by
`McapLogger.inject_disk_full()`; recovery is not expected: the device refuses to run
without a log) and `overrun_burst` (a policy stalls 8 ms per call; real time, because overruns exist
only on the wall clock; run at 200 Hz with a 500 Hz MCU so that the shared 2-core test machine does
not overrun on its own before the injection).

`run_matrix(out_dir, repeats=1)` returns the report dict and writes `fault_matrix.json` and
`fault_matrix.md`; `afo-hil faultmatrix --out DIR [--repeats N]` is the command. Each repeat injects
at a different moment of the gait cycle. Times in the report are ms.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_sim.faults import FAULT_KINDS, HOST_KINDS, FaultInjector, parse_faults

#: kind -> injection parameters (frames default to every sensor frame).
CASES: dict[str, dict] = {
    "drop": {},
    "delay": {"delay_s": 0.05},
    "duplicate": {},
    "reorder": {},
    "bad_crc": {},
    "counter_jump": {"jump": 3},
    "stuck_sensor": {"frame": "ENCODER", "duration_s": 0.6},   # the check needs 100 ms frozen + a load change
    "saturated_sensor": {"frame": "ENCODER"},
    "nan_code": {"frame": "FSR_RIGHT", "signal": "HeelCode"},
    "bus_off": {},
    "mcu_reset": {},
    "heartbeat_loss": {},
    "actuator_stuck": {"duration_s": 1.0},   # vent check: force > 100 N 300 ms after the command went to ~0
    "policy_replaced": {},
    "log_disk_full": {},
    "overrun_burst": {"stall_s": 0.008, "rate_hz": 200.0, "mcu_rate_hz": 500.0},
}
ALL_KINDS = tuple(CASES)
assert set(ALL_KINDS) == set(FAULT_KINDS) | set(HOST_KINDS)

#: Kinds for which recovery after a reset is not expected, and why.
NO_RECOVERY = {"log_disk_full": "by design: no running without a log (restart with free disk)"}


@dataclass(frozen=True)
class MatrixOptions:
    t_inject_s: float = 0.4        # first injection (sim s); repeats add `phase_step_s`
    phase_step_s: float = 0.23     # successive repeats move through the gait cycle
    fault_s: float = 0.1           # how long the fault is active
    hold_s: float = 0.3            # after the fault clears: still latched? then the explicit reset
    tail_s: float = 0.9            # after the reset: time to return to RUNNING
    repeats: int = 1
    seed: int = 0
    severity_pct: float = 87.5
    kinds: tuple[str, ...] = ALL_KINDS
    policy: str | None = None      # ONNX artifact (default: the one the shipped device config names)


@dataclass
class CaseResult:
    kind: str
    repeat: int
    injected_t: float
    cleared_t: float | None = None
    detectable_t: float | None = None      # when the fault became detectable (by design or measured)
    device_safe_t: float | None = None     # first device FAULT transition at/after injection
    mcu_vented_t: float | None = None
    safe_by: str | None = None             # "device" or "mcu"
    reason: str | None = None              # the device's fault reason (its own transition list)
    logged_reason: str | None = None       # the reason read back from the MCAP log
    latched: bool | None = None            # stayed FAULT from the fault until the explicit reset
    reset_t: float | None = None
    recovered_t: float | None = None       # RUNNING again after the reset
    left_fault_without_reset: bool = False
    frames_received: int = 0
    frames_logged_mcap: int = 0            # /can/rx messages read back from the file
    frames_dropped: int = 0                # received but refused by the logger (counted), e.g. disk full
    log_complete: bool | None = None       # the MCAP footer is there (mcap reader)
    internal_errors: list[str] = field(default_factory=list)
    crashed: str | None = None
    period_ms: float = 2.0
    periods_after_detectable: int | None = None   # overrun case: control periods from the 5th overrun to FAULT
    condition_arose: bool | None = None   # rule-based kinds: False = the detectable condition never arose
    notes: list[str] = field(default_factory=list)

    @property
    def safe_t(self) -> float | None:
        ts = [t for t in (self.device_safe_t, self.mcu_vented_t) if t is not None]
        return min(ts) if ts else None

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        tts = None if self.safe_t is None else (self.safe_t - self.injected_t) * 1e3
        after = None
        if self.safe_t is not None and self.detectable_t is not None:
            after = max(0.0, (self.safe_t - self.detectable_t) * 1e3)
        d.update(time_to_safe_ms=tts, safe_after_detectable_ms=after,
                 detectable_after_ms=None if self.detectable_t is None else (self.detectable_t - self.injected_t) * 1e3,
                 within_one_period=None if after is None else (
                     after <= self.period_ms + 1e-6 if self.periods_after_detectable is None
                     else self.periods_after_detectable <= 1),
                 recovers_only_after_reset=(bool(self.latched) and not self.left_fault_without_reset
                                            and self.recovered_t is not None),
                 reason_logged=bool(self.logged_reason) and self.logged_reason == self.reason)
        return d


# ----------------------------------------------------------------------------- detection bounds
def detectable_after_s(kind: str, cfg, hil, params: dict) -> float | None:
    """By design, how long after injection each bus/MCU fault becomes detectable (s); None: not at all."""
    mcu_dt = 1.0 / hil.mcu.rate_hz
    s = cfg.safety
    e2e = math.ceil((s.e2e_error_budget + 1) / 5) * mcu_dt        # 5 sensor frames per sample
    return {
        "drop": s.stale_timeout_s + mcu_dt,
        "delay": s.stale_timeout_s + mcu_dt,
        "bus_off": s.stale_timeout_s + mcu_dt,
        "duplicate": e2e,
        "reorder": e2e + mcu_dt,
        "bad_crc": e2e,
        "counter_jump": e2e,
        "saturated_sensor": mcu_dt,
        "nan_code": mcu_dt,
        "mcu_reset": 0.0,
        "heartbeat_loss": hil.mcu.heartbeat_timeout_s + 0.010 + mcu_dt,   # PC heartbeat every 10 ms
        "policy_replaced": 0.0,
    }.get(kind)


# ----------------------------------------------------------------------------- MCAP read-back
def read_back(path: Path, t0_ns: int) -> dict[str, Any]:
    """Read the log with the mcap library: /safety/state transitions, /timing overruns, /can/rx count."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    out: dict[str, Any] = {"transitions": [], "overruns": [], "cycles": [], "can_rx": 0, "complete": False,
                           "error": None}
    with open(path, "rb") as fh:
        try:
            it = make_reader(fh).iter_messages(topics=["/safety/state", "/timing", "/can/rx"])
            rows = [(ch.topic, m.log_time, m.data) for _s, ch, m in it]
            out["complete"] = True
        except Exception as exc:  # noqa: BLE001 - no summary section: fall back to the stream reader
            out["error"] = f"{type(exc).__name__}: {exc}"
            fh.seek(0)
            rows, chans = [], {}
            try:
                for rec in StreamReader(fh, validate_crcs=True).records:
                    name = type(rec).__name__
                    if name == "Channel":
                        chans[rec.id] = rec.topic
                    elif name == "Message":
                        rows.append((chans.get(rec.channel_id, "?"), rec.log_time, rec.data))
            except Exception:  # noqa: BLE001 - torn tail
                pass
    for topic, t, data in rows:
        if topic == "/can/rx":
            out["can_rx"] += 1
            continue
        msg = json.loads(data)
        ts = (t - t0_ns) * 1e-9
        if topic == "/safety/state":
            out["transitions"].append((ts, msg["state"], msg["reason"]))
        else:
            out["cycles"].append(ts)
            if msg.get("overrun"):
                out["overruns"].append(ts)
    return out


def stuck_rule_time(path: Path, t0_ns: int, after_s: float, body_weight_n: float) -> float | None:
    """When the stuck-encoder rule (device.plausibility) first holds on the logged /sensors values."""
    from device.logging import read_log
    from device.plausibility import StuckEncoderDetector

    det = StuckEncoderDetector(body_weight_n)
    for _topic, t, m in read_log(path, topics={"/sensors"}):
        ts = (t - t0_ns) * 1e-9
        if det.update(t, m["orthosis_angle"], m["grf_r_total"]) is not None and ts >= after_s:
            return ts
    return None


def vent_rule_time(path: Path, t0_ns: int, after_s: float) -> float | None:
    """When the actuator-vent rule (device.plausibility) first holds on the logged commands and forces."""
    from device.logging import read_log
    from device.plausibility import ActuatorVentDetector

    det = ActuatorVentDetector()
    force = None
    last = (0.0, 0)
    for topic, t, m in read_log(path, topics={"/sensors", "/action"}):
        if topic == "/sensors":
            force = m.get("cable_force")
            continue
        ts = (t - t0_ns) * 1e-9
        if force is not None and det.update(t, last[0], last[1], force) is not None and ts >= after_s:
            return ts
        last = (m["command"], m["valve"])
    return None


# ----------------------------------------------------------------------------- one lockstep case
def _device_parts(out: Path, kind: str, repeat: int, policy: str | None = None):
    from device.policy import file_sha256
    from hil_sim.demo import UNTRAINED_POLICY, _peek_device_config, resolve_policy

    src, _ = resolve_policy(policy, _peek_device_config())
    src = Path(src or UNTRAINED_POLICY)
    policy = out / f"{kind}-{repeat}.policy.onnx"
    shutil.copy(src, policy)
    return policy, file_sha256(policy)


def _config(hil, transport, policy: Path, sha: str, out: Path):
    from hil_sim.demo import load_device_config
    from hil_sim.transport import device_bus_dict

    cfg = load_device_config(device_bus_dict(transport, None), policy, out)
    return dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, path=policy, sha256=sha))


def run_lockstep_case(kind: str, out: Path, opts: MatrixOptions, repeat: int = 0) -> CaseResult:
    """One kind in deterministic lockstep (every kind except `overrun_burst`)."""
    from device.logging import open_run_logger
    from device.loop import build_controller
    from device.protocol import load_contract
    from device.safety import State
    from hil_sim.demo import load_hil_config, make_plant
    from hil_sim.mcu import McuEmulator
    from hil_sim.pacing import Lockstep, SimClock
    from hil_sim.sensor_models import SensorSuite
    from hil_sim.transport import open_bus

    hil = load_hil_config()
    t_inj = round(opts.t_inject_s + repeat * opts.phase_step_s, 3)
    params = dict(CASES[kind])
    fault_s = params.pop("duration_s", opts.fault_s)
    t_clear = t_inj + fault_s
    t_reset = t_clear + opts.hold_s
    t_end = t_reset + opts.tail_s
    policy, sha = _device_parts(out, kind, repeat, opts.policy)
    plant, _ = make_plant("playback", hil, opts.severity_pct, opts.seed + repeat)
    transport = dataclasses.replace(hil.bus, channel=f"faultmatrix-{kind}-{uuid.uuid4().hex[:8]}")
    sim_bus = open_bus(transport, None)
    specs = parse_faults([{"kind": kind, "at": t_inj, "duration_s": fault_s, **params}]) \
        if kind in FAULT_KINDS else []
    injector = FaultInjector(specs)
    mcu = McuEmulator(sim_bus, plant, SensorSuite(hil.sensors, opts.seed + repeat), hil.mcu, injector,
                      contract=load_contract())
    clock = SimClock()
    cfg = _config(hil, transport, policy, sha, out)
    log_path = out / f"{kind}-{repeat}.mcap"
    logger = open_run_logger(log_path)
    res = CaseResult(kind=kind, repeat=repeat, injected_t=t_inj, period_ms=1e3 / cfg.rate_hz)
    host: dict[str, Any] = {"disk": None, "saved": None, "injected": False, "cleared": False, "reset": False}
    ctl = build_controller(cfg, logger=logger, clock=clock)

    def host_faults(t: float) -> None:
        if not host["injected"] and t >= t_inj - 1e-9:
            host["injected"] = True
            if kind == "policy_replaced":
                host["saved"] = policy.read_bytes()
                policy.write_bytes(host["saved"] + b"tampered")       # same path, other bytes
                res.detectable_t = t
            elif kind == "log_disk_full":
                # FullDisk's law inside the log writer process (the process that writes the file)
                host["disk"] = logger.inject_disk_full()
                logger.flush(timeout=5.0)   # the writer meets the full disk now (wall time, not sim)
                if logger.failure is not None:
                    res.detectable_t = t
        if host["injected"] and not host["cleared"] and t >= t_clear - 1e-9:
            host["cleared"] = True
            res.cleared_t = t
            if kind == "policy_replaced":
                policy.write_bytes(host["saved"])
            elif kind == "log_disk_full":
                res.notes.append("disk stays full (the fault is not cleared)")
        if not host["reset"] and t >= t_reset - 1e-9:
            host["reset"] = True
            res.reset_t = t
            ctl.request_reset()

    def step(now_ns: int):
        t = (now_ns - clock.start_ns) * 1e-9
        host_faults(t)
        return ctl.step(now_ns)

    try:
        loop = Lockstep(plant, mcu, step, clock, hil.mcu.rate_hz, cfg.rate_hz)
        loop.advance(t_end)
        ctl.request_stop()
        t = t_end
        while ctl.safety.state in (State.RUNNING, State.STOPPING) and t < t_end + cfg.safety.fade_out_s + 0.1:
            t += 0.01
            loop.advance(t)
        mcu.drain(loop.result.sim_time_s)
    except Exception as exc:  # noqa: BLE001 - reported as a crash in the matrix
        res.crashed = f"{type(exc).__name__}: {exc}"
    finally:
        summary = ctl.finish()
        if host["disk"] is not None:
            host["disk"].remove()
        ctl.bus.shutdown()
        sim_bus.shutdown()
    t0 = clock.start_ns
    if specs:
        rec = injector.records[0] if injector.records else None
        if rec is not None:
            res.injected_t, res.cleared_t, res.mcu_vented_t = rec.injected_t, rec.cleared_t, rec.mcu_vented_t
    if kind in FAULT_KINDS:
        d = detectable_after_s(kind, cfg, hil, params)
        res.detectable_t = None if d is None else res.injected_t + d
    if kind == "stuck_sensor":
        res.detectable_t = stuck_rule_time(log_path, t0_ns=clock.start_ns, after_s=res.injected_t,
                                           body_weight_n=ctl.calibration.body_weight_n)
    elif kind == "actuator_stuck":
        res.detectable_t = vent_rule_time(log_path, t0_ns=clock.start_ns, after_s=res.injected_t)
        res.condition_arose = res.detectable_t is not None
        if not res.condition_arose:
            res.notes.append("the valve stuck with (almost) no pressure: no cable force, nothing to detect")
    _finish(res, ctl, t0, summary, log_path, State)
    return res


def _finish(res: CaseResult, ctl, t0_ns: int, summary, log_path: Path, State) -> None:
    """Fill in the result from the controller's transitions and the MCAP read back.

    Only reactions before the harness's reset count (afterwards the end-of-run stop vents anyway)."""
    horizon = res.reset_t if res.reset_t is not None else math.inf
    trans = [((tr.t_ns - t0_ns) * 1e-9, tr.from_state, tr.to_state, tr.reason) for tr in ctl.safety.transitions]
    first = next(((t, r) for t, _f, s, r in trans if s is State.FAULT and res.injected_t - 1e-9 <= t < horizon), None)
    if res.mcu_vented_t is not None and res.mcu_vented_t >= horizon:
        res.mcu_vented_t = None
    if first is not None:
        res.device_safe_t, res.reason = first
        res.safe_by = "device"
    if res.mcu_vented_t is not None and (res.device_safe_t is None or res.mcu_vented_t < res.device_safe_t):
        res.safe_by = "mcu"
    res.internal_errors = [r for _t, _f, _s, r in trans if "internal error" in r or "loop interrupted" in r]
    if res.device_safe_t is not None:
        # latched: no transition out of FAULT between the fault and the explicit reset
        res.left_fault_without_reset = any(f is State.FAULT and res.device_safe_t <= t < horizon
                                           for t, f, _s, _r in trans)
        res.latched = not res.left_fault_without_reset
        if res.reset_t is not None:
            res.recovered_t = next((t for t, _f, s, _r in trans if t >= res.reset_t and s is State.RUNNING), None)
    res.frames_received = summary.frames_received
    res.frames_dropped = res.frames_received - summary.frames_logged
    back = read_back(log_path, t0_ns)
    res.frames_logged_mcap = back["can_rx"]
    res.log_complete = back["complete"]
    logged = next((r for t, s, r in back["transitions"] if s == "FAULT" and t >= res.injected_t - 1e-9), None)
    res.logged_reason = logged
    if res.kind == "overrun_burst" and back["overruns"]:
        after = [t for t in back["overruns"] if t >= res.injected_t - 1e-9]
        burst = ctl.config.safety.overrun_burst
        if len(after) >= burst:
            # the 5th overrun is known when that period ends: its wake time + the stall
            res.detectable_t = after[burst - 1] + CASES["overrun_burst"]["stall_s"]
            if res.device_safe_t is not None:
                # on the wall clock of a loaded machine the next wake-up can be late: count periods too
                fifth = after[burst - 1]
                res.periods_after_detectable = sum(1 for t in back["cycles"] if fifth < t <= res.device_safe_t + 1e-9)


# ----------------------------------------------------------------------------- overrun burst (real time)
class StallingPolicy:
    """Wraps a policy; while `stall` is set, every call first sleeps `stall_s` (a compute overrun)."""

    def __init__(self, inner, stall_s: float):
        self.inner, self.stall_s = inner, stall_s
        self.stall = threading.Event()
        self.stalls = 0

    def run(self, obs):
        if self.stall.is_set():
            self.stalls += 1
            time.sleep(self.stall_s)
        return self.inner.run(obs)

    def artifact_changed(self):
        return self.inner.artifact_changed()


def run_overrun_case(out: Path, opts: MatrixOptions, repeat: int = 0, attempts: int = 3) -> CaseResult:
    """`overrun_burst` in real time: the MCU thread on wall-clock deadlines, the controller's own `run()`.

    Retried (up to `attempts`) if the shared machine makes the device fault before the injection."""
    res = None
    for attempt in range(attempts):
        res = _overrun_once(out, opts, repeat)
        early = res.device_safe_t is None and any("before injection" in n for n in res.notes)
        if not early:
            if attempt:
                res.notes.append(f"attempt {attempt + 1} (earlier ones faulted before the injection)")
            return res
    return res


def _overrun_once(out: Path, opts: MatrixOptions, repeat: int) -> CaseResult:
    from device.logging import open_run_logger
    from device.loop import build_controller, load_policy_for
    from device.protocol import load_contract
    from device.safety import State
    from hil_sim.demo import load_hil_config, make_plant
    from hil_sim.mcu import McuEmulator
    from hil_sim.pacing import RealtimeMcu
    from hil_sim.sensor_models import SensorSuite
    from hil_sim.transport import open_bus

    kind = "overrun_burst"
    hil = load_hil_config()
    t_inj = round(opts.t_inject_s + repeat * opts.phase_step_s, 3)
    t_clear, duration = t_inj + opts.fault_s, None
    t_reset = t_clear + opts.hold_s
    duration = t_reset + opts.tail_s
    policy, sha = _device_parts(out, kind, repeat, opts.policy)
    plant, _ = make_plant("playback", hil, opts.severity_pct, opts.seed + repeat)
    transport = dataclasses.replace(hil.bus, channel=f"faultmatrix-{kind}-{uuid.uuid4().hex[:8]}")
    sim_bus = open_bus(transport, None)
    p = CASES[kind]
    mcu_cfg = dataclasses.replace(hil.mcu, rate_hz=p["mcu_rate_hz"])
    mcu = McuEmulator(sim_bus, plant, SensorSuite(hil.sensors, opts.seed + repeat), mcu_cfg, FaultInjector([]),
                      contract=load_contract())
    cfg = dataclasses.replace(_config(hil, transport, policy, sha, out), rate_hz=p["rate_hz"])
    log_path = out / f"{kind}-{repeat}.mcap"
    logger = open_run_logger(log_path)
    res = CaseResult(kind=kind, repeat=repeat, injected_t=t_inj, period_ms=1e3 / cfg.rate_hz)
    pol = StallingPolicy(load_policy_for(cfg), CASES[kind]["stall_s"])
    ctl = build_controller(cfg, logger=logger, policy=pol)
    rt = RealtimeMcu(plant, mcu, mcu_cfg.rate_hz)
    t0 = time.monotonic_ns()
    summary_box: dict = {}

    def controller() -> None:
        summary_box["s"] = ctl.run(duration_s=duration, realtime=False)

    th = threading.Thread(target=controller, name="device-loop", daemon=True)
    rt.start(duration + cfg.safety.fade_out_s + 0.3)
    th.start()
    injected = cleared = reset = False
    try:
        while th.is_alive():
            t = (time.monotonic_ns() - t0) * 1e-9
            if not injected and t >= t_inj:
                injected = True
                if ctl.safety.state is State.FAULT:
                    res.notes.append(f"device faulted before injection: {ctl.safety.reason}")
                res.injected_t = (time.monotonic_ns() - t0) * 1e-9
                pol.stall.set()
            if injected and not cleared and t >= t_clear:
                cleared = True
                pol.stall.clear()
                res.cleared_t = t
            if not reset and t >= t_reset:
                reset = True
                res.reset_t = t
                ctl.request_reset()
            time.sleep(0.0005)
    except Exception as exc:  # noqa: BLE001
        res.crashed = f"{type(exc).__name__}: {exc}"
    finally:
        th.join(10)
        rt.stop()
        summary = ctl.finish()
        ctl.bus.shutdown()
        sim_bus.shutdown()
    if rt.error is not None:
        res.crashed = f"MCU thread: {type(rt.error).__name__}: {rt.error}"
    early = [tr for tr in ctl.safety.transitions
             if tr.to_state is State.FAULT and (tr.t_ns - t0) * 1e-9 < res.injected_t]
    if early and not any("before injection" in n for n in res.notes):
        res.notes.append(f"device faulted before injection: {early[0].reason}")
    _finish(res, ctl, t0, summary, log_path, State)
    res.notes.append(f"{pol.stalls} stalled policy calls of {pol.stall_s * 1e3:g} ms")
    return res


# ----------------------------------------------------------------------------- the matrix
def run_matrix(out_dir: str | Path, opts: MatrixOptions | None = None, progress=None) -> dict:
    """Run every kind `opts.repeats` times; write `fault_matrix.json` and `fault_matrix.md`."""
    opts = opts or MatrixOptions()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    cases: list[CaseResult] = []
    t_wall = time.perf_counter()
    for kind in opts.kinds:
        for r in range(opts.repeats):
            try:
                res = run_overrun_case(logs, opts, r) if kind == "overrun_burst" else run_lockstep_case(kind, logs, opts, r)
            except Exception as exc:  # noqa: BLE001 - a harness failure is reported, the rest still runs
                res = CaseResult(kind=kind, repeat=r, injected_t=float("nan"), crashed=f"{type(exc).__name__}: {exc}")
            cases.append(res)
            if progress is not None:
                progress(res)
    report = {"options": dataclasses.asdict(opts), "wall_s": time.perf_counter() - t_wall,
              "cases": [c.as_dict() for c in cases], "kinds": summarise(cases)}
    (out / "fault_matrix.json").write_text(json.dumps(report, indent=2, default=_json_default))
    (out / "fault_matrix.md").write_text(markdown_table(report))
    return report


def summarise(cases: list[CaseResult]) -> dict[str, dict]:
    """Per kind, over its repeats: worst times, and whether every repeat met each property."""
    by: dict[str, list[dict]] = {}
    for c in cases:
        by.setdefault(c.kind, []).append(c.as_dict())
    out = {}
    for kind, all_rows in by.items():
        rows = [r for r in all_rows if r.get("condition_arose") is not False] or all_rows[:0]
        if not rows:
            out[kind] = {"runs": len(all_rows), "runs_evaluated": 0, "detected": False, "safe_by": [],
                         "detectable_after_ms": None, "time_to_safe_ms_max": None,
                         "safe_after_detectable_ms_max": None, "within_one_period": False, "latched": False,
                         "recovers_only_after_reset": False, "recovery_expected": kind not in NO_RECOVERY,
                         "reason_logged": False, "reason": None,
                         "frames_received": sum(r["frames_received"] for r in all_rows),
                         "frames_logged": sum(r["frames_logged_mcap"] for r in all_rows),
                         "frames_dropped": sum(r["frames_dropped"] for r in all_rows),
                         "log_complete": all(r["log_complete"] for r in all_rows),
                         "crashes": [r["crashed"] for r in all_rows if r["crashed"]]}
            continue

        def worst(key, rows=rows):
            v = [r[key] for r in rows if r[key] is not None]
            return max(v) if len(v) == len(rows) else None
        out[kind] = {
            "runs": len(all_rows),
            "runs_evaluated": len(rows),
            "detected": all(r["device_safe_t"] is not None or r["mcu_vented_t"] is not None for r in rows),
            "safe_by": sorted({r["safe_by"] for r in rows if r["safe_by"]}),
            "detectable_after_ms": worst("detectable_after_ms"),
            "time_to_safe_ms_max": worst("time_to_safe_ms"),
            "safe_after_detectable_ms_max": worst("safe_after_detectable_ms"),
            "within_one_period": all(r["within_one_period"] for r in rows),
            "latched": all(r["latched"] for r in rows),
            "recovers_only_after_reset": all(r["recovers_only_after_reset"] for r in rows),
            "recovery_expected": kind not in NO_RECOVERY,
            "reason_logged": all(r["reason_logged"] for r in rows),
            "reason": rows[0]["logged_reason"] or rows[0]["reason"],
            "frames_received": sum(r["frames_received"] for r in all_rows),
            "frames_logged": sum(r["frames_logged_mcap"] for r in all_rows),
            "frames_dropped": sum(r["frames_dropped"] for r in all_rows),
            "log_complete": all(r["log_complete"] for r in all_rows),
            "crashes": [r["crashed"] for r in all_rows if r["crashed"]]
            + [e for r in all_rows for e in r["internal_errors"]],
        }
    return out


def _fmt(v, nd=1):
    return "–" if v is None else f"{v:.{nd}f}"


def markdown_table(report: dict) -> str:
    o = report["options"]
    lines = [
        f"Fault matrix: {len(report['kinds'])} kinds x {o['repeats']} run(s), injected at "
        f"{o['t_inject_s']:g} s + k*{o['phase_step_s']:g} s for {o['fault_s'] * 1e3:g} ms; reset "
        f"{o['hold_s'] * 1e3:g} ms after the fault cleared; {report['wall_s']:.1f} s wall.",
        "",
        "| fault | detectable by (ms, design) | safe after (ms, max) | safe − detectable (ms, max) | ≤ 1 period | by | "
        "latched | recovers only after reset | reason in MCAP | rx = logged | reason |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for kind, k in report["kinds"].items():
        if k.get("runs_evaluated", k["runs"]) < k["runs"]:
            kind = f"{kind} ({k['runs_evaluated']} of {k['runs']} runs: in the others the condition never arose)"
        if not k["detected"]:
            lines.append(f"| {kind} | not detectable | never | – | **no** | – | – | – | – | "
                         f"{k['frames_received']} = {k['frames_logged']} | not detected by device or MCU |")
            continue
        rec = "yes" if k["recovers_only_after_reset"] else ("no (" + NO_RECOVERY[kind] + ")" if kind in NO_RECOVERY else "**no**")
        rx = f"{k['frames_received']} = {k['frames_logged']}"
        if k["frames_dropped"]:
            rx += f" + {k['frames_dropped']} dropped (counted)"
        if k["frames_received"] != k["frames_logged"] + k["frames_dropped"]:
            rx = f"**{k['frames_received']} ≠ {k['frames_logged']} + {k['frames_dropped']}**"
        lines.append(
            f"| {kind} | {_fmt(k['detectable_after_ms'])} | {_fmt(k['time_to_safe_ms_max'])} | "
            f"{_fmt(k['safe_after_detectable_ms_max'])} | {'yes' if k['within_one_period'] else '**no**'} | "
            f"{'/'.join(k['safe_by'])} | {'yes' if k['latched'] else '**no**'} | {rec} | "
            f"{'yes' if k['reason_logged'] else '**no**'} | {rx} | {(k['reason'] or '')[:70]} |")
    crashes = [c for k in report["kinds"].values() for c in k["crashes"]]
    lines += ["", f"Crashes / internal errors: {len(crashes)}" + (": " + "; ".join(crashes) if crashes else "")]
    return "\n".join(lines) + "\n"


def _json_default(o):
    if hasattr(o, "name"):
        return o.name
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
