"""Human drivers: what moves the musculoskeletal model, behind one interface.

    driver.act(model, data, t) -> np.ndarray(18)   muscle excitations 0..1 (MUSCLES order)

- `TrackingDriver`: CMC-like. PD on the reference kinematics gives desired accelerations; MuJoCo inverse
  dynamics (mj_inverse) turns them into generalized forces; a bounded least squares over the muscles'
  moment arms (data.actuator_moment) and force-length-velocity gains gives activations, inverted through
  the activation dynamics to excitations. Optional pelvis residual support (tx, ty, tilt) is added to
  data.qfrc_applied, scaled by `residual_scale` (anneal it to 0). The muscle model used for the
  optimisation is the *healthy* one, frozen at construction: a weakened muscle is not compensated.
  It thinks in the plant's path-point mode (kinematic path points moved, and their moment-arm terms
  added, in its own forward passes). `TrackingGains.solver="c"` (default) runs the linearisation loop,
  the reference spline, the problem assembly and the solve in C (`hil_sim.plant_kernel`,
  `hil_sim.muscle_solver`): the numpy path's results to round-off, ~6x less CPU.
- `PlaybackDriver`: kinematic playback; writes qpos/qvel from the reference, returns its excitations.
- `OnnxPolicyDriver` (driver (a)): a pi_human ONNX artifact (default the shipped
  `hil_sim/policies/pi_human.onnx`) run with onnxruntime on the 37-dim observation (`HumanObserver`).

Units: rad, rad/s, m, N, N*m; time t in s since a right heel strike of the reference.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from hil_sim.path_points import forward_with_path_points
from hil_sim.reference import COORDINATES, MUSCLES, ReferenceGait

PELVIS_DOFS = ("pelvis_tx", "pelvis_ty", "pelvis_tilt")
LEG_DOFS = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


def add_ground_motion(driver, t: float, q: np.ndarray, qd: np.ndarray,
                      qdd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shift a reference pose in model coordinates (in place): pelvis forward by the driver's
    `ground_speed` (m/s) * t, pelvis up by its `ground_offset` (m, or a function of t)."""
    names = driver.coords.names
    if "pelvis_tx" in names:
        q[names.index("pelvis_tx")] += driver.ground_speed * t
        qd[names.index("pelvis_tx")] += driver.ground_speed
    if "pelvis_ty" in names:
        off = driver.ground_offset
        q[names.index("pelvis_ty")] += off(t) if callable(off) else off
    return q, qd, qdd


class HumanDriver(Protocol):
    """What `hil_sim.physics_plant.MujocoPlant` and the training envs call."""

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray: ...

    def reset(self, model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None) -> None: ...

    def phase(self, t: float) -> float: ...


# ----------------------------------------------------------------------------- coordinates
class CoordinateMap:
    """Independent coordinates of the model (the reference's names present in it) and the coupled
    (joint-equality) ones driven by them, with the Jacobian dq_all/dq_independent."""

    def __init__(self, model: mujoco.MjModel, names: Sequence[str] | None = None):
        names = [n for n in (names or COORDINATES) if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) >= 0]
        self.names = tuple(names)
        self.ref_index = np.array([COORDINATES.index(n) for n in names])
        self.qadr = np.array([model.joint(n).qposadr[0] for n in names])
        self.dadr = np.array([model.joint(n).dofadr[0] for n in names])
        self.couplings: list[tuple[int, int, int, int, np.ndarray, float, float]] = []
        for e in range(model.neq):
            if model.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and model.eq_obj2id[e] >= 0:
                j1, j2 = model.eq_obj1id[e], model.eq_obj2id[e]
                self.couplings.append((int(model.jnt_qposadr[j1]), int(model.jnt_dofadr[j1]),
                                       int(model.jnt_qposadr[j2]), int(model.jnt_dofadr[j2]),
                                       model.eq_data[e][:5].copy(), float(model.qpos0[model.jnt_qposadr[j1]]),
                                       float(model.qpos0[model.jnt_qposadr[j2]])))
        self.nv = model.nv
        self._col = {int(d): k for k, d in enumerate(self.dadr)}

    def index(self, name: str) -> int:
        return self.names.index(name)

    def set_state(self, data: mujoco.MjData, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray | None = None) -> None:
        """Write independent q, qd (and qdd into data.qacc) plus the coupled coordinates."""
        data.qpos[self.qadr] = q
        data.qvel[self.dadr] = qd
        if qdd is not None:
            data.qacc[self.dadr] = qdd
        for qa, da, qb, db, c, y0, x0 in self.couplings:
            x = data.qpos[qb] - x0
            xd = data.qvel[db]
            d1 = c[1] + 2 * c[2] * x + 3 * c[3] * x**2 + 4 * c[4] * x**3
            data.qpos[qa] = y0 + c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3 + c[4] * x**4
            data.qvel[da] = d1 * xd
            if qdd is not None:
                d2 = 2 * c[2] + 6 * c[3] * x + 12 * c[4] * x**2
                data.qacc[da] = d1 * data.qacc[db] + d2 * xd * xd

    def coupled_accelerations(self, data: mujoco.MjData) -> None:
        """Fill data.qacc of the coupled dofs from the independent ones (chain rule)."""
        for _qa, da, qb, db, c, _y0, x0 in self.couplings:
            x = data.qpos[qb] - x0
            xd = data.qvel[db]
            d1 = c[1] + 2 * c[2] * x + 3 * c[3] * x**2 + 4 * c[4] * x**3
            d2 = 2 * c[2] + 6 * c[3] * x + 12 * c[4] * x**2
            data.qacc[da] = d1 * data.qacc[db] + d2 * xd * xd

    def jacobian(self, data: mujoco.MjData) -> np.ndarray:
        """(nv, n_independent) map of independent speeds to all dof speeds at the current pose."""
        j = np.zeros((self.nv, len(self.names)))
        j[self.dadr, np.arange(len(self.names))] = 1.0
        for _qa, da, qb, db, c, _y0, x0 in self.couplings:
            x = data.qpos[qb] - x0
            j[da, self._col[db]] = c[1] + 2 * c[2] * x + 3 * c[3] * x**2 + 4 * c[4] * x**3
        return j


