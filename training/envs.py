"""Gymnasium environments of the two training stages on the training model (training.sim_adapter).

Stage1Env: healthy human, 37-dim observation, 18 excitations in [0, 1], reward Eq. 2-6, reference state
initialisation (random phase), early termination on falls; optional pelvis residual support (a PD
spring to the reference pelvis, scaled by `residual_scale`, annealable) for the fast path.

Stage2Env: weakened muscle (default right soleus, omega %), orthosis actuator on the right ankle, the
human driven by a fixed driver that acts as for the healthy body (TrackingDriver with the healthy
muscle model unless a pi_human ONNX driver is given), 8 device observations, 1 action in [0, 1],
reward Eq. 7-10, configurable observation and actuator delays.
"""

from __future__ import annotations

import collections
import dataclasses

import gymnasium as gym
import mujoco
import numpy as np

from hil_sim.drivers import TrackingDriver, TrackingGains, ground_alignment, ground_height_profile
from hil_sim.reference import COORDINATES, ReferenceGait
from training.config import EnvConfig
from training.observations import (
    HUMAN_ANGLE_JOINTS,
    delayed_observation,
    human_observation,
    orthosis_observation,
)
from training.rewards import HumanRewardWeights, OrthosisRewardWeights, human_reward, orthosis_reward
from training.sim_adapter import HUMAN_JOINTS, OrthosisParams, Sim, SimConfig

_REFERENCE: ReferenceGait | None = None


def shared_reference() -> ReferenceGait:
    """The reference gait, loaded once per process."""
    global _REFERENCE
    if _REFERENCE is None:
        _REFERENCE = ReferenceGait()
    return _REFERENCE


class _Base(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, cfg: EnvConfig, orthosis: bool, weakness_pct: float):
        super().__init__()
        self.cfg = cfg
        self.ref = shared_reference()
        p = OrthosisParams(max_force_n=cfg.actuator_max_force_n, delay_s=cfg.actuator_delay_s,
                           time_constant_s=cfg.actuator_time_constant_s)
        self.sim = Sim(SimConfig(soleus_weakness_pct=weakness_pct, muscle=cfg.muscle, orthosis=orthosis,
                                 orthosis_params=p, timestep=cfg.physics_dt))
        foot_r = [self.sim.model.geom(f"foot_r_{k}").id for k in range(3)]
        foot_l = [self.sim.model.geom(f"foot_l_{k}").id for k in range(3)]
        _median, self.ground_speed = ground_alignment(self.sim.model, self.ref, foot_r, foot_l)
        profile = ground_height_profile(self.sim.model, self.ref, foot_r + foot_l)
        sink = cfg.foot_sink_m
        self.ground_offset = lambda t: profile(t) - sink       # pelvis_ty offset (m), phase dependent
        self.substeps = int(round(cfg.control_dt / cfg.physics_dt))
        self.max_steps = int(round(cfg.max_episode_s / cfg.control_dt))
        self._ang = np.array([HUMAN_JOINTS.index(j) for j in HUMAN_ANGLE_JOINTS])
        self._ref_ang = np.array([COORDINATES.index(j) for j in HUMAN_ANGLE_JOINTS])
        self._ref_ind = np.array([COORDINATES.index(j) for j in HUMAN_JOINTS])
        self._ankle = HUMAN_JOINTS.index("ankle_angle_r")
        self.t0 = 0.0
        self.t = 0.0
        self.steps = 0

    def reference_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        q = self.ref.q(t)[self._ref_ind]
        qd = self.ref.qd(t)[self._ref_ind]
        q[HUMAN_JOINTS.index("pelvis_tx")] += self.ground_speed * t
        qd[HUMAN_JOINTS.index("pelvis_tx")] += self.ground_speed
        q[HUMAN_JOINTS.index("pelvis_ty")] += self.ground_offset(t)
        return q, qd

    def _reset_pose(self, seed: int | None) -> None:
        phase = float(self.np_random.uniform(0.0, 1.0)) if self.cfg.random_init_phase else 0.0
        self.t0 = phase * self.ref.period
        self.t = self.t0
        self.steps = 0
        q, qd = self.reference_state(self.t)
        self.sim.set_pose(q, qd, act=self.ref.excitations(self.t))

    def _fallen(self) -> bool:
        d = self.sim.data
        return bool(not np.isfinite(d.qpos).all() or self.sim.pelvis_height() < self.cfg.fall_height_m)


