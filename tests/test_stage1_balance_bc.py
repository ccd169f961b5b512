"""Stage 1 BC from the BalanceDriver (issue 6 fast path): config keys honoured / rejected, the plant
the env builds, the plant-loop teacher and its labels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml

from training.config import ConfigError, EnvConfig, load_config

CFG = "training/configs/stage1_bc_balance.yaml"


def _write(tmp_path, **changes):
    raw = yaml.safe_load(open(CFG))
    for where, key, value in changes.values():
        (raw[where] if where else raw)[key] = value
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_config_keys_loaded():
    cfg = load_config(CFG)
    assert cfg.env.path_points == "kinematic"
    assert cfg.env.stage1_orthosis is True
    assert cfg.env.residual_scale == 0.0
    assert cfg.bc["teacher"] == "balance"
    base = load_config("training/configs/stage1_fast_hil.yaml")
    assert base.env.path_points == "joints" and base.env.stage1_orthosis is False
    assert base.bc.get("teacher", "tracking") == "tracking"


@pytest.mark.parametrize("change, match", [
    (("bc", "teacher", "cmc"), "bc.teacher"),
    (("env", "stage1_orthosis", "yes"), "stage1_orthosis"),
    (("env", "path_points", "slide"), "path_points"),
    (("env", "physics", "standin"), "physics: hil"),
])
def test_bad_values_rejected(tmp_path, change, match):
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, a=change))


def _env(**kw):
    from training.envs_plant import PlantStage1Env

    cfg = dataclasses.replace(load_config(CFG).env, random_init_phase=False, **kw)
    return PlantStage1Env(cfg)


def test_env_builds_the_configured_plant():
    env = _env()
    assert env.plant.path_points == "kinematic" and env.plant.has_orthosis
    assert "orthosis attached, actuator off" in env.model_description
    assert "kinematic" in env.model_description
    plain = _env(path_points="joints", stage1_orthosis=False)
    assert plain.plant.path_points == "joints" and not plain.plant.has_orthosis
    assert plain.model.nv > env.model.nv          # slide-joint path points add dofs
    assert env.observation_space.shape == (37,) and env.reset(seed=0)[0].shape == (37,)


def test_step_none_needs_teacher():
    env = _env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="balance_teacher"):
        env.step(None)


def test_teacher_walks_and_follows_the_student():
    env = _env()
    tch = env.balance_teacher()
    env.reset(seed=0)
    for _ in range(200):                                   # 1 s driven by the teacher
        _o, _r, term, _tr, info = env.step(None)
        assert not term
    a = info["teacher_action"]
    assert a.shape == (18,) and np.all(a >= 0.0) and np.all(a <= 1.0)
    assert tch.phase_machine.strikes >= 1
    # the student drives (held excitations of the last label): the teacher is still called each period
    t_before = tch.t_ref
    labels = []
    for _ in range(10):
        _o, _r, term, _tr, info = env.step(a)
        labels.append(info["teacher_action"])
        if term:
            break
    assert tch.t_ref != t_before
    assert not np.allclose(labels[0], labels[-1])          # fresh labels of the student's states


def test_collect_balance_pairs():
    from training.bc import collect_balance

    env = _env(max_episode_s=0.2)
    env.balance_teacher()
    d = collect_balance(env, 60, seed=0)
    assert d["obs"].shape == (60, 37) and d["act"].shape == (60, 18)
    assert len(d["episode_s"]) >= 2                      # truncated at 0.2 s and reset
    # teacher-driven from phase 0 each episode: the first label repeats after the reset
    np.testing.assert_allclose(d["act"][0], d["act"][40], atol=1e-6)
    assert EnvConfig().stage1_orthosis is False


def test_behaviour_clone_from_balance_teacher(tmp_path):
    """bc.teacher: balance is honoured end to end: pairs from the plant-loop teacher, DAgger, best-round
    selection on the student's phase-0 walk, teacher detached afterwards (SAC / eval run the student)."""
    from training.bc import _behaviour_clone
    from training.train import build_sac

    cfg = load_config(CFG)
    bc = dict(cfg.bc, steps=40, epochs=1, dagger_rounds=1, dagger_steps=20, select_best=True)
    cfg = dataclasses.replace(cfg, bc=bc, run_dir=str(tmp_path), sac=dataclasses.replace(cfg.sac, net_arch=(8,),
                              buffer_size=100), env=dataclasses.replace(cfg.env, max_episode_s=0.1))
    from training.envs_plant import PlantStage1Env

    env = PlantStage1Env(cfg.env)
    model = build_sac(cfg, env)
    info = _behaviour_clone(model, cfg, env)
    assert info["teacher"] == "balance" and info["bc_pairs"] == 60
    assert [r["round"] for r in info["rounds"]] == [0, 1]
    walks = [r["student_walk_s"] for r in info["rounds"]]
    assert all(0.0 < w <= 10.0 for w in walks)
    assert info["selected_student_walk_s"] == max(walks)
    assert env._held.teacher is None
    assert env.cfg.max_episode_s == 0.1                   # student_walk_s restored the env config


def test_teacher_gains_overrides_and_errors():
    from training.bc import teacher_gains

    g = teacher_gains({"kp_knee": 200, "torso_lean": -0.05})
    assert g.kp_knee == 200.0 and isinstance(g.kp_knee, float) and g.torso_lean == -0.05
    assert teacher_gains(None).kp_knee == teacher_gains({}).kp_knee
    with pytest.raises(ValueError, match="bc.teacher_gains.kp_kne: not a BalanceGains field"):
        teacher_gains({"kp_kne": 1.0})
    with pytest.raises(ValueError, match="bc.teacher_gains.kp_knee: must be a finite number"):
        teacher_gains({"kp_knee": "stiff"})


