"""Bus load (issue 9): `python -m bench.bus_load [--flood-hz 5000] [--duration 60] [--baseline 20]`.

The real controller (shipped config, its own paced `run()` at 500 Hz, MCAP logging on) against the
HIL MCU emulator in real time (1 kHz, 5 sensor frames per sample + MCU_STATUS: about 5.1 k own
frames/s), while `hil_sim.faults.ForeignTraffic` floods the bus with frames of other nodes (ids
outside the CAN contract, 20 % of them 29-bit) at `--flood-hz`. A baseline phase without the flood
runs first, as this machine's reference.

Default: every node in its own process, as on a real bus: the controller in this process (its loop
thread; its MCAP log writer is its own child process, `device.logging`), the MCU emulator
(`--role mcu`) and the flooder (`--role flood`) in child processes of `python -m bench.bus_load`
(without GC pauses: they stand for separate hardware), on the `afo-local` bus
(`device.localbus`: unix-domain sockets, nothing on the network). `--in-process`: the earlier set-up,
MCU thread, flood thread and controller in one interpreter on a python-can virtual bus.

Per phase: achieved control rate, period error and compute latency percentiles, overruns and missed
deadlines, safety state; frames: own frames the MCU sent vs own frames the controller took in (after
the MCU and the flood stop, the controller runs on `--drain-s` to take in what is still queued),
foreign frames sent vs rejected by the controller (never decoded; the first 100 per second are logged,
the rest counted), and /can/rx messages in the MCAP log (read back with the mcap library) vs frames
received; the load average (1 min) before and after. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def _low_priority(nice: int) -> str:
    """This process (a testbed node, started in its own session by `_spawn`) at low CPU priority: its
    session's autogroup nice and its own nice set to `nice` (as `/tmp/tasks/lowprio` does): on Linux with
    autogroup scheduling a session's processes share one CPU share, so the process nice alone would not
    lower it against the controller's session. 0: unchanged."""
    if nice <= 0:
        return "nice 0"
    notes = []
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
        notes.append(f"autogroup nice {nice}")
    except OSError as exc:
        notes.append(f"autogroup not set ({exc.strerror})")
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        notes.append(f"nice {nice}")
    except OSError as exc:
        notes.append(f"nice not set ({exc.strerror})")
    return ", ".join(notes)


def _autogroup(pid: int | str = "self") -> str:
    try:
        return Path(f"/proc/{pid}/autogroup").read_text().strip()
    except OSError:
        return "?"


def _steal_s() -> float | None:
    """The machine's steal time so far (s, all CPUs; /proc/stat): time its virtual CPUs wanted to run
    but the hypervisor ran something else."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _cpu_seconds(pid) -> float | None:
    """User + system CPU time of process `pid` so far (s), from /proc/PID/stat."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _main_thread_fifo(prio: int):
    """The calling thread under SCHED_FIFO `prio` (> 0), its old scheduling kept for `restore()`; None
    when `prio` is 0 or FIFO is not permitted."""
    if prio <= 0:
        return None
    from device.timing import SchedulingState

    state = SchedulingState()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (OSError, AttributeError):
        return None
    return state


def set_fair_slice(slice_us: float, tid: int = 0) -> str:
    """EEVDF (Linux >= 6.12): request a base slice of `slice_us` for thread `tid` (0: the caller) under
    SCHED_OTHER via sched_setattr(sched_runtime): a task with a shorter slice gets an earlier virtual
    deadline and may preempt a running task when it wakes (the kernel's PREEMPT_SHORT). A note of the
    outcome (x86-64 / aarch64 Linux only)."""
    import ctypes
    import platform
    import struct

    nr = {"x86_64": 314, "aarch64": 274}.get(platform.machine())
    if nr is None:
        return f"fair slice not set (no sched_setattr number for {platform.machine()})"
    # struct sched_attr (VER0, 48 bytes): size, policy, flags, nice, priority, runtime, deadline, period
    attr = struct.pack("=IIQiIQQQ", 48, os.SCHED_OTHER, 0, os.getpriority(os.PRIO_PROCESS, tid), 0,
                       int(slice_us * 1e3), 0, 0)
    buf = ctypes.create_string_buffer(attr, len(attr))
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(nr, tid, buf, 0) != 0:
        return f"fair slice not set ({os.strerror(ctypes.get_errno())})"
    return f"fair slice {slice_us:g} us"


