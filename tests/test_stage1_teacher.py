"""Stage 1 teacher diagnosis and variants (issue 6): the muscle-capacity check along the reference
(`training.stage1_capacity`) and `training.stage1_teacher.UprightBalanceDriver` (opt-in stance-leg load
compensation on hil_sim.balance_driver.BalanceDriver)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from training.config import load_config

CFG = "training/configs/stage1_bc_balance.yaml"


@pytest.fixture(scope="module")
def env():
    from training.envs_plant import PlantStage1Env

    return PlantStage1Env(dataclasses.replace(load_config(CFG).env, random_init_phase=False))


def test_options_validated():
    from training.stage1_teacher import UprightOptions

    with pytest.raises(ValueError, match="grf_comp"):
        UprightOptions(grf_comp=(0.0, 1.0))
    with pytest.raises(ValueError, match="height_kp"):
        UprightOptions(height_kp=float("nan"))
    with pytest.raises(ValueError, match="swing_extend"):
        UprightOptions(swing_extend=0.5, swing_extend_from=1.0)


def test_default_options_are_the_parent_driver(env):
    """No option set: the subclass's excitations equal BalanceDriver's over a 0.5 s walk (to 1e-6: a reset
    plant keeps the previous episode's contact sites, round-off apart), a knee compensation changes them."""
    from training.stage1_teacher import UprightOptions, attach

    runs = []
    for opts in (None, UprightOptions(), UprightOptions(grf_comp=(0.0, 1.0, 0.0))):
        attach(env, None, opts)
        env.reset(seed=0)
        labels = []
        for _ in range(100):
            _o, _r, term, _t, info = env.step(None)
            labels.append(info["teacher_action"])
            assert not term
        runs.append(np.array(labels))
    env._held.teacher = None
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-6, rtol=0)
    assert np.max(np.abs(runs[2] - runs[0])) > 1e-2


def test_contact_moments_equal_applied_contact_forces(env):
    """contact_moments (J^T F of the six sphere forces on the leg coordinates) equals what MuJoCo's own
    mj_applyFT makes of the same forces at the same points, projected on the independent coordinates."""
    from training.stage1_teacher import UprightOptions, attach

    drv = attach(env, None, UprightOptions(grf_comp=(0.0, 1.0, 0.0)))
    env.reset(seed=0)
    checked = 0
    for _ in range(120):
        env.step(None)
        p, m, d = env.plant, env.model, env.data
        if not np.any(p.foot_forces):
            continue
        qf = np.zeros(m.nv)
        pts = d.geom_xpos[p._sphere_geoms].copy()
        pts[:, 2] -= p._sphere_radii
        for i, f in enumerate(p.foot_forces):
            mujoco.mj_applyFT(m, d, np.asarray(f, float), np.zeros(3), pts[i], int(p._sphere_bodies[i]), qf)
        want = (drv.coords.jacobian(d).T @ qf)[drv._legs]
        got = drv.contact_moments(m, d)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        checked += 1
    env._held.teacher = None
    assert checked > 50
    # a loaded foot in front of nothing else: the vertical load loads the stance knee (non-zero moment)
    assert np.any(np.abs(got[[1, 4]]) > 1.0)


def test_knee_compensation_adds_the_negated_contact_moment(env):
    """grf_comp knee 1: the stance knee torque is the parent's plus -contact moment (before the clip)."""
    from training.stage1_teacher import UprightOptions, attach

    drv = attach(env, None, UprightOptions(grf_comp=(0.0, 1.0, 0.0)))
    env.reset(seed=0)
    seen = 0
    for _ in range(80):
        env.step(None)
        c = drv.last_comp
        st = drv.stance
        assert c[3 * (1 - st):3 * (1 - st) + 3].tolist() == [0.0, 0.0, 0.0]     # swing leg untouched
        assert c[3 * st] == 0.0 and c[3 * st + 2] == 0.0                      # only the knee
        seen += abs(c[3 * st + 1]) > 1.0
    env._held.teacher = None
    assert seen > 10