def ground_alignment(model: mujoco.MjModel, reference: ReferenceGait, foot_geoms_r: Sequence[int],
                     foot_geoms_l: Sequence[int], samples: int = 120) -> tuple[float, float]:
    """(pelvis_ty offset m, ground speed m/s) that put the (treadmill) reference on this model's floor.

    Offset: median over one cycle of the lowest foot-sphere bottom (one foot is always down). Speed: the
    mean backward speed of the right heel sphere (first of `foot_geoms_r`) relative to the pelvis over
    10-35 % of the cycle (foot flat on the belt) - the subject's treadmill speed.
    """
    cm = CoordinateMap(model)
    d = mujoco.MjData(model)
    pelvis = model.body("pelvis").id
    geoms = list(foot_geoms_r) + list(foot_geoms_l)
    ts = np.linspace(0.0, reference.period, samples, endpoint=False)
    lowest, heel_rel = [], []
    for t in ts:
        d.qpos[:] = model.qpos0
        cm.set_state(d, reference.q(t)[cm.ref_index], reference.qd(t)[cm.ref_index])
        mujoco.mj_kinematics(model, d)
        lowest.append(min(d.geom_xpos[g][2] - model.geom_size[g][0] for g in geoms))
        heel_rel.append(d.geom_xpos[foot_geoms_r[0]][0] - d.xpos[pelvis][0])
    v = np.gradient(np.array(heel_rel), ts)
    sel = (ts >= 0.10 * reference.period) & (ts <= 0.35 * reference.period)
    return -float(np.median(lowest)), -float(np.mean(v[sel]))


def ground_height_profile(model: mujoco.MjModel, reference: ReferenceGait, foot_geoms: Sequence[int],
                          samples: int = 100, smooth: int = 5) -> Callable[[float], float]:
    """Phase-dependent pelvis_ty offset (m) that keeps the lowest foot sphere on the floor all cycle.

    The reference comes from a differently sized subject: a constant offset leaves the stance foot
    cm above or below the floor depending on phase. Returns a periodic function of time (s).
    """
    from hil_sim.reference import PeriodicCubicSpline

    cm = CoordinateMap(model)
    d = mujoco.MjData(model)
    ts = np.linspace(0.0, reference.period, samples, endpoint=False)
    lowest = []
    for t in ts:
        d.qpos[:] = model.qpos0
        cm.set_state(d, reference.q(t)[cm.ref_index], reference.qd(t)[cm.ref_index])
        mujoco.mj_kinematics(model, d)
        lowest.append(min(d.geom_xpos[g][2] - model.geom_size[g][0] for g in foot_geoms))
    off = -np.array(lowest)
    if smooth > 1:                                   # circular moving average: no kinks at contact switches
        k = np.ones(smooth) / smooth
        off = np.convolve(np.concatenate([off[-smooth:], off, off[:smooth]]), k, mode="same")[smooth:-smooth]
    spline = PeriodicCubicSpline(ts, off, reference.period)
    return lambda t: float(spline(t)[0])


def healthy_internal_model(plant_model: mujoco.MjModel, timestep: float | None = None,
                           sphere_prefix: str = "hc_") -> mujoco.MjModel:
    """The driver's internal model for a `hil_sim.model` plant: the same scaled human, healthy, no
    orthosis, with MuJoCo constraint contacts at the plant's foot spheres (so that the linearised
    dynamics the tracking controller uses knows that a loaded foot pushes the body up).
    Muscle length ranges are copied from the plant. The moving muscle path points follow the plant's:
    for a kinematic-path-point plant (`MujocoPlant(path_points="kinematic")`, the default) the internal
    model is the reduced one too (`hil_sim.path_points.reduced_model`; its `PathPointMap` is found by
    `hil_sim.path_points.path_point_map`), else the full model with the slide joints."""
    from hil_sim import path_points as pp_mod
    from hil_sim.model import ModelVariant, build_spec

    dt = float(timestep or plant_model.opt.timestep)
    variant = ModelVariant(weakness={}, orthosis=False, timestep=dt)

    def edit(spec) -> None:
        spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        floor = spec.geom("ground-plane")
        floor.contype, floor.conaffinity = 1, 1
        for g in spec.geoms:
            if g.name.startswith(sphere_prefix):
                g.contype, g.conaffinity = 1, 0
                g.friction = [0.8, 0.005, 0.0001]
                g.solref = [max(0.01, 2 * dt), 1.0]
        for e in spec.equalities:
            e.solref = [2 * dt, 1.0]

    if pp_mod.is_reduced(plant_model):
        im, _pp = pp_mod.reduced_model(variant, spec_edit=edit)
    else:
        spec = build_spec(variant)
        edit(spec)
        im = spec.compile()
    for n in MUSCLES:
        im.actuator_lengthrange[im.actuator(n).id] = plant_model.actuator_lengthrange[plant_model.actuator(n).id]
    return im


