"""Stage 1 (pi_human): fast-path behaviour cloning, critic warm-up, driver (a) observation and plant run,
the shipped artifact and its eval report."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training.config import EnvConfig, load_config
from training.envs import Stage1Env

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env():
    return Stage1Env(EnvConfig(soleus_weakness_pct=0.0, random_init_phase=False, residual_scale=1.0))


def test_human_observer_matches_the_training_env_observation(env):
    """Driver (a)'s observation (HumanObserver on MuJoCo state) is the env's 37-vector, element by element."""
    from hil_sim.drivers import HumanObserver, TrackingDriver

    env.reset(seed=0)
    drv = TrackingDriver(env.sim.model, env.ref, ground_offset=env.ground_offset, ground_speed=env.ground_speed)
    obs_fn = HumanObserver(env.sim.model)
    for _ in range(40):                                   # walk a little so that activations, speeds, GRFs are non-trivial
        env.step(drv.act(env.sim.model, env.sim.data, env.t))
    mine = obs_fn(env.sim.model, env.sim.data, env.t)
    theirs = env.observation()
    assert mine.shape == (37,) and mine.dtype == np.float32
    assert np.abs(theirs[33]) > 0.05 or np.abs(theirs[35]) > 0.05          # a foot is loaded
    np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=1e-6)


def test_bc_collect_labels_every_state_with_the_expert(env):
    from training.bc import collect, make_expert

    env.residual_scale = 1.0
    expert = make_expert(env)
    assert expert.residual_scale == 0.0                          # the env's support carries the pelvis, not the driver
    calls = []
    policy = lambda o: (calls.append(1), np.full(18, 0.3))[1]    # noqa: E731
    d = collect(env, expert, 30, policy=policy, beta=0.0, seed=1)
    assert d["obs"].shape == (30, 37) and d["act"].shape == (30, 18)
    assert len(calls) == 30                                      # beta 0: the clone acts, the expert only labels
    assert not np.allclose(d["act"], 0.3) and (d["act"] >= 0).all() and (d["act"] <= 1).all()
    # label of a state = what the expert outputs in that state (reset to the same start)
    env.reset(seed=1)
    fresh = make_expert(env)
    np.testing.assert_allclose(fresh.act(env.sim.model, env.sim.data, env.t), d["act"][0], atol=1e-6)


def test_fit_actor_reduces_error_and_sets_log_std():
    from training.bc import actor_policy, fit_actor
    from training.train import build_sac

    cfg = load_config(ROOT / "training/configs/stage1_fast.yaml")
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, net_arch=(32, 32), buffer_size=1000))
    model = build_sac(cfg, Stage1Env(cfg.env))
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(512, 37)).astype(np.float32)
    act = (1.0 / (1.0 + np.exp(-obs[:, :18]))).astype(np.float32)        # a smooth target in (0, 1)
    actor = model.policy.actor
    pol = actor_policy(actor)
    before = np.mean([(pol(o) - a) ** 2 for o, a in zip(obs[:64], act[:64])])
    mse = fit_actor(actor, obs, act, epochs=60, batch_size=128, lr=3e-3, log_std=-1.6)
    after = np.mean([(pol(o) - a) ** 2 for o, a in zip(obs[:64], act[:64])])
    assert after < 0.25 * before and mse < 0.05
    with torch.no_grad():
        _m, lstd, _ = actor.get_action_dist_params(torch.as_tensor(obs[:64]))
    assert abs(float(lstd.mean()) + 1.6) < 0.3


def test_freeze_actor_keeps_actor_fixed_then_releases(tmp_path):
    from training.bc import FreezeActor
    from training.train import build_sac

    cfg = load_config(ROOT / "training/configs/stage1_fast.yaml")
    sac = dataclasses.replace(cfg.sac, net_arch=(16, 16), buffer_size=1000, learning_starts=20, train_freq=8,
                              gradient_steps=4, batch_size=16)
    cfg = dataclasses.replace(cfg, sac=sac, run_dir=str(tmp_path))
    model = build_sac(cfg, Stage1Env(cfg.env))
    w0 = [p.detach().clone() for p in model.actor.parameters()]
    q0 = [p.detach().clone() for p in model.critic.parameters()]
    model.learn(60, callback=FreezeActor(100))
    assert all(torch.equal(a, b) for a, b in zip(w0, model.actor.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(q0, model.critic.parameters()))   # critic trained
    model.learn(80, callback=FreezeActor(100), reset_num_timesteps=False)
    assert not all(torch.equal(a, b) for a, b in zip(w0, model.actor.parameters()))


def test_onnx_driver_runs_in_the_physics_plant(tmp_path):
    """Driver (a) with an (untrained) human artifact inside MujocoPlant: starts on the reference state,
    reads the plant's Hunt-Crossley GRFs, outputs 18 excitations in 0..1."""
    from hil_sim.drivers import OnnxPolicyDriver
    from hil_sim.model import ModelVariant, build_model
    from hil_sim.physics_plant import MujocoPlant
    from hil_sim.reference import ReferenceGait
    from policy_export.example import generate_example_artifact

    art = tmp_path / "h.onnx"
    generate_example_artifact(art, stage="human", seed=0)
    variant = ModelVariant(weakness={}, orthosis=False)
    ref = ReferenceGait()
    drv = OnnxPolicyDriver(str(art), reference=ref, model=build_model(variant))
    plant = MujocoPlant(variant, driver=drv)
    drv.attach(plant)
    plant.reset()
    q0, _qd0, _ = drv.target(0.0)
    np.testing.assert_allclose(plant.data.qpos[drv.coords.qadr], q0, atol=1e-9)
    plant.step(8)
    obs = drv.observe(plant.model, plant.data, plant.time)
    g = plant.grf()
    assert obs[33] == pytest.approx(g[0, 1] / plant.body_weight, rel=1e-5)
    a = plant.data.ctrl[:18]
    assert (a >= 0).all() and (a <= 1).all() and np.isfinite(plant.data.qpos).all()
    assert 0.0 <= plant.truth().gait_phase < 1.0


