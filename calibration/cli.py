"""``afo-calibrate LOG.mcap [LOG2.mcap ...] -o calibration.yaml --report DIR``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calibration.errors import CalibrationError
from calibration.gait_events import GaitEventConfig
from calibration.pipeline import CalibrationOptions, calibrate_logs
from device.calibration import save_calibration


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="afo-calibrate",
        description="Fit the device calibration (sensor scale/offset, body weight, FSR zero, actuator delay) "
                    "from MCAP logs of gait trials.",
    )
    ap.add_argument("logs", nargs="+", type=Path, help="device MCAP logs (walking; with and without assistance)")
    ap.add_argument("-o", "--output", type=Path, default=Path("calibration.yaml"), help="calibration YAML to write")
    ap.add_argument("--report", type=Path, default=None, help="folder for plots and summary.json")
    ap.add_argument("--body-weight-n", type=float, default=None,
                    help="body weight in N (default: from quiet standing in the logs, else 706.3)")
    ap.add_argument("--reference", type=Path, default=None,
                    help="reference profile JSON (default: hil_sim reference gait, else the shipped profiles)")
    ap.add_argument("--min-cycles", type=int, default=GaitEventConfig.min_cycles,
                    help="fewest valid gait cycles to accept (default %(default)s)")
    ap.add_argument("--fsr-f-half-n", type=float, default=600.0,
                    help="FSR half-scale force of the device config, N (default %(default)s)")
    ap.add_argument("--max-delay-s", type=float, default=0.3, help="longest actuator delay searched (s)")
    ap.add_argument("--allow-truncated", action="store_true",
                    help="use the readable part of a truncated log instead of stopping")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.min_cycles < 2:
        print("afo-calibrate: error: --min-cycles must be at least 2", file=sys.stderr)
        return 2
    if args.body_weight_n is not None and not 100.0 <= args.body_weight_n <= 3000.0:
        print("afo-calibrate: error: --body-weight-n is a weight in newtons (100..3000), not a mass in kg",
              file=sys.stderr)
        return 2
    opts = CalibrationOptions(
        body_weight_n=args.body_weight_n, reference_path=args.reference,
        gait=GaitEventConfig(min_cycles=args.min_cycles), max_delay_s=args.max_delay_s,
        allow_truncated=args.allow_truncated, fsr_f_half_n=args.fsr_f_half_n,
    )
    try:
        result = calibrate_logs(args.logs, opts, progress=not args.quiet)
    except CalibrationError as exc:
        print(f"afo-calibrate: error: {exc}", file=sys.stderr)
        return 2
    save_calibration(result.calibration, args.output)
    if args.report is not None:
        from calibration.report import write_report

        write_report(result, args.report)
    if not args.quiet:
        cal = result.calibration
        print(f"wrote {args.output}: {result.n_cycles} gait cycles from {len(args.logs)} log(s), "
              f"body weight {cal.body_weight_n:.1f} N, FSR zero {cal.fsr.zero_heel_code}/{cal.fsr.zero_fore_code}")
        for name, f in result.fits.items():
            print(f"  {name:18s} scale {f.scale:8.4f}  offset {f.offset:+8.4f}  r2 {f.r2:6.3f}  "
                  f"residual {f.residual:.4f}{'  (' + f.note + ')' if f.note else ''}")
        a = cal.actuator
        if result.actuator is not None:
            print(f"  actuator           delay {a.delay_s * 1e3:.1f} +- {(a.delay_uncertainty_s or 0) * 1e3:.1f} ms, "
                  f"time constant {a.time_constant_s * 1e3:.1f} ms, r2 {result.actuator.r2:.3f}")
        for w in result.warnings:
            print(f"  warning: {w}")
        if args.report is not None:
            print(f"report in {args.report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
