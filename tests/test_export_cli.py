"""afo-export CLI: export, verify (accept and refuse with exit 1 and a message), example."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import onnx
import pytest

from policy_export.cli import main
from policy_export.example import make_untrained_sac

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    ckpt = d / "sac.zip"
    make_untrained_sac("orthosis", seed=7).save(ckpt)
    out = d / "policy.onnx"
    assert main([str(ckpt), "-o", str(out), "--severity", "75", "--stage", "orthosis"]) == 0
    return ckpt, out


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_export_prints_a_json_summary(artifact, capsys):
    ckpt, out = artifact
    assert main([str(ckpt), "-o", str(out.with_name("again.onnx"))]) == 0
    s = last_json(capsys)
    assert s["ok"] and s["stage"] == "orthosis" and s["soleus_weakness_pct"] == 87.5
    assert s["parity_samples"] >= 10_000 and s["parity_max_abs_err"] <= 1e-5
    assert s["sha256"] == hashlib.sha256(out.with_name("again.onnx").read_bytes()).hexdigest()


def test_verify_accepts_a_good_artifact(artifact, capsys):
    _, out = artifact
    sha = hashlib.sha256(out.read_bytes()).hexdigest()
    assert main(["verify", str(out), "--stage", "orthosis", "--control-period", "0.005", "--sha256", sha,
                 "--severity", "75"]) == 0
    s = last_json(capsys)
    assert s["ok"] and s["checker"] == "passed" and s["opset"] == 17 and s["sidecar"] == "sha256 matches"
    assert s["reference_vs_ort_max_abs_err"] <= 1e-5


@pytest.mark.parametrize(
    "args,message",
    [
        (["--control-period", "0.01"], "control period 0.005 s"),
        (["--sha256", "0" * 64], "sha256"),
        (["--stage", "human"], "stage is 'orthosis'"),
        (["--severity", "93.75"], "soleus weakness 75.0 %"),
    ],
)
def test_verify_refuses_what_differs(artifact, capsys, args, message):
    _, out = artifact
    assert main(["verify", str(out), *args]) == 1
    err = capsys.readouterr().err
    assert err.startswith("afo-export: error:") and message in err


def test_verify_refuses_bad_files(artifact, tmp_path, capsys):
    ckpt, out = artifact
    assert main(["verify", str(ckpt)]) == 1
    assert "zip archive" in capsys.readouterr().err
    trunc = tmp_path / "t.onnx"
    trunc.write_bytes(out.read_bytes()[:1000])
    assert main(["verify", str(trunc)]) == 1
    assert "truncated, corrupt" in capsys.readouterr().err
    # a sidecar report belonging to another file is caught
    other = tmp_path / "o.onnx"
    other.write_bytes(out.read_bytes())
    other.with_suffix(".json").write_text(json.dumps({"sha256": "1" * 64}))
    assert main(["verify", str(other)]) == 1
    assert "do not belong together" in capsys.readouterr().err


def test_export_errors_exit_1_with_message(tmp_path, capsys):
    bad = tmp_path / "x.zip"
    bad.write_text("nope")
    assert main([str(bad), "-o", str(tmp_path / "x.onnx")]) == 1
    assert "not a zip archive" in capsys.readouterr().err


def test_example_subcommand_writes_a_verifiable_untrained_artifact(tmp_path, capsys):
    out = tmp_path / "ex.onnx"
    assert main(["example", "-o", str(out), "--seed", "4"]) == 0
    assert last_json(capsys)["ok"]
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert json.loads(props["afo_contract"])["extra"]["untrained"] is True
    assert main(["verify", str(out)]) == 0


def test_console_script_is_installed_and_verifies_the_shipped_example():
    exe = Path(sys.executable).with_name("afo-export")
    p = REPO / "device" / "policies" / "example_orthosis_untrained.onnx"
    r = subprocess.run([str(exe), "verify", str(p), "--stage", "orthosis"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1])["untrained"] is True
