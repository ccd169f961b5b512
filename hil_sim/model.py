"""Build the paper's human (+ orthosis) MuJoCo model from the MyoConverter gait10dof18musc conversion.

Edits, all through `mujoco.MjSpec` (no string surgery):

* lumbar joint removed (torso welded to the pelvis): 9 anatomical DOF (pelvis tx/ty/tilt, hips, knees,
  ankles). The knee's two translation joints stay coupled to the knee angle by the conversion's
  polynomial joint equalities (they mirror OpenSim's coupler), as do the muscle path-point joints.
* scaled to OpenSim's `subject01.osim` (the paper's ~1.8 m, 72 kg subject): every segment's frame
  offsets, sites, meshes and path-point couplings scaled by that segment's factor, segment masses set to
  subject01's, inertias scaled by (m_new / m_old) * s^2, muscle length ranges scaled by the ratio of
  musculotendon lengths at the neutral pose (what OpenSim's scale tool does to fibre / tendon lengths).
  The 18 Hill-type muscles keep the conversion's fitted force parameters (subject01 keeps the generic
  maximal isometric forces too).
* bone-mesh contacts removed (MuJoCo contact disabled); three visual contact spheres per foot
  (heel on calcn, two forefoot: metatarsal heads on calcn, toe tip on toes) whose Hunt-Crossley forces
  `hil_sim.contact` computes; after the 18 muscles (and the orthosis actuator) come six
  `hc_friction_*` and six `hc_normal_*` damper actuators through which the plant applies the friction
  and the normal (Hunt-Crossley) dissipation implicitly.
* muscle strength variants: any muscle at any strength (`weakness` in percent lost).
* optionally the orthosis of the paper's Fig. 2 (`hil_sim.orthosis.attach_orthosis`).

Frames: MuJoCo world z up, x forward (walking direction); body frames keep OpenSim's (x forward, y up,
z to the right). Units SI.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

ASSET_DIR = Path(__file__).resolve().parent / "assets" / "gait10dof18musc"
MJCF_PATH = ASSET_DIR / "gait10dof18musc_cvt3.xml"

#: The 18 muscles, in actuator (ctrl) order.
MUSCLES: tuple[str, ...] = (
    "hamstrings_r", "bifemsh_r", "glut_max_r", "iliopsoas_r", "rect_fem_r", "vasti_r", "gastroc_r",
    "soleus_r", "tib_ant_r", "hamstrings_l", "bifemsh_l", "glut_max_l", "iliopsoas_l", "rect_fem_l",
    "vasti_l", "gastroc_l", "soleus_l", "tib_ant_l",
)

#: The 9 anatomical degrees of freedom (joint names).
COORDINATES: tuple[str, ...] = (
    "pelvis_tx", "pelvis_ty", "pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_r",
    "hip_flexion_l", "knee_angle_l", "ankle_angle_l",
)

#: subject01.osim: per segment (uniform scale factor of its frames and meshes, mass in kg).
SUBJECT01_SEGMENTS: dict[str, tuple[float, float]] = {
    "pelvis": (1.02458, 11.3751712907406),
    "femur_r": (1.14724, 8.98403823076288),
    "tibia_r": (0.988523, 3.58100089669871),
    "talus_r": (1.11398, 0.0965880214888392),
    "calcn_r": (1.02708, 1.20735026861049),
    "toes_r": (1.02708, 0.209209654544826),
    "femur_l": (1.14724, 8.98403823076288),
    "tibia_l": (0.988523, 3.58100089669871),
    "talus_l": (1.11398, 0.0965880214888392),
    "calcn_l": (1.02708, 1.20735026861049),
    "toes_l": (1.02708, 0.209209654544826),
    "torso": (1.07972, 33.0684545650479),
}


@dataclass(frozen=True)
class FootSphere:
    """A Hunt-Crossley contact sphere: name, body, centre in the (unscaled) body frame (m), radius (m)."""

    name: str
    body: str
    center: tuple[float, float, float]
    radius: float


#: Three spheres per foot (unscaled OpenSim body frames; scaled with the foot at build time).
FOOT_SPHERES: tuple[FootSphere, ...] = (
    FootSphere("r_heel", "calcn_r", (0.035, 0.025, 0.0), 0.035),
    FootSphere("r_fore", "calcn_r", (0.165, 0.015, 0.0), 0.025),
    FootSphere("r_toe", "toes_r", (0.055, 0.012, 0.0), 0.02),
    FootSphere("l_heel", "calcn_l", (0.035, 0.025, 0.0), 0.035),
    FootSphere("l_fore", "calcn_l", (0.165, 0.015, 0.0), 0.025),
    FootSphere("l_toe", "toes_l", (0.055, 0.012, 0.0), 0.02),
)


class ModelBuildError(ValueError):
    """A model variant that cannot be built (unknown muscle, strength out of range, ...)."""


@dataclass(frozen=True)
class ModelVariant:
    """What to build. `weakness`: muscle name -> percent of its maximal isometric force lost (0..100).

    The paper's variants: `ModelVariant.soleus(75)` etc. (omega = 0 / 75 / 87.5 / 93.75 / 20).
    `actuator_max_force`: orthosis cable tension at activation 1, N. `timestep`: physics step, s.
    """

    weakness: Mapping[str, float] = field(default_factory=dict)
    orthosis: bool = True
    actuator_max_force: float = 800.0
    timestep: float = 0.0025
    scaled: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "weakness", dict(self.weakness))
        for name, pct in self.weakness.items():
            if name not in MUSCLES:
                raise ModelBuildError(f"unknown muscle {name!r} in weakness; use one of {', '.join(MUSCLES)}")
            if not (0.0 <= float(pct) <= 100.0) or not np.isfinite(pct):
                raise ModelBuildError(f"weakness of {name} must be a percentage in [0, 100], got {pct}")
        if not (self.actuator_max_force > 0 and np.isfinite(self.actuator_max_force)):
            raise ModelBuildError(f"actuator_max_force must be a positive force in N, got {self.actuator_max_force}")
        if not (0 < self.timestep <= 0.01):
            raise ModelBuildError(f"timestep must be in (0, 0.01] s, got {self.timestep}")

    @classmethod
    def soleus(cls, omega_pct: float, **kw) -> ModelVariant:
        """The paper's patient model: right soleus weakened by omega percent."""
        return cls(weakness={"soleus_r": omega_pct}, **kw)

    def strength(self, muscle: str) -> float:
        """Remaining fraction (0..1) of the muscle's healthy maximal isometric force."""
        return 1.0 - float(self.weakness.get(muscle, 0.0)) / 100.0

    @property
    def soleus_weakness_pct(self) -> float:
        return float(self.weakness.get("soleus_r", 0.0))


