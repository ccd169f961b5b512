"""The robotic ankle-foot orthosis of the paper's Fig. 2, added to the human model, and its pHRI.

Parts (masses from the paper):

* Foot plate (0.84 kg), rigidly fixed to the right calcaneus, with a heel lever for the cable.
* Orthosis (Lower) (0.29 kg): lateral strut + anterior shin cuff (a triangle mesh), on a 1-DOF hinge
  `orthosis_joint` about the anatomical ankle axis. Its angle is what the encoder reads; sign as the
  ankle: dorsiflexion positive (hinge axis -z of the foot frame).
* Orthosis (Upper) (0.38 kg): strut + band at the top of the shank with the actuator's cable anchor,
  welded to the Lower (a child body with no joint: an ideal weld).
* Bushing between the orthosis and the shank: a rotational spring-damper on the relative angle
  `orthosis_angle - ankle_angle_r` (a fixed tendon), integrated implicitly by MuJoCo. Its damping is
  what keeps the very stiff EFM cuff contact stable at a 5 ms step.
* pHRI: elastic-foundation contact between the cuff mesh (Lower) and two spheres on the shin
  (`hil_sim.efm.elastic_foundation_force`, Table I EFM parameters), computed here each step.
* Pneumatic actuator: a cable from the anchor on the Upper to the heel lever (a spatial tendon, so its
  moment arm about the orthosis joint follows the geometry), tension = max_force * ctrl, where ctrl is
  the normalised force from `hil_sim.actuator`.

Orthosis local frame (paper's Fig. 2, used for pHRI): the Lower's body frame, origin on the ankle axis,
x anterior (normal to the cuff surface), y up along the shank, z lateral. Reported pHRI is the force the
orthosis exerts on the human shank; plantarflexion assistance pushes the shin backwards (fx < 0).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

FOOT_PLATE_MASS = 0.84   # kg
LOWER_MASS = 0.29        # kg
UPPER_MASS = 0.38        # kg

#: Table I, EFM column (stiffness N/m^3 per unit area of the foundation, dissipation s/m, friction, m/s).
EFM_PARAMS: dict[str, float] = {
    "stiffness": 1e9,
    "dissipation": 5.0,
    "static_friction": 0.7,
    "dynamic_friction": 0.5,
    "viscous_friction": 0.3,
    "transition_velocity": 0.2,
}


@dataclass(frozen=True)
class OrthosisGeometry:
    """Geometry in the Lower's frame (m, rad); see the module docstring for the frame.

    The cuff mesh (`hil_sim.cuff_mesh`, its own frame: origin on the shank axis at mid-height, x through
    the cuff centre) sits at `cuff_height` above the ankle axis; the two shin spheres of radius
    `shin_sphere_radius` just touch its inner wall (`hil_sim.cuff_mesh.shank_sphere_centers`).
    """

    cuff_height: float = 0.255
    shin_sphere_radius: float = 0.050
    strut_z: float = 0.075              # lateral offset of the strut
    upper_y: float = 0.34               # height of the upper band / cable anchor region
    anchor: tuple[float, float, float] = (-0.075, 0.30, 0.0)
    heel: tuple[float, float, float] = (-0.085, -0.025, 0.0)   # heel lever tip, relative to the axis
    bushing_stiffness: float = 40.0     # N*m/rad
    bushing_damping: float = 400.0      # N*m*s/rad
    joint_range: tuple[float, float] = (-1.0, 1.0)

    @property
    def cuff_offset(self) -> np.ndarray:
        """Cuff-mesh frame origin in the Lower's frame, m."""
        return np.array([0.0, self.cuff_height, 0.0])


