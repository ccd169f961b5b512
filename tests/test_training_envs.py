"""Stage 1 / Stage 2 environments: layouts, termination, delays, and the training/eval round trips."""

import json

import numpy as np
import pytest
import yaml

from policy_export.contract import HUMAN_OBSERVATION_NAMES, ORTHOSIS_OBSERVATION_NAMES
from training.config import ConfigError, EnvConfig, load_config
from training.envs import Stage1Env, Stage2Env


def test_stage1_observation_layout_matches_the_contract():
    env = Stage1Env(EnvConfig(soleus_weakness_pct=0.0, random_init_phase=False))
    obs, _ = env.reset(seed=1)
    assert env.observation_space.shape == (37,) and env.action_space.shape == (18,)
    assert len(HUMAN_OBSERVATION_NAMES) == 37
    obs, r, term, trunc, info = env.step(np.full(18, 0.1))
    s = env.sim
    names = list(HUMAN_OBSERVATION_NAMES)
    assert np.allclose(obs[:18], s.data.act[s.muscle_ids], atol=1e-6)
    q = s.q()
    assert obs[names.index("knee_angle_r")] == pytest.approx(q[env._ang][2], abs=1e-6)
    assert obs[names.index("pelvis_velocity_x")] == pytest.approx(s.pelvis_velocity(), abs=1e-5)
    gr, _gl = s.grf()
    assert obs[names.index("grf_r_vertical")] == pytest.approx(gr[1] / s.body_weight_n, abs=1e-5)
    assert 0.0 < r <= 1.0 and not term and set(info["terms"]) == {"pos", "vel", "pelvis_vel", "activation"}


def test_stage2_layout_action_and_healthy_driver():
    env = Stage2Env(EnvConfig(random_init_phase=False))
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == (8,) and env.action_space.shape == (1,)
    assert env.action_space.low[0] == 0.0 and env.action_space.high[0] == 1.0
    assert len(ORTHOSIS_OBSERVATION_NAMES) == 8 and info["driver"] == "TrackingDriver"
    assert obs[0] == pytest.approx(env.sim.q()[env._ankle], abs=1e-6)
    # the plant is weakened, the driver's muscle model is healthy
    i = env.sim.model.actuator("soleus_r").id
    assert env.sim.model.actuator_gainprm[i, 2] == pytest.approx(0.125 * env.sim.healthy_gain[i])
    k = list(env.driver.muscle_ids).index(i)
    assert env.driver._prm[k, 2] == pytest.approx(env.sim.healthy_gain[i])
    obs, r, term, trunc, info = env.step([0.5])
    assert info["reward_eq7"] <= 1.0 - 10.0 + 1e-9 and info["terms"]["smooth"] >= 1.0
    assert r == pytest.approx(info["reward_eq7"] + 10.0)        # documented offset (= -w_sd)


def test_termination_on_fall_with_penalty():
    env = Stage2Env(EnvConfig(random_init_phase=False, fall_height_m=5.0, fall_penalty=-50.0))  # always 'fallen'
    env.reset(seed=0)
    _obs, r, term, _trunc, info = env.step([0.0])
    assert term and r == pytest.approx(info["reward_eq7"] + 10.0 - 50.0)
    e1 = Stage1Env(EnvConfig(soleus_weakness_pct=0.0, fall_height_m=5.0))
    e1.reset(seed=0)
    _obs, r1, term1, _t, _ = e1.step(np.zeros(18))
    assert term1 and r1 == 0.0


def test_truncation_after_max_episode():
    env = Stage2Env(EnvConfig(random_init_phase=False, max_episode_s=0.02))
    env.reset(seed=0)
    flags = [env.step([0.0])[3] for _ in range(4)]
    assert flags == [False, False, False, True]


def test_observation_delay_returns_older_samples():
    env = Stage2Env(EnvConfig(random_init_phase=False, obs_delay_s=0.01))    # 2 control periods
    env.reset(seed=0)
    truths = []
    for _ in range(5):
        obs, *_ = env.step([0.0])
        truths.append(env.true_observation())
        if len(truths) >= 3:
            assert np.allclose(obs, truths[-3], atol=1e-6)


def test_actuator_delay_and_lag():
    env = Stage2Env(EnvConfig(random_init_phase=False, actuator_delay_s=0.02))
    env.reset(seed=0)
    torques = [env.step([1.0])[4]["assist_torque"] for _ in range(8)]
    assert all(t == 0.0 for t in torques[:3])                 # 20 ms pure delay
    assert torques[-1] < -1.0                                 # then plantarflexion torque builds up


