"""Hybrid human driver for the HIL plant: spring-tracked body, muscle-actuated right ankle.

`AnkleMuscleDriver` keeps `SpringTrackingDriver`'s joint springs on the pelvis (tx, tilt, optional
vertical support), both hips and knees and the LEFT ankle, but removes the spring from the RIGHT
ankle. The right ankle is moved only by its own Hill muscles (gastroc_r, soleus_r, tib_ant_r: the
model's muscles with a moment arm on ankle_angle_r), so a weakened right soleus shows in the gait.

Each call (every physics step, after `mj_step1`, so moment arms, lengths and velocities are current):

    tau_demand = s * M_ID(t) * gate + PD,   PD = kp (q_ref - q) + kd (qd_ref - qd)      (N*m, + = dorsiflexion)

with M_ID the reference inverse-dynamics ankle moment (`ReferenceGait.at(t).moments`, indexed by the time
since the plant's right touchdown), s = plant body weight / reference body weight, gate = min(1, right-foot
load / load_gate_bw), q the right ankle angle. The PD is asymmetric: when it asks for plantarflexion (< 0) it
uses kp_plantar / kd_plantar instead. The demand minus the muscles' passive torque is split over the muscles
that can produce its sign with the least sum of squared activations (closed form, saturating muscles at 1 and
redistributing), using each muscle's moment arm (`data.actuator_moment`) and its force at full activation
computed from the HEALTHY maximal isometric force (frozen at construction). Activations become excitations
through the activation dynamics inverse (`hil_sim.drivers.excitation_for_activation`).

Like the paper's fixed pi_human the driver acts as for the healthy body and does not compensate the
weakness by itself, and it is blind to the orthosis: it never reads the cable force, the orthosis joint or
the cuff contact. Its feedback reacts to the resulting error as a human's would, but only weakly on the
plantarflexion side (kp_plantar 80 vs kp 400 N*m/rad): with a stiff symmetric PD the feedback made up for
the weak soleus (2.2 deg healthy vs 3.0 deg at omega 93.75), now the ankle drifts into dorsiflexion in
stance (3.8 -> 6.4 deg; BENCHMARKS.md ## hybrid_driver).

Gains: `hil_sim/hybrid_driver.yaml` (`load_ankle_gains`, `default_ankle_gains`), used whenever no
`AnkleGains` is passed; the dataclass defaults are the old symmetric ones. Units SI, angles rad.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import yaml

from hil_sim.drivers import excitation_for_activation
from hil_sim.model import MUSCLES
from hil_sim.physics_plant import SpringTrackingDriver

#: right-ankle muscles of gait10dof18musc (plantarflexors gastroc/soleus, dorsiflexor tib_ant)
ANKLE_MUSCLES_R: tuple[str, ...] = ("gastroc_r", "soleus_r", "tib_ant_r")


@dataclass(frozen=True)
class AnkleGains:
    """Right-ankle torque demand: PD gains (N*m/rad, N*m*s/rad), feed-forward scale, activation floor.

    The shipped values live in `hil_sim/hybrid_driver.yaml`; these defaults are the symmetric kp 400 / kd 20."""

    kp: float = 400.0
    kd: float = 20.0
    feedforward: float = 1.0          # multiplier on the mass-scaled reference ID moment
    min_activation: float = 0.01
    passive_damping: float = 0.5      # N*m*s/rad left on the right ankle dof (numerical hygiene)
    load_gate_bw: float = 0.3         # >0: feed-forward scaled by min(1, right-foot load / (this * BW))
    contact_timed: bool = True        # index the ID moment by the time since the right foot's touchdown
    touchdown_bw: float = 0.1         # right-foot load (BW) that counts as touchdown after a swing
    kp_plantar: float | None = None   # PD gains used when the PD demand asks for plantarflexion (< 0);
    kd_plantar: float | None = None   # None = kp / kd (symmetric feedback)

    @classmethod
    def from_mapping(cls, values: Mapping, where: str = "ankle gains") -> AnkleGains:
        """Validated gains from a YAML mapping (unknown keys and non-numbers are errors naming the field)."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        if not isinstance(values, Mapping):
            raise ValueError(f"{where}: expected a mapping of {sorted(names)}, got {values!r}")
        unknown = set(values) - set(names)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(names)}")
        kw = {}
        for k, v in values.items():
            if k == "contact_timed":
                if not isinstance(v, bool):
                    raise ValueError(f"{where}.{k}: true or false, got {v!r}")
            elif v is None and k in ("kp_plantar", "kd_plantar"):
                pass
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{where}.{k}: a finite number >= 0 expected, got {v!r}")
            else:
                v = float(v)
            kw[k] = v
        return cls(**kw)


