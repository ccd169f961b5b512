"""`afo-hil` command line.

    afo-hil demo  --duration S --out DIR [--severity 87.5] [--policy PATH] [--lockstep|--realtime]
                  [--faults FILE] [--plant auto|mujoco|playback] [--seed N] [--hil-config FILE]
                  [--calibration FILE]
    afo-hil faultmatrix --out DIR [--repeats N] [--kinds a,b,...] [--policy PATH]
    afo-hil serve --bus virtual|remote|real [--channel NAME] [--port P] [--interface socketcan]
                  [--duration S] [--faults FILE]

`demo` runs the simulator and the real device controller over CAN and writes DIR/run.mcap,
DIR/summary.json and DIR/*.png. `serve` runs the simulator alone (real time) on a named bus for a
controller started separately (e.g. `afo-device run` with `bus.interface: remote`).
Exit codes: 0 ok (demo: the run completed, whatever the device's end state, which is printed),
1 `demo --strict` and the device faulted without an injected fault / `serve` failed / a `faultmatrix`
run crashed (whether each kind meets its goals is in the table, not the exit code), 2 bad arguments
or configuration. `faultmatrix` writes DIR/fault_matrix.json and DIR/fault_matrix.md (RELIABILITY.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
from pathlib import Path


def _fail(msg: str) -> int:
    print(f"afo-hil: {msg}", file=sys.stderr)
    return 2


def cmd_demo(args: argparse.Namespace) -> int:
    from device.loop import SetupError
    from hil_sim.demo import DemoError, DemoOptions, run_demo
    from hil_sim.faults import FaultScriptError
    from hil_sim.pacing import PacingError
    from hil_sim.transport import TransportError

    opts = DemoOptions(duration_s=args.duration, out_dir=Path(args.out), severity_pct=args.severity,
                       policy=args.policy, mode="realtime" if args.realtime else "lockstep",
                       faults=args.faults, plant=args.plant, seed=args.seed, hil_config=args.hil_config,
                       unassisted=not args.no_baseline, calibration=args.calibration)
    try:
        s = run_demo(opts)
    except (DemoError, FaultScriptError, PacingError, TransportError, SetupError) as exc:
        return _fail(str(exc))
    lat = s["latency_us"]
    lat_txt = "n/a" if lat["p50"] is None else f"p50 {lat['p50']:.0f} / p99 {lat['p99']:.0f} / max {lat['max']:.0f} us"
    unassisted = s["ankle_rmse_unassisted_deg"]
    print(f"plant {s['plant']}, policy {s['policy']}")
    print(f"frames sent {s['frames_sent']}, received {s['frames_received']}, logged {s['frames_logged']}; "
          f"latency {lat_txt}")
    print(f"ankle RMSE {s['ankle_rmse_deg']:.2f} deg assisted"
          + (f", {unassisted:.2f} deg unassisted" if unassisted is not None else "")
          + f"; peak pHRI {s['peak_phri_bw']:.3f} BW")
    err = s.get("observation_rms_error") or {}
    if err:
        from hil_sim.demo import TRUTH_CHANNELS

        parts = [f"{k} {err[k]:.4f} {u}" for k, u in TRUTH_CHANNELS.items() if k in err]
        print(f"observations vs simulator truth (RMS, {'calibrated: ' + str(s['calibration']) if s['calibration'] else 'uncalibrated'}): "
              + ", ".join(parts))
    for f in s["faults"]:
        tts = f["time_to_safe_s"]
        print(f"fault {f['label']:<16} at {f['injected_t']:.3f} s -> safe "
              + ("never" if tts is None else f"after {tts * 1e3:.1f} ms"))
    logs = [Path(args.out) / n for n in ("run.mcap", "unassisted.mcap") if (Path(args.out) / n).is_file()]
    print(f"wrote {', '.join(map(str, logs))}, {Path(args.out) / 'summary.json'}, plots {len(s.get('plots', []))}")
    dev = s["device"]
    unexpected = dev.get("final_state") == "FAULT" and not s["faults"]
    if unexpected:
        print(f"device ended in FAULT ({dev.get('final_reason')}): command 0, vented (the safe state); "
              "see safety_transitions in summary.json")
    return 1 if (unexpected and args.strict) else 0


def cmd_serve(args: argparse.Namespace) -> int:
    from hil_sim.demo import DemoError, load_hil_config, make_plant
    from hil_sim.faults import FaultInjector, FaultScriptError, load_fault_script
    from hil_sim.mcu import McuEmulator
    from hil_sim.pacing import RealtimeMcu
    from hil_sim.sensor_models import SensorSuite
    from hil_sim.transport import RemoteCanServer, TransportConfig, TransportError, device_bus_dict, open_bus

    try:
        hil = load_hil_config(args.hil_config)
        transport = TransportConfig(kind=args.bus, channel=args.channel or hil.bus.channel, host="127.0.0.1",
                                    port=args.port or 0, interface=args.interface, bitrate=args.bitrate)
        faults = FaultInjector(load_fault_script(args.faults) if args.faults else [])
        plant, plant_name = make_plant(args.plant or hil.plant_kind, hil, args.severity, hil.seed)
    except (DemoError, FaultScriptError, TransportError) as exc:
        return _fail(str(exc))
    server = None
    try:
        if transport.kind == "remote":
            server = RemoteCanServer(channel=transport.channel, port=transport.port).start()
        bus = open_bus(transport, server.url if server else None)
    except TransportError as exc:
        if server:
            server.stop()
        return _fail(str(exc))
    mcu_cfg = dataclasses.replace(hil.mcu, rate_hz=args.rate) if args.rate else hil.mcu
    mcu = McuEmulator(bus, plant, SensorSuite(hil.sensors, hil.seed), mcu_cfg, faults)
    rt = RealtimeMcu(plant, mcu, mcu_cfg.rate_hz)
    print(json.dumps({"serving": plant_name, "device_bus": device_bus_dict(transport, server.url if server else None)}),
          flush=True)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    rt.start(args.duration)
    try:
        while rt._thread is not None and rt._thread.is_alive() and not stop.is_set():
            rt.join(0.2)
    finally:
        rt.stop()
        bus.shutdown()
        if server:
            server.stop()
    from hil_sim.demo import latency_stats_us

    print(json.dumps({"mcu": mcu.stats.__dict__, "ticks": rt.stats.ticks, "missed": rt.stats.missed,
                      "achieved_hz": rt.stats.achieved_rate_hz, "rate_hz": mcu_cfg.rate_hz,
                      "lateness_us": latency_stats_us([x * 1e3 for x in rt.stats.lateness_us]),
                      "latency_us": latency_stats_us(mcu.latencies_ns),
                      "faults": [r.to_dict() for r in faults.records]}), flush=True)
    return 1 if rt.error else 0


def cmd_faultmatrix(args: argparse.Namespace) -> int:
    """Every fault kind against the real controller: DIR/fault_matrix.json + DIR/fault_matrix.md."""
    from hil_sim.fault_matrix import ALL_KINDS, MatrixOptions, run_matrix

    kinds = tuple(k.strip() for k in args.kinds.split(",")) if args.kinds else ALL_KINDS
    bad = [k for k in kinds if k not in ALL_KINDS]
    if bad or args.repeats < 1:
        return _fail(f"--kinds {bad} unknown (valid: {','.join(ALL_KINDS)})" if bad else "--repeats must be >= 1")
    opts = MatrixOptions(repeats=args.repeats, kinds=kinds, policy=args.policy)
    report = run_matrix(args.out, opts, progress=lambda r: print(
        f"{r.kind:<17} #{r.repeat}: safe after "
        + ("never" if r.safe_t is None else f"{(r.safe_t - r.injected_t) * 1e3:.1f} ms")
        + f" ({r.reason or '-'})", file=sys.stderr, flush=True))
    print((Path(args.out) / "fault_matrix.md").read_text())
    bad = [k for k, v in report["kinds"].items() if v["crashes"]]
    return 1 if bad else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="afo-hil", description="HIL simulator for the orthosis controller")
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="simulator + device controller over CAN, with plots and a summary")
    d.add_argument("--duration", type=float, default=10.0, help="seconds of walking (sim time)")
    d.add_argument("--out", default="out/demo", help="output directory")
    d.add_argument("--severity", type=float, default=87.5, help="soleus weakness, percent")
    d.add_argument("--policy", default=None, help="ONNX policy (default: the shipped one)")
    m = d.add_mutually_exclusive_group()
    m.add_argument("--lockstep", action="store_true", help="deterministic lockstep (default)")
    m.add_argument("--realtime", action="store_true", help="wall-clock paced, controller free-running")
    d.add_argument("--faults", default=None, help="YAML fault script")
    d.add_argument("--plant", choices=("auto", "mujoco", "playback"), default=None)
    d.add_argument("--seed", type=int, default=None)
    d.add_argument("--hil-config", default=None, help="HIL YAML (default hil_sim/default_hil.yaml)")
    d.add_argument("--no-baseline", action="store_true", help="skip the unassisted baseline pass")
    d.add_argument("--calibration", default=None, metavar="FILE",
                   help="calibration YAML (from afo-calibrate) loaded into the device for this run")
    d.add_argument("--strict", action="store_true", help="exit 1 if the device faulted without an injected fault")
    d.set_defaults(func=cmd_demo)
    fm = sub.add_parser("faultmatrix", help="every fault kind vs the real controller: time to safe state, "
                        "latching, reset, reason in the MCAP log")
    fm.add_argument("--out", default="out/faultmatrix", help="output directory")
    fm.add_argument("--repeats", type=int, default=5, help="runs per kind, injected at different gait phases")
    fm.add_argument("--kinds", default=None, help="comma-separated subset (default: all)")
    fm.add_argument("--policy", default=None, help="ONNX policy (default: the one the device config names)")
    fm.set_defaults(func=cmd_faultmatrix)
    s = sub.add_parser("serve", help="the simulator alone on a named bus (real time)")
    s.add_argument("--bus", choices=("virtual", "remote", "real"), default="remote")
    s.add_argument("--channel", default=None, help="virtual channel / real interface channel (e.g. can0)")
    s.add_argument("--port", type=int, default=0, help="remote: loopback port (0 = pick one, printed)")
    s.add_argument("--interface", default="socketcan", help="real: python-can interface (socketcan, pcan, slcan)")
    s.add_argument("--bitrate", type=int, default=None)
    s.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    s.add_argument("--rate", type=float, default=None, help="MCU rate, Hz (default: the HIL config's)")
    s.add_argument("--severity", type=float, default=87.5)
    s.add_argument("--faults", default=None)
    s.add_argument("--plant", choices=("auto", "mujoco", "playback"), default=None)
    s.add_argument("--hil-config", default=None)
    s.set_defaults(func=cmd_serve)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
