"""Benchmark: control-loop compute latency and period error at 500 Hz and 1 kHz, beside a pure-spin
loop (this machine's scheduling floor) measured in the same run.

    python -m bench.controller            # >= 60 s per measurement
    python -m bench.controller --quick    # 5 s per measurement
    python -m bench.controller --baseline-tree /tmp/old --skip-nolog   # + the old code, same run
    python -m bench.controller --ab idle300,py300 --seconds 10 --ab-rounds 6   # A/B of loop variants

For each rate:
* ``spin``: the same `DeadlinePacer`, busy-waiting the whole period (never sleeps), no work: how
  precisely this machine can hit a deadline at all.
* ``controller_nolog``: the same without the MCAP logger (its writer thread competes for the GIL).
* ``controller``: `Controller.run()` unchanged (sleep, then spin the last `realtime.spin_us`) with the
  shipped ONNX policy (ONNX Runtime) and the MCAP logger writing every frame and message. The MCU
  (``--mcu``): ``process`` (default) = the HIL MCU emulator of `bench.bus_load --role mcu` in its own
  process (1 kHz on its own clock, 5 sensor frames per sample + MCU_STATUS) on the ``afo-local`` bus,
  as the device sees a separate MCU; ``thread`` = `ScriptedMcu` co-simulated in the loop thread right
  after each step (`after_step`, not timed) on a python-can virtual bus (rounds 1-3); ``both`` adds
  that run as ``controller_thread``.
* ``lockstep``: `step()` back to back on a simulated clock (20 000 periods, with logging, `ScriptedMcu`
  on a virtual bus): the code's own cost per period with warm caches, on the fused step kernel
  (`device.step_kernel`), on round 3's compiled receive path (`device.rx_kernel`) and on the
  pure-Python path, rotated 3 times (median ratios reported).
* ``--ab A,B,..``: interleaved segments of loop variants (`AB_VARIANTS`); ``--phases`` adds per-part
  timers of `step()` (drain, check, policy, watch, safety update, transmit, log hand-over).
* ``baseline`` (with ``--baseline-tree DIR``): ``controller`` run by another source tree's code (an
  older commit, ``git archive COMMIT device bench | tar -x -C DIR``) in a subprocess, in the same run
  (before the new code at the first rate, after it at the second): ratios new / baseline.
Compute latency = one `step()` (drain + decode + E2E + observation + delay + policy + safety + send +
logging calls), wall clock, as the loop measures it: one pair of monotonic readings (from round 5 the
bench's thread-CPU readings sit outside it, see `_instrument`; ``controller_wrapped`` is the same run
measured as in rounds 1-4, with them inside). Period error = wake-up lateness behind each
absolute deadline. Also reported, to tell work from preemption on a shared machine: the same
`step()` in thread CPU time (`time.thread_time_ns`, excludes time the thread was not running), the
control thread's involuntary context switches, and the load average at the start and end of each
measurement; the policy's ONNX Runtime call alone and the virtual bus cost per frame.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import sys
import tempfile
import time
import uuid
from pathlib import Path

import can
import numpy as np

from device.config import config_from_dict
from device.logging import open_run_logger
from device.loop import build_controller
from device.scripted_mcu import ScriptedMcu
from device.timing import DeadlinePacer, SchedulingState, TimingStats

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "device" / "policies" / "example_orthosis_untrained.onnx"


def spin_floor(rate_hz: float, seconds: float, spin_us: float | None = None, fifo: int = 0) -> dict:
    """Period error of a loop without work on the same absolute deadline grid: a pure busy-wait
    (`spin_us` None, normal scheduling: this machine's floor), or the controller's own pacing (sleep,
    then spin the last `spin_us`) under SCHED_FIFO `fifo` when > 0: the floor of a sleeping thread."""
    period = int(round(1e9 / rate_hz))
    pacer = DeadlinePacer(period, spin_ns=period if spin_us is None else int(spin_us * 1e3))
    stats = TimingStats()
    load_start = _load()
    sched = SchedulingState()
    note = None
    if fifo > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        except OSError as exc:
            note = f"SCHED_FIFO not permitted: {exc}"
    try:
        for _ in range(int(seconds * rate_hz)):
            wake = pacer.wait()
            stats.record(wake - pacer.deadline_ns, 0, False)
    finally:
        sched.restore()
    s = stats.summary(pacer.missed)
    return {"cycles": s.cycles, "missed_deadlines": s.missed_deadlines, "period_error_us": s.period_error_us,
            "load_start_end": [load_start, _load()], "spin_us": spin_us, "sched_fifo": fifo, "note": note}


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def _invol_switches() -> int:
    try:
        return resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return -1


def _percentiles(values: np.ndarray) -> dict:
    p50, p99, p999 = np.percentile(values, [50.0, 99.0, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(values.max())}


def controller_run(rate_hz: float, seconds: float, log_dir: Path | None, spin_us: float | None = None,
                   warm_spin: bool | None = None, fifo: int = 0, affinity: tuple = (),
                   rx_kernel: bool | None = None, mcu: str = "process", step_kernel: bool | None = None,
                   phases: bool = False, cpu_time="hooks", tail: bool = True) -> dict:
    """The real loop for `seconds` at `rate_hz` (MCAP logging into `log_dir`, or none); returns its
    timing summary and frame counts. `rx_kernel`: as `Controller` takes it (None: the compiled receive
    path where available, False: the pure-Python reference path), `step_kernel` likewise for the fused
    step kernel (`device.step_kernel`; False: the round-3 `device.rx_kernel` path). `phases`: also time
    the parts of each `step()` (per-phase wrappers, ~1 µs each; see `_phase_timers`). `cpu_time`: how the
    thread-CPU figure is taken (`_instrument`: ``"hooks"`` outside the measured compute, the default;
    ``"wrap"`` two `thread_time_ns` calls around `step()`, inside it, as in rounds 1-4; ``"off"``: none,
    ``compute_cpu_us`` is then empty). `tail` False: the period's tail (safety, transmit) on the Python
    path although the fused kernel runs (A/B of round 5's compiled tail). `mcu`: ``"process"`` (the HIL MCU
    emulator in its own process, `bench.bus_load --role mcu`, on the `afo-local` bus, its own 1 kHz
    clock) or ``"thread"`` (`ScriptedMcu` co-simulated in the loop thread on a python-can virtual bus)."""
    if mcu not in ("process", "thread"):
        raise ValueError(f"mcu must be 'process' or 'thread', got {mcu!r}")
    if mcu == "process":
        return _controller_run_process(rate_hz, seconds, log_dir, spin_us, warm_spin, fifo, affinity, rx_kernel,
                                       step_kernel, phases, cpu_time, tail)
    channel = f"bench-{uuid.uuid4().hex}"
    cfg = _bench_config(rate_hz, {"interface": "virtual", "channel": channel}, rate_hz, fifo, affinity, spin_us,
                        warm_spin)
    bus = can.Bus(interface="virtual", channel=channel)
    mcu_bus = can.Bus(interface="virtual", channel=channel)
    logger = None if log_dir is None else open_run_logger(log_dir / f"controller_{int(rate_hz)}hz.mcap")
    try:
        ctl = build_controller(cfg, bus=bus, logger=logger, rx_kernel=rx_kernel, step_kernel=step_kernel)
        if not tail:
            ctl._tail = None
        mcu = ScriptedMcu(mcu_bus, rate_hz=rate_hz)
        timers = _phase_timers(ctl) if phases else None
        cpu_ns, gc_pauses, on_gc, before, after = _instrument(ctl, cpu_time)
        gc.callbacks.append(on_gc)
        load_start, switches = _load(), _invol_switches()
        t0 = time.monotonic_ns()
        period_ns = int(round(1e9 / rate_hz))
        mcu.step(0.0)  # the first sample

        # the MCU sends the next sample right after the controller's step (as a real MCU would, at
        # some phase of the period), so its Python work never sits between the wake-up and the deadline
        def after_step(deadline: int) -> None:
            if after is not None:
                after(deadline)
            mcu.step((deadline + period_ns - t0) * 1e-9)

        ctl.run(duration_s=seconds, before_step=before, after_step=after_step)
        switches = _invol_switches() - switches
        gc.callbacks.remove(on_gc)
        summary = ctl.finish()
        garbage = gc.collect()  # cyclic garbage left by the run (realtime.gc_manual never runs a full GC)
    finally:
        bus.shutdown()
        mcu_bus.shutdown()
    return _result(ctl, cfg, summary, load_start, switches, garbage, cpu_ns, gc_pauses, "thread", timers, cpu_time)


def _result(ctl, cfg, summary, load_start, switches, garbage, cpu_ns, gc_pauses, mcu: str, timers=None,
            cpu_time="hooks") -> dict:
    t = summary.timing
    return {
        "mcu": mcu,
        "cpu_time": cpu_time,
        "step_backend": ctl.step_backend,
        "tail_backend": getattr(ctl, "tail_backend", None),
        **({"phases_us": _phase_summary(timers, ctl)} if timers is not None else {}),
        "load_start_end": [load_start, _load()],
        "involuntary_context_switches": switches,
        "cyclic_garbage_after_run": garbage,
        "gc_pauses_us": {f"gen{g}": {"n": len(v), "max": round(max(v), 1) if v else 0.0} for g, v in gc_pauses.items()},
        "compute_cpu_us": _percentiles(np.asarray(cpu_ns, dtype=np.float64) * 1e-3) if cpu_ns else None,
        "policy_evaluations": ctl.policy_evaluations,
        "cycles": t.cycles,
        "overruns": t.overruns,
        "missed_deadlines": t.missed_deadlines,
        "compute_us": t.compute_us,
        "period_error_us": t.period_error_us,
        "frames_received": summary.frames_received,
        "frames_logged": summary.frames_logged,
        "final_state": summary.final_state,
        "final_reason": summary.final_reason,
        "faults": summary.faults,
        "overrun_rule": f"{cfg.safety.overrun_burst} overruns within {cfg.safety.overrun_window_s:g} s (shipped default)",
        "realtime_notes": summary.realtime_notes,
        "rx_backend": ctl.rx_backend,
    }


#: the parts of one step() timed by `phases` (method names of Controller / its safety supervisor)
PHASES = ("_take_frames", "_drain_records", "_drain_step", "_drain_kernel", "_drain", "_check", "_run_policy",
          "_watch", "update", "_transmit", "_emit", "_tail")


def _phase_timers(ctl) -> dict:
    """Wrap the parts of `ctl.step` in perf_counter_ns timers (instance attributes shadow the methods; each
    wrapper adds ~1 µs). Per period one row: the cycle number, whether the policy ran, and each part's ns
    (0: not called). `_take_frames` / `_drain_records` (the bus read) are inside the drain methods' time."""
    import functools

    rows: dict[str, list] = {name: [] for name in PHASES}
    rows["cycle"] = []
    clock = time.perf_counter_ns
    for name in PHASES:
        owner = ctl.safety if name == "update" else ctl
        fn = getattr(owner, name)
        if fn is None:  # (_tail: the compiled tail is not used; _drain_records: not the afo-local bus)
            continue
        acc = rows[name]

        def timed(*a, _fn=fn, _acc=acc, **kw):
            t = clock()
            try:
                return _fn(*a, **kw)
            finally:
                _acc.append((ctl.cycle, clock() - t))

        setattr(owner, name, functools.wraps(fn)(timed))
    return rows


def _phase_summary(rows: dict, ctl) -> dict:
    """Per part: p50 over the periods that called it, split by whether the policy ran that period."""
    evaluated = {c for c, _ in rows["_run_policy"]}
    out = {}
    for name in PHASES:
        vals = rows[name]
        if not vals:
            continue
        per: dict[int, int] = {}
        for c, ns in vals:
            per[c] = per.get(c, 0) + ns
        pol = [ns for c, ns in per.items() if c in evaluated]
        nopol = [ns for c, ns in per.items() if c not in evaluated]
        out[name] = {"p50_no_policy": float(np.median(nopol)) * 1e-3 if nopol else None,
                     "p50_policy": float(np.median(pol)) * 1e-3 if pol else None, "periods": len(per)}
    return out


def _bench_config(rate_hz, bus: dict, mcu_rate_hz, fifo, affinity, spin_us, warm_spin):
    """The measured controller's config: the bench policy on `bus`, the MCU sending at `mcu_rate_hz`."""
    return config_from_dict(
        {
            "rate_hz": rate_hz,
            "bus": bus,
            "policy": {"path": str(POLICY)},
            "sensors": {"mcu_rate_hz": mcu_rate_hz},
            "realtime": {"sched_fifo_priority": fifo, "cpu_affinity": affinity,
                         **({"spin_us": spin_us} if spin_us is not None else {}),
                         **_warm_keys(warm_spin)},
        },
        ROOT,
    )


def _warm_keys(warm_spin) -> dict:
    """realtime keys for `warm_spin`: None (the config's), a bool (realtime.warm_spin), or "policy"
    (realtime.warm_policy: one policy call in the spin before policy periods) or "cold" (warm_policy off)."""
    if warm_spin is None:
        return {}
    if warm_spin == "policy":
        return {"warm_policy": True}
    if warm_spin == "cold":
        return {"warm_policy": False}
    return {"warm_spin": bool(warm_spin)}


CPU_TIME_MODES = ("hooks", "wrap", "off")


def _instrument(ctl, cpu_time="hooks") -> tuple[list, dict, object, object, object]:
    """How the bench gets the thread-CPU figure (`cpu_time`), and a GC callback recording collector pauses.

    ``"hooks"`` (the default from round 5): `Controller.run`'s `before_step` / `after_step` hooks read
    `time.thread_time_ns` OUTSIDE the measured compute (the loop then times the step with its own pair of
    monotonic readings, the first right after the hook); the CPU figure spans the step plus the loop's own
    per-period bookkeeping after it (timing record, `/timing` event, log hand-over), so it is a little
    more than the step. ``"wrap"`` (rounds 1-4): two `thread_time_ns` calls around `step()`, INSIDE the
    measured compute (adds ~5-11 µs to it). ``"off"`` / False: no CPU figure. Returns (cpu_ns, gc_pauses,
    on_gc, before_step, after_step); the hooks are None unless ``"hooks"``."""
    if cpu_time is True:
        cpu_time = "wrap"
    elif cpu_time is False or cpu_time is None:
        cpu_time = "off"
    if cpu_time not in CPU_TIME_MODES:
        raise ValueError(f"cpu_time must be one of {CPU_TIME_MODES}, got {cpu_time!r}")
    cpu_ns: list[int] = []
    step = ctl.step
    thread_ns = time.thread_time_ns
    before = after = None

    def cpu_timed_step(now_ns, deadline_ns=None):  # the loop calls self.step: this, for the bench
        c = thread_ns()
        out = step(now_ns, deadline_ns)
        cpu_ns.append(thread_ns() - c)
        return out

    if cpu_time == "wrap":
        ctl.step = cpu_timed_step
    elif cpu_time == "hooks":
        mark = [0]
        append = cpu_ns.append

        def before(_wake_ns):
            mark[0] = thread_ns()

        def after(_deadline_ns):
            append(thread_ns() - mark[0])

    gc_pauses: dict[int, list[float]] = {0: [], 1: [], 2: []}
    gc_t = [0]

    def on_gc(phase: str, info: dict) -> None:  # collector pauses (any thread), us
        if phase == "start":
            gc_t[0] = time.perf_counter_ns()
        else:
            gc_pauses[info["generation"]].append((time.perf_counter_ns() - gc_t[0]) * 1e-3)

    return cpu_ns, gc_pauses, on_gc, before, after


def _controller_run_process(rate_hz: float, seconds: float, log_dir: Path | None, spin_us, warm_spin, fifo: int,
                            affinity: tuple, rx_kernel, step_kernel=None, phases: bool = False,
                            cpu_time="hooks", tail: bool = True) -> dict:
    """`controller_run` with the MCU in its own process: the HIL MCU emulator of `bench.bus_load`
    (`--role mcu`: playback plant, 1 kHz on its own clock, 5 sensor frames per sample + MCU_STATUS,
    without GC pauses), the controller on the `afo-local` bus in this process, as on the orthosis PC."""
    from bench.bus_load import _child_result, _spawn
    from hil_sim.demo import load_hil_config

    channel = f"bench-{uuid.uuid4().hex[:12]}"
    mcu_hz = load_hil_config().mcu.rate_hz
    cfg = _bench_config(rate_hz, {"interface": "afo-local", "channel": channel}, mcu_hz, fifo, affinity, spin_us,
                        warm_spin)
    logger = None if log_dir is None else open_run_logger(log_dir / f"controller_{int(rate_hz)}hz_{channel}.mcap")
    ctl = build_controller(cfg, logger=logger, rx_kernel=rx_kernel, step_kernel=step_kernel)  # listens first
    if not tail:
        ctl._tail = None
    proc = None
    try:
        # the MCU is separate hardware: under FIFO keep it off the load too (one priority below the loop)
        proc = _spawn("mcu", channel, seconds + 3.0, fifo - 1 if fifo > 1 else 0)
        proc.stdin.write("go\n")
        proc.stdin.flush()
        t_go = time.monotonic()
        while ctl.bus.peer_count < 1 and time.monotonic() - t_go < 5:
            ctl.bus.drain(10**6)  # reads the MCU's HELLO (frames before the run are not the run's)
            time.sleep(0.002)
        time.sleep(0.2)
        ctl.bus.drain(10**6)
        timers = _phase_timers(ctl) if phases else None
        cpu_ns, gc_pauses, on_gc, before, after = _instrument(ctl, cpu_time)
        gc.callbacks.append(on_gc)
        load_start, switches = _load(), _invol_switches()
        ctl.run(duration_s=seconds, before_step=before, after_step=after)
        switches = _invol_switches() - switches
        gc.callbacks.remove(on_gc)
        summary = ctl.finish()
        garbage = gc.collect()
        mcu_res = _child_result(proc, 60)
        proc = None
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
        ctl.bus.shutdown()
    res = _result(ctl, cfg, summary, load_start, switches, garbage, cpu_ns, gc_pauses, "process", timers, cpu_time)
    res["mcu_process"] = {k: mcu_res.get(k) for k in ("frames_sent", "achieved_hz", "missed", "watchdog_trips",
                                                      "tx_dropped", "error", "sched")}
    return res


def lockstep_step_us(rate_hz: float, cycles: int, log_dir: Path, rx_kernel: bool | None = None,
                     step_kernel: bool | None = None) -> dict:
    """`step()` called back to back on a simulated clock (no sleeping, so caches stay warm and the
    thread is rarely preempted), same config, policy, bus and logger as `controller`: the code's own
    cost per period, for comparison with the paced figures on a loaded machine."""
    channel = f"bench-{uuid.uuid4().hex}"
    cfg = config_from_dict({"rate_hz": rate_hz, "bus": {"interface": "virtual", "channel": channel},
                            "policy": {"path": str(POLICY)}, "sensors": {"mcu_rate_hz": rate_hz},
                            "safety": {"overrun_burst": 10**6}}, ROOT)
    bus = can.Bus(interface="virtual", channel=channel)
    mcu_bus = can.Bus(interface="virtual", channel=channel)
    logger = open_run_logger(log_dir / f"lockstep_{int(rate_hz)}hz_{uuid.uuid4().hex[:8]}.mcap")
    wall = np.empty(cycles)
    clock = time.perf_counter_ns
    try:
        ctl = build_controller(cfg, bus=bus, logger=logger, rx_kernel=rx_kernel, step_kernel=step_kernel)
        mcu = ScriptedMcu(mcu_bus, rate_hz=rate_hz)
        period = int(round(1e9 / rate_hz))
        t0 = 10**10
        for k in range(cycles):
            mcu.step(k * period * 1e-9)
            a = clock()
            ctl.step(t0 + k * period)
            wall[k] = clock() - a
        ctl.finish()
    finally:
        bus.shutdown()
        mcu_bus.shutdown()
    return {"cycles": cycles, "final_state": ctl.safety.state.name, "step_us": _percentiles(wall[1000:] * 1e-3),
            "rx_backend": ctl.rx_backend, "step_backend": ctl.step_backend}


LOCKSTEP_PATHS = {"step": (None, None), "rx": (None, False), "python": (False, False)}  # (rx_kernel, step_kernel)


def lockstep_ab(rate_hz: float, cycles: int, log_dir: Path, rounds: int = 3) -> dict:
    """`lockstep_step_us` on the fused step kernel (`step`), on round 3's compiled receive path (`rx`) and on
    the Python path, the order rotated per round, `rounds` times (so that the machine's load drifts over all
    alike): each round's p50 and the median ratios to the Python path."""
    rows: dict[str, list[float]] = {k: [] for k in LOCKSTEP_PATHS}
    last: dict[str, dict] = {}
    names = list(LOCKSTEP_PATHS)
    for i in range(rounds):
        for name in names[i % 3:] + names[:i % 3]:
            r = lockstep_step_us(rate_hz, cycles, log_dir, *LOCKSTEP_PATHS[name])
            got = "python" if r["rx_backend"] == "python" else ("step" if r["step_backend"] == "c" else "rx")
            rows[got].append(r["step_us"]["p50"])
            last[got] = r

    def median_ratio(a: str) -> float | None:
        ratios = sorted(x / y for x, y in zip(rows[a], rows["python"]))
        return ratios[len(ratios) // 2] if ratios else None

    return {**last.get("step", last.get("rx", last.get("python", {}))), "p50_rounds": rows,
            "step_over_python_p50_median": median_ratio("step"), "rx_over_python_p50_median": median_ratio("rx")}


def virtual_bus_us(n: int = 5000) -> dict:
    """python-can virtual bus cost per frame (send copies the message; recv goes through a queue), µs."""
    channel = f"bench-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    msg = can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False)
    clock = time.perf_counter_ns
    try:
        t = clock()
        for _ in range(n):
            a.send(msg)
        send = (clock() - t) / n / 1e3
        t = clock()
        for _ in range(n):
            b.recv(timeout=0)
        recv = (clock() - t) / n / 1e3
    finally:
        a.shutdown()
        b.shutdown()
    return {"send": send, "recv": recv}


def policy_call_us(n: int = 20000) -> dict:
    """ONNX Runtime call of the shipped policy alone (PolicyRunner.run), µs."""
    from device.policy import PolicyRunner

    runner = PolicyRunner.load(POLICY)
    obs = np.array([0.1, 0.5, 0.1, 0.5, 0.8, 0.0, 0.2, 0.0], dtype=np.float32)
    for _ in range(1000):
        runner.run(obs)
    ts = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        a = clock()
        runner.run(obs)
        ts[i] = clock() - a
    p50, p99 = np.percentile(ts / 1e3, [50, 99])
    return {"p50": float(p50), "p99": float(p99)}


def baseline_run(tree: Path, rate_hz: float, seconds: float, fifo: int, mcu: str = "process") -> dict:
    """`controller_run` (with the MCAP logger) of another source tree's `bench.controller`, in a subprocess
    whose imports resolve to that tree (its `device` package), same arguments (`mcu` only where that
    tree's `controller_run` takes it: older trees co-simulate the MCU in the loop thread); its result dict."""
    import subprocess

    tree = tree.resolve()
    if not (tree / "bench" / "controller.py").is_file() or not (tree / "device" / "loop.py").is_file():
        raise SystemExit(f"--baseline-tree {tree}: needs bench/controller.py and device/loop.py (a source tree)")
    # the compute is timed as the new code's is (no thread-CPU wrapper inside it) where that tree's
    # controller_run can leave it out (`cpu_time`, from round 4); older trees time it with the wrapper
    code = ("import inspect, json, sys, tempfile; from pathlib import Path; from bench.controller import controller_run; "
            "ps = inspect.signature(controller_run).parameters; "
            f"kw = {{'mcu': {mcu!r}}} if 'mcu' in ps else {{}}; "
            "kw.update({'cpu_time': False} if 'cpu_time' in ps else {}); "
            f"td = tempfile.mkdtemp(); r = controller_run({rate_hz!r}, {seconds!r}, Path(td), fifo={fifo!r}, **kw); "
            "print(json.dumps(r))")
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True,
                          timeout=seconds * 3 + 300)
    if proc.returncode != 0:
        raise SystemExit(f"baseline run in {tree} failed:\n{proc.stderr[-2000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["tree"] = str(tree)
    res["cpu_time"] = "off" if res.get("compute_cpu_us") is None else "wrap"
    return res


AB_VARIANTS = {  # name: (realtime.spin_us, realtime.warm_spin, receive path, fused step kernel); "full": all
    # but 100 us of the period
    "idle300": (300.0, False, None, None),   # the shipped config: sleep, then a 300 us spin (fused kernel, warm_policy)
    "warm300": (300.0, True, None, None),    # the 300 us spin filled with dry runs
    "idle1000": (1000.0, False, None, None),
    "warm1000": (1000.0, True, None, None),
    "idlefull": ("full", False, None, None),  # dedicated-core mode: never sleeps
    "warmfull": ("full", True, None, None),
    "warmpol300": (300.0, "policy", None, None),  # one policy call in the spin before policy periods (= idle300)
    "cold300": (300.0, "cold", None, None),  # idle300 without realtime.warm_policy (the loop before round 4's switch)
    "nocpu300": (300.0, False, None, None, "off"),  # idle300 without any thread-CPU reading
    "wrap300": (300.0, False, None, None, "wrap"),  # idle300 measured as in rounds 1-4 (thread_time_ns around step())
    "notail300": (300.0, False, None, None, "hooks", False),  # idle300 with the period's tail on the Python path
    "rx300": (300.0, False, None, False),    # idle300 on round 3's path: compiled receive kernel, Python for the rest
    "py300": (300.0, False, False, False),   # idle300 on the pure-Python path (AFO_DEVICE_KERNEL=python)
}


def ab_runs(variants: list[str], rate_hz: float, seconds: float, rounds: int, fifo: int, log_dir: Path,
            mcu: str = "process", phases: bool = False) -> dict:
    """Interleaved A/B: each round runs every variant once for `seconds` (order rotated per round),
    so that the machine's load drifts over all of them alike; per variant the median over rounds of
    each segment's compute p50, and every segment's figures."""
    seg: dict[str, list[dict]] = {v: [] for v in variants}
    for r in range(rounds):
        order = variants[r % len(variants):] + variants[:r % len(variants)]
        for v in order:
            spin, warm, rx, fused, *extra = AB_VARIANTS[v]
            cpu = extra[:1]
            tail = extra[1] if len(extra) > 1 else True
            if spin == "full":
                spin = 1e6 / rate_hz - 100.0  # busy-wait all but 100 us of the period
            res = controller_run(rate_hz, seconds, log_dir, spin, warm_spin=warm, fifo=fifo, rx_kernel=rx, mcu=mcu,
                                 step_kernel=fused, phases=phases, cpu_time=cpu[0] if cpu else "hooks", tail=tail)
            seg[v].append({"compute_p50": res["compute_us"]["p50"], "compute_p99": res["compute_us"]["p99"],
                           "cpu_p50": (res["compute_cpu_us"] or {}).get("p50"),
                           "period_p99": res["period_error_us"]["p99"],
                           "overruns": res["overruns"], "final_state": res["final_state"],
                           "rx_backend": res["rx_backend"], "step_backend": res["step_backend"],
                           "tail_backend": res.get("tail_backend"),
                           **({"phases_us": res["phases_us"]} if phases else {}),
                           "load": res["load_start_end"][0][:1]})
            cpu = (res["compute_cpu_us"] or {}).get("p50")
            print(f"ab round {r} {v}: compute p50 {res['compute_us']['p50']:.1f} us (cpu "
                  f"{'-' if cpu is None else f'{cpu:.1f}'}) period p99 {res['period_error_us']['p99']:.1f} us load "
                  f"{res['load_start_end'][0][:1]}", file=sys.stderr, flush=True)
    out = {}
    for v, rows in seg.items():
        p50s = sorted(x["compute_p50"] for x in rows)
        out[v] = {"median_compute_p50_us": p50s[len(p50s) // 2], "segments": rows}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 s per measurement instead of 60 s")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per measurement (default 60)")
    ap.add_argument("--rates", default=None, help="comma-separated loop rates, Hz (default 500,1000; --ab: one rate, "
                                                  "default 500)")
    ap.add_argument("--spin-margin-us", type=float, default=None,
                    help="dedicated-core mode: busy-wait the whole period except this many us "
                         "(realtime.spin_us = period - margin; default: the shipped config's spin_us)")
    ap.add_argument("--idle-spin", action="store_true",
                    help="realtime.warm_spin: false (an idle busy-wait before each deadline, as before)")
    ap.add_argument("--sched-fifo", type=int, default=0,
                    help="realtime.sched_fifo_priority of the controller runs (0: normal scheduling, the shipped "
                         "config); > 0 also measures the same pacing without work under it (`pace` floor)")
    ap.add_argument("--ab", default=None,
                    help=f"interleaved A/B of loop variants instead ({','.join(AB_VARIANTS)}), e.g. idle300,warm300")
    ap.add_argument("--ab-rounds", type=int, default=3, help="A/B rounds (each runs every variant once)")
    ap.add_argument("--baseline-tree", type=Path, action="append", default=None,
                    help="also run the `controller` measurement with the code of this source tree (e.g. an older "
                         "commit: git archive COMMIT device bench | tar -x -C DIR), in a subprocess, alternating "
                         "the order per rate; reports compute and period-error ratios new / baseline (repeatable)")
    ap.add_argument("--skip-nolog", action="store_true", help="leave out the controller_nolog measurement")
    ap.add_argument("--skip-wrapped", action="store_true",
                    help="leave out `controller_wrapped` (the same run measured as in rounds 1-4: two thread_time_ns "
                         "calls around step(), inside the measured compute), there to show the change of definition")
    ap.add_argument("--phases", action="store_true",
                    help="--ab only: also time the parts of each step() (per-phase wrappers, ~1 us each)")
    ap.add_argument("--mcu", choices=("process", "thread", "both"), default="process",
                    help="process: the HIL MCU emulator in its own process on the afo-local bus (default, as on the "
                         "device); thread: ScriptedMcu co-simulated in the loop thread on a virtual bus (the earlier "
                         "rounds); both: `controller` in process mode plus `controller_thread` (--ab: process)")
    args = ap.parse_args(argv)
    if args.ab:
        variants = [v.strip() for v in args.ab.split(",") if v.strip()]
        bad = [v for v in variants if v not in AB_VARIANTS]
        if bad:
            ap.error(f"--ab: unknown variants {bad}; choose from {sorted(AB_VARIANTS)}")
        secs = args.seconds if args.seconds is not None else 10.0
        ab_rates = [r for r in (args.rates or "500").split(",") if r.strip()]
        if len(ab_rates) != 1:
            ap.error(f"--ab runs one rate per invocation; got --rates {args.rates} (run it once per rate)")
        rate = float(ab_rates[0])
        with tempfile.TemporaryDirectory() as td:
            ab = ab_runs(variants, rate, secs, args.ab_rounds, args.sched_fifo, Path(td),
                         mcu="thread" if args.mcu == "thread" else "process", phases=args.phases)
        for v, r in ab.items():
            print(f"{v}: median of segment compute p50 {r['median_compute_p50_us']:.1f} us")
        print(json.dumps({"bench": "controller", "mode": "ab", "rate_hz": rate, "seconds_per_segment": secs,
                          "mcu": "thread" if args.mcu == "thread" else "process",
                          "rounds": args.ab_rounds, "sched_fifo": args.sched_fifo, "variants": ab,
                          "load_average_end": _load()}))
        return 0
    seconds = args.seconds if args.seconds is not None else (5.0 if args.quick else 60.0)
    rates = [float(r) for r in (args.rates or "500,1000").split(",")]
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is in the dev extras
        tqdm = None
    main_mcu = "thread" if args.mcu == "thread" else "process"
    kinds = ("spin", "controller") + (() if args.skip_wrapped else ("controller_wrapped",)) + (
        ("controller_thread",) if args.mcu == "both" else ()) + (
        () if args.skip_nolog else ("controller_nolog",)) + (("pace",) if args.sched_fifo > 0 else ())
    load_at_start = _load()
    jobs = []
    for i, r in enumerate(rates):
        ks = list(kinds)
        for j in range(len(args.baseline_tree or ())):  # baselines before the new code at every other rate
            ks.insert(1 + j if i % 2 == 0 else 2 + j, f"baseline{j}")
        jobs += [(r, kind) for kind in ks]
    bar = tqdm(total=len(jobs), desc="bench.controller", file=sys.stderr) if tqdm else None
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as td:
        for rate, kind in jobs:
            key = f"{int(rate)}hz"
            if bar:
                bar.set_postfix_str(f"{key} {kind} {seconds:g}s")
            if kind == "spin":
                r = spin_floor(rate, seconds)
            elif kind.startswith("baseline"):
                r = baseline_run(args.baseline_tree[int(kind[8:])], rate, seconds, args.sched_fifo, main_mcu)
            elif kind == "pace":
                cfg_spin = 300.0 if args.spin_margin_us is None else 1e6 / rate - args.spin_margin_us
                r = spin_floor(rate, seconds, spin_us=cfg_spin, fifo=args.sched_fifo)
            else:
                spin = None if args.spin_margin_us is None else 1e6 / rate - args.spin_margin_us
                r = controller_run(rate, seconds, None if kind == "controller_nolog" else Path(td), spin,
                                   warm_spin=False if args.idle_spin else None, fifo=args.sched_fifo,
                                   mcu="thread" if kind == "controller_thread" else main_mcu,
                                   cpu_time="wrap" if kind == "controller_wrapped" else "hooks")
            results.setdefault(key, {})[kind] = r
            if bar:
                bar.update(1)
        lockstep = {f"{int(r)}hz": lockstep_ab(r, 20000 if not args.quick else 5000, Path(td)) for r in rates}
    if bar:
        bar.close()
    pol = policy_call_us()
    vbus = virtual_bus_us()
    out = {"bench": "controller", "seconds_per_measurement": seconds, "python": platform.python_version(),
           "machine": platform.machine(), "cpu_count": os.cpu_count(), "policy_call_us": pol,
           "virtual_bus_frame_us": vbus, "lockstep": lockstep, "rates": {},
           "spin_margin_us": args.spin_margin_us, "warm_spin": not args.idle_spin, "sched_fifo": args.sched_fifo,
           "baseline_trees": [str(t) for t in args.baseline_tree or ()], "mcu": args.mcu,
           "load_average_at_start": load_at_start}
    for key, r in results.items():
        spin_p99 = r["spin"]["period_error_us"]["p99"]
        c = r["controller"]
        ratio = c["period_error_us"]["p99"] / spin_p99 if spin_p99 > 0 else float("inf")
        pace = r.get("pace")
        pace_ratio = None
        if pace is not None:
            pp99 = pace["period_error_us"]["p99"]
            pace_ratio = c["period_error_us"]["p99"] / pp99 if pp99 > 0 else float("inf")
        for j in range(len(args.baseline_tree or ())):
            base = r[f"baseline{j}"]
            bc = base["compute_us"]["p50"]
            bp = base["period_error_us"]["p99"]
            bcpu = (base.get("compute_cpu_us") or {}).get("p50")
            r[f"new_vs_baseline{j}"] = {
                "compute_p50": c["compute_us"]["p50"] / bc if bc > 0 else None,
                "compute_cpu_p50": c["compute_cpu_us"]["p50"] / bcpu if bcpu else None,
                "period_error_p99": c["period_error_us"]["p99"] / bp if bp > 0 else None,
                "baseline_period_error_p99_vs_spin": bp / spin_p99 if spin_p99 > 0 else None,
            }
        out["rates"][key] = {
            **r,
            "period_error_p99_vs_spin": ratio,
            "period_error_p99_vs_pace": pace_ratio,
            "goal_compute_p50_le_50us": c["compute_us"]["p50"] <= 50.0,
            "goal_period_p99_le_1.5x_spin": ratio <= 1.5,
        }
        print(f"{key}: compute p50 {c['compute_us']['p50']:.1f} us (thread CPU p50 {c['compute_cpu_us']['p50']:.1f}) "
              f"p99 {c['compute_us']['p99']:.1f} "
              f"p99.9 {c['compute_us']['p99.9']:.1f} max {c['compute_us']['max']:.1f}; period error p99 "
              f"{c['period_error_us']['p99']:.1f} us vs spin {spin_p99:.1f} us (x{ratio:.2f}); "
              f"overruns {c['overruns']}/{c['cycles']}; frames received {c['frames_received']} "
              f"logged {c['frames_logged']}; end state {c['final_state']} ({c['final_reason']})")
        if pace is not None:
            print(f"{key} pacing alone (sleep + {pace['spin_us']:g} us spin, SCHED_FIFO {pace['sched_fifo']}): "
                  f"period error p99 {pace['period_error_us']['p99']:.2f} us; controller / pacing x{pace_ratio:.2f}")
        for j in range(len(args.baseline_tree or ())):
            base, rr = r[f"baseline{j}"], r[f"new_vs_baseline{j}"]
            bcpu = (base.get("compute_cpu_us") or {}).get("p50")
            print(f"{key} baseline{j} ({args.baseline_tree[j]}): compute p50 {base['compute_us']['p50']:.1f} us (thread CPU "
                  f"p50 {'-' if bcpu is None else f'{bcpu:.1f}'}) p99 {base['compute_us']['p99']:.1f}; period error p99 "
                  f"{base['period_error_us']['p99']:.1f} us; end state {base['final_state']}; new / baseline: "
                  f"compute p50 x{rr['compute_p50']:.3f}, period error p99 x{rr['period_error_p99']:.3f}")
        w = r.get("controller_wrapped")
        if w is not None:
            print(f"{key} the same, measured as in rounds 1-4 (thread_time_ns around step(), inside the compute): "
                  f"compute p50 {w['compute_us']['p50']:.1f} us (thread CPU p50 {w['compute_cpu_us']['p50']:.1f}); "
                  f"period error p99 {w['period_error_us']['p99']:.1f} us; end state {w['final_state']}")
        th = r.get("controller_thread")
        if th is not None:
            print(f"{key} MCU co-simulated in the loop thread (virtual bus): compute p50 {th['compute_us']['p50']:.1f} us "
                  f"(thread CPU p50 {th['compute_cpu_us']['p50']:.1f}) p99 {th['compute_us']['p99']:.1f}; period error "
                  f"p99 {th['period_error_us']['p99']:.1f} us; overruns {th['overruns']}/{th['cycles']}; "
                  f"end state {th['final_state']}")
        n = r.get("controller_nolog")
        if n is not None:
            print(f"{key} without MCAP logging: compute p50 {n['compute_us']['p50']:.1f} us (thread CPU p50 "
                  f"{n['compute_cpu_us']['p50']:.1f}) p99 "
                  f"{n['compute_us']['p99']:.1f}; period error p99 {n['period_error_us']['p99']:.1f} us")
    for key, r in lockstep.items():
        pr = {k: [round(x, 1) for x in v] for k, v in r["p50_rounds"].items()}
        print(f"{key} lockstep (warm, back to back): step p50 {r['step_us']['p50']:.1f} us p99 "
              f"{r['step_us']['p99']:.1f} ({r['final_state']}); p50 per round: fused step kernel {pr['step']}, "
              f"receive kernel {pr['rx']}, Python {pr['python']} us; median ratios to Python: step "
              f"{r['step_over_python_p50_median']}, rx {r['rx_over_python_p50_median']}")
    print(f"policy call alone: p50 {pol['p50']:.2f} us, p99 {pol['p99']:.2f} us; virtual bus per frame: "
          f"send {vbus['send']:.1f} us, recv {vbus['recv']:.1f} us")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
