"""hil_sim.plant_kernel.StepLoop: whole physics steps in C give the Python step loop's state bit for bit."""

import numpy as np
import pytest

from hil_sim import plant_kernel
from hil_sim.model import ModelVariant
from hil_sim.physics_plant import MujocoPlant, PoseHoldDriver, SpringTrackingDriver, ZeroActivationDriver

pytestmark = pytest.mark.skipif(not plant_kernel.available(), reason="no C compiler for the plant kernel")

FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc", "xfrc_applied", "qfrc_actuator", "actuator_force")


def _pair(make):
    """Two plants from the same recipe: one on the C loop, one forced onto the Python loop."""
    a, b = make(), make()
    assert a.step_backend == "c"
    b._loop = None
    return a, b


def _assert_same(a, b):
    for f in FIELDS:
        x, y = getattr(a.data, f), getattr(b.data, f)
        assert np.array_equal(x, y), f"data.{f} differs: max {np.max(np.abs(x - y))}"
    assert np.array_equal(a.model.qpos_spring, b.model.qpos_spring)
    assert np.array_equal(a.model.actuator_biasprm, b.model.actuator_biasprm)
    assert np.array_equal(a.foot_forces, b.foot_forces) and np.array_equal(a.cuff_force_local, b.cuff_force_local)
    ta, tb = a.actuator, b.actuator
    assert (ta.activation, ta.excitation, ta._head, ta._fifo) == (tb.activation, tb.excitation, tb._head, tb._fifo)
    assert a.time == b.time and a._steps == b._steps


def _drive(a, b, chunks, sizes=(1, 7, 3, 20)):
    """Same commands and step sizes on both; valve pattern on/off every few chunks, a vent in the middle.
    Returns the largest actuator activation seen on the first plant."""
    peak = 0.0
    for k in range(chunks):
        u = 1.0 if (k // 6) % 2 else 0.15 * (k % 3)
        for p in (a, b):
            p.set_actuator_command(u)
            p.step(sizes[k % len(sizes)])
            if k == chunks // 2:
                p.vent()
        peak = max(peak, a.actuator.activation)
    return peak


def _spring_plant():
    v = ModelVariant.soleus(87.5)
    probe = MujocoPlant(v)
    return MujocoPlant(v, driver=SpringTrackingDriver(probe.model, vertical_support=5000.0))


def test_spring_walk_is_bitwise_the_python_loop_over_3_s():
    a, b = _pair(_spring_plant)
    peak = _drive(a, b, chunks=155)                           # 155 chunks x ~7.75 steps = 3.0 s
    assert a.time > 2.9 and not a.fallen
    assert peak > 0.5                                         # the actuator was driven (delay + lag)
    assert float(np.max(a.foot_forces[:, 2])) > 100.0        # the feet were loaded
    _assert_same(a, b)
    a.reset(3)
    b.reset(3)
    _drive(a, b, chunks=40)                                   # after a reset too
    _assert_same(a, b)


def test_default_plant_is_bitwise_the_python_loop():
    a, b = _pair(lambda: MujocoPlant(soleus_weakness_pct=75.0))
    _drive(a, b, chunks=60)
    _assert_same(a, b)


@pytest.mark.parametrize("driver", ["zero", "pose", "no_orthosis"])
def test_muscles_off_drivers_are_bitwise_the_python_loop(driver):
    def make():
        if driver == "no_orthosis":
            return MujocoPlant(ModelVariant(orthosis=False), driver=ZeroActivationDriver())
        drv = ZeroActivationDriver() if driver == "zero" else PoseHoldDriver(support=("pelvis_tx", "pelvis_tilt"))
        return MujocoPlant(ModelVariant.soleus(87.5), driver=drv)
    a, b = _pair(make)
    _drive(a, b, chunks=40)
    _assert_same(a, b)


def test_python_driver_every_step_and_every_second_step_is_bitwise():
    from hil_sim.hybrid_driver import use_hybrid_driver

    class EverySecond:                 # a Python driver with a control period of two physics steps
        control_dt = 0.005

        def __init__(self, inner):
            self.inner = inner

        def act(self, m, d, t):
            return self.inner.act(m, d, t)

        def reset(self, m, d):
            self.inner.reset(m, d)

    def make(every_second):
        p = MujocoPlant(ModelVariant.soleus(87.5))
        drv = use_hybrid_driver(p)
        if every_second:
            p.driver = EverySecond(drv)
            p.control_every = 2
            p.reset()
        return p

    for every_second in (False, True):
        a, b = _pair(lambda e=every_second: make(e))
        _drive(a, b, chunks=50, sizes=(1, 3, 4, 5))
        assert a.control_every == (2 if every_second else 1) and not a.fallen
        assert np.any(a.data.ctrl[:18] > 0.0)                 # the muscles were driven
        _assert_same(a, b)


def test_driver_swapped_after_construction_is_followed():
    a, b = _pair(_spring_plant)
    a.step(10)
    b.step(10)
    for p in (a, b):
        p.driver = ZeroActivationDriver()
    _drive(a, b, chunks=10)
    _assert_same(a, b)


def test_env_switch_forces_the_python_loop(monkeypatch):
    monkeypatch.setenv("AFO_PLANT_LOOP", "python")
    p = MujocoPlant(ModelVariant(orthosis=False), driver=ZeroActivationDriver())
    assert p.step_backend == "python" and p._loop is None
    p.step(5)
    assert np.isfinite(p.data.qpos).all()


def test_contact_error_is_raised_and_counted_like_the_python_loop():
    a, b = _pair(_spring_plant)
    for p in (a, b):
        p.step(10)
        p._efm_batch.radii[0] = 0.0                           # an invalid cuff input: the EFM kernel refuses it
    errors = []
    for p in (a, b):
        with pytest.raises(ValueError) as exc:
            p.step(5)
        errors.append(str(exc.value))
    assert errors[0] == errors[1]
    assert a._steps == b._steps == 10 and a.time == b.time
