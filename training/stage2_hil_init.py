"""Warm start for Stage 2 SAC on the HIL plant: the actor cloned from a hand-made plantarflexion assist.

    python -m training.stage2_hil_init --severity 87.5 --config training/configs/stage2_hil_init.yaml \
        --out runs/stage2_hil_init_kin_w87.5.zip

Why: from SB3's default actor (mean action 0.5, std 1 before tanh) the weakened HIL ankle collapses
into plantarflexion, and Eq. 10 as printed (-10 * exp(var of the last 10 actions)) then rewards sitting
at an action bound, because that is where the exploration noise has no variance: SAC from scratch
saturated u at 1 (ankle RMSE 45-65 deg after 5k-60k steps, training/configs/stage2_hil.yaml with
ent_coef auto or 0.005). Starting the actor near a sensible policy avoids that basin.

The rule (`PlantarAssistRule`) uses the device observations only: u = clip(k * ankle + kd * ankle_velocity
+ bias, 0, 1) (rad, rad/s; + = dorsiflexion), i.e. pull (plantarflex) in proportion to how far the right ankle is
dorsiflexed. Its states come from rollouts of the rule itself plus `dagger_rounds` rounds of the cloned
actor (labelled by the rule), random initial phases; the fit is `training.bc.fit_actor` (MSE in the
actor's [-1, 1] space, log-std pulled to `log_std`). Then `critic_steps` SAC steps with the actor
frozen (`training.bc.FreezeActor`, the config's SAC settings), so the critics know the cloned policy's
values before a policy gradient may move it: with random critics the first actor updates drove u to 1
within 5k steps. The saved SB3 zip is an `init_from` for `afo-train stage2` (same net_arch, fresh buffer). Prints one JSON line: fit MSE and the 6 s ankle RMSE
(deg, phase 0) of no assist, the rule and the cloned actor.

On the kinematic-path-point plant (`env.path_points: kinematic`) one-step-TD SAC fine-tuning from the 87.5 %
warm start (stage2_hil_warm.yaml) switched the assist off. All three shipped HIL policies are SAC-trained with
16-step returns, privileged critics and pinned exploration noise (BENCHMARKS.md `## training`): 93.75 % from the
87.5 % warm start of `stage2_hil_init_n16.yaml` (`stage2_hil_n16.yaml`), 75 % from a 75 % warm start of it
(`stage2_hil_n16_w75.yaml`), 87.5 % from a warm start that kept the previous 87.5 % actor (`--actor-from`) with
critics trained for it (`stage2_hil_n16_reg30_w87.5.yaml`, with `training.stage2_hil_finetune`'s actor regulariser). With `sac.fixed_log_std` in the config the clone leaves the log-std alone and the critic
warm-up explores with the pinned noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class PlantarAssistRule:
    """u = clip(k * ankle + kd * ankle_velocity + bias, 0, 1) from the 8 device observations (rad, rad/s)."""

    k: float = 3.0            # 1/rad
    kd: float = 0.1           # s/rad
    bias: float = -0.1

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.array([float(np.clip(self.k * obs[0] + self.kd * obs[1] + self.bias, 0.0, 1.0))])


def collect(env, expert, steps: int, policy=None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(observations, expert actions) over `steps` control periods; executes `policy` (default the expert)."""
    act = policy or expert
    obs_l, y_l = [], []
    o, _ = env.reset(seed=seed)
    ep = 0
    for _ in range(steps):
        obs_l.append(o)
        y_l.append(expert(o))
        o, _r, term, trunc, _ = env.step(act(o))
        if term or trunc:
            ep += 1
            o, _ = env.reset(seed=seed + ep)
    return np.asarray(obs_l, dtype=np.float32), np.asarray(y_l, dtype=np.float32)


def ankle_rmse_deg(env, policy, seconds: float = 6.0) -> float:
    """Right-ankle RMSE to the reference (deg) from phase 0 (`policy` None: no assist)."""
    cfg = env.cfg
    env.cfg = dataclasses.replace(cfg, random_init_phase=False, max_episode_s=seconds + 1.0)
    try:
        o, _ = env.reset(seed=0)
        err = []
        for _ in range(int(round(seconds / cfg.control_dt))):
            o, _r, term, _t, _ = env.step(policy(o) if policy is not None else np.zeros(1))
            err.append(env.plant.data.qpos[env._aq] - env.human.ankle_reference(env.t)[0])
            if term:
                break
    finally:
        env.cfg = cfg
    return float(np.degrees(np.sqrt(np.mean(np.square(err)))))


