"""Hunt-Crossley sphere-on-ground contact with OpenSim/Simbody `HuntCrossleyForce` semantics (pure numpy).

For a sphere of radius R penetrating the ground plane z = 0 by x = R - z_center (m), with both surfaces
given the same parameters (as OpenSim's `HuntCrossleyForce::ContactParameters` does):

* Simbody stores each surface's stiffness as k^(2/3) and combines two surfaces in series, so the
  effective k' = k^(2/3) / 2; Hertz force fH = 4/3 * k' * x * sqrt(R * k' * x) (N).
* Hunt-Crossley dissipation: f = fH * (1 + 1.5 * c * v), v = approach speed (m/s, > 0 closing), f >= 0.
* Friction (Stribeck-like with the transition velocity vt): for slip speed vs,
  mu = min(vs/vt, 1) * (ud + 2 (us - ud) / (1 + (vs/vt)^2)) + uv * vs, friction = mu * f against the slip.
  (Simbody multiplies by the unclamped f; we use the clamped one so a separating sphere has no friction.)
* The force acts at the middle of the overlap: centre - (R - x/2) * n.

Frames: world, z up. Units: N, m, m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HuntCrossleyParams:
    """Table I, Hunt-Crossley column (stiffness in N/m^2 as OpenSim quotes it, dissipation s/m)."""

    stiffness: float = 3067776.0
    dissipation: float = 2.0
    static_friction: float = 0.8
    dynamic_friction: float = 0.8
    viscous_friction: float = 0.5
    transition_velocity: float = 0.2

    def __post_init__(self) -> None:
        for name in ("stiffness", "transition_velocity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HuntCrossleyParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("dissipation", "static_friction", "dynamic_friction", "viscous_friction"):
            if getattr(self, name) < 0:
                raise ValueError(f"HuntCrossleyParams.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def effective_stiffness(self) -> float:
        """k' = k^(2/3) / 2: two equal surfaces in series, Simbody's convention."""
        return 0.5 * self.stiffness ** (2.0 / 3.0)


def contact_points(centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Penetration depth x (n,) m (negative = no contact) and force application points (n,3) m."""
    depth = radii - centers[:, 2]
    points = centers.copy()
    points[:, 2] = 0.5 * (centers[:, 2] - radii)   # centre - (R - x/2) along z: the overlap's middle
    return depth, points


def hunt_crossley_forces(depth: np.ndarray, radii: np.ndarray, point_velocity: np.ndarray,
                         params: HuntCrossleyParams, out: np.ndarray | None = None,
                         max_damping: float | None = None) -> np.ndarray:
    """Ground reaction on each sphere (n,3) N, world frame; zero where depth <= 0.

    depth: (n,) m; radii: (n,) m; point_velocity: (n,3) m/s of the sphere's material point at the
    contact point. `out` may be a preallocated (n,3) array.
    max_damping (N*s/m, None = the exact law): numerical guard for explicit time stepping. The
    velocity slopes of the dissipation (1.5 c fH) and of the friction (f mu / v_slip) are capped at
    this value, so an impact spike cannot make the explicit step unstable. With the plant's default
    (10 kg / dt) it only acts above ~1 kN per sphere, i.e. not in normal gait.
    """
    k = params.effective_stiffness
    x = np.maximum(depth, 0.0)
    fh = (4.0 / 3.0) * k * x * np.sqrt(radii * k * x)
    slope = 1.5 * params.dissipation * fh
    if max_damping is not None:
        np.minimum(slope, max_damping, out=slope)
    f = fh - slope * point_velocity[:, 2]
    np.maximum(f, 0.0, out=f)
    vx = point_velocity[:, 0]
    vy = point_velocity[:, 1]
    vs = np.sqrt(vx * vx + vy * vy)
    vrel = vs / params.transition_velocity
    us, ud, uv = params.static_friction, params.dynamic_friction, params.viscous_friction
    mu = np.minimum(vrel, 1.0) * (ud + 2.0 * (us - ud) / (1.0 + vrel * vrel)) + uv * vs
    scale = np.divide(f * mu, vs, out=np.zeros_like(vs), where=vs > 0.0)
    if max_damping is not None:
        np.minimum(scale, max_damping, out=scale)
    if out is None:
        out = np.empty((depth.shape[0], 3))
    out[:, 0] = -scale * vx
    out[:, 1] = -scale * vy
    out[:, 2] = f
    return out


def hunt_crossley_scalar(depth: float, radius: float, vx: float, vy: float, vz: float, k_eff: float,
                         dissipation: float, us: float, ud: float, uv: float, vt: float,
                         max_damping: float = math.inf) -> tuple[float, float, float]:
    """One sphere, plain floats (the plant's per-step fast path; same law as `hunt_crossley_forces`).

    k_eff = `HuntCrossleyParams.effective_stiffness`; returns (fx, fy, fz) N on the sphere, world.
    """
    if depth <= 0.0:
        return 0.0, 0.0, 0.0
    fh = 1.3333333333333333 * k_eff * depth * math.sqrt(radius * k_eff * depth)
    slope = 1.5 * dissipation * fh
    if slope > max_damping:
        slope = max_damping
    f = fh - slope * vz
    if f <= 0.0:
        return 0.0, 0.0, 0.0
    vs = math.sqrt(vx * vx + vy * vy)
    if vs == 0.0:
        return 0.0, 0.0, f
    x = vs / vt
    mu = (x if x < 1.0 else 1.0) * (ud + 2.0 * (us - ud) / (1.0 + x * x)) + uv * vs
    scale = f * mu / vs
    if scale > max_damping:
        scale = max_damping
    return -scale * vx, -scale * vy, f


def hertz_depth_for_load(load: float, radius: float, params: HuntCrossleyParams) -> float:
    """Static penetration (m) at which one sphere carries `load` N (inverse of the Hertz law)."""
    if load <= 0:
        return 0.0
    k = params.effective_stiffness
    return float((load / ((4.0 / 3.0) * k ** 1.5 * np.sqrt(radius))) ** (2.0 / 3.0))
