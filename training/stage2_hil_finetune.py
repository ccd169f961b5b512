"""Stage 2 HIL SAC fine-tune from a warm start with an actor regulariser toward it (issue 7).

    python -m training.stage2_hil_finetune --severity 75 --config training/configs/stage2_hil_n16.yaml \\
        --actor-reg 100 --run-dir runs/stage2_hil_n16_reg100_w75 [--init-from runs/....zip] [--steps N]

`afo-train stage2` (training.train.train) with `sac.actor_reg` set from `--actor-reg` (the same run as
`afo-train stage2` with that key in the YAML): the actor loss gets
weight * mean ||tanh(mu(s)) - tanh(mu_warm(s))||^2 over the replay states (`training.fast_sac.anchor_actor`),
mu_warm the actor of `init_from` (the warm start), so SAC improves Eq. 7 near the warm start instead of
drifting off it. Why: at 75 % the recipe that trained the 93.75 % policy (stage2_hil_n16.yaml) raised its
Eq. 7 return while the ankle RMSE - what issue 7 measures - got worse than the warm start's (BENCHMARKS.md
`## training`). Checkpoints, replay buffers, resume (re-run the same command), TensorBoard and the progress
bar as in `afo-train stage2`; the anchor is always the `init_from` actor, also after a resume. Needs
`sac.fast: true` (FastSAC). `--actor-reg 0` is plain `afo-train stage2`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path


def finetune(config: str, severity: float | None, actor_reg: float, run_dir: str | None = None,
             init_from: str | None = None, steps: int | None = None, seed: int | None = None) -> Path:
    """Train (or resume) the run: `training.train.train` with `sac.actor_reg` = `actor_reg`; returns the
    final checkpoint's path."""
    from training.config import load_config
    from training.train import train, with_severity

    cfg = with_severity(load_config(config), severity)
    if run_dir:
        cfg = dataclasses.replace(cfg, run_dir=run_dir)
    if init_from:
        cfg = dataclasses.replace(cfg, init_from=init_from)
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    if cfg.stage != "stage2" or cfg.env.physics != "hil":
        raise ValueError(f"{config}: needs stage: stage2 and env.physics: hil (the HIL Stage 2 env)")
    if not cfg.sac.fast:
        raise ValueError(f"{config}: the actor regulariser needs sac.fast: true (training.fast_sac.FastSAC)")
    if not cfg.init_from:
        raise ValueError(f"{config}: init_from (the warm start to anchor to) is required")
    if not Path(cfg.init_from).is_file():
        raise FileNotFoundError(f"init_from {cfg.init_from} not found")
    weight = float(actor_reg)
    if not (math.isfinite(weight) and weight >= 0.0):
        raise ValueError(f"--actor-reg must be a finite number >= 0, got {actor_reg!r}")
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, actor_reg=weight))
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    (run / "finetune.json").write_text(json.dumps({"config": config, "severity": cfg.env.soleus_weakness_pct,
                                                   "actor_reg": actor_reg, "init_from": cfg.init_from}))
    return train(cfg, config, steps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="Stage 2 HIL training YAML (sac.fast: true, init_from)")
    ap.add_argument("--severity", type=float, default=None, help="soleus weakness omega, percent")
    ap.add_argument("--actor-reg", type=float, required=True, help="weight of the pull toward the warm start")
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--init-from", default=None, help="override init_from (the warm start, also the anchor)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    a = ap.parse_args(argv)
    print(finetune(a.config, a.severity, a.actor_reg, a.run_dir, a.init_from, a.steps, a.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
