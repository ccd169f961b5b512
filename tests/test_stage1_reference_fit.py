"""The reference fitted to the Stage 1 model's feet (issue 6, `training.reference_fit`): loaded feet on the
floor at the measured contact events, swing feet clear, small joint changes, smooth splines, consistent
moments; the fitted reference drives BalanceDriver and starts the env."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hil_sim.reference import COORDINATES, MOMENTS
from training.config import load_config

CFG = "training/configs/stage1_bc_balance.yaml"


@pytest.fixture(scope="module")
def env():
    from training.envs_plant import PlantStage1Env

    return PlantStage1Env(dataclasses.replace(load_config(CFG).env, random_init_phase=False))


@pytest.fixture(scope="module")
def fit(env):
    from training.reference_fit import fit_reference

    return fit_reference(env.model, env.ref)


def test_options_validated():
    from training.reference_fit import FitOptions, fit_options_from

    with pytest.raises(ValueError, match="scales"):
        FitOptions(scales=(1.0, 2.0))
    with pytest.raises(ValueError, match="moments"):
        FitOptions(moments="opensim")
    with pytest.raises(ValueError, match="clearance_m"):
        FitOptions(clearance_m=-0.01)
    with pytest.raises(ValueError, match="unknown field 'clearence_m'"):
        fit_options_from("clearence_m=0.02")
    with pytest.raises(ValueError, match="field=value"):
        fit_options_from("moments")
    o = fit_options_from("moments=mj;clearance_m=0.02;iterations=5")
    assert (o.moments, o.clearance_m, o.iterations) == ("mj", 0.02, 5)
    assert fit_options_from({"smooth": 2}).smooth == 2.0


def test_fitted_reference_rejects_bad_tables(env):
    from training.reference_fit import FittedReference

    n = env.ref._q.knots.size - 1
    with pytest.raises(ValueError, match="q_knots"):
        FittedReference(env.ref, np.zeros((n, 3)), env.ref._mom._y[:-1])
    bad = env.ref._q._y[:-1].copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="q_knots"):
        FittedReference(env.ref, bad, env.ref._mom._y[:-1])


def test_unchanged_knots_reproduce_the_original(env):
    """FittedReference on the original's own knot values is the original (q, qd, qdd, moments, GRF)."""
    from training.reference_fit import FittedReference

    same = FittedReference(env.ref, env.ref._q._y[:-1], env.ref._mom._y[:-1])
    for t in (0.0, 0.37, 1.1, 2.9):
        np.testing.assert_allclose(same.q(t), env.ref.q(t), atol=1e-12)
        np.testing.assert_allclose(same.qdd(t), env.ref.qdd(t), atol=1e-9)
        np.testing.assert_allclose(same.at(t).moments, env.ref.at(t).moments, atol=1e-12)
        np.testing.assert_array_equal(same.at(t).grf_r, env.ref.at(t).grf_r)


def test_loaded_feet_touch_the_floor_at_the_measured_events(env, fit):
    """Before: the loaded feet up to 4 cm off the floor, first touch 0.13-0.16 cycle late; after: every loaded
    foot's lowest sphere within 5 mm of the floor, touchdown within 0.03 cycle of the measured heel strike."""
    rep = fit.report
    assert rep["loaded_foot_lowest_sphere"]["before"]["max_abs_cm"] > 3.0
    assert rep["loaded_foot_lowest_sphere"]["after"]["max_abs_cm"] < 0.5
    assert rep["loaded_foot_lowest_sphere"]["after"]["rms_cm"] < 0.15
    for side in ("right", "left"):
        td = rep["touchdown"][side]
        assert td["touchdown_phase_before"] - td["measured_strike_phase"] > 0.1
        assert td["touchdown_phase_after"] - td["measured_strike_phase"] <= 0.03
    z = np.array(rep["sphere_heights_cm"]["after"])
    assert z.min() > -0.5                                  # no sphere deep in the floor anywhere
    ph = np.array(rep["sphere_heights_cm"]["phase"])
    mid_left_swing = (ph > 0.3) & (ph < 0.4)              # where the original's left toe dipped into the floor
    assert z[mid_left_swing, 3:].min() > 0.3


def test_joint_changes_are_small_and_smooth(env, fit):
    """Mean angle RMSE of the fitted reference to the original below 2 deg (a floor on the achievable
    eval RMSE), no knot changed by more than 5 deg, accelerations not much beyond the original's."""
    rep = fit.report
    assert rep["rmse_fitted_vs_original_deg"]["mean"] < 2.0
    assert np.max(np.abs(np.degrees(fit.delta[:, 1:]))) < 5.0
    acc = rep["qdd_abs_max_rad_s2"]
    assert acc["fitted"][0] < 2.0 * acc["original"][0] + 1.0      # pelvis_ty: no kinks from the floor alignment
    for a_f, a_o in zip(acc["fitted"][1:], acc["original"][1:], strict=True):
        assert a_f < 1.5 * a_o + 5.0
    # pelvis_tx, lumbar and everything but the fitted coordinates unchanged
    for c in ("pelvis_tx", "lumbar_extension"):
        i = COORDINATES.index(c)
        assert fit.reference.q(0.42)[i] == pytest.approx(env.ref.q(0.42)[i], abs=1e-12)


