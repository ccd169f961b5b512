"""Compiled per-step contact forces of `hil_sim.physics_plant.MujocoPlant`: one C call per physics step.

The same arithmetic as `MujocoPlant._apply_foot_contact` (Hunt-Crossley feet: Hertz force into
`xfrc_applied`, dissipation and friction slopes into the `hc_normal_*` / `hc_friction_*` damper
actuators, contact-point sites moved) and `MujocoPlant._apply_cuff_contact` (EFM cuff through
`hil_sim.efm`'s own C kernel, compiled into the same library), reading and writing MuJoCo's arrays in
place through their addresses. Python's share of a physics step drops from ~30 us to ~2 us.

Built once with the system C compiler into the EFM kernel cache (`AFO_EFM_CACHE`); when no compiler
is available, or `AFO_PLANT_KERNEL=python`, the plant keeps its Python path (identical results; the
tests compare the two).
"""

from __future__ import annotations

import ctypes
import os
import subprocess

import numpy as np

from device.cbuild import build_library
from hil_sim import efm

#: Fields of the C `balance_args` (the compiled BalanceDriver, `hil_sim.muscle_solver.BalanceLoop`), by C
#: type: "f" function pointer / "v" void*, "d" double*, "i" int*, "I" int, "D" double. The C struct and the
#: ctypes structure are both generated from this list, so they cannot drift apart.
_BAL_FIELDS: tuple[tuple[str, str], ...] = tuple(
    [(n, "v") for n in ("subtree_vel", "m", "d")]
    + [(n, "d") for n in (
        "qpos", "qvel", "xfrc", "subtree_com", "xanchor", "subtree_linvel", "act", "act_len", "act_vel", "moment",
        "qfrc_applied", "ctrl", "q_tab", "qd_tab", "mom", "dref", "vref", "phase", "kp", "kd", "kp_res", "kd_res",
        "lr", "acc0m", "prm", "cx0", "coef", "dyn", "last_torque", "last_reserve", "last_residual",
        "last_activation", "last_unmet", "applied", "applied_new", "qref", "qdref", "tau", "ln", "vel", "actv", "lo",
        "hi", "tpa", "passive", "rowbuf", "gain", "bias", "d1", "a_rows", "b_rows", "blo", "bhi", "x0", "x", "work",
        "scratch", "u", "pstate", "wstate")]
    + [(n, "i") for n in ("rowadr", "rownnz", "colind", "qadr", "dadr", "mus", "legs", "pel", "leg_dofs",
                          "pel_dofs", "foot_body", "cda", "ccol", "cqb")]
    + [(n, "I") for n in ("n_ind", "nv", "nm", "ctrl0", "tilt", "tx", "hip_r", "hip_l", "pelvis_body", "ankle_r",
                          "ankle_l", "n_tab", "stride", "nc", "iterations", "double_stance_share", "torso_additive",
                          "swing_hip_world", "knee_scaled", "stance", "swing_lifted", "strikes", "fast",
                          "solver_count", "lam_every")]
    + [(n, "D") for n in ("bw", "period", "kp_swing_hip", "kd_swing_hip", "kp_torso", "kd_torso", "c_d", "c_v",
                          "feedforward", "max_torque", "reserve_limit", "residual_scale", "lead_s", "torso_lean",
                          "stance_knee_scale", "ground_speed", "touchdown_bw", "liftoff_bw", "min_step",
                          "max_stretch", "strike_offset", "sync", "t_enter", "control_dt", "amin", "t_ref", "bal_d",
                          "bal_v", "tol", "lam_bound", "lam_safety")]
)
_C_TYPES = {"f": "void *", "v": "void *", "d": "double *", "i": "int *", "I": "int ", "D": "double "}


def _balance_struct() -> str:
    """The C declaration of `balance_args` from `_BAL_FIELDS`."""
    body = "".join(f"    {_C_TYPES[k]}{n};\n" for n, k in _BAL_FIELDS)
    return "typedef struct {\n" + body + "} balance_args;\n"


