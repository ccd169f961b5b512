"""Benchmark: cost of MCAP logging seen by a 1 kHz control loop, and the writer's throughput.

Run: ``.venv/bin/python -m bench.mcap_log [--seconds S] [--rate HZ] [--per-cycle N]``. In one process,
side by side (alternating 0.5 s segments): a deadline loop (sleep to an absolute deadline) without
logging, and the same loop logging N realistic messages per cycle with ``log()`` (the writer keeps
running through the quiet segments, as it would). Reports the loop's wake-up lateness (µs) in both, the
per-call latency of ``log()`` (µs), drops, and then the writer's drain throughput (messages/s) and
bytes per message.

Then the control thread's cost of the per-period record the device loop hands over
(``log_cycle``, one period's events as `device.loop` builds them: 5 received frames, a sample, the
observation, the action, a sent frame, the timing): ``log_cycle_us`` called at once (as a lockstep driver
does), and ``paced_log_cycle_us`` + ``paced_window_us`` as the paced loop calls them (``log_cycle``
inside the step, ``write_window`` in the slack after it). Both runs sleep to a deadline between calls,
so the caches are as cold as in the loop. Runs against whichever `device.logging` is on the path (the
"before" figures in BENCHMARKS.md: the same file run with ``PYTHONPATH`` on a checkout of the old
writer). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from device.logging import McapLogger, read_log


def _msgs(cycle: int, t: int) -> list[tuple[str, dict]]:
    rx = [("/can/rx", {"t_mono": t, "id": fid, "data": "f113013901000000", "ok": True, "error": None})
          for fid in (0x101, 0x102, 0x103, 0x104)]
    return rx + [
        ("/sensors", {"t_mono": t, "sample_id": cycle & 4095, "orthosis_angle": 0.12, "cable_force": 40.0,
                      "cuff_fx": 1.0, "cuff_fy": 2.0, "cuff_mz": 0.1, "grf_r_heel": 300.0, "grf_r_fore": 100.0}),
        ("/observation", {"t_mono": t, "sample_id": cycle & 4095, "values": [0.1] * 8,
                          "names": ["a", "b", "c", "d", "e", "f", "g", "h"]}),
        ("/action", {"t_mono": t, "sample_id": cycle & 4095, "raw": 0.3, "command": 0.3}),
        ("/can/tx", {"t_mono": t, "id": 0x90, "data": "0011223344556677"}),
        ("/timing", {"t_mono": t, "cycle": cycle, "period_error_us": 5.0, "compute_us": 30.0, "overrun": False}),
    ]


def _events(cycle: int, t: int) -> list[tuple]:
    """One period's compact record (`device.logging.cycle`), with the types the device loop uses."""
    ev: list[tuple] = [("/can/rx", fid, bytearray(b"\xf1\x13\x01\x39\x01\x00\x00\x00"), None)
                       for fid in (0x101, 0x102, 0x103, 0x104, 0x105)]
    si = {k: 0.1 * j for j, k in enumerate(("orthosis_angle", "cable_force", "cuff_fx", "cuff_fy", "cuff_mz",
                                             "grf_r_heel", "grf_r_fore", "grf_r_total", "grf_l_total"))}
    ev.append(("/sensors", t, cycle & 4095, si))
    ev.append(("/observation", cycle & 4095, [0.1 * i for i in range(8)], tuple(0.2 * i for i in range(8))))
    ev.append(("/action", cycle & 4095, 0.3, 0.3, 1, "RUNNING", True))
    ev.append(("/can/tx", 0x90, b"\x00" * 8, None))
    ev.append(("/timing", cycle, 5.0, 30.0, False))
    return ev


def _cycle_loop(seconds: float, rate: float, logger, paced: bool) -> tuple[list, list]:
    """The per-period record: `log_cycle` (timed) and, paced, `write_window` after it (timed)."""
    period = int(1e9 / rate)
    calls: list[float] = []
    windows: list[float] = []
    deadline = time.monotonic_ns() + period
    end = deadline + int(seconds * 1e9)
    cycle = 0
    clock = time.perf_counter_ns
    while deadline < end:
        dt = deadline - time.monotonic_ns()
        if dt > 0:
            time.sleep(dt * 1e-9)
        now = time.monotonic_ns()
        ev = _events(cycle, now)
        t0 = clock()
        logger.log_cycle(now, ev)
        t1 = clock()
        calls.append((t1 - t0) * 1e-3)
        if paced:
            logger.write_window(deadline + period - 350_000)
            windows.append((clock() - t1) * 1e-3)
        cycle += 1
        deadline += period
    if paced:
        logger.write_window(None)
    return calls, windows


def _pct(a: list[float]) -> dict[str, float]:
    x = np.asarray(a, dtype=float)
    return {"p50": round(float(np.percentile(x, 50)), 2), "p99": round(float(np.percentile(x, 99)), 2),
            "p999": round(float(np.percentile(x, 99.9)), 2), "max": round(float(x.max()), 2)}


