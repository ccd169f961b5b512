"""hil_sim.drivers on real MuJoCo physics (training stand-in model) and real ONNX Runtime sessions."""

import mujoco
import numpy as np
import pytest

from hil_sim.drivers import (
    CoordinateMap,
    OnnxPolicyDriver,
    PlaybackDriver,
    TrackingDriver,
    bounded_least_squares,
    excitation_for_activation,
    ground_alignment,
    ground_height_profile,
)
from hil_sim.reference import COORDINATES, ReferenceGait
from training.sim_adapter import Sim, SimConfig


@pytest.fixture(scope="module")
def ref():
    return ReferenceGait()


def _driver(sim, ref, **kw):
    fr = [sim.model.geom(f"foot_r_{k}").id for k in range(3)]
    fl = [sim.model.geom(f"foot_l_{k}").id for k in range(3)]
    _off, spd = ground_alignment(sim.model, ref, fr, fl)
    profile = ground_height_profile(sim.model, ref, fr + fl)
    return TrackingDriver(sim.model, ref, ground_offset=lambda t: profile(t) - 0.005, ground_speed=spd, **kw)


def test_bounded_least_squares_matches_known_solutions():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 5))
    x_true = rng.uniform(0.2, 0.8, 5)
    x = bounded_least_squares(a, a @ x_true, np.zeros(5), np.ones(5), iterations=3000)
    assert np.allclose(x, x_true, atol=1e-4)
    # active bound: 1-D problem min (x - 2)^2 on [0, 1] -> 1; and badly scaled columns
    assert bounded_least_squares(np.array([[1.0]]), np.array([2.0]), np.zeros(1), np.ones(1))[0] == pytest.approx(1.0)
    a2 = np.array([[1000.0, 0.0], [0.0, 0.001]])
    x2 = bounded_least_squares(a2, np.array([500.0, 0.0005]), np.array([0.0, -1e3]), np.array([1.0, 1e3]))
    assert np.allclose(x2, [0.5, 0.5], atol=1e-6)


def test_excitation_inverts_mujoco_activation_dynamics():
    sim = Sim(SimConfig())
    m, d = sim.model, sim.data
    dyn = m.actuator_dynprm[sim.muscle_ids, :2]
    act = np.linspace(0.05, 0.9, 18)
    target = act[::-1].copy()
    u = excitation_for_activation(act, target, dyn, m.opt.timestep)
    d.act[sim.muscle_ids] = act
    d.ctrl[sim.muscle_ids] = u
    mujoco.mj_step(m, d)
    reachable = (u > 0) & (u < 1)
    assert np.allclose(d.act[sim.muscle_ids][reachable], target[reachable], atol=1e-6)


def test_coordinate_map_jacobian_matches_finite_differences(ref):
    sim = Sim(SimConfig())
    m, d = sim.model, sim.data
    cm = CoordinateMap(m)
    q = ref.q(0.4)[cm.ref_index]
    cm.set_state(d, q, np.zeros(len(q)))
    jac = cm.jacobian(d)
    k = cm.index("knee_angle_r")
    q2 = q.copy()
    q2[k] += 1e-6
    before = d.qpos.copy()
    cm.set_state(d, q2, np.zeros(len(q)))
    fd = np.zeros(m.nv)
    for j in range(m.njnt):          # all hinge/slide: qpos and dof indices coincide in this model
        fd[m.jnt_dofadr[j]] = (d.qpos[m.jnt_qposadr[j]] - before[m.jnt_qposadr[j]]) / 1e-6
    assert np.allclose(jac[:, k], fd, atol=1e-5)
    mujoco.mj_forward(m, d)
    assert np.max(np.abs(d.efc_pos[:d.ne])) < 1e-9          # couplings satisfied


def test_playback_writes_the_reference_pose(ref):
    sim = Sim(SimConfig())
    drv = PlaybackDriver(sim.model, ref, ground_offset=-0.05)
    exc = drv.act(sim.model, sim.data, 0.37)
    q = ref.q(0.37)
    for name in ("knee_angle_r", "ankle_angle_l", "pelvis_tilt"):
        assert sim.data.qpos[sim.model.joint(name).qposadr[0]] == pytest.approx(q[COORDINATES.index(name)])
    ty = sim.data.qpos[sim.model.joint("pelvis_ty").qposadr[0]]
    assert ty == pytest.approx(q[COORDINATES.index("pelvis_ty")] - 0.05)
    assert np.allclose(exc, ref.excitations(0.37))


