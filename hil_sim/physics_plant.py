"""`MujocoPlant`: the human + orthosis MuJoCo model as a `hil_sim.plant.Plant` (INTERFACES.md §2).

One physics step (dt = model timestep, default 2.5 ms; `ModelVariant(timestep=...)`):
  mj_step1 (kinematics, velocities) -> foot Hunt-Crossley forces and cuff EFM forces into
  `data.xfrc_applied` -> muscle activations from the driver into `data.ctrl[:18]` -> pneumatic actuator
  -> `data.ctrl[18]` -> mj_step2 (actuation, constraint solve, implicit-fast integration).
`step(n)` runs these in C (`hil_sim.plant_kernel.StepLoop`, `step_backend == "c"`; the spring /
zero / pose-hold drivers inside C, other drivers called from Python on their steps), bitwise the same
as the Python loop `_step_python` (`AFO_PLANT_LOOP=python`, or no C compiler).
Default `path_points="kinematic"`: the moving muscle path points moved kinematically by their OpenSim
couplings (`hil_sim.path_points`; OpenSim's semantics, about 1.65x faster); `path_points="joints"`
keeps the conversion's slide joints, whose couplings the muscle forces violate (BENCHMARKS.md `## physics`).

Default driver (driver=None): `SpringTrackingDriver` with soft vertical pelvis support - a stable,
reference-driven walk for the HIL demo and tests; pass `hil_sim.drivers.TrackingDriver` (muscles) or
an ONNX pi_human driver for muscle-driven gait.

Drivers: any object with `act(model, data, t) -> np.ndarray(18)` (activations 0..1, `MUSCLES` order) and
optionally `reset(model, data)`. A driver may write `data.qfrc_applied` (e.g. pelvis residual support);
the plant owns only the `xfrc_applied` rows of the contact bodies, which it overwrites every step.

Raw, allocation-free views for training: `qpos`, `qvel`, `foot_forces` (6,3) world N in
`FOOT_SPHERES` order, `cuff_force_local` (fx, fy, mz) on the human in the orthosis frame.
"""

from __future__ import annotations

import inspect
import math
import os
import warnings

import mujoco
import numpy as np

from hil_sim.actuator import PneumaticActuator, PneumaticParams
from hil_sim.contact import HuntCrossleyParams, hertz_depth_for_load
from hil_sim.model import FOOT_SPHERES, MUSCLES, ModelVariant, build_model, neutral_qpos
from hil_sim.orthosis import EFM_PARAMS, OrthosisGeometry, cuff_efm
from hil_sim.plant import PATH_POINT_MODES, SensorTruth

GRAVITY = 9.81


class ZeroActivationDriver:
    """All muscles off (a passive human); the simplest driver."""

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        return np.zeros(len(MUSCLES))


class PoseHoldDriver:
    """Muscles off; stiff joint springs hold the anatomical joints at the reset pose (a static check).

    The springs are written into the model's own passive elements (`jnt_stiffness`, `qpos_spring`,
    `dof_damping` of hip/knee/ankle, optionally the pelvis) at `reset`, so MuJoCo integrates their
    damping implicitly. Hip/knee/ankle springs are internal: the ground must carry the whole weight.
    Mutates the plant's model; use it only with a plant built for the check.
    """

    JOINTS = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")

    def __init__(self, stiffness: float = 2000.0, damping: float = 100.0,
                 support: tuple[str, ...] = ()):
        self.stiffness, self.damping, self.support = stiffness, damping, tuple(support)

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        names = self.JOINTS + self.support
        for n in names:
            j = model.joint(n)
            model.jnt_stiffness[j.id] = self.stiffness
            model.qpos_spring[j.qposadr[0]] = data.qpos[j.qposadr[0]]
            model.dof_damping[j.dofadr[0]] = self.damping

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        return np.zeros(len(MUSCLES))