def _loop(seconds: float, rate: float, per_cycle: int, logger: McapLogger | None) -> tuple[list, list]:
    period = int(1e9 / rate)
    late: list[float] = []
    calls: list[float] = []
    deadline = time.monotonic_ns() + period
    end = deadline + int(seconds * 1e9)
    cycle = 0
    while deadline < end:
        dt = deadline - time.monotonic_ns()
        if dt > 0:
            time.sleep(dt * 1e-9)
        now = time.monotonic_ns()
        late.append((now - deadline) * 1e-3)
        if logger is not None:
            for topic, msg in _msgs(cycle, now)[:per_cycle]:
                t0 = time.perf_counter_ns()
                logger.log(topic, now, msg)
                calls.append((time.perf_counter_ns() - t0) * 1e-3)
        cycle += 1
        deadline += period
    return late, calls


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="total duration of each loop variant, s")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    ap.add_argument("--per-cycle", type=int, default=9, help="messages logged per cycle (max 9)")
    ap.add_argument("--drain", type=int, default=50000, help="messages for the throughput test")
    ap.add_argument("--switch-interval", type=float, default=None,
                    help="sys.setswitchinterval (s) for the run; default: leave Python's (5 ms)")
    args = ap.parse_args(argv)
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "loop.mcap")
        lg = McapLogger(path)
        base_late: list[float] = []
        log_late: list[float] = []
        calls: list[float] = []
        # alternate 0.5 s segments so both variants see the same background load
        for _ in range(max(1, round(args.seconds / 0.5))):
            base_late += _loop(0.5, args.rate, args.per_cycle, None)[0]
            late, c = _loop(0.5, args.rate, args.per_cycle, lg)
            log_late += late
            calls += c
        st = lg.close()
        read_back = sum(1 for _ in read_log(path))

        # throughput: enqueue a burst, time until the writer has written it all
        path2 = os.path.join(tmp, "drain.mcap")
        lg2 = McapLogger(path2, queue_size=args.drain + 1)
        burst = [m for c in range(args.drain // 9 + 1) for m in _msgs(c, c + 1)][: args.drain]
        t0 = time.perf_counter()
        for topic, msg in burst:
            lg2.log(topic, msg["t_mono"], msg)
        lg2.flush(timeout=600)
        drain_s = time.perf_counter() - t0
        st2 = lg2.close()
        size = os.path.getsize(path2)

        # the per-period record, at once and paced (alternating segments, one logger each)
        path3, path4 = os.path.join(tmp, "cycle.mcap"), os.path.join(tmp, "paced.mcap")
        lg3, lg4 = McapLogger(path3), McapLogger(path4)
        direct: list[float] = []
        paced: list[float] = []
        window: list[float] = []
        for _ in range(max(1, round(args.seconds / 0.5))):
            direct += _cycle_loop(0.5, args.rate, lg3, False)[0]
            c, w = _cycle_loop(0.5, args.rate, lg4, True)
            paced += c
            window += w
        st3, st4 = lg3.close(), lg4.close()
        cycle_read = [sum(1 for _ in read_log(p)) for p in (path3, path4)]

    out = {
        "bench": "mcap_log",
        "rate_hz": args.rate,
        "seconds_per_variant": args.seconds,
        "messages_per_cycle": args.per_cycle,
        "lateness_us_no_logging": _pct(base_late),
        "lateness_us_with_logging": _pct(log_late),
        "ratio_p99_lateness_with_vs_without": round(
            float(np.percentile(log_late, 99)) / max(float(np.percentile(base_late, 99)), 1e-9), 3),
        "log_call_us": _pct(calls),
        "messages_logged": sum(st.written.values()),
        "messages_read_back": read_back,
        "dropped": sum(st.dropped.values()),
        "chunks": st.chunks,
        "writer_throughput_msgs_per_s": round(sum(st2.written.values()) / drain_s),
        "bytes_per_message": round(size / max(1, sum(st2.written.values())), 1),
        "log_cycle_us": _pct(direct),
        "paced_log_cycle_us": _pct(paced),
        "paced_window_us": _pct(window),
        "cycle_records": len(direct) + len(paced),
        "cycle_messages_written": sum(st3.written.values()) + sum(st4.written.values()),
        "cycle_messages_read_back": sum(cycle_read),
        "cycle_dropped": sum(st3.dropped.values()) + sum(st4.dropped.values()),
        "logger_module": McapLogger.__module__ + " @ " + os.path.dirname(sys.modules[McapLogger.__module__].__file__),
        "loadavg_1m": os.getloadavg()[0],
        "switch_interval_s": sys.getswitchinterval(),
        "cpu_count": os.cpu_count(),
    }
    print(f"lateness no log  {out['lateness_us_no_logging']}")
    print(f"lateness logging {out['lateness_us_with_logging']}")
    print(f"log() call us    {out['log_call_us']}")
    print(f"writer {out['writer_throughput_msgs_per_s']} msg/s, {out['bytes_per_message']} B/msg")
    print(f"log_cycle us     {out['log_cycle_us']}")
    print(f"paced log_cycle  {out['paced_log_cycle_us']}  + write_window {out['paced_window_us']}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
