"""Kinematic moving path points: the reduced human model of `MujocoPlant(path_points="kinematic")` (the default).

The MyoConverter conversion models OpenSim's moving muscle path points (quadriceps over the knee, the
gastrocnemius' femoral point, psoas over the hip) as 24 massless (5e-7 kg) bodies, each on up to three
slide joints held on a polynomial of the knee or hip angle by a joint equality: 38 DOF and 28
equalities for 9 anatomical DOF, about half of MuJoCo's per-step cost. `reduced_model` deletes those
slide joints and their equalities (the knee translations stay joints); `PathPointMap` then does their
work kinematically each physics step:

* `pre` (before mj_step1): each path-point body's `body_pos` = its compiled position + sum over its
  slides of (slide axis in the parent frame) * (P(q - q0) - slide qpos0), P the equality polynomial of
  the driving joint angle q (MuJoCo's convention: both joints relative to qpos0). Site positions, hence
  muscle lengths, are those of the full model with its equalities exactly satisfied.
* `post` (after mj_step1): the moment-arm term of the moving point, dL/dx_p . (R_b a_k) * P'(q), added
  to the muscle's `actuator_moment` entry of the driving joint (dL/dx_p = sum of the unit vectors from
  the path neighbours to the point: the paths are straight site-to-site polylines), and the same term
  times qdot to `actuator_velocity`. Muscle forces, their generalized forces and the implicit
  derivatives then match the full model with hard, massless couplings.

Checked against the full model at random poses and velocities (lengths, effective moment arms and
velocities equal to ~1e-15, `tests/test_physics_path_points.py`); dynamically the reduced model
differs from the full one only by the path-point bodies' mass and armature and by the softness of the
equality constraints. The C step loop (`hil_sim.plant_kernel`) runs the same arithmetic; this module's
`pre`/`post` are the Python loop's (bitwise the same).
Frames: MuJoCo world; body-local axes as compiled. Units SI.
"""

from __future__ import annotations

import math
import weakref

import mujoco
import numpy as np

from hil_sim.model import MUSCLES, ModelVariant, build_model, build_spec


def _is_path_point_body(name: str) -> bool:
    return "-P" in name


#: reduced model -> its PathPointMap (every model `reduced_model` built; see `path_point_map`)
_MAPS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def has_path_point_joints(model: mujoco.MjModel) -> bool:
    """True for the conversion's full model (path points on slide joints), False for a reduced one."""
    return any(_is_path_point_body(model.body(int(model.jnt_bodyid[j])).name) for j in range(model.njnt))


def is_reduced(model: mujoco.MjModel) -> bool:
    """True when `model` has moving path-point bodies but not their slide joints (`reduced_model`)."""
    bodies = [b for b in range(model.nbody) if _is_path_point_body(model.body(b).name)]
    return bool(bodies) and not has_path_point_joints(model)


def path_point_map(model: mujoco.MjModel) -> PathPointMap | None:
    """The `PathPointMap` of a model built by `reduced_model` (None for a model with its path-point
    joints: nothing to move). Drivers that run their own forward dynamics on the plant's model (or
    on an internal copy built with `reduced_model`) call its `pre` / `post` like the plant does.
    Raises ValueError for a reduced model `reduced_model` did not build (its map is unknown)."""
    pp = _MAPS.get(model)
    if pp is not None:
        return pp
    if is_reduced(model):
        raise ValueError("this model has moving path-point bodies without their slide joints but was not built "
                         "by hil_sim.path_points.reduced_model; build it there (or pass its PathPointMap)")
    return None


def forward_with_path_points(model: mujoco.MjModel, data: mujoco.MjData, pp: PathPointMap | None,
                             compiled=None) -> None:
    """`mj_forward` with the moving path points moved and their moment-arm terms added (what the plant's
    `mj_step1` + `PathPointMap.post` give): position, velocity, the terms, then actuation, acceleration
    and constraints (`mj_forwardSkip` from the velocity stage). Plain `mj_forward` when `pp` is None.
    After it, `mj_forwardSkip(model, data, mjSTAGE_VEL, ...)` keeps the terms (they live in the
    position/velocity-stage outputs it does not recompute). `compiled`: a
    `hil_sim.plant_kernel.PathPointPass` of `pp` bound to this model and data (the same arithmetic in C)."""
    if pp is None:
        mujoco.mj_forward(model, data)
        return
    if compiled is not None:
        compiled.pre()
    else:
        pp.pre(model, data)
    mujoco.mj_fwdPosition(model, data)
    mujoco.mj_fwdVelocity(model, data)
    if compiled is not None:
        compiled.post()
    else:
        pp.post(model, data)
    mujoco.mj_forwardSkip(model, data, mujoco.mjtStage.mjSTAGE_VEL, 1)


