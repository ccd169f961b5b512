"""`afo-hil demo` end to end (short): the device's MCAP log, summary.json keys, gait-cycle plots."""

import json

import pytest
from mcap.reader import make_reader

from hil_sim.cli import main
from hil_sim.demo import DemoError, hil_config_from_dict

REQUIRED_KEYS = {"frames_sent", "frames_received", "frames_logged", "faults", "latency_us", "ankle_rmse_deg",
                 "ankle_rmse_unassisted_deg", "peak_phri_bw"}


def test_demo_writes_log_summary_and_plots(tmp_path, capsys):
    faults = tmp_path / "faults.yaml"
    faults.write_text("faults:\n  - {kind: bad_crc, at: {heel_strike: 1}, duration_s: 0.05}\n")
    rc = main(["demo", "--duration", "2.6", "--out", str(tmp_path / "out"), "--plant", "playback",
               "--faults", str(faults)])
    assert rc == 0
    out = tmp_path / "out"
    s = json.loads((out / "summary.json").read_text())
    assert REQUIRED_KEYS <= set(s)
    assert s["frames_sent"] == s["frames_received"] == s["frames_logged"] > 10000
    assert set(s["latency_us"]) >= {"p50", "p99", "p999", "max"} and s["latency_us"]["p50"] > 0
    assert 0 < s["ankle_rmse_deg"] < 20 and 0 < s["ankle_rmse_unassisted_deg"] < 20
    assert s["peak_phri_bw"] >= 0
    (f,) = s["faults"]
    assert f["kind"] == "bad_crc" and f["trigger"] == "heel_strike #1"
    assert f["injected_t"] == pytest.approx(1.234, abs=0.02)       # first right heel strike after start
    assert f["device_safe_t"] is not None and f["time_to_safe_s"] < 0.01
    # auto reset: the device went back to RUNNING after the fault cleared
    runs = [t for t in s["safety_transitions"] if t["to"] == "RUNNING"]
    assert len(runs) == 2 and runs[1]["t"] > f["cleared_t"]
    with open(out / "run.mcap", "rb") as fh:
        topics = {ch.topic for _s, ch, _m in make_reader(fh).iter_messages()}
    assert {"/can/rx", "/can/tx", "/action", "/safety/state"} <= topics
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["ankle_angle.png", "assist_torque.png", "grf.png", "phri.png"]
    assert all((out / p).stat().st_size > 10_000 for p in pngs)
    printed = capsys.readouterr().out
    assert "frames sent" in printed and "fault bad_crc" in printed


def test_bad_inputs_fail_with_a_clear_message(tmp_path, capsys):
    assert main(["demo", "--duration", "-1", "--out", str(tmp_path)]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["demo", "--duration", "1", "--out", str(tmp_path), "--faults", str(tmp_path / "nope.yaml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["demo", "--duration", "1", "--out", str(tmp_path), "--policy", str(tmp_path / "x.onnx")]) == 2
    assert "--policy" in capsys.readouterr().err
    with pytest.raises(DemoError, match="unknown parameter"):
        hil_config_from_dict({"mcu": {"rate": 5}})
    with pytest.raises(DemoError, match="plant.kind"):
        hil_config_from_dict({"plant": {"kind": "opensim"}})


def test_hil_config_that_is_not_utf8_is_a_clear_error(tmp_path):
    from hil_sim.demo import load_hil_config

    bad = tmp_path / "hil.yaml"
    bad.write_bytes(b"seed: 0\nmcu: {rate_hz: \xff\xfe}\n")
    with pytest.raises(DemoError, match="not UTF-8"):
        load_hil_config(bad)