def test_ff_extra_adds_the_reference_moment_on_both_legs(env):
    """ff_extra (hip, knee, ankle): the torque is the parent's plus those multiples of the mass-scaled
    reference moment at the teacher's reference time, on both legs (same state, same phase)."""
    from training.stage1_teacher import UprightOptions, attach

    ff = (0.2, 0.3, 0.4)
    drv = attach(env, None, UprightOptions(ff_extra=ff))
    env.reset(seed=0)
    for _ in range(30):
        env.step(None)
    plain = attach(env, None, UprightOptions())
    for d in (drv, plain):
        d.phase_machine.reset(env.plant.time, drv.stance, drv.t_ref)
    t = env.plant.time
    tau_ff = drv.joint_torques(env.model, env.data, t)
    tau = plain.joint_torques(env.model, env.data, t)
    env._held.teacher = None
    want = np.tile(ff, 2) * drv._lookup(drv._mom, drv.t_ref)
    assert np.max(np.abs(want)) > 1.0
    np.testing.assert_allclose(tau_ff - tau, want, atol=1e-9)
    with pytest.raises(ValueError, match="ff_extra"):
        UprightOptions(ff_extra=(0.0, 1.0))


def test_vref_scale_scales_the_balance_speed_reference(env):
    from training.stage1_teacher import UprightOptions, attach

    base = attach(env, None, UprightOptions())._vref.copy()
    drv = attach(env, None, UprightOptions(vref_scale=0.5))
    env._held.teacher = None
    np.testing.assert_allclose(drv._vref, 0.5 * base)
    assert np.max(np.abs(base)) > 0.5
    with pytest.raises(ValueError, match="vref_scale"):
        UprightOptions(vref_scale=-1.0)


def test_walk_metrics_of_the_default_teacher(env):
    from training.stage1_teacher import evaluate_teacher

    res = evaluate_teacher(env, None, None, starts=(None,), limit_s=1.0)
    r = res["rows"][0]
    assert r["walked_s"] == 1.0 and res["n_full"] == 1
    assert 0.0 < r["joint_rmse_deg"] < 60.0 and len(r["per_joint"]) == 7
    assert r["ref_stance_knee_r_deg"] < 0.0           # knee flexion is negative


@pytest.fixture(scope="module")
def capacity_report():
    from training.stage1_capacity import run

    return run(CFG, samples=20, out=None)


def test_capacity_covers_the_reference_moments(capacity_report):
    """The healthy muscles at the reference state cover the reference ID moments at every sampled phase,
    per joint and jointly (18 activations in [0, 1] for the 6 moments at once)."""
    s = capacity_report["summary"]["per_joint"]
    for name, v in s.items():
        assert v["required_id"]["phases_over_capacity"] == [], name
        assert v["unmet_joint_solution"]["max_abs"] < 1.0, name
        lo, hi = v["capacity_range"]
        assert lo < 0.0 < hi
        assert 0.0 < v["max_utilisation"]["share"] < 0.8, name     # 0.26-0.52 at 100 samples


def test_mj_inverse_agrees_with_the_reference_inverse_dynamics(capacity_report):
    """mj_inverse on this model with the measured GRF at its CoP gives leg moments close to OpenSim's ID
    (same subject scaling), and a small pelvis residual in mid-stance."""
    rows = capacity_report["rows"]
    mid = [r for r in rows if 0.15 <= r["phase"] <= 0.45]
    ident = np.array([r["required_id"] for r in rows])
    mj = np.array([r["required_mj"] for r in rows])
    for j in range(6):
        assert np.corrcoef(ident[:, j], mj[:, j])[0, 1] > 0.8, j
    bw = capacity_report["summary"]["model_mass_kg"] * 9.81
    assert max(abs(r["pelvis_residual_mj"][1]) for r in mid) < 0.15 * bw


