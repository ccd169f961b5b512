"""device.policy.PolicyRunner on real ONNX files: round trip from SB3, and every refusal case."""

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from device.policy import ExpectedContract, PolicyError, PolicyRunner
from policy_export.contract import (
    ORTHOSIS_ACTION,
    ORTHOSIS_OBSERVATIONS,
    ModelVariant,
    ObsNormalization,
    PolicyContract,
)
from policy_export.example import make_untrained_sac
from policy_export.export import export_sac

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A real untrained SB3 SAC saved to a zip and exported; (model, checkpoint, artifact)."""
    d = tmp_path_factory.mktemp("policy_runner")
    model = make_untrained_sac("orthosis", seed=3)
    ckpt = d / "sac.zip"
    model.save(ckpt)
    out = d / "orthosis.onnx"
    export_sac(ckpt, out, stage="orthosis", severity=87.5, seed=3)
    return model, ckpt, out


@pytest.fixture(scope="module")
def swapped_order(exported, tmp_path_factory):
    _, ckpt, _ = exported
    specs = list(ORTHOSIS_OBSERVATIONS)
    specs[0], specs[2] = specs[2], specs[0]
    out = tmp_path_factory.mktemp("swapped") / "swapped.onnx"
    export_sac(ckpt, out, stage="orthosis", severity=87.5, observations=specs)
    return out


def contract(**kw) -> PolicyContract:
    base = dict(stage="orthosis", observations=ORTHOSIS_OBSERVATIONS, action=ORTHOSIS_ACTION,
                control_period_s=0.005, model_variant=ModelVariant("soleus_r", 12.5, 87.5),
                training_config_sha256="0" * 64, source_checkpoint_sha256="1" * 64,
                library_versions={"onnx": "test"})
    base.update(kw)
    return PolicyContract(**base)


def hand_graph(path: Path, nodes, inits=(), n_in=8, n_out=1, c: PolicyContract | None = None) -> Path:
    """A hand-written ONNX graph 'observation' [1, n_in] -> 'action' [1, n_out] carrying a contract."""
    g = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("observation", TensorProto.FLOAT, [1, n_in])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, n_out])], list(inits))
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    helper.set_model_props(m, (c or contract()).to_metadata())
    onnx.save(m, str(path))
    return path


def test_round_trip_matches_the_sb3_actor(exported):
    model, _, out = exported
    runner = PolicyRunner.load(out, ExpectedContract())
    rng = np.random.default_rng(0)
    obs = rng.uniform(model.observation_space.low, model.observation_space.high, size=(200, 8)).astype(np.float32)
    want, _ = model.predict(obs, deterministic=True)
    got = np.stack([runner.run(o) for o in obs])
    assert got.dtype == np.float32 and got.shape == (200, 1)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert not np.allclose(got, got[0])  # the policy does depend on the observation
    np.testing.assert_allclose(runner.run_plain(obs[5]), got[5], atol=1e-7)
    # run() returns a fresh array: a later call does not overwrite an earlier result
    a = runner.run(obs[0])
    runner.run(obs[1])
    np.testing.assert_array_equal(a, got[0])


def test_describe_and_sha(exported):
    _, _, out = exported
    sha = hashlib.sha256(out.read_bytes()).hexdigest()
    runner = PolicyRunner.load(out, ExpectedContract(sha256=sha, soleus_weakness_pct=87.5))
    d = runner.describe()
    assert d["sha256"] == sha and d["stage"] == "orthosis" and d["untrained"] is False
    assert d["observations"][0] == "ankle_angle_r" and d["control_period_s"] == 0.005


def test_refuses_wrong_observation_order(swapped_order):
    with pytest.raises(PolicyError, match=r"observations differ.*different order.*index 0"):
        PolicyRunner.load(swapped_order, ExpectedContract())
    # with no expectation it is a valid artifact (just not for this device)
    assert PolicyRunner.load(swapped_order).contract.observation_names[0] == "orthosis_angle"


def test_refuses_wrong_control_rate(exported):
    _, _, out = exported
    with pytest.raises(PolicyError, match=r"control period 0.005 s.*0.002 s.*tolerance"):
        PolicyRunner.load(out, ExpectedContract(control_period_s=0.002))
    PolicyRunner.load(out, ExpectedContract(control_period_s=0.0051, period_rel_tol=0.05))  # within tolerance


def test_refuses_wrong_hash_stage_severity(exported):
    _, _, out = exported
    with pytest.raises(PolicyError, match="sha256 .* differs from the configured"):
        PolicyRunner.load(out, ExpectedContract(sha256="f" * 64))
    with pytest.raises(PolicyError, match="stage is 'orthosis', the device expects 'human'"):
        PolicyRunner.load(out, ExpectedContract(stage="human"))
    with pytest.raises(PolicyError, match="soleus weakness 87.5 %.*75.0 %"):
        PolicyRunner.load(out, ExpectedContract(soleus_weakness_pct=75.0))
    with pytest.raises(PolicyError, match="action size is 1, the device expects 18"):
        PolicyRunner.load(out, ExpectedContract(action_size=18))


def test_refuses_truncated_and_corrupt_files(exported, tmp_path):
    _, _, out = exported
    data = out.read_bytes()
    trunc = tmp_path / "trunc.onnx"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match="truncated, corrupt or not an ONNX model"):
        PolicyRunner.load(trunc)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\xff" * 24 + data[24:])
    with pytest.raises(PolicyError, match="truncated, corrupt or not an ONNX model"):
        PolicyRunner.load(corrupt)


def test_refuses_non_onnx_files(exported, tmp_path):
    _, ckpt, _ = exported
    with pytest.raises(PolicyError, match="zip archive.*afo-export"):
        PolicyRunner.load(ckpt)
    text = tmp_path / "p.onnx"
    text.write_text('{"policy": "not really"}')
    with pytest.raises(PolicyError, match="text file"):
        PolicyRunner.load(text)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(PolicyError, match="not an ONNX model"):
        PolicyRunner.load(junk)
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    with pytest.raises(PolicyError, match="empty"):
        PolicyRunner.load(empty)
    with pytest.raises(PolicyError, match="cannot read policy file.*config"):
        PolicyRunner.load(tmp_path / "missing.onnx")


def test_refuses_missing_and_invalid_metadata(exported, tmp_path):
    _, _, out = exported
    m = onnx.load(str(out))
    del m.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(m, str(bare))
    with pytest.raises(PolicyError, match="missing or invalid contract metadata.*afo_contract.*missing"):
        PolicyRunner.load(bare)
    m = onnx.load(str(out))
    for p in m.metadata_props:
        if p.key == "afo_contract":
            p.value = p.value.replace('"training_config_sha256": "', '"training_config_sha256": "zz')
    bad = tmp_path / "bad.onnx"
    onnx.save(m, str(bad))
    with pytest.raises(PolicyError, match="training_config_sha256"):
        PolicyRunner.load(bad)


def test_refuses_graph_that_does_not_match_its_contract(tmp_path):
    w = numpy_helper.from_array(np.ones((7, 1), np.float32), "W")
    p = hand_graph(tmp_path / "seven.onnx", [helper.make_node("MatMul", ["observation", "W"], ["action"])], [w],
                   n_in=7)
    with pytest.raises(PolicyError, match=r"input 'observation' has shape \[1, 7\].*\[1, 8\]"):
        PolicyRunner.load(p)
    w8 = numpy_helper.from_array(np.ones((8, 1), np.float32), "W")
    p = hand_graph(tmp_path / "renamed.onnx", [helper.make_node("MatMul", ["observation", "W"], ["action"])],
                   [w8], c=contract(input_name="obs"))
    with pytest.raises(PolicyError, match="graph inputs \\['observation'\\].*'obs'"):
        PolicyRunner.load(p)


def test_out_of_range_output_refused_at_load(tmp_path):
    two = numpy_helper.from_array(np.full((1, 1), 2.0, np.float32), "two")
    w = numpy_helper.from_array(np.zeros((8, 1), np.float32), "W")
    p = hand_graph(tmp_path / "two.onnx", [helper.make_node("MatMul", ["observation", "W"], ["z"]),
                                           helper.make_node("Add", ["z", "two"], ["action"])], [two, w])
    with pytest.raises(PolicyError, match="outside its declared action range"):
        PolicyRunner.load(p)


def test_nan_output_and_bad_input_raise_policy_error(tmp_path):
    # action = sqrt(obs[0]): fine for the zero warm-up, NaN for a negative first observation
    starts = numpy_helper.from_array(np.array([0], np.int64), "s")
    ends = numpy_helper.from_array(np.array([1], np.int64), "e")
    axes = numpy_helper.from_array(np.array([1], np.int64), "a")
    p = hand_graph(tmp_path / "sqrt.onnx", [helper.make_node("Slice", ["observation", "s", "e", "a"], ["x0"]),
                                            helper.make_node("Sqrt", ["x0"], ["action"])], [starts, ends, axes])
    r = PolicyRunner.load(p, ExpectedContract())
    np.testing.assert_allclose(r.run([0.25] + [0.0] * 7), [0.5])
    with pytest.raises(PolicyError, match="non-finite action"):
        r.run([-1.0] + [0.0] * 7)
    with pytest.raises(PolicyError, match="non-finite observation"):
        r.run([np.nan] + [0.0] * 7)
    with pytest.raises(PolicyError, match="non-finite observation"):
        r.run([0.0] * 7 + [np.inf])
    with pytest.raises(PolicyError, match="must be 8 numbers in the order"):
        r.run([0.0] * 7)


def test_host_side_normalisation_when_not_in_graph(tmp_path):
    norm = ObsNormalization(mean=(1.0,) * 8, std=(2.0,) * 8, clip=0.5, in_graph=False)
    w = numpy_helper.from_array(np.eye(8, 1, dtype=np.float32), "W")  # action = normalised obs[0]
    half = numpy_helper.from_array(np.full((1, 1), 0.5, np.float32), "h")
    p = hand_graph(tmp_path / "n.onnx", [helper.make_node("MatMul", ["observation", "W"], ["z"]),
                                         helper.make_node("Add", ["z", "h"], ["action"])], [w, half],
                   c=contract(obs_normalization=norm))
    r = PolicyRunner.load(p)
    np.testing.assert_allclose(r.run([1.4] + [0.0] * 7), [0.5 + 0.2], atol=1e-6)  # (1.4 - 1) / 2
    np.testing.assert_allclose(r.run([9.0] + [0.0] * 7), [0.5 + 0.5], atol=1e-6)  # clipped at 0.5


def test_shipped_example_loads_with_the_default_expectation():
    p = REPO / "device" / "policies" / "example_orthosis_untrained.onnx"
    r = PolicyRunner.load(p, ExpectedContract())
    assert r.describe()["untrained"] is True
    a = r.run(np.zeros(8))
    assert a.shape == (1,) and 0.0 <= a[0] <= 1.0
    import json

    rep = json.loads(p.with_suffix(".json").read_text())
    assert rep["sha256"] == r.sha256 and rep["parity"]["passed"] and rep["parity"]["n_samples"] >= 10_000


def test_device_policy_imports_neither_torch_nor_mujoco_nor_onnx():
    code = ("import sys, device.policy, policy_export.contract; "
            "bad = [m for m in ('torch', 'mujoco', 'onnx', 'stable_baselines3') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_run_in_place_equals_run(exported):
    model, _, out = exported
    r = PolicyRunner.load(out, ExpectedContract())
    x = np.linspace(-0.5, 0.5, 8).astype(np.float32)
    want = r.run(x)
    r.obs_buffer[:] = x
    np.testing.assert_array_equal(r.run_in_place(), want)
    r.obs_buffer[3] = np.nan
    with pytest.raises(PolicyError, match="non-finite observation"):
        r.run_in_place()
