"""training.stage2_hil_init (warm start of the HIL Stage 2 SAC) and the shipped HIL orthosis policies."""

import json

import numpy as np
import pytest

from training.config import load_config
from training.stage2_hil_init import PlantarAssistRule, collect, warm_start

INIT = "training/configs/stage2_hil_init.yaml"
WARM = "training/configs/stage2_hil_warm.yaml"


def test_rule_pulls_only_when_dorsiflexed():
    r = PlantarAssistRule(k=3.0, kd=0.1, bias=-0.1)
    obs = np.zeros(8)
    assert r(obs)[0] == 0.0                                   # neutral ankle: bias keeps it off
    obs[0] = 0.2                                              # 0.2 rad dorsiflexed
    assert r(obs)[0] == pytest.approx(3.0 * 0.2 - 0.1)
    obs[0], obs[1] = 1.0, 0.0
    assert r(obs)[0] == 1.0                                   # clipped
    obs[0] = -0.3
    assert r(obs)[0] == 0.0


def test_warm_configs_are_table_ii_except_the_documented_changes():
    init, warm = load_config(INIT), load_config(WARM)
    for c in (init, warm):
        s = c.sac
        assert (s.gamma, s.net_arch, s.tau, s.train_freq, s.gradient_steps, s.batch_size, s.buffer_size) == \
            (0.99, (16, 16), 0.01, 32, 32, 256, 50_000)
        assert c.env == load_config("training/configs/stage2_hil.yaml").env      # same plant, driver, reward
        assert not s.ent_coef.startswith("auto")             # init_from needs the same (fixed) entropy weight
    assert init.sac.learning_rate == 7.3e-4 and warm.sac.learning_rate == 1e-4
    assert warm.init_from.endswith("stage2_hil_init_kin_w87.5.zip")       # the kinematic-path-point warm start


def test_warm_start_clones_the_rule_and_loads_as_init_from(tmp_path):
    """A tiny warm start: the cloned actor follows the rule, and the zip loads into the fine-tuning model
    (exact_match: same ent_coef kind, same nets) - what `afo-train stage2 --config stage2_hil_warm.yaml` does."""
    import dataclasses

    from training.envs_hil_stage2 import HilStage2Env
    from training.evaluate import load_policy
    from training.train import build_sac

    out = tmp_path / "init.zip"
    rep = warm_start(INIT, 87.5, out, steps=400, dagger_rounds=0, epochs=400, critic_steps=0)
    assert out.is_file() and rep["samples"] == 400 and rep["fit_mse"] < 0.05
    pol = load_policy(str(out))
    cfg = load_config(WARM)
    env = HilStage2Env(dataclasses.replace(cfg.env, max_episode_s=1.0, soleus_weakness_pct=87.5))
    obs, want = collect(env, PlantarAssistRule(), 200, seed=5)      # states the rule visits (unseen seed)
    got = np.array([float(np.ravel(pol(o))[0]) for o in obs])
    assert np.mean(np.abs(got - want[:, 0])) < 0.1          # untrained SB3 actor: ~0.4 (mean action 0.5)
    model = build_sac(dataclasses.replace(cfg, run_dir=str(tmp_path / "run")), env)
    model.set_parameters(str(out), exact_match=True, device="cpu")


@pytest.mark.slow
# afo-train eval, 22 Dec: 2.694 / 2.801 / 2.912 deg vs unassisted 5.417 / 5.877 / 6.309 deg (the 75 % policy is SAC
# from the 75 % warm start, stage2_hil_n16_w75.yaml, 2 500 steps; the previous 75 % artifact missed the half by
# 0.005 deg: 2.713 > 2.708).
@pytest.mark.parametrize("severity", [75.0, 87.5, 93.75])
def test_shipped_hil_policy_meets_the_issue_7_goal(tmp_path, severity):
    """afo-train eval on the shipped artifact: ankle RMSE <= 3 deg and <= half of unassisted, 10 s, no fall."""
    from training.cli import main

    out = tmp_path / "ev"
    rc = main(["eval", "stage2", f"device/policies/orthosis_hil_w{severity:g}.onnx", "--severity", str(severity),
               "--out", str(out), "--config", WARM])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["seconds_walked"] >= 10.0 and rep["seconds_walked_unassisted"] >= 10.0
    assert rep["ankle_rmse_deg"] <= 3.0
    assert rep["ankle_rmse_deg"] <= 0.5 * rep["ankle_rmse_unassisted_deg"]


