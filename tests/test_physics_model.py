"""The MuJoCo model variants: structure, scaling against subject01.osim, muscle strength edits."""

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from hil_sim.model import (
    COORDINATES,
    MUSCLES,
    SUBJECT01_SEGMENTS,
    ModelBuildError,
    ModelVariant,
    build_model,
    neutral_qpos,
    total_mass,
)
from hil_sim.orthosis import FOOT_PLATE_MASS, LOWER_MASS, UPPER_MASS

OSIM = Path(__file__).resolve().parents[1] / "hil_sim" / "assets" / "gait10dof18musc" / "osim"


@pytest.fixture(scope="module")
def healthy_bare():
    return build_model(orthosis=False)


@pytest.mark.parametrize("omega", [0.0, 75.0, 87.5, 93.75, 20.0])
def test_paper_soleus_variants_build_and_keep_the_right_share(omega, healthy_bare):
    m = build_model(ModelVariant.soleus(omega))
    i, j = m.actuator("soleus_r").id, healthy_bare.actuator("soleus_r").id
    assert m.actuator_gainprm[i, 2] == pytest.approx(healthy_bare.actuator_gainprm[j, 2] * (1 - omega / 100))
    assert m.actuator_biasprm[i, 2] == pytest.approx(m.actuator_gainprm[i, 2])
    # the other soleus untouched
    k = m.actuator("soleus_l").id
    assert m.actuator_gainprm[k, 2] == pytest.approx(healthy_bare.actuator_gainprm[healthy_bare.actuator("soleus_l").id, 2])
    d = mujoco.MjData(m)
    d.qpos[:] = neutral_qpos(m)
    mujoco.mj_forward(m, d)
    assert np.isfinite(d.qacc).all()


def test_any_muscle_at_any_strength():
    m = build_model(weakness={"tib_ant_r": 60.0, "vasti_l": 100.0}, orthosis=False)
    base = build_model(orthosis=False)
    for name, keep in (("tib_ant_r", 0.4), ("vasti_l", 0.0)):
        assert m.actuator_gainprm[m.actuator(name).id, 2] == pytest.approx(keep * base.actuator_gainprm[base.actuator(name).id, 2])


@pytest.mark.parametrize("bad", [{"soleus_x": 10}, {"soleus_r": 120}, {"soleus_r": -1}, {"soleus_r": float("nan")}])
def test_bad_variants_are_refused_with_a_clear_error(bad):
    with pytest.raises(ModelBuildError, match="soleus"):
        build_model(weakness=bad)


def test_structure_nine_dof_lumbar_gone_muscles_and_orthosis():
    m = build_model()
    names = {m.joint(i).name for i in range(m.njnt)}
    assert "lumbar_extension" not in names
    assert set(COORDINATES) <= names and "orthosis_joint" in names
    hinge_or_pelvis = [n for n in names if n in COORDINATES]
    assert len(hinge_or_pelvis) == 9
    assert [m.actuator(i).name for i in range(18)] == list(MUSCLES)
    assert m.actuator(18).name == "orthosis_actuator"
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT   # bone-mesh contacts gone
    assert m.npair == 0
    # orthosis masses (paper): plate + lower + upper
    for body, mass in (("orthosis_foot_plate", FOOT_PLATE_MASS), ("orthosis_lower", LOWER_MASS),
                       ("orthosis_upper", UPPER_MASS)):
        assert m.body_mass[m.body(body).id] == pytest.approx(mass)
    # the knee translations stay coupled to the knee angle
    eq_j1 = {m.joint(m.eq_obj1id[i]).name for i in range(m.neq) if m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT}
    assert {"knee_r_translation1", "knee_r_translation2", "knee_l_translation1", "knee_l_translation2"} <= eq_j1


def test_subject_mass_and_height(healthy_bare):
    assert total_mass(healthy_bare) == pytest.approx(72.6, abs=0.1)
    assert total_mass(build_model()) == pytest.approx(72.6 + FOOT_PLATE_MASS + LOWER_MASS + UPPER_MASS, abs=0.1)
    m = healthy_bare
    d = mujoco.MjData(m)
    d.qpos[:] = neutral_qpos(m)
    mujoco.mj_kinematics(m, d)
    # standing height: skull mesh top above the lowest foot sphere bottom
    g = m.geom("torso_geom_3")
    mid = g.dataid[0]
    v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    top = (v @ d.geom_xmat[g.id].reshape(3, 3).T + d.geom_xpos[g.id])[:, 2].max()
    feet = [m.geom(f"hc_{n}").id for n in ("r_heel", "r_fore", "r_toe")]
    bottom = min(d.geom_xpos[i, 2] - m.geom_size[i, 0] for i in feet)
    assert 1.70 < top - bottom < 1.90


@pytest.mark.skipif(not (OSIM / "subject01.osim").exists(), reason="reference data not available")
def test_scaling_table_matches_subject01_osim_and_joint_offsets_scale():
    root = ET.parse(OSIM / "subject01.osim").getroot()
    masses = {b.get("name"): float(b.findtext("mass")) for b in root.iter("Body")}
    for seg, (_, mass) in SUBJECT01_SEGMENTS.items():
        assert masses[seg] == pytest.approx(mass, rel=1e-9)
    # a scaled joint frame: hip location in the pelvis, from the osim PhysicalOffsetFrame of the hip joint
    generic = build_model(orthosis=False, scaled=False)
    scaled = build_model(orthosis=False)
    s = SUBJECT01_SEGMENTS["pelvis"][0]
    assert scaled.body_pos[scaled.body("femur_r").id] == pytest.approx(generic.body_pos[generic.body("femur_r").id] * s)
    st = SUBJECT01_SEGMENTS["tibia_r"][0]
    assert scaled.body_pos[scaled.body("talus_r").id] == pytest.approx(generic.body_pos[generic.body("talus_r").id] * st)
    hip = None
    for j in root.iter("PinJoint"):
        if j.get("name") == "hip_r":
            for fr in j.iter("PhysicalOffsetFrame"):
                if fr.get("name", "").startswith("pelvis"):
                    hip = np.array([float(x) for x in fr.findtext("translation").split()])
    if hip is not None:
        assert np.abs(hip - generic.body_pos[generic.body("femur_r").id] * s).max() < 2e-3


def test_muscle_length_ranges_scale_with_the_path(healthy_bare):
    generic = build_model(orthosis=False, scaled=False)
    for name in ("vasti_r", "soleus_r", "hamstrings_l"):
        r = healthy_bare.actuator_lengthrange[healthy_bare.actuator(name).id] / generic.actuator_lengthrange[generic.actuator(name).id]
        assert r[0] == pytest.approx(r[1])
        assert 0.9 < r[0] < 1.2
