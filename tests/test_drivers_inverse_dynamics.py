"""hil_sim.cmc_driver (experimental driver (b) for the HIL plant): the parts that are verified."""

import mujoco
import numpy as np
import pytest

from hil_sim import cmc_driver as cd
from hil_sim.model import MUSCLES, ModelVariant
from hil_sim.physics_plant import MujocoPlant, SpringTrackingDriver, ZeroActivationDriver


def test_vectorised_muscle_laws_equal_mujocos():
    p = MujocoPlant(ModelVariant())
    p.step(300)                                             # a walking pose: lengths and speeds vary
    m, d = p.model, p.data
    ids = np.array([m.actuator(n).id for n in MUSCLES])
    prm, lr, acc0 = m.actuator_gainprm[ids, :9], m.actuator_lengthrange[ids], m.actuator_acc0[ids]
    rng = np.random.default_rng(0)
    for scale in (1.0, *rng.uniform(0.6, 1.5, 5)):          # also far from the pose (every FL/FV branch)
        ln = d.actuator_length[ids] * scale
        vel = d.actuator_velocity[ids] * scale * 20.0
        gain = cd.muscle_gain(ln, vel, lr, acc0, prm)
        bias = cd.muscle_bias(ln, lr, acc0, m.actuator_biasprm[ids, :9])
        ref_g = [mujoco.mju_muscleGain(ln[i], vel[i], lr[i], acc0[i], prm[i]) for i in range(len(ids))]
        ref_b = [mujoco.mju_muscleBias(ln[i], lr[i], acc0[i], m.actuator_biasprm[ids[i], :9]) for i in range(len(ids))]
        assert np.allclose(gain, ref_g, rtol=1e-12, atol=1e-9)
        assert np.allclose(bias, ref_b, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("path_points", ["kinematic", "joints"])
@pytest.mark.parametrize("orthosis", [False, True])
def test_inverse_dynamics_with_ideal_torques_gives_the_desired_accelerations(orthosis, path_points):
    """Apply the driver's leg torque demand as ideal joint torques (muscles passive): one physics step
    then produces the desired accelerations - the contact, cuff, damper and coupling terms are right
    (on both path-point models; the kinematic one with the plant's path-point pass around mj_step1)."""
    v = ModelVariant(orthosis=orthosis)
    p = MujocoPlant(v, driver=ZeroActivationDriver(), path_points=path_points)
    m, d = p.model, p.data
    ref = SpringTrackingDriver(m)
    drv = cd.InverseDynamicsDriver(m, ref.reference, ground_offset=ref.ground_offset - 0.01,
                                   ground_speed=ref.ground_speed, control_dt=p.dt)
    t = 0.3                                                 # right stance: the right foot carries load
    q, qd, qdd = drv.target(t)
    drv.coords.set_state(d, q, qd)
    if orthosis:
        for k in ("qpos", "qvel"):
            adr = "qposadr" if k == "qpos" else "dofadr"
            getattr(d, k)[getattr(m.joint("orthosis_joint"), adr)[0]] = getattr(d, k)[getattr(m.joint("ankle_angle_r"), adr)[0]]
    pp = p._pp                                              # kinematic path points (the default plant)
    if pp is not None:
        pp.pre(m, d)
    mujoco.mj_forward(m, d)
    mujoco.mj_step1(m, d)
    if pp is not None:
        pp.post(m, d)
    p._apply_foot_contact()
    if orthosis:
        p._apply_cuff_contact()
    captured = {}
    solve = cd.bounded_least_squares

    def spy(a, b, *args, **kw):
        captured["rhs"] = b[:6].copy()
        return solve(a, b, *args, **kw)

    cd_solve, cd.bounded_least_squares = cd.bounded_least_squares, spy
    try:
        drv.act(m, d, t)                                     # writes the pelvis residual too
    finally:
        cd.bounded_least_squares = cd_solve
    assert p.foot_forces[:3, 2].sum() > 100.0
    d.ctrl[:len(MUSCLES)] = 0.0
    d.act[:len(MUSCLES)] = 0.0                               # muscles give their passive force only
    d.qfrc_applied[drv.coords.dadr[drv._legs]] += captured["rhs"]
    mujoco.mj_step2(m, d)
    got = d.qacc[drv.coords.dadr]
    acc_des = qdd                                            # on the reference: PD terms are zero
    legs = drv._legs
    tol = 8.0 if orthosis else 3.0     # rad/s^2 (references reach ~50); implicit dampers, orthosis hinge
    assert np.max(np.abs(got[legs] - acc_des[legs])) < tol, (got[legs], acc_des[legs])
    assert np.max(np.abs(got[drv._pel] - acc_des[drv._pel])) < 1.0