SHIPPED = ROOT / "hil_sim/policies/pi_human.onnx"
REPORT = ROOT / "training/reports/stage1/report.json"


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped pi_human yet")
def test_shipped_pi_human_artifact_and_report():
    from hil_sim.drivers import PI_HUMAN_ONNX, OnnxPolicyDriver
    from policy_export.cli import main as export_main

    assert PI_HUMAN_ONNX == SHIPPED
    assert export_main(["verify", str(SHIPPED), "--stage", "human", "--control-period", "0.005"]) == 0
    rep = json.loads(REPORT.read_text())
    for k in ("seconds_walked", "joint_rmse_deg", "grf_vertical_corr", "residual_support", "hil_plant_check"):
        assert k in rep
    assert rep["residual_support"] == 0.0
    train = json.loads((REPORT.parent / "training.json").read_text())
    assert train["shipped"] == "hil_sim/policies/pi_human.onnx" and "sac_steps" in train
    assert (REPORT.parent / "stage1_gait.png").stat().st_size > 10_000
    # driver (a) with the default artifact in the env of the config the report was made with, no support,
    # from the phase-0 reference state (the eval's start): it walks as long as the report says (1 s here)
    from training.envs import make_env

    cfg = load_config(ROOT / train["eval_config"])
    env = make_env("stage1", dataclasses.replace(cfg.env, random_init_phase=False, residual_scale=0.0))
    assert env.model_description == rep["model"]
    env.reset(seed=0)
    drv = OnnxPolicyDriver(observe=env.observer)          # default path = the shipped artifact; plant GRFs
    walked = 0
    for _ in range(200):
        _o, _r, term, _t, _ = env.step(drv.act(env.sim.model, env.sim.data, env.t))
        if term:
            break
        walked += 1
    assert walked == min(200, round(rep["seconds_walked"] / 0.005))


@pytest.fixture(scope="module")
def plant_env():
    from training.envs import make_env

    return make_env("stage1", EnvConfig(soleus_weakness_pct=0.0, random_init_phase=True, residual_scale=0.0,
                                        physics="hil"))


def test_hil_physics_stage1_env_layout_reset_reward_and_fall(plant_env):
    from hil_sim.physics_plant import MujocoPlant
    from policy_export.contract import HUMAN_OBSERVATION_NAMES
    from training.rewards import human_reward

    env = plant_env
    assert isinstance(env.plant, MujocoPlant) and env.plant.model.opt.timestep == pytest.approx(0.0025)
    assert env.observation_space.shape == (37,) and env.action_space.shape == (18,)
    assert len(HUMAN_OBSERVATION_NAMES) == 37
    obs, info = env.reset(seed=3)
    t0 = env.t
    assert 0.0 <= info["phase"] < 1.0 and t0 > 0.0                  # reference state initialisation
    q_ref, qd_ref = env.reference_state(t0)
    np.testing.assert_allclose(env.q(), q_ref, atol=1e-9)
    np.testing.assert_allclose(obs[:18], env.ref.excitations(t0), atol=1e-6)       # activations
    np.testing.assert_allclose(obs[18:25], q_ref[env._ang], atol=1e-6)              # angles
    np.testing.assert_allclose(obs[25:32], qd_ref[env._ang], atol=1e-5)             # velocities
    a = env.ref.excitations(t0)
    obs, r, term, trunc, _ = env.step(a)
    assert env.t == pytest.approx(t0 + 0.005) and env.plant._steps == 2              # 2 physics steps of 2.5 ms
    g = env.plant.grf()
    assert obs[33] == pytest.approx(g[0, 1] / env.body_weight_n, rel=1e-5)
    q_ref, qd_ref = env.reference_state(env.t)
    expect, _ = human_reward(q_ref[env._ang], env.q()[env._ang], qd_ref[env._ang], env.qd()[env._ang],
                             qd_ref[env._tx], env.qd()[env._tx], env.ref.excitations(env.t),
                             env.data.act[env.muscle_ids])
    assert r == pytest.approx(expect) and 0.0 < r <= 1.0 and not term
    env.reset(seed=0)
    for _ in range(400):                                        # muscles off, no support: the body collapses
        _o, r, term, _tr, _ = env.step(np.zeros(18))
        if term:
            break
    assert term and r == 0.0 and env.steps < 400