def _set_fifo(prio: int) -> str:
    """This thread (and the threads it starts later) under SCHED_FIFO `prio`; a note of the outcome."""
    if prio <= 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return f"SCHED_FIFO {prio}"
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO {prio} not permitted ({exc})"


class _BatchingBus:
    """The MCU's bus with the frames of one tick sent in one write (`flush`, after each tick), as a
    real MCU puts a whole sample on the bus back to back."""

    def __init__(self, bus) -> None:
        self.bus, self._out = bus, []

    def send(self, msg, timeout=None) -> None:
        self._out.append(msg)

    def recv(self, timeout=None):
        return self.bus.recv(timeout)

    def flush(self, *_args) -> None:
        if self._out:
            out, self._out = self._out, []
            self.bus.send_many(out)


def _no_gc_pauses() -> None:
    """The emulated MCU and the other nodes stand for separate hardware, which has no garbage collector:
    freeze what was built and switch automatic collection off for the phase (a collection of this
    process's heap stalled the emulator for tens of ms at ~35 s into a run, which the controller then
    saw as a stale-sensor fault). Reference counting still frees everything without cycles."""
    import gc

    gc.collect()
    gc.freeze()
    gc.disable()


class StallProbe:
    """`--probe`: per control period (the loop's `after_step` hook, in the loop thread), what the loop
    thread and the machine did since the previous period, kept only for periods that stalled.

    Per period: CLOCK_MONOTONIC, the thread's CPU time, minor / major page faults and voluntary /
    involuntary context switches (`getrusage(RUSAGE_THREAD)`), its `/proc/thread-self/schedstat` (time
    on the CPU, time runnable but waiting for it), the other threads' CPU time in this process (their
    schedstat, by name) and the machine's steal / iowait time (`/proc/stat`). A period whose wall time
    since the previous one exceeds `stall_ms` or that overran is recorded with all deltas, so a stall can
    be read as: CPU spent in the loop thread (own work: GC, page faults), runnable but waiting (preempted
    by a higher priority task), blocked (voluntary switches without CPU: the GIL, a system call), or
    none of these (the vCPU was not running: steal)."""

    def __init__(self, ctl, stall_ms: float = 3.0, keep: int = 2000) -> None:
        import resource

        self.ctl = ctl   # the controller (its overrun flag and timing), or None (another paced thread: the MCU)
        self.t0_ns = time.monotonic_ns()
        self.stall_ns = int(stall_ms * 1e6)
        self.keep = keep
        self._ru = resource.getrusage
        self._who = resource.RUSAGE_THREAD
        self.events: list = []
        self.periods = 0
        self.stalls = 0
        self._prev = None
        self._fds: dict = {}
        self._stat_fd = os.open("/proc/stat", os.O_RDONLY)
        self._self_fd = -1
        self.threads: list = []
        lg = getattr(ctl, "logger", None)   # McapLogger: records handed over vs read by its writer process
        self._shm = getattr(lg, "_shm", None)
        self._lg = lg
        self.writer_backlog_max = 0
        from device.logging.writer_process import SHM_RECEIVED

        self._slot = SHM_RECEIVED

    def _open_threads(self) -> None:
        me = threading.get_native_id()
        names = {t.native_id: t.name for t in threading.enumerate()}
        self._self_fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
            try:
                comm = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
                pol = os.sched_getscheduler(tid)
                prio = os.sched_getparam(tid).sched_priority
            except OSError:
                continue
            self.threads.append({"tid": tid, "comm": comm, "name": names.get(tid, "(native)"), "policy": {0: "SCHED_OTHER", 1: "SCHED_FIFO"}.get(pol, pol),
                                 "priority": prio, "loop": tid == me})
            if tid != me:
                self._fds[f"{comm}:{tid}"] = os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY)

    def _sample(self):
        r = self._ru(self._who)
        own = os.pread(self._self_fd, 96, 0)
        others = {k: os.pread(fd, 96, 0) for k, fd in self._fds.items()}
        stat = os.pread(self._stat_fd, 4096, 0)
        return (time.monotonic_ns(), r.ru_utime + r.ru_stime, r.ru_minflt, r.ru_majflt, r.ru_nvcsw, r.ru_nivcsw,
                own, others, stat)

    @staticmethod
    def _steal_iowait(stat: bytes) -> tuple:
        # "cpu  user nice system idle iowait irq softirq steal ..." in USER_HZ (10 ms) ticks
        f = stat.split(b"\n", 1)[0].split()
        return int(f[5]), int(f[8])

    def after_step(self, _deadline_ns: int) -> None:
        if self._self_fd < 0:
            self._open_threads()
        cur = self._sample()
        if self._shm is not None:
            backlog = self._lg._n_records - self._shm[self._slot]
            if backlog > self.writer_backlog_max:
                self.writer_backlog_max = backlog
        prev, self._prev = self._prev, cur
        self.periods += 1
        if prev is None:
            return
        wall = cur[0] - prev[0]
        overrun = bool(getattr(self.ctl, "_pending_overrun", False))
        if wall < self.stall_ns and not overrun:
            return
        self.stalls += 1
        if len(self.events) >= self.keep:
            return
        own0, own1 = (tuple(int(x) for x in s.split()[:2]) for s in (prev[6], cur[6]))
        st0, st1 = self._steal_iowait(prev[8]), self._steal_iowait(cur[8])
        others = {}
        for k, b in cur[7].items():
            a = prev[7].get(k)
            if a is not None:
                d = int(b.split()[0]) - int(a.split()[0])
                if d:
                    others[k] = round(d * 1e-6, 3)
        ctl = self.ctl
        ev: dict = {"t_s": round((cur[0] - self.t0_ns) * 1e-9, 4)}
        if ctl is not None:
            st = ctl.stats
            t0 = ctl._pacer.start_ns if ctl._pacer is not None else cur[0]
            ev = {"t_s": round((cur[0] - t0) * 1e-9, 4), "overrun": overrun,
                  "compute_us": round(st.compute_us[-1], 1) if len(st.compute_us) else None,
                  "period_error_us": round(st.period_error_us[-1], 1) if len(st.period_error_us) else None}
        self.events.append({
            **ev, "mono_s": round(cur[0] * 1e-9, 4), "wall_ms": round(wall * 1e-6, 3),
            "cpu_ms": round((cur[1] - prev[1]) * 1e3, 3),
            "on_cpu_ms": round((own1[0] - own0[0]) * 1e-6, 3), "runnable_wait_ms": round((own1[1] - own0[1]) * 1e-6, 3),
            "minflt": cur[2] - prev[2], "majflt": cur[3] - prev[3], "nvcsw": cur[4] - prev[4], "nivcsw": cur[5] - prev[5],
            "other_threads_cpu_ms": others, "steal_ticks": st1[1] - st0[1], "iowait_ticks": st1[0] - st0[0],
        })

    @staticmethod
    def cause(ev: dict, period_ms: float) -> str:
        """What a recorded stall was, from its deltas: `preempted` (runnable, waiting for a CPU: a higher
        priority or, under normal scheduling, another task ran), `blocked` (more than the one voluntary
        switch of the period's sleep with little CPU: waiting for the GIL or in a system call),
        `page faults`, `own CPU` (the thread ran longer than a period: its own work, or interrupts,
        which this kernel charges to the running task), else `off CPU unaccounted` (neither running nor
        runnable nor blocked: the virtual CPU was not running, i.e. hypervisor steal). A stall of 10 ms
        or more that the machine's steal time (/proc/stat, 10 ms ticks) covers by half is `host steal`."""
        excess = ev["wall_ms"] - period_ms
        if excess <= 0:
            return "none (a late wake-up made up within the period)"
        if ev["steal_ticks"] * 10.0 >= 0.5 * excess and excess >= 10.0:
            return "host steal"   # /proc/stat steal (10 ms ticks) covers the stall: the vCPU was not run
        if ev["runnable_wait_ms"] >= 0.5 * excess:
            return "preempted"
        if ev["nvcsw"] > 1 and ev["on_cpu_ms"] < 0.5 * ev["wall_ms"]:
            return "blocked"
        if ev["majflt"] or ev["minflt"] > 50:
            return "page faults"
        if ev["on_cpu_ms"] >= period_ms:
            return "own CPU"
        return "off CPU unaccounted (steal / interrupts)"

    def close(self) -> None:
        """Close the /proc files it keeps open (idempotent)."""
        for fd in [self._stat_fd, self._self_fd, *self._fds.values()]:
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._stat_fd = self._self_fd = -1
        self._fds = {}

    def result(self, period_ms: float = 2.0) -> dict:
        causes: dict = {}
        for ev in self.events:
            c = ev["cause"] = self.cause(ev, period_ms)
            causes[c] = causes.get(c, 0) + 1
        return {"periods": self.periods, "stalls": self.stalls, "stall_ms": self.stall_ns * 1e-6,
                "causes_of_recorded_stalls": causes,
                "writer_backlog_max_records": self.writer_backlog_max,
                "threads": self.threads, "events": self.events}