# ----------------------------------------------------------------------------- bounded least squares
def bounded_least_squares(a: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                          x0: np.ndarray | None = None, iterations: int = 60) -> np.ndarray:
    """min ||a x - b||^2 subject to lower <= x <= upper (pure function; `a` is (m, n)).

    Accelerated projected gradient (FISTA) on column-normalised variables, so that unknowns of very
    different scale (activations, newtons) converge together.
    """
    scale = np.linalg.norm(a, axis=0)
    scale[scale == 0.0] = 1.0
    an = a / scale
    lo, hi = lower * scale, upper * scale
    h = an.T @ an
    g0 = an.T @ b
    lip = float(np.linalg.eigvalsh(h)[-1]) or 1.0
    x = np.clip(np.zeros(a.shape[1]) if x0 is None else np.asarray(x0) * scale, lo, hi)
    y = x.copy()
    tk = 1.0
    for _ in range(iterations):
        x_new = np.clip(y - (h @ y - g0) / lip, lo, hi)
        tk_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * tk * tk))
        y = x_new + ((tk - 1.0) / tk_new) * (x_new - x)
        x, tk = x_new, tk_new
    return x / scale


# ----------------------------------------------------------------------------- tracking driver
@dataclass(frozen=True)
class TrackingGains:
    """PD gains on the reference (1/s^2, 1/s), effort regularisation, residual support scale."""

    kp: float = 900.0
    kd: float = 60.0
    kp_pelvis: float = 900.0
    kd_pelvis: float = 60.0
    effort_weight: float = 1.0           # weight of sum(a^2), (N*m)^2 per unit activation^2
    excitation_weight: float = 0.0       # pull towards the CMC excitations, (N*m)^2 per unit^2
    residual_scale: float = 1.0          # 0..1 multiplier on the residual bounds (anneal to 0)
    residual_limit: tuple[float, float, float] = (300.0, 1500.0, 300.0)   # |tx| N, |ty| N, |tilt| N*m
    residual_weight: float = 0.01        # penalty per N (N*m) of residual, in rad/s^2 units
    iterations: int = 80                 # projected-gradient iterations of the activation solve
    pelvis_weight: float = 10.0          # weight of the pelvis acceleration rows against the joints'
    min_activation: float = 0.01
    solver: str = "c"                    # activation solve + muscle laws: "c" (hil_sim.muscle_solver, equal to
    #                                      round-off; numpy where no C compiler exists) or "numpy"


