"""Stage 1 teacher variants and their measurement (issue 6: a teacher that walks closer to the reference).

`UprightBalanceDriver` is `hil_sim.balance_driver.BalanceDriver` with opt-in additions on the stance leg
(all default off = the parent's torques):

* `grf_comp` (per joint: hip, knee, ankle; 0..1): static load compensation from the measured contact. The
  foot's Hertz wrench (what the plant wrote into `data.xfrc_applied` of calcn / toes this step) mapped onto
  the leg coordinates by the contact bodies' Jacobians (J^T F, independent coordinates): the joint moment
  the ground load exerts on each joint at the CURRENT pose. Its negative, scaled, is added to that leg's
  torque, so the muscles hold the body's weight at whatever pose it is in and the PD only has to move
  the pose (without it the knee PD must sag until kp * error balances the load: the crouch).
  `comp_ff_knee`: the reference-moment feed-forward kept on a compensated knee (the compensation
  replaces it).
* `height_kp`, `height_kd` (N*m per m, per m/s): stance knee extension torque from the pelvis height error
  to the reference's (pelvis height control, joint-space).
* `leg_phase` (0..1): `LegAnglePhase`, the contact phase's reference time pushed ahead (never back; single
  support; <= 2x the clock; <= 0.9 of the reference step) towards the time the reference's stance leg had the
  walker's current stance-leg angle (a leg-angle phase variable).
* `swing_extend` (0..1, from `swing_extend_from` of the step): the late-swing knee target pulled to the knee
  angle the reference lands with; `swing_hip_extra` (rad): a hip-flexion bump over the reference swing.
* `ff_extra` (hip, knee, ankle): extra multiples of the (mass-scaled) reference moment on both legs.
* `vref_scale`: scales the reference COM speed the swing hip's c_v balance term compares with.

The teacher may track another reference than the env's (`attach(..., reference=)`, CLI `--fitted`:
`training.reference_fit`'s reference fitted to this model's feet; `--start-fitted` also starts the episodes in
its state; the metrics stay on the env's own reference). `--support S` walks with the env's pelvis support.
`attach_from_bc` builds the teacher a config's `bc` section names (`teacher_gains`, `teacher_options`,
`teacher_reference`, `teacher_start_fitted`).

Measured (BENCHMARKS.md `training_stage1`, 22 Dec): knee compensation + leg phase keep the teacher walking
(tuned: 13 of 13 starts x 10 s, 21.0 deg against 21.9 deg), but it still lands early with a flexed knee and
stays crouched; none of these options brings it near the 5 deg goal. On the fitted reference (22 Dec, later):
the walking teachers stay at 18.6-21.2 deg (a `stance_mode: vmc` variant the lowest, from 9 of 13 starts); with
pelvis support a joint-space tracker reaches 9.6 deg over 5 s there (19.5 on the original).

`walk_metrics` walks a teacher alone in `PlantStage1Env` from one start and measures what `afo-train eval
stage1` measures (clock-time joint RMSE, vGRF correlation) and the gait-cycle-normalised ones, forward
speed, heel strikes and the mean stance-knee angle against the reference's. `python -m training.stage1_teacher
--set grf_comp=0,1,0` prints them for phase 0 and the given reset seeds (random phases).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

import mujoco
import numpy as np

from hil_sim.balance_driver import BalanceDriver, BalanceGains


@dataclasses.dataclass(frozen=True)
class UprightOptions:
    """Opt-in stance-leg additions of `UprightBalanceDriver` (defaults: none)."""

    grf_comp: tuple[float, float, float] = (0.0, 0.0, 0.0)   # hip, knee, ankle fraction of -J^T F_contact
    comp_ff_knee: float = 1.0                              # fraction of the knee's reference feed-forward kept
    height_kp: float = 0.0                                 # N*m per m of pelvis height error (stance knee)
    height_kd: float = 0.0                                 # N*m per m/s
    swing_comp: bool = False                               # also compensate a loaded swing-labelled leg
    leg_phase: float = 0.0                                 # 0..1: reference time advanced by the stance leg angle
    swing_hip_extra: float = 0.0                           # rad of extra swing-hip flexion at mid-swing (sin bump)
    swing_extend: float = 0.0                              # 0..1: late-swing knee target pulled to the landing pose
    swing_extend_from: float = 0.5                         # ... from this fraction of the reference step on
    ff_extra: tuple[float, float, float] = (0.0, 0.0, 0.0)  # hip, knee, ankle: extra multiples of the reference
    #                                                        moment added to both legs (on top of `feedforward`)
    vref_scale: float = 1.0                                # the reference COM speed the swing-hip c_v term compares with

    def __post_init__(self):
        if len(self.grf_comp) != 3 or not all(np.isfinite(self.grf_comp)):
            raise ValueError(f"grf_comp must be 3 finite numbers (hip, knee, ankle), got {self.grf_comp!r}")
        if len(self.ff_extra) != 3 or not all(np.isfinite(self.ff_extra)):
            raise ValueError(f"ff_extra must be 3 finite numbers (hip, knee, ankle), got {self.ff_extra!r}")
        if not 0.0 <= float(self.leg_phase) <= 1.0:
            raise ValueError(f"leg_phase must be in [0, 1], got {self.leg_phase!r}")
        if not (0.0 <= float(self.swing_extend) <= 1.0 and 0.0 <= float(self.swing_extend_from) < 1.0):
            raise ValueError(f"swing_extend must be in [0, 1] and swing_extend_from in [0, 1), got "
                             f"{self.swing_extend!r}, {self.swing_extend_from!r}")
        if not (np.isfinite(self.vref_scale) and self.vref_scale >= 0.0):
            raise ValueError(f"vref_scale must be a number >= 0, got {self.vref_scale!r}")
        for k in ("comp_ff_knee", "height_kp", "height_kd", "swing_hip_extra"):
            if not np.isfinite(getattr(self, k)):
                raise ValueError(f"{k} must be finite, got {getattr(self, k)!r}")


def options_from(raw: dict | None) -> UprightOptions | None:
    """`bc.teacher_options` (UprightOptions fields) -> UprightOptions (None: none given); an unknown field or
    a bad value is a ValueError naming it."""
    if raw is None:
        return None
    fields = {f.name for f in dataclasses.fields(UprightOptions)}
    out = {}
    for k, v in dict(raw).items():
        if k not in fields:
            raise ValueError(f"bc.teacher_options.{k}: not an UprightOptions field (training.stage1_teacher); "
                             f"known: {sorted(fields)}")
        if k in ("grf_comp", "ff_extra"):
            if not (isinstance(v, (list, tuple)) and len(v) == 3):
                raise ValueError(f"bc.teacher_options.{k}: 3 numbers (hip, knee, ankle), got {v!r}")
            v = tuple(float(x) for x in v)
        elif k == "swing_comp":
            if not isinstance(v, bool):
                raise ValueError(f"bc.teacher_options.swing_comp: true or false, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"bc.teacher_options.{k}: a number, got {v!r}")
        out[k] = v
    return UprightOptions(**out)


class LegAnglePhase:
    """`ContactPhase` (wrapped; its attributes pass through) whose reference time is pushed ahead, never
    back, by the stance leg's world angle: the elapsed stance time at which the reference's stance leg
    (hip joint -> ankle joint, rad from vertical, + = hip ahead of the ankle) had the angle the walker's
    stance leg has now (a thigh/leg-angle phase variable, as prosthesis controllers use). `gain` 0..1 of
    the way to it. `angle(stance)` gives the current angle (set by the driver before each update);
    `table[side]` = (angles increasing, elapsed s)."""

    def __init__(self, inner, gain: float, tables, dt: float, max_rate: float = 2.0, max_frac: float = 0.9):
        self.inner, self.gain, self.tables = inner, float(gain), tables
        self.dt, self.max_rate, self.max_frac = float(dt), float(max_rate), float(max_frac)
        self.angle = None

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def update(self, t: float, load_r: float, load_l: float) -> float:
        pm = self.inner
        pm.update(t, load_r, load_l)
        if self.angle is not None and self.gain > 0.0 and pm.swing_lifted:
            # single support only; at most max_rate x the clock; never past max_frac of the reference step
            phi, el = self.tables[pm.stance]
            now = pm.elapsed(t)
            el_kin = min(float(np.interp(self.angle(pm.stance), phi, el)), self.max_frac * pm.step_s[pm.stance],
                         now + (self.max_rate - 1.0) * self.dt)
            if el_kin > now:
                pm.t_enter = float(t) - (now + self.gain * (el_kin - now))
        return pm.reference_time(t)


class UprightBalanceDriver(BalanceDriver):
    """BalanceDriver + the stance-leg additions of `UprightOptions` (see the module doc)."""

    def __init__(self, model: mujoco.MjModel, *args, options: UprightOptions = UprightOptions(), **kw):
        super().__init__(model, *args, **kw)
        self.options = options
        if options.vref_scale != 1.0:
            self._vref = self._vref * float(options.vref_scale)
        self._hip_jnt = (model.joint("hip_flexion_r").id, model.joint("hip_flexion_l").id)
        if options.swing_hip_extra != 0.0:
            self._add_hip_bump(options.swing_hip_extra)
        if options.leg_phase > 0.0:
            self.phase_machine = LegAnglePhase(self.phase_machine, options.leg_phase, self._leg_tables(model),
                                               self.control_dt)
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))
        self._knee = (1, 4)
        self.last_comp = np.zeros(6)
        self.plant = None                    # set by `attach`: full contact forces for grf_comp

    def _add_hip_bump(self, extra: float) -> None:
        """Extra hip flexion over each leg's reference swing (the knee bump's shape, `swing_bump_skew`) in the
        targets (`_q_tab`, `_qd_tab`; the world-frame swing hip target is built from them)."""
        from hil_sim.balance_driver import _swing_bump

        ref = self.reference
        ts = np.arange(self._n + 1) * (self._period / self._n)
        for side, hip in enumerate(("hip_flexion_r", "hip_flexion_l")):
            load = np.array([ref.grf(t)[side][1] for t in ts])
            bump = _swing_bump(ts, load < 20.0, self._period, self.gains.swing_bump_skew)
            j = self.coords.index(hip)
            self._q_tab[:, j] += extra * bump
            self._qd_tab[:, j] += extra * np.gradient(bump, ts)

    def _leg_angles(self, data: mujoco.MjData) -> tuple[float, float]:
        out = []
        for side in (0, 1):
            h, a = data.xanchor[self._hip_jnt[side]], data.xanchor[self._ankle_jnt[side]]
            out.append(float(np.arctan2(h[0] - a[0], h[2] - a[2])))
        return out[0], out[1]

    def _leg_tables(self, model: mujoco.MjModel):
        """Per side: the reference stance leg angle over that leg's stance (heel strike -> the other's heel
        strike), made increasing, and the elapsed stance time (s) of each sample."""
        s = mujoco.MjData(model)
        pm = self.phase_machine
        tables = []
        for side in (0, 1):
            el = np.linspace(0.0, pm.step_s[side], 60)
            phi = []
            for e in el:
                s.qpos[:] = model.qpos0
                s.qvel[:] = 0.0
                t_ref = (pm.t_strike[side] + e) % self._period
                self.coords.set_state(s, self._lookup(self._q_raw_tab, t_ref), self._lookup(self._qd_tab, t_ref))
                mujoco.mj_kinematics(model, s)
                phi.append(self._leg_angles(s)[side])
            phi = np.maximum.accumulate(np.array(phi))
            tables.append((phi, el))
        return tables

    def contact_moments(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """(6,) LEG_DOFS generalized forces (N*m) the foot contacts exert on the legs now. With `plant`
        set (the MujocoPlant whose step loop calls this driver): each foot sphere's full Hunt-Crossley
        force (`plant.foot_forces`: Hertz + dissipation + friction, world N) at the bottom of its sphere;
        else the Hertz wrenches in `data.xfrc_applied` of calcn / toes only."""
        jac = self.coords.jacobian(data)
        q = np.zeros(model.nv)
        p = self.plant
        if p is not None:
            pts = data.geom_xpos[p._sphere_geoms].copy()
            pts[:, 2] -= p._sphere_radii
            for i, f in enumerate(p.foot_forces):
                if not np.any(f):
                    continue
                mujoco.mj_jac(model, data, self._jp, None, pts[i], int(p._sphere_bodies[i]))
                q += self._jp.T @ f
        else:
            for feet in self._feet:
                for b in feet:
                    w = data.xfrc_applied[b]
                    if not np.any(w):
                        continue
                    mujoco.mj_jacBodyCom(model, data, self._jp, self._jr, int(b))
                    q += self._jp.T @ w[:3] + self._jr.T @ w[3:]
        return (jac.T @ q)[self._legs]

    def joint_torques(self, model: mujoco.MjModel, data: mujoco.MjData, t: float) -> np.ndarray:
        if isinstance(self.phase_machine, LegAnglePhase):
            self.phase_machine.angle = lambda side: self._leg_angles(data)[side]
        tau = super().joint_torques(model, data, t)
        o = self.options
        if (not any(o.grf_comp) and o.height_kp == 0.0 and o.height_kd == 0.0 and o.swing_extend == 0.0
                and not any(o.ff_extra)):
            return tau
        g = self.gains
        st = self.stance
        tau = tau.copy()
        comp = np.zeros(6)
        if any(o.ff_extra):
            comp += np.tile(np.asarray(o.ff_extra, dtype=float), 2) * self._lookup(self._mom, self.t_ref)
        if any(o.grf_comp):
            qc = -self.contact_moments(model, data)
            sides = (0, 1) if o.swing_comp else (st,)
            for s in sides:
                comp[3 * s:3 * s + 3] = np.asarray(o.grf_comp) * qc[3 * s:3 * s + 3]
            if o.comp_ff_knee != 1.0 and o.grf_comp[1] != 0.0:
                ff = g.feedforward * self._lookup(self._mom, self.t_ref)
                for s in sides:
                    comp[3 * s + 1] -= (1.0 - o.comp_ff_knee) * ff[3 * s + 1]
        if o.swing_extend > 0.0:
            # the swing knee's target moves (smoothstep in the step fraction) to the knee angle the reference
            # lands with: kp_knee x the target shift (the PD's error term is linear in the target)
            pm = self.phase_machine
            sw = 1 - st
            x = (pm.elapsed(t) / pm.step_s[st] - o.swing_extend_from) / max(1e-9, 1.0 - o.swing_extend_from)
            x = min(max(x, 0.0), 1.0)
            w = o.swing_extend * x * x * (3.0 - 2.0 * x)
            if w > 0.0:
                kn = self._legs[3 * sw + 1]
                target = self._lookup(self._q_tab, self.t_ref)[kn]
                landing = self._lookup(self._q_raw_tab, pm.t_strike[sw])[kn]
                comp[3 * sw + 1] += g.kp_knee * w * (landing - target)
        if o.height_kp or o.height_kd:
            c = self.coords
            q_ref = self._lookup(self._q_tab, self.t_ref)
            qd_ref = self._lookup(self._qd_tab, self.t_ref)
            ez = q_ref[self._ty] - data.qpos[c.qadr[self._ty]]
            ezd = qd_ref[self._ty] - data.qvel[c.dadr[self._ty]]
            comp[3 * st + 1] += o.height_kp * ez + o.height_kd * ezd
        self.last_comp = comp
        return np.clip(tau + comp, -g.max_torque, g.max_torque)


def attach(env, gains: BalanceGains | None = None, options: UprightOptions | None = None,
           reference=None) -> BalanceDriver:
    """Put an UprightBalanceDriver (or the plain BalanceDriver with `options` None) into `env`'s plant loop
    as its teacher (replacing one that is there), as `PlantStage1Env.balance_teacher` does. `reference`: the
    ReferenceGait the teacher tracks (default the env's; e.g. `training.reference_fit.FittedReference`)."""
    gains = gains or BalanceGains()
    ref = env.ref if reference is None else reference
    if options is None:
        drv = BalanceDriver(env.model, ref, gains=gains, control_dt=env.cfg.control_dt,
                            foot_sink_m=env.cfg.foot_sink_m, solver="c")
    else:
        drv = UprightBalanceDriver(env.model, ref, gains=gains, control_dt=env.cfg.control_dt,
                                   foot_sink_m=env.cfg.foot_sink_m, solver="c", options=options)
    if options is not None:
        drv.plant = env.plant
    env._held.teacher = drv
    return drv


def attach_from_bc(env, bc: dict) -> BalanceDriver:
    """The teacher a config's `bc` section names, attached to `env` (as `attach`): `teacher_gains`
    (BalanceGains overrides), `teacher_options` (UprightOptions; none: the plain BalanceDriver) and
    `teacher_reference` (none: the env's reference; else `training.reference_fit.fit_options_from`'s spec,
    e.g. "default": the reference fitted to the env's model; `teacher_start_fitted: true` then also starts
    the env's episodes in its state)."""
    from training.bc import teacher_gains

    gains = teacher_gains(bc.get("teacher_gains"))
    opts = options_from(bc.get("teacher_options"))
    ref = None
    spec = bc.get("teacher_reference")
    if spec is not None:
        from training.reference_fit import fit_options_from, fit_reference

        ref = fit_reference(env.model, env.ref, fit_options_from(spec)).reference
        if bool(bc.get("teacher_start_fitted", False)):
            env.set_start_reference(ref)
    elif bc.get("teacher_start_fitted"):
        raise ValueError("bc.teacher_start_fitted needs bc.teacher_reference (the fitted reference to start in)")
    return attach(env, gains, opts, ref)


def walk_metrics(env, start: int | None, limit_s: float = 10.0, act=None) -> dict[str, Any]:
    """Walk `env` from phase 0 (`start` None) or a random phase (reset seed `start`) with `act(obs)` (None:
    the attached teacher drives) up to `limit_s`; the eval's clock-time metrics and the own-cycle ones."""
    from hil_sim.drivers import HUMAN_ANGLE_JOINTS
    from training.evaluate import _phase_bins, gait_cycle_errors

    env.cfg = dataclasses.replace(env.cfg, random_init_phase=start is not None, max_episode_s=limit_s + 1.0)
    o, _ = env.reset(seed=0 if start is None else int(start))
    x0 = float(env.q()[env._tx])
    qs, qrs, ph, grf = [], [], [], []
    tch = env._held.teacher
    pm = getattr(tch, "phase_machine", None)
    knees = (env.coords.index("knee_angle_r"), env.coords.index("knee_angle_l"))
    landings = []                      # (knee angle at the strike, deg; step time / reference step)
    for _ in range(int(round(limit_s / env.cfg.control_dt))):
        before = (pm.strikes, pm.stance, pm.elapsed(env.plant.time)) if pm is not None else None
        o, _r, term, _t, _i = env.step(None if act is None else act(o))
        if term:
            break
        if pm is not None and pm.strikes != before[0]:
            landings.append((float(np.degrees(env.q()[knees[pm.stance]])), before[2] / pm.step_s[before[1]]))
        q_ref, _ = env.reference_state(env.t)
        qs.append(env.q()[env._ang])
        qrs.append(q_ref[env._ang])
        ph.append(float(env.ref.phase(env.t)))
        grf.append(env.grf()[0][1])
    walked = env.steps * env.cfg.control_dt
    q, qr, ph, grf = np.array(qs), np.array(qrs), np.array(ph), np.array(grf)
    out: dict[str, Any] = {"start": "phase0" if start is None else int(start), "walked_s": round(walked, 3),
                           "speed_m_s": round((float(env.q()[env._tx]) - x0) / max(walked, 1e-9), 3)}
    if len(landings) > 2:              # the teacher's heel strikes after the first (a reset transient)
        lk = np.array(landings[1:])
        out["landing_knee_deg"] = round(float(np.mean(lk[:, 0])), 1)
        out["step_fraction_of_reference"] = round(float(np.mean(lk[:, 1])), 3)
    if len(q) < 20:
        return out
    rm = np.degrees(np.sqrt(np.mean((q - qr) ** 2, axis=0)))
    grid = np.linspace(0, 1, 50, endpoint=False)
    meas = np.array([env.ref.at_phase(p).grf_r[1] for p in grid])
    sim = _phase_bins(ph, grf)
    ok = np.isfinite(sim)
    corr = float(np.corrcoef(sim[ok], meas[ok])[0, 1]) if ok.sum() > 5 and np.std(sim[ok]) > 0 else None
    bw = env.body_weight_n
    cyc = gait_cycle_errors(env, q, grf / bw, env.cfg.control_dt)
    kr = HUMAN_ANGLE_JOINTS.index("knee_angle_r")
    stance = grf / bw > 0.1
    out |= {"joint_rmse_deg": round(float(np.mean(rm)), 2),
            "per_joint": [round(float(x), 1) for x in rm],
            "grf_vertical_corr": None if corr is None else round(corr, 3),
            "cycle_rmse_deg": None if cyc["joint_rmse_deg"] is None else round(cyc["joint_rmse_deg"], 2),
            "cycle_per_joint": None if cyc["joint_rmse_deg_per_joint"] is None
            else [round(v, 1) for v in cyc["joint_rmse_deg_per_joint"].values()],
            "cycle_grf_corr": None if cyc["grf_vertical_corr"] is None else round(cyc["grf_vertical_corr"], 3),
            "cycle_s": round(cyc.get("cycle_s_mean", float("nan")), 3),
            "heel_strikes_r": cyc["right_heel_strikes"],
            "stance_knee_r_deg": round(float(np.degrees(np.mean(q[stance, kr]))), 1) if stance.any() else None,
            "ref_stance_knee_r_deg": round(float(np.degrees(np.mean(
                [env.reference_state(p * env.ref.period)[0][env._ang][kr] for p in np.linspace(0, 0.6, 60)]))), 1)}
    return out


def trace(env, start: int | None = None, limit_s: float = 3.0, every: int = 10, log=print) -> list[dict]:
    """Walk the attached teacher and log, every `every` control periods: stance leg, right-foot load (BW),
    right knee angle vs the teacher's target (deg), the wanted right knee torque, the right knee moment the
    muscles deliver (actuator_moment x actuator_force on the knee and its coupled dofs, N*m), the static
    optimisation's unmet part, and pelvis height vs the target (m)."""
    tch = env._held.teacher
    env.cfg = dataclasses.replace(env.cfg, random_init_phase=start is not None, max_episode_s=limit_s + 1.0)
    env.reset(seed=0 if start is None else int(start))
    m, d = env.model, env.data
    kr, ty = env.coords.index("knee_angle_r"), env.coords.index("pelvis_ty")
    mom = np.zeros((m.nu, m.nv))
    rows = []
    for k in range(int(round(limit_s / env.cfg.control_dt))):
        _o, _r, term, _t, _i = env.step(None)
        if term:
            log(f"fell at {env.t - env.t0:.3f} s")
            break
        if k % every:
            continue
        mujoco.mju_sparse2dense(mom, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        qm = mom[env.muscle_ids].T @ d.actuator_force[env.muscle_ids]
        delivered = (tch.coords.jacobian(d).T @ qm)[tch._legs]
        q_tgt = tch._lookup(tch._q_tab, tch.t_ref)
        q = env.q()
        row = {"t": round(env.t - env.t0, 3), "stance": int(tch.stance), "t_ref": round(float(tch.t_ref), 3),
               "load_r_bw": round(float(env.grf()[0][1] / env.body_weight_n), 2),
               "knee_r_deg": round(float(np.degrees(q[kr])), 1), "knee_r_target_deg": round(float(np.degrees(q_tgt[kr])), 1),
               "knee_r_wanted_nm": round(float(tch.last_torque[1]), 1), "knee_r_muscles_nm": round(float(delivered[1]), 1),
               "knee_r_unmet_nm": round(float(tch.last_unmet[1]), 1),
               "pelvis_ty": round(float(q[ty]), 3), "pelvis_ty_target": round(float(q_tgt[ty]), 3)}
        rows.append(row)
        log(json.dumps(row))
    return rows


def evaluate_teacher(env, gains=None, options=None, starts=(None,), limit_s: float = 10.0,
                     reference=None) -> dict[str, Any]:
    """`walk_metrics` of the teacher (gains, options; tracking `reference`, default the env's) over
    `starts`, with the means (metrics always against the env's own reference)."""
    attach(env, gains, options, reference)
    rows = [walk_metrics(env, s, limit_s) for s in starts]
    env._held.teacher = None
    full = [r for r in rows if r["walked_s"] >= limit_s - 1e-9]

    def mean(k):
        v = [r[k] for r in rows if r.get(k) is not None]
        return round(float(np.mean(v)), 3) if v else None
    return {"rows": rows, "n_full": len(full), "n": len(rows), "walked_mean_s": mean("walked_s"),
            "joint_rmse_deg_mean": mean("joint_rmse_deg"), "cycle_rmse_deg_mean": mean("cycle_rmse_deg"),
            "grf_corr_mean": mean("grf_vertical_corr"), "cycle_grf_corr_mean": mean("cycle_grf_corr"),
            "speed_mean": mean("speed_m_s")}


def _parse_set(items: list[str]) -> tuple[dict, dict]:
    gains, opts = {}, {}
    opt_fields = {f.name for f in dataclasses.fields(UprightOptions)}
    for it in items:
        k, _, v = it.partition("=")
        vals = [float(x) for x in v.split(",")]
        if k in opt_fields:
            opts[k] = tuple(vals) if k in ("grf_comp", "ff_extra") else (bool(vals[0]) if k == "swing_comp" else vals[0])
        else:
            gains[k] = vals[0]
    return gains, opts


def _main(argv: list[str] | None = None) -> int:
    import torch

    from training.bc import teacher_gains
    from training.config import load_config
    from training.envs_plant import PlantStage1Env

    ap = argparse.ArgumentParser(prog="python -m training.stage1_teacher", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="training/configs/stage1_bc_balance.yaml")
    ap.add_argument("--set", nargs="*", default=[], help="BalanceGains or UprightOptions field=value (grf_comp=h,k,a)")
    ap.add_argument("--gains-json", default=None, help="JSON file of BalanceGains overrides (applied first)")
    ap.add_argument("--starts", default="phase0", help="comma list: phase0 and/or reset seeds")
    ap.add_argument("--limit", type=float, default=10.0)
    ap.add_argument("--plain", action="store_true", help="the parent BalanceDriver (no options); with --tune: "
                    "the search centred on no options")
    ap.add_argument("--from-state", default=None, help="tuner state JSON: start from its best gains + options")
    ap.add_argument("--trace", action="store_true", help="log the teacher's knee torques (first start, --limit s)")
    ap.add_argument("--tune", default=None, metavar="STATE.json", help="run the sep-CMA-ES tuner (resumable)")
    ap.add_argument("--generations", type=int, default=20)
    ap.add_argument("--popsize", type=int, default=10)
    ap.add_argument("--sigma", type=float, default=0.2)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--fitted", default=None, metavar="FIT_OPTIONS",
                    help="the teacher tracks training.reference_fit's reference fitted to this model; the value: "
                         "'default' or FitOptions field=value pairs separated by ';' (e.g. 'moments=mj')")
    ap.add_argument("--support", type=float, default=0.0, help="the env's pelvis support (env.residual_scale: PD to "
                    "the reference pelvis + 0.5 BW up, scaled; default 0 = none); not with --tune")
    ap.add_argument("--start-fitted", action="store_true", help="with --fitted: episodes start in the fitted "
                    "reference's state (metrics stay on the original reference)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = load_config(a.config)
    if a.tune:
        starts = tuple(None if s == "phase0" else int(s) for s in a.starts.split(","))
        g_set, o_set = _parse_set(a.set)
        base_d = dict(cfg.bc.get("teacher_gains") or {})
        if a.gains_json:
            base_d |= json.load(open(a.gains_json))
        base_g = teacher_gains(base_d | g_set)
        center = None
        if a.from_state:
            best = json.load(open(a.from_state))["best"]
            center = (best["gains"], best["options"])
        elif a.plain or o_set:
            # centred on the given options, the others off (--plain: all off = the parent driver)
            o_c = {"grf_comp": (0.0, 0.0, 0.0), "comp_ff_knee": 1.0, "leg_phase": 0.0} | o_set
            center = ({}, o_c)
        tune(a.tune, cfg.env, base_g, a.generations, a.popsize, a.sigma, 0, starts, a.limit, a.workers,
             log=lambda s: print(s, flush=True), fit=a.fitted, start_fitted=a.start_fitted, start=center)
        return 0
    env = PlantStage1Env(dataclasses.replace(cfg.env, residual_scale=float(a.support)))
    fitted = None
    if a.fitted:
        from training.reference_fit import fit_options_from, fit_reference

        fitted = fit_reference(env.model, env.ref, fit_options_from(a.fitted)).reference
        if a.start_fitted:
            env.set_start_reference(fitted)
    base = dict(cfg.bc.get("teacher_gains") or {})
    if a.gains_json:
        base |= json.load(open(a.gains_json))
    o0: dict = {}
    if a.from_state:
        best = json.load(open(a.from_state))["best"]
        base |= best["gains"]
        o0 = dict(best["options"])
    g, o = _parse_set(a.set)
    o = o0 | o
    for k in ("grf_comp", "ff_extra"):
        if k in o:
            o[k] = tuple(o[k])
    gains = teacher_gains(base | g)
    starts = tuple(None if s == "phase0" else int(s) for s in a.starts.split(","))
    if a.trace:
        attach(env, gains, None if a.plain else UprightOptions(**o), fitted)
        rows = trace(env, starts[0], a.limit)
        st = [r for r in rows if r["stance"] == 0 and r["load_r_bw"] > 0.3 and r["t"] > 0.5]
        if st:
            print(json.dumps({"right_stance_samples": len(st), **{k: round(float(np.mean([r[k] for r in st])), 1)
                              for k in ("knee_r_deg", "knee_r_target_deg", "knee_r_wanted_nm", "knee_r_muscles_nm",
                                        "knee_r_unmet_nm")}}))
        return 0
    res = evaluate_teacher(env, gains, None if a.plain else UprightOptions(**o), starts, a.limit, fitted)
    for r in res["rows"]:
        print(json.dumps(r))
    print(json.dumps({k: v for k, v in res.items() if k != "rows"} | {"set": a.set}))
    return 0



# ----------------------------------------------------------------------------- tuning (sep-CMA-ES)
#: UprightOptions fields the tuner moves: (name, index or None, start, scale, lo, hi) - additive, clipped.
TUNED_OPTIONS = (("grf_comp", 0, 0.0, 0.2, -0.5, 1.0), ("grf_comp", 1, 0.7, 0.2, 0.0, 1.5),
                 ("grf_comp", 2, 0.0, 0.2, -0.5, 1.0), ("comp_ff_knee", None, 1.0, 0.3, 0.0, 1.5),
                 ("leg_phase", None, 0.5, 0.25, 0.0, 1.0))


def encode_options(opts: dict) -> np.ndarray:
    """UprightOptions fields -> the TUNED_OPTIONS part of a CMA-ES vector (the inverse of `decode`'s, within
    the clipping): x = (value - start) / scale."""
    out = []
    for name, idx, start, scale, _lo, _hi in TUNED_OPTIONS:
        v = opts.get(name, start if idx is None else (0.0, 0.7, 0.0)[idx])
        v = v[idx] if idx is not None else v
        out.append((float(v) - start) / scale)
    return np.array(out)


def decode(x: np.ndarray, base: BalanceGains, x_opt: np.ndarray | None = None) -> tuple[dict[str, float], dict[str, Any]]:
    """CMA-ES vector -> (BalanceGains overrides, UprightOptions fields): the first len(TUNED_GAINS) entries
    as `training.bc._gains_from` (around `base`), then TUNED_OPTIONS (start + (x_opt + x) * scale, clipped;
    `x_opt`: `encode_options` of a centre, default 0 = the TUNED_OPTIONS starts)."""
    from training.bc import TUNED_GAINS, _gains_from

    n = len(TUNED_GAINS)
    g = _gains_from(x[:n], base)
    comp = [0.0, 0.0, 0.0]
    opts: dict[str, Any] = {}
    xo = x[n:] if x_opt is None else x[n:] + x_opt
    for v, (name, idx, start, scale, lo, hi) in zip(xo, TUNED_OPTIONS, strict=True):
        val = float(np.clip(start + v * scale, lo, hi))
        if idx is None:
            opts[name] = val
        else:
            comp[idx] = val
    opts["grf_comp"] = tuple(comp)
    return g, opts


def candidate_cost(env, gains: dict, opts: dict, starts, limit_s: float, reference=None) -> tuple[float, list]:
    """`training.bc.teacher_cost`'s cost (5 per s not walked + clock-time joint RMSE + 10 per m/s below the
    reference speed, mean over starts) for an UprightBalanceDriver with (gains, opts) tracking `reference`
    (default the env's; the cost is always on the env's own reference)."""
    rows = []
    attach(env, dataclasses.replace(BalanceGains(), **gains), UprightOptions(**opts), reference)
    for s in starts:
        try:
            r = walk_metrics(env, s, limit_s)
        except (ValueError, FloatingPointError) as exc:      # a candidate whose physics blew up (non-finite state)
            r = {"start": "phase0" if s is None else int(s), "walked_s": round(env.steps * env.cfg.control_dt, 3),
                 "speed_m_s": 0.0, "error": str(exc)[:160]}
        rows.append({k: r.get(k) for k in ("start", "walked_s", "joint_rmse_deg", "speed_m_s", "cycle_rmse_deg",
                                           "grf_vertical_corr", "stance_knee_r_deg")}
                    | ({"error": r["error"]} if "error" in r else {}))
    env._held.teacher = None
    v_ref = float(env.ground_speed)
    cost = float(np.mean([5.0 * (limit_s - r["walked_s"]) + (r["joint_rmse_deg"] if r["joint_rmse_deg"] is not None
                                                             else 45.0)
                          + 10.0 * max(0.0, v_ref - r["speed_m_s"]) for r in rows]))
    return cost, rows


_WORKER: dict[str, Any] = {}


def _worker_init(env_cfg, fit=None, start_fitted: bool = False) -> None:
    import torch

    from training.envs_plant import PlantStage1Env

    torch.set_num_threads(1)
    env = PlantStage1Env(dataclasses.replace(env_cfg, residual_scale=0.0))
    _WORKER["env"] = env
    _WORKER["reference"] = None
    if fit is not None:
        from training.reference_fit import fit_options_from, fit_reference

        _WORKER["reference"] = fit_reference(env.model, env.ref, fit_options_from(fit)).reference
        if start_fitted:
            env.set_start_reference(_WORKER["reference"])


def _worker_eval(args) -> tuple[float, list]:
    gains, opts, starts, limit_s = args
    return candidate_cost(_WORKER["env"], gains, opts, starts, limit_s, _WORKER["reference"])


def tune(state_path: str, env_cfg, base: BalanceGains, generations: int, popsize: int = 10, sigma0: float = 0.2,
         seed: int = 0, starts=(None,), limit_s: float = 10.0, workers: int = 1, log=print, fit=None,
         start_fitted: bool = False, start: tuple[dict, dict] | None = None) -> dict[str, Any]:
    """Separable CMA-ES (as `training.bc.tune_balance_teacher`) over TUNED_GAINS + TUNED_OPTIONS of the
    UprightBalanceDriver teacher, minimising `candidate_cost`; state in `state_path` (JSON) after every
    generation, resumed from it; candidates drawn from seed + generation (a resumed run draws what an
    uninterrupted one would). `workers` > 1: candidates evaluated in that many processes. `fit` (None, or
    `training.reference_fit.fit_options_from`'s spec, e.g. "default"): the teacher tracks the reference
    fitted to the model (kept in the state; `start_fitted`: episodes start in its state). `start`: (gains,
    options) the search is centred on (default: `base` and TUNED_OPTIONS' start values); kept in the state."""
    import multiprocessing as mp
    import time
    from pathlib import Path

    from training.bc import TUNED_GAINS
    from training.sep_cmaes import SepCmaEs, initial_state, save_state

    n = len(TUNED_GAINS) + len(TUNED_OPTIONS)
    p = Path(state_path)
    if p.is_file():
        st = json.loads(p.read_text())
    else:
        st = {**initial_state(n, sigma0), "best": None, "history": [], "evals": 0, "wall_s": 0.0,
              "starts": list(starts), "limit_s": limit_s, "base": dataclasses.asdict(base)}
        if fit is not None:
            st["fit"], st["start_fitted"] = fit, bool(start_fitted)
        if start is not None:
            st["start_center"] = {"gains": dict(start[0]), "options": dict(start[1])}
    fit, start_fitted = st.get("fit"), bool(st.get("start_fitted", False))
    if st.get("start_center") is not None:
        base = dataclasses.replace(base, **st["start_center"]["gains"])
        x_opt = encode_options(st["start_center"]["options"])
    else:
        x_opt = None
    ctx = mp.get_context("fork")
    pool = (ctx.Pool(workers, initializer=_worker_init, initargs=(env_cfg, fit, start_fitted)) if workers > 1
            else None)
    if pool is None:
        _worker_init(env_cfg, fit, start_fitted)

    # BalanceGains fields of `base` that the search does not move but differ from the defaults (e.g.
    # stance_mode) go with every candidate (candidate_cost builds the gains from the defaults)
    from training.bc import TUNED_GAINS as _tg

    moved = {name for name, _kind in _tg}
    fixed = {k: v for k, v in dataclasses.asdict(base).items()
             if k not in moved and v != getattr(BalanceGains(), k)}

    def dec(xv):
        g, o = decode(xv, base, x_opt)
        return fixed | g, o

    def evaluate(cands):
        jobs = [(g, o, tuple(starts), limit_s) for g, o in cands]
        return pool.map(_worker_eval, jobs) if pool is not None else [_worker_eval(j) for j in jobs]
    try:
        if st["best"] is None:
            t0 = time.perf_counter()
            g0, o0 = dec(np.zeros(n))
            (cost, rows), = evaluate([(g0, o0)])
            st["best"] = {"cost": cost, "gains": g0, "options": o0, "rows": rows, "gen": 0}
            st["start_point"] = {"cost": cost, "rows": rows}
            st["wall_s"] += time.perf_counter() - t0
            log(f"tune: start cost {cost:.2f} {rows}")
        es = SepCmaEs(n, popsize, st)
        lam = es.lam
        while st["gen"] < generations:
            t0 = time.perf_counter()
            z, y, x = es.ask(seed, st["gen"])
            cands = [dec(x[k]) for k in range(lam)]
            res = evaluate(cands)
            costs = [c for c, _ in res]
            for k, (c, rows) in enumerate(res):
                if c < st["best"]["cost"]:
                    st["best"] = {"cost": c, "gains": cands[k][0], "options": cands[k][1], "rows": rows,
                                  "gen": st["gen"] + 1}
            es.tell(z, y, costs, st["gen"])
            sigma = es.sigma
            st["gen"] += 1
            st["evals"] += lam
            st["wall_s"] += time.perf_counter() - t0
            st["history"].append({"gen": st["gen"], "best_cost": float(min(costs)),
                                  "median_cost": float(np.median(costs)), "sigma": sigma,
                                  "best_rows": res[int(np.argmin(costs))][1]})
            mg, mo = dec(es.m)
            st.update(**es.state(), mean_gains=mg, mean_options=mo)
            save_state(p, st)
            log(f"tune: gen {st['gen']}: best {min(costs):.2f} median {np.median(costs):.2f} sigma {sigma:.3f} "
                f"overall best {st['best']['cost']:.2f} {st['best']['rows']} ({st['wall_s']:.0f} s)")
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return st


if __name__ == "__main__":
    raise SystemExit(_main())
