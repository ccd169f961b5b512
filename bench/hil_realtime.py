"""Real-time HIL benchmark: the MCU emulator on wall-clock deadlines and the real device controller
free-running (its own paced `run()` in another thread), over a python-can virtual bus.

For each rate (500 Hz and 1 kHz; MCU rate = control rate) it runs DURATION seconds and reports the
achieved rates, deadline misses on both sides and the end-to-end latency distribution (last sensor
frame of a sample sent by the MCU -> the ACT_COMMAND computed from it on the bus).
`--transport remote` puts the simulator in a second process (`afo-hil serve --bus remote`, loopback
python-can-remote) instead of a second thread.

    python -m bench.hil_realtime            # 60 s per rate
    python -m bench.hil_realtime --quick    # 5 s per rate

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import threading
import time

import numpy as np


def _pct(values, scale: float = 1.0) -> dict:
    if len(values) == 0:
        return {"n": 0}
    a = np.asarray(values, dtype=float) * scale
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"n": int(a.size), "p50": round(float(p50), 1), "p99": round(float(p99), 1),
            "p999": round(float(p999), 1), "max": round(float(a.max()), 1)}


def run_rate(rate_hz: float, duration_s: float, fifo: int = 0) -> dict:
    import can

    from device.loop import build_controller
    from device.protocol import load_contract
    from hil_sim.demo import (
        RulePolicy,
        _peek_device_config,
        load_device_config,
        load_hil_config,
        resolve_policy,
    )
    from hil_sim.faults import FaultInjector
    from hil_sim.mcu import McuEmulator
    from hil_sim.pacing import RealtimeMcu
    from hil_sim.plant import ReferencePlaybackPlant
    from hil_sim.sensor_models import SensorSuite

    hil = load_hil_config()
    channel = f"bench-rt-{int(rate_hz)}"
    policy_path, policy_desc = resolve_policy(None, _peek_device_config())
    cfg = load_device_config({"interface": "virtual", "channel": channel}, policy_path, _peek_device_config().logging.dir)
    cfg = dataclasses.replace(cfg, rate_hz=rate_hz, sensors=dataclasses.replace(cfg.sensors, mcu_rate_hz=rate_hz))
    if fifo > 0:  # the controller thread under SCHED_FIFO (its config's realtime measure)
        cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, sched_fifo_priority=fifo))
    plant = ReferencePlaybackPlant(dataclasses.replace(hil.playback, dt=min(hil.playback.dt, 0.5 / rate_hz)))
    sim_bus = can.Bus(interface="virtual", channel=channel)
    mcu = McuEmulator(sim_bus, plant, SensorSuite(hil.sensors, hil.seed), dataclasses.replace(hil.mcu, rate_hz=rate_hz),
                      FaultInjector(), contract=load_contract())
    ctl = build_controller(cfg, policy=RulePolicy() if policy_path is None else None)
    rt = RealtimeMcu(plant, mcu, rate_hz)
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("summary", ctl.run(duration_s=duration_s)), name="device")
    rt.start(duration_s + cfg.safety.fade_out_s + 0.3)
    notes = []
    if fifo > 0 and rt._thread is not None and rt._thread.native_id is not None:
        from device.timing import set_thread_fifo  # the emulated MCU is separate hardware: off the load too

        notes.append(set_thread_fifo(rt._thread.native_id, max(fifo - 1, 1)))
    th.start()
    th.join()
    rt.stop()
    ctl.bus.shutdown()
    sim_bus.shutdown()
    s = out["summary"]
    timing = s.timing.as_dict() if s.timing else {}
    running = [t for t in ctl.safety.transitions if t.to_state.name == "FAULT"]
    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "policy": policy_desc,
        "mcu": {"ticks": rt.stats.ticks, "achieved_hz": round(rt.stats.achieved_rate_hz, 2),
                "missed_deadlines": rt.stats.missed, "lateness_us": _pct(rt.stats.lateness_us),
                "tick_compute_us": _pct(rt.stats.compute_us)},
        "device": {"cycles": timing.get("cycles"),
                   "achieved_hz": round(timing.get("cycles", 0) / (duration_s + cfg.safety.fade_out_s), 2),
                   "missed_deadlines": timing.get("missed_deadlines"), "overruns": timing.get("overruns"),
                   "period_error_us": timing.get("period_error_us"), "compute_us": timing.get("compute_us"),
                   "final_state": s.final_state, "faults": [t.reason for t in running][:3],
                   "sched_fifo": fifo, "realtime_notes": list(s.realtime_notes) + notes,
                   "overrun_rule": f"{cfg.safety.overrun_burst} overruns within {cfg.safety.overrun_window_s:g} s"},
        "frames": {"mcu_sent": mcu.stats.frames_sent, "device_received": s.frames_received,
                   "device_sent": s.frames_sent, "mcu_received": mcu.stats.frames_received,
                   "e2e_errors": s.e2e_errors},
        "latency_us": _pct(mcu.latencies_ns, 1e-3),
        "latency_mcu_poll_us": _pct(mcu.poll_latencies_ns, 1e-3),
    }


def run_rate_remote(rate_hz: float, duration_s: float) -> dict:
    """Simulator in a child process over python-can-remote on 127.0.0.1; device controller here."""
    import subprocess
    import sys

    from device.loop import build_controller
    from hil_sim.demo import RulePolicy, _peek_device_config, load_device_config, resolve_policy

    base = _peek_device_config()
    policy_path, policy_desc = resolve_policy(None, base)
    serve_s = duration_s + base.safety.fade_out_s + 8.0
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "--bus", "remote", "--plant", "playback",
                             "--rate", str(rate_hz), "--duration", str(serve_s)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        bus = json.loads(proc.stdout.readline())["device_bus"]
        cfg = load_device_config(bus, policy_path, base.logging.dir)
        cfg = dataclasses.replace(cfg, rate_hz=rate_hz, sensors=dataclasses.replace(cfg.sensors, mcu_rate_hz=rate_hz))
        ctl = build_controller(cfg, policy=RulePolicy() if policy_path is None else None)
        s = ctl.run(duration_s=duration_s)
        ctl.bus.shutdown()
        out, _ = proc.communicate(timeout=serve_s + 30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    mcu = json.loads(out.strip().splitlines()[-1])
    timing = s.timing.as_dict() if s.timing else {}
    return {
        "rate_hz": rate_hz, "duration_s": duration_s, "transport": "remote", "policy": policy_desc,
        "mcu": {"ticks": mcu["ticks"], "achieved_hz": round(mcu["achieved_hz"], 2),
                "missed_deadlines": mcu["missed"], "lateness_us": mcu["lateness_us"]},
        "device": {"cycles": timing.get("cycles"),
                   "achieved_hz": round(timing.get("cycles", 0) / (duration_s + cfg.safety.fade_out_s), 2),
                   "missed_deadlines": timing.get("missed_deadlines"), "overruns": timing.get("overruns"),
                   "period_error_us": timing.get("period_error_us"), "compute_us": timing.get("compute_us"),
                   "final_state": s.final_state, "faults": [s.final_reason] if s.faults else []},
        "frames": {"mcu_sent": mcu["mcu"]["frames_sent"], "device_received": s.frames_received,
                   "device_sent": s.frames_sent, "mcu_received": mcu["mcu"]["frames_received"],
                   "e2e_errors": s.e2e_errors},
        "latency_us": {k: (round(v, 1) if isinstance(v, float) else v) for k, v in mcu["latency_us"].items()},
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.hil_realtime", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 s per rate instead of 60 s")
    ap.add_argument("--duration", type=float, default=None, help="seconds per rate (overrides --quick)")
    ap.add_argument("--rates", default="500,1000", help="comma-separated rates in Hz")
    ap.add_argument("--transport", choices=("thread", "remote"), default="thread",
                    help="simulator in a second thread (virtual bus) or a second process (python-can-remote)")
    ap.add_argument("--sched-fifo", type=int, default=0,
                    help="SCHED_FIFO priority of the controller thread (the MCU emulator thread: one less); "
                         "0: the shipped config (normal scheduling); thread transport only")
    args = ap.parse_args(argv)
    duration = args.duration or (5.0 if args.quick else 60.0)
    from tqdm import tqdm

    results = []
    t0 = time.time()
    for rate in tqdm([float(r) for r in args.rates.split(",")], desc="hil_realtime", unit="rate"):
        r = run_rate(rate, duration, args.sched_fifo) if args.transport == "thread" else run_rate_remote(rate, duration)
        results.append(r)
        print(f"{rate:6.0f} Hz: MCU {r['mcu']['achieved_hz']} Hz ({r['mcu']['missed_deadlines']} missed), "
              f"device {r['device']['achieved_hz']} Hz ({r['device']['missed_deadlines']} missed, "
              f"{r['device']['overruns']} overruns), latency p50 {r['latency_us'].get('p50')} "
              f"p99 {r['latency_us'].get('p99')} max {r['latency_us'].get('max')} us", flush=True)
    print(json.dumps({"bench": "hil_realtime", "transport": args.transport, "sched_fifo": args.sched_fifo,
                      "machine": platform.platform(), "python": platform.python_version(),
                      "duration_s_per_rate": duration, "wall_s": round(time.time() - t0, 1), "results": results}))


if __name__ == "__main__":
    main()