class SpringTrackingDriver:
    """Muscles off; joint springs pull hip/knee/ankle to the reference gait (a kinematic-ish walk).

    Pelvis tilt and forward position are sprung to the reference moving at `ground_speed` (m/s); the
    vertical is left to the feet (or, with `vertical_support` N/m, softly sprung to the reference
    height: an external residual), so every stride loads the Hunt-Crossley contacts for real. For
    stability checks, renders and benchmarks of the physics; not a model of human control (that is
    `hil_sim.drivers.TrackingDriver`). Writes the model's spring references each call.
    Default leg springs 2000 N*m/rad, 120 N*m*s/rad (pelvis tx / tilt: 3000, 150): stiffer legs
    (3000 / 150) drive the feet into the floor at loading response, with vertical GRF peaks of 4-9 body
    weights (the device's range check trips at 3); with these the peaks stay under ~1.7 BW (hip and
    knee within ~14 deg RMS, ankles ~3 deg, of the reference).
    """

    LEGS = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")

    def __init__(self, model: mujoco.MjModel, reference=None, ground_offset: float | None = None,
                 ground_speed: float | None = None, stiffness: float = 2000.0, damping: float = 120.0,
                 vertical_support: float = 0.0, pelvis_stiffness: float = 3000.0, pelvis_damping: float = 150.0):
        from hil_sim.drivers import CoordinateMap, ground_alignment
        from hil_sim.reference import ReferenceGait

        self.reference = reference if reference is not None else ReferenceGait()
        if ground_offset is None or ground_speed is None:
            feet = [model.geom(f"hc_{fs.name}").id for fs in FOOT_SPHERES]
            off, speed = ground_alignment(model, self.reference, feet[:3], feet[3:])
            ground_offset = off if ground_offset is None else ground_offset
            ground_speed = speed if ground_speed is None else ground_speed
        self.ground_offset, self.ground_speed = float(ground_offset), float(ground_speed)
        self.coords = CoordinateMap(model)
        self.stiffness, self.damping, self.vertical_support = stiffness, damping, vertical_support
        self.pelvis_stiffness, self.pelvis_damping = pelvis_stiffness, pelvis_damping
        names = self.LEGS + ("pelvis_tx", "pelvis_tilt") + (("pelvis_ty",) if vertical_support > 0 else ())
        self._jnt = np.array([model.joint(n).id for n in names])
        self._qadr = model.jnt_qposadr[self._jnt]
        self._idx = np.array([self.coords.index(n) for n in names])
        self._tx = self.coords.index("pelvis_tx")
        self._ty = self.coords.index("pelvis_ty")
        # one period of the sprung targets, sampled at 1 ms, for a cheap per-step lookup (the reference
        # pelvis_tx drifts ~3 mm per cycle; the table makes it exactly periodic)
        self._period = float(self.reference.period)
        n = max(2, int(round(self._period / 0.001)))
        ts = np.arange(n + 1) * (self._period / n)
        tab = np.array([self.target(t)[0][self._idx] for t in ts])
        k_tx = int(np.flatnonzero(self._idx == self._tx)[0])
        tab[:, k_tx] -= self.ground_speed * ts                 # the treadmill drift is added back in act
        self._tab, self._n, self._k_tx = tab, n, k_tx

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, None]:
        """Reference (q, qd, None) of the independent coordinates at t, on this model's floor."""
        q = self.reference.q(t)[self.coords.ref_index].copy()
        qd = self.reference.qd(t)[self.coords.ref_index].copy()
        q[self._tx] += self.ground_speed * t
        qd[self._tx] += self.ground_speed
        q[self._ty] += self.ground_offset
        return q, qd, None

    def phase(self, t: float) -> float:
        return float(self.reference.phase(t))

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        legs, pelvis = self._jnt[:len(self.LEGS)], self._jnt[len(self.LEGS):len(self.LEGS) + 2]
        model.jnt_stiffness[legs] = self.stiffness
        model.dof_damping[model.jnt_dofadr[legs]] = self.damping
        model.jnt_stiffness[pelvis] = self.pelvis_stiffness             # pelvis_tx (N/m), pelvis_tilt
        model.dof_damping[model.jnt_dofadr[pelvis]] = self.pelvis_damping
        if self.vertical_support > 0:
            ty = model.joint("pelvis_ty").id
            model.jnt_stiffness[ty] = self.vertical_support
            model.dof_damping[model.jnt_dofadr[ty]] = 0.1 * self.vertical_support

    def _table_index(self, t: float) -> tuple[int, float]:
        """(row i, fraction f) of time t in the periodic tables sampled at period / n: value =
        tab[i] * (1 - f) + tab[i + 1] * f."""
        x = (t % self._period) / self._period * self._n
        i = min(int(x), self._n - 1)
        return i, x - i

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        i, f = self._table_index(t)
        q = self._tab[i] * (1.0 - f) + self._tab[i + 1] * f
        q[self._k_tx] += self.ground_speed * t
        model.qpos_spring[self._qadr] = q
        return self._zeros

    _zeros = np.zeros(len(MUSCLES))