def _walk(sim, drv, seconds):
    q, qd, _ = drv.target(0.0)
    sim.set_pose(q, qd, act=drv.reference.excitations(0.0))
    t, err = 0.0, []
    for _ in range(int(seconds / 0.005)):
        sim.step(drv.act(sim.model, sim.data, t), 2)
        t += 0.005
        assert np.isfinite(sim.data.qpos).all()
        if sim.pelvis_height() < 0.6:
            return t, np.array(err)
        err.append(sim.q() - drv.target(t)[0])
    return t, np.array(err)


def test_tracking_driver_walks_with_orthosis_and_residual_support(ref):
    sim = Sim(SimConfig(orthosis=True))
    drv = _driver(sim, ref)
    t, err = _walk(sim, drv, 2.0)
    assert t == pytest.approx(2.0)
    legs = [drv.coords.index(n) for n in ("hip_flexion_r", "knee_angle_r", "hip_flexion_l", "knee_angle_l")]
    assert np.rad2deg(np.sqrt(np.mean(err[:, legs] ** 2))) < 20.0
    tx = drv.coords.index("pelvis_tx")
    assert abs(err[-1, tx]) < 0.3                      # keeps up with the reference walking speed
    assert np.all(np.abs(drv.last_residual) <= np.array(drv.gains.residual_limit) + 1e-9)


@pytest.mark.slow
def test_tracking_driver_30_seconds_contact_stability(ref):
    sim = Sim(SimConfig(orthosis=True))
    drv = _driver(sim, ref)
    t, err = _walk(sim, drv, 30.0)
    assert t == pytest.approx(30.0), f"fell after {t:.2f} s"
    ankle = drv.coords.index("ankle_angle_r")
    assert np.rad2deg(np.sqrt(np.mean(err[:, ankle] ** 2))) < 15.0


def test_residual_scale_zero_applies_no_support(ref):
    sim = Sim(SimConfig())
    drv = _driver(sim, ref)
    drv.residual_scale = 0.0
    q, qd, _ = drv.target(0.1)
    sim.set_pose(q, qd)
    drv.act(sim.model, sim.data, 0.1)
    assert np.all(drv.last_residual == 0.0)
    assert np.all(sim.data.qfrc_applied == 0.0)


def test_driver_uses_the_healthy_muscle_model_only(ref):
    healthy, weak = Sim(SimConfig()), Sim(SimConfig(soleus_weakness_pct=87.5))
    prm = weak.model.actuator_gainprm.copy()
    prm[:, 2] = weak.healthy_gain
    d_h = _driver(healthy, ref)
    d_w = _driver(weak, ref, healthy_gainprm=prm)
    for sim in (healthy, weak):
        q, qd, _ = d_h.target(0.5)
        sim.set_pose(q, qd, act=ref.excitations(0.5))
    u_h = d_h.act(healthy.model, healthy.data, 0.5)
    u_w = d_w.act(weak.model, weak.data, 0.5)
    assert np.allclose(u_h, u_w, atol=1e-9)            # the weakness is not compensated by the driver


def test_onnx_policy_driver_runs_a_real_session(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    w = np.zeros((37, 18), dtype=np.float32)
    w[0, :] = 1.0                                        # action = first observation, every muscle
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["observation", "W"], ["action"])], "g",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, [1, 37])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 18])],
        [helper.make_tensor("W", TensorProto.FLOAT, [37, 18], w.ravel())])
    path = tmp_path / "pi_human.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    drv = OnnxPolicyDriver(str(path), observe=lambda m, d, t: np.full(37, 0.25 + t))
    out = drv.act(None, None, 0.5)
    assert out.shape == (18,) and np.allclose(out, 0.75)
    assert np.allclose(drv.act(None, None, 2.0), 1.0)    # clipped to 0..1
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(ValueError, match="afo-export"):
        OnnxPolicyDriver(str(bad), observe=lambda m, d, t: np.zeros(37))