def role_main(a: argparse.Namespace) -> int:
    """A child node: `mcu` (HIL MCU emulator in real time, playback plant) or `flood`
    (`ForeignTraffic`). Prints READY once on the bus, starts on a line on stdin, runs `--duration` s,
    prints one JSON line with its counts."""
    from device.localbus import LocalCanBus
    from device.protocol import load_contract
    from hil_sim.faults import FaultInjector, ForeignTraffic

    note = _set_fifo(a.fifo)
    nice_note = _low_priority(a.testbed_nice)
    codec = load_contract()
    if a.role == "mcu":
        from hil_sim.demo import load_hil_config, make_plant
        from hil_sim.mcu import McuEmulator
        from hil_sim.pacing import RealtimeMcu
        from hil_sim.sensor_models import SensorSuite

        hil = load_hil_config()
        bus = LocalCanBus(a.channel)
        batching = _BatchingBus(bus)
        plant, _ = make_plant("playback", hil, 87.5, hil.seed)
        mcu = McuEmulator(batching, plant, SensorSuite(hil.sensors, hil.seed), hil.mcu, FaultInjector([]),
                          contract=codec)
        probe = StallProbe(None) if a.probe else None

        def on_tick(*_args) -> None:
            batching.flush()
            if probe is not None:
                probe.after_step(0)

        rt = RealtimeMcu(plant, mcu, hil.mcu.rate_hz, on_tick=on_tick)
        _no_gc_pauses()
        print("READY", flush=True)
        sys.stdin.readline()
        rt.start(a.duration)
        rt.join(a.duration + 30)
        rt.stop()
        stopped = time.monotonic_ns()  # CLOCK_MONOTONIC: the same clock in every process
        if probe is not None:
            probe.close()
        batching.flush()
        res = {"role": "mcu", "frames_sent": mcu.stats.frames_sent, "frames_received": mcu.stats.frames_received,
               "commands_applied": mcu.stats.commands_applied,
               "commands_ignored": mcu.stats.commands_ignored, "watchdog_trips": mcu.stats.watchdog_trips,
               "achieved_hz": rt.stats.achieved_rate_hz, "missed": rt.stats.missed, "ticks": rt.stats.ticks,
               "tx_dropped": bus.tx_dropped, "error": None if rt.error is None else repr(rt.error),
               "stopped_monotonic_ns": stopped,
               "sched": note, "priority": nice_note, "autogroup": _autogroup(), "pid": os.getpid(),
               "cpu_s": _cpu_seconds(os.getpid()),
               "max_lateness_ms": round(max(rt.stats.lateness_us, default=0.0) * 1e-3, 3),
               **({"probe": probe.result(1e3 / hil.mcu.rate_hz)} if probe is not None else {})}
    else:
        bus = LocalCanBus(a.channel, receive=False)
        flood = ForeignTraffic(bus, a.flood_hz, [f.frame_id for f in codec.frames])
        _no_gc_pauses()
        print("READY", flush=True)
        sys.stdin.readline()
        flood.start()
        time.sleep(a.duration)
        flood.stop()
        res = {"role": "flood", "sent": flood.sent, "errors": flood.errors, "wall_s": flood.wall_s,
               "tx_dropped": bus.tx_dropped, "sched": note, "priority": nice_note, "autogroup": _autogroup(),
               "pid": os.getpid(), "cpu_s": _cpu_seconds(os.getpid())}
    bus.shutdown()
    print(json.dumps(res), flush=True)
    return 0


