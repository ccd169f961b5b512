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
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from hil_sim import efm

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
    int n = efm_contact(a->n_faces, a->cen, a->area, a->lo, a->hi, 2, a->efm_in, a->par, a->efm_out);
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
"""

_P = ctypes.c_void_p
_FIELDS = (
    [(n, _P) for n in ("geom_xpos", "cvel", "subtree_com", "xipos", "xmat", "site_xpos", "xfrc", "biasprm",
                       "site_pos", "foot_forces", "cuff_local", "slopes", "sphere_geom", "sphere_body",
                       "sphere_slot", "foot_body", "damper_act", "contact_site", "radius", "center_local")]
    + [(n, ctypes.c_int) for n in ("n_spheres", "n_feet", "root")]
    + [(n, ctypes.c_double) for n in ("k", "c", "us", "ud", "uv", "vt")]
    + [(n, ctypes.c_int) for n in ("has_cuff", "lower", "tibia", "cuff_origin", "shin_geom0", "shin_geom1",
                                   "n_faces")]
    + [(n, _P) for n in ("cen", "area", "lo", "hi", "par", "efm_in", "efm_out")]
)


class _Args(ctypes.Structure):
    _fields_ = _FIELDS


_LIB: ctypes.CDLL | None = None
_ERROR: str | None = None


def _load() -> ctypes.CDLL | None:
    global _LIB, _ERROR
    if _LIB is not None or _ERROR is not None:
        return _LIB
    if os.environ.get("AFO_PLANT_KERNEL", "auto").lower() == "python":
        _ERROR = "disabled by AFO_PLANT_KERNEL=python"
        return None
    tag = hashlib.sha256(_SOURCE.encode()).hexdigest()[:16]
    try:
        cache = efm._kernel_cache_dir()
        cache.mkdir(parents=True, exist_ok=True)
        lib_path = cache / f"plant_kernel_{tag}.so"
        if not lib_path.is_file():
            compiler = shlex.split(os.environ.get("CC", "")) or [c for c in (shutil.which("cc") or shutil.which("gcc"),) if c]
            if not compiler:
                raise RuntimeError("no C compiler (cc/gcc) on PATH")
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                src = Path(tmp) / "plant_kernel.c"
                src.write_text(_SOURCE)
                tmp_lib = Path(tmp) / lib_path.name
                subprocess.run([*compiler, "-O2", "-shared", "-fPIC", "-o", str(tmp_lib), str(src), "-lm"],
                               check=True, capture_output=True, timeout=120)
                os.replace(tmp_lib, lib_path)
        lib = ctypes.CDLL(str(lib_path))
        lib.plant_forces.restype = ctypes.c_int
        lib.plant_forces.argtypes = [ctypes.POINTER(_Args)]
        _LIB = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        _ERROR = f"{exc} {detail.decode(errors='replace')[:500]}".strip()
    return _LIB


def available() -> bool:
    """True when the compiled plant kernel is built and loaded here."""
    return _load() is not None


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
            self._batch = b
        self._args = args
        self._ref = ctypes.byref(args)

    def run(self) -> int:
        """Both contact passes for the current `mj_step1` state; returns the EFM springs in contact.
        Raises ValueError (from `hil_sim.efm`) on a non-finite cuff state."""
        n = self._fn(self._ref)
        if n < 0:
            self._batch.outputs[:] = 0.0
            self._batch._raise_bad(-n - 1)
        return n
