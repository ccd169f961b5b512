"""A reference gait fitted to this model's feet (issue 6, Stage 1).

The pipeline's kinematics (`hil_sim.reference.ReferenceGait`, CMC q of subject01) put on the HIL plant's
model (scaled gait10dof18musc, three Hunt-Crossley spheres per foot) do not fit its feet: with the lowest
sphere on the floor, at the measured right heel strike the right heel sphere is 3.5 cm in the air and the
foot first touches at phase 0.16 (the left likewise), and the left toe dips into the floor in mid-swing
(`training.stage1_capacity`, `summary.touchdown`). A walker that tracks those angles cannot have the
measured contact events.

`fit_reference` re-solves the reference on this model, per knot of the reference's periodic spline (100 per
cycle), over pelvis height, pelvis tilt and the six leg angles (`FIT_COORDINATES`), by damped Gauss-Newton
on one joint least-squares problem over all knots:

* contact: each foot the measured vertical GRF loads (> `load_threshold_n`) has its lowest sphere at the
  floor (z = 0, world; the drivers then sink the reference by `foot_sink_m`, as for the original);
* no penetration: every sphere at or above the floor; the unloaded (swing) foot's spheres at or above a
  clearance that rises as a half sine over the swing to `clearance_m` at mid-swing;
* regularisation: each change divided by its scale (`scales`: m for pelvis_ty measured from the original's
  floor alignment, rad for the angles), and the same for the periodic second difference over knots
  (`smooth`), so that the fitted splines' qd, qdd stay smooth.

The fitted knot values become a periodic cubic spline exactly as the original's (same knots; pelvis_tx and
its mean rate unchanged), so q, qd, qdd are consistent. The inverse-dynamics moments are recomputed with
`mujoco.mj_inverse` on this model (measured GRF at its measured centre of pressure, as
`training.stage1_capacity` does): `moments="id_delta"` (default) keeps the pipeline's ID moments plus the
change mj_inverse gives between the original and the fitted kinematics; `"mj"` uses mj_inverse alone.
Both are stored divided by the model / subject mass scale, so `BalanceDriver`'s mass scaling gives the
model's moments back.

`FittedReference` is a `ReferenceGait` (every method inherited; GRF, excitations, period, heel strikes
unchanged), so `BalanceDriver(model, FittedReference...)` and `training.stage1_teacher.attach(...,
reference=...)` use it as they use the original. The metric of issue 6 stays the ORIGINAL reference;
`FitResult.report` says how far the fitted one is from it (a floor on the joint RMSE a walker that tracks
the fitted reference exactly would have) and the sphere heights at the measured events before / after.

`python -m training.reference_fit --out training/reports/stage1_reference_fit/fit.json` (a few seconds).
Units: m, rad, N, N*m; times in s of reference time (0 = right heel strike).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from hil_sim.drivers import HUMAN_ANGLE_JOINTS, CoordinateMap
from hil_sim.reference import COORDINATES, MOMENTS, PeriodicCubicSpline, ReferenceGait

#: what the fit moves (model / reference coordinate names)
FIT_COORDINATES: tuple[str, ...] = ("pelvis_ty", "pelvis_tilt", "hip_flexion_r", "knee_angle_r", "ankle_angle_r",
                                    "hip_flexion_l", "knee_angle_l", "ankle_angle_l")
_SPHERES = ("hc_r_heel", "hc_r_fore", "hc_r_toe", "hc_l_heel", "hc_l_fore", "hc_l_toe")


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Weights and thresholds of `fit_reference` (m, rad, N)."""

    load_threshold_n: float = 20.0       # a foot whose measured vertical GRF exceeds this is on the floor
    clearance_m: float = 0.01            # swing-foot clearance at mid-swing (half sine over the swing)
    contact_tol_m: float = 0.001         # contact / penetration residuals are divided by this
    #: per FIT_COORDINATES entry: the change that costs as much as contact_tol_m of contact error
    scales: tuple[float, ...] = (0.05, np.radians(2.0), np.radians(3.0), np.radians(3.0), np.radians(3.0),
                                 np.radians(3.0), np.radians(3.0), np.radians(3.0))
    #: per FIT_COORDINATES entry: the change of acceleration (m/s^2, rad/s^2; periodic second difference of
    #: the knot changes / knot spacing^2) that costs as much as contact_tol_m of contact error
    acc_scales: tuple[float, ...] = (0.5, 1.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0)
    smooth: float = 1.0                  # weight of the acceleration term
    iterations: int = 60
    moments: str = "id_delta"            # "id_delta" (pipeline ID + mj_inverse change) or "mj"

    def __post_init__(self):
        if len(self.scales) != len(FIT_COORDINATES) or not all(s > 0 and np.isfinite(s) for s in self.scales):
            raise ValueError(f"scales: {len(FIT_COORDINATES)} positive numbers ({FIT_COORDINATES}), got {self.scales!r}")
        if len(self.acc_scales) != len(FIT_COORDINATES) or not all(s > 0 and np.isfinite(s) for s in self.acc_scales):
            raise ValueError(f"acc_scales: {len(FIT_COORDINATES)} positive numbers, got {self.acc_scales!r}")
        for k in ("load_threshold_n", "contact_tol_m", "smooth"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")
        if not (np.isfinite(self.clearance_m) and self.clearance_m >= 0):
            raise ValueError(f"clearance_m must be >= 0, got {self.clearance_m!r}")
        if self.moments not in ("id_delta", "mj"):
            raise ValueError(f"moments must be 'id_delta' or 'mj', got {self.moments!r}")
        if int(self.iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations!r}")


class FittedReference(ReferenceGait):
    """`ReferenceGait` with kinematics (and ID moments) re-solved on a model: built by `fit_reference` from
    the original (`base`), knot values of the periodic coordinates (`q_knots`, (n, len(COORDINATES)),
    pelvis_tx without its mean rate, as the original's spline holds them) and of the moments (`mom_knots`,
    (n, len(MOMENTS)), on the original moment spline's knots). Everything else is the original's."""

    def __init__(self, base: ReferenceGait, q_knots: np.ndarray, mom_knots: np.ndarray):  # noqa: D107
        self.__dict__.update(copy.copy(base.__dict__))
        q_knots = np.asarray(q_knots, dtype=float)
        mom_knots = np.asarray(mom_knots, dtype=float)
        kq = base._q.knots[:-1]
        km = base._mom.knots[:-1]
        if q_knots.shape != (kq.size, len(COORDINATES)) or not np.all(np.isfinite(q_knots)):
            raise ValueError(f"q_knots: finite array of shape {(kq.size, len(COORDINATES))}, got {q_knots.shape}")
        if mom_knots.shape != (km.size, len(MOMENTS)) or not np.all(np.isfinite(mom_knots)):
            raise ValueError(f"mom_knots: finite array of shape {(km.size, len(MOMENTS))}, got {mom_knots.shape}")
        self._q = PeriodicCubicSpline(kq, q_knots, base.period)
        self._mom = PeriodicCubicSpline(km, mom_knots, base.period)
        self.original = base


@dataclasses.dataclass
class FitResult:
    reference: FittedReference
    delta: np.ndarray              # (n_knots, len(FIT_COORDINATES)) change at the knots (pelvis_ty: from the
    #                                original put on the floor, lowest sphere at z = 0 at each knot)
    report: dict[str, Any]


class _Kin:
    """Sphere bottoms (world z, m) of the model at reference coordinates (reference order)."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)
        self.coords = CoordinateMap(model)
        self.geoms = np.array([model.geom(n).id for n in _SPHERES])
        self.radii = model.geom_size[self.geoms, 0].copy()
        self.fit_idx = np.array([COORDINATES.index(n) for n in FIT_COORDINATES])
        self._orth = self._orthosis_addresses(model)

    @staticmethod
    def _orthosis_addresses(model):
        try:
            return (model.joint("orthosis_joint").qposadr[0], model.joint("ankle_angle_r").qposadr[0])
        except KeyError:
            return None

    def place(self, q_ref: np.ndarray) -> None:
        d = self.data
        d.qpos[:] = self.model.qpos0
        d.qvel[:] = 0.0
        self.coords.set_state(d, q_ref[self.coords.ref_index], np.zeros(len(self.coords.names)))
        if self._orth is not None:
            d.qpos[self._orth[0]] = d.qpos[self._orth[1]]
        mujoco.mj_kinematics(self.model, d)

    def spheres(self, q_ref: np.ndarray) -> np.ndarray:
        self.place(q_ref)
        return self.data.geom_xpos[self.geoms, 2] - self.radii


def _second_difference(n: int) -> np.ndarray:
    d = np.zeros((n, n))
    for i in range(n):
        d[i, (i - 1) % n] += 1.0
        d[i, i] -= 2.0
        d[i, (i + 1) % n] += 1.0
    return d


def _swing_clearance(loaded: np.ndarray, clearance: float) -> np.ndarray:
    """(n,) clearance per knot for one foot: a half sine over each unloaded (periodic) interval."""
    n = loaded.size
    out = np.zeros(n)
    if loaded.all() or not loaded.any():
        return out
    start = int(np.flatnonzero(~loaded & np.roll(loaded, 1))[0])        # first unloaded knot after a loaded one
    idx = (np.arange(n) + start) % n
    length = int(np.argmax(loaded[idx]))
    for j in range(length):
        out[idx[j]] = clearance * np.sin(np.pi * (j + 1) / (length + 1))
    return out


def _contact_rows(z: np.ndarray, loaded: np.ndarray, clear: np.ndarray) -> list[tuple[int, float]]:
    """Active contact residuals of one knot: (sphere index, target height) pairs (equality for the lowest
    sphere of a loaded foot, active lower bounds elsewhere)."""
    rows = []
    for side in (0, 1):
        sl = slice(3 * side, 3 * side + 3)
        zs = z[sl]
        lo = 0.0 if loaded[side] else clear[side]
        if loaded[side]:
            k = int(np.argmin(zs))
            rows.append((3 * side + k, 0.0))
            rows += [(3 * side + j, 0.0) for j in range(3) if j != k and zs[j] < 0.0]
        else:
            rows += [(3 * side + j, lo) for j in range(3) if zs[j] < lo]
    return rows


def _knot_states(ref: ReferenceGait) -> tuple[np.ndarray, np.ndarray]:
    """(knot times (n,), periodic knot values (n, len(COORDINATES))) of the reference's q spline."""
    return ref._q.knots[:-1].copy(), ref._q._y[:-1].copy()


def fit_reference(model: mujoco.MjModel, ref: ReferenceGait | None = None, options: FitOptions = FitOptions(),
                  log=None) -> FitResult:
    """Fit the reference to `model`'s foot spheres and floor (see the module doc); returns the fitted
    reference, the knot changes and a report (sphere heights before / after, joint changes, RMSE floor)."""
    ref = ref if ref is not None else ReferenceGait()
    o = options
    kin = _Kin(model)
    tk, qk0 = _knot_states(ref)
    n, m = tk.size, len(FIT_COORDINATES)
    rate = ref._rate
    # lab-frame knot states (pelvis_tx with its rate) and measured loads at the knots
    lab = qk0 + rate[None, :] * tk[:, None]
    grf_v = np.array([[ref.grf(t)[s][1] for s in (0, 1)] for t in tk])
    loaded = grf_v > o.load_threshold_n
    clear = np.column_stack([_swing_clearance(loaded[:, s], o.clearance_m) for s in (0, 1)])
    # floor alignment of the original (lowest sphere at z = 0 every knot): the pelvis_ty origin of the fit
    z0 = np.array([kin.spheres(q) for q in lab])
    base_ty = -z0.min(axis=1)
    scales = np.asarray(o.scales)
    d2 = _second_difference(n)
    # linear parts: regularisation and smoothness (per coordinate, on the scaled change)
    reg_h = np.eye(n * m)
    h_knot = float(tk[1] - tk[0])
    dd = np.kron(d2, np.diag(scales / np.asarray(o.acc_scales))) * (o.smooth / h_knot ** 2)
    # unknowns: scaled changes (delta / scale), knot-major; pelvis_ty's is the whole offset from the lab
    # height, regularised towards the constant (median) floor alignment, started at the per-knot one
    ty0 = float(np.median(base_ty))
    x0 = np.zeros(n * m)
    x0[0::m] = ty0 / scales[0]
    x = np.zeros(n * m)
    x[0::m] = base_ty / scales[0]

    def states(xv):
        qs = lab.copy()
        qs[:, kin.fit_idx] += xv.reshape(n, m) * scales
        return qs

    def evaluate(xv):
        qs = states(xv)
        zs = np.array([kin.spheres(q) for q in qs])
        rows = [_contact_rows(zs[i], loaded[i], clear[i]) for i in range(n)]
        rc = np.array([(zs[i, s] - tgt) / o.contact_tol_m for i in range(n) for s, tgt in rows[i]])
        cost = float(np.sum((xv - x0) ** 2) + np.sum((dd @ xv) ** 2) + np.sum(rc ** 2))
        return cost, qs, zs, rows, rc

    def contact_jacobian(qs, zs, rows):
        jr = []
        h = 1e-6
        dz = np.zeros((n, m, 6))
        for j in range(m):
            for i in range(n):
                qp = qs[i].copy()
                qp[kin.fit_idx[j]] += h * scales[j]
                dz[i, j] = (kin.spheres(qp) - zs[i]) / h
        for i in range(n):
            for s, _tgt in rows[i]:
                row = np.zeros(n * m)
                row[i * m:(i + 1) * m] = dz[i, :, s] / o.contact_tol_m
                jr.append(row)
        return np.array(jr).reshape(-1, n * m)

    cost, qs, zs, rows, rc = evaluate(x)
    start_cost = cost
    lam = 1e-3
    hist = []
    for it in range(int(o.iterations)):
        jc = contact_jacobian(qs, zs, rows)
        jtj = reg_h + dd.T @ dd + jc.T @ jc
        grad = (x - x0) + dd.T @ (dd @ x) + jc.T @ rc
        improved = False
        for _ in range(12):
            step = np.linalg.solve(jtj + lam * np.eye(n * m), -grad)
            c_new, *rest = evaluate(x + step)
            if c_new < cost:
                x = x + step
                cost, qs, zs, rows, rc = c_new, *rest
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 10.0
        hist.append(cost)
        if log:
            log(f"fit: iteration {it + 1}: cost {cost:.4g} (lambda {lam:.1e})")
        if not improved or (len(hist) > 2 and hist[-2] - hist[-1] < 1e-6 * max(1.0, hist[-1])):
            break
    # fitted knot values in the spline's periodic form (pelvis_tx unchanged, without its rate)
    qk = qk0.copy()
    qk[:, kin.fit_idx] += x.reshape(n, m) * scales
    delta = x.reshape(n, m) * scales
    delta[:, 0] -= base_ty                               # pelvis_ty: change from the per-knot floor alignment
    tmp = FittedReference(ref, qk, ref._mom._y[:-1])
    mom_knots = _moments(model, ref, tmp, o.moments)
    fitted = FittedReference(ref, qk, mom_knots)
    report = _report(kin, ref, fitted, delta, base_ty, loaded, o, start_cost, cost, len(hist))
    return FitResult(reference=fitted, delta=delta, report=report)


# ----------------------------------------------------------------------------- inverse dynamics
def _id_moments_at(model: mujoco.MjModel, data: mujoco.MjData, coords: CoordinateMap, q: np.ndarray, qd: np.ndarray,
                   qdd: np.ndarray, cop_rows: np.ndarray, points: list | None = None) -> tuple[np.ndarray, list]:
    """(joint moments in MOMENTS order, N*m; application points) from mj_inverse at (q, qd, qdd) (reference
    order, lab frame) with the measured GRF rows (fx, fy, px per foot, lab) applied at the floor under the
    CoP, or, with `points` (per foot: (calcn body-frame point) or None), at that point of the foot (moved with
    the foot). Returned points: per loaded foot the application point in its calcn frame."""
    data.qpos[:] = model.qpos0
    data.qvel[:] = 0.0
    data.qacc[:] = 0.0
    ri = coords.ref_index
    coords.set_state(data, q[ri], qd[ri], qdd[ri])
    try:
        oq, aq = model.joint("orthosis_joint").qposadr[0], model.joint("ankle_angle_r").qposadr[0]
        ov, av = model.joint("orthosis_joint").dofadr[0], model.joint("ankle_angle_r").dofadr[0]
        data.qpos[oq], data.qvel[ov], data.qacc[ov] = data.qpos[aq], data.qvel[av], data.qacc[av]
    except KeyError:
        pass
    data.xfrc_applied[:] = 0.0
    data.qfrc_applied[:] = 0.0
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    ext = np.zeros(model.nv)
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    local = [None, None]
    for side, body in enumerate(("calcn_r", "calcn_l")):
        fx, fy, px = cop_rows[side]
        if fy <= 1.0:
            continue
        b = model.body(body).id
        rot = data.xmat[b].reshape(3, 3)
        if points is not None and points[side] is not None:
            pt = data.xpos[b] + rot @ points[side]
        else:
            pt = np.array([px, 0.0, 0.0])
        local[side] = rot.T @ (pt - data.xpos[b])
        mujoco.mj_jac(model, data, jp, jr, pt, b)
        ext += jp.T @ np.array([fx, 0.0, fy])
    mujoco.mj_inverse(model, data)
    tau = data.qfrc_inverse - ext
    tau_ind = coords.jacobian(data).T @ tau
    return np.array([tau_ind[coords.index(j)] for j in MOMENTS]), local


def _moments(model: mujoco.MjModel, ref: ReferenceGait, fitted: ReferenceGait, mode: str) -> np.ndarray:
    """Moment knots (MOMENTS order, divided by the model / subject mass scale) on ref._mom's knots. "mj":
    mj_inverse on the fitted kinematics, GRF at the measured CoP (lab); "id_delta": the pipeline's ID plus
    the change mj_inverse gives from the original to the fitted kinematics with the GRF applied at the same
    point of the foot (the CoP moves with the foot)."""
    from training.stage1_capacity import _cop_rows

    cop = _cop_rows(ref)
    data = mujoco.MjData(model)
    coords = CoordinateMap(model)
    tk = ref._mom.knots[:-1]
    scale = float(model.body_subtreemass[0]) * 9.81 / float(ref.body_weight_n)
    out = ref._mom._y[:-1].copy()
    for i, t in enumerate(tk):
        rows = cop(float(t))
        if mode == "mj":
            mf, _ = _id_moments_at(model, data, coords, fitted.q(t), fitted.qd(t), fitted.qdd(t), rows)
            out[i] = mf / scale
        else:
            mo, local = _id_moments_at(model, data, coords, ref.q(t), ref.qd(t), ref.qdd(t), rows)
            mf, _ = _id_moments_at(model, data, coords, fitted.q(t), fitted.qd(t), fitted.qdd(t), rows, local)
            out[i] = out[i] + (mf - mo) / scale
    return out


# ----------------------------------------------------------------------------- report
def _events(loaded: np.ndarray) -> dict[str, list[int]]:
    out = {}
    for side, name in enumerate(("right", "left")):
        ld = loaded[:, side]
        out[f"{name}_strike"] = [int(i) for i in np.flatnonzero(ld & ~np.roll(ld, 1))]
        out[f"{name}_toe_off"] = [int(i) for i in np.flatnonzero(~ld & np.roll(ld, 1))]
    return out


def angle_rmse_deg(a: ReferenceGait, b: ReferenceGait, samples: int = 400) -> dict[str, float]:
    """Per HUMAN_ANGLE_JOINTS: RMSE (deg) between two references over one cycle, and their mean ('mean')."""
    ts = np.arange(samples) * a.period / samples
    idx = [COORDINATES.index(j) for j in HUMAN_ANGLE_JOINTS]
    qa = np.array([a.q(t)[idx] for t in ts])
    qb = np.array([b.q(t)[idx] for t in ts])
    rm = np.degrees(np.sqrt(np.mean((qa - qb) ** 2, axis=0)))
    return {j: float(v) for j, v in zip(HUMAN_ANGLE_JOINTS, rm, strict=True)} | {"mean": float(np.mean(rm))}


def _report(kin, ref, fitted, delta, base_ty, loaded, o, start_cost, cost, iterations) -> dict[str, Any]:
    tk, _ = _knot_states(ref)
    n = tk.size
    ity = COORDINATES.index("pelvis_ty")

    def heights(r, extra_ty):
        qs = np.array([r.q(t) for t in tk])
        qs[:, ity] += extra_ty
        return np.array([kin.spheres(q) for q in qs])
    z_before = heights(ref, base_ty)                     # original, lowest sphere on the floor
    z_after = heights(fitted, 0.0)
    ev = _events(loaded)

    def at(z, i):
        return {name: round(float(100 * z[i, k]), 2) for k, name in enumerate(_SPHERES)}
    events = {}
    for key, idx in ev.items():
        for i in idx:
            events[f"{key}@{tk[i] / ref.period:.2f}"] = {"before_cm": at(z_before, i), "after_cm": at(z_after, i)}

    def first_touch(z, side, strike):
        for k in range(n):
            i = (strike + k) % n
            if z[i, 3 * side:3 * side + 3].min() <= 1e-3:
                return round(float(tk[i] / ref.period), 3)
        return None
    touch = {}
    for side, name in enumerate(("right", "left")):
        s = ev[f"{name}_strike"][0]
        touch[name] = {"measured_strike_phase": round(float(tk[s] / ref.period), 3),
                       "touchdown_phase_before": first_touch(z_before, side, s),
                       "touchdown_phase_after": first_touch(z_after, side, s)}

    def loaded_err(z):
        e = [z[i, 3 * s:3 * s + 3].min() for i in range(n) for s in (0, 1) if loaded[i, s]]
        return {"max_abs_cm": round(100 * float(np.max(np.abs(e))), 3), "rms_cm": round(100 * float(np.sqrt(np.mean(np.square(e)))), 3)}

    def swing_min(z):
        return {name: round(100 * float(z[~loaded[:, s], 3 * s:3 * s + 3].min()), 2)
                for s, name in enumerate(("right", "left"))}
    dq = {c: {"max_abs_deg" if c != "pelvis_ty" else "max_abs_cm": round(float(np.max(np.abs(delta[:, k]))) *
                                                                         (100.0 if c == "pelvis_ty" else 180 / np.pi), 2),
              "rms_deg" if c != "pelvis_ty" else "rms_cm": round(float(np.sqrt(np.mean(delta[:, k] ** 2))) *
                                                               (100.0 if c == "pelvis_ty" else 180 / np.pi), 2)}
          for k, c in enumerate(FIT_COORDINATES)}
    ts = np.linspace(0, ref.period, 400, endpoint=False)
    mi = [MOMENTS.index(j) for j in MOMENTS]
    m_o = np.array([ref.at(t).moments[mi] for t in ts])
    m_f = np.array([fitted.at(t).moments[mi] for t in ts])
    qdd_o = np.array([ref.qdd(t)[kin.fit_idx] for t in ts])
    qdd_f = np.array([fitted.qdd(t)[kin.fit_idx] for t in ts])
    return {
        "options": dataclasses.asdict(o), "knots": n, "iterations": iterations,
        "cost_start": round(start_cost, 3), "cost_end": round(cost, 3),
        "rmse_fitted_vs_original_deg": {k: round(v, 3) for k, v in angle_rmse_deg(fitted, ref).items()},
        "change_at_knots": dq,
        "loaded_foot_lowest_sphere": {"before": loaded_err(z_before), "after": loaded_err(z_after)},
        "swing_min_height_cm": {"before": swing_min(z_before), "after": swing_min(z_after)},
        "touchdown": touch,
        "events": events,
        "moments_change_nm_subject_scale": {j: round(float(np.sqrt(np.mean((m_f[:, k] - m_o[:, k]) ** 2))), 2)
                                            for k, j in enumerate(MOMENTS)},
        "qdd_abs_max_rad_s2": {"original": [round(float(v), 1) for v in np.abs(qdd_o).max(axis=0)],
                               "fitted": [round(float(v), 1) for v in np.abs(qdd_f).max(axis=0)],
                               "order": list(FIT_COORDINATES)},
        "sphere_heights_cm": {"phase": [round(float(t / ref.period), 3) for t in tk],
                              "before": np.round(100 * z_before, 2).tolist(), "after": np.round(100 * z_after, 2).tolist(),
                              "order": list(_SPHERES)},
    }


def fit_options_from(spec: str | dict | None) -> FitOptions:
    """FitOptions from a dict (YAML) or a string 'default' / 'field=value;field=value' (CLI); an unknown
    field is a ValueError naming it."""
    if spec is None or spec == "default" or spec == {}:
        return FitOptions()
    if isinstance(spec, str):
        raw = {}
        for it in spec.split(";"):
            k, sep, v = it.partition("=")
            if not sep:
                raise ValueError(f"fit options: 'field=value' pairs separated by ';', got {it!r}")
            raw[k.strip()] = v.strip()
    else:
        raw = dict(spec)
    fields = {f.name for f in dataclasses.fields(FitOptions)}
    kw: dict[str, Any] = {}
    for k, v in raw.items():
        if k not in fields:
            raise ValueError(f"fit options: unknown field {k!r}; known: {sorted(fields)}")
        try:
            if k == "moments":
                kw[k] = str(v)
            elif k in ("scales", "acc_scales"):
                kw[k] = tuple(float(x) for x in (v.split(",") if isinstance(v, str) else v))
            elif k == "iterations":
                kw[k] = int(v)
            else:
                kw[k] = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"fit options: {k} = {v!r} is not a valid value") from None
    return FitOptions(**kw)


