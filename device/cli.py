"""`afo-device` command line.

    afo-device run   --config PATH [--duration S] [--cycles N] [--scripted-mcu]
    afo-device check --config PATH

`check` validates the config, the policy artifact (contract, period, sha256) and the calibration
without touching a bus: exit 0 and a one-line summary, or exit 2 and one line naming the problem.
`run` runs the paced loop; it prints the timing statistics and "frames received = N, frames logged = N"
at exit. Exit codes: 0 clean stop, 1 the run ended in a fault, 2 bad config / artifact / bus.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Optional

__all__ = ["main"]


def _fail(msg: str) -> int:
    print(f"afo-device: {msg}", file=sys.stderr)
    return 2


def _load(path: str):
    from device.config import ConfigError, load_config

    try:
        return load_config(path), None
    except ConfigError as exc:
        return None, f"config {path}: {exc}"


def cmd_check(args: argparse.Namespace) -> int:
    from device.loop import SetupError, load_calibration_for, load_policy_for

    cfg, err = _load(args.config)
    if err:
        return _fail(err)
    try:
        cal = load_calibration_for(cfg)
        runner = load_policy_for(cfg)
    except SetupError as exc:
        return _fail(str(exc))
    desc = runner.describe() if hasattr(runner, "describe") else {}
    from device import rx_kernel

    why = rx_kernel.unavailable_reason()  # builds the kernel here on first use
    rx = "compiled (device.rx_kernel)" if why is None else f"pure Python ({why})"
    if why is None:
        from device import step_kernel

        why_step = step_kernel.unavailable_reason() or step_kernel.supports(cfg)
        rx += ("; fused step kernel (device.step_kernel: receive + observation + delay + checks in one call)"
               if why_step is None else f"; observation, delay and checks in Python ({why_step})")
        if why_step is None:
            rx += f"; period tail {_tail_path(cfg, step_kernel)}"
    print(
        f"ok: config {args.config}; policy {cfg.policy.path.name} sha256 {desc.get('sha256', '?')[:12]} "
        f"({desc.get('stage', '?')}, {len(desc.get('observations', []))} obs); calibration "
        f"{cfg.calibration.path or 'identity'} (body weight {cal.body_weight_n:g} N, "
        f"delay {cal.actuator.delay_s * 1e3:g} ms); loop {cfg.rate_hz:g} Hz, policy every "
        f"{cfg.policy.control_period_s * 1e3:g} ms ({1 / cfg.policy.control_period_s:g} Hz), "
        f"delay mode {cfg.delay.mode}; "
        f"bus {cfg.bus.interface}:{cfg.bus.channel} (not opened); receive path {rx}"
    )
    return 0


def _tail_path(cfg: Any, step_kernel: Any) -> str:
    """Which way the period's tail (safety update, command range check, transmit, log hand-over) will run,
    as `device.loop.Controller` decides it (`tail_backend`), without opening the bus."""
    from device.loop import command_encoders
    from device.protocol import load_contract

    codec = load_contract()
    why = step_kernel.tail_unsupported(cfg, codec, command_encoders(codec))
    return "compiled (in the fused step kernel)" if why is None else f"in Python ({why})"


def open_logger(cfg: Any, run_name: str) -> tuple[Optional[Any], str]:
    """The MCAP logger for this run (device.logging), or None with the reason."""
    if not cfg.logging.enabled:
        return None, "logging disabled (logging.enabled: false)"
    try:
        from device.logging import open_run_logger  # provided by the logging owner
    except ImportError as exc:
        return None, f"MCAP logging unavailable ({exc})"
    path = Path(cfg.logging.dir) / f"{run_name}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    return open_run_logger(path), str(path)


def cmd_run(args: argparse.Namespace) -> int:
    import can

    from device.loop import SetupError, build_controller, open_bus

    cfg, err = _load(args.config)
    if err:
        return _fail(err)
    if args.scripted_mcu and cfg.bus.interface != "virtual":
        return _fail("--scripted-mcu needs bus.interface: virtual (it joins the same in-process bus)")
    opened: list[can.BusABC] = []
    logger = None
    mcu = None
    try:
        try:
            bus = open_bus(cfg)
            opened.append(bus)
            if args.scripted_mcu:
                from device.scripted_mcu import ScriptedMcu

                mcu_bus = can.Bus(**cfg.bus.bus_kwargs())
                opened.append(mcu_bus)
                mcu = ScriptedMcu(mcu_bus, rate_hz=cfg.sensors.mcu_rate_hz or cfg.rate_hz)
            ctl = build_controller(cfg, bus=bus)
            logger, where = open_logger(cfg, time.strftime("device_%Y%m%dT%H%M%S"))
        except SetupError as exc:
            return _fail(str(exc))
        except Exception as exc:  # noqa: BLE001 - e.g. the log directory is not writable
            return _fail(f"logging.dir: cannot open the run log ({type(exc).__name__}: {exc})")
        ctl.logger = logger
        print(f"afo-device: log {where}", file=sys.stderr)
        if mcu is not None:
            mcu.start()
        try:
            ctl.run(duration_s=args.duration, cycles=args.cycles, install_signal_handlers=True)
        finally:
            if mcu is not None:
                mcu.stop()
        summary = ctl.finish()
    finally:
        for b in opened:
            b.shutdown()
    if summary.timing is not None:
        print(summary.timing.format())
    print(f"final state {summary.final_state} ({summary.final_reason}); e2e errors {summary.e2e_errors}, "
          f"bus errors {summary.bus_errors}, samples {summary.samples}, frames sent {summary.frames_sent}")
    print(f"frames received = {summary.frames_received}, frames logged = {summary.frames_logged}")
    if summary.foreign_frames:
        print(f"of those, {summary.foreign_frames} foreign frames (ids outside the CAN contract, ignored); "
              f"{summary.foreign_unlogged} of them not logged (at most 100/s are)")
    if args.json:
        print(json.dumps(summary.as_dict()))
    return 1 if summary.faults else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="afo-device", description="AFO device controller")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the control loop")
    r.add_argument("--config", required=True, help="device config YAML")
    r.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C)")
    r.add_argument("--cycles", type=int, default=None, help="stop after N control periods")
    r.add_argument("--scripted-mcu", action="store_true",
                   help="also run the scripted MCU on the same virtual bus (dry run without hardware)")
    r.add_argument("--json", action="store_true", help="print the run summary as JSON last")
    r.set_defaults(func=cmd_run)
    c = sub.add_parser("check", help="validate config, policy artifact and calibration (no bus)")
    c.add_argument("--config", required=True, help="device config YAML")
    c.set_defaults(func=cmd_check)
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "duration", None) is not None and args.duration <= 0:
        return _fail(f"--duration: must be > 0 s, got {args.duration:g}")
    if getattr(args, "cycles", None) is not None and args.cycles <= 0:
        return _fail(f"--cycles: must be > 0, got {args.cycles}")
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