def _segment_of(body: mujoco.MjsBody) -> str | None:
    """The anatomical segment whose scale factor applies inside `body` (path-point bodies: parent's)."""
    b = body
    while b is not None and b.name not in SUBJECT01_SEGMENTS:
        if b.name in ("world", "ground", ""):
            return None
        b = b.parent
    return None if b is None else b.name


def _scale_of(body: mujoco.MjsBody | None) -> float:
    if body is None:
        return 1.0
    seg = _segment_of(body)
    return 1.0 if seg is None else SUBJECT01_SEGMENTS[seg][0]


def _load_base_spec() -> mujoco.MjSpec:
    if not MJCF_PATH.exists():
        raise ModelBuildError(f"model file {MJCF_PATH} is missing; reinstall the package (hil_sim/assets)")
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    spec.delete(spec.joint("lumbar_extension"))
    # OpenSim's coordinate range of pelvis_tx (-5..5 m) is a GUI bound, not anatomy: as a MuJoCo joint
    # limit it stops a walk dead after 5 m (about 4.6 s at 1.07 m/s). The pelvis translates freely.
    spec.joint("pelvis_tx").limited = mujoco.mjtLimited.mjLIMITED_FALSE
    for key in list(spec.keys):
        spec.delete(key)
    for pair in list(spec.pairs):
        spec.delete(pair)
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return spec


def _apply_scaling(spec: mujoco.MjSpec) -> None:
    """Scale the generic model to subject01 (see module docstring)."""
    world = spec.worldbody
    for body in spec.bodies:
        if body.name in ("world", "ground") or body is world:
            continue
        s_own = _scale_of(body)
        s_par = _scale_of(body.parent) if body.parent is not None and body.parent.name not in ("world",) else 1.0
        body.pos = np.asarray(body.pos) * s_par
        body.ipos = np.asarray(body.ipos) * s_own
        if body.name in SUBJECT01_SEGMENTS:
            m_new = SUBJECT01_SEGMENTS[body.name][1]
            ratio = m_new / body.mass
            body.mass = m_new
            body.inertia = np.asarray(body.inertia) * ratio * s_own**2
        for site in body.sites:
            site.pos = np.asarray(site.pos) * s_own
        for j in body.joints:
            if j.type == mujoco.mjtJoint.mjJNT_SLIDE:
                # slide joints are the knee translations and path-point couplings: parent-frame lengths
                j.range = np.asarray(j.range) * s_par
        for g in body.geoms:
            if g.type == mujoco.mjtGeom.mjGEOM_MESH:
                spec.mesh(g.meshname).scale = np.full(3, s_own)
    for eq in spec.equalities:
        if eq.type != mujoco.mjtEq.mjEQ_JOINT:
            continue
        j1 = spec.joint(eq.name1)
        if j1.type == mujoco.mjtJoint.mjJNT_SLIDE:
            s = _scale_of(j1.parent.parent)   # slide coordinates live in the parent body's frame
            data = np.asarray(eq.data).copy()
            data[:5] *= s
            eq.data = data


