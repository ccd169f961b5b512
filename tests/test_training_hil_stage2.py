"""Stage 2 on the HIL plant (training.envs_hil_stage2): layout, reward, delays, pHRI, selection, eval."""

import dataclasses

import numpy as np
import pytest

from policy_export.contract import ORTHOSIS_OBSERVATION_NAMES
from training.config import EnvConfig, load_config
from training.rewards import OrthosisRewardWeights, orthosis_reward

CONFIG = "training/configs/stage2_hil.yaml"


@pytest.fixture(scope="module")
def env():
    from training.envs import make_env

    cfg = load_config(CONFIG).env
    return make_env("stage2", dataclasses.replace(cfg, soleus_weakness_pct=87.5, max_episode_s=0.5))


def test_config_selects_the_hil_env_with_table_ii(env):
    from hil_sim.hybrid_driver import AnkleMuscleDriver
    from training.envs_hil_stage2 import HilStage2Env

    cfg = load_config(CONFIG)
    assert cfg.stage == "stage2" and cfg.env.physics == "hil"
    s = cfg.sac
    assert (s.gamma, s.net_arch, s.tau, s.train_freq, s.gradient_steps, s.batch_size, s.buffer_size,
            s.learning_rate) == (0.99, (16, 16), 0.01, 32, 32, 256, 50_000, 7.3e-4)
    assert isinstance(env, HilStage2Env) and isinstance(env.human, AnkleMuscleDriver)
    assert env.plant.variant.weakness == {"soleus_r": 87.5}
    assert env.plant.actuator.params.delay_s == pytest.approx(cfg.env.actuator_delay_s)
    assert env.observation_space.shape == (len(ORTHOSIS_OBSERVATION_NAMES),) == (8,)
    assert env.action_space.shape == (1,) and env.action_space.low[0] == 0 and env.action_space.high[0] == 1


def test_observation_layout_and_reward_eq7(env):
    obs, info = env.reset(seed=3)
    assert info["driver"] == "AnkleMuscleDriver"
    for _ in range(20):
        obs, r, term, trunc, info = env.step(np.array([0.3]))
    p = env.plant
    d = p.data
    g = p.grf()
    bw = p.body_weight
    expected = [d.qpos[p._ankle_q], d.qvel[p._ankle_v], d.qpos[p._orth_q], d.qvel[p._orth_v],
                g[0, 1] / bw, g[0, 0] / bw, g[1, 1] / bw, g[1, 0] / bw]
    assert np.allclose(obs, expected, atol=1e-6)            # obs_delay 0: the current state, contract order
    q_ref, qd_ref, _ = env.human.ankle_reference(env.t)
    eq7, _ = orthosis_reward(q_ref, d.qpos[p._ankle_q], qd_ref, d.qvel[p._ankle_v], np.full(10, 0.3),
                             OrthosisRewardWeights())
    assert info["reward_eq7"] == pytest.approx(eq7)
    assert r == pytest.approx(eq7 + env.cfg.reward_offset)
    assert len(info["phri_bw"]) == 2 and all(np.isfinite(info["phri_bw"]))


def test_actuator_delay_and_action_reaches_the_plant(env):
    """With the 80 ms pure delay, a step command shows no cable force before 80 ms and some after."""
    env.reset(seed=0)
    forces = []
    for _ in range(40):                                      # 0.2 s
        env.step(np.array([1.0]))
        forces.append(env.plant.truth().cable_force)
    forces = np.array(forces)
    k = int(round(env.cfg.actuator_delay_s / env.cfg.control_dt))
    assert np.all(forces[: k - 1] < 1.0)
    assert forces[-1] > 50.0


def test_observation_delay():
    from training.envs_hil_stage2 import HilStage2Env

    cfg = dataclasses.replace(load_config(CONFIG).env, obs_delay_s=0.01, max_episode_s=0.5)
    e = HilStage2Env(cfg)
    e.reset(seed=0)
    seen = []
    truths = []
    for _ in range(6):
        o, *_ = e.step(np.array([0.0]))
        seen.append(o)
        truths.append(e.true_observation())
    assert np.allclose(seen[4], truths[2], atol=1e-6)        # 2 control periods late