def test_tracking_driver_runs_inside_the_physics_plant(ref):
    """Interop with hil_sim.physics_plant.MujocoPlant (Hunt-Crossley feet, EFM cuff, pneumatic actuator):
    the driver thinks with a healthy internal model, the plant is weakened."""
    from hil_sim.drivers import healthy_internal_model
    from hil_sim.model import ModelVariant
    from hil_sim.physics_plant import MujocoPlant

    plant = MujocoPlant(ModelVariant.soleus(87.5))
    m, d = plant.model, plant.data
    fr = [m.geom(f"hc_r_{n}").id for n in ("heel", "fore", "toe")]
    fl = [m.geom(f"hc_l_{n}").id for n in ("heel", "fore", "toe")]
    _off, spd = ground_alignment(m, ref, fr, fl)
    profile = ground_height_profile(m, ref, fr + fl)
    im = healthy_internal_model(m)
    soleus = im.actuator("soleus_r").id
    assert im.actuator_gainprm[soleus, 2] == pytest.approx(m.actuator_gainprm[m.actuator("soleus_r").id, 2] / 0.125)
    drv = TrackingDriver(m, ref, ground_offset=lambda t: profile(t) - 0.003, ground_speed=spd, internal_model=im,
                         control_dt=plant.dt)
    plant.driver = drv
    q, qd, _ = drv.target(0.0)
    drv.coords.set_state(d, q, qd)
    d.qpos[m.joint("orthosis_joint").qposadr[0]] = d.qpos[m.joint("ankle_angle_r").qposadr[0]]
    mujoco.mj_forward(m, d)
    plant.step(100)
    assert np.isfinite(d.qpos).all() and not plant.fallen
    assert plant.truth().gait_phase == pytest.approx(ref.phase(plant.time))


@pytest.mark.parametrize("path_points", ["kinematic", "joints"])
def test_tracking_driver_forward_pass_moves_path_points_like_the_plant(ref, path_points):
    """The driver's own forward pass (on the plant's model and on its healthy internal model) sees the
    muscle lengths, moment arms and velocities the plant's step sees, in both path-point modes."""
    from hil_sim.drivers import healthy_internal_model
    from hil_sim.model import MUSCLES, ModelVariant
    from hil_sim.path_points import forward_with_path_points, is_reduced, path_point_map
    from hil_sim.physics_plant import MujocoPlant

    plant = MujocoPlant(ModelVariant.soleus(87.5), path_points=path_points)
    assert MujocoPlant.__init__.__defaults__[-1] == "kinematic"          # the constructor's default
    m, d = plant.model, plant.data
    plant.step(300)                                            # a walking pose (spring walk)
    c = CoordinateMap(m)
    c.set_state(d, d.qpos[c.qadr].copy(), d.qvel[c.dadr].copy())   # couplings exact (the plant's are soft)
    assert is_reduced(m) == (path_points == "kinematic")
    pp = path_point_map(m)
    assert (pp is plant._pp) and ((pp is None) == (path_points == "joints"))
    # what the plant's step computes: path-point pass, mj_step1, moment-arm terms
    if pp is not None:
        pp.pre(m, d)
    mujoco.mj_step1(m, d)
    if pp is not None:
        pp.post(m, d)
    mom_plant = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(mom_plant, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
    ids = np.array([m.actuator(n).id for n in MUSCLES])
    drv = TrackingDriver(m, ref)
    s = drv._load_scratch(m, d)
    forward_with_path_points(m, s, drv._pp)
    mom = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(mom, s.actuator_moment, s.moment_rownnz, s.moment_rowadr, s.moment_colind)
    np.testing.assert_allclose(mom[ids], mom_plant[ids], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.actuator_length[ids], d.actuator_length[ids], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.actuator_velocity[ids], d.actuator_velocity[ids], rtol=0, atol=1e-12)
    # the healthy internal model follows the plant's mode; its arms on the independent coordinates agree
    im = healthy_internal_model(m)
    assert is_reduced(im) == is_reduced(m)
    idrv = TrackingDriver(m, ref, internal_model=im)
    si = idrv._load_scratch(m, d)
    forward_with_path_points(im, si, idrv._pp)
    imom = np.zeros((im.nu, im.nv))
    mujoco.mju_sparse2dense(imom, si.actuator_moment, si.moment_rownnz, si.moment_rowadr, si.moment_colind)
    iids = np.array([im.actuator(n).id for n in MUSCLES])
    arm_plant = mom_plant[ids] @ drv.coords.jacobian(d)
    arm_int = imom[iids] @ idrv._icoords.jacobian(si)
    np.testing.assert_allclose(arm_int, arm_plant, rtol=0, atol=1e-12)
    np.testing.assert_allclose(si.actuator_length[iids], d.actuator_length[ids], rtol=0, atol=1e-12)
    np.testing.assert_allclose(si.actuator_velocity[iids], d.actuator_velocity[ids], rtol=0, atol=1e-10)
    # a mode mismatch between plant and internal model is refused
    other = healthy_internal_model(MujocoPlant(ModelVariant(orthosis=False),
                                               path_points="joints" if path_points == "kinematic" else "kinematic").model)
    with pytest.raises(ValueError, match="path points"):
        TrackingDriver(m, ref, internal_model=other)
