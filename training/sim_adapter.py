"""The MuJoCo human(+orthosis) model the training environments step, behind one small class.

Private adapter: it uses the physics owner's `hil_sim.model.build_model` when that exists and accepts
our keywords; until then (and as a fallback) it builds a stand-in from the shared MJCF conversion of
gait10dof18musc: `collision="predefined"` removed, lumbar welded at 0 (9 DOF), bone-mesh contacts
replaced by three spheres per foot (heel, 1st metatarsal, toe) in MuJoCo soft contact, and the orthosis
modelled as an ideal cable actuator on the right ankle (pure delay + first-order contraction lag,
configurable maximal force and lever arm). The stand-in has no EFM cuff: its pHRI figures are the
cable-equivalent cuff load (assist torque / cuff lever), flagged as such in `pHRI_model`.

Frames: world z up, x forward. GRF vectors are [horizontal (x), vertical (z)] in N on the foot.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hil_sim.reference import COORDINATES, MUSCLES

MJCF = Path(__file__).resolve().parents[1] / "hil_sim" / "assets" / "gait10dof18musc" / "gait10dof18musc_cvt3.xml"
HUMAN_JOINTS = tuple(c for c in COORDINATES if c != "lumbar_extension")   # the 9 DOF

# Foot spheres: (body, position in body frame (m), radius (m)); calcn frame: x forward, y up.
FOOT_SPHERES = {
    "r": (("calcn_r", (0.025, 0.012, 0.0), 0.025), ("calcn_r", (0.165, -0.002, 0.015), 0.012),
          ("toes_r", (0.055, -0.004, 0.0), 0.01)),
    "l": (("calcn_l", (0.025, 0.012, 0.0), 0.025), ("calcn_l", (0.165, -0.002, -0.015), 0.012),
          ("toes_l", (0.055, -0.004, 0.0), 0.01)),
}


@dataclass(frozen=True)
class OrthosisParams:
    """Stand-in orthosis actuator: F = max_force * x, x lagging the delayed command (first order)."""

    max_force_n: float = 1000.0     # cable force at full activation
    lever_m: float = 0.06           # cable moment arm about the ankle
    delay_s: float = 0.0            # pure actuator delay
    time_constant_s: float = 0.05   # contraction lag
    cuff_lever_m: float = 0.30      # ankle axis to cuff contact, for the cable-equivalent pHRI


@dataclass(frozen=True)
class SimConfig:
    soleus_weakness_pct: float = 0.0          # right soleus: keeps (100 - w) % of its max isometric force
    muscle: str = "soleus_r"                  # which muscle the weakness applies to
    orthosis: bool = False
    orthosis_params: OrthosisParams = OrthosisParams()
    timestep: float = 0.0025                  # physics step (s); control period is a multiple
    mjcf: str = str(MJCF)


def _build_fallback_spec(cfg: SimConfig) -> mujoco.MjSpec:
    path = Path(cfg.mjcf)
    if not path.is_file():
        raise FileNotFoundError(f"MJCF {path} not found; set SimConfig.mjcf to the gait10dof18musc_cvt3.xml")
    xml = path.read_text().replace(' collision="predefined"', "")
    # weld the lumbar joint (9-DOF variant) and drop the bone-mesh contact pairs
    xml = "\n".join(ln for ln in xml.splitlines() if 'name="lumbar_extension"' not in ln)
    start, end = xml.find("<contact>"), xml.find("</contact>")
    xml = xml[:start] + xml[end + len("</contact>"):]
    start, end = xml.find("<keyframe>"), xml.find("</keyframe>")
    if start >= 0:
        xml = xml[:start] + xml[end + len("</keyframe>"):]
    spec = mujoco.MjSpec.from_string(xml)
    spec.meshdir = str(path.parent) + "/"
    spec.option.timestep = cfg.timestep
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
    # muscle path points on massless sliders: stiff couplings, no limits fighting them
    coupled = set()
    for e in spec.equalities:
        e.solref = [2.0 * cfg.timestep, 1.0]
        coupled.add(e.name1)
    for j in spec.joints:
        if j.name in coupled:
            j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    # the MJCF limits pelvis_tx to +-5 m: at ~1.1 m/s overground the body hit it after ~4.5 s (a 10 s
    # evaluation 'fell' at 6.3 s, late training episodes were stopped by it); walking distance is unbounded
    spec.joint("pelvis_tx").limited = mujoco.mjtLimited.mjLIMITED_FALSE
    floor = spec.geom("ground-plane")
    floor.contype = 1
    floor.conaffinity = 1
    for side, spheres in FOOT_SPHERES.items():
        for k, (body, pos, radius) in enumerate(spheres):
            g = spec.body(body).add_geom()
            g.name = f"foot_{side}_{k}"
            g.type = mujoco.mjtGeom.mjGEOM_SPHERE
            g.size = [radius, 0, 0]
            g.pos = list(pos)
            g.contype = 1
            g.conaffinity = 0
            g.friction = [0.8, 0.005, 0.0001]
            g.solref = [0.01, 1.0]
            g.solimp = [0.9, 0.95, 0.001, 0.5, 2]
            g.rgba = [0.2, 0.6, 0.9, 1]
    if cfg.orthosis:
        a = spec.add_actuator()
        a.name = "orthosis_cable"
        a.target = "ankle_angle_r"
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        p = cfg.orthosis_params
        a.gear = [-p.max_force_n * p.lever_m, 0, 0, 0, 0, 0]   # plantarflexion (negative) torque
        a.ctrlrange = [0.0, 1.0]
        a.ctrllimited = True
    return spec


class Sim:
    """Compiled model + data + the indices training needs; `reset_to(q, qd)` poses it consistently."""

    def __init__(self, cfg: SimConfig = SimConfig()):
        self.cfg = cfg
        self.model = _build_fallback_spec(cfg).compile()
        self.pHRI_model = "cable-equivalent (stand-in model, no EFM)"
        m = self.model
        self.data = mujoco.MjData(m)
        self.qadr = np.array([m.joint(n).qposadr[0] for n in HUMAN_JOINTS])
        self.dadr = np.array([m.joint(n).dofadr[0] for n in HUMAN_JOINTS])
        self.muscle_ids = np.array([m.actuator(n).id for n in MUSCLES])
        self.orthosis_id = m.actuator("orthosis_cable").id if cfg.orthosis else None
        self.healthy_gain = m.actuator_gainprm[:, 2].copy()         # max isometric force (N)
        self.apply_weakness(cfg.muscle, cfg.soleus_weakness_pct)
        self.foot_geoms = {s: {m.geom(f"foot_{s}_{k}").id for k in range(3)} for s in "rl"}
        self.heel_geom = {s: m.geom(f"foot_{s}_0").id for s in "rl"}
        self.floor = m.geom("ground-plane").id
        self.pelvis_body = m.body("pelvis").id
        # coupled (equality-driven) coordinates: (dependent qadr, dadr, independent qadr, dadr, poly)
        self._couplings = []
        for e in range(m.neq):
            if m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and m.eq_obj2id[e] >= 0:
                j1, j2 = m.eq_obj1id[e], m.eq_obj2id[e]
                self._couplings.append((m.jnt_qposadr[j1], m.jnt_dofadr[j1], m.jnt_qposadr[j2],
                                        m.jnt_dofadr[j2], m.eq_data[e][:5].copy(),
                                        m.qpos0[m.jnt_qposadr[j1]], m.qpos0[m.jnt_qposadr[j2]]))
        self.total_mass = float(m.body_subtreemass[0])
        self.body_weight_n = self.total_mass * float(-m.opt.gravity[2])
        p = cfg.orthosis_params
        self._cmd_queue: collections.deque[float] = collections.deque()
        self._delay_steps = int(round(p.delay_s / m.opt.timestep))
        self.orthosis_state = 0.0

    # -- variants -----------------------------------------------------------------------------------
    def apply_weakness(self, muscle: str, weakness_pct: float) -> None:
        """Scale `muscle`'s max isometric force to (100 - weakness_pct) % of healthy (others healthy)."""
        if not 0.0 <= weakness_pct < 100.0:
            raise ValueError(f"weakness must be in [0, 100) %, got {weakness_pct}")
        m = self.model
        m.actuator_gainprm[:, 2] = self.healthy_gain
        m.actuator_biasprm[:, 2] = self.healthy_gain
        i = m.actuator(muscle).id
        m.actuator_gainprm[i, 2] = self.healthy_gain[i] * (1.0 - weakness_pct / 100.0)
        m.actuator_biasprm[i, 2] = m.actuator_gainprm[i, 2]

    # -- state ------------------------------------------------------------------------------------
    def set_pose(self, q: np.ndarray, qd: np.ndarray, act: np.ndarray | None = None) -> None:
        """Set the 9 coordinates (HUMAN_JOINTS order), their speeds, the coupled ones, activations."""
        d = self.data
        mujoco.mj_resetData(self.model, d)      # also the solver warm start: episodes reproducible
        d.qpos[:] = self.model.qpos0
        d.qvel[:] = 0.0
        d.qpos[self.qadr] = q
        d.qvel[self.dadr] = qd
        for qa, da, qb, db, c, y0, x0 in self._couplings:
            x = d.qpos[qb] - x0
            d.qpos[qa] = y0 + c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3 + c[4] * x**4
            d.qvel[da] = (c[1] + 2 * c[2] * x + 3 * c[3] * x**2 + 4 * c[4] * x**3) * d.qvel[db]
        d.act[:] = 0.0
        if act is not None:
            d.act[self.muscle_ids] = act
        d.ctrl[:] = 0.0
        d.qfrc_applied[:] = 0.0          # no stale residual / support forces from a previous episode
        d.xfrc_applied[:] = 0.0
        self._cmd_queue.clear()
        self._cmd_pending = 0.0
        self.orthosis_state = 0.0
        mujoco.mj_forward(self.model, d)

    def place_on_ground(self, clearance: float = 0.0) -> None:
        """Shift pelvis_ty so the lowest foot sphere just touches the floor (z = clearance)."""
        d = self.data
        lowest = min(d.geom_xpos[g][2] - self.model.geom_size[g][0]
                     for s in "rl" for g in self.foot_geoms[s])
        d.qpos[self.qadr[HUMAN_JOINTS.index("pelvis_ty")]] -= lowest - clearance
        mujoco.mj_forward(self.model, d)

    def q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    def qd(self) -> np.ndarray:
        return self.data.qvel[self.dadr].copy()

    # -- orthosis actuator --------------------------------------------------------------------------
    def set_orthosis_command(self, u: float) -> None:
        """Queue the 0..1 command; it acts after the pure delay and the contraction lag."""
        if self.orthosis_id is None:
            raise RuntimeError("this Sim has no orthosis; build it with SimConfig(orthosis=True)")
        self._cmd_pending = float(np.clip(u, 0.0, 1.0))

    def _advance_orthosis(self) -> None:
        if self.orthosis_id is None:
            return
        p = self.cfg.orthosis_params
        self._cmd_queue.append(getattr(self, "_cmd_pending", 0.0))
        delayed = self._cmd_queue.popleft() if len(self._cmd_queue) > self._delay_steps else 0.0
        dt = self.model.opt.timestep
        self.orthosis_state += (delayed - self.orthosis_state) * min(1.0, dt / p.time_constant_s)
        self.data.ctrl[self.orthosis_id] = self.orthosis_state

    def step(self, muscle_ctrl: np.ndarray, n: int = 1) -> None:
        """Advance n physics steps with the 18 muscle excitations held."""
        self.data.ctrl[self.muscle_ids] = muscle_ctrl
        for _ in range(n):
            self._advance_orthosis()
            mujoco.mj_step(self.model, self.data)

    # -- measurements -----------------------------------------------------------------------------
    def grf(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground reaction force on the right and left foot: ([horizontal, vertical] N) each."""
        m, d = self.model, self.data
        out = {"r": np.zeros(2), "l": np.zeros(2)}
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g = c.geom2 if c.geom1 == self.floor else c.geom1
            side = "r" if g in self.foot_geoms["r"] else "l" if g in self.foot_geoms["l"] else None
            if side is None:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            frame = c.frame.reshape(3, 3)
            world = frame.T @ f6[:3]
            if c.geom1 != self.floor:    # force on geom2 from geom1 convention: flip to 'on the foot'
                world = -world
            out[side] += np.array([world[0], world[2]])
        return out["r"], out["l"]

    def assist_torque(self) -> float:
        """Orthosis torque about the ankle (N*m, dorsiflexion +; the cable gives negative)."""
        if self.orthosis_id is None:
            return 0.0
        return float(self.data.actuator_force[self.orthosis_id] * self.model.actuator_gear[self.orthosis_id, 0])

    def cuff_force(self) -> np.ndarray:
        """Cable-equivalent cuff load (N) in the orthosis local frame [x normal, y along shank]."""
        tau = self.assist_torque()
        p = self.cfg.orthosis_params
        return np.array([tau / p.cuff_lever_m, 0.0])

    def pelvis_height(self) -> float:
        return float(self.data.xpos[self.pelvis_body][2])

    def pelvis_velocity(self) -> float:
        return float(self.data.qvel[self.dadr[HUMAN_JOINTS.index("pelvis_tx")]])


def ground_alignment(sim: Sim, reference, samples: int = 120) -> tuple[float, float]:
    """(pelvis_ty offset m, ground speed m/s) that put the reference on this model's floor.

    The reference is treadmill walking (pelvis_tx almost constant). Offset: median over the cycle of
    the lowest foot-sphere bottom (one foot is always down). Speed: mean backward speed of the right
    heel relative to the pelvis over 10-35 % of the cycle (foot flat on the belt).
    """
    from hil_sim.drivers import CoordinateMap

    cm = CoordinateMap(sim.model)
    ts = np.linspace(0.0, reference.period, samples, endpoint=False)
    lowest, heel_rel = [], []
    d = sim.data
    for t in ts:
        d.qpos[:] = sim.model.qpos0
        cm.set_state(d, reference.q(t)[cm.ref_index], reference.qd(t)[cm.ref_index])
        mujoco.mj_kinematics(sim.model, d)
        lowest.append(min(d.geom_xpos[g][2] - sim.model.geom_size[g][0] for s in "rl" for g in sim.foot_geoms[s]))
        heel_rel.append(d.geom_xpos[sim.heel_geom["r"]][0] - d.xpos[sim.pelvis_body][0])
    v = np.gradient(np.array(heel_rel), ts)
    sel = (ts >= 0.10 * reference.period) & (ts <= 0.35 * reference.period)
    return -float(np.median(lowest)), -float(np.mean(v[sel]))