def test_hil_physics_env_support_carries_the_pelvis(plant_env):
    env = plant_env
    env.residual_scale = 1.0
    env.reset(seed=0)
    for _ in range(200):
        _o, _r, term, _tr, _ = env.step(np.zeros(18))
        assert not term
    env.residual_scale = 0.0


def test_config_rejects_unknown_physics(tmp_path):
    from training.config import ConfigError

    p = tmp_path / "c.yaml"
    p.write_text("stage: stage1\nenv: {physics: opensim}\n")
    with pytest.raises(ConfigError, match="physics"):
        load_config(p)
    p.write_text("stage: stage1\nenv: {physics: hil}\n")
    assert load_config(p).env.physics == "hil"


def test_stage1_fast_path_resume_reuses_the_cached_bc(tmp_path):
    """Fast path round trip: BC + DAgger (cached in the run dir), SAC, checkpoint, resume, cache reuse."""
    import yaml
    from stable_baselines3 import SAC

    from training.train import latest_checkpoint, train

    base = yaml.safe_load(open(ROOT / "training/configs/stage1_fast.yaml"))
    base.update({"total_steps": 256, "checkpoint_every": 64, "run_dir": str(tmp_path / "run"),
                 "anneal_residual_steps": 128})
    base["sac"].update({"learning_starts": 32, "buffer_size": 2000, "batch_size": 32, "net_arch": [32, 32],
                        "train_freq": 16, "gradient_steps": 2})
    base["bc"].update({"steps": 60, "epochs": 2, "dagger_rounds": 1, "dagger_steps": 20, "freeze_actor_steps": 64})
    p = tmp_path / "s1.yaml"
    p.write_text(yaml.safe_dump(base))
    cfg = load_config(p)
    first = train(cfg, p, total_steps=128)
    info = json.loads((tmp_path / "run" / "bc.json").read_text())
    assert info["bc_pairs"] == 80 and len(info["rounds"]) == 2 and "cached" not in info
    assert len(list((tmp_path / "run").glob("bc_actor_*.pt"))) == 1
    m1 = SAC.load(first, device="cpu")
    assert latest_checkpoint(cfg.run_dir)[1] >= 128
    final = train(cfg, p)                                       # resumes from the checkpoint, no new BC
    m2 = SAC.load(final, device="cpu")
    assert m2.num_timesteps >= 256 > m1.num_timesteps
    # a fresh run dir with the same settings reuses the cached clone (identical actor weights)
    from training.bc import behaviour_clone
    from training.train import build_sac

    model = build_sac(cfg, Stage1Env(cfg.env))
    again = behaviour_clone(model, cfg, Stage1Env(cfg.env))
    assert again["cached"] is True
    import torch as _t

    cached = _t.load(next((tmp_path / "run").glob("bc_actor_*.pt")), weights_only=True)
    for k, v in model.policy.actor.state_dict().items():
        assert _t.equal(v, cached[k])


def test_support_is_annealed_to_zero_during_sac(tmp_path):
    from stable_baselines3.common.monitor import Monitor

    from training.train import CheckpointAndProgress, build_sac

    cfg = load_config(ROOT / "training/configs/stage1_fast.yaml")
    sac = dataclasses.replace(cfg.sac, net_arch=(16, 16), buffer_size=500, learning_starts=10, train_freq=8,
                              gradient_steps=1, batch_size=8)
    cfg = dataclasses.replace(cfg, sac=sac, run_dir=str(tmp_path))
    env = Monitor(Stage1Env(cfg.env))
    model = build_sac(cfg, env)
    assert env.unwrapped.residual_scale == 1.0
    cb = CheckpointAndProgress(tmp_path, every=10_000, total=80, anneal_steps=40, start_scale=1.0)
    model.learn(20, callback=cb)
    assert 20 <= model.num_timesteps < 40
    assert env.unwrapped.residual_scale == pytest.approx(1.0 - model.num_timesteps / 40)
    model.learn(40, callback=cb, reset_num_timesteps=False)
    assert env.unwrapped.residual_scale == 0.0


