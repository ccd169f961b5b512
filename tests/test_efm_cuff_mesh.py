"""The generated Orthosis (Lower) cuff mesh: closed, oriented, symmetric, deterministic, loadable."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest

from hil_sim.cuff_mesh import (
    ASSET_DIR,
    CUFF_META_NAME,
    CUFF_OBJ_NAME,
    CuffSpec,
    cuff_mesh,
    load_cuff_mesh,
    main,
    read_obj,
    shank_sphere_centers,
)
from hil_sim.efm import EfmMesh, face_geometry

SPEC = CuffSpec()


def test_mesh_is_closed_oriented_and_a_few_hundred_faces():
    v, f = cuff_mesh(SPEC)
    assert f.shape[0] == SPEC.n_faces and 200 <= f.shape[0] <= 1000
    directed = Counter((int(a), int(b)) for tri in f for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])))
    assert all(n == 1 for n in directed.values()), "a directed edge is used twice: inconsistent orientation"
    assert all((b, a) in directed for a, b in directed), "an edge has one face only: the mesh is open"
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    exact = math.radians(SPEC.arc_deg) / 2.0 * (SPEC.outer_radius**2 - SPEC.inner_radius**2) * SPEC.height
    assert 0.98 * exact < volume < exact  # positive: outward normals; chords cut a little off


def test_inner_wall_faces_the_shank_and_outer_wall_faces_away():
    v, f = cuff_mesh(SPEC)
    cen, nrm, _ = face_geometry(v, f)
    radial = cen.copy()
    radial[:, 1] = 0.0
    rad = np.linalg.norm(radial, axis=1)
    radial /= rad[:, None]
    dot = np.einsum("ij,ij->i", nrm, radial)
    inner = rad < SPEC.inner_radius + 1e-3
    outer = rad > SPEC.outer_radius - 1e-3
    walls = np.abs(np.abs(cen[:, 1]) - SPEC.height / 2) > 1e-9  # not on the top/bottom rims
    assert np.all(dot[inner & walls] < -0.95) and np.all(dot[outer & walls] > 0.95)
    assert (inner & walls).sum() == 2 * SPEC.n_arc * SPEC.n_height
    # The cuff centre is on +x: its inner wall there faces -x.
    centre = np.argmin(np.linalg.norm(cen - [SPEC.inner_radius, 0.0, 0.0], axis=1))
    assert nrm[centre][0] < -0.95


def test_mesh_is_mirror_symmetric():
    v, f = cuff_mesh(SPEC)
    cen, _, _ = face_geometry(v, f)
    key = {tuple(np.round(c, 12)) for c in cen}
    for flip in ([1, 1, -1], [1, -1, 1]):
        assert {tuple(np.round(c * flip, 12) + 0.0) for c in cen} == {k for k in key}


def test_committed_asset_is_what_the_generator_writes(tmp_path):
    assert main(["--out", str(tmp_path)]) == 0
    assert (tmp_path / CUFF_OBJ_NAME).read_bytes() == (ASSET_DIR / CUFF_OBJ_NAME).read_bytes(), (
        "hil_sim/assets/orthosis/cuff_lower.obj is stale: run `python -m hil_sim.cuff_mesh`"
    )
    meta = json.loads((ASSET_DIR / CUFF_META_NAME).read_text())
    assert meta["spec"] == {k: getattr(SPEC, k) for k in meta["spec"]} and meta["n_faces"] == SPEC.n_faces
    v, f = load_cuff_mesh()
    v2, f2 = cuff_mesh(SPEC)
    assert np.array_equal(v, v2) and np.array_equal(f, f2)  # lossless OBJ round trip


def test_other_specs_and_bad_specs(tmp_path):
    spec = CuffSpec(inner_radius=0.05, thickness=0.003, height=0.08, arc_deg=150.0, n_arc=10, n_height=6)
    assert main(["--out", str(tmp_path), "--inner-radius", "0.05", "--thickness", "0.003", "--height", "0.08",
                 "--arc-deg", "150", "--n-arc", "10", "--n-height", "6"]) == 0
    v, f = read_obj(tmp_path / CUFF_OBJ_NAME)
    assert f.shape[0] == spec.n_faces
    np.testing.assert_array_equal(v, cuff_mesh(spec)[0])
    for bad in (dict(inner_radius=0.0), dict(arc_deg=360.0), dict(n_arc=0), dict(thickness=float("nan"))):
        with pytest.raises(ValueError, match="CuffSpec"):
            CuffSpec(**bad)
    (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    with pytest.raises(ValueError, match="triangle"):
        read_obj(tmp_path / "quad.obj")
    with pytest.raises(FileNotFoundError, match="regenerate"):
        load_cuff_mesh(tmp_path / "missing.obj")


def test_shank_spheres_touch_the_inner_wall():
    v, f = load_cuff_mesh()
    mesh = EfmMesh(v, f)
    touching = shank_sphere_centers(SPEC, 0.05)
    res = mesh.contact(touching, 0.05, np.zeros((2, 3)))
    assert np.all(res.n_springs == 0)  # just touching at the wall's lines, springs sit on chords outside
    pressed = mesh.contact(shank_sphere_centers(SPEC, 0.05, preload=0.001), 0.05, np.zeros((2, 3)))
    assert np.all(pressed.force[:, 0] < -50.0)
    np.testing.assert_allclose(pressed.force[0], pressed.force[1] * [1, -1, 1], rtol=1e-9, atol=1e-9)  # mirror y
    with pytest.raises(ValueError, match="sphere_radius"):
        shank_sphere_centers(SPEC, 0.07)


def test_mujoco_loads_the_cuff_mesh():
    mujoco = pytest.importorskip("mujoco")
    xml = f"""<mujoco><asset><mesh name="cuff" file="{ASSET_DIR / CUFF_OBJ_NAME}"/></asset>
      <worldbody><body><geom type="mesh" mesh="cuff" contype="0" conaffinity="0" mass="0.29"/></body></worldbody>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nmesh == 1 and model.mesh_facenum[0] == SPEC.n_faces