def reduced_model(variant: ModelVariant, spec_edit=None) -> tuple[mujoco.MjModel, PathPointMap]:
    """The variant's model without the path-point slide joints, and the map that moves them.

    `spec_edit(spec)`: optional edit of the `mujoco.MjSpec` before it is compiled (e.g. a driver's
    internal model with MuJoCo contacts); it must keep the bodies, joints and muscles."""
    full = build_model(variant)
    spec = build_spec(variant)
    for name in MUSCLES:              # build_model's scaled lengthranges (the slides are gone below)
        spec.actuator(name).lengthrange = full.actuator_lengthrange[full.actuator(name).id].copy()
    removed = []
    for eq in list(spec.equalities):
        if eq.type != mujoco.mjtEq.mjEQ_JOINT:
            continue
        j1 = spec.joint(eq.name1)
        if _is_path_point_body(j1.parent.name):
            removed.append((j1.name, eq.name2))
            spec.delete(eq)
    for name, _ in removed:
        spec.delete(spec.joint(name))
    if spec_edit is not None:
        spec_edit(spec)
    model = spec.compile()
    model.actuator_lengthrange[:] = full.actuator_lengthrange[: model.nu]
    pp = PathPointMap(model, full, removed)
    _MAPS[model] = pp
    return model, pp


def physics_reduced_model(variant: ModelVariant) -> tuple[mujoco.MjModel, PathPointMap]:
    """`reduced_model(variant)` without the drawn-only geoms and meshes (`hil_sim.model.physics_only_edit`):
    the same dynamics (checked bitwise, `hil_sim.model.check_same_physics`), cheaper kinematics."""
    from hil_sim.model import check_same_physics, physics_only_edit

    full, _ = reduced_model(variant)
    model, pp = reduced_model(variant, spec_edit=physics_only_edit(full))
    check_same_physics(full, model)
    return model, pp