class Stage1Env(_Base):
    """Stage 1: the agent drives the 18 muscles of the healthy model."""

    def __init__(self, cfg: EnvConfig | None = None, weights: HumanRewardWeights | None = None):
        cfg = cfg or EnvConfig(soleus_weakness_pct=0.0)
        super().__init__(cfg, orthosis=False, weakness_pct=0.0)
        self.weights = weights or HumanRewardWeights()
        self.residual_scale = cfg.residual_scale
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(37,), dtype=np.float32)
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(18,), dtype=np.float32)
        self._pel = np.array([HUMAN_JOINTS.index(n) for n in ("pelvis_tx", "pelvis_ty", "pelvis_tilt")])

    def observation(self) -> np.ndarray:
        s = self.sim
        q, qd = s.q(), s.qd()
        gr, gl = s.grf()
        return human_observation(s.data.act[s.muscle_ids], q[self._ang], qd[self._ang], s.pelvis_velocity(),
                                 gr, gl, s.body_weight_n)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self._reset_pose(seed)
        return self.observation(), {"phase": float(self.ref.phase(self.t))}

    def _support(self) -> None:
        """Pelvis residual support: PD to the reference pelvis (N, N, N*m), scaled by residual_scale."""
        s = self.sim
        d = s.data
        d.qfrc_applied[:] = 0.0
        if self.residual_scale <= 0.0:
            return
        q_ref, qd_ref = self.reference_state(self.t)
        dof = s.dadr[self._pel]
        kp = np.array([2000.0, 8000.0, 800.0])
        kd = np.array([200.0, 800.0, 80.0])
        f = kp * (q_ref[self._pel] - s.q()[self._pel]) + kd * (qd_ref[self._pel] - s.qd()[self._pel])
        f[1] += s.body_weight_n * 0.5
        d.qfrc_applied[dof] = self.residual_scale * f

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=float), 0.0, 1.0)
        self._support()
        self.sim.step(a, self.substeps)
        self.t += self.cfg.control_dt
        self.steps += 1
        s = self.sim
        q_ref, qd_ref = self.reference_state(self.t)
        q, qd = s.q(), s.qd()
        reward, terms = human_reward(q_ref[self._ang], q[self._ang], qd_ref[self._ang], qd[self._ang],
                                     qd_ref[HUMAN_JOINTS.index("pelvis_tx")], s.pelvis_velocity(),
                                     self.ref.excitations(self.t), s.data.act[s.muscle_ids], self.weights)
        fallen = self._fallen()
        obs = self.observation() if not fallen or np.isfinite(s.data.qpos).all() else np.zeros(37, np.float32)
        obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
        info = {"terms": terms, "time_walked": self.steps * self.cfg.control_dt}
        return obs, (0.0 if fallen else reward), fallen, self.steps >= self.max_steps, info


