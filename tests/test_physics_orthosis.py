"""Orthosis geometry and its pHRI: hinge on the ankle axis, cuff contact signs, cable moment arm."""

import mujoco
import numpy as np
import pytest

from hil_sim.model import ModelVariant
from hil_sim.physics_plant import MujocoPlant, ZeroActivationDriver


@pytest.fixture(scope="module")
def plant():
    return MujocoPlant(ModelVariant(), driver=ZeroActivationDriver())


def test_orthosis_hinge_sits_on_the_ankle_axis(plant):
    m, d = plant.model, plant.data
    for ankle in (-0.3, 0.0, 0.25):
        d.qpos[plant._ankle_q] = ankle
        d.qpos[plant._orth_q] = ankle
        mujoco.mj_kinematics(m, d)
        assert d.xpos[m.body("orthosis_lower").id] == pytest.approx(d.xpos[m.body("talus_r").id], abs=1e-9)
        # aligned with the shank when the encoder equals the ankle angle
        assert d.xmat[m.body("orthosis_lower").id] == pytest.approx(d.xmat[m.body("tibia_r").id], abs=1e-9)
    plant.reset()


def test_cable_moment_arm_plantarflexes(plant):
    m, d = plant.model, plant.data
    mujoco.mj_forward(m, d)
    moment = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
    arm = moment[plant._act_id, plant._orth_v]          # d(cable length)/d(orthosis angle), m/rad
    assert 0.06 < arm < 0.10
    # a pulling cable (negative tendon force) gives a plantarflexing (negative) orthosis torque
    d.ctrl[plant._act_id] = 1.0
    mujoco.mj_forward(m, d)
    assert d.qfrc_actuator[plant._orth_v] == pytest.approx(-arm * plant.variant.actuator_max_force, rel=1e-6)
    d.ctrl[plant._act_id] = 0.0


@pytest.mark.parametrize("delta,sign", [(0.0, 0), (-0.004, -1), (0.004, 0)])
def test_cuff_contact_force_in_the_orthosis_frame(plant, delta, sign):
    """Orthosis rotated back relative to the shank (delta < 0) presses the cuff onto the shin: the force
    on the human points -x (backwards, the paper's sign); rotated forward the cuff lifts off."""
    m, d = plant.model, plant.data
    plant.reset()
    d.qpos[plant._orth_q] = d.qpos[plant._ankle_q] + delta
    mujoco.mj_forward(m, d)
    plant._apply_cuff_contact()
    fx, fy, mz = plant.cuff_force_local
    if sign == 0:
        assert fx == pytest.approx(0.0, abs=1e-6)
    else:
        assert fx < -100.0
        assert abs(fy) < 0.2 * abs(fx)
        # equal and opposite on the two bodies
        tib, low = d.xfrc_applied[plant._tibia, :3], d.xfrc_applied[plant._lower, :3]
        assert tib == pytest.approx(-low)
        assert np.linalg.norm(tib) == pytest.approx(np.hypot(fx, fy), rel=1e-6)
    plant.reset()