def _spawn(role: str, channel: str, duration_s: float, fifo: int, flood_hz: float = 0.0,
           nice: int = 0, probe: bool = False) -> subprocess.Popen:
    """A testbed node (`role_main`) in its own session (so its own autogroup: see `_low_priority`)."""
    cmd = [sys.executable, "-m", "bench.bus_load", "--role", role, "--channel", channel,
           "--duration", str(duration_s), "--child-fifo", str(fifo), "--flood-hz", str(flood_hz),
           "--testbed-nice", str(nice)] + (["--probe"] if probe else [])
    proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    line = proc.stdout.readline()
    if line.strip() != "READY":
        proc.kill()
        raise RuntimeError(f"bench.bus_load --role {role} did not start (got {line!r}); see its stderr")
    return proc


def _child_result(proc: subprocess.Popen, timeout_s: float) -> dict:
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"a bus_load child exited with {proc.returncode} without a result")
    return json.loads(lines[-1])


def _drain_and_stop(ctl, thread: threading.Thread, drain_s: float) -> None:
    """Let the controller take in what is still queued (until no new frame for `drain_s`, at most 30 s),
    then stop its loop and join its thread (30 s)."""
    last, quiet_since, t_stop = -1, time.perf_counter(), time.perf_counter()
    while time.perf_counter() - quiet_since < drain_s and time.perf_counter() - t_stop < 30:
        n = ctl.frames_received
        if n != last:
            last, quiet_since = n, time.perf_counter()
        time.sleep(0.02)
    ctl.request_stop()
    thread.join(30)


