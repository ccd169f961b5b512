"""SAC training of either stage: checkpoints every N steps, resume from the latest after any stop,
TensorBoard logs, tqdm progress (reward, episode length), deterministic seeds.

Layout of a run directory (git-ignored `runs/`):
    RUN/checkpoints/sac_<steps>_steps.zip      policy + optimiser state
    RUN/checkpoints/replay_buffer_<steps>.pkl  replay buffer beside it (never committed)
    RUN/tb/                                    TensorBoard event files
    RUN/config.yaml                            the config used (copied at start)
"""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import LinearSchedule, set_random_seed
from tqdm import tqdm

from training.config import RunConfig
from training.envs import Stage1Env, make_env

_CKPT = re.compile(r"sac_(\d+)_steps\.zip$")


def latest_checkpoint(run_dir: str | Path) -> tuple[Path, int] | None:
    """(path, steps) of the newest checkpoint in RUN/checkpoints, or None."""
    d = Path(run_dir) / "checkpoints"
    found = [(p, int(m.group(1))) for p in d.glob("sac_*_steps.zip") if (m := _CKPT.search(p.name))]
    return max(found, key=lambda x: x[1]) if found else None


class CheckpointAndProgress(BaseCallback):
    """Save model + replay buffer every `every` steps (atomic rename); tqdm bar with reward/length;
    anneal the env's residual support from its start value to 0 over `anneal_steps`."""

    def __init__(self, run_dir: Path, every: int, total: int, anneal_steps: int = 0, start_scale: float = 1.0):
        super().__init__()
        self.dir = run_dir / "checkpoints"
        self.every = every
        self.total = total
        self.anneal_steps = anneal_steps
        self.start_scale = start_scale
        self.bar: tqdm | None = None
        self.ep_rewards: list[float] = []
        self.ep_lengths: list[int] = []

    def _on_training_start(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step", dynamic_ncols=True)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            ep = info.get("episode")
            if ep:
                self.ep_rewards.append(float(ep["r"]))
                self.ep_lengths.append(int(ep["l"]))
        if self.bar is not None:
            self.bar.update(1)
            if self.ep_rewards and self.num_timesteps % 200 == 0:
                self.bar.set_postfix(reward=f"{np.mean(self.ep_rewards[-10:]):.1f}",
                                     ep_len=f"{np.mean(self.ep_lengths[-10:]):.0f}")
        if self.anneal_steps > 0:
            scale = self.start_scale * max(0.0, 1.0 - self.num_timesteps / self.anneal_steps)
            env = self.training_env.envs[0].unwrapped
            env.residual_scale = scale
            if hasattr(env, "driver"):
                env.driver.residual_scale = scale
            self.logger.record("train/residual_scale", scale)
        if self.num_timesteps % self.every == 0:
            self.save()
        return True

    def save(self) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / f"sac_{self.num_timesteps}_steps.zip"
        tmp = self.dir / f"tmp_{self.num_timesteps}.zip"
        self.model.save(tmp)
        tmp.replace(path)
        buf_tmp = self.dir / f"tmp_buffer_{self.num_timesteps}.pkl"
        self.model.save_replay_buffer(buf_tmp)
        buf_tmp.replace(self.dir / f"replay_buffer_{self.num_timesteps}.pkl")
        for old in self.dir.glob("replay_buffer_*.pkl"):        # keep only the newest buffer
            if old.name != f"replay_buffer_{self.num_timesteps}.pkl":
                old.unlink()
        return path

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


def sac_class(cfg: RunConfig) -> type[SAC]:
    """`training.fast_sac.FastSAC` (same update, less overhead) when `sac.fast`, else SB3's SAC."""
    if cfg.sac.fast:
        from training.fast_sac import FastSAC

        return FastSAC
    return SAC


def action_noise(cfg: RunConfig, env):
    """`sac.action_noise` as SB3's Ornstein-Uhlenbeck noise (dt 0.01; None when unset): exploration that is
    smooth over Eq. 10's window of N actions, so the smoothness term does not punish the exploring itself."""
    an = cfg.sac.action_noise
    if not an:
        return None
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    n = int(np.prod(env.action_space.shape))
    return OrnsteinUhlenbeckActionNoise(mean=np.zeros(n), sigma=float(an["sigma"]) * np.ones(n),
                                        theta=float(an["theta"]), dt=0.01)


def build_sac(cfg: RunConfig, env) -> SAC:
    s = cfg.sac
    policy: object = "MlpPolicy"
    net_arch = (list(s.net_arch) if s.critic_net_arch is None
                else {"pi": list(s.net_arch), "qf": list(s.critic_net_arch)})
    policy_kwargs = {"net_arch": net_arch, "activation_fn": torch.nn.ReLU, "optimizer_class": torch.optim.Adam}
    if cfg.env.privileged_critic:                 # asymmetric actor-critic: the actor sees the 8 device obs only
        from training.fast_sac import AsymmetricSACPolicy

        policy = AsymmetricSACPolicy
        policy_kwargs["actor_obs"] = int(getattr(env.unwrapped, "n_device_obs", 8))
    return sac_class(cfg)(
        policy, env, learning_rate=LinearSchedule(s.learning_rate, 0.0, 1.0), gamma=s.gamma, tau=s.tau,
        train_freq=s.train_freq, gradient_steps=s.gradient_steps, batch_size=s.batch_size,
        buffer_size=s.buffer_size, learning_starts=s.learning_starts, ent_coef=s.ent_coef, n_steps=s.n_steps,
        action_noise=action_noise(cfg, env),
        policy_kwargs=policy_kwargs,
        tensorboard_log=str(Path(cfg.run_dir) / "tb"), seed=cfg.seed, verbose=0, device="cpu",
    )


def behaviour_clone(model: SAC, cfg: RunConfig, env: Stage1Env) -> dict:
    """Fast path warm start of the actor from driver (b); see training.bc."""
    from training.bc import behaviour_clone as bc_warm_start

    return bc_warm_start(model, cfg, env)


def train(cfg: RunConfig, config_path: str | Path | None = None, total_steps: int | None = None) -> Path:
    """Train (or resume) a run; returns the path of the final checkpoint."""
    torch.set_num_threads(1)            # small nets: one thread is fastest and leaves the other core free
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    if config_path is not None:
        shutil.copyfile(config_path, run / "config.yaml")
    set_random_seed(cfg.seed)
    env = Monitor(make_env(cfg.stage, cfg.env))
    env.reset(seed=cfg.seed)
    env.action_space.seed(cfg.seed)
    total = int(total_steps or cfg.total_steps)
    anchor = None
    if cfg.sac.actor_reg > 0:  # the actor the update is pulled toward: init_from's, also after a resume
        if not Path(cfg.init_from).is_file():
            raise FileNotFoundError(f"init_from {cfg.init_from} not found")
        anchor = SAC.load(cfg.init_from, device="cpu").policy.actor
    latest = latest_checkpoint(run)
    if latest is not None:
        model = sac_class(cfg).load(latest[0], env=env, device="cpu")
        buf = run / "checkpoints" / f"replay_buffer_{latest[1]}.pkl"
        if buf.is_file():
            model.load_replay_buffer(buf)
        reset = False
        model.action_noise = action_noise(cfg, env)
        if cfg.sac.fixed_log_std is not None:
            from training.fast_sac import fix_log_std

            fix_log_std(model, cfg.sac.fixed_log_std)
    else:
        model = build_sac(cfg, env)
        if cfg.init_from:                     # e.g. fine-tune the moderate policy on another severity
            if not Path(cfg.init_from).is_file():
                raise FileNotFoundError(f"init_from {cfg.init_from} not found")
            model.set_parameters(cfg.init_from, exact_match=True, device="cpu")
        if cfg.sac.fixed_log_std is not None:
            from training.fast_sac import fix_log_std

            fix_log_std(model, cfg.sac.fixed_log_std)
        if cfg.stage == "stage1" and cfg.bc:
            info = behaviour_clone(model, cfg, env.unwrapped)
            (run / "bc.json").write_text(__import__("json").dumps(info))
        reset = True
    if anchor is not None:
        from training.fast_sac import anchor_actor

        anchor_actor(model, cfg.sac.actor_reg, anchor)
    remaining = total - model.num_timesteps
    cb = CheckpointAndProgress(run, cfg.checkpoint_every, total, cfg.anneal_residual_steps,
                               cfg.env.residual_scale)
    callbacks = [cb]
    if cfg.stage == "stage1" and int(cfg.bc.get("freeze_actor_steps", 0)) > 0:
        from training.bc import FreezeActor

        callbacks.append(FreezeActor(int(cfg.bc["freeze_actor_steps"])))
    if remaining > 0:
        model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=reset, tb_log_name="sac",
                    progress_bar=False)
    cb.model = model
    cb.num_timesteps = model.num_timesteps
    final = cb.save() if remaining > 0 or latest is None else latest[0]
    return final


def with_severity(cfg: RunConfig, severity: float | None) -> RunConfig:
    if severity is None:
        return cfg
    env = dataclasses.replace(cfg.env, soleus_weakness_pct=float(severity))
    return dataclasses.replace(cfg, env=env)
