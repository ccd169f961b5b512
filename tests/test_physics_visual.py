"""The physics-only plant (`MujocoPlant(visual=False)`: drawn-only geoms and meshes removed, inertias
explicit) steps bitwise like the full plant, and `visual_state()` poses the full model like it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hil_sim.balance_driver import BalanceDriver
from hil_sim.model import ModelVariant, build_model, build_physics_model, check_same_physics, is_physics_geom
from hil_sim.physics_plant import MujocoPlant, SpringTrackingDriver


def _walk(plant: MujocoPlant, seconds: float) -> np.ndarray:
    rows = []
    for k in range(int(round(seconds / (20 * plant.dt)))):
        plant.set_actuator_command(1.0 if k % 20 < 8 else 0.0)
        plant.step(20)
        d = plant.data
        rows.append(np.concatenate([d.qpos, d.qvel, d.act, d.ctrl, d.qfrc_applied, plant.foot_forces.ravel(),
                                    plant.cuff_force_local]))
    return np.array(rows)


@pytest.mark.parametrize("path_points", ["kinematic", "joints"])
def test_physics_only_model_keeps_the_dynamics(path_points):
    v = ModelVariant.soleus(87.5)
    full = MujocoPlant(v, path_points=path_points)
    phys = MujocoPlant(v, path_points=path_points, visual=False)
    assert phys.model.nmesh == 0 and full.model.nmesh > 0
    assert all(is_physics_geom(phys.model.geom(g).name) for g in range(phys.model.ngeom))
    check_same_physics(full.model, phys.model)          # raises on any difference


def test_physics_only_spring_walk_is_bitwise_the_full_one():
    v = ModelVariant.soleus(87.5)
    plants = []
    for visual in (True, False):
        probe = MujocoPlant(v, visual=visual)
        plants.append(MujocoPlant(v, driver=SpringTrackingDriver(probe.model, vertical_support=5000.0), visual=visual))
    np.testing.assert_array_equal(_walk(plants[0], 2.0), _walk(plants[1], 2.0))
    p = plants[1]
    vm, vd = p.visual_state()
    assert vm.nmesh > 0 and vm.ngeom > p.model.ngeom
    # the physics model posed at the same state (the plant's own xpos are from the step's start)
    d2 = mujoco.MjData(p.model)
    d2.qpos[:] = p.data.qpos
    p._pp.pre(p.model, d2)
    mujoco.mj_forward(p.model, d2)
    np.testing.assert_allclose(vd.xpos, d2.xpos, atol=1e-12)
    np.testing.assert_allclose(vd.site_xpos, d2.site_xpos, atol=1e-12)
    assert plants[0].visual_state()[0] is plants[0].model


def test_physics_only_compiled_balance_walk_is_bitwise_the_full_one():
    from hil_sim.muscle_solver import available, compile_balance_driver

    if not available():
        pytest.skip("no C compiler")
    out = []
    for visual in (True, False):
        probe = MujocoPlant(ModelVariant(), visual=visual)
        drv = compile_balance_driver(BalanceDriver(probe.model, control_dt=0.005), probe.model, solver="adaptive")
        out.append(_walk(MujocoPlant(ModelVariant(), driver=drv, visual=visual), 1.0))
    np.testing.assert_array_equal(out[0], out[1])


def test_build_physics_model_matches_build_model_and_refuses_bad_visual():
    v = ModelVariant()
    check_same_physics(build_model(v), build_physics_model(v))
    with pytest.raises(ValueError, match="visual"):
        MujocoPlant(v, visual="no")