def cuff_geometry(geom: OrthosisGeometry = OrthosisGeometry()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (n,3) m, faces (m,3), shin sphere centres (2,3) m), all in the cuff-mesh frame."""
    from hil_sim.cuff_mesh import CuffSpec, load_cuff_mesh, shank_sphere_centers

    verts, faces = load_cuff_mesh()
    centers = shank_sphere_centers(CuffSpec(), geom.shin_sphere_radius)
    return np.asarray(verts, dtype=float), np.asarray(faces, dtype=np.int64), centers


def _ankle_axis_in_calcn(spec: mujoco.MjSpec) -> np.ndarray:
    """Ankle joint axis origin (the talus origin) in the right calcaneus frame."""
    return -np.asarray(spec.body("calcn_r").pos, dtype=float)


def attach_orthosis(spec: mujoco.MjSpec, max_force: float, scale: Mapping[str, float] | None = None,
                    geom: OrthosisGeometry = OrthosisGeometry()) -> None:
    """Add foot plate, Lower (hinge), Upper (weld), bushing, shin spheres, cuff mesh, cable actuator."""
    scale = scale or {}
    s_c = scale.get("calcn_r", 1.0)
    axis = _ankle_axis_in_calcn(spec)
    calcn = spec.body("calcn_r")
    plate = calcn.add_body(name="orthosis_foot_plate")
    plate.add_geom(name="orthosis_foot_plate_geom", type=mujoco.mjtGeom.mjGEOM_BOX,
                   size=[0.105 * s_c, 0.004, 0.05], pos=[0.09 * s_c, -0.014 * s_c, 0.0], mass=FOOT_PLATE_MASS,
                   contype=0, conaffinity=0, rgba=[0.15, 0.15, 0.15, 1])
    heel = axis + np.asarray(geom.heel)
    plate.add_geom(name="orthosis_heel_lever", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0, 0],
                   fromto=np.concatenate([[0.0, -0.01, 0.0], heel]), mass=0, density=0,
                   contype=0, conaffinity=0, rgba=[0.15, 0.15, 0.15, 1])
    plate.add_site(name="cable_heel", pos=heel, size=[0.006, 0, 0])

    lower = plate.add_body(name="orthosis_lower", pos=axis)
    lower.add_joint(name="orthosis_joint", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, -1],
                    range=list(geom.joint_range), damping=0.01, armature=1e-4)
    lower.explicitinertial = True
    lower.mass = LOWER_MASS
    lower.ipos = [0.01, 0.14, geom.strut_z * 0.6]
    lower.inertia = [2.0e-3, 2.5e-4, 2.0e-3]
    z = geom.strut_z
    lower.add_geom(name="orthosis_lower_strut", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.008, 0, 0],
                   fromto=[0, 0, z, 0, geom.cuff_height + 0.05, z], mass=0, density=0, contype=0, conaffinity=0,
                   rgba=[0.85, 0.45, 0.1, 1])
    verts, faces, centers = cuff_geometry(geom)
    spec.add_mesh(name="orthosis_cuff_mesh", uservert=verts.ravel().tolist(),
                  userface=faces.ravel().tolist())
    lower.add_geom(name="orthosis_cuff", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="orthosis_cuff_mesh",
                   pos=geom.cuff_offset, mass=0, density=0, contype=0, conaffinity=0,
                   rgba=[0.85, 0.45, 0.1, 0.9])
    lower.add_site(name="orthosis_cuff_origin", pos=geom.cuff_offset, size=[0.004, 0, 0])

    upper = lower.add_body(name="orthosis_upper")
    upper.explicitinertial = True
    upper.mass = UPPER_MASS
    upper.ipos = [-0.03, geom.upper_y, 0.02]
    upper.inertia = [6.0e-4, 6.0e-4, 6.0e-4]
    upper.add_geom(name="orthosis_upper_strut", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.008, 0, 0],
                   fromto=[0, geom.cuff_height + 0.05, z, 0, geom.upper_y + 0.03, z], mass=0, density=0,
                   contype=0, conaffinity=0, rgba=[0.85, 0.45, 0.1, 1])
    upper.add_geom(name="orthosis_upper_band", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.045, 0.02, 0.07],
                   pos=[-0.03, geom.upper_y, 0.0], mass=0, density=0, contype=0, conaffinity=0,
                   rgba=[0.85, 0.45, 0.1, 0.5])
    upper.add_site(name="cable_anchor", pos=list(geom.anchor), size=[0.006, 0, 0])

    tibia = spec.body("tibia_r")
    ankle_y = float(np.asarray(spec.body("talus_r").pos)[1])   # ankle axis height in the tibia frame
    for i, c in enumerate(centers):
        pos = np.asarray(c) + geom.cuff_offset + np.array([0.0, ankle_y, 0.0])
        tibia.add_geom(name=f"efm_shin_{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[geom.shin_sphere_radius, 0, 0],
                       pos=pos, mass=0, density=0, contype=0, conaffinity=0, rgba=[0.9, 0.2, 0.2, 0.5], group=1)

    bushing = spec.add_tendon(name="orthosis_bushing", stiffness=geom.bushing_stiffness,
                              damping=geom.bushing_damping, springlength=[0.0, 0.0])
    bushing.wrap_joint("orthosis_joint", 1.0)
    bushing.wrap_joint("ankle_angle_r", -1.0)

    cable = spec.add_tendon(name="orthosis_cable", rgba=[0.1, 0.1, 0.1, 1], width=0.003)
    cable.wrap_site("cable_anchor")
    cable.wrap_site("cable_heel")
    act = spec.add_actuator(name="orthosis_actuator", trntype=mujoco.mjtTrn.mjTRN_TENDON, target="orthosis_cable")
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_NONE
    act.dyntype = mujoco.mjtDyn.mjDYN_NONE
    gp = np.zeros(10)
    gp[0] = -float(max_force)        # negative tendon force = pulling
    act.gainprm = gp
    act.ctrllimited = True
    act.ctrlrange = [0.0, 1.0]


# ----------------------------------------------------------------------------- pHRI (EFM)
def cuff_efm(geom: OrthosisGeometry = OrthosisGeometry(), params: Mapping[str, float] | None = None):
    """The cuff's `hil_sim.efm.EfmMesh` (cached spring data; force on the shin spheres, cuff frame)."""
    from hil_sim.efm import EfmMesh

    verts, faces, _ = cuff_geometry(geom)
    return EfmMesh(verts, faces, EFM_PARAMS if params is None else params)
