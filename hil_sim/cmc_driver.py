"""Driver (b) candidate for the HIL plant: computed muscle control on the plant's own inverse dynamics.

STATUS: EXPERIMENTAL. The inverse dynamics is exact (with ideal joint torques in place of the muscles
the plant follows the reference within a few degrees, see tests/test_drivers_inverse_dynamics.py), but
with the 18 muscles (activation dynamics, healthy strength) it does not yet walk `MujocoPlant`: leg
errors grow to tens of degrees within 1-2 s while the pelvis residual holds the body up. Not used by
the demo, the benchmarks or training; kept as the starting point for driver (b) on the HIL plant.

    driver = InverseDynamicsDriver(plant.model, ReferenceGait(), ground_offset=..., ground_speed=...)
    plant = MujocoPlant(variant, driver=driver)

Each control period (`control_dt`, default 5 ms), between `mj_step1` and `mj_step2` of the plant:

1. desired accelerations of the 9 independent coordinates: reference acceleration + PD on the
   reference pose and speed (`kp`, `kd`);
2. inverse dynamics on the plant's own state (MuJoCo's mass matrix `qM`, bias forces `qfrc_bias`,
   passive forces `qfrc_passive`, all computed by `mj_step1`): tau = M qacc_des + c - passive - external,
   where external = the forces the plant already applies this step (Hunt-Crossley feet and EFM cuff
   in `xfrc_applied`, the orthosis cable and the contact dampers through their moment arms, other
   `qfrc_applied`), projected onto the independent coordinates through the coupling Jacobian
   (knee translations and muscle path points follow their polynomial couplings); the orthosis hinge
   is given the ankle's acceleration;
3. static optimisation over the 18 muscles with the actuator moment arms (`actuator_moment`) and the
   *healthy* force-length-velocity gains (frozen at construction: a weakened muscle is not
   compensated - that is the orthosis's job), activations bounded by what MuJoCo's activation dynamics
   can reach within the control period: min ||A a + r - tau_legs||^2 + w ||a||^2 + w_r ||r||^2, with
   optional bounded reserve torques r (OpenSim CMC's reserve actuators; `reserve_limit`, default 0);
4. the pelvis (unactuated: no muscle has a moment about it) gets a residual force/torque equal to its
   inverse-dynamics demand, bounded by `residual_limit * residual_scale` (anneal `residual_scale` to 0
   to take the support away), written to `data.qfrc_applied`;
5. activations -> excitations by inverting MuJoCo's activation dynamics over one control period.

Units: rad, rad/s, m, N, N*m; t in s since a right heel strike of the reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hil_sim.drivers import (
    LEG_DOFS,
    PELVIS_DOFS,
    CoordinateMap,
    bounded_least_squares,
    excitation_for_activation,
)
from hil_sim.reference import MUSCLES, ReferenceGait

_MINVAL = 1e-15   # mjMINVAL


@dataclass(frozen=True)
class CmcGains:
    """PD gains (1/s^2, 1/s), effort weight ((N*m)^2 per activation^2), residual bounds and scale."""

    kp: float = 400.0
    kd: float = 40.0
    kp_pelvis: float = 400.0
    kd_pelvis: float = 40.0
    effort_weight: float = 1.0
    residual_scale: float = 1.0
    residual_limit: tuple[float, float, float] = (400.0, 1500.0, 300.0)   # |tx| N, |ty| N, |tilt| N*m
    min_activation: float = 0.01
    iterations: int = 80                # accelerated projected-gradient iterations of the muscle solve
    reserve_limit: float = 0.0          # |reserve torque| per leg coordinate, N*m (OpenSim CMC's reserves)
    reserve_weight: float = 100.0       # penalty per (N*m)^2 of reserve, against activation^2


def muscle_gain_numpy(length: np.ndarray, velocity: np.ndarray, lengthrange: np.ndarray, acc0: np.ndarray,
                prm: np.ndarray) -> np.ndarray:
    """Vectorised `mujoco.mju_muscleGain` (force per unit activation, N, negative = pulling)."""
    range0, range1, force, scale = prm[:, 0], prm[:, 1], prm[:, 2].copy(), prm[:, 3]
    lmin, lmax, vmax, fvmax = prm[:, 4], prm[:, 5], prm[:, 6], prm[:, 8]
    neg = force < 0
    force[neg] = scale[neg] / np.maximum(_MINVAL, acc0[neg])
    l0 = (lengthrange[:, 1] - lengthrange[:, 0]) / np.maximum(_MINVAL, range1 - range0)
    ln = range0 + (length - lengthrange[:, 0]) / np.maximum(_MINVAL, l0)
    v = velocity / np.maximum(_MINVAL, l0 * vmax)
    a = 0.5 * (lmin + 1.0)
    b = 0.5 * (1.0 + lmax)
    x1 = (ln - lmin) / np.maximum(_MINVAL, a - lmin)
    x2 = (1.0 - ln) / np.maximum(_MINVAL, 1.0 - a)
    x3 = (ln - 1.0) / np.maximum(_MINVAL, b - 1.0)
    x4 = (lmax - ln) / np.maximum(_MINVAL, lmax - b)
    fl = np.where(ln <= a, 0.5 * x1 * x1, np.where(ln <= 1.0, 1.0 - 0.5 * x2 * x2,
                  np.where(ln <= b, 1.0 - 0.5 * x3 * x3, 0.5 * x4 * x4)))
    fl = np.where((ln < lmin) | (ln > lmax), 0.0, fl)
    y = fvmax - 1.0
    fv = np.where(v <= -1.0, 0.0, np.where(v <= 0.0, (v + 1.0) ** 2,
                  np.where(v <= y, fvmax - (y - v) ** 2 / np.maximum(_MINVAL, y), fvmax)))
    return -force * fl * fv


def muscle_bias_numpy(length: np.ndarray, lengthrange: np.ndarray, acc0: np.ndarray, prm: np.ndarray) -> np.ndarray:
    """Vectorised `mujoco.mju_muscleBias` (passive force, N, negative = pulling)."""
    range0, range1, force, scale = prm[:, 0], prm[:, 1], prm[:, 2].copy(), prm[:, 3]
    lmax, fpmax = prm[:, 5], prm[:, 7]
    neg = force < 0
    force[neg] = scale[neg] / np.maximum(_MINVAL, acc0[neg])
    l0 = (lengthrange[:, 1] - lengthrange[:, 0]) / np.maximum(_MINVAL, range1 - range0)
    ln = range0 + (length - lengthrange[:, 0]) / np.maximum(_MINVAL, l0)
    b = 0.5 * (1.0 + lmax)
    x = (ln - 1.0) / np.maximum(_MINVAL, b - 1.0)
    xb = (ln - b) / np.maximum(_MINVAL, b - 1.0)
    return np.where(ln <= 1.0, 0.0, np.where(ln <= b, -force * fpmax * 0.5 * x * x, -force * fpmax * (0.5 + xb)))


_C_LAWS: list = []        # [fn or None], resolved on first use


def _muscle_c():
    """The compiled muscle laws (`muscle_gain_bias` in `hil_sim.plant_kernel`'s library), or None
    (no C compiler, or AFO_MUSCLE_SOLVER=python at first use)."""
    if not _C_LAWS:
        import os

        from hil_sim import plant_kernel

        lib = None if os.environ.get("AFO_MUSCLE_SOLVER", "c").lower() == "python" else plant_kernel.library()
        _C_LAWS.append(None if lib is None else lib.muscle_gain_bias)
    return _C_LAWS[0]


_LAW_BUFFERS: dict = {}


def _muscle_laws(length, velocity, lengthrange, acc0, prm, want_gain: bool) -> np.ndarray | None:
    fn = _muscle_c()
    if fn is None:
        return None
    ln = np.asarray(length)
    n = ln.shape[0] if ln.ndim == 1 else -1
    pr = np.asarray(prm)
    if n < 0 or pr.ndim != 2 or pr.shape[0] != n or pr.shape[1] < 9 or np.shape(lengthrange) != (n, 2) \
            or np.shape(acc0) != (n,) or (want_gain and np.shape(velocity) != (n,)):
        return None                      # unusual shapes (broadcasting): the numpy version handles them
    key = (n, pr.shape[1])
    buf = _LAW_BUFFERS.get(key)
    if buf is None:                      # float64 buffers with their addresses taken once (arr.ctypes is slow)
        arrs = (np.zeros(n), np.zeros(n), np.zeros((n, 2)), np.zeros(n), np.zeros(key), np.zeros(n))
        buf = _LAW_BUFFERS[key] = (arrs, [a.ctypes.data for a in arrs])
    (bl, bv, blr, ba, bp, bo), ptr = buf
    bl[:] = ln
    if want_gain:
        bv[:] = velocity
    blr[:] = lengthrange
    ba[:] = acc0
    bp[:] = pr
    fn(n, ptr[0], ptr[1], ptr[2], ptr[3], ptr[4], key[1], ptr[5] if want_gain else None,
       None if want_gain else ptr[5])
    return bo.copy()


def muscle_gain(length: np.ndarray, velocity: np.ndarray, lengthrange: np.ndarray, acc0: np.ndarray,
                prm: np.ndarray) -> np.ndarray:
    """Vectorised `mujoco.mju_muscleGain` (force per unit activation, N, negative = pulling), in C where
    the plant kernel builds (bitwise `muscle_gain_numpy`'s result, ~10x faster), else numpy."""
    out = _muscle_laws(length, velocity, lengthrange, acc0, prm, True)
    return muscle_gain_numpy(length, velocity, lengthrange, acc0, prm) if out is None else out


def muscle_bias(length: np.ndarray, lengthrange: np.ndarray, acc0: np.ndarray, prm: np.ndarray) -> np.ndarray:
    """Vectorised `mujoco.mju_muscleBias` (passive force, N, negative = pulling), in C where the plant
    kernel builds (bitwise `muscle_bias_numpy`'s result), else numpy."""
    out = _muscle_laws(length, None, lengthrange, acc0, prm, False)
    return muscle_bias_numpy(length, lengthrange, acc0, prm) if out is None else out


class InverseDynamicsDriver:
    """CMC-like driver (b) for `hil_sim.physics_plant.MujocoPlant` (see the module docstring).

    `model`: the plant's model (healthy or weakened); `healthy_gainprm` (nu, >= 9) when the model given
    is weakened and the driver should think with other parameters (default: the model's own muscle
    parameters with each weakened muscle restored from `healthy_strength` (muscle -> fraction kept)).
    `ground_offset`: constant or periodic callable (s -> m) added to pelvis_ty; `ground_speed` m/s.
    `followers`: unactuated joint -> independent coordinate whose desired acceleration it is given in
    the inverse dynamics (default: the orthosis hinge follows the right ankle when present).
    """

    def __init__(self, model: mujoco.MjModel, reference: ReferenceGait | None = None, gains: CmcGains = CmcGains(),
                 ground_offset=0.0, ground_speed: float = 0.0, control_dt: float = 0.005,
                 healthy_gainprm: np.ndarray | None = None, healthy_strength: dict[str, float] | None = None,
                 table_dt: float = 0.001, followers: dict[str, str] | None = None):
        self.reference = reference if reference is not None else ReferenceGait()
        self.gains = gains
        self.residual_scale = gains.residual_scale
        self.control_dt = float(control_dt)
        self.ground_offset, self.ground_speed = ground_offset, float(ground_speed)
        self.coords = c = CoordinateMap(model)
        self.muscle_ids = np.array([model.actuator(n).id for n in MUSCLES])
        self._other_act = np.array([i for i in range(model.nu) if i not in set(self.muscle_ids.tolist())], dtype=int)
        prm = np.array(model.actuator_gainprm[self.muscle_ids, :9] if healthy_gainprm is None
                       else np.asarray(healthy_gainprm)[self.muscle_ids, :9], dtype=float)
        if healthy_strength:
            for name, frac in healthy_strength.items():
                if not frac > 0:
                    raise ValueError(f"healthy_strength of {name} must be > 0, got {frac}")
                prm[MUSCLES.index(name), 2] /= float(frac)
        self._prm = prm
        oth = self._other_act
        self._damper_mask = ((model.actuator_biastype[oth] == mujoco.mjtBias.mjBIAS_AFFINE)
                             & (model.actuator_dyntype[oth] == mujoco.mjtDyn.mjDYN_NONE)
                             & (model.actuator_gaintype[oth] == mujoco.mjtGain.mjGAIN_FIXED))
        self._lr = model.actuator_lengthrange[self.muscle_ids].copy()
        self._acc0 = model.actuator_acc0[self.muscle_ids].copy()
        self._dyn = model.actuator_dynprm[self.muscle_ids, :2].copy()
        self._pel = np.array([c.index(n) for n in PELVIS_DOFS])
        self._legs = np.array([c.index(n) for n in LEG_DOFS])
        self._pel_dofs = c.dadr[self._pel]
        # couplings, vectorised: dependent dof da = poly(q[qb] - x0), qb an independent coordinate
        cp = c.couplings
        self._cqb = np.array([x[2] for x in cp], dtype=int)
        self._cda = np.array([x[1] for x in cp], dtype=int)
        self._cdb = np.array([x[3] for x in cp], dtype=int)
        self._cc = np.array([x[4] for x in cp]).reshape(-1, 5)
        self._cx0 = np.array([x[6] for x in cp])
        col = {int(dof): k for k, dof in enumerate(c.dadr)}
        self._ccol = np.array([col[int(db)] for db in self._cdb], dtype=int)
        self._scatter = np.zeros((len(c.names), len(cp)))          # tau_ind += S @ (d1 * tau[da])
        self._scatter[self._ccol, np.arange(len(cp))] = 1.0
        # unactuated dofs that move with an independent coordinate (the orthosis hinge with the ankle)
        follow = {} if followers is None else dict(followers)
        if followers is None and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "orthosis_joint") >= 0:
            follow = {"orthosis_joint": "ankle_angle_r"}
        self._follow_dofs = np.array([model.joint(j).dofadr[0] for j in follow], dtype=int)
        self._follow_cols = np.array([c.index(k) for k in follow.values()], dtype=int)
        # one period of the reference (independent coordinates) at table_dt; pelvis_tx drift removed
        self._tx = c.index("pelvis_tx") if "pelvis_tx" in c.names else None
        self._ty = c.index("pelvis_ty") if "pelvis_ty" in c.names else None
        self._period = float(self.reference.period)
        n = max(2, int(round(self._period / table_dt)))
        ts = np.arange(n + 1) * (self._period / n)
        ref = self.reference
        q = np.array([ref.q(t)[c.ref_index] for t in ts])
        qd = np.array([ref.qd(t)[c.ref_index] for t in ts])
        qdd = np.array([ref.qdd(t)[c.ref_index] for t in ts])
        if self._tx is not None:
            q[:, self._tx] -= q[0, self._tx] + (q[-1, self._tx] - q[0, self._tx]) * ts / self._period
            q[:, self._tx] += ref.q(0.0)[c.ref_index][self._tx]
        self._tab = np.stack([q, qd, qdd])          # (3, n + 1, n_ind)
        self._n = n
        self._qfrc = np.zeros(model.nv)
        self._qacc = np.zeros(model.nv)
        self._moment = np.zeros((model.nu, model.nv))
        self._residual_applied = np.zeros(model.nv)
        self._reserve_applied = np.zeros(model.nv)
        self.last_reserve = np.zeros(len(LEG_DOFS))
        self._xfrc_bodies: np.ndarray | None = None
        self.bind(float(model.opt.timestep))
        self.last_residual = np.zeros(3)
        self.last_activation = np.full(len(MUSCLES), gains.min_activation)
        self.last_torque_error = np.zeros(len(LEG_DOFS))     # N*m the muscles could not supply

    # -------------------------------------------------------------- reference
    def phase(self, t: float) -> float:
        return float(self.reference.phase(t))

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (q, qd, qdd) of the independent coordinates at t, on this model's floor."""
        x = (t % self._period) / self._period * self._n
        i = min(int(x), self._n - 1)
        f = x - i
        tab = self._tab
        q, qd, qdd = tab[:, i] * (1.0 - f) + tab[:, i + 1] * f
        if self._tx is not None:
            q[self._tx] += self.ground_speed * t
            qd[self._tx] += self.ground_speed
        if self._ty is not None:
            off = self.ground_offset
            q[self._ty] += off(t) if callable(off) else off
        return q, qd, qdd

    def reset(self, model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None) -> None:
        """Forget the residual bookkeeping (the plant zeroes qfrc_applied on reset)."""
        self._residual_applied[:] = 0.0
        self._reserve_applied[:] = 0.0
        self.last_reserve[:] = 0.0
        self.last_residual[:] = 0.0
        self.last_activation[:] = self.gains.min_activation
        self._xfrc_bodies = None

    # -------------------------------------------------------------- control
    def act(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        """Excitations (18) for this control period; writes the pelvis residual into qfrc_applied.
        Call after `mj_step1` (and after the plant has written this step's contact forces)."""
        g = self.gains
        c = self.coords
        q_ref, qd_ref, qdd_ref = self.target(t)
        q = data.qpos[c.qadr]
        qd = data.qvel[c.dadr]
        acc = qdd_ref + g.kp * (q_ref - q) + g.kd * (qd_ref - qd)
        pel = self._pel
        acc[pel] = qdd_ref[pel] + g.kp_pelvis * (q_ref[pel] - q[pel]) + g.kd_pelvis * (qd_ref[pel] - qd[pel])
        # all dof accelerations: independent + coupled (chain rule through the coupling polynomials)
        qacc = self._qacc
        qacc[:] = 0.0
        qacc[c.dadr] = acc
        cc = self._cc
        x = data.qpos[self._cqb] - self._cx0
        xd = data.qvel[self._cdb]
        d1 = cc[:, 1] + x * (2.0 * cc[:, 2] + x * (3.0 * cc[:, 3] + x * 4.0 * cc[:, 4]))
        d2 = 2.0 * cc[:, 2] + x * (6.0 * cc[:, 3] + x * 12.0 * cc[:, 4])
        qacc[self._cda] = d1 * acc[self._ccol] + d2 * xd * xd
        qacc[self._follow_dofs] = acc[self._follow_cols]       # the orthosis rides on the shank
        # inverse dynamics: tau = M qacc + bias - passive - (forces already applied this step)
        tau = self._qfrc
        mujoco.mj_mulM(model, data, tau, qacc)
        tau += data.qfrc_bias
        tau -= data.qfrc_passive
        tau -= data.qfrc_applied
        tau += self._residual_applied + self._reserve_applied   # ours are recomputed below
        xf = data.xfrc_applied
        for b in np.flatnonzero(np.any(xf != 0.0, axis=1)):
            ext = np.zeros(model.nv)
            mujoco.mj_applyFT(model, data, xf[b, :3], xf[b, 3:], data.xipos[b], int(b), ext)
            tau -= ext
        mom = self._moment
        mujoco.mju_sparse2dense(mom, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind)
        # other actuators (orthosis cable, friction dampers): affine velocity terms at this step's
        # velocity (the dampers' slopes change every step), the rest at last step's force
        oth = self._other_act
        f_oth = data.actuator_force[oth].copy()
        damp = self._damper_mask
        f_oth[damp] = (model.actuator_biasprm[oth[damp], 2] * data.actuator_velocity[oth[damp]]
                       + model.actuator_gainprm[oth[damp], 0] * data.ctrl[oth[damp]])
        tau -= mom[oth].T @ f_oth
        tau_ind = tau[c.dadr] + self._scatter @ (d1 * tau[self._cda])
        # muscles: moment arms on the independent coordinates, healthy gains
        mm = mom[self.muscle_ids]
        arm = mm[:, c.dadr] + (mm[:, self._cda] * d1) @ self._scatter.T        # (18, n_ind)
        ml = data.actuator_length[self.muscle_ids]
        gain = muscle_gain(ml, data.actuator_velocity[self.muscle_ids], self._lr, self._acc0, self._prm)
        bias = muscle_bias(ml, self._lr, self._acc0, self._prm)
        legs = self._legs
        a_mat = arm[:, legs].T * gain[None, :]                   # (6, 18) N*m per unit activation
        rhs = tau_ind[legs] - arm[:, legs].T @ bias
        # activations reachable by the end of this control period (excitation 0 or 1 held over it)
        act = data.act[self.muscle_ids]
        lo, hi = self._reachable(act)
        n, nl = len(act), len(legs)
        rl = self.residual_scale * g.reserve_limit
        rows = [np.hstack([a_mat, np.eye(nl)]),
                np.hstack([np.sqrt(g.effort_weight) * np.eye(n), np.zeros((n, nl))]),
                np.hstack([np.zeros((nl, n)), np.sqrt(g.reserve_weight) * np.eye(nl)])]
        x0 = np.concatenate([np.clip(self.last_activation, lo, hi), np.clip(self.last_reserve, -rl, rl)])
        sol = bounded_least_squares(np.vstack(rows), np.concatenate([rhs, np.zeros(n + nl)]),
                                    np.concatenate([lo, np.full(nl, -rl)]), np.concatenate([hi, np.full(nl, rl)]),
                                    x0=x0, iterations=g.iterations)
        a_des, reserve = sol[:n], sol[n:]
        self.last_reserve = reserve
        res = np.zeros(model.nv)
        res[c.dadr[legs]] = reserve
        data.qfrc_applied[:] += res - self._reserve_applied
        self._reserve_applied = res
        self.last_activation = a_des
        self.last_torque_error = rhs - a_mat @ a_des - self.last_reserve
        self.last_leg_torque = a_mat @ a_des + arm[:, legs].T @ bias     # what the muscles are asked for
        # pelvis residual support (muscles have no moment about the free pelvis)
        r_max = self.residual_scale * np.asarray(g.residual_limit)
        r = np.clip(tau_ind[pel] - arm[:, pel].T @ (gain * a_des + bias), -r_max, r_max)
        data.qfrc_applied[self._pel_dofs] += r - self._residual_applied[self._pel_dofs]
        self._residual_applied[self._pel_dofs] = r
        self.last_residual = r
        return self._excitation(act, a_des)

    def _reachable(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lowest, highest) activation after `control_every` Euler steps of MuJoCo's muscle activation
        dynamics from `act` with the excitation held at 0 / 1."""
        dyn, h = self._dyn, self._h
        lo, hi = act.copy(), act.copy()
        for _ in range(self._substeps):
            lo = lo - h * lo * (0.5 + 1.5 * lo) / dyn[:, 1]
            hi = hi + h * (1.0 - hi) / (dyn[:, 0] * (0.5 + 1.5 * hi))
        amin = self.gains.min_activation
        return np.clip(lo, 0.0, 1.0), np.clip(np.maximum(hi, amin), amin, 1.0)

    def _excitation(self, act: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Excitation that brings `act` to `target` after the control period (held over its substeps)."""
        if self._substeps == 1:
            return excitation_for_activation(act, target, self._dyn, self._h)
        # held excitation over n Euler substeps: bisection on u per muscle (vectorised, monotone in u)
        lo = np.zeros_like(act)
        hi = np.ones_like(act)
        dyn, h = self._dyn, self._h
        for _ in range(14):
            u = 0.5 * (lo + hi)
            a = act.copy()
            for _ in range(self._substeps):
                tau = np.where(u > a, dyn[:, 0] * (0.5 + 1.5 * a), dyn[:, 1] / (0.5 + 1.5 * a))
                a = a + h * (u - a) / tau
            low = a < target
            lo = np.where(low, u, lo)
            hi = np.where(low, hi, u)
        return 0.5 * (lo + hi)

    def bind(self, plant_dt: float) -> None:
        """Tell the driver the plant's physics step (the plant calls it every control_dt / plant_dt steps)."""
        self._substeps = max(1, int(round(self.control_dt / plant_dt)))
        self._h = float(plant_dt)