def test_leg_angle_phase_only_advances_within_its_limits():
    """LegAnglePhase pushes the contact phase's reference time ahead towards the time the reference leg had
    the current leg angle, in single support only, at most max_rate x the clock, never past max_frac of the
    reference step, and never back."""
    from hil_sim.balance_driver import ContactPhase
    from training.stage1_teacher import LegAnglePhase

    inner = ContactPhase((0.0, 0.6), 1.2)
    tables = [(np.array([-0.3, 0.3]), np.array([0.0, 0.6]))] * 2     # angle -0.3 .. 0.3 rad over 0.6 s
    pm = LegAnglePhase(inner, 1.0, tables, dt=0.005, max_rate=2.0, max_frac=0.9)
    pm.reset(0.0)
    angle = {"v": 0.3}
    pm.angle = lambda side: angle["v"]
    # double support (the swing foot has not lifted yet): no push
    assert pm.update(0.005, 0.5, 0.5) == pytest.approx(0.005)
    # lifted: the leg says 0.6 s, the rate limit allows one extra period per period
    t_ref = pm.update(0.010, 0.8, 0.0)
    assert t_ref == pytest.approx(0.015)
    for k in range(3, 61):
        t_ref = pm.update(0.005 * k, 0.8, 0.0)
    # pushed at 2x the clock until max_frac of the step (0.54 s, reached at t = 0.275 s), then the clock runs on
    assert t_ref == pytest.approx(0.54 + (0.3 - 0.275))
    angle["v"] = -0.3                                    # the leg says "early": the reference does not go back
    assert pm.update(2.0, 0.8, 0.0) >= 0.54 - 1e-12
    with pytest.raises(ValueError, match="leg_phase"):
        from training.stage1_teacher import UprightOptions

        UprightOptions(leg_phase=1.5)


def test_swing_hip_bump_only_in_the_reference_swing(env):
    from hil_sim.balance_driver import BalanceDriver
    from training.stage1_teacher import UprightBalanceDriver, UprightOptions

    plain = BalanceDriver(env.model, env.ref, control_dt=0.005)
    bumped = UprightBalanceDriver(env.model, env.ref, control_dt=0.005, options=UprightOptions(swing_hip_extra=0.2))
    j = plain.coords.index("hip_flexion_r")
    diff = bumped._q_tab[:, j] - plain._q_tab[:, j]
    ts = np.arange(plain._n + 1) * (plain._period / plain._n)
    loaded = np.array([env.ref.grf(t)[0][1] for t in ts]) >= 20.0
    assert np.max(diff) == pytest.approx(0.2, abs=2e-3)
    assert np.all(diff[loaded] == 0.0)
    other = [k for k in range(plain._q_tab.shape[1]) if k != j and k != plain.coords.index("hip_flexion_l")]
    assert np.array_equal(bumped._q_tab[:, other], plain._q_tab[:, other])


def test_touchdown_summary_matches_its_rows(capacity_report):
    """The reference's foot touchdown on this model's floor: the first sample at or after the measured heel
    strike whose lowest foot sphere is at or below the floor, and the one before it above."""
    rows = capacity_report["rows"]
    phases = np.array([r["phase"] for r in rows])             # rounded in the rows
    for side, name in enumerate(("right", "left")):
        td = capacity_report["summary"]["touchdown"][name]
        k = int(np.argmin(np.abs(phases - td["model_touchdown_phase"])))
        assert rows[k]["foot_clearance_m"][side] <= 0.0
        s = int(np.argmin(np.abs(phases - td["measured_heel_strike_phase"])))
        assert rows[s]["grf_vertical_n"][side] > 20.0 >= rows[s - 1]["grf_vertical_n"][side]
        if k != s:
            assert rows[k - 1]["foot_clearance_m"][side] > 0.0
        assert td["heel_height_at_strike_m"] == pytest.approx(rows[s]["heel_height_m"][side], abs=1e-3)  # rows rounded


def test_teacher_options_from_the_config(env):
    """bc.teacher_options -> UprightOptions (errors name the field); the env builds the subclass with them."""
    from training.stage1_teacher import UprightBalanceDriver, UprightOptions, options_from

    assert options_from(None) is None
    o = options_from({"grf_comp": [0.0, 0.7, 0.0], "leg_phase": 0.5})
    assert o == UprightOptions(grf_comp=(0.0, 0.7, 0.0), leg_phase=0.5)
    for bad, match in (({"knee_comp": 1.0}, "knee_comp"), ({"grf_comp": [1.0]}, "grf_comp"),
                       ({"leg_phase": "high"}, "leg_phase"), ({"swing_comp": 1}, "swing_comp")):
        with pytest.raises(ValueError, match=match):
            options_from(bad)
    cfg = load_config("training/configs/stage1_bc_balance_upright.yaml")
    assert options_from(cfg.bc["teacher_options"]).leg_phase > 0.0
    env._held.teacher = None
    t = env.balance_teacher(None, o)
    assert isinstance(t, UprightBalanceDriver) and t.options == o and t.plant is env.plant
    env._held.teacher = None


