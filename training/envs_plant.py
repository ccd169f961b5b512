"""Stage 1 on the HIL physics: the same task as `training.envs.Stage1Env` (37 obs, 18 excitations,
reward Eq. 2-6, reference state initialisation, early termination on falls, annealable pelvis support),
but stepping `hil_sim.physics_plant.MujocoPlant` (scaled gait10dof18musc, Hunt-Crossley foot spheres,
healthy) - the plant driver (a) runs in. Chosen by `env.physics: hil` in the YAML. `env.path_points`
("joints" default, or "kinematic": `hil_sim.path_points`) and `env.stage1_orthosis` (default false;
true: the orthosis attached with its actuator never commanded, as the balance-driver bench runs)
choose the plant.

The observation is `hil_sim.drivers.HumanObserver` on the plant's own GRFs: bit-for-bit what
`OnnxPolicyDriver` feeds the exported policy in the HIL simulator. The expert for behaviour cloning
(`expert()`) is driver (b) with the plant's contact-aware healthy internal model; `balance_teacher()`
instead puts `hil_sim.balance_driver.BalanceDriver` inside the plant's step loop (called every control
period on whatever state the plant is in, so its contact-phase machine follows the student too).
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import mujoco
import numpy as np

from hil_sim.drivers import (
    HUMAN_ANGLE_JOINTS,
    CoordinateMap,
    HumanObserver,
    TrackingDriver,
    TrackingGains,
    ground_alignment,
    ground_height_profile,
    healthy_internal_model,
)
from hil_sim.reference import MUSCLES
from training.config import EnvConfig
from training.rewards import HumanRewardWeights, human_reward

_FEET_R = ("hc_r_heel", "hc_r_fore", "hc_r_toe")
_FEET_L = ("hc_l_heel", "hc_l_fore", "hc_l_toe")


class _HeldAction:
    """The plant's driver: returns the excitations the env set for this control period.

    With a `teacher` (BalanceDriver, same control_dt) its act() runs every control period at the
    plant's driver call (after mj_step1 and the contact pass); its excitations are kept in `label`
    and applied instead of `action` while `action is None` (the teacher drives)."""

    def __init__(self, control_dt: float):
        self.control_dt = control_dt
        self.action: np.ndarray | None = np.zeros(len(MUSCLES))
        self.teacher = None
        self.label = np.zeros(len(MUSCLES))

    def reset(self):
        if self.teacher is not None:
            self.teacher.reset()

    def act(self, model, data, t):
        if self.teacher is not None:
            self.label = np.asarray(self.teacher.act(model, data, t), dtype=float).copy()
        return self.label if self.action is None else self.action


class _SimView:
    """The part of `training.sim_adapter.Sim`'s interface that bc / evaluate use, on the plant."""

    def __init__(self, env: PlantStage1Env):
        self._env = env
        self.model, self.data = env.model, env.data
        self.dadr = env.coords.dadr
        self.qadr = env.coords.qadr
        self.muscle_ids = env.muscle_ids
        self.body_weight_n = env.body_weight_n
        self.pHRI_model = ("orthosis attached, actuator off (EFM cuff)" if env.cfg.stage1_orthosis
                           else "none (Stage 1: no orthosis)")

    def q(self) -> np.ndarray:
        return self._env.q()

    def qd(self) -> np.ndarray:
        return self._env.qd()

    def grf(self) -> tuple[np.ndarray, np.ndarray]:
        return self._env.grf()

    def pelvis_height(self) -> float:
        return float(self.data.xpos[self.model.body("pelvis").id][2])

    def pelvis_velocity(self) -> float:
        return float(self.data.qvel[self.dadr[self._env._tx]])


