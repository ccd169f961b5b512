"""Orthosis (Lower) cuff: a curved shell segment around the shank, as a closed triangle mesh.

The cuff is the part of the orthosis that the two shank contact spheres press against (pHRI through the
elastic foundation model, `hil_sim.efm`). It is a piece of a thick-walled cylinder around the shank axis.

Cuff (mesh) frame, units m:
  origin  on the cylinder (shank) axis, at the cuff's mid-height;
  +y      along the axis, proximal (toward the knee);
  +x      from the axis through the middle of the cuff arc: the cuff-surface normal of Fig. 2
          (the inner surface at the cuff centre faces -x, toward the shank);
  +z      = x cross y.
This is the orthosis local x/y frame in which pHRI is reported (`cuff_fx`, `cuff_fy`).

The mesh is closed, oriented and edge-manifold (Simbody's `ContactGeometry::TriangleMesh`, which OpenSim's
`ContactMesh` builds, requires that): the inner wall's normals point toward the shank axis, the outer
wall's away from it, plus the four rims. Quads are split along alternating (checkerboard) diagonals so the
mesh is mirror-symmetric about the x-y and x-z planes when `n_arc` and `n_height` are even.

Regenerate the committed asset with `python -m hil_sim.cuff_mesh` (deterministic, byte for byte).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ASSET_DIR = Path(__file__).resolve().parent / "assets" / "orthosis"
CUFF_OBJ_NAME = "cuff_lower.obj"
CUFF_META_NAME = "cuff_lower.json"


@dataclass(frozen=True)
class CuffSpec:
    """Geometry of the cuff shell. Lengths in m, angles in degrees.

    inner_radius: radius of the wall touching the shank (a little larger than the shank spheres reach).
    thickness:    wall thickness (outer radius = inner_radius + thickness).
    height:       extent along the shank axis (y), centred on the origin.
    arc_deg:      angular extent of the shell around the axis, centred on +x (0 < arc_deg < 360).
    n_arc:        cells around the arc; n_height: cells along the axis (even for a symmetric mesh).
    """

    inner_radius: float = 0.060
    thickness: float = 0.004
    height: float = 0.100
    arc_deg: float = 120.0
    n_arc: int = 12
    n_height: int = 8

    def __post_init__(self) -> None:
        for name in ("inner_radius", "thickness", "height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"CuffSpec.{name} must be a positive finite length in m, got {value!r}")
        if not (0.0 < self.arc_deg < 360.0):
            raise ValueError(f"CuffSpec.arc_deg must be in (0, 360) degrees, got {self.arc_deg!r}")
        for name in ("n_arc", "n_height"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"CuffSpec.{name} must be an int >= 1, got {value!r}")

    @property
    def outer_radius(self) -> float:
        """Outer wall radius, m."""
        return self.inner_radius + self.thickness

    @property
    def n_faces(self) -> int:
        """Triangle count: two walls plus four rims."""
        return 2 * (2 * self.n_arc * self.n_height) + 2 * (2 * self.n_arc) + 2 * (2 * self.n_height)


def _wall_vertices(radius: float, spec: CuffSpec) -> np.ndarray:
    """Grid of wall vertices, shape ((n_height+1)*(n_arc+1), 3), row-major in (height, arc)."""
    half = math.radians(spec.arc_deg) / 2.0
    theta = np.linspace(-half, half, spec.n_arc + 1)
    y = np.linspace(-spec.height / 2.0, spec.height / 2.0, spec.n_height + 1)
    tt, yy = np.meshgrid(theta, y)  # (n_height+1, n_arc+1)
    return np.stack([radius * np.cos(tt), yy, radius * np.sin(tt)], axis=-1).reshape(-1, 3)


def _quad_triangles(a: int, b: int, c: int, d: int, flip: bool) -> list[tuple[int, int, int]]:
    """Two triangles of the quad a-b-c-d (counter-clockwise seen from outside); `flip` picks the diagonal."""
    if flip:
        return [(a, b, d), (b, c, d)]
    return [(a, b, c), (a, c, d)]


def cuff_mesh(spec: CuffSpec | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 in m, cuff frame, and faces (F, 3) int64, counter-clockwise seen from outside."""
    spec = spec or CuffSpec()
    na, nh = spec.n_arc, spec.n_height
    cols = na + 1
    inner = _wall_vertices(spec.inner_radius, spec)
    outer = _wall_vertices(spec.outer_radius, spec)
    n_wall = inner.shape[0]
    vertices = np.concatenate([inner, outer])

    def vi(j: int, i: int) -> int:  # inner wall vertex at height row j, arc column i
        return j * cols + i

    def vo(j: int, i: int) -> int:  # outer wall vertex
        return n_wall + j * cols + i

    faces: list[tuple[int, int, int]] = []
    for j in range(nh):
        for i in range(na):
            flip = (i + j) % 2 == 1
            # Outer wall, seen from outside (from +radial): arc (increasing theta) then up is clockwise
            # about the outward normal, so walk up first.
            faces += _quad_triangles(vo(j, i), vo(j + 1, i), vo(j + 1, i + 1), vo(j, i + 1), flip)
            # Inner wall, seen from the shank axis: the opposite order.
            faces += _quad_triangles(vi(j, i), vi(j, i + 1), vi(j + 1, i + 1), vi(j + 1, i), flip)
    for i in range(na):
        flip = i % 2 == 1
        # Bottom rim (y = -height/2), seen from below.
        faces += _quad_triangles(vi(0, i), vo(0, i), vo(0, i + 1), vi(0, i + 1), flip)
        # Top rim (y = +height/2), seen from above.
        faces += _quad_triangles(vi(nh, i), vi(nh, i + 1), vo(nh, i + 1), vo(nh, i), flip)
    for j in range(nh):
        flip = j % 2 == 1
        # End at theta = -arc/2 and at theta = +arc/2.
        faces += _quad_triangles(vi(j, 0), vi(j + 1, 0), vo(j + 1, 0), vo(j, 0), flip)
        faces += _quad_triangles(vi(j, na), vo(j, na), vo(j + 1, na), vi(j + 1, na), flip)
    return vertices, np.asarray(faces, dtype=np.int64)


