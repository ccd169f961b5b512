"""training.fast_sac: FastSAC's update equals SB3's SAC update; the asymmetric actor-critic pieces."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from training.fast_sac import AsymmetricSACPolicy, FastSAC, actor_only


class _Box8(gym.Env):
    """Spaces of the Stage 2 contract (8 observations, 1 action in [0, 1]); only the replay buffer is used."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)
    action_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(8, np.float32), {}

    def step(self, action):
        return np.zeros(8, np.float32), 0.0, False, False, {}


def _model(cls, ent_coef, net_arch=(16, 16), n=3000):
    m = cls("MlpPolicy", _Box8(), batch_size=256, buffer_size=50_000, learning_rate=7.3e-4, tau=0.01,
            policy_kwargs={"net_arch": list(net_arch)}, device="cpu", seed=0, ent_coef=ent_coef)
    return _filled(m, n, seed=1)


def _filled(m, n, seed):
    """`m` with a silent logger and `n` random transitions (8 obs, 1 action, 5 % dones) in its buffer."""
    m.set_logger(configure(None, []))
    rng = np.random.default_rng(seed)
    rb = m.replay_buffer
    rb.observations[:n] = rng.normal(size=(n, 1, 8))
    rb.next_observations[:n] = rng.normal(size=(n, 1, 8))
    rb.actions[:n] = rng.uniform(-1, 1, (n, 1, 1))
    rb.rewards[:n] = rng.normal(size=(n, 1))
    rb.dones[:n] = rng.uniform(size=(n, 1)) < 0.05
    rb.pos = n
    m._current_progress_remaining = 1.0
    return m


def _pair(ent_coef, net_arch=(16, 16)):
    ref, fast = _model(SAC, ent_coef, net_arch), _model(FastSAC, ent_coef, net_arch)
    torch.manual_seed(123)                        # move the nets off their (identical) init so the test is not trivial
    with torch.no_grad():
        for p in ref.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    fast.policy.load_state_dict(ref.policy.state_dict())
    if ref.log_ent_coef is not None:
        fast.log_ent_coef.data.copy_(ref.log_ent_coef.data)
    return ref, fast


@pytest.mark.parametrize("ent_coef", ["auto", 0.005])
@pytest.mark.parametrize("path", ["numpy", "torch"])
@pytest.mark.parametrize("gradient_steps", [1, 4])
def test_fast_update_equals_sb3(ent_coef, path, gradient_steps):
    ref, fast = _pair(ent_coef)
    before = {k: v.clone() for k, v in ref.policy.state_dict().items()}
    parts = fast._lean_parts()
    assert parts["ok"] and parts["numpy"]
    parts["numpy"] = path == "numpy"
    for m in (ref, fast):
        np.random.seed(7)
        torch.manual_seed(7)
        m.train(gradient_steps, 256)
    lr, lf = ref.logger.name_to_value, fast.logger.name_to_value
    assert set(lr) == set(lf)
    for k in ("train/actor_loss", "train/critic_loss", "train/ent_coef"):
        assert abs(lr[k] - lf[k]) <= 1e-6 * max(1.0, abs(lr[k])), (k, lr[k], lf[k])
    sr, sf = ref.policy.state_dict(), fast.policy.state_dict()
    moved = max(float((sr[k] - before[k]).abs().max()) for k in sr)
    assert moved > 1e-4                                            # the step did something
    for k in sr:                                                   # actor, critics and target critics
        assert float((sr[k] - sf[k]).abs().max()) <= 1e-6, k
    assert any("critic_target" in k and float((sr[k] - before[k]).abs().max()) > 0 for k in sr)   # polyak ran
    if ent_coef == "auto":
        assert abs(ref.log_ent_coef.item() - fast.log_ent_coef.item()) <= 1e-6
        assert abs(lr["train/ent_coef_loss"] - lf["train/ent_coef_loss"]) <= 1e-6


def test_fast_update_equals_sb3_other_net_arch():
    ref, fast = _pair("auto", net_arch=(32, 8, 8))
    for m in (ref, fast):
        np.random.seed(3)
        torch.manual_seed(3)
        m.train(3, 256)
    sr, sf = ref.policy.state_dict(), fast.policy.state_dict()
    assert max(float((sr[k] - sf[k]).abs().max()) for k in sr) <= 1e-6


def test_batched_replay_sample_draws_what_sb3_draws():
    ref, fast = _pair(0.005)
    np.random.seed(11)
    seq = [ref.replay_buffer.sample(64) for _ in range(3)]
    np.random.seed(11)
    obs, act, nxt, done, rew, disc = fast._sample_all(3, 64)
    assert disc is None                                         # one-step TD: gamma itself
    for i, s in enumerate(seq):
        assert torch.equal(obs[i], s.observations) and torch.equal(act[i], s.actions)
        assert torch.equal(nxt[i], s.next_observations) and torch.equal(done[i], s.dones)
        assert torch.equal(rew[i], s.rewards)


