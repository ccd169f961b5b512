"""Kinematic path points (`MujocoPlant(path_points="kinematic")`, the default; `hil_sim.path_points`): the
muscle geometry equals the full model's with its couplings satisfied, the C loop equals the Python loop
bit for bit, the walk is stable and close to the slide-joint model's; `build_model` is untouched and
`path_points="joints"` still builds the slide-joint plant; every model variant builds on both."""

import mujoco
import numpy as np
import pytest

from hil_sim import plant_kernel
from hil_sim.model import MUSCLES, ModelVariant, build_model, neutral_qpos
from hil_sim.path_points import reduced_model
from hil_sim.physics_plant import MujocoPlant, SpringTrackingDriver

LEGS = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


def _poly(c, x):
    return c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4]))), c[1] + x * (2 * c[2] + x * (3 * c[3] + x * 4 * c[4]))


def _dense_moment(d, nu, nv):
    out = np.zeros((nu, nv))
    for a in range(nu):
        adr, nnz = d.moment_rowadr[a], d.moment_rownnz[a]
        out[a, d.moment_colind[adr:adr + nnz]] = d.actuator_moment[adr:adr + nnz]
    return out


def test_reduced_model_drops_only_the_path_point_slides():
    v = ModelVariant.soleus(87.5)
    full = build_model(v)
    red, pp = reduced_model(v)
    assert (full.nv, full.neq) == (38, 28) and (red.nv, red.neq) == (14, 4)
    assert pp.n_slides == 24 and pp.n_terms >= 10
    names = {red.joint(j).name for j in range(red.njnt)}
    assert {"knee_r_translation1", "knee_l_translation2", "orthosis_joint", *LEGS} <= names
    assert not any("-P" in n for n in names)
    np.testing.assert_array_equal(red.actuator_lengthrange[:18], full.actuator_lengthrange[:18])
    assert build_model(v).nv == 38                           # the default build is unchanged


def test_lengths_moment_arms_and_velocities_equal_the_full_model_with_satisfied_couplings():
    v = ModelVariant.soleus(87.5)
    full = build_model(v)
    red, pp = reduced_model(v)
    df, dr = mujoco.MjData(full), mujoco.MjData(red)
    rng = np.random.default_rng(1)
    for _ in range(12):
        q = neutral_qpos(full)
        qd = np.zeros(full.nv)
        for n in LEGS:
            j = full.joint(n)
            q[j.qposadr[0]] += rng.uniform(-1.0, 0.1) if "knee" in n else rng.uniform(-0.5, 0.5)
            qd[j.dofadr[0]] = rng.normal(0.0, 3.0)
        slopes = {}
        for i in range(full.neq):                             # every coupling exactly on its polynomial
            j1, j2 = full.eq_obj1id[i], full.eq_obj2id[i]
            x = q[full.jnt_qposadr[j2]] - full.qpos0[full.jnt_qposadr[j2]]
            val, slope = _poly(full.eq_data[i, :5], x)
            q[full.jnt_qposadr[j1]] = full.qpos0[full.jnt_qposadr[j1]] + val
            qd[full.jnt_dofadr[j1]] = slope * qd[full.jnt_dofadr[j2]]
            slopes[i] = slope
        df.qpos[:], df.qvel[:] = q, qd
        mujoco.mj_forward(full, df)
        for j in range(red.njnt):
            jf = full.joint(red.joint(j).name)
            dr.qpos[red.jnt_qposadr[j]] = q[jf.qposadr[0]]
            dr.qvel[red.jnt_dofadr[j]] = qd[jf.dofadr[0]]
        pp.pre(red, dr)
        mujoco.mj_forward(red, dr)
        pp.post(red, dr)
        # full model's moment arms with the path-point slides folded into their driving joints
        mf = _dense_moment(df, 18, full.nv)
        for i, slope in slopes.items():
            j1, j2 = full.eq_obj1id[i], full.eq_obj2id[i]
            if "-P" in full.body(full.jnt_bodyid[j1]).name:
                mf[:, full.jnt_dofadr[j2]] += mf[:, full.jnt_dofadr[j1]] * slope
        mr = _dense_moment(dr, 18, red.nv)
        cols_f = [full.joint(red.joint(j).name).dofadr[0] for j in range(red.njnt)]
        np.testing.assert_allclose(dr.actuator_length[:18], df.actuator_length[:18], rtol=0, atol=1e-12)
        np.testing.assert_allclose(mr, mf[:, cols_f], rtol=0, atol=1e-12)
        np.testing.assert_allclose(dr.actuator_velocity[:18], df.actuator_velocity[:18], rtol=0, atol=1e-11)
        knee = red.joint("knee_angle_r").dofadr[0]
        assert abs(mr[MUSCLES.index("vasti_r"), knee]) > 0.01  # a real moment arm was compared


