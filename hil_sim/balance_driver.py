"""Driver (b) for the HIL plant: a balance-aware walker (SIMBICON-style) without pelvis support.

Method (Yin et al. 2007, SIMBICON, on the reference gait), every control period (2.5 ms):

1. Gait phase from foot contact events (`ContactPhase`): the plant's Hertz foot forces
   (`data.xfrc_applied` of calcn/toes) switch the stance leg at each heel strike; the reference time
   runs from the reference's own heel-strike time of that leg (held after `max_stretch` steps), so a
   slow or fast step does not desynchronise the reference.
2. Joint torques on the 6 leg coordinates: PD to the reference (q, qd at the reference time, the
   error predicted `lead_s` ahead against the activation lag) plus the mass-scaled reference
   inverse-dynamics moment (`feedforward`). The swing hip tracks a world-frame thigh angle corrected
   by c_d (d - d_ref) + c_v (v - v_ref) (d, v: horizontal COM position relative to the stance ankle
   and COM velocity, m and m/s, against the reference pose's). The stance hip holds the pelvis (HAT,
   lumbar removed) at the reference tilt: tau_stance_hip = -tau_torso - tau_swing_hip (pelvis tilt and
   hip axes are both world -y). On this model the reference swing toe dips to the floor ~0.2 s before
   the heel strike: a sin bump of extra swing knee flexion / ankle dorsiflexion keeps it clear.
3. Torque -> muscles (`actuation="muscle"`, default): bounded least squares over the 18 muscles with
   the actuator moment arms on the independent coordinates (knee/path-point couplings included) and
   each muscle's force-length-velocity gain (healthy strength), activations limited to what the
   activation dynamics reaches in one period, plus bounded reserve joint torques (OpenSim CMC's
   reserve actuators, `data.qfrc_applied`, reported in `last_reserve`); activations -> excitations by
   inverting the activation dynamics. Diagnostics: `actuation="torque"` (ideal joint torques) and
   `"torque_capped"` (the same clipped to the muscles' full-activation range, optional lag).
4. Optional pelvis residual (PD of pelvis tx/ty/tilt, `residual_scale`, default 0) in `last_residual`.

STATUS (17 Dec, healthy plant with the orthosis, actuator off, pelvis residual 0, 30 s limit; numbers from
`python -m bench.physics` and BENCHMARKS.md `## physics`, "driver (b) without pelvis support"):
* muscles only (default gains, found by CMA-ES; reserves 0) on `MujocoPlant(path_points="kinematic")`:
  walks 30 s (64 heel strikes, 0.47 m/s against the reference's 1.07), mean joint RMSE 15 deg (hips
  6-9, knees 30-35 incl. the swing bump and a crouched stance, ankles 5-6), right vertical GRF
  correlation 0.75, vertical GRF peak 1.4 BW. Target RMSE <= 5-10 deg: not met.
* on the default plant (path points as slide joints, which the muscle forces push off their
  couplings) it falls at 2.5 s; with reserves <= 140 N*m (about half the knee torque) at 19 s.
* soleus_r -87.5 % (healthy muscle model, no compensation): falls at 1.8 s.
* ideal joint torques (`TORQUE_WALKER_GAINS`): 30 s on the default plant; with a 20 ms torque lag it
  falls at 3 s (10 ms: 30 s). The walks are sensitive to the gains (fragile optimum).
Units: rad, rad/s, m, N, N*m; t in s of plant time.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hil_sim.cmc_driver import muscle_bias, muscle_gain
from hil_sim.drivers import (
    LEG_DOFS,
    PELVIS_DOFS,
    CoordinateMap,
    bounded_least_squares,
    excitation_for_activation,
    ground_alignment,
    ground_height_profile,
)
from hil_sim.model import FOOT_SPHERES
from hil_sim.reference import MOMENTS, MUSCLES, ReferenceGait

RIGHT, LEFT = 0, 1


# ----------------------------------------------------------------------------- contact phase machine
class ContactPhase:
    """State-driven gait phase: which leg is in stance and the reference time within the cycle.

    `t_strike`: reference times (s) of the right and left heel strikes (right = 0);
    `period`: reference cycle (s). `update(t, load_r, load_l)` with the feet's vertical loads in body
    weights: a heel strike of the swing leg (its load rises above `touchdown_bw` after it was below
    `liftoff_bw`, and at least `min_step` of the reference half cycle has passed) makes it the stance
    leg. The reference time is t_strike[stance] + (t - t_enter), held at `max_stretch` times the
    reference step duration when the step takes longer. `strike_offset` (s): the reference time a
    detected heel strike maps to, after the reference's own strike (on a model whose feet differ from
    the subject's, contact comes later in the reference motion). `sync` (0..1): how far a heel strike
    moves the reference time to that strike (1, default: all the way, a pure contact phase; 0: not at
    all, the reference time runs on with the clock and only the stance leg switches; in between: the
    jump is scaled by `sync`, so the phase follows the contacts partly and the clock partly).
    Pure Python, no MuJoCo.
    """

    def __init__(self, t_strike: tuple[float, float], period: float, touchdown_bw: float = 0.1,
                 liftoff_bw: float = 0.02, min_step: float = 0.5, max_stretch: float = 1.25,
                 strike_offset: float = 0.0, sync: float = 1.0):
        if not 0.0 <= float(sync) <= 1.0:
            raise ValueError(f"sync must be in [0, 1], got {sync}")
        self.sync = float(sync)
        self.t_strike = (float(t_strike[0]), float(t_strike[1]))
        self.period = float(period)
        self.step_s = ((self.t_strike[1] - self.t_strike[0]) % self.period,
                       (self.t_strike[0] - self.t_strike[1]) % self.period)
        self.touchdown_bw, self.liftoff_bw = float(touchdown_bw), float(liftoff_bw)
        self.min_step, self.max_stretch = float(min_step), float(max_stretch)
        self.strike_offset = float(strike_offset)
        self.reset()

    def reset(self, t: float = 0.0, stance: int = RIGHT, t_ref: float | None = None) -> None:
        """Start in `stance` at plant time t, the reference at `t_ref` (default: that heel strike)."""
        self.stance = int(stance)
        t_ref = self.t_strike[stance] if t_ref is None else float(t_ref)
        self.t_enter = float(t) - ((t_ref - self.t_strike[stance]) % self.period)
        self.swing_lifted = False
        self.strikes = 0

    def elapsed(self, t: float) -> float:
        return float(t) - self.t_enter

    def update(self, t: float, load_r: float, load_l: float) -> float:
        """Advance with the loads (BW) at plant time t; returns the reference time (s, 0..period)."""
        swing = 1 - self.stance
        load_sw = load_l if swing == LEFT else load_r
        if load_sw < self.liftoff_bw:
            self.swing_lifted = True
        if (self.swing_lifted and load_sw > self.touchdown_bw
                and self.elapsed(t) > self.min_step * self.step_s[self.stance]):
            if self.sync < 1.0:
                # reference time a pure contact phase would jump to, and the one running on; move by sync
                r_new = self.t_strike[swing] + self.strike_offset
                r_cur = self.t_strike[self.stance] + (float(t) - self.t_enter)
                jump = (r_new - r_cur + 0.5 * self.period) % self.period - 0.5 * self.period
                r = r_cur + self.sync * jump
                el = (r - self.t_strike[swing] + 0.5 * self.period) % self.period - 0.5 * self.period
                self.t_enter = float(t) - el
            else:
                self.t_enter = float(t) - self.strike_offset
            self.stance = swing
            self.swing_lifted = False
            self.strikes += 1
        return self.reference_time(t)

    def reference_time(self, t: float) -> float:
        el = min(self.elapsed(t), self.max_stretch * self.step_s[self.stance])
        return (self.t_strike[self.stance] + el) % self.period


def _swing_bump(ts: np.ndarray, swing: np.ndarray, period: float, skew: float = 1.0) -> np.ndarray:
    """sin(pi x^skew) over each (periodic) swing interval of the boolean mask `swing` sampled at `ts`,
    x the fraction of the interval elapsed (skew > 1 moves the peak later); 0 outside."""
    out = np.zeros(len(ts))
    n = len(ts) - 1                                  # ts[-1] == period repeats ts[0]
    m = swing[:n]
    if not m.any() or m.all():
        return out
    start = int(np.flatnonzero(m & ~np.roll(m, 1))[0])
    idx = (np.arange(n) + start) % n
    length = int(np.argmin(m[idx])) if not m[idx].all() else n
    for j in range(length):
        out[idx[j]] = np.sin(np.pi * ((j + 0.5) / length) ** skew)
    out[-1] = out[0]
    return out


# ----------------------------------------------------------------------------- torque -> muscles
def torques_to_activations(tau: np.ndarray, torque_per_act: np.ndarray, passive: np.ndarray,
                           lower: np.ndarray, upper: np.ndarray, effort_weight: float = 1e-2,
                           reserve_limit: float = 0.0, reserve_weight: float = 1.0,
                           x0: np.ndarray | None = None, iterations: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Static optimisation: activations a (n,) and reserves r (m,) with

        min || A a + passive + r - tau ||^2 + effort_weight ||a||^2 + reserve_weight ||r||^2,
        lower <= a <= upper, |r| <= reserve_limit,

    A = `torque_per_act` (m joints, n muscles), N*m per unit activation; `passive` (m,) N*m the
    muscles give at zero activation; `tau` (m,) N*m wanted. Pure function.
    """
    m, n = torque_per_act.shape
    rl = float(reserve_limit)
    a_rows = np.vstack([np.hstack([torque_per_act, np.eye(m)]),
                        np.hstack([np.sqrt(effort_weight) * np.eye(n), np.zeros((n, m))]),
                        np.hstack([np.zeros((m, n)), np.sqrt(reserve_weight) * np.eye(m)])])
    b = np.concatenate([np.asarray(tau, float) - np.asarray(passive, float), np.zeros(n + m)])
    lo = np.concatenate([lower, np.full(m, -rl)])
    hi = np.concatenate([upper, np.full(m, rl)])
    sol = bounded_least_squares(a_rows, b, lo, hi, x0=x0, iterations=iterations)
    return sol[:n], sol[n:]