def test_eval_stage2_hil_writes_report(tmp_path):
    import json

    from training.cli import main

    policy = tmp_path / "p.onnx"
    _zero_policy(policy)
    rc = main(["eval", "stage2", str(policy), "--severity", "87.5", "--out", str(tmp_path / "ev"),
               "--duration", "0.8", "--config", CONFIG])
    assert rc == 0
    rep = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert {"ankle_rmse_deg", "ankle_rmse_unassisted_deg", "seconds_walked", "peak_phri_bw"} <= set(rep)
    assert "MujocoPlant" in rep["model"] and rep["human_driver"] == "AnkleMuscleDriver"
    assert rep["seconds_walked"] > 0.7
    assert rep["ankle_rmse_deg"] == pytest.approx(rep["ankle_rmse_unassisted_deg"], rel=1e-6)   # zero action
    g = rep["peak_grf_bw"]                                       # after the 0.5 s landing transient
    assert set(g) == {"right", "left"} and g == rep["peak_grf_unassisted_bw"]
    assert 0.0 < max(g.values()) < 10.0


def _zero_policy(path):
    """A tiny ONNX orthosis policy that always outputs 0 (8 -> 1)."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 8])
    y = helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])
    w = helper.make_tensor("w", TensorProto.FLOAT, [8, 1], [0.0] * 8)
    node = helper.make_node("MatMul", ["obs", "w"], ["action"])
    g = helper.make_graph([node], "zero", [x], [y], [w])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(path))


def test_env_config_default_is_still_the_standin():
    assert EnvConfig().physics == "standin"


def test_sac_smoke_run_on_the_hil_env(tmp_path):
    """A few hundred SAC steps with the HIL config: checkpoint written, resume adds steps."""
    from training.train import latest_checkpoint, train

    cfg = load_config(CONFIG)
    cfg = dataclasses.replace(cfg, total_steps=200, checkpoint_every=100, run_dir=str(tmp_path / "run"),
                              sac=dataclasses.replace(cfg.sac, learning_starts=64, batch_size=32),
                              env=dataclasses.replace(cfg.env, max_episode_s=0.3))
    final = train(cfg, CONFIG)
    first = latest_checkpoint(cfg.run_dir)[1]
    assert final.is_file() and 200 <= first < 200 + 32          # SB3 rounds up to whole train_freq rollouts
    train(cfg, CONFIG, total_steps=300)
    assert 300 <= latest_checkpoint(cfg.run_dir)[1] < 300 + 32


def test_privileged_critic_observation_layout():
    """env.privileged_critic: the 8 device observations first (unchanged), then the actuator's delay line
    (one command per control period, oldest first), excitation, activation, phase sin/cos, reference."""
    from training.envs_hil_stage2 import HilStage2Env

    base = dataclasses.replace(load_config(CONFIG).env, max_episode_s=0.5, random_init_phase=False)
    plain, priv = HilStage2Env(base), HilStage2Env(dataclasses.replace(base, privileged_critic=True))
    k = int(round(base.actuator_delay_s / base.control_dt))
    assert priv.observation_space.shape == (8 + k + 6,) and priv.n_device_obs == 8
    o_plain, _ = plain.reset(seed=0)
    o_priv, _ = priv.reset(seed=0)
    assert np.array_equal(o_priv[:8], o_plain) and np.all(o_priv[8:8 + k] == 0)
    cmds = np.linspace(0.05, 0.95, 25)
    for u in cmds:
        o_plain, *_ = plain.step(np.array([u]))
        o_priv, *_ = priv.step(np.array([u]))
    assert np.allclose(o_priv[:8], o_plain, atol=1e-6)
    assert np.allclose(o_priv[8:8 + k], cmds[-k:], atol=1e-6)          # the last k commands, oldest first
    act = priv.plant.actuator
    assert o_priv[8 + k] == pytest.approx(act.excitation, abs=1e-6) and o_priv[9 + k] == pytest.approx(act.activation, abs=1e-6)
    ph = 2 * np.pi * priv.ref.phase(priv.t)
    assert o_priv[10 + k] == pytest.approx(np.sin(ph), abs=1e-5) and o_priv[11 + k] == pytest.approx(np.cos(ph), abs=1e-5)
    q_ref, qd_ref, _ = priv.human.ankle_reference(priv.t)
    assert o_priv[12 + k] == pytest.approx(q_ref, abs=1e-6) and o_priv[13 + k] == pytest.approx(0.1 * qd_ref, abs=1e-6)