def test_float64_human_export_passes_strict_parity_where_float32_cannot(tmp_path):
    """`afo-export --precision float64` (human stage): the graph computes in double between float32 I/O, so
    ORT, onnx.reference and the double torch actor agree to 1e-7 also far outside the training range, a
    limit the float32 graph of the same (large-weight) actor misses; `afo-export verify` passes unchanged.
    Orthosis policies cannot be exported in float64 (the device runs them; they stay float32)."""
    import onnx

    from policy_export.example import make_untrained_sac
    from policy_export.export import ExportError, export_sac
    from policy_export.verify import verify_artifact

    model = make_untrained_sac("human", seed=2, net_arch=(64, 64))
    with torch.no_grad():
        for p in model.policy.actor.parameters():
            p.mul_(4.0)                       # large weights: float32 sums of big pre-activations round apart
    ckpt = tmp_path / "h.zip"
    model.save(ckpt)
    with pytest.raises(ExportError, match="parity check failed"):
        export_sac(ckpt, tmp_path / "h32.onnx", stage="human", tol=1e-7)
    rep = export_sac(ckpt, tmp_path / "h64.onnx", stage="human", precision="float64", tol=1e-7)
    assert rep.parity.passed and rep.parity.max_abs_err <= 1e-7 and rep.parity.max_abs_err_reference <= 1e-7
    m = onnx.load(str(tmp_path / "h64.onnx"))
    assert m.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert m.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert {i.data_type for i in m.graph.initializer} == {onnx.TensorProto.DOUBLE}
    extra = rep.contract["extra"]
    assert extra["precision"] == "float64" and extra["float32_torch_max_abs_err"] > 0.0
    assert verify_artifact(tmp_path / "h64.onnx")["reference_vs_ort_max_abs_err"] <= 1e-7
    o = np.random.default_rng(0).uniform(-30, 30, (20, 37)).astype(np.float32)
    from device.policy import PolicyRunner

    r = PolicyRunner.load(tmp_path / "h64.onnx")
    np.testing.assert_allclose(np.stack([r.run(x) for x in o]), model.predict(o, deterministic=True)[0], atol=1e-3)
    with pytest.raises(ExportError, match="human stage only"):
        export_sac(ckpt, tmp_path / "o.onnx", stage="orthosis", precision="float64")


def test_gait_cycle_errors_separate_shape_from_cadence(env):
    """A walker that moves exactly like the reference but with a 0.9 s cycle (reference 1.23 s): by its own
    heel strikes its joint RMSE is ~0 and its GRF correlates ~1; against the clock it does not."""
    from training.evaluate import gait_cycle_errors

    period, dt, cyc = env.ref.period, 0.005, 0.9
    t = np.arange(int(4.3 / dt)) * dt
    ph = ((t + 0.3) % cyc) / cyc                               # starts 1/3 into a cycle
    q = np.array([env.reference_state(p * period)[0][env._ang] for p in ph])
    grf = np.array([env.ref.at_phase(p).grf_r[1] for p in ph]) / env.ref.body_weight_n
    out = gait_cycle_errors(env, q, grf, dt)
    assert out["cycles"] == out["right_heel_strikes"] - 1 >= 3
    assert out["cycle_s_mean"] == pytest.approx(cyc, abs=2 * dt)
    assert out["joint_rmse_deg"] < 1.5 and out["grf_vertical_corr"] > 0.99
    clock = np.array([env.reference_state(x)[0][env._ang] for x in t])
    assert np.degrees(np.sqrt(np.mean((q - clock) ** 2))) > 10.0
    assert gait_cycle_errors(env, q[:50], grf[:50], dt)["joint_rmse_deg"] is None   # < 2 heel strikes


def test_bc_clone_false_leaves_the_actor_alone(tmp_path):
    """bc.clone: false (SAC fine-tuning of an init_from actor): no cloning, the actor's weights unchanged,
    freeze_actor_steps reported; the fine-tuning config loads with it."""
    from training.bc import behaviour_clone
    from training.train import build_sac

    cfg = load_config(ROOT / "training/configs/stage1_sac_ft.yaml")
    assert cfg.bc == {"clone": False, "freeze_actor_steps": 7500} and cfg.init_from
    small = dataclasses.replace(cfg, run_dir=str(tmp_path), sac=dataclasses.replace(cfg.sac, net_arch=(8,),
                                buffer_size=100), env=dataclasses.replace(cfg.env, physics="standin"))
    env = Stage1Env(small.env)
    model = build_sac(small, env)
    before = {k: v.clone() for k, v in model.policy.actor.state_dict().items()}
    info = behaviour_clone(model, small, env)
    assert info["cloned"] is False and info["freeze_actor_steps"] == 7500
    after = model.policy.actor.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert not list(tmp_path.glob("bc_actor_*.pt"))
