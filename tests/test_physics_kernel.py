"""hil_sim.plant_kernel: the compiled contact pass gives the Python pass's forces exactly."""

import mujoco
import numpy as np
import pytest

from hil_sim import plant_kernel
from hil_sim.model import ModelVariant
from hil_sim.physics_plant import MujocoPlant, SpringTrackingDriver

pytestmark = pytest.mark.skipif(not plant_kernel.available(), reason="no C compiler for the plant kernel")


def _snapshot(p):
    m, d = p.model, p.data
    return [d.xfrc_applied.copy(), m.actuator_biasprm.copy(), m.site_pos.copy(), p.foot_forces.copy(),
            p.cuff_force_local.copy()]


def test_compiled_contact_pass_matches_python_while_walking_with_assistance():
    v = ModelVariant.soleus(87.5)
    probe = MujocoPlant(v)
    p = MujocoPlant(v, driver=SpringTrackingDriver(probe.model, vertical_support=5000.0))
    assert p.contact_backend == "c"
    m, d = p.model, p.data
    worst, cuff_max, grf_max, springs = 0.0, 0.0, 0.0, 0
    for _ in range(150):                                     # ~1.1 s: stance, swing, cuff loaded
        p.set_actuator_command(1.0)
        p.step(3)
        mujoco.mj_step1(m, d)
        springs = max(springs, p._kernel.run())
        a = _snapshot(p)
        p._apply_foot_contact()
        p._apply_cuff_contact()
        b = _snapshot(p)
        worst = max(worst, max(float(np.max(np.abs(x - y))) for x, y in zip(a, b)))
        cuff_max = max(cuff_max, float(np.abs(b[4]).max()))
        grf_max = max(grf_max, float(b[3][:, 2].sum()))
        mujoco.mj_step2(m, d)
    assert cuff_max > 50.0 and grf_max > 300.0 and springs > 0   # both contacts were exercised
    assert worst <= 1e-9


def test_python_path_when_disabled(monkeypatch):
    monkeypatch.setattr(plant_kernel, "_LIB", None)
    monkeypatch.setattr(plant_kernel, "_ERROR", "disabled for the test")
    p = MujocoPlant(ModelVariant(orthosis=False))
    assert p.contact_backend == "python" and p._kernel is None
    p.step(20)
    assert np.isfinite(p.data.qpos).all()
