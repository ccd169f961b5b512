"""hil_sim.hybrid_driver: springs elsewhere, the right ankle by its own Hill muscles (short tests)."""

import numpy as np
import pytest

from hil_sim.hybrid_driver import (
    ANKLE_MUSCLES_R,
    AnkleGains,
    AnkleMuscleDriver,
    default_ankle_gains,
    distribute_torque,
    load_ankle_gains,
    use_hybrid_driver,
)
from hil_sim.model import MUSCLES, ModelVariant
from hil_sim.physics_plant import MujocoPlant


def test_distribute_torque_least_norm_saturation_and_sign():
    tpa = np.array([-100.0, -200.0, 120.0])          # two plantarflexors, one dorsiflexor (N*m at a = 1)
    a = distribute_torque(-150.0, tpa)
    assert tpa @ a == pytest.approx(-150.0)
    assert a[2] == 0.0                               # the antagonist stays off
    assert a[1] / a[0] == pytest.approx(2.0)         # least norm: proportional to the torque per activation
    a = distribute_torque(-250.0, tpa)               # the stronger one saturates, the other takes the rest
    assert a[1] == pytest.approx(1.0) and tpa @ a == pytest.approx(-250.0)
    a = distribute_torque(-1000.0, tpa)              # more than they can: both at 1, not met
    assert a.tolist() == [1.0, 1.0, 0.0]
    a = distribute_torque(60.0, tpa, floor=0.01)     # floor activations are accounted for
    assert tpa @ a == pytest.approx(60.0) and a.min() == pytest.approx(0.01)


def _plant(omega, **kw):
    p = MujocoPlant(ModelVariant.soleus(omega), **kw)
    drv = use_hybrid_driver(p, seed=0)
    return p, drv


def test_driver_uses_healthy_forces_and_only_right_ankle_muscles():
    p, drv = _plant(87.5)
    healthy = MujocoPlant(ModelVariant.soleus(0.0)).model
    k = drv.muscle_names.index("soleus_r")
    assert drv.muscle_names == ANKLE_MUSCLES_R
    assert drv._prm[k, 2] == pytest.approx(healthy.actuator("soleus_r").gainprm[2])       # not the weak 12.5 %
    assert p.model.actuator("soleus_r").gainprm[2] == pytest.approx(0.125 * healthy.actuator("soleus_r").gainprm[2])
    # the right ankle is not sprung, the left one is
    assert p.model.jnt_stiffness[p.model.joint("ankle_angle_r").id] == 0.0
    assert p.model.jnt_stiffness[p.model.joint("ankle_angle_l").id] > 0.0
    p.step(40)
    u = drv.act(p.model, p.data, p.time)
    others = [i for i, n in enumerate(MUSCLES) if n not in ANKLE_MUSCLES_R]
    assert np.all(u[others] == 0.0) and np.all((u >= 0) & (u <= 1))


def test_driver_is_blind_to_the_orthosis_actuator():
    """Same state, different cable command: identical excitations (the driver never reads the orthosis)."""
    p, drv = _plant(87.5)
    p.step(100)
    u0 = drv.act(p.model, p.data, p.time).copy()
    p.data.ctrl[p._act_id] = 1.0
    p.actuator.command(1.0)
    u1 = drv.act(p.model, p.data, p.time).copy()
    assert np.array_equal(u0, u1)


def _walk(omega, seconds, assist=None, **kw):
    p, drv = _plant(omega, **kw)
    err, grf = [], []
    while p.time < seconds:
        tr = p.truth()
        q_ref = drv.ankle_reference(p.time)[0]
        if assist is not None:
            p.set_actuator_command(assist(tr, q_ref))
        p.step(2)
        tr = p.truth()
        assert not tr.fallen and np.isfinite(tr.ankle_angle_r)
        err.append(tr.ankle_angle_r - drv.ankle_reference(p.time)[0])
        if p.time > 0.5:
            grf.append(max(tr.grf_r[1], tr.grf_l[1]) / tr.body_weight)
    return float(np.degrees(np.sqrt(np.mean(np.square(err))))), max(grf)


def test_weakness_shows_and_a_push_off_assist_lowers_it():
    """4 s per run with the shipped gains: the severe weakness at least 1.4x the healthy ankle error (the
    weak plantarflexion feedback does not make it up); a hand-made push-off assist reduces it."""
    from bench.hybrid_driver import PushOffAssist

    healthy, g0 = _walk(0.0, 4.0)
    weak, g1 = _walk(93.75, 4.0)
    helped, _ = _walk(93.75, 4.0, PushOffAssist())
    print(f"ankle RMSE deg: healthy {healthy:.2f}, omega 93.75 {weak:.2f}, with push-off assist {helped:.2f}; "
          f"GRF peaks {g0:.2f} / {g1:.2f} BW")
    assert healthy < 4.5
    assert weak > 1.4 * healthy
    assert helped < weak
    assert max(g0, g1) < 4.0


