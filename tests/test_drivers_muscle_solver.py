"""hil_sim.muscle_solver and the compiled muscle laws: the C versions give the numpy versions' results."""

import mujoco
import numpy as np
import pytest

from hil_sim import balance_driver as bd
from hil_sim import cmc_driver as cd
from hil_sim import muscle_solver as ms
from hil_sim.drivers import TrackingDriver, TrackingGains, bounded_least_squares
from hil_sim.model import MUSCLES, ModelVariant
from hil_sim.physics_plant import MujocoPlant

pytestmark = pytest.mark.skipif(not ms.available(), reason="no C compiler: the numpy solver is used")


@pytest.mark.parametrize("shape", [(1, 1), (8, 5), (30, 24), (39, 21), (6, 40)])
def test_c_bounded_least_squares_equals_the_numpy_fista(shape):
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    m, n = shape
    for trial in range(20):
        a = rng.normal(size=(m, n)) * rng.uniform(0.01, 100.0, n)        # badly scaled columns
        if trial % 5 == 0:
            a[:, 0] = 0.0                                                  # a zero column (scale 1)
        b = rng.normal(size=m) * 10.0
        lo = rng.uniform(-1.0, 0.2, n)
        hi = lo + rng.uniform(0.0, 1.5, n)                                 # some bounds active, some tight
        x0 = None if trial % 2 else rng.uniform(-2.0, 2.0, n)              # also outside the box
        for iters in (0, 1, 60, 200):
            ref = bounded_least_squares(a, b, lo, hi, x0=x0, iterations=iters)
            got = ms.bounded_least_squares(a, b, lo, hi, x0=x0, iterations=iters)
            np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref).max()))
            assert np.all(got >= lo - 1e-12) and np.all(got <= hi + 1e-12)


def test_c_solver_converges_to_known_solutions():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 5))
    x_true = rng.uniform(0.2, 0.8, 5)
    np.testing.assert_allclose(ms.bounded_least_squares(a, a @ x_true, np.zeros(5), np.ones(5), iterations=3000),
                               x_true, atol=1e-4)
    assert ms.bounded_least_squares(np.array([[1.0]]), np.array([2.0]), np.zeros(1), np.ones(1))[0] == pytest.approx(1.0)


def test_c_solver_refuses_bad_shapes():
    s = ms.BoundedLeastSquares(4, 3)
    with pytest.raises(ValueError, match="shapes"):
        s.solve(np.zeros((3, 4)), np.zeros(4), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="x0"):
        s.solve(np.zeros((4, 3)), np.zeros(4), np.zeros(3), np.ones(3), x0=np.zeros(4))
    with pytest.raises(ValueError, match="2-D"):
        ms.bounded_least_squares(np.zeros(3), np.zeros(3), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError):
        ms.BoundedLeastSquares(0, 3)


@pytest.fixture(scope="module")
def balance_problems():
    """Static-optimisation problems of a real BalanceDriver walk (kinematic path points, 1 s)."""
    calls = []
    orig = bd.torques_to_activations

    def spy(*a, **k):
        calls.append((a, k))
        return orig(*a, **k)

    probe = MujocoPlant(ModelVariant())
    drv = bd.BalanceDriver(probe.model)
    plant = MujocoPlant(ModelVariant(), driver=drv)
    bd.torques_to_activations = spy
    try:
        plant.step(400)
    finally:
        bd.torques_to_activations = orig
    assert not plant.fallen and len(calls) == 400
    return calls


def test_c_torques_to_activations_equals_the_balance_drivers(balance_problems):
    worst = 0.0
    for a, k in balance_problems[::4]:
        act0, r0 = bd.torques_to_activations(*a, **k)
        act1, r1 = ms.torques_to_activations(*a, **k)
        worst = max(worst, float(np.abs(act1 - act0).max()))
        np.testing.assert_allclose(act1, act0, rtol=0, atol=1e-9)
        np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-9)
    # the same with reserves and another effort weight (the reserve columns take part)
    a, k = balance_problems[200]
    kw = dict(k, iterations=200)
    args = list(a)
    args[5:8] = [1e-2, 50.0, 0.01]
    act0, r0 = bd.torques_to_activations(*args, **kw)
    act1, r1 = ms.torques_to_activations(*args, **kw)
    assert np.abs(r0).max() > 0.0
    np.testing.assert_allclose(act1, act0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-7)