def test_torso_lean_changes_the_stance_hip_torque_only():
    """BalanceGains.torso_lean shifts the pelvis-tilt target of the torso PD: the stance hip torque moves
    by kp_torso * lean (SIMBICON: the stance hip holds the torso), nothing else."""
    from hil_sim.balance_driver import BalanceDriver, BalanceGains

    env = _env()
    env.reset(seed=0)
    taus = []
    for lean in (0.0, 0.02):
        drv = BalanceDriver(env.model, env.ref, gains=dataclasses.replace(BalanceGains(), torso_lean=lean))
        taus.append(drv.joint_torques(env.model, env.data, 0.0))
    d = taus[1] - taus[0]
    st = 0 if drv.stance == 0 else 3                       # hip_flexion of the stance leg in LEG_DOFS
    assert d[st] == pytest.approx(-BalanceGains().kp_torso * 0.02, rel=1e-9)
    assert np.allclose(np.delete(d, st), 0.0)


def test_tune_teacher_writes_state_and_resumes(tmp_path):
    """The sep-CMA-ES teacher tuner: defaults scored first, one generation of candidates, state on disk;
    a second call with more generations resumes (no generation re-run), one with the same count is a no-op."""
    import json

    from training.bc import TUNED_GAINS, teacher_cost, tune_balance_teacher

    cfg = dataclasses.replace(load_config(CFG).env, max_episode_s=0.2)
    state = tmp_path / "s.json"
    st = tune_balance_teacher(str(state), cfg, generations=1, popsize=4, starts=(None,), limit_s=0.1, log=lambda s: None)
    assert st["gen"] == 1 and st["evals"] == 4 and len(st["m"]) == len(TUNED_GAINS)
    assert st["default"]["rows"][0]["walked_s"] == pytest.approx(0.1)
    assert st["best"]["cost"] <= st["default"]["cost"]
    saved = json.loads(state.read_text())
    assert saved["gen"] == 1 and saved["m"] == st["m"]
    st2 = tune_balance_teacher(str(state), cfg, generations=2, popsize=4, starts=(None,), limit_s=0.1, log=lambda s: None)
    assert st2["gen"] == 2 and st2["evals"] == 8 and len(st2["history"]) == 2
    st3 = tune_balance_teacher(str(state), cfg, generations=2, popsize=4, starts=(None,), limit_s=0.1, log=lambda s: None)
    assert st3["evals"] == 8
    # the cost: 5 s per second not walked + the clock-time joint RMSE; the tuner's best is reproducible
    from training.envs import make_env

    env = make_env("stage1", dataclasses.replace(cfg, residual_scale=0.0, max_episode_s=1.0))
    c, rows = teacher_cost(env, st2["best"]["gains"], (None,), 0.1)
    assert c == pytest.approx(st2["best"]["cost"]) and c == pytest.approx(
        5.0 * (0.1 - rows[0]["walked_s"]) + rows[0]["joint_rmse_deg"]
        + 10.0 * max(0.0, env.ground_speed - rows[0]["speed_m_s"]))


def test_stance_knee_scale_scales_the_stance_knee_pd_only():
    from hil_sim.balance_driver import BalanceDriver, BalanceGains

    env = _env()
    env.reset(seed=0)
    env.data.qpos[env.coords.qadr[env.coords.index("knee_angle_r")]] -= 0.2      # a crouched right knee
    env.data.qpos[env.coords.qadr[env.coords.index("knee_angle_l")]] -= 0.2
    taus = []
    for scale in (1.0, 2.0):
        drv = BalanceDriver(env.model, env.ref, gains=dataclasses.replace(BalanceGains(), stance_knee_scale=scale))
        taus.append(drv.joint_torques(env.model, env.data, 0.0))
    d = taus[1] - taus[0]
    knee = 3 * drv.stance + 1
    assert abs(d[knee]) > 10.0                             # kp_knee * ~0.2 rad more
    assert np.allclose(np.delete(d, knee), 0.0)


def test_teacher_compiled_solver_equals_numpy():
    """The env's teacher runs hil_sim.muscle_solver (solver="c"); its excitations equal the numpy
    static optimisation's on the same state (round-off)."""
    import mujoco

    from hil_sim.balance_driver import BalanceDriver

    env = _env()
    tch = env.balance_teacher()
    assert tch._tta is not None
    env.reset(seed=0)
    for _ in range(40):
        env.step(None)
    ref = BalanceDriver(env.model, env.ref, control_dt=env.cfg.control_dt, foot_sink_m=env.cfg.foot_sink_m)
    d1, d2 = mujoco.MjData(env.model), mujoco.MjData(env.model)
    for d in (d1, d2):
        mujoco.mj_copyData(d, env.model, env.data)
    for drv in (tch, ref):
        drv.reset()
        drv.last_activation = env.data.act[drv.muscle_ids].copy()
    a_c = tch.act(env.model, d1, env.plant.time)
    a_np = ref.act(env.model, d2, env.plant.time)
    np.testing.assert_allclose(a_c, a_np, atol=1e-6)
    with pytest.raises(ValueError, match="solver"):
        BalanceDriver(env.model, env.ref, solver="fortran")