def test_symmetric_gains_hide_the_weakness():
    """The old symmetric kp 400 feedback makes the weakness up (why the plantarflexion side is weak now).
    Shown on the slide-joint path points, where the gains were chosen: on the kinematic-path-point plant
    (MujocoPlant's default since the path-point switch) the two error ratios are about equal over 4 s
    (1.66 symmetric vs 1.60 default gains, measured), so there the claim does not hold."""
    sym = AnkleGains(kp=400.0, kd=20.0)
    errs = {}
    for omega in (0.0, 93.75):
        p = MujocoPlant(ModelVariant.soleus(omega), path_points="joints")
        drv = use_hybrid_driver(p, gains=sym, seed=0)
        e = []
        while p.time < 4.0:
            p.step(2)
            e.append(p.truth().ankle_angle_r - drv.ankle_reference(p.time)[0])
        errs[omega] = float(np.degrees(np.sqrt(np.mean(np.square(e)))))
    weak_default = _walk(93.75, 4.0, path_points="joints")[0]
    healthy_default = _walk(0.0, 4.0, path_points="joints")[0]
    assert errs[93.75] / errs[0.0] < weak_default / healthy_default


def test_gains_come_from_the_yaml(tmp_path):
    g = default_ankle_gains()
    assert g == load_ankle_gains()
    assert g.kp_plantar is not None and g.kp_plantar < g.kp        # weak plantarflexion-side feedback
    p, drv = _plant(87.5)
    assert drv.gains == g                                          # the default driver reads the file
    f = tmp_path / "g.yaml"
    f.write_text("ankle: {kp: 300, kd: 10, kp_plantar: null}\n")
    g2 = load_ankle_gains(f)
    assert (g2.kp, g2.kd, g2.kp_plantar, g2.kd_plantar) == (300.0, 10.0, None, None)
    f.write_text("ankle: {kp: 300, kq: 1}\n")
    with pytest.raises(ValueError, match="kq"):
        load_ankle_gains(f)
    f.write_text("ankle: {kp: -1}\n")
    with pytest.raises(ValueError, match="kp"):
        load_ankle_gains(f)
    with pytest.raises(FileNotFoundError, match="ankle"):
        load_ankle_gains(tmp_path / "missing.yaml")


def test_plantarflexion_side_feedback_uses_its_own_gains():
    """Same state: an ankle too dorsiflexed gets kp_plantar feedback, one too plantarflexed gets kp."""
    g = AnkleGains(kp=400.0, kd=0.0, kp_plantar=80.0, kd_plantar=0.0, feedforward=0.0)
    p = MujocoPlant(ModelVariant.soleus(0.0))
    drv = use_hybrid_driver(p, gains=g, seed=0)
    p.step(10)
    q_ref = drv.ankle_reference(p.time)[0]
    q_adr, v_adr = drv._ankle_q, drv._ankle_v
    for dq, kp in ((0.05, 80.0), (-0.05, 400.0)):
        p.data.qpos[q_adr] = q_ref + dq
        p.data.qvel[v_adr] = 0.0
        drv.act(p.model, p.data, p.time)
        assert drv.last_demand == pytest.approx(-kp * dq, rel=1e-9)


def test_demo_config_selects_the_driver():
    from hil_sim.demo import DemoError, hil_config_from_dict, load_hil_config

    assert load_hil_config().plant_driver == "ankle_muscle"
    assert hil_config_from_dict({"plant": {"driver": "spring"}}).plant_driver == "spring"
    with pytest.raises(DemoError, match="plant.driver"):
        hil_config_from_dict({"plant": {"driver": "cmc"}})


def test_demo_plant_has_the_chosen_driver():
    from hil_sim.demo import _construct_mujoco, hil_config_from_dict
    from hil_sim.physics_plant import SpringTrackingDriver

    p = _construct_mujoco(MujocoPlant, 87.5, hil_config_from_dict({"plant": {"driver": "ankle_muscle"}}))
    assert isinstance(p.driver, AnkleMuscleDriver) and p.variant.soleus_weakness_pct == 87.5
    p = _construct_mujoco(MujocoPlant, 87.5, hil_config_from_dict({"plant": {"driver": "spring"}}))
    assert type(p.driver) is SpringTrackingDriver


def test_demo_config_path_points_is_honoured_and_validated():
    from hil_sim.demo import DemoError, _construct_mujoco, hil_config_from_dict, load_hil_config

    assert load_hil_config().plant_path_points == "kinematic"          # the shipped default_hil.yaml
    kin = _construct_mujoco(MujocoPlant, 87.5, load_hil_config())
    joints = _construct_mujoco(MujocoPlant, 87.5, hil_config_from_dict({"plant": {"path_points": "joints"}}))
    assert kin.path_points == "kinematic" and joints.path_points == "joints"
    assert kin.model.nv < joints.model.nv                               # slide joints of the path points gone
    assert isinstance(kin.driver, AnkleMuscleDriver) and kin.variant.soleus_weakness_pct == 87.5
    with pytest.raises(DemoError, match="plant.path_points"):
        hil_config_from_dict({"plant": {"path_points": "slides"}})