def _device_config(transport, out: Path, fifo: int, switch_interval_us: float | None):
    """The shipped device config on `transport`, with the shipped policy (as the config pins it); `fifo` > 0:
    the controller thread under SCHED_FIFO at that priority; optionally another GIL switch interval (us)."""
    from hil_sim.demo import _peek_device_config, load_device_config, resolve_policy
    from hil_sim.transport import device_bus_dict

    policy, _ = resolve_policy(None, _peek_device_config())
    cfg = load_device_config(device_bus_dict(transport, None), policy, out)
    if fifo > 0:
        cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, sched_fifo_priority=fifo))
    if switch_interval_us is not None:
        cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, switch_interval_us=switch_interval_us))
    return cfg


def _controller_result(ctl, cfg, summary, wall: float, logged: int, flood_sent: int, mcu_stopped_ns: int,
                       fifo: int, notes: list) -> dict:
    """The controller's side of a phase's result (the same keys whichever way the MCU and flood ran)."""
    return {
        "foreign_rejected": ctl.foreign_frames,
        "foreign_unaccounted": flood_sent - ctl.foreign_frames,
        "e2e_errors": summary.e2e_errors,
        "frames_received": summary.frames_received, "frames_logged_mcap": logged,
        "foreign_logged": ctl.foreign_frames - ctl.foreign_unlogged, "foreign_unlogged": ctl.foreign_unlogged,
        "log_dropped": summary.frames_received - ctl.foreign_unlogged - summary.frames_logged,
        "control_cycles": len(ctl.stats.compute_us),
        "control_rate_hz": len(ctl.stats.compute_us) / wall,
        "control_rate_target_hz": cfg.rate_hz,
        "timing": summary.timing.as_dict() if summary.timing else {},
        "final_state": summary.final_state, "final_reason": summary.final_reason, "faults": summary.faults,
        "faults_while_mcu_ran": sum(1 for t in ctl.safety.transitions
                                    if t.to_state.name == "FAULT" and t.t_ns < mcu_stopped_ns),
        "sched_fifo": fifo, "realtime_notes": summary.realtime_notes + notes,
        "overrun_rule": f"{cfg.safety.overrun_burst} overruns within {cfg.safety.overrun_window_s:g} s (config)",
        "transitions_t0": "the controller's first period",
        "transitions": [(round((t.t_ns - ctl._pacer.start_ns) * 1e-9, 3), t.to_state.name, t.reason)
                        for t in ctl.safety.transitions][:12],
    }


