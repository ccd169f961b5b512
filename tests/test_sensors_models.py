"""Sensor models: inverse laws recover the physical quantity through the real codec, vectorised == scalar."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device.protocol import load_contract
from device.sensors import (
    FSR_FULL_SCALE,
    SensorModelConfig,
    cable_force,
    cuff_wrench,
    encoder_angle,
    encoder_count,
    foot_grf,
    fsr_code,
    fsr_force,
    grf_bw,
    loadcell_code,
    physical_from_frames,
)

DB = load_contract()
STEP = 2 * math.pi / 16384


def through_bus(name, codes):
    """Encode raw codes as the MCU would, decode as the PC does."""
    return DB.decode(DB.frame_id(name), DB.encode_raw(name, codes, 1, 2)).signals


@given(st.floats(-math.pi, math.pi))
@settings(max_examples=200, deadline=None)
def test_encoder_round_trip_within_half_count(angle):
    sig = through_bus("ENCODER", {"EncCount": encoder_count(angle)})
    assert abs(encoder_angle(sig["EncCount"]) - angle) <= STEP / 2 + 1e-12


def test_encoder_zero_sign_and_resolution():
    cfg = SensorModelConfig(encoder_zero_rad=0.1, encoder_sign=-1)
    assert encoder_angle(0.3, cfg) == pytest.approx(-0.2)
    coarse = SensorModelConfig(encoder_counts_per_rev=4096)  # a 12-bit encoder behind the same DBC factor
    sig = through_bus("ENCODER", {"EncCount": encoder_count(1.0, 4096)})
    assert encoder_angle(sig["EncCount"], coarse) == pytest.approx(1.0, abs=math.pi / 4096)
    assert encoder_count(-0.5) < 0  # plantarflexion negative, counts signed


@given(st.floats(0, 600), st.integers(-50000, 50000))
@settings(max_examples=200, deadline=None)
def test_loadcell_round_trip_with_zero_code(force, zero):
    cfg = SensorModelConfig(loadcell_zero_code=zero)
    sig = through_bus("LOADCELL", {"LcCode": loadcell_code(force, zero)})
    assert cable_force(sig["LcCode"], cfg) == pytest.approx(force, abs=0.5e-4 + 1e-9)


def test_loadcell_sensitivity():
    cfg = SensorModelConfig(loadcell_n_per_code=2e-4, loadcell_zero_code=100)
    code = loadcell_code(50.0, 100, 2e-4)
    assert code == 250100
    assert cable_force(code * 1e-4, cfg) == pytest.approx(50.0)


def test_ft_bias_removed():
    sig = through_bus("FT_CUFF", {"FxCode": 123, "FyCode": -456, "MzCode": 50})
    cfg = SensorModelConfig(ft_bias_fx_n=2.0, ft_bias_fy_n=-1.0, ft_bias_mz_nm=0.5)
    fx, fy, mz = cuff_wrench(sig["FxCode"], sig["FyCode"], sig["MzCode"], cfg)
    assert (fx, fy, mz) == pytest.approx((12.3 - 2.0, -45.6 + 1.0, 1.0 - 0.5))


@given(st.floats(0, 3000), st.floats(200, 1200), st.integers(0, 200))
@settings(max_examples=300, deadline=None)
def test_fsr_inverse_recovers_force(force, f_half, zero):
    code = fsr_code(force, f_half, zero)
    sig = through_bus("FSR_RIGHT", {"HeelCode": code, "ForeCode": 0})
    got = fsr_force(sig["HeelCode"], f_half, zero)
    c = code - zero
    # half an ADC step of the saturating law at this code
    slope = f_half * FSR_FULL_SCALE / (FSR_FULL_SCALE - min(c + 0.5, FSR_FULL_SCALE - 0.5)) ** 2
    assert abs(got - force) <= 0.5 * slope + 1e-9


def test_fsr_clipping_and_nominal_point():
    assert fsr_force(0) == 0.0
    assert fsr_force(-5) == 0.0
    assert fsr_force(10, zero_code=20) == 0.0  # below the unloaded code
    top = fsr_force(FSR_FULL_SCALE)
    assert top == fsr_force(FSR_FULL_SCALE - 1) == 600.0 * 4094  # clipped to 4094, finite
    assert fsr_force(2047.5) == pytest.approx(600.0)  # half scale = F_half
    assert fsr_code(-10.0) == 0 and fsr_code(1e12) == FSR_FULL_SCALE


def test_vectorised_equals_scalar():
    codes = np.array([-3, 0, 1, 100, 2047, 4000, 4094, 4095, 5000])
    vec = fsr_force(codes, 550.0, 7)
    assert vec.shape == codes.shape
    assert np.allclose(vec, [fsr_force(int(c), 550.0, 7) for c in codes], rtol=0, atol=1e-9)
    forces = np.linspace(0, 2000, 11)
    assert list(fsr_code(forces)) == [fsr_code(float(f)) for f in forces]
    angles = np.linspace(-1, 1, 7)
    assert list(encoder_count(angles)) == [encoder_count(float(a)) for a in angles]
    lc = np.array([0.0, 1.2345, -3.0])
    assert np.allclose(cable_force(lc), [cable_force(float(x)) for x in lc])
    assert np.allclose(foot_grf(np.ones(3), np.full(3, 2.0)), 3.0)


def test_physical_sample_from_bus_frames():
    bw = 706.3
    frames = {
        "ENCODER": through_bus("ENCODER", {"EncCount": encoder_count(0.13)}),
        "LOADCELL": through_bus("LOADCELL", {"LcCode": loadcell_code(80.0, 1000)}),
        "FT_CUFF": through_bus("FT_CUFF", {"FxCode": 150, "FyCode": -20, "MzCode": 10}),
        "FSR_RIGHT": through_bus("FSR_RIGHT", {"HeelCode": fsr_code(300.0), "ForeCode": fsr_code(120.0)}),
    }
    cfg = SensorModelConfig(loadcell_zero_code=1000)
    s = physical_from_frames(frames, cfg)
    assert s.orthosis_angle == pytest.approx(0.13, abs=STEP)
    assert s.cable_force == pytest.approx(80.0, abs=1e-4)
    assert (s.cuff_fx, s.cuff_fy, s.cuff_mz) == pytest.approx((15.0, -2.0, 0.2))
    assert s.grf_r_vertical == pytest.approx(420.0, rel=2e-3)
    assert s.grf_r_vertical == s.grf_r_heel + s.grf_r_fore
    assert grf_bw(s.grf_r_vertical, bw) == pytest.approx(420.0 / bw, rel=2e-3)
    assert s.grf_l_vertical is None and s.grf_l_heel is None
    frames["FSR_LEFT"] = through_bus("FSR_LEFT", {"HeelCode": fsr_code(50.0), "ForeCode": 0})
    assert physical_from_frames(frames, cfg).grf_l_vertical == pytest.approx(50.0, rel=2e-3)
    del frames["FSR_RIGHT"]
    with pytest.raises(ValueError, match="FSR_RIGHT"):
        physical_from_frames(frames, cfg)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"encoder_sign": 0}, "encoder_sign"),
        ({"fsr_f_half_n": 0.0}, "fsr_f_half_n"),
        ({"fsr_f_half_n": float("nan")}, "finite"),
        ({"loadcell_zero_code": 1.5}, "integer"),
        ({"fsr_zero_heel_code": 5000}, "fsr_zero_heel_code"),
        ({"loadcell_n_per_code": -1e-4}, "loadcell_n_per_code"),
    ],
)
def test_config_errors(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        SensorModelConfig(**kwargs)


def test_config_from_mapping():
    assert SensorModelConfig.from_mapping({"fsr_f_half_n": 500}).fsr_f_half_n == 500
    with pytest.raises(ValueError, match=r"unknown sensor model keys \['fsr_halfforce'\]"):
        SensorModelConfig.from_mapping({"fsr_halfforce": 500})
    with pytest.raises(ValueError, match="body_weight_n must be > 0"):
        grf_bw(100.0, 0.0)
