"""Stage 2 HIL SAC fine-tune from a warm start with an actor regulariser toward it (issue 7).

    python -m training.stage2_hil_finetune --severity 75 --config training/configs/stage2_hil_n16.yaml \\
        --actor-reg 100 --run-dir runs/stage2_hil_n16_reg100_w75 [--init-from runs/....zip] [--steps N]

`afo-train stage2` (training.train.train) with one addition: the actor loss gets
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
import shutil
from pathlib import Path


def finetune(config: str, severity: float | None, actor_reg: float, run_dir: str | None = None,
             init_from: str | None = None, steps: int | None = None, seed: int | None = None) -> Path:
    """Train (or resume) the run; returns the final checkpoint's path."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.utils import set_random_seed

    from training.config import load_config
    from training.envs import make_env
    from training.fast_sac import FastSAC, anchor_actor, fix_log_std
    from training.train import CheckpointAndProgress, build_sac, latest_checkpoint, with_severity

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
    torch.set_num_threads(1)
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(config, run / "config.yaml")
    (run / "finetune.json").write_text(json.dumps({"config": config, "severity": cfg.env.soleus_weakness_pct,
                                                   "actor_reg": actor_reg, "init_from": cfg.init_from}))
    set_random_seed(cfg.seed)
    env = Monitor(make_env(cfg.stage, cfg.env))
    env.reset(seed=cfg.seed)
    env.action_space.seed(cfg.seed)
    total = int(steps or cfg.total_steps)
    warm = SAC.load(cfg.init_from, device="cpu")         # the anchor: the warm start's actor
    latest = latest_checkpoint(run)
    if latest is not None:
        model = FastSAC.load(latest[0], env=env, device="cpu")
        buf = run / "checkpoints" / f"replay_buffer_{latest[1]}.pkl"
        if buf.is_file():
            model.load_replay_buffer(buf)
        reset = False
    else:
        model = build_sac(cfg, env)
        model.set_parameters(cfg.init_from, exact_match=True, device="cpu")
        reset = True
    if cfg.sac.fixed_log_std is not None:
        fix_log_std(model, cfg.sac.fixed_log_std)
    anchor_actor(model, actor_reg, warm.policy.actor)
    cb = CheckpointAndProgress(run, cfg.checkpoint_every, total)
    remaining = total - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=CallbackList([cb]), reset_num_timesteps=reset, tb_log_name="sac",
                    progress_bar=False)
    cb.model = model
    cb.num_timesteps = model.num_timesteps
    return cb.save() if remaining > 0 or latest is None else latest[0]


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