# ----------------------------------------------------------------------------- the driver
@dataclass(frozen=True)
class BalanceGains:
    """Gains of `BalanceDriver` (N*m/rad, N*m*s/rad unless stated). The defaults are the muscle walker
    found by CMA-ES (10-15 s episodes on the healthy plant with the orthosis, no pelvis support, score =
    seconds walked capped by forward progress, minus joint-error and mean-reserve penalties)."""

    kp_hip: float = 249.51087314603012
    kd_hip: float = 23.972065292297927
    kp_knee: float = 138.54713291781746
    kd_knee: float = 13.31108690571084
    kp_ankle: float = 632.2301017736293
    kd_ankle: float = 6.055330225284524   # explicit damping of the light foot: > ~8 chatters at dt 2.5 ms
    kp_swing_hip: float = 171.42741629084844
    kd_swing_hip: float = 16.470100739092942
    kp_torso: float = 5575.534258759841   # pelvis tilt (world), N*m/rad
    kd_torso: float = 535.6763398932517
    c_d: float = 1.4097669026340185       # swing-hip correction per m of COM offset (rad/m)
    c_v: float = 0.5244873091937967       # per m/s of COM velocity error (rad/(m/s))
    feedforward: float = 0.5148844817743856  # multiplier on the mass-scaled reference ID moments
    double_stance_share: bool = False     # split the torso torque over both hips by load in double stance
    max_torque: float = 400.0             # |joint torque| clip, N*m
    effort_weight: float = 0.001956013511694758  # (N*m)^2 per activation^2 in the static optimisation
    reserve_limit: float = 0.0             # |reserve| per leg coordinate, N*m (0: muscles only)
    reserve_weight: float = 0.01          # per (N*m)^2 of reserve (<< 1: reserves fill only what muscles cannot)
    residual_scale: float = 0.0           # 0..1 pelvis residual support (0: none)
    kp_residual: tuple[float, float, float] = (2000.0, 20000.0, 2000.0)  # N/m, N/m, N*m/rad
    kd_residual: tuple[float, float, float] = (200.0, 2000.0, 200.0)
    min_activation: float = 0.01
    lead_s: float = 0.030082580070953786  # PD on the error predicted this far ahead (s): activation-lag compensation
    torque_lag_s: float = 0.0             # "torque_capped" only: first-order lag of the torques (s)
    iterations: int = 60
    stance_mode: str = "joint"            # "vmc": stance legs realise a pelvis wrench (J^T W); "joint": SIMBICON
    kv_x: float = 300.0                   # forward pelvis speed feedback, N per m/s
    kp_z: float = 20000.0                 # pelvis height, N/m
    kd_z: float = 1000.0                  # N*s/m
    swing_knee_extra: float = 0.5970990448475824  # extra swing-knee flexion at mid-swing (rad, sin bump): toe clearance
    swing_ankle_extra: float = 0.06720972800969428  # extra swing-ankle dorsiflexion at mid-swing (rad)
    swing_bump_skew: float = 1.0026791630679228  # the bump's peak at x = 0.5^(1/skew) of the swing
    torso_mode: str = "stance_hip"        # "additive": hips share the tilt torque by load; "stance_hip": SIMBICON
    swing_hip_world: bool = True          # False: plain joint PD on every joint (no balance, no torso control)
    vmc_ankle: bool = False               # the stance ankle takes part in J^T W
    stance_joint_pd: float = 0.2          # fraction of the joint-space PD kept on stance legs in "vmc"
    min_step: float = 0.561150358024826   # heel strikes before this fraction of the reference step are ignored
    touchdown_bw: float = 0.1             # swing-foot load (BW) that counts as a heel strike
    strike_offset: float = 0.0            # s of reference time a detected heel strike maps to, past the reference's
    max_stretch: float = 1.616083004124604  # the reference time is held after this many reference steps
    torso_lean: float = 0.0               # rad added to the reference pelvis tilt the torso (stance hip) holds
    phase_sync: float = 1.0               # ContactPhase.sync: 1 = the reference time jumps to each heel strike
    stance_knee_scale: float = 1.0        # kp_knee / kd_knee multiplier on the stance leg's knee (against crouch)