def test_moments_follow_mj_inverse(env, fit):
    """id_delta moments: the pipeline's ID where the kinematics did not change; with moments="mj" the
    fitted moments are mj_inverse's (divided by the mass scale), which differ from the ID modes."""
    from training.reference_fit import FitOptions, _id_moments_at, fit_reference
    from training.stage1_capacity import _cop_rows

    assert set(fit.report["moments_change_nm_subject_scale"]) == set(MOMENTS)
    mj = fit_reference(env.model, env.ref, FitOptions(moments="mj", iterations=3)).reference
    t = float(mj._mom.knots[17])
    import mujoco

    from hil_sim.drivers import CoordinateMap
    scale = float(env.model.body_subtreemass[0]) * 9.81 / env.ref.body_weight_n
    want, _ = _id_moments_at(env.model, mujoco.MjData(env.model), CoordinateMap(env.model), mj.q(t), mj.qd(t),
                             mj.qdd(t), _cop_rows(env.ref)(t))
    np.testing.assert_allclose(mj.at(t).moments * scale, want, rtol=1e-9, atol=1e-9)


def test_balance_driver_and_env_start_on_the_fitted_reference(env, fit):
    """BalanceDriver takes the fitted reference; the env started in its state puts both loaded feet on the
    floor at phase 0 (double support: right heel and left toe loaded within 0.2 s), the original does not."""
    from training.stage1_teacher import attach

    attach(env, None, None, fit.reference)
    loads = {}
    for name, start in (("original", None), ("fitted", fit.reference)):
        env.set_start_reference(start)
        env.reset(seed=0)
        both = 0
        for _ in range(40):
            _o, _r, term, _t, _i = env.step(None)
            assert not term
            gr, gl = env.grf()
            both += int(gr[1] > 20.0 and gl[1] > 20.0)
        loads[name] = both
    env.set_start_reference(None)
    env._held.teacher = None
    assert loads["fitted"] >= 10 and loads["fitted"] > loads["original"]


def test_bc_section_names_the_fitted_teacher(env):
    """bc.teacher_reference / teacher_start_fitted (training.stage1_teacher.attach_from_bc): the teacher
    tracks a FittedReference and the env starts in its state; start_fitted alone is refused."""
    from hil_sim.balance_driver import BalanceDriver
    from training.reference_fit import FittedReference
    from training.stage1_teacher import UprightBalanceDriver, attach_from_bc

    with pytest.raises(ValueError, match="teacher_reference"):
        attach_from_bc(env, {"teacher_start_fitted": True})
    with pytest.raises(ValueError, match="unknown field"):
        attach_from_bc(env, {"teacher_reference": {"clearence_m": 0.01}})
    drv = attach_from_bc(env, {"teacher_reference": {"iterations": 4}, "teacher_start_fitted": True,
                               "teacher_gains": {"feedforward": 1.0}})
    assert type(drv) is BalanceDriver and isinstance(drv.reference, FittedReference)
    assert drv.gains.feedforward == 1.0 and env._start is not None
    env.reset(seed=0)
    q_start = env.q()
    env.set_start_reference(None)
    env.reset(seed=0)
    assert 0.001 < np.max(np.abs(q_start - env.q())) < 0.1
    drv = attach_from_bc(env, {"teacher_options": {"leg_phase": 0.5}})
    assert isinstance(drv, UprightBalanceDriver) and drv.reference is env.ref
    env._held.teacher = None


def test_fitted_teacher_config_builds_its_teacher(env):
    """training/configs/stage1_bc_balance_fitted.yaml: a valid Stage 1 config whose bc section gives the vmc
    UprightBalanceDriver on the fitted reference (what `afo-train stage1` would clone)."""
    from training.reference_fit import FittedReference
    from training.stage1_teacher import UprightBalanceDriver, attach_from_bc

    cfg = load_config("training/configs/stage1_bc_balance_fitted.yaml")
    assert cfg.stage == "stage1" and cfg.env.residual_scale == 0.0 and cfg.bc["teacher"] == "balance"
    drv = attach_from_bc(env, cfg.bc)
    env._held.teacher = None
    assert isinstance(drv, UprightBalanceDriver) and isinstance(drv.reference, FittedReference)
    assert drv.gains.stance_mode == "vmc" and drv.options.leg_phase == 0.0
