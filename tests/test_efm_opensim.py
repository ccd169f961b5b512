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
from hil_sim.efm import EfmMesh, EfmParams, elastic_foundation_force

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


def check_case(case: dict) -> None:
    v, f = MESHES[case["mesh"]]
    params = EfmParams(**case["params"])
    force_ref = np.array(case["force_on_sphere"])
    pure = elastic_foundation_force(
        v, f, case["sphere_center"], case["radius"], case["sphere_velocity"], case["params"],
        case["angular_velocity"],
    )
    res = EfmMesh(v, f, params).contact(
        np.array([case["sphere_center"]]), case["radius"], np.array([case["sphere_velocity"]]),
        np.array([case["angular_velocity"]]), case["body_origin"],
    )
    if np.linalg.norm(force_ref) == 0.0:
        assert np.linalg.norm(pure) == 0.0 and np.linalg.norm(res.force) == 0.0, case["name"]
    else:
        assert rel_err(pure, force_ref, 1e-9) <= RTOL, case["name"]
        assert rel_err(res.force[0], force_ref, 1e-9) <= RTOL, case["name"]
        # The mesh gets the opposite force (Newton's third law in OpenSim's record too).
        np.testing.assert_allclose(case["force_on_mesh"], -force_ref, rtol=1e-12)
    torque_ref = np.array(case["torque_on_body_about_origin"])
    assert rel_err(res.torque[0], torque_ref, 1e-9) <= RTOL, case["name"]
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
    for cat in ("no_contact", "normal", "dissipation", "friction", "spin", "edge", "multi", "box", "random"):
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
