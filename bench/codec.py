"""Benchmark: CAN codec (decode + E2E check, encode + E2E) vs cantools decode of the same frames; and the
loop's compiled receive path (`device.rx_kernel`: decode + E2E + alive counter + sample assembly + SI in
C, one ctypes call per batch) on the same frames, in one call and in batches of 5 (a period's drain).

Run: ``.venv/bin/python -m bench.codec [--frames N] [--repeats R]``. Prints a human summary and, as
its last line, one JSON object. Times are µs per frame, best (min) and median of R timed passes over
the same N random valid frames of every id of the contract, in one process, side by side.
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import statistics
import time

from device.protocol import DEFAULT_DBC, load_contract


def _frames(db, n: int, seed: int) -> list[tuple[str, int, dict, int, int, bytes]]:
    rng = random.Random(seed)
    out = []
    specs = db.frames
    for i in range(n):
        spec = specs[i % len(specs)]
        codes = {s.name: rng.randint(*s.encode_limits) for s in spec.payload}
        counter, sid = rng.randrange(16), rng.randrange(4096)
        data = db.encode_raw(spec.name, codes, counter, sid)
        si = db.decode(spec.frame_id, data).signals
        out.append((spec.name, spec.frame_id, si, counter, sid, data))
    return out


def _time_pass(fn, repeats: int, n: int) -> dict[str, float]:
    passes = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        passes.append((time.perf_counter_ns() - t0) / n / 1000.0)
    return {"min_us": round(min(passes), 4), "median_us": round(statistics.median(passes), 4)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=900, help="frames per timed pass (all ids, round robin)")
    ap.add_argument("--repeats", type=int, default=151, help="timed passes per variant (short passes: fewer preemptions)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)

    db = load_contract()
    frames = _frames(db, args.frames, args.seed)
    pairs = [(fid, data) for _, fid, _, _, _, data in frames]
    enc_args = [(name, si, c, s) for name, _, si, c, s, _ in frames]
    enc_ids = [f for f in frames if f[0] == "ENCODER"]
    enc_pairs = [(fid, data) for _, fid, _, _, _, data in enc_ids]
    n, n_enc = len(pairs), len(enc_pairs)
    decode, encode = db.decode, db.encode

    def empty_loop():
        for _fid, _data in pairs:
            pass

    def ours_decode():
        for fid, data in pairs:
            decode(fid, data)

    def ours_decode_encoder_only():
        for fid, data in enc_pairs:
            decode(fid, data)

    def ours_encode():
        for name, si, c, s in enc_args:
            encode(name, si, c, s)

    results = {
        "loop_overhead": _time_pass(empty_loop, args.repeats, n),
        "ours_decode_e2e": _time_pass(ours_decode, args.repeats, n),
        "ours_decode_e2e_encoder_frame": _time_pass(ours_decode_encoder_only, args.repeats, n_enc),
        "ours_encode_e2e": _time_pass(ours_encode, args.repeats, n),
    }
    try:  # the loop's compiled receive path: decode + E2E + counter + sample assembly + SI, per frame
        import struct

        from device import rx_kernel
        from device.calibration import Calibration
        from device.config import SensorConfig
        from device.observation import sensor_model_for

        if rx_kernel.available():
            model = sensor_model_for(SensorConfig(), Calibration(body_weight_n=700.0))
            kern = rx_kernel.RxKernel(db, model, SensorConfig().required_frames, n)
            ids_all = struct.pack(f"<{n}H", *[fid for fid, _ in pairs])
            blob_all = b"".join(d for _, d in pairs)
            chunks = [(len(c), struct.pack(f"<{len(c)}H", *[f for f, _ in c]), b"".join(d for _, d in c))
                      for c in (pairs[i:i + 5] for i in range(0, n, 5))]
            run = kern.run

            def kernel_one_call():
                run(n, ids_all, blob_all)

            def kernel_batches_of_5():  # the loop's drain size (4-5 frames a period)
                for k, ids, blob in chunks:
                    run(k, ids, blob)

            results["rx_kernel_one_call"] = _time_pass(kernel_one_call, args.repeats, n)
            results["rx_kernel_batches_of_5"] = _time_pass(kernel_batches_of_5, args.repeats, n)
    except (ImportError, RuntimeError, ValueError):
        pass
    cantools_version = None
    try:
        import cantools  # dev dependency, benchmark only

        ref = cantools.database.load_file(str(DEFAULT_DBC))
        cantools_version = cantools.__version__
        ref_decode, ref_encode = ref.decode_message, ref.encode_message
        ref_args = [(fid, {"CRC": data[0], "Counter": c, "SampleId": s, **si})
                    for _, fid, si, c, s, data in frames]

        def cantools_decode():
            for fid, data in pairs:
                ref_decode(fid, data)

        def cantools_encode():
            for fid, sig in ref_args:
                ref_encode(fid, sig)

        reps = max(3, args.repeats // 3)
        results["cantools_decode_no_e2e"] = _time_pass(cantools_decode, reps, n)
        results["cantools_encode_no_e2e"] = _time_pass(cantools_encode, reps, n)
    except ImportError:
        pass

    out = {
        "bench": "codec",
        "unit": "us_per_frame",
        "frames_per_pass": n,
        "repeats": args.repeats,
        "results": results,
        "goal_decode_e2e_us": 1.0,
        # best pass = the machine's capability; medians carry the other sessions' load on this VM
        "goal_met": results["ours_decode_e2e"]["min_us"] <= 1.0,
        "cantools_version": cantools_version,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if "cantools_decode_no_e2e" in results:
        c = results["cantools_decode_no_e2e"]["median_us"]
        out["ratio_ours_decode_e2e_vs_cantools_decode"] = round(results["ours_decode_e2e"]["median_us"] / c, 3)
        out["ratio_min_ours_decode_e2e_vs_cantools_decode"] = round(
            results["ours_decode_e2e"]["min_us"] / results["cantools_decode_no_e2e"]["min_us"], 3)
        ce = results["cantools_encode_no_e2e"]["median_us"]
        out["ratio_ours_encode_e2e_vs_cantools_encode"] = round(results["ours_encode_e2e"]["median_us"] / ce, 3)
    for k, v in results.items():
        print(f"{k:32s} min {v['min_us']:8.3f} us   median {v['median_us']:8.3f} us")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
