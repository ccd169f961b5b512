"""Benchmark: time to calibrate from a 10-minute, 1 kHz device log (goal <= 5 s).

Generates the log first (not timed): a synthetic walk with quiet standing, missed steps, noise and a
push-off command every cycle, written as the device logger writes (uncompressed 64 KiB MCAP chunks).
Then times ``calibrate_logs`` end to end (read + fit), its parts, and, side by side, the mcap
library's generic per-message reader on the same file (what the indexed fast path replaces).

``calibrate_s`` is wall time (best of the repeats); ``calibrate_cpu_s`` the process CPU time of that
run (single-threaded work, so on an idle core wall ~ CPU; on a loaded machine compare CPU time and
see ``load_avg``).

Run: ``python -m bench.calibration [--minutes 10] [--repeats 3]``. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path


def _generic_read_s(path: Path) -> float:
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    n = 0
    with open(path, "rb") as f:
        for _s, _c, msg in make_reader(f).iter_messages(topics=["/sensors", "/action"]):
            json.loads(msg.data)
            n += 1
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-generic", action="store_true", help="do not time the generic mcap reader")
    args = ap.parse_args(argv)

    from calibration.log_reader import read_trial
    from calibration.pipeline import CalibrationOptions, calibrate_logs, calibrate_trials
    from calibration.synthetic import SyntheticTrialConfig, write_synthetic_log

    cfg = SyntheticTrialConfig(duration_s=args.minutes * 60.0, seed=42, standing_s=5.0, missed_steps=5)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "walk_10min.mcap"
        t0 = time.perf_counter()
        write_synthetic_log(log, cfg, compression="none", chunk_size=64 * 1024)
        gen_s = time.perf_counter() - t0
        opts = CalibrationOptions()
        totals, cpus, reads, fits = [], [], [], []
        result = None
        load_before = os.getloadavg()[0]
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            c0 = time.process_time()
            result = calibrate_logs([log], opts)
            totals.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            t0 = time.perf_counter()
            trial = read_trial(log)
            reads.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            calibrate_trials([trial], opts)
            fits.append(time.perf_counter() - t0)
        generic = None if args.skip_generic else _generic_read_s(log)
        size_mb = log.stat().st_size / 1e6
    cal = result.calibration
    best = min(totals)
    out = {
        "bench": "calibration",
        "log_minutes": args.minutes,
        "sensor_samples": int(result.trials[0].t.size),
        "log_mb": round(size_mb, 1),
        "gait_cycles": result.n_cycles,
        "calibrate_s": round(best, 3),
        "calibrate_s_all": [round(x, 3) for x in totals],
        "calibrate_cpu_s": round(cpus[totals.index(best)], 3),
        "calibrate_cpu_s_min": round(min(cpus), 3),
        "read_s": round(min(reads), 3),
        "fit_s": round(min(fits), 3),
        "goal_s": 5.0,
        "ratio_to_goal": round(best / 5.0, 3),
        "generic_mcap_read_s": None if generic is None else round(generic, 3),
        "read_speedup_vs_generic": None if generic is None else round(generic / min(reads), 1),
        "generate_s": round(gen_s, 1),
        "delay_ms": round(cal.actuator.delay_s * 1e3, 2),
        "delay_true_ms": cfg.delay_s * 1e3,
        "angle_scale": round(cal.channel("ankle_angle_r").scale, 4),
        "angle_scale_true": cfg.angle_scale,
        "load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    print(f"calibrated a {args.minutes:g}-minute log in {best:.2f} s wall, {out['calibrate_cpu_s']:.2f} s CPU "
          f"(read {min(reads):.2f} s, fit {min(fits):.2f} s; load average {out['load_avg']})")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
