"""MujocoPlant: Plant protocol, static force balance, stability, actuator -> assist torque -> pHRI."""

import mujoco
import numpy as np
import pytest

from hil_sim.model import ModelVariant
from hil_sim.physics_plant import MujocoPlant, PoseHoldDriver, SpringTrackingDriver, ZeroActivationDriver
from hil_sim.plant import Plant, SensorTruth

UPRIGHT = ("pelvis_tx", "pelvis_tilt")     # held; the vertical stays free
FEET = ("calcn_r", "toes_r", "calcn_l", "toes_l", "talus_r", "talus_l", "orthosis_foot_plate")


def above_floor_except_feet(p) -> float:
    """Lowest COM height (m) of every body but the feet (which touch through the contact spheres)."""
    m = p.model
    ids = [i for i in range(2, m.nbody) if m.body(i).name not in FEET]
    return float(p.data.xipos[ids, 2].min())


@pytest.fixture(scope="module")
def standing():
    p = MujocoPlant(ModelVariant.soleus(87.5), driver=PoseHoldDriver(support=UPRIGHT))
    p.step(int(1.0 / p.dt))
    return p


def test_is_a_plant_and_truth_is_finite(standing):
    assert isinstance(standing, Plant)
    tr = standing.truth()
    assert isinstance(tr, SensorTruth)
    vals = [v for v in vars(tr).values() if isinstance(v, float)]
    assert np.isfinite(vals).all()
    assert tr.body_weight == pytest.approx(standing.model.body_subtreemass[0] * 9.81)


def test_static_standing_vertical_grf_sums_to_body_weight(standing):
    tr = standing.truth()
    total = tr.grf_r[1] + tr.grf_l[1]
    assert total == pytest.approx(tr.body_weight, rel=0.005)
    assert tr.grf_r_heel + tr.grf_r_fore == pytest.approx(tr.grf_r[1])
    assert abs(tr.grf_r[1] - tr.grf_l[1]) < 0.15 * tr.body_weight    # both feet carry weight
    assert not tr.fallen


def test_no_nan_no_deep_penetration_over_a_stretch():
    p = MujocoPlant(ModelVariant(), driver=PoseHoldDriver(support=UPRIGHT), init_noise_rad=0.03, seed=3)
    d = p.data
    feet = p._sphere_geoms
    worst = 0.0
    for _ in range(40):
        p.step(25)                                   # 2.5 s in all
        assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        worst = max(worst, float((p._sphere_radii - d.geom_xpos[feet, 2]).max()))
    assert worst < 0.03                              # spheres sink at most a few mm to cm
    # nothing but the (compliant) feet reaches the floor
    assert above_floor_except_feet(p) > 0.03
    assert not p.fallen
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0


def test_actuator_delay_assist_torque_and_phri_signs(standing):
    p = standing
    p.set_actuator_command(1.0)
    n_delay = int(round(p.actuator.params.delay_s / p.dt))
    p.step(n_delay - 1)
    assert p.truth().cable_force == 0.0
    p.step(int(0.5 / p.dt))
    tr = p.truth()
    assert tr.cable_force == pytest.approx(p.variant.actuator_max_force, rel=0.02)
    assert tr.assist_torque < -0.05 * tr.cable_force          # plantarflexion, moment arm > 5 cm
    assert tr.assist_torque > -0.12 * tr.cable_force
    # the cuff pushes the shin backwards (paper: -x), and carries the torque about the ankle axis
    assert tr.cuff_fx < -50.0
    fx_bw, _ = p.phri_bw()
    assert fx_bw == pytest.approx(tr.cuff_fx / tr.body_weight)
    # the orthosis stays on the shank: its angle follows the ankle within a few degrees
    assert abs(tr.orthosis_angle - tr.ankle_angle_r) < 0.05
    p.vent()
    p.step(2)
    assert p.truth().cable_force == 0.0
    p.set_actuator_command(float("nan"))
    p.step(int(0.3 / p.dt))
    assert p.truth().cable_force == 0.0


def test_reset_is_repeatable_and_seeded():
    p = MujocoPlant(ModelVariant(orthosis=False), driver=ZeroActivationDriver(), init_noise_rad=0.05)
    p.reset(seed=7)
    a = p.data.qpos.copy()
    p.step(10)
    p.reset(seed=7)
    assert np.array_equal(a, p.data.qpos) and p.time == 0.0
    p.reset(seed=8)
    assert not np.array_equal(a, p.data.qpos)


def test_truth_without_orthosis_reports_zero_orthosis_quantities():
    p = MujocoPlant(ModelVariant(orthosis=False), driver=PoseHoldDriver(support=UPRIGHT))
    p.step(40)
    tr = p.truth()
    assert tr.cable_force == tr.cuff_fx == tr.assist_torque == 0.0
    assert tr.grf_r[1] > 0