class PathPointMap:
    """Per-step kinematic update of the removed path-point slides (see module docstring).

    Arrays (for the C loop): slides `slide_body`, `slide_qadr`, `slide_dadr` (driving joint), `slide_axis_parent`
    (3, the slide axis in the parent frame), `slide_axis_body` (3, body frame), `slide_coef` (5),
    `slide_q0` (slide qpos0), `slide_q20` (driving joint qpos0); bodies `body`, `body_pos0` (3),
    `body_slide_start/count`; terms (one per muscle and moving site) `term_act`, `term_site`, `term_prev`,
    `term_next` (-1 = none), `term_body`, `term_gear`.
    """

    def __init__(self, model: mujoco.MjModel, full: mujoco.MjModel, removed: list[tuple[str, str]]):
        rows = []
        for jname, j2name in removed:
            fj = full.joint(jname)
            eq = next(i for i in range(full.neq) if full.eq_obj1id[i] == fj.id)
            b = model.body(full.body(fj.bodyid[0]).name).id
            j2 = model.joint(j2name)
            ax_par = np.zeros(3)
            mujoco.mju_rotVecQuat(ax_par, full.jnt_axis[fj.id], model.body_quat[b])
            rows.append((b, int(j2.qposadr[0]), int(j2.dofadr[0]), ax_par, full.jnt_axis[fj.id].copy(),
                         full.eq_data[eq, :5].copy(), float(full.qpos0[fj.qposadr[0]]),
                         float(model.qpos0[j2.qposadr[0]])))
        rows.sort(key=lambda r: r[0])
        i32 = lambda x: np.ascontiguousarray(x, dtype=np.int32)  # noqa: E731
        self.slide_body = i32([r[0] for r in rows])
        self.slide_qadr = i32([r[1] for r in rows])
        self.slide_dadr = i32([r[2] for r in rows])
        self.slide_axis_parent = np.ascontiguousarray([r[3] for r in rows], dtype=float)
        self.slide_axis_body = np.ascontiguousarray([r[4] for r in rows], dtype=float)
        self.slide_coef = np.ascontiguousarray([r[5] for r in rows], dtype=float)
        self.slide_q0 = np.ascontiguousarray([r[6] for r in rows], dtype=float)
        self.slide_q20 = np.ascontiguousarray([r[7] for r in rows], dtype=float)
        bodies = sorted(set(self.slide_body.tolist()))
        self.body = i32(bodies)
        self.body_pos0 = np.ascontiguousarray(model.body_pos[bodies], dtype=float)
        self.body_slide_start = i32([int(np.flatnonzero(self.slide_body == b)[0]) for b in bodies])
        self.body_slide_count = i32([int((self.slide_body == b).sum()) for b in bodies])
        terms = []
        for name in MUSCLES:
            a = model.actuator(name).id
            if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_TENDON:
                continue
            t = model.actuator_trnid[a, 0]
            adr, num = model.tendon_adr[t], model.tendon_num[t]
            if not all(model.wrap_type[i] == mujoco.mjtWrap.mjWRAP_SITE for i in range(adr, adr + num)):
                raise ValueError(f"{name}: kinematic path points need a straight site path (no wrapping)")
            sites = [int(model.wrap_objid[i]) for i in range(adr, adr + num)]
            for k, s in enumerate(sites):
                b = int(model.site_bodyid[s])
                if b in bodies:
                    terms.append((a, s, sites[k - 1] if k > 0 else -1, sites[k + 1] if k + 1 < num else -1,
                                  bodies.index(b), float(model.actuator_gear[a, 0])))
        self.term_act = i32([t[0] for t in terms])
        self.term_site = i32([t[1] for t in terms])
        self.term_prev = i32([t[2] for t in terms])
        self.term_next = i32([t[3] for t in terms])
        self.term_body = i32([t[4] for t in terms])          # index into `body`
        self.term_gear = np.ascontiguousarray([t[5] for t in terms], dtype=float)
        self._slides = [tuple(float(v) for v in (*r[3], *r[4], *r[5], r[6], r[7])) + (r[0], r[1], r[2]) for r in rows]
        self.n_slides, self.n_bodies, self.n_terms = len(rows), len(bodies), len(terms)

    def pre(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """Path-point body positions for the current qpos (call before mj_step1 / mj_kinematics)."""
        bp = m.body_pos
        for k, b in enumerate(self.body.tolist()):
            p0 = self.body_pos0[k]
            bp[b, 0], bp[b, 1], bp[b, 2] = float(p0[0]), float(p0[1]), float(p0[2])
        q = d.qpos
        for (px, py, pz, _bx, _by, _bz, c0, c1, c2, c3, c4, q0, q20, b, qadr, _dadr) in self._slides:
            x = float(q[qadr]) - q20
            disp = (c0 + x * (c1 + x * (c2 + x * (c3 + x * c4)))) - q0
            bp[b, 0] = float(bp[b, 0]) + px * disp
            bp[b, 1] = float(bp[b, 1]) + py * disp
            bp[b, 2] = float(bp[b, 2]) + pz * disp

    def post(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """Add the moving points' moment-arm terms to actuator_moment / actuator_velocity (after mj_step1)."""
        sx, xm, q, qd = d.site_xpos, d.xmat, d.qpos, d.qvel
        mom, vel = d.actuator_moment, d.actuator_velocity
        body = self.body.tolist()
        starts, counts = self.body_slide_start.tolist(), self.body_slide_count.tolist()
        for a, s, sp, sn, kb, gear in zip(self.term_act.tolist(), self.term_site.tolist(), self.term_prev.tolist(),
                                          self.term_next.tolist(), self.term_body.tolist(), self.term_gear.tolist()):
            x0, x1, x2 = (float(v) for v in sx[s])
            gx = gy = gz = 0.0
            for nb in (sp, sn):
                if nb >= 0:
                    vx, vy, vz = x0 - float(sx[nb, 0]), x1 - float(sx[nb, 1]), x2 - float(sx[nb, 2])
                    n = math.sqrt(vx * vx + vy * vy + vz * vz)
                    gx, gy, gz = gx + vx / n, gy + vy / n, gz + vz / n
            r = [float(v) for v in xm[body[kb]]]
            adr, nnz = int(d.moment_rowadr[a]), int(d.moment_rownnz[a])
            cols = d.moment_colind[adr:adr + nnz].tolist()
            for k in range(starts[kb], starts[kb] + counts[kb]):
                (_px, _py, _pz, bx, by, bz, _c0, c1, c2, c3, c4, _q0, q20, _b, qadr, dadr) = self._slides[k]
                awx = r[0] * bx + r[1] * by + r[2] * bz
                awy = r[3] * bx + r[4] * by + r[5] * bz
                awz = r[6] * bx + r[7] * by + r[8] * bz
                xx = float(q[qadr]) - q20
                dp = c1 + xx * (2.0 * c2 + xx * (3.0 * c3 + xx * 4.0 * c4))
                dm = gear * (gx * awx + gy * awy + gz * awz) * dp
                try:
                    j = adr + cols.index(dadr)
                except ValueError:
                    raise RuntimeError(f"actuator {a}: no moment entry for dof {dadr}") from None
                mom[j] = float(mom[j]) + dm
                vel[a] = float(vel[a]) + dm * float(qd[dadr])
