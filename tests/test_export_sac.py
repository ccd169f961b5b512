"""policy_export.export: SB3 SAC -> ONNX with parity, metadata, VecNormalize, batched and human stage."""

import hashlib
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from device.policy import ExpectedContract, PolicyRunner
from policy_export.contract import HUMAN_OBSERVATION_NAMES, MUSCLES, PolicyContract
from policy_export.example import make_layout_env, make_untrained_sac
from policy_export.export import PARITY_SAMPLES, ExportError, export_sac


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    model = make_untrained_sac("orthosis", seed=1)
    path = d / "sac_orthosis.zip"
    model.save(path)
    return model, path


def test_export_writes_a_checked_artifact_with_full_metadata(ckpt, tmp_path):
    model, path = ckpt
    out = tmp_path / "p.onnx"
    cfg = tmp_path / "train.yaml"
    cfg.write_text("algo: sac\ngamma: 0.99\n")
    rep = export_sac(path, out, stage="orthosis", severity=93.75, training_config=cfg, batched=True)

    m = onnx.load(str(out))
    onnx.checker.check_model(m, full_check=True)
    assert {o.domain: o.version for o in m.opset_import}[""] == 17
    assert [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim] == [1, 8]
    ops = {n.op_type for n in m.graph.node}
    assert "Tanh" in ops and "Gemm" in ops  # squash and rescale inside the graph

    props = {p.key: p.value for p in m.metadata_props}
    assert props["stage"] == "orthosis" and float(props["soleus_weakness_pct"]) == 93.75
    c = PolicyContract.from_metadata(props)
    assert c.model_variant.strength_pct == 6.25 and c.model_variant.muscle == "soleus_r"
    assert c.source_checkpoint_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert c.training_config_sha256 == hashlib.sha256(cfg.read_bytes()).hexdigest()
    assert c.extra["training_config_source"] == "train.yaml" and c.extra["net_arch_pi"] == [16, 16]
    assert {"torch", "stable-baselines3", "onnx", "onnxruntime", "numpy"} <= set(c.library_versions)
    assert c.action.low == (0.0,) and c.action.high == (1.0,) and c.obs_normalization is None

    # parity was measured on >= 10 000 observations, inside and outside the range, and passed
    p = rep.parity
    assert p.n_samples >= PARITY_SAMPLES and p.n_inside > 0 and p.n_outside > 0 and p.n_far_outside > 0
    assert p.passed and p.max_abs_err <= 1e-5 and p.max_abs_err_reference <= 1e-5
    assert p.max_abs_err_batched is not None and p.max_abs_err_batched <= 1e-5

    side = json.loads(out.with_suffix(".json").read_text())
    assert side["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest() == rep.sha256
    assert side["contract"]["stage"] == "orthosis"

    # the batched variant takes any batch and agrees with SB3's own predict
    batch = out.with_name("p.batch.onnx")
    assert rep.batched_artifact == batch.name and batch.is_file()
    s = ort.InferenceSession(str(batch), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(2).uniform(-3, 3, (64, 8)).astype(np.float32)
    np.testing.assert_allclose(s.run(None, {"observation": obs})[0], model.predict(obs, deterministic=True)[0],
                               atol=1e-5)


def test_vecnormalize_is_baked_into_the_graph(tmp_path):
    model = make_untrained_sac("orthosis", seed=5)
    venv = VecNormalize(DummyVecEnv([lambda: make_layout_env("orthosis")]), norm_obs=True, clip_obs=3.0)
    venv.reset()
    for _ in range(50):
        venv.step(np.random.default_rng(0).uniform(0, 1, (1, 1)).astype(np.float32))
    venv.obs_rms.mean = venv.obs_rms.mean + np.arange(8) * 0.1  # make the statistics clearly non-trivial
    vn_path = tmp_path / "vecnormalize.pkl"
    venv.save(str(vn_path))
    ckpt = tmp_path / "sac.zip"
    model.save(ckpt)
    out = tmp_path / "norm.onnx"
    export_sac(ckpt, out, severity=75.0, vecnormalize=vn_path)

    r = PolicyRunner.load(out, ExpectedContract(soleus_weakness_pct=75.0))
    n = r.contract.obs_normalization
    assert n is not None and n.in_graph and n.clip == 3.0
    np.testing.assert_allclose(n.mean, venv.obs_rms.mean, rtol=1e-6)
    raw = np.random.default_rng(3).uniform(-20, 20, (100, 8)).astype(np.float32)
    want = model.predict(venv.normalize_obs(raw), deterministic=True)[0]
    got = np.stack([r.run(x) for x in raw])  # the device feeds RAW observations
    np.testing.assert_allclose(got, want, atol=1e-5)
    # and normalisation matters: feeding raw obs to the bare actor gives something else
    assert np.abs(model.predict(raw, deterministic=True)[0] - got).max() > 1e-3


def test_human_stage_export_37_to_18(tmp_path):
    model = make_untrained_sac("human", seed=2, net_arch=(32, 32))
    ckpt = tmp_path / "human.zip"
    model.save(ckpt)
    out = tmp_path / "human.onnx"
    rep = export_sac(ckpt, out, stage="human")
    assert rep.parity.passed
    exp = ExpectedContract(stage="human", observations=HUMAN_OBSERVATION_NAMES, action_size=18)
    r = PolicyRunner.load(out, exp)
    assert r.contract.action.element_names == MUSCLES
    assert r.contract.model_variant.soleus_weakness_pct == 0.0
    obs = np.random.default_rng(4).uniform(model.observation_space.low, model.observation_space.high,
                                           (50, 37)).astype(np.float32)
    got = np.stack([r.run(x) for x in obs])
    assert got.shape == (50, 18) and got.min() >= 0.0 and got.max() <= 1.0
    np.testing.assert_allclose(got, model.predict(obs, deterministic=True)[0], atol=1e-5)
    with pytest.raises(ExportError, match="healthy model"):
        export_sac(ckpt, tmp_path / "x.onnx", stage="human", severity=50.0)


def test_refuses_mismatched_spaces_and_bad_checkpoints(ckpt, tmp_path):
    _, path = ckpt
    with pytest.raises(ExportError, match="observation space has shape \\(8,\\).*human policy takes 37"):
        export_sac(path, tmp_path / "h.onnx", stage="human")

    import gymnasium as gym
    from stable_baselines3 import SAC

    class WideAction(gym.Env):
        observation_space = make_layout_env("orthosis").observation_space
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, a):
            return self.observation_space.sample(), 0.0, False, False, {}

    wide = tmp_path / "wide.zip"
    SAC("MlpPolicy", WideAction(), buffer_size=100, policy_kwargs={"net_arch": [8]}).save(wide)
    with pytest.raises(ExportError, match="action space is \\[\\[-1.0\\], \\[1.0\\]\\].*Box\\(0, 1\\)"):
        export_sac(wide, tmp_path / "w.onnx")

    notzip = tmp_path / "model.zip"
    notzip.write_text("hello")
    with pytest.raises(ExportError, match="not a zip archive"):
        export_sac(notzip, tmp_path / "n.onnx")
    with pytest.raises(ExportError, match="not found"):
        export_sac(tmp_path / "nope.zip", tmp_path / "n.onnx")
    with pytest.raises(ExportError, match=">= 10000"):
        export_sac(path, tmp_path / "n.onnx", parity_samples=100)
    with pytest.raises(ExportError, match="severity"):
        export_sac(path, tmp_path / "n.onnx", severity=120.0)
    assert not any(tmp_path.glob("*.onnx"))


def test_parity_failure_refuses_and_writes_nothing(ckpt, tmp_path):
    _, path = ckpt
    out = tmp_path / "strict.onnx"
    with pytest.raises(ExportError, match="parity check failed, nothing written: ORT vs torch max"):
        export_sac(path, out, tol=0.0)  # float32 kernels differ in the last bits: zero tolerance fails
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_parity_samples_cover_inside_and_outside_the_training_range():
    import gymnasium as gym

    from policy_export.contract import ORTHOSIS_OBSERVATIONS
    from policy_export.parity import nominal_range, sample_observations, training_range

    unbounded = gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)
    lo, hi = training_range(unbounded, ORTHOSIS_OBSERVATIONS)
    assert (lo[1], hi[1]) == nominal_range(ORTHOSIS_OBSERVATIONS[1]) == (-10.0, 10.0)
    assert (lo[4], hi[4]) == (0.0, 1.5)  # vertical GRF in BW
    lo_n, hi_n = training_range(unbounded, ORTHOSIS_OBSERVATIONS, norm_mean=np.ones(8), norm_std=np.full(8, 2.0))
    np.testing.assert_allclose(lo_n, -5.0)
    np.testing.assert_allclose(hi_n, 7.0)

    obs, n_in, n_out = sample_observations(lo, hi, 10_000, seed=0)
    assert obs.shape == (10_000, 8) and obs.dtype == np.float32
    inside = (obs >= lo.astype(np.float32)) & (obs <= hi.astype(np.float32))
    assert inside[:n_in].all()
    assert (~inside[n_in:]).any(axis=1).all()  # every "outside" sample leaves the range somewhere
    half = 0.5 * (hi - lo)
    far = np.abs(obs[n_in + n_out:] - 0.5 * (lo + hi)) > 10 * half - 1e-3
    assert far.any(axis=1).all()


def test_export_from_an_unbounded_observation_space(tmp_path):
    """The training envs declare Box(-inf, inf): parity then draws from the nominal walking ranges."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    class Unbounded(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)
        action_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(8, np.float32), {}

        def step(self, a):
            return np.zeros(8, np.float32), 0.0, False, False, {}

    ckpt = tmp_path / "u.zip"
    SAC("MlpPolicy", Unbounded(), buffer_size=100, policy_kwargs={"net_arch": [16, 16]}, seed=0).save(ckpt)
    rep = export_sac(ckpt, tmp_path / "u.onnx", severity=75.0)
    assert rep.parity.passed and rep.parity.n_samples == 10_000
