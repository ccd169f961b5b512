"""hil_sim.efm against OpenSim's own ElasticFoundationForce (stored cases, and live when opensim is here)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from hil_sim.cuff_mesh import load_cuff_mesh
from hil_sim.efm import EfmMesh, EfmParams, elastic_foundation_force, shift_torque

FIXTURE_DIR = Path(__file__).resolve().parent / "fixtures" / "efm"
RTOL = 1e-6  # agreement target on forces (observed: ~1e-12 at worst)


def _reference_module():
    spec = importlib.util.spec_from_file_location("efm_opensim_reference", FIXTURE_DIR / "opensim_reference.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


REF = _reference_module()
DOC = json.loads((FIXTURE_DIR / "opensim_cases.json").read_text())
MESHES = {"cuff_lower": load_cuff_mesh(), "box": REF.box_mesh()}


def rel_err(ours: np.ndarray, theirs: np.ndarray, floor: float) -> float:
    return float(np.linalg.norm(np.asarray(ours) - theirs) / max(float(np.linalg.norm(theirs)), floor))


def in_mesh_frame(case: dict) -> tuple[np.ndarray, ...]:
    """Sphere centre, relative velocity, relative angular velocity and torque reference point in the mesh
    frame, and the mesh rotation R (mesh -> ground), following the recipe in hil_sim.efm's docstring."""
    c_w, v_s = np.array(case["sphere_center"]), np.array(case["sphere_velocity"])
    w_s, origin = np.array(case["angular_velocity"]), np.array(case["body_origin"])
    if "mesh_rotation" not in case:  # mesh fixed to ground: mesh frame = ground
        return c_w, v_s, w_s, origin, np.eye(3)
    rot, x_m = np.array(case["mesh_rotation"]), np.array(case["mesh_origin"])
    v_m, w_m = np.array(case["mesh_velocity"]), np.array(case["mesh_angular_velocity"])
    v_mesh_at_centre = v_m + np.cross(w_m, c_w - x_m)
    return rot.T @ (c_w - x_m), rot.T @ (v_s - v_mesh_at_centre), rot.T @ (w_s - w_m), rot.T @ (origin - x_m), rot


def check_case(case: dict) -> None:
    v, f = MESHES[case["mesh"]]
    params = EfmParams(**case["params"])
    force_ref = np.array(case["force_on_sphere"])
    centre, vel, omega, origin, rot = in_mesh_frame(case)
    pure = rot @ elastic_foundation_force(v, f, centre, case["radius"], vel, case["params"], omega)
    res = EfmMesh(v, f, params).contact(centre[None], case["radius"], vel[None], omega[None], origin)
    force, torque = rot @ res.force[0], rot @ res.torque[0]
    if np.linalg.norm(force_ref) == 0.0:
        assert np.linalg.norm(pure) == 0.0 and np.linalg.norm(force) == 0.0, case["name"]
    else:
        assert rel_err(pure, force_ref, 1e-9) <= RTOL, case["name"]
        assert rel_err(force, force_ref, 1e-9) <= RTOL, case["name"]
        # The mesh gets the opposite force (Newton's third law in OpenSim's record too).
        np.testing.assert_allclose(case["force_on_mesh"], -force_ref, rtol=1e-12)
    torque_ref = np.array(case["torque_on_body_about_origin"])
    assert rel_err(torque, torque_ref, 1e-9) <= RTOL, case["name"]
    if "torque_on_mesh_about_origin" in case:  # the reaction on the moving cuff, about its origin
        mesh_torque = -rot @ shift_torque(res.torque[0], res.force[0], origin, np.zeros(3))
        assert rel_err(mesh_torque, np.array(case["torque_on_mesh_about_origin"]), 1e-9) <= RTOL, case["name"]
    assert abs(res.potential_energy[0] - case["potential_energy"]) <= RTOL * max(case["potential_energy"], 1e-12)


def test_fixture_matches_the_committed_meshes():
    for name, text in REF.mesh_sources().items():
        assert DOC["meshes"][name]["sha256"] == hashlib.sha256(text.encode()).hexdigest(), (
            f"mesh {name!r} changed since the OpenSim fixture was made: regenerate it with "
            "`.venv/bin/python tests/fixtures/efm/opensim_reference.py`"
        )
    assert [c["name"] for c in DOC["cases"]] == [c.name for c in REF.build_cases()]


def test_fixture_covers_the_regimes():
    cases = DOC["cases"]
    by_cat = {}
    for c in cases:
        by_cat.setdefault(c["category"], []).append(c)
    for cat in ("no_contact", "normal", "dissipation", "friction", "spin", "edge", "multi", "box", "random", "moving_mesh"):
        assert by_cat.get(cat), f"no OpenSim case of category {cat!r}"
    slips = [np.linalg.norm(c["sphere_velocity"]) for c in by_cat["friction"]]
    tv = cases[0]["params"]["transition_velocity"]
    assert min(slips) < tv < max(slips)  # sliding below and above the transition velocity
    touching = [c for c in cases if np.linalg.norm(c["force_on_sphere"]) > 0]
    assert len(touching) >= 45


@pytest.mark.parametrize("case", DOC["cases"], ids=[c["name"] for c in DOC["cases"]])
def test_matches_opensim_fixture(case):
    check_case(case)


@pytest.mark.opensim
def test_matches_opensim_live():
    pytest.importorskip("opensim")
    live = REF.compute_cases(REF.build_cases())
    for case, stored in zip(live, DOC["cases"]):
        assert case["name"] == stored["name"]
        check_case(case)
        np.testing.assert_allclose(case["force_on_sphere"], stored["force_on_sphere"], rtol=1e-9, atol=1e-9)
