"""Training configuration: typed dataclasses, loaded from YAML once (yaml.safe_load) and validated."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hil_sim.plant import PATH_POINT_MODES


class ConfigError(ValueError):
    """A training YAML is missing, has an unknown key or a value out of range."""


@dataclass(frozen=True)
class SacConfig:
    """Table II hyperparameters (learning rate decays linearly from `learning_rate` to 0)."""

    learning_rate: float = 7.3e-4
    gamma: float = 0.99
    net_arch: tuple[int, ...] = (16, 16)
    tau: float = 0.01
    train_freq: int = 32
    gradient_steps: int = 32
    batch_size: int = 256
    buffer_size: int = 50_000
    learning_starts: int = 1000
    ent_coef: str = "auto"
    fast: bool = True                    # training.fast_sac.FastSAC: the same update with less overhead (Stage 2)
    n_steps: int = 1                     # n-step returns (SB3 NStepReplayBuffer); 1 = Table II's one-step TD
    critic_net_arch: Any = None          # critic hidden widths if not net_arch (the actor, exported, keeps net_arch)
    action_noise: Any = None             # {sigma, theta}: Ornstein-Uhlenbeck exploration noise added to the sample
    fixed_log_std: Any = None            # a number: the actor's exploration log-std pinned to it (fast_sac.fix_log_std)
    actor_reg: float = 0.0               # > 0: actor pulled toward the init_from actor with this weight (fast_sac.anchor_actor)


@dataclass(frozen=True)
class EnvConfig:
    control_dt: float = 0.005            # s, policy period
    physics_dt: float = 0.0025           # s, physics step (control_dt must be a multiple)
    max_episode_s: float = 3.7           # s (three gait cycles)
    random_init_phase: bool = True       # reference state initialisation along the cycle
    fall_height_m: float = 0.6           # pelvis height below which the episode ends
    residual_scale: float = 1.0          # pelvis residual support of the human driver / Stage 1 helper
    foot_sink_m: float = 0.005           # reference pelvis lowered so the stance foot loads the floor
    obs_delay_s: float = 0.0             # Stage 2 observation delay
    actuator_delay_s: float = 0.0        # Stage 2 pure actuator delay
    actuator_time_constant_s: float = 0.05
    actuator_max_force_n: float = 1000.0
    soleus_weakness_pct: float = 87.5    # Stage 2 severity (overridden by --severity)
    muscle: str = "soleus_r"
    physics: str = "standin"             # "standin" (training.sim_adapter) or "hil" (MujocoPlant; Stage 2: hybrid driver)
    path_points: str = "joints"          # physics "hil" only: MujocoPlant's moving muscle path points, "joints" (slide
    #                                      joints, MujocoPlant's default) or "kinematic" (hil_sim.path_points, OpenSim's way)
    stage1_orthosis: bool = False        # Stage 1 on physics "hil" only: orthosis attached, actuator never commanded
    # Stage 2: Eq. 7 as printed is always <= -9 per step (w_sd = -10 times exp(variance) >= 1), so early
    # termination would pay. A constant offset (default -w_sd = 10) is added to the per-step reward: the
    # optimal policy of a fixed-length episode is unchanged, and surviving is worth more than falling.
    reward_offset: float = 10.0
    fall_penalty: float = 0.0            # extra reward on the falling step (<= 0)
    # Stage 2 on physics "hil" only: the critics (not the actor) also see the actuator's in-flight commands and
    # states, the gait phase and the reference ankle angle/velocity (an asymmetric actor-critic: the state is
    # Markov for the critics, the actor keeps the 8 device observations; training.fast_sac.AsymmetricSACPolicy).
    privileged_critic: bool = False


@dataclass(frozen=True)
class RunConfig:
    stage: str = "stage2"
    total_steps: int = 200_000
    checkpoint_every: int = 10_000
    seed: int = 0
    run_dir: str = "runs/stage2"
    sac: SacConfig = field(default_factory=SacConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    bc: dict[str, Any] = field(default_factory=dict)        # Stage 1 fast path: behaviour cloning
    anneal_residual_steps: int = 0                           # residual_scale 1 -> 0 over these steps
    source_sha256: str = ""
    init_from: str = ""          # warm start: SB3 .zip whose weights seed a NEW run (fresh buffer, step 0)


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(names)}")
    kw = {}
    for k, v in data.items():
        f = names[k]
        if k == "net_arch":
            if not (isinstance(v, list) and v and all(isinstance(x, int) and x > 0 for x in v)):
                raise ConfigError(f"{where}.net_arch: a list of positive layer widths, got {v!r}")
            v = tuple(v)
        elif f.type in ("float",) and isinstance(v, (int, float)) and not isinstance(v, bool):
            v = float(v)
        elif f.type == "int" and not (isinstance(v, int) and not isinstance(v, bool)):
            raise ConfigError(f"{where}.{k}: integer expected, got {v!r}")
        kw[k] = v
    return cls(**kw)


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Read and validate a training YAML. `overrides` replaces env keys (e.g. soleus_weakness_pct)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config {p} not found; the shipped ones are in training/configs/")
    raw_bytes = p.read_bytes()
    try:
        raw = yaml.safe_load(raw_bytes) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    raw = dict(raw)
    sac = _build(SacConfig, raw.pop("sac", {}), "sac")
    env_raw = dict(raw.pop("env", {}))
    env_raw.update(overrides or {})
    env = _build(EnvConfig, env_raw, "env")
    cfg = _build(RunConfig, raw, str(p))
    cfg = dataclasses.replace(cfg, sac=sac, env=env, source_sha256=hashlib.sha256(raw_bytes).hexdigest())
    validate(cfg)
    return cfg


def validate(cfg: RunConfig) -> None:
    e, s = cfg.env, cfg.sac
    if cfg.stage not in ("stage1", "stage2"):
        raise ConfigError(f"stage must be stage1 or stage2, got {cfg.stage!r}")
    ratio = e.control_dt / e.physics_dt
    if e.physics_dt <= 0 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"env.control_dt ({e.control_dt}) must be a whole multiple of physics_dt ({e.physics_dt})")
    if not 0.0 <= e.soleus_weakness_pct < 100.0:
        raise ConfigError(f"env.soleus_weakness_pct must be in [0, 100), got {e.soleus_weakness_pct}")
    if e.obs_delay_s < 0 or e.actuator_delay_s < 0:
        raise ConfigError("delays must be >= 0 s")
    if e.physics not in ("standin", "hil"):
        raise ConfigError(f"env.physics must be 'standin' or 'hil', got {e.physics!r}")
    if e.path_points not in PATH_POINT_MODES:
        raise ConfigError(f"env.path_points must be one of {PATH_POINT_MODES} (hil_sim.path_points), got {e.path_points!r}")
    if s.fixed_log_std is not None and not (isinstance(s.fixed_log_std, (int, float)) and not isinstance(
            s.fixed_log_std, bool) and -20.0 <= s.fixed_log_std <= 2.0):
        raise ConfigError(f"sac.fixed_log_std must be null or a number in [-20, 2] (SB3's clamp), got {s.fixed_log_std!r}")
    if s.action_noise is not None:
        an = s.action_noise
        if not (isinstance(an, dict) and set(an) == {"sigma", "theta"}
                and all(isinstance(an[k], (int, float)) and not isinstance(an[k], bool) and an[k] > 0 for k in an)):
            raise ConfigError(f"sac.action_noise: null or {{sigma: >0, theta: >0}} (Ornstein-Uhlenbeck, dt 0.01), got {an!r}")
    if s.n_steps < 1:
        raise ConfigError(f"sac.n_steps must be >= 1, got {s.n_steps}")
    if not (isinstance(s.actor_reg, (int, float)) and not isinstance(s.actor_reg, bool)
            and math.isfinite(s.actor_reg) and s.actor_reg >= 0):
        raise ConfigError(f"sac.actor_reg must be a finite number >= 0, got {s.actor_reg!r}")
    if s.actor_reg > 0 and not (s.fast and cfg.init_from):
        raise ConfigError("sac.actor_reg > 0 needs sac.fast: true and init_from (the actor it pulls toward)")
    if s.critic_net_arch is not None and not (isinstance(s.critic_net_arch, (list, tuple)) and s.critic_net_arch
                                              and all(isinstance(x, int) and x > 0 for x in s.critic_net_arch)):
        raise ConfigError(f"sac.critic_net_arch: null or a list of positive layer widths, got {s.critic_net_arch!r}")
    if not isinstance(s.fast, bool):
        raise ConfigError(f"sac.fast must be true or false, got {s.fast!r}")
    if not isinstance(e.privileged_critic, bool):
        raise ConfigError(f"env.privileged_critic must be true or false, got {e.privileged_critic!r}")
    if e.privileged_critic and (cfg.stage != "stage2" or e.physics != "hil"):
        raise ConfigError("env.privileged_critic needs stage: stage2 and env.physics: hil (HilStage2Env)")
    if not isinstance(e.stage1_orthosis, bool):
        raise ConfigError(f"env.stage1_orthosis must be true or false, got {e.stage1_orthosis!r}")
    if e.stage1_orthosis and e.physics != "hil":
        raise ConfigError("env.stage1_orthosis needs env.physics: hil (the stand-in Stage 1 env has no orthosis option)")
    teacher = cfg.bc.get("teacher", "tracking") if isinstance(cfg.bc, dict) else None
    if teacher not in ("tracking", "balance"):
        raise ConfigError(f"bc.teacher must be 'tracking' (driver (b) TrackingDriver) or 'balance' "
                          f"(hil_sim.balance_driver.BalanceDriver), got {teacher!r}")
    if teacher == "balance" and e.physics != "hil":
        raise ConfigError("bc.teacher: balance needs env.physics: hil (BalanceDriver drives the MujocoPlant)")
    if not 0.0 <= e.residual_scale <= 1.0:
        raise ConfigError(f"env.residual_scale must be in [0, 1], got {e.residual_scale}")
    for k in ("train_freq", "gradient_steps", "batch_size", "buffer_size"):
        if getattr(s, k) <= 0:
            raise ConfigError(f"sac.{k} must be positive")
    if not 0 < s.gamma < 1 or not 0 < s.tau <= 1 or s.learning_rate <= 0:
        raise ConfigError("sac.gamma in (0,1), sac.tau in (0,1], sac.learning_rate > 0 required")
    if cfg.checkpoint_every <= 0 or cfg.total_steps <= 0:
        raise ConfigError("total_steps and checkpoint_every must be positive")
