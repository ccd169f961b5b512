"""Stage 2 on the HIL physics: the orthosis policy's task on `hil_sim.physics_plant.MujocoPlant`.

Same contract as `training.envs.Stage2Env`: the 8 device observations in `ORTHOSIS_OBSERVATION_NAMES`
order (right ankle angle/velocity, orthosis angle/velocity - here the plant's own orthosis joint, GRF
right vertical/horizontal, left vertical/horizontal in BW), one action in [0, 1] to the plant's
pneumatic actuator (its pure delay = `env.actuator_delay_s`, contraction time constant
`env.actuator_time_constant_s`, max force `env.actuator_max_force_n`), reward Eq. 7-10 via
`training.rewards.orthosis_reward` (+ the config's reward offset / fall penalty), observation delay.

The plant: scaled gait10dof18musc with the orthosis (weld + bushing, cable actuator), Hunt-Crossley foot
spheres, EFM cuff pHRI, moving muscle path points per `env.path_points` (kinematic in the shipped configs:
OpenSim's moving path points, `hil_sim.path_points`; joints: the conversion's slide joints); the weakened muscle (`env.muscle`, default right soleus) at `soleus_weakness_pct`.
The human: `hil_sim.hybrid_driver.AnkleMuscleDriver` - springs on pelvis, hips, knees and left ankle,
the right ankle by its own Hill muscles with the HEALTHY forces (it does not compensate the weakness and
never reads the orthosis); its gains are those of `hil_sim/hybrid_driver.yaml`, the same as the demo's. pHRI: the plant's EFM cuff force on the human (orthosis local x/y), in BW,
in `info["phri_bw"]`. Chosen by `env.physics: hil` for stage2 (`training.envs.make_env`).

Random initial phase: the driver runs on a shifted clock (`_PhaseShift`), so the plant starts on the
reference state at that phase. Time `env.t` is the reference time (s since a right heel strike).
"""

from __future__ import annotations

import collections

import gymnasium as gym
import mujoco
import numpy as np

from hil_sim.drivers import CoordinateMap
from training.config import EnvConfig
from training.observations import delayed_observation, orthosis_observation
from training.rewards import OrthosisRewardWeights, orthosis_reward

PLANT_DESCRIPTION = ("hil_sim.physics_plant.MujocoPlant (Hunt-Crossley feet, orthosis with EFM cuff, pneumatic "
                     "actuator) with hil_sim.hybrid_driver.AnkleMuscleDriver")


class _PhaseShift:
    """The plant's driver: an AnkleMuscleDriver on the clock t + t0 (random initial phase)."""

    def __init__(self, inner):
        self.inner = inner
        self.t0 = 0.0
        self.coords = inner.coords

    def target(self, t: float):
        return self.inner.target(t + self.t0)

    def phase(self, t: float) -> float:
        return self.inner.phase(t + self.t0)

    def reset(self, model, data) -> None:
        self.inner.reset(model, data)
        inner = self.inner
        # contact-timed feed-forward: start as if the reference's last right heel strike was the touchdown
        t0 = self.t0
        inner._t_touchdown = t0 - (t0 % inner._period)
        inner._swing = bool(inner.reference.grf(t0)[0][1] < 20.0)

    def act(self, model, data, t: float) -> np.ndarray:
        return self.inner.act(model, data, t + self.t0)


class _SimView:
    """What `training.evaluate` reads from `env.sim` (the stand-in's interface) on the plant."""

    def __init__(self, env: HilStage2Env):
        self._env = env
        self.model, self.data = env.plant.model, env.plant.data
        self.body_weight_n = env.plant.body_weight
        self.pHRI_model = "EFM (hil_sim.efm) between the orthosis cuff mesh and the shin spheres"

    def q(self) -> np.ndarray:
        return self.data.qpos[self._env.coords.qadr].copy()

    def qd(self) -> np.ndarray:
        return self.data.qvel[self._env.coords.dadr].copy()

    def grf(self) -> tuple[np.ndarray, np.ndarray]:
        g = self._env.plant.grf()
        return g[0].copy(), g[1].copy()

    def cuff_force(self) -> np.ndarray:
        """(fx, fy) N on the human, orthosis local frame."""
        return self._env.plant.cuff_force_local[:2].copy()

    def assist_torque(self) -> float:
        p = self._env.plant
        return float(p.data.qfrc_actuator[p._orth_v])

    def pelvis_height(self) -> float:
        return float(self.data.xpos[self.model.body("pelvis").id][2])