_SOURCE = efm._KERNEL_SOURCE + r"""
/* ---------------------------------------------------------------- plant forces (hil_sim/plant_kernel.py) */
typedef struct {
    /* MuJoCo data (read) */
    const double *geom_xpos, *cvel, *subtree_com, *xipos, *xmat, *site_xpos;
    /* MuJoCo data / model (written) */
    double *xfrc, *biasprm, *site_pos;
    /* plant outputs */
    double *foot_forces, *cuff_local, *slopes;
    /* foot: ids */
    const int *sphere_geom, *sphere_body, *sphere_slot, *foot_body, *damper_act, *contact_site;
    const double *radius, *center_local;
    int n_spheres, n_feet, root;
    double k, c, us, ud, uv, vt;
    /* cuff */
    int has_cuff, lower, tibia, cuff_origin, shin_geom0, shin_geom1;
    int n_faces;
    const double *cen, *area, *lo, *hi, *par;
    double *efm_in, *efm_out;
    int n_blocks;                    /* the mesh's face blocks (efm_contact_blocked) */
    const double *blocks;
} plant_args;

int plant_forces(const plant_args *a)
{
    const double k = a->k, c = a->c, us = a->us, ud = a->ud, uv = a->uv, vt = a->vt;
    const double b0 = (ud + 2.0 * (us - ud)) / vt + uv, k43 = 1.3333333333333333 * k;
    const double *com = a->subtree_com + 3 * a->root;
    const int ns = a->n_spheres;
    for (int f = 0; f < a->n_feet; ++f) {
        double *w = a->xfrc + 6 * a->foot_body[f];
        for (int j = 0; j < 6; ++j) w[j] = 0.0;
    }
    for (int i = 0; i < ns; ++i) {
        const double *cen = a->geom_xpos + 3 * a->sphere_geom[i];
        const int b = a->sphere_body[i];
        const double *cv = a->cvel + 6 * b, *dz = a->xmat + 9 * b + 6, *cl = a->center_local + 3 * i;
        const double cx = cen[0], cz = cen[2], r = a->radius[i];
        const double depth = r - cz;
        const double ao = depth > 0.0 ? r - 0.5 * depth : r;
        double *site = a->site_pos + 3 * a->contact_site[i];
        double *ff = a->foot_forces + 3 * i;
        site[0] = cl[0] - ao * dz[0]; site[1] = cl[1] - ao * dz[1]; site[2] = cl[2] - ao * dz[2];
        a->slopes[i] = a->slopes[i + ns] = 0.0;
        ff[0] = ff[1] = ff[2] = 0.0;
        if (depth <= 0.0) continue;
        const double pz = cz - ao, wy = cv[1];
        const double vx = cv[3] + wy * (pz - com[2]), vy = cv[4], vz = cv[5] - wy * (cx - com[0]);
        const double fh = k43 * depth * sqrt(r * k * depth), damp = 1.5 * c * fh, fz = fh - damp * vz;
        if (fz <= 0.0) continue;
        const double vs = sqrt(vx * vx + vy * vy);
        double slope;
        if (vs > 1e-9) {
            const double x = vs / vt;
            slope = fz * ((x < 1.0 ? x : 1.0) * (ud + 2.0 * (us - ud) / (1.0 + x * x)) + uv * vs) / vs;
        } else {
            slope = fz * b0;
        }
        a->slopes[i] = slope;
        a->slopes[i + ns] = damp;
        ff[0] = -slope * vx; ff[1] = -slope * vy; ff[2] = fz;
        double *w = a->xfrc + 6 * a->foot_body[a->sphere_slot[i]];
        w[2] += fh;
        w[4] -= (cx - a->xipos[3 * b]) * fh;
    }
    for (int j = 0; j < 2 * ns; ++j) a->biasprm[10 * a->damper_act[j] + 2] = -a->slopes[j];
    if (!a->has_cuff) return 0;

    /* cuff EFM: shin spheres (tibia) against the cuff mesh (Lower), cuff-mesh frame = Lower's axes */
    const double *R = a->xmat + 9 * a->lower, *o = a->site_xpos + 3 * a->cuff_origin;
    const double *c0 = a->geom_xpos + 3 * a->shin_geom0, *c1 = a->geom_xpos + 3 * a->shin_geom1;
    const double *ct = a->cvel + 6 * a->tibia, *clw = a->cvel + 6 * a->lower;
    const double gx = com[0], gz = com[2];
    const double wy = ct[1] - clw[1];
    const double dvx = ct[3] - clw[3], dvy = ct[4] - clw[4], dvz = ct[5] - clw[5];
    const double v[2][3] = {{dvx + wy * (c0[2] - gz), dvy, dvz - wy * (c0[0] - gx)},
                            {dvx + wy * (c1[2] - gz), dvy, dvz - wy * (c1[0] - gx)}};
    const double p[2][3] = {{c0[0] - o[0], c0[1] - o[1], c0[2] - o[2]}, {c1[0] - o[0], c1[1] - o[1], c1[2] - o[2]}};
    for (int s = 0; s < 2; ++s) {
        double *q = a->efm_in + 13 * s;           /* radius (q[3]) stays as set by Python */
        for (int j = 0; j < 3; ++j) {
            q[j] = R[j] * p[s][0] + R[3 + j] * p[s][1] + R[6 + j] * p[s][2];
            q[4 + j] = R[j] * v[s][0] + R[3 + j] * v[s][1] + R[6 + j] * v[s][2];
            q[7 + j] = R[3 + j] * wy;
            q[10 + j] = 0.0;
        }
    }
    int n = efm_contact_blocked(a->n_faces, a->cen, a->area, a->lo, a->hi, a->n_blocks, a->blocks, 2, a->efm_in,
                                a->par, a->efm_out);
    if (n < 0) return n;
    const double *e0 = a->efm_out, *e1 = a->efm_out + 11;
    const double flx = e0[0] + e1[0], fly = e0[1] + e1[1], flz = e0[2] + e1[2];
    const double mlx = e0[3] + e1[3], mly = e0[4] + e1[4], mlz = e0[5] + e1[5];
    const double fx = R[0] * flx + R[1] * fly + R[2] * flz;
    const double fy = R[3] * flx + R[4] * fly + R[5] * flz;
    const double fz = R[6] * flx + R[7] * fly + R[8] * flz;
    const double my = R[3] * mlx + R[4] * mly + R[5] * mlz;
    const double *ti = a->xipos + 3 * a->tibia, *li = a->xipos + 3 * a->lower;
    const double ty_t = my + (o[2] - ti[2]) * fx - (o[0] - ti[0]) * fz;
    const double ty_l = my + (o[2] - li[2]) * fx - (o[0] - li[0]) * fz;
    double *xt = a->xfrc + 6 * a->tibia, *xl = a->xfrc + 6 * a->lower;
    xt[0] = fx; xt[1] = fy; xt[2] = fz; xt[3] = 0.0; xt[4] = ty_t; xt[5] = 0.0;
    xl[0] = -fx; xl[1] = -fy; xl[2] = -fz; xl[3] = 0.0; xl[4] = -ty_l; xl[5] = 0.0;
    a->cuff_local[0] = flx; a->cuff_local[1] = fly; a->cuff_local[2] = mlz;
    return n;
}

/* ---------------------------------------------------------------- kinematic path points (hil_sim/path_points.py) */
typedef struct {
    double *body_pos, *moment, *act_vel;
    const double *qpos, *qvel, *site_xpos, *xmat;
    const int *rowadr, *rownnz, *colind;
    const int *slide_body, *slide_qadr, *slide_dadr;
    const double *axis_par, *axis_body, *coef, *q0, *q20;
    const int *body, *body_start, *body_count;
    const double *pos0;
    const int *term_act, *term_site, *term_prev, *term_next, *term_body;
    const double *term_gear;
    int n_slides, n_bodies, n_terms;
} pp_args;

#define PP_NO_MOMENT_ENTRY (-1000000)

/* PathPointMap.pre, operation for operation */
static void pp_pre(const pp_args *p)
{
    for (int k = 0; k < p->n_bodies; ++k)
        for (int j = 0; j < 3; ++j) p->body_pos[3 * p->body[k] + j] = p->pos0[3 * k + j];
    for (int k = 0; k < p->n_slides; ++k) {
        const double *c = p->coef + 5 * k;
        const double x = p->qpos[p->slide_qadr[k]] - p->q20[k];
        const double disp = (c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4])))) - p->q0[k];
        double *bp = p->body_pos + 3 * p->slide_body[k];
        for (int j = 0; j < 3; ++j) bp[j] = bp[j] + p->axis_par[3 * k + j] * disp;
    }
}

/* PathPointMap.post, operation for operation; PP_NO_MOMENT_ENTRY if a moment entry is missing */
static int pp_post(const pp_args *p)
{
    for (int t = 0; t < p->n_terms; ++t) {
        const int a = p->term_act[t], kb = p->term_body[t];
        const double *x = p->site_xpos + 3 * p->term_site[t];
        double gx = 0.0, gy = 0.0, gz = 0.0;
        const int nbs[2] = {p->term_prev[t], p->term_next[t]};
        for (int q = 0; q < 2; ++q) {
            if (nbs[q] < 0) continue;
            const double *y = p->site_xpos + 3 * nbs[q];
            const double vx = x[0] - y[0], vy = x[1] - y[1], vz = x[2] - y[2];
            const double n = sqrt(vx * vx + vy * vy + vz * vz);
            gx = gx + vx / n; gy = gy + vy / n; gz = gz + vz / n;
        }
        const double *r = p->xmat + 9 * p->body[kb];
        const int adr = p->rowadr[a], nnz = p->rownnz[a];
        for (int k = p->body_start[kb]; k < p->body_start[kb] + p->body_count[kb]; ++k) {
            const double *b = p->axis_body + 3 * k, *c = p->coef + 5 * k;
            const double awx = r[0] * b[0] + r[1] * b[1] + r[2] * b[2];
            const double awy = r[3] * b[0] + r[4] * b[1] + r[5] * b[2];
            const double awz = r[6] * b[0] + r[7] * b[1] + r[8] * b[2];
            const double xx = p->qpos[p->slide_qadr[k]] - p->q20[k];
            const double dp = c[1] + xx * (2.0 * c[2] + xx * (3.0 * c[3] + xx * 4.0 * c[4]));
            const double dm = p->term_gear[t] * (gx * awx + gy * awy + gz * awz) * dp;
            const int dadr = p->slide_dadr[k];
            int j = -1;
            for (int i = 0; i < nnz; ++i) if (p->colind[adr + i] == dadr) { j = adr + i; break; }
            if (j < 0) return PP_NO_MOMENT_ENTRY;
            p->moment[j] = p->moment[j] + dm;
            p->act_vel[a] = p->act_vel[a] + dm * p->qvel[dadr];
        }
    }
    return 0;
}

/* ---------------------------------------------------------------- bounded least squares (hil_sim/muscle_solver.py) */
/* hil_sim.drivers.bounded_least_squares in C: min ||A x - b||^2 subject to lo <= x <= hi, accelerated
   projected gradient (FISTA) on column-normalised variables, the same iteration as the numpy version.
   a: m x n row-major; work: >= m*n + n*n + 7*n doubles; v: >= n*n doubles of scratch. The step size is
   1 / lambda_max(h) as numpy's eigvalsh gives it: Householder tridiagonalisation of h, then bisection
   on the Sturm count to 2e-16 relative. x0 may be NULL (start at 0). max_power is unused (kept for
   the ABI). Returns the bisection steps used. */
/* -O3 with an AVX2 clone (chosen at load time): the elementwise loops vectorise, no operation is
   reordered or fused (fp-contract off, no associative math), so the results stay bitwise the -O2 ones */
#pragma GCC push_options
#pragma GCC optimize ("O3", "fp-contract=off")
__attribute__((target_clones("avx2", "default")))
int bls_fista(int m, int n, const double *a, const double *b, const double *lo, const double *hi,
              const double *x0, int iterations, int max_power, double *x, double *work, double *v)
{
    double *an = work, *h = an + (long)m * n, *g0 = h + (long)n * n, *scale = g0 + n, *y = scale + n;
    double *xn = y + n, *los = xn + n, *his = los + n, *w = his + n;
    for (int j = 0; j < n; ++j) {
        double s = 0.0;
        for (int i = 0; i < m; ++i) s += a[(long)i * n + j] * a[(long)i * n + j];
        s = sqrt(s);
        scale[j] = s == 0.0 ? 1.0 : s;
    }
    for (int i = 0; i < m; ++i)
        for (int j = 0; j < n; ++j) an[(long)i * n + j] = a[(long)i * n + j] / scale[j];
    /* h = an^T an and g0 = an^T b, accumulated row by row (contiguous inner loops) */
    for (int j = 0; j < n * n; ++j) h[j] = 0.0;
    for (int j = 0; j < n; ++j) g0[j] = 0.0;
    for (int i = 0; i < m; ++i) {
        const double *ai = an + (long)i * n;
        const double bi = b[i];
        for (int j = 0; j < n; ++j) {
            const double aij = ai[j];
            if (aij == 0.0) continue;
            double *hj = h + (long)j * n;
            for (int k = 0; k < n; ++k) hj[k] += aij * ai[k];
            g0[j] += aij * bi;
        }
    }
    /* lambda_max(h): Householder tridiagonalisation of a copy (in an's space: m*n >= n*n is not
       guaranteed, so t = w.. is used below), then bisection on the Sturm count to full precision */
    double *t = v;                                  /* n*n scratch (see the caller's sizes) */
    for (int j = 0; j < n * n; ++j) t[j] = h[j];
    double *d = w, *e = xn, *pv = y, *hv = los;     /* n each, reused below */
    for (int k = 0; k + 2 < n; ++k) {
        const int r = n - k - 1;
        double nx = 0.0;
        for (int i = 0; i < r; ++i) nx += t[(long)(k + 1 + i) * n + k] * t[(long)(k + 1 + i) * n + k];
        nx = sqrt(nx);
        if (nx == 0.0) continue;
        const double x0v = t[(long)(k + 1) * n + k];
        const double alpha = x0v > 0.0 ? -nx : nx;
        double vn = 0.0;
        for (int i = 0; i < r; ++i) {
            hv[i] = t[(long)(k + 1 + i) * n + k] - (i == 0 ? alpha : 0.0);
            vn += hv[i] * hv[i];
        }
        vn = sqrt(vn);
        if (vn == 0.0) continue;
        for (int i = 0; i < r; ++i) hv[i] /= vn;
        double kk = 0.0;
        for (int i = 0; i < r; ++i) {
            double sacc = 0.0;
            for (int j = 0; j < r; ++j) sacc += t[(long)(k + 1 + i) * n + k + 1 + j] * hv[j];
            pv[i] = sacc;
            kk += hv[i] * sacc;
        }
        for (int i = 0; i < r; ++i) pv[i] -= kk * hv[i];
        for (int i = 0; i < r; ++i)
            for (int j = 0; j < r; ++j)
                t[(long)(k + 1 + i) * n + k + 1 + j] -= 2.0 * (hv[i] * pv[j] + pv[i] * hv[j]);
        t[(long)(k + 1) * n + k] = alpha;
        for (int i = 1; i < r; ++i) t[(long)(k + 1 + i) * n + k] = 0.0;
    }
    double glo = -INFINITY, ghi = -INFINITY;
    for (int i = 0; i < n; ++i) {
        d[i] = t[(long)i * n + i];
        e[i] = i + 1 < n ? t[(long)(i + 1) * n + i] : 0.0;
    }
    for (int i = 0; i < n; ++i) {
        const double rad = fabs(e[i]) + (i > 0 ? fabs(e[i - 1]) : 0.0);
        if (d[i] + rad > ghi) ghi = d[i] + rad;
        if (d[i] > glo) glo = d[i];                 /* lambda_max >= every diagonal entry */
    }
    int it = 0;
    double blo = glo, bhi = ghi;
    /* Two bisection levels per pass: the Sturm counts at the midpoint and at both possible next midpoints
       are evaluated together (three independent division chains, latency hidden), then the same decisions
       as one level at a time are taken: the same points, counts and result, about half the time. */
    while (it < 200 && bhi - blo > 2e-16 * fabs(bhi)) {
        const double x = 0.5 * (blo + bhi);
        const double xl = 0.5 * (blo + x), xr = 0.5 * (x + bhi);
        int below = 0, bl = 0, br = 0;              /* eigenvalues < x, < xl, < xr (Sturm sequences) */
        double q = d[0] - x, ql = d[0] - xl, qr = d[0] - xr;
        if (q < 0.0) ++below;
        if (ql < 0.0) ++bl;
        if (qr < 0.0) ++br;
        for (int i = 1; i < n; ++i) {
            const double e2 = e[i - 1] * e[i - 1];
            const double qq = q != 0.0 ? q : 1e-300, qql = ql != 0.0 ? ql : 1e-300, qqr = qr != 0.0 ? qr : 1e-300;
            q = d[i] - x - e2 / qq;
            ql = d[i] - xl - e2 / qql;
            qr = d[i] - xr - e2 / qqr;
            if (q < 0.0) ++below;
            if (ql < 0.0) ++bl;
            if (qr < 0.0) ++br;
        }
        if (below == n) bhi = x; else blo = x;
        ++it;
        if (!(it < 200 && bhi - blo > 2e-16 * fabs(bhi))) break;
        /* the next midpoint 0.5 * (blo + bhi) is xl (bhi became x) or xr (blo became x), bitwise */
        if (below == n) { if (bl == n) bhi = xl; else blo = xl; }
        else { if (br == n) bhi = xr; else blo = xr; }
        ++it;
    }
    const double lam = 0.5 * (blo + bhi);
    const int converged = 1;
    (void)max_power;
    for (int j = 0; j < n; ++j) v[j] = 0.0;
    const double lip = lam != 0.0 ? lam : 1.0;
    for (int j = 0; j < n; ++j) {
        los[j] = lo[j] * scale[j];
        his[j] = hi[j] * scale[j];
        double z = x0 ? x0[j] * scale[j] : 0.0;
        z = z > los[j] ? z : los[j];          /* np.clip: maximum then minimum */
        z = z < his[j] ? z : his[j];
        x[j] = z;
        y[j] = z;
    }
    double tk = 1.0;
    double *hy = w;                                 /* h @ y, column by column (h is symmetric) */
    for (int k = 0; k < iterations; ++k) {
        for (int j = 0; j < n; ++j) hy[j] = 0.0;
        for (int q = 0; q < n; ++q) {
            const double yq = y[q];
            if (yq == 0.0) continue;
            const double *hq = h + (long)q * n;
            for (int j = 0; j < n; ++j) hy[j] += hq[j] * yq;
        }
        for (int j = 0; j < n; ++j) {
            double z = y[j] - (hy[j] - g0[j]) / lip;
            z = z > los[j] ? z : los[j];
            z = z < his[j] ? z : his[j];
            xn[j] = z;
        }
        const double tn = 0.5 * (1.0 + sqrt(1.0 + 4.0 * tk * tk));
        const double beta = (tk - 1.0) / tn;
        for (int j = 0; j < n; ++j) {
            y[j] = xn[j] + beta * (xn[j] - x[j]);
            x[j] = xn[j];
        }
        tk = tn;
    }
    for (int j = 0; j < n; ++j) x[j] = x[j] / scale[j];
    return converged ? it : -it;
}
#pragma GCC pop_options

/* The fast and adaptive solvers' normalised normal equations: scale[j] = 1 / |a_j| (1 for a zero column),
   an = a scaled to unit columns (m x n), h = an^T an (n x n), g0 = an^T b. */
static inline __attribute__((always_inline)) void normal_equations(int m, int n, const double *a, const double *b,
                                                                   double *an, double *h, double *g0, double *scale)
{
    for (int j = 0; j < n; ++j) scale[j] = 0.0;
    for (int i = 0; i < m; ++i)
        for (int j = 0; j < n; ++j) scale[j] += a[(long)i * n + j] * a[(long)i * n + j];
    for (int j = 0; j < n; ++j) { const double s = sqrt(scale[j]); scale[j] = s == 0.0 ? 1.0 : 1.0 / s; }
    for (int j = 0; j < n * n; ++j) h[j] = 0.0;
    for (int j = 0; j < n; ++j) g0[j] = 0.0;
    for (int i = 0; i < m; ++i) {
        double *ai = an + (long)i * n;
        for (int j = 0; j < n; ++j) ai[j] = a[(long)i * n + j] * scale[j];
        const double bi = b[i];
        for (int j = 0; j < n; ++j) {
            const double aij = ai[j];
            if (aij == 0.0) continue;
            double *restrict hj = h + (long)j * n;
            for (int k = 0; k < n; ++k) hj[k] += aij * ai[k];
            g0[j] += aij * bi;
        }
    }
}

/* One iteration of the adaptive solvers' FISTA after the product hy = H y (bls_fista_adaptive: dense H;
   bal_solve_structured: its rank-6-plus-diagonal form): the projected gradient step into xn, the stop test
   (max |xn - y| * s <= tol: then x = xn and it returns 1), else adaptive restart (momentum off when it
   points uphill) or the momentum update of y, x and tk; returns 0. */
static inline __attribute__((always_inline)) int fista_adaptive_update(
    int nf, double *yf, const double *hy, const double *gf, double lip, const double *lf, const double *uf,
    const double *sf, double tol, double *xnf, double *xf, double *tk)
{
    double step = 0.0, dir = 0.0;
    for (int r = 0; r < nf; ++r) {
        double z = yf[r] - (hy[r] - gf[r]) * lip;
        z = z > lf[r] ? z : lf[r];
        z = z < uf[r] ? z : uf[r];
        xnf[r] = z;
        const double e = fabs(z - yf[r]) * sf[r];
        step = e > step ? e : step;
        dir += (yf[r] - z) * (z - xf[r]);
    }
    if (step <= tol) {
        for (int r = 0; r < nf; ++r) xf[r] = xnf[r];
        return 1;
    }
    if (dir > 0.0) {                                /* restart: momentum off */
        *tk = 1.0;
        for (int r = 0; r < nf; ++r) { yf[r] = xnf[r]; xf[r] = xnf[r]; }
        return 0;
    }
    const double tn = 0.5 * (1.0 + sqrt(1.0 + 4.0 * *tk * *tk));
    const double beta = (*tk - 1.0) / tn;
    for (int r = 0; r < nf; ++r) {
        yf[r] = xnf[r] + beta * (xnf[r] - xf[r]);
        xf[r] = xnf[r];
    }
    *tk = tn;
    return 0;
}

/* lambda_max(h) of a symmetric positive semi-definite n x n h by K <= 12 Lanczos steps from v's Ritz
   vector, then Sturm bisection of the K x K tridiagonal (warm-bracketed by v[n]) to rel_tol relative;
   returns the bracket's upper end (upper != 0: >= the Ritz value) or its midpoint, and keeps the Ritz
   vector in v and lambda in v[n]; <= 0 / NaN when it failed (v zeroed). Inlined into its callers
   (bls_fista_fast: 1e-15, midpoint; lanczos_lmax: 1e-6, upper end); *bisections: the bisection steps.
   scratch: n * n, w: n doubles. */
static inline __attribute__((always_inline)) double lanczos_core(int n, const double *h, double *scratch,
                                                                double *w, double *v, double rel_tol, int upper,
                                                                int *bisections)
{
    enum { KMAX = 12 };
    const int K = n < KMAX ? n : KMAX;
    double al[KMAX], be[KMAX + 1];
    double *qb = scratch;                           /* K x n Lanczos vectors (scratch: n * n >= K * n) */
    double nv = 0.0;
    for (int j = 0; j < n; ++j) nv += v[j] * v[j];
    if (!(nv > 0.0) || nv != nv || nv > 1e300) { for (int j = 0; j < n; ++j) v[j] = 1.0; nv = (double)n; }
    nv = 1.0 / sqrt(nv);
    for (int j = 0; j < n; ++j) qb[j] = v[j] * nv;
    int kk = 0;
    be[0] = 0.0;
    for (kk = 0; kk < K; ++kk) {
        const double *qk = qb + (long)kk * n;
        for (int j = 0; j < n; ++j) {
            const double *restrict hj = h + (long)j * n;
            double acc = 0.0;
            for (int q = 0; q < n; ++q) acc += hj[q] * qk[q];
            w[j] = acc;
        }
        double a_k = 0.0;
        for (int j = 0; j < n; ++j) a_k += qk[j] * w[j];
        al[kk] = a_k;
        if (kk > 0) { const double *qp = qk - n; for (int j = 0; j < n; ++j) w[j] -= a_k * qk[j] + be[kk] * qp[j]; }
        else for (int j = 0; j < n; ++j) w[j] -= a_k * qk[j];
        double bb = 0.0;
        for (int j = 0; j < n; ++j) bb += w[j] * w[j];
        bb = sqrt(bb);
        be[kk + 1] = bb;
        if (kk + 1 == K || !(bb > 1e-14 * fabs(al[0]))) { ++kk; break; }
        double *qn = qb + (long)(kk + 1) * n;
        const double inv = 1.0 / bb;
        for (int j = 0; j < n; ++j) qn[j] = w[j] * inv;
    }
    /* T's largest eigenvalue by bisection on the Sturm count (the LDL^T pivots of T - x I), from the
       bracket [x_prev (1 - 1e-4), x_prev (1 + 1e-4)] around the previous call's value v[n] when it
       holds, else [max diagonal, Gershgorin bound]; to 1e-15 relative */
    double glo = -INFINITY, ghi = -INFINITY;
    for (int i = 0; i < kk; ++i) {
        const double r = al[i] + (i > 0 ? fabs(be[i]) : 0.0) + (i + 1 < kk ? fabs(be[i + 1]) : 0.0);
        if (r > ghi) ghi = r;
        if (al[i] > glo) glo = al[i];
    }
#define STURM_BELOW(xx, cnt) do { double piv_ = al[0] - (xx); int c_ = piv_ < 0.0; \
        for (int i_ = 1; i_ < kk; ++i_) { const double pq_ = piv_ != 0.0 ? piv_ : 1e-300; \
            piv_ = al[i_] - (xx) - be[i_] * be[i_] / pq_; c_ += piv_ < 0.0; } (cnt) = c_; } while (0)
    if (v[n] > 0.0) {
        const double wl = v[n] * (1.0 - 1e-4), wh = v[n] * (1.0 + 1e-4);
        int cl, ch;
        STURM_BELOW(wh, ch);
        STURM_BELOW(wl, cl);
        if (ch == kk && cl < kk) { glo = wl; ghi = wh; }
    }
    int it = 0, ok = 1;
    for (it = 0; it < 200 && ghi - glo > rel_tol * fabs(ghi); ++it) {
        const double xm = 0.5 * (glo + ghi);
        int below;
        STURM_BELOW(xm, below);
        if (below == kk) ghi = xm; else glo = xm;
    }
#undef STURM_BELOW
    *bisections = it;
    double lam = upper ? ghi : 0.5 * (glo + ghi);
    if (!(lam == lam)) ok = 0;
    if (ok) {                                       /* Ritz vector: T's eigenvector by its recurrence */
        double sv[KMAX];
        sv[0] = 1.0;
        for (int i = 1; i < kk; ++i) {
            const double prev2 = i >= 2 ? sv[i - 2] * be[i - 1] : 0.0;
            sv[i] = ((lam - al[i - 1]) * sv[i - 1] - prev2) / be[i];
            if (!(fabs(sv[i]) < 1e150)) { kk = i; break; }
        }
        for (int j = 0; j < n; ++j) {
            double acc = 0.0;
            for (int i = 0; i < kk; ++i) acc += sv[i] * qb[(long)i * n + j];
            v[j] = acc;
        }
    }
    if (!ok || !(lam > 0.0)) {
        for (int j = 0; j <= n; ++j) v[j] = 0.0;
        return 0.0;
    }
    v[n] = lam;
    return lam;
}

/* bls_fista with the same problem, normalisation, step rule and iteration, computed faster (opt-in
   "fast" solver of the compiled BalanceDriver): lambda_max(h) by power iteration warm-started from the
   previous call's Ritz vector `v` (n + 1 doubles kept by the caller, the last the previous lambda; all
   zero = start from ones): 12 Lanczos
   steps and Sturm bisection of the small tridiagonal, warm-bracketed (if that fails, the exact solve bls_fista is used),
   instead of Householder + Sturm bisection of the full matrix; the iteration on the free variables only
   (lo < hi: a variable with lo == hi stays at its bound in bls_fista too); loops vectorised (-O3). The
   Lanczos value equals lambda_max to ~1e-15 relative on the driver's problems, so x equals bls_fista's
   to round-off amplified by the 60 iterations (tests/test_drivers_balance_compiled.py). Returns the
   bisection steps (>= 0), or -(bisection steps) - 1000 when it fell back to bls_fista. work: as bls_fista's. */
#pragma GCC push_options
#pragma GCC optimize ("O3", "associative-math", "no-signed-zeros", "no-trapping-math")
__attribute__((target_clones("avx2", "default")))
int bls_fista_fast(int m, int n, const double *a, const double *b, const double *lo, const double *hi,
                   const double *x0, int iterations, double *x, double *work, double *scratch, double *v)
{
    if (m < 7) return -bls_fista(m, n, a, b, lo, hi, x0, iterations, 0, x, work, scratch) - 1000;
    double *an = work, *h = an + (long)m * n, *g0 = h + (long)n * n, *scale = g0 + n, *y = scale + n;
    double *xn = y + n, *los = xn + n, *his = los + n, *w = his + n;
    normal_equations(m, n, a, b, an, h, g0, scale);
    /* lambda_max by Lanczos from the previous call's Ritz vector v (kept in v for the next call) */
    int it = 0;
    const double lam = lanczos_core(n, h, scratch, w, v, 1e-15, 0, &it);
    if (!(lam > 0.0)) return -bls_fista(m, n, a, b, lo, hi, x0, iterations, 0, x, work, scratch) - 1000;
    const double lip = 1.0 / lam;
    /* the free variables (lo < hi) in a compact problem: a fixed one stays at its bound in every
       iteration (clip to lo == hi), so its h column only adds a constant to the gradient */
    int *free_idx = (int *)(void *)los;             /* n ints fit in n doubles */
    int nf = 0;
    for (int j = 0; j < n; ++j) {
        const double s = 1.0 / scale[j];           /* the column norm */
        const double l = lo[j] * s, u = hi[j] * s;
        double z = x0 ? x0[j] * s : 0.0;
        z = z > l ? z : l;
        z = z < u ? z : u;
        x[j] = z;                                   /* x: the full normalised iterate */
        y[j] = u;                                   /* y: upper bounds for now */
        w[j] = l;
        if (l < u) free_idx[nf++] = j;
    }
    double *hf = scratch, *gf = an, *xf = an + n, *yf = an + 2 * n, *xnf = an + 3 * n, *hyf = an + 4 * n;
    double *lf = an + 5 * n, *uf = an + 6 * n;      /* an (m x n >= 7 n doubles: m >= 7) is free now */
    for (int p = 0; p < nf; ++p) {
        const int j = free_idx[p];
        double g = g0[j];
        for (int q = 0; q < n; ++q) {
            if (w[q] < y[q]) continue;              /* free: in the compact matrix */
            if (x[q] != 0.0) g -= h[(long)j * n + q] * x[q];
        }
        gf[p] = g;
        lf[p] = w[j];
        uf[p] = y[j];
        xf[p] = x[j];
        yf[p] = x[j];
        for (int r = 0; r < nf; ++r) hf[(long)p * nf + r] = h[(long)j * n + free_idx[r]];
    }
    double tk = 1.0;
    for (int k = 0; k < iterations; ++k) {
        for (int r = 0; r < nf; ++r) {
            const double *restrict hr = hf + (long)r * nf;
            double acc = 0.0;
            for (int q = 0; q < nf; ++q) acc += hr[q] * yf[q];
            hyf[r] = acc;
        }
        for (int r = 0; r < nf; ++r) {
            double z = yf[r] - (hyf[r] - gf[r]) * lip;
            z = z > lf[r] ? z : lf[r];
            z = z < uf[r] ? z : uf[r];
            xnf[r] = z;
        }
        const double tn = 0.5 * (1.0 + sqrt(1.0 + 4.0 * tk * tk));
        const double beta = (tk - 1.0) / tn;
        for (int r = 0; r < nf; ++r) {
            yf[r] = xnf[r] + beta * (xnf[r] - xf[r]);
            xf[r] = xnf[r];
        }
        tk = tn;
    }
    for (int p = 0; p < nf; ++p) x[free_idx[p]] = xf[p];
    for (int j = 0; j < n; ++j) x[j] = x[j] * scale[j];
    return it;
}
#pragma GCC pop_options

/* bls_fista_fast's lambda_max (Lanczos from v's Ritz vector, Sturm bisection warm-bracketed by v[n]; the
   same code, but the bisection stops at 1e-6 relative - the callers' safety factor is 1e-3 - and returns the
   bracket's upper end) for bls_fista_adaptive and bal_solve_structured: returns lambda, or <= 0 / NaN when it failed (then v is zeroed);
   v[n] is set to lambda on success. scratch: n * n doubles, w: n doubles. */
#pragma GCC push_options
#pragma GCC optimize ("O3", "associative-math", "no-signed-zeros", "no-trapping-math")
__attribute__((target_clones("avx2", "default")))
static double lanczos_lmax(int n, const double *h, double *scratch, double *w, double *v)
{
    int bisections = 0;
    return lanczos_core(n, h, scratch, w, v, 1e-6, 1, &bisections);
}
#pragma GCC pop_options

/* The "adaptive" solver of the compiled BalanceDriver (opt-in): the same stacked problem and
   normalisation as bls_fista_fast, with
   * lambda_max kept between calls: computed by bls_fista_fast's Lanczos (called with 0 iterations) every
     `every` calls, or when the normalised matrix h has moved from the one it was computed on by more
     than bound * lambda in Frobenius norm; in between the step is 1 / L with
     L = lambda_ref * (1 + safety) + ||h - h_ref||_F >= lambda_max(h) (Weyl: |lambda_max(h) - lambda_max(h_ref)|
     <= ||h - h_ref||_2 <= ||h - h_ref||_F), so the step never exceeds 1 / lambda_max;
   * FISTA warm-started from x0 (the caller's previous solution), with adaptive restart (momentum reset
     when it points uphill, O'Donoghue & Candes 2015) and stopped when the projected-gradient step
     max_j |x_new_j - y_j| (in the caller's units: activations) is <= tol, or after max_iter iterations.
   st (kept by the caller, zero = fresh): [0, n] bls_fista_fast's Ritz vector and lambda, n + 1 lambda_ref,
   n + 2 calls since the exact lambda, n + 3 iterations of the last call, n + 4 exact lambdas so far,
   n + 5 iterations so far, n + 6 .. n + 6 + n * n h_ref. Returns the iterations of this call (>= 0), or
   bls_fista_fast's code when it had to solve the whole problem itself (fallback). */
#pragma GCC push_options
#pragma GCC optimize ("O3", "associative-math", "no-signed-zeros", "no-trapping-math")
__attribute__((target_clones("avx2", "default")))
int bls_fista_adaptive(int m, int n, const double *a, const double *b, const double *lo, const double *hi,
                       const double *x0, int max_iter, double tol, int every, double bound, double safety,
                       double *x, double *work, double *scratch, double *st)
{
    double *an = work, *h = an + (long)m * n, *g0 = h + (long)n * n, *scale = g0 + n, *y = scale + n;
    double *w = y + 4 * n;                          /* as bls_fista_fast's layout */
    double *href = st + n + 6;
    double lam = 0.0;
    if (m < 7) {                                    /* too small for the compact layout: bls_fista_fast's fallback */
        st[n + 1] = 0.0;
        return bls_fista_fast(m, n, a, b, lo, hi, x0, max_iter, x, work, scratch, st);
    }
    /* h = an^T an, g0 = an^T b with an = a scaled to unit columns: bls_fista_fast's quantities */
    normal_equations(m, n, a, b, an, h, g0, scale);
    int exact = !(st[n + 1] > 0.0) || st[n + 2] >= (double)every;
    if (!exact) {
        double df = 0.0;
        for (int j = 0; j < n * n; ++j) { const double e = h[j] - href[j]; df += e * e; }
        df = sqrt(df);
        if (df == df && df <= bound * st[n + 1]) lam = st[n + 1] * (1.0 + safety) + df;
        else exact = 1;
    }
    if (exact) {
        const double l = lanczos_lmax(n, h, scratch, w, st);
        if (!(l > 0.0)) {                           /* Lanczos failed: bls_fista_fast solves it (its fallback) */
            st[n + 1] = 0.0;
            return bls_fista_fast(m, n, a, b, lo, hi, x0, max_iter, x, work, scratch, st);
        }
        st[n + 1] = l;
        st[n + 2] = 0.0;
        st[n + 4] += 1.0;
        for (int j = 0; j < n * n; ++j) href[j] = h[j];
        lam = l * (1.0 + safety);
    }
    st[n + 2] += 1.0;
    const double lip = 1.0 / lam;
    /* the free variables in a compact problem (as bls_fista_fast) */
    int *free_idx = (int *)(void *)(y + 2 * n);
    int nf = 0;
    for (int j = 0; j < n; ++j) {
        const double sc = 1.0 / scale[j];
        const double l = lo[j] * sc, u = hi[j] * sc;
        double z = x0 ? x0[j] * sc : 0.0;
        z = z > l ? z : l;
        z = z < u ? z : u;
        x[j] = z;
        y[j] = u;
        w[j] = l;
        if (l < u) free_idx[nf++] = j;
    }
    double *hf = scratch, *gf = an, *xf = an + n, *yf = an + 2 * n, *xnf = an + 3 * n, *hyf = an + 4 * n;
    double *lf = an + 5 * n, *uf = an + 6 * n, *sf = y + n;
    for (int p = 0; p < nf; ++p) {
        const int j = free_idx[p];
        double g = g0[j];
        for (int q = 0; q < n; ++q) {
            if (w[q] < y[q]) continue;
            if (x[q] != 0.0) g -= h[(long)j * n + q] * x[q];
        }
        gf[p] = g;
        lf[p] = w[j];
        uf[p] = y[j];
        xf[p] = x[j];
        yf[p] = x[j];
        sf[p] = scale[j];
        for (int r = 0; r < nf; ++r) hf[(long)p * nf + r] = h[(long)j * n + free_idx[r]];
    }
    double tk = 1.0;
    int k = 0;
    while (k < max_iter) {
        for (int r = 0; r < nf; ++r) {
            const double *restrict hr = hf + (long)r * nf;
            double acc = 0.0;
            for (int q = 0; q < nf; ++q) acc += hr[q] * yf[q];
            hyf[r] = acc;
        }
        ++k;
        if (fista_adaptive_update(nf, yf, hyf, gf, lip, lf, uf, sf, tol, xnf, xf, &tk)) break;
    }
    for (int p = 0; p < nf; ++p) x[free_idx[p]] = xf[p];
    for (int j = 0; j < n; ++j) x[j] = x[j] * scale[j];
    st[n + 3] = (double)k;
    st[n + 5] += (double)k;
    return k;
}
#pragma GCC pop_options

/* ---------------------------------------------------------------- muscle laws (hil_sim/cmc_driver.py) */
/* cmc_driver.muscle_gain / muscle_bias (MuJoCo's mju_muscleGain / mju_muscleBias, vectorised) operation
   for operation as the numpy versions evaluate them (elementwise IEEE operations, no contraction): the
   results are bitwise the numpy ones. prm: n rows of `stride` doubles (>= 9); lr: n x 2. gain / bias
   may be NULL. */
static double mx_minval(double x) { return x != x ? x : (x > 1e-15 ? x : 1e-15); }   /* np.maximum(1e-15, x) */

void muscle_gain_bias(int n, const double *len, const double *vel, const double *lr, const double *acc0,
                      const double *prm, int stride, double *gain, double *bias)
{
    for (int i = 0; i < n; ++i) {
        const double *p = prm + (long)i * stride;
        const double range0 = p[0], range1 = p[1], scale = p[3];
        double force = p[2];
        const double lmin = p[4], lmax = p[5], vmax = p[6], fpmax = p[7], fvmax = p[8];
        if (force < 0.0) force = scale / mx_minval(acc0[i]);
        const double l0 = (lr[2 * i + 1] - lr[2 * i]) / mx_minval(range1 - range0);
        const double ln = range0 + (len[i] - lr[2 * i]) / mx_minval(l0);
        const double b = 0.5 * (1.0 + lmax);
        if (gain) {
            const double v = vel[i] / mx_minval(l0 * vmax);
            const double a = 0.5 * (lmin + 1.0);
            double fl;
            if (ln <= a) { const double x1 = (ln - lmin) / mx_minval(a - lmin); fl = 0.5 * x1 * x1; }
            else if (ln <= 1.0) { const double x2 = (1.0 - ln) / mx_minval(1.0 - a); fl = 1.0 - 0.5 * x2 * x2; }
            else if (ln <= b) { const double x3 = (ln - 1.0) / mx_minval(b - 1.0); fl = 1.0 - 0.5 * x3 * x3; }
            else { const double x4 = (lmax - ln) / mx_minval(lmax - b); fl = 0.5 * x4 * x4; }
            if (ln < lmin || ln > lmax) fl = 0.0;
            const double y = fvmax - 1.0;
            double fv;
            if (v <= -1.0) fv = 0.0;
            else if (v <= 0.0) fv = (v + 1.0) * (v + 1.0);
            else if (v <= y) fv = fvmax - ((y - v) * (y - v)) / mx_minval(y);
            else fv = fvmax;
            gain[i] = -force * fl * fv;
        }
        if (bias) {
            const double den = mx_minval(b - 1.0);
            if (ln <= 1.0) bias[i] = 0.0;
            else if (ln <= b) { const double x = (ln - 1.0) / den; bias[i] = -force * fpmax * 0.5 * x * x; }
            else { const double xb = (ln - b) / den; bias[i] = -force * fpmax * (0.5 + xb); }
        }
    }
}

/* ---------------------------------------------------------------- driver muscle helpers (hil_sim/muscle_solver.py) */
static double np_clip01(double x) { x = x > 0.0 ? x : (x != x ? x : 0.0); return x < 1.0 ? x : (x != x ? x : 1.0); }

/* hil_sim.drivers.excitation_for_activation, operation for operation (bitwise). dyn: n x 2. */
void excitation_c(int n, const double *act, const double *target, const double *dyn, double dt, double *u)
{
    for (int i = 0; i < n; ++i) {
        const double a = act[i];
        const double tau = target[i] > a ? dyn[2 * i] * (0.5 + 1.5 * a) : dyn[2 * i + 1] / (0.5 + 1.5 * a);
        double r = tau / dt;
        r = r != r ? r : (r > 1.0 ? r : 1.0);                   /* np.maximum(tau / dt, 1.0) */
        u[i] = np_clip01(a + (target[i] - a) * r);
    }
}

/* BalanceDriver._reachable, operation for operation (bitwise). dyn: n x 2. */
void reachable_c(int n, const double *act, const double *dyn, double h, double amin, double *lo, double *hi)
{
    for (int i = 0; i < n; ++i) {
        const double a = act[i];
        double l = np_clip01(a - h * a * (0.5 + 1.5 * a) / dyn[2 * i + 1]);
        double u = np_clip01(a + h * (1.0 - a) / (dyn[2 * i] * (0.5 + 1.5 * a)));
        lo[i] = l != l ? l : (l > 0.0 ? l : 0.0);
        hi[i] = u != u ? u : (u > amin ? u : amin);
    }
}

/* BalanceDriver._muscle_matrix: leg torque per unit activation tpa (nl x nm, row-major) and passive leg
   torques (nl) of the muscles `mus` from MuJoCo's sparse actuator_moment, the coupling chain rule
   (coupled dof cda[c] driven by independent column ccol[c] through the polynomial coef[c] of
   qpos[cqb[c]] - cx0[c]) and the compiled muscle laws. Same arithmetic as the numpy version up to the
   summation order of its two small matrix products. rowbuf: nv doubles. */
void balance_muscle_matrix(int nm, const int *mus, const double *moment, const int *rowadr, const int *rownnz,
                           const int *colind, int nv, const double *qpos, const double *len, const double *vel,
                           const double *lr, const double *acc0, const double *prm, int stride,
                           int n_ind, const int *dadr, int nc, const int *cda, const int *ccol, const int *cqb,
                           const double *cx0, const double *coef, int nl, const int *legs,
                           double *tpa, double *passive, double *rowbuf, double *gain, double *bias, double *d1)
{
    muscle_gain_bias(nm, len, vel, lr, acc0, prm, stride, gain, bias);
    for (int c = 0; c < nc; ++c) {
        const double *cc = coef + 5 * c;
        const double x = qpos[cqb[c]] - cx0[c];
        d1[c] = cc[1] + x * (2.0 * cc[2] + x * (3.0 * cc[3] + x * 4.0 * cc[4]));
    }
    for (int l = 0; l < nl; ++l) passive[l] = 0.0;
    for (int k = 0; k < nm; ++k) {
        for (int j = 0; j < nv; ++j) rowbuf[j] = 0.0;
        const int a = mus[k], adr = rowadr[a];
        for (int i = 0; i < rownnz[a]; ++i) rowbuf[colind[adr + i]] = moment[adr + i];
        for (int l = 0; l < nl; ++l) {
            const int j = legs[l];
            double extra = 0.0;
            for (int c = 0; c < nc; ++c)
                if (ccol[c] == j) extra += rowbuf[cda[c]] * d1[c];
            const double arm = rowbuf[dadr[j]] + extra;
            tpa[(long)l * nm + k] = arm * gain[k];
            passive[l] += arm * bias[k];
        }
    }
}

/* TrackingDriver's finite-difference linearisation, operation for operation as its Python loop: for each
   independent dof k, qfrc[dadr[k]] += delta, mj_forwardSkip(m, d, stage, 1), column k of bmat (n x n,
   row-major) = (qacc[dadr] - acc0) / delta, qfrc[dadr[k]] -= delta. */
typedef void (*mj_fwdskip_fn)(const void *m, void *d, int skipstage, int skipsensor);

void fd_accel_matrix(mj_fwdskip_fn fwd, const void *m, void *d, double *qfrc, const double *qacc, int n,
                     const int *dadr, const double *acc0, double delta, int stage, double *bmat)
{
    for (int k = 0; k < n; ++k) {
        qfrc[dadr[k]] += delta;
        fwd(m, d, stage, 1);
        for (int i = 0; i < n; ++i) bmat[(long)i * n + k] = (qacc[dadr[i]] - acc0[i]) / delta;
        qfrc[dadr[k]] -= delta;
    }
}

/* Python float a % b (CPython float_rem; also np.mod's remainder, numpy's divmod) */
static double py_mod(double a, double b)
{
    double r = fmod(a, b);
    if (r != 0.0) { if ((b < 0.0) != (r < 0.0)) r += b; }
    else r = copysign(0.0, b);
    return r;
}

/* hil_sim.reference.PeriodicCubicSpline.__call__ at one time t for derivatives 0, 1 and 2 at once, the
   numpy expressions operation for operation (np.mod by py_mod, a**3 = pow(a, 3), a**2 = a*a):
   bitwise the numpy values. knots: nh + 1; h: nh; y, mm: (nh + 1) x k. rate (k) is added as
   ReferenceGait.q / qd do (q + rate * t, qd + rate); out: q, qd, qdd (k each). */
void spline_eval3(double t, double t0, double period, int nh, const double *knots, const double *h,
                  const double *y, const double *mm, int k, const double *rate, double *q, double *qd, double *qdd)
{
    const double tt = t0 + py_mod(t - t0, period);
    int lo = 0, hi = nh + 1;                        /* searchsorted(knots, tt, side="right") */
    while (lo < hi) { const int mid = (lo + hi) / 2; if (knots[mid] <= tt) lo = mid + 1; else hi = mid; }
    int i = lo - 1;
    if (i < 0) i = 0;
    if (i > nh - 1) i = nh - 1;
    const double hh = h[i], a = knots[i + 1] - tt, b = tt - knots[i];
    const double a3 = pow(a, 3.0), b3 = pow(b, 3.0), a2 = a * a, b2 = b * b;
    const double *m0 = mm + (long)i * k, *m1 = m0 + k, *y0 = y + (long)i * k, *y1 = y0 + k;
    for (int j = 0; j < k; ++j) {
        const double c0 = y0[j] / hh - m0[j] * hh / 6.0;
        const double c1 = y1[j] / hh - m1[j] * hh / 6.0;
        q[j] = ((m0[j] * a3 + m1[j] * b3) / (6.0 * hh) + c0 * a + c1 * b) + rate[j] * t;
        qd[j] = ((-m0[j] * a2 + m1[j] * b2) / (2.0 * hh) - c0 + c1) + rate[j];
        qdd[j] = (m0[j] * a + m1[j] * b) / hh;
    }
}

/* TrackingDriver's activation problem (solver "c"), assembled and solved in one call: moment arms of
   the muscles `mus` on the n_ind independent coordinates (sparse actuator_moment + coupling chain rule),
   healthy gains (muscle laws), columns bmat @ (arm^T gain) and bmat[:, pel] weighted by row_w into the
   first n_ind rows of a_rows (the constant rows are the caller's), b_rows[:n_ind] = (acc_des - acc0)
   row_w, then bls_fista. Outputs: x (nm + npel), unmatched (n_ind). The numpy path's arithmetic up to
   the summation order of its matrix products. */
int tracking_solve(int nm, const int *mus, const double *moment, const int *rowadr, const int *rownnz,
                   const int *colind, int nv, const double *qpos, const double *len, const double *vel,
                   const double *lr, const double *acc0m, const double *prm, int stride,
                   int n_ind, const int *dadr, int nc, const int *cda, const int *ccol, const int *cqb,
                   const double *cx0, const double *coef, int npel, const int *pel,
                   const double *bmat, const double *acc_des, const double *acc0, const double *row_w,
                   int m_rows, double *a_rows, double *b_rows, const double *lo, const double *hi,
                   const double *x0, int iterations, double *x, double *unmatched,
                   double *work, double *scratch, double *rowbuf, double *gain, double *d1, double *tpa,
                   double *cols)
{
    const int n = nm + npel;
    muscle_gain_bias(nm, len, vel, lr, acc0m, prm, stride, gain, (double *)0);
    for (int c = 0; c < nc; ++c) {
        const double *cc = coef + 5 * c;
        const double xx = qpos[cqb[c]] - cx0[c];
        d1[c] = cc[1] + xx * (2.0 * cc[2] + xx * (3.0 * cc[3] + xx * 4.0 * cc[4]));
    }
    for (int k = 0; k < nm; ++k) {                        /* tpa (n_ind x nm) = arm^T * gain */
        for (int j = 0; j < nv; ++j) rowbuf[j] = 0.0;
        const int a = mus[k], adr = rowadr[a];
        for (int i = 0; i < rownnz[a]; ++i) rowbuf[colind[adr + i]] = moment[adr + i];
        for (int j = 0; j < n_ind; ++j) {
            double arm = rowbuf[dadr[j]];
            for (int c = 0; c < nc; ++c)
                if (ccol[c] == j) arm += rowbuf[cda[c]] * d1[c];
            tpa[(long)j * nm + k] = arm * gain[k];
        }
    }
    for (int i = 0; i < n_ind; ++i) {                     /* cols (n_ind x n) = [bmat @ tpa, bmat[:, pel]] */
        double *ci = cols + (long)i * n;
        for (int k = 0; k < nm; ++k) ci[k] = 0.0;
        for (int j = 0; j < n_ind; ++j) {
            const double bij = bmat[(long)i * n_ind + j];
            const double *tj = tpa + (long)j * nm;
            for (int k = 0; k < nm; ++k) ci[k] += bij * tj[k];
        }
        for (int p = 0; p < npel; ++p) ci[nm + p] = bmat[(long)i * n_ind + pel[p]];
        double *ai = a_rows + (long)i * n;
        for (int k = 0; k < n; ++k) ai[k] = ci[k] * row_w[i];
        b_rows[i] = (acc_des[i] - acc0[i]) * row_w[i];
    }
    const int r = bls_fista(m_rows, n, a_rows, b_rows, lo, hi, x0, iterations, 0, x, work, scratch);
    for (int i = 0; i < n_ind; ++i) {
        const double *ci = cols + (long)i * n;
        double s = 0.0;
        for (int k = 0; k < n; ++k) s += ci[k] * x[k];
        unmatched[i] = acc_des[i] - acc0[i] - s;
    }
    return r;
}

/* the path-point pass on any (model, data) pair bound in a pp_args (a driver's scratch data) */
void pp_pre_ext(const pp_args *p) { pp_pre(p); }
int pp_post_ext(const pp_args *p) { return pp_post(p); }

""" + _balance_struct() + r"""
/* ---------------------------------------------------------------- driver (b) BalanceDriver in C */
/* hil_sim.balance_driver.BalanceDriver.act with actuation "muscle", stance_mode "joint", run with the
   compiled muscle code of hil_sim.muscle_solver.accelerate_balance_driver: the contact phase machine,
   joint_torques, the pelvis residual, the muscle matrix, reachable bounds, the stacked static
   optimisation (bls_fista) and the excitations, operation for operation as the Python code evaluates
   them (IEEE operations in the same order, no contraction), so the whole-C steps are bitwise the
   accelerated Python driver's. last_unmet (a diagnostic) sums in its own order. The struct
   balance_args is generated from hil_sim.plant_kernel._BAL_FIELDS. */
typedef void (*mj_subtreevel_fn)(const void *m, void *d);

static int bal_index(const balance_args *b, double t, double *f)    /* BalanceDriver._lookup's row */
{
    const double x = py_mod(t, b->period) / b->period * (double)b->n_tab;
    int i = (int)x;
    if (i > b->n_tab - 1) i = b->n_tab - 1;
    *f = x - (double)i;
    return i;
}

static double bal_lerp(const double *tab, int stride, int col, int i, double f)
{
    return tab[(long)i * stride + col] * (1.0 - f) + tab[(long)(i + 1) * stride + col] * f;
}

static double bal_reference_time(const balance_args *b, double t)     /* ContactPhase.reference_time */
{
    double el = t - b->t_enter;
    const double cap = b->max_stretch * b->phase[2 + b->stance];
    if (cap < el) el = cap;
    return py_mod(b->phase[b->stance] + el, b->period);
}

static double bal_phase_update(balance_args *b, double t, double load_r, double load_l)  /* ContactPhase.update */
{
    const double *ts = b->phase, P = b->period;
    const int swing = 1 - b->stance;
    const double load_sw = swing == 1 ? load_l : load_r;
    if (load_sw < b->liftoff_bw) b->swing_lifted = 1;
    if (b->swing_lifted && load_sw > b->touchdown_bw && (t - b->t_enter) > b->min_step * ts[2 + b->stance]) {
        if (b->sync < 1.0) {
            const double r_new = ts[swing] + b->strike_offset;
            const double r_cur = ts[b->stance] + (t - b->t_enter);
            const double jump = py_mod(r_new - r_cur + 0.5 * P, P) - 0.5 * P;
            const double r = r_cur + b->sync * jump;
            const double el = py_mod(r - ts[swing] + 0.5 * P, P) - 0.5 * P;
            b->t_enter = t - el;
        } else {
            b->t_enter = t - b->strike_offset;
        }
        b->stance = swing;
        b->swing_lifted = 0;
        b->strikes += 1;
    }
    return bal_reference_time(b, t);
}

static double np_clipv(double x, double lo, double hi)   /* np.clip: maximum then minimum, NaN kept */
{
    if (x != x) return x;
    x = x > lo ? x : lo;
    return x < hi ? x : hi;
}

/* BalanceDriver.joint_torques (stance_mode "joint"): tau (6, LEG_DOFS order); sets t_ref, stance, balance */
static void bal_joint_torques(balance_args *b, double t, double *tau)
{
    const double *xf = b->xfrc;
    const int *fb = b->foot_body;
    const double load_r = (xf[6 * fb[0] + 2] + xf[6 * fb[1] + 2]) / b->bw;
    const double load_l = (xf[6 * fb[2] + 2] + xf[6 * fb[3] + 2]) / b->bw;
    const double t_ref = bal_phase_update(b, t, load_r, load_l);
    b->t_ref = t_ref;
    const int st = b->stance, sw = 1 - st, ni = b->n_ind, ti = b->tilt;
    double f;
    const int i = bal_index(b, t_ref, &f);
    double *qr = b->qref, *qdr = b->qdref;
    for (int j = 0; j < ni; ++j) {
        qr[j] = bal_lerp(b->q_tab, ni, j, i, f);
        qdr[j] = bal_lerp(b->qd_tab, ni, j, i, f);
    }
    double kp[6], kd[6];
    for (int j = 0; j < 6; ++j) { kp[j] = b->kp[j]; kd[j] = b->kd[j]; }
    if (b->knee_scaled) {
        kp[3 * st + 1] *= b->stance_knee_scale;
        kd[3 * st + 1] *= b->stance_knee_scale;
    }
    for (int j = 0; j < 6; ++j) {
        const int c = b->legs[j];
        const double ff = b->feedforward * bal_lerp(b->mom, 6, j, i, f);
        double e = qr[c] - b->qpos[b->qadr[c]];
        const double ed = qdr[c] - b->qvel[b->dadr[c]];
        e = e + b->lead_s * ed;
        tau[j] = ff + kp[j] * e + kd[j] * ed;
    }
    ((mj_subtreevel_fn)b->subtree_vel)(b->m, b->d);
    const double *com = b->subtree_com + 3 * b->pelvis_body;
    const double d = com[0] - b->xanchor[3 * (st == 0 ? b->ankle_r : b->ankle_l)];
    const double v = b->subtree_linvel[3 * b->pelvis_body];
    const double d_ref = bal_lerp(b->dref, 2, st, i, f);
    const double v_ref = bal_lerp(b->vref, 1, 0, i, f);
    b->bal_d = d - d_ref;
    b->bal_v = v - v_ref;
    const int hs = st == 0 ? b->hip_r : b->hip_l, hw = sw == 0 ? b->hip_r : b->hip_l;
    const int cw = b->legs[hw];
    const double tilt = b->qpos[b->qadr[ti]], tiltd = b->qvel[b->dadr[ti]];
    const double th_ref = qr[ti] + qr[cw] + b->c_d * (d - d_ref) + b->c_v * (v - v_ref);
    const double thd_ref = qdr[ti] + qdr[cw];
    double th = tilt + b->qpos[b->qadr[cw]];
    const double thd = tiltd + b->qvel[b->dadr[cw]];
    th = th - b->lead_s * (thd_ref - thd);
    const double e_tilt = qr[ti] + b->torso_lean - tilt + b->lead_s * (qdr[ti] - tiltd);
    const double tau_torso = b->kp_torso * e_tilt + b->kd_torso * (qdr[ti] - tiltd);
    if (b->swing_hip_world) tau[hw] = b->kp_swing_hip * (th_ref - th) + b->kd_swing_hip * (thd_ref - thd);
    if (!b->torso_additive) {
        if (b->double_stance_share && (load_l < load_r ? load_l : load_r) > 0.05) {
            const double share = (sw == 0 ? load_r : load_l) / (load_r + load_l);
            tau[hw] = (1.0 - share) * tau[hw] + share * share * (-tau_torso);
        }
        tau[hs] = -tau_torso - tau[hw];
    } else {
        const double total = load_r + load_l;
        double sr = 0.5, sl = 0.5;
        if (total > 0.02) { sr = load_r / total; sl = load_l / total; }
        tau[b->hip_r] -= sr * tau_torso;
        tau[b->hip_l] -= sl * tau_torso;
    }
    for (int j = 0; j < 6; ++j) tau[j] = np_clipv(tau[j], -b->max_torque, b->max_torque);
}

/* BalanceDriver.act (actuation "muscle"): excitations into ctrl[ctrl0 + k], reserves / residual into
   qfrc_applied (minus what the last call applied). Returns bls_fista's count. */
/* BalanceDriver's stacked static optimisation solved on its structure (solver "adaptive" inside the step
   loop): min ||T z - c||^2 + ew^2 ||a||^2 + rw^2 ||r||^2 over z = (a (nm), r (m)), lo <= z <= hi, with
   T = [tpa | I] (m x (nm + m)) - the problem muscle_solver.torques_to_activations stacks into 2 m + nm rows,
   with the same column normalisation. The Hessian of the free variables is low rank plus diagonal,
   S_F T_F^T T_F S_F + diag(D_F s_F^2), so nothing of size n x n is formed: each iteration costs 2 m nf, and
   the step is 1 / L with L = lambda_max(G) (1 + safety) + max_F D s^2 >= lambda_max (Weyl), G = T_F S_F^2 T_F^T
   (m x m, its lambda_max by bls_fista_fast's Lanczos + Sturm bisection, warm-started from st[0..m], kept
   between calls under the Weyl bound below).
   FISTA from x0 with adaptive restart, stopped when the projected-gradient step is <= tol (activation
   units) or after max_iter. Statistics in st as bls_fista_adaptive's (n + 3 last iterations, n + 4
   lambda_max computations, n + 5 iterations). Returns the iterations, or -1 when the Lanczos failed (the
   caller then solves the stacked problem with bls_fista_adaptive). */
#pragma GCC push_options
#pragma GCC optimize ("O3", "associative-math", "no-signed-zeros", "no-trapping-math")
__attribute__((target_clones("avx2", "default")))
int bal_solve_structured(int m, int nm, const double *tpa, const double *c, double ew, double rw,
                         const double *lo, const double *hi, const double *x0, int max_iter, double tol,
                         int every, double bound, double safety, double *x, double *work, double *scratch,
                         double *st)
{
    const int n = nm + m;
    double *sc = work, *tf = sc + n, *dg = tf + (long)m * n, *gf = dg + n, *lf = gf + n, *uf = lf + n;
    double *xf = uf + n, *yf = xf + n, *xnf = yf + n, *sf = xnf + n, *hy = sf + n, *cf = hy + n, *v6 = cf + m;
    double *g6 = scratch;                           /* m x m, then Lanczos scratch (n * n >= m * m doubles) */
    int *fidx = (int *)(void *)(v6 + m);            /* n ints */
    for (int j = 0; j < n; ++j) {                   /* column norms of the stacked matrix */
        double q = j < nm ? ew * ew : rw * rw;
        if (j < nm) for (int l = 0; l < m; ++l) q += tpa[(long)l * nm + j] * tpa[(long)l * nm + j];
        else q += 1.0;
        const double sq = sqrt(q);
        sc[j] = sq == 0.0 ? 1.0 : 1.0 / sq;
    }
    for (int l = 0; l < m; ++l) cf[l] = c[l];
    int nf = 0;
    double dmax = 0.0;
    for (int j = 0; j < n; ++j) {
        const double s = sc[j], is = 1.0 / s;
        const double l = lo[j] * is, u = hi[j] * is;
        if (!(l < u)) {                             /* fixed at its bound: moves the target */
            const double z = lo[j];
            if (z != 0.0) {
                if (j < nm) for (int r = 0; r < m; ++r) cf[r] -= tpa[(long)r * nm + j] * z;
                else cf[j - nm] -= z;
            }
            x[j] = z;
            continue;
        }
        double z = x0 ? x0[j] * is : 0.0;
        z = z > l ? z : l;
        z = z < u ? z : u;
        const int p = nf++;
        fidx[p] = j;
        lf[p] = l; uf[p] = u; xf[p] = z; yf[p] = z; sf[p] = s;
        const double d = (j < nm ? ew * ew : rw * rw) * s * s;
        dg[p] = d;
        dmax = d > dmax ? d : dmax;
    }
    if (nf == 0) return 0;
    for (int l = 0; l < m; ++l) {                   /* tf = T_F S_F (m x nf) */
        double *row = tf + (long)l * nf;
        for (int p = 0; p < nf; ++p) {
            const int j = fidx[p];
            row[p] = (j < nm ? tpa[(long)l * nm + j] : (j - nm == l ? 1.0 : 0.0)) * sf[p];
        }
    }
    for (int p = 0; p < nf; ++p) {                  /* gf = S_F T_F^T cf */
        double g = 0.0;
        for (int l = 0; l < m; ++l) g += tf[(long)l * nf + p] * cf[l];
        gf[p] = g;
    }
    for (int l = 0; l < m; ++l)                     /* G = tf tf^T */
        for (int k = l; k < m; ++k) {
            double acc = 0.0;
            const double *rl = tf + (long)l * nf, *rk = tf + (long)k * nf;
            for (int p = 0; p < nf; ++p) acc += rl[p] * rk[p];
            g6[l * m + k] = g6[k * m + l] = acc;
        }
    /* lambda_max(G) kept between calls as bls_fista_adaptive keeps its own: lambda_ref (1 + safety) +
       ||G - G_ref||_F >= lambda_max(G) (Weyl); recomputed every `every` calls or when G moved by more than
       bound * lambda_ref */
    double *gref = st + n + 6, df = 0.0;
    if (m > 6) return -1;
    int exact = !(st[n + 1] > 0.0) || st[n + 2] >= (double)every;
    if (!exact) {
        for (int q = 0; q < m * m; ++q) { const double e = g6[q] - gref[q]; df += e * e; }
        df = sqrt(df);
        if (!(df <= bound * st[n + 1])) exact = 1;
    }
    if (exact) {
        for (int q = 0; q < m * m; ++q) gref[q] = g6[q];     /* (the Lanczos below reuses scratch = g6) */
        const double lam = lanczos_lmax(m, gref, scratch, hy, st);
        if (!(lam > 0.0)) { st[n + 1] = 0.0; return -1; }
        st[n + 1] = lam;
        st[n + 2] = 0.0;
        st[n + 4] += 1.0;
        df = 0.0;
    }
    st[n + 2] += 1.0;
    const double lip = 1.0 / (st[n + 1] * (1.0 + safety) + df + dmax);
    double tk = 1.0;
    int k = 0;
    while (k < max_iter) {
        for (int l = 0; l < m; ++l) {               /* v6 = tf y */
            const double *restrict rl = tf + (long)l * nf;
            double acc = 0.0;
            for (int p = 0; p < nf; ++p) acc += rl[p] * yf[p];
            v6[l] = acc;
        }
        for (int p = 0; p < nf; ++p) hy[p] = dg[p] * yf[p];
        for (int l = 0; l < m; ++l) {               /* hy += tf^T v6 */
            const double *restrict rl = tf + (long)l * nf;
            const double vl = v6[l];
            for (int p = 0; p < nf; ++p) hy[p] += rl[p] * vl;
        }
        ++k;
        if (fista_adaptive_update(nf, yf, hy, gf, lip, lf, uf, sf, tol, xnf, xf, &tk)) break;
    }
    for (int p = 0; p < nf; ++p) x[fidx[p]] = xf[p] * sf[p];
    st[n + 3] = (double)k;
    st[n + 5] += (double)k;
    return k;
}
#pragma GCC pop_options

static int bal_act(balance_args *b, double t)
{
    double *tau = b->tau;
    bal_joint_torques(b, t, tau);
    for (int j = 0; j < 6; ++j) b->last_torque[j] = tau[j];
    const int nv = b->nv, nm = b->nm, m = 6, n = nm, cols = nm + 6, rows = 2 * 6 + nm;
    double *ap = b->applied_new;
    for (int j = 0; j < nv; ++j) ap[j] = 0.0;
    if (b->residual_scale > 0.0) {
        for (int p = 0; p < 3; ++p) {
            const int c = b->pel[p];
            const double q = b->qpos[b->qadr[c]], qd = b->qvel[b->dadr[c]];
            const double ref_q = p == 0 ? q : b->qref[c];      /* ref_q[0] = q[0]: no forward spring */
            const double r = b->kp_res[p] * (ref_q - q) + b->kd_res[p] * (b->qdref[c] - qd);
            b->last_residual[p] = b->residual_scale * r;
            ap[b->pel_dofs[p]] = b->last_residual[p];
        }
    }
    for (int k = 0; k < nm; ++k) {
        const int a = b->mus[k];
        b->ln[k] = b->act_len[a];
        b->vel[k] = b->act_vel[a];
        b->actv[k] = b->act[a];
    }
    balance_muscle_matrix(nm, b->mus, b->moment, b->rowadr, b->rownnz, b->colind, nv, b->qpos, b->ln, b->vel,
                          b->lr, b->acc0m, b->prm, b->stride, b->n_ind, b->dadr, b->nc, b->cda, b->ccol, b->cqb,
                          b->cx0, b->coef, 6, b->legs, b->tpa, b->passive, b->rowbuf, b->gain, b->bias, b->d1);
    reachable_c(nm, b->actv, b->dyn, b->control_dt, b->amin, b->lo, b->hi);
    /* muscle_solver.torques_to_activations' stacked rows; the constant entries are set at bind time */
    for (int l = 0; l < m; ++l) {
        for (int k = 0; k < n; ++k) b->a_rows[(long)l * cols + k] = b->tpa[(long)l * nm + k];
        b->b_rows[l] = tau[l] - b->passive[l];
    }
    for (int l = m; l < rows; ++l) b->b_rows[l] = 0.0;
    const double rl = b->reserve_limit;
    for (int k = 0; k < n; ++k) {
        b->blo[k] = b->lo[k];
        b->bhi[k] = b->hi[k];
        b->x0[k] = np_clipv(b->last_activation[k], b->lo[k], b->hi[k]);
    }
    for (int l = 0; l < m; ++l) {
        b->blo[n + l] = -rl;
        b->bhi[n + l] = rl;
        b->x0[n + l] = b->last_reserve[l];
    }
    int it = -1;
    if (b->fast == 2)                 /* "adaptive": on the problem's structure, the stacked rows as fallback */
        it = bal_solve_structured(m, nm, b->tpa, b->b_rows, b->a_rows[(long)m * cols], b->a_rows[(long)(m + nm) * cols + nm],
                                  b->blo, b->bhi, b->x0, b->iterations, b->tol, b->lam_every, b->lam_bound,
                                  b->lam_safety, b->x, b->work, b->scratch, b->wstate);
    if (it < 0) it = b->fast == 2
        ? bls_fista_adaptive(rows, cols, b->a_rows, b->b_rows, b->blo, b->bhi, b->x0, b->iterations, b->tol,
                             b->lam_every, b->lam_bound, b->lam_safety, b->x, b->work, b->scratch, b->wstate)
        : b->fast
        ? bls_fista_fast(rows, cols, b->a_rows, b->b_rows, b->blo, b->bhi, b->x0, b->iterations, b->x, b->work,
                         b->scratch, b->pstate)
        : bls_fista(rows, cols, b->a_rows, b->b_rows, b->blo, b->bhi, b->x0, b->iterations, 0, b->x, b->work,
                    b->scratch);
    b->solver_count = it;
    const double *x = b->x;
    for (int k = 0; k < n; ++k) b->last_activation[k] = x[k];
    for (int l = 0; l < m; ++l) {
        const double r = x[n + l];
        b->last_reserve[l] = r;
        double s = 0.0;
        for (int k = 0; k < n; ++k) s += b->tpa[(long)l * nm + k] * x[k];
        b->last_unmet[l] = tau[l] - (s + b->passive[l] + r);
        ap[b->leg_dofs[l]] += r;
    }
    excitation_c(nm, b->actv, x, b->dyn, b->control_dt, b->u);
    for (int k = 0; k < nm; ++k) b->ctrl[b->ctrl0 + k] = b->u[k];
    for (int j = 0; j < nv; ++j) {
        b->qfrc_applied[j] += ap[j] - b->applied[j];
        b->applied[j] = ap[j];
    }
    return it;
}

/* one control call of the compiled BalanceDriver outside the step loop (tests, the Python side) */
int balance_act_ext(balance_args *b, double t) { return bal_act(b, t); }

/* ---------------------------------------------------------------- whole physics steps (StepLoop) */
typedef void (*mj_step_fn)(const void *m, void *d);

typedef struct {
    const plant_args *forces;
    const pp_args *pp;               /* NULL: the model has its path-point joints */
    const void *m;
    void *d;
    mj_step_fn step1, step2;
    double *ctrl, *qpos_spring, *fifo;
    const int *spring_qadr;
    const double *tab;
    long long steps;                 /* plant step counter, in/out */
    double dt;
    int control_every, driver, n_muscles;
    int act_ctrl, n_fifo, head;      /* act_ctrl < 0: no orthosis actuator */
    double u, excitation, activation, alpha, tau_act, tau_deact;
    int n_spring, n_tab, k_tx;
    double period, ground_speed;
    void *balance;                   /* balance_args of driver 3 */
    void **timer_cb;                 /* &mjcb_time: NULL inside plant_steps (no clock reads per MuJoCo stage) */
    void *timer_orig;                /* what it held when the library was loaded (restored after the run) */
} loop_args;

/* hil_sim.actuator.PneumaticActuator.step, operation for operation */
static void actuator_step(loop_args *s)
{
    double u;
    if (s->n_fifo) {
        u = s->fifo[s->head];
        s->fifo[s->head] = s->u;
        s->head = (s->head + 1) % s->n_fifo;
    } else {
        u = s->u;
    }
    const double e = s->excitation + (u - s->excitation) * s->alpha;
    s->excitation = e;
    double a = s->activation, tau;
    if (e > a) tau = s->tau_act * (0.5 + 1.5 * a);
    else tau = s->tau_deact / (0.5 + 1.5 * a);
    a += (e - a) * (1.0 - exp(-s->dt / tau));
    a = a > 0.0 ? a : 0.0;           /* Python max(0.0, a) */
    a = a < 1.0 ? a : 1.0;           /* Python min(1.0, a) */
    s->activation = a;
    s->ctrl[s->act_ctrl] = a;
}

/* hil_sim.physics_plant.SpringTrackingDriver.act at t = steps * dt, operation for operation */
static void spring_act(loop_args *s)
{
    const double t = (double)s->steps * s->dt;
    const double x = fmod(t, s->period) / s->period * (double)s->n_tab;
    int i = (int)x;
    if (i > s->n_tab - 1) i = s->n_tab - 1;
    const double f = x - (double)i;
    const double *r0 = s->tab + (long)i * s->n_spring, *r1 = r0 + s->n_spring;
    for (int j = 0; j < s->n_spring; ++j) {
        double q = r0[j] * (1.0 - f) + r1[j] * f;
        if (j == s->k_tx) q += s->ground_speed * t;
        s->qpos_spring[s->spring_qadr[j]] = q;
    }
}

/* First half of a step: mj_step1 + both contact passes. Returns plant_forces' code (< 0: EFM error). */
static int step1_pp(loop_args *s)
{
    if (s->pp) pp_pre(s->pp);
    s->step1(s->m, s->d);
    return s->pp ? pp_post(s->pp) : 0;
}

int plant_half1(loop_args *s)
{
    const int e = step1_pp(s);
    if (e < 0) return e;
    return plant_forces(s->forces);
}

/* Second half: the pneumatic actuator, mj_step2 (the caller counts the step). */
void plant_half2(loop_args *s)
{
    if (s->act_ctrl >= 0) actuator_step(s);
    s->step2(s->m, s->d);
}

/* n whole steps with the driver in C: driver 0 = none this run (the caller guarantees no control step
   falls inside), 1 = muscles off (ctrl[0:n_muscles] = 0), 2 = SpringTrackingDriver table + muscles off,
   3 = the compiled BalanceDriver (`balance`, hil_sim.muscle_solver.BalanceLoop). Returns 0, or the contact pass's error code (< 0) after mj_step1 of the failing step (not counted). */
static int plant_steps_run(loop_args *s, int n);

int plant_steps(loop_args *s, int n)
{
    /* MuJoCo times each stage of mj_step through mjcb_time (the Python bindings install a clock there):
       ~30 clock reads per step that only fill data.timer, which nothing here reads. Off for the run;
       the original pointer (read once at load, not the current value, so concurrent runs cannot leave
       it NULL) is put back after it. No effect on any simulated quantity. */
    if (s->timer_cb) *s->timer_cb = 0;
    const int r = plant_steps_run(s, n);
    if (s->timer_cb) *s->timer_cb = s->timer_orig;
    return r;
}

static int plant_steps_run(loop_args *s, int n)
{
    for (int k = 0; k < n; ++k) {
        const int e = step1_pp(s);
        if (e < 0) return e;
        const int r = plant_forces(s->forces);
        if (r < 0) return r;
        if (s->driver && s->steps % s->control_every == 0) {
            if (s->driver == 3) {
                bal_act((balance_args *)s->balance, (double)s->steps * s->dt);
            } else {
                if (s->driver == 2) spring_act(s);
                for (int j = 0; j < s->n_muscles; ++j) s->ctrl[j] = 0.0;
            }
        }
        if (s->act_ctrl >= 0) actuator_step(s);
        s->step2(s->m, s->d);
        s->steps += 1;
    }
    return 0;
}
"""

