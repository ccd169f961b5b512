"""Elastic foundation model (EFM) contact between a fixed triangle mesh and spheres: the pHRI law.

The law is the one of Simbody's `ElasticFoundationForce` (used by OpenSim's `ElasticFoundationForce`),
checked numerically against OpenSim 4.6 (tests/test_efm_opensim.py). Every mesh face carries one
independent spring at its centroid p, with the face's area A. For a sphere (centre c, radius r):

  a spring acts only if its centroid is inside the sphere, |p - c| < r;
  u     = (p - c) / |p - c|            unit vector from the sphere centre through the centroid;
  d     = r - |p - c|                  spring compression, m;
  q     = c + r u                      contact point on the sphere surface (where the force acts);
  v     = velocity of the sphere's material point at q relative to the mesh (v_c + w x (q - c));
  v_n   = v . u                        approach speed (> 0: pressing deeper), m/s;
  f     = k A d (1 + c_d v_n)          normal force; the spring is dropped if f <= 0;
  v_t   = v - v_n u, s = |v_t|;  x = s / v_tr
  mu    = min(x, 1) (mu_d + 2 (mu_s - mu_d) / (1 + x^2)) + mu_v s     (Stribeck, viscous in s/m)
  F_q   = -f u - f mu v_t / s          force ON THE SPHERE at q (the mesh gets the opposite).

Note the normal direction is the sphere's radial direction through each centroid, not the face normal;
dissipation is (1 + c_d v_n), not Hunt-Crossley's (1 + 1.5 c_d v_n); the potential energy 0.5 k A d^2
is counted for every compressed spring, even one dropped by f <= 0 (as Simbody does).

Units: SI (m, m/s, rad/s, N, N*m, J). Everything is in the mesh frame with the mesh at rest. For a moving
mesh pass the relative motion: `velocity` = v_sphere(c) - v_mesh(c) (the mesh body's material point at
the sphere centre) and `angular_velocity` = w_sphere - w_mesh, both expressed in the mesh frame.

Using it from MuJoCo (cuff body M, shank body S, world quantities; R_M, x_M the cuff frame's rotation and
origin): centre c = R_M^T (c_w - x_M); velocity = R_M^T (v_S(c_w) - v_M(c_w)) with
v_B(x) = v_B + cross(w_B, x - x_B); angular_velocity = R_M^T (w_S - w_M); ref_point = R_M^T (xipos_S - x_M). Then the shank gets
force R_M F and torque R_M T about its COM (xfrc_applied), the cuff gets -R_M F and, about its own COM,
-R_M `shift_torque`(T, F, ref_point, cuff COM in the mesh frame).

`elastic_foundation_force` is the pure reference function. `EfmMesh` caches centroids, normals and areas
and evaluates several spheres per call, with force, torque about a given point and application point; it
runs a small C kernel (built once with the system C compiler into a cache folder) and falls back to an
equivalent vectorised numpy path when no compiler is available (`AFO_EFM_BACKEND=numpy|c|auto`).
"""

from __future__ import annotations

import ctypes
import math
import os
import subprocess
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from device.cbuild import build_library, cache_dir

EFM_PARAM_KEYS = (
    "stiffness",
    "dissipation",
    "static_friction",
    "dynamic_friction",
    "viscous_friction",
    "transition_velocity",
)