#: the driver's gains file (the `ankle` mapping is `AnkleGains`)
GAINS_YAML = Path(__file__).with_name("hybrid_driver.yaml")


def load_ankle_gains(path: str | Path | None = None) -> AnkleGains:
    """`AnkleGains` from the `ankle` mapping of a YAML file (default `hil_sim/hybrid_driver.yaml`)."""
    p = Path(path) if path is not None else GAINS_YAML
    if not p.is_file():
        raise FileNotFoundError(f"hybrid driver gains: {p} not found; pass an existing YAML with an 'ankle' mapping")
    doc = yaml.safe_load(p.read_text()) or {}
    if not isinstance(doc, dict) or "ankle" not in doc:
        raise ValueError(f"{p}: needs a top-level 'ankle' mapping of AnkleGains fields")
    return AnkleGains.from_mapping(doc["ankle"], f"{p.name}: ankle")


@functools.lru_cache(maxsize=1)
def default_ankle_gains() -> AnkleGains:
    """The gains of `hil_sim/hybrid_driver.yaml` (read once)."""
    return load_ankle_gains()


class AnkleMuscleDriver(SpringTrackingDriver):
    """Springs everywhere but the right ankle; the right ankle by its Hill muscles (see module doc).

    `healthy_gainprm`: the muscles' healthy gainprm rows (nu, >=9), or `weakness` (muscle -> percent lost,
    as `ModelVariant.weakness`) from which the healthy maximal isometric forces are recovered; with
    neither the model is taken as healthy. Other keyword arguments go to `SpringTrackingDriver`
    (default vertical_support 5000 N/m, as `MujocoPlant`'s default driver).
    """

    def __init__(self, model: mujoco.MjModel, reference=None, gains: AnkleGains | None = None,
                 healthy_gainprm: np.ndarray | None = None, weakness: Mapping[str, float] | None = None,
                 vertical_support: float = 40000.0, height_profile: bool = True, foot_sink_m: float = 0.0,
                 velocity_feedforward: bool = False, joint_springs: Mapping[str, tuple[float, float]] | None = None,
                 **spring_kw):
        self._profile = None
        if height_profile:
            from hil_sim.drivers import ground_height_profile
            from hil_sim.model import FOOT_SPHERES
            from hil_sim.reference import ReferenceGait

            reference = reference if reference is not None else ReferenceGait()
            feet = [model.geom(f"hc_{fs.name}").id for fs in FOOT_SPHERES]
            prof = ground_height_profile(model, reference, feet)
            self._profile = lambda t: prof(t) - foot_sink_m
            spring_kw.setdefault("ground_offset", 0.0)
        spring_kw.setdefault("stiffness", 5000.0)
        spring_kw.setdefault("damping", 200.0)
        super().__init__(model, reference, vertical_support=vertical_support, **spring_kw)
        gains = gains if gains is not None else default_ankle_gains()
        self.gains = gains
        self.ankle_gains = gains
        self.joint_springs = dict(joint_springs or {})
        jr = model.joint("ankle_angle_r")
        self._ankle_jnt = int(jr.id)
        self._ankle_q = int(jr.qposadr[0])
        self._ankle_v = int(jr.dofadr[0])
        self._ankle_k = self.coords.index("ankle_angle_r")
        # springs on everything of SpringTrackingDriver except the right ankle
        keep = self._jnt != self._ankle_jnt
        self._spring_jnt = self._jnt[keep]
        self._spring_qadr = self._qadr[keep]
        self._spring_cols = np.flatnonzero(keep)
        self.muscle_names = tuple(n for n in ANKLE_MUSCLES_R if n in MUSCLES)
        self._mus = np.array([model.actuator(n).id for n in self.muscle_names])
        self._ctrl_idx = np.array([MUSCLES.index(n) for n in self.muscle_names])
        prm = np.array(model.actuator_gainprm[self._mus, :9], dtype=float)
        if healthy_gainprm is not None:
            prm = np.array(np.asarray(healthy_gainprm)[self._mus, :9], dtype=float)
        elif weakness:
            for k, n in enumerate(self.muscle_names):
                keep_frac = 1.0 - float(weakness.get(n, 0.0)) / 100.0
                if keep_frac <= 0.0:
                    raise ValueError(f"{n}: 100 % weakness leaves no force to recover the healthy one from")
                prm[k, 2] /= keep_frac
        self._prm = prm
        self._lr = model.actuator_lengthrange[self._mus].copy()
        self._acc0 = model.actuator_acc0[self._mus].copy()
        self._dyn = model.actuator_dynprm[self._mus, :2].copy()
        self._mass_scale = float(model.body_subtreemass[0]) * 9.81 / float(self.reference.body_weight_n)
        self._out = np.zeros(len(MUSCLES))
        self._feet_r = np.array([model.body("calcn_r").id, model.body("toes_r").id])
        self._bw = float(model.body_subtreemass[0]) * 9.81
        self._swing, self._t_touchdown = False, 0.0
        gr = np.array([self.reference.grf(t)[0][1] for t in np.linspace(0, self._period, 400, endpoint=False)])
        self._stance_s = float(np.flatnonzero(gr > 20.0).max() + 1) / 400 * self._period   # reference stance
        # one period of the right-ankle reference (angle, velocity, scaled ID moment) at 1 ms
        ts = np.arange(self._n + 1) * (self._period / self._n)
        self._ank_tab = np.array([self._ankle_reference_exact(t) for t in ts])
        # reference speeds of the sprung coordinates: the joint dampers (which damp absolute speed) get a
        # matching generalized force c * qd_ref, so they damp the tracking error, not the motion
        self.velocity_feedforward = velocity_feedforward
        self._qd_tab = np.array([self.target(t)[1][self._idx] for t in ts])[:, self._spring_cols]
        self._spring_dadr = model.jnt_dofadr[self._spring_jnt]
        self._spring_c = np.zeros(len(self._spring_jnt))
        self.last_demand = 0.0            # N*m, torque demand of the last call
        self.last_activation = np.zeros(len(self.muscle_names))
        self.dt_model = float(model.opt.timestep)

    def target(self, t: float):
        q, qd, _ = super().target(t)
        if getattr(self, "_profile", None) is not None:
            q[self._ty] += self._profile(t)
        return q, qd, None

    # ------------------------------------------------------------------ driver interface
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        super().reset(model, data)
        for name, (k, c) in self.joint_springs.items():
            j = model.joint(name)
            model.jnt_stiffness[j.id] = k
            model.dof_damping[j.dofadr[0]] = c
        model.jnt_stiffness[self._ankle_jnt] = 0.0
        model.dof_damping[self._ankle_v] = self.gains.passive_damping
        self._spring_c[:] = model.dof_damping[self._spring_dadr]
        self._out[:] = 0.0
        self._swing, self._t_touchdown = False, 0.0
        self.last_activation[:] = 0.0
        self.last_demand = 0.0

    def ankle_reference(self, t: float) -> tuple[float, float, float]:
        """(angle rad, velocity rad/s, mass-scaled ID moment N*m) of the right ankle at t (1 ms table)."""
        i, f = self._table_index(t)
        r = self._ank_tab[i] * (1.0 - f) + self._ank_tab[i + 1] * f
        return float(r[0]), float(r[1]), float(r[2])

    def _id_at(self, t: float) -> float:
        """Unscaled reference ID ankle moment at time t (table)."""
        i, f = self._table_index(t)
        return float(self._ank_tab[i, 2] * (1.0 - f) + self._ank_tab[i + 1, 2] * f) / self._mass_scale

    def _ankle_reference_exact(self, t: float) -> tuple[float, float, float]:
        s = self.reference.at(t)
        i = self.reference.index("ankle_angle_r")
        return float(s.q[i]), float(s.qd[i]), self._mass_scale * float(s.moments[2])

    def moment_arms(self, data: mujoco.MjData) -> np.ndarray:
        """Moment arm (m, MuJoCo sign: torque = arm * force, force < 0 pulling) of each ankle muscle."""
        arm = np.zeros(len(self._mus))
        for k, i in enumerate(self._mus):
            adr, nnz = data.moment_rowadr[i], data.moment_rownnz[i]
            cols = data.moment_colind[adr:adr + nnz]
            hit = np.flatnonzero(cols == self._ankle_v)
            if hit.size:
                arm[k] = data.actuator_moment[adr + hit[0]]
        return arm

    def muscle_torques(self, data: mujoco.MjData) -> np.ndarray:
        """Torque (N*m, + = dorsiflexion) each ankle muscle applies to ankle_angle_r now (actual forces)."""
        return self.moment_arms(data) * data.actuator_force[self._mus]

    def torque_per_activation(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(ankle torque at full activation minus passive, passive torque) per muscle, N*m, healthy."""
        arm = self.moment_arms(data)
        gain = np.empty(len(self._mus))
        bias = np.empty(len(self._mus))
        for k, i in enumerate(self._mus):
            ln, vel = data.actuator_length[i], data.actuator_velocity[i]
            gain[k] = mujoco.mju_muscleGain(ln, vel, self._lr[k], self._acc0[k], self._prm[k])
            bias[k] = mujoco.mju_muscleBias(ln, self._lr[k], self._acc0[k], self._prm[k])
        return arm * gain, arm * bias

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        i, f = self._table_index(t)
        q = self._tab[i] * (1.0 - f) + self._tab[i + 1] * f
        q[self._k_tx] += self.ground_speed * t
        model.qpos_spring[self._spring_qadr] = q[self._spring_cols]
        if self.velocity_feedforward:
            qd = self._qd_tab[i] * (1.0 - f) + self._qd_tab[i + 1] * f
            data.qfrc_applied[self._spring_dadr] = self._spring_c * qd
        g = self.gains
        q_ref, qd_ref, m_id = self.ankle_reference(t)
        # the plant wrote this step's Hertz foot forces into xfrc_applied before calling the driver
        load = float(data.xfrc_applied[self._feet_r, 2].sum()) / self._bw
        if g.contact_timed:
            if load < 0.02:
                self._swing = True
            elif self._swing and load > g.touchdown_bw:
                self._swing = False
                self._t_touchdown = t
            ts = t - self._t_touchdown
            m_id = self._mass_scale * self._id_at(ts) if (not self._swing and ts < self._stance_s) else 0.0
        ff = g.feedforward * m_id
        if g.load_gate_bw > 0.0:
            ff *= min(1.0, max(0.0, load / g.load_gate_bw))
        e, ed = q_ref - data.qpos[self._ankle_q], qd_ref - data.qvel[self._ankle_v]
        pd = g.kp * e + g.kd * ed
        if pd < 0.0 and (g.kp_plantar is not None or g.kd_plantar is not None):
            pd = min(0.0, (g.kp if g.kp_plantar is None else g.kp_plantar) * e
                     + (g.kd if g.kd_plantar is None else g.kd_plantar) * ed)
        demand = ff + pd
        self.last_demand = float(demand)
        tpa, passive = self.torque_per_activation(data)
        a = distribute_torque(demand - float(passive.sum()), tpa, g.min_activation)
        self.last_activation = a
        act = data.act[self._mus]
        out = self._out
        out[:] = 0.0
        out[self._ctrl_idx] = excitation_for_activation(act, a, self._dyn, self.dt_model)
        return out


def distribute_torque(torque: float, per_activation: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """Activations a in [floor, 1] with sum(per_activation * a) = torque and least sum(a^2) (pure).

    Muscles whose torque at full activation has the demand's sign share it in proportion to that torque
    (least-norm solution); saturated ones are held at 1 and the rest redistributed; the others stay at
    `floor`. The floor activations' own torque is accounted for. If the demand exceeds what the able
    muscles give at full activation, they all saturate (the demand is not met).
    """
    tpa = np.asarray(per_activation, dtype=float)
    a = np.full(tpa.shape, float(floor))
    rest = float(torque) - float(tpa @ a)
    free = (np.sign(tpa) == np.sign(rest)) & (tpa != 0.0)
    for _ in range(len(tpa)):
        if rest == 0.0 or not free.any():
            break
        w = tpa[free]
        add = w * rest / float(w @ w)
        cand = a[free] + add
        if (cand <= 1.0).all():
            a[free] = cand
            break
        idx = np.flatnonzero(free)
        sat = idx[cand > 1.0]
        rest -= float(tpa[sat] @ (1.0 - a[sat]))
        a[sat] = 1.0
        free[sat] = False
    return a


def hybrid_driver_for(plant, gains: AnkleGains | None = None, **kw) -> AnkleMuscleDriver:
    """An `AnkleMuscleDriver` for a built `MujocoPlant` (healthy forces from `plant.variant.weakness`)."""
    return AnkleMuscleDriver(plant.model, gains=gains, weakness=plant.variant.weakness, **kw)


def use_hybrid_driver(plant, gains: AnkleGains | None = None, seed: int | None = None, **kw) -> AnkleMuscleDriver:
    """Install the hybrid driver on `plant` (replacing its driver) and reset it; returns the driver."""
    drv = hybrid_driver_for(plant, gains, **kw)
    plant.driver = drv
    plant.control_every = 1
    plant.reset(seed)
    return drv