def shank_sphere_centers(spec: CuffSpec, sphere_radius: float, preload: float = 0.0) -> np.ndarray:
    """Two shank contact-sphere centres (2, 3), m, cuff frame: at y = -/+ height/4 on the x axis, placed
    so each sphere just touches the inner wall at the cuff centre line (`preload` m deeper, >= 0)."""
    if not (0.0 < sphere_radius < spec.inner_radius):
        raise ValueError(
            f"sphere_radius must be in (0, inner_radius={spec.inner_radius}) m, got {sphere_radius!r}"
        )
    x = spec.inner_radius - sphere_radius + preload
    return np.array([[x, -spec.height / 4.0, 0.0], [x, spec.height / 4.0, 0.0]])


def obj_text(vertices: np.ndarray, faces: np.ndarray, comment: str = "") -> str:
    """Wavefront OBJ text: lossless vertices (17 significant digits), 1-based triangle faces."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines += [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in np.asarray(vertices, dtype=float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces, dtype=np.int64)]
    return "\n".join(lines) + "\n"


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangle faces (F, 3, 0-based) from an OBJ file (v and f lines only)."""
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    for number, raw in enumerate(Path(path).read_text().splitlines(), start=1):
        parts = raw.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] == "v":
            vertices.append([float(p) for p in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            if len(idx) != 3:
                raise ValueError(f"{path}:{number}: only triangle faces are supported, got {len(idx)} vertices")
            faces.append([i - 1 if i > 0 else len(vertices) + i for i in idx])
    if not vertices or not faces:
        raise ValueError(f"{path}: no 'v' or 'f' lines; is this a Wavefront OBJ triangle mesh?")
    return np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)


def write_cuff_assets(out_dir: str | Path = ASSET_DIR, spec: CuffSpec | None = None) -> tuple[Path, Path]:
    """Write `cuff_lower.obj` and its `cuff_lower.json` (spec, counts, sha256) into `out_dir`."""
    spec = spec or CuffSpec()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vertices, faces = cuff_mesh(spec)
    comment = (
        "Orthosis (Lower) cuff shell, generated by hil_sim.cuff_mesh (do not edit by hand).\n"
        "Units m; cuff frame: y along the shank axis (proximal), x through the cuff centre."
    )
    text = obj_text(vertices, faces, comment)
    obj_path = out / CUFF_OBJ_NAME
    obj_path.write_text(text)
    meta = {
        "spec": asdict(spec),
        "units": "m, degrees",
        "frame": "origin on shank axis at mid-height; +y proximal along axis; +x through cuff centre",
        "n_vertices": int(vertices.shape[0]),
        "n_faces": int(faces.shape[0]),
        "obj_sha256": hashlib.sha256(text.encode()).hexdigest(),
    }
    meta_path = out / CUFF_META_NAME
    meta_path.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return obj_path, meta_path


def load_cuff_mesh(path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The committed cuff mesh (vertices m, faces) from `hil_sim/assets/orthosis/cuff_lower.obj`."""
    path = Path(path) if path is not None else ASSET_DIR / CUFF_OBJ_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing; regenerate it with `python -m hil_sim.cuff_mesh`")
    return read_obj(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write the Orthosis (Lower) cuff mesh (OBJ + JSON).")
    parser.add_argument("--out", default=str(ASSET_DIR), help="output folder (default: the package asset)")
    defaults = CuffSpec()
    parser.add_argument("--inner-radius", type=float, default=defaults.inner_radius, help="m")
    parser.add_argument("--thickness", type=float, default=defaults.thickness, help="m")
    parser.add_argument("--height", type=float, default=defaults.height, help="m")
    parser.add_argument("--arc-deg", type=float, default=defaults.arc_deg, help="degrees")
    parser.add_argument("--n-arc", type=int, default=defaults.n_arc)
    parser.add_argument("--n-height", type=int, default=defaults.n_height)
    args = parser.parse_args(argv)
    spec = CuffSpec(args.inner_radius, args.thickness, args.height, args.arc_deg, args.n_arc, args.n_height)
    obj_path, meta_path = write_cuff_assets(args.out, spec)
    print(json.dumps({"obj": str(obj_path), "meta": str(meta_path), "n_faces": spec.n_faces}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
