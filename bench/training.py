"""Training-speed benchmark: env steps/s of both stages, and SAC training steps/s, side by side.

    python -m bench.training [--quick]

Measures on this machine, in one run: Stage 2 env (tracking human driver + orthosis) stepping with
random actions; Stage 2 SAC learning (Table II Stage 2 settings) steps/s; Stage 1 env steps/s; the
TrackingDriver behaviour-cloning rollout rate; the HIL Stage 2 env (`HilStage2Env`, kinematic path
points, the shipped policies' env) and SAC on it; each SAC rate for SB3's SAC and for
`training.fast_sac.FastSAC` (`sac.fast`), interleaved in the same run. The last line is one JSON object; `stage2_sac_vs_goal`
is the SAC rate over the issue's goal of 250 env steps/s. On a shared machine wall rates depend on the
load: per-CPU-second rates (process time) and the 1-min load average are printed beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import tempfile
import time

import numpy as np
import torch


def _env_rate(env, steps: int, seed: int = 0, action: float | None = None) -> tuple[float, float]:
    """(steps per wall second, steps per CPU second of this process) with random (or constant) actions."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        a = rng.uniform(0, 1, env.action_space.shape) if action is None else np.full(env.action_space.shape, action)
        _o, _r, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0), steps / max(1e-9, time.process_time() - c0)


def _sac_rate(base_cfg, make_env, fast: bool, steps: int) -> tuple[float, float]:
    """SAC learning steps/s (wall, CPU) with the config's Table II settings, SB3's SAC or training.fast_sac."""
    from training.train import build_sac

    with tempfile.TemporaryDirectory() as tmp:
        cfg = dataclasses.replace(base_cfg, run_dir=tmp, init_from="",
                                  sac=dataclasses.replace(base_cfg.sac, learning_starts=200, fast=fast))
        model = build_sac(cfg, make_env(cfg.env))
        model.learn(200)                                   # warm-up (no gradient steps yet)
        t0, c0 = time.perf_counter(), time.process_time()
        model.learn(steps, reset_num_timesteps=False)
        return steps / (time.perf_counter() - t0), steps / max(1e-9, time.process_time() - c0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (under a minute)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from hil_sim.drivers import TrackingDriver
    from training.config import load_config
    from training.envs import Stage1Env, Stage2Env
    n_env = 600 if args.quick else 3000
    n_sac = 1500 if args.quick else 6000
    cfg2 = load_config("training/configs/stage2.yaml")
    s2 = Stage2Env(cfg2.env)
    stage2_env, stage2_env_cpu = _env_rate(s2, n_env)
    stage2_env0, _ = _env_rate(s2, n_env, action=0.0)
    s1 = Stage1Env(load_config("training/configs/stage1.yaml").env)
    stage1_env, _ = _env_rate(s1, n_env)
    drv = TrackingDriver(s1.sim.model, s1.ref, ground_offset=s1.ground_offset, ground_speed=s1.ground_speed)
    s1.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(n_env):
        s1.sim.step(drv.act(s1.sim.model, s1.sim.data, s1.t), s1.substeps)
        s1.t += s1.cfg.control_dt
    bc_rate = n_env / (time.perf_counter() - t0)
    from training.envs_hil_stage2 import HilStage2Env

    cfg_hil = load_config("training/configs/stage2_hil_warm.yaml")
    hil = HilStage2Env(cfg_hil.env)
    hil_env, hil_env_cpu = _env_rate(hil, n_env)
    sac = {}
    # side by side, interleaved (SB3, fast, SB3, fast) so a change of machine load hits both alike
    for _rep in range(2):
        for env_name, base, mk in (("standin", cfg2, Stage2Env), ("hil", cfg_hil, HilStage2Env)):
            for fast in (False, True):
                rate, rate_cpu = _sac_rate(base, mk, fast, n_sac // 2)
                key = f"{env_name}_{'fast' if fast else 'sb3'}"
                prev = sac.get(key, (0.0, 0.0, 0))
                sac[key] = (prev[0] + rate, prev[1] + rate_cpu, prev[2] + 1)
    sac = {k: (v[0] / v[2], v[1] / v[2]) for k, v in sac.items()}
    sac_rate, sac_rate_cpu = sac["standin_sb3"]
    res = {
        "bench": "training", "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "quick": args.quick, "stage2_env_steps_per_s": round(stage2_env, 1),
        "stage2_env_steps_per_cpu_s": round(stage2_env_cpu, 1), "stage2_env_action0_steps_per_s": round(stage2_env0, 1),
        "stage2_sac_steps_per_s": round(sac_rate, 1), "stage2_sac_vs_goal": round(sac_rate / 250.0, 3),
        "stage2_sac_steps_per_cpu_s": round(sac_rate_cpu, 1),
        "cpu_hours_per_100k_sac_steps": round(100_000 / sac_rate_cpu / 3600.0, 3),
        "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
        "stage1_env_steps_per_s": round(stage1_env, 1), "tracking_driver_bc_steps_per_s": round(bc_rate, 1),
        "stage2_env_over_sac": round(stage2_env / sac_rate, 3), "human_driver": s2.driver_name,
        "stage2_fast_sac_steps_per_s": round(sac["standin_fast"][0], 1),
        "stage2_fast_sac_steps_per_cpu_s": round(sac["standin_fast"][1], 1),
        "stage2_fast_over_sb3": round(sac["standin_fast"][0] / sac["standin_sb3"][0], 3),
        "stage2_fast_sac_vs_goal": round(sac["standin_fast"][0] / 250.0, 3),
        "hil_env_steps_per_s": round(hil_env, 1), "hil_env_steps_per_cpu_s": round(hil_env_cpu, 1),
        "hil_sac_sb3_steps_per_s": round(sac["hil_sb3"][0], 1), "hil_sac_sb3_steps_per_cpu_s": round(sac["hil_sb3"][1], 1),
        "hil_sac_fast_steps_per_s": round(sac["hil_fast"][0], 1), "hil_sac_fast_steps_per_cpu_s": round(sac["hil_fast"][1], 1),
        "hil_fast_over_sb3": round(sac["hil_fast"][0] / sac["hil_sb3"][0], 3),
        "hil_fast_sac_vs_goal": round(sac["hil_fast"][0] / 250.0, 3),
        "cpu_hours_per_100k_fast_sac_steps_hil": round(100_000 / sac["hil_fast"][1] / 3600.0, 3),
    }
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
