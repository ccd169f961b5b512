"""The device calibration file schema: round trip, identity defaults, and every validation error."""

from __future__ import annotations

import hashlib

import pytest
import yaml

from device.calibration import (
    DEFAULT_BODY_WEIGHT_N,
    ActuatorCalibration,
    Calibration,
    CalibrationFileError,
    ChannelCalibration,
    FsrCalibration,
    SourceLog,
    load_calibration,
    save_calibration,
)

EXAMPLE = """
calibration_version: 1
body_weight_n: 706.3
channels:
  ankle_angle_r: {scale: 1.1, offset: -0.02, r2: 0.98}
  grf_r_vertical: {scale: 0.9, offset: 0.01, r2: 0.95, residual: 0.03}
fsr: {zero_heel_code: 12, zero_fore_code: 7}
actuator: {delay_s: 0.08, time_constant_s: 0.05, delay_uncertainty_s: 0.004}
source_logs: [{path: trial1.mcap, sha256: %s}]
""" % ("ab" * 32)


def _write(tmp_path, text, name="cal.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_example_from_interfaces_loads(tmp_path):
    cal = load_calibration(_write(tmp_path, EXAMPLE))
    assert cal.body_weight_n == pytest.approx(706.3)
    assert cal.channel("ankle_angle_r").scale == pytest.approx(1.1)
    assert cal.apply("ankle_angle_r", 0.2) == pytest.approx(1.1 * 0.2 - 0.02)
    assert cal.channel("grf_r_vertical").residual == pytest.approx(0.03)
    assert cal.fsr == FsrCalibration(12, 7)
    assert cal.actuator.delay_s == pytest.approx(0.08)
    assert cal.source_logs[0].sha256 == "ab" * 32


def test_defaults_are_identity():
    cal = Calibration()
    for name in ("ankle_angle_r", "grf_l_vertical", "orthosis_velocity"):
        assert cal.apply(name, 0.37) == 0.37
    assert cal.body_weight_n == DEFAULT_BODY_WEIGHT_N
    assert cal.actuator.delay_s == 0.0
    assert cal.fsr.zero_heel_code == 0


def test_round_trip(tmp_path):
    cal = Calibration(
        body_weight_n=812.0,
        channels={"ankle_angle_r": ChannelCalibration(1.2, 0.1, 0.97, 0.01)},
        fsr=FsrCalibration(3, 4),
        actuator=ActuatorCalibration(0.061, 0.042, 0.002),
        source_logs=(SourceLog("a.mcap", hashlib.sha256(b"x").hexdigest()),),
        created_utc="2026-12-12T17:00:00Z",
        generator="afo-calibrate test",
    )
    path = save_calibration(cal, tmp_path / "sub" / "c.yaml")
    assert load_calibration(path) == cal
    # the file is plain YAML readable by safe_load
    assert yaml.safe_load(path.read_text())["calibration_version"] == 1


def test_unknown_channel_name_is_rejected():
    with pytest.raises(KeyError, match="not an observation name"):
        Calibration().channel("ankle_angel_r")


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.pop("calibration_version"), "missing calibration_version"),
        (lambda d: d.update(calibration_version=2), "not supported"),
        (lambda d: d.update(body_weight_n=72.0), "not a mass in kg"),
        (lambda d: d.update(body_weight_n="heavy"), "must be a number"),
        (lambda d: d.update(body_weigth_n=700.0), "unknown key"),
        (lambda d: d["channels"].update(ankle_angel_r={"scale": 1.0}), "not an observation name"),
        (lambda d: d["channels"]["ankle_angle_r"].update(scale=0.0), "non-zero"),
        (lambda d: d["channels"]["ankle_angle_r"].update(scale=float("nan")), "finite"),
        (lambda d: d["channels"]["ankle_angle_r"].update(gain=1.0), "unknown key"),
        (lambda d: d["channels"]["ankle_angle_r"].update(r2=1.5), "r2 must be <= 1"),
        (lambda d: d.update(channels=[1, 2]), "channels must be a mapping"),
        (lambda d: d["fsr"].update(zero_heel_code=5000), "0..4094"),
        (lambda d: d["fsr"].update(zero_heel_code=1.5), "integer ADC code"),
        (lambda d: d["actuator"].update(delay_s=-0.01), ">= 0 s"),
        (lambda d: d["actuator"].update(delay_s=80.0), "implausible"),
        (lambda d: d["source_logs"][0].update(sha256="xyz"), "64 lower-case hex"),
        (lambda d: d.update(source_logs={"path": "a"}), "must be a list"),
    ],
)
def test_bad_content_gives_clear_error(tmp_path, mutate, match):
    data = yaml.safe_load(EXAMPLE)
    mutate(data)
    p = _write(tmp_path, yaml.safe_dump(data))
    with pytest.raises(CalibrationFileError, match=match) as info:
        load_calibration(p)
    assert str(p) in str(info.value)


def test_file_level_errors(tmp_path):
    with pytest.raises(CalibrationFileError, match="not found; run afo-calibrate"):
        load_calibration(tmp_path / "missing.yaml")
    with pytest.raises(CalibrationFileError, match="empty"):
        load_calibration(_write(tmp_path, ""))
    with pytest.raises(CalibrationFileError, match="not valid YAML"):
        load_calibration(_write(tmp_path, "channels: {a: [1, 2"))
    with pytest.raises(CalibrationFileError, match="must be a mapping"):
        load_calibration(_write(tmp_path, "- 1\n- 2\n"))
    # python-object tags are refused by safe_load (no arbitrary object construction on the device)
    with pytest.raises(CalibrationFileError, match="not valid YAML"):
        load_calibration(_write(tmp_path, "!!python/object/apply:os.system ['true']\n"))