_P = ctypes.c_void_p
_PP_FIELDS = (
    [(n, _P) for n in ("body_pos", "moment", "act_vel", "qpos", "qvel", "site_xpos", "xmat", "rowadr", "rownnz",
                       "colind", "slide_body", "slide_qadr", "slide_dadr", "axis_par", "axis_body", "coef", "q0",
                       "q20", "body", "body_start", "body_count", "pos0", "term_act", "term_site", "term_prev",
                       "term_next", "term_body", "term_gear")]
    + [(n, ctypes.c_int) for n in ("n_slides", "n_bodies", "n_terms")]
)
PP_NO_MOMENT_ENTRY = -1000000
_LOOP_FIELDS = (
    [(n, _P) for n in ("forces", "pp", "m", "d", "step1", "step2", "ctrl", "qpos_spring", "fifo", "spring_qadr", "tab")]
    + [("steps", ctypes.c_longlong), ("dt", ctypes.c_double)]
    + [(n, ctypes.c_int) for n in ("control_every", "driver", "n_muscles", "act_ctrl", "n_fifo", "head")]
    + [(n, ctypes.c_double) for n in ("u", "excitation", "activation", "alpha", "tau_act", "tau_deact")]
    + [(n, ctypes.c_int) for n in ("n_spring", "n_tab", "k_tx")]
    + [(n, ctypes.c_double) for n in ("period", "ground_speed")]
    + [("balance", _P), ("timer_cb", _P), ("timer_orig", _P)]
)
_FIELDS = (
    [(n, _P) for n in ("geom_xpos", "cvel", "subtree_com", "xipos", "xmat", "site_xpos", "xfrc", "biasprm",
                       "site_pos", "foot_forces", "cuff_local", "slopes", "sphere_geom", "sphere_body",
                       "sphere_slot", "foot_body", "damper_act", "contact_site", "radius", "center_local")]
    + [(n, ctypes.c_int) for n in ("n_spheres", "n_feet", "root")]
    + [(n, ctypes.c_double) for n in ("k", "c", "us", "ud", "uv", "vt")]
    + [(n, ctypes.c_int) for n in ("has_cuff", "lower", "tibia", "cuff_origin", "shin_geom0", "shin_geom1",
                                   "n_faces")]
    + [(n, _P) for n in ("cen", "area", "lo", "hi", "par", "efm_in", "efm_out")]
    + [("n_blocks", ctypes.c_int), ("blocks", _P)]
)