def test_reference_driven_walk_is_stable_for_a_few_strides():
    p = MujocoPlant(ModelVariant.soleus(87.5), driver=None)
    p = MujocoPlant(ModelVariant.soleus(87.5), driver=SpringTrackingDriver(p.model, vertical_support=5000.0))
    d = p.data
    x0 = d.xpos[p._pelvis_body, 0]
    contacts_r = contacts_l = 0
    for _ in range(25):                                    # 2.5 s, two strides
        p.step(int(0.1 / p.dt))
        assert np.isfinite(d.qpos).all()
        assert (p._sphere_radii - d.geom_xpos[p._sphere_geoms, 2]).max() < 0.04
        tr = p.truth()
        contacts_r += tr.grf_r[1] > 50
        contacts_l += tr.grf_l[1] > 50
    assert not p.fallen
    assert d.xpos[p._pelvis_body, 0] - x0 > 2.0          # it walked forward, ~1 m/s
    assert contacts_r > 3 and contacts_l > 3               # both feet took load


def test_thirty_seconds_of_walking_with_orthosis_is_stable():
    probe = MujocoPlant(ModelVariant.soleus(87.5))
    p = MujocoPlant(ModelVariant.soleus(87.5), driver=SpringTrackingDriver(probe.model, vertical_support=5000.0))
    d = p.data
    x0 = float(d.xpos[p._pelvis_body, 0])
    peak_grf = []
    for _ in range(300):
        p.set_actuator_command(1.0 if 0.3 < p.truth().gait_phase < 0.6 else 0.0)
        p.step(int(0.1 / p.dt))
        assert np.isfinite(d.qpos).all()
        assert (p._sphere_radii - d.geom_xpos[p._sphere_geoms, 2]).max() < 0.04
        assert above_floor_except_feet(p) > 0.0, f"a body went through the floor at {p.time:.1f} s"
        peak_grf.append(float(p.grf()[:, 1].max() / p.body_weight))
    assert not p.fallen
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    # it kept walking the whole time (OpenSim's +-5 m pelvis_tx range once stopped it after 4.6 s)
    assert d.xpos[p._pelvis_body, 0] - x0 > 0.9 * p.driver.ground_speed * 30.0
    assert max(peak_grf[20:]) < 2.5                        # no stumbles: vertical GRF < 2.5 body weights


@pytest.mark.slow
def test_thirty_seconds_with_driver_b_and_orthosis_contact_stability(capsys):
    """Driver (b) (`hil_sim.drivers.TrackingDriver`, muscles + pelvis residuals, healthy internal model
    with contact) on the HIL plant: Hunt-Crossley feet and EFM cuff stay stable for 30 s of walking.
    (Stability only: the tracking itself is poor on this plant, see the printed RMS errors.)"""
    from hil_sim.drivers import TrackingDriver, ground_height_profile, healthy_internal_model

    v = ModelVariant.soleus(87.5)
    probe = MujocoPlant(v)
    m = probe.model
    ref = SpringTrackingDriver(m)
    feet = [m.geom(f"hc_{n}").id for n in ("r_heel", "r_fore", "r_toe", "l_heel", "l_fore", "l_toe")]
    profile = ground_height_profile(m, ref.reference, feet)
    drv = TrackingDriver(m, ref.reference, ground_offset=lambda t: profile(t) - 0.003,
                         ground_speed=ref.ground_speed, internal_model=healthy_internal_model(m))
    p = MujocoPlant(v, driver=drv)
    d = p.data
    x0 = float(d.xpos[p._pelvis_body, 0])
    err = []
    for _ in range(300):
        p.set_actuator_command(1.0 if 0.3 < p.truth().gait_phase < 0.6 else 0.0)
        p.step(int(0.1 / p.dt))
        assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        assert (p._sphere_radii - d.geom_xpos[p._sphere_geoms, 2]).max() < 0.04
        assert above_floor_except_feet(p) > 0.0, f"a body went through the floor at {p.time:.1f} s"
        assert not p.fallen, f"fell at {p.time:.1f} s"
        err.append(d.qpos[drv.coords.qadr] - drv.target(p.time)[0])
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert d.xpos[p._pelvis_body, 0] - x0 > 0.8 * ref.ground_speed * 30.0
    rms = np.rad2deg(np.sqrt(np.mean(np.square(err), axis=0)))
    with capsys.disabled():
        print("\ndriver (b) on the HIL plant, 30 s, RMS error to the reference (deg):",
              dict(zip(drv.coords.names[3:], np.round(rms[3:], 1))), "pelvis_tilt", round(float(rms[0]), 1))


def test_swapped_driver_does_not_inherit_the_spring_drivers_springs():
    """The default spring walk writes joint springs into the model at reset; after swapping in a
    driver that springs nothing, a reset must restore the compiled passive elements."""
    p = MujocoPlant(ModelVariant.soleus(87.5))
    k0 = p._passive0[0].copy()
    p.reset(0)
    hip = p.model.joint("hip_flexion_r").id
    assert p.model.jnt_stiffness[hip] > 0 and k0[hip] == 0
    p.driver = ZeroActivationDriver()
    p.reset(0)
    np.testing.assert_array_equal(p.model.jnt_stiffness, k0)
    np.testing.assert_array_equal(p.model.dof_damping, p._passive0[1])