def phase_processes(name: str, duration_s: float, flood_hz: float, drain_s: float, out: Path, fifo: int = 0,
                    switch_interval_us: float | None = None, rt_writer: bool = False, probe: bool = False,
                    testbed_nice: int = 19, mcu_nice: int | None = None, fair_slice_us: float = 0.0) -> dict:
    """One phase with the MCU emulator and the flooder in their own processes on the `afo-local` bus."""
    from device.logging import open_run_logger
    from device.loop import build_controller
    from hil_sim.demo import count_mcap
    from hil_sim.transport import TransportConfig

    channel = f"busload-{uuid.uuid4().hex[:8]}"
    transport = TransportConfig(kind="local", channel=channel)
    cfg = _device_config(transport, out, fifo, switch_interval_us)
    log_path = out / f"{name}.mcap"
    logger = open_run_logger(log_path, rt_writer=rt_writer)
    ctl = build_controller(cfg, logger=logger)   # listens on the local bus before the others join
    stall_probe = StallProbe(ctl) if probe else None
    box: dict = {}
    load_before = _load()
    steal_before = _steal_s()
    # the emulated MCU and the other nodes are separate hardware: keep them off the controller's CPU
    # (under FIFO one and two priorities below the loop; either way their own session at low nice)
    mcu_proc = _spawn("mcu", channel, duration_s, fifo - 1 if fifo > 0 else 0,
                      nice=testbed_nice if mcu_nice is None else mcu_nice, probe=probe)
    flood_proc = _spawn("flood", channel, duration_s, fifo - 2 if fifo > 2 else (1 if fifo > 0 else 0), flood_hz,
                        nice=testbed_nice) if flood_hz > 0 else None

    hook = stall_probe.after_step if stall_probe is not None else None
    if fair_slice_us and fifo <= 0:
        inner = hook

        def hook(deadline_ns: int) -> None:   # noqa: F811 - once, in the loop thread, then the probe
            nonlocal hook_state
            if hook_state is None:
                hook_state = set_fair_slice(fair_slice_us)
            if inner is not None:
                inner(deadline_ns)
    hook_state = None

    def controller() -> None:
        box["summary"] = ctl.run(after_step=hook)

    # Under FIFO this (main) thread runs at the loop's priority while the loop runs: it shares the loop's
    # GIL, and a normal-priority thread that holds the GIL and is preempted (here by the MCU process,
    # FIFO 9, that its "go" wakes) stalls the FIFO loop for as long (priority inversion; measured with
    # --probe: a 2.9 ms late period 0.2 s into every FIFO run, 16 GIL waits, 0.13 ms of this thread's CPU).
    main_sched = _main_thread_fifo(fifo)
    th = threading.Thread(target=controller, name="device-loop", daemon=True)
    t0 = time.perf_counter()
    th.start()
    time.sleep(0.2)  # the loop's first periods read the newcomers' HELLO records
    for p in (mcu_proc, flood_proc):
        if p is not None:
            p.stdin.write("go\n")
            p.stdin.flush()
    mcu = _child_result(mcu_proc, duration_s + 60)
    flood = _child_result(flood_proc, 60) if flood_proc is not None else None
    mcu_stopped_ns = mcu["stopped_monotonic_ns"]  # faults after this are the end of the phase (no MCU), not load
    _drain_and_stop(ctl, th, drain_s)
    if main_sched is not None:
        main_sched.restore()   # the rest (closing the log, reading it back) is not real time
    if stall_probe is not None and not th.is_alive():
        stall_probe.close()
    stuck = th.is_alive()
    wall = time.perf_counter() - t0
    load_after = _load()
    writer_cpu_s = _cpu_seconds(logger.writer_pid)
    steal_after = _steal_s()
    # frames that reached the controller's socket after its loop stopped (not lost: never read)
    queued_at_stop = 0 if stuck else len(ctl.bus.drain(10**9))
    summary = ctl.finish(close_logger=False)
    log_stats = logger.close(timeout=300)  # a loaded machine can leave the writer far behind: let it finish
    ctl.bus.shutdown()
    try:
        logged, log_error = count_mcap(log_path).get("/can/rx", 0), None
    except Exception as exc:  # noqa: BLE001 - reported in the result, not a crash of the bench
        logged, log_error = -1, f"{type(exc).__name__}: {exc}"
    own_received = summary.frames_received - ctl.foreign_frames
    flood_sent = flood["sent"] if flood else 0
    return {
        "phase": name, "mode": "processes (afo-local bus)", "duration_s": duration_s, "wall_s": wall,
        "controller_thread_stuck": stuck, "queued_at_stop": queued_at_stop, "log_read_error": log_error,
        "loop_fair_slice": hook_state,
        "testbed_priority": {"mcu": mcu.get("priority"), "flood": (flood or {}).get("priority"),
                             "controller_autogroup": _autogroup(), "mcu_autogroup": mcu.get("autogroup")},
        "log_writer": {"dropped": getattr(log_stats, "dropped", None),
                       "cpu_s_during_phase": writer_cpu_s,
                       "writer_failed": getattr(log_stats, "writer_failed", None),
                       "pipe_full": getattr(log_stats, "pipe_full", None),
                       "spill_max_bytes": getattr(log_stats, "spill_max", None)},
        "load_avg_1min_before_after": [load_before[:1], load_after[:1]],
        "steal_s_during_phase": None if None in (steal_before, steal_after) else round(steal_after - steal_before, 2),
        "flood_hz_target": flood_hz,
        "flood_sent": flood_sent,
        "flood_hz_achieved": (flood_sent / flood["wall_s"]) if flood and flood["wall_s"] else 0.0,
        "flood_tx_dropped": flood["tx_dropped"] if flood else 0,
        "bus_frames_per_s": (flood_sent + mcu["frames_sent"]) / duration_s,
        "mcu": mcu, "flood": flood,
        "mcu_frames_sent": mcu["frames_sent"],
        "mcu_achieved_hz": mcu["achieved_hz"], "mcu_missed": mcu["missed"],
        "own_frames_received": own_received,
        "own_frames_lost": mcu["frames_sent"] - own_received - queued_at_stop,
        **_controller_result(ctl, cfg, summary, wall, logged, flood_sent, mcu_stopped_ns, fifo, []),
        **({"probe": stall_probe.result(1e3 / cfg.rate_hz)} if stall_probe is not None else {}),
    }