def test_env_path_points_is_honoured_and_validated():
    from training.config import ConfigError
    from training.envs_hil_stage2 import HilStage2Env

    for path in (INIT, WARM, "training/configs/stage2_hil.yaml"):
        assert load_config(path).env.path_points == "kinematic"
    for mode in ("kinematic", "joints"):
        env = HilStage2Env(load_config(WARM, {"path_points": mode}).env)
        assert env.plant.path_points == mode
    with pytest.raises(ConfigError, match="env.path_points"):
        load_config(WARM, {"path_points": "slides"})


def test_warm_start_keeps_a_given_actor_and_finetune_anchors_to_it(tmp_path):
    """`warm_start(actor_from=...)` keeps an existing actor bit for bit (here the shipped 75 % ONNX) and only
    trains critics for it; `stage2_hil_finetune` trains from it with the actor regulariser, checkpoints,
    and resumes (anchored to the init_from actor again), and a bad config is refused clearly."""
    import dataclasses

    import torch
    import yaml
    from stable_baselines3 import SAC

    from training.evaluate import load_policy
    from training.stage2_hil_finetune import finetune

    onnx = "device/policies/orthosis_hil_w75.onnx"
    init = tmp_path / "init.zip"
    rep = warm_start("training/configs/stage2_hil_init_n16.yaml", 75.0, init, critic_steps=300, actor_from=onnx)
    assert rep["actor_from"] == onnx and rep["samples"] == 0 and rep["critic_warmup_steps"] == 300
    ref, got = load_policy(onnx), load_policy(str(init))
    obs = np.random.default_rng(0).normal(scale=0.3, size=(50, 8)).astype(np.float32)
    assert max(abs(float(ref(o)[0]) - float(got(o)[0])) for o in obs) < 1e-5

    cfg = yaml.safe_load(open("training/configs/stage2_hil_n16.yaml"))
    cfg.update(total_steps=640, checkpoint_every=320, init_from=str(init), run_dir=str(tmp_path / "run"))
    cfg["sac"]["learning_starts"] = 100
    cfg["env"]["max_episode_s"] = 1.0
    path = tmp_path / "ft.yaml"
    path.write_text(yaml.safe_dump(cfg))
    final = finetune(str(path), 75.0, 1000.0, steps=320)
    assert final.name == "sac_320_steps.zip"
    final = finetune(str(path), 75.0, 1000.0)                                 # resume to 640
    assert final.name == "sac_640_steps.zip"
    m = SAC.load(str(final), device="cpu")
    warm = SAC.load(str(init), device="cpu")
    with torch.no_grad():
        x = torch.as_tensor(obs)
        moved = float((m.policy.actor(x, deterministic=True) - warm.policy.actor(x, deterministic=True)).abs().max())
    assert 0 < moved < 0.2                     # it learned, and the strong anchor kept it near the warm start
    bad = dict(cfg, init_from=str(tmp_path / "missing.zip"))
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(FileNotFoundError, match="init_from"):
        finetune(str(path), 75.0, 1.0)
    path.write_text(yaml.safe_dump(dict(cfg, sac=dict(cfg["sac"], fast=False))))
    with pytest.raises(ValueError, match="sac.fast"):
        finetune(str(path), 75.0, 1.0)
    with pytest.raises(ValueError, match="actor layers"):
        from training.config import load_config
        from training.envs_hil_stage2 import HilStage2Env
        from training.stage2_hil_init import load_actor
        from training.train import build_sac

        c = load_config("training/configs/stage2_hil_init_n16.yaml")
        c = dataclasses.replace(c, sac=dataclasses.replace(c.sac, net_arch=(8, 8)), run_dir=str(tmp_path / "x"))
        load_actor(build_sac(c, HilStage2Env(c.env)).policy.actor, onnx)


@pytest.mark.parametrize("severity", [75.0, 87.5, 93.75])
def test_shipped_hil_policy_names_the_config_that_trained_it(severity):
    """Provenance: the contract's training_config_sha256 is that of the named training YAML as it is in the repo
    (editing a shipping config, even a comment, breaks the link to its artifact)."""
    import hashlib

    meta = json.loads(open(f"device/policies/orthosis_hil_w{severity:g}.json").read())["contract"]
    cfg = f"training/configs/{meta['extra']['training_config_source']}"
    assert hashlib.sha256(open(cfg, "rb").read()).hexdigest() == meta["training_config_sha256"]
    assert load_config(cfg).env.physics == "hil" and meta["model_variant"]["soleus_weakness_pct"] == severity