class _Args(ctypes.Structure):
    _fields_ = _FIELDS


class _LoopArgs(ctypes.Structure):
    _fields_ = _LOOP_FIELDS


class _PpArgs(ctypes.Structure):
    _fields_ = _PP_FIELDS


class BalArgs(ctypes.Structure):
    """ctypes view of the C `balance_args` (see `_BAL_FIELDS`)."""
    _fields_ = [(n, {"I": ctypes.c_int, "D": ctypes.c_double}.get(k, _P)) for n, k in _BAL_FIELDS]


_MJ: ctypes.CDLL | None = None


def _mujoco_lib() -> ctypes.CDLL:
    """The libmujoco the `mujoco` package already loaded (RTLD_NOLOAD: never a second copy)."""
    global _MJ
    if _MJ is None:
        import glob

        import mujoco

        libs = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
        if not libs:
            raise RuntimeError("libmujoco.so not found next to the mujoco package; use AFO_PLANT_LOOP=python")
        _MJ = ctypes.CDLL(os.path.basename(libs[-1]), mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
    return _MJ


_LIB: ctypes.CDLL | None = None
_ERROR: str | None = None
#: compiler flags (part of the cache tag): -ffp-contract=off keeps every operation IEEE-rounded as written
#: (no fused multiply-add), so the C stays bitwise the Python/numpy code it mirrors. (-O3 passed the bitwise
#: tests too but gave no measurable end-to-end gain on the loaded VM, 22 Dec.)
_CFLAGS: tuple[str, ...] = ("-O2", "-ffp-contract=off")


_TIMER: list = []          # [(address of mjcb_time, its value at first use)]


def _timer_callback() -> tuple[int, int | None]:
    """(address of libmujoco's `mjcb_time`, the value it held when first read here)."""
    if not _TIMER:
        cb = ctypes.c_void_p.in_dll(_mujoco_lib(), "mjcb_time")
        _TIMER.append((ctypes.addressof(cb), cb.value))
    return _TIMER[0]


def _load() -> ctypes.CDLL | None:
    global _LIB, _ERROR
    if _LIB is not None or _ERROR is not None:
        return _LIB
    if os.environ.get("AFO_PLANT_KERNEL", "auto").lower() == "python":
        _ERROR = "disabled by AFO_PLANT_KERNEL=python"
        return None
    try:
        lib_path = build_library("plant_kernel", _SOURCE, _CFLAGS, efm._kernel_cache_dir())
        lib = ctypes.CDLL(str(lib_path))
        lib.plant_forces.restype = ctypes.c_int
        lib.plant_forces.argtypes = [ctypes.POINTER(_Args)]
        lib.plant_half1.restype = ctypes.c_int
        lib.plant_half1.argtypes = [ctypes.POINTER(_LoopArgs)]
        lib.plant_half2.restype = None
        lib.plant_half2.argtypes = [ctypes.POINTER(_LoopArgs)]
        lib.plant_steps.restype = ctypes.c_int
        lib.plant_steps.argtypes = [ctypes.POINTER(_LoopArgs), ctypes.c_int]
        lib.bls_fista.restype = ctypes.c_int
        lib.bls_fista_fast.restype = ctypes.c_int
        lib.bls_fista_fast.argtypes = [ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 5 + [ctypes.c_int] + [
            ctypes.c_void_p] * 4
        lib.bal_solve_structured.restype = ctypes.c_int
        lib.bal_solve_structured.argtypes = ([ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 2
                                             + [ctypes.c_double] * 2 + [ctypes.c_void_p] * 3
                                             + [ctypes.c_int, ctypes.c_double, ctypes.c_int, ctypes.c_double,
                                                ctypes.c_double] + [ctypes.c_void_p] * 4)
        lib.bls_fista_adaptive.restype = ctypes.c_int
        lib.bls_fista_adaptive.argtypes = ([ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 5
                                           + [ctypes.c_int, ctypes.c_double, ctypes.c_int, ctypes.c_double,
                                              ctypes.c_double] + [ctypes.c_void_p] * 4)
        lib.muscle_gain_bias.restype = None
        lib.pp_pre_ext.restype = None
        lib.excitation_c.restype = None
        lib.excitation_c.argtypes = [ctypes.c_int] + [ctypes.c_void_p] * 3 + [ctypes.c_double, ctypes.c_void_p]
        lib.reachable_c.restype = None
        lib.reachable_c.argtypes = [ctypes.c_int] + [ctypes.c_void_p] * 2 + [ctypes.c_double] * 2 + [ctypes.c_void_p] * 2
        lib.balance_muscle_matrix.restype = None
        lib.fd_accel_matrix.restype = None
        lib.spline_eval3.restype = None
        lib.tracking_solve.restype = ctypes.c_int
        lib.balance_act_ext.restype = ctypes.c_int
        lib.balance_act_ext.argtypes = [ctypes.POINTER(BalArgs), ctypes.c_double]
        lib.spline_eval3.argtypes = [ctypes.c_double] * 3 + [ctypes.c_int] + [ctypes.c_void_p] * 4 + [ctypes.c_int] + [
            ctypes.c_void_p] * 4
        lib.fd_accel_matrix.argtypes = [ctypes.c_void_p] * 5 + [ctypes.c_int] + [ctypes.c_void_p] * 2 + [
            ctypes.c_double, ctypes.c_int, ctypes.c_void_p]
        lib.pp_pre_ext.argtypes = [ctypes.c_void_p]
        lib.pp_post_ext.restype = ctypes.c_int
        lib.pp_post_ext.argtypes = [ctypes.c_void_p]
        lib.muscle_gain_bias.argtypes = [ctypes.c_int] + [ctypes.c_void_p] * 5 + [ctypes.c_int] + [ctypes.c_void_p] * 2
        lib.bls_fista.argtypes = [ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 5 + [ctypes.c_int] * 2 + [ctypes.c_void_p] * 3
        _LIB = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        _ERROR = f"{exc} {detail.decode(errors='replace')[:500]}".strip()
    return _LIB


def available() -> bool:
    """True when the compiled plant kernel is built and loaded here."""
    return _load() is not None


def library() -> ctypes.CDLL | None:
    """The compiled kernel library (None where it cannot be built: see `unavailable_reason`)."""
    return _load()


def unavailable_reason() -> str | None:
    _load()
    return _ERROR


class PlantKernel:
    """Bound to one `MujocoPlant` (its model, data and buffers); `run()` does both contact passes.

    Holds references to every array whose address it passes, so the addresses stay valid."""

    def __init__(self, plant) -> None:
        lib = _load()
        if lib is None:
            raise RuntimeError(f"plant kernel unavailable: {_ERROR}")
        m, d = plant.model, plant.data
        self._fn = lib.plant_forces
        i32 = lambda x: np.ascontiguousarray(np.asarray(x, dtype=np.int32))  # noqa: E731
        self._keep = keep = {
            "sphere_geom": i32(plant._sphere_geoms), "sphere_body": i32(plant._sphere_bodies),
            "sphere_slot": i32(plant._sphere_slot), "foot_body": i32(plant._foot_bodies),
            "damper_act": i32(plant._damper_act), "contact_site": i32(plant._contact_sites),
            "radius": np.ascontiguousarray(plant._sphere_radii, dtype=float),
            "center_local": np.ascontiguousarray(np.asarray(plant._center_local, dtype=float)),
        }
        self.slopes = np.zeros(2 * len(plant._sphere_geoms))
        arrays = {"geom_xpos": d.geom_xpos, "cvel": d.cvel, "subtree_com": d.subtree_com, "xipos": d.xipos,
                  "xmat": d.xmat, "site_xpos": d.site_xpos, "xfrc": d.xfrc_applied, "biasprm": m.actuator_biasprm,
                  "site_pos": m.site_pos, "foot_forces": plant.foot_forces, "cuff_local": plant.cuff_force_local,
                  "slopes": self.slopes}
        for name, arr in arrays.items():
            if not (arr.flags.c_contiguous and arr.dtype == np.float64):
                raise RuntimeError(f"plant kernel: {name} is not a contiguous float64 array")
        args = _Args()
        for name, arr in {**arrays, **keep}.items():
            setattr(args, name, arr.ctypes.data)
        args.n_spheres = len(plant._sphere_geoms)
        args.n_feet = len(plant._foot_bodies)
        args.root = int(plant._root)
        args.k, args.c, args.us, args.ud, args.uv, args.vt = plant._hc
        args.has_cuff = int(plant.has_orthosis)
        if plant.has_orthosis:
            b = plant._efm_batch
            mesh = b.mesh
            if mesh._fn is None:
                raise RuntimeError("plant kernel: the EFM mesh has no C backend")
            args.lower, args.tibia = int(plant._lower), int(plant._tibia)
            args.cuff_origin = int(plant._cuff_origin)
            args.shin_geom0, args.shin_geom1 = (int(g) for g in plant._shin_geoms)
            args.n_faces = int(mesh.n_faces)
            args.cen, args.area, args.lo, args.hi, args.par = (mesh._addr_cen, mesh._addr_area, mesh._addr_lo,
                                                               mesh._addr_hi, mesh._addr_par)
            args.efm_in, args.efm_out = b.inputs.ctypes.data, b.outputs.ctypes.data
            args.n_blocks, args.blocks = mesh.n_blocks, mesh._addr_blocks
            self._batch = b
        self._args = args
        self._ref = ctypes.byref(args)

    def run(self) -> int:
        """Both contact passes for the current `mj_step1` state; returns the EFM springs in contact.
        Raises ValueError (from `hil_sim.efm`) on a non-finite cuff state."""
        n = self._fn(self._ref)
        if n < 0:
            self._raise(n)
        return n

    def _raise(self, n: int) -> None:
        self._batch.outputs[:] = 0.0
        self._batch._raise_bad(-n - 1)


def _pp_args(pp, m, d) -> _PpArgs:
    """The C view of a `hil_sim.path_points.PathPointMap` bound to model `m` and data `d`."""
    pa = _PpArgs()
    arrays = {"body_pos": m.body_pos, "moment": d.actuator_moment, "act_vel": d.actuator_velocity,
              "qpos": d.qpos, "qvel": d.qvel, "site_xpos": d.site_xpos, "xmat": d.xmat,
              "rowadr": d.moment_rowadr, "rownnz": d.moment_rownnz, "colind": d.moment_colind,
              "slide_body": pp.slide_body, "slide_qadr": pp.slide_qadr, "slide_dadr": pp.slide_dadr,
              "axis_par": pp.slide_axis_parent, "axis_body": pp.slide_axis_body, "coef": pp.slide_coef,
              "q0": pp.slide_q0, "q20": pp.slide_q20, "body": pp.body, "body_start": pp.body_slide_start,
              "body_count": pp.body_slide_count, "pos0": pp.body_pos0, "term_act": pp.term_act,
              "term_site": pp.term_site, "term_prev": pp.term_prev, "term_next": pp.term_next,
              "term_body": pp.term_body, "term_gear": pp.term_gear}
    for name, arr in arrays.items():
        want = np.int32 if arr.dtype.kind == "i" else np.float64
        if not (arr.flags.c_contiguous and arr.dtype == want):
            raise RuntimeError(f"step loop: path-point array {name} is not contiguous {want.__name__}")
        setattr(pa, name, arr.ctypes.data)
    pa.n_slides, pa.n_bodies, pa.n_terms = pp.n_slides, pp.n_bodies, pp.n_terms
    return pa


class PathPointPass:
    """`PathPointMap.pre` / `post` in C for one (model, data) pair (e.g. a driver's scratch data):
    operation for operation the Python methods (the StepLoop runs the same C). Keeps `model` and
    `data` alive (their array addresses are bound)."""

    def __init__(self, pp, model, data) -> None:
        lib = _load()
        if lib is None:
            raise RuntimeError(f"plant kernel unavailable: {_ERROR}")
        self._keep = (pp, model, data)
        self._args = _pp_args(pp, model, data)
        self._ref = ctypes.byref(self._args)
        self._pre, self._post = lib.pp_pre_ext, lib.pp_post_ext

    def pre(self) -> None:
        self._pre(self._ref)

    def post(self) -> None:
        if self._post(self._ref) == PP_NO_MOMENT_ENTRY:
            raise RuntimeError("kinematic path points: a muscle has no moment entry for its driving joint")


class FdAccelMatrix:
    """`TrackingDriver`'s finite-difference matrix d qacc / d qfrc_applied on the independent dofs `dadr`
    of (model, data), in C calling MuJoCo's `mj_forwardSkip` from the velocity stage: the Python loop's
    operations in the same order (bitwise). `run(acc0)` fills and returns `bmat` (n x n)."""

    def __init__(self, model, data, dadr, delta: float = 10.0) -> None:
        import mujoco

        lib = _load()
        if lib is None:
            raise RuntimeError(f"plant kernel unavailable: {_ERROR}")
        v = ctypes.c_void_p
        self._keep = (model, data)
        self._dadr = np.ascontiguousarray(dadr, dtype=np.int32)
        self.n = len(self._dadr)
        self.bmat = np.zeros((self.n, self.n))
        self._acc0 = np.zeros(self.n)
        self._fn = lib.fd_accel_matrix
        self._args = (v(ctypes.cast(_mujoco_lib().mj_forwardSkip, v).value), v(model._address), v(data._address),
                      v(data.qfrc_applied.ctypes.data), v(data.qacc.ctypes.data), self.n, v(self._dadr.ctypes.data),
                      v(self._acc0.ctypes.data), float(delta), int(mujoco.mjtStage.mjSTAGE_VEL),
                      v(self.bmat.ctypes.data))

    def run(self, acc0: np.ndarray) -> np.ndarray:
        self._acc0[:] = acc0
        self._fn(*self._args)
        return self.bmat


#: driver codes of `plant_steps`: the Python driver is called between the halves; 1 muscles off; 2 spring table
DRIVER_PYTHON, DRIVER_MUSCLES_OFF, DRIVER_SPRING, DRIVER_BALANCE = 0, 1, 2, 3


class StepLoop:
    """Whole physics steps of one `MujocoPlant` in C: mj_step1 -> contact passes -> driver -> pneumatic
    actuator -> mj_step2, the plant's Python step loop operation for operation (bitwise the same state;
    `tests/test_physics_steploop.py`).

    Drivers known to C (`driver_code`): `ZeroActivationDriver` / `PoseHoldDriver` (muscles off) and
    `SpringTrackingDriver` (its 1 ms spring-target table) - exact types only, subclasses keep their own
    `act`. Any other driver runs in Python between `half1()` (mj_step1 + contacts) and `half2()`
    (actuator + mj_step2); steps on which it is not due run whole in C. The actuator state lives in the
    plant's `PneumaticActuator`; `load_actuator()` / `store_actuator()` copy it in and out around a run.
    MuJoCo's own `mj_step1` / `mj_step2` are called through the library the `mujoco` package loaded.
    During `steps()` MuJoCo's stage timers are off (`mjcb_time` NULL, its value at first use restored after
    each run; `AFO_MUJOCO_TIMERS=1` keeps them): `data.timer` is not updated by those steps, nothing else
    changes.
    """

    def __init__(self, plant, kernel: PlantKernel) -> None:
        lib = _load()
        if lib is None:
            raise RuntimeError(f"plant kernel unavailable: {_ERROR}")
        mj = _mujoco_lib()
        m, d = plant.model, plant.data
        a = _LoopArgs()
        a.forces = ctypes.cast(kernel._ref, _P)
        a.m, a.d = m._address, d._address
        a.step1 = ctypes.cast(mj.mj_step1, _P).value
        a.step2 = ctypes.cast(mj.mj_step2, _P).value
        if os.environ.get("AFO_MUJOCO_TIMERS", "0") != "1":   # 1: keep MuJoCo's stage timers (data.timer)
            a.timer_cb, a.timer_orig = _timer_callback()
        a.ctrl = d.ctrl.ctypes.data
        a.qpos_spring = m.qpos_spring.ctypes.data
        a.dt = plant.dt
        a.n_muscles = len(range(*plant._muscle_ctrl.indices(m.nu)))
        self._ctrl0 = plant._muscle_ctrl.indices(m.nu)[0]
        self._balance = None
        a.act_ctrl = int(plant._act_id) if plant.has_orthosis else -1
        pp = getattr(plant, "_pp", None)
        self._keep = [m, d, pp]
        if pp is not None:
            self._pp_args = _pp_args(pp, m, d)
            a.pp = ctypes.cast(ctypes.byref(self._pp_args), _P)
        self._kernel = kernel
        self._args = a
        self._ref = ctypes.byref(a)
        self._half1, self._half2, self._steps = lib.plant_half1, lib.plant_half2, lib.plant_steps
        self._actuator = None
        self._driver_key = None

    # -- actuator state in / out
    def bind_actuator(self, act) -> None:
        """Use `act` (a `PneumaticActuator`) for the actuator's constants and its delay-line length."""
        a = self._args
        p = act.params
        self._fifo = np.zeros(max(1, act._n))
        a.fifo = self._fifo.ctypes.data
        a.n_fifo = act._n
        a.alpha = act._alpha
        a.tau_act, a.tau_deact = p.activation_time_constant_s, p.deactivation_time_constant_s
        if act.dt != self._args.dt:
            raise RuntimeError(f"actuator dt {act.dt} != plant dt {self._args.dt}")
        self._actuator = act

    def load_actuator(self) -> None:
        act, a = self._actuator, self._args
        if act._n:
            self._fifo[:] = act._fifo
        a.head, a.u, a.excitation, a.activation = act._head, act._u, act.excitation, act.activation

    def store_actuator(self) -> None:
        act, a = self._actuator, self._args
        if act._n:
            act._fifo = self._fifo.tolist()
        act._head, act.excitation, act.activation = a.head, a.excitation, a.activation

    # -- driver
    def bind_driver(self, code: int, driver=None, control_every: int = 1) -> None:
        """Driver of the whole-C steps (`DRIVER_*`); `driver` is the SpringTrackingDriver for DRIVER_SPRING,
        the compiled BalanceDriver (`hil_sim.muscle_solver.compile_balance_driver`) for DRIVER_BALANCE."""
        a = self._args
        a.driver, a.control_every = code, control_every
        self._balance = None
        a.balance = None
        if code == DRIVER_BALANCE:
            from hil_sim.muscle_solver import BalanceLoop

            m, d = self._keep[0], self._keep[1]
            self._balance = BalanceLoop(driver, m, d, ctrl0=self._ctrl0)
            a.balance = self._balance.ref_address
        if code == DRIVER_SPRING:
            tab = np.ascontiguousarray(driver._tab, dtype=np.float64)
            qadr = np.ascontiguousarray(driver._qadr, dtype=np.int32)
            if tab is not driver._tab:
                raise RuntimeError("SpringTrackingDriver._tab is not a contiguous float64 table")
            self._spring = (tab, qadr)
            a.tab, a.spring_qadr = tab.ctypes.data, qadr.ctypes.data
            a.n_spring, a.n_tab, a.k_tx = tab.shape[1], int(driver._n), int(driver._k_tx)
            a.period, a.ground_speed = float(driver._period), float(driver.ground_speed)

    # -- stepping
    def steps(self, n: int, step0: int) -> tuple[int, int]:
        """n whole steps from plant step `step0` -> (steps done, error code). The code is < 0 only on a
        contact error (then done < n); pass it to `raise_error` once the plant's counters are updated."""
        a = self._args
        a.steps = step0
        bal = self._balance
        if bal is None:
            r = self._steps(self._ref, n)
        else:                               # the compiled BalanceDriver: its state in and out around the run
            bal.load()                      # (may rebuild its args: bind them every run)
            a.balance = bal.ref_address
            try:
                r = self._steps(self._ref, n)
            finally:
                bal.store()
        return a.steps - step0, r

    def raise_error(self, code: int) -> None:
        """Raise the contact pass's ValueError (or the path points' RuntimeError) for a negative code of
        `steps` / `half1`."""
        if code == PP_NO_MOMENT_ENTRY:
            raise RuntimeError("kinematic path points: a muscle has no moment entry for its driving joint")
        self._kernel._raise(code)

    def half1(self) -> None:
        r = self._half1(self._ref)
        if r < 0:
            self.raise_error(r)

    def half2(self) -> None:
        self._half2(self._ref)