def test_sample_action_matches_sb3_predict():
    ref, fast = _pair(0.005)
    obs = np.random.default_rng(2).normal(size=(1, 8)).astype(np.float32)
    for m in (ref, fast):
        m._last_obs = obs
        m.num_timesteps = 10_000
    torch.manual_seed(5)
    a_ref, buf_ref = ref._sample_action(100, None, 1)
    torch.manual_seed(5)
    a_fast, buf_fast = fast._sample_action(100, None, 1)
    assert a_fast.shape == a_ref.shape and buf_fast.shape == buf_ref.shape
    assert np.max(np.abs(a_fast - a_ref)) <= 1e-6 and np.max(np.abs(buf_fast - buf_ref)) <= 1e-6


def test_fast_sac_learns_end_to_end_and_reloads(tmp_path):
    env = gym.make("Pendulum-v1")
    m = FastSAC("MlpPolicy", env, learning_starts=64, batch_size=64, train_freq=8, gradient_steps=8,
                policy_kwargs={"net_arch": [16, 16]}, device="cpu", seed=0)
    m.learn(256)
    assert m._n_updates > 0
    m.save(tmp_path / "m.zip")
    back = FastSAC.load(tmp_path / "m.zip", device="cpu")
    o = np.zeros(3, np.float32)
    assert np.allclose(back.predict(o, deterministic=True)[0], m.predict(o, deterministic=True)[0])


class _Box12(_Box8):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (12,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(12, np.float32), {}

    def step(self, action):
        return np.zeros(12, np.float32), 0.0, False, False, {}


def test_asymmetric_policy_actor_sees_leading_obs_and_exports_as_8_obs(tmp_path):
    m = FastSAC(AsymmetricSACPolicy, _Box12(), policy_kwargs={"net_arch": [16, 16], "actor_obs": 8},
                device="cpu", seed=0, learning_starts=10, batch_size=16, train_freq=4, gradient_steps=4)
    assert m.actor.latent_pi[0].in_features == 8
    assert m.critic.qf0[0].in_features == 12 + 1
    m.learn(40)
    x = np.random.default_rng(0).normal(size=(6, 12)).astype(np.float32)
    y = x.copy()
    y[:, 8:] = 99.0                                    # the privileged part never reaches the actor
    a = m.predict(x, deterministic=True)[0]
    assert np.array_equal(a, m.predict(y, deterministic=True)[0])
    m.save(tmp_path / "asym.zip")
    actor_only(tmp_path / "asym.zip", tmp_path / "plain.zip")
    plain = SAC.load(tmp_path / "plain.zip", device="cpu")
    assert plain.observation_space.shape == (8,)
    assert np.array_equal(plain.predict(x[:, :8], deterministic=True)[0], a)
    with pytest.raises(ValueError, match="AsymmetricSACPolicy"):
        actor_only(tmp_path / "plain.zip", tmp_path / "again.zip")


def test_config_sac_fast_selects_fastsac_and_validates(tmp_path):
    from training.config import ConfigError, load_config
    from training.train import sac_class

    cfg = load_config("training/configs/stage2_hil_warm.yaml")
    assert sac_class(cfg) is FastSAC                                  # default on: the update is equal
    assert sac_class(dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, fast=False))) is SAC
    bad = tmp_path / "bad.yaml"
    bad.write_text("stage: stage2\nsac:\n  fast: 1\n")
    with pytest.raises(ConfigError, match="sac.fast"):
        load_config(bad)
    bad.write_text("stage: stage2\nenv:\n  privileged_critic: true\n")
    with pytest.raises(ConfigError, match="privileged_critic"):
        load_config(bad)
    for reg in ("-1", ".nan", "true"):
        bad.write_text(f"stage: stage2\nsac:\n  actor_reg: {reg}\n")
        with pytest.raises(ConfigError, match="sac.actor_reg must be"):
            load_config(bad)
    bad.write_text("stage: stage2\nsac:\n  actor_reg: 30\n")           # no init_from to pull toward
    with pytest.raises(ConfigError, match="needs sac.fast: true and init_from"):
        load_config(bad)
    bad.write_text("stage: stage2\ninit_from: w.zip\nsac:\n  actor_reg: 30\n  fast: false\n")
    with pytest.raises(ConfigError, match="needs sac.fast: true and init_from"):
        load_config(bad)
    assert cfg.sac.actor_reg == 0.0