def test_compiled_muscle_laws_are_bitwise_the_numpy_ones():
    p = MujocoPlant(ModelVariant())
    p.step(300)
    m, d = p.model, p.data
    ids = np.array([m.actuator(n).id for n in MUSCLES])
    prm, lr, acc0 = m.actuator_gainprm[ids, :9], m.actuator_lengthrange[ids], m.actuator_acc0[ids]
    rng = np.random.default_rng(2)
    for _ in range(300):                       # lengths and speeds over every force-length/velocity branch
        ln = d.actuator_length[ids] * rng.uniform(0.3, 1.8, len(ids))
        vel = rng.normal(0.0, 3.0, len(ids)) * rng.uniform(0.0, 5.0)
        assert cd._muscle_c() is not None
        np.testing.assert_array_equal(cd.muscle_gain(ln, vel, lr, acc0, prm), cd.muscle_gain_numpy(ln, vel, lr, acc0, prm))
        np.testing.assert_array_equal(cd.muscle_bias(ln, lr, acc0, prm), cd.muscle_bias_numpy(ln, lr, acc0, prm))
    g = cd.muscle_gain(ln, vel, lr, acc0, prm)
    ref = [mujoco.mju_muscleGain(ln[i], vel[i], lr[i], acc0[i], prm[i]) for i in range(len(ids))]
    np.testing.assert_allclose(g, ref, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("internal,path_points", [(False, "kinematic"), (True, "kinematic"), (True, "joints")])
def test_tracking_driver_c_solver_equals_numpy(internal, path_points):
    """TrackingDriver with solver='c' (default) gives the numpy solver's activations and residuals on the
    same plant states (with and without the healthy internal model; both path-point modes)."""
    from hil_sim.drivers import ground_alignment, ground_height_profile, healthy_internal_model
    from hil_sim.reference import ReferenceGait

    ref = ReferenceGait()
    plant = MujocoPlant(ModelVariant.soleus(87.5), path_points=path_points)
    m, d = plant.model, plant.data
    feet = [m.geom(f"hc_{n}").id for n in ("r_heel", "r_fore", "r_toe", "l_heel", "l_fore", "l_toe")]
    _off, spd = ground_alignment(m, ref, feet[:3], feet[3:])
    prof = ground_height_profile(m, ref, feet)
    kw = dict(ground_offset=lambda t: prof(t) - 0.003, ground_speed=spd)

    def make(solver):
        im = healthy_internal_model(m) if internal else None
        return TrackingDriver(m, ref, TrackingGains(solver=solver), internal_model=im, **kw)

    c_drv, np_drv = make("c"), make("numpy")
    assert c_drv._tc is not None and c_drv._fd is not None and np_drv._tc is None   # the compiled path is tested
    plant.driver = c_drv
    plant.reset()
    for _ in range(6):
        plant.step(20)
        qfrc = d.qfrc_applied.copy()
        np_drv._last_a = c_drv._last_a.copy()               # the same warm start and residual bookkeeping
        np_drv._residual_applied = c_drv._residual_applied.copy()
        np_drv.last_residual = c_drv.last_residual.copy()
        a_n = np_drv.act(m, d, plant.time)
        d.qfrc_applied[:] = qfrc
        a_c = c_drv.act(m, d, plant.time)                   # the plant walks on with the C driver
        np.testing.assert_allclose(a_c, a_n, rtol=0, atol=1e-9)
        np.testing.assert_allclose(c_drv.last_residual, np_drv.last_residual, rtol=0, atol=1e-6)
        assert np.abs(a_c - 0.01).max() > 0.01                # the muscles do work
    with pytest.raises(ValueError, match="solver"):
        TrackingDriver(m, ref, TrackingGains(solver="fortran"))


def test_compiled_path_point_pass_on_scratch_data_is_bitwise_the_python_one():
    """TrackingDriver's forward pass on its scratch data with the C path-point pass (solver 'c') gives
    bitwise the Python pass's lengths, moment arms, velocities and accelerations."""
    from hil_sim.path_points import forward_with_path_points
    from hil_sim.reference import ReferenceGait

    plant = MujocoPlant(ModelVariant.soleus(87.5))
    m, d = plant.model, plant.data
    plant.step(240)
    drv = TrackingDriver(m, ReferenceGait())
    assert drv._pp is not None and drv._pp_c is not None
    out = []
    for compiled in (None, drv._pp_c):
        s = drv._load_scratch(m, d)
        forward_with_path_points(m, s, drv._pp, compiled)
        out.append([s.actuator_moment.copy(), s.actuator_length.copy(), s.actuator_velocity.copy(), s.qacc.copy()])
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


def test_tracking_driver_fast_target_is_bitwise_target():
    from hil_sim.reference import ReferenceGait

    m = MujocoPlant(ModelVariant(orthosis=False)).model
    drv = TrackingDriver(m, ReferenceGait(), ground_offset=lambda t: 0.01 * np.sin(t), ground_speed=1.1)
    for t in np.concatenate([np.linspace(0.0, 3.5, 157), [drv.reference.period, 7.0 * drv.reference.period]]):
        for x, y in zip(drv._target_fast(float(t)), drv.target(float(t)), strict=True):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(drv._spline_c(float(t)), drv._spline_numpy(float(t)), strict=True):
            np.testing.assert_array_equal(x, y)                      # the compiled spline, bitwise
    assert drv._spline_c                                             # the compiled spline was used


def test_compiled_excitation_is_bitwise_the_numpy_one():
    from hil_sim.drivers import excitation_for_activation, excitation_for_activation_numpy

    rng = np.random.default_rng(3)
    dyn = np.column_stack([rng.uniform(0.005, 0.02, 18), rng.uniform(0.03, 0.06, 18)])
    for dt in (0.0025, 0.005, 1e-4):
        for _ in range(200):
            act = rng.uniform(0.0, 1.0, 18)
            target = np.clip(act + rng.normal(0.0, 0.3, 18), -0.1, 1.1)
            np.testing.assert_array_equal(excitation_for_activation(act, target, dyn, dt),
                                          excitation_for_activation_numpy(act, target, dyn, dt))


def test_accelerated_balance_driver_equals_its_numpy_methods():
    """`accelerate_balance_driver`: the C muscle matrix (round-off), reachable bounds (bitwise) and static
    optimisation give the driver's own results on the states of a real walk, and it walks the same."""
    probe = MujocoPlant(ModelVariant())
    ref_drv = bd.BalanceDriver(probe.model)
    fast_drv = ms.accelerate_balance_driver(bd.BalanceDriver(probe.model), probe.model)
    assert fast_drv._muscle_map is not None
    plant = MujocoPlant(ModelVariant(), driver=ref_drv)
    m, d = plant.model, plant.data
    for _ in range(8):
        plant.step(25)
        t0, p0 = ref_drv._muscle_matrix(m, d)
        t1, p1 = fast_drv._muscle_matrix(m, d)
        np.testing.assert_allclose(t1, t0, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(p1, p0, rtol=1e-12, atol=1e-10)
        act = d.act[ref_drv.muscle_ids]
        for x, y in zip(fast_drv._reachable(act), ref_drv._reachable(act), strict=True):
            np.testing.assert_array_equal(x, y)
    # whole walks, 1 s each from reset: the excitations agree to round-off
    fast_plant = MujocoPlant(ModelVariant(), driver=fast_drv)
    plant.reset()
    for _ in range(40):
        plant.step(10)
        fast_plant.step(10)
        np.testing.assert_allclose(fast_plant.data.ctrl[:18], plant.data.ctrl[:18], rtol=0, atol=1e-7)
    np.testing.assert_allclose(fast_plant.data.qpos, plant.data.qpos, rtol=0, atol=1e-8)
    with pytest.raises(ValueError, match="shape"):
        fast_drv._reachable(np.zeros(3))


def test_compiled_finite_difference_matrix_is_bitwise_the_python_loop():
    """TrackingDriver's d qacc / d qfrc matrix (10 forward passes of its internal model) in C equals the
    Python loop bit for bit, and leaves qfrc_applied as the loop does."""
    from hil_sim.drivers import healthy_internal_model
    from hil_sim.path_points import forward_with_path_points
    from hil_sim.reference import ReferenceGait

    plant = MujocoPlant(ModelVariant.soleus(87.5))
    m, d = plant.model, plant.data
    plant.step(240)
    drv = TrackingDriver(m, ReferenceGait(), internal_model=healthy_internal_model(m))
    assert drv._fd is not None
    im, dadr = drv._im, drv._icoords.dadr
    out = []
    for use_c in (False, True):
        s = drv._load_scratch(m, d)
        forward_with_path_points(im, s, drv._pp, drv._pp_c)
        acc0 = s.qacc[dadr]
        if use_c:
            bmat = drv._fd.run(acc0).copy()
        else:
            bmat = np.empty((len(dadr), len(dadr)))
            for k, dof in enumerate(dadr.tolist()):
                s.qfrc_applied[dof] += 10.0
                mujoco.mj_forwardSkip(im, s, mujoco.mjtStage.mjSTAGE_VEL, 1)
                bmat[:, k] = (s.qacc[dadr] - acc0) / 10.0
                s.qfrc_applied[dof] -= 10.0
        out.append((bmat, s.qfrc_applied.copy(), s.qacc.copy()))
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
    assert np.abs(out[0][0]).max() > 0.0