def plot_fit(res: FitResult, ref: ReferenceGait, out_png: str | Path) -> None:
    """Sphere heights (lowest per foot) and the fitted vs original leg angles over the cycle, with the measured
    vertical GRF, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rep = res.report
    ph = np.array(rep["sphere_heights_cm"]["phase"])
    zb, za = np.array(rep["sphere_heights_cm"]["before"]), np.array(rep["sphere_heights_cm"]["after"])
    fig, ax = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for side, (name, col) in enumerate((("right", "C0"), ("left", "C1"))):
        sl = slice(3 * side, 3 * side + 3)
        ax[0].plot(ph, zb[:, sl].min(axis=1), "--", color=col, label=f"{name}, original")
        ax[0].plot(ph, za[:, sl].min(axis=1), "-", color=col, label=f"{name}, fitted")
        g = np.array([ref.grf(p * ref.period)[side][1] for p in ph]) / ref.body_weight_n
        ax[1].plot(ph, g, color=col, label=f"{name} measured vGRF (BW)")
    ax[0].axhline(0.0, color="k", lw=0.5)
    ax[0].set_ylabel("lowest sphere (cm)")
    ax[0].legend(fontsize=7)
    ax[1].set_ylabel("vGRF (BW)")
    ax[1].legend(fontsize=7)
    ts = ph * ref.period
    for c, col in (("hip_flexion_r", "C0"), ("knee_angle_r", "C2"), ("ankle_angle_r", "C3"), ("pelvis_tilt", "C4")):
        i = COORDINATES.index(c)
        ax[2].plot(ph, np.degrees([ref.q(t)[i] for t in ts]), "--", color=col)
        ax[2].plot(ph, np.degrees([res.reference.q(t)[i] for t in ts]), "-", color=col, label=c)
    ax[2].set_ylabel("angle (deg; -- original)")
    ax[2].set_xlabel("gait phase (0 = right heel strike)")
    ax[2].legend(fontsize=7)
    ax[0].set_title(f"reference fitted to the model's feet: {rep['rmse_fitted_vs_original_deg']['mean']:.2f} deg "
                    "from the original")
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


def stage1_model(config: str = "training/configs/stage1_bc_balance.yaml") -> mujoco.MjModel:
    """The Stage 1 env's plant model (as `PlantStage1Env` builds it from the config's env)."""
    from training.config import load_config
    from training.envs_plant import PlantStage1Env

    return PlantStage1Env(load_config(config).env).model


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.reference_fit", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="training/configs/stage1_bc_balance.yaml")
    ap.add_argument("--out", default=None, help="report JSON")
    ap.add_argument("--set", nargs="*", default=[], help="FitOptions field=value")
    ap.add_argument("--plot", default=None, help="PNG of sphere heights and angles before / after")
    a = ap.parse_args(argv)
    ref = ReferenceGait()
    res = fit_reference(stage1_model(a.config), ref, options=fit_options_from(";".join(a.set) or None), log=print)
    if a.plot:
        plot_fit(res, ref, a.plot)
    rep = res.report
    short = {k: v for k, v in rep.items() if k not in ("sphere_heights_cm", "events")}
    print(json.dumps(short, indent=1))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
