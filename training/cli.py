"""``afo-train``: train and evaluate the two stages.

    afo-train stage1 --config training/configs/stage1_fast.yaml [--steps N]
    afo-train stage2 --severity 87.5 --config training/configs/stage2.yaml [--steps N] [--run-dir DIR]
    afo-train eval stage1 POLICY --out DIR [--duration 10]
    afo-train eval stage2 POLICY --severity 87.5 --out DIR [--duration 10]
    afo-train figure REPORT.json [REPORT.json ...] --out severities.png

Training resumes from the newest checkpoint in the run directory. Errors exit 1 with a message.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="afo-train", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for stage in ("stage1", "stage2"):
        s = sub.add_parser(stage, help=f"train {stage} (SAC; resumes from the latest checkpoint)")
        s.add_argument("--config", required=True, help="training YAML (training/configs/...)")
        s.add_argument("--steps", type=int, default=None, help="override total_steps")
        s.add_argument("--run-dir", default=None, help="override run_dir (default from config)")
        s.add_argument("--seed", type=int, default=None)
        if stage == "stage2":
            s.add_argument("--severity", type=float, default=None, help="soleus weakness omega, percent")
    e = sub.add_parser("eval", help="forward-simulate a policy and write DIR/report.json + plots")
    e.add_argument("stage", choices=("stage1", "stage2"))
    e.add_argument("policy", help=".onnx artifact or SB3 .zip checkpoint")
    e.add_argument("--out", required=True)
    e.add_argument("--severity", type=float, default=87.5)
    e.add_argument("--duration", type=float, default=10.0)
    e.add_argument("--config", default=None, help="training YAML whose env settings to evaluate with")
    f = sub.add_parser("figure", help="one Fig. 6/8/9-style figure across Stage 2 severities")
    f.add_argument("reports", nargs="+", help="Stage 2 report.json files")
    f.add_argument("--out", required=True, help="PNG to write")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        from training.config import ConfigError, load_config

        if args.cmd in ("stage1", "stage2"):
            from training.train import train, with_severity

            cfg = load_config(args.config)
            if cfg.stage != args.cmd:
                raise ConfigError(f"{args.config} is a {cfg.stage} config; use afo-train {cfg.stage}")
            if args.cmd == "stage2":
                cfg = with_severity(cfg, args.severity)
            if args.run_dir:
                cfg = dataclasses.replace(cfg, run_dir=args.run_dir)
            elif args.cmd == "stage2":
                cfg = dataclasses.replace(cfg, run_dir=f"{cfg.run_dir}_w{cfg.env.soleus_weakness_pct:g}")
            if args.seed is not None:
                cfg = dataclasses.replace(cfg, seed=args.seed)
            final = train(cfg, args.config, args.steps)
            print(json.dumps({"ok": True, "checkpoint": str(final), "run_dir": cfg.run_dir}))
            return 0
        if args.cmd == "figure":
            from training.evaluate import plot_severities

            plot_severities(args.reports, args.out)
            print(json.dumps({"ok": True, "figure": args.out}))
            return 0
        from training.evaluate import evaluate_stage1, evaluate_stage2

        env_cfg = load_config(args.config).env if args.config else None
        if args.stage == "stage2":
            rep = evaluate_stage2(args.policy, args.severity, args.out, args.duration, env_cfg)
        else:
            rep = evaluate_stage1(args.policy, args.out, args.duration, env_cfg)
        print(json.dumps({k: v for k, v in rep.items() if not isinstance(v, dict)}))
        return 0
    except (ConfigError, FileNotFoundError, ValueError, KeyError) as exc:
        print(f"afo-train: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