class MujocoPlant:
    """The MuJoCo human (+ orthosis) plant. `variant`: `ModelVariant` (default: healthy with orthosis).

    `seed`: reset perturbation seed; `init_noise_rad`: std of random joint-angle offsets at reset.
    `gait_period_s`: period used for `gait_phase` when the driver has no `phase(t)`.
    `soleus_weakness_pct`: shorthand for `ModelVariant.soleus(pct)` when no variant is given.
    `visual`: True (default) steps the full model; False steps a physics-only model (the drawn-only geoms and
    meshes removed, inertias explicit: the same dynamics, bitwise the same trajectories, cheaper kinematics;
    `visual_state()` gives the full model posed like the plant, for rendering).
    `path_points`: "kinematic" (default: the conversion's path-point slide joints removed and the points
    moved by their OpenSim couplings each step, `hil_sim.path_points`; nv 14, about half MuJoCo's cost)
    or "joints" (the conversion's moving muscle path points as slide joints held by joint equalities,
    nv 38; the muscle forces push them off their couplings by centimetres). Drivers must be built on
    this plant's `model` (joint addresses differ between the two).
    The driver is called every round(driver.control_dt / dt) steps when it has `control_dt` (its
    activations are held in between), else every step.
    """

    def __init__(self, variant: ModelVariant | None = None, driver=None, seed: int | None = None,
                 actuator: PneumaticParams | None = None, contact: HuntCrossleyParams | None = None,
                 efm_params: dict | None = None, init_noise_rad: float = 0.0, gait_period_s: float = 1.12,
                 soleus_weakness_pct: float | None = None, path_points: str = "kinematic", *, visual: bool = True):
        if variant is None and soleus_weakness_pct is not None:
            variant = ModelVariant.soleus(float(soleus_weakness_pct))
        self.variant = variant or ModelVariant()
        if path_points not in PATH_POINT_MODES:
            raise ValueError(f"path_points must be one of {PATH_POINT_MODES} ('kinematic' is the default), "
                             f"got {path_points!r}")
        if not isinstance(visual, bool):
            raise ValueError(f"visual must be True (the full model, default) or False (physics-only), got {visual!r}")
        self.visual = visual
        self.model, self._pp = self._build(visual, path_points)
        self._visual = None                  # (model, data, path-point map) for rendering a physics-only plant
        self.path_points = path_points
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        self.dt = float(m.opt.timestep)
        # the compiled passive elements: drivers that spring joints write into these at their reset;
        # every reset restores them first, so a driver swapped in later never inherits another's springs
        self._passive0 = (m.jnt_stiffness.copy(), m.dof_damping.copy(), m.qpos_spring.copy())
        self.driver = driver if driver is not None else self._default_driver()
        self.control_every = max(1, int(round(getattr(self.driver, "control_dt", self.dt) / self.dt)))
        self.contact_params = contact or HuntCrossleyParams()
        self.efm_params = dict(EFM_PARAMS if efm_params is None else efm_params)
        self.init_noise_rad = float(init_noise_rad)
        self.gait_period_s = float(gait_period_s)
        self.body_weight = float(m.body_subtreemass[0]) * GRAVITY
        act_params = actuator or PneumaticParams(max_force=self.variant.actuator_max_force)
        self.actuator = PneumaticActuator(act_params, self.dt)
        self.has_orthosis = self.variant.orthosis

        # --- ids and views (precomputed once) ---
        self._sphere_geoms = np.array([m.geom(f"hc_{fs.name}").id for fs in FOOT_SPHERES])
        self._sphere_bodies = m.geom_bodyid[self._sphere_geoms]
        self._sphere_radii = m.geom_size[self._sphere_geoms, 0].copy()
        self._root = m.body_rootid[self._sphere_bodies[0]]
        self._foot_bodies = np.unique(self._sphere_bodies)
        self._sphere_slot = [int(np.searchsorted(self._foot_bodies, b)) for b in self._sphere_bodies]
        self._radii_l = self._sphere_radii.tolist()
        cp = self.contact_params
        self._hc = (cp.effective_stiffness, cp.dissipation, cp.static_friction, cp.dynamic_friction,
                    cp.viscous_friction, cp.transition_velocity)
        self._ff = [[0.0, 0.0, 0.0] for _ in FOOT_SPHERES]
        self._fric_act = np.array([m.actuator(f"hc_friction_{fs.name}").id for fs in FOOT_SPHERES])
        self._norm_act = np.array([m.actuator(f"hc_normal_{fs.name}").id for fs in FOOT_SPHERES])
        self._damper_act = np.concatenate([self._fric_act, self._norm_act])
        self._contact_sites = np.array([m.site(f"hc_point_{fs.name}").id for fs in FOOT_SPHERES])
        self._center_local = m.geom_pos[self._sphere_geoms].tolist()
        self._site_local = m.site_pos[self._contact_sites].tolist()
        self._site_local0 = m.site_pos[self._contact_sites].copy()
        self._slopes = [0.0] * (2 * len(FOOT_SPHERES))      # friction slopes, then normal dissipation slopes
        self._wr = [[0.0] * 6 for _ in self._foot_bodies]
        self.foot_forces = np.zeros((len(FOOT_SPHERES), 3))
        self.qpos, self.qvel = d.qpos, d.qvel
        self._ankle_q = m.joint("ankle_angle_r").qposadr[0]
        self._ankle_v = m.joint("ankle_angle_r").dofadr[0]
        self._muscle_ctrl = slice(0, len(MUSCLES))
        self.cuff_force_local = np.zeros(3)
        if self.has_orthosis:
            self._orth_q = m.joint("orthosis_joint").qposadr[0]
            self._orth_v = m.joint("orthosis_joint").dofadr[0]
            self._act_id = m.actuator("orthosis_actuator").id
            self._lower = m.body("orthosis_lower").id
            self._tibia = m.body("tibia_r").id
            self._shin_geoms = np.array([m.geom(f"efm_shin_{i}").id for i in range(2)])
            self._shin_radius = float(m.geom_size[self._shin_geoms[0], 0])
            self._cuff_origin = m.site("orthosis_cuff_origin").id
            self._efm = cuff_efm(OrthosisGeometry(), self.efm_params)
            self._shin_radii = m.geom_size[self._shin_geoms, 0].copy()
            self._two_tibia = np.array([self._tibia, self._tibia])
            self._two_lower = np.array([self._lower, self._lower])
            self._setup_efm_kernel()
        self._pelvis_ty = m.joint("pelvis_ty").qposadr[0]
        self._pelvis_body = m.body("pelvis").id
        self._setup_contact_kernel()
        self._setup_step_loop()
        self.reset(seed)

    def _build(self, visual: bool, path_points: str):
        """(model, path-point map or None) of this plant's variant: the full model, or without the
        drawn-only geoms and meshes (`visual=False`: `hil_sim.model.build_physics_model`)."""
        from hil_sim.model import build_physics_model
        from hil_sim.path_points import physics_reduced_model, reduced_model

        if path_points == "joints":
            return (build_model(self.variant) if visual else build_physics_model(self.variant)), None
        return reduced_model(self.variant) if visual else physics_reduced_model(self.variant)

    def visual_state(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """(model, data) to render this plant's current pose: the plant's own for a full (`visual=True`)
        plant; for a physics-only plant the full model (built once) with qpos / qvel / act copied over and
        its kinematics (path points included) computed."""
        if self.visual:
            return self.model, self.data
        if self._visual is None:
            vm, vpp = self._build(True, self.path_points)
            self._visual = (vm, mujoco.MjData(vm), vpp)
        vm, vd, vpp = self._visual
        d = self.data
        vd.qpos[:], vd.qvel[:], vd.act[:], vd.ctrl[:] = d.qpos, d.qvel, d.act, d.ctrl
        vd.time = d.time
        vm.site_pos[:] = self.model.site_pos          # the moving contact-point sites (same sites in both)
        if vpp is not None:
            vpp.pre(vm, vd)
        mujoco.mj_forward(vm, vd)
        if vpp is not None:
            vpp.post(vm, vd)
        return vm, vd

    def _setup_contact_kernel(self) -> None:
        """Both contact passes in one compiled call (`hil_sim.plant_kernel`) when it can be built, else
        the Python methods (same arithmetic). `contact_backend` says which."""
        from hil_sim import plant_kernel

        self._kernel = None
        if plant_kernel.available() and (not self.has_orthosis or self._efm.backend == "c"):
            try:
                self._kernel = plant_kernel.PlantKernel(self)
            except RuntimeError as exc:
                warnings.warn(f"compiled contact kernel not used ({exc}); Python contact path", stacklevel=3)
        self.contact_backend = "c" if self._kernel is not None else "python"

    def _setup_efm_kernel(self) -> None:
        """Allocation-free EFM evaluation of both shin spheres (`hil_sim.efm.EfmBatch`)."""
        from hil_sim.efm import EfmBatch

        self._efm_batch = EfmBatch(self._efm, 2)
        self._efm_batch.radii[:] = self._shin_radii
        self._efm_batch.ref_points[:] = 0.0          # moments about the cuff-frame origin

    def _default_driver(self):
        """The reference-driven spring walk (stable, cheap); a passive human if the reference is missing."""
        try:
            return SpringTrackingDriver(self.model, vertical_support=5000.0)
        except (OSError, ValueError) as exc:
            warnings.warn(f"reference gait unavailable ({exc}); MujocoPlant falls back to a passive human "
                          "(ZeroActivationDriver). Pass driver=... to choose one.", stacklevel=3)
            return ZeroActivationDriver()

    # ------------------------------------------------------------------ Plant protocol
    def reset(self, seed: int | None = None) -> None:
        """Neutral standing pose resting on the foot spheres (static Hertz depth), actuator empty."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.jnt_stiffness[:], m.dof_damping[:], m.qpos_spring[:] = self._passive0
        m.site_pos[self._contact_sites] = self._site_local0
        m.actuator_biasprm[self._damper_act, 2] = 0.0
        q = neutral_qpos(m)
        rng = np.random.default_rng(seed)
        if self.init_noise_rad > 0:   # applied to the neutral pose (not to a driver's reference state)
            for name in ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l",
                         "ankle_angle_l"):
                q[m.joint(name).qposadr[0]] += rng.normal(0.0, self.init_noise_rad)
        d.qpos[:] = q
        target = getattr(self.driver, "target", None)
        coords = getattr(self.driver, "coords", None)
        if callable(target) and coords is not None:
            # a tracking driver: start on its reference state at t = 0 (already aligned to the floor)
            if getattr(coords, "nv", m.nv) != m.nv:
                # its map was built on the other path-point model: same coordinates, other addresses
                from hil_sim.drivers import CoordinateMap

                coords = CoordinateMap(m, coords.names)
            q_ref, qd_ref, _ = target(0.0)
            coords.set_state(d, q_ref, qd_ref)
        else:
            if self._pp is not None:
                self._pp.pre(m, d)
            mujoco.mj_kinematics(m, d)
            bottoms = d.geom_xpos[self._sphere_geoms, 2] - self._sphere_radii
            rest = hertz_depth_for_load(self.body_weight / 6.0, float(self._sphere_radii.mean()), self.contact_params)
            d.qpos[self._pelvis_ty] -= bottoms.min() + rest
        if self.has_orthosis:
            d.qpos[self._orth_q] = d.qpos[self._ankle_q]
            d.qvel[self._orth_v] = d.qvel[self._ankle_v]
        if self._pp is not None:
            self._pp.pre(m, d)
        mujoco.mj_forward(m, d)
        if self._pp is not None:
            self._pp.post(m, d)
        self._bad_qacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        self.actuator.reset()
        self.time = 0.0
        self._steps = 0
        self.foot_forces[:] = 0.0
        self.cuff_force_local[:] = 0.0
        self.seed = seed
        reset = getattr(self.driver, "reset", None)
        if callable(reset):
            n_args = len(inspect.signature(reset).parameters)
            reset(m, d) if n_args >= 2 else reset()

    def set_actuator_command(self, u: float) -> None:
        self.actuator.command(u)

    def vent(self) -> None:
        self.actuator.vent()
        if self.has_orthosis:
            self.data.ctrl[self._act_id] = 0.0

    def _setup_step_loop(self) -> None:
        """Whole steps in C (`hil_sim.plant_kernel.StepLoop`, bitwise the Python loop's result) when the
        compiled contact pass is in use, unless `AFO_PLANT_LOOP=python`. `step_backend` says which."""
        from hil_sim import plant_kernel

        self._loop = None
        self._loop_bound = (None, None, None, None)
        if self._kernel is not None and os.environ.get("AFO_PLANT_LOOP", "c").lower() != "python":
            try:
                self._loop = plant_kernel.StepLoop(self, self._kernel)
            except (RuntimeError, OSError, AttributeError) as exc:
                warnings.warn(f"C step loop not used ({exc}); Python step loop", stacklevel=3)
        self.step_backend = "c" if self._loop is not None else "python"

    def _bind_step_loop(self) -> int:
        """(Re)bind the C loop to the current driver / control_every / actuator; returns the driver code."""
        from hil_sim import plant_kernel as pk

        loop, drv = self._loop, self.driver
        bound = self._loop_bound
        if (bound[0] is not drv or bound[1] != self.control_every or bound[2] is not self.actuator
                or (bound[3] == pk.DRIVER_BALANCE) != (getattr(drv, "step_loop", None) == "c")):
            kind = type(drv)
            code = (pk.DRIVER_SPRING if kind is SpringTrackingDriver else
                    pk.DRIVER_MUSCLES_OFF if kind in (ZeroActivationDriver, PoseHoldDriver) else
                    pk.DRIVER_BALANCE if getattr(drv, "step_loop", None) == "c" else pk.DRIVER_PYTHON)
            loop.bind_driver(code, drv, self.control_every)
            loop.bind_actuator(self.actuator)
            self._loop_bound = bound = (drv, self.control_every, self.actuator, code)
        if bound[3] == pk.DRIVER_SPRING:       # a driver whose targets were edited after construction
            if drv._tab is not loop._spring[0]:
                loop.bind_driver(bound[3], drv, self.control_every)
            loop._args.ground_speed, loop._args.period = drv.ground_speed, drv._period
        return bound[3]

    def step(self, n: int = 1) -> None:
        """Advance n physics steps (C loop when `step_backend == "c"`, else the Python loop; same result)."""
        loop = self._loop
        if (loop is None or type(self.actuator) is not PneumaticActuator
                or self.time != self._steps * self.dt):
            return self._step_python(n)
        code = self._bind_step_loop()
        orth = self.has_orthosis
        if orth:
            loop.load_actuator()
        try:
            if code:
                done, err = loop.steps(n, self._steps)
                self._steps += done
                self.time = self._steps * self.dt
                if err:
                    loop.raise_error(err)
                return
            m, d, drv, ce, mus = self.model, self.data, self.driver, self.control_every, self._muscle_ctrl
            k = 0
            while k < n:
                due = self._steps % ce
                if due == 0:
                    loop.half1()
                    d.ctrl[mus] = drv.act(m, d, self.time)
                    loop.half2()
                    self._steps += 1
                    self.time = self._steps * self.dt
                    k += 1
                else:
                    done, err = loop.steps(min(n - k, ce - due), self._steps)
                    self._steps += done
                    self.time = self._steps * self.dt
                    k += done
                    if err:
                        loop.raise_error(err)
        finally:
            if orth:
                loop.store_actuator()

    def _step_python(self, n: int = 1) -> None:
        """The reference step loop in Python (what the C loop reproduces)."""
        m, d = self.model, self.data
        act = self.actuator
        drv = self.driver
        kernel = self._kernel
        pp = self._pp
        for _ in range(n):
            if pp is not None:
                pp.pre(m, d)
            mujoco.mj_step1(m, d)
            if pp is not None:
                pp.post(m, d)
            if kernel is not None:
                kernel.run()
            else:
                self._apply_foot_contact()
                if self.has_orthosis:
                    self._apply_cuff_contact()
            if self._steps % self.control_every == 0:
                d.ctrl[self._muscle_ctrl] = drv.act(m, d, self.time)
            if self.has_orthosis:
                d.ctrl[self._act_id] = act.step()
            mujoco.mj_step2(m, d)
            self._steps += 1
            self.time = self._steps * self.dt

    def truth(self) -> SensorTruth:
        d = self.data
        ff = self.foot_forces
        if self.has_orthosis:
            th, thd = float(d.qpos[self._orth_q]), float(d.qvel[self._orth_v])
            cable = -float(d.actuator_force[self._act_id])
            assist = float(d.qfrc_actuator[self._orth_v])
            fx, fy, mz = (float(v) for v in self.cuff_force_local)
        else:
            th = thd = cable = assist = fx = fy = mz = 0.0
        phase_fn = getattr(self.driver, "phase", None)
        phase = float(phase_fn(self.time)) if callable(phase_fn) else (self.time % self.gait_period_s) / self.gait_period_s
        return SensorTruth(
            time=self.time, orthosis_angle=th, orthosis_velocity=thd,
            ankle_angle_r=float(d.qpos[self._ankle_q]), ankle_velocity_r=float(d.qvel[self._ankle_v]),
            cable_force=max(0.0, cable), cuff_fx=fx, cuff_fy=fy, cuff_mz=mz,
            grf_r_heel=float(ff[0, 2]), grf_r_fore=float(ff[1, 2] + ff[2, 2]),
            grf_l_heel=float(ff[3, 2]), grf_l_fore=float(ff[4, 2] + ff[5, 2]),
            grf_r=(float(ff[:3, 0].sum()), float(ff[:3, 2].sum())),
            grf_l=(float(ff[3:, 0].sum()), float(ff[3:, 2].sum())),
            assist_torque=assist, body_weight=self.body_weight, gait_phase=phase, fallen=self.fallen,
        )

    # ------------------------------------------------------------------ raw access
    @property
    def fallen(self) -> bool:
        """Pelvis below 0.6 m, the state not finite, or MuJoCo reset a diverged step (bad qacc)."""
        d = self.data
        z = d.xpos[self._pelvis_body, 2]
        diverged = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > self._bad_qacc
        return bool(diverged or not math.isfinite(z) or z < 0.6 or not np.isfinite(d.qvel).all())

    def grf(self) -> np.ndarray:
        """(2, 2) [[right horizontal, right vertical], [left ...]] N."""
        ff = self.foot_forces
        return np.array([[ff[:3, 0].sum(), ff[:3, 2].sum()], [ff[3:, 0].sum(), ff[3:, 2].sum()]])

    def phri_bw(self) -> tuple[float, float]:
        """pHRI (fx, fy) in body weights, orthosis local frame (force on the human)."""
        return float(self.cuff_force_local[0] / self.body_weight), float(self.cuff_force_local[1] / self.body_weight)

    # ------------------------------------------------------------------ forces
    # The model is planar: every joint rotates about world y or slides in the x-z plane, so body angular
    # velocities are (0, w_y, 0) and only Fx, Fz and the y torque act (out-of-plane parts would be
    # absorbed by the joint structure anyway). cvel is [w; v] of each body at the root's subtree COM.
    def _point_velocity(self, bodies: np.ndarray, points: np.ndarray) -> np.ndarray:
        """World velocity (n,3) of material points of `bodies` at world `points` (planar: omega || y)."""
        d = self.data
        cv = d.cvel[bodies]
        r = points - d.subtree_com[self._root]
        v = cv[:, 3:].copy()
        wy = cv[:, 1]
        v[:, 0] += wy * r[:, 2]
        v[:, 2] -= wy * r[:, 0]
        return v

    def _apply_foot_contact(self) -> None:
        """Hunt-Crossley on the six foot spheres.

        Normal force: the Hertz part fH explicitly, into `xfrc_applied` of calcn/toes; the Hunt-Crossley
        dissipation (slope 1.5 c fH, N*s/m) into the `hc_normal_*` vertical damper actuators, so MuJoCo
        applies -slope * vz at the contact point and integrates it implicitly (applied explicitly, this
        slope chatters with period 2 under a loaded forefoot). A sphere whose law force would be <= 0
        at the current approach speed (leaving faster than the dissipation allows) carries nothing.
        Friction: the law's force over the slip speed (its secant slope) goes into the `hc_friction_*`
        horizontal dampers the same way. Each sphere's contact-point site is moved to the current
        contact point for the next step. `foot_forces` reports the law at the current velocities.
        Plain-float loop: for six spheres it is several times faster than small-array numpy."""
        d, m = self.data, self.model
        centers = d.geom_xpos[self._sphere_geoms].tolist()
        cvel = d.cvel[self._sphere_bodies].tolist()
        com = d.subtree_com[self._root].tolist()
        xipos = d.xipos[self._sphere_bodies].tolist()
        down = d.xmat[self._sphere_bodies][:, 6:9].tolist()     # world z axis in each body frame
        k, c, us, ud, uv, vt = self._hc
        b0 = (ud + 2.0 * (us - ud)) / vt + uv                    # friction slope / normal force at v -> 0
        ff = self._ff
        wr = self._wr
        slopes = self._slopes
        sites = self._site_local
        k43 = 1.3333333333333333 * k
        for row in wr:
            row[2] = row[4] = 0.0
        for i in range(6):
            cx, cy, cz = centers[i]
            r = self._radii_l[i]
            depth = r - cz
            a = r - 0.5 * depth if depth > 0.0 else r
            cl, dz = self._center_local[i], down[i]
            sites[i] = [cl[0] - a * dz[0], cl[1] - a * dz[1], cl[2] - a * dz[2]]
            if depth <= 0.0:
                ff[i][0] = ff[i][1] = ff[i][2] = 0.0
                slopes[i] = slopes[i + 6] = 0.0
                continue
            pz = cz - a                                 # middle of the overlap
            cv = cvel[i]
            wy = cv[1]
            vx = cv[3] + wy * (pz - com[2])
            vy = cv[4]
            vz = cv[5] - wy * (cx - com[0])
            fh = k43 * depth * math.sqrt(r * k * depth)
            damp = 1.5 * c * fh
            fz = fh - damp * vz
            if fz <= 0.0:
                ff[i][0] = ff[i][1] = ff[i][2] = 0.0
                slopes[i] = slopes[i + 6] = 0.0
                continue
            vs = (vx * vx + vy * vy) ** 0.5
            if vs > 1e-9:
                x = vs / vt
                slope = fz * ((x if x < 1.0 else 1.0) * (ud + 2.0 * (us - ud) / (1.0 + x * x)) + uv * vs) / vs
            else:
                slope = fz * b0
            slopes[i] = slope
            slopes[i + 6] = damp
            ff[i][0], ff[i][1], ff[i][2] = -slope * vx, -slope * vy, fz
            w = wr[self._sphere_slot[i]]
            w[2] += fh
            w[4] -= (cx - xipos[i][0]) * fh             # y moment of the Hertz force about the COM
        self.foot_forces[:] = ff
        d.xfrc_applied[self._foot_bodies] = wr
        m.actuator_biasprm[self._damper_act, 2] = [-x for x in slopes]
        m.site_pos[self._contact_sites] = sites

    def _efm_contact(self, c_loc: list, v_loc: list, w_loc: list) -> tuple[list, list]:
        """EFM forces on the two shin spheres [[fx, fy, fz] x2] and their summed moment [mx, my, mz] about
        the cuff origin, all in the cuff frame (inputs: local centres, velocities, angular velocity)."""
        b = self._efm_batch
        b.centers[:] = c_loc
        b.velocities[:] = v_loc
        b.angular_velocities[:] = w_loc
        b.run()
        out = b.outputs[:, 0:6].tolist()
        return [out[0][0:3], out[1][0:3]], [out[0][3] + out[1][3], out[0][4] + out[1][4], out[0][5] + out[1][5]]

    def _apply_cuff_contact(self) -> None:
        """EFM between the cuff mesh (Lower) and the two shin spheres, applied to tibia and Lower.

        Plain-float arithmetic (2 spheres); the per-face work runs in `hil_sim.efm`'s kernel."""
        d = self.data
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = d.xmat[self._lower].tolist()
        ox, oy, oz = d.site_xpos[self._cuff_origin].tolist()   # cuff-mesh frame origin (axes = Lower's)
        (c0x, c0y, c0z), (c1x, c1y, c1z) = d.geom_xpos[self._shin_geoms].tolist()
        ct = d.cvel[self._tibia].tolist()
        cl = d.cvel[self._lower].tolist()
        gx, _, gz = d.subtree_com[self._root].tolist()
        wy = ct[1] - cl[1]
        dvx, dvy, dvz = ct[3] - cl[3], ct[4] - cl[4], ct[5] - cl[5]
        # relative velocity (shin minus cuff material point) at each sphere centre, world (planar)
        v0 = (dvx + wy * (c0z - gz), dvy, dvz - wy * (c0x - gx))
        v1 = (dvx + wy * (c1z - gz), dvy, dvz - wy * (c1x - gx))
        p0 = (c0x - ox, c0y - oy, c0z - oz)
        p1 = (c1x - ox, c1y - oy, c1z - oz)
        # world -> local: x_loc = R^T x
        c_loc = [[r00 * p[0] + r10 * p[1] + r20 * p[2], r01 * p[0] + r11 * p[1] + r21 * p[2],
                  r02 * p[0] + r12 * p[1] + r22 * p[2]] for p in (p0, p1)]
        v_loc = [[r00 * v[0] + r10 * v[1] + r20 * v[2], r01 * v[0] + r11 * v[1] + r21 * v[2],
                  r02 * v[0] + r12 * v[1] + r22 * v[2]] for v in (v0, v1)]
        w = [r10 * wy, r11 * wy, r12 * wy]
        f_loc, m_loc = self._efm_contact(c_loc, v_loc, [w, w])
        flx = f_loc[0][0] + f_loc[1][0]
        fly = f_loc[0][1] + f_loc[1][1]
        flz = f_loc[0][2] + f_loc[1][2]
        # local -> world: total force on the human (shin), and the y moment about the cuff origin
        fx = r00 * flx + r01 * fly + r02 * flz
        fy = r10 * flx + r11 * fly + r12 * flz
        fz = r20 * flx + r21 * fly + r22 * flz
        my = r10 * m_loc[0] + r11 * m_loc[1] + r12 * m_loc[2]
        ti = d.xipos[self._tibia].tolist()
        li = d.xipos[self._lower].tolist()
        ty_t = my + (oz - ti[2]) * fx - (ox - ti[0]) * fz     # moment about each body's COM
        ty_l = my + (oz - li[2]) * fx - (ox - li[0]) * fz
        xf = d.xfrc_applied
        xf[self._tibia] = (fx, fy, fz, 0.0, ty_t, 0.0)
        xf[self._lower] = (-fx, -fy, -fz, 0.0, -ty_l, 0.0)
        cf = self.cuff_force_local
        cf[0] = flx
        cf[1] = fly
        cf[2] = m_loc[2]