def _neutral_qpos(model: mujoco.MjModel) -> np.ndarray:
    """qpos at the neutral standing pose with every coupled joint on its equality polynomial."""
    q = model.qpos0.copy()
    q[model.joint("pelvis_ty").qposadr[0]] = 0.95
    for i in range(model.neq):
        if model.eq_type[i] != mujoco.mjtEq.mjEQ_JOINT:
            continue
        j1, j2 = model.eq_obj1id[i], model.eq_obj2id[i]
        x = q[model.jnt_qposadr[j2]]
        c = model.eq_data[i, :5]
        q[model.jnt_qposadr[j1]] = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4])))
    return q


def _muscle_lengths(model: mujoco.MjModel) -> np.ndarray:
    data = mujoco.MjData(model)
    data.qpos[:] = _neutral_qpos(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_tendon(model, data)
    return np.array([data.ten_length[model.actuator(m).trnid[0]] for m in MUSCLES])


@lru_cache(maxsize=1)
def _generic_muscle_lengths() -> tuple[float, ...]:
    return tuple(_muscle_lengths(_load_base_spec().compile()))


def _add_foot_spheres(spec: mujoco.MjSpec) -> None:
    """Visual sphere geoms `hc_<name>` and, per sphere, a site `hc_point_<name>` the plant keeps at the
    contact point (it moves the site every step)."""
    for fs in FOOT_SPHERES:
        body = spec.body(fs.body)
        s = _scale_of(body)
        pos = np.asarray(fs.center) * s
        body.add_geom(name=f"hc_{fs.name}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[fs.radius * s, 0, 0],
                      pos=pos, contype=0, conaffinity=0, mass=0, density=0, rgba=[0.2, 0.4, 0.9, 0.6], group=1)
        body.add_site(name=f"hc_point_{fs.name}", pos=pos - np.array([0.0, fs.radius * s, 0.0]),
                      size=[0.003, 0, 0], group=4)


def _add_friction_dampers(spec: mujoco.MjSpec) -> None:
    """Two actuators per foot sphere at its contact-point site: a horizontal (world x) damper
    `hc_friction_*`, force = biasprm[2] * (site x-velocity), and a vertical (world z) damper
    `hc_normal_*`, force = biasprm[2] * (site z-velocity). Every step the plant writes biasprm[2] =
    -(Hunt-Crossley friction force / slip speed) and -(Hunt-Crossley dissipation slope 1.5 c fH), so
    the friction and the normal dissipation are integrated implicitly (implicitfast)."""
    spec.worldbody.add_site(name="hc_ground_frame", pos=[0, 0, 0], size=[0.003, 0, 0], group=4)
    for kind, gear in (("friction", [1.0, 0.0, 0.0]), ("normal", [0.0, 0.0, 1.0])):
        for fs in FOOT_SPHERES:
            _add_damper(spec, f"hc_{kind}_{fs.name}", f"hc_point_{fs.name}", gear)


def _add_damper(spec: mujoco.MjSpec, name: str, site: str, gear: list[float]) -> None:
    """A site actuator with force = biasprm[2] * velocity along `gear` (world frame); the plant sets the slope."""
    act = spec.add_actuator(name=name, trntype=mujoco.mjtTrn.mjTRN_SITE, target=site, refsite="hc_ground_frame")
    act.gear = [*gear, 0.0, 0.0, 0.0]
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.gainprm = np.zeros(10)
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    act.biasprm = np.zeros(10)
    act.dyntype = mujoco.mjtDyn.mjDYN_NONE
    act.ctrllimited = True
    act.ctrlrange = [0.0, 1.0]


def build_spec(variant: ModelVariant | None = None, **kw) -> mujoco.MjSpec:
    """The edited `MjSpec` of a variant (see `build_model`)."""
    variant = variant if variant is not None else ModelVariant(**kw)
    spec = _load_base_spec()
    spec.option.timestep = variant.timestep
    spec.option.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    if variant.scaled:
        _apply_scaling(spec)
    _add_foot_spheres(spec)
    for name in MUSCLES:
        act = spec.actuator(name)
        gp = np.asarray(act.gainprm).copy()
        bp = np.asarray(act.biasprm).copy()
        gp[2] *= variant.strength(name)
        bp[2] *= variant.strength(name)
        act.gainprm = gp
        act.biasprm = bp
    if variant.orthosis:
        from hil_sim.orthosis import attach_orthosis

        attach_orthosis(spec, max_force=variant.actuator_max_force,
                        scale={k: v[0] for k, v in SUBJECT01_SEGMENTS.items()} if variant.scaled else None)
    _add_friction_dampers(spec)
    return spec


def build_model(variant: ModelVariant | None = None, /, **kw) -> mujoco.MjModel:
    """Compile a variant: `build_model(weakness={"soleus_r": 87.5}, orthosis=True, actuator_max_force=800)`.

    Either pass a `ModelVariant` or its fields as keywords. Raises `ModelBuildError` on bad input.
    """
    variant = variant if variant is not None else ModelVariant(**kw)
    spec = build_spec(variant)
    model = spec.compile()
    if variant.scaled:
        ratio = _muscle_lengths(model) / np.asarray(_generic_muscle_lengths())
        for name, r in zip(MUSCLES, ratio):
            act = spec.actuator(name)
            act.lengthrange = np.asarray(act.lengthrange) * r
        model = spec.compile()
    return model


def neutral_qpos(model: mujoco.MjModel) -> np.ndarray:
    """Standing neutral pose (all anatomical angles 0, pelvis at 0.95 m, couplings satisfied)."""
    return _neutral_qpos(model)


def total_mass(model: mujoco.MjModel) -> float:
    """Mass of everything attached to the world, kg."""
    return float(model.body_subtreemass[0])


#: geoms the physics reads (contact spheres, EFM shin spheres, the floor); all others are drawn only
PHYSICS_GEOM_PREFIXES: tuple[str, ...] = ("hc_", "efm_shin_")
PHYSICS_GEOMS: tuple[str, ...] = ("ground-plane",)
_INERTIA_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_iquat")


def is_physics_geom(name: str) -> bool:
    """True for a geom the physics reads (kept in a physics-only model)."""
    return name in PHYSICS_GEOMS or name.startswith(PHYSICS_GEOM_PREFIXES)


def physics_only_edit(compiled: mujoco.MjModel):
    """An `MjSpec` edit for a physics-only model: every geom but the ones the physics reads
    (`is_physics_geom`) and every mesh removed, each body's inertia made explicit with the values
    `compiled` (the same spec, compiled whole) has, so bodies, inertias, sites, tendons, actuators and
    equalities are unchanged; MuJoCo then no longer poses the drawn-only geoms every step. Constraint
    island discovery is switched off too (`mjDSBL_ISLAND`: the 4 joint equalities form one island; the
    same trajectories bitwise, `tests/test_physics_visual.py`)."""

    def edit(spec: mujoco.MjSpec) -> None:
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
        for body in spec.bodies:
            if body.name == "world":
                continue
            b = compiled.body(body.name)
            body.explicitinertial = True
            body.mass = float(b.mass[0])
            body.ipos, body.iquat, body.inertia = b.ipos.copy(), b.iquat.copy(), b.inertia.copy()
        for g in list(spec.geoms):
            if not is_physics_geom(g.name):
                spec.delete(g)
        for mesh in list(spec.meshes):
            spec.delete(mesh)

    return edit


def check_same_physics(full: mujoco.MjModel, phys: mujoco.MjModel) -> None:
    """Raise RuntimeError unless `phys` has `full`'s bodies, inertias, dofs, sites, tendons, actuators and
    equalities (the arrays the dynamics reads, compared bitwise)."""
    fields = _INERTIA_FIELDS + ("body_subtreemass", "qpos0", "dof_M0", "dof_invweight0", "body_pos", "body_quat",
                                "site_pos", "site_quat", "tendon_length0", "actuator_acc0", "actuator_gainprm",
                                "actuator_biasprm", "actuator_gear", "actuator_lengthrange", "eq_data", "jnt_axis")
    for f in fields:
        a, b = getattr(full, f), getattr(phys, f)
        if a.shape != b.shape or not np.array_equal(a, b):
            raise RuntimeError(f"physics-only model differs from the full one in {f}")
    for n in ("nbody", "njnt", "nv", "nq", "nsite", "ntendon", "nwrap", "nu", "na", "neq"):
        if getattr(full, n) != getattr(phys, n):
            raise RuntimeError(f"physics-only model differs from the full one in {n}")


def build_physics_model(variant: ModelVariant | None = None) -> mujoco.MjModel:
    """`build_model(variant)` without the drawn-only geoms and meshes (`physics_only_edit`): the same
    dynamics (checked, `check_same_physics`), cheaper kinematics. Render from `build_model`'s model."""
    variant = variant if variant is not None else ModelVariant()
    full = build_model(variant)
    spec = build_spec(variant)
    for name in MUSCLES:                     # build_model's scaled length ranges
        spec.actuator(name).lengthrange = full.actuator_lengthrange[full.actuator(name).id].copy()
    physics_only_edit(full)(spec)
    model = spec.compile()
    model.actuator_lengthrange[:] = full.actuator_lengthrange
    check_same_physics(full, model)
    return model