def test_config_validation_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("stage: stage2\nsac: {gama: 0.9}\n")
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(p)
    p.write_text("stage: stage2\nenv: {control_dt: 0.005, physics_dt: 0.003}\n")
    with pytest.raises(ConfigError, match="multiple"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    for name in ("stage1", "stage1_fast", "stage2"):
        cfg = load_config(f"training/configs/{name}.yaml")
        assert cfg.sac.learning_rate == pytest.approx(7.3e-4)
    s1, s2 = load_config("training/configs/stage1.yaml").sac, load_config("training/configs/stage2.yaml").sac
    assert (s1.gamma, s1.net_arch, s1.tau, s1.train_freq, s1.gradient_steps, s1.batch_size, s1.buffer_size) == \
        (0.98, (400, 300), 0.02, 64, 64, 256, 300000)
    assert (s2.gamma, s2.net_arch, s2.tau, s2.train_freq, s2.gradient_steps, s2.batch_size, s2.buffer_size) == \
        (0.99, (16, 16), 0.01, 32, 32, 256, 50000)


def _tiny_config(tmp_path, stage, **extra):
    base = yaml.safe_load(open(f"training/configs/{stage if stage == 'stage2' else 'stage1_fast'}.yaml"))
    base.update({"total_steps": 300, "checkpoint_every": 100, "run_dir": str(tmp_path / "run")})
    base["sac"].update({"learning_starts": 50, "buffer_size": 2000, "batch_size": 32})
    if stage == "stage1":
        base["sac"].update({"net_arch": [32, 32], "train_freq": 16, "gradient_steps": 4})
        base["bc"] = {"steps": 100, "epochs": 2, "batch_size": 50}
        base["anneal_residual_steps"] = 200
    base.update(extra)
    p = tmp_path / f"{stage}.yaml"
    p.write_text(yaml.safe_dump(base))
    return p


def test_stage2_checkpoint_resume_round_trip_and_eval(tmp_path):
    from stable_baselines3 import SAC

    from training.cli import main
    from training.train import latest_checkpoint, train

    p = _tiny_config(tmp_path, "stage2")
    cfg = load_config(p)
    first = train(cfg, p, total_steps=200)
    assert latest_checkpoint(cfg.run_dir)[1] >= 200
    buf = list((tmp_path / "run" / "checkpoints").glob("replay_buffer_*.pkl"))
    assert len(buf) == 1
    before = SAC.load(first, device="cpu")
    final = train(cfg, p)                                     # resumes, reaches 300
    after = SAC.load(final, device="cpu")
    assert after.num_timesteps >= 300 and after.num_timesteps > before.num_timesteps
    assert any((tmp_path / "run" / "tb").rglob("events.out.tfevents*"))
    out = tmp_path / "eval"
    assert main(["eval", "stage2", str(final), "--severity", "87.5", "--out", str(out), "--duration", "0.3"]) == 0
    rep = json.loads((out / "report.json").read_text())
    for k in ("ankle_rmse_deg", "ankle_rmse_unassisted_deg", "seconds_walked", "peak_phri_bw", "masking_relevance"):
        assert k in rep
    assert set(rep["masking_relevance"]) == set(ORTHOSIS_OBSERVATION_NAMES)
    assert (out / "stage2_gait.png").stat().st_size > 1000
    assert len(rep["gait_cycle"]["assist_torque_nm"]) == 50
    fig = tmp_path / "sev.png"
    assert main(["figure", str(out / "report.json"), "--out", str(fig)]) == 0 and fig.stat().st_size > 1000


def test_stage1_fast_path_smoke_and_eval(tmp_path):
    from training.cli import main

    p = _tiny_config(tmp_path, "stage1")
    assert main(["stage1", "--config", str(p), "--steps", "150"]) == 0
    bc = json.loads((tmp_path / "run" / "bc.json").read_text())
    assert bc["bc_pairs"] == 100 and np.isfinite(bc["bc_final_mse"])
    ckpt = sorted((tmp_path / "run" / "checkpoints").glob("sac_*_steps.zip"))[-1]
    out = tmp_path / "eval1"
    assert main(["eval", "stage1", str(ckpt), "--out", str(out), "--duration", "0.2"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert {"seconds_walked", "joint_rmse_deg", "grf_vertical_corr"} <= set(rep)


def test_cli_reports_bad_config_clearly(tmp_path, capsys):
    from training.cli import main

    assert main(["stage2", "--config", str(tmp_path / "none.yaml")]) == 1
    assert "not found" in capsys.readouterr().err
    assert main(["stage1", "--config", "training/configs/stage2.yaml"]) == 1
    assert "use afo-train stage2" in capsys.readouterr().err


def test_reset_clears_forces_left_by_the_previous_episode():
    env = Stage2Env(EnvConfig(random_init_phase=False))
    env.reset(seed=0)
    for _ in range(20):
        env.step([0.2])
    assert np.any(env.sim.data.qfrc_applied != 0.0)          # the driver's pelvis residual is applied
    env.reset(seed=0)
    assert np.all(env.sim.data.qfrc_applied == 0.0) and env.sim.assist_torque() == 0.0
    first = [env.step([0.0])[0] for _ in range(5)]
    env.reset(seed=0)
    again = [env.step([0.0])[0] for _ in range(5)]
    assert np.allclose(first, again)                         # episodes are reproducible after a reset


def test_stage2_driver_is_blind_to_the_orthosis_torque():
    """The fixed human driver must not see (and cancel) the assist: same state -> same excitations."""
    env = Stage2Env(EnvConfig(random_init_phase=False))
    env.reset(seed=0)
    for _ in range(20):
        env.step([0.0])
    d, drv, oid = env.sim.data, env.driver, env.sim.orthosis_id
    pulling = d.ctrl[oid] = 1.0                                 # the cable pulls with full force now
    snap = (d.qfrc_applied.copy(), drv._last_a.copy(), drv._residual_applied.copy(), drv.last_residual.copy())

    def restore():
        d.qfrc_applied[:] = snap[0]
        drv._last_a[:], drv._residual_applied[:], drv.last_residual[:] = snap[1], snap[2], snap[3]

    blind = env._human_act()
    assert d.ctrl[oid] == pulling                               # restored after the driver call
    restore()
    d.ctrl[oid] = 0.0
    unloaded = drv.act(env.sim.model, d, env.t)
    restore()
    d.ctrl[oid] = pulling
    seeing = drv.act(env.sim.model, d, env.t)                  # what the old env did
    restore()
    assert np.allclose(blind, unloaded, atol=1e-9)
    assert seeing[8] > blind[8] + 0.2                           # a seeing driver fights with tib_ant_r


def test_stage2_constant_assist_reduces_the_weakened_ankle_error():
    """Pipeline sanity: plantarflexion assist must pull the collapsed (dorsiflexed) ankle back."""
    def mean_error(u):
        env = Stage2Env(EnvConfig(random_init_phase=False, soleus_weakness_pct=87.5))
        env.reset(seed=0)
        err = []
        for _ in range(200):                                   # 1 s
            env.step([u])
            q_ref, _ = env.reference_state(env.t)
            err.append(env.sim.q()[env._ankle] - q_ref[env._ankle])
        return float(np.mean(err))
    none, assisted = mean_error(0.0), mean_error(1.0)
    assert none > np.deg2rad(10.0)                              # the weakened ankle collapses
    assert assisted < 0.5 * none


def test_pelvis_can_walk_past_the_mjcf_5_m_limit():
    env = Stage2Env(EnvConfig(random_init_phase=False))
    j = env.sim.model.joint("pelvis_tx")
    assert not env.sim.model.jnt_limited[j.id]                  # the MJCF's +-5 m range would stop the walk
    q, qd = env.reference_state(8.0)
    assert q[1] > 5.0                                           # pelvis_tx of the reference after 8 s


def test_stage2_episodes_do_not_depend_on_the_previous_one():
    """Evaluation runs an assisted rollout, then the unassisted one in the same env: it must not matter."""
    fresh = Stage2Env(EnvConfig(random_init_phase=False))
    fresh.reset(seed=0)
    ref = [fresh.step([0.0])[0] for _ in range(150)]
    used = Stage2Env(EnvConfig(random_init_phase=False))
    used.reset(seed=0)
    for k in range(150):
        used.step([0.8 if k % 20 < 10 else 0.1])                # a different history first
    used.reset(seed=0)
    again = [used.step([0.0])[0] for _ in range(150)]
    assert np.array_equal(np.array(ref), np.array(again))


def test_stage2_init_from_warm_starts_a_new_run(tmp_path):
    import torch
    from stable_baselines3 import SAC

    from training.train import train

    p = _tiny_config(tmp_path, "stage2")
    src = train(load_config(p), p, total_steps=120)
    (tmp_path / "ft").mkdir()
    (tmp_path / "bad").mkdir()
    p2 = _tiny_config(tmp_path / "ft", "stage2", init_from=str(src))
    cfg2 = load_config(p2, {"soleus_weakness_pct": 75.0})
    assert cfg2.init_from == str(src)
    out = train(cfg2, p2, total_steps=10)                      # < learning_starts: no gradient step yet
    a, b = SAC.load(src, device="cpu"), SAC.load(out, device="cpu")
    assert b.num_timesteps < 50 < a.num_timesteps               # a new run (fresh counter), below learning_starts
    for (k, va), (_k, vb) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert torch.equal(va, vb), k
    bad = _tiny_config(tmp_path / "bad", "stage2", init_from=str(tmp_path / "none.zip"))
    with pytest.raises(FileNotFoundError, match="init_from"):
        train(load_config(bad), bad, total_steps=10)