@dataclass(frozen=True)
class EfmParams:
    """EFM material parameters (defaults: the paper's Table I, EFM column).

    stiffness:           N/m^3, pressure per unit compression of the foundation.
    dissipation:         s/m, c_d in f = k A d (1 + c_d v_n).
    static_friction:     mu_s, reached at slip speed = transition_velocity.
    dynamic_friction:    mu_d, approached at high slip speed.
    viscous_friction:    mu_v, s/m, adds mu_v * slip speed to the coefficient.
    transition_velocity: m/s, Stribeck transition slip speed (> 0).
    """

    stiffness: float = 1.0e9
    dissipation: float = 5.0
    static_friction: float = 0.7
    dynamic_friction: float = 0.5
    viscous_friction: float = 0.3
    transition_velocity: float = 0.2

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"EFM parameter {f.name!r} must be a finite number >= 0, got {value!r}")
        if self.transition_velocity <= 0.0:
            raise ValueError(
                f"EFM parameter 'transition_velocity' must be > 0 m/s, got {self.transition_velocity!r}"
            )

    @classmethod
    def from_mapping(cls, params: Mapping[str, float] | EfmParams) -> EfmParams:
        """Validate a mapping with exactly the keys of `EFM_PARAM_KEYS` (floats, SI)."""
        if isinstance(params, EfmParams):
            return params
        if not isinstance(params, Mapping):
            raise TypeError(f"EFM params must be a mapping with keys {EFM_PARAM_KEYS}, got {type(params).__name__}")
        missing = [k for k in EFM_PARAM_KEYS if k not in params]
        unknown = [k for k in params if k not in EFM_PARAM_KEYS]
        if missing or unknown:
            raise KeyError(
                f"EFM params: missing {missing}, unknown {unknown}; expected exactly {list(EFM_PARAM_KEYS)}"
            )
        try:
            values = {k: float(params[k]) for k in EFM_PARAM_KEYS}
        except (TypeError, ValueError) as exc:
            raise ValueError(f"EFM params must all be numbers, got {dict(params)!r}") from exc
        return cls(**values)

    def as_array(self) -> np.ndarray:
        """(6,) float64 in the order of `EFM_PARAM_KEYS`."""
        return np.array([getattr(self, k) for k in EFM_PARAM_KEYS], dtype=np.float64)


TABLE_I_EFM = EfmParams()


# --------------------------------------------------------------------------------------------- geometry