class Stage2Env(_Base):
    """Stage 2: the agent commands the orthosis actuator of the weakened model (1 action, 0..1)."""

    def __init__(self, cfg: EnvConfig | None = None, weights: OrthosisRewardWeights | None = None,
                 human_driver=None, gains: TrackingGains | None = None):
        cfg = cfg or EnvConfig()
        super().__init__(cfg, orthosis=True, weakness_pct=cfg.soleus_weakness_pct)
        weights = weights or OrthosisRewardWeights()
        self.weights = weights
        sim = self.sim
        gains = gains or TrackingGains(residual_scale=cfg.residual_scale)
        # the driver acts as for the HEALTHY body: frozen healthy max isometric forces
        healthy = sim.model.actuator_gainprm.copy()
        healthy[:, 2] = sim.healthy_gain
        self.driver = human_driver or TrackingDriver(sim.model, self.ref, gains, ground_offset=self.ground_offset,
                                                     ground_speed=self.ground_speed, healthy_gainprm=healthy,
                                                     control_dt=cfg.control_dt)
        self.driver_name = type(self.driver).__name__
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float32)
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self._obs_delay = int(round(cfg.obs_delay_s / cfg.control_dt))
        self._obs_buf: collections.deque[np.ndarray] = collections.deque(maxlen=self._obs_delay + 1)
        self._actions: collections.deque[float] = collections.deque(maxlen=weights.window)
        self.mask: np.ndarray | None = None       # observation masking (relevance analysis)

    def true_observation(self) -> np.ndarray:
        s = self.sim
        q, qd = s.q(), s.qd()
        gr, gl = s.grf()
        # the stand-in orthosis joint is rigidly the ankle: same angle and velocity
        return orthosis_observation(q[self._ankle], qd[self._ankle], q[self._ankle], qd[self._ankle], gr, gl,
                                    s.body_weight_n)

    def _observe(self) -> np.ndarray:
        return delayed_observation(self._obs_buf, self.true_observation(), self.mask)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self._reset_pose(seed)
        self.driver.reset()
        scratch = getattr(self.driver, "_scratch", None)        # TrackingDriver's prediction copy: its
        if scratch is not None:                                 # solver warm start made episodes depend on
            mujoco.mj_resetData(self.driver._im, scratch)       # the previous one (eval not reproducible)
        self._obs_buf.clear()
        self._actions.clear()
        self._actions.extend([0.0] * self.weights.window)
        o = self._observe()
        while len(self._obs_buf) < self._obs_buf.maxlen:
            self._obs_buf.appendleft(self._obs_buf[0])
        return o, {"phase": float(self.ref.phase(self.t)), "driver": self.driver_name}

    def _human_act(self) -> np.ndarray:
        """The fixed human driver's excitations, computed BLIND to the orthosis torque.

        The TrackingDriver predicts accelerations from a copy of the plant state including data.ctrl;
        with the orthosis cable's ctrl in it, the driver 'sees' the assist torque and cancels it with
        tib_ant (measured: u = 1 gave -60 N*m and tib_ant rose to +62 N*m, the ankle did not move).
        A fixed pi_human observes kinematics only, and hil_sim's driver internal model has no orthosis,
        so the cable ctrl is hidden from the driver's prediction (it is re-applied by Sim.step before
        every physics step, so the physics is unchanged).
        """
        s = self.sim
        d = s.data
        saved = float(d.ctrl[s.orthosis_id])
        d.ctrl[s.orthosis_id] = 0.0
        try:
            return self.driver.act(s.model, d, self.t)
        finally:
            d.ctrl[s.orthosis_id] = saved

    def step(self, action):
        u = float(np.clip(np.asarray(action, dtype=float).reshape(-1)[0], 0.0, 1.0))
        s = self.sim
        s.set_orthosis_command(u)
        excit = self._human_act()
        s.step(excit, self.substeps)
        self.t += self.cfg.control_dt
        self.steps += 1
        self._actions.append(u)
        q_ref, qd_ref = self.reference_state(self.t)
        reward, terms = orthosis_reward(q_ref[self._ankle], s.q()[self._ankle], qd_ref[self._ankle],
                                        s.qd()[self._ankle], np.array(self._actions), self.weights)
        fallen = self._fallen()
        eq7 = reward
        reward = eq7 + self.cfg.reward_offset + (self.cfg.fall_penalty if fallen else 0.0)
        info = {"terms": terms, "reward_eq7": eq7, "assist_torque": s.assist_torque(), "time_walked": self.steps * self.cfg.control_dt,
                "residual": getattr(self.driver, "last_residual", np.zeros(3)).copy()}
        return self._observe(), reward, fallen, self.steps >= self.max_steps, info


def make_env(stage: str, cfg: EnvConfig):
    if stage == "stage1":
        if cfg.physics == "hil":                       # Stage 1 on the HIL physics (MujocoPlant)
            from training.envs_plant import PlantStage1Env

            return PlantStage1Env(dataclasses.replace(cfg, soleus_weakness_pct=0.0))
        return Stage1Env(dataclasses.replace(cfg, soleus_weakness_pct=0.0))
    if stage == "stage2":
        if cfg.physics == "hil":                       # Stage 2 on the HIL physics (MujocoPlant, hybrid driver)
            from training.envs_hil_stage2 import HilStage2Env

            return HilStage2Env(cfg)
        return Stage2Env(cfg)
    raise ValueError(f"stage must be 'stage1' or 'stage2', got {stage!r}")