class TrackingDriver:
    """CMC-like tracking of the reference by muscles (+ optional annealed pelvis residuals).

    Build it once per model; it freezes the healthy muscle parameters at construction (pass
    `healthy_gainprm` explicitly if the model given is already weakened).
    """

    def __init__(self, model: mujoco.MjModel, reference: ReferenceGait, gains: TrackingGains = TrackingGains(),
                 ground_offset: float = 0.0, ground_speed: float = 0.0,
                 healthy_gainprm: np.ndarray | None = None, control_dt: float = 0.005,
                 internal_model: mujoco.MjModel | None = None):
        self.reference = reference
        self.control_dt = control_dt
        self.gains = gains
        self.residual_scale = gains.residual_scale
        self.ground_offset = ground_offset
        self.ground_speed = ground_speed
        self.coords = CoordinateMap(model)                 # the plant's coordinates
        self.muscle_ids = np.array([model.actuator(n).id for n in MUSCLES])
        # The model the driver *thinks with*: the plant itself, or a separate healthy internal model
        # (e.g. with constraint contacts at the plant's foot spheres, see healthy_internal_model).
        if gains.solver not in ("c", "numpy"):
            raise ValueError(f"TrackingGains.solver must be 'c' or 'numpy', got {gains.solver!r}")
        self.internal = internal_model
        im = internal_model if internal_model is not None else model
        self._im = im
        self._icoords = CoordinateMap(im) if internal_model is not None else self.coords
        if self._icoords.names != self.coords.names:
            raise ValueError(f"internal model coordinates {self._icoords.names} differ from the plant's {self.coords.names}")
        # moving muscle path points of the model it thinks with (None: slide joints; else moved and their
        # moment-arm terms added in every forward pass, as the plant's step does)
        from hil_sim.path_points import is_reduced, path_point_map

        if is_reduced(model) != is_reduced(im):
            raise ValueError("internal model and plant differ in their moving path points (kinematic vs joints); "
                             "build the internal model with healthy_internal_model(plant.model)")
        self._pp = path_point_map(im)
        self._pp_c = None                    # the same pass in C on the scratch data (set below)
        self._imuscles = np.array([im.actuator(n).id for n in MUSCLES])
        # healthy muscle parameters, frozen now (rows indexed like the internal model's actuators)
        prm = im.actuator_gainprm if healthy_gainprm is None else healthy_gainprm
        self._prm = np.array(prm[self._imuscles, :9], dtype=float)
        self._lr = im.actuator_lengthrange[self._imuscles].copy()
        self._acc0 = im.actuator_acc0[self._imuscles].copy()
        self._dyn = im.actuator_dynprm[self._imuscles, :2].copy()
        self._pelvis = np.array([self.coords.index(n) for n in PELVIS_DOFS])
        self._legs = np.array([self.coords.index(n) for n in LEG_DOFS])
        self._moment = np.zeros((im.nu, im.nv))
        self._residual_applied = np.zeros(model.nv)
        self._scratch = mujoco.MjData(im)
        if self._pp is not None and gains.solver == "c":
            from hil_sim import plant_kernel

            if plant_kernel.available():
                self._pp_c = plant_kernel.PathPointPass(self._pp, im, self._scratch)
        self._fd = None                      # the finite-difference loop in C (solver "c")
        self._tc = None                      # assembly + solve in C (solver "c"; set after the buffers)
        if gains.solver == "c":
            from hil_sim import plant_kernel

            if plant_kernel.available():
                try:
                    self._fd = plant_kernel.FdAccelMatrix(im, self._scratch, self._icoords.dadr)
                except (RuntimeError, OSError, AttributeError):
                    self._fd = None
        self._last_a = np.full(len(MUSCLES), gains.min_activation)
        self.last_residual = np.zeros(3)          # pelvis residual force/torque applied (N, N, N*m)
        self.last_unmatched = np.zeros(len(self.coords.names))   # acceleration error left (rad/s^2)
        # solver "c": the same problem assembled in preallocated buffers (static rows filled once)
        n_ind, n = len(self.coords.names), len(MUSCLES)
        self._kpv = np.full(n_ind, gains.kp)
        self._kdv = np.full(n_ind, gains.kd)
        self._kpv[self._pelvis], self._kdv[self._pelvis] = gains.kp_pelvis, gains.kd_pelvis
        self._row_w = np.ones(n_ind)
        self._row_w[self._pelvis] = gains.pelvis_weight
        extra = n if gains.excitation_weight > 0 else 0
        self._a_rows = np.zeros((n_ind + n + 3 + extra, n + 3))
        self._a_rows[n_ind + np.arange(n), np.arange(n)] = np.sqrt(gains.effort_weight)
        self._a_rows[n_ind + n + np.arange(3), n + np.arange(3)] = gains.residual_weight
        if extra:
            self._a_rows[n_ind + n + 3 + np.arange(n), np.arange(n)] = np.sqrt(gains.excitation_weight)
        self._b_rows = np.zeros(n_ind + n + 3 + extra)
        self._bounds = (np.full(n + 3, gains.min_activation), np.ones(n + 3))
        self._spline = getattr(reference, "_q", None)       # ReferenceGait's coordinate spline (fast target)
        self._spline_c = None                                # its compiled evaluator (built on first use)
        self._bmat = np.empty((n_ind, n_ind))
        if self._fd is not None:
            self._tc = _TrackingC(self, self._fd.bmat)

    def _load_scratch(self, model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
        """Copy the plant state into the driver's scratch data (muscle activations zeroed)."""
        s = self._scratch
        if self.internal is None:
            s.qpos[:] = data.qpos
            s.qvel[:] = data.qvel
            s.act[:] = data.act
            s.ctrl[:] = data.ctrl
            s.qfrc_applied[:] = data.qfrc_applied - self._residual_applied
            s.xfrc_applied[:] = data.xfrc_applied
        else:
            c = self.coords
            s.qpos[:] = self._im.qpos0
            s.qvel[:] = 0.0
            self._icoords.set_state(s, data.qpos[c.qadr], data.qvel[c.dadr])
        s.act[self._imuscles] = 0.0
        return s

    def phase(self, t: float) -> float:
        """Gait phase 0..1 of the reference at time t (MujocoPlant reports it as gait_phase)."""
        return float(self.reference.phase(t))

    def reset(self, model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None) -> None:
        """Forget the warm start and the residual bookkeeping (the plant zeroes qfrc_applied on reset)."""
        self._residual_applied[:] = 0.0
        self._last_a[:] = self.gains.min_activation
        self.last_residual[:] = 0.0

    def _target_fast(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`target(t)` for a `ReferenceGait`: its spline's three derivatives from one knot lookup, by the
        expressions of `PeriodicCubicSpline.__call__` (bitwise `target`'s result; a test checks it)."""
        sp = self._spline
        ref = self.reference
        if self._spline_c is None:                      # first call: the compiled evaluator, or False
            self._spline_c = _SplineC(sp, ref._rate) if _SplineC.available() else False
        if self._spline_c:
            q, qd, qdd = self._spline_c(float(t))
        else:
            q, qd, qdd = self._spline_numpy(float(t))
        idx = self.coords.ref_index
        q, qd, qdd = q[idx], qd[idx], qdd[idx]
        return add_ground_motion(self, t, q, qd, qdd)

    def _spline_numpy(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sp = self._spline
        ref = self.reference
        tt = sp.t0 + np.mod(np.asarray(t, dtype=float) - sp.t0, sp.period)
        i = np.clip(np.searchsorted(sp.knots, tt, side="right") - 1, 0, sp._h.size - 1)
        h = sp._h[i][..., None]
        a = (sp.knots[i + 1][..., None] - tt[..., None])
        b = (tt[..., None] - sp.knots[i][..., None])
        m0, m1 = sp._m[i], sp._m[i + 1]
        y0, y1 = sp._y[i], sp._y[i + 1]
        c0 = (y0 / h - m0 * h / 6)
        c1 = (y1 / h - m1 * h / 6)
        q = ((m0 * a**3 + m1 * b**3) / (6 * h) + c0 * a + c1 * b) + ref._rate * t
        qd = ((-m0 * a**2 + m1 * b**2) / (2 * h) - c0 + c1) + ref._rate
        qdd = (m0 * a + m1 * b) / h
        return q, qd, qdd

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (q, qd, qdd) in model coordinates at time t, including ground offset/speed."""
        ref = self.reference
        q = ref.q(t)[self.coords.ref_index]
        qd = ref.qd(t)[self.coords.ref_index]
        qdd = ref.qdd(t)[self.coords.ref_index]
        return add_ground_motion(self, t, q, qd, qdd)

    def _muscle_gain_bias(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        if self.gains.solver == "c":
            from hil_sim.cmc_driver import muscle_bias, muscle_gain

            ids = self._imuscles
            ln, vel = data.actuator_length[ids], data.actuator_velocity[ids]
            return (muscle_gain(ln, vel, self._lr, self._acc0, self._prm),
                    muscle_bias(ln, self._lr, self._acc0, self._prm))
        gain = np.empty(len(self.muscle_ids))
        bias = np.empty(len(self.muscle_ids))
        for k, i in enumerate(self._imuscles):
            ln, vel = data.actuator_length[i], data.actuator_velocity[i]
            gain[k] = mujoco.mju_muscleGain(ln, vel, self._lr[k], self._acc0[k], self._prm[k])
            bias[k] = mujoco.mju_muscleBias(ln, self._lr[k], self._acc0[k], self._prm[k])
        return gain, bias

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        """Excitations (18) for this control period; also writes the pelvis residual to qfrc_applied."""
        if self.gains.solver == "c":
            return self._act_c(model, data, t)
        g = self.gains
        c = self.coords
        q_ref, qd_ref, qdd_ref = self.target(t)
        q, qd = data.qpos[c.qadr], data.qvel[c.dadr]
        kp = np.full(len(c.names), g.kp)
        kd = np.full(len(c.names), g.kd)
        kp[self._pelvis], kd[self._pelvis] = g.kp_pelvis, g.kd_pelvis
        acc_des = qdd_ref + kp * (q_ref - q) + kd * (qd_ref - qd)
        # Linearised forward dynamics with contacts: qacc = qacc0 + B f, f = generalized force on the
        # independent coordinates. qacc0: muscles passive only (act = 0), no residual of ours.
        im = self._im
        ic = self._icoords
        s = self._load_scratch(model, data)
        forward_with_path_points(im, s, self._pp, self._pp_c)
        acc0 = s.qacc[ic.dadr].copy()
        n_ind = len(c.names)
        bmat = np.empty((n_ind, n_ind))
        delta = 10.0
        for k, dof in enumerate(ic.dadr):
            s.qfrc_applied[dof] += delta
            mujoco.mj_forwardSkip(im, s, mujoco.mjtStage.mjSTAGE_VEL, 1)
            bmat[:, k] = (s.qacc[ic.dadr] - acc0) / delta
            s.qfrc_applied[dof] -= delta
        jac = ic.jacobian(s)
        mujoco.mju_sparse2dense(self._moment, s.actuator_moment, s.moment_rownnz, s.moment_rowadr,
                                s.moment_colind)
        arm = self._moment[self._imuscles] @ jac                           # (18, n_ind), healthy geometry
        gain, _bias = self._muscle_gain_bias(s)                            # healthy strength
        torque_per_act = arm.T * gain[None, :]                             # (n_ind, 18)
        n = len(self.muscle_ids)
        pel = self._pelvis
        # unknowns x = [a (18), r (3 pelvis residual)]
        cols = np.hstack([bmat @ torque_per_act, bmat[:, pel]])
        row_w = np.ones(n_ind)
        row_w[pel] = g.pelvis_weight                      # pelvis accelerations first (m/s^2, rad/s^2)
        rows = [cols * row_w[:, None], np.hstack([np.sqrt(g.effort_weight) * np.eye(n), np.zeros((n, 3))]),
                np.hstack([np.zeros((3, n)), g.residual_weight * np.eye(3)])]
        rhs = [(acc_des - acc0) * row_w, np.zeros(n), np.zeros(3)]
        if g.excitation_weight > 0:
            rows.append(np.hstack([np.sqrt(g.excitation_weight) * np.eye(n), np.zeros((n, 3))]))
            rhs.append(np.sqrt(g.excitation_weight) * self.reference.excitations(t))
        r_max = self.residual_scale * np.asarray(g.residual_limit)
        lower = np.concatenate([np.full(n, g.min_activation), -r_max])
        upper = np.concatenate([np.ones(n), r_max])
        x0 = np.concatenate([self._last_a, np.clip(self.last_residual, -r_max, r_max)])
        if g.solver == "c":
            from hil_sim.muscle_solver import bounded_least_squares as solve
        else:
            solve = bounded_least_squares
        sol = solve(np.vstack(rows), np.concatenate(rhs), lower, upper, x0=x0, iterations=g.iterations)
        self.last_unmatched = (acc_des - acc0 - cols @ sol)
        return self._finish(model, data, sol)


    def _act_c(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        """`act` with the same arithmetic in fewer operations (preallocated rows, one reference lookup,
        compiled muscle laws, path-point pass and solver); equal to the numpy path to round-off."""
        g = self.gains
        c = self.coords
        spline_ok = self._spline is not None and isinstance(self.reference, ReferenceGait)
        q_ref, qd_ref, qdd_ref = self._target_fast(t) if spline_ok else self.target(t)
        acc_des = qdd_ref + self._kpv * (q_ref - data.qpos[c.qadr]) + self._kdv * (qd_ref - data.qvel[c.dadr])
        im = self._im
        ic = self._icoords
        s = self._load_scratch(model, data)
        forward_with_path_points(im, s, self._pp, self._pp_c)
        dadr = ic.dadr
        acc0 = s.qacc[dadr]
        if self._tc is not None:             # set exactly when _fd is
            # the whole problem in one compiled call (arms, gains, rows, FISTA)
            self._fd.run(acc0)
            x0 = self._variable_rows(t)
            sol, self.last_unmatched = self._tc.solve(s, acc_des, acc0, x0, g.iterations)
            return self._finish(model, data, sol)
        bmat = self._bmat
        delta = 10.0
        vel = mujoco.mjtStage.mjSTAGE_VEL
        for k, dof in enumerate(dadr.tolist()):
            s.qfrc_applied[dof] += delta
            mujoco.mj_forwardSkip(im, s, vel, 1)
            bmat[:, k] = (s.qacc[dadr] - acc0) / delta
            s.qfrc_applied[dof] -= delta
        jac = ic.jacobian(s)
        mujoco.mju_sparse2dense(self._moment, s.actuator_moment, s.moment_rownnz, s.moment_rowadr,
                                s.moment_colind)
        arm = self._moment[self._imuscles] @ jac
        ids = self._imuscles
        from hil_sim.cmc_driver import muscle_gain

        gain = muscle_gain(s.actuator_length[ids], s.actuator_velocity[ids], self._lr, self._acc0, self._prm)
        n = len(self.muscle_ids)
        n_ind = len(c.names)
        pel = self._pelvis
        rw = self._row_w[:, None]
        a_rows, b_rows = self._a_rows, self._b_rows
        cols_a = bmat @ (arm.T * gain[None, :])
        cols_r = bmat[:, pel]
        a_rows[:n_ind, :n] = cols_a * rw
        a_rows[:n_ind, n:] = cols_r * rw
        b_rows[:n_ind] = (acc_des - acc0) * self._row_w
        x0 = self._variable_rows(t)
        lower, upper = self._bounds
        from hil_sim.muscle_solver import bounded_least_squares as solve

        sol = solve(a_rows, b_rows, lower, upper, x0=x0, iterations=g.iterations)
        self.last_unmatched = (acc_des - acc0 - (cols_a @ sol[:n] + cols_r @ sol[n:]))
        return self._finish(model, data, sol)

    def _variable_rows(self, t: float) -> np.ndarray:
        """The per-call parts of `_act_c`'s preallocated problem: the residual bounds (scaled by
        `residual_scale`) in `_bounds`, the excitation rows of `_b_rows`; returns the warm start x0."""
        g = self.gains
        n = len(self.muscle_ids)
        if g.excitation_weight > 0:
            self._b_rows[len(self.coords.names) + n + 3:] = np.sqrt(g.excitation_weight) * self.reference.excitations(t)
        r_max = self.residual_scale * np.asarray(g.residual_limit)
        lower, upper = self._bounds
        lower[n:] = -r_max
        upper[n:] = r_max
        return np.concatenate([self._last_a, np.clip(self.last_residual, -r_max, r_max)])

    def _finish(self, model: mujoco.MjModel, data: mujoco.MjData, sol: np.ndarray) -> np.ndarray:
        """Apply a solution [a (18), r (3)]: pelvis residual (N, N*m) into qfrc_applied, muscle excitations out."""
        c = self.coords
        n = len(self.muscle_ids)
        pel = self._pelvis
        a_des, r = sol[:n], sol[n:]
        self._last_a = a_des
        res = np.zeros(model.nv)
        res[c.dadr[pel]] = r
        data.qfrc_applied[:] += res - self._residual_applied
        self._residual_applied = res
        self.last_residual = r.copy()
        return excitation_for_activation(data.act[self.muscle_ids], a_des, self._dyn, self.control_dt)


class _TrackingC:
    """TrackingDriver's activation problem assembled and solved in one compiled call (`tracking_solve` in
    `hil_sim.plant_kernel`'s library): arms from the scratch data's sparse moments and the internal
    couplings, healthy gains, the weighted rows and the FISTA solve (see `TrackingDriver._act_c`)."""

    def __init__(self, drv, bmat: np.ndarray) -> None:
        import ctypes

        from hil_sim import plant_kernel

        self._fn = plant_kernel.library().tracking_solve
        v = ctypes.c_void_p
        i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
        f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
        ic, s, im = drv._icoords, drv._scratch, drv._im
        cp = ic.couplings
        self.nm, self.n_ind = len(drv._imuscles), len(ic.names)
        self.n = self.nm + len(drv._pelvis)
        self.m_rows = drv._a_rows.shape[0]
        k = dict(mus=i32(drv._imuscles), dadr=i32(ic.dadr), cda=i32([c[1] for c in cp]),
                 ccol=i32([ic._col[int(c[3])] for c in cp]), cqb=i32([c[2] for c in cp]),
                 cx0=f64([c[6] for c in cp]), coef=f64(np.array([c[4] for c in cp]).reshape(-1, 5)),
                 pel=i32(drv._pelvis), lr=f64(drv._lr), acc0m=f64(drv._acc0), prm=f64(drv._prm))
        n, nm, n_ind = self.n, self.nm, self.n_ind
        b = dict(len=np.zeros(nm), vel=np.zeros(nm), acc_des=np.zeros(n_ind), acc0=np.zeros(n_ind),
                 x0=np.zeros(n), x=np.zeros(n), unmatched=np.zeros(n_ind),
                 work=np.zeros(self.m_rows * n + n * n + 7 * n), scratch=np.zeros(n * n), rowbuf=np.zeros(im.nv),
                 gain=np.zeros(nm), d1=np.zeros(max(1, len(cp))), tpa=np.zeros(n_ind * nm), cols=np.zeros(n_ind * n))
        self._k, self._b = k, b
        self._keep = (drv, bmat, s, im)
        P = {name: v(a.ctypes.data) for name, a in {**k, **b}.items()}
        lo, hi = drv._bounds
        self._args = (
            nm, P["mus"], v(s.actuator_moment.ctypes.data), v(s.moment_rowadr.ctypes.data),
            v(s.moment_rownnz.ctypes.data), v(s.moment_colind.ctypes.data), int(im.nv), v(s.qpos.ctypes.data),
            P["len"], P["vel"], P["lr"], P["acc0m"], P["prm"], int(k["prm"].shape[1]),
            n_ind, P["dadr"], len(cp), P["cda"], P["ccol"], P["cqb"], P["cx0"], P["coef"], len(k["pel"]), P["pel"],
            v(bmat.ctypes.data), P["acc_des"], P["acc0"], v(drv._row_w.ctypes.data),
            self.m_rows, v(drv._a_rows.ctypes.data), v(drv._b_rows.ctypes.data), v(lo.ctypes.data),
            v(hi.ctypes.data), P["x0"])
        self._tail = (P["x"], P["unmatched"], P["work"], P["scratch"], P["rowbuf"], P["gain"], P["d1"], P["tpa"],
                      P["cols"])
        self._ids = drv._imuscles
        for a in (bmat, drv._row_w, drv._a_rows, drv._b_rows, lo, hi):
            if not (a.flags.c_contiguous and a.dtype == np.float64):
                raise RuntimeError("TrackingDriver buffers are not contiguous float64")

    def solve(self, s, acc_des, acc0, x0, iterations: int) -> tuple[np.ndarray, np.ndarray]:
        b = self._b
        np.take(s.actuator_length, self._ids, out=b["len"])
        np.take(s.actuator_velocity, self._ids, out=b["vel"])
        b["acc_des"][:] = acc_des
        b["acc0"][:] = acc0
        b["x0"][:] = x0
        self._fn(*self._args, int(iterations), *self._tail)
        return b["x"].copy(), b["unmatched"].copy()


class _SplineC:
    """A `PeriodicCubicSpline` (+ ReferenceGait's pelvis rate) evaluated for q, qd, qdd at once in C
    (`spline_eval3` in `hil_sim.plant_kernel`'s library; bitwise the numpy expressions)."""

    @staticmethod
    def available() -> bool:
        from hil_sim import plant_kernel

        return plant_kernel.available()

    def __init__(self, spline, rate) -> None:
        import ctypes

        from hil_sim import plant_kernel

        self._fn = plant_kernel.library().spline_eval3
        f = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
        self._arrs = (f(spline.knots), f(spline._h), f(spline._y), f(spline._m), f(np.broadcast_to(rate, (spline.channels,))))
        k = spline.channels
        self._out = (np.zeros(k), np.zeros(k), np.zeros(k))
        v = ctypes.c_void_p
        self._head = (float(spline.t0), float(spline.period), int(spline._h.size))
        self._mid = [v(a.ctypes.data) for a in self._arrs[:4]]
        self._tail = [k, v(self._arrs[4].ctypes.data)] + [v(o.ctypes.data) for o in self._out]

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._fn(t, *self._head, *self._mid, *self._tail)
        return self._out[0].copy(), self._out[1].copy(), self._out[2].copy()


_C_EXCITATION: list = []     # [compiled excitation_for_activation or None], resolved on first use
_EXC_BUFFERS: dict = {}


def excitation_for_activation(act: np.ndarray, target: np.ndarray, dynprm: np.ndarray, dt: float) -> np.ndarray:
    """Excitation u that brings MuJoCo muscle activation `act` to `target` in one step dt (clipped 0..1).

    MuJoCo: act_dot = (u - act) / tau, tau = tau_act (0.5 + 1.5 act) if u > act else tau_deact / (0.5 + 1.5 act).
    Compiled where the plant kernel builds (bitwise `excitation_for_activation_numpy`), else numpy.
    """
    if not _C_EXCITATION:
        import os

        from hil_sim import plant_kernel

        lib = None if os.environ.get("AFO_MUSCLE_SOLVER", "c").lower() == "python" else plant_kernel.library()
        _C_EXCITATION.append(None if lib is None else lib.excitation_c)
    fn = _C_EXCITATION[0]
    if fn is not None:
        a, tg, dyn = np.asarray(act), np.asarray(target), np.asarray(dynprm)
        n = a.shape[0] if a.ndim == 1 else -1
        if n >= 0 and tg.shape == (n,) and dyn.shape == (n, 2):
            buf = _EXC_BUFFERS.get(n)
            if buf is None:      # float64 buffers with their addresses taken once (arr.ctypes is slow)
                arrs = (np.zeros(n), np.zeros(n), np.zeros((n, 2)), np.zeros(n))
                buf = _EXC_BUFFERS[n] = (arrs, [arr.ctypes.data for arr in arrs])
            (ba, bt, bd, bu), ptr = buf
            ba[:] = a
            bt[:] = tg
            bd[:] = dyn
            fn(n, ptr[0], ptr[1], ptr[2], float(dt), ptr[3])
            return bu.copy()
    return excitation_for_activation_numpy(act, target, dynprm, dt)


def excitation_for_activation_numpy(act: np.ndarray, target: np.ndarray, dynprm: np.ndarray, dt: float) -> np.ndarray:
    """`excitation_for_activation` in numpy (the reference the compiled version reproduces bit for bit)."""
    up = target > act
    tau = np.where(up, dynprm[:, 0] * (0.5 + 1.5 * act), dynprm[:, 1] / (0.5 + 1.5 * act))
    u = act + (target - act) * np.maximum(tau / dt, 1.0)
    return np.clip(u, 0.0, 1.0)


# ----------------------------------------------------------------------------- playback driver
class PlaybackDriver:
    """Kinematic playback: each call writes the reference pose and speeds into data (no dynamics)."""

    def __init__(self, model: mujoco.MjModel, reference: ReferenceGait, ground_offset: float = 0.0,
                 ground_speed: float = 0.0):
        self.reference = reference
        self.coords = CoordinateMap(model)
        self.ground_offset = ground_offset
        self.ground_speed = ground_speed

    def reset(self, model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None) -> None:
        pass

    def phase(self, t: float) -> float:
        return float(self.reference.phase(t))

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return TrackingDriver.target(self, t)  # same offsets/speed handling

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        q, qd, _ = self.target(t)
        self.coords.set_state(data, q, qd)
        mujoco.mj_forward(model, data)
        return self.reference.excitations(t)


# ----------------------------------------------------------------------------- ONNX policy driver
#: the shipped pi_human artifact (Stage 1, afo-export --stage human); see training/reports/stage1/
PI_HUMAN_ONNX = __import__("pathlib").Path(__file__).resolve().parent / "policies" / "pi_human.onnx"

HUMAN_ANGLE_JOINTS = ("pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_r",
                      "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


class HumanObserver:
    """The 37-dim pi_human observation (policy contract order, policy_export.contract) from MuJoCo state:
    18 muscle activations, 7 angles, 7 angular velocities, pelvis forward velocity, GRFs in body weights
    (right vertical, right horizontal, left vertical, left horizontal).

    `grf`: callable () -> (2, 2) [[right horizontal, right vertical], [left ...]] N on the feet; for a
    `MujocoPlant` pass `plant.grf` (its Hunt-Crossley forces, computed before the driver is called).
    Default: MuJoCo contact forces between the floor and the geoms of the foot bodies (calcn, toes).
    """

    def __init__(self, model: mujoco.MjModel, grf: Callable[[], np.ndarray] | None = None):
        self.muscles = np.array([model.actuator(n).id for n in MUSCLES])
        self.qadr = np.array([model.joint(n).qposadr[0] for n in HUMAN_ANGLE_JOINTS])
        self.dadr = np.array([model.joint(n).dofadr[0] for n in HUMAN_ANGLE_JOINTS])
        self.tx = int(model.joint("pelvis_tx").dofadr[0])
        self.body_weight = float(model.body_subtreemass[0]) * float(-model.opt.gravity[2])
        self.grf = grf
        self._feet = {side: {model.body(f"{b}_{side}").id for b in ("calcn", "toes")} for side in "rl"}
        self._floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ground-plane")
        self._f6 = np.zeros(6)

    def contact_grf(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        out = np.zeros((2, 2))
        for i in range(data.ncon):
            c = data.contact[i]
            if self._floor not in (c.geom1, c.geom2):
                continue
            g = c.geom2 if c.geom1 == self._floor else c.geom1
            body = model.geom_bodyid[g]
            row = 0 if body in self._feet["r"] else 1 if body in self._feet["l"] else None
            if row is None:
                continue
            mujoco.mj_contactForce(model, data, i, self._f6)
            world = c.frame.reshape(3, 3).T @ self._f6[:3]
            if c.geom1 != self._floor:
                world = -world
            out[row] += (world[0], world[2])
        return out

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        g = np.asarray(self.grf(), dtype=float) if self.grf is not None else self.contact_grf(model, data)
        bw = self.body_weight
        return np.concatenate([
            data.act[self.muscles], data.qpos[self.qadr], data.qvel[self.dadr], [data.qvel[self.tx]],
            [g[0, 1] / bw, g[0, 0] / bw, g[1, 1] / bw, g[1, 0] / bw]]).astype(np.float32)


class OnnxPolicyDriver:
    """Driver (a): a pi_human ONNX artifact run with onnxruntime (CPU, one thread) on the 37-dim human
    observation; output clipped to 0..1 (MUSCLES order).

    `observe(model, data, t) -> np.ndarray(37)`: default a `HumanObserver` built on the first call
    (MuJoCo contact GRFs); `attach(plant)` makes it read a `MujocoPlant`'s Hunt-Crossley GRFs.
    `reference` (a ReferenceGait) + `model`: the driver also offers `target(t)` / `coords`, so
    `MujocoPlant.reset` starts the human on the reference state at t = 0 on that model's floor, as the
    policy was trained (reference state initialisation). `control_dt`: the policy period (5 ms).
    """

    def __init__(self, path: str | None = None, observe: Callable[[mujoco.MjModel, mujoco.MjData, float], np.ndarray] | None = None,
                 reference: ReferenceGait | None = None, model: mujoco.MjModel | None = None,
                 control_dt: float = 0.005, foot_sink_m: float = 0.005):
        import onnxruntime as ort

        path = str(path or PI_HUMAN_ONNX)
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises several types for unreadable files
            raise ValueError(f"cannot load pi_human ONNX artifact {path}: {exc}; export one with afo-export") from exc
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.output_name = self.session.get_outputs()[0].name
        width = inp.shape[-1]
        if isinstance(width, int) and width != 37:
            raise ValueError(f"{path}: input width {width}, a pi_human takes the 37-dim human observation")
        self.path = path
        self.observe = observe
        self.control_dt = control_dt
        self.reference = reference
        if reference is not None:
            if model is None:
                raise ValueError("OnnxPolicyDriver: a reference needs the plant's model (for the floor alignment)")
            self.coords = CoordinateMap(model)
            feet = [g for g in range(model.ngeom) if (model.geom(g).name or "").startswith(("hc_", "foot_"))]
            feet_r = [g for g in feet if model.geom(g).name.endswith("_r") or "_r_" in model.geom(g).name]
            feet_l = [g for g in feet if g not in feet_r]
            _off, self.ground_speed = ground_alignment(model, reference, feet_r, feet_l)
            profile = ground_height_profile(model, reference, feet)
            self.ground_offset = lambda t: profile(t) - foot_sink_m

    def attach(self, plant) -> OnnxPolicyDriver:
        """Read the GRFs of `plant` (a MujocoPlant: `plant.grf()`) and, with a reference, take its
        coordinates from the plant's model (a driver built on the slide-joint model then starts the
        kinematic-path-point plant on the reference too: the joint addresses differ, the floor
        alignment does not); returns self."""
        self.observe = HumanObserver(plant.model, grf=plant.grf)
        if self.reference is not None:
            self.coords = CoordinateMap(plant.model)
        return self

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.reference is None:
            raise AttributeError("target: this OnnxPolicyDriver was built without a reference")
        return TrackingDriver.target(self, t)

    def phase(self, t: float) -> float:
        """Reference gait phase at t (without a reference: MujocoPlant's default 1.12 s cycle)."""
        return float(self.reference.phase(t)) if self.reference is not None else (t % 1.12) / 1.12

    def reset(self, model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None) -> None:
        pass

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        if self.observe is None:
            self.observe = HumanObserver(model)
        obs = np.asarray(self.observe(model, data, t), dtype=np.float32).reshape(1, -1)
        out = self.session.run([self.output_name], {self.input_name: obs})[0]
        return np.clip(np.asarray(out, dtype=float).reshape(-1)[: len(MUSCLES)], 0.0, 1.0)