def _as_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ValueError(f"vertices must have shape (V>=3, 3) in m, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain NaN or inf; fix the mesh file")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise ValueError(f"faces must have shape (F>=1, 3) of vertex indices, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"faces index vertices 0..{v.shape[0] - 1}, found {f.min()}..{f.max()} (0-based?)")
    return v, f.astype(np.int64)


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroids (F, 3) m, unit normals (F, 3) (right-hand rule on the vertex order), areas (F,) m^2."""
    v, f = _as_mesh(vertices, faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    centroids = (a + b + c) / 3.0
    cross = np.cross(b - a, c - a)
    twice_area = np.linalg.norm(cross, axis=1)
    if np.any(twice_area <= 0.0):
        bad = np.flatnonzero(twice_area <= 0.0)[:5].tolist()
        raise ValueError(f"degenerate (zero-area) faces {bad}...; remove them from the mesh")
    return centroids, cross / twice_area[:, None], 0.5 * twice_area


_YZX = np.array([1, 2, 0])
_ZXY = np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (K, 3) arrays (np.cross costs ~15 µs of overhead per call)."""
    return a[:, _YZX] * b[:, _ZXY] - a[:, _ZXY] * b[:, _YZX]


def shift_torque(torque, force, from_point, to_point) -> np.ndarray:
    """Moment of a wrench about `to_point` given its moment about `from_point` (any matching shapes,
    (..., 3), N*m, N, m): T_to = T_from + (from - to) x F."""
    t, f = np.asarray(torque, float), np.asarray(force, float)
    arm = np.asarray(from_point, float) - np.asarray(to_point, float)
    return t + np.cross(arm, f)


def _vec3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3-vector in the mesh frame, got {x!r}")
    return a


def _spring_terms(
    centroids: np.ndarray,
    areas: np.ndarray,
    center: np.ndarray,
    radius: float,
    velocity: np.ndarray,
    omega: np.ndarray | None,
    p: EfmParams,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-spring forces on the sphere (K, 3), their points (K, 3) and the potential energy (J)."""
    rel = centroids - center
    dist2 = np.einsum("ij,ij->i", rel, rel)
    idx = np.flatnonzero((dist2 < radius * radius) & (dist2 > 0.0))
    if idx.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), 0.0
    dist = np.sqrt(dist2[idx])
    u = rel[idx] / dist[:, None]
    depth = radius - dist
    area = areas[idx]
    energy = float(0.5 * p.stiffness * np.sum(area * depth * depth))
    points = center + radius * u
    vel = np.broadcast_to(velocity, u.shape)
    if omega is not None:
        vel = vel + _cross(np.broadcast_to(omega, u.shape), radius * u)
    vn = np.einsum("ij,ij->i", vel, u)
    f = p.stiffness * area * depth * (1.0 + p.dissipation * vn)
    keep = f > 0.0
    u, f, vel, vn, points = u[keep], f[keep], vel[keep], vn[keep], points[keep]
    vt = vel - vn[:, None] * u
    slip = np.sqrt(np.einsum("ij,ij->i", vt, vt))
    x = slip / p.transition_velocity
    mu = np.minimum(x, 1.0) * (
        p.dynamic_friction + 2.0 * (p.static_friction - p.dynamic_friction) / (1.0 + x * x)
    ) + p.viscous_friction * slip
    with np.errstate(invalid="ignore", divide="ignore"):
        t_hat = np.where(slip[:, None] > 0.0, vt / slip[:, None], 0.0)
    forces = -f[:, None] * (u + mu[:, None] * t_hat)
    return forces, points, energy


def elastic_foundation_force(
    vertices,
    faces,
    sphere_center,
    sphere_radius: float,
    sphere_velocity,
    params: Mapping[str, float] | EfmParams,
    sphere_angular_velocity=None,
) -> np.ndarray:
    """Force (3,) in N ON THE SPHERE from the fixed mesh, mesh frame (law in the module docstring).

    vertices (V, 3) m; faces (F, 3) vertex indices; sphere_center (3,) m; sphere_radius m;
    sphere_velocity (3,) m/s of the sphere centre relative to the mesh; params: mapping with the keys of
    `EFM_PARAM_KEYS`; sphere_angular_velocity (3,) rad/s relative to the mesh (None: no spin).
    """
    p = EfmParams.from_mapping(params)
    centroids, _, areas = face_geometry(vertices, faces)
    radius = float(sphere_radius)
    if not (math.isfinite(radius) and radius > 0.0):
        raise ValueError(f"sphere_radius must be a positive finite length in m, got {sphere_radius!r}")
    omega = None if sphere_angular_velocity is None else _vec3(sphere_angular_velocity, "sphere_angular_velocity")
    forces, _, _ = _spring_terms(
        centroids, areas, _vec3(sphere_center, "sphere_center"), radius,
        _vec3(sphere_velocity, "sphere_velocity"), omega, p,
    )
    return forces.sum(axis=0) if forces.shape[0] else np.zeros(3)


# ------------------------------------------------------------------------------------ batched fast path


@dataclass(frozen=True)
class EfmContact:
    """Result of `EfmMesh.contact` for S spheres, all in the mesh frame.

    force:            (S, 3) N, total EFM force on each sphere.
    torque:           (S, 3) N*m, moment of that sphere's spring forces about the reference point.
    point:            (S, 3) m, application point: force-magnitude-weighted mean of the spring contact
                      points (which lie on the sphere surface; the mean lies a little inside it on a
                      curved patch); the sphere centre when nothing touches. It is a centre of pressure
                      for display and logging; for dynamics apply `force` with `torque` taken about the
                      body's own reference point, which is exact.
    n_springs:        (S,) number of springs that carry force.
    potential_energy: (S,) J, 0.5 k A d^2 summed over compressed springs.
    """

    force: np.ndarray
    torque: np.ndarray
    point: np.ndarray
    n_springs: np.ndarray
    potential_energy: np.ndarray

    @property
    def total_force(self) -> np.ndarray:
        """(3,) N, sum over spheres (e.g. both shank spheres on one body)."""
        return self.force.sum(axis=0)

    @property
    def total_torque(self) -> np.ndarray:
        """(3,) N*m, sum over spheres (meaningful when they share one reference point)."""
        return self.torque.sum(axis=0)


_N_IN = 13  # per sphere: centre(3) radius(1) velocity(3) angular velocity(3) reference point(3)
_N_OUT = 11  # per sphere: force(3) torque(3) point(3) energy(1) n_springs(1)

#: faces per culling block of the C kernel (`efm_contact_blocked`; the C macro has the same value)
EFM_BLOCK = 4

_KERNEL_SOURCE = r"""
#include <math.h>
/* EFM springs of one fixed mesh against n_spheres spheres; the law and layouts are in hil_sim/efm.py.
   in:  per sphere c[3] r v[3] w[3] ref[3];  par: k c_d mu_s mu_d mu_v v_tr;
   out: per sphere F[3] T[3] P[3] E n.
   Returns the number of force-carrying springs, or -(s+1) if sphere s has a non-finite input or r <= 0
   (then nothing is written for it or any later sphere).
   efm_contact_blocked: the same, with the faces in consecutive blocks of EFM_BLOCK (n_blocks > 0; blocks:
   6 rows of n_blocks, the lo x/y/z then hi x/y/z of each block's face centroids): a block whose box is at
   least r (1 + 1e-9) from the centre is skipped whole. Exact: every face in it has d2 >= (box
   distance)^2 > r^2 (floating-point subtraction, squaring and addition are monotone; the margin covers
   any contraction), which the face loop skips too, so the faces that count are visited in the same
   order and the results are bitwise efm_contact's. The box test runs over all blocks at once
   (vectorised); meshes of more than EFM_MAX_BLOCKS blocks take the plain loop. */
#define EFM_BLOCK 4
#define EFM_MAX_BLOCKS 4096
#pragma GCC push_options
#pragma GCC optimize ("O3", "finite-math-only", "no-signed-zeros")   /* inputs are checked finite first */
__attribute__((target_clones("avx2", "default")))
void efm_block_dist2(int nb, const double *bx, double cx, double cy, double cz, double *dist2)
{
    const double *lx = bx, *ly = bx + nb, *lz = bx + 2 * nb, *hx = bx + 3 * nb, *hy = bx + 4 * nb, *hz = bx + 5 * nb;
    for (int k = 0; k < nb; ++k) {
        double ex = lx[k] - cx, ey = ly[k] - cy, ez = lz[k] - cz;      /* distance to the box per axis */
        const double gx = cx - hx[k], gy = cy - hy[k], gz = cz - hz[k];
        ex = ex > gx ? ex : gx; ey = ey > gy ? ey : gy; ez = ez > gz ? ez : gz;
        ex = ex > 0.0 ? ex : 0.0; ey = ey > 0.0 ? ey : 0.0; ez = ez > 0.0 ? ez : 0.0;
        dist2[k] = ex * ex + ey * ey + ez * ez;
    }
}
#pragma GCC pop_options

int efm_contact_blocked(int n_faces, const double *cen, const double *area, const double *lo, const double *hi,
                        int n_blocks, const double *blocks, int n_spheres, const double *in, const double *par,
                        double *out)
{
    if (n_blocks > EFM_MAX_BLOCKS) n_blocks = 0;
    const int bsize = n_blocks > 0 ? EFM_BLOCK : n_faces;
    if (n_blocks <= 0) n_blocks = 1;
    double bd2[EFM_MAX_BLOCKS];     /* squared distance from the sphere centre to each block's box */
    const double k = par[0], cd = par[1], mus = par[2], mud = par[3], muv = par[4], vtr = par[5];
    int total = 0;
    for (int s = 0; s < n_spheres; ++s) {
        const double *q = in + 13 * s;
        double *o = out + 11 * s;
        for (int j = 0; j < 13; ++j)
            if (!isfinite(q[j])) return -(s + 1);
        if (!(q[3] > 0.0)) return -(s + 1);
        const double cx = q[0], cy = q[1], cz = q[2], r = q[3], r2 = q[3] * q[3];
        double F[3] = {0, 0, 0}, T[3] = {0, 0, 0}, P[3] = {0, 0, 0}, wsum = 0, E = 0;
        int n = 0;
        int near = cx + r > lo[0] && cx - r < hi[0] && cy + r > lo[1] && cy - r < hi[1]
                   && cz + r > lo[2] && cz - r < hi[2];
        const double r2m = r2 * (1.0 + 1e-9);
        if (near && bsize != n_faces) efm_block_dist2(n_blocks, blocks, cx, cy, cz, bd2);
        for (int bk = 0; near && bk < n_blocks; ++bk) {
          if (bsize != n_faces && !(bd2[bk] < r2m)) continue;
          const int i1 = (bk + 1) * bsize < n_faces ? (bk + 1) * bsize : n_faces;
          for (int i = bk * bsize; i < i1; ++i) {
            const double rx = cen[3 * i] - cx, ry = cen[3 * i + 1] - cy, rz = cen[3 * i + 2] - cz;
            const double d2 = rx * rx + ry * ry + rz * rz;
            if (!(d2 < r2) || d2 <= 0.0) continue;
            const double dist = sqrt(d2), depth = r - dist;
            const double ux = rx / dist, uy = ry / dist, uz = rz / dist;
            E += 0.5 * k * area[i] * depth * depth;
            const double ax = r * ux, ay = r * uy, az = r * uz;      /* contact point - centre */
            const double vx = q[4] + q[8] * az - q[9] * ay;
            const double vy = q[5] + q[9] * ax - q[7] * az;
            const double vz = q[6] + q[7] * ay - q[8] * ax;
            const double vn = vx * ux + vy * uy + vz * uz;
            const double f = k * area[i] * depth * (1.0 + cd * vn);
            if (!(f > 0.0)) continue;
            double fx = -f * ux, fy = -f * uy, fz = -f * uz;
            const double tx = vx - vn * ux, ty = vy - vn * uy, tz = vz - vn * uz;
            const double slip = sqrt(tx * tx + ty * ty + tz * tz);
            if (slip > 0.0) {
                const double x = slip / vtr;
                const double ff = f * ((x < 1.0 ? x : 1.0) * (mud + 2.0 * (mus - mud) / (1.0 + x * x))
                                       + muv * slip) / slip;
                fx -= ff * tx; fy -= ff * ty; fz -= ff * tz;
            }
            const double px = cx + ax, py = cy + ay, pz = cz + az;
            F[0] += fx; F[1] += fy; F[2] += fz;
            const double lx = px - q[10], ly = py - q[11], lz = pz - q[12];
            T[0] += ly * fz - lz * fy; T[1] += lz * fx - lx * fz; T[2] += lx * fy - ly * fx;
            const double m = sqrt(fx * fx + fy * fy + fz * fz);
            P[0] += m * px; P[1] += m * py; P[2] += m * pz; wsum += m;
            ++n;
          }
        }
        o[0] = F[0]; o[1] = F[1]; o[2] = F[2]; o[3] = T[0]; o[4] = T[1]; o[5] = T[2];
        if (wsum > 0.0) { o[6] = P[0] / wsum; o[7] = P[1] / wsum; o[8] = P[2] / wsum; }
        else { o[6] = cx; o[7] = cy; o[8] = cz; }
        o[9] = E; o[10] = (double)n;
        total += n;
    }
    return total;
}

int efm_contact(int n_faces, const double *cen, const double *area, const double *lo, const double *hi,
                int n_spheres, const double *in, const double *par, double *out)
{
    return efm_contact_blocked(n_faces, cen, area, lo, hi, 0, 0, n_spheres, in, par, out);
}
"""

_KERNEL: ctypes.CDLL | None = None
_KERNEL_ERROR: str | None = None


def _kernel_cache_dir() -> Path:
    return cache_dir("AFO_EFM_CACHE", "efm")


def _load_kernel() -> ctypes.CDLL | None:
    """Build (once per source version, into the cache folder) and load the C kernel; None if impossible."""
    global _KERNEL, _KERNEL_ERROR
    if _KERNEL is not None or _KERNEL_ERROR is not None:
        return _KERNEL
    try:
        lib_path = build_library("efm_kernel", _KERNEL_SOURCE, ("-O2",), _kernel_cache_dir())
        lib = ctypes.CDLL(str(lib_path))
        fn = lib.efm_contact
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_int] + [ctypes.c_void_p] * 4 + [ctypes.c_int] + [ctypes.c_void_p] * 3
        fb = lib.efm_contact_blocked
        fb.restype = ctypes.c_int
        fb.argtypes = ([ctypes.c_int] + [ctypes.c_void_p] * 4 + [ctypes.c_int, ctypes.c_void_p, ctypes.c_int]
                       + [ctypes.c_void_p] * 3)
        _KERNEL = lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        _KERNEL_ERROR = f"{exc} {detail.decode(errors='replace')[:500]}".strip()
    return _KERNEL


def compiled_kernel_available() -> bool:
    """True when the C kernel could be built and loaded here."""
    return _load_kernel() is not None


class EfmBatch:
    """Preallocated inputs and outputs for S spheres on one `EfmMesh`: the allocation-free per-step path.

    Write the input views (mesh frame, SI), call `run()`, read the output views; the views stay valid and
    are overwritten by the next `run()`. Inputs: `centers` (S, 3) m, `radii` (S,) m, `velocities` (S, 3)
    m/s, `angular_velocities` (S, 3) rad/s (relative to the mesh), `ref_points` (S, 3) m (torque about).
    Outputs: `force`, `torque`, `point` (S, 3), `potential_energy` (S,), `springs` (S,) float counts.
    """

    def __init__(self, mesh: EfmMesh, n_spheres: int) -> None:
        if not (isinstance(n_spheres, int) and n_spheres >= 1):
            raise ValueError(f"n_spheres must be an int >= 1, got {n_spheres!r}")
        self.mesh = mesh
        self.n_spheres = n_spheres
        self.inputs = np.zeros((n_spheres, _N_IN))
        self.outputs = np.zeros((n_spheres, _N_OUT))
        i, o = self.inputs, self.outputs
        self.centers, self.radii, self.velocities = i[:, 0:3], i[:, 3], i[:, 4:7]
        self.angular_velocities, self.ref_points = i[:, 7:10], i[:, 10:13]
        self.force, self.torque, self.point = o[:, 0:3], o[:, 3:6], o[:, 6:9]
        self.potential_energy, self.springs = o[:, 9], o[:, 10]
        if mesh._fn is not None:
            m = mesh
            self._args = (m.n_faces, m._addr_cen, m._addr_area, m._addr_lo, m._addr_hi, m.n_blocks,
                          m._addr_blocks, n_spheres, i.ctypes.data, m._addr_par, o.ctypes.data)

    def run(self) -> int:
        """Evaluate all spheres; returns the number of force-carrying springs. Raises ValueError (naming
        the sphere) on a non-finite input or a radius <= 0, leaving the outputs zero."""
        fn = self.mesh._fn_blocked
        if fn is not None:
            total = fn(*self._args)
            if total >= 0:
                return total
            self.outputs[:] = 0.0
            self._raise_bad(-total - 1)
        bad = ~np.all(np.isfinite(self.inputs), axis=1) | ~(self.inputs[:, 3] > 0.0)
        if np.any(bad):
            self.outputs[:] = 0.0
            self._raise_bad(int(np.flatnonzero(bad)[0]))
        self.outputs[:] = self.mesh._contact_numpy(self.inputs)
        return int(self.springs.sum())

    def _raise_bad(self, s: int) -> None:
        raise ValueError(
            f"EFM sphere {s}: inputs must be finite with radius > 0 m, got centre {self.centers[s].tolist()}, "
            f"radius {float(self.radii[s])!r}, velocity {self.velocities[s].tolist()}, angular velocity "
            f"{self.angular_velocities[s].tolist()}, ref point {self.ref_points[s].tolist()}; check the physics state"
        )


class EfmMesh:
    """A fixed EFM mesh with cached spring data (centroids, normals, areas) and its material parameters.

    backend: "auto" (C kernel if it builds, else numpy; env AFO_EFM_BACKEND overrides), "c" (required,
    raises if unavailable) or "numpy".
    """

    def __init__(
        self,
        vertices,
        faces,
        params: Mapping[str, float] | EfmParams = TABLE_I_EFM,
        backend: str | None = None,
    ) -> None:
        self.params = EfmParams.from_mapping(params)
        self.vertices, self.faces = _as_mesh(vertices, faces)
        centroids, normals, areas = face_geometry(self.vertices, self.faces)
        self.centroids = np.ascontiguousarray(centroids)
        self.normals = np.ascontiguousarray(normals)
        self.areas = np.ascontiguousarray(areas)
        self._lo = np.ascontiguousarray(self.centroids.min(axis=0))
        self._hi = np.ascontiguousarray(self.centroids.max(axis=0))
        self._pp = np.einsum("ij,ij->i", self.centroids, self.centroids)
        self._par = self.params.as_array()
        # the C kernel's face blocks (EFM_BLOCK consecutive faces): lo[3], hi[3] of their centroids
        nb = -(-len(self.centroids) // EFM_BLOCK)
        self._blocks = np.ascontiguousarray(np.array(
            [np.concatenate([self.centroids[i * EFM_BLOCK:(i + 1) * EFM_BLOCK].min(axis=0),
                             self.centroids[i * EFM_BLOCK:(i + 1) * EFM_BLOCK].max(axis=0)]) for i in range(nb)],
            dtype=float).reshape(nb, 6).T)                # (6, nb): lo x, y, z, hi x, y, z rows
        for a in (self.vertices, self.centroids, self.normals, self.areas, self._lo, self._hi, self._pp, self._par,
                  self._blocks):
            a.setflags(write=False)
        choice = (backend or os.environ.get("AFO_EFM_BACKEND") or "auto").lower()
        if choice not in ("auto", "c", "numpy"):
            raise ValueError(f"EFM backend must be 'auto', 'c' or 'numpy', got {choice!r}")
        kernel = _load_kernel() if choice in ("auto", "c") else None
        if choice == "c" and kernel is None:
            raise RuntimeError(f"EFM C kernel unavailable ({_KERNEL_ERROR}); install a C compiler or use 'numpy'")
        if choice == "auto" and kernel is None:
            warnings.warn(f"EFM C kernel unavailable ({_KERNEL_ERROR}); using the slower numpy path", stacklevel=2)
        self.backend = "c" if kernel is not None else "numpy"
        self._fn = kernel.efm_contact if kernel is not None else None
        self._fn_blocked = kernel.efm_contact_blocked if kernel is not None else None
        # Buffer addresses, looked up once (numpy's .ctypes.data costs about a microsecond per access).
        self._addr_cen, self._addr_area = self.centroids.ctypes.data, self.areas.ctypes.data
        self._addr_lo, self._addr_hi, self._addr_par = self._lo.ctypes.data, self._hi.ctypes.data, self._par.ctypes.data
        self._addr_blocks = self._blocks.ctypes.data
        self._batches: dict[int, EfmBatch] = {}

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_blocks(self) -> int:
        """Face blocks of the C kernel's culling (`EFM_BLOCK` consecutive faces each)."""
        return int(self._blocks.shape[1])

    def batch(self, n_spheres: int) -> EfmBatch:
        """A new preallocated batch for `n_spheres` spheres (see `EfmBatch`)."""
        return EfmBatch(self, n_spheres)

    def contact(self, centers, radii, velocities, angular_velocities=None, ref_point=None) -> EfmContact:
        """EFM on S spheres at once, mesh frame, SI; returns fresh arrays.

        centers (S, 3) m; radii (S,) or scalar m; velocities (S, 3) m/s of the centres relative to the
        mesh; angular_velocities (S, 3) rad/s relative to the mesh or None; ref_point (3,) or (S, 3) m,
        the point torques are taken about (None: each sphere's centre).
        """
        c = np.asarray(centers, dtype=np.float64)
        if c.ndim == 1:
            c = c[None, :]
        n = c.shape[0]
        b = self._batches.get(n)
        if b is None:
            b = self._batches[n] = EfmBatch(self, n)
        try:
            b.centers[:] = c
            b.radii[:] = radii
            b.velocities[:] = velocities
            b.angular_velocities[:] = 0.0 if angular_velocities is None else angular_velocities
            b.ref_points[:] = c if ref_point is None else ref_point
        except ValueError as exc:
            raise ValueError(
                f"EFM contact inputs must be centers (S,3), radii (S,), velocities (S,3), angular_velocities "
                f"(S,3), ref_point (3,) or (S,3) with S={n}: {exc}"
            ) from exc
        b.run()
        out = b.outputs.copy()
        return EfmContact(
            force=out[:, 0:3], torque=out[:, 3:6], point=out[:, 6:9],
            n_springs=out[:, 10].astype(np.int64), potential_energy=out[:, 9],
        )

    def _contact_numpy(self, inputs: np.ndarray) -> np.ndarray:
        """Vectorised numpy twin of the C kernel over all spheres at once: (S, 13) -> (S, 11)."""
        n = inputs.shape[0]
        c, r, vel, omega, ref = inputs[:, 0:3], inputs[:, 3], inputs[:, 4:7], inputs[:, 7:10], inputs[:, 10:13]
        out = np.zeros((n, _N_OUT))
        out[:, 6:9] = c
        # Broad phase on the expanded |p - c|^2 with a margin; the exact test follows on the survivors.
        approx = self._pp[:, None] - 2.0 * (self.centroids @ c.T) + np.einsum("ij,ij->i", c, c)[None, :]
        fi, si = np.nonzero(approx < (r * r)[None, :] * (1.0 + 1e-9) + 1e-12)
        if fi.size == 0:
            return out
        rel = self.centroids[fi] - c[si]
        d2 = np.einsum("ij,ij->i", rel, rel)
        ok = (d2 < (r * r)[si]) & (d2 > 0.0)
        fi, si, rel, d2 = fi[ok], si[ok], rel[ok], d2[ok]
        if fi.size == 0:
            return out
        p = self.params
        rs = r[si]
        dist = np.sqrt(d2)
        u = rel / dist[:, None]
        depth = rs - dist
        area = self.areas[fi]
        onehot = (si[None, :] == np.arange(n)[:, None]).astype(np.float64)  # (S, K) sums per sphere
        out[:, 9] = onehot @ (0.5 * p.stiffness * area * depth * depth)
        arm = rs[:, None] * u
        v = vel[si] + _cross(omega[si], arm)
        vn = np.einsum("ij,ij->i", v, u)
        f = p.stiffness * area * depth * (1.0 + p.dissipation * vn)
        keep = f > 0.0
        if not np.any(keep):
            return out
        si, u, v, vn, f, arm, onehot = si[keep], u[keep], v[keep], vn[keep], f[keep], arm[keep], onehot[:, keep]
        vt = v - vn[:, None] * u
        slip = np.sqrt(np.einsum("ij,ij->i", vt, vt))
        x = slip / p.transition_velocity
        mu = np.minimum(x, 1.0) * (
            p.dynamic_friction + 2.0 * (p.static_friction - p.dynamic_friction) / (1.0 + x * x)
        ) + p.viscous_friction * slip
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(slip > 0.0, f * mu / slip, 0.0)
        forces = -f[:, None] * u - ratio[:, None] * vt
        points = c[si] + arm
        out[:, 0:3] = onehot @ forces
        out[:, 3:6] = onehot @ _cross(points - ref[si], forces)
        mag = np.sqrt(np.einsum("ij,ij->i", forces, forces))
        wsum = onehot @ mag
        touched = wsum > 0.0
        out[touched, 6:9] = (onehot @ (mag[:, None] * points))[touched] / wsum[touched, None]
        out[:, 10] = onehot.sum(axis=1)
        return out

    def force(self, center, radius: float, velocity, angular_velocity=None) -> np.ndarray:
        """Force (3,) N on one sphere; same result as `elastic_foundation_force` on this mesh."""
        w = None if angular_velocity is None else np.asarray(angular_velocity, dtype=np.float64)[None, :]
        return self.contact(
            np.asarray(center, dtype=np.float64)[None, :], radius,
            np.asarray(velocity, dtype=np.float64)[None, :], w,
        ).force[0]