def _spring_plant(path_points, dt=0.0025):
    v = ModelVariant.soleus(87.5, timestep=dt)
    p = MujocoPlant(v, path_points=path_points)
    return MujocoPlant(v, driver=SpringTrackingDriver(p.model, vertical_support=5000.0), path_points=path_points)


@pytest.mark.skipif(not plant_kernel.available(), reason="no C compiler for the plant kernel")
def test_c_loop_is_bitwise_the_python_loop_with_kinematic_path_points():
    from hil_sim.hybrid_driver import use_hybrid_driver

    def hybrid():
        p = MujocoPlant(ModelVariant.soleus(87.5), path_points="kinematic")
        use_hybrid_driver(p)
        return p

    for make in (lambda: _spring_plant("kinematic"), hybrid):
        a, b = make(), make()
        b._loop = None
        assert a.step_backend == "c"
        for k in range(60):
            for p in (a, b):
                p.set_actuator_command(1.0 if (k // 6) % 2 else 0.0)
                p.step((1, 7, 3)[k % 3])
        for f in ("qpos", "qvel", "act", "ctrl", "qacc", "actuator_moment", "actuator_velocity", "xfrc_applied"):
            assert np.array_equal(getattr(a.data, f), getattr(b.data, f)), f
        assert np.array_equal(a.model.body_pos, b.model.body_pos)


def test_kinematic_walk_is_stable_12_s_and_close_to_the_default():
    runs = {}
    for pp in ("joints", "kinematic"):
        p = _spring_plant(pp)
        qadr = [p.model.joint(j).qposadr[0] for j in LEGS]
        q, g, overlap = [], [], 0.0
        for k in range(2400):                                # 12 s, sampled every 5 ms
            if k % 10 == 0:
                p.set_actuator_command(1.0 if 0.3 < p.truth().gait_phase < 0.6 else 0.0)
            p.step(2)
            assert np.isfinite(p.data.qpos).all() and not p.fallen, f"{pp}: fell / NaN at {p.time:.2f} s"
            q.append(p.data.qpos[qadr].copy())
            f = p.grf()
            g.append((f[0, 1], f[1, 1]))
            overlap = max(overlap, float(np.max(p._sphere_radii - p.data.geom_xpos[p._sphere_geoms, 2])))
        runs[pp] = (np.array(q), np.array(g)[100:] / p.body_weight, overlap)
    (qj, gj, _), (qk, gk, ok) = runs["joints"], runs["kinematic"]
    assert ok < 0.04                                          # the feet sink by their Hertz overlap only
    rmse = np.degrees(np.sqrt(np.mean((qj - qk) ** 2, axis=0)))
    assert rmse.max() < 1.0, dict(zip(LEGS, rmse.round(2)))  # measured 0.01-0.37 deg over 20 s
    np.testing.assert_allclose(gk.max(0), gj.max(0), rtol=0.1)
    np.testing.assert_allclose(gk.mean(0), gj.mean(0), rtol=0.03)


@pytest.mark.parametrize("variant", [
    ModelVariant.soleus(0.0), ModelVariant.soleus(75.0), ModelVariant.soleus(87.5), ModelVariant.soleus(93.75),
    ModelVariant.soleus(20.0), ModelVariant(weakness={"tib_ant_r": 60.0, "vasti_l": 100.0}),
    ModelVariant(orthosis=False), ModelVariant(scaled=False), ModelVariant.soleus(87.5, timestep=0.005)],
    ids=["w0", "w75", "w87.5", "w93.75", "w20", "tib_ant", "no_orthosis", "generic", "dt5ms"])
def test_every_variant_builds_on_the_default_plant_and_on_slide_joints(variant):
    p = MujocoPlant(variant)
    assert p.path_points == "kinematic" and p._pp is not None and p.model.nv == 14 - (not variant.orthosis)
    full = MujocoPlant(variant, path_points="joints")
    assert full._pp is None and full.model.nv == 38 - (not variant.orthosis)
    for name, pct in variant.weakness.items():                # the weakness is in the reduced model too
        np.testing.assert_allclose(p.model.actuator(name).gainprm[2], full.model.actuator(name).gainprm[2])
        assert p.model.actuator(name).gainprm[2] == pytest.approx(
            (1.0 - pct / 100.0) * build_model(ModelVariant(orthosis=variant.orthosis, scaled=variant.scaled))
            .actuator(name).gainprm[2])
    p.step(int(round(0.25 / p.dt)))
    assert np.isfinite(p.data.qpos).all() and not p.fallen


def test_unknown_path_points_option_is_refused():
    with pytest.raises(ValueError, match="path_points"):
        MujocoPlant(ModelVariant(orthosis=False), path_points="rigid")


@pytest.mark.skipif(not plant_kernel.available(), reason="no C compiler for the plant kernel")
@pytest.mark.parametrize("driver", ["pose", "zero_no_orthosis"])
def test_kinematic_path_points_with_muscles_off_drivers_and_reset_noise(driver):
    from hil_sim.physics_plant import PoseHoldDriver, ZeroActivationDriver

    def make():
        if driver == "pose":
            return MujocoPlant(ModelVariant.soleus(87.5), driver=PoseHoldDriver(support=("pelvis_tx", "pelvis_tilt")),
                               path_points="kinematic", init_noise_rad=0.02)
        return MujocoPlant(ModelVariant(orthosis=False), driver=ZeroActivationDriver(), path_points="kinematic",
                           init_noise_rad=0.02)

    a, b = make(), make()
    b._loop = None
    for p in (a, b):
        p.reset(7)
        p.set_actuator_command(1.0)
        for _ in range(100):                                  # 1 s standing (or collapsing, passive human)
            p.step(4)
    assert np.array_equal(a.data.qpos, b.data.qpos) and np.array_equal(a.data.qvel, b.data.qvel)
    assert np.isfinite(a.data.qpos).all()
    if driver == "pose":
        assert not a.fallen


def test_hybrid_driver_walks_30_s_on_kinematic_path_points():
    from hil_sim.hybrid_driver import use_hybrid_driver

    p = MujocoPlant(ModelVariant.soleus(87.5), path_points="kinematic")
    use_hybrid_driver(p)
    overlap, loaded_r, loaded_l = 0.0, 0, 0
    while p.time < 30.0 - 1e-9:
        p.set_actuator_command(1.0 if 0.3 < p.truth().gait_phase < 0.6 else 0.0)
        p.step(4)
        assert np.isfinite(p.data.qpos).all() and not p.fallen, f"fell / NaN at {p.time:.2f} s"
        overlap = max(overlap, float(np.max(p._sphere_radii - p.data.geom_xpos[p._sphere_geoms, 2])))
        g = p.grf()
        loaded_r += g[0, 1] > 0.5 * p.body_weight
        loaded_l += g[1, 1] > 0.5 * p.body_weight
    assert overlap < 0.05 and loaded_r > 100 and loaded_l > 100