def load_actor(actor, source: str | Path) -> None:
    """Copy the deterministic actor (latent_pi, mu) of `source` into the SB3 `actor`: an SB3 SAC zip, or an
    `afo-export` orthosis ONNX (its initializers `actor.latent_pi.*` / `actor.mu.*`, bit for bit). The
    log-std head is left as it is (the exported policy does not use it)."""
    import torch

    source = Path(source)
    if not source.is_file():
        raise FileNotFoundError(f"actor source {source} not found")
    if source.suffix == ".onnx":
        import onnx
        from onnx import numpy_helper

        init = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(source)).graph.initializer}
        state = {k[len("actor."):]: torch.as_tensor(v.copy()) for k, v in init.items() if k.startswith("actor.")}
    elif source.suffix == ".zip":
        from stable_baselines3 import SAC

        state = SAC.load(str(source), device="cpu").policy.actor.state_dict()
    else:
        raise ValueError(f"actor source {source}: use an SB3 .zip or an orthosis .onnx")
    own = actor.state_dict()
    want = {k: tuple(v.shape) for k, v in own.items() if not k.startswith("log_std")}
    got = {k: tuple(v.shape) for k, v in state.items() if not k.startswith("log_std")}
    if want != got:
        raise ValueError(f"{source}: actor layers {got} differ from the config's {want} (sac.net_arch)")
    own.update({k: v.to(own[k].dtype) for k, v in state.items() if k in want})
    actor.load_state_dict(own, strict=True)


def warm_start(config: str, severity: float, out: str | Path, steps: int = 12000, dagger_rounds: int = 1,
               rule: PlantarAssistRule = PlantarAssistRule(), log_std: float = -1.5, epochs: int = 60,
               critic_steps: int = 10000, seed: int = 0, actor_from: str | Path | None = None) -> dict:
    """The warm start (module doc). `actor_from`: an SB3 SAC zip or orthosis ONNX whose actor (same [16, 16]
    layers, e.g. a shipped policy) is taken as it is instead of cloning the rule (`load_actor`); the critics then learn its
    values at this severity with this config (a per-severity warm start of an existing actor)."""
    import torch

    from training.bc import FreezeActor, actor_policy, fit_actor
    from training.config import load_config
    from training.envs_hil_stage2 import HilStage2Env
    from training.train import build_sac, with_severity

    torch.set_num_threads(1)
    cfg = with_severity(load_config(config), severity)
    if cfg.env.physics != "hil":
        raise ValueError(f"{config}: env.physics must be 'hil' (this warm start is for the HIL Stage 2 env)")
    cfg = dataclasses.replace(cfg, run_dir=str(Path(out).with_suffix("")), seed=cfg.seed + seed)
    env = HilStage2Env(cfg.env)
    model = build_sac(cfg, env)
    actor = model.policy.actor
    if cfg.sac.fixed_log_std is not None:       # the fine-tune's exploration noise also during the critic warm-up
        log_std = None
    if actor_from is not None:
        load_actor(actor, actor_from)
        obs, y, mse, dagger_rounds = np.zeros((0, 8)), None, float("nan"), 0
    else:
        obs, y = collect(env, rule, steps, seed=seed)
        mse = fit_actor(actor, obs, y, epochs, 256, 1e-3, log_std, seed)
    for r in range(dagger_rounds):
        o2, y2 = collect(env, rule, steps // 2, policy=actor_policy(actor), seed=seed + 1000 * (r + 1))
        obs, y = np.concatenate([obs, o2]), np.concatenate([y, y2])
        mse = fit_actor(actor, obs, y, max(1, epochs // 2), 256, 1e-3, log_std, seed + r + 1)
    if cfg.sac.fixed_log_std is not None:
        from training.fast_sac import fix_log_std

        fix_log_std(model, cfg.sac.fixed_log_std)
    if critic_steps > 0:        # SAC with the actor frozen: the critics learn the cloned policy's values
        actor_state = {k: v.clone() for k, v in actor.state_dict().items()}
        model.learn(critic_steps, callback=FreezeActor(critic_steps + 1), progress_bar=False)
        actor.load_state_dict(actor_state)
        model.num_timesteps = 0
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    model.save(str(out))
    return {"out": str(out), "severity": severity, "rule": dataclasses.asdict(rule), "samples": int(len(obs)),
            "actor_from": None if actor_from is None else str(actor_from),
            "fit_mse": None if actor_from is not None else round(mse, 5), "critic_warmup_steps": critic_steps,
            "ankle_rmse_deg_6s": {"none": round(ankle_rmse_deg(env, None), 3),
                                  "rule": round(ankle_rmse_deg(env, rule), 3),
                                  "cloned_actor": round(ankle_rmse_deg(env, actor_policy(actor)), 3)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="training/configs/stage2_hil_init.yaml")
    ap.add_argument("--severity", type=float, required=True)
    ap.add_argument("--out", required=True, help="SB3 zip to write (use as init_from)")
    ap.add_argument("--steps", type=int, default=12000)
    ap.add_argument("--k", type=float, default=PlantarAssistRule.k)
    ap.add_argument("--kd", type=float, default=PlantarAssistRule.kd)
    ap.add_argument("--bias", type=float, default=PlantarAssistRule.bias)
    ap.add_argument("--critic-steps", type=int, default=15000)
    ap.add_argument("--seed", type=int, default=0, help="seed of the rule rollouts and of the SAC model")
    ap.add_argument("--actor-from", default=None,
                    help="SB3 SAC zip or orthosis ONNX whose actor to keep instead of cloning the rule")
    a = ap.parse_args(argv)
    print(json.dumps(warm_start(a.config, a.severity, a.out, a.steps, rule=PlantarAssistRule(a.k, a.kd, a.bias),
                                  critic_steps=a.critic_steps, seed=a.seed, actor_from=a.actor_from)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