#: Gains of the ideal-torque walker (`actuation="torque"`): CMA-ES (15 gains, 10 s episodes, score = seconds
#: walked capped by forward progress) on the healthy plant with the orthosis, no pelvis support. It walks
#: 30 s at ~0.5 m/s (half the reference speed); it needs up to 400 N*m at the hips, more than the hip
#: flexors give, and falls within 1-3 s once a 20-30 ms lag (the activation dynamics) is put on it.
TORQUE_WALKER_GAINS = BalanceGains(
    kp_hip=402.0, kd_hip=55.4, kp_knee=146.7, kd_knee=20.2, kp_ankle=743.9, kd_ankle=6.6,
    kp_swing_hip=167.6, kd_swing_hip=23.1, kp_torso=7963.0, kd_torso=1097.7, c_d=0.888, c_v=0.437,
    feedforward=0.314, swing_knee_extra=0.427, swing_ankle_extra=0.11, swing_bump_skew=1.602,
    min_step=0.749, max_stretch=2.0, stance_mode="joint", torso_mode="stance_hip", swing_hip_world=True,
    lead_s=0.0)


class BalanceDriver:
    """Driver (b): SIMBICON-style balance on the reference gait, muscles by static optimisation.

    `model`: the plant's model; `reference`: ReferenceGait (default the shipped one); `actuation`:
    "muscle" (default), "torque" (ideal joint torques through `qfrc_applied`, a diagnostic) or
    "torque_capped" (the same, each joint clipped to its muscles' full-activation range: a diagnostic).
    `healthy_strength`: muscle -> fraction of force kept, to think with the healthy muscles on a
    weakened model (default: the model's own). `control_dt`: s between calls (the plant holds the
    excitations in between). `solver`: "module" (default: this module's `torques_to_activations`, numpy)
    or "c" (`hil_sim.muscle_solver.torques_to_activations`, compiled, equal to round-off; numpy where no
    C compiler exists). Diagnostics of the last call: `last_torque` (6 leg N*m wanted),
    `last_reserve` (6, N*m applied), `last_residual` (3, pelvis N, N, N*m), `last_activation`,
    `t_ref`, `stance`.
    """

    def __init__(self, model: mujoco.MjModel, reference: ReferenceGait | None = None,
                 gains: BalanceGains = BalanceGains(), actuation: str = "muscle", control_dt: float = 0.0025,
                 healthy_strength: dict[str, float] | None = None, foot_sink_m: float = 0.005,
                 solver: str = "module"):
        if actuation not in ("muscle", "torque", "torque_capped"):
            raise ValueError(f"actuation must be 'muscle', 'torque' or 'torque_capped', got {actuation!r}")
        if solver not in ("module", "c"):
            raise ValueError(f"solver must be 'module' (this module's torques_to_activations) or 'c' "
                             f"(hil_sim.muscle_solver's compiled one), got {solver!r}")
        self._tta = None
        if solver == "c":
            from hil_sim import muscle_solver

            self._tta = muscle_solver.torques_to_activations
        self.reference = ref = reference if reference is not None else ReferenceGait()
        self.gains = g = gains
        self.actuation = actuation
        self.control_dt = float(control_dt)
        self.residual_scale = float(g.residual_scale)
        self.coords = c = CoordinateMap(model)
        names = c.names
        self._pel = np.array([c.index(n) for n in PELVIS_DOFS])
        self._legs = np.array([c.index(n) for n in LEG_DOFS])
        self._tilt = c.index("pelvis_tilt")
        self._tx = c.index("pelvis_tx")
        self._ty = c.index("pelvis_ty")
        self._hip = (LEG_DOFS.index("hip_flexion_r"), LEG_DOFS.index("hip_flexion_l"))
        self._leg_dofs = c.dadr[self._legs]
        self._pel_dofs = c.dadr[self._pel]
        # floor alignment of the (treadmill) reference, as OnnxPolicyDriver does
        feet = [model.geom(f"hc_{fs.name}").id for fs in FOOT_SPHERES]
        _off, self.ground_speed = ground_alignment(model, ref, feet[:3], feet[3:])
        profile = ground_height_profile(model, ref, feet)
        self.ground_offset = lambda t: profile(t) - foot_sink_m
        # reference tables over one period at 1 ms: q, qd of the independent coordinates, ID moments
        self._period = float(ref.period)
        n = max(2, int(round(self._period / 0.001)))
        self._n = n
        ts = np.arange(n + 1) * (self._period / n)
        q = np.array([ref.q(t)[c.ref_index] for t in ts])
        qd = np.array([ref.qd(t)[c.ref_index] for t in ts])
        q[:, self._tx] -= q[:, self._tx] - q[0, self._tx]          # forward progress handled apart
        q[:, self._ty] += np.array([self.ground_offset(t) for t in ts])
        qd[:, self._tx] += self.ground_speed
        self._mass_scale = float(model.body_subtreemass[0]) * 9.81 / float(ref.body_weight_n)
        mom = np.array([ref.at(t).moments for t in ts]) * self._mass_scale
        self._mom = mom[:, [MOMENTS.index(j) for j in LEG_DOFS]]
        # swing intervals of the reference (foot unloaded in the measured GRF): a sin bump of extra knee
        # flexion and ankle dorsiflexion there keeps the swing toe off this model's floor (on this model
        # the reference swing toe dips to the floor ~0.2 s before the heel strike)
        self._q_raw_tab = q.copy()                                   # before the clearance bump
        for side, (kn, an) in enumerate((("knee_angle_r", "ankle_angle_r"), ("knee_angle_l", "ankle_angle_l"))):
            load = np.array([ref.grf(t)[side][1] for t in ts])
            bump = _swing_bump(ts, load < 20.0, self._period, g.swing_bump_skew)
            q[:, c.index(kn)] -= g.swing_knee_extra * bump
            q[:, c.index(an)] += g.swing_ankle_extra * bump
            dbump = np.gradient(bump, ts)
            qd[:, c.index(kn)] -= g.swing_knee_extra * dbump
            qd[:, c.index(an)] += g.swing_ankle_extra * dbump
        self._q_tab, self._qd_tab = q, qd
        # heel strikes of the reference (right = 0) from its measured GRF
        gl = np.array([ref.grf(t)[1][1] for t in ts])
        on = np.flatnonzero((gl[1:] > 20.0) & (gl[:-1] <= 20.0))
        t_lhs = float(ts[on[0] + 1]) if on.size else 0.5 * self._period
        self.phase_machine = ContactPhase((0.0, t_lhs), self._period, touchdown_bw=g.touchdown_bw,
                                          min_step=g.min_step, max_stretch=g.max_stretch,
                                          strike_offset=g.strike_offset, sync=g.phase_sync)
        # COM relative to each ankle and COM velocity of the reference pose (for the balance feedback)
        self._pelvis_body = model.body("pelvis").id
        self._ankle_jnt = (model.joint("ankle_angle_r").id, model.joint("ankle_angle_l").id)
        s = mujoco.MjData(model)
        dref = np.zeros((n + 1, 2))
        vref = np.zeros(n + 1)
        for k in range(n + 1):
            s.qpos[:] = model.qpos0
            s.qvel[:] = 0.0
            c.set_state(s, q[k], qd[k])
            mujoco.mj_forward(model, s)
            mujoco.mj_subtreeVel(model, s)
            com = s.subtree_com[self._pelvis_body]
            dref[k] = [com[0] - s.xanchor[j][0] for j in self._ankle_jnt]
            vref[k] = s.subtree_linvel[self._pelvis_body][0]
        self._dref, self._vref = dref, vref
        # muscles
        self.muscle_ids = np.array([model.actuator(m).id for m in MUSCLES])
        prm = np.array(model.actuator_gainprm[self.muscle_ids, :9], dtype=float)
        for name, frac in (healthy_strength or {}).items():
            if not frac > 0:
                raise ValueError(f"healthy_strength of {name} must be > 0, got {frac}")
            prm[MUSCLES.index(name), 2] /= float(frac)
        self._prm = prm
        self._lr = model.actuator_lengthrange[self.muscle_ids].copy()
        self._acc0 = model.actuator_acc0[self.muscle_ids].copy()
        self._dyn = model.actuator_dynprm[self.muscle_ids, :2].copy()
        cp = c.couplings
        self._cqb = np.array([x[2] for x in cp], dtype=int)
        self._cda = np.array([x[1] for x in cp], dtype=int)
        self._cc = np.array([x[4] for x in cp]).reshape(-1, 5)
        self._cx0 = np.array([x[6] for x in cp])
        col = {int(dof): k for k, dof in enumerate(c.dadr)}
        self._scatter = np.zeros((len(names), len(cp)))
        self._scatter[[col[int(x[3])] for x in cp], np.arange(len(cp))] = 1.0
        self._moment = np.zeros((model.nu, model.nv))
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.last_wrench = np.zeros(3)
        self.last_balance = (0.0, 0.0)
        self._feet = (np.array([model.body("calcn_r").id, model.body("toes_r").id]),
                      np.array([model.body("calcn_l").id, model.body("toes_l").id]))
        self._bw = float(model.body_subtreemass[0]) * 9.81
        self._applied = np.zeros(model.nv)
        self._zeros = np.zeros(len(MUSCLES))
        self.resets = -1                     # reset() calls, this first one not counted
        self.reset()

    # -------------------------------------------------------------- reference
    def _lookup(self, tab: np.ndarray, t_ref: float) -> np.ndarray:
        x = (t_ref % self._period) / self._period * self._n
        i = min(int(x), self._n - 1)
        f = x - i
        return tab[i] * (1.0 - f) + tab[i + 1] * f

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, None]:
        """Reference (q, qd, None) at reference time t on this model's floor (pelvis_tx advancing at
        the ground speed from 0 at t = 0); `MujocoPlant.reset` starts the human on target(0)."""
        q = self._lookup(self._q_tab, t).copy()
        qd = self._lookup(self._qd_tab, t).copy()
        q[self._tx] += self.ground_speed * t
        return q, qd, None

    def reference_q(self, t_ref: float) -> np.ndarray:
        """The reference coordinates at reference time t_ref WITHOUT the swing-clearance bump (what
        joint errors are measured against; pelvis_tx without forward progress)."""
        return self._lookup(self._q_raw_tab, t_ref)

    def phase(self, t: float) -> float:
        """Gait phase 0..1 (0 = right heel strike) of the contact-driven reference time."""
        return float(self.t_ref / self._period)

    def reset(self, model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None) -> None:
        """Back to the right heel strike; forget the applied forces (the plant zeroes qfrc_applied)."""
        self.resets += 1                     # counted: a compiled loop restarts its solver state too
        self.phase_machine.reset(0.0, RIGHT)
        self.t_ref = 0.0
        self.stance = RIGHT
        self._applied[:] = 0.0
        self.last_torque = np.zeros(len(LEG_DOFS))
        self.last_reserve = np.zeros(len(LEG_DOFS))
        self.last_residual = np.zeros(3)
        self.last_activation = np.full(len(MUSCLES), self.gains.min_activation)
        self.last_unmet = np.zeros(len(LEG_DOFS))
        self._lagged = np.zeros(len(LEG_DOFS))

    # -------------------------------------------------------------- control
    def foot_loads(self, data: mujoco.MjData) -> tuple[float, float]:
        """Vertical Hertz loads (BW) on the right and left foot, as the plant wrote them this step."""
        xf = data.xfrc_applied
        return (float(xf[self._feet[0], 2].sum()) / self._bw, float(xf[self._feet[1], 2].sum()) / self._bw)

    def joint_torques(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        """The 6 leg torques (LEG_DOFS order, N*m) of the balance controller; advances the phase."""
        g = self.gains
        c = self.coords
        load_r, load_l = self.foot_loads(data)
        self.t_ref = t_ref = self.phase_machine.update(t, load_r, load_l)
        self.stance = st = self.phase_machine.stance
        sw = 1 - st
        q_ref = self._lookup(self._q_tab, t_ref)
        qd_ref = self._lookup(self._qd_tab, t_ref)
        ff = g.feedforward * self._lookup(self._mom, t_ref)
        q = data.qpos[c.qadr]
        qd = data.qvel[c.dadr]
        e = (q_ref - q)[self._legs]
        ed = (qd_ref - qd)[self._legs]
        kp = np.array([g.kp_hip, g.kp_knee, g.kp_ankle] * 2)
        kd = np.array([g.kd_hip, g.kd_knee, g.kd_ankle] * 2)
        if g.stance_knee_scale != 1.0:
            kp[3 * st + 1] *= g.stance_knee_scale
            kd[3 * st + 1] *= g.stance_knee_scale
        e = e + g.lead_s * ed                         # PD on the error predicted lead_s ahead
        tau = ff + kp * e + kd * ed
        if g.stance_mode == "vmc":
            return self._vmc(model, data, tau, ff, kp * e + kd * ed, q_ref, qd_ref, q, qd, load_r, load_l, st)
        # swing hip: world thigh angle (tilt + hip) to the reference one + balance correction
        mujoco.mj_subtreeVel(model, data)
        com = data.subtree_com[self._pelvis_body]
        d = com[0] - data.xanchor[self._ankle_jnt[st]][0]
        v = data.subtree_linvel[self._pelvis_body][0]
        d_ref = self._lookup(self._dref[:, st], t_ref)
        v_ref = self._lookup(self._vref, t_ref)
        self.last_balance = (d - d_ref, v - v_ref)
        hs, hw = self._hip[st], self._hip[sw]
        tilt, tiltd = q[self._tilt], qd[self._tilt]
        th_ref = q_ref[self._tilt] + q_ref[self._legs[hw]] + g.c_d * (d - d_ref) + g.c_v * (v - v_ref)
        thd_ref = qd_ref[self._tilt] + qd_ref[self._legs[hw]]
        th = tilt + q[self._legs[hw]]
        thd = tiltd + qd[self._legs[hw]]
        th = th - g.lead_s * (thd_ref - thd)
        e_tilt = q_ref[self._tilt] + g.torso_lean - tilt + g.lead_s * (qd_ref[self._tilt] - tiltd)
        tau_torso = g.kp_torso * e_tilt + g.kd_torso * (qd_ref[self._tilt] - tiltd)
        if g.swing_hip_world:
            tau[hw] = g.kp_swing_hip * (th_ref - th) + g.kd_swing_hip * (thd_ref - thd)
        if g.torso_mode == "stance_hip":
            # SIMBICON: the stance hip supplies the pelvis tilt torque (pelvis and hip axes are both world -y)
            if g.double_stance_share and min(load_r, load_l) > 0.05:
                share = (load_r, load_l)[sw] / (load_r + load_l)
                tau[hw] = (1.0 - share) * tau[hw] + share * share * (-tau_torso)
            tau[hs] = -tau_torso - tau[hw]
        else:
            # additive: both hips keep their PD and share the tilt torque by foot load
            total = load_r + load_l
            share = np.array([load_r, load_l]) / total if total > 0.02 else np.array([0.5, 0.5])
            tau[self._hip[RIGHT]] -= share[RIGHT] * tau_torso
            tau[self._hip[LEFT]] -= share[LEFT] * tau_torso
        return np.clip(tau, -g.max_torque, g.max_torque)

    def _swing_hip(self, model, data, q_ref, qd_ref, q, qd, st) -> float:
        """Swing-hip torque: world thigh angle (tilt + hip) to the reference + balance correction."""
        g = self.gains
        sw = 1 - st
        mujoco.mj_subtreeVel(model, data)
        com = data.subtree_com[self._pelvis_body]
        d = com[0] - data.xanchor[self._ankle_jnt[st]][0]
        v = data.subtree_linvel[self._pelvis_body][0]
        d_ref = self._lookup(self._dref[:, st], self.t_ref)
        v_ref = self._lookup(self._vref, self.t_ref)
        self.last_balance = (d - d_ref, v - v_ref)
        hw = self._legs[self._hip[sw]]
        th_ref = q_ref[self._tilt] + q_ref[hw] + g.c_d * (d - d_ref) + g.c_v * (v - v_ref)
        thd_ref = qd_ref[self._tilt] + qd_ref[hw]
        return g.kp_swing_hip * (th_ref - q[self._tilt] - q[hw]) + g.kd_swing_hip * (thd_ref - qd[self._tilt] - qd[hw])

    def pelvis_jacobian(self, model: mujoco.MjModel, data: mujoco.MjData, side: int) -> np.ndarray:
        """(3 x 3) d(pelvis tx, ty, tilt) / d(hip, knee, ankle of `side`) with that foot held fixed."""
        mujoco.mj_jacBody(model, data, self._jacp, self._jacr, int(self._feet[side][0]))
        jf = np.vstack([self._jacp[0], self._jacp[2], self._jacr[1]]) @ self.coords.jacobian(data)   # (3, n_ind)
        legs = self._legs[3 * side:3 * side + 3]
        return -np.linalg.solve(jf[:, self._pel], jf[:, legs])

    def _vmc(self, model, data, tau, ff, pd, q_ref, qd_ref, q, qd, load_r, load_l, st) -> np.ndarray:
        """Stance legs: ID feed-forward + J^T W (pelvis wrench: forward speed, height, tilt) + a share of
        the joint PD; swing leg: joint PD + feed-forward, world-frame swing hip with balance feedback."""
        g = self.gains
        sw = 1 - st
        w = np.array([g.kv_x * (qd_ref[self._tx] - qd[self._tx]),
                      g.kp_z * (q_ref[self._ty] - q[self._ty]) + g.kd_z * (qd_ref[self._ty] - qd[self._ty]),
                      g.kp_torso * (q_ref[self._tilt] - q[self._tilt]) + g.kd_torso * (qd_ref[self._tilt] - qd[self._tilt])])
        self.last_wrench = w
        loads = np.array([load_r, load_l])
        total = loads.sum()
        share = loads / total if total > 0.05 else np.array([1.0, 0.0]) if st == RIGHT else np.array([0.0, 1.0])
        out = ff.copy()
        for side in (RIGHT, LEFT):
            sl = slice(3 * side, 3 * side + 3)
            k = share[side]
            kpd = np.full(3, (1.0 - k) + k * g.stance_joint_pd)
            if k > 0.02:
                jt = self.pelvis_jacobian(model, data, side).T @ w
                if not g.vmc_ankle:               # the ankle keeps its joint PD (CoP stays in the foot)
                    jt[2] = 0.0
                    kpd[2] = 1.0
                out[sl] += k * jt
            out[sl] += kpd * pd[sl]
        # swing hip, blended out as the swing leg takes load
        hsw = self._hip[sw]
        k = share[sw]
        out[hsw] = (1.0 - k) * (ff[hsw] + self._swing_hip(model, data, q_ref, qd_ref, q, qd, st)) + k * out[hsw]
        return np.clip(out, -g.max_torque, g.max_torque)

    def _muscle_matrix(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(6 x 18 leg torque per unit activation, 6 passive torques) of the healthy muscles, N*m."""
        c = self.coords
        mom = self._moment
        mujoco.mju_sparse2dense(mom, data.actuator_moment, data.moment_rownnz, data.moment_rowadr,
                                data.moment_colind)
        x = data.qpos[self._cqb] - self._cx0
        cc = self._cc
        d1 = cc[:, 1] + x * (2.0 * cc[:, 2] + x * (3.0 * cc[:, 3] + x * 4.0 * cc[:, 4]))
        mm = mom[self.muscle_ids]
        arm = mm[:, c.dadr] + (mm[:, self._cda] * d1) @ self._scatter.T     # (18, n_ind)
        ml = data.actuator_length[self.muscle_ids]
        gain = muscle_gain(ml, data.actuator_velocity[self.muscle_ids], self._lr, self._acc0, self._prm)
        bias = muscle_bias(ml, self._lr, self._acc0, self._prm)
        legs = arm[:, self._legs].T
        return legs * gain[None, :], legs @ bias

    def _reachable(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dyn, h = self._dyn, self.control_dt
        lo = np.clip(act - h * act * (0.5 + 1.5 * act) / dyn[:, 1], 0.0, 1.0)
        hi = np.clip(act + h * (1.0 - act) / (dyn[:, 0] * (0.5 + 1.5 * act)), 0.0, 1.0)
        amin = self.gains.min_activation
        return np.maximum(lo, 0.0), np.maximum(hi, amin)

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        """Excitations (18) for this period; writes reserves / residual (or ideal torques) into
        data.qfrc_applied. Call after mj_step1 and the plant's contact pass."""
        g = self.gains
        tau = self.joint_torques(model, data, t)
        self.last_torque = tau
        applied = np.zeros(model.nv)
        if self.residual_scale > 0.0:
            c = self.coords
            q_ref, qd_ref, _ = self.target(self.t_ref)
            q, qd = data.qpos[c.qadr][self._pel], data.qvel[c.dadr][self._pel]
            ref_q = q_ref[self._pel].copy()
            ref_q[0] = q[0]                                      # no forward-position spring
            r = (np.asarray(g.kp_residual) * (ref_q - q) + np.asarray(g.kd_residual) * (qd_ref[self._pel] - qd))
            self.last_residual = self.residual_scale * r
            applied[self._pel_dofs] = self.last_residual
        if self.actuation == "torque":
            applied[self._leg_dofs] += tau
            out = self._zeros
        elif self.actuation == "torque_capped":
            # ideal torques clipped per joint to what the muscles could give alone at full activation,
            # through a first-order lag of `torque_lag_s` (a stand-in for the activation dynamics)
            tpa, passive = self._muscle_matrix(model, data)
            hi = passive + np.clip(tpa, 0.0, None).sum(axis=1)
            lo = passive + np.clip(tpa, None, 0.0).sum(axis=1)
            if g.torque_lag_s > 0.0:
                self._lagged += min(1.0, self.control_dt / g.torque_lag_s) * (tau - self._lagged)
                tau = self._lagged
            tau = np.clip(tau, lo, hi)
            self.last_torque = tau
            applied[self._leg_dofs] += tau
            out = self._zeros
        else:
            tpa, passive = self._muscle_matrix(model, data)
            act = data.act[self.muscle_ids]
            lo, hi = self._reachable(act)
            x0 = np.concatenate([np.clip(self.last_activation, lo, hi), self.last_reserve])
            a, r = (self._tta or torques_to_activations)(tau, tpa, passive, lo, hi, g.effort_weight, g.reserve_limit,
                                          g.reserve_weight, x0=x0, iterations=g.iterations)
            self.last_activation = a
            self.last_reserve = r
            self.last_unmet = tau - (tpa @ a + passive + r)
            applied[self._leg_dofs] += r
            out = excitation_for_activation(act, a, self._dyn, self.control_dt)
        data.qfrc_applied[:] += applied - self._applied
        self._applied = applied
        return out


#: driver (b)'s speed configuration (`fast_balance_driver`): the paper's 0.005 s control period, the whole
#: control law compiled into the plant's C step loop, the "adaptive" static optimisation
FAST_CONTROL_DT = 0.005
FAST_SOLVER = "adaptive"


def fast_balance_driver(model: mujoco.MjModel, gains: BalanceGains = BalanceGains(), **kw) -> BalanceDriver:
    """Driver (b) as the HIL's fast default: a `BalanceDriver` on `model` (the plant's) controlling every
    `FAST_CONTROL_DT` s (the paper's control period), its whole control law in the C step loop
    (`hil_sim.muscle_solver.compile_balance_driver`) with the `FAST_SOLVER` static optimisation (the stacked
    problem solved on its rank-6-plus-diagonal structure with a step <= 1 / lambda_max, warm-started FISTA
    stopped on its projected-gradient step). `kw`: the other `BalanceDriver` arguments (not `control_dt`). Where the C code cannot run
    it (no C compiler, `AFO_MUSCLE_SOLVER=python`) a warning says so and the Python driver is returned
    at the same control period (its exact solver). Walk statistics beside the exact driver's: BENCHMARKS.md
    `## physics`."""
    if "control_dt" in kw:
        raise ValueError("fast_balance_driver fixes control_dt to FAST_CONTROL_DT; build a BalanceDriver "
                         "directly for another period")
    from hil_sim import muscle_solver

    drv = BalanceDriver(model, gains=gains, control_dt=FAST_CONTROL_DT, **kw)
    why = muscle_solver.loop_eligible(drv)
    if why is not None:
        import warnings

        warnings.warn(f"fast_balance_driver: the compiled driver is unavailable ({why}); the Python "
                      "BalanceDriver runs instead", stacklevel=2)
        return drv
    return muscle_solver.compile_balance_driver(drv, model, solver=FAST_SOLVER)
