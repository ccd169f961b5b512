"""`afo-hil demo --calibration FILE`: the simulator's sensors carry known errors (calibration/example_hil.yaml),
`afo-calibrate` fits a file from the demo's unassisted log, and the device loads it in the next demo run:
its logged observations then match the simulator's truth (summary.json `observation_rms_error`)."""

import json
from pathlib import Path

from calibration.cli import main as calibrate
from hil_sim.cli import main as demo

EXAMPLE_HIL = Path(__file__).resolve().parents[1] / "calibration" / "example_hil.yaml"
DEMO = ["demo", "--duration", "8", "--plant", "playback", "--severity", "0", "--hil-config", str(EXAMPLE_HIL)]


def test_demo_loads_a_fitted_calibration_and_observations_match_the_truth(tmp_path, capsys):
    assert demo([*DEMO, "--out", str(tmp_path / "raw")]) == 0
    raw = json.loads((tmp_path / "raw" / "summary.json").read_text())
    assert raw["calibration"] is None
    assert (tmp_path / "raw" / "unassisted.mcap").is_file()          # the baseline pass is logged for this
    cal = tmp_path / "calibration.yaml"
    assert calibrate([str(tmp_path / "raw" / "unassisted.mcap"), "-o", str(cal)]) == 0
    assert demo([*DEMO, "--no-baseline", "--out", str(tmp_path / "cal"), "--calibration", str(cal)]) == 0
    out = capsys.readouterr().out
    fitted = json.loads((tmp_path / "cal" / "summary.json").read_text())
    assert fitted["calibration"] == str(cal.resolve())
    assert not (tmp_path / "cal" / "unassisted.mcap").exists()
    before, after = raw["observation_rms_error"], fitted["observation_rms_error"]
    with capsys.disabled():
        print(f"\nobservation RMS error vs truth, uncalibrated -> calibrated: {before} -> {after}")
    # encoder 12 % scale + 0.05 rad offset and FSR 20 % scale + zero codes injected: large before, small after
    assert before["orthosis_angle"] > 0.02 and before["grf_r_vertical"] > 0.1
    assert after["orthosis_angle"] < before["orthosis_angle"] / 10
    assert after["grf_r_vertical"] < before["grf_r_vertical"] / 10
    assert after["samples"] > 3000
    assert "calibrated" in out and "uncalibrated" in out
    assert fitted["frames_received"] == fitted["frames_logged"]


def test_missing_or_invalid_calibration_file_is_a_clear_error(tmp_path, capsys):
    assert demo([*DEMO, "--out", str(tmp_path / "o"), "--calibration", str(tmp_path / "none.yaml")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("calibration_version: 1\nchannels: 7\n")
    assert demo([*DEMO, "--out", str(tmp_path / "o"), "--calibration", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and not (tmp_path / "o" / "run.mcap").exists()
