"""`afo-device check` / `run`, and `import device` staying light."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from test_device_support import make_policy_onnx

from device.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "device" / "default_config.yaml"


def write_config(tmp: Path, **sections) -> Path:
    data = yaml.safe_load(DEFAULT.read_text())
    policy = make_policy_onnx(tmp / "tiny.onnx")
    data["policy"]["path"] = str(policy)
    data["policy"]["sha256"] = None      # the default's pin belongs to the shipped artifact, not this one
    data["logging"]["dir"] = str(tmp / "logs")
    for k, v in sections.items():
        if isinstance(v, dict):
            data.setdefault(k, {}).update(v)
        else:
            data[k] = v
    path = tmp / "device.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_check_default_config_ok(capsys):
    shipped = Path(yaml.safe_load(DEFAULT.read_text())["policy"]["path"]).name
    assert main(["check", "--config", str(DEFAULT)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ok:") and shipped in out and "not opened" in out
    from device import rx_kernel

    assert ("receive path compiled" if rx_kernel.available() else "receive path pure Python") in out


def test_check_pins_sha256(tmp_path, capsys):
    cfg = write_config(tmp_path)
    sha = hashlib.sha256((tmp_path / "tiny.onnx").read_bytes()).hexdigest()
    assert main(["check", "--config", str(write_config(tmp_path, policy={"sha256": sha}))]) == 0
    assert main(["check", "--config", str(write_config(tmp_path, policy={"sha256": "ab" * 32}))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "policy.path:" in err[0] and "sha256" in err[0]
    assert cfg.exists()


@pytest.mark.parametrize(
    "sections, needle",
    [
        ({"safety": {"max_rate_per_s": -1}}, "safety.max_rate_per_s: must be > 0, got -1"),
        ({"policy": {"path": "missing.onnx"}}, "policy.path: cannot read policy file"),
        ({"policy": {"control_period_s": 0.01}}, "control period"),
        ({"calibration": {"path": "nope.yaml"}}, "calibration.path:"),
    ],
)
def test_check_names_the_problem_in_one_line(tmp_path, capsys, sections, needle):
    assert main(["check", "--config", str(write_config(tmp_path, **sections))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_check_bad_calibration_content(tmp_path, capsys):
    cal = tmp_path / "cal.yaml"
    cal.write_text("calibration_version: 1\nbody_weight_n: 70\n")  # kg, not N
    assert main(["check", "--config", str(write_config(tmp_path, calibration={"path": str(cal)}))]) == 2
    assert "body_weight_n" in capsys.readouterr().err


def test_check_does_not_touch_the_bus(tmp_path):
    # an interface that cannot exist: check must still pass, run must refuse with a clear message
    cfg = write_config(tmp_path, bus={"interface": "socketcan", "channel": "no_such_can9"})
    assert main(["check", "--config", str(cfg)]) == 0
    assert main(["run", "--config", str(cfg), "--cycles", "5"]) == 2


def test_run_with_scripted_mcu_prints_frame_counts(tmp_path):
    cfg = write_config(tmp_path, safety={"overrun_burst": 10000, "stale_timeout_s": 0.5,
                                         "heartbeat_timeout_s": 0.5, "mcu_active_grace_s": 0.5})
    proc = subprocess.run(
        [sys.executable, "-m", "device", "run", "--config", str(cfg), "--cycles", "200", "--scripted-mcu",
         "--json"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    counts = [ln for ln in lines if ln.startswith("frames received = ")]
    assert len(counts) == 1
    received, logged = (int(x.split("=")[1]) for x in counts[0].split(","))
    assert received == logged > 0
    summary = json.loads(lines[-1])
    assert summary["timing"]["cycles"] >= 200 and "p99.9" in summary["timing"]["compute_us"]
    assert list((tmp_path / "logs").glob("*.mcap"))
    assert "period error us" in proc.stdout


def test_cli_argument_errors(capsys):
    assert main(["run", "--config", str(DEFAULT), "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["frobnicate"])


def test_import_device_is_light():
    code = (
        "import sys, device, device.config, device.safety, device.timing, device.observation, device.delay;"
        "import device.loop, device.cli;"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'mujoco', 'stable_baselines3'));"
        "print(','.join(bad))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""
    bare = subprocess.run([sys.executable, "-c", "import sys, device; print(len([m for m in sys.modules "
                           "if m.startswith(('numpy', 'onnxruntime', 'can'))]))"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bare.stdout.strip() == "0"  # the package itself imports nothing heavy at all


def test_device_sources_never_mention_torch_or_mujoco_imports():
    for path in (ROOT / "device").rglob("*.py"):
        text = path.read_text()
        for mod in ("torch", "mujoco"):
            assert f"import {mod}" not in text and f"from {mod}" not in text, path


def test_check_compares_the_artifact_with_the_policy_period_not_the_loop_period(tmp_path, capsys):
    """The 5 ms artifact passes in a 1 kHz (and a 500 Hz) loop: its period is compared with
    policy.control_period_s; a config asking for a 2 ms policy is refused, naming both periods."""
    for rate in (500, 1000):
        assert main(["check", "--config", str(write_config(tmp_path, rate_hz=rate))]) == 0
        assert f"loop {rate} Hz, policy every 5 ms (200 Hz)" in capsys.readouterr().out
    bad = write_config(tmp_path, rate_hz=1000, policy={"control_period_s": 0.002})
    assert main(["check", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "trained at control period 0.005 s" in err and "every 0.002 s" in err
    slow = write_config(tmp_path, rate_hz=100)
    assert main(["check", "--config", str(slow)]) == 2
    assert "rate_hz: must be >= the policy rate" in capsys.readouterr().err



@pytest.mark.parametrize("delay_mode", ["scale_shift", "predictive"])
def test_check_says_which_way_the_period_tail_runs_as_the_controller_does(tmp_path, capsys, delay_mode):
    """`check`'s receive-path line names the tail path that a controller built from the same config takes:
    compiled or Python where the fused step kernel runs (the tail is part of it), nothing about a tail where
    it does not (predictive delay keeps the Python path)."""
    import uuid

    import can

    from device import step_kernel
    from device.config import load_config
    from device.loop import build_controller

    path = write_config(tmp_path, delay={"mode": delay_mode},
                        bus={"interface": "virtual", "channel": f"chk-{uuid.uuid4().hex}"})
    assert main(["check", "--config", str(path)]) == 0
    out = capsys.readouterr().out
    cfg = load_config(path)
    with can.Bus(interface="virtual", channel=cfg.bus.channel) as bus:
        ctl = build_controller(cfg, bus=bus, logger=None)
        if ctl.step_backend == "python":
            assert "period tail" not in out, out
        else:
            assert {"c": "period tail compiled", "python": "period tail in Python"}[ctl.tail_backend] in out, out
    if delay_mode == "scale_shift" and step_kernel.unavailable_reason() is None:
        assert "period tail compiled" in out  # (the shipped set-up: the C tail, as /run/summary says)
    if delay_mode == "predictive":
        assert "period tail" not in out