def test_upright_tuner_writes_state_and_resumes(tmp_path):
    """`stage1_teacher.tune`: start point scored, one generation on disk; asking for one more generation
    resumes (generation 1 not re-run: its history entry is kept as written), the same count is a no-op."""
    import json

    from hil_sim.balance_driver import BalanceGains
    from training.stage1_teacher import tune

    cfg = dataclasses.replace(load_config(CFG).env, max_episode_s=0.2)
    state = tmp_path / "s.json"
    st = tune(str(state), cfg, BalanceGains(), generations=1, popsize=3, limit_s=0.1, log=lambda s: None)
    assert st["gen"] == 1 and st["evals"] == 3 and state.is_file()
    first = json.loads(state.read_text())
    assert first["history"][0]["gen"] == 1 and first["best"]["cost"] <= first["start_point"]["cost"]
    st2 = tune(str(state), cfg, BalanceGains(), generations=2, popsize=3, limit_s=0.1, log=lambda s: None)
    assert st2["gen"] == 2 and st2["evals"] == 6 and st2["history"][0] == first["history"][0]
    assert st2["m"] != first["m"]  # the second generation moved the mean
    st3 = tune(str(state), cfg, BalanceGains(), generations=2, popsize=3, limit_s=0.1, log=lambda s: None)
    assert st3["evals"] == 6


def test_tuner_keeps_untuned_base_fields_centre_and_fit(tmp_path):
    """A base with a field the search does not move (stance_mode) is what every candidate runs; a centre's
    options are the start point's; the fit spec is kept in the state (and used: the teacher tracks it)."""
    from hil_sim.balance_driver import BalanceGains
    from training.stage1_teacher import tune

    cfg = dataclasses.replace(load_config(CFG).env, max_episode_s=0.2)
    centre = ({}, {"grf_comp": (0.0, 0.0, 0.0), "comp_ff_knee": 1.0, "leg_phase": 0.0})
    st = tune(str(tmp_path / "s.json"), cfg, BalanceGains(stance_mode="vmc", stance_joint_pd=0.5), generations=0,
              popsize=3, limit_s=0.1, log=lambda s: None, fit="iterations=2", start=centre)
    g, o = st["best"]["gains"], st["best"]["options"]
    assert g["stance_mode"] == "vmc" and g["stance_joint_pd"] == 0.5
    assert o["leg_phase"] == 0.0 and list(o["grf_comp"]) == [0.0, 0.0, 0.0] and o["comp_ff_knee"] == 1.0
    assert st["fit"] == "iterations=2" and st["start_center"]["options"]["leg_phase"] == 0.0


def test_candidate_cost_scores_a_blown_up_walk_as_a_fall(env, monkeypatch):
    """A candidate whose physics raises (non-finite state: the plant's ValueError) costs as a fall at the time
    it got to, with no RMSE (45 deg) and no speed, instead of ending the tuning run."""
    import training.stage1_teacher as st

    def boom(env_, start, limit_s):
        env_.reset(seed=0)
        for _ in range(10):
            env_.step(None)
        raise ValueError("EFM sphere 0: inputs must be finite")
    monkeypatch.setattr(st, "walk_metrics", boom)
    cost, rows = st.candidate_cost(env, {}, {}, (None,), 1.0)
    assert rows[0]["walked_s"] == pytest.approx(0.05) and "EFM" in rows[0]["error"]
    assert rows[0]["joint_rmse_deg"] is None
    assert cost == pytest.approx(5.0 * (1.0 - 0.05) + 45.0 + 10.0 * float(env.ground_speed))