class PlantStage1Env(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, cfg: EnvConfig | None = None, weights: HumanRewardWeights | None = None):
        from hil_sim.model import ModelVariant
        from hil_sim.physics_plant import MujocoPlant
        from training.envs import shared_reference

        super().__init__()
        cfg = cfg or EnvConfig(soleus_weakness_pct=0.0)
        self.cfg = cfg
        self.ref = shared_reference()
        self.weights = weights or HumanRewardWeights()
        self.residual_scale = cfg.residual_scale
        self._held = _HeldAction(cfg.control_dt)
        self.plant = MujocoPlant(ModelVariant(weakness={}, orthosis=bool(cfg.stage1_orthosis), timestep=cfg.physics_dt),
                                 driver=self._held, path_points=cfg.path_points)
        self.model_description = (
            f"hil_sim.physics_plant.MujocoPlant (Hunt-Crossley feet, healthy, "
            f"{'orthosis attached, actuator off' if cfg.stage1_orthosis else 'no orthosis'}, "
            f"path points: {cfg.path_points})")
        m = self.plant.model
        self.model, self.data = m, self.plant.data
        self.coords = CoordinateMap(m)
        fr = [m.geom(n).id for n in _FEET_R]
        fl = [m.geom(n).id for n in _FEET_L]
        _off, self.ground_speed = ground_alignment(m, self.ref, fr, fl)
        profile = ground_height_profile(m, self.ref, fr + fl)
        sink = cfg.foot_sink_m
        self.ground_offset = lambda t: profile(t) - sink
        self.observer = HumanObserver(m, grf=self.plant.grf)
        self.muscle_ids = self.observer.muscles
        self.substeps = int(round(cfg.control_dt / float(m.opt.timestep)))
        self.max_steps = int(round(cfg.max_episode_s / cfg.control_dt))
        self._ang = np.array([self.coords.index(j) for j in HUMAN_ANGLE_JOINTS])
        self._pel = np.array([self.coords.index(n) for n in ("pelvis_tx", "pelvis_ty", "pelvis_tilt")])
        self._tx = self.coords.index("pelvis_tx")
        self.body_weight_n = self.plant.body_weight
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(37,), dtype=np.float32)
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(18,), dtype=np.float32)
        self.sim = _SimView(self)
        self.t0 = self.t = 0.0
        self.steps = 0
        self._start = None                   # set_start_reference: another reference's state at reset

    # the interface training.bc / evaluate use -----------------------------------------------------
    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return TrackingDriver.target(self, t)          # reference on this floor (offset profile, speed)

    @property
    def reference(self):
        return self.ref

    def reference_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        q, qd, _ = self.target(t)
        return q, qd

    def set_start_reference(self, reference=None) -> None:
        """Start episodes (`reset`) in the state of `reference` (a `ReferenceGait`, e.g.
        `training.reference_fit.FittedReference`, put on this floor as the env's own) instead of the env's
        reference; rewards and every metric stay on the env's reference. None: back to the env's own."""
        if reference is None:
            self._start = None
            return
        feet = [self.model.geom(n).id for n in _FEET_R + _FEET_L]
        profile = ground_height_profile(self.model, reference, feet)
        sink = self.cfg.foot_sink_m
        ci = self.coords.ref_index
        tx = self._tx

        def state(t: float) -> tuple[np.ndarray, np.ndarray]:
            q = reference.q(t)[ci]
            qd = reference.qd(t)[ci].copy()
            q_own, qd_own = self.reference_state(t)
            q[tx], qd[tx] = q_own[tx], qd_own[tx]            # forward position and speed as the env's own
            q[self.coords.index("pelvis_ty")] += profile(t) - sink
            return q, qd
        self._start = state

    def q(self) -> np.ndarray:
        return self.data.qpos[self.coords.qadr].copy()

    def qd(self) -> np.ndarray:
        return self.data.qvel[self.coords.dadr].copy()

    def grf(self) -> tuple[np.ndarray, np.ndarray]:
        g = self.plant.grf()
        return g[0].copy(), g[1].copy()

    def expert(self, gains: TrackingGains | None = None) -> TrackingDriver:
        """Driver (b) for behaviour cloning: contact-aware healthy internal model, own residual off."""
        gains = dataclasses.replace(gains or TrackingGains(), residual_scale=0.0)
        return TrackingDriver(self.model, self.ref, gains,
                              ground_offset=self.ground_offset, ground_speed=self.ground_speed,
                              internal_model=healthy_internal_model(self.model), control_dt=self.cfg.control_dt)

    def balance_teacher(self, gains=None, options=None):
        """Attach `hil_sim.balance_driver.BalanceDriver` (healthy model, `gains`: BalanceGains or None
        for its defaults, control_dt = env.control_dt, the compiled muscle solver) as the plant-loop
        teacher; returns it. `options` (`training.stage1_teacher.UprightOptions`): the
        `UprightBalanceDriver` subclass with those stance-leg additions instead.
        `step(None)` then lets it drive; `info["teacher_action"]` is its excitation (18, 0..1) for the
        state the observation of that step was taken in."""
        from hil_sim.balance_driver import BalanceDriver, BalanceGains

        if self._held.teacher is None:
            if options is not None:
                from training.stage1_teacher import attach

                return attach(self, gains or BalanceGains(), options)
            self._held.teacher = BalanceDriver(self.model, self.ref, gains=gains or BalanceGains(),
                                               control_dt=self.cfg.control_dt, foot_sink_m=self.cfg.foot_sink_m,
                                               solver="c")
        return self._held.teacher

    def _sync_teacher(self) -> None:
        """Start the teacher's contact-phase machine at the env's reference time (stance leg from the
        reference's heel strikes) and zero its applied-force memory (the env zeroed qfrc_applied)."""
        tch = self._held.teacher
        if tch is None:
            return
        from hil_sim.balance_driver import LEFT, RIGHT

        tch.reset()
        pm = tch.phase_machine
        t_ref = self.t % self.ref.period
        stance = RIGHT if (t_ref - pm.t_strike[RIGHT]) % pm.period < pm.step_s[RIGHT] else LEFT
        pm.reset(self.plant.time, stance, t_ref)
        tch.t_ref, tch.stance = t_ref, stance

    def observation(self) -> np.ndarray:
        return self.observer(self.model, self.data, self.t)

    # gym ---------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        phase = float(self.np_random.uniform(0.0, 1.0)) if self.cfg.random_init_phase else 0.0
        self.t0 = self.t = phase * self.ref.period
        self.steps = 0
        p, d = self.plant, self.data
        p.reset()
        q, qd = (self._start or self.reference_state)(self.t)
        self.coords.set_state(d, q, qd)
        d.act[self.muscle_ids] = self.ref.excitations(self.t)
        d.qfrc_applied[:] = 0.0
        if p.has_orthosis:                   # the orthosis joint on the ankle, as MujocoPlant.reset does
            d.qpos[p._orth_q] = d.qpos[p._ankle_q]
            d.qvel[p._orth_v] = d.qvel[p._ankle_v]
        if p._pp is not None:                # kinematic path points follow the new pose
            p._pp.pre(self.model, d)
        mujoco.mj_forward(self.model, d)
        if p._pp is not None:
            p._pp.post(self.model, d)
        p._bad_qacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        p.foot_forces[:] = 0.0
        self._held.action = self.ref.excitations(self.t).copy()
        self._sync_teacher()
        return self.observation(), {"phase": float(self.ref.phase(self.t))}

    def _support(self) -> None:
        """Pelvis support PD to the reference pelvis (N, N, N*m) scaled by residual_scale (as Stage1Env)."""
        d = self.data
        dof = self.coords.dadr[self._pel]
        d.qfrc_applied[dof] = 0.0
        if self.residual_scale <= 0.0:
            return
        q_ref, qd_ref = self.reference_state(self.t)
        kp = np.array([2000.0, 8000.0, 800.0])
        kd = np.array([200.0, 800.0, 80.0])
        q, qd = self.q(), self.qd()
        f = kp * (q_ref[self._pel] - q[self._pel]) + kd * (qd_ref[self._pel] - qd[self._pel])
        f[1] += self.body_weight_n * 0.5
        d.qfrc_applied[dof] = self.residual_scale * f

    def step(self, action):
        """`action`: 18 excitations (0..1); None: the attached teacher drives (see balance_teacher)."""
        if action is None and self._held.teacher is None:
            raise ValueError("step(None) needs a teacher: call env.balance_teacher() first, or pass 18 excitations")
        self._held.action = None if action is None else np.clip(np.asarray(action, dtype=float).reshape(-1), 0.0, 1.0)
        self._support()
        self.plant.step(self.substeps)
        self.t += self.cfg.control_dt
        self.steps += 1
        q_ref, qd_ref = self.reference_state(self.t)
        q, qd = self.q(), self.qd()
        reward, terms = human_reward(q_ref[self._ang], q[self._ang], qd_ref[self._ang], qd[self._ang],
                                     qd_ref[self._tx], float(qd[self._tx]), self.ref.excitations(self.t),
                                     self.data.act[self.muscle_ids], self.weights)
        fallen = bool(self.plant.fallen)
        obs = np.nan_to_num(self.observation(), nan=0.0, posinf=0.0, neginf=0.0)
        info = {"terms": terms, "time_walked": self.steps * self.cfg.control_dt}
        if self._held.teacher is not None:
            info["teacher_action"] = self._held.label.copy()
        return obs, (0.0 if fallen else reward), fallen, self.steps >= self.max_steps, info