class HilStage2Env(gym.Env):
    """Stage 2 on the HIL plant (see module doc)."""

    metadata = {"render_modes": []}
    model_description = PLANT_DESCRIPTION

    def __init__(self, cfg: EnvConfig | None = None, weights: OrthosisRewardWeights | None = None):
        from hil_sim.actuator import PneumaticParams
        from hil_sim.hybrid_driver import AnkleMuscleDriver
        from hil_sim.model import ModelVariant
        from hil_sim.physics_plant import MujocoPlant
        from training.envs import shared_reference

        super().__init__()
        cfg = cfg or EnvConfig()
        self.cfg = cfg
        self.ref = shared_reference()
        self.weights = weights or OrthosisRewardWeights()
        variant = ModelVariant(weakness={cfg.muscle: cfg.soleus_weakness_pct} if cfg.soleus_weakness_pct > 0 else {},
                               orthosis=True, actuator_max_force=cfg.actuator_max_force_n, timestep=cfg.physics_dt)
        act = PneumaticParams(max_force=cfg.actuator_max_force_n, delay_s=cfg.actuator_delay_s,
                              contraction_time_constant_s=cfg.actuator_time_constant_s)
        self.plant = MujocoPlant(variant, actuator=act, path_points=cfg.path_points)
        self.model_description = f"{PLANT_DESCRIPTION}; muscle path points: {cfg.path_points}"
        m = self.plant.model
        self.human = AnkleMuscleDriver(m, self.ref, weakness=variant.weakness)
        self.driver = _PhaseShift(self.human)
        self.driver_name = type(self.human).__name__
        self.plant.driver = self.driver
        self.plant.control_every = 1
        self.coords = CoordinateMap(m)
        self._ankle = self.coords.index("ankle_angle_r")
        self.substeps = int(round(cfg.control_dt / float(m.opt.timestep)))
        self.max_steps = int(round(cfg.max_episode_s / cfg.control_dt))
        self.sim = _SimView(self)
        self.body_weight_n = self.plant.body_weight
        act_fifo = len(self.plant.actuator._fifo)
        self._fifo_pick = np.arange(act_fifo)[self.substeps - 1::self.substeps] if act_fifo else np.zeros(0, int)
        self.n_device_obs = 8
        self.n_privileged = (len(self._fifo_pick) + 6) if cfg.privileged_critic else 0
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(8 + self.n_privileged,), dtype=np.float32)
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self._obs_delay = int(round(cfg.obs_delay_s / cfg.control_dt))
        self._obs_buf: collections.deque[np.ndarray] = collections.deque(maxlen=self._obs_delay + 1)
        self._actions: collections.deque[float] = collections.deque(maxlen=self.weights.window)
        self.mask: np.ndarray | None = None
        self.residual_scale = 0.0                  # no pelvis residual of a tracking driver (API parity)
        p = self.plant
        self._aq, self._av = p._ankle_q, p._ankle_v
        self._oq, self._ov = p._orth_q, p._orth_v
        self.t0 = self.t = 0.0
        self.steps = 0

    # --- what training.evaluate uses -----------------------------------------------------------------
    def reference_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        q, qd, _ = self.human.target(t)
        return q, qd

    def true_observation(self) -> np.ndarray:
        d = self.plant.data
        g = self.plant.grf()
        return orthosis_observation(d.qpos[self._aq], d.qvel[self._av], d.qpos[self._oq], d.qvel[self._ov],
                                    g[0], g[1], self.body_weight_n)

    def _observe(self) -> np.ndarray:
        o = delayed_observation(self._obs_buf, self.true_observation(), self.mask)
        return np.concatenate([o, self.privileged_observation()]).astype(np.float32) if self.n_privileged else o

    def privileged_observation(self) -> np.ndarray:
        """What only the critics see (`env.privileged_critic`): the commands in the actuator's delay line
        (one per control period, oldest first: they act on the ankle within the next `actuator_delay_s` and
        hold the last actions Eq. 10 scores), its excitation and activation (0..1), sin/cos of the gait
        phase and the reference right-ankle angle (rad) and velocity (rad/s, / 10) the reward tracks."""
        act = self.plant.actuator
        fifo = np.asarray(act._fifo, dtype=float)
        line = np.roll(fifo, -act._head)[self._fifo_pick] if fifo.size else fifo
        ph = 2.0 * np.pi * float(self.ref.phase(self.t))
        q_ref, qd_ref, _ = self.human.ankle_reference(self.t)
        return np.concatenate([line, [act.excitation, act.activation, np.sin(ph), np.cos(ph), q_ref, 0.1 * qd_ref]])

    def phri_bw(self) -> tuple[float, float]:
        return self.plant.phri_bw()

    # --- gym ------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        phase = float(self.np_random.uniform(0.0, 1.0)) if self.cfg.random_init_phase else 0.0
        self.t0 = self.t = phase * self.ref.period
        self.steps = 0
        self.driver.t0 = self.t0
        self.plant.reset(seed)
        d = self.plant.data
        d.act[self.human._mus] = 0.0
        mujoco.mj_forward(self.plant.model, d)
        self._obs_buf.clear()
        self._actions.clear()
        self._actions.extend([0.0] * self.weights.window)
        o = self._observe()
        while len(self._obs_buf) < self._obs_buf.maxlen:
            self._obs_buf.appendleft(self._obs_buf[0])
        return o, {"phase": float(self.ref.phase(self.t)), "driver": self.driver_name}

    def step(self, action):
        u = float(np.clip(np.asarray(action, dtype=float).reshape(-1)[0], 0.0, 1.0))
        if not np.isfinite(u):
            u = 0.0
        p = self.plant
        p.set_actuator_command(u)
        p.step(self.substeps)
        self.t = self.t0 + p.time
        self.steps += 1
        self._actions.append(u)
        d = p.data
        q_ref, qd_ref, _ = self.human.ankle_reference(self.t)
        reward, terms = orthosis_reward(q_ref, float(d.qpos[self._aq]), qd_ref, float(d.qvel[self._av]),
                                        np.array(self._actions), self.weights)
        fallen = bool(p.fallen)
        eq7 = reward
        reward = eq7 + self.cfg.reward_offset + (self.cfg.fall_penalty if fallen else 0.0)
        info = {"terms": terms, "reward_eq7": eq7, "assist_torque": self.sim.assist_torque(),
                "time_walked": self.steps * self.cfg.control_dt, "phri_bw": p.phri_bw(),
                "residual": np.zeros(3)}
        obs = self._observe()
        return obs, float(reward), fallen, self.steps >= self.max_steps, info