def phase(name: str, duration_s: float, flood_hz: float, drain_s: float, out: Path, fifo: int = 0,
          switch_interval_us: float | None = None) -> dict:
    from device.logging import open_run_logger
    from device.loop import build_controller
    from device.protocol import load_contract
    from hil_sim.demo import (
        count_mcap,
        load_hil_config,
        make_plant,
    )
    from hil_sim.faults import FaultInjector, ForeignTraffic
    from hil_sim.mcu import McuEmulator
    from hil_sim.pacing import RealtimeMcu
    from hil_sim.sensor_models import SensorSuite
    from hil_sim.transport import open_bus

    hil = load_hil_config()
    codec = load_contract()
    transport = dataclasses.replace(hil.bus, channel=f"busload-{uuid.uuid4().hex[:8]}")
    sim_bus = open_bus(transport, None)
    flood_bus = open_bus(transport, None)
    plant, _ = make_plant("playback", hil, 87.5, hil.seed)
    mcu = McuEmulator(sim_bus, plant, SensorSuite(hil.sensors, hil.seed), hil.mcu, FaultInjector([]), contract=codec)
    cfg = _device_config(transport, out, fifo, switch_interval_us)
    log_path = out / f"{name}.mcap"
    logger = open_run_logger(log_path)
    ctl = build_controller(cfg, logger=logger)
    flood = ForeignTraffic(flood_bus, flood_hz, [f.frame_id for f in codec.frames]) if flood_hz > 0 else None
    rt = RealtimeMcu(plant, mcu, hil.mcu.rate_hz)
    box: dict = {}

    def controller() -> None:
        box["summary"] = ctl.run()

    th = threading.Thread(target=controller, name="device-loop", daemon=True)
    t0 = time.perf_counter()
    rt.start(duration_s)
    if flood is not None:
        flood.start()
    th.start()
    notes = []
    if fifo > 0:  # the emulated MCU and the other nodes are separate hardware: keep them off the load too
        from device.timing import set_thread_fifo

        for thread, prio in ((rt._thread, fifo - 1), (getattr(flood, "_thread", None), fifo - 2)):
            if thread is not None and thread.native_id is not None:
                notes.append(set_thread_fifo(thread.native_id, max(prio, 1)))
    time.sleep(duration_s)
    if flood is not None:
        flood.stop()
    rt.join(5)
    rt.stop()
    mcu_stopped_ns = time.monotonic_ns()  # faults after this are the end of the phase (no MCU), not load
    # the MCU and the flood are quiet: let the controller take in what is still queued, then stop it
    _drain_and_stop(ctl, th, drain_s)
    wall = time.perf_counter() - t0
    summary = ctl.finish()
    ctl.bus.shutdown()
    sim_bus.shutdown()
    flood_bus.shutdown()
    logged = count_mcap(log_path).get("/can/rx", 0)
    own_received = summary.frames_received - ctl.foreign_frames
    return {
        "phase": name, "mode": "in-process (virtual bus)", "duration_s": duration_s, "wall_s": wall,
        "flood_hz_target": flood_hz,
        "flood_sent": flood.sent if flood else 0,
        "flood_hz_achieved": (flood.sent / flood.wall_s) if flood and flood.wall_s else 0.0,
        "bus_frames_per_s": ((flood.sent if flood else 0) + mcu.stats.frames_sent) / duration_s,
        "mcu_frames_sent": mcu.stats.frames_sent,
        "mcu_achieved_hz": rt.stats.achieved_rate_hz, "mcu_missed": rt.stats.missed,
        "own_frames_received": own_received,
        "own_frames_lost": mcu.stats.frames_sent - own_received,
        **_controller_result(ctl, cfg, summary, wall, logged, flood.sent if flood else 0, mcu_stopped_ns,
                             fifo, notes),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bus_load", description=__doc__.split("\n")[0])
    ap.add_argument("--flood-hz", type=float, default=5000.0, help="foreign frames per second")
    ap.add_argument("--duration", type=float, default=60.0, help="flood phase, s")
    ap.add_argument("--baseline", type=float, default=20.0, help="baseline phase without the flood, s (0: skip)")
    ap.add_argument("--drain-s", type=float, default=0.3,
                    help="after the MCU stops, the controller runs until no frame arrived for this long")
    ap.add_argument("--out", default=None, help="keep the MCAP logs here")
    ap.add_argument("--sched-fifo", type=int, default=0,
                    help="SCHED_FIFO priority of the controller thread (MCU emulator: one less, flood: two less); "
                         "0: the shipped config (normal scheduling)")
    ap.add_argument("--switch-interval-us", type=float, default=None,
                    help="realtime.switch_interval_us (GIL hand-over) instead of the shipped config's")
    ap.add_argument("--rt-writer", action="store_true",
                    help="log writer process one SCHED_FIFO priority below the loop (McapLogger(rt_writer=True))")
    ap.add_argument("--testbed-nice", type=int, default=19,
                    help="the MCU emulator and flooder processes: their own session (autogroup) at this nice and "
                         "process nice (they stand for other hardware; 0: unchanged)")
    ap.add_argument("--mcu-nice", type=int, default=None,
                    help="the MCU emulator's nice instead of --testbed-nice (its own session either way)")
    ap.add_argument("--fair-slice-us", type=float, default=0.0,
                    help="experiment, normal scheduling only: the loop thread's EEVDF slice (sched_setattr), us")
    ap.add_argument("--probe", action="store_true",
                    help="record what the loop thread and the machine did in every stalled period (StallProbe)")
    ap.add_argument("--in-process", action="store_true",
                    help="the earlier set-up: MCU and flood as threads of this process on a virtual bus")
    ap.add_argument("--role", choices=("mcu", "flood"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--channel", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-fifo", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role is not None:
        a.fifo = a.child_fifo
        return role_main(a)
    if a.in_process:
        run_phase = phase
    else:
        def run_phase(*args):
            return phase_processes(*args, rt_writer=a.rt_writer, probe=a.probe, testbed_nice=a.testbed_nice,
                                   mcu_nice=a.mcu_nice, fair_slice_us=a.fair_slice_us)
    with tempfile.TemporaryDirectory() as td:
        out = Path(a.out) if a.out else Path(td)
        out.mkdir(parents=True, exist_ok=True)
        phases = []
        if a.baseline > 0:
            phases.append(run_phase("baseline", a.baseline, 0.0, a.drain_s, out, a.sched_fifo, a.switch_interval_us))
            print(f"bus_load: baseline: {json.dumps(phases[-1])}", file=sys.stderr, flush=True)
        phases.append(run_phase("flood", a.duration, a.flood_hz, a.drain_s, out, a.sched_fifo, a.switch_interval_us))
    fl = phases[-1]
    res = {"bench": "bus_load", "flood_hz": a.flood_hz, "duration_s": a.duration, "sched_fifo": a.sched_fifo,
           "rt_writer": a.rt_writer,
           "mode": "in-process (virtual bus)" if a.in_process else "processes (afo-local bus)",
           "phases": phases,
           "ok": {"bus_ge_4000_fps_for_60s": fl["flood_hz_achieved"] >= 4000 and a.duration >= 60,
                  "no_own_frames_lost": fl["own_frames_lost"] == 0,
                  "rate_kept_within_2pct": fl["control_rate_hz"] >= 0.98 * fl["control_rate_target_hz"],
                  "no_fault": fl["faults_while_mcu_ran"] == 0,
                  "all_foreign_rejected": fl["foreign_unaccounted"] == 0 and fl["e2e_errors"] == 0,
                  "every_own_frame_logged": fl["log_dropped"] == 0
                  and fl["frames_logged_mcap"] == fl["frames_received"] - fl["foreign_unlogged"]}}
    print(json.dumps(res))
    return 0 if all(res["ok"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
