"""Stage 1 fast path: behaviour cloning of the SAC actor from the tracking-controller driver (driver (b)).

Pipeline (`behaviour_clone`, called by `training.train.train` when the config has a `bc:` block):

1. Expert rollouts in the Stage1Env itself, with the env's own pelvis support at its start scale
   (`env.residual_scale`, the value SAC fine-tuning starts from and anneals to 0) and the
   TrackingDriver's own residual OFF (`residual_scale=0`): the expert's (observation, excitation)
   pairs come from exactly the states and support the SAC run starts in. The driver reads the env
   support from `data.qfrc_applied`, so its internal dynamics know about it.
2. DAgger rounds (`bc.dagger_rounds`): roll out the cloned actor (optionally mixed with the expert,
   `bc.dagger_beta`), label every visited state with the expert's excitation, refit on the union.
   `bc.select_best: true`: after each fit the student alone is walked from the phase-0 reference state
   (`student_walk_s`, 10 s cap, the eval's start condition) and the actor of the longest walk is kept
   (ties: the later round). This selects on the eval's own start condition: say so where reported.
3. Fit: MSE between the actor's deterministic (tanh-squashed) output and the expert excitation mapped
   to the actor's [-1, 1] space, plus a pull of the actor's log-std towards `bc.log_std` so that SAC's
   first samples are near the cloned behaviour (an untrained log-std of 0 means std 1 before tanh:
   near-random actions that throw the warm start away).

`FreezeActor`: callback that keeps the actor's weights fixed for the first `bc.freeze_actor_steps`
SAC steps (critic warm-up on the cloned policy's data before the policy gradient may move it).

`bc.teacher: balance` (HIL plant env only): the teacher is `hil_sim.balance_driver.BalanceDriver`
(default gains, or `bc.teacher_gains` overrides, e.g. from `python -m training.bc tune-teacher`;
`bc.teacher_options`: `training.stage1_teacher.UprightBalanceDriver` with those UprightOptions;
`bc.teacher_reference`: the teacher tracks `training.reference_fit`'s reference fitted to the model, with
`bc.teacher_start_fitted` episodes start in its state; `training.stage1_teacher.attach_from_bc`;
with the defaults it walks the kinematic-path-point plant with the orthosis, actuator off, 30 s without
support), run inside the plant's step loop by `PlantStage1Env.balance_teacher()`. Its act() is called
every control period on the state the plant is in, also while the student drives, so its contact-phase
machine follows the student's steps and every label is the excitation it would give in that state
(`collect_balance`). `bc.teacher: tracking` (default) is the TrackingDriver path above.

Driver (b) alone does not walk without support on this model (falls after ~0.35 s at residual 0;
see BENCHMARKS.md `training_stage1`), which bounds what cloning alone can reach.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from hil_sim.drivers import TrackingDriver, TrackingGains

TARGET_CLIP = 0.98          # keep targets off the tanh asymptotes (activation 0.01 .. 0.99)


def make_expert(env, gains: dict | None = None) -> TrackingDriver:
    """Driver (b) on the env's model, own residual off (the env's support carries the pelvis).
    An env with its own `expert()` (the HIL-physics env: contact-aware internal model) provides it.
    `gains`: TrackingGains fields to override (bc.expert_gains in the YAML)."""
    g = dataclasses.replace(TrackingGains(), **dict(gains or {}), residual_scale=0.0)
    if hasattr(env, "expert"):
        return env.expert(g)
    return TrackingDriver(env.sim.model, env.ref, g,
                          ground_offset=env.ground_offset, ground_speed=env.ground_speed,
                          control_dt=env.cfg.control_dt)


def collect(env, expert: TrackingDriver, steps: int, policy=None, beta: float = 1.0,
            rng: np.random.Generator | None = None, seed: int | None = None) -> dict[str, Any]:
    """Roll out in `env` for `steps` control periods; label each visited state with the expert.

    The executed action is the expert's with probability `beta` (per episode), else `policy(obs)`.
    Returns obs (n, 37) float32, act (n, 18) expert excitations, and episode lengths (s).
    """
    rng = rng or np.random.default_rng(0)
    obs_l, act_l, lengths = [], [], []
    o, _ = env.reset(seed=seed)
    expert.reset()
    use_expert = policy is None or rng.random() < beta
    for _ in range(steps):
        label = expert.act(env.sim.model, env.sim.data, env.t)
        obs_l.append(o)
        act_l.append(label)
        a = label if use_expert else policy(o)
        o, _r, term, trunc, _info = env.step(a)
        if term or trunc:
            lengths.append(env.steps * env.cfg.control_dt)
            o, _ = env.reset()
            expert.reset()
            use_expert = policy is None or rng.random() < beta
    lengths.append(env.steps * env.cfg.control_dt)
    return {"obs": np.asarray(obs_l, dtype=np.float32), "act": np.asarray(act_l, dtype=np.float32),
            "episode_s": lengths}


def teacher_gains(overrides: dict | None):
    """`bc.teacher_gains` (BalanceGains fields to override, e.g. from `python -m training.bc tune-teacher`)
    as BalanceGains; an unknown field or a non-number is a ValueError naming it."""
    from hil_sim.balance_driver import BalanceGains

    g = BalanceGains()
    fields = {f.name: f for f in dataclasses.fields(g)}
    out = {}
    for k, v in dict(overrides or {}).items():
        if k not in fields:
            raise ValueError(f"bc.teacher_gains.{k}: not a BalanceGains field (hil_sim.balance_driver); "
                             f"known: {sorted(fields)}")
        cur = getattr(g, k)
        if isinstance(cur, (int, float)) and not isinstance(cur, bool):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"bc.teacher_gains.{k}: must be a finite number, got {v!r}")
            v = type(cur)(v)
        out[k] = v
    return dataclasses.replace(g, **out)


def collect_balance(env, steps: int, policy=None, beta: float = 1.0,
                    rng: np.random.Generator | None = None, seed: int | None = None) -> dict[str, Any]:
    """`collect` with the env's plant-loop BalanceDriver as teacher (env.balance_teacher() attached).

    Per episode the teacher drives with probability `beta` (`env.step(None)`), else `policy(obs)`;
    each observation is labelled with `info["teacher_action"]`, the teacher's excitation computed in
    that step's first physics substep from the state the observation was taken in."""
    rng = rng or np.random.default_rng(0)
    obs_l, act_l, lengths = [], [], []
    o, _ = env.reset(seed=seed)
    use_expert = policy is None or rng.random() < beta
    for _ in range(steps):
        a = None if use_expert else policy(o)
        o2, _r, term, trunc, info = env.step(a)
        obs_l.append(o)
        act_l.append(info["teacher_action"])
        o = o2
        if term or trunc:
            lengths.append(env.steps * env.cfg.control_dt)
            o, _ = env.reset()
            use_expert = policy is None or rng.random() < beta
    lengths.append(env.steps * env.cfg.control_dt)
    return {"obs": np.asarray(obs_l, dtype=np.float32), "act": np.asarray(act_l, dtype=np.float32),
            "episode_s": lengths}