def multi_start_rmse(policy_paths, severity: float, seeds=(11, 12, 13, 14), seconds: float = 6.0,
                     config: str = "training/configs/stage2_hil.yaml", baseline: bool = True) -> dict:
    """Right-ankle RMSE (deg) to the reference from several random initial phases (reset seeds), each
    `seconds` long, without assistance ("none") and with each ONNX/zip policy: a less start-dependent
    figure than the single phase-0 run of `afo-train eval` (the walk is chaotic: float32 vs float64
    policies give RMSEs 0.1-0.2 deg apart over 10 s). Per policy: the mean and the worst start, the RMSE
    of every start, the seconds walked of every start (a fall ends a start early) and the worst start's
    ratio to the unassisted RMSE of the same start (`worst_ratio_to_unassisted`; `baseline=False` skips the
    unassisted runs)."""
    import dataclasses

    from training.config import load_config
    from training.evaluate import load_policy

    cfg = dataclasses.replace(load_config(config).env, soleus_weakness_pct=float(severity), max_episode_s=seconds)
    env = HilStage2Env(cfg)
    out: dict = {"omega_pct": float(severity), "seeds": list(seeds), "seconds": seconds}
    for name in (["none"] if baseline else []) + list(map(str, policy_paths)):
        pol = None if name == "none" else load_policy(name)
        per, walked, eq7, smooth = [], [], [], []
        for seed in seeds:
            o, _ = env.reset(seed=seed)
            err = []
            for _ in range(int(round(seconds / cfg.control_dt))):
                o, _r, term, trunc, info = env.step(pol(o) if pol is not None else np.zeros(1))
                err.append(env.plant.data.qpos[env._aq] - env.human.ankle_reference(env.t)[0])
                eq7.append(info["reward_eq7"])
                smooth.append(info["terms"]["smooth"])
                if term or trunc:
                    break
            per.append(round(float(np.degrees(np.sqrt(np.mean(np.square(err))))), 3))
            walked.append(round(env.steps * cfg.control_dt, 3))
        res = {"mean_rmse_deg": round(float(np.mean(per)), 3), "worst_rmse_deg": float(max(per)),
               "per_start_rmse_deg": per, "seconds_walked": walked, "fell": bool(min(walked) < seconds - 1e-9),
               "mean_reward_eq7": round(float(np.mean(eq7)), 4), "mean_smooth_term": round(float(np.mean(smooth)), 5)}
        if name != "none" and baseline:
            base = out["none"]["per_start_rmse_deg"]
            res["worst_ratio_to_unassisted"] = round(max(a / b for a, b in zip(per, base)), 3)
        out[name] = res
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="multi-start ankle RMSE on the HIL Stage 2 env")
    ap.add_argument("--severity", type=float, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13, 14])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--config", default="training/configs/stage2_hil.yaml")
    ap.add_argument("policies", nargs="*")
    a = ap.parse_args()
    print(json.dumps(multi_start_rmse(a.policies, a.severity, tuple(a.seeds), a.seconds, a.config)))
