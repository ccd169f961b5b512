"""Stage 1 (pi_human) training benchmark: rates of each part of the two paths, how far driver (b) walks
without support, and (if present) the wall time / steps of the runs in runs/.

    python -m bench.training_stage1 [--quick] [--runs runs/stage1_fast runs/stage1_scratch]
    python -m bench.training_stage1 --walks POLICY.onnx [--config CFG.yaml] [--starts 12] [--teacher]

Measured in one process, single torch thread: Stage1Env steps/s (random excitations); driver (b)
labelled-rollout rate (training.bc.collect: what behaviour cloning costs per pair); BC fit time per
10 000 pairs and epoch ([400, 300] actor); SAC learning steps/s with Table II Stage 1 settings; seconds
walked by driver (b) from the phase-0 reference state with the env support off / on (the bound on what
cloning driver (b) can reach). For each run directory given: steps, wall time (TensorBoard event
timestamps), best and last mean episode length (s) and when it was reached. Last line: one JSON object.

`--walks POLICY` (instead of the rates): the policy alone in the config's Stage 1 env (default
`training/configs/stage1_bc_balance.yaml`: the HIL plant, kinematic path points, orthosis attached,
no support) from `--starts` random reference phases (seeds 100, 101, ...; 10 s cap): seconds walked,
and joint RMSE (deg, vs the reference at clock time, as `afo-train eval stage1`) per start; with
`--teacher` the same for the config's BalanceDriver teacher (bc.teacher_gains) driving alone, from
phase 0 and the same starts, with its speed and heel strikes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _walk_seconds(env, expert, support: float, limit_s: float) -> float:
    env.residual_scale = support
    env.reset(seed=0)
    expert.reset()
    for _ in range(int(round(limit_s / env.cfg.control_dt))):
        _o, _r, term, _t, _ = env.step(expert.act(env.sim.model, env.sim.data, env.t))
        if term:
            break
    return round(env.steps * env.cfg.control_dt, 3)


def walks(policy: str | None, config: str, starts: int, teacher: bool, limit_s: float = 10.0) -> dict:
    """Multi-start walks of `policy` (and the config's teacher) in the config's Stage 1 env (see doc)."""
    from training.bc import teacher_walk as _rollout
    from training.config import load_config
    from training.envs import make_env

    cfg = load_config(config)
    env = make_env("stage1", dataclasses.replace(cfg.env, residual_scale=0.0, max_episode_s=limit_s + 1.0))
    out: dict = {"config": config, "limit_s": limit_s, "seeds": list(range(100, 100 + starts))}

    def summary(rows):
        w = [r["walked_s"] for r in rows]
        return {"walked_s": w, "mean_s": round(float(np.mean(w)), 3),
                "n_full": int(sum(x >= limit_s - 1e-9 for x in w)),
                "joint_rmse_deg": [r["joint_rmse_deg"] for r in rows]}

    if policy is not None:
        from training.evaluate import load_policy

        pol = load_policy(policy)
        rows = []
        for s in out["seeds"]:
            env.cfg = dataclasses.replace(env.cfg, random_init_phase=True)
            env.reset(seed=s)
            rows.append(_rollout(env, pol, limit_s))
        out["policy"] = {"path": policy, **summary(rows)}
    if teacher:
        import time as _t

        from training.stage1_teacher import attach_from_bc

        tch = attach_from_bc(env, cfg.bc)
        env.cfg = dataclasses.replace(env.cfg, random_init_phase=False)
        env.reset(seed=0)
        t0 = _t.perf_counter()
        first = _rollout(env, lambda o: None, limit_s) | {"heel_strikes": tch.phase_machine.strikes,
                                                          "wall_s": round(_t.perf_counter() - t0, 1)}
        rows = []
        for s in out["seeds"]:
            env.cfg = dataclasses.replace(env.cfg, random_init_phase=True)
            env.reset(seed=s)
            rows.append(_rollout(env, lambda o: None, limit_s))
        out["teacher"] = {"gains_overrides": dict(cfg.bc.get("teacher_gains") or {}),
                          "options": dict(cfg.bc.get("teacher_options") or {}),
                          "reference": cfg.bc.get("teacher_reference") or "original", "phase0": first,
                          **summary(rows)}
        env._held.teacher = None
    return out


def run_summary(run_dir: str | Path) -> dict | None:
    """Steps, wall time and episode-length progress of a training run from its TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(Path(run_dir).glob("tb/**/events.out.tfevents*"))
    if not files:
        return None
    ep, wall0, wall1, last_step = [], None, None, 0
    for f in files:
        acc = EventAccumulator(str(f.parent), size_guidance={"scalars": 0})
        acc.Reload()
        tags = acc.Tags().get("scalars", [])
        for tag in tags:
            for e in acc.Scalars(tag):
                wall0 = e.wall_time if wall0 is None else min(wall0, e.wall_time)
                wall1 = e.wall_time if wall1 is None else max(wall1, e.wall_time)
                last_step = max(last_step, e.step)
        if "rollout/ep_len_mean" in tags:
            ep += [(e.step, e.wall_time, e.value) for e in acc.Scalars("rollout/ep_len_mean")]
    out = {"run_dir": str(run_dir), "steps": int(last_step),
           "wall_s_logged": round((wall1 or 0) - (wall0 or 0), 1)}
    bc = Path(run_dir) / "bc.json"
    if bc.is_file():
        info = json.loads(bc.read_text())
        if "bc_wall_s" in info:                  # (a fine-tuning run with bc.clone false has none)
            out["bc_wall_s"] = round(float(info["bc_wall_s"]), 1)
            out["bc_pairs"] = info.get("bc_pairs")
    if ep:
        ep.sort()
        best = max(ep, key=lambda x: x[2])
        out |= {"ep_len_s_first": round(ep[0][2] * 0.005, 3), "ep_len_s_last": round(ep[-1][2] * 0.005, 3),
                "ep_len_s_best": round(best[2] * 0.005, 3), "best_at_step": int(best[0]),
                "best_at_wall_s": round(best[1] - wall0, 1)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (about a minute)")
    ap.add_argument("--runs", nargs="*", default=["runs/stage1_fast", "runs/stage1_scratch"])
    ap.add_argument("--walks", metavar="POLICY", default=None,
                    help="multi-start walks of this policy (.onnx / .zip) instead of the rates; 'none': teacher only")
    ap.add_argument("--config", default="training/configs/stage1_bc_balance.yaml", help="Stage 1 config of --walks")
    ap.add_argument("--starts", type=int, default=12, help="random start phases of --walks")
    ap.add_argument("--teacher", action="store_true", help="--walks: also the config's BalanceDriver teacher")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.walks is not None:
        t0 = time.perf_counter()
        res = walks(None if args.walks == "none" else args.walks, args.config, args.starts, args.teacher)
        res = {"bench": "training_stage1", "mode": "walks", "machine": f"{platform.machine()} {platform.node()}".strip(),
               "python": platform.python_version(), **res, "wall_s": round(time.perf_counter() - t0, 1)}
        print(json.dumps(res))
        return 0
    from training.bc import collect, fit_actor, make_expert
    from training.config import load_config
    from training.envs import Stage1Env
    from training.train import build_sac

    n_env = 400 if args.quick else 2000
    n_sac = 300 if args.quick else 1500
    cfg = load_config("training/configs/stage1_fast.yaml")
    env = Stage1Env(dataclasses.replace(cfg.env, random_init_phase=False, max_episode_s=12.0))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(n_env):
        _o, _r, term, trunc, _ = env.step(rng.uniform(0, 1, 18))
        if term or trunc:
            env.reset()
    env_rate = n_env / (time.perf_counter() - t0)
    expert = make_expert(env)
    env.residual_scale = 1.0
    t0 = time.perf_counter()
    data = collect(env, expert, n_env, seed=0)
    collect_rate = n_env / (time.perf_counter() - t0)
    walk_limit = 3.0 if args.quick else 10.0
    walked = {f"support_{s:g}": _walk_seconds(env, expert, s, walk_limit) for s in (0.0, 1.0)}
    with tempfile.TemporaryDirectory() as tmp:
        c = dataclasses.replace(cfg, run_dir=tmp, sac=dataclasses.replace(cfg.sac, learning_starts=200))
        model = build_sac(c, Stage1Env(c.env))
        t0 = time.perf_counter()
        fit_actor(model.policy.actor, data["obs"], data["act"], 1, 512, 1e-3, -1.6)
        fit_s_per_10k_epoch = (time.perf_counter() - t0) * 10_000 / len(data["obs"])
        model.learn(200)                                   # warm-up (no gradient steps yet)
        t0 = time.perf_counter()
        model.learn(n_sac, reset_num_timesteps=False)
        sac_rate = n_sac / (time.perf_counter() - t0)
    runs = {Path(r).name: s for r in args.runs if (s := run_summary(r)) is not None}
    res = {"bench": "training_stage1", "machine": f"{platform.machine()} {platform.node()}".strip(),
           "python": platform.python_version(), "quick": args.quick,
           "stage1_env_steps_per_s": round(env_rate, 1), "bc_collect_pairs_per_s": round(collect_rate, 1),
           "bc_fit_s_per_10k_pairs_epoch": round(fit_s_per_10k_epoch, 2),
           "stage1_sac_steps_per_s": round(sac_rate, 1),
           "driver_b_seconds_walked": walked, "driver_b_walk_limit_s": walk_limit, "runs": runs}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