def test_fast_update_equals_sb3_with_n_step_returns():
    def model(cls):
        m = cls("MlpPolicy", _Box8(), batch_size=128, buffer_size=5000, n_steps=4, policy_kwargs={"net_arch": [16, 16]},
                device="cpu", seed=0, ent_coef=0.005)
        return _filled(m, 2000, seed=4)

    ref, fast = model(SAC), model(FastSAC)
    fast.policy.load_state_dict(ref.policy.state_dict())
    assert type(fast.replay_buffer).__name__ == "NStepReplayBuffer" and fast._lean_parts()["ok"]
    for m in (ref, fast):
        np.random.seed(9)
        torch.manual_seed(9)
        m.train(3, 128)
    sr, sf = ref.policy.state_dict(), fast.policy.state_dict()
    assert max(float((sr[k] - sf[k]).abs().max()) for k in sr) <= 1e-6
    assert abs(ref.logger.name_to_value["train/critic_loss"] - fast.logger.name_to_value["train/critic_loss"]) <= 1e-5


def test_fix_log_std_pins_the_noise_and_keeps_it_through_training():
    from training.fast_sac import fix_log_std

    ref, fast = _pair(0.005)
    fix_log_std(fast, -3.0)
    before = {k: v.clone() for k, v in fast.policy.state_dict().items()}
    np.random.seed(1)
    torch.manual_seed(1)
    fast.train(4, 256)
    after = fast.policy.state_dict()
    assert torch.all(after["actor.log_std.weight"] == 0) and torch.all(after["actor.log_std.bias"] == -3.0)
    assert float((after["actor.mu.weight"] - before["actor.mu.weight"]).abs().max()) > 0     # the mean still learns
    _mean, log_std, _ = fast.actor.get_action_dist_params(torch.randn(5, 8))
    assert torch.allclose(log_std, torch.full_like(log_std, -3.0))


def test_sample_action_with_ou_noise_matches_sb3():
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    ref, fast = _pair(0.005)
    obs = np.random.default_rng(3).normal(size=(1, 8)).astype(np.float32)
    out = []
    for m in (ref, fast):
        m._last_obs = obs
        m.num_timesteps = 10_000
        noise = OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.45 * np.ones(1), theta=2.5, dt=0.01)
        np.random.seed(4)
        torch.manual_seed(4)
        out.append([m._sample_action(100, noise, 1) for _ in range(5)])
    for (a_r, b_r), (a_f, b_f) in zip(*out):
        assert np.max(np.abs(a_r - a_f)) <= 1e-6 and np.max(np.abs(b_r - b_f)) <= 1e-6
    assert len({float(a[0][0, 0]) for a in out[1]}) >= 3                  # the noise moves the action (some clip)


def test_anchor_actor_numpy_gradient_equals_torch_autograd():
    """anchor_actor's term through the hand-written numpy backward == torch autograd of the same loss."""
    from training.fast_sac import anchor_actor

    _ref, fast = _pair(0.005)
    ref_actor = __import__("copy").deepcopy(fast.actor)
    with torch.no_grad():                                   # a reference actor away from the current one
        for prm in ref_actor.parameters():
            prm.add_(0.2 * torch.randn_like(prm))
    twin = _model(FastSAC, 0.005)
    twin.policy.load_state_dict(fast.policy.state_dict())
    out = []
    for m, path in ((fast, "numpy"), (twin, "torch")):
        anchor_actor(m, 50.0, ref_actor)
        parts = m._lean_parts()
        parts["numpy"] = path == "numpy"
        np.random.seed(2)
        torch.manual_seed(2)
        m.train(3, 256)
        out.append((m.policy.state_dict(), m.logger.name_to_value["train/actor_loss"]))
    (sa, la), (sb, lb) = out
    assert abs(la - lb) <= 1e-5 * max(1.0, abs(la))
    for k in sa:
        assert float((sa[k] - sb[k]).abs().max()) <= 1e-5, k


def test_anchor_actor_pulls_the_deterministic_action_to_the_reference():
    from training.fast_sac import anchor_actor

    _ref, fast = _pair(0.005)
    _r2, plain = _pair(0.005)
    target = __import__("copy").deepcopy(fast.actor)
    with torch.no_grad():
        target.mu.bias.add_(0.8)                            # the reference acts ~0.8 higher (in [-1, 1] space)
    obs = torch.as_tensor(fast.replay_buffer.observations[:2000, 0], dtype=torch.float32)

    def gap(m):
        with torch.no_grad():
            return float((torch.tanh(m.actor.get_action_dist_params(obs)[0])
                          - torch.tanh(target.get_action_dist_params(obs)[0])).abs().mean())
    g0 = gap(fast)
    anchor_actor(fast, 100.0, target)
    for m in (fast, plain):
        np.random.seed(5)
        torch.manual_seed(5)
        for _ in range(10):
            m.train(32, 256)
    assert gap(fast) < 0.5 * g0 and gap(fast) < 0.5 * gap(plain)     # without the term the gap stays
    anchor_actor(fast, 0.0)
    assert fast._anchor is None
    with pytest.raises(ValueError, match="weight"):
        anchor_actor(fast, -1.0)
    with pytest.raises(TypeError, match="FastSAC"):
        anchor_actor(_model(SAC, 0.005), 1.0)