def fit_actor(actor, obs: np.ndarray, act: np.ndarray, epochs: int, batch_size: int, lr: float,
              log_std: float | None, seed: int = 0, weight_decay: float = 0.0) -> float:
    """Supervised fit of an SB3 SAC actor; returns the final epoch's mean action MSE ([-1, 1] space).
    `weight_decay` > 0: AdamW's decoupled decay (bc.weight_decay; keeps weights small, which keeps the
    float32 ONNX export within afo-export verify's 1e-5 ORT-vs-onnx.reference tolerance), else Adam."""
    x = torch.as_tensor(obs, dtype=torch.float32)
    y = torch.as_tensor(np.clip(2.0 * act - 1.0, -TARGET_CLIP, TARGET_CLIP), dtype=torch.float32)
    opt = (torch.optim.AdamW(actor.parameters(), lr=lr, weight_decay=weight_decay) if weight_decay > 0
           else torch.optim.Adam(actor.parameters(), lr=lr))
    g = torch.Generator().manual_seed(seed)
    last = float("nan")
    for _ in range(epochs):
        perm = torch.randperm(x.shape[0], generator=g)
        total, count = 0.0, 0
        for i in range(0, x.shape[0], batch_size):
            idx = perm[i:i + batch_size]
            mean, lstd, _ = actor.get_action_dist_params(x[idx])
            pred = torch.tanh(mean)
            mse = torch.mean((pred - y[idx]) ** 2)
            loss = mse + (torch.mean((lstd - log_std) ** 2) * 0.1 if log_std is not None else 0.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(mse.detach()) * len(idx)
            count += len(idx)
        last = total / max(count, 1)
    return last


def actor_policy(actor):
    """obs -> excitation (0..1) from the actor's deterministic output (for DAgger rollouts)."""
    def run(o: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = actor(torch.as_tensor(o, dtype=torch.float32).reshape(1, -1), deterministic=True)
        return (a.numpy().reshape(-1) + 1.0) * 0.5
    return run


def student_walk_s(env, policy, limit_s: float = 10.0) -> float:
    """Seconds the student alone walks in `env` from the phase-0 reference state (no teacher driving,
    `limit_s` cap): the `afo-train eval stage1` start condition, for `bc.select_best`."""
    cfg0 = env.cfg
    env.cfg = dataclasses.replace(cfg0, random_init_phase=False, max_episode_s=limit_s)
    try:
        o, _ = env.reset()                   # no reseed: the DAgger rounds' random phases go on
        for _ in range(int(round(limit_s / cfg0.control_dt))):
            o, _r, term, trunc, _i = env.step(policy(o))
            if term or trunc:
                break
        return env.steps * cfg0.control_dt
    finally:
        env.cfg = cfg0


def _cache_key(cfg) -> str:
    import hashlib
    import json

    keep = {k: v for k, v in dict(cfg.bc).items() if k != "freeze_actor_steps"}
    blob = json.dumps({"bc": keep, "env": dataclasses.asdict(cfg.env), "arch": list(cfg.sac.net_arch),
                       "seed": cfg.seed}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def behaviour_clone(model, cfg, env) -> dict[str, Any]:
    """Warm-start `model.policy.actor` from driver (b) (see module doc). Returns a summary dict.

    The cloned actor is cached as RUN/bc_actor_<key>.pt (weights only, loaded with weights_only=True)
    with its summary RUN/bc_<key>.json; a restarted run with the same BC/env settings reuses it.
    `bc.clone: false`: no cloning (the run fine-tunes an `init_from` checkpoint; `bc.freeze_actor_steps`
    still freezes its actor while the critics warm up)."""
    import json
    from pathlib import Path

    if not bool(cfg.bc.get("clone", True)):
        # SAC fine-tuning of an actor that was cloned before (`init_from`): bc only carries freeze_actor_steps
        return {"cloned": False, "init_from": getattr(cfg, "init_from", ""),
                "freeze_actor_steps": int(cfg.bc.get("freeze_actor_steps", 0))}
    run = Path(cfg.run_dir)
    key = _cache_key(cfg)
    cached_w, cached_i = run / f"bc_actor_{key}.pt", run / f"bc_{key}.json"
    if cached_w.is_file() and cached_i.is_file():
        model.policy.actor.load_state_dict(torch.load(cached_w, weights_only=True))
        return json.loads(cached_i.read_text()) | {"cached": True}
    info = _behaviour_clone(model, cfg, env)
    run.mkdir(parents=True, exist_ok=True)
    torch.save(model.policy.actor.state_dict(), cached_w)
    cached_i.write_text(json.dumps(info))
    return info


def _behaviour_clone(model, cfg, env) -> dict[str, Any]:
    bc = dict(cfg.bc)
    t0 = time.perf_counter()
    steps = int(bc.get("steps", 20000))
    epochs = int(bc.get("epochs", 30))
    bs = int(bc.get("batch_size", 512))
    lr = float(bc.get("learning_rate", 1e-3))
    log_std = bc.get("log_std", -1.6)
    log_std = None if log_std is None else float(log_std)
    rounds = int(bc.get("dagger_rounds", 0))
    dagger_steps = int(bc.get("dagger_steps", steps // 2))
    beta = float(bc.get("dagger_beta", 0.0))
    rng = np.random.default_rng(cfg.seed)
    env.residual_scale = cfg.env.residual_scale
    teacher = bc.get("teacher", "tracking")
    if teacher == "balance":
        if not hasattr(env, "balance_teacher"):
            raise ValueError("bc.teacher: balance needs the HIL plant env (env.physics: hil)")
        from training.stage1_teacher import attach_from_bc

        attach_from_bc(env, bc)

        def gather(n, policy=None, beta=1.0, seed=None):
            return collect_balance(env, n, policy=policy, beta=beta, rng=rng, seed=seed)
    else:
        expert = make_expert(env, bc.get("expert_gains"))

        def gather(n, policy=None, beta=1.0, seed=None):
            return collect(env, expert, n, policy=policy, beta=beta, rng=rng, seed=seed)
    data = gather(steps, seed=cfg.seed)
    expert_ep = [float(x) for x in data["episode_s"]]
    actor = model.policy.actor
    wd = float(bc.get("weight_decay", 0.0))
    mse = fit_actor(actor, data["obs"], data["act"], epochs, bs, lr, log_std, cfg.seed, wd)
    select = bool(bc.get("select_best", False))
    best = (-1.0, None, 0)

    def keep_best(r: int) -> float | None:
        nonlocal best
        if not select:
            return None
        walk = student_walk_s(env, actor_policy(actor))
        if walk >= best[0]:
            best = (walk, {k: v.clone() for k, v in actor.state_dict().items()}, r)
        return walk

    history = [{"round": 0, "pairs": int(len(data["obs"])), "mse": mse, "episode_s_mean": float(np.mean(expert_ep)),
                "student_walk_s": keep_best(0), "wall_s": time.perf_counter() - t0}]
    print(f"bc: teacher {teacher}: {len(data['obs'])} pairs, mse {mse:.4f}, teacher episodes "
          f"{np.mean(expert_ep):.2f} s mean", flush=True)
    obs, act = data["obs"], data["act"]
    for r in range(1, rounds + 1):
        more = gather(dagger_steps, policy=actor_policy(actor), beta=beta)
        obs = np.concatenate([obs, more["obs"]])
        act = np.concatenate([act, more["act"]])
        mse = fit_actor(actor, obs, act, max(1, epochs // 2), bs, lr, log_std, cfg.seed + r, wd)
        history.append({"round": r, "pairs": int(len(obs)), "mse": mse,
                        "episode_s_mean": float(np.mean(more["episode_s"])),
                        "episode_s_max": float(np.max(more["episode_s"])),
                        "student_walk_s": keep_best(r),
                        "wall_s": time.perf_counter() - t0})
        print(f"bc: DAgger round {r}: {len(obs)} pairs, mse {mse:.4f}, episodes "
              f"{np.mean(more['episode_s']):.2f} s mean / {np.max(more['episode_s']):.2f} s max, student alone "
              f"from phase 0: {history[-1]['student_walk_s']} s", flush=True)
    # the SB3 actor and its copy used for target computation share weights (no actor target in SAC)
    if select and best[1] is not None:
        actor.load_state_dict(best[1])
    if teacher == "balance":
        env._held.teacher = None         # SAC / eval after BC run the student alone
    return {"bc_pairs": int(len(obs)), "bc_final_mse": mse, "bc_wall_s": time.perf_counter() - t0,
            "teacher": teacher, "selected_round": best[2] if select else rounds,
            "selected_student_walk_s": best[0] if select else None,
            "expert_episode_s_mean": float(np.mean(expert_ep)), "rounds": history,
            "support_scale": float(cfg.env.residual_scale)}


class FreezeActor(BaseCallback):
    """Skip actor optimiser steps until `until` env steps (critic warm-up on the cloned policy).

    The actor optimiser's `step` is shadowed by a no-op instance attribute while frozen; releasing
    removes it (also at the end of every `learn`, so a frozen optimiser never outlives the call)."""

    def __init__(self, until: int):
        super().__init__()
        self.until = int(until)

    def _noop(self, *args, **kwargs) -> None:
        return None

    def _release(self) -> None:
        self.model.actor.optimizer.__dict__.pop("step", None)

    def _on_training_start(self) -> None:
        if self.num_timesteps < self.until:
            self.model.actor.optimizer.step = self._noop

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.until:
            self._release()
        return True

    def _on_training_end(self) -> None:
        self._release()


# ----------------------------------------------------------------------------- teacher quality and tuning
def teacher_walk(env, act, limit_s: float = 10.0) -> dict[str, Any]:
    """Step `env` (already reset) with `act(obs)` (an act returning None: the attached teacher drives)
    up to `limit_s`: seconds walked, joint RMSE per HUMAN_ANGLE_JOINT (deg, vs the reference at the env's
    clock time: `afo-train eval stage1`'s metric, over the walked part), mean forward speed (m/s)."""
    o = env.observation()
    x0 = float(env.q()[env._tx])
    err = []
    for _ in range(int(round(limit_s / env.cfg.control_dt))):
        o, _r, term, _t, _ = env.step(act(o))
        if term:
            break
        q_ref, _ = env.reference_state(env.t)
        err.append(env.q()[env._ang] - q_ref[env._ang])
    walked = env.steps * env.cfg.control_dt
    rmse = np.degrees(np.sqrt(np.mean(np.square(err), axis=0))) if err else np.full(len(env._ang), np.nan)
    return {"walked_s": round(walked, 3), "joint_rmse_deg": round(float(np.mean(rmse)), 2),
            "joint_rmse_deg_per_joint": [round(float(x), 1) for x in rmse],
            "speed_m_s": round((float(env.q()[env._tx]) - x0) / max(walked, 1e-9), 3)}


#: BalanceGains fields the teacher tuner moves: (name, kind) with kind "log" (positive, searched in log
#: space, sigma 1 = a factor e) or an additive scale (searched as value / scale).
TUNED_GAINS = (("kp_hip", "log"), ("kd_hip", "log"), ("kp_knee", "log"), ("kd_knee", "log"),
               ("kp_ankle", "log"), ("kd_ankle", "log"), ("kp_swing_hip", "log"), ("kd_swing_hip", "log"),
               ("kp_torso", "log"), ("kd_torso", "log"), ("c_d", "log"), ("c_v", "log"), ("feedforward", "log"),
               ("swing_knee_extra", "log"), ("swing_ankle_extra", "log"), ("lead_s", "log"),
               ("effort_weight", "log"), ("min_step", "log"), ("stance_knee_scale", "log"), ("torso_lean", 0.1),
               ("strike_offset", 0.05), ("phase_sync", 0.2))


def _gains_from(x: np.ndarray, base) -> dict[str, float]:
    out = {}
    for v, (name, kind) in zip(x, TUNED_GAINS, strict=True):
        b = float(getattr(base, name))
        out[name] = float(b * np.exp(v)) if kind == "log" else float(b + v * kind)
    out["min_step"] = min(out["min_step"], 0.95)
    out["phase_sync"] = min(max(out["phase_sync"], 0.0), 1.0)
    return out


def teacher_cost(env, gains: dict[str, float], starts: tuple[int | None, ...], limit_s: float) -> tuple[float, list]:
    """Cost of BalanceDriver gains (overrides of BalanceGains) as the teacher alone in `env`: per start
    (None: phase 0, else a reset seed with a random phase) 5 * (limit_s - walked) + clock-time joint RMSE
    (deg) + 10 per m/s of mean forward speed below the reference's (walking in place is not walking);
    the mean over starts, and the per-start metrics."""
    from hil_sim.balance_driver import BalanceGains

    env._held.teacher = None
    env.balance_teacher(dataclasses.replace(BalanceGains(), **gains))
    rows = []
    for s in starts:
        env.cfg = dataclasses.replace(env.cfg, random_init_phase=s is not None)
        env.reset(seed=0 if s is None else s)
        rows.append(teacher_walk(env, lambda o: None, limit_s))
    env._held.teacher = None
    v_ref = float(env.ground_speed)
    cost = float(np.mean([5.0 * (limit_s - r["walked_s"]) + r["joint_rmse_deg"]
                          + 10.0 * max(0.0, v_ref - r["speed_m_s"]) for r in rows]))
    return cost, rows


def tune_balance_teacher(state_path: str, env_cfg, generations: int, popsize: int = 10, sigma0: float = 0.15,
                         seed: int = 0, starts: tuple[int | None, ...] = (None,), limit_s: float = 10.0,
                         log=print) -> dict[str, Any]:
    """Separable CMA-ES (Ros & Hansen 2008) over `TUNED_GAINS` of the BalanceDriver teacher on the Stage 1
    plant env `env_cfg`, minimising `teacher_cost` (walk `limit_s` unsupported, clock-time joint RMSE),
    started at the BalanceGains defaults. The state is written to `state_path` (JSON) after every
    generation and resumed from it; candidates are sampled from seed + generation, so a resumed run draws
    what an uninterrupted one would. Returns the state (best gains in `best.gains`)."""
    import json
    from pathlib import Path

    from hil_sim.balance_driver import BalanceGains
    from training.envs import make_env
    from training.sep_cmaes import SepCmaEs, initial_state, save_state

    base = BalanceGains()
    n = len(TUNED_GAINS)
    p = Path(state_path)
    if p.is_file():
        st = json.loads(p.read_text())
    else:
        st = {**initial_state(n, sigma0), "best": None, "history": [], "evals": 0, "wall_s": 0.0,
              "starts": list(starts), "limit_s": limit_s}
    env = make_env("stage1", dataclasses.replace(env_cfg, residual_scale=0.0, max_episode_s=limit_s + 1.0))
    if st["best"] is None:
        t0 = time.perf_counter()
        cost, rows = teacher_cost(env, {}, starts, limit_s)
        st["best"] = {"cost": cost, "gains": {}, "rows": rows, "gen": 0}
        st["default"] = {"cost": cost, "rows": rows}
        st["wall_s"] += time.perf_counter() - t0
        log(f"tune: defaults cost {cost:.2f} {rows}")
    es = SepCmaEs(n, popsize, st)
    lam = es.lam
    while st["gen"] < generations:
        t0 = time.perf_counter()
        z, y, x = es.ask(seed, st["gen"])
        costs, rows_all = [], []
        for k in range(lam):
            g = _gains_from(x[k], base)
            c, rows = teacher_cost(env, g, starts, limit_s)
            costs.append(c)
            rows_all.append(rows)
            if c < st["best"]["cost"]:
                st["best"] = {"cost": c, "gains": g, "rows": rows, "gen": st["gen"] + 1}
        es.tell(z, y, costs, st["gen"])
        sigma = es.sigma
        st["gen"] += 1
        st["evals"] += lam
        st["wall_s"] += time.perf_counter() - t0
        st["history"].append({"gen": st["gen"], "best_cost": float(min(costs)), "median_cost": float(np.median(costs)),
                              "sigma": sigma, "best_rows": rows_all[int(np.argmin(costs))]})
        st.update(**es.state(), mean_gains=_gains_from(es.m, base))
        save_state(p, st)
        log(f"tune: gen {st['gen']}: best {min(costs):.2f} median {np.median(costs):.2f} sigma {sigma:.3f} "
            f"overall best {st['best']['cost']:.2f} {st['best']['rows']} ({st['wall_s']:.0f} s)")
    return st


def _main(argv: list[str] | None = None) -> int:
    import argparse

    from training.config import load_config

    ap = argparse.ArgumentParser(prog="python -m training.bc",
                                 description="tune the BalanceDriver teacher (sep-CMA-ES on the eval's metric)")
    ap.add_argument("command", choices=["tune-teacher"])
    ap.add_argument("--config", default="training/configs/stage1_bc_balance.yaml")
    ap.add_argument("--state", required=True, help="JSON state file (resumed if present)")
    ap.add_argument("--generations", type=int, default=30)
    ap.add_argument("--popsize", type=int, default=10)
    ap.add_argument("--sigma", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", default="phase0", help="comma list: phase0 and/or reset seeds (random phases)")
    ap.add_argument("--limit", type=float, default=10.0, help="seconds per walk")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    starts = tuple(None if s == "phase0" else int(s) for s in a.starts.split(","))
    tune_balance_teacher(a.state, load_config(a.config).env, a.generations, a.popsize, a.sigma, a.seed, starts,
                         a.limit, log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
